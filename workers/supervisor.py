"""A launcher that outlives its Ray cluster: ``launch.py train|paper --address …``.

A Ray driver does not live through the loss of its cluster: when the head (its GCS) is gone
for ``gcs_rpc_server_reconnect_timeout_s`` (60 s by default), Ray's core worker ends the
driver's process ("Failed to connect to GCS within 60 seconds … The program will terminate"),
and a Ray Client driver (``ray://``) gets a ``ConnectionError``. So the launcher the user
started is a small process that holds the job folder's lock and runs the job itself in a child
process (the same command line). When the child ends without its job done and the cluster
does not answer, or ends without a word (Ray ended it), the supervisor waits for a cluster at
the same address (``--reconnect-minutes``; a line while it waits, a countdown on a terminal),
then runs the child again with ``--resume``: the job goes on from its last epoch state, every
record once (the resume path of ``workers.job`` and ``workers.paper``).

The child tells how it ended through a status file (its exit code and whether its last
error was a lost cluster), since an exit code alone cannot tell Ray's end of a driver (1)
from a job whose groups failed (1).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from glucorl.jobs import SUPERVISED, launcher_lock
from workers.cluster import cluster_endpoint, cluster_reachable

#: where a supervised child writes how it ended: "RC" or "RC lost" (its cluster went away)
STATUS = "GLUCORL_STATUS_FILE"
#: a child that ends this many times in a row without writing anything new is not run again
FRUITLESS = 3
#: seconds a cluster that came back is given before the job joins it (its GCS opens its port
#: before it takes drivers)
SETTLE_S = 5.0


def supervised_folder() -> str | None:
    """The job folder whose lock this process's supervisor holds, if it is a child."""
    return os.environ.get(SUPERVISED) or None


def write_status(rc: int, lost: bool) -> None:
    """How a supervised child ends (nothing when this process is not one)."""
    path = os.environ.get(STATUS)
    if path:
        Path(path).write_text(f"{rc}{' lost' if lost else ''}\n")


def resume_argv(argv: Sequence[str], out: Path) -> list[str]:
    """The command line of a relaunch: ``argv`` with ``--out DIR`` replaced by ``--resume DIR``
    (the job options a resume may repeat stay)."""
    rest, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--out", "--resume"):
            skip = True
            continue
        if a.startswith(("--out=", "--resume=")):
            continue
        rest.append(a)
    return [*rest, "--resume", str(out)]


def _newest_write(folder: Path) -> float:
    """The newest modification time of a file under ``folder`` (its progress)."""
    newest = 0.0
    for root, _, files in os.walk(folder):
        for f in files:
            try:
                newest = max(newest, os.stat(os.path.join(root, f)).st_mtime)
            except OSError:
                pass
    return newest


class Supervisor:
    """Runs ``launch.py COMMAND ARGV`` as a child until its job ends, waiting up to
    ``reconnect_minutes`` for the cluster at ``address`` whenever it is lost."""

    def __init__(
        self, command: str, argv: Sequence[str], out: Path, address: str, reconnect_minutes: float
    ) -> None:
        self.command, self.argv, self.out = command, list(argv), Path(out)
        self.address, self.wait_s = address, reconnect_minutes * 60
        self.child: subprocess.Popen | None = None
        self.terminated = False

    def run(self) -> int:
        with launcher_lock(self.out):
            return self._run()

    def _run(self) -> int:
        argv, fruitless, first = self.argv, 0, True
        while True:
            before = _newest_write(self.out)
            rc, status = self._child(argv)
            wrote = _newest_write(self.out) > before
            if self.terminated or 130 in (rc, status and status[0]):
                return 130
            if status is not None:
                code, lost = status
                if code == 0:
                    return 0
                if not lost and cluster_reachable(self.address):
                    return code  # the job's own end: a failed group, a bad request
                if first and not wrote:
                    return code  # the cluster never answered: the child said so
            # the cluster went away, or Ray ended the child without a word (a head that came
            # back under it is a new cluster, whose GCS its driver cannot rejoin)
            fruitless = 0 if wrote else fruitless + 1
            if fruitless >= FRUITLESS:
                print(
                    f"error: the job ended {FRUITLESS} times in a row without writing anything "
                    f"(last exit code {rc}); its state is kept: {self._resume_hint()}",
                    file=sys.stderr,
                    flush=True,
                )
                return 1
            how = (
                "lost its Ray cluster"
                if status is not None or not cluster_reachable(self.address)
                else f"ended without its result (exit code {rc}; Ray ends a driver whose cluster went away)"
            )
            print(
                f"the job {how} at {time.strftime('%H:%M:%S')}; its state is kept",
                file=sys.stderr,
                flush=True,
            )
            if not self._wait_for_cluster():
                return 130 if self.terminated else 1
            argv, first = resume_argv(self.argv, self.out), False

    def _resume_hint(self) -> str:
        return f"go on with `python launch.py {self.command} --resume {self.out} --address {self.address}`"

    # -- the child
    def _child(self, argv: Sequence[str]) -> tuple[int, tuple[int, bool] | None]:
        """Run the job once; its exit code and its status (None: it ended without one)."""
        fd, status_path = tempfile.mkstemp(prefix="glucorl-status-")
        os.close(fd)
        env = dict(os.environ, **{SUPERVISED: str(self.out.resolve()), STATUS: status_path})
        code = "import sys; from glucorl.cli import main; sys.exit(main())"
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            self.child = subprocess.Popen([sys.executable, "-c", code, self.command, *argv], env=env)
            # Ctrl-C reaches the child too (one process group): it stops its job and says how
            # to resume; SIGTERM (`docker stop`) is passed on to it
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, self._terminate)
            rc = self.child.wait()
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
            self.child = None
            text = Path(status_path).read_text().split() if os.path.exists(status_path) else []
            Path(status_path).unlink(missing_ok=True)
        status = (int(text[0]), len(text) > 1 and text[1] == "lost") if text else None
        return rc, status

    def _terminate(self, signum, frame) -> None:
        self.terminated = True
        if self.child is not None and self.child.poll() is None:
            self.child.send_signal(signal.SIGTERM)

    # -- waiting
    def _wait_for_cluster(self) -> bool:
        """Until the cluster at the address answers (then a few seconds more), at most the
        reconnect time; False when it did not come back (a line says what to do)."""
        from tqdm import tqdm

        host, port = cluster_endpoint(self.address)
        tty = sys.stderr.isatty()
        print(
            f"waiting up to {self.wait_s / 60:.3g} min for a Ray cluster at {host}:{port} "
            f"(Ctrl-C stops; the job's state is kept)",
            file=sys.stderr,
            flush=True,
        )
        bar = tqdm(
            total=int(self.wait_s),
            desc=f"waiting for the Ray cluster at {host}:{port}",
            unit="s",
            disable=not tty,
            bar_format="{desc}: {elapsed} of {total}s",
        )
        t0 = time.monotonic()
        last_line = t0
        signal.signal(signal.SIGTERM, self._terminate)
        try:
            while not cluster_reachable(self.address, timeout_s=2.0):
                if self.terminated:
                    return False
                now = time.monotonic()
                if now - t0 >= self.wait_s:
                    print(
                        f"error: no Ray cluster at {host}:{port} within {self.wait_s / 60:.3g} min; "
                        f"the job's state is kept: {self._resume_hint()}",
                        file=sys.stderr,
                        flush=True,
                    )
                    return False
                if not tty and now - last_line >= 300:
                    print(
                        f"still waiting for the Ray cluster at {host}:{port} "
                        f"({(self.wait_s - (now - t0)) / 60:.0f} min left)",
                        file=sys.stderr,
                        flush=True,
                    )
                    last_line = now
                bar.n = int(now - t0)
                bar.refresh()
                time.sleep(2.0)
        except KeyboardInterrupt:
            print(f"interrupted: the job's state is kept; {self._resume_hint()}", file=sys.stderr, flush=True)
            self.terminated = True
            return False
        finally:
            bar.close()
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        print(
            f"the Ray cluster at {host}:{port} answers again after {time.monotonic() - t0:.0f} s: "
            f"resuming the job",
            file=sys.stderr,
            flush=True,
        )
        time.sleep(SETTLE_S)
        return True


def supervises(command: str, address: str | None, reconnect_minutes: float, dry_run: bool = False) -> bool:
    """Whether a launch runs under a :class:`Supervisor`: a train or paper job that joins a
    cluster by a HOST:PORT or ray:// address, with a reconnect time, not itself a child. A
    cluster that does not answer at the start is no lost one: that launch runs as a plain one,
    which says so and ends."""
    return (
        command in ("train", "paper")
        and cluster_endpoint(address) is not None
        and reconnect_minutes > 0
        and not dry_run
        and supervised_folder() is None
        and cluster_reachable(address)
    )
