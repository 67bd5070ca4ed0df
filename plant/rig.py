"""Physics of a realistic cart-pole rig: eq. (29) plus what hardware adds.

A DC motor and amplifier drive the cart (volts to force, back-EMF), viscous and
Coulomb friction act on it, the track ends at hard stops with limit switches
before them, incremental encoders quantize both positions, a 12-bit +-10 V DAC
quantizes and saturates the command, the sampling instants jitter, and the
command computed at one sample takes effect at the next.

The figures (``RigParams`` defaults) and where they come from:

- pole and cart: the Quanser IP02 cart (``m_c = 0.94 kg``) with its long
  pendulum (``m_p = 0.230 kg``, half length ``L = 0.3302 m``; IP02 user manual).
  The paper's pole (50 g, 1 m) cannot be swung up within a 0.8 m track by
  this motor: keeping it in the track needs ~0.8 m/s of cart speed at its 3.8
  rad/s swing, which the motor's back-EMF and friction eat (measured with the
  sim rig: the energy stalls near 90 degrees with the amplifier saturated);
- motor, gearbox and pinion: the Quanser IP02 cart (IP02 user manual): motor
  torque and back-EMF constants ``Kt = Km = 7.68e-3``, armature resistance
  ``Rm = 2.6 ohm``, gear ratio ``Kg = 3.71``, pinion radius ``r = 6.35 mm``,
  efficiencies ``eta_g = 0.90`` and ``eta_m = 0.69``; hence 1.07 N per volt at
  standstill and a back-EMF damping of 4.81 N s/m;
- viscous friction of the cart ``B_eq = 5.4 N s/m`` (IP02 manual) and of the pole
  pivot ``B_p = 0.0024 N m s/rad`` (IP02 pendulum); Coulomb friction 0.4 N is our
  assumption (not in the manual; typical of belt- or rack-driven carts);
- track: hard stops at +-0.40 m, limit switches at +-0.38 m (the IP02 track is
  about 1 m long);
- encoders: 4096 counts per revolution on the pole (1.53 mrad), 22.75 um per
  count on the cart (IP02 cart encoder through its pinion);
- DAC: 12 bits over +-10 V (4.88 mV), amplifier gain 1;
- sample jitter: Gaussian, sigma 20 us, clipped at 100 us (our assumption for a
  soft real-time Linux DAQ node).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from .model import CartPoleParams, drift_and_gain, rk4_step


@dataclass(frozen=True)
class MotorParams:
    """DC motor, gearbox and pinion of the cart (Quanser IP02)."""

    Kt: float = 7.68e-3      # torque constant [N m/A]
    Km: float = 7.68e-3      # back-EMF constant [V s/rad]
    Rm: float = 2.6          # armature resistance [ohm]
    Kg: float = 3.71         # gear ratio
    r: float = 6.35e-3       # pinion radius [m]
    eta_g: float = 0.90      # gearbox efficiency
    eta_m: float = 0.69      # motor efficiency
    amp_gain: float = 1.0    # amplifier gain [V/V]

    @property
    def force_per_volt(self) -> float:
        """Cart force per motor volt at standstill [N/V]."""
        return self.eta_g * self.Kg * self.eta_m * self.Kt / (self.Rm * self.r)

    @property
    def back_emf_damping(self) -> float:
        """Cart force per cart speed from the back-EMF [N s/m]."""
        return (self.eta_g * self.Kg ** 2 * self.eta_m * self.Kt * self.Km
                / (self.Rm * self.r ** 2))

    def force(self, volts: float, v: float) -> float:
        """Force on the cart [N] for a DAC voltage and a cart speed."""
        return self.force_per_volt * self.amp_gain * volts - self.back_emf_damping * v


@dataclass(frozen=True)
class CalibratedMotor:
    """A motor known by what a bench measures (``cartpole rig-check``, a rig file), with the
    interface of :class:`MotorParams`.

    Attributes
    ----------
    force_per_volt : float
        Cart force per motor volt at standstill [N/V].
    back_emf_damping : float
        Cart force per cart speed from the back-EMF [N s/m].
    amp_gain : float
        Amplifier gain [V/V].
    """

    force_per_volt: float = MotorParams().force_per_volt
    back_emf_damping: float = MotorParams().back_emf_damping
    amp_gain: float = 1.0

    def force(self, volts: float, v: float) -> float:
        """Force on the cart [N] for a DAC voltage and a cart speed."""
        return self.force_per_volt * self.amp_gain * volts - self.back_emf_damping * v


@dataclass(frozen=True)
class RigParams:
    """All figures of the rig; see the module docstring for their sources."""

    cart_pole: CartPoleParams = field(
        default_factory=lambda: CartPoleParams(m_p=0.230, m_c=0.94, L=0.3302, g=9.81))
    motor: MotorParams | CalibratedMotor = field(default_factory=MotorParams)
    B_eq: float = 5.4                 # cart viscous friction [N s/m]
    F_coulomb: float = 0.4            # cart Coulomb friction [N]
    v_coulomb: float = 1e-3           # speed over which Coulomb friction builds up [m/s]
    B_p: float = 0.0024               # pole pivot viscous friction [N m s/rad]
    track_end: float = 0.40           # hard stops at +-track_end [m]
    limit_switch: float = 0.38        # limit switches at +-limit_switch [m]
    pole_counts_per_rev: int = 4096
    cart_m_per_count: float = 22.75e-6
    dac_bits: int = 12
    dac_range: float = 10.0           # +-volts
    jitter_sigma: float = 20e-6       # [s]
    jitter_max: float = 100e-6        # [s]
    substep: float = 2.5e-4           # RK4 step of the physics [s]

    @property
    def pole_rad_per_count(self) -> float:
        return 2.0 * math.pi / self.pole_counts_per_rev

    @property
    def max_force(self) -> float:
        """The largest force [N]: full DAC voltage through the amplifier, at standstill."""
        return self.dac_range * self.motor.force_per_volt * self.motor.amp_gain

    @property
    def dac_levels(self) -> int:
        return 2 ** self.dac_bits - 1


def dac_code(volts: float, p: RigParams) -> int:
    """The DAC code for a voltage: saturated to +-range, rounded to the nearest level."""
    v = max(-p.dac_range, min(p.dac_range, volts))
    return int(round((v + p.dac_range) / (2.0 * p.dac_range) * p.dac_levels))


def dac_volts(code: int, p: RigParams) -> float:
    """The voltage a DAC code puts out."""
    return code * 2.0 * p.dac_range / p.dac_levels - p.dac_range


def zero_code(p: RigParams) -> int:
    """The code nearest 0 V (a 12-bit bipolar DAC has no exact zero: +-2.4 mV)."""
    return dac_code(0.0, p)


class RigPhysics:
    """The rig's continuous physics, advanced in fixed RK4 substeps.

    State ``(x1, x2, x3, x4)`` as in eq. (29): pole angle from upright, its rate,
    cart position, cart velocity. ``volts`` is the amplifier input (the DAC
    output); ``armed = False`` disables the amplifier: no motor force, and the
    cart coasts against friction alone.
    """

    def __init__(self, params: RigParams = RigParams(), x0=(-math.pi, 0.0, 0.0, 0.0)):
        self.p = params
        self.x = list(x0)
        self.t = 0.0
        self.volts = 0.0
        self.armed = False
        self.end_stop_hits = 0

    def accelerations(self, x1, x2, x3, x4):
        p = self.p
        cp = p.cart_pole
        f01, b1, f02, b2 = drift_and_gain(x1, x2, cp)
        motor = p.motor.force(self.volts, x4) if self.armed else 0.0
        q_x = motor - p.B_eq * x4 - p.F_coulomb * math.tanh(x4 / p.v_coulomb)
        q_theta = -p.B_p * x2
        # Generalized forces in eq. (29)'s Lagrangian form: the cart force enters
        # through b1, b2; the pivot torque through m_t/(m_p L^2 D) and b1.
        k_theta = b2 * 3.0 * cp.m_t / (4.0 * cp.m_p * cp.L * cp.L)
        return f01 + b1 * q_x + k_theta * q_theta, f02 + b2 * q_x + b1 * q_theta

    def advance(self, dt: float) -> None:
        """Advance by ``dt`` seconds (any length: whole substeps plus a remainder)."""
        remaining = dt
        while remaining > 1e-12:
            h = min(self.p.substep, remaining)
            self._rk4(h)
            remaining -= h
        self.t += dt

    def _rhs(self, t, x1, x2, x3, x4):
        return self.accelerations(x1, x2, x3, x4)     # time-invariant: t unused

    def _rk4(self, h):
        x1, x2, x3, x4 = rk4_step(self._rhs, self.t, *self.x, h)
        end = self.p.track_end
        if abs(x3) > end and x3 * x4 > 0.0:
            # Inelastic hit on a hard stop: the cart stops, the pole takes the impulse.
            dv = -x4
            cp = self.p.cart_pole
            x2 += 3.0 * math.cos(x1) * dv / (4.0 * cp.L)
            if abs(dv) > 1e-3:
                self.end_stop_hits += 1   # an impact, not the cart resting on the stop
            x4 = 0.0
            x3 = math.copysign(end, x3)
        self.x = [x1, x2, x3, x4]

    def limit_switches(self):
        """``(left, right)``: the cart is at or beyond a limit switch."""
        x3 = self.x[2]
        return x3 <= -self.p.limit_switch, x3 >= self.p.limit_switch


class Encoders:
    """Incremental quadrature encoders: counts since :meth:`home`.

    ``home`` zeroes both counters, with the pole hanging at rest and the cart
    where it stands; so the pole angle from upright is ``-pi + counts * res``,
    wrapped to ``(-pi, pi]``.
    """

    def __init__(self, params: RigParams):
        self.p = params
        self.pole_home = -math.pi     # physical angles where the counters read 0
        self.cart_home = 0.0

    def home(self, x) -> None:
        """Zero both counters at the state ``x`` (the pole assumed hanging at rest)."""
        self.pole_home = x[0]
        self.cart_home = x[2]

    def counts(self, x):
        p = self.p
        pole = int(math.floor((x[0] - self.pole_home) / p.pole_rad_per_count + 0.5))
        cart = int(math.floor((x[2] - self.cart_home) / p.cart_m_per_count + 0.5))
        return pole, cart

    def si(self, pole_counts: int, cart_counts: int):
        """Pole angle from upright [rad, (-pi, pi]] and cart position [m] from counts."""
        p = self.p
        theta = math.remainder(-math.pi + pole_counts * p.pole_rad_per_count, 2.0 * math.pi)
        return theta, cart_counts * p.cart_m_per_count


def jitter(rng: random.Random, p: RigParams) -> float:
    """One sampling-instant offset [s]."""
    return max(-p.jitter_max, min(p.jitter_max, rng.gauss(0.0, p.jitter_sigma)))
