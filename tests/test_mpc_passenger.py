"""LexMPC's passenger levels (ours, not the paper's): ``passenger_accel`` and ``comfort_jerk``.

controllers/mpc.py, "Beyond the paper: passenger levels": level ``passenger`` (braking beyond
a_p) right below ``collision``, level ``cjerk`` (each interval's jerk beyond j_c) right below
``comfort``. Checked here: where they sit, what they achieve when feasible, that they never
touch the collision level (lexicographic priority), that both backends solve them alike, that
None leaves the paper's plans alone, and that bad values are refused.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401  (registers the envs)
from lexbus.bus_env.params import BusParams
from lexbus.controllers.lexqp import LexSettings
from lexbus.controllers.mpc import PASSENGER_LEVELS, LexMPC
from lexbus.evaluation.check_daqp import lex_worse
from lexbus.evaluation.registry import controller_names, get_controller

P = BusParams()
A_P, J_C = 1.8, 1.0
V = 11.11
OPTIONS = {"passenger_accel": A_P, "comfort_jerk": J_C}


@pytest.fixture(scope="module")
def plain() -> dict[str, LexMPC]:
    return {p: LexMPC(p) for p in ("strict", "at_all_cost", "comfort")}


@pytest.fixture(scope="module")
def passenger() -> dict[str, LexMPC]:
    return {p: LexMPC(p, **OPTIONS) for p in ("strict", "at_all_cost", "comfort", "by_kind")}


def _interval_jerk(plan) -> np.ndarray:
    return np.abs(np.diff(plan.accel)) / np.diff(plan.times)


# ------------------------------------------------------------------ where the levels sit
def test_levels_sit_where_the_module_docstring_says(passenger) -> None:
    speed = [f"v{k}" for k in range(1, P.N + 1)]
    names = {p: list(passenger[p].plan(V, 0.0, V, 40.0).levels) for p in passenger}
    assert names["strict"] == ["collision", "passenger", "comfort", "cjerk", *speed]
    assert names["at_all_cost"] == ["passenger", "comfort", "cjerk", *speed]
    assert names["comfort"] == ["cjerk", *speed]  # no passenger level: |a| <= a_c is hard
    assert names["by_kind"] == names["strict"]
    person = passenger["by_kind"].plan(V, 0.0, V, 40.0, obstacle_is_person=True)
    assert list(person.levels) == names["at_all_cost"]
    only_jerk = LexMPC("strict", comfort_jerk=J_C).plan(V, 0.0, V, 40.0)
    assert list(only_jerk.levels) == ["collision", "comfort", "cjerk", *speed]


def test_options_none_are_the_paper_plans_bit_for_bit(plain) -> None:
    """The defaults add no level: the plans of the paper's hierarchies, identical."""
    explicit = LexMPC("strict", passenger_accel=None, comfort_jerk=None)
    for args in ((V, 0.0, V, 30.0), (V, 0.0, V, 20.0), (5.0, -1.0, V, None)):
        a, b = plain["strict"].plan(*args), explicit.plan(*args)
        np.testing.assert_array_equal(a.accel, b.accel)
        assert a.levels == b.levels


# ------------------------------------------------------------------ what they achieve
@pytest.mark.parametrize("obstacle", [80.0, 40.0])
def test_passenger_plan_never_brakes_beyond_a_p_when_a_stop_within_it_exists(
        plain, passenger, obstacle) -> None:
    """At 40 m the plain (10) brakes at 2.02 m/s^2 (only its excess over a_c counts); a stop
    within a_p = 1.8 m/s^2 exists (11.11^2 / 3.6 = 34.3 m plus the ramp), so the passenger
    level keeps every a_k >= -a_p, still without collision."""
    base = plain["strict"].plan(V, 0.0, V, obstacle)
    plan = passenger["strict"].plan(V, 0.0, V, obstacle)
    assert plan.status == "optimal" and plan.collision_free
    assert plan.levels["passenger"] <= 1e-12
    assert np.all(plan.accel >= -A_P - 1e-6)
    assert plan.levels["collision"] == pytest.approx(base.levels["collision"], abs=1e-9)
    if obstacle == 40.0:
        assert np.min(base.accel) < -A_P - 0.1  # the plain plan's profile differs
        # ... and pays for it below: more time above a_c is the comfort level's to trade
        assert plan.levels["comfort"] >= base.levels["comfort"] - 1e-9


@pytest.mark.parametrize("stop_line", [70.0, 90.0])
def test_comfort_jerk_plan_keeps_every_interval_jerk_within_j_c_when_feasible(
        plain, passenger, stop_line) -> None:
    """A comfortable stop at a red light: every interval's jerk within j_c = 1 m/s^3 (at 90 m
    the plain plan ramps from -0.04 to -1.23 m/s^2 in one second: 1.19 m/s^3)."""
    base = plain["strict"].plan(V, 0.0, V, stop_line=stop_line)
    plan = passenger["strict"].plan(V, 0.0, V, stop_line=stop_line)
    assert plan.status == "optimal" and plan.collision_free
    assert plan.levels["cjerk"] <= 1e-12  # feasible: the level is met
    assert np.all(_interval_jerk(plan) <= J_C + 1e-6)
    assert plan.levels["comfort"] == pytest.approx(base.levels["comfort"], abs=1e-9)
    assert np.all(np.abs(plan.accel) <= P.comfort_accel + 1e-6)
    if stop_line == 90.0:
        assert np.max(_interval_jerk(base)) > J_C + 0.1


def test_comfort_policy_gets_the_jerk_level_too(plain, passenger) -> None:
    base = plain["comfort"].plan(V, 0.0, V)  # Fig. 2: -0.04 to -1.23 in one interval
    plan = passenger["comfort"].plan(V, 0.0, V)
    assert np.max(_interval_jerk(base)) > J_C + 0.1
    assert plan.levels["cjerk"] <= 1e-12
    assert np.all(_interval_jerk(plan) <= J_C + 1e-6)
    assert np.all(np.abs(plan.accel) <= P.comfort_accel + 1e-8)  # still hard


@pytest.mark.parametrize("obstacle", [25.0, 15.0])
def test_emergency_keeps_the_collision_level_of_the_plain_policy(
        plain, passenger, obstacle) -> None:
    """Lexicographic priority: at 25 m from 11.11 m/s (needs ~3.7 m/s^2) the passenger plan
    still stops before the obstacle, braking beyond a_p as it must; at 15 m the collision is
    unavoidable and its least violation is the plain plan's."""
    base = plain["strict"].plan(V, 0.0, V, obstacle)
    plan = passenger["strict"].plan(V, 0.0, V, obstacle)
    assert plan.levels["collision"] == pytest.approx(base.levels["collision"], abs=1e-9,
                                                     rel=1e-9)
    assert plan.collision_free == base.collision_free == (obstacle == 25.0)
    assert plan.levels["passenger"] > 0.1  # the soft levels give way
    assert plan.levels["cjerk"] > 0.1
    assert np.all(np.abs(plan.accel) <= P.safety_accel + 1e-8)


def _collision_value(plan) -> float:
    return plan.levels["collision"]


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(v0=st.floats(0.0, V), a0=st.floats(-3.0, 1.5),
       obstacle=st.one_of(st.none(), st.floats(0.0, 100.0)),
       first=st.sampled_from([None, 0.3]))
def test_passenger_levels_never_cost_collision_value(plain, passenger, v0, a0, obstacle,
                                                     first) -> None:
    """Same hard constraints, soft levels below the collision level: the collision value is
    never worse than the plain strict plan's; the status (hard feasibility) is the same."""
    base = plain["strict"].plan(v0, a0, V, obstacle, first_interval=first)
    plan = passenger["strict"].plan(v0, a0, V, obstacle, first_interval=first)
    ref = _collision_value(base)
    assert _collision_value(plan) <= ref + 1e-7 * (1.0 + ref)
    assert plan.status == base.status
    assert np.all(np.isfinite(plan.accel))
    if plan.status == "optimal":
        assert np.all(np.abs(plan.accel) <= P.safety_accel + 1e-7)
        assert np.all(plan.mid_speed >= -1e-7) and abs(plan.speed[-1]) <= 1e-7


# ------------------------------------------------------------------ backends agree
@pytest.fixture(scope="module")
def backends() -> dict[str, dict[str, LexMPC]]:
    kinds = {"exact": LexSettings(backend="active_set"), "daqp": LexSettings(backend="daqp")}
    return {k: {p: LexMPC(p, settings=s, speed_levels="settling", **OPTIONS)
                for p in ("strict", "at_all_cost", "comfort")} for k, s in kinds.items()}


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(policy=st.sampled_from(["strict", "at_all_cost", "comfort"]),
       v0=st.floats(0.0, V), a0=st.floats(-3.0, 1.5),
       obstacle=st.one_of(st.none(), st.just(0.0), st.floats(0.0, 100.0)),
       first=st.sampled_from([None, 0.3, 0.7]))
def test_daqp_backend_agrees_with_the_exact_path_on_the_passenger_levels(
        backends, policy, v0, a0, obstacle, first) -> None:
    """The passenger level's infinite upper bound and the jerk level's rows: DAQP's certified
    plan (or its exact fallback) has the exact path's level values and accelerations."""
    exact = backends["exact"][policy].plan(v0, a0, V, obstacle, first_interval=first)
    fast = backends["daqp"][policy].plan(v0, a0, V, obstacle, first_interval=first)
    assert fast.status == exact.status
    assert list(fast.levels) == list(exact.levels)
    assert not lex_worse(list(fast.levels.values()), list(exact.levels.values()))
    assert not lex_worse(list(exact.levels.values()), list(fast.levels.values()))
    assert np.max(np.abs(fast.accel - exact.accel)) <= 1e-4


def test_daqp_certifies_the_passenger_hierarchy_on_plain_states(backends) -> None:
    """Not every solve falls back: the certificate covers the new levels."""
    mpc = LexMPC("strict", settings=LexSettings(backend="daqp"), **OPTIONS)
    for obstacle in (None, 80.0, 40.0, 25.0):
        mpc.plan(V, 0.0, V, obstacle)
    stats = [f.solver.stats for f in mpc._formulations.values()]
    assert sum(s.certified + s.fallback for s in stats) == 4
    assert sum(s.certified for s in stats) >= 2


# ------------------------------------------------------------------ API
@pytest.mark.parametrize("name", ["passenger_accel", "comfort_jerk"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf, -math.inf, "1.8", True,
                                   (1.0, 2.0), [1.0]])
def test_bad_option_values_raise_naming_them(name, value) -> None:
    with pytest.raises(ValueError, match=name):
        LexMPC("strict", **{name: value})


def test_option_values_are_stored_as_floats() -> None:
    mpc = LexMPC("strict", passenger_accel=2, comfort_jerk=np.float32(0.5))
    assert mpc.passenger_accel == 2.0 and isinstance(mpc.passenger_accel, float)
    assert mpc.comfort_jerk == 0.5 and isinstance(mpc.comfort_jerk, float)
    with pytest.raises(TypeError):
        LexMPC("strict", jerk_first=True)  # the experimental option is gone


def test_changed_options_do_not_reuse_a_cached_formulation() -> None:
    mpc = LexMPC("strict", **OPTIONS)
    assert "passenger" in mpc.plan(V, 0.0, V, 40.0).levels
    mpc.passenger_accel = mpc.comfort_jerk = None
    again = mpc.plan(V, 0.0, V, 40.0)
    assert "passenger" not in again.levels
    # a fresh plain planner: the same (empty) solver history, so the same plan bit for bit
    np.testing.assert_array_equal(again.accel, LexMPC("strict").plan(V, 0.0, V, 40.0).accel)


# ------------------------------------------------------------------ benchmark row
def test_registry_row_builds_the_passenger_lexmpc_and_drives_fig4() -> None:
    names = controller_names()
    assert names.index("lexmpc-passenger") == names.index("lexmpc-strict-settling") + 1
    assert PASSENGER_LEVELS == OPTIONS
    env = gym.make("BusDecel-v0")
    try:
        run_env, ctrl = get_controller("lexmpc-passenger").build(env)
        assert run_env is env and isinstance(ctrl, LexMPC)
        assert (ctrl.policy, ctrl.speed_levels) == ("strict", "settling")
        assert (ctrl.passenger_accel, ctrl.comfort_jerk) == (A_P, J_C)
        obs, info = env.reset(seed=0, options={"scenario": "paper-fig4"})
        ctrl.reset()
        done, accel = False, []
        while not done and info["time"] < 8.0:
            action, _ = ctrl.predict(obs)
            obs, _, terminated, truncated, info = env.step(action)
            accel.append(info["accel"])
            assert not info["collision"]
            done = terminated or truncated
        assert np.min(accel) >= -P.safety_accel - 1e-6
    finally:
        env.close()
