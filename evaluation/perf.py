"""Performance benchmarks: ``python -m lexbus.evaluation.perf <subcommand>``.

Subcommands (others add theirs with :func:`build_parser`'s ``subparsers``):

* ``env``: steps per second of ``BusDecel-v0`` (default config, passengers on) and of
  gymnasium's ``MountainCarContinuous-v0``, both through ``gym.make`` in the same process with
  actions drawn beforehand (so the action sampler is not what is timed), and their ratio.
* ``mpc``: time per ``plan()`` of LexMPC strict (10), at_all_cost (8) and WeightedMPC (11)
  over random states with obstacles (three runs of fresh controllers on 1000 states each),
  against the same problems in cvxpy with parameters (:mod:`lexbus.evaluation.perf_mpc`).
* ``shield``: steps per second of ``BusDecel-v0`` wrapped in ``controllers.shield.MPCShield``
  (mode "project", a_max hard) driven by a uniformly random policy, for the default config
  (passengers on) and for the random-obstacle benchmark config; also the intervention rate and
  how often the LexQP had to be solved. Target: >= 1,000 steps/s.
* ``traffic``: steps per second of ``BusTraffic-v0`` next to highway-env's ``highway-fast-v0``
  in the same process, and their ratio (target >= 5; :mod:`lexbus.evaluation.perf_traffic`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np


def steps_per_second(env_id: str, steps: int, seed: int = 0, repeats: int = 3,
                     **make_kwargs: Any) -> float:
    """Best of ``repeats`` timings of ``steps`` uniformly random actions through ``gym.make``.

    Episodes that end are reset inside the timed loop (as in training).
    """
    env = gym.make(env_id, **make_kwargs)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    space = env.action_space
    actions = rng.uniform(space.low, space.high, size=(steps, *space.shape)).astype(space.dtype)
    best = best_steps_per_second(env, actions, seed, repeats)
    env.close()
    return best


def best_steps_per_second(env: Any, actions: Sequence[Any], seed: int, repeats: int) -> float:
    """Best of ``repeats`` timings of stepping ``env`` through ``actions`` (steps per second);
    episodes that end are reset inside the timed loop (as in training)."""
    best = 0.0
    for r in range(repeats):
        env.reset(seed=seed + r)
        step, reset = env.step, env.reset
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                reset()
        best = max(best, len(actions) / (time.perf_counter() - t0))
    return best


def run_env(args: argparse.Namespace) -> dict[str, float]:
    import lexbus  # noqa: F401  (registers BusDecel-v0)

    bus = steps_per_second("BusDecel-v0", args.steps, args.seed, args.repeats)
    ref = steps_per_second("MountainCarContinuous-v0", args.steps, args.seed, args.repeats)
    result = {"busdecel_steps_per_s": bus, "mountaincar_steps_per_s": ref, "ratio": bus / ref}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"BusDecel-v0 (default config, passengers on): {bus:12,.0f} steps/s")
        print(f"MountainCarContinuous-v0:                     {ref:12,.0f} steps/s")
        print(f"ratio:                                        {bus / ref:12.3f} "
              f"(target >= 0.1)")
    return result


def shielded_steps_per_second(steps: int, seed: int = 0, repeats: int = 3,
                              config: dict[str, Any] | None = None) -> dict[str, float]:
    """Best of ``repeats`` timings of ``steps`` random actions through MPCShield(gym.make(...)).

    The shield's caches (one LexQP per grid structure) are warm after the first repeat, as in
    training; every repeat resets the env with a new seed.
    """
    from lexbus.controllers.shield import MPCShield

    env = MPCShield(gym.make("lexbus:BusDecel-v0", config=config or {}))
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(steps, 1)).astype(np.float32)
    best = 0.0
    active = solves = 0
    for r in range(repeats):
        env.reset(seed=seed + r)
        i0, s0 = env.interventions, env.lexqp_solves
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        elapsed = time.perf_counter() - t0
        if steps / elapsed > best:
            best = steps / elapsed
            active, solves = env.interventions - i0, env.lexqp_solves - s0
    env.close()
    return {"steps_per_s": best, "intervention_rate": active / steps,
            "lexqp_rate": solves / steps}


def run_shield(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    from lexbus.evaluation.shield_eval import BENCH_CONFIG

    result = {
        "default": shielded_steps_per_second(args.steps, args.seed, args.repeats),
        "random_obstacles": shielded_steps_per_second(args.steps, args.seed, args.repeats,
                                                      dict(BENCH_CONFIG)),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for name, r in result.items():
            print(f"MPCShield(BusDecel-v0), random policy, {name + ' config:':24s} "
                  f"{r['steps_per_s']:8,.0f} steps/s (target >= 1,000); shield active "
                  f"{r['intervention_rate'] * 100:.1f} % of steps, LexQP solved "
                  f"{r['lexqp_rate'] * 100:.1f} %")
    return result


def run_mpc(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Median and p99 time per plan() over random states with obstacles, against cvxpy."""
    from lexbus.evaluation.perf_mpc import run_mpc_benchmark

    rows = run_mpc_benchmark(args.states, args.cvxpy_states, args.seed, progress=not args.json,
                             repeats=args.repeats)
    if args.json:
        print(json.dumps(rows))
    return rows


def run_traffic(args: argparse.Namespace) -> dict[str, Any]:
    """BusTraffic-v0 steps/s next to highway-fast-v0 (:mod:`lexbus.evaluation.perf_traffic`)."""
    from lexbus.evaluation.perf_traffic import run_traffic_benchmark

    result = run_traffic_benchmark(args.steps, args.highway_steps, args.seed, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        bus, ref = result["bustraffic"], result["highway_fast"]
        print(f"BusTraffic-v0 (default config, passengers on): {bus['steps_per_s']:10,.0f} steps/s "
              f"({bus['simulated_s_per_s']:8,.1f} simulated s/s, {bus['step_s']:g} s per step)")
        print(f"highway-fast-v0:                              {ref['steps_per_s']:10,.1f} steps/s "
              f"({ref['simulated_s_per_s']:8,.1f} simulated s/s, {ref['step_s']:g} s per step)")
        print(f"ratio:                                        {result['ratio']:10.1f} "
              f"(target >= 5; simulated time: {result['simulated_time_ratio']:.1f})")
    return result


def _steps_timing(p: argparse.ArgumentParser, steps: int, repeats: int, func: Any,
                  what: str = "steps") -> None:
    """A steps/s command's options: --steps (``what`` per timing), --repeats (best kept),
    --seed, --json; it runs ``func``."""
    p.add_argument("--steps", type=int, default=steps, help=f"{what} per timing (default {steps})")
    p.add_argument("--repeats", type=int, default=repeats,
                   help=f"timings, best kept (default {repeats})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=func)


def build_parser() -> tuple[argparse.ArgumentParser, Any]:
    parser = argparse.ArgumentParser(prog="python -m lexbus.evaluation.perf",
                                     description="Performance benchmarks of lexbus.")
    sub = parser.add_subparsers(dest="command", required=True)
    _steps_timing(sub.add_parser("env", help="env steps/s against MountainCarContinuous-v0",
                                 description=run_env.__doc__ or __doc__), 50_000, 3, run_env)
    _steps_timing(sub.add_parser("shield", help="shielded env steps/s with a random policy",
                                 description=shielded_steps_per_second.__doc__), 5_000, 3,
                  run_shield)
    r = sub.add_parser("mpc", help="time per plan() of LexMPC (10), (8) and QP (11) vs cvxpy",
                       description=run_mpc.__doc__)
    r.add_argument("--states", type=int, default=1000,
                   help="random states per run (default 1000)")
    r.add_argument("--repeats", type=int, default=3,
                   help="runs, each a fresh controller on its own states; median and p99 of "
                        "all their calls (default 3)")
    r.add_argument("--cvxpy-states", type=int, default=100,
                   help="of which solved by the cvxpy baseline too (default 100; 0: none)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--json", action="store_true", help="print the rows as JSON")
    r.set_defaults(func=run_mpc)
    tr = sub.add_parser("traffic", help="BusTraffic-v0 steps/s against highway-fast-v0",
                        description=run_traffic.__doc__)
    _steps_timing(tr, 5_000, 2, run_traffic, what="BusTraffic-v0 steps")
    tr.add_argument("--highway-steps", type=int, default=200,
                    help="highway-fast-v0 steps per timing (default 200; it is slow)")
    return parser, sub


def main(argv: Sequence[str] | None = None) -> int:
    parser, _ = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], Any] = args.func
    func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
