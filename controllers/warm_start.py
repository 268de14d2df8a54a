"""Candidate starting points for the bus's lexicographic MPC: stopping profiles.

The slack levels of (8) and (10) (collision w, comfort s) are least-squares QPs whose cost is
the length of the active-set path from the starting point to their optimal face: from the
solver's default start (the minimum-norm accelerations with v_K = 0) a cold level takes 15-60
iterations. But their optimum is very often a violation of zero (the obstacle can be avoided,
comfortably or not), and then *any* point without violation is on the optimal face and the
level needs no QP at all (:class:`lexbus.controllers.lexqp.LexQP` skips a level that is already
satisfied). A bus that starts braking now and stops as soon as it can is the point most
likely to have none: its positions are (near) the smallest any plan can reach.

:func:`stop_profile` builds such a plan for a deceleration b: a_k = -b from the first boundary
on, and at the first boundary j where it is possible the exact stop "a_j = a_stop, a_{j+1} = 0"
with v_{j+1} = 0 (eqs. (15): with a_{j+1} = 0, v_{j+1} = v_j + h_j a_j / 2 = 0 and
v_j = v_{j-1} + h_{j-1} (a_{j-1} + a_j) / 2 give a_j = -(2 v_{j-1} + h_{j-1} a_{j-1}) /
(h_{j-1} + h_j)), then a = 0 (standing still). :func:`stop_profiles` returns the gentlest of 9
decelerations from the comfort limit a_c to the policy's hard limit that avoids the obstacle
(no collision and, at a_c, no comfort violation either: both slack levels are skipped), or the
hardest one if none does (the start nearest to the comfort level's optimum among them).

Measured over 400 random states of ``python -m lexbus.evaluation.perf mpc``: slack-level QPs in
(10) from 276 to 90, their active-set iterations from 6,400 to 1,600. The solver receives the
profile as an extra candidate beside its default start and picks the lexicographically least
violating one (hard constraints first, then the slack levels in order), so a candidate that
does not fit (a hard bound, a jerk limit, a curve speed limit) is simply not chosen. The plan
does not depend on the starting point: every level's optimal value is unique and fixed
before the next one, and the speed levels leave a unique point.

Both functions run compiled (numba): a closed loop tries up to 9 decelerations per plan.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _stop_profile(h: np.ndarray, v0: float, a0: float, decel: float,
                  u: np.ndarray, x: np.ndarray) -> bool:
    """:func:`stop_profile` into u (K - 1) and x (K); False where it returns None (compiled:
    a closed loop calls it up to 9 times per plan)."""
    K = h.size
    for k in range(K - 1):
        u[k] = 0.0
    v_prev, a_prev = v0, a0
    stopped = False
    for j in range(1, K):
        a_stop = -(2.0 * v_prev + h[j - 1] * a_prev) / (h[j - 1] + h[j])
        if -decel <= a_stop <= decel:
            u[j - 1] = a_stop
            stopped = True
            break
        v_next = v_prev + 0.5 * h[j - 1] * (a_prev - decel)
        if v_next < 0.0:
            return False
        u[j - 1] = -decel
        v_prev, a_prev = v_next, -decel
    if not stopped:
        return False
    # Positions and speeds by (15): x_{k+1} = x_k + h v_k + h^2/3 a_k + h^2/6 a_{k+1},
    # v_{k+1/2} = v_k + 3/8 h a_k + 1/8 h a_{k+1}.
    xk, vk, ak = 0.0, v0, a0
    floor = -1e-12 * (1.0 + abs(vk))
    for k in range(K):
        a_next = u[k] if k < K - 1 else 0.0
        hk = h[k]
        if vk + 0.375 * hk * ak + 0.125 * hk * a_next < floor:
            return False
        xk += hk * vk + hk * hk / 3.0 * ak + hk * hk / 6.0 * a_next
        vk += 0.5 * hk * (ak + a_next)
        if vk < floor:
            return False
        ak = a_next
        x[k] = xk
    return True


@njit(cache=True, error_model="numpy")
def _stop_profiles(h: np.ndarray, v0: float, a0: float, lo: float, hi: float, steps: int,
                   bound: np.ndarray, u: np.ndarray) -> bool:
    """:func:`stop_profiles` into u; False when no deceleration gives a profile."""
    K = h.size
    x = np.empty(K)
    last = np.empty(K - 1)
    found = False
    for i in range(steps + 1):
        b = lo + (hi - lo) * i / steps if steps else hi
        if not _stop_profile(h, v0, a0, b, u, x):
            continue
        found = True
        for k in range(K - 1):
            last[k] = u[k]
        inside = True
        for k in range(K):
            if not x[k] <= bound[k]:
                inside = False
                break
        if inside:
            return True
        if hi <= lo:
            break
    for k in range(K - 1):
        u[k] = last[k]
    return found


def stop_profile(
    intervals: np.ndarray, v0: float, a0: float, decel: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Accelerations a_1..a_{K-1} (m/s^2) of braking at ``decel`` (m/s^2 > 0) to a stop.

    Args:
        intervals: interval lengths h_0..h_{K-1} (s).
        v0, a0: current speed (m/s) and acceleration (m/s^2).
        decel: the braking deceleration b: a_k = -b until the exact stop.

    Returns (u, x): the accelerations and the positions x_1..x_K (m, x_0 = 0) by (15), or
    None when the bus cannot come to rest within the horizon this way or would reverse (a
    speed below 0 at a boundary or mid-interval point, (5)).
    """
    if not decel > 0.0:
        raise ValueError(f"decel must be > 0, got {decel!r}")
    h = np.ascontiguousarray(intervals, dtype=float)
    u, x = np.empty(h.size - 1), np.empty(h.size)
    if not _stop_profile(h, float(v0), float(a0), float(decel), u, x):
        return None
    return u, x


def stop_profiles(
    intervals: np.ndarray,
    v0: float,
    a0: float,
    decels: tuple[float, float],
    x_bound: np.ndarray | None = None,
    steps: int = 8,
) -> list[np.ndarray]:
    """Candidate start: a stopping profile with a deceleration from ``decels[0]`` to ``[1]``.

    The gentlest of ``steps + 1`` evenly spaced decelerations whose positions stay within
    ``x_bound`` (m, per boundary t_1..t_K; None: no bound), i.e. without collision, or, if
    none does, the hardest one: among them the start closest to the optimum of the comfort
    level of (10) and (8). Returns a list of zero or one profile.
    """
    lo, hi = float(decels[0]), float(decels[1])
    if not 0.0 < lo <= hi:
        raise ValueError(f"decels must satisfy 0 < low <= high, got {decels!r}")
    h = np.ascontiguousarray(intervals, dtype=float)
    bound = (np.full(h.size, np.inf) if x_bound is None
             else np.broadcast_to(np.asarray(x_bound, dtype=float), (h.size,)).copy())
    u = np.empty(h.size - 1)
    return [u] if _stop_profiles(h, float(v0), float(a0), lo, hi, int(steps), bound, u) else []
