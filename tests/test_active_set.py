"""The exact primal active-set QP solver of controllers/active_set.py, on its own.

    minimise 1/2 x^T H x + g^T x  subject to  l <= C x <= u,  started from a feasible x0.

Hand-derived small cases first, then random strictly convex and singular (least-squares) QPs
compared with Clarabel (through cvxpy, a benchmark-only extra: skipped when unavailable).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from random_cases import bounds_around

from lexbus.controllers.active_set import ActiveSetResult, solve_active_set

INF = np.inf
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
RANDOM = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def objective(H: np.ndarray, g: np.ndarray, x: np.ndarray) -> float:
    return float(0.5 * x @ H @ x + g @ x)


def max_violation(C: np.ndarray, lower: np.ndarray, upper: np.ndarray, x: np.ndarray) -> float:
    if C.shape[0] == 0:
        return 0.0
    cx = C @ x
    return float(np.max(np.maximum(np.maximum(lower - cx, cx - upper), 0.0)))


# --------------------------------------------------------------------------- hand-derived cases
def test_unconstrained_minimiser_with_infinite_bounds() -> None:
    # min 1/2 |x|^2 - (1, 2).x, rows with only infinite bounds: the unconstrained x = (1, 2).
    H, g = np.eye(2), np.array([-1.0, -2.0])
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    lower = np.array([-INF, -INF, -INF])
    upper = np.array([INF, INF, INF])
    res = solve_active_set(H, g, C, lower, upper, np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [1.0, 2.0], atol=1e-12)
    assert res.working_set == []


def test_no_constraint_rows() -> None:
    # m = 0: the same unconstrained minimiser (H x = -g).
    H, g = np.array([[2.0, 1.0], [1.0, 2.0]]), np.array([-3.0, -3.0])
    res = solve_active_set(H, g, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-12)


def test_one_sided_bound_becomes_active() -> None:
    # min 1/2 |x|^2 - (1, 1).x  s.t.  x1 + x2 <= 1 (lower -inf), x1 >= -inf, x2 <= inf.
    # Unconstrained (1, 1) violates x1 + x2 <= 1; on the face x1 + x2 = 1 by symmetry
    # x = (1/2, 1/2), multiplier mu = 1 - 1/2 = 1/2 >= 0.
    H, g = np.eye(2), np.array([-1.0, -1.0])
    C = np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    lower = np.array([-INF, -INF, -INF])
    upper = np.array([1.0, INF, INF])
    res = solve_active_set(H, g, C, lower, upper, np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [0.5, 0.5], atol=1e-12)
    assert res.working_set == [(0, 1)]


def test_lower_bound_side() -> None:
    # min 1/2 |x - (-3, 0)|^2  s.t.  x1 >= -1  ->  x = (-1, 0), lower side (-1) active.
    H, g = np.eye(2), np.array([3.0, 0.0])
    C = np.array([[1.0, 0.0]])
    res = solve_active_set(H, g, C, np.array([-1.0]), np.array([INF]), np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [-1.0, 0.0], atol=1e-12)
    assert res.working_set == [(0, -1)]


def test_equality_row_lower_equals_upper() -> None:
    # min (x1 - 1)^2 + (x2 - 2)^2 s.t. x1 + x2 = 0 (l == u): projecting (1, 2) onto the line
    # gives (1, 2) - 1.5 (1, 1) = (-0.5, 0.5). Start (3, -3) lies on the line.
    H, g = 2.0 * np.eye(2), np.array([-2.0, -4.0])
    C = np.array([[1.0, 1.0], [1.0, -1.0]])
    lower = np.array([0.0, -INF])
    upper = np.array([0.0, INF])
    res = solve_active_set(H, g, C, lower, upper, np.array([3.0, -3.0]))
    assert res.converged
    np.testing.assert_allclose(res.x, [-0.5, 0.5], atol=1e-12)
    assert (0, 0) in res.working_set


def test_equality_row_never_dropped_even_if_multiplier_sign_is_wrong() -> None:
    # min 1/2 |x - (5, 5)|^2 s.t. x1 = 0 (l == u) and x2 <= 1: x = (0, 1); an inequality in
    # place of the equality would be dropped (its multiplier pushes x1 towards 5).
    H, g = np.eye(2), np.array([-5.0, -5.0])
    C = np.array([[1.0, 0.0], [0.0, 1.0]])
    res = solve_active_set(H, g, C, np.array([0.0, -INF]), np.array([0.0, 1.0]), np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [0.0, 1.0], atol=1e-12)


def test_duplicated_and_dependent_rows() -> None:
    # x1 <= 1 three times (one of them scaled by 2), and x1 + x2 <= 2 and 2 x1 + 2 x2 <= 4
    # (dependent). min 1/2 |x - (3, 3)|^2: x = (1, 1); the working set must stay independent.
    H, g = np.eye(2), np.array([-3.0, -3.0])
    C = np.array([[1.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    lower = np.full(5, -INF)
    upper = np.array([1.0, 1.0, 2.0, 2.0, 4.0])
    res = solve_active_set(H, g, C, lower, upper, np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-12)
    rows = C[[i for i, _ in res.working_set]]
    assert np.linalg.matrix_rank(rows) == len(res.working_set)


def test_singular_hessian_linear_in_some_directions() -> None:
    # H = diag(0, 2), g = (0, -2): objective (x2 - 1)^2 - 1, flat in x1 (g in range(H)).
    # s.t. x1 + x2 <= 0, x1 >= -0.25: x2 as close to 1 as x1 >= -0.25 allows -> x2 = 0.25,
    # x1 = -0.25; objective (0.25 - 1)^2 - 1 = -0.4375.
    H, g = np.diag([0.0, 2.0]), np.array([0.0, -2.0])
    C = np.array([[1.0, 1.0], [1.0, 0.0]])
    lower = np.array([-INF, -0.25])
    upper = np.array([0.0, INF])
    res = solve_active_set(H, g, C, lower, upper, np.zeros(2))
    assert res.converged
    np.testing.assert_allclose(res.x, [-0.25, 0.25], atol=1e-12)
    assert objective(H, g, res.x) == pytest.approx(-0.4375, abs=1e-12)


def test_null_space_direction_without_curvature_gives_no_step() -> None:
    # The shape of a LexQP slack level with two rows on the same direction:
    # variables (y1, y2, s1, s2), minimise s1^2 + s2^2 s.t. y1 + y2 + s1 >= 1,
    # y1 + y2 + s2 >= 1.5, s >= 0, from the feasible (0, 0, 1, 1.5). Optimum 0: any y with
    # y1 + y2 >= 1.5 and s = 0. Once the working set leaves only y1 - y2 free, that direction has
    # no curvature (Z^T H Z is round-off, ~1e-32) and must give a zero step, not a 1e15 one.
    H, g = np.diag([0.0, 0.0, 2.0, 2.0]), np.zeros(4)
    C = np.array([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 0.0, 1.0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    lower, upper = np.array([1.0, 1.5, 0.0, 0.0]), np.full(4, INF)
    res = solve_active_set(H, g, C, lower, upper, np.array([0.0, 0.0, 1.0, 1.5]))
    assert res.converged
    assert np.max(np.abs(res.x)) < 1e3
    assert max_violation(C, lower, upper, res.x) <= 1e-9
    assert objective(H, g, res.x) <= 1e-12


def test_equality_row_kept_when_a_dependent_inequality_is_hinted() -> None:
    # Row 0: x1 = 0 (l == u); row 1: 2 x1 <= 0, hinted active at x0 = 0 and larger in norm.
    # min 1/2 |x - (-5 or 5, 1)|^2: x = (0, 1) either way -- x1 = 0 is an equality.
    C = np.array([[1.0, 0.0], [2.0, 0.0]])
    for target in (-5.0, 5.0):
        g = -np.array([target, 1.0])
        res = solve_active_set(np.eye(2), g, C, np.array([0.0, -INF]), np.array([0.0, 0.0]),
                               np.zeros(2), [(1, 1)])
        assert res.converged
        np.testing.assert_allclose(res.x, [0.0, 1.0], atol=1e-12)


def test_zero_hessian_zero_gradient_stops_at_start() -> None:
    # A feasibility problem: any feasible point is optimal; the start is returned unchanged.
    H, g = np.zeros((2, 2)), np.zeros(2)
    C = np.eye(2)
    x0 = np.array([0.3, -0.2])
    res = solve_active_set(H, g, C, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), x0)
    assert res.converged
    np.testing.assert_array_equal(res.x, x0)
    assert res.iterations == 0


def test_vertex_fully_determined_by_constraints() -> None:
    # min 1/2 |x - (2, 2)|^2 s.t. x1 <= 0, x2 <= 0: x = (0, 0) with both bounds active.
    H, g = np.eye(2), np.array([-2.0, -2.0])
    C = np.eye(2)
    res = solve_active_set(H, g, C, np.full(2, -INF), np.zeros(2), np.array([-1.0, -1.0]))
    assert res.converged
    np.testing.assert_allclose(res.x, [0.0, 0.0], atol=1e-12)
    assert sorted(res.working_set) == [(0, 1), (1, 1)]


def test_bad_hint_rows_are_dropped() -> None:
    # Hinting a row that is active at x0 but whose multiplier has the wrong sign, and a row that
    # is not active at x0 (ignored): the result is still the true minimiser (1, 2) of the box.
    H, g = np.eye(2), np.array([-1.0, -2.0])
    C = np.eye(2)
    lower, upper = np.array([0.0, 0.0]), np.array([5.0, 5.0])
    res = solve_active_set(H, g, C, lower, upper, np.array([0.0, 3.0]), [(0, -1), (1, 1)])
    assert res.converged
    np.testing.assert_allclose(res.x, [1.0, 2.0], atol=1e-12)
    assert res.working_set == []


def test_hint_row_near_but_not_at_its_bound_gives_the_cold_result() -> None:
    # min 1/2 x^2 - 1e4 x s.t. x <= 5e-10, from x0 = 0: the optimum is x = 5e-10 (cold start:
    # one blocked step). Hinting the bound row at x0, 5e-10 away from its bound (inside the
    # solver's activity tolerance), must not freeze x at 0: that loses mu * 5e-10 = 5e-6 of
    # objective -- in LexQP exactly the 1e-9 band of a fixed level, multiplied by a large
    # multiplier (see test_lexqp.test_reused_solver_object_matches_fresh_objects).
    H, g, C = np.eye(1), np.array([-1e4]), np.eye(1)
    lower, upper = np.array([-INF]), np.array([5e-10])
    cold = solve_active_set(H, g, C, lower, upper, np.zeros(1))
    warm = solve_active_set(H, g, C, lower, upper, np.zeros(1), [(0, 1)])
    np.testing.assert_allclose(cold.x, [5e-10], rtol=1e-12)
    assert objective(H, g, warm.x) == pytest.approx(objective(H, g, cold.x), abs=1e-9)


def test_iteration_bound_is_reported() -> None:
    # With max_iter = 0 no step is taken and the result says it did not converge.
    H, g = np.eye(2), np.array([-1.0, -1.0])
    C = np.array([[1.0, 1.0]])
    x0 = np.zeros(2)
    res = solve_active_set(H, g, C, np.array([-INF]), np.array([1.0]), x0, max_iter=0)
    assert not res.converged
    np.testing.assert_array_equal(res.x, x0)
    res = solve_active_set(H, g, C, np.array([-INF]), np.array([1.0]), x0, max_iter=1)
    assert not res.converged  # one step reaches the face, a second iteration is needed for KKT
    res = solve_active_set(H, g, C, np.array([-INF]), np.array([1.0]), x0, max_iter=2)
    assert res.converged
    np.testing.assert_allclose(res.x, [0.5, 0.5], atol=1e-12)


# --------------------------------------------------------------------------- random vs Clarabel
def random_qp(seed: int, singular: bool) -> tuple[np.ndarray, ...]:
    """A random QP with a known feasible x0: bounds around C x0, some infinite, some equal."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 9))
    m = int(rng.integers(0, 13))
    if singular:
        k = int(rng.integers(0, n))  # rank k < n (k = 0: a pure feasibility problem)
        A = rng.normal(size=(k, n))
        b = rng.normal(size=k) * 3.0
        H = A.T @ A
        g = -A.T @ b  # in range(H): bounded below
    else:
        A = rng.normal(size=(n, n))
        H = A @ A.T + 0.1 * np.eye(n)
        g = rng.normal(size=n) * 3.0
    C = rng.normal(size=(m, n))
    if m >= 2 and rng.random() < 0.3:
        C[1] = C[0] * rng.choice([1.0, 2.0, -1.0])  # duplicated / dependent row
    x0 = rng.normal(size=n)
    lower, upper = bounds_around(rng, C @ x0, 0.2)
    return H, g, C, lower, upper, x0


def clarabel_qp(H, g, C, lower, upper) -> tuple[np.ndarray, float]:
    cp = pytest.importorskip("cvxpy")
    n = H.shape[0]
    x = cp.Variable(n)
    cons = []
    for i in range(C.shape[0]):
        if lower[i] == upper[i]:
            cons.append(C[i] @ x == lower[i])
            continue
        if np.isfinite(upper[i]):
            cons.append(C[i] @ x <= upper[i])
        if np.isfinite(lower[i]):
            cons.append(C[i] @ x >= lower[i])
    P = cp.psd_wrap(0.5 * (H + H.T))
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, P) + g @ x), cons)
    for tol in (1e-12, 1e-10, 1e-9):  # Clarabel occasionally cannot certify 1e-12 (round-off)
        try:
            prob.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol,
                       max_iter=400)
            if prob.status == cp.OPTIMAL:
                break
        except cp.error.SolverError:
            continue
    # no certified reference for this example (Clarabel: "optimal_inaccurate" at every
    # tolerance, seen on singular least-squares cases): it cannot judge the solver, skip it
    assume(prob.status == cp.OPTIMAL)
    return np.asarray(x.value), float(prob.value)


@RANDOM
@given(seed=SEEDS)
def test_random_strictly_convex_qp_matches_clarabel(seed: int) -> None:
    res, x_ref = _random_qp_against_clarabel(seed, singular=False)
    np.testing.assert_allclose(res.x, x_ref, atol=1e-5)  # unique minimiser


@RANDOM
@given(seed=SEEDS)
def test_random_singular_least_squares_qp_matches_clarabel(seed: int) -> None:
    _random_qp_against_clarabel(seed, singular=True)


def _random_qp_against_clarabel(seed: int,
                                singular: bool) -> tuple[ActiveSetResult, np.ndarray]:
    """The solve of :func:`random_qp` converges, is feasible and has Clarabel's optimal value;
    (the result, Clarabel's minimiser)."""
    H, g, C, lower, upper, x0 = random_qp(seed, singular=singular)
    res = solve_active_set(H, g, C, lower, upper, x0, max_iter=200)
    assert res.converged
    assert max_violation(C, lower, upper, res.x) <= 1e-9
    x_ref, f_ref = clarabel_qp(H, g, C, lower, upper)
    f = objective(H, g, res.x)
    assert f <= f_ref + 1e-7 * (1.0 + abs(f_ref))
    assert f == pytest.approx(f_ref, rel=1e-7, abs=1e-7)
    return res, x_ref


@RANDOM
@given(seed=SEEDS, singular=st.booleans())
def test_warm_start_from_solution_and_working_set(seed: int, singular: bool) -> None:
    H, g, C, lower, upper, x0 = random_qp(seed, singular)
    cold = solve_active_set(H, g, C, lower, upper, x0, max_iter=200)
    assert cold.converged
    # Restarting at the solution with its working set: nothing left to do.
    warm = solve_active_set(H, g, C, lower, upper, cold.x, cold.working_set, max_iter=200)
    assert warm.converged
    assert warm.iterations <= cold.iterations
    assert warm.iterations == 0
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-12)
    # A perturbed gradient (kept in range(H) when H is singular), warm-started at the previous
    # solution with its working set, reaches the same optimum as a cold start from there. (The
    # iteration count is *not* always lower: a warm set with rows to drop can cost more
    # iterations than a cold start that adds rows, so only the same problem is checked above.)
    rng = np.random.default_rng(seed + 1)
    g2 = g + H @ rng.normal(size=g.size) * 0.1
    ref = solve_active_set(H, g2, C, lower, upper, cold.x, max_iter=200)
    hot = solve_active_set(H, g2, C, lower, upper, cold.x, cold.working_set, max_iter=200)
    assert ref.converged and hot.converged
    assert max_violation(C, lower, upper, hot.x) <= 1e-9
    f_ref, f_hot = objective(H, g2, ref.x), objective(H, g2, hot.x)
    assert f_hot == pytest.approx(f_ref, rel=1e-9, abs=1e-9)
