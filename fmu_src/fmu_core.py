"""What the project's slaves share whatever exports them: the guard, error reporting,
the shared inputs and outputs, parameters and the FMU state.

The exporter adapters (``fmu_support``: pythonfmu, FMI 2.0; ``fmu_support3``:
pythonfmu3, FMI 3.0) derive their ``Slave`` from :class:`Core` and their exporter's
slave class. Bundled into each FMU beside its adapter, ``fmu_metadata`` and ``fmi_states``; it imports
nothing else of the project and nothing of either exporter: an adapter gives it its status enum
(:attr:`Core.Status`, FMI 2's and FMI 3's have the same names and values) and the
names of its FMI calls.
"""
from __future__ import annotations

import ctypes
import json
import math
import sys

from .fmi_states import communication_point_tolerance

from .fmu_metadata import shared_layout

__all__ = ["Core", "guarded", "guard_class", "check_class", "neutral_result", "finite",
           "finite_numbers"]


def guarded(name, method, neutral):
    """``method`` wrapped so that no exception leaves it.

    Every method an exporter calls on a slave is wrapped: pythonfmu turns an exception
    into fmi2Fatal and leaves its GIL state broken (the host segfaults a call or two
    later), pythonfmu3 into fmi3Fatal. An exception (KeyboardInterrupt too) is logged
    as an error (the shim turns it into the call's error status) and
    :func:`neutral_result` returned (:meth:`Core.call_failed`: the FMI call, its values and
    the exception's text, never its class). Before the call, the adapter's
    :meth:`Core.before_call` runs.
    """
    def failed(self, exc, args):
        try:
            self.call_failed(name, exc, args)
        except BaseException:
            pass
        return neutral_result(self, name, args, neutral)

    if name == "do_step":     # every step: its own signature, no *args tuple (~0.2 us a call)
        def call(self, current_time, step_size):
            try:
                self.before_call()
                return method(self, current_time, step_size)
            except BaseException as exc:     # KeyboardInterrupt too: never into the exporter
                return failed(self, exc, (current_time, step_size))
    else:
        def call(self, *args):
            try:
                self.before_call()
                return method(self, *args)
            except BaseException as exc:
                return failed(self, exc, args)
    call.__name__, call.__doc__, call.__wrapped__ = method.__name__, method.__doc__, method
    return call


def neutral_result(slave, name, args, neutral):
    """What the exporter's call ``name`` with ``args`` gets when the slave refused it or
    failed: :meth:`Core.step_refused` for ``do_step``, ``neutral[name]`` for a getter (one
    per value reference asked, of the type its caller converts; a count or a list asked
    without any), ``{"invalid": True}`` for the state getter, else None."""
    if name == "do_step":
        try:
            return slave.step_refused()
        except BaseException:
            return False
    if name in neutral:
        return [neutral[name]] * len(args[0]) if args else neutral[name]
    if name == "_get_fmu_state":
        return {"invalid": True}
    return None


def guard_class(cls, callbacks, neutral) -> None:
    """Guard each of ``callbacks`` that ``cls`` defines or inherits and is not guarded yet."""
    for name in callbacks:
        method = getattr(cls, name, None)
        if method is not None and not hasattr(method, "__wrapped__"):
            setattr(cls, name, guarded(name, method, neutral))


def check_class(cls, names, checked) -> None:
    """Put each of ``names`` that ``cls`` defines or inherits behind ``checked(name,
    method)`` (an adapter's state-machine check, marked ``checked``), unless it is already;
    the guard (:func:`guard_class`) then goes around it."""
    for name in names:
        method = getattr(cls, name, None)
        if method is not None and not getattr(method, "checked", False):
            setattr(cls, name, checked(name, method))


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


class Core:
    """The exporter-neutral half of a slave (a mixin before the exporter's slave class).

    An adapter sets :attr:`Status` (its exporter's status enum), :attr:`FMI` (the
    prefix of its calls' names, ``"fmi2"`` or ``"fmi3"``), :attr:`INITIALIZE` (the
    calls that initialize an instance, for the messages) and calls
    :meth:`declare_core` from its ``declare``.
    """

    Status = None
    FMI = "fmi"
    INITIALIZE = ""

    # The exporters turn a Python exception into a fatal status, so the slaves never
    # raise: they log the error and refuse to step.
    error = None

    # What stops an instance: an invalid parameter (error, category logStatusError) or a
    # latched fault in the data (discard, category logStatusDiscard).
    error_status = None

    # The exporter's method -> the FMI call it serves, for the messages (the adapter's).
    FMI_CALLS = {}
    # What a failed call leaves the instance in and how a host recovers (the adapter's).
    FAILED = "the instance can no longer be trusted"
    SET_STATE_CALL = "SetFMUstate"

    # The experiment's start and where the next doStep must begin (setup_experiment and
    # each successful step set them; the FMU state carries them).
    start_time = 0.0
    _next_time = 0.0

    def before_call(self) -> None:
        """Run by the guard before every call from the exporter (override)."""

    def call_failed(self, name: str, exc: BaseException, args) -> None:
        """The last resort of the guard: an exception no check foresaw in the method
        ``name``. Logged with the FMI call and the values it had, the exception's text, never
        its class; the adapter's :meth:`enter_error_state` then runs."""
        text = str(exc).strip() or "an internal error"
        shown = ", ".join(repr(a)[:200] for a in args)
        self.log(f"{self.FMI_CALLS.get(name, name)}({shown}) failed inside the FMU: {text}; "
                 f"{self.FAILED}"[:2000], self.Status.error)
        self.enter_error_state()

    def enter_error_state(self) -> None:
        """Put the instance in its standard's error state after :meth:`call_failed`
        (override)."""

    @property
    def fmi_state(self) -> str:
        """The instance's state in its standard's state machine, by name (override)."""
        raise NotImplementedError

    def restore_fmi_state(self, state: str) -> None:
        """Put the instance in ``state`` (a name of its state machine), as a restored FMU
        state says (override)."""
        raise NotImplementedError

    # The states an FMU state may have been taken in (the adapter's, from its table).
    RESTORABLE = ()

    def on_time(self, current_time: float, step_size: float) -> bool:
        """Whether a doStep at ``current_time`` begins where the last one ended (or at the
        start time), within :func:`fmi_states.communication_point_tolerance`; logs and
        refuses (False) otherwise."""
        expected = self._next_time
        if current_time == expected:
            return True
        if not (math.isfinite(current_time) and math.isfinite(step_size)):
            return self.step_allowed(current_time, step_size, zero_ok=True)
        tol = communication_point_tolerance(expected, self.start_time, step_size)
        if abs(current_time - expected) <= tol:
            return True
        self.log(f"{self.FMI}DoStep(t={current_time!r}, h={step_size!r}) is not allowed: "
                 f"currentCommunicationPoint must be {expected!r}, where the last step ended "
                 f"(or the start time), within {tol:.3g} s (FMI {self.FMI[-1]}.0: a slave "
                 "steps on from its last communication point); nothing computed, the "
                 f"instance stays in {self.fmi_state}", self.Status.error)
        return False

    # The call that sets the start time, for the messages (the adapter's).
    SETUP_CALL = "fmi2SetupExperiment"

    def setup_experiment(self, start_time, stop_time, tolerance):
        """Record the start time, where the first doStep must begin; refuse (log) a start
        that is not finite, a stop before it, or a tolerance that is not a finite number > 0."""
        if not (isinstance(start_time, (int, float)) and math.isfinite(start_time)
                and (stop_time is None or (isinstance(stop_time, (int, float))
                                           and math.isfinite(stop_time)
                                           and stop_time >= start_time))
                and (tolerance is None or (isinstance(tolerance, (int, float))
                                           and math.isfinite(tolerance) and tolerance > 0))):
            self.log(f"{self.SETUP_CALL}(startTime={start_time!r}, stopTime={stop_time!r}, "
                     f"tolerance={tolerance!r}) is not allowed: startTime must be a finite "
                     "number, stopTime (when defined) a finite number >= startTime, tolerance "
                     "(when defined) a finite number > 0; nothing changed", self.Status.error)
            return
        self.start_time = self._next_time = float(start_time)

    def accept_reals(self, call: str, vrs, values) -> bool:
        """Whether a set of Real values goes ahead (override: the controller's tunable
        gains); a refusal logs why, and nothing of the call is set."""
        return True

    def step_refused(self):
        """What a refused ``do_step`` returns to the exporter (override): False."""
        return False

    # The fields of a queued message of which the exporter's log reader takes a reference
    # it never releases (the adapter's; its ``log`` appends each message to ``_logged``).
    LEAKED_FIELDS = ()

    def _release_read_messages(self):
        """Give back the references the exporter keeps of each message it read.

        pythonfmu 0.7.0's clearLogBuffer takes a new reference to each queued message's
        ``msg``, ``category`` and ``status``, pythonfmu3 0.3.4's also to its ``debug``,
        and neither releases them, so every message text would stay in memory for good
        (an error per doStep: without bound). Both empty the queue of what they read, at
        the end of every call, so at the start of the next one the messages no longer
        queued are read: drop the reference kept of each field. A field held by nothing
        but the message, this list and that reference is the sign of the leak; one held
        less (an exporter that releases them) is left alone.
        """
        read = len(self._logged) - len(self.log_queue)
        if read <= 0:
            return
        for message in self._logged[:read]:
            for field in (getattr(message, name) for name in self.LEAKED_FIELDS):
                # the message's, the loop's, getrefcount's argument, the exporter's
                if sys.getrefcount(field) >= 4:
                    ctypes.pythonapi.Py_DecRef(ctypes.py_object(field))
        del self._logged[:read]

    def declare_core(self, variables, units: dict) -> dict:
        """Record the declared variables (``plant.interface`` ones) and the unit table.

        The inputs and outputs become properties of the class (once per class) over
        ``self._reals`` and ``self._booleans`` (0 or 1), which the adapter provides, in the
        slots of :func:`fmu_metadata.shared_layout`; returns that layout.
        """
        layout = shared_layout(variables)
        cls = type(self)
        if cls.__dict__.get("_layout") != layout:
            for name, slot in layout["slots"].items():
                setattr(cls, name, (_real_slot if layout["types"][name] == "Real"
                                    else _boolean_slot)(slot))
            cls._layout = layout
        self._units = units
        self._declared = tuple(variables)        # for the modelDescription (fmu_metadata)
        self._types = {v.name: v.type for v in variables}
        # Parameters the host set: a preset choice refuses those that disagree with it
        # instead of silently replacing them.
        self.set_by_host = set()
        if self.error_status is None:
            self.error_status = self.Status.error
        return layout

    def fail(self, message: str, status=None) -> None:
        """Log ``message`` through the FMI logger; every later step is refused with ``status``
        (default: error)."""
        status = self.Status.error if status is None else status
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
                 f"be finite, h {'>=' if zero_ok else '>'} 0", self.Status.error)
        return False

    def refuse_step(self, current_time: float) -> bool:
        """Log why this instance cannot step; ``do_step`` returns it (False)."""
        if self.error is None:       # never initialized (under the shim, it refuses first)
            self.log(f"doStep(t={current_time!r}): this instance is not initialized: call "
                     f"{self.INITIALIZE} first", self.Status.error)
            return False
        self.log(f"t={current_time:.9g} s: cannot step: {self.error}", self.error_status)
        return False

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

    # FMU state: every registered variable plus what the subclass keeps inside.

    def internal_state(self):
        """JSON-able internal state beyond the registered variables (override)."""
        return None

    def restore_internal_state(self, state) -> None:
        """Rebuild the internal state from :meth:`internal_state`'s value (override)."""

    _STATE_FIELDS = {"fmu", "vars", "error", "error_status", "internal", "fmi_state",
                     "start_time", "next_time"}

    def _get_fmu_state(self):
        return {"fmu": type(self).__name__,
                "vars": {v.local_name: getattr(self, v.local_name) for v in self.vars.values()},
                "error": self.error, "error_status": int(self.error_status),
                "internal": self.internal_state(), "fmi_state": self.fmi_state,
                "start_time": self.start_time, "next_time": self._next_time}

    def _check_state(self, state) -> None:
        """Refuse a state that is not this FMU's, or holds a value this FMU could not hold:
        field by field, every value, before anything changes."""
        if not isinstance(state, dict) or set(state) != self._STATE_FIELDS:
            raise ValueError("the state is not a state of this FMU (wrong fields)")
        if state["fmu"] != type(self).__name__:
            raise ValueError(f"the state is one of {state['fmu']!r}, not of "
                             f"{type(self).__name__!r}")
        values = state["vars"]
        kinds = {v.local_name: (self._types[v.name], v.causality.name)
                 for v in self.vars.values()}
        if not isinstance(values, dict) or set(values) != set(kinds):
            raise ValueError("the state's variables are not this FMU's")
        for name, value in values.items():
            kind, causality = kinds[name]
            if kind == "Boolean":
                ok, allowed = isinstance(value, bool), "true or false"
            elif kind == "Integer":
                ok = isinstance(value, int) and not isinstance(value, bool)
                allowed = "a whole number"
            elif causality == "output":
                # what the FMU computed, and hands on: a finite number, as a step leaves it
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and \
                    math.isfinite(value)
                allowed = "a finite number (an output)"
            else:
                # what the host set, as it set it: initialization or the step refuses it
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                allowed = "a number"
            if not ok:
                raise ValueError(f"the state's {name}={value!r} is not allowed: {allowed}")
        if not (state["error"] is None or isinstance(state["error"], str)):
            raise ValueError(f"the state's error={str(state['error'])[:200]} is not allowed: "
                             "none or a message")
        if state["error_status"] not in {int(s) for s in self.Status}:
            raise ValueError(f"the state's error_status={state['error_status']!r} is not an "
                             "FMI status")
        if state["fmi_state"] not in self.RESTORABLE:
            raise ValueError(f"the state's fmi_state={str(state['fmi_state'])[:100]!r} is not "
                             f"allowed: one of {', '.join(self.RESTORABLE)}")
        for key in ("start_time", "next_time"):
            if isinstance(state[key], bool) or not finite(state[key]):
                raise ValueError(f"the state's {key}={state[key]!r} is not allowed: a finite "
                                 "time")
        self.check_internal_state(state["internal"])

    def check_internal_state(self, internal) -> None:
        """Raise ValueError unless ``internal`` is what :meth:`internal_state` could have
        returned (override with :meth:`internal_state`)."""
        if internal is not None:
            raise ValueError("the state's internal part is not this FMU's")

    def _set_fmu_state(self, state) -> bool:
        """Restore ``state``; whether it was (a refused one is an error with the reason,
        and the instance as it was: the checks raise before anything changes, a failure
        while applying puts back all)."""
        call = self.FMI + self.SET_STATE_CALL
        try:
            self._check_state(state)
        except ValueError as exc:
            self.log(f"{call}: {exc}; the instance keeps its state", self.Status.error)
            return False
        before = Core._get_fmu_state(self)
        try:
            self._apply_state(state)
        except BaseException as exc:
            self._apply_state(before)        # all or nothing
            if not isinstance(exc, ValueError):
                raise
            self.log(f"{call}: {exc}; the instance keeps its state", self.Status.error)
            return False
        return True

    def _apply_state(self, state):
        for name, value in state["vars"].items():
            setattr(self, name, value)
        self.error = state["error"]
        self.error_status = self.Status(state["error_status"])
        self.restore_internal_state(state["internal"])
        self.start_time, self._next_time = float(state["start_time"]), float(state["next_time"])
        self.restore_fmi_state(state["fmi_state"])

    @staticmethod
    def _fmu_state_from_bytes(state: bytes):
        # Garbage bytes: a value _set_fmu_state refuses (and logs), never an exception here,
        # where no instance could log it.
        try:
            return json.loads(bytes(state).decode("utf-8"))
        except BaseException:
            return None


def finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def finite_numbers(values) -> bool:
    """True when ``values`` is a list of finite numbers (no bool): a restored state's."""
    return isinstance(values, list) and all(
        finite(v) and not isinstance(v, bool) for v in values)
