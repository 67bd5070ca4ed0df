"""Extreme values into both FMUs (step size, time, inputs, parameters): every refusal is
fmi2Error or (a doStep's) fmi2Discard with a message that names the value, never an
exception's text with its class, never fmi2Fatal; an output stays finite."""
import builtins
import math
import re

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, FmuInstance)
from fmpy.fmi2 import fmi2Integer, fmi2Real, fmi2ValueReference

OK, WARNING, DISCARD, ERROR = 0, 1, 2, 3
# Every Python exception class a message could name, and the law's own.
EXCEPTIONS = sorted({n for n, v in vars(builtins).items()
                     if isinstance(v, type) and issubclass(v, BaseException)}
                    | {"ControllerFault", "Traceback"})
CLASS_NAME = re.compile(r"\b(" + "|".join(EXCEPTIONS) + r")\b")

EXTREME = st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 1e-9, 1e-3, 1.0, 1e9, 1e300,
                           1.7976931348623157e308, -1e-300, -1.0, -1e300,
                           -1.7976931348623157e308, math.nan, math.inf, -math.inf])
VALUES = EXTREME | st.floats(allow_nan=True, allow_infinity=True)
# A Real parameter of each FMU set to an extreme value at initialization.
PARAMETERS = {"controller": ("Ts", "K", "lambda1", "phi_st", "q_theta", "r_u"),
              "plant": ("m_c", "L", "theta0", "df1_amp", "d_freq", "g")}


@pytest.fixture(scope="module")
def instances(fmus):
    made = {"controller": FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS,
                                      CONTROLLER_OUTPUTS),
            "plant": FmuInstance(fmus[1], "plant", PLANT_INPUTS, PLANT_OUTPUTS)}
    yield made
    for inst in made.values():
        inst.close()


def refs(inst, *names):
    return (fmi2ValueReference * len(names))(*(inst.vars[n].valueReference for n in names))


def run(inst, which, start, parameter, value, inputs, t_offset, h, method=4):
    """Reset, initialize at ``start`` with ``parameter = value`` (the controller's
    ``method``), set ``inputs``, step at ``start + t_offset`` by ``h`` and read the outputs:
    every status and message."""
    dll, c = inst.fmu.dll, inst.component
    inst.log.clear()
    statuses = {"reset": dll.fmi2Reset(c),
                "setup": dll.fmi2SetupExperiment(c, 0, 0.0, start, 0, 0.0),
                "enter": dll.fmi2EnterInitializationMode(c)}
    extra = {"gains": 0, "method": method} if which == "controller" else {"scenario": 3}
    for name, v in extra.items():
        statuses["switch"] = dll.fmi2SetInteger(c, refs(inst, name), 1, (fmi2Integer * 1)(v))
    statuses["parameter"] = dll.fmi2SetReal(c, refs(inst, parameter), 1, (fmi2Real * 1)(value))
    statuses["exit"] = dll.fmi2ExitInitializationMode(c)
    names = CONTROLLER_INPUTS if which == "controller" else PLANT_INPUTS
    values = inputs[:len(names)]
    statuses["inputs"] = dll.fmi2SetReal(c, refs(inst, *names), len(names),
                                         (fmi2Real * len(names))(*values))
    t = start + t_offset
    statuses["step"] = dll.fmi2DoStep(c, t, h, 1)
    outs = CONTROLLER_OUTPUTS if which == "controller" else PLANT_OUTPUTS
    got = (fmi2Real * len(outs))()
    statuses["outputs"] = dll.fmi2GetReal(c, refs(inst, *outs), len(outs), got)
    return statuses, list(got), list(inst.log)


def check(statuses, outputs, log):
    for call, status in statuses.items():
        assert status in (OK, WARNING, DISCARD, ERROR), (call, status, log)  # never fatal
        if call != "step":
            assert status != DISCARD, (call, log)       # FMI 2.0: discard only from a step
    if any(s >= DISCARD for s in statuses.values()):
        assert any(m.startswith(("[error]", "[discard]")) for m in log), (statuses, log)
    for message in log:
        assert not CLASS_NAME.search(message), message
        assert "Traceback" not in message
    if statuses["outputs"] == OK and statuses["step"] == OK:
        assert all(math.isfinite(v) for v in outputs), (outputs, log)


@pytest.mark.parametrize("which", ["controller", "plant"])
@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(start=EXTREME, parameter=st.integers(0, 5), value=VALUES, method=st.integers(1, 5),
       inputs=st.lists(VALUES, min_size=4, max_size=4),
       t_offset=st.sampled_from([0.0, 0.0, 0.0, 1e-3, -1e-3]) | VALUES, h=VALUES)
# the two the issue found raw: a plant step of 1e300, a controller at t = -1e308
@example(method=4, start=0.0, parameter=0, value=1.0, inputs=[0.0] * 4, t_offset=0.0, h=1e300)
@example(method=4, start=-1e308, parameter=0, value=1e-3, inputs=[0.1, 0.0, 0.0, 0.0], t_offset=0.0,
         h=1e-3)
@example(method=4, start=0.0, parameter=0, value=1e-3, inputs=[0.1, 0.0, 0.0, 0.0], t_offset=-1e308,
         h=1e-3)
@example(method=4, start=0.0, parameter=0, value=1e-3, inputs=[1e300, 1e300, 1e300, 1e300],
         t_offset=0.0, h=1e-3)
def test_extreme_values_are_refused_in_words(instances, which, start, parameter, value,
                                             method, inputs, t_offset, h):
    inst = instances[which]
    name = PARAMETERS[which][parameter]
    statuses, outputs, log = run(inst, which, start, name, value, inputs, t_offset, h, method)
    check(statuses, outputs, log)


@pytest.mark.parametrize("which", ["controller", "plant"])
def test_the_raw_exceptions_the_issue_found_now_name_the_values(instances, which):
    """Plant h = 1e300 (a math domain error) and a force of 1e300: fmi2Discard, a message
    naming the values and what is allowed, the state as it was; the controller started at
    t = -1e308 (an overflow) steps; a measurement of 1e300 is a fault naming it."""
    inst = instances[which]
    if which == "plant":
        statuses, outputs, log = run(inst, which, 0.0, "m_c", 1.0, [0.0], 0.0, 1e300)
        assert statuses["step"] == DISCARD
        assert any("fmi2DoStep(t=0.0, h=1e+300) with u=0.0: the state would leave the finite "
                   "numbers" in m and "allowed: a step and a force whose integration stays "
                   "finite" in m for m in log), log
        statuses, outputs, log = run(inst, which, 0.0, "m_c", 1.0, [1e300], 0.0, 1e-3)
        assert statuses["step"] == DISCARD and "with u=1e+300" in log[-1]
    else:
        statuses, outputs, log = run(inst, which, -1e308, "Ts", 1e-3, [0.1, 0, 0, 0], 0.0,
                                     1e-3)
        assert statuses["step"] == OK, log
        statuses, outputs, log = run(inst, which, 0.0, "Ts", 1e-3, [1e300] * 4, 0.0, 1e-3)
        assert statuses["step"] == DISCARD
        assert any(m.startswith("[discard]") and "theta=1e+300" in m and "u set to 0" in m
                   for m in log), log
    check(statuses, outputs, log)


def test_setup_experiment_refuses_times_that_are_not_finite(instances):
    inst = instances["plant"]
    dll, c = inst.fmu.dll, inst.component
    assert dll.fmi2Reset(c) == OK
    for start, stop_defined, stop in ((math.nan, 0, 0.0), (math.inf, 0, 0.0), (0.0, 1, -1.0),
                                      (0.0, 1, math.inf)):
        inst.log.clear()
        assert dll.fmi2SetupExperiment(c, 0, 0.0, start, stop_defined, stop) == ERROR
        assert f"fmi2SetupExperiment(startTime={start!r}" in inst.log[-1]
        assert "startTime must be a finite number" in inst.log[-1]
    assert dll.fmi2SetupExperiment(c, 1, -1.0, 0.0, 0, 0.0) == ERROR   # tolerance <= 0
    assert dll.fmi2SetupExperiment(c, 1, 1e-6, 0.0, 1, 1.0) == OK
