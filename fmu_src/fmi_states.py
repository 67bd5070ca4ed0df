"""Which FMI call is allowed in which state of an instance: the standard's state machine as data.

One table per standard and interface, states and calls by their names, so that another
one (FMI 3.0 co-simulation) can sit beside :data:`FMI2_COSIMULATION`. The table is the
one fact both sides use: the slaves' guard (``fmu_support``) checks every call that
reaches Python against it, and ``build.py`` writes it into the C shim
(:meth:`StateMachine.c_header`), which checks every exported call against it before
anything else. The user documentation renders it with :meth:`StateMachine.markdown`.

Bundled into each FMU beside ``fmu_support``: it imports only the standard library.
"""

from dataclasses import dataclass, field

__all__ = ["StateMachine", "FMI2_COSIMULATION", "FMI3_COSIMULATION", "MACHINES",
           "state_table_markdown",
           "TIME_TOLERANCE", "communication_point_tolerance"]


@dataclass(frozen=True)
class StateMachine:
    """The calls an FMU instance takes in each of its states.

    Parameters
    ----------
    name : str
        The standard and interface, e.g. ``"FMI 2.0 co-simulation"``.
    section : str
        Where the standard draws it.
    states : tuple of str
        Every state, in the standard's order.
    allowed : dict
        ``{call: states}``: the states in which the standard allows ``call``.
    after : dict
        ``{call: state}``: where a call that succeeds (OK or warning) leaves the
        instance; a call not named leaves it where it was.
    after_discard : dict
        ``{call: state}``: where a call that returns the discard status leaves it.
    notes : dict
        ``{call: text}``: what the table alone does not say about a call.
    after_from : dict
        ``{call: {state before: state after}}``: where a call that succeeds leaves the
        instance when that depends on where it was (FMI 3.0's configuration modes); a call
        named here is not in ``after``.
    """

    name: str
    section: str
    states: tuple
    allowed: dict
    after: dict = field(default_factory=dict)
    after_discard: dict = field(default_factory=dict)
    notes: dict = field(default_factory=dict)
    after_from: dict = field(default_factory=dict)

    def __post_init__(self):
        moves = [(c, (a, b)) for c, m in self.after_from.items() for a, b in m.items()]
        for call, where in (*self.allowed.items(), *self.after.items(),
                            *self.after_discard.items(), *moves):
            unknown = set((where,) if isinstance(where, str) else where) - set(self.states)
            if unknown:
                raise ValueError(f"{self.name}: {call} names unknown states {sorted(unknown)}")

    @property
    def calls(self) -> tuple:
        return tuple(self.allowed)

    def index(self, state: str) -> int:
        return self.states.index(state)

    def mask(self, call: str) -> int:
        """The states of ``call`` as a bit mask: bit ``i`` is ``states[i]``."""
        return sum(1 << self.states.index(s) for s in self.allowed[call])

    def allows(self, call: str, state: str) -> bool:
        return state in self.allowed[call]

    def allowed_states(self, call: str) -> tuple:
        """The states of ``call``, in the table's order."""
        return tuple(s for s in self.states if s in self.allowed[call])

    def refusal(self, call: str, state: str) -> str:
        """The message of ``call`` refused in ``state`` (the shim writes the same words)."""
        return (f"{call} is not allowed in state {state}: {self.name} allows it only in "
                f"{', '.join(self.allowed_states(call)) or 'no state'}; the instance stays "
                f"in {state}")

    def markdown(self) -> str:
        """The table as Markdown: one row per call, one column per state, ``x`` where
        allowed, and the state a successful call leaves the instance in."""
        head = ["call", *self.states, "then"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for call in self.calls:
            then = self.after.get(call, "")
            if call in self.after_from:
                targets = {}
                for before, to in self.after_from[call].items():
                    targets.setdefault(to, []).append(before)
                then = "; ".join(f"{to} (from {', '.join(b)})" for to, b in targets.items())
            if call in self.after_discard:
                then += f" (discard: {self.after_discard[call]})"
            lines.append("| " + " | ".join(
                [f"`{call}`", *("x" if s in self.allowed[call] else "" for s in self.states),
                 then]) + " |")
        return "\n".join(lines)

    def c_header(self, prefix: str = "CARTPOLE") -> str:
        """C macros of the table for the shim: ``{prefix}_STATES(X)`` (each state's name,
        in order), ``{prefix}_MACHINE_NAME``, and per call ``{prefix}_MASK_<call>`` and
        ``{prefix}_ALLOWED_<call>`` (its states' names, for :meth:`refusal`'s words)."""
        lines = [f"/* Generated by build.py from fmu_src/fmi_states.py ({self.name}): do not "
                 "edit. */",
                 f"#define {prefix}_STATES(X) " + " ".join(f'X({s})' for s in self.states)]
        lines.append(f'#define {prefix}_MACHINE_NAME "{self.name}"')
        for call in self.calls:
            lines.append(f"#define {prefix}_MASK_{call} 0x{self.mask(call):x}u")
            lines.append(f'#define {prefix}_ALLOWED_{call} '
                         f'"{", ".join(self.allowed_states(call)) or "no state"}"')
        return "\n".join(lines) + "\n"


_ALL = ("instantiated", "initializationMode", "stepComplete", "stepInProgress", "stepFailed",
        "stepCanceled", "terminated", "error")
# fmi2FreeInstance, fmi2Reset and the FMU state functions: everywhere but during an
# asynchronous step and after a fatal error.
_ANY = tuple(s for s in _ALL if s != "stepInProgress")
_GET = ("initializationMode", "stepComplete", "stepFailed", "stepCanceled", "terminated",
        "error")
_SET = ("instantiated", "initializationMode", "stepComplete")
_STATUS = ("stepComplete", "stepInProgress", "stepFailed", "terminated")

# FMI 2.0.4, section 4.2.4, the table of the co-simulation slave's states (the Modelica
# Reference FMUs' MASK_fmi2... macros, with the standard's error state). Which variables a
# setter may set in each state (inputs and tunable parameters after initialization) is
# the shim's check of each value reference, not this table's.
FMI2_COSIMULATION = StateMachine(
    name="FMI 2.0 co-simulation",
    section="FMI 2.0.4, section 4.2.4",
    states=("startAndEnd", *_ALL, "fatal"),
    allowed={
        "fmi2GetTypesPlatform": ("startAndEnd", *_ALL),
        "fmi2GetVersion": ("startAndEnd", *_ALL),
        "fmi2SetDebugLogging": _ALL,
        "fmi2Instantiate": ("startAndEnd",),
        "fmi2FreeInstance": _ANY,
        "fmi2SetupExperiment": ("instantiated",),
        "fmi2EnterInitializationMode": ("instantiated",),
        "fmi2ExitInitializationMode": ("initializationMode",),
        "fmi2Terminate": ("stepComplete", "stepFailed"),
        "fmi2Reset": _ANY,
        "fmi2GetReal": _GET,
        "fmi2GetInteger": _GET,
        "fmi2GetBoolean": _GET,
        "fmi2GetString": _GET,
        "fmi2SetReal": _SET,
        "fmi2SetInteger": _SET,
        "fmi2SetBoolean": _SET,
        "fmi2SetString": _SET,
        "fmi2GetFMUstate": _ANY,
        "fmi2SetFMUstate": _ANY,
        "fmi2FreeFMUstate": _ANY,
        "fmi2SerializedFMUstateSize": _ANY,
        "fmi2SerializeFMUstate": _ANY,
        "fmi2DeSerializeFMUstate": _ANY,
        "fmi2GetDirectionalDerivative": _GET,
        "fmi2SetRealInputDerivatives": _SET,
        "fmi2GetRealOutputDerivatives": ("stepComplete", "stepFailed", "stepCanceled",
                                         "terminated", "error"),
        "fmi2DoStep": ("stepComplete",),
        "fmi2CancelStep": ("stepInProgress",),
        "fmi2GetStatus": _STATUS,
        "fmi2GetRealStatus": _STATUS,
        "fmi2GetIntegerStatus": _STATUS,
        "fmi2GetBooleanStatus": _STATUS,
        "fmi2GetStringStatus": _STATUS,
    },
    after={
        "fmi2Instantiate": "instantiated",
        "fmi2FreeInstance": "startAndEnd",
        "fmi2EnterInitializationMode": "initializationMode",
        "fmi2ExitInitializationMode": "stepComplete",
        "fmi2DoStep": "stepComplete",
        "fmi2Terminate": "terminated",
        "fmi2Reset": "instantiated",
    },
    after_discard={"fmi2DoStep": "stepFailed"},
    notes={
        "fmi2SetFMUstate": "the instance returns to the state it was in when the FMU state "
                           "was taken",
        "fmi2GetTypesPlatform": "takes no instance: nothing to check",
        "fmi2GetVersion": "takes no instance: nothing to check",
    },
)

# fmi2DoStep's currentCommunicationPoint must be where the last step ended (FMI 2.0,
# section 4.2.2), within this much.
# A master's time arithmetic (t += h, or t0 + k h) differs from the FMU's t + h by a few
# rounding errors of a double (1e-16 relative); 1e-9 is ten million times that, and is
# capped at half a step, so a step repeated, skipped or moved by half a step is refused.
TIME_TOLERANCE = 1e-9


def communication_point_tolerance(expected: float, start: float, step: float) -> float:
    """The deviation of ``currentCommunicationPoint`` from ``expected`` a doStep of
    ``step`` accepts: :data:`TIME_TOLERANCE` of the largest of the expected time, the start
    time and the step, and never more than half the step."""
    tol = TIME_TOLERANCE * max(abs(expected), abs(start), abs(step))
    return min(tol, 0.5 * step) if step > 0 else tol


def _fmi3_states():
    """``fmi3_states`` beside this module: the FMI 3.0 controller's table (its shim's and
    its adapter's), imported within the FMUs' package, else loaded by its path."""
    if __package__:
        from . import fmi3_states
        return fmi3_states
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fmi3_states.py")
    spec = importlib.util.spec_from_file_location("_cartpole_fmi3_states", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _fmi3_cosimulation() -> StateMachine:
    fmi3 = _fmi3_states()
    after, after_from = {}, {}
    for call, moves in fmi3.TRANSITIONS.items():
        # one state after, whichever state the call is allowed in: the plain `after`
        if len(set(moves.values())) == 1 and set(moves) >= set(fmi3.allowed_in(call)):
            after[call] = next(iter(moves.values()))
        else:
            after_from[call] = dict(moves)
    return StateMachine(
        name="FMI 3.0 co-simulation",
        section="FMI 3.0, chapter 4 (co-simulation), as the FMI 3.0 controller has it: "
                "no event mode, no clocks",
        states=fmi3.STATES,
        allowed={call: fmi3.allowed_in(call) for call in fmi3.CALLS},
        after=after, after_from=after_from,
        notes={
            "fmi3EnterEventMode": "the FMU has hasEventMode = false: allowed in no state",
            "fmi3ExitInitializationMode": "to StepMode: the host must instantiate with "
                                          "eventModeUsed = false",
            "fmi3GetFloat64": "every get and set: never in (Re)ConfigurationMode, where only "
                              "structural parameters may be, and this FMU has none",
            "fmi3DoStep": "currentCommunicationPoint must be where the last step ended (or, "
                          "for the first, where it begins)",
        })


# The FMI 3.0 co-simulation table of the FMI 3.0 controller (fmu_src/fmi3_states.py, which
# build.py compiles into its shim), in the shape of FMI2_COSIMULATION.
FMI3_COSIMULATION = _fmi3_cosimulation()

# Every machine an FMU of this project follows, by name.
MACHINES = {m.name: m for m in (FMI2_COSIMULATION, FMI3_COSIMULATION)}


def state_table_markdown(machine: StateMachine = FMI2_COSIMULATION) -> str:
    """The allowed-calls table of ``machine`` as Markdown, with its notes: what
    ``docs/reference/fmi-errors.md`` carries (tests/fmus/test_fmi_states.py holds it equal)."""
    notes = [f"- `{call}`: {text}." for call, text in machine.notes.items()]
    return "\n".join([
        f"{machine.name} ({machine.section}): `x` where a call is allowed; *then*: the "
        "state a call that succeeds leaves the instance in (no entry: where it was).", "",
        machine.markdown(), "", *notes])
