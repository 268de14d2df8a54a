"""The paper's figures, from the open-loop plans and from closed-loop runs of BusDecel-v0.

    python -m lexbus.evaluation.figures paper [--out results/figures]

writes ``paper-fig2.png`` ... ``paper-fig6.png``: position, speed and acceleration against time,
as in the paper, with the open-loop plan at t = 0 (dashed) and the closed-loop trajectory of the
env driven by the same controller (solid). Figs. 2-5 use LexMPC ((3), (3)+(7), (8), (10));
Fig. 6 uses the weighted QP (11). Then ``paper-fig8.png`` (the step-in regions I-V at
11.11 m/s) and ``paper-fig9.png`` (defensive driving past two pedestrians, closed loop), from
:mod:`lexbus.evaluation.figures_defensive`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.plan import Plan
from lexbus.controllers.weighted import WeightedMPC
from lexbus.evaluation.plotting import save_figure


@dataclass(frozen=True)
class PaperFigure:
    """One of the paper's plan figures: its scenario, controller and initial state."""

    number: int
    title: str
    policy: str  # LexMPC policy, or "weighted" for QP (11)
    speed: float
    desired_speed: float
    obstacle: float | None
    stop_line: float | None = None


PAPER_FIGURES: tuple[PaperFigure, ...] = (
    PaperFigure(2, "LexP (3): comfortable stop within the 12 s horizon", "comfort", 11.11, 11.11,
                None),
    PaperFigure(3, "LexP (3)-(7): comfortable stop in front of an obstacle at 35 m", "comfort",
                5.55, 5.55, None, stop_line=35.0),
    PaperFigure(4, "LexP (8): beyond the comfort limit to avoid an obstacle at 30 m",
                "at_all_cost", 11.11, 11.11, 30.0),
    PaperFigure(5, "LexP (10): strict safety limit, obstacle at 20 m cannot be avoided",
                "strict", 11.11, 11.11, 20.0),
    PaperFigure(6, "QP (11): weighted approximation of Fig. 4", "weighted", 11.11, 11.11, 30.0),
)


def make_controller(policy: str, env: Any = None) -> Any:
    """LexMPC for a LexP policy, WeightedMPC for ``"weighted"``."""
    if policy == "weighted":
        return WeightedMPC(env=env)
    return LexMPC(policy, env=env)


def open_loop(fig: PaperFigure) -> Plan:
    """The plan at t = 0 from the figure's initial state."""
    return make_controller(fig.policy).plan(fig.speed, 0.0, fig.desired_speed, fig.obstacle,
                                            stop_line=fig.stop_line)


def closed_loop(fig: PaperFigure, duration: float = 12.0) -> dict[str, np.ndarray]:
    """Run the figure's named scenario in BusDecel-v0 with its controller for ``duration`` s."""
    env = gym.make("BusDecel-v0")
    controller = make_controller(fig.policy, env=env)
    obs, info = env.reset(seed=0, options={"scenario": f"paper-fig{fig.number}"})
    log: dict[str, list[float]] = {"time": [0.0], "position": [0.0], "speed": [info["speed"]],
                                   "accel": [info["accel"]]}
    x0 = info["position"]
    done = False
    while not done and info["time"] < duration - 1e-9:
        action, _ = controller.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        log["time"].append(info["time"])
        log["position"].append(info["position"] - x0)
        log["speed"].append(info["speed"])
        log["accel"].append(info["accel"])
    env.close()
    return {k: np.asarray(v) for k, v in log.items()}


def plot_figure(fig: PaperFigure, plan: Plan, run: dict[str, np.ndarray] | None,
                path: Path) -> Path:
    """Three stacked panels x(t), v(t), a(t) like the paper's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.linspace(0.0, plan.times[-1], 601)
    x, v, a = plan.state_at(t)
    f, axes = plt.subplots(3, 1, figsize=(6.0, 6.5), sharex=True)
    for ax, y, key, label in zip(axes, (x, v, a), ("position", "speed", "accel"),
                                 ("x (m)", "v (m/s)", "a (m/s²)"), strict=True):
        ax.plot(t, y, "k--", lw=1.4, label="plan at t = 0")
        if run is not None:
            ax.plot(run["time"], run[key], color="tab:blue", lw=1.6, label="closed loop (env)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    bound = plan.obstacle[np.isfinite(plan.obstacle)]
    if bound.size:
        axes[0].axhline(bound.min(), color="tab:red", lw=1, label="obstacle")
    axes[2].axhline(-1.23, color="tab:green", lw=0.8, ls=":", label="comfort limit")
    if np.min(a) < -2.0:
        axes[2].axhline(-3.7, color="tab:red", lw=0.8, ls=":", label="safety limit")
    axes[2].set_xlabel("Time (s)")
    axes[2].set_xlim(0, 12)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[2].legend(loc="lower right", fontsize=8)
    return save_figure(f, path, dpi=120, title=f"Fig. {fig.number}: {fig.title}",
                       make_folder=True)


def paper_figures(out: Path, closed: bool = True,
                  progress: Callable[[str], None] = print) -> list[Path]:
    """Write Figs. 2-6 to ``out``; returns the files written."""
    written = []
    for fig in PAPER_FIGURES:
        plan = open_loop(fig)
        run = closed_loop(fig) if closed else None
        path = plot_figure(fig, plan, run, out / f"paper-fig{fig.number}.png")
        progress(f"wrote {path}")
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lexbus.evaluation.figures",
        description="Write figures as PNG files: the paper's (Figs. 2-6, 8, 9) and the "
                    "benchmark's (a quick benchmark run, `lexbus bench --quick`).")
    parser.add_argument("which", nargs="?", default="all", choices=["all", "paper", "bench"],
                        help="which figures (default: all)")
    parser.add_argument("--out", type=Path, default=Path("results/figures"))
    parser.add_argument("--open-loop-only", action="store_true",
                        help="skip the closed-loop runs of the paper's figures")
    parser.add_argument("--workers", type=int, default=None,
                        help="benchmark worker processes (default: all cores)")
    args = parser.parse_args(argv)
    if args.which in ("all", "paper"):
        paper_figures(args.out, closed=not args.open_loop_only)
        from lexbus.evaluation.figures_defensive import defensive_figures

        for path in defensive_figures(args.out):
            print(f"wrote {path}")
    if args.which in ("all", "bench"):
        from lexbus.evaluation import benchmark

        bench_argv = ["--quick", "--out", str(args.out / "bench")]
        if args.workers is not None:
            bench_argv += ["--workers", str(args.workers)]
        benchmark.main(bench_argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
