"""The lexicographic MPC as a safety shield around any policy (docs/design.md "Shield", issue 4).

:class:`MPCShield` is a :class:`gymnasium.Wrapper` of ``BusDecel-v0``. Any policy (an RL agent, a
baseline, a uniformly random policy) drives; at every control period the shield asks one
question: *after this action for one control period dt, does a continuation still exist that
(1) avoids the collision and (2) respects the passenger-safety limit a_max?* It answers it with
the lexicographic machinery of :mod:`lexbus.controllers.lexqp`, on the acceleration parameterisation
(15)/(16) of :mod:`lexbus.controllers.motion`:

=========== ===================================================================================
hard        0 <= v <= v_max at every boundary and mid-interval (5); the physical limits of the bus
            (|jerk| <= max_jerk on every interval, -max_brake <= a <= max_traction); terminal stop
            v_K = a_K = 0 (6); |a| <= a_max (Sec. IV) unless ``safety`` is "last_resort" / "off"
level 1     collision: x_k <= x_obs,k + w_k, minimise sum w^2 (as in (10))
level 2     passenger safety |a_k| <= a_max + s_k (only with ``safety="last_resort"``, as in (8))
level 3     comfort |a_k| <= a_c + s_k (only with ``comfort=True``, as in (4)/(8))
level 4     the policy's own action: a_1 = a_0 + jerk_policy * dt (an equality task)
=========== ===================================================================================

The first interval is exactly one control period; after it the grid is aligned to absolute time
(intervals ``[dt, tau - dt (if > 0), T, ..., T]``, N full intervals), so the continuation found at
the previous step, shifted by dt, stays representable: recursive feasibility of the terminal
constraint (Sec. II). The executed jerk in mode ``"project"`` is the solution's (a_1 - a_0)/dt,
the closest action in jerk that keeps a safe continuation (a minimally invasive safety filter);
in mode ``"override"`` it is the policy's action if that is safe and a reference
``LexMPC("strict")``'s action otherwise (classic shielding; a policy action that is within the
shield's own margins of a safe one, ``accel_margin + tolerance`` in a_1, is projected instead:
an MPC braking at exactly a_max is not swapped for another controller's action over the
margin a_max is enforced with), the reference's action itself
passed through the same check: where it has no safe continuation, the closest action to it that
has one is executed (the reference's plan from a state just before a bound can creep on into the
obstacle: LexMPC's stop creep, seen with the residual agent 8 cm before an obstacle).

Speed. The question is a tiny LP/QP, but a cold LexQP solve costs milliseconds. Most of the time
the answer is "yes" and a *certificate* suffices: the previous continuation at the same absolute
grid times, with a_1 replaced by the policy's and a few cheap repairs of the terminal speed
(v_K = 0), is checked against every hard row and every inequality level with one matrix
product. If some candidate satisfies all of them, it is feasible with zero violation on every
inequality level and a_1 equal to the policy's, so it *is* a lexicographic optimum (every level at
its minimum 0) and the LexQP would return the same a_1: no intervention, no solve. Otherwise the
cached LexQP of that grid structure is solved, warm-started with the previous continuation
(feasible and collision-free by recursive feasibility, so its levels are skipped and only the
policy level needs a QP), or from scratch when no continuation exists yet.

Obstacles come from the observation fields by name: a static object or person at
``obstacle_distance``, the next stop line (red light, bus stop, terminal) at ``stop_distance``
(``stop_lines=True``), and a lead vehicle bounded by its rear position under a worst-case braking
assumption (:func:`lexbus.controllers.mpc.lead_vehicle_bound`, braking at ``lead_brake_decel`` from
now on). The ego state (time, speed, acceleration) is read from the env's ``info`` (float64) rather
than from the float32 observation, so the previous continuation stays feasible to round-off.
The model assumes the ideal actuator (no delay or offset, Sec. VI).

``info`` gains ``shield_active`` (the executed action differs from the policy's),
``policy_action``, ``executed_action`` (store this one in an off-policy replay buffer),
``shield_correction`` (executed - policy, normalised action units), ``shield_solve``
(``"certificate"`` or ``"lexqp"``), ``shield_collision_violation`` (sum w^2 of the best
continuation, m^2; > 0 means a collision is unavoidable within the enforced limits),
``shield_status`` and ``shield_time`` (s spent deciding). ``intervention_penalty`` is
subtracted from the reward when the shield acts.

A random policy with and without the shield is benchmarked by
:func:`lexbus.evaluation.shield_eval.random_policy_benchmark`
(``python -m lexbus.evaluation.shield_eval shield``).

Composition with wrappers: it protects or it refuses, it never runs unprotected
(``tests/test_shield_composition.py`` checks every case below).

* **The true world.** The shield judges the state the base env (``env.unwrapped``) is in, never
  what a wrapper made of the observation: after every reset and step it reads the base env's
  own observation and its float64 time, speed and acceleration (:func:`read_true_state`:
  ``env.unwrapped.true_state()`` when the env has it, else the base env's observation function
  ``_observe()``, its step count x ``dt`` and its ``dynamics``, which equal ``info["time"]``,
  ``info["speed"]`` and ``info["accel"]`` exactly). Only when every wrapper in between is one
  known to hand the base env's observation and info through untouched (``gym.make``'s
  ``OrderEnforcing`` and ``PassiveEnvChecker``, ``TimeLimit``, ``RecordEpisodeStatistics``,
  SB3's ``Monitor``) does it take the returned ones, which are then the same objects, and save
  the second read. So observation wrappers inside the shield (``NormalizeObservation``,
  ``FlattenObservation``, ``FrameStackObservation``, ``BusFeatures``, any
  ``gym.ObservationWrapper``) only change what the shield *returns* to the policy.
* **The true action units.** The shield decides in the base env's units (normalised jerk, x
  ``max_jerk``) and sees through the action transforms between itself and the base env
  (:class:`ActionChain`): ``RescaleAction`` (affine, inverted exactly; checked at construction
  against the spaces) and ``ClipAction`` (the identity on the base env's range, which must be
  representable through it: checked at construction, a ``ValueError`` naming the wrapper
  otherwise). The policy's action is mapped down through the wrappers' own functions before it
  is judged, the safe action mapped back up (and checked to map down to itself) before it is
  passed on; ``policy_action``, ``executed_action`` and ``shield_correction`` in ``info`` are in
  the shield's own action space (the policy's). Any other ``gym.ActionWrapper``, and any wrapper
  whose ``step`` is not one known to pass the action on unchanged and step the env exactly once
  (gymnasium's ``Wrapper``, ``ObservationWrapper``, ``RewardWrapper`` and its common
  bookkeeping wrappers, SB3's ``Monitor``, another ``MPCShield``, which only ever replaces an
  action by one it judged safe on the true world), is refused at construction with a
  ``TypeError`` naming it: the shield could not know what the env executes (e.g.
  ``RepeatAction``, ``StickyAction``, ``TransformAction``, ``Autoreset``). Wrappers that only
  change ``reset`` (``TrainSeeds``) are fine: the state is read after every reset.
* **Wrappers outside the shield** (any of the above, vector envs of shielded envs: gymnasium's
  ``SyncVectorEnv``, SB3's ``DummyVecEnv`` / ``SubprocVecEnv``, rl-zoo3's ``env_wrapper`` entries
  after it) only see the shielded env: a gymnasium wrapper reaches the env through its
  ``env.step``, which is the shield's, so whatever it does to the action happens before the
  shield judges it, and whatever it does to the observation after. (Python cannot stop code
  that calls ``env.unwrapped.step`` directly; no gymnasium, SB3 or rl-zoo3 wrapper does.)
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import wrappers as gym_wrappers

from lexbus.bus_env.checks import require_choice, require_finite
from lexbus.bus_env.params import BusParams
from lexbus.controllers.closed_loop import ROUND_OFF_JERK
from lexbus.controllers.lexqp import Level, LexQP, LexSettings
from lexbus.controllers.motion import AffineMotion
from lexbus.controllers.mpc import LeadVehicle, LexMPC, lead_vehicle_bound
from lexbus.controllers.shield_kernels import continuation_candidates, first_certified

MODES = ("project", "override")
SAFETY_OPTIONS = ("hard", "last_resort", "off")

_INF = math.inf


@dataclass(frozen=True)
class ShieldConfig:
    """What the shield enforces and how (all validated; a bad key or value is a ValueError).

    Attributes:
        mode: ``"project"`` (closest safe jerk) or ``"override"`` (reference MPC's action when
            the policy's is unsafe beyond ``accel_margin + tolerance`` in a_1; within that band
            the closest safe action).
        safety: the passenger-safety limit a_max (Sec. IV): ``"hard"`` (never exceeded, as in
            (10)), ``"last_resort"`` (a level after collision avoidance: exceeded only when a
            collision could not be avoided otherwise, as in (8)) or ``"off"`` (collision only).
        comfort: also keep |a| <= a_c (4) when possible (a level after safety).
        stop_lines: treat the next stop line (red/amber light, bus stop, terminal) as an obstacle.
        speed_limit: enforce v <= v_max (5) as a hard constraint (v >= 0 always is).
        intervention_penalty: subtracted from the reward at every step the shield acts.
        lead_brake_decel: worst-case braking of a lead vehicle (m/s^2), as LexMPC's.
        gap: distance kept to a lead vehicle (m).
        distance_margin: distance kept to static obstacles and stop lines (m).
        accel_margin: a_max is enforced as a_max - accel_margin (m/s^2), so that round-off never
            shows as a safety excess in the env.
        tolerance: the policy's action counts as kept when a_1 differs by at most this (m/s^2);
            also the feasibility tolerance of the certificate and LexQP's skip tolerance.
    """

    mode: str = "project"
    safety: str = "hard"
    comfort: bool = False
    stop_lines: bool = True
    speed_limit: bool = True
    intervention_penalty: float = 0.0
    lead_brake_decel: float = 6.0
    gap: float = 2.0
    distance_margin: float = 0.0
    accel_margin: float = 1e-4
    tolerance: float = 2e-5

    def __post_init__(self) -> None:
        label = "shield config '{name}'"
        require_choice(self, "mode", MODES, label=label)
        require_choice(self, "safety", SAFETY_OPTIONS, label=label)
        for name in ("comfort", "stop_lines", "speed_limit"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"shield config '{name}' must be a bool, "
                                 f"got {getattr(self, name)!r}")
        require_finite(self, ("intervention_penalty", "gap", "distance_margin", "accel_margin"),
                       strict=False, label=label, store=True)
        require_finite(self, ("lead_brake_decel", "tolerance"), label=label, store=True)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> ShieldConfig:
        """A config from a dict of its fields; unknown keys are a ValueError naming them."""
        data = dict(data or {})
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ValueError(f"unknown shield config key {key!r}; valid: "
                                 f"{', '.join(sorted(known))}")
        return cls(**data)


def continuation_grid(t: float, dt: float, T: float, N: int) -> np.ndarray:
    """Intervals of the continuation at absolute time ``t`` (s): ``[dt, g - t - dt, T * N]``.

    ``g`` is the first point of the absolute 1 s grid (multiples of T) after ``t + dt``; the short
    interval is left out when ``t + dt`` is on the grid (within 1e-6 T).
    """
    t1 = t + dt
    phase = t1 - math.floor(t1 / T) * T
    rest = T - phase
    tol = 1e-6 * T
    if rest <= tol or rest >= T - tol:
        return np.concatenate([[dt], np.full(N, float(T))])
    return np.concatenate([[dt, rest], np.full(N, float(T))])


class ContinuationProblem:
    """The shield's lexicographic problem on one grid structure (matrices built once).

    Variables u = (a_1 .. a_{K-1}) (m/s^2), a_1 at the end of the first control period.

    Args:
        intervals: h_0 = dt, then the grid (s).
        params: the bus constants (a_c, a_max, v_max).
        config: what to enforce.
        max_jerk: |jerk| bound (m/s^3); accel_bounds: physical (min, max) acceleration (m/s^2).
    """

    def __init__(self, intervals: np.ndarray, params: BusParams, config: ShieldConfig,
                 max_jerk: float, accel_bounds: tuple[float, float]) -> None:
        self.motion = m = AffineMotion.build(intervals)
        self.intervals = m.intervals
        self.times = m.times
        K = m.K
        n = K - 1
        self.K, self.n = K, n
        X, Xv, Xa = m.position
        V, Vv, Va = m.speed
        Vm, Vmv, Vma = m.mid_speed
        Aq, Av, Aa = m.accel
        self.eq_row = V[K].copy()
        self.eq_v, self.eq_a = float(Vv[K]), float(Va[K])
        vmax = params.max_speed if config.speed_limit else _INF
        a_lo, a_hi = accel_bounds
        a_max = params.safety_accel - config.accel_margin
        if config.safety == "hard":
            a_lo, a_hi = max(a_lo, -a_max), min(a_hi, a_max)
        D = Aq[1:] - Aq[:-1]
        Da = Aa[1:] - Aa[:-1]
        jh = max_jerk * m.intervals
        # Hard rows with their affine constants (q_v, q_a) and state-independent bounds.
        hard = [
            (V[1:K], Vv[1:K], Va[1:K], np.zeros(n), np.full(n, vmax)),
            (Vm, Vmv, Vma, np.zeros(K), np.full(K, vmax)),
            (D, np.zeros(K), Da, -jh, jh),
            (Aq[1:K], Av[1:K], Aa[1:K], np.full(n, a_lo), np.full(n, a_hi)),
        ]
        self.C = np.vstack([h[0] for h in hard])
        self.C_v = np.concatenate([h[1] for h in hard])
        self.C_a = np.concatenate([h[2] for h in hard])
        self.C_lo = np.concatenate([h[3] for h in hard])
        self.C_hi = np.concatenate([h[4] for h in hard])
        levels = [Level("collision", X[1:], "inequality")]
        self.X_v, self.X_a = Xv[1:], Xa[1:]
        box: list[tuple[str, float]] = []
        if config.safety == "last_resort":
            box.append(("safety", a_max))
        if config.comfort:
            box.append(("comfort", params.comfort_accel))
        for name, _ in box:
            levels.append(Level(name, Aq[1:K], "inequality"))
        self.box = box
        policy_row = np.zeros((1, n))
        policy_row[0, 0] = 1.0
        levels.append(Level("policy", policy_row, "equality"))
        self.levels = levels
        settings = LexSettings(skip_tol=config.tolerance * 1e-3, accept_tol=config.tolerance)
        self.solver = LexQP(n, eq_matrix=self.eq_row[None, :], ineq_matrix=self.C,
                            levels=levels, settings=settings)
        self.tol = config.tolerance
        box_lim = min((lim for _, lim in box), default=_INF)
        self.cand_lo, self.cand_hi = max(a_lo, -box_lim), min(a_hi, box_lim)
        self._build_stops()
        # The certificate's rows as one stack G2 u <= ub0 - ubv v0 - uba a0 (+ x_obs on the
        # collision rows): hard rows both sides, collision, box levels both sides, v_K = 0.
        tol = config.tolerance
        nh = self.C.shape[0]
        box_rows = [Aq[1:K] for _ in box]
        box_lim_v = np.concatenate([np.full(n, lim) for _, lim in box]) if box else np.zeros(0)
        Ab = np.vstack(box_rows) if box else np.zeros((0, n))
        Abv = np.concatenate([Av[1:K] for _ in box]) if box else np.zeros(0)
        Aba = np.concatenate([Aa[1:K] for _ in box]) if box else np.zeros(0)
        Erow = self.eq_row[None, :]
        self._G2 = np.vstack([self.C, -self.C, X[1:], Ab, -Ab, Erow, -Erow])
        self._ub0 = np.concatenate([self.C_hi, -self.C_lo, np.zeros(K), box_lim_v, box_lim_v,
                                    [0.0], [0.0]]) + tol
        self._ubv = np.concatenate([self.C_v, -self.C_v, Xv[1:], Abv, -Abv,
                                    [self.eq_v], [-self.eq_v]])
        self._uba = np.concatenate([self.C_a, -self.C_a, Xa[1:], Aba, -Aba,
                                    [self.eq_a], [-self.eq_a]])
        self._coll = slice(2 * nh, 2 * nh + K)

    def _build_stops(self) -> None:
        """The stopping family u = a_1 p + b s: the acceleration goes from a_1 (held for
        ``hold`` of the next boundary: p = e_1 + hold e_2) to a constant -b until the bus stops at
        boundary k_s, then 0; b is fixed by v_K = 0 (linear in b). Columns for every k_s and
        hold in {0, 1/2, 1}, latest (gentlest) stops first."""
        n, K = self.n, self.K
        P, S = [], []
        for ks in range(K, 1, -1):
            for hold in (0.0, 0.5, 1.0):
                if hold > 0.0 and n < 2:
                    continue
                p = np.zeros(n)
                p[0] = 1.0
                sv = np.zeros(n)
                first = 1
                if hold > 0.0:
                    p[1] = hold
                    sv[1] = -(1.0 - hold)
                    first = 2
                sv[first:ks - 1] = -1.0
                if not np.any(sv):
                    continue
                P.append(p)
                S.append(sv)
        self._P = np.array(P).T
        self._S = np.array(S).T
        self._cP = self.eq_row @ self._P
        self._cS = self.eq_row @ self._S

    def stop_candidates(self, target: float, v0: float, a0: float) -> np.ndarray:
        """The stopping family's columns (n, J) for a_1 = ``target`` (see _build_stops)."""
        const = self.eq_v * v0 + self.eq_a * a0
        b = -(self._cP * target + const) / self._cS
        return self._P * target + self._S * b

    def bounds(self, v0: float, a0: float, x_obs: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Any]]:
        """(eq_rhs, hard lower, hard upper, level data) for the state (v0, a0) and x_obs,k."""
        c = self.C_v * v0 + self.C_a * a0
        e = np.array([-(self.eq_v * v0 + self.eq_a * a0)])
        data: list[Any] = [(np.full(self.K, -_INF), x_obs - (self.X_v * v0 + self.X_a * a0))]
        n = self.n
        for _, lim in self.box:
            data.append((np.full(n, -lim), np.full(n, lim)))
        data.append(None)  # policy target, filled in by the caller
        return e, self.C_lo - c, self.C_hi - c, data

    def certify(self, cands: np.ndarray, v0: float, a0: float, x_obs: np.ndarray
                ) -> int:
        """Index of the first candidate column (n, J) meeting every hard row, every inequality
        level exactly (within ``tolerance``) and v_K = 0; -1 if none (compiled, stopping at
        the first certified column: :func:`lexbus.controllers.shield_kernels.first_certified`)."""
        ub = self._ub0 - (self._ubv * v0 + self._uba * a0)
        ub[self._coll] += x_obs
        return int(first_certified(self._G2, np.ascontiguousarray(cands, dtype=float), ub))

    def candidates(self, shifted: np.ndarray, target: float, v0: float, a0: float
                   ) -> np.ndarray:
        """Cheap continuations with a_1 = ``target``: the shifted previous continuation with
        its first one or two accelerations moved by the same amount, then the terminal speed
        v_K = 0 restored by the closest change (in the Euclidean norm, within the acceleration
        bounds: water-filling) of the accelerations on a window of boundaries (the part of the
        plan still moving, the whole horizon, the next few boundaries). Columns of an (n, J)
        array, computed by :func:`lexbus.controllers.shield_kernels.continuation_candidates`."""
        const = float(self.eq_v * v0 + self.eq_a * a0)
        return continuation_candidates(np.ascontiguousarray(shifted, dtype=float), float(target),
                                       self.eq_row, const, float(self.cand_lo),
                                       float(self.cand_hi))


@dataclass
class _Continuation:
    """The continuation the shield committed to: absolute boundary times and accelerations."""

    times: np.ndarray
    accel: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.times, self.accel, right=0.0)


# ------------------------------------------------------------------ composition with wrappers
def _known(*names: str) -> tuple[type, ...]:
    """The gymnasium wrapper classes of these names (those this gymnasium version has)."""
    return tuple(c for c in (getattr(gym_wrappers, n, None) for n in names) if c is not None)


#: Owners of a ``step`` that hands the action to the inner env unchanged and steps it exactly
#: once (the base classes, and gymnasium wrappers that only add bookkeeping around it).
_PASSING_STEPS: tuple[type, ...] = (gym.Wrapper, gym.ObservationWrapper, gym.RewardWrapper) + \
    _known("TimeLimit", "OrderEnforcing", "PassiveEnvChecker", "RecordEpisodeStatistics",
           "FrameStackObservation", "TimeAwareObservation", "NormalizeReward", "RecordVideo",
           "RenderCollection", "HumanRendering")
#: The same, named (not imported: the controllers depend on neither stable-baselines3 nor
#: rl-zoo3). Importing rl-zoo3 replaces gymnasium's ``TimeLimit`` by its ``PatchedTimeLimit``
#: (same step, plus an info key), so both time limits are named here, whichever came first.
_BOOKKEEPING_NAMES = ("stable_baselines3.common.monitor.Monitor",
                      "rl_zoo3.gym_patches.PatchedTimeLimit",
                      "gymnasium.wrappers.common.TimeLimit")
_PASSING_STEP_NAMES = _BOOKKEEPING_NAMES
#: Wrappers that return the inner env's observation and info objects as they are (adding keys
#: at most): with only these in between, the shield takes what its ``env.step`` returns.
_IDENTITY_OBSERVATION: tuple[type, ...] = _known("TimeLimit", "OrderEnforcing",
                                                 "PassiveEnvChecker", "RecordEpisodeStatistics")
_IDENTITY_OBSERVATION_NAMES = _BOOKKEEPING_NAMES
_RESCALE = getattr(gym_wrappers, "RescaleAction", None)
_CLIP = getattr(gym_wrappers, "ClipAction", None)
#: Tolerance of the action round trip (normalised units: 1e-5 x max_jerk x dt ~ 1e-5 m/s^2).
ACTION_ROUND_TRIP_TOLERANCE = 1e-5


def _qualname(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _owner(cls: type, method: str) -> type | None:
    """The class of ``cls.__mro__`` that defines ``method``."""
    return next((k for k in cls.__mro__ if method in vars(k)), None)


def _describe(w: Any) -> str:
    return f"{type(w).__name__} ({_qualname(type(w))})"


def _is_unmodified(w: gym.Env, cls: type, methods: tuple[str, ...]) -> bool:
    """``w``'s ``methods`` are those of ``cls`` (no subclass or instance overrides them)."""
    return all(method not in vars(w) and _owner(type(w), method) is _owner(cls, method)
               for method in methods)


def _box_1(space: Any, what: str) -> tuple[float, float]:
    if not isinstance(space, gym.spaces.Box) or space.shape != (1,):
        raise TypeError(f"MPCShield needs a Box action space of shape (1,) {what}, got {space}")
    return float(space.low[0]), float(space.high[0])


@dataclass
class _ActionLink:
    """One action transform between the shield and the base env: ``kind`` "rescale" (the affine
    map of the wrapper's space [out_lo, out_hi] onto its inner env's [in_lo, in_hi]) or "clip"
    (clipping to the inner env's space, read at call time as the wrapper does)."""

    wrapper: gym.ActionWrapper
    kind: str
    out_lo: float = 0.0
    out_hi: float = 0.0
    in_lo: float = 0.0
    in_hi: float = 0.0


class ActionChain:
    """The action transforms between an :class:`MPCShield` and its base env, outermost first.

    :meth:`to_env` maps an action of the shield's action space to the base env's action through
    the wrappers' own ``action`` functions (exactly what the env will receive); :meth:`from_env`
    maps a base env action back up (the inverse of each transform) and checks that it maps down
    to itself. Empty (``identity``) when no action wrapper sits in between.
    """

    def __init__(self, links: list[_ActionLink], env_range: tuple[float, float]) -> None:
        self.links = links
        self.identity = not links
        self.env_range = env_range

    @classmethod
    def between(cls, env: gym.Env, base: gym.Env) -> ActionChain:
        """The chain from ``env`` down to ``base``; ``TypeError`` naming a wrapper the shield
        cannot see through, ``ValueError`` if the base env's action range is not representable
        through one (see the module docstring, "Composition with wrappers")."""
        links: list[_ActionLink] = []
        w: Any = env
        while w is not base:
            if not isinstance(w, gym.Wrapper):
                raise TypeError(f"MPCShield cannot see through {_describe(w)}: not a "
                                f"gymnasium.Wrapper, yet between the shield and env.unwrapped")
            if "step" in vars(w) or "action" in vars(w):
                raise TypeError(f"MPCShield cannot see through {_describe(w)}: its step or "
                                f"action is replaced on the instance")
            if isinstance(w, gym.ActionWrapper):
                links.append(cls._link(w))
            else:
                owner = _owner(type(w), "step")
                if not (owner in _PASSING_STEPS or owner is MPCShield
                        or (owner is not None and _qualname(owner) in _PASSING_STEP_NAMES)):
                    raise TypeError(
                        f"MPCShield cannot see through {_describe(w)} between itself and the env: "
                        f"its step ({owner.__name__ if owner else '?'}.step) may change the "
                        f"action or how often the env is stepped. Put it outside the shield "
                        f"(wrap MPCShield(env) in it)")
            w = w.env
        env_range = _box_1(base.action_space, "on the env")
        chain = cls(links, env_range)
        chain._check_representable()
        return chain

    @staticmethod
    def _link(w: gym.ActionWrapper) -> _ActionLink:
        methods = ("step", "action")
        hint = ("Put it outside the shield (wrap MPCShield(env) in it), or use RescaleAction / "
                "ClipAction, which the shield inverts")
        if _RESCALE is not None and isinstance(w, _RESCALE) \
                and _is_unmodified(w, _RESCALE, methods):
            out_lo, out_hi = _box_1(w.action_space, f"on {_describe(w)}")
            in_lo, in_hi = _box_1(w.env.action_space, f"inside {_describe(w)}")
            link = _ActionLink(w, "rescale", out_lo, out_hi, in_lo, in_hi)
            # see through it: its function must be the affine map of the spaces
            probe = np.linspace(out_lo, out_hi, 5)
            want = in_lo + (probe - out_lo) * (in_hi - in_lo) / (out_hi - out_lo)
            got = [float(np.asarray(w.action(np.array([x], dtype=w.action_space.dtype)))
                         .reshape(-1)[0]) for x in probe]
            scale = max(1.0, abs(in_lo), abs(in_hi))
            if not np.allclose(got, want, rtol=0.0, atol=1e-5 * scale):
                raise TypeError(f"MPCShield cannot see through {_describe(w)}: its action "
                                f"function is not the affine map of {w.action_space} onto "
                                f"{w.env.action_space}. {hint}")
            return link
        if _CLIP is not None and isinstance(w, _CLIP) and _is_unmodified(w, _CLIP, methods):
            in_lo, in_hi = _box_1(w.env.action_space, f"inside {_describe(w)}")
            # see through it: its function must clip to its inner env's space
            width = max(in_hi - in_lo, 1.0)
            probe = [in_lo - width, in_lo, 0.5 * (in_lo + in_hi), in_hi, in_hi + width]
            got = [float(np.asarray(w.action(np.array([x], dtype=w.env.action_space.dtype)))
                         .reshape(-1)[0]) for x in probe]
            if not np.allclose(got, np.clip(probe, in_lo, in_hi), rtol=0.0, atol=1e-6 * width):
                raise TypeError(f"MPCShield cannot see through {_describe(w)}: its action "
                                f"function does not clip to {w.env.action_space}. {hint}")
            return _ActionLink(w, "clip")
        raise TypeError(f"MPCShield cannot see through the action wrapper {_describe(w)} between "
                        f"itself and the env: it would not know which action the env executes. "
                        f"{hint}")

    def _check_representable(self) -> None:
        """The base env's whole action range must map back up through every transform (a
        ``ClipAction`` must not cut it): else some safe action could not be passed on."""
        lo, hi = self.env_range
        for link in reversed(self.links):
            if link.kind == "rescale":
                lo, hi = self._up(link, lo), self._up(link, hi)
            else:
                c_lo, c_hi = _box_1(link.wrapper.env.action_space, "inside ClipAction")
                tol = ACTION_ROUND_TRIP_TOLERANCE * max(1.0, abs(c_lo), abs(c_hi))
                if lo < c_lo - tol or hi > c_hi + tol:
                    raise ValueError(
                        f"MPCShield cannot pass every safe action through "
                        f"{_describe(link.wrapper)}: the env's action range "
                        f"{self.env_range} is [{lo:g}, {hi:g}] there, but it clips to "
                        f"[{c_lo:g}, {c_hi:g}]")

    @staticmethod
    def _up(link: _ActionLink, x: float) -> float:
        return link.out_lo + (x - link.in_lo) * (link.out_hi - link.out_lo) \
            / (link.in_hi - link.in_lo)

    def to_env(self, act: np.ndarray) -> np.ndarray:
        """The base env's action (float32 (1,)) for an action of the shield's action space."""
        x: Any = act
        for link in self.links:
            x = link.wrapper.action(x)
        return np.asarray(x, dtype=np.float32).reshape(-1)

    def from_env(self, env_action: np.ndarray) -> np.ndarray:
        """An action of the shield's action space (float32 (1,)) that the wrappers map to the
        base env's ``env_action``; RuntimeError if none does (never passes on another one)."""
        if self.identity:
            return env_action
        x = float(env_action[0])
        for link in reversed(self.links):
            if link.kind == "rescale":
                x = self._up(link, x)
        lo, hi = self.env_range
        want = min(max(float(env_action[0]), lo), hi)
        # float32 round-off: of x and its 3 neighbours each side, the one the env receives
        # closest to (as a rule exactly the action the shield decided)
        best = np.array([x], dtype=np.float32)
        got = float(self.to_env(best)[0])
        if got != want:
            for step in range(-3, 4):
                cand = np.array([np.float32(x)], dtype=np.float32)
                for _ in range(abs(step)):
                    cand = np.nextafter(cand, np.float32(np.inf if step > 0 else -np.inf))
                arrives = float(self.to_env(cand)[0])
                if abs(arrives - want) < abs(got - want):
                    best, got = cand, arrives
        if not abs(got - want) <= ACTION_ROUND_TRIP_TOLERANCE:
            raise RuntimeError(f"MPCShield cannot pass the safe action {want!r} through "
                               f"{', '.join(_describe(k.wrapper) for k in self.links)}: it "
                               f"arrives as {got!r}")
        return best


def observation_passes_through(env: gym.Env, base: gym.Env) -> bool:
    """True when every wrapper from ``env`` down to ``base`` returns its inner env's observation
    and info as they are (exact classes only: a subclass may change them)."""
    w: Any = env
    while w is not base:
        cls = type(w)
        if not (cls in _IDENTITY_OBSERVATION or _qualname(cls) in _IDENTITY_OBSERVATION_NAMES) \
                or vars(w).keys() & {"step", "reset", "observation"}:
            return False
        w = w.env
    return True


#: What the fallback of :func:`read_true_state` reads of the base env.
_FALLBACK_ATTRS = ("_observe", "_steps", "dt", "dynamics")


def true_state_reader(base: gym.Env) -> Any:
    """``read(base) -> (observation, time, speed, accel)`` for this base env: its public
    ``true_state()`` if it has one, else the fallback on its own observation function; TypeError
    if it has neither."""
    if callable(getattr(base, "true_state", None)):
        return _public_true_state
    missing = [a for a in _FALLBACK_ATTRS if not hasattr(base, a)]
    if missing:
        raise TypeError(f"MPCShield reads the true world from env.unwrapped.true_state(), or "
                        f"(fallback) from its {', '.join(_FALLBACK_ATTRS)}; "
                        f"{type(base).__name__} has no true_state() and lacks "
                        f"{', '.join(missing)}")
    return _fallback_true_state


def _public_true_state(base: Any) -> tuple[np.ndarray, float, float, float]:
    obs, t, v, a = base.true_state()
    return np.asarray(obs), float(t), float(v), float(a)


def _fallback_true_state(base: Any) -> tuple[np.ndarray, float, float, float]:
    """FALLBACK until the env has ``true_state()``: the base env's own observation function and
    its float64 clock and dynamics, as ``BusDecelEnv`` / ``BusTrafficEnv`` compute
    ``info["time"]`` (step count x dt), ``info["speed"]`` and ``info["accel"]``."""
    dyn = base.dynamics
    return base._observe(), float(base._steps * base.dt), float(dyn.speed), float(dyn.accel)


def read_true_state(env: gym.Env) -> tuple[np.ndarray, float, float, float]:
    """(observation, time s, speed m/s, accel m/s^2) of ``env.unwrapped`` as it is now: the
    observation its own ``step`` / ``reset`` returned (float32, its ``observation_fields``) and
    the float64 state of its ``info``, whatever wrappers ``env`` has."""
    base = env.unwrapped
    return true_state_reader(base)(base)


class MPCShield(gym.Wrapper):
    """Let any policy drive ``BusDecel-v0`` and change its action only when needed (Sec. IV).

    It judges the true world (``env.unwrapped``'s own observation and state) and acts in the
    base env's action units, whatever wrappers sit between it and the base env; a wrapper it
    cannot see through is refused at construction (module docstring, "Composition with
    wrappers").

    Args:
        env: the env (``gym.make("lexbus:BusDecel-v0", ...)``, possibly wrapped).
        mode: ``"project"`` or ``"override"`` (see :class:`ShieldConfig`).
        params: the bus constants (default: the env's).
        config: a :class:`ShieldConfig` or a dict of its fields; keyword overrides win.
        **overrides: fields of :class:`ShieldConfig`.

    Raises:
        TypeError: ``env`` is not a gymnasium env, a wrapper between the shield and the base
            env may change the action in a way the shield cannot invert (named in the message),
            or the base env offers no way to read its true state behind an observation wrapper
            (:func:`true_state_reader`).
        ValueError: a bad config, an env that is not a lexbus bus env, or an action wrapper
            (``ClipAction``) through which some safe action cannot be passed on.
    """

    def __init__(self, env: gym.Env, mode: str = "project", params: BusParams | None = None,
                 config: ShieldConfig | Mapping[str, Any] | None = None,
                 **overrides: Any) -> None:
        if not isinstance(env, gym.Env):
            raise TypeError(f"MPCShield wraps one gymnasium env, got {type(env).__name__}; for "
                            f"a vector env, shield each env (a vector env of MPCShield(env))")
        super().__init__(env)
        if isinstance(config, ShieldConfig):
            cfg = replace(config, mode=mode, **overrides) if (overrides or mode != config.mode) \
                else config
        else:
            data = dict(config or {})
            data.setdefault("mode", mode)
            if mode != "project":
                data["mode"] = mode
            data.update(overrides)
            cfg = ShieldConfig.from_dict(data)
        self.config = cfg
        base = env.unwrapped
        for attr in ("observation_fields", "config", "limits", "params"):
            if not hasattr(base, attr):
                raise ValueError(f"MPCShield needs a BusDecel-v0 env (missing {attr!r})")
        self._base = base
        # what a wrapper in between does to the observation is never read (the base env's own
        # is, unless they hand it through as it is); its action transforms are inverted, or the
        # wrapper refused, here
        self.action_chain = ActionChain.between(env, base)
        self._observation_passes = observation_passes_through(env, base)
        self._true_state = None if self._observation_passes else true_state_reader(base)
        self.params = params or base.params
        self._index = {name: i for i, name in enumerate(base.observation_fields)}
        self.dt = float(base.config["dt"])
        if self.dt > self.params.T:
            raise ValueError(f"MPCShield needs dt <= T, got dt={self.dt} > T={self.params.T}")
        self.action_scale = float(base.config["max_jerk"])
        lim = base.limits
        self.max_jerk = min(self.action_scale, float(lim.max_jerk))
        self._phys_jerk = float(lim.max_jerk)
        self.accel_bounds = (-float(lim.max_brake_decel), float(lim.max_traction_accel))
        a_lim = _INF
        if cfg.safety == "hard":
            a_lim = self.params.safety_accel - cfg.accel_margin
        if cfg.comfort:
            a_lim = min(a_lim, self.params.comfort_accel)
        self._stop_accel_limit = a_lim
        self._problems: dict[tuple[int, float, float], ContinuationProblem] = {}
        self._reference: LexMPC | None = None
        # a policy action within the shield's own margins of a safe one (an MPC braking at
        # exactly a_max, enforced as a_max - accel_margin) is projected, not overridden
        self._override_band = cfg.accel_margin + cfg.tolerance
        if cfg.mode == "override":
            self._reference = LexMPC("strict", params=self.params, env=env,
                                     lead_brake_decel=cfg.lead_brake_decel, gap=cfg.gap,
                                     stop_margin=cfg.distance_margin)
        self._obs: np.ndarray | None = None
        self._t = self._v = self._a = 0.0
        self._cont: _Continuation | None = None
        self.interventions = 0
        self.steps = 0
        self.lexqp_solves = 0

    # ------------------------------------------------------------------ internals
    def problem(self, intervals: np.ndarray) -> ContinuationProblem:
        """The cached problem of a grid structure (``intervals`` from :func:`continuation_grid`:
        dt, the rest of the current period if any, then full periods T)."""
        # the count and the first two intervals identify such a grid (rounded to 1e-9 s: the
        # rest comes from the float clock); a key of 13 rounded floats cost ~14 us per step
        key = (intervals.size, round(float(intervals[0]), 9), round(float(intervals[1]), 9))
        p = self._problems.get(key)
        if p is None:
            p = ContinuationProblem(intervals, self.params, self.config, self.max_jerk,
                                    self.accel_bounds)
            self._problems[key] = p
        return p

    def _f(self, name: str) -> float:
        assert self._obs is not None
        return float(self._obs[self._index[name]])

    def obstacle_bounds(self, times: np.ndarray) -> np.ndarray:
        """Bound x_obs,k on the bus front at t_1..t_K (relative, m) from the observation."""
        cfg = self.config
        bound = np.full(len(times) - 1, _INF)
        f = self._f
        if f("obstacle_present") > 0.5:
            d = f("obstacle_distance")
            if f("obstacle_is_vehicle") > 0.5:
                lead = LeadVehicle(d, f("obstacle_speed"), f("obstacle_accel"))
                bound = np.minimum(bound, lead_vehicle_bound(lead, times[1:],
                                                             cfg.lead_brake_decel, cfg.gap))
            else:
                bound[:] = d - cfg.distance_margin
        if cfg.stop_lines and f("stop_present") > 0.5:
            # a bus already (within tolerance) past its stop line, dwelling, stays where it is
            stop = max(f("stop_distance") - cfg.distance_margin, 0.0)
            bound = np.minimum(bound, stop)
        return bound

    def policy_target(self, action: Any) -> tuple[float, float, np.ndarray]:
        """(policy jerk m/s^3, effective a_1 m/s^2, the action as float32 array (1,)).

        ``action`` is in the shield's action space; the jerk is what the base env makes of it
        after the action wrappers in between (:attr:`action_chain`)."""
        # a copy: info keeps it, and a caller may reuse (and overwrite) its action array
        act = np.array(action, dtype=np.float32).reshape(-1)
        if act.size != 1 or not np.isfinite(act[0]):
            raise ValueError(f"action must hold exactly one finite number, got {action!r}")
        env_act = act if self.action_chain.identity else self.action_chain.to_env(act)
        if env_act.size != 1 or not np.isfinite(env_act[0]):
            raise ValueError(f"action {action!r} arrives at the env as {env_act!r}")
        jerk, a1 = self._env_target(float(env_act[0]))
        return jerk, a1, act

    def _env_target(self, u: float) -> tuple[float, float]:
        """(jerk m/s^3, effective a_1 m/s^2) of the base env's action ``u``."""
        u = -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)
        jerk = u * self.action_scale
        je = min(max(jerk, -self._phys_jerk), self._phys_jerk)
        a1 = self._a + je * self.dt
        lo, hi = self.accel_bounds
        a1 = min(max(a1, lo), hi)
        if self._v <= 0.0 and self._a <= 0.0 and a1 < 0.0:
            a1 = 0.0  # at rest a braking command keeps the bus at rest (bus_env.dynamics)
        return jerk, a1

    def _solve(self, prob: ContinuationProblem, target: float, x_obs: np.ndarray,
               shifted: np.ndarray | None) -> tuple[np.ndarray, float, str]:
        """The LexQP's continuation closest to first acceleration ``target`` (its policy
        level), its collision level's value and status."""
        self.lexqp_solves += 1
        e, lo, hi, data = prob.bounds(self._v, self._a, x_obs)
        data[-1] = np.array([target])
        sol = prob.solver.solve(e, lo, hi, data, initial_guess=shifted, check=False)
        return sol.z, sol.value("collision"), sol.status

    def _certified(self, prob: ContinuationProblem, jerk: float, target: float,
                   x_obs: np.ndarray, shifted: np.ndarray | None
                   ) -> tuple[np.ndarray | None, bool]:
        """(a continuation whose first acceleration is ``target`` and that meets every hard row
        and inequality level with zero violation (the certificate of the module docstring), or
        None when none of the cheap candidates is one; whether ``jerk`` stops the bus safely
        within the period, :meth:`stops_within_period`)."""
        if self.stops_within_period(jerk, x_obs):
            u = np.zeros(prob.n)
            u[0] = target
            return u, True
        v0, a0 = self._v, self._a
        cands = prob.stop_candidates(target, v0, a0)
        j = prob.certify(cands, v0, a0, x_obs)
        if j < 0 and shifted is not None:
            cands = prob.candidates(shifted, target, v0, a0)
            j = prob.certify(cands, v0, a0, x_obs)
        return (cands[:, j] if j >= 0 else None), False

    def stops_within_period(self, jerk: float, x_obs: np.ndarray) -> bool:
        """True when the policy's non-positive ``jerk`` (m/s^3) brings the moving bus to rest
        within the control period, safely: the env then holds it at rest (a = 0,
        bus_env.dynamics), short of every obstacle bound and within the enforced acceleration
        limits. The affine model (which would let the speed go negative) cannot represent that;
        it is certified here."""
        v0, a0, dt = self._v, self._a, self.dt
        if v0 <= 0.0 or jerk > 0.0:
            return False  # a positive jerk restarts the bus in the same period (bus_env.dynamics)
        j = max(jerk, -self._phys_jerk)
        # first positive root of v0 + a0 t + j t^2 / 2 = 0 (j <= 0, v0 > 0: exactly one)
        if j == 0.0:
            if a0 >= 0.0:
                return False
            tau = -v0 / a0
        else:
            tau = (-a0 - math.sqrt(a0 * a0 - 2.0 * j * v0)) / j
        if tau > dt:
            return False
        a_stop = a0 + j * tau
        limit = self._stop_accel_limit
        if max(abs(a0), abs(a_stop)) > limit or a_stop < self.accel_bounds[0]:
            return False
        x_stop = v0 * tau + 0.5 * a0 * tau * tau + j * tau ** 3 / 6.0
        return bool(x_stop <= float(np.min(x_obs)) + self.config.tolerance)

    def decide(self, action: Any) -> dict[str, Any]:
        """The shield's decision for ``action`` in the current state (no env step)."""
        action_jerk, target, act = self.policy_target(action)
        t, v0, a0, dt = self._t, self._v, self._a, self.dt
        prob = self.problem(continuation_grid(t, dt, self.params.T, self.params.N))
        x_obs = self.obstacle_bounds(prob.times)
        abs_times = t + prob.times
        shifted = self._cont.at(abs_times[1:-1]) if self._cont is not None else None
        collision = 0.0
        status = "optimal"
        u, stop = self._certified(prob, action_jerk, target, x_obs, shifted)
        how = "stop" if stop else "certificate"
        if u is None and v0 <= 0.0 and a0 == 0.0 and float(np.min(x_obs)) <= self.config.tolerance:
            # at rest on the bound (a stop line, an obstacle just ahead): standing still is the
            # only continuation (every x_k <= ~0 with v >= 0), so it is the LexQP's answer
            how = "at_rest"
            u = np.zeros(prob.n)
        if u is None:
            how = "lexqp"
            u, collision, status = self._solve(prob, target, x_obs, shifted)
        active = abs(float(u[0]) - target) > self.config.tolerance
        executed = act
        reference_used = False
        if active and self._reference is not None \
                and abs(float(u[0]) - target) > self._override_band:
            # mode "override": the reference LexMPC's action, itself through the shield (it is
            # executed where the shield finds it safe, else the closest safe action to it): from
            # a state close to a bound its plan may creep on into the obstacle (LexMPC's stop
            # creep; seen with the residual agent 8 cm before an obstacle)
            assert self._obs is not None
            ref, _ = self._reference.predict(self._obs)
            ref = np.asarray(ref, dtype=np.float32).reshape(1)
            ref_jerk, ref_target = self._env_target(float(ref[0]))
            u_ref, _ = self._certified(prob, ref_jerk, ref_target, x_obs, shifted)
            if u_ref is None:
                u_ref, collision, status = self._solve(prob, ref_target, x_obs, shifted)
            reference_used = abs(float(u_ref[0]) - ref_target) <= self.config.tolerance
            u = u_ref
        if active:
            if reference_used:
                executed = ref
            else:
                jerk = (float(u[0]) - a0) / dt
                if abs(jerk) <= ROUND_OFF_JERK:
                    jerk = 0.0  # round-off: a bus at rest would otherwise creep (closed_loop)
                executed = np.array([np.clip(jerk / self.action_scale, -1.0, 1.0)],
                                    dtype=np.float32)
            # the env's action, passed on in the shield's action space
            executed = self.action_chain.from_env(executed)
        if stop:
            cont = _Continuation(abs_times, np.concatenate([[a0], np.zeros(prob.K)]))
        else:  # the executed action's safe continuation (the reference's too, when it acts)
            cont = _Continuation(abs_times, np.concatenate([[a0], u, [0.0]]))
        return {"active": active, "executed": executed, "policy": act, "how": how,
                "collision": collision, "status": status, "continuation": cont}

    def _read_state(self, obs: np.ndarray, info: Mapping[str, Any]) -> None:
        """The true state after a reset or step: ``obs`` and ``info`` as ``self.env`` returned
        them only if nothing in between can have changed them, else the base env's own."""
        if self._observation_passes:
            self._obs = np.asarray(obs)
            self._t = float(info.get("time", self._f("time")))
            self._v = float(info.get("speed", self._f("speed")))
            self._a = float(info.get("accel", self._f("accel")))
        else:
            assert self._true_state is not None
            self._obs, self._t, self._v, self._a = self._true_state(self._base)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._read_state(obs, info)
        self._cont = None
        for problem in self._problems.values():  # an episode replays alike whatever ran before
            problem.solver.reset_warm_start()
        if self._reference is not None:
            self._reference.reset()
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        t0 = time.perf_counter()
        d = self.decide(action)
        decision_time = time.perf_counter() - t0
        obs, reward, terminated, truncated, info = self.env.step(d["executed"])
        self._cont = d["continuation"]
        self._read_state(obs, info)
        self.steps += 1
        active = d["active"]
        if active:
            self.interventions += 1
            reward = float(reward) - self.config.intervention_penalty
        info["shield_active"] = active
        info["policy_action"] = d["policy"]
        info["executed_action"] = d["executed"]
        info["shield_correction"] = float(d["executed"][0] - d["policy"][0])
        info["shield_solve"] = d["how"]
        info["shield_collision_violation"] = d["collision"]
        info["shield_status"] = d["status"]
        info["shield_time"] = decision_time
        return obs, reward, terminated, truncated, info
