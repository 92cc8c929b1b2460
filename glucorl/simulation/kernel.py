"""CPU fast path: the C kernel `_kernel.c`, compiled at first use and loaded with ctypes.

A plain eager loop of small torch ops makes one pass over memory per operation; the C kernel
keeps a tile of 64 rows in cache for a whole chunk of minutes and vectorises over rows
(AVX2/AVX-512 where the CPU has them). It is compiled once per machine with the system C
compiler (``cc``/``gcc``; ``$CC`` overrides) into ``$GLUCORL_CACHE`` (default
``~/.cache/glucorl``), keyed by the source, the flags and the CPU's feature flags, in about a
second. If no compiler is found, :func:`available` is False and the simulator falls back to
the torch implementation of :mod:`glucorl.simulation.model`.

Threads: OpenMP, as many as torch's intra-op threads unless a call asks for a number
(``torch.get_num_threads()``: ``OMP_NUM_THREADS``, which Ray sets from an actor's ``num_cpus``,
or ``torch.set_num_threads``); batches of fewer than 8 tiles of 64 rows run on the calling
thread alone (:func:`threads`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch
from torch import Tensor

_HERE = Path(__file__).parent
_SOURCES = (_HERE / "_kernel.c", _HERE / "_kernel.h")
# -ffast-math lets gcc call glibc's vector tanh (libmvec); inputs are validated in Python.
# It is given when compiling only: linking with it would pull in crtfastmath.o, which turns
# on flush-to-zero for the whole process (numpy, torch and hypothesis would notice).
_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp", "-fPIC"]
_LINK = ["-shared", "-fopenmp"]
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_error: str | None = None


def _cpu_key() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return os.uname().machine


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def _build() -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set $CC)")
    digest = hashlib.sha256()
    for src in _SOURCES:
        digest.update(src.read_bytes())
    digest.update(" ".join([cc, *_FLAGS, *_LINK, _cpu_key()]).encode())
    cache = Path(os.environ.get("GLUCORL_CACHE", Path.home() / ".cache" / "glucorl"))
    target = cache / f"kernel-{digest.hexdigest()[:16]}.so"
    if not target.exists():
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
        os.close(fd)
        obj = tmp[:-3] + ".o"
        try:
            for cmd in (
                [cc, *_FLAGS, f"-I{_HERE}", "-c", str(_SOURCES[0]), "-o", obj],
                [cc, *_LINK, obj, "-o", tmp, "-lm"],
            ):
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    raise RuntimeError(f"compiling the simulator kernel failed: {proc.stderr.strip()}")
            os.replace(tmp, target)  # atomic: concurrent workers never load a half-written file
        finally:
            for leftover in (obj, tmp):
                if os.path.exists(leftover):
                    os.unlink(leftover)
    lib = ctypes.CDLL(str(target))
    for suffix, real in (("f64", ctypes.c_double), ("f32", ctypes.c_float)):
        fn = getattr(lib, f"glucorl_advance_{suffix}")
        fn.restype = None
        fn.argtypes = (
            [ctypes.c_long, ctypes.c_int, ctypes.c_int, real] + [ctypes.c_void_p] * 7 + [ctypes.c_int]
        )
    lib.glucorl_threads.restype = ctypes.c_int
    lib.glucorl_threads.argtypes = [ctypes.c_long, ctypes.c_int]
    return lib


def load() -> ctypes.CDLL:
    """The compiled kernel; raises RuntimeError with the compiler's message if it cannot be built."""
    global _lib, _error
    with _lock:
        if _lib is None and _error is None:
            try:
                _lib = _build()
            except (RuntimeError, OSError) as exc:
                _error = str(exc)
        if _lib is None:
            raise RuntimeError(_error)
        return _lib


def available() -> bool:
    """Whether the C kernel can be used on this machine."""
    try:
        load()
        return True
    except RuntimeError:
        return False


def threads(batch: int, requested: int | None = None) -> int:
    """OpenMP threads :func:`advance` runs a batch of ``batch`` rows on when asked for
    ``requested`` (default: torch's intra-op threads)."""
    asked = torch.get_num_threads() if requested is None else requested
    return load().glucorl_threads(batch, asked)


def advance(
    x: Tensor,
    eat: Tensor,
    params: Tensor,
    meal: Tensor,
    insulin: Tensor,
    substeps: int,
    dbar_scale: float,
    threads: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Advance ``meal.shape[0]`` minutes in place, on ``threads`` OpenMP threads (default:
    torch's intra-op threads; rows are split between threads, results do not depend on it).

    x [13, B], eat [4, B] (plate, last_cho, last_qsto, last_food), params [31, B],
    meal [M, B] (g put on the plate), insulin [M, B] (U/min): contiguous CPU tensors of one
    dtype (float64 or float32). Updates ``x`` and ``eat``; returns (bg [M, B] in mg/dL after
    each minute, cho [M, B] in g/min eaten each minute).
    """
    lib = load()
    dtype = x.dtype
    for t in (x, eat, params, meal, insulin):
        if t.device.type != "cpu" or t.dtype != dtype or not t.is_contiguous():
            raise ValueError("kernel.advance needs contiguous CPU tensors of one dtype")
    minutes, batch = meal.shape
    bg = torch.empty((minutes, batch), dtype=dtype)
    cho = torch.empty((minutes, batch), dtype=dtype)
    fn = lib.glucorl_advance_f64 if dtype == torch.float64 else lib.glucorl_advance_f32
    fn(
        batch,
        minutes,
        substeps,
        dbar_scale,
        x.data_ptr(),
        eat.data_ptr(),
        params.data_ptr(),
        meal.data_ptr(),
        insulin.data_ptr(),
        bg.data_ptr(),
        cho.data_ptr(),
        torch.get_num_threads() if threads is None else threads,
    )
    return bg, cho
