import csv
import re

import numpy as np
import pytest

from cartpole import read_csv
from cartpole.cli import main
from cartpole.studies.reproduce import reproduce
from cartpole.results.records import tail

COLUMNS = ("scenario,method,Ts,iae_x1,iae_x3,itae_x1,itae_x3,beta_hat_end,u_total_variation,"
           "x3_peak,u_tv_per_s,u_rms_above_50hz,s1_band,u_reversals,u_step_p50")


def test_reproduce_on_a_short_horizon_writes_every_file(fmus, tmp_path, capsys):
    out = tmp_path / "res"
    report = reproduce(out, stop_time=1.0, controller_fmu=fmus[0], plant_fmu=fmus[1])
    assert "[8/8] robust" in capsys.readouterr().err
    with open(out / "indices.csv") as f:
        assert f.readline().strip() == COLUMNS
        rows = list(csv.DictReader(open(out / "indices.csv")))
    study = [(sc, m, "0.001") for sc in ("nominal", "robust")
             for m in ("dsmc", "dtsmc", "adtsmc", "astdtsmc")]
    chatter = [(sc, m, ts) for sc in ("nominal", "robust", "rig-catch")
               for m in ("astdtsmc", "astdtsmc-implicit") for ts in ("0.001", "0.005", "0.01")
               if (sc, m, ts) not in study]
    baseline = [(sc, "lqr", "0.001") for sc in ("nominal", "robust")]   # beside the paper's
    assert [(r["scenario"], r["method"], r["Ts"]) for r in rows] == study + chatter + baseline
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
            assert len(read_csv(out / "runs" / f"{sc}_{m}.csv")) == 1001
    text = report.read_text()
    assert "not reproduced" in text and "Table 2" in text and "35.9506" in text
    assert "Diagnostic, unphysical" in text
    _prose_holds_for_a_short_run(text, out)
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


def _prose_holds_for_a_short_run(text, out):
    """Nothing the 1 s report says about settling, balance or equilibria is false for it."""
    runs = {p.stem: read_csv(p) for p in (out / "runs").glob("*.csv")
            if not p.name.startswith("rig")}
    # No run of 1 s has come to rest: the pole still swings after the -60 / -40 deg start.
    assert not any(tail(r)["at_rest"] for r in runs.values())
    for claim in ("at rest near", "runs at rest", "Every run is at rest", "off the origin",
                  "perturbed equilibrium", "do not converge", "balances", "in the first swing",
                  "limit cycle of two samples", "leaves a limit cycle", "beside this report is",
                  "(the first swing)"):
        assert claim not in text, claim
    assert "(The docs' results page is the 10 s run; this one lasts 1 s.)" in text
    # A ranking sentence never names a method as both better and not.
    for line in text.splitlines():
        if "The ranking differs too:" in line and ", not " in line:
            said = line.split("The ranking differs too: ", 1)[1].split(" has the smallest")[0]
            ours, theirs = said.split(", not ")
            assert not set(ours.split(" and ")) & set(theirs.split(" and ")), line
    # No ordinary number in the prose is printed in exponent form (1.4e+02 for 140).
    summary = text.split("## Summary", 1)[1].split("## Table 2", 1)[0]
    assert not re.search(r"\d\.?\d*e\+\d\d", summary), summary
    table = text[text.index("## All indices"):].split("\n\n")[1].splitlines()[2:]
    assert len(table) == 8 and all(line.endswith("| no |") for line in table)
    assert "This run's horizon is 1 s, not the 10 s" in text
    assert "Where the states settle cannot be told from this run" in text
    assert "8 of 8 runs are not at rest" in text
    # Each "keeps |theta| <= X deg over the last W s" is the run's own maximum.
    for sc in ("nominal", "robust"):
        r = runs[f"{sc}_astdtsmc-implicit_10ms"]
        tl = tail(r)
        assert (f"{sc}: the implicit law keeps |theta| <= {tl['theta_max_deg']:.1f} deg over "
                f"the last {tl['window']:g} s, which is the whole run") in text
