"""The shim's batched step (issue 13): ``cartpole_doStepIO`` is fmi2SetReal, fmi2DoStep and
fmi2GetReal in one foreign call. The master uses it when the binary exports it and the three
standard calls otherwise: both paths give the same results bit for bit, and a wrong call the
same status, the same messages and the same error naming the same call."""
import shutil
import zipfile
from ctypes import c_double

import numpy as np
import pytest

from cartpole import Case, CoSimulation, CoSimulationError, cosimulate
from cartpole.errors import InvalidValueError
from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, STEP_IO, STEP_IO_CALL, STEP_IO_CALLS,
                                   FmuInstance)

SIGNALS = {"controller": (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS),
           "plant": (PLANT_INPUTS, PLANT_OUTPUTS)}


def without_step_io(fmu, folder):
    """A copy of ``fmu`` whose linux64 binary is pythonfmu's own (as the win64 one is): it
    does not export cartpole_doStepIO."""
    out = folder / fmu.name
    name = f"binaries/linux64/{fmu.stem}.so"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            if item.filename != name:
                dst.writestr(item.filename, src.read(item.filename))
        dst.writestr(name, src.read("binaries/linux64/pythonfmu-export.so"))
    return out


@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
def test_the_batched_and_the_standard_path_give_the_same_run_bit_for_bit(fmus, coupling):
    case = Case("astdtsmc", "nominal", stop_time=1.0)
    with CoSimulation(case, *fmus, coupling=coupling) as batched, \
            CoSimulation(case, *fmus, coupling=coupling, batched=False) as standard:
        assert batched.batched and not standard.batched
        for sim in (batched, standard):
            sim.run(333)                  # in pieces, as the HIL and stream() run it
            sim.run()
        assert np.array_equal(batched.result().view("f8"), standard.result().view("f8"))
    assert np.array_equal(cosimulate(case, *fmus, coupling=coupling).view("f8"),
                          cosimulate(case, *fmus, coupling=coupling, batched=False).view("f8"))


def test_a_fault_during_the_run_is_the_same_error_on_both_paths(fmus):
    # The pole lies flat: the law's b1 ~ cos(theta) vanishes at the first sample (discard).
    case = Case("dsmc", "none", stop_time=1.0, plant={"theta0": 1.5707})
    errors = []
    for batched in (True, False):
        with CoSimulation(case, *fmus, batched=batched) as sim:
            assert sim.batched == batched
            with pytest.raises(CoSimulationError) as err:
                sim.run()
            errors.append((str(err.value), list(sim.ctrl.log), sim.k,
                           list(sim.ctrl.out_values)))
    assert errors[0] == errors[1]
    assert "controller FMU (CartPoleController.fmu): fmi2DoStep failed with status discard " \
           "at t=0 s" in errors[0][0]


def wrong(inst, which):
    """Make the next step of ``inst`` fail at one of its calls, or in its input."""
    if which == "fmi2SetReal of an output":
        inst.in_vr[0] = inst.vars[{"plant": "theta", "controller": "u"}[inst.label]].valueReference
    elif which == "fmi2GetReal of an unknown value reference":
        inst.out_vr[0] = 99
    elif which == "a non-finite input":
        inst.in_values[0] = float("nan")
    return {"fmi2DoStep with h < 0": -1e-3}.get(which, 1e-3)


WRONG = ["fmi2SetReal of an output", "fmi2DoStep with h < 0",
         "fmi2GetReal of an unknown value reference", "a non-finite input"]


@pytest.mark.parametrize("which", WRONG)
@pytest.mark.parametrize("label", ["controller", "plant"])
def test_a_wrong_call_is_the_same_status_messages_and_error_on_both_paths(fmus, label, which):
    seen = []
    for batched in (True, False):
        inst = FmuInstance(fmus[label == "plant"], label, *SIGNALS[label], batched=batched)
        try:
            assert inst.batched == batched
            inst.initialize({}, 0.0, 1.0)
            inst.in_values[:] = [0.1] * inst.n_in
            inst.step(0.0, 1e-3)                                  # one good step first
            h = wrong(inst, which)
            inst.log.clear()
            try:
                inst.step(1e-3, h)
                error = None
            except CoSimulationError as exc:
                error = str(exc)
            seen.append((error, list(inst.log), list(inst.out_values)))
        finally:
            inst.close()
    assert seen[0] == seen[1]
    error = seen[0][0]
    if which == "a non-finite input" and label == "controller":
        # The controller latches a fault on a NaN state: a discard of its fmi2DoStep.
        assert "fmi2DoStep failed with status discard" in error
    elif which == "a non-finite input":
        assert "fmi2DoStep failed with status discard" in error and "u=nan" in error
    else:
        call = which.split()[0]
        assert f"{call} failed with status error at t=0.001 s" in error, error
        assert seen[0][1] and call in seen[0][1][-1]             # the shim's message, once


@pytest.mark.parametrize("which", WRONG[:3])
def test_the_batched_call_returns_the_status_of_the_call_that_failed_and_which(fmus, which):
    """The raw statuses: cartpole_doStepIO's code is the failed call's status plus
    STEP_IO_CALL times its place, and the three calls made one by one return that status
    at that call (and make no later one)."""
    codes = []
    for batched in (True, False):
        inst = FmuInstance(fmus[0], "controller", *SIGNALS["controller"], batched=False)
        try:
            inst.initialize({}, 0.0, 1.0)
            h = wrong(inst, which)
            c, n_in, n_out = inst._args
            args = (c, inst.in_vr, n_in, inst.in_values, c_double(0.0), c_double(h), 1,
                    inst.out_vr, n_out, inst.out_values)
            if batched:
                io = getattr(inst.fmu.dll, STEP_IO)
                code = io(*args)
                codes.append((STEP_IO_CALLS[code // STEP_IO_CALL], code % STEP_IO_CALL))
            else:
                for call, status in zip(STEP_IO_CALLS, (
                        inst._set_in(*args[:4]), inst._do_step(c, *args[4:7]),
                        inst._get_out(c, *args[7:]))):
                    if status > 1:
                        codes.append((call, status))
                        break
        finally:
            inst.close()
    assert codes[0] == codes[1] == (which.split()[0], 3)          # fmi2Error at that call


def test_the_fmus_documentation_says_what_the_batched_call_returns():
    import build

    note = build._load(build.METADATA).STEP_IO_NOTE
    assert f"plus {STEP_IO_CALL} times the place of its call (" + ", ".join(
        f"{i} `{call}`" for i, call in enumerate(STEP_IO_CALLS)) + ")" in note


def test_a_binary_without_the_batched_call_runs_the_standard_calls(fmus, tmp_path):
    plain = [without_step_io(f, tmp_path) for f in fmus]
    case = Case("astdtsmc", "nominal", stop_time=0.5)
    with CoSimulation(case, *plain) as sim:
        assert not sim.batched and not sim.ctrl.batched and not sim.plant.batched
        sim.run()
        got = sim.result()
    # one FMU with it and one without: the standard calls for both
    with CoSimulation(case, fmus[0], plain[1]) as sim:
        assert sim.ctrl.batched and not sim.plant.batched and not sim.batched
        sim.run()
        mixed = sim.result()
    ref = cosimulate(case, *fmus)
    assert np.array_equal(got.view("f8"), ref.view("f8"))
    assert np.array_equal(mixed.view("f8"), ref.view("f8"))
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.mark.parametrize("value", ["no", 0, None])
def test_batched_must_be_a_bool(fmus, value):
    with pytest.raises(InvalidValueError, match=f"batched={value!r} is not allowed: give True"):
        CoSimulation(Case(stop_time=0.01), *fmus, batched=value)
