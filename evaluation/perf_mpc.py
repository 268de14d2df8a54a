"""``python -m lexbus.evaluation.perf mpc``: time per ``plan()`` of the paper's MPC formulations.

Times, over random states with obstacles, LexMPC strict (10), at_all_cost (8) and WeightedMPC
(11), and in the same run the same problems written the way a careful Python user would: cvxpy
with its default solver and ``cp.Parameter``s reused across solves (LexP as a chain of problems,
each level's optimum fixed as a constraint with a tolerance). cvxpy is a benchmark-only extra
(``pip install -e .[bench]``). Prints medians, p99s, the ratios against cvxpy and against the
paper's timings (200 ms for (10), 150 ms for (11) on an i5-6500), and the largest difference in
acceleration between the two implementations.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from lexbus.bus_env.params import BusParams
from lexbus.controllers.motion import AffineMotion, interval_grid

PAPER_MS = {"strict": 200.0, "weighted": 150.0}


@dataclass(frozen=True)
class RandomState:
    """An initial state with an obstacle ahead (m/s, m/s^2, m/s, m)."""

    speed: float
    accel: float
    desired_speed: float
    obstacle: float


def random_states(n: int, seed: int = 0) -> list[RandomState]:
    """``n`` states: speeds 2-11.11 m/s, accelerations -2..0.5, obstacles 10-90 m ahead."""
    rng = np.random.default_rng(seed)
    return [RandomState(float(rng.uniform(2.0, 11.11)), float(rng.uniform(-2.0, 0.5)), 11.11,
                        float(rng.uniform(10.0, 90.0))) for _ in range(n)]


class _CvxpyMotion:
    """Parameters (v0, a0, v_des, x_obs), variables u and the affine motion, in cvxpy."""

    def _setup(self, params: BusParams | None) -> tuple[Any, BusParams, int, int, Any, Any, Any]:
        import cvxpy as cp

        p = params or BusParams()
        m = AffineMotion.build(interval_grid(p.T, p.N))
        K, n = m.K, m.K - 1
        self.v0, self.a0 = cp.Parameter(), cp.Parameter()
        self.vdes, self.xobs = cp.Parameter(), cp.Parameter()
        self.u = cp.Variable(n)

        def aff(triple: tuple[np.ndarray, np.ndarray, np.ndarray]) -> Any:
            Q, qv, qa = triple
            return Q @ self.u + qv * self.v0 + qa * self.a0

        return cp, p, K, n, aff(m.position), aff(m.speed), aff(m.mid_speed)


class CvxpyLexMPC(_CvxpyMotion):
    """LexP (10) or (8) in cvxpy with parameters, solved level by level (benchmark baseline)."""

    def __init__(self, policy: str, params: BusParams | None = None, tol: float = 1e-7) -> None:
        cp, p, K, n, x, v, vm = self._setup(params)
        self.cp = cp
        u = self.u
        base = [v[K] == 0, v[1:K] >= 0, v[1:K] <= p.max_speed, vm >= 0, vm <= p.max_speed]
        w = cp.Variable(K, nonneg=True)
        s = cp.Variable(n, nonneg=True)
        objectives = []
        if policy == "strict":
            base += [cp.abs(u) <= p.safety_accel, x[1:] <= self.xobs + w]
            objectives.append(cp.sum_squares(w))
        else:
            base += [x[1:] <= self.xobs, w == 0]
        base += [cp.abs(u) <= p.comfort_accel + s]
        objectives.append(cp.sum_squares(s))
        objectives += [cp.square(v[k] - self.vdes) for k in range(1, K)]
        self.fixed = [cp.Parameter(nonneg=True) for _ in objectives]
        self.problems = []
        for i, obj in enumerate(objectives):
            cons = base + [objectives[j] <= self.fixed[j] for j in range(i)]
            self.problems.append(cp.Problem(cp.Minimize(obj), cons))
        self.tol = tol

    def plan(self, speed: float, accel: float, desired_speed: float,
             obstacle: float) -> np.ndarray:
        """Accelerations a_1..a_{N-1} of the lexicographic optimum (NaN if a level fails)."""
        self.v0.value, self.a0.value = speed, accel
        self.vdes.value, self.xobs.value = desired_speed, obstacle
        for problem, fixed in zip(self.problems, self.fixed, strict=True):
            try:
                value = problem.solve()
            except self.cp.error.SolverError:
                return np.full(self.u.shape, np.nan)
            if value is None or not np.isfinite(value):
                return np.full(self.u.shape, np.nan)
            fixed.value = max(float(value), 0.0) * (1 + 1e-6) + self.tol
        return np.asarray(self.u.value)


class CvxpyWeightedMPC(_CvxpyMotion):
    """QP (11) in cvxpy with parameters (benchmark baseline)."""

    def __init__(self, params: BusParams | None = None) -> None:
        cp, p, K, n, x, v, vm = self._setup(params)
        u = self.u
        w = cp.Variable(K, nonneg=True)
        s = cp.Variable(n, nonneg=True)
        g = p.gamma
        # (w + alpha)^2 expanded without its constant: the squared form with alpha = 5e7 is
        # numerically hopeless for the conic solvers (objective values ~1e17).
        cost = (cp.sum_squares(w) + 2 * p.alpha * cp.sum(w) + cp.sum_squares(s)
                + 2 * p.beta * cp.sum(s))
        for k in range(1, K + 1):
            cost += g ** (K - k + 0.5) * cp.square(vm[k - 1] - self.vdes)
            cost += g ** (K - k) * cp.square(v[k] - self.vdes)
        cons = [v[K] == 0, v[1:K] >= 0, v[1:K] <= p.max_speed, vm >= 0, vm <= p.max_speed,
                cp.abs(u) <= p.safety_accel, cp.abs(u) <= p.comfort_accel + s,
                x[1:] <= self.xobs + w]
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def plan(self, speed: float, accel: float, desired_speed: float,
             obstacle: float) -> np.ndarray:
        self.v0.value, self.a0.value = speed, accel
        self.vdes.value, self.xobs.value = desired_speed, obstacle
        self.problem.solve()
        return np.asarray(self.u.value)


def _time_calls(fn: Any, states: list[RandomState]) -> tuple[np.ndarray, list[np.ndarray]]:
    times, outputs = [], []
    for s in states:
        t0 = time.perf_counter()
        out = fn(s)
        times.append(time.perf_counter() - t0)
        outputs.append(out)
    return np.array(times) * 1e3, outputs


def run_mpc_benchmark(n_states: int = 1000, n_cvxpy: int = 100, seed: int = 0,
                      progress: bool = True, repeats: int = 3) -> list[dict[str, Any]]:
    """Time LexMPC strict/at_all_cost, WeightedMPC and their cvxpy versions; one row each.

    Each of ``repeats`` runs times a fresh controller (built by one plan outside the timing)
    on ``n_states`` states of its own (seeds seed, seed + 1, ..); the median and p99 are of
    all the runs' calls together, and each run's own p99 / median is reported too (one run's
    p99 rests on its 10 slowest calls, which a short slowdown of a shared machine moves).
    The cvxpy baseline solves the first run's first ``n_cvxpy`` states.
    """
    from lexbus.controllers.mpc import LexMPC
    from lexbus.controllers.weighted import WeightedMPC

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats!r}")
    rows_lex = run_lex_vs_daqp(n_states * repeats, seed, progress)
    runs = [random_states(n_states, seed + r) for r in range(repeats)]
    states = runs[0]
    rows: list[dict[str, Any]] = list(rows_lex)
    rows += run_weighted_vs_daqp(n_states * repeats, seed, progress)
    ours: dict[str, tuple[np.ndarray, list[np.ndarray]]] = {}
    makers: list[tuple[str, Any]] = [("strict", lambda: LexMPC("strict")),
                                     ("at_all_cost", lambda: LexMPC("at_all_cost")),
                                     ("weighted", WeightedMPC)]
    for name, make in makers:
        times, ratios, statuses = [], [], set()
        for r, run_states in enumerate(runs):
            ctrl = make()
            ctrl.plan(11.11, 0.0, 11.11, 30.0)  # build the cached structures outside the timing
            ms, plans = _time_calls(
                lambda s, c=ctrl: c.plan(s.speed, s.accel, s.desired_speed, s.obstacle),
                run_states)
            if r == 0:
                ours[name] = (ms, [p.accel[1:-1] for p in plans])
            times.append(ms)
            ratios.append(float(np.percentile(ms, 99) / np.median(ms)))
            statuses |= {p.status for p in plans}
        ms = np.concatenate(times)
        med, p99 = float(np.median(ms)), float(np.percentile(ms, 99))
        rows.append({"formulation": name, "implementation": "lexbus", "calls": len(ms),
                     "runs": repeats, "median_ms": med, "p99_ms": p99,
                     "p99_over_median": p99 / med, "run_p99_over_median": ratios,
                     "statuses": sorted(statuses)})
        if progress:
            per_run = ", ".join(f"{x:.1f}" for x in ratios)
            print(f"  lexbus {name:12s} median {med:8.3f} ms  p99 {p99:8.3f} ms  "
                  f"(p99/median {p99 / med:.1f}; per run {per_run})  statuses {sorted(statuses)}")
    if n_cvxpy <= 0:
        return rows
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        print("  cvxpy not installed (pip install -e .[bench]): no baseline")
        return rows
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    sub = states[:n_cvxpy]
    baselines = [("strict", CvxpyLexMPC("strict")), ("at_all_cost", CvxpyLexMPC("at_all_cost")),
                 ("weighted", CvxpyWeightedMPC())]
    for name, base in baselines:
        base.plan(11.11, 0.0, 11.11, 30.0)
        ms, accels = _time_calls(
            lambda s, b=base: b.plan(s.speed, s.accel, s.desired_speed, s.obstacle), sub)
        pairs = list(zip(accels, ours[name][1][: len(sub)], strict=True))
        failed = sum(1 for a, _ in pairs if not np.all(np.isfinite(a)))
        diff = max((float(np.max(np.abs(a - b))) for a, b in pairs if np.all(np.isfinite(a))),
                   default=float("nan"))
        ours_med = float(np.median(ours[name][0]))
        row = {"formulation": name, "implementation": "cvxpy+parameters", "calls": len(sub),
               "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
               "max_accel_difference": diff, "failed": failed,
               "speedup_vs_cvxpy": float(np.median(ms)) / ours_med}
        if name in PAPER_MS:
            row["speedup_vs_paper"] = PAPER_MS[name] / ours_med
        rows.append(row)
        if progress:
            paper = (f", {PAPER_MS[name] / ours_med:6.0f}x faster than the paper"
                     if name in PAPER_MS else "")
            print(f"  cvxpy  {name:12s} median {np.median(ms):8.3f} ms  "
                  f"p99 {np.percentile(ms, 99):8.3f} ms  -> lexbus {row['speedup_vs_cvxpy']:6.1f}x "
                  f"faster{paper}; max |a diff| {diff:.1e} m/s^2; cvxpy failed {failed}/{len(sub)}")
    return rows


class BareDaqpWeighted:
    """QP (11) of a ``WeightedMPC`` (paper grid, its actuator limits and penalty) as one bare
    warm-started DAQP model: the rescaled QP's vectors from the state (one product),
    ``update`` and ``solve``; no check, no certificate, no plan (the floor a plan() on DAQP
    can reach)."""

    def __init__(self, mpc: Any) -> None:
        import daqp

        from lexbus.controllers.weighted_qp import WeightedQP

        p, s = mpc.params, mpc.settings
        self.qp = q = WeightedQP(interval_grid(p.T, p.N), p, *mpc.actuator_limits, s.penalty)
        self.data = np.zeros(q.n_data)
        self.f, self.bu, self.bl = q.split(self.data)
        q.fill(q.theta(11.11, 0.0, 11.11, np.full(q.K, 30.0)), self.data)
        self.model = daqp.Model()
        self.model.setup(q.H, self.f, q.A, self.bu, self.bl, q.sense)
        self.model.settings = {"primal_tol": 0.1 * s.primal_tol, "iter_limit": s.iter_limit,
                               "eps_prox": 0.0}

    def plan(self, speed: float, accel: float, desired_speed: float,
             obstacle: float) -> np.ndarray:
        """Accelerations a_1..a_{N-1} of DAQP's solution (unchecked)."""
        q = self.qp
        q.fill(q.theta(speed, accel, desired_speed, np.full(q.K, obstacle)), self.data)
        self.model.update(f=self.f, bupper=self.bu, blower=self.bl)
        return self.model.solve()[0][: q.n]


def run_weighted_vs_daqp(n_states: int = 3000, seed: int = 0,
                         progress: bool = True) -> list[dict[str, Any]]:
    """``WeightedMPC().plan()`` for (11) against the bare DAQP solve of the same problem
    (:class:`BareDaqpWeighted`), interleaved state by state in one run (which goes first
    alternates); one row with the medians / p99s and the ratios (targets: plan() median
    <= 1.2x the bare median, plan() p99 <= 4x its own median)."""
    from lexbus.controllers.weighted import WeightedMPC

    states = random_states(n_states, seed)
    mpc = WeightedMPC()
    mpc.plan(11.11, 0.0, 11.11, 30.0)  # the grid's setup outside the timing
    bare = BareDaqpWeighted(mpc)
    bare.plan(11.11, 0.0, 11.11, 30.0)
    ours, floor, statuses = [], [], []
    worst = 0.0
    clock = time.perf_counter
    calls = ((mpc.plan, ours), (bare.plan, floor))
    out: list[Any] = [None, None]
    for i, s in enumerate(states):
        args = (s.speed, s.accel, s.desired_speed, s.obstacle)
        for j in ((1, 0) if i % 2 else (0, 1)):  # which goes first alternates
            fn, sink = calls[j]
            t0 = clock()
            out[j] = fn(*args)
            sink.append(clock() - t0)
        plan, a = out
        statuses.append(plan.status)
        if plan.status != "infeasible":
            worst = max(worst, float(np.max(np.abs(a - plan.accel[1:-1]))))
    ms, bare_ms = np.array(ours) * 1e3, np.array(floor) * 1e3
    med, p99 = float(np.median(ms)), float(np.percentile(ms, 99))
    row = {"formulation": "weighted", "equation": "(11)",
           "implementation": "lexbus daqp vs bare daqp", "calls": len(ms), "median_ms": med,
           "p99_ms": p99, "max_ms": float(ms.max()),
           "bare_median_ms": float(np.median(bare_ms)),
           "bare_p99_ms": float(np.percentile(bare_ms, 99)),
           "median_over_bare": med / float(np.median(bare_ms)), "p99_over_median": p99 / med,
           "bare_max_accel_difference": worst,
           "certified": statuses.count("optimal"), "inaccurate": statuses.count("inaccurate"),
           "fallback": mpc.stats["fallback"]}
    if progress:
        print(f"  QP   (11)  plan() median {med:.3f} ms p99 {p99:.3f} ms max {row['max_ms']:.3f} ms"
              f" | bare DAQP median {row['bare_median_ms']:.3f} ms p99 {row['bare_p99_ms']:.3f} ms"
              f" | median/bare {row['median_over_bare']:.2f} (target 1.2), p99/median "
              f"{row['p99_over_median']:.2f} (target 4) | certified {row['certified']} "
              f"inaccurate {row['inaccurate']} fallback {row['fallback']} | bare DAQP off by up to "
              f"{worst:.1e} m/s^2")
    return [row]


class BareDaqpLex:
    """A LexP of ``LexMPC(policy)`` (paper grid) as one bare DAQP hierarchy: the stacked
    bounds as one affine map of (1, v0, a0, v_des, x_obs), ``update`` and ``solve``; no
    polish, no certificate, no plan (the floor a plan() on DAQP can reach)."""

    def __init__(self, mpc: Any) -> None:
        import daqp

        f = mpc._formulation(mpc.policy, interval_grid(mpc.params.T, mpc.params.N))
        solver = f.solver
        captured: list[tuple[np.ndarray, np.ndarray]] = []
        original = solver._solve_daqp_stacked

        def spy(lower, upper, guess, t0):  # type: ignore[no-untyped-def]
            captured.append((lower.copy(), upper.copy()))
            return original(lower, upper, guess, t0)

        solver._solve_daqp_stacked = spy
        base = np.array([5.0, -0.5, 11.11, 40.0])
        probes = [base] + [base + np.eye(4)[i] for i in range(4)]
        for v0, a0, vdes, x in probes:
            mpc.plan(float(v0), float(a0), float(vdes), float(x))
        del solver._solve_daqp_stacked
        (lo0, hi0), diffs = captured[0], captured[1:]

        def affine(vec0: np.ndarray, i: int) -> np.ndarray:
            fin = np.isfinite(vec0)
            cols = [np.where(fin, vec0, 0.0)]
            for lo_d, hi_d in diffs:
                with np.errstate(invalid="ignore"):  # inf - inf where the bound is absent
                    d = (lo_d if i == 0 else hi_d) - vec0
                cols.append(np.where(fin, d, 0.0))
            M = np.column_stack(cols)
            M[:, 0] -= M[:, 1:] @ base
            return M

        self.L, self.U = affine(lo0, 0), affine(hi0, 1)
        self.lo_inf = np.where(np.isfinite(lo0), 0.0, -1e30)
        self.hi_inf = np.where(np.isfinite(hi0), 0.0, 1e30)
        hier = solver._daqp._hard
        self.model = daqp.Model()
        n = solver.n
        self.model.setup(np.eye(n), np.zeros(n), hier.A, np.minimum(hi0, 1e30),
                         np.maximum(lo0, -1e30), hier.sense.copy(), hier.break_points)
        self.model.settings = {"rho_soft": hier.settings.rho_soft}
        rho = np.full(hier.m, hier.settings.rho_soft)
        self.model.soft_weights(rho_l=rho, rho_u=rho)
        self.model.update(bupper=np.minimum(hi0, 1e30), blower=np.maximum(lo0, -1e30),
                          sense=hier.sense.copy())

    def plan(self, speed: float, accel: float, desired_speed: float,
             obstacle: float) -> np.ndarray:
        """Accelerations a_1..a_{N-1} of DAQP's hierarchy (uncertified)."""
        x = np.array([1.0, speed, accel, desired_speed, obstacle])
        self.model.update(bupper=self.U @ x + self.hi_inf, blower=self.L @ x + self.lo_inf)
        return self.model.solve()[0]


def run_lex_vs_daqp(n_states: int = 3000, seed: int = 0,
                    progress: bool = True) -> list[dict[str, Any]]:
    """``LexMPC(policy).plan()`` for (3), (8), (10) on the default backend (DAQP, certified)
    and on the exact active-set backend, against the bare DAQP hierarchy of the same problem
    (:class:`BareDaqpLex`), interleaved state by state in one run; one row each with the
    medians / p99s and the ratios (targets: plan() median <= 1.5x the bare median, plan() p99
    <= 5x its own median)."""
    from lexbus.controllers.lexqp import LexSettings
    from lexbus.controllers.mpc import LexMPC

    states = random_states(n_states, seed)
    rows: list[dict[str, Any]] = []
    policies = {"comfort": "(3)", "at_all_cost": "(8)", "strict": "(10)"}
    exact = {p: LexMPC(p, settings=LexSettings(backend="active_set")) for p in policies}
    ctrls = {p: LexMPC(p) for p in policies}
    bares = {p: BareDaqpLex(LexMPC(p)) for p in policies}
    times: dict[str, list[list[float]]] = {p: [[], [], []] for p in policies}
    worst = dict.fromkeys(policies, 0.0)
    for s in states:
        for p in policies:
            t0 = time.perf_counter()
            plan = ctrls[p].plan(s.speed, s.accel, s.desired_speed, s.obstacle)
            t1 = time.perf_counter()
            a = bares[p].plan(s.speed, s.accel, s.desired_speed, s.obstacle)
            t2 = time.perf_counter()
            exact[p].plan(s.speed, s.accel, s.desired_speed, s.obstacle)
            t3 = time.perf_counter()
            times[p][0].append(t1 - t0)
            times[p][1].append(t2 - t1)
            times[p][2].append(t3 - t2)
            worst[p] = max(worst[p], float(np.max(np.abs(a - plan.accel[1:-1]))))
    for p, eq in policies.items():
        ours, bare, ex = (np.array(t) * 1e3 for t in times[p])
        stats = [f.solver.stats for f in ctrls[p]._formulations.values()]
        row = {"formulation": p, "equation": eq, "implementation": "lexbus daqp vs bare daqp",
               "calls": len(ours), "median_ms": float(np.median(ours)),
               "p99_ms": float(np.percentile(ours, 99)), "max_ms": float(ours.max()),
               "exact_median_ms": float(np.median(ex)),
               "exact_p99_ms": float(np.percentile(ex, 99)),
               "bare_median_ms": float(np.median(bare)),
               "bare_p99_ms": float(np.percentile(bare, 99)),
               "median_over_bare": float(np.median(ours) / np.median(bare)),
               "p99_over_median": float(np.percentile(ours, 99) / np.median(ours)),
               "bare_max_accel_difference": worst[p],
               "certified": sum(st.certified for st in stats),
               "fallback": sum(st.fallback for st in stats)}
        rows.append(row)
        if progress:
            print(f"  LexP {eq:5s} exact plan() median {row['exact_median_ms']:.3f} ms p99 "
                  f"{row['exact_p99_ms']:.3f} ms | daqp plan() median {row['median_ms']:.3f} ms"
                  f" p99 {row['p99_ms']:.3f} ms max {row['max_ms']:.2f} ms | bare DAQP median "
                  f"{row['bare_median_ms']:.3f} ms "
                  f"p99 {row['bare_p99_ms']:.3f} ms | median/bare {row['median_over_bare']:.2f}"
                  f" (target 1.5), p99/median {row['p99_over_median']:.2f} (target 5) | "
                  f"certified {row['certified']} fallback {row['fallback']} | bare DAQP off by "
                  f"up to {worst[p]:.1e} m/s^2")
    return rows
