"""CGM sensor (SPEC §3) and insulin pump limits.

Noise is simglucose's (``sensor/noise_gen.py``): e0 ~ N(0,1), then e <- PACF·(e + N(0,1))
every 15 minutes, mapped through the Johnson SU transform xi + lambda·sinh((e - gamma)/delta),
produced in blocks of 10 (the last value carried into the next block) and interpolated with
a cubic spline onto the sensor's sampling grid. Each rollout's noise comes from its own
``numpy.random.RandomState(seed)``, drawn in simglucose's order, so a seed gives the same
noise as simglucose's ``CGMSensor.withName(..., seed=seed)``.

A reading is taken every ``sample_time`` minutes (t mod sample_time = 0) and held in between:
reading = clip(Gsub + noise, min, max) (mg/dL).
"""
from __future__ import annotations

import copy
import csv
from dataclasses import dataclass, replace
from functools import lru_cache
from importlib import resources

import numpy as np
from scipy.interpolate import interp1d

_NOISE_BLOCK = 10   # 15-minute values per block (simglucose's PRECOMPUTE)
_NOISE_DT = 15.0    # minutes between AR(1) values (MDL_SAMPLE_TIME)


@dataclass(frozen=True)
class SensorSpec:
    """A CGM sensor: Johnson SU noise parameters, sampling period (min), clip range (mg/dL).

    ``noise=False`` gives a noise-free sensor with the same sampling and clipping.
    """

    name: str
    pacf: float = 0.7
    gamma: float = -0.5444
    lam: float = 15.9574
    delta: float = 1.6898
    xi: float = -5.47
    sample_time: int = 3
    min: float = 39.0
    max: float = 600.0
    noise: bool = True


@lru_cache(maxsize=1)
def _simglucose_sensors() -> dict[str, SensorSpec]:
    with resources.files("glucorl.data").joinpath("sensor_params.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {
        r["Name"].lower(): SensorSpec(
            r["Name"], float(r["PACF"]), float(r["gamma"]), float(r["lambda"]),
            float(r["delta"]), float(r["xi"]), int(float(r["sample_time"])),
            float(r["min"]), float(r["max"]))
        for r in rows
    }


def sensor_names() -> list[str]:
    return ["dexcom", "dexcom-simglucose", "guardianrt", "navigator", "none"]


def get_sensor(name: str) -> SensorSpec:
    """A sensor by name.

    ``dexcom``: the paper's sensor (Dexcom noise and 3-minute sampling, clipped to [40, 400]);
    ``dexcom-simglucose``, ``guardianrt``, ``navigator``: simglucose 0.2.11's settings;
    ``none``: noise-free readings of Gsub every minute, unclipped.
    """
    key = name.lower()
    table = _simglucose_sensors()
    if key == "dexcom":
        return replace(table["dexcom"], name="Dexcom[40,400]", min=40.0, max=400.0)
    if key == "dexcom-simglucose":
        return table["dexcom"]
    if key in table:
        return table[key]
    if key == "none":
        return SensorSpec("none", sample_time=1, min=0.0, max=float("inf"), noise=False)
    raise ValueError(f"unknown sensor {name!r}; valid: {', '.join(sensor_names())}")


@lru_cache(maxsize=8)
def _interp_matrix(sample_time: int) -> np.ndarray:
    """Linear map from a block's 11 15-minute values to its readings (cubic spline)."""
    t15 = np.arange(_NOISE_BLOCK + 1) * _NOISE_DT
    nsample = int(np.floor(_NOISE_BLOCK * _NOISE_DT / sample_time)) + 1
    t = np.arange(nsample) * float(sample_time)
    eye = np.eye(_NOISE_BLOCK + 1)
    # interp1d is linear in the data: interpolating unit vectors gives the weights.
    w = interp1d(t15, eye, kind="cubic", axis=0)(t)  # [nsample, 11]
    return w[1:]  # simglucose drops the first point of every block


def noise(spec: SensorSpec, seeds: np.ndarray | list[int], n_readings: int) -> np.ndarray:
    """CGM noise (mg/dL) of the first ``n_readings`` readings of each rollout, [len(seeds), n].

    Reading k is taken at minute k·sample_time; reading 0 is the one at the start.
    """
    if not spec.noise:
        return np.zeros((len(seeds), n_readings))
    per_block = _interp_matrix(spec.sample_time).shape[0]
    stream = NoiseStream(spec, seeds, blocks=-(-n_readings // per_block))
    return stream.window()[:, :n_readings]


@dataclass(frozen=True)
class PumpSpec:
    """Insulin pump limits (U/min). simglucose's pumps also round to increments; the paper's
    environment does not, so rounding is off unless ``round_to_increment`` is set."""

    name: str
    min_rate: float = 0.0
    max_rate: float = 30.0
    increment: float = 0.05      # pmol/min, as simglucose's pump table
    round_to_increment: bool = False


def get_pump(name: str = "insulet") -> PumpSpec:
    with resources.files("glucorl.data").joinpath("pump_params.csv").open(newline="") as fh:
        rows = {r["Name"].lower(): r for r in csv.DictReader(fh)}
    if name.lower() not in rows:
        raise ValueError(f"unknown pump {name!r}; valid: {', '.join(sorted(rows))}")
    r = rows[name.lower()]
    return PumpSpec(r["Name"], float(r["min_basal"]), float(r["max_basal"]),
                    float(r["inc_basal"]))


class NoiseStream:
    """CGM noise of a batch of rollouts, produced block by block from each row's own
    ``RandomState(seed)`` (same values as :func:`noise`), so memory does not grow with the
    rollout's length. ``readings(k)`` gives the noise of reading index k per row (k only
    moves forward, as time does)."""

    def __init__(self, spec: SensorSpec, seeds: np.ndarray | list[int], blocks: int = 10):
        self.spec = spec
        self._BLOCKS = max(2, blocks)  # blocks held (and generated per refill)
        self._w = _interp_matrix(spec.sample_time) if spec.noise else np.zeros((1, 1))
        self.per_block = self._w.shape[0]
        self.reset_rows(np.arange(len(seeds)), np.asarray(seeds), _init=True)

    def reset_rows(self, rows: np.ndarray, seeds: np.ndarray, _init: bool = False) -> None:
        n = len(seeds) if _init else None
        if _init:
            self._rng = [None] * n
            self._e = np.zeros(n)
            self._carry = np.zeros(n)
            self._start = np.zeros(n, dtype=np.int64)
            self._buf = np.zeros((n, self._BLOCKS * self.per_block))
        if not self.spec.noise:
            return
        rows = np.asarray(rows)
        for r, s in zip(rows, seeds):
            self._rng[r] = np.random.RandomState(int(s))
            self._e[r] = self._rng[r].randn()
        self._carry[rows] = self._johnson(self._e[rows])
        self._start[rows] = 0
        self._buf[rows] = self._blocks(rows, self._BLOCKS)

    def load_rows(self, rows: np.ndarray, other: "NoiseStream") -> None:
        """Continue ``other``'s streams (all its rows, in order) in ``rows`` of this one."""
        if not self.spec.noise:
            return
        for stream, ref in ((self, other), (other, self)):
            short = ref._buf.shape[1] - stream._buf.shape[1]
            if short > 0:  # equal buffer lengths: grow the shorter one
                n = len(stream._start)
                stream._buf = np.concatenate(
                    [stream._buf, stream._blocks(np.arange(n), short // self.per_block)], 1)
                stream._BLOCKS = ref._BLOCKS
        for dst, src in zip(rows, range(len(other._start))):
            self._rng[dst] = copy.deepcopy(other._rng[src])
        for attr in ("_e", "_carry", "_start", "_buf"):
            getattr(self, attr)[rows] = getattr(other, attr)

    def _johnson(self, e: np.ndarray) -> np.ndarray:
        s = self.spec
        return s.xi + s.lam * np.sinh((e - s.gamma) / s.delta)

    def _blocks(self, rows: np.ndarray, n_blocks: int) -> np.ndarray:
        draws = np.stack([self._rng[r].randn(n_blocks * _NOISE_BLOCK) for r in rows])
        e = np.empty_like(draws)
        prev = self._e[rows]
        for j in range(draws.shape[1]):
            prev = self.spec.pacf * (prev + draws[:, j])
            e[:, j] = prev
        self._e[rows] = prev
        eps = self._johnson(e).reshape(len(rows), n_blocks, _NOISE_BLOCK)
        first = np.concatenate([self._carry[rows, None], eps[:, :-1, -1]], axis=1)
        blocks = np.concatenate([first[:, :, None], eps], axis=2)  # [rows, n_blocks, 11]
        self._carry[rows] = eps[:, -1, -1]
        return (blocks @ self._w.T).reshape(len(rows), -1)

    def window(self) -> np.ndarray:
        """The buffered readings [B, L], valid for rows that have not advanced (start 0)."""
        return self._buf

    def readings(self, k: np.ndarray) -> np.ndarray:
        """Noise (mg/dL) of reading indices ``k`` ([B] or [B, n], int) for every row."""
        k = np.asarray(k, dtype=np.int64)
        if not self.spec.noise or k.size == 0:  # no reading due (a step shorter than sample_time)
            return np.zeros(k.shape)
        k2 = k.reshape(len(self._start), -1)
        L = self._buf.shape[1]
        if (k2.min(1) < self._start).any():
            raise ValueError("CGM noise is read forward only; reset the row first")
        span = int((k2.max(1) - self._start).max()) + 1
        if span > L:  # read far ahead at once: grow the buffer of every row
            extra = -(-(span - L) // self.per_block)
            self._buf = np.concatenate([self._buf, self._blocks(np.arange(len(k2)), extra)], 1)
            self._BLOCKS += extra
            L = self._buf.shape[1]
        need = np.nonzero(k2.max(1) >= self._start + L)[0]
        while len(need):
            # keep the last block, so readings just before the boundary stay available
            keep = self._buf[need, L - self.per_block:]
            self._buf[need] = np.concatenate([keep, self._blocks(need, self._BLOCKS - 1)], axis=1)
            self._start[need] += L - self.per_block
            need = need[k2[need].max(1) >= self._start[need] + L]
        rows = np.arange(len(k2))[:, None]
        return self._buf[rows, k2 - self._start[:, None]].reshape(k.shape)
