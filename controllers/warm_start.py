"""Candidate starting points for the bus's lexicographic MPC: stopping profiles.

The slack levels of (8) and (10) (collision w, comfort s) are least-squares QPs whose cost is
the length of the active-set path from the starting point to their optimal face: from the
solver's default start (the minimum-norm accelerations with v_K = 0) a cold level takes 15-60
iterations. But their optimum is very often a violation of zero (the obstacle can be avoided,
comfortably or not), and then *any* point without violation is on the optimal face and the
level needs no QP at all (:class:`controllers.lexqp.LexQP` skips a level that is already
satisfied). A bus that starts braking now and stops as soon as it can is the point most
likely to have none: its positions are (near) the smallest any plan can reach.

:func:`stop_profiles` builds such plans for given decelerations (the comfort limit a_c, then the
policy's hard limit): a_k = -b from the first boundary on, and at the first boundary j where it
is possible the exact stop "a_j = a_stop, a_{j+1} = 0" with v_{j+1} = 0 (eqs. (15): with
a_{j+1} = 0, v_{j+1} = v_j + h_j a_j / 2 = 0 and v_j = v_{j-1} + h_{j-1} (a_{j-1} + a_j) / 2 give
a_j = -(2 v_{j-1} + h_{j-1} a_{j-1}) / (h_{j-1} + h_j)), then a = 0 (standing still). The
solver receives them as extra candidates beside its default start and picks the one that is
lexicographically least violating (hard constraints first, then the slack levels in order),
so a candidate that does not fit (a hard bound, a jerk limit) is simply not chosen. The plan
does not depend on the starting point: every level's optimal value is unique and fixed
before the next one, and the speed levels leave a unique point.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def stop_profile(intervals: np.ndarray, v0: float, a0: float, decel: float) -> np.ndarray | None:
    """Accelerations a_1..a_{K-1} (m/s^2) of braking at ``decel`` (m/s^2 > 0) to a stop.

    Args:
        intervals: interval lengths h_0..h_{K-1} (s).
        v0, a0: current speed (m/s) and acceleration (m/s^2).
        decel: the braking deceleration b: a_k = -b until the exact stop.

    Returns None when the bus cannot come to rest within the horizon this way (or would
    have to reverse).
    """
    if not decel > 0.0:
        raise ValueError(f"decel must be > 0, got {decel!r}")
    h = [float(x) for x in intervals]
    K = len(h)
    u = [0.0] * (K - 1)
    v_prev, a_prev = float(v0), float(a0)
    for j in range(1, K):
        a_stop = -(2.0 * v_prev + h[j - 1] * a_prev) / (h[j - 1] + h[j])
        if -decel <= a_stop <= decel:
            u[j - 1] = a_stop
            return np.array(u)
        v_next = v_prev + 0.5 * h[j - 1] * (a_prev - decel)
        if v_next < 0.0:
            return None
        u[j - 1] = -decel
        v_prev, a_prev = v_next, -decel
    return None


def stop_profiles(
    intervals: np.ndarray, v0: float, a0: float, decels: Sequence[float]
) -> list[np.ndarray]:
    """:func:`stop_profile` for each deceleration in ``decels`` that admits one."""
    out = []
    for b in decels:
        u = stop_profile(intervals, v0, a0, b)
        if u is not None:
            out.append(u)
    return out
