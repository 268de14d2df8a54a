"""MPCShield (issue 4): configuration, the certificate against the LexQP, the random policy with
and without the shield, configurable limits, both modes, SB3 vector envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.bus_env.params import BusParams
from lexbus.controllers.shield import MPCShield, ShieldConfig, continuation_grid
from lexbus.evaluation.shield_eval import BENCH_CONFIG, random_policy_benchmark

P = BusParams()
QUIET = {"passengers": None}


def _make(config: dict | None = None, **kw) -> MPCShield:
    return MPCShield(gym.make("lexbus:BusDecel-v0", config={**QUIET, **(config or {})}), **kw)


# ------------------------------------------------------------------ configuration
@pytest.mark.parametrize("kwargs, key", [
    ({"mode": "block"}, "mode"),
    ({"safety": "sometimes"}, "safety"),
    ({"comfort": 1}, "comfort"),
    ({"intervention_penalty": -1.0}, "intervention_penalty"),
    ({"tolerance": 0.0}, "tolerance"),
    ({"lead_brake_decel": float("nan")}, "lead_brake_decel"),
    ({"colour": "red"}, "colour"),
])
def test_bad_config_is_a_value_error_naming_the_key(kwargs: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key):
        _make(**kwargs)
    with pytest.raises(ValueError, match=key):
        MPCShield(gym.make("lexbus:BusDecel-v0", config=QUIET), config=kwargs)


def test_config_dataclass_and_overrides() -> None:
    env = _make(safety="last_resort", comfort=True)
    assert env.config == ShieldConfig(safety="last_resort", comfort=True)
    env2 = MPCShield(gym.make("lexbus:BusDecel-v0", config=QUIET), mode="override",
                     config=ShieldConfig(intervention_penalty=0.5))
    assert env2.config.mode == "override" and env2.config.intervention_penalty == 0.5


def test_grid_is_aligned_to_absolute_time_after_the_first_period() -> None:
    np.testing.assert_allclose(continuation_grid(0.0, 0.1, 1.0, 12), [0.1, 0.9] + [1.0] * 12)
    np.testing.assert_allclose(continuation_grid(2.35, 0.1, 1.0, 12),
                               [0.1, 0.55] + [1.0] * 12)
    np.testing.assert_allclose(continuation_grid(0.9, 0.1, 1.0, 12), [0.1] + [1.0] * 12)
    # the previous step's grid end (t + dt + rest + N T) is kept or extended by T
    for t in np.arange(0.0, 3.0, 0.1):
        end = t + continuation_grid(t, 0.1, 1.0, 12).sum()
        end_next = t + 0.1 + continuation_grid(t + 0.1, 0.1, 1.0, 12).sum()
        assert end_next == pytest.approx(end) or end_next == pytest.approx(end + 1.0)


# ------------------------------------------------------------------ the answer
def test_certificate_and_projection_agree_with_a_cold_lexqp() -> None:
    """The fast path is exact: a certified action is what the LexQP from scratch keeps, and a
    projected one is the LexQP's unique closest a_1 (warm or cold start)."""
    env = _make(BENCH_CONFIG)
    rng = np.random.default_rng(3)
    env.reset(seed=3)
    seen = {"certificate": 0, "lexqp": 0}
    for _ in range(300):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)
        _, target, _ = env.policy_target(action)
        d = env.decide(action)
        if d["how"] in seen and len(d["continuation"].accel) > 2:
            seen[d["how"]] += 1
            prob = env.problem(np.diff(d["continuation"].times))
            e, lo, hi, data = prob.bounds(env._v, env._a, env.obstacle_bounds(prob.times))
            data[-1] = np.array([target])
            cold = prob.solver.solve(e, lo, hi, data)
            assert cold.status != "infeasible"
            a1 = d["continuation"].accel[1]
            assert cold.z[0] == pytest.approx(a1, abs=1e-5)
            assert d["active"] == (abs(cold.z[0] - target) > 1e-5)
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset()
    assert seen["certificate"] > 50 and seen["lexqp"] > 5


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 40), n=st.integers(1, 13),
       J=st.integers(0, 12), slack=st.floats(-0.5, 2.0))
def test_first_certified_is_the_first_column_meeting_every_row(seed: int, m: int, n: int,
                                                               J: int, slack: float) -> None:
    """The compiled certificate scan picks the column the full product would pick."""
    from lexbus.controllers.shield_kernels import first_certified

    rng = np.random.default_rng(seed)
    G, cands = rng.normal(size=(m, n)), rng.normal(size=(n, J))
    ub = np.quantile(G @ cands, 0.9, axis=1) + slack if J else rng.normal(size=m)
    # a row exactly at its bound is decided by round-off (the loop and BLAS sum in different
    # orders): the shield's bounds carry a tolerance; here such ties are left out
    assume(not J or np.min(np.abs(G @ cands - ub[:, None])) > 1e-9)
    ok = np.flatnonzero(np.all(G @ cands <= ub[:, None], axis=0))
    assert first_certified(G, cands, ub) == (int(ok[0]) if ok.size else -1)


def test_info_reward_penalty_and_executed_action() -> None:
    env = _make(BENCH_CONFIG, intervention_penalty=2.0)
    base = gym.make("lexbus:BusDecel-v0", config={**QUIET, **BENCH_CONFIG})
    env.reset(seed=5)
    base.reset(seed=5)
    rng = np.random.default_rng(5)
    active = 0
    for _ in range(200):
        a = rng.uniform(-1, 1, size=1).astype(np.float32)
        _, r, term, trunc, info = env.step(a)
        for key in ("shield_active", "policy_action", "executed_action", "shield_correction"):
            assert key in info
        _, r_base, *_ = base.step(info["executed_action"])
        assert r == pytest.approx(float(r_base) - 2.0 * info["shield_active"])
        assert info["jerk"] == pytest.approx(float(info["executed_action"][0]) * 10.0, abs=1e-5)
        assert info["shield_correction"] == pytest.approx(
            float(info["executed_action"][0] - info["policy_action"][0]))
        if not info["shield_active"]:
            assert np.array_equal(info["executed_action"], info["policy_action"])
        active += info["shield_active"]
        if term or trunc:
            break
    assert active > 0


# ------------------------------------------------------------------ what it must show
def test_random_policy_no_avoidable_collision_and_no_safety_excess() -> None:
    shielded = random_policy_benchmark(episodes=3, shielded=True, seed=0)
    plain = random_policy_benchmark(episodes=3, shielded=False, seed=0)
    assert shielded.obstacles >= 10
    assert shielded.avoidable_collisions == 0
    assert shielded.safety_excess_steps == 0
    assert plain.collisions >= 2


def _drive(scenario: str | None, action: float, config: dict | None = None,
           duration: float = 15.0, **kw) -> tuple[list[dict], MPCShield]:
    env = _make(config, **kw)
    env.reset(seed=0, options={"scenario": scenario} if scenario else None)
    infos = []
    done = False
    while not done:
        _, _, term, trunc, info = env.step(np.array([action], dtype=np.float32))
        infos.append(info)
        done = term or trunc or info["time"] >= duration
    return infos, env


def test_close_object_a_max_hard_versus_last_resort() -> None:
    """Sec. IV: an object appearing 15 m ahead at 11.11 m/s cannot be avoided within a_max
    (Fig. 5 needs ~20 m). With a_max hard the shield brakes within a_max and collides
    (mitigated); allowed as a last resort, it exceeds a_max and stops in front of it."""
    world = {**BENCH_CONFIG, "obstacles": {"rate": 5.0, "distance": [15.0, 15.0],
                                           "clear_time": [1e3, 1e3], "person_probability": 0.0}}
    hard, _ = _drive(None, 0.0, config=world)
    assert hard[-1]["collision"]
    assert max(abs(i["accel"]) for i in hard) <= P.safety_accel
    assert all(i["safety_excess_time"] == 0.0 for i in hard)
    assert hard[-1]["impact_speed"] < 8.0  # mitigated
    last, _ = _drive(None, 0.0, config=world, safety="last_resort")
    assert not any(i["collision"] for i in last)
    assert max(abs(i["accel"]) for i in last) > P.safety_accel + 0.1


def test_comfort_option_keeps_a_c_when_it_can() -> None:
    infos, _ = _drive("paper-fig3", -1.0, comfort=True)  # the policy slams the brakes
    assert max(abs(i["accel"]) for i in infos) <= P.comfort_accel + 1e-6
    assert not any(i["red_light_violation"] for i in infos)


def test_override_mode_uses_the_strict_lexmpc() -> None:
    # the policy accelerates towards a person 30 m ahead
    infos, _ = _drive("paper-fig4", 1.0, mode="override", duration=7.0)
    assert not any(i["collision"] for i in infos)
    assert any(i["shield_active"] for i in infos)
    assert max(abs(i["accel"]) for i in infos) <= P.safety_accel + 1e-3


def test_override_mode_projects_an_action_within_its_own_margins() -> None:
    """A policy braking at exactly a_max, which the shield enforces as a_max - accel_margin, is
    projected onto the margin (a correction of ~1e-4 m/s^2), not replaced by the reference
    MPC's action: the override band is accel_margin + tolerance in a_1."""
    env = _make(mode="override")
    env.reset(seed=0, options={"scenario": "paper-fig4"})  # a person 30 m ahead at 11.11 m/s
    base = env.unwrapped
    step = float(base.config["max_jerk"]) * float(base.config["dt"])  # m/s^2 per unit action
    corrections = []
    for _ in range(25):
        a = base.dynamics.accel
        u = float(np.clip((-P.safety_accel - a) / step, -1.0, 1.0))
        _, _, _, _, info = env.step(np.array([u], dtype=np.float32))
        if info["speed"] > 3.0 and abs(a + P.safety_accel) < 1e-3:  # holding a_max
            corrections.append(abs(info["shield_correction"]) * step)
    assert len(corrections) >= 10
    band = env.config.accel_margin + env.config.tolerance
    assert max(corrections) <= band + 1e-6  # m/s^2; the reference would release the brake
    assert min(corrections) > 0.0  # the margin is enforced: the shield acts


@pytest.mark.parametrize("vec", ["dummy", "subproc"])
def test_sb3_vector_envs(vec: str) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    def make() -> MPCShield:
        return MPCShield(gym.make("lexbus:BusDecel-v0", config={"passengers": None}))

    cls = DummyVecEnv if vec == "dummy" else SubprocVecEnv
    venv = cls([make, make])
    try:
        venv.seed(0)
        venv.reset()
        rng = np.random.default_rng(0)
        for _ in range(10):
            _, rewards, _, infos = venv.step(rng.uniform(-1, 1, size=(2, 1)).astype(np.float32))
            assert rewards.shape == (2,)
            assert all("shield_active" in i and "executed_action" in i for i in infos)
    finally:
        venv.close()


def test_perf_function_runs() -> None:
    from lexbus.evaluation.perf import shielded_steps_per_second

    r = shielded_steps_per_second(300, repeats=1)
    assert r["steps_per_s"] > 0.0 and 0.0 <= r["intervention_rate"] <= 1.0


def test_info_actions_are_copies_of_the_callers_array() -> None:
    """A caller that reuses its action array (SB3's rollout buffers, a vector env's batch) must
    not rewrite the actions already handed back in ``info``."""
    env = _make()
    env.reset(seed=0)
    action = np.array([0.25], dtype=np.float32)
    _, _, _, _, info = env.step(action)
    action[0] = -0.75
    assert info["policy_action"][0] == pytest.approx(0.25)
    assert not np.shares_memory(info["policy_action"], action)
    _, _, _, _, info2 = env.step(action)
    assert not np.shares_memory(info["policy_action"], info2["policy_action"])
