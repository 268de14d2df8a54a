"""WeightedMPC: the paper's weighted QP (11) on proxsuite (Sec. V, Fig. 6)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from weighted_cases import rescaled_clarabel

from lexbus.bus_env.params import BusParams
from lexbus.controllers import LexMPC, Plan, WeightedMPC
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
    # No region cache: every plan is proxsuite's (a region hit calls no solver at all).
    mpc = WeightedMPC(settings=WeightedSettings(max_regions=0))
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
# red-light suites): proxsuite needed 10^3-10^4 iterations there (0.1-1.5 s), and the exact
# polishing by the active-set method (controllers.weighted_polish) now finishes them. The plans
# must be the minimisers of the QP itself: checked against Clarabel on the same rescaled QP.

ENV_BOUNDS = ((-6.5, 1.5), 10.0)  # accel bounds (m/s^2) and jerk bound (m/s^3) of the env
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
    (7.78, -3.7, 11.11, 10.25, 0.4),
]


def _env_mpc() -> WeightedMPC:
    mpc = WeightedMPC()
    mpc._accel_bounds, mpc._max_jerk = ENV_BOUNDS  # as bound to BusDecel-v0
    return mpc


def _objective(q, th: np.ndarray, z: np.ndarray) -> float:
    g = q.vectors(th)[0]
    return float(0.5 * z @ q.H @ z + g @ z)


def _plan_z(q, plan: Plan) -> np.ndarray:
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
    # "inaccurate": the plan is the rescaled QP's minimiser but not certified for (11)'s
    # alpha (at (7.78, -3.7) the speed terms' trade-off exceeds the exact-penalty margin).
    # The stop-line states are certified.
    assert plan.status == "optimal" if obstacle < 20.0 and a0 > -3.0 else plan.status in (
        "optimal", "inaccurate")
    check_hard(plan)
    assert np.max(plan.accel[1:-1]) <= ENV_BOUNDS[0][1] + TOL
    q = mpc._qp(first)
    th = q.theta(v0, a0, vdes, plan.obstacle)
    status, zc = rescaled_clarabel(cp, q, th)
    assert status in ("optimal", "optimal_inaccurate")
    np.testing.assert_allclose(plan.accel[1:-1], zc[: q.n], atol=1e-6)
    # no feasible point does better (Clarabel's is feasible to ~1e-9)
    z = _plan_z(q, plan)
    assert _objective(q, th, z) <= _objective(q, th, zc) + 1e-6 * (1.0 + abs(_objective(q, th, zc)))
    # The active set found is cached (its region is valid to 1e-7 at its own theta): the same
    # state again is a region hit, the same plan (the region's affine map reproduces the
    # active-set point to round-off, ~1e-9). proxsuite's iterates differ between processes in
    # the last bits (memory alignment; seen as -2.62993197278912 vs -2.6299319727891137 m/s^2
    # at (7.78, -3.7)), and the basis the polish ends with, hence whether the KKT map meets
    # its rows at theta within region_tol = 1e-9 (seen: -3.9e-10 or -1.4e-9 at (2.5064,
    # -1.23)), is decided on them: then the second call takes the polish again. Either way
    # it must give the same plan.
    regions = q.regions
    margins = [float((regions.W[r] @ th).min()) for r in range(regions.count)]
    assert margins and max(margins) >= -1e-7
    hits = mpc.stats["region"]
    again = mpc.plan(v0, a0, vdes, obstacle, first_interval=first)
    if max(margins) >= -mpc.settings.region_tol:  # a region that holds at theta is found
        assert mpc.stats["region"] == hits + 1
    np.testing.assert_allclose(again.accel, plan.accel, atol=1e-7)


def test_polish_from_any_guess_reaches_the_minimiser() -> None:
    # The elastic active-set polish needs no feasible start: from zeros, from a far point and
    # with wrong multiplier hints it ends at the plan of the full solve.
    rng = np.random.default_rng(7)
    for v0, a0, vdes, obstacle, first in SLOW_STATES[::3]:
        mpc = _env_mpc()
        plan = mpc.plan(v0, a0, vdes, obstacle, first_interval=first)
        q = mpc._qp(first)
        th = q.theta(v0, a0, vdes, plan.obstacle)
        g, b, l, u = q.vectors(th)
        for guess, dual in ((np.zeros(q.nz), np.zeros(q.m)),
                            (rng.normal(0.0, 3.0, q.nz), rng.normal(0.0, 1e5, q.m))):
            out = q.polisher.solve(guess, dual, g, b, l, u, max_iter=300)
            assert out is not None and not q.polisher.infeasible
            z, rows, upper = out
            np.testing.assert_allclose(z[: q.n], plan.accel[1:-1], atol=1e-7)
            assert q._feasible(z, b, l, u, tol=1e-9)
            assert len(rows) == len(upper) and all(0 <= i < q.m for i in rows)


def test_polish_detects_infeasible_hard_set() -> None:
    # 0.1 m/s while braking at 3 m/s^2: the elastic variable cannot reach 0.
    mpc = WeightedMPC()
    plan = mpc.plan(0.1, -3.0, 11.11, 30.0)
    assert plan.status == "infeasible"
    q = mpc._qp(None)
    th = q.theta(0.1, -3.0, 11.11, plan.obstacle)
    g, b, l, u = q.vectors(th)
    assert q.polisher.solve(np.zeros(q.nz), np.zeros(q.m), g, b, l, u, max_iter=300) is None
    assert q.polisher.infeasible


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
    q = mpc._qp(first)
    th = q.theta(v0, a0, 11.11, plan.obstacle)
    status, zc = rescaled_clarabel(cp, q, th)
    if status not in ("optimal", "optimal_inaccurate"):
        assert status == "infeasible" and plan.status == "infeasible"
        return
    assert plan.status in ("optimal", "inaccurate")
    check_hard(plan)
    np.testing.assert_allclose(plan.accel[1:-1], zc[: q.n], atol=1e-6)
    if plan.status == "optimal":  # certified: also the minimiser at 100x the penalty
        g, b, l, u = q.vectors(th)
        zp = _plan_z(q, plan)
        assert q.polisher.stays_optimal(zp, [], [], g + 99.0 * q.dg, b, l, u, 300, tol=1e-6)


def test_settings_of_the_polish() -> None:
    with pytest.raises(ValueError, match="polish_max_iter"):
        WeightedSettings(polish_max_iter=-1)
    with pytest.raises(ValueError, match="elastic"):
        WeightedSettings(elastic=0.0)
    with pytest.raises(ValueError, match="iteration bounds"):
        WeightedSettings(polish_max_iter=0)
