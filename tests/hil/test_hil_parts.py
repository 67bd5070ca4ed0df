"""The HIL loop's parts one by one: faults, safety checks, pacing, log, signals, clean-up."""
import csv
import io
import math
import os
import re
import signal
from pathlib import Path

import pytest

from cartpole.hil import loop, master
from cartpole.hil.faults import (GLITCH_COUNTS, NODE_FAULTS, SIM_FAULTS, FaultInjector,
                                 check_faults)
from cartpole.hil.master import HilConfig, run_hil
from cartpole.hil.presets import PRESETS, RIG_MODEL
from cartpole.hil.rig import RigSample, VirtualClock
from cartpole.hil.rigs.sim import SimRig
from cartpole.signals import deferred_signals
from plant.rig import RigParams, RigPhysics, zero_code


# ---- one fault plan ----------------------------------------------------------------

def test_each_backend_takes_its_own_faults_only():
    assert check_faults({"push_at": 1, "push": -0.5}) == {"push_at": 1.0, "push": -0.5}
    with pytest.raises(ValueError, match="fault 'silent_after' is not allowed: choose one of "
                                         "estop_at, glitch_at"):
        check_faults({"silent_after": 1.0}, SIM_FAULTS)
    with pytest.raises(ValueError, match="fault 'push_at' is not allowed: choose one of "
                                         "silent_after"):
        check_faults({"push_at": 1.0}, NODE_FAULTS)
    with pytest.raises(ValueError, match=r"^duplicate_every=2.5 is not allowed: it must be an "
                                         r"integer >= 1$"):
        check_faults({"duplicate_every": 2.5}, NODE_FAULTS, prefix="")


def test_the_injector_latches_the_estop_and_fires_a_glitch_and_a_push_once():
    plan = check_faults({"estop_at": 2.0, "glitch_at": 1.0, "push_at": 1.0, "push": 0.3})
    ph = RigPhysics()
    ph.armed = True
    faults = FaultInjector(plan)
    faults.at_sample(0.5, ph)
    assert (faults.estop, faults.glitch, ph.x[3], ph.armed) == (False, 0, 0.0, True)
    faults.at_sample(1.0, ph)
    assert (faults.glitch, ph.x[3]) == (GLITCH_COUNTS, 0.3)
    faults.at_sample(1.5, ph)
    assert ph.x[3] == 0.3                       # the push once, not every sample since
    faults.at_sample(2.0, ph)
    assert faults.estop and not ph.armed
    ph.armed = True
    faults.at_sample(2.5, ph)
    assert faults.estop and not ph.armed        # latched: it stays pressed
    assert "glitch_at" in plan                  # the plan itself is not used up
    assert FaultInjector(plan).glitch == 0


def test_sim_rig_and_node_play_the_same_glitch():
    """The in-process rig and the UDP node inject a glitch through the one injector."""
    from cartpole.hil.node import RigNode

    clock = VirtualClock()
    rig = SimRig(clock, faults={"glitch_at": 0.0})
    rig.home()
    node = RigNode(port=0, key=bytes(32), faults={"glitch_at": 0.0}, priority="normal")
    try:
        assert isinstance(rig.faults, FaultInjector) and isinstance(node.faults, FaultInjector)
        assert rig.read().pole_counts == GLITCH_COUNTS
        node._key = bytes(32)
        node._sample(1)
        assert node.faults.glitch == GLITCH_COUNTS
    finally:
        node.sock.close()


# ---- safety checks, pacing, statistics ---------------------------------------------

CFG = HilConfig()


def sample(t=1.0, pole=0, x=0.0, **flags):
    kw = dict(limit_left=False, limit_right=False, estop=False, armed=True) | flags
    return RigSample(t, pole, round(x / RigParams().cart_m_per_count), 0.0, x, **kw)


@pytest.mark.parametrize("bad, reason", [
    (dict(estop=True), "emergency stop at t=1.000 s"),
    (dict(armed=False), "the rig disarmed itself at t=1.000 s"),
    (dict(limit_right=True), "limit switch right at t=1.000 s"),
    (dict(x=0.31), "soft limit: cart at x=0.310 m beyond +-0.3 m"),
])
def test_safety_stops_on_each_condition(bad, reason):
    safety = loop.Safety(CFG, RigParams(), 1e-3)
    safety.check(sample())                      # a sound sample passes
    with pytest.raises(loop.SafeStop, match=f"^{re.escape(reason)}"):
        safety.check(sample(t=1.0, **bad))


def test_safety_tells_a_glitch_from_a_fast_swing_after_a_stall():
    p = RigParams()
    jump = round(0.5 / p.pole_rad_per_count)    # 0.5 rad
    safety = loop.Safety(CFG, p, 1e-3)
    safety.check(sample(t=1.0))
    safety.check(sample(t=1.010, pole=jump))    # 50 rad/s over a 10 ms stall: real
    with pytest.raises(loop.SafeStop, match="encoder glitch: the pole counter jumped"):
        safety.check(sample(t=1.011, pole=2 * jump))    # the same in 1 ms: not


def test_the_watchdog_counts_sensor_silence_in_time():
    safety = loop.Safety(HilConfig(max_silence=0.01), RigParams(), 1e-3)
    safety.check(sample(t=0.1), t_read=0.1)
    safety.no_sample(0.105)
    safety.check(sample(t=0.106), t_read=0.106)  # a fresh one restarts the silence
    for t in (0.107, 0.110, 0.115):
        safety.no_sample(t)
    assert safety.silence_max == pytest.approx(0.009)
    with pytest.raises(loop.SafeStop, match=r"^watchdog: no fresh sensor sample for 10.0 ms "
                                            r"\(bound 10.0 ms\) since the read at t=0.106 s"):
        safety.no_sample(0.116)


def test_the_pole_time_constant_is_eq29s_unstable_pole():
    # eq. (29) upright, no force: theta'' = g m_t / (L (4/3 m_t - m_p)) theta
    cp = RigParams().cart_pole
    m_t = cp.m_p + cp.m_c
    want = 1.0 / math.sqrt(cp.g * m_t / (cp.L * (4.0 / 3.0 * m_t - cp.m_p)))
    assert loop.pole_time_constant(cp) == pytest.approx(want, rel=1e-6)
    assert 0.19 < want < 0.2                    # the IP02's long pendulum
    # a longer pole falls slower: the bounds follow the rig
    from dataclasses import replace
    assert loop.pole_time_constant(replace(cp, L=2 * cp.L)) > want


def test_the_default_bounds_are_shares_of_the_time_constant():
    tau = loop.pole_time_constant(RigParams().cart_pole)
    b = HilConfig().timing()
    assert (b.tau_s, b.window_s) == (tau, tau)
    assert b.max_silence_s == pytest.approx(tau / 10) and b.max_lateness_s == pytest.approx(tau / 4)
    assert b.max_late_periods == math.ceil(tau / 10 / 1e-3) == 20
    assert HilConfig(rate=200.0).timing().max_late_periods == 4
    given = HilConfig(max_silence=0.05, max_lateness=0.1, max_late_periods=7).timing()
    assert (given.max_silence_s, given.max_lateness_s, given.max_late_periods) == (0.05, 0.1, 7)


def test_the_nodes_own_watchdog_outlasts_the_masters_bounds():
    """The master stops first, saying why; the node's watchdog is the backstop."""
    from cartpole.hil.protocol import NODE_WATCHDOG_S

    b = HilConfig().timing()
    assert NODE_WATCHDOG_S > max(b.max_silence_s, b.max_lateness_s)


def test_accumulated_lateness_sums_over_one_time_constant():
    clock = VirtualClock()
    stats = loop.Stats(CFG, 4, 1e-3)
    bounds = loop.TimingBounds(0.2, 0.02, 0.05, 0.2, 20)
    pacer = loop.Pacer(clock, 1e-3, 20, stats, bounds)
    pacer.late(1.0, 0.03)                       # a 30 ms stall
    pacer.late(1.1, 0.015)
    assert pacer.behind == pytest.approx(0.045)
    pacer.late(1.25, 0.015)                     # the first has left the window
    assert pacer.behind == pytest.approx(0.03) and stats.lateness_max == pytest.approx(0.045)
    with pytest.raises(loop.SafeStop, match=r"^accumulated lateness: the loop lost 50.0 ms "
                                            r"beyond its schedule over the last 200 ms "
                                            r"\(bound 50.0 ms\) at t=1.260 s"):
        pacer.late(1.26, 0.02)


def test_lateness_is_the_time_lost_between_reads_not_a_steady_delay():
    stats = loop.Stats(CFG, 4, 1e-3)
    pacer = loop.Pacer(VirtualClock(), 1e-3, 20, stats, loop.TimingBounds(0.2, 0.02, 0.05, 0.2, 20))
    for k in range(400):                        # 0.9 ms late every period: nothing lost
        pacer.read_at(k * 1e-3 + 0.9e-3)
    assert pacer.behind == pytest.approx(0.0, abs=1e-9)
    pacer.read_at(0.4409)                       # a 41 ms stall: 40 ms lost
    assert pacer.behind == pytest.approx(0.040)
    pacer.read_at(0.4419)
    with pytest.raises(loop.SafeStop, match="accumulated lateness: the loop lost 51.0 ms"):
        pacer.read_at(0.4539)                   # 11 ms more within 200 ms


@pytest.mark.parametrize("name", ["kalman", "difference", "model"])
def test_the_laws_get_the_estimators_angle_and_position_on_the_samples_scale(name):
    # Counts from hanging: upright is 2048 counts, theta = counts * res - pi, wrapped; a
    # Kalman filter smooths 2 counts of noise off both, the difference passes them on.
    p = RigParams()
    est = loop.Estimator(HilConfig(estimator=name), p)
    rng = __import__("random").Random(1)
    errors, raw = [], []
    for k in range(3000):
        pole = 2048 + rng.randint(-2, 2) + (k // 1000 - 1)      # theta -1, 0, +1 count
        cart = 1000 + rng.randint(-2, 2)
        theta = math.remainder(pole * p.pole_rad_per_count - math.pi, 2 * math.pi)
        x = cart * p.cart_m_per_count
        got = est.update(RigSample(k * 1e-3, pole, cart, theta, x, False, False, False, True))
        est.applied(0.0)
        true = ((k // 1000 - 1) * p.pole_rad_per_count, 1000 * p.cart_m_per_count)
        if k % 1000 > 500:
            errors.append((got[0] - true[0], got[2] - true[1]))
            raw.append((theta - true[0], x - true[1]))
    rms = [math.sqrt(sum(e[i] ** 2 for e in errors) / len(errors)) for i in (0, 1)]
    rms_raw = [math.sqrt(sum(e[i] ** 2 for e in raw) / len(raw)) for i in (0, 1)]
    assert all(abs(e[0]) < 0.01 for e in errors)        # on the sample's scale: no 2 pi off
    if name != "difference":
        assert rms[0] < 0.5 * rms_raw[0] and rms[1] < 0.5 * rms_raw[1]
    else:
        assert errors == raw


@pytest.mark.parametrize("extra", [0, 1, 2])
def test_the_sim_rig_holds_a_command_back_extra_delay_samples_beyond_the_daqs_one(extra):
    rig = SimRig(VirtualClock(), placed=(0.0, 0.0, 0.0, 0.0), extra_delay_samples=extra)
    rig.open()
    rig.arm()
    zero = zero_code(rig.params)
    reached = []
    for k in range(8):
        rig.clock.sleep_until(k * 1e-3)
        rig.read()
        reached.append(rig._active)          # what reaches the DAC at this sample
        rig.write_code(zero + 100 + k)       # written in period k
    # the command of period k reaches the DAC at sample k + 1 + extra
    assert reached == [zero] * (1 + extra) + [zero + 100 + k for k in range(7 - extra)]
    rig.zero_output()                        # nothing still on its way comes out after it
    for k in range(8, 8 + extra + 2):
        rig.clock.sleep_until(k * 1e-3)
        rig.read()
        assert rig._active == zero


def test_the_model_filter_takes_the_force_as_late_as_the_rigs_dac_does():
    # A card's DAC acts at once, the sim rig's and the UDP node's at the next sample.
    from cartpole.hil.rigs.udp import UdpRig
    from cartpole.hil.rig import Rig

    assert (Rig.write_delay_samples, SimRig.write_delay_samples,
            UdpRig.write_delay_samples) == (0, 1, 1)
    p = RigParams()
    for delay in (0, 1):
        est = loop.Estimator(HilConfig(estimator="model"), p, delay)
        assert est.model.delay == delay
        # the part on the cart, the master's compensation taken off by the loop
        est.applied(3.0)
        assert est.model.forces[-1] == 3.0
    assert loop.Estimator(HilConfig(estimator="kalman"), p, 1).model is None


@pytest.mark.parametrize("bad", [-1, 1.0, True, 101, "1"])
def test_the_sim_rig_refuses_an_extra_delay_that_is_not_one(bad):
    with pytest.raises(ValueError, match=f"extra_delay_samples={bad!r} is not allowed"):
        SimRig(VirtualClock(), extra_delay_samples=bad)


def test_the_kalman_filter_is_designed_for_the_configs_encoder_noise():
    from controller.estimators import JERK_CART, JERK_POLE, NOISE_COUNTS, kalman_gain

    p = RigParams()
    assert HilConfig().kalman_noise_counts == NOISE_COUNTS
    for n in (0, NOISE_COUNTS, 5):
        est = loop.Estimator(HilConfig(estimator="kalman", kalman_noise_counts=n), p)
        assert est.pole.M == kalman_gain(1e-3, JERK_POLE, p.pole_rad_per_count, n)[0]
        assert est.cart.M == kalman_gain(1e-3, JERK_CART, p.cart_m_per_count, n)[0]
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match=f"kalman_noise_counts={bad!r} is not allowed"):
            HilConfig(kalman_noise_counts=bad)


def test_the_compensation_cancels_a_share_of_the_coulomb_friction_while_balancing_only():
    p = RigParams()
    kb = p.motor.back_emf_damping + p.B_eq
    none, some = loop.Compensation(p), loop.Compensation(p, 0.75)
    for v in (-0.2, -0.004, 0.0, 0.003, 0.05):
        assert none.force(v, True) == pytest.approx(kb * v)
        assert some.force(v, False) == pytest.approx(kb * v)       # the swing-up's own loop
        assert some.force(v, True) == pytest.approx(
            kb * v + 0.75 * p.F_coulomb * math.tanh(v / loop.COULOMB_BAND))
    # a moving cart gets the share of the rig's Coulomb friction, a cart at rest none of it
    assert some.force(0.1, True) - kb * 0.1 == pytest.approx(0.75 * p.F_coulomb, rel=1e-6)
    assert some.force(0.0, True) == 0.0


@pytest.mark.parametrize("bad", [-0.1, 1.5, math.nan, True, "0.5"])
def test_a_coulomb_compensation_that_is_no_share_is_refused_naming_it(bad):
    import dataclasses

    for make in (lambda: HilConfig(coulomb_compensation=bad),
                 lambda: dataclasses.replace(PRESETS["catch"], coulomb_compensation=bad)):
        with pytest.raises(ValueError, match=rf"^coulomb_compensation={re.escape(repr(bad))} is "
                                             r"not allowed: a number from 0 to 1"):
            make()
    assert HilConfig().coulomb_compensation == PRESETS["catch"].coulomb_compensation
    assert HilConfig(coulomb_compensation=0).coulomb_compensation == 0.0


def test_the_rig_presets_page_states_the_handover_window_that_runs():
    """docs/explanation/rig-presets.md quotes the swing-up preset's window and the pole's time
    constant as the code has them."""
    spec = PRESETS["swingup"]
    tau = loop.pole_time_constant(RigParams().cart_pole)
    page = " ".join((Path(__file__).resolve().parents[2] / "docs" / "explanation" /
                     "rig-presets.md").read_text().split())
    assert (f"within {spec.handover_deg:g} degrees of upright, its unstable mode `theta + tau "
            f"omega` (`tau` = {tau:.3f} s, the pole's time constant) within "
            f"{spec.handover_mode_deg:g} degrees and the cart within {spec.handover_x:g} m of "
            f"the centre and slower than {spec.handover_v:g} m/s") in page
    assert f"window's angle of {spec.handover_deg:g} degrees" in page
    assert f"its mode bound of {spec.handover_mode_deg:g} degrees" in page


def test_angle_limit_applies_while_balancing():
    safety = loop.Safety(CFG, RigParams(), 1e-3)
    safety.check_balancing(math.radians(29.9), 1.0)
    with pytest.raises(loop.SafeStop, match="pole angle -30.1 deg beyond"):
        safety.check_balancing(math.radians(-30.1), 1.0)


def test_the_handover_waits_for_a_state_the_balancing_law_takes_like_a_catch():
    """The swing-up preset's window: near upright, the pole's unstable mode theta + tau omega
    small (coming up slowly, not falling away or racing over the top), the cart slow and
    near the centre."""
    spec = PRESETS["swingup"]
    tau = loop.pole_time_constant(RigParams().cart_pole)
    theta = math.radians(spec.handover_deg) * 0.9
    coming_up = -theta / tau                     # the unstable mode at 0: it reaches upright
    cart_v = spec.handover_v * 0.5

    def hands_over(theta, omega, x, v):
        return loop.Control(None, spec, RigParams(), 1e-3).handed_over(theta, omega, x, v, 2.0)

    assert hands_over(theta, coming_up, 0.0, cart_v)
    assert hands_over(-theta, -coming_up, 0.0, -cart_v)
    assert not hands_over(theta, 0.0, 0.0, cart_v)          # at rest there: it falls away
    assert not hands_over(theta, 3 * coming_up, 0.0, cart_v)   # racing over the top
    assert not hands_over(theta, coming_up, 0.0, 2 * spec.handover_v)   # the cart running
    assert not hands_over(theta, coming_up, 1.1 * spec.handover_x, cart_v)
    assert not hands_over(math.radians(spec.handover_deg) * 1.1, coming_up, 0.0, cart_v)
    control = loop.Control(None, spec, RigParams(), 1e-3)
    assert control.handed_over(theta, coming_up, 0.0, cart_v, 2.0)
    assert (control.mode, control.balance_start) == ("balance", 2.0)
    assert not control.handed_over(theta, coming_up, 0.0, cart_v, 2.1)   # once


class LawAsFmu:
    """The controller FMU's law without FMI: one sample per step, as the FMU takes them."""

    def __init__(self, law):
        self.law, self.in_values, self.steps = law, [0.0] * 4, []

    def step(self, t, h):
        self.steps.append((t, tuple(self.in_values)))
        return [self.law.step(*self.in_values)]


def _rig_law():
    import controller
    from cartpole.hil.presets import RIG_GAINS

    return controller.make_controller(controller.preset("astdtsmc", Ts=1e-3, **RIG_GAINS))


def _state(t):                  # a smooth balancing motion: the pole and cart swaying
    w = 2 * math.pi
    return (0.02 * math.sin(w * t), 0.02 * w * math.cos(w * t), 0.05 * math.sin(w * t / 2),
            0.05 * w / 2 * math.cos(w * t / 2))


@pytest.mark.parametrize("late", [2, 4, 8])
def test_a_late_sample_steps_the_law_through_the_periods_it_missed(late):
    """A sample ``late`` periods after the last (a stall): the FMU is stepped once per period
    that passed, its inputs on the straight line between the two samples, so the force is the
    one of a law that saw every sample (within 2 %); stepped once, the law's finite-difference
    zdot reads the stall's change of z as one period's and the force jumps."""
    period = 1e-3
    reference = LawAsFmu(_rig_law())
    ctrl = loop.Control(reference, PRESETS["catch"], RigParams(), period)
    times = [k * period for k in range(100)] + [(99 + late) * period]
    for t in times[:-1] + [k * period for k in range(100, 100 + late)]:
        u_every = ctrl.fmu_force(*_state(t), t)
    stalled = LawAsFmu(_rig_law())
    ctrl = loop.Control(stalled, PRESETS["catch"], RigParams(), period)
    for t in times:
        u = ctrl.fmu_force(*_state(t), t)
    assert len(stalled.steps) == 100 + late
    assert [s[0] for s in stalled.steps] == pytest.approx([k * period for k in range(100 + late)])
    assert stalled.steps[-1][1] == pytest.approx(_state(times[-1]))
    assert u == pytest.approx(u_every, rel=0.02)
    once = _rig_law()
    for t in times:
        u_once = once.step(*_state(t))
    assert abs(u_once - u_every) > 10 * abs(u - u_every)


def test_the_law_is_stepped_once_per_sample_on_time_and_after_a_handover():
    law = LawAsFmu(_rig_law())
    ctrl = loop.Control(law, PRESETS["swingup"], RigParams(), 1e-3)
    ctrl.mode = "swingup"
    for k, t in enumerate((5.0, 5.00102, 5.00198, 5.0033)):    # jitter, then 1.3 periods
        ctrl.fmu_force(*_state(t), t)
        assert len(law.steps) == k + 1
    ctrl.t_last = 0.0                                   # long ago: a handover starts afresh
    assert ctrl.handed_over(0.01, -0.05, 0.0, 0.0, 9.0)
    ctrl.fmu_force(*_state(9.0), 9.0)
    assert len(law.steps) == 5 and law.steps[-1][0] == 0.0


@pytest.mark.parametrize("field, value", [("handover_mode_deg", 0.0), ("handover_v", -1.0),
                                          ("handover_v", math.nan), ("handover_deg", "15")])
def test_a_preset_refuses_a_handover_window_that_is_not_one(field, value):
    import dataclasses

    with pytest.raises(ValueError, match=rf"{field}={value!r} is not allowed: a number > 0"):
        dataclasses.replace(PRESETS["swingup"], **{field: value})


def test_pacer_realigns_after_an_overrun_and_stops_after_too_many():
    clock = VirtualClock()
    stats = loop.Stats(CFG, 4, 1e-3)
    pacer = loop.Pacer(clock, 1e-3, 2, stats)
    assert pacer.next_period(0) == 1
    clock.t = 3.5e-3                            # period 1's work ran to 3.5 ms
    assert pacer.next_period(1) == 4 and stats.overruns == 1
    clock.t = 5.5e-3
    with pytest.raises(loop.SafeStop, match=r"2 consecutive overruns \(bound 2;"):
        pacer.next_period(4)
    assert stats.late_run_max == 2


def test_stats_count_balance_only_once_balancing():
    stats = loop.Stats(CFG, 4, 1e-3)
    stats.period_done(0.5, -0.1, math.radians(90), False, 1.0, 10.0)
    stats.balance_start = 0.5
    stats.period_done(0.501, 0.05, math.radians(-2), True, -10.0, 10.0)
    assert (stats.samples, stats.saturated, stats.max_abs_x) == (2, 1, 0.1)
    assert stats.max_abs_theta_bal == pytest.approx(2.0)
    assert stats.iae_theta == pytest.approx(2.0e-3) and stats.balanced_s == pytest.approx(1e-3)


def test_log_writer_streams_rows_and_ends_with_the_stop_line():
    buf = io.StringIO()
    buf.close = lambda: None
    log = loop.LogWriter(buf, virtual=True)
    log.row(0, 0.0, sample(t=0.0001, pole=7, x=0.01), 1e-6, 0.0, 0.0, 0.0, 0.0, "balance",
            0.5, -0.25, 1.5, 1.25)
    assert log.flush_due(0) and not log.flush_due(1)    # every 100 periods when virtual
    log.close("duration reached")
    rows = list(csv.reader(io.StringIO(buf.getvalue())))
    assert rows[0] == list(loop.LOG_FIELDS) and rows[-1] == ["#", "stop: duration reached"]
    row = dict(zip(rows[0], rows[1]))
    assert (row["pole_counts"], row["mode"], row["omega"], row["flags"]) == (
        "7", "balance", "0.50000", "8")


# ---- signals ------------------------------------------------------------------------

def test_deferred_signals_record_and_restore():
    before = signal.getsignal(signal.SIGTERM)
    zeroed = []
    with deferred_signals(on_signal=lambda: zeroed.append(1)) as stop:
        assert stop() is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop() == "SIGTERM" and zeroed == [1]
        os.kill(os.getpid(), signal.SIGINT)
        assert stop() == "SIGTERM"              # the first one is the reason
    assert signal.getsignal(signal.SIGTERM) is before


def test_undeferred_signals_interrupt_at_once():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        with deferred_signals(defer=False) as stop:
            os.kill(os.getpid(), signal.SIGTERM)
    assert stop() is None                       # raised, not recorded
    assert signal.getsignal(signal.SIGTERM) is before


# ---- run_hil releases everything on every path ---------------------------------------

@pytest.fixture
def instances(monkeypatch):
    """The controller FMU instances run_hil makes, recorded."""
    made = []

    class Recorded(master.FmuInstance):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(master, "FmuInstance", Recorded)
    return made


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_a_log_that_fails_at_its_header_leaks_neither_fmu_nor_handlers(fmus, instances,
                                                                       tmp_path, monkeypatch):
    """A log whose first flush fails (ENOSPC: /dev/full behind the log's open): after the FMU
    is instantiated, before the loop's try; the instance is freed and the signal handlers
    stay as they were. (/dev/full as the log itself is a device: refused before, below.)"""
    import cartpole.hil.master as master

    with pytest.raises(ValueError, match="log '/dev/full' is a character device"):
        run_hil(HilConfig(controller=str(fmus[0]), clock="virtual", plots=False,
                          log="/dev/full"))
    assert instances == []               # refused before any FMU is instantiated
    monkeypatch.setattr(master, "open_file", lambda *a, **kw: open("/dev/full", "w"))
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    cfg = HilConfig(controller=str(fmus[0]), clock="virtual", plots=False,
                    log=str(tmp_path / "log.csv"))
    with pytest.raises(OSError):
        run_hil(cfg)
    assert len(instances) == 1 and instances[0].closed
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_an_unwritable_log_leaks_no_fmu(fmus, tmp_path, instances):
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="log '.*' cannot be created: '.*file' is a file, "
                                         "not a folder"):
        run_hil(HilConfig(controller=str(fmus[0]), clock="virtual", plots=False,
                          log=str(tmp_path / "file" / "log.csv")))
    assert instances == []               # refused before any FMU is instantiated


class BrokenRig(SimRig):
    def open(self):
        raise OSError("no such card")


def test_a_rig_that_fails_to_open_is_a_startup_failure_that_writes_nothing(
        fmus, tmp_path, instances):
    from cartpole.errors import StartupError

    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    rig = BrokenRig(VirtualClock())
    with pytest.raises(StartupError, match="the rig sim did not start: no such card; "
                                           "nothing was written"):
        run_hil(HilConfig(controller=str(fmus[0]), clock="virtual", plots=False,
                          log=str(tmp_path / "out" / "log.csv")), rig=rig)
    assert instances[0].closed
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers
    assert list(tmp_path.iterdir()) == []        # no log, no folder


def test_a_step_the_controller_fmu_refuses_stops_the_run_safely_naming_the_call(
        fmus, tmp_path, monkeypatch):
    """The loop steps the FMU through FmuInstance.step: at the 200th sample the real FMU is
    given a NaN angle, refuses the step, and the run stops there, naming the FMI call, with
    the rig zeroed and disarmed."""
    calls = []

    class Poisoned(master.FmuInstance):
        def step(self, t, h, inputs=None):
            calls.append(t)
            if len(calls) == 200:
                self.in_values[0] = float("nan")
            return super().step(t, h, inputs)

    monkeypatch.setattr(master, "FmuInstance", Poisoned)
    rig = SimRig(VirtualClock(), placed=PRESETS["catch"].placed)
    s = run_hil(HilConfig(controller=str(fmus[0]), preset="catch", clock="virtual",
                          plots=False, duration=2.0, log=str(tmp_path / "log.csv")), rig=rig)
    assert s["stop_reason"].startswith("controller FMU failed: controller FMU "
                                       f"({fmus[0].name}): fmi2DoStep failed with status "), s
    assert "theta=nan" in s["stop_reason"] and len(calls) == 200
    assert not s["duration_reached"]
    # The DAC holds the zero code (the safe output) and the amplifier is off.
    assert rig._active == rig._pending == zero_code(rig.params) and not rig.physics.armed


# ---- presets without hidden state ---------------------------------------------------

def test_rig_model_is_the_rigs_pole_and_cart():
    cp = RigParams().cart_pole
    assert RIG_MODEL == {"m_p": cp.m_p, "m_c": cp.m_c, "L": cp.L, "g": cp.g}


def test_a_tuning_point_runs_its_variant_and_leaves_the_presets_alone(fmus):
    from cartpole.studies import tune

    before = dict(PRESETS)
    v = tune.variant("swingup", {"lambda1": 5.5}, {"v_pump": 0.5, "handover_deg": 25.0})
    assert v.gains["lambda1"] == 5.5 and v.swingup["v_pump"] == 0.5
    assert v.handover_deg == 25.0 and "handover_deg" not in v.swingup
    s = tune.run_point("catch", {"lambda1": 5.5}, None, str(fmus[0]), 0.5)
    assert PRESETS == before
    assert s["preset"] == "catch" and s["controller_parameters"]["lambda1"] == 5.5
    assert PRESETS["catch"].gains["lambda1"] != 5.5


def test_hil_config_takes_a_preset_or_its_name():
    assert HilConfig(preset=PRESETS["swingup"]).preset_spec is PRESETS["swingup"]
    assert HilConfig(preset="swingup").preset_spec is PRESETS["swingup"]
    with pytest.raises(ValueError, match=r"preset=\['x'\] is not allowed: choose one of catch"):
        HilConfig(preset=["x"])


# ---- the loop's own work does not stall it --------------------------------------------

class BlockedFile(io.StringIO):
    """A log file whose writes block until released, as a disk busy flushing would."""

    def __init__(self):
        super().__init__()
        import threading
        self.release = threading.Event()
        self.closed_text = None

    def write(self, text):
        if self.tell():                         # the header goes through
            self.release.wait(10)
        return super().write(text)

    def close(self):
        self.closed_text = self.getvalue()
        super().close()


def test_a_blocked_log_write_holds_up_its_thread_not_the_loop():
    import time

    f = BlockedFile()
    log = loop.LogWriter(f, virtual=True)
    t = time.perf_counter()
    for k in range(300):                        # three hand-overs; the first write blocks
        log.row(k, k * 1e-3, sample(t=k * 1e-3), 0.0, 0.0, 0.0, 0.0, 0.0, "balance",
                0.0, 0.0, 0.0, 0.0)
        log.flush_due(k)
    assert time.perf_counter() - t < 0.5        # the loop went on
    f.release.set()
    log.close("duration reached")               # waits for the writer: nothing lost
    rows = list(csv.reader(io.StringIO(f.closed_text)))
    assert [int(r[0]) for r in rows[1:-1]] == list(range(300))
    assert rows[-1] == ["#", "stop: duration reached"]


def test_a_failing_log_write_stops_the_loop_with_its_error():
    class Full(io.StringIO):
        def write(self, text):
            if self.tell():
                raise OSError(28, "No space left on device")
            return super().write(text)

    log = loop.LogWriter(Full(), virtual=True)
    log.row(0, 0.0, sample(), 0.0, 0.0, 0.0, 0.0, 0.0, "balance", 0.0, 0.0, 0.0, 0.0)
    log.flush_due(0)
    log._queue.put(None)                        # let the writer finish that chunk
    log._thread.join()
    with pytest.raises(OSError, match="No space left"):
        log.flush_due(1)


def test_a_blocked_progress_report_never_blocks_the_loop():
    import threading
    import time

    release, seen = threading.Event(), []

    def report(p):
        release.wait(10)                        # a full pipe, a terminal paused by Ctrl-S
        seen.append(p["t"])

    progress = loop.Progress(report)
    t = time.perf_counter()
    for k in range(20):
        progress({"t": float(k)})
    assert time.perf_counter() - t < 0.1
    assert progress.dropped >= 20 - 5           # one in the report, four waiting
    release.set()
    progress.close()
    assert seen == sorted(seen) and len(seen) == 20 - progress.dropped
