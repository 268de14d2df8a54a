"""Does pre-compensating the actuator make the bus stop where and when planned? (Sec. VI)

With the paper's actuator (``config["actuator"] = "paper"``: 0.2 s delay, 0.42 m/s^2 extra
deceleration) the strict LexMPC (10) drives

* ``lexmpc-strict``: uncompensated (``compensation=None``), as the paper's bus did;
* ``lexmpc-compensated``: ``compensation="auto"`` (:mod:`lexbus.controllers.compensation`),

over two suites:

* ``paper``: the named scenarios where the bus stops: ``paper-fig3`` (red light 35 m ahead at
  5.55 m/s), ``paper-fig2`` (terminal at 77.57 m), ``paper-fig4`` (a person 30 m ahead);
* ``red-light``: random worlds with traffic lights only (``RED_LIGHT_CONFIG``: 10 lights per
  km on a 400 m route, no obstacles, vehicles, pedestrians or bus stops), seeds 0, 1, ...

Per stop (every instant the bus comes to rest, matched to the nearest stop line, obstacle or
terminal within ``STOP_RANGE`` m, ground truth from the scenario description):

* ``error`` (m): stop position minus the line's (negative: short of it, positive: past it);
* ``jolt`` (m/s^2): |a| just before standstill (the env's ``info["stop_jolt"]``): the
  deceleration the brakes suddenly take off the body, which made the paper's bus oscillate;
* ``steps``: passenger recovery steps from ``STEP_WINDOW[0]`` s before to ``STEP_WINDOW[1]`` s
  after the stop.

    python -m lexbus.evaluation.compensation_eval [--suite paper,red-light] [--episodes 5] \
        [--json F]
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.mpc import LexMPC

#: Controllers compared: name -> LexMPC compensation option.
CONTROLLERS: dict[str, Any] = {"lexmpc-strict": None, "lexmpc-compensated": "auto"}
#: Named scenarios of the ``paper`` suite (those with a stop).
PAPER_SCENARIOS: tuple[str, ...] = ("paper-fig3", "paper-fig2", "paper-fig4")
#: Random worlds with traffic lights only.
RED_LIGHT_CONFIG: dict[str, Any] = {
    "route_length": 400.0,
    "time_limit": 100.0,
    "obstacles": {"rate": 0.0},
    "lead_vehicles": {"probability": 0.0},
    "pedestrians": {"per_km": 0.0},
    "bus_stops": {"per_km": 0.0},
    "lights": {"per_km": 10.0, "min_distance": 40.0},
}
SUITES: tuple[str, ...] = ("paper", "red-light")
#: A stop within this distance (m) of a line counts as a stop at that line.
STOP_RANGE = 5.0
#: Window (s before, s after) of a stop over which passenger recovery steps are counted.
STEP_WINDOW = (1.0, 3.0)


@dataclass
class Stop:
    """One standstill: where (m), when (s), at which line (m, kind), error (m), jolt (m/s^2),
    passenger recovery steps around it."""

    time: float
    position: float
    line: float
    kind: str
    error: float
    jolt: float
    steps: int = 0


@dataclass
class EpisodeResult:
    """One episode of one controller."""

    controller: str
    suite: str
    scenario: str
    seed: int
    stops: list[Stop] = field(default_factory=list)
    passenger_steps: int = 0
    passenger_falls: int = 0
    red_light_violations: int = 0
    collision: bool = False
    replans: int = 0
    steps: int = 0


def _lines(description: Mapping[str, Any]) -> list[tuple[float, str]]:
    """Stop lines and obstacles of a scenario description: (position m, kind)."""
    lines = [(float(p), "light") for p in description.get("lights", [])]
    lines += [(float(s[0]), "bus_stop") for s in description.get("bus_stops", [])]
    lines += [(float(o[1]), str(o[0])) for o in description.get("obstacles", [])]
    lines.append((float(description["route_length"]), "terminal"))
    return lines


def run_episode(controller: str, suite: str, scenario: str | None, seed: int,
                actuator: Any = "paper", config: Mapping[str, Any] | None = None
                ) -> EpisodeResult:
    """Drive one episode with ``controller`` (a key of :data:`CONTROLLERS`)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; valid: {', '.join(CONTROLLERS)}")
    cfg = dict(config or {})
    cfg["actuator"] = actuator
    env = gym.make("BusDecel-v0", config=cfg)
    ctrl = LexMPC("strict", env=env, compensation=CONTROLLERS[controller])
    obs, info = env.reset(seed=seed, options={"scenario": scenario} if scenario else None)
    lines = _lines(info["scenario_description"])
    res = EpisodeResult(controller, suite, scenario or "random", seed)
    times: list[float] = []
    psteps: list[int] = []
    moving = info["speed"] > 0.0
    done = False
    while not done:
        action, _ = ctrl.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        t = float(info["time"])
        times.append(t)
        psteps.append(int(info["passenger_steps"]))
        res.passenger_falls += int(info["passenger_falls"])
        res.red_light_violations += int(bool(info["red_light_violation"]))
        res.collision = res.collision or bool(info["collision"])
        if moving and info["speed"] <= 0.0:
            x = float(info["position"])
            line, kind = min(lines, key=lambda lk: abs(x - lk[0]))
            if abs(x - line) <= STOP_RANGE:
                res.stops.append(Stop(t, x, line, kind, x - line,
                                      float(info.get("stop_jolt", math.nan))))
        moving = info["speed"] > 0.0
    env.close()
    tt, ps = np.asarray(times), np.asarray(psteps)
    for stop in res.stops:
        sel = (tt > stop.time - STEP_WINDOW[0] - 1e-9) & (tt <= stop.time + STEP_WINDOW[1] + 1e-9)
        stop.steps = int(ps[sel].sum())
    res.passenger_steps = int(ps.sum())
    res.replans = ctrl.replans
    res.steps = len(times)
    return res


def summarise(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Aggregate episodes of one (controller, suite): stop counts, |error| and jolt (mean,
    max), recovery steps per stop, totals."""
    stops = [s for r in results for s in r.stops]
    err = np.array([abs(s.error) for s in stops])
    jolt = np.array([s.jolt for s in stops])
    steps = np.array([s.steps for s in stops])

    def stat(a: np.ndarray, fn: Any) -> float:
        return float(fn(a)) if a.size else math.nan

    return {
        "episodes": len(results),
        "stops": len(stops),
        "stop_error_mean": stat(err, np.mean),
        "stop_error_max": stat(err, np.max),
        "stops_past_line": sum(1 for s in stops if s.error > 1e-3),
        "stop_jolt_mean": stat(jolt, np.mean),
        "stop_jolt_max": stat(jolt, np.max),
        "stop_steps_mean": stat(steps, np.mean),
        "passenger_steps": int(sum(r.passenger_steps for r in results)),
        "passenger_falls": int(sum(r.passenger_falls for r in results)),
        "red_light_violations": int(sum(r.red_light_violations for r in results)),
        "collisions": int(sum(r.collision for r in results)),
        "replans_per_step": float(sum(r.replans for r in results)
                                  / max(1, sum(r.steps for r in results))),
    }


def compare(suites: Sequence[str] = SUITES, episodes: int = 5, seed: int = 0,
            actuator: Any = "paper", controllers: Sequence[str] = tuple(CONTROLLERS)
            ) -> dict[str, Any]:
    """Run every controller on every suite; returns ``{"rows": [...], "episodes": [...]}``.

    ``paper`` runs each of :data:`PAPER_SCENARIOS` once (seed ``seed``); ``red-light`` runs
    ``episodes`` random worlds, seeds ``seed`` .. ``seed + episodes - 1``.
    """
    for s in suites:
        if s not in SUITES:
            raise ValueError(f"unknown suite {s!r}; valid: {', '.join(SUITES)}")
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    rows, runs = [], []
    for suite in suites:
        for name in controllers:
            if suite == "paper":
                res = [run_episode(name, suite, sc, seed, actuator) for sc in PAPER_SCENARIOS]
            else:
                res = [run_episode(name, suite, None, seed + i, actuator, RED_LIGHT_CONFIG)
                       for i in range(episodes)]
            rows.append({"controller": name, "suite": suite, **summarise(res)})
            runs.extend(res)
    return {"actuator": actuator, "rows": rows, "episodes": [asdict(r) for r in runs]}


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.4g}"
    return str(x)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lexbus.evaluation.compensation_eval",
        description="Uncompensated vs compensated LexMPC (strict) with the paper's actuator "
                    "(0.2 s, 0.42 m/s^2): stop error, stop jolt, passenger steps at stops.")
    parser.add_argument("--suite", default=",".join(SUITES),
                        help=f"comma-separated suites ({', '.join(SUITES)})")
    parser.add_argument("--episodes", type=int, default=5, help="red-light episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", help="write rows and per-stop details here")
    args = parser.parse_args(argv)
    suites = [s.strip() for s in args.suite.split(",") if s.strip()]
    try:
        out = compare(suites, args.episodes, args.seed)
    except ValueError as err:
        parser.error(str(err))
    cols = ["controller", "suite", "episodes", "stops", "stop_error_mean", "stop_error_max",
            "stops_past_line", "stop_jolt_mean", "stop_jolt_max", "stop_steps_mean",
            "passenger_steps", "red_light_violations", "collisions", "replans_per_step"]
    table = [[_fmt(r[c]) for c in cols] for r in out["rows"]]
    width = [max(len(c), *(len(row[i]) for row in table)) for i, c in enumerate(cols)]
    print("actuator 'paper' (delay 0.2 s, offset 0.42 m/s^2); errors m, jolts m/s^2")
    print("  ".join(c.ljust(w) for c, w in zip(cols, width, strict=True)))
    for row in table:
        print("  ".join(v.ljust(w) for v, w in zip(row, width, strict=True)))
    for ep in out["episodes"]:
        if ep["suite"] == "paper":
            for s in ep["stops"]:
                print(f"  {ep['controller']:<19} {ep['scenario']:<11} stop at "
                      f"{s['position']:.4f} m ({s['kind']} at {s['line']:g} m): error "
                      f"{s['error']:+.4f} m, jolt {s['jolt']:.4f} m/s^2, {s['steps']} steps")
            if not ep["stops"]:
                print(f"  {ep['controller']:<19} {ep['scenario']:<11} no stop at a line "
                      f"(collision: {ep['collision']})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
