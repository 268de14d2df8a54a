"""Benchmarks of the shield around a random policy, and of defensive driving (Sec. VII).

    python -m lexbus.evaluation.shield_eval shield --episodes 300
    python -m lexbus.evaluation.shield_eval defensive --episodes 100

``shield`` runs :func:`random_policy_benchmark` with and without the shield (collision rates,
collisions the strict LexMPC could have avoided at spawn, a_max excess).
``defensive`` runs :func:`defensive_benchmark`: random episodes with pedestrians who do step in
(Sec. VII), :class:`lexbus.controllers.defensive.DefensiveMPC` against the plain
``LexMPC("strict")``: pedestrian collisions and the time lost.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import gymnasium as gym
import numpy as np

from lexbus.bus_env.params import BusParams
from lexbus.controllers.baselines import RandomPolicy
from lexbus.controllers.defensive import DefensiveMPC
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.shield import MODES, SAFETY_OPTIONS, MPCShield
from lexbus.evaluation.metrics import AvoidabilityJudge

#: Random-obstacle episodes: only sudden static obstacles (Secs. III-IV), frequent.
BENCH_CONFIG: dict[str, Any] = {
    "obstacles": {"rate": 0.1, "distance": [10.0, 90.0], "clear_time": [5.0, 15.0]},
    "lead_vehicles": {"probability": 0.0},
    "lights": {"per_km": 0.0},
    "pedestrians": {"per_km": 0.0},
    "bus_stops": {"per_km": 0.0},
    "passengers": None,
    "route_length": 300.0,
    "time_limit": 60.0,
}


@dataclass
class BenchResult:
    """Outcome of :func:`random_policy_benchmark` for one arm (shielded or not)."""

    shielded: bool
    episodes: int
    steps: int
    collisions: int
    avoidable_collisions: int
    obstacles: int
    unavoidable_obstacles: int  # among the obstacles hit: collision slack > 0 at spawn
    safety_excess_steps: int
    interventions: int
    lexqp_solves: int
    seconds: float
    avoidable_episodes: list[int] = field(default_factory=list)  # seeds, for debugging

    @property
    def collision_rate(self) -> float:
        return self.collisions / max(self.episodes, 1)

    @property
    def avoidable_collision_rate(self) -> float:
        return self.avoidable_collisions / max(self.episodes, 1)

    def as_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["collision_rate"] = self.collision_rate
        d["avoidable_collision_rate"] = self.avoidable_collision_rate
        d["steps_per_s"] = self.steps / max(self.seconds, 1e-9)
        return d


def random_policy_benchmark(episodes: int = 300, shielded: bool = True, seed: int = 0,
                            env_config: Mapping[str, Any] | None = None,
                            shield_config: Mapping[str, Any] | None = None,
                            params: BusParams | None = None) -> BenchResult:
    """A uniformly random policy (:class:`lexbus.controllers.baselines.RandomPolicy`, seeded
    per episode) over random-obstacle episodes, with or without the shield.

    A collision is *avoidable* when the strict LexMPC (10), planning from the state at the
    moment the obstacle that was hit appeared (the first observation showing it), on the grid
    aligned to absolute time and with the env's jerk limit, finds a plan with collision slack 0
    (:class:`lexbus.evaluation.metrics.AvoidabilityJudge`).
    """
    import lexbus  # noqa: F401  (registers BusDecel-v0)

    cfg = dict(BENCH_CONFIG if env_config is None else env_config)
    env = gym.make("lexbus:BusDecel-v0", config=cfg)
    if shielded:
        env = MPCShield(env, params=params, config=dict(shield_config or {}))
    base = env.unwrapped
    judge = AvoidabilityJudge(base.observation_fields, params or base.params, env)
    policy = RandomPolicy()
    res = BenchResult(shielded, episodes, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    t_start = time.perf_counter()
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        policy.reset(seed + ep)
        judge.start(obs, info)
        done = False
        while not done:
            action, _ = policy.predict(obs)
            obs, _, terminated, truncated, info = env.step(action)
            res.steps += 1
            done = terminated or truncated
            res.safety_excess_steps += int(info["safety_excess_time"] > 0.0)
            res.interventions += int(info.get("shield_active", False))
            if info["collision"]:
                res.collisions += 1
                avoidable = judge.verdict(info) > 0.5
                res.avoidable_collisions += int(avoidable)
                res.unavoidable_obstacles += int(not avoidable)
                if avoidable:
                    res.avoidable_episodes.append(seed + ep)
            else:
                judge.note(obs, info)
        res.obstacles += judge.static_obstacles_seen
    res.seconds = time.perf_counter() - t_start
    if isinstance(env, MPCShield):
        res.lexqp_solves = env.lexqp_solves
    env.close()
    return res


#: Random pedestrian episodes: only pedestrians, all of whom step in when the bus comes close.
PEDESTRIAN_CONFIG: dict[str, Any] = {
    "obstacles": {"rate": 0.0},
    "lead_vehicles": {"probability": 0.0},
    "lights": {"per_km": 0.0},
    "bus_stops": {"per_km": 0.0},
    "pedestrians": {"per_km": 12.0, "step_in_probability": 1.0,
                    "time_to_step_in": [0.5, 3.0], "trigger_distance": [10.0, 60.0],
                    "clear_time": [2.0, 6.0]},
    "passengers": None,
    "route_length": 250.0,
    "time_limit": 90.0,
}


#: The time lost is measured to a goal this far (m) before the terminal stop line, so that the
#: final comfortable stop (the same for both controllers) does not blur it.
GOAL_BEFORE_TERMINAL = 40.0


def time_lost(defensive: DefensiveResult, plain: DefensiveResult) -> tuple[float, int]:
    """Mean extra time (s) to the goal over the episodes both controllers reached, and their
    number."""
    pairs = [(a, b) for a, b in zip(defensive.goal_times, plain.goal_times, strict=True)
             if math.isfinite(a) and math.isfinite(b)]
    if not pairs:
        return math.nan, 0
    return float(np.mean([a - b for a, b in pairs])), len(pairs)


@dataclass
class DefensiveResult:
    """One controller over the pedestrian episodes."""

    controller: str
    episodes: int
    pedestrians: int
    collisions: int
    pedestrian_collisions: int
    arrivals: int  # episodes reaching the goal (GOAL_BEFORE_TERMINAL m before the terminal)
    seconds: float
    goal_times: list[float] = field(default_factory=list)  # per episode (s); inf if not reached

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "goal_times"}


def defensive_benchmark(episodes: int = 50, seed: int = 0,
                        env_config: Mapping[str, Any] | None = None
                        ) -> tuple[DefensiveResult, DefensiveResult]:
    """DefensiveMPC and LexMPC("strict") over the same random pedestrian episodes (seeds)."""
    import lexbus  # noqa: F401

    out = []
    for name in ("defensive-mpc", "lexmpc-strict"):
        env = gym.make("lexbus:BusDecel-v0", config=dict(env_config or PEDESTRIAN_CONFIG))
        ctrl: Any = DefensiveMPC(env=env) if name == "defensive-mpc" else LexMPC("strict",
                                                                                env=env)
        res = DefensiveResult(name, episodes, 0, 0, 0, 0, 0.0)
        t0 = time.perf_counter()
        for ep in range(episodes):
            obs, info = env.reset(seed=seed + ep)
            ctrl.reset()
            res.pedestrians += len(env.unwrapped.scenario.pedestrians)
            done = False
            goal = env.unwrapped.scenario.route_length - GOAL_BEFORE_TERMINAL
            while not done:
                action, _ = ctrl.predict(obs)
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated or info["position"] >= goal
            res.collisions += int(info["collision"])
            res.pedestrian_collisions += int(info["collision_kind"] == "pedestrian")
            reached = info["position"] >= goal and not info["collision"]
            res.arrivals += int(reached)
            res.goal_times.append(info["time"] if reached else math.inf)
        res.seconds = time.perf_counter() - t0
        env.close()
        out.append(res)
    return out[0], out[1]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lexbus.evaluation.shield_eval",
                                     description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("shield", help="random policy with and without MPCShield")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--safety", choices=SAFETY_OPTIONS, default="hard")
    p.add_argument("--mode", choices=MODES, default="project")
    q = sub.add_parser("defensive", help="DefensiveMPC against LexMPC on pedestrian episodes")
    q.add_argument("--episodes", type=int, default=50)
    q.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.command == "shield":
        for shielded in (False, True):
            r = random_policy_benchmark(args.episodes, shielded, args.seed,
                                        shield_config={"safety": args.safety, "mode": args.mode})
            print(("shielded  " if shielded else "unshielded"), r.as_dict())
    else:
        d, s = defensive_benchmark(args.episodes, args.seed)
        for r in (d, s):
            print(r.as_dict())
        lost, n = time_lost(d, s)
        base = float(np.mean([b for a, b in zip(d.goal_times, s.goal_times, strict=True)
                              if math.isfinite(a) and math.isfinite(b)])) if n else math.nan
        print(f"pedestrians {d.pedestrians} over {d.episodes} episodes (all step in); pedestrian "
              f"collisions: defensive {d.pedestrian_collisions}, plain LexMPC "
              f"{s.pedestrian_collisions}; time lost to the goal by defensive driving "
              f"{lost:+.2f} s per episode ({lost / base * 100:+.1f} % of {base:.1f} s; "
              f"{n} episodes both reached)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
