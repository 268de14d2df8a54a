"""Drawing of ``BusDecel-v0`` through highway-env's ``EnvViewer`` (``BusDecelEnv`` imports
this module on the first render only: importing highway-env imports pygame).

``BusDecel-v0`` has no highway-env road of its own, so :class:`HighwayScene` mirrors its world
(:class:`lexbus.bus_env.scenario.World`) on a straight one-lane highway-env road with a sidewalk, in
what ``EnvViewer`` reads from an env (``config``, ``road``, ``vehicle``, ``observation_type``,
``action_type``): the route runs along +x (m), the lane centre is y = 0, the sidewalk is below
it (y > 0 is down on screen).

- the bus: a green 12 m x 2.55 m vehicle (``BusParams.length`` x :data:`BUS_WIDTH`), its front
  at the bus position; the lead vehicle: a blue vehicle (red once touched), its rear at the
  lead's position;
- static objects in the lane: highway-env ``Obstacle`` objects (yellow, red once touched);
- people: orange :data:`PERSON_SIZE` m squares: on the sidewalk while waiting, crossing to the
  kerb while walking; people in the lane (obstacles that are persons, pedestrians who stepped
  in) in magenta until they leave;
- stop lines across the lane: traffic lights coloured by their state (green / amber / red),
  unserved bus stops in blue with a blue sign on the sidewalk, the terminal in white.

The road is built once per episode (when ``env.scenario`` is a new world) and only positions and
colours change at each :meth:`HighwayScene.update`. Works headless with ``SDL_VIDEODRIVER=dummy``
(``EnvViewer`` draws nothing then unless told to: :class:`HighwayRenderer` re-enables it, as
``BusTraffic-v0`` does).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from lexbus.bus_env.scenario import AMBER, GREEN, RED

#: Bus width (m); its length is ``BusParams.length`` (12 m).
BUS_WIDTH = 2.55
#: Lane and sidewalk widths (m).
LANE_WIDTH = 4.0
SIDEWALK_WIDTH = 3.0
#: Side of the square drawn for a person (m) and of a static object (m).
PERSON_SIZE = 1.5
OBJECT_SIZE = 1.5
#: Thickness (m, along the road) of a stop-line marker.
LINE_THICKNESS = 0.8

# Colours (RGB). Saturated ones: highway-env draws a vehicle's "headlights" in a lightened
# colour, which leaves a fully saturated colour unchanged.
BUS_COLOR = (50, 200, 0)
LEAD_COLOR = (100, 200, 255)
HIT_COLOR = (255, 100, 100)
PERSON_COLOR = (255, 128, 0)
PERSON_IN_LANE_COLOR = (255, 0, 255)
LIGHT_COLORS = {GREEN: (0, 255, 0), AMBER: (255, 255, 0), RED: (255, 0, 0)}
STOP_COLOR = (0, 0, 255)
TERMINAL_COLOR = (255, 255, 255)
#: Where a person stands (y, m): the sidewalk's middle, the kerb, in the lane.
_Y_WAITING = LANE_WIDTH / 2 + SIDEWALK_WIDTH / 2
_Y_KERB = LANE_WIDTH / 2
_Y_IN_LANE = LANE_WIDTH / 4


class Marker(Vehicle):
    """A coloured rectangle drawn by highway-env's vehicle graphics (``color``; no tyres:
    highway-env draws them for plain ``Vehicle`` instances only)."""


class HighwayScene:
    """The BusDecel-v0 world as highway-env road, objects and vehicles (``EnvViewer``'s env).

    Args:
        width, height: image size (px).
        view_behind, view_ahead: metres shown behind and ahead of the bus front.
        frequency: env steps per second (1 / dt), highway-env's simulation and policy frequency.
        human: a window (``EnvViewer`` not offscreen, real-time ticking) instead of an image.
    """

    def __init__(self, width: int, height: int, view_behind: float, view_ahead: float,
                 frequency: float, human: bool = False) -> None:
        span = view_behind + view_ahead
        if not span > 0.0:
            raise ValueError(f"view_behind + view_ahead must be > 0 m, got {span!r}")
        self.width, self.height = width, height
        self.view_behind, self.view_ahead = view_behind, view_ahead
        self.config: dict[str, Any] = {
            "screen_width": width,
            "screen_height": height,
            "scaling": width / span,
            # set per episode from the bus length (the window centres on the bus centre)
            "centering_position": [view_behind / span, 0.5],
            "offscreen_rendering": not human,
            "real_time_rendering": human,
            "show_trajectories": False,
            "render_agent": True,
            "simulation_frequency": frequency,
            "policy_frequency": frequency,
        }
        self.road: Any = None
        self.vehicle: Any = None
        self.observation_type: Any = None
        self.action_type: Any = None
        self.world: Any = None
        self._static: list[Any] = []
        self._lights: list[tuple[Any, Any]] = []
        self._stops: list[tuple[Any, Any, Any]] = []
        self._terminal: Any = None
        self._lead: Any = None
        self._obstacles: dict[int, tuple[Any, Any]] = {}
        self._people: list[tuple[Any, Any]] = []
        self.closed = False

    # ------------------------------------------------------------------ building
    def build(self, world: Any, bus_length: float) -> None:
        """A fresh road for ``world`` (a :class:`lexbus.bus_env.scenario.World`): lane, sidewalk,
        stop lines, bus stops, terminal, people, the bus and (if any) the lead vehicle."""
        end = world.route_length
        x0 = -self.view_behind - bus_length - 50.0
        x1 = end + self.view_ahead + 50.0
        net = RoadNetwork()
        net.add_lane("start", "terminal",
                     StraightLane([x0, 0.0], [x1, 0.0], width=LANE_WIDTH,
                                  line_types=(LineType.STRIPED, LineType.CONTINUOUS_LINE)))
        net.add_lane("walk_start", "walk_end",
                     StraightLane([x0, _Y_WAITING], [x1, _Y_WAITING], width=SIDEWALK_WIDTH,
                                  line_types=(LineType.NONE, LineType.CONTINUOUS_LINE),
                                  forbidden=True))
        road = Road(network=net, vehicles=[], road_objects=[])
        self.road, self.world = road, world

        def marker(x: float, y: float, length: float, width: float, color: tuple[int, ...],
                   heading: float = 0.0) -> Any:
            m = Marker(road, [x, y], heading)
            m.LENGTH, m.WIDTH, m.color = length, width, color
            return m

        across = math.pi / 2  # a stop line: LANE_WIDTH long across the road
        self._lights = [(light, marker(light.position, 0.0, LANE_WIDTH, LINE_THICKNESS,
                                       LIGHT_COLORS[GREEN], across))
                        for light in world.lights]
        self._stops = [(stop,
                        marker(stop.position, 0.0, LANE_WIDTH, LINE_THICKNESS, STOP_COLOR,
                               across),
                        marker(stop.position, _Y_WAITING, 1.5, 1.5, STOP_COLOR))
                       for stop in world.bus_stops]
        self._terminal = marker(end, 0.0, LANE_WIDTH, LINE_THICKNESS, TERMINAL_COLOR, across)
        self._people = [(p, marker(p.position + PERSON_SIZE / 2, _Y_WAITING, PERSON_SIZE,
                                   PERSON_SIZE, PERSON_COLOR))
                        for p in world.pedestrians]
        self._obstacles = {}
        bus = Vehicle(road, [-bus_length / 2, 0.0])
        bus.LENGTH, bus.WIDTH, bus.color = bus_length, BUS_WIDTH, BUS_COLOR
        self.vehicle = bus
        self._lead = None
        if world.lead is not None:
            lead = Vehicle(road, [world.lead.position + world.lead.length / 2, 0.0])
            lead.LENGTH, lead.color = world.lead.length, LEAD_COLOR
            self._lead = lead
        span = self.view_behind + self.view_ahead
        # the window is centred on the bus centre; put its front view_behind m from the left
        self.config["centering_position"] = [(self.view_behind - bus_length / 2) / span, 0.5]

    # ------------------------------------------------------------------ updating
    def update(self, env: Any) -> None:
        """Sync with ``env`` (a ``BusDecelEnv`` after reset): rebuild the road for a new world,
        then move the bus, the lead vehicle and the people, recolour the lights."""
        world = env.scenario
        if world is None:
            raise RuntimeError("call reset() before render()")
        length = float(env.params.length)
        if world is not self.world:
            self.build(world, length)
        t = float(env._time)
        x_bus = float(env.dynamics.position)
        bus = self.vehicle
        bus.position[0] = x_bus - length / 2
        bus.speed = float(env.dynamics.speed)
        vehicles = [bus]
        if self._lead is not None and world.lead is not None:
            lead = self._lead
            lead.position[0] = world.lead.position + world.lead.length / 2
            lead.speed = float(world.lead.speed)
            lead.color = HIT_COLOR if world.lead.position <= x_bus else LEAD_COLOR
            vehicles.append(lead)
        markers = []
        for light, m in self._lights:
            m.color = LIGHT_COLORS[light.state(t)[0]]
            markers.append(m)
        for stop, line, sign in self._stops:
            if not (stop.served or stop.missed):
                markers += (line, sign)
        markers.append(self._terminal)
        for p, m in self._people:
            if p.state == "waiting":
                m.position[1] = _Y_WAITING
            elif p.state == "walking":
                done = (t - p.start_time) / p.time_to_step_in if p.time_to_step_in > 0 else 1.0
                m.position[1] = _Y_WAITING + (_Y_KERB - _Y_WAITING) * min(1.0, max(0.0, done))
            else:  # in the lane (drawn with the obstacles) or gone
                continue
            markers.append(m)
        # obstacles come and go: keep the drawn object of each one still there
        kept: dict[int, tuple[Any, Any]] = {}
        objects = []
        for o in world.obstacles:
            entry = self._obstacles.get(id(o))
            if entry is None or entry[0] is not o:
                if o.kind == "object":
                    d = Obstacle(self.road, [o.position + OBJECT_SIZE / 2, 0.0])
                    d.LENGTH = d.WIDTH = OBJECT_SIZE
                else:
                    y = _Y_IN_LANE if o.kind == "pedestrian" else 0.0
                    d = Marker(self.road, [o.position + PERSON_SIZE / 2, y])
                    d.LENGTH = d.WIDTH = PERSON_SIZE
                    d.color = PERSON_IN_LANE_COLOR
                entry = (o, d)
            kept[id(o)] = entry
            drawn = entry[1]
            drawn.position[0] = o.position + drawn.LENGTH / 2
            drawn.crashed = o.position <= x_bus
            if o.kind == "object":
                objects.append(drawn)
            else:
                markers.append(drawn)
        self._obstacles = kept
        self.road.objects = objects
        # markers first: the bus and the lead vehicle are drawn over the lines
        self.road.vehicles = markers + vehicles

    def close(self) -> None:
        """``EnvViewer`` calls this when the window is closed."""
        self.closed = True


class HighwayRenderer:
    """``BusDecelEnv``'s renderer through highway-env's ``EnvViewer`` (same interface as
    :class:`lexbus.bus_env.render.BusRenderer`: ``draw(env)`` and ``close()``).

    ``draw`` returns the H x W x 3 uint8 image (``rgb_array``) or None after showing it in the
    window (``human``, at ``fps`` frames per second).
    """

    def __init__(self, width: int, height: int, view_behind: float, view_ahead: float,
                 human: bool = False, fps: int = 10) -> None:
        if not human:
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        self.human = human
        self.scene = HighwayScene(width, height, view_behind, view_ahead, float(fps), human)
        self.viewer: Any = None

    def draw(self, env: Any) -> np.ndarray | None:
        self.scene.update(env)
        if self.viewer is None:
            self.viewer = EnvViewer(self.scene)
            # highway-env skips drawing when SDL_VIDEODRIVER=dummy; offscreen drawing works
            self.viewer.enabled = True
            if self.human:
                import pygame

                pygame.display.set_caption("BusDecel-v0")
        self.viewer.display()
        if not self.viewer.offscreen:
            self.viewer.handle_events()
        if self.human:
            return None
        return np.ascontiguousarray(self.viewer.get_image(), dtype=np.uint8)

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None
