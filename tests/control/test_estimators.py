"""Velocity estimators: the Kalman design against python-control, their behaviour, the study."""
import math

import control
import numpy as np
import pytest

import controller
from controller import estimators as E
from cartpole import Case, cli, cosimulate, simulate_inprocess
from cartpole.studies import estimation


def test_the_measurement_noise_is_the_quantization_plus_the_encoder_noise():
    # Uniform whole counts -n..n: variance n (n + 1) / 3, here counted over the values.
    for n in (0, 1, 2):
        counts = np.arange(-n, n + 1)
        assert E.measurement_variance(0.5, n) == pytest.approx(
            0.25 * (1 / 12 + np.mean(counts ** 2.0)), rel=1e-12)
    # The filter of the rig's estimators is designed for the noise a rig may have.
    pole = E.estimator_pair("kalman", 1e-3)[0]
    assert pole.M == E.kalman_gain(1e-3, E.JERK_POLE, E.POLE_RAD_PER_COUNT, E.NOISE_COUNTS)[0]
    assert E.NOISE_COUNTS == 2 and pole.M[1] < E.kalman_gain(
        1e-3, E.JERK_POLE, E.POLE_RAD_PER_COUNT, 0)[0][1] / 2


@pytest.mark.parametrize("Ts", [1e-3, 5e-3])
@pytest.mark.parametrize("jerk, res", [(E.JERK_POLE, E.POLE_RAD_PER_COUNT),
                                       (E.JERK_CART, E.CART_M_PER_COUNT), (1e4, 1e-3)])
@pytest.mark.parametrize("noise", [0, 2])
def test_kalman_gain_matches_dlqe(Ts, jerk, res, noise):
    M, P = E.kalman_gain(Ts, jerk, res, noise)
    A, G, C = E._model(Ts)
    r = res ** 2 * (1 / 12 + noise * (noise + 1) / 3)
    L, Pc, _ = control.dlqe(np.array(A), np.array(G), np.array(C), jerk ** 2, r)
    # dlqe's L is the predictor's gain: A times the filter's M. At the cart's quantum the
    # problem is ill-conditioned (Q ~ 1e-15, R ~ 4e-11) and python-control's own solution
    # leaves a Riccati residual of 4e-12, so it is the reference only to ~3e-9 there; ours
    # satisfies the equation to rounding.
    np.testing.assert_allclose(np.array(A) @ M, L.ravel(), rtol=1e-8)
    np.testing.assert_allclose(P, Pc, rtol=1e-8, atol=1e-8 * np.abs(Pc).max())
    A, C, R = np.array(A), np.array(C), np.array([[r]])
    Q = jerk ** 2 * np.array(G) @ np.array(G).T

    def residual(P):
        P = np.asarray(P)
        return np.abs(A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(C @ P @ C.T + R, C @ P @ A.T)
                      + Q - P).max() / np.abs(P).max()

    assert residual(P) < max(residual(Pc), 1e-13)


def _quantized_ramp(slope, res, rate, n):
    t = np.arange(n) / rate
    return t, np.floor(slope * t / res + 0.5) * res


def test_kalman_follows_a_ramp_without_lag_and_less_noise_than_the_difference():
    rate, slope, res = 1000.0, 0.3, E.POLE_RAD_PER_COUNT
    t, q = _quantized_ramp(slope, res, rate, 4000)
    kal, diff = E.KinematicKalman(1 / rate, E.JERK_POLE, res), E.FilteredDifference(40.0)
    vk = np.array([kal.update(a, b) for a, b in zip(q, t)])[2000:]
    vd = np.array([diff.update(a, b) for a, b in zip(q, t)])[2000:]
    assert abs(vk.mean() - slope) < 0.01 * slope      # no bias on a ramp
    assert vk.std() < vd.std()                        # quieter than today's default


def test_the_kalman_filter_smooths_the_position_the_difference_passes_it_on():
    rate, res = 1000.0, E.POLE_RAD_PER_COUNT
    rng = np.random.default_rng(3)
    t = np.arange(4000) / rate
    truth = 0.02 * np.sin(2 * np.pi * 0.5 * t)
    q = (np.round(truth / res) + rng.integers(-2, 3, len(t))) * res   # 2 counts of noise
    kal, diff = E.estimator_pair("kalman", 1 / rate)[0], E.FilteredDifference()
    assert kal.position is None and diff.position is None
    got, same = [], []
    for a, b in zip(q, t):
        kal.update(a, b), diff.update(a, b)
        got.append(kal.position)
        same.append(diff.position)
    assert same == list(q)
    err_raw = np.sqrt(np.mean((q - truth)[1000:] ** 2))
    err = np.sqrt(np.mean((np.array(got) - truth)[1000:] ** 2))
    assert err < 0.6 * err_raw


def test_kalman_bridges_a_missed_sample():
    kal = E.KinematicKalman(1e-3, E.JERK_CART, 1e-6)
    for k in range(2000):
        kal.update(0.5 * k * 1e-3, k * 1e-3)
    v = kal.update(0.5 * 2001e-3, 2001e-3)            # sample 2000 never came
    assert v == pytest.approx(0.5, rel=1e-3)


def test_estimator_names_and_a_bad_one():
    assert E.ESTIMATORS == tuple(n for n in controller.ESTIMATORS if n != "inputs")
    pole, cart = E.estimator_pair("kalman", 1e-3)
    assert isinstance(pole, E.KinematicKalman) and isinstance(cart, E.KinematicKalman)
    with pytest.raises(ValueError, match=r"estimator='pd' is not allowed: choose one of "
                                         r"difference, kalman"):
        E.estimator_pair("pd", 1e-3)


@pytest.mark.parametrize("name", ["difference", "kalman"])
def test_an_estimating_law_ignores_the_measured_rates_and_restores_bit_for_bit(name):
    a = controller.make_controller(controller.preset("astdtsmc", estimator=name))
    b = controller.make_controller(controller.preset("astdtsmc", estimator=name))
    assert isinstance(a, E.Estimated) and a.p.estimator == name
    saved = None
    us = []
    for k in range(300):
        theta, x = 0.1 * math.cos(3e-3 * k), 0.01 * k * 1e-3
        ua = a.step(theta, 123.0, x, -7.0)
        ub = b.step(theta, -55.0, x, 9.0)
        assert ua == ub
        us.append(ua)
        if k == 150:
            saved = a.get_state()
    a.set_state(saved)
    again = [a.step(0.1 * math.cos(3e-3 * k), 0.0, 0.01 * k * 1e-3, 0.0)
             for k in range(151, 300)]
    assert again == us[151:]


def test_the_default_law_takes_the_inputs_as_given():
    law = controller.make_controller("astdtsmc")
    assert not isinstance(law, E.Estimated) and law.p.estimator == "inputs"


@pytest.mark.parametrize("name", ["difference", "kalman"])
def test_the_fmu_estimator_runs_the_same_estimator(fmus, name):
    case = Case("lqr", "nominal", stop_time=2.0, gains={"estimator": name})
    got = cosimulate(case, *fmus)
    np.testing.assert_array_equal(got.view("f8"), simulate_inprocess(case).view("f8"))
    plain = cosimulate(Case("lqr", "nominal", stop_time=2.0), *fmus)
    assert not np.array_equal(got["u"], plain["u"])


def test_the_study_prints_numbers_computed_from_its_trajectory(capsys):
    rows = estimation.study(rates=(1000.0,), stop_time=2.0, drivers=("lqr",))
    assert [r["estimator"] for r in rows] == [c[0] for c in estimation.CANDIDATES]
    # Recompute today's estimator's figures from the same trajectory, independently.
    run = estimation.trajectory(1000.0, 2.0)
    diff = E.FilteredDifference(40.0)
    w = np.array([diff.update(q, t) for q, t in zip(run["theta_q"], run["t"])])
    keep = run["t"] >= estimation.SKIP_S
    best = min((np.sqrt(np.mean((w[keep] - np.interp(run["t"][keep] - d, run["t"],
                                                      run["omega"])) ** 2)), d)
               for d in np.arange(0.0, estimation.MAX_LAG_S + 1e-12, 5e-5))
    assert rows[0]["omega_noise"] == pytest.approx(best[0], rel=1e-12)
    assert rows[0]["omega_lag_ms"] == pytest.approx(best[1] * 1e3, rel=1e-12)
    # The table prints these very numbers.
    text = estimation.table(rows)
    for r in rows:
        assert (f"| {r['estimator']} | {r['omega_lag_ms']:.2f} | {r['omega_noise']:.3g} | "
                f"{r['v_lag_ms']:.2f} | {r['v_noise']:.3g} | {r['s1_err']:.3g} |") in text
    # The Kalman filter the rig runs is quieter on S1 than the difference; designed for the
    # encoder noise a rig may have, it lags more than the one for quantization alone.
    default = next(r for r in rows if r["name"] == "kalman")
    quantized = next(r for r in rows if r["estimator"].endswith("quantization only"))
    assert default["s1_err"] < rows[0]["s1_err"]
    assert quantized["omega_lag_ms"] < default["omega_lag_ms"]
    assert cli.main(["estimation", "--stop-time", "1.5"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 2 + len(estimation.CANDIDATES) * 4


@pytest.mark.parametrize("stop", ["0.5", "1.02"])
def test_the_study_refuses_a_bad_stop_time(capsys, stop):
    assert cli.main(["estimation", "--stop-time", stop]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert (f"cartpole estimation: error: --stop-time {float(stop)!r} is not allowed: it must "
            "be > 1.03 s") in err


@pytest.mark.parametrize("extra", [["--stop-time", "5"], ["--seed", "3"]])
def test_the_closed_loop_study_refuses_the_open_loop_options(capsys, extra):
    assert cli.main(["estimation", "--hil", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{extra[0]} is not allowed with --hil: its runs are the presets'" in err


def test_the_closed_loop_study_refuses_a_missing_fmu_before_it_runs(capsys, tmp_path):
    missing = tmp_path / "none.fmu"
    assert cli.main(["estimation", "--hil", "--controller-fmu", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("cartpole estimation: error: ") and str(missing) in err


def test_the_results_page_is_the_study_of_today(tmp_path):
    """docs/results/estimation.md is what `cartpole estimation --page` writes today: the
    study's table, rerun here, and the page's header."""
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "results" /
            "estimation.md").read_text()
    assert page.startswith("<!-- written by: cartpole estimation --stop-time 10 --seed 0, on ")
    assert estimation.table(estimation.study()) in page
    fresh = tmp_path / "estimation.md"
    assert cli.main(["estimation", "--stop-time", "1.5", "--page", str(fresh)]) == 0
    text = fresh.read_text()
    assert text.startswith("<!-- written by: cartpole estimation --stop-time 1.5 --seed 0, on ")
    assert estimation.table(estimation.study(stop_time=1.5)) in text


# The model filter (estimator "model"): the cart pole's state from its encoders and the force.

def _model_design(Ts=1e-3, noise=E.NOISE_COUNTS):
    from plant.rig import RigParams

    cp = RigParams().cart_pole
    return cp, E.model_kalman_gain(Ts, cp.m_p, cp.m_c, cp.L, cp.g, E.POLE_RAD_PER_COUNT,
                                   E.CART_M_PER_COUNT, noise)


@pytest.mark.parametrize("Ts", [1e-3, 4e-3])
def test_the_model_filters_gain_matches_dlqe(Ts):
    cp, (Ad, Bd, M) = _model_design(Ts)
    A, B = controller.lqr.linearize(cp.m_p, cp.m_c, cp.L, cp.g)
    Aa = np.zeros((5, 5))
    Aa[:4, :4], Aa[:4, 4] = A, np.array(B)[:, 0]
    sys_d = control.c2d(control.ss(Aa, np.vstack([B, [[0.0]]]), np.eye(5), 0), Ts)
    np.testing.assert_allclose(Ad, sys_d.A, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(Bd, sys_d.B[:, 0], rtol=1e-10, atol=1e-15)
    C = np.array([[1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0]])
    q = np.array([0.0, E.MODEL_NOISE["omega"], 0.0, E.MODEL_NOISE["v"], E.MODEL_NOISE["force"]])
    R = np.diag([E.measurement_variance(E.POLE_RAD_PER_COUNT, E.NOISE_COUNTS),
                 E.measurement_variance(E.CART_M_PER_COUNT, E.NOISE_COUNTS)])
    L, P, _ = control.dlqe(sys_d.A, np.eye(5), C, np.diag(q * q * Ts), R)
    # dlqe's L is the predictor's gain, A M
    np.testing.assert_allclose(sys_d.A @ np.array(M), L, rtol=1e-6, atol=1e-9)


def _linear_run(delay_true, n=4000, Ts=1e-3, noise=2, seed=1):
    """The linearized cart pole under a swept force and a friction step, the force reaching
    it ``delay_true`` samples late, read by noisy quantized encoders."""
    cp, (Ad, Bd, _) = _model_design(Ts)
    rng = np.random.default_rng(seed)
    Ad, Bd = np.array(Ad), np.array(Bd)
    z = np.array([0.02, 0.0, 0.0, 0.0, 0.0])
    t = np.arange(n) * Ts
    force = 0.8 * np.sin(2 * np.pi * (0.5 + 2.0 * t) * t)      # a chirp, 0.5 to 16 Hz
    K, _, _ = control.dlqr(Ad[:4, :4], Bd[:4, None], np.diag([10.0, 1.0, 10.0, 1.0]), 1.0)
    K = np.append(K[0], 0.0)                                  # a stabilizing state feedback
    truth, readings, written = [], [], []
    for k in range(n):
        z[4] = -0.3 if k > n // 2 else 0.0                    # a friction-like force step
        truth.append(z[:4].copy())
        theta = np.round(z[0] / E.POLE_RAD_PER_COUNT + rng.integers(-noise, noise + 1)) * \
            E.POLE_RAD_PER_COUNT
        x = np.round(z[2] / E.CART_M_PER_COUNT + rng.integers(-noise, noise + 1)) * \
            E.CART_M_PER_COUNT
        readings.append((theta, x))
        written.append(force[k] - K @ z)
        f = written[k - delay_true] if k >= delay_true else 0.0
        z = Ad @ z + Bd * f
    return cp, np.array(truth), readings, written


@pytest.mark.parametrize("delay", [0, 1])
def test_the_model_filter_follows_the_rate_from_noisy_encoders_with_the_rigs_delay(delay):
    cp, truth, readings, written = _linear_run(delay)
    errors = {}
    for assumed in (0, 1, 3):
        f = E.ForceModelKalman(1e-3, cp, E.POLE_RAD_PER_COUNT, E.CART_M_PER_COUNT,
                               delay_samples=assumed)
        kin = E.estimator_pair("kalman", 1e-3)
        est, kin_omega = [], []
        for k, (theta, x) in enumerate(readings):
            start = (theta, kin[0].update(theta, k * 1e-3), x, kin[1].update(x, k * 1e-3))
            kin_omega.append(start[1])
            est.append(f.update(theta, x, start) or start)
            f.applied(written[k])
        e = np.array(est)[500:, 1] - truth[500:, 1]
        errors[assumed] = np.sqrt(np.mean(e ** 2))
    kin_error = np.sqrt(np.mean((np.array(kin_omega)[500:] - truth[500:, 1]) ** 2))
    # The right delay is the best; it estimates the rate at least 3 times better than the
    # kinematic filter from the same readings, the force bias's step included.
    assert errors[delay] == min(errors.values()), errors
    assert errors[delay] < kin_error / 3, (errors, kin_error)


def test_the_model_filter_serves_near_upright_only_and_restarts_from_the_callers_estimate():
    cp, _ = _model_design()
    f = E.ForceModelKalman(1e-3, cp, E.POLE_RAD_PER_COUNT, E.CART_M_PER_COUNT)
    w = math.radians(E.MODEL_WINDOW_DEG)
    assert f.update(0.0, 0.0, (0.0, 0.0, 0.0, 0.0)) is None        # the first: a restart
    assert f.update(0.0, 0.0, (9.0, 9.0, 9.0, 9.0)) is not None    # then its own
    assert f.update(w * 1.01, 0.0, (w, 1.0, 0.0, 0.0)) is None      # outside: none
    assert f.update(w * 0.5, 0.01, (w * 0.5, 1.5, 0.01, 0.2)) is None   # back: a restart
    theta, omega, x, v = f.update(w * 0.5 + 1.5e-3, 0.01 + 2e-4, (0, 0, 0, 0))
    assert omega == pytest.approx(1.5, abs=0.2) and v == pytest.approx(0.2, abs=0.05)
