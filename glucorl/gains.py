"""The gains file: PID and PID-MA gains per patient (``glucorl tune pid --out gains.csv``, read
back with ``--pid-gains``), a CSV ``patient,kp,ki,kd`` with optionally ``kp_ma,ki_ma,kd_ma``
(the PID-MA gains). Reading it needs only the names it may give (a
:class:`~glucorl.patients.PatientTable`'s), so it sits below the patients table and the tuner
(:mod:`glucorl.tuning`) that writes it.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Collection, Sequence
from pathlib import Path

from glucorl.io import atomic_write_csv
from glucorl.validation import finite_float

#: the gains file's columns: PID gains, then optionally PID-MA gains
FILE_COLUMNS = ("patient", "kp", "ki", "kd", "kp_ma", "ki_ma", "kd_ma")
#: gains-file column triples per Patient field (``Patient.pid``, ``Patient.pid_ma``)
FILE_TRIPLES = {"pid": ("kp", "ki", "kd"), "pid_ma": ("kp_ma", "ki_ma", "kd_ma")}


class GainsFileError(ValueError):
    """A gains file that cannot be used; the message names the file, line and column."""


# ------------------------------------------------------------------------------ gains file
def read_gains(
    path: str | Path, known: Collection[str], listed: Sequence[str] = ()
) -> dict[str, dict[str, tuple[float, float, float]]]:
    """The gains of a gains file: ``{patient: {"pid": (kp, ki, kd), "pid_ma": (kp, ki, kd)}}``
    (the keys are :class:`~glucorl.patients.Patient`'s fields; a triple the file leaves
    empty for a patient is absent). The file is a CSV with the header ``patient,kp,ki,kd``
    and optionally ``kp_ma,ki_ma,kd_ma`` (at least one whole triple); per row all three cells
    of a triple or none. Checked: known columns, each once; the patient one of ``known`` (the
    names of a :class:`~glucorl.patients.PatientTable`; ``listed``: those an error shows,
    default ``known``) and given once; every gain a finite number <= 0 (the gains act on
    e = setpoint − CGM). :class:`GainsFileError` (a ValueError) names the line and column of
    the first problem."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise GainsFileError(
            f"cannot read gains file {str(path)!r}: {exc.strerror if isinstance(exc, OSError) else exc}"
        ) from None
    return parse_gains(text, known, listed, str(path))


def parse_gains(
    text: str, known: Collection[str], listed: Sequence[str] = (), source: str = "gains file"
) -> dict[str, dict[str, tuple[float, float, float]]]:
    """:func:`read_gains` of a gains file's CSV ``text``."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not any(c.strip() for c in rows[0]):
        raise GainsFileError(f"{source}: empty file (expected the header patient,kp,ki,kd)")
    header = [c.strip() for c in rows[0]]
    if header[0] != "patient":
        raise GainsFileError(f"{source}: line 1: the first column must be patient (found {header[0]!r})")
    for col in header:
        if col not in FILE_COLUMNS:
            raise GainsFileError(
                f"{source}: line 1: unknown column {col!r}; the columns are {', '.join(FILE_COLUMNS)}"
            )
        if header.count(col) > 1:
            raise GainsFileError(f"{source}: line 1: column {col!r} appears twice")
    triples = {}
    for key, cols in FILE_TRIPLES.items():
        present = [c in header for c in cols]
        if any(present) and not all(present):
            raise GainsFileError(
                f"{source}: line 1: missing column {cols[present.index(False)]!r} "
                f"(give all of {', '.join(cols)} or none)"
            )
        if all(present):
            triples[key] = cols
    if not triples:
        raise GainsFileError(
            f"{source}: line 1: no gain columns (expected kp,ki,kd and/or kp_ma,ki_ma,kd_ma)"
        )
    out: dict[str, dict[str, tuple[float, float, float]]] = {}
    for line, cells in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise GainsFileError(f"{source}: line {line}: {len(cells)} values for {len(header)} columns")
        row = dict(zip(header, (c.strip() for c in cells)))
        name = row["patient"]

        def bad(col: str, why: str) -> GainsFileError:
            return GainsFileError(f"{source}: line {line} ({name or 'no name'}), column {col!r}: {why}")

        if name not in known:
            shown = list(listed or known)
            shown = ", ".join(shown[:8]) + (", …" if len(shown) > 8 else "")
            raise bad(
                "patient",
                f"unknown patient {name!r} (known: {shown}; a patients file's patients need --patients-file)",
            ) from None
        if name in out:
            raise bad("patient", f"{name!r} appears twice in the file")
        entry: dict[str, tuple[float, float, float]] = {}
        for key, cols in triples.items():
            given = [bool(row[c]) for c in cols]
            if not any(given):
                continue
            if not all(given):
                raise bad(cols[given.index(False)], f"give all of {', '.join(cols)} or none")
            values = []
            for c in cols:
                try:
                    v = finite_float(row[c])
                except ValueError as exc:
                    raise bad(c, str(exc)) from None
                if v > 0:
                    raise bad(c, f"{v:g} > 0: PID gains act on e = setpoint - CGM and are <= 0")
                values.append(v)
            entry[key] = tuple(values)
        if not entry:
            raise bad(next(iter(triples.values()))[0], "no gains on this line")
        out[name] = entry
    if not out:
        raise GainsFileError(f"{source}: no patient rows under the header")
    return out


def write_gains(path: str | Path, gains: dict[str, dict[str, Sequence[float]]]) -> Path:
    """Write ``{patient: {"pid": (kp, ki, kd), "pid_ma": (kp, ki, kd)}}`` (either key may be
    missing) as a gains file, atomically (:func:`glucorl.io.atomic_write_csv`). The PID-MA
    columns are written when any patient has PID-MA gains; numbers are written exactly (the
    file reads back to the same floats)."""
    keys = [k for k in FILE_TRIPLES if any(k in g for g in gains.values())]
    if not keys:
        raise ValueError("no gains to write")
    header = ["patient", *(c for k in keys for c in FILE_TRIPLES[k])]
    rows = []
    for name, g in gains.items():
        cells = [name]
        for k in keys:
            cells += [repr(float(v)) for v in g[k]] if k in g else ["", "", ""]
        rows.append(cells)
    return atomic_write_csv(path, header, rows)
