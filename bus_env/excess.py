"""How far, how long and how much the bus's acceleration goes beyond a limit in one period.

The comfort limit a_c (eq. (4)) and the passenger-safety limit a_max (Sec. IV) bound |a|; the
rewards and costs of both envs integrate the excess max(0, |a| - limit) over the constant-jerk
segments ``(duration s, a0 m/s^2, jerk m/s^3)`` of a control period (eq. (2)).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from lexbus.bus_env.dynamics import Segment

#: |a| within this of a_c or a_max (m/s^2) is not above it (round-off of plans on the limit).
ACCEL_LIMIT_TOLERANCE = 1e-6

#: ``(peak excess m/s^2, time above the limit s, integral of the excess m/s)``.
Excess = tuple[float, float, float]

_NONE: Excess = (0.0, 0.0, 0.0)


def accel_excess(segments: Sequence[Segment], limit: float) -> Excess:
    """(peak excess m/s^2, time above s, integral m/s) of max(0, |a| - limit) over segments.

    Exact for the piecewise-linear acceleration of constant-jerk segments: on each, the parts
    of a - limit (a above +limit) and of -a - limit (a below -limit) that are positive.
    """
    peak = 0.0
    above = 0.0
    area = 0.0
    for d, a0, j in segments:
        a1 = a0 + j * d
        m = a0 if a0 >= a1 else a1
        n = a0 if a0 <= a1 else a1
        if m <= limit and -n <= limit:
            continue
        if m - limit > peak:
            peak = m - limit
        if -n - limit > peak:
            peak = -n - limit
        for p0, p1 in ((a0 - limit, a1 - limit), (-a0 - limit, -a1 - limit)):
            if p0 >= 0.0 and p1 >= 0.0:
                above += d
                area += 0.5 * d * (p0 + p1)
            elif p0 > 0.0 or p1 > 0.0:
                hi = p0 if p0 > p1 else p1
                tp = d * hi / abs(p1 - p0)
                above += tp
                area += 0.5 * tp * hi
    return peak, above, area


def limit_excess(segments: Sequence[Segment], comfort: float, safety: float
                 ) -> tuple[Excess, Excess]:
    """:func:`accel_excess` above the comfort and the safety limit (m/s^2, comfort <= safety:
    nothing above the comfort limit is nothing above the safety limit)."""
    c = accel_excess(segments, comfort)
    return c, (accel_excess(segments, safety) if c[0] > 0.0 else _NONE)


def combined_excess(segments: Sequence[Segment], s0: float, v0: float,
                    curvature_at: Callable[[float], float], limit: float, samples: int = 4
                    ) -> tuple[float, float, float, float]:
    """(peak excess, time above, integral, peak |a_lat|) of max(0, sqrt(a^2 + (v^2 k)^2) - limit).

    The combined longitudinal and lateral acceleration on a curve of curvature ``k`` (1/m,
    ``curvature_at(s)``) at route coordinate ``s`` (m) of the bus centre; ``s0`` (m) and ``v0``
    (m/s) are the bus centre's coordinate and speed at the start of the segments. The
    acceleration is exact (linear per segment); the combined magnitude is sampled at
    ``samples`` + 1 points of every constant-jerk segment (trapezoids in between).
    """
    peak = above = area = lat_peak = 0.0
    s, v = s0, v0
    for d, a0, j in segments:
        h = d / samples
        prev_e = prev_t = None
        for i in range(samples + 1):
            t = i * h
            a = a0 + j * t
            vt = v + t * (a0 + 0.5 * j * t)
            st = s + t * (v + t * (0.5 * a0 + t * j / 6.0))
            lat = vt * vt * curvature_at(st)
            if abs(lat) > lat_peak:
                lat_peak = abs(lat)
            e = math.sqrt(a * a + lat * lat) - limit
            if e > peak:
                peak = e
            if prev_e is not None and (e > 0.0 or prev_e > 0.0):
                dt = t - prev_t
                if e >= 0.0 and prev_e >= 0.0:
                    above += dt
                    area += 0.5 * dt * (e + prev_e)
                else:
                    hi = e if e > prev_e else prev_e
                    tp = dt * hi / abs(e - prev_e)
                    above += tp
                    area += 0.5 * tp * hi
            prev_e, prev_t = e, t
        s += d * (v + d * (0.5 * a0 + d * j / 6.0))
        v += d * (a0 + 0.5 * j * d)
    return max(peak, 0.0), above, area, lat_peak


def combined_limit_excess(segments: Sequence[Segment], s0: float, v0: float,
                          curvature_at: Callable[[float], float], comfort: float,
                          safety: float) -> tuple[Excess, Excess, float]:
    """:func:`combined_excess` above the comfort and the safety limit, and the peak |a_lat|
    (m/s^2)."""
    c_peak, c_time, c_area, lat_peak = combined_excess(segments, s0, v0, curvature_at, comfort)
    if c_peak > 0.0:
        s_peak, s_time, s_area, _ = combined_excess(segments, s0, v0, curvature_at, safety)
        return (c_peak, c_time, c_area), (s_peak, s_time, s_area), lat_peak
    return (c_peak, c_time, c_area), _NONE, lat_peak
