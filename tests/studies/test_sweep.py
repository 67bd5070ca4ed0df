"""Robustness studies on a two-worker LocalCluster."""
import csv
import os
import signal
import threading
from dataclasses import asdict
from pathlib import Path

import pytest
from tqdm import tqdm

from cartpole.studies.sweep import Study, read_results, run_study

STUDY = dict(methods=["dsmc", "astdtsmc"], ranges={"theta0_deg": [-50.0, 30.0],
             "dist_amp": [0.0, 0.5], "m_p_err_pct": [-150.0, 50.0]}, samples=5, seed=1,
             horizon=3.0, theta_tol_deg=5.0, x_limit=20.0)


def table_and_rows(out):
    rows = read_results(out / "results.csv")
    return (out / "table.md").read_text(), [{k: v for k, v in r.items()} for r in rows]


class _Watch(threading.Thread):
    """Every name that stands in ``folder`` while the ``with`` block runs (polled)."""

    def __init__(self, folder):
        super().__init__(daemon=True)
        self.folder, self.seen, self.done = folder, set(), threading.Event()

    def run(self):
        while not self.done.wait(0.01):
            self.seen.update(os.listdir(self.folder))

    def __enter__(self):
        self.start()
        return self.seen

    def __exit__(self, *exc):
        self.done.set()
        self.join()


def test_study_is_deterministic_and_records_failures(fmus, tmp_path, monkeypatch):
    # The workers (spawned processes) make their FMU folders in a temp folder of this test's.
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    with _Watch(temp) as seen:
        a = run_study(Study(**STUDY), tmp_path / "a", workers=2, controller_fmu=fmus[0],
                      plant_fmu=fmus[1], progress=False)
    b = run_study(Study(**STUDY), tmp_path / "b", workers=2, controller_fmu=fmus[0],
                  plant_fmu=fmus[1], progress=False)
    ta, ra = table_and_rows(tmp_path / "a")
    tb, rb = table_and_rows(tmp_path / "b")
    assert a == b and ta == tb
    assert [r["run"] for r in ra] == list(range(10))
    page = (tmp_path / "a" / "sweep.md").read_text()       # the results page: its table
    assert page.startswith("<!-- written by: cartpole sweep, on ") and ta in page
    assert "10 runs of 3 s through the FMUs over `theta0_deg` drawn from -50 to 30" in page
    assert repr(ra) == repr(rb)
    failed = [r for r in ra if not r["ok"]]
    assert failed and all("m_p=" in r["reason"] and "is not allowed" in r["reason"]
                          for r in failed)
    assert all(r["ok"] for r in ra if r["m_p_err_pct"] > -100)
    for png in ("success_map.png", "iae_distribution.png"):
        assert (tmp_path / "a" / png).read_bytes()[:4] == b"\x89PNG"
    # Errors and lost balance are apart, and the table says what "balanced" means.
    for m, t in a.items():
        mine = [r for r in ra if r["method"] == m]
        assert t["errors"] == sum(not r["ok"] for r in mine)
        assert t["not_balanced"] == sum(r["ok"] and not r["balanced"] for r in mine)
        assert t["errors"] + t["not_balanced"] + t["balanced"] == t["runs"] == len(mine)
    assert ta.startswith("Balanced: the run finished with finite values and |theta| < 5 deg "
                         "and |x| < 20 m over its last 2 s")
    # The workers have ended and taken their FMU copies with them.
    assert any(name.startswith("cartpole_sweep_") for name in seen), seen
    assert not list(temp.glob("cartpole_sweep_*"))


class _CtrlCAfter4(tqdm):
    """The study's progress bar, which sends this process SIGINT at its fourth new result:
    Ctrl-C just after a row was written."""

    new = 0

    def update(self, n=1):
        super().update(n)
        self.new += n
        if self.new == 4:
            signal.raise_signal(signal.SIGINT)


def test_resume_after_an_interruption_gives_the_same_table(fmus, tmp_path, monkeypatch):
    import cartpole.studies.sweep as sweep

    full = run_study(Study(**STUDY), tmp_path / "full", workers=2, controller_fmu=fmus[0],
                     plant_fmu=fmus[1], progress=False)
    out = tmp_path / "cut"
    monkeypatch.setattr(sweep, "tqdm", _CtrlCAfter4)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)   # Ctrl-C as a terminal's
    try:
        with pytest.raises(KeyboardInterrupt):
            run_study(Study(**STUDY), out, workers=2, controller_fmu=fmus[0],
                      plant_fmu=fmus[1], progress=False)
    finally:
        signal.signal(signal.SIGINT, old)
    monkeypatch.undo()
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
    # Issue 11: what is not a study is a ValueError naming it (a TypeError from the
    # dataclass before, or a method 'd' of methods = "dsmc").
    for text, message in (("horizn = 5\n", r"s.toml': key 'horizn' is not allowed: choose "
                                           "from methods, grid"),
                          ('horizon = "ten"\n', "horizon='ten' is not allowed: give a number"),
                          ('methods = "dsmc"\n', "methods='dsmc' is not allowed: give a list"),
                          ("grid = 3\n", "grid=3 is not allowed: give a table"),
                          ("samples = true\n", "samples=True is not allowed: give an integer"),
                          ("methods = [dsmc\n", "s.toml' is not valid TOML")):
        (tmp_path / "s.toml").write_text(text)
        with pytest.raises(ValueError, match=message):
            Study.from_file(tmp_path / "s.toml")
    with pytest.raises(ValueError, match="nope.toml' not found"):
        Study.from_file(tmp_path / "nope.toml")


def test_zero_on_a_grid_runs_as_zero_and_rows_record_what_ran(fmus, tmp_path):
    study = Study(methods=["astdtsmc"], grid={"theta0_deg": [-30.0, 0.0],
                                              "dist_amp": [0.0, 0.2]}, horizon=2.5)
    run_study(study, tmp_path, workers=1, controller_fmu=fmus[0], plant_fmu=fmus[1],
              progress=False)
    rows = read_results(tmp_path / "results.csv")
    assert [(r["theta0_deg"], r["dist_amp"]) for r in rows] == [
        (-30.0, 0.0), (-30.0, 0.2), (0.0, 0.0), (0.0, 0.2)]
    # From upright without disturbance the pole never leaves it far; from -30 deg it does.
    upright_calm = rows[2]
    assert upright_calm["ok"] and upright_calm["max_abs_theta_deg"] < 1.0
    assert rows[0]["max_abs_theta_deg"] == pytest.approx(30.0)


def test_axes_recorded_are_read_back_from_the_fmus(fmus):
    from cartpole.cosim.master import CoSimulation
    from cartpole.studies.sweep import axes_that_ran, case_for

    run = {"method": "dtsmc", "theta0_deg": 12.5, "m_p_err_pct": -20.0, "m_c_err_pct": 0.0,
           "L_err_pct": 35.0, "dist_amp": 0.0, "dist_freq": 2.0}
    with CoSimulation(case_for(run, 1.0), *fmus) as sim:
        back = axes_that_ran(sim.parameters())
    assert back == pytest.approx({k: v for k, v in run.items() if k != "method"},
                                 rel=1e-12, abs=1e-12)


def test_default_criterion_counts_the_papers_own_cases_as_balanced():
    from cartpole.cosim.case import Case
    from cartpole.cosim.inprocess import simulate_inprocess
    from cartpole.studies.sweep import score

    study = Study()
    for scenario in ("nominal", "robust"):
        for method in study.methods:
            result = simulate_inprocess(Case(method, scenario, stop_time=study.horizon))
            assert score(result, study)["balanced"], (scenario, method)


@pytest.mark.parametrize("nominal", ["as shipped", "moved"])
def test_a_run_at_the_default_axes_is_the_nominal_case(monkeypatch, nominal):
    """A study's axes default to the plant's nominal scenario and its masses to the nominal
    plant: no copy of either, so a run with no axis set is the nominal case, also after the
    nominal scenario changes."""
    import dataclasses

    import numpy as np
    import plant.scenarios

    from cartpole.cosim.case import Case
    from cartpole.cosim.inprocess import simulate_inprocess
    from cartpole.studies.sweep import case_for

    if nominal == "moved":
        sc = plant.scenarios.SCENARIOS["nominal"]
        moved = dataclasses.replace(sc, x0=(-0.5, *sc.x0[1:]), perturbation=dataclasses.replace(
            sc.perturbation, d1_amp=0.3, d2_amp=0.3, d_freq=2.0))
        monkeypatch.setitem(plant.scenarios.SCENARIOS, "nominal", moved)
    run = Study(methods=["astdtsmc"], horizon=2.0, settle_s=1.0).runs()[0]
    got = simulate_inprocess(case_for(run, 2.0))
    want = simulate_inprocess(Case("astdtsmc", "nominal", stop_time=2.0))
    np.testing.assert_allclose(got.view("f8"), want.view("f8"), rtol=0, atol=1e-12)


def test_map_axes_and_missing_fmus_are_refused_before_anything_is_written(fmus, tmp_path):
    out = tmp_path / "never"
    with pytest.raises(ValueError, match=r"map axis 'mass' is not allowed"):
        run_study(Study(), out, map_axes=["theta0_deg", "mass"], controller_fmu=fmus[0],
                  plant_fmu=fmus[1], progress=False)
    with pytest.raises(FileNotFoundError, match=r"plant FMU .*nope.fmu' not found"):
        run_study(Study(), out, controller_fmu=fmus[0], plant_fmu=tmp_path / "nope.fmu",
                  progress=False)
    assert not out.exists()


def test_a_mistyped_fmu_or_an_unwritable_out_destroys_nothing_and_leaves_no_cluster(
        fmus, tmp_path):
    """Issue 11: without --resume a mistyped --plant-fmu deleted the study's results."""
    import psutil

    study = Study(methods=["dtsmc"], grid={"theta0_deg": [-10.0]}, horizon=1.0, settle_s=0.5)
    out = tmp_path / "study"
    run_study(study, out, workers=1, controller_fmu=fmus[0], plant_fmu=fmus[1], progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert "results.csv" in before
    with pytest.raises(FileNotFoundError, match=r"plant FMU .*nope.fmu' not found"):
        run_study(study, out, workers=1, controller_fmu=fmus[0],
                  plant_fmu=tmp_path / "nope.fmu", progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # A folder that cannot be written is refused before a cluster starts (one was left
    # running in this process, its workers too).
    children = {p.pid for p in psutil.Process().children(recursive=True)}
    with pytest.raises(ValueError, match="out '/proc/cartpole-test/study' cannot be written: "
                                         "folder '/proc' is not writable"):
        run_study(study, "/proc/cartpole-test/study", workers=1, controller_fmu=fmus[0],
                  plant_fmu=fmus[1], progress=False)
    assert {p.pid for p in psutil.Process().children(recursive=True)} <= children


def test_a_run_whose_fmus_run_other_values_is_an_error_row(fmus, monkeypatch):
    import cartpole.studies.sweep as sweep

    real = sweep.case_for
    monkeypatch.setattr(sweep, "case_for", lambda run, horizon: real({**run, "dist_amp": 0.3},
                                                                     horizon))
    study = Study(methods=["dtsmc"], grid={"dist_amp": [0.0]}, horizon=1.0, settle_s=0.5)
    blobs = dict(zip(sweep.FMU_FILES, (fmus[0].read_bytes(), fmus[1].read_bytes())))
    with sweep.WorkerFMUs(blobs) as worker_fmus:
        row = sweep.run_one(study.runs()[0], asdict(study), worker_fmus)
    assert not row["ok"] and "dist_amp: the study asked for 0.0, the FMUs run 0.3" in row["reason"]


def test_a_scheduler_that_cannot_be_used_or_too_many_workers_write_nothing(fmus, tmp_path):
    out = tmp_path / "never"
    with pytest.raises(RuntimeError, match=r"scheduler='bogus' cannot be used"):
        run_study(Study(), out, scheduler="bogus", controller_fmu=fmus[0], plant_fmu=fmus[1],
                  progress=False)
    with pytest.raises(ValueError, match=r"workers=1000 is not allowed: give 1 to"):
        run_study(Study(), out, workers=1000, controller_fmu=fmus[0], plant_fmu=fmus[1],
                  progress=False)
    assert not out.exists()


def test_fmu_copies_live_in_a_private_folder_and_planted_files_are_not_loaded(fmus):
    import os
    import stat

    import cartpole.studies.sweep as sweep

    blobs = dict(zip(sweep.FMU_FILES, (fmus[0].read_bytes(), fmus[1].read_bytes())))
    with sweep.WorkerFMUs(blobs) as worker_fmus:
        ctrl, plnt = map(Path, worker_fmus.paths())
        folder = worker_fmus.folder
        assert ctrl.is_relative_to(folder) and stat.S_IMODE(os.stat(folder).st_mode) == 0o700
        ctrl.write_bytes(b"planted")                 # someone replaced the copy
        again, _ = map(Path, worker_fmus.paths())
        assert again.read_bytes() == blobs["CartPoleController.fmu"]
    assert not folder.exists()


def test_worker_fmus_closed_during_a_run_are_freed_when_it_ends(fmus):
    # A worker that shuts down tears its plugin down while a run may still be running.
    import cartpole.studies.sweep as sweep
    from cartpole.cosim.case import Case

    blobs = dict(zip(sweep.FMU_FILES, (fmus[0].read_bytes(), fmus[1].read_bytes())))
    worker_fmus = sweep.WorkerFMUs(blobs)
    with worker_fmus.simulation(Case("dtsmc", stop_time=0.2)) as sim:
        folder = worker_fmus.folder
        worker_fmus.close()
        assert folder.exists()
        sim.run()                                  # the run in progress goes on
        assert len(sim.result()) == 201
    assert not folder.exists()
    with pytest.raises(RuntimeError, match="the worker's FMUs are closed"):
        worker_fmus.paths()                        # and nothing is written again


def test_resume_refuses_a_study_that_differs_in_anything(fmus, tmp_path):
    small = dict(methods=["dtsmc"], grid={"theta0_deg": [-10.0]}, horizon=2.5)
    run_study(Study(**small), tmp_path, workers=1, controller_fmu=fmus[0], plant_fmu=fmus[1],
              progress=False)
    before = (tmp_path / "results.csv").read_bytes()
    with pytest.raises(ValueError, match=r"differs in horizon.*resuming would mix results"):
        run_study(Study(**{**small, "horizon": 3.0}), tmp_path, resume=True, workers=1,
                  controller_fmu=fmus[0], plant_fmu=fmus[1], progress=False)
    with pytest.raises(ValueError, match=r"differs in theta_tol_deg"):
        run_study(Study(**small, theta_tol_deg=3.0), tmp_path, resume=True, workers=1,
                  controller_fmu=fmus[0], plant_fmu=fmus[1], progress=False)
    assert (tmp_path / "results.csv").read_bytes() == before


@pytest.mark.parametrize("fields, message", [
    ({"grid": {"theta0_deg": []}}, "grid of theta0_deg is empty"),
    ({"grid": {"dist_amp": [0.1, float("nan")]}}, "grid value dist_amp=nan is not allowed"),
    ({"ranges": {"dist_amp": [0.0, float("inf")]}, "samples": 3},
     "range of dist_amp=.* is not allowed: give two finite"),
    ({"ranges": {"dist_amp": [0.0, 0.1]}}, "ranges need samples > 0"),
    ({"methods": ["dsmc", "dsmc"]}, "give each method once"),
    ({"seed": -1}, "seed=-1 is not allowed"),
    ({"horizon": 2.0005}, "horizon: stop_time=2.0005 is not allowed: it must be a whole"),
    ({"grid": {"dist_amp": 0.1}}, "grid dist_amp=0.1 is not allowed: give a list"),
    # Far too many runs would fill memory before the first one starts.
    ({"ranges": {"dist_amp": [0.0, 0.1]}, "samples": 10 ** 9},
     r"4 x 1000000000 = 4000000000 runs: at most 1000000 are allowed"),
    ({"grid": {a: [0.0] * 100 for a in ("theta0_deg", "m_p_err_pct", "dist_amp")}},
     r"4 x 1000000 = 4000000 runs"),
    ({"ranges": {"dist_amp": [0.0, 0.1]}, "samples": 2.5}, "samples=2.5 is not allowed"),
])
def test_study_refuses_empty_or_non_finite_axes(fields, message):
    with pytest.raises(ValueError, match=message):
        Study(**fields)


def test_the_local_cluster_listens_on_loopback_only():
    import psutil

    from cartpole.studies.sweep import local_cluster

    with local_cluster(1) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        procs = [psutil.Process()] + psutil.Process().children(recursive=True)
        listening = {c.laddr.ip for p in procs for c in p.net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN}
    assert listening and listening <= {"127.0.0.1"}, listening


def test_ctrl_c_at_a_terminal_ends_the_sweep_with_one_message_not_the_workers_tracebacks(
        fmus, tmp_path):
    """Ctrl-C at a terminal signals the whole process group, the Dask workers included: only
    the command answers it (the workers ignore SIGINT), with its one line and exit code 130."""
    import subprocess
    import sys
    import time

    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "cartpole", "sweep", "--methods", "dsmc",
           "--grid", "theta0_deg=" + ",".join(str(v) for v in range(-40, 40, 4)),
           "--stop-time", "4", "--workers", "2", "--out", str(out),
           "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])]
    # Its own Dask scratch folder: the machine's is shared by every process on it.
    env = {**os.environ, "DASK_TEMPORARY_DIRECTORY": str(tmp_path / "dask")}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    results = out / "results.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and len(results.read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[0]
    os.killpg(proc.pid, signal.SIGINT)
    text = proc.communicate(timeout=60)[0]
    assert proc.returncode == 130, text
    lines = [ln for ln in text.replace("\r", "\n").splitlines()
             if ln.strip() and not ln.startswith("sweep:")]        # tqdm's bar
    assert lines == [f"interrupted: the finished runs are in {results}; the same command "
                     "with --resume runs the rest"], text


def test_the_robustness500_page_is_that_studys():
    """docs/results/robustness500.md is the sweep.md of `cartpole sweep --study
    studies/robustness500.toml`: its header names the file, its table has each of the
    study's methods with its count of runs, and the counts add up."""
    from cartpole.studies.sweep import read_study_file

    root = Path(__file__).resolve().parents[2]
    page = (root / "docs" / "results" / "robustness500.md").read_text()
    assert page.startswith("<!-- written by: cartpole sweep --study "
                           "studies/robustness500.toml, on ")
    study = Study(**read_study_file(root / "studies" / "robustness500.toml", "--study"))
    rows = {cells[0]: [int(c) for c in cells[1:5]] for cells in
            ([c.strip() for c in line.strip("|").split("|")] for line in page.splitlines()
             if line.startswith("| ") and not line.startswith(("| method", "|---")))}
    per_method = {m: sum(r["method"] == m for r in study.runs()) for m in study.methods}
    assert {m: v[0] for m, v in rows.items()} == per_method
    for runs, errors, not_balanced, balanced in rows.values():
        assert errors + not_balanced + balanced == runs
