"""MPCShield composed with wrappers: it protects or it refuses, it never runs unprotected.

A full-throttle policy (the top of the composed env's action space) drives towards a person 30 m
ahead (``paper-fig4``, avoidable within a_max) and through a random world whose obstacles appear
35 m ahead and stay; without the shield it hits them. Every composition a user may build (each
gymnasium wrapper inside or outside the shield, the project's ``BusFeatures``, vector envs,
rl-zoo3's ``env_wrapper`` lists in both orders) must either drive exactly as the plain
``MPCShield(env)`` does in the env's own units, or be refused at construction with an error
naming the wrapper. (docs/design.md "Shield", controllers/shield.py "Composition with wrappers")
"""

from __future__ import annotations

import copy
import multiprocessing
import pickle
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium import wrappers as W

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.bus_env.params import BusParams
from lexbus.controllers.shield import ActionChain, MPCShield, read_true_state
from lexbus.training.features import BusFeatures

P = BusParams()
F32 = np.float32
#: obstacles appear 35 m ahead (avoidable from v_max within a_max) and never clear
CLOSE = {"passengers": None, "route_length": 150.0, "time_limit": 10.0,
         "obstacles": {"rate": 2.0, "distance": [35.0, 35.0], "clear_time": [1e3, 1e3],
                       "person_probability": 0.0},
         "lead_vehicles": {"probability": 0.0}, "lights": {"per_km": 0.0},
         "pedestrians": {"per_km": 0.0}, "bus_stops": {"per_km": 0.0}}
FIG4 = {"scenario": "paper-fig4", "time_limit": 8.0}
EPISODES: tuple[tuple[int, dict | None], ...] = ((0, FIG4), (1, None))


def base_env() -> gym.Env:
    return gym.make("lexbus:BusDecel-v0", config=CLOSE)


def full_throttle(space: spaces.Box) -> np.ndarray:
    """The top of ``space`` (1e3 where it is unbounded: clipped or rescaled down to +1)."""
    return np.where(np.isfinite(space.high), space.high, 1e3).astype(F32)


def drive(env: gym.Env, episodes: tuple[tuple[int, dict | None], ...] = EPISODES
          ) -> list[list[dict[str, Any]]]:
    """The infos of full-throttle episodes (seed, reset options)."""
    action = full_throttle(env.action_space)
    out = []
    for seed, options in episodes:
        env.reset(seed=seed, options=options)
        infos = []
        while True:
            _, _, terminated, truncated, info = env.step(action)
            infos.append(info)
            if terminated or truncated:
                break
        out.append(infos)
    return out


def trace(runs: list[list[dict[str, Any]]]) -> list[np.ndarray]:
    """What the bus did, in the env's own units: (jerk m/s^3, position m, speed m/s) per step."""
    return [np.array([[i["jerk"], i["position"], i["speed"]] for i in infos]) for infos in runs]


def find_shield(env: Any) -> MPCShield | None:
    """The outermost MPCShield of a wrapper chain."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, MPCShield):
            return env
        env = env.env
    return None


def assert_protected(runs: list[list[dict[str, Any]]]) -> None:
    for infos in runs:
        assert not any(i["collision"] for i in infos)
        assert any(i["shield_active"] for i in infos)
        assert max(abs(i["accel"]) for i in infos) <= P.safety_accel + 1e-6
        assert all(i["safety_excess_time"] == 0.0 for i in infos)


@pytest.fixture(scope="module")
def reference() -> list[np.ndarray]:
    """The plain ``MPCShield(env)``; the same policy without the shield collides."""
    plain = drive(base_env())
    assert all(infos[-1]["collision"] for infos in plain)
    runs = drive(MPCShield(base_env()))
    assert_protected(runs)
    return trace(runs)


def _narrowed(env: gym.Env) -> gym.Env:
    """A pass-through wrapper whose action space is narrower than the env's."""
    w = gym.Wrapper(env)
    w.action_space = spaces.Box(-0.5, 0.5, shape=(1,), dtype=F32)
    return w


class _DoubleAction(gym.Wrapper):
    def step(self, action: Any) -> Any:
        return self.env.step(2.0 * np.asarray(action))


class _NoisyAction(gym.ActionWrapper):
    def action(self, action: Any) -> Any:
        return action + 0.01


def _patched_step(env: gym.Env) -> gym.Env:
    w = gym.Wrapper(env)
    w.step = lambda action: env.step(-np.asarray(action))  # type: ignore[method-assign]
    return w


def _cubed_rescale(env: gym.Env) -> gym.Env:
    w = W.RescaleAction(env, F32(-3), F32(3))
    w.func = lambda a: (np.asarray(a) / 3.0) ** 3  # right at -3, 0 and 3, wrong in between
    return w


#: observation wrappers tried both inside and outside the shield
_OBSERVATION: dict[str, Callable[[gym.Env], gym.Env]] = {
    "NormalizeObservation": W.NormalizeObservation,
    "FlattenObservation": W.FlattenObservation,
    "FrameStackObservation": lambda e: W.FrameStackObservation(e, 3),
    "TimeLimit": lambda e: W.TimeLimit(e, 1000),
    "RecordEpisodeStatistics": W.RecordEpisodeStatistics,
    "BusFeatures": BusFeatures,
}

#: wrappers inside the shield that only change the observation (or nothing the shield reads):
#: the shield drives exactly as the plain one
OBSERVATION_INSIDE: dict[str, Callable[[gym.Env], gym.Env]] = {
    **_OBSERVATION,
    "TimeAwareObservation": lambda e: W.TimeAwareObservation(W.TimeLimit(e, 1000)),
    "NormalizeReward": W.NormalizeReward,
    "gym.Wrapper": gym.Wrapper,
    "Monitor": lambda e: __import__("stable_baselines3.common.monitor",
                                    fromlist=["Monitor"]).Monitor(e),
    "FrameStack(Normalize(BusFeatures))": lambda e: W.FrameStackObservation(
        W.NormalizeObservation(BusFeatures(e)), 2),
}

#: action wrappers inside the shield it inverts: protects, in the env's units up to float32
#: round-off of the transform
ACTION_INSIDE: dict[str, Callable[[gym.Env], gym.Env]] = {
    "RescaleAction(-3,3)": lambda e: W.RescaleAction(e, F32(-3), F32(3)),
    "RescaleAction(0,5)": lambda e: W.RescaleAction(e, F32(0), F32(5)),
    "ClipAction": W.ClipAction,
    "ClipAction(RescaleAction(-2,2))": lambda e: W.ClipAction(W.RescaleAction(e, F32(-2),
                                                                              F32(2))),
    "RescaleAction(RescaleAction)": lambda e: W.RescaleAction(
        W.RescaleAction(e, F32(-3), F32(3)), F32(0), F32(1)),
    "RescaleAction(NormalizeObservation)": lambda e: W.RescaleAction(
        W.NormalizeObservation(e), F32(-3), F32(3)),
}

#: wrappers outside the shield: they only see the shielded env
OUTSIDE: dict[str, Callable[[gym.Env], gym.Env]] = {
    "RescaleAction": lambda e: W.RescaleAction(e, F32(-3), F32(3)),
    "ClipAction": W.ClipAction,
    **_OBSERVATION,
    "StickyAction": lambda e: W.StickyAction(e, 0.5),  # refused inside, fine outside
}

#: wrappers the shield cannot see through: construction refused, naming them
REFUSED: dict[str, tuple[Callable[[gym.Env], gym.Env], type[Exception], str]] = {
    "TransformAction": (lambda e: W.TransformAction(e, lambda a: -a, e.action_space),
                        TypeError, "TransformAction"),
    "StickyAction": (lambda e: W.StickyAction(e, 0.5), TypeError, "StickyAction"),
    "RepeatAction": (lambda e: W.RepeatAction(e, 3), TypeError, "RepeatAction"),
    "MaxAndSkipObservation": (lambda e: W.MaxAndSkipObservation(e, 2), TypeError,
                              "MaxAndSkipObservation"),
    "Autoreset": (W.Autoreset, TypeError, "Autoreset"),
    "DiscretizeAction": (lambda e: W.DiscretizeAction(e, 5), TypeError, "DiscretizeAction"),
    "custom step": (_DoubleAction, TypeError, "_DoubleAction"),
    "custom ActionWrapper": (_NoisyAction, TypeError, "_NoisyAction"),
    "step patched on the instance": (_patched_step, TypeError, "replaced on the instance"),
    "RescaleAction with another func": (_cubed_rescale, TypeError, "not the affine map"),
    "ClipAction cutting the range": (lambda e: W.ClipAction(_narrowed(e)), ValueError,
                                     "ClipAction"),
    "Clip(Rescale) cutting the range": (
        lambda e: W.ClipAction(W.RescaleAction(_narrowed(e), F32(-3), F32(3))), ValueError,
        "ClipAction"),
    "a custom step below an observation wrapper": (
        lambda e: W.NormalizeObservation(_DoubleAction(e)), TypeError, "_DoubleAction"),
}


# ------------------------------------------------------------------ wrappers inside / outside
@pytest.mark.parametrize("name", list(OBSERVATION_INSIDE))
def test_observation_wrapper_inside_protects_as_the_plain_shield(
        name: str, reference: list[np.ndarray]) -> None:
    env = MPCShield(OBSERVATION_INSIDE[name](base_env()))
    runs = drive(env)
    assert_protected(runs)
    for got, want in zip(trace(runs), reference, strict=True):
        np.testing.assert_array_equal(got, want)
    # the policy still gets what the wrappers made of the observation
    obs, _ = env.reset(seed=0, options=FIG4)
    assert np.shape(obs) == env.observation_space.shape


def test_rl_zoo3_patched_time_limit_inside_protects(reference: list[np.ndarray]) -> None:
    """Importing rl-zoo3 replaces gymnasium's TimeLimit by its PatchedTimeLimit (same step)."""
    patches = pytest.importorskip("rl_zoo3.gym_patches")
    env = MPCShield(patches.PatchedTimeLimit(base_env(), max_episode_steps=10_000))
    runs = drive(env)
    assert_protected(runs)
    for got, want in zip(trace(runs), reference, strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", list(ACTION_INSIDE))
def test_action_wrapper_inside_is_inverted(name: str, reference: list[np.ndarray]) -> None:
    env = MPCShield(ACTION_INSIDE[name](base_env()))
    assert not env.action_chain.identity
    runs = drive(env)
    assert_protected(runs)
    for infos, want in zip(runs, trace(runs), strict=True):
        # executed_action is in the shield's own action space; the env got it rescaled
        for info, (jerk, _, _) in zip(infos, want, strict=True):
            env_action = env.action_chain.to_env(info["executed_action"])[0]
            assert jerk == pytest.approx(float(np.clip(env_action, -1, 1)) * 10.0, abs=1e-4)
    # the same decisions as the plain shield in the env's units, up to float32 round-off of
    # the transform (a 1-ulp jerk difference may flip a later tie, hence the first 20 steps)
    for got, ref in zip(trace(runs), reference, strict=True):
        np.testing.assert_allclose(got[:20], ref[:20], rtol=0, atol=1e-4)


@pytest.mark.parametrize("name", list(OUTSIDE))
def test_wrapper_outside_cannot_bypass_the_shield(name: str,
                                                  reference: list[np.ndarray]) -> None:
    env = OUTSIDE[name](MPCShield(base_env()))
    runs = drive(env)
    assert_protected(runs)
    for got, ref in zip(trace(runs), reference, strict=True):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-4 if "Rescale" in name else 0)


@pytest.mark.parametrize("name", list(REFUSED))
def test_wrapper_it_cannot_see_through_is_refused(name: str) -> None:
    wrap, error, match = REFUSED[name]
    with pytest.raises(error, match=match):
        MPCShield(wrap(base_env()))


def test_not_a_single_env_is_refused() -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([base_env])
    try:
        with pytest.raises(TypeError, match="vector env"):
            MPCShield(venv)  # type: ignore[arg-type]
    finally:
        venv.close()


def test_nested_shield_protects() -> None:
    runs = drive(MPCShield(W.NormalizeObservation(MPCShield(base_env(), mode="override"))))
    assert_protected(runs)


def test_override_mode_through_wrappers() -> None:
    env = MPCShield(W.RescaleAction(BusFeatures(base_env()), F32(-3), F32(3)), mode="override")
    runs = drive(env)
    assert_protected(runs)
    ref = trace(drive(MPCShield(base_env(), mode="override")))
    for got, want in zip(trace(runs), ref, strict=True):
        np.testing.assert_allclose(got[:20], want[:20], rtol=0, atol=1e-4)


# ------------------------------------------------------------------ the true world
def test_true_state_is_what_the_base_env_returned() -> None:
    """The shield's reading of the base env equals the observation and info it returned."""
    env = base_env()
    rng = np.random.default_rng(1)
    for seed in (1, 2):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            o, t, v, a = read_true_state(env)
            np.testing.assert_array_equal(o, obs)
            assert (t, v, a) == (info["time"], info["speed"], info["accel"])
            obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, size=1).astype(F32))
            done = term or trunc


def test_plain_and_wrapped_paths_read_the_same_state() -> None:
    """``MPCShield(env)`` takes the returned observation (gym.make's wrappers hand it through);
    behind any other wrapper it reads the base env's own: both see the same world."""
    plain = MPCShield(base_env())
    wrapped = MPCShield(W.NormalizeObservation(base_env()))
    assert plain._observation_passes and not wrapped._observation_passes
    for env in (plain, wrapped):
        env.reset(seed=1)
    rng = np.random.default_rng(1)
    for a in rng.uniform(-1, 1, size=(60, 1)).astype(F32):
        for env in (plain, wrapped):
            env.step(a)
        np.testing.assert_array_equal(plain._obs, wrapped._obs)
        assert (plain._t, plain._v, plain._a) == (wrapped._t, wrapped._v, wrapped._a)


def test_bus_traffic_behind_an_observation_wrapper() -> None:
    """BusTraffic-v0 (highway-env) keeps BusDecel-v0's fields: behind NormalizeObservation the
    shield reads its true state and drives exactly as around the bare env."""
    runs = []
    for wrap in (lambda e: e, W.NormalizeObservation):
        env = MPCShield(wrap(gym.make("lexbus:BusTraffic-v0")))
        env.reset(seed=0)
        runs.append([env.step(np.ones(1, dtype=F32))[4] for _ in range(30)])
        assert any(i["shield_active"] for i in runs[-1])
    np.testing.assert_array_equal(*trace(runs))


def test_random_obstacles_no_avoidable_collision_behind_wrappers() -> None:
    """The issue's measurement, shortened: full throttle, random obstacles, 3 episodes; every
    collision behind wrappers is one the strict LexMPC could not have avoided either."""
    from lexbus.evaluation.metrics import AvoidabilityJudge
    from lexbus.evaluation.shield_eval import BENCH_CONFIG

    def make() -> gym.Env:
        return gym.make("lexbus:BusDecel-v0", config=dict(BENCH_CONFIG))

    for env in (MPCShield(BusFeatures(make())), MPCShield(W.NormalizeObservation(make())),
                MPCShield(W.RescaleAction(make(), F32(-3), F32(3)))):
        base = env.unwrapped
        judge = AvoidabilityJudge(base.observation_fields, base.params, env)
        action = full_throttle(env.action_space)
        active = steps = arrived = 0
        for seed in range(100, 103):
            _, info = env.reset(seed=seed)
            judge.start(read_true_state(env)[0], info)
            while True:
                _, _, term, trunc, info = env.step(action)
                steps += 1
                active += info["shield_active"]
                arrived += info["arrived"]
                if info["collision"]:
                    assert judge.verdict(info) < 0.5, "avoidable collision"
                else:
                    judge.note(read_true_state(env)[0], info)
                if term or trunc:
                    break
        assert 0 < active < steps and arrived >= 1  # it intervenes, and not at every step


# ------------------------------------------------------------------ the action chain
@pytest.mark.parametrize("name", list(ACTION_INSIDE))
def test_action_chain_round_trip(name: str) -> None:
    env = ACTION_INSIDE[name](base_env())
    chain = ActionChain.between(env, env.unwrapped)
    for b in np.linspace(-1.0, 1.0, 201, dtype=F32):
        up = chain.from_env(np.array([b], dtype=F32))
        assert up.dtype == F32 and up.shape == (1,)
        assert abs(float(chain.to_env(up)[0]) - float(b)) <= 2e-7


# ------------------------------------------------------------------ vector envs
def _shielded() -> gym.Env:
    return MPCShield(base_env())


def _shielded_wrapped() -> gym.Env:
    return MPCShield(W.RescaleAction(BusFeatures(base_env()), F32(-3), F32(3)))


def _stepped_shielded(wrap: str) -> gym.Env:
    """A shielded env (``"plain"`` or ``"wrapped"``) five full-throttle steps into paper-fig4."""
    env = _shielded() if wrap == "plain" else _shielded_wrapped()
    env.reset(seed=0, options=FIG4)
    for _ in range(5):
        env.step(full_throttle(env.action_space))
    return env


def _vector_steps(step: Callable[[np.ndarray], list[dict[str, Any]]], n: int,
                  action: np.ndarray) -> list[list[dict[str, Any]]]:
    per_env: list[list[dict[str, Any]]] = [[] for _ in range(n)]
    for _ in range(80):  # paper-fig4 with time_limit 8 s: one whole episode
        for k, info in enumerate(step(action)):
            per_env[k].append(info)
    return per_env


@pytest.mark.parametrize("wrap", ["plain", "wrapped"])
def test_gymnasium_sync_vector_env(wrap: str) -> None:
    make = _shielded if wrap == "plain" else _shielded_wrapped
    venv = gym.vector.SyncVectorEnv([make, make])
    try:
        venv.reset(seed=0, options=FIG4)

        def step(action: np.ndarray) -> list[dict[str, Any]]:
            *_, infos = venv.step(action)
            return [{key: infos[key][k] for key in ("collision", "shield_active", "accel",
                                                   "safety_excess_time")} for k in range(2)]

        runs = _vector_steps(step, 2, np.stack([full_throttle(venv.single_action_space)] * 2))
    finally:
        venv.close()
    assert_protected(runs)


@pytest.mark.parametrize("vec, wrap", [("dummy", "plain"), ("dummy", "wrapped"),
                                       ("subproc", "wrapped")])
def test_sb3_vector_envs_of_composed_shields(vec: str, wrap: str) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [_shielded, _shielded] if wrap == "plain" else [_shielded_wrapped, _shielded_wrapped]
    if vec == "dummy":
        venv = DummyVecEnv(fns)
    else:
        method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() \
            else "spawn"
        venv = SubprocVecEnv(fns, start_method=method)
    try:
        venv.seed(0)
        venv.set_options(FIG4)
        venv.reset()
        runs = _vector_steps(lambda a: list(venv.step(a)[3]), 2,
                             np.stack([full_throttle(venv.action_space)] * 2))
    finally:
        venv.close()
    assert_protected(runs)


# ------------------------------------------------------------------ rl-zoo3 and lexbus train
ZOO_ORDERS = {
    "BusFeatures, MPCShield": ["lexbus.training.features.BusFeatures",
                               "lexbus.controllers.shield.MPCShield"],
    "MPCShield, BusFeatures": ["lexbus.controllers.shield.MPCShield",
                               "lexbus.training.features.BusFeatures"],
    "seeds, MPCShield(override), BusFeatures": [
        "lexbus.training.zoo.ZooTrainSeeds",
        {"lexbus.controllers.shield.MPCShield": {"mode": "override"}},
        "lexbus.training.features.BusFeatures"],
    "RescaleAction, MPCShield": [{"gymnasium.wrappers.RescaleAction": {
        "min_action": F32(-3), "max_action": F32(3)}}, "lexbus.controllers.shield.MPCShield"],
}


@pytest.mark.parametrize("order", list(ZOO_ORDERS))
def test_rl_zoo3_env_wrapper_orders(order: str) -> None:
    """As rl-zoo3 builds its envs: SB3's make_vec_env (Monitor around the made env) with the
    env_wrapper list applied in order (rl_zoo3.utils.get_wrapper_class)."""
    from rl_zoo3.utils import get_wrapper_class
    from stable_baselines3.common.env_util import make_vec_env

    wrap = get_wrapper_class({"env_wrapper": ZOO_ORDERS[order]})
    venv = make_vec_env("BusDecel-v0", n_envs=1, seed=0, wrapper_class=wrap,
                        env_kwargs={"config": CLOSE})
    try:
        assert find_shield(venv.envs[0]) is not None
        venv.set_options(None if "seeds" in order else FIG4)
        venv.reset()
        top = full_throttle(venv.action_space)[None, :]
        runs = _vector_steps(lambda a: list(venv.step(a)[3]), 1, top)
    finally:
        venv.close()
    for infos in runs:
        assert not any(i["collision"] for i in infos)
        assert any(i["shield_active"] for i in infos)


def test_rl_zoo3_shielded_id_with_its_wrappers() -> None:
    """``BusDecelShielded-v0`` (the shield made with the env) under the zoo files' wrappers, and
    with a second shield from env_wrapper."""
    from rl_zoo3.utils import get_wrapper_class
    from stable_baselines3.common.env_util import make_vec_env

    import lexbus.training.zoo  # noqa: F401  (registers BusDecelShielded-v0)

    for wrappers in (["lexbus.training.features.BusFeatures"],
                     ["lexbus.controllers.shield.MPCShield",
                      "lexbus.training.features.BusFeatures"]):
        venv = make_vec_env("BusDecelShielded-v0", n_envs=1, seed=0,
                            wrapper_class=get_wrapper_class({"env_wrapper": wrappers}),
                            env_kwargs={"config": CLOSE})
        try:
            venv.set_options(FIG4)
            venv.reset()
            runs = _vector_steps(lambda a, v=venv: list(v.step(a)[3]), 1,
                                 full_throttle(venv.action_space)[None, :])
        finally:
            venv.close()
        assert_protected(runs)


@pytest.mark.parametrize("wrappers", [
    ["lexbus.training.features.BusFeatures", "lexbus.controllers.shield.MPCShield"],
    ["lexbus.controllers.shield.MPCShield", "lexbus.training.features.BusFeatures"],
])
def test_lexbus_train_make_env_wrapper_orders(wrappers: list[str]) -> None:
    from lexbus.training.train import make_env

    env = make_env(CLOSE, {"mode": "none"}, wrappers, seeds=[1])
    runs = drive(env, ((0, None),))
    for infos in runs:
        assert not any(i["collision"] for i in infos)
        assert any(i["shield_active"] for i in infos)


# ------------------------------------------------------------------ copies
def _same_continuation(a: gym.Env, b: gym.Env, steps: int = 30) -> None:
    rng = np.random.default_rng(7)
    for act in full_throttle(a.action_space) * rng.uniform(-1, 1, size=(steps, 1)).astype(F32):
        oa, ra, ta, ua, ia = a.step(act)
        ob, rb, tb, ub, ib = b.step(act)
        np.testing.assert_array_equal(oa, ob)
        assert (ra, ta, ua, ia["jerk"], ia["shield_active"]) == \
            (rb, tb, ub, ib["jerk"], ib["shield_active"])


@pytest.mark.parametrize("wrap", ["plain", "wrapped"])
def test_deepcopy_of_a_shielded_env(wrap: str) -> None:
    env = _stepped_shielded(wrap)
    twin = copy.deepcopy(env)
    assert twin.unwrapped is not env.unwrapped
    shield = find_shield(twin)
    assert shield is not None and shield._base is twin.unwrapped  # the copy judges its own world
    _same_continuation(env, twin)


@pytest.mark.parametrize("wrap", ["plain", "wrapped", "override"])
def test_everything_but_the_base_env_pickles(wrap: str) -> None:
    """The shield's own state (its problems, solvers, action chain, reference MPC) pickles: the
    base env is swapped for a token on the way out and for one deep copy of it on the way in
    (cloudpickle, as SB3 uses, for gymnasium's RescaleAction and its local functions)."""
    import io

    import cloudpickle

    makers: dict[str, Callable[[], gym.Env]] = {
        "plain": _shielded, "wrapped": _shielded_wrapped,
        "override": lambda: MPCShield(W.NormalizeObservation(base_env()), mode="override")}
    env = makers[wrap]()
    env.reset(seed=0, options=FIG4)
    for _ in range(5):
        env.step(full_throttle(env.action_space))
    base = env.unwrapped
    twin_base = copy.deepcopy(base)

    class Out(cloudpickle.Pickler):
        def persistent_id(self, obj: Any) -> str | None:
            return "base" if obj is base else None

    class In(pickle.Unpickler):
        def persistent_load(self, pid: Any) -> Any:
            return twin_base

    buf = io.BytesIO()
    Out(buf).dump(env)
    buf.seek(0)
    twin = In(buf).load()
    assert twin.unwrapped is twin_base and find_shield(twin)._base is twin_base
    _same_continuation(env, twin)


@pytest.mark.parametrize("wrap", ["plain", "wrapped"])
def test_pickle_of_a_shielded_env(wrap: str) -> None:
    env = _stepped_shielded(wrap)
    try:
        twin = pickle.loads(pickle.dumps(env))
    except Exception as err:  # noqa: BLE001
        if wrap == "wrapped":  # gymnasium's RescaleAction holds local functions
            pytest.xfail(f"a gymnasium wrapper inside is not picklable ({err})")
        raise
    _same_continuation(env, twin)
