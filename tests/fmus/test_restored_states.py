"""A restored state is checked value by value: crafted serialized states whose outputs,
internal state, FMI state or times are not what the FMU could hold are refused with
fmi2Error and a message naming the value, and the instance keeps the state it had."""
import json
import math

import pytest
from fmpy.fmi1 import FMICallException

from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, FmuInstance)

NAN, INF = math.nan, math.inf

# (FMU, path into the state, value, what the message says)
CRAFTED = [
    ("controller", ("vars", "u"), NAN, "the state's u=nan is not allowed: a finite number"),
    ("controller", ("vars", "S1"), INF, "the state's S1=inf is not allowed"),
    ("controller", ("vars", "beta_hat"), NAN, "the state's beta_hat=nan is not allowed"),
    ("controller", ("vars", "S2"), -INF, "the state's S2=-inf is not allowed"),
    ("controller", ("vars", "z"), NAN, "the state's z=nan is not allowed"),
    ("controller", ("vars", "w"), INF, "the state's w=inf is not allowed"),
    ("controller", ("vars", "fault"), 1, "the state's fault=1 is not allowed: true or false"),
    ("controller", ("internal", "law", 0), NAN, "law state [nan, "),
    ("controller", ("fmi_state",), "fatal", "the state's fmi_state='fatal' is not allowed"),
    ("controller", ("fmi_state",), "stepInProgress", "fmi_state='stepInProgress'"),
    ("controller", ("next_time",), NAN, "the state's next_time=nan is not allowed"),
    ("controller", ("start_time",), -INF, "the state's start_time=-inf is not allowed"),
    ("plant", ("vars", "theta"), NAN, "the state's theta=nan is not allowed"),
    ("plant", ("vars", "v"), -INF, "the state's v=-inf is not allowed"),
    ("plant", ("internal", 3), INF, "plant state [0.001, "),
    ("plant", ("fmi_state",), "startAndEnd", "fmi_state='startAndEnd'"),
    ("plant", ("next_time",), INF, "next_time=inf"),
]


def make(fmus, which):
    if which == "controller":
        inst = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
        inst.initialize({}, 0.0, 10.0)
        inst.in_values[:] = [0.2, 0.1, 0.0, 0.0]
    else:
        inst = FmuInstance(fmus[1], "plant", PLANT_INPUTS, PLANT_OUTPUTS)
        inst.initialize({}, 0.0, 10.0)
        inst.in_values[:] = [1.0]
    inst.step(0.0, 1e-3)
    return inst


@pytest.mark.parametrize("which, path, value, says", CRAFTED,
                         ids=[f"{c[0]}-{'.'.join(map(str, c[1]))}={c[2]}" for c in CRAFTED])
def test_a_crafted_state_is_refused_and_the_instance_keeps_its_own(fmus, which, path, value,
                                                                   says):
    inst = make(fmus, which)
    try:
        f = inst.fmu
        own = f.getFMUstate()
        data = json.loads(bytes(f.serializeFMUstate(own)))
        f.freeFMUstate(own)
        inner = data
        for key in path[:-1]:
            inner = inner[key]
        inner[path[-1]] = value
        before = list(inst.get_outputs())
        crafted = f.deSerializeFMUstate(json.dumps(data).encode())
        with pytest.raises(FMICallException) as exc:
            f.setFMUstate(crafted)
        f.freeFMUstate(crafted)
        assert exc.value.status == 3                        # fmi2Error
        message = [m for m in inst.log if m.startswith("[error] fmi2SetFMUstate: ")][-1]
        assert says in message and message.endswith("; the instance keeps its state")
        assert "Error:" not in message                      # no exception class
        after = list(inst.get_outputs())
        assert after == before and all(math.isfinite(v) for v in after)
        inst.step(1e-3, 1e-3)                              # it steps on from its own state
        assert all(math.isfinite(v) for v in inst.out_values)
    finally:
        inst.close()


def test_the_untouched_state_restores(fmus):
    """The same round trip without a crafted value restores, so the refusals above are
    the crafted values'."""
    for which in ("controller", "plant"):
        inst = make(fmus, which)
        try:
            f = inst.fmu
            own = f.getFMUstate()
            data = bytes(f.serializeFMUstate(own))
            f.freeFMUstate(own)
            before = list(inst.get_outputs())
            inst.step(1e-3, 1e-3)
            restored = f.deSerializeFMUstate(data)
            f.setFMUstate(restored)
            f.freeFMUstate(restored)
            assert list(inst.get_outputs()) == before
            inst.step(1e-3, 1e-3)                          # its time restored too
        finally:
            inst.close()
