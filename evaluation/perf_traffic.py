"""Speed of ``BusTraffic-v0`` against highway-env's ``highway-fast-v0`` (``perf traffic``).

Both envs are made with ``gym.make`` in the same process, driven by uniformly random actions
drawn beforehand (so the action sampler is not what is timed), episodes that end are reset
inside the timed loop (as in training), best of ``repeats`` timings. Besides steps per second
(the measure of the target) the simulated time per wall-clock second is reported: one
``BusTraffic-v0`` step is its control period ``dt`` (0.1 s), one ``highway-fast-v0`` step is one
second of its simulation (policy frequency 1 Hz, five 0.2 s simulation steps).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lexbus.evaluation.perf import best_steps_per_second


def timed_steps(env_id: str, steps: int, seed: int = 0, repeats: int = 2,
                **make_kwargs: Any) -> dict[str, float]:
    """Best steps per second of ``steps`` random actions and the simulated seconds per second.

    Works for Box and Discrete action spaces.
    """
    if steps < 1 or repeats < 1:
        raise ValueError(f"steps and repeats must be >= 1, got {steps}, {repeats}")
    env = gym.make(env_id, **make_kwargs)
    rng = np.random.default_rng(seed)
    space = env.action_space
    if isinstance(space, spaces.Box):
        actions: Any = rng.uniform(space.low, space.high,
                                   size=(steps, *space.shape)).astype(space.dtype)
    elif isinstance(space, spaces.Discrete):
        actions = (space.start + rng.integers(0, space.n, size=steps)).tolist()
    else:
        raise ValueError(f"{env_id}: unsupported action space {space}")
    base = env.unwrapped
    step_time = 1.0 / float(base.config["policy_frequency"])
    best = best_steps_per_second(env, actions, seed, repeats)
    env.close()
    return {"steps_per_s": best, "simulated_s_per_s": best * step_time, "step_s": step_time}


def run_traffic_benchmark(bus_steps: int = 5000, highway_steps: int = 200, seed: int = 0,
                          repeats: int = 2) -> dict[str, Any]:
    """Steps per second of ``BusTraffic-v0`` (default config) and ``highway-fast-v0``."""
    import highway_env  # noqa: F401  (registers highway-fast-v0)

    import lexbus  # noqa: F401  (registers BusTraffic-v0)

    bus = timed_steps("BusTraffic-v0", bus_steps, seed, repeats)
    ref = timed_steps("highway-fast-v0", highway_steps, seed, repeats)
    return {"bustraffic": bus, "highway_fast": ref,
            "ratio": bus["steps_per_s"] / ref["steps_per_s"],
            "simulated_time_ratio": bus["simulated_s_per_s"] / ref["simulated_s_per_s"]}
