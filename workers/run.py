"""A run group: K training runs (patients × restarts of one method) driven as one event loop
over one learner and a few collectors. A group of 1 is a run alone.

    collectors ──(counters, transitions)──▶ driver ──add(ref)──▶ learner (stacked SAC + replay)
         ▲                                                              │
         └──────────── policy weights [K] (ObjectRef from learn()) ◀────┘

Each run stays an independent agent: its own networks, target V, temperature, optimiser
state, replay data, seed stream and checkpoints (``glucorl.agents.sac`` says why nothing
couples them). Run k with restart r trains on the seeds of base ``seed_base + r`` (protocol §3)
and starts from networks drawn with its own torch seed (:func:`run_seed`), so a run gets
the same start in any group.

The driver keeps the learner at ``cfg.utd`` updates per collected transition of each run
after its first ``cfg.learn_start`` frames (the random frames, ``learn_after``, one batch),
and at most ``cfg.updates`` in all (the rule of ``cfg.budget``, glucorl.agents.budget): a
collector is given its next call only while the learner is less than one call per collector
behind, and the learner is kept two ``learn(chunk)`` calls ahead. An epoch ends when one training episode per rollout has been collected
(``cfg.epoch_frames`` frames per run); neither collection nor learning stops for it. Training
ends at the first epoch end where ``epochs``, ``updates`` or ``minutes`` is spent.
The learner's snapshot is queued behind its ``learn`` calls, so it is one consistent point.
Then, each file atomically:

    PATIENT/restart_R/checkpoints/epoch_XXXX.pt   run k's policy (glucorl-policy-1), split from
                                                  the stacked networks
    groups/gNNN/state/buffer_XXXX.pt              the transitions [n, K] written since the last
                                                  epoch (older than the newest buffer_size: deleted)
    groups/gNNN/state/state.pt                    the stacked learner (networks, target V,
                                                  optimiser, α, RNG), counters, seed cursors,
                                                  pending records: written last

and the stacked policy goes to the evaluator pool as one job (validation, and test where
``test_every`` says, of all K runs in one simulator batch); each run's record joins its
``epochs.json`` when the figures come back. Resuming reads state.pt, refills the learner's
buffer from the shards, re-submits the evaluations that had not come back, and goes on.
A collector that dies is restarted by Ray (``max_restarts``) and given its call again with
the current weights and its seed cursors.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from glucorl import patients as patient_table
from glucorl.agents import checkpoints, stacked
from glucorl.agents.checkpoints import atomic_torch_save, load_torch_file
from glucorl.agents.config import TrainConfig
from glucorl.agents.selection import MIN_BG_SELECT
from glucorl.figures import learning_curve
from glucorl.io import atomic_write_json
from glucorl.jobs import GroupFolder, RunFolder
from glucorl.seeds import BLOCK
from workers.collector import CollectorWorker
from workers.learner import LearnerWorker
from workers.loop import RETRY_S, ActorHealth

STATE_FORMAT = "glucorl-group-state-1"


class RunStateError(ValueError):
    """A group folder whose saved state cannot be used (corrupt, another config)."""


@dataclasses.dataclass(frozen=True)
class Resources:
    """Logical Ray resources of each actor of a group (fractions share a small machine)."""

    learner_cpus: float = 1.0
    learner_threads: int = 1  #: torch threads of the learner (``workers.job.plan`` picks them)
    learner_gpus: float = 0.0
    collector_cpus: float = 1.0
    max_restarts: int = 10  #: Ray restarts of a collector or evaluator before it is dropped
    max_recoveries: int = 3  #: in-job rebuilds of a group's learner before the group fails
    #: seconds a training group may go without an answer from its actors (one of them waits
    #: for a CPU the cluster no longer has) before it is rebuilt to fit the cluster left
    stall_s: float = 120.0
    #: seconds a rebuilt learner may wait for a node that can host it before the recovery
    #: fails (the group stops; the job goes on)
    wait_s: float = 300.0


class Unplaceable(RuntimeError):
    """No node of the cluster hosts the group's learner, even at the smallest plan."""


class Stalled(RuntimeError):
    """A training group's actors gave no answer for ``Resources.stall_s``."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of a group: a patient, a restart, its folder."""

    patient: str
    restart: int
    folder: RunFolder

    @property
    def name(self) -> str:
        return f"{self.patient} r{self.restart}"


def share_rollouts(n: int, parts: int) -> list[int]:
    """``n`` rollouts over ``parts`` collectors, as evenly as possible."""
    return [n // parts + (k < n % parts) for k in range(parts)]


def collector_first_seeds(used: int, n_collectors: int) -> list[int]:
    """Each collector's first index in its runs' training seed blocks (one block of
    :data:`~glucorl.seeds.BLOCK` seeds per seed base): ``n_collectors`` disjoint ranges above
    the ``used`` indices. A collector's cursor stays at its first index until its first answer."""
    stride = (BLOCK - used) // n_collectors
    return [used + c * stride for c in range(n_collectors)]


def seed_base(cfg: TrainConfig, restart: int) -> int:
    """The seed base of restart r (protocol §3: bases 0, 1, 2, ...)."""
    return cfg.seed_base + restart


def run_seed(cfg: TrainConfig, patient: str, restart: int) -> int:
    """The torch seed of a run's initial networks: its seed base and patient (an rl-pop run:
    30, after the 30 patients), nothing else."""
    names = patient_table.table(cfg.env.sim.cohort).all_names()
    return 1000 * seed_base(cfg, restart) + (names.index(patient) if patient in names else len(names))


def load_state(path: Path) -> dict[str, Any]:
    return load_torch_file(path, STATE_FORMAT, RunStateError, "group state")


@dataclasses.dataclass(frozen=True)
class GroupProgress:
    """A group's progress: frames collected per run, its runs, updates per run since this
    launch started it, training seconds (all launches), whether training or everything is done."""

    frames: int
    runs: int
    updates_here: int
    training_s: float
    training_done: bool
    finished: bool
    phase: str


class GroupDriver:
    """Drives one group in the job's ``loop`` (workers.loop.Loop); ``pool`` is the evaluator
    pool; ``done(driver)`` is called once every epoch is trained and evaluated;
    ``on_epoch(driver, k, record)`` once per run and epoch.

    The group's phases (:attr:`phase`) and the event handlers that move it on; every handler
    runs in the job's loop, one at a time:

        training   a collector answers (_collected): its transitions go to the learner, which
                   is kept at utd (_learn, _learned); once the epoch's frames are in
                   (_advance → _end_epoch), the learner is asked for a snapshot
        snapshot   the snapshot answers (_snapshot): buffer shard, checkpoints, then state.pt;
                   the epoch goes to the evaluator pool (_evaluate); back to training, or
                   training is over (epochs, updates or minutes spent)
        evaluating training is over; each epoch's evaluation that comes back (_evaluated)
                   joins epochs.json; with none left (_advance → _finish) the group is
        finished   and ``done`` is called
        failed     the learner died more than ``max_recoveries`` times (_recover; before
                   that, a death rebuilds the group from its last state.pt: ``start`` again)
    """

    def __init__(
        self,
        cfg: TrainConfig,
        runs: list[Run],
        folder: GroupFolder,
        *,
        collectors: int,
        resources: Resources,
        pool,
        loop,
        done: Callable[[GroupDriver], None],
        source: dict | None = None,
        on_epoch: Callable[[GroupDriver, int, dict], None] | None = None,
        replan: Callable[[], Resources] | None = None,
        refill_lost_buffer: bool = False,
    ):
        self.cfg, self.runs, self.folder = cfg, runs, folder
        #: a resume whose replay shards are gone (a job moved without them): refill the buffer
        #: by collection instead of refusing (:meth:`_drop_lost_shards`)
        self.refill_lost_buffer = refill_lost_buffer
        self.buffer_refills = 0  # resumes that refilled a lost buffer (over launches)
        self.budget = cfg.budget  # epochs, updates, minutes: the updates owed, when done
        self.K = len(runs)
        self.n_collectors = min(collectors, cfg.n_envs)
        self.resources, self.pool, self.loop, self.done_cb = resources, pool, loop, done
        self.watch = loop.watch
        self.source, self.on_epoch = source, on_epoch
        #: the resources of a group that fits the cluster as it is now (after a lost node)
        self.replan = replan
        self.replans = 0  # rebuilds on fewer resources than planned, in this job
        self.last_answer = time.monotonic()  # an actor's last answer (the stall watchdog's clock)
        self.name = folder.path.name if self.K > 1 else runs[0].name
        self.records: list[list[dict[str, Any]]] = [[] for _ in runs]
        self.pending: dict[int, list[dict[str, Any]]] = {}  # epoch -> training records awaiting eval
        self.finished = False
        self.training_done = False
        self.collector_restarts = 0
        self.recoveries = 0  # learner rebuilds in this job (and before: from the state)
        self.carried_s = 0.0  # training seconds up to the last rebuild (wall time goes on)
        self.failed: str | None = None  # why the group stopped, once out of recoveries
        self.gen = 0  # the actors' generation: answers of older ones are dropped
        self.eval_submitted: set[int] = set()  # epochs whose evaluation is with the pool
        self.eval_runs = [(r.patient, seed_base(cfg, r.restart)) for r in runs]
        # what ``start`` sets from the saved state (or afresh), and the epoch's counters
        self.epoch = 0  # next epoch to train
        self.frames = 0  # frames collected per run
        self.elapsed0 = 0.0  # training seconds before this start
        self.t0 = time.monotonic()  # this start
        self.learn_from: int | None = None  # frame count at which learning started
        self.n_shards = 0
        self.shard_rows: dict[int, int] = {}  # kept buffer shards: rows of each
        self.written = 0  # learner rows already in shards
        self.updates = 0  # updates per run done (the learner's count)
        self.updates0 = 0  # ... at this start
        self.collectors: list = []
        self.learner = None
        self.weights = None  # ObjectRef of the newest policy weights [K]
        self.in_flight_updates = 0
        self.learn_calls = 0
        self.snapshot_due = False  # the epoch has ended; its snapshot is on its way
        self.cut: dict[str, Any] = {}  # the ended epoch's figures, until its snapshot
        self.cursors: list[list[int]] = []
        self.steps: list[int] = []  # steps per collector call, per collector
        self.frames_per_call: list[int] = []
        self.health = ActorHealth(0, resources.max_restarts, f"collector of {self.name}")
        self.parked: set[int] = set()  # collectors waiting for the learner to catch up
        self.answered: set[int] = set()  # collectors that answered since the last start (a
        #                                   start under load is slow: no stall before they all did)
        self.losses: list[dict[str, float]] = [{} for _ in runs]
        self.compile_seconds: float | None = None
        self._new_epoch()

    @property
    def phase(self) -> str:
        """training | snapshot | evaluating | finished | failed (the class docstring)."""
        if self.failed:
            return "failed"
        if self.finished:
            return "finished"
        if self.training_done:
            return "evaluating"
        return "snapshot" if self.snapshot_due else "training"

    def progress(self) -> GroupProgress:
        """Where the group stands, for the job's progress line."""
        now = time.monotonic()
        return GroupProgress(
            frames=self.frames,
            runs=self.K,
            updates_here=self.updates - self.updates0,
            training_s=self.elapsed0 + now - self.t0,
            training_done=self.training_done,
            finished=self.finished,
            phase=self.phase,
        )

    # ------------------------------------------------------------------ start / resume
    def start(self) -> None:
        import ray
        from ray.exceptions import RayActorError

        cfg, res = self.cfg, self.resources
        self.folder.state_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(
            self.folder.runs, {"runs": [[r.patient, r.restart] for r in self.runs], "config": cfg.to_dict()}
        )
        for run in self.runs:
            run.folder.checkpoints.mkdir(parents=True, exist_ok=True)
            if not run.folder.config.exists():
                atomic_write_json(
                    run.folder.config,
                    {
                        "config": cfg.to_dict(),
                        "patient": run.patient,
                        "restart": run.restart,
                        "seed_base": seed_base(cfg, run.restart),
                        "group": str(self.folder.path),
                    },
                )
        state_path = self.folder.state
        state = load_state(state_path) if state_path.exists() else None
        if state is not None and [tuple(x) for x in state["runs"]] != [
            (r.patient, r.restart) for r in self.runs
        ]:
            raise RunStateError(f"{state_path} holds other runs than this group's")
        for k, run in enumerate(self.runs):
            self.records[k] = run.folder.records()
        self.epoch = state["epoch"] if state else 0  # next epoch to train
        self.frames = state["frames"] if state else 0  # per run
        # training seconds before now: after an in-job rebuild, the time since the state counts
        # too (the epoch redone is paid from the --minutes budget)
        self.elapsed0 = max(state["elapsed_s"] if state else 0.0, self.carried_s)
        self.learn_from = state["learn_from"] if state else None
        self.training_done = state["training_done"] if state else False
        self.n_shards = state["shards"] if state else 0
        self.shard_rows: dict[int, int] = dict(state["shard_rows"]) if state else {}  # kept shards
        self.collector_restarts = max(
            self.collector_restarts, state.get("collector_restarts", 0) if state else 0
        )
        self.recoveries = max(self.recoveries, state.get("recoveries", 0) if state else 0)
        self.replans = max(self.replans, state.get("replans", 0) if state else 0)
        self.buffer_refills = max(self.buffer_refills, state.get("buffer_refills", 0) if state else 0)
        if state is not None and not state["training_done"]:
            self._drop_lost_shards(state)
        done_epochs = set.intersection(*({r["epoch"] for r in rs} for rs in self.records))
        self.pending = {e: r for e, r in (state["pending"] if state else {}).items() if e not in done_epochs}
        cursors = state["seed_cursors"] if state else None
        self.updates = state["learner"]["updates"] if state else 0
        self.updates0 = self.updates
        self.t0 = time.monotonic()
        self.collectors, self.learner = [], None
        if self.training_done:  # only evaluations were left
            self._evaluate_pending()
            self._advance()
            return

        if state is not None:
            init = (state["learner"]["sac"]["params"], state["learner"]["sac"]["stats"])
        elif self.source is not None:  # RL-Trans: the source's networks, not its α (protocol §6)
            init = checkpoints.stacked_networks([self.source] * self.K, cfg)
        else:
            init = stacked.init_params(
                cfg.net, cfg.env.obs_shape, [run_seed(cfg, r.patient, r.restart) for r in self.runs]
            )
        group_seed = zlib.crc32(json.dumps([[r.patient, r.restart] for r in self.runs]).encode())

        def new_learner(res: Resources):
            return (
                ray.remote(LearnerWorker)
                .options(num_cpus=res.learner_cpus, num_gpus=res.learner_gpus, max_restarts=0)
                .remote(
                    cfg,
                    init,
                    seed=group_seed + 1000 * cfg.seed_base,
                    resume=state["learner"] if state else None,
                    threads=res.learner_threads,
                )
            )

        if self.recoveries and self.replan is not None:  # a rebuild: to the cluster as it is
            self._fit(self.replan())
        self.learner = new_learner(self.resources)
        try:
            self._place_learner(new_learner)
            res = self.resources
            self._refill()
        except RayActorError as exc:  # the new learner died while its buffer was refilled
            self._recover(exc)
            return
        except Unplaceable as exc:  # no node for it within wait_s: a failed recovery
            self._fail(str(exc))
            return
        self.last_answer = time.monotonic()
        self.weights = self.learner.weights.remote()
        self.in_flight_updates = 0
        self.learn_calls = 0
        self.snapshot_due = False

        # collectors: disjoint ranges of each run's training seed pool, continued on resume;
        # with another number of collectors, new ranges above every seed used so far
        sizes = share_rollouts(cfg.n_envs, self.n_collectors)
        if cursors and len(cursors) == self.n_collectors:
            self.cursors = [list(c) for c in cursors]
        else:
            used = max(max(c) for c in cursors) if cursors else 0
            self.cursors = [[first] * self.K for first in collector_first_seeds(used, self.n_collectors)]
        random_each = 0 if self.frames >= cfg.random_frames else cfg.random_frames // self.n_collectors
        remote = ray.remote(CollectorWorker).options(
            num_cpus=res.collector_cpus, max_restarts=res.max_restarts, max_task_retries=0
        )
        runs = [(r.patient, seed_base(cfg, r.restart)) for r in self.runs]
        offsets = [sum(sizes[:c]) for c in range(len(sizes))]
        self.collectors = [
            remote.remote(
                cfg,
                runs,
                rows=n,
                first_seeds=self.cursors[c],
                random_frames=random_each,
                seed=group_seed + 7919 * c + self.epoch,
                row_offset=offsets[c],
            )
            for c, n in enumerate(sizes)
        ]
        self.steps = [max(1, cfg.collect_frames // n) for n in sizes]
        self.frames_per_call = [s * n for s, n in zip(self.steps, sizes)]
        self.health = ActorHealth(self.n_collectors, res.max_restarts, f"collector of {self.name}")
        self.parked: set[int] = set()
        self.answered: set[int] = set()  # collectors that answered since this start
        self._new_epoch()
        self._evaluate_pending()
        for c in range(self.n_collectors):
            self._collect(c)

    def _fit(self, res: Resources) -> None:
        """Take the resources of a plan for the cluster left, saying so if they are fewer."""
        if res == self.resources:
            return
        old = self.resources
        self.resources = res
        self.replans += 1
        print(
            f"glucorl: {self.name}: re-planned to the cluster left: learner {old.learner_cpus:.3g} → "
            f"{res.learner_cpus:.3g} CPU ({res.learner_threads} thread(s)), collectors "
            f"{old.collector_cpus:.3g} → {res.collector_cpus:.3g} CPU each",
            file=sys.stderr,
            flush=True,
        )

    def _place_learner(self, new_learner) -> None:
        """Until the learner runs: every 10 s without it, the plan is made again for the
        cluster as it is now (a lost node is declared dead seconds after its death), and a
        smaller learner asked for if the cluster has fewer CPUs. A line after a minute (no node
        has its CPUs free, or a busy machine starts it slowly); a rebuild gives up after
        ``wait_s`` (:class:`Unplaceable`), a first start waits as long as it takes."""
        import ray
        from ray.exceptions import GetTimeoutError

        t0, said = time.monotonic(), False
        while True:
            try:
                ray.get(self.learner.__ray_ready__.remote(), timeout=10.0)
                return
            except GetTimeoutError:
                pass
            waited = time.monotonic() - t0
            if self.recoveries and waited >= self.resources.wait_s:
                ray.kill(self.learner, no_restart=True)
                self.learner = None
                raise Unplaceable(
                    f"no node of the cluster could host the learner within "
                    f"{self.resources.wait_s / 60:.3g} min (it asks "
                    f"{self.resources.learner_cpus:.3g} CPU; the cluster has "
                    f"{ray.available_resources().get('CPU', 0):.3g} CPU free)"
                )
            if self.replan is not None:
                res = self.replan()
                if res != self.resources:
                    ray.kill(self.learner, no_restart=True)
                    self._fit(res)
                    self.learner = new_learner(res)
                    continue
            if waited >= 60 and not said:
                limit = f"; gives up after {self.resources.wait_s / 60:.3g} min" if self.recoveries else ""
                print(
                    f"glucorl: {self.name}: the learner has not started after {waited:.0f} s (no node "
                    f"has {self.resources.learner_cpus:.3g} CPU free, or a busy machine starts it "
                    f"slowly){limit}",
                    file=sys.stderr,
                    flush=True,
                )
                said = True

    def stalled(self) -> bool:
        """A training group none of whose actors answered for ``stall_s`` (one waits for a CPU
        that went with a lost node): the job rebuilds it (:meth:`rebuild_stalled`)."""
        return (
            not self.finished
            and not self.failed
            and not self.training_done
            and self.learner is not None
            and len(self.answered) == self.n_collectors
            and time.monotonic() - self.last_answer > self.resources.stall_s
        )

    def rebuild_stalled(self) -> None:
        self._recover(Stalled(f"no answer from its actors for {self.resources.stall_s:.0f} s"))

    def _evaluate_pending(self) -> None:
        """Evaluations that had not come back (and are not with the pool already)."""
        for epoch in sorted(self.pending):
            if epoch not in self.eval_submitted:
                self._evaluate(epoch, self._checkpoint_weights(epoch))

    def _watch(self, ref, callback: Callable[[Any], None]) -> None:
        """``watch`` for the answer of one of this generation's actors (after a rebuild, the
        old actors' answers are dropped)."""
        g = self.gen
        self.watch(ref, lambda r: callback(r) if g == self.gen else None)

    def _recover(self, exc: Exception) -> None:
        """The learner (with its replay buffer) died: rebuild the group's actors from its last
        epoch state (``state.pt`` and the kept buffer shards) and go on; the epoch under way is
        redone. Once out of ``max_recoveries``, the group stops (``failed``) and the job goes
        on without it; ``--resume`` continues it from the same state."""
        self.recoveries += 1
        self.carried_s = self.elapsed0 + time.monotonic() - self.t0
        self._stop_actors()
        self.gen += 1
        what = f"stalled: {exc}" if isinstance(exc, Stalled) else f"the learner died ({type(exc).__name__})"
        if self.recoveries > self.resources.max_recoveries:
            self._fail(
                f"{what}; {self.recoveries} rebuilds, more than max_recoveries="
                f"{self.resources.max_recoveries}"
            )
            return
        print(
            f"glucorl: {self.name}: {what}; rebuilding it from the last epoch "
            f"state (recovery {self.recoveries} of at most {self.resources.max_recoveries})",
            file=sys.stderr,
            flush=True,
        )
        self.start()

    def _fail(self, why: str) -> None:
        """The group stops (the job goes on without it); ``--resume`` continues it."""
        self.failed = f"{self.name}: {why}; stopped at epoch {self.epoch} (go on with --resume)"
        print(f"glucorl: {self.failed}", file=sys.stderr, flush=True)
        self._stop_actors()
        self.finished = True
        self.done_cb(self)

    def _new_epoch(self) -> None:
        self.epoch_frames = 0
        self.epoch_reward = [0.0] * self.K
        self.epoch_episodes = [0] * self.K
        self.epoch_terminated = [0] * self.K
        self.t_epoch = time.monotonic()

    def _drop_lost_shards(self, state: dict[str, Any]) -> None:
        """A resume whose replay shards are missing: refused (RunStateError naming them and
        the way on), or with ``refill_lost_buffer`` the lost ones are dropped and the runs
        collect with their current policies before they learn again: learning pauses until
        the buffer holds max(``learn_start``, one epoch's) frames per run, then the updates
        owed go on at ``utd`` from where they stopped (``learn_from`` moved so that no update
        is skipped or repeated). The buffer then holds only the newest policies' transitions,
        not the older ones a run that kept its shards would still sample; the epoch records
        say ``buffer_refills``."""
        lost = sorted(i for i in self.shard_rows if not self.folder.shard(i).exists())
        if not lost:
            return
        if not self.refill_lost_buffer:
            raise RunStateError(
                f"{self.folder.state_dir}: {len(lost)} of {len(self.shard_rows)} replay-buffer shards are "
                f"missing ({self.folder.shard(lost[0]).name} …): restore them, or resume with "
                f"--refill-lost-buffer to refill the buffer by collection (learning pauses meanwhile)"
            )
        for i in lost:
            del self.shard_rows[i]
        kept = sum(self.shard_rows.values())
        need = max(0, max(self.cfg.learn_start, self.cfg.epoch_frames) - kept)
        updates = state["learner"]["updates"]
        if need and self.learn_from is not None:
            self.learn_from = self.frames + need - updates / self.cfg.utd
        self.buffer_refills += 1
        print(
            f"glucorl: {self.name}: {len(lost)} replay shard(s) lost; {kept} transitions per run kept, "
            f"collecting {need} frames per run before learning goes on (refill {self.buffer_refills})",
            file=sys.stderr,
            flush=True,
        )

    def _refill(self) -> None:
        """Put back the newest ``buffer_size`` transitions of the saved shards."""
        import ray

        kept, shards = 0, []
        for i in sorted(self.shard_rows, reverse=True):
            if kept >= self.cfg.buffer_size:
                break
            shards.append(i)
            kept += self.shard_rows[i]
        wc = 0
        for i in reversed(shards):
            td = load_torch_file(self.folder.shard(i), None, RunStateError, "replay-buffer shard")
            wc = ray.get(self.learner.add.remote(td))
        self.written = wc  # learner rows already in shards

    # ------------------------------------------------------------------ event handlers
    def _collect(self, c: int) -> None:
        counters, data = (
            self.collectors[c]
            .collect.options(num_returns=2)
            .remote(self.weights, self.steps[c], self.cursors[c])
        )
        self._watch(counters, lambda r, c=c, d=data: self._collected(c, r, d))

    def _collected(self, c: int, ref, data) -> None:
        import ray
        from ray.exceptions import ObjectLostError, RayActorError

        if not self.collectors:  # training is over; a late answer
            return
        try:
            out = ray.get(ref)
        except (RayActorError, ObjectLostError) as e:
            # died: Ray restarts it; give it the call again (out of restarts: go on without
            # it). Or the weights it was given were lost with the learner's node: the
            # learner's own calls fail too, the group is rebuilt (a new generation), and this
            # retry is dropped or uses the new weights.
            if self.health.failed(c, e):
                g = self.gen
                self.loop.later(RETRY_S, lambda: g == self.gen and self.collectors and self._collect(c))
            return
        self.last_answer = time.monotonic()
        self.answered.add(c)
        self.learner.add.remote(data)  # the transitions go from the collector to the learner
        self.collector_restarts += self.health.answered(c, out["pid"])
        self.cursors[c] = out["seed_cursors"]
        self.frames += out["frames"]
        self.epoch_frames += out["frames"]
        for k in range(self.K):
            self.epoch_reward[k] += out["reward"][k]
            self.epoch_episodes[k] += out["episodes"][k]
            self.epoch_terminated[k] += out["terminated"][k]
        if self.learn_from is None and self.frames >= self.cfg.learn_start:
            self.learn_from = self.frames
        self._learn()
        if self.training_done:
            return
        if self._lag() <= self._lag_limit():
            self._collect(c)
        else:
            self.parked.add(c)
        self._advance()

    def _owed(self) -> float:
        """Updates owed for the frames collected so far (:meth:`Budget.owed
        <glucorl.agents.budget.Budget.owed>`: ``utd`` per frame since learning started, at
        most the ``updates`` budget)."""
        if self.learn_from is None:
            return 0.0
        return self.budget.owed(self.frames, self.learn_from)

    def _lag(self) -> float:
        """Updates owed for the frames collected so far, minus those done or under way
        (every update of a group happens after its learning started)."""
        return self._owed() - self.updates - self.in_flight_updates

    def _lag_limit(self) -> float:
        return self.cfg.utd * sum(self.frames_per_call)

    def _learn(self) -> None:
        if self.learn_from is None:
            return
        while self.learn_calls < 2:
            n = int(min(self.cfg.learn_chunk, self._lag()))
            if n < 1:
                return
            losses_ref, weights_ref = self.learner.learn.options(num_returns=2).remote(n)
            self.in_flight_updates += n
            self.learn_calls += 1
            self._watch(losses_ref, lambda r, n=n, w=weights_ref: self._learned(n, r, w))

    def _learned(self, n: int, ref, weights_ref) -> None:
        import ray
        from ray.exceptions import RayActorError

        if self.learner is None:
            return
        try:
            out = ray.get(ref)
        except RayActorError as exc:
            self._recover(exc)
            return
        self.last_answer = time.monotonic()
        self.updates = out["updates"]
        self.compile_seconds = out["compile_seconds"]
        self.losses = [{key: v[k] for key, v in out["losses"].items()} for k in range(self.K)]
        self.in_flight_updates -= n
        self.learn_calls -= 1
        self.weights = weights_ref
        self._learn()
        for c in sorted(self.parked):
            if self._lag() <= self._lag_limit():
                self.parked.discard(c)
                self._collect(c)
        self._advance()

    # ------------------------------------------------------------------ epochs
    def _advance(self) -> None:
        """The phase changes that follow from the counters, in one place (every handler ends
        here): training with the epoch's frames all in → snapshot; evaluating with every
        evaluation back → finished. The snapshot's own answer moves snapshot → training or
        evaluating (:meth:`_snapshot`), a dead learner any phase → a rebuild or failed."""
        if self.phase == "training" and self.epoch_frames >= self.cfg.epoch_frames:
            self._end_epoch()
        elif self.phase == "evaluating" and not self.pending:
            self._finish()

    def _end_epoch(self) -> None:
        self.snapshot_due = True
        # this epoch's figures stop here; frames collected from now count towards the next
        self.cut = {
            "frames": self.frames,
            "reward": self.epoch_reward,
            "episodes": self.epoch_episodes,
            "terminated": self.epoch_terminated,
            "seconds": time.monotonic() - self.t_epoch,
        }
        self._new_epoch()
        self._watch(self.learner.snapshot.remote(), self._snapshot)

    def _snapshot(self, ref) -> None:
        import ray
        from ray.exceptions import RayActorError

        cfg = self.cfg
        try:
            snap = ray.get(ref)
            wc = snap["write_count"]
            new = min(wc - self.written, cfg.buffer_size)
            rows = ray.get(self.learner.rows.remote(wc - new, wc)) if new > 0 else None
        except RayActorError as exc:
            self._recover(exc)
            return
        self.last_answer = time.monotonic()
        epoch = self.epoch
        now = time.monotonic()
        elapsed = self.elapsed0 + now - self.t0
        cut = self.cut
        records = [
            {
                "epoch": epoch,
                "train_return": cut["reward"][k] / cfg.n_envs / cfg.env.reward_scale,
                "frames": cut["frames"],
                "updates": snap["updates"],
                "updates_per_s": (snap["updates"] - self.updates0) / max(1e-9, now - self.t0),
                "group_size": self.K,
                "epoch_seconds": cut["seconds"],
                "episodes": cut["episodes"][k],
                "terminated_episodes": cut["terminated"][k],
                "collector_restarts": self.collector_restarts,
                "recoveries": self.recoveries,
                "replans": self.replans,
                "buffer_refills": self.buffer_refills,
                "learner_cpus": self.resources.learner_cpus,
                "wall_minutes": elapsed / 60,
                **self.losses[k],
            }
            for k in range(self.K)
        ]
        # the transitions written since the last epoch, then the checkpoints, then the state
        if rows is not None:
            atomic_torch_save(self.folder.shard(self.n_shards), rows)
            self.shard_rows[self.n_shards] = new
            self.n_shards += 1
        # shards wholly older than the newest buffer_size transitions are no longer needed
        stale, newer = [], 0
        for i in sorted(self.shard_rows, reverse=True):
            if newer >= cfg.buffer_size:
                stale.append(i)
            newer += self.shard_rows[i]
        self.written = wc
        sac = snap["sac"]
        for run, ckpt in zip(
            self.runs,
            checkpoints.per_run(
                sac["params"], sac["stats"], cfg, [r.patient for r in self.runs], records, sac["log_alpha"]
            ),
        ):
            atomic_torch_save(run.folder.checkpoint(epoch), ckpt)
        self.epoch += 1
        self.training_done = self.budget.done(self.epoch, snap["updates"], elapsed / 60)
        self.pending[epoch] = records
        atomic_torch_save(
            self.folder.state,
            {
                "format": STATE_FORMAT,
                "runs": [[r.patient, r.restart] for r in self.runs],
                # the frames of the snapshot: exactly the transitions its shards hold
                "epoch": self.epoch,
                "frames": cut["frames"],
                "elapsed_s": elapsed,
                "learn_from": self.learn_from,
                "training_done": self.training_done,
                "shards": self.n_shards,
                "shard_rows": {i: r for i, r in self.shard_rows.items() if i not in stale},
                "seed_cursors": self.cursors,
                "pending": self.pending,
                "collector_restarts": self.collector_restarts,
                "recoveries": self.recoveries,
                "replans": self.replans,
                "buffer_refills": self.buffer_refills,
                "learner": {k: snap[k] for k in ("updates", "rng", "cuda_rng", "sac", "write_count")},
            },
        )
        for i in stale:  # only once the state that no longer lists them is written
            self.folder.shard(i).unlink(missing_ok=True)
            del self.shard_rows[i]
        self._evaluate(epoch, checkpoints.policy_weights(sac["params"], sac["stats"]))
        self.snapshot_due = False
        if self.training_done:
            self._stop_actors()
        self._advance()

    def _checkpoint_weights(self, epoch: int):
        states = [checkpoints.load(r.folder.checkpoint(epoch)) for r in self.runs]
        return checkpoints.stacked_weights(states, self.cfg)

    def _evaluate(self, epoch: int, weights) -> None:
        test = self.cfg.test_every > 0 and (epoch + 1) % self.cfg.test_every == 0
        self.eval_submitted.add(epoch)
        self.pool.submit(
            "epoch",
            (self.cfg, self.eval_runs, weights, test, epoch),
            lambda result, e=epoch: self._evaluated(e, result),
        )

    def _evaluated(self, epoch: int, results: list[dict]) -> None:
        self.eval_submitted.discard(epoch)
        trained = self.pending.pop(epoch, None)
        if trained is None:  # recorded already
            return
        for k, run in enumerate(self.runs):
            record = trained[k] | {key: v for key, v in results[k].items() if key != "eval_pid"}
            self.records[k] = sorted(
                [r for r in self.records[k] if r["epoch"] != epoch] + [record], key=lambda r: r["epoch"]
            )
            atomic_write_json(run.folder.epochs, self.records[k])
            if self.on_epoch is not None:
                self.on_epoch(self, k, record)
        self._advance()

    def _finish(self) -> None:
        self.finished = True
        for run, records in zip(self.runs, self.records):
            if records:
                learning_curve(
                    records,
                    run.folder.learning_curve,
                    f"{self.cfg.method} {run.patient}, restart {run.restart}",
                    MIN_BG_SELECT,
                )
        self.done_cb(self)

    # ------------------------------------------------------------------ shutdown
    def _stop_actors(self) -> None:
        import ray

        for a in self.collectors:
            ray.kill(a, no_restart=True)
        self.collectors = []
        if self.learner is not None:
            ray.kill(self.learner, no_restart=True)
            self.learner = None

    def shutdown(self) -> None:
        self._stop_actors()
