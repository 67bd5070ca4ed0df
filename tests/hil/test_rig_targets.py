"""Issue 14's targets on the calibrated sim rig: 1 kHz, virtual clock, the rig presets.

For each method of :data:`MEETING` the catch (30 s) with the method's rig gains
(``cartpole.hil.presets.RIG_METHOD_GAINS``), for every method the swing-up (60 s) with its
swing-up gains (``SWINGUP_METHOD_GAINS``), through the very controller FMU and with the
presets' estimator: over the balanced stretch (from 2 s after the FMU took over) the
force's RMS above 2 Hz at most 0.6 N and its peak-to-peak at most 4 N (issue 22), no sample
at the force limit, the force's sign changing at no more than 5 % of the samples, its RMS
above its 20 ms moving average at most 0.5 N; |theta| at most 1 deg over the last 10 s;
|x| at most 0.25 m throughout (``cartpole.studies.rig_study.TARGETS``).
"""
import math
import types
from dataclasses import asdict

import pytest

import controller
from cartpole.hil.master import HilConfig, read_log, run_hil
from cartpole.studies.rig_study import (TARGETS, RigStudy, balance_quality, meets_targets,
                                        run_case)
from plant.rig import RigParams

# The methods whose rig gains meet every target on the calibrated rig (README, "Rig gains").
MEETING = ("dsmc", "dtsmc", "adtsmc", "astdtsmc", "lqr")


def run(fmus, tmp_path, method, preset, duration, seed=0):
    log = tmp_path / f"{preset}_{method}_{seed}.csv"
    cfg = HilConfig(rig="sim", controller=str(fmus[0]), preset=preset,
                    method=controller.METHODS.index(method) + 1, rate=1000.0,
                    duration=duration, log=str(log), clock="virtual", plots=False, seed=seed)
    summary = run_hil(cfg)
    quality = balance_quality(read_log(log), RigParams().max_force)
    return {**quality, "balanced": summary["duration_reached"] and summary["balanced"]}, summary


@pytest.mark.parametrize("method", MEETING)
@pytest.mark.parametrize("preset, duration", [("catch", 30.0)])
def test_the_rig_gains_meet_every_target_on_the_calibrated_rig(fmus, tmp_path, method,
                                                                preset, duration):
    row, summary = run(fmus, tmp_path, method, preset, duration)
    missed = {k: row[k] for k, bound in TARGETS.items()
              if not (math.isfinite(row[k]) and row[k] <= bound)}
    assert row["balanced"], summary["stop_reason"]
    assert meets_targets(row), missed


# The swing-up: every method, with its swing-up gains (cartpole.hil.presets.SWINGUP_METHOD_GAINS),
# the preset's settings and handover window and its estimator (kalman). 60 s from hanging.
@pytest.mark.parametrize("method", controller.METHODS)
def test_the_swingup_gains_meet_every_target_on_the_calibrated_rig(fmus, tmp_path, method):
    row, summary = run(fmus, tmp_path, method, "swingup", 60.0)
    missed = {k: row[k] for k, bound in TARGETS.items()
              if not (math.isfinite(row[k]) and row[k] <= bound)}
    assert summary["estimator"] == "kalman"
    assert row["balanced"], summary["stop_reason"]
    assert row["balance_start_s"] < 50.0         # the last 10 s are balancing
    assert meets_targets(row), missed


# Sample jitter seed 2: with the energy target reading the encoder's upright count as a turn
# back (no miss), its passes raced over the top uncorrected until one came into the window at
# 1.84 rad/s; DTSMC's cart then reached 0.274 m, ADTSMC's its soft limit.
@pytest.mark.parametrize("method", ["dtsmc", "adtsmc"])
def test_the_swingup_meets_every_target_with_another_jitter_seed(fmus, tmp_path, method):
    row, summary = run(fmus, tmp_path, method, "swingup", 60.0, seed=2)
    missed = {k: row[k] for k, bound in TARGETS.items()
              if not (math.isfinite(row[k]) and row[k] <= bound)}
    assert row["balanced"], summary["stop_reason"]
    assert row["balance_start_s"] < 50.0
    assert meets_targets(row), missed


# The rig study's variants (seed 0) whose friction is 1.5 to 1.8 times the calibrated one's:
# with the paper's super-twisting integral gain (L2 = 1) ASTDTSMC ran the cart into its soft
# limit on all three; issue 14 asks ASTDTSMC and LQR to balance 95 % of the variants.
@pytest.mark.parametrize("method", ["astdtsmc", "lqr"])
def test_astdtsmc_and_lqr_balance_the_rig_studys_high_friction_variants(fmus, method):
    study = RigStudy(methods=[method], presets=["catch"], variants=16, seed=0)
    runs = [r for r in study.runs() if r["friction_scale"] >= 1.5]
    assert [r["variant"] for r in runs] == [1, 2, 10]
    worker = types.SimpleNamespace(paths=lambda: (str(fmus[0]),))
    for run in runs:
        row = run_case(run, asdict(study), worker)
        assert row["balanced"], (run["variant"], row["stop_reason"])
        assert row["max_abs_x_m"] <= TARGETS["max_abs_x_m"]


# The swing-up over the rig study's variants (seed 0): 1 (pole 18 % short, friction x1.54,
# 200 Hz) and 2 (friction x1.83), where the motor's top speed stalled the acceleration pump
# of before 100 and 118 deg short of upright, and 6 (pole 19 % long), where the model's
# energy sent the pole over the top pass after pass.
@pytest.mark.parametrize("method", ["astdtsmc", "lqr"])
def test_astdtsmc_and_lqr_swing_up_the_rig_studys_hard_variants(fmus, method):
    study = RigStudy(methods=[method], presets=["swingup"], variants=16, seed=0)
    runs = [r for r in study.runs() if r["variant"] in (1, 2, 6)]
    assert [round(r["L_scale"], 2) for r in runs] == [0.82, 1.09, 1.19]
    worker = types.SimpleNamespace(paths=lambda: (str(fmus[0]),))
    for run in runs:
        row = run_case(run, asdict(study), worker)
        assert row["balanced"], (run["variant"], row["stop_reason"])
        assert row["max_abs_x_m"] <= TARGETS["max_abs_x_m"]
