"""Speed levels of LexMPC: the paper's boundary levels (3) ring in closed loop once v_des is
reached with a != 0; the settling levels (v_k + T a_k / 2) settle without ringing and give the
paper's plans on the paper's scenarios."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.mpc import LexMPC

CRUISE = {"initial_speed_ratio": [0.8, 0.8], "obstacles": {"rate": 0.0},
          "lead_vehicles": {"probability": 0.0}, "lights": {"per_km": 0.0},
          "pedestrians": {"per_km": 0.0}, "bus_stops": {"per_km": 0.0}, "passengers": None,
          "route_length": 2000.0, "time_limit": 12.0}


def _cruise(speed_levels: str) -> np.ndarray:
    env = gym.make("lexbus:BusDecel-v0", config=CRUISE)
    mpc = LexMPC("strict", env=env, speed_levels=speed_levels)
    obs, info = env.reset(seed=0)
    rows = []
    done = False
    while not done:
        action, _ = mpc.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        rows.append((info["time"], info["speed"], info["accel"]))
        done = terminated or truncated
    return np.array(rows)


def test_paper_levels_ring_after_reaching_the_desired_speed() -> None:
    run = _cruise("boundary")
    late = run[run[:, 0] > 5.0]
    # the acceleration keeps alternating at grid points, the speed never settles on v_des
    assert np.max(np.abs(late[:, 2])) > 0.5
    assert np.ptp(late[:, 1]) > 0.2


def test_settling_levels_reach_the_desired_speed_without_ringing() -> None:
    run = _cruise("settling")
    late = run[run[:, 0] > 4.0]
    assert np.all(np.abs(late[:, 1] - 11.11) < 1e-3)
    assert np.all(np.abs(late[:, 2]) < 1e-3)
    assert np.max(run[:, 1]) <= 11.11 + 1e-6          # no overshoot above v_max


@pytest.mark.parametrize("policy, speed, obstacle", [
    ("strict", 11.11, None), ("comfort", 5.55, 35.0), ("at_all_cost", 11.11, 30.0),
    ("strict", 11.11, 20.0), ("strict", 11.11, 30.0)])
def test_settling_levels_give_the_papers_plans_on_its_scenarios(policy, speed, obstacle) -> None:
    a = LexMPC(policy).plan(speed, 0.0, 11.11, obstacle).accel
    b = LexMPC(policy, speed_levels="settling").plan(speed, 0.0, 11.11, obstacle).accel
    np.testing.assert_allclose(a, b, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(v0=st.floats(0.0, 11.11), a0=st.floats(-1.2, 1.2), obstacle=st.one_of(
    st.none(), st.floats(15.0, 100.0)))
def test_settling_plans_are_feasible_and_no_less_safe(v0, a0, obstacle) -> None:
    paper = LexMPC("strict").plan(v0, a0, 11.11, obstacle)
    settle = LexMPC("strict", speed_levels="settling").plan(v0, a0, 11.11, obstacle)
    assert settle.status == paper.status
    # the safety and comfort levels come first: their optima are the same
    assert np.sum(settle.collision_slack ** 2) == pytest.approx(
        np.sum(paper.collision_slack ** 2), abs=1e-9)
    assert np.sum(settle.comfort_slack ** 2) == pytest.approx(
        np.sum(paper.comfort_slack ** 2), abs=1e-8)
    assert np.all(settle.mid_speed <= 11.11 + 1e-6) and settle.speed[-1] == pytest.approx(0.0,
                                                                                          abs=1e-6)


def test_unknown_speed_levels_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="speed_levels"):
        LexMPC("strict", speed_levels="smooth")
