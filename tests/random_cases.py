"""Random problem parts shared by the solver tests (test_active_set.py, test_lexqp.py)."""

from __future__ import annotations

import numpy as np


def bounds_around(rng: np.random.Generator, c0: np.ndarray,
                  p_inf: float) -> tuple[np.ndarray, np.ndarray]:
    """Random (lower, upper) bounds on rows whose values at a point are ``c0`` (so the point is
    feasible): an exponential(1) gap below and above, each side infinite with probability
    ``p_inf``, both equal to ``c0`` (an equality) with probability 0.1."""
    m = c0.size
    lower = c0 - rng.exponential(1.0, size=m)
    upper = c0 + rng.exponential(1.0, size=m)
    lower[rng.random(m) < p_inf] = -np.inf
    upper[rng.random(m) < p_inf] = np.inf
    eq = rng.random(m) < 0.1
    lower[eq] = upper[eq] = c0[eq]
    return lower, upper
