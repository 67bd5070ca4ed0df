"""Every signal and parameter of the two FMUs, defined once.

Name, causality, variability, type, unit, range, description, start value and
integer codes of each variable of the controller FMU (:data:`CONTROLLER`) and
the plant FMU (:data:`PLANT`), in value-reference order, and the SI exponents
of their units (:data:`UNITS`). The slaves declare exactly these variables; the
masters, the SSP builder, the result records, the parameter checks of
``controller.params`` and ``plant`` and the docs' variable tables derive
from them.

It imports nothing (not even the standard library): it is bundled into both
FMUs (``<lib>.plant.interface``) and read by the project's own packages
(``plant.interface``), and must mean the same in both.

Ranges are FMI's: ``min`` and ``max`` are inclusive, ``None`` is open. A bound
"> 0" is declared as :data:`SMALLEST_POSITIVE`, "< 1" as :data:`BELOW_ONE`, so
that every value in the declared range is accepted and every other refused.
"""

__all__ = ["Variable", "UNITS", "SMALLEST_POSITIVE", "BELOW_ONE", "STATE", "PHYSICAL",
           "PRESET_GAINS", "TUNABLE_GAINS", "LQR_SCALES", "INITIAL_STATE", "PERTURBATIONS",
           "SCENARIO_BOUNDS", "USED_BY", "CONTROLLER", "PLANT", "FMUS",
           "variable", "names", "starts", "codes", "decode", "code", "allowed", "connections"]

# FMI's bounds are inclusive: "> 0" is the smallest normal double, "< 1" the largest below 1.
SMALLEST_POSITIVE = float.fromhex("0x1p-1022")
BELOW_ONE = 1.0 - 2.0 ** -53
_PI = 3.141592653589793
_DEG = _PI / 180.0

# Display names of the units used by the FMUs (FMI 2 UnitDefinitions with SI exponents).
# Each follows from the equation the variable appears in (tests/fmus/test_units.py runs the
# laws and the model on quantities and checks every sum): e.g. wdot = L2 sign(S1) with w in
# rad/s2 makes L2 rad/s3. A variable whose dimension has no integer exponents (L1, which
# multiplies |S1|^(1/2)) declares no unit: FMI's BaseUnit exponents are integers.
UNITS = {
    "rad": dict(rad=1), "rad/s": dict(rad=1, s=-1), "rad/s2": dict(rad=1, s=-2),
    "rad/s3": dict(rad=1, s=-3), "s3/rad": dict(s=3, rad=-1),
    "m": dict(m=1), "m/s": dict(m=1, s=-1), "m/s2": dict(m=1, s=-2),
    "N": dict(kg=1, m=1, s=-2), "s": dict(s=1), "kg": dict(kg=1), "1": {},
    "rad/s/rad": dict(s=-1), "1/s": dict(s=-1), "1/s2": dict(s=-2),
    "rad/s/m": dict(rad=1, s=-1, m=-1), "Hz": dict(s=-1),
}


class Variable:
    """One FMU variable as its modelDescription declares it.

    Parameters
    ----------
    name : str
    causality : {'input', 'output', 'parameter'}
    variability : {'continuous', 'discrete', 'fixed', 'tunable'}
        ``'tunable'``: a parameter a host may set between two ``doStep`` calls (FMI 2.0).
    type : {'Real', 'Integer', 'Boolean'}
    unit : str or None
        A key of :data:`UNITS` (Real only).
    min, max : number or None
        The inclusive range; None: open.
    description : str
    start : number or None
        The start value (inputs and parameters; outputs have none).
    codes : dict or None
        Of an Integer code parameter: ``{code: label}``; the code's name is the
        lowercase label (``'DSMC'`` -> ``'dsmc'``).
    zero : str or None
        What 0 means where it is a choice of its own (``u_max``: no limit).
    depends : tuple of str
        Of an output: the parameters its value after initialization comes from
        (its InitialUnknown's ``dependencies``); ``()``: none, it starts at a
        constant. Outputs never depend on inputs before the first ``doStep``.
    """

    __slots__ = ("name", "causality", "variability", "type", "unit", "min", "max",
                 "description", "start", "codes", "zero", "depends")

    def __init__(self, name, causality, variability, type, unit=None, min=None, max=None,
                 description="", start=None, codes=None, zero=None, depends=()):
        self.name, self.causality, self.variability, self.type = (name, causality, variability,
                                                                  type)
        self.unit, self.min, self.max, self.description = unit, min, max, description
        self.start, self.codes, self.zero, self.depends = start, codes, zero, tuple(depends)

    def __repr__(self):
        return f"Variable({self.name!r}, {self.causality!r}, {self.type!r})"


def _signal(name, causality, variability, unit, description, start=None, depends=()):
    return Variable(name, causality, variability, "Real", unit, description=description,
                    start=start, depends=depends)


def _param(name, unit, description, start, lo=None, hi=None, zero=None, variability="fixed"):
    return Variable(name, "parameter", variability, "Real", unit, lo, hi, description, start,
                    zero=zero)


def _coded(name, start, codes, description):
    return Variable(name, "parameter", "fixed", "Integer", None, min(codes), max(codes),
                    description, start, codes)


# The four signals the plant outputs and the controller measures: name, unit, meaning.
STATE = (("theta", "rad", "pole angle from upright"),
         ("omega", "rad/s", "pole angular rate"),
         ("x", "m", "cart position"),
         ("v", "m/s", "cart velocity"))

# The physical constants: name, unit, start, the largest value (far beyond any cart pole, and
# small enough that the model's products of constants and states stay finite; the plant's and
# the controller's nominal model alike), the plant's meaning, the controller's (the nominal
# model its law cancels).
PHYSICAL = (("m_p", "kg", 0.05, 1e4, "pole mass", "nominal pole mass of the law's model"),
            ("m_c", "kg", 1.0, 1e4, "cart mass", "nominal cart mass of the law's model"),
            ("L", "m", 0.5, 1e2, "pole half length", "nominal pole half length of the law's model"),
            ("g", "m/s2", 9.8, 1e2, "gravitational acceleration",
             "nominal gravity of the law's model"))

_POSITIVE = (SMALLEST_POSITIVE, None)
# LQR's Bryson scales: name, unit, start, what it bounds (controller.lqr says why these).
LQR_SCALES = (("q_theta", "rad", 0.1, "pole angle"),
              ("q_omega", "rad/s", 1.0, "pole rate"),
              ("q_x", "m", 1.0, "cart position"),
              ("q_v", "m/s", 0.5, "cart velocity"),
              ("r_u", "N", 5.0, "force"))
_EXPONENT = (SMALLEST_POSITIVE, 1.0)
_LQR_RANGE = (1e-6, 1e6)
# The gains that differ by method (Table 1): what the controller's `gains` chooses between
# the paper's preset of `method` and the host's own values. Name, unit, start, range, meaning.
_GAINS = (
    ("lambda1", "1/s", 6.0, _POSITIVE, "slope of the pole surface S1 (1/s; with gamma1 < 1 "
                                        "formally rad^(1-gamma1)/s)"),
    ("lambda2", "1/s", 0.7, _POSITIVE, "slope of the cart surface S2 (1/s; with gamma2 < 1 "
                                        "formally m^(1-gamma2)/s)"),
    ("gamma1", "1", 19.0 / 21.0, _EXPONENT, "terminal exponent of S1, (0, 1]"),
    ("gamma2", "1", 17.0 / 21.0, _EXPONENT, "terminal exponent of S2, (0, 1]"),
    ("K", "rad/s2", 10.0, _POSITIVE, "switching gain (DSMC, DTSMC, ADTSMC)"),
    ("phi1", "rad/s", 5.0, _POSITIVE, "boundary layer of sat(S1/phi1)"),
    ("phi2", "rad/s", 5.0, _POSITIVE, "boundary layer of sat(S1/phi2) (ADTSMC)"),
    ("kappa1", "1/s2", 0.41, _POSITIVE, "adaptation rate of ADTSMC, betadot = kappa1 |S1|"),
    ("L1", None, 50.0, _POSITIVE, "super-twisting proportional gain (ASTDTSMC), on |S1|^(1/2): "
                                  "rad^(1/2)/s^(3/2), which no FMI unit expresses"),
    ("L2", "rad/s3", 1.0, _POSITIVE, "super-twisting integral gain (ASTDTSMC), wdot = L2 sign(S1)"),
    ("Gamma", "s3/rad", 10.0, _POSITIVE,
     "adaptation constant of ASTDTSMC, betadot = sign(S1)/Gamma"),
    # LQR (method 5), Bryson's rule: each weight is 1/(largest acceptable value)^2
    # (controller.lqr). Appended last: every earlier value reference stays as it was. Six
    # decades either way: the Riccati solver converges over all of it (at the smallest
    # double the weight overflowed, at 1e50 N the doubling did not converge).
    *((name, unit, start, _LQR_RANGE, f"LQR: largest acceptable {what}, weight 1/{name}^2")
      for name, unit, start, what in LQR_SCALES),
)
PRESET_GAINS = tuple(g[0] for g in _GAINS)
# The gains a sliding-mode law takes mid-run (tunable: set between two steps, as a bench's
# external mode does): each scales a term of the force, none changes the law's state or its
# model. The exponents reshape the surfaces and LQR's scales are designed once: fixed.
TUNABLE_GAINS = ("lambda1", "lambda2", "K", "phi1", "phi2", "kappa1", "L1", "L2", "Gamma")

# The laws that read each controller parameter; every law reads the others (Ts, u_max, the
# nominal model, the estimator). A host that sets one of these to other than its start value
# for a law that ignores it is refused: it would run as if unset.
_SLIDING = ("dsmc", "dtsmc", "adtsmc", "astdtsmc")
USED_BY = {
    **dict.fromkeys(("lambda1", "lambda2", "gamma1", "gamma2", "phi_z", "z_U", "eps",
                     "zdot_cutoff"), _SLIDING),
    **dict.fromkeys(("K", "phi1"), ("dsmc", "dtsmc", "adtsmc")),
    **dict.fromkeys(("phi2", "kappa1"), ("adtsmc",)),
    **dict.fromkeys(("L1", "L2", "Gamma", "discretization", "phi_st"), ("astdtsmc",)),
    **dict.fromkeys(tuple(s[0] for s in LQR_SCALES), ("lqr",)),
}

# The initial state and the perturbations of the plant; their start values are the nominal
# scenario (Table 2, Figs 2-5), which a named `scenario` replaces by its own.
INITIAL_STATE = (("theta0", "rad", -60.0 * _DEG, "initial pole angle"),
                 ("omega0", "rad/s", 0.0, "initial pole rate"),
                 ("x0", "m", 0.0, "initial cart position"),
                 ("v0", "m/s", 0.0, "initial cart velocity"))
PERTURBATIONS = (
    ("d1_amp", "rad/s2", 0.0873, "amplitude of d1 = d1_amp sin(d_freq t + d_phase)"),
    ("d2_amp", "m/s2", 0.0873, "amplitude of d2 = d2_amp sin(d_freq t + d_phase)"),
    ("d_freq", "rad/s", 1.0, "angular frequency of d1, d2"),
    ("d_phase", "rad", 0.0, "phase of d1, d2 (pi/2: cosine)"),
    ("df1_amp", "rad/s2", 0.5, "amplitude of df1 = df1_amp sin(theta)"),
    ("df2_amp", "m/s2", 0.5, "amplitude of df2 = df2_amp sin(x)"),
)

# The largest magnitude of each scenario parameter, both signs: an angle within one turn of
# upright, the rest far beyond any cart pole's and small enough that the plant's RK4 stays
# finite over a run (a pole started at 1e308 rad overflowed sin() on the first step).
SCENARIO_BOUNDS = {"theta0": _PI, "omega0": 1e3, "x0": 1e3, "v0": 1e2,
                   "d1_amp": 1e3, "d2_amp": 1e3, "d_freq": 1e4, "d_phase": 2 * _PI,
                   "df1_amp": 1e3, "df2_amp": 1e3}

# The initial states the named scenarios (plant/scenarios.py) set apart: -60 or -40 deg; each
# starts the others at rest at the origin.
_SCENARIO_STATES = ("theta",)

CONTROLLER = (
    *(_signal(n, "input", "continuous", unit, "measured " + what, 0.0) for n, unit, what in STATE),
    *(_signal(n, "output", "discrete", unit, what) for n, unit, what in (
        ("u", "N", "force on the cart, held until the next sample"),
        ("S1", "rad/s", "pole sliding surface"),
        ("S2", "m/s", "cart sliding surface"),
        ("z", "rad", "intermediate variable coupling the surfaces"),
        ("beta_hat", "rad/s2", "adaptive gain (ADTSMC, ASTDTSMC)"),
        ("w", "rad/s2", "super-twisting integral term (ASTDTSMC)"))),
    Variable("fault", "output", "discrete", "Boolean",
             description="true once a measurement was not finite or the pole reached "
                         "horizontal: u is held at 0 and every later doStep returns "
                         "fmi2Discard until fmi2Reset"),
    _coded("method", 4, {1: "DSMC", 2: "DTSMC", 3: "ADTSMC", 4: "ASTDTSMC", 5: "LQR"},
           "control law: 1 DSMC, 2 DTSMC, 3 ADTSMC, 4 ASTDTSMC (the paper's four), "
           "5 LQR (discrete LQR on the linearized nominal model, our baseline)"),
    _coded("gains", 1, {0: "custom", 1: "paper"},
           "0 custom: the gain parameters as given; 1 paper: the Table 1 preset of `method` "
           "(a gain set to another value is refused); after initialization every gain reads "
           "back the value that runs"),
    _coded("discretization", 1, {1: "explicit", 2: "implicit"},
           "super-twisting term of ASTDTSMC: 1 explicit (forward Euler, the paper), "
           "2 implicit (backward Euler, closed form)"),
    _param("u_max", "N", "force limit: u is clipped to +-u_max (the implicit law "
          "conditions its integrators on it); 0: no limit", 0.0, 0.0, zero="no limit"),
    # The longest sample period, 1 s: the pole falls over in well under a second.
    _param("Ts", "s", "sample period", 1e-3, SMALLEST_POSITIVE, 1.0),
    _param("phi_z", "m/s", "boundary layer of z = sat(S2/phi_z) z_U", 15.0,
          SMALLEST_POSITIVE),
    _param("z_U", "rad", "bound of the intermediate variable z, (0, 1)", 0.9425,
          SMALLEST_POSITIVE, BELOW_ONE),
    _param("eps", "rad", "floor of |x1 - z| in the singular term", 1e-4,
          SMALLEST_POSITIVE),
    *(_param(n, unit, what, start, SMALLEST_POSITIVE, hi)    # the law runs the same model
      for n, unit, start, hi, _, what in PHYSICAL),
    *(_param(n, unit, what + "; with gains = 1, the preset of `method`", start, lo, hi,
             variability="tunable" if n in TUNABLE_GAINS else "fixed")
      for n, unit, start, (lo, hi), what in _GAINS),
    # Last, so that every earlier value reference stays as it was.
    _coded("estimator", 0, {0: "inputs", 1: "difference", 2: "kalman"},
           "velocities the law uses: 0 inputs (omega and v as given); 1 difference (filtered "
           "differences of theta and x), 2 kalman (a steady-state kinematic Kalman filter of "
           "theta and x); with 1 and 2 the inputs omega and v are ignored"),
    # The rig designs' two cures of the quantized rig's limit cycle (docs/chattering.md); 0 runs the paper's law. Appended last: earlier value references stay.
    _param("zdot_cutoff", "Hz", "cut-off of a first-order low pass on zdot, the finite "
          "difference of z in the equivalent control (DSMC, DTSMC, ADTSMC, ASTDTSMC); "
          "0: unfiltered, the paper's law", 0.0, 0.0, zero="unfiltered"),
    _param("phi_st", "rad/s", "boundary layer of ASTDTSMC's explicit super-twisting term: "
          "within |S1| < phi_st, |S1|^(1/2) sign(S1) becomes S1/phi_st^(1/2) and the "
          "integrators' sign(S1) becomes S1/phi_st; 0: the paper's law", 0.0, 0.0,
          zero="the paper's law"),
)

PLANT = (
    _signal("u", "input", "continuous", "N", "force on the cart, held over the communication step",
            0.0),
    # Initialization sets each state from its own parameter (scenario 3) or the named scenario,
    # which refuses that parameter set to another value: so only a state the named scenarios
    # differ in depends on `scenario` (tests/fmus/test_metadata.py watches what the plant does).
    *(_signal(n, "output", "continuous", unit, what,
              depends=(("scenario",) if n in _SCENARIO_STATES else ()) + (n + "0",))
      for n, unit, what in STATE),
    *(_param(n, unit, what, start, SMALLEST_POSITIVE, hi)
      for n, unit, start, hi, what, _ in PHYSICAL),
    _coded("scenario", 1, {0: "none", 1: "nominal", 2: "robust", 3: "custom"},
           "0 none (unperturbed, -60 deg), 1 nominal (Table 2), 2 robust (Figs 6-9), 3 custom "
           "(the initial state and perturbations as given); a named scenario refuses a "
           "parameter set to another value"),
    *(_param(n, unit, what + "; fixed by a named scenario, as given with scenario = 3",
            start, -SCENARIO_BOUNDS[n], SCENARIO_BOUNDS[n])
      for n, unit, start, what in INITIAL_STATE + PERTURBATIONS),
    # At most 10 000 RK4 steps per doStep: a bound on the work of one call.
    Variable("substeps", "parameter", "fixed", "Integer", None, 1, 10_000,
             "RK4 steps per communication step", 4),
)

# Each FMU's variables by its component name (the SSP's and the masters' labels).
FMUS = {"controller": CONTROLLER, "plant": PLANT}


def variable(fmu, name: str) -> Variable:
    """The variable ``name`` of ``fmu`` (:data:`CONTROLLER`, :data:`PLANT` or its key in
    :data:`FMUS`); ``KeyError`` if it has none."""
    for var in FMUS.get(fmu, fmu) if isinstance(fmu, str) else fmu:
        if var.name == name:
            return var
    raise KeyError(name)


def names(fmu, causality: str, type=None) -> tuple:
    """The names of ``fmu``'s variables of this causality (and type), in value-reference order."""
    fmu = FMUS[fmu] if isinstance(fmu, str) else fmu
    return tuple(v.name for v in fmu if v.causality == causality and type in (None, v.type))


def starts(fmu) -> dict:
    """``{name: start}`` of ``fmu``'s parameters."""
    fmu = FMUS[fmu] if isinstance(fmu, str) else fmu
    return {v.name: v.start for v in fmu if v.causality == "parameter"}


def codes(fmu, name: str) -> dict:
    """``{code: name}`` of an integer code parameter, e.g. ``{1: 'dsmc', ...}``."""
    return {c: label.lower() for c, label in variable(fmu, name).codes.items()}


def decode(fmu, name: str, value) -> str:
    """The name that ``value`` (an integer code, or a name in any case) stands for.

    Raises
    ------
    ValueError
        Naming the value and the codes (for an integer) or names allowed.
    """
    var = variable(fmu, name)
    if isinstance(value, int) and not isinstance(value, bool):
        if value not in var.codes:
            raise ValueError(f"{name}={value!r} is not allowed: use "
                             + ", ".join(f"{c} ({label})" for c, label in var.codes.items()))
        return var.codes[value].lower()
    known = tuple(label.lower() for label in var.codes.values())
    if not isinstance(value, str) or value.lower() not in known:
        raise ValueError(f"{name}={value!r} is not allowed: choose one of {', '.join(known)}")
    return value.lower()


def code(fmu, name: str, label: str) -> int:
    """The integer code of ``label`` (a name of :func:`codes`, any case): the inverse of
    :func:`decode`. Raises ``ValueError`` naming the names allowed."""
    return {n: c for c, n in codes(fmu, name).items()}[decode(fmu, name, label)]


def allowed(var: Variable) -> str:
    """What a value of ``var`` must be, from its range: ``'it must lie in (0, 1] s'``.

    :data:`SMALLEST_POSITIVE` reads as an open 0, :data:`BELOW_ONE` as an open 1.
    """
    lo, hi = var.min, var.max
    if hi is None:
        text = "it must be > 0" if lo == SMALLEST_POSITIVE else f"it must be >= {lo:g}"
        return text + (f" (0: {var.zero})" if var.zero else "")
    low = "(0" if lo == SMALLEST_POSITIVE else f"[{lo:g}"
    high = "1)" if hi == BELOW_ONE else f"{hi:g}]"
    unit = f" {var.unit}" if var.unit not in (None, "1") else ""
    return f"it must lie in {low}, {high}{unit}"


def connections() -> tuple:
    """The closed loop: ``(from FMU, output, to FMU, input)``, each input fed by the other
    FMU's output of the same name, plant to controller first."""
    links = []
    for source, target in (("plant", "controller"), ("controller", "plant")):
        outputs = names(source, "output")
        links += [(source, n, target, n) for n in names(target, "input") if n in outputs]
    return tuple(links)
