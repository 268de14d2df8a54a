"""BusTraffic-v0 (highway-env): API, observation, rendering, LexMPC in traffic and on curves,
curve speed limits, config validation, video and benchmark plumbing."""

from __future__ import annotations

import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from hypothesis import assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import lexbus  # noqa: E402, F401  (registers the envs)
from lexbus.bus_env.observation import OBSERVATION_FIELDS  # noqa: E402
from lexbus.bus_env.params import BusParams  # noqa: E402
from lexbus.bus_env.traffic import BusTrafficEnv  # noqa: E402
from lexbus.bus_env.traffic_road import RouteFrame, parse_road  # noqa: E402
from lexbus.controllers.curvature import CurvePreview, planned_lateral_accel  # noqa: E402
from lexbus.controllers.mpc import LexMPC  # noqa: E402

BUSDECEL_INFO = (
    "cost", "collision", "collision_kind", "impact_speed", "time", "position", "speed", "accel",
    "jerk", "comfort_excess", "comfort_excess_time", "comfort_excess_area", "safety_excess",
    "safety_excess_time", "safety_excess_area", "stop_jolt", "passenger_steps",
    "passenger_falls", "passenger_min_margin", "action_clipped", "red_light_violation",
    "stop_served", "stop_missed", "stop_error", "arrived", "terminal_overshoot", "scenario",
)
CURVE_ROAD = [
    {"type": "straight", "length": 100.0},
    {"type": "curve", "radius": 40.0, "angle": 90.0, "turn": "right", "transition": 16.0},
    {"type": "straight", "length": 80.0},
]
A_C = BusParams().comfort_accel
A_MAX = BusParams().safety_accel


def zero() -> np.ndarray:
    return np.zeros(1, dtype=np.float32)


def run(env: gym.Env, policy, seed: int = 0, **options) -> list[dict]:
    obs, _ = env.reset(seed=seed, options=options)
    infos = []
    done = False
    while not done:
        action = policy(obs)
        obs, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        done = terminated or truncated
    return infos


# ------------------------------------------------------------------ API
def test_env_checker_passes_and_fields_extend_busdecel() -> None:
    env = gym.make("BusTraffic-v0")
    check_env(env.unwrapped)
    base = env.unwrapped
    fields = base.observation_fields
    assert fields[:len(OBSERVATION_FIELDS)] == OBSERVATION_FIELDS
    assert fields[len(OBSERVATION_FIELDS):] == tuple(f"curvature_{d}m" for d in range(0, 101, 10))
    assert base.config["dt"] == 0.1 and base.config["max_jerk"] == 10.0
    assert base.params.length == 12.0 and base.params.width == 2.55
    assert base.vehicle.LENGTH == 12.0 and base.vehicle.WIDTH == 2.55
    assert env.action_space.shape == (1,)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    obs, _, _, _, info = env.step(zero())
    assert set(BUSDECEL_INFO) <= set(info)
    assert {"lateral_accel", "curvature", "combined_accel", "rewards"} <= set(info)


def test_same_seed_same_episode() -> None:
    env = gym.make("BusTraffic-v0", config={"traffic": {"brake_rate": 0.5}})
    rng = np.random.default_rng(3)
    actions = rng.uniform(-0.3, 0.3, size=(150, 1)).astype(np.float32)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=11)
        trace = [obs]
        for a in actions:
            obs, r, te, tr, _ = env.step(a)
            trace.append(np.append(obs, r))
            if te or tr:
                break
        runs.append(np.concatenate(trace))
    assert np.array_equal(runs[0], runs[1])


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.0, 1.0))
def test_observations_in_space_and_times_exact(seed: int, scale: float) -> None:
    env = gym.make("BusTraffic-v0", config={"obstacles": {"rate": 0.2},
                                            "pedestrians": {"per_km": 20.0,
                                                            "step_in_probability": 0.5}})
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    view = env.unwrapped.observation_view
    for k in range(1, 61):
        obs, _, te, tr, info = env.step(rng.uniform(-scale, scale, size=1).astype(np.float32))
        assert env.observation_space.contains(obs), view.decode(obs)
        assert info["time"] == pytest.approx(0.1 * k)
        assert math.isfinite(info["lateral_accel"])
        if te or tr:
            break


# ------------------------------------------------------------------ rendering
@pytest.mark.parametrize("mode", ["rgb_array", "human"])
def test_render_through_highway_env_viewer(mode: str) -> None:
    env = gym.make("BusTraffic-v0", config={"screen_width": 320, "screen_height": 160},
                   render_mode=mode)
    env.reset(seed=0)
    for _ in range(5):
        env.step(zero())
    image = env.render()
    if mode == "human":
        assert image is None
        assert env.unwrapped.viewer is not None
    else:
        assert image.shape == (160, 320, 3) and image.dtype == np.uint8
        colours = np.unique(image.reshape(-1, 3), axis=0)
        assert len(colours) > 3 and image.std() > 1.0
        bus = np.array(env.unwrapped.vehicle.color)
        assert np.any(np.all(image == bus, axis=-1)), "the bus is drawn"
    env.close()


# ------------------------------------------------------------------ LexMPC in traffic
def test_lexmpc_survives_hard_braking_and_cut_in() -> None:
    env = gym.make("BusTraffic-v0")
    mpc = LexMPC("strict", env=env)
    view = env.unwrapped.observation_view
    seen = []

    def policy(obs: np.ndarray) -> np.ndarray:
        seen.append(view.decode(obs))
        return mpc.predict(obs)[0]

    infos = run(env, policy, scenario="brake-cutin", time_limit=25.0)
    events = env.unwrapped.traffic_events
    kinds = [e["kind"] for e in events]
    assert kinds.count("hard_brake") == 1 and kinds.count("cut_in") == 1
    brake = next(e for e in events if e["kind"] == "hard_brake")
    assert brake["decel"] == 6.0
    cut = next(e for e in events if e["kind"] == "cut_in")["time"]
    assert not any(i["collision"] for i in infos)
    assert len(infos) == 250 and not infos[-1]["crashed"]
    assert max(abs(i["accel"]) for i in infos) <= A_MAX + 1e-6
    # the bus really had to react: it braked for the lead and saw the cut-in car close
    assert min(i["accel"] for i in infos) < -0.5
    after = [o for o in seen if o["time"] > cut + 0.5 and o["obstacle_is_vehicle"] > 0.5]
    assert after and min(o["obstacle_distance"] for o in after) < 15.0
    # the same traffic hits a bus that does not react
    assert run(env, lambda obs: zero(), scenario="brake-cutin", time_limit=25.0)[-1]["collision"]


def test_lexmpc_keeps_lateral_acceleration_below_comfort_on_a_curve() -> None:
    env = gym.make("BusTraffic-v0", config={"road": CURVE_ROAD})
    base = env.unwrapped
    frame = base.frame
    mpc = LexMPC("strict", env=env)
    planned: list[float] = []

    def policy(obs: np.ndarray) -> np.ndarray:
        n = mpc.replans
        action = mpc.predict(obs)[0]
        if mpc.replans > n:  # a new plan from here: check it on the real road
            s_c = base.vehicle.s_centre
            lat = planned_lateral_accel(mpc.last_plan,
                                        lambda x: np.vectorize(frame.curvature_at)(s_c + x))
            planned.append(float(np.max(np.abs(lat))))
        return action

    infos = run(env, policy, scenario="curve", time_limit=25.0)
    assert max(abs(i["curvature"]) for i in infos) == pytest.approx(1 / 40.0)
    assert max(abs(i["lateral_accel"]) for i in infos) <= A_C
    # speed and comfort bounds hold at the plan's half points; in between a few mm/s^2 more
    assert max(i["combined_accel"] for i in infos) <= A_C + 0.05
    assert planned and max(planned) <= A_C
    assert not any(i["collision"] for i in infos)
    # without the curve limits the same road throws the passengers sideways
    fast = run(env, lambda obs: zero(), scenario="curve", time_limit=25.0)
    assert max(abs(i["lateral_accel"]) for i in fast) > 2.0 * A_C
    assert max(i["comfort_excess"] for i in fast) > 1.0


def test_curvature_fields_change_nothing_for_busdecel_plans() -> None:
    # two planners with the same history: a warm-started solver's round-off depends on it
    mpc, twin = LexMPC("strict"), LexMPC("strict")
    flat = CurvePreview.from_values(np.arange(0.0, 101.0, 10.0), np.zeros(11))
    for kw in ({}, {"obstacle": 25.0}, {"first_interval": 0.3, "obstacle": 40.0}):
        a = mpc.plan(11.11, 0.0, 11.11, **kw)
        b = twin.plan(11.11, 0.0, 11.11, curvature=flat, **kw)
        assert np.array_equal(a.accel, b.accel) and a.status == b.status
        # ... which is why add_curve_limits skips a straight preview: nothing else changes
        assert flat.cruise_speed(11.11, a.speed[0], mpc.params) == 11.11
        assert flat.advisory_speed(11.11, mpc.params) == 11.11
        assert flat.admits(b, 0.3)


@settings(max_examples=60, deadline=None)
@given(curv=st.lists(st.floats(0.0, 0.05), min_size=3, max_size=12),
       v0=st.floats(0.0, 13.0), a0=st.floats(-3.0, 1.5), first=st.floats(0.05, 1.0))
def test_point_bounds_are_conservative_or_relaxed(curv: list[float], v0: float, a0: float,
                                                  first: float) -> None:
    p = BusParams()
    preview = CurvePreview.from_values(10.0 * np.arange(len(curv)), curv, p)
    times = np.concatenate([[0.0], np.cumsum([first] + [1.0] * 12)])
    bound = preview.point_bounds(times, v0, a0, p)
    K = len(times) - 1
    t_pts = np.concatenate([times[1:K], 0.5 * (times[:-1] + times[1:])])
    floor = _floor(times, v0, a0, p)
    assert bound.shape == (2 * K - 1,)
    assert np.all(bound >= floor - 1e-9)  # never asks for more than the relaxed braking
    v_up = max(v0, p.max_speed)
    for i, t in enumerate(t_pts):
        # every bin the bus centre can have reached by then (it never reverses)
        k_max = preview.curvature[preview.starts <= v_up * t].max(initial=0.0)
        if bound[i] > floor[i] + 1e-9 and k_max > 0.0:
            assert bound[i] ** 2 * k_max <= preview.lateral_accel * (1 + 1e-9)


def _floor(times: np.ndarray, v0: float, a0: float, p: BusParams) -> np.ndarray:
    """The relaxed braking profile's speeds at the half points (reference, by integration)."""
    K = len(times) - 1
    out = []
    target, jerk = -0.8 * p.comfort_accel, p.comfort_accel / p.T

    def accel(t: float) -> float:
        return a0 + float(np.clip(target - a0, -jerk * t, jerk * t))

    pts = list(times[1:K]) + list(0.5 * (times[:-1] + times[1:]))
    for t_end in pts:
        # exact for the piecewise-linear interpolation of the grid accelerations
        k = int(np.searchsorted(times, t_end, side="right") - 1)
        v = v0
        for j in range(k):
            v += 0.5 * (times[j + 1] - times[j]) * (accel(times[j]) + accel(times[j + 1]))
        tau = t_end - times[k]
        if tau > 0.0:
            h = times[k + 1] - times[k]
            a1, a2 = accel(times[k]), accel(times[k + 1])
            v += a1 * tau + 0.5 * (a2 - a1) / h * tau * tau
        out.append(max(v, 0.0))
    return np.array(out)


def test_weighted_mpc_drives_bustraffic_with_advisory_speed() -> None:
    from lexbus.controllers.weighted import WeightedMPC

    env = gym.make("BusTraffic-v0", config={"road": CURVE_ROAD})
    mpc = WeightedMPC(env=env)
    infos = run(env, lambda obs: mpc.predict(obs)[0], scenario="curve", time_limit=25.0)
    assert not any(i["collision"] for i in infos)
    assert max(abs(i["lateral_accel"]) for i in infos) <= A_C


# ------------------------------------------------------------------ road and config
def test_road_network_is_continuous_and_measured_along_the_bus_lane() -> None:
    frame = RouteFrame(parse_road(CURVE_ROAD), lanes=2, lane_width=4.0)
    segs = frame.segments
    for a, b in zip(segs, segs[1:], strict=False):
        assert np.allclose(a.lane.position(a.length, 0.0), b.lane.position(0.0, 0.0))
    arc = 40.0 * math.pi / 2 + 16.0  # each transition turns half as much as its arc length
    assert frame.length == pytest.approx(100.0 + arc + 80.0)
    assert frame.curvature_at(100.0 + arc / 2) == pytest.approx(-1 / 40.0)  # right turn
    assert frame.curvature_at(100.0 + 1.0) == pytest.approx(-1 / 40.0 / 8)  # first step
    for s in (10.0, 100.0 + arc / 2, 100.0 + arc + 40.0):
        s2, lat, _ = frame.project(frame.position(s, -4.0), frame.segment_at(s))
        assert s2 == pytest.approx(s) and lat == pytest.approx(-4.0)


@pytest.mark.parametrize(("config", "match"), [
    ({"bogus": 1}, "bogus"),
    ({"traffic": {"lead_gapp": [1, 2]}}, "traffic.lead_gapp"),
    ({"traffic": {"lane_followers": [0.5, 1]}}, "lane_followers"),
    ({"road": [{"type": "curve", "radius": 20.0, "angle": 10.0, "turn": "left"}]}, "angle"),
    ({"road": [{"type": "straight", "length": 100.0, "width": 3}]}, "width"),
    ({"road": [{"type": "loop", "length": 10.0}]}, "type"),
    ({"road": [{"type": "straight", "length": 20.0}]}, "too short"),
    ({"lanes": 0}, "lanes"),
    ({"lane_width": 2.0}, "lane_width"),
    ({"simulation_frequency": 15}, "simulation_frequency"),
    ({"policy_frequency": 5}, "policy_frequency"),
    ({"curvature_preview": [0, 20, 10]}, "curvature_preview"),
    ({"passengers": {"cnt": 3}}, "passengers.cnt"),
    ({"screen_width": 4}, "screen_width"),
    ({"scenario": "nope"}, "scenario"),
])
def test_config_errors_name_the_key(config: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BusTrafficEnv(config=config)


def test_reset_options_validated_and_substeps_exact() -> None:
    env = BusTrafficEnv(config={"simulation_frequency": 20})
    with pytest.raises(ValueError, match="colour"):
        env.reset(seed=0, options={"colour": "red"})
    with pytest.raises(ValueError, match="scenario"):
        env.reset(seed=0, options={"scenario": "paper-fig4"})
    obs, _ = env.reset(seed=0, options={"scenario": "curve"})
    assert env.dynamics.dt == pytest.approx(0.05)
    for _ in range(10):
        obs, *_ , info = env.step(np.array([0.5], dtype=np.float32))
    # two exact 0.05 s substeps per 0.1 s step: same motion as BusDecel-v0's dynamics
    from lexbus.bus_env.dynamics import LongitudinalDynamics

    ref = LongitudinalDynamics(env.limits, env.actuator, 0.1)
    ref.reset(0.0, 11.11)
    for _ in range(10):
        ref.step(5.0)
    assert info["position"] == pytest.approx(ref.position, abs=1e-9)
    assert info["speed"] == pytest.approx(ref.speed, abs=1e-9)


# ------------------------------------------------------------------ video and benchmark
def test_video_of_an_episode(tmp_path) -> None:
    pytest.importorskip("moviepy")
    from lexbus.evaluation.video import record_episode

    result = record_episode("BusTraffic-v0", tmp_path / "videos", "zero", seed=0, scenario="curve",
                            time_limit=1.0, config={"screen_width": 160, "screen_height": 96})
    assert result["frames"] == 11 and result["fps"] == 10
    assert os.path.getsize(result["path"]) > 0


def test_traffic_benchmark_times_both_kinds_of_action_space() -> None:
    from lexbus.evaluation.perf_traffic import timed_steps

    r = timed_steps("BusTraffic-v0", 20, repeats=1)
    assert r["steps_per_s"] > 0.0 and r["step_s"] == pytest.approx(0.1)
    r = timed_steps("highway-fast-v0", 2, repeats=1)
    assert r["steps_per_s"] > 0.0 and r["step_s"] == pytest.approx(1.0)


# ------------------------------------------------------------------ traffic cars' float laws
def _reference_act(car, action=None) -> None:
    """TrafficCar.act through highway-env's own IDMVehicle.act (NumPy scalars)."""
    from highway_env.vehicle.behavior import IDMVehicle

    if car.crashed:
        return
    car._events()
    IDMVehicle.act(car)
    if car.braking:
        car.action["acceleration"] = min(float(car.action["acceleration"]), -car.brake_decel)


def _reference_step(car, dt: float) -> None:
    """TrafficCar.step through highway-env's own IDMVehicle.step (NumPy kinematics)."""
    from highway_env.vehicle.behavior import IDMVehicle

    a = float(car.action.get("acceleration", 0.0))
    if car.speed + a * dt < 0.0:
        a = -car.speed / dt
    car.action["acceleration"] = a
    IDMVehicle.step(car, dt)
    car.speed = max(car.speed, 0.0)
    car.accel = float(car.action["acceleration"])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), dspeed=st.floats(-8.0, 8.0), dheading=st.floats(-0.6, 0.6),
       dlat=st.floats(-2.0, 2.0))
def test_traffic_car_float_laws_equal_highway_env(seed: int, dspeed: float, dheading: float,
                                                  dlat: float) -> None:
    """TrafficCar's steering, IDM and desired gap in floats are highway-env's formulas."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import ControlledVehicle

    from lexbus.bus_env.traffic_vehicles import TrafficCar

    env = gym.make("BusTraffic-v0").unwrapped
    env.reset(seed=seed)
    cars = [v for v in env.road.vehicles if isinstance(v, TrafficCar)]
    assume(cars)  # light random traffic may have none
    bus = env.road.bus
    for car in cars:
        car.speed = max(car.speed + dspeed, 0.0)
        car.heading += dheading
        car.position = car.position + np.array([0.0, dlat])
        for lane in (car.lane_index, car.target_lane_index):
            assert car.steering_control(lane) == pytest.approx(
                ControlledVehicle.steering_control(car, lane), rel=1e-12, abs=1e-12)
        for ego, front in ((car, bus), (bus, car), (car, cars[0]), (car, None)):
            if front is not None and front is not ego:
                assert car.desired_gap(ego, front) == pytest.approx(
                    IDMVehicle.desired_gap(car, ego, front), rel=1e-12, abs=1e-12)
            # (highway-env's acceleration calls self.desired_gap, i.e. the float one, which
            # the lines above compare with highway-env's)
            assert car.acceleration(ego, front) == pytest.approx(
                IDMVehicle.acceleration(car, ego, front), rel=1e-12, abs=1e-12)


def test_traffic_episode_equals_highway_env_laws(monkeypatch) -> None:
    """A whole episode with the float laws follows the one with highway-env's own."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import ControlledVehicle

    from lexbus.bus_env.traffic_vehicles import BusVehicle, TrafficCar

    def episode() -> tuple[list[dict], list[np.ndarray]]:
        infos, cars = [], []
        for options in ({"scenario": "brake-cutin"}, {}):  # cut-in, hard braking; random
            env = gym.make("BusTraffic-v0", config={"time_limit": 20.0})
            infos += run(env, lambda obs: np.array([-0.05], dtype=np.float32), seed=3,
                         **options)
            cars += [np.r_[v.position, v.heading, v.speed, v.lateral if v is env.unwrapped.road.bus
                           else 0.0] for v in env.unwrapped.road.vehicles]
        return infos, cars

    fast_infos, fast_cars = episode()
    monkeypatch.setattr(TrafficCar, "act", _reference_act)
    monkeypatch.setattr(TrafficCar, "step", _reference_step)
    monkeypatch.setattr(BusVehicle, "steering_control", ControlledVehicle.steering_control)
    monkeypatch.setattr(TrafficCar, "steering_control", ControlledVehicle.steering_control)
    monkeypatch.setattr(TrafficCar, "acceleration", IDMVehicle.acceleration)
    monkeypatch.setattr(TrafficCar, "desired_gap", IDMVehicle.desired_gap)
    ref_infos, ref_cars = episode()
    assert len(fast_infos) == len(ref_infos) and len(fast_cars) == len(ref_cars) > 0
    for a, b in zip(fast_cars, ref_cars, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    for key in ("speed", "accel", "position", "collision"):
        np.testing.assert_allclose([i[key] for i in fast_infos], [i[key] for i in ref_infos],
                                   rtol=1e-9, atol=1e-9)
