"""BusDecel-v0 rendered through highway-env's EnvViewer (bus_env.render_highway)."""

from __future__ import annotations

import os
from types import SimpleNamespace

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import lexbus  # noqa: E402,F401  (registers BusDecel-v0)
from lexbus.bus_env.params import BusParams  # noqa: E402
from lexbus.bus_env.render_highway import (  # noqa: E402
    _Y_KERB,
    _Y_WAITING,
    BUS_COLOR,
    LIGHT_COLORS,
    PERSON_COLOR,
    PERSON_IN_LANE_COLOR,
    STOP_COLOR,
    HighwayScene,
)
from lexbus.bus_env.scenario import GREEN, RED, Obstacle, Pedestrian, World  # noqa: E402

W, H, BEHIND, AHEAD = 400, 160, 20.0, 80.0
SCALE = W / (BEHIND + AHEAD)  # px/m
RENDER = {"width": W, "height": H, "view_behind": BEHIND, "view_ahead": AHEAD}
QUIET = {  # nothing spawns unless a test asks for it
    "obstacles": {"rate": 0.0}, "lead_vehicles": {"probability": 0.0},
    "lights": {"per_km": 0.0}, "pedestrians": {"per_km": 0.0}, "bus_stops": {"per_km": 0.0},
    "passengers": None,
}
OBJECT_COLOR = (200, 200, 0)  # highway-env's Obstacle (RoadObjectGraphics.YELLOW)


def make(mode: str = "rgb_array", **config: object) -> gym.Env:
    cfg = {**QUIET, "render": dict(RENDER), **config}
    return gym.make("BusDecel-v0", render_mode=mode, config=cfg)


def mask(img: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.all(img == np.array(color, dtype=np.uint8), axis=-1)


def columns(img: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.nonzero(mask(img, color).any(axis=0))[0]


def rows(img: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.nonzero(mask(img, color).any(axis=1))[0]


def px(x: float, x_bus: float = 0.0) -> float:
    """Image column of route position x (m) with the bus front at x_bus."""
    return (x - (x_bus - BEHIND)) * SCALE


@pytest.mark.parametrize("viewer", ["highway-env", "pygame"])
def test_rgb_array_has_the_configured_size_for_both_viewers(viewer: str) -> None:
    env = make(render={**RENDER, "viewer": viewer})
    env.reset(seed=0, options={"scenario": "paper-fig4"})
    img = env.render()
    assert isinstance(img, np.ndarray) and img.shape == (H, W, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 4
    env.close()


def test_highway_env_is_the_default_viewer_and_bad_viewer_is_rejected() -> None:
    from lexbus.bus_env.render_highway import HighwayRenderer

    env = make()
    env.reset(seed=0)
    env.render()
    assert isinstance(env.unwrapped._renderer, HighwayRenderer)
    env.close()
    with pytest.raises(ValueError, match="render.viewer"):
        make(render={"viewer": "opengl"})


def test_bus_and_person_are_drawn_where_they_are() -> None:
    env = make()
    env.reset(seed=0, options={"scenario": "paper-fig4"})  # a person 30 m ahead, in the lane
    img = env.render()
    bus = columns(img, BUS_COLOR)
    length = env.unwrapped.params.length
    assert abs(bus.min() - px(-length)) <= 2 and abs(bus.max() - px(0.0)) <= 2
    person = env.unwrapped.scenario.obstacles[0].position
    cols = columns(img, PERSON_IN_LANE_COLOR)
    assert cols.size > 0 and abs(cols.min() - px(person)) <= 2
    assert abs(rows(img, PERSON_IN_LANE_COLOR).mean() - H / 2) < 2.0 * SCALE  # in the lane
    # 1 s later at 11.11 m/s the bus is in the same place on screen, the person 11 m closer
    for _ in range(10):
        env.step(np.zeros(1, dtype=np.float32))
    x_bus = env.unwrapped.dynamics.position
    img2 = env.render()
    assert abs(columns(img2, BUS_COLOR).max() - px(0.0)) <= 2
    assert abs(columns(img2, PERSON_IN_LANE_COLOR).min() - px(person, x_bus)) <= 2
    assert columns(img2, PERSON_IN_LANE_COLOR).min() < cols.min() - 10
    env.close()


def test_reset_to_another_named_scenario_rebuilds_the_road() -> None:
    env = make()
    env.reset(options={"scenario": "paper-fig5"})  # an object 20 m ahead
    img5 = env.render()
    assert abs(columns(img5, OBJECT_COLOR).min() - px(20.0)) <= 2
    assert not mask(img5, PERSON_IN_LANE_COLOR).any()
    road5 = env.unwrapped._renderer.scene.road
    env.reset(options={"scenario": "paper-fig4"})
    img4 = env.render()
    assert env.unwrapped._renderer.scene.road is not road5
    assert not mask(img4, OBJECT_COLOR).any() and mask(img4, PERSON_IN_LANE_COLOR).any()
    env.reset(options={"scenario": "paper-fig3"})  # red light 35 m ahead for 30 s
    img3 = env.render()
    red = columns(img3, LIGHT_COLORS[RED])
    assert red.size > 0 and abs(red.mean() - px(35.0)) <= 3
    assert not mask(img3, LIGHT_COLORS[GREEN]).any()
    env.close()


def test_image_changes_when_an_obstacle_appears() -> None:
    env = make(obstacles={"rate": 2.0, "distance": [30.0, 60.0], "clear_time": [1e3, 1e3],
                          "person_probability": 0.0})
    env.reset(seed=5)
    world = env.unwrapped.scenario
    before = env.render()
    assert not world.obstacles and not mask(before, OBJECT_COLOR).any()
    for _ in range(100):
        env.step(np.zeros(1, dtype=np.float32))
        if world.obstacles:
            break
    assert world.obstacles, "no obstacle appeared in 10 s at 2/s"
    after = env.render()
    x_bus = env.unwrapped.dynamics.position
    cols = columns(after, OBJECT_COLOR)
    assert cols.size > 0 and abs(cols.min() - px(world.obstacles[0].position, x_bus)) <= 2
    env.close()


def test_pedestrians_stops_and_lights_of_a_busy_world_are_drawn() -> None:
    env = make(route_length=300.0, lights={"per_km": 40.0, "min_distance": 10.0},
               pedestrians={"per_km": 60.0, "min_distance": 5.0},
               bus_stops={"per_km": 40.0, "min_distance": 5.0})
    env.reset(seed=2)
    world = env.unwrapped.scenario
    img = env.render()
    visible = [p for p in world.pedestrians if 0 <= px(p.position) < W - 2]
    assert visible and mask(img, PERSON_COLOR).any()
    # waiting people stand on the sidewalk, below the lane
    assert rows(img, PERSON_COLOR).min() > H / 2 + 1.5 * SCALE
    stops = [px(s.position) for s in world.bus_stops if 0 <= px(s.position) < W - 2]
    lights = [px(light.position) for light in world.lights if 0 <= px(light.position) < W - 2]
    assert stops and lights  # this seed has both in view
    assert abs(columns(img, STOP_COLOR).min() - stops[0]) <= 3
    lit = np.concatenate([columns(img, c) for c in LIGHT_COLORS.values()])
    assert all(np.abs(lit - x).min() <= 3 for x in lights)
    env.close()


def test_scene_moves_walking_pedestrians_to_the_kerb_and_into_the_lane() -> None:
    ped = Pedestrian(40.0, time_to_step_in=2.0, steps_in=True, trigger_distance=100.0)
    world = World("test", 300.0, 100.0, 1.0, pedestrians=[ped])
    env = SimpleNamespace(scenario=world, params=BusParams(), _time=0.0,
                          dynamics=SimpleNamespace(position=0.0, speed=10.0))
    scene = HighwayScene(W, H, BEHIND, AHEAD, frequency=10.0)
    scene.update(env)
    drawn = [v for v in scene.road.vehicles if v.color == PERSON_COLOR]
    assert len(drawn) == 1 and drawn[0].position[1] == pytest.approx(_Y_WAITING)
    ped.state, ped.start_time = "walking", 0.0
    env._time = 1.0  # half-way
    scene.update(env)
    assert drawn[0].position[1] == pytest.approx(0.5 * (_Y_WAITING + _Y_KERB))
    ped.state = "in_lane"
    world.obstacles.append(Obstacle(40.0, "pedestrian", 2.0))
    env._time = 2.0
    scene.update(env)
    colors = [v.color for v in scene.road.vehicles]
    assert PERSON_COLOR not in colors and PERSON_IN_LANE_COLOR in colors
    in_lane = next(v for v in scene.road.vehicles if v.color == PERSON_IN_LANE_COLOR)
    assert 0.0 < in_lane.position[1] < _Y_KERB
    road = scene.road
    world.obstacles.clear()
    scene.update(env)  # it left: gone from the drawing, the road is the same one
    assert scene.road is road and PERSON_IN_LANE_COLOR not in [v.color for v in road.vehicles]


def test_human_mode_runs_headless() -> None:
    os.environ["SDL_VIDEODRIVER"] = "dummy"
    env = make("human", obstacles={"rate": 1.0}, lead_vehicles={"probability": 1.0},
               lights={"per_km": 10.0}, pedestrians={"per_km": 20.0})
    env.reset(seed=1)
    for _ in range(3):
        env.step(np.zeros(1, dtype=np.float32))
    assert env.render() is None
    env.close()
