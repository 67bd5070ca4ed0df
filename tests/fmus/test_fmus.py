import gc
import json
import math
import subprocess
import sys
import zipfile
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from fmpy.validation import validate_fmu

import build
import controller
from fmpy.fmi1 import FMICallException

from cartpole import Case, CoSimulation, CoSimulationError, cosimulate, simulate_inprocess
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_OUTPUTS, FmuInstance

ROOT = build.ROOT


def flat(result):
    return result.view("f8").reshape(len(result), -1)


def test_both_fmus_validate_without_problems(fmus):
    for path in fmus:
        assert validate_fmu(str(path)) == []


def test_every_variable_has_unit_or_is_integer_and_a_description(fmus):
    for path in fmus:
        with zipfile.ZipFile(path) as z:
            root = ET.fromstring(z.read("modelDescription.xml"))
        units = {u.get("name") for u in root.find("UnitDefinitions")}
        for sv in root.find("ModelVariables"):
            assert sv.get("description"), sv.get("name")
            real = sv.find("Real")
            if real is not None and real.get("unit") is not None:
                assert real.get("unit") in units, sv.get("name")
            elif real is not None:      # L1: a dimension no FMI unit expresses (test_units.py)
                assert sv.get("name") == "L1"
        assert root.find("DefaultExperiment").get("stepSize") == "0.001"
        assert root.find("ModelStructure/InitialUnknowns") is not None


def test_build_is_reproducible(fmus, tmp_path, capsys):
    again = build.build(tmp_path)
    for a, b in zip(fmus, (again["CartPoleController"], again["CartPolePlant"])):
        assert a.read_bytes() == b.read_bytes()
    again2 = build.build(tmp_path)
    assert "unchanged" in capsys.readouterr().out
    assert again2["CartPolePlant"].exists()


def test_fmus_bundle_their_code_under_a_private_name(fmus):
    for path in fmus:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            module = z.read("resources/slavemodule.txt").decode()
        assert module != "cartpole_controller" and module != "cartpole_plant"
        assert any(n.startswith(f"resources/{module}_lib/plant/") for n in names)
        assert not any(n.startswith("resources/controller/") or n.startswith("resources/plant/")
                       for n in names)


@pytest.mark.parametrize("method", controller.METHODS)
def test_cosimulation_equals_the_inprocess_loop(fmus, method):
    case = Case(method, "nominal", stop_time=2.0)
    a = simulate_inprocess(case)
    b = cosimulate(case, *fmus)
    assert a.dtype == b.dtype and len(a) == 2001
    np.testing.assert_allclose(flat(b), flat(a), rtol=0, atol=1e-9)


def test_cosimulation_equals_inprocess_with_overrides(fmus):
    case = Case("adtsmc", "robust", stop_time=1.0, substeps=2, gains={"K": 12.0, "phi_z": 10.0},
                plant={"m_p": 0.06, "theta0": -0.5, "d1_amp": 0.2})
    np.testing.assert_allclose(flat(cosimulate(case, *fmus)), flat(simulate_inprocess(case)),
                               rtol=0, atol=1e-9)


def test_fmu_runs_its_own_code_not_the_hosts(fmus, monkeypatch):
    case = Case("astdtsmc", "nominal", stop_time=0.5)
    expected = simulate_inprocess(case)
    # Break the host's copy of the law: the FMU must not notice.
    monkeypatch.setattr(controller.ASTDTSMC, "reaching", lambda self, S1: 1e3)
    got = cosimulate(case, *fmus)
    np.testing.assert_array_equal(flat(got), flat(expected))
    assert not np.array_equal(flat(simulate_inprocess(case)), flat(expected))
    assert any(m.endswith("_lib.controller") for m in sys.modules)


def test_the_bundled_laws_use_the_bundled_model(fmus):
    # Inside an FMU the control layer imports the plant layer bundled beside it, never the
    # host's (which here is importable: the repository is on sys.path).
    cosimulate(Case("astdtsmc", "nominal", stop_time=0.01), *fmus)
    laws = [m for name, m in sys.modules.items() if name.endswith("_lib.controller.laws")]
    assert laws
    for module in laws:
        lib = module.__name__.split(".")[0]
        assert module.drift_and_gain.__module__ == f"{lib}.plant.model"
        # the measurement's names come from the bundled interface too
        measurement = sys.modules[f"{lib}.controller.measurement"]
        assert measurement.interface.__name__ == f"{lib}.plant.interface"


def run_controller_with(path, values):
    fmu = FmuInstance(path, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    try:
        fmu.initialize(values, 0.0, 1.0)
    finally:
        fmu.close()


@pytest.mark.parametrize("name, value, allowed", [
    ("gamma1", 1.5, "(0, 1]"), ("z_U", 1.2, "(0, 1)"), ("K", -3.0, "> 0"),
    ("phi1", -1.0, "> 0"), ("Ts", -1e-3, "(0, 1] s"), ("L2", -1.0, "> 0"), ("method", 7, "use 1"),
])
def test_bad_controller_parameter_gives_fmi_error_naming_it(fmus, name, value, allowed):
    with pytest.raises(CoSimulationError) as err:
        run_controller_with(fmus[0], {"method": 4, "gains": 0, name: value})
    msg = str(err.value)
    assert "controller FMU" in msg and "fmi2ExitInitializationMode" in msg
    assert f"{name}={value!r}" in msg and allowed in msg


@pytest.mark.parametrize("name, value, match", [
    ("m_p", -1.0, "m_p=-1.0 is not allowed"), ("scenario", 4, "scenario=4 is not allowed"),
    ("substeps", 0, "substeps=0 is not allowed"), ("L", 0.0, "L=0.0 is not allowed"),
])
def test_bad_plant_parameter_gives_fmi_error_naming_it(fmus, name, value, match):
    fmu = FmuInstance(fmus[1], "plant", ("u",), ("theta",))
    try:
        with pytest.raises(CoSimulationError, match=f"plant FMU.*fmi2ExitInitializationMode.*{match}"):
            fmu.initialize({name: value}, 0.0, 1.0)
    finally:
        fmu.close()


def test_a_fault_during_the_run_names_fmu_call_and_time(fmus):
    # The pole lies flat: the law's b1 ~ cos(theta) vanishes at the first sample.
    case = Case("dsmc", "none", stop_time=1.0, plant={"theta0": 1.5707})
    with pytest.raises(CoSimulationError, match=r"controller FMU .*fmi2DoStep failed with status "
                                                r"discard at t=0 s.*theta=1.5707 rad is not allowed"):
        cosimulate(case, *fmus)
    with CoSimulation(case, *fmus) as sim:
        with pytest.raises(CoSimulationError):
            sim.run()
        f = sim.ctrl.fmu
        assert f.getBoolean([sim.ctrl.vars["fault"].valueReference]) == [True]
        assert f.getReal([sim.ctrl.vars["u"].valueReference]) == [0.0]


def test_a_bad_parameter_is_fmi2error_at_init_and_at_every_step(fmus):
    fmu = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    try:
        fmu.fmu.setupExperiment(startTime=0.0)
        fmu.fmu.enterInitializationMode()
        fmu.set_start_values({"gains": 0, "K": -1.0})
        with pytest.raises(FMICallException) as init:
            fmu.fmu.exitInitializationMode()
        assert init.value.status == 3                      # fmi2Error, not fmi2Fatal
        with pytest.raises(FMICallException) as step:       # a host that ignores it cannot step
            fmu.fmu.doStep(0.0, 1e-3)
        assert step.value.status == 3
        assert any("[error] parameter K=-1.0 is not allowed: it must be > 0" in m for m in fmu.log)
        # FMI 2.0: the failed initialization left the instance in state error
        assert any("fmi2DoStep is not allowed in state error" in m for m in fmu.log)
    finally:
        fmu.close()


def controller_at(fmus, inputs, logging_on=True):
    fmu = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, logging_on)
    fmu.initialize({"method": 4}, 0.0, 1.0)
    fmu.fmu.setReal(list(fmu.in_vr), inputs)
    return fmu


@pytest.mark.parametrize("bad", [[math.nan, 0, 0, 0], [0.1, math.inf, 0, 0], [0, 0, 0, -math.inf]])
def test_non_finite_measurement_gives_safe_force_fault_and_discard(fmus, bad):
    fmu = controller_at(fmus, [0.1, 0.0, 0.0, 0.0])
    f = fmu.fmu
    fault = [fmu.vars["fault"].valueReference]
    u = [fmu.vars["u"].valueReference]
    try:
        f.doStep(0.0, 1e-3)
        assert f.getReal(u)[0] != 0.0 and f.getBoolean(fault) == [False]
        f.setReal(list(fmu.in_vr), bad)
        with pytest.raises(FMICallException) as exc:
            f.doStep(1e-3, 1e-3)
        assert exc.value.status == 2                        # fmi2Discard: outputs stay valid
        assert f.getReal(u) == [0.0] and f.getBoolean(fault) == [True]
        assert any(m.startswith("[discard]") and "not allowed: every measurement must be "
                   "a finite number; u set to 0" in m for m in fmu.log)
        # FMI 2.0: a discarded step leaves the slave in stepFailed, latched until reset:
        # no input set, no step, u stays 0
        with pytest.raises(FMICallException) as exc:
            f.setReal(list(fmu.in_vr), [0.1, 0.0, 0.0, 0.0])
        assert exc.value.status == 3
        with pytest.raises(FMICallException) as exc:
            f.doStep(2e-3, 1e-3)
        assert exc.value.status == 3
        assert any("fmi2DoStep is not allowed in state stepFailed" in m for m in fmu.log)
        assert f.getReal(u) == [0.0]
        f.reset()
        fmu.errors_logged = 0
        fmu.initialize({"method": 4}, 0.0, 1.0)
        assert f.getBoolean(fault) == [False]
    finally:
        fmu.close()


def test_plant_refuses_a_non_finite_force_and_keeps_its_state(fmus):
    fmu = FmuInstance(fmus[1], "plant", ("u",), PLANT_OUTPUTS)
    try:
        fmu.initialize({"scenario": 1}, 0.0, 1.0)
        before = list(fmu.get_outputs())
        saved = fmu.fmu.getFMUstate()
        fmu.fmu.setReal(list(fmu.in_vr), [math.nan])
        with pytest.raises(FMICallException) as exc:
            fmu.fmu.doStep(0.0, 1e-3)
        assert exc.value.status == 2
        assert list(fmu.get_outputs()) == before
        assert any("input u=nan is not allowed" in m for m in fmu.log)
        # FMI 2.0: the slave is in stepFailed; the state taken before steps on
        with pytest.raises(FMICallException):
            fmu.fmu.doStep(0.0, 1e-3)
        fmu.fmu.setFMUstate(saved)
        fmu.fmu.freeFMUstate(saved)
        fmu.fmu.setReal(list(fmu.in_vr), [1.0])
        fmu.fmu.doStep(0.0, 1e-3)
        assert list(fmu.get_outputs()) != before
    finally:
        fmu.close()


def test_log_categories_are_honoured(fmus):
    info = "effective parameters"
    quiet = controller_at(fmus, [0.1, 0, 0, 0], logging_on=False)
    loud = controller_at(fmus, [0.1, 0, 0, 0], logging_on=True)
    try:
        assert not any(info in m for m in quiet.log)
        assert any(info in m for m in loud.log)
        # errors get through with logging off
        quiet.fmu.setReal(list(quiet.in_vr), [math.nan, 0, 0, 0])
        with pytest.raises(FMICallException):
            quiet.fmu.doStep(0.0, 1e-3)
        assert any("theta=nan" in m for m in quiet.log)
        # only the enabled categories
        loud.log.clear()
        loud.fmu.setDebugLogging(True, ["logStatusError"])
        loud.fmu.reset()
        loud.initialize({"method": 4}, 0.0, 1.0)
        assert not any(info in m for m in loud.log)
    finally:
        quiet.close()
        loud.close()


def test_many_failing_instances_do_not_corrupt_the_process(fmus):
    # pythonfmu leaks the GIL state on a Python exception; our slaves never raise.
    for _ in range(30):
        with pytest.raises(CoSimulationError):
            run_controller_with(fmus[0], {"gamma1": 2.0})
        gc.collect()
    assert len(cosimulate(Case(stop_time=0.01), *fmus)) == 11


def test_missing_fmu_file_is_a_clear_error(tmp_path, fmus):
    with pytest.raises(FileNotFoundError, match="build it with `python build.py`"):
        cosimulate(Case(stop_time=0.01), tmp_path / "nope.fmu", fmus[1])


def test_the_ssp_parameter_sets_need_only_the_bundled_packages(tmp_path):
    # A fresh process: the build reads controller and plant, leaves sys.path as it was and
    # never imports the masters' package (a layer below it must not need it).
    script = ("import json, sys\n"
              f"sys.path.insert(0, {str(ROOT)!r})\n"
              "import build\n"
              "before = list(sys.path)\n"
              "sets = build.parameter_sets()\n"
              "print(json.dumps({'path_kept': sys.path == before,\n"
              "                  'cartpole': 'cartpole' in sys.modules, 'sets': sets}))\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       cwd=tmp_path, check=True)
    got = json.loads(p.stdout)
    assert got["path_kept"] and not got["cartpole"]
    # The same start values as the cases the masters run.
    import plant

    assert got["sets"] == {
        "controller": {m: Case(m).controller_values() for m in controller.METHODS},
        "plant": {sc: Case(scenario=sc).plant_values() for sc in plant.SCENARIOS}}
