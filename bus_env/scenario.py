"""What is on the bus's road: obstacles, lead vehicles, lights, pedestrians, bus stops.

The road is one lane, positions are metres along the route measured at the *bus front* (the bus
starts at 0, the route ends at the terminal stop line ``route_length``). Touching an obstacle or
a stop line within ``contact_tolerance`` (1 mm by default, about the float32 resolution of what
the controller observes, so that a plan stopping exactly on the line is not a collision) is not
crossing it. A :class:`World` holds the ground truth of one episode and advances it period by
period; the env reads from it what the bus's sensors see (everything within ``sensor_range``
ahead of the bus front).

Kinds of things, each with its own random spawn model (a dataclass below, all in the env config;
a kind whose rate / density / probability is 0 never spawns):

* **Static obstacles** (:class:`ObstacleSpawn`) appear suddenly ahead of the bus, a Poisson
  process in time; an inanimate *object* or a *person* (Sec. IV distinguishes them); each leaves
  again after a random clear time.
* **Lead vehicles** (:class:`LeadVehicleSpawn`): with some probability a car drives ahead at the
  start, braking at random times (Poisson) with random decelerations and durations, then
  resuming its cruise speed.
* **Traffic lights** (:class:`LightSpawn`): stop lines placed along the route (Poisson in
  space), cycling green / amber / red with a random phase offset. Crossing a stop line while red
  is a violation, not a collision.
* **Pedestrians** (:class:`PedestrianSpawn`) wait on the sidewalk (Poisson in space), each with a
  time-to-step-in (distance to the curb over walking speed, Sec. VII) and a chance to actually
  step in, which they start doing when the bus comes within their trigger distance; once in the
  lane they are a person obstacle until they have crossed.
* **Bus stops** (:class:`BusStopSpawn`): stop lines along the route where the bus must stop
  within the stop tolerance and dwell; once served (or missed) they are no stop line any more.
* The **terminal** stop at ``route_length`` ends the route.

Named deterministic scenarios reproduce the paper (distances from the bus front at t = 0; every
one starts at x = 0 with a = 0 and the speed equal to the desired speed; ``time_limit`` replaces
the env's):

=============  =========  ========================================================  =========
name           v0 (m/s)   world                                                     limit (s)
=============  =========  ========================================================  =========
paper-fig2     11.11      nothing ahead; terminal stop line at 77.57 m, the Fig. 2     20
                          comfortable stopping distance (1 s ramp, 8 s at -a_c, 1 s
                          ramp after 1 s at v_des)
paper-fig3     5.55       red light (stop line) at 35 m, red for 30 s then green;      20
                          terminal at 300 m (Fig. 3)
paper-fig4     11.11      a *person* appears 30 m ahead at t = 0 and stays (Fig. 4);   20
                          terminal at 300 m
paper-fig5     11.11      an *object* appears 20 m ahead at t = 0 and stays (Fig. 5);  20
                          terminal at 300 m
paper-fig6     11.11      same world as paper-fig4 (Fig. 6 solves it with QP (11))     20
paper-fig9     11.11      two pedestrians on the sidewalk who never step in: at 44 m   25
                          needing 2 s to step in (passed after ~4 s at v_nom), at
                          85 m needing 1 s (passed after ~9 s at Fig. 9's speeds);
                          terminal at 300 m (Sec. VII)
=============  =========  ========================================================  =========

Everything random comes from the ``np.random.Generator`` handed in (the env's), so the same seed
gives the same episode bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lexbus.bus_env.config import PROBABILITY, Pair, Real, Section, spec_field
from lexbus.bus_env.dynamics import Segment, state_at, time_at_position
from lexbus.bus_env.observation import WorldReading, new_reading

INF = math.inf

# Named-scenario constants (Sec. II-VII), kept here so they can be tuned in one place.
PAPER_NOMINAL_SPEED = 11.11
PAPER_FIG2_STOP_DISTANCE = 77.57
PAPER_FIG3_SPEED = 5.55
PAPER_FIG3_LIGHT_DISTANCE = 35.0
PAPER_FIG3_RED_DURATION = 30.0
PAPER_FIG4_PERSON_DISTANCE = 30.0
PAPER_FIG5_OBJECT_DISTANCE = 20.0
PAPER_FIG9_PEDESTRIAN_1_DISTANCE = 44.0
PAPER_FIG9_PEDESTRIAN_1_TIME = 2.0
PAPER_FIG9_PEDESTRIAN_2_DISTANCE = 85.0
PAPER_FIG9_PEDESTRIAN_2_TIME = 1.0
PAPER_ROUTE_LENGTH = 300.0
PAPER_TIME_LIMIT = 20.0
PAPER_FIG9_TIME_LIMIT = 25.0

SCENARIO_NAMES: tuple[str, ...] = (
    "paper-fig2", "paper-fig3", "paper-fig4", "paper-fig5", "paper-fig6", "paper-fig9",
)

# light states
GREEN, AMBER, RED = 0, 1, 2


# ---------------------------------------------------------------------------- spawn models
#: Ranges of the spawn models' numbers (SI units).
RATE = Real(0.0, 10.0, "1/s")
PER_KM = Real(0.0, 1000.0, "1/km")
START = Real(0.0, 1e5, "m")
DISTANCE = Pair(Real(0.0, 1000.0, "m"))
SPEED = Pair(Real(0.0, 50.0, "m/s"))
DECEL = Pair(Real(0.0, 20.0, "m/s^2"))
DURATION = Pair(Real(0.0, 3600.0, "s"))
STAY = Pair(Real(0.0, 1e5, "s", inf_ok=True))


@dataclass(frozen=True)
class ObstacleSpawn(Section):
    """Static obstacles appearing suddenly ahead (Secs. III-IV).

    Attributes:
        rate: appearances per second of driving (Poisson in time, 1/s); 0 disables.
        distance: [min, max] distance from the bus front where one appears (m).
        person_probability: chance that it is a person rather than an inanimate object.
        clear_time: [min, max] time it stays before it leaves the lane (s); inf = forever.
    """

    rate: float = spec_field(1.0 / 60.0, RATE)
    distance: tuple[float, float] = spec_field((20.0, 90.0), DISTANCE)
    person_probability: float = spec_field(0.5, PROBABILITY)
    clear_time: tuple[float, float] = spec_field((5.0, 20.0), STAY)
    prefix = "obstacles"


@dataclass(frozen=True)
class LeadVehicleSpawn(Section):
    """A vehicle ahead in the lane that brakes at random.

    Attributes:
        probability: chance that an episode starts with a lead vehicle; 0 disables.
        gap: [min, max] initial distance from the bus front to its rear (m).
        speed: [min, max] initial (= cruise) speed (m/s).
        brake_rate: braking events per second (Poisson in time, 1/s).
        brake_decel: [min, max] deceleration of a braking event (m/s^2, positive).
        brake_duration: [min, max] duration of a braking event (s); it may stop meanwhile.
        resume_accel: acceleration back to its cruise speed after braking (m/s^2).
        length: vehicle length (m), for drawing.
    """

    probability: float = spec_field(0.3, PROBABILITY)
    gap: tuple[float, float] = spec_field((20.0, 80.0), DISTANCE)
    speed: tuple[float, float] = spec_field((5.0, 11.11), SPEED)
    brake_rate: float = spec_field(0.05, RATE)
    brake_decel: tuple[float, float] = spec_field((1.0, 5.0), DECEL)
    brake_duration: tuple[float, float] = spec_field((1.0, 5.0), DURATION)
    resume_accel: float = spec_field(1.0, Real(0.0, 10.0, "m/s^2"))
    length: float = spec_field(4.5, Real(0.0, 50.0, "m"))
    prefix = "lead_vehicles"


@dataclass(frozen=True)
class LightSpawn(Section):
    """Traffic lights with stop lines, placed along the route (Poisson in space).

    Attributes:
        per_km: mean number of lights per km of route; 0 disables.
        min_distance: no light closer than this to the start (m).
        green, amber, red: [min, max] phase durations (s), drawn per light.
    """

    per_km: float = spec_field(2.0, PER_KM)
    min_distance: float = spec_field(40.0, START)
    green: tuple[float, float] = spec_field((15.0, 30.0), DURATION)
    amber: tuple[float, float] = spec_field((3.0, 3.0), DURATION)
    red: tuple[float, float] = spec_field((10.0, 25.0), DURATION)
    prefix = "lights"


@dataclass(frozen=True)
class PedestrianSpawn(Section):
    """Pedestrians waiting on the sidewalk (Poisson in space, Sec. VII).

    Attributes:
        per_km: mean number per km of route; 0 disables.
        min_distance: none closer than this to the start (m).
        time_to_step_in: [min, max] time each needs to reach the lane once it starts (s).
        step_in_probability: chance that one actually steps in.
        trigger_distance: [min, max] distance of the bus front at which one who steps in
            starts walking (m).
        clear_time: [min, max] time one stays in the lane before it has crossed (s).
    """

    per_km: float = spec_field(4.0, PER_KM)
    min_distance: float = spec_field(30.0, START)
    time_to_step_in: tuple[float, float] = spec_field((0.5, 3.0), Pair(Real(0.0, 60.0, "s")))
    step_in_probability: float = spec_field(0.1, PROBABILITY)
    trigger_distance: tuple[float, float] = spec_field((15.0, 60.0), DISTANCE)
    clear_time: tuple[float, float] = spec_field((3.0, 8.0), STAY)
    prefix = "pedestrians"


@dataclass(frozen=True)
class BusStopSpawn(Section):
    """Bus stops along the route (Poisson in space).

    Attributes:
        per_km: mean number per km of route; 0 disables.
        min_distance: none closer than this to the start (m).
        dwell: [min, max] dwell time at the stop (s).
    """

    per_km: float = spec_field(1.0, PER_KM)
    min_distance: float = spec_field(60.0, START)
    dwell: tuple[float, float] = spec_field((5.0, 15.0), DURATION)
    prefix = "bus_stops"


SPAWN_MODELS: dict[str, type[Section]] = {
    "obstacles": ObstacleSpawn,
    "lead_vehicles": LeadVehicleSpawn,
    "lights": LightSpawn,
    "pedestrians": PedestrianSpawn,
    "bus_stops": BusStopSpawn,
}


@dataclass(frozen=True)
class ScenarioConfig:
    """Route and spawn models of the random scenarios (built by the env from its config)."""

    route_length: float = 1000.0
    sensor_range: float = 100.0
    stop_tolerance: float = 1.0
    contact_tolerance: float = 1e-3
    obstacles: ObstacleSpawn = field(default_factory=ObstacleSpawn)
    lead_vehicles: LeadVehicleSpawn = field(default_factory=LeadVehicleSpawn)
    lights: LightSpawn = field(default_factory=LightSpawn)
    pedestrians: PedestrianSpawn = field(default_factory=PedestrianSpawn)
    bus_stops: BusStopSpawn = field(default_factory=BusStopSpawn)


# ---------------------------------------------------------------------------- world objects
@dataclass
class Obstacle:
    """A static obstacle in the lane: ``kind`` is "object", "person" or "pedestrian" (a
    pedestrian who stepped in); ``position`` (m) of its near side; it leaves at ``clear_at`` (s)."""

    position: float
    kind: str
    appear_time: float = 0.0
    clear_at: float = INF

    @property
    def is_person(self) -> bool:
        return self.kind != "object"


@dataclass
class LeadVehicle:
    """A vehicle ahead; ``position`` (m) is its rear; piecewise-constant acceleration."""

    position: float
    speed: float
    cruise_speed: float
    length: float = 4.5
    accel: float = 0.0
    brake_decel: float = 0.0
    brake_until: float = -INF
    next_brake: float = INF
    _pieces: list[tuple[float, float]] = field(default_factory=list, repr=False)
    _start: tuple[float, float] = (0.0, 0.0)

    def advance(self, dt: float) -> None:
        """Move ``dt`` s with its current acceleration, exactly (never backwards)."""
        x, v = self.position, self.speed
        self._start = (x, v)
        pieces = self._pieces
        pieces.clear()
        a = self.accel
        t = dt
        if a < 0.0 and v + a * t <= 0.0:
            ts = v / -a if a != 0.0 else 0.0
            pieces.append((ts, a))
            x += v * ts + 0.5 * a * ts * ts
            v = 0.0
            t -= ts
            pieces.append((t, 0.0))
        elif a > 0.0 and v + a * t >= self.cruise_speed:
            tc = max(0.0, (self.cruise_speed - v) / a)
            pieces.append((tc, a))
            x += v * tc + 0.5 * a * tc * tc
            v = self.cruise_speed
            t -= tc
            pieces.append((t, 0.0))
            x += v * t
            self.accel = 0.0
        else:
            pieces.append((t, a))
            x += v * t + 0.5 * a * t * t
            v += a * t
        self.position, self.speed = x, v

    def position_at(self, t: float) -> float:
        """Rear position ``t`` s into the last advanced period."""
        x, v = self._start
        for dur, a in self._pieces:
            if t <= dur:
                return x + v * t + 0.5 * a * t * t
            x += v * dur + 0.5 * a * dur * dur
            v += a * dur
            t -= dur
        return x + v * t

    def speed_at(self, t: float) -> float:
        x, v = self._start
        for dur, a in self._pieces:
            if t <= dur:
                return max(0.0, v + a * t)
            v += a * dur
            t -= dur
        return v


@dataclass
class TrafficLight:
    """A stop line with a light cycling green -> amber -> red (durations in s).

    The phase at time t is ``(t + offset) mod (green + amber + red)``.
    """

    position: float
    green: float
    amber: float
    red: float
    offset: float = 0.0
    passed: bool = False

    def state(self, t: float) -> tuple[int, float]:
        """(GREEN | AMBER | RED, time until it changes in s) at time ``t`` (s)."""
        g, am = self.green, self.amber
        cycle = g + am + self.red
        ph = math.fmod(t + self.offset, cycle)
        if ph < g:
            return GREEN, g - ph
        if ph < g + am:
            return AMBER, g + am - ph
        return RED, cycle - ph


@dataclass
class Pedestrian:
    """Someone waiting on the sidewalk beside ``position`` (m).

    ``time_to_step_in`` (s) is how long they need to reach the lane once they start; if
    ``steps_in`` they start when the bus front comes within ``trigger_distance`` (m) and stay in
    the lane ``clear_time`` (s). ``state``: "waiting", "walking", "in_lane" or "gone".
    """

    position: float
    time_to_step_in: float
    steps_in: bool = False
    trigger_distance: float = 0.0
    clear_time: float = INF
    state: str = "waiting"
    start_time: float = INF

    def remaining(self, t: float) -> float:
        """Time (s) until they would be in the lane if they started now / since they started."""
        if self.state == "walking":
            return max(0.0, self.time_to_step_in - (t - self.start_time))
        return self.time_to_step_in


@dataclass
class BusStop:
    """A bus stop line at ``position`` (m) with a required ``dwell`` (s)."""

    position: float
    dwell: float
    dwelled: float = 0.0
    served: bool = False
    missed: bool = False


class StepEvents:
    """What happened during one period (reset by :meth:`World.step`)."""

    __slots__ = ("collision", "collision_kind", "impact_speed", "collision_time",
                 "red_light", "stop_served", "stop_error", "stop_missed", "arrived",
                 "terminal_overshoot")

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.collision = False
        self.collision_kind: str | None = None
        self.impact_speed = 0.0
        self.collision_time = 0.0
        self.red_light = False
        self.stop_served = False
        self.stop_error: float | None = None
        self.stop_missed = False
        self.arrived = False
        self.terminal_overshoot = False


# ---------------------------------------------------------------------------- the world
class World:
    """Ground truth of one episode: the route and everything on it.

    Attributes:
        name: scenario name ("random" or a named one).
        route_length: position of the terminal stop line (m).
        obstacles, lead, lights, pedestrians, bus_stops: the objects (see their classes).
        desired_speed, initial_speed (m/s), time_limit (s): set by named scenarios, else None.
    """

    def __init__(self, name: str, route_length: float, sensor_range: float,
                 stop_tolerance: float, *, obstacles: Sequence[Obstacle] = (),
                 lead: LeadVehicle | None = None, lights: Sequence[TrafficLight] = (),
                 pedestrians: Sequence[Pedestrian] = (), bus_stops: Sequence[BusStop] = (),
                 obstacle_spawn: ObstacleSpawn | None = None,
                 lead_spawn: LeadVehicleSpawn | None = None,
                 rng: np.random.Generator | None = None,
                 lead_rng: np.random.Generator | None = None,
                 desired_speed: float | None = None, initial_speed: float | None = None,
                 time_limit: float | None = None, contact_tolerance: float = 1e-3) -> None:
        self.name = name
        self.contact_tolerance = float(contact_tolerance)
        self.route_length = float(route_length)
        self.sensor_range = float(sensor_range)
        self.stop_tolerance = float(stop_tolerance)
        self.obstacles: list[Obstacle] = list(obstacles)
        self.lead = lead
        self.lights = sorted(lights, key=lambda o: o.position)
        self.pedestrians = sorted(pedestrians, key=lambda o: o.position)
        self.bus_stops = sorted(bus_stops, key=lambda o: o.position)
        self.desired_speed = desired_speed
        self.initial_speed = initial_speed
        self.time_limit = time_limit
        self._obstacle_spawn = obstacle_spawn
        self._lead_spawn = lead_spawn
        self._rng = rng
        self._lead_rng = lead_rng
        self._light_i = 0
        self._stop_i = 0
        self._ped_i = 0
        self.events = StepEvents()
        self.terminal_dwelled = 0.0
        self.spawned_obstacles = len(self.obstacles)
        self.next_obstacle_time = INF
        if obstacle_spawn is not None and obstacle_spawn.rate > 0.0 and rng is not None:
            self.next_obstacle_time = float(rng.exponential(1.0 / obstacle_spawn.rate))
        self._max_trigger = max((p.trigger_distance for p in self.pedestrians), default=0.0)
        self.description = self._describe()
        self.summary = self._summarise()

    def _describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "route_length": self.route_length,
            "obstacles": [(o.kind, o.position) for o in self.obstacles],
            "lead_vehicle": None if self.lead is None else (self.lead.position, self.lead.speed),
            "lights": [o.position for o in self.lights],
            "pedestrians": [(p.position, p.time_to_step_in, p.steps_in) for p in self.pedestrians],
            "bus_stops": [(s.position, s.dwell) for s in self.bus_stops],
            "obstacle_rate": 0.0 if self._obstacle_spawn is None else self._obstacle_spawn.rate,
        }

    def _summarise(self) -> str:
        """One immutable line describing the episode (for ``info["scenario"]``)."""
        if self.name != "random":
            return self.name
        lead = "lead vehicle" if self.lead is not None else "no lead vehicle"
        rate = 0.0 if self._obstacle_spawn is None else self._obstacle_spawn.rate
        return (f"random: {self.route_length:g} m, {len(self.lights)} lights, "
                f"{len(self.pedestrians)} pedestrians, {len(self.bus_stops)} bus stops, {lead}, "
                f"obstacles {rate:g}/s")

    # ----------------------------------------------------------------- queries
    @property
    def next_light(self) -> TrafficLight | None:
        return self.lights[self._light_i] if self._light_i < len(self.lights) else None

    @property
    def next_bus_stop(self) -> BusStop | None:
        return self.bus_stops[self._stop_i] if self._stop_i < len(self.bus_stops) else None

    def observe(self, t: float, x: float) -> WorldReading:
        """What the sensors see at time ``t`` (s) from bus front ``x`` (m): the road's
        observation fields (see :mod:`lexbus.bus_env.observation`); the time to change of a
        light is not capped."""
        R = self.sensor_range
        # nearest obstacle: static ones and the lead vehicle's rear
        o_d = R
        o_present = o_v = o_a = o_person = o_vehicle = 0.0
        for o in self.obstacles:
            d = o.position - x
            if d <= o_d:
                o_d, o_present, o_person = d, 1.0, (1.0 if o.kind != "object" else 0.0)
        lead = self.lead
        if lead is not None:
            d = lead.position - x
            if d <= o_d:
                o_d, o_present, o_person, o_vehicle = d, 1.0, 0.0, 1.0
                o_v, o_a = lead.speed, lead.accel
        if o_d < 0.0:
            o_d = 0.0
        # lights: the next one ahead, and the first red/amber one within range
        l_present = l_red = l_amber = l_ttc = 0.0
        l_d = R
        s_d = R
        s_present = s_terminal = 0.0
        lights = self.lights
        i = self._light_i
        n = len(lights)
        first = True
        while i < n:
            light = lights[i]
            d = light.position - x
            if d > R:
                break
            st, ttc = light.state(t)
            if first:
                first = False
                # d < 0 only for a bus stopped within the contact tolerance past the line: at it
                l_present, l_d, l_ttc = 1.0, (d if d > 0.0 else 0.0), ttc
                l_red = 1.0 if st == RED else 0.0
                l_amber = 1.0 if st == AMBER else 0.0
            if st != GREEN:
                s_d, s_present = d, 1.0
                break
            i += 1
        dwell_remaining = 0.0
        if self._stop_i < len(self.bus_stops):
            stop = self.bus_stops[self._stop_i]
            d = stop.position - x
            if d <= s_d:
                s_d, s_present = d, 1.0
                dwell_remaining = stop.dwell - stop.dwelled
        d = self.route_length - x
        if d <= s_d:
            s_d, s_present, s_terminal = d, 1.0, 1.0
            dwell_remaining = 0.0
        if s_d > R:
            s_d = R
        elif s_d < -self.stop_tolerance:  # only after overshooting the terminal (episode ends)
            s_d = -self.stop_tolerance
        # the next two pedestrians on the sidewalk (waiting or walking) ahead
        p_present = p_time = q_present = q_time = 0.0
        p_d = q_d = R
        peds = self.pedestrians
        i = self._ped_i
        n = len(peds)
        while i < n:
            p = peds[i]
            d = p.position - x
            if d > R:
                break
            if d >= 0.0 and (p.state == "waiting" or p.state == "walking"):
                if not p_present:
                    p_present, p_d, p_time = 1.0, d, p.remaining(t)
                else:
                    q_present, q_d, q_time = 1.0, d, p.remaining(t)
                    break
            i += 1
        return new_reading(WorldReading, (  # in WorldReading's field order
            o_present, o_d, o_v, o_a, o_person, o_vehicle, s_present, s_d, l_present, l_d, l_red,
            l_ttc, p_present, p_d, p_time, l_amber, s_terminal, dwell_remaining, q_present, q_d,
            q_time))

    # ----------------------------------------------------------------- step
    def step(self, t0: float, dt: float, x0: float, v0: float, segments: Sequence[Segment],
             x1: float, v1: float, at_rest: bool, rest_time: float) -> StepEvents:
        """Advance the world over [t0, t0 + dt] while the bus moved along ``segments`` from
        (x0, v0) to (x1, v1); return what happened (collision, red light, stop served, ...)."""
        ev = self.events
        ev.clear()
        t1 = t0 + dt
        lead = self.lead
        if lead is not None:
            lead.advance(dt)
        # collisions: static obstacles present during the period, then the lead vehicle
        hit_t = INF
        ct = self.contact_tolerance
        for o in self.obstacles:
            if o.position + ct < x1:
                hit = time_at_position(x0, v0, segments, o.position)
                if hit is not None and hit[0] < hit_t:
                    hit_t = hit[0]
                    ev.collision, ev.collision_kind, ev.impact_speed = True, o.kind, hit[1]
        if lead is not None and lead.position + ct < x1:
            lo, hi = 0.0, dt
            for _ in range(100):
                mid = 0.5 * (lo + hi)
                if mid <= lo or mid >= hi:
                    break
                if state_at(x0, v0, segments, mid)[0] >= lead.position_at(mid):
                    hi = mid
                else:
                    lo = mid
            if hi < hit_t:
                hit_t = hi
                ev.collision, ev.collision_kind = True, "vehicle"
                ev.impact_speed = max(0.0, state_at(x0, v0, segments, hi)[1] - lead.speed_at(hi))
        if ev.collision:
            ev.collision_time = hit_t
        # lights: crossing a stop line while red is a violation
        lights = self.lights
        while self._light_i < len(lights) and lights[self._light_i].position + ct < x1:
            light = lights[self._light_i]
            hit = time_at_position(x0, v0, segments, light.position)
            tc = t0 + (hit[0] if hit is not None else dt)
            if light.state(tc)[0] == RED:
                ev.red_light = True
            light.passed = True
            self._light_i += 1
        # bus stops: stop within tolerance and dwell
        tol = self.stop_tolerance
        if self._stop_i < len(self.bus_stops):
            stop = self.bus_stops[self._stop_i]
            if x1 > stop.position + tol:
                stop.missed = True
                ev.stop_missed = True
                self._stop_i += 1
            elif at_rest and x1 >= stop.position - tol:
                stop.dwelled += rest_time
                if stop.dwelled >= stop.dwell - 1e-9:
                    stop.served = True
                    ev.stop_served = True
                    ev.stop_error = x1 - stop.position
                    self._stop_i += 1
            else:
                stop.dwelled = 0.0
        # terminal
        end = self.route_length
        if x1 > end + tol:
            ev.terminal_overshoot = True
        elif at_rest and x1 >= end - tol and not ev.collision:
            ev.arrived = True
            ev.stop_error = x1 - end
        # pedestrians: start walking when triggered, step into the lane
        peds = self.pedestrians
        n = len(peds)
        while self._ped_i < n and peds[self._ped_i].position < x1:
            p = peds[self._ped_i]
            if p.state != "in_lane":
                p.state = "gone"
            self._ped_i += 1
        i = self._ped_i
        reach = self._max_trigger
        while i < n:
            p = peds[i]
            d = p.position - x1
            if d > reach:
                break
            if p.steps_in:
                if p.state == "waiting" and d <= p.trigger_distance:
                    p.state, p.start_time = "walking", t1
                if p.state == "walking" and t1 - p.start_time >= p.time_to_step_in - 1e-12:
                    p.state = "in_lane"
                    self.obstacles.append(Obstacle(p.position, "pedestrian", t1,
                                                   t1 + p.clear_time))
            i += 1
        # obstacles: leave (a new list only when one does), appear
        obstacles = self.obstacles
        for o in obstacles:
            if o.clear_at <= t1:
                self.obstacles = [o for o in obstacles if o.clear_at > t1]
                break
        if t1 >= self.next_obstacle_time:
            self._spawn_obstacle(t1, x1)
        if lead is not None:
            self._lead_behaviour(lead, t1)
        return ev

    def _spawn_obstacle(self, t: float, x: float) -> None:
        sp, rng = self._obstacle_spawn, self._rng
        assert sp is not None and rng is not None
        d = float(rng.uniform(*sp.distance))
        kind = "person" if rng.random() < sp.person_probability else "object"
        lo, hi = sp.clear_time
        clear = hi if lo == hi else float(rng.uniform(lo, hi))
        self.obstacles.append(Obstacle(x + d, kind, t, t + clear))
        self.spawned_obstacles += 1
        self.next_obstacle_time = t + float(rng.exponential(1.0 / sp.rate))

    def _lead_behaviour(self, lead: LeadVehicle, t: float) -> None:
        sp, rng = self._lead_spawn, self._lead_rng
        if lead.position > self.route_length + 2.0 * self.sensor_range:
            self.lead = None
            return
        if lead.brake_until > -INF:
            if t >= lead.brake_until:
                lead.brake_until = -INF
                lead.accel = sp.resume_accel if sp is not None else 1.0
                if lead.speed >= lead.cruise_speed:
                    lead.accel = 0.0
            elif lead.speed <= 0.0:
                lead.accel = 0.0
        elif sp is not None and rng is not None and t >= lead.next_brake:
            lead.brake_decel = float(rng.uniform(*sp.brake_decel))
            lead.brake_until = t + float(rng.uniform(*sp.brake_duration))
            lead.accel = -lead.brake_decel
            lead.next_brake = (t + float(rng.exponential(1.0 / sp.brake_rate))
                               if sp.brake_rate > 0 else INF)


# ---------------------------------------------------------------------------- generation
def _place(rng: np.random.Generator, per_km: float, lo: float, hi: float) -> list[float]:
    if per_km <= 0.0 or hi <= lo:
        return []
    n = int(rng.poisson(per_km * (hi - lo) / 1000.0))
    return sorted(float(p) for p in rng.uniform(lo, hi, n)) if n else []


def _draw(rng: np.random.Generator, rng_pair: tuple[float, float]) -> float:
    lo, hi = rng_pair
    return lo if lo == hi else float(rng.uniform(lo, hi))


def random_world(config: ScenarioConfig, rng: np.random.Generator) -> World:
    """A random episode drawn from the spawn models of ``config``.

    Each kind draws from its own child generator, so enabling one kind does not change where
    the others are.
    """
    seeds = rng.integers(0, 2**63 - 1, size=5)
    r_obs, r_lead, r_light, r_ped, r_stop = (np.random.default_rng(int(s)) for s in seeds)
    L = config.route_length
    end = L - 10.0
    lights = []
    ls = config.lights
    for pos in _place(r_light, ls.per_km, ls.min_distance, end):
        g, a, r = _draw(r_light, ls.green), _draw(r_light, ls.amber), _draw(r_light, ls.red)
        cycle = g + a + r
        if cycle <= 0.0:
            continue
        lights.append(TrafficLight(pos, g, a, r, float(r_light.uniform(0.0, cycle))))
    peds = []
    ps = config.pedestrians
    for pos in _place(r_ped, ps.per_km, ps.min_distance, end):
        peds.append(Pedestrian(
            pos, _draw(r_ped, ps.time_to_step_in),
            steps_in=bool(r_ped.random() < ps.step_in_probability),
            trigger_distance=_draw(r_ped, ps.trigger_distance),
            clear_time=_draw(r_ped, ps.clear_time)))
    stops = []
    bs = config.bus_stops
    for pos in _place(r_stop, bs.per_km, bs.min_distance, end):
        stops.append(BusStop(pos, _draw(r_stop, bs.dwell)))
    lead = None
    lv = config.lead_vehicles
    if lv.probability > 0.0 and r_lead.random() < lv.probability:
        v = _draw(r_lead, lv.speed)
        lead = LeadVehicle(_draw(r_lead, lv.gap), v, v, lv.length)
        lead.next_brake = float(r_lead.exponential(1.0 / lv.brake_rate)) if lv.brake_rate else INF
    return World("random", L, config.sensor_range, config.stop_tolerance, lead=lead,
                 contact_tolerance=config.contact_tolerance,
                 lights=lights, pedestrians=peds, bus_stops=stops,
                 obstacle_spawn=config.obstacles, lead_spawn=lv, rng=r_obs, lead_rng=r_lead)


def named_world(name: str, config: ScenarioConfig) -> World:
    """One of the paper's deterministic scenarios (see the module docstring's table)."""
    R, tol = config.sensor_range, config.stop_tolerance
    v = PAPER_NOMINAL_SPEED
    L = PAPER_ROUTE_LENGTH
    kw: dict[str, Any] = {}
    if name == "paper-fig2":
        L = PAPER_FIG2_STOP_DISTANCE
    elif name == "paper-fig3":
        v = PAPER_FIG3_SPEED
        # red from t = 0 for PAPER_FIG3_RED_DURATION s, then green for good
        green = 1.0e9
        kw["lights"] = [TrafficLight(PAPER_FIG3_LIGHT_DISTANCE, green, 0.0,
                                     PAPER_FIG3_RED_DURATION, offset=green)]
    elif name in ("paper-fig4", "paper-fig6"):
        kw["obstacles"] = [Obstacle(PAPER_FIG4_PERSON_DISTANCE, "person")]
    elif name == "paper-fig5":
        kw["obstacles"] = [Obstacle(PAPER_FIG5_OBJECT_DISTANCE, "object")]
    elif name == "paper-fig9":
        kw["pedestrians"] = [
            Pedestrian(PAPER_FIG9_PEDESTRIAN_1_DISTANCE, PAPER_FIG9_PEDESTRIAN_1_TIME),
            Pedestrian(PAPER_FIG9_PEDESTRIAN_2_DISTANCE, PAPER_FIG9_PEDESTRIAN_2_TIME),
        ]
    else:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIO_NAMES)}")
    limit = PAPER_FIG9_TIME_LIMIT if name == "paper-fig9" else PAPER_TIME_LIMIT
    return World(name, L, R, tol, desired_speed=v, initial_speed=v, time_limit=limit,
                 contact_tolerance=config.contact_tolerance, **kw)
