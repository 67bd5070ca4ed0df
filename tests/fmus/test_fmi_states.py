"""FMI 2.0's co-simulation state machine (fmu_src/fmi_states.py): every function in every
state an instance can reach, against the one table, through fmpy's low-level API; a
doStep that does not start where the last one ended; a wrong GUID. The plain C host's
side is tests/fmus/test_c_host_states.py."""
import ctypes
import importlib.util
from ctypes import byref, c_char, c_double, c_int, c_size_t, c_void_p
from pathlib import Path

import pytest
from fmpy.fmi2 import fmi2Boolean, fmi2FMUstate, fmi2Integer, fmi2Real, fmi2ValueReference

from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, FmuInstance)

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("_fmi_states", ROOT / "fmu_src" / "fmi_states.py")
STATES = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(STATES)
MACHINE = STATES.FMI2_COSIMULATION
OK, DISCARD, ERROR = 0, 2, 3

# The states an instance of these FMUs can be in. Not reachable: startAndEnd (no instance
# yet: only fmi2Instantiate, which makes one), stepInProgress and stepCanceled (their
# doStep never runs asynchronously) and fatal (they never return fmi2Fatal).
REACHABLE = ("instantiated", "initializationMode", "stepComplete", "stepFailed",
             "terminated", "error")
# Functions an instance answers that pythonfmu 0.7.0 does not support: where the table
# allows them they still fail, with pythonfmu's "not supported", never the table's words.
UNSUPPORTED = {"fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives",
               "fmi2GetRealOutputDerivatives", "fmi2CancelStep", "fmi2GetStatus",
               "fmi2GetIntegerStatus", "fmi2GetStringStatus"}
# Taking no instance, or returning nothing: nothing to check per state.
NO_STATUS = {"fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2Instantiate", "fmi2FreeInstance"}


def make(fmus, which):
    if which == "controller":
        return FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    return FmuInstance(fmus[1], "plant", PLANT_INPUTS, PLANT_OUTPUTS)


def vr(inst, name):
    return inst.vars[name].valueReference


def refs(*values):
    return (fmi2ValueReference * len(values))(*values)


def set_real(inst, name, value):
    return inst.fmu.dll.fmi2SetReal(inst.component, refs(vr(inst, name)), 1,
                                    (fmi2Real * 1)(value))


# A parameter each FMU refuses at fmi2ExitInitializationMode (out of its range).
BAD_PARAMETER = {"controller": ("Ts", -1.0), "plant": ("m_c", -1.0)}
# An input whose NaN makes the next doStep return fmi2Discard.
NAN_INPUT = {"controller": "theta", "plant": "u"}


def reach(inst, which, state):
    """Drive a fresh instance into ``state`` with the calls the standard allows."""
    dll, c = inst.fmu.dll, inst.component
    if state == "instantiated":
        return
    assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 1, 10.0) == OK
    assert dll.fmi2EnterInitializationMode(c) == OK
    if state == "initializationMode":
        return
    if state == "error":
        name, value = BAD_PARAMETER[which]
        assert set_real(inst, name, value) == OK
        assert dll.fmi2ExitInitializationMode(c) == ERROR
        return
    assert dll.fmi2ExitInitializationMode(c) == OK
    if state == "terminated":
        assert dll.fmi2Terminate(c) == OK
    elif state == "stepFailed":
        assert set_real(inst, NAN_INPUT[which], float("nan")) == OK
        assert dll.fmi2DoStep(c, 0.0, 1e-3, 1) == DISCARD


def call(inst, which, name):
    """Call the FMI function ``name`` with arguments valid in the states that allow it;
    returns its status."""
    dll, c = inst.fmu.dll, inst.component
    f = getattr(dll, name)
    out_r, out_i, out_b = (fmi2Real * 1)(), (fmi2Integer * 1)(), (fmi2Boolean * 1)()
    output = "u" if which == "controller" else "theta"
    integer = "method" if which == "controller" else "scenario"
    if name == "fmi2SetDebugLogging":
        return f(c, 1, 0, None)
    if name == "fmi2SetupExperiment":
        return f(c, 0, 0.0, 0.0, 1, 10.0)
    if name in ("fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
                "fmi2Reset", "fmi2CancelStep"):
        return f(c)
    if name == "fmi2GetReal":
        return f(c, refs(vr(inst, output)), 1, out_r)
    if name == "fmi2GetInteger":
        return f(c, refs(vr(inst, integer)), 1, out_i)
    if name in ("fmi2GetBoolean", "fmi2GetString", "fmi2SetInteger", "fmi2SetBoolean",
                "fmi2SetString"):
        return f(c, None, 0, None)            # nothing of a variable's own rules
    if name == "fmi2SetReal":
        return set_real(inst, NAN_INPUT[which], 0.0)
    if name in ("fmi2GetFMUstate", "fmi2SetFMUstate", "fmi2FreeFMUstate",
                "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate",
                "fmi2DeSerializeFMUstate"):
        return state_call(inst, name)
    if name == "fmi2GetDirectionalDerivative":
        return f(c, None, 0, None, 0, None, None)
    if name == "fmi2SetRealInputDerivatives":
        return f(c, None, 0, None, None)
    if name == "fmi2GetRealOutputDerivatives":
        return f(c, None, 0, None, None)
    if name == "fmi2DoStep":
        return f(c, 0.0, 1e-3, 1)
    kinds = {"fmi2GetStatus": c_int(), "fmi2GetRealStatus": c_double(),
             "fmi2GetIntegerStatus": c_int(), "fmi2GetBooleanStatus": c_int(),
             "fmi2GetStringStatus": ctypes.c_char_p()}
    # fmi2DoStepStatus (0), fmi2LastSuccessfulTime (2), fmi2Terminated (3)
    kind = {"fmi2GetStatus": 0, "fmi2GetRealStatus": 2, "fmi2GetBooleanStatus": 3}.get(name, 0)
    return f(c, kind, byref(kinds[name]))


def state_call(inst, name):
    """An FMU state function; the ones that need a state take it from fmi2GetFMUstate, in
    a state the table allows that in wherever it allows ``name``."""
    dll, c = inst.fmu.dll, inst.component
    st = fmi2FMUstate()
    if name == "fmi2GetFMUstate":
        status = dll.fmi2GetFMUstate(c, byref(st))
        if status == OK:
            assert dll.fmi2FreeFMUstate(c, byref(st)) == OK
        return status
    if name == "fmi2DeSerializeFMUstate":
        data = (c_char * 4)(*b"null")
        status = dll.fmi2DeSerializeFMUstate(c, data, 4, byref(st))
        if status == OK:
            dll.fmi2FreeFMUstate(c, byref(st))
        return status
    assert dll.fmi2GetFMUstate(c, byref(st)) == OK
    size = c_size_t()
    if name == "fmi2SetFMUstate":
        status = dll.fmi2SetFMUstate(c, st)
    elif name == "fmi2FreeFMUstate":
        return dll.fmi2FreeFMUstate(c, byref(st))
    elif name == "fmi2SerializedFMUstateSize":
        status = dll.fmi2SerializedFMUstateSize(c, st, byref(size))
    else:
        assert dll.fmi2SerializedFMUstateSize(c, st, byref(size)) == OK
        buffer = (c_char * size.value)()
        status = dll.fmi2SerializeFMUstate(c, st, buffer, size.value)
    dll.fmi2FreeFMUstate(c, byref(st))
    return status


CHECKED = [n for n in MACHINE.calls if n not in NO_STATUS]


@pytest.mark.parametrize("state", REACHABLE)
@pytest.mark.parametrize("which", ["controller", "plant"])
def test_every_function_in_every_state_follows_the_table(fmus, which, state):
    """Each function called in each reachable state: where the table forbids it, fmi2Error
    with the table's words (the call, the state, the states allowed) and the instance still
    in that state; where it allows it, never refused by the state machine."""
    refused_text = "is not allowed in state"
    for name in CHECKED:
        inst = make(fmus, which)
        try:
            reach(inst, which, state)
            before = len(inst.log)
            status = call(inst, which, name)
            logged = list(inst.log)[before:]
            if MACHINE.allows(name, state):
                assert not any(refused_text in m for m in logged), (name, state, logged)
                if name not in UNSUPPORTED and name != "fmi2DeSerializeFMUstate":
                    assert status in (OK, DISCARD), (name, state, status, logged)
            else:
                assert status == ERROR, (name, state, status)
                assert logged == [f"[error] {MACHINE.refusal(name, state)}"], (name, logged)
                # nothing changed: the same call is refused in the same state again
                before = len(inst.log)
                assert call(inst, which, name) == ERROR
                assert list(inst.log)[before:] == logged
        finally:
            inst.close()


def test_the_table_is_the_standards():
    """Spot checks against FMI 2.0.4's table (section 4.2.4) and the Reference FMUs' masks."""
    assert MACHINE.allowed_states("fmi2DoStep") == ("stepComplete",)
    assert MACHINE.allowed_states("fmi2Terminate") == ("stepComplete", "stepFailed")
    assert MACHINE.allowed_states("fmi2ExitInitializationMode") == ("initializationMode",)
    assert MACHINE.allows("fmi2GetReal", "terminated") and not MACHINE.allows(
        "fmi2GetReal", "instantiated")
    assert not MACHINE.allows("fmi2SetReal", "terminated")
    assert MACHINE.allowed_states("fmi2Reset") == MACHINE.allowed_states("fmi2FreeInstance")
    assert "error" in MACHINE.allowed_states("fmi2SetFMUstate")
    # every state a call names is one of the table's
    for name in MACHINE.calls:
        assert set(MACHINE.allowed_states(name)) <= set(MACHINE.states)
    with pytest.raises(ValueError, match="unknown states"):
        STATES.StateMachine("x", "y", ("a",), {"f": ("b",)})


def test_exit_initialization_before_enter_is_refused_and_changes_nothing(fmus):
    inst = make(fmus, "controller")
    try:
        dll, c = inst.fmu.dll, inst.component
        assert dll.fmi2ExitInitializationMode(c) == ERROR
        assert list(inst.log)[-1] == "[error] " + MACHINE.refusal(
            "fmi2ExitInitializationMode", "instantiated")
        assert dll.fmi2DoStep(c, 0.0, 1e-3, 1) == ERROR    # still instantiated
        inst.errors_logged = 0
        inst.initialize({}, 0.0, 1.0)                      # the legal order still works
        inst.in_values[:] = [0.1, 0.0, 0.0, 0.0]
        inst.step(0.0, 1e-3)
    finally:
        inst.close()


@pytest.mark.parametrize("which", ["controller", "plant"])
def test_after_terminate_only_reset_free_and_getters(fmus, which):
    inst = make(fmus, which)
    try:
        dll, c = inst.fmu.dll, inst.component
        reach(inst, which, "terminated")
        for name in ("fmi2Terminate", "fmi2SetReal", "fmi2EnterInitializationMode",
                     "fmi2ExitInitializationMode", "fmi2DoStep", "fmi2SetupExperiment"):
            assert call(inst, which, name) == ERROR, name
            assert list(inst.log)[-1] == "[error] " + MACHINE.refusal(name, "terminated")
        assert call(inst, which, "fmi2GetReal") == OK
        assert dll.fmi2Reset(c) == OK                       # and it starts again
        inst.errors_logged = 0
        inst.initialize({}, 0.0, 1.0)
        inst.step(0.0, 1e-3)
    finally:
        inst.close()


@pytest.mark.parametrize("which", ["controller", "plant"])
def test_a_step_must_start_where_the_last_one_ended(fmus, which):
    """0, 1e-3, 2e-3 run; 1e-3 (a step repeated), 0, 5.0 and 2e-3 + h/2 are refused with
    fmi2Error, naming the time expected, and the instance steps on from 3e-3."""
    inst = make(fmus, which)
    try:
        inst.initialize({}, 0.0, 10.0)
        dll, c = inst.fmu.dll, inst.component
        h = 1e-3
        for t in (0.0, 1e-3, 2e-3):
            assert dll.fmi2DoStep(c, t, h, 1) == OK
        expected = 2e-3 + h
        for t in (1e-3, 0.0, 5.0, 2e-3, expected + h / 2, expected - h / 2):
            assert dll.fmi2DoStep(c, t, h, 1) == ERROR, t
            assert (f"fmi2DoStep(t={t!r}, h={h!r}) is not allowed: currentCommunicationPoint "
                    f"must be {expected!r}") in list(inst.log)[-1]
        # a master's rounding is no misstep: 3 h computed as k h, not t + h
        assert dll.fmi2DoStep(c, 3 * h, h, 1) == OK
        assert dll.fmi2DoStep(c, 4 * h, h, 1) == OK
    finally:
        inst.close()


def test_a_long_run_with_k_times_h_stays_on_time(fmus):
    """10 000 steps of 1 ms at t = k h, the cosim master's arithmetic, and at t += h, the
    HIL master's: none refused."""
    for accumulate in (False, True):
        inst = make(fmus, "plant")
        try:
            inst.initialize({}, 0.0, 20.0)
            dll, c = inst.fmu.dll, inst.component
            t, h = 0.0, 1e-3
            for k in range(10_000):
                t = t + h if accumulate and k else (k * h if not accumulate else t)
                assert dll.fmi2DoStep(c, t, h, 1) == OK, (k, t)
        finally:
            inst.close()


def test_the_tolerance_is_relative_and_at_most_half_a_step():
    tol = STATES.communication_point_tolerance
    assert tol(1e4, 0.0, 1e-3) == pytest.approx(1e-5)
    assert tol(1e4, 0.0, 1e-6) == 5e-7                 # never more than half the step
    assert tol(0.0, 0.0, 1e-3) == pytest.approx(1e-12)
    assert tol(0.0, -100.0, 0.0) == pytest.approx(1e-7)


@pytest.mark.parametrize("which", [0, 1])
def test_a_wrong_guid_makes_no_instance(fmus, which, tmp_path):
    """fmi2Instantiate with another GUID (or none, or for model exchange) returns NULL with
    the reason logged, as the Reference FMUs do; with the right one it makes an instance."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

    md = read_model_description(str(fmus[which]))
    folder = extract(str(fmus[which]), unzipdir=str(tmp_path))
    dll = ctypes.CDLL(str(Path(folder, "binaries", "linux64",
                               md.coSimulation.modelIdentifier + ".so")))
    messages = []

    def logger(env, name, status, category, message):
        messages.append((status, message.decode()))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = defaultCallbacks.allocateMemory
    cb.freeMemory = defaultCallbacks.freeMemory
    instantiate = dll.fmi2Instantiate
    instantiate.restype = c_void_p
    instantiate.argtypes = (ctypes.c_char_p, c_int, ctypes.c_char_p, ctypes.c_char_p,
                            ctypes.POINTER(fmi2CallbackFunctions), c_int, c_int)
    resources = Path(folder, "resources").as_uri().encode()
    wrong = "{00000000-0000-0000-0000-000000000000}"
    assert not instantiate(b"wrong", 1, wrong.encode(), resources, byref(cb), 0, 0)
    assert messages == [(ERROR, f'fmi2Instantiate: GUID "{wrong}" is not this FMU\'s: its '
                                f"modelDescription.xml says {md.guid}; no instance made (load "
                                "the modelDescription of the FMU you extracted)")]
    assert not instantiate(b"none", 1, None, resources, byref(cb), 0, 0)
    assert "GUID NULL is not this FMU's" in messages[-1][1]
    assert not instantiate(b"me", 0, md.guid.encode(), resources, byref(cb), 0, 0)
    assert "fmuType 0 is not allowed: this FMU is for co-simulation only" in messages[-1][1]
    comp = instantiate(b"right", 1, md.guid.encode(), resources, byref(cb), 0, 0)
    assert comp
    dll.fmi2FreeInstance.argtypes = (c_void_p,)
    dll.fmi2FreeInstance(comp)


def test_the_docs_page_carries_the_table_rendered_from_the_code():
    """docs/reference/fmi-errors.md holds the table as state_table_markdown renders it from
    FMI2_COSIMULATION, and the tolerance it argues for is the code's."""
    import docs_hooks

    page = docs_hooks.expand((ROOT / "docs" / "reference" / "fmi-errors.md").read_text())
    assert STATES.state_table_markdown() in page, (
        "docs/reference/fmi-errors.md does not render fmi_states.state_table_markdown()")
    # the FMI 3.0 controller's table beside it, of the same shape
    assert STATES.state_table_markdown(STATES.FMI3_COSIMULATION) in page, (
        "docs/reference/fmi-errors.md does not render "
        "fmi_states.state_table_markdown(fmi_states.FMI3_COSIMULATION)")
    assert list(STATES.MACHINES.values()) == [STATES.FMI2_COSIMULATION,
                                              STATES.FMI3_COSIMULATION]
    assert f"The deviation allowed is {STATES.TIME_TOLERANCE:g} of the largest" in page
    for state in REACHABLE:
        assert f"`{state}`" in page


def test_our_master_calls_in_a_legal_order(fmus):
    """The project's master (cartpole.cosim.master): a run, a save and restore, a reset
    and the close; a failed initialization and its close: no call refused by the table."""
    from cartpole import Case, CoSimulation
    from cartpole.cosim.master import CoSimulationError

    with CoSimulation(Case(stop_time=0.05), *fmus) as sim:
        ctrl, plant = sim.ctrl, sim.plant
        sim.run(20)
        saved = sim.save()
        sim.run()
        sim.restore(saved)
        sim.run()
        sim.reset()
        sim.run()
    bad = make(fmus, "controller")
    with pytest.raises(CoSimulationError, match="Ts=-1.0 is not allowed"):
        bad.initialize({"Ts": -1.0}, 0.0, 1.0)
    bad.close()
    for inst in (ctrl, plant, bad):
        assert not any("is not allowed in state" in m for m in inst.log), list(inst.log)
