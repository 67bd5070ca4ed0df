"""The FMI 2.0 adapter of both slaves (pythonfmu 0.7.0): typed variables with units and
limits, a complete modelDescription, FMI error reporting, and pythonfmu's workarounds.
The exporter-neutral half (the guard, parameters, the FMU state) is ``fmu_core``.

Bundled into each FMU under that FMU's own package name, so it must import
nothing from the project: the slaves hand it their variables
(``plant.interface``) and the unit table.
"""
from __future__ import annotations

import ctypes
import os
import sys

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from . import fmu_core as core
from . import fmu_metadata
from .fmi_states import FMI2_COSIMULATION, TIME_TOLERANCE, communication_point_tolerance
from .fmu_core import finite, finite_numbers
from .fmu_metadata import shared_layout

__all__ = ["Slave", "RealVar", "IntegerVar", "shared_layout", "settle_instantiation", "finite",
           "finite_numbers", "CALLBACKS", "Status", "Fmi2Status", "DefaultExperiment",
           "MACHINE", "FMI_CALLS", "TIME_TOLERANCE", "communication_point_tolerance"]

Status = Fmi2Status

# The state machine every slave follows (fmu_src/fmi_states.py); the shim checks the same
# table, compiled in, and reads the state the slave keeps in the memory they share.
MACHINE = FMI2_COSIMULATION
_STATE = {name: i for i, name in enumerate(MACHINE.states)}
INSTANTIATED, INITIALIZATION_MODE = _STATE["instantiated"], _STATE["initializationMode"]
STEP_COMPLETE, STEP_FAILED = _STATE["stepComplete"], _STATE["stepFailed"]
TERMINATED, ERROR = _STATE["terminated"], _STATE["error"]



def _shared_memory(slave, resources, model_identifier: str, n_real: int, n_boolean: int):
    """The arrays of the inputs and outputs and the int of the instance's FMI state: the
    shim's memory when this FMU runs under its shim (``cartpole_shim_attach``, which also
    takes the slave, whose ``do_step`` the shim then calls itself), else private ones
    (pythonfmu's own binary, e.g. win64, serves them through the slave's getters and
    setters)."""
    reals_type, booleans_type = ctypes.c_double * n_real, ctypes.c_int * n_boolean
    binary = None if not resources else os.path.join(
        os.path.dirname(os.path.abspath(resources)), "binaries", "linux64",
        model_identifier + ".so")
    if binary and sys.platform.startswith("linux") and hasattr(os, "RTLD_NOLOAD"):
        import _ctypes

        try:      # the shim the host loaded, never a fresh copy of it
            lib = ctypes.CDLL(os.path.realpath(binary), mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        except OSError:
            lib = None
        if lib is not None:
            try:
                attach = getattr(lib, "cartpole_shim_attach", None)
                if attach is not None:
                    reals, booleans = ctypes.c_void_p(), ctypes.c_void_p()
                    state = ctypes.c_void_p()
                    attach.restype = ctypes.c_int
                    attach.argtypes = (ctypes.c_size_t, ctypes.c_size_t,
                                       ctypes.POINTER(ctypes.c_void_p),
                                       ctypes.POINTER(ctypes.c_void_p),
                                       ctypes.POINTER(ctypes.c_void_p), ctypes.py_object,
                                       ctypes.py_object)
                    # the slave and its log queue, borrowed: pythonfmu holds both
                    if attach(n_real, n_boolean, ctypes.byref(reals), ctypes.byref(booleans),
                              ctypes.byref(state), slave, slave.log_queue):
                        return (reals_type.from_address(reals.value),
                                booleans_type.from_address(booleans.value),
                                ctypes.c_int.from_address(state.value))
            finally:
                _ctypes.dlclose(lib._handle)     # the host's own handle keeps it loaded
    return reals_type(), booleans_type(), ctypes.c_int()


class _Named:
    """An item of :class:`_ClassPointer`'s ``__mro__``: its repr is a fixed string."""

    __slots__ = ("text",)

    def __init__(self, text):
        self.text = text

    def __repr__(self):
        return self.text


class _ClassPointerType(type):
    __mro__ = property(lambda cls: _CLASS_POINTER_MRO)


class _ClassPointer(metaclass=_ClassPointerType):
    """Points findClass at the slave class, at the least cost (settle_instantiation)."""


# findClass takes the class whose __mro__ names Fmi2Slave after its first item.
_CLASS_POINTER_MRO = (_Named(""), _Named("<class 'pythonfmu.Fmi2Slave'>"))


def settle_instantiation(entry_globals: dict, entry_locals: dict, slave_class: str) -> None:
    """Undo what pythonfmu 0.7.0's ``fmi2Instantiate`` leaves behind, every time.

    To find the slave class, its findClass runs the FMU's entry module again, in
    the module's own globals with fresh locals, takes the name of the class in
    those locals with ``Fmi2Slave`` deepest in its ``__mro__``, and returns the
    module's attribute of that name. On the way it keeps a list of each class's
    ``__mro__`` and two strings per item, and releases a reference to the module dict it
    only borrowed; it also inserts the resources folder at ``sys.path[0]`` again.

    The entry module calls this. On its import (its locals are its globals)
    there is nothing to do. On each re-run it gives the dict its reference back,
    takes the folder out of ``sys.path`` (everything is imported by then), and
    leaves in the locals only :class:`_ClassPointer` under the slave class's
    name: its ``__mro__`` is two items whose names are fixed strings, so what
    findClass keeps is a few hundred bytes per instantiation, not a class. The
    folder's string, which pythonfmu never releases either, is released.
    """
    if entry_locals is entry_globals:
        return
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(entry_globals))
    here = os.path.dirname(os.path.abspath(entry_globals["__file__"]))
    if sys.path and os.path.abspath(sys.path[0]) == here:
        folder = sys.path[0]
        # sys.path's, `folder`'s, getrefcount's argument, and the one pythonfmu never released
        if sys.getrefcount(folder) == 4:
            ctypes.pythonapi.Py_DecRef(ctypes.py_object(folder))
        del sys.path[0]
    entry_locals.clear()
    entry_locals[slave_class] = _ClassPointer


def _limits(attrib, unit, lo, hi):
    if unit is not None:
        attrib["unit"] = unit
    if lo is not None:
        attrib["min"] = repr(float(lo)) if not isinstance(lo, int) else str(lo)
    if hi is not None:
        attrib["max"] = repr(float(hi)) if not isinstance(hi, int) else str(hi)


class RealVar(Real):
    """A Real with a unit and optional min/max in the modelDescription."""

    def __init__(self, name, unit=None, lo=None, hi=None, **kwargs):
        super().__init__(name, **kwargs)
        self.unit, self.lo, self.hi = unit, lo, hi

    def to_xml(self):
        node = super().to_xml()
        attrib = node.find("Real").attrib
        if self.start is not None:
            attrib["start"] = repr(float(self.start))   # shortest exact form: 9.8, not 9.800000000000001
        _limits(attrib, self.unit, self.lo, self.hi)
        return node


class IntegerVar(Integer):
    """An Integer with optional min/max in the modelDescription."""

    def __init__(self, name, lo=None, hi=None, **kwargs):
        super().__init__(name, **kwargs)
        self.lo, self.hi = lo, hi

    def to_xml(self):
        node = super().to_xml()
        _limits(node.find("Integer").attrib, None, self.lo, self.hi)
        return node


# Every method pythonfmu calls on a slave. An exception in any of them becomes fmi2Fatal
# and leaves pythonfmu's GIL state broken (the host segfaults a call or two later), so
# each is wrapped by `fmu_core.guarded`: an exception is logged as an error (the shim turns
# it into fmi2Error) and a neutral value returned.
CALLBACKS = ("setup_experiment", "enter_initialization_mode", "exit_initialization_mode",
             "do_step", "terminate", "get_integer", "get_real", "get_boolean", "get_string",
             "set_integer", "set_real", "set_boolean", "set_string", "_get_fmu_state",
             "_set_fmu_state")

# The FMI call each callback serves: `_guarded` checks it against MACHINE before it runs.
FMI_CALLS = {
    "setup_experiment": "fmi2SetupExperiment",
    "enter_initialization_mode": "fmi2EnterInitializationMode",
    "exit_initialization_mode": "fmi2ExitInitializationMode", "do_step": "fmi2DoStep",
    "terminate": "fmi2Terminate", "get_integer": "fmi2GetInteger", "get_real": "fmi2GetReal",
    "get_boolean": "fmi2GetBoolean", "get_string": "fmi2GetString",
    "set_integer": "fmi2SetInteger", "set_real": "fmi2SetReal",
    "set_boolean": "fmi2SetBoolean", "set_string": "fmi2SetString",
    "_get_fmu_state": "fmi2GetFMUstate", "_set_fmu_state": "fmi2SetFMUstate"}

NEUTRAL = {"get_integer": 0, "get_real": 0.0, "get_boolean": False, "get_string": ""}


def _checked(name, method):
    """``method`` behind :data:`MACHINE` (inside the guard of ``fmu_core``, which catches
    what it raises): refused (an error logged, the neutral value returned) in a state the
    table does not allow; after a call that succeeded, the table's next state (error after
    an initialization that failed). ``do_step`` also refuses a step that does not begin
    where the last one ended, and a discarded step leaves the slave in stepFailed."""
    call_name = FMI_CALLS[name]
    mask = MACHINE.mask(call_name)
    after = MACHINE.after.get(call_name)
    after = None if after is None else _STATE[after]

    if name == "do_step":     # every step: its own signature, no *args tuple
        def call(self, current_time, step_size):
            state = self._fmi_state
            if state.value != STEP_COMPLETE:
                self.refuse_call(call_name)
                return False
            if current_time != self._next_time and not self.on_time(current_time,
                                                                     step_size):
                return False
            self._discarded = False
            if method(self, current_time, step_size):
                self._next_time = current_time + step_size
                return True
            if self._discarded:          # FMI 2.0: a discarded step fails the slave
                state.value = STEP_FAILED
            return False
    else:
        def call(self, *args):
            # a get of nothing is pythonfmu's own way to hand over the messages
            if not (mask >> self._fmi_state.value) & 1 and not (
                    name in NEUTRAL and args and not args[0]):
                self.refuse_call(call_name)
                return core.neutral_result(self, name, args, NEUTRAL)
            result = method(self, *args)
            if after is not None:
                self._fmi_state.value = ERROR if (
                    after == STEP_COMPLETE and self.error is not None) else after
            return result
    call.__name__, call.__doc__, call.checked = method.__name__, method.__doc__, True
    return call


def _check_class(cls, names) -> None:
    core.check_class(cls, names, _checked)


class Slave(core.Core, Fmi2Slave):
    """Base of the project's slaves.

    Subclasses call :meth:`declare` with their variables of ``plant.interface``;
    the modelDescription then carries units,
    descriptions, limits, UnitDefinitions and a ModelStructure whose outputs
    have no direct feedthrough (they change only in ``doStep``).
    """

    Status = Fmi2Status
    error_status = Fmi2Status.error
    FMI = "fmi2"
    INITIALIZE = "fmi2SetupExperiment, fmi2EnterInitializationMode and fmi2ExitInitializationMode"
    FMI_CALLS = FMI_CALLS
    FAILED = ("the instance is now in state error: call fmi2Reset, or fmi2SetFMUstate with a "
              "state taken before")
    SET_STATE_CALL = "SetFMUstate"
    SETUP_CALL = "fmi2SetupExperiment"
    RESTORABLE = MACHINE.allowed_states("fmi2GetFMUstate")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # what a subclass defines is checked and guarded too (the guard outside)
        _check_class(cls, [n for n in CALLBACKS if n in cls.__dict__])
        core.guard_class(cls, [n for n in CALLBACKS if n in cls.__dict__], NEUTRAL)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._names_cache = {}
        self.set_by_host = set()         # the parameters the host set (fmi2SetReal/Integer)
        self._logged = []                # messages queued for pythonfmu, not yet released
        # The instance's state in MACHINE (declare moves it into the shim's memory), the
        # experiment's start and where the next doStep must begin.
        self._fmi_state = ctypes.c_int(INSTANTIATED)
        self.start_time = self._next_time = 0.0
        self._discarded = False          # the running doStep logged a discard

    def before_call(self):
        if self._logged:
            self._release_read_messages()

    # pythonfmu 0.7.0's clearLogBuffer keeps a reference to each of these of every message
    LEAKED_FIELDS = ("status", "category", "msg")

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        super().log(msg, status, category, debug)
        self._logged.append(self.log_queue[-1])
        if status == Fmi2Status.discard:
            self._discarded = True

    @property
    def fmi_state(self) -> str:
        """The instance's state in :data:`MACHINE`, by name."""
        return MACHINE.states[self._fmi_state.value]

    def refuse_call(self, call: str) -> None:
        """Log ``call`` refused in the current state (:meth:`StateMachine.refusal`)."""
        self.log(MACHINE.refusal(call, self.fmi_state), Fmi2Status.error)

    def enter_error_state(self) -> None:
        self._fmi_state.value = ERROR

    def restore_fmi_state(self, state: str) -> None:
        self._fmi_state.value = _STATE[state]

    def _add(self, var, value):
        setattr(self, var.local_name, value)
        self.register_variable(var)

    def declare(self, variables, units: dict) -> None:
        """Register ``variables`` (``plant.interface.Variable`` objects, in value-reference order).

        ``units``: the SI exponents of each unit name, for the UnitDefinitions. Each
        variable starts at its start value (an output at 0 or false).
        """
        layout = self.declare_core(variables, units)
        cls = type(self)
        self._reals, self._booleans, self._fmi_state = _shared_memory(
            self, getattr(self, "resources", None), cls.__name__, layout["n_real"],
            layout["n_boolean"])
        self._fmi_state.value = INSTANTIATED
        for var in variables:
            kwargs = dict(causality=getattr(Fmi2Causality, var.causality),
                          variability=getattr(Fmi2Variability, var.variability),
                          description=var.description)
            if var.type == "Boolean":
                self._add(Boolean(var.name, **kwargs), False)
            elif var.type == "Integer":
                self._add(IntegerVar(var.name, lo=var.min, hi=var.max, start=var.start,
                                     **kwargs), var.start)
            else:
                start = None if var.start is None else float(var.start)
                self._add(RealVar(var.name, unit=var.unit, lo=var.min, hi=var.max, start=start,
                                  **kwargs), 0.0 if start is None else start)

    # Fast paths for the per-step calls: pythonfmu's own get_real/set_real run an
    # isinstance check and a lambda per variable (~0.3 us each). The names of a
    # value-reference list are looked up once; every variable here is a plain
    # attribute (no custom getter or setter).
    def _real_names(self, vrs):
        key = tuple(vrs)
        names = self._names_cache.get(key)
        if names is None:
            if not all(isinstance(self.vars.get(vr), Real) for vr in key):
                return None                      # pythonfmu's path names the bad reference
            names = tuple(self.vars[vr].local_name for vr in key)
            params = tuple(self.vars[vr].local_name for vr in key
                           if self.vars[vr].causality == Fmi2Causality.parameter)
            names = self._names_cache[key] = (names, params)
        return names

    def get_real(self, vrs):
        names = self._real_names(vrs)
        if names is None:
            return super().get_real(vrs)
        return [getattr(self, name) for name in names[0]]

    def set_real(self, vrs, values):
        names = self._real_names(vrs)
        if names is None:
            return super().set_real(vrs, values)
        if not self.accept_reals("fmi2SetReal", vrs, values):
            return None
        names, params = names
        for name, value in zip(names, values):
            setattr(self, name, value)
        if params:
            self.set_by_host.update(params)

    def set_integer(self, vrs, values):
        super().set_integer(vrs, values)
        self.set_by_host.update(self.vars[vr].local_name for vr in vrs
                                if self.vars[vr].causality == Fmi2Causality.parameter)

    def to_xml(self, model_options=dict()):
        # pythonfmu reads each start value through the getters, which MACHINE allows from
        # initializationMode on: read them as a host there would (nothing else runs).
        state = self._fmi_state.value
        self._fmi_state.value = INITIALIZATION_MODE
        try:
            root = super().to_xml(model_options)
        finally:
            self._fmi_state.value = state
        # build.py writes a GUID hashed from everything bundled, the project's version and
        # what the modelDescription says about the FMU (ABOUT: copyright, licence, tool, time).
        package = sys.modules.get(__package__ or "")
        fmu_metadata.complete(root, self._declared, self._units,
                              guid=getattr(package, "GUID", None),
                              version=getattr(package, "VERSION", None),
                              about=getattr(package, "ABOUT", None))
        return root


_check_class(Slave, CALLBACKS)                 # Slave's own and those of pythonfmu
core.guard_class(Slave, CALLBACKS, NEUTRAL)
