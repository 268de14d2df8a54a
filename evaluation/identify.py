"""``lexbus identify``: the actuator's delay and offset from logs, eq. (12), and Fig. 7.

    python -m lexbus.evaluation.identify LOG [LOG ...] [--json] [--plot fig7.png]
    python -m lexbus.evaluation.identify simulate OUT.csv [--scenario paper-fig3] [--noise 0.05]

A log is a CSV with header ``time,desired,measured`` (s, m/s^2, m/s^2; an optional ``speed``
column, m/s, marks the samples at rest), as a logger on a real bus writes it
(:mod:`lexbus.bus_env.actuator_log`). Several logs are fitted together, as the paper fits "the whole
set of recorded experiments". The fit is :func:`lexbus.controllers.identification.identify`: the
L1-optimal offset for each delay is a median, the delay is searched on the log's time grid and
refined below it by interpolation; the uncertainty is a moving-block bootstrap. ``--plot``
draws Fig. 7's panels, one per log: the desired acceleration (black dots), the measured one
(blue) and the measured one corrected for delay and offset (red).

``simulate`` writes such a log from ``BusDecel-v0`` with an actuator model (default the
paper's, 0.2 s and 0.42 m/s^2), driven by the uncompensated LexMPC as the paper's bus was,
with white measurement noise (default 0.05 m/s^2) on the logged measured acceleration while
the bus moves. (The env's own ``noise_std`` is a disturbance of the plant that its
``accel_command`` field also carries -- the env reconstructs the drive from the actual
acceleration -- so desired and measured would share it sample by sample, which pulls an L1
delay fit towards 0 on smooth profiles; a bus logger's desired signal is the clean command.)
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.argtypes import finite_float, nonnegative_int, positive_float, seed, writable_file
from lexbus.bus_env.actuator_log import (
    ActuatorLog,
    ActuatorLogger,
    read_actuator_log,
    write_actuator_log,
)
from lexbus.bus_env.scenario import SCENARIO_NAMES
from lexbus.controllers.identification import ActuatorEstimate, IdentificationSettings, identify
from lexbus.controllers.mpc import POLICIES, LexMPC
from lexbus.evaluation.plotting import save_figure


def simulate_log(scenario: str = "paper-fig3", policy: str = "strict",
                 actuator: Any = "paper", noise_std: float = 0.05, seed: int = 0,
                 dt: float = 0.1, compensation: Any = None,
                 include_speed: bool = False) -> ActuatorLog:
    """One episode of ``scenario`` driven by ``LexMPC(policy)`` through ``actuator`` (a
    preset name or a dict of ``ActuatorModel`` fields), logged every control period ``dt``
    (s), with white measurement noise of std ``noise_std`` (m/s^2, drawn from ``seed``) on the
    measured column while the bus moves (at standstill it reads exactly 0, as an acceleration
    derived from wheel speeds does; with ``include_speed`` the log marks standstill itself)."""
    if not (math.isfinite(noise_std) and noise_std >= 0):
        raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std!r}")
    if isinstance(actuator, str):
        from lexbus.bus_env.dynamics import actuator_preset

        model = actuator_preset(actuator)
        act = {"delay": model.delay, "offset": model.offset, "noise_std": model.noise_std}
    else:
        act = dict(actuator)
    env = ActuatorLogger(gym.make("BusDecel-v0", config={"actuator": act, "dt": dt}),
                         include_speed=include_speed)
    ctrl = LexMPC(policy, env=env, compensation=compensation)
    obs, _ = env.reset(seed=seed, options={"scenario": scenario})
    done = False
    while not done:
        action, _ = ctrl.predict(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    log = env.log
    env.close()
    # like an acceleration from wheel speeds: noisy while moving, exactly 0 at standstill
    moving = log.measured != 0.0
    noise = np.random.default_rng(seed).standard_normal(len(log)) * noise_std * moving
    return ActuatorLog(log.time, log.desired, log.measured + noise, log.speed,
                       name=f"{scenario} ({policy}, seed {seed})")


def plot_fig7(logs: Sequence[ActuatorLog], estimate: ActuatorEstimate, path: str | Path) -> Path:
    """Fig. 7's panels, one per log: desired (black dots), measured (blue), corrected (red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(logs)
    fig, axes = plt.subplots(n, 1, figsize=(6.4, 2.6 * n), squeeze=False)
    for ax, log in zip(axes[:, 0], logs, strict=True):
        t = log.time - log.time[0]
        ax.plot(t, log.desired, "k.", ms=3, label="desired")
        ax.plot(t, log.measured, "b-", lw=1.2, label="measured")
        ax.plot(t, estimate.corrected(log), "r-", lw=1.2,
                label=f"corrected ({estimate.delay:.3f} s, {estimate.offset:+.3f} m/s$^2$)")
        ax.set_ylabel("accel. (m/s$^2$)")
        ax.set_title(log.name, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("Time (s)")
    return save_figure(fig, path, dpi=120)


def _fmt_pm(value: float, std: float, ci: tuple[float, float], unit: str, digits: int) -> str:
    s = f"{value:.{digits}f} {unit}"
    if math.isfinite(std):
        s += f" +/- {std:.{digits}f} (95 %: {ci[0]:.{digits}f} .. {ci[1]:.{digits}f})"
    return s


def _bootstrap_progress(quiet: bool) -> Any:
    """A tqdm wrapper for the bootstrap resamples (on stderr; None with ``quiet``)."""
    if quiet:
        return None
    from tqdm import tqdm

    return lambda it: tqdm(it, desc="bootstrap", unit="fit", leave=False, mininterval=0.5)


def _identify_main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="lexbus identify",
        description="Estimate the actuator's time delay and constant offset from logs "
                    "(eq. (12)); 'lexbus identify simulate OUT.csv' writes a log from the env.")
    parser.add_argument("logs", nargs="+", metavar="LOG",
                        help="CSV with header time,desired,measured[,speed]")
    parser.add_argument("--json", action="store_true",
                        help='print {"delay": s, "offset": m/s^2, ...} as JSON')
    parser.add_argument("--plot", metavar="PATH", type=writable_file,
                        help="draw Fig. 7's panels to this PNG")
    parser.add_argument("--max-delay", type=positive_float, default=1.0,
                        help="largest delay searched (s)")
    parser.add_argument("--bootstrap", type=nonnegative_int, default=200,
                        help="block-bootstrap resamples for the uncertainty (0: none)")
    parser.add_argument("--block", type=positive_float, default=1.0,
                        help="bootstrap block length (s)")
    parser.add_argument("--seed", type=seed, default=0, help="bootstrap seed")
    args = parser.parse_args(argv)
    try:
        settings = IdentificationSettings(max_delay=args.max_delay, bootstrap=args.bootstrap,
                                          block=args.block, seed=args.seed)
        logs = [read_actuator_log(p) for p in args.logs]
        t0 = time.perf_counter()
        est = identify(logs, settings, progress=_bootstrap_progress(args.json))
        elapsed = time.perf_counter() - t0
    except (ValueError, OSError) as err:
        parser.error(str(err))
    plot = plot_fig7(logs, est, args.plot) if args.plot else None
    if args.json:
        out = est.as_dict()
        out["logs"] = [str(p) for p in args.logs]
        out["fit_seconds"] = elapsed
        if plot is not None:
            out["plot"] = str(plot)
        print(json.dumps(out, indent=1))
        return 0
    print(f"actuator identification, eq. (12): {len(logs)} log(s), {est.samples} samples "
          f"used, grid {est.grid_step:g} s")
    print(f"  delay   {_fmt_pm(est.delay, est.delay_std, est.delay_ci95, 's', 4)}")
    print(f"  offset  {_fmt_pm(est.offset, est.offset_std, est.offset_ci95, 'm/s^2', 4)}"
          f"  (extra deceleration: measured = desired(t - delay) - offset)")
    print(f"  mean |residual| {est.residual:.4f} m/s^2 (uncorrected {est.raw_residual:.4f})")
    print(f"  uncertainty: {est.uncertainty}; fit {elapsed:.2f} s")
    if plot is not None:
        print(f"  Fig. 7 panels: {plot}")
    return 0


def _simulate_main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="lexbus identify simulate",
        description="Write an actuator log (time,desired,measured) of one BusDecel-v0 episode "
                    "driven by the uncompensated LexMPC through an actuator model.")
    parser.add_argument("out", metavar="OUT.csv", type=writable_file)
    parser.add_argument("--scenario", default="paper-fig3", choices=SCENARIO_NAMES)
    parser.add_argument("--policy", default="strict", choices=POLICIES)
    parser.add_argument("--delay", type=finite_float(0.0), default=None,
                        help="actuator delay (s); default the paper's 0.2")
    parser.add_argument("--offset", type=finite_float(), default=None,
                        help="actuator offset (m/s^2); default the paper's 0.42")
    parser.add_argument("--noise", type=finite_float(0.0), default=0.05,
                        help="measurement noise std on the measured column (m/s^2), "
                             "default 0.05")
    parser.add_argument("--dt", type=positive_float, default=0.1,
                        help="control and log period (s)")
    parser.add_argument("--seed", type=seed, default=0)
    parser.add_argument("--compensated", action="store_true",
                        help="drive with the compensated LexMPC instead")
    parser.add_argument("--speed", action="store_true", help="also write a speed column")
    args = parser.parse_args(argv)
    from lexbus.bus_env.dynamics import actuator_preset

    paper = actuator_preset("paper")
    act = {"delay": paper.delay if args.delay is None else args.delay,
           "offset": paper.offset if args.offset is None else args.offset}
    try:
        log = simulate_log(args.scenario, args.policy, act, args.noise, args.seed, args.dt,
                           "auto" if args.compensated else None, args.speed)
    except ValueError as err:
        parser.error(str(err))
    path = write_actuator_log(args.out, log)
    print(f"wrote {path}: {len(log)} samples over {log.duration:.1f} s ({log.name}; actuator "
          f"delay {act['delay']:g} s, offset {act['offset']:g} m/s^2, noise {args.noise:g} "
          f"m/s^2)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``lexbus identify LOG ... [--json] [--plot PATH]`` or ``lexbus identify simulate OUT``."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "simulate":
        return _simulate_main(argv[1:])
    return _identify_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
