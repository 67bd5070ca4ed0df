"""Robustness studies on a two-worker LocalCluster."""
import csv
import tempfile
from pathlib import Path

import pytest

from cartpole.sweep import Study, read_results, run_study

STUDY = dict(methods=["dsmc", "astdtsmc"], ranges={"theta0_deg": [-50.0, 30.0],
             "dist_amp": [0.0, 0.5], "m_p_err_pct": [-150.0, 50.0]}, samples=5, seed=1,
             horizon=3.0, theta_tol_deg=5.0, x_limit=20.0)


def table_and_rows(out):
    rows = read_results(out / "results.csv")
    return (out / "table.md").read_text(), [{k: v for k, v in r.items()} for r in rows]


def test_study_is_deterministic_and_records_failures(fmus, tmp_path):
    a = run_study(Study(**STUDY), tmp_path / "a", workers=2, controller_fmu=fmus[0],
                  plant_fmu=fmus[1], progress=False)
    b = run_study(Study(**STUDY), tmp_path / "b", workers=2, controller_fmu=fmus[0],
                  plant_fmu=fmus[1], progress=False)
    ta, ra = table_and_rows(tmp_path / "a")
    tb, rb = table_and_rows(tmp_path / "b")
    assert a == b and ta == tb
    assert [r["run"] for r in ra] == list(range(10))
    assert repr(ra) == repr(rb)
    failed = [r for r in ra if not r["ok"]]
    assert failed and all("m_p=" in r["reason"] and "is not allowed" in r["reason"]
                          for r in failed)
    assert all(r["ok"] for r in ra if r["m_p_err_pct"] > -100)
    for png in ("success_map.png", "iae_distribution.png"):
        assert (tmp_path / "a" / png).read_bytes()[:4] == b"\x89PNG"
    # The workers have ended and taken their FMU copies with them.
    left = [d for d in Path(tempfile.gettempdir()).glob("cartpole_sweep_*")
            if not Path(f"/proc/{d.name.split('_')[2]}").exists()]
    assert not left, left


def test_resume_after_an_interruption_gives_the_same_table(fmus, tmp_path):
    full = run_study(Study(**STUDY), tmp_path / "full", workers=2, controller_fmu=fmus[0],
                     plant_fmu=fmus[1], progress=False)
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        run_study(Study(**STUDY), out, workers=2, controller_fmu=fmus[0], plant_fmu=fmus[1],
                  progress=False, stop_after=4)
    with open(out / "results.csv") as f:
        kept = list(csv.DictReader(f))
    assert 4 <= len(kept) < 10                      # nothing finished was lost
    with open(out / "results.csv", "a") as f:       # a crash in the middle of a write
        f.write("9,astdtsmc,-12.5")
    resumed = run_study(Study(**STUDY), out, workers=2, resume=True, controller_fmu=fmus[0],
                        plant_fmu=fmus[1], progress=False)
    rows = read_results(out / "results.csv")
    assert sorted(r["run"] for r in rows) == list(range(10))
    assert resumed == full
    assert table_and_rows(out)[0] == table_and_rows(tmp_path / "full")[0]


def test_study_validation_and_toml(tmp_path):
    with pytest.raises(ValueError, match="axis 'mass' is not allowed"):
        Study(grid={"mass": [1.0]})
    with pytest.raises(ValueError, match="method 'pid' is not allowed"):
        Study(methods=["pid"])
    f = tmp_path / "study.toml"
    f.write_text('methods = ["dtsmc"]\nhorizon = 4.0\n[grid]\ntheta0_deg = [-20.0, 20.0]\n'
                 'dist_amp = [0.0, 0.1, 0.2]\n')
    s = Study.from_file(f)
    runs = s.runs()
    assert len(runs) == 6 and runs[5]["theta0_deg"] == 20.0 and runs[5]["dist_amp"] == 0.2
