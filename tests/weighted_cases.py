"""Cases shared by the WeightedMPC tests (test_weighted*.py): random states and the rescaled
QP solved by Clarabel (cvxpy, a test-only tool)."""

from __future__ import annotations

import numpy as np

from lexbus.evaluation.perf_mpc import random_states


def weighted_states(n: int, seed: int) -> list[tuple[tuple, dict]]:
    """The perf benchmark's states, then broader ones (no obstacle, short first intervals)."""
    out: list[tuple[tuple, dict]] = [
        ((s.speed, s.accel, s.desired_speed, s.obstacle), {}) for s in random_states(n, seed)
    ]
    rng = np.random.default_rng(seed)
    for i in range(n // 2):
        obstacle = None if i % 5 == 0 else float(rng.uniform(0.0, 100.0))
        first = None if i % 3 else float(rng.choice([0.1, 0.5, 0.9]))
        out.append(((float(rng.uniform(0.0, 11.11)), float(rng.uniform(-2.0, 0.8)),
                     11.11 if i % 2 else float(rng.uniform(0.0, 11.11)), obstacle),
                    {"first_interval": first}))
    return out


def rescaled_clarabel(cp, q, th: np.ndarray):
    """The rescaled QP that WeightedMPC solves, from its own matrices, solved by Clarabel."""
    g, b, l, u = q.vectors(th)
    z = cp.Variable(q.nz)
    fl, fu = np.isfinite(l), np.isfinite(u)
    cons = [q.A @ z == b, q.C[fl] @ z >= l[fl], q.C[fu] @ z <= u[fu]]
    obj = 0.5 * cp.quad_form(z, cp.psd_wrap(0.5 * (q.H + q.H.T))) + g @ z
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
               max_iter=500)
    return prob.status, z.value


def kkt_at_theta(q, z: np.ndarray, yz: np.ndarray, th: np.ndarray,
                  mult_tol: float | None = None) -> None:
    """Every KKT condition of the rescaled QP at theta, from the problem's own data
    (multiplier signs to mult_tol, absolute; default: the region check's, 1e-9 of the
    multipliers' unit (1 + 2 alpha') / 1000)."""
    g, b, l, u = q.vectors(th)
    cz = q.C @ z
    assert abs(float(q.A[0] @ z - b[0])) <= 1e-9
    assert np.all(cz >= l - 1e-9) and np.all(cz <= u + 1e-9)
    scale = 1.0 + float(np.max(np.abs(g)))
    stat = q.H @ z + g + q.A[0] * yz[0] + q.C.T @ yz[1:]
    assert float(np.max(np.abs(stat))) <= 1e-7 * scale
    ya = yz[1:]
    tol_y = 1e-9 * q.walker.mult_unit if mult_tol is None else mult_tol
    assert np.all(ya[np.isinf(u)] <= tol_y) and np.all(ya[np.isinf(l)] >= -tol_y)
    up, lo = ya > tol_y, ya < -tol_y
    assert np.all(np.abs(ya[up] * (u[up] - cz[up])) <= 1e-6 * scale)
    assert np.all(np.abs(ya[lo] * (cz[lo] - l[lo])) <= 1e-6 * scale)
