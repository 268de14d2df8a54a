"""The road of ``BusTraffic-v0``: a highway-env road network of straights and curves.

The route is one chain of road segments (no junctions), each with ``lanes`` parallel lanes,
built from a list of pieces (:func:`parse_road`): straights (highway-env ``StraightLane``) and
curves (``CircularLane``). A curve of radius R turning by an angle Δ is entered and left through
transitions of length ``transition`` in which the curvature rises (falls) in ``transition_steps``
equal steps, a stepped approximation of the clothoid of a real road, so that the lateral
acceleration v²κ of a bus at constant speed ramps up instead of jumping to v²/R.

Lane ``lanes - 1`` is the rightmost one, the bus lane. :class:`RouteFrame` measures everything
along the bus lane: the route coordinate ``s`` (m) is the distance along its centre line from
the start of the road and ``lat`` (m, positive to the right of the driving direction, highway-env's
convention) the offset from it. On a curve the lanes are concentric, so another lane's centre is
at ``lat = (lane_id - bus_lane) * lane_width`` everywhere. Curvature κ (1/m) is signed, positive in
a left turn; it is piecewise constant along the route.

:class:`TrafficRoad` is a highway-env ``Road`` that knows this frame: it caches every road user's
route coordinates once per simulation step and finds the vehicles ahead of and behind a vehicle
along the route (highway-env's own search only looks at the current and the next segment, too
short for the metre-long transition arcs).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork

_PIECE_KEYS = {
    "straight": {"type", "length"},
    "curve": {"type", "radius", "angle", "turn", "transition", "transition_steps"},
}


@dataclass(frozen=True)
class Straight:
    """A straight piece of ``length`` m."""

    length: float


@dataclass(frozen=True)
class Curve:
    """A curve of reference radius ``radius`` (m, of the bus lane) turning by ``angle`` (deg,
    transitions included) to the ``turn`` side ("left" or "right"), entered and left through
    ``transition`` m of stepped curvature (``transition_steps`` arcs each)."""

    radius: float
    angle: float
    turn: str
    transition: float = 20.0
    transition_steps: int = 4


Piece = Straight | Curve

DEFAULT_ROAD: tuple[dict[str, Any], ...] = (
    {"type": "straight", "length": 240.0},
    {"type": "curve", "radius": 60.0, "angle": 90.0, "turn": "left", "transition": 20.0},
    {"type": "straight", "length": 120.0},
    {"type": "curve", "radius": 40.0, "angle": 60.0, "turn": "right", "transition": 16.0},
    {"type": "straight", "length": 180.0},
)


def _positive(name: str, value: Any, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>=' if allow_zero else '>'} 0, "
                         f"got {value!r}")
    return value


def parse_road(pieces: Any, name: str = "config['road']") -> list[Piece]:
    """Validate a road description (a list of piece dicts) into :class:`Straight` /
    :class:`Curve` pieces; a bad key or value is a ValueError naming it."""
    if isinstance(pieces, (str, bytes)) or not isinstance(pieces, Sequence) or not pieces:
        raise ValueError(f"{name} must be a non-empty list of pieces, got {pieces!r}")
    out: list[Piece] = []
    for i, piece in enumerate(pieces):
        where = f"{name}[{i}]"
        if isinstance(piece, (Straight, Curve)):
            piece = {"type": "straight", "length": piece.length} if isinstance(piece, Straight) \
                else {"type": "curve", **piece.__dict__}
        if not isinstance(piece, Mapping):
            raise ValueError(f"{where} must be a dict, got {piece!r}")
        kind = piece.get("type")
        if kind not in _PIECE_KEYS:
            raise ValueError(f"{where}.type must be 'straight' or 'curve', got {kind!r}")
        unknown = sorted(set(piece) - _PIECE_KEYS[kind])
        if unknown:
            raise ValueError(f"unknown key(s) {', '.join(unknown)} in {where}; valid: "
                             f"{', '.join(sorted(_PIECE_KEYS[kind]))}")
        if kind == "straight":
            if "length" not in piece:
                raise ValueError(f"{where} needs a 'length'")
            out.append(Straight(_positive(f"{where}.length", piece["length"])))
            continue
        for key in ("radius", "angle", "turn"):
            if key not in piece:
                raise ValueError(f"{where} needs a '{key}'")
        radius = _positive(f"{where}.radius", piece["radius"])
        angle = _positive(f"{where}.angle", piece["angle"])
        if angle >= 360.0:
            raise ValueError(f"{where}.angle must be below 360 degrees, got {angle!r}")
        turn = piece["turn"]
        if turn not in ("left", "right"):
            raise ValueError(f"{where}.turn must be 'left' or 'right', got {turn!r}")
        transition = _positive(f"{where}.transition", piece.get("transition", 20.0),
                               allow_zero=True)
        steps = piece.get("transition_steps", 4)
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"{where}.transition_steps must be an int >= 1, got {steps!r}")
        # each transition turns by kappa * transition / 2 (linear ramp, midpoint steps)
        main = math.radians(angle) - transition / radius
        if main <= 0.0:
            raise ValueError(f"{where}: the transitions ({transition} m each) turn by "
                             f"{math.degrees(transition / radius):.1f} deg together, more than "
                             f"the curve's angle {angle} deg; shorten them or widen the curve")
        out.append(Curve(radius, angle, turn, transition, int(steps)))
    return out


@dataclass(frozen=True)
class _Segment:
    """One road segment along the route, measured along the bus lane."""

    nodes: tuple[str, str]
    start: float  # route coordinate of its beginning (m)
    length: float  # along the bus lane (m)
    curvature: float  # signed, of the bus lane (1/m), left positive
    lane: AbstractLane  # the bus lane of this segment


class RouteFrame:
    """Route coordinates along the bus lane of a chain of road segments (see module docstring).

    Attributes:
        network: the highway-env road network.
        lanes, bus_lane, lane_width: lane count, the bus lane's id, the lane width (m).
        length: route length along the bus lane (m).
        max_curvature: largest |κ| of any lane of the network (1/m).
    """

    def __init__(self, pieces: Sequence[Piece], lanes: int = 2, lane_width: float = 4.0,
                 speed_limit: float = 13.89) -> None:
        if isinstance(lanes, bool) or not isinstance(lanes, (int, np.integer)) or lanes < 1:
            raise ValueError(f"lanes must be an int >= 1, got {lanes!r}")
        self.lanes = int(lanes)
        self.bus_lane = self.lanes - 1
        self.lane_width = _positive("lane_width", lane_width)
        self.speed_limit = _positive("speed_limit", speed_limit)
        self.network = RoadNetwork()
        self.segments: list[_Segment] = []
        self._index: dict[tuple[str, str], int] = {}
        self.max_curvature = 0.0
        # reference line = the bus lane's centre; pose (x, y, heading) in highway-env's frame
        x, y, heading = 0.0, 0.0, 0.0
        s = 0.0
        for piece in pieces:
            if isinstance(piece, Straight):
                x, y, heading, s = self._add_straight(x, y, heading, s, piece.length)
                continue
            sign = 1.0 if piece.turn == "left" else -1.0
            kappa = 1.0 / piece.radius
            n = piece.transition_steps
            ramps = []
            if piece.transition > 0.0:
                ramps = [kappa * (k - 0.5) / n for k in range(1, n + 1)]
                step_len = piece.transition / n
            for k_ramp in ramps:
                x, y, heading, s = self._add_arc(x, y, heading, s, 1.0 / k_ramp,
                                                 step_len * k_ramp, sign)
            main = math.radians(piece.angle) - piece.transition * kappa
            # arcs of at most 90 deg: highway-env's CircularLane projects within +-180 deg only
            parts = max(1, math.ceil(main / (0.5 * math.pi) - 1e-9))
            for _ in range(parts):
                x, y, heading, s = self._add_arc(x, y, heading, s, piece.radius, main / parts,
                                                 sign)
            for k_ramp in reversed(ramps):
                x, y, heading, s = self._add_arc(x, y, heading, s, 1.0 / k_ramp,
                                                 step_len * k_ramp, sign)
        self.length = s
        self._starts = [seg.start for seg in self.segments]
        self._kappa = [seg.curvature for seg in self.segments]
        # curvature breakpoints, merged where consecutive segments share a curvature
        br: list[float] = []
        kv: list[float] = []
        for seg in self.segments:
            if kv and kv[-1] == seg.curvature:
                continue
            br.append(seg.start)
            kv.append(seg.curvature)
        self._k_starts = br
        self._k_values = kv
        # neighbouring lanes of every lane (same, previous and next segment), for fast lane
        # tracking of the vehicles
        self.candidates: dict[LaneIndex, list[tuple[LaneIndex, AbstractLane]]] = {}
        for i, seg in enumerate(self.segments):
            near = [self.segments[j] for j in (i - 1, i, i + 1) if 0 <= j < len(self.segments)]
            cands = [((g.nodes[0], g.nodes[1], k), self.network.get_lane((*g.nodes, k)))
                     for g in near for k in range(self.lanes)]
            for k in range(self.lanes):
                self.candidates[(seg.nodes[0], seg.nodes[1], k)] = cands

    # ------------------------------------------------------------------ construction
    def _line_types(self, lane: int) -> list[int]:
        return [LineType.CONTINUOUS_LINE if lane == 0 else LineType.STRIPED,
                LineType.CONTINUOUS_LINE if lane == self.lanes - 1 else LineType.NONE]

    def _nodes(self) -> tuple[str, str]:
        i = len(self.segments)
        return f"n{i}", f"n{i + 1}"

    def _add_straight(self, x: float, y: float, heading: float, s: float,
                      length: float) -> tuple[float, float, float, float]:
        d = np.array([math.cos(heading), math.sin(heading)])
        n = np.array([-d[1], d[0]])  # highway-env's lateral direction (to the right)
        start = np.array([x, y])
        nodes = self._nodes()
        bus_lane: AbstractLane | None = None
        for k in range(self.lanes):
            off = (k - self.bus_lane) * self.lane_width
            lane = StraightLane(start + off * n, start + length * d + off * n,
                                width=self.lane_width, line_types=self._line_types(k),
                                speed_limit=self.speed_limit)
            self.network.add_lane(*nodes, lane)
            if k == self.bus_lane:
                bus_lane = lane
        assert bus_lane is not None
        self._index[nodes] = len(self.segments)
        self.segments.append(_Segment(nodes, s, length, 0.0, bus_lane))
        end = start + length * d
        return float(end[0]), float(end[1]), heading, s + length

    def _add_arc(self, x: float, y: float, heading: float, s: float, radius: float,
                 angle: float, sign: float) -> tuple[float, float, float, float]:
        """An arc of the bus lane of ``radius`` turning by ``angle`` (rad), left if sign > 0.

        highway-env's frame has y pointing down on screen: its ``clockwise`` arcs (heading
        increasing) are right turns for the driver, the lanes at larger lateral are inside them.
        """
        clockwise = sign < 0.0
        n = np.array([-math.sin(heading), math.cos(heading)])  # to the right
        p = np.array([x, y])
        if clockwise:  # right turn: centre on the right
            centre = p + radius * n
            phi0 = math.atan2(-n[1], -n[0])
            phi1 = phi0 + angle
        else:
            centre = p - radius * n
            phi0 = math.atan2(n[1], n[0])
            phi1 = phi0 - angle
        nodes = self._nodes()
        bus_lane: AbstractLane | None = None
        for k in range(self.lanes):
            off = (k - self.bus_lane) * self.lane_width
            r = radius - off if clockwise else radius + off
            if r <= 0.5 * self.lane_width:
                raise ValueError(f"curve radius {radius} m is too small for {self.lanes} lanes "
                                 f"of {self.lane_width} m")
            lane = CircularLane(centre, r, phi0, phi1, clockwise=clockwise,
                                width=self.lane_width, line_types=self._line_types(k),
                                speed_limit=self.speed_limit)
            self.network.add_lane(*nodes, lane)
            self.max_curvature = max(self.max_curvature, 1.0 / r)
            if k == self.bus_lane:
                bus_lane = lane
        assert bus_lane is not None
        self._index[nodes] = len(self.segments)
        length = radius * angle
        self.segments.append(_Segment(nodes, s, length, sign / radius, bus_lane))
        end = centre + radius * np.array([math.cos(phi1), math.sin(phi1)])
        heading1 = heading - sign * angle
        return float(end[0]), float(end[1]), heading1, s + length

    # ------------------------------------------------------------------ queries
    def segment_at(self, s: float) -> int:
        """Index of the segment holding route coordinate ``s`` (clamped to the road)."""
        i = bisect.bisect_right(self._starts, s) - 1
        return 0 if i < 0 else i

    def segment_of(self, lane_index: LaneIndex) -> int:
        """Index of the segment of a lane index."""
        return self._index[(lane_index[0], lane_index[1])]

    def lane_index(self, s: float, lane: int | None = None) -> LaneIndex:
        """The lane index (of ``lane``, default the bus lane) at route coordinate ``s``."""
        seg = self.segments[self.segment_at(s)]
        return seg.nodes[0], seg.nodes[1], self.bus_lane if lane is None else lane

    def lateral_of_lane(self, lane: int) -> float:
        """Offset (m) of a lane's centre from the bus lane's."""
        return (lane - self.bus_lane) * self.lane_width

    def position(self, s: float, lat: float = 0.0) -> np.ndarray:
        """World position (m) of route coordinate ``s`` at lateral offset ``lat``."""
        seg = self.segments[self.segment_at(s)]
        return seg.lane.position(s - seg.start, lat)

    def heading(self, s: float) -> float:
        """Heading (rad, highway-env's frame) of the bus lane at ``s``."""
        seg = self.segments[self.segment_at(s)]
        return float(seg.lane.heading_at(s - seg.start))

    def project(self, position: np.ndarray, hint: int) -> tuple[float, float, int]:
        """Route coordinates (s, lat) of a world position and its segment, searching from the
        segment ``hint`` (the one it was on or its lane's)."""
        i = hint
        n = len(self.segments)
        for _ in range(4):
            seg = self.segments[i]
            long, lat = seg.lane.local_coordinates(position)
            if long < 0.0 and i > 0:
                i -= 1
            elif long > seg.length and i < n - 1:
                i += 1
            else:
                break
        return seg.start + float(long), float(lat), i

    def curvature_at(self, s: float) -> float:
        """Signed curvature of the bus lane at ``s`` (1/m, left positive, 0 off the road)."""
        if s < 0.0 or s > self.length:
            return 0.0
        i = bisect.bisect_right(self._k_starts, s) - 1
        return self._k_values[i] if i >= 0 else 0.0

    def peak_curvature(self, a: float, b: float) -> float:
        """The curvature of largest magnitude (signed) on [a, b) along the bus lane (0 off the
        road)."""
        lo, hi = max(a, 0.0), min(b, self.length)
        if hi <= lo:
            return 0.0
        starts, values = self._k_starts, self._k_values
        i = bisect.bisect_right(starts, lo) - 1
        best = 0.0
        n = len(starts)
        while i < n and (i < 0 or starts[i] < hi):
            if i >= 0:
                k = values[i]
                if abs(k) > abs(best):
                    best = k
            i += 1
        return best


class TrafficRoad(Road):
    """A highway-env road that searches neighbours along a :class:`RouteFrame`.

    ``coords`` maps ``id(road user)`` to its route coordinates ``(s, lat, segment)``, refreshed
    by :meth:`refresh` after every simulation step; vehicles' :meth:`neighbour_vehicles` and
    distances use them. Objects with ``blocks_lane = False`` (pedestrians on the sidewalk) are
    not neighbours. ``events`` name road users by :meth:`user_number`, not by ``id``.

    Copies (``copy.deepcopy``) and pickles rekey ``coords`` by the copied road users' ids.
    """

    def __init__(self, frame: RouteFrame, np_random: np.random.Generator,
                 record_history: bool = False) -> None:
        super().__init__(network=frame.network, vehicles=[], road_objects=[],
                         np_random=np_random, record_history=record_history)
        self.frame = frame
        self.coords: dict[int, tuple[float, float, int]] = {}
        self.time = 0.0
        self.bus: Any = None
        self.events: list[dict[str, Any]] = []
        self._half_lane = 0.5 * frame.lane_width + 1.0  # highway-env's on_lane margin of 1 m
        self._numbered = 0

    def user_number(self, obj: Any) -> int:
        """The number naming road user ``obj`` in ``events``: 0, 1, ... in the order of their
        first mention, the same in copies and in every run of a seeded episode (an ``id`` is
        neither)."""
        n = getattr(obj, "road_user_number", None)
        if n is None:
            n = obj.road_user_number = self._numbered
            self._numbered += 1
        return n

    def __getstate__(self) -> dict[str, Any]:
        # coords are keyed by id(road user): store them with the road users themselves (a
        # copy's or an unpickled road's users have other ids); entries of users no longer on
        # the road are dropped
        state = self.__dict__.copy()
        coords = self.coords
        state["coords"] = [(o, coords[id(o)]) for group in (self.vehicles, self.objects)
                           for o in group if id(o) in coords]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        state["coords"] = {id(o): c for o, c in state["coords"]}
        self.__dict__.update(state)

    def hint_of(self, obj: Any) -> int:
        c = self.coords.get(id(obj))
        if c is not None:
            return c[2]
        if obj.lane_index is not None:
            return self.frame.segment_of(obj.lane_index)
        return 0

    def locate(self, obj: Any) -> tuple[float, float, int]:
        """Route coordinates of one road user, cached."""
        c = self.frame.project(obj.position, self.hint_of(obj))
        self.coords[id(obj)] = c
        return c

    def refresh(self) -> None:
        """Recompute every road user's route coordinates (after they moved)."""
        coords = self.coords
        project = self.frame.project
        for obj in self.vehicles:
            c = coords.get(id(obj))
            hint = c[2] if c is not None else self.hint_of(obj)
            coords[id(obj)] = project(obj.position, hint)
        for obj in self.objects:
            if getattr(obj, "moves", False) or id(obj) not in coords:
                c = coords.get(id(obj))
                hint = c[2] if c is not None else self.hint_of(obj)
                coords[id(obj)] = project(obj.position, hint)

    def forget(self, obj: Any) -> None:
        self.coords.pop(id(obj), None)

    def neighbour_vehicles(self, vehicle: Any, lane_index: LaneIndex | None = None
                           ) -> tuple[Any, Any]:
        """The nearest road users ahead of and behind ``vehicle`` in a lane, along the route."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        coords = self.coords
        c = coords.get(id(vehicle))
        s = c[0] if c is not None else self.locate(vehicle)[0]
        centre = self.frame.lateral_of_lane(lane_index[2])
        half = self._half_lane
        s_front = s_rear = None
        v_front = v_rear = None
        for group in (self.vehicles, self.objects):
            for v in group:
                if v is vehicle or not getattr(v, "blocks_lane", True):
                    continue
                co = coords.get(id(v))
                if co is None:
                    co = self.locate(v)
                if abs(co[1] - centre) > half:
                    continue
                sv = co[0]
                if s <= sv and (s_front is None or sv <= s_front):
                    s_front, v_front = sv, v
                elif sv < s and (s_rear is None or sv > s_rear):
                    s_rear, v_rear = sv, v
        return v_front, v_rear
