"""The four sampled sliding-mode control laws (docs/reading.md, "Control laws").

All share the equivalent-control part

    u = -(1/b1) [ lambda1 gamma1 |x1 - z|^(gamma1 - 1) (x2 - zdot) + f01 + R ]

and differ in the reaching term ``R`` and its integrators. One call to
:meth:`SlidingModeController.step` is one sample: the force it returns uses the
integrators from before that sample's forward-Euler update.
"""
from __future__ import annotations

import math
from dataclasses import replace

from .estimators import Estimated
from .lqr import LQR
from .measurement import ControllerFault, measurement_fault
from .params import TUNABLE_GAINS, ControllerParams, law_params, preset
from .surfaces import sat, sign, sliding_surfaces

try:
    from ..plant.model import drift_and_gain   # bundled: <lib>.controller beside <lib>.plant
except ImportError:
    from plant.model import drift_and_gain     # the repo: top-level packages


class SlidingModeController:
    """Base of the four laws: surfaces, equivalent control and explicit state.

    Parameters
    ----------
    params : ControllerParams, optional
        Defaults to the paper preset of the class's method.
    model : callable, optional
        ``model(x1, x2, plant_params) -> (f01, b1, ...)``, the nominal plant
        the law cancels; defaults to :func:`plant.drift_and_gain` (eq. 29).
    **overrides
        Constants replacing the preset's (only without ``params``).

    Attributes
    ----------
    u, S1, S2, z, zdot, beta, w : float
        Diagnostics of the last sample; ``beta`` and ``w`` are the
        integrators as updated by it.
    """

    method: str = ""
    # The law divides by b1 ~ cos(x1): refuse angles within ~0.06 deg of horizontal.
    COS_MIN = 1e-3

    def __init__(self, params: ControllerParams | None = None, model=None, **overrides):
        self.p = params = law_params(self.method, type(self).__name__, params, overrides)
        self._model = drift_and_gain if model is None else model
        self._nominal = _NominalPlant(params)
        self.reset()

    def reset(self) -> None:
        """Integrators and memory back to their start (``beta = w = 0``, no previous ``z``)."""
        self.beta = 0.0
        self.w = 0.0
        self._z_prev = None
        self.u = self.S1 = self.S2 = self.z = self.zdot = 0.0
        # The low pass on zdot: its weight on a new difference (1: unfiltered).
        fc = self.p.zdot_cutoff
        self._zdot_gain = 1.0 if fc == 0.0 else -math.expm1(-2.0 * math.pi * fc * self.p.Ts)

    def get_state(self):
        """The whole internal state as a tuple of floats (restorable bit for bit)."""
        has_prev = self._z_prev is not None
        return (self.beta, self.w, self._z_prev if has_prev else 0.0, 1.0 if has_prev else 0.0,
                self.u, self.S1, self.S2, self.z, self.zdot)

    def set_state(self, state) -> None:
        """Restore a tuple from :meth:`get_state`."""
        (self.beta, self.w, z_prev, has_prev, self.u, self.S1, self.S2, self.z,
         self.zdot) = (float(v) for v in state)
        self._z_prev = z_prev if has_prev else None

    def _zdot(self, z: float) -> float:
        """This sample's ``zdot``: the difference of ``z`` over the sample (0 at the first),
        through the low pass of ``zdot_cutoff`` (its state: the last ``zdot``)."""
        if self._z_prev is None:
            return 0.0
        difference = (z - self._z_prev) / self.p.Ts
        if self._zdot_gain == 1.0:
            return difference
        return self.zdot + self._zdot_gain * (difference - self.zdot)

    def reaching(self, S1: float) -> float:
        """The reaching term ``R`` with the current integrators."""
        raise NotImplementedError

    def adapt(self, S1: float) -> None:
        """Forward-Euler update of the integrators over one sample."""

    def condition(self, R: float) -> None:
        """The force was clipped to ``u_max``: ``R`` is the reaching term it delivers.

        Called between :meth:`reaching` and :meth:`adapt`; the paper's laws ignore it
        (their integrators wind up), the implicit super-twisting law conditions on it.
        """

    def step(self, x1: float, x2: float, x3: float, x4: float) -> float:
        """One sample: the force [N] for the measured state.

        Raises
        ------
        ControllerFault
            If a measurement is not finite or the law is singular
            (``|cos x1| < COS_MIN``); the internal state is then left unchanged.
        """
        isfinite = math.isfinite
        if not (isfinite(x1) and isfinite(x2) and isfinite(x3) and isfinite(x4)):
            self._fault(x1, x2, x3, x4)
        if abs(math.cos(x1)) < self.COS_MIN:
            self._fault(x1, x2, x3, x4)
        p = self.p
        S1, S2, z = sliding_surfaces(x1, x2, x3, x4, p)
        zdot = self._zdot(z)
        f01, b1 = self._model(x1, x2, self._nominal)[:2]
        ae = abs(x1 - z)
        if ae < p.eps:
            ae = p.eps
        a = p.lambda1 * p.gamma1 * ae ** (p.gamma1 - 1.0) * (x2 - zdot) + f01
        u = -(a + self.reaching(S1)) / b1
        if not isfinite(u):
            raise ControllerFault(f"no finite force at theta={x1!r}, omega={x2!r}, x={x3!r}, "
                                  f"v={x4!r}: u={u!r}")
        if p.u_max and abs(u) > p.u_max:
            u = math.copysign(p.u_max, u)
            self.condition(-u * b1 - a)
        self.adapt(S1)
        self._z_prev = z
        self.u, self.S1, self.S2, self.z, self.zdot = u, S1, S2, z, zdot
        return u

    def _fault(self, *x):
        measurement_fault(x, f"the law divides by b1 ~ cos(theta), so |cos(theta)| must be "
                             f">= {self.COS_MIN}")


class _NominalPlant:
    """The controller's nominal plant constants, shaped like ``plant.CartPoleParams``."""

    __slots__ = ("m_p", "m_c", "L", "g")

    def __init__(self, p: ControllerParams):
        self.m_p, self.m_c, self.L, self.g = p.m_p, p.m_c, p.L, p.g


class _BoundaryLayer(SlidingModeController):
    def reaching(self, S1):
        return self.p.K * sat(S1 / self.p.phi1)


class DSMC(_BoundaryLayer):
    """Decoupled SMC of ref. [57]: linear surfaces, ``R = K sat(S1/phi1)``."""

    method = "dsmc"


class DTSMC(_BoundaryLayer):
    """Decoupled terminal SMC of ref. [23]: ``R = K sat(S1/phi1)``."""

    method = "dtsmc"


class ADTSMC(SlidingModeController):
    """Adaptive DTSMC (eqs. 9-11, Remark 2).

    ``R = beta sat(S1/phi1) + K sat(S1/phi2)``, ``betadot = kappa1 |S1|``.
    """

    method = "adtsmc"

    def reaching(self, S1):
        p = self.p
        return self.beta * sat(S1 / p.phi1) + p.K * sat(S1 / p.phi2)

    def adapt(self, S1):
        self.beta += self.p.Ts * self.p.kappa1 * abs(S1)


def implicit_super_twisting(S: float, v: float, L1: float, k2: float, Ts: float):
    """One backward-Euler step of the super-twisting system, in closed form.

    Solves ``S+ = S + Ts (-L1 |S+|^(1/2) sign(S+) + v - Ts k2 xi)`` for ``S+``
    with ``xi`` in the set-valued ``Sgn(S+)``: the implicit discretization of
    ``Sdot = -L1 |S|^(1/2) sign(S) + v``, ``vdot = -k2 sign(S)`` (Brogliato,
    Polyakov, Efimov, IEEE TAC 2020). Where ``|S + Ts v| <= Ts^2 k2`` the answer
    is ``S+ = 0`` with ``|xi| <= 1``: the sign is replaced by a continuous value,
    which is what removes the discretization chattering.

    Returns
    -------
    S_next, xi : float
    """
    q = S + Ts * v
    a = Ts * Ts * k2
    if abs(q) <= a:
        return 0.0, q / a
    c = abs(q) - a
    b = Ts * L1
    root = 2.0 * c / (b + math.sqrt(b * b + 4.0 * c))       # sqrt|S+|, cancellation-free
    return math.copysign(root * root, q), math.copysign(1.0, q)


class ASTDTSMC(SlidingModeController):
    """Adaptive super-twisting DTSMC (eqs. 16, 28), errata E2 and E3 applied.

    ``R = L1 |S1|^(1/2) sign(S1) + w + beta``, ``wdot = +L2 sign(S1)``,
    ``betadot = sign(S1) / Gamma``; ``w`` and ``beta`` integrate the same sign, so
    the super-twisting integral gain is ``k2 = L2 + 1/Gamma`` and ``W = w + beta``
    its integral state. With the equivalent control in place, ``S1dot = -R + d``
    (``d``: what the nominal model misses).

    ``discretization='explicit'`` (the paper preset): forward Euler; sample ``k``
    uses ``W_k`` and ``sign(S1_k)``.

    ``'implicit'``: :func:`implicit_super_twisting` on ``S1`` with the
    super-twisting state ``v = d_hat - W``, where ``d_hat`` blends ``W`` with the
    ``d`` that acted over the last sample, ``(S1_k - S1_(k-1))/Ts + R_(k-1)``
    (``D_HAT_BLEND``; ``d_hat = W`` at the first sample);
    ``R = L1 |S+|^(1/2) sign(S+) + W + Ts k2 xi`` and ``W`` advances by
    ``Ts k2 xi``. The prediction ``S+ = S1 + Ts (d_hat - R)`` is then the one the
    plant follows while ``d`` changes little over a sample: near the surface the
    force is continuous in ``S1`` (no limit cycle) and ``S1`` settles within
    ``O(Ts^2 |ddot|)``. Without ``d_hat`` (``v = -W``, the textbook controller-only
    form) ``S1`` would settle at ``Ts d``, an ``O(Ts)`` band.

    With a force limit ``u_max`` the implicit law is conditioned on the clipped
    force: while it is clipped, ``W`` does not move in the direction that would
    deepen the saturation (conditional integration), and ``d_hat`` is computed
    with the reaching term ``R_sat`` the clipped force delivers, so the integrators
    neither wind up nor mistake the saturation for a perturbation. (Setting ``W``
    by back-calculation, so that the law's output equals ``R_sat``, was tried:
    with ``L1 |S1|^(1/2)`` large during a saturated transient it drives ``W`` far to
    the other side and the rig's cart drifts into its soft limit.)
    """

    method = "astdtsmc"
    # d_hat = W + D_HAT_BLEND (measured d - W). At 1 the one-sample lag of zdot in
    # the cart pole's equivalent control makes the deadbeat loop ring (TV of u
    # 42 N/s after the swing, nominal, 1 ms); 0.5 and 0.2 give 1.5 N/s. Any blend
    # in (0, 1] keeps the O(Ts^2) band: the fixed point is still d_hat = d.
    D_HAT_BLEND = 0.5

    def reset(self) -> None:
        super().reset()
        self._S_prev = self._R_prev = 0.0
        self._has_prev = False
        self._xi = self._R = 0.0
        self._dW = None              # the integrators' change set by condition()

    def get_state(self):
        return (*super().get_state(), self._S_prev, self._R_prev, 1.0 if self._has_prev else 0.0)

    def set_state(self, state) -> None:
        state = tuple(state)
        super().set_state(state[:-3])
        self._S_prev, self._R_prev, has = (float(v) for v in state[-3:])
        self._has_prev = bool(has)

    def _k2(self):
        return self.p.L2 + 1.0 / self.p.Gamma

    def reaching(self, S1):
        p = self.p
        if p.discretization == "explicit":
            if abs(S1) < p.phi_st:           # the boundary layer: linear, continuous at phi_st
                return p.L1 * S1 / math.sqrt(p.phi_st) + self.w + self.beta
            return p.L1 * math.copysign(math.sqrt(abs(S1)), S1) + self.w + self.beta
        k2 = self._k2()
        W = self.w + self.beta
        d_hat = W
        if self._has_prev:
            d_hat += self.D_HAT_BLEND * ((S1 - self._S_prev) / p.Ts + self._R_prev - W)
        S_next, self._xi = implicit_super_twisting(S1, d_hat - W, p.L1, k2, p.Ts)
        self._R = p.L1 * math.copysign(math.sqrt(abs(S_next)), S_next) + W + p.Ts * k2 * self._xi
        return self._R

    def condition(self, R):
        if self.p.discretization == "explicit":
            return
        # Conditional integration: W may not move in the direction that deepens
        # the saturation (the law asked for self._R, the force delivers R).
        if self._xi * (self._R - R) > 0.0:
            self._dW = 0.0
        self._R = R

    def adapt(self, S1):
        p = self.p
        if p.discretization == "explicit":
            s = S1 / p.phi_st if abs(S1) < p.phi_st else sign(S1)
            self.w += p.Ts * p.L2 * s
            self.beta += p.Ts * s / p.Gamma
            return
        k2 = self._k2()
        dW = p.Ts * k2 * self._xi if self._dW is None else self._dW
        self._dW = None
        # Shared in proportion to the two gains, as the sign is shared.
        self.w += dW * (p.L2 / k2)
        self.beta += dW * (1.0 / (p.Gamma * k2))
        self._S_prev, self._R_prev, self._has_prev = S1, self._R, True


CONTROLLERS = {cls.method: cls for cls in (DSMC, DTSMC, ADTSMC, ASTDTSMC, LQR)}


def make_controller(params: ControllerParams | str, model=None, **overrides):
    """The controller for ``params`` (or for the preset of a method name, with overrides).

    With ``params.estimator`` other than ``'inputs'`` the law is wrapped in
    :class:`controller.estimators.Estimated`: it then takes its velocities from
    ``theta`` and ``x`` and ignores the ``omega`` and ``v`` it is given.
    """
    if isinstance(params, str):
        params = preset(params, **overrides)
    elif overrides:
        raise TypeError("give either params or overrides, not both")
    law = CONTROLLERS[params.method](params, model=model)
    if params.estimator == "inputs":
        return law
    return Estimated(law, params.estimator)


def retune(law, **gains) -> None:
    """Change tunable gains of a running law between two samples, as a bench's external
    mode does: its state (integrators, memory) stays; the next sample uses them.

    Parameters
    ----------
    law : SlidingModeController or Estimated
        From :func:`make_controller`.
    **gains
        Names of ``plant.interface.TUNABLE_GAINS`` and their new values.

    Raises
    ------
    ValueError
        Naming a gain that is not tunable, a value out of its declared range, or a law
        that takes no gain mid-run (LQR designs its gain once); the law is then unchanged.
    """
    inner = law.law if isinstance(law, Estimated) else law
    for name in gains:
        if name not in TUNABLE_GAINS:
            raise ValueError(f"{name} is not allowed mid-run: only the tunable gains "
                             f"{', '.join(TUNABLE_GAINS)} are")
    if isinstance(inner, LQR):
        raise ValueError(f"{', '.join(gains)} is not allowed mid-run with LQR: its gain "
                         "matrix is designed at initialization")
    inner.p = replace(inner.p, **gains)      # ControllerParams validates every value
