"""Actuator logs as a real bus's logger writes them (Sec. VI): desired vs measured acceleration.

The paper identifies its bus's actuator delay and offset, eq. (12), from recordings of the
*desired* acceleration (what the controller commands) and the *measured* one (what the bus does).
This module writes and reads such recordings as CSV files with the header

    time,desired,measured            (s, m/s^2, m/s^2; optionally a fourth column ``speed``, m/s)

and records them from ``BusDecel-v0``: :class:`ActuatorLogger` is a Gymnasium wrapper that
appends, at every observation, the env's ``accel_command`` (desired) and ``accel`` (measured)
fields, which differ by the env's actuator model (``config["actuator"]``). The optional
``speed`` column lets the identification drop the samples where the bus stands still (the
offset acts as static friction there, not as a deceleration).

    env = ActuatorLogger(gym.make("BusDecel-v0", config={"actuator": "paper"}))
    ... drive an episode ...
    write_actuator_log("run.csv", env.log)
    log = read_actuator_log("run.csv")
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

#: Columns every log has, in this order.
LOG_COLUMNS: tuple[str, ...] = ("time", "desired", "measured")
#: The optional column.
SPEED_COLUMN = "speed"


@dataclass(frozen=True)
class ActuatorLog:
    """One recording: ``time`` (s, strictly increasing), ``desired`` and ``measured``
    accelerations (m/s^2), optionally ``speed`` (m/s); float64 arrays of equal length.

    Raises ValueError for mismatched lengths, fewer than 2 samples, non-finite values or a time
    that does not strictly increase (naming the first offending sample).
    """

    time: np.ndarray
    desired: np.ndarray
    measured: np.ndarray
    speed: np.ndarray | None = None
    name: str = "log"

    def __post_init__(self) -> None:
        cols = {"time": self.time, "desired": self.desired, "measured": self.measured}
        if self.speed is not None:
            cols[SPEED_COLUMN] = self.speed
        n = None
        for key, value in cols.items():
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim != 1:
                raise ValueError(f"actuator log {self.name!r}: column {key!r} must be 1-D, "
                                 f"got shape {arr.shape}")
            if n is None:
                n = arr.size
            elif arr.size != n:
                raise ValueError(f"actuator log {self.name!r}: column {key!r} has {arr.size} "
                                 f"values, 'time' has {n}")
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise ValueError(f"actuator log {self.name!r}: column {key!r} is not finite "
                                 f"at sample {int(bad[0])} ({arr[bad[0]]!r})")
            object.__setattr__(self, "speed" if key == SPEED_COLUMN else key, arr)
        if n is None or n < 2:
            raise ValueError(f"actuator log {self.name!r} needs at least 2 samples, got {n}")
        steps = np.diff(self.time)
        bad = np.flatnonzero(steps <= 0.0)
        if bad.size:
            i = int(bad[0]) + 1
            raise ValueError(f"actuator log {self.name!r}: time must strictly increase, but "
                             f"sample {i} (t = {self.time[i]!r} s) follows t = "
                             f"{self.time[i - 1]!r} s")

    def __len__(self) -> int:
        return int(self.time.size)

    @property
    def duration(self) -> float:
        """Time from the first to the last sample (s)."""
        return float(self.time[-1] - self.time[0])

    @property
    def period(self) -> float:
        """Median sampling period (s)."""
        return float(np.median(np.diff(self.time)))


def write_actuator_log(path: str | Path, log: ActuatorLog) -> Path:
    """Write ``log`` as CSV (header ``time,desired,measured[,speed]``, full float precision)."""
    path = Path(path)
    cols = [log.time, log.desired, log.measured]
    header = list(LOG_COLUMNS)
    if log.speed is not None:
        cols.append(log.speed)
        header.append(SPEED_COLUMN)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in zip(*(c.tolist() for c in cols), strict=True):
            w.writerow([repr(float(v)) for v in row])
    return path


def read_actuator_log(path: str | Path) -> ActuatorLog:
    """Read a CSV actuator log; the columns ``time,desired,measured`` are required (any order,
    extra columns ignored except ``speed``). Raises ValueError naming a missing column, an
    unreadable value (with its line) or an invalid log (see :class:`ActuatorLog`)."""
    path = Path(path)
    name = str(path)
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"actuator log {name!r} is empty (expected a header "
                             f"{','.join(LOG_COLUMNS)})") from None
        missing = [c for c in LOG_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"actuator log {name!r} lacks column(s) {', '.join(missing)}; "
                             f"header is {','.join(header)!r}, expected "
                             f"{','.join(LOG_COLUMNS)}")
        wanted = list(LOG_COLUMNS) + ([SPEED_COLUMN] if SPEED_COLUMN in header else [])
        idx = [header.index(c) for c in wanted]
        data: list[list[float]] = [[] for _ in wanted]
        for line, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            for k, i in enumerate(idx):
                try:
                    data[k].append(float(row[i]))
                except (IndexError, ValueError):
                    cell = row[i] if i < len(row) else "<missing>"
                    raise ValueError(f"actuator log {name!r}, line {line}: column "
                                     f"{wanted[k]!r} is not a number ({cell!r})") from None
    arrays = [np.asarray(d, dtype=np.float64) for d in data]
    speed = arrays[3] if len(arrays) > 3 else None
    return ActuatorLog(arrays[0], arrays[1], arrays[2], speed, name=name)


class ActuatorLogger(gym.Wrapper):
    """Record ``BusDecel-v0``'s desired (``accel_command``) and measured (``accel``) acceleration
    at every observation, as a bus's logger would (one sample per control period).

    Args:
        env: a ``BusDecel-v0`` env (possibly wrapped).
        include_speed: also record the bus speed (m/s) as a fourth column ``speed``.
        max_episodes: how many episodes to keep.

    Attributes:
        logs: one :class:`ActuatorLog` per finished or running episode (at most
            ``max_episodes``, oldest dropped); ``log`` is the current (last) one.
    """

    def __init__(self, env: gym.Env, include_speed: bool = False, max_episodes: int = 16) -> None:
        super().__init__(env)
        fields = tuple(getattr(env.unwrapped, "observation_fields", ()))
        missing = [f for f in ("time", "accel", "accel_command", "speed") if f not in fields]
        if missing:
            raise ValueError(f"ActuatorLogger needs observation fields {', '.join(missing)}")
        if not isinstance(max_episodes, int) or max_episodes < 1:
            raise ValueError(f"max_episodes must be an int >= 1, got {max_episodes!r}")
        self._i = {f: fields.index(f) for f in ("time", "accel", "accel_command", "speed")}
        self.include_speed = bool(include_speed)
        self.max_episodes = max_episodes
        self._episodes: list[list[tuple[float, float, float, float]]] = []

    def _record(self, obs: Any) -> None:
        o = np.asarray(obs, dtype=np.float64).reshape(-1)
        i = self._i
        self._episodes[-1].append((float(o[i["time"]]), float(o[i["accel_command"]]),
                                   float(o[i["accel"]]), float(o[i["speed"]])))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._episodes.append([])
        del self._episodes[:-self.max_episodes]
        self._record(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self._episodes:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._record(obs)
        return obs, reward, terminated, truncated, info

    @property
    def logs(self) -> list[ActuatorLog]:
        return [self._as_log(rows, k) for k, rows in enumerate(self._episodes) if len(rows) >= 2]

    @property
    def log(self) -> ActuatorLog:
        """The current episode's log (ValueError before two samples are recorded)."""
        if not self._episodes:
            raise ValueError("no episode recorded yet: call reset() and step()")
        return self._as_log(self._episodes[-1], len(self._episodes) - 1)

    def _as_log(self, rows: Sequence[tuple[float, float, float, float]], k: int) -> ActuatorLog:
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
        speed = arr[:, 3].copy() if self.include_speed else None
        return ActuatorLog(arr[:, 0].copy(), arr[:, 1].copy(), arr[:, 2].copy(), speed,
                           name=f"episode {k}")


def rest_mask(log: ActuatorLog, run: int = 3) -> np.ndarray:
    """Samples where the bus stands still: ``speed <= 0`` if the log has speeds, else runs of at
    least ``run`` consecutive samples whose measured acceleration is exactly 0 (a bus held by
    its brakes; a moving bus with an offset or noise never reads exactly 0 for long)."""
    if log.speed is not None:
        return log.speed <= 0.0
    zero = log.measured == 0.0
    mask = np.zeros(len(log), dtype=bool)
    i, n = 0, len(log)
    while i < n:
        if zero[i]:
            j = i
            while j < n and zero[j]:
                j += 1
            if j - i >= run:
                mask[i:j] = True
            i = j
        else:
            i += 1
    return mask


__all__ = ["LOG_COLUMNS", "ActuatorLog", "ActuatorLogger", "read_actuator_log", "rest_mask",
           "write_actuator_log"]
