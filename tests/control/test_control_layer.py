"""The control layer's estimator and swing-up law, and the one RK4 of plant and rig."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from controller.estimators import FilteredDifference
from controller.swingup import OPTIONAL, SWING_UP_SETTINGS, pole_energy, swing_up_force
from plant import CartPole, scenario
from plant.model import rk4_step
from plant.rig import RigParams, RigPhysics

RIG = RigParams().cart_pole
MODEL = (RIG.m_p, RIG.m_c, RIG.L, RIG.g)
SETTINGS = {"k_energy": 3.0, "a_max": 5.0, "k_x": 8.0, "k_v": 1.0, "a_kick": 2.0,
            "omega_kick": 0.2, "band": 0.1, "overshoot": 0.1}


# ---- the velocity filter ---------------------------------------------------------

@pytest.mark.parametrize("dt", [1e-3, 2.5e-3])
def test_filter_dc_gain_is_one(dt):
    """A ramp of slope c: the estimate settles at c, whatever the sample period."""
    est = FilteredDifference(40.0)
    for k in range(2000):
        v = est.update(-0.7 * k * dt + 0.1, k * dt)
    assert v == pytest.approx(-0.7, rel=1e-9)


@pytest.mark.parametrize("cutoff", [10.0, 40.0])
def test_filter_lags_by_its_time_constant(cutoff):
    """A velocity step reaches 1 - 1/e of its size after tau = 1 / (2 pi f_c), not before."""
    tau = 1.0 / (2 * math.pi * cutoff)
    n = 100
    dt = tau / n
    est = FilteredDifference(cutoff)
    est.update(0.0, 0.0)
    for k in range(1, n + 1):
        v = est.update(2.0 * k * dt, k * dt)
        if k == n // 2:                          # half way: a first-order lag's value
            assert v == pytest.approx(2.0 * (1 - math.exp(-0.5)), rel=1e-9)
    assert v == pytest.approx(2.0 * (1 - 1 / math.e), rel=1e-9)


def test_filter_ignores_a_sample_that_is_not_later():
    est = FilteredDifference(40.0)
    est.update(0.0, 0.0)
    v = est.update(0.01, 0.001)
    assert est.update(5.0, 0.001) == v          # same time: no division by zero, no jump


# ---- the swing-up law ------------------------------------------------------------

angles = st.floats(-math.pi, math.pi)
rates = st.floats(-15.0, 15.0)


@settings(max_examples=300, deadline=None)
@given(theta=angles, omega=rates)
def test_swing_up_pumps_energy_towards_the_target(theta, omega):
    """Cart at rest in the centre (no centring term): the force's power into the pole,
    ``m_p L omega cos(theta) xddot``, is positive below the target energy and negative
    above it (no kick: the pole moves or is away from hanging)."""
    e = pole_energy(theta, omega, RIG.m_p, RIG.L, RIG.g)
    e_up = RIG.m_p * RIG.g * RIG.L
    kick = abs(omega) < SETTINGS["omega_kick"] and e < -0.9 * e_up
    f = swing_up_force(theta, omega, 0.0, 0.0, SETTINGS, *MODEL)
    power = omega * math.cos(theta) * f
    target = 1.1 * e_up
    if not kick and abs(omega * math.cos(theta)) > 1e-6 and abs(e - target) > 1e-9:
        assert (power > 0) == (e < target), (e, target, f)


@settings(max_examples=300, deadline=None)
@given(theta=angles, omega=rates, gain=st.floats(0.1, 1e4))
def test_swing_up_acceleration_is_capped(theta, omega, gain):
    f = swing_up_force(theta, omega, 0.0, 0.0, {**SETTINGS, "k_energy": gain}, *MODEL)
    assert abs(f) <= (RIG.m_p + RIG.m_c) * SETTINGS["a_max"] * (1 + 1e-12)


def test_swing_up_kicks_from_rest_and_centres_the_cart():
    m = RIG.m_p + RIG.m_c
    assert swing_up_force(-math.pi, 0.0, 0.0, 0.0, SETTINGS, *MODEL) == pytest.approx(
        m * SETTINGS["a_kick"])
    # The PD term acts after the cap: a cart right of centre is pulled back.
    f = swing_up_force(-math.pi, 0.0, 0.1, 0.2, SETTINGS, *MODEL)
    assert f == pytest.approx(m * (SETTINGS["a_kick"] - 8.0 * 0.1 - 1.0 * 0.2))


def test_swing_up_coasts_near_upright():
    """Within ``coast`` of upright the pump's acceleration is capped at ``a_coast`` (the
    pole coasts up on its energy; no last push that leaves the cart running), outside at
    ``a_max``; the centring acts everywhere."""
    m = RIG.m_p + RIG.m_c
    coasting = {**SETTINGS, "coast": math.radians(45), "a_coast": 1.0}
    for theta, omega in ((math.radians(30), -3.0), (math.radians(-40), 4.0)):
        assert abs(swing_up_force(theta, omega, 0.0, 0.0, SETTINGS, *MODEL)) > 2 * m
        f = swing_up_force(theta, omega, 0.0, 0.0, coasting, *MODEL)
        assert f == pytest.approx(math.copysign(m * 1.0, f))
        assert swing_up_force(theta, omega, 0.0, 0.0, {**coasting, "a_coast": 0.0},
                              *MODEL) == 0.0
        assert swing_up_force(theta, omega, 0.1, 0.2, {**coasting, "a_coast": 0.0},
                              *MODEL) == pytest.approx(-m * (8.0 * 0.1 + 1.0 * 0.2))
    wide = math.radians(60)                      # outside the coast: as without it
    assert swing_up_force(wide, -3.0, 0.0, 0.0, coasting, *MODEL) == swing_up_force(
        wide, -3.0, 0.0, 0.0, SETTINGS, *MODEL)


def test_swing_up_settings_are_the_ones_it_reads():
    assert set(SETTINGS) | set(OPTIONAL) == set(SWING_UP_SETTINGS)
    for name in set(SWING_UP_SETTINGS) - set(OPTIONAL):
        without = {k: v for k, v in SETTINGS.items() if k != name}
        with pytest.raises(KeyError):            # from rest (the kick), then swinging
            swing_up_force(-math.pi, 0.0, 0.0, 0.0, without, *MODEL)
            swing_up_force(0.5, 1.0, 0.0, 0.0, without, *MODEL)


# ---- one RK4 ---------------------------------------------------------------------

def test_rk4_step_is_fourth_order():
    """Two decoupled oscillators: halving the step cuts the error 16-fold."""
    def f(t, x1, x2, x3, x4):
        return -x1, -4.0 * x3

    def error(n):
        x, h = (1.0, 0.0, 0.5, 0.0), 1.0 / n
        for i in range(n):
            x = rk4_step(f, i * h, *x, h)
        return abs(x[0] - math.cos(1.0)) + abs(x[2] - 0.5 * math.cos(2.0))

    assert 14.0 < error(20) / error(40) < 18.0


def test_plant_and_rig_integrate_alike():
    """The rig without motor, friction and stops is eq. (29) unforced: the rig's physics
    and the plant's simulator, both on the one RK4 with the same step, agree to rounding."""
    p = RigParams(B_eq=0.0, F_coulomb=0.0, B_p=0.0, track_end=1e9, limit_switch=1e9)
    x0 = (0.3, -0.5, 0.1, 0.2)
    rig = RigPhysics(p, x0=x0)
    plant = CartPole(p.cart_pole, scenario("none", x0=x0), substeps=4)
    for _ in range(1000):
        rig.advance(1e-3)
        plant.advance(0.0, 1e-3)
    assert rig.x == pytest.approx(plant.x, rel=1e-9, abs=1e-12)
    assert abs(rig.x[0] - x0[0]) > 1.0           # it moved: the comparison means something
