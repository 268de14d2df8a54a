"""Identification of the actuator's time delay and constant offset, eq. (12) (Sec. VI).

The paper's bus tracked the desired deceleration about 0.2 s late and 0.42 m/s^2 too strong.
Both constants come from minimising the sum of absolute differences between the desired and
the measured acceleration over the recorded experiments, eq. (12):

    min_{o, d}  sum_k | a_des(t_k - d) - o - a_meas(t_k) |

with ``d`` >= 0 the delay (s) and ``o`` the offset (m/s^2, the extra deceleration of
:class:`lexbus.bus_env.dynamics.ActuatorModel`: a_meas(t) = a_des(t - d) - o while moving). The
paper writes the same sum with the measured signal shifted forward, |x_des_k + x_c -
x_meas_{k+d}|; shifting the *desired* signal back is the same model on the same samples, and
interpolating the noise-free command instead of the noisy measurement keeps the objective
unbiased below the sampling grid (linear interpolation of white noise halves its variance at
mid-grid, which would pull a delay refined on the measurement towards half samples).

Algorithm (:func:`identify`):

1. For a given delay the L1-optimal offset is the median of the residuals
   a_des(t_k - d) - a_meas(t_k): the objective profiled over the offset is
   J(d) = sum_k |r_k(d) - median(r(d))|.
2. The delay is searched on the log's time grid d = 0, h, 2h, ... <= ``max_delay`` (h the
   median sampling period); every candidate is evaluated on the same samples (those at least
   ``max_delay`` after the start of their log, bus moving), so the sums are comparable.
3. It is refined below the grid within one step on either side of the best grid point by
   linear interpolation of the desired signal (exact for the env's piecewise-linear command):
   a fine scan (h / 10), then golden-section search to ``refine_tol``.
4. Samples where the bus stands still are left out (there the offset is static friction, the
   measured acceleration is 0): those with ``speed <= 0`` if the log has speeds, else runs of
   at least ``rest_run`` exact zeros (:func:`lexbus.bus_env.actuator_log.rest_mask`).

Uncertainty: a **moving-block bootstrap** -- the usable samples of each log are resampled in
contiguous blocks of ``block`` s (which keeps the residuals' autocorrelation, e.g. of a
low-pass actuator noise), the fit is repeated ``bootstrap`` times with a seeded generator, and
the standard deviation and the 2.5-97.5 % percentiles of the estimates are reported. It
measures the sampling spread of the estimator, not a model error (a delay that is not constant,
a non-constant offset).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from lexbus.bus_env.actuator_log import ActuatorLog, rest_mask
from lexbus.bus_env.checks import require_finite, require_int

#: Fewest usable samples (moving, after the first ``max_delay``) a fit accepts.
MIN_SAMPLES = 10

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


@dataclass(frozen=True)
class IdentificationSettings:
    """Settings of :func:`identify`.

    Attributes:
        max_delay: largest delay searched (s); the first ``max_delay`` s of each log only feed
            the shifted desired signal.
        bootstrap: number of block-bootstrap resamples for the uncertainty (0: none).
        block: bootstrap block length (s).
        seed: seed of the bootstrap's generator.
        refine_tol: bracket width (s) at which the sub-grid refinement stops.
        rest_run: consecutive exact zeros of the measured acceleration that count as standing
            still when the log has no ``speed`` column.
    """

    max_delay: float = 1.0
    bootstrap: int = 200
    block: float = 1.0
    seed: int = 0
    refine_tol: float = 1e-5
    rest_run: int = 3

    def __post_init__(self) -> None:
        require_finite(self, ("max_delay", "block", "refine_tol"))
        require_int(self, ("bootstrap", "seed", "rest_run"))
        if self.rest_run < 1:
            raise ValueError(f"IdentificationSettings.rest_run must be >= 1, "
                             f"got {self.rest_run!r}")


@dataclass(frozen=True)
class ActuatorEstimate:
    """Result of :func:`identify`: ``delay`` (s) and ``offset`` (m/s^2) with their uncertainty.

    ``delay`` and ``offset`` make it usable wherever an ``ActuatorModel``-like compensation is
    expected (``LexMPC(..., compensation=estimate)``).

    Attributes:
        delay, offset: the minimiser of (12).
        delay_std, offset_std: bootstrap standard deviations (nan without bootstrap).
        delay_ci95, offset_ci95: bootstrap 2.5 and 97.5 percentiles (nan without bootstrap).
        residual: mean |a_des(t - delay) - offset - a_meas(t)| over the used samples (m/s^2).
        raw_residual: the same without correction (delay 0, offset 0).
        samples: number of samples used; grid_step: the delay grid h (s).
        uncertainty: how the uncertainty was computed.
        grid_delay: the best delay on the grid, before refinement (s).
    """

    delay: float
    offset: float
    delay_std: float
    offset_std: float
    delay_ci95: tuple[float, float]
    offset_ci95: tuple[float, float]
    residual: float
    raw_residual: float
    samples: int
    grid_step: float
    grid_delay: float
    uncertainty: str
    bootstrap_delays: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    bootstrap_offsets: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary (SI units: s, m/s^2)."""
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "delay": float(self.delay),
            "offset": float(self.offset),
            "delay_std": num(self.delay_std),
            "offset_std": num(self.offset_std),
            "delay_ci95": [num(v) for v in self.delay_ci95],
            "offset_ci95": [num(v) for v in self.offset_ci95],
            "residual": float(self.residual),
            "raw_residual": float(self.raw_residual),
            "samples": int(self.samples),
            "grid_step": float(self.grid_step),
            "grid_delay": float(self.grid_delay),
            "uncertainty": self.uncertainty,
        }

    def corrected(self, log: ActuatorLog) -> np.ndarray:
        """The measured acceleration with delay and offset removed, a_meas(t + delay) + offset,
        at the log's times (Fig. 7's red curve); nan where t + delay is beyond the log."""
        t = log.time + self.delay
        out = np.interp(t, log.time, log.measured) + self.offset
        out[t > log.time[-1] + 1e-12] = np.nan
        return out

    def predicted(self, log: ActuatorLog) -> np.ndarray:
        """The measured acceleration the model predicts, a_des(t - delay) - offset (m/s^2);
        nan where t - delay is before the log."""
        t = log.time - self.delay
        out = np.interp(t, log.time, log.desired) - self.offset
        out[t < log.time[0] - 1e-12] = np.nan
        return out


class _L1Problem:
    """Eq. (12) over a fixed set of samples of one or more logs."""

    def __init__(self, logs: Sequence[ActuatorLog], settings: IdentificationSettings) -> None:
        self.logs = list(logs)
        self.settings = settings
        self.step = min(log.period for log in self.logs)
        if settings.max_delay < self.step:
            raise ValueError(f"max_delay ({settings.max_delay} s) is below the log's sampling "
                             f"period ({self.step:g} s)")
        self.K = int(math.floor(settings.max_delay / self.step + 1e-9))
        self.max_delay = self.K * self.step
        self.times: list[np.ndarray] = []
        self.meas: list[np.ndarray] = []
        self.slices: list[slice] = []
        n = 0
        for log in self.logs:
            if float(np.ptp(log.desired)) <= 1e-9:
                raise ValueError(f"actuator log {log.name!r}: the desired acceleration is "
                                 f"constant, the delay cannot be identified from it")
            use = ~rest_mask(log, settings.rest_run)
            use &= log.time >= log.time[0] + self.max_delay - 1e-9 * max(1.0, self.max_delay)
            self.times.append(log.time[use])
            self.meas.append(log.measured[use])
            self.slices.append(slice(n, n + int(use.sum())))
            n += int(use.sum())
        self.n = n
        if n < MIN_SAMPLES:
            names = ", ".join(repr(log.name) for log in self.logs)
            raise ValueError(f"actuator log(s) {names} too short: {n} usable samples (bus "
                             f"moving, at least max_delay = {self.max_delay:g} s after the "
                             f"start), need at least {MIN_SAMPLES}")

    def residuals(self, delay: float) -> np.ndarray:
        """r_k(d) = a_des(t_k - d) - a_meas(t_k) over all used samples (m/s^2)."""
        parts = [np.interp(t - delay, log.time, log.desired) - m
                 for log, t, m in zip(self.logs, self.times, self.meas, strict=True)]
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def profile(self, delay: float, idx: np.ndarray | None) -> tuple[float, float]:
        """(mean absolute residual at the L1-optimal offset, that offset) for a delay."""
        r = self.residuals(delay)
        if idx is not None:
            r = r[idx]
        off = float(np.median(r))
        return float(np.mean(np.abs(r - off))), off

    def fit(self, idx: np.ndarray | None = None) -> tuple[float, float, float, float]:
        """(delay, offset, objective, best grid delay) on the samples ``idx`` (all if None)."""
        h = self.step
        grid = [self.profile(k * h, idx)[0] for k in range(self.K + 1)]
        k = int(np.argmin(grid))
        lo = max(0.0, (k - 1) * h)
        hi = min(self.max_delay, (k + 1) * h)
        fine = np.linspace(lo, hi, 21)
        vals = [self.profile(float(d), idx)[0] for d in fine]
        j = int(np.argmin(vals))
        a, b = float(fine[max(j - 1, 0)]), float(fine[min(j + 1, len(fine) - 1)])
        best_d, best_v = float(fine[j]), vals[j]
        c = b - _GOLDEN * (b - a)
        d = a + _GOLDEN * (b - a)
        fc, fd = self.profile(c, idx)[0], self.profile(d, idx)[0]
        while b - a > self.settings.refine_tol:
            if fc <= fd:
                b, d, fd = d, c, fc
                c = b - _GOLDEN * (b - a)
                fc = self.profile(c, idx)[0]
            else:
                a, c, fc = c, d, fd
                d = a + _GOLDEN * (b - a)
                fd = self.profile(d, idx)[0]
        for cand, val in ((c, fc), (d, fd)):
            if val < best_v:
                best_d, best_v = cand, val
        value, off = self.profile(best_d, idx)
        return best_d, off, value, k * h

    def block_resample(self, rng: np.random.Generator) -> np.ndarray:
        """Indices of one moving-block bootstrap resample (blocks within each log)."""
        L = max(1, int(round(self.settings.block / self.step)))
        out = []
        for sl in self.slices:
            m = sl.stop - sl.start
            if m == 0:
                continue
            b = min(L, m)
            starts = rng.integers(0, m - b + 1, size=int(math.ceil(m / b)))
            idx = (starts[:, None] + np.arange(b)[None, :]).reshape(-1)[:m]
            out.append(idx + sl.start)
        return np.concatenate(out)


def identify(logs: ActuatorLog | Sequence[ActuatorLog],
             settings: IdentificationSettings | None = None,
             progress: Callable[[Iterable[int]], Iterable[int]] | None = None) -> ActuatorEstimate:
    """Estimate the actuator's delay (s) and offset (m/s^2) from one or more logs, eq. (12).

    ``progress`` wraps the iterable of bootstrap resamples (e.g. ``tqdm``) to show progress.

    Raises ValueError for an empty list, a log that is too short (fewer than
    :data:`MIN_SAMPLES` moving samples after ``max_delay``) or whose desired acceleration is
    constant. Bad columns, NaNs and non-increasing times are rejected by
    :class:`lexbus.bus_env.actuator_log.ActuatorLog` itself.
    """
    s = settings or IdentificationSettings()
    if isinstance(logs, ActuatorLog):
        logs = [logs]
    logs = list(logs)
    if not logs:
        raise ValueError("identify needs at least one actuator log")
    for log in logs:
        if not isinstance(log, ActuatorLog):
            raise ValueError(f"identify expects ActuatorLog objects, got {type(log).__name__}")
    prob = _L1Problem(logs, s)
    delay, offset, value, grid_delay = prob.fit()
    raw = float(np.mean(np.abs(prob.residuals(0.0))))
    nan = math.nan
    d_std = o_std = nan
    d_ci = o_ci = (nan, nan)
    bd = bo = np.zeros(0)
    if s.bootstrap > 0:
        rng = np.random.default_rng(s.seed)
        draws = range(s.bootstrap) if progress is None else progress(range(s.bootstrap))
        est = np.array([prob.fit(prob.block_resample(rng))[:2] for _ in draws])
        bd, bo = est[:, 0], est[:, 1]
        d_std, o_std = float(np.std(bd, ddof=1)), float(np.std(bo, ddof=1))
        d_ci = (float(np.percentile(bd, 2.5)), float(np.percentile(bd, 97.5)))
        o_ci = (float(np.percentile(bo, 2.5)), float(np.percentile(bo, 97.5)))
        how = (f"moving-block bootstrap: {s.bootstrap} resamples of "
               f"{max(1, round(s.block / prob.step)) * prob.step:g} s blocks (seed {s.seed})")
    else:
        how = "none (bootstrap = 0)"
    return ActuatorEstimate(
        delay=float(delay), offset=float(offset), delay_std=d_std, offset_std=o_std,
        delay_ci95=d_ci, offset_ci95=o_ci, residual=value, raw_residual=raw,
        samples=prob.n, grid_step=prob.step, grid_delay=float(grid_delay), uncertainty=how,
        bootstrap_delays=bd, bootstrap_offsets=bo,
    )


def synthetic_log(delay: float, offset: float, noise_std: float = 0.0, *,
                  period: float = 0.02, duration: float = 12.0, seed: int = 0,
                  name: str = "synthetic") -> ActuatorLog:
    """A log of a braking manoeuvre through an actuator with a pure ``delay`` (s) and
    ``offset`` (m/s^2) plus white measurement noise (m/s^2), sampled every ``period`` s
    (the paper's CAN bus: 20 ms). The desired profile is piecewise linear, like the paper's
    plans: ramps to -3.7 and -1.23 m/s^2 (Figs. 5, 6), a re-acceleration and a release; the
    measured one is a_des(t - delay) - offset + noise (exactly, between command samples too).
    """
    for name_, value in (("delay", delay), ("offset", offset), ("noise_std", noise_std),
                         ("period", period), ("duration", duration)):
        if not math.isfinite(value) or value < 0 or (value == 0 and name_ in ("period",
                                                                              "duration")):
            raise ValueError(f"{name_} must be a finite number >= 0 (> 0 for period, "
                             f"duration), got {value!r}")
    knots_t = np.array([0.0, 1.0, 2.0, 3.5, 4.5, 6.0, 7.0, 8.5, 9.5, 11.0, 12.0])
    knots_a = np.array([0.0, 0.0, -3.7, -3.7, -1.23, -1.23, 0.5, 0.5, -2.0, 0.0, 0.0])
    knots_t = knots_t * (duration / 12.0)
    t = np.arange(0.0, duration + 1e-9, period)
    desired = np.interp(t, knots_t, knots_a)
    rng = np.random.default_rng(seed)
    measured = np.interp(t - delay, knots_t, knots_a) - offset
    measured = measured + noise_std * rng.standard_normal(t.size)
    return ActuatorLog(t, desired, measured, name=name)


__all__ = ["MIN_SAMPLES", "ActuatorEstimate", "IdentificationSettings", "identify",
           "synthetic_log"]
