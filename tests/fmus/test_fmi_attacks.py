"""Odd FMI calls: each is an fmi2Error with a message, never an exception inside pythonfmu
(fmi2Fatal, then a segfault a call or two later). Every case runs ten times in one fresh
process, which then still co-simulates the nominal case bit for bit as the library does."""
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

NOT_HANDED_OUT = "is not a state this instance handed out"

# Each case: (FMU "controller" or "plant", what it does to an initialized instance `fmu`,
# a text the FMU's error message holds).
CASES = {
    "plant-doStep-h-zero": ("plant", "fmu.fmu.doStep(0.0, 0.0)", "h=0.0) is not allowed"),
    "plant-doStep-h-negative": ("plant", "fmu.fmu.doStep(0.0, -1e-3)", "is not allowed"),
    "plant-doStep-nan-time": ("plant", "fmu.fmu.doStep(float('nan'), 1e-3)", "t=nan"),
    # (a huge finite force is fmi2Discard with the state kept: tests/fmus/test_extremes.py)
    "controller-doStep-nan-time": ("controller", "fmu.fmu.doStep(float('nan'), 1e-3)",
                                   "t=nan"),
    "controller-doStep-huge-h": ("controller", "fmu.fmu.doStep(0.0, 1e9)",
                                 "samples of Ts=0.001 s, at most"),
    # Parameters the issue found accepted, then a doStep that raised or never returned.
    "controller-Ts-subnormal": ("controller", "reinit(fmu, Ts=5e-324)",
                                "Ts=5e-324 is not allowed"),
    "controller-Ts-tiny-then-doStep": ("controller", "reinit(fmu, Ts=1e-300); "
                                       "fmu.fmu.doStep(0.0, 1e-3)",
                                       "1e+297 samples of Ts=1e-300 s, at most"),
    "plant-substeps-1e8": ("plant", "reinit(fmu, substeps=10 ** 8)",
                           "substeps=100000000 is not allowed"),
    "garbage-state-bytes": ("controller", "fmu.fmu.deSerializeFMUstate(b'garbage'); "
                            "fmu.fmu.setFMUstate(fmu.fmu.deSerializeFMUstate(b'garbage'))",
                            "not a state of this FMU"),
    "crafted-state-sets-do_step": ("controller", "crafted(fmu)", "not this FMU's"),
    # Field by field, the internal part too: a NaN there gave NaN outputs with fmi2OK.
    "crafted-plant-state-nan": ("plant", "crafted(fmu, 'internal', 1, float('nan'))",
                                "plant state [0.0, nan, 0.0, 0.0, 0.0] is not allowed"),
    "crafted-controller-samples": ("controller", "crafted(fmu, 'internal', 'samples', 'x')",
                                   "samples='x' is not allowed"),
    "crafted-controller-law-nan": ("controller", "crafted(fmu, 'internal', 'law', 0, "
                                   "float('nan'))", "law state [nan, "),
    "another-fmus-state": ("controller", "foreign(fmu, plant_path)", "not of"),
    # States are Python objects behind raw pointers: a wrong pointer must never reach them.
    "state-freed-twice": ("controller", "st = fmu.fmu.getFMUstate(); copy = fmi2FMUstate("
                          "st.value); fmu.fmu.freeFMUstate(st); assert not st; "
                          "fmu.fmu.freeFMUstate(copy)", NOT_HANDED_OUT),
    "freed-state-set": ("plant", "st = fmu.fmu.getFMUstate(); copy = fmi2FMUstate(st.value); "
                        "fmu.fmu.freeFMUstate(st); fmu.fmu.setFMUstate(copy)", NOT_HANDED_OUT),
    "another-instances-state": ("controller", "other_instance_state(fmu, ctrl_path)",
                                NOT_HANDED_OUT),
    "made-up-state-pointer": ("plant", "fmu.fmu.setFMUstate(fmi2FMUstate(0x1234))",
                              NOT_HANDED_OUT),
    "state-serialized-into-a-short-buffer": (
        "controller", "st = fmu.fmu.getFMUstate(); buf = create_string_buffer(4); "
        "fmu.fmu.fmi2SerializeFMUstate(fmu.component, st, buf, 4)", "cannot hold"),
    "state-deserialized-from-a-terabyte": (
        "plant", "st = fmi2FMUstate(); fmu.fmu.fmi2DeSerializeFMUstate(fmu.component, "
        "create_string_buffer(8), 1 << 40, byref(st))", "are not a serialized state"),
    "getter-with-null-value-references": ("controller", "fmu.fmu.fmi2GetReal(fmu.component, "
                                          "None, 1, (fmi2Real * 1)())", "neither may be NULL"),
    "setter-with-null-values": ("plant", "fmu.fmu.fmi2SetReal(fmu.component, "
                                "(fmi2ValueReference * 1)(0), 1, None)", "neither may be NULL"),
    "state-got-into-a-null-pointer": ("controller", "fmu.fmu.fmi2GetFMUstate(fmu.component, "
                                      "None)", "FMUstate pointer is NULL"),
}

SCRIPT = """
import json, sys
from fmpy.fmi1 import FMICallException
from ctypes import byref, create_string_buffer
from fmpy.fmi2 import fmi2FMUstate, fmi2Real, fmi2ValueReference
import numpy as np
from cartpole import Case, cosimulate
from cartpole.cosim.inprocess import simulate_inprocess
from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_OUTPUTS,
                             FmuInstance)

ctrl_path, plant_path, which, action, needle = sys.argv[1:6]

def reinit(fmu, **values):
    # the instance reset and initialized again with these parameters
    fmu.fmu.reset()
    fmu.fmu.setupExperiment(startTime=0.0, stopTime=10.0)
    fmu.fmu.enterInitializationMode()
    fmu.set_start_values(values)
    fmu.fmu.exitInitializationMode()

def set_u(fmu, value):
    vr = (fmi2ValueReference * 1)(fmu.vars["u"].valueReference)
    fmu.fmu.fmi2SetReal(fmu.component, vr, 1, (fmi2Real * 1)(value))

def crafted(fmu, *path_and_value):
    # the instance's own state with one field set (default: a variable do_step = 1)
    *path, value = path_and_value or ("vars", "do_step", 1)
    state = fmu.fmu.getFMUstate()
    data = json.loads(bytes(fmu.fmu.serializeFMUstate(state)))
    inner = data
    for key in path[:-1]:
        inner = inner[key]
    inner[path[-1]] = value
    fmu.fmu.setFMUstate(fmu.fmu.deSerializeFMUstate(json.dumps(data).encode()))
    fmu.fmu.doStep(0.0, 1e-3)        # reached only when the state was taken

def foreign(fmu, other_path):
    other = FmuInstance(other_path, "plant", ("u",), PLANT_OUTPUTS, logging_on=False)
    other.initialize({}, 0.0, 1.0)
    data = bytes(other.fmu.serializeFMUstate(other.fmu.getFMUstate()))
    other.close()
    fmu.fmu.setFMUstate(fmu.fmu.deSerializeFMUstate(data))

def other_instance_state(fmu, path):
    other = FmuInstance(path, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS,
                        logging_on=False)
    other.initialize({}, 0.0, 1.0)
    st = other.fmu.getFMUstate()
    try:
        fmu.fmu.setFMUstate(st)
    finally:
        other.fmu.freeFMUstate(st)
        other.close()

statuses = []
for _ in range(10):
    if which == "controller":
        fmu = FmuInstance(ctrl_path, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    else:
        fmu = FmuInstance(plant_path, "plant", ("u",), PLANT_OUTPUTS)
    fmu.initialize({}, 0.0, 10.0)
    try:
        exec(action)
        statuses.append("ok")
    except FMICallException as exc:
        statuses.append(exc.status)
    assert any(needle in m for m in fmu.log if m.startswith("[error]")), list(fmu.log)
    fmu.close()
case = Case(stop_time=1.0)
good = cosimulate(case, ctrl_path, plant_path)
assert np.array_equal(good.view("f8"), simulate_inprocess(case).view("f8"))
print(json.dumps(statuses))
"""


@pytest.mark.parametrize("name", CASES)
def test_odd_call_is_fmi2error_ten_times_and_the_process_still_runs_right(fmus, name):
    import json

    which, action, needle = CASES[name]
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(SCRIPT), str(fmus[0]),
                        str(fmus[1]), which, action, needle],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    statuses = json.loads(p.stdout.strip().splitlines()[-1])
    assert statuses == [3] * 10, statuses                 # fmi2Error, never fmi2Fatal


GUARD_SCRIPT = """
import json, sys
from pythonfmu import Fmi2Slave
from pythonfmu.enums import Fmi2Status
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_OUTPUTS, FmuInstance

held = [FmuInstance(sys.argv[1], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS),
        FmuInstance(sys.argv[2], "plant", ("u",), PLANT_OUTPUTS)]
# Each FMU's slave class and its fmu_support, as the FMU loaded them.
slaves = {}
for module in list(sys.modules.values()):
    for obj in list(vars(module).values()):
        if isinstance(obj, type) and issubclass(obj, Fmi2Slave) and obj.__name__ in (
                "CartPoleController", "CartPolePlant"):
            package = obj.__module__.rsplit(".", 1)[0]
            slaves[obj.__name__] = (obj, sys.modules[package + ".fmu_support"])
ARGS = {"setup_experiment": (0.0, 1.0, None), "do_step": (0.0, 1e-3),
        "get_integer": ([0],), "get_real": ([0],), "get_boolean": ([0],), "get_string": ([0],),
        "set_integer": ([0], [1]), "set_real": ([0], [1.0]), "set_boolean": ([0], [True]),
        "set_string": ([0], ["x"]), "_set_fmu_state": ({},)}
out = {"pythonfmu_methods": sorted(n for n, v in vars(Fmi2Slave).items()
                                   if callable(v) or isinstance(v, staticmethod))}


def boom(name):
    def method(self, *args):
        raise RuntimeError(f"boom in {name}")
    return method


for name, (cls, support) in slaves.items():
    # A subclass whose every callback raises: each call returns, with the error logged.
    Boom = type("Boom", (cls,), {n: boom(n) for n in support.CALLBACKS})
    slave = Boom(instance_name="guard", resources=None)
    calls = {}
    for n in support.CALLBACKS:
        # in a state that allows the call: the guard's state check lets it through
        call = support.FMI_CALLS[n]
        slave._fmi_state.value = support.MACHINE.index(
            support.MACHINE.allowed_states(call)[0])
        before = len(slave.log_queue)
        result = getattr(slave, n)(*ARGS.get(n, ()))
        errors = [m.msg for m in list(slave.log_queue)[before:] if m.status == Fmi2Status.error]
        calls[n] = [repr(result), errors, call, slave.fmi_state]
    out[name] = {"callbacks": list(support.CALLBACKS), "calls": calls,
                 "unguarded": [n for n in support.CALLBACKS
                               if not hasattr(getattr(cls, n), "__wrapped__")]}
print(json.dumps(out))
"""

# What pythonfmu's Fmi2Slave defines but is no callback an FMU call reaches with the host's
# values: construction and metadata, the log, and the state's bytes (its reader guards
# itself; its writer takes a state _get_fmu_state made).
NOT_CALLBACKS = {"__init__", "_Fmi2Slave__apply_start_value", "register_variable", "to_xml",
                 "log", "_get_log_queue", "_fmu_state_to_bytes", "_fmu_state_from_bytes"}


# What a callback returns when it failed (repr), of the type its caller converts.
NEUTRAL = {"do_step": "False", "_get_fmu_state": "{'invalid': True}", "get_integer": "[0]",
           "get_real": "[0.0]", "get_boolean": "[False]", "get_string": "['']"}


def test_every_callback_of_both_slaves_turns_an_exception_into_a_logged_error(fmus):
    """Issue 11, part 2: one guard around every callback pythonfmu calls (stepping,
    getters, setters, initialization, state): an exception in any returns a neutral value
    with the error logged, never reaching pythonfmu."""
    import json

    p = subprocess.run([sys.executable, "-c", textwrap.dedent(GUARD_SCRIPT), str(fmus[0]),
                        str(fmus[1])], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    for name in ("CartPoleController", "CartPolePlant"):
        slave = got[name]
        # every method pythonfmu calls is guarded
        assert set(slave["callbacks"]) == set(got["pythonfmu_methods"]) - NOT_CALLBACKS
        assert slave["unguarded"] == []
        for call, (result, errors, fmi_call, after) in slave["calls"].items():
            # the FMI call and its values, the exception's text, never its class
            assert len(errors) == 1 and errors[0].startswith(f"{fmi_call}("), (name, errors)
            assert f"failed inside the FMU: boom in {call}; the instance is now in state " \
                "error" in errors[0] and "RuntimeError" not in errors[0], (name, errors)
            assert after == "error"
            assert result == NEUTRAL.get(call, "None"), (name, call, result)
