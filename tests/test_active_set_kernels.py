"""The compiled kernels' building blocks: the factorisation updates and the PSD solve.

The kernels themselves are checked through :mod:`lexbus.controllers.active_set`
(tests/test_active_set.py, tests/test_rank_one.py); here the pieces whose failure would only show
as a wrong working set much later: the Householder append and Givens delete must keep A_W^T = Q [R;
0] with Q orthogonal through any sequence of changes, and the pivoted-Cholesky solve must return a
least-squares minimiser of a rank-deficient PSD system.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lexbus.controllers.active_set_kernels import _psd_solve, _qr_append, _qr_delete


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 12), changes=st.integers(1, 30))
def test_qr_updates_keep_the_factorisation(seed: int, n: int, changes: int) -> None:
    rng = np.random.default_rng(seed)
    Q, R = np.eye(n), np.zeros((n, n))
    rows: list[np.ndarray] = []
    for _ in range(changes):
        if rows and (len(rows) == n or rng.random() < 0.4):
            pos = int(rng.integers(len(rows)))
            _qr_delete(Q, R, len(rows), pos)
            del rows[pos]
        else:
            a = rng.standard_normal(n)
            _qr_append(Q, R, len(rows), a)
            rows.append(a)
        k = len(rows)
        assert np.allclose(Q.T @ Q, np.eye(n), atol=1e-12)
        if k:
            A_T = np.array(rows).T
            assert np.allclose(Q[:, :k] @ np.triu(R[:k, :k]), A_T, atol=1e-10)
            assert np.allclose(np.tril(R[:k, :k], -1), 0.0)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.integers(1, 10), rank=st.integers(0, 10))
def test_psd_solve_is_a_minimiser_on_the_range(seed: int, d: int, rank: int) -> None:
    rng = np.random.default_rng(seed)
    rank = min(rank, d)
    B = rng.standard_normal((d, rank))
    M = B @ B.T
    b = M @ rng.standard_normal(d)  # b in range(M): the hierarchy's gradients are
    x = _psd_solve(M, b)
    assert np.all(np.isfinite(x))
    assert np.allclose(M @ x, b, atol=1e-8 * (1.0 + np.abs(b).max()))
    # At most `rank` nonzero entries (directions beyond the detected rank get 0).
    assert np.count_nonzero(x) <= rank
