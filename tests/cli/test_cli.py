"""The `cartpole` command refuses every user mistake with one line, status 2 and no output.

Each wrong invocation runs in-process through ``cartpole.cli.main`` in a private working
folder, so default outputs (``results/...``) would land there and be seen.
"""
import json
import argparse
import math
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from cartpole import cli, read_csv

STUDY_OK = 'methods = ["dsmc"]\n[grid]\ntheta0_deg = [-10.0]\n'

# (id, argv with {ctrl} {plant} {tmp} placeholders, files to make first, what stderr names)
WRONG = [
    ("no-subcommand", [], {}, "COMMAND"),
    ("unknown-subcommand", ["simulat"], {}, "'simulat'"),
    ("sweep-bench-no-runs", ["sweep-bench", "--runs", "0"], {}, "--runs: '0' is not allowed"),
    ("sweep-bench-missing-fmu", ["sweep-bench", "--plant-fmu", "{tmp}/nope.fmu"], {},
     "--plant-fmu: plant FMU"),
    ("describe-not-an-fmu", ["describe", "{tmp}/notes.txt"], {"notes.txt": "hello"},
     "notes.txt' is not an FMU: not a zip archive"),
    ("describe-a-folder", ["describe", "{tmp}/sub"], {"sub/": None}, "sub' is a folder"),
    ("describe-zip-without-model", ["describe", "{tmp}/empty.fmu"], {"empty.fmu": "zip"},
     "empty.fmu' is not an FMU"),
    ("stop-time-not-a-number", ["simulate", "--stop-time", "ten"], {}, "'ten' is not a"),
    ("stop-time-nan", ["simulate", "--stop-time", "nan", "--inprocess"], {}, "'nan'"),
    ("stop-time-inf", ["simulate", "--stop-time", "inf", "--inprocess"], {}, "'inf'"),
    ("negative-step", ["simulate", "--step", "-0.001", "--inprocess"], {}, "'-0.001'"),
    ("a-billion-and-more-steps", ["simulate", "--step", "1e-9", "--inprocess"], {},
     "1e+10 steps, at most 1e+09"),
    ("empty-out", ["simulate", "--inprocess", "--out", ""], {}, "--out '' is not allowed"),
    ("empty-sweep-out", ["sweep", "--out", ""], {}, "--out '' is not allowed: give a folder"),
    ("empty-fmu", ["simulate", "--controller-fmu", ""], {}, "--controller-fmu '' is not"),
    ("zero-substeps", ["simulate", "--substeps", "0"], {}, "--substeps: '0'"),
    ("fractional-substeps", ["simulate", "--substeps", "2.5"], {}, "'2.5' is not a whole"),
    ("unknown-method", ["simulate", "--method", "pid"], {}, "'pid'"),
    ("unknown-method-code", ["simulate", "--method", "7"], {}, "'7'"),
    ("unknown-scenario", ["simulate", "--scenario", "windy"], {}, "'windy'"),
    ("negative-u-max", ["simulate", "--u-max", "-1"], {}, "--u-max: '-1'"),
    ("set-nan", ["simulate", "--inprocess", "--set", "theta0=nan"], {}, "'theta0=nan'"),
    ("set-unknown-name", ["simulate", "--inprocess", "--set", "foo=1"], {}, "'foo'"),
    ("set-own-flag", ["simulate", "--inprocess", "--set", "u_max=3"], {}, "use --u-max"),
    ("set-twice", ["simulate", "--inprocess", "--set", "K=3", "--set", "K=4"], {},
     "--set K=... is given twice"),
    ("missing-fmu", ["simulate", "--controller-fmu", "{tmp}/nope.fmu", "--plant-fmu", "{plant}"],
     {}, "nope.fmu' not found"),
    ("non-fmu-file", ["simulate", "--controller-fmu", "{tmp}/notes.txt", "--plant-fmu",
                      "{plant}"], {"notes.txt": "hello"}, "notes.txt' is not an FMU"),
    ("folder-as-fmu", ["simulate", "--controller-fmu", "{ctrl}", "--plant-fmu", "{tmp}/sub"],
     {"sub/": None}, "sub' is a folder"),
    ("fmus-swapped", ["simulate", "--controller-fmu", "{plant}", "--plant-fmu", "{ctrl}"], {},
     "is not a controller FMU"),
    ("out-is-a-folder", ["simulate", "--out", "{tmp}/sub"], {"sub/": None}, "sub' is a folder"),
    ("out-under-a-file", ["simulate", "--out", "{tmp}/notes.txt/run.csv"],
     {"notes.txt": "hello"}, "notes.txt' is a file, not a folder"),
    ("out-unwritable", ["simulate", "--out", "/proc/cartpole-test/run.csv"], {},
     "'/proc' is not writable"),
    ("stop-time-not-whole-steps", ["simulate", "--stop-time", "0.0105"], {}, "stop_time=0.0105"),
    ("gain-out-of-range", ["simulate", "--set", "gamma1=2"], {}, "gamma1=2.0"),
    ("reproduce-missing-fmu", ["reproduce", "--plant-fmu", "{tmp}/nope.fmu"], {},
     "nope.fmu' not found"),
    ("reproduce-too-short", ["reproduce", "--stop-time", "0.01"], {}, "--stop-time 0.01"),
    ("reproduce-out-is-a-file", ["reproduce", "--out", "{tmp}/notes.txt"],
     {"notes.txt": "hello"}, "notes.txt' is a file"),
    ("study-missing", ["sweep", "--study", "{tmp}/nope.toml"], {}, "nope.toml' not found"),
    ("study-not-toml", ["sweep", "--study", "{tmp}/s.toml"], {"s.toml": "methods = [dsmc"},
     "s.toml' is not valid TOML"),
    ("study-unknown-key", ["sweep", "--study", "{tmp}/s.toml"], {"s.toml": "horizn = 5\n"},
     "key 'horizn'"),
    ("study-wrong-type", ["sweep", "--study", "{tmp}/s.toml"], {"s.toml": 'horizon = "ten"\n'},
     "horizon='ten'"),
    ("study-nan-in-grid", ["sweep", "--study", "{tmp}/s.toml"],
     {"s.toml": "[grid]\ntheta0_deg = [0.0, nan]\n"}, "grid value theta0_deg=nan is not allowed"),
    ("study-with-grid-option", ["sweep", "--study", "{tmp}/s.toml", "--grid", "dist_amp=0"],
     {"s.toml": STUDY_OK}, "--grid is not allowed with --study"),
    ("grid-unknown-axis", ["sweep", "--grid", "wind=1,2"], {}, "'wind'"),
    ("grid-nan", ["sweep", "--grid", "theta0_deg=0,nan"], {}, "'theta0_deg=0,nan'"),
    ("grid-empty-value", ["sweep", "--grid", "theta0_deg="], {}, "'theta0_deg='"),
    ("grid-axis-twice", ["sweep", "--grid", "dist_amp=0", "--grid", "dist_amp=1"], {},
     "--grid dist_amp is given twice"),
    ("range-without-samples", ["sweep", "--range", "theta0_deg=-10,10"], {}, "samples > 0"),
    ("range-reversed", ["sweep", "--range", "theta0_deg=10,-10", "--samples", "3"], {},
     "[10.0, -10.0]"),
    ("map-axes-unknown", ["sweep", "--map-axes", "theta0_deg"], {}, "'theta0_deg'"),
    ("zero-workers", ["sweep", "--workers", "0"], {}, "--workers: '0'"),
    ("old-horizon-flag", ["sweep", "--horizon", "5"], {}, "--horizon is now --stop-time"),
    ("sweep-stop-time-not-whole-steps", ["sweep", "--stop-time", "5.0005"], {},
     "stop_time=5.0005"),
    ("sweep-unknown-method", ["sweep", "--methods", "dsmc,pid"], {}, "'pid'"),
    ("sweep-out-is-a-file", ["sweep", "--grid", "dist_amp=0", "--out", "{tmp}/notes.txt"],
     {"notes.txt": "hello"}, "notes.txt' is a file"),
    ("sweep-out-unwritable", ["sweep", "--grid", "dist_amp=0", "--out", "/proc/cartpole-test"],
     {}, "--out '/proc/cartpole-test' cannot be written: folder '/proc' is not writable"),
    ("bench-zero-repeat", ["bench", "--repeat", "0"], {}, "--repeat: '0'"),
    ("bench-json-is-a-folder", ["bench", "--stop-time", "0.01", "--repeat", "1",
                                "--rss-stop-time", "0.01", "--json", "{tmp}/sub"],
     {"sub/": None}, "sub' is a folder"),
]


def _files(root):
    return {p.relative_to(root).as_posix(): p.stat().st_size for p in root.rglob("*")}


def _make(root, files):
    for name, text in files.items():
        path = root / name
        if text is None:
            path.mkdir(parents=True)
        elif text == "zip":
            with zipfile.ZipFile(path, "w") as z:
                z.writestr("readme.txt", "no modelDescription.xml here")
        else:
            path.write_text(text)


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _fmu_args(argv, fmus):
    """Good FMUs where the invocation names none, so only the planted mistake is wrong."""
    command = argv[0] if argv else None
    extra = []
    if command in ("simulate", "reproduce", "sweep", "bench", "sweep-bench"):
        for flag, path in (("--controller-fmu", fmus[0]), ("--plant-fmu", fmus[1])):
            if flag not in argv:
                extra += [flag, str(path)]
    return argv + extra


@pytest.mark.parametrize("argv, files, needle", [w[1:] for w in WRONG],
                         ids=[w[0] for w in WRONG])
def test_wrong_invocation_is_refused_with_one_line(argv, files, needle, fmus, workdir,
                                                   capsys):
    _make(workdir, files)
    before = _files(workdir)
    argv = [a.format(ctrl=fmus[0], plant=fmus[1], tmp=workdir) for a in argv]
    status = cli.main(_fmu_args(argv, fmus))
    out, err = capsys.readouterr()
    assert status == 2
    assert len(err.splitlines()) == 1, err
    assert needle in err, err
    assert out == ""
    assert _files(workdir) == before          # nothing created, nothing changed


def test_set_error_lists_the_accepted_names(workdir, capsys):
    assert cli.main(["simulate", "--inprocess", "--set", "foo=1"]) == 2
    listed = set(re.findall(r"\w+", capsys.readouterr().err.split("choose ")[1]))
    assert {"lambda1", "K", "Gamma", "eps", "m_p", "theta0", "d_freq", "df2_amp"} <= listed
    assert not listed & set(cli.OWN_FLAG)       # these have their own flags


def _faulting(fmus, out, stop="1", *extra):
    # Without enough force (u_max) the pole falls through horizontal, where the law
    # divides by cos(theta) = 0: the controller faults.
    return ["simulate", "--scenario", "none", "--set", "theta0=1.0", "--u-max", "0.01",
            "--stop-time", stop, "--out", str(out), "--controller-fmu", str(fmus[0]),
            "--plant-fmu", str(fmus[1]), *extra]


def test_a_run_that_faults_writes_no_file_and_says_how_to_get_the_rows(fmus, workdir, capsys):
    out = workdir / "runs" / "run.csv"
    assert cli.main(_faulting(fmus, out)) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "fmi2DoStep failed with status discard" in err
    assert f"{out} was not written" in err
    assert sorted(_files(workdir)) == []         # no file, and no empty folder left
    # The hint's horizon ends at the fault: that shorter run finishes and ends at horizontal.
    stop = err.split("--stop-time ")[1].split()[0]
    assert 0 < float(stop) < 1
    assert cli.main(_faulting(fmus, out, stop)) == 0
    rows = read_csv(out)
    assert rows["t"][-1] == pytest.approx(float(stop))
    assert abs(math.cos(rows["theta"][-1])) < 1e-3 and abs(math.cos(rows["theta"][-2])) >= 1e-3


def test_a_run_that_faults_keeps_an_earlier_file(fmus, workdir, capsys):
    out = workdir / "run.csv"
    out.write_text("an earlier run\n")
    assert cli.main(_faulting(fmus, out)) == 2
    assert out.read_text() == "an earlier run\n"
    assert sorted(_files(workdir)) == ["run.csv"]            # no .part file left either
    assert cli.main(_faulting(fmus, out, "1", "--inprocess")) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and f"{out} was not written" in err[1]
    assert out.read_text() == "an earlier run\n"


def test_output_folders_are_created_when_the_run_starts(workdir, capsys):
    assert cli.main(["simulate", "--inprocess", "--stop-time", "0.01"]) == 0
    assert cli.main(["simulate", "--inprocess", "--stop-time", "0.01",
                     "--out", "a/b/run.csv"]) == 0
    assert sorted(_files(workdir)) == ["a", "a/b", "a/b/run.csv", "a/b/run.csv-metadata.json",
                                       "results", "results/run.csv", "results/run.csv-metadata.json"]
    assert len(read_csv(workdir / "a" / "b" / "run.csv")) == 11


def test_default_outputs_are_under_results():
    parser = cli.build_parser()
    assert parser.parse_args(["simulate"]).out == "results/run.csv"
    assert parser.parse_args(["sweep"]).out == "results/sweep"
    assert parser.parse_args(["reproduce"]).out == "results"


def test_method_scenario_and_discretization_by_name_or_code():
    parser = cli.build_parser()
    args = parser.parse_args(["simulate", "--method", "2", "--scenario", "2",
                              "--discretization", "2"])
    assert (args.method, args.scenario, args.discretization) == ("dtsmc", "robust", "implicit")
    args = parser.parse_args(["sweep", "--methods", "1,astdtsmc"])
    assert args.methods == ["dsmc", "astdtsmc"]


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


# hil and rig-emulator write "(default X)" into each help line themselves, on/off flags
# included; the other subcommands leave the formatter to append it.
WRITTEN_OUT = {"hil", "rig-emulator"}


@pytest.mark.parametrize("command", sorted(_subparsers(cli.build_parser())))
def test_every_help_line_states_its_default(command):
    sub = _subparsers(cli.build_parser())[command]
    formatter = sub._get_formatter()
    options = [a for a in sub._actions if a.help != argparse.SUPPRESS   # hidden: an old name
               and not isinstance(a, argparse._HelpAction)]
    for action in options:
        if command in WRITTEN_OUT:
            assert action.help and "default" in action.help, (command, action.option_strings)
            continue
        if not action.option_strings or action.const is True:   # positional or on/off flag
            continue
        text = formatter._expand_help(action)
        assert "default" in text, (command, action.option_strings, text)
        if action.default not in (None, []):
            assert str(action.default) in text, (command, action.option_strings, text)
    if command in WRITTEN_OUT:
        assert len(options) >= 8
        text = sub.format_help()
        assert "(default 1000.0)" in text or "(default 9000)" in text


def test_the_same_flags_name_the_same_things():
    subs = _subparsers(cli.build_parser())
    flags = {name: {s for a in p._actions for s in a.option_strings} for name, p in subs.items()}
    for name in ("simulate", "reproduce", "sweep", "bench"):
        assert {"--controller-fmu", "--plant-fmu", "--out" if name != "bench" else "--json",
                "--stop-time"} <= flags[name], name
    assert "--horizon" not in subs["sweep"].format_help()


def test_a_small_sweep_through_the_command(fmus, tmp_path):
    # A process of its own: cartpole.studies.sweep's progress bar binds sys.stderr at import,
    # which pytest's capture swaps and closes between in-process tests.
    argv = ["sweep", "--methods", "dsmc,4", "--grid", "theta0_deg=-10", "--stop-time", "2.5",
            "--settle-s", "2", "--workers", "1", "--controller-fmu", str(fmus[0]),
            "--plant-fmu", str(fmus[1])]
    p = subprocess.run([sys.executable, "-m", "cartpole", *argv], capture_output=True,
                       text=True, cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = (tmp_path / "results" / "sweep" / "results.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[1].split(",")[1] == "dsmc"
    assert lines[2].split(",")[1] == "astdtsmc"
    assert "| dsmc | 1 |" in p.stdout and "| astdtsmc | 1 |" in p.stdout


def test_every_default_output_is_git_ignored():
    root = Path(__file__).resolve().parents[2]
    ignored = [line.lstrip("/") for line in (root / ".gitignore").read_text().split()]
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    outputs = {}
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.dest in ("out", "log") and action.default:
                outputs[(name, action.dest)] = Path(action.default)
    from cartpole.hil.master import new_log_path
    outputs[("hil", "log")] = new_log_path()             # a new name each run
    assert {k for k in outputs} >= {("simulate", "out"), ("reproduce", "out"),
                                     ("sweep", "out"), ("hil", "log")}
    for key, path in outputs.items():
        assert f"{path.parts[0]}/" in ignored, (key, path)
    # What the test session itself leaves in the tree is ignored too.
    assert {".hypothesis/", ".pytest_cache/", "dist/", ".venv/"} <= set(ignored)


def test_every_fmu_default_is_the_one_resolver_and_says_where_it_is():
    from cartpole.cosim import paths

    seen = 0
    for name, sub in _subparsers(cli.build_parser()).items():
        for action in sub._actions:
            kind = {"controller_fmu": "controller", "plant_fmu": "plant"}.get(action.dest)
            if kind:
                seen += 1
                assert action.default == str(paths.default(kind)), (name, action.dest)
                assert "in the working directory" in sub._get_formatter()._expand_help(action)
    # five subcommands take both; hil, hil-bench, rig-tune, rig-study, limit-cycle and
    # estimation the controller
    assert seen == 2 * 5 + 6


@pytest.mark.parametrize("finished", [False, True])
def test_an_interrupted_sweep_says_what_it_left(fmus, tmp_path, capsys, monkeypatch, finished):
    import cartpole.studies.sweep as sweep

    out = tmp_path / "study"

    def interrupted(study, folder, **kwargs):
        if finished:
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "results.csv").write_text("run\n0\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_study", interrupted)
    code = cli.main(["sweep", "--out", str(out), "--controller-fmu", str(fmus[0]),
                     "--plant-fmu", str(fmus[1])])
    err = capsys.readouterr().err
    assert code == 130
    if finished:
        assert f"the finished runs are in {out}/results.csv" in err
    else:
        assert "interrupted before any run finished: no results were written" in err
        assert "results.csv" not in err


@pytest.mark.parametrize("argv, message", [
    (["hil-bench", "--rate", "0"], "argument --rate: '0' is not allowed: give a finite number > 0"),
    (["hil-bench", "--controller-fmu", "nope.fmu"], "--controller-fmu: "),
    (["hil-bench", "--priority", "max"], "argument --priority: invalid choice: 'max'"),
    (["hil-bench", "--hogs", "0,x"], "argument --hogs: '0,x' is not allowed: give counts 0 to 8"),
    (["hil-bench", "--hogs", "9"], "argument --hogs: '9' is not allowed: give counts 0 to 8"),
    (["hil-bench", "--page", "p.md", "--plots"], "--page is not allowed with --plots"),
    (["rig-tune", "--workers", "0"], "argument --workers: '0' is not allowed"),
    (["rig-tune", "--workers", "1000"], "--workers 1000 is not allowed: give 1 to"),
    (["rig-tune", "--stage", "2"], "argument --stage: invalid choice: '2'"),
    (["rig-tune", "--controller-fmu", "nope.fmu"], "--controller-fmu: "),
])
def test_the_bench_and_tuning_subcommands_refuse_in_one_line(capsys, argv, message):
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err


def test_hil_bench_times_the_figures_of_a_log(fmus, tmp_path, capsys):
    out = tmp_path / "bench" / "plots.json"
    assert cli.main(["hil-bench", "--plots", "--stop-time", "2", "--controller-fmu",
                     str(fmus[0]), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["rows"] == 2000 and got["plot_s"] > 0
    assert f"({got['rows']} rows): {got['plot_s']:.2f} s" in capsys.readouterr().out


@pytest.mark.realtime
def test_hil_bench_writes_the_realtime_page_from_its_runs(fmus, tmp_path, capsys):
    """``--page``: per hog count the bare loop and the three HIL runs; every figure on the
    page is the run's summary (the JSON of the same runs)."""
    from cartpole.studies.hil_bench import REALTIME_RUNS

    page, out = tmp_path / "realtime.md", tmp_path / "realtime.json"
    assert cli.main(["hil-bench", "--page", str(page), "--json", str(out), "--stop-time",
                     "0.5", "--hogs", "0,1", "--priority", "normal", "--controller-fmu",
                     str(fmus[0])]) == 0
    text = page.read_text()
    assert text.startswith("<!-- written by: cartpole hil-bench --page FILE --stop-time 0.5 "
                           "--rate 1000 --priority normal --hogs 0,1, on ")
    rows = json.loads(out.read_text())
    assert [(r["hogs"], r["run"]) for r in rows] == [
        (n, run) for n in (0, 1) for run in ("bare paced loop", *(r[0] for r in REALTIME_RUNS))]
    table = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(table) == len(rows)
    for line, r in zip(table, rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[0] == str(r["hogs"]) and cells[1].startswith(r["run"])
        if "summary" in r:
            s = r["summary"]
            assert cells[2] == s["stop_reason"] and cells[4] == str(s["samples"])
            assert cells[5] == str(s["overruns"])
            assert cells[6] == f"{s['lateness_us']['p99']:.0f}"
            assert cells[11] == f"{s['max_abs_x_m']:.3f}"
        else:
            assert cells[4] == str(r["bare"]["periods"]) == "500"


@pytest.mark.realtime
def test_hil_bench_live_writes_the_live_views_cost_from_its_runs(fmus, tmp_path):
    """``--live --page``: a catch with the page closed, then open in a headless Chromium; the
    page's figures are the JSON's of the same two runs."""
    page, out = tmp_path / "live.md", tmp_path / "live.json"
    assert cli.main(["hil-bench", "--live", "--page", str(page), "--json", str(out),
                     "--stop-time", "1", "--priority", "normal", "--controller-fmu",
                     str(fmus[0])]) == 0
    text = page.read_text()
    assert text.startswith("<!-- written by: cartpole hil-bench --page FILE --stop-time 1 "
                           "--rate 1000 --priority normal --live --tabs 1, on ")
    r = json.loads(out.read_text())
    assert r["open"]["pages"] >= 1                      # the browser's page did attach
    rows = [line for line in text.splitlines() if line.startswith(("| closed", "| open"))]
    assert len(rows) == 2
    for line, name in zip(rows, ("closed", "open")):
        cells = [c.strip() for c in line.strip("|").split("|")]
        f = r[name]
        assert cells[1:5] == [f"{f[k]:.0f}" for k in ("p50_us", "p99_us", "p999_us", "max_us")]
        assert cells[5] == f"{f['overruns']} of {f['periods_run']}"
