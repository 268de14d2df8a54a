"""LexMPC against the paper's Figs. 2-5, the independent reference plans, and physics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from lexbus.bus_env.params import BusParams
from lexbus.controllers.lexqp import LexSettings
from lexbus.controllers.motion import AffineMotion, interval_grid
from lexbus.controllers.mpc import LeadVehicle, LexMPC, lead_vehicle_bound
from lexbus.evaluation.check_daqp import lex_worse

P = BusParams()
#: Reference plans of Figs. 2-6 solved independently of this project (copied from
#: shared/reference/paper_plans.json).
REFERENCE = Path(__file__).resolve().parent / "data" / "paper_plans.json"
POLICY_OF_PROBLEM = {"3": "comfort", "8": "at_all_cost", "10": "strict"}


def _reference_cases() -> list[dict]:
    return [c for c in json.loads(REFERENCE.read_text())["cases"]
            if c["inputs"]["problem"] in POLICY_OF_PROBLEM]


@pytest.fixture(scope="module")
def planners() -> dict[str, LexMPC]:
    return {p: LexMPC(p) for p in ("comfort", "at_all_cost", "strict", "by_kind")}


def _check_hard_constraints(plan, params: BusParams, accel_limit: float | None,
                            tol: float = 1e-7) -> None:
    """Constraints every plan satisfies: (5), (6), and the policy's hard bound on |a|."""
    assert np.all(np.isfinite(plan.accel))
    assert plan.accel[-1] == 0.0
    assert abs(plan.speed[-1]) <= tol
    assert np.all(plan.speed[1:-1] >= -tol) and np.all(plan.speed[1:-1] <= params.max_speed + tol)
    assert np.all(plan.mid_speed >= -tol) and np.all(plan.mid_speed <= params.max_speed + tol)
    if accel_limit is not None:
        assert np.all(np.abs(plan.accel[1:-1]) <= accel_limit + tol)


# ------------------------------------------------------------------ reference plans
@pytest.mark.parametrize("backend", ["default", "active_set"])
@pytest.mark.parametrize("case", _reference_cases(), ids=lambda c: c["id"])
def test_matches_independent_reference(case: dict, backend: str,
                                       planners: dict[str, LexMPC]) -> None:
    """Every acceleration within 1e-7 m/s^2 of the reference solver (issue asks for 1e-3), on
    the default backend and on the exact path alone (the default's fallback)."""
    inp = case["inputs"]
    policy = POLICY_OF_PROBLEM[inp["problem"]]
    mpc = planners[policy] if backend == "default" else \
        LexMPC(policy, settings=LexSettings(backend="active_set"))
    plan = mpc.plan(
        inp["v0"], inp["a0"], inp["vdes"], inp["x_obs"])
    assert plan.status == "optimal"
    np.testing.assert_allclose(plan.accel[1:], case["a"], atol=1e-7)
    np.testing.assert_allclose(plan.speed[1:], case["v"], atol=1e-6)
    np.testing.assert_allclose(plan.position[1:], case["x"], atol=1e-5)
    np.testing.assert_allclose(plan.mid_speed, case["v_mid"], atol=1e-6)
    ref_levels = [lv["value"] for lv in case["levels"]]
    mine = list(plan.levels.values())[: len(ref_levels)]
    np.testing.assert_allclose(mine, ref_levels, rtol=1e-6, atol=1e-8)


# ------------------------------------------------------------------ the paper's statements
def test_fig2_keeps_speed_then_comfortable_stop_at_horizon_end(planners) -> None:
    plan = planners["comfort"].plan(11.11, 0.0, 11.11)
    # keeps 11.11 m/s over the first interval (a_1 = 0), decelerates within a_c, stops at 12 s
    assert plan.accel[1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.abs(plan.accel) <= P.comfort_accel + 1e-8)
    np.testing.assert_allclose(plan.accel[3:11], -P.comfort_accel, atol=1e-8)
    assert plan.times[-1] == pytest.approx(12.0)
    assert plan.speed[-1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(plan.speed[:-1] > 0.5)  # not stopped before the end of the horizon
    assert plan.position[-1] == pytest.approx(77.57, abs=1e-6)


def test_fig3_stops_comfortably_right_in_front_of_obstacle(planners) -> None:
    plan = planners["comfort"].plan(5.55, 0.0, 5.55, 35.0)
    assert np.all(np.abs(plan.accel) <= P.comfort_accel + 1e-8)
    assert np.all(plan.position <= 35.0 + 1e-7)
    assert plan.position[-1] == pytest.approx(35.0, abs=1e-6)
    assert plan.speed[1] == pytest.approx(5.55)  # keeps the existing speed as long as possible


def test_fig4_exceeds_comfort_at_once_linearly_decreasing_and_avoids(planners) -> None:
    plan = planners["at_all_cost"].plan(11.11, 0.0, 11.11, 30.0)
    assert plan.comfort_slack[0] > 1.0  # beyond the comfort limit at once
    decel = -plan.accel[1:6]
    steps = np.diff(decel)
    np.testing.assert_allclose(steps, steps[0], atol=1e-6)  # linear in time
    assert steps[0] < 0  # decreasing
    assert plan.collision_free and np.all(plan.position <= 30.0 + 1e-7)
    assert plan.position[-1] == pytest.approx(30.0, abs=1e-6)


def test_fig5_holds_safety_limit_and_cannot_avoid(planners) -> None:
    plan = planners["strict"].plan(11.11, 0.0, 11.11, 20.0)
    np.testing.assert_allclose(plan.accel[1:4], -P.safety_accel, atol=1e-8)
    assert np.all(np.abs(plan.accel) <= P.safety_accel + 1e-8)
    assert not plan.collision_free and plan.collision_slack.max() > 2.0
    # passes 20 m at about 3.9 m/s (docs/design.md, "Worked values"): speed when crossing x = 20 m
    t = np.linspace(0, 4, 4001)
    x = np.array([_position_at(plan, ti) for ti in t])
    v = np.gradient(x, t)
    assert v[np.searchsorted(x, 20.0)] == pytest.approx(3.9, abs=0.1)


def _position_at(plan, t: float) -> float:
    k = min(int(np.searchsorted(plan.times, t, side="right")) - 1, len(plan.times) - 2)
    h = plan.times[k + 1] - plan.times[k]
    tau = t - plan.times[k]
    j = (plan.accel[k + 1] - plan.accel[k]) / h
    return (plan.position[k] + plan.speed[k] * tau + plan.accel[k] * tau**2 / 2
            + j * tau**3 / 6)


def test_strict_avoids_when_it_can_like_at_all_cost(planners) -> None:
    strict = planners["strict"].plan(11.11, 0.0, 11.11, 30.0)
    cost = planners["at_all_cost"].plan(11.11, 0.0, 11.11, 30.0)
    assert strict.collision_free
    np.testing.assert_allclose(strict.accel, cost.accel, atol=1e-7)


def test_by_kind_applies_at_all_cost_to_people_and_strict_to_objects(planners) -> None:
    person = planners["by_kind"].plan(11.11, 0.0, 11.11, 20.0, obstacle_is_person=True)
    thing = planners["by_kind"].plan(11.11, 0.0, 11.11, 20.0, obstacle_is_person=False)
    assert person.policy == "at_all_cost" and person.collision_free
    assert np.min(person.accel) < -P.safety_accel  # exceeds a_max to avoid a person
    assert thing.policy == "strict" and not thing.collision_free


# ------------------------------------------------------------------ other obstacles
def test_stop_line_is_an_obstacle_at_the_line(planners) -> None:
    a = planners["comfort"].plan(5.55, 0.0, 5.55, stop_line=35.0)
    b = planners["comfort"].plan(5.55, 0.0, 5.55, 35.0)
    np.testing.assert_allclose(a.accel, b.accel, atol=1e-9)


def test_lead_vehicle_worst_case_braking_cannot_surprise_the_plan() -> None:
    mpc = LexMPC("strict", lead_brake_decel=6.0, gap=2.0)
    lead = LeadVehicle(distance=25.0, speed=11.11)
    plan = mpc.plan(11.11, 0.0, 11.11, lead=lead)
    worst = lead_vehicle_bound(lead, plan.times[1:], 6.0, 2.0)
    assert np.all(plan.position[1:] <= worst + 1e-7)
    assert plan.collision_free
    # the worst-case lead stops at 25 + 11.11^2 / 12 m; the bus stops behind it with the gap
    assert plan.position[-1] <= 25.0 + 11.11**2 / 12.0 - 2.0 + 1e-7


# ------------------------------------------------------------------ never fails
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    v0=st.floats(0.0, 11.11),
    a0=st.floats(-3.7, 1.5),
    vdes=st.floats(0.0, 11.11),
    obstacle=st.one_of(st.none(), st.floats(-5.0, 120.0)),
    policy=st.sampled_from(["comfort", "at_all_cost", "strict"]),
    first=st.one_of(st.none(), st.floats(0.05, 1.0)),
)
@example(v0=0.0, a0=1e-6, vdes=0.0, obstacle=0.0, policy="comfort", first=None)
def test_plans_are_finite_and_respect_hard_constraints_when_feasible(
        v0, a0, vdes, obstacle, policy, first, planners) -> None:
    plan = planners[policy].plan(v0, a0, vdes, obstacle, first_interval=first)
    assert plan.status in ("optimal", "infeasible", "inaccurate")
    assert np.all(np.isfinite(plan.accel)) and np.all(np.isfinite(plan.position))
    if plan.status == "optimal":
        limit = {"comfort": P.comfort_accel, "strict": P.safety_accel, "at_all_cost": None}[policy]
        # "optimal" promises the hard constraints up to the planner's feasibility tolerance
        # (1e-6; e.g. comfort from v0=0, a0=1e-6, obstacle at 0 m plans v = -1.3e-7)
        _check_hard_constraints(plan, P, limit, planners[policy].feasibility_tolerance)
        if policy != "strict" and obstacle is not None:
            assert np.all(plan.position[1:] <= obstacle + 1e-6)
    # the plan's arrays are its motion: (15) integrated from the accelerations
    m = AffineMotion.build(np.diff(plan.times))
    u = plan.accel[1:-1]
    np.testing.assert_allclose(AffineMotion.evaluate(m.position, u, v0, a0), plan.position,
                               atol=1e-9)


def test_strict_with_an_unabsorbable_initial_deceleration_is_least_violating(planners) -> None:
    # a_0 = -6 from 0.3 m/s: no a_1 within a_max keeps v >= 0 at the mid-interval point
    plan = planners["strict"].plan(0.3, -6.0, 11.11, None)
    assert plan.status == "infeasible"
    assert np.all(np.isfinite(plan.accel))


def test_bad_inputs_raise_naming_them(planners) -> None:
    with pytest.raises(ValueError, match="speed"):
        planners["strict"].plan(math.nan, 0.0, 11.11)
    with pytest.raises(ValueError, match="obstacle"):
        planners["strict"].plan(11.0, 0.0, 11.11, math.inf)
    with pytest.raises(ValueError, match="policy"):
        LexMPC("reckless")
    with pytest.raises(ValueError, match="first interval"):
        planners["strict"].plan(11.0, 0.0, 11.11, first_interval=1.5)


def test_interval_grid_keeps_horizon_on_the_absolute_grid() -> None:
    assert np.allclose(interval_grid(1.0, 12), np.ones(12))
    g = interval_grid(1.0, 12, 0.3)
    assert g[0] == pytest.approx(0.3) and len(g) == 13 and g.sum() == pytest.approx(12.3)


# ------------------------------------------------------------------ DAQP backend vs exact path
@pytest.fixture(scope="module")
def exact_planners() -> dict[str, LexMPC]:
    from lexbus.controllers.lexqp import LexSettings

    return {p: LexMPC(p, settings=LexSettings(backend="active_set"))
            for p in ("comfort", "at_all_cost", "strict")}


@pytest.fixture(scope="module")
def daqp_planners() -> dict[str, LexMPC]:
    from lexbus.controllers.lexqp import LexSettings

    return {p: LexMPC(p, settings=LexSettings(backend="daqp"))
            for p in ("comfort", "at_all_cost", "strict")}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(policy=st.sampled_from(["comfort", "at_all_cost", "strict"]),
       v0=st.floats(0.0, 11.11), a0=st.floats(-3.0, 1.0),
       obstacle=st.one_of(st.none(), st.just(0.0), st.floats(0.0, 90.0)),
       first=st.sampled_from([None, 0.3, 0.7]))
def test_daqp_plan_never_lexicographically_worse_than_exact(
        daqp_planners, exact_planners, policy, v0, a0, obstacle, first) -> None:
    """Certified DAQP plans (or their exact fallback) match the exact in-house solver's
    level values lexicographically, feasible or not (obstacles at 0 m included)."""
    fast = daqp_planners[policy].plan(v0, a0, 11.11, obstacle, first_interval=first)
    exact = exact_planners[policy].plan(v0, a0, 11.11, obstacle, first_interval=first)
    assert fast.status == exact.status
    assert not lex_worse(list(fast.levels.values()), list(exact.levels.values()))
    assert np.max(np.abs(fast.accel - exact.accel)) <= 1e-4


def test_daqp_stats_count_every_plan() -> None:
    from lexbus.controllers.lexqp import LexSettings

    mpc = LexMPC("strict", settings=LexSettings(backend="daqp"))
    for obstacle in (None, 20.0, 40.0, 0.0):
        mpc.plan(11.11, 0.0, 11.11, obstacle)
    stats = [f.solver.stats for f in mpc._formulations.values()]
    assert sum(s.certified + s.fallback for s in stats) == 4
    assert sum(s.certified for s in stats) >= 3


def test_formulation_cache_is_bounded_on_random_first_intervals() -> None:
    """A long run over random first intervals keeps at most ``max_formulations`` grids."""
    mpc = LexMPC("by_kind")
    mpc.max_formulations = 8
    rng = np.random.default_rng(0)
    for i in range(300):
        mpc.plan(rng.uniform(0, 11.11), rng.uniform(-2, 0.5), 11.11, rng.uniform(5, 90),
                 obstacle_is_person=bool(i % 2), first_interval=float(rng.uniform(0.01, 1.0)))
        assert len(mpc._formulations) <= 8
    # the most recent grid is kept and reused
    key = next(reversed(mpc._formulations))
    before = mpc._formulations[key]
    mpc.plan(5.0, 0.0, 11.11, 30.0, obstacle_is_person=True, first_interval=key[2])
    assert mpc._formulations[key] is before


@pytest.mark.parametrize("case", _reference_cases(), ids=lambda c: c["id"])
def test_daqp_backend_matches_independent_reference(case: dict, daqp_planners) -> None:
    """The reference plans of Figs. 2-5 on the DAQP backend: certified (no fallback) and every
    acceleration within 1e-7 m/s^2 of the reference solver, as on the exact path."""
    inp = case["inputs"]
    mpc = daqp_planners[POLICY_OF_PROBLEM[inp["problem"]]]
    before = [(f.solver.stats.certified, f.solver.stats.fallback)
              for f in mpc._formulations.values()]
    plan = mpc.plan(inp["v0"], inp["a0"], inp["vdes"], inp["x_obs"])
    assert plan.status == "optimal"
    np.testing.assert_allclose(plan.accel[1:], case["a"], atol=1e-7)
    np.testing.assert_allclose(plan.speed[1:], case["v"], atol=1e-6)
    np.testing.assert_allclose(plan.position[1:], case["x"], atol=1e-5)
    ref_levels = [lv["value"] for lv in case["levels"]]
    np.testing.assert_allclose(list(plan.levels.values())[: len(ref_levels)], ref_levels,
                               rtol=1e-6, atol=1e-8)
    after = [(f.solver.stats.certified, f.solver.stats.fallback)
             for f in mpc._formulations.values()]
    certified = sum(a[0] for a in after) - sum(b[0] for b in before)
    assert certified == 1  # settled by the certificate, not by the exact fallback
