"""Bad command lines: one line naming the problem, exit status 2, nothing written, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lexbus.evaluation.bench_plots import controller_style, nonnegative_error_bars

SUITE_FILES = {
    "bad-yaml.yaml": "suites: [1, 2\n",
    "python-tag.yaml": "!!python/object/apply:os.system ['touch MARKER']\n",
    "no-suites.yaml": "foo: 1\n",
    "bad-seeds.yaml": "suites:\n  x:\n    seeds: {train: [0, 5], validation: [5, 5], "
                      "test: [10, -1]}\n",
    "bad-scenario.yaml": "suites:\n  x:\n    scenarios: [bogus]\n",
}

BAD_COMMANDS = [
    ["bench", "--suite-file", "missing.yaml"],
    ["bench", "--suite-file", "bad-yaml.yaml"],
    ["bench", "--suite-file", "python-tag.yaml"],
    ["bench", "--suite-file", "no-suites.yaml"],
    ["bench", "--suite-file", "bad-seeds.yaml"],
    ["bench", "--suite-file", "bad-scenario.yaml", "--suite", "x"],
    ["bench", "--chunk", "0"],
    ["bench", "--episodes", "-1"],
    ["bench", "--episodes", "0"],
    ["bench", "--workers", "0"],
    ["bench", "--workers", "-1"],
    ["bench", "--out", "/proc/lexbus-out"],
    ["bench", "--json", "/proc/lexbus.json"],
    ["bench", "--suite", "bogus"],
    ["bench", "--controllers", "bogus"],
    ["video", "--scenario", "bogus"],
    ["video", "--time-limit", "-1"],
    ["video", "--time-limit", "nan"],
    ["video", "--seed", "-1"],
    ["video", "--name", "../../x"],
    ["demo", "--seed", "-1"],
    ["demo", "--scenario", "bogus"],
    ["identify", "missing.csv"],
    ["identify", "log.csv", "--plot", "/proc/fig7.png"],
    ["identify", "log.csv", "--bootstrap", "-3"],
    ["identify", "simulate", "out.csv", "--dt", "0"],
    ["nonsense"],
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    for name, text in SUITE_FILES.items():
        (d / name).write_text(text)
    (d / "log.csv").write_text("time,desired,measured\n0,0,0\n0.1,0,0\n")
    return d


@pytest.mark.parametrize("argv", BAD_COMMANDS, ids=[" ".join(a) for a in BAD_COMMANDS])
def test_bad_command_line_is_one_usage_error(argv: list[str], workdir: Path) -> None:
    before = sorted(os.listdir(workdir))
    out = subprocess.run([sys.executable, "-m", "lexbus.cli", *argv], cwd=workdir,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, (out.returncode, out.stderr[-1500:])
    assert "Traceback" not in out.stderr, out.stderr[-1500:]
    last = out.stderr.strip().splitlines()[-1]
    assert "error:" in last, out.stderr
    assert sorted(os.listdir(workdir)) == before  # nothing written (no MARKER, no results/)


def test_controller_colours_are_fixed_by_name() -> None:
    a = controller_style("lexmpc-strict")
    assert controller_style("lexmpc-strict") == a
    assert controller_style("idm") != a
    assert controller_style("my-own-controller") == controller_style("my-own-controller")


def test_error_bars_of_nonnegative_metrics_stop_at_zero() -> None:
    bars = nonnegative_error_bars(np.array([0.1, 2.0, np.nan]), np.array([0.5, 0.5, 0.0]))
    assert bars[0].tolist() == [0.1, 0.5, 0.0] and bars[1].tolist() == [0.5, 0.5, 0.0]


def test_bench_prints_a_column_legend(tmp_path: Path) -> None:
    from lexbus.evaluation.benchmark import COLUMN_MEANINGS, table_headers

    assert set(table_headers()) <= set(COLUMN_MEANINGS)
    assert set(table_headers(summary=True)) <= set(COLUMN_MEANINGS)
