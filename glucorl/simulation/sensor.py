"""CGM sensor (protocol §3) and insulin pump limits.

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
from numpy.random.bit_generator import ISeedSequence
from scipy.interpolate import interp1d

_NOISE_BLOCK = 10  # 15-minute values per block (simglucose's PRECOMPUTE)
_NOISE_DT = 15.0  # minutes between AR(1) values (MDL_SAMPLE_TIME)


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
            r["Name"],
            float(r["PACF"]),
            float(r["gamma"]),
            float(r["lambda"]),
            float(r["delta"]),
            float(r["xi"]),
            int(float(r["sample_time"])),
            float(r["min"]),
            float(r["max"]),
        )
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


class TiledNoise:
    """The CGM noise of ``copies`` copies of a stream's rows (row c·n + i reads what row i of
    ``base``, n rows, reads): the noise of a batch whose copies of the same rollouts run on
    together (:meth:`~glucorl.simulation.simulator.Simulator.tiled`), drawn once for all the
    copies rather than once per row. The copies' rows cannot be reset or loaded into."""

    def __init__(self, base: NoiseStream, copies: int):
        self.base, self.copies, self.spec = base, int(copies), base.spec
        self.rows = len(base._start)

    def readings(self, k: np.ndarray) -> np.ndarray:
        """:meth:`NoiseStream.readings` for every row of the copies: per-row indices (``k``
        [B] or [B, n]) are the same in every copy (ValueError if not), [1, n] shared ones."""
        k = np.asarray(k, dtype=np.int64)
        if k.ndim and len(k) == self.rows * self.copies and not (k.ndim == 2 and len(k) == 1):
            per_copy = k.reshape(self.copies, self.rows, *k.shape[1:])
            if not (per_copy == per_copy[:1]).all():
                raise ValueError("the copies of a tiled batch read the same reading indices")
            k = per_copy[0]
        out = self.base.readings(k)
        return np.tile(out, (self.copies,) + (1,) * (out.ndim - 1))

    def window(self) -> np.ndarray:
        return np.tile(self.base.window(), (self.copies, 1))

    def reset_rows(self, rows, seeds) -> None:
        raise ValueError("the rows of a tiled batch cannot be reset (its copies share their noise)")

    def load_rows(self, rows, other) -> None:
        raise ValueError("rows cannot be loaded into a tiled batch (its copies share their noise)")


@dataclass(frozen=True)
class PumpSpec:
    """Insulin pump limits (U/min). simglucose's pumps also round to increments; the paper's
    environment does not, so rounding is off unless ``round_to_increment`` is set."""

    name: str
    min_rate: float = 0.0
    max_rate: float = 30.0
    increment: float = 0.05  # pmol/min, as simglucose's pump table
    round_to_increment: bool = False


def get_pump(name: str = "insulet") -> PumpSpec:
    with resources.files("glucorl.data").joinpath("pump_params.csv").open(newline="") as fh:
        rows = {r["Name"].lower(): r for r in csv.DictReader(fh)}
    if name.lower() not in rows:
        raise ValueError(f"unknown pump {name!r}; valid: {', '.join(sorted(rows))}")
    r = rows[name.lower()]
    return PumpSpec(r["Name"], float(r["min_basal"]), float(r["max_basal"]), float(r["inc_basal"]))


class _Unseeded(ISeedSequence):
    """Zeros as the initial state of an MT19937 that is seeded right after (see legacy_rng)."""

    def generate_state(self, n_words: int, dtype=np.uint32) -> np.ndarray:
        return np.zeros(n_words, dtype)


def legacy_rng(seed: int, rng: np.random.RandomState | None = None) -> np.random.RandomState:
    """``numpy.random.RandomState(seed)`` (the same stream), made in a third of the time, or
    ``rng`` re-seeded in place: RandomState(seed) first seeds a new MT19937 from OS entropy
    through a SeedSequence, then re-seeds it from ``seed``; this skips the first seeding."""
    if rng is None:
        rng = np.random.RandomState(np.random.MT19937(_Unseeded()))
    rng.seed(int(seed))
    return rng


class NoiseStream:
    """CGM noise of a batch of rollouts, produced block by block from each row's own
    ``RandomState(seed)`` (same values as :func:`noise`), so memory does not grow with the
    rollout's length. ``readings(k)`` gives the noise of reading index k per row (k only
    moves forward, as time does). The buffer is time-major, [L, B]: the rows' noise of one
    reading index is one contiguous row of it, what a batch on one clock reads."""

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
            self._start = np.zeros(n, dtype=np.int64)  #: reading index of each row's buffer[0]
            self._buf = np.zeros((self._BLOCKS * self.per_block, n))
        if not self.spec.noise:
            return
        rows = np.asarray(rows)
        for r, s in zip(rows, seeds):
            self._rng[r] = legacy_rng(s, self._rng[r])
            self._e[r] = self._rng[r].randn()
        self._carry[rows] = self._johnson(self._e[rows])
        self._start[rows] = 0
        self._buf[:, rows] = self._blocks(rows, self._BLOCKS).T

    def load_rows(self, rows: np.ndarray, other: NoiseStream) -> None:
        """Continue ``other``'s streams (all its rows, in order) in ``rows`` of this one."""
        if not self.spec.noise:
            return
        for stream, ref in ((self, other), (other, self)):
            short = len(ref._buf) - len(stream._buf)
            if short > 0:  # equal buffer lengths: grow the shorter one
                n = len(stream._start)
                stream._buf = np.concatenate(
                    [stream._buf, stream._blocks(np.arange(n), short // self.per_block).T]
                )
                stream._BLOCKS = ref._BLOCKS
        for dst, src in zip(rows, range(len(other._start))):
            self._rng[dst] = copy.deepcopy(other._rng[src])
        for attr in ("_e", "_carry", "_start"):
            getattr(self, attr)[rows] = getattr(other, attr)
        self._buf[:, rows] = other._buf

    def _johnson(self, e: np.ndarray) -> np.ndarray:
        s = self.spec
        return s.xi + s.lam * np.sinh((e - s.gamma) / s.delta)

    def _blocks(self, rows: np.ndarray, n_blocks: int, one_by_one: bool = False) -> np.ndarray:
        """The next ``n_blocks`` blocks of readings of ``rows`` [rows, n_blocks·per_block].
        ``one_by_one``: interpolate each block in a product of its own, as a block drawn alone
        is (a product over several blocks rounds differently in the last bit)."""
        draws = np.stack([self._rng[r].randn(n_blocks * _NOISE_BLOCK) for r in rows], axis=1)
        e = np.empty_like(draws)  # [draws, rows]: one contiguous row per step
        prev = self._e[rows]
        for j in range(len(draws)):
            prev = self.spec.pacf * (prev + draws[j])
            e[j] = prev
        self._e[rows] = prev
        e = e.T
        eps = self._johnson(e).reshape(len(rows), n_blocks, _NOISE_BLOCK)
        first = np.concatenate([self._carry[rows, None], eps[:, :-1, -1]], axis=1)
        blocks = np.concatenate([first[:, :, None], eps], axis=2)  # [rows, n_blocks, 11]
        self._carry[rows] = eps[:, -1, -1]
        if one_by_one:
            blocks = blocks.reshape(-1, 1, _NOISE_BLOCK + 1)
        return (blocks @ self._w.T).reshape(len(rows), -1)

    def window(self) -> np.ndarray:
        """The buffered readings [B, L] (a view), valid for rows that have not advanced
        (start 0)."""
        return self._buf.T

    def readings(self, k: np.ndarray) -> np.ndarray:
        """Noise (mg/dL) of reading indices ``k`` for every row: ``k`` [B] or [B, n] per row
        gives that shape, [1, n] the same n indices for every row (rows on one clock) [B, n]."""
        k = np.asarray(k, dtype=np.int64)
        B = len(self._start)
        shared = k.ndim == 2 and len(k) == 1
        shape = (B, k.shape[1]) if shared else k.shape
        if not self.spec.noise or k.size == 0:  # no reading due (a step shorter than sample_time)
            return np.zeros(shape)
        k2 = k.reshape(len(k), -1)
        if shared and self._start.min() == self._start.max():  # one row of the buffer per index
            at = k2[0] - self._start[0]
            if at.min() >= 0 and at.max() < len(self._buf):
                return self._buf[at].T
        k2 = np.broadcast_to(k2, (B, k2.shape[1]))
        at = k2 - self._start[:, None]
        if at.min() < 0:
            raise ValueError("CGM noise is read forward only; reset the row first")
        if at.max() >= len(self._buf):
            self._move(k2.min(1), k2.max(1))
            at = k2 - self._start[:, None]
        return self._buf[at, np.arange(B)[:, None]].reshape(shape)

    def _move(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Make every row's readings lo … hi (indices, [B]) available: a row that reads past
        its buffer drops the whole blocks before lo and draws as many new ones (one by one:
        the values a row's stream gives never depend on when it was read); if one row needs
        more readings than a buffer holds, every row's buffer grows first."""
        P = self.per_block
        over = np.nonzero(hi >= self._start + len(self._buf))[0]
        drop = (lo[over] - self._start[over]) // P
        short = int((hi[over] - self._start[over] - drop * P).max()) + 1 - len(self._buf)
        if short > 0:
            extra = -(-short // P)
            self._buf = np.concatenate([self._buf, self._blocks(np.arange(len(lo)), extra).T])
            self._BLOCKS += extra
        for d in np.unique(drop[drop > 0]).tolist():
            rows = over[drop == d]
            cols = slice(None) if len(rows) == len(lo) else rows  # all rows: no fancy copy
            keep = len(self._buf) - d * P
            self._buf[:keep, cols] = self._buf[d * P :, cols]
            self._buf[keep:, cols] = self._blocks(rows, d, True).T
            self._start[rows] += d * P
