"""State estimators of the sampled loop: velocities from quantized encoder positions.

Two, selectable by name (:data:`ESTIMATORS`; ``cartpole hil --estimator NAME``,
the controller FMU's ``estimator`` parameter):

- ``difference``: :class:`FilteredDifference`, a first-order low pass of the
  difference (the HIL master's default, as before). At 1 kHz one pole count
  (1.53 mrad) is a 1.5 rad/s step of the raw difference; the low pass bounds the
  noise at the price of a lag of ``1 / (2 pi f_c)`` (4 ms at 40 Hz).
- ``kalman``: :class:`KinematicKalman`, a steady-state Kalman filter of a
  constant-acceleration model per axis (position, velocity, acceleration; white
  jerk), measurement noise the quantization's ``res^2 / 12`` plus the encoder
  noise a rig of this kind may have (:data:`NOISE_COUNTS`); the laws get its
  angle and position as well as its rates (the difference passes the samples
  on as they came). It needs no model of the rig and no force, so it serves
  every law, and its gain follows the sample period (the same design at 200 Hz
  and 1 kHz). Why this one and its jerk
  levels: ``python -m cartpole.studies.estimation`` measures the noise on ``S1``
  and the lag of each on the sim rig; the README's "LQR baseline and
  estimation" quotes it.

Why no robust exact differentiator: it is exact on smooth signals and passes the
quantization steps on almost unfiltered, straight into the switching term.
"""
from __future__ import annotations

import math

from .lqr import dare, transpose

__all__ = ["FilteredDifference", "KinematicKalman", "Estimated", "ESTIMATORS", "estimator_pair",
           "kalman_gain", "POLE_RAD_PER_COUNT", "CART_M_PER_COUNT", "JERK_POLE", "JERK_CART",
           "CUTOFF_HZ"]

# The rig's encoders (plant.rig.RigParams: Quanser IP02), the quanta the Kalman filter
# is designed for where no rig says otherwise (inside the controller FMU).
POLE_RAD_PER_COUNT = 2.0 * math.pi / 4096
CART_M_PER_COUNT = 22.75e-6
# Jerk levels of the Kalman filter's model [rad/s^3, m/s^3] (one sample's white jerk,
# standard deviation), from the study (cartpole.studies.estimation).
JERK_POLE = 500.0
JERK_CART = 50.0
# The encoder noise the filter is designed for [counts]: issue 14's bound for a rig of this
# kind (the master cannot know a rig's own). Designed for quantization alone (0), the filter
# follows every count and the force chatters: README, "LQR baseline and estimation".
NOISE_COUNTS = 2
CUTOFF_HZ = 40.0                 # the filtered difference's default cut-off


class FilteredDifference:
    """Velocity from a quantized position: a first-order low-pass of the difference.

    ``v_k = v_{k-1} + a (dq/dt - v_{k-1})`` with ``a = 1 - exp(-2 pi f_c dt)``,
    ``dt`` the real time elapsed between two samples (a late sample is weighed
    by its own interval). The exact discretization of the low pass
    ``tau dv/dt = dq/dt - v``, ``tau = 1 / (2 pi f_c)``: DC gain 1 (a ramp of
    slope ``c`` gives ``v -> c``) and a step of the velocity reaches
    ``1 - 1/e`` of its size after ``tau``, whatever the sample period.

    Parameters
    ----------
    cutoff_hz : float
        The cut-off frequency ``f_c`` [Hz], > 0.

    Attributes
    ----------
    v : float
        The latest estimate (0 before two samples).
    position : float
        The position the law gets: the latest sample as it came (None before one).
    """

    def __init__(self, cutoff_hz: float = CUTOFF_HZ):
        self.w = 2.0 * math.pi * cutoff_hz
        self.q = None
        self.t = None
        self.v = 0.0

    @property
    def position(self):
        return self.q

    def update(self, q: float, t: float) -> float:
        """Take the position ``q`` sampled at ``t`` [s]; return the velocity estimate.

        A sample no later than the previous one moves the stored position only.
        """
        if self.q is not None and t > self.t:
            dt = t - self.t
            a = 1.0 - math.exp(-self.w * dt)
            self.v += a * ((q - self.q) / dt - self.v)
        self.q, self.t = q, t
        return self.v

    def get_state(self) -> tuple:
        has = self.q is not None
        return (self.q if has else 0.0, self.t if has else 0.0, self.v, 1.0 if has else 0.0)

    def set_state(self, state) -> None:
        q, t, self.v, has = (float(s) for s in state)
        self.q, self.t = (q, t) if has else (None, None)


def _model(Ts: float):
    """Constant acceleration over ``Ts``: ``(A, G, C)``, ``G`` one sample's jerk."""
    A = [[1.0, Ts, Ts * Ts / 2.0], [0.0, 1.0, Ts], [0.0, 0.0, 1.0]]
    G = [[Ts ** 3 / 6.0], [Ts * Ts / 2.0], [Ts]]
    return A, G, [[1.0, 0.0, 0.0]]


def measurement_variance(resolution: float, noise_counts: int = 0) -> float:
    """The variance of one encoder reading [unit^2]: its quantization, ``resolution^2 / 12``,
    plus a whole number of counts of noise drawn uniformly from ``-noise_counts ..
    noise_counts`` (variance ``n (n + 1) / 3`` counts^2, the sim rig's encoder noise)."""
    n = noise_counts
    return resolution * resolution * (1.0 / 12.0 + n * (n + 1) / 3.0)


def kalman_gain(Ts: float, jerk: float, resolution: float, noise_counts: int = 0):
    """The steady-state gain of :class:`KinematicKalman` and its predicted covariance.

    Parameters
    ----------
    Ts : float
        Sample period [s].
    jerk : float
        Standard deviation of one sample's white jerk [unit/s^3].
    resolution : float
        The encoder's quantum [unit].
    noise_counts : int
        The encoder noise designed for [counts]; the measurement noise is
        :func:`measurement_variance`.

    Returns
    -------
    M : list of 3 floats
        The filter gain: ``x_k = x_k^- + M (y_k - x_k^-[0])``.
    P : 3x3 list
        The a priori covariance (the DARE's solution). python-control's ``dlqe``
        returns ``L = A M`` and the same ``P`` (tests/control/test_estimators.py).
    """
    A, G, C = _model(Ts)
    Q = [[jerk * jerk * a[0] * b[0] for b in G] for a in G]
    R = [[measurement_variance(resolution, noise_counts)]]
    P = dare(transpose(A), transpose(C), Q, R)
    s = P[0][0] + R[0][0]                 # C P C' + R, C = (1, 0, 0)
    return [P[i][0] / s for i in range(3)], P


class KinematicKalman:
    """Velocity from a quantized position: a steady-state Kalman filter, constant acceleration.

    Predict ``x^- = A x`` over the sample period (``n`` periods for a sample ``n``
    periods after the last: a missed sample is bridged), correct ``x = x^- + M (q -
    x^-[0])`` with the steady-state gain of :func:`kalman_gain`. The first sample
    sets the position, velocity and acceleration 0.

    Parameters
    ----------
    Ts : float
        The design sample period [s], > 0.
    jerk : float
        One sample's white jerk, standard deviation [unit/s^3], > 0.
    resolution : float
        The encoder's quantum [unit], > 0.
    noise_counts : int
        The encoder noise designed for [counts] (:func:`measurement_variance`).

    Attributes
    ----------
    v : float
        The latest velocity estimate (0 before the first sample).
    position : float
        The position the law gets: the filter's estimate (None before a sample).
    """

    def __init__(self, Ts: float, jerk: float, resolution: float,
                 noise_counts: int = NOISE_COUNTS):
        self.Ts = Ts
        self.M = kalman_gain(Ts, jerk, resolution, noise_counts)[0]
        self.x = None
        self.t = None
        self.v = 0.0

    def update(self, q: float, t: float) -> float:
        """Take the position ``q`` sampled at ``t`` [s]; return the velocity estimate."""
        if self.x is None:
            self.x, self.t = [q, 0.0, 0.0], t
            return self.v
        n = max(1, int(round((t - self.t) / self.Ts)))
        p, v, a = self.x
        for _ in range(n):
            p, v = p + self.Ts * v + 0.5 * self.Ts * self.Ts * a, v + self.Ts * a
        e = q - p
        m = self.M
        self.x = [p + m[0] * e, v + m[1] * e, a + m[2] * e]
        self.t = t
        self.v = self.x[1]
        return self.v

    @property
    def position(self):
        return None if self.x is None else self.x[0]

    def get_state(self) -> tuple:
        has = self.x is not None
        return (*(self.x if has else (0.0, 0.0, 0.0)), self.t if has else 0.0, self.v,
                1.0 if has else 0.0)

    def set_state(self, state) -> None:
        *x, t, self.v, has = (float(s) for s in state)
        self.x, self.t = (list(x), t) if has else (None, None)


ESTIMATORS = ("difference", "kalman")


def estimator_pair(name: str, Ts: float, res_pole: float = POLE_RAD_PER_COUNT,
                   res_cart: float = CART_M_PER_COUNT, cutoff_pole_hz: float = CUTOFF_HZ,
                   cutoff_cart_hz: float = CUTOFF_HZ, noise_counts: int = NOISE_COUNTS):
    """``(pole, cart)`` estimators of the name ``name`` (:data:`ESTIMATORS`); the Kalman
    filters designed for ``noise_counts`` of encoder noise on both encoders.

    Raises
    ------
    ValueError
        Naming the bad name and the names allowed.
    """
    if name == "difference":
        return FilteredDifference(cutoff_pole_hz), FilteredDifference(cutoff_cart_hz)
    if name == "kalman":
        return (KinematicKalman(Ts, JERK_POLE, res_pole, noise_counts),
                KinematicKalman(Ts, JERK_CART, res_cart, noise_counts))
    raise ValueError(f"estimator={name!r} is not allowed: choose one of {', '.join(ESTIMATORS)}")


class Estimated:
    """A law that estimates its velocities from the angle and the position it is given.

    Sample ``k`` is taken at ``k Ts``; ``step(theta, omega, x, v)`` ignores ``omega``
    and ``v`` and passes the estimates of :func:`estimator_pair` to the law.
    Everything else (``p``, the diagnostics) is the law's.

    Parameters
    ----------
    law : controller law
    name : str
        A name of :data:`ESTIMATORS`.
    """

    def __init__(self, law, name: str):
        self.law = law
        self.name = name
        self.reset()

    def __getattr__(self, attr):
        return getattr(self.law, attr)

    def reset(self) -> None:
        self.law.reset()
        self.pole, self.cart = estimator_pair(self.name, self.law.p.Ts)
        self.k = 0

    def step(self, x1, x2, x3, x4):
        t = self.k * self.law.p.Ts
        omega, v = self.pole.update(x1, t), self.cart.update(x3, t)
        # The filtered angle and position too; a fault leaves the estimators moved: latched.
        u = self.law.step(self.pole.position, omega, self.cart.position, v)
        self.k += 1
        return u

    def get_state(self):
        pole, cart = self.pole.get_state(), self.cart.get_state()
        return (*self.law.get_state(), *pole, *cart, float(self.k), float(len(pole)))

    def set_state(self, state) -> None:
        state = tuple(state)
        n = int(state[-1])
        law_state = state[:-2 - 2 * n]
        self.law.set_state(law_state)
        self.pole.set_state(state[len(law_state):len(law_state) + n])
        self.cart.set_state(state[len(law_state) + n:-2])
        self.k = int(state[-2])
