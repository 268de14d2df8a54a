"""The ``lexbus`` console script: one entry point whose subcommands wrap the project's CLIs.

Each subcommand forwards its arguments to a module's ``main(argv)``, so
``lexbus perf env`` is exactly ``python -m lexbus.evaluation.perf env``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: subcommand -> (module with a ``main(argv)`` function, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("lexbus.evaluation.demo",
             "run one episode with the lexicographic MPC and print its metrics"),
    "perf": ("lexbus.evaluation.perf", "performance benchmarks (env, mpc, ...)"),
    "figures": ("lexbus.evaluation.figures",
                "write every figure (the paper's and a quick benchmark's)"),
    "video": ("lexbus.evaluation.video", "record an episode (BusTraffic-v0, BusDecel-v0) to MP4"),
    "train": ("lexbus.training.train", "train a PPO / SAC / TD3 agent, with or without the shield"),
    "identify": ("lexbus.evaluation.identify",
                 "actuator delay and offset from logs, eq. (12), Fig. 7"),
    "study": ("lexbus.evaluation.study",
              "emergency braking: which profile keeps more passengers standing (Sec. V)"),
    "bench": ("lexbus.evaluation.benchmark", "benchmark controllers x scenario suites (table, CSV, "
              "JSON, figures)"),
}


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``lexbus SUBCOMMAND ...`` to the subcommand's module."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="lexbus",
        description="Comfortable and safe decelerations for a self-driving transit bus.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    command, rest = argv[0], argv[1:]
    if command not in SUBCOMMANDS:
        parser.error(f"unknown command {command!r}; choose from {', '.join(SUBCOMMANDS)}")
    module = importlib.import_module(SUBCOMMANDS[command][0])
    result = module.main(rest)
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
