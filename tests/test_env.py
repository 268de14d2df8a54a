"""BusDecel-v0 through Gymnasium: API checks, determinism, bad input, rewards, rendering."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.bus_env.env import BusDecelEnv
from lexbus.bus_env.excess import accel_excess
from lexbus.bus_env.observation import ObservationView

REFERENCE = Path(__file__).resolve().parent / "data" / "paper_plans.json"

REQUIRED_FIELDS = (
    "time", "speed", "accel", "desired_speed", "obstacle_present", "obstacle_distance",
    "obstacle_speed", "obstacle_accel", "obstacle_is_person", "obstacle_is_vehicle",
    "stop_present", "stop_distance", "light_present", "light_distance", "light_is_red",
    "light_time_to_change", "pedestrian_present", "pedestrian_distance",
    "pedestrian_time_to_step_in",
)
REQUIRED_INFO = (
    "cost", "collision", "impact_speed", "time", "position", "speed", "accel", "jerk",
    "comfort_excess", "safety_excess", "passenger_steps", "passenger_falls", "scenario",
    "action_clipped", "collision_kind", "red_light_violation", "stop_error",
)

BUSY = {  # every kind spawning often, actuator noise on: the hardest case for determinism
    "obstacles": {"rate": 0.2},
    "lead_vehicles": {"probability": 1.0, "brake_rate": 0.5},
    "lights": {"per_km": 10.0},
    "pedestrians": {"per_km": 20.0, "step_in_probability": 0.5},
    "bus_stops": {"per_km": 5.0},
    "actuator": {"delay": 0.15, "offset": 0.3, "noise_std": 0.1},
    "route_length": 400.0,
}


def act(u: float) -> np.ndarray:
    return np.array([u], dtype=np.float32)


# ------------------------------------------------------------------ API
def test_registered_and_makeable_without_prior_import() -> None:
    code = ("import gymnasium as gym; e = gym.make('lexbus:BusDecel-v0'); o, _ = e.reset(seed=0);"
            "print(type(e.unwrapped).__name__, o.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], check=True)
    assert out.stdout.split() == ["BusDecelEnv", f"({len(BusDecelEnv.observation_fields)},)"]


def test_gymnasium_env_checker_passes() -> None:
    from gymnasium.utils.env_checker import check_env

    check_env(BusDecelEnv(config=BUSY), skip_render_check=True)


def test_stable_baselines3_env_checker_passes() -> None:
    from stable_baselines3.common.env_checker import check_env

    check_env(BusDecelEnv(), warn=True)


def test_spaces_and_observation_fields() -> None:
    env = gym.make("BusDecel-v0")
    u = env.unwrapped
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.dtype == np.float32
    assert u.observation_fields[: len(REQUIRED_FIELDS)] == REQUIRED_FIELDS
    assert len(set(u.observation_fields)) == len(u.observation_fields)
    assert env.observation_space.shape == (len(u.observation_fields),)
    assert np.all(np.isfinite(env.observation_space.low))
    assert np.all(np.isfinite(env.observation_space.high))
    view = ObservationView(u.observation_fields)
    obs, _ = env.reset(seed=1)
    d = view.decode(obs)
    assert list(d) == list(u.observation_fields)
    assert d["speed"] == obs[view.index["speed"]] == view.get(obs, "speed")
    assert np.array_equal(view.encode(d), obs)
    assert (u.dt, u.max_jerk) == (0.1, 10.0)


@pytest.mark.parametrize("scenario", [None, "paper-fig2", "paper-fig3", "paper-fig4",
                                      "paper-fig5", "paper-fig9"])
def test_observations_stay_in_the_space_and_info_is_complete(scenario: str | None) -> None:
    env = gym.make("BusDecel-v0", config=BUSY)
    rng = np.random.default_rng(0)
    for episode in range(3):
        obs, info = env.reset(seed=episode, options={"scenario": scenario} if scenario else None)
        assert env.observation_space.contains(obs), obs
        for _ in range(400):
            obs, reward, term, trunc, info = env.step(act(rng.uniform(-1, 1)))
            assert env.observation_space.contains(obs), dict(zip(
                env.unwrapped.observation_fields, obs.tolist(), strict=True))
            assert all(k in info for k in REQUIRED_INFO)
            assert info["cost"] >= 0.0 and math.isfinite(reward)
            if term or trunc:
                break


# ------------------------------------------------------------------ determinism
def rollout(seed: int, config: dict[str, Any], steps: int = 600) -> list[Any]:
    env = gym.make("BusDecel-v0", config=config)
    rng = np.random.default_rng(123)
    obs, info = env.reset(seed=seed)
    trace: list[Any] = [obs.tobytes(), json.dumps(info, sort_keys=True, default=str)]
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(act(rng.uniform(-1.0, 1.0)))
        trace.append((obs.tobytes(), reward, term, trunc, json.dumps(info, sort_keys=True)))
        if term or trunc:
            obs, info = env.reset()
            trace.append((obs.tobytes(), json.dumps(info, sort_keys=True, default=str)))
    return trace


def test_same_seed_same_episode_bit_for_bit() -> None:
    a = rollout(7, BUSY)
    b = rollout(7, BUSY)
    assert a == b
    assert rollout(8, BUSY) != a


def test_reset_with_seed_replays_after_other_episodes() -> None:
    env = gym.make("BusDecel-v0", config=BUSY)
    first, _ = env.reset(seed=5)
    env.reset()
    env.step(act(0.3))
    again, _ = env.reset(seed=5)
    assert first.tobytes() == again.tobytes()


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_action_is_a_value_error(bad: float) -> None:
    env = gym.make("BusDecel-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(act(bad))


def test_action_of_wrong_size_is_a_value_error() -> None:
    env = BusDecelEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2, np.float32))


def test_out_of_range_action_is_clipped_and_flagged() -> None:
    env = gym.make("BusDecel-v0", config={"passengers": None})
    env.reset(seed=0, options={"scenario": "paper-fig2"})
    _, _, _, _, info = env.step(act(-7.0))
    assert info["action_clipped"] is True
    assert info["jerk"] == -10.0
    assert info["accel"] == pytest.approx(-1.0)
    _, _, _, _, info = env.step(act(0.5))
    assert info["action_clipped"] is False and info["jerk"] == pytest.approx(5.0)
    # a plain list works too
    _, _, _, _, info = env.step([2.0])
    assert info["action_clipped"] is True and info["jerk"] == 10.0


@pytest.mark.parametrize("config, culprit", [
    ({"dtt": 0.1}, "dtt"),
    ({"reward": {"speeed": 1.0}}, "reward.speeed"),
    ({"obstacles": {"rat": 1.0}}, "obstacles.rat"),
    ({"lights": {"green": [1.0]}}, "lights.green"),
    ({"passengers": {"cnt": 3}}, "passengers.cnt"),
    ({"params": {"comfort": 1.0}}, "params.comfort"),
    ({"limits": {"max_decel": 5.0}}, "limits.max_decel"),
    ({"actuator": "sluggish"}, "sluggish"),
    ({"actuator": {"delai": 0.2}}, "delai"),
    ({"dt": -0.1}, "dt"),
    ({"dt": 0.0}, "dt"),
    ({"dt": float("nan")}, "dt"),
    ({"dt": "0.1"}, "dt"),
    ({"max_jerk": float("inf")}, "max_jerk"),
    ({"desired_speed": -1.0}, "desired_speed"),
    ({"sensor_range": True}, "sensor_range"),
    ({"time_limit": 0}, "time_limit"),
    ({"initial_speed_ratio": [1.0, 0.5]}, "initial_speed_ratio"),
    ({"reward": {"collision": -1.0}}, "reward.collision"),
    ({"pedestrians": {"step_in_probability": 1.5}}, "pedestrians.step_in_probability"),
    ({"lead_vehicles": {"gap": [50.0, 10.0]}}, "lead_vehicles.gap"),
    ({"bus_stops": {"dwell": [float("nan"), 1.0]}}, "bus_stops.dwell"),
    ({"limits": {"max_brake_decel": -6.5}}, "max_brake_decel"),
    ({"params": {"safety_accel": float("nan")}}, "safety_accel"),
    ({"passengers": {"count": -1}}, "count"),
    ({"render": {"width": 3}}, "render.width"),
    ({"scenario": "paper-fig7"}, "paper-fig7"),
    ({"obstacles": 3}, "obstacles"),
])
def test_bad_config_is_a_value_error_naming_the_culprit(config: dict[str, Any],
                                                        culprit: str) -> None:
    with pytest.raises(ValueError, match=culprit.replace(".", r"\.").replace("[", r"\[")):
        gym.make("BusDecel-v0", config=config)


def test_unknown_scenario_lists_the_valid_ones() -> None:
    env = gym.make("BusDecel-v0")
    with pytest.raises(ValueError, match="paper-fig10") as err:
        env.reset(seed=0, options={"scenario": "paper-fig10"})
    assert "paper-fig2" in str(err.value) and "paper-fig9" in str(err.value)
    with pytest.raises(ValueError, match="senario"):
        env.reset(seed=0, options={"senario": "paper-fig2"})


def test_config_merges_nested_dicts_over_defaults() -> None:
    env = gym.make("BusDecel-v0", config={"reward": {"jerk": 0.5}, "lights": {"per_km": 0.0}})
    cfg = env.unwrapped.config
    assert cfg["reward"]["jerk"] == 0.5
    assert cfg["reward"]["progress"] == BusDecelEnv.default_config()["reward"]["progress"]
    assert cfg["lights"]["per_km"] == 0.0 and cfg["lights"]["amber"] == [3.0, 3.0]
    assert BusDecelEnv.default_config()["reward"]["jerk"] != 0.5  # defaults untouched


# ------------------------------------------------------------------ episodes, rewards
def coast(scenario: str, steps: int = 100) -> list[tuple[float, bool, bool, dict[str, Any]]]:
    """(reward, terminated, truncated, info) of each step of a named scenario at jerk 0, until
    it terminates, without passengers."""
    env = gym.make("BusDecel-v0", config={"passengers": None})
    env.reset(seed=0, options={"scenario": scenario})
    out = []
    for _ in range(steps):
        _, reward, term, trunc, info = env.step(act(0.0))
        out.append((float(reward), term, trunc, info))
        if term:
            break
    return out


def test_collision_with_the_fig5_object_terminates_with_impact_energy() -> None:
    reward, term, trunc, info = coast("paper-fig5")[-1]
    assert term and not trunc
    assert info["collision"] and info["collision_kind"] == "object"
    assert info["impact_speed"] == pytest.approx(11.11)
    assert info["time"] == pytest.approx(1.9)  # 20 m at 11.11 m/s: crossed at 1.8002 s
    assert info["cost"] >= 1.0
    energy = 0.5 * 19000 * 11.11**2 * 1e-6
    w = BusDecelEnv.default_config()["reward"]
    assert reward == pytest.approx(0.1 * w["progress"] - w["collision"]
                                   - w["collision_energy"] * energy)


def test_red_light_is_a_violation_not_a_collision() -> None:
    violations = 0
    for _, term, _, info in coast("paper-fig3"):
        violations += info["red_light_violation"]
        assert not info["collision"] and not term
        if info["red_light_violation"]:
            assert info["cost"] == 1.0
            assert info["position"] >= 35.0 > info["position"] - 5.55 * 0.1 - 1e-9
    assert violations == 1


def reference_jerks(case: str) -> list[float]:
    ref = {c["id"]: c for c in json.loads(REFERENCE.read_text())["cases"]}[case]
    a = [ref["inputs"]["a0"], *ref["a"]]
    return [a[k + 1] - a[k] for k in range(len(a) - 1)]


def test_fig2_profile_arrives_at_the_terminal_stop_comfortably() -> None:
    env = gym.make("BusDecel-v0")
    env.reset(seed=0, options={"scenario": "paper-fig2"})
    infos = []
    for j in reference_jerks("fig2"):
        for _ in range(10):  # float64 actions keep the reference profile exact
            infos.append(env.step(np.array([j / 10.0]))[4])
    # the reference's 1e-12 round-off leaves the bus creeping at ~1e-13 m/s with a ~ 1e-6:
    # one small braking step stops it
    obs, reward, term, trunc, info = env.step(act(-0.01))
    assert term and info["arrived"] and not info["collision"]
    assert abs(info["stop_error"]) < 1e-3
    assert info["time"] == pytest.approx(12.1)
    assert all(i["comfort_excess"] == 0.0 and i["passenger_steps"] == 0 for i in infos)
    assert all(i["cost"] == 0.0 for i in infos)


def test_fig5_braking_at_the_safety_limit_costs_but_stops_short() -> None:
    """Emergency braking beyond a_max (allowed by the physics) avoids the Fig. 5 object."""
    env = gym.make("BusDecel-v0", config={"passengers": None})
    env.reset(seed=0, options={"scenario": "paper-fig5"})
    costs = []
    for _ in range(60):
        _, _, term, _, info = env.step(act(-1.0))
        costs.append(info["cost"])
        assert not info["collision"]
    assert env.unwrapped.dynamics.at_rest
    assert env.unwrapped.dynamics.position < 20.0
    assert info["accel"] == 0.0
    assert sum(c > 0 for c in costs) > 0  # |a| > 3.7 m/s^2 counted as a safety cost


def test_time_limit_truncates() -> None:
    env = gym.make("BusDecel-v0", config={"time_limit": 2.0, "passengers": None,
                                          "obstacles": {"rate": 0.0},
                                          "lead_vehicles": {"probability": 0.0}})
    env.reset(seed=0)
    for k in range(20):
        _, _, term, trunc, info = env.step(act(0.0))
        assert trunc == (k == 19) and not term
    assert info["time"] == pytest.approx(2.0)


def test_passenger_counts_reach_info_and_reward() -> None:
    env = gym.make("BusDecel-v0", config={"passengers": {"count": 10, "handle_share": 0.0}})
    env.reset(seed=0, options={"scenario": "paper-fig5"})
    steps = falls = 0
    for _ in range(30):
        _, _, _, _, info = env.step(act(-1.0))  # slam the brakes: people must step or fall
        steps += info["passenger_steps"]
        falls += info["passenger_falls"]
    assert steps + falls > 0
    calm = gym.make("BusDecel-v0", config={"passengers": None})
    calm.reset(seed=0, options={"scenario": "paper-fig5"})
    assert calm.step(act(-1.0))[4]["passenger_steps"] == 0


def test_excess_is_exact_for_linear_ramps() -> None:
    # ramp 0 -> -3 over 1 s: above 1.23 for (3 - 1.23)/3 s, area (3 - 1.23)^2 / (2 * 3)
    peak, above, area = accel_excess([(1.0, 0.0, -3.0)], 1.23)
    assert peak == pytest.approx(1.77)
    assert above == pytest.approx(1.77 / 3.0)
    assert area == pytest.approx(1.77**2 / 6.0)
    assert accel_excess([(1.0, -1.0, 0.2)], 1.23) == (0.0, 0.0, 0.0)
    peak, above, area = accel_excess([(0.5, -2.0, 0.0), (0.5, 2.0, 0.0)], 1.0)
    assert (peak, above, area) == (pytest.approx(1.0), pytest.approx(1.0), pytest.approx(1.0))


def test_paper_actuator_preset_in_the_env() -> None:
    env = gym.make("BusDecel-v0", config={"actuator": "paper", "passengers": None})
    obs, _ = env.reset(seed=0, options={"scenario": "paper-fig2"})
    view = env.unwrapped.observation_view
    assert view.get(obs, "accel") == pytest.approx(-0.42)  # friction, nothing commanded
    assert view.get(obs, "accel_command") == 0.0
    obs, *_ = env.step(act(0.1))
    obs, *_ = env.step(act(0.1))
    assert view.get(obs, "accel") == pytest.approx(-0.42)  # still in the 0.2 s delay line
    assert view.get(obs, "accel_command") == pytest.approx(0.2)
    obs, *_ = env.step(act(0.0))
    assert view.get(obs, "accel") == pytest.approx(-0.32)


# ------------------------------------------------------------------ rendering
def test_rgb_array_render_has_the_configured_size_and_content() -> None:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make("BusDecel-v0", render_mode="rgb_array",
                   config={"render": {"width": 320, "height": 120}, **BUSY})
    env.reset(seed=3, options={"scenario": "paper-fig4"})
    img = env.render()
    assert img.shape == (120, 320, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 4
    env.step(act(-0.5))
    img2 = env.render()
    assert img2.shape == img.shape and not np.array_equal(img, img2)
    env.reset(seed=3)
    assert env.render().shape == (120, 320, 3)
    env.close()


def test_human_render_runs_headless() -> None:
    os.environ["SDL_VIDEODRIVER"] = "dummy"
    env = gym.make("BusDecel-v0", render_mode="human",
                   config={"render": {"width": 200, "height": 80}, "passengers": None})
    env.reset(seed=0, options={"scenario": "paper-fig9"})
    for _ in range(3):
        env.step(act(0.0))
    assert env.render() is None
    env.close()
