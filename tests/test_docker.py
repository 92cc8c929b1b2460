"""docker/: the files fit together (the compose file's services, commands, ports and auth
mode; token auth on by default, no port published but the dashboard's on the loopback, the
token in neither the image nor the compose file; docker/ray-auth.sh writes a private token
once, as Ray reads it; the launcher's command is a valid ``launch.py`` command line; the image installs what
the Makefile installs; the build context lets in what the Dockerfile copies), and, where a
Docker engine answers, the real thing: build the image, start a head, 2 workers and a
launcher with compose (token auth on, its default), train a smoke job, find its results on
the host and the cluster's nodes through the dashboard on the host's loopback, which refuses
a request without the cluster's token.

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
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import tomllib

from conftest import free_port

yaml = pytest.importorskip("yaml")
ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def compose() -> dict:
    return yaml.safe_load((DOCKER / "docker-compose.yml").read_text())


def words(cmd) -> list[str]:
    return cmd if isinstance(cmd, list) else shlex.split(cmd)


def resolve(value: str, env: dict[str, str] | None = None) -> str:
    """A compose value as compose interpolates it: ``${VAR:-default}``, ``${VAR}``, ``$$``."""
    env = env or {}

    def one(m):
        name, default = m.group(1), m.group(3)
        return env.get(name) or (default if default is not None else "")

    return re.sub(r"\$\{(\w+)(:?-([^}]*))?\}", one, value).replace("$$", "$")


AUTH_SCRIPT = "/opt/glucorl/ray-auth.sh"
TOKEN_PATH = "/ray-auth/token"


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
        assert svc["environment"]["RAY_AUTH_MODE"], name  # auth mode explicit everywhere
        assert svc["entrypoint"][:2] == ["sh", AUTH_SCRIPT], name  # the token, then the command
        assert re.fullmatch(r"\d+(\.\d+)?[kmg]b", svc["shm_size"]), name  # /dev/shm for Ray
        assert svc["build"]["dockerfile"] == "docker/Dockerfile"
        assert set(svc["build"]["args"]) <= set(args), name  # build args the file declares
    assert c["services"]["launcher"]["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert c["services"]["launcher"]["user"] == "${GLUCORL_UID:-1000}:${GLUCORL_GID:-1000}"


def test_compose_is_secure_by_default():
    """Token auth on for every Ray node and the launcher unless RAY_AUTH_MODE=disabled is asked
    for; the token written by the head into a named volume, read by all; no port published but
    the dashboard, on 127.0.0.1; the token neither in the compose file nor in the image."""
    c = compose()
    services = c["services"]
    assert set(services) == {"ray-head", "ray-worker", "launcher"}
    for name, svc in services.items():
        env = svc["environment"]
        assert resolve(env["RAY_AUTH_MODE"]) == "token", name  # on by default
        assert resolve(env["RAY_AUTH_MODE"], {"RAY_AUTH_MODE": "disabled"}) == "disabled", name
        assert env["RAY_AUTH_TOKEN_PATH"] == TOKEN_PATH, name  # Ray reads the file
        assert "RAY_AUTH_TOKEN" not in env, name  # no token in the env
        assert resolve(env["GLUCORL_TOKEN_OWNER"]) == "1000:1000"  # the launcher's user
        assert env["GLUCORL_TOKEN_OWNER"] == services["launcher"]["user"]
        mounts = {v.split(":")[1]: v for v in svc["volumes"]}
        assert mounts[AUTH_SCRIPT] == f"./ray-auth.sh:{AUTH_SCRIPT}:ro", name  # not in the image
        assert (DOCKER / mounts[AUTH_SCRIPT].split(":")[0]).is_file()
        writable = name == "ray-head"  # it alone writes
        assert mounts["/ray-auth"] == ("ray-auth:/ray-auth" if writable else "ray-auth:/ray-auth:ro"), name
        assert svc["entrypoint"] == ["sh", AUTH_SCRIPT] + (["--create"] if writable else []), name
        # nothing reaches a container from outside but the dashboard: no host network, no
        # published port on any other service, and no -P (publish-all)
        assert "network_mode" not in svc and "expose" not in svc, name
        assert ("ports" in svc) == (name == "ray-head"), name
    assert "ray-auth" in c["volumes"] and not (c["volumes"]["ray-auth"] or {}).get("driver_opts")
    (published,) = services["ray-head"]["ports"]
    host_ip, host_port, container_port = resolve(published).split(":")
    assert (host_ip, host_port, container_port) == ("127.0.0.1", "8265", "8265")
    # the workers and the launcher start once the head (which writes the token first) is healthy
    for name in ("ray-worker", "launcher"):
        assert services[name]["depends_on"]["ray-head"]["condition"] == "service_healthy"
    # no token (nor a place to put one) in the compose file, the image or the build context
    text = (DOCKER / "docker-compose.yml").read_text()
    docker = (DOCKER / "Dockerfile").read_text()
    for src in (text, docker):
        assert not re.search(r"\b[0-9a-f]{32,}\b", src, re.I)  # no secret-like hex
        assert not re.search(r"RAY_AUTH_TOKEN\s*[:=]", src)
    assert "RAY_AUTH" not in docker and "auth_token" not in docker and "ray-auth" not in docker
    allowed = [
        ln[1:].strip() for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln.startswith("!")
    ]
    assert "docker/ray-auth.sh" not in allowed and "docker" not in allowed


def test_ray_auth_script_writes_a_private_token_once_as_ray_reads_it(tmp_path):
    script = DOCKER / "ray-auth.sh"
    token = tmp_path / "vol" / "token"
    owner = (4242, 4242) if not os.getuid() else (os.getuid(), os.getgid())
    env = {
        "PATH": os.environ["PATH"],
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN_PATH": str(token),
        "GLUCORL_TOKEN_OWNER": f"{owner[0]}:{owner[1]}",
    }

    def sh(*args, **extra):
        return subprocess.run(
            ["sh", str(script), *args], env={**env, **extra}, capture_output=True, text=True, timeout=30
        )

    # a worker or the launcher before the head made one: a clear refusal, not Ray's
    r = sh("true")
    assert r.returncode == 1 and "no token at" in r.stderr and "RAY_AUTH_MODE=disabled" in r.stderr
    assert sh("echo", "open", RAY_AUTH_MODE="disabled").stdout == "open\n"  # an open cluster
    # the head: a new token, 256 random bits in hex, 0600, the launcher's user's; then the command
    r = sh("--create", "printf", "%s|", "a b", "c")
    assert r.returncode == 0 and r.stdout == "a b|c|", r.stderr
    first = token.read_text()
    assert re.fullmatch(r"[0-9a-f]{64}", first) and "generated a new Ray token" in r.stderr
    st = token.stat()
    assert st.st_mode & 0o777 == 0o600 and (st.st_uid, st.st_gid) == owner
    assert [p.name for p in token.parent.iterdir()] == ["token"]  # no temp file left
    # a later start keeps it (and makes it private again); the readers pass
    token.chmod(0o644)
    r = sh("--create", "true")
    assert r.returncode == 0 and "generated" not in r.stderr and token.read_text() == first
    assert token.stat().st_mode & 0o777 == 0o600
    assert sh("true").returncode == 0
    # an empty file is no token: a new one
    token.write_text("")
    assert sh("--create", "true").returncode == 0 and re.fullmatch(r"[0-9a-f]{64}", token.read_text())
    assert sh("--create").returncode == 2  # no command
    # the token Ray 2.60's loader reads from RAY_AUTH_TOKEN_PATH is the file's
    from ray._raylet import AuthenticationTokenLoader

    loader = AuthenticationTokenLoader.instance()
    saved = {k: os.environ.pop(k, None) for k in ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")}
    try:
        os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
        loader.reset_cache()
        assert loader.get_raw_token(ignore_auth_mode=True) == token.read_text()
    finally:
        os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        os.environ.update({k: v for k, v in saved.items() if v is not None})
        loader.reset_cache()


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
    assert args["BASE"] == "python:3.11-slim" and {"TORCH_FIND_LINKS", "PIP_INDEX", "EXTRA_CA_CERTS"} <= set(
        args
    )
    # torch first, alone (--no-deps) from the CPU source, then everything else under a constraint
    assert (
        docker.index('--no-deps --index-url "$TORCH_INDEX_URL" "torch==$TORCH_VERSION"')
        < docker.index("COPY pyproject.toml")
        < docker.index("pip wheel -q --no-deps -w /wheels /src")
    )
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
    ignore = [
        ln.strip()
        for ln in (ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    assert ignore[0] == "*"  # everything out, then the few paths the build needs
    allowed = {p[1:].rstrip("/") for p in ignore if p.startswith("!")}
    sources = [
        w
        for line in re.findall(r"^COPY (?!--from)(.+)$", (DOCKER / "Dockerfile").read_text(), re.M)
        for w in line.split()[:-1]
    ]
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
    pytest.skip(
        "no compose tool (docker compose or docker-compose); docker/dev-engine.sh engine installs one"
    )


@pytest.fixture(scope="module")
def docker_image():
    """glucorl:test (its own tag, kept between runs as the build cache), built with
    docker/dev-engine.sh where this is a machine like the dev machine (an engine this test
    installed, or its stand-in base image is there), else with the Dockerfile's public defaults."""
    asked = os.environ.get("GLUCORL_DOCKER_TEST")
    if asked != "1":
        pytest.skip(
            "opt-in: GLUCORL_DOCKER_TEST=1 (make test-docker) builds the image and trains "
            "on a compose cluster (docker/dev-engine.sh installs an engine where none answers)"
        )
    installed = not _engine_answers()
    if installed:  # a machine like the dev machine: its engine, base image and wheels
        subprocess.run([str(DOCKER / "dev-engine.sh"), "engine"], check=True)
    image = os.environ.get("GLUCORL_TEST_IMAGE", "glucorl:test")
    dev = (
        installed
        or subprocess.run(
            ["docker", "image", "inspect", "glucorl-base:bookworm"], capture_output=True
        ).returncode
        == 0
    )
    t0 = time.monotonic()
    if dev:
        subprocess.run(
            [str(DOCKER / "dev-engine.sh"), "image"], check=True, env={**os.environ, "GLUCORL_IMAGE": image}
        )
    else:
        subprocess.run(
            ["docker", "build", "-q", "-f", "docker/Dockerfile", "-t", image, "."],
            cwd=ROOT,
            check=True,
            stdout=subprocess.DEVNULL,
        )
    print(f"\nimage {image} built in {time.monotonic() - t0:.0f} s")
    return image


def _get_json(url: str, token: str | None = None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def cluster(docker_image, tmp_path_factory):
    """Head + 2 workers (1 CPU each) under the compose project glucorl-test-<pid>; down at the end."""
    runs = tmp_path_factory.mktemp("compose-runs")
    uid, gid = (os.getuid(), os.getgid()) if os.getuid() else (4242, 4242)  # root: a plain uid
    if not os.getuid():
        os.chown(runs, uid, gid)
    port = free_port()
    env = {
        **os.environ,
        "GLUCORL_IMAGE": docker_image,
        "GLUCORL_RUNS": str(runs),
        "GLUCORL_UID": str(uid),
        "GLUCORL_GID": str(gid),
        "GLUCORL_DASHBOARD_PORT": str(port),
        "HEAD_CPUS": "1",
        "WORKER_CPUS": "1",
    }
    for name in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"):
        env.pop(name, None)  # the compose file's default: token auth on
    project = f"glucorl-test-{os.getpid()}"
    base = _compose_cmd() + ["-f", str(DOCKER / "docker-compose.yml"), "-p", project]

    def dc(*args, timeout=300, check=True):
        return subprocess.run(
            base + list(args), env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=check
        )

    try:
        dc("up", "-d", "--no-build", "--scale", "ray-worker=2", "ray-head", "ray-worker")
        yield {"dc": dc, "runs": runs, "port": port, "uid": uid, "base": base, "env": env}
    finally:
        logs = dc("logs", "--no-color", "--tail", "30", check=False).stdout
        dc("down", "--volumes", "--remove-orphans", "--timeout", "10", check=False)
        left = subprocess.run(
            ["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"],
            capture_output=True,
            text=True,
        ).stdout.split()
        assert not left, f"containers of {project} left behind\n{logs}"


@pytest.mark.ray
@pytest.mark.slow
def test_compose_cluster_trains_a_smoke_job(cluster):
    dc, runs, port = cluster["dc"], cluster["runs"], cluster["port"]
    # token auth on by default: the head wrote the token (0600, the launcher's user's) before
    # Ray started; the dashboard refuses a request without it
    st = dc("exec", "-T", "ray-head", "stat", "-c", "%a %u", "/ray-auth/token", timeout=60).stdout.split()
    assert st == ["600", str(cluster["uid"])], st
    token = dc("exec", "-T", "ray-head", "cat", "/ray-auth/token", timeout=60).stdout.strip()
    assert re.fullmatch(r"[0-9a-f]{64}", token), token
    url = f"http://127.0.0.1:{port}/api/v0/nodes"
    deadline, refused = time.monotonic() + 120, None
    while refused is None and time.monotonic() < deadline:
        try:
            _get_json(url)
            refused = False
        except urllib.error.HTTPError as exc:
            refused = exc.code
        except OSError:
            time.sleep(2)
    assert refused == 401, refused  # 401: no token; False: the dashboard answered without one
    # the head sees its 2 workers: the dashboard's REST API on the host's loopback, and
    # `ray status` in the head's container (the autoscaler's view lags by a few seconds)
    deadline, nodes, status = time.monotonic() + 120, [], ""
    while time.monotonic() < deadline:
        try:
            data = _get_json(url, token)["data"]["result"]["result"]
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
    job = dc(
        "run",
        "--rm",
        "launcher",
        "python",
        "launch.py",
        "train",
        "--address",
        "ray://ray-head:10001",
        "--method",
        "rl-scratch",
        "--patients",
        "adult#001",
        "--preset",
        "smoke",
        "--epochs",
        "3",
        "--collectors",
        "2",
        "--evaluators",
        "1",
        "--quiet",
        "--out",
        "/runs/smoke",
        timeout=900,
        check=False,
    )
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
    print(
        f"smoke job through compose: {seconds:.0f} s, test risk "
        f"{summary['patients']['adult#001']['rl-scratch']['risk_median']:.2f}"
    )


@pytest.mark.ray
@pytest.mark.slow
def test_a_compose_job_outlives_its_head(cluster):
    """`docker compose kill ray-head` mid-run, `up -d ray-head` 5 s later: the launcher (a Ray
    Client of the head) loses its cluster, keeps its state, waits for the head at the same
    address, and resumes by itself once the workers (restart: unless-stopped) have rejoined;
    every epoch's record once, the records written before the loss unchanged."""
    import subprocess as sp

    dc, runs = cluster["dc"], cluster["runs"]
    out = runs / "headloss"
    epochs = 8
    launcher = sp.Popen(
        cluster["base"]
        + [
            "run",
            "--rm",
            "-T",
            "launcher",
            "python",
            "launch.py",
            "train",
            "--address",
            "ray://ray-head:10001",
            "--method",
            "rl-scratch",
            "--patients",
            "adult#001",
            "--preset",
            "smoke",
            "--epochs",
            str(epochs),
            "--collectors",
            "1",
            "--evaluators",
            "1",
            "--quiet",
            "--reconnect-minutes",
            "10",
            "--out",
            "/runs/headloss",
        ],
        env=cluster["env"],
        cwd=ROOT,
        stdout=sp.PIPE,
        stderr=sp.PIPE,
        text=True,
    )
    records = out / "adult001" / "restart_0" / "epochs.json"
    try:
        deadline = time.monotonic() + 600
        before: list = []
        while len(before) < 2:
            assert launcher.poll() is None, launcher.communicate()
            assert time.monotonic() < deadline, "no two epochs within 10 minutes"
            time.sleep(1)
            try:
                before = json.loads(records.read_text())
            except (FileNotFoundError, ValueError):
                pass
        t_kill = time.monotonic()
        dc("kill", "ray-head", timeout=120)
        time.sleep(5)
        dc("up", "-d", "--no-build", "ray-head", timeout=300)
        stdout, stderr = launcher.communicate(timeout=1200)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    seconds = time.monotonic() - t_kill
    assert launcher.returncode == 0, stdout[-3000:] + stderr[-3000:]
    assert "lost its Ray cluster" in stderr or "ended without its result" in stderr, stderr[-3000:]
    after = json.loads(records.read_text())
    assert [r["epoch"] for r in after] == list(range(epochs))  # every epoch once
    assert after[: len(before)] == before  # none rewritten
    print(f"compose head loss: the job finished {seconds:.0f} s after the head was killed")
