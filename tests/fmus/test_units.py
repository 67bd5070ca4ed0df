"""Every unit of the FMUs follows from the equations: a dimensional analysis of the code.

The laws (controller/laws.py, controller/surfaces.py; LQR's cost, controller/lqr.py) and the
model (plant/model.py) run
here on quantities, floats that carry the exponents of m, kg, s and rad given by the
units plant/interface.py declares. A sum or comparison of two unlike quantities, a
``sat`` of one that is not a pure number, or a ``sin`` of one that is not an angle raises
:class:`DimensionError`; at the end each output must carry its declared unit. So one unit
wrong in the interface makes a test here fail (checked for every unit, below).

Two readings of the radian, both checked. The laws treat angles and the pole's rates as
signals of their own: there rad counts as a base unit, which is what tells ``Gamma``
[s3/rad] from s3. Rigid-body mechanics (plant/model.py's ``drift_and_gain``) ties angles
to lengths (arc ``L theta``), so there, as in SI, rad is 1: the model runs with rad
dropped, and its outputs are checked against the dimensions its docstring declares
(``f01`` [rad/s^2], ``b1`` [rad/(s^2 N)], ...), which the laws' run then uses.

The terminal surfaces run at ``gamma = 1`` (the linear surface of DSMC): with ``gamma < 1``
the slopes' unit is formally ``m^(1 - gamma2)/s``, which no FMI unit expresses with
integer exponents (the interface's descriptions say so). ``L1`` multiplies
``|S1|^(1/2)`` and is rad^(1/2)/s^(3/2): the interface declares no unit for it, and the
test gives it that dimension.
"""
from __future__ import annotations

import math
import re
import types
from fractions import Fraction

import pytest

import controller.laws as laws
import controller.lqr as lqr
import controller.surfaces as surfaces
import plant.model as model
from controller import preset
from plant import interface

BASE = ("m", "kg", "s", "rad")


class DimensionError(AssertionError):
    """Two quantities of unlike dimensions met where they must agree."""


def dims_of(unit, count_rad=True):
    """The exponents of ``unit`` (a key of interface.UNITS, or a dict of exponents)."""
    exps = interface.UNITS[unit] if isinstance(unit, str) else unit
    return tuple(Fraction(exps.get(b, 0)) if (b != "rad" or count_rad) else Fraction(0)
                 for b in BASE)


NONE = dims_of({})


def show(d):
    return " ".join(f"{b}^{e}" for b, e in zip(BASE, d) if e) or "1"


class Q(float):
    """A float with dimensions: arithmetic checks them, ``float()`` drops them."""

    def __new__(cls, value, dims=NONE):
        q = super().__new__(cls, value)
        q.dims = tuple(dims)
        return q

    @staticmethod
    def _d(x):
        return x.dims if isinstance(x, Q) else NONE

    def _same(self, other, op):
        # 0 is the zero of every dimension (the integrators' and the memories' resets).
        if not isinstance(other, Q) and other == 0:
            return self.dims
        if self.dims != self._d(other):
            raise DimensionError(f"{op} of [{show(self.dims)}] and [{show(self._d(other))}]")
        return self.dims

    def __add__(self, o):
        return Q(float(self) + float(o), self._same(o, "+"))

    __radd__ = __add__

    def __sub__(self, o):
        return Q(float(self) - float(o), self._same(o, "-"))

    def __rsub__(self, o):
        return Q(float(o) - float(self), self._same(o, "-"))

    def __mul__(self, o):
        if not isinstance(o, Q) and o == 0:
            return 0.0                   # a plain zero stays every dimension's zero
        return Q(float(self) * float(o), tuple(a + b for a, b in zip(self.dims, self._d(o))))

    __rmul__ = __mul__

    def __truediv__(self, o):
        return Q(float(self) / float(o), tuple(a - b for a, b in zip(self.dims, self._d(o))))

    def __rtruediv__(self, o):
        return Q(float(o) / float(self), tuple(b - a for a, b in zip(self.dims, self._d(o))))

    def __pow__(self, o):
        if self._d(o) != NONE:
            raise DimensionError(f"power with an exponent of [{show(self._d(o))}]")
        return Q(float(self) ** float(o), tuple(a * Fraction(float(o)).limit_denominator(1000)
                                                for a in self.dims))

    def __neg__(self):
        return Q(-float(self), self.dims)

    def __pos__(self):
        return self

    def __abs__(self):
        return Q(abs(float(self)), self.dims)

    def _cmp(op):
        def compare(self, o):
            self._same(o, "comparison")
            return getattr(float(self), op)(float(o))
        return compare

    __lt__, __le__, __gt__, __ge__ = _cmp("__lt__"), _cmp("__le__"), _cmp("__gt__"), _cmp("__ge__")
    __hash__ = float.__hash__


class DimensionalMath:
    """What the laws and the model use of ``math``, on quantities.

    ``sin``/``cos`` take an angle (or a pure number) and give a pure number; an argument
    of any other dimension is recorded in ``odd_angles`` (the paper's ``sin(x3)``, x3 in m).
    """

    def __init__(self, count_rad):
        self.angle = dims_of("rad", count_rad)
        self.odd_angles = []

    def _trig(self, f):
        def call(x):
            d = Q._d(x)
            if d not in (self.angle, NONE):
                self.odd_angles.append(show(d))
            return Q(f(float(x)))
        return call

    def __getattr__(self, name):
        return getattr(math, name)

    @property
    def sin(self):
        return self._trig(math.sin)

    @property
    def cos(self):
        return self._trig(math.cos)

    @staticmethod
    def sqrt(x):
        return Q(math.sqrt(float(x)), tuple(a / 2 for a in Q._d(x)))

    @staticmethod
    def expm1(x):
        if Q._d(x) != NONE:
            raise DimensionError(f"expm1 of [{show(Q._d(x))}]")
        return Q(math.expm1(float(x)))

    @staticmethod
    def copysign(x, y):
        return Q(math.copysign(float(x), float(y)), Q._d(x))


# The dimension of L1 (no FMI unit): its term L1 |S1|^(1/2) is a pole acceleration.
L1_DIMS = (Fraction(0), Fraction(0), Fraction(-3, 2), Fraction(1, 2))


def declared(fmu, count_rad=True, units=None):
    """``{name: dims}`` of ``fmu``'s Real variables from their units (``units`` overrides)."""
    units = units or {}
    out = {}
    for v in interface.FMUS[fmu]:
        if v.type != "Real":
            continue
        unit = units.get(v.name, v.unit)
        if unit is None and v.name == "L1":
            out[v.name] = L1_DIMS if count_rad else L1_DIMS[:3] + (Fraction(0),)
        else:
            out[v.name] = None if unit is None else dims_of(unit, count_rad)
    return out


# What plant/model.py's drift_and_gain declares it returns (its docstring): f01 [rad/s^2],
# b1 [rad/(s^2 N)] = rad/(kg m), f02 [m/s^2], b2 [m/(s^2 N)] = 1/kg.
MODEL_OUTPUTS = {"f01": "rad/s2", "b1": dict(rad=1, kg=-1, m=-1), "f02": "m/s2",
                 "b2": dict(kg=-1)}


def run_model(dims, count_rad, patch):
    """plant/model.py's drift_and_gain, accelerations and rk4_step on quantities.

    Returns the dimensions of the state after one RK4 step and the ``odd_angles``.
    """
    m = DimensionalMath(count_rad)
    patch.setattr(model, "math", m)
    q = {n: Q(1.0 if n not in ("theta", "theta0") else 0.3, d) for n, d in dims.items()
         if d is not None}
    p = types.SimpleNamespace(**{n: q[n] for n in model.PHYSICAL_PARAMETERS})
    f01, b1, f02, b2 = model.drift_and_gain(q["theta"], q["omega"], p)
    for name, value in zip(MODEL_OUTPUTS, (f01, b1, f02, b2)):
        if value.dims != dims_of(MODEL_OUTPUTS[name], count_rad):
            raise DimensionError(f"{name} of drift_and_gain is [{show(value.dims)}]")
    pt = types.SimpleNamespace(**{n: q[n] for n in ("d1_amp", "d2_amp", "d_freq", "d_phase",
                                                    "df1_amp", "df2_amp")})
    x = (q["theta0"], q["omega0"], q["x0"], q["v0"])
    h = Q(1e-3, dims_of("s"))
    t = Q(0.5, dims_of("s"))
    f = lambda t, x1, x2, x3, x4: model.accelerations(t, x1, x2, x3, q["u"], p, pt)
    new = model.rk4_step(f, t, *x, h)
    for name, value in zip(("theta", "omega", "x", "v"), new):
        if value.dims != dims[name]:
            raise DimensionError(f"{name} after a step is [{show(value.dims)}], declared "
                                 f"[{show(dims[name])}]")
    return m.odd_angles


def _stub_model(count_rad):
    """drift_and_gain's outputs with the dimensions it declares (for the rad-counting run)."""
    def drift_and_gain(x1, x2, p):
        return tuple(Q(v, dims_of(MODEL_OUTPUTS[n], count_rad))
                     for n, v in zip(MODEL_OUTPUTS, (2.0, 0.7, 0.3, 1.1)))
    return drift_and_gain


OUTPUTS = ("u", "S1", "S2", "z", "beta_hat", "w")
LAW_STATE = {"beta_hat": "beta", "w": "w", "u": "u", "S1": "S1", "S2": "S2", "z": "z"}


def run_law(method, discretization, dims, count_rad, patch, **extra):
    """Two samples of one law on quantities; each output must carry its declared unit."""
    m = DimensionalMath(count_rad)
    for module in (laws, surfaces):
        patch.setattr(module, "math", m)
    base = preset(method, discretization=discretization).as_dict()
    # The linear surfaces (see the module docstring), a force limit that clips, and the
    # rig designs' low pass on zdot (the paper's law: without, where extra says 0).
    values = {**base, "gamma1": 1.0, "gamma2": 1.0, "u_max": 1e-3, "zdot_cutoff": 5.0,
              **extra}
    params = types.SimpleNamespace(**{
        n: (Q(v, dims[n]) if dims.get(n) is not None else v) for n, v in values.items()})
    if count_rad:
        law_model = _stub_model(True)
    else:                                  # the real model, its mechanics with rad = 1
        patch.setattr(model, "math", DimensionalMath(False))
        law_model = _REAL_DRIFT
    law = laws.CONTROLLERS[method](params, model=law_model)
    law.beta = Q(0.0, dims["beta_hat"])
    law.w = Q(0.0, dims["w"])
    x = [Q(v, dims[n]) for n, v in zip(("theta", "omega", "x", "v"), (0.3, -0.2, 0.5, 0.1))]
    for k in range(2):          # the second sample has a zdot and, implicit, a d_hat
        x[1] = x[1] + Q(0.01, dims["omega"])
        law.step(*x)
    for name in OUTPUTS:
        value = getattr(law, LAW_STATE[name])
        if value.dims != dims[name]:
            raise DimensionError(f"{name} is [{show(value.dims)}], declared "
                                 f"[{show(dims[name])}]")
    return m.odd_angles


# The super-twisting term outside (phi_st = 0, the paper's) and inside its boundary layer.
CASES = [("dsmc", "explicit", {}), ("adtsmc", "explicit", {}), ("astdtsmc", "explicit", {}),
         ("astdtsmc", "explicit", {"phi_st": 100.0, "zdot_cutoff": 0.0}),
         ("astdtsmc", "implicit", {})]


LQR_SIGNALS = ("theta", "omega", "x", "v", "u")


def run_lqr(dims):
    """LQR's cost ``x' Q x + u' R u`` with Bryson's weights of controller/lqr.py (``weights``)
    on quantities: each term, and so the sum, must be a pure number."""
    scales = [name for name, *_ in interface.LQR_SCALES]
    params = types.SimpleNamespace(**{n: Q(0.5, dims[n]) for n in scales})
    Qw, R = lqr.weights(params)
    x = [Q(0.3, dims[n]) for n in LQR_SIGNALS]
    cost = sum(x[i] * Qw[i][i] * x[i] for i in range(4)) + x[4] * R[0][0] * x[4]
    if cost.dims != dims_of("1"):
        raise DimensionError(f"LQR's cost is [{show(cost.dims)}], not a pure number")


def analyse(units=None, patch=None):
    """The whole analysis with ``units`` ({name: unit}) replacing the interface's."""
    odd = []
    for count_rad in (True, False):
        plant_dims = declared("plant", count_rad, units)
        ctl_dims = declared("controller", count_rad, units)
        if count_rad:
            # The model's mechanics is checked with rad dropped; here its declared outputs.
            patch.setattr(model, "drift_and_gain", _stub_model(True))
        odd += run_model(plant_dims, count_rad, patch)
        patch.undo()
        for method, disc, extra in CASES:
            run_law(method, disc, ctl_dims, count_rad, patch, **extra)
            patch.undo()
        run_lqr(ctl_dims)
    return odd


def test_the_units_of_both_fmus_follow_from_the_equations(monkeypatch):
    odd = analyse(patch=monkeypatch)
    # The one sin of a non-angle is the paper's df2 = df2_amp sin(x3), x3 read in metres.
    assert set(odd) == {"m^1"}


def test_the_issues_units(monkeypatch):
    """Issue 13's findings: the units the FMUs declared before are refused by the analysis."""
    for wrong in ({"L2": "rad/s2"}, {"kappa1": "1"}, {"Gamma": "1"}, {"Gamma": "s"},
                  {"L1": "1"}):
        with pytest.raises(DimensionError):
            analyse(wrong, monkeypatch)
        monkeypatch.undo()


UNIT_BEARING = sorted({(fmu, v.name) for fmu, vs in interface.FMUS.items() for v in vs
                       if v.type == "Real" and v.unit is not None})


@pytest.mark.parametrize("fmu,name", UNIT_BEARING)
def test_one_unit_wrong_fails_the_analysis(monkeypatch, fmu, name):
    """Every declared unit is held by some equation: times s, each fails the analysis."""
    var = interface.variable(fmu, name)
    exps = dict(interface.UNITS[var.unit])
    exps["s"] = exps.get("s", 0) + 1
    exps = {b: e for b, e in exps.items() if e}
    wrong = next((u for u, e in interface.UNITS.items() if e == exps), None)
    if wrong is None:               # no such unit in the table: add one for this test
        wrong = "wrong-unit"
        monkeypatch.setitem(interface.UNITS, wrong, exps)
    units = {name: wrong}
    # Only this FMU's variable changes (the two FMUs share names such as u and m_p).
    with pytest.raises(DimensionError):
        _analyse_one(fmu, units, monkeypatch)


def _analyse_one(fmu, units, patch):
    for count_rad in (True, False):
        if fmu == "plant":
            if count_rad:
                patch.setattr(model, "drift_and_gain", _stub_model(True))
            dims = declared("plant", count_rad, units)
            try:
                run_model(dims, count_rad, patch)
            finally:
                patch.setattr(model, "drift_and_gain", _REAL_DRIFT)
        else:
            dims = declared("controller", count_rad, units)
            for method, disc, extra in CASES:
                run_law(method, disc, dims, count_rad, patch, **extra)
            run_lqr(dims)


_REAL_DRIFT = model.drift_and_gain


def _parse(name):
    """Exponents of a unit's display name: 'rad/s2' -> {rad: 1, s: -2}, 's3/rad', '1/s'."""
    out = {}
    first, *rest = name.split("/")
    for sign, part in [(1, first)] + [(-1, r) for r in rest]:
        for factor in part.split():
            if factor == "1":
                continue
            base, exp = re.fullmatch(r"([a-zA-Z]+)(\d*)", factor).groups()
            expanded = {"N": dict(kg=1, m=1, s=-2), "Hz": dict(s=-1)}.get(base, {base: 1})
            for b, e in expanded.items():
                out[b] = out.get(b, 0) + sign * e * int(exp or 1)
    return {b: e for b, e in out.items() if e}


def test_each_unit_name_says_its_exponents():
    for name, exps in interface.UNITS.items():
        assert _parse(name) == exps, name


def test_unit_definitions_cover_every_unit_used(fmus):
    import zipfile
    import xml.etree.ElementTree as ET

    for path in fmus:
        with zipfile.ZipFile(path) as z:
            root = ET.fromstring(z.read("modelDescription.xml"))
        defs = {u.get("name"): {k: int(e) for k, e in u.find("BaseUnit").attrib.items()}
                for u in root.find("UnitDefinitions")}
        used = {node.get("unit") for sv in root.find("ModelVariables") for node in sv
                if node.get("unit")}
        assert used == set(defs), path.name
        for name, exps in defs.items():
            assert exps == interface.UNITS[name], name
        # and the modelDescription's units are the interface's
        fmu = {"CartPoleController.fmu": "controller", "CartPolePlant.fmu": "plant"}[path.name]
        units = {sv.get("name"): sv[0].get("unit") for sv in root.find("ModelVariables")}
        assert units == {v.name: v.unit for v in interface.FMUS[fmu]}
