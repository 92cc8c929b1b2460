"""glucorl's simulator against simglucose 0.2.11's own consistency case, end to end.

The case is simglucose's ``tests/test_sim_engine.py::test_results_consistency`` (its
``tests/sim_results.csv``; our run of it is ``fixtures/simglucose_sim_results.csv``):
adolescent#001, ``CGMSensor.withName('Dexcom', seed=1)``, ``InsulinPump.withName('Insulet')``,
``RandomScenario(start_time=2018-01-01 00:00, seed=1)``, ``BBController()``, 2 days of
3-minute ``T1DSimEnv`` steps (961 rows). Here it runs on ``Simulator(["adolescent#001"], [1],
SimConfig(sensor="dexcom-simglucose", meals="simglucose", control_minutes=3))`` with
simglucose's basal-bolus rule written below as :class:`SimglucoseBB`.

Row semantics. simglucose's row k (Time = start + 3k min) holds BG and CGM as the means over
the patient minutes 3k-2, 3k-1, 3k (each value taken *after* that minute's step), and CHO and
insulin as the means of the inputs applied during [Time, Time + 3 min); row 0's BG/CGM are the
values at reset and the last row's CHO/insulin are NaN. glucorl's ``StepResult`` of control
step j covers minutes [3j, 3j + 3): its ``bg``/``cgm`` are the means after minutes 3j+1..3j+3
(= simglucose row j + 1) and its ``meal`` (grams put on the plate, g/min mean: simglucose's
announced CHO, not the 5 g/min ``cho`` actually eaten) and ``insulin`` are row j's inputs.
So: BG/CGM rows 1..960 = steps 0..959, row 0 = the state at minute 0; CHO/insulin rows
0..959 = steps 0..959.

Controller timing. ``BBController.policy`` sees the *previous* env step's info: ``meal`` is
the mean announced CHO of the step just done and ``CGM`` its 3-minute mean CGM. A meal
announced during step j is therefore bolused over step j + 1, ``(grams/CR + (CGM > 150)·
(CGM - 140)/CF) / 3`` U/min, with CR/CF from simglucose's ``Quest.csv``
(``glucorl/data/simglucose_quest.csv``, not the Fox et al. values of ``patients.Patient``).
In glucorl that is ``sim.last("meal")`` and ``sim.last("cgm")``. The pump rounds basal and
bolus separately to 0.05 pmol/min; glucorl's pump does not round (the paper's environment
does not), so the controller rounds. It matters: without it the basal is 2.3e-6 U/min off
and BG drifts by 0.015 mg/dL over the 2 days (see :func:`test_both_adaptations_matter`).

CGM noise order. ``T1DSimEnv.reset()`` measures at t = 0 twice: ``_reset()`` records
CGM = BG0 + n0 as row 0, then ``reset()`` measures again (n1) and that reading is what the
controller sees first and what the sensor holds over minutes 1-2; from then on the reading at
minute 3k uses n_{k+1}. glucorl's reading k at minute 3k uses n_k. The adapter
:class:`SimglucoseEnvNoise` (a test-side ``NoiseStream`` read one index ahead, put in with the
public ``sim.noise`` + ``sim.reset_rows``) reproduces the env's order without a library
option; row 0's CGM (recorded, never observed) is BG0 + n0 from an unshifted stream.

What still differs, and why:

* BG/CGM: glucorl integrates each minute with fixed-step RK4 (``substeps`` per minute),
  simglucose with scipy's adaptive dopri5 (rtol 1e-6, atol 1e-12, restarted every minute).
  Max |dBG| is 2.1e-4 mg/dL at the default 3 substeps and 6.2e-5 at 4 -- the latter is as
  much as dopri5 itself moves between scipy versions (1.16's Fortran vs 1.17's C DOPRI5:
  6.2e-5 on this case, see fixtures/README.md), so finer RK4 cannot be judged closer. CGM inherits BG's difference (the noise agrees to 1.4e-14: our
  spline weights are a precomputed matrix, simglucose calls ``interp1d`` per block).
* LBGI/HBGI/Risk: the same formula (checked to 1e-12 on simglucose's own BG), applied to our
  BG, so they differ by dRisk/dBG · dBG (<= 1.4e-5).
* CHO is equal. Insulin is equal to float rounding (2.2e-16): two of the nine boluses carry
  a correction (CGM 153.4 and 155.1 mg/dL), so the rounded bolus could move by one
  increment (8.3e-6 U/min, i.e. per 3.8e-4 mg/dL of CGM) if our CGM differed enough at
  those two steps; it differs by <= 7e-7 mg/dL there, against >= 5.5e-5 needed to flip one.
"""

import csv
import json
from contextlib import contextmanager
from importlib import resources

import numpy as np
import pytest
import torch

from glucorl import patients as patient_table
from glucorl.metrics import kovatchev_risk
from glucorl.simulation import kernel
from glucorl.simulation.meals import simglucose_random_scenario
from glucorl.simulation.sensor import NoiseStream, get_pump
from glucorl.simulation.simulator import SimConfig, Simulator

needs_kernel = pytest.mark.skipif(not kernel.available(), reason="no C compiler (torch path ~10 s)")

PATIENT, SEED, STEPS, STEP_MIN = "adolescent#001", 1, 960, 3
U2PMOL = 6000.0
COLUMNS = ("BG", "CGM", "CHO", "insulin", "LBGI", "HBGI", "Risk")


def _reference(fixtures) -> dict[str, np.ndarray]:
    with open(fixtures / "simglucose_sim_results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == STEPS + 1
    return {c: np.array([float(r[c]) if r[c] else np.nan for r in rows]) for c in COLUMNS}


def _quest(name: str) -> tuple[float, float]:
    with resources.files("glucorl.data").joinpath("simglucose_quest.csv").open(newline="") as fh:
        row = next(r for r in csv.DictReader(fh) if r["Name"] == name)
    return float(row["CR"]), float(row["CF"])


class SimglucoseEnvNoise(NoiseStream):
    """The noise stream as ``T1DSimEnv`` consumes it: reading k (minute 3k) gets n_{k+1},
    because ``reset()`` draws n0 for the recorded row 0 and n1 for the first observation."""

    def window(self) -> np.ndarray:
        return super().window()[:, 1:]

    def readings(self, k: np.ndarray) -> np.ndarray:
        return super().readings(np.asarray(k) + 1)


class SimglucoseBB:
    """simglucose 0.2.11's ``BBController`` behind ``InsulinPump('Insulet')``, batched."""

    def __init__(self, sim: Simulator, names: list[str], round_pump: bool = True):
        pump = get_pump("insulet")
        self.inc, self.lo, self.hi = pump.increment, pump.min_rate, pump.max_rate  # bolus = basal limits here
        self.round_pump = round_pump
        cr, cf = zip(*(_quest(n) for n in names))
        self.cr = torch.tensor(cr, dtype=sim.dtype)
        self.cf = torch.tensor(cf, dtype=sim.dtype)
        self.target = 140.0
        self.basal = self._pump(sim.basal)

    def _pump(self, rate: torch.Tensor) -> torch.Tensor:
        if not self.round_pump:
            return rate
        pmol = torch.round(rate * U2PMOL / self.inc) * self.inc  # numpy/torch: half to even
        return torch.clamp(pmol / U2PMOL, self.lo, self.hi)

    def act(self, sim: Simulator) -> torch.Tensor:
        meal, cgm = sim.last("meal"), sim.last("cgm")  # previous step's means, as policy's info
        units = meal * STEP_MIN / self.cr + (cgm > 150) * (cgm - self.target) / self.cf
        bolus = torch.where(meal > 0, units, torch.zeros_like(units)) / STEP_MIN
        return self.basal + self._pump(bolus)


@contextmanager
def _one_torch_thread():
    # A one-row batch makes every step a tiny C-kernel call; with torch's own OpenMP pool
    # awake beside the kernel's, each call costs ~7 ms on a 2-core box (~30x slower).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _run_case(substeps: int = 3, shift_noise: bool = True, round_pump: bool = True) -> dict:
    """simglucose's result frame (rows 0..960) from glucorl."""
    cfg = SimConfig(
        sensor="dexcom-simglucose", meals="simglucose", control_minutes=STEP_MIN, substeps=substeps
    )
    sim = Simulator(patient_table.table().rows([PATIENT]), [SEED], cfg, days=2)
    bg0 = sim.glucose.clone()
    cgm_row0 = sim.reading.clone()  # BG0 + n0: simglucose's recorded row 0
    if shift_noise:
        sim.noise = SimglucoseEnvNoise(sim.sensor, [SEED])
        sim.reset_rows([0], [SEED])  # re-reads minute 0 with n1 (the env's 2nd measure)
    ctrl = SimglucoseBB(sim, [PATIENT], round_pump)
    with _one_torch_thread():
        out = sim.run(ctrl, STEPS)
    nan = torch.full((1, 1), float("nan"), dtype=sim.dtype)
    frame = {
        "BG": torch.cat([bg0[:, None], out["bg"]], 1)[0].numpy(),
        "CGM": torch.cat([cgm_row0[:, None], out["cgm"]], 1)[0].numpy(),
        "CHO": torch.cat([out["meal"], nan], 1)[0].numpy(),
        "insulin": torch.cat([out["insulin"], nan], 1)[0].numpy(),
    }
    lbgi, hbgi = kovatchev_risk(frame["BG"])
    frame.update(LBGI=lbgi, HBGI=hbgi, Risk=lbgi + hbgi)
    frame["_basal"] = float(ctrl.basal[0])
    frame["_eaten"] = out["cho"][0].numpy()
    return frame


def _maxdiff(a: np.ndarray, b: np.ndarray) -> float:
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(b)
    return float(np.abs(a[ok] - b[ok]).max())


def test_inputs_are_simglucose_streams(fixtures):
    """What the case relies on: RandomScenario(seed 1)'s meals, CGMNoise(Dexcom, seed 1)'s
    values, the risk formula, and the env's noise order (row 0: n0; first observation: n1)."""
    scen = json.loads((fixtures / "simglucose_scenario_seed1.json").read_text())
    assert simglucose_random_scenario(SEED, 2) == [tuple(m) for m in scen["meals"]]
    with open(fixtures / "simglucose_dexcom_noise_seed1.csv", newline="") as fh:
        n_ref = np.array([float(r["noise"]) for r in csv.DictReader(fh)])
    sim = Simulator(
        patient_table.table().rows([PATIENT]),
        [SEED],
        SimConfig(sensor="dexcom-simglucose", meals="none"),
        days=1,
    )
    n = sim.noise.readings(np.arange(len(n_ref))[None])[0]
    assert np.abs(n - n_ref).max() <= 1e-13  # measured 1.4e-14
    shifted = SimglucoseEnvNoise(sim.sensor, [SEED])
    assert np.abs(shifted.readings(np.arange(50)[None])[0] - n_ref[1:51]).max() <= 1e-13
    ref = _reference(fixtures)
    bg0 = float(sim.glucose[0])
    assert ref["BG"][0] == bg0
    assert abs(ref["CGM"][0] - (bg0 + n_ref[0])) <= 1e-12  # row 0 recorded with n0
    # row 1: the first observation (n1) held over minutes 1-2, then minute 3 with n2; BG is
    # still at its steady state there (row 1 BG = BG0 - 7e-13), so Gsub(3) = row 1's BG
    assert abs(ref["BG"][1] - bg0) < 1e-11
    row1 = (2 * (bg0 + n_ref[1]) + ref["BG"][1] + n_ref[2]) / 3
    assert abs(ref["CGM"][1] - row1) <= 1e-11
    lbgi, hbgi = kovatchev_risk(ref["BG"])
    for got, col in ((lbgi, "LBGI"), (hbgi, "HBGI"), (lbgi + hbgi, "Risk")):
        assert np.abs(got - ref[col]).max() <= 1e-12, col


@needs_kernel
@pytest.mark.parametrize("substeps, bg_tol", [(3, 3e-4), (4, 1e-4)])
def test_bb_case_matches_simglucose(fixtures, substeps, bg_tol):
    """BG and CGM to bg_tol mg/dL (measured 2.14e-4 at 3 substeps, 6.16e-5 at 4), CHO
    exactly, insulin to float rounding (2.2e-16; one pump increment is 8.3e-6 U/min), the
    same bolus steps, and the risk columns to the BG difference they carry."""
    ref = _reference(fixtures)
    got = _run_case(substeps)
    d = {c: _maxdiff(got[c], ref[c]) for c in COLUMNS}
    assert d["BG"] <= bg_tol and d["CGM"] <= bg_tol, d
    assert d["CHO"] == 0.0, d
    assert d["insulin"] <= 1e-12, d
    assert max(d["LBGI"], d["HBGI"], d["Risk"]) <= bg_tol / 10, d
    assert abs(got["CGM"][0] - ref["CGM"][0]) <= 1e-12  # row 0: BG0 + n0
    assert abs(got["CGM"][1] - ref["CGM"][1]) <= 1e-9  # n1 held over minutes 1-2, n2 at 3
    # the meal stream went in as simglucose's _announce_meal eats it: 5 g/min, all of it
    assert got["_eaten"].max() == 5.0
    assert got["_eaten"].sum() * STEP_MIN == pytest.approx(np.nansum(ref["CHO"]) * STEP_MIN)

    # bolus times: every announced meal is bolused over the next 3-minute step, nowhere else
    basal = got["_basal"]
    assert abs(ref["insulin"][0] - basal) <= 1e-15  # the pump-rounded basal (3 x 1/3)
    bolus_ref = np.flatnonzero(ref["insulin"][:-1] > basal + 1e-9)
    bolus_got = np.flatnonzero(got["insulin"][:-1] > basal + 1e-9)
    meal_steps = np.flatnonzero(ref["CHO"][:-1] > 0)
    np.testing.assert_array_equal(bolus_got, bolus_ref)
    np.testing.assert_array_equal(bolus_ref, meal_steps + 1)
    assert len(bolus_ref) == 9
    # the correction term (CGM > 150 at the bolus) is exercised by at least one bolus
    cgm_seen = ref["CGM"][bolus_ref]  # row j+1's CGM = step j's mean
    assert (cgm_seen > 150).any() and (cgm_seen <= 150).any()
    # ... and at those boluses our CGM is far closer than a rounding flip needs (5.5e-5 mg/dL)
    corr = bolus_ref[cgm_seen > 150]
    assert np.abs(got["CGM"][corr] - ref["CGM"][corr]).max() <= 5e-6  # measured <= 7.1e-7


@needs_kernel
def test_both_adaptations_matter(fixtures):
    """Each adaptation is needed: with glucorl's own noise order (reading k gets n_k) CGM is
    off by up to 11 mg/dL and the two correction boluses change (BG then 0.56 mg/dL off);
    without the pump's rounding the basal is 2.3e-6 U/min high and BG drifts 0.015 mg/dL."""
    ref = _reference(fixtures)
    unshifted = _run_case(shift_noise=False)
    assert _maxdiff(unshifted["CGM"], ref["CGM"]) > 1.0
    assert _maxdiff(unshifted["insulin"], ref["insulin"]) > 1e-3
    unrounded = _run_case(round_pump=False)
    assert _maxdiff(unrounded["BG"], ref["BG"]) > 5e-3
