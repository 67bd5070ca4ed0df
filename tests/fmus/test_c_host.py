"""The FMUs in a plain C host: no Python in the process, no LD_PRELOAD, no set-up."""
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from cartpole import Case, cosimulate

pytestmark = pytest.mark.gcc                 # compiles the C hosts

HOST_C = Path(__file__).parent / "c_host" / "host.c"
# Nothing of the test process's environment: what a C tool started from a desktop would see.
BARE_ENV = {"PATH": "/usr/local/bin:/usr/bin:/bin"}


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc, "the C-host tests need gcc (listed in the quick start's requirements)"
    out = tmp_path_factory.mktemp("chost") / "host"
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-o", str(out), str(HOST_C), "-ldl"],
                   check=True)
    return out


@pytest.fixture(scope="module")
def extracted(fmus, tmp_path_factory):
    dirs = []
    for fmu in fmus:
        d = tmp_path_factory.mktemp(fmu.stem)
        zipfile.ZipFile(fmu).extractall(d)
        dirs.append(d)
    c = {v.name: v.valueReference for v in read_model_description(str(fmus[0])).modelVariables}
    p = {v.name: v.valueReference for v in read_model_description(str(fmus[1])).modelVariables}
    vrs = [c["method"], c["theta"], c["omega"], c["x"], c["v"], c["u"],
           p["u"], p["theta"], p["omega"], p["x"], p["v"]]
    return dirs[0], dirs[1], [str(v) for v in vrs]


def run_host(host, ctrl_dir, plant_dir, vrs, out, n=2000, method=4, env=BARE_ENV):
    return subprocess.run([str(host), str(ctrl_dir), str(plant_dir), str(n), "0.001",
                           str(method), str(out), *vrs], env=env, capture_output=True,
                          text=True, timeout=120)


def test_fmu_binary_needs_no_libpython(extracted):
    binary = extracted[0] / "binaries" / "linux64" / "CartPoleController.so"
    needed = subprocess.run(["ldd", str(binary)], capture_output=True, text=True).stdout
    assert "libpython" not in needed
    assert (binary.parent / "pythonfmu-export.so").exists()


@pytest.mark.parametrize("method", [1, 4])
def test_c_host_runs_the_closed_loop_like_fmpy(host, extracted, fmus, tmp_path, method):
    ctrl_dir, plant_dir, vrs = extracted
    out = tmp_path / "c_host.csv"
    proc = run_host(host, ctrl_dir, plant_dir, vrs, out, method=method)
    assert proc.returncode == 0, proc.stderr
    c = np.genfromtxt(out, delimiter=",", names=True)
    name = {1: "dsmc", 4: "astdtsmc"}[method]
    ref = cosimulate(Case(name, "nominal", stop_time=2.0), *fmus)[:2000]
    for field in ("t", "theta", "omega", "x", "v", "u"):
        np.testing.assert_allclose(c[field], ref[field], rtol=0, atol=1e-12)


def test_c_host_finds_python3_on_path_when_the_recorded_runtime_is_gone(host, extracted,
                                                                        tmp_path):
    ctrl_dir, plant_dir, vrs = extracted
    moved = tmp_path / "ctrl"
    shutil.copytree(ctrl_dir, moved)
    (moved / "resources" / "python_runtime.txt").write_text("libpython=/gone/libpython3.so\n")
    python3 = shutil.which("python3", path=BARE_ENV["PATH"])
    proc = run_host(host, moved, plant_dir, vrs, tmp_path / "o.csv", n=50)
    if python3 is None:
        assert proc.returncode == 3
    else:
        assert proc.returncode == 0, proc.stderr


def test_no_usable_python_is_an_fmi_error_saying_what_was_tried(host, extracted, tmp_path):
    ctrl_dir, plant_dir, vrs = extracted
    moved = tmp_path / "ctrl"
    shutil.copytree(ctrl_dir, moved)
    (moved / "resources" / "python_runtime.txt").write_text("libpython=/gone/libpython3.11.so\n")
    proc = run_host(host, moved, plant_dir, vrs, tmp_path / "o.csv", n=10,
                    env={"PATH": str(tmp_path)})
    assert proc.returncode == 3                        # fmi2Instantiate returned NULL, no crash
    err = proc.stderr
    assert "[3] CartPoleController logStatusError: no usable Python runtime" in err
    assert "resources/python_runtime.txt /gone/libpython3.11.so" in err
    assert "python3 on PATH: not found" in err and "CARTPOLE_FMU_LIBPYTHON" in err


def test_the_override_is_the_only_candidate_when_set(host, extracted, tmp_path):
    ctrl_dir, plant_dir, vrs = extracted
    proc = run_host(host, ctrl_dir, plant_dir, vrs, tmp_path / "o.csv", n=10,
                    env={**BARE_ENV, "CARTPOLE_FMU_LIBPYTHON": "/nope/libpython.so"})
    assert proc.returncode == 3
    assert "CARTPOLE_FMU_LIBPYTHON /nope/libpython.so: /nope/libpython.so: cannot open" in \
        proc.stderr


def test_c_host_gets_fmi2error_for_a_bad_parameter(host, extracted, tmp_path):
    ctrl_dir, plant_dir, vrs = extracted
    proc = run_host(host, ctrl_dir, plant_dir, vrs, tmp_path / "o.csv", n=10, method=9)
    assert proc.returncode == 4
    assert "method=9 is not allowed" in proc.stderr
    assert "ctrl.exit_init(ctrl.c) failed with status 3" in proc.stderr


@pytest.mark.libcosim
def test_libcosim_c_api_runs_the_ssp_without_python(fmus, tmp_path):
    """libcosim's C++ engine itself (libcosimc from the libcosimpy wheel) in a Python-free host."""
    import libcosimpy

    from cartpole.cosim.engines import run_libcosim

    libcosimc = Path(libcosimpy.__file__).parent / "libcosimc" / "libcosimc.so"
    cc = shutil.which("gcc") or shutil.which("cc")
    exe = tmp_path / "libcosim_host"
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-o", str(exe),
                    str(HOST_C.parent / "libcosim_host.c"), "-ldl"], check=True)
    ssp = fmus[0].parent / "CartPole.ssp"
    plant = {v.name: v.valueReference for v in read_model_description(str(fmus[1])).modelVariables}
    proc = subprocess.run([str(exe), str(libcosimc), str(ssp), str(2 * 10**9), str(10**6), "1",
                           str(plant["theta"]), str(plant["x"])], env=BARE_ENV,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    theta, x = (float(v) for v in proc.stdout.split())
    ref = run_libcosim(Case("astdtsmc", "nominal", stop_time=2.0), ssp=ssp)
    assert (theta, x) == (ref["theta"][-1], ref["x"][-1])


# ---- FMI 2.0's state machine from a plain C host (c_host/state_machine.c) -----------------

_STATES_SPEC = __import__("importlib.util").util.spec_from_file_location(
    "_fmi_states_c", Path(__file__).resolve().parents[2] / "fmu_src" / "fmi_states.py")
STATES = __import__("importlib.util").util.module_from_spec(_STATES_SPEC)
_STATES_SPEC.loader.exec_module(STATES)
MACHINE = STATES.FMI2_COSIMULATION
# pythonfmu 0.7.0 supports none of these: where the table allows them they fail with its
# own message, never the table's.
UNSUPPORTED = {"fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives",
               "fmi2GetRealOutputDerivatives", "fmi2CancelStep", "fmi2GetStatus",
               "fmi2GetIntegerStatus", "fmi2GetStringStatus", "fmi2DeSerializeFMUstate"}


@pytest.fixture(scope="module")
def state_host(tmp_path_factory):
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc, "the C-host tests need gcc (listed in the README's requirements)"
    out = tmp_path_factory.mktemp("chost_states") / "state_machine"
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-o", str(out),
                    str(HOST_C.parent / "state_machine.c"), "-ldl", "-lm"], check=True)
    return out


@pytest.mark.parametrize("which", [0, 1])
def test_c_host_every_function_in_every_state_follows_the_table(state_host, extracted, fmus,
                                                                which):
    """The same matrix as tests/fmus/test_fmi_states.py, from C without Python: the shim's
    refusals are the table's, in the same words; a wrong GUID makes no instance; a step off
    the last communication point is refused and the instance steps on."""
    model = read_model_description(str(fmus[which]))
    vrs = {v.name: v.valueReference for v in model.modelVariables}
    ident = model.coSimulation.modelIdentifier
    io = ("theta", "u", "Ts") if which == 0 else ("u", "theta", "m_c")
    proc = subprocess.run([str(state_host), str(extracted[which]), ident,
                           *(str(vrs[n]) for n in io)], env=BARE_ENV, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split(" ", 3) for line in proc.stdout.splitlines()]
    matrix = [r for r in rows if r[0] in MACHINE.states and r[1] != "fmi2Instantiate"]
    assert len(matrix) == 6 * 30
    for state, call, status, message in matrix:
        if MACHINE.allows(call, state):
            assert "is not allowed in state" not in message, (state, call, message)
            if call not in UNSUPPORTED:
                assert status in ("0", "2"), (state, call, status, message)
        else:
            assert (status, message) == ("3", MACHINE.refusal(call, state)), (state, call)
    guid = next(r for r in rows if r[1] == "fmi2Instantiate")
    assert guid[2] == "3" and guid[3].startswith('fmi2Instantiate: GUID "{wrong}" is not this '
                                                 f"FMU's: its modelDescription.xml says "
                                                 f"{model.guid}")
    steps = [r[2] for r in rows if r[0] in ("step0", "step1", "step2", "step3")]
    assert steps == ["0", "0", "3", "0"]
    assert "currentCommunicationPoint must be 0.002" in rows[-2][3]
