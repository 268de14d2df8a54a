"""Safe to compose, hard to break: copies and pickles of both envs step like the original, every
observation lies in the observation space, configs that would crash later are refused up front,
bad actions raise one clear error with the env untouched, ``spec.max_episode_steps`` never cuts
an episode short, and ``true_state()`` is the last step's state."""

from __future__ import annotations

import copy
import math
import pickle
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401  (registers the envs)

F32 = np.float32
ENVS = ("BusDecel-v0", "BusTraffic-v0")
# short and cheap, but with things happening (passengers, obstacles, lights, traffic)
SMALL = {"BusDecel-v0": {"route_length": 200.0, "time_limit": 20.0,
                         "passengers": {"count": 3}},
         "BusTraffic-v0": {"time_limit": 20.0, "passengers": {"count": 3}}}
SCENARIOS = {"BusDecel-v0": ("paper-fig4", None), "BusTraffic-v0": ("brake-cutin", None)}


def _make(env_id: str, **config: Any) -> Any:
    return gym.make(env_id, config={**SMALL[env_id], **config}).unwrapped


def _actions(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.2, 1.2, size=(n, 1)).astype(F32)


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Exactly equal nested results (NaN equal to NaN), arrays by value and dtype."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, path
        assert np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), path
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


def _run(env: Any, actions: np.ndarray, reset_seed: int) -> list[Any]:
    out: list[Any] = []
    for i, a in enumerate(actions):
        result = env.step(a)
        out.append(result)
        if result[2] or result[3]:
            out.append(env.reset(seed=reset_seed + i))
    return out


# ---------------------------------------------------------------------------- 1. copies
@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
@pytest.mark.parametrize("env_id", ENVS)
def test_a_copy_steps_like_the_original(env_id: str, how: str) -> None:
    for scenario in SCENARIOS[env_id]:
        env = _make(env_id)
        env.reset(seed=4, options={"scenario": scenario} if scenario else None)
        _run(env, _actions(25, 0), 100)  # mid-episode
        twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
        assert twin._packer is not env._packer
        assert_same(twin.true_state(), env.true_state())
        actions = _actions(150, 1)
        assert_same(_run(twin, actions, 7), _run(env, actions, 7))


@pytest.mark.parametrize("env_id", ENVS)
def test_copies_of_a_made_env_and_of_a_fresh_one(env_id: str) -> None:
    env = gym.make(env_id, config=SMALL[env_id])  # with gym.make's wrappers
    env.reset(seed=1)
    env.step(np.zeros(1, F32))
    twin = pickle.loads(pickle.dumps(env))
    actions = _actions(60, 2)
    assert_same(_run(twin, actions, 3), _run(env, actions, 3))
    fresh = _make(env_id)  # never reset (BusTraffic-v0 resets at construction)
    for clone in (copy.deepcopy(fresh), pickle.loads(pickle.dumps(fresh))):
        assert_same(clone.reset(seed=5), fresh.reset(seed=5))


def test_traffic_events_name_road_users_the_same_in_copies() -> None:
    env = _make("BusTraffic-v0")
    env.reset(seed=0, options={"scenario": "brake-cutin"})
    twin = copy.deepcopy(env)
    zero = np.zeros(1, F32)
    for _ in range(100):
        a, b = env.step(zero), twin.step(zero)
        assert a[4]["events"] == b[4]["events"]
    events = env.traffic_events
    assert "hard_brake" in {e["kind"] for e in events}
    assert all(isinstance(e["vehicle"], int) and e["vehicle"] < 10 for e in events)


# ---------------------------------------------------------------------------- 2. spaces
def test_light_distance_is_not_negative_past_the_line_within_the_tolerance() -> None:
    env = gym.make("BusDecel-v0").unwrapped
    env.reset(options={"scenario": "paper-fig3"})
    world = env.scenario
    light = world.lights[0]
    seen = world.observe(0.0, light.position + 0.5 * env.contact_tolerance)
    assert seen.light_present == 1.0 and seen.light_distance == 0.0


@pytest.mark.parametrize("env_id", ENVS)
def test_time_limits_beyond_the_observation_bound_are_refused(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    too_long = env.max_time_limit + 1.0
    with pytest.raises(ValueError, match=r"options\['time_limit'\] must be at most"):
        env.reset(options={"time_limit": too_long})
    env = gym.make(env_id, config={"time_limit": too_long}).unwrapped  # configured: fine
    env.reset(options={"time_limit": too_long})
    assert env.observation_space.high[0] >= too_long


@st.composite
def decel_configs(draw: st.DrawFn) -> dict[str, Any]:
    lo = draw(st.floats(0.0, 1.5))
    return {
        "dt": draw(st.sampled_from([0.05, 0.1, 0.2, 0.5, 1.0])),
        "max_jerk": draw(st.floats(1.0, 20.0)),
        "desired_speed": draw(st.floats(1.0, 15.0)),
        "initial_speed_ratio": [lo, lo + draw(st.floats(0.0, 0.5))],
        "sensor_range": draw(st.floats(5.0, 200.0)),
        "route_length": draw(st.floats(20.0, 400.0)),
        "time_limit": draw(st.floats(0.5, 8.0)),
        "actuator": draw(st.sampled_from(["ideal", "paper", {"delay": 0.35, "offset": 0.2,
                                                             "noise_std": 0.3}])),
        "passengers": draw(st.sampled_from([None, {"count": 2}])),
        "obstacles": {"rate": draw(st.floats(0.0, 1.0))},
        "lead_vehicles": {"probability": draw(st.floats(0.0, 1.0))},
        "lights": {"per_km": draw(st.floats(0.0, 30.0))},
        "pedestrians": {"per_km": draw(st.floats(0.0, 30.0)), "step_in_probability": 0.5},
        "bus_stops": {"per_km": draw(st.floats(0.0, 20.0))},
    }


def _episode_in_space(env: Any, seed: int, options: dict[str, Any] | None,
                      actions: list[float], steps: int = 100) -> None:
    """Reset, then step with ``actions`` over and over: every observation in the space."""
    space = env.observation_space
    obs, _ = env.reset(seed=seed, options=options)
    assert space.contains(obs), _outside(env, obs)
    for i in range(steps):
        obs, _, terminated, truncated, _ = env.step(np.array([actions[i % len(actions)]], F32))
        assert space.contains(obs), _outside(env, obs)
        if terminated or truncated:
            break


def _outside(env: Any, obs: np.ndarray) -> dict[str, float]:
    space = env.observation_space
    bad = (obs < space.low) | (obs > space.high)
    return {f: float(obs[i]) for i, f in enumerate(env.observation_fields) if bad[i]}


_ACTIONS = st.lists(st.one_of(st.floats(-1.5, 1.5), st.sampled_from([-1.0, 0.0, 1.0])),
                    min_size=1, max_size=20)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config=decel_configs(), seed=st.integers(0, 2**16), actions=_ACTIONS,
       scenario=st.sampled_from([None, None, "paper-fig2", "paper-fig3", "paper-fig5",
                                 "paper-fig6", "paper-fig9"]),
       option_limit=st.one_of(st.none(), st.floats(0.1, 40.0)))
@example(config={"dt": 1.0, "route_length": 400.0, "desired_speed": 1.0, "time_limit": 5.0,
                 "passengers": None}, seed=0, actions=[0.0], scenario=None, option_limit=40.0)
@example(config={"dt": 1.0, "route_length": 400.0, "desired_speed": 1.0, "time_limit": 40.0,
                 "passengers": None}, seed=0, actions=[0.0], scenario=None, option_limit=40.0)
def test_every_observation_of_bus_decel_lies_in_its_space(
        config: dict[str, Any], seed: int, actions: list[float], scenario: str | None,
        option_limit: float | None) -> None:
    env = gym.make("BusDecel-v0", config=config).unwrapped
    options: dict[str, Any] = {"scenario": scenario}
    if option_limit is not None:
        options["time_limit"] = option_limit
    try:
        _episode_in_space(env, seed, options, actions)
    except ValueError as err:  # refused: only a limit beyond the bound of "time"
        if "options['time_limit']" not in str(err):
            raise
        assert option_limit is not None and option_limit > env.max_time_limit


@st.composite
def traffic_configs(draw: st.DrawFn) -> dict[str, Any]:
    return {
        "dt": draw(st.sampled_from([0.1, 0.2, 0.5])),
        "desired_speed": draw(st.floats(1.0, 15.0)),
        "initial_speed_ratio": [draw(st.floats(0.0, 1.2))] * 2,
        "sensor_range": draw(st.floats(5.0, 200.0)),
        "time_limit": draw(st.floats(0.5, 6.0)),
        "actuator": draw(st.sampled_from(["ideal", "paper"])),
        "passengers": None,
        "lateral_passengers": None,
        "obstacles": {"rate": draw(st.floats(0.0, 1.0))},
        "pedestrians": {"per_km": draw(st.floats(0.0, 30.0)), "step_in_probability": 0.5},
        "traffic": {"brake_rate": draw(st.floats(0.0, 0.5)),
                    "cut_in_probability": draw(st.floats(0.0, 1.0))},
    }


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config=traffic_configs(), seed=st.integers(0, 2**16), actions=_ACTIONS,
       scenario=st.sampled_from([None, "brake-cutin", "curve"]))
def test_every_observation_of_bus_traffic_lies_in_its_space(
        config: dict[str, Any], seed: int, actions: list[float], scenario: str | None) -> None:
    env = gym.make("BusTraffic-v0", config=config).unwrapped
    _episode_in_space(env, seed, {"scenario": scenario}, actions, steps=60)


# ---------------------------------------------------------------------------- 3. configs
BAD_CONFIGS = [
    ({"sensor_range": 1e39}, "sensor_range", "[1, 1000] m"),
    ({"sensor_range": 1e-300}, "sensor_range", "[1, 1000] m"),
    ({"dt": 1e6}, "dt", "[0.001, 1] s"),
    ({"dt": 1e-300}, "dt", "[0.001, 1] s"),
    ({"max_jerk": 10**400}, "max_jerk", "[0.01, 100]"),
    ({"desired_speed": 1e-310}, "desired_speed", "[0.1, 50] m/s"),
    ({"stop_tolerance": 1e-300}, "stop_tolerance", "[0.001, 10] m"),
    ({"time_limit": 1e300}, "time_limit", "(0, 86400] s"),
    ({"actuator": {"delay": 1e5}}, "ActuatorModel.delay", "[0, 5] s"),
    ({"actuator": {"offset": 1e300}}, "ActuatorModel.offset", "[0, 5]"),
    ({"passengers": {"feedback_gain": 1e300}}, "PassengerConfig.feedback_gain", "[0.01, 100]"),
    ({"passengers": {"substep": 1e-300}}, "PassengerConfig.substep", "[0.0001, 0.1] s"),
    ({"passengers": {"count": 10**7}}, "PassengerConfig.count", "[0, 1000]"),
    ({"passengers": {"com_height_range": [1.0, 1e300]}}, "PassengerConfig.com_height_range",
     "[0.1, 3] m"),
    ({"params": {"N": 10**9}}, "BusParams.N", "[2, 1000]"),
    ({"params": {"mass": 1e300}}, "BusParams.mass", "[100, 1e+06] kg"),
    ({"params": {"T": 1e-300}}, "BusParams.T", "[0.01, 10] s"),
    ({"params": {"gravity": 1e-300}}, "BusParams.gravity", "[1, 30]"),
    ({"limits": {"standstill_speed": 1e300}}, "PhysicalLimits.standstill_speed", "[1e-06, 0.1]"),
    ({"limits": {"max_jerk": 1e300}}, "PhysicalLimits.max_jerk", "[0.01, 100]"),
    ({"limits": {"top_speed": 1e-300}}, "PhysicalLimits.top_speed", "[0.1, 50]"),
]


@pytest.mark.parametrize("env_id", ENVS)
@pytest.mark.parametrize(("config", "key", "bounds"), BAD_CONFIGS)
def test_configs_that_would_crash_later_are_refused_naming_key_and_range(
        env_id: str, config: dict[str, Any], key: str, bounds: str) -> None:
    with pytest.raises(ValueError) as err:
        gym.make(env_id, config=config)
    assert key in str(err.value) and bounds in str(err.value), str(err.value)


@pytest.mark.parametrize(("config", "key"), [
    ({"route_length": 1e39}, "route_length"), ({"route_length": 1e-300}, "route_length"),
    ({"render": {"view_ahead": 1e-300}}, "render.view_ahead")])
def test_bus_decel_configs_that_would_crash_later_are_refused(config: dict[str, Any],
                                                              key: str) -> None:
    with pytest.raises(ValueError, match=key):
        gym.make("BusDecel-v0", config=config)


@pytest.mark.parametrize(("config", "key"), [
    ({"speed_limit": 1e-300}, "speed_limit"), ({"scaling": 1e-300}, "scaling")])
def test_bus_traffic_configs_that_would_crash_later_are_refused(config: dict[str, Any],
                                                                key: str) -> None:
    with pytest.raises(ValueError, match=key):
        gym.make("BusTraffic-v0", config=config)


# ---------------------------------------------------------------------------- 4. actions
BAD_ACTIONS: list[tuple[Any, type[Exception]]] = [
    ({"jerk": 0.5}, TypeError), (0.5j, TypeError), (np.array([0.5j]), TypeError),
    (None, TypeError), ("0.5", TypeError), (np.array(["0.5"]), TypeError), (True, TypeError),
    (np.array([True]), TypeError), ([None], TypeError), (object(), TypeError),
    (10**400, ValueError), ([10**400], ValueError), (math.nan, ValueError),
    (np.array([np.inf], F32), ValueError), (-math.inf, ValueError), ([], ValueError),
    (np.zeros(2, F32), ValueError), (np.zeros((1, 2), F32), ValueError),
    ([[0.1], 0.2], ValueError),
]


def _state(env: Any) -> Any:
    dyn = env.dynamics
    return (env.true_state(), env._steps, dyn.position, dyn.speed, dyn.accel,
            dyn.accel_command, getattr(env, "time", None))


@pytest.mark.parametrize("env_id", ENVS)
def test_bad_actions_raise_one_clear_error_and_change_nothing(env_id: str) -> None:
    env = _make(env_id)
    env.reset(seed=0)
    env.step(np.array([0.3], F32))
    twin = copy.deepcopy(env)
    before = _state(env)
    for action, error in BAD_ACTIONS:
        with pytest.raises(error, match="action") as err:
            env.step(action)
        assert type(err.value) is error
        assert_same(_state(env), before)
    actions = _actions(40, 3)  # and it goes on exactly as if nothing had been tried
    assert_same(_run(env, actions, 1), _run(twin, actions, 1))


@pytest.mark.parametrize("env_id", ENVS)
@pytest.mark.parametrize("action", [0.5, 1, np.float64(0.5), np.int64(-1), [0.5], [[0.5]],
                                    (0.5,), np.array([[0.5]]), np.array(0.5, F32), 3.0])
def test_good_actions_of_any_real_form_are_accepted(env_id: str, action: Any) -> None:
    env = _make(env_id)
    env.reset(seed=0)
    twin = copy.deepcopy(env)
    u = float(np.asarray(action).reshape(-1)[0])
    assert_same(env.step(action), twin.step(np.array([u], F32)))


def test_step_before_reset_raises_and_changes_nothing() -> None:
    env = gym.make("BusDecel-v0").unwrapped
    dyn = env.dynamics
    before = (env._steps, env._time, dyn.position, dyn.speed, dyn.accel)
    with pytest.raises(ResetNeeded, match="reset"):
        env.step(np.zeros(1, F32))
    with pytest.raises(ResetNeeded, match="reset"):
        env.true_state()
    assert (env._steps, env._time, dyn.position, dyn.speed, dyn.accel) == before


# ---------------------------------------------------------------------------- 5. max steps
@pytest.mark.parametrize("env_id", ENVS)
@pytest.mark.parametrize("config", [{}, {"time_limit": 400.0}, {"dt": 0.05},
                                    {"time_limit": 2000.0, "dt": 0.2}])
def test_spec_max_episode_steps_bounds_every_episode(env_id: str,
                                                     config: dict[str, Any]) -> None:
    env = gym.make(env_id, config=config)
    base = env.unwrapped
    n = env.spec.max_episode_steps
    assert isinstance(n, int) and n == base.spec.max_episode_steps == base.max_episode_steps
    longest = max(base.time_limit, 25.0)
    assert n >= math.ceil(longest / base.dt - 1e-9)
    assert n == math.ceil(base.max_time_limit / base.dt - 1e-9)
    # the longest accepted per-episode limit: still within n steps
    base.reset(options={"time_limit": base.max_time_limit})
    assert base._max_steps == n
    # gym.make of the spec adds a TimeLimit of exactly that
    remade = gym.make(env.spec)
    assert remade.spec.max_episode_steps == n
    assert isinstance(remade, gym.wrappers.TimeLimit) or any(
        isinstance(w, gym.wrappers.TimeLimit) for w in _wrappers(remade))


def _wrappers(env: Any) -> list[Any]:
    out = []
    while isinstance(env, gym.Wrapper):
        out.append(env)
        env = env.env
    return out


@pytest.mark.parametrize("env_id", ENVS)
def test_a_time_limit_from_the_spec_never_cuts_an_episode_short(env_id: str) -> None:
    cfg = {**SMALL[env_id], "time_limit": 3.0, "passengers": None}
    if env_id == "BusDecel-v0":
        cfg.update(route_length=5000.0, obstacles={"rate": 0.0}, lead_vehicles={"probability": 0},
                   lights={"per_km": 0.0}, bus_stops={"per_km": 0.0}, pedestrians={"per_km": 0})
    env = gym.make(env_id, config=cfg)
    limited = gym.wrappers.TimeLimit(env, env.spec.max_episode_steps)
    base = env.unwrapped
    for options in (None, {"time_limit": min(base.max_time_limit, 25.0)}):
        limited.reset(seed=0, options=options)
        while True:
            _, _, terminated, truncated, _ = limited.step(np.zeros(1, F32))
            if terminated or truncated:
                break
        # the env ended the episode itself (its time limit, or the end of the road)
        assert terminated or base._steps >= base._max_steps or (
            env_id == "BusTraffic-v0" and base._report["end_of_road"])
        assert base._steps <= env.spec.max_episode_steps


# ---------------------------------------------------------------------------- 6. true state
@pytest.mark.parametrize("env_id", ENVS)
def test_true_state_is_the_last_returned_state(env_id: str) -> None:
    env = _make(env_id, actuator="paper")
    twin = copy.deepcopy(env)
    obs, info = env.reset(seed=2)
    twin.reset(seed=2)
    for a in _actions(60, 4):
        state = env.true_state()
        assert isinstance(state[0], np.ndarray) and state[0].dtype == F32
        assert np.array_equal(state[0], obs) and state[0] is not obs
        for value, key in zip(state[1:], ("time", "speed", "accel"), strict=True):
            assert type(value) is float and value == info[key], key
        state[0][:] = -7.0  # a fresh copy: changing it changes nothing
        assert np.array_equal(env.true_state()[0], obs)
        obs, reward, terminated, truncated, info = env.step(a)
        assert_same(twin.step(a), (obs, reward, terminated, truncated, info))  # no side effect
        if terminated or truncated:
            break
