"""The emergency-braking study (evaluation/study.py): profiles stop where they must, the
passengers meet each profile alike, and the CLI writes its table and figure."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lexbus.bus_env.params import BusParams
from lexbus.bus_env.passengers import PassengerConfig
from lexbus.evaluation import study

P = BusParams()


def travelled(segments: study.Segments, v0: float) -> tuple[float, float]:
    """(distance m, final speed m/s) over the segments (exact for constant jerk)."""
    x, v = 0.0, v0
    for d, a0, j in segments:
        x += v * d + a0 * d * d / 2 + j * d**3 / 6
        v += a0 * d + j * d * d / 2
    return x, v


@settings(max_examples=100, deadline=None)
@given(st.floats(3.0, 15.0), st.floats(10.0, 80.0))
def test_constant_deceleration_stops_exactly_at_the_obstacle(v0: float, d: float) -> None:
    x, v = travelled(study.constant_segments(v0, d), v0)
    assert x == pytest.approx(d, rel=1e-9) and abs(v) < 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(3.0, 15.0), st.floats(15.0, 80.0), st.floats(1.0, 10.0))
def test_jerk_limited_ramp_stops_exactly_at_the_obstacle(v0: float, d: float, j: float) -> None:
    try:
        segs = study.ramp_segments(v0, d, j)
    except ValueError:
        assert v0 * math.sqrt(2 * v0 / j) * 2 / 3 > d - 1e-6  # not even a pure ramp stops in d
        return
    x, v = travelled(segs, v0)
    assert x == pytest.approx(d, rel=1e-7, abs=1e-6) and abs(v) < 1e-6
    assert all(jj >= -j - 1e-12 for _, _, jj in segs)


def test_fig4_plan_brakes_to_a_stop_at_six_seconds_on_the_obstacle() -> None:
    planners = study.default_planners(P)
    plan = planners["lexp10"](speed=11.11, accel=0.0, desired_speed=11.11, obstacle=30.0)
    segs = study.plan_segments(plan.times, plan.accel, 11.11)
    x, v = travelled(segs, 11.11)
    assert sum(d for d, _, _ in segs) == pytest.approx(6.0, abs=1e-6)  # Fig. 4: stop at t = 6
    assert x == pytest.approx(30.0, abs=1e-6) and abs(v) < 1e-6


def test_plan_segments_cut_at_the_stop() -> None:
    # a_0..a_2 = -2, -2, -2 over 1 s intervals from 3 m/s: the bus stops at t = 1.5 s
    segs = study.plan_segments(np.array([0.0, 1.0, 2.0]), np.array([-2.0, -2.0, -2.0]), 3.0)
    assert sum(d for d, _, _ in segs) == pytest.approx(1.5)


def test_study_is_paired_and_reports_confidence_intervals(tmp_path: Path) -> None:
    s = study.StudySettings(distances=(30.0,), populations=3, count=4)
    case = study.run_case("d = 30 m", 30.0, PassengerConfig(count=4), s, P,
                          study.default_planners(P))
    assert set(case.falls) == set(study.PROFILES)
    for name in study.PROFILES:
        assert len(case.falls[name]) == 3 and all(0 <= f <= 4 for f in case.falls[name])
    row = case.summary()
    m, h = row["falls_lexp10_minus_qp11"]
    assert math.isfinite(m) and h >= 0
    # the same population meets every profile: the same population and profile, the same outcome
    pops = study.populations(PassengerConfig(count=4), P, 2, 0)
    again = study.populations(PassengerConfig(count=4), P, 2, 0)
    segs = study.constant_segments(11.11, 30.0)
    assert [study.passenger_outcome(segs, p, s) for p in pops] == \
        [study.passenger_outcome(segs, p, s) for p in again]


def test_gentle_braking_throws_nobody_and_harsh_braking_throws_many() -> None:
    s = study.StudySettings(populations=2, count=10)
    gentle, harsh = (study.constant_segments(11.11, d) for d in (120.0, 16.0))  # 0.51, 3.9 m/s²
    for pop in study.populations(PassengerConfig(count=10), P, 2, 0):
        assert study.passenger_outcome(gentle, pop, s) == (0, 0)
    falls = [study.passenger_outcome(harsh, pop, s)[1]
             for pop in study.populations(PassengerConfig(count=10), P, 2, 0)]
    assert sum(falls) > 0


def test_mean_ci_matches_student_t() -> None:
    m, h = study.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.303 * 1.0 / math.sqrt(3))


def test_cli_writes_table_json_and_figure(tmp_path: Path) -> None:
    out = tmp_path / "study"
    assert study.main(["emergency", "--populations", "2", "--count", "2", "--distances", "30",
                       "--out", str(out), "--no-progress"]) == 0
    assert {p.name for p in out.iterdir()} == {"study.json", "study.md", "study.png"}
    assert "lexp10 - qp11" in (out / "study.md").read_text()
