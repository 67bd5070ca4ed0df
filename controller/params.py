"""Controller constants: the paper presets (Table 1 plus docs/reading.md) and their validation."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

try:
    from ..plant import interface          # bundled: <lib>.controller beside <lib>.plant
except ImportError:
    from plant import interface            # the repo: top-level packages

# Integer codes of the controller FMU's `method`, `discretization` and `gains` parameters.
METHOD_CODES = interface.codes(interface.CONTROLLER, "method")
DISCRETIZATION_CODES = interface.codes(interface.CONTROLLER, "discretization")
GAIN_SET_CODES = interface.codes(interface.CONTROLLER, "gains")
METHODS = tuple(METHOD_CODES.values())
# The paper's four laws (its Table 2, `cartpole reproduce`'s study); METHODS adds the LQR baseline.
PAPER_METHODS = tuple(m for m in METHODS if m != "lqr")
DISCRETIZATIONS = tuple(DISCRETIZATION_CODES.values())
ESTIMATOR_CODES = interface.codes(interface.CONTROLLER, "estimator")
ESTIMATORS = tuple(ESTIMATOR_CODES.values())
# The gains that differ by method (Table 1): what the controller FMU's `gains`
# parameter chooses between the paper's preset and the host's own values.
PRESET_GAINS = interface.PRESET_GAINS
TUNABLE_GAINS = interface.TUNABLE_GAINS
# The defaults are the controller FMU's start values.
_START = interface.starts(interface.CONTROLLER)


@dataclass(frozen=True)
class ControllerParams:
    """All constants of the four control laws.

    Gains a method does not use are kept (and validated) but have no effect.

    Parameters
    ----------
    method : {'dsmc', 'dtsmc', 'adtsmc', 'astdtsmc', 'lqr'}
    lambda1, lambda2 : float
        Slopes of the sliding surfaces ``S1`` and ``S2`` (> 0).
    gamma1, gamma2 : float
        Terminal exponents ``q/p`` of ``S1`` and ``S2``, in (0, 1]; 1 is linear.
    phi_z : float
        Boundary layer of ``z = sat(S2/phi_z) z_U`` [same unit as ``S2``] (> 0).
    z_U : float
        Bound of the intermediate variable ``z`` [rad], in (0, 1).
    K : float
        Switching gain [rad/s^2] (DSMC, DTSMC, ADTSMC) (> 0).
    phi1, phi2 : float
        Boundary layers of ``sat(S1/phi)`` [rad/s] (> 0).
    kappa1 : float
        Adaptation rate of ADTSMC, ``betadot = kappa1 |S1|`` (> 0,
        ``gamma1 kappa1 <= 1``, erratum E4).
    L1, L2 : float
        Super-twisting gains of ASTDTSMC (> 0).
    Gamma : float
        Adaptation constant of ASTDTSMC, ``betadot = sign(S1) / Gamma`` (> 0).
    eps : float
        Floor of ``|x1 - z|`` in the singular term ``|x1 - z|^(gamma1 - 1)`` [rad] (> 0).
    Ts : float
        Sample period [s] (> 0).
    m_p, m_c, L, g : float
        The nominal plant the law cancels: pole and cart mass [kg], pole half
        length [m], gravity [m/s^2] (> 0).
    discretization : {'explicit', 'implicit'}
        Of ASTDTSMC's super-twisting term: ``'explicit'`` (forward Euler, the
        paper preset) or ``'implicit'`` (backward Euler solved in closed form,
        :func:`controller.implicit_super_twisting`). No effect on the other laws.
    u_max : float
        Force limit [N] (>= 0; 0: none). Every law clips its force to it; the
        implicit super-twisting law also conditions its integrators on the
        clipped force, so that they do not wind up.
    q_theta, q_omega, q_x, q_v, r_u : float
        LQR's Bryson scales [rad, rad/s, m, m/s, N] (> 0): the weights are their
        inverse squares (:mod:`controller.lqr`). No effect on the other laws.
    estimator : {'inputs', 'difference', 'kalman'}
        Where the velocities come from (:func:`controller.make_controller`):
        ``'inputs'`` (the default) the measured ``omega``, ``v`` as given; otherwise
        estimated from ``theta`` and ``x`` (:mod:`controller.estimators`).
    zdot_cutoff : float
        Cut-off [Hz] of a first-order low pass on ``zdot``, the finite difference of
        ``z`` in the equivalent control of the four sliding-mode laws (>= 0; 0:
        unfiltered, the paper's law). On quantized encoders ``zdot`` is a difference of
        a velocity estimate, an acceleration: the loudest noise in the law.
    phi_st : float
        Boundary layer [rad/s] of ASTDTSMC's explicit super-twisting term (>= 0; 0: the
        paper's law): within ``|S1| < phi_st`` the term ``|S1|^(1/2) sign(S1)`` becomes
        ``S1 / phi_st^(1/2)`` (continuous, of finite slope) and the integrators'
        ``sign(S1)`` becomes ``S1 / phi_st``. No effect on the other laws or the implicit
        discretization.
    """

    method: str = METHOD_CODES[_START["method"]]
    lambda1: float = _START["lambda1"]
    lambda2: float = _START["lambda2"]
    gamma1: float = _START["gamma1"]
    gamma2: float = _START["gamma2"]
    phi_z: float = _START["phi_z"]
    z_U: float = _START["z_U"]
    K: float = _START["K"]
    phi1: float = _START["phi1"]
    phi2: float = _START["phi2"]
    kappa1: float = _START["kappa1"]
    L1: float = _START["L1"]
    L2: float = _START["L2"]
    Gamma: float = _START["Gamma"]
    eps: float = _START["eps"]
    Ts: float = _START["Ts"]
    m_p: float = _START["m_p"]
    m_c: float = _START["m_c"]
    L: float = _START["L"]
    g: float = _START["g"]
    discretization: str = DISCRETIZATION_CODES[_START["discretization"]]
    u_max: float = _START["u_max"]
    q_theta: float = _START["q_theta"]
    q_omega: float = _START["q_omega"]
    q_x: float = _START["q_x"]
    q_v: float = _START["q_v"]
    r_u: float = _START["r_u"]
    estimator: str = ESTIMATOR_CODES[_START["estimator"]]
    zdot_cutoff: float = _START["zdot_cutoff"]
    phi_st: float = _START["phi_st"]

    def __post_init__(self):
        validate(self)

    def as_dict(self) -> dict:
        return asdict(self)


# Table 1 plus docs/reading.md's choices for what Table 1 leaves out.
PRESETS = {
    "dsmc": dict(lambda1=5.0, lambda2=0.5, gamma1=1.0, gamma2=1.0, K=10.0, phi1=5.0),
    "dtsmc": dict(lambda1=6.0, lambda2=0.7, K=64.0, phi1=5.0),        # lambda: E5
    "adtsmc": dict(lambda1=6.0, lambda2=0.6, K=10.0, phi1=5.0, phi2=5.0, kappa1=0.41),
    "astdtsmc": dict(lambda1=6.0, lambda2=0.7, L1=50.0, L2=1.0, Gamma=10.0),  # Gamma: E3
    "lqr": {},      # not the paper's: its Bryson scales' start values (controller.lqr)
}
_CHOICES = {"method": METHODS, "discretization": DISCRETIZATIONS, "estimator": ESTIMATORS}

def bounds(name: str) -> tuple:
    """``(min, max)`` of a numeric field as the FMU declares it, both inclusive (None: open).

    FMI bounds are inclusive, so "> 0" is the smallest normal double and "< 1" the
    largest double below 1: every value in the declared range is accepted, and
    :func:`validate` refuses every value outside it.
    """
    var = interface.variable(interface.CONTROLLER, name)
    return var.min, var.max


def methods_using(name: str) -> tuple:
    """The methods whose law reads the parameter ``name`` (most: every method)."""
    return interface.USED_BY.get(name, METHODS)


def check_used(method: str, values: dict, strict: bool = False) -> None:
    """Refuse a parameter of ``values`` (``{name: value}``, names and codes decoded) that
    the law of ``method`` does not read: it would run as if unset.

    With ``strict=False`` (an FMU host, which may set every start value) only one set to
    other than its start value is refused; with ``strict=True`` (a name a user gave, e.g.
    ``--set``) every one.

    Raises
    ------
    ValueError
        Naming the parameter, its value, the method and the methods that use it.
    """
    method = _method_name(method)
    default = ControllerParams()
    for name, value in values.items():
        users = methods_using(name)
        if method in users or (not strict and value == getattr(default, name, value)):
            continue
        raise ValueError(f"{name}={value!r} is not used by {method.upper()}: it is a "
                         f"parameter of {', '.join(m.upper() for m in users)} only; leave it "
                         "unset, or choose one of those methods")


def _fail(name, value, allowed):
    raise ValueError(f"{name}={value!r} is not allowed: {allowed}")


def validate(p: ControllerParams) -> None:
    """Raise ``ValueError`` naming the first parameter out of its allowed range."""
    for name, allowed in _CHOICES.items():
        if getattr(p, name) not in allowed:
            _fail(name, getattr(p, name), f"choose one of {', '.join(allowed)}")
    for f in fields(p):
        if f.name in _CHOICES:
            continue
        v = getattr(p, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            _fail(f.name, v, "it must be a finite number")
        var = interface.variable(interface.CONTROLLER, f.name)   # the range the FMU declares
        if not (v >= var.min and (var.max is None or v <= var.max)):
            _fail(f.name, v, interface.allowed(var))
    if p.method == "adtsmc" and p.gamma1 * p.kappa1 > 1.0:
        _fail("kappa1", p.kappa1,
              f"ADTSMC needs gamma1*kappa1 <= 1, i.e. kappa1 <= {1.0 / p.gamma1:.6g}")


def _check_names(values) -> None:
    allowed = {f.name for f in fields(ControllerParams)} - {"method"}
    for key in values:
        if key not in allowed:
            _fail("parameter name", key, f"choose from {', '.join(sorted(allowed))}")


def _method_name(method) -> str:
    return interface.decode(interface.CONTROLLER, "method", method)


def preset(method: str, **overrides) -> ControllerParams:
    """The paper preset of ``method`` with any constant overridden.

    Every override is used as given (0 included) and validated.

    Parameters
    ----------
    method : {'dsmc', 'dtsmc', 'adtsmc', 'astdtsmc'}
    **overrides
        Fields of :class:`ControllerParams`; ``discretization`` may be its FMU
        code (1 explicit, 2 implicit).

    Raises
    ------
    ValueError
        Unknown method or field, or a value out of its allowed range.
    """
    method = _method_name(method)
    overrides = _decoded(overrides)
    return replace(ControllerParams(), method=method, **{**PRESETS[method], **overrides})


def _decoded(values: dict) -> dict:
    """``values`` with known names only and ``discretization``, ``estimator`` as names."""
    _check_names(values)
    for name in ("discretization", "estimator"):
        if name in values:
            values = {**values, name: interface.decode(interface.CONTROLLER, name, values[name])}
    return values


def params_from_parameters(method, gains=1, set_by_host=(), **values) -> ControllerParams:
    """Constants from the controller FMU's flat parameters: the FMU's rule.

    Parameters
    ----------
    method : str or int
        Method name, or its FMU code (1 DSMC, 2 DTSMC, 3 ADTSMC, 4 ASTDTSMC).
    gains : {1, 0, 'paper', 'custom'}
        ``1`` (``'paper'``): every gain of ``PRESET_GAINS`` is the Table 1 preset
        of ``method``; ``0`` (``'custom'``): every gain as given in ``values``
        (those not given keep the defaults of :class:`ControllerParams`, the
        FMU's start values).
    set_by_host : collection of str
        Names the host set explicitly. With ``gains = 1`` a gain set to a value
        other than the preset's is refused, never silently replaced; so is one the
        law of ``method`` does not read, set to other than its start value
        (:func:`check_used`).
    **values
        Fields of :class:`ControllerParams`, each used as given (0 included);
        ``discretization`` may be its FMU code (1 explicit, 2 implicit).

    Raises
    ------
    ValueError
        Naming the first value that is not allowed.
    """
    method = _method_name(method)
    gain_set = interface.decode(interface.CONTROLLER, "gains", gains)
    values = _decoded(values)
    host = {k: v for k, v in values.items() if k in set_by_host}
    for name, value in host.items():     # out of its range: that first, as for every value
        replace(ControllerParams(), **{name: value})
    check_used(method, host)             # then one the law of `method` does not read
    if gain_set == "custom":
        return replace(ControllerParams(), method=method, **values)
    paper = PRESETS[method]
    table = ControllerParams()
    for name in PRESET_GAINS:
        if name in set_by_host and name in values:
            wanted = paper.get(name, getattr(table, name))
            if values[name] != wanted:
                raise ValueError(
                    f"{name}={values[name]!r} is not used: gains=1 (paper) runs the Table 1 "
                    f"preset of {method.upper()}, {name}={wanted!r}; set gains=0 (custom) "
                    "to run your own gains")
    return preset(method, **{k: v for k, v in values.items() if k not in PRESET_GAINS})


def fmu_parameters(params: ControllerParams) -> dict:
    """The controller FMU's start values that run exactly ``params`` (``gains = 0``)."""
    values = params.as_dict()
    values.update(method=interface.code("controller", "method", params.method), gains=0,
                  **{n: interface.code("controller", n, getattr(params, n))
                     for n in ("discretization", "estimator")})
    return values


def law_params(method: str, law: str, params: ControllerParams | None,
               overrides: dict) -> ControllerParams:
    """The constants a law of ``method`` (named ``law`` in messages) runs: ``params``, or the
    method's preset with ``overrides``; raises TypeError for both, ValueError for another
    method's."""
    if params is None:
        params = preset(method, **overrides)
    elif overrides:
        raise TypeError("give either params or overrides, not both")
    if params.method != method:
        raise ValueError(f"method={params.method!r} is not allowed for {law}: it needs "
                         f"{method!r}")
    return params
