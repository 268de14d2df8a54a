"""The non-MPC baselines: highway-env's IDM with bus parameters and the TTC emergency brake."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.baselines import (
    IDMParameters,
    IDMPolicy,
    RandomPolicy,
    TTCBrakePolicy,
    TTCParameters,
)

QUIET = {"passengers": None}


def _env(**config):
    return gym.make("lexbus:BusDecel-v0", config={**QUIET, **config})


def _drive(env, policy, scenario: str | None = None, seed: int = 0):
    obs, info = env.reset(seed=seed, options={"scenario": scenario} if scenario else None)
    infos = [info]
    done = False
    while not done:
        action, _ = policy.predict(obs)
        assert env.action_space.contains(action)
        obs, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        done = terminated or truncated
    return infos


def _obs(env, **values) -> np.ndarray:
    view = env.unwrapped.observation_view
    base = dict.fromkeys(view.fields, 0.0)
    base.update({"desired_speed": 11.11, "obstacle_distance": 100.0, "stop_distance": 100.0})
    base.update(values)
    return view.encode(base)


def test_idm_is_highway_envs_law_on_the_gap() -> None:
    env = _env()
    idm = IDMPolicy(env)
    p = IDMParameters()
    v, v0, gap, v_front = 8.0, 11.11, 25.0, 3.0
    obs = _obs(env, speed=v, obstacle_present=1.0, obstacle_is_vehicle=1.0,
               obstacle_distance=gap, obstacle_speed=v_front)
    view = env.unwrapped.observation_view
    got = idm.desired_accel(lambda name: view.get(obs, name))
    s_star = p.jam_distance + v * p.time_headway + v * (v - v_front) / (
        2 * np.sqrt(p.max_accel * p.comfort_decel))
    want = p.max_accel * (1 - (v / v0) ** p.delta - (s_star / gap) ** 2)
    assert got == pytest.approx(want, rel=1e-5)
    free = idm.desired_accel(lambda name: view.get(_obs(env, speed=v), name))
    assert free == pytest.approx(p.max_accel * (1 - (v / v0) ** p.delta), rel=1e-5)


def test_idm_stops_at_the_red_light_of_fig3_without_running_it() -> None:
    env = _env()
    infos = _drive(env, IDMPolicy(env), "paper-fig3")
    assert not any(i.get("red_light_violation") for i in infos[1:])
    assert not any(i.get("collision") for i in infos[1:])
    assert 35.0 - 3.0 < infos[-1]["position"] <= 35.0


def test_ttc_brake_brakes_hard_when_time_to_collision_is_short() -> None:
    env = _env()
    ttc = TTCBrakePolicy(env)
    view = env.unwrapped.observation_view

    def accel(**values: float) -> float:
        obs = _obs(env, **values)
        return ttc.desired_accel(lambda name: view.get(obs, name))

    c = TTCParameters()
    assert accel(speed=10.0, obstacle_present=1.0, obstacle_distance=10.0) == \
        pytest.approx(-env.unwrapped.limits.max_brake_decel)       # TTC 1 s
    assert accel(speed=10.0, obstacle_present=1.0, obstacle_distance=25.0) == \
        pytest.approx(-c.warning_decel)                             # TTC 2.5 s
    assert accel(speed=10.0, obstacle_present=1.0, obstacle_distance=80.0) > -1.3   # 8 s
    # a lead vehicle going as fast as the bus is no threat
    assert accel(speed=10.0, obstacle_present=1.0, obstacle_is_vehicle=1.0,
                 obstacle_distance=15.0, obstacle_speed=10.0) > -1.3


def test_ttc_brake_holds_in_front_of_an_obstacle_instead_of_creeping_into_it() -> None:
    env = _env()
    infos = _drive(env, TTCBrakePolicy(env), "paper-fig4")
    assert not any(i.get("collision") for i in infos[1:])


@settings(max_examples=60, deadline=None)
@given(speed=st.floats(0.0, 13.0), accel=st.floats(-6.0, 1.5),
       dist=st.floats(0.0, 100.0), stop=st.floats(-1.0, 100.0),
       present=st.booleans(), vehicle=st.booleans(), stop_present=st.booleans())
def test_baseline_actions_are_finite_and_in_the_action_space(
        speed, accel, dist, stop, present, vehicle, stop_present) -> None:
    env = _ENV
    obs = _obs(env, speed=speed, accel=accel, obstacle_present=float(present),
               obstacle_is_vehicle=float(vehicle), obstacle_distance=dist,
               obstacle_speed=speed / 2, stop_present=float(stop_present), stop_distance=stop)
    for policy in (_IDM, _TTC):
        action, _ = policy.predict(obs)
        assert action.shape == (1,) and np.all(np.isfinite(action))
        assert env.action_space.contains(action)
    batch, _ = _IDM.predict(np.stack([obs, obs]))
    assert batch.shape == (2, 1)


_ENV = _env()
_IDM = IDMPolicy(_ENV)
_TTC = TTCBrakePolicy(_ENV)


def test_random_policy_is_reproducible_per_episode_seed() -> None:
    a, b = RandomPolicy(), RandomPolicy()
    obs = np.zeros(28, dtype=np.float32)
    a.reset(seed=3)
    b.reset(seed=3)
    xs = [a.predict(obs)[0] for _ in range(5)]
    ys = [b.predict(obs)[0] for _ in range(5)]
    np.testing.assert_array_equal(xs, ys)
    assert all(-1 <= x[0] <= 1 for x in xs)


def test_bad_parameters_and_missing_env_are_errors() -> None:
    with pytest.raises(ValueError, match="comfort_decel"):
        IDMParameters(comfort_decel=0.0)
    with pytest.raises(ValueError, match="emergency_ttc"):
        TTCParameters(emergency_ttc=5.0, warning_ttc=3.0)
    with pytest.raises(ValueError, match="env"):
        IDMPolicy(None)
