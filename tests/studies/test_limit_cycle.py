"""The limit-cycle study: its factor table, a few real runs through the controller FMU, the
linearized loop's prediction against a linear case, the command's refusals, and the figure
held to its data."""
import math
import types
from dataclasses import asdict

import numpy as np
import pytest

import controller
from cartpole import cli
from cartpole.hil.presets import PRESETS
from cartpole.studies import limit_cycle as L


def test_the_factor_table_holds_every_factor_and_level_once_per_method():
    rows = L.factor_table(controller.METHODS)
    per_method = 1 + sum(len(levels) for levels in L.FACTORS.values())
    assert len(rows) == per_method * len(controller.METHODS)
    assert set(L.FACTORS) == {"encoders", "estimator", "loop rate", "actuator delay",
                              "coulomb friction", "coulomb compensation", "discretization",
                              "design"}
    for m in controller.METHODS:
        mine = [r for r in rows if r["method"] == m]
        assert (mine[0]["factor"], mine[0]["level"]) == ("baseline", "preset")
        assert {k: mine[0][k] for k in L.KNOBS} == L.BASELINE
        for r in mine[1:]:
            # one factor at a time: exactly that factor's settings differ from the baseline
            changed = {k for k in L.KNOBS if r[k] != L.BASELINE[k]}
            assert changed == set(dict(L.FACTORS[r["factor"]])[r["level"]]), r
    by = {(r["method"], r["factor"], r["level"]): r for r in rows}
    assert by["dsmc", "encoders", "100x finer"]["encoder_scale"] == 100
    assert by["dsmc", "estimator", "difference 40 Hz"]["estimator"] == "difference"
    assert by["dsmc", "estimator", "kalman, 0 counts"]["kalman_noise_counts"] == 0
    assert by["dsmc", "estimator", "kalman, 5 counts"]["kalman_noise_counts"] == 5
    assert by["dsmc", "loop rate", "250 Hz"]["rate_hz"] == 250.0
    assert by["dsmc", "actuator delay", "+2 samples"]["extra_delay_samples"] == 2
    assert by["dsmc", "coulomb friction", "2x"]["coulomb_scale"] == 2.0
    assert by["dsmc", "coulomb friction", "0"]["coulomb_compensation"] == 0.0
    assert by["dsmc", "coulomb compensation", "none"]["coulomb_compensation"] == 0.0
    assert L.BASELINE["coulomb_compensation"] == PRESETS["catch"].coulomb_compensation > 0
    assert by["dsmc", "design", "paper's law"]["design"] == "paper"


def test_the_implicit_law_is_astdtsmcs_alone_and_a_skipped_level_is_no_run():
    rows = L.factor_table(controller.METHODS)
    implicit = {r["method"]: r["skip"] for r in rows if r["factor"] == "discretization"}
    assert implicit.pop("astdtsmc") == ""
    assert all("ASTDTSMC" in why for why in implicit.values())
    paper = {r["method"]: r["skip"] for r in rows if r["factor"] == "design"}
    assert "LQR" in paper["lqr"]
    for m in controller.PAPER_METHODS:           # skipped exactly when it is the baseline
        gains = L.design_gains(m, "preset")
        same = all(gains.get(n, 0.0) == 0.0 for n in L._PAPER_LAW[m])
        assert bool(paper[m]) == same
    runs = L.LimitCycleStudy().runs()
    assert [r["run"] for r in runs] == list(range(len(runs)))
    assert len(runs) == sum(not r["skip"] for r in rows)
    assert not any(r["factor"] == "discretization" and r["method"] != "astdtsmc" for r in runs)


def test_the_paper_design_zeroes_only_the_two_cures():
    preset = L.design_gains("astdtsmc", "preset")
    paper = L.design_gains("astdtsmc", "paper")
    assert paper == {**preset, "zdot_cutoff": 0.0, "phi_st": 0.0}
    run = L.rig_run({"run": 3, "method": "astdtsmc", **{**L.BASELINE, "design": "paper"}})
    assert run["preset"] == "catch" and run["variant"] == 0 and run["rate_hz"] == 1000.0
    import json
    assert json.loads(run["gains"]) == paper
    assert L.rig_run({"run": 0, "method": "lqr", **L.BASELINE})["gains"] == "{}"


@pytest.mark.parametrize("field, value", [("methods", ["foo"]), ("methods", []),
                                          ("methods", ["lqr", "lqr"]), ("stop_time", 3.0),
                                          ("stop_time", math.inf), ("stop_time", True)])
def test_a_study_refuses_a_bad_field_naming_it(field, value):
    with pytest.raises(ValueError, match=f"{field}="):
        L.LimitCycleStudy(**{field: value})


def _run(fmus, method, stop_time, **over):
    run = {"run": 0, "method": method, "factor": "test", "level": "test",
           **{**L.BASELINE, **over}}
    worker = types.SimpleNamespace(paths=lambda: (fmus[0],))
    return L.run_case(run, asdict(L.LimitCycleStudy([method], stop_time)), worker)


def test_finer_encoders_take_most_of_the_paper_laws_cycle_away(fmus):
    """Quantization drives it: ASTDTSMC's paper law (phi_st = 0) on the rig gains, measured
    3.95 N above 2 Hz at 8.5 Hz on the calibrated rig, 0.47 N with 100x finer encoders (the
    default study's 30 s runs; here 6 s runs, 4 s judged)."""
    base = _run(fmus, "astdtsmc", 6.0, design="paper")
    fine = _run(fmus, "astdtsmc", 6.0, design="paper", encoder_scale=100)
    assert base["balanced"] and fine["balanced"], (base["stop_reason"], fine["stop_reason"])
    assert 7.0 < base["u_dominant_hz"] < 10.0
    assert base["u_rms_above_2hz_n"] > 2.5
    assert fine["u_rms_above_2hz_n"] < 0.25 * base["u_rms_above_2hz_n"]
    assert fine["u_peak_to_peak_n"] < 0.5 * base["u_peak_to_peak_n"]
    assert "not predicted" in base["prediction"] and math.isnan(base["predicted_hz"])


def test_the_linearized_loop_predicts_lqrs_cycle_frequency(fmus):
    """LQR on the calibrated rig: the closed loop's least damped pair at 8.7 Hz (abs(z)
    0.995); the white-noise PSD peaks at 8.76 Hz, the run's Welch peak measured 8.5-9.0 Hz
    (0.25 Hz bins). The RMS the white noise predicts, 0.19 N, is 2-3x below the run's (0.5-0.6
    N): the quantizer of a pole that moves a count or two is no white noise."""
    pred = L.predict("lqr", L.BASELINE)
    assert pred["prediction"] == ""
    assert pred["mode_abs_z"] < 1.0
    assert pred["predicted_hz"] == pytest.approx(pred["mode_hz"], rel=0.05)
    sim = _run(fmus, "lqr", 12.0)
    assert sim["balanced"], sim["stop_reason"]
    assert sim["predicted_hz"] == pred["predicted_hz"]      # the row carries the prediction
    assert abs(pred["predicted_hz"] - sim["u_dominant_hz"]) < 0.15 * sim["u_dominant_hz"]
    # the order of magnitude of the amplitude, no closer (see the docstring)
    assert 0.1 < pred["predicted_rms_n"] / sim["u_rms_above_2hz_n"] < 1.0


def test_the_prediction_follows_the_quantum_and_says_where_it_does_not_apply():
    base, fine = L.predict("lqr", L.BASELINE), L.predict("lqr", {**L.BASELINE,
                                                                 "encoder_scale": 10})
    assert fine["predicted_rms_n"] < 0.5 * base["predicted_rms_n"]
    coulomb = L.predict("lqr", {**L.BASELINE, "coulomb_scale": 2.0})
    assert coulomb["predicted_rms_n"] == base["predicted_rms_n"]
    assert "Coulomb" in coulomb["prediction"]
    paper = L.predict("astdtsmc", {**L.BASELINE, "design": "paper"})
    assert "infinite gain at S1 = 0" in paper["prediction"]


def test_the_controller_model_is_the_lqr_gain_for_lqr_on_the_difference():
    """A check of the numerical linearization on a case worked by hand: LQR with filtered
    differences; its DC gain from a constant tilt is the LQR gain k_theta (velocities 0)."""
    from cartpole.studies.rig_study import calibrated_rig

    params = calibrated_rig({})
    knobs = {**L.BASELINE, "estimator": "difference"}
    K = L.controller_model("lqr", knobs, params)
    law = L._MasterLaw("lqr", knobs, params).law
    k = controller.lqr_gain(law.p)
    dc = np.asarray(K.dcgain()).ravel()
    assert dc[0] == pytest.approx(-k[0], rel=1e-4) and dc[1] == pytest.approx(-k[2], rel=1e-4)


def test_the_baseline_spectrum_is_the_balanced_stretchs_welch_psd():
    t = np.arange(8000) * 1e-3
    mode = np.where(t < 1.0, "swingup", "balance")
    u = np.where(t < 3.0, 5.0, np.sin(2 * np.pi * 9.0 * t))   # judged from 3 s
    freqs, density = L.force_spectrum({"t_sample": t, "u_applied": u, "mode": mode})
    assert freqs[np.argmax(density)] == pytest.approx(9.0, abs=0.25)
    never = L.force_spectrum({"t_sample": t, "u_applied": u, "mode": ["swingup"] * len(t)})
    assert len(never[0]) == 0


def test_force_psd_csv_is_what_the_figure_draws(tmp_path):
    """The baselines' and the model filter's spectra, one column each; a method without one
    is a column of nan and no line; each line drawn is its column."""
    spectra = tmp_path / L.SPECTRA
    spectra.mkdir()
    freqs = np.arange(0, 100.25, 0.25)
    for i, name in enumerate(("lqr", "astdtsmc", "astdtsmc_model")):
        L._write_spectrum(spectra / f"{name}.csv", freqs,
                          1e-3 * (i + 1) / (1 + (freqs - 8.5) ** 2))
    path = L.write_force_psd(tmp_path, ["lqr", "astdtsmc", "dsmc"])
    from cartpole.results.csvio import read_columns

    cols = read_columns(path)
    assert list(cols) == ["freq_hz", *(f"psd_{m}{s}" for m in controller.METHODS
                                       for s in ("", "_model"))]
    assert max(map(float, cols["freq_hz"])) == L.PSD_MAX_HZ
    assert all(math.isnan(c) for c in cols["psd_dsmc"])      # no spectrum: a column of nan
    assert all(math.isnan(c) for c in cols["psd_lqr_model"])
    drawn = L.plot_force_psd(path, tmp_path / "force_psd.png")
    assert set(drawn) == {"lqr", "astdtsmc", "astdtsmc_model"}
    for name, (x, y) in drawn.items():
        np.testing.assert_array_equal(x, np.array(cols["freq_hz"], float))
        np.testing.assert_array_equal(y, np.array(cols[f"psd_{name}"], float))
    assert (tmp_path / "force_psd.png").stat().st_size > 0
    assert [c.name for c in L.FORCE_PSD.columns] == list(cols)       # its units, defined once


@pytest.mark.parametrize("argv, message", [
    (["--stop-time", "3"], "stop_time=3.0 is not allowed"),
    (["--stop-time", "-1"], "argument --stop-time: '-1' is not allowed"),
    (["--stop-time", "nan"], "argument --stop-time: 'nan' is not allowed"),
    (["--methods", "foo"], "argument --methods: method 'foo' is not allowed"),
    (["--methods", "lqr,lqr"], "argument --methods: 'lqr,lqr' names a method twice"),
    (["--workers", "0"], "argument --workers: '0' is not allowed"),
    (["--workers", "1000"], "--workers 1000 is not allowed"),
    (["--controller-fmu", "nope.fmu"], "--controller-fmu: "),
])
def test_the_command_refuses_a_bad_value_in_one_line(capsys, tmp_path, argv, message):
    code = cli.main(["limit-cycle", "--out", str(tmp_path / "out"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()


def test_the_command_refuses_an_out_that_is_a_file(capsys, tmp_path):
    (tmp_path / "f").write_text("")
    assert cli.main(["limit-cycle", "--out", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err, err
