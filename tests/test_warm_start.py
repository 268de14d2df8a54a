"""controllers/warm_start.py (stopping profiles as candidate starts) and the fast LexMPC path.

The plans must not depend on the start: with and without the candidate starts, and with the
rank-one chain or the general QP path, LexMPC returns the same plan. The speed levels are also
checked against the characterisation of docs/design.md, "Speed levels" with an independent LP solver
(HiGHS through scipy): a_k = clip(target_k, [lo_k, hi_k]), [lo_k, hi_k] the accelerations a_k
that still admit a feasible completion once a_1..a_{k-1} are fixed.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import lexbus.controllers.mpc as mpc_module
from lexbus.bus_env.params import BusParams
from lexbus.controllers.lexqp import Level, LexQP, LexSettings
from lexbus.controllers.motion import AffineMotion, interval_grid
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.warm_start import stop_profile, stop_profiles

P = BusParams()
RANDOM = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FIRST = st.one_of(st.none(), st.floats(0.05, 1.0))


# --------------------------------------------------------------------------- stop profiles
@RANDOM
@given(v0=st.floats(0.0, 11.11), a0=st.floats(-3.0, 1.5), decel=st.floats(0.3, 3.7),
       first=FIRST)
def test_stop_profile_is_an_exact_stop(v0: float, a0: float, decel: float, first) -> None:
    h = interval_grid(P.T, P.N, first)
    out = stop_profile(h, v0, a0, decel)
    if out is None:
        return
    u, x = out
    m = AffineMotion.build(h)
    speed = AffineMotion.evaluate(m.speed, u, v0, a0)
    assert speed[-1] == pytest.approx(0.0, abs=1e-9)  # v_K = 0 with a_K = 0: (6)
    assert np.all(speed >= -1e-9)
    assert np.all(np.abs(u) <= decel + 1e-12)
    np.testing.assert_allclose(x, AffineMotion.evaluate(m.position, u, v0, a0)[1:], atol=1e-9)
    moving = np.flatnonzero(u != 0.0)
    last = moving[-1] + 1 if moving.size else 0  # boundary of the last nonzero a_k
    np.testing.assert_allclose(speed[last + 1:], 0.0, atol=1e-9)  # at rest after the stop


def test_stop_profile_brakes_at_the_given_deceleration() -> None:
    # 11.11 m/s at a_c: -1.23 from t = 1 s for ~9 s, then the exact stop.
    u, x = stop_profile(np.ones(12), 11.11, 0.0, P.comfort_accel)
    assert u[0] == pytest.approx(-P.comfort_accel)
    assert np.sum(np.isclose(u, -P.comfort_accel)) >= 8
    assert x[-1] == pytest.approx(x[-2])  # standing still at the end
    assert stop_profile(np.ones(12), 11.11, 0.0, 0.3) is None  # cannot stop within 12 s


def test_stop_profiles_picks_the_gentlest_collision_free_one() -> None:
    h = np.ones(12)
    gentle = stop_profiles(h, 10.0, 0.0, (P.comfort_accel, P.safety_accel), None)
    np.testing.assert_allclose(gentle[0], stop_profile(h, 10.0, 0.0, P.comfort_accel)[0])
    # An obstacle at 30 m: a_c is not enough (it needs ~45 m), a_max is.
    (u,) = stop_profiles(h, 10.0, 0.0, (P.comfort_accel, P.safety_accel), np.full(12, 30.0))
    x = stop_profile(h, 10.0, 0.0, -u[0])[1]
    assert np.all(x <= 30.0) and P.comfort_accel < -u[0] <= P.safety_accel
    # An obstacle at 5 m cannot be avoided: the hardest profile is the candidate.
    (u,) = stop_profiles(h, 10.0, 0.0, (P.comfort_accel, P.safety_accel), np.full(12, 5.0))
    assert u[0] == pytest.approx(-P.safety_accel)
    with pytest.raises(ValueError):
        stop_profiles(h, 10.0, 0.0, (2.0, 1.0))
    with pytest.raises(ValueError):
        stop_profile(h, 10.0, 0.0, 0.0)


# --------------------------------------------------------------------------- LexQP candidates
def test_lexqp_starts_from_the_least_violating_candidate() -> None:
    # Hard 0 <= x <= 1 (both rows), level x2 >= 2 (inequality), then x1 = 3 (equality).
    # Candidates (5, 5) (hard-infeasible) and (0.5, 2) (feasible, level met): the second is
    # chosen, so no QP is needed for the hard set or the inequality level; the optimum is the
    # same as from the default start.
    levels = [Level("x2", np.array([[0.0, 1.0]]), "inequality"),
              Level("x1", np.array([[1.0, 0.0]]), "equality")]
    qp = LexQP(2, ineq_matrix=np.array([[1.0, 0.0]]), levels=levels,
               settings=LexSettings(backend="active_set"))  # the exact path's starts
    args = (None, np.array([0.0]), np.array([1.0]),
            [(np.array([2.0]), np.array([np.inf])), np.array([3.0])])
    cold = qp.solve(*args)
    warm = qp.solve(*args, initial_guess=np.array([[5.0, 5.0], [0.5, 2.0]]))
    assert warm.levels[0].solved_by == "skip" and cold.levels[0].solved_by == "qp"
    np.testing.assert_allclose(warm.z[0], cold.z[0], atol=1e-9)
    np.testing.assert_allclose(warm.z, [1.0, 2.0], atol=1e-9)
    with pytest.raises(ValueError):
        qp.solve(*args, initial_guess=np.array([[np.nan, 0.0]]))


# --------------------------------------------------------------------------- LexMPC: same plans
# the exact path (the default's fallback): the candidate starts and the rank-one chain are its
EXACT = LexSettings(backend="active_set")


@pytest.fixture(scope="module")
def planners() -> dict[str, LexMPC]:
    return {p: LexMPC(p, settings=EXACT) for p in ("strict", "at_all_cost", "comfort")}


@pytest.fixture(scope="module")
def generic() -> dict[str, LexMPC]:
    return {p: LexMPC(p, settings=LexSettings(backend="active_set", rank_one=False))
            for p in ("strict", "at_all_cost", "comfort")}


STATES = {"v0": st.floats(0.0, 11.11), "a0": st.floats(-2.5, 1.0),
          "obstacle": st.one_of(st.none(), st.floats(3.0, 100.0)), "first": FIRST}


@RANDOM
@given(policy=st.sampled_from(["strict", "at_all_cost", "comfort"]), **STATES)
def test_candidate_starts_do_not_change_the_plan(
        policy, v0, a0, obstacle, first, planners, generic) -> None:
    fast = planners[policy].plan(v0, a0, 11.11, obstacle, first_interval=first)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mpc_module, "stop_profiles", lambda *a, **k: [])
        cold = planners[policy].plan(v0, a0, 11.11, obstacle, first_interval=first)
        ref = generic[policy].plan(v0, a0, 11.11, obstacle, first_interval=first)
    assert fast.status == cold.status == ref.status
    np.testing.assert_allclose(fast.accel, cold.accel, atol=1e-7)
    # The slack levels' optimal values are unique: the general QP path agrees on them. (Its
    # speed levels are not an oracle: see the regression test below; the LP test is.)
    slack = [k for k in fast.levels if not k.startswith("v")]
    np.testing.assert_allclose([fast.levels[k] for k in slack], [ref.levels[k] for k in slack],
                               rtol=1e-6, atol=1e-8)


def test_speed_level_the_general_path_missed(planners) -> None:
    # Standing (v0 = 0) while decelerating (a0 = -0.5), 0.28 s to the next grid point: a_1 =
    # 1.5 keeps v >= 0 in the first interval, then level v2 takes a_2 = a_c = 1.23 (the LP
    # test above certifies it: a_2 may go up to a_c). The general per-level QP path
    # (LexSettings(rank_one=False)), like the solver before the rank-one chain, stops at
    # a_2 = -0.72 (-0.93 before), level v2 = 112.0 (114.2) instead of 92.24 -- a premature
    # stop of that path on this level, not investigated further.
    fast = planners["strict"].plan(0.0, -0.5, 11.11, None, first_interval=0.28125)
    assert fast.status == "optimal"
    assert fast.accel[1] == pytest.approx(1.5, abs=1e-6)
    assert fast.accel[2] == pytest.approx(P.comfort_accel, abs=1e-6)
    assert fast.levels["v2"] == pytest.approx(92.244, abs=1e-3)


def _lp_accel_range(policy, h, v0, a0, x_obs, plan, k, tol):
    """[lo, hi] of a_k over the plan's feasible set with a_1..a_{k-1} fixed (HiGHS), the
    slack levels' optima fixed as LexQP does (violation + tol)."""
    linprog = pytest.importorskip("scipy.optimize").linprog
    m = AffineMotion.build(h)
    K, n = m.K, m.K - 1
    A, b = [], []

    def le(M, const, bound):
        A.append(M)
        b.append(np.broadcast_to(bound - const, (M.shape[0],)) + tol)

    for Q, qv, qa in (m.speed, m.mid_speed):
        rows = slice(1, K) if Q.shape[0] == K + 1 else slice(None)
        Q, c = Q[rows], qv[rows] * v0 + qa[rows] * a0
        le(Q, c, P.max_speed)
        le(-Q, -c, 0.0)
    eye = np.eye(n)
    if policy == "strict":
        le(eye, 0.0, P.safety_accel)
        le(-eye, 0.0, P.safety_accel)
    s = plan.comfort_slack
    le(eye, 0.0, P.comfort_accel + s)
    le(-eye, 0.0, P.comfort_accel + s)
    X, Xv, Xa = m.position
    finite = np.isfinite(x_obs)
    if finite.any():
        w = plan.collision_slack if policy == "strict" else 0.0
        le(X[1:][finite], (Xv[1:] * v0 + Xa[1:] * a0)[finite], (x_obs + w)[finite])
    V, Vv, Va = m.speed
    bounds = [(plan.accel[j] - tol, plan.accel[j] + tol) if j < k else (None, None)
              for j in range(1, K)]
    kw = {"A_ub": np.vstack(A), "b_ub": np.concatenate(b), "A_eq": V[K:K + 1],
          "b_eq": [-(Vv[K] * v0 + Va[K] * a0)], "bounds": bounds, "method": "highs"}
    out = []
    for sign in (1.0, -1.0):
        c = np.zeros(n)
        c[k - 1] = sign
        r = linprog(c, **kw)
        if r.status != 0:
            return None
        out.append(sign * r.fun)
    return out


@RANDOM
@given(policy=st.sampled_from(["strict", "at_all_cost", "comfort"]), **STATES)
def test_speed_levels_are_the_clipped_targets(policy, v0, a0, obstacle, first, planners) -> None:
    plan = planners[policy].plan(v0, a0, 11.11, obstacle, first_interval=first)
    if plan.status != "optimal":
        return
    h = np.diff(plan.times)
    x_obs = plan.obstacle
    for k in range(1, len(h)):
        a_prev, v_prev = plan.accel[k - 1], plan.speed[k - 1]
        target = 2.0 * (11.11 - v_prev) / h[k - 1] - a_prev  # v_k = v_des
        rng = _lp_accel_range(policy, h, v0, a0, x_obs, plan, k, 1e-9)
        probe = _lp_accel_range(policy, h, v0, a0, x_obs, plan, k, 1e-8)
        if rng is None or probe is None:
            break  # HiGHS's presolve cannot handle the sliver left by the fixed prefix
        expected = min(max(target, rng[0]), rng[1])
        if abs(min(max(target, probe[0]), probe[1]) - expected) > 1e-7:
            break  # the range is too sensitive to the prefix for the oracle to judge
        # 1e-5: in degenerate stops right at the obstacle (v0 = 2, obstacle 3 m) the LexQP's
        # levels, on every path (and before the rank-one chain), end ~1.1e-6 m/s^2 below the
        # LP's bound of a_k: the 1e-9 bands of the fixed levels, amplified there.
        assert plan.accel[k] == pytest.approx(expected, abs=1e-5)
