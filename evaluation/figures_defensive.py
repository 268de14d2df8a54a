"""Figs. 8 and 9 of the paper (Sec. VII, defensive driving).

* Fig. 8: the regions I-V of a possible step-in (time, distance) for a bus at 11.11 m/s
  (:func:`lexbus.controllers.defensive.step_in_region`), with the black line (constant speed) and
  the blue curve (fastest stop under a_max, like Fig. 5).
* Fig. 9: the ``paper-fig9`` scenario driven in closed loop by
  :class:`lexbus.controllers.defensive.DefensiveMPC`: x, v, a against time, the pedestrians'
  positions and which plan (optimistic / pessimistic) was driven.

``defensive_figures(out)`` writes both (``paper-fig8.png``, ``paper-fig9.png``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from lexbus.bus_env.params import BusParams
from lexbus.bus_env.scenario import (
    PAPER_FIG9_PEDESTRIAN_1_DISTANCE,
    PAPER_FIG9_PEDESTRIAN_2_DISTANCE,
    PAPER_NOMINAL_SPEED,
)
from lexbus.controllers.defensive import REGIONS, DefensiveMPC, step_in_region, stopping_distance_at
from lexbus.evaluation.plotting import save_figure


def fig9_run(params: BusParams | None = None) -> dict[str, np.ndarray]:
    """Closed loop of DefensiveMPC on ``paper-fig9``: time, position, speed, accel, choice, and
    the region (1..5, 0 if no pedestrian seen) of the next pedestrian at every control period."""
    import lexbus  # noqa: F401

    env = gym.make("lexbus:BusDecel-v0")
    ctrl = DefensiveMPC(env=env, params=params)
    view = env.unwrapped.observation_view
    obs, info = env.reset(seed=0, options={"scenario": "paper-fig9"})
    log: dict[str, list[Any]] = {k: [] for k in ("time", "position", "speed", "accel",
                                                 "choice", "region")}
    done = False
    p = params or BusParams()
    while not done:
        o = view.decode(obs)
        action, _ = ctrl.predict(obs)
        region = 0
        if o["pedestrian_present"] > 0.5:
            region = step_in_region(o["pedestrian_time_to_step_in"], o["pedestrian_distance"],
                                    o["speed"], p, accel=o["accel"])
        log["time"].append(info["time"])
        log["position"].append(info["position"])
        log["speed"].append(info["speed"])
        log["accel"].append(info["accel"])
        log["choice"].append(ctrl.last_choice)
        log["region"].append(region)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    env.close()
    return {k: np.asarray(v) for k, v in log.items()}


def plot_fig8(path: Path, speed: float = PAPER_NOMINAL_SPEED,
              params: BusParams | None = None) -> Path:
    """Regions I-V of Fig. 8 on t in [0, 4] s, d in [0, 40] m for a bus at ``speed``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    p = params or BusParams()
    t = np.linspace(0.0, 4.0, 321)
    d = np.linspace(0.0, 40.0, 321)
    grid = np.array([[step_in_region(ti, di, speed, p) for ti in t] for di in d])
    colors = ["#cfe8cf", "#9fd49f", "#cfdcf0", "#e4ecf7", "#f4b6b6"]
    f, ax = plt.subplots(figsize=(6.0, 4.2))
    ax.pcolormesh(t, d, grid, cmap=ListedColormap(colors), vmin=0.5, vmax=5.5, shading="auto")
    ax.plot(t, speed * t, "k", lw=1.8, label="constant speed")
    ax.plot(t, stopping_distance_at(t, speed, p), color="tab:blue", lw=1.8,
            label="fastest stop under a_max")
    for r in range(1, 6):
        mask = grid == r
        if mask.any():
            iy, ix = np.argwhere(mask)[len(np.argwhere(mask)) // 2]
            ax.text(t[ix], d[iy], REGIONS[r - 1], ha="center", va="center", fontsize=12,
                    fontweight="bold")
    ax.set_xlim(0, 4)
    ax.set_ylim(0, 40)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"Fig. 8: step-in regions at {speed:.2f} m/s", fontsize=10)
    return save_figure(f, path, dpi=120, make_folder=True)


def plot_fig9(path: Path, run: dict[str, np.ndarray] | None = None,
              params: BusParams | None = None) -> Path:
    """x, v, a against time of the closed-loop ``paper-fig9`` run (as the paper's Fig. 9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = run if run is not None else fig9_run(params)
    p = params or BusParams()
    t = run["time"]
    keep = t <= 12.0 + 1e-9
    f, axes = plt.subplots(3, 1, figsize=(6.0, 6.5), sharex=True)
    for ax, key, label in zip(axes, ("position", "speed", "accel"),
                              ("x (m)", "v (m/s)", "a (m/s²)"), strict=True):
        ax.plot(t[keep], run[key][keep], color="tab:blue", lw=1.6)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    pess = keep & (run["choice"] == "pessimistic")
    axes[2].plot(t[pess], run["accel"][pess], ".", color="tab:orange", ms=3,
                 label="pessimistic plan driven")
    for dist, name in ((PAPER_FIG9_PEDESTRIAN_1_DISTANCE, "pedestrian 1 (2 s)"),
                       (PAPER_FIG9_PEDESTRIAN_2_DISTANCE, "pedestrian 2 (1 s)")):
        axes[0].axhline(dist, color="tab:red", lw=0.8, ls="--")
        axes[0].text(0.2, dist + 2, name, fontsize=7, color="tab:red")
    axes[2].axhline(-p.comfort_accel, color="tab:green", lw=0.8, ls=":", label="comfort limit")
    axes[2].axhline(p.comfort_accel, color="tab:green", lw=0.8, ls=":")
    axes[2].axhline(-p.safety_accel, color="tab:red", lw=0.8, ls=":", label="safety limit")
    axes[2].legend(loc="lower right", fontsize=7)
    axes[2].set_xlabel("Time (s)")
    axes[2].set_xlim(0, 12)
    return save_figure(
        f, path, dpi=120, make_folder=True,
        title="Fig. 9: defensive driving past two pedestrians (DefensiveMPC, closed loop)")


def defensive_figures(out: Path) -> list[Path]:
    """Write Figs. 8 and 9 to ``out``; returns the files written."""
    out = Path(out)
    return [plot_fig8(out / "paper-fig8.png"), plot_fig9(out / "paper-fig9.png")]


if __name__ == "__main__":
    for written in defensive_figures(Path("results/figures")):
        print(f"wrote {written}")
