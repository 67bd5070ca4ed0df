"""Wrong FMI calls are fmi2Error with a message naming the call, the variable and the rule
(issue 13), and change nothing: through fmpy's low-level API with a logger that records, and
from a plain C host without Python."""
import shutil
import subprocess
import zipfile
from ctypes import byref
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi2 import fmi2Boolean, fmi2FMUstate, fmi2Integer, fmi2Real, fmi2ValueReference

from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, FmuInstance)

ERROR = 3


def instance(fmus, which, initialize=True):
    if which == "controller":
        inst = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    else:
        inst = FmuInstance(fmus[1], "plant", PLANT_INPUTS, PLANT_OUTPUTS)
    if initialize:
        inst.initialize({}, 0.0, 10.0)
    return inst


@pytest.fixture
def open_instances():
    made = []
    yield made
    for inst in made:
        inst.close()


def vr(inst, name):
    return inst.vars[name].valueReference


def refs(*values):
    return (fmi2ValueReference * len(values))(*values)


def last_error(inst):
    errors = [m for m in inst.log if m.startswith("[error]")]
    assert errors, list(inst.log)
    return errors[-1]


def get_real(inst, name):
    out = (fmi2Real * 1)()
    assert inst.fmu.dll.fmi2GetReal(inst.component, refs(vr(inst, name)), 1, out) == 0
    return out[0]


@pytest.mark.parametrize("which, name", [("controller", "u"), ("controller", "S1"),
                                         ("plant", "theta")])
def test_setting_an_output_is_an_error_and_leaves_it(fmus, open_instances, which, name):
    inst = instance(fmus, which)
    open_instances.append(inst)
    before = get_real(inst, name)
    status = inst.fmu.dll.fmi2SetReal(inst.component, refs(vr(inst, name)), 1,
                                      (fmi2Real * 1)(123.0))
    assert status == ERROR
    assert (f"fmi2SetReal: {name} (value reference {vr(inst, name)}) is an output: a host may "
            "set only inputs and parameters") in last_error(inst)
    assert get_real(inst, name) == before


def test_setting_the_boolean_output_is_an_error(fmus, open_instances):
    inst = instance(fmus, "controller")
    open_instances.append(inst)
    status = inst.fmu.dll.fmi2SetBoolean(inst.component, refs(vr(inst, "fault")), 1,
                                         (fmi2Boolean * 1)(1))
    assert status == ERROR
    assert "fmi2SetBoolean: fault (value reference 10) is an output" in last_error(inst)
    out = (fmi2Boolean * 1)(7)
    assert inst.fmu.dll.fmi2GetBoolean(inst.component, refs(vr(inst, "fault")), 1, out) == 0
    assert out[0] == 0


def test_a_fixed_parameter_after_initialization_is_an_error_and_keeps_running(
        fmus, open_instances):
    inst = instance(fmus, "controller")
    open_instances.append(inst)
    c, ts = inst.component, vr(inst, "Ts")
    status = inst.fmu.dll.fmi2SetReal(c, refs(ts), 1, (fmi2Real * 1)(0.002))
    assert status == ERROR
    assert ("fmi2SetReal: Ts (value reference %d) is a fixed parameter: a host may set it only "
            "before fmi2ExitInitializationMode" % ts) in last_error(inst)
    assert get_real(inst, "Ts") == 0.001                      # what reads back
    state = fmi2FMUstate()
    assert inst.fmu.dll.fmi2GetFMUstate(c, byref(state)) == 0
    assert inst.fmu.dll.fmi2SetFMUstate(c, state) == 0        # what a restored state applies
    assert get_real(inst, "Ts") == 0.001
    assert inst.fmu.dll.fmi2FreeFMUstate(c, byref(state)) == 0
    # One sample per 1 ms step, as with Ts = 0.001: 2 ms would leave u at its first value.
    inst.in_values[:] = [0.3, 0.0, 0.0, 0.0]
    inst.step(0.0, 1e-3)
    first = inst.out_values[0]
    inst.in_values[:] = [0.1, 0.0, 0.0, 0.0]
    inst.step(1e-3, 1e-3)
    assert inst.out_values[0] != first


def test_an_integer_parameter_after_initialization_is_an_error(fmus, open_instances):
    inst = instance(fmus, "controller")
    open_instances.append(inst)
    status = inst.fmu.dll.fmi2SetInteger(inst.component, refs(vr(inst, "method")), 1,
                                         (fmi2Integer * 1)(2))
    assert status == ERROR
    assert "fmi2SetInteger: method (value reference 11) is a fixed parameter" in last_error(inst)
    assert inst.fmu.getInteger([vr(inst, "method")]) == [4]


def test_parameters_may_be_set_again_after_reset(fmus, open_instances):
    inst = instance(fmus, "controller")
    open_instances.append(inst)
    assert inst.fmu.dll.fmi2Reset(inst.component) == 0
    assert inst.fmu.dll.fmi2SetReal(inst.component, refs(vr(inst, "Ts")), 1,
                                    (fmi2Real * 1)(0.002)) == 0
    inst.fmu.setupExperiment(startTime=0.0)      # FMI 2.0: no fmi2GetReal before
    inst.fmu.enterInitializationMode()
    assert get_real(inst, "Ts") == 0.002


@pytest.mark.parametrize("which", ["controller", "plant"])
def test_a_negative_step_is_an_error(fmus, open_instances, which):
    inst = instance(fmus, which)
    open_instances.append(inst)
    before = inst.get_outputs()[:]
    assert inst.do_step(inst.component, 0.0, -1e-3, 1) == ERROR
    assert "fmi2DoStep(t=0, h=-0.001) is not allowed: t and h must be finite and h >= 0" in \
        last_error(inst)
    assert inst.get_outputs()[:] == before


@pytest.mark.parametrize("call", ["fmi2GetReal", "fmi2SetReal"])
def test_an_unknown_value_reference_is_an_error(fmus, open_instances, call):
    inst = instance(fmus, "plant")
    open_instances.append(inst)
    n = len(inst.md.modelVariables)
    status = getattr(inst.fmu.dll, call)(inst.component, refs(0, n + 5), 2, (fmi2Real * 2)())
    assert status == ERROR
    assert (f"{call}: value reference {n + 5} is unknown: this FMU's are 0 to {n - 1}"
            in last_error(inst))


def test_a_value_reference_of_another_type_is_an_error(fmus, open_instances):
    inst = instance(fmus, "controller")
    open_instances.append(inst)
    status = inst.fmu.dll.fmi2GetReal(inst.component, refs(vr(inst, "method")), 1,
                                      (fmi2Real * 1)())
    assert status == ERROR
    assert ("fmi2GetReal: method (value reference 11) is an Integer variable: use "
            "fmi2GetInteger") in last_error(inst)


@pytest.mark.parametrize("which", ["controller", "plant"])
def test_a_step_before_initialization_says_the_state_and_where_it_is_allowed(
        fmus, open_instances, which):
    inst = instance(fmus, which, initialize=False)
    open_instances.append(inst)
    assert inst.do_step(inst.component, 0.0, 1e-3, 1) == ERROR
    message = last_error(inst)
    assert "fmi2DoStep is not allowed in state instantiated: FMI 2.0 co-simulation allows it " \
           "only in stepComplete; the instance stays in instantiated" in message
    assert "None" not in message
    inst.errors_logged = 0                               # the master counts them: not ours
    inst.initialize({}, 0.0, 10.0)                       # and it still runs
    assert inst.do_step(inst.component, 0.0, 1e-3, 1) == 0


# ---- the same from a C host --------------------------------------------------------------

HOST_C = Path(__file__).parent / "c_host" / "wrong_calls.c"


@pytest.mark.gcc
def test_c_host_gets_fmi2error_and_the_messages(fmus, tmp_path):
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc, "the C-host tests need gcc"
    exe = tmp_path / "wrong_calls"
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-o", str(exe), str(HOST_C), "-ldl"],
                   check=True)
    zipfile.ZipFile(fmus[0]).extractall(tmp_path / "ctrl")
    inst_vars = {v.name: v.valueReference
                 for v in FmuInstance(fmus[0], "c", (), ()).md.modelVariables}
    proc = subprocess.run([str(exe), str(tmp_path / "ctrl"), str(inst_vars["u"]),
                           str(inst_vars["Ts"])], env={"PATH": "/usr/local/bin:/usr/bin:/bin"},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    statuses = dict(line.split("=") for line in proc.stdout.split())
    assert statuses == {"step_before_init": "3", "set_output": "3", "set_fixed": "3",
                        "negative_step": "3", "good_step": "0"}, proc.stdout
    err = proc.stderr
    assert "[3] CartPoleController logStatusError: fmi2DoStep is not allowed in state " \
           "instantiated: FMI 2.0 co-simulation allows it only in stepComplete" in err
    assert "fmi2SetReal: u (value reference 4) is an output" in err
    assert "fmi2SetReal: Ts (value reference 15) is a fixed parameter" in err
    assert "fmi2DoStep(t=0, h=-0.001) is not allowed" in err
    np.testing.assert_equal(float(proc.stderr.split("Ts=")[-1].split()[0]), 0.001)
