"""The Ray layer of glucorl: it only orchestrates; every equation lives in ``glucorl/``.

    collector.py  CollectorWorker: the rollouts of every run of a group in one batched
                  GlucoseEnv, acting with the group's stacked policy.
    learner.py    LearnerWorker: the stacked SAC of ``glucorl.agents.sac`` for a group of K
                  runs, with the group's replay data (TorchRL ReplayBuffer, [K] per element);
                  publishes the policy weights through Ray's object store.
    evaluator.py  EvaluatorWorker and EvaluatorPool: validation and test rollouts of a
                  group's checkpoint (all runs in one batch), off the learner's path.
    run.py        GroupDriver: one run group (K runs: patients × restarts) as an event loop
                  over those actors; per-run checkpoints and records, the group's resume state.
    loop.py       the event loop they share, and ActorHealth (deaths, restarts, retries of a
                  set of actors: the collectors of a group, the evaluator pool).
    job.py        train(request, folder): the one way a training job runs (launch.py train and
                  the paper's training stages): Ray start/connect, the actor plan, groups over
                  the cluster, progress, the experiment logger, the final tests and summaries.
    paper.py      PaperJob: launch.py paper, the plan's stages one after another.
    supervisor.py the launcher of a cluster job (--address): runs the job as its child, waits
                  for a lost cluster to come back (--reconnect-minutes) and resumes it.

The job's request, folder layout and report are Ray-free, in ``glucorl.jobs``.
"""
