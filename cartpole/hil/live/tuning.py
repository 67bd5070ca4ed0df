"""The controller FMU's tunable gains, read and set through FMI between two steps."""
from __future__ import annotations

from fmpy.fmi2 import fmi2Real, fmi2ValueReference

__all__ = ["tunable_gains", "set_gain"]


def tunable_gains(ctrl, method: str | None = None) -> dict:
    """``{name: (value, min, max, unit)}`` of the FMU's ``variability="tunable"`` Reals as
    its modelDescription declares them, each read now; LQR (``method``) takes none."""
    if method == "lqr":
        return {}
    out = {}
    for var in ctrl.md.modelVariables:
        if var.causality == "parameter" and var.variability == "tunable" and var.type == "Real":
            lo = None if var.min is None else float(var.min)
            hi = None if var.max is None else float(var.max)
            out[var.name] = (ctrl.fmu.getReal([var.valueReference])[0], lo, hi, var.unit)
    return out


def set_gain(ctrl, name: str, value) -> tuple[bool, float | None, float | None, str]:
    """``fmi2SetReal`` of tunable gain ``name``: ``(ok, old, new, message)``.

    ``new`` reads back what runs. A refusal (a name that is no tunable gain, a value the
    FMU refuses) leaves the FMU as it was; ``message`` is the FMU's logged error.
    """
    var = ctrl.vars.get(name)
    if var is None or var.causality != "parameter" or var.variability != "tunable":
        tunable = [v.name for v in ctrl.md.modelVariables if v.variability == "tunable"]
        return False, None, None, (f"{name!r} is not allowed: the tunable gains are "
                                   f"{', '.join(tunable)}")
    vr = (fmi2ValueReference * 1)(var.valueReference)
    old = ctrl.fmu.getReal([var.valueReference])[0]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False, old, old, f"{name}={value!r} is not allowed: it must be a number"
    ctrl.log.clear()                                 # this call's messages only
    status = ctrl.set_real(ctrl.component, vr, 1, (fmi2Real * 1)(float(value)))
    new = ctrl.fmu.getReal([var.valueReference])[0]
    if status > 1:                                   # above fmi2Warning: refused
        message = "; ".join(m for m in ctrl.log) or f"fmi2SetReal returned status {status}"
        return False, old, new, message
    return True, old, new, ""
