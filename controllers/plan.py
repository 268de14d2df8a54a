"""The :class:`Plan` an MPC returns: a piecewise-linear acceleration profile and its motion."""

from __future__ import annotations

import math
import time
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Plan:
    """An MPC plan over the horizon, relative to the current state (x_0 = 0).

    Attributes:
        times: interval boundaries t_0 = 0 .. t_K (s).
        accel: a_0 .. a_K (m/s^2); the acceleration is linear between boundaries (constant jerk).
        speed: v_0 .. v_K (m/s).
        position: x_0 = 0 .. x_K (m), of the bus front.
        mid_speed: v_{1/2} .. v_{K-1/2} (m/s), the speeds constrained by (5).
        comfort_slack: s_1 .. s_{K-1} = max(0, |a_k| - a_c) (m/s^2).
        collision_slack: w_1 .. w_K = max(0, x_k - x_obs,k) (m); all zero when the plan avoids
            every obstacle.
        obstacle: the bound x_obs,k on x_1 .. x_K used by the plan (m; inf where none).
        status: ``"optimal"``, ``"infeasible"`` (hard constraints relaxed: least-violating plan),
            ``"inaccurate"`` (a level's QP failed its check and was skipped) or ``"fallback"``.
        solve_time: wall time of the solve (s).
        policy: the formulation that produced the plan.
        levels: optimal value of each lexicographic level, by name.
    """

    times: np.ndarray
    accel: np.ndarray
    speed: np.ndarray
    position: np.ndarray
    mid_speed: np.ndarray
    comfort_slack: np.ndarray
    collision_slack: np.ndarray
    obstacle: np.ndarray
    status: str
    solve_time: float
    policy: str
    levels: dict[str, float] = field(default_factory=dict)
    #: the profile as Python floats, for the scalar queries a closed loop makes every period
    _floats: tuple[list[float], ...] | None = field(
        default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_trajectory(cls, times: np.ndarray, accel: np.ndarray, speed: np.ndarray,
                        position: np.ndarray, mid_speed: np.ndarray, obstacle: np.ndarray,
                        comfort_accel: float, status: str, started: float, policy: str,
                        levels: dict[str, float]) -> Plan:
        """The plan of a trajectory (the arrays are kept, not copied) with its slacks
        s_k = max(0, |a_k| - ``comfort_accel``) and w_k = max(0, x_k - x_obs,k), and
        ``solve_time`` measured from ``started`` (a ``time.perf_counter()``)."""
        comfort = np.abs(accel[1:-1])
        comfort -= comfort_accel
        np.maximum(comfort, 0.0, out=comfort)
        collision = position[1:] - obstacle
        np.maximum(collision, 0.0, out=collision)
        return cls(times, accel, speed, position, mid_speed, comfort, collision, obstacle, status,
                   time.perf_counter() - started, policy, levels)

    def _as_floats(self) -> tuple[list[float], ...]:
        if self._floats is None:
            t, a = self.times.tolist(), self.accel.tolist()
            jerk = [(a[k + 1] - a[k]) / (t[k + 1] - t[k]) for k in range(len(t) - 1)]
            self._floats = (t, a, self.speed.tolist(), self.position.tolist(), jerk)
        return self._floats

    @property
    def jerk(self) -> np.ndarray:
        """Constant jerk on each interval (m/s^3)."""
        return np.diff(self.accel) / np.diff(self.times)

    @property
    def collision_free(self) -> bool:
        """True when the plan respects every obstacle bound (w = 0 up to round-off)."""
        return bool(np.all(self.collision_slack <= 1e-6))

    def accel_at(self, t: float | np.ndarray) -> np.ndarray | float:
        """Planned acceleration at time(s) t (s), 0 beyond the horizon (a float for a float t:
        ``np.interp``'s arithmetic in Python floats, ~10x cheaper for one value)."""
        if not isinstance(t, float):
            return np.interp(t, self.times, self.accel, right=0.0)
        times, accel = self._as_floats()[:2]
        if t > times[-1]:
            return 0.0
        if not t >= times[0]:
            return accel[0] if t == t else math.nan
        k = bisect_right(times, t) - 1
        if k >= len(times) - 1:
            return accel[-1]
        slope = (accel[k + 1] - accel[k]) / (times[k + 1] - times[k])
        return slope * (t - times[k]) + accel[k]

    def state_at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact planned (position, speed, accel) at time(s) t in [0, t_K] (m, m/s, m/s^2).

        Constant jerk on each interval, so position is cubic and speed quadratic in time.
        Beyond the horizon the plan stands still at its final position.
        """
        if isinstance(t, float) and t == t:
            times, accel, speed, position, jerks = self._as_floats()
            tc = min(max(t, 0.0), times[-1])
            k = min(max(bisect_right(times, tc) - 1, 0), len(times) - 2)
            tau = tc - times[k]
            j, a0, v0, x0 = jerks[k], accel[k], speed[k], position[k]
            return (x0 + v0 * tau + 0.5 * a0 * tau**2 + j * tau**3 / 6.0,
                    v0 + a0 * tau + 0.5 * j * tau**2, a0 + j * tau)
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.times[-1])
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        tau = t - self.times[k]
        jerk = self.jerk[k]
        a0, v0, x0 = self.accel[k], self.speed[k], self.position[k]
        accel = a0 + jerk * tau
        speed = v0 + a0 * tau + 0.5 * jerk * tau**2
        position = x0 + v0 * tau + 0.5 * a0 * tau**2 + jerk * tau**3 / 6.0
        return position, speed, accel

    def shifted_guess(self, times: np.ndarray) -> np.ndarray:
        """The plan's accelerations at other boundary times (for warm starts)."""
        return np.interp(times, self.times, self.accel, right=0.0)
