"""``lexbus demo``: drive one episode of BusDecel-v0 with the lexicographic MPC, print metrics.

    python -m lexbus.evaluation.demo [--scenario paper-fig4] [--policy by_kind] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.argtypes import seed
from lexbus.bus_env.scenario import SCENARIO_NAMES
from lexbus.controllers.mpc import POLICIES, LexMPC


def run_episode(scenario: str | None, policy: str, seed: int) -> dict[str, float]:
    """One closed-loop episode; returns its summary metrics."""
    env = gym.make("BusDecel-v0")
    controller = LexMPC(policy, env=env)
    options = {"scenario": scenario} if scenario else None
    obs, info = env.reset(seed=seed, options=options)
    controller.reset()
    total_reward = 0.0
    steps = falls = 0
    peak_decel = 0.0
    decisions: list[float] = []
    terminated = truncated = False
    while not (terminated or truncated):
        t0 = time.perf_counter()
        action, _ = controller.predict(obs)
        decisions.append(time.perf_counter() - t0)
        obs, reward, terminated, truncated, info = env.step(action)
        total_reward += float(reward)
        steps += int(info["passenger_steps"])
        falls += int(info["passenger_falls"])
        peak_decel = max(peak_decel, -float(info["accel"]))
    env.close()
    ms = np.array(decisions) * 1e3
    return {
        "time_s": float(info["time"]),
        "distance_m": float(info["position"]),
        "final_speed_m_s": float(info["speed"]),
        "collision": float(bool(info["collision"])),
        "impact_speed_m_s": float(info["impact_speed"]),
        "peak_decel_m_s2": peak_decel,
        "passenger_steps": float(steps),
        "passenger_falls": float(falls),
        "return": total_reward,
        "decision_ms_median": float(np.median(ms)),
        "decision_ms_p99": float(np.percentile(ms, 99)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lexbus demo", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-fig4",
                        help=f"named scenario ({', '.join(SCENARIO_NAMES)}) or 'random'")
    parser.add_argument("--policy", default="by_kind", choices=POLICIES)
    parser.add_argument("--seed", type=seed, default=0)
    args = parser.parse_args(argv)
    scenario = None if args.scenario == "random" else args.scenario
    if scenario is not None and scenario not in SCENARIO_NAMES:
        parser.error(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIO_NAMES)}")
    metrics = run_episode(scenario, args.policy, args.seed)
    print(f"BusDecel-v0, scenario {args.scenario}, LexMPC({args.policy!r}), seed {args.seed}")
    width = max(len(k) for k in metrics)
    for key, value in metrics.items():
        print(f"  {key:<{width}}  {value:.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
