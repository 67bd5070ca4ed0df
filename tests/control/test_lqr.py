"""The LQR baseline (method 5): its own solver against python-control, the law, the FMU."""
import math

import control
import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

import controller
from controller import lqr
from cartpole import Case, cosimulate, simulate_inprocess
from cartpole.hil.presets import RIG_MODEL
from plant import interface
from plant.model import CartPoleParams, drift_and_gain

PAPER = dict(m_p=0.05, m_c=1.0, L=0.5, g=9.8)
MODELS = {"paper": PAPER, "rig": RIG_MODEL}


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.abs(a - b).max() / np.abs(b).max()


def test_linearization_is_the_jacobian_of_eq29_at_upright():
    A, B = lqr.linearize(**PAPER)
    p = CartPoleParams(**PAPER)
    h = 1e-6
    f = lambda x1, x2, u: np.array([(a := drift_and_gain(x1, x2, p))[0] + a[1] * u,
                                    a[2] + a[3] * u])
    d_theta = (f(h, 0, 0) - f(-h, 0, 0)) / (2 * h)
    d_u = (f(0, 0, h) - f(0, 0, -h)) / (2 * h)
    np.testing.assert_allclose([A[1][0], A[3][0]], d_theta, rtol=1e-7)
    np.testing.assert_allclose([B[1][0], B[3][0]], d_u, rtol=1e-7)
    assert A[1][1] == A[3][1] == 0.0          # omega enters only squared


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("Ts", [1e-4, 1e-3, 5e-3, 1e-2, 0.1])
def test_zoh_and_gain_match_python_control(model, Ts):
    A, B = lqr.linearize(**MODELS[model])
    Ad, Bd = lqr.zoh(A, B, Ts)
    sysd = control.c2d(control.ss(np.array(A), np.array(B), np.eye(4), 0), Ts, "zoh")
    assert _rel(Ad, sysd.A) < 1e-12 and _rel(Bd, sysd.B) < 1e-12
    p = controller.preset("lqr", Ts=Ts, **MODELS[model])
    Q, R = lqr.weights(p)
    K, X = lqr.dlqr(Ad, Bd, Q, R)
    Kc, Xc, _ = control.dlqr(sysd.A, sysd.B, np.array(Q), np.array(R))
    assert _rel(K, Kc) < 1e-9 and _rel(X, Xc) < 1e-9
    assert lqr.lqr_gain(p) == tuple(K[0])
    # The loop it closes is stable: every eigenvalue of Ad - Bd K inside the unit circle.
    assert np.abs(np.linalg.eigvals(np.array(Ad) - np.array(Bd) @ np.array(K))).max() < 1.0


factor = st.floats(0.1, 10.0)


@settings(max_examples=25, deadline=None)
@given(st.tuples(factor, factor, factor, factor, factor), st.floats(5e-4, 0.02),
       st.sampled_from(sorted(MODELS)))
@example((5.0, 4.0, 1.0, 0.125, 1.0), 0.0005, "paper")     # the two part by 1.3e-9
@example((1.0, 1.0, 1.0, 0.125, 9.0), 0.015625, "paper")   # our residual 1.0e-12
def test_dare_matches_python_control_for_any_weights(factors, Ts, model):
    """Scales from a tenth to ten times the preset's, 50 Hz to 2 kHz: our Riccati residual
    below 1e-11 of the solution's size (the worst of 1500 random draws: 6e-13; hypothesis
    found 1.0e-12, where python-control's was 8e-14), and within 1e-9 of control.dlqr, or, where
    python-control's own solution leaves a residual that the equation's conditioning turns
    into more, within that bound (e.g. 2 kHz, weights (5, 4, 1, 0.125, 1) on the paper's pole:
    its residual 5e-12, cond(X) 3e4, the two part by 1.3e-9, ours at 5e-16)."""
    base = controller.preset("lqr")
    scales = {n: getattr(base, n) * f for (n, *_), f in zip(interface.LQR_SCALES, factors)}
    p = controller.preset("lqr", Ts=Ts, **MODELS[model], **scales)
    Ad, Bd = lqr.zoh(*lqr.linearize(**MODELS[model]), Ts)
    Q, R = lqr.weights(p)
    K, X = lqr.dlqr(Ad, Bd, Q, R)
    A, B, Qa, Ra = map(np.array, (Ad, Bd, Q, R))
    Kc, Xc, _ = control.dlqr(A, B, Qa, Ra)

    def residual(X):
        X = np.asarray(X)
        return np.abs(A.T @ X @ A - A.T @ X @ B @ np.linalg.solve(Ra + B.T @ X @ B, B.T @ X @ A)
                      + Qa - X).max() / np.abs(X).max()

    assert residual(X) < 1e-11
    # How far python-control's solution can be from the true one: its residual times the
    # equation's conditioning (with a margin of 10).
    tol = max(1e-9, 10 * np.linalg.cond(np.asarray(X)) * residual(Xc))
    assert _rel(K, Kc) < tol and _rel(X, Xc) < tol


def test_bryson_weights_are_inverse_squares_of_the_scales():
    p = controller.preset("lqr", q_theta=0.2, q_omega=2.0, q_x=0.5, q_v=4.0, r_u=10.0)
    Q, R = lqr.weights(p)
    assert [Q[i][i] for i in range(4)] == pytest.approx([25.0, 0.25, 4.0, 0.0625], rel=1e-15)
    assert R[0][0] == pytest.approx(0.01, rel=1e-15)
    assert all(Q[i][j] == 0.0 for i in range(4) for j in range(4) if i != j)


def test_the_law_is_minus_k_x_clipped_and_refuses_what_the_others_refuse():
    law = controller.make_controller("lqr", u_max=3.0)
    assert isinstance(law, controller.LQR)
    k = law.K
    x = (0.01, -0.02, 0.03, 0.04)
    assert law.step(*x) == pytest.approx(-sum(a * b for a, b in zip(k, x)), rel=1e-15)
    assert abs(law.step(0.5, 0.0, 0.0, 0.0)) == 3.0
    with pytest.raises(controller.ControllerFault, match=r"omega=nan is not allowed"):
        law.step(0.0, math.nan, 0.0, 0.0)
    with pytest.raises(controller.ControllerFault, match=r"\|cos\(theta\)\| must be >= 0.001"):
        law.step(math.pi / 2, 0.0, 0.0, 0.0)
    assert (law.S1, law.S2, law.z, law.beta, law.w) == (0.0,) * 5


def test_lqr_is_method_5_and_not_one_of_the_papers_four():
    assert interface.code("controller", "method", "lqr") == 5
    assert controller.METHODS == (*controller.PAPER_METHODS, "lqr")
    assert len(controller.PAPER_METHODS) == 4
    with pytest.raises(ValueError, match=r"q_x=0.0 is not allowed: it must lie in \[1e-06, 1e\+06\] m"):
        controller.preset("lqr", q_x=0.0)


@pytest.mark.parametrize("scenario", ["nominal", "robust"])
def test_lqr_through_the_fmu_balances_the_paper_scenarios(fmus, scenario):
    case = Case("lqr", scenario, stop_time=10.0)
    got = cosimulate(case, *fmus)
    ref = simulate_inprocess(case)
    np.testing.assert_array_equal(got.view("f8"), ref.view("f8"))
    last = got[got["t"] >= 8.0]
    # At rest near the perturbed equilibrium (erratum E8): within 5 deg, the cart within 2 m.
    assert np.abs(np.degrees(last["theta"])).max() < 5.0 and np.abs(last["x"]).max() < 2.0


def test_the_fmu_computes_the_gain_from_its_parameters(fmus):
    """A custom Bryson scale changes the force the FMU computes, as it does in-process."""
    case = Case("lqr", "nominal", stop_time=1.0, gains={"q_theta": 0.05, "r_u": 2.0})
    a, b = cosimulate(case, *fmus), cosimulate(Case("lqr", "nominal", stop_time=1.0), *fmus)
    np.testing.assert_array_equal(a.view("f8"), simulate_inprocess(case).view("f8"))
    assert not np.array_equal(a["u"], b["u"])
    assert case.controller_values()["gains"] == 0


def test_lqr_drives_the_state_to_the_origin_on_the_unperturbed_plant():
    r = simulate_inprocess(Case("lqr", "none", stop_time=10.0))
    late = r["t"] >= 8.0
    assert abs(r["theta"][0]) > 1.0
    assert np.abs(r["theta"][late]).max() < math.radians(0.5) and np.abs(r["x"][late]).max() < 0.1
