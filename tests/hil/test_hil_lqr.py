"""The LQR baseline and the estimators in the HIL master, on the sim rig."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cartpole.hil.master import HilConfig
from cartpole.hil.presets import RIG_METHOD_GAINS
from cartpole.studies.estimation import hil_rows, hil_table

PAGE = (Path(__file__).resolve().parents[2] / "docs" / "explanation" / "lqr-estimation.md").read_text()


def test_lqr_with_the_kalman_estimator_meets_the_rig_targets(fmus, tmp_path):
    """Issue 14's targets, nominal rig, 1 kHz, catch 30 s: no sample at the force limit, sign
    changes at <= 5 % of the samples, RMS of u above its 20 ms average <= 0.5 N, |theta| <=
    1 deg over the last 10 s, |x| <= 0.25 m; with today's filtered differences the same
    loop misses the force targets. docs/explanation/lqr-estimation.md's rows are these runs."""
    kalman, difference = hil_rows(fmus[0], methods=("lqr",), estimators=("kalman", "difference"),
                                  runs=(("catch", 30.0),), rates=(1000.0,), folder=tmp_path)
    assert kalman["balanced"] and kalman["at_limit"] == 0 and kalman["sign_changes"] <= 0.05
    assert kalman["rms_above_average"] <= 0.5
    assert kalman["max_theta_last_10s"] <= 1.0 and kalman["max_x"] <= 0.25
    assert difference["rms_above_average"] > 0.5
    assert difference["sign_changes"] > kalman["sign_changes"]
    meta = json.loads((tmp_path / "lqr_kalman_catch_1000.csv-metadata.json").read_text())
    ran = meta["notes"][-1]["controller parameters that ran"]
    assert ran["method"] == 5 and ran["q_x"] == RIG_METHOD_GAINS["lqr"]["q_x"] == 0.25
    for line in hil_table([kalman, difference]).splitlines()[2:]:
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
