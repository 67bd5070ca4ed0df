"""The LQR baseline and the estimators in the HIL master, on the sim rig."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cartpole.hil.master import HilConfig
from cartpole.hil.presets import RIG_METHOD_GAINS
from cartpole.studies.estimation import hil_rows, hil_table

PAGE = (Path(__file__).resolve().parents[2] / "docs" / "results" / "estimation_hil.md").read_text()


def test_lqr_with_each_estimator_in_the_closed_loop_is_the_results_page(fmus, tmp_path):
    """The calibrated rig, 1 kHz, catch 30 s: LQR with the model filter (the preset's) meets
    the rig's force targets (RIG_STUDY's: RMS above 2 Hz <= 0.6 N, peak-to-peak <= 4 N),
    |theta| <= 1 deg over the last 10 s, |x| <= 0.25 m; the kinematic Kalman filter's force
    is rougher and the filtered difference's roughest. docs/results/estimation_hil.md's rows
    (`cartpole estimation --hil --page`) are these runs."""
    from cartpole.studies.rig_study import TARGETS

    model, kalman, difference = hil_rows(
        fmus[0], methods=("lqr",), estimators=("model", "kalman", "difference"),
        runs=(("catch", 30.0),), rates=(1000.0,), folder=tmp_path)
    assert model["balanced"] and model["u_rms_above_2hz_n"] <= TARGETS["u_rms_above_2hz_n"]
    assert model["u_peak_to_peak_n"] <= TARGETS["u_peak_to_peak_n"]
    assert model["max_abs_theta_last10_deg"] <= 1.0 and model["max_abs_x_m"] <= 0.25
    assert model["u_rms_above_2hz_n"] < kalman["u_rms_above_2hz_n"] \
        < difference["u_rms_above_2hz_n"]
    meta = json.loads((tmp_path / "lqr_kalman_catch_1000.csv-metadata.json").read_text())
    ran = meta["notes"][-1]["controller parameters that ran"]
    assert ran["method"] == 5 and ran["q_x"] == RIG_METHOD_GAINS["lqr"]["q_x"] == 0.25
    assert PAGE.startswith("<!-- written by: cartpole estimation --hil, on ")
    for line in hil_table([model, kalman, difference]).splitlines()[2:]:
        assert line in PAGE


def test_hil_config_refuses_an_unknown_estimator():
    with pytest.raises(ValueError, match=r"estimator='pd' is not allowed: choose one of "
                                         r"difference, kalman"):
        HilConfig(estimator="pd")


def test_cartpole_hil_takes_method_lqr_and_an_estimator(fmus, tmp_path):
    log = tmp_path / "h.csv"
    r = subprocess.run([sys.executable, "-m", "cartpole", "hil", "--clock", "virtual",
                        "--method", "lqr", "--estimator", "kalman", "--stop-time", "2",
                        "--no-plots", "--controller-fmu", str(fmus[0]), "--log", str(log)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "h_summary.json").read_text())
    assert summary["method"] == 5 and summary["balanced"]
    bad = subprocess.run([sys.executable, "-m", "cartpole", "hil", "--estimator", "pd",
                          "--log", str(tmp_path / "x.csv")], capture_output=True, text=True)
    assert bad.returncode == 2 and "invalid choice: 'pd'" in bad.stderr
    assert not (tmp_path / "x.csv").exists()
