"""The README and the examples stay true."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cartpole.cosim.describe import variable_table

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def test_readme_variable_tables_match_the_built_fmus(fmus):
    for path in fmus:
        assert variable_table(path) in README, f"README table of {path.name} is stale"


def test_readme_test_command_is_what_ci_runs():
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert f"   {ci}\n" in README


def test_examples_run(fmus):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import fmpy_usage
    finally:
        sys.path.pop(0)
    r = fmpy_usage.plant_alone(fmus[1], show_plot=False)
    assert r["theta"][-1] < -0.5          # falls from -0.1 rad without a force
    result, idx = fmpy_usage.closed_loop(*fmus, show_plot=False)
    assert abs(result["theta"][-1]) < 0.2 and idx["iae_x1"] > 0


def test_cli_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "cartpole", "--help"], capture_output=True,
                         text=True, cwd=ROOT, check=True).stdout
    for cmd in ("simulate", "reproduce", "describe", "bench"):
        assert re.search(rf"\b{cmd}\b", out)


def test_data_document_is_the_code_column_lists():
    """docs/data.md is rendered from cartpole.results.columns, whose tables are the writers' lists."""
    from cartpole.results import columns
    from cartpole.studies import reproduce
    from cartpole.results import records as results
    from cartpole.studies import sweep
    from cartpole.hil import master

    t = columns.tables()
    assert [c.name for c in t["run"].columns] == list(results.FIELDS)
    assert [c.unit for c in t["run"].columns] == list(results.UNITS)
    assert [c.name for c in t["indices"].columns] == list(reproduce.COLUMNS)
    assert [c.name for c in t["hil_log"].columns] == list(master.LOG_FIELDS)
    assert [c.name for c in t["sweep"].columns] == list(sweep.RESULT_FIELDS)
    from cartpole.studies import rig_study
    assert [c.name for c in t["rig_study"].columns] == list(rig_study.RESULT_FIELDS)
    from cartpole.studies import limit_cycle
    assert [c.name for c in t["limit_cycle"].columns] == list(limit_cycle.RESULT_FIELDS)
    import controller
    assert [c.name for c in t["force_psd"].columns] == ["freq_hz", *(
        f"psd_{m}" for m in controller.METHODS)]
    doc = (ROOT / "docs" / "data.md").read_text()
    assert columns.document() in doc, "docs/data.md is stale: python -m cartpole.results.columns"


def test_no_tracked_file_sends_the_reader_to_shared():
    files = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=ROOT,
                           check=True).stdout.split()
    for name in files:
        path = ROOT / name
        if path.suffix in (".png", ".fmu", ".ssp") or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        assert not re.search(r"\bshared/(paper|READING)", text), f"{name} points to shared/"


def test_reading_is_in_the_repository_and_cites_the_paper():
    text = (ROOT / "docs" / "reading.md").read_text()
    for ref in ("eq. (29)", "eq. (5)", "eq. (16)", "Table 1", "Table 2"):
        assert ref in text
    for erratum in range(1, 9):
        assert f"| E{erratum} |" in text
    assert "docs/reading.md" in README


def test_readme_python_blocks_run(fmus):
    """Every ```python block of the README runs as written (on the test session's FMUs)."""
    import re

    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    assert blocks
    for code in blocks:
        code = (code.replace('"dist/CartPoleController.fmu"', repr(str(fmus[0])))
                .replace('"dist/CartPolePlant.fmu"', repr(str(fmus[1]))))
        exec(compile(code, "README.md", "exec"), {})


def test_the_layout_section_names_what_is_there():
    block = README.split("## Layout", 1)[1].split("```", 2)[1]
    top, inner = [], []                  # names at the left margin; cartpole/'s, indented 2
    for line in block.splitlines():
        indent = len(line) - len(line.lstrip())
        if line.strip() and indent in (0, 2):
            (top if indent == 0 else inner).append(line.split()[0])
    for name in top:
        assert (ROOT / name).exists(), name
    for name in inner:
        assert (ROOT / "cartpole" / name).exists(), name
    # every package of cartpole/ and every layer folder of tests/ is in it
    for pkg in (ROOT / "cartpole").iterdir():
        if (pkg / "__init__.py").exists():
            assert f"{pkg.name}/" in inner, pkg.name
    for folder in (ROOT / "tests").iterdir():
        if folder.is_dir() and any(folder.glob("test_*.py")):
            assert f"{folder.name}/" in block, folder.name


def test_describe_updates_the_readme_tables_in_place(fmus, tmp_path):
    from cartpole import cli

    copy = tmp_path / "README.md"
    # Tables of another build in a copy: the command puts each back under its heading.
    copy.write_text(README.replace(variable_table(fmus[0]), "| stale |"))
    assert cli.main(["describe", str(fmus[0]), str(fmus[1]), "--update-readme", str(copy)]) == 0
    assert copy.read_text() == README
    assert cli.main(["describe", str(fmus[0]), "--update-readme", str(tmp_path / "none.md")]) == 2
