"""The cluster recipes (docs/cluster.md): the KubeRay RayJob manifest parses and holds what the
job needs, and every ``launch.py`` command of the doc parses with the real command line."""

import re
import shlex
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "docker" / "kuberay-rayjob.yaml"


def _parse(argv):
    """``launch.py``'s parser for ``argv`` (what main() does before it runs the command)."""
    from glucorl.cli import build_parser

    return build_parser([argv[0]]).parse_args(argv)


@pytest.fixture(scope="module")
def job():
    docs = list(yaml.safe_load_all(MANIFEST.read_text()))
    assert len(docs) == 1
    return docs[0]


def _pods(job):
    spec = job["spec"]["rayClusterSpec"]
    return [("head", spec["headGroupSpec"])] + [(g["groupName"], g) for g in spec["workerGroupSpecs"]]


def test_the_rayjob_runs_the_train_command_on_the_cluster_it_makes(job):
    assert (job["apiVersion"], job["kind"]) == ("ray.io/v1", "RayJob")
    spec = job["spec"]
    argv = shlex.split(spec["entrypoint"])
    assert argv[:2] == ["python", "/app/launch.py"]
    args = _parse(argv[2:])
    assert args.command == "train" and args.address == "auto"
    assert args.method == "rl-scratch" and args.patients == ["child#001", "adolescent#004", "adult#001"]
    head = spec["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]
    claims = {v["name"] for v in head["volumes"] if "persistentVolumeClaim" in v}
    mounts = {m["mountPath"]: m["name"] for c in head["containers"] for m in c["volumeMounts"]}
    root = next(p for p in mounts if args.out.startswith(p + "/"))
    assert mounts[root] in claims  # the job's folder outlives the cluster
    assert spec["shutdownAfterJobFinishes"] is True and spec["submissionMode"] == "K8sJobMode"
    assert spec["rayClusterSpec"]["authOptions"]["mode"] == "token"
    assert isinstance(spec["ttlSecondsAfterFinished"], int) and isinstance(spec["activeDeadlineSeconds"], int)


def test_the_image_the_ray_version_and_the_pods(job):
    import ray

    spec = job["spec"]["rayClusterSpec"]
    pin = re.search(r'"ray\[default\]==([0-9.]+)"', (ROOT / "pyproject.toml").read_text()).group(1)
    assert spec["rayVersion"] == pin == ray.__version__
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert "COPY launch.py /app/" in dockerfile  # the entrypoint's file in the image
    images = set()
    for name, group in _pods(job):
        pod = group["template"]["spec"]
        volumes = {v["name"]: v for v in pod["volumes"]}
        for c in pod["containers"]:
            images.add(c["image"])
            for m in c["volumeMounts"]:
                assert m["name"] in volumes, (name, m)
            shm = [m for m in c["volumeMounts"] if m["mountPath"] == "/dev/shm"]
            assert shm and volumes[shm[0]["name"]]["emptyDir"]["medium"] == "Memory", name
            req, lim = c["resources"]["requests"], c["resources"]["limits"]
            assert float(req["cpu"]) <= float(lim["cpu"]) and req["memory"] == lim["memory"], name
        assert all(isinstance(v, str) for v in group["rayStartParams"].values()), name
    assert len(images) == 1  # head and workers: the same image
    assert spec["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"
    ports = {
        p["name"]: p["containerPort"]
        for p in spec["headGroupSpec"]["template"]["spec"]["containers"][0]["ports"]
    }
    assert ports == {"gcs-server": 6379, "dashboard": 8265, "client": 10001}
    for g in spec["workerGroupSpecs"]:
        assert g["minReplicas"] <= g["replicas"] <= g["maxReplicas"]


def _commands(doc):
    """Every ``python launch.py ...`` command of the doc's bash blocks (continued lines joined;
    after ``ray job submit ... --`` too)."""
    text = (ROOT / "docs" / doc).read_text()
    out = []
    for block in re.findall(r"^```bash\n(.*?)^```$", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            if "python launch.py " in line:
                out.append(shlex.split(line[line.index("python launch.py ") :])[2:])
    return out


def test_every_launch_command_of_the_cluster_doc_parses():
    commands = _commands("cluster.md")
    assert len(commands) >= 4
    for argv in commands:
        args = _parse(argv)
        assert args.address is not None, argv  # every one joins a cluster
    submitted = [a for a in commands if "--preset" in a and "smoke" in a]
    assert submitted and _parse(submitted[0]).out.startswith("/")  # absolute: on the head
