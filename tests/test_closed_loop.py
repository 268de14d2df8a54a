"""LexMPC driving BusDecel-v0: the executed motion follows the plans, feasibility is never lost."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401
from lexbus.bus_env.params import BusParams
from lexbus.controllers.mpc import LexMPC

P = BusParams()


def _drive(scenario: str | None, policy: str, seed: int = 0, duration: float = 12.0,
           config: dict | None = None):
    env = gym.make("BusDecel-v0", config=config or {})
    ctrl = LexMPC(policy, env=env)
    obs, info = env.reset(seed=seed, options={"scenario": scenario} if scenario else None)
    log = {"time": [0.0], "accel": [info["accel"]], "speed": [info["speed"]],
           "position": [info["position"]], "status": [], "collision": False}
    done = False
    while not done and info["time"] < duration - 1e-9:
        action, _ = ctrl.predict(obs)
        assert np.all(np.isfinite(action)) and action.shape == (1,)
        log["status"].append(ctrl.last_plan.status)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        for key in ("time", "accel", "speed", "position"):
            log[key].append(info[key])
        log["collision"] = log["collision"] or bool(info["collision"])
    env.close()
    return {k: (np.asarray(v) if isinstance(v, list) and k != "status" else v)
            for k, v in log.items()}


def test_fig4_closed_loop_follows_the_plan_not_a_first_order_lag() -> None:
    """Issue 3 (a): Fig. 4 in closed loop reaches about -2.9 m/s^2 at t = 1 s."""
    run = _drive("paper-fig4", "at_all_cost", duration=8.0)
    plan = LexMPC("at_all_cost").plan(11.11, 0.0, 11.11, 30.0)
    i1 = int(np.argmin(np.abs(run["time"] - 1.0)))
    assert run["accel"][i1] == pytest.approx(-2.888, abs=0.05)
    # the whole executed profile is the open-loop plan's piecewise-linear profile
    _, _, a_plan = plan.state_at(run["time"])
    np.testing.assert_allclose(run["accel"], a_plan, atol=0.02)
    assert not run["collision"]
    assert run["position"][-1] - run["position"][0] <= 30.0 + 1e-3


def test_fig2_closed_loop_stops_comfortably_at_the_terminal() -> None:
    run = _drive("paper-fig2", "comfort", duration=14.0)
    assert np.all(np.abs(run["accel"]) <= P.comfort_accel + 1e-3)
    assert run["speed"][-1] == pytest.approx(0.0, abs=1e-3)
    assert run["position"][-1] - run["position"][0] == pytest.approx(77.57, abs=0.05)


@pytest.mark.parametrize("seed", range(4))
def test_random_episodes_never_lose_feasibility_without_a_sudden_obstacle(seed: int) -> None:
    """Issue 3 (b): with the grid aligned to absolute time the shifted plan stays feasible.

    Only lead vehicles, lights and stops (no suddenly appearing obstacles, which can make a
    problem infeasible from the start): every plan of a long run is solved to optimality.
    """
    config = {"obstacles": {"rate": 0.0}}
    run = _drive(None, "strict", seed=seed, duration=60.0, config=config)
    assert set(run["status"]) <= {"optimal"}, set(run["status"])
    assert not run["collision"]


def test_bus_at_rest_at_a_bus_stop_completes_its_dwell() -> None:
    """Round-off jerk (~1e-10 m/s^3) of a standing plan is sent as 0: the bus stays at rest and
    the dwell completes (seed 1_000_001: a bus stop at 373 m; before, the bus crept at 1e-11 m/s
    and never served it)."""
    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    mpc = LexMPC("strict", env=env)
    obs, info = env.reset(seed=1_000_001)
    served = False
    while info.get("time", 0.0) < 70.0:
        action, _ = mpc.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        served = served or info["stop_served"]
        if terminated or truncated:
            break
    assert served


@pytest.mark.parametrize("kwargs", [{"gap": -50.0}, {"stop_margin": -30.0}])
@pytest.mark.parametrize("name", ["LexMPC", "WeightedMPC"])
def test_negative_gap_or_stop_margin_is_rejected(name: str, kwargs: dict) -> None:

    with pytest.raises(ValueError, match=next(iter(kwargs))):
        getattr(lexbus, name)(**kwargs)
