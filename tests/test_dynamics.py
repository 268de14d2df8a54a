"""The bus's longitudinal dynamics: exact, never backwards, saturating, delayed exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lexbus.bus_env.dynamics import (
    ActuatorModel,
    LongitudinalDynamics,
    PhysicalLimits,
    actuator_preset,
    first_zero,
    make_actuator,
    time_at_position,
)

LIM = PhysicalLimits()
IDEAL = ActuatorModel()


def make(dt: float = 0.1, actuator: ActuatorModel = IDEAL, limits: PhysicalLimits = LIM,
         v: float = 10.0, a: float = 0.0, rng: np.random.Generator | None = None
         ) -> LongitudinalDynamics:
    d = LongitudinalDynamics(limits, actuator, dt)
    d.reset(0.0, v, a, rng)
    return d


def matrix_step(x: float, v: float, a: float, j: float, T: float) -> np.ndarray:
    """The appendix's eq. (13), written as the matrix recursion."""
    A = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    B = np.array([T**3 / 6.0, T * T / 2.0, T])
    return A @ np.array([x, v, a]) + B * j


def segments_continuous(segments: list[tuple[float, float, float]]) -> bool:
    for (d0, a0, j0), (_, a1, _) in zip(segments, segments[1:], strict=False):
        if not math.isclose(a0 + j0 * d0, a1, abs_tol=1e-12):
            return False
    return True


# ------------------------------------------------------------------ closed form
@settings(max_examples=200, deadline=None)
@given(v=st.floats(0.5, 13.0), a=st.floats(-6.0, 1.4), j=st.floats(-10.0, 10.0),
       dt=st.floats(0.01, 1.0))
def test_one_step_matches_eq13_and_eq15(v: float, a: float, j: float, dt: float) -> None:
    a1 = a + j * dt
    assume(-LIM.max_brake_decel < a1 < LIM.max_traction_accel)
    # no stop and no top speed inside the step (v is a quadratic in t)
    ts = np.linspace(0.0, dt, 201)
    vs = v + a * ts + 0.5 * j * ts * ts
    assume(vs.min() > 1e-6 and vs.max() < LIM.top_speed - 1e-6)
    assume(first_zero(v, a, j, dt) == math.inf)
    d = make(dt, v=v, a=a)
    segs = d.step(j)
    assert segs == [(dt, a, j)]
    x_m, v_m, a_m = matrix_step(0.0, v, a, j, dt)
    assert d.position == pytest.approx(x_m, rel=1e-12, abs=1e-12)
    assert d.speed == pytest.approx(v_m, rel=1e-12, abs=1e-12)
    assert d.accel == pytest.approx(a_m, rel=1e-12, abs=1e-12)
    # the paper's acceleration parameterisation (15)
    assert d.position == pytest.approx(v * dt + dt * dt / 3 * a + dt * dt / 6 * a1, rel=1e-12)
    assert d.speed == pytest.approx(v + dt / 2 * (a + a1), rel=1e-12)


@settings(max_examples=50, deadline=None)
@given(jerks=st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12))
def test_control_period_does_not_change_the_motion(jerks: list[float]) -> None:
    """Ten 0.1 s steps of the same jerk equal one 1 s step (exact composition)."""
    fine = make(0.1, v=8.0)
    coarse = make(1.0, v=8.0)
    for j in jerks:
        for _ in range(10):
            fine.step(j)
        coarse.step(j)
        assert fine.position == pytest.approx(coarse.position, rel=1e-10, abs=1e-9)
        assert fine.speed == pytest.approx(coarse.speed, rel=1e-10, abs=1e-9)
        assert fine.accel == pytest.approx(coarse.accel, rel=1e-10, abs=1e-9)


# ------------------------------------------------------------------ the stop
@settings(max_examples=100, deadline=None)
@given(v0=st.floats(0.1, 13.0), decel=st.floats(0.2, 6.5), dt=st.floats(0.02, 0.5))
def test_constant_deceleration_stops_exactly_at_v2_over_2a(v0: float, decel: float,
                                                         dt: float) -> None:
    d = make(dt, v=v0, a=-decel)
    t_stop = v0 / decel
    n = int(t_stop / dt) + 3
    for _ in range(n):
        d.step(0.0)
        assert d.speed >= 0.0
    assert d.at_rest and d.speed == 0.0 and d.accel == 0.0
    assert d.position == pytest.approx(v0 * v0 / (2.0 * decel), rel=1e-12)


@settings(max_examples=100, deadline=None)
@given(v0=st.floats(0.1, 6.0), jerk=st.floats(-10.0, -0.5), dt=st.floats(0.02, 0.5))
def test_constant_jerk_from_zero_accel_stops_exactly(v0: float, jerk: float, dt: float) -> None:
    t_stop = math.sqrt(-2.0 * v0 / jerk)
    assume(-jerk * t_stop < LIM.max_brake_decel)  # no saturation before the stop
    d = make(dt, v=v0)
    for _ in range(int(t_stop / dt) + 3):
        d.step(jerk)
        assert d.speed >= 0.0
    assert d.at_rest and d.accel == 0.0
    assert d.position == pytest.approx(v0 * t_stop + jerk * t_stop**3 / 6.0, rel=1e-11)
    assert d.position == pytest.approx(2.0 / 3.0 * v0 * t_stop, rel=1e-11)


def test_stop_inside_a_step_is_a_jolt_segment_boundary() -> None:
    d = make(0.1, v=0.3, a=-2.0)  # stops after 0.15 s
    d.step(0.0)
    segs = d.step(0.0)
    assert segs[0] == (pytest.approx(0.05), -2.0, 0.0)
    assert segs[1] == (pytest.approx(0.05), 0.0, 0.0)  # acceleration jumped from -2 to 0
    assert sum(s[0] for s in segs) == pytest.approx(0.1)
    assert d.rest_time == pytest.approx(0.05)
    assert d.position == pytest.approx(0.3**2 / 4.0)


def test_at_rest_non_positive_command_stays_and_positive_jerk_starts() -> None:
    d = make(0.1, v=0.0)
    for j in (0.0, -5.0, -10.0, 0.0):
        assert d.step(j) == [(0.1, 0.0, 0.0)]
        assert (d.position, d.speed, d.accel, d.at_rest) == (0.0, 0.0, 0.0, True)
    d.step(2.0)
    assert not d.at_rest
    assert d.speed == pytest.approx(2.0 * 0.1**2 / 2.0)
    assert d.accel == pytest.approx(0.2)
    assert d.position == pytest.approx(2.0 * 0.1**3 / 6.0)


@settings(max_examples=60, deadline=None)
@given(jerks=st.lists(st.floats(-10.0, 10.0), min_size=5, max_size=60),
       v0=st.floats(0.0, 13.0), dt=st.floats(0.01, 0.5))
def test_never_rolls_backwards(jerks: list[float], v0: float, dt: float) -> None:
    d = make(dt, v=v0)
    x = d.position
    for j in jerks:
        segs = d.step(j)
        assert d.speed >= 0.0
        assert d.position >= x
        assert -LIM.max_brake_decel <= d.accel <= LIM.max_traction_accel
        assert d.speed <= LIM.top_speed
        assert sum(s[0] for s in segs) == pytest.approx(dt, rel=1e-12)
        x = d.position


# ------------------------------------------------------------------ saturation
def test_traction_limit_saturates_exactly() -> None:
    d = make(1.0, v=1.0)
    segs = d.step(10.0)
    assert segs == [(pytest.approx(0.15), 0.0, 10.0), (pytest.approx(0.85), 1.5, 0.0)]
    assert d.accel == 1.5
    t1 = 0.15
    x1, v1 = 1.0 * t1 + 10.0 * t1**3 / 6.0, 1.0 + 10.0 * t1**2 / 2.0
    t2 = 0.85
    assert d.position == pytest.approx(x1 + v1 * t2 + 0.75 * t2 * t2, rel=1e-12)
    assert d.speed == pytest.approx(v1 + 1.5 * t2, rel=1e-12)


def test_brake_limit_saturates_exactly() -> None:
    d = make(0.2, v=12.0, a=-6.0)
    segs = d.step(-10.0)
    assert segs == [(pytest.approx(0.05), -6.0, -10.0), (pytest.approx(0.15), -6.5, 0.0)]
    assert d.accel == -6.5
    assert d.speed == pytest.approx(12.0 - 6.0 * 0.05 - 5.0 * 0.05**2 - 6.5 * 0.15, rel=1e-12)
    d.step(-10.0)
    assert d.accel == -6.5  # stays at the limit while braking harder is commanded
    d.step(5.0)
    assert d.accel == pytest.approx(-5.5)


def test_top_speed_cuts_the_drive() -> None:
    d = make(1.0, v=LIM.top_speed - 0.5, a=1.0)
    d.step(0.0)
    assert d.speed == LIM.top_speed and d.accel == 0.0
    d.step(5.0)
    assert d.speed == LIM.top_speed and d.accel == 0.0
    d.step(-1.0)
    assert d.speed < LIM.top_speed and d.accel == pytest.approx(-1.0)


def test_physical_jerk_limit_clips_commands() -> None:
    d = make(0.1, v=10.0)
    d.step(50.0)
    assert d.applied_jerk == LIM.max_jerk
    assert d.accel == pytest.approx(LIM.max_jerk * 0.1)


# ------------------------------------------------------------------ actuator
def accel_of_commands(jerks: list[float], dt: float, t: float) -> float:
    """Acceleration of the undelayed, unsaturated plant at time t (piecewise linear)."""
    a = 0.0
    for k, j in enumerate(jerks):
        start = k * dt
        if t <= start:
            break
        a += j * min(dt, t - start)
    return a


@pytest.mark.parametrize("delay", [0.1, 0.2, 0.25, 0.05, 0.37])
def test_delay_shifts_the_response_by_exactly_the_delay(delay: float) -> None:
    dt = 0.1
    rng = np.random.default_rng(1)
    jerks = rng.uniform(-1.0, 1.0, 40).tolist()
    ref = make(dt, v=10.0)
    late = make(dt, actuator=ActuatorModel(delay=delay), v=10.0)
    ref_x = [0.0]
    for j in jerks:
        ref.step(j)
        late.step(j)
        ref_x.append(ref.position)
        t = len(ref_x) - 1
        t = t * dt
        assert late.accel == pytest.approx(accel_of_commands(jerks, dt, t - delay), abs=1e-12)
    # positions: the delayed bus coasts `delay` s at v0, then repeats the reference motion
    t_end = len(jerks) * dt
    assert late.position == pytest.approx(10.0 * delay + position_of_commands(
        jerks, dt, 10.0, t_end - delay), rel=1e-12)


def position_of_commands(jerks: list[float], dt: float, v0: float, t: float) -> float:
    """Position of the undelayed, unsaturated plant at time t, by eq. (13) piece by piece."""
    state = np.array([0.0, v0, 0.0])
    for k, j in enumerate(jerks):
        dur = min(dt, t - k * dt)
        if dur <= 0.0:
            break
        state = matrix_step(*state, j, dur)
    return float(state[0])


def test_delay_segments_split_at_the_delay_instant() -> None:
    d = make(0.1, actuator=ActuatorModel(delay=0.03), v=10.0)
    assert d.step(2.0) == [(pytest.approx(0.03), 0.0, 0.0), (pytest.approx(0.07), 0.0, 2.0)]
    segs = d.step(-1.0)
    assert [s[2] for s in segs] == [2.0, -1.0]
    assert segs_ok(segs)


def segs_ok(segs: list[tuple[float, float, float]]) -> bool:
    return segments_continuous(segs) and sum(s[0] for s in segs) == pytest.approx(0.1)


def test_offset_decelerates_while_moving_and_holds_at_rest() -> None:
    off = 0.42
    d = make(0.1, actuator=ActuatorModel(offset=off), v=4.2)
    assert d.accel == pytest.approx(-off)
    assert d.accel_command == pytest.approx(0.0)
    for _ in range(200):
        d.step(0.0)
    assert d.at_rest and d.position == pytest.approx(4.2**2 / (2 * off), rel=1e-12)
    # from rest the drive must overcome the offset: 1 m/s^3 needs 0.42 s before moving
    for _ in range(4):
        d.step(1.0)
        assert d.at_rest and d.speed == 0.0
    d.step(1.0)
    assert not d.at_rest
    assert d.accel == pytest.approx(0.5 - off)
    assert d.speed == pytest.approx(0.5 * 0.08**2)


def test_paper_preset_and_accel_command() -> None:
    act = actuator_preset("paper")
    assert (act.delay, act.offset, act.noise_std) == (0.2, 0.42, 0.0)
    d = make(0.1, actuator=act, v=10.0)
    d.step(1.0)
    d.step(1.0)
    # commanded: 0.2 m/s^2; applied: nothing yet (0.2 s late), minus the offset
    assert d.accel_command == pytest.approx(0.2)
    assert d.accel == pytest.approx(-0.42)
    d.step(0.0)
    assert d.accel == pytest.approx(-0.42 + 0.1)
    assert d.accel_command == pytest.approx(0.2)


def test_noise_is_seeded_continuous_and_off_by_default() -> None:
    act = ActuatorModel(noise_std=0.2)

    def run(seed: int) -> list[float]:
        d = make(0.1, actuator=act, v=10.0, rng=np.random.default_rng(seed))
        out = []
        for _ in range(50):
            segs = d.step(0.0)
            assert segments_continuous(segs)
            out.append(d.accel)
        return out

    assert run(3) == run(3)
    assert run(3) != run(4)
    assert np.std(run(3)) > 0.05
    with pytest.raises(ValueError, match="rng"):
        make(0.1, actuator=act, v=10.0)


@pytest.mark.parametrize("spec, culprit", [
    ("fast", "fast"), ({"delay": -0.1}, "delay"), ({"lag": 0.1}, "lag"),
    ({"offset": float("nan")}, "offset"), (3, "3"),
])
def test_bad_actuator_specs_name_the_culprit(spec: object, culprit: str) -> None:
    with pytest.raises(ValueError, match=culprit):
        make_actuator(spec)  # type: ignore[arg-type]


@pytest.mark.parametrize("field", ["max_jerk", "max_traction_accel", "max_brake_decel",
                                   "top_speed"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("inf"), "1"])
def test_bad_limits_name_the_culprit(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        PhysicalLimits(**{field: value})  # type: ignore[arg-type]


def test_time_at_position_is_exact() -> None:
    segs = [(0.5, -2.0, 0.0), (0.5, -2.0, 4.0)]
    t, v = time_at_position(0.0, 5.0, segs, 2.0)  # type: ignore[misc]
    # first segment: x = 5t - t^2 = 2 -> t = (5 - sqrt(17))/2
    assert t == pytest.approx((5 - math.sqrt(17)) / 2, rel=1e-12)
    assert v == pytest.approx(5.0 - 2.0 * t, rel=1e-12)
    assert time_at_position(0.0, 5.0, segs, 100.0) is None
