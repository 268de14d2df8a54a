"""What is on the road: spawn models, the paper's named scenarios, world events."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401
from lexbus.bus_env import scenario as sc
from lexbus.bus_env.observation import WorldReading
from lexbus.bus_env.scenario import (
    SCENARIO_NAMES,
    BusStop,
    Obstacle,
    Pedestrian,
    ScenarioConfig,
    TrafficLight,
    World,
    named_world,
    random_world,
)

NOTHING: dict[str, Any] = {
    "obstacles": {"rate": 0.0},
    "lead_vehicles": {"probability": 0.0},
    "lights": {"per_km": 0.0},
    "pedestrians": {"per_km": 0.0},
    "bus_stops": {"per_km": 0.0},
    "passengers": None,
}
ONLY: dict[str, dict[str, Any]] = {
    "obstacles": {"rate": 0.5},
    "lead_vehicles": {"probability": 1.0},
    "lights": {"per_km": 8.0},
    "pedestrians": {"per_km": 10.0},
    "bus_stops": {"per_km": 6.0},
}


def counts(world: World) -> dict[str, int]:
    return {
        "obstacles": world.spawned_obstacles,
        "lead_vehicles": int(world.lead is not None),
        "lights": len(world.lights),
        "pedestrians": len(world.pedestrians),
        "bus_stops": len(world.bus_stops),
    }


def drive(env: gym.Env, seconds: float, u: float = 0.0) -> dict[str, Any]:
    info: dict[str, Any] = {}
    for _ in range(round(seconds / env.unwrapped.dt)):
        _, _, term, trunc, info = env.step(np.array([u], np.float32))
        if term or trunc:
            break
    return info


@pytest.mark.parametrize("kind", list(ONLY))
def test_each_kind_spawns_under_its_config_and_never_otherwise(kind: str) -> None:
    config = {**NOTHING, kind: ONLY[kind], "route_length": 600.0}
    env = gym.make("BusDecel-v0", config=config)
    seen = dict.fromkeys(ONLY, 0)
    for seed in range(5):
        env.reset(seed=seed)
        drive(env, 6.0)  # obstacles spawn in time
        for k, n in counts(env.unwrapped.scenario).items():
            seen[k] += n
    assert seen[kind] > 0
    assert all(n == 0 for k, n in seen.items() if k != kind), seen


def test_nothing_spawns_when_everything_is_disabled() -> None:
    env = gym.make("BusDecel-v0", config=NOTHING)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        drive(env, 10.0)
        assert all(n == 0 for n in counts(env.unwrapped.scenario).values())


def test_spawn_models_are_independent_of_each_other() -> None:
    base = ScenarioConfig(lights=sc.LightSpawn(per_km=0.0))
    more = ScenarioConfig(lights=sc.LightSpawn(per_km=9.0))
    a = random_world(base, np.random.default_rng(4))
    b = random_world(more, np.random.default_rng(4))
    assert [p.position for p in a.pedestrians] == [p.position for p in b.pedestrians]
    assert [s.position for s in a.bus_stops] == [s.position for s in b.bus_stops]
    assert len(b.lights) > 0 == len(a.lights)


def test_spawned_things_respect_their_ranges() -> None:
    cfg = ScenarioConfig(
        route_length=5000.0,
        lights=sc.LightSpawn(per_km=5.0, green=(10.0, 12.0), amber=(2.0, 2.0), red=(5.0, 6.0)),
        pedestrians=sc.PedestrianSpawn(per_km=5.0, time_to_step_in=(1.0, 1.5)),
        bus_stops=sc.BusStopSpawn(per_km=3.0, dwell=(4.0, 5.0)),
        lead_vehicles=sc.LeadVehicleSpawn(probability=1.0, gap=(30.0, 31.0), speed=(6.0, 7.0)),
    )
    w = random_world(cfg, np.random.default_rng(0))
    assert 15 < len(w.lights) < 45  # Poisson(25)
    assert all(10 <= li.green <= 12 and li.amber == 2 and 5 <= li.red <= 6 for li in w.lights)
    assert all(1.0 <= p.time_to_step_in <= 1.5 for p in w.pedestrians)
    assert all(4.0 <= s.dwell <= 5.0 for s in w.bus_stops)
    assert all(40.0 <= li.position <= 4990.0 for li in w.lights)
    assert w.lead is not None and 30 <= w.lead.position <= 31 and 6 <= w.lead.speed <= 7


def test_obstacle_appears_within_the_distance_range_and_is_seen() -> None:
    env = gym.make("BusDecel-v0", config={**NOTHING, "obstacles": {
        "rate": 2.0, "distance": [40.0, 50.0], "person_probability": 1.0,
        "clear_time": [100.0, 100.0]}})
    env.reset(seed=2)
    view = env.unwrapped.observation_view
    for _ in range(30):
        obs, _, term, _, _ = env.step(np.array([0.0], np.float32))
        if view.get(obs, "obstacle_present"):
            break
    w = env.unwrapped.scenario
    o = w.obstacles[0]
    assert o.kind == "person"
    d = o.position - env.unwrapped.dynamics.position
    assert 40.0 - 11.11 * 0.1 <= d <= 50.0
    assert view.get(obs, "obstacle_distance") == pytest.approx(d, abs=1e-4)
    assert view.get(obs, "obstacle_is_person") == 1.0


def test_sensor_range_limits_what_is_seen() -> None:
    w = World("t", 1000.0, 50.0, 1.0, obstacles=[Obstacle(60.0, "object")],
              lights=[TrafficLight(70.0, 10.0, 3.0, 10.0)], pedestrians=[Pedestrian(80.0, 1.0)])
    o = w.observe(0.0, 0.0)
    assert o.obstacle_present == 0.0 and o.obstacle_distance == 50.0  # obstacle beyond range
    assert o.light_present == 0.0 and o.pedestrian_present == 0.0
    o = w.observe(0.0, 15.0)
    assert o.obstacle_present == 1.0 and o.obstacle_distance == pytest.approx(45.0)
    o = w.observe(0.0, 35.0)
    assert o.light_present == 1.0 and o.light_distance == pytest.approx(35.0)
    assert o.pedestrian_present == 1.0


def test_observe_names_the_next_two_pedestrians_on_the_sidewalk() -> None:
    peds = [Pedestrian(20.0, 1.5), Pedestrian(40.0, 2.5), Pedestrian(60.0, 0.5),
            Pedestrian(5.0, 9.0)]
    w = World("t", 500.0, 100.0, 1.0, pedestrians=peds)
    o = w.observe(0.0, 10.0)  # the one at 5 m is behind the bus front
    assert isinstance(o, WorldReading)
    assert (o.pedestrian_present, o.pedestrian_distance, o.pedestrian_time_to_step_in) == (
        1.0, 10.0, 1.5)
    assert (o.pedestrian2_present, o.pedestrian2_distance, o.pedestrian2_time_to_step_in) == (
        1.0, 30.0, 2.5)
    o = w.observe(0.0, 45.0)
    assert (o.pedestrian_present, o.pedestrian_distance, o.pedestrian_time_to_step_in) == (
        1.0, 15.0, 0.5)
    assert (o.pedestrian2_present, o.pedestrian2_distance, o.pedestrian2_time_to_step_in) == (
        0.0, 100.0, 0.0)
    o = w.observe(0.0, 65.0)
    assert (o.pedestrian_present, o.pedestrian_distance, o.pedestrian_time_to_step_in) == (
        0.0, 100.0, 0.0)


def test_traffic_light_phases() -> None:
    li = TrafficLight(100.0, green=10.0, amber=3.0, red=7.0, offset=5.0)
    assert li.state(0.0) == (sc.GREEN, pytest.approx(5.0))
    assert li.state(6.0) == (sc.AMBER, pytest.approx(2.0))
    assert li.state(9.0) == (sc.RED, pytest.approx(6.0))
    assert li.state(15.0) == (sc.GREEN, pytest.approx(10.0))


def test_lead_vehicle_brakes_at_random_and_never_reverses() -> None:
    env = gym.make("BusDecel-v0", config={**NOTHING, "lead_vehicles": {
        "probability": 1.0, "gap": [80.0, 80.0], "speed": [11.11, 11.11], "brake_rate": 1.0,
        "brake_decel": [3.0, 4.0], "brake_duration": [3.0, 5.0]}})
    env.reset(seed=0)
    view = env.unwrapped.observation_view
    lead_speeds, x = [], []
    for _ in range(200):
        obs, _, term, _, info = env.step(np.array([-0.05], np.float32))
        assert view.get(obs, "obstacle_is_vehicle") == 1.0
        lead_speeds.append(view.get(obs, "obstacle_speed"))
        x.append(env.unwrapped.scenario.lead.position)
        if term:
            break
    assert min(lead_speeds) < 9.0  # it braked
    assert all(v >= 0.0 for v in lead_speeds)
    assert all(b >= a for a, b in zip(x, x[1:], strict=False))


def test_lead_vehicle_collision_uses_relative_impact_speed() -> None:
    env = gym.make("BusDecel-v0", config={**NOTHING, "lead_vehicles": {
        "probability": 1.0, "gap": [10.0, 10.0], "speed": [5.0, 5.0], "brake_rate": 0.0}})
    env.reset(seed=0)
    info = drive(env, 5.0)
    assert info["collision"] and info["collision_kind"] == "vehicle"
    assert info["impact_speed"] == pytest.approx(11.11 - 5.0, rel=1e-6)
    assert info["time"] == pytest.approx(1.7)  # gap 10 m closed at 6.11 m/s: 1.637 s


def test_pedestrian_who_steps_in_becomes_a_person_obstacle() -> None:
    ped = Pedestrian(60.0, time_to_step_in=1.0, steps_in=True, trigger_distance=40.0,
                     clear_time=5.0)
    w = World("t", 500.0, 100.0, 1.0, pedestrians=[ped])
    # bus at rest at x = 25: within the trigger distance (35 m away)
    segs = [(0.1, 0.0, 0.0)]
    t = 0.0
    states = []
    for _ in range(12):
        w.step(t, 0.1, 25.0, 0.0, segs, 25.0, 0.0, True, 0.1)
        t += 0.1
        states.append(ped.state)
    assert states[0] == "walking" and states[-1] == "in_lane"
    assert [o.kind for o in w.obstacles] == ["pedestrian"]
    o = w.observe(t, 25.0)
    assert o.obstacle_present == 1.0 and o.obstacle_distance == pytest.approx(35.0)
    assert o.obstacle_is_person == 1.0
    assert o.pedestrian_present == 0.0  # no longer on the sidewalk
    for _ in range(60):  # it crosses and leaves after its clear time
        w.step(t, 0.1, 25.0, 0.0, segs, 25.0, 0.0, True, 0.1)
        t += 0.1
    assert w.obstacles == []


def test_bus_stop_is_served_after_its_dwell_and_then_no_stop_line() -> None:
    w = World("t", 500.0, 100.0, 1.0, bus_stops=[BusStop(50.0, dwell=2.0)])
    o = w.observe(0.0, 30.0)
    assert (o.stop_present, o.stop_distance) == (1.0, pytest.approx(20.0))
    segs = [(0.1, 0.0, 0.0)]
    served = []
    for k in range(25):
        ev = w.step(k * 0.1, 0.1, 49.6, 0.0, segs, 49.6, 0.0, True, 0.1)
        served.append(ev.stop_served)
        if ev.stop_served:
            assert ev.stop_error == pytest.approx(-0.4)
    assert served.index(True) == 19  # 20 periods of 0.1 s = the 2 s dwell
    assert sum(served) == 1
    o = w.observe(3.0, 49.6)
    assert (o.stop_present, o.stop_distance) == (0.0, 100.0)  # the terminal is out of range


def test_bus_stop_passed_without_stopping_is_missed() -> None:
    env = gym.make("BusDecel-v0", config={**NOTHING, "bus_stops": {
        "per_km": 20.0, "min_distance": 10.0}})
    env.reset(seed=0)
    first = env.unwrapped.scenario.bus_stops[0].position
    missed = False
    for _ in range(200):
        _, _, _, _, info = env.step(np.array([0.0], np.float32))
        missed = missed or info["stop_missed"]
        if env.unwrapped.dynamics.position > first + 2.0:
            break
    assert missed and env.unwrapped.scenario.bus_stops[0].missed


# ------------------------------------------------------------------ named scenarios
EXPECTED = {  # name: (speed, desired, fields that must hold at t = 0)
    "paper-fig2": (11.11, 11.11, {"stop_present": 1.0, "stop_distance": 77.57,
                                  "stop_is_terminal": 1.0, "obstacle_present": 0.0,
                                  "light_present": 0.0, "pedestrian_present": 0.0}),
    "paper-fig3": (5.55, 5.55, {"light_present": 1.0, "light_distance": 35.0,
                                "light_is_red": 1.0, "light_time_to_change": 30.0,
                                "stop_present": 1.0, "stop_distance": 35.0,
                                "obstacle_present": 0.0}),
    "paper-fig4": (11.11, 11.11, {"obstacle_present": 1.0, "obstacle_distance": 30.0,
                                  "obstacle_is_person": 1.0, "obstacle_speed": 0.0,
                                  "obstacle_is_vehicle": 0.0, "stop_present": 0.0}),
    "paper-fig5": (11.11, 11.11, {"obstacle_present": 1.0, "obstacle_distance": 20.0,
                                  "obstacle_is_person": 0.0, "stop_present": 0.0}),
    "paper-fig6": (11.11, 11.11, {"obstacle_present": 1.0, "obstacle_distance": 30.0,
                                  "obstacle_is_person": 1.0}),
    "paper-fig9": (11.11, 11.11, {"pedestrian_present": 1.0, "pedestrian_distance": 44.0,
                                  "pedestrian_time_to_step_in": 2.0, "obstacle_present": 0.0,
                                  "stop_present": 0.0}),
}


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_named_scenarios_have_the_documented_initial_state(name: str) -> None:
    env = gym.make("BusDecel-v0", config={"desired_speed": 7.0})  # scenario overrides it
    obs, info = env.reset(seed=0, options={"scenario": name})
    d = env.unwrapped.observation_view.decode(obs)
    speed, desired, fields = EXPECTED[name]
    assert d["time"] == 0.0 and d["accel"] == 0.0 and d["position"] == 0.0
    assert d["speed"] == pytest.approx(speed) and d["desired_speed"] == pytest.approx(desired)
    for key, value in fields.items():
        assert d[key] == pytest.approx(value, abs=1e-5), key
    assert info["scenario"] == name
    # deterministic: the seed does not change the world
    again = env.reset(seed=99, options={"scenario": name})[0]
    assert again.tobytes() == obs.tobytes()


def test_fig6_is_the_fig4_world_and_fig9_pedestrians_never_step_in() -> None:
    cfg = ScenarioConfig()
    assert named_world("paper-fig6", cfg).obstacles == named_world("paper-fig4", cfg).obstacles
    env = gym.make("BusDecel-v0", config={"passengers": None})
    env.reset(seed=0, options={"scenario": "paper-fig9"})
    peds = env.unwrapped.scenario.pedestrians
    assert [(p.position, p.time_to_step_in, p.steps_in) for p in peds] == [
        (sc.PAPER_FIG9_PEDESTRIAN_1_DISTANCE, 2.0, False),
        (sc.PAPER_FIG9_PEDESTRIAN_2_DISTANCE, 1.0, False)]
    view = env.unwrapped.observation_view
    seen = []
    for _ in range(100):  # at nominal speed: first passed after ~4 s
        obs, _, term, _, _ = env.step(np.array([0.0], np.float32))
        seen.append((view.get(obs, "pedestrian_distance"),
                     view.get(obs, "pedestrian_time_to_step_in")))
        assert env.unwrapped.scenario.obstacles == []
    t_pass = next(k for k, (d, _) in enumerate(seen) if d > 40.0 and k > 5) * 0.1 + 0.1
    assert t_pass == pytest.approx(44.0 / 11.11, abs=0.1)
    assert seen[45][1] == 1.0  # then the second pedestrian, needing 1 s


def test_fig3_light_turns_green_after_its_red_phase() -> None:
    w = named_world("paper-fig3", ScenarioConfig())
    assert w.lights[0].state(29.9)[0] == sc.RED
    assert w.lights[0].state(30.1)[0] == sc.GREEN


def test_unknown_named_scenario_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="paper-fig1") as err:
        named_world("paper-fig1", ScenarioConfig())
    assert all(n in str(err.value) for n in SCENARIO_NAMES)


def test_same_seed_same_random_world() -> None:
    cfg = ScenarioConfig()
    a = random_world(cfg, np.random.default_rng(11)).description
    b = random_world(cfg, np.random.default_rng(11)).description
    c = random_world(cfg, np.random.default_rng(12)).description
    assert a == b and a != c


def test_touching_within_the_contact_tolerance_is_not_crossing() -> None:
    def world() -> World:
        return World("t", 500.0, 100.0, 1.0, obstacles=[Obstacle(30.0, "person")],
                     lights=[TrafficLight(30.0, 0.0, 0.0, 10.0)])  # always red

    # decelerating at 2 m/s^2 from v0 = sqrt(2 * 2 * d): stops after d m
    for d, crossed in ((0.1 + 0.0005, False), (0.1 + 0.002, True)):
        v0 = (2 * 2.0 * d) ** 0.5
        t_stop = v0 / 2.0
        ev = world().step(0.0, 1.0, 29.9, v0, [(t_stop, -2.0, 0.0), (1.0 - t_stop, 0.0, 0.0)],
                          29.9 + d, 0.0, True, 1.0 - t_stop)
        assert ev.collision == crossed and ev.red_light == crossed
        if crossed:
            # contact with the obstacle's near side, at the speed the bus had there
            assert ev.impact_speed == pytest.approx((v0 * v0 - 2 * 2.0 * 0.1) ** 0.5, rel=1e-6)
