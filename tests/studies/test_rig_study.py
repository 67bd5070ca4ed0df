"""The rig study: its variants, its scoring of a HIL log, and a small study on Dask."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cartpole.hil.rig import VirtualClock
from cartpole.hil.rigs.sim import SimRig
from cartpole.results.balance import FORCE_METRICS, MIN_STRETCH_S
from cartpole.results.records import PSD_SEGMENT_S
from cartpole.studies import rig_study as R
from plant.rig import RigParams


def columns(t, u, theta=None, x=None, mode=None):
    n = len(t)
    return {"t_sample": list(t), "u_applied": list(u),
            "theta": list(theta if theta is not None else np.zeros(n)),
            "x": list(x if x is not None else np.zeros(n)),
            "mode": list(mode if mode is not None else ["balance"] * n)}


def test_a_square_wave_at_the_limit_is_all_chatter():
    t = np.arange(4000) * 1e-3
    u = np.where(np.arange(4000) % 2 == 0, 10.0, -10.0)
    q = R.balance_quality(columns(t, u), u_max=10.0)
    assert q["sign_change_share"] == 1.0
    assert q["at_limit_share"] == 1.0
    # the 20 ms moving average of +-10 N alternating is ~0 (20 samples: exactly 0)
    assert q["u_rms_above_ma_n"] == pytest.approx(10.0, rel=1e-9)
    steps = np.sum(t >= R.SETTLE_S) - 1
    assert q["u_tv_per_s"] == pytest.approx(20.0 * steps / (t[-1] - R.SETTLE_S), rel=1e-9)
    assert q["u_peak_to_peak_n"] == 20.0


def test_a_slow_sine_below_the_limit_does_not_chatter():
    t = np.arange(3000) * 1e-3
    u = 3.0 * np.sin(2 * np.pi * 1.0 * t) + 0.1     # 1 Hz: two sign changes a second
    q = R.balance_quality(columns(t, u), u_max=10.0)
    late = u[t >= R.SETTLE_S]
    assert q["sign_change_share"] == pytest.approx(
        np.mean(np.sign(late[1:]) != np.sign(late[:-1])))
    assert q["sign_change_share"] < 0.005
    assert q["at_limit_share"] == 0.0
    assert q["u_rms_above_ma_n"] < 0.01
    assert q["u_rms_above_50hz"] < 0.01


def test_only_the_balancing_counts_and_x_counts_throughout():
    t = np.arange(5000) * 1e-3
    mode = ["swingup"] * 1000 + ["balance"] * 4000
    theta = np.where(t < 1.0, 3.0, 0.01)               # swinging, then 0.01 rad
    x = np.where(t < 1.0, 0.2, 0.05)
    u = np.where(t < 2.5, 10.0, 1.0)                   # at the limit until 2.5 s
    q = R.balance_quality(columns(t, u, theta, x, mode), u_max=10.0)
    assert q["balance_start_s"] == pytest.approx(1.0)
    assert q["max_abs_x_m"] == pytest.approx(0.2)
    assert q["max_abs_theta_last10_deg"] == pytest.approx(math.degrees(0.01))
    assert q["iae_theta_deg_s"] == pytest.approx(math.degrees(0.01) * 3.999, rel=1e-6)
    # judged from SETTLE_S after the handover, 3 s: the force's limit and step are before
    assert q["at_limit_share"] == 0.0 and q["u_peak_to_peak_n"] == 0.0
    assert q["theta_std_deg"] == 0.0
    never = R.balance_quality(columns(t, u, theta, x, ["swingup"] * 5000), u_max=10.0)
    assert math.isnan(never["balance_start_s"])
    assert all(math.isnan(never[k]) for k in R.METRICS if k != "max_abs_x_m")
    assert never["max_abs_x_m"] == pytest.approx(0.2)


def limit_cycle(amplitude=1.0, freq_hz=9.0, seconds=30.0, handover_s=0.0):
    """A 9 Hz force of ``amplitude`` on a slow ramp, the pole 0.2 deg off in phase with it,
    the FMU in charge from ``handover_s``."""
    t = np.arange(round(seconds * 1e3)) * 1e-3
    u = amplitude * np.sin(2 * np.pi * freq_hz * t) + 0.5 + 0.01 * t
    theta = np.radians(0.2) * np.sin(2 * np.pi * freq_hz * t)
    mode = np.where(t < handover_s, "swingup", "balance")
    return t, u, theta, mode


@settings(max_examples=15, deadline=None)
@given(amplitude=st.floats(0.3, 4.0), freq_hz=st.floats(4.0, 20.0),
       handover_s=st.floats(0.0, 10.0))
def test_the_force_figures_of_a_limit_cycle_are_its_own(amplitude, freq_hz, handover_s):
    t, u, theta, mode = limit_cycle(amplitude, freq_hz, handover_s=handover_s)
    q = R.balance_quality(columns(t, u, theta, mode=mode), u_max=10.0)
    stretch = (mode == "balance") & (t >= q["balance_start_s"] + R.SETTLE_S)
    assert q["u_rms_above_2hz_n"] == pytest.approx(amplitude / math.sqrt(2), rel=0.02)
    assert abs(q["u_dominant_hz"] - freq_hz) <= 1 / PSD_SEGMENT_S          # within one bin
    assert q["u_peak_to_peak_n"] == np.ptp(u[stretch])
    assert q["u_peak_to_peak_n"] == pytest.approx(2 * amplitude + 0.01 * (t[-1] - t[stretch][0]),
                                                  abs=0.02 * amplitude)
    assert q["theta_std_deg"] == pytest.approx(0.2 / math.sqrt(2), rel=0.02)


def test_a_force_with_nothing_above_2hz_has_no_oscillation():
    t = np.arange(22_000) * 1e-3                    # 20 s of balanced stretch: whole cycles
    u = 2.0 * np.sin(2 * np.pi * 0.5 * t) + 0.3
    q = R.balance_quality(columns(t, u), u_max=10.0)
    assert q["u_rms_above_2hz_n"] < 2e-3
    assert q["u_peak_to_peak_n"] == pytest.approx(4.0, abs=1e-3)


def test_a_balanced_stretch_under_a_second_has_no_figures():
    t, u, theta, mode = limit_cycle(seconds=2.9)
    q = R.balance_quality(columns(t, u, theta, mode=mode), u_max=10.0)
    assert q["balance_start_s"] == 0.0 and math.isfinite(q["iae_theta_deg_s"])
    assert all(math.isnan(q[k]) for k in (*FORCE_METRICS, "sign_change_share", "u_tv_per_s"))
    t, u, theta, mode = limit_cycle(seconds=R.SETTLE_S + MIN_STRETCH_S)
    q = R.balance_quality(columns(t, u, theta, mode=mode), u_max=10.0)
    assert all(math.isfinite(q[k]) for k in FORCE_METRICS)


@pytest.mark.parametrize("kw, message", [
    ({"u_max": 0.0}, "u_max=0.0 is not allowed: a finite number > 0"),
    ({"u_max": math.nan}, "u_max=nan is not allowed"),
    ({"u_max": 10.0, "settle_s": -1.0}, "settle_s=-1.0 is not allowed: a finite number >= 0")])
def test_a_bad_force_limit_or_settling_time_is_refused_by_name(kw, message):
    t, u, theta, mode = limit_cycle(seconds=4.0)
    with pytest.raises(ValueError, match=message):
        R.balance_quality(columns(t, u, theta, mode=mode), **kw)


# Issue 14's targets, which a limit cycle of the force passes (issue 22's bug).
CHATTER_TARGETS = ("at_limit_share", "sign_change_share", "u_rms_above_ma_n",
                   "max_abs_theta_last10_deg", "max_abs_x_m")


def test_a_9hz_limit_cycle_passes_the_moving_average_and_fails_the_spectrum():
    """A 2 N force at 9 Hz changes sign 18 times a second (1.8 % of samples) and a 20 ms
    moving average follows 95 % of it: the old targets pass it, the RMS above 2 Hz (1.41 N)
    and the peak-to-peak (over 4 N) do not."""
    t, u, theta, mode = limit_cycle(amplitude=2.0, freq_hz=9.0)
    row = {**R.balance_quality(columns(t, u, theta, mode=mode), u_max=10.0), "balanced": True}
    assert all(row[k] <= R.TARGETS[k] for k in CHATTER_TARGETS), row
    assert row["u_rms_above_ma_n"] < 0.1 and row["sign_change_share"] < 0.02
    missed = {k for k, bound in R.TARGETS.items() if not row[k] <= bound}
    assert missed == {"u_rms_above_2hz_n", "u_peak_to_peak_n"}
    assert not R.meets_targets(row)
    assert row["u_rms_above_2hz_n"] == pytest.approx(math.sqrt(2), rel=0.02)
    assert row["u_dominant_hz"] == pytest.approx(9.0, abs=1 / PSD_SEGMENT_S)


def test_targets_need_balance_and_every_bound():
    good = {"balanced": True, "u_rms_above_2hz_n": 0.3, "u_peak_to_peak_n": 2.0,
            "at_limit_share": 0.0, "sign_change_share": 0.01,
            "u_rms_above_ma_n": 0.1, "max_abs_theta_last10_deg": 0.5, "max_abs_x_m": 0.1}
    assert R.meets_targets(good)
    assert not R.meets_targets({**good, "balanced": False})
    for key, bound in R.TARGETS.items():
        assert not R.meets_targets({**good, key: bound + 1e-6})
        assert not R.meets_targets({**good, key: math.nan})


def test_the_verdict_names_the_force_bounds_and_each_methods_force():
    entry = {"preset": "catch", "runs": 17, "balanced_share": 1.0, "targets_share": 0.0,
             "u_rms_above_2hz_n": 4.1, "u_dominant_hz": 8.5, "u_tv_per_s": 900.0}
    lines = R.verdict([{**entry, "method": "astdtsmc"},
                       {**entry, "method": "lqr", "u_rms_above_2hz_n": 0.2,
                        "u_dominant_hz": 3.25}])
    assert "RMS above 2 Hz <= 0.6 N, its peak-to-peak <= 4.0 N" in lines[0]
    assert "does not hold over this study's 17 rigs" in lines[0]
    assert "median force above 2 Hz 4.1 N RMS at 8.5 Hz" in lines[0]
    assert lines[1].startswith("  - lqr:")
    assert "median force above 2 Hz 0.2 N RMS at 3.25 Hz against ASTDTSMC's 4.1 N RMS at 8.5 Hz" \
        in lines[1]


def test_variants_are_shared_seeded_and_inside_the_ranges():
    study = R.RigStudy(methods=["dsmc", "astdtsmc"], variants=40, seed=3)
    points = study.variant_points()
    assert points[0] == R.NOMINAL and len(points) == 41
    for p in points[1:]:
        for a in ("m_p_scale", "m_c_scale", "L_scale", "friction_scale"):
            assert R.RANGES[a][0] <= p[a] <= R.RANGES[a][1]
        assert p["noise_counts"] in (0, 1, 2) and p["rate_hz"] in R.RATES_HZ
    assert {p["noise_counts"] for p in points} == {0, 1, 2}
    runs = study.runs()
    assert len(runs) == 2 * 2 * 41 and [r["run"] for r in runs] == list(range(len(runs)))
    by = {(r["preset"], r["method"], r["variant"]): r for r in runs}
    assert by["swingup", "dsmc", 7]["m_p_scale"] == by["catch", "astdtsmc", 7]["m_p_scale"]
    assert R.RigStudy(variants=40, seed=3).variant_points() == points
    assert R.RigStudy(variants=40, seed=4).variant_points() != points


def test_a_fixed_rate_and_the_edge_rigs_keep_the_drawn_rigs():
    # --rate runs the same drawn rigs at one loop rate; --edge-rigs appends the calibrated rig
    # with twice and half the friction and at 500 Hz: the robustness set of the rig targets.
    drawn = R.RigStudy(variants=16).variant_points()
    fixed = R.RigStudy(variants=16, rate=1000.0, edge_rigs=True)
    points = fixed.variant_points()
    assert len(points) == 17 + 3 and points[0] == R.NOMINAL
    for a, b in zip(drawn[1:], points[1:17]):
        assert b == {**a, "rate_hz": 1000.0}
    assert points[17:] == [{**R.NOMINAL, "friction_scale": 2.0},
                           {**R.NOMINAL, "friction_scale": 0.5}, {**R.NOMINAL, "rate_hz": 500.0}]
    text = R.describe_rigs(fixed)
    assert "16 variants drawn (seed 0; each at 1000 Hz)" in text and "half" in text
    assert "virtual clock" in text


@pytest.mark.parametrize("fields, message", [
    ({"rate": 50.0}, r"rate=50.0 is not allowed: a loop rate in \[100, 5000\] Hz"),
    ({"rate": True}, "rate=True is not allowed"),
    ({"edge_rigs": 1}, "edge_rigs=1 is not allowed"),
    ({"clock": "wall"}, "clock='wall' is not allowed: choose virtual or real"),
    ({"methods": ["pid"]}, "methods=.*not allowed"),
    ({"presets": ["catch", "catch"]}, "presets=.*at most once"),
    ({"variants": -1}, "variants=-1 is not allowed"),
    ({"duration_catch": 0.2}, "duration_catch=0.2 is not allowed"),
    ({"duration_catch": 3.0}, r"duration_catch=3.0 is not allowed: seconds in \(3, 3600\]"),
    ({"seed": True}, "seed=True is not allowed")])
def test_a_bad_study_is_refused_by_name(fields, message):
    with pytest.raises(ValueError, match=message):
        R.RigStudy(**fields)


def test_a_variant_changes_the_physics_and_not_what_the_master_knows():
    run = {"m_p_scale": 1.2, "m_c_scale": 0.8, "L_scale": 1.1, "friction_scale": 2.0}
    v, base = R.rig_variant(run), RigParams()
    assert v.cart_pole.m_p == pytest.approx(base.cart_pole.m_p * 1.2)
    assert v.cart_pole.m_c == pytest.approx(base.cart_pole.m_c * 0.8)
    assert v.cart_pole.L == pytest.approx(base.cart_pole.L * 1.1)
    assert (v.B_eq, v.F_coulomb, v.B_p) == pytest.approx(
        (2 * base.B_eq, 2 * base.F_coulomb, 2 * base.B_p))
    rig = SimRig(VirtualClock(), base, physics_params=v)
    assert rig.params is base and rig.physics.p is v


def sampled(rig, n=200):
    clock = rig.clock
    rig.open()
    rig.home()
    rig.arm()
    out = []
    for k in range(n):
        clock.sleep_until(k * 1e-3)
        s = rig.read()
        out.append((s.pole_counts, s.cart_counts))
        rig.write_code(3000 if k < 100 else 1000)
    return out


def test_encoder_noise_is_whole_counts_within_its_bound_and_none_by_default():
    placed = (math.radians(6.0), 0.0, 0.0, 0.0)
    clean = sampled(SimRig(VirtualClock(), placed=placed, seed=5))
    same = sampled(SimRig(VirtualClock(), placed=placed, seed=5, noise_counts=0))
    assert clean == same
    noisy = sampled(SimRig(VirtualClock(), placed=placed, seed=5, noise_counts=2))
    # The noise has its own random stream: the physics ran the same, only the counts differ.
    diffs = [(a[0] - b[0], a[1] - b[1]) for a, b in zip(noisy, clean)]
    assert {d for pair in diffs for d in pair} == {-2, -1, 0, 1, 2}
    with pytest.raises(ValueError, match="noise_counts=-1 is not allowed"):
        SimRig(VirtualClock(), noise_counts=-1)


def test_a_small_study_on_dask_writes_what_its_rows_say(fmus, tmp_path):
    study = R.RigStudy(methods=["astdtsmc"], presets=["catch"], variants=1,
                       duration_catch=3.5)
    out = tmp_path / "study"
    result = R.run_rig_study(study, out, workers=1, controller_fmu=fmus[0], progress=False)
    rows = R.read_results(out / "results.csv")
    assert [r["run"] for r in rows] == [0, 1]
    nominal = rows[0]
    assert nominal["balanced"] and nominal["stop_reason"] == "duration reached"
    assert nominal["rate_hz"] == 1000.0 and nominal["balance_start_s"] < 0.01
    # the table and the report are what the rows give
    entry = R.table(rows, study)[0]
    assert result["table"] == [entry]
    assert entry["balanced_share"] == sum(r["balanced"] for r in rows) / 2
    assert entry["sign_change_share"] == pytest.approx(
        np.median([r["sign_change_share"] for r in rows if r["balanced"]]))
    report = (out / "rig_study.md").read_text()
    assert R.markdown([entry]) in report and result["verdict"][0] in report
    assert report.startswith("<!-- written by: cartpole rig-study --methods astdtsmc ")
    assert " CPUs, Python " in report.splitlines()[0]
    assert f"ASTDTSMC balanced {entry['balanced_share']:.0%}" in result["verdict"][0]
    assert (out / "rig_study.png").stat().st_size > 10_000
    assert (out / "csv-metadata.json").is_file()
    # resumed with nothing left: the same table, no cluster
    again = R.run_rig_study(study, out, resume=True, controller_fmu=fmus[0], progress=False)
    assert again["table"] == result["table"]
    with pytest.raises(ValueError, match="differs in variants"):
        R.run_rig_study(R.RigStudy(methods=["astdtsmc"], presets=["catch"], variants=2,
                                   duration_catch=3.5), out, resume=True,
                        controller_fmu=fmus[0], progress=False)


@pytest.mark.parametrize("argv, message", [
    (["--presets", "catch,walk"], "'catch,walk' is not allowed: give catch and/or swingup"),
    (["--methods", "pid"], "pid"),
    (["--stop-time-catch", "0.3"], "duration_catch=0.3 is not allowed")])
def test_the_command_refuses_a_bad_option_in_one_line(argv, message, capsys, tmp_path):
    from cartpole import cli

    code = cli.main(["rig-study", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.realtime
def test_a_real_clock_study_runs_on_the_wall_clock_and_reports_the_hosts_lateness(fmus, tmp_path):
    import time

    study = R.RigStudy(methods=["astdtsmc"], presets=["catch"], variants=0, duration_catch=3.5,
                       clock="real")
    out = tmp_path / "real"
    t0 = time.monotonic()
    result = R.run_rig_study(study, out, workers=1, controller_fmu=fmus[0], progress=False)
    assert time.monotonic() - t0 >= 3.5                 # the wall clock paced it
    (row,) = R.read_results(out / "results.csv")
    # A quiet host may be on time to the microsecond (p99 0): recorded, finite, not negative.
    assert math.isfinite(row["lateness_p99_us"]) and row["lateness_p99_us"] >= 0
    assert row["overruns"] >= 0
    (entry,) = result["table"]
    assert entry["lateness_p99_us"] == row["lateness_p99_us"]
    report = (out / "rig_study.md").read_text()
    assert "lateness_p99_us" in report and "on the real clock" in report


def test_a_tuning_study_runs_each_candidate_on_every_variant_and_picks_the_best(fmus, tmp_path):
    """DSMC's rig gains against the same with a relay's boundary layer; on the calibrated rig
    both outlast SETTLE_S (the relay not its 4 s), so both have a balanced stretch."""
    rig = {"lambda1": 6.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.0, "K": 150.0}
    grid = [{**rig, "phi1": 10.0}, {**rig, "phi1": 1e-3}]              # smooth, then a relay
    smooth_gains, relay_gains = (json.dumps(g, sort_keys=True) for g in grid)
    study = R.RigStudy(methods=["dsmc"], presets=["catch"], variants=1, duration_catch=4.0,
                       candidates={"dsmc": grid})
    runs = study.runs()
    assert len(runs) == 2 * 2 and {r["gains"] for r in runs} == {smooth_gains, relay_gains}
    out = tmp_path / "tune"
    result = R.run_rig_study(study, out, workers=1, controller_fmu=fmus[0], progress=False)
    rows = R.read_results(out / "results.csv")
    relay = next(r for r in rows if r["gains"] == relay_gains and r["variant"] == 0)
    smooth = next(r for r in rows if r["gains"] == smooth_gains and r["variant"] == 0)
    # a 1e-3 rad/s boundary layer is a relay: its force chatters far more
    assert relay["u_rms_above_ma_n"] > 2 * smooth["u_rms_above_ma_n"]
    assert relay["u_rms_above_2hz_n"] > smooth["u_rms_above_2hz_n"]
    best = R.best_candidates(result["table"])
    assert [e["gains"] for e in best["dsmc"]] == [smooth_gains]
    assert R.markdown(best["dsmc"]) in (out / "tuning.md").read_text()
    assert all(r["estimator"] == "model" for r in rows)      # the study's


def candidate(gains, preset="catch", **kw):
    met = len(R.TARGETS) if kw.get("nominal_meets", True) else len(R.TARGETS) - 1
    kw.setdefault("nominal_targets_met", met)
    return {"method": "astdtsmc", "gains": gains, "preset": preset, "runs": 5,
            "nominal_meets": True, "balanced_share": 1.0, "targets_share": 0.8,
            "iae_theta_deg_s": 3.0, "u_rms_above_ma_n": 0.2, **kw}


def test_best_candidates_picks_the_smallest_iae_of_theta_among_equals():
    """Not the least chatter above the moving average: the force's bounds are targets now."""
    tight = [candidate("A", iae_theta_deg_s=2.0, u_rms_above_ma_n=0.4),
             candidate("A", "swingup", iae_theta_deg_s=4.0, u_rms_above_ma_n=0.4)]
    smooth = [candidate("B", iae_theta_deg_s=2.5, u_rms_above_ma_n=0.01),
              candidate("B", "swingup", iae_theta_deg_s=4.0, u_rms_above_ma_n=0.01)]
    assert R.best_candidates(smooth + tight)["astdtsmc"] == tight        # mean 3.0 < 3.25
    # the order before the IAE: every target on the calibrated rig, balanced, targets met
    missing = [candidate("C", iae_theta_deg_s=0.1, nominal_meets=False)]
    fragile = [candidate("D", iae_theta_deg_s=0.1, balanced_share=0.8, targets_share=1.0)]
    loose = [candidate("E", iae_theta_deg_s=0.1, targets_share=0.6)]
    unknown = [candidate("F", iae_theta_deg_s=math.nan)]
    for worse in (missing, fragile, loose, unknown):
        assert R.best_candidates(worse + tight)["astdtsmc"] == tight
        assert R.best_candidates(tight + worse)["astdtsmc"] == tight


def test_best_candidates_counts_the_targets_met_where_none_meets_every_one():
    """Where no candidate meets every target on the calibrated rig (LQR's peak-to-peak), the
    one that misses fewer wins, not the one with the smaller IAE: rig-tune's LQR round had
    q_theta 0.1 at 0.63 N RMS above 2 Hz and 0.2 at 0.58 N, both 5.3 N peak-to-peak."""
    close = [candidate("A", iae_theta_deg_s=1.0, nominal_meets=False,
                       nominal_targets_met=len(R.TARGETS) - 2)]
    bounded = [candidate("B", iae_theta_deg_s=2.0, nominal_meets=False)]
    assert R.best_candidates(close + bounded)["astdtsmc"] == bounded


def test_targets_met_counts_each_bound_and_nothing_for_a_run_that_fell():
    row = {k: bound for k, bound in R.TARGETS.items()}
    assert R.targets_met({**row, "balanced": True}) == len(R.TARGETS)
    assert R.meets_targets({**row, "balanced": True})
    worse = {**row, "balanced": True, "u_rms_above_2hz_n": 0.61, "u_peak_to_peak_n": math.nan}
    assert R.targets_met(worse) == len(R.TARGETS) - 2 and not R.meets_targets(worse)
    assert R.targets_met({**row, "balanced": False}) == 0


def test_candidates_are_checked_by_the_law_that_takes_them():
    with pytest.raises(ValueError, match="candidate .* of dsmc: K=-1"):
        R.RigStudy(methods=["dsmc"], candidates={"dsmc": [{"K": -1.0}]})
    with pytest.raises(ValueError, match="candidates of 'lqr' are not allowed"):
        R.RigStudy(methods=["dsmc"], candidates={"lqr": [{}]})


def test_swingup_candidates_are_checked_and_run(fmus):
    """A candidate's "swingup" settings: refused outside a study of the swing-up alone or
    with a setting the law does not read, and run over the preset's (no kick: the pole
    hangs still) with the method's rig gains."""
    import types
    from dataclasses import asdict

    with pytest.raises(ValueError, match="a study of the swingup preset alone"):
        R.RigStudy(methods=["lqr"], candidates={"lqr": [{"swingup": {"v_pump": 0.4}}]})
    with pytest.raises(ValueError, match="setting 'k_energy' is not allowed: choose from v_pump"):
        R.RigStudy(methods=["lqr"], presets=["swingup"],
                   candidates={"lqr": [{"swingup": {"k_energy": 3.0}}]})
    with pytest.raises(ValueError, match=r"v_pump=-0.4 is not allowed: a finite number >= 0"):
        R.RigStudy(methods=["lqr"], presets=["swingup"],
                   candidates={"lqr": [{"swingup": {"v_pump": -0.4}}]})
    with pytest.raises(ValueError, match=r"band=0.0 is not allowed: a finite number > 0"):
        R.RigStudy(methods=["lqr"], presets=["swingup"],
                   candidates={"lqr": [{"swingup": {"band": 0.0}}]})
    study = R.RigStudy(methods=["lqr"], presets=["swingup"], variants=0, duration_swingup=3.5,
                       candidates={"lqr": [{"swingup": {"a_kick": 0.0}}, {}]})
    worker = types.SimpleNamespace(paths=lambda: (str(fmus[0]),))
    still, pumping = [R.run_case(run, asdict(study), worker) for run in study.runs()]
    assert still["gains"] == '{"swingup": {"a_kick": 0.0}}' and pumping["gains"] == "{}"
    assert still["stop_reason"] == pumping["stop_reason"] == "duration reached"
    assert still["max_abs_x_m"] < 1e-4 < 0.05 < pumping["max_abs_x_m"]    # no kick: no swing


def test_a_swingup_candidate_may_set_the_handover_window(fmus):
    """Of a candidate's "swingup", the Preset's handover fields set the window (checked as the
    Preset checks them) and the rest the law's settings: a window of 0.5 deg never opens in
    the time the preset's own hands over."""
    import types
    from dataclasses import asdict

    with pytest.raises(ValueError, match=r"handover_deg=-1.0 is not allowed: a number > 0"):
        R.RigStudy(methods=["astdtsmc"], presets=["swingup"],
                   candidates={"astdtsmc": [{"swingup": {"handover_deg": -1.0}}]})
    study = R.RigStudy(methods=["astdtsmc"], presets=["swingup"], variants=0,
                       duration_swingup=12.0,
                       candidates={"astdtsmc": [{"swingup": {"handover_deg": 0.5, "handover_x": 0.001, "handover_v": 0.001}}, {}]})
    worker = types.SimpleNamespace(paths=lambda: (str(fmus[0]),))
    narrow, preset = [R.run_case(run, asdict(study), worker) for run in study.runs()]
    assert math.isnan(narrow["balance_start_s"]) and not narrow["balanced"], narrow
    assert preset["balance_start_s"] < 12.0 and preset["balanced"], preset


def _key(candidate):
    import json
    return candidate[0], json.dumps(candidate[1], sort_keys=True)


def _tuning_page(name: str, preset: str) -> tuple[dict, list]:
    """docs/results/<name>.md, the copy of a rig-tune stage's DIR/tuning.md: each method's
    winner ``{method: gains}`` and every candidate's ``(method, gains)``."""
    import json
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "results" / f"{name}.md").read_text()
    best, every = page.split("## Every candidate", 1)

    def rows(text):
        return [(cells[1], json.loads(cells[2])) for cells in
                (line.split(" | ") for line in text.splitlines())
                if cells[0] == f"| {preset}"]
    return dict(rows(best)), rows(every)


def test_the_rig_gains_that_run_are_the_winners_of_the_tuning_page():
    """docs/results/rig_tune_gains.md (`cartpole rig-tune --stage gains`) tried exactly the
    stage's grid, and each method's winner there is what the catch runs."""
    from cartpole.hil.presets import RIG_METHOD_GAINS, RIG_MODEL
    from cartpole.studies import tune

    winners, every = _tuning_page("rig_tune_gains", "catch")
    assert set(winners) == set(RIG_METHOD_GAINS) == set(tune.GAIN_GRIDS)
    study = tune.gain_study()
    assert sorted(every, key=_key) == sorted(((m, g) for m, gains in study.candidates.items()
                                              for g in gains), key=_key)
    for method, gains in winners.items():
        runs = {k: v for k, v in RIG_METHOD_GAINS[method].items() if k not in RIG_MODEL}
        assert gains == runs, method


def test_the_swingup_gains_that_run_are_the_winners_of_the_tuning_page():
    """docs/results/rig_tune_swingup.md (`cartpole rig-tune --stage swingup`) tried exactly
    the stage's grid, on other variants than the rig study's, with the swing-up preset's
    estimator; each method's winner there is what the swing-up runs."""
    from cartpole.hil.presets import PRESETS, RIG_MODEL, SWINGUP_METHOD_GAINS
    from cartpole.studies import tune

    winners, every = _tuning_page("rig_tune_swingup", "swingup")
    assert set(winners) == set(SWINGUP_METHOD_GAINS) == set(tune.SWINGUP_GAIN_GRIDS)
    study = tune.swingup_gain_study()
    assert study.presets == ["swingup"] and study.seed != R.RigStudy().seed
    assert {r["estimator"] for r in study.runs()} == {PRESETS["swingup"].estimator}
    assert sorted(every, key=_key) == sorted(((m, g) for m, gains in study.candidates.items()
                                              for g in gains), key=_key)
    for method, gains in winners.items():
        runs = {k: v for k, v in SWINGUP_METHOD_GAINS[method].items() if k not in RIG_MODEL}
        assert gains == runs, method


def test_the_pump_that_runs_is_within_one_rig_of_the_tuning_pages_best():
    """docs/results/rig_tune_pump.md (`cartpole rig-tune --stage pump`): every candidate of
    the stage's grid, chosen on other variants than the rig study's; the swing-up's settings
    among them and within one rig of the best balanced (docs/explanation/rig-presets.md says
    why it keeps its settings)."""
    import json

    from cartpole.hil.presets import SWINGUP
    from cartpole.studies import tune

    page = (Path(__file__).resolve().parents[2] / "docs" / "results" /
            "rig_tune_pump.md").read_text()
    every = page.split("## Every candidate", 1)[1]
    header = next(line for line in every.splitlines() if line.startswith("| preset |"))
    share = [c.strip() for c in header.strip("|").split("|")].index("balanced_share")
    quoted = {}
    for line in every.splitlines():
        if line.startswith("| swingup | astdtsmc |"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            pump = json.loads(cells[2])["swingup"]
            quoted[(pump["v_pump"], pump["k_vel"], pump["k_x"])] = float(cells[share])
    study = tune.pump_study()
    grid = {(c["swingup"]["v_pump"], c["swingup"]["k_vel"], c["swingup"]["k_x"])
            for c in study.candidates["astdtsmc"]}
    assert set(quoted) == grid
    rigs = tune.PUMP_VARIANTS + 1
    chosen = quoted[(SWINGUP["v_pump"], SWINGUP["k_vel"], SWINGUP["k_x"])]
    assert chosen >= max(quoted.values()) - 1.0 / rigs - 1e-3      # one rig, the share rounded
    assert study.seed != R.RigStudy().seed and study.variants == tune.PUMP_VARIANTS
    assert f"{tune.PUMP_VARIANTS} variants drawn (seed {study.seed};" in page


def test_the_coulomb_compensation_that_runs_is_the_tuning_pages_winner():
    """docs/results/rig_tune_coulomb.md (`cartpole rig-tune --stage coulomb`) tried exactly
    the stage's shares on both presets, on other variants than the rig study's; its winner is
    the share both presets run."""
    from cartpole.hil.presets import COULOMB_COMPENSATION, PRESETS
    from cartpole.studies import tune

    study = tune.coulomb_study()
    assert study.presets == ["catch", "swingup"] and study.seed != R.RigStudy().seed
    for preset in study.presets:
        winners, every = _tuning_page("rig_tune_coulomb", preset)
        assert winners == {"astdtsmc": {"coulomb_compensation": COULOMB_COMPENSATION}}
        assert sorted(g["coulomb_compensation"] for _, g in every) == list(tune.COULOMB_GRID)
        assert PRESETS[preset].coulomb_compensation == COULOMB_COMPENSATION


@pytest.mark.parametrize("name", ["rig_study.md", "rig_study_real.md"])
def test_the_results_page_says_what_its_table_gives(name):
    """docs/results/rig_study.md (and the real clock's) is a copy of what cartpole rig-study
    wrote: its table, read back, gives its verdict word for word and is the table the code
    writes."""
    page = (Path(__file__).resolve().parents[2] / "docs" / "results" / name).read_text()
    assert page.startswith("<!-- written by: cartpole rig-study --methods ")
    assert ("--clock real" in page.split("\n", 1)[0]) == (name == "rig_study_real.md")

    def value(cell):
        cell = cell.strip()
        if cell in ("True", "False"):
            return cell == "True"
        for kind in (int, float):
            try:
                return kind(cell)
            except ValueError:
                pass
        return cell

    rows = [line for line in page.splitlines() if line.startswith("|")]
    names = [c.strip() for c in rows[0].strip("|").split("|")]
    entries = [{"gains": "{}", **dict(zip(names, map(value, row.strip("|").split("|"))))}
               for row in rows[2:]]
    assert {e["method"] for e in entries} == set(R.RigStudy().methods)
    assert R.markdown(entries) in page
    verdict = R.verdict(entries)
    assert verdict and all(line in page for line in verdict)
