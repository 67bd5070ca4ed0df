"""The four sampled sliding-mode control laws (READING.md, "Control laws").

All share the equivalent-control part

    u = -(1/b1) [ lambda1 gamma1 |x1 - z|^(gamma1 - 1) (x2 - zdot) + f01 + R ]

and differ in the reaching term ``R`` and its integrators. One call to
:meth:`SlidingModeController.step` is one sample: the force it returns uses the
integrators from before that sample's forward-Euler update.
"""
from __future__ import annotations

import math

from .params import ControllerParams, preset
from .surfaces import sat, sign, sliding_surfaces


class ControllerFault(ValueError):
    """The law cannot produce a finite force from the given measurement."""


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
        if params is None:
            params = preset(self.method, **overrides)
        elif overrides:
            raise TypeError("give either params or overrides, not both")
        if params.method != self.method:
            raise ValueError(f"method={params.method!r} is not allowed for {type(self).__name__}: "
                             f"it needs {self.method!r}")
        if model is None:
            from plant.model import drift_and_gain as model
        self.p = params
        self._model = model
        self._nominal = _NominalPlant(params)
        self.reset()

    def reset(self) -> None:
        """Integrators and memory back to their start (``beta = w = 0``, no previous ``z``)."""
        self.beta = 0.0
        self.w = 0.0
        self._z_prev = None
        self.u = self.S1 = self.S2 = self.z = self.zdot = 0.0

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

    def reaching(self, S1: float) -> float:
        """The reaching term ``R`` with the current integrators."""
        raise NotImplementedError

    def adapt(self, S1: float) -> None:
        """Forward-Euler update of the integrators over one sample."""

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
        zdot = 0.0 if self._z_prev is None else (z - self._z_prev) / p.Ts
        f01, b1 = self._model(x1, x2, self._nominal)[:2]
        ae = abs(x1 - z)
        if ae < p.eps:
            ae = p.eps
        v = p.lambda1 * p.gamma1 * ae ** (p.gamma1 - 1.0) * (x2 - zdot) + f01 + self.reaching(S1)
        u = -v / b1
        if not isfinite(u):
            raise ControllerFault(f"no finite force at theta={x1!r}, omega={x2!r}, x={x3!r}, "
                                  f"v={x4!r}: u={u!r}")
        self.adapt(S1)
        self._z_prev = z
        self.u, self.S1, self.S2, self.z, self.zdot = u, S1, S2, z, zdot
        return u

    def _fault(self, *x):
        names = ("theta", "omega", "x", "v")
        bad = [f"{n}={val!r}" for n, val in zip(names, x) if not math.isfinite(val)]
        if bad:
            raise ControllerFault(f"measurement {', '.join(bad)} is not allowed: "
                                  "every measurement must be a finite number")
        raise ControllerFault(f"theta={x[0]!r} rad is not allowed: the law divides by "
                              f"b1 ~ cos(theta), so |cos(theta)| must be >= {self.COS_MIN}")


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


class ASTDTSMC(SlidingModeController):
    """Adaptive super-twisting DTSMC (eqs. 16, 28), errata E2 and E3 applied.

    ``R = L1 |S1|^(1/2) sign(S1) + w + beta``, ``wdot = +L2 sign(S1)``,
    ``betadot = sign(S1) / Gamma``.
    """

    method = "astdtsmc"

    def reaching(self, S1):
        return self.p.L1 * math.copysign(math.sqrt(abs(S1)), S1) + self.w + self.beta

    def adapt(self, S1):
        p = self.p
        s = sign(S1)
        self.w += p.Ts * p.L2 * s
        self.beta += p.Ts * s / p.Gamma


CONTROLLERS = {cls.method: cls for cls in (DSMC, DTSMC, ADTSMC, ASTDTSMC)}


def make_controller(params: ControllerParams | str, model=None, **overrides) -> SlidingModeController:
    """The controller for ``params`` (or for the preset of a method name, with overrides)."""
    if isinstance(params, str):
        params = preset(params, **overrides)
    elif overrides:
        raise TypeError("give either params or overrides, not both")
    return CONTROLLERS[params.method](params, model=model)
