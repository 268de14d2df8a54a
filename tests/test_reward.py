"""The reward and cost of both envs (``bus_env.reward``) and the acceleration excess
(``bus_env.excess``) they integrate."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lexbus.bus_env.env import BusDecelEnv
from lexbus.bus_env.excess import accel_excess, combined_excess, limit_excess
from lexbus.bus_env.reward import NO_TERMS, RewardTerms, RewardWeights, StepReward, step_cost
from lexbus.bus_env.traffic import BusTrafficEnv

weights = st.builds(RewardWeights, **{f: st.floats(0.0, 100.0) for f in RewardTerms._fields})


def test_weights_name_the_terms_and_are_both_envs_defaults() -> None:
    assert tuple(RewardWeights().as_dict()) == RewardTerms._fields
    assert BusDecelEnv.default_config()["reward"] == RewardWeights().as_dict()
    assert BusTrafficEnv.default_config()["reward"] == RewardWeights().as_dict()
    assert StepReward(RewardWeights(), 0.1, 19000.0).weighted(NO_TERMS) == 0.0


@settings(max_examples=200, deadline=None)
@given(w=weights, dt=st.floats(0.01, 1.0), v_des=st.floats(0.5, 20.0),
       dx=st.floats(0.0, 20.0), u=st.floats(-1.0, 1.0), c_area=st.floats(0.0, 5.0),
       s_area=st.floats(0.0, 5.0), steps=st.integers(0, 5), falls=st.integers(0, 5),
       collision=st.booleans(), impact=st.floats(0.0, 15.0), red=st.booleans(),
       missed=st.booleans(), arrived=st.booleans())
def test_total_is_the_weighted_sum_of_the_terms(w: RewardWeights, dt: float, v_des: float,
                                               dx: float, u: float, c_area: float,
                                               s_area: float, steps: int, falls: int,
                                               collision: bool, impact: float, red: bool,
                                               missed: bool, arrived: bool) -> None:
    r = StepReward(w, dt, 19000.0)
    args = (v_des, dx, u, c_area, s_area, steps, falls, collision, impact, red, missed, arrived)
    terms = r.terms(*args)
    assert r.total(*args) == pytest.approx(r.weighted(terms), rel=1e-12, abs=1e-9)
    vbar = dx / dt
    assert terms.progress == pytest.approx(dt * min(vbar, v_des) / v_des)
    assert terms.overspeed <= 0.0 and (terms.overspeed < 0.0) == (vbar > v_des)
    assert terms.collision_energy == pytest.approx(
        -0.5 * 19000.0 * impact**2 * 1e-6 if collision else 0.0)
    assert (terms.red_light, terms.missed_stop, terms.arrival) == (-float(red), -float(missed),
                                                                   float(arrived))


def test_progress_is_one_per_second_at_the_desired_speed() -> None:
    r = StepReward(RewardWeights(), 0.1, 19000.0)
    assert r.total(10.0, 1.0, 0.0, 0.0, 0.0, 0, 0, False, 0.0, False, False, False) == \
        pytest.approx(0.1)
    assert r.terms(10.0, 1.5, 0.0, 0.0, 0.0, 0, 0, False, 0.0, False, False, False
                   ).overspeed == pytest.approx(-0.05)


def test_cost_counts_safety_violations() -> None:
    assert step_cost(0, 0.0, False, False) == 0.0
    assert step_cost(2, 0.05, True, True) == 5.0
    assert step_cost(0, 0.0, True) == 1.0


def test_limit_excess_checks_the_safety_limit_only_above_the_comfort_limit() -> None:
    ramp = [(1.0, 0.0, -5.0)]  # 0 -> -5 m/s^2 in 1 s
    comfort, safety = limit_excess(ramp, 1.23, 3.7)
    assert comfort == accel_excess(ramp, 1.23) and safety == accel_excess(ramp, 3.7)
    assert safety[0] == pytest.approx(1.3) and safety[1] == pytest.approx(1.3 / 5.0)
    assert limit_excess([(1.0, 0.0, -1.0)], 1.23, 3.7) == ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_combined_excess_on_a_straight_is_the_longitudinal_one() -> None:
    ramp = [(1.0, 0.0, -3.0)]
    peak, above, area, lat = combined_excess(ramp, 0.0, 10.0, lambda s: 0.0, 1.23, samples=64)
    exact = accel_excess(ramp, 1.23)
    assert lat == 0.0 and peak == pytest.approx(exact[0])
    assert above == pytest.approx(exact[1], rel=1e-3) and area == pytest.approx(exact[2], rel=1e-3)
    # a curve of radius 50 m at 10 m/s: 2 m/s^2 sideways, above a_c all along
    _, above, area, lat = combined_excess([(1.0, 0.0, 0.0)], 0.0, 10.0, lambda s: 0.02, 1.23)
    assert lat == pytest.approx(2.0) and above == pytest.approx(1.0)
    assert area == pytest.approx(2.0 - 1.23)
    assert math.isfinite(area)
