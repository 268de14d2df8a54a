"""Standing passengers whose balance is simulated with the linear inverted pendulum (LIP).

Model (paper Sec. II; Mifsud, Ciocca & Wieber, ICRA 2021)
---------------------------------------------------------
Each standing passenger is a linear inverted pendulum in the bus frame: centre of mass (CoM) at
height ``h`` above feet of half-length ``s``; ``x`` (m) is the CoM position relative to the centre
of the feet, positive forward. The bus acceleration ``a(t)`` (m/s², negative = braking) acts on the
CoM as the inertial acceleration ``-a``; the contact force points from the centre of pressure (CoP)
``p`` to the CoM; a handle adds a horizontal acceleration ``f``; ``ω = sqrt(g/h)`` (1/s)::

    ẍ = ω² (x - p) - a + f,        |p| <= s,   |f| <= H   (H = 0 without a handle)

With the capture point (extrapolated CoM) ``ξ = x + ẋ/ω`` and the *effective CoP*
``P = p - f/ω²`` (foot plus handle, ``|P| <= S = s + H/ω²``) this is::

    ξ̇ = ω (ξ - z),      z = P + a/ω²

``ẋ = -ω (x - ξ)`` is stable, so balance is decided by ``ξ`` alone: for a given ``a`` the passenger
can stop (capture) their motion with ankles/handle iff ``ξ ∈ [a/ω² - S, a/ω² + S]``. At rest
upright (``ξ = x = 0``) this is the paper's ``|a| <= s·g/h ≈ 1.2 m/s²``. The *balance margin* of a
passenger is this condition normalised by the support half-width::

    margin = 1 - |ξ - a/ω²| / S      (1 = capture point centred, 0 = at the edge, < 0 = lost)

Balance control (what the person does). A capture-point controller with gain ``κω`` (κ
dimensionless, ``feedback_gain``) pulls ``ξ`` to the posture reference ``c``:
``P_des = ξ + κ(ξ - c) - a/ω²``; the effective CoP follows ``sat_S(P_des)`` with the neuromuscular
lag ``τ_m`` (``cop_lag``, 40-80 ms electromechanical delay and torque build-up of the ankle
muscles)::

    Ṗ = (sat_S(P_des) - P) / τ_m

The inertial load itself is passive (it shifts ``z`` instantly), so a jump of ``a`` (the bus
stopping after braking, an emergency brake onset) reaches the passenger as the jolt it is: ``z``
jumps by ``Δa/ω²`` while ``P`` only catches up after ``τ_m``, and ``ξ`` is thrown meanwhile.

Postural adaptation (leaning, Sec. II: "shifting the CoM with respect to feet by leaning"). The
posture reference ``c`` (the CoM equilibrium relative to the feet) leans against the acceleration
the passenger *perceived* a reaction delay ``τ_r`` ago, by at most ``L`` (``max_lean``), at a
bounded rate: a first-order lag whose time constant ``τ_c = L/r`` makes the initial lean rate from
upright to full lean ``r`` (``lean_rate``, m/s; never above ``2r``)::

    c* = clip(a(t - τ_r)/ω², -L, L),      ċ = (c* - c) / τ_c

Leaning puts the CoP back towards the middle of the foot, so after a slow enough ramp a steady
``|a| <= (s + L)·g/h + H`` is held; a fast change is not, because the lean lags (``τ_r``, ``τ_c``)
and so does the CoP (``τ_m``). A passenger at ``s = 0.12, h = 1, L = 0.08`` holds ~1.96 m/s²
without a handle after a slow ramp, ~1.18 m/s² without leaning, the order of the balance limits
reported for unsupported standing passengers (de Graaf & van Weperen, Human Factors 39(1), 1997).
Foot size scales with stature (``s`` is drawn for a CoM at ``params.com_height`` and scaled by
``h / params.com_height``), so tall passengers do not get implausibly small feet.

Recovery step and fall. When ``margin < 0`` (``ξ`` left the support) a balanced passenger starts
a recovery step (counted in ``new_steps``). During the swing (``swing_time``) the stance foot is
at its limit and ``ξ`` keeps diverging; at touch-down the feet are placed so that the capture point
is centred over the new support, which needs a step of length ``d = ξ - a/ω²``; if
``|d| > step_reach`` the passenger falls. The whole recovery lasts ``step_duration`` (about 1 s,
Sec. II: "this takes time to execute (around 1 second)"); a second loss of balance
(``margin < 0``) before it is over is a fall. A passenger who finished a recovery step is balanced
again and may need another step later. A fallen passenger stays fallen (counted once) for the rest
of the episode and is left out of the dynamics; their margin is reported as -1.

Numerics. The dynamics are integrated on a fixed grid of ``substep`` (s) aligned to the time since
``reset``. On each substep the bus acceleration enters through its exact mean over the substep
(computed from the given piecewise-linear segments), the saturation regime of ``P`` is the one at
the start of the substep, and each regime's linear ODE is discretised exactly (matrix
exponential). Env steps that do not end on the grid leave a partial substep pending, finished by
the next call, so the counts do not depend on how the same acceleration history is cut into env
steps. Speed: the substeps of an env step are propagated all at once with precomputed lifted
matrices (one batched matmul) for every passenger who stays in the free regime without an event;
the others (saturating, losing balance, stepping) are propagated from event to event: a
passenger's regime only changes where ``P_des`` crosses ``±S``, so each pass takes everyone to
their next regime change, touch-down or fall with the lifted map of their current regime (a few
passes per env step instead of one per substep; :meth:`PassengerPopulation._advance_loop` is the
plain substep loop they reproduce, kept as the reference for the tests). A population at rest in
a constant acceleration (within everyone's capacity), or with nobody left standing, is skipped in
O(1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from lexbus.bus_env.checks import Checked
from lexbus.bus_env.config import PROBABILITY, Integer, Pair, Real, Spec, field_specs, spec_field
from lexbus.bus_env.params import BusParams

__all__ = ["PassengerConfig", "PassengerPopulation", "PassengerReport"]

_BALANCED, _SWING, _RECOVER = 0, 1, 2
_INF = math.inf
_DEFAULT_PARAMS = BusParams()


def _range(lo: float, hi: float, unit: str) -> Pair:
    """A ``(low, high)`` field of :class:`PassengerConfig`: both ends in [lo, hi] ``unit``."""
    return Pair(Real(lo, hi, unit), single=False)


@dataclass(frozen=True)
class PassengerConfig(Checked):
    """Population of standing passengers; every ``*_range`` is a uniform ``(low, high)`` (SI).

    Every field carries its physically meaningful range (both ends of a ``*_range``; ``count``
    an int in [0, 1000]), checked when an instance is made
    (:class:`~lexbus.bus_env.checks.Checked`; Python numbers only), and ``swing_time`` must be
    shorter than ``step_duration_range``'s low end.

    Attributes:
        count: number of standing passengers simulated (-). 20 is a busy 12 m bus at rush hour's
            standing area, enough to sample the spread below.
        handle_share: fraction of them holding a handle (-), each independently. 0.5: many
            standing passengers do not firmly grasp a handle (paper Sec. I, [12]).
        com_height_range: CoM height h (m). CoM ≈ 0.55-0.57 × stature, statures ~1.6-1.95 m;
            the paper's nominal h ≈ 1 m (Sec. II).
        foot_half_length_range: half-length s of the CoP range under the feet (m); the paper's
            s ≈ 0.12 m (Sec. II), feet of 22-28 cm with the CoP not quite reaching toe and heel.
        reaction_delay_range: delay τ_r before a passenger starts leaning against a perceived
            change of acceleration (s); postural reactions to platform perturbations take
            ~0.1-0.25 s (automatic postural responses, e.g. Horak & Nashner 1986).
        max_lean_range: largest lean L of the CoM relative to the feet (m) held as a posture.
            Aligning with the gravito-inertial vertical at 1.2 m/s² shifts a 1 m high CoM by
            0.12 m; 0.04-0.12 m puts the slow-ramp limit without a handle, (s + L)·g/h, at
            ~1.5-2.4 m/s² (order of de Graaf & van Weperen 1997). A lean beyond the foot
            (L > s) is what makes the stop jolt after hard braking throw people backwards.
        lean_rate_range: initial lean velocity r of the CoM from upright to full lean (m/s); the
            lean time constant is τ_c = L/r (0.1-0.6 s here; with the reaction delay the lean
            is established in "around 1 second", Sec. II).
        cop_lag_range: neuromuscular lag τ_m of the CoP / handle force (s); must stay below
            1/ω for the balance loop to be stable (checked).
        handle_accel_range: horizontal acceleration H a handle adds to a holder's capacity
            (m/s²); a one-arm hold of ~100-150 N for a 75 kg person is 1.3-2 m/s².
        step_reach_range: longest recovery step (m); maximal balance-recovery step lengths are
            ~0.5-0.9 m in adults (older adults at the low end).
        swing_time: time from the start of a recovery step to foot touch-down (s); ~0.3 s for a
            rapid compensatory step (reaction ~0.1 s plus swing ~0.2 s).
        step_duration_range: duration of the whole recovery (s), about 1 s (paper Sec. II); a
            second loss of balance within it is a fall. Must exceed ``swing_time``.
        feedback_gain: capture-point feedback gain κ (-), in units of ω (κ = 1: ξ converges
            with time constant 1/ω ≈ 0.32 s, the classic capture-point controller).
        substep: integration step (s) of the fixed internal grid, aligned to the time since
            reset; results do not depend on the env's control period. 0.01 s resolves τ_m.
        quiescence_tol: distance (m) below which a population in a constant acceleration is
            considered at equilibrium and frozen there (the O(1) fast path); 1e-6 m is
            physically nothing against supports of ~0.1 m.
    """

    count: int = spec_field(20, Integer(0, 1000))
    handle_share: float = spec_field(0.5, PROBABILITY)
    com_height_range: tuple[float, float] = spec_field((0.90, 1.10), _range(0.1, 3.0, "m"))
    foot_half_length_range: tuple[float, float] = spec_field((0.11, 0.13), _range(0.01, 0.5, "m"))
    reaction_delay_range: tuple[float, float] = spec_field((0.10, 0.20), _range(0.0, 2.0, "s"))
    max_lean_range: tuple[float, float] = spec_field((0.04, 0.12), _range(0.0, 1.0, "m"))
    lean_rate_range: tuple[float, float] = spec_field((0.20, 0.40), _range(1e-3, 10.0, "m/s"))
    cop_lag_range: tuple[float, float] = spec_field((0.03, 0.06), _range(1e-3, 1.0, "s"))
    handle_accel_range: tuple[float, float] = spec_field((1.0, 2.0), _range(0.0, 20.0, "m/s^2"))
    step_reach_range: tuple[float, float] = spec_field((0.5, 0.8), _range(0.01, 3.0, "m"))
    swing_time: float = spec_field(0.3, Real(0.01, 5.0, "s"))
    step_duration_range: tuple[float, float] = spec_field((0.8, 1.2), _range(0.01, 10.0, "s"))
    feedback_gain: float = spec_field(2.0, Real(0.01, 100.0))
    substep: float = spec_field(0.01, Real(1e-4, 0.1, "s"))
    quiescence_tol: float = spec_field(1e-6, Real(1e-12, 0.01, "m"))
    numpy_numbers = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.swing_time >= self.step_duration_range[0]:
            raise ValueError(
                f"PassengerConfig.swing_time ({self.swing_time}) must be shorter than "
                f"step_duration_range's low end ({self.step_duration_range[0]})")

    @classmethod
    def nominal(cls, params: BusParams = _DEFAULT_PARAMS, count: int = 1,
                handle_accel: float | None = None, **changes: object) -> PassengerConfig:
        """Identical passengers at the paper's s and h (Sec. II), other ranges at their midpoints.

        ``handle_accel=None`` means nobody holds a handle; a number gives everyone a handle of
        that capacity (m/s²). ``changes`` override further fields (ranges as pairs).
        """
        base = cls()

        def mid(r: tuple[float, float]) -> tuple[float, float]:
            m = 0.5 * (r[0] + r[1])
            return (m, m)

        kw: dict[str, object] = {
            f.name: mid(getattr(base, f.name)) for f in fields(base) if f.name.endswith("_range")
        }
        kw["com_height_range"] = (params.com_height, params.com_height)
        kw["foot_half_length_range"] = (params.foot_half_length, params.foot_half_length)
        if handle_accel is None:
            kw["handle_share"] = 0.0
        else:
            kw["handle_share"] = 1.0
            kw["handle_accel_range"] = (handle_accel, handle_accel)
        kw["count"] = count
        kw.update(changes)
        return cls(**kw)  # type: ignore[arg-type]


_DEFAULT_CONFIG = PassengerConfig()

#: The :class:`PassengerConfig` fields' ranges (both ends of a ``*_range``).
PASSENGER_RANGES: dict[str, Spec] = field_specs(PassengerConfig)


class PassengerReport(NamedTuple):
    """What happened to the standing passengers during one env step.

    Attributes:
        new_steps: recovery steps started during this env step.
        new_falls: passengers who fell during this env step.
        min_margin: smallest normalised balance margin ``1 - |ξ - a/ω²|/S`` over the standing
            passengers and the substeps completed in this step (-); 1 = capture point centred
            over the support, > 0 = balanced by ankles/handle alone, < 0 = balance lost (stepping).
            Fallen passengers count as -1; clipped to [-1, 1].
    """

    new_steps: int
    new_falls: int
    min_margin: float


def _expm_batch(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a stack of small matrices (scaling and squaring, Taylor order 16)."""
    norm = float(np.max(np.abs(m).sum(axis=-1))) if m.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    x = m / (2.0**s)
    eye = np.broadcast_to(np.eye(m.shape[-1]), m.shape)
    result = eye + x
    term = x
    for k in range(2, 17):
        term = term @ x / k
        result = result + term
    for _ in range(s):
        result = result @ result
    return result


class PassengerPopulation:
    """A population of standing passengers, vectorised over passengers (see module docstring).

    Args:
        config: the population's ranges and numerics.
        params: the bus constants; only ``gravity`` is used (s and h come from ``config``).

    Call :meth:`reset` with the env's generator, then :meth:`step` once per env step.
    """

    def __init__(self, config: PassengerConfig = _DEFAULT_CONFIG,
                 params: BusParams = _DEFAULT_PARAMS) -> None:
        if not isinstance(config, PassengerConfig):
            raise ValueError(f"config must be a PassengerConfig, got {type(config).__name__}")
        if not isinstance(params, BusParams):
            raise ValueError(f"params must be a BusParams, got {type(params).__name__}")
        omega_max = math.sqrt(params.gravity / config.com_height_range[0])
        if config.cop_lag_range[1] * omega_max >= 1.0:
            raise ValueError(
                f"PassengerConfig.cop_lag_range: a lag of {config.cop_lag_range[1]} s is not "
                f"below 1/omega = {1 / omega_max:.3f} s, the balance loop would be unstable")
        self.config = config
        self.params = params
        self._h = config.substep
        self._reset_state(np.random.default_rng(0))

    # ------------------------------------------------------------------ construction
    @classmethod
    def nominal(cls, params: BusParams = _DEFAULT_PARAMS, handle_accel: float | None = None,
                **changes: object) -> PassengerPopulation:
        """One nominal passenger (s, h of ``params``, no handle unless ``handle_accel``), reset."""
        pop = cls(PassengerConfig.nominal(params, handle_accel=handle_accel, **changes), params)
        pop.reset(np.random.default_rng(0))
        return pop

    def reset(self, rng: np.random.Generator) -> None:
        """Sample a new population from ``rng``; everyone balanced upright at rest with a = 0."""
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        self._reset_state(rng)

    def _reset_state(self, rng: np.random.Generator) -> None:
        cfg, h = self.config, self._h
        n = cfg.count

        def draw(r: tuple[float, float]) -> np.ndarray:
            return rng.uniform(r[0], r[1], size=n)

        com = draw(cfg.com_height_range)
        # foot length scales with stature: the range is for a CoM at params.com_height
        foot = draw(cfg.foot_half_length_range) * (com / self.params.com_height)
        delay = draw(cfg.reaction_delay_range)
        lean = draw(cfg.max_lean_range)
        rate = draw(cfg.lean_rate_range)
        lag = draw(cfg.cop_lag_range)
        handle = draw(cfg.handle_accel_range)
        reach = draw(cfg.step_reach_range)
        duration = draw(cfg.step_duration_range)
        holds = rng.random(n) < cfg.handle_share

        g = self.params.gravity
        omega = np.sqrt(g / com)
        self.com_height = com
        self.foot_half_length = foot
        self.holds_handle = holds
        self.handle_accel = np.where(holds, handle, 0.0)
        self.reaction_delay = delay
        self.max_lean = lean
        self.lean_rate = rate
        self.cop_lag = lag
        self.step_reach = reach
        self.step_duration = duration

        # per-passenger derived constants (active passengers only; compressed on falls)
        self._omega = omega
        self._inv_w2 = 1.0 / omega**2
        self._S = foot + self.handle_accel * self._inv_w2
        self._invS = 1.0 / self._S
        self._L = lean
        self._negL = -lean
        self._derived_columns()
        self._reach = reach
        self._ndelay = np.rint(delay / h).astype(np.int64)
        self._nswing = max(1, int(round(cfg.swing_time / h)))
        self._nstep = np.maximum(self._nswing + 1, np.rint(duration / h).astype(np.int64))
        self._kappa = cfg.feedback_gain
        self._ids = np.arange(n)
        self._build_matrices(lag, np.where(lean > 0, lean / rate, 1.0))

        # state
        self._y = np.zeros((n, 3))  # columns: xi (m), P (m), c (m)
        self._mode = np.zeros(n, dtype=np.int8)
        self._timer = np.zeros(n, dtype=np.int64)
        self._fallen = np.zeros(n, dtype=bool)  # over the whole population (by original id)
        self._any_fallen = False
        self._margin_all = np.ones(n)
        self._stepping = 0
        # acceleration history of substep means; entries before reset are 0 (bus at rest)
        self._hlen = int(self._ndelay.max(initial=0)) + 1
        self._hist = np.zeros(4096 + self._hlen)
        self._hpos = self._hlen  # index where the next substep's mean goes
        self._phase = 0.0  # time into the current substep (s)
        self._pending = 0.0  # integral of a over the current partial substep (m/s)
        self._quiet: float | None = 0.0  # constant accel at which everyone is at equilibrium
        self._quiet_margin = 1.0
        self._lifted: dict[int, np.ndarray] = {}
        self._rlifted: dict[int, np.ndarray] = {}
        self._mids: dict[int, np.ndarray] = {}
        self._eq_cache: tuple[float, np.ndarray] | None = None
        self.total_steps = 0
        self.total_falls = 0
        self.time = 0.0

    def _derived_columns(self) -> None:
        """Column views of per-passenger constants used in (n, m) arrays."""
        self._Lc = self._L[:, None]
        self._negLc = -self._Lc
        self._inv_w2c = self._inv_w2[:, None]
        self._didx: dict[int, np.ndarray] = {}
        self._pconst: np.ndarray | None = None  # built by _advance_events

    def _build_matrices(self, lag: np.ndarray, tau_c: np.ndarray) -> None:
        """Exact discretisation over one substep of the three regimes (P free, P at +S, at -S)."""
        n, h, k = lag.size, self._h, self._kappa
        w, iw2, S = self._omega, self._inv_w2, self._S
        big = np.zeros((n, 3, 6, 6))
        for r in range(3):
            A = big[:, r]
            A[:, 0, 0] = w
            A[:, 0, 1] = -w
            A[:, 0, 3] = -1.0 / w  # input a
            A[:, 1, 1] = -1.0 / lag
            if r == 0:
                A[:, 1, 0] = (1.0 + k) / lag
                A[:, 1, 2] = -k / lag
                A[:, 1, 3] = -iw2 / lag
            else:
                A[:, 1, 5] = (S if r == 1 else -S) / lag  # constant input 1
            A[:, 2, 2] = -1.0 / tau_c
            A[:, 2, 4] = 1.0 / tau_c  # input c*
        e = _expm_batch(big * h)
        self._Phi = np.ascontiguousarray(e[:, :, :3, :3])  # (n, 3, 3, 3)
        self._Gam = np.ascontiguousarray(e[:, :, :3, 3:])  # (n, 3, 3, 3): inputs a, c*, 1

    # ------------------------------------------------------------------ properties
    @property
    def count(self) -> int:
        """Number of passengers in the population (standing or fallen)."""
        return int(self._fallen.size)

    @property
    def fallen(self) -> np.ndarray:
        """Boolean array: who has fallen since reset."""
        return self._fallen.copy()

    @property
    def margins(self) -> np.ndarray:
        """Normalised balance margins of all passengers at the last grid point (-1 if fallen)."""
        return self._margin_all.copy()

    @property
    def stepping(self) -> np.ndarray:
        """Boolean array: who is in the middle of a recovery step."""
        out = np.zeros(self.count, dtype=bool)
        out[self._ids] = self._mode != _BALANCED
        return out

    # ------------------------------------------------------------------ stepping
    def step(self, segments: Sequence[tuple[float, float, float]]) -> PassengerReport:
        """Advance over one env step.

        The bus acceleration over the step is given as consecutive segments
        ``(duration_s, accel_start_m_s2, jerk_m_s3)``: on a segment ``a(t) = accel_start +
        jerk*t``. A jump (e.g. the acceleration dropping to 0 when the bus stops) is a new
        segment whose ``accel_start`` differs from the previous segment's end value; it reaches
        the passengers as the jolt it is.
        """
        h = self._h
        eps = 1e-9 * h
        quiet = self._quiet
        total = 0.0
        for seg in segments:
            dur, a0, jerk = seg
            # chained comparisons are False for NaN
            if not (0.0 <= dur < _INF and -_INF < a0 < _INF and -_INF < jerk < _INF):
                raise ValueError(f"segments: bad segment {seg!r} (need finite, duration >= 0)")
            if quiet is not None and (jerk != 0.0 or a0 != quiet):
                quiet = None
            total += dur
        self.time += total
        if not self._ids.size:  # O(1): nobody left standing (or nobody at all)
            return PassengerReport(0, 0, -1.0 if self._fallen.size else 1.0)
        if quiet is None:
            self._quiet = None
        else:  # O(1): everyone at rest in this constant acceleration
            ph = self._phase + total
            nsub = math.floor(ph / h + 1e-9)
            self._phase = max(0.0, ph - nsub * h)
            if self._phase < eps:
                self._phase = 0.0
            self._pending = quiet * self._phase
            return PassengerReport(0, 0, self._quiet_margin)

        if len(segments) == 1 and self._phase == 0.0:
            dur, a0, jerk = segments[0]
            ksub = round(dur / h)
            if ksub >= 1 and abs(dur - ksub * h) <= eps:
                if jerk == 0.0:
                    return self._advance(np.full(ksub, a0), True)
                mids = self._mids.get(ksub)
                if mids is None:
                    mids = self._mids[ksub] = (np.arange(ksub) + 0.5) * h
                return self._advance(a0 + jerk * mids, False)
        means: list[float] = []
        phase, pend = self._phase, self._pending
        for dur, a0, jerk in segments:
            t = 0.0
            while dur - t > eps:
                take = min(h - phase, dur - t)
                t1 = t + take
                pend += a0 * take + 0.5 * jerk * (t1 * t1 - t * t)
                phase += take
                t = t1
                if phase >= h - eps:
                    means.append(pend / h)
                    pend = 0.0
                    phase = 0.0
        self._phase, self._pending = phase, pend
        if not means:
            return PassengerReport(0, 0, float(self._margin_all.min(initial=1.0)))
        return self._advance(np.asarray(means))

    def _push_history(self, abar: np.ndarray) -> int:
        """Append substep means to the history; return the index of the first one."""
        m = abar.size
        if self._hpos + m > self._hist.size:
            keep = self._hlen
            self._hist[:keep] = self._hist[self._hpos - keep:self._hpos]
            self._hpos = keep
            if keep + m > self._hist.size:
                self._hist = np.concatenate([self._hist[:keep], np.zeros(m)])
        start = self._hpos
        self._hist[start:start + m] = abar
        self._hpos += m
        return start

    def _lifted_matrices(self, m: int) -> np.ndarray:
        """Linear map of ``[y0, a_0..a_{m-1}, c*_0..c*_{m-1}]`` over m free-regime substeps.

        Output rows (per passenger): the capture-point offsets ``(ξ - a/ω²)/S`` after each
        substep (m rows), the desired effective CoPs ``P_des/S`` at the start of each substep
        (m rows) and the final state (3 rows). Both first blocks must stay within [-1, 1].
        """
        cached = self._lifted.get(m)
        if cached is not None:
            return cached
        phi = self._Phi[:, 0]
        gam = self._Gam[:, 0]
        n = phi.shape[0]
        cols = 3 + 2 * m
        out = np.zeros((n, 2 * m + 3, cols))
        r = np.zeros((n, 3, cols))
        r[:, :, :3] = np.eye(3)
        iw2 = self._inv_w2
        invs = self._invS[:, None]
        k = self._kappa
        for j in range(m):
            out[:, m + j] = ((1.0 + k) * r[:, 0] - k * r[:, 2]) * invs
            out[:, m + j, 3 + j] -= iw2 * self._invS
            r = phi @ r
            r[:, :, 3 + j] += gam[:, :, 0]
            r[:, :, 3 + m + j] += gam[:, :, 1]
            out[:, j] = r[:, 0] * invs
            out[:, j, 3 + j] -= iw2 * self._invS
        out[:, 2 * m:] = r
        self._lifted[m] = out
        return out

    def _regime_matrices(self, w: int) -> np.ndarray:
        """Lifted maps of ``[y0, a_0..a_{w-1}, c*_0..c*_{w-1}, 1]`` over w substeps per regime.

        Shape ``(3 n, 5 w, 2 w + 4)``, row block ``3 i + r`` for passenger i held in regime r
        (0 free, 1 P at +S, 2 P at -S). Output rows: the capture-point offsets
        ``(ξ - a/ω²)/S`` after each substep (w rows), ``P_des/S`` at the start of each substep
        (w rows) and the states after each substep (3 w rows). Inputs past the end of a
        window are padded with zeros: the map is causal, so the rows that matter do not see them.
        """
        cached = self._rlifted.get(w)
        if cached is not None:
            return cached
        phi = self._Phi  # (n, 3, 3, 3)
        gam = self._Gam
        n = phi.shape[0]
        cols = 2 * w + 4
        out = np.zeros((n, 3, 5 * w, cols))
        r = np.zeros((n, 3, 3, cols))
        r[:, :, :, :3] = np.eye(3)
        invs = self._invS[:, None, None]
        shift = (self._inv_w2 * self._invS)[:, None]
        k = self._kappa
        for j in range(w):
            out[:, :, w + j] = ((1.0 + k) * r[:, :, 0] - k * r[:, :, 2]) * invs
            out[:, :, w + j, 3 + j] -= shift
            r = phi @ r
            r[:, :, :, 3 + j] += gam[:, :, :, 0]
            r[:, :, :, 3 + w + j] += gam[:, :, :, 1]
            r[:, :, :, cols - 1] += gam[:, :, :, 2]
            out[:, :, j] = r[:, :, 0] * invs
            out[:, :, j, 3 + j] -= shift
            out[:, :, 2 * w + 3 * j:2 * w + 3 * j + 3] = r
        out = out.reshape(3 * n, 5 * w, cols)
        self._rlifted[w] = out
        return out

    def _advance(self, abar: np.ndarray, constant: bool | None = None) -> PassengerReport:
        """Integrate over the completed substeps whose mean accelerations are ``abar``.

        ``constant`` tells whether all of ``abar`` is the same value (None: find out).
        """
        start = self._push_history(abar)
        m = abar.size
        n = self._ids.size
        if n == 0:
            return PassengerReport(0, 0, -1.0 if self._fallen.size else 1.0)
        # inputs of the lifted maps: state, substep means and the delayed lean targets c*(k)
        # of each passenger and substep, (n, 3 + 2 m), filled in place
        cached = self._didx.get(m)
        if cached is None:
            rel = np.arange(m)[None, :] - self._ndelay[:, None] + (self._hlen - 1)
            cached = self._didx[m] = (rel, np.empty((n, 3 + 2 * m)))
        rel, vec = cached
        vec[:, :3] = self._y
        vec[:, 3:3 + m] = abar
        cstar = vec[:, 3 + m:]
        np.take(self._hist[start - (self._hlen - 1):], rel, out=cstar)
        cstar *= self._inv_w2c
        np.clip(cstar, self._negLc, self._Lc, out=cstar)
        if m <= 64:
            report = self._advance_batch(vec, m)
        else:
            report = self._advance_events(abar, cstar, np.arange(n), 1.0)
        if constant is None:
            last = abar[-1]
            constant = bool(abar[0] == last and (m == 1 or np.all(abar == last)))
        if constant:
            self._check_quiet(float(abar[-1]))
        return report

    def _advance_batch(self, vec: np.ndarray, m: int) -> PassengerReport:
        """All m substeps at once in the free regime for whoever stays free and balanced.

        ``vec`` holds the inputs ``[y0, a_0..a_{m-1}, c*_0..c*_{m-1}]`` of each passenger.
        Passengers who saturate, lose balance or are in a recovery step are left to
        :meth:`_advance_events`.
        """
        big = self._lifted_matrices(m)
        out = (big @ vec[:, :, None])[:, :, 0]
        q = np.abs(out[:, :2 * m])
        if self._stepping == 0 and q.max() <= 1.0:
            emax = float(q[:, :m].max())
            self._y = out[:, 2 * m:]
            if self._any_fallen:
                self._margin_all[self._ids] = 1.0 - q[:, m - 1]
                return PassengerReport(0, 0, -1.0)
            np.subtract(1.0, q[:, m - 1], out=self._margin_all)
            return PassengerReport(0, 0, 1.0 - emax)
        # per passenger: free throughout (P_des within the support) and no event on the way
        qo = q[:, :m].max(axis=1)
        free = q[:, m:].max(axis=1) <= 1.0
        good = free & (qo <= 1.0)
        stepping = None
        if self._stepping:
            mode = self._mode
            stepping = mode != _BALANCED
            timer = self._timer + m
            # swinging: the margin does not matter, but touch-down must not fall in this step
            swing = mode == _SWING
            good[swing] = free[swing] & (timer[swing] < self._nswing)
            stepping &= good
        bad = ~good
        mmin = 1.0
        if not bad.all():
            self._y[good] = out[good, 2 * m:]
            self._margin_all[self._ids[good]] = 1.0 - q[good, m - 1]
            mmin = 1.0 - float(qo[good].max())
            if stepping is not None:
                # a recovery ending in this step ends with the margin >= 0: balanced again
                self._timer[stepping] = timer[stepping]
                mode[stepping & (timer >= self._nstep) & (mode == _RECOVER)] = _BALANCED
                if not bad.any():
                    self._stepping = int(np.count_nonzero(mode != _BALANCED))
                    if self._any_fallen:
                        mmin = -1.0
                    return PassengerReport(0, 0, max(-1.0, mmin))
        return self._advance_events(vec[0, 3:3 + m], vec[:, 3 + m:], np.flatnonzero(bad), mmin)

    def _advance_events(self, abar: np.ndarray, cstar: np.ndarray, sel: np.ndarray,
                        mmin: float) -> PassengerReport:
        """Exact event-to-event propagation of the (active) passengers ``sel``.

        A passenger's saturation regime only changes at substep boundaries where ``P_des``
        crosses ``±S``, and the state is only reset at a touch-down (or left behind at a fall),
        so each passenger is propagated with the lifted map of its current regime
        (:meth:`_regime_matrices`) up to its next regime change, touch-down or fall, all of them
        in one matrix product; the start and end of a recovery step are read off the margins on
        the way. This repeats until everyone has reached the end of the step. The result is
        that of the substep-by-substep loop (:meth:`_advance_loop`), up to round-off.
        """
        m = abar.size
        w = min(m, 25)
        big = self._regime_matrices(w)
        kappa1, kappa = 1.0 + self._kappa, self._kappa
        nswing = self._nswing
        na = sel.size
        pconst = self._pconst
        if pconst is None:
            pconst = self._pconst = np.stack(
                [self._S, self._inv_w2, self._reach, self._nstep, 3 * np.arange(self._S.size)],
                axis=1)
        y = self._y[sel].tolist()
        mode = self._mode[sel].tolist()
        timer = self._timer[sel].tolist()
        S, iw2, reach, nstep, rows3 = pconst[sel].T.tolist()
        nstep = [int(v) for v in nstep]
        rows3 = [int(v) for v in rows3]
        pad = [0.0] * w
        apad = abar.tolist() + pad
        cpad = [c + pad for c in cstar[sel].tolist()]
        k0 = [0] * na
        last = [1.0] * na
        fall = []
        new_steps = 0
        qmax = 1.0 - mmin
        act = list(range(na))
        one = [1.0]
        while act:
            rows = []
            vecs = []
            regs = []
            for i in act:
                yi = y[i]
                k = k0[i]
                pdes = kappa1 * yi[0] - kappa * yi[2] - apad[k] * iw2[i]
                r = 1 if pdes > S[i] else (2 if pdes < -S[i] else 0)
                regs.append(r)
                rows.append(rows3[i] + r)
                vecs.append(yi + apad[k:k + w] + cpad[i][k:k + w] + one)
            out = (big[rows] @ np.array(vecs)[:, :, None])[:, :, 0].tolist()
            still = []
            for i, r, o in zip(act, regs, out, strict=True):
                k = k0[i]
                rem = min(m - k, w)
                md = mode[i]
                toff = timer[i] + 1  # timer after relative substep j is j + toff
                tev = nswing - toff if md == _SWING else (nstep[i] - toff if md == _RECOVER
                                                          else w)
                e = rem - 1
                event = 0  # 1 touch-down, 2 fall
                for j in range(rem):
                    qj = o[j]
                    if qj < 0.0:
                        qj = -qj
                    if md == _SWING:
                        if j == tev:
                            e, event = j, 1
                            break
                    elif qj > 1.0:
                        if md == _RECOVER:
                            if qj > qmax:
                                qmax = qj
                            e, event = j, 2
                            break
                        new_steps += 1  # balance lost: a recovery step starts
                        md, toff = _SWING, -j
                        tev = nswing + j
                    elif j == tev:  # md == _RECOVER, the recovery is over
                        md = _BALANCED
                    if qj > qmax:
                        qmax = qj
                    if j + 1 < rem:
                        p = o[w + j + 1]
                        if r == 0:
                            if p > 1.0 or p < -1.0:
                                e = j
                                break
                        elif not (p > 1.0 if r == 1 else p < -1.0):
                            e = j
                            break
                base = 2 * w + 3 * e
                yn = o[base:base + 3]
                qe = o[e]
                if event == 1:  # touch-down: feet placed under the capture point
                    off = apad[k + e] * iw2[i]
                    if abs(yn[0] - off) > reach[i]:
                        fall.append(i)
                    yn[0] = off
                    yn[1] = 0.0
                    qe = 0.0
                    md = _RECOVER
                elif event == 2:
                    fall.append(i)
                y[i] = yn
                mode[i] = md
                if md != _BALANCED:
                    timer[i] = e + toff
                last[i] = 1.0 - abs(qe)
                k0[i] = k = k + e + 1
                if k < m and not (fall and fall[-1] == i):
                    still.append(i)
            act = still
        self._y[sel] = y
        self._mode[sel] = mode
        self._timer[sel] = timer
        self._margin_all[self._ids[sel]] = last
        new_falls = len(fall)
        if new_falls:
            keep = np.ones(self._ids.size, dtype=bool)
            keep[sel[fall]] = False
            self._drop(keep)
            self._margin_all[self._fallen] = -1.0
        self._stepping = int(np.count_nonzero(self._mode != _BALANCED))
        mmin = -1.0 if self._any_fallen else 1.0 - qmax
        self.total_steps += new_steps
        self.total_falls += new_falls
        return PassengerReport(new_steps, new_falls, max(-1.0, min(1.0, mmin)))

    def _advance_loop(self, abar: np.ndarray, cstar: np.ndarray) -> PassengerReport:
        """Sequential substeps with saturation and recovery-step / fall events.

        The reference implementation of what :meth:`_advance_batch` and :meth:`_advance_events`
        compute (not used by :meth:`step`; the tests compare against it).
        """
        new_steps = new_falls = 0
        mmin = 1.0
        kappa = self._kappa
        for k in range(abar.size):
            a = abar[k]
            n = self._ids.size
            if n == 0:
                break
            y = self._y
            off = a * self._inv_w2
            pdes = y[:, 0] + kappa * (y[:, 0] - y[:, 2]) - off
            regime = np.where(pdes > self._S, 1, np.where(pdes < -self._S, 2, 0))
            rows = np.arange(n)
            phi = self._Phi[rows, regime]
            gam = self._Gam[rows, regime]
            u = np.empty((n, 3))
            u[:, 0] = a
            u[:, 1] = cstar[:, k]
            u[:, 2] = 1.0
            y = (phi @ y[:, :, None])[:, :, 0] + (gam @ u[:, :, None])[:, :, 0]
            margin = 1.0 - np.abs(y[:, 0] - off) * self._invS
            mode, timer = self._mode, self._timer
            fall = np.zeros(n, dtype=bool)
            if self._stepping:
                stepping = mode != _BALANCED
                timer[stepping] += 1
                touch = (mode == _SWING) & (timer >= self._nswing)
                if touch.any():
                    d = y[touch, 0] - off[touch]
                    too_far = np.abs(d) > self._reach[touch]
                    fall[np.flatnonzero(touch)[too_far]] = True
                    y[touch, 0] = off[touch]
                    y[touch, 1] = 0.0
                    margin[touch] = 1.0
                    mode[touch] = _RECOVER
                rec = mode == _RECOVER
                fall |= rec & ~touch & (margin < 0.0)
                done = rec & ~fall & (timer >= self._nstep)
                mode[done] = _BALANCED
            start_step = (mode == _BALANCED) & (margin < 0.0)
            if start_step.any():
                mode[start_step] = _SWING
                timer[start_step] = 0
                new_steps += int(start_step.sum())
            self._y = y
            self._margin_all[self._ids] = margin
            if fall.any():
                new_falls += int(fall.sum())
                self._drop(~fall)
                cstar = cstar[~fall]
                self._margin_all[self._fallen] = -1.0
            self._stepping = int(np.count_nonzero(self._mode != _BALANCED))
            mmin = min(mmin, float(margin.min()))
        if self._any_fallen:
            mmin = -1.0
        self.total_steps += new_steps
        self.total_falls += new_falls
        return PassengerReport(new_steps, new_falls, max(-1.0, min(1.0, mmin)))

    def _drop(self, keep: np.ndarray) -> None:
        """Remove fallen passengers from the active arrays."""
        self._fallen[self._ids[~keep]] = True
        self._any_fallen = bool(self._fallen.any())
        for name in ("_ids", "_omega", "_inv_w2", "_S", "_invS", "_L", "_negL", "_reach", "_ndelay",
                     "_nstep", "_Phi", "_Gam", "_y", "_mode", "_timer"):
            setattr(self, name, getattr(self, name)[keep])
        self._lifted = {k: v[keep] for k, v in self._lifted.items()}
        self._rlifted = {k: v.reshape(-1, 3, *v.shape[1:])[keep].reshape(-1, *v.shape[1:])
                         for k, v in self._rlifted.items()}
        self._derived_columns()
        self._eq_cache = None

    def _check_quiet(self, a: float) -> None:
        """Freeze the population if everyone is at rest in the constant acceleration ``a``."""
        if self._stepping:
            return
        cache = self._eq_cache
        if cache is None or cache[0] != a:
            off = a * self._inv_w2
            c_eq = np.clip(off, self._negL, self._L)
            p_eq = c_eq - off
            y_eq = np.stack([c_eq, p_eq, c_eq], axis=1)
            if np.any(np.abs(p_eq) > self._S):
                y_eq[:] = np.inf  # not holdable: never at rest
            self._eq_cache = cache = (a, y_eq)
        y_eq = cache[1]
        if np.abs(self._y - y_eq).max(initial=0.0) > self.config.quiescence_tol:
            return
        hist = self._hist[self._hpos - self._hlen:self._hpos]
        if np.any(np.abs(hist - a) > 1e-12 * max(1.0, abs(a))):
            return
        self._y = y_eq.copy()
        hist[:] = a
        margin = 1.0 - np.abs(y_eq[:, 0] - a * self._inv_w2) * self._invS
        self._margin_all[self._ids] = margin
        self._quiet = a
        self._quiet_margin = -1.0 if self._any_fallen else float(margin.min(initial=1.0))
