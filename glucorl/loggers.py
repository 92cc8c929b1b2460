"""Experiment loggers of a training job: TorchRL's (``torchrl.record.loggers.get_logger``),
one per run, each given the same scalars of every epoch record (validation figures, losses,
α, updates/s; rl-pop's validation risk per patient as ``val_risk_by_patient/PATIENT``).

    tensorboard   RUN/tensorboard/          (the default)
    csv           RUN/csv/scalars/NAME.csv  (one file of ``epoch,value`` lines per scalar)
    mlflow        JOB/mlruns/               one MLflow experiment per run (``pip install glucorl[mlflow]``)
    wandb         JOB/wandb/                one W&B run per run, grouped by the job's folder name
                                            (``pip install glucorl[wandb]``; ``WANDB_MODE=offline``
                                            without an account)
    none          no logger (the records are in epochs.json either way)
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

LOGGERS = ("tensorboard", "csv", "mlflow", "wandb", "none")
#: the Python package each logger needs, and the extra that installs it
NEEDS = {
    "tensorboard": ("tensorboard", None),
    "csv": (None, None),
    "mlflow": ("mlflow", "mlflow"),
    "wandb": ("wandb", "wandb"),
    "none": (None, None),
}


def check(kind: str) -> None:
    """Refuse an unknown logger, or one whose package is not installed (ValueError, one line)."""
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; valid: {', '.join(LOGGERS)}")
    package, extra = NEEDS[kind]
    if package and importlib.util.find_spec(package) is None:
        hint = f"pip install 'glucorl[{extra}]'" if extra else f"pip install {package}"
        raise ValueError(f"--logger {kind} needs the {package} package: {hint}")


def open_logger(kind: str, job: Path, run: Path, name: str):
    """The TorchRL logger of one run (folder ``run`` of the job in ``job``, called ``name``),
    or None for ``none``."""
    from torchrl.record.loggers import get_logger

    if kind == "none":
        return None
    if kind in ("tensorboard", "csv"):
        return get_logger(kind, str(run), kind)
    if kind == "mlflow":
        return get_logger(kind, str(job / "mlruns"), name)
    return get_logger(kind, str(job / "wandb"), name, wandb_kwargs={"project": "glucorl", "group": job.name})


def scalars(record: dict[str, Any]) -> dict[str, float]:
    """The finite numbers of an epoch record (not the epoch itself); a dict of numbers (per
    patient) as ``key/sub``."""
    flat: dict[str, Any] = {}
    for key, v in record.items():
        if isinstance(v, dict):
            flat.update({f"{key}/{sub}": x for sub, x in v.items()})
        else:
            flat[key] = v
    return {
        k: float(v)
        for k, v in flat.items()
        if k != "epoch" and isinstance(v, (int, float)) and math.isfinite(float(v))
    }


def log_record(logger, record: dict[str, Any]) -> None:
    """Every scalar of one epoch record, at step = its epoch."""
    for key, value in scalars(record).items():
        logger.log_scalar(key, value, step=record["epoch"])
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "flush"):  # TensorBoard: on disk at every epoch
        experiment.flush()


def close(logger) -> None:
    """Close a run's logger (its files, its TensorBoard writer)."""
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "close"):
        experiment.close()
    for f in getattr(experiment, "files", {}).values():  # the CSV experiment's open files
        f.close()
