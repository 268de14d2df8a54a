"""Named observation fields of ``BusDecel-v0`` and a view to read them by name.

Controllers and agents never hard-code indices: they read ``env.unwrapped.observation_fields``
or use an :class:`ObservationView`::

    view = ObservationView(env.unwrapped.observation_fields)
    speed = obs[view.index["speed"]]
    d = view.decode(obs)            # {"time": ..., "speed": ..., ...} as Python floats

All distances are measured from the bus front along the lane, within the sensor range R; a
"nothing seen" distance reads R (and the matching ``*_present`` flag 0).

The envs assemble an observation from the bus's own fields (named by :class:`BusReading`) and a
:class:`WorldReading` (what its sensors see, ``World.observe``), whose fields are named like the
observation's, with an :class:`ObservationPacker` built from the env's field list.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

FIELD_DOCS: dict[str, str] = {
    "time": "time since the episode started (s); the MPC aligns its 1 s grid to it",
    "speed": "bus speed v (m/s)",
    "accel": "actual bus acceleration a (m/s^2, negative = braking), what passengers feel",
    "desired_speed": "desired speed v_des of the lexicographic levels (3) (m/s)",
    "obstacle_present": "1 if an obstacle (object, person, vehicle rear) is within range",
    "obstacle_distance": "bus front to the nearest obstacle ahead (m); R if none",
    "obstacle_speed": "its speed (m/s); 0 for static obstacles",
    "obstacle_accel": "its acceleration (m/s^2); 0 for static obstacles",
    "obstacle_is_person": "1 if it is a person (Sec. IV), including a pedestrian who stepped in",
    "obstacle_is_vehicle": "1 if it is a lead vehicle",
    "stop_present": "1 if a stop line the bus must stop at is within range",
    "stop_distance": "bus front to that stop line (m): a red/amber light, an unserved bus stop "
                     "or the terminal; R if none; down to -stop_tolerance while dwelling",
    "light_present": "1 if a traffic light is within range",
    "light_distance": "bus front to the next light's stop line (m); R if none",
    "light_is_red": "1 if that light is red",
    "light_time_to_change": "time until that light changes (s, capped); 0 if none",
    "pedestrian_present": "1 if a pedestrian waits (or walks) on the sidewalk ahead within range",
    "pedestrian_distance": "bus front to the next such pedestrian along the road (m); R if none",
    "pedestrian_time_to_step_in": "time that pedestrian needs to be in the lane (s), Sec. VII; "
                                  "decreasing once they walk; 0 if none",
    "light_is_amber": "1 if the next light is amber",
    "stop_is_terminal": "1 if the stop line is the terminal stop",
    "dwell_remaining": "dwell time still required at the bus stop ahead (s); 0 if none",
    "accel_command": "acceleration currently commanded (m/s^2): differs from accel by the "
                     "actuator offset and the jerk still in the delay line (Sec. VI)",
    "jerk": "jerk commanded by the last action (m/s^3)",
    "position": "bus front position along the route (m)",
    "pedestrian2_present": "1 if a second pedestrian waits (or walks) behind the next one",
    "pedestrian2_distance": "bus front to that second pedestrian (m); R if none",
    "pedestrian2_time_to_step_in": "time the second pedestrian needs to be in the lane (s); "
                                   "0 if none. Beyond the paper's next-pedestrian heuristic "
                                   "(Sec. VII): one hidden behind the next may already walk",
}

OBSERVATION_FIELDS: tuple[str, ...] = tuple(FIELD_DOCS)


class BusReading(NamedTuple):
    """The bus's own observation fields (see ``FIELD_DOCS``)."""

    time: float
    speed: float
    accel: float
    desired_speed: float
    accel_command: float
    jerk: float
    position: float


class WorldReading(NamedTuple):
    """What the bus's sensors see ahead: the road's observation fields (see ``FIELD_DOCS``).

    Distances (m) from the bus front along the lane, R if nothing is seen; times (s); flags 0.0
    or 1.0.
    """

    obstacle_present: float
    obstacle_distance: float
    obstacle_speed: float
    obstacle_accel: float
    obstacle_is_person: float
    obstacle_is_vehicle: float
    stop_present: float
    stop_distance: float
    light_present: float
    light_distance: float
    light_is_red: float
    light_time_to_change: float
    pedestrian_present: float
    pedestrian_distance: float
    pedestrian_time_to_step_in: float
    light_is_amber: float
    stop_is_terminal: float
    dwell_remaining: float
    pedestrian2_present: float
    pedestrian2_distance: float
    pedestrian2_time_to_step_in: float


#: ``new_reading(WorldReading, values)``: a reading from the tuple of its values in field order,
#: without the argument parsing of ``WorldReading(...)`` (the envs' per-step hot path).
new_reading = tuple.__new__

#: The fields of a :class:`BusReading` followed by those of a :class:`WorldReading`.
READING_FIELDS: tuple[str, ...] = BusReading._fields + WorldReading._fields
if sorted(READING_FIELDS) != sorted(OBSERVATION_FIELDS):
    raise RuntimeError("BusReading and WorldReading must name every observation field once")


class ObservationPacker:
    """Writes the bus's fields, a :class:`WorldReading` and ``extra`` values into float32
    observation vectors whose entries follow ``fields``.

    :meth:`pack` is generated from the field list (``source`` holds its text): its parameters
    are the :class:`BusReading` fields, the world reading and the extra values; it unpacks the
    latter into variables named like the fields and hands everything to one
    ``struct.pack_into`` in the order of ``fields``, as fast as a hand-written call.

    Arguments:
        fields: the env's observation fields, in order.
        extra: names of the values after the readings (the env's own fields), in the order
            they are handed to :meth:`pack`.
    """

    def __init__(self, fields: Sequence[str], extra: Sequence[str] = ()) -> None:
        extra = tuple(extra)
        sources = READING_FIELDS + extra
        missing = [f for f in fields if f not in sources]
        if missing or sorted(fields) != sorted(sources):
            raise ValueError(f"observation fields {tuple(fields)} must be those of the "
                             f"readings and {extra} once each"
                             + (f" (unknown: {', '.join(missing)})" if missing else ""))
        self.fields: tuple[str, ...] = tuple(fields)
        self.extra: tuple[str, ...] = extra
        n = len(self.fields)
        buffer = bytearray(4 * n)
        # the readings' fields are identifiers; extra ones need not be (curvature_2.5m)
        name = {f: f for f in READING_FIELDS} | {f: f"extra_{i}" for i, f in enumerate(extra)}
        unpacked = WorldReading._fields + extra
        self.source = "".join([
            f"def pack({', '.join(BusReading._fields)}, world, extra=()):\n",
            f"    ({', '.join(name[f] for f in unpacked)},) = world + extra\n",
            f"    _pack_into(_buffer, 0, {', '.join(name[f] for f in self.fields)})\n",
            "    return _vector.copy()\n",
        ])
        namespace: dict[str, object] = {
            "_pack_into": struct.Struct(f"={n}f").pack_into, "_buffer": buffer,
            "_vector": np.frombuffer(buffer, dtype=np.float32)}
        exec(compile(self.source, f"<ObservationPacker of {n} fields>", "exec"), namespace)
        self.pack = namespace["pack"]  # type: ignore[method-assign]  # the generated one

    def __reduce__(self) -> tuple[type[ObservationPacker], tuple[tuple[str, ...], ...]]:
        # copies and pickles are rebuilt from the field lists: the generated function, its
        # struct and its buffer view (scratch space, no state) are made anew for each copy
        return type(self), (self.fields, self.extra)

    def pack(self, time: float, speed: float, accel: float, desired_speed: float,
             accel_command: float, jerk: float, position: float, world: WorldReading,
             extra: tuple[float, ...] = ()) -> np.ndarray:
        """A new observation vector (float32, rounded from the floats given): the bus's
        fields (:class:`BusReading`), what it sees and the extra values. Each instance
        replaces this method by its generated function."""
        raise NotImplementedError


@dataclass(frozen=True)
class ObservationView:
    """Read an observation vector by field name.

    Attributes:
        fields: the field names in order.
        index: name -> position in the vector.
    """

    fields: tuple[str, ...]
    index: Mapping[str, int]

    def __init__(self, fields: Sequence[str] = OBSERVATION_FIELDS) -> None:
        object.__setattr__(self, "fields", tuple(fields))
        object.__setattr__(self, "index", {name: i for i, name in enumerate(self.fields)})

    def decode(self, obs: Sequence[float] | np.ndarray) -> dict[str, float]:
        """The observation as ``{field: float}``."""
        values = obs.tolist() if isinstance(obs, np.ndarray) else list(obs)
        if len(values) != len(self.fields):
            raise ValueError(f"observation has {len(values)} values, expected "
                             f"{len(self.fields)}")
        return dict(zip(self.fields, values, strict=True))

    def get(self, obs: Sequence[float] | np.ndarray, name: str) -> float:
        """One field of an observation as a float."""
        return float(obs[self.index[name]])

    def encode(self, values: Mapping[str, float]) -> np.ndarray:
        """A float32 vector from ``{field: value}`` (every field required)."""
        missing = [f for f in self.fields if f not in values]
        if missing:
            raise ValueError(f"missing observation fields: {', '.join(missing)}")
        return np.array([values[f] for f in self.fields], dtype=np.float32)


def observation_bounds(*, time_limit: float, top_speed: float, accel_low: float,
                       accel_high: float, desired_speed: float, sensor_range: float,
                       obstacle_speed: float, obstacle_accel_low: float,
                       obstacle_accel_high: float, stop_tolerance: float, light_ttc: float,
                       step_in_time: float, dwell: float, accel_command_low: float,
                       accel_command_high: float, jerk: float, route_length: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of every field (float32 arrays, in field order)."""
    R = sensor_range
    b = {
        "time": (0.0, time_limit),
        "speed": (0.0, top_speed),
        "accel": (accel_low, accel_high),
        "desired_speed": (0.0, desired_speed),
        "obstacle_present": (0.0, 1.0),
        "obstacle_distance": (0.0, R),
        "obstacle_speed": (0.0, obstacle_speed),
        "obstacle_accel": (obstacle_accel_low, obstacle_accel_high),
        "obstacle_is_person": (0.0, 1.0),
        "obstacle_is_vehicle": (0.0, 1.0),
        "stop_present": (0.0, 1.0),
        "stop_distance": (-stop_tolerance, R),
        "light_present": (0.0, 1.0),
        "light_distance": (0.0, R),
        "light_is_red": (0.0, 1.0),
        "light_time_to_change": (0.0, light_ttc),
        "pedestrian_present": (0.0, 1.0),
        "pedestrian_distance": (0.0, R),
        "pedestrian_time_to_step_in": (0.0, step_in_time),
        "light_is_amber": (0.0, 1.0),
        "stop_is_terminal": (0.0, 1.0),
        "dwell_remaining": (0.0, dwell),
        "accel_command": (accel_command_low, accel_command_high),
        "jerk": (-jerk, jerk),
        "position": (0.0, route_length),
        "pedestrian2_present": (0.0, 1.0),
        "pedestrian2_distance": (0.0, R),
        "pedestrian2_time_to_step_in": (0.0, step_in_time),
    }
    low = np.array([b[f][0] for f in OBSERVATION_FIELDS], dtype=np.float32)
    high = np.array([b[f][1] for f in OBSERVATION_FIELDS], dtype=np.float32)
    return low, high
