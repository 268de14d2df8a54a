"""Issue 8: actuator logs, identification of delay and offset (eq. (12)), the identify CLI."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401
from lexbus import cli
from lexbus.bus_env.actuator_log import (
    ActuatorLog,
    ActuatorLogger,
    read_actuator_log,
    rest_mask,
    write_actuator_log,
)
from lexbus.controllers.identification import IdentificationSettings, identify, synthetic_log
from lexbus.controllers.mpc import LexMPC
from lexbus.evaluation import identify as identify_cli
from lexbus.evaluation.identify import simulate_log

FAST = IdentificationSettings(bootstrap=0)


# ------------------------------------------------------------------ synthetic logs
@pytest.mark.parametrize("period", [0.02, 0.1])
def test_recovers_the_paper_actuator_from_a_noisy_log(period: float) -> None:
    log = synthetic_log(0.2, 0.42, noise_std=0.05, period=period, seed=1)
    est = identify(log, IdentificationSettings(bootstrap=30))
    assert est.delay == pytest.approx(0.2, abs=0.02)
    assert est.offset == pytest.approx(0.42, abs=0.02)
    # the bootstrap says something sensible: a finite spread, well below the tolerance
    assert 0.0 < est.delay_std < 0.02 and 0.0 < est.offset_std < 0.02
    assert est.delay_ci95[0] <= est.delay_ci95[1]
    # correcting removes most of the raw mismatch
    assert est.residual < 0.25 * est.raw_residual


@settings(max_examples=25, deadline=None)
@given(delay=st.floats(0.0, 0.8), offset=st.floats(0.0, 0.8), seed=st.integers(0, 10_000))
def test_recovers_random_delays_and_offsets(delay: float, offset: float, seed: int) -> None:
    log = synthetic_log(delay, offset, noise_std=0.05, period=0.02, seed=seed)
    est = identify(log, FAST)
    assert est.delay == pytest.approx(delay, abs=0.02)
    assert est.offset == pytest.approx(offset, abs=0.02)


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.23, 0.37, 0.99])
def test_noise_free_delay_below_the_grid_is_exact(delay: float) -> None:
    """Refinement by interpolation: a 0.23 s delay on a 0.1 s grid is found to round-off."""
    est = identify(synthetic_log(delay, 0.3, period=0.1), FAST)
    assert est.delay == pytest.approx(delay, abs=1e-5)
    assert est.offset == pytest.approx(0.3, abs=1e-5)
    assert est.residual < 1e-5
    assert est.grid_delay == pytest.approx(round(delay / 0.1) * 0.1, abs=0.1 + 1e-9)


def test_several_logs_are_fitted_together() -> None:
    logs = [synthetic_log(0.2, 0.42, 0.05, seed=s, duration=6.0) for s in range(3)]
    est = identify(logs, FAST)
    assert est.samples == sum(int((log.time >= 1.0 - 1e-9).sum()) for log in logs)
    assert est.delay == pytest.approx(0.2, abs=0.02)
    assert est.offset == pytest.approx(0.42, abs=0.02)


def test_samples_at_rest_are_left_out() -> None:
    """A bus standing still reads 0 whatever the command: those samples would bias the median."""
    log = synthetic_log(0.2, 0.42, period=0.1)
    measured = log.measured.copy()
    measured[-40:] = 0.0  # stopped for the last 4 s
    est = identify(ActuatorLog(log.time, log.desired, measured), FAST)
    assert est.offset == pytest.approx(0.42, abs=1e-6)
    speed = np.where(measured == 0.0, 0.0, 5.0)
    with_speed = ActuatorLog(log.time, log.desired, measured, speed)
    assert rest_mask(with_speed).sum() == 40
    assert identify(with_speed, FAST).delay == pytest.approx(0.2, abs=1e-6)


# ------------------------------------------------------------------ env logs
def test_env_log_of_the_paper_actuator_identifies_it(tmp_path: Path) -> None:
    """The env writes the log (ActuatorLogger), the CSV round trip is exact, (12) finds 0.2 s
    and 0.42 m/s^2: exactly without noise, within 0.02 with 0.05 m/s^2 measurement noise."""
    env = ActuatorLogger(gym.make("BusDecel-v0", config={"actuator": "paper"}),
                         include_speed=True)
    ctrl = LexMPC("at_all_cost", env=env, compensation=None)
    obs, _ = env.reset(seed=0, options={"scenario": "paper-fig4"})
    done = False
    n = 1
    while not done:
        obs, _, term, trunc, _ = env.step(ctrl.predict(obs)[0])
        done = term or trunc
        n += 1
    log = env.log
    assert len(log) == n
    view = env.unwrapped.observation_view
    assert log.desired[-1] == pytest.approx(view.get(obs, "accel_command"))
    assert log.measured[-1] == pytest.approx(view.get(obs, "accel"))
    path = write_actuator_log(tmp_path / "run.csv", log)
    assert path.read_text().splitlines()[0] == "time,desired,measured,speed"
    back = read_actuator_log(path)
    for key in ("time", "desired", "measured", "speed"):
        np.testing.assert_array_equal(getattr(back, key), getattr(log, key))
    est = identify(back, FAST)
    assert est.delay == pytest.approx(0.2, abs=1e-4)
    assert est.offset == pytest.approx(0.42, abs=1e-4)
    noisy = simulate_log("paper-fig3", "strict", "paper", noise_std=0.05, seed=2)
    est = identify(noisy, FAST)
    assert est.delay == pytest.approx(0.2, abs=0.02)
    assert est.offset == pytest.approx(0.42, abs=0.02)


def test_logger_keeps_one_log_per_episode() -> None:
    env = ActuatorLogger(gym.make("BusDecel-v0"), max_episodes=2)
    with pytest.raises(ValueError, match="no episode"):
        _ = env.log
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(seed + 2):
            env.step(np.array([0.1], dtype=np.float32))
    assert [len(log) for log in env.logs] == [4, 5]
    assert env.log.speed is None


# ------------------------------------------------------------------ bad logs
def _csv(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "log.csv"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, match", [
    ("time,desired\n0,0\n0.1,0\n", "lacks column.*measured"),
    ("", "empty"),
    ("time,desired,measured\n0,0,0\n0.1,abc,0\n", "line 3.*'desired'.*not a number"),
    ("time,desired,measured\n0,0,0\n0.1,nan,0\n", "'desired' is not finite at sample 1"),
    ("time,desired,measured\n0,0,0\n0.2,0,0\n0.1,0,0\n", "strictly increase.*sample 2"),
    ("time,desired,measured\n0,0,0\n", "at least 2 samples"),
])
def test_bad_logs_are_rejected_naming_the_problem(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        read_actuator_log(_csv(tmp_path, text))


def test_too_short_or_unidentifiable_logs_are_rejected() -> None:
    t = np.arange(0.0, 1.5, 0.1)
    short = ActuatorLog(t, np.sin(t), np.sin(t) - 0.4)
    with pytest.raises(ValueError, match="too short"):
        identify(short, FAST)  # only 5 samples after max_delay = 1 s
    assert identify(short, IdentificationSettings(max_delay=0.3, bootstrap=0)).samples == 12
    flat = ActuatorLog(np.arange(0.0, 10.0, 0.1), np.zeros(100), np.full(100, -0.4))
    with pytest.raises(ValueError, match="constant"):
        identify(flat, FAST)
    with pytest.raises(ValueError, match="at least one"):
        identify([], FAST)
    with pytest.raises(ValueError, match="max_delay"):
        IdentificationSettings(max_delay=-1.0)
    with pytest.raises(ValueError, match="desired.*has 3 values"):
        ActuatorLog(np.arange(4.0), np.zeros(3), np.zeros(4))


# ------------------------------------------------------------------ CLI
def test_cli_json_round_trip_and_fig7(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                      ) -> None:
    log = synthetic_log(0.2, 0.42, 0.05, period=0.02, seed=3)
    path = write_actuator_log(tmp_path / "syn.csv", log)
    png = tmp_path / "fig7.png"
    assert identify_cli.main([str(path), "--json", "--bootstrap", "20", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    direct = identify(read_actuator_log(path), IdentificationSettings(bootstrap=20))
    assert out["delay"] == pytest.approx(direct.delay, abs=1e-12)
    assert out["offset"] == pytest.approx(direct.offset, abs=1e-12)
    assert out["delay_std"] == pytest.approx(direct.delay_std, abs=1e-12)
    assert abs(out["delay"] - 0.2) <= 0.02 and abs(out["offset"] - 0.42) <= 0.02
    assert "bootstrap" in out["uncertainty"] and out["logs"] == [str(path)]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # text output and the lexbus subcommand
    assert cli.main(["identify", str(path), "--bootstrap", "0"]) == 0
    text = capsys.readouterr().out
    assert "delay" in text and "offset" in text and f"{direct.delay:.4f}" in text


def test_cli_simulate_writes_a_log_it_can_identify(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim.csv"
    assert identify_cli.main(["simulate", str(out), "--scenario", "paper-fig4",
                              "--policy", "at_all_cost", "--delay", "0.3", "--offset", "0.2",
                              "--noise", "0"]) == 0
    capsys.readouterr()
    log = read_actuator_log(out)
    assert out.read_text().splitlines()[0] == "time,desired,measured"
    assert identify_cli.main([str(out), "--json", "--bootstrap", "0", "--max-delay", "0.6"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["delay"] == pytest.approx(0.3, abs=1e-4)
    assert res["offset"] == pytest.approx(0.2, abs=1e-4)
    assert len(log) > 20


def test_cli_reports_bad_logs_as_usage_errors(tmp_path: Path) -> None:
    path = _csv(tmp_path, "time,measured\n0,0\n")
    with pytest.raises(SystemExit) as err:
        identify_cli.main([str(path)])
    assert err.value.code == 2


def test_bootstrap_shows_progress_over_every_resample() -> None:
    seen: list[int] = []

    def progress(draws):  # what lexbus identify passes: a tqdm wrapper
        seen.append(len(draws))
        return draws

    est = identify(synthetic_log(0.2, 0.42, period=0.1), IdentificationSettings(bootstrap=7),
                   progress=progress)
    assert seen == [7] and est.bootstrap_delays.size == 7
