"""Tests of bus_env.passengers: LIP balance, recovery steps, falls, numerics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lexbus.bus_env.params import BusParams
from lexbus.bus_env.passengers import PassengerConfig, PassengerPopulation, PassengerReport

Segment = tuple[float, float, float]


def ramp(duration: float, a_from: float, a_to: float) -> Segment:
    """A segment going linearly from a_from to a_to (a jump if duration is 0)."""
    return (duration, a_from, (a_to - a_from) / duration if duration > 0 else 0.0)


def profile(a_hold: float, ramp_time: float, hold: float, release: float | None = None,
            lead: float = 0.5, tail: float = 3.0) -> list[Segment]:
    """Rest, ramp to a_hold, hold, ramp back to 0 (over ``release``, default ramp_time), rest."""
    release = ramp_time if release is None else release
    segs = [(lead, 0.0, 0.0)]
    if ramp_time > 0:
        segs.append(ramp(ramp_time, 0.0, a_hold))
    segs.append((hold, a_hold, 0.0))
    if release > 0:
        segs.append(ramp(release, a_hold, 0.0))
    segs.append((tail, 0.0, 0.0))
    return segs


def cut(segments: list[Segment], dt: float) -> list[list[Segment]]:
    """Cut a piecewise-linear history into env steps of dt (each a list of segments)."""
    steps: list[list[Segment]] = []
    current: list[Segment] = []
    room = dt
    for dur, a0, jerk in segments:
        t = 0.0
        if dur == 0.0:
            continue
        while dur - t > 1e-12:
            take = min(room, dur - t)
            current.append((take, a0 + jerk * t, jerk))
            t += take
            room -= take
            if room < 1e-12:
                steps.append(current)
                current, room = [], dt
    if current:
        steps.append(current)
    return steps


def run(pop: PassengerPopulation, segments: list[Segment], dt: float = 0.1
        ) -> tuple[int, int, float, list[PassengerReport]]:
    """Feed a history; return (steps, falls, min margin, reports)."""
    reports = [pop.step(s) for s in cut(segments, dt)]
    steps = sum(r.new_steps for r in reports)
    falls = sum(r.new_falls for r in reports)
    margin = min(r.min_margin for r in reports)
    return steps, falls, margin, reports


def population(seed: int, config: PassengerConfig | None = None) -> PassengerPopulation:
    pop = PassengerPopulation(config or PassengerConfig())
    pop.reset(np.random.default_rng(seed))
    return pop


FIG2 = profile(-1.23, 1.0, 8.0)


# 1 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_nominal_holds_1p1_after_slow_ramp(sign: float) -> None:
    pop = PassengerPopulation.nominal()
    p = BusParams()
    assert 1.1 < p.ankle_accel_limit  # within s*g/h: held with the ankles alone
    steps, falls, margin, _ = run(pop, profile(sign * 1.1, 3.0, 10.0))
    assert (steps, falls) == (0, 0)
    assert margin > 0.0
    assert pop.total_steps == 0 and pop.total_falls == 0


def test_nominal_without_lean_is_the_paper_threshold() -> None:
    """With leaning disabled, the steady limit is s*g/h (Sec. II): 1.15 held, 1.21 not."""
    held = PassengerPopulation.nominal(max_lean_range=(0.0, 0.0))
    assert run(held, profile(-1.15, 4.0, 10.0))[:2] == (0, 0)
    lost = PassengerPopulation.nominal(max_lean_range=(0.0, 0.0))
    assert run(lost, profile(-1.21, 4.0, 10.0))[0] >= 1


# 2 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(8))
def test_fig2_profile_makes_nobody_step(seed: int) -> None:
    pop = population(seed)
    assert pop.count == 20 and 0 < pop.holds_handle.sum() < 20
    steps, falls, margin, _ = run(pop, FIG2)
    assert (steps, falls) == (0, 0)
    assert margin > 0.0


def test_fig2_nominal_passenger_and_fast_changes_are_not_held() -> None:
    assert run(PassengerPopulation.nominal(), FIG2)[:2] == (0, 0)
    # the same -1.23 m/s^2 reached instantly or in 0.3 s needs a recovery step
    assert run(PassengerPopulation.nominal(), profile(-1.23, 0.0, 8.0, release=1.0))[0] >= 1
    assert run(PassengerPopulation.nominal(), profile(-1.23, 0.3, 8.0, release=1.0))[0] >= 1


# 3 ---------------------------------------------------------------------------------------
def test_instant_emergency_brake_makes_nominal_step_or_fall() -> None:
    pop = PassengerPopulation.nominal()
    steps, falls, margin, _ = run(pop, profile(-3.7, 0.0, 3.0, release=0.0))
    assert steps + falls >= 1
    assert steps >= 1  # a fall is always preceded by a recovery attempt
    assert margin < 0.0


def test_handle_helps() -> None:
    """At -2.5 m/s^2 after a slow ramp a handle holder stays balanced, a non-holder does not."""
    free = PassengerPopulation.nominal()
    held = PassengerPopulation.nominal(handle_accel=1.5)
    hist = profile(-2.5, 4.0, 4.0, release=4.0)
    assert sum(run(free, hist)[:2]) >= 1
    assert run(held, hist)[:2] == (0, 0)


# 4 ---------------------------------------------------------------------------------------
def events(seed: int, a_hold: float, ramp_time: float) -> int:
    steps, falls, _, _ = run(population(seed), profile(-a_hold, ramp_time, 3.0), dt=0.1)
    return steps + falls


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), a=st.floats(0.5, 4.0), extra=st.floats(0.0, 1.5),
       ramp_time=st.floats(0.0, 2.0), faster=st.floats(0.0, 1.0))
def test_monotone_in_deceleration_and_ramp_rate(seed: int, a: float, extra: float,
                                                ramp_time: float, faster: float) -> None:
    """A harder or a clearly faster onset never helps (>= as many steps and falls).

    "Clearly": the faster ramp is at least 0.2 s shorter, the scale of the reaction delay
    (0.1-0.2 s) and of a recovery step. Below it the outcome is not monotone, and need not be
    for a model with discrete recovery steps: a step triggered at once can land better than
    one triggered a few hundredths of a second later (found by hypothesis: seed 70 at
    3.41 m/s^2 held 3 s gives 36 steps and falls for an instant onset, 37 for a 0.031 s ramp;
    16 and 17 of the 20 passengers fall).
    """
    base = events(seed, a, ramp_time)
    assert events(seed, a + extra, ramp_time) >= base
    if ramp_time * (1.0 - faster) >= 0.2:
        assert events(seed, a, ramp_time * faster) >= base


# 5 ---------------------------------------------------------------------------------------
HISTORY = [
    (0.37, 0.0, 0.0), ramp(0.8, 0.0, -1.6), (1.13, -1.6, 0.0), ramp(0.0, -1.6, -3.2),
    (0.61, -3.2, 0.0), ramp(1.7, -3.2, -0.9), (0.29, -0.9, 0.0), ramp(0.0, -0.9, 0.0),
    (1.5, 0.0, 0.0), ramp(0.4, 0.0, 1.4), (2.0, 1.4, 0.0), ramp(0.0, 1.4, 0.0), (2.0, 0.0, 0.0),
]


@pytest.mark.parametrize("seed", [3, 11])
def test_independent_of_control_period(seed: int) -> None:
    results = []
    for dt in (0.02, 0.05, 0.1, 0.25, 0.033):
        pop = population(seed)
        steps, falls, margin, _ = run(pop, HISTORY, dt)
        results.append((steps, falls, margin, pop.margins, pop.fallen))
    ref = results[0]
    assert ref[0] >= 1  # the history is strong enough to matter
    for steps, falls, margin, margins, fallen in results[1:]:
        assert (steps, falls) == ref[:2]
        assert margin == pytest.approx(ref[2], abs=1e-6)
        np.testing.assert_allclose(margins, ref[3], atol=1e-6)
        np.testing.assert_array_equal(fallen, ref[4])


# 6 ---------------------------------------------------------------------------------------
def test_stop_jolt_is_felt() -> None:
    # a strong leaner braking at -2 m/s^2: the jolt of stopping (a jumps to 0) needs a step,
    # releasing the brake over 1 s does not
    lean = {"max_lean_range": (0.12, 0.12)}
    brake = [(0.5, 0.0, 0.0), ramp(4.0, 0.0, -2.0), (4.0, -2.0, 0.0)]
    jolt = PassengerPopulation.nominal(**lean)
    assert run(jolt, brake)[:2] == (0, 0)
    steps, falls, margin, _ = run(jolt, [ramp(0.0, -2.0, 0.0), (3.0, 0.0, 0.0)])
    assert steps >= 1 and margin < 0.0
    smooth = PassengerPopulation.nominal(**lean)
    run(smooth, brake)
    assert run(smooth, [ramp(1.0, -2.0, 0.0), (3.0, 0.0, 0.0)])[:2] == (0, 0)
    # a moderate jolt: the margin drops when the acceleration jumps, not just later
    pop = PassengerPopulation.nominal()
    before = run(pop, [(0.5, 0.0, 0.0), ramp(3.0, 0.0, -1.0), (4.0, -1.0, 0.0)])[2]
    after = run(pop, [ramp(0.0, -1.0, 0.0), (0.3, 0.0, 0.0)])[2]
    assert after < before - 0.1


def test_stepping_twice_and_fallen_stay_fallen() -> None:
    # two separate jolts: two recovery steps, no fall (balanced again after each)
    pop = PassengerPopulation.nominal()
    hist = [(0.5, 0.0, 0.0), (0.3, -1.6, 0.0), (4.0, 0.0, 0.0), (0.3, -1.6, 0.0), (4.0, 0.0, 0.0)]
    assert run(pop, hist)[:2] == (2, 0)
    # a sustained emergency brake: the non-holder falls once and stays fallen
    pop = PassengerPopulation.nominal()
    steps, falls, _, reports = run(pop, profile(-3.7, 0.0, 5.0, release=0.0))
    assert falls == 1 and pop.fallen.all() and pop.total_falls == 1
    assert reports[-1].min_margin == -1.0
    assert run(pop, profile(-3.7, 0.0, 3.0))[:2] == (0, 0)
    assert pop.total_falls == 1 and pop.total_steps == steps


# 7 ---------------------------------------------------------------------------------------
def test_same_seed_same_population_and_results() -> None:
    a, b, c = population(42), population(42), population(43)
    for name in ("com_height", "foot_half_length", "reaction_delay", "max_lean", "lean_rate",
                 "cop_lag", "handle_accel", "holds_handle", "step_reach", "step_duration"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.com_height, c.com_height)
    ra, rb = run(a, HISTORY)[3], run(b, HISTORY)[3]
    assert ra == rb
    np.testing.assert_array_equal(a.margins, b.margins)
    # reset with the same generator state reproduces it
    a.reset(np.random.default_rng(42))
    assert run(a, HISTORY)[3] == rb


@pytest.mark.parametrize("field,value", [
    ("count", -1), ("count", 2.5), ("handle_share", 1.5), ("handle_share", math.nan),
    ("com_height_range", (1.2, 1.0)), ("foot_half_length_range", (0.0, 0.1)),
    ("reaction_delay_range", (-0.1, 0.1)), ("lean_rate_range", (0.1,)),
    ("handle_accel_range", (1.0, math.inf)), ("substep", 0.0), ("substep", 0.5),
    ("swing_time", 2.0), ("feedback_gain", -1.0), ("step_reach_range", "far"),
])
def test_bad_config_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        PassengerConfig(**{field: value})  # type: ignore[arg-type]


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="cop_lag_range"):
        PassengerPopulation(PassengerConfig(cop_lag_range=(0.03, 0.4)))
    pop = population(0)
    with pytest.raises(ValueError, match="segment"):
        pop.step([(0.1, math.nan, 0.0)])
    with pytest.raises(ValueError, match="segment"):
        pop.step([(-0.1, 0.0, 0.0)])
    with pytest.raises(ValueError, match="rng"):
        pop.reset(42)  # type: ignore[arg-type]


def test_rest_is_quiescent_and_balanced() -> None:
    pop = population(5)
    r = pop.step([(0.1, 0.0, 0.0)])
    assert r == PassengerReport(0, 0, 1.0)
    np.testing.assert_array_equal(pop.margins, np.ones(20))
    # after braking and coming back to rest, the population settles back to quiescence
    run(pop, FIG2 + [(20.0, 0.0, 0.0)])
    assert pop.step([(0.1, 0.0, 0.0)]).min_margin == pytest.approx(1.0, abs=1e-5)


# 8 ---------------------------------------------------------------------------------------
def _random_history(rng: np.random.Generator, duration: float) -> list[Segment]:
    """Jumps, ramps, emergency holds and rests: saturations, steps, touch-downs and falls."""
    segs: list[Segment] = []
    t, a = 0.0, 0.0
    while t < duration:
        dur = float(rng.uniform(0.01, 2.0) if rng.random() < 0.6 else rng.uniform(0.0, 0.3))
        kind = rng.integers(4)
        if kind == 0:
            a = float(rng.choice([-3.7, -2.5, -1.6, -1.23, 0.0, 1.4]))
            segs.append((dur, a, 0.0))
        elif kind == 1:
            jerk = float(rng.uniform(-8.0, 8.0))
            segs.append((dur, a, jerk))
            a += jerk * dur
        elif kind == 2:
            a = 0.0
            segs.append((dur, 0.0, 0.0))
        else:
            a = float(rng.uniform(-4.5, 2.0))
            segs.append((dur, a, 0.0))
        t += dur
    return segs


@pytest.mark.parametrize("seed", range(6))
def test_fast_paths_match_the_substep_loop(seed: int) -> None:
    """Batched and event-to-event propagation give the plain substep-by-substep loop's results."""
    rng = np.random.default_rng(1000 + seed)
    hist = _random_history(rng, 15.0)
    dt = (0.1, 0.05, 0.25, 0.033, 1.0, 0.1)[seed]
    fast, slow = population(seed), population(seed)

    def loop_only(vec: np.ndarray, m: int) -> PassengerReport:
        return slow._advance_loop(vec[0, 3:3 + m].copy(), vec[:, 3 + m:].copy())

    slow._advance_batch = loop_only  # type: ignore[method-assign]
    slow._advance_events = (  # type: ignore[method-assign]
        lambda abar, cstar, sel, mmin: slow._advance_loop(abar, cstar))
    events = 0
    for s in cut(hist, dt):
        rf, rs = fast.step(s), slow.step(s)
        assert (rf.new_steps, rf.new_falls) == (rs.new_steps, rs.new_falls)
        assert rf.min_margin == pytest.approx(rs.min_margin, abs=1e-9)
        events += rs.new_steps + rs.new_falls
    assert events >= 1
    np.testing.assert_allclose(fast.margins, slow.margins, atol=1e-9)
    np.testing.assert_array_equal(fast.fallen, slow.fallen)
    np.testing.assert_array_equal(fast.stepping, slow.stepping)
    assert (fast.total_steps, fast.total_falls) == (slow.total_steps, slow.total_falls)
