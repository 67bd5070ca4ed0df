"""The FMI 3.0 adapter of the controller slave (pythonfmu3 0.3.4).

build.py bundles it as the FMI 3 FMU's ``fmu_support``, beside ``fmu_core`` (the
guard, parameters, the FMU state: the same code as in the FMI 2 FMU) and the same
slave module as the FMI 2 FMU's, so the law runs through the same lines. What is
pythonfmu3's lives here: its variable classes, its status and step result, its
call names, the modelDescription (written by ``fmu_metadata.fmi3_model_description``
from the same ``plant.interface`` variables as the FMI 2 one) and the rules on
which variable a host may set when (pythonfmu3 checks none).

pythonfmu3 turns a Python exception into fmi3Fatal, as pythonfmu does into
fmi2Fatal: every method it calls is guarded (:data:`CALLBACKS`).
"""
from __future__ import annotations

import ctypes
import json
import sys

from pythonfmu3 import (Boolean, Float64, Fmi3Causality, Fmi3Slave, Fmi3Status, Fmi3StepResult,
                        Fmi3Variability, Int32)
from pythonfmu3.default_experiment import DefaultExperiment

from . import fmi3_states as states
from . import fmu_core as core
from . import fmu_metadata
from .fmu_core import finite, finite_numbers

__all__ = ["Slave", "Status", "DefaultExperiment", "CALLBACKS", "finite", "finite_numbers"]

Status = Fmi3Status

# Every method pythonfmu3 0.3.4 calls on a slave instance (its PySlaveInstance.cpp).
CALLBACKS = ("setup_experiment", "enter_initialization_mode", "exit_initialization_mode",
             "do_step", "terminate", "get_int32", "get_int64", "get_uint64", "get_float64",
             "get_boolean", "get_string", "set_int32", "set_int64", "set_uint64", "set_float64",
             "set_boolean", "set_string", "_get_fmu_state", "_set_fmu_state",
             "get_number_of_event_indicators", "get_number_of_continuous_states",
             "get_continuous_states", "set_continuous_states",
             "get_continuous_state_derivatives", "get_event_indicators",
             "get_nominals_of_continuous_states", "set_time", "update_discrete_states")

NEUTRAL = {"get_int32": 0, "get_int64": 0, "get_uint64": ctypes.c_uint64(0), "get_float64": 0.0,
           "get_boolean": False, "get_string": "", "get_number_of_event_indicators": 0,
           "get_number_of_continuous_states": 0, "get_continuous_states": [],
           "get_continuous_state_derivatives": [], "get_event_indicators": [],
           "get_nominals_of_continuous_states": []}

# Each Python method pythonfmu3 calls, and the FMI call it serves (its name in the table).
_CALLS = {"enter_initialization_mode": "fmi3EnterInitializationMode",
          "exit_initialization_mode": "fmi3ExitInitializationMode", "terminate": "fmi3Terminate",
          "do_step": "fmi3DoStep", "_get_fmu_state": "fmi3GetFMUState",
          "_set_fmu_state": "fmi3SetFMUState", "set_time": "fmi3SetTime",
          "update_discrete_states": "fmi3UpdateDiscreteStates",
          "get_number_of_event_indicators": "fmi3GetNumberOfEventIndicators",
          "get_number_of_continuous_states": "fmi3GetNumberOfContinuousStates",
          "get_continuous_states": "fmi3GetContinuousStates",
          "set_continuous_states": "fmi3SetContinuousStates",
          "get_continuous_state_derivatives": "fmi3GetContinuousStateDerivatives",
          "get_event_indicators": "fmi3GetEventIndicators",
          "get_nominals_of_continuous_states": "fmi3GetNominalsOfContinuousStates",
          **{f"{a}_{t.lower()}": f"fmi3{a.capitalize()}{t}" for a in ("get", "set")
             for t in ("Int32", "Int64", "UInt64", "Float64", "Boolean", "String")}}
_TYPES = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}
_STEP_OK = Fmi3StepResult()


def _checked(name, method):
    """``method`` behind the state machine of ``fmi3_states``: refused (an error logged,
    :func:`fmu_core.neutral_result` returned) in a state the table does not allow; after a
    call that logged no error, the table's next state. ``do_step`` first takes its start
    time from the first step (pythonfmu3 never passes fmi3EnterInitializationMode's
    startTime on, and the standard's first step starts there) and hands pythonfmu3 a step
    result: a bool costs it two failed attribute lookups (exceptions) a step."""
    call = _CALLS[name]
    allowed, moves = states.ALLOWED[call], states.TRANSITIONS.get(call, {})
    if name == "do_step":
        def run(self, current_time, step_size):
            if self._state not in allowed:
                return self._refuse_call(call, name, ())
            if self._start_pending:
                self._start_pending = False
                self.setup_experiment(current_time, None, None)
            # FMI 3.0 too: a step begins where the last one ended
            if current_time != self._next_time and not self.on_time(current_time,
                                                                     step_size):
                return Fmi3StepResult(status=max(self._worst, Fmi3Status.error))
            if method(self, current_time, step_size) is True:
                self.time = self._next_time = current_time + step_size
                return _STEP_OK
            return Fmi3StepResult(status=max(self._worst, Fmi3Status.discard))
    else:
        def run(self, *args):
            if self._state not in allowed:
                return self._refuse_call(call, name, args)
            result = method(self, *args)
            after = moves.get(self._state)
            if after is not None and self._worst < Fmi3Status.error:
                self._state = after
            return result
    run.__name__, run.__doc__, run.checked = method.__name__, method.__doc__, True
    return run


def _check_class(cls, names) -> None:
    core.check_class(cls, names, _checked)


class Slave(core.Core, Fmi3Slave):
    """Base of the project's FMI 3 slaves: :meth:`declare` their ``plant.interface``
    variables; the modelDescription is ``fmu_metadata``'s."""

    Status = Fmi3Status
    error_status = Fmi3Status.error
    FMI = "fmi3"
    INITIALIZE = "fmi3EnterInitializationMode and fmi3ExitInitializationMode"
    FMI_CALLS = {**_CALLS, "setup_experiment": "fmi3EnterInitializationMode"}
    FAILED = ("the instance can no longer be trusted: call fmi3Reset, or fmi3SetFMUState with "
              "a state taken before")
    SET_STATE_CALL = "SetFMUState"
    SETUP_CALL = "fmi3EnterInitializationMode"
    RESTORABLE = states.allowed_in("fmi3GetFMUState")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # what a subclass defines is checked and guarded too (the guard outside)
        _check_class(cls, [n for n in _CALLS if n in cls.__dict__])
        core.guard_class(cls, [n for n in CALLBACKS if n in cls.__dict__], NEUTRAL)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        # pythonfmu3 sets these to None on the instance: the slave class's own hold
        for name in ("author", "description", "default_experiment"):
            setattr(self, name, getattr(type(self), name, None))
        self._state = "Instantiated"     # of fmi3_states.STATES; fmi3Reset makes a new slave
        self._start_pending = True
        self._names_cache = {}
        self._logged = []                # messages queued for pythonfmu3, not yet released
        # pythonfmu3 puts the resources folder first on sys.path at every instantiation,
        # a string it never releases: once is enough (everything is imported by then).
        here = kwargs.get("resources")
        if here and sys.path[:1] == [here] and sys.path.count(here) > 1:
            folder = sys.path[0]
            # sys.path's, `folder`'s, getrefcount's argument, and the one pythonfmu3 kept
            if sys.getrefcount(folder) == 4:
                ctypes.pythonapi.Py_DecRef(ctypes.py_object(folder))
            del sys.path[0]

    @property
    def fmi_state(self) -> str:
        """The instance's state in ``fmi3_states.STATES``."""
        return self._state

    def restore_fmi_state(self, state: str) -> None:
        self._state = state

    def step_refused(self):
        return Fmi3StepResult(status=self.Status.error)

    def _refuse_call(self, call: str, name: str, args):
        self.log(states.refusal(call, self._state), Fmi3Status.error)
        return core.neutral_result(self, name, args, NEUTRAL)

    _worst = Fmi3Status.ok       # the worst status logged in the current call
    LEAKED_FIELDS = ("debug", "status", "category", "msg")     # see fmu_core

    def before_call(self):
        self._worst = Fmi3Status.ok
        if self._logged:
            self._release_read_messages()

    def log(self, msg, status=Fmi3Status.ok, category=None, debug=False):
        super().log(msg, status, category, debug)
        self._logged.append(self.log_queue[-1])
        if status > self._worst:
            self._worst = status

    def declare(self, variables, units: dict) -> None:
        """Register ``variables`` (``plant.interface.Variable`` objects, in value-reference
        order), each at its start value (an output at 0 or false)."""
        layout = self.declare_core(variables, units)
        # private arrays: pythonfmu3's binary serves every get and set through Python
        self._reals = [0.0] * layout["n_real"]
        self._booleans = [0] * layout["n_boolean"]
        kinds = {"Real": Float64, "Integer": Int32, "Boolean": Boolean}
        for var in variables:
            start = var.start
            if var.type == "Real":
                start = 0.0 if start is None else float(start)
            elif var.type == "Boolean":
                start = bool(start)
            setattr(self, var.name, start)
            self.register_variable(kinds[var.type](
                var.name, causality=getattr(Fmi3Causality, var.causality),
                variability=getattr(Fmi3Variability, var.variability),
                description=var.description))
        # FMI 3.0 wants exactly one independent variable: time, after the interface's
        # variables (their value references are the FMI 2 FMU's).
        self.time = 0.0
        self._types["time"] = "Real"
        self.register_variable(Float64(fmu_metadata.FMI3_TIME[0],
                                       causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous,
                                       description=fmu_metadata.FMI3_TIME[2]))

    def _refused(self, call: str, vrs, setting: bool) -> bool:
        """Log and refuse (True) a get or set of an unknown value reference, one of another
        type, or a set of a variable the host may not set now; nothing is read or written."""
        kind = call[len("fmi3Get"):]
        for vr in vrs:
            var = self.vars.get(vr)
            if var is None:
                message = (f"value reference {vr} is unknown: this FMU's are 0 to "
                           f"{len(self.vars) - 1}")
            elif _TYPES[self._types[var.name]] != kind:
                message = (f"{var.name} (value reference {vr}) is a "
                           f"{_TYPES[self._types[var.name]]} variable: use "
                           f"fmi3{call[4:7]}{_TYPES[self._types[var.name]]}")
            elif setting and var.causality not in (Fmi3Causality.input,
                                                    Fmi3Causality.parameter):
                message = (f"{var.name} (value reference {vr}) is an {var.causality.name}: a "
                           "host may set only inputs and parameters (FMI 3.0)")
            elif setting and var.variability == Fmi3Variability.fixed and \
                    self._state not in ("Instantiated", "InitializationMode"):
                message = (f"{var.name} (value reference {vr}) is a fixed parameter: a host "
                           "may set it only before fmi3ExitInitializationMode (this instance "
                           f"is in {self._state}; fmi3Reset to choose another)")
            else:
                continue
            self.log(f"{call}: {message}", self.Status.error)
            return True
        return False

    # Fast paths for the per-step calls: pythonfmu3's own getters and setters run an
    # isinstance check, a size and a lambda per variable. The checks of a value-reference
    # list (and, for a set, the state) are made once; every variable here is a plain
    # attribute or a slot property.
    def _names(self, call: str, vrs, setting: bool):
        """``(names, parameters)`` of ``vrs``, or None when refused (and logged)."""
        key = (call, tuple(vrs), self._state if setting else None)
        names = self._names_cache.get(key)
        if names is None:
            if self._refused(call, vrs, setting):
                return None
            names = self._names_cache[key] = (
                tuple(self.vars[vr].local_name for vr in key[1]),
                tuple(self.vars[vr].local_name for vr in key[1]
                      if self.vars[vr].causality == Fmi3Causality.parameter))
        return names

    def _set(self, call, vrs, values):
        names = self._names(call, vrs, True)
        if names is None or (call == "fmi3SetFloat64"
                             and not self.accept_reals(call, vrs, values)):
            return
        names, params = names
        for name, value in zip(names, values):
            setattr(self, name, value)
        if params:
            self.set_by_host.update(params)

    def _get(self, call, vrs, neutral):
        names = self._names(call, vrs, False)
        if names is None:
            return [neutral] * len(vrs)
        return [getattr(self, name) for name in names[0]]

    def set_float64(self, vrs, values):
        self._set("fmi3SetFloat64", vrs, values)

    def set_int32(self, vrs, values):
        self._set("fmi3SetInt32", vrs, values)

    def set_boolean(self, vrs, values):
        self._set("fmi3SetBoolean", vrs, values)

    def get_float64(self, vrs):
        return self._get("fmi3GetFloat64", vrs, 0.0)

    def get_int32(self, vrs):
        return self._get("fmi3GetInt32", vrs, 0)

    def get_boolean(self, vrs):
        return self._get("fmi3GetBoolean", vrs, False)

    def _set_fmu_state(self, state):
        if core.Core._set_fmu_state(self, state):
            self._start_pending = False    # the state's start time holds

    @staticmethod
    def _fmu_state_to_bytes(state) -> bytes:
        # Called on the class, where no instance could log: never an exception.
        try:
            return json.dumps(state).encode("utf-8")
        except BaseException:
            return b'{"invalid": true}'

    def to_xml(self, model_options=dict()):
        package = sys.modules.get(__package__ or "")
        experiment = self.default_experiment
        return fmu_metadata.fmi3_model_description(
            self._declared, self._units, model_name=type(self).__name__,
            description=self.description, author=self.author,
            token=getattr(package, "GUID", None) or str(self.guid),
            version=getattr(package, "VERSION", None),
            experiment=None if experiment is None else (
                experiment.start_time, experiment.stop_time, experiment.step_size),
            log_categories=self.log_categories)


_check_class(Slave, _CALLS)                    # Slave's own and those of pythonfmu3
core.guard_class(Slave, CALLBACKS, NEUTRAL)
