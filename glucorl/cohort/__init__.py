"""New virtual patients: the cohort generator and the steady-state solver (docs/patients.md).

By job, one module each:

- glucorl.cohort.table: the columns and rows of a patients file, :class:`CohortError`;
- glucorl.cohort.steady: the basal steady state of a patient (:func:`steady_state`,
  :func:`steady_state_kept`, :func:`insulin_rates`) and a user's file re-solved
  (:func:`resteady`, ``glucorl cohort steady``);
- glucorl.cohort.fitting: the distribution of an age group fitted to its 10 patients of
  simglucose's table, and draws from it (:func:`fit`, :func:`draw`, :func:`complete`);
- glucorl.cohort.screening: why a draw is rejected, by a rule written as data
  (:class:`ScreenBounds`, :data:`SCREENS`; :func:`screen`, :func:`limits`);
- glucorl.cohort.sampling: the generator, draws screened in rounds until ``n`` are accepted,
  with the record of the rejected ones (:func:`sample`, ``glucorl cohort sample``).

Every public name of them is a name of this package too (``cohort.sample``,
``cohort.steady_state``, ...).
"""

from __future__ import annotations

from glucorl.cohort.fitting import (
    FRACTIONS,
    FUNDAMENTAL,
    SIGNIFICANT,
    GroupFit,
    complete,
    draw,
    fit,
    shrunk_correlation,
)
from glucorl.cohort.sampling import REJECTED_COLUMNS, Rejection, Sample, sample
from glucorl.cohort.screening import (
    DAY_CHECKS,
    SCREENS,
    Failure,
    ScreenBounds,
    limits,
    range_failures,
    range_reasons,
    screen,
    simulate_days,
    steady_failures,
)
from glucorl.cohort.steady import (
    BASAL_TARGETS,
    DERIVED,
    RATES,
    NoSteadyState,
    Resolved,
    insulin_rates,
    resteady,
    steady_state,
    steady_state_kept,
)
from glucorl.cohort.table import (
    SAMPLE_COLUMNS,
    SIMGLUCOSE_COLUMNS,
    X0,
    CohortError,
    basal_rate,
    patient_row,
    patients_csv,
)

__all__ = [
    "BASAL_TARGETS",
    "DAY_CHECKS",
    "DERIVED",
    "FRACTIONS",
    "FUNDAMENTAL",
    "RATES",
    "REJECTED_COLUMNS",
    "SAMPLE_COLUMNS",
    "SCREENS",
    "SIGNIFICANT",
    "SIMGLUCOSE_COLUMNS",
    "X0",
    "CohortError",
    "Failure",
    "GroupFit",
    "NoSteadyState",
    "Rejection",
    "Resolved",
    "Sample",
    "ScreenBounds",
    "basal_rate",
    "complete",
    "draw",
    "fit",
    "insulin_rates",
    "limits",
    "patient_row",
    "patients_csv",
    "range_failures",
    "range_reasons",
    "resteady",
    "sample",
    "screen",
    "shrunk_correlation",
    "simulate_days",
    "steady_failures",
    "steady_state",
    "steady_state_kept",
]
