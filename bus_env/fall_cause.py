"""Why passengers lose balance: the cause of a recovery step or fall, from the bus motion.

Every standing passenger feels the same bus motion, so the cause of a loss of balance is decided
from the bus's own recent history, the ``window`` seconds before the env step in which it
happened. The causes, tested in this order (the first that holds wins):

``stop_jolt``
    the bus came to rest within the window (speed at most ``rest_speed`` at its end after
    moving): the deceleration drops to 0 at the standstill, the jolt of Sec. VI;
``braking_above_a_max``
    the bus braked harder than the passenger-safety limit a_max (Sec. IV) in the window;
``braking_above_a_c``
    it braked harder than the comfort limit a_c, eq. (4);
``oscillation``
    the acceleration changed sign at least ``oscillation_reversals`` times with an amplitude of
    at least ``oscillation_amplitude`` (a ringing or limit cycle of the controller);
``launch``
    the bus accelerated (a > ``launch_accel``) and did not brake beyond ``onset_accel``;
``braking_onset``
    the braking stayed within a_c but its onset was abrupt: a jerk below
    ``-onset_jerk`` (m/s³) while braking;
``braking_within_a_c``
    a smooth braking within the comfort limit (beyond ``onset_accel``) that this passenger
    could not hold (a_c is the limit of an upright unsupported passenger, Sec. II);
``other``
    none of the above.

The classification is a diagnosis, not a model input: it changes nothing in the simulation.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from lexbus.bus_env.checks import POSITIVE, Checked, require_int, spec_field
from lexbus.bus_env.params import BusParams

#: Every cause, in the order of precedence of :meth:`FallCauseRules.classify`; ``lateral``
#: (BusTraffic-v0 only) is a loss of balance of a passenger standing sideways, in a curve.
CAUSES: tuple[str, ...] = ("stop_jolt", "braking_above_a_max", "braking_above_a_c",
                           "oscillation", "launch", "braking_onset", "braking_within_a_c",
                           "other", "lateral")


@dataclass(frozen=True)
class FallCauseRules(Checked):
    """Thresholds of the cause attribution (SI units; every threshold > 0, ``safety_accel``
    above ``comfort_accel``).

    Attributes:
        comfort_accel: a_c (m/s²), eq. (4).
        safety_accel: a_max (m/s²), Sec. IV.
        window: seconds of bus motion before the event that are examined (s).
        rest_speed: speed below which the bus is at rest (m/s).
        oscillation_reversals: sign changes of the acceleration that make an oscillation.
        oscillation_amplitude: least |a| (m/s²) of a reversal that counts.
        launch_accel: acceleration (m/s²) above which the bus is launching.
        onset_accel: braking (m/s², > 0) below which braking does not count against a launch.
        onset_jerk: jerk magnitude (m/s³) of an abrupt braking onset.
        tolerance: margin (m/s²) above a limit before it counts as exceeded.
    """

    comfort_accel: float = spec_field(1.23, POSITIVE)
    safety_accel: float = spec_field(3.7, POSITIVE)
    window: float = spec_field(2.0, POSITIVE)
    rest_speed: float = spec_field(0.05, POSITIVE)
    oscillation_reversals: int = 3
    oscillation_amplitude: float = spec_field(0.3, POSITIVE)
    launch_accel: float = spec_field(0.3, POSITIVE)
    onset_accel: float = spec_field(0.3, POSITIVE)
    onset_jerk: float = spec_field(2.0, POSITIVE)
    tolerance: float = spec_field(1e-3, POSITIVE)

    def __post_init__(self) -> None:
        super().__post_init__()
        require_int(self, ("oscillation_reversals",), low=1)
        if self.safety_accel <= self.comfort_accel:
            raise ValueError("FallCauseRules.safety_accel must exceed comfort_accel")

    @classmethod
    def from_params(cls, params: BusParams, **kwargs: float) -> FallCauseRules:
        """The rules with a_c and a_max of ``params``."""
        return cls(comfort_accel=params.comfort_accel, safety_accel=params.safety_accel,
                   **kwargs)

    def classify(self, accel: np.ndarray, jerk: np.ndarray, speed: np.ndarray) -> str:
        """The cause of a loss of balance after this bus motion.

        Args:
            accel, jerk, speed: the bus acceleration (m/s²), jerk (m/s³) and speed (m/s) at the
                env steps of the window, oldest first, the last one the step of the event.
        """
        a = np.asarray(accel, dtype=float)
        j = np.asarray(jerk, dtype=float)
        v = np.asarray(speed, dtype=float)
        if a.size == 0:
            return "other"
        if v[-1] <= self.rest_speed and np.any(v > self.rest_speed):
            return "stop_jolt"
        braking = -float(a.min())
        if braking > self.safety_accel + self.tolerance:
            return "braking_above_a_max"
        if braking > self.comfort_accel + self.tolerance:
            return "braking_above_a_c"
        if self._reversals(a) >= self.oscillation_reversals:
            return "oscillation"
        if float(a.max()) > self.launch_accel and braking <= self.onset_accel:
            return "launch"
        if np.any((j < -self.onset_jerk) & (a < 0)):
            return "braking_onset"
        if braking > self.onset_accel:
            return "braking_within_a_c"
        return "other"

    def _reversals(self, a: np.ndarray) -> int:
        """Sign changes between accelerations of magnitude at least the amplitude."""
        big = a[np.abs(a) >= self.oscillation_amplitude]
        return int(np.count_nonzero(np.diff(np.sign(big)) != 0)) if big.size > 1 else 0


class CauseTracker:
    """What an env keeps to give every step with a loss of balance its cause.

    ``update`` is called once per env step with the bus state at its end (cheap: one deque
    append); the classification runs only on steps where someone stepped or fell.
    """

    def __init__(self, rules: FallCauseRules, dt: float) -> None:
        self.rules = rules
        self._history: deque[tuple[float, float, float]] = deque(
            maxlen=max(1, int(math.ceil(rules.window / dt - 1e-9)) + 1))

    def reset(self, accel: float, speed: float) -> None:
        """Forget the past: the bus at rest or cruising in ``accel`` (m/s²) at ``speed``."""
        self._history.clear()
        self._history.append((accel, 0.0, speed))

    def update(self, accel: float, jerk: float, speed: float, events: int) -> str:
        """Record one step; the cause of its ``events`` (steps + falls), or "" without any."""
        self._history.append((accel, jerk, speed))
        if not events:
            return ""
        a, j, v = np.array(self._history).T
        return self.rules.classify(a, j, v)
