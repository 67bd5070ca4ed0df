"""The rig targets on the calibrated sim rig: 1 kHz, virtual clock, the rig presets.

The catch (30 s) with each method's rig gains (``cartpole.hil.presets.RIG_METHOD_GAINS``)
and the swing-up (60 s) with its swing-up gains (``SWINGUP_METHOD_GAINS``), through the very
controller FMU and with the presets' estimator (``model``). Over the balanced stretch (from
2 s after the FMU took over), of the force that reached the rig:

- every method, LQR included (:data:`EVERY_METHOD`): every one of
  ``cartpole.studies.rig_study.TARGETS``: RMS above 2 Hz at most 0.6 N (the 7.5-8.5 Hz limit
  cycle of the paper's equivalent control on quantized encoders was 0.9 to 4 N),
  peak-to-peak at most 4 N, no sample at the force limit, sign changes at no more than 5 %
  of the samples, RMS above its 20 ms moving average at most 0.5 N; |theta| at most 1 deg
  over the last 10 s; |x| at most 0.25 m throughout;
- ASTDTSMC, the default preset (:data:`ASTDTSMC`): tighter: RMS above 2 Hz at most 0.5 N,
  theta's standard deviation at most 0.25 deg.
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

EVERY_METHOD = dict(TARGETS)
ASTDTSMC = {**TARGETS, "u_rms_above_2hz_n": 0.5, "theta_std_deg": 0.25}


def run(fmus, tmp_path, method, preset, duration, seed=0):
    log = tmp_path / f"{preset}_{method}_{seed}.csv"
    cfg = HilConfig(rig="sim", controller=str(fmus[0]), preset=preset,
                    method=controller.METHODS.index(method) + 1, rate=1000.0,
                    duration=duration, log=str(log), clock="virtual", plots=False, seed=seed)
    summary = run_hil(cfg)
    quality = balance_quality(read_log(log), RigParams().max_force)
    return {**quality, "balanced": summary["duration_reached"] and summary["balanced"]}, summary


def missed(row, method):
    """The bounds ``row`` misses, with its figures."""
    bounds = ASTDTSMC if method == "astdtsmc" else EVERY_METHOD
    return {k: (row[k], bound) for k, bound in bounds.items()
            if not (math.isfinite(row[k]) and row[k] <= bound)}


@pytest.mark.parametrize("method", controller.METHODS)
def test_the_rig_gains_meet_the_rig_targets_on_the_calibrated_rig(fmus, tmp_path, method):
    row, summary = run(fmus, tmp_path, method, "catch", 30.0)
    assert row["balanced"], summary["stop_reason"]
    assert not missed(row, method)
    assert meets_targets(row)


# The swing-up: every method, with its swing-up gains (cartpole.hil.presets.SWINGUP_METHOD_GAINS),
# the preset's settings and handover window and its estimator (model). 60 s from hanging.
@pytest.mark.parametrize("method", controller.METHODS)
def test_the_swingup_gains_meet_the_rig_targets_on_the_calibrated_rig(fmus, tmp_path, method):
    row, summary = run(fmus, tmp_path, method, "swingup", 60.0)
    assert summary["estimator"] == "model"
    assert row["balanced"], summary["stop_reason"]
    assert row["balance_start_s"] < 50.0         # the last 10 s are balancing
    assert not missed(row, method)


# Sample jitter seed 2: with the energy target reading the encoder's upright count as a turn
# back (no miss), its passes raced over the top uncorrected until one came into the window at
# 1.84 rad/s; DTSMC's cart then reached 0.274 m, ADTSMC's its soft limit.
@pytest.mark.parametrize("method", ["dtsmc", "adtsmc"])
def test_the_swingup_meets_the_rig_targets_with_another_jitter_seed(fmus, tmp_path, method):
    row, summary = run(fmus, tmp_path, method, "swingup", 60.0, seed=2)
    assert row["balanced"], summary["stop_reason"]
    assert row["balance_start_s"] < 50.0
    assert not missed(row, method)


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


# Encoders that add 2 counts of noise to every reading (the most of the rig study's variants):
# with the kinematic filter the 8-9 Hz cycle came back at 0.6 to 1.2 N RMS above 2 Hz; the
# presets' model filter keeps every method under the bound, and ASTDTSMC meets every target.
# (The laws with no integral term hold the pole up to 1.1 deg off on this rig, noise included.)
@pytest.mark.parametrize("method", controller.METHODS)
def test_the_force_stays_smooth_on_encoders_with_two_counts_of_noise(fmus, method):
    from cartpole.studies.rig_study import NOMINAL

    study = RigStudy(methods=[method], presets=["catch"], variants=0)
    run = {**study.runs()[0], **NOMINAL, "noise_counts": 2}
    worker = types.SimpleNamespace(paths=lambda: (str(fmus[0]),))
    row = run_case(run, asdict(study), worker)
    assert row["balanced"], row["stop_reason"]
    assert row["u_rms_above_2hz_n"] <= EVERY_METHOD["u_rms_above_2hz_n"], row
    if method == "astdtsmc":
        assert meets_targets(row), {k: row[k] for k in TARGETS}
