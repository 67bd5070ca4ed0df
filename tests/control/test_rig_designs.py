"""The rig designs' two changes to the laws (``zdot_cutoff``, ``phi_st``): the paper's law at
0, a low pass of unit DC gain on zdot, and a super-twisting term continuous at its layer."""
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import controller


def _zdots(method, cutoff, n=400, slope=0.2):
    """zdot over ``n`` samples while the cart moves so that z ramps (inside sat's layer)."""
    law = controller.preset(method, zdot_cutoff=cutoff, phi_z=100.0, lambda2=1.0,
                            gamma2=1.0)
    ctrl = controller.make_controller(law)
    out = []
    for k in range(n):
        x = slope * k * law.Ts          # S2 = x + v: z = z_U (x + v) / phi_z ramps
        ctrl.step(0.01, 0.0, x, slope)
        out.append(ctrl.zdot)
    return out, law.z_U * slope / 100.0


@pytest.mark.parametrize("method", controller.PAPER_METHODS)
def test_the_low_pass_on_zdot_has_unit_dc_gain_and_its_cutoffs_lag(method):
    raw, want = _zdots(method, 0.0)
    assert raw[0] == 0.0 and raw[-1] == pytest.approx(want, rel=1e-9)
    filtered, _ = _zdots(method, 1.0)
    assert filtered[-1] == pytest.approx(want, rel=0.1)    # 400 ms: 2.5 time constants
    # One sample after the ramp starts: the low pass moves by its weight on the difference.
    a = -math.expm1(-2.0 * math.pi * 1.0 * 1e-3)
    assert filtered[1] == pytest.approx(a * raw[1], rel=1e-12)


@pytest.mark.parametrize("method", controller.PAPER_METHODS)
def test_zero_runs_the_papers_law_bit_for_bit(method):
    def forces(**extra):
        ctrl = controller.make_controller(controller.preset(method, **extra))
        return [ctrl.step(0.1 * math.sin(k / 50), 0.3 * math.cos(k / 40), 0.01 * k, 0.2)
                for k in range(200)]
    assert forces() == forces(zdot_cutoff=0.0, phi_st=0.0)
    assert forces() != forces(zdot_cutoff=5.0)


@settings(max_examples=200, deadline=None)
@given(phi=st.floats(1e-3, 10.0), L1=st.floats(0.1, 100.0))
def test_the_super_twisting_term_is_continuous_at_its_boundary_layer(phi, L1):
    law = controller.laws.ASTDTSMC(controller.preset("astdtsmc", phi_st=phi, L1=L1))
    below, above = math.nextafter(phi, 0.0), phi
    assert law.reaching(below) == pytest.approx(law.reaching(above), rel=1e-12)
    assert law.reaching(-below) == pytest.approx(law.reaching(-above), rel=1e-12)
    # Inside, linear in S1 with the slope L1 / phi^(1/2).
    assert law.reaching(phi / 4) == pytest.approx(L1 * (phi / 4) / math.sqrt(phi), rel=1e-12)


def test_the_integrators_take_s1_over_phi_inside_the_layer_and_its_sign_outside():
    p = controller.preset("astdtsmc", phi_st=0.5)
    law = controller.laws.ASTDTSMC(p)
    law.adapt(0.1)
    assert law.w == pytest.approx(p.Ts * p.L2 * 0.2) and law.beta == pytest.approx(
        p.Ts * 0.2 / p.Gamma)
    law.reset()
    law.adapt(-3.0)
    assert law.w == pytest.approx(-p.Ts * p.L2)


@pytest.mark.parametrize("name, value", [("zdot_cutoff", -1.0), ("phi_st", -0.1),
                                         ("zdot_cutoff", math.nan), ("phi_st", math.inf)])
def test_a_bad_value_is_refused_naming_it(name, value):
    with pytest.raises(ValueError, match=name):
        controller.preset("astdtsmc", **{name: value})
