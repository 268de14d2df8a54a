"""The distribution installs one namespace, ``lexbus``, and the repository names no machine path."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BARE_NAMES = ("bus_env", "controllers", "training", "evaluation")


def _run_outside(code: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    """Run ``code`` in a fresh interpreter whose working directory is outside the repository."""
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("name", BARE_NAMES)
def test_bare_package_names_are_not_importable_outside_the_repo(name: str, tmp_path: Path) -> None:
    out = _run_outside(f"import {name}", tmp_path)
    assert out.returncode != 0 and "ModuleNotFoundError" in out.stderr, out.stderr


def test_namespace_registers_envs_and_exposes_main_objects(tmp_path: Path) -> None:
    code = (
        "import gymnasium as gym\n"
        "from lexbus import LexMPC, WeightedMPC, MPCShield, DefensiveMPC, load_pretrained\n"
        "import lexbus.controllers, lexbus.training, lexbus.evaluation\n"
        "from gymnasium.envs.registration import registry\n"
        "assert 'BusDecel-v0' in registry and 'BusTraffic-v0' in registry\n"
        "env = gym.make('lexbus:BusDecel-v0')\n"
        "assert type(env.unwrapped).__module__ == 'lexbus.bus_env.env'\n"
        "assert LexMPC.__module__ == 'lexbus.controllers.mpc'\n"
        "print('ok')\n"
    )
    out = _run_outside(code, tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_make_without_prior_import(tmp_path: Path) -> None:
    code = ("import gymnasium as gym; e = gym.make('lexbus:BusDecel-v0'); e.reset(seed=0); "
            "print(type(e.unwrapped).__name__)")
    out = _run_outside(code, tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == "BusDecelEnv", out.stderr


def test_wheel_contains_only_the_lexbus_namespace(tmp_path: Path) -> None:
    pytest.importorskip("build")
    out = subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation",
                          "--outdir", str(tmp_path), str(ROOT)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = tmp_path.glob("lexbus-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"lexbus"}, tops
    for sub in ("lexbus/bus_env/env.py", "lexbus/controllers/mpc.py", "lexbus/training/train.py",
                "lexbus/evaluation/suites.yaml", "lexbus/training/pretrained/sac.zip",
                "lexbus/training/configs/sac.yaml", "lexbus/cli.py"):
        assert sub in names, sub


MACHINE_PATH = re.compile(r"(?<![\w.])/(?:work|home|root|Users|tmp)/[\w.-]+")


def test_no_machine_path_in_tracked_text_files() -> None:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    offenders = []
    for name in files:
        path = ROOT / name
        if path.suffix not in {".py", ".md", ".json", ".yaml", ".yml", ".toml", ".txt", ".csv",
                               ".cfg", ".ini", ""} or not path.is_file():
            continue
        text = path.read_text(errors="ignore")
        offenders += [f"{name}: {m.group(0)}" for m in MACHINE_PATH.finditer(text)]
    assert not offenders, offenders[:10]
