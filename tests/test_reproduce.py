import csv

import numpy as np
import pytest

from cartpole import read_csv
from cartpole.cli import main
from cartpole.reproduce import reproduce

COLUMNS = ("scenario,method,Ts,iae_x1,iae_x3,itae_x1,itae_x3,beta_hat_end,u_total_variation,"
           "x3_peak,u_tv_per_s,u_rms_above_50hz,s1_band")


def test_reproduce_on_a_short_horizon_writes_every_file(fmus, tmp_path, capsys):
    out = tmp_path / "res"
    report = reproduce(out, stop_time=0.5, controller_fmu=fmus[0], plant_fmu=fmus[1])
    assert "[8/8] robust" in capsys.readouterr().err
    with open(out / "indices.csv") as f:
        assert f.readline().strip() == COLUMNS
        rows = list(csv.DictReader(open(out / "indices.csv")))
    study = [(sc, m, "0.001") for sc in ("nominal", "robust")
             for m in ("dsmc", "dtsmc", "adtsmc", "astdtsmc")]
    chatter = [(sc, m, ts) for sc in ("nominal", "robust", "rig-catch")
               for m in ("astdtsmc", "astdtsmc-implicit") for ts in ("0.001", "0.005", "0.01")
               if (sc, m, ts) not in study]
    assert [(r["scenario"], r["method"], r["Ts"]) for r in rows] == study + chatter
    for r in rows:
        finite = [k for k in COLUMNS.split(",")[3:]
                  if not (r["scenario"] == "rig-catch" and k == "beta_hat_end")]
        assert all(np.isfinite(float(r[k])) for k in finite), r
        assert float(r["iae_x1"]) > 0
    for sc in ("nominal", "robust"):
        for name in ("pole_angle", "cart_position", "sliding_surfaces", "control_input"):
            png = out / f"{sc}_{name}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        for m in ("dsmc", "astdtsmc"):
            assert len(read_csv(out / "runs" / f"{sc}_{m}.csv")) == 501
    text = report.read_text()
    assert "not reproduced" in text and "Table 2" in text and "35.9506" in text
    assert "Diagnostic, unphysical" in text
    assert "## Chattering: explicit against implicit super-twisting" in text
    assert (out / "chattering.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The implicit law at 1 ms varies u far less than the explicit one, even over 0.5 s.
    tv = {(r["scenario"], r["method"], r["Ts"]): float(r["u_tv_per_s"]) for r in rows}
    assert tv["nominal", "astdtsmc-implicit", "0.001"] < 0.1 * tv["nominal", "astdtsmc", "0.001"]


def test_simulate_command_writes_one_case(fmus, tmp_path, capsys):
    out = tmp_path / "run.csv"
    rc = main(["simulate", "--method", "dtsmc", "--scenario", "robust", "--stop-time", "0.2",
               "--out", str(out), "--set", "K=50", "--set", "theta0=-0.5",
               "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])])
    assert rc == 0
    r = read_csv(out)
    assert len(r) == 201 and r["theta"][0] == pytest.approx(-0.5)
    assert "iae_x1" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--set", "gamma1=2"], "gamma1=2.0 is not allowed: it must lie in (0, 1]"),
    (["--set", "nonsense=1"], "'nonsense'"),
    (["--stop-time", "-1"], "--stop-time: '-1' is not allowed"),
    (["--controller-fmu", "missing.fmu"], "not found: build it"),
])
def test_simulate_command_reports_bad_input(fmus, tmp_path, capsys, args, message):
    base = ["simulate", "--stop-time", "0.05", "--out", str(tmp_path / "r.csv"),
            "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])]
    assert main(base + args) == 2
    assert message in capsys.readouterr().err
