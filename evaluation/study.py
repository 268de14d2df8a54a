"""``lexbus study emergency``: which emergency braking keeps more passengers standing?

Sec. V of the paper compares, for Fig. 4's situation (a person 30 m ahead of the bus at
11.11 m/s), the strict lexicographic MPC LexP (10), which brakes longer and weaker, with the
weighted QP (11), which brakes shorter and stronger, and leaves open which one passengers would
prefer: "controlled experiments with real passengers would be necessary". This study answers
the question *within the passenger model* of :mod:`lexbus.bus_env.passengers` (linear inverted
pendulum, capture point, leaning, recovery steps, falls): it is the model's answer, not an
experiment's.

Braking profiles, all stopping at or before a static obstacle ``d`` metres ahead of a bus at
``v0`` with a = 0 (open loop, as the paper's Figs. 4 and 6):

``lexp10``
    the plan of ``LexMPC("strict")``, eq. (10);
``qp11``
    the plan of ``WeightedMPC()``, eq. (11);
``constant``
    a constant deceleration v0² / (2 d) from t = 0 (an instantaneous onset);
``ramp``
    a jerk-limited ramp (``ramp_jerk``, m/s³) to the constant deceleration that stops exactly
    at d.

Each profile's acceleration is piecewise linear. When the bus reaches v = 0 it stands still,
so the acceleration drops to 0 at that instant (the stop jolt). The passengers (``count`` per
population, drawn from :class:`~lexbus.bus_env.passengers.PassengerConfig`) first stand for
``settle`` seconds in the cruising bus; then the braking profile plays, followed by ``after``
seconds at rest. Every profile meets the same populations (common random numbers), so the
differences between profiles are paired. Reported: falls and recovery steps per population,
mean with a 95 % confidence half-width (Student t over the populations), and the paired
difference LexP (10) - QP (11).

The sensitivity analysis repeats Fig. 4's case with one population parameter moved at a time:
the share of passengers holding a handle, the reaction delay of leaning, the foot size.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lexbus.argtypes import finite_float, positive_float, positive_int, seed, writable_dir
from lexbus.bus_env.checks import NONNEGATIVE, POSITIVE, Checked, spec_field
from lexbus.bus_env.params import BusParams
from lexbus.bus_env.passengers import PassengerConfig, PassengerPopulation
from lexbus.evaluation.plotting import save_figure

#: Segments of a braking profile: (duration s, accel at its start m/s², jerk m/s³).
Segments = list[tuple[float, float, float]]

PROFILES: tuple[str, ...] = ("lexp10", "qp11", "constant", "ramp")

#: Student t 97.5 % quantiles for 1..30 degrees of freedom (then the normal 1.96).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


@dataclass(frozen=True)
class StudySettings(Checked):
    """What the study simulates (SI units).

    Attributes:
        speed: initial speed v0 (m/s); Fig. 4: 11.11.
        distances: obstacle distances d (m) of the main sweep; Fig. 4 is 30 m.
        populations: sampled passenger populations per case.
        count: standing passengers per population.
        settle: seconds of cruising before the braking starts (s).
        after: seconds at rest after the stop (s).
        ramp_jerk: jerk of the ``ramp`` profile's onset (m/s³, > 0).
        seed: seed of the populations.
        sensitivity_distance: obstacle distance (m) of the sensitivity analysis.
    """

    speed: float = spec_field(11.11, POSITIVE)
    distances: tuple[float, ...] = (20.0, 25.0, 30.0, 35.0, 40.0, 50.0, 60.0)
    populations: int = 30
    count: int = 20
    settle: float = spec_field(2.0, NONNEGATIVE)
    after: float = spec_field(3.0, NONNEGATIVE)
    ramp_jerk: float = spec_field(2.0, POSITIVE)
    seed: int = 0
    sensitivity_distance: float = spec_field(30.0, POSITIVE)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.distances or any(not (math.isfinite(d) and d > 0) for d in self.distances):
            raise ValueError(f"StudySettings.distances must be positive, got {self.distances}")
        if self.populations < 2 or self.count < 1:
            raise ValueError("StudySettings needs populations >= 2 and count >= 1")


#: Sensitivity cases: (parameter label, value label, PassengerConfig changes).
SENSITIVITY: tuple[tuple[str, str, dict[str, object]], ...] = (
    ("handle share", "0", {"handle_share": 0.0}),
    ("handle share", "0.5 (default)", {}),
    ("handle share", "1", {"handle_share": 1.0}),
    ("reaction delay", "0.05-0.10 s", {"reaction_delay_range": (0.05, 0.10)}),
    ("reaction delay", "0.10-0.20 s (default)", {}),
    ("reaction delay", "0.20-0.30 s", {"reaction_delay_range": (0.20, 0.30)}),
    ("foot size", "s 0.09-0.11 m", {"foot_half_length_range": (0.09, 0.11)}),
    ("foot size", "s 0.11-0.13 m (default)", {}),
    ("foot size", "s 0.13-0.15 m", {"foot_half_length_range": (0.13, 0.15)}),
)


# ---------------------------------------------------------------------------- profiles
def plan_segments(times: np.ndarray, accel: np.ndarray, v0: float) -> Segments:
    """Segments of a piecewise-linear acceleration through (times, accel), cut where the speed
    reaches 0 (the bus stands still from then on: the acceleration drops to 0 there)."""
    segs: Segments = []
    v = v0
    for k in range(len(times) - 1):
        dur = float(times[k + 1] - times[k])
        a0 = float(accel[k])
        jerk = (float(accel[k + 1]) - a0) / dur
        stop = _first_stop(v, a0, jerk, dur)
        if stop is not None:
            if stop > 0:
                segs.append((stop, a0, jerk))
            return segs
        segs.append((dur, a0, jerk))
        v += a0 * dur + 0.5 * jerk * dur * dur
    return segs


def _first_stop(v: float, a: float, j: float, dur: float, tol: float = 1e-6) -> float | None:
    """First tau in [0, dur] with v + a tau + j tau²/2 <= tol m/s (None: it keeps moving).

    A plan that comes to rest at a grid point touches v = 0 tangentially (a double root), which
    round-off can turn into no real root: the vertex of the parabola and the interval's end are
    candidates too."""
    if v <= tol:
        return 0.0
    candidates: list[float] = []
    if abs(j) > 1e-12:
        disc = a * a - 2.0 * j * v
        if disc >= 0.0:
            r = math.sqrt(disc)
            candidates += [(-a - r) / j, (-a + r) / j]
        vertex = -a / j
        if j > 0 and 0.0 <= vertex <= dur and v + a * vertex + 0.5 * j * vertex**2 <= tol:
            candidates.append(vertex)
    elif a < 0:
        candidates.append(-v / a)
    if v + a * dur + 0.5 * j * dur * dur <= tol:
        candidates.append(dur)
    valid = [t for t in candidates if -1e-12 <= t <= dur + 1e-12]
    return max(min(valid), 0.0) if valid else None


def constant_segments(v0: float, distance: float) -> Segments:
    """Constant deceleration v0²/(2 d) from t = 0 until the stop at d."""
    decel = v0 * v0 / (2.0 * distance)
    return [(v0 / decel, -decel, 0.0)]


def ramp_segments(v0: float, distance: float, jerk: float) -> Segments:
    """A ramp at ``jerk`` to the deceleration D that then stops the bus exactly at d.

    With the ramp time r = D / J the distance is v0 r - J r³/6 plus (v0 - D r/2)² / (2 D) at D;
    it decreases in D, so D is found by bisection. Raises ValueError when even an instantaneous
    onset cannot stop within d at the ramp's largest reachable deceleration.
    """
    def stop_distance(decel: float) -> float:
        r = decel / jerk
        v1 = v0 - 0.5 * decel * r
        if v1 <= 0:  # stops during the ramp
            r_stop = math.sqrt(2.0 * v0 / jerk)
            return v0 * r_stop - jerk * r_stop**3 / 6.0
        return v0 * r - jerk * r**3 / 6.0 + v1 * v1 / (2.0 * decel)

    lo, hi = 1e-6, 50.0
    if stop_distance(hi) > distance:
        raise ValueError(f"a ramp at {jerk} m/s^3 cannot stop within {distance} m from {v0} m/s")
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stop_distance(mid) > distance else (lo, mid)
    decel = hi
    r = decel / jerk
    v1 = v0 - 0.5 * decel * r
    if v1 <= 0:
        return [(math.sqrt(2.0 * v0 / jerk), 0.0, -jerk)]
    return [(r, 0.0, -jerk), (v1 / decel, -decel, 0.0)]


def profile_segments(name: str, v0: float, distance: float, settings: StudySettings,
                     params: BusParams, planners: dict[str, Callable]) -> Segments:
    """The braking segments of profile ``name`` (one of :data:`PROFILES`)."""
    if name in ("lexp10", "qp11"):
        plan = planners[name](speed=v0, accel=0.0, desired_speed=v0, obstacle=distance)
        return plan_segments(plan.times, plan.accel, v0)
    if name == "constant":
        return constant_segments(v0, distance)
    if name == "ramp":
        return ramp_segments(v0, distance, settings.ramp_jerk)
    raise ValueError(f"unknown profile {name!r}; choose from {', '.join(PROFILES)}")


def default_planners(params: BusParams) -> dict[str, Callable]:
    """``plan`` of LexP (10) and QP (11) for the paper's bus."""
    from lexbus.controllers.mpc import LexMPC
    from lexbus.controllers.weighted import WeightedMPC

    return {"lexp10": LexMPC("strict", params=params).plan,
            "qp11": WeightedMPC(params=params).plan}


# ---------------------------------------------------------------------------- simulation
def passenger_outcome(segments: Segments, population: PassengerPopulation,
                      settings: StudySettings, dt: float = 0.1) -> tuple[int, int]:
    """(recovery steps, falls) of ``population`` (already reset) through cruise, ``segments``
    and rest, fed in env-like steps of at most ``dt`` seconds."""
    steps = falls = 0
    timeline = [(settings.settle, 0.0, 0.0), *segments, (settings.after, 0.0, 0.0)]
    for dur, a0, jerk in timeline:
        t = 0.0
        while dur - t > 1e-12:
            take = min(dt, dur - t)
            report = population.step([(take, a0 + jerk * t, jerk)])
            steps += report.new_steps
            falls += report.new_falls
            t += take
    return steps, falls


def populations(config: PassengerConfig, params: BusParams, n: int, seed: int
                ) -> list[PassengerPopulation]:
    """``n`` sampled populations (reset from seeds ``seed``, ``seed + 1``, ...)."""
    out = []
    for k in range(n):
        pop = PassengerPopulation(config, params)
        pop.reset(np.random.default_rng(seed + k))
        out.append(pop)
    return out


def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and 95 % confidence half-width (Student t) of ``values``."""
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return float(x.mean()) if x.size else math.nan, math.nan
    t = _T975[x.size - 2] if x.size - 1 <= len(_T975) else 1.96
    return float(x.mean()), float(t * x.std(ddof=1) / math.sqrt(x.size))


@dataclass
class Case:
    """Outcomes of every profile on one situation, per population."""

    label: str
    distance: float
    steps: dict[str, list[int]] = field(default_factory=dict)
    falls: dict[str, list[int]] = field(default_factory=dict)
    peak_decel: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, object]:
        row: dict[str, object] = {"case": self.label, "distance": self.distance}
        for name in self.falls:
            row[name] = {"falls": mean_ci(self.falls[name]), "steps": mean_ci(self.steps[name]),
                         "peak_decel": self.peak_decel[name]}
        if "lexp10" in self.falls and "qp11" in self.falls:
            diff = np.subtract(self.falls["lexp10"], self.falls["qp11"])
            row["falls_lexp10_minus_qp11"] = mean_ci(diff)
        return row


def run_case(label: str, distance: float, config: PassengerConfig, settings: StudySettings,
             params: BusParams, planners: dict[str, Callable],
             profiles: Sequence[str] = PROFILES) -> Case:
    case = Case(label, distance)
    for name in profiles:
        try:
            segs = profile_segments(name, settings.speed, distance, settings, params, planners)
        except ValueError:
            continue  # e.g. a ramp that cannot stop in time: not a candidate here
        case.peak_decel[name] = max(max(-a0, -(a0 + j * d)) for d, a0, j in segs)
        case.steps[name], case.falls[name] = [], []
        for pop in populations(config, params, settings.populations, settings.seed):
            s, f = passenger_outcome(segs, pop, settings)
            case.steps[name].append(s)
            case.falls[name].append(f)
    return case


def run_study(settings: StudySettings, params: BusParams | None = None,
              planners: dict[str, Callable] | None = None, progress: bool = False
              ) -> dict[str, list[Case]]:
    """The distance sweep and the sensitivity analysis."""
    from tqdm import tqdm

    params = params or BusParams()
    planners = planners or default_planners(params)
    base = dataclasses.replace(PassengerConfig(), count=settings.count)
    jobs = [("sweep", f"d = {d:g} m", d, base) for d in settings.distances]
    jobs += [("sensitivity", f"{what}: {value}", settings.sensitivity_distance,
              dataclasses.replace(base, **changes)) for what, value, changes in SENSITIVITY]
    out: dict[str, list[Case]] = {"sweep": [], "sensitivity": []}
    for part, label, d, config in tqdm(jobs, desc="study", disable=not progress,
                                       file=sys.stderr):
        out[part].append(run_case(label, d, config, settings, params, planners))
    return out


# ---------------------------------------------------------------------------- output
def markdown(cases: Sequence[Case], what: str = "falls") -> str:
    """A table: one row per case, ``what`` (falls or steps) per profile as mean ± 95 % CI."""
    head = ["case"] + [p for p in PROFILES] + (["lexp10 - qp11 (falls)"] if what == "falls"
                                               else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        cells = [c.label]
        for p in PROFILES:
            vals = getattr(c, what).get(p)
            cells.append("–" if vals is None else "{:.2f} ± {:.2f}".format(*mean_ci(vals)))
        if what == "falls":
            if "lexp10" in c.falls and "qp11" in c.falls:
                m, h = mean_ci(np.subtract(c.falls["lexp10"], c.falls["qp11"]))
                cells.append(f"{m:+.2f} ± {h:.2f}")
            else:
                cells.append("–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def draw(result: dict[str, list[Case]], path: Path) -> Path:
    """Falls and steps against the obstacle distance (95 % bands) and the sensitivity bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    sweep = result["sweep"]
    for p in PROFILES:
        pts = [(c.distance, *mean_ci(c.falls[p]), *mean_ci(c.steps[p])) for c in sweep
               if p in c.falls]
        if not pts:
            continue
        d, fm, fh, sm, sh = (np.array(v) for v in zip(*pts, strict=True))
        for ax, m, h in ((axes[0], fm, fh), (axes[1], sm, sh)):
            ax.plot(d, m, marker="o", ms=3, label=p)
            ax.fill_between(d, np.maximum(m - h, 0), m + h, alpha=0.2)
    for ax, label in ((axes[0], "falls per population"), (axes[1], "recovery steps")):
        ax.set_xlabel("obstacle distance (m)")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    sens = result["sensitivity"]
    x = np.arange(len(sens))
    width = 0.8 / len(PROFILES)
    for i, p in enumerate(PROFILES):
        stats = [mean_ci(c.falls[p]) if p in c.falls else (math.nan, 0.0) for c in sens]
        m = np.array([s[0] for s in stats])
        h = np.nan_to_num(np.array([s[1] for s in stats]))
        axes[2].bar(x + (i - 1.5) * width, m, width, label=p,
                    yerr=np.vstack([np.minimum(h, np.nan_to_num(m)), h]), capsize=1.5)
    axes[2].set_xticks(x, [c.label for c in sens], rotation=35, ha="right", fontsize=7)
    axes[2].set_ylabel(f"falls at d = {sens[0].distance:g} m" if sens else "falls")
    axes[2].set_ylim(bottom=0)
    axes[2].grid(axis="y", alpha=0.3)
    return save_figure(fig, path, dpi=110, title="Emergency braking from 11.11 m/s: the "
                       "passenger model's answer (not an experiment's)")


def to_json(result: dict[str, list[Case]], settings: StudySettings) -> dict[str, object]:
    return {"settings": dataclasses.asdict(settings),
            **{part: [c.summary() for c in cases] for part, cases in result.items()}}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lexbus study",
        description="Which emergency braking keeps more passengers standing (the passenger "
                    "model's answer to the paper's Sec. V question).")
    parser.add_argument("which", choices=["emergency"], help="the study to run")
    parser.add_argument("--populations", type=positive_int, default=StudySettings.populations,
                        help="sampled populations per case (default %(default)s)")
    parser.add_argument("--count", type=positive_int, default=StudySettings.count,
                        help="standing passengers per population (default %(default)s)")
    parser.add_argument("--distances", default=None,
                        help="comma-separated obstacle distances in m (default "
                             + ",".join(f"{d:g}" for d in StudySettings.distances) + ")")
    parser.add_argument("--speed", type=finite_float(0.0, 30.0, low_open=True),
                        default=StudySettings.speed, help="initial speed v0 (m/s)")
    parser.add_argument("--ramp-jerk", type=positive_float, default=StudySettings.ramp_jerk,
                        help="jerk of the 'ramp' profile (m/s^3)")
    parser.add_argument("--seed", type=seed, default=0)
    parser.add_argument("--out", type=writable_dir, default=Path("results/study"),
                        help="folder for study.json, study.md and study.png")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    distances = StudySettings.distances
    if args.distances is not None:
        parse = finite_float(0.0, 1000.0, low_open=True)
        try:
            distances = tuple(parse(s) for s in args.distances.split(",") if s.strip())
        except argparse.ArgumentTypeError as err:
            parser.error(f"argument --distances: {err}")
    if args.populations < 2:
        parser.error("argument --populations: at least 2 for a confidence interval")
    settings = StudySettings(speed=args.speed, distances=distances, populations=args.populations,
                             count=args.count, ramp_jerk=args.ramp_jerk, seed=args.seed,
                             sensitivity_distance=30.0)
    result = run_study(settings, progress=not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "study.json").write_text(json.dumps(to_json(result, settings), indent=1) + "\n")
    text = ("Falls per population (mean ± 95 % CI), obstacle distance sweep:\n\n"
            + markdown(result["sweep"]) + "\n\nRecovery steps:\n\n"
            + markdown(result["sweep"], "steps")
            + f"\n\nSensitivity at d = {settings.sensitivity_distance:g} m (falls):\n\n"
            + markdown(result["sensitivity"]) + "\n")
    (args.out / "study.md").write_text(text)
    draw(result, args.out / "study.png")
    print(text)
    print(f"{settings.populations} populations of {settings.count} standing passengers per case;"
          f" the passenger model's answer, not an experiment's. Written to {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
