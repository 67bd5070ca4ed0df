"""What a new user hit in the first hour: refused input that names itself, outputs with
units, nothing left behind by a refused run."""
import os
import re

import pytest

import controller
from cartpole.cli import main
from cartpole.cosim.case import Case
from cartpole.errors import ExitStatus
from cartpole.hil.rigfile import MAX_TOML_DEPTH
from cartpole.results.records import INDEX_COLUMNS, INDEX_UNITS


def test_help_of_case_lists_every_method_and_scenario():
    import plant

    doc = Case.__doc__
    line = next(ln for ln in doc.splitlines() if ln.strip().startswith("method :"))
    assert re.findall(r"'(\w+)'", line) == list(controller.METHODS)
    assert "'lqr'" in line
    line = next(ln for ln in doc.splitlines() if ln.strip().startswith("scenario :"))
    assert re.findall(r"'(\w+)'", line) == list(plant.SCENARIOS)


def test_simulate_prints_each_index_with_its_unit(capsys, tmp_path):
    assert main(["simulate", "--inprocess", "--stop-time", "0.05",
                 "--out", str(tmp_path / "run.csv")]) == ExitStatus.OK
    lines = capsys.readouterr().out.splitlines()
    printed = {ln.split()[0]: ln.split(None, 2)[2] for ln in lines[:len(INDEX_COLUMNS)]}
    assert printed == dict(zip(INDEX_COLUMNS, INDEX_UNITS))
    assert printed["iae_x1"] == "deg s" and printed["u_total_variation"] == "N"


@pytest.mark.parametrize("value", ["1e308", "-4", "3.2"])
def test_an_initial_angle_out_of_range_is_refused_before_any_folder_is_made(
        capsys, tmp_path, monkeypatch, value):
    monkeypatch.chdir(tmp_path)
    code = main(["simulate", "--inprocess", "--set", f"theta0={value}"])
    err = capsys.readouterr().err
    assert code == ExitStatus.USAGE
    assert f"theta0={float(value)!r} is not allowed: it must lie in [-3.14159, 3.14159] " \
           "rad" in err, err
    assert list(tmp_path.iterdir()) == []            # no empty results/


def test_a_run_that_fails_leaves_no_empty_folder(capsys, tmp_path):
    """Allowed values, a run that faults (the pole passes horizontal): no file, no folder."""
    out = tmp_path / "a" / "b" / "run.csv"
    code = main(["simulate", "--inprocess", "--scenario", "none", "--set", "omega0=900",
                 "--out", str(out)])
    assert code == ExitStatus.USAGE and "was not written" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def _sweep(capsys, path) -> str:
    code = main(["sweep", "--study", str(path), "--out", str(path.parent / "out")])
    err = capsys.readouterr().err
    assert code == ExitStatus.USAGE and err.count("\n") == 1, err
    assert not (path.parent / "out").exists()
    return err


def test_an_empty_study_file_is_refused(capsys, tmp_path):
    for text in ("", "# nothing but a comment\n"):
        path = tmp_path / "empty.toml"
        path.write_text(text)
        err = _sweep(capsys, path)
        assert f"--study '{path}' is empty: give the study's fields (methods, grid" in err, err


def test_a_study_nested_too_deep_names_the_file_and_the_limit(capsys, tmp_path):
    for depth in (MAX_TOML_DEPTH + 1, 5000):         # parsed then refused; beyond recursion
        path = tmp_path / "deep.toml"
        path.write_text("grid = " + "[" * depth + "1" + "]" * depth + "\n")
        err = _sweep(capsys, path)
        assert "recursion" not in err
        assert (f"--study '{path}' is not allowed: its tables or arrays are nested too "
                f"deeply (more than {MAX_TOML_DEPTH} levels)") in err, err


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_a_study_that_is_no_regular_file_says_what_it_is(capsys, tmp_path, kind):
    if kind == "fifo":
        path = tmp_path / "study.toml"
        os.mkfifo(path)                               # opening it to read would hang
        what = "a FIFO (named pipe)"
    elif kind == "device":
        path, what = "/dev/zero", "a character device"
    else:
        path, what = tmp_path, "a folder"
    code = main(["sweep", "--study", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == ExitStatus.USAGE, err
    assert f"--study '{path}' is not allowed: it is not a regular file but {what}: give a " \
           "TOML file" in err, err
    assert "not found" not in err


def test_a_rig_file_that_is_a_fifo_says_so(capsys, tmp_path):
    path = tmp_path / "rig.toml"
    os.mkfifo(path)
    assert main(["hil", "--rig", f"sim:{path}", "--log", str(tmp_path / "o" / "h.csv")]) == 2
    assert f"rig file '{path}' is not allowed: it is not a regular file but a FIFO" in \
        capsys.readouterr().err


def _subcommand_actions():
    import argparse

    from cartpole.cli import build_parser
    top = build_parser()
    for action in top._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                for a in sub._actions:
                    yield name, a


def test_no_option_parses_its_number_with_a_bare_float_or_int():
    """A bare ``type=float`` says "invalid float value: 'abc'" (argparse's text); every
    number goes through one of the CLI's types, which name the value and what is allowed."""
    bare = [f"{name} {'/'.join(a.option_strings)}" for name, a in _subcommand_actions()
            if a.type in (float, int)]
    assert not bare, bare


@pytest.mark.parametrize("argv, option", [
    (["hil", "--rate", "abc"], "--rate"),
    (["hil", "--max-late-periods", "2.5"], "--max-late-periods"),
    (["rig-emulator", "--port", "x"], "--port"),
    (["rig-check", "--volts", "nan"], "--volts"),
])
def test_a_number_that_is_none_is_refused_naming_it(capsys, argv, option):
    assert main(argv) == ExitStatus.USAGE
    err = capsys.readouterr().err
    value = argv[-1]
    assert f"argument {option}: {value!r} is not a" in err
    assert f"see cartpole {argv[0]} --help" in err
