"""WeightedMPC: the paper's weighted QP (11) (Sec. V, Fig. 6): plans, references, fallback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from weighted_cases import ENV_BOUNDS, rescaled_clarabel

from lexbus.bus_env.params import BusParams
from lexbus.controllers import LexMPC, Plan, WeightedMPC
from lexbus.controllers.daqp_qp import FAILED, INFEASIBLE
from lexbus.controllers.motion import AffineMotion, interval_grid
from lexbus.controllers.weighted import WeightedSettings

REFERENCE = Path(__file__).resolve().parent / "data" / "paper_plans.json"
P = BusParams()
TOL = 1e-5  # hard constraints (m/s, m/s^2)


def reference_case(case_id: str) -> dict:
    cases = json.loads(REFERENCE.read_text())["cases"]
    return next(c for c in cases if c["id"] == case_id)


@pytest.fixture(scope="module")
def mpc() -> WeightedMPC:
    return WeightedMPC()


def check_hard(plan: Plan, params: BusParams = P) -> None:
    """The hard constraints of (11): |a| <= a_max, 0 <= v_{k/2} <= v_max, v_K = a_K = 0."""
    assert np.all(np.isfinite(plan.accel)) and np.all(np.isfinite(plan.position))
    assert np.max(np.abs(plan.accel[1:-1])) <= params.safety_accel + TOL
    for v in (plan.speed[1:], plan.mid_speed):
        assert np.min(v) >= -TOL and np.max(v) <= params.max_speed + TOL
    assert abs(plan.speed[-1]) <= TOL and plan.accel[-1] == 0.0
    assert np.all(plan.comfort_slack >= 0) and np.all(plan.collision_slack >= 0)


def test_fig6_matches_reference() -> None:
    case = reference_case("fig6")
    inp = case["inputs"]
    assert inp["problem"] == "11"
    mpc = WeightedMPC()
    for _ in range(2):  # the grid's first solve, then one warm-started from its working set
        plan = mpc.plan(inp["v0"], inp["a0"], inp["vdes"], inp["x_obs"])
        assert plan.status == "optimal" and plan.policy == "weighted"
        # The reference is exact to ~1e-8 here (its a_7 = 4.4e-8 is 0).
        np.testing.assert_allclose(plan.accel[1:], case["a"], atol=5e-8, rtol=0)
        np.testing.assert_allclose(plan.speed[1:], case["v"], atol=5e-8, rtol=0)
        np.testing.assert_allclose(plan.position[1:], case["x"], atol=5e-8, rtol=0)
    assert mpc.stats["warm"] == 2 and mpc.stats["cold"] == 0


def test_fig6_shorter_stronger_peak_than_fig4(mpc: WeightedMPC) -> None:
    weighted = mpc.plan(11.11, 0.0, 11.11, 30.0)
    lex = LexMPC("at_all_cost").plan(11.11, 0.0, 11.11, 30.0)
    a_c = P.comfort_accel
    # Both brake beyond the comfort limit at once; (11) peaks stronger (at a_max)...
    assert weighted.accel[1] < -a_c - 0.5 and lex.accel[1] < -a_c - 0.5
    assert np.min(weighted.accel) < np.min(lex.accel) - 0.5
    assert np.min(weighted.accel) == pytest.approx(-P.safety_accel, abs=1e-6)
    # ... and shorter: back within the comfort limit sooner.
    beyond_w = np.flatnonzero(np.abs(weighted.accel) > a_c + 1e-6)
    beyond_l = np.flatnonzero(np.abs(lex.accel) > a_c + 1e-6)
    assert beyond_w.max() < beyond_l.max()
    assert len(beyond_w) < len(beyond_l)


def test_avoids_obstacle_at_30m(mpc: WeightedMPC) -> None:
    plan = mpc.plan(11.11, 0.0, 11.11, 30.0)
    assert plan.collision_free
    assert np.max(plan.position) <= 30.0 + 1e-6
    assert np.all(np.isclose(plan.obstacle, 30.0))


def test_terminal_stop(mpc: WeightedMPC) -> None:
    for first in (None, 0.3):
        plan = mpc.plan(8.0, -0.5, 11.11, 60.0, first_interval=first)
        assert plan.speed[-1] == pytest.approx(0.0, abs=1e-8)
        assert plan.accel[-1] == 0.0
        assert len(plan.accel) == (13 if first is None else 14)
        assert plan.times[1] == pytest.approx(1.0 if first is None else 0.3)


def test_no_obstacle_keeps_desired_speed_first(mpc: WeightedMPC) -> None:
    plan = mpc.plan(11.11, 0.0, 11.11)
    assert plan.status == "optimal"
    assert plan.speed[1] == pytest.approx(11.11, abs=1e-6)
    assert abs(plan.accel[1]) <= 1e-6
    assert np.all(plan.collision_slack == 0.0) and np.all(np.isinf(plan.obstacle))
    # then a comfortable stop at the end of the horizon (terminal constraint (6))
    assert np.max(np.abs(plan.accel)) <= P.comfort_accel + 1e-6
    check_hard(plan)


def test_obstacle_too_close_is_hit_softly(mpc: WeightedMPC) -> None:
    # Like Fig. 5: the bus cannot stop within a_max before 20 m, so w > 0 but |a| <= a_max.
    plan = mpc.plan(11.11, 0.0, 11.11, 20.0)
    assert plan.status == "optimal"
    assert not plan.collision_free
    check_hard(plan)
    assert plan.accel[1] == pytest.approx(-P.safety_accel, abs=1e-6)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    v0=st.floats(0.0, 11.11),
    a0=st.floats(-3.0, 1.0),
    vdes=st.floats(0.0, 11.11),
    obstacle=st.one_of(st.none(), st.floats(-5.0, 120.0)),
    first=st.one_of(st.none(), st.floats(0.05, 0.99)),
)
def test_plans_satisfy_hard_constraints(
    mpc: WeightedMPC, v0: float, a0: float, vdes: float, obstacle: float | None,
    first: float | None,
) -> None:
    plan = mpc.plan(v0, a0, vdes, obstacle, first_interval=first)
    assert plan.status in ("optimal", "inaccurate", "infeasible", "fallback")
    assert plan.policy == "weighted"
    assert np.all(np.isfinite(plan.accel)) and np.all(np.isfinite(plan.speed))
    if plan.status != "infeasible":
        check_hard(plan)
        # slacks are the excesses of the plan itself
        np.testing.assert_allclose(
            plan.comfort_slack, np.maximum(np.abs(plan.accel[1:-1]) - P.comfort_accel, 0)
        )


def test_infeasible_state_falls_back_to_least_violating_plan(mpc: WeightedMPC) -> None:
    # 0.1 m/s while braking at 3 m/s^2: v >= 0 cannot hold with |a| <= a_max.
    plan = mpc.plan(0.1, -3.0, 11.11, 30.0)
    assert plan.status == "infeasible"
    assert plan.policy == "weighted"
    assert np.all(np.isfinite(plan.accel)) and plan.speed[-1] == pytest.approx(0.0, abs=1e-6)


def test_solver_failure_gives_finite_fallback_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    mpc = WeightedMPC()
    mpc.plan(11.11, 0.0, 11.11, 30.0)
    grid = mpc._grid(None)

    def broken(cold: bool = False):
        return np.full(grid.qp.nz, np.nan), np.zeros(grid.qp.m), FAILED

    monkeypatch.setattr(grid.solver, "solve", broken)
    plan = mpc.plan(11.11, 0.0, 11.11, 30.0)
    assert plan.status == "fallback" and plan.policy == "weighted"
    assert mpc.stats["fallback"] == 1
    assert np.all(np.isfinite(plan.accel))
    check_hard(plan)
    assert plan.collision_free  # the strict LexMPC (10) still avoids the obstacle


def test_unchecked_result_meeting_the_hard_constraints_is_inaccurate(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A solver result whose multipliers are lost fails the check; it still meets the hard
    # constraints, so it is returned as "inaccurate" rather than replaced by the fallback.
    mpc = WeightedMPC()
    ref = mpc.plan(9.0, -0.5, 11.11, 25.0)
    grid = mpc._grid(None)
    solve = grid.solver.solve

    def no_multipliers(cold: bool = False):
        z, lam, status = solve(cold)
        return z, np.zeros_like(lam), status

    monkeypatch.setattr(grid.solver, "solve", no_multipliers)
    plan = mpc.plan(9.0, -0.5, 11.11, 25.0)
    assert plan.status == "inaccurate" and mpc.stats["unchecked"] == 1
    np.testing.assert_allclose(plan.accel, ref.accel, atol=1e-9)


def test_bad_input() -> None:
    mpc = WeightedMPC()
    with pytest.raises(ValueError, match="speed"):
        mpc.plan(float("nan"), 0.0, 11.11)
    with pytest.raises(ValueError, match="obstacle"):
        mpc.plan(5.0, 0.0, 11.11, float("inf"))
    with pytest.raises(ValueError, match="penalty"):
        WeightedSettings(penalty=-1.0)
    with pytest.raises(ValueError, match="backend"):
        WeightedSettings(backend="osqp")
    with pytest.raises(ValueError, match="max_grids"):
        WeightedSettings(max_grids=0)
    with pytest.raises(ValueError, match="iter_limit"):
        WeightedSettings(iter_limit=True)
    with pytest.raises(ValueError, match="predict needs an env"):
        mpc.predict(np.zeros(3))


def test_rescaled_penalty_keeps_minimiser() -> None:
    # The minimiser does not depend on the penalty scale above the exact-penalty threshold.
    plans = [
        WeightedMPC(settings=WeightedSettings(penalty=pen)).plan(9.0, -0.5, 11.11, 25.0)
        for pen in (3e4, 1e5, 1e6)
    ]
    for p in plans[1:]:
        np.testing.assert_allclose(p.accel, plans[0].accel, atol=1e-6)


def test_closed_loop_predict() -> None:
    import gymnasium as gym

    import lexbus  # noqa: F401

    env = gym.make("BusDecel-v0")
    mpc = WeightedMPC(env=env)
    obs, _ = env.reset(seed=0, options={"scenario": "paper-fig4"})
    collided = False
    for i in range(40):
        action, _ = mpc.predict(obs, episode_start=np.array([i == 0]))
        assert action.shape == (1,) and np.all(np.isfinite(action))
        assert action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)
        obs, _, terminated, truncated, info = env.step(action)
        collided |= bool(info["collision"])
        if terminated or truncated:
            break
    assert not collided
    assert mpc.last_plan is not None and mpc.last_plan.policy == "weighted"
    batch, _ = mpc.predict(obs[None, :])
    assert batch.shape == (1, 1)
    env.close()


def _clarabel_11(cp, v0, a0, vdes, obstacle, first, alpha, beta, tol):
    """QP (11) written directly in cvxpy (benchmark-only dependency), solved by Clarabel."""
    m = AffineMotion.build(interval_grid(P.T, P.N, first))
    K = m.K
    u, s, w = cp.Variable(K - 1), cp.Variable(K - 1), cp.Variable(K)
    x = AffineMotion.evaluate(m.position, u, v0, a0)
    v = AffineMotion.evaluate(m.speed, u, v0, a0)
    vm = AffineMotion.evaluate(m.mid_speed, u, v0, a0)
    weights_mid = np.array([P.gamma ** (K - k + 0.5) for k in range(1, K + 1)])
    weights = np.array([P.gamma ** (K - k) for k in range(1, K + 1)])
    # (w + alpha)^2 + (s + beta)^2 up to constants
    obj = (cp.sum_squares(w) + 2 * alpha * cp.sum(w) + cp.sum_squares(s) + 2 * beta * cp.sum(s)
           + cp.sum(cp.multiply(weights_mid, cp.square(vm - vdes)))
           + cp.sum(cp.multiply(weights, cp.square(v[1:] - vdes))))
    cons = [cp.abs(u) <= P.safety_accel, cp.abs(u) <= P.comfort_accel + s,
            v[1:K] >= 0, v[1:K] <= P.max_speed, vm >= 0, vm <= P.max_speed, v[K] == 0,
            w >= 0, s >= 0]
    if obstacle is not None:
        cons.append(x[1:] <= obstacle + w)
    # A plain objective scaling (1e-4) and tight tolerances make Clarabel ~1e-6 accurate on
    # the original alpha = 5e7 where it converges ("optimal"); ~1e-3 at its defaults.
    prob = cp.Problem(cp.Minimize(1e-4 * obj), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol, max_iter=500)
    return prob.status, u.value


def test_against_clarabel() -> None:
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("Clarabel not installed")
    rng = np.random.default_rng(2021)
    mpc = WeightedMPC()
    worst = {"optimal": 0.0, "optimal_inaccurate": 0.0, "alpha=1e6": 0.0}
    compared = 0
    for i in range(50):
        v0, a0 = rng.uniform(0.0, 11.11), rng.uniform(-3.0, 1.0)
        vdes = 11.11 if i % 2 else rng.uniform(0.0, 11.11)
        obstacle = None if i % 5 == 0 else rng.uniform(5.0, 80.0)
        first = None if i % 3 else rng.uniform(0.05, 0.99)
        plan = mpc.plan(v0, a0, vdes, obstacle, first_interval=first)
        status, u = _clarabel_11(cp, v0, a0, vdes, obstacle, first, P.alpha, P.beta, 1e-12)
        if status not in ("optimal", "optimal_inaccurate"):
            assert status == "infeasible" and plan.status == "infeasible"
            continue
        assert plan.status in ("optimal", "inaccurate")
        worst[status] = max(worst[status], float(np.max(np.abs(plan.accel[1:-1] - u))))
        # the same QP with alpha = beta = 1e6 (above the exact-penalty threshold, better
        # conditioned): Clarabel converges everywhere
        _, u6 = _clarabel_11(cp, v0, a0, vdes, obstacle, first, 1e6, 1e6, 1e-11)
        worst["alpha=1e6"] = max(worst["alpha=1e6"], float(np.max(np.abs(plan.accel[1:-1] - u6))))
        compared += 1
    assert compared >= 40
    assert worst["optimal"] <= 1e-4, worst
    assert worst["optimal_inaccurate"] <= 5e-3, worst  # Clarabel's own accuracy there
    assert worst["alpha=1e6"] <= 1e-5, worst


# ---------------------------------------------------------------------------------------------
# States that were slow in closed loop (evaluation.benchmark, paper / sudden-obstacle /
# red-light suites; degenerate: at rest at or creeping to a stop line, many rows met at once)
# and short first intervals of the absolute-time grid. The plans must be the minimisers of the
# QP itself: checked against Clarabel on the same rescaled QP.

SLOW_STATES = [  # (v0, a0, vdes, obstacle, first_interval)
    (0.0, 0.0, 11.11, 0.0, None),  # at rest at the stop line
    (0.0, 0.0036, 11.11, 0.0, None),
    (0.0995, -0.1991, 11.11, 0.03, None),  # creeping to it
    (0.5142, -1.0285, 11.11, 0.17, None),
    (0.8141, -1.23, 11.11, 0.4, None),
    (1.6045, -1.23, 11.11, 1.19, None),
    (2.5064, -1.23, 5.55, 2.7578, None),
    (4.315, -0.4422, 5.55, 9.84, None),
    (5.1375, -1.23, 11.11, 10.9152, None),
    (11.11, 0.0, 11.11, 99.52, 0.6),  # short first intervals of the absolute-time grid
    (11.092, -0.043, 11.11, 98.99, 0.9),
    (10.691, 0.948, 11.11, 99.06, 0.1),
    (7.78, -3.7, 11.11, 10.25, 0.4),  # a degenerate vertex: the test over every row met
]


def _env_mpc(**kwargs) -> WeightedMPC:
    mpc = WeightedMPC(**kwargs)
    mpc.set_actuator_limits(*ENV_BOUNDS)  # as bound to BusDecel-v0
    return mpc


def _objective(q, th: np.ndarray, z: np.ndarray) -> float:
    f = q.vectors(th)[0]
    return float(0.5 * z @ q.H @ z + f @ z)


def _plan_z(plan: Plan) -> np.ndarray:
    """z = (u, s, w) of a plan: accelerations a_1..a_{K-1}, their excesses, the overlaps."""
    return np.concatenate([plan.accel[1:-1], plan.comfort_slack, plan.collision_slack])


@pytest.mark.parametrize("state", SLOW_STATES)
def test_slow_closed_loop_states_are_exact_minimisers(state: tuple) -> None:
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("Clarabel not installed")
    v0, a0, vdes, obstacle, first = state
    mpc = _env_mpc()
    plan = mpc.plan(v0, a0, vdes, obstacle, first_interval=first)
    assert plan.status == "optimal"  # each certified for (11) (as before, measured)
    check_hard(plan)
    assert np.max(plan.accel[1:-1]) <= ENV_BOUNDS[0][1] + TOL
    q = mpc._grid(first).qp
    th = q.theta(v0, a0, vdes, plan.obstacle)
    status, zc = rescaled_clarabel(cp, q, th)
    assert status in ("optimal", "optimal_inaccurate")
    np.testing.assert_allclose(plan.accel[1:-1], zc[: q.n], atol=1e-8)
    # no feasible point does better (Clarabel's is feasible to ~1e-9)
    z = _plan_z(plan)
    assert _objective(q, th, z) <= _objective(q, th, zc) + 1e-6 * (1.0 + abs(_objective(q, th, zc)))
    # The same state again, warm-started from its own working set: the same plan.
    again = mpc.plan(v0, a0, vdes, obstacle, first_interval=first)
    assert again.status == "optimal"
    np.testing.assert_allclose(again.accel, plan.accel, atol=1e-12)


def test_infeasible_hard_set_is_detected_and_falls_back() -> None:
    # 0.1 m/s while braking at 3 m/s^2: DAQP proves the hard set empty (warm, then cold) and
    # the plan is the strict LexMPC's least-violating one.
    mpc = WeightedMPC()
    mpc.plan(2.0, -0.5, 11.11, 30.0)
    grid = mpc._grid(None)
    grid.qp.fill(grid.qp.theta(0.1, -3.0, 11.11, np.full(grid.qp.K, 30.0)), grid.solver.data)
    assert grid.solver.solve()[2] == INFEASIBLE
    plan = mpc.plan(0.1, -3.0, 11.11, 30.0)
    assert plan.status == "infeasible" and mpc.stats["fallback"] == 1
    ref = LexMPC("strict").plan(0.1, -3.0, 11.11, 30.0)
    np.testing.assert_allclose(plan.accel, ref.accel, atol=1e-9)


def test_fallback_plans_within_the_actuator_limits() -> None:
    # The fallback is set up with the controller's actuator limits (also when they change).
    mpc = WeightedMPC()
    mpc.plan(0.1, -3.0, 11.11, 30.0)
    assert mpc._fallback.actuator_limits == (None, None)
    mpc.set_actuator_limits(*ENV_BOUNDS)
    plan = mpc.plan(0.09, -1.2, 11.11, 63.0, first_interval=0.9)  # needs > 10 m/s^3
    assert plan.status == "infeasible"
    assert mpc._fallback.actuator_limits == ENV_BOUNDS


def test_obstacle_at_zero_distance() -> None:
    mpc = _env_mpc()
    rest = mpc.plan(0.0, 0.0, 11.11, 0.0)  # at rest on the stop line: stays
    assert rest.status == "optimal"
    np.testing.assert_allclose(rest.accel, 0.0, atol=1e-12)
    np.testing.assert_allclose(rest.position, 0.0, atol=1e-12)
    moving = mpc.plan(3.0, 0.0, 11.11, 0.0)  # moving: the overlap w is minimised, |a| <= a_max
    assert moving.status == "optimal" and not moving.collision_free
    check_hard(moving)
    assert moving.accel[1] < -P.comfort_accel - 2.0  # braking hard at once


@settings(max_examples=25, deadline=None)
@given(
    v0=st.floats(0.0, 2.0),
    a0=st.floats(-1.3, 0.2),
    gap=st.floats(0.0, 3.0),
    first=st.one_of(st.none(), st.sampled_from([0.1, 0.3, 0.5, 0.9])),
)
def test_near_stop_states_match_clarabel(v0: float, a0: float, gap: float,
                                         first: float | None) -> None:
    # The family of the slow states: slow, decelerating, a stop line within a few metres.
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("Clarabel not installed")
    mpc = _env_mpc()
    plan = mpc.plan(v0, a0, 11.11, gap, first_interval=first)
    q = mpc._grid(first).qp
    th = q.theta(v0, a0, 11.11, plan.obstacle)
    status, zc = rescaled_clarabel(cp, q, th)
    if status not in ("optimal", "optimal_inaccurate"):
        assert status == "infeasible" and plan.status == "infeasible"
        return
    assert plan.status in ("optimal", "inaccurate")
    check_hard(plan)
    np.testing.assert_allclose(plan.accel[1:-1], zc[: q.n], atol=1e-6)
    if plan.status == "optimal":  # certified: also the minimiser at 100x the penalty
        big = _env_mpc(settings=WeightedSettings(penalty=1e7))
        np.testing.assert_allclose(
            big.plan(v0, a0, 11.11, gap, first_interval=first).accel, plan.accel, atol=1e-6)


def test_uncertified_plans_differ_at_the_papers_penalty() -> None:
    # 2 m from a stop line at 2 m/s, first interval 0.5 s: the rescaled QP's minimiser
    # (alpha' = 1e5) is not (11)'s (~0.3 m/s^2 apart, Clarabel on (11) agrees); the certificate
    # sees it, while at alpha' = 1e7 the plan is certified.
    for a0 in (-0.5, 0.0, 0.5):
        plan = WeightedMPC().plan(2.0, a0, 11.11, stop_line=2.0, first_interval=0.5)
        big = WeightedMPC(settings=WeightedSettings(penalty=1e7)).plan(
            2.0, a0, 11.11, stop_line=2.0, first_interval=0.5)
        assert plan.status == "inaccurate" and big.status == "optimal"
        assert np.max(np.abs(plan.accel - big.accel)) > 0.1
        check_hard(plan)
