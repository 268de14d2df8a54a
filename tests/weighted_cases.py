"""Cases shared by the WeightedMPC tests (test_weighted*.py): random states, the rescaled QP
solved by Clarabel (cvxpy, a test-only tool) and an independent KKT check."""

from __future__ import annotations

import numpy as np

from lexbus.controllers.weighted_qp import NO_BOUND
from lexbus.evaluation.perf_mpc import random_states

ENV_BOUNDS = ((-6.5, 1.5), 10.0)  # accel bounds (m/s^2) and jerk bound (m/s^3) of the env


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
    f, bu, bl = q.vectors(th)
    A, eq = q.A_all, q.eq_row
    fu, fl = bu < NO_BOUND, bl > -NO_BOUND
    fu[eq] = fl[eq] = False
    z = cp.Variable(q.nz)
    cons = [A[eq] @ z == bu[eq], A[fl] @ z >= bl[fl], A[fu] @ z <= bu[fu]]
    obj = 0.5 * cp.quad_form(z, cp.psd_wrap(q.H)) + f @ z
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
               max_iter=500)
    return prob.status, z.value


def kkt_at_theta(q, z: np.ndarray, lam: np.ndarray, th: np.ndarray,
                 mult_tol: float | None = None) -> None:
    """Every KKT condition of the rescaled QP at theta, from the problem's own data, written
    out row by row (multiplier signs to mult_tol, absolute; default 2e-7 for alpha' = 1e5,
    1e-12 of the penalty's multipliers 2 alpha')."""
    f, bu, bl = q.vectors(th)
    r = q.A_all @ z
    eq = q.eq_row
    assert abs(float(r[eq] - bu[eq])) <= 1e-9
    assert np.all(r >= bl - 1e-9) and np.all(r <= bu + 1e-9)
    scale = 1.0 + float(np.max(np.abs(f)))
    stat = q.H @ z + f + q.A_all.T @ lam
    assert float(np.max(np.abs(stat))) <= 1e-7 * scale
    tol_y = 1e-12 * q.f_scale if mult_tol is None else mult_tol
    ineq = np.arange(q.m) != eq
    assert np.all(lam[ineq & (bu >= NO_BOUND)] <= tol_y)
    assert np.all(lam[ineq & (bl <= -NO_BOUND)] >= -tol_y)
    up, lo = ineq & (lam > tol_y), ineq & (lam < -tol_y)
    assert np.all(np.abs(lam[up] * (bu[up] - r[up])) <= 1e-6 * scale)
    assert np.all(np.abs(lam[lo] * (r[lo] - bl[lo])) <= 1e-6 * scale)
