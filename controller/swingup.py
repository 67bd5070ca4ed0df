"""Energy-based swing-up of the pole from hanging (after Astrom and Furuta), with cart centring.

Used by the HIL loop before it hands over to the sliding-mode controller near
upright: :func:`swing_up_force`, a plain function of the sampled state, the
settings and the cart pole's masses and length, and :class:`EnergyTarget`, which
corrects its energy target pass by pass for a rig other than the model.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Mapping

__all__ = ["SWING_UP_SETTINGS", "OPTIONAL", "POSITIVE", "OVERSHOOT_RANGE", "EnergyTarget",
           "check_settings", "pole_energy", "swing_up_force"]

# The settings swing_up_force reads (those of OPTIONAL may be left out: 0), and
# what each means.
OPTIONAL = ("overshoot", "coast", "a_coast", "adapt")
SWING_UP_SETTINGS = {
    "v_pump": "cart speed the energy pump asks for [m/s]",
    "q_band": "width of the pump's reversal at the bottom, in q = -d(omega cos theta)/dt "
              "/ omega_n^2 [1]",
    "k_vel": "gain of the pump's speed loop [1/s]",
    "band": "share of the upright energy over which the pump tapers off",
    "overshoot": "share of the upright energy the target lies above it (friction)",
    "a_max": "cap of the pump's cart acceleration [m/s^2]",
    "a_kick": "cart acceleration that starts a swing from rest [m/s^2]",
    "omega_kick": "below this pole rate [rad/s] near hanging, the kick",
    "coast": "within this angle of upright [rad] the pump's cap is a_coast: the pole coasts",
    "a_coast": "cap of the pump's cart acceleration within coast of upright [m/s^2]",
    "adapt": "share of each pass's miss of upright taken off the overshoot (EnergyTarget)",
    "k_x": "cart centring: position gain [1/s^2]",
    "k_v": "cart centring: speed gain [1/s]",
}


# The settings the law divides by: > 0; every other one >= 0.
POSITIVE = ("band", "q_band")


def check_settings(settings: Mapping) -> dict:
    """A copy of swing-up ``settings`` (as floats) once each is one of
    :data:`SWING_UP_SETTINGS`, every one not in :data:`OPTIONAL` is there, and each is a
    finite real number >= 0 (> 0 for :data:`POSITIVE`; ``overshoot`` within
    :data:`OVERSHOOT_RANGE`); raises ValueError naming the first bad one and what is allowed."""
    if not isinstance(settings, Mapping):
        raise ValueError(f"swing-up settings {settings!r} are not allowed: give a mapping of "
                         f"{', '.join(SWING_UP_SETTINGS)}")
    for name in settings:
        if name not in SWING_UP_SETTINGS:
            raise ValueError(f"swing-up setting {name!r} is not allowed: choose from "
                             f"{', '.join(SWING_UP_SETTINGS)}")
    missing = [n for n in SWING_UP_SETTINGS if n not in OPTIONAL and n not in settings]
    if missing:
        raise ValueError(f"swing-up settings lack {', '.join(missing)}: each is needed")
    out = {}
    lo, hi = OVERSHOOT_RANGE
    for name, v in settings.items():
        allowed = (f"a number in [{lo:g}, {hi:g}]" if name == "overshoot" else
                   "a finite number > 0" if name in POSITIVE else "a finite number >= 0")
        try:
            f = float(v) if isinstance(v, numbers.Real) and not isinstance(v, bool) else None
        except (OverflowError, ValueError):
            f = None
        ok = f is not None and math.isfinite(f) and (
            lo <= f <= hi if name == "overshoot" else f > 0 if name in POSITIVE else f >= 0)
        if not ok:
            raise ValueError(f"swing-up setting {name}={v!r} is not allowed: {allowed} "
                             f"({SWING_UP_SETTINGS[name]})")
        out[name] = f
    return out


def pole_energy(theta: float, omega: float, m_p: float, L: float, g: float) -> float:
    """The pole's energy about the pivot [J]: ``(2/3) m_p L^2 omega^2 + m_p g L cos(theta)``.

    ``m_p g L`` upright at rest, ``-m_p g L`` hanging at rest (``theta`` from upright).
    """
    return (2.0 / 3.0) * m_p * L * L * omega * omega + m_p * g * L * math.cos(theta)


# The overshoot EnergyTarget may set. At the bottom, the model's energy of a pole (half length
# L') that just reaches upright is 2 L / L' - 1 of the upright energy: 1.5 for a pole 20 %
# shorter than the model, 0.67 for one 20 % longer; friction adds to it.
OVERSHOOT_RANGE = (-0.6, 1.0)


class EnergyTarget:
    """The swing-up's energy target, corrected pass by pass by how the pole arrives at upright.

    The pump's energy is the model's (:func:`pole_energy` with the nominal pole):
    on a rig whose pole is longer, lighter or more damped than the model, the
    pole reaches upright with energy to spare, or turns back short of it, pass
    after pass, and never enters the handover window. Each time the pole comes
    within ``coast`` of upright this measures the miss once, in the model's
    units of the upright energy: over the top, ``(2/3) L omega^2 / g`` too much
    (its kinetic share at upright); turned back at ``theta``, ``1 - cos(theta)``
    too little; and takes ``adapt`` times it off the overshoot (kept within
    :data:`OVERSHOOT_RANGE`). ``adapt = 0``: the overshoot stays as set. A sample
    exactly at upright (a quantized encoder's upright count) is on neither side: the
    next one decides.

    Parameters
    ----------
    settings : Mapping
        The swing-up's settings (``overshoot``, ``coast``, ``adapt``).
    L, g : float
        The model's pole half length [m] and gravity [m/s^2].

    Attributes
    ----------
    overshoot : float
        The overshoot the pump aims at now.
    misses : list of float
        Each pass's miss (positive: too much energy), in order.
    """

    def __init__(self, settings: Mapping, L: float, g: float):
        lo, hi = OVERSHOOT_RANGE
        self.overshoot = max(lo, min(hi, float(settings.get("overshoot", 0.0))))
        self.gain = float(settings.get("adapt", 0.0))
        self.zone = float(settings.get("coast", 0.0))
        self.ke_per_omega2 = 2.0 * L / (3.0 * g)
        self.misses: list[float] = []
        self._prev = None          # the previous (theta, omega) within the zone
        self._counted = False      # this pass's miss is in

    def update(self, theta: float, omega: float) -> float:
        """Take a sample of the pole (angle from upright [rad], rate [rad/s]); the overshoot.

        A sample that is not finite is no sample (the force refuses it,
        :func:`swing_up_force`)."""
        if not (math.isfinite(theta) and math.isfinite(omega)):
            return self.overshoot
        theta = math.remainder(theta, 2.0 * math.pi)
        if self.gain == 0.0 or abs(theta) >= self.zone:
            self._prev, self._counted = None, False      # out of the zone: a new pass next
            return self.overshoot
        if theta == 0.0:
            # On the upright count itself (a quantized encoder reads exactly 0, or -0.0):
            # on neither side, so the next sample tells whether the pole went over or
            # turned back. Taken as a side, a pole racing over the top read as turned
            # back at upright, a miss of 0, pass after pass on the real clock.
            return self.overshoot
        prev, self._prev = self._prev, (theta, omega)
        if prev is None or self._counted:
            return self.overshoot
        theta0, omega0 = prev
        if (theta0 < 0.0) != (theta < 0.0):
            miss = self.ke_per_omega2 * omega * omega     # over the top
        elif theta0 * omega0 < 0.0 <= theta * omega:
            miss = math.cos(theta) - 1.0                  # turned back
        else:
            return self.overshoot
        self._counted = True
        self.misses.append(miss)
        lo, hi = OVERSHOOT_RANGE
        self.overshoot = max(lo, min(hi, self.overshoot - self.gain * miss))
        return self.overshoot


def swing_up_force(theta: float, omega: float, x: float, v: float, settings: Mapping,
                   m_p: float, m_c: float, L: float, g: float,
                   overshoot: float | None = None) -> float:
    """The swing-up's force on the cart [N].

    Under eq. (29) ``dE/dt = m_p L omega cos(theta) xddot``; over a swing, by
    parts, the pole gains ``-m_p L`` times the integral of ``xdot d(omega
    cos(theta))/dt``. A rig's cart has a top speed (the IP02 at full voltage about
    1 m/s, less with more friction than calibrated), so the pump asks for a cart
    *speed*: ``v_ref = v_pump sat(shortfall) sat(q / q_band)`` with ``q = sin(theta)
    (omega^2 / omega_n^2 - cos(theta))``, ``-d(omega cos(theta))/dt / omega_n^2`` on
    the free pole (``omega_n^2 = 3 g / (4 L)``): the cart runs at ``v_pump`` and
    reverses as the pole passes the bottom, where ``omega cos(theta)`` is largest,
    which is the most energy a swing can gain at that speed. ``shortfall =
    (E_t - E) / (band E_up)``, ``E_t = (1 + overshoot) E_up``: full speed until ``E``
    is within ``band`` of the target, the other way above it. A speed loop
    ``k_vel (v_ref - v)`` follows ``v_ref``. (An acceleration pump, ``k omega
    cos(theta)``, reversed the cart at the pole's turning points, where ``omega``
    is 0: on the rig variants with more friction than calibrated it stalled 90 to
    120 deg short of upright.) From rest a fixed kick ``a_kick`` starts the swing.
    The acceleration is capped at ``a_max``, within ``coast`` of upright at
    ``a_coast`` (the pole coasts up on the energy it has, and the cart is not left
    running into the hands of the balancing law); then a PD term keeps the cart
    centred.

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
    overshoot : float, optional
        Instead of the settings' (:class:`EnergyTarget`'s).

    Returns
    -------
    float
        ``(m_p + m_c)`` times the cart acceleration asked for.

    Raises
    ------
    ValueError
        If the state or the overshoot is not finite (``theta`` may be any angle: it is
        taken modulo 2 pi).
    """
    s = settings
    if overshoot is None:
        overshoot = s.get("overshoot", 0.0)
    if not all(map(math.isfinite, (theta, omega, x, v, overshoot))):
        raise ValueError(f"no swing-up force for theta={theta!r}, omega={omega!r}, x={x!r}, "
                         f"v={v!r}, overshoot={overshoot!r}: each must be finite")
    theta = math.remainder(theta, 2.0 * math.pi)
    e = pole_energy(theta, omega, m_p, L, g)
    e_up = m_p * g * L
    if abs(omega) < s["omega_kick"] and e < -0.9 * e_up:
        a = s["a_kick"]
    else:
        shortfall = max(-1.0, min(1.0, ((1.0 + overshoot) * e_up - e) / (s["band"] * e_up)))
        q = math.sin(theta) * (omega * omega * 4.0 * L / (3.0 * g) - math.cos(theta))
        v_ref = s["v_pump"] * shortfall * max(-1.0, min(1.0, q / s["q_band"]))
        a = s["k_vel"] * (v_ref - v)
    cap = s["a_max"]
    if abs(theta) < s.get("coast", 0.0):
        cap = s.get("a_coast", 0.0)      # coasting up: no push that leaves the cart running
    a = max(-cap, min(cap, a))
    a -= s["k_x"] * x + s["k_v"] * v
    return (m_p + m_c) * a
