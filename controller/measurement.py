"""A sample the laws refuse: :class:`ControllerFault` and the one message that names why.

Every law (the sliding-mode laws of :mod:`controller.laws`, the LQR baseline of
:mod:`controller.lqr`) raises it the same way; it lives below both so that neither imports
the other for it.
"""
from __future__ import annotations

import math

try:
    from ..plant import interface          # bundled: <lib>.controller beside <lib>.plant
except ImportError:
    from plant import interface            # the repo: top-level packages

__all__ = ["ControllerFault", "measurement_fault"]

# The measurements, in the order a law's step() takes them.
_STATE = interface.names(interface.CONTROLLER, "input")


class ControllerFault(ValueError):
    """The law cannot produce a finite force from the given measurement."""


def measurement_fault(x, horizontal: str):
    """Raise the :class:`ControllerFault` of a refused sample ``x`` (theta, omega, x, v): the
    non-finite measurements by name, else the pole near horizontal, ``horizontal`` saying why."""
    bad = [f"{n}={val!r}" for n, val in zip(_STATE, x) if not math.isfinite(val)]
    if bad:
        raise ControllerFault(f"measurement {', '.join(bad)} is not allowed: "
                              "every measurement must be a finite number")
    raise ControllerFault(f"theta={x[0]!r} rad is not allowed: {horizontal}")
