"""What both slaves share: typed variables with units and limits, a complete
modelDescription, and FMI error reporting.

Bundled into each FMU under that FMU's own package name, so it must import
nothing from the project: the slaves hand it their variables
(``plant.interface``) and the unit table.
"""
from __future__ import annotations

import ctypes
import json
import math
import os
import sys

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status

from . import fmu_metadata
from .fmu_metadata import shared_layout

__all__ = ["Slave", "RealVar", "IntegerVar", "shared_layout", "settle_instantiation", "finite",
           "finite_numbers", "CALLBACKS"]


def _shared_memory(slave, resources, model_identifier: str, n_real: int, n_boolean: int):
    """The arrays of the inputs and outputs: the shim's memory when this FMU runs under
    its shim (``cartpole_shim_attach``, which also takes the slave, whose ``do_step`` the
    shim then calls itself), else private ones (pythonfmu's own binary, e.g.
    win64, serves them through the slave's getters and setters)."""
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
                    attach.restype = ctypes.c_int
                    attach.argtypes = (ctypes.c_size_t, ctypes.c_size_t,
                                       ctypes.POINTER(ctypes.c_void_p),
                                       ctypes.POINTER(ctypes.c_void_p), ctypes.py_object,
                                       ctypes.py_object)
                    # the slave and its log queue, borrowed: pythonfmu holds both
                    if attach(n_real, n_boolean, ctypes.byref(reals), ctypes.byref(booleans),
                              slave, slave.log_queue):
                        return (reals_type.from_address(reals.value),
                                booleans_type.from_address(booleans.value))
            finally:
                _ctypes.dlclose(lib._handle)     # the host's own handle keeps it loaded
    return reals_type(), booleans_type()


def _real_slot(slot: int) -> property:
    def get(self):
        return self._reals[slot]

    def put(self, value):
        self._reals[slot] = value
    return property(get, put)


def _boolean_slot(slot: int) -> property:
    def get(self):
        return self._booleans[slot] != 0

    def put(self, value):
        self._booleans[slot] = 1 if value else 0
    return property(get, put)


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
# each is wrapped by `_guarded`: an exception is logged as an error (the shim turns it
# into fmi2Error) and a neutral value returned.
CALLBACKS = ("setup_experiment", "enter_initialization_mode", "exit_initialization_mode",
             "do_step", "terminate", "get_integer", "get_real", "get_boolean", "get_string",
             "set_integer", "set_real", "set_boolean", "set_string", "_get_fmu_state",
             "_set_fmu_state")


NEUTRAL = {"get_integer": 0, "get_real": 0.0, "get_boolean": False, "get_string": ""}


def _guarded(name, method):
    def failed(self, exc, args):
        try:
            self.log(f"{name}: {type(exc).__name__}: {exc}"[:2000], Fmi2Status.error)
        except BaseException:
            pass
        if name == "do_step":
            return False
        if name in NEUTRAL:              # of the type the getter's caller converts
            return [NEUTRAL[name]] * len(args[0]) if args else []
        if name == "_get_fmu_state":
            return {"invalid": True}
        return None

    if name == "do_step":     # every step: its own signature, no *args tuple (~0.2 us a call)
        def call(self, current_time, step_size):
            try:
                if self._logged:
                    self._release_read_messages()
                return method(self, current_time, step_size)
            except BaseException as exc:     # KeyboardInterrupt too: never into pythonfmu
                return failed(self, exc, ())
    else:
        def call(self, *args):
            try:
                if self._logged:
                    self._release_read_messages()
                return method(self, *args)
            except BaseException as exc:
                return failed(self, exc, args)
    call.__name__, call.__doc__, call.__wrapped__ = method.__name__, method.__doc__, method
    return call


class Slave(Fmi2Slave):
    """Base of the project's slaves.

    Subclasses call :meth:`declare` with their variables of ``plant.interface``;
    the modelDescription then carries units,
    descriptions, limits, UnitDefinitions and a ModelStructure whose outputs
    have no direct feedthrough (they change only in ``doStep``).
    """

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in CALLBACKS:           # what a subclass defines is guarded too
            method = cls.__dict__.get(name)
            if method is not None and not hasattr(method, "__wrapped__"):
                setattr(cls, name, _guarded(name, method))

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._names_cache = {}
        # Parameters the host set (fmi2SetReal/Integer): a preset choice refuses
        # those that disagree with it instead of silently replacing them.
        self.set_by_host = set()
        self._logged = []                # messages queued for pythonfmu, not yet released

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        super().log(msg, status, category, debug)
        self._logged.append(self.log_queue[-1])

    def _release_read_messages(self):
        """Give back the references pythonfmu 0.7.0 keeps of each message it read.

        Its clearLogBuffer takes a new reference to each queued message's
        ``msg``, ``category`` and ``status`` and never releases them, so every
        message text would stay in memory for good (an error per doStep: without
        bound). It empties the queue of what it read, at the end of every call,
        so at the start of the next one the messages no longer queued are read:
        drop the reference it kept of each field. A field held by nothing but
        the message, this list and that reference is the sign of the leak; one
        held less (a pythonfmu that releases them) is left alone.
        """
        read = len(self._logged) - len(self.log_queue)
        if read <= 0:
            return
        for message in self._logged[:read]:
            for field in (message.status, message.category, message.msg):
                # the message's, the loop's, getrefcount's argument, pythonfmu's
                if sys.getrefcount(field) >= 4:
                    ctypes.pythonapi.Py_DecRef(ctypes.py_object(field))
        del self._logged[:read]

    def _add(self, var, value):
        setattr(self, var.local_name, value)
        self.register_variable(var)

    def declare(self, variables, units: dict) -> None:
        """Register ``variables`` (``plant.interface.Variable`` objects, in value-reference order).

        ``units``: the SI exponents of each unit name, for the UnitDefinitions. Each
        variable starts at its start value (an output at 0 or false).
        """
        self._units = units
        self._declared = tuple(variables)        # for the modelDescription (fmu_metadata)
        layout = shared_layout(variables)
        cls = type(self)
        if cls.__dict__.get("_layout") != layout:    # once per class: the inputs and outputs
            for name, slot in layout["slots"].items():
                setattr(cls, name, (_real_slot if layout["types"][name] == "Real"
                                    else _boolean_slot)(slot))
            cls._layout = layout
        self._reals, self._booleans = _shared_memory(
            self, getattr(self, "resources", None), cls.__name__, layout["n_real"],
            layout["n_boolean"])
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
        names, params = names
        for name, value in zip(names, values):
            setattr(self, name, value)
        if params:
            self.set_by_host.update(params)

    def set_integer(self, vrs, values):
        super().set_integer(vrs, values)
        self.set_by_host.update(self.vars[vr].local_name for vr in vrs
                                if self.vars[vr].causality == Fmi2Causality.parameter)

    def shared_slice(self, names) -> slice:
        """The slots of these Real inputs or outputs in ``self._reals``, which must follow
        one another in this order: a step reads or writes them with one slice."""
        slots = [self._layout["slots"][n] for n in names]
        if slots != list(range(slots[0], slots[0] + len(slots))) or any(
                self._layout["types"][n] != "Real" for n in names):
            raise ValueError(f"{names} are not consecutive Real slots of the shared memory")
        return slice(slots[0], slots[-1] + 1)

    def parameter_values(self, names) -> dict:
        """``{name: value}`` of these parameters as they stand."""
        return {name: getattr(self, name) for name in names}

    def publish(self, values: dict) -> None:
        """Write the values that really run into their parameters, so a host reads them back."""
        for name, value in values.items():
            setattr(self, name, value)

    # pythonfmu 0.7.0 turns a Python exception into fmi2Fatal and leaves the
    # GIL state it took unreleased, which later crashes the host process. So
    # the slaves never raise: they log the error and refuse to step.
    error = None

    # What stops an instance: an invalid parameter (fmi2Error, category
    # logStatusError) or a latched fault in the data (fmi2Discard, category
    # logStatusDiscard). The shim turns a logged error into the call's status.
    error_status = Fmi2Status.error

    def fail(self, message: str, status: Fmi2Status = Fmi2Status.error) -> None:
        """Log ``message`` through the FMI logger; every later step is refused with ``status``."""
        self.error = message
        self.error_status = status
        self.log(message, status)

    def step_allowed(self, current_time: float, step_size: float, zero_ok: bool) -> bool:
        """Log and refuse (False) a doStep whose t or h is not finite, or h < 0 (h <= 0 unless
        ``zero_ok``)."""
        if math.isfinite(current_time) and math.isfinite(step_size) and (
                step_size > 0 or (zero_ok and step_size == 0)):
            return True
        self.log(f"doStep(t={current_time!r}, h={step_size!r}) is not allowed: t and h must "
                 f"be finite, h {'>=' if zero_ok else '>'} 0", Fmi2Status.error)
        return False

    def refuse_step(self, current_time: float) -> bool:
        """Log why this instance cannot step; ``do_step`` returns it (False: fmi2Discard)."""
        if self.error is None:       # never initialized (under the shim, it refuses first)
            self.log(f"doStep(t={current_time!r}): this instance is not initialized: call "
                     "fmi2SetupExperiment, fmi2EnterInitializationMode and "
                     "fmi2ExitInitializationMode first", Fmi2Status.error)
            return False
        self.log(f"t={current_time:.9g} s: cannot step: {self.error}", self.error_status)
        return False

    # FMU state: every registered variable plus what the subclass keeps inside.

    def internal_state(self):
        """JSON-able internal state beyond the registered variables (override)."""
        return None

    def restore_internal_state(self, state) -> None:
        """Rebuild the internal state from :meth:`internal_state`'s value (override)."""

    def _get_fmu_state(self):
        return {"fmu": type(self).__name__,
                "vars": {v.local_name: getattr(self, v.local_name) for v in self.vars.values()},
                "error": self.error, "error_status": int(self.error_status),
                "internal": self.internal_state()}

    def _check_state(self, state) -> None:
        """Refuse a state that is not this FMU's: field by field, before anything changes."""
        if not isinstance(state, dict) or set(state) != {"fmu", "vars", "error",
                                                          "error_status", "internal"}:
            raise ValueError("the state is not a state of this FMU (wrong fields)")
        if state["fmu"] != type(self).__name__:
            raise ValueError(f"the state is one of {state['fmu']!r}, not of "
                             f"{type(self).__name__!r}")
        values = state["vars"]
        kinds = {v.local_name: v for v in self.vars.values()}
        if not isinstance(values, dict) or set(values) != set(kinds):
            raise ValueError("the state's variables are not this FMU's")
        for name, value in values.items():
            var = kinds[name]
            ok = (isinstance(value, bool) if isinstance(var, Boolean) else
                  isinstance(value, int) and not isinstance(value, bool)
                  if isinstance(var, Integer) else
                  isinstance(value, (int, float)) and not isinstance(value, bool))
            if not ok:
                raise ValueError(f"the state's {name}={value!r} is not a {type(var).__name__}")
        if not (state["error"] is None or isinstance(state["error"], str)):
            raise ValueError("the state's error is not a message")
        if state["error_status"] not in {int(s) for s in Fmi2Status}:
            raise ValueError(f"the state's error_status={state['error_status']!r} is not an "
                             "FMI status")
        self.check_internal_state(state["internal"])

    def check_internal_state(self, internal) -> None:
        """Raise ValueError unless ``internal`` is what :meth:`internal_state` could have
        returned (override with :meth:`internal_state`)."""
        if internal is not None:
            raise ValueError("the state's internal part is not this FMU's")

    def _set_fmu_state(self, state):
        self._check_state(state)
        before = self._get_fmu_state()
        try:
            self._apply_state(state)
        except BaseException:
            self._apply_state(before)        # all or nothing
            raise

    def _apply_state(self, state):
        for name, value in state["vars"].items():
            setattr(self, name, value)
        self.error = state["error"]
        self.error_status = Fmi2Status(state["error_status"])
        self.restore_internal_state(state["internal"])

    @staticmethod
    def _fmu_state_from_bytes(state: bytes):
        # Garbage bytes: a value _set_fmu_state refuses (and logs), never an exception here,
        # where no instance could log it.
        try:
            return json.loads(bytes(state).decode("utf-8"))
        except BaseException:
            return None

    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        # build.py writes a GUID hashed from everything bundled, and the project's version.
        package = sys.modules.get(__package__ or "")
        fmu_metadata.complete(root, self._declared, self._units,
                              guid=getattr(package, "GUID", None),
                              version=getattr(package, "VERSION", None))
        return root


for _name in CALLBACKS:                  # Slave's own and those it inherits from pythonfmu
    setattr(Slave, _name, _guarded(_name, getattr(Slave, _name)))


def finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def finite_numbers(values) -> bool:
    """True when ``values`` is a list of finite numbers (no bool): a restored state's."""
    return isinstance(values, list) and all(
        finite(v) and not isinstance(v, bool) for v in values)
