"""The README and the examples stay true."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cartpole.describe import variable_table

ROOT = Path(__file__).resolve().parents[1]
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
    out = subprocess.run([sys.executable, "-m", "cartpole.cli", "--help"], capture_output=True,
                         text=True, cwd=ROOT, check=True).stdout
    for cmd in ("simulate", "reproduce", "describe", "bench"):
        assert re.search(rf"\b{cmd}\b", out)
