"""Road users of ``BusTraffic-v0``: the bus, highway-env IDM cars, obstacles and pedestrians.

* :class:`BusVehicle` is a highway-env ``ControlledVehicle`` of 12 m x 2.55 m whose longitudinal
  motion is :class:`lexbus.bus_env.dynamics.LongitudinalDynamics` (BusDecel-v0's exact jerk
  dynamics): the distance it covers along its lane in a period is exact; its lateral motion is
  highway-env's steering control (``ControlledVehicle.steering_control``) through highway-env's
  kinematic
  bicycle model, integrated in the lane's frame over the exact distance covered:
  ``d lat = ds sin(psi + beta - theta_lane)``, ``d psi = ds sin(beta) / (L/2)``,
  ``beta = atan(tan(delta) / 2)``.
* :class:`TrafficCar` is highway-env's ``IDMVehicle`` (IDM longitudinal, MOBIL lane changes) that
  finds its lane and neighbours along the route (:class:`lexbus.bus_env.traffic_road.TrafficRoad`),
  never reverses, and can brake hard (scheduled or at random, Poisson in time) and cut into the
  bus lane ahead of the bus.
* :class:`RoadObstacle` (highway-env ``Obstacle``) is a static object in the lane;
  :class:`RoadPedestrian` (a highway-env ``Landmark``, drawn but not solid: the env detects
  contacts with the bus itself) waits on the sidewalk and may step into the lane.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.utils import not_zero
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, Obstacle

_INF = math.inf


def _clip(x: float, lo: float, hi: float) -> float:
    """np.clip for one float."""
    return lo if x < lo else (hi if x > hi else x)


_QUARTER_PI = 0.25 * math.pi
_TWO_PI = 2.0 * math.pi

BUS_COLOR = (50, 200, 0)
CUT_IN_COLOR = (200, 0, 150)
BRAKING_COLOR = (255, 100, 100)


class FloatSteering:
    """highway-env's ``ControlledVehicle.steering_control`` in Python floats.

    highway-env evaluates its vehicle laws with NumPy calls on single floats (np.clip,
    np.power, np.arcsin: ~25 per car and step, 60 % of the traffic simulation's time). This
    mixin and :class:`TrafficCar`'s IDM methods are the same formulas in floats;
    tests/test_traffic.py checks them against highway-env's own methods on random states and
    whole episodes.
    """

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """highway-env's ``ControlledVehicle.steering_control``: lateral position -> lateral
        speed -> heading -> heading rate -> steering angle (rad)."""
        lane = self.road.network.get_lane(target_lane_index)
        lon, lat = lane.local_coordinates(self.position)
        future_heading = lane.heading_at(lon + self.speed * self.TAU_PURSUIT)
        speed = not_zero(self.speed)
        heading_command = math.asin(_clip(-self.KP_LATERAL * lat / speed, -1.0, 1.0))
        heading_ref = future_heading + _clip(heading_command, -_QUARTER_PI, _QUARTER_PI)
        error = ((heading_ref - self.heading) + math.pi) % _TWO_PI - math.pi
        slip = math.asin(_clip(self.LENGTH / 2 / speed * (self.KP_HEADING * error), -1.0, 1.0))
        steer_max = self.MAX_STEERING_ANGLE
        return float(_clip(math.atan(2.0 * math.tan(slip)), -steer_max, steer_max))


class BusVehicle(FloatSteering, ControlledVehicle):
    """The ego bus (see module docstring).

    Attributes:
        dynamics: its :class:`lexbus.bus_env.dynamics.LongitudinalDynamics` (position = distance
            driven since the start, m).
        route_offset: route coordinate of the bus front at the start (m).
        lateral: offset of its centre from the bus lane's centre (m, positive right).
        jerk_command: jerk held over the current period (m/s^3).
        segments: constant-jerk segments of the last simulation step.
    """

    color = BUS_COLOR
    STEERING_MIN_SPEED = 3.0  # m/s, see act()

    def __init__(self, road: Any, dynamics: Any, route_offset: float, length: float,
                 width: float) -> None:
        self.LENGTH = float(length)
        self.WIDTH = float(width)
        self.dynamics = dynamics
        self.route_offset = float(route_offset)
        self.frame = road.frame
        self.lateral = 0.0
        self.jerk_command = 0.0
        self.segments: list[tuple[float, float, float]] = []
        self.crashed_with: Any = None
        s_c = self.s_centre
        super().__init__(road, self.frame.position(s_c), self.frame.heading(s_c),
                         dynamics.speed, target_lane_index=self.frame.lane_index(s_c))
        self.check_collisions = True
        self._track(s_c)

    @property
    def s_front(self) -> float:
        """Route coordinate of the bus front (m)."""
        return self.route_offset + self.dynamics.position

    @property
    def s_centre(self) -> float:
        """Route coordinate of the bus centre (m)."""
        return self.route_offset + self.dynamics.position - 0.5 * self.LENGTH

    def _track(self, s_c: float) -> None:
        frame = self.frame
        seg = frame.segment_at(s_c)
        nodes = frame.segments[seg].nodes
        self.lane_index = (nodes[0], nodes[1], frame.bus_lane)
        self.lane = self.road.network.get_lane(self.lane_index)
        self.road.coords[id(self)] = (s_c, self.lateral, seg)
        if self.road.record_history:
            self.history.appendleft(BusTrailPoint(self))

    def act(self, action: Any = None) -> None:
        """Steer along the bus lane (highway-env's steering control); the longitudinal command
        is the jerk set by the env's action type.

        highway-env's controller divides by the speed (lateral speed to heading, heading rate
        to slip angle); below ``STEERING_MIN_SPEED`` it would saturate the wheel from side to
        side at every step, so it computes the steering for that speed (a gentler command than
        it asks for; the bus moves less than the controller assumes, which is stable).
        """
        self.target_lane_index = self.lane_index
        v = self.speed
        self.speed = max(v, self.STEERING_MIN_SPEED)
        try:
            steering = self.steering_control(self.target_lane_index)
        finally:
            self.speed = v
        self.action = {"steering": steering, "acceleration": self.dynamics.accel}

    def step(self, dt: float) -> None:
        """Advance ``dt`` s: exact longitudinal dynamics, then the lateral bicycle model."""
        dyn = self.dynamics
        if abs(dt - dyn.dt) > 1e-12:
            raise ValueError(f"BusVehicle steps with the dynamics' period {dyn.dt} s, got {dt}")
        s_c0 = self.s_centre
        x0 = dyn.position
        self.segments = dyn.step(self.jerk_command)
        ds = dyn.position - x0
        if ds > 0.0:
            delta = float(self.action.get("steering", 0.0))
            beta = math.atan(0.5 * math.tan(delta))
            theta = self.frame.heading(s_c0)
            self.lateral += ds * math.sin(self.heading + beta - theta)
            self.heading += ds * math.sin(beta) / (0.5 * self.LENGTH)
        self.speed = dyn.speed
        s_c = self.s_centre
        self.position = self.frame.position(s_c, self.lateral)
        self._track(s_c)

    def handle_collisions(self, other: Any, dt: float = 0.0) -> None:
        """highway-env's polygon test, without its constant-velocity look-ahead and impact
        displacement: only bodies that actually overlap are a crash (the env ends the episode)."""
        if other is self or not (self.collidable and other.collidable):
            return
        # highway-env's spherical pre-check (at dt = 0) in scalars: most pairs are far apart,
        # and its NumPy norm costs more than the rest of the test for them.
        p, q = self.position, other.position
        if math.hypot(float(q[0]) - float(p[0]), float(q[1]) - float(p[1])) > (
                self.diagonal + other.diagonal) / 2:
            return
        intersecting, _, _ = self._is_colliding(other, 0.0)
        if intersecting:
            if other.solid:
                self.crashed = True
                other.crashed = True
                if self.crashed_with is None:
                    self.crashed_with = other
            else:
                other.hit = True


class BusTrailPoint:
    """A frozen copy of the bus pose for highway-env's trajectory display."""

    def __init__(self, bus: BusVehicle) -> None:
        self.position = bus.position.copy()
        self.heading = bus.heading
        self.LENGTH, self.WIDTH = bus.LENGTH, bus.WIDTH
        self.color = bus.color
        self.crashed = False


class TrafficCar(FloatSteering, IDMVehicle):
    """A highway-env IDM car that lives on a :class:`lexbus.bus_env.traffic_road.TrafficRoad`.

    Behaviour beyond IDM/MOBIL, all off by default:

    * ``schedule_brake(time, decel, duration)``: brake at ``decel`` (m/s^2) from ``time`` (s)
      for ``duration`` s (or until stopped, then stay), then drive on by IDM;
    * ``brake_rate`` (1/s) with ``brake_decel`` / ``brake_duration`` ranges: such braking events
      at random, Poisson in time, drawn from the road's generator;
    * ``cut_in_gap`` (m): once its rear is this far ahead of the bus front while it drives in
      the lane left of the bus lane, it changes into the bus lane (highway-env's lateral control).

    Events it starts are appended to ``road.events`` as dicts (time, kind, vehicle).
    """

    blocks_lane = True

    def __init__(self, road: Any, position: Any, heading: float = 0.0, speed: float = 0.0,
                 target_lane_index: LaneIndex | None = None, target_speed: float | None = None,
                 route: Any = None, enable_lane_change: bool = True,
                 timer: float | None = None) -> None:
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route,
                         enable_lane_change, timer)
        self.accel = 0.0
        self.braking = False
        self.brake_decel = 0.0
        self.brake_until = -_INF
        self.brake_rate = 0.0
        self.brake_decel_range = (3.0, 6.0)
        self.brake_duration_range = (1.0, 4.0)
        self.next_brake = _INF
        self._scheduled: list[tuple[float, float, float]] = []
        self.cut_in_gap: float | None = None
        self.cut_in_done = False
        self.color: tuple[int, int, int] | None = None
        self._base_color: tuple[int, int, int] | None = None

    # ------------------------------------------------------------------ behaviour set-up
    def schedule_brake(self, time: float, decel: float, duration: float) -> None:
        """Brake at ``decel`` (m/s^2) from ``time`` (s) for ``duration`` (s)."""
        self._scheduled.append((float(time), float(decel), float(duration)))
        self._scheduled.sort()

    def random_braking(self, rate: float, decel: tuple[float, float],
                       duration: tuple[float, float]) -> None:
        """Brake at random, ``rate`` events per second (Poisson), draws from the road's rng."""
        self.brake_rate = float(rate)
        self.brake_decel_range = decel
        self.brake_duration_range = duration
        self.next_brake = (self.road.time + float(self.road.np_random.exponential(1.0 / rate))
                           if rate > 0.0 else _INF)

    def cut_in(self, gap: float) -> None:
        """Cut into the bus lane once the rear is ``gap`` m ahead of the bus front."""
        self.cut_in_gap = float(gap)
        self.enable_lane_change = False
        self.color = self._base_color = CUT_IN_COLOR

    # ------------------------------------------------------------------ route frame
    def on_state_update(self) -> None:
        """Lane and route coordinates from one projection on the route (parallel lanes: the
        closest lane is the one whose centre the lateral offset is nearest to)."""
        road = self.road
        if road is None:
            return
        frame = road.frame
        c = road.coords.get(id(self))
        hint = c[2] if c is not None else frame.segment_of(self.lane_index)
        s, lat, seg = frame.project(self.position, hint)
        road.coords[id(self)] = (s, lat, seg)
        k = int(round(lat / frame.lane_width)) + frame.bus_lane
        k = 0 if k < 0 else (frame.lanes - 1 if k >= frame.lanes else k)
        nodes = frame.segments[seg].nodes
        index = (nodes[0], nodes[1], k)
        if index != self.lane_index:
            self.lane_index = index
            self.lane = road.network.get_lane(index)
        if road.record_history:
            self.history.appendleft(self.create_from(self))

    def lane_distance_to(self, other: Any, lane: Any = None) -> float:
        """Signed distance (m) to another road user along the route."""
        if not other:
            return np.nan
        road = self.road
        mine = road.coords.get(id(self)) or road.locate(self)
        theirs = road.coords.get(id(other)) or road.locate(other)
        return theirs[0] - mine[0]

    # ------------------------------------------------------------------ decisions
    def _events(self) -> None:
        road = self.road
        t = road.time
        if self.braking:
            if t >= self.brake_until - 1e-9:
                self.braking = False
                self.color = self._base_color
        elif self._scheduled and t >= self._scheduled[0][0] - 1e-9:
            _, decel, duration = self._scheduled.pop(0)
            self._start_brake(t, decel, duration)
        elif t >= self.next_brake:
            rng = road.np_random
            lo, hi = self.brake_decel_range
            decel = lo if lo == hi else float(rng.uniform(lo, hi))
            lo, hi = self.brake_duration_range
            duration = lo if lo == hi else float(rng.uniform(lo, hi))
            self._start_brake(t, decel, duration)
            self.next_brake = t + float(rng.exponential(1.0 / self.brake_rate))
        if self.cut_in_gap is not None and not self.cut_in_done and road.bus is not None:
            frame = road.frame
            if self.lane_index[2] == frame.bus_lane - 1:
                s = road.coords[id(self)][0]
                if s - 0.5 * self.LENGTH - road.bus.s_front >= self.cut_in_gap:
                    self.target_lane_index = (self.lane_index[0], self.lane_index[1],
                                              frame.bus_lane)
                    self.cut_in_done = True
                    road.events.append({"time": t, "kind": "cut_in",
                                        "vehicle": road.user_number(self)})

    def _start_brake(self, t: float, decel: float, duration: float) -> None:
        self.braking = True
        self.brake_decel = decel
        self.brake_until = t + duration
        self.color = BRAKING_COLOR
        self.road.events.append({"time": t, "kind": "hard_brake",
                                 "vehicle": self.road.user_number(self),
                                 "decel": decel, "duration": duration})

    def act(self, action: Any = None) -> None:
        """highway-env's ``IDMVehicle.act`` (MOBIL lane changes, lateral control, IDM along
        the current and, while changing lanes, the target lane), in Python floats, then the
        braking events."""
        if self.crashed:
            return
        self._events()
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = self.steering_control(self.target_lane_index)  # within +-MAX_STEERING_ANGLE
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        accel = self.acceleration(self, front, rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            accel = min(accel, self.acceleration(self, front, rear))
        accel = _clip(accel, -self.ACC_MAX, self.ACC_MAX)
        if self.braking:
            accel = min(accel, -self.brake_decel)
        self.action = {"steering": steering, "acceleration": accel}

    def step(self, dt: float) -> None:
        """highway-env's ``IDMVehicle.step`` (timer, then the kinematic bicycle model of
        ``Vehicle.step``) in floats, never reversing."""
        a = float(self.action.get("acceleration", 0.0))
        if self.speed + a * dt < 0.0:  # IDM would reverse: stop instead
            a = -self.speed / dt
        self.action["acceleration"] = a
        self.timer += dt
        self.clip_actions()
        beta = math.atan(1 / 2 * math.tan(self.action["steering"]))
        speed, heading = self.speed, self.heading
        self.position[0] += speed * math.cos(heading + beta) * dt
        self.position[1] += speed * math.sin(heading + beta) * dt
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading = heading + speed * math.sin(beta) / (self.LENGTH / 2) * dt
        self.speed = speed + self.action["acceleration"] * dt
        self.on_state_update()
        if self.speed < 0.0:
            self.speed = 0.0
        self.accel = float(self.action["acceleration"])

    # ------------------------------------------------------------------ float fast paths
    # (see FloatSteering)
    def acceleration(self, ego_vehicle: Any, front_vehicle: Any = None,
                     rear_vehicle: Any = None) -> float:
        """highway-env's ``IDMVehicle.acceleration`` (the IDM law, m/s^2) for ``ego_vehicle``
        behind ``front_vehicle``."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        target = getattr(ego_vehicle, "target_speed", 0)
        lane = ego_vehicle.lane
        if lane and lane.speed_limit is not None:
            target = _clip(target, 0, lane.speed_limit)
        ratio = max(ego_vehicle.speed, 0) / abs(not_zero(target))
        accel = self.COMFORT_ACC_MAX * (1 - ratio**self.DELTA)
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            gap = self.desired_gap(ego_vehicle, front_vehicle) / not_zero(d)
            accel -= self.COMFORT_ACC_MAX * gap**2
        return accel

    def desired_gap(self, ego_vehicle: Any, front_vehicle: Any = None,
                    projected: bool = True) -> float:
        """highway-env's ``IDMVehicle.desired_gap`` (m): d0 + v tau + v dv / (2 sqrt(a b))."""
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        v = ego_vehicle.speed
        if projected:  # (v_ego - v_front) . direction_ego, velocities speed * (cos, sin)
            h, hf, vf = ego_vehicle.heading, front_vehicle.heading, front_vehicle.speed
            cx, cy = math.cos(h), math.sin(h)
            dv = (v * cx - vf * math.cos(hf)) * cx + (v * cy - vf * math.sin(hf)) * cy
        else:
            dv = v - front_vehicle.speed
        return self.DISTANCE_WANTED + v * self.TIME_WANTED + v * dv / (2 * math.sqrt(ab))


class RoadObstacle(Obstacle):
    """A static object in the lane (highway-env ``Obstacle``), leaving at ``clear_at`` (s)."""

    LENGTH = 1.5
    WIDTH = 1.5
    blocks_lane = True
    moves = False
    kind = "object"

    def __init__(self, road: Any, position: Any, heading: float, clear_at: float) -> None:
        super().__init__(road, position, heading)
        self.clear_at = float(clear_at)
        self.check_collisions = False


class RoadPedestrian(Landmark):
    """A person: waiting on the sidewalk, walking into the lane, or standing in it.

    ``lat`` is the lateral offset from the bus lane's centre (m, positive right, the sidewalk
    side); a walking pedestrian moves towards the lane centre at ``walk_speed`` (m/s) and stops
    there, then leaves the road ``clear_time`` s after reaching the bus's corridor edge
    ``lat_in``. ``kind`` is "person" for one placed in the lane, "pedestrian" for one who
    stepped in. ``state``: "waiting", "walking", "in_lane", "stopped" (passed by the bus before
    reaching its corridor) or "gone".
    """

    LENGTH = 0.6
    WIDTH = 0.6
    moves = True

    def __init__(self, road: Any, s: float, lat: float, *, kind: str = "pedestrian",
                 time_to_step_in: float = 1.0, steps_in: bool = False,
                 trigger_distance: float = 0.0, clear_time: float = _INF,
                 lat_in: float = 1.9, state: str = "waiting", clear_at: float = _INF) -> None:
        frame = road.frame
        super().__init__(road, frame.position(s, lat), frame.heading(s) + 0.5 * math.pi)
        self.s = float(s)
        self.lat = float(lat)
        self.kind = kind
        self.time_to_step_in = float(time_to_step_in)
        self.steps_in = bool(steps_in)
        self.trigger_distance = float(trigger_distance)
        self.clear_time = float(clear_time)
        self.lat_in = float(lat_in)
        self.state = state
        self.clear_at = float(clear_at)
        self.walk_speed = max(self.lat - self.lat_in, 0.0) / max(self.time_to_step_in, 1e-6)
        self.check_collisions = False

    @property
    def blocks_lane(self) -> bool:
        """Whether cars must stop for them: on the road, not on the sidewalk."""
        return self.state == "in_lane" or (self.state == "walking"
                                           and self.lat < 0.5 * self.road.frame.lane_width)

    def remaining(self) -> float:
        """Time (s) until they are in the bus's corridor (full time while waiting)."""
        if self.state == "walking":
            return max(0.0, (self.lat - self.lat_in) / self.walk_speed) if self.walk_speed \
                else 0.0
        return self.time_to_step_in if self.state == "waiting" else 0.0

    def advance(self, t: float, dt: float, bus_front: float) -> None:
        """Walk for ``dt`` s ending at time ``t`` (s), the bus front at ``bus_front`` (m).

        Nobody walks into the side of the bus: one not yet in its corridor when the bus front
        passes stops where they are (state "stopped", as BusDecel-v0's pedestrians are gone
        once passed).
        """
        if self.state in ("waiting", "walking") and self.s < bus_front:
            self.state = "stopped"
            return
        if self.state == "waiting":
            if self.steps_in and 0.0 <= self.s - bus_front <= self.trigger_distance:
                self.state = "walking"
                self.road.events.append({"time": t - dt, "kind": "step_in",
                                         "pedestrian": self.road.user_number(self)})
            return
        if self.state == "walking":
            self.lat = max(0.0, self.lat - self.walk_speed * dt)
            if self.lat <= self.lat_in + 1e-9:
                self.state = "in_lane"
                self.clear_at = t + self.clear_time
        elif self.state == "in_lane" and self.lat > 0.0:
            self.lat = max(0.0, self.lat - self.walk_speed * dt)
        if t >= self.clear_at:
            self.state = "gone"
        self.position = self.road.frame.position(self.s, self.lat)
