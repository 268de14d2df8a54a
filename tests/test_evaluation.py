"""Evaluation (issue 6): suites, per-episode metrics and the benchmark runner (local and Ray)."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.evaluation import benchmark
from lexbus.evaluation.metrics import (
    AvoidabilityJudge,
    EpisodeRecorder,
    Sighting,
    aggregate,
    mean_ci,
)
from lexbus.evaluation.registry import controller_names, get_controller
from lexbus.evaluation.suites import SPLITS, load_suites, parse_suites

DESIGN_KEYS = ("controller", "suite", "episodes", "collision_rate", "avoidable_collision_rate",
               "impact_speed_mean", "comfort_excess_time", "safety_excess_time",
               "passenger_steps", "passenger_falls", "jerk_rms", "speed_ratio", "travel_time",
               "stop_error", "region_v_time", "shield_interventions", "decision_ms_median",
               "decision_ms_p99")


# ------------------------------------------------------------------ suites
def test_builtin_suites_have_disjoint_splits_and_build_their_envs() -> None:
    suites = load_suites()
    for name in ("paper", "sudden-obstacle", "lead-vehicle", "red-light", "pedestrians",
                 "mixed", "traffic"):
        assert name in suites
    for suite in suites.values():
        seeds = {split: {suite.seed(i, split) for i in range(50)} for split in SPLITS}
        assert not seeds["train"] & seeds["validation"]
        assert not seeds["train"] & seeds["test"]
        assert not seeds["validation"] & seeds["test"]
        if suite.available:
            env = suite.make_env()
            ep = suite.episode(0)
            obs, _ = env.reset(seed=ep.seed, options=suite.reset_options(ep))
            assert env.observation_space.contains(obs)
    paper = suites["paper"]
    assert [paper.episode(i).scenario for i in range(7)] == list(paper.scenarios) + [
        paper.scenarios[0]]


def test_user_suites_from_yaml_and_their_errors(tmp_path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text("suites:\n  slow:\n    description: slow bus\n    config:\n"
                    "      desired_speed: 5.0\n")
    suites = load_suites(path)
    assert suites["slow"].config["desired_speed"] == 5.0
    assert suites["slow"].seed(3, "validation") == 1_000_003     # the default ranges
    assert suites["slow"].seed(3, "test") == 2_000_003
    with pytest.raises(ValueError, match="colour"):
        parse_suites({"suites": {"x": {"colour": "red"}}})
    with pytest.raises(ValueError, match="overlap"):
        parse_suites({"suites": {"x": {"seeds": {"train": [0, 10], "validation": [5, 10],
                                                 "test": [100, 10]}}}})
    with pytest.raises(ValueError, match="outside"):
        suites["slow"].seed(10**9, "test")


# ------------------------------------------------------------------ metrics
def _run(scenario: str, policy, config=None, avoidability: bool = True):
    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None, **(config or {})})
    base = env.unwrapped
    rec = EpisodeRecorder(base.observation_fields, base.params, base.config["dt"],
                          avoidability=avoidability)
    obs, info = env.reset(seed=0, options={"scenario": scenario})
    rec.start(obs, info, "test", "paper", 0, scenario)
    infos = []
    done = False
    while not done:
        action = policy(obs)
        obs, _, terminated, truncated, info = env.step(action)
        rec.step(obs, info, 1e-4)
        infos.append(info)
        done = terminated or truncated
    return rec.finish(), infos


def test_metrics_sum_the_info_stream() -> None:
    from lexbus.controllers.mpc import LexMPC

    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    mpc = LexMPC("at_all_cost", env=env)
    m, infos = _run("paper-fig4", lambda o: mpc.predict(o)[0])
    assert m.collision == 0.0 and m.avoidable_collision == 0.0
    assert m.comfort_excess_time == pytest.approx(sum(i["comfort_excess_time"] for i in infos))
    assert m.comfort_excess_time > 3.0                     # Fig. 4 brakes above a_c for ~4 s
    jerks = np.array([i["jerk"] for i in infos])
    assert m.jerk_rms == pytest.approx(float(np.sqrt(np.mean(jerks ** 2))))
    assert m.jerk_peak == pytest.approx(float(np.max(np.abs(jerks))))
    assert m.speed_ratio == pytest.approx(infos[-1]["position"] / infos[-1]["time"] / 11.11)
    assert m.travel_time == pytest.approx(infos[-1]["time"])
    assert m.decision_ms == [0.1] * len(infos)
    # it stops on the person at 30 m: that is a stop at an obstacle, not at a stop line
    assert math.isnan(m.stop_error)


def test_collisions_are_judged_against_the_strict_mpc_from_the_first_sighting() -> None:
    hold = np.zeros(1, dtype=np.float32)                  # keep the speed: hit what appears
    fig4, _ = _run("paper-fig4", lambda o: hold)          # person at 30 m: strict avoids it
    fig5, _ = _run("paper-fig5", lambda o: hold)          # object at 20 m: nobody can (Fig. 5)
    assert fig4.collision == 1.0 and fig4.avoidable_collision == 1.0
    assert fig5.collision == 1.0 and fig5.avoidable_collision == 0.0
    assert fig4.impact_speed == pytest.approx(11.11, abs=0.01)
    unjudged, _ = _run("paper-fig5", lambda o: hold, avoidability=False)
    assert math.isnan(unjudged.avoidable_collision)


def test_avoidability_respects_the_bus_jerk_limit() -> None:
    """A state recorded in the full benchmark (shielded SAC, sudden-obstacle seed 2000084): a
    person appears 18.36 m ahead at 11.11 m/s, a = -0.46 m/s^2, 0.2 s before a grid point.
    Reaching -3.7 m/s^2 by the grid point needs 16 m/s^3; the bus has 10, so the collision was
    not avoidable, and the judge of that env must say so (without the env's limits its
    planner calls it avoidable)."""
    env = gym.make("lexbus:BusDecel-v0")
    base = env.unwrapped
    seen = Sighting(23.8, 11.113898482304071, -0.46101519651710987, 11.11, 282.543,
                    {"obstacle": 18.361827850341797})
    verdicts = [AvoidabilityJudge(base.observation_fields, base.params, env=bound)
                .avoidable_from(seen) for bound in (base, None)]
    assert verdicts == [False, True]


@pytest.mark.parametrize("gap", [0.03, 0.0])
def test_a_collision_is_judged_from_the_obstacle_hit_not_a_cleared_one_beside_it(
        gap: float) -> None:
    """Object A shows 43.9 m ahead of the bus (11.11 m/s, a = 0), which the strict LexMPC
    stops short of, and leaves after 1 s; object B appears ``gap`` m nearer than where A was,
    15 m ahead of the bus, too close to stop within a_max (Fig. 5 needs ~20 m). The bus keeps
    its speed and hits B, and its front ends that period past both positions. The collision is
    unavoidable: judged from B's sighting, not from A's (the latest-appearing obstacle near the
    collision point, or the one at B's position seen first, is A)."""
    from lexbus.bus_env.scenario import Obstacle

    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    base = env.unwrapped
    rec = EpisodeRecorder(base.observation_fields, base.params, base.config["dt"], env=env)
    obs, info = env.reset(seed=0, options={"scenario": "paper-fig2"})  # nothing ahead
    rec.start(obs, info)
    a_pos, b_pos = 45.0, 45.0 - gap
    base.scenario.obstacles.append(Obstacle(a_pos, "object", 0.0, 1.0))
    hold = np.zeros(1, dtype=np.float32)
    placed = False
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(hold)
        rec.step(obs, info)
        done = terminated or truncated
        if not placed and info["position"] >= b_pos - 15.0:
            base.scenario.obstacles.append(Obstacle(b_pos, "object", info["time"]))
            placed = True
    m = rec.finish()
    assert info["collision"] and info["position"] > a_pos + 1e-2
    assert m.collision == 1.0 and m.avoidable_collision == 0.0
    judge = rec.judge
    first, hit = judge.sightings
    assert judge.hit(info) is hit
    assert hit.position == pytest.approx(b_pos, abs=1e-4) and hit.time > 2.5
    assert first.position == pytest.approx(a_pos, abs=1e-4) and judge.avoidable_from(first)


def test_stop_error_at_a_red_light() -> None:
    from lexbus.controllers.mpc import LexMPC

    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    mpc = LexMPC("strict", env=env)
    m, _ = _run("paper-fig3", lambda o: mpc.predict(o)[0])
    assert 0.0 <= m.stop_error < 0.01                   # Fig. 3 stops right at the line
    assert m.stop_jolt < 0.05                           # ... with its deceleration back at 0


def test_region_v_time_counts_a_pedestrian_too_close_to_stop_for() -> None:
    # a pedestrian 15 m ahead who may step in within 1 s of a bus at 11.11 m/s: region V
    from lexbus.controllers.defensive import step_in_region

    assert step_in_region(1.0, 15.0, 11.11) == 5
    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    base = env.unwrapped
    rec = EpisodeRecorder(base.observation_fields, base.params, 0.1, avoidability=False)
    view = base.observation_view
    vals = dict.fromkeys(view.fields, 0.0)
    vals.update(speed=11.11, desired_speed=11.11, pedestrian_present=1.0,
                pedestrian_distance=15.0, pedestrian_time_to_step_in=1.0)
    obs = view.encode(vals)
    rec.start(obs, {"position": 0.0, "time": 0.0, "speed": 11.11})
    for k in range(3):
        rec.step(obs, {"time": 0.1 * (k + 1), "position": 1.1 * (k + 1), "speed": 11.11})
    assert rec.finish().region_v_time == pytest.approx(0.3)


def test_aggregate_means_and_confidence_intervals() -> None:
    mean, half, n = mean_ci([1.0, 2.0, 3.0, math.nan])
    assert (mean, n) == (2.0, 3) and half == pytest.approx(1.96 * 1.0 / math.sqrt(3))
    hold = np.zeros(1, dtype=np.float32)
    eps = [_run(s, lambda o: hold)[0] for s in ("paper-fig4", "paper-fig2")]
    row = aggregate(eps)
    for key in DESIGN_KEYS:
        assert key in row
    assert row["collision_rate"] == 0.5 and row["episodes"] == 2
    assert row["impact_speed_mean"] == pytest.approx(eps[0].impact_speed)
    with pytest.raises(ValueError):
        aggregate([])


# ------------------------------------------------------------------ benchmark
SMALL = ("lexmpc-strict", "idm", "random+shield")


def test_every_listed_controller_has_a_spec_and_unknown_names_are_errors() -> None:
    for name in ("lexmpc-strict", "lexmpc-at-all-cost", "lexmpc-by-kind", "weighted-mpc",
                 "defensive-mpc", "idm", "ttc-brake", "random+shield", "sac", "sac+shield",
                 "ppo+shield", "imitation", "imitation+shield", "lexmpc-compensated",
                 "lexmpc-uncompensated"):
        assert name in controller_names()
        assert get_controller(name).name == name
    with pytest.raises(ValueError, match="valid"):
        get_controller("magic")


def _small(**kw):
    suites = load_suites()
    return benchmark.run_benchmark(SMALL, [suites["paper"], suites["sudden-obstacle"]], 2, **kw)


@pytest.fixture(scope="module")
def local_result():
    return _small(workers=1, chunk_size=1)


def test_benchmark_rows_have_the_design_keys_and_plausible_values(local_result) -> None:
    rows = local_result.rows
    assert [(r["controller"], r["suite"]) for r in rows] == [
        (c, s) for c in SMALL for s in ("paper", "sudden-obstacle")]
    for r in rows:
        for key in DESIGN_KEYS:
            assert key in r
        assert r["episodes"] == 2
        assert 0.0 <= r["collision_rate"] <= 1.0
        assert r["decision_ms_median"] > 0.0
    by = {(r["controller"], r["suite"]): r for r in rows}
    # the shield keeps a random policy out of collisions it could avoid, below a_max
    assert by[("random+shield", "sudden-obstacle")]["avoidable_collision_rate"] == 0.0
    assert by[("random+shield", "sudden-obstacle")]["safety_excess_time"] == 0.0
    assert by[("random+shield", "paper")]["shield_interventions"] > 0
    # the strict LexMPC never exceeds a_max
    assert by[("lexmpc-strict", "paper")]["safety_excess_time"] == 0.0
    # trajectories of the first episode of each (controller, suite)
    traj = local_result.trajectories[("idm", "paper")][0]
    assert len(traj["time"]) == len(traj["speed"]) > 10


def _outcomes(rows):
    """Rows without the compute times (which differ run to run), NaN made comparable."""
    return [{k: ("nan" if isinstance(v, float) and math.isnan(v) else v)
             for k, v in r.items() if not k.startswith("decision_ms")} for r in rows]


def test_results_do_not_depend_on_workers_or_chunking(local_result) -> None:
    parallel = _small(workers=2, chunk_size=1)
    assert _outcomes(parallel.rows) == _outcomes(local_result.rows)


def test_an_episode_replays_alike_after_other_episodes() -> None:
    """An episode's metrics do not depend on the episodes its worker ran before it: the
    shield's LexQP warm starts are reset with the env (their minimisers are not unique, so a
    warm start chose among them: seed 2000004 had 373 interventions alone and 330 after
    four other episodes)."""
    import dataclasses

    chunk = benchmark.make_chunks(["sac+shield"], [load_suites()["sudden-obstacle"]], 5,
                                  chunk_size=5)[0]
    after_others = benchmark.run_chunk(chunk).metrics[-1]
    alone = benchmark.run_chunk(dataclasses.replace(chunk, episodes=chunk.episodes[-1:]))
    assert alone.metrics[0].seed == after_others.seed
    assert _outcomes([dataclasses.asdict(alone.metrics[0])]) == _outcomes(
        [dataclasses.asdict(after_others)])


def test_ray_backend_gives_the_local_results(local_result) -> None:
    pytest.importorskip("ray")
    ray_result = _small(workers=2, chunk_size=1, backend="ray")
    assert _outcomes(ray_result.rows) == _outcomes(local_result.rows)


def test_cli_writes_table_csv_json_and_figures(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    code = benchmark.main(["--suite", "paper", "--controllers", "ttc-brake,idm", "--episodes",
                           "1", "--workers", "1", "--out", str(out), "--json",
                           str(tmp_path / "rows.json"), "--no-progress"])
    assert code == 0
    rows = json.loads((tmp_path / "rows.json").read_text())
    assert [r["controller"] for r in rows] == ["ttc-brake", "idm"]
    for name in ("results.json", "results.csv", "episodes.csv", "table.md", "summary.md",
                 "command.txt",
                 "figures/metrics.png", "figures/comfort-vs-safety.png",
                 "figures/trajectories-paper.png"):
        assert (out / name).exists(), name
    printed = capsys.readouterr().out
    assert "| ttc-brake | paper |" in printed
    benchmark.main(["--list"])
    assert "lexmpc-strict" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        benchmark.main(["--suite", "nowhere"])


def test_mpc_perf_benchmark_pools_fresh_runs() -> None:
    # Tiny budget: two runs of 15 states per formulation; each run a fresh controller on its
    # own states, the median and p99 over all calls, one p99/median per run.
    from lexbus.evaluation.perf_mpc import random_states, run_mpc_benchmark

    rows = [r for r in run_mpc_benchmark(15, 0, seed=5, progress=False, repeats=2)
            if r["implementation"] == "lexbus"]        # the DAQP comparison rows aside
    assert [r["formulation"] for r in rows] == ["strict", "at_all_cost", "weighted"]
    for r in rows:
        assert r["calls"] == 30 and r["runs"] == 2 and len(r["run_p99_over_median"]) == 2
        assert 0.0 < r["median_ms"] <= r["p99_ms"]
        assert r["p99_over_median"] == pytest.approx(r["p99_ms"] / r["median_ms"])
        assert r["statuses"] and set(r["statuses"]) <= {"optimal", "inaccurate", "infeasible"}
    assert random_states(15, 5) != random_states(15, 6)
    with pytest.raises(ValueError, match="repeats"):
        run_mpc_benchmark(5, 0, repeats=0, progress=False)
