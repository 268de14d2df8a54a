"""Figures of a benchmark run (:func:`draw_all`).

* ``metrics.png``: per-metric bars, one group per suite, one bar per controller, with the 95 %
  confidence half-widths of :func:`lexbus.evaluation.metrics.aggregate` as error bars;
* ``comfort-vs-safety.png``: per controller and suite, time above the comfort limit against
  the collision rate and passenger falls (lower left is better on both);
* ``falls-by-cause.png``: falls and recovery steps per controller, stacked by their cause;
* ``trajectories-<suite>.png``: speed and acceleration of every controller in the suite's first
  episode (the same seed for all), with the comfort and safety limits.
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lexbus.bus_env.fall_cause import CAUSES  # noqa: E402
from lexbus.bus_env.params import BusParams  # noqa: E402
from lexbus.evaluation.plotting import save_figure  # noqa: E402
from lexbus.evaluation.registry import CONTROLLERS  # noqa: E402

#: Distinct colours: tab10's ten, then tab20's ten lighter ones (bars of those get a hatch).
_PALETTE = [plt.get_cmap("tab10")(i) for i in range(10)] + [
    plt.get_cmap("tab20")(2 * i + 1) for i in range(10)]
_HATCHES = ("", "////", "....", "xxxx")


def controller_style(name: str) -> tuple[Any, str]:
    """(colour, bar hatch) of a controller: fixed by its place in the registry, so that a
    controller has the same colour in every figure of every run; other names by a stable hash."""
    names = list(CONTROLLERS)
    index = names.index(name) if name in names else len(names) + zlib.crc32(name.encode()) % 97
    colour = _PALETTE[index % len(_PALETTE)]
    return colour, _HATCHES[(index // 10) % len(_HATCHES)] if index >= 10 else ""


def nonnegative_error_bars(means: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(2, n) asymmetric error bars of a metric that is >= 0: the lower arm stops at 0."""
    lower = np.minimum(half, np.where(np.isfinite(means), np.maximum(means, 0.0), 0.0))
    return np.vstack([lower, half])


def _ordered(names: Any) -> list[str]:
    """Controller names in registry order (unknown names after, alphabetically)."""
    known = {n: i for i, n in enumerate(CONTROLLERS)}
    return sorted(dict.fromkeys(names), key=lambda n: (known.get(n, len(known)), n))

#: (row key, axis label) of the bar panels.
BAR_METRICS: tuple[tuple[str, str], ...] = (
    ("collision_rate", "collisions / episode"),
    ("avoidable_collision_rate", "avoidable collisions / episode"),
    ("comfort_excess_time", "time above a_c (s)"),
    ("safety_excess_time", "time above a_max (s)"),
    ("passenger_steps", "passenger recovery steps"),
    ("passenger_falls", "passenger falls"),
    ("jerk_rms", "RMS jerk (m/s³)"),
    ("speed_ratio", "mean speed / desired"),
    ("stop_jolt", "stop jolt (m/s²)"),
)


def _value(row: dict[str, Any], key: str) -> tuple[float, float]:
    v, ci = row.get(key), row.get(f"{key}_ci")
    v = math.nan if v is None else float(v)
    ci = 0.0 if ci is None or not math.isfinite(float(ci)) else float(ci)
    return v, ci


def draw_metric_bars(rows: list[dict[str, Any]], path: Path) -> Path:
    controllers = _ordered(r["controller"] for r in rows)
    suites = list(dict.fromkeys(r["suite"] for r in rows))
    table = {(r["controller"], r["suite"]): r for r in rows}
    n = len(BAR_METRICS)
    cols = 3
    fig, axes = plt.subplots(math.ceil(n / cols), cols,
                             figsize=(5.2 * cols, 2.9 * math.ceil(n / cols)), squeeze=False)
    width = 0.8 / max(len(controllers), 1)
    x = np.arange(len(suites))
    for ax, (key, label) in zip(axes.flat, BAR_METRICS, strict=False):
        for i, c in enumerate(controllers):
            vals = [_value(table[(c, s)], key) if (c, s) in table else (math.nan, 0.0)
                    for s in suites]
            means = np.array([v for v, _ in vals])
            half = np.array([e for _, e in vals])
            colour, hatch = controller_style(c)
            ax.bar(x + (i - (len(controllers) - 1) / 2) * width, means, width,
                   yerr=nonnegative_error_bars(means, half), color=colour, hatch=hatch, label=c,
                   capsize=1.5, error_kw={"elinewidth": 0.6}, edgecolor="white", linewidth=0.3)
        ax.set_ylim(bottom=0.0)
        ax.set_xticks(x, suites, rotation=20, fontsize=7)
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(controllers), 7), fontsize=7)
    return save_figure(fig, path, dpi=110, rect=(0, 0.06, 1, 1))


def draw_comfort_safety(rows: list[dict[str, Any]], path: Path) -> Path:
    controllers = _ordered(r["controller"] for r in rows)
    suites = list(dict.fromkeys(r["suite"] for r in rows))
    markers = "osD^v<>pP*hX"
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.3))
    for ax, key, label in ((axes[0], "collision_rate", "collisions / episode"),
                           (axes[1], "passenger_falls", "passenger falls / episode")):
        for c in controllers:
            for j, s in enumerate(suites):
                r = next((r for r in rows if r["controller"] == c and r["suite"] == s), None)
                if r is None:
                    continue
                ax.scatter(_value(r, "comfort_excess_time")[0], _value(r, key)[0],
                           color=controller_style(c)[0], marker=markers[j % len(markers)], s=28,
                           label=c if j == 0 else None)
        ax.set_xlabel("time above the comfort limit a_c per episode (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for j, s in enumerate(suites):
        axes[1].scatter([], [], color="gray", marker=markers[j % len(markers)], label=s)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return save_figure(fig, path, dpi=110, title="comfort vs safety (lower left is better)")


def draw_trajectories(trajectories: dict[tuple[str, str], dict[int, dict[str, list[float]]]],
                      suite: str, path: Path, params: BusParams | None = None) -> Path | None:
    p = params or BusParams()
    runs = {c: eps[min(eps)] for (c, s), eps in trajectories.items() if s == suite and eps}
    if not runs:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for c in _ordered(runs):
        tr, colour = runs[c], controller_style(c)[0]
        axes[0].plot(tr["time"], tr["speed"], color=colour, lw=1.2, label=c)
        axes[1].plot(tr["time"], tr["accel"], color=colour, lw=1.2)
    for lim, style in ((p.comfort_accel, ":"), (p.safety_accel, "--")):
        axes[1].axhline(-lim, color="k", ls=style, lw=0.8)
        axes[1].axhline(lim, color="k", ls=style, lw=0.8)
    axes[0].set_ylabel("speed (m/s)")
    axes[1].set_ylabel("acceleration (m/s²)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=110,
                       title=f"suite {suite}: first test episode (dotted ±a_c, dashed ±a_max)")


def draw_falls_by_cause(rows: list[dict[str, Any]], path: Path) -> Path:
    """Passenger falls and recovery steps per episode, per controller (mean over its suites),
    stacked by cause (:mod:`lexbus.bus_env.fall_cause`)."""
    controllers = _ordered(r["controller"] for r in rows)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharex=True)
    x = np.arange(len(controllers))
    cmap = plt.get_cmap("tab10")
    for ax, key, label in ((axes[0], "falls_by_cause", "passenger falls / episode"),
                           (axes[1], "steps_by_cause", "recovery steps / episode")):
        bottom = np.zeros(len(controllers))
        for k, cause in enumerate(CAUSES):
            vals = np.array([np.mean([r.get(key, {}).get(cause, 0.0) for r in rows
                                      if r["controller"] == c]) for c in controllers])
            ax.bar(x, vals, 0.7, bottom=bottom, color=cmap(k % 10), label=cause)
            bottom += vals
        ax.set_xticks(x, controllers, rotation=35, ha="right", fontsize=7)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return save_figure(fig, path, dpi=110,
                       title="why passengers lose balance (means over the suites)")


def draw_all(result: Any, folder: Path) -> list[Path]:
    """Every figure of a :class:`lexbus.evaluation.benchmark.BenchmarkResult` into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [draw_metric_bars(result.rows, folder / "metrics.png"),
             draw_comfort_safety(result.rows, folder / "comfort-vs-safety.png"),
             draw_falls_by_cause(result.rows, folder / "falls-by-cause.png")]
    for suite in dict.fromkeys(r["suite"] for r in result.rows):
        p = draw_trajectories(result.trajectories, suite, folder / f"trajectories-{suite}.png")
        if p is not None:
            paths.append(p)
    return paths
