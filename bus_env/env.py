"""``BusDecel-v0``: a self-driving transit bus decelerating comfortably and safely.

The Gymnasium environment around :mod:`lexbus.bus_env.dynamics` (the bus),
:mod:`lexbus.bus_env.scenario` (the road) and :mod:`lexbus.bus_env.passengers` (who stands inside).
See :class:`BusDecelEnv`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from lexbus.bus_env.bus_config import BUS_OPEN_KEYS, TIME_LIMIT, BusConfigured, bus_defaults
from lexbus.bus_env.config import Choice, Integer, Real, Spec, check_table, merge
from lexbus.bus_env.dynamics import LongitudinalDynamics
from lexbus.bus_env.excess import ACCEL_LIMIT_TOLERANCE, limit_excess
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
    observation_bounds,
)
from lexbus.bus_env.reward import StepReward, step_cost
from lexbus.bus_env.scenario import (
    PAPER_FIG9_TIME_LIMIT,
    PAPER_NOMINAL_SPEED,
    PAPER_ROUTE_LENGTH,
    PAPER_TIME_LIMIT,
    SCENARIO_NAMES,
    SPAWN_MODELS,
    ScenarioConfig,
    World,
    named_world,
    random_world,
)

__all__ = ["ACCEL_LIMIT_TOLERANCE", "DECEL_KEYS", "RENDER_VIEWERS", "BusDecelEnv"]

#: ``config["render"]["viewer"]`` values: highway-env's ``EnvViewer`` or the pygame drawing.
RENDER_VIEWERS = ("highway-env", "pygame")

#: BusDecel-v0's own keys besides the shared bus keys (``bus_env.bus_config``) and the spawn
#: models (checked by their dataclasses), with their ranges (SI units, px).
DECEL_KEYS: dict[str, Spec] = {
    "route_length": Real(1.0, 1e5, "m"),
    "scenario": Choice(SCENARIO_NAMES, none_ok=True),
    "render.width": Integer(16, 8192, "px"),
    "render.height": Integer(16, 8192, "px"),
    "render.view_behind": Real(0.0, 1e4, "m"),
    "render.view_ahead": Real(1.0, 1e4, "m"),
    "render.viewer": Choice(RENDER_VIEWERS),
}

_OPTION_KEYS = ("scenario", "time_limit")


class BusDecelEnv(BusConfigured, EpisodeSpec, gym.Env):
    """
    ## Description

    A 12 m, 19 t self-driving transit bus drives along a one-lane route with standing passengers
    on board (Mifsud, Ciocca & Wieber, "Comfortable and Safe Decelerations for a Self-Driving
    Transit Bus", ICRA 2021). It should keep its desired speed as long as possible (LexP (3)),
    stay below the comfort limit a_c = 1.23 m/s^2 on |a| whenever it can (eq. (4)), never exceed
    the passenger-safety limit a_max = 3.7 m/s^2 unless told to avoid a collision at all cost
    (Secs. III-IV), stop at red lights, bus stops and the terminal, and avoid obstacles that
    appear suddenly, lead vehicles that brake, and pedestrians who step in (Sec. VII).

    The bus is a triple integrator driven by piecewise-constant jerk (eq. (2), appendix (13)),
    integrated exactly over each control period, never rolling backwards; the sudden drop of
    deceleration when it stops reaches the passengers as a jolt (Sec. VI). Standing passengers
    are simulated as linear inverted pendulums (Sec. II) who take recovery steps and may fall.
    Optional actuator realism reproduces the paper's bus: 0.2 s delay, 0.42 m/s^2 extra
    deceleration (Sec. VI).

    ## Action Space

    `Box(-1, 1, (1,), float32)`: the normalised jerk; jerk (m/s^3) = action * `max_jerk`, held
    for `dt` s, then limited to the physical `limits.max_jerk`. Out-of-range actions are clipped
    (`info["action_clipped"]`); a NaN or infinite action is a `ValueError`.

    ## Observation Space

    `Box(low, high, (28,), float32)` with named fields (`env.unwrapped.observation_fields`;
    read them with `bus_env.observation.ObservationView`, never by hard-coded index):

    - `time` (s) since the episode started;
    - `speed` (m/s), `accel` (m/s^2, actual), `desired_speed` (m/s);
    - `obstacle_present`, `obstacle_distance` (m): nearest obstacle ahead (object, person or a
      lead vehicle's rear) within `sensor_range`, distance = `sensor_range` if none;
      `obstacle_speed` (m/s), `obstacle_accel` (m/s^2): its motion, 0 if static;
      `obstacle_is_person`, `obstacle_is_vehicle`: its kind;
    - `stop_present`, `stop_distance` (m): next stop line the bus must stop at (a red/amber
      light, an unserved bus stop, the terminal);
    - `light_present`, `light_distance` (m), `light_is_red`, `light_time_to_change` (s): the
      next traffic light;
    - `pedestrian_present`, `pedestrian_distance` (m), `pedestrian_time_to_step_in` (s): the
      next pedestrian on the sidewalk (Sec. VII);
    - `light_is_amber`, `stop_is_terminal`, `dwell_remaining` (s): more about light and stop;
    - `accel_command` (m/s^2): the commanded acceleration (differs from `accel` by the
      actuator offset and delay, Sec. VI); `jerk` (m/s^3): the last commanded jerk;
    - `position` (m): the bus front along the route;
    - `pedestrian2_present`, `pedestrian2_distance` (m), `pedestrian2_time_to_step_in` (s): the
      pedestrian after the next one (beyond the paper's next-pedestrian heuristic).

    ## Rewards

    Per step, with the weights of `config["reward"]` (defaults in brackets), v̄ = Δx/dt:

    - `progress` [1.0] * dt * min(v̄, v_des)/v_des: 1 per second driven at the desired speed;
    - minus `overspeed` [1.0] * dt * max(0, v̄ - v_des)/v_des;
    - minus `comfort` [1.0] * ∫ max(0, |a| - a_c) dt (m/s) and `safety` [10.0] *
      ∫ max(0, |a| - a_max) dt, both exact over the step (limits met within 1e-6 m/s^2,
      ``ACCEL_LIMIT_TOLERANCE``: a plan riding a limit is round-off above it, not beyond it);
    - minus `jerk` [0.05] * dt * (jerk / max_jerk)^2;
    - minus `passenger_step` [1.0] per recovery step and `passenger_fall` [20.0] per fall;
    - minus `collision` [50.0] + `collision_energy` [100.0] * E on a collision, E = ½ m v² the
      impact energy in MJ (v relative to a lead vehicle; ~1.17 MJ at 40 km/h);
    - minus `red_light` [20.0] for crossing a red stop line, `missed_stop` [10.0] for passing a
      bus stop or the terminal without stopping; plus `arrival` [10.0] on arriving at the
      terminal.

    `info["cost"]` (safety-gymnasium convention, >= 0) counts the safety violations of the step:
    collision + red-light violation + new passenger falls + 1 if |a| exceeded a_max.
    Also in `info`: the step's peak excess, time and integral above a_c and a_max
    (`comfort_excess`, `comfort_excess_time`, `comfort_excess_area`, and `safety_*`), the
    passengers' new `passenger_steps` and `passenger_falls`, `stop_jolt` (|a| just before the bus
    came to rest in this step, m/s^2), collision, stop and arrival events.

    ## Starting State

    x = 0, a = 0 (commanded; with the actuator offset the actual one is -offset), speed = a
    uniform fraction `initial_speed_ratio` of the desired speed (named scenarios: their own).
    Without `options["scenario"]` (or `config["scenario"]`) the world is drawn from the spawn
    models `obstacles`, `lead_vehicles`, `lights`, `pedestrians`, `bus_stops`; named scenarios
    are the paper's (`paper-fig2` ... `paper-fig6`, `paper-fig9`, see `bus_env.scenario`).

    ## Episode End

    Terminated on a collision, on arriving stopped within `stop_tolerance` of the terminal, or on
    passing the terminal beyond it; truncated at `time_limit` s (named scenarios: their own;
    `options["time_limit"]` overrides).

    ## Arguments

    `gym.make("lexbus:BusDecel-v0", config={...}, render_mode=None | "rgb_array" | "human")`;
    `config` is merged over `BusDecelEnv.default_config()` (nested dicts merged; unknown keys and
    bad values are a `ValueError` naming the key and its range, see `bus_env.bus_config.BUS_KEYS`
    and `DECEL_KEYS`):

    - `dt` [0.1] control period (s); `max_jerk` [10.0] action scale (m/s^3);
    - `desired_speed` [11.11] (m/s); `initial_speed_ratio` [[1, 1]] fraction of it;
    - `sensor_range` [100] (m); `time_limit` [180] (s); `route_length` [1000] (m);
      `stop_tolerance` [1.0] (m) for serving a stop; `contact_tolerance` [0.001] (m): touching
      an obstacle or stop line closer than this is not crossing it; `scenario` [None] default
      named scenario;
    - `params`: overrides of `BusParams` (a_c, a_max, bus mass, length, ...);
    - `limits`: `PhysicalLimits` (max_jerk 10 m/s^3, max_traction_accel 1.5 m/s^2,
      max_brake_decel 6.5 m/s^2, top_speed 13.89 m/s);
    - `actuator`: "ideal" (default), "paper" (0.2 s, 0.42 m/s^2) or a dict of `ActuatorModel`
      fields (delay, offset, noise_std);
    - `passengers`: dict of `PassengerConfig` fields (merged over its defaults) or None to
      disable the passenger simulation;
    - `obstacles`, `lead_vehicles`, `lights`, `pedestrians`, `bus_stops`: spawn models (see
      `bus_env.scenario`);
    - `reward`: the weights above; `render`: width [800], height [240] (px), view_behind [25],
      view_ahead [125] (m), viewer ["highway-env"]: highway-env's `EnvViewer` drawing the world
      on a one-lane highway-env road (`bus_env.render_highway`) or "pygame" (top-down drawing
      with a speed / acceleration readout, `bus_env.render`); both give `rgb_array` images of
      width x height and a `human` window.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    observation_fields: tuple[str, ...] = OBSERVATION_FIELDS

    def __init__(self, config: Mapping[str, Any] | None = None,
                 render_mode: str | None = None) -> None:
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self._renderer: Any = None
        self.configure(config or {})
        self.scenario: World | None = None

    # ------------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The default configuration (a fresh deep copy)."""
        return {
            **bus_defaults(time_limit=180.0),
            "route_length": 1000.0,
            "scenario": None,
            **{k: m().as_dict() for k, m in SPAWN_MODELS.items()},
            "render": {"width": 800, "height": 240, "view_behind": 25.0, "view_ahead": 125.0,
                       "viewer": "highway-env"},
        }

    def configure(self, config: Mapping[str, Any]) -> None:
        """Merge ``config`` over the defaults, validate it and rebuild the components."""
        cfg = merge(self.default_config(), config, BUS_OPEN_KEYS)
        self.config = cfg
        self.apply_bus_config(cfg)
        own = check_table(cfg, DECEL_KEYS)
        spawns = {key: model.from_dict(cfg[key]) for key, model in SPAWN_MODELS.items()}
        self._scenario_config = ScenarioConfig(own["route_length"], self.sensor_range,
                                               self.stop_tolerance, self.contact_tolerance,
                                               **spawns)
        self._build()

    def _build(self) -> None:
        self.dynamics = LongitudinalDynamics(self.limits, self.actuator, self.dt)
        self.passengers: Any = None
        if self._passenger_config is not None:
            from lexbus.bus_env.passengers import PassengerPopulation

            self.passengers = PassengerPopulation(self._passenger_config, self.params)
        sc = self._scenario_config
        lim = self.limits
        act = self.actuator
        jerk = min(self.max_jerk, lim.max_jerk)
        self._jerk_scale = self.max_jerk
        lv = sc.lead_vehicles
        ls = sc.lights
        cycle = ls.green[1] + ls.amber[1] + ls.red[1]
        self._ttc_cap = max(120.0, cycle)
        route_hi = max(sc.route_length, PAPER_ROUTE_LENGTH) + sc.stop_tolerance \
            + lim.top_speed * self.dt + 1.0
        # the longest episode: the configured time limit or a named scenario's own
        self.max_time_limit = max(self.time_limit, PAPER_FIG9_TIME_LIMIT, PAPER_TIME_LIMIT)
        self.max_episode_steps = episode_steps(self.max_time_limit, self.dt)
        low, high = observation_bounds(
            time_limit=self.max_time_limit + self.dt,
            top_speed=lim.top_speed,
            accel_low=-lim.max_brake_decel,
            accel_high=lim.max_traction_accel,
            desired_speed=max(self.desired_speed, PAPER_NOMINAL_SPEED),
            sensor_range=self.sensor_range,
            obstacle_speed=max(lv.speed[1], 0.0),
            obstacle_accel_low=-lv.brake_decel[1],
            obstacle_accel_high=lv.resume_accel,
            stop_tolerance=sc.stop_tolerance,
            light_ttc=self._ttc_cap,
            step_in_time=max(sc.pedestrians.time_to_step_in[1], 2.0),
            dwell=max(sc.bus_stops.dwell[1], 1.0),
            accel_command_low=-lim.max_brake_decel + act.offset - lim.max_jerk * act.delay,
            accel_command_high=lim.max_traction_accel + act.offset + lim.max_jerk * act.delay,
            jerk=jerk,
            route_length=route_hi,
        )
        self._obs_low, self._obs_high = low, high
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_view = ObservationView(self.observation_fields)
        self._packer = ObservationPacker(self.observation_fields)
        self._step_reward = StepReward(self.reward_weights, self.dt, self.params.mass)
        # limits count as met within ACCEL_LIMIT_TOLERANCE: a plan riding a_max exactly lands
        # 1e-8 m/s^2 above it after float round-off, which is no exceedance (cost) at all
        self._comfort = self.params.comfort_accel + ACCEL_LIMIT_TOLERANCE
        self._safety = self.params.safety_accel + ACCEL_LIMIT_TOLERANCE
        self._steps = 0
        self._time = 0.0
        self._max_steps = 0
        self._v_des = self.desired_speed
        self._last_jerk = 0.0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        for key in options:
            if key not in _OPTION_KEYS:
                raise ValueError(f"unknown reset option {key!r}; valid: {', '.join(_OPTION_KEYS)}")
        name = options.get("scenario", self.config["scenario"])
        seeds = self.np_random.integers(0, 2**63 - 1, size=4)
        r_world, r_speed, r_pass, r_noise = (np.random.default_rng(int(s)) for s in seeds)
        if name is None:
            world = random_world(self._scenario_config, r_world)
            v_des = self.desired_speed
            lo, hi = self._ratio
            v0 = v_des * (lo if lo == hi else float(r_speed.uniform(lo, hi)))
            limit = self.time_limit
        else:
            if not isinstance(name, str) or name not in SCENARIO_NAMES:
                raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIO_NAMES)}")
            world = named_world(name, self._scenario_config)
            v_des = world.desired_speed if world.desired_speed is not None else self.desired_speed
            v0 = world.initial_speed if world.initial_speed is not None else v_des
            limit = world.time_limit if world.time_limit is not None else self.time_limit
        if "time_limit" in options:
            limit = TIME_LIMIT.check("time_limit", options["time_limit"])
            if limit > self.max_time_limit:
                raise ValueError(
                    f"options['time_limit'] must be at most {self.max_time_limit:g} s (the "
                    f"longest episode of this configuration, which bounds the observation "
                    f"'time' and spec.max_episode_steps), got {limit!r}; configure a longer "
                    f"config['time_limit']")
        self.scenario = world
        self._v_des = v_des
        self.episode_time_limit = limit
        self._max_steps = episode_steps(limit, self.dt)
        self._steps = 0
        self._time = 0.0
        self._last_jerk = 0.0
        self.dynamics.reset(0.0, v0, 0.0, r_noise)
        if self.passengers is not None:
            self.passengers.reset(r_pass)
        self._causes = CauseTracker(FallCauseRules.from_params(self.params), self.dt)
        self._causes.reset(0.0, v0)
        obs = self._observe()
        dyn = self.dynamics
        info = {"time": 0.0, "position": dyn.position, "speed": dyn.speed, "accel": dyn.accel,
                "scenario": world.summary, "scenario_description": copy.deepcopy(world.description),
                "cost": 0.0}
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        u, clipped = read_action(action)  # a bad action raises before anything changes
        world = self.scenario
        if world is None:
            raise ResetNeeded("BusDecel-v0: call reset() before step()")
        dyn = self.dynamics
        x0, v0 = dyn.position, dyn.speed
        segments = dyn.step(u * self._jerk_scale)
        jerk = dyn.applied_jerk
        self._last_jerk = jerk
        dt = self.dt
        t0 = self._time
        self._steps += 1
        t1 = self._steps * dt
        self._time = t1
        x1 = dyn.position
        ev = world.step(t0, dt, x0, v0, segments, x1, dyn.speed, dyn.at_rest, dyn.rest_time)
        (c_peak, c_time, c_area), (s_peak, s_time, s_area) = limit_excess(
            segments, self._comfort, self._safety)
        pop = self.passengers
        if pop is not None:
            rep = pop.step(segments)
            p_steps, p_falls, p_margin = rep.new_steps, rep.new_falls, rep.min_margin
        else:
            p_steps, p_falls, p_margin = 0, 0, 1.0
        cause = self._causes.update(dyn.accel, jerk, dyn.speed, p_steps + p_falls)
        reward = self._step_reward.total(self._v_des, x1 - x0, u, c_area, s_area, p_steps,
                                         p_falls, ev.collision, ev.impact_speed, ev.red_light,
                                         ev.stop_missed or ev.terminal_overshoot, ev.arrived)
        cost = step_cost(p_falls, s_time, ev.collision, ev.red_light)
        terminated = ev.collision or ev.terminal_overshoot or ev.arrived
        truncated = not terminated and self._steps >= self._max_steps
        obs = self._observe()
        info = {
            "cost": cost,
            "collision": ev.collision,
            "collision_kind": ev.collision_kind,
            "impact_speed": ev.impact_speed,
            "time": t1,
            "position": x1,
            "speed": dyn.speed,
            "accel": dyn.accel,
            "jerk": jerk,
            "comfort_excess": c_peak,
            "comfort_excess_time": c_time,
            "comfort_excess_area": c_area,
            "safety_excess": s_peak,
            "safety_excess_time": s_time,
            "safety_excess_area": s_area,
            "stop_jolt": dyn.stop_jolt,
            "passenger_steps": p_steps,
            "passenger_falls": p_falls,
            "passenger_min_margin": p_margin,
            "passenger_event_cause": cause,
            "action_clipped": clipped,
            "red_light_violation": ev.red_light,
            "stop_served": ev.stop_served,
            "stop_missed": ev.stop_missed,
            "stop_error": ev.stop_error,
            "arrived": ev.arrived,
            "terminal_overshoot": ev.terminal_overshoot,
            "scenario": world.summary,
        }
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def true_state(self) -> tuple[np.ndarray, float, float, float]:
        """``(observation, time, speed, accel)`` of the bus as the last ``step`` / ``reset``
        left it: a fresh copy of the observation it returned and, as float64, its
        ``info["time"]`` (s), ``info["speed"]`` (m/s) and ``info["accel"]`` (m/s^2), exactly.
        No side effects; ``ResetNeeded`` before the first ``reset``."""
        if self.scenario is None:
            raise ResetNeeded("BusDecel-v0: call reset() before true_state()")
        dyn = self.dynamics
        return self._observe(), float(self._time), float(dyn.speed), float(dyn.accel)

    def __getstate__(self) -> dict[str, Any]:
        # copies (copy.deepcopy) and pickles hold the whole simulation; the renderer (a window
        # or a surface) is not copied: a copy opens its own when it renders
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    def _observe(self) -> np.ndarray:
        dyn = self.dynamics
        world = self.scenario
        assert world is not None
        x = dyn.position
        t = self._time
        seen = world.observe(t, x)
        if seen.light_time_to_change > self._ttc_cap:
            seen = seen._replace(light_time_to_change=self._ttc_cap)
        return self._packer.pack(t, dyn.speed, dyn.accel, self._v_des, dyn.accel_command,
                                 self._last_jerk, x, seen)

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            warn_no_render_mode()
            return None
        if self.scenario is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            r = self.config["render"]
            if r["viewer"] == "pygame":
                from lexbus.bus_env.render import BusRenderer as Renderer
            else:
                from lexbus.bus_env.render_highway import HighwayRenderer as Renderer
            self._renderer = Renderer(r["width"], r["height"], r["view_behind"],
                                      r["view_ahead"], human=self.render_mode == "human",
                                      fps=self.metadata["render_fps"])
        return self._renderer.draw(self)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
