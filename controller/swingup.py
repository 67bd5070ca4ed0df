"""Energy-based swing-up of the pole from hanging (after Astrom and Furuta), with cart centring.

Used by the HIL loop before it hands over to the sliding-mode controller near
upright. A plain function of the sampled state, the settings and the cart
pole's masses and length; no state of its own.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

__all__ = ["SWING_UP_SETTINGS", "OPTIONAL", "pole_energy", "swing_up_force"]

# The settings swing_up_force reads (those of OPTIONAL may be left out: 0), and
# what each means.
OPTIONAL = ("overshoot", "coast", "a_coast")
SWING_UP_SETTINGS = {
    "k_energy": "gain of the energy pump [m/s^2 per rad/s]",
    "band": "share of the upright energy over which the pump tapers off",
    "overshoot": "share of the upright energy the target lies above it (friction)",
    "a_max": "cap of the pump's cart acceleration [m/s^2]",
    "a_kick": "cart acceleration that starts a swing from rest [m/s^2]",
    "omega_kick": "below this pole rate [rad/s] near hanging, the kick",
    "coast": "within this angle of upright [rad] the pump's cap is a_coast: the pole coasts",
    "a_coast": "cap of the pump's cart acceleration within coast of upright [m/s^2]",
    "k_x": "cart centring: position gain [1/s^2]",
    "k_v": "cart centring: speed gain [1/s]",
}


def pole_energy(theta: float, omega: float, m_p: float, L: float, g: float) -> float:
    """The pole's energy about the pivot [J]: ``(2/3) m_p L^2 omega^2 + m_p g L cos(theta)``.

    ``m_p g L`` upright at rest, ``-m_p g L`` hanging at rest (``theta`` from upright).
    """
    return (2.0 / 3.0) * m_p * L * L * omega * omega + m_p * g * L * math.cos(theta)


def swing_up_force(theta: float, omega: float, x: float, v: float, settings: Mapping,
                   m_p: float, m_c: float, L: float, g: float) -> float:
    """The swing-up's force on the cart [N].

    Under eq. (29) ``dE/dt = m_p L omega cos(theta) xddot``, so the cart
    acceleration ``k sat((E_t - E) / (band E_up)) omega cos(theta)`` pumps
    energy in at a constant gain until ``E`` is within ``band`` of the target
    ``E_t = (1 + overshoot) E_up`` (above it, it takes energy out), then tapers
    off (the overshoot makes up for friction, so the pole gets over the top).
    Proportional to ``omega cos(theta)`` rather than its sign, it pushes in
    phase with the swing from the first one; near hanging it acts as a negative
    damping ``3 k / (4 L)``, which stays oscillatory (the cart swings instead of
    running off) while ``k < 8 L omega_n / 3``, 4.8 m/s per rad/s on the rig.
    From rest a fixed kick starts the swing. The pump's acceleration is capped
    at ``a_max``, within ``coast`` of upright at ``a_coast``; then a PD term
    keeps the cart centred. At the full cap the pump's last push before upright
    left the cart running (0.9 m/s on the rig) into the hands of the balancing
    law; with a small ``a_coast`` the pole coasts up on the energy it has.

    Parameters
    ----------
    theta, omega : float
        Pole angle from upright [rad] and its rate [rad/s].
    x, v : float
        Cart position [m] and speed [m/s].
    settings : Mapping
        The keys of :data:`SWING_UP_SETTINGS`.
    m_p, m_c, L, g : float
        Pole and cart masses [kg], the pole's half length [m], gravity [m/s^2].

    Returns
    -------
    float
        ``(m_p + m_c)`` times the cart acceleration asked for.
    """
    s = settings
    e = pole_energy(theta, omega, m_p, L, g)
    e_up = m_p * g * L
    if abs(omega) < s["omega_kick"] and e < -0.9 * e_up:
        a = s["a_kick"]
    else:
        e_target = e_up * (1.0 + s.get("overshoot", 0.0))
        shortfall = max(-1.0, min(1.0, (e_target - e) / (s["band"] * e_up)))
        a = s["k_energy"] * shortfall * omega * math.cos(theta)
    cap = s["a_max"]
    if abs(theta) < s.get("coast", 0.0):
        cap = s.get("a_coast", 0.0)      # coasting up: no push that leaves the cart running
    a = max(-cap, min(cap, a))
    a -= s["k_x"] * x + s["k_v"] * v
    return (m_p + m_c) * a
