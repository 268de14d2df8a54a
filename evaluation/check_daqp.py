"""``python -m lexbus.evaluation.check_daqp``: the DAQP backend against the exact path.

Plans random states (speeds 0-11.11 m/s, accelerations -3..1 m/s^2, obstacles 0-90 m or none,
random first intervals on a few grids) with ``LexMPC(policy)`` on the ``"daqp"`` backend and
on the exact ``"active_set"`` backend (both named explicitly, whichever is the default), and
reports the certificate statistics (certified, fallbacks, DAQP failures, levels that needed
NNLS), the largest |a_daqp - a_exact| (m/s^2), lexicographic comparisons of the level values
(``lex_worse``: DAQP's plan lexicographically worse beyond 1e-6 relative; ``lex_better``: the
exact path's), status disagreements and the largest single ``plan()`` time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lexbus.controllers.lexqp import LexSettings
from lexbus.controllers.mpc import LexMPC


def lex_worse(a: list[float], b: list[float], tol: float = 1e-6) -> bool:
    """True when the level values ``a`` are lexicographically worse than ``b`` beyond
    ``tol`` (relative to 1 + |b_i|) at the first level where they differ."""
    for x, y in zip(a, b, strict=True):
        t = tol * (1.0 + abs(y))
        if x > y + t:
            return True
        if x < y - t:
            return False
    return False


def run(policy: str, n: int, seed: int) -> dict[str, float]:
    """Compare the backends on ``n`` random states; returns the statistics."""
    rng = np.random.default_rng(seed)
    fast = LexMPC(policy, settings=LexSettings(backend="daqp"))
    exact = LexMPC(policy, settings=LexSettings(backend="active_set"))
    grids = [None, 0.1, 0.35, 0.5, 0.8]
    worst, worst_t, worse, better, status = 0.0, 0.0, 0, 0, 0
    for _ in range(n):
        v, a = rng.uniform(0.0, 11.11), rng.uniform(-3.0, 1.0)
        obs = None if rng.random() < 0.1 else (0.0 if rng.random() < 0.05
                                               else rng.uniform(0.0, 90.0))
        fi = grids[int(rng.integers(len(grids)))]
        fast.plan(v, a, 11.11, obs, first_interval=fi)  # the grid's model is built once
        t0 = time.perf_counter()
        pf = fast.plan(v, a, 11.11, obs, first_interval=fi)
        worst_t = max(worst_t, time.perf_counter() - t0)
        pe = exact.plan(v, a, 11.11, obs, first_interval=fi)
        worst = max(worst, float(np.max(np.abs(pf.accel - pe.accel))))
        worse += lex_worse(list(pf.levels.values()), list(pe.levels.values()))
        better += lex_worse(list(pe.levels.values()), list(pf.levels.values()))
        status += pf.status != pe.status
    stats = [f.solver.stats for f in fast._formulations.values()]
    # every state is planned twice on the DAQP backend (the first builds the grid's model)
    return {"states": n, "certified": sum(s.certified for s in stats),
            "fallback": sum(s.fallback for s in stats),
            "daqp_failed": sum(s.daqp_failed for s in stats),
            "nnls_levels": sum(s.nnls for s in stats),
            "lex_worse": worse, "lex_better": better, "status_diff": status,
            "max_accel_diff": worst, "max_plan_ms": worst_t * 1e3}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policies", default="strict,at_all_cost,comfort")
    args = parser.parse_args(argv)
    for policy in args.policies.split(","):
        r = run(policy, args.states, args.seed)
        print(f"{policy:12s} " + "  ".join(f"{k} {v:.3g}" if isinstance(v, float) else
                                          f"{k} {v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
