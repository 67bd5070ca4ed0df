"""A sweep whose runs crash their Dask worker records every good run (issue 11, part 3).

The crashes are injected from outside the production code: a Dask worker preload (Dask's
own start-up hook, ``distributed.worker.preload``) wraps ``cartpole.studies.sweep.run_one`` in each
worker process so that chosen points kill their process, by SIGKILL or by a segfault, as an
FMU that crashes its host would.
"""
import math
import textwrap

import dask
import distributed  # noqa: F401  (its config defaults load before dask.config.set)
import pytest

from cartpole.studies.sweep import Study, case_for, read_results, run_study, score

# theta0_deg of the points that crash their worker, and how.
SIGKILL_AT, SEGFAULT_AT = 5.0, 25.0
STUDY = dict(methods=["dtsmc"], grid={"theta0_deg": [-20.0, SIGKILL_AT, -10.0, 10.0,
                                                     SEGFAULT_AT, 20.0]},
             horizon=1.0, settle_s=0.5)

CRASHING_WORKER = """
import ctypes, os, signal

import cartpole.studies.sweep as sweep

# Dask may run a preload twice in one process: wrap the real function once.
_real = getattr(sweep, "_unwrapped_run_one", sweep.run_one)
sweep._unwrapped_run_one = _real


def run_one(run, *args, **kwargs):
    if run["theta0_deg"] == {sigkill!r}:
        os.kill(os.getpid(), signal.SIGKILL)
    if run["theta0_deg"] == {segfault!r}:
        ctypes.string_at(0)                       # a segfault, as in a crashing FMU
    return _real(run, *args, **kwargs)


sweep.run_one = run_one
"""


def preload(tmp_path, text):
    path = tmp_path / "fault_preload.py"
    path.write_text(textwrap.dedent(text))
    return {"distributed.worker.preload": [str(path)]}


@pytest.fixture
def private_tmpdir(tmp_path, monkeypatch):
    # A killed worker cannot delete its FMU copies: keep them in this test's own folder.
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    return tmp


def test_a_study_whose_runs_crash_their_workers_records_every_good_run(fmus, tmp_path,
                                                                       private_tmpdir):
    from cartpole.cosim.master import CoSimulation

    study = Study(**STUDY)
    out = tmp_path / "out"
    config = preload(tmp_path, CRASHING_WORKER.format(sigkill=SIGKILL_AT, segfault=SEGFAULT_AT))
    # Dask's default is 3; 1 keeps the test short (each crashing run kills 2 workers).
    with dask.config.set({**config, "distributed.scheduler.allowed-failures": 1}):
        table = run_study(study, out, workers=2, controller_fmu=fmus[0], plant_fmu=fmus[1],
                          progress=False)
    rows = {r["run"]: r for r in read_results(out / "results.csv")}
    runs = study.runs()
    assert sorted(rows) == [r["run"] for r in runs]               # every run is recorded
    crashing = [r for r in runs if r["theta0_deg"] in (SIGKILL_AT, SEGFAULT_AT)]
    for run in runs:
        if run in crashing:
            continue
        # A good run has the numbers of the same run co-simulated directly, here.
        with CoSimulation(case_for(run, study.horizon), *fmus) as sim:
            sim.run()
            want = score(sim.result(), study)
        row = rows[run["run"]]
        assert row["ok"], row
        assert {k: row[k] for k in want} == want, run
    for run in crashing:                      # a failure, with its own reason
        row = rows[run["run"]]
        assert not row["ok"] and not row["balanced"], row
        assert row["reason"].startswith("the worker running it died 2 times: "), row
        assert "Cancelled" not in row["reason"]
        assert all(math.isnan(row[k]) for k in ("iae_x1", "iae_x3", "final_x_m"))
    assert table["dtsmc"]["errors"] == 2 and table["dtsmc"]["runs"] == 6
    # Nothing is left to do: --resume runs nothing and keeps every row as it was.
    before = (out / "results.csv").read_bytes()
    again = run_study(study, out, resume=True, workers=1, controller_fmu=fmus[0],
                      plant_fmu=fmus[1], progress=False)
    assert again == table and (out / "results.csv").read_bytes() == before


LOSING_WORKER = """
import os, time
from pathlib import Path

import cartpole.studies.sweep as sweep
from distributed import Future, get_client, get_worker

_real = getattr(sweep, "_unwrapped_run_one", sweep.run_one)
sweep._unwrapped_run_one = _real
TRIES = Path({tries!r})


def tried(run):
    # Count this try across worker processes: one file per try.
    n = 1
    while True:
        try:
            os.close(os.open(TRIES / f"{{run['run']}}_{{n}}", os.O_CREAT | os.O_EXCL))
            return n
        except FileExistsError:
            n += 1


def run_one(run, *args, **kwargs):
    n = tried(run)
    if (run["theta0_deg"] == {flaky!r} and n <= 2) or run["theta0_deg"] == {lost!r}:
        # Dask cancels this very run, as when data it needed went with a worker.
        client = get_client()
        client.cancel([Future(get_worker().get_current_task(), client)], force=True)
        time.sleep(1.0)                          # the cancel lands before any result
    return _real(run, *args, **kwargs)


sweep.run_one = run_one
"""


def test_a_lost_run_is_retried_a_bounded_number_of_times_then_left_to_resume(
        fmus, tmp_path, private_tmpdir, capsys):
    from cartpole.cosim.master import CoSimulation
    from cartpole.studies.sweep import RETRIES

    flaky, lost = -10.0, 10.0                    # lost twice, then runs; lost every time
    study = Study(methods=["dtsmc"], grid={"theta0_deg": [-20.0, flaky, lost, 20.0]},
                  horizon=1.0, settle_s=0.5)
    tries = tmp_path / "tries"
    tries.mkdir()
    out = tmp_path / "out"
    config = preload(tmp_path, LOSING_WORKER.format(tries=str(tries), flaky=flaky, lost=lost))
    with dask.config.set(config):
        table = run_study(study, out, workers=2, controller_fmu=fmus[0], plant_fmu=fmus[1],
                          progress=False)
    by_theta = {r["theta0_deg"]: r for r in study.runs()}
    count = {t: len(list(tries.glob(f"{r['run']}_*"))) for t, r in by_theta.items()}
    assert count == {-20.0: 1, flaky: 3, lost: 1 + RETRIES, 20.0: 1}
    rows = {r["theta0_deg"]: r for r in read_results(out / "results.csv")}
    assert sorted(rows) == [-20.0, flaky, 20.0]      # the lost run is not a failure row
    assert all(r["ok"] and not r["reason"] for r in rows.values())
    with CoSimulation(case_for(by_theta[flaky], study.horizon), *fmus) as sim:
        sim.run()
        want = score(sim.result(), study)
    assert {k: rows[flaky][k] for k in want} == want
    assert table["dtsmc"]["runs"] == 3 and table["dtsmc"]["errors"] == 0
    err = capsys.readouterr().err
    assert (f"1 run of 4 not done: its result was lost {1 + RETRIES} times (cancelled or a "
            "worker gone; last: FutureCancelledError") in err
    assert "the same study with --resume (resume=True) runs them" in err
    # Resumed on workers that lose nothing, the study is complete and the rest as it was.
    before = (out / "results.csv").read_text()
    full = run_study(study, out, resume=True, workers=1, controller_fmu=fmus[0],
                     plant_fmu=fmus[1], progress=False)
    assert (out / "results.csv").read_text().startswith(before)
    assert sorted(r["theta0_deg"] for r in read_results(out / "results.csv")) == sorted(by_theta)
    assert full["dtsmc"]["runs"] == 4 and full["dtsmc"]["errors"] == 0
    assert "not done" not in capsys.readouterr().err


def test_the_command_exits_3_while_runs_are_left_to_resume(fmus, tmp_path, private_tmpdir):
    from cartpole.cli import main

    study = tmp_path / "study.toml"
    study.write_text('methods = ["dtsmc"]\nhorizon = 1.0\nsettle_s = 0.5\n'
                     '[grid]\ntheta0_deg = [-20.0, 10.0]\n')
    tries = tmp_path / "tries"
    tries.mkdir()
    out = tmp_path / "out"
    args = ["sweep", "--study", str(study), "--out", str(out), "--workers", "1",
            "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])]
    config = preload(tmp_path, LOSING_WORKER.format(tries=str(tries), flaky=99.0, lost=10.0))
    with dask.config.set(config):
        assert main(args) == 3
    assert main([*args, "--resume"]) == 0
    assert len(read_results(out / "results.csv")) == 2


def test_the_dead_worker_reason_counts_the_deaths_dask_allows_by_default():
    # docs/how-to/studies.md quotes "the worker running it died 4 times" for Dask's default setting.
    from distributed.scheduler import KilledWorker

    from cartpole.studies.sweep import _dead_worker_reason

    allowed = dask.config.get("distributed.scheduler.allowed-failures")
    reason = _dead_worker_reason(KilledWorker("run-x", None, allowed))
    assert reason.startswith("the worker running it died 4 times: each of the 4 worker "
                             "processes that ran it ended while running it")
