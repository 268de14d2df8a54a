"""WeightedMPC's solver core: one warm-started DAQP solve of the rescaled QP (11), its KKT check,
the exact-penalty certificate, the reference backend and the bounded cache of grids."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from weighted_cases import ENV_BOUNDS, kkt_at_theta, rescaled_clarabel, weighted_states

from lexbus.controllers import WeightedMPC
from lexbus.controllers.daqp_qp import SOLVED
from lexbus.controllers.weighted import WeightedSettings


def _mpc(env: bool = False, **kwargs) -> WeightedMPC:
    mpc = WeightedMPC(**kwargs)
    if env:
        mpc.set_actuator_limits(*ENV_BOUNDS)
    return mpc


def _solve(mpc: WeightedMPC, args: tuple, kwargs: dict):
    """The plan, and the grid's (z, lambda) and theta of the same state."""
    plan = mpc.plan(*args, **kwargs)
    grid = mpc._grid(kwargs.get("first_interval"))
    q = grid.qp
    th = q.theta(args[0], args[1], args[2], plan.obstacle)
    q.fill(th, grid.solver.data)
    z, lam, status = grid.solver.solve()
    return plan, grid, th, z, lam, status


@pytest.mark.parametrize("env", [False, True])
def test_solutions_meet_every_kkt_condition(env: bool) -> None:
    # DAQP's primal-dual result, checked row by row by code independent of WeightedQP.kkt_ok.
    mpc = _mpc(env)
    checked = 0
    for args, kwargs in weighted_states(80, seed=5 + env):
        plan, grid, th, z, lam, status = _solve(mpc, args, kwargs)
        if plan.status == "infeasible":
            continue
        assert status == SOLVED and plan.status in ("optimal", "inaccurate")
        np.testing.assert_allclose(z[: grid.qp.n], plan.accel[1:-1], atol=1e-12)
        kkt_at_theta(grid.qp, z, lam, th)
        checked += 1
    assert checked >= 110


def test_warm_starts_give_the_plans_of_cold_solves() -> None:
    # The warm start (the previous plan's working set) changes the path, not the minimiser.
    warm = _mpc(True)
    for args, kwargs in weighted_states(60, seed=11):
        plan = warm.plan(*args, **kwargs)
        cold = _mpc(True).plan(*args, **kwargs)  # a fresh grid: DAQP from the equality alone
        assert plan.status == cold.status
        np.testing.assert_allclose(plan.accel, cold.accel, atol=1e-9)
    assert warm.stats["warm"] >= 80


def test_matches_clarabel_on_random_states() -> None:
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("Clarabel not installed")
    mpc = _mpc(True)
    worst = 0.0
    for args, kwargs in weighted_states(40, seed=13):
        plan = mpc.plan(*args, **kwargs)
        q = mpc._grid(kwargs.get("first_interval")).qp
        status, zc = rescaled_clarabel(cp, q, q.theta(args[0], args[1], args[2], plan.obstacle))
        if status not in ("optimal", "optimal_inaccurate"):
            assert plan.status == "infeasible"
            continue
        worst = max(worst, float(np.max(np.abs(plan.accel[1:-1] - zc[: q.n]))))
    assert worst <= 1e-7, worst  # measured ~2e-11 (Clarabel's own accuracy)


def test_proxsuite_backend_gives_the_same_plans() -> None:
    # The reference backend (slow: proxsuite needs 10^2-10^4 iterations on some of these).
    prox_settings = WeightedSettings(backend="proxsuite", eps_abs=1e-8, max_iter=200)
    daqp_mpc, prox = _mpc(True), _mpc(True, settings=prox_settings)
    compared = 0
    for args, kwargs in weighted_states(20, seed=17)[:20]:
        a, b = daqp_mpc.plan(*args, **kwargs), prox.plan(*args, **kwargs)
        if a.status == "infeasible":
            assert b.status in ("infeasible", "fallback")
            continue
        assert b.status in ("optimal", "inaccurate")
        np.testing.assert_allclose(a.accel, b.accel, atol=1e-6)  # measured <= 1.3e-8
        compared += 1
    assert compared >= 15
    assert prox.stats["warm"] + prox.stats["cold"] >= 8  # passed the check


@settings(max_examples=15, deadline=None)
@given(
    v0=st.sampled_from([0.0, 1e-6, 1e-5, 1e-3, 1e-2]),
    a0=st.sampled_from([0.0, 1e-6, -1e-6]),
    vdes=st.sampled_from([0.0, 1e-6, 1e-5, 1e-3]),
    obstacle=st.one_of(st.none(), st.floats(5.0, 100.0)),
    first=st.one_of(st.none(), st.sampled_from([0.1, 0.3, 0.5, 0.9])),
)
def test_near_rest_with_tiny_desired_speed_is_exact(v0: float, a0: float, vdes: float,
                                                    obstacle: float | None,
                                                    first: float | None) -> None:
    # A bus (nearly) at rest asked for v_des ~ 0..1e-3: the speed rows' multipliers are ~1e-6,
    # far below the penalty's 2e5; signs checked to 1e-7 absolute, plan as Clarabel's.
    cp = pytest.importorskip("cvxpy")
    if "CLARABEL" not in cp.installed_solvers():
        pytest.skip("Clarabel not installed")
    mpc = _mpc(True)
    plan, grid, th, z, lam, _ = _solve(mpc, (v0, a0, vdes, obstacle), {"first_interval": first})
    assert plan.status == "optimal"
    kkt_at_theta(grid.qp, z, lam, th, mult_tol=1e-7)
    status, zc = rescaled_clarabel(cp, grid.qp, th)
    assert status in ("optimal", "optimal_inaccurate")
    np.testing.assert_allclose(plan.accel[1:-1], zc[: grid.qp.n], atol=1e-6)


def test_certificate_agrees_with_a_hundredfold_penalty() -> None:
    # "optimal" (certified for (11)) plans are the minimisers at 100x the penalty as well; the
    # cached active sets give the same answers as fresh tests.
    mpc, big = _mpc(True), _mpc(True, settings=WeightedSettings(penalty=1e7))
    certified = 0
    for args, kwargs in weighted_states(100, seed=19):
        plan = mpc.plan(*args, **kwargs)
        if plan.status != "optimal":
            continue
        np.testing.assert_allclose(big.plan(*args, **kwargs).accel, plan.accel, atol=1e-6)
        certified += 1
    assert certified >= 130
    cert = mpc._grid(None).certificate
    assert 0 < len(cert) <= cert.capacity


def test_plans_are_deterministic() -> None:
    # Same inputs in the same order: bit-identical plans and statuses (two fresh instances).
    runs = []
    for _ in range(2):
        m = _mpc(True)
        runs.append([m.plan(*a, **k) for a, k in weighted_states(40, seed=23)])
    for p, r in zip(*runs, strict=True):
        np.testing.assert_array_equal(p.accel, r.accel)
        assert p.status == r.status


def test_reset_forgets_warm_starts() -> None:
    # After reset() a controller plans bit for bit as a fresh one, whatever it planned before
    # (an episode then replays alike after other episodes).
    states = [(args, {"first_interval": first})
              for args, _ in weighted_states(30, seed=29) for first in (None, 0.4)]
    used = _mpc(True)
    for args, kwargs in states[::-1]:
        used.plan(*args, **kwargs)
    used.reset()
    fresh = _mpc(True)
    for args, kwargs in states:
        a, b = used.plan(*args, **kwargs), fresh.plan(*args, **kwargs)
        np.testing.assert_array_equal(a.accel, b.accel)
        assert a.status == b.status


def _rss_bytes() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096


def test_grid_cache_is_bounded() -> None:
    # Random first intervals: a grid each; the least recently used are dropped at max_grids
    # and the memory stays bounded.
    if not Path("/proc/self/statm").exists():
        pytest.skip("needs /proc")
    cap = 16
    mpc = WeightedMPC(settings=WeightedSettings(max_grids=cap))
    rng = np.random.default_rng(0)

    def run(n: int) -> None:
        for _ in range(n):
            mpc.plan(float(rng.uniform(0, 11.11)), float(rng.uniform(-1, 0.5)), 11.11,
                     float(rng.uniform(5, 90)), first_interval=float(rng.uniform(0.05, 0.99)))
            assert mpc.cached_grids <= cap

    run(2 * cap)
    before = _rss_bytes()
    run(300)
    assert mpc.cached_grids == cap
    assert _rss_bytes() - before < 20e6  # measured: ~0 (each grid ~0.2 MB)
    # the grids in use stay; a grid dropped is rebuilt with the same plans
    plan = mpc.plan(8.0, -0.5, 11.11, 40.0, first_interval=0.5)
    assert mpc.cached_grids == cap
    np.testing.assert_allclose(WeightedMPC().plan(8.0, -0.5, 11.11, 40.0,
                                                  first_interval=0.5).accel, plan.accel,
                               atol=1e-9)


def test_first_intervals_equal_to_round_off_share_a_grid() -> None:
    mpc = WeightedMPC()
    mpc.plan(5.0, 0.0, 11.11, 50.0, first_interval=0.3)
    mpc.plan(5.0, 0.0, 11.11, 50.0, first_interval=0.1 + 0.2)  # 0.30000000000000004
    mpc.plan(5.0, 0.0, 11.11, 50.0, first_interval=1.0)
    mpc.plan(5.0, 0.0, 11.11, 50.0)  # the paper's grid, as first_interval = T
    assert mpc.cached_grids == 2


def test_first_plan_in_a_fresh_process_is_fast() -> None:
    # No compilation on the path of (11): the first plan sets up one DAQP model.
    code = ("import time\n"
            "from lexbus.controllers.weighted import WeightedMPC\n"
            "t = time.perf_counter()\n"
            "plan = WeightedMPC().plan(11.11, 0.0, 11.11, 30.0)\n"
            "print(time.perf_counter() - t, plan.status)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    assert out[1] == "optimal"
    assert float(out[0]) < 0.1  # measured ~3 ms
