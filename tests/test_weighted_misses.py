"""WeightedMPC's region misses: the region walk (a parametric active-set step from the least
violated cached region) and the range-space KKT maps of the regions.

A miss that the walk settles must give the plan proxsuite's path gives (the unique minimiser of
the strictly convex QP), pass the same exact check at theta (it is cached as a region), and the
walk must leave to proxsuite what it cannot settle. The compiled pieces (Cholesky updates, the
KKT maps) are checked against plain NumPy.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from weighted_cases import kkt_at_theta, rescaled_clarabel, weighted_states

from lexbus.controllers import WeightedMPC
from lexbus.controllers.weighted import WeightedSettings
from lexbus.controllers.weighted_polish import (
    WALK_DEPENDENT,
    WALK_INFEASIBLE,
    WALK_OK,
    WALK_STEPS,
    _chol_delete,
    _chol_rebuild,
)

ENV_BOUNDS = ((-6.5, 1.5), 10.0)  # accel bounds (m/s^2) and jerk bound (m/s^3) of the env
# Every miss to proxsuite (+ polish), as before the walk (no seeded regions: 90 proxsuite solves
# per grid otherwise).
NO_WALK = WeightedSettings(walk_max_steps=0, seed_regions=False)
NO_CACHE = WeightedSettings(max_regions=0)  # no regions at all: proxsuite from scratch
UNSEEDED = WeightedSettings(seed_regions=False)  # only the regions of the states planned for


def _mpcs(*settings_: WeightedSettings | None, env: bool = False) -> list[WeightedMPC]:
    out = [WeightedMPC(settings=s) for s in settings_]
    if env:
        for m in out:
            m._accel_bounds, m._max_jerk = ENV_BOUNDS
    return out


@pytest.mark.parametrize("env", [False, True])
def test_walk_misses_give_the_proxsuite_plans(env: bool) -> None:
    # Unseeded, so that most first visits are walks (the seeded regions' plans are compared
    # with these in test_seeded_regions_shorten_the_first_misses).
    walk, no_walk, cold = _mpcs(UNSEEDED, NO_WALK, NO_CACHE, env=env)
    checked = 0
    for args, kwargs in weighted_states(160, seed=3 + env):
        before = walk.stats["walk"]
        plan = walk.plan(*args, **kwargs)
        ref, ref_cold = no_walk.plan(*args, **kwargs), cold.plan(*args, **kwargs)
        # The unique minimiser, whichever path found it (measured <= 5e-9 m/s^2).
        np.testing.assert_allclose(plan.accel, ref.accel, atol=1e-7)
        np.testing.assert_allclose(plan.accel, ref_cold.accel, atol=1e-7)
        np.testing.assert_allclose(plan.speed, ref.speed, atol=1e-7)
        if walk.stats["walk"] == before:
            continue
        checked += 1
        assert plan.status in ("optimal", "inaccurate")
        assert ref.status in ("optimal", "inaccurate")
        # The walk's result was checked at theta and cached: the same state is a region hit
        # with the same plan, and that region's maps meet every KKT condition there.
        q = walk._qp(kwargs.get("first_interval"))
        th = q.theta(args[0], args[1], args[2], plan.obstacle)
        r, inside = q.regions.find(th, walk.settings.region_tol)
        assert inside
        z = q.regions.X[r] @ th
        np.testing.assert_array_equal(z[: q.n], plan.accel[1:-1])
        kkt_at_theta(q, z, q.regions.Y[r] @ th, th)
        hits = walk.stats["region"]
        again = walk.plan(*args, **kwargs)
        assert walk.stats["region"] == hits + 1
        np.testing.assert_array_equal(again.accel, plan.accel)
    # Most misses are settled by the walk (measured: all but ~1 in 60 on the perf states).
    q = walk._qp(None)
    assert checked >= 60
    assert walk.stats["walk"] >= 5 * q.walk_failures
    assert no_walk.stats["walk"] == 0 and cold.stats["walk"] == 0


def test_walk_falls_back_to_proxsuite_when_it_must() -> None:
    # A state far from the only cached region (at 11.11 m/s, 30 m from an obstacle) needs
    # many active-set changes: with a budget of one change the walk gives up and proxsuite
    # solves it, with the plan of the unrestricted walk and of the proxsuite path.
    short, = _mpcs(WeightedSettings(walk_max_steps=1, seed_regions=False))
    walk, no_walk = _mpcs(UNSEEDED, NO_WALK)
    for m in (short, walk, no_walk):
        m.plan(11.11, 0.0, 11.11, 30.0)  # cold: proxsuite, one region cached
    state = (8.0, 0.0, 11.11, 60.0)
    q = short._qp(None)
    plan = short.plan(*state)
    assert q.last_walk is not None and q.last_walk[0] == WALK_STEPS
    assert q.walk_failures == 1 and short.stats["walk"] == 0
    assert short.stats["near"] + short.stats["polish"] + short.stats["cold"] == 2
    ref_walk, ref = walk.plan(*state), no_walk.plan(*state)
    assert walk.stats["walk"] == 1 and walk._qp(None).last_walk[1] > 1
    for p in (plan, ref_walk):
        assert p.status in ("optimal", "inaccurate")
        np.testing.assert_allclose(p.accel, ref.accel, atol=1e-7)


def test_walk_into_an_infeasible_hard_set_falls_back() -> None:
    # 0.1 m/s while braking at 3 m/s^2: v >= 0 cannot hold with |a| <= a_max. The walk from a
    # cached region finds a dependent hard row blocking with no multiplier to make room for
    # it (measured after 7-29 changes from various cached regions) and leaves it to
    # proxsuite; the plan is the strict LexMPC's, "infeasible", as without the walk.
    walk, no_walk = _mpcs(UNSEEDED, NO_WALK)
    for m in (walk, no_walk):
        m.plan(2.0, -0.5, 11.11, 30.0)
    plan, ref = walk.plan(0.1, -3.0, 11.11, 30.0), no_walk.plan(0.1, -3.0, 11.11, 30.0)
    q = walk._qp(None)
    assert q.walk_failures == 1 and walk.stats["walk"] == 0
    assert q.last_walk[0] == WALK_INFEASIBLE
    assert plan.status == ref.status == "infeasible"
    np.testing.assert_allclose(plan.accel, ref.accel, atol=1e-7)


def test_walk_from_a_dependent_start_reports_it() -> None:
    m, = _mpcs(None)
    m.plan(11.11, 0.0, 11.11, 30.0)
    q = m._qp(None)
    regions = q.regions
    k = int(regions.nact[0])
    act, side, th0 = regions.act[0, :k], regions.side[0, :k], regions.theta0[0]
    assert q.walker.walk(act, side, th0, th0, 10)[::3] == (WALK_OK, 0)  # already there
    # The same row twice, or more rows than variables: not independent.
    act2, side2 = act.copy(), side.copy()
    act2[-1], side2[-1] = act[-2], side[-2]
    assert q.walker.walk(act2, side2, th0, th0, 10)[0] == WALK_DEPENDENT
    act3, side3 = np.r_[act, act[-1]], np.r_[side, side[-1]]
    assert len(act3) > q.nz
    assert q.walker.walk(act3, side3, th0, th0, 10)[0] == WALK_DEPENDENT


@settings(max_examples=40, deadline=None)
@given(
    v0=st.floats(0.0, 11.11),
    a0=st.floats(-2.5, 1.0),
    # v_des ~ 0 with the bus nearly at rest: the corner test below.
    vdes=st.floats(0.5, 11.11),
    obstacle=st.one_of(st.none(), st.floats(-2.0, 110.0)),
    first=st.one_of(st.none(), st.sampled_from([0.1, 0.3, 0.5, 0.9])),
    stop_line=st.booleans(),
)
def test_random_states_match_the_proxsuite_path(
    pair: tuple[WeightedMPC, WeightedMPC], v0: float, a0: float, vdes: float,
    obstacle: float | None, first: float | None, stop_line: bool,
) -> None:
    walk, no_walk = pair
    kwargs = {"first_interval": first}
    if stop_line:
        kwargs["stop_line"], obstacle = obstacle, None
    plan = walk.plan(v0, a0, vdes, obstacle, **kwargs)
    ref = no_walk.plan(v0, a0, vdes, obstacle, **kwargs)
    assert (plan.status == "infeasible") == (ref.status == "infeasible")
    assert (plan.status in ("optimal", "inaccurate")) == (ref.status in ("optimal", "inaccurate"))
    np.testing.assert_allclose(plan.accel, ref.accel, atol=1e-7)
    np.testing.assert_allclose(plan.position, ref.position, atol=1e-6)


@pytest.fixture(scope="module")
def pair() -> tuple[WeightedMPC, WeightedMPC]:
    """A walk and a no-walk controller bound to env limits, warmed by the same 120 states."""
    walk, no_walk = _mpcs(None, NO_WALK, env=True)
    for args, kwargs in weighted_states(80, seed=9):
        walk.plan(*args, **kwargs)
        no_walk.plan(*args, **kwargs)
    return walk, no_walk


@settings(max_examples=15, deadline=None)
@given(
    v0=st.sampled_from([0.0, 1e-6, 1e-5, 1e-3, 1e-2]),
    a0=st.sampled_from([0.0, 1e-6, -1e-6]),
    vdes=st.sampled_from([0.0, 1e-6, 1e-5, 1e-3]),
    obstacle=st.one_of(st.none(), st.floats(5.0, 100.0)),
    first=st.one_of(st.none(), st.sampled_from([0.1, 0.3, 0.5, 0.9])),
)
def test_near_rest_with_tiny_desired_speed_walk_is_exact(
    pair: tuple[WeightedMPC, WeightedMPC], v0: float, a0: float, vdes: float,
    obstacle: float | None, first: float | None,
) -> None:
    # A bus (nearly) at rest asked for v_des ~ 0..1e-3: the objective's gradient and the
    # speed rows' multipliers are ~1e-6, so a multiplier tolerance relative to the penalty
    # (2e5) would not see a wrong sign (the walk's and the regions' are ~1e-8..2e-7 in
    # absolute terms). A plan the walk found meets the KKT conditions at theta with
    # multipliers of the right sign to 1e-7 (absolute), and matches Clarabel on the same
    # rescaled QP (measured within ~2e-7, Clarabel's own accuracy at this scale). The
    # proxsuite path (when the walk fails) accepts nearly optimal points (slacks within
    # feasibility_tol, not cached) and is up to ~1.5e-6 m/s^2 off here (measured), so it is
    # not the reference, and the other plans are held to 5e-6 only.
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("Clarabel not installed")
    walk, _ = pair
    kwargs = {"first_interval": first}
    before = walk.stats["walk"]
    plan = walk.plan(v0, a0, vdes, obstacle, **kwargs)
    q = walk._qp(first)
    th = q.theta(v0, a0, vdes, plan.obstacle)
    status, zc = rescaled_clarabel(cp, q, th)
    assert status in ("optimal", "optimal_inaccurate") and plan.status == "optimal"
    walked = walk.stats["walk"] > before
    np.testing.assert_allclose(plan.accel[1:-1], zc[: q.n], atol=1e-6 if walked else 5e-6)
    if walked:
        r, inside = q.regions.find(th, walk.settings.region_tol)
        assert inside
        kkt_at_theta(q, q.regions.X[r] @ th, q.regions.Y[r] @ th, th, mult_tol=1e-7)


def test_plans_are_deterministic() -> None:
    # Same inputs in the same order: bit-identical plans and statuses (two fresh instances).
    runs = []
    for _ in range(2):
        m, = _mpcs(None, env=True)
        runs.append([m.plan(*a, **k) for a, k in weighted_states(60, seed=17)])
        assert m.stats["walk"] > 0
    for p, r in zip(*runs, strict=True):
        np.testing.assert_array_equal(p.accel, r.accel)
        assert p.status == r.status


def test_range_space_maps_match_the_kkt_lu() -> None:
    # The regions' KKT maps (Cholesky of the Schur complement, one refinement step) against an
    # LU of the full KKT matrix, on the active sets the regions hold and on random
    # independent subsets of them; the refined maps meet their own equations to round-off.
    m, = _mpcs(None)
    for args, kwargs in weighted_states(60, seed=23)[:60]:  # the perf states: the paper's grid
        m.plan(*args, **kwargs)
    q = m._qp(None)
    rng = np.random.default_rng(4)
    sets = [(q.regions.act[r, : q.regions.nact[r]], q.regions.side[r, : q.regions.nact[r]])
            for r in range(q.regions.count)]
    for act, side in list(sets):
        keep = np.r_[True, rng.random(len(act) - 1) < 0.6]
        sets.append((act[keep], side[keep]))
    for act, side in sets:
        rs = q.walker.maps(np.ascontiguousarray(act), np.ascontiguousarray(side))
        lu = q._kkt_lu(act[1:] - 1, side[1:] > 0)
        assert rs is not None and lu is not None
        (X, Lam), (Xl, Laml) = rs, lu
        np.testing.assert_allclose(X, Xl, atol=1e-7, rtol=0)
        np.testing.assert_allclose(Lam / q.zscale, Laml / q.zscale, atol=1e-9, rtol=0)
        E = np.vstack([q.A, q.C[act[1:] - 1]])
        bound = np.vstack([q.B, np.where(side[1:, None] > 0, q.Um[act[1:] - 1],
                                         q.Lm[act[1:] - 1])])
        # Residuals at the level of round-off in the products, relative ~3e-16 (the LU's
        # reach ~3e-11, measured).
        Gx = np.column_stack([q.G, q.dg])
        res = np.abs(E @ X[:, :-1] - bound)
        assert np.all(res <= 1e-14 * (1.0 + np.abs(E) @ np.abs(X[:, :-1])))
        stat = np.abs(q.H @ X + Gx + E.T @ Lam)
        assert np.all(stat <= 1e-14 * (1.0 + np.abs(q.H) @ np.abs(X) + np.abs(Gx)
                                       + np.abs(E.T) @ np.abs(Lam)))


def test_regions_keep_the_cholesky_factor_the_walk_starts_from() -> None:
    # Every cached region made by the range-space maps keeps the Cholesky factor of its
    # M[act, act] (a fresh factor to round-off, though it may come from the walk's updates),
    # and a walk that starts from it ends where a walk that refactors ends.
    m, = _mpcs(None)
    states = weighted_states(80, seed=29)
    for args, kwargs in states[:60]:
        m.plan(*args, **kwargs)
    q = m._qp(None)
    R, w = q.regions, q.walker
    with_factor = [r for r in range(R.count) if R.nL[r] > 0]
    assert len(with_factor) >= 0.9 * R.count
    for r in with_factor:
        k = int(R.nact[r])
        assert R.nL[r] == k
        act = R.act[r, :k]
        ref = np.linalg.cholesky(w.M[np.ix_(act, act)])
        np.testing.assert_allclose(np.tril(R.L[r, :k, :k]), ref, atol=1e-9 * np.abs(ref).max())
    walked = 0
    for args, kwargs in states[60:]:
        if kwargs.get("first_interval") is not None:
            continue
        th = q.theta(args[0], args[1], args[2], m.obstacle_bounds(q.motion.times, args[3]))
        r, inside = R.find(th, m.settings.region_tol)
        if inside or R.nL[r] == 0:
            continue
        k = int(R.nact[r])
        act, side, th0 = R.act[r, :k], R.side[r, :k], R.theta0[r]
        stored = w.walk(act, side, th0, th, 40, R.L[r])
        fresh = w.walk(act, side, th0, th, 40)
        assert stored[0] == fresh[0] == WALK_OK
        plans = [w.maps(a, sd) for _, a, sd, _, _ in (stored, fresh)]
        assert plans[0] is not None and plans[1] is not None
        np.testing.assert_allclose(plans[0][0][:, :-1] @ th, plans[1][0][:, :-1] @ th,
                                   atol=1e-9)
        walked += 1
    assert walked >= 3


def test_seeded_regions_shorten_the_first_misses() -> None:
    # A new grid caches the regions of the canonical braking states: they are region hits at
    # once, and the perf benchmark's first states miss less and walk shorter than without
    # them (measured over 6 x 1000 states: misses 63 -> 26, walks of > 10 changes 9 -> 1.7
    # per 1000), with the same plans.
    seeded, bare = _mpcs(None, UNSEEDED)
    for m in (seeded, bare):
        m.plan(11.11, 0.0, 11.11, 30.0)
    q, qb = seeded._qp(None), bare._qp(None)
    assert qb.regions.count == 1 and q.regions.count >= 30
    hits = seeded.stats["region"]
    for v0, a0, vdes, obs in q.seed_states():
        seeded.plan(v0, a0, vdes, obs)
    assert seeded.stats["region"] == hits + len(q.seed_states())
    steps = {id(seeded): [], id(bare): []}
    for args, kwargs in weighted_states(60, seed=31):
        if kwargs.get("first_interval") is not None:
            continue
        plans = []
        for m, qq in ((seeded, q), (bare, qb)):
            qq.last_walk = None
            hits = m.stats["region"]
            plans.append(m.plan(*args, **kwargs))
            if m.stats["region"] == hits:
                steps[id(m)].append(qq.last_walk[1] if qq.last_walk else 99)
        np.testing.assert_allclose(plans[0].accel, plans[1].accel, atol=1e-7)
    assert len(steps[id(seeded)]) < len(steps[id(bare)])
    assert sum(steps[id(seeded)]) < sum(steps[id(bare)])


def test_cholesky_row_deletion_matches_a_new_factor() -> None:
    rng = np.random.default_rng(0)
    for _ in range(30):
        n = int(rng.integers(2, 12))
        F = rng.normal(size=(n + 3, n + 3))
        M = F @ F.T + 0.1 * np.eye(n + 3)
        act = rng.permutation(n + 3)[:n].astype(np.int64)
        L = np.zeros((n + 1, n + 1))
        assert _chol_rebuild(M, act, n, L) > 0
        pos = int(rng.integers(0, n))
        _chol_delete(L, n, pos, np.empty(n + 1))
        rest = np.delete(act, pos)
        ref = np.linalg.cholesky(M[np.ix_(rest, rest)])
        np.testing.assert_allclose(np.tril(L[: n - 1, : n - 1]), ref, atol=1e-10)
