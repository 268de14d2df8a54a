"""The compiled candidate generator of the shield's fast path (:mod:`lexbus.controllers.shield`).

``ContinuationProblem.candidates`` builds 8 cheap continuations per decision by water-filling a few
accelerations; in NumPy that would be ~80 small array calls, so it is compiled (numba,
``cache=True``). The arithmetic is the NumPy version's, in the same order.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def continuation_candidates(shifted: np.ndarray, target: float, c: np.ndarray, const: float,
                            lo: float, hi: float) -> np.ndarray:
    """Columns (n, J) of continuations with a_1 = ``target`` (see
    :meth:`lexbus.controllers.shield.ContinuationProblem.candidates` for the construction)."""
    n = shifted.size
    last = 0
    for i in range(n):
        if abs(shifted[i]) > 1e-12:
            last = i
    delta = target - shifted[0]
    cols = np.zeros((n, 8))
    J = 0
    for m in (1, 2):
        if m >= n:
            break
        base = shifted.copy()
        for i in range(m):
            base[i] += delta
        for i in range(n):
            base[i] = min(max(base[i], lo), hi)
        base[0] = target
        end = max(last, m)
        for w in range(4):
            w0 = m
            if w == 0:
                w1 = end
            elif w == 1:
                w1 = n - 1
            elif w == 2:
                w1 = min(m + 2, n - 1)
            else:
                w1 = min(end + 2, n - 1)
            u = base.copy()
            for _ in range(4):
                r = 0.0
                for i in range(n):
                    r += c[i] * u[i]
                r += const
                if abs(r) <= 1e-13:
                    break
                s = 0.0
                for i in range(w0, w1 + 1):
                    free = u[i] > lo + 1e-12 if r > 0 else u[i] < hi - 1e-12
                    if free:
                        s += c[i]
                if s <= 0.0:
                    break
                f = r / s
                for i in range(w0, w1 + 1):
                    free = u[i] > lo + 1e-12 if r > 0 else u[i] < hi - 1e-12
                    if free:
                        u[i] = min(max(u[i] - f, lo), hi)
            for i in range(u.size):
                cols[i, J] = u[i]
            J += 1
    return cols[:, :J]


@njit(cache=True, error_model="numpy")
def first_certified(G: np.ndarray, cands: np.ndarray, ub: np.ndarray) -> int:
    """Index of the first column u of ``cands`` (n, J) with G u <= ub on every row, -1 if
    none (:meth:`lexbus.controllers.shield.ContinuationProblem.certify`). Columns are tried in
    order and a column is left at its first violated row: the first candidates usually decide, so
    this costs a fraction of the full product G @ cands."""
    m, n = G.shape
    for j in range(cands.shape[1]):
        ok = True
        for i in range(m):
            s = 0.0
            for k in range(n):
                s += G[i, k] * cands[k, j]
            if not s <= ub[i]:
                ok = False
                break
        if ok:
            return j
    return -1
