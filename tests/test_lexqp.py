"""controllers/lexqp.py: the general lexicographic QP solver, on small hand-derived hierarchies.

Every expected optimum below is derived by hand in the comments. Randomised hierarchies are
compared with a brute-force reference that solves the levels one by one with cvxpy + Clarabel
(skipped when cvxpy is unavailable).

Notation: a level's *value* is ||M z - b||^2 (equality task) or ||s||^2 with s the violation of
lo <= M z <= hi (inequality level). The solver fixes solved inequality levels within a band of
1e-9 (LexSettings.band), so values of later levels are exact only to ~1e-8 where an earlier
level pins a variable by an inequality.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, reject, settings
from hypothesis import strategies as st
from random_cases import bounds_around

from lexbus.controllers.lexqp import Level, LexQP, LexSettings, LexSolution

INF = np.inf
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
#: The exact active-set path, for tests of its own bookkeeping (skipped levels, QP counts).
AS = LexSettings(backend="active_set")
TOL = 1e-8  # absolute accuracy expected from the exact active-set backend on these examples


def eq(name: str, matrix) -> Level:
    return Level(name, np.atleast_2d(np.asarray(matrix, float)), "equality")


def ineq(name: str, matrix) -> Level:
    return Level(name, np.atleast_2d(np.asarray(matrix, float)), "inequality")


def arr(*values: float) -> np.ndarray:
    return np.array(values, dtype=float)


def level_value(level: Level, data, z: np.ndarray) -> float:
    """A level's objective recomputed at z (independently of the solver's bookkeeping)."""
    mz = level.matrix @ z
    if level.kind == "equality":
        r = mz - np.asarray(data, float)
    else:
        lo, hi = (np.asarray(v, float) for v in data)
        r = np.maximum(np.maximum(lo - mz, mz - hi), 0.0)
    return float(r @ r)


def assert_consistent(sol: LexSolution, levels, data, tol: float = 1e-7) -> None:
    """The reported level values are those of the final z: no level was degraded later."""
    assert np.all(np.isfinite(sol.z))
    assert [lv.name for lv in sol.levels] == [lv.name for lv in levels]
    for level, d, res in zip(levels, data, sol.levels, strict=True):
        assert level_value(level, d, sol.z) == pytest.approx(res.value, rel=1e-6, abs=tol)


def assert_truncation_invariant(n, levels, data, tol=1e-7, **problem) -> None:
    """Each level's value equals its value when the hierarchy is cut right after it."""
    eq_rhs = problem.pop("eq_rhs", None)
    lower = problem.pop("ineq_lower", None)
    upper = problem.pop("ineq_upper", None)
    full = LexQP(n, levels=levels, **problem).solve(eq_rhs, lower, upper, data)
    for k in range(1, len(levels) + 1):
        cut = LexQP(n, levels=levels[:k], **problem).solve(eq_rhs, lower, upper, data[:k])
        assert full.levels[k - 1].value == pytest.approx(cut.levels[k - 1].value, rel=1e-6,
                                                         abs=tol)


# --------------------------------------------------------------------------- equality tasks
def test_conflicting_pair_of_equality_tasks() -> None:
    # Level "one": x = 1 is met exactly; level "two": x = 2 cannot move x without degrading
    # "one" -> x = 1, second residual 1 - 2 = -1, value 1.
    levels = [eq("one", [[1.0]]), eq("two", [[1.0]])]
    data = [arr(1.0), arr(2.0)]
    sol = LexQP(1, levels=levels, settings=AS).solve(level_data=data)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [1.0], atol=1e-12)
    assert sol.value("one") == pytest.approx(0.0, abs=1e-20)
    assert sol.value("two") == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(sol.levels[1].vector, [-1.0], atol=1e-12)
    assert sol.levels[1].solved_by == "skip"  # no freedom left after "one"
    assert_consistent(sol, levels, data)


def test_second_task_uses_only_the_remaining_freedom() -> None:
    # Level 1: x1 + x2 = 2 leaves the line; level 2: x1 = 3 on it -> x = (3, -1), both met.
    levels = [eq("sum", [[1.0, 1.0]]), eq("x1", [[1.0, 0.0]])]
    data = [arr(2.0), arr(3.0)]
    sol = LexQP(2, levels=levels).solve(level_data=data)
    np.testing.assert_allclose(sol.z, [3.0, -1.0], atol=1e-12)
    assert sol.value("sum") == pytest.approx(0.0, abs=1e-20)
    assert sol.value("x1") == pytest.approx(0.0, abs=1e-20)


def test_second_task_conflicting_within_itself() -> None:
    # Level 1: x1 + x2 = 2, i.e. x = (1 + t, 1 - t). Level 2 (two rows): x1 - x2 = 0 and x1 = 3,
    # residuals (2t, t - 2): min 4t^2 + (t - 2)^2 -> 10 t = 4, t = 0.4 -> x = (1.4, 0.6),
    # residual (0.8, -1.6), value 0.64 + 2.56 = 3.2.
    levels = [eq("sum", [[1.0, 1.0]]), eq("two", [[1.0, -1.0], [1.0, 0.0]])]
    data = [arr(2.0), arr(0.0, 3.0)]
    sol = LexQP(2, levels=levels).solve(level_data=data)
    np.testing.assert_allclose(sol.z, [1.4, 0.6], atol=1e-12)
    np.testing.assert_allclose(sol.levels[1].vector, [0.8, -1.6], atol=1e-12)
    assert sol.value("two") == pytest.approx(3.2, abs=1e-12)


def test_hard_inequality_forces_the_qp_path() -> None:
    # Hard x2 <= 0.5. Level 1: x1 + x2 = 2 (its min-norm step from 0, (1, 1), violates the
    # bound, so a QP is needed; any point of the line with x2 <= 0.5 is level-optimal).
    # Level 2: x2 = 3 -> x2 as large as possible: 0.5, x1 = 1.5, residual -2.5, value 6.25.
    levels = [eq("sum", [[1.0, 1.0]]), eq("x2", [[0.0, 1.0]])]
    data = [arr(2.0), arr(3.0)]
    qp = LexQP(2, ineq_matrix=[[0.0, 1.0]], levels=levels, settings=AS)
    sol = qp.solve(ineq_lower=arr(-INF), ineq_upper=arr(0.5), level_data=data)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [1.5, 0.5], atol=TOL)
    assert sol.value("sum") == pytest.approx(0.0, abs=1e-16)
    assert sol.value("x2") == pytest.approx(6.25, abs=TOL)
    assert sol.levels[0].solved_by == "qp"
    assert_consistent(sol, levels, data)


def test_hard_equalities_are_eliminated() -> None:
    # Hard x1 + x2 + x3 = 3; level 1: x1 = 2; level 2: x2 - x3 = 1 -> x2 + x3 = 1, x2 - x3 = 1
    # -> z = (2, 1, 0) exactly; then a level 3 (x3 = 5) has no freedom left: value 25.
    levels = [eq("x1", [[1.0, 0.0, 0.0]]), eq("diff", [[0.0, 1.0, -1.0]]),
              eq("x3", [[0.0, 0.0, 1.0]])]
    data = [arr(2.0), arr(1.0), arr(5.0)]
    qp = LexQP(3, eq_matrix=[[1.0, 1.0, 1.0]], levels=levels, settings=AS)
    sol = qp.solve(eq_rhs=arr(3.0), level_data=data)
    np.testing.assert_allclose(sol.z, [2.0, 1.0, 0.0], atol=1e-12)
    assert sol.value("x3") == pytest.approx(25.0, abs=1e-10)
    assert sol.levels[2].solved_by == "skip"


def test_duplicated_consistent_hard_equalities_and_inconsistent_ones() -> None:
    # E has the row (1, 1) twice; with e = (2, 2) it is just x1 + x2 = 2; level x1 - x2 = 0 ->
    # (1, 1). With e = (2, 3) it is inconsistent: a ValueError, not a silent least-squares point.
    levels = [eq("diff", [[1.0, -1.0]])]
    qp = LexQP(2, eq_matrix=[[1.0, 1.0], [1.0, 1.0]], levels=levels)
    sol = qp.solve(eq_rhs=arr(2.0, 2.0), level_data=[arr(0.0)])
    np.testing.assert_allclose(sol.z, [1.0, 1.0], atol=1e-12)
    with pytest.raises(ValueError):
        qp.solve(eq_rhs=arr(2.0, 3.0), level_data=[arr(0.0)])


def test_rank_deficient_task_matrix() -> None:
    # Level 1 rows (1, 1) and (2, 2) with b = (1, 4): with t = x1 + x2, min (t - 1)^2 +
    # (2t - 4)^2 -> 2(t - 1) + 4(2t - 4) = 0 -> t = 1.8, residual (0.8, -0.4), value 0.8.
    # Level 2: x1 - x2 = 0 uses the remaining direction -> x = (0.9, 0.9).
    levels = [eq("rankdef", [[1.0, 1.0], [2.0, 2.0]]), eq("diff", [[1.0, -1.0]])]
    data = [arr(1.0, 4.0), arr(0.0)]
    sol = LexQP(2, levels=levels).solve(level_data=data)
    np.testing.assert_allclose(sol.z, [0.9, 0.9], atol=1e-12)
    np.testing.assert_allclose(sol.levels[0].vector, [0.8, -0.4], atol=1e-12)
    assert sol.value("rankdef") == pytest.approx(0.8, abs=1e-12)
    assert sol.value("diff") == pytest.approx(0.0, abs=1e-20)


def test_duplicated_rows_in_a_task_and_in_the_hard_set() -> None:
    # Level 1: x1 = 1 and x1 = 3 (the same row twice) -> x1 = 2, residual (1, -1), value 2.
    # Level 2: x2 = 5, but the hard rows x2 <= 4 (twice, once scaled by 2: 2 x2 <= 8) -> x2 = 4,
    # value 1.
    levels = [eq("dup", [[1.0, 0.0], [1.0, 0.0]]), eq("x2", [[0.0, 1.0]])]
    data = [arr(1.0, 3.0), arr(5.0)]
    qp = LexQP(2, ineq_matrix=[[0.0, 1.0], [0.0, 1.0], [0.0, 2.0]], levels=levels)
    sol = qp.solve(ineq_lower=np.full(3, -INF), ineq_upper=arr(4.0, 4.0, 8.0), level_data=data)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [2.0, 4.0], atol=TOL)
    assert sol.value("dup") == pytest.approx(2.0, abs=1e-10)
    assert sol.value("x2") == pytest.approx(1.0, abs=TOL)


# --------------------------------------------------------------------------- infeasible hard set
def test_infeasible_hard_set_is_least_violating() -> None:
    # x <= 0 and x >= 1: violations (x, 1 - x), min x^2 + (1 - x)^2 -> x = 0.5, both 0.5.
    qp = LexQP(1, ineq_matrix=[[1.0], [1.0]])
    sol = qp.solve(ineq_lower=arr(-INF, 1.0), ineq_upper=arr(0.0, INF))
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.z, [0.5], atol=1e-12)
    np.testing.assert_allclose(sol.hard_violation, [0.5, 0.5], atol=1e-12)


def test_levels_below_an_infeasible_hard_set_stay_in_the_relaxed_set() -> None:
    # As above on x1 (so x1 = 0.5); level 1: x1 = 3 cannot move x1 (value 2.5^2 = 6.25);
    # level 2: x1 + x2 = 10 -> x2 = 9.5; level 3: x2 <= 1 (inequality) cannot move -> 8.5^2.
    levels = [eq("x1", [[1.0, 0.0]]), eq("sum", [[1.0, 1.0]]), ineq("x2", [[0.0, 1.0]])]
    data = [arr(3.0), arr(10.0), (arr(-INF), arr(1.0))]
    qp = LexQP(2, ineq_matrix=[[1.0, 0.0], [1.0, 0.0]], levels=levels)
    sol = qp.solve(ineq_lower=arr(-INF, 1.0), ineq_upper=arr(0.0, INF), level_data=data)
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.z, [0.5, 9.5], atol=TOL)
    np.testing.assert_allclose(sol.hard_violation, [0.5, 0.5], atol=TOL)
    assert sol.value("x1") == pytest.approx(6.25, abs=TOL)
    assert sol.value("sum") == pytest.approx(0.0, abs=TOL)
    assert sol.value("x2") == pytest.approx(8.5**2, abs=1e-6)
    assert_consistent(sol, levels, data)


def test_infeasible_hard_set_with_a_face_of_least_violation() -> None:
    # x1 + x2 <= 0 and x1 + x2 >= 1: least violation on the line x1 + x2 = 0.5 (both 0.5);
    # level x1 - x2 = 1 picks (0.75, -0.25) on it.
    levels = [eq("diff", [[1.0, -1.0]])]
    qp = LexQP(2, ineq_matrix=[[1.0, 1.0], [1.0, 1.0]], levels=levels)
    sol = qp.solve(ineq_lower=arr(-INF, 1.0), ineq_upper=arr(0.0, INF), level_data=[arr(1.0)])
    assert sol.status == "infeasible"
    np.testing.assert_allclose(sol.z, [0.75, -0.25], atol=TOL)
    np.testing.assert_allclose(sol.hard_violation, [0.5, 0.5], atol=TOL)
    assert sol.value("diff") == pytest.approx(0.0, abs=TOL)


def test_duplicated_feasible_hard_rows_are_not_reported_infeasible() -> None:
    # x1 + x2 >= 1 and x1 + x2 >= 1.5 (the same row twice) are feasible: x1 + x2 >= 1.5.
    # Level 1: x1 - x2 = 0; level 2: x1 + x2 = 0 pushes the sum down to 1.5 -> z = (0.75, 0.75),
    # values 0 and 2.25.
    levels = [eq("diff", [[1.0, -1.0]]), eq("sum", [[1.0, 1.0]])]
    qp = LexQP(2, ineq_matrix=[[1.0, 1.0], [1.0, 1.0]], levels=levels)
    sol = qp.solve(None, arr(1.0, 1.5), arr(INF, INF), [arr(0.0), arr(0.0)])
    assert sol.status == "optimal"
    assert np.max(sol.hard_violation) <= 1e-8
    np.testing.assert_allclose(sol.z, [0.75, 0.75], atol=TOL)
    assert sol.value("sum") == pytest.approx(2.25, abs=TOL)


def test_feasible_hard_set_reports_zero_violation() -> None:
    # 0 <= x <= 1 and a level x = 3 -> x = 1, hard violation ~0 (within the band), optimal.
    qp = LexQP(1, ineq_matrix=[[1.0]], levels=[eq("x", [[1.0]])])
    sol = qp.solve(ineq_lower=arr(0.0), ineq_upper=arr(1.0), level_data=[arr(3.0)])
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [1.0], atol=TOL)
    assert np.max(sol.hard_violation) <= 1e-8
    assert sol.value("x") == pytest.approx(4.0, abs=TOL)


# --------------------------------------------------------------------------- inequality levels
def test_inequality_level_with_a_unique_least_violating_point() -> None:
    # Level 1 rows: x1 + x2 <= -1, x1 >= 0, x2 >= 0. By symmetry (the objective is strictly
    # convex here) x1 = x2 = t <= 0 with violations (2t + 1, -t, -t): min (2t + 1)^2 + 2 t^2
    # -> 12 t + 4 = 0, t = -1/3, violations (1/3, 1/3, 1/3), value 1/3.
    # Level 2: x1 = 5 cannot move x1 beyond the 1e-9 band: value (5 + 1/3)^2 = 256/9.
    levels = [ineq("box", [[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]), eq("x1", [[1.0, 0.0]])]
    data = [(arr(-INF, 0.0, 0.0), arr(-1.0, INF, INF)), arr(5.0)]
    sol = LexQP(2, levels=levels).solve(level_data=data)
    np.testing.assert_allclose(sol.z, [-1 / 3, -1 / 3], atol=TOL)
    np.testing.assert_allclose(sol.levels[0].vector, [1 / 3, 1 / 3, 1 / 3], atol=TOL)
    assert sol.value("box") == pytest.approx(1 / 3, abs=TOL)
    assert sol.value("x1") == pytest.approx(256 / 9, abs=1e-7)
    assert_consistent(sol, levels, data)
    assert_truncation_invariant(2, levels, data)


def test_inequality_level_with_a_face_of_optima_is_not_degraded() -> None:
    # Level 1: x1 + x2 <= -1 and x1 + x2 >= 1 (conflicting): least violation on the whole line
    # x1 + x2 = 0, violations (1, 1), value 2 -- a face, so later levels have freedom.
    # Level 2: x1 - x2 = 4 on it -> (2, -2), value 0.
    # Level 3: x1 = 0 has no freedom left: value 4; level 4: x2 >= 0 (inequality): value 4.
    levels = [
        ineq("conflict", [[1.0, 1.0], [1.0, 1.0]]),
        eq("diff", [[1.0, -1.0]]),
        eq("x1", [[1.0, 0.0]]),
        ineq("x2", [[0.0, 1.0]]),
    ]
    data = [(arr(-INF, 1.0), arr(-1.0, INF)), arr(4.0), arr(0.0), (arr(0.0), arr(INF))]
    sol = LexQP(2, levels=levels).solve(level_data=data)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [2.0, -2.0], atol=TOL)
    values = [sol.value(name) for name in ("conflict", "diff", "x1", "x2")]
    np.testing.assert_allclose(values, [2.0, 0.0, 4.0, 4.0], atol=1e-7)
    assert_consistent(sol, levels, data)
    assert_truncation_invariant(2, levels, data)


def test_chain_of_inequality_levels_fixing_variables_one_by_one() -> None:
    # Hard: x >= 0, x1 + ... + x5 <= 3. Level k: x_k >= 2.
    # Level 1: x1 = 2 (value 0). Level 2: x2 <= 3 - 2 = 1 -> x2 = 1 (violation 1, value 1).
    # Levels 3, 4, 5: nothing left -> x = 0, violation 2, value 4 each. z = (2, 1, 0, 0, 0).
    n = 5
    C = np.vstack([np.eye(n), np.ones((1, n))])
    lower = np.concatenate([np.zeros(n), [-INF]])
    upper = np.concatenate([np.full(n, INF), [3.0]])
    levels = [ineq(f"x{k}", np.eye(n)[k]) for k in range(n)]
    data = [(arr(2.0), arr(INF))] * n
    sol = LexQP(n, ineq_matrix=C, levels=levels).solve(None, lower, upper, data)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [2.0, 1.0, 0.0, 0.0, 0.0], atol=TOL)
    np.testing.assert_allclose([lv.value for lv in sol.levels], [0, 1, 4, 4, 4], atol=1e-7)
    assert_consistent(sol, levels, data)
    assert_truncation_invariant(n, levels, data, ineq_matrix=C, ineq_lower=lower,
                                ineq_upper=upper)


# --------------------------------------------------------------------------- degenerate chains
def greedy_cumsum_chain(n: int, target: float, bound: float) -> np.ndarray:
    """Hand derivation of the chain below: level k only chooses x_k.

    With v_k = x_1 + ... + x_k, |x_j| <= bound and v_n = 0, once v_1..v_{k-1} are fixed,
    x_k must keep a completion: v_k in [-(n - k) bound, (n - k) bound] and |x_k| <= bound.
    Level k then takes the target step target - v_{k-1} clipped to that interval.
    """
    x = np.zeros(n)
    v = 0.0
    for k in range(1, n + 1):
        rest = (n - k) * bound
        lo = max(-bound, -rest - v)
        hi = min(bound, rest - v)
        x[k - 1] = min(max(target - v, lo), hi)
        v += x[k - 1]
    return x


@pytest.mark.parametrize(
    ("n", "target", "bound"),
    [(8, 3.0, 1.0), (8, 2.5, 1.0), (12, -4.3, 0.7), (24, 5.0, 1.0), (24, 1.23, 0.41)],
)
def test_chain_of_one_row_tasks_shrinking_to_a_point(n: int, target: float, bound: float) -> None:
    # The degenerate case of docs/design.md, "Equality chains": levels v_k = target
    # (k = 1..n-1), hard |x_j| <= bound and v_n = 0. After a few levels the feasible set is a
    # single point (e.g. n = 8, target 3: x = (1, 1, 1, 0, 0, -1, -1, -1), values 4, 1, 0, 0,
    # 0, 1, 4), and the remaining levels must still be exact.
    L = np.tril(np.ones((n, n)))  # row k: v_k = x_1 + ... + x_k
    levels = [eq(f"v{k + 1}", L[k]) for k in range(n - 1)]
    data = [arr(target)] * (n - 1)
    qp = LexQP(n, eq_matrix=np.ones((1, n)), ineq_matrix=np.eye(n), levels=levels)
    sol = qp.solve(arr(0.0), np.full(n, -bound), np.full(n, bound), data)
    expected = greedy_cumsum_chain(n, target, bound)
    if (n, target, bound) == (8, 3.0, 1.0):
        np.testing.assert_allclose(expected, [1, 1, 1, 0, 0, -1, -1, -1])
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, expected, atol=1e-7)
    v = np.cumsum(expected)[:-1]
    np.testing.assert_allclose([lv.value for lv in sol.levels], (v - target) ** 2, atol=1e-6)
    assert np.max(sol.hard_violation) <= 1e-8
    assert abs(sol.z.sum()) <= 1e-10
    assert_consistent(sol, levels, data)


def test_chain_is_exact_on_repeated_warm_solves() -> None:
    # The same LexQP object reused for a sequence of targets (warm-started working sets) gives
    # the same results as fresh objects.
    n, bound = 12, 1.0
    L = np.tril(np.ones((n, n)))
    levels = [eq(f"v{k + 1}", L[k]) for k in range(n - 1)]
    qp = LexQP(n, eq_matrix=np.ones((1, n)), ineq_matrix=np.eye(n), levels=levels)
    for target in (3.0, 2.5, -1.7, 3.0, 0.0, 4.4, 3.0):
        data = [arr(target)] * (n - 1)
        sol = qp.solve(arr(0.0), np.full(n, -bound), np.full(n, bound), data)
        np.testing.assert_allclose(sol.z, greedy_cumsum_chain(n, target, bound), atol=1e-7)


# --------------------------------------------------------------------------- skips
def test_level_already_satisfied_is_skipped() -> None:
    # From z = 0: x1 <= 1 (inequality) and x1 + x2 = 0 (equality) already hold: no QP at all.
    levels = [ineq("le", [[1.0, 0.0]]), eq("zero", [[1.0, 1.0]])]
    data = [(arr(-INF), arr(1.0)), arr(0.0)]
    sol = LexQP(2, levels=levels, settings=AS).solve(level_data=data)
    assert [lv.solved_by for lv in sol.levels] == ["skip", "skip"]
    assert sol.qp_solves == 0
    np.testing.assert_array_equal(sol.z, [0.0, 0.0])
    assert sol.value("le") == 0.0 and sol.value("zero") == 0.0


def test_level_satisfied_at_a_feasible_initial_guess_is_skipped() -> None:
    # Hard 0 <= x <= 2, level x = 1.5; the initial guess 1.5 is feasible and optimal already.
    qp = LexQP(1, ineq_matrix=[[1.0]], levels=[eq("x", [[1.0]])], settings=AS)
    sol = qp.solve(None, arr(0.0), arr(2.0), [arr(1.5)], initial_guess=arr(1.5))
    assert sol.qp_solves == 0
    assert sol.levels[0].solved_by == "skip"
    np.testing.assert_allclose(sol.z, [1.5])


def test_level_with_no_remaining_freedom_is_skipped() -> None:
    # Level 1 fixes both variables (x = (1, 2)); level 2 (x1 + x2 = 0, value 9) and level 3
    # (x2 >= 5 inequality, violation 3, value 9) have no freedom: skipped, values reported.
    levels = [eq("both", np.eye(2)), eq("sum", [[1.0, 1.0]]), ineq("x2", [[0.0, 1.0]])]
    data = [arr(1.0, 2.0), arr(0.0), (arr(5.0), arr(INF))]
    sol = LexQP(2, levels=levels, settings=AS).solve(level_data=data)
    np.testing.assert_allclose(sol.z, [1.0, 2.0], atol=1e-12)
    assert [lv.solved_by for lv in sol.levels][1:] == ["skip", "skip"]
    assert sol.value("sum") == pytest.approx(9.0, abs=1e-10)
    assert sol.value("x2") == pytest.approx(9.0, abs=1e-10)


def test_no_freedom_from_the_hard_equalities() -> None:
    # E = I fixes z = (1, -1): every level is skipped with its residual.
    levels = [eq("a", [[1.0, 1.0]]), ineq("b", [[1.0, 0.0]])]
    data = [arr(3.0), (arr(-INF), arr(0.0))]
    sol = LexQP(2, eq_matrix=np.eye(2), levels=levels, settings=AS).solve(arr(1.0, -1.0),
                                                                          level_data=data)
    np.testing.assert_allclose(sol.z, [1.0, -1.0], atol=1e-12)
    assert [lv.solved_by for lv in sol.levels] == ["skip", "skip"]
    assert sol.value("a") == pytest.approx(9.0, abs=1e-10)
    assert sol.value("b") == pytest.approx(1.0, abs=1e-10)


def test_value_by_name() -> None:
    sol = LexQP(1, levels=[eq("a", [[1.0]]), eq("b", [[1.0]])]).solve(
        level_data=[arr(1.0), arr(4.0)]
    )
    assert sol.value("a") == pytest.approx(0.0, abs=1e-20)
    assert sol.value("b") == pytest.approx(9.0, abs=1e-12)
    with pytest.raises(KeyError):
        sol.value("missing")


def test_proxsuite_backend_on_a_well_posed_hierarchy() -> None:
    # The optional backend on test_hard_inequality_forces_the_qp_path (loose tolerance: an
    # interior-point/ALM solver stops near, not at, the face).
    levels = [eq("sum", [[1.0, 1.0]]), eq("x2", [[0.0, 1.0]])]
    qp = LexQP(2, ineq_matrix=[[0.0, 1.0]], levels=levels,
               settings=LexSettings(backend="proxsuite", max_iter=1000))
    sol = qp.solve(None, arr(-INF), arr(0.5), [arr(2.0), arr(3.0)])
    assert sol.status in ("optimal", "inaccurate")
    np.testing.assert_allclose(sol.z, [1.5, 0.5], atol=1e-5)
    assert sol.value("sum") <= 1e-8


# --------------------------------------------------------------------------- input validation
def test_invalid_construction_raises_value_error() -> None:
    with pytest.raises(ValueError):
        Level("bad", np.eye(2), "objective")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Level("nan", np.array([[np.nan, 1.0]]), "equality")
    with pytest.raises(ValueError):
        Level("inf", np.array([[np.inf, 1.0]]), "inequality")
    with pytest.raises(ValueError):
        LexQP(0)
    with pytest.raises(ValueError):
        LexQP(2, eq_matrix=np.ones((1, 3)))
    with pytest.raises(ValueError):
        LexQP(2, ineq_matrix=np.ones((2, 1)))
    with pytest.raises(ValueError):
        LexQP(2, levels=[eq("wide", np.ones((1, 3)))])
    with pytest.raises(ValueError):
        LexQP(2, settings=LexSettings(backend="cplex"))  # type: ignore[arg-type]


def test_nan_hard_matrices_raise_value_error() -> None:
    with pytest.raises(ValueError):
        LexQP(1, eq_matrix=np.array([[np.nan]]))
    with pytest.raises(ValueError):
        LexQP(1, ineq_matrix=np.array([[np.nan]]))


def _small() -> LexQP:
    levels = [eq("e", np.eye(2)), ineq("i", np.eye(2))]
    return LexQP(2, eq_matrix=[[1.0, 1.0]], ineq_matrix=np.eye(2), levels=levels)


GOOD = {
    "eq_rhs": arr(1.0),
    "ineq_lower": arr(-1.0, -1.0),
    "ineq_upper": arr(1.0, 1.0),
    "level_data": [arr(0.0, 0.0), (arr(-1.0, -1.0), arr(1.0, 1.0))],
}


def test_good_inputs_solve() -> None:
    sol = _small().solve(**GOOD)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.z, [0.5, 0.5], atol=1e-10)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("eq_rhs", arr(1.0, 2.0)),
        ("ineq_lower", arr(-1.0, -1.0, -1.0)),
        ("ineq_upper", arr(1.0, 1.0, 1.0)),
        ("level_data", [arr(0.0, 0.0)]),
        ("level_data", [arr(0.0, 0.0, 0.0), (arr(-1.0, -1.0), arr(1.0, 1.0))]),
        ("level_data", [arr(0.0, 0.0), (arr(-1.0, -1.0, -1.0), arr(1.0, 1.0, 1.0))]),
    ],
)
def test_wrong_shapes_raise_value_error(key: str, value) -> None:
    with pytest.raises(ValueError):
        _small().solve(**{**GOOD, key: value})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("ineq_lower", arr(-1.0)),  # length 1 for 2 rows: must not be broadcast silently
        ("level_data", [arr(0.0), (arr(-1.0, -1.0), arr(1.0, 1.0))]),
        ("level_data", [arr(0.0, 0.0), (arr(-1.0), arr(1.0))]),
    ],
)
def test_broadcastable_wrong_lengths_raise_value_error(key: str, value) -> None:
    with pytest.raises(ValueError):
        _small().solve(**{**GOOD, key: value})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("eq_rhs", arr(np.nan)),
        ("ineq_lower", arr(np.nan, -1.0)),
        ("ineq_upper", arr(1.0, np.nan)),
        ("level_data", [arr(np.nan, 0.0), (arr(-1.0, -1.0), arr(1.0, 1.0))]),
        ("level_data", [arr(0.0, 0.0), (arr(np.nan, -1.0), arr(1.0, 1.0))]),
        ("level_data", [arr(0.0, 0.0), (arr(-1.0, -1.0), arr(1.0, np.nan))]),
    ],
)
def test_nan_data_raise_value_error(key: str, value) -> None:
    with pytest.raises(ValueError):
        _small().solve(**{**GOOD, key: value})


def test_infinite_equality_data_raise_value_error() -> None:
    # +-inf is meaningful for bounds, never for an equality right-hand side or target.
    with pytest.raises(ValueError):
        _small().solve(**{**GOOD, "eq_rhs": arr(np.inf)})
    with pytest.raises(ValueError):
        _small().solve(**{**GOOD, "level_data": [arr(np.inf, 0.0), GOOD["level_data"][1]]})


def test_bad_initial_guess_and_level_count_raise_value_error() -> None:
    with pytest.raises(ValueError):
        _small().solve(**{**GOOD, "level_data": GOOD["level_data"][:1]})
    with pytest.raises(ValueError):
        _small().solve(**GOOD, initial_guess=arr(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        _small().solve(**GOOD, initial_guess=arr(np.nan, 0.0))


# --------------------------------------------------------------------------- randomised
def random_hierarchy(seed: int, unique: bool):
    """A random small hierarchy with hard constraints feasible at a known point z0.

    Returns (n, problem kwargs for LexQP, solve kwargs, levels, data). Includes rank-deficient
    and duplicated rows, equality rows (l == u) and one-sided bounds in the hard set. With
    ``unique`` the last level is a full-rank n-row equality task, so the lexicographic optimum
    is a unique point.
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    z0 = rng.normal(size=n) * 2.0

    def rows(m: int) -> np.ndarray:
        M = rng.normal(size=(m, n))
        if m >= 2 and rng.random() < 0.3:
            M[-1] = M[0] * rng.choice([1.0, -2.0])  # duplicated / dependent row
        if rng.random() < 0.2:
            M = np.round(M)  # integer rows (often sparse, sometimes zero)
        return M

    p = int(rng.integers(0, min(2, n - 1) + 1)) if n > 1 else 0
    E = rows(p) if p else None
    mC = int(rng.integers(0, 7))
    C = rows(mC) if mC else None
    problem = {"eq_matrix": E, "ineq_matrix": C}
    solve = {"eq_rhs": E @ z0 if p else None}
    if mC:
        solve["ineq_lower"], solve["ineq_upper"] = bounds_around(rng, C @ z0, 0.25)
    levels, data = [], []
    for i in range(int(rng.integers(1, 5))):
        m = int(rng.integers(1, 4))
        M = rows(m)
        if rng.random() < 0.5:
            levels.append(eq(f"e{i}", M))
            data.append(rng.normal(size=m) * 3.0)
        else:
            levels.append(ineq(f"i{i}", M))
            centre = rng.normal(size=m) * 3.0
            width = rng.exponential(0.5, size=m)
            lo, hi = centre - width, centre + width
            lo[rng.random(m) < 0.3] = -INF
            hi[rng.random(m) < 0.3] = INF
            data.append((lo, hi))
    if unique:
        levels.append(eq("last", rng.normal(size=(n, n))))
        data.append(rng.normal(size=n) * 3.0)
    return n, problem, solve, levels, data


class ReferenceFailed(Exception):
    """The brute-force reference (not the solver under test) could not decide a level."""


def reference_lex(n, problem, solve, levels, data, fix_tol=1e-9):
    """Brute force: each level solved by cvxpy + Clarabel, its optimum fixed as a constraint.

    The hard constraints are feasible by construction and imposed exactly. An inequality
    level's optimal violation vector s* is then fixed as lo - s* - tol <= M z <= hi + s* + tol,
    an equality task's optimal residual r* as |M z - b - r*| <= tol. tol equals LexQP's band:
    later levels can be very sensitive to it (values moving by ~1e3 x tol were seen), so a
    looser reference would not be comparable at 1e-6. Returns (values, z).
    """
    cp = pytest.importorskip("cvxpy")
    z = cp.Variable(n)
    fixed = []
    if problem["eq_matrix"] is not None:
        fixed.append(problem["eq_matrix"] @ z == solve["eq_rhs"])
    C = problem["ineq_matrix"]
    if C is not None:
        lo, hi = solve["ineq_lower"], solve["ineq_upper"]
        tight = lo == hi
        for rows, make in (
            (tight, lambda r: C[r] @ z == hi[r]),
            (np.isfinite(hi) & ~tight, lambda r: C[r] @ z <= hi[r]),
            (np.isfinite(lo) & ~tight, lambda r: C[r] @ z >= lo[r]),
        ):
            if rows.any():
                fixed.append(make(rows))

    def minimise(objective, extra) -> None:
        prob = cp.Problem(cp.Minimize(objective), fixed + extra)
        for tol in (1e-12, 1e-10, 1e-9):  # Clarabel cannot always certify 1e-12 (round-off)
            try:
                prob.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol,
                           max_iter=500)
            except cp.error.SolverError:
                continue
            if z.value is None:  # z absent (no finite bound anywhere): any z is optimal
                z.value = np.zeros(n)
            if prob.status == cp.OPTIMAL:
                return
        # Once the fixed levels leave only a sliver (width ~fix_tol) Clarabel may stop at
        # "optimal_inaccurate"; a point of the sliver is then accurate enough.
        if prob.status == cp.OPTIMAL_INACCURATE:
            worst = max(float(np.max(c.violation(), initial=0.0)) for c in prob.constraints)
            if worst <= 10 * fix_tol:
                return
        raise ReferenceFailed(prob.status)

    def relaxed_rows(M, lo, hi) -> float:
        s = cp.Variable(M.shape[0])
        cons = [s >= 0]
        up, dn = np.isfinite(hi), np.isfinite(lo)
        if up.any():
            cons.append(M[up] @ z <= hi[up] + s[up])
        if dn.any():
            cons.append(M[dn] @ z >= lo[dn] - s[dn])
        # Minimising ||s||^2 when the optimum is s = 0 lacks strict complementarity and an
        # interior-point method then stalls near 1e-7; the LP min sum(s) decides that case.
        minimise(cp.sum(s), cons)
        if float(np.sum(s.value)) > 1e-9:
            minimise(cp.sum_squares(s), cons)
        mz = M @ z.value
        viol = np.maximum(np.maximum(lo - mz, mz - hi), 0.0)
        if up.any():
            fixed.append(M[up] @ z <= hi[up] + viol[up] + fix_tol)
        if dn.any():
            fixed.append(M[dn] @ z >= lo[dn] - viol[dn] - fix_tol)
        return float(viol @ viol)

    values = []
    for level, d in zip(levels, data, strict=True):
        M = level.matrix
        if level.kind == "inequality":
            values.append(relaxed_rows(M, *d))
        else:
            minimise(cp.sum_squares(M @ z - d), [])
            r = M @ z.value - d
            values.append(float(r @ r))
            fixed.append(cp.abs(M @ z - d - r) <= fix_tol)
    return np.array(values), np.asarray(z.value)


def reference_or_reject(*args):
    try:
        return reference_lex(*args)
    except ReferenceFailed as exc:  # rare (~0.3 %): the reference, not LexQP, gave up
        note(f"reference failed: {exc}")
        reject()


def solve_lex(n, problem, solve, levels, data) -> LexSolution:
    sol = LexQP(n, levels=levels, **problem).solve(level_data=data, **solve)
    assert sol.status == "optimal"  # hard sets are feasible at z0 by construction
    if problem["eq_matrix"] is not None:
        np.testing.assert_allclose(problem["eq_matrix"] @ sol.z, solve["eq_rhs"], atol=1e-9)
    assert np.max(sol.hard_violation, initial=0.0) <= 1e-8
    assert_consistent(sol, levels, data)
    return sol


RANDOM = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@RANDOM
@given(seed=SEEDS)
def test_random_hierarchy_matches_brute_force_reference(seed: int) -> None:
    _random_hierarchy_against_reference(seed, unique=False)


@RANDOM
@given(seed=SEEDS)
def test_random_hierarchy_with_unique_optimum_matches_reference_point(seed: int) -> None:
    sol, ref_z = _random_hierarchy_against_reference(seed, unique=True)
    np.testing.assert_allclose(sol.z, ref_z, atol=1e-5)


def _random_hierarchy_against_reference(seed: int, unique: bool):
    """The level values of :func:`random_hierarchy`'s solve are the brute-force reference's;
    (the solution, the reference point)."""
    n, problem, solve, levels, data = random_hierarchy(seed, unique=unique)
    ref_values, ref_z = reference_or_reject(n, problem, solve, levels, data)
    sol = solve_lex(n, problem, solve, levels, data)
    values = np.array([lv.value for lv in sol.levels])
    np.testing.assert_allclose(values, ref_values, rtol=1e-6, atol=1e-6)
    return sol, ref_z


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=SEEDS)
def test_random_hierarchy_values_invariant_under_truncation(seed: int) -> None:
    n, problem, solve, levels, data = random_hierarchy(seed, unique=False)
    assert_truncation_invariant(n, levels, data, **problem, **solve)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=SEEDS)
def test_reused_solver_object_matches_fresh_objects(seed: int) -> None:
    # Warm-started working sets and cached level QPs must not change the answer.
    n, problem, solve, levels, data = random_hierarchy(seed, unique=True)
    rng = np.random.default_rng(seed + 1)
    data2 = [
        d + rng.normal(size=d.shape) if lv.kind == "equality"
        else tuple(v + rng.normal() * 0.5 for v in d)
        for lv, d in zip(levels, data, strict=True)
    ]
    shared = LexQP(n, levels=levels, **problem)
    for d in (data, data2, data):
        a = shared.solve(level_data=d, **solve)
        b = LexQP(n, levels=levels, **problem).solve(level_data=d, **solve)
        # Within the 1e-9 bands of fixed levels the two may pick different points, and later
        # levels amplify that by their multipliers (up to ~1e4 seen). Hinted rows count as
        # active only at their bound up to round-off (test_active_set.test_hint_row_near_but_
        # not_at_its_bound_...); with that, 300 random hierarchies agree to 1e-7 relative.
        np.testing.assert_allclose(a.z, b.z, atol=1e-5)
        np.testing.assert_allclose([lv.value for lv in a.levels],
                                   [lv.value for lv in b.levels], rtol=1e-7, atol=1e-8)
