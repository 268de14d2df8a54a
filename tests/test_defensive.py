"""Defensive driving (Sec. VII): Fig. 8's regions, Fig. 9's statements in closed loop, and
pedestrians who do step in."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.bus_env.params import BusParams
from lexbus.bus_env.scenario import (
    PAPER_FIG9_PEDESTRIAN_1_DISTANCE,
    PAPER_FIG9_PEDESTRIAN_2_DISTANCE,
)
from lexbus.controllers.defensive import (
    DefensiveConfig,
    DefensiveMPC,
    PessimisticPlanner,
    step_in_region,
    stopping_distance_at,
    stopping_motion,
)
from lexbus.evaluation.figures_defensive import fig9_run
from lexbus.evaluation.shield_eval import PEDESTRIAN_CONFIG

P = BusParams()
V_NOM = 11.11


# ------------------------------------------------------------------ Fig. 8
def test_fastest_stop_reproduces_fig5() -> None:
    """Fig. 5: from 11.11 m/s, braking at a_max (reached after 1 s) passes 20 m at ~3.9 m/s."""
    t_ramp, t_stop, _, dist = stopping_motion(V_NOM, P)
    assert t_ramp == pytest.approx(1.0)
    assert 21.0 < dist < 23.0
    t = np.linspace(0, t_stop, 2001)
    x = stopping_distance_at(t, V_NOM, P)
    assert np.all(np.diff(x) >= -1e-12) and x[-1] == pytest.approx(dist)
    v_at_20 = np.interp(20.0, x, np.gradient(x, t))
    assert v_at_20 == pytest.approx(3.9, abs=0.15)


@pytest.mark.parametrize("t, d, region", [
    (0.5, 35.0, 1),   # far, early: only stopping works
    (3.0, 30.0, 2),   # far, late: both
    (1.9, 19.5, 3),   # passed at constant speed, a braking bus would hit
    (3.0, 10.0, 4),   # even the braking bus passes first
    (0.5, 15.0, 5),   # too close to stop, too early to pass
])
def test_regions_at_nominal_speed(t: float, d: float, region: int) -> None:
    assert step_in_region(t, d, V_NOM, P) == region


def test_region_v_shrinks_with_speed_and_vanishes_near_4_m_s_for_1_s() -> None:
    """Sec. VII: region V shrinks at lower speeds; for a 1 s step-in it disappears at ~4 m/s
    (the speed Fig. 9 slows down to)."""
    ts, ds = np.linspace(0, 4, 81), np.linspace(0, 40, 161)

    def area(v: float) -> int:
        return sum(step_in_region(t, d, v, P) == 5 for t in ts for d in ds)

    areas = [area(v) for v in (11.11, 8.0, 5.0)]
    assert areas[0] > areas[1] > areas[2]
    d_grid = np.linspace(0.0, 15.0, 301)
    at = {v: any(step_in_region(1.0, d, v, P) == 5 for d in d_grid) for v in (3.8, 4.3)}
    assert not at[3.8] and at[4.3]


def test_braking_bus_shrinks_the_stopping_distance() -> None:
    assert stopping_motion(8.0, P, accel=-3.7)[3] < stopping_motion(8.0, P)[3]


# ------------------------------------------------------------------ the pessimistic plan
def test_pessimistic_plan_respects_the_bound_only_after_the_step_in() -> None:
    planner = PessimisticPlanner(P, max_jerk=10.0)
    d, t_in = 30.0, 2.0
    plan = planner.plan(V_NOM, 0.0, V_NOM, lambda t: np.where(t >= t_in, d, np.inf))
    assert plan.status == "optimal"
    assert np.all(plan.position[1:][plan.times[1:] >= t_in] <= d + 1e-7)
    assert np.all(np.abs(plan.accel) <= P.safety_accel + 1e-7)
    assert np.min(plan.accel) < -P.comfort_accel  # uses a_max, not a_c
    keep = planner.plan(V_NOM, 0.0, V_NOM, lambda t: np.where(t >= t_in, 45.0, np.inf))
    assert keep.accel[1] == pytest.approx(0.0, abs=1e-7)  # far enough: keeps v_des for now
    far = planner.plan(V_NOM, 0.0, V_NOM, lambda t: np.where(t >= 0.5, 10.0, np.inf))
    assert far.status == "infeasible"  # region V: no way to stop within 10 m


# ------------------------------------------------------------------ Fig. 9 in closed loop
@pytest.fixture(scope="module")
def fig9() -> dict[str, np.ndarray]:
    return fig9_run(P)


def _passing_time(run: dict[str, np.ndarray], distance: float) -> float:
    return float(np.interp(distance, run["position"], run["time"]))


def test_fig9_first_pedestrian_passed_at_nominal_speed_after_4_s(fig9) -> None:
    t1 = _passing_time(fig9, PAPER_FIG9_PEDESTRIAN_1_DISTANCE)
    assert t1 == pytest.approx(4.0, abs=0.25)
    before = fig9["time"] <= t1
    assert np.min(fig9["speed"][before]) > 0.98 * V_NOM  # does not need to slow down (much)


def test_fig9_second_pedestrian_slows_to_4_passes_after_9_then_comfortable(fig9) -> None:
    t = fig9["time"]
    t2 = _passing_time(fig9, PAPER_FIG9_PEDESTRIAN_2_DISTANCE)
    window = (t > 5.0) & (t < 12.0)
    i_min = np.flatnonzero(window)[np.argmin(fig9["speed"][window])]
    assert fig9["speed"][i_min] == pytest.approx(4.0, abs=0.6)
    assert t2 == pytest.approx(9.0, abs=0.6)
    assert "pessimistic" in set(fig9["choice"][(t > 5.0) & (t < t2)])
    # re-acceleration after the slowest point: comfortable, back to 11.11 m/s and no overshoot
    after = t >= t[i_min]
    assert np.max(np.abs(fig9["accel"][after])) <= P.comfort_accel + 1e-6
    assert fig9["speed"][(t > 15.0) & (t < 20.0)] == pytest.approx(V_NOM, abs=0.05)
    assert np.max(fig9["speed"]) <= V_NOM + 0.05


def test_fig9_never_in_region_v(fig9) -> None:
    seen = fig9["region"][fig9["region"] > 0]
    assert seen.size > 50
    assert not np.any(seen == 5)
    assert np.any(seen == 1) and np.any((seen == 2) | (seen == 3) | (seen == 4))


# ------------------------------------------------------------------ interface
def test_predict_signature_batch_and_reset() -> None:
    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    ctrl = DefensiveMPC(env=env)
    obs, _ = env.reset(seed=0, options={"scenario": "paper-fig9"})
    a, state = ctrl.predict(obs)
    assert a.shape == (1,) and a.dtype == np.float32 and state is None
    b, _ = ctrl.predict(obs[None, :], episode_start=np.array([True]))
    assert b.shape == (1, 1)
    np.testing.assert_allclose(b[0], a, atol=1e-6)
    with pytest.raises(ValueError, match="policy"):
        DefensiveMPC(env=env, policy="reckless")
    with pytest.raises(ValueError, match="pass_margin"):
        DefensiveConfig(pass_margin=-1.0)
    with pytest.raises(ValueError, match="env"):
        DefensiveMPC().predict(obs)


@pytest.mark.parametrize("seed, goal", [(1, 150.0), (2, 100.0)])
def test_pedestrians_who_step_in_are_not_hit(seed: int, goal: float) -> None:
    """Episodes where the plain LexMPC hits a pedestrian who steps in before ``goal`` m (seeds
    found so)."""
    env = gym.make("lexbus:BusDecel-v0", config=PEDESTRIAN_CONFIG)
    ctrl = DefensiveMPC(env=env)
    obs, _ = env.reset(seed=seed)
    assert any(p.steps_in for p in env.unwrapped.scenario.pedestrians)
    done = False
    info: dict = {}
    while not done:
        action, _ = ctrl.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc or info["position"] >= goal
    assert not info["collision"]
    assert info["position"] >= goal


def test_pedestrian_hidden_behind_the_next_one_is_not_hit() -> None:
    """Seed 9: a second pedestrian, already walking while the first is passed, became "next"
    in region V when only the next pedestrian was observed (and was hit); with the second one
    observed (``pedestrian2_*``) the bus keeps an option for both."""
    env = gym.make("lexbus:BusDecel-v0", config=PEDESTRIAN_CONFIG)
    ctrl = DefensiveMPC(env=env)
    obs, _ = env.reset(seed=9)
    view = env.unwrapped.observation_view
    goal = env.unwrapped.scenario.route_length - 40.0
    saw_two = False
    done = False
    info: dict = {}
    while not done:
        saw_two = saw_two or view.decode(obs)["pedestrian2_present"] > 0.5
        action, _ = ctrl.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc or info["position"] >= goal
    assert saw_two
    assert not info["collision"]
