"""Affine maps from the planned accelerations to positions and speeds, eqs. (15)-(16).

The paper's appendix parameterises the piecewise-constant-jerk motion by the accelerations at
the interval boundaries instead of the jerks (13)/(14); for an interval of length h_k,

    x_{k+1}      = x_k + h_k v_k + h_k^2/3 a_k + h_k^2/6 a_{k+1}
    v_{k+1}      = v_k + h_k/2 (a_k + a_{k+1})
    v_{k+1/2}    = v_k + 3/8 h_k a_k + 1/8 h_k a_{k+1}            (speed at mid-interval, (5))

which is exact for constant jerk (a_{k+1} - a_k)/h_k and much better conditioned. The intervals
may differ in length: closed-loop MPC keeps its 1 s grid aligned to absolute time and shortens
only the first interval (see :mod:`lexbus.controllers.mpc`).

Decision variables are u = (a_1, ..., a_{K-1}); a_0 is the measured acceleration and a_K = 0 is
the terminal constraint (6). Every quantity q is returned as ``q = Q u + q_v v_0 + q_a a_0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AffineMotion:
    """Positions, speeds and mid-interval speeds as affine functions of u = (a_1..a_{K-1}).

    Attributes:
        intervals: lengths h_0..h_{K-1} (s).
        times: boundary times t_0 = 0 .. t_K (s).
        position, speed, mid_speed, accel: each a triple (Q, q_v, q_a) with Q of shape (rows, K-1):
            position rows x_0..x_K, speed rows v_0..v_K, mid_speed rows v_{1/2}..v_{K-1/2},
            accel rows a_0..a_K.
    """

    intervals: np.ndarray
    times: np.ndarray
    position: tuple[np.ndarray, np.ndarray, np.ndarray]
    speed: tuple[np.ndarray, np.ndarray, np.ndarray]
    mid_speed: tuple[np.ndarray, np.ndarray, np.ndarray]
    accel: tuple[np.ndarray, np.ndarray, np.ndarray]

    def __post_init__(self) -> None:
        # the four maps of trajectory() as one matrix over [u, v0, a0]: one product per plan
        maps = (self.accel, self.speed, self.position, self.mid_speed)
        object.__setattr__(self, "_stacked", np.vstack(
            [np.column_stack([Q, qv, qa]) for Q, qv, qa in maps]))
        ends = np.cumsum([m[0].shape[0] for m in maps]).tolist()
        object.__setattr__(self, "_slices", tuple(
            slice(a, b) for a, b in zip([0] + ends[:-1], ends, strict=True)))

    @property
    def K(self) -> int:
        """Number of intervals."""
        return len(self.intervals)

    @staticmethod
    def build(intervals: np.ndarray) -> AffineMotion:
        """Build the maps for the given interval lengths (s)."""
        h = np.asarray(intervals, dtype=float)
        if h.ndim != 1 or h.size < 2 or np.any(h <= 0) or not np.all(np.isfinite(h)):
            raise ValueError(f"intervals must be >= 2 positive finite lengths, got {intervals!r}")
        K = h.size
        n = K - 1
        # Coefficients over the extended vector [u (n), v0, a0].
        A = np.zeros((K + 1, n + 2))
        A[0, n + 1] = 1.0
        for k in range(1, K):
            A[k, k - 1] = 1.0
        # a_K = 0: row stays zero.
        X = np.zeros((K + 1, n + 2))
        V = np.zeros((K + 1, n + 2))
        Vm = np.zeros((K, n + 2))
        V[0, n] = 1.0
        for k in range(K):
            hk = h[k]
            V[k + 1] = V[k] + hk / 2.0 * (A[k] + A[k + 1])
            X[k + 1] = X[k] + hk * V[k] + hk**2 / 3.0 * A[k] + hk**2 / 6.0 * A[k + 1]
            Vm[k] = V[k] + 3.0 / 8.0 * hk * A[k] + 1.0 / 8.0 * hk * A[k + 1]

        def split(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return M[:, :n].copy(), M[:, n].copy(), M[:, n + 1].copy()

        times = np.concatenate([[0.0], np.cumsum(h)])
        return AffineMotion(h, times, split(X), split(V), split(Vm), split(A))

    @staticmethod
    def evaluate(triple: tuple[np.ndarray, np.ndarray, np.ndarray], u: np.ndarray,
                 v0: float, a0: float) -> np.ndarray:
        """Value of one affine map at (u, v0, a0)."""
        Q, qv, qa = triple
        return Q @ u + qv * v0 + qa * a0

    def trajectory(self, u: np.ndarray, v0: float, a0: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(accel, speed, position, mid_speed) at (u, v0, a0), in :class:`Plan`'s order
        (:meth:`lexbus.controllers.plan.Plan.from_trajectory`)."""
        x = np.empty(u.size + 2)
        x[:-2] = u
        x[-2], x[-1] = v0, a0
        y = self._stacked @ x
        return tuple(y[sl] for sl in self._slices)  # type: ignore[return-value]


def interval_grid(T: float, N: int, first: float | None = None) -> np.ndarray:
    """Interval lengths of a horizon of at least N*T on a grid aligned to absolute time.

    ``first`` is the time (s) left until the next grid point, in (0, T]. When it equals T (or
    is None) the grid is the paper's N intervals of T; otherwise it is one short interval
    followed by N full ones, so the horizon always covers at least N*T and its end stays on
    the absolute grid (which keeps a shifted plan representable, i.e. recursive feasibility).
    """
    if first is None or abs(first - T) <= 1e-9 * T:
        return np.full(N, float(T))
    if not 0.0 < first < T:
        raise ValueError(f"first interval must be in (0, {T}], got {first}")
    return np.concatenate([[first], np.full(N, float(T))])


def time_to_grid_point(t: float, T: float) -> float:
    """Time (s) from ``t`` to the next point of the absolute grid k*T, in (0, T].

    At a grid point (up to round-off of the float32 ``time`` observation) it is T: the first
    interval of :func:`interval_grid` then has full length.
    """
    phase = t - math.floor(t / T + 1e-9) * T
    first = T - phase
    return T if first <= 1e-6 * T else first
