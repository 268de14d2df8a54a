"""Record one episode to MP4: ``python -m lexbus.evaluation.video`` (``lexbus video``).

The env renders offscreen (``render_mode="rgb_array"``, ``SDL_VIDEODRIVER=dummy`` unless set):
both through highway-env's ``EnvViewer`` (``BusDecel-v0``: its pygame renderer with
``config={"render": {"viewer": "pygame"}}``); gymnasium's ``RecordVideo`` wrapper collects the
frames and writes the MP4 (it needs moviepy: ``pip install "lexbus[video]"``). Frames play in
real time (one per control period).

Example::

    lexbus video --env BusTraffic-v0 --scenario brake-cutin --controller lexmpc-strict --out videos
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lexbus.argtypes import file_name, positive_float, seed, writable_dir

CONTROLLERS = ("lexmpc-strict", "lexmpc-at-all-cost", "lexmpc-by-kind", "zero", "random")
ENVS = ("BusTraffic-v0", "BusDecel-v0")


def _policy(name: str, env: Any, seed: int) -> Any:
    """``predict(obs) -> (action, state)`` for a controller name."""
    if name.startswith("lexmpc-"):
        from lexbus.controllers.mpc import LexMPC

        return LexMPC(name[len("lexmpc-"):].replace("-", "_"), env=env)
    space = env.action_space
    rng = np.random.default_rng(seed)

    class _Simple:
        def predict(self, obs: Any, *args: Any, **kwargs: Any) -> tuple[np.ndarray, None]:
            if name == "zero":
                return np.zeros(space.shape, dtype=space.dtype), None
            return rng.uniform(space.low, space.high).astype(space.dtype), None

    return _Simple()


def record_episode(env_id: str = "BusTraffic-v0", out: str | os.PathLike = "videos",
                   controller: str = "lexmpc-strict", seed: int = 0,
                   scenario: str | None = None, time_limit: float | None = None,
                   config: dict[str, Any] | None = None, name: str | None = None
                   ) -> dict[str, Any]:
    """Run one episode with ``controller`` and write it as MP4 into ``out``.

    Returns the video path, the number of steps and frames and the last info.
    """
    if env_id not in ENVS:
        raise ValueError(f"unknown env {env_id!r}; choose from {', '.join(ENVS)}")
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose from "
                         f"{', '.join(CONTROLLERS)}")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    import lexbus  # noqa: F401  (registers the envs)

    prefix = name or env_id.replace("-v0", "").lower()
    env = gym.make(env_id, config=config or {}, render_mode="rgb_array")
    if time_limit is not None and time_limit > env.unwrapped.max_time_limit:
        # episodes are only as long as the configured time limit allows (the observation bound)
        env = gym.make(env_id, config={**(config or {}), "time_limit": time_limit},
                       render_mode="rgb_array")
    video = RecordVideo(env, str(out), episode_trigger=lambda episode: episode == 0,
                        name_prefix=prefix, disable_logger=True)
    base = env.unwrapped
    if hasattr(base, "set_record_video_wrapper"):  # highway-env: frames between decisions too
        base.set_record_video_wrapper(video)
    policy = _policy(controller, video, seed)
    options: dict[str, Any] = {}
    if scenario is not None:
        options["scenario"] = scenario
    if time_limit is not None:
        options["time_limit"] = time_limit
    obs, info = video.reset(seed=seed, options=options)
    steps = 0
    done = False
    while not done:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = video.step(action)
        steps += 1
        done = terminated or truncated
    frames = len(video.recorded_frames)
    video.close()
    path = Path(out) / f"{prefix}-episode-0.mp4"
    return {"path": str(path), "steps": steps, "frames": frames, "info": info,
            "fps": video.frames_per_sec}


def scenario_names(env_id: str) -> tuple[str, ...]:
    """The named scenarios of ``env_id`` (one of :data:`ENVS`)."""
    if env_id == "BusTraffic-v0":
        from lexbus.bus_env.traffic import TRAFFIC_SCENARIOS

        return TRAFFIC_SCENARIOS
    from lexbus.bus_env.scenario import SCENARIO_NAMES

    return SCENARIO_NAMES


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lexbus.evaluation.video",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="BusTraffic-v0", choices=ENVS)
    parser.add_argument("--controller", default="lexmpc-strict", choices=CONTROLLERS)
    parser.add_argument("--scenario", default=None,
                        help="named scenario (BusTraffic-v0: brake-cutin, curve; BusDecel-v0: "
                             "paper-fig2 ... paper-fig9); default: random")
    parser.add_argument("--seed", type=seed, default=0)
    parser.add_argument("--time-limit", type=positive_float, default=None,
                        help="episode length (s); default: the env's")
    parser.add_argument("--out", type=writable_dir, default="videos",
                        help="output folder (default videos/)")
    parser.add_argument("--name", type=file_name, default=None,
                        help="file name prefix, a plain name (default: the env's)")
    args = parser.parse_args(argv)
    known = scenario_names(args.env)
    if args.scenario is not None and args.scenario not in known:
        parser.error(f"unknown scenario {args.scenario!r} for {args.env}; "
                     f"choose from {', '.join(known)}")
    from gymnasium.error import DependencyNotInstalled

    try:
        result = record_episode(args.env, args.out, args.controller, args.seed, args.scenario,
                                args.time_limit, name=args.name)
    except (ImportError, DependencyNotInstalled) as err:  # moviepy missing
        print(f"cannot record: {err}; install the video extra: pip install \"lexbus[video]\"",
              file=sys.stderr)
        return 1
    info = result["info"]
    print(f"wrote {result['path']}: {result['frames']} frames at {result['fps']} fps, "
          f"{result['steps']} steps, t = {info.get('time', 0.0):.1f} s, "
          f"collision {info.get('collision')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
