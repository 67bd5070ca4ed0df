"""The FMI 3.0 co-simulation state machine of the controller FMU, as a table.

Which call is allowed in which state (:data:`ALLOWED`) and where a successful
call leads (:data:`TRANSITIONS`), in the FMI 3.0 standard's names (section 4.2 of
the standard for co-simulation). build.py writes the FMI 3 shim's state masks from
these two dicts (:func:`c_table`), so the shim refuses, with ``fmi3Error`` and a
logged message naming the call, the state and the states that allow it, every call
the table does not allow, before pythonfmu3 or Python see it; the FMI 3 adapter
(``fmu_support3``) checks every call that reaches Python against the same table, with
the same message (:data:`REFUSAL`), for a binary without the shim. The documentation
renders the same dicts.

The FMU is co-simulation only, with ``hasEventMode = false`` (the host must
instantiate it with ``eventModeUsed = false``, which the shim checks) and no
clocks, so no call leads into ``EventMode``, ``IntermediateUpdateMode`` or
``ClockActivationMode``; Model Exchange and Scheduled Execution calls are
allowed in no state. Imports nothing: build.py loads it by its path.
"""

__all__ = ["STATES", "CALLS", "ALLOWED", "TRANSITIONS", "REFUSAL", "allowed_in", "allowed_text",
           "refusal", "c_table"]

STATES = ("Instantiated", "ConfigurationMode", "InitializationMode", "EventMode", "StepMode",
          "IntermediateUpdateMode", "ReconfigurationMode", "Terminated")

_ANY = frozenset(STATES)
# The standard allows gets and sets in ConfigurationMode and ReconfigurationMode of
# structural parameters only, and this FMU has none.
_GET = frozenset({"InitializationMode", "EventMode", "StepMode", "IntermediateUpdateMode",
                  "Terminated"})
_SET = frozenset({"Instantiated", "InitializationMode", "EventMode", "StepMode",
                  "IntermediateUpdateMode"})
_TYPES = ("Float32", "Float64", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64",
          "UInt64", "Boolean", "String", "Binary")
_NONE = frozenset()

# call -> the states in which the standard allows it (for this FMU: co-simulation only).
ALLOWED = {
    "fmi3SetDebugLogging": _ANY,
    "fmi3FreeInstance": _ANY,
    "fmi3Reset": _ANY,
    "fmi3EnterConfigurationMode": frozenset({"Instantiated", "StepMode", "EventMode"}),
    "fmi3ExitConfigurationMode": frozenset({"ConfigurationMode", "ReconfigurationMode"}),
    "fmi3EnterInitializationMode": frozenset({"Instantiated"}),
    "fmi3ExitInitializationMode": frozenset({"InitializationMode"}),
    "fmi3EnterEventMode": _NONE,          # hasEventMode = false
    "fmi3EnterStepMode": frozenset({"EventMode"}),
    "fmi3Terminate": frozenset({"StepMode", "EventMode"}),
    **{f"fmi3Get{t}": _GET for t in _TYPES},
    **{f"fmi3Set{t}": _SET for t in _TYPES},
    "fmi3GetClock": _NONE, "fmi3SetClock": _NONE,
    "fmi3GetNumberOfVariableDependencies": _ANY,
    "fmi3GetVariableDependencies": _ANY,
    "fmi3GetFMUState": _ANY, "fmi3SetFMUState": _ANY, "fmi3FreeFMUState": _ANY,
    "fmi3SerializedFMUStateSize": _ANY, "fmi3SerializeFMUState": _ANY,
    "fmi3DeserializeFMUState": _ANY,
    "fmi3GetDirectionalDerivative": frozenset({"InitializationMode", "EventMode", "StepMode",
                                               "Terminated"}),
    "fmi3GetAdjointDerivative": frozenset({"InitializationMode", "EventMode", "StepMode",
                                           "Terminated"}),
    **{f"fmi3{a}{w}{u}": _NONE for a in ("Get", "Set") for w in ("Interval", "Shift")
       for u in ("Decimal", "Fraction")},
    "fmi3EvaluateDiscreteStates": frozenset({"EventMode"}),
    "fmi3UpdateDiscreteStates": frozenset({"EventMode"}),
    # Model Exchange and Scheduled Execution: not this FMU's interfaces.
    **{name: _NONE for name in (
        "fmi3EnterContinuousTimeMode", "fmi3CompletedIntegratorStep", "fmi3SetTime",
        "fmi3SetContinuousStates", "fmi3GetContinuousStateDerivatives",
        "fmi3GetEventIndicators", "fmi3GetContinuousStates",
        "fmi3GetNominalsOfContinuousStates", "fmi3GetNumberOfEventIndicators",
        "fmi3GetNumberOfContinuousStates", "fmi3ActivateModelPartition")},
    "fmi3GetOutputDerivatives": frozenset({"StepMode", "Terminated"}),
    "fmi3DoStep": frozenset({"StepMode"}),
}

# Every call the table knows, in a fixed order (the shim's call numbers).
CALLS = tuple(ALLOWED)

# call -> {state before: state after} of a call that returned fmi3OK, fmi3Warning or
# fmi3Discard (fmi3Reset from any state, whatever it returned). A call not named keeps
# the state.
TRANSITIONS = {
    "fmi3Reset": {s: "Instantiated" for s in STATES},
    "fmi3EnterConfigurationMode": {"Instantiated": "ConfigurationMode",
                                   "StepMode": "ReconfigurationMode",
                                   "EventMode": "ReconfigurationMode"},
    "fmi3ExitConfigurationMode": {"ConfigurationMode": "Instantiated",
                                  "ReconfigurationMode": "StepMode"},
    "fmi3EnterInitializationMode": {"Instantiated": "InitializationMode"},
    "fmi3ExitInitializationMode": {"InitializationMode": "StepMode"},   # eventModeUsed false
    "fmi3EnterStepMode": {"EventMode": "StepMode"},
    "fmi3Terminate": {"StepMode": "Terminated", "EventMode": "Terminated"},
}


# The message of a refused call (the shim's and the adapter's).
REFUSAL = "{call} is not allowed in state {state}: {allowed} (FMI 3.0 co-simulation)"


def allowed_in(call: str) -> tuple:
    """The states in which ``call`` is allowed, in :data:`STATES` order (() if none)."""
    return tuple(s for s in STATES if s in ALLOWED[call])


def allowed_text(call: str) -> str:
    """Where ``call`` is allowed, in words: the end of its :data:`REFUSAL`."""
    states = allowed_in(call)
    return f"it is allowed in {', '.join(states)}" if states else \
        "this FMU allows it in no state"


def refusal(call: str, state: str) -> str:
    """The message refusing ``call`` in ``state``."""
    return REFUSAL.format(call=call, state=state, allowed=allowed_text(call))


def c_table() -> str:
    """The shim's C table of :data:`ALLOWED` and :data:`TRANSITIONS`.

    ``S_<state>`` numbers the states, ``CALL_<call>`` the calls;
    ``CARTPOLE_ALLOWED[call]`` is the bit mask of the states allowing it,
    ``CARTPOLE_NEXT[call][state]`` the state after it (-1: unchanged);
    ``REFUSAL_FORMAT`` (call, state, ``ALLOWED_TEXT[call]``) is :data:`REFUSAL`.
    """
    lines = ["/* Generated by build.py from fmu_src/fmi3_states.py: do not edit. */",
             f"#define N_STATES {len(STATES)}", f"#define N_CALLS {len(CALLS)}",
             "static const char *const STATE_NAMES[N_STATES] = {"
             + ", ".join(f'"{s}"' for s in STATES) + "};"]
    lines += [f"#define S_{s} {i}" for i, s in enumerate(STATES)]
    lines += [f"#define CALL_{c} {i}" for i, c in enumerate(CALLS)]
    lines.append("static const unsigned CARTPOLE_ALLOWED[N_CALLS] = {")
    for c in CALLS:
        mask = sum(1 << i for i, s in enumerate(STATES) if s in ALLOWED[c])
        lines.append(f"    0x{mask:03x}u, /* {c} */")
    lines.append("};")
    lines.append("static const signed char CARTPOLE_NEXT[N_CALLS][N_STATES] = {")
    for c in CALLS:
        row = [str(STATES.index(TRANSITIONS[c][s])) if s in TRANSITIONS.get(c, {}) else "-1"
               for s in STATES]
        lines.append("    {" + ", ".join(row) + "}, /* " + c + " */")
    lines.append("};")
    lines.append("static const char *const CALL_NAMES[N_CALLS] = {"
                 + ", ".join(f'"{c}"' for c in CALLS) + "};")
    lines.append("static const char *const ALLOWED_TEXT[N_CALLS] = {"
                 + ", ".join(f'"{allowed_text(c)}"' for c in CALLS) + "};")
    fmt = REFUSAL.replace("%", "%%").format(call="%s", state="%s", allowed="%s")
    lines.append(f'#define REFUSAL_FORMAT "{fmt}"')
    return "\n".join(lines) + "\n"
