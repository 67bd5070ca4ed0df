"""Inputs and outputs live in memory the shim shares with the slave (issue 13): their
fmi2Get/Set never enter Python, Python sees what the host set (and the host what Python
wrote), and pythonfmu's own binary, which has no shim, still runs the same loop bit for bit
through the slaves' getters and setters on their own memory."""
import json
import shutil
import sys
import zipfile
from ctypes import byref

import numpy as np
import pytest
from fmpy.fmi2 import fmi2FMUstate, fmi2Integer, fmi2Real, fmi2ValueReference

from cartpole import Case, cosimulate
from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, FmuInstance)

SIGNALS = {"controller": (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS),
           "plant": (PLANT_INPUTS, PLANT_OUTPUTS)}


@pytest.fixture(params=["controller", "plant"])
def inst(request, fmus):
    which = request.param
    made = FmuInstance(fmus[0] if which == "controller" else fmus[1], which, *SIGNALS[which])
    made.initialize({}, 0.0, 10.0)
    yield made
    made.close()


def python_frames_during(call):
    """The names of the FMU's own Python functions that ran during ``call()``."""
    seen = []

    def profile(frame, event, arg):
        if event == "call" and "_lib" in frame.f_globals.get("__name__", ""):
            seen.append(frame.f_code.co_name)
    sys.setprofile(profile)
    try:
        status = call()
    finally:
        sys.setprofile(None)
    assert status == 0
    return seen


def test_getting_and_setting_inputs_and_outputs_never_enters_python(inst):
    c = inst.component
    assert python_frames_during(
        lambda: inst.set_real(c, inst.in_vr, inst.n_in, inst.in_values)) == []
    assert python_frames_during(
        lambda: inst.get_real(c, inst.out_vr, inst.n_out, inst.out_values)) == []
    # the probe does see the slave: a doStep and a parameter's get run Python
    assert "do_step" in python_frames_during(lambda: inst.do_step(c, 0.0, 1e-3, 1))
    param = next(v for v in inst.md.modelVariables if v.type == "Integer")
    vr = (fmi2ValueReference * 1)(param.valueReference)
    assert python_frames_during(
        lambda: inst.fmu.dll.fmi2GetInteger(c, vr, 1, (fmi2Integer * 1)())) != []


def test_the_slave_sees_what_the_host_set_and_the_host_what_a_state_restores(inst):
    c, dll = inst.component, inst.fmu.dll
    values = [0.125 * (i + 1) for i in range(inst.n_in)]
    inst.in_values[:] = values
    assert inst.set_real(c, inst.in_vr, inst.n_in, inst.in_values) == 0
    state = fmi2FMUstate()
    assert dll.fmi2GetFMUstate(c, byref(state)) == 0
    saved = json.loads(bytes(inst.fmu.serializeFMUstate(state)))["vars"]
    inputs, outputs = SIGNALS[inst.label]
    assert [saved[n] for n in inputs] == values                 # Python read the shared memory
    assert inst.do_step(c, 0.0, 1e-3, 1) == 0
    assert inst.get_real(c, inst.out_vr, inst.n_out, inst.out_values) == 0
    stepped = inst.out_values[:]
    assert dll.fmi2SetFMUstate(c, state) == 0                   # Python wrote the shared memory
    assert inst.get_real(c, inst.out_vr, inst.n_out, inst.out_values) == 0
    assert inst.out_values[:] == [saved[n] for n in outputs]
    assert inst.do_step(c, 0.0, 1e-3, 1) == 0                   # and the same step again
    assert inst.get_real(c, inst.out_vr, inst.n_out, inst.out_values) == 0
    assert inst.out_values[:] == stepped
    assert dll.fmi2FreeFMUstate(c, byref(state)) == 0


def test_a_non_finite_input_is_still_refused_at_the_step(fmus):
    plant = FmuInstance(fmus[1], "plant", PLANT_INPUTS, PLANT_OUTPUTS)
    try:
        plant.initialize({}, 0.0, 1.0)
        plant.in_values[0] = float("nan")
        assert plant.set_real(plant.component, plant.in_vr, 1, plant.in_values) == 0
        assert plant.do_step(plant.component, 0.0, 1e-3, 1) == 2          # fmi2Discard
        assert "input u=nan is not allowed: the force must be a finite number" in plant.log[-1]
        assert all(np.isfinite(plant.get_outputs()))
    finally:
        plant.close()


def without_shim(fmu, folder):
    """A copy of ``fmu`` whose linux64 binary is pythonfmu's own (as the win64 one is)."""
    out = folder / fmu.name
    name = f"binaries/linux64/{fmu.stem}.so"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            if item.filename == name:
                continue
            data = src.read(item)
            dst.writestr(item, data)
            if item.filename == "binaries/linux64/pythonfmu-export.so":
                dst.writestr(name, data)
    return out


def test_pythonfmus_own_binary_runs_the_same_loop_bit_for_bit(fmus, tmp_path):
    plain = [without_shim(f, tmp_path) for f in fmus]
    assert not any(b"cartpole_shim_attach" in zipfile.ZipFile(f).read(
        f"binaries/linux64/{f.stem}.so") for f in plain)
    case = Case("astdtsmc", "nominal", stop_time=1.0)
    ref = cosimulate(case, *fmus)
    got = cosimulate(case, *plain)
    assert np.array_equal(got.view("f8"), ref.view("f8"))
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.mark.parametrize("index, component", [(0, "controller"), (1, "plant")])
def test_the_shims_table_is_the_model_description(fmus, index, component):
    """build.py's table (from plant/interface.py) names each value reference as the FMU does,
    and shares exactly the inputs and outputs."""
    import re

    import build
    from fmpy import read_model_description

    rows = re.findall(r'X\("(\w+)", (\d), (\d), (\d), (-?\d+)\)', build.shim_table(component))
    md = read_model_description(str(fmus[index])).modelVariables
    assert [v.valueReference for v in md] == list(range(len(rows)))
    for (name, type_, causality, variability, slot), var in zip(rows, md):
        assert (name, build._C_TYPES[int(type_)], build._C_CAUSALITIES[int(causality)],
                build._C_VARIABILITIES[int(variability)]) == (
                    var.name, var.type, var.causality, var.variability)
        assert (int(slot) >= 0) == (var.causality in ("input", "output"))


def test_reset_makes_the_slave_anew_on_the_same_memory(fmus):
    """pythonfmu's fmi2Reset makes a new slave: it attaches to the shim's memory again, so
    the outputs read back their start values and the same step gives the same outputs."""
    inst = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    try:
        inst.initialize({}, 0.0, 1.0)
        inst.in_values[:] = [0.3, 0.0, 0.0, 0.0]
        first = inst.step(0.0, 1e-3)[:]
        assert any(first)
        assert inst.fmu.dll.fmi2Reset(inst.component) == 0
        inst.fmu.setupExperiment(startTime=0.0)        # FMI 2.0: no fmi2GetReal before
        inst.fmu.enterInitializationMode()
        assert inst.get_outputs()[:] == [0.0] * inst.n_out
        inst.fmu.exitInitializationMode()
        assert inst.step(0.0, 1e-3)[:] == first
    finally:
        inst.close()


def test_the_direct_step_keeps_pythonfmus_statuses_and_last_successful_time(fmus, tmp_path):
    """The shim calls the slave's do_step itself: the statuses, the messages and
    fmi2GetRealStatus(fmi2LastSuccessfulTime) are those of pythonfmu's own doStep."""
    from fmpy.fmi2 import fmi2LastSuccessfulTime

    def run(plant_fmu):
        plant = FmuInstance(plant_fmu, "plant", PLANT_INPUTS, PLANT_OUTPUTS)
        seen = []
        try:
            plant.initialize({}, 0.0, 1.0)
            saved = None
            for t, u in ((0.0, 1.0), (1e-3, float("nan")), (1e-3, 2.0)):
                if saved is None:
                    saved = plant.fmu.getFMUstate() if t else None
                else:                 # FMI 2.0: a discarded step leaves the slave failed
                    plant.fmu.setFMUstate(saved)
                    plant.fmu.freeFMUstate(saved)
                plant.in_values[0] = u
                status = plant.set_real(plant.component, plant.in_vr, 1, plant.in_values)
                status = max(status, plant.do_step(plant.component, t, 1e-3, 1))
                last = fmi2Real()
                assert plant.fmu.dll.fmi2GetRealStatus(plant.component, fmi2LastSuccessfulTime,
                                                       byref(last)) == 0
                seen.append((status, last.value, plant.log[-1] if status else ""))
        finally:
            plant.close()
        return seen

    direct = run(fmus[1])
    assert [s[:2] for s in direct] == [(0, 1e-3), (2, 1e-3), (0, 2e-3)]
    assert "input u=nan is not allowed" in direct[1][2]
    assert direct == run(without_shim(fmus[1], tmp_path))
