"""The LQR baseline (method 5): discrete LQR on the linearized cart pole.

The law every control engineer compares against: ``u = -K x`` with ``K`` the
discrete LQR gain of eq. (29) linearized at upright, discretized with a zero-order
hold over the sample period ``Ts`` (the force is held between samples).

Weights, by Bryson's rule: ``Q = diag(1/q_theta^2, 1/q_omega^2, 1/q_x^2, 1/q_v^2)``,
``R = 1/r_u^2``, each scale the largest value of its signal we accept. The
defaults (``plant.interface.LQR_SCALES``) and why:

- ``q_theta = 0.1 rad`` (5.7 deg): the catch starts 6 deg off upright; a larger
  error is what the loop must remove first;
- ``q_omega = 1 rad/s``: the pole's rate in a catch from there;
- ``q_x = 1 m``: the paper's cart has no track, and the cart pole must be caught
  from -60 deg: with 0.25 m the cart's weight fights the catch and the pole passes
  horizontal (nominal scenario: the FMU faults at 0.44 s). The rig presets
  (``cartpole.hil.presets.RIG_LQR``) take 0.25 m, issue 14's bound on the cart,
  inside the rig's soft limits (0.30 m): a catch there starts 6 deg off upright;
- ``q_v = 0.5 m/s``: a slow cart, well within what the motor gives;
- ``r_u = 5 N``: half the rig's amplifier limit (10.7 N), so that a catch does
  not saturate the force.

Everything here is plain Python (no numpy): the controller FMU computes the gain
at initialization from its parameters, and an FMU bundles only the standard
library. :func:`dare` is the structured doubling algorithm (quadratic
convergence: about 20 iterations at 1 kHz, where the plain Riccati recursion
needs tens of thousands); ``tests/control/test_lqr.py`` holds it, :func:`zoh` and
:func:`dlqr` to python-control's ``dlqr`` and ``c2d`` within 1e-9 (or, where
python-control's own Riccati residual times the conditioning allows more, within that),
and its Riccati residual below 1e-11 of the solution's size.
"""
from __future__ import annotations

import math

from .measurement import measurement_fault
from .params import ControllerParams, law_params

__all__ = ["LQR", "linearize", "zoh", "dare", "dlqr", "lqr_gain", "weights", "solve",
           "matmul", "transpose"]


def matmul(a, b):
    """``a @ b`` of lists of rows."""
    bt = list(zip(*b))
    return [[math.fsum(x * y for x, y in zip(row, col)) for col in bt] for row in a]


def transpose(a):
    """``a.T`` of a list of rows."""
    return [list(r) for r in zip(*a)]


def _add(a, b, s=1.0):
    return [[x + s * y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def _eye(n):
    return [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]


def solve(a, b):
    """``a^-1 b`` (``b`` a list of rows) by Gaussian elimination with partial pivoting.

    Raises
    ------
    ValueError
        If ``a`` is singular.
    """
    n = len(a)
    m = [list(ra) + list(rb) for ra, rb in zip(a, b)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        if m[p][c] == 0.0:
            raise ValueError("singular matrix")
        m[c], m[p] = m[p], m[c]
        piv = m[c][c]
        m[c] = [v / piv for v in m[c]]
        for r in range(n):
            if r != c and m[r][c] != 0.0:
                f = m[r][c]
                m[r] = [x - f * y for x, y in zip(m[r], m[c])]
    return [row[n:] for row in m]


def linearize(m_p: float, m_c: float, L: float, g: float):
    """Eq. (29) (``plant.model.drift_and_gain``) linearized at upright, at rest.

    Returns
    -------
    A : 4x4 list, B : 4x1 list
        ``xdot = A x + B u``, state ``(theta, omega, x, v)``, force ``u`` [N].
    """
    m_t = m_p + m_c
    den = 4.0 / 3.0 * m_t - m_p            # 4/3 m_t - m_p cos^2(0)
    A = [[0.0, 1.0, 0.0, 0.0],
         [m_t * g / (L * den), 0.0, 0.0, 0.0],
         [0.0, 0.0, 0.0, 1.0],
         [m_p * g / den, 0.0, 0.0, 0.0]]
    B = [[0.0], [1.0 / (L * den)], [0.0], [4.0 / 3.0 / den]]
    return A, B


def _expm(M):
    """``exp(M)``: scaling and squaring of a Taylor series (to double precision)."""
    n = len(M)
    norm = max(sum(abs(v) for v in row) for row in M)
    s = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    X = [[v / 2.0 ** s for v in row] for row in M]
    E, term = _eye(n), _eye(n)
    for k in range(1, 30):                 # ||X|| <= 1/4: 1/4^k/k! < 1e-17 by k = 18
        term = [[v / k for v in row] for row in matmul(term, X)]
        E = _add(E, term)
        if max(abs(v) for row in term for v in row) < 1e-18:
            break
    for _ in range(s):
        E = matmul(E, E)
    return E


def zoh(A, B, Ts: float):
    """Zero-order-hold discretization: ``(Ad, Bd)`` with ``x+ = Ad x + Bd u`` over ``Ts``."""
    n, m = len(A), len(B[0])
    M = [[Ts * v for v in A[i]] + [Ts * v for v in B[i]] for i in range(n)]
    M += [[0.0] * (n + m) for _ in range(m)]
    E = _expm(M)
    return [row[:n] for row in E[:n]], [row[n:] for row in E[:n]]


def dare(A, B, Q, R, tol: float = 1e-14, max_iter: int = 200):
    """The stabilizing solution ``X`` of ``X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q``.

    Structured doubling algorithm (Chu, Fan, Lin 2005): ``A0 = A``,
    ``G0 = B R^-1 B'``, ``H0 = Q``; ``W = I + G H``, ``A <- A W^-1 A``,
    ``G <- G + A W^-1 G A'``, ``H <- H + A' H W^-1 A``; ``H -> X`` quadratically.

    Raises
    ------
    ValueError
        If it does not converge (no stabilizing solution).
    """
    n = len(A)
    Rinv_Bt = solve(R, transpose(B))
    G = matmul(B, Rinv_Bt)
    H = [list(r) for r in Q]
    Ak = [list(r) for r in A]
    for _ in range(max_iter):
        W = _add(_eye(n), matmul(G, H))
        WiA = solve(W, Ak)                       # W^-1 A
        WiG = solve(W, G)                        # W^-1 G
        H_new = _add(H, matmul(transpose(Ak), matmul(H, WiA)))
        G = _add(G, matmul(Ak, matmul(WiG, transpose(Ak))))
        Ak = matmul(Ak, WiA)
        change = max(abs(a - b) for ra, rb in zip(H_new, H) for a, b in zip(ra, rb))
        size = max(abs(a) for ra in H_new for a in ra)
        H = H_new
        if not all(math.isfinite(v) for r in H for v in r):
            break
        if change <= tol * size:
            return [[(H[i][j] + H[j][i]) / 2.0 for j in range(n)] for i in range(n)]
    raise ValueError("the Riccati equation has no stabilizing solution here (the doubling "
                     "algorithm did not converge)")


def dlqr(A, B, Q, R):
    """The discrete LQR gain ``K`` (``u = -K x``) and the Riccati solution ``X``."""
    X = dare(A, B, Q, R)
    BtX = matmul(transpose(B), X)
    K = solve(_add(R, matmul(BtX, B)), matmul(BtX, A))
    return K, X


def weights(p: ControllerParams):
    """``(Q, R)`` of Bryson's rule from the scales ``q_theta, q_omega, q_x, q_v, r_u``."""
    q = (p.q_theta, p.q_omega, p.q_x, p.q_v)
    Q = [[1.0 / (q[i] * q[i]) if i == j else 0.0 for j in range(4)] for i in range(4)]
    return Q, [[1.0 / (p.r_u * p.r_u)]]


def lqr_gain(p: ControllerParams) -> tuple:
    """The gain ``(k_theta, k_omega, k_x, k_v)`` of ``p``: its nominal model, ``Ts`` and
    weights (``u = -K x``)."""
    A, B = linearize(p.m_p, p.m_c, p.L, p.g)
    Ad, Bd = zoh(A, B, p.Ts)
    K, _ = dlqr(Ad, Bd, *weights(p))
    return tuple(K[0])


class LQR:
    """The sampled LQR law ``u = -K (theta, omega, x, v)``, clipped to ``u_max``.

    The same interface as :class:`controller.laws.SlidingModeController` (``step``,
    ``reset``, ``get_state``/``set_state`` and the diagnostics ``u, S1, S2, z, zdot,
    beta, w``; the sliding-mode ones stay 0).

    Parameters
    ----------
    params : ControllerParams, optional
        With ``method = 'lqr'``; defaults to its preset.
    model : ignored
        The linearization is eq. (29)'s, with ``params``' nominal constants.
    **overrides
        Constants replacing the preset's (only without ``params``).

    Attributes
    ----------
    K : tuple of 4 floats
        The gain [N/rad, N s/rad, N/m, N s/m].
    """

    method = "lqr"
    COS_MIN = 1e-3          # as the sliding-mode laws: beyond horizontal is a fault

    def __init__(self, params: ControllerParams | None = None, model=None, **overrides):
        self.p = law_params(self.method, "LQR", params, overrides)
        self.K = lqr_gain(self.p)
        self.reset()

    def reset(self) -> None:
        """No memory: the diagnostics back to 0."""
        self.u = self.S1 = self.S2 = self.z = self.zdot = self.beta = self.w = 0.0

    def get_state(self):
        return (self.u,)

    def set_state(self, state) -> None:
        (self.u,) = (float(v) for v in state)

    def step(self, x1: float, x2: float, x3: float, x4: float) -> float:
        """One sample: the force [N]; raises ControllerFault as the other laws do."""
        x = (x1, x2, x3, x4)
        if not all(math.isfinite(v) for v in x) or abs(math.cos(x1)) < self.COS_MIN:
            self._fault(x)
        k = self.K
        u = -(k[0] * x1 + k[1] * x2 + k[2] * x3 + k[3] * x4)
        u_max = self.p.u_max
        if u_max and abs(u) > u_max:
            u = math.copysign(u_max, u)
        self.u = u
        return u

    def _fault(self, x):
        measurement_fault(x, f"LQR balances near upright, |cos(theta)| must be >= "
                             f"{self.COS_MIN}")
