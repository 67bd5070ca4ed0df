"""The FMUs are self-contained: a fresh venv with only fmpy (and what fmpy pulls in)
co-simulates them with a master written here, and gets our trajectories; and a
non-editable install into a fresh venv ships them, built at wheel build."""
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cartpole import Case, cosimulate

pytestmark = pytest.mark.network             # pip installs fmpy from the package index

MASTER = textwrap.dedent('''
    import shutil
    import sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    ctrl_path, plant_path, out = sys.argv[1:4]
    unzipped = []

    def load(path, name):
        md = read_model_description(path)
        unzipped.append(extract(path))
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipped[-1],
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        return fmu, {v.name: v.valueReference for v in md.modelVariables}

    c, cv = load(ctrl_path, "controller")
    p, pv = load(plant_path, "plant")
    c.setInteger([cv["method"]], [3])
    p.setInteger([pv["scenario"]], [2])
    c.exitInitializationMode()
    p.exitInitializationMode()
    names = ["theta", "omega", "x", "v"]
    x = p.getReal([pv[n] for n in names])
    h, rows = 1e-3, []
    for k in range(2000):
        c.setReal([cv[n] for n in names], x)
        c.doStep(k * h, h)
        u = c.getReal([cv["u"]])
        rows.append([k * h] + x + u)
        p.setReal([pv["u"]], u)
        p.doStep(k * h, h)
        x = p.getReal([pv[n] for n in names])
    with open(out, "w") as f:
        for r in rows:
            f.write(",".join(repr(v) for v in r) + "\\n")
    for fmu in (c, p):
        fmu.terminate()
        fmu.freeInstance()
    for folder in unzipped:
        shutil.rmtree(folder)
''')


@pytest.fixture(scope="module")
def fresh_python(tmp_path_factory):
    venv = tmp_path_factory.mktemp("fresh") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "fmpy==0.3.32"], check=True,
                   timeout=600)
    return python


def test_fresh_venv_has_only_fmpy(fresh_python):
    probe = ("import importlib.util as u; print([m for m in ('pythonfmu', 'controller', "
             "'plant', 'cartpole', 'libcosimpy') if u.find_spec(m)])")
    out = subprocess.run([str(fresh_python), "-c", probe], capture_output=True, text=True,
                         check=True, cwd="/").stdout
    assert out.strip() == "[]"


def test_fresh_venv_cosimulates_the_fmus_like_the_dev_environment(fresh_python, fmus, tmp_path):
    script = tmp_path / "master.py"
    script.write_text(MASTER)
    out = tmp_path / "fresh.csv"
    proc = subprocess.run([str(fresh_python), str(script), str(fmus[0]), str(fmus[1]), str(out)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""                            # the FMUs print nothing on stdout
    got = np.loadtxt(out, delimiter=",")
    ref = cosimulate(Case("adtsmc", "robust", stop_time=2.0), *fmus)[:2000]
    expected = np.column_stack([ref[n] for n in ("t", "theta", "omega", "x", "v", "u")])
    np.testing.assert_array_equal(got, expected)


ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def installed_cartpole(tmp_path_factory):
    """``pip install .`` (not editable) of a copy of the checkout without ``dist/`` into a
    fresh venv: the wheel's build runs build.py and ships the FMUs."""
    base = tmp_path_factory.mktemp("installed")
    source = base / "source"
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split("\n")
    for name in filter(None, files):
        if (ROOT / name).is_file() and not name.startswith("dist/"):
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    assert not (source / "dist").exists()
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", str(source)],
                   check=True, timeout=900, cwd=base)
    return venv


def test_a_wheel_install_writes_its_fmus_where_asked_and_they_validate(installed_cartpole,
                                                                       tmp_path):
    from fmpy.validation import validate_fmu

    python = installed_cartpole / "bin" / "python"
    where = subprocess.run([str(python), "-c", "import cartpole, cartpole.cosim.paths as p; "
                            "print(cartpole.__file__); print(p.installed())"], cwd=tmp_path,
                           capture_output=True, text=True, check=True).stdout.split()
    assert where[0].startswith(str(installed_cartpole)) and where[1] == "True"
    out = tmp_path / "for the tool"
    proc = subprocess.run([str(installed_cartpole / "bin" / "cartpole"), "fmus", "--out",
                           str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    written = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert written == ["CartPole.ssp", "CartPoleController.fmu", "CartPolePlant.fmu",
                       "CartPolePlantNative.fmu", "CartPolePlantNative3.fmu",
                       "fmi3/CartPole.ssp", "fmi3/CartPoleController.fmu"]
    assert proc.stdout.split("\n")[:4] == [str(out / n) for n in (
        "CartPoleController.fmu", "CartPolePlant.fmu", "CartPole.ssp", "CartPolePlantNative.fmu")]
    for name in written:
        if name.endswith(".fmu"):
            assert validate_fmu(str(out / name)) == [], name
    # and the installed FMUs are the default: a run in a folder without dist/
    proc = subprocess.run([str(installed_cartpole / "bin" / "cartpole"), "simulate",
                           "--stop-time", "0.05", "--out", str(tmp_path / "run.csv")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert len((tmp_path / "run.csv").read_text().splitlines()) > 40
