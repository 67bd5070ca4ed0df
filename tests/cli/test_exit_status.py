"""The exit statuses: one table (cartpole.errors.ExitStatus) that every status the command
returns comes from, its docs page, and the start-up failure of a HIL run whose rig never
answers."""
import ast
import importlib
import os
from pathlib import Path

import pytest

from cartpole.cli import build_parser, main
from cartpole.errors import ExitStatus, exit_status_table

ROOT = Path(__file__).resolve().parents[2]
CLI = sorted((ROOT / "cartpole" / "cli").glob("*.py")) + [ROOT / "cartpole" / "__main__.py"]


def _commands(tree) -> set:
    """The functions a parser runs (``set_defaults(func=NAME)``), and ``main``."""
    names = {"main"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "set_defaults":
            names |= {k.value.id for k in node.keywords
                      if k.arg == "func" and isinstance(k.value, ast.Name)}
    return names


def _leaves(expr):
    """The values an expression may return: both branches of ``a if c else b``."""
    if isinstance(expr, ast.IfExp):
        yield from _leaves(expr.body)
        yield from _leaves(expr.orelse)
    else:
        yield expr


def _statuses(path: Path) -> list:
    """``(where, value)`` of every status a command function of ``path`` returns or exits
    with; a call of another command function (``return run_rig_runs(...)``) is followed."""
    dotted = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
    tree = ast.parse(path.read_text())
    functions = {f.name: f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)}
    found = []
    for node in ast.walk(tree):
        exits = (isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "exit"
                 and node.args)
        if exits:                                        # sys.exit(X), self.exit(X, ...)
            found += [(f"{path.name}:{node.lineno}", node.args[0])]
    for name in _commands(tree) & set(functions):
        for node in ast.walk(functions[name]):
            if isinstance(node, ast.Return) and node.value is not None:
                found += [(f"{path.name}:{node.lineno}", leaf) for leaf in _leaves(node.value)]
    out = []
    for where, leaf in found:
        if isinstance(leaf, ast.Call):       # main() of __main__, run_rig_runs(...) of common
            continue
        module = importlib.import_module(dotted)        # only modules with a status name
        out.append((where, eval(compile(ast.Expression(leaf), where, "eval"),
                                vars(module))))
    return out


def test_every_status_the_command_returns_is_in_the_one_table():
    seen = []
    for path in CLI:
        for where, value in _statuses(path):
            assert isinstance(value, ExitStatus), f"{where}: status {value!r} is not an ExitStatus"
            seen.append(value)
    # the table holds no status the command never gives
    assert set(seen) == set(ExitStatus), set(ExitStatus) - set(seen)


def test_the_common_helper_returns_only_table_statuses():
    """run_rig_runs (rig-study, limit-cycle) is followed by name: its returns are held too."""
    path = ROOT / "cartpole" / "cli" / "common.py"
    tree = ast.parse(path.read_text())
    fn = next(f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
              and f.name == "run_rig_runs")
    import cartpole.cli.common as common
    for node in ast.walk(fn):
        if isinstance(node, ast.Return):
            for leaf in _leaves(node.value):
                assert isinstance(eval(compile(ast.Expression(leaf), "x", "eval"),
                                       vars(common)), ExitStatus)


def test_the_docs_page_holds_the_generated_table():
    import docs_hooks

    page = docs_hooks.expand((ROOT / "docs" / "reference" / "exit-status.md").read_text())
    assert exit_status_table() in page
    assert "generated" in page
    for status in ExitStatus:
        assert f"| {status.value} | `{status.name}` |" in exit_status_table()


def test_help_and_usage_errors_are_table_statuses(capsys):
    assert main(["--help"]) is ExitStatus.OK
    assert main(["simulate", "--stop-time", "x"]) is ExitStatus.USAGE
    assert build_parser() is not None


def _key(tmp_path) -> Path:
    path = tmp_path / "rig.key"
    path.write_text("ab" * 32 + "\n")
    path.chmod(0o600)
    return path


def test_a_udp_rig_that_never_answers_is_a_startup_failure_that_writes_nothing(
        fmus, capsys, tmp_path):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as quiet:    # bound, never answers
        quiet.bind(("127.0.0.1", 0))
        port = quiet.getsockname()[1]
        out = tmp_path / "new"
        code = main(["hil", "--controller-fmu", str(fmus[0]),
                     "--rig", f"udp://127.0.0.1:{port}", "--key-file",
                     str(_key(tmp_path)), "--log", str(out / "h.csv")])
    err = capsys.readouterr().err
    assert code == ExitStatus.STARTUP == 4 and code != ExitStatus.INCOMPLETE
    assert err.count("\n") == 1, err
    assert f"cartpole hil: error: the rig udp://127.0.0.1:{port} did not start: " in err
    assert "did not answer the session handshake" in err and "nothing was written" in err
    assert not out.exists()                      # no log, no summary, no plots, no folder


@pytest.mark.parametrize("command", sorted(build_parser()._subparsers._group_actions[0].choices))
def test_a_misspelt_flag_names_the_subcommand_its_usage_and_the_closest_flag(capsys, command):
    parser = build_parser()._subparsers._group_actions[0].choices[command]
    flags = sorted(parser.flags(), key=len, reverse=True)
    flag = next(f for f in flags if f.startswith("--") and len(f) >= 5 and f != "--help")
    typo = flag[:3] + flag[4:]                   # one letter dropped: --stop-time -> --sop-time
    assert main([command, typo, "1"]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert err.startswith(f"usage: cartpole {command} "), err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"cartpole {command}: error: unrecognized argument {typo!r}: "), last
    assert f"did you mean {flag}?" in last or "did you mean --" in last, last


def test_simulate_stoptime_offers_stop_time(capsys):
    assert main(["simulate", "--stoptime", "5"]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "usage: cartpole simulate [-h]" in err
    assert err.strip().splitlines()[-1] == (
        "cartpole simulate: error: unrecognized argument '--stoptime': did you mean "
        "--stop-time? (see cartpole simulate --help)")
    # a stray word: named, nothing offered
    assert main(["simulate", "word"]) == ExitStatus.USAGE
    assert "unrecognized argument 'word' (see cartpole simulate --help)" in \
        capsys.readouterr().err


def test_a_shortened_flag_is_a_typo_not_a_guess(capsys):
    # argparse would take --stop-tim for --stop-time and run
    assert main(["simulate", "--stop-tim", "1"]) == ExitStatus.USAGE
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "unrecognized argument '--stop-tim': did you mean --stop-time?" in last


def test_view_names_a_folder_given_as_its_log(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert f"LOG={str(tmp_path)!r} is not allowed: a folder; give the log file of cartpole " \
           f"hil (e.g. {tmp_path / 'hil.csv'})" in err
    assert main(["view", str(tmp_path / "none.csv")]) == ExitStatus.USAGE
    assert "no such file" in capsys.readouterr().err
