import csv

import numpy as np
import pytest

from cartpole import read_csv
from cartpole.cli import main
from cartpole.reproduce import reproduce

COLUMNS = "scenario,method,iae_x1,iae_x3,itae_x1,itae_x3,beta_hat_end,u_total_variation,x3_peak"


def test_reproduce_on_a_short_horizon_writes_every_file(fmus, tmp_path, capsys):
    out = tmp_path / "res"
    report = reproduce(out, stop_time=0.5, controller_fmu=fmus[0], plant_fmu=fmus[1])
    assert "[8/8] robust" in capsys.readouterr().err
    with open(out / "indices.csv") as f:
        assert f.readline().strip() == COLUMNS
        rows = list(csv.DictReader(open(out / "indices.csv")))
    assert [(r["scenario"], r["method"]) for r in rows] == [
        (sc, m) for sc in ("nominal", "robust") for m in ("dsmc", "dtsmc", "adtsmc", "astdtsmc")]
    for r in rows:
        assert all(np.isfinite(float(r[k])) for k in COLUMNS.split(",")[2:])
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
    (["--stop-time", "-1"], "stop_time=-1.0 is not allowed"),
    (["--controller-fmu", "missing.fmu"], "not found: build it"),
])
def test_simulate_command_reports_bad_input(fmus, tmp_path, capsys, args, message):
    base = ["simulate", "--stop-time", "0.05", "--out", str(tmp_path / "r.csv"),
            "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])]
    assert main(base + args) == 2
    assert message in capsys.readouterr().err
