"""``BusTraffic-v0``: the self-driving transit bus in highway-env traffic, on straights and curves.

A highway-env environment (:class:`highway_env.envs.common.abstract.AbstractEnv`, following its
recipe: ``default_config``, ``_reset``, ``_reward``, ``_rewards``, ``_is_terminated``,
``_is_truncated``) whose ego vehicle is the paper's bus with BusDecel-v0's exact jerk dynamics and
standing passengers, and whose observation and action are BusDecel-v0's, so that every controller
and agent of this project drives it unchanged. See :class:`BusTrafficEnv`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import ActionType
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType

from lexbus.bus_env.bus_config import (
    BUS_OPEN_KEYS,
    TIME_LIMIT,
    BusConfigured,
    bus_defaults,
    passenger_config,
)
from lexbus.bus_env.config import (
    PROBABILITY,
    Choice,
    Flag,
    Integer,
    Optional,
    Pair,
    Real,
    Section,
    Spec,
    Vector,
    check_table,
    merge,
    spec_field,
)
from lexbus.bus_env.dynamics import LongitudinalDynamics, Segment
from lexbus.bus_env.excess import combined_limit_excess, limit_excess
from lexbus.bus_env.fall_cause import CauseTracker, FallCauseRules
from lexbus.bus_env.gym_api import (
    EpisodeSpec,
    check_render_mode,
    episode_steps,
    read_action,
    warn_no_render_mode,
)
from lexbus.bus_env.observation import (
    OBSERVATION_FIELDS,
    ObservationPacker,
    ObservationView,
    WorldReading,
    observation_bounds,
)
from lexbus.bus_env.reward import NO_TERMS, RewardTerms, StepReward, step_cost
from lexbus.bus_env.scenario import (
    DECEL,
    DISTANCE,
    DURATION,
    PAPER_NOMINAL_SPEED,
    RATE,
    SPEED,
    ObstacleSpawn,
    PedestrianSpawn,
)
from lexbus.bus_env.traffic_road import DEFAULT_ROAD, RouteFrame, TrafficRoad, parse_road
from lexbus.bus_env.traffic_vehicles import BusVehicle, RoadObstacle, RoadPedestrian, TrafficCar

_INF = math.inf

#: Named deterministic scenarios of BusTraffic-v0 (``reset(options={"scenario": NAME})``).
TRAFFIC_SCENARIOS: tuple[str, ...] = ("brake-cutin", "curve")

#: Preview distances (m ahead of the bus centre) of the default curvature fields.
DEFAULT_PREVIEW: tuple[float, ...] = tuple(float(d) for d in range(0, 101, 10))

_OPEN_KEYS = (*BUS_OPEN_KEYS, "lateral_passengers")
_OPTION_KEYS = ("scenario", "time_limit", "config")
_TIME_CAP = 1000.0  # observation bound of "time" is max(time_limit, this) + dt

#: Taken off sensed distances beyond the rectangles' corner overhang (m).
BODY_MARGIN = 0.02

_SCREEN = Integer(16, 8192, "px")

#: BusTraffic-v0's own keys besides the shared bus keys (``bus_env.bus_config``) and the spawn
#: models (checked by their dataclasses), with their ranges (SI units, px).
TRAFFIC_KEYS: dict[str, Spec] = {
    "scenario": Choice(TRAFFIC_SCENARIOS, none_ok=True),
    "terminal": Flag(),
    "terminal_margin": Real(0.0, 1000.0, "m"),
    "corridor_margin": Real(0.0, 10.0, "m"),
    "lanes": Integer(1, 10),
    "lane_width": Real(0.0, 20.0, "m", open_low=True),
    "speed_limit": Real(0.1, 50.0, "m/s"),
    "curvature_preview": Vector(Real(0.0, 1000.0, "m"), min_length=2, increasing=True),
    "policy_frequency": Optional(Real(0.0, 1000.0, "Hz", open_low=True)),
    "simulation_frequency": Optional(Real(0.0, 10000.0, "Hz", open_low=True)),
    "screen_width": _SCREEN,
    "screen_height": _SCREEN,
    "scaling": Real(0.01, 1000.0, "px/m"),
    "centering_position": Vector(Real(0.0, 1.0), length=2),
    "show_trajectories": Flag(),
    "render_agent": Flag(),
    "real_time_rendering": Flag(),
    "neighbour_vehicles_connected_lanes": Flag(),
    "offscreen_rendering": Flag(none_ok=True),
}


def curvature_field(distance: float) -> str:
    """Name of the curvature preview field at ``distance`` m ahead of the bus centre."""
    return f"curvature_{distance:g}m"


#: A [min, max] pair of car counts.
_COUNTS = Pair(Real(0.0, 100.0, whole=True))


@dataclass(frozen=True)
class TrafficSpawn(Section):
    """Random traffic of BusTraffic-v0 (highway-env IDM cars).

    Attributes:
        lead_probability: chance of a car ahead in the bus lane at the start.
        lead_gap: [min, max] bus front to its rear at the start (m).
        lead_speed: [min, max] its initial and IDM target speed (m/s).
        lane_followers: [min, max] further cars ahead of it in the bus lane (count).
        other_vehicles: [min, max] cars in the other lanes (count), placed in ``other_span``.
        other_span: [min, max] route interval, relative to the bus front, where they start (m).
        other_speed: [min, max] their initial and target speed (m/s).
        brake_rate: hard-braking events per second of every car in the bus lane (Poisson).
        brake_decel: [min, max] deceleration of a hard braking (m/s^2).
        brake_duration: [min, max] duration of a hard braking (s); a car may stop meanwhile.
        cut_in_probability: chance that a car of the lane left of the bus lane cuts in; such
            a car starts 5-40 m behind the bus front, faster than the bus, and overtakes it.
        cut_in_gap: [min, max] its rear ahead of the bus front when it starts cutting in (m).
    """

    lead_probability: float = spec_field(0.8, PROBABILITY)
    lead_gap: tuple[float, float] = spec_field((25.0, 60.0), DISTANCE)
    lead_speed: tuple[float, float] = spec_field((6.0, 11.0), SPEED)
    lane_followers: tuple[float, float] = spec_field((0.0, 1.0), _COUNTS)
    other_vehicles: tuple[float, float] = spec_field((1.0, 4.0), _COUNTS)
    other_span: tuple[float, float] = spec_field((-60.0, 150.0),
                                                 Pair(Real(-1000.0, 1000.0, "m")))
    other_speed: tuple[float, float] = spec_field((9.0, 13.5), SPEED)
    brake_rate: float = spec_field(0.03, RATE)
    brake_decel: tuple[float, float] = spec_field((3.0, 6.0), DECEL)
    brake_duration: tuple[float, float] = spec_field((1.0, 4.0), DURATION)
    cut_in_probability: float = spec_field(0.5, PROBABILITY)
    cut_in_gap: tuple[float, float] = spec_field((10.0, 25.0), DISTANCE)
    prefix = "traffic"


class _JerkAction(ActionType):
    """BusDecel-v0's action: a normalised jerk in [-1, 1] (times ``config["max_jerk"]``)."""

    def __init__(self, env: BusTrafficEnv) -> None:
        super().__init__(env)
        self._space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.last_action = np.zeros(1, dtype=np.float32)
        self.clipped = False

    def space(self) -> spaces.Box:
        return self._space

    @property
    def vehicle_class(self) -> type:
        return BusVehicle

    def act(self, action: Any) -> None:
        u, self.clipped = read_action(action)
        self.last_action[0] = u
        env = self.env
        env.vehicle.jerk_command = u * env.max_jerk


class _BusObservation(ObservationType):
    """BusDecel-v0's observation fields plus the curvature preview, computed directly (none of
    highway-env's generic observation types, which are slow)."""

    def space(self) -> spaces.Box:
        return self.env._observation_space

    def observe(self) -> np.ndarray:
        return self.env._observe()


class BusTrafficEnv(BusConfigured, EpisodeSpec, AbstractEnv):
    """
    ## Description

    BusDecel-v0's bus (Mifsud, Ciocca & Wieber, ICRA 2021) as the ego vehicle of a highway-env
    scene: a 12 m x 2.55 m bus with exact piecewise-constant-jerk longitudinal dynamics
    (`bus_env.dynamics`, eq. (2)) and simulated standing passengers (`bus_env.passengers`),
    steered along the rightmost lane of a road network of straights and curves by highway-env's
    steering controller. Traffic is highway-env's IDM/MOBIL cars: one may lead in the bus lane,
    cars in the bus lane brake hard at random, cars of the next lane may cut in ahead of the bus;
    static obstacles appear in the lane, pedestrians wait on the sidewalk and some step in
    (Sec. VII). The route ends at the bus's terminal stop.

    Curves: the lateral acceleration v²κ (κ the bus lane's curvature at the bus centre) counts
    against the comfort limit a_c and the passenger-safety limit a_max together with the
    longitudinal one, as the magnitude sqrt(a² + (v²κ)²), in the reward, the cost and the
    `comfort_excess` / `safety_excess` infos; a second population of standing passengers
    balances laterally against v²κ (wider support: feet side by side).

    ## Action Space

    BusDecel-v0's: `Box(-1, 1, (1,), float32)`, the normalised jerk (times `max_jerk`, m/s^3).

    ## Observation Space

    BusDecel-v0's 28 fields in the same order (`bus_env.observation.OBSERVATION_FIELDS`; no
    traffic lights or bus stops here: their fields read "none", the terminal is the stop line),
    followed by the curvature preview `curvature_<d>m` for d in `curvature_preview` (default
    0, 10, ..., 100): the bus lane's signed curvature of largest magnitude (1/m, positive in
    left turns, 0 beyond the road) on [d_i, d_{i+1}) ahead of the bus centre (the last bin as
    long as the one before). Obstacles are what lies in the bus's corridor (its width plus
    `corridor_margin` on each side) ahead along the lane.

    ## Rewards

    BusDecel-v0's terms and weights (`bus_env.reward`, `config["reward"]`), `_rewards()` (and
    `info["rewards"]`) returns them unweighted, with the comfort and safety integrals taken over
    the combined acceleration (sampled, see `bus_env.excess.combined_excess`). `info["cost"]`:
    collision + new passenger falls + 1 if the combined acceleration exceeded a_max.

    ## Episode End

    Terminated on a collision, on arriving stopped at the terminal or overshooting it;
    truncated at `time_limit` (s).

    ## Arguments

    `gym.make("BusTraffic-v0", config={...}, render_mode=None | "rgb_array" | "human")`; config
    merged over `default_config()`, unknown keys and bad values are a ValueError naming the key
    and its range (`bus_env.bus_config.BUS_KEYS`, `TRAFFIC_KEYS`).
    Besides BusDecel-v0's bus keys: `road` (pieces, see `bus_env.traffic_road.parse_road`),
    `lanes`, `lane_width`, `speed_limit` (cars' top speed, m/s), `terminal`, `terminal_margin`,
    `curvature_preview`, `corridor_margin`, `traffic` (`TrafficSpawn`), `obstacles`
    (`ObstacleSpawn`), `pedestrians` (`PedestrianSpawn`), `lateral_passengers`; and
    highway-env's `simulation_frequency` (None = the control frequency 1/dt, else an integer
    multiple of it), `screen_width`, `screen_height`, `scaling`, `centering_position`,
    `show_trajectories`, `render_agent`, `offscreen_rendering`, `real_time_rendering`.
    `policy_frequency` is 1/dt (derived).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    # ------------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The default configuration (a fresh deep copy)."""
        return {
            **bus_defaults(time_limit=90.0),
            "scenario": None,
            "lateral_passengers": {"foot_half_length_range": [0.14, 0.20]},
            "road": [dict(p) for p in DEFAULT_ROAD],
            "lanes": 2,
            "lane_width": 4.0,
            "speed_limit": 13.89,
            "terminal": True,
            "terminal_margin": 15.0,
            "curvature_preview": list(DEFAULT_PREVIEW),
            "corridor_margin": 0.3,
            "traffic": TrafficSpawn().as_dict(),
            "obstacles": ObstacleSpawn().as_dict(),
            "pedestrians": PedestrianSpawn().as_dict(),
            # highway-env's keys (read by its viewer)
            "simulation_frequency": None,
            "policy_frequency": None,
            "screen_width": 800,
            "screen_height": 300,
            "centering_position": [0.35, 0.5],
            "scaling": 4.0,
            "show_trajectories": False,
            "render_agent": True,
            "offscreen_rendering": None,
            "real_time_rendering": False,
            "neighbour_vehicles_connected_lanes": False,
        }

    def __init__(self, config: Mapping[str, Any] | None = None,
                 render_mode: str | None = None) -> None:
        check_render_mode(render_mode, self.metadata["render_modes"])
        self._options: dict[str, Any] = {}
        self._report: dict[str, Any] | None = None
        super().__init__(dict(config) if config else None, render_mode)

    def configure(self, config: Mapping[str, Any] | None) -> None:
        """Merge ``config`` over the defaults, validate it and rebuild the components."""
        cfg = merge(self.default_config(), config or {}, _OPEN_KEYS)
        self.apply_bus_config(cfg)
        own = check_table(cfg, TRAFFIC_KEYS)
        self.terminal_margin = own["terminal_margin"]
        self.corridor_margin = own["corridor_margin"]
        self._lateral_config = passenger_config("lateral_passengers", cfg["lateral_passengers"])
        self.traffic = TrafficSpawn.from_dict(cfg["traffic"])
        self.obstacle_spawn = ObstacleSpawn.from_dict(cfg["obstacles"])
        self.pedestrian_spawn = PedestrianSpawn.from_dict(cfg["pedestrians"])
        # road
        width = own["lane_width"]
        if width < self.params.width:
            raise ValueError(f"config['lane_width'] ({width} m) must be at least the bus width "
                             f"({self.params.width} m)")
        self.frame = RouteFrame(parse_road(cfg["road"]), own["lanes"], width,
                                own["speed_limit"])
        self._start_offset = self.params.length + 5.0
        self._stop_line = self.frame.length - self.terminal_margin
        if self._stop_line <= self._start_offset + 1.0:
            raise ValueError(f"config['road'] is {self.frame.length:.1f} m long, too short for "
                             f"the bus and the terminal_margin")
        dist = own["curvature_preview"]
        self._preview = dist
        self._preview_ends = dist[1:] + [2.0 * dist[-1] - dist[-2]]
        # highway-env frequencies: one policy step = `substeps` simulation steps
        policy_hz = 1.0 / self.dt
        f = own["policy_frequency"]
        if f is not None and abs(f - policy_hz) > 1e-9 * policy_hz:
            raise ValueError(f"config['policy_frequency'] is 1/dt = {policy_hz:g} Hz "
                             f"(derived), got {f!r}")
        sim = own["simulation_frequency"]
        if sim is None:
            self._substeps = 1
        else:
            k = round(sim / policy_hz)
            if k < 1 or abs(k * policy_hz - sim) > 1e-6 * sim:
                raise ValueError(f"config['simulation_frequency'] must be an integer multiple "
                                 f"of 1/dt = {policy_hz:g} Hz, got {sim!r}")
            self._substeps = int(k)
        cfg["policy_frequency"] = policy_hz
        cfg["simulation_frequency"] = policy_hz * self._substeps
        if cfg["offscreen_rendering"] is None:
            cfg["offscreen_rendering"] = self.render_mode != "human"
        self.config = cfg
        self._build()

    def _build(self) -> None:
        lim, act = self.limits, self.actuator
        sim_dt = self.dt / self._substeps
        self.dynamics = LongitudinalDynamics(lim, act, sim_dt)
        from lexbus.bus_env.passengers import PassengerPopulation

        self.passengers = (PassengerPopulation(self._passenger_config, self.params)
                           if self._passenger_config is not None else None)
        self.lateral_passengers = (PassengerPopulation(self._lateral_config, self.params)
                                   if self._lateral_config is not None else None)
        tr = self.traffic
        preview_fields = tuple(curvature_field(d) for d in self._preview)
        self.observation_fields: tuple[str, ...] = OBSERVATION_FIELDS + preview_fields
        self.observation_view = ObservationView(self.observation_fields)
        self._packer = ObservationPacker(self.observation_fields, extra=preview_fields)
        self._step_reward = StepReward(self.reward_weights, self.dt, self.params.mass)
        # the longest episode: reset(options={"time_limit": ...}) is accepted up to it
        self.max_time_limit = max(self.time_limit, _TIME_CAP)
        self.max_episode_steps = episode_steps(self.max_time_limit, self.dt)
        self._time_high = self.max_time_limit + self.dt
        low, high = observation_bounds(
            time_limit=self._time_high,
            top_speed=lim.top_speed,
            accel_low=-lim.max_brake_decel,
            accel_high=lim.max_traction_accel,
            desired_speed=max(self.desired_speed, PAPER_NOMINAL_SPEED),
            sensor_range=self.sensor_range,
            obstacle_speed=TrafficCar.MAX_SPEED,
            obstacle_accel_low=-max(TrafficCar.ACC_MAX, tr.brake_decel[1]),
            obstacle_accel_high=TrafficCar.ACC_MAX,
            stop_tolerance=self.stop_tolerance,
            light_ttc=120.0,
            step_in_time=max(self.pedestrian_spawn.time_to_step_in[1], 2.0),
            dwell=1.0,
            accel_command_low=-lim.max_brake_decel + act.offset - lim.max_jerk * act.delay,
            accel_command_high=lim.max_traction_accel + act.offset + lim.max_jerk * act.delay,
            jerk=min(self.max_jerk, lim.max_jerk),
            route_length=self.frame.length + self.stop_tolerance + lim.top_speed * self.dt + 1.0,
        )
        k = max(self.frame.max_curvature, 1e-3)
        n = len(self._preview)
        low = np.concatenate([low, np.full(n, -k, dtype=np.float32)])
        high = np.concatenate([high, np.full(n, k, dtype=np.float32)])
        self._observation_space = spaces.Box(low, high, dtype=np.float32)
        self._action_type = _JerkAction(self)
        self._observation_type = _BusObservation(self)
        self._v_des = self.desired_speed
        self._steps = 0
        self._max_steps = 1
        self.episode_time_limit = self.time_limit
        self.metadata = {"render_modes": list(type(self).metadata["render_modes"]),
                         "render_fps": self._fps(1.0 / self.dt)}

    @staticmethod
    def _fps(hz: float) -> float:
        return int(round(hz)) if abs(hz - round(hz)) < 1e-9 else hz

    # ------------------------------------------------------------------ highway-env recipe
    def define_spaces(self) -> None:
        """The fixed observation and action types (built once per configuration)."""
        self.observation_type = self._observation_type
        self.action_type = self._action_type
        self.observation_space = self._observation_space
        self.action_space = self._action_type.space()

    def update_metadata(self, video_real_time_ratio: float = 1.0) -> None:
        """Frame rate of recorded videos: real time (highway-env's default plays them 2x)."""
        hz = self.config["simulation_frequency"] if self._record_video_wrapper \
            else self.config["policy_frequency"]
        self.metadata = {**self.metadata, "render_fps": self._fps(video_real_time_ratio * hz)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        options = dict(options or {})
        for key in options:
            if key not in _OPTION_KEYS:
                raise ValueError(f"unknown reset option {key!r}; valid: {', '.join(_OPTION_KEYS)}")
        self._options = options
        return super().reset(seed=seed, options=options)

    def _reset(self) -> None:
        """Build the scene: road, bus, traffic, pedestrians (highway-env's ``_reset``)."""
        opts = self._options
        name = opts.get("scenario", self.config["scenario"])
        if name is not None and name not in TRAFFIC_SCENARIOS:
            raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(TRAFFIC_SCENARIOS)}")
        limit = self.time_limit
        if "time_limit" in opts:
            limit = TIME_LIMIT.check("time_limit", opts["time_limit"])
            if limit + self.dt > self._time_high:
                raise ValueError(f"options['time_limit'] must be at most "
                                 f"{self._time_high - self.dt:g} s (the observation bound)")
        seeds = self.np_random.integers(0, 2**63 - 1, size=6)
        r_road, r_spawn, r_speed, r_pass, r_lat, r_noise = (
            np.random.default_rng(int(s)) for s in seeds)
        self._spawn_rng = r_spawn
        self.episode_time_limit = limit
        self._max_steps = episode_steps(limit, self.dt)
        self._steps = 0
        self._sim_steps = 0
        self._scenario_name = name or "random"
        road = TrafficRoad(self.frame, r_road, record_history=self.config["show_trajectories"])
        self.road = road
        v_des = self.desired_speed
        lo, hi = self._ratio
        v0 = v_des * (lo if lo == hi else float(r_speed.uniform(lo, hi)))
        self._v_des = v_des
        self.dynamics.reset(0.0, v0, 0.0, r_noise)
        if self.passengers is not None:
            self.passengers.reset(r_pass)
        if self.lateral_passengers is not None:
            self.lateral_passengers.reset(r_lat)
        self._causes = CauseTracker(FallCauseRules.from_params(self.params), self.dt)
        self._causes.reset(0.0, v0)
        bus = BusVehicle(road, self.dynamics, self._start_offset, self.params.length,
                         self.params.width)
        road.vehicles.append(bus)
        road.bus = bus
        self.controlled_vehicles = [bus]
        self._next_obstacle = _INF
        if name == "brake-cutin":
            self._scene_brake_cutin(v0)
        elif name is None:
            self._scene_random(r_spawn)
        road.refresh()
        self._report = None
        self._scan()

    # ------------------------------------------------------------------ scenes
    def _car(self, s: float, lane: int, speed: float, target: float | None = None,
             lane_change: bool = True) -> TrafficCar:
        frame, road = self.frame, self.road
        index = frame.lane_index(s, lane)
        car = TrafficCar(road, frame.position(s, frame.lateral_of_lane(lane)), frame.heading(s),
                         speed, target_lane_index=index,
                         target_speed=speed if target is None else target,
                         enable_lane_change=lane_change)
        car.lane_index, car.lane = index, road.network.get_lane(index)
        car.check_collisions = False
        road.vehicles.append(car)
        road.locate(car)
        return car

    def _scene_brake_cutin(self, v0: float) -> None:
        """A lead car 40 m ahead at 10 m/s brakes at 6 m/s^2 at t = 6 s for 3 s (it stops);
        a faster car of the next lane cuts in 8 m ahead of the bus afterwards."""
        front = self._start_offset
        bus_lane = self.frame.bus_lane
        lead = self._car(front + 40.0 + 0.5 * TrafficCar.LENGTH, bus_lane, 10.0,
                         lane_change=False)
        lead.schedule_brake(6.0, 6.0, 3.0)
        if bus_lane >= 1:
            cut = self._car(front - 30.0, bus_lane - 1, 13.0, lane_change=False)
            cut.cut_in(8.0)

    def _scene_random(self, rng: np.random.Generator) -> None:
        tr = self.traffic
        frame = self.frame
        front = self._start_offset
        bus_lane = frame.bus_lane
        half = 0.5 * TrafficCar.LENGTH

        def draw(pair: tuple[float, float]) -> float:
            return pair[0] if pair[0] == pair[1] else float(rng.uniform(*pair))

        def count(pair: tuple[float, float]) -> int:
            return int(rng.integers(int(pair[0]), int(pair[1]) + 1))

        if rng.random() < tr.lead_probability:
            s = front + draw(tr.lead_gap) + half
            for i in range(1 + count(tr.lane_followers)):
                if s > self._stop_line - 10.0:
                    break
                car = self._car(s, bus_lane, draw(tr.lead_speed))
                car.randomize_behavior()
                if tr.brake_rate > 0.0:
                    car.random_braking(tr.brake_rate, tr.brake_decel, tr.brake_duration)
                s += 25.0 + 15.0 * float(rng.random()) + (i + 1) * 5.0
        if frame.lanes > 1:
            n = count(tr.other_vehicles)
            placed: list[tuple[int, float]] = []
            v_bus = self.dynamics.speed
            for _ in range(n):
                lane = int(rng.integers(0, bus_lane))
                cuts = lane == bus_lane - 1 and rng.random() < tr.cut_in_probability
                if cuts:  # starts beside or behind the bus and overtakes it
                    s = front - float(rng.uniform(5.0, 40.0))
                    hi = min(max(v_bus + 1.0, tr.other_speed[1]), frame.speed_limit)
                    speed = float(rng.uniform(min(v_bus + 1.0, hi), hi))
                else:
                    s = front + draw(tr.other_span)
                    speed = draw(tr.other_speed)
                if s < half or s > frame.length - 20.0:
                    continue
                if any(lane == ln and abs(s - sp) < 12.0 for ln, sp in placed):
                    continue
                placed.append((lane, s))
                car = self._car(s, lane, speed)
                car.randomize_behavior()
                if cuts:
                    car.cut_in(draw(tr.cut_in_gap))
        ps = self.pedestrian_spawn
        if ps.per_km > 0.0:
            lo_s = front + ps.min_distance
            n = int(rng.poisson(ps.per_km * max(0.0, self._stop_line - lo_s) / 1000.0))
            for s in np.sort(rng.uniform(lo_s, self._stop_line, size=n)):
                steps_in = bool(rng.random() < ps.step_in_probability)
                ped = RoadPedestrian(
                    self.road, float(s), 0.5 * frame.lane_width + 1.0,
                    time_to_step_in=draw(ps.time_to_step_in), steps_in=steps_in,
                    trigger_distance=draw(ps.trigger_distance), clear_time=draw(ps.clear_time),
                    lat_in=self._lat_in(RoadPedestrian.WIDTH))
                self.road.objects.append(ped)
        if self.obstacle_spawn.rate > 0.0:
            self._next_obstacle = float(rng.exponential(1.0 / self.obstacle_spawn.rate))

    def _lat_in(self, width: float) -> float:
        """Lateral offset (m) at which a road user of that width enters the bus corridor."""
        return 0.5 * self.params.width + self.corridor_margin + 0.5 * width

    def _spawn_obstacle(self, t: float) -> None:
        sp, rng = self.obstacle_spawn, self._spawn_rng
        d = float(rng.uniform(*sp.distance))
        person = bool(rng.random() < sp.person_probability)
        lo, hi = sp.clear_time
        clear = hi if lo == hi else float(rng.uniform(lo, hi))
        self._next_obstacle = t + float(rng.exponential(1.0 / sp.rate))
        bus = self.vehicle
        s = bus.s_front + d
        if s > self._stop_line - 5.0:
            return
        road = self.road
        for v in road.vehicles:  # not onto a car of the bus lane
            if v is not bus:
                c = road.coords[id(v)]
                if abs(c[1]) < 0.5 * self.frame.lane_width and abs(c[0] - s) < 10.0:
                    return
        if person:
            obj: Any = RoadPedestrian(road, s, 0.0, kind="person", state="in_lane",
                                      clear_at=t + clear)
        else:
            obj = RoadObstacle(road, self.frame.position(s), self.frame.heading(s), t + clear)
        road.objects.append(obj)
        road.locate(obj)
        road.events.append({"time": t, "kind": "obstacle", "object": obj.kind})

    # ------------------------------------------------------------------ simulation
    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """highway-env's ``step``, once the action is known to be good and the env reset: a bad
        action (``read_action``'s TypeError / ValueError) or a step before ``reset`` raises
        with nothing changed (highway-env advances its clock before it acts)."""
        if self.road is None:
            raise ResetNeeded("BusTraffic-v0: call reset() before step()")
        read_action(action)
        return super().step(action)

    def true_state(self) -> tuple[np.ndarray, float, float, float]:
        """``(observation, time, speed, accel)`` of the bus as the last ``step`` / ``reset``
        left it: a fresh copy of the observation it returned and, as float64, its
        ``info["time"]`` (s), ``info["speed"]`` (m/s) and ``info["accel"]`` (m/s^2), exactly.
        No side effects; ``ResetNeeded`` before the first ``reset``."""
        if self.road is None:
            raise ResetNeeded("BusTraffic-v0: call reset() before true_state()")
        dyn = self.dynamics
        return (self._observe(), float(self._steps * self.dt), float(dyn.speed),
                float(dyn.accel))

    def __getstate__(self) -> dict[str, Any]:
        # pickles hold the whole simulation but not the viewer (a window or a surface) nor a
        # video recorder, like highway-env's own deepcopy; a copy opens its own viewer
        state = self.__dict__.copy()
        state["viewer"] = None
        state["_record_video_wrapper"] = None
        return state

    def _simulate(self, action: Any = None) -> None:
        """One control period: ``substeps`` highway-env simulation steps with the same jerk."""
        self.action_type.act(action)
        bus: BusVehicle = self.vehicle
        road: TrafficRoad = self.road
        dyn = self.dynamics
        sim_dt = dyn.dt
        x0, v0 = dyn.position, dyn.speed
        s_c0 = bus.s_centre
        segments: list[Segment] = []
        jolt = 0.0
        for k in range(self._substeps):
            road.act()
            road.step(sim_dt)
            jolt = max(jolt, getattr(dyn, "stop_jolt", 0.0))
            self._sim_steps += 1
            t = self._sim_steps * sim_dt
            road.time = t
            segments.extend(bus.segments)
            for obj in road.objects:
                if isinstance(obj, RoadPedestrian):
                    obj.advance(t, sim_dt, bus.s_front)
            road.refresh()
            if k < self._substeps - 1:
                self._automatic_rendering()
        self.enable_auto_render = False
        self._steps += 1
        t1 = self._steps * self.dt
        road.time = t1
        self._cleanup(t1)
        scan = self._scan()
        # accelerations: longitudinal exact, combined with v^2 kappa
        frame = self.frame
        p = self.params
        if frame.peak_curvature(s_c0, bus.s_centre + 1e-9) == 0.0:
            comfort, safety = limit_excess(segments, p.comfort_accel, p.safety_accel)
            lat_peak = 0.0
        else:
            comfort, safety, lat_peak = combined_limit_excess(
                segments, s_c0, v0, frame.curvature_at, p.comfort_accel, p.safety_accel)
        steps = falls = 0
        margin = 1.0
        if self.passengers is not None:
            rep = self.passengers.step(segments)
            steps, falls, margin = rep.new_steps, rep.new_falls, rep.min_margin
        lat_steps = lat_falls = 0
        if self.lateral_passengers is not None:
            rep = self.lateral_passengers.step(self._lateral_segments(segments, s_c0, v0))
            lat_steps, lat_falls = rep.new_steps, rep.new_falls
            margin = min(margin, rep.min_margin)
        # one cause per step: the longitudinal passengers' (bus motion), else "lateral"
        cause = self._causes.update(dyn.accel, dyn.applied_jerk, dyn.speed, steps + falls)
        if not cause and lat_steps + lat_falls:
            cause = "lateral"
        # events
        collision, kind, impact = scan["collision"], scan["collision_kind"], scan["impact"]
        if bus.crashed and not collision:  # highway-env's polygons touched (e.g. side swipe)
            other = bus.crashed_with
            speed = other.speed if isinstance(other, TrafficCar) else 0.0
            collision, kind, impact = True, self._kind(other), max(0.0, dyn.speed - speed)
        arrived = overshoot = missed = False
        stop_error = None
        front = bus.s_front
        if self.config["terminal"]:
            if front > self._stop_line + self.stop_tolerance:
                overshoot = missed = True
            elif dyn.at_rest and front >= self._stop_line - self.stop_tolerance and not collision:
                arrived = True
                stop_error = front - self._stop_line
        if t1 >= self._next_obstacle:
            self._spawn_obstacle(t1)
        self._report = {
            "segments": segments, "dx": dyn.position - x0, "collision": collision,
            "collision_kind": kind, "impact_speed": impact, "comfort": comfort,
            "safety": safety, "lateral_peak": lat_peak,
            "passenger_steps": steps + lat_steps, "passenger_falls": falls + lat_falls,
            "lateral_steps": lat_steps, "lateral_falls": lat_falls, "margin": margin,
            "cause": cause,
            "arrived": arrived, "overshoot": overshoot, "missed": missed,
            "stop_error": stop_error, "end_of_road": front >= frame.length, "stop_jolt": jolt,
        }
        self._report["terms"] = self._step_reward.terms(
            self._v_des, dyn.position - x0, float(self.action_type.last_action[0]), comfort[2],
            safety[2], steps + lat_steps, falls + lat_falls, collision, impact, False, missed,
            arrived)

    def _lateral_segments(self, segments: list[Segment], s0: float, v0: float
                          ) -> list[Segment]:
        """v^2 kappa along the segments, linear between their ends (lateral passengers)."""
        out: list[Segment] = []
        s, v = s0, v0
        kappa_at = self.frame.curvature_at
        lat0 = v * v * kappa_at(s)
        for d, a0, j in segments:
            s += d * (v + d * (0.5 * a0 + d * j / 6.0))
            v += d * (a0 + 0.5 * j * d)
            lat1 = v * v * kappa_at(s)
            out.append((d, lat0, (lat1 - lat0) / d if d > 0.0 else 0.0))
            lat0 = lat1
        return out

    def _cleanup(self, t: float) -> None:
        road = self.road
        end = self.frame.length + 20.0
        keep = []
        for v in road.vehicles:
            if v is not road.bus and road.coords[id(v)][0] > end:
                road.forget(v)
            else:
                keep.append(v)
        road.vehicles = keep
        objs = []
        for o in road.objects:
            if getattr(o, "state", None) == "gone" or getattr(o, "clear_at", _INF) <= t:
                road.forget(o)
            else:
                objs.append(o)
        road.objects = objs

    def _scan(self) -> dict[str, Any]:
        """What lies in the bus's corridor ahead (nearest obstacle, collisions) and the next
        pedestrians on the sidewalk; cached for the observation."""
        road, frame, bus = self.road, self.frame, self.vehicle
        R = self.sensor_range
        front = bus.s_front
        rear = front - bus.LENGTH
        blat = bus.lateral
        half_bus = 0.5 * bus.WIDTH
        margin = self.corridor_margin
        ct = self.contact_tolerance
        best_d, best = R, None
        collision, kind, impact = False, None, 0.0
        peds: list[tuple[float, float]] = []
        coords = road.coords
        # how far the corners of the bus's rectangle reach beyond its front's arc length: on a
        # curve (inner front corner) and with a heading error (highway-env's polygons collide)
        s_c = bus.s_centre
        bus_over = (0.25 * bus.LENGTH * bus.WIDTH * abs(frame.curvature_at(front))
                    + half_bus * abs(math.sin(bus.heading - frame.heading(s_c))))
        for group in (road.vehicles, road.objects):
            for o in group:
                if o is bus:
                    continue
                s, lat, _ = coords[id(o)]
                psi = o.heading - frame.heading(s)
                c, sn = abs(math.cos(psi)), abs(math.sin(psi))
                hw = 0.5 * (o.WIDTH * c + o.LENGTH * sn)
                hl = 0.5 * (o.LENGTH * c + o.WIDTH * sn)
                if isinstance(o, RoadPedestrian):
                    hw = hl = 0.5 * o.WIDTH
                    if o.state in ("waiting", "walking") and o.lat > o.lat_in:
                        # the distance they will have as an obstacle once in the corridor
                        d = s - hl - front - bus_over - hl * hw * abs(
                            frame.curvature_at(s)) - BODY_MARGIN
                        if 0.0 <= d <= R:
                            peds.append((d, o.remaining()))
                        continue
                gap = abs(lat - blat) - half_bus - hw
                # in the corridor: the bus's own (it may be off its lane's centre by a few dm on
                # a curve) or its lane's, where pedestrians step in (RoadPedestrian.lat_in)
                if (gap >= margin and abs(lat) - half_bus - hw >= margin) or s + hl < rear:
                    continue
                d = s - hl - front
                speed = 0.0
                if isinstance(o, TrafficCar):
                    speed = max(0.0, o.speed * math.cos(psi))
                if d < -ct and gap < 0.0:  # the bodies interpenetrate along the lane
                    if not collision:
                        collision, kind = True, self._kind(o)
                        impact = max(0.0, self.dynamics.speed - speed)
                # sensed distance: conservative for the rectangles' corners (see bus_over)
                d -= bus_over + hl * hw * abs(frame.curvature_at(s)) + hw * sn + BODY_MARGIN
                if d < best_d:
                    best_d, best = d, (o, speed)
        self._scan_result = {"distance": best_d, "nearest": best, "pedestrians": sorted(peds),
                             "collision": collision, "collision_kind": kind, "impact": impact}
        return self._scan_result

    @staticmethod
    def _kind(obj: Any) -> str:
        if isinstance(obj, TrafficCar):
            return "vehicle"
        return str(getattr(obj, "kind", "object"))

    # ------------------------------------------------------------------ observation
    def _observe(self) -> np.ndarray:
        scan = self._scan_result
        dyn = self.dynamics
        bus: BusVehicle = self.vehicle
        R = self.sensor_range
        o_p = o_v = o_a = o_pers = o_veh = 0.0
        o_d = R
        if scan["nearest"] is not None:
            obj, speed = scan["nearest"]
            o_p, o_d = 1.0, max(0.0, scan["distance"])
            if isinstance(obj, TrafficCar):
                o_veh, o_v, o_a = 1.0, speed, obj.accel
            elif isinstance(obj, RoadPedestrian):
                o_pers = 1.0
        s_p = s_term = 0.0
        s_d = R
        front = bus.s_front
        if self.config["terminal"]:
            d = self._stop_line - front
            if d <= R:
                s_p, s_term = 1.0, 1.0
                s_d = max(d, -self.stop_tolerance)
        peds = scan["pedestrians"]
        p_p, (p_d, p_t) = (1.0, peds[0]) if peds else (0.0, (R, 0.0))
        q_p, (q_d, q_t) = (1.0, peds[1]) if len(peds) > 1 else (0.0, (R, 0.0))
        seen = WorldReading(
            obstacle_present=o_p, obstacle_distance=o_d, obstacle_speed=o_v, obstacle_accel=o_a,
            obstacle_is_person=o_pers, obstacle_is_vehicle=o_veh,
            stop_present=s_p, stop_distance=s_d,
            light_present=0.0, light_distance=R, light_is_red=0.0, light_time_to_change=0.0,
            pedestrian_present=p_p, pedestrian_distance=p_d, pedestrian_time_to_step_in=p_t,
            light_is_amber=0.0, stop_is_terminal=s_term, dwell_remaining=0.0,
            pedestrian2_present=q_p, pedestrian2_distance=q_d, pedestrian2_time_to_step_in=q_t)
        return self._packer.pack(self._steps * self.dt, dyn.speed, dyn.accel, self._v_des,
                                 dyn.accel_command, dyn.applied_jerk if self._steps else 0.0,
                                 dyn.position, seen, self._preview_values(bus.s_centre))

    def _preview_values(self, s_c: float) -> tuple[float, ...]:
        """The curvature preview fields (1/m) from the bus centre at ``s_c`` (m)."""
        peak = self.frame.peak_curvature
        return tuple([peak(s_c + a, s_c + b) for a, b in zip(self._preview, self._preview_ends,
                                                              strict=True)])

    # ------------------------------------------------------------------ rewards and ends
    def _terms(self) -> RewardTerms:
        """The unweighted reward terms of the last step (``bus_env.reward``)."""
        r = self._report
        return NO_TERMS if r is None else r["terms"]

    def _rewards(self, action: Any) -> dict[str, float]:
        """The unweighted reward terms of the last step (signed: positive is good)."""
        return self._terms()._asdict()

    def _reward(self, action: Any) -> float:
        """BusDecel-v0's reward: the weighted sum of :meth:`_rewards`."""
        return self._step_reward.weighted(self._terms())

    def _is_terminated(self) -> bool:
        r = self._report
        return bool(r is not None and (r["collision"] or r["arrived"] or r["overshoot"]))

    def _is_truncated(self) -> bool:
        r = self._report
        if self._is_terminated():
            return False
        return bool(self._steps >= self._max_steps or (r is not None and r["end_of_road"]))

    def _info(self, obs: Any, action: Any = None) -> dict[str, Any]:
        dyn = self.dynamics
        bus: BusVehicle = self.vehicle
        r = self._report
        if r is None:  # reset
            return {"time": 0.0, "position": dyn.position, "speed": dyn.speed,
                    "accel": dyn.accel, "scenario": self._scenario_name,
                    "scenario_description": {"vehicles": len(self.road.vehicles) - 1,
                                             "objects": len(self.road.objects),
                                             "road_length": self.frame.length},
                    "cost": 0.0}
        kappa = self.frame.curvature_at(bus.s_centre)
        lat = dyn.speed * dyn.speed * kappa
        cost = step_cost(r["passenger_falls"], r["safety"][1], r["collision"])
        new_events = [e for e in self.road.events if e["time"] > (self._steps - 1) * self.dt
                      - 1e-9]
        return {
            "cost": cost,
            "collision": r["collision"],
            "collision_kind": r["collision_kind"],
            "impact_speed": r["impact_speed"],
            "time": self._steps * self.dt,
            "position": dyn.position,
            "speed": dyn.speed,
            "accel": dyn.accel,
            "jerk": dyn.applied_jerk,
            "comfort_excess": r["comfort"][0],
            "comfort_excess_time": r["comfort"][1],
            "comfort_excess_area": r["comfort"][2],
            "safety_excess": r["safety"][0],
            "safety_excess_time": r["safety"][1],
            "safety_excess_area": r["safety"][2],
            "stop_jolt": r["stop_jolt"],
            "passenger_steps": r["passenger_steps"],
            "passenger_falls": r["passenger_falls"],
            "passenger_min_margin": r["margin"],
            "passenger_event_cause": r["cause"],
            "lateral_passenger_steps": r["lateral_steps"],
            "lateral_passenger_falls": r["lateral_falls"],
            "action_clipped": self.action_type.clipped,
            "red_light_violation": False,
            "stop_served": False,
            "stop_missed": r["missed"],
            "stop_error": r["stop_error"],
            "arrived": r["arrived"],
            "terminal_overshoot": r["overshoot"],
            "scenario": self._scenario_name,
            "curvature": kappa,
            "lateral_accel": lat,
            "lateral_accel_peak": r["lateral_peak"],
            "combined_accel": math.hypot(dyn.accel, lat),
            "crashed": bool(bus.crashed),
            "events": new_events,
            "rewards": self._rewards(action),
        }

    @property
    def traffic_events(self) -> list[dict[str, Any]]:
        """Everything the traffic did so far this episode (hard brakes, cut-ins, ...)."""
        return list(self.road.events) if self.road is not None else []

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        """highway-env's ``EnvViewer`` (``rgb_array`` or ``human``)."""
        if self.render_mode is None:
            warn_no_render_mode()
            return None
        if self.road is None:
            raise RuntimeError("call reset() before render()")
        if self.viewer is None:
            self.viewer = EnvViewer(self)
            # highway-env skips drawing when SDL_VIDEODRIVER=dummy; offscreen drawing works
            self.viewer.enabled = True
        return super().render()
