"""Copy a training run into ``training/pretrained/`` under a pretrained name.

    python -m lexbus.training.export RUN_DIR sac-shield [--best]   # RUN_DIR: a train --run-dir
    python -m lexbus.training.export --table          # the README table of the shipped agents

Writes ``{name}.json`` (the run's ``agent.json`` with the model file renamed and the run's
``meta.json`` and validation summary attached) and the model (``{name}.zip`` or ``{name}.npz``).
``--best`` ships EvalCallback's best model (``eval/best_model.zip``) instead of the final one.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from lexbus.training import pretrained_dir


def export(run: Path, name: str, best: bool = False, dest: Path | None = None) -> Path:
    """Copy ``run``'s agent to ``dest`` (default: the package's pretrained folder)."""
    spec = json.loads((run / "agent.json").read_text())
    dest = dest or pretrained_dir()
    dest.mkdir(parents=True, exist_ok=True)
    src = run / ("eval/best_model.zip" if best else spec["model"])
    if not src.is_file():
        raise ValueError(f"no model file {src}")
    if best and spec.get("normalize"):
        raise ValueError("--best with normalize: the best model's statistics are not stored")
    target = dest / f"{name}{src.suffix}"
    shutil.copyfile(src, target)
    spec["model"] = target.name
    for extra in ("meta.json", "metrics.json"):
        path = run / extra
        if path.is_file():
            data = json.loads(path.read_text())
            if extra == "metrics.json":
                data = {k: data[k] for k in ("training", "validation") if k in data}
                data.get("validation", {}).pop("seeds", None)
            spec[extra.split(".")[0]] = data
    spec["exported_from"] = str(run)
    spec["exported_model"] = "best" if best else "final"
    (dest / f"{name}.json").write_text(json.dumps(spec, indent=1))
    return target


def readme_table(dest: Path | None = None) -> str:
    """Markdown rows (one per shipped agent) from the JSON specs: the exact command, seed,
    timesteps, wall time and the validation summary recorded at training time."""
    dest = dest or pretrained_dir()
    rows = ["| name | file | command | seed | timesteps | wall time | git commit |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for path in sorted(dest.glob("*.json")):
        spec = json.loads(path.read_text())
        meta = spec.get("meta", {})
        steps = meta.get("timesteps", "-")
        wall = meta.get("wall_seconds")
        rows.append(f"| `{path.stem}` | `{spec['model']}` | `{meta.get('command', '?')}` | "
                    f"{meta.get('seed', '?')} | {steps} | "
                    f"{'?' if wall is None else f'{wall / 60:.1f} min'} | "
                    f"`{str(meta.get('git_commit', '?'))[:12]}` |")
    return "\n".join(rows) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lexbus.training.export",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, nargs="?")
    parser.add_argument("name", nargs="?")
    parser.add_argument("--best", action="store_true")
    parser.add_argument("--table", action="store_true",
                        help="print the README table of the shipped agents")
    args = parser.parse_args(argv)
    if args.table:
        print(readme_table(), end="")
        return 0
    if args.run is None or args.name is None:
        parser.error("give RUN and NAME (or --table)")
    try:
        print(export(args.run, args.name, args.best))
    except (ValueError, OSError) as err:
        parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
