"""Performance benchmarks: ``python -m evaluation.perf <subcommand>``.

Subcommands (others add theirs with :func:`build_parser`'s ``subparsers``):

* ``env``: steps per second of ``BusDecel-v0`` (default config, passengers on) and of
  gymnasium's ``MountainCarContinuous-v0``, both through ``gym.make`` in the same process with
  actions drawn beforehand (so the action sampler is not what is timed), and their ratio.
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
    best = 0.0
    for r in range(repeats):
        env.reset(seed=seed + r)
        step, reset = env.step, env.reset
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                reset()
        elapsed = time.perf_counter() - t0
        best = max(best, steps / elapsed)
    env.close()
    return best


def run_env(args: argparse.Namespace) -> dict[str, float]:
    import bus_env  # noqa: F401  (registers BusDecel-v0)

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


def build_parser() -> tuple[argparse.ArgumentParser, Any]:
    parser = argparse.ArgumentParser(prog="python -m evaluation.perf",
                                     description="Performance benchmarks of lexbus.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("env", help="env steps/s against MountainCarContinuous-v0",
                       description=run_env.__doc__ or __doc__)
    p.add_argument("--steps", type=int, default=50_000, help="steps per timing (default 50000)")
    p.add_argument("--repeats", type=int, default=3, help="timings, best kept (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_env)
    return parser, sub


def main(argv: Sequence[str] | None = None) -> int:
    parser, _ = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], Any] = args.func
    func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
