"""The rank-one active sets of controllers/active_set.py: one-row equality tasks and chains.

:func:`solve_rank_one` (one task, (c^T y + r0)^2 over a polyhedron) is compared with the general
:func:`solve_active_set` on random problems, and :func:`solve_rank_one_chain` (a lexicographic
run of such tasks) with an independent characterisation (docs/design.md, "Speed levels"): task
j's optimum is c_j^T y = clip(-r_j, [lo_j, hi_j]) where [lo_j, hi_j] is the range of c_j^T y over
the constraints with the tasks above fixed -- two LPs, solved by HiGHS (scipy.optimize.linprog).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lexbus.controllers.active_set import solve_active_set, solve_rank_one, solve_rank_one_chain

INF = np.inf
BOX = 1e7  # |y| <= BOX in the LP oracle, so that HiGHS never answers "infeasible or unbounded"
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
RANDOM = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def max_violation(C, lower, upper, y) -> float:
    if C.shape[0] == 0:
        return 0.0
    cy = C @ y
    return float(np.max(np.maximum(np.maximum(lower - cy, cy - upper), 0.0)))


def random_polyhedron(rng: np.random.Generator, n: int, m: int):
    """Rows and bounds around y = 0 (feasible): some infinite, some equal, some active at 0,
    some duplicated or negated (implicit equalities)."""
    C = rng.normal(size=(m, n))
    if rng.random() < 0.3:
        C = np.round(C)
    if m >= 2 and rng.random() < 0.4:
        C[1] = C[0] * rng.choice([1.0, 2.0, -1.0])
    lower = -rng.exponential(1.0, size=m)
    upper = rng.exponential(1.0, size=m)
    lower[rng.random(m) < 0.2] = -INF
    upper[rng.random(m) < 0.2] = INF
    upper[rng.random(m) < 0.2] = 0.0  # active at the start
    lower[rng.random(m) < 0.1] = 0.0
    eq = rng.random(m) < 0.1
    lower[eq] = upper[eq] = 0.0
    return C, lower, upper


# --------------------------------------------------------------------------- one task
def test_rank_one_hand_derived() -> None:
    # min (y1 + y2 - 3)^2 s.t. y1 <= 1, y2 <= 0.5 from 0: y1 + y2 can reach 1.5 at most, so
    # the residual is -1.5 and both bounds are active.
    res = solve_rank_one(np.array([1.0, 1.0]), -3.0, np.eye(2), np.full(2, -INF),
                         np.array([1.0, 0.5]))
    assert res.converged
    np.testing.assert_allclose(res.x, [1.0, 0.5], atol=1e-12)
    assert sorted(res.working_set) == [(0, 1), (1, 1)]


def test_rank_one_parallel_rows_never_block() -> None:
    # Row 1 = -row 0, both with upper bound 0: an implicit equality c0 y = 0. The residual is
    # reduced along c0's null space only; a row parallel to a working row must not block a
    # step (its C p is round-off), or the method cycles between the two rows.
    c = np.array([1.7, 0.2, 0.5])
    C = np.array([[1.57, 0.66, 0.30], [-1.57, -0.66, -0.30], [-0.33, -0.15, 2.30]])
    lower = np.array([-INF, -0.9, -0.5])
    upper = np.array([0.0, 0.0, 0.8])
    res = solve_rank_one(c, -7.5, C, lower, upper, [(0, 1)], max_iter=50)
    assert res.converged
    assert max_violation(C, lower, upper, res.x) <= 1e-9
    ref = solve_active_set(2.0 * np.outer(c, c), -15.0 * c, C, lower, upper, np.zeros(3),
                           max_iter=50)
    assert (c @ res.x - 7.5) ** 2 == pytest.approx((c @ ref.x - 7.5) ** 2, rel=1e-9, abs=1e-9)


@RANDOM
@given(seed=SEEDS, hinted=st.booleans())
def test_rank_one_matches_general_active_set(seed: int, hinted: bool) -> None:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 9)), int(rng.integers(0, 15))
    C, lower, upper = random_polyhedron(rng, n, m)
    c, r0 = rng.normal(size=n), float(rng.normal() * 3.0)
    ref = solve_active_set(2.0 * np.outer(c, c), 2.0 * r0 * c, C, lower, upper, np.zeros(n),
                           max_iter=300)
    assert ref.converged
    res = solve_rank_one(c, r0, C, lower, upper, ref.working_set if hinted else None,
                         max_iter=300)
    assert res.converged
    assert max_violation(C, lower, upper, res.x) <= 1e-9
    f, f_ref = (c @ res.x + r0) ** 2, (c @ ref.x + r0) ** 2
    assert f == pytest.approx(f_ref, rel=1e-9, abs=1e-9)


# --------------------------------------------------------------------------- chains
def lp_range(c, C, lower, upper, fixed_rows, fixed_vals, tols=(1e-9, 1e-8, 1e-7)):
    """min and max of c^T y over lower <= C y <= upper and fixed_rows y = fixed_vals (HiGHS),
    all relaxed by a tolerance (the first of ``tols`` for which HiGHS's presolve does not call
    the sliver left by degenerate tasks infeasible). Returns (lo, hi, tol)."""
    for tol in tols:
        out = _lp_range(c, C, lower, upper, fixed_rows, fixed_vals, tol)
        if out is not None:
            return (*out, tol)
    raise AssertionError("the LP oracle found no feasible point")


def _lp_range(c, C, lower, upper, fixed_rows, fixed_vals, tol):
    linprog = pytest.importorskip("scipy.optimize").linprog
    n = c.size
    A, b = [], []
    for i in range(C.shape[0]):
        if np.isfinite(upper[i]):
            A.append(C[i])
            b.append(upper[i] + tol)
        if np.isfinite(lower[i]):
            A.append(-C[i])
            b.append(-lower[i] + tol)
    for row, val in zip(fixed_rows, fixed_vals, strict=True):
        A += [row, -row]
        b += [val + tol, -val + tol]
    kw = {"A_ub": np.array(A) if A else None, "b_ub": np.array(b) if b else None,
          "bounds": [(-BOX, BOX)] * n, "method": "highs"}
    out = []
    for sign in (1.0, -1.0):
        r = linprog(sign * c, **kw)
        if r.status == 2:  # infeasible
            return None
        assert r.status == 0, r.message
        value = sign * r.fun
        out.append(value if abs(value) < 1e-2 * BOX else -sign * INF)  # at the box: unbounded
    return out[0], out[1]


def random_chain(seed: int):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    t = int(rng.integers(1, n + 2))
    m = int(rng.integers(1, 16))
    C, lower, upper = random_polyhedron(rng, n, m)
    cs = rng.normal(size=(t, n))
    if t >= 2 and rng.random() < 0.3:
        cs[-1] = cs[0] * 2.0  # a task already fixed by one above
    if rng.random() < 0.5:  # lower-triangular tasks, as the speed levels v_k of the bus
        cs = np.tril(np.abs(cs) + 0.1)[:t]
    rs = rng.normal(size=t) * 3.0
    return n, C, lower, upper, cs, rs


def solved_random_chain(seed: int):
    """:func:`random_chain` and its chain solve (flags by :func:`chain_flags`, 300 iterations):
    n, C, lower, upper, cs, rs, result."""
    n, C, lower, upper, cs, rs = random_chain(seed)
    free, pins = chain_flags(cs)
    res = solve_rank_one_chain(cs, rs, C, lower, upper, free, pins, max_iter=300)
    return n, C, lower, upper, cs, rs, res


def chain_flags(cs: np.ndarray) -> tuple[list[bool], list[bool]]:
    """free (freedom left on entry) and pins (row independent of those above), by rank."""
    t, n = cs.shape
    free, pins = [], []
    for j in range(t):
        rank_before = np.linalg.matrix_rank(cs[:j]) if j else 0
        free.append(rank_before < n)
        pins.append(np.linalg.matrix_rank(cs[: j + 1]) > rank_before)
    return free, pins


def assert_clipped_targets(cs, rs, C, lower, upper, y) -> None:
    """y is feasible and each task's value c_j^T y is its target -r_j clipped to the range
    that the polyhedron and the tasks above (at their values) leave (the LP oracle)."""
    assert max_violation(C, lower, upper, y) <= 1e-9
    vals = cs @ y
    for j in range(cs.shape[0]):
        lo, hi, tol = lp_range(cs[j], C, lower, upper, cs[:j], vals[:j])
        expected = min(max(-rs[j], lo), hi)
        # The oracle relaxes the tasks above by tol; where the range is that sensitive to
        # them (a sliver: 10 x tol moves it by more than 1e-7) it cannot judge the solver's
        # exactly fixed tasks, and the comparison stops there.
        probe = _lp_range(cs[j], C, lower, upper, cs[:j], vals[:j], 10 * tol)
        if probe is None or abs(min(max(-rs[j], probe[0]), probe[1]) - expected) > 1e-7 * (
            1.0 + abs(expected)
        ):
            break
        assert vals[j] == pytest.approx(expected, abs=1e-6 * (1.0 + abs(expected)))


@RANDOM
@given(seed=SEEDS)
def test_chain_task_values_are_the_clipped_targets(seed: int) -> None:
    n, C, lower, upper, cs, rs, res = solved_random_chain(seed)
    assert res.converged
    assert_clipped_targets(cs, rs, C, lower, upper, res.y)


@RANDOM
@given(seed=SEEDS)
def test_chain_equals_tasks_one_by_one(seed: int) -> None:
    # The same run solved task by task with solve_rank_one in the tasks' null spaces.
    n, C, lower, upper, cs, rs, res = solved_random_chain(seed)
    y = np.zeros(n)
    for j in range(cs.shape[0]):
        if j:
            _, sv, vt = np.linalg.svd(cs[:j])
            Z = vt[int(np.sum(sv > 1e-10 * max(sv[0], 1.0))):].T
        else:
            Z = np.eye(n)
        if Z.shape[1] == 0 or np.linalg.norm(cs[j] @ Z) <= 1e-10 * np.linalg.norm(cs[j]):
            continue  # no freedom left in this task's direction
        cy = C @ y
        one = solve_rank_one(cs[j] @ Z, float(cs[j] @ y + rs[j]), C @ Z, lower - cy,
                             upper - cy, max_iter=300)
        assert one.converged
        y = y + Z @ one.x
    np.testing.assert_allclose(cs @ res.y, cs @ y, atol=1e-7)


def test_chain_skips_tasks_without_freedom_or_residual() -> None:
    # Task 1 fixes y1 (free), task 2 repeats it (no residual left: skipped), task 3 on y2.
    cs = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    rs = np.array([-1.0, -2.0, 3.0])
    C = np.eye(2)
    res = solve_rank_one_chain(cs, rs, C, np.full(2, -INF), np.array([INF, -0.5]),
                               [True, True, True], [True, False, True])
    assert res.converged
    np.testing.assert_allclose(res.y, [1.0, -3.0], atol=1e-12)
    assert res.solved == [True, False, True]
    np.testing.assert_allclose(res.start_residuals, [-1.0, 0.0, 3.0], atol=1e-12)


def test_chain_warm_working_set_gives_the_same_point() -> None:
    rng = np.random.default_rng(7)
    n, C, lower, upper, cs, rs = random_chain(7)
    free, pins = chain_flags(cs)
    cold = solve_rank_one_chain(cs, rs, C, lower, upper, free, pins)
    warm = solve_rank_one_chain(cs, rs, C, lower, upper, free, pins, cold.working_set)
    np.testing.assert_allclose(cs @ warm.y, cs @ cold.y, atol=1e-9)
    assert rng is not None


def test_chain_with_a_nearly_pinned_task_stays_finite_and_feasible() -> None:
    """A chain recorded in the benchmark (LexP (10) of a bus at rest before an obstacle):
    one task's row lies within ~1e-9 of the working rows' span. With a single projection the
    step kept a component of ~1e-7 of its length in that span, a row of the span passed the
    ratio test and entered the working set as a dependent row, and the zero pivot raised
    ZeroDivisionError in the compiled kernel. The result must be the lexicographic optimum."""
    d = np.load(Path(__file__).parent / "data" / "chain_near_pinned_task.npz")
    res = solve_rank_one_chain(d["cs"], d["rs"], d["C"], d["lower"], d["upper"], d["free"],
                               d["pins"])
    assert res.converged and np.all(np.isfinite(res.y))
    assert_clipped_targets(d["cs"], d["rs"], d["C"], d["lower"], d["upper"], res.y)
