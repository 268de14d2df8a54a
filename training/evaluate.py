"""Compare a learning agent with ``LexMPC("strict")`` on validation episodes, against targets.

    python -m lexbus.training.evaluate sac-shield --episodes 20
    python -m lexbus.training.evaluate runs/sac-project-0 --trust --episodes 20 --json out.json

The agent is a pretrained name (``training.load_pretrained``) or a run folder of
``training.train`` (``--agent PATH`` works too), which loads only with ``--trust``: its SB3
``.zip`` is a pickle, and unpickling runs code (``training.UntrustedFileError``). A shielded
agent drives inside its ``MPCShield``. Both drive the *default* ``BusDecel-v0`` config (or
``--env-config FILE``) on the validation seeds 1_000_000 + i
(:func:`lexbus.training.seeds.validation_seeds`), never the test seeds. Bad arguments (an unknown
agent, a missing or non-YAML config, ...) print one line and exit with status 2.

Per controller: collisions; *avoidable* collisions, as in the shield's benchmark
(:func:`lexbus.evaluation.shield_eval.random_policy_benchmark`): for an object or person hit, the
strict LexMPC planning from the agent's state at the moment that obstacle first showed in the
observation (on the absolute 1 s grid) finds a collision-free plan; for a lead vehicle hit, the
strict LexMPC finished the same seed without collision. Also ``same_seed_avoided``: collisions in
episodes the strict LexMPC finished without one (the world reacts to the bus, so this is only a
rough cross-check). Steps with |a| > a_max (the env's
``safety_excess_time`` > 0); mean speed (total distance / total time, m/s); passenger recovery
steps and falls; shield interventions; decision time. The targets for a shielded agent
(:func:`targets`): 0 avoidable collisions, 0 a_max steps, mean speed >= 95 % of LexMPC's,
passenger steps <= 1.5x LexMPC's (their origin: docs/performance.md, "Learning agents").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.motion import time_to_grid_point
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.shield import MPCShield
from lexbus.training.seeds import validation_seeds


@dataclass
class EpisodeRecord:
    """One episode's outcome (SI units)."""

    seed: int
    steps: int
    time: float
    distance: float
    collision: bool
    collision_kind: str | None
    safety_excess_steps: int
    comfort_excess_time: float
    passenger_steps: int
    passenger_falls: int
    interventions: int
    arrived: bool
    avoidable: bool | None = None  # for a collision: could the strict LexMPC avoid it
    decision_us: list[float] = field(default_factory=list, repr=False)


@dataclass
class Summary:
    """Aggregate of a controller's episodes."""

    name: str
    episodes: int
    collisions: int
    avoidable_collisions: int
    same_seed_avoided: int
    safety_excess_steps: int
    mean_speed: float
    passenger_steps: int
    passenger_falls: int
    comfort_excess_time: float
    interventions: int
    arrived: int
    decision_us_median: float
    decision_us_p99: float
    collision_seeds: list[int]


def run_episodes(policy: Any, seeds: Sequence[int], env_config: Mapping[str, Any] | None = None,
                 shield: str | None = None, shield_config: Mapping[str, Any] | None = None,
                 mpc_policy: str | None = None) -> list[EpisodeRecord]:
    """Drive ``policy`` (SB3 ``predict``) over ``seeds``; with ``mpc_policy`` set, the policy is
    a fresh ``LexMPC(mpc_policy)`` bound to the env in every episode instead. ``shield``: None
    or an :class:`MPCShield` mode."""
    env: gym.Env = gym.make("lexbus:BusDecel-v0", config=dict(env_config or {}))
    if shield is not None:
        env = MPCShield(env, mode=shield, config=dict(shield_config or {}))
    base = env.unwrapped
    index = {name: i for i, name in enumerate(base.observation_fields)}
    T = base.params.T
    records = []
    for seed in seeds:
        # fresh controllers per episode: the LexQP's caches carry warm starts across episodes,
        # and with them the results would depend on the order of the episodes
        if mpc_policy is not None:
            policy = LexMPC(mpc_policy, env=env)
        strict = LexMPC("strict", env=env)
        obs, info = env.reset(seed=int(seed))
        if hasattr(policy, "reset"):
            policy.reset()
        rec = EpisodeRecord(int(seed), 0, 0.0, 0.0, False, None, 0, 0.0, 0, 0, 0, False)
        appeared: dict[float, tuple[float, float, float, float, float | None]] = {}
        _note_obstacle(obs, info, index, appeared, T)
        done = False
        while not done:
            t0 = time.perf_counter()
            action, _ = policy.predict(obs, deterministic=True)
            rec.decision_us.append((time.perf_counter() - t0) * 1e6)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            rec.steps += 1
            rec.safety_excess_steps += int(info["safety_excess_time"] > 0.0)
            rec.comfort_excess_time += float(info["comfort_excess_time"])
            rec.passenger_steps += int(info["passenger_steps"])
            rec.passenger_falls += int(info["passenger_falls"])
            rec.interventions += int(info.get("shield_active", False))
            if not info["collision"]:
                _note_obstacle(obs, info, index, appeared, T)
        if info["collision"] and info.get("collision_kind") != "vehicle":
            near = [k for k in appeared if k <= info["position"] + 1e-3]
            rec.avoidable = True
            if near:
                v, a, vdes, dist, first = appeared[max(near)]
                rec.avoidable = bool(strict.plan(v, a, vdes, dist, first_interval=first)
                                     .collision_free)
        rec.time = float(info["time"])
        rec.distance = float(info["position"])
        rec.collision = bool(info["collision"])
        rec.collision_kind = info.get("collision_kind") if rec.collision else None
        rec.arrived = bool(info["arrived"])
        records.append(rec)
    env.close()
    return records


def _note_obstacle(obs: np.ndarray, info: Mapping[str, Any], index: Mapping[str, int],
                   appeared: dict[float, tuple[float, float, float, float, float | None]],
                   T: float) -> None:
    """Record the state when a static obstacle (object, person) first shows (keyed by its
    absolute position, m): speed, acceleration, desired speed, distance, time to the grid."""
    if obs[index["obstacle_present"]] < 0.5 or obs[index["obstacle_is_vehicle"]] > 0.5:
        return
    key = float(info["position"]) + float(obs[index["obstacle_distance"]])
    if any(abs(key - k) < 1e-3 for k in appeared):
        return
    appeared[key] = (float(info["speed"]), float(info["accel"]),
                     float(obs[index["desired_speed"]]), key - float(info["position"]),
                     time_to_grid_point(float(info["time"]), T))


def summarize(name: str, records: Sequence[EpisodeRecord],
              reference: Sequence[EpisodeRecord] | None = None) -> Summary:
    """Aggregate. A collision with an object or person is avoidable when the strict LexMPC could
    avoid it from the state at its appearance (``EpisodeRecord.avoidable``); one with a lead
    vehicle when ``reference`` (same seed) did not collide."""
    ref = {r.seed: r for r in reference or ()}
    same_seed = sum(1 for r in records
                    if r.collision and r.seed in ref and not ref[r.seed].collision)
    avoidable = sum(1 for r in records if r.collision and (
        r.avoidable if r.avoidable is not None
        else (r.seed in ref and not ref[r.seed].collision)))
    us = np.concatenate([r.decision_us for r in records]) if records else np.zeros(1)
    total_time = sum(r.time for r in records)
    return Summary(
        name=name, episodes=len(records),
        collisions=sum(r.collision for r in records), avoidable_collisions=avoidable,
        same_seed_avoided=same_seed,
        safety_excess_steps=sum(r.safety_excess_steps for r in records),
        mean_speed=sum(r.distance for r in records) / total_time if total_time > 0 else math.nan,
        passenger_steps=sum(r.passenger_steps for r in records),
        passenger_falls=sum(r.passenger_falls for r in records),
        comfort_excess_time=sum(r.comfort_excess_time for r in records),
        interventions=sum(r.interventions for r in records),
        arrived=sum(r.arrived for r in records),
        decision_us_median=float(np.median(us)), decision_us_p99=float(np.percentile(us, 99)),
        collision_seeds=[r.seed for r in records if r.collision],
    )


def targets(agent: Summary, mpc: Summary) -> dict[str, Any]:
    """The issue's targets for a shielded agent against the strict LexMPC, with margins."""
    speed_ratio = agent.mean_speed / mpc.mean_speed if mpc.mean_speed > 0 else math.nan
    step_ratio = (agent.passenger_steps / mpc.passenger_steps if mpc.passenger_steps > 0
                  else (0.0 if agent.passenger_steps == 0 else math.inf))
    return {
        "avoidable_collisions": agent.avoidable_collisions,
        "no_avoidable_collision": agent.avoidable_collisions == 0,
        "safety_excess_steps": agent.safety_excess_steps,
        "no_a_max_exceedance": agent.safety_excess_steps == 0,
        "speed_ratio": speed_ratio,
        "speed_ratio_ok": bool(speed_ratio >= 0.95),
        "passenger_step_ratio": step_ratio,
        "passenger_steps_ok": bool(step_ratio <= 1.5),
    }


def compare(policy: Any, n_episodes: int = 20, env_config: Mapping[str, Any] | None = None,
            shield: str | None = None, shield_config: Mapping[str, Any] | None = None,
            name: str = "agent", seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """Agent against ``LexMPC("strict")`` on the validation seeds; a JSON-able dict."""
    seeds = list(seeds) if seeds is not None else validation_seeds(n_episodes)
    mpc_records = run_episodes(None, seeds, env_config, mpc_policy="strict")
    records = run_episodes(policy, seeds, env_config, shield, shield_config)
    mpc = summarize("lexmpc-strict", mpc_records)
    agent = summarize(name, records, mpc_records)
    return {"seeds": seeds, "agent": asdict(agent), "lexmpc_strict": asdict(mpc),
            "targets": targets(agent, mpc),
            "episodes": [{k: v for k, v in asdict(r).items() if k != "decision_us"}
                         for r in records]}


def compare_many(agents: Mapping[str, Any], n_episodes: int = 20,
                 env_config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Several loaded agents (``{row name: LoadedAgent}``) against one strict-LexMPC run on the
    same validation seeds; ``{"lexmpc_strict": summary, row: {"agent": ..., "targets": ...}}``."""
    seeds = validation_seeds(n_episodes)
    mpc_records = run_episodes(None, seeds, env_config, mpc_policy="strict")
    mpc = summarize("lexmpc-strict", mpc_records)
    out: dict[str, Any] = {"seeds": seeds, "lexmpc_strict": asdict(mpc)}
    for name, agent in agents.items():
        recs = run_episodes(agent.policy, seeds, env_config, agent.shield_mode,
                            agent.shield_config)
        summary = summarize(name, recs, mpc_records)
        out[name] = {"agent": asdict(summary), "targets": targets(summary, mpc)}
    return out


def _print(result: Mapping[str, Any]) -> None:
    keys = ("episodes", "collisions", "avoidable_collisions", "same_seed_avoided",
            "safety_excess_steps",
            "mean_speed", "passenger_steps", "passenger_falls", "comfort_excess_time",
            "interventions", "arrived", "decision_us_median", "decision_us_p99")
    a, m = result["agent"], result["lexmpc_strict"]
    print(f"{'':<22}{a['name']:>16}{m['name']:>16}")
    for k in keys:
        print(f"{k:<22}{a[k]:>16.4g}{m[k]:>16.4g}")
    print("targets:", json.dumps(result["targets"]))


def _inputs(args: argparse.Namespace, source: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The env config and the loaded agent(s) ({row name: LoadedAgent}); every bad argument is
    a one-line ``ValueError`` raised before any episode runs or any file is written."""
    from lexbus.training import PRETRAINED, load_agent, read_yaml

    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.json is not None and args.json.is_dir():
        raise ValueError(f"--json {str(args.json)!r} is a folder, not a file")
    env_config: Any = {}
    if args.env_config is not None:
        env_config = read_yaml(args.env_config, "--env-config") or {}
        if not isinstance(env_config, Mapping):
            raise ValueError(f"--env-config {str(args.env_config)!r}: expected a mapping of "
                             f"BusDecel-v0 config keys, got {type(env_config).__name__}")
    try:
        gym.make("lexbus:BusDecel-v0", config=dict(env_config)).close()
    except (TypeError, ValueError) as err:
        raise ValueError(f"--env-config: {err}") from None
    if source == "all":
        return dict(env_config), {n: load_agent(n) for n in PRETRAINED}
    return dict(env_config), {source: load_agent(source, trust=args.trust)}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lexbus.training.evaluate",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("agent", nargs="?", default=None,
                        help="pretrained name (sac, sac-shield, ppo-shield, imitation, "
                             "imitation-shield), a training run folder (needs --trust), or "
                             "'all' (every pretrained agent against one LexMPC run)")
    parser.add_argument("--agent", dest="agent_option", default=None, metavar="AGENT",
                        help="the same as the positional AGENT")
    parser.add_argument("--trust", action="store_true",
                        help="load an agent from a path: its SB3 .zip is a pickle, and "
                             "unpickling runs code (only for files you made or trust; the "
                             "shipped agents load by name without it)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--env-config", type=Path, default=None,
                        help="YAML/JSON env config (default: BusDecel-v0's default config)")
    parser.add_argument("--no-shield", action="store_true",
                        help="drive a shielded agent without its shield")
    parser.add_argument("--json", type=Path, default=None, help="write the result here")
    args = parser.parse_args(argv)
    if (args.agent is None) == (args.agent_option is None):
        parser.error("name the agent once (positional AGENT or --agent AGENT)")
    source = args.agent if args.agent is not None else args.agent_option
    import torch

    torch.set_num_threads(1)
    try:
        env_config, agents = _inputs(args, source)
    except ValueError as err:  # bad input: one line, exit status 2, nothing written
        print(f"{parser.prog}: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    if source == "all":
        many = compare_many(agents, args.episodes, env_config)
        cols = [k for k in many if k not in ("seeds", "lexmpc_strict")]
        keys = ("collisions", "avoidable_collisions", "safety_excess_steps", "mean_speed",
                "passenger_steps", "passenger_falls", "interventions", "arrived",
                "decision_us_median")
        print(f"{'':<22}" + "".join(f"{c:>18}" for c in [*cols, "lexmpc-strict"]))
        for k in keys:
            vals = [many[c]["agent"][k] for c in cols] + [many["lexmpc_strict"][k]]
            print(f"{k:<22}" + "".join(f"{v:>18.4g}" for v in vals))
        for k in ("speed_ratio", "passenger_step_ratio"):
            print(f"{k:<22}" + "".join(f"{many[c]['targets'][k]:>18.3f}" for c in cols))
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(many, indent=1))
        return 0
    agent = agents[source]
    mode = None if args.no_shield else agent.shield_mode
    result = compare(agent.policy, args.episodes, env_config, mode, agent.shield_config,
                     name=source if mode is None else f"{source}+{mode}")
    _print(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
