"""Decoupled terminal sliding surfaces (docs/reading.md, "Sliding surfaces")."""
from __future__ import annotations

import math


def spow(e: float, gamma: float) -> float:
    """``sign(e) |e|^gamma``: the real odd-over-odd power, defined for negative ``e``."""
    return math.copysign(abs(e) ** gamma, e)


def sat(v: float) -> float:
    """Clip ``v`` to ``[-1, 1]``."""
    return -1.0 if v < -1.0 else (1.0 if v > 1.0 else v)


def sign(v: float) -> float:
    """-1, 0 or 1; ``sign(0) = 0``."""
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


def sliding_surfaces(x1: float, x2: float, x3: float, x4: float, p):
    """The cart surface, the intermediate variable and the pole surface.

    ``S2 = lambda2 spow(x3, gamma2) + x4`` (erratum E1),
    ``z = sat(S2/phi_z) z_U``, ``S1 = lambda1 spow(x1 - z, gamma1) + x2``.

    Parameters
    ----------
    x1, x2, x3, x4 : float
        Pole angle [rad], its rate [rad/s], cart position [m], cart velocity [m/s].
    p : ControllerParams

    Returns
    -------
    S1, S2, z : float
    """
    S2 = p.lambda2 * spow(x3, p.gamma2) + x4
    z = sat(S2 / p.phi_z) * p.z_U
    S1 = p.lambda1 * spow(x1 - z, p.gamma1) + x2
    return S1, S2, z
