"""``lexbus bench``: controllers x suites x episodes -> Markdown table, CSV, JSON and plots.

    lexbus bench --quick                                   # the README's main job
    lexbus bench                                           # every row, every suite, 100 episodes
    lexbus bench --suite paper,red-light --controllers lexmpc-strict,idm --episodes 20
    lexbus bench --backend ray --address auto              # the same on a Ray cluster
    lexbus bench --list                                    # controller and suite names

Episodes are independent and run in parallel: in local processes by default (``--workers``),
or as Ray tasks (``--backend ray``). Work is cut into chunks of ``--chunk`` consecutive
episodes of one (controller, suite); a chunk builds its env and controller once and resets both
per episode, with the episode's seed. Chunks depend only on the command line, never on the
number of workers or the backend, so every backend returns the same numbers for the same seeds.

Output (``--out DIR``, default ``results/bench-<time>``): ``results.json`` (a list of rows, one
per (controller, suite), with the keys of docs/design.md, "Benchmark output", and more, see
:func:`lexbus.evaluation.metrics.aggregate`), ``results.csv``, ``episodes.csv`` (one line per
episode), ``table.md``, ``summary.md`` (per controller, means over the suites),
``timing.csv`` (worker seconds and steps per controller and suite: where the time goes),
``command.txt`` and the figures of :mod:`lexbus.evaluation.bench_plots`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from lexbus.argtypes import (
    existing_file,
    positive_int,
    user_errors,
    writable_dir,
    writable_file,
)
from lexbus.evaluation.metrics import EpisodeMetrics, EpisodeRecorder, aggregate
from lexbus.evaluation.registry import (
    CONTROLLERS,
    ControllerUnavailable,
    controller_names,
    get_controller,
)
from lexbus.evaluation.suites import Episode, Suite, load_suites

#: ``--quick``: these suites with this many test episodes each, every quick controller.
QUICK_SUITES: tuple[str, ...] = ("paper", "sudden-obstacle", "lead-vehicle", "red-light",
                                 "pedestrians")
QUICK_EPISODES = 6
DEFAULT_EPISODES = 100
DEFAULT_CHUNK = 10

#: Columns of the printed table: (row key, header, format).
TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("collision_rate", "coll.", "{:.2f}"),
    ("avoidable_collision_rate", "avoid.", "{:.2f}"),
    ("impact_speed_mean", "v_imp m/s", "{:.1f}"),
    ("comfort_excess_time", "t>a_c s", "{:.2f}"),
    ("safety_excess_time", "t>a_max s", "{:.2f}"),
    ("passenger_steps", "steps", "{:.1f}"),
    ("passenger_falls", "falls", "{:.2f}"),
    ("jerk_rms", "jerk rms", "{:.2f}"),
    ("stop_jolt", "jolt m/s²", "{:.2f}"),
    ("speed_ratio", "v/v_des", "{:.3f}"),
    ("travel_time", "time s", "{:.1f}"),
    ("stop_error", "stop err m", "{:.2f}"),
    ("red_light_violations", "red run", "{:.2f}"),
    ("region_v_time", "region V s", "{:.2f}"),
    ("shield_interventions", "shield", "{:.1f}"),
    ("decision_ms_median", "ms med", "{:.3f}"),
    ("decision_ms_p99", "ms p99", "{:.2f}"),
)

#: What each column of the tables means (printed below them, :func:`column_legend`).
COLUMN_MEANINGS: dict[str, str] = {
    "n": "episodes",
    "suites": "suites averaged",
    "coll.": "collisions per episode",
    "avoid.": "collisions the strict LexMPC could have avoided from when the obstacle appeared",
    "v_imp m/s": "mean impact speed of the collisions",
    "t>a_c s": "seconds per episode with |a| above the comfort limit a_c = 1.23 m/s²",
    "t>a_max s": "seconds per episode with |a| above the passenger-safety limit a_max = 3.7 m/s²",
    "steps": "recovery steps of the simulated standing passengers per episode",
    "falls": "passenger falls per episode",
    "jerk rms": "RMS jerk (m/s³)",
    "jolt m/s²": "largest |a| just before the bus came to rest (the stop jolt, Sec. VI)",
    "v/v_des": "mean speed over the desired speed",
    "time s": "episode duration",
    "stop err m": "distance to the stop line when the bus first rests near one it must stop at",
    "red run": "red lights crossed per episode",
    "region V s": "seconds per episode with a pedestrian in region V of Fig. 8 (Sec. VII)",
    "shield": "steps per episode where the shield changed the action",
    "ms med": "median decision time (policy plus shield), ms",
    "ms p99": "99th percentile decision time, ms",
}


def column_legend(headers: Sequence[str]) -> str:
    """A Markdown legend of the table headers (``header: meaning`` items)."""
    return "\n".join(f"- `{h}`: {COLUMN_MEANINGS[h]}" for h in headers if h in COLUMN_MEANINGS)


@dataclass(frozen=True)
class Chunk:
    """Consecutive episodes of one (controller, suite), run by one worker."""

    controller: str
    suite: Suite
    episodes: tuple[Episode, ...]
    trajectory_episodes: tuple[int, ...] = (0,)


@dataclass
class ChunkResult:
    """Metrics of a chunk's episodes, recorded trajectories, or why the controller is missing."""

    controller: str
    suite: str
    metrics: list[EpisodeMetrics] = field(default_factory=list)
    trajectories: dict[int, dict[str, list[float]]] = field(default_factory=dict)
    unavailable: str | None = None
    seconds: float = 0.0


def _reset_policy(policy: Any, seed: int) -> None:
    reset = getattr(policy, "reset", None)
    if reset is None:
        return
    try:
        reset(seed=seed)
    except TypeError:
        reset()


def run_chunk(chunk: Chunk) -> ChunkResult:
    """Run a chunk's episodes (in this process) and return their metrics."""
    t_start = time.perf_counter()
    suite = chunk.suite
    out = ChunkResult(chunk.controller, suite.name)
    spec = get_controller(chunk.controller)
    env = suite.make_env(spec.env_config)
    try:
        env, policy = spec.build(env)
    except ControllerUnavailable as err:
        env.close()
        out.unavailable = str(err)
        return out
    base = env.unwrapped
    recorder = EpisodeRecorder(base.observation_fields, base.params, float(base.config["dt"]),
                               env=base)
    for ep in chunk.episodes:
        obs, info = env.reset(seed=ep.seed, options=suite.reset_options(ep))
        _reset_policy(policy, ep.seed)
        recorder.start(obs, info, chunk.controller, suite.name, ep.seed,
                       ep.scenario or str(info.get("scenario", ""))[:60])
        traj: dict[str, list[float]] | None = None
        if ep.index in chunk.trajectory_episodes:
            traj = {k: [float(info.get(k, 0.0))] for k in ("time", "position", "speed", "accel")}
            traj["jerk"] = [0.0]
        done = False
        while not done:
            t0 = time.perf_counter()
            action, _ = policy.predict(obs, deterministic=True)
            decision = time.perf_counter() - t0
            obs, _, terminated, truncated, info = env.step(action)
            recorder.step(obs, info, decision + float(info.get("shield_time", 0.0)))
            if traj is not None:
                for k in traj:
                    traj[k].append(float(info.get(k, 0.0)))
            done = terminated or truncated
        out.metrics.append(recorder.finish())
        if traj is not None:
            out.trajectories[ep.index] = traj
    env.close()
    out.seconds = time.perf_counter() - t_start
    return out


def make_chunks(controllers: Sequence[str], suites: Sequence[Suite], episodes: int,
                chunk_size: int = DEFAULT_CHUNK, split: str = "test") -> list[Chunk]:
    """The work of a benchmark, cut into chunks (independent of workers and backend)."""
    if episodes <= 0:
        raise ValueError(f"episodes must be > 0, got {episodes}")
    if chunk_size <= 0:
        raise ValueError(f"chunk size must be > 0, got {chunk_size}")
    chunks = []
    for suite in suites:
        eps = suite.episodes(episodes, split)
        for name in controllers:
            for i in range(0, episodes, chunk_size):
                chunks.append(Chunk(name, suite, tuple(eps[i:i + chunk_size])))
    return chunks


#: Environment of the worker processes: one BLAS / OpenMP thread each (the workers already use
#: every core; two OpenBLAS threads per worker made a 1024x31 matrix product 40x slower on the
#: loaded 2-core machine), and no display.
WORKER_ENVIRONMENT = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                      "OPENBLAS_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy"}


@contextmanager
def _worker_environment() -> Iterator[None]:
    """Set :data:`WORKER_ENVIRONMENT` (unless the user set a variable) while workers spawn:
    they read it when they start, before numpy or torch is imported."""
    added = {k: v for k, v in WORKER_ENVIRONMENT.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _run_local(chunks: Sequence[Chunk], workers: int, progress: bool
               ) -> Iterable[ChunkResult]:
    total = sum(len(c.episodes) for c in chunks)
    # Until the first chunk is done the bar says why it waits (workers import the project and
    # build their env and controllers first).
    bar = tqdm(total=total, unit="ep", desc="bench (starting workers)", disable=not progress,
               file=sys.stderr)

    def advance(n: int) -> None:
        if bar.n == 0:
            bar.set_description("bench", refresh=False)
        bar.update(n)

    try:
        if workers <= 1:
            for c in chunks:
                res = run_chunk(c)
                advance(len(c.episodes))
                yield res
            return
        with _worker_environment(), ProcessPoolExecutor(
                max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_chunk, c): c for c in chunks}
            for fut in as_completed(futures):
                advance(len(futures[fut].episodes))
                yield fut.result()
    finally:
        bar.close()


def _run_ray(chunks: Sequence[Chunk], workers: int, address: str | None, progress: bool
             ) -> Iterable[ChunkResult]:
    try:
        import ray
    except ImportError as err:
        raise SystemExit("--backend ray needs Ray: pip install 'lexbus[ray]'") from err
    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "configure_logging": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            kwargs["runtime_env"] = {"env_vars": dict(WORKER_ENVIRONMENT)}
            ray.init(num_cpus=workers, **kwargs)
    remote = ray.remote(num_cpus=1)(run_chunk)
    total = sum(len(c.episodes) for c in chunks)
    bar = tqdm(total=total, unit="ep", desc="bench (ray)", disable=not progress,
               file=sys.stderr)
    try:
        pending = {remote.remote(c): c for c in chunks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                bar.update(len(pending.pop(ref).episodes))
                yield ray.get(ref)
    finally:
        bar.close()
        if started:
            ray.shutdown()


@dataclass
class BenchmarkResult:
    """Rows (one per controller and suite), per-episode metrics, trajectories, skips."""

    rows: list[dict[str, Any]]
    episodes: list[EpisodeMetrics]
    trajectories: dict[tuple[str, str], dict[int, dict[str, list[float]]]]
    unavailable: dict[str, str]
    seconds: float
    worker_seconds: dict[str, float]
    #: worker time (s) and steps per (controller, suite): where a benchmark's time goes
    suite_seconds: dict[tuple[str, str], float] = field(default_factory=dict)
    suite_steps: dict[tuple[str, str], int] = field(default_factory=dict)


def run_benchmark(controllers: Sequence[str], suites: Sequence[Suite], episodes: int, *,
                  workers: int = 1, backend: str = "local", address: str | None = None,
                  chunk_size: int = DEFAULT_CHUNK, split: str = "test",
                  progress: bool = False) -> BenchmarkResult:
    """Run the benchmark and aggregate it (rows in the order of ``controllers``, ``suites``)."""
    for name in controllers:
        get_controller(name)
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    t0 = time.perf_counter()
    chunks = make_chunks(controllers, suites, episodes, chunk_size, split)
    stream = (_run_local(chunks, workers, progress) if backend == "local"
              else _run_ray(chunks, workers, address, progress))
    by_key: dict[tuple[str, str], list[EpisodeMetrics]] = {}
    trajectories: dict[tuple[str, str], dict[int, dict[str, list[float]]]] = {}
    unavailable: dict[str, str] = {}
    worker_seconds: dict[str, float] = {}
    suite_seconds: dict[tuple[str, str], float] = {}
    suite_steps: dict[tuple[str, str], int] = {}
    for res in stream:
        key = (res.controller, res.suite)
        worker_seconds[res.controller] = worker_seconds.get(res.controller, 0.0) + res.seconds
        suite_seconds[key] = suite_seconds.get(key, 0.0) + res.seconds
        suite_steps[key] = suite_steps.get(key, 0) + sum(m.steps for m in res.metrics)
        if res.unavailable is not None:
            unavailable[res.controller] = res.unavailable
            continue
        by_key.setdefault((res.controller, res.suite), []).extend(res.metrics)
        trajectories.setdefault((res.controller, res.suite), {}).update(res.trajectories)
    rows, all_eps = [], []
    for name in controllers:
        for suite in suites:
            eps = sorted(by_key.get((name, suite.name), []), key=lambda e: e.seed)
            if eps:
                rows.append(aggregate(eps))
                all_eps.extend(eps)
    return BenchmarkResult(rows, all_eps, trajectories, unavailable,
                           time.perf_counter() - t0, worker_seconds, suite_seconds, suite_steps)


# ---------------------------------------------------------------------------- output
def _fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return spec.format(value)


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table (per-episode means; ms over all decisions)."""
    head = ["controller", "suite", "n"] + [h for _, h, _ in TABLE_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["controller"], r["suite"], str(r["episodes"])]
        cells += [_fmt(r.get(k), f) for k, _, f in TABLE_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_headers(summary: bool = False) -> list[str]:
    """The headers of :func:`summary_table` (``summary``) or :func:`markdown_table`."""
    if summary:
        spec = {k: h for k, h, _ in TABLE_COLUMNS}
        return ["suites"] + [spec[k] for k in SUMMARY_COLUMNS]
    return ["n"] + [h for _, h, _ in TABLE_COLUMNS]


#: Columns of :func:`summary_table` (means over the suites of each controller's rows).
SUMMARY_COLUMNS: tuple[str, ...] = (
    "collision_rate", "avoidable_collision_rate", "comfort_excess_time", "safety_excess_time",
    "passenger_steps", "passenger_falls", "jerk_rms", "speed_ratio", "stop_error",
    "red_light_violations", "shield_interventions", "decision_ms_median", "decision_ms_p99")


def summary_table(rows: Sequence[dict[str, Any]]) -> str:
    """One line per controller: each column the mean over its suites (unweighted; a suite
    where a metric is undefined, e.g. no stop, is left out of that column's mean)."""
    spec = {k: (h, f) for k, h, f in TABLE_COLUMNS}
    head = ["controller", "suites"] + [spec[k][0] for k in SUMMARY_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in dict.fromkeys(r["controller"] for r in rows):
        mine = [r for r in rows if r["controller"] == name]
        cells = [name, str(len(mine))]
        for k in SUMMARY_COLUMNS:
            vals = [float(r[k]) for r in mine
                    if r.get(k) is not None and math.isfinite(float(r[k]))]
            cells.append(_fmt(float(np.mean(vals)) if vals else None, spec[k][1]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (np.floating, np.integer)):
        return _json_safe(value.item())
    return value


def _flatten(row: dict[str, Any]) -> dict[str, Any]:
    """A row with its dict values (``falls_by_cause``, ...) as ``key.subkey`` columns."""
    out: dict[str, Any] = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update({f"{k}.{sub}": x for sub, x in v.items()})
        else:
            out[k] = v
    return out


def _write_dicts(path: Path, rows: list[dict[str, Any]]) -> Path:
    """``rows`` as a CSV file with a header (the first row's keys); returns ``path``."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def write_results(result: BenchmarkResult, out: Path, command: str,
                  json_path: Path | None = None, plots: bool = True) -> list[Path]:
    """Write JSON, CSVs, the Markdown table, the command line and the figures under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    rows = [{k: _json_safe(v) for k, v in r.items()} for r in result.rows]
    written = []
    paths = [out / "results.json"] + ([json_path] if json_path is not None else [])
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(rows, indent=1) + "\n")
        written.append(p)
    if rows:
        written.append(_write_dicts(out / "results.csv", [_flatten(r) for r in rows]))
    if result.episodes:
        written.append(_write_dicts(out / "episodes.csv",
                                    [e.as_dict() for e in result.episodes]))
    if result.suite_seconds:
        with open(out / "timing.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["controller", "suite", "worker_seconds", "steps", "us_per_step"])
            for (name, suite), sec in sorted(result.suite_seconds.items(), key=lambda kv: -kv[1]):
                steps = result.suite_steps.get((name, suite), 0)
                w.writerow([name, suite, f"{sec:.3f}", steps,
                            f"{1e6 * sec / steps:.1f}" if steps else ""])
        written.append(out / "timing.csv")
    (out / "table.md").write_text(markdown_table(result.rows) + "\n\n"
                                  + column_legend(table_headers()) + "\n")
    (out / "summary.md").write_text(summary_table(result.rows) + "\n\n"
                                    + column_legend(table_headers(summary=True)) + "\n")
    (out / "command.txt").write_text(command + "\n")
    written += [out / "table.md", out / "summary.md", out / "command.txt"]
    if plots and result.rows:
        from lexbus.evaluation.bench_plots import draw_all

        written += draw_all(result, out / "figures")
    return written


# ---------------------------------------------------------------------------- CLI
def _split_list(text: str | None) -> list[str] | None:
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lexbus bench",
        description="Benchmark every controller on the scenario suites: a Markdown table, "
                    "CSV/JSON results and figures.")
    parser.add_argument("--quick", action="store_true",
                        help=f"a representative subset: suites {','.join(QUICK_SUITES)}, "
                             f"{QUICK_EPISODES} episodes each (at most ~3 min on 2 cores)")
    parser.add_argument("--suite", help="comma-separated suite names (default: all available)")
    parser.add_argument("--suite-file", type=existing_file,
                        help="YAML file with more suites (same shape as evaluation/suites.yaml)")
    parser.add_argument("--controllers", help="comma-separated controller names "
                                              "(default: all available)")
    parser.add_argument("--episodes", type=positive_int,
                        help=f"test episodes per suite (default {DEFAULT_EPISODES}, quick "
                             f"{QUICK_EPISODES})")
    parser.add_argument("--split", default="test", choices=("train", "validation", "test"),
                        help="seed split to evaluate on (default test)")
    parser.add_argument("--json", type=writable_file, help="also write the JSON rows here")
    parser.add_argument("--out", type=writable_dir,
                        help="results folder (default results/bench-TIME)")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                        help="parallel worker processes (default: all cores)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--address", help="Ray cluster address (--backend ray; default: a "
                                          "local Ray instance with --workers CPUs)")
    parser.add_argument("--chunk", type=positive_int, default=DEFAULT_CHUNK,
                        help="episodes per task (default %(default)s)")
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--list", action="store_true", help="list controllers and suites")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    with user_errors(parser, (ValueError, OSError, yaml.YAMLError)):
        suites_all = load_suites(args.suite_file)
    if args.list:
        print("controllers:")
        for name, spec in CONTROLLERS.items():
            print(f"  {name:20s} {spec.description}")
        print("suites:")
        for name, s in suites_all.items():
            note = "" if s.available else f"  [needs {s.env_id}, not registered]"
            print(f"  {name:20s} {s.description}{note}")
        return 0
    names = _split_list(args.suite) or (list(QUICK_SUITES) if args.quick else list(suites_all))
    unknown = [n for n in names if n not in suites_all]
    if unknown:
        parser.error(f"unknown suite(s) {unknown}; valid: {', '.join(suites_all)}")
    suites = []
    for n in names:
        if suites_all[n].available:
            suites.append(suites_all[n])
        elif args.suite:
            parser.error(f"suite {n!r} needs {suites_all[n].env_id}, which is not registered")
        else:
            print(f"skipping suite {n!r}: {suites_all[n].env_id} is not registered",
                  file=sys.stderr)
    controllers = _split_list(args.controllers) or [
        n for n in controller_names() if CONTROLLERS[n].quick or not args.quick]
    for n in controllers:
        if n not in CONTROLLERS:
            parser.error(f"unknown controller {n!r}; valid: {', '.join(CONTROLLERS)}")
    episodes = args.episodes if args.episodes is not None else (
        QUICK_EPISODES if args.quick else DEFAULT_EPISODES)
    with user_errors(parser):
        for suite in suites:
            suite.check(episodes, args.split)
    print(f"lexbus bench: {len(controllers)} controllers x {len(suites)} suites x {episodes} "
          f"episodes, {args.workers} workers ({args.backend})", file=sys.stderr)
    result = run_benchmark(controllers, suites, episodes, workers=args.workers,
                           backend=args.backend, address=args.address, chunk_size=args.chunk,
                           split=args.split, progress=not args.no_progress)
    for name, why in result.unavailable.items():
        print(f"skipped {name}: {why}", file=sys.stderr)
    out = args.out or Path("results") / f"bench-{datetime.now():%Y%m%d-%H%M%S}"
    command = "lexbus bench " + " ".join(shlex.quote(a) for a in argv)
    write_results(result, out, command, args.json, plots=not args.no_plots)
    print(markdown_table(result.rows))
    print("\nPer controller, means over the suites:\n")
    print(summary_table(result.rows))
    print("\nColumns:\n" + column_legend(table_headers()))
    busiest = sorted(result.worker_seconds.items(), key=lambda kv: -kv[1])
    share = ", ".join(f"{k} {v:.0f} s" for k, v in busiest[:6])
    print(f"\n{len(result.episodes)} episodes in {result.seconds:.1f} s wall; worker time by "
          f"controller: {share}; results in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
