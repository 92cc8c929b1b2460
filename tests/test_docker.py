"""docker/: no Docker engine here, so check what can be checked: the compose file parses and
its services, commands, ports and auth mode fit together; the launcher's command is a valid
``launch.py`` command line; the image installs what the Makefile installs."""
from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
ROOT = Path(__file__).resolve().parents[1]


def compose() -> dict:
    return yaml.safe_load((ROOT / "docker" / "docker-compose.yml").read_text())


def words(cmd) -> list[str]:
    return cmd if isinstance(cmd, list) else shlex.split(cmd)


def test_compose_services_fit_together():
    c = compose()
    assert set(c["services"]) == {"ray-head", "ray-worker", "launcher"}
    head = words(c["services"]["ray-head"]["command"])
    assert head[:3] == ["ray", "start", "--head"] and "--block" in head
    port = next(w.split("=")[1] for w in head if w.startswith("--port="))
    assert "--dashboard-port=8265" in head and "--dashboard-host=0.0.0.0" in head
    assert any(p.endswith(":8265:8265") or p == "8265:8265" for p in c["services"]["ray-head"]["ports"])
    worker = words(c["services"]["ray-worker"]["command"])
    assert f"--address=ray-head:{port}" in worker and "--block" in worker
    assert "replicas" in c["services"]["ray-worker"]["deploy"]  # scalable: --scale ray-worker=N
    for name, svc in c["services"].items():
        assert svc["environment"]["RAY_AUTH_MODE"], name           # auth mode explicit everywhere
        assert re.fullmatch(r"\d+(\.\d+)?[kmg]b", svc["shm_size"]), name   # /dev/shm for Ray
        assert svc["build"]["dockerfile"] == "docker/Dockerfile"
    assert c["services"]["launcher"]["depends_on"]["ray-head"]["condition"] == "service_healthy"


def test_launcher_command_is_a_valid_train_job_against_the_head():
    from glucorl.cli import build_parser

    c = compose()
    cmd = words(c["services"]["launcher"]["command"])
    assert cmd[:2] == ["python", "launch.py"]
    args = build_parser().parse_args(cmd[2:])
    assert args.command == "train" and args.address == "ray-head:6379"
    assert args.out.startswith("/runs/")
    mounts = [v.split(":")[1] for v in c["services"]["launcher"]["volumes"]]
    assert "/runs" in mounts  # its results land on the host


def test_image_installs_what_the_makefile_installs():
    docker = (ROOT / "docker" / "Dockerfile").read_text()
    make = (ROOT / "Makefile").read_text()
    pin = re.search(r"torch==([\d.]+)", make).group(1)
    assert f"torch=={pin}" in docker and "download.pytorch.org/whl/cpu" in docker
    assert docker.index("torch==") < docker.index("pip install --no-cache-dir .")  # torch first
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    for pattern in project["tool"]["setuptools"]["packages"]["find"]["include"]:
        pkg = pattern.rstrip("*")
        assert f"COPY {pkg} {pkg}" in docker, pkg
    assert "launch.py" in docker and "gcc" in docker  # the entry point; cc for the kernel
    py = re.search(r"FROM python:(\d+)\.(\d+)", docker).groups()
    low = re.search(r">=(\d+)\.(\d+)", project["project"]["requires-python"]).groups()
    assert tuple(map(int, py)) >= tuple(map(int, low))
