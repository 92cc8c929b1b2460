"""New virtual patients: the cohort generator and the steady-state solver (docs/patients.md).

By job, one module each:

- glucorl.cohort.table: the columns and rows of a patients file, :class:`CohortError`;
- glucorl.cohort.steady: the basal steady state of a patient (:func:`steady_state`,
  :func:`steady_state_kept`, :func:`insulin_rates`) and a user's file re-solved
  (:func:`resteady`, ``glucorl cohort steady``);
- glucorl.cohort.fitting: the distribution of an age group fitted to its 10 patients of
  simglucose's table, and draws from it (:func:`fit`, :func:`draw`, :func:`complete`);
- glucorl.cohort.screening: why a draw is rejected (:func:`screen`, :func:`limits`);
- glucorl.cohort.sampling: the generator, draws screened in rounds until ``n`` are accepted
  (:func:`sample`, ``glucorl cohort sample``).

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
from glucorl.cohort.sampling import Sample, sample
from glucorl.cohort.screening import (
                                    BG_HIGH,
                                    BG_LOW,
                                    GB_MARGIN,
                                    RANGE_FACTOR,
                                    SCREEN_DAYS,
                                    limits,
                                    range_reasons,
                                    screen,
                                    simulate_screen,
)
from glucorl.cohort.steady import (
                                    BASAL_TARGETS,
                                    DERIVED,
                                    RATES,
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
    "BASAL_TARGETS", "BG_HIGH", "BG_LOW", "DERIVED", "FRACTIONS", "FUNDAMENTAL", "GB_MARGIN",
    "RANGE_FACTOR", "RATES", "SAMPLE_COLUMNS", "SCREEN_DAYS", "SIGNIFICANT", "SIMGLUCOSE_COLUMNS",
    "X0", "CohortError", "GroupFit", "Resolved", "Sample", "basal_rate", "complete", "draw", "fit",
    "insulin_rates", "limits", "patient_row", "patients_csv", "range_reasons", "resteady", "sample",
    "screen", "shrunk_correlation", "simulate_screen", "steady_state", "steady_state_kept",
]
