"""The `cartpole` command as a process: its exit statuses and output."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cartpole(*args):
    return subprocess.run([sys.executable, "-m", "cartpole.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def test_output_and_status_of_a_good_command(fmus, tmp_path):
    out = tmp_path / "run.csv"
    p = cartpole("simulate", "--stop-time", "0.1", "--out", str(out),
                 "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1]))
    assert p.returncode == 0, p.stderr
    assert "iae_x1" in p.stdout and f"wrote {out} (101 rows)" in p.stdout
    assert len(out.read_text().splitlines()) == 102


def test_status_of_bad_input_and_of_help():
    p = cartpole("simulate", "--method", "nope")
    assert p.returncode == 2 and "method 'nope' is not allowed" in p.stderr
    p = cartpole("--help")
    assert p.returncode == 0 and "sweep" in p.stdout
