"""The polish and the level-by-level KKT certificate of the DAQP backend
(:mod:`lexbus.controllers.certificate`): its precomputed structure, completeness against an
independent LP check, and soundness (a certified point is the exact path's optimum)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from lexbus.controllers.certificate import CertificateSettings, bound_scale, certify, polish
from lexbus.controllers.lexqp import LexSettings
from lexbus.controllers.motion import interval_grid
from lexbus.controllers.mpc import LexMPC
from lexbus.evaluation.check_daqp import lex_worse

POLICIES = ("comfort", "at_all_cost", "strict")


def _captured(policy: str, states: list[tuple[float, float, float | None, float | None]]):
    """(solver, [(lower, upper, vdes, state)]) of ``LexMPC(policy)`` on the DAQP backend: the
    stacked bounds that the backend hands to DAQP, per state."""
    mpc = LexMPC(policy, settings=LexSettings(backend="daqp"))
    out = []
    for v0, a0, obs, first in states:
        f = mpc._formulation(policy, interval_grid(mpc.params.T, mpc.params.N, first))
        solver = f.solver
        seen: list[tuple[np.ndarray, np.ndarray]] = []
        original = solver._daqp.solve

        def spy(lo, hi, _seen=seen, _orig=original):
            _seen.append((lo.copy(), hi.copy()))
            return _orig(lo, hi)

        solver._daqp.solve = spy
        try:
            mpc.plan(v0, a0, 11.11, obs, first_interval=first)
        finally:
            del solver._daqp.solve
        out.append((solver, seen[0][0], seen[0][1], (v0, a0, obs, first)))
    return out


def _states(n: int, seed: int):
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0, 11.11)), float(rng.uniform(-3, 1)),
             None if rng.random() < 0.1 else float(rng.uniform(0, 90)),
             [None, 0.35, 0.8][int(rng.integers(3))]) for _ in range(n)]


@pytest.mark.parametrize("policy", POLICIES)
def test_basis_spans_the_fixed_rows_level_by_level(policy: str) -> None:
    """Q is orthonormal and its first j_l columns span E and the equality tasks above level l:
    every such row has no component beyond them, and each speed task adds one coordinate."""
    mpc = LexMPC(policy, settings=LexSettings(backend="daqp"))
    f = mpc._formulation(policy, interval_grid(mpc.params.T, mpc.params.N))
    b = f.solver._blocks
    n = b.A.shape[1]
    np.testing.assert_allclose(b.Q.T @ b.Q, np.eye(n), atol=1e-12)
    assert np.abs(b.AQ[:b.p, b.j_hard:]).max(initial=0.0) < 1e-12
    for i, (start, stop, is_eq) in enumerate(b.levels):
        if is_eq:
            nxt = b.level_j[i + 1] if i + 1 < len(b.levels) else n
            assert np.abs(b.AQ[start:stop, nxt:]).max(initial=0.0) < 1e-10
    assert len(b.runs) == 1 and b.runs[0].rows.size == f.K  # the N speed levels


def _lp_residual(g: np.ndarray, free: np.ndarray, signed: np.ndarray) -> float:
    """min over multipliers of |g + free^T mu + signed^T lam|_inf, lam >= 0 (HiGHS)."""
    n = g.size
    nf, ns = free.shape[0], signed.shape[0]
    # variables: mu (free), lam >= 0, t >= 0;  -t <= g + F^T mu + S^T lam <= t
    M = np.hstack([free.T, signed.T])
    nv = nf + ns
    c = np.zeros(nv + 1)
    c[-1] = 1.0
    ones = np.ones((n, 1))
    A_ub = np.vstack([np.hstack([M, -ones]), np.hstack([-M, -ones])])
    b_ub = np.concatenate([-g, g])
    bounds = [(None, None)] * nf + [(0, None)] * ns + [(0, None)]
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert res.status == 0
    return float(res.fun)


def _plain_levels_certifiable(blocks, z, lower, upper, relaxed, st) -> list[tuple[bool, bool]]:
    """Per objective needing KKT: (clearly certifiable, clearly not) by the plain rule (all
    active rows sign-constrained, F = E, earlier tasks and lo = hi rows), by an LP."""
    A = blocks.A
    v = A @ z
    scale = bound_scale(lower, upper)
    atol = st.active_tol * scale
    up = blocks.ineq & (v >= upper - atol)
    dn = blocks.ineq & (v <= lower + atol)
    both = up & dn
    out = []
    objs = blocks.objectives(relaxed)
    for idx, (start, stop, is_eq) in enumerate(objs):
        sl = slice(start, stop)
        s = v[sl] - upper[sl] if is_eq else (np.maximum(v[sl] - upper[sl], 0)
                                              - np.maximum(lower[sl] - v[sl], 0))
        if np.max(np.abs(s)) <= st.zero_tol * np.max(scale[sl]):
            continue
        g = 2.0 * A[sl].T @ s
        before = np.zeros(A.shape[0], dtype=bool)
        before[:start] = True
        if relaxed and idx == 0:
            before[blocks.p:] = False
        elif relaxed:
            before[blocks.p:blocks.p + blocks.mC] = True
        free = blocks.is_E | (before & blocks.task) | (before & both)
        signed = np.vstack([A[before & up & ~both], -A[before & dn & ~both]])
        r = _lp_residual(g, A[free], signed)
        gn = float(np.linalg.norm(g))
        out.append((r * np.sqrt(g.size) <= 0.1 * st.kkt_tol * gn, r > st.kkt_tol * gn))
    return out


@pytest.mark.parametrize("policy", POLICIES)
def test_certificate_finds_every_plain_certificate(policy: str) -> None:
    """Completeness of the search: wherever an LP finds KKT multipliers of every level by the
    plain rule (clearly within the tolerance), the certificate certifies; and it never
    certifies a point where some level clearly has none."""
    st = CertificateSettings()
    checked = 0
    for solver, lower, upper, _ in _captured(policy, _states(40, 7)):
        res = solver._daqp.solve(lower, upper)
        if res.z is None:
            continue
        z = polish(solver._blocks, res.z, lower, upper, res.relaxed, st)
        if z is None:
            continue
        cert = certify(solver._blocks, z, lower, upper, res.relaxed, st)
        if cert.failed == -2:
            continue  # hard rows violated: not a KKT question
        verdicts = _plain_levels_certifiable(solver._blocks, z, lower, upper, res.relaxed, st)
        if all(ok for ok, _ in verdicts):
            assert cert.ok
        if cert.ok:
            assert not any(bad for _, bad in verdicts)
        checked += 1
    assert checked >= 30


@pytest.mark.parametrize("policy", POLICIES)
def test_certified_points_are_the_exact_optimum_even_from_wrong_candidates(policy: str) -> None:
    """Soundness: candidates that are optimal for another desired speed (feasible, mostly not
    optimal here) are polished and certified for this problem; whenever one is certified, its
    level values equal the exact path's (lexicographically, 1e-6)."""
    st = CertificateSettings()
    exact = LexMPC(policy, settings=LexSettings(backend="active_set"))
    certified = rejected = 0
    for solver, lower, upper, (v0, a0, obs, first) in _captured(policy, _states(40, 11)):
        ref = exact.plan(v0, a0, 11.11, obs, first_interval=first)
        for vdes in (4.0, 8.0):
            other = exact.plan(v0, a0, vdes, obs, first_interval=first)
            cand = other.accel[1:-1]
            relaxed = ref.status == "infeasible"
            z = polish(solver._blocks, cand, lower, upper, relaxed, st)
            if z is None:
                rejected += 1
                continue
            cert = certify(solver._blocks, z, lower, upper, relaxed, st)
            if not cert.ok:
                rejected += 1
                continue
            certified += 1
            skip = 1 if relaxed and solver.C.shape[0] else 0
            assert not lex_worse(cert.values[skip:], list(ref.levels.values()))
    assert rejected > 10  # the wrong candidates are caught
