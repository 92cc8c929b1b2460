"""The Ray layer of glucorl: it only orchestrates; every equation lives in ``glucorl/``.

    collector.py  CollectorWorker: a batched GlucoseEnv run by TorchRL's ``Collector``,
                  writing into the run's Ray-hosted TorchRL replay buffer.
    learner.py    LearnerWorker: the SAC of ``glucorl.agents.sac`` fed from that buffer;
                  publishes its policy weights through Ray's object store.
    evaluator.py  EvaluatorWorker and EvaluatorPool: validation and test rollouts of a
                  checkpoint with the evaluation harness, off the learner's path.
    run.py        RunDriver: one training run (patient × restart) as an event loop over
                  those actors; checkpoints, resume state, epoch records.
    job.py        Job: Ray start/connect, resources, many runs over the cluster, progress,
                  TensorBoard, the final test evaluation and summaries.
"""
