"""WeightedMPC: the paper's weighted QP (11) on proxsuite (Sec. V, Fig. 6)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_env.params import BusParams
from controllers import LexMPC, Plan, WeightedMPC
from controllers.motion import AffineMotion, interval_grid
from controllers.weighted import WeightedSettings

REFERENCE = Path("/work/shared/reference/paper_plans.json")
P = BusParams()
TOL = 1e-5  # hard constraints (m/s, m/s^2)


def reference_case(case_id: str) -> dict:
    if not REFERENCE.exists():
        pytest.skip("reference plans not available")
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


def test_fig6_matches_reference(mpc: WeightedMPC) -> None:
    case = reference_case("fig6")
    inp = case["inputs"]
    assert inp["problem"] == "11"
    for _ in range(2):  # cold solve, then the cached active set
        plan = mpc.plan(inp["v0"], inp["a0"], inp["vdes"], inp["x_obs"])
        assert plan.status == "optimal" and plan.policy == "weighted"
        np.testing.assert_allclose(plan.accel[1:], case["a"], atol=1e-3)
        np.testing.assert_allclose(plan.speed[1:], case["v"], atol=1e-3)
        np.testing.assert_allclose(plan.position[1:], case["x"], atol=1e-3)
    assert mpc.stats["region"] >= 1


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
    q = mpc._qp(None)

    class Broken:
        def __init__(self, qp):
            self._qp = qp

        def __getattr__(self, name):
            return getattr(self._qp, name)

        @property
        def results(self):
            class Info:
                pri_res = np.nan

            class R:
                x = np.full(q.nz, np.nan)
                y = np.zeros(1)
                z = np.zeros(q.m)
                info = Info()

            return R()

    monkeypatch.setattr(q, "qp", Broken(q.qp))
    plan = mpc.plan(11.11, 0.0, 11.11, 30.0)
    assert plan.status == "fallback" and plan.policy == "weighted"
    assert np.all(np.isfinite(plan.accel))
    check_hard(plan)
    assert plan.collision_free  # the strict LexMPC (10) still avoids the obstacle


def test_bad_input() -> None:
    mpc = WeightedMPC()
    with pytest.raises(ValueError, match="speed"):
        mpc.plan(float("nan"), 0.0, 11.11)
    with pytest.raises(ValueError, match="obstacle"):
        mpc.plan(5.0, 0.0, 11.11, float("inf"))
    with pytest.raises(ValueError, match="penalty"):
        WeightedSettings(penalty=-1.0)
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

    import bus_env  # noqa: F401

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
