"""The control layer's estimator and swing-up law, and the one RK4 of plant and rig."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from controller.estimators import FilteredDifference
import dataclasses

from controller.swingup import (OPTIONAL, OVERSHOOT_RANGE, SWING_UP_SETTINGS, EnergyTarget,
                                check_settings, pole_energy, swing_up_force)
from plant import CartPole, scenario
from plant.model import rk4_step
from plant.rig import RigParams, RigPhysics

RIG = RigParams().cart_pole
MODEL = (RIG.m_p, RIG.m_c, RIG.L, RIG.g)
SETTINGS = {"v_pump": 0.45, "q_band": 0.1, "k_vel": 30.0, "a_max": 5.0, "k_x": 8.0,
            "k_v": 1.0, "a_kick": 2.0, "omega_kick": 0.2, "band": 0.1, "overshoot": 0.1}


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


def _swing(params: RigParams, settings: dict, x0, seconds: float, period: float = 1e-3):
    """The swing-up law on the rig's physics at ``period``, as the master runs it (the
    calibrated back-EMF and viscous friction added, the DAC's +-10 V). Returns the pole's
    energy (the model's, over the upright energy) at each turning point and each pass over
    the top, in order, and the largest |x|."""
    cal = RigParams()
    kb = cal.motor.back_emf_damping + cal.B_eq
    rig = RigPhysics(params, x0=x0)
    rig.armed = True
    cp, e_up = cal.cart_pole, cal.cart_pole.m_p * cal.cart_pole.g * cal.cart_pole.L
    peaks, x_max, prev = [], 0.0, None
    for _ in range(int(round(seconds / period))):
        theta, omega, x, v = rig.x
        theta = math.remainder(theta, 2 * math.pi)
        if prev is not None and ((prev[1] > 0) != (omega > 0) or (
                (prev[0] > 0) != (theta > 0) and abs(theta) < 1.0)):
            peaks.append(pole_energy(theta, omega, cp.m_p, cp.L, cp.g) / e_up)
        prev = theta, omega
        u = swing_up_force(theta, omega, x, v, settings, cp.m_p, cp.m_c, cp.L, cp.g)
        volts = (u + kb * v) / cal.motor.force_per_volt
        rig.volts = max(-cal.dac_range, min(cal.dac_range, volts))
        rig.advance(period)
        x_max = max(x_max, abs(rig.x[2]))
    return peaks, x_max


PRESET_PUMP = {**SETTINGS, "k_v": 3.0, "coast": 0.8, "a_coast": 1.0, "overshoot": 0.0}


@pytest.mark.parametrize("friction", [1.0, 1.8])
def test_swing_up_pumps_to_the_target_on_a_cart_with_a_top_speed(friction):
    """From a small swing the pump raises the pole's energy at every turning point until it
    is within its band of the target, the cart inside the soft limits, and holds it there:
    on the calibrated rig and on one with 1.8 times its friction, where the motor tops out
    at 0.69 m/s."""
    rig = RigParams()
    rig = dataclasses.replace(rig, B_eq=rig.B_eq * friction,
                              F_coulomb=rig.F_coulomb * friction, B_p=rig.B_p * friction)
    peaks, x_max = _swing(rig, PRESET_PUMP, (math.pi - 0.2, 0.0, 0.0, 0.0), 15.0)
    first = next(i for i, e in enumerate(peaks) if e > 1.0 - PRESET_PUMP["band"])
    assert all(b > a for a, b in zip(peaks[:first], peaks[1:first + 1])), peaks
    assert first <= 16, peaks
    assert all(0.8 < e < 1.05 for e in peaks[first:]), peaks
    assert x_max < 0.30


def test_swing_up_takes_energy_out_above_its_target():
    """A pole with half again the upright energy, which would go over the top on its own: the
    pump takes the surplus out before it gets there, and the pole turns back within its
    target's band at every turning point after."""
    omega = math.sqrt(2.5 * RIG.g / ((2.0 / 3.0) * RIG.L))       # 1.5 E_up at the bottom
    peaks, _ = _swing(RigParams(), PRESET_PUMP, (math.pi, omega, 0.0, 0.0), 8.0)
    assert len(peaks) >= 3 and all(0.9 < e < 1.0 for e in peaks), peaks
    coasting, _ = _swing(RigParams(), {**PRESET_PUMP, "v_pump": 0.0, "a_kick": 0.0},
                         (math.pi, omega, 0.0, 0.0), 2.0)
    assert coasting[0] > 1.2                     # without the pump: over the top


@settings(max_examples=300, deadline=None)
@given(theta=angles, omega=rates, gain=st.floats(0.1, 1e4))
def test_swing_up_acceleration_is_capped(theta, omega, gain):
    f = swing_up_force(theta, omega, 0.0, 0.0, {**SETTINGS, "k_vel": gain}, *MODEL)
    assert abs(f) <= (RIG.m_p + RIG.m_c) * SETTINGS["a_max"] * (1 + 1e-12)


# ---- the energy target, pass by pass ---------------------------------------------

ADAPT = {"overshoot": 0.15, "coast": 0.8, "adapt": 1.0}


def _pass(target, samples):
    for theta, omega in samples:
        out = target.update(theta, omega)
    return out


def test_energy_target_takes_a_pass_over_the_top_off():
    """Over the top at omega: (2/3) L omega^2 / g of the upright energy too much, once."""
    t = EnergyTarget(ADAPT, RIG.L, RIG.g)
    over = _pass(t, [(-0.5, 2.0), (-0.01, 2.0), (0.01, 2.0), (-0.01, -2.0), (0.01, 2.0)])
    miss = 2.0 * RIG.L * 4.0 / (3.0 * RIG.g)
    assert t.misses == [pytest.approx(miss)]
    assert over == pytest.approx(0.15 - miss)
    _pass(t, [(0.9, 2.0), (-0.5, 2.0), (-0.01, 1.0), (0.01, 1.0)])   # a new pass
    assert len(t.misses) == 2 and t.overshoot == pytest.approx(over - miss / 4)


@pytest.mark.parametrize("upright", [0.0, -0.0])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_energy_target_sees_a_pass_over_the_upright_count_as_over_the_top(upright, direction):
    """A quantized encoder reads exactly 0 (or -0.0) at upright: a pole racing over the top
    through that count is over the top, not turned back at 0 with no miss (on the real clock
    such passes came at 1.5 to 1.9 rad/s, pass after pass, and never into the window)."""
    t = EnergyTarget(ADAPT, RIG.L, RIG.g)
    w = 1.8 * direction
    step = 0.0015 * direction
    _pass(t, [(-0.5 * direction, w), (-step, w), (upright, w), (step, w), (2 * step, w)])
    assert t.misses == [pytest.approx(2.0 * RIG.L * w * w / (3.0 * RIG.g))]
    t = EnergyTarget(ADAPT, RIG.L, RIG.g)   # one that does turn back on that count
    _pass(t, [(-0.5 * direction, w), (-step, 0.1 * w), (upright, 0.0), (-step, -0.1 * w)])
    assert t.misses == [pytest.approx(math.cos(step) - 1.0)]


def test_energy_target_adds_a_pass_that_turns_back():
    """Turned back at 30 deg: 1 - cos(30 deg) short, added once; with adapt = 0.5, half."""
    t = EnergyTarget({**ADAPT, "adapt": 0.5}, RIG.L, RIG.g)
    th = math.radians(30)
    out = _pass(t, [(-0.7, 2.0), (-th - 0.01, 0.3), (-th, 0.0), (-th - 0.01, -0.3),
                    (-th, 0.01), (-th - 0.02, -0.3)])
    assert t.misses == [pytest.approx(math.cos(th) - 1.0)]
    assert out == pytest.approx(0.15 + 0.5 * (1.0 - math.cos(th)))


@settings(max_examples=100, deadline=None)
@given(omegas=st.lists(st.floats(0.1, 30.0), min_size=1, max_size=30))
def test_energy_target_stays_in_its_range(omegas):
    t = EnergyTarget(ADAPT, RIG.L, RIG.g)
    for w in omegas:             # one pass over the top each, then out of the zone
        _pass(t, [(-0.1, w), (0.1, w), (1.0, w)])
    assert OVERSHOOT_RANGE[0] <= t.overshoot <= OVERSHOOT_RANGE[1]
    assert len(t.misses) == len(omegas)


def test_energy_target_without_adapt_stays_put():
    t = EnergyTarget({**ADAPT, "adapt": 0.0}, RIG.L, RIG.g)
    assert _pass(t, [(-0.1, 5.0), (0.1, 5.0)]) == 0.15 and t.misses == []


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
    for theta, omega in ((math.radians(30), -3.0), (math.radians(-40), 8.0)):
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


@pytest.mark.parametrize("change, message", [
    ({"k_energy": 3.0}, "setting 'k_energy' is not allowed: choose from v_pump"),
    ({"band": 0.0}, r"band=0.0 is not allowed: a finite number > 0"),
    ({"q_band": math.nan}, r"q_band=nan is not allowed: a finite number > 0"),
    ({"v_pump": -0.1}, r"v_pump=-0.1 is not allowed: a finite number >= 0"),
    ({"k_x": True}, r"k_x=True is not allowed"),
    ({"a_max": "5"}, r"a_max='5' is not allowed"),
])
def test_swing_up_settings_are_checked_by_name(change, message):
    with pytest.raises(ValueError, match=message):
        check_settings({**SETTINGS, **change})
    without = {k: v for k, v in SETTINGS.items() if k != "k_vel"}
    with pytest.raises(ValueError, match="swing-up settings lack k_vel"):
        check_settings(without)
    assert check_settings(SETTINGS) == SETTINGS


def test_a_preset_refuses_swing_up_settings_the_law_cannot_take():
    from cartpole.hil.presets import PRESETS

    spec = PRESETS["swingup"]
    with pytest.raises(ValueError, match=r"band=0 is not allowed: a finite number > 0"):
        dataclasses.replace(spec, swingup={**spec.swingup, "band": 0})


def test_swing_up_settings_take_any_real_number_and_name_one_too_large():
    import fractions

    import numpy as np

    for v in (np.int64(30), np.float32(30.0), fractions.Fraction(30)):
        assert check_settings({**SETTINGS, "k_vel": v})["k_vel"] == 30.0
    with pytest.raises(ValueError, match=r"k_vel=1000000000.* is not allowed: a finite number"):
        check_settings({**SETTINGS, "k_vel": 10 ** 400})
    assert check_settings({**SETTINGS, "overshoot": -0.1})["overshoot"] == -0.1
    with pytest.raises(ValueError, match=r"overshoot=-0.7 is not allowed: a number in \[-0.6, 1\]"):
        check_settings({**SETTINGS, "overshoot": -0.7})


def test_a_presets_swing_up_settings_are_what_was_checked():
    """A copy, read-only: changing the dict it was made from, or it, changes nothing that runs."""
    from cartpole.hil.presets import PRESETS, SWINGUP

    spec = PRESETS["swingup"]
    mine = dict(SWINGUP)
    made = dataclasses.replace(spec, swingup=mine)
    mine["band"] = 0.0
    assert made.swingup["band"] == SWINGUP["band"] > 0
    with pytest.raises(TypeError):
        made.swingup["band"] = 0.0
    with pytest.raises(TypeError):
        spec.swingup["k_vel"] = math.nan


def test_swing_up_refuses_a_state_that_is_not_finite_and_wraps_the_angle():
    for bad in ((math.nan, 1.0, 0.0, 0.0), (0.5, math.nan, 0.0, 0.0), (0.5, 1.0, math.inf, 0.0),
                (0.5, 1.0, 0.0, -math.inf)):
        with pytest.raises(ValueError, match="each must be finite"):
            swing_up_force(*bad, SETTINGS, *MODEL)
    with pytest.raises(ValueError, match="overshoot=nan"):
        swing_up_force(0.5, 1.0, 0.0, 0.0, SETTINGS, *MODEL, overshoot=math.nan)
    coasting = {**SETTINGS, "coast": 0.8, "a_coast": 1.0}
    for k in (-2, 1, 3):
        assert swing_up_force(0.1 + 2 * math.pi * k, -1.0, 0.0, 0.0, coasting, *MODEL) == \
            pytest.approx(swing_up_force(0.1, -1.0, 0.0, 0.0, coasting, *MODEL))


def test_energy_target_wraps_the_angle_skips_a_sample_that_is_not_finite_and_starts_in_range():
    t = EnergyTarget(ADAPT, RIG.L, RIG.g)
    _pass(t, [(2 * math.pi - 0.1, 2.0), (2 * math.pi + 0.1, 2.0)])
    assert len(t.misses) == 1                    # over the top, seen through 2 pi
    t = EnergyTarget(ADAPT, RIG.L, RIG.g)
    _pass(t, [(-0.1, 2.0), (0.1, math.nan), (0.1, 2.0)])
    assert all(math.isfinite(m) for m in t.misses) and len(t.misses) == 1
    assert EnergyTarget({**ADAPT, "overshoot": 5.0}, RIG.L, RIG.g).overshoot == OVERSHOOT_RANGE[1]
