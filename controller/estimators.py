"""State estimators of the sampled loop: velocities from quantized encoder positions.

Two per axis, selectable by name (:data:`ESTIMATORS`; ``cartpole hil --estimator NAME``,
the controller FMU's ``estimator`` parameter), and one of the whole cart pole that the
HIL master adds (:data:`MASTER_ESTIMATORS`):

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
  and the lag of each on the sim rig; docs/explanation/
  lqr-estimation.md quotes it.

- ``model``: :class:`ForceModelKalman`, a steady-state Kalman filter of eq. (29)
  linearized at upright with the force the master applied as its input and a force
  bias as a fifth state (what friction and the model's errors add). It predicts the
  motion from the force, so it can trust the encoders far less than the kinematic
  filter without lagging: on the sim rig with 2 counts of encoder noise it cuts the
  force's RMS above 2 Hz from 0.8 N to under 0.2 N (docs/chattering.md). Only the
  master knows the force applied, so the FMU does not offer it; it serves near
  upright (:data:`MODEL_WINDOW_DEG`), the kinematic filter elsewhere.

Why no robust exact differentiator: it is exact on smooth signals and passes the
quantization steps on almost unfiltered, straight into the switching term.
"""
from __future__ import annotations

import math

from .lqr import dare, linearize, matmul, solve, transpose, zoh

__all__ = ["FilteredDifference", "KinematicKalman", "Estimated", "ESTIMATORS", "estimator_pair",
           "kalman_gain", "POLE_RAD_PER_COUNT", "CART_M_PER_COUNT", "JERK_POLE", "JERK_CART",
           "CUTOFF_HZ", "MASTER_ESTIMATORS", "ForceModelKalman", "model_kalman_gain", "MODEL_NOISE",
           "MODEL_WINDOW_DEG"]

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
# follows every count and the force chatters: docs/explanation/lqr-estimation.md.
NOISE_COUNTS = 2
CUTOFF_HZ = 40.0                 # the filtered difference's default cut-off
# The model filter's process noise, white in continuous time [unit/s/sqrt(s)]: what moves the
# pole's rate and the cart's speed besides the model (the variants' +-20 % masses), and the
# force bias's random walk (friction). One sample's standard deviation is this * sqrt(Ts),
# so the design is the same at 200 Hz and 1 kHz. From the chattering study's sweep
# (docs/chattering.md): ten times more follows the noise, ten times less lags a
# Coulomb-friction reversal.
MODEL_NOISE = {"omega": 0.063, "v": 0.0063, "force": 0.16}
# Within this angle of upright the model filter serves (its model is eq. (29) linearized
# there: at 30 deg sin differs from its argument by 4.5 %); beyond, the kinematic filter.
MODEL_WINDOW_DEG = 30.0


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
# What the HIL master offers: those, and the model filter, which needs the force applied.
MASTER_ESTIMATORS = (*ESTIMATORS, "model")


def model_kalman_gain(Ts: float, m_p: float, m_c: float, L: float, g: float,
                      res_pole: float, res_cart: float, noise_counts: int = NOISE_COUNTS,
                      noise: dict = MODEL_NOISE):
    """The design of :class:`ForceModelKalman`: ``(Ad, Bd, M)``.

    The state is ``(theta, omega, x, v, d)``, ``d`` a force on the cart besides the one
    applied; ``Ad``, ``Bd`` eq. (29) linearized at upright
    (:func:`controller.lqr.linearize`), ``d`` entering as the force does, held over
    ``Ts`` (zero-order hold); ``M`` (5x2) the steady-state gain on ``(theta, x)``, from the
    DARE with the measurement noise of :func:`measurement_variance` on each encoder and
    ``noise`` (:data:`MODEL_NOISE`) on ``omega``, ``v`` and ``d``.
    """
    A, B = linearize(m_p, m_c, L, g)
    Aa = [row + [B[i][0]] for i, row in enumerate(A)] + [[0.0] * 5]
    Ad, Bd = zoh(Aa, [[b[0]] for b in B] + [[0.0]], Ts)
    C = [[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0]]
    q = [0.0, noise["omega"], 0.0, noise["v"], noise["force"]]
    Q = [[(q[i] * q[i] * Ts if i == j else 0.0) for j in range(5)] for i in range(5)]
    R = [[measurement_variance(res_pole, noise_counts), 0.0],
         [0.0, measurement_variance(res_cart, noise_counts)]]
    P = dare(transpose(Ad), transpose(C), Q, R)
    PCt = matmul(P, transpose(C))
    S = [[a + b for a, b in zip(ra, rb)] for ra, rb in zip(matmul(C, PCt), R)]
    M = transpose(solve(S, transpose(PCt)))         # P C' S^-1 (S symmetric)
    return Ad, [b[0] for b in Bd], M


class ForceModelKalman:
    """The cart pole's state from its encoders and the force applied: eq. (29) near upright.

    Each sample: the force that acted over the last period (:meth:`applied` fed it,
    ``delay_samples`` periods late, as the rig's DAC takes it) drives the prediction,
    then ``(theta, x)`` correct it with the gain of :func:`model_kalman_gain`. A sample
    more than :data:`MODEL_WINDOW_DEG` from upright, or the first, restarts it from the
    caller's estimate (the kinematic filter's): it returns None then.

    Parameters
    ----------
    Ts : float
        The sample period [s].
    cart_pole : plant.model.CartPoleParams-like
        ``m_p``, ``m_c``, ``L``, ``g`` of the rig as calibrated.
    res_pole, res_cart : float
        The encoders' quanta [rad, m].
    noise_counts : int
        The encoder noise designed for [counts].
    delay_samples : int
        Periods between writing a force and its reaching the cart (the rig's; 0: at once).
    """

    def __init__(self, Ts: float, cart_pole, res_pole: float, res_cart: float,
                 noise_counts: int = NOISE_COUNTS, delay_samples: int = 1):
        self.Ad, self.Bd, self.M = model_kalman_gain(
            Ts, cart_pole.m_p, cart_pole.m_c, cart_pole.L, cart_pole.g, res_pole, res_cart,
            noise_counts)
        self.delay = int(delay_samples)
        self.window = math.radians(MODEL_WINDOW_DEG)
        self.z = None
        self.forces = []

    def applied(self, force: float) -> None:
        """The force [N] on the cart written this period (the master's, back-EMF removed)."""
        self.forces.append(force)
        del self.forces[:-(self.delay + 1)]

    def update(self, theta: float, x: float, start) -> tuple | None:
        """Take the sampled ``theta`` [rad, 0 upright] and ``x`` [m]; return ``(theta,
        omega, x, v)``, or None (outside the window, or restarted from ``start``, the
        caller's ``(theta, omega, x, v)``)."""
        if abs(theta) > self.window:
            self.z = None
            return None
        if self.z is None:
            self.z = [*start, 0.0]
            return None
        f = self.forces[0] if len(self.forces) > self.delay else 0.0
        z, Ad, Bd = self.z, self.Ad, self.Bd
        zp = [sum(a * b for a, b in zip(row, z)) + bd * f for row, bd in zip(Ad, Bd)]
        e0, e1 = theta - zp[0], x - zp[2]
        self.z = [p + m0 * e0 + m1 * e1 for p, (m0, m1) in zip(zp, self.M)]
        return tuple(self.z[:4])

    def get_state(self) -> tuple:
        has = self.z is not None
        forces = [0.0] * (self.delay + 1 - len(self.forces)) + list(self.forces)
        return (*(self.z if has else [0.0] * 5), 1.0 if has else 0.0, *forces,
                float(len(self.forces)))

    def set_state(self, state) -> None:
        state = [float(v) for v in state]
        self.z = state[:5] if state[5] else None
        n = int(state[-1])
        self.forces = state[6:-1][len(state) - 7 - n:] if n else []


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
