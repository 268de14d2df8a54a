"""BusDecel-v0 and BusTraffic-v0 agree on a shared world.

The same bus state (speed, actions) and the same things on the road (a lead vehicle or a static
object, pedestrians waiting on the sidewalk, the terminal stop line), placed once in BusDecel-v0's
one-lane world and once on a straight highway-env road, give the same value of every observation
field both envs have, the same reward terms and the same costs, step after step.

Two differences are by design and bounded here: BusTraffic-v0 senses distances
``traffic.BODY_MARGIN`` (2 cm) short of the bodies' near sides, and BusDecel-v0 counts |a| as
above a limit only beyond ``excess.ACCEL_LIMIT_TOLERANCE`` (1e-6 m/s^2), so that the comfort and
safety integrals differ by at most that tolerance times the time spent above the limit.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lexbus.bus_env.env import BusDecelEnv  # noqa: E402
from lexbus.bus_env.excess import ACCEL_LIMIT_TOLERANCE  # noqa: E402
from lexbus.bus_env.observation import OBSERVATION_FIELDS  # noqa: E402
from lexbus.bus_env.reward import RewardTerms  # noqa: E402
from lexbus.bus_env.scenario import LeadVehicle, Obstacle, Pedestrian, World  # noqa: E402
from lexbus.bus_env.traffic import BODY_MARGIN, BusTrafficEnv  # noqa: E402
from lexbus.bus_env.traffic_vehicles import RoadObstacle, RoadPedestrian  # noqa: E402

R = 100.0  # sensor range (m), both envs' default
TERMINAL_MARGIN = 15.0  # BusTraffic-v0's road beyond the terminal stop line (m)
EXCESS_TOLERANCE = 1e-5  # comfort / safety integrals and peaks (see the module docstring)
DISTANCE_FIELDS = tuple(f for f in OBSERVATION_FIELDS if f.endswith("_distance"))


@dataclass
class SharedWorld:
    """Things on the road, positions measured from the bus front's start (m).

    Attributes:
        route_length: the terminal stop line.
        speed: the bus's initial speed (m/s).
        lead: (rear position, constant speed m/s) of a lead vehicle, or None.
        obstacle: near side of a static object, or None.
        pedestrians: (position, time to step in s) of pedestrians who wait and never step in.
    """

    route_length: float
    speed: float
    lead: tuple[float, float] | None = None
    obstacle: float | None = None
    pedestrians: list[tuple[float, float]] = field(default_factory=list)


def decel_env(world: SharedWorld) -> BusDecelEnv:
    env = BusDecelEnv(config={
        "passengers": None, "route_length": world.route_length,
        "initial_speed_ratio": world.speed / 11.11,
        "obstacles": {"rate": 0.0}, "lead_vehicles": {"probability": 0.0},
        "lights": {"per_km": 0.0}, "pedestrians": {"per_km": 0.0}, "bus_stops": {"per_km": 0.0}})
    env.reset(seed=0)
    lead = None
    if world.lead is not None:
        lead = LeadVehicle(world.lead[0], world.lead[1], world.lead[1])
    env.scenario = World(
        "shared", world.route_length, R, env.stop_tolerance, lead=lead,
        obstacles=[] if world.obstacle is None else [Obstacle(world.obstacle, "object")],
        pedestrians=[Pedestrian(p, t) for p, t in world.pedestrians])
    return env


def traffic_env(world: SharedWorld) -> BusTrafficEnv:
    start = 12.0 + 5.0  # the bus front's route coordinate at the start: bus length + 5 m
    env = BusTrafficEnv(config={
        "passengers": None, "lateral_passengers": None, "lanes": 1,
        "road": [{"type": "straight", "length": start + world.route_length + TERMINAL_MARGIN}],
        "terminal_margin": TERMINAL_MARGIN, "initial_speed_ratio": world.speed / 11.11,
        "traffic": {"lead_probability": 0.0, "other_vehicles": [0, 0]},
        "obstacles": {"rate": 0.0}, "pedestrians": {"per_km": 0.0}})
    env.reset(seed=0)
    assert env.vehicle.s_front == start
    road, frame = env.road, env.frame
    if world.lead is not None:
        car = env._car(start + world.lead[0] + 0.5 * 5.0, frame.bus_lane, world.lead[1],
                       lane_change=False)
        assert car.LENGTH == 5.0
    if world.obstacle is not None:
        s = start + world.obstacle + 0.5 * RoadObstacle.LENGTH
        road.objects.append(RoadObstacle(road, frame.position(s), frame.heading(s), math.inf))
    for p, t in world.pedestrians:
        road.objects.append(RoadPedestrian(
            road, start + p + 0.5 * RoadPedestrian.WIDTH, 0.5 * frame.lane_width + 1.0,
            time_to_step_in=t, lat_in=env._lat_in(RoadPedestrian.WIDTH)))
    road.refresh()
    env._scan()
    return env


def assert_same_observation(decel: np.ndarray, traffic: np.ndarray) -> None:
    d = dict(zip(OBSERVATION_FIELDS, decel.tolist(), strict=True))
    t = dict(zip(OBSERVATION_FIELDS, traffic[:len(OBSERVATION_FIELDS)].tolist(), strict=True))
    for name in OBSERVATION_FIELDS:
        tol = BODY_MARGIN + 1e-4 if name in DISTANCE_FIELDS else 1e-4
        assert t[name] == pytest.approx(d[name], abs=tol), (name, d, t)


def decel_terms(env: BusDecelEnv, x0: float, u: float, info: dict) -> RewardTerms:
    """BusDecel-v0's reward terms of a step, from what it reports."""
    return env._step_reward.terms(
        env._v_des, info["position"] - x0, u, info["comfort_excess_area"],
        info["safety_excess_area"], info["passenger_steps"], info["passenger_falls"],
        info["collision"], info["impact_speed"], info["red_light_violation"],
        info["stop_missed"] or info["terminal_overshoot"], info["arrived"])


def drive_both(world: SharedWorld, actions: list[float]) -> list[tuple[dict, dict]]:
    """Step both envs through ``actions``; check every step's observation and reward terms."""
    decel, traffic = decel_env(world), traffic_env(world)
    assert_same_observation(decel._observe(), traffic._observe())
    infos = []
    for u in actions:
        a = np.array([u], dtype=np.float32)
        x0 = decel.dynamics.position
        obs_d, rew_d, term_d, trunc_d, info_d = decel.step(a)
        obs_t, rew_t, term_t, trunc_t, info_t = traffic.step(a)
        assert_same_observation(obs_d, obs_t)
        terms = decel_terms(decel, x0, float(a[0]), info_d)
        assert rew_d == pytest.approx(decel._step_reward.weighted(terms), abs=1e-12)
        for name, value in terms._asdict().items():
            assert info_t["rewards"][name] == pytest.approx(value, abs=EXCESS_TOLERANCE), name
        assert rew_t == pytest.approx(rew_d, abs=EXCESS_TOLERANCE)
        assert info_t["cost"] == info_d["cost"]
        assert (term_t, trunc_t) == (term_d, trunc_d)
        for key in ("comfort_excess", "comfort_excess_time", "comfort_excess_area",
                    "safety_excess", "safety_excess_time", "safety_excess_area"):
            assert info_t[key] == pytest.approx(info_d[key], abs=EXCESS_TOLERANCE), key
        for key in ("collision", "collision_kind", "stop_missed", "arrived",
                    "terminal_overshoot", "action_clipped"):
            assert info_t[key] == info_d[key], key
        for key in ("time", "position", "speed", "accel", "jerk", "impact_speed"):
            assert info_t[key] == pytest.approx(info_d[key], abs=1e-9), key
        infos.append((info_d, info_t))
        if term_d:
            break
    return infos


def test_lead_vehicle_pedestrians_and_terminal_read_the_same_in_both_envs() -> None:
    world = SharedWorld(route_length=95.0, speed=10.0, lead=(40.0, 7.0),
                        pedestrians=[(70.0, 1.5), (85.0, 2.5)])
    gentle = [0.05 * math.sin(0.15 * k) for k in range(30)]
    brake = [-0.3] * 7 + [0.0] * 5 + [0.3] * 7  # |a| up to ~1.7 m/s^2: above a_c
    infos = drive_both(world, gentle + brake + [0.0] * 20)
    assert len(infos) == 69
    assert max(i["comfort_excess"] for i, _ in infos) > 0.3  # the comfort terms were exercised
    assert all(i["safety_excess"] == 0.0 for i, _ in infos)


def test_collision_with_an_object_reads_the_same_in_both_envs() -> None:
    world = SharedWorld(route_length=200.0, speed=8.0, obstacle=30.3,
                        pedestrians=[(12.0, 1.0), (50.0, 2.0), (60.0, 0.5)])
    infos = drive_both(world, [0.0] * 60)
    last_d, last_t = infos[-1]
    assert len(infos) == 38  # x = 30.4 m after 38 steps at 8 m/s
    assert last_d["collision"] and last_t["collision"] and last_d["collision_kind"] == "object"
    assert last_t["rewards"]["collision_energy"] == pytest.approx(-0.5 * 19000 * 8.0**2 * 1e-6)


def test_the_envs_measure_excess_against_limits_one_tolerance_apart() -> None:
    """BusDecel-v0's limits are a_c and a_max plus ACCEL_LIMIT_TOLERANCE, BusTraffic-v0's are
    a_c and a_max: the bound EXCESS_TOLERANCE above covers the difference."""
    decel, traffic = decel_env(SharedWorld(95.0, 10.0)), traffic_env(SharedWorld(95.0, 10.0))
    assert decel._comfort == decel.params.comfort_accel + ACCEL_LIMIT_TOLERANCE
    assert traffic.params.comfort_accel == decel.params.comfort_accel
    assert ACCEL_LIMIT_TOLERANCE * 10.0 < EXCESS_TOLERANCE  # 10 s above the limit at most
