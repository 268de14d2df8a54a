"""Untrusted files and bad CLI input in training/: a crafted agent or checkpoint (a pickle that
would run code) is refused without ``trust``; the shipped agents load by name; a missing or
non-plain-YAML config, a missing checkpoint and bad evaluate arguments print one line and exit
with status 2, writing nothing."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from lexbus.training import (
    PRETRAINED,
    UntrustedFileError,
    load_agent,
    load_pretrained,
    read_yaml,
)
from lexbus.training import evaluate as evaluate_cli
from lexbus.training import train as train_cli
from lexbus.training.features import FeatureConfig


class _WriteMarker:
    """Unpickling this runs ``exec`` (what a crafted file could do with any command)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _crafted_sb3_zip(path: Path, marker: Path) -> Path:
    """A zip in SB3's save format whose ``data`` holds a cloudpickled entry that writes
    ``marker`` when SB3's loader unpickles it."""
    import pickle

    payload = base64.b64encode(pickle.dumps(_WriteMarker(marker))).decode()
    data = {"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": payload},
            "observation_space": {":type:": "<class 'gymnasium.spaces.box.Box'>",
                                  ":serialized:": payload}}
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data", json.dumps(data))
        zf.writestr("_stable_baselines3_version", "2.9.2")
        zf.writestr("system_info.txt", "")
    return path


@pytest.fixture()
def crafted_run(tmp_path: Path) -> tuple[Path, Path]:
    """A run folder (agent.json + model.zip) whose model.zip writes a marker when unpickled."""
    run = tmp_path / "run"
    run.mkdir()
    marker = tmp_path / "marker"
    _crafted_sb3_zip(run / "model.zip", marker)
    spec = {"kind": "sb3", "algo": "sac", "model": "model.zip",
            "feature_config": FeatureConfig().as_dict(), "normalize": None,
            "shield": {"mode": None, "config": {}}}
    (run / "agent.json").write_text(json.dumps(spec))
    return run, marker


def test_crafted_agent_is_refused_without_trust(crafted_run: tuple[Path, Path]) -> None:
    run, marker = crafted_run
    for source in (run, run / "agent.json", str(run), run / "model.zip"):
        with pytest.raises(UntrustedFileError, match="pickle") as err:
            load_agent(source)
        assert "trust=True" in str(err.value) and "sac" in str(err.value)
        assert not marker.exists()
    assert isinstance(err.value, ValueError)


def test_crafted_agent_would_run_code_when_trusted(crafted_run: tuple[Path, Path]) -> None:
    """The control: the crafted file really is an attack (so the refusal above is meaningful)."""
    run, marker = crafted_run
    with pytest.raises(Exception):  # noqa: B017  (SB3 fails after the payload ran)
        load_agent(run, trust=True)
    assert marker.read_text() == "pwned"


def test_evaluate_cli_refuses_a_crafted_agent(crafted_run: tuple[Path, Path],
                                              capsys: pytest.CaptureFixture) -> None:
    run, marker = crafted_run
    for argv in ([str(run)], ["--agent", str(run)]):
        assert evaluate_cli.main([*argv, "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--trust" in err and "pickle" in err, err
    assert not marker.exists()


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_shipped_agents_load_by_name_without_trust(name: str) -> None:
    assert load_agent(name).name == name
    assert load_pretrained(name).spec["kind"] in ("sb3", "imitation", "residual")


def test_resume_from_a_crafted_checkpoint_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    ckpt = _crafted_sb3_zip(tmp_path / "model_32_steps.zip", marker)
    cfg = train_cli.load_config("sac")
    with pytest.raises(UntrustedFileError, match="pickle"):
        train_cli.train("sac", cfg, timesteps=10, run_dir=tmp_path / "run", resume=ckpt,
                        progress=False)
    assert not marker.exists() and not (tmp_path / "run").exists()


# ------------------------------------------------------------------ bad CLI input
def _one_line_error(capsys: pytest.CaptureFixture, *needles: str) -> str:
    captured = capsys.readouterr()
    err = captured.err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("python -m lexbus.training."), err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


@pytest.fixture()
def evil_yaml(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "yaml-marker"
    path = tmp_path / "evil.yaml"
    path.write_text(f"BusDecel-v0: !!python/object/apply:os.system [\"touch {marker}\"]\n")
    return path, marker


def test_train_cli_bad_input_is_one_line_and_status_2(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
        evil_yaml: tuple[Path, Path]) -> None:
    monkeypatch.chdir(tmp_path)
    evil, marker = evil_yaml
    run = tmp_path / "run"
    base = ["--algo", "sac", "--run-dir", str(run), "--timesteps", "10", "--no-progress"]
    assert train_cli.main([*base, "--config", str(tmp_path / "missing.yaml")]) == 2
    _one_line_error(capsys, "missing.yaml", "no such file")
    assert train_cli.main([*base, "--config", str(evil)]) == 2
    _one_line_error(capsys, "evil.yaml", "line 1", "python/object/apply", "safe_load")
    assert not marker.exists()
    (tmp_path / "syntax.yaml").write_text("BusDecel-v0: {n_timesteps: [1, 2\n")
    assert train_cli.main([*base, "--config", str(tmp_path / "syntax.yaml")]) == 2
    _one_line_error(capsys, "syntax.yaml", "not plain YAML")
    assert train_cli.main([*base, "--resume", str(tmp_path / "missing.zip")]) == 2
    _one_line_error(capsys, "missing.zip", "no such file")
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    assert train_cli.main([*base, "--resume", str(tmp_path / "junk.zip")]) == 2
    _one_line_error(capsys, "junk.zip", "--trust", "pickle")
    assert train_cli.main([*base, "--resume", str(tmp_path / "junk.zip"), "--trust"]) == 2
    _one_line_error(capsys, "junk.zip", "cannot resume")
    bad = tmp_path / "bad.yaml"
    bad.write_text("BusDecel-v0: {n_timesteps: 10, learnin_rate: 0.1}\n")
    assert train_cli.main([*base, "--config", str(bad)]) == 2
    _one_line_error(capsys, "learnin_rate")
    bad.write_text("BusDecel-v0: {n_timesteps: 10, env_config: {route_length: -1}}\n")
    assert train_cli.main([*base, "--config", str(bad)]) == 2
    _one_line_error(capsys, "env_config", "route_length")
    assert not run.exists() and not (tmp_path / "runs").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "bad.yaml", "evil.yaml", "junk.zip", "syntax.yaml"]


def test_evaluate_cli_bad_arguments_are_one_line_and_status_2(
        tmp_path: Path, capsys: pytest.CaptureFixture, evil_yaml: tuple[Path, Path]) -> None:
    evil, marker = evil_yaml
    out = tmp_path / "out.json"
    cases = [
        (["dqn"], ("no agent at 'dqn'", "sac-shield")),
        (["--agent", str(tmp_path / "nowhere")], ("no agent at",)),
        (["sac", "--episodes", "0"], ("--episodes",)),
        (["sac", "--env-config", str(tmp_path / "missing.yaml")], ("missing.yaml", "no such")),
        (["sac", "--env-config", str(evil)], ("python/object/apply", "safe_load")),
        (["sac", "--json", str(tmp_path)], ("--json", "folder")),
    ]
    (tmp_path / "list.yaml").write_text("[1, 2]\n")
    cases.append((["sac", "--env-config", str(tmp_path / "list.yaml")], ("mapping",)))
    (tmp_path / "neg.yaml").write_text("route_length: -3\n")
    cases.append((["sac", "--env-config", str(tmp_path / "neg.yaml")], ("route_length",)))
    for argv, needles in cases:
        assert evaluate_cli.main([*argv, "--json", str(out)] if "--json" not in argv
                                 else argv) == 2, argv
        _one_line_error(capsys, *needles)
    assert not marker.exists() and not out.exists()
    with pytest.raises(SystemExit) as exit_info:  # argparse's own: usage + error, status 2
        evaluate_cli.main(["sac", "--agent", "sac"])
    assert exit_info.value.code == 2


def test_read_yaml_never_builds_python_objects(evil_yaml: tuple[Path, Path]) -> None:
    evil, marker = evil_yaml
    with pytest.raises(ValueError, match="not plain YAML"):
        read_yaml(evil)
    assert not marker.exists()


def test_real_cli_exit_status_and_single_line(tmp_path: Path,
                                              evil_yaml: tuple[Path, Path]) -> None:
    """Through the ``lexbus train`` dispatcher in a fresh interpreter: status 2, one line, no
    traceback, nothing written."""
    evil, marker = evil_yaml
    cmd = [sys.executable, "-m", "lexbus.cli", "train", "--algo", "sac", "--config", str(evil)]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "evil.yaml" in lines[0] and "Traceback" not in out.stderr, lines
    assert not marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.yaml"]
