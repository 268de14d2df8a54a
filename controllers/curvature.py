"""Curve speed limits for the MPC from a preview of the lane's curvature ahead.

An observation may carry a curvature preview, fields ``curvature_<d>m`` (``BusTraffic-v0``):
the largest |κ| (1/m) of the lane on [d_i, d_{i+1}) ahead of the bus centre (the last bin as
long as the one before). On a curve the passengers feel the lateral acceleration v²κ; keeping it
within a budget ``a_lat = lateral_ratio * a_c`` (below the comfort limit a_c of eq. (4), so that
some longitudinal acceleration fits in the combined magnitude sqrt(a² + (v²κ)²) <= a_c) means
the speed limit ``v_lim = sqrt(a_lat / |κ|)`` on each bin.

**Choice: a per-point speed bound in LexP.** The paper bounds the speed at the 2N-1 half points
of the horizon, 0 <= v_{k/2} <= v_max (5). :meth:`CurvePreview.point_bounds` turns the preview
into a bound per half point that the lexicographic MPC enforces in place of v_max
(``LexMPC.plan(..., curvature=...)``), as hard as (5). Where the bus will be at time t is not
known before solving, so the bound is conservative: the bus centre is somewhere in
[0, v_up (t + h) + one bin] ahead (it never reverses; v_up = max(v_0, v_max); h reaches to the
next half point; the extra bin keeps the plan valid for the preview seen from a later
position), and the bound at a half point is the smallest limit of every bin that starts in that
range. Every planned speed at a half point then satisfies v² |κ| <= a_lat wherever the bus
actually is (between half points up to the speed's variation within half an interval). It is
conservative: once the bus could have reached a curve it must be at the curve's speed, even if
it will only get there later, and a curve's lowest limit holds over all of it, transitions
included (:attr:`CurvePreview.curve_limits`): the bus does not need to brake while the
curvature acts. Where the bus may be on a curve the comfort level of (8)/(10),
|a_k| <= a_c + s_k, asks for |a_k| <= sqrt(a_c² - a_lat²) instead
(:meth:`CurvePreview.comfort_bounds`), what the lateral budget leaves of a_c in the combined
magnitude sqrt(a² + (v²κ)²); it is a level, not a hard bound, so avoiding a collision still
comes first. Beyond the preview no curve is assumed.

A limit the bus cannot meet any more (a curve first seen within its braking distance, a start
on a curve too fast) would make the hard speed bounds infeasible. The bound is therefore never
below the speed of a *relaxed* profile: braking from the current state towards ``relax_ratio *
a_c`` with jerk a_c/T, the paper's comfortable ramp; the MPC then brakes comfortably and the
excess lateral acceleration shows in the env's comfort infos instead of an infeasible plan.

Controllers whose ``plan()`` takes no ``curvature`` argument (the weighted QP (11)) get a
conservative *desired-speed reduction* instead (:meth:`CurvePreview.advisory_speed`): the speed
from which braking at ``advisory_ratio * a_c`` reaches every bin's limit at its start.

In closed loop (:mod:`lexbus.controllers.closed_loop`) the preview is read only when the
observation has curvature fields; a plan that is being followed is re-solved as soon as its own
positions and speeds violate a limit of the current preview (:meth:`CurvePreview.admits`).
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from lexbus.bus_env.checks import NONNEGATIVE, POSITIVE, Checked, spec_field
from lexbus.bus_env.params import BusParams
from lexbus.controllers.plan import Plan

FIELD_PATTERN = re.compile(r"^curvature_(\d+(?:\.\d+)?)m$")


@dataclass(frozen=True)
class CurveSettings(Checked):
    """How curvature becomes speed limits (dimensionless ratios of the comfort limit a_c).

    Attributes:
        lateral_ratio: lateral acceleration budget a_lat = lateral_ratio * a_c (m/s^2).
        relax_ratio: the bound never asks for more braking than a ramp to relax_ratio * a_c.
        advisory_ratio: deceleration of the desired-speed reduction, advisory_ratio * a_c.
        reach_margin: metres added to the reachable distance (float slack of v <= v_max).

    The ratios are > 0, the margin >= 0.
    """

    lateral_ratio: float = spec_field(0.8, POSITIVE)
    relax_ratio: float = spec_field(0.8, POSITIVE)
    advisory_ratio: float = spec_field(0.5, POSITIVE)
    reach_margin: float = spec_field(0.5, NONNEGATIVE)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def curvature_fields(fields: Sequence[str]) -> list[tuple[str, float]]:
    """The curvature preview fields among observation field names, as (name, distance m)
    sorted by distance."""
    out = []
    for name in fields:
        m = FIELD_PATTERN.match(name)
        if m:
            out.append((name, float(m.group(1))))
    out.sort(key=lambda item: item[1])
    return out


@dataclass(frozen=True)
class CurvePreview:
    """Speed limits along the lane ahead of the bus centre (see module docstring).

    Attributes:
        starts, ends: the bins [start, end) ahead of the bus centre (m).
        curvature: largest |κ| on each bin (1/m).
        lateral_accel: the lateral acceleration budget a_lat (m/s^2).
        settings: the conversion's settings.
    """

    starts: np.ndarray
    ends: np.ndarray
    curvature: np.ndarray
    lateral_accel: float
    settings: CurveSettings = CurveSettings()

    @classmethod
    def from_values(cls, distances: Sequence[float], curvature: Sequence[float],
                    params: BusParams | None = None,
                    settings: CurveSettings | None = None) -> CurvePreview:
        """A preview from bin starts (m, increasing, >= 2) and signed curvatures (1/m)."""
        d = np.asarray(distances, dtype=float)
        k = np.abs(np.asarray(curvature, dtype=float))
        if d.ndim != 1 or d.size < 2 or d.size != k.size:
            raise ValueError(f"need >= 2 distances and as many curvatures, got {d.size} "
                             f"and {k.size}")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(k))):
            raise ValueError("preview distances and curvatures must be finite")
        if np.any(np.diff(d) <= 0.0) or d[0] < 0.0:
            raise ValueError(f"preview distances must be >= 0 and increase, got {d.tolist()}")
        p = params or BusParams()
        s = settings or CurveSettings()
        ends = np.append(d[1:], 2.0 * d[-1] - d[-2])
        return cls(d, ends, k, s.lateral_ratio * p.comfort_accel, s)

    @property
    def bin_length(self) -> float:
        """The longest bin (m)."""
        return float(np.max(self.ends - self.starts))

    def cruise_speed(self, desired_speed: float, speed: float, params: BusParams) -> float:
        """The desired speed capped by the limits within one interval T of driving (m/s): on
        a curve the speed levels (3) then ask for the curve's speed, not for a speed above the
        bounds that they would chase from below in a sawtooth."""
        reach = max(speed, 0.0) * params.T + self.bin_length
        return float(min(desired_speed, self.reach_limits(np.array([reach]))[0]))

    @cached_property
    def speed_limits(self) -> np.ndarray:
        """sqrt(a_lat / |κ|) per bin (m/s; inf on straight bins; read-only, computed once)."""
        with np.errstate(divide="ignore"):
            lim = np.where(self.curvature > 0.0,
                           np.sqrt(self.lateral_accel / np.maximum(self.curvature, 1e-300)),
                           math.inf)
        return _read_only(lim)

    @cached_property
    def lowest_limit(self) -> float:
        """The smallest speed limit of the preview (m/s; inf if it is straight)."""
        return float(self.speed_limits.min())

    def limit_at(self, distance: np.ndarray | float) -> np.ndarray:
        """The speed limit (m/s) at distances ahead of the bus centre (inf beyond the preview
        and behind it)."""
        d = np.asarray(distance, dtype=float)
        i = np.searchsorted(self.starts, d, side="right") - 1
        inside = (i >= 0) & (d < self.ends[-1])
        lim = self.speed_limits
        return np.where(inside, lim[np.clip(i, 0, lim.size - 1)], math.inf)

    @cached_property
    def curve_limits(self) -> np.ndarray:
        """Per bin, the smallest limit of its curve: the run of consecutive curved bins it
        belongs to (m/s; inf on straight bins). A curve's speed then holds from the start of
        its entry transition to the end of its exit transition, so that the bus does not brake
        or accelerate while the curvature already (still) acts: the combined acceleration
        sqrt(a^2 + (v^2 k)^2) stays near the lateral budget."""
        lim = self.speed_limits.copy()
        curved = self.curvature > 0.0
        i, n = 0, lim.size
        while i < n:
            if not curved[i]:
                i += 1
                continue
            j = i
            while j < n and curved[j]:
                j += 1
            lim[i:j] = lim[i:j].min()
            i = j
        return _read_only(lim)

    @cached_property
    def _reach_minimum(self) -> np.ndarray:
        """The running minimum of :attr:`curve_limits` (read-only, computed once)."""
        return _read_only(np.minimum.accumulate(self.curve_limits))

    def reach_limits(self, reach: np.ndarray) -> np.ndarray:
        """The smallest curve limit of every bin starting within ``reach`` m ahead (m/s)."""
        lim = self._reach_minimum
        i = np.searchsorted(self.starts, np.asarray(reach, dtype=float), side="right") - 1
        return np.where(i >= 0, lim[np.clip(i, 0, lim.size - 1)], math.inf)

    def point_bounds(self, times: np.ndarray, v0: float, a0: float,
                     params: BusParams) -> np.ndarray:
        """Upper speed bounds (m/s) at LexP's half points for the boundary times ``times``
        (t_0 = 0 .. t_K), ordered as its speed rows: v_1 .. v_{K-1}, then v_{1/2} ..
        v_{K-1/2}; never below the relaxed braking profile (module docstring)."""
        t = np.asarray(times, dtype=float)
        h = np.diff(t)
        K = h.size
        s = self.settings
        v_up = max(v0, params.max_speed)
        t_mid = t[:-1] + 0.5 * h
        # the next half point after each constrained point
        next_b = t_mid[1:]  # after boundary k (k = 1..K-1) comes mid k
        next_m = t[1:]  # after mid k comes boundary k+1
        # one bin further: the plan then also meets the limits of a preview re-binned from a
        # later position (admits), so following it needs no re-planning
        reach = v_up * np.concatenate([next_b, next_m]) + s.reach_margin + self.bin_length
        bound = self.reach_limits(reach)
        # relaxed profile: accelerations ramp from a0 towards -relax_ratio * a_c at a_c / T
        target = -s.relax_ratio * params.comfort_accel
        jerk = params.comfort_accel / params.T
        a = a0 + np.clip(target - a0, -jerk * t, jerk * t)
        v = np.empty(K + 1)
        v[0] = v0
        v[1:] = v0 + np.cumsum(0.5 * h * (a[:-1] + a[1:]))
        vm = v[:-1] + 0.375 * h * a[:-1] + 0.125 * h * a[1:]
        floor = np.maximum(np.concatenate([v[1:K], vm]), 0.0)
        return np.maximum(bound, floor)

    def comfort_bounds(self, times: np.ndarray, v0: float, params: BusParams) -> np.ndarray:
        """Bounds (m/s^2) for the comfort level |a_k| <= a_c (4) at t_1 .. t_{K-1}: where the
        bus centre may be on a curve by then, sqrt(a_c^2 - a_lat^2), what the lateral budget
        leaves of the comfort limit in the combined magnitude; a_c elsewhere."""
        t = np.asarray(times, dtype=float)[1:-1]
        s = self.settings
        a_c = params.comfort_accel
        room = math.sqrt(max(a_c * a_c - self.lateral_accel**2, 0.0))
        curved = np.where(self.curvature > 0.0, self.starts, math.inf).min()
        reach = max(v0, params.max_speed) * t + s.reach_margin + self.bin_length
        return np.where(reach >= curved, room, a_c)

    def admits(self, plan: Plan, elapsed: float, tolerance: float = 1e-3) -> bool:
        """Whether a plan, ``elapsed`` s into it, keeps v² |κ| within the budget at its
        remaining half points, at its own positions (plan positions are of the bus front; the
        centre moves alike)."""
        # Every planned speed at or below the lowest limit of the preview (the common case on
        # and off curves): admitted wherever the bus is, no positions needed.
        v_max = max(float(plan.speed[1:-1].max(initial=0.0)),
                    float(plan.mid_speed.max(initial=0.0)))
        if v_max <= self.lowest_limit + tolerance:
            return True
        t = plan.times
        pts = np.concatenate([t[1:-1], 0.5 * (t[:-1] + t[1:])])
        pts = pts[pts > elapsed + 1e-9]
        if pts.size == 0:
            return True
        x_now = float(plan.state_at(elapsed)[0])
        x, v, _ = plan.state_at(pts)
        lim = self.limit_at(x - x_now)
        return bool(np.all(v <= lim + tolerance))

    def advisory_speed(self, desired_speed: float, params: BusParams) -> float:
        """A desired speed (m/s) from which braking at advisory_ratio * a_c meets every bin's
        limit at its start (for controllers without per-point speed bounds)."""
        b = self.settings.advisory_ratio * params.comfort_accel
        lim = self.speed_limits
        finite = np.isfinite(lim)
        if not np.any(finite):
            return desired_speed
        env = np.sqrt(lim[finite] ** 2 + 2.0 * b * self.starts[finite])
        return float(min(desired_speed, env.min()))


@dataclass(frozen=True)
class _CurveFields:
    names: tuple[str, ...]
    distances: tuple[float, ...]
    per_point: bool  # the controller's plan() takes curvature=


def _fields_of(ctrl: Any) -> _CurveFields | None:
    """The curvature fields of the env a controller is bound to (cached on the controller)."""
    index = getattr(ctrl, "_index", None)
    cache = getattr(ctrl, "_curve_cache", None)
    if cache is not None and cache[0] is index:
        return cache[1]
    result = None
    if index:
        found = curvature_fields(list(index))
        if len(found) >= 2:
            try:
                per_point = "curvature" in inspect.signature(ctrl.plan).parameters
            except (TypeError, ValueError):
                per_point = False
            result = _CurveFields(tuple(n for n, _ in found), tuple(d for _, d in found),
                                  per_point)
    ctrl._curve_cache = (index, result)
    return result


def add_curve_limits(ctrl: Any, field: Callable[[str], float], world: dict[str, Any]) -> None:
    """Add the curve speed limits of an observation to a controller's world (in place).

    Nothing happens unless the observation has curvature fields, and nothing when they are all
    0 (a straight preview limits nothing). A controller whose ``plan()``
    takes ``curvature`` gets ``world["curvature"]`` (a :class:`CurvePreview`); any other gets
    its desired speed reduced (:meth:`CurvePreview.advisory_speed`). ``ctrl.curve_settings``
    (a :class:`CurveSettings`), if set, overrides the defaults.
    """
    fields = _fields_of(ctrl)
    if fields is None:
        return
    values = [field(n) for n in fields.names]
    if not any(values):
        # A straight preview (every bin's curvature exactly 0) limits nothing: every limit is
        # inf, so cruise_speed and advisory_speed keep the desired speed, point_bounds and
        # comfort_bounds give v_max and a_c (the plan without a preview, bit for bit) and
        # admits() holds. Most traffic steps are straight; skip building the preview.
        return
    params = getattr(ctrl, "params", None) or BusParams()
    settings = getattr(ctrl, "curve_settings", None) or CurveSettings()
    # Along a curve of constant radius the preview repeats from step to step: reuse it (and
    # the limits it computed once).
    cached = getattr(ctrl, "_curve_preview", None)
    if (cached is not None and cached[0] == values and cached[1] is params
            and cached[2] == settings):
        preview = cached[3]
    else:
        preview = CurvePreview.from_values(fields.distances, values, params, settings)
        ctrl._curve_preview = (values, params, settings, preview)
    if fields.per_point:
        world["curvature"] = preview
        world["desired_speed"] = preview.cruise_speed(world["desired_speed"], field("speed"),
                                                      params)
    else:
        world["desired_speed"] = preview.advisory_speed(world["desired_speed"], params)


def planned_lateral_accel(plan: Plan, curvature_at: Callable[[np.ndarray], np.ndarray],
                          ) -> np.ndarray:
    """v² κ at a plan's half points, with ``curvature_at(distance ahead of the bus centre)``
    (m/s^2); for checking what a plan does on a known road."""
    t = plan.times
    pts = np.concatenate([t[1:-1], 0.5 * (t[:-1] + t[1:])])
    x, v, _ = plan.state_at(pts)
    return v * v * np.asarray(curvature_at(x), dtype=float)


__all__ = ["CurvePreview", "CurveSettings", "add_curve_limits", "curvature_fields",
           "planned_lateral_accel"]
