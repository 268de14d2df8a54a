"""WeightedMPC's critical-region cache: an exact explicit-MPC layer over proxsuite.

A region hit returns the region's affine KKT map at theta without calling a solver; these tests
check that such plans are the minimisers a solve from scratch finds, that they meet every KKT
condition at theta, and that the region scan finds what a brute-force check of every region
finds (also after evictions).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from proxsuite import proxqp
from weighted_cases import kkt_at_theta, weighted_states

from lexbus.bus_env.params import BusParams
from lexbus.controllers import WeightedMPC
from lexbus.controllers.weighted import WeightedSettings, _Regions

P = BusParams()
ENV_BOUNDS = ((-6.5, 1.5), 10.0)  # accel bounds (m/s^2) and jerk bound (m/s^3) of the env


@pytest.mark.parametrize("env_bounds", [None, ENV_BOUNDS])
def test_region_hits_are_the_minimisers(env_bounds: tuple | None) -> None:
    hot = WeightedMPC()
    cold = WeightedMPC(settings=WeightedSettings(max_regions=0))  # proxsuite (+ polish) always
    if env_bounds is not None:
        for m in (hot, cold):
            m._accel_bounds, m._max_jerk = env_bounds
    checked = 0
    for args, kwargs in weighted_states(240, seed=5):
        hits = hot.stats["region"]
        plan = hot.plan(*args, **kwargs)
        if hot.stats["region"] != hits + 1:
            continue
        checked += 1
        assert plan.status in ("optimal", "inaccurate")
        ref = cold.plan(*args, **kwargs)
        assert ref.status in ("optimal", "inaccurate")
        # The region map and the active-set point agree to round-off (measured <= 3e-9).
        np.testing.assert_allclose(plan.accel, ref.accel, atol=1e-7)
        np.testing.assert_allclose(plan.speed, ref.speed, atol=1e-7)
        q = hot._qp(kwargs.get("first_interval"))
        th = q.theta(args[0], args[1], args[2], plan.obstacle)
        g, b, l, u = q.vectors(th)
        r, inside = q.regions.find(th, hot.settings.region_tol)
        assert inside
        z = q.regions.X[r] @ th
        yz = q.regions.Y[r] @ th
        np.testing.assert_array_equal(z[: q.n], plan.accel[1:-1])
        # Every KKT condition at theta, from the problem's own data: equality, every finite
        # bound, stationarity with the region's multipliers, their signs, complementarity
        # (as proxsuite's results are checked in _kkt_ok; the active rows' slacks are ~1e-9
        # at bounds of ~50 m: the KKT map's accuracy with multipliers ~2e5).
        kkt_at_theta(q, z, yz, th, mult_tol=1e-9 * q.zscale)
        # proxsuite, warm-started at the region's primal-dual point, accepts it.
        qp = q.qp
        qp.update(g=g, b=b, l=l, u=u, update_preconditioner=False)
        qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
        qp.solve(z, yz[:1], yz[1:])
        assert float(np.max(np.abs(qp.results.x - z))) <= 1e-6
        if plan.status == "optimal":  # certified: also the minimiser at 100x the penalty
            zp = np.concatenate([plan.accel[1:-1], plan.comfort_slack, plan.collision_slack])
            assert q.polisher.stays_optimal(zp, [], [], g + 99.0 * q.dg, b, l, u, 300, tol=1e-6)
    assert checked >= 100


def test_hits_and_misses_give_the_same_plans_as_without_cache() -> None:
    # A closed-loop-like sequence: consecutive states along one braking manoeuvre.
    hot = WeightedMPC()
    cold = WeightedMPC(settings=WeightedSettings(max_regions=0))
    for m in (hot, cold):
        m._accel_bounds, m._max_jerk = ENV_BOUNDS
    v, x_stop = 11.11, 60.0
    for _ in range(40):
        args = (v, -0.5, 11.11, None)
        kwargs = {"stop_line": x_stop}
        a, b = hot.plan(*args, **kwargs), cold.plan(*args, **kwargs)
        np.testing.assert_allclose(a.accel, b.accel, atol=1e-7)
        v = max(v + 0.5 * (a.accel[0] + a.accel[1]) * 1.0, 0.0)
        x_stop -= max(a.position[1], 0.0)
    assert hot.stats["region"] >= 5


def _brute_force(regions: _Regions, theta: np.ndarray) -> np.ndarray:
    return np.array([float((regions.W[r] @ theta).min()) for r in range(regions.count)])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), capacity=st.integers(1, 5), adds=st.integers(1, 12))
def test_region_scan_matches_brute_force(seed: int, capacity: int, adds: int) -> None:
    rng = np.random.default_rng(seed)
    p, n_check, nz = 5, 9, 3
    regions = _Regions(capacity, n_check, nz, 2, p)
    for _ in range(adds):
        # Region rows: theta-dependent ones, constant ones, exactly vanishing ones, padding.
        n_rows = int(rng.integers(1, n_check + 1))
        W = rng.normal(size=(n_rows, p))
        kind = rng.integers(0, 3, size=n_rows)
        W[kind == 1, :-1] = 0.0  # constant
        W[kind == 2] = 0.0  # vanishing
        before = regions.last_hit[: regions.count].copy()
        starts_before = regions._starts.copy()
        sizes_before = regions._sizes[: regions.count].copy()
        full = regions.count == capacity
        X = rng.normal(size=(nz, p))
        regions.add(W, X, rng.normal(size=(2, p)), bool(rng.integers(2)))
        n_dep = int(np.sum(np.abs(W[:, :-1]).max(axis=1) > 0.0))
        if full:  # the least recently used region was replaced
            r = int(np.argmin(before))
            np.testing.assert_array_equal(regions.X[r], X)
            if n_dep <= sizes_before[r]:  # it fits: written in place, nothing else moves
                np.testing.assert_array_equal(regions._starts, starts_before)
        # The scan holds every region's theta-dependent rows, in region order, each followed
        # by rows that never bind (0, .., 0, inf) up to its size (what a replaced region with
        # more rows left; one such row for a region with none), and nothing else.
        never = np.r_[np.zeros(p - 1), np.inf]
        cols = []
        for r in range(regions.count):
            dep = regions.W[r][np.abs(regions.W[r][:, :-1]).max(axis=1) > 0.0]
            size = int(regions._sizes[r])
            assert size >= max(len(dep), 1)
            cols.append(np.vstack([dep, np.tile(never, (size - len(dep), 1))]))
        np.testing.assert_array_equal(regions._scan_t, np.concatenate(cols).T)
        for _ in range(5):
            theta = np.r_[rng.normal(size=p - 1), 1.0]
            mins = _brute_force(regions, theta)
            tol = float(rng.choice([1e-9, 0.5, 2.0]))
            r, inside = regions.find(theta, tol)
            assert mins[r] >= mins.max() - 1e-12  # the least violated region
            assert inside == (mins[r] >= -tol)
            if inside:
                assert regions.last_hit[r] == regions.clock


def test_independent_rows_match_gram_schmidt() -> None:
    # Candidate active sets with dependent rows (repeated rows, both sides of a row, the
    # degenerate speed rows at rest) and without: the QR shortcut and the row-by-row
    # Gram-Schmidt pick the same rows.
    mpc = WeightedMPC()
    mpc._accel_bounds, mpc._max_jerk = ENV_BOUNDS
    mpc.plan(0.0, 0.0, 11.11, 0.0)
    q = mpc._qp(None)
    rng = np.random.default_rng(1)

    def gram_schmidt(cand: np.ndarray) -> list[int]:
        basis = [q.A[0] / np.linalg.norm(q.A[0])]
        kept: list[int] = []
        for i in cand:
            if len(basis) == q.nz:
                break
            c = q.C[i]
            v = c - sum((b @ c) * b for b in basis)
            if np.linalg.norm(v) > 1e-9 * np.linalg.norm(c):
                basis.append(v / np.linalg.norm(v))
                kept.append(int(i))
        return kept

    speed = np.flatnonzero(q.kinds == "speed")
    for trial in range(60):
        k = int(rng.integers(0, q.nz + 8))
        cand = rng.choice(q.m, size=k, replace=False)
        if trial % 3 == 1 and k:
            cand = np.r_[cand[: k // 2], cand[: k // 2]]  # repeated rows
        if trial % 3 == 2:
            cand = np.r_[rng.permutation(speed), cand]  # 2K - 1 speed rows, K - 1 free u
        upper = rng.integers(0, 2, size=len(cand)).astype(bool)
        rows, sides = q._independent(cand.astype(int), upper)
        expected = gram_schmidt(cand)
        assert rows.tolist() == expected
        pos = [int(np.flatnonzero(cand == i)[0]) for i in expected]
        np.testing.assert_array_equal(sides, upper[pos])
