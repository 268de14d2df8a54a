"""Issue 8: pre-compensation of the actuator delay and offset in the MPC controllers (Sec. VI)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401
from lexbus.bus_env.dynamics import ActuatorModel
from lexbus.controllers.compensation import (
    ActuatorCompensation,
    ActuatorPredictor,
    resolve_compensation,
)
from lexbus.controllers.defensive import DefensiveMPC
from lexbus.controllers.identification import identify
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.weighted import WeightedMPC
from lexbus.evaluation.compensation_eval import run_episode
from lexbus.evaluation.identify import simulate_log

LINE = 35.0  # paper-fig3's red light


def _drive(ctrl_factory, config: dict, scenario: str | None, seed: int = 0):
    env = gym.make("BusDecel-v0", config=config)
    ctrl = ctrl_factory(env)
    obs, info = env.reset(seed=seed, options={"scenario": scenario} if scenario else None)
    actions, infos, done = [], [], False
    while not done:
        action, _ = ctrl.predict(obs)
        actions.append(np.asarray(action).copy())
        obs, _, term, trunc, info = env.step(action)
        infos.append(info)
        done = term or trunc
    env.close()
    return ctrl, np.array(actions), infos


def _first_stop(infos: list[dict]) -> tuple[float, float]:
    for info in infos:
        if info["speed"] <= 0.0:
            return float(info["position"]), float(info["stop_jolt"])
    raise AssertionError("the bus never stopped")


# ------------------------------------------------------------------ the criterion
def test_compensated_lexmpc_stops_at_the_red_light_of_fig3_and_gently() -> None:
    """Paper actuator (0.2 s, 0.42 m/s^2): compensated within 0.3 m of the stop line, with a
    smaller error and jolt than uncompensated (which overshoots and stops braking hard)."""
    comp = run_episode("lexmpc-compensated", "paper", "paper-fig3", 0)
    raw = run_episode("lexmpc-strict", "paper", "paper-fig3", 0)
    assert comp.stops and raw.stops
    c, r = comp.stops[0], raw.stops[0]
    assert c.line == r.line == LINE
    assert abs(c.error) <= 0.3
    assert abs(c.error) < abs(r.error)
    assert c.jolt < r.jolt
    assert c.steps <= r.steps
    assert comp.red_light_violations == 0 and not comp.collision
    assert len(comp.stops) == 1  # stays at rest at the line (no creeping restarts)


def test_compensated_plan_is_followed_like_on_an_ideal_actuator() -> None:
    """Plan following (_still_valid) compares the plan with the *predicted* state: with
    compensation the bus re-plans about as rarely as with an ideal actuator."""
    ideal, _, _ = _drive(lambda e: LexMPC("strict", env=e), {}, "paper-fig3")
    comp, _, infos = _drive(lambda e: LexMPC("strict", env=e), {"actuator": "paper"},
                            "paper-fig3")
    raw, _, _ = _drive(lambda e: LexMPC("strict", env=e, compensation=None),
                       {"actuator": "paper"}, "paper-fig3")
    assert comp.replans <= ideal.replans + 2
    assert raw.replans > 4 * comp.replans
    # the actual deceleration stays within the strict and comfort limits and ends at ~0
    accel = np.array([i["accel"] for i in infos])
    assert np.all(np.abs(accel) <= 1.23 + 1e-3)


@pytest.mark.parametrize("actuator", [{"delay": 0.25, "offset": 0.3},
                                      {"delay": 0.37, "offset": 0.6},
                                      {"delay": 0.0, "offset": 0.42},
                                      {"delay": 0.1, "offset": 0.0}])
def test_other_delays_and_offsets_also_stop_at_the_line(actuator: dict) -> None:
    """Delays that are not multiples of the period too (the grid phase is kept on periods)."""
    ctrl, _, infos = _drive(lambda e: LexMPC("strict", env=e), {"actuator": actuator},
                            "paper-fig3")
    x, jolt = _first_stop(infos)
    assert abs(x - LINE) <= 0.3 and jolt < 0.05
    assert not any(i["red_light_violation"] for i in infos)
    assert ctrl.replans <= 25


def test_identified_estimate_as_compensation() -> None:
    """The loop of Sec. VI: log, identify (12), compensate with the estimate."""
    est = identify(simulate_log("paper-fig3", "strict", "paper", noise_std=0.05, seed=3))
    _, _, infos = _drive(lambda e: LexMPC("strict", env=e, compensation=est),
                         {"actuator": "paper"}, "paper-fig3")
    x, jolt = _first_stop(infos)
    assert abs(x - LINE) <= 0.3 and jolt < 0.1


@pytest.mark.parametrize("factory", [
    lambda e, c: WeightedMPC(env=e, compensation=c),
    lambda e, c: DefensiveMPC(env=e, compensation=c),
], ids=["weighted", "defensive"])
def test_weighted_and_defensive_mpc_compensate_too(factory) -> None:
    _, _, comp = _drive(lambda e: factory(e, "auto"), {"actuator": "paper"}, "paper-fig3")
    _, _, raw = _drive(lambda e: factory(e, None), {"actuator": "paper"}, "paper-fig3")
    xc, jc = _first_stop(comp)
    assert abs(xc - LINE) <= 0.3 and jc < 0.05
    assert not any(i["red_light_violation"] for i in comp)
    try:
        xr, jr = _first_stop(raw)
    except AssertionError:  # never stopped: it ran the light
        assert any(i["red_light_violation"] for i in raw)
    else:
        assert abs(xr - LINE) > abs(xc - LINE) and jr > jc


# ------------------------------------------------------------------ nothing changes when ideal
@pytest.mark.parametrize("scenario, config", [
    ("paper-fig4", {}),
    (None, {"obstacles": {"rate": 0.05}, "time_limit": 40.0}),
])
def test_ideal_actuator_actions_are_bit_identical(scenario: str | None, config: dict) -> None:
    runs = [
        _drive(lambda e, c=c: LexMPC("strict", env=e, compensation=c), config, scenario, seed=1)[1]
        for c in (None, "auto", {"delay": 0.0, "offset": 0.0})
    ]
    for actions in runs[1:]:
        assert actions.shape == runs[0].shape
        assert np.array_equal(actions, runs[0])
    ctrl = LexMPC("strict", env=gym.make("BusDecel-v0"))
    assert ctrl.compensation == "auto" and ctrl._predictor is None


# ------------------------------------------------------------------ the predictor is exact
QUIET = {"obstacles": {"rate": 0.0}, "lead_vehicles": {"probability": 0.0},
         "lights": {"per_km": 0.0}, "pedestrians": {"per_km": 0.0}, "bus_stops": {"per_km": 0.0},
         "route_length": 60.0, "passengers": None}


@settings(max_examples=30, deadline=None)
@given(
    steps=st.integers(1, 3),
    offset=st.sampled_from([0.0, 0.2, 0.42, 0.8]),
    v0=st.floats(0.0, 11.0),
    jerks=st.lists(st.floats(-1.0, 1.0), min_size=25, max_size=25),
)
@example(steps=2, offset=0.42, v0=0.5, jerks=[-0.5] * 4 + [0.3] * 21)  # stops, then starts
@example(steps=3, offset=0.0, v0=11.0, jerks=[1.0] * 25)  # max traction, then top speed
@example(steps=2, offset=0.0, v0=5e-4, jerks=[0.0] * 25)  # the env's standstill hold
def test_prediction_over_the_delay_matches_the_env(steps: int, offset: float, v0: float,
                                                   jerks: list[float]) -> None:
    """Random states and jerk histories (stops and starts from rest included): the observation
    the predictor makes for t + delay is the env's at t + delay, whatever is commanded
    meanwhile (float32 observations: 2e-4 in m, m/s, m/s^2)."""
    dt = 0.1
    delay = steps * dt
    config = dict(QUIET, actuator={"delay": delay, "offset": offset},
                  initial_speed_ratio=v0 / 11.11)
    env = gym.make("BusDecel-v0", config=config)
    base = env.unwrapped
    lim = base.limits
    pred = ActuatorPredictor(ActuatorCompensation(delay, offset), dt, base.observation_fields,
                             (-lim.max_brake_decel, lim.max_traction_accel),
                             top_speed=lim.top_speed, standstill_speed=lim.standstill_speed)
    view = base.observation_view
    obs, _ = env.reset(seed=0)
    history = [obs]
    for u in jerks:
        obs, _, term, trunc, _ = env.step(np.array([u], dtype=np.float32))
        history.append(obs)
        if term or trunc:
            break
    for k in range(len(history) - steps):
        p = view.decode(pred.predict(history[k]))
        actual = view.decode(history[k + steps])
        for key in ("speed", "accel", "position", "stop_distance"):
            assert p[key] == pytest.approx(actual[key], abs=2e-4), key
    env.close()


# ------------------------------------------------------------------ the option
def test_compensation_option_values() -> None:
    ideal = gym.make("BusDecel-v0")
    paper = gym.make("BusDecel-v0", config={"actuator": "paper"})
    assert resolve_compensation("auto", ideal) is None
    assert resolve_compensation("auto", None) is None
    assert resolve_compensation(None, paper) is None
    assert resolve_compensation("off", paper) is None
    assert resolve_compensation("auto", paper) == ActuatorCompensation(0.2, 0.42)
    assert resolve_compensation({"delay": 0.3}, None) == ActuatorCompensation(0.3, 0.0)
    assert resolve_compensation((0.1, 0.2), None) == ActuatorCompensation(0.1, 0.2)
    assert resolve_compensation(ActuatorModel(0.2, 0.42)) == ActuatorCompensation(0.2, 0.42)
    for bad, match in [("sometimes", "compensation must be"), ({"lag": 0.2}, "lag"),
                       ((0.2,), "pair"), ({"delay": -0.1}, "delay"),
                       ({"offset": float("nan")}, "offset"), (3.0, "compensation must be")]:
        with pytest.raises(ValueError, match=match):
            resolve_compensation(bad, paper)
    with pytest.raises(ValueError, match="compensation must be"):
        LexMPC("strict", compensation="sometimes")  # also without an env
    for ctrl in (LexMPC("strict", env=paper, compensation=(0.1, 0.1)),
                 WeightedMPC(env=paper, compensation=(0.1, 0.1)),
                 DefensiveMPC(env=paper, compensation=(0.1, 0.1))):
        assert ctrl._predictor is not None
        assert ctrl._predictor.compensation == ActuatorCompensation(0.1, 0.1)
