"""docker/: the files fit together (the compose file's services, commands, ports and auth
mode; the launcher's command is a valid ``launch.py`` command line; the image installs what
the Makefile installs; the build context lets in what the Dockerfile copies), and, where a
Docker engine answers, the real thing: build the image, start a head, 2 workers and a
launcher with compose, train a smoke job, find its results on the host and the cluster's
nodes through the dashboard on the host's loopback.

The real thing is opt-in (it builds an image and starts four containers: minutes on a
2-core machine): ``GLUCORL_DOCKER_TEST=1`` (``make test-docker``) runs it, after
``docker/dev-engine.sh`` has installed and started an engine if none answers (root on a
Debian machine). CI (``.ci/run``: ``make test``) does not opt in."""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import time
import tomllib
import urllib.request
from pathlib import Path

import pytest
from conftest import free_port

yaml = pytest.importorskip("yaml")
ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def compose() -> dict:
    return yaml.safe_load((DOCKER / "docker-compose.yml").read_text())


def words(cmd) -> list[str]:
    return cmd if isinstance(cmd, list) else shlex.split(cmd)


def dockerfile_args() -> dict[str, str]:
    return dict(re.findall(r"^ARG (\w+)=?(.*)$", (DOCKER / "Dockerfile").read_text(), re.M))


def test_compose_services_fit_together():
    c = compose()
    assert "name" not in c and "version" not in c  # docker-compose 1.29 refuses a top-level name
    assert set(c["services"]) == {"ray-head", "ray-worker", "launcher"}
    head = words(c["services"]["ray-head"]["command"])
    assert head[:3] == ["ray", "start", "--head"] and "--block" in head
    port = next(w.split("=")[1] for w in head if w.startswith("--port="))
    assert "--dashboard-port=8265" in head and "--dashboard-host=0.0.0.0" in head
    published = c["services"]["ray-head"]["ports"]
    assert published == ["127.0.0.1:${GLUCORL_DASHBOARD_PORT:-8265}:8265"]  # loopback, configurable
    worker = words(c["services"]["ray-worker"]["command"])
    assert f"--address=ray-head:{port}" in worker and "--block" in worker
    assert "replicas" in c["services"]["ray-worker"]["deploy"]  # scalable: --scale ray-worker=N
    args = dockerfile_args()
    for name, svc in c["services"].items():
        assert svc["environment"]["RAY_AUTH_MODE"], name           # auth mode explicit everywhere
        assert re.fullmatch(r"\d+(\.\d+)?[kmg]b", svc["shm_size"]), name   # /dev/shm for Ray
        assert svc["build"]["dockerfile"] == "docker/Dockerfile"
        assert set(svc["build"]["args"]) <= set(args), name         # build args the file declares
    assert c["services"]["launcher"]["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert c["services"]["launcher"]["user"] == "${GLUCORL_UID:-1000}:${GLUCORL_GID:-1000}"


def test_launcher_command_is_a_valid_train_job_against_the_head():
    from glucorl.cli import build_parser

    c = compose()
    cmd = words(c["services"]["launcher"]["command"])
    assert cmd[:2] == ["python", "launch.py"]
    args = build_parser().parse_args(cmd[2:])
    # a Ray Client driver: the launcher is no Ray node, the head serves clients on 10001
    assert args.command == "train" and args.address == "ray://ray-head:10001"
    assert args.out.startswith("/runs/")
    mounts = [v.rsplit(":", 1)[1] for v in c["services"]["launcher"]["volumes"]]
    assert "/runs" in mounts  # its results land on the host


def test_image_installs_what_the_makefile_installs():
    docker = (DOCKER / "Dockerfile").read_text()
    make = (ROOT / "Makefile").read_text()
    pin = re.search(r"torch==([\d.]+)", make).group(1)
    args = dockerfile_args()
    assert args["TORCH_VERSION"] == pin and args["TORCH_INDEX_URL"] == "https://download.pytorch.org/whl/cpu"
    assert args["BASE"] == "python:3.11-slim" and {"TORCH_FIND_LINKS", "PIP_INDEX", "EXTRA_CA_CERTS"} <= set(args)
    # torch first, alone (--no-deps) from the CPU source, then everything else under a constraint
    assert docker.index('--no-deps --index-url "$TORCH_INDEX_URL" "torch==$TORCH_VERSION"') \
        < docker.index("COPY pyproject.toml") < docker.index("pip wheel -q --no-deps -w /wheels /src")
    assert 'echo "torch==$TORCH_VERSION" > /tmp/constraints.txt' in docker
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    for pattern in project["tool"]["setuptools"]["packages"]["find"]["include"]:
        pkg = pattern.rstrip("*")
        assert f"COPY {pkg} /src/{pkg}" in docker, pkg
    assert "launch.py" in docker and "gcc" in docker  # the entry point; cc for the kernel
    py = re.search(r"python:(\d+)\.(\d+)", args["BASE"]).groups()
    low = re.search(r">=(\d+)\.(\d+)", project["project"]["requires-python"]).groups()
    assert tuple(map(int, py)) >= tuple(map(int, low))
    wheel = re.search(r'name="(torch-[^"]+)"', (DOCKER / "dev-engine.sh").read_text()).group(1)
    assert wheel.replace("${TORCH_VERSION}", pin).startswith(f"torch-{pin}+cpu-cp{''.join(py)}-")


def test_build_context_lets_in_what_the_dockerfile_copies():
    ignore = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
              if ln.strip() and not ln.startswith("#")]
    assert ignore[0] == "*"  # everything out, then the few paths the build needs
    allowed = {p[1:].rstrip("/") for p in ignore if p.startswith("!")}
    sources = [w for line in re.findall(r"^COPY (?!--from)(.+)$", (DOCKER / "Dockerfile").read_text(), re.M)
               for w in line.split()[:-1]]
    assert sources and {s.rstrip("/") for s in sources} <= allowed
    assert not allowed & {"tests", "docs", "bench", "runs", ".venv", ".git"}
    assert (DOCKER / "local" / ".gitignore").exists()  # the folder the build stage copies


# -- the real thing -------------------------------------------------------------------------

def _engine_answers() -> bool:
    try:
        return subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _compose_cmd() -> list[str]:
    if os.environ.get("GLUCORL_COMPOSE"):
        return shlex.split(os.environ["GLUCORL_COMPOSE"])
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("no compose tool (docker compose or docker-compose); docker/dev-engine.sh engine installs one")


@pytest.fixture(scope="module")
def docker_image():
    """glucorl:test (its own tag, kept between runs as the build cache), built with
    docker/dev-engine.sh where this is a machine like the dev machine (an engine this test
    installed, or its stand-in base image is there), else with the Dockerfile's public defaults."""
    asked = os.environ.get("GLUCORL_DOCKER_TEST")
    if asked != "1":
        pytest.skip("opt-in: GLUCORL_DOCKER_TEST=1 (make test-docker) builds the image and trains "
                    "on a compose cluster (docker/dev-engine.sh installs an engine where none answers)")
    installed = not _engine_answers()
    if installed:  # a machine like the dev machine: its engine, base image and wheels
        subprocess.run([str(DOCKER / "dev-engine.sh"), "engine"], check=True)
    image = os.environ.get("GLUCORL_TEST_IMAGE", "glucorl:test")
    dev = installed or subprocess.run(["docker", "image", "inspect", "glucorl-base:bookworm"],
                                      capture_output=True).returncode == 0
    t0 = time.monotonic()
    if dev:
        subprocess.run([str(DOCKER / "dev-engine.sh"), "image"], check=True,
                       env={**os.environ, "GLUCORL_IMAGE": image})
    else:
        subprocess.run(["docker", "build", "-q", "-f", "docker/Dockerfile", "-t", image, "."],
                       cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    print(f"\nimage {image} built in {time.monotonic() - t0:.0f} s")
    return image


def _get_json(url: str):
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def cluster(docker_image, tmp_path_factory):
    """Head + 2 workers (1 CPU each) under the compose project glucorl-test-<pid>; down at the end."""
    runs = tmp_path_factory.mktemp("compose-runs")
    uid, gid = (os.getuid(), os.getgid()) if os.getuid() else (4242, 4242)  # root: a plain uid
    if not os.getuid():
        os.chown(runs, uid, gid)
    port = free_port()
    env = {**os.environ, "GLUCORL_IMAGE": docker_image, "GLUCORL_RUNS": str(runs),
           "GLUCORL_UID": str(uid), "GLUCORL_GID": str(gid), "GLUCORL_DASHBOARD_PORT": str(port),
           "HEAD_CPUS": "1", "WORKER_CPUS": "1", "RAY_AUTH_MODE": "disabled"}
    project = f"glucorl-test-{os.getpid()}"
    base = _compose_cmd() + ["-f", str(DOCKER / "docker-compose.yml"), "-p", project]

    def dc(*args, timeout=300, check=True):
        return subprocess.run(base + list(args), env=env, cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout, check=check)

    try:
        dc("up", "-d", "--no-build", "--scale", "ray-worker=2", "ray-head", "ray-worker")
        yield {"dc": dc, "runs": runs, "port": port, "uid": uid}
    finally:
        logs = dc("logs", "--no-color", "--tail", "30", check=False).stdout
        dc("down", "--volumes", "--remove-orphans", "--timeout", "10", check=False)
        left = subprocess.run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"],
                              capture_output=True, text=True).stdout.split()
        assert not left, f"containers of {project} left behind\n{logs}"


def test_compose_cluster_trains_a_smoke_job(cluster):
    dc, runs, port = cluster["dc"], cluster["runs"], cluster["port"]
    # the head sees its 2 workers: the dashboard's REST API on the host's loopback, and
    # `ray status` in the head's container (the autoscaler's view lags by a few seconds)
    deadline, nodes, status = time.monotonic() + 120, [], ""
    while time.monotonic() < deadline:
        try:
            data = _get_json(f"http://127.0.0.1:{port}/api/v0/nodes")["data"]["result"]["result"]
            nodes = [n for n in data if n["state"] == "ALIVE"]
        except (OSError, ValueError, KeyError):
            nodes = []
        if len(nodes) == 3:
            status = dc("exec", "-T", "ray-head", "ray", "status", timeout=60, check=False).stdout
            if len(re.findall(r"^ 1 node_[0-9a-f]+$", status, re.M)) == 3:
                break
        time.sleep(2)
    assert len(nodes) == 3 and sum(n["is_head_node"] for n in nodes) == 1, nodes
    assert all(n["resources_total"]["CPU"] == 1.0 for n in nodes)
    assert len(re.findall(r"^ 1 node_[0-9a-f]+$", status, re.M)) == 3, status

    t0 = time.monotonic()
    job = dc("run", "--rm", "launcher", "python", "launch.py", "train", "--address",
             "ray://ray-head:10001", "--method", "rl-scratch", "--patients", "adult#001",
             "--preset", "smoke", "--epochs", "3", "--collectors", "2", "--evaluators", "1",
             "--quiet", "--out", "/runs/smoke", timeout=900, check=False)
    seconds = time.monotonic() - t0
    assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
    assert "adult#001: median test risk rl-scratch" in job.stdout
    summary = json.loads((runs / "smoke" / "summary.json").read_text())
    assert summary["runs"]["adult001 restart_0"]["epochs"] == 3
    assert summary["patients"]["adult#001"]["rl-scratch"]["risk_median"] > 0
    ckpts = sorted(p.name for p in (runs / "smoke" / "adult001" / "restart_0" / "checkpoints").iterdir())
    assert ckpts == ["epoch_0000.pt", "epoch_0001.pt", "epoch_0002.pt"]
    # every result file is the launcher's user's, none root's
    owners = {p.stat().st_uid for p in (runs / "smoke").rglob("*")}
    assert owners == {cluster["uid"]}, owners
    print(f"smoke job through compose: {seconds:.0f} s, test risk "
          f"{summary['patients']['adult#001']['rl-scratch']['risk_median']:.2f}")
