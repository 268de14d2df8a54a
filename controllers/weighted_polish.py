"""Exact finishing of QP (11) solves: the active-set polish and the region walk.

Two exact active-set methods serve :class:`lexbus.controllers.weighted.WeightedMPC`: the polish of
an approximate proxsuite solution (:class:`ElasticPolish`, this docstring) and the *region walk*
that settles a region miss from a cached critical region without any solver
(:class:`RegionWalk`, :func:`walk_kernel`; see the last section).

:class:`lexbus.controllers.weighted.WeightedMPC` solves the rescaled QP (11) with proxsuite. On the
states a closed loop visits most (at rest at a stop line, creeping to it, short first
intervals) proxsuite's augmented-Lagrangian iterations converge slowly: thousands of inner
iterations (0.1-1.5 s) for eps_abs = 1e-8, because the multipliers of the comfort / obstacle
rows are ~2 alpha' = 2e5 and the speed rows v_{k/2} >= 0 are degenerate (at rest all 2K - 1 of
them are active with K - 1 free accelerations). A few of its iterations still identify most of
the active set, so its result, with a bounded iteration budget, is the warm start of
:func:`lexbus.controllers.active_set.solve_active_set`, which ends at an exact vertex/face.

That method needs a feasible start, and a truncated proxsuite iterate is not: the hard rows
(|a_k| <= a_max, 0 <= v_{k/2} <= v_max, v_K = 0, the jerk rows) may be violated. Two steps
make it feasible without changing the minimiser:

* the guess is first projected (minimum-norm correction of u) onto the hard rows it violates
  and onto those proxsuite's multipliers mark active and that are close to their bound, so
  that these rows are exactly active and can enter the initial working set;
* whatever violation remains is absorbed by one elastic variable tau >= 0 (every hard row
  relaxed by tau, in its units: m/s, m/s^2), penalised by ``elastic`` * tau + tau^2 / 2.
  The slacks s, w are set to the excesses of the plan (s_k = max(|a_k| - a_c, 0),
  w_k = max(x_k - x_obs,k, 0)), so the start is feasible for the elastic QP. With a penalty
  above the sum of the hard rows' multipliers (exact penalty, as in the module docstring of
  :mod:`lexbus.controllers.weighted`) its minimiser has tau = 0 and is the minimiser of (11) when
  the hard set is feasible; tau > 0 at the end means an infeasible hard set (or a penalty too
  small), and the caller falls back.

The final working set (mapped back to the rows of (11)) is the active set whose KKT system
the caller solves exactly and verifies (:meth:`lexbus.controllers.weighted._WeightedQP._region`).

The region walk
---------------
A parametric active-set method (qpOASES' online active-set strategy, Ferreau et al. 2008):
the rescaled QP's data are affine in theta, so along the segment theta(t) = theta_0 + t
(theta - theta_0) the minimiser and the multipliers are piecewise affine in t, with one active
set per piece. Starting from the active set of a cached region, optimal at the theta_0 it was
made at, :func:`walk_kernel` computes the derivatives of the multipliers and row values in t
(the range-space form: H is positive definite, M = [A; C] H^-1 [A; C]^T is formed once per
grid, the Cholesky factor of M[a, a] is updated per change), moves to the first t at which an
inactive row's slack or an active row's multiplier reaches zero, and changes the active set
there; a row that depends on the active ones (the speed and position rows of a bus at rest)
replaces the one whose multiplier reaches zero first as its own grows. Ties (degenerate
vertices) go to the least row index, against cycling. The result at t = 1 is a candidate
only: the caller computes its region exactly and checks it at theta as any solver result
(:func:`kkt_kernel`, :func:`lexbus.controllers.weighted._region_kernel`). Each change costs O(k^2 +
m k) (k active rows, m rows): ~4 us compiled, against ~1-4 ms for proxsuite (+ polish).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from lexbus.controllers.active_set import solve_active_set


class ElasticPolish:
    """The elastic form of one QP (11) grid, for :func:`solve_active_set`.

    Args:
        H: Hessian of the rescaled QP (nz x nz, positive definite).
        A: the equality row v_K = 0 (1 x nz).
        C: the inequality rows (m x nz), bounds l <= C z <= u given per solve.
        elastic_rows: which rows of C are relaxed by tau (the hard rows in u: speed,
            acceleration, jerk; not s, w >= 0, which the start meets by construction).
        lfin, ufin: which lower / upper bounds of C are finite (fixed per grid).
        n: number of accelerations u (the first n variables).
        comfort_accel: a_c (m/s^2), for the slacks s of the start.
        obstacle_rows: rows of C of the form x_k(u) - w_k <= x_obs,k (in the order of w).
        elastic: penalty per unit of tau (relative to the objective of the rescaled QP).
    """

    def __init__(self, H: np.ndarray, A: np.ndarray, C: np.ndarray, elastic_rows: np.ndarray,
                 lfin: np.ndarray, ufin: np.ndarray, n: int, comfort_accel: float,
                 obstacle_rows: np.ndarray, elastic: float) -> None:
        if not (np.isfinite(elastic) and elastic > 0):
            raise ValueError(f"elastic penalty must be a positive number, got {elastic!r}")
        nz = H.shape[0]
        self.nz, self.n = nz, n
        self.comfort_accel = float(comfort_accel)
        self.obstacle_rows = np.asarray(obstacle_rows, dtype=int)
        Cf = np.vstack([A, C])  # row 0: the equality
        self.Cf = Cf
        lo_fin = np.r_[True, lfin]
        up_fin = np.r_[True, ufin]
        el = np.r_[True, elastic_rows]
        self.el = el
        # Augmented rows over (z, tau): an elastic row is split into its two one-sided rows
        # c z + tau >= l and c z - tau <= u; the others are kept; last row: tau >= 0.
        lo_el = np.flatnonzero(el & lo_fin)
        up_el = np.flatnonzero(el & up_fin)
        keep = np.flatnonzero(~el)
        src = np.concatenate([lo_el, up_el, keep])
        order = np.argsort(src, kind="stable")  # rows in the order of Cf
        self.src = src[order]
        self.side = np.concatenate([-np.ones(lo_el.size, dtype=int),
                                    np.ones(up_el.size, dtype=int),
                                    np.zeros(keep.size, dtype=int)])[order]
        rows = np.zeros((self.src.size + 1, nz + 1))
        rows[:-1, :nz] = Cf[self.src]
        rows[:-1, nz] = -self.side
        rows[-1, nz] = 1.0
        self.C_aug = rows
        self.tau_row = len(rows) - 1
        self.H_aug = np.zeros((nz + 1, nz + 1))
        self.H_aug[:nz, :nz] = H
        self.H_aug[nz, nz] = 1.0
        self.H = H
        self.elastic = float(elastic)
        # Hard rows in u only (equality, speed, acceleration, jerk) for the projection.
        self.hard_u = np.flatnonzero(el)
        self.cache: dict = {}
        self.cache_aug: dict = {}
        self.infeasible = False  # set by solve(): the last elastic QP proved infeasibility

    def _start(self, z_guess: np.ndarray, dual: np.ndarray, lo: np.ndarray, up: np.ndarray,
               near: float) -> np.ndarray:
        """A start (z, tau) feasible for the elastic QP, hinted rows exactly at their bound."""
        n = self.n
        u = np.array(z_guess[:n], dtype=float)
        hu = self.hard_u
        Cu = self.Cf[hu, :n]
        lu, uu = lo[hu], up[hu]
        dh = dual[hu]
        for _ in range(3):
            cu = Cu @ u
            tgt = np.clip(cu, lu, uu)
            at_lo = (dh < 0) & (cu - lu < near)
            at_up = (dh > 0) & (uu - cu < near)
            tgt = np.where(at_lo, lu, np.where(at_up, uu, tgt))
            sel = (tgt != cu) | at_lo | at_up
            sel[0] = True  # the equality (row 0 of Cf is elastic)
            if not np.any(tgt[sel] != cu[sel]):
                break
            du, *_ = np.linalg.lstsq(Cu[sel], tgt[sel] - cu[sel], rcond=None)
            if not np.all(np.isfinite(du)):
                break
            u += du
        z = np.zeros(self.nz + 1)
        z[:n] = u
        z[n : 2 * n] = np.maximum(np.abs(u) - self.comfort_accel, 0.0)
        xo = self.Cf[1 + self.obstacle_rows, :n] @ u
        z[2 * n : self.nz] = np.maximum(xo - up[1 + self.obstacle_rows], 0.0)
        cu = Cu @ u
        viol = float(np.max(np.r_[lu - cu, cu - uu, 0.0]))
        # Round-off (the active-set method's feasibility tolerance is 1e-10) needs no tau.
        z[self.nz] = viol if viol > 1e-11 else 0.0
        return z

    def solve(self, z_guess: np.ndarray, dual_guess: np.ndarray, g: np.ndarray, b: np.ndarray,
              l: np.ndarray, u: np.ndarray, max_iter: int, near: float = 1e-5,
              ) -> tuple[np.ndarray, list[int], list[bool]] | None:
        """Minimise the elastic QP from a guess; None unless it converged with tau = 0.

        Args:
            z_guess: an approximate solution (nz), e.g. proxsuite's truncated iterate.
            dual_guess: its multipliers of the rows of C (m; > 0 upper, < 0 lower active).
            g, b, l, u: the QP's vectors at theta.
            max_iter: bound on active-set changes.
            near: hinted hard rows within this of their bound (m/s, m/s^2) are projected onto it.

        Returns:
            (z, rows, upper): the exact minimiser's variables and its working set as rows of C
            with their sides (True: upper bound), the equality left out; or None.
        """
        self.infeasible = False
        lo = np.r_[b, l]
        up = np.r_[b, u]
        dual = np.r_[0.0, dual_guess]
        x0 = self._start(z_guess, dual, lo, up, near)
        nz = self.nz
        # Working-set hint: the rows proxsuite's multipliers mark active, on their side.
        ws = [(int(i), 1 if dual[i] > 0 else -1) for i in np.flatnonzero(dual)]
        if x0[nz] > 0.0:  # the projection left a violation: the elastic QP first
            src, side = self.src, self.side
            lo_aug = np.r_[np.where(side <= 0, lo[src], -np.inf), 0.0]
            up_aug = np.r_[np.where(side >= 0, up[src], np.inf), np.inf]
            g_aug = np.r_[g, self.elastic]
            d = dual[src]
            hinted = np.flatnonzero((d != 0.0) & ((side == 0) | (np.sign(d) == side)))
            ws_aug = [(int(j), 1 if (side[j] > 0 or (side[j] == 0 and d[j] > 0)) else -1)
                      for j in hinted]
            res = solve_active_set(self.H_aug, g_aug, self.C_aug, lo_aug, up_aug, x0, ws_aug,
                                   max_iter=max_iter, tol=1e-10, cache=self.cache_aug)
            if not res.converged or not np.all(np.isfinite(res.x)):
                return None
            if abs(res.x[nz]) > 1e-12:
                # tau > 0 at the minimiser: no plan meets the hard constraints (for an elastic
                # penalty above their multipliers).
                self.infeasible = res.x[nz] > 1e-9
                return None
            x0 = res.x
            ws = [(int(src[j]), s) for j, s in res.working_set if j != self.tau_row]
        # The QP itself from a feasible start (exact multiplier signs at its own scale; after
        # the elastic QP this only confirms its working set, 0-2 iterations).
        res = solve_active_set(self.H, g, self.Cf, lo, up, x0[:nz], ws, max_iter=max_iter,
                               tol=1e-10, cache=self.cache)
        if not res.converged or not np.all(np.isfinite(res.x)):
            return None
        rows: list[int] = []
        upper: list[bool] = []
        seen = {0}
        for i, s in res.working_set:
            if i in seen:
                continue
            seen.add(i)
            rows.append(i - 1)
            upper.append(s > 0)
        return res.x.copy(), rows, upper

    def stays_optimal(self, z: np.ndarray, rows: list[int], upper: list[bool], g: np.ndarray,
                      b: np.ndarray, l: np.ndarray, u: np.ndarray, max_iter: int,
                      tol: float = 1e-7) -> bool:
        """Whether z (feasible) is also the minimiser for the gradient g (another penalty).

        The active-set method starts at z with its working set (rows, upper from
        :meth:`solve`) and must end within tol (m/s^2, m/s, m) of it.
        """
        ws = [(int(i) + 1, 1 if up else -1) for i, up in zip(rows, upper, strict=True)]
        res = solve_active_set(self.H, g, self.Cf, np.r_[b, l], np.r_[b, u], z, ws,
                               max_iter=max_iter, tol=1e-10, cache=self.cache)
        return bool(res.converged and np.all(np.isfinite(res.x))
                    and float(np.max(np.abs(res.x - z))) <= tol)


# ---------------------------------------------------------------------------------------------
# The region walk: a parametric active-set step from a cached critical region (compiled).

#: Walk results (:meth:`RegionWalk.walk`).
WALK_OK, WALK_DEPENDENT, WALK_INFEASIBLE, WALK_STEPS = 0, 1, 2, 3


@njit(cache=True, error_model="numpy")
def _chol_rebuild(M: np.ndarray, act: np.ndarray, k: int, L: np.ndarray, first: int = 0
                  ) -> float:
    """Cholesky L L^T = M[act[:k], act[:k]] into L[:k, :k] (lower), rows first..k - 1 (the
    rows above are kept: they depend on act[:first] only); the smallest of those rows'
    pivots relative to their diagonal entry of M (<= 0: not positive definite, L invalid)."""
    worst = np.inf
    for i in range(first, k):
        ai = act[i]
        Li = L[i]
        for j in range(i + 1):
            Lj = L[j]
            s = M[ai, act[j]]
            for q in range(j):
                s -= Li[q] * Lj[q]
            if j < i:
                Li[j] = s / Lj[j]
            else:
                rel = s / M[ai, ai]
                worst = min(worst, rel)
                if not rel > 0.0:
                    return rel
                Li[i] = math.sqrt(s)
    return worst


@njit(cache=True, error_model="numpy")
def _chol_solve(L: np.ndarray, k: int, B: np.ndarray) -> None:
    """B[:k] <- (L L^T)^-1 B[:k] in place (every column of B; row-oriented loops)."""
    nc = B.shape[1]
    for i in range(k):
        Bi = B[i]
        for q in range(i):
            f = L[i, q]
            Bq = B[q]
            for c in range(nc):
                Bi[c] -= f * Bq[c]
        f = 1.0 / L[i, i]
        for c in range(nc):
            Bi[c] *= f
    for i in range(k - 1, -1, -1):
        Bi = B[i]
        f = 1.0 / L[i, i]
        for c in range(nc):
            Bi[c] *= f
        for q in range(i):
            f = L[i, q]
            Bq = B[q]
            for c in range(nc):
                Bq[c] -= f * Bi[c]


@njit(cache=True, error_model="numpy")
def _active_multipliers(L: np.ndarray, act: np.ndarray, side: np.ndarray, k: int,
                        nv: np.ndarray, lov: np.ndarray, upv: np.ndarray,
                        lam: np.ndarray) -> None:
    """lam[:k] solving M[a, a] lam = -(nv[a] + bound[a]) (bound: upv or lov by side), with
    L the Cholesky factor of M[a, a] (:func:`_walk`: the values at t = 0, or their
    derivatives in t)."""
    for i in range(k):
        a = act[i]
        lam[i] = -(nv[a] + (upv[a] if side[i] > 0 else lov[a]))
    _chol_solve_vec(L, k, lam)


@njit(cache=True, error_model="numpy")
def _row_values(M: np.ndarray, act: np.ndarray, k: int, lam: np.ndarray, nv: np.ndarray,
                out: np.ndarray) -> None:
    """out = -nv - M[:, a] lam: the rows' values [A; C] z for the multipliers lam
    (:func:`_walk`)."""
    for j in range(out.shape[0]):
        out[j] = -nv[j]
    for i in range(k):
        Ma = M[act[i]]
        li = lam[i]
        for j in range(out.shape[0]):
            out[j] -= Ma[j] * li


@njit(cache=True, error_model="numpy")
def _chol_solve_vec(L: np.ndarray, k: int, b: np.ndarray) -> None:
    """b[:k] <- (L L^T)^-1 b[:k] in place (one vector; contiguous rows of L only)."""
    for i in range(k):
        Li = L[i]
        s = b[i]
        for q in range(i):
            s -= Li[q] * b[q]
        b[i] = s / Li[i]
    for i in range(k - 1, -1, -1):
        Li = L[i]
        x = b[i] / Li[i]
        b[i] = x
        for q in range(i):
            b[q] -= Li[q] * x


@njit(cache=True, error_model="numpy")
def _append_pivot(M: np.ndarray, act: np.ndarray, k: int, L: np.ndarray, j: int,
                  coef: np.ndarray) -> float:
    """Row j appended to the factor of M[act[:k], act[:k]]: L[k, :k + 1] is written and the
    relative pivot returned; coef[:k] = M[act, act]^-1 M[act, j] (the coefficients of row j
    in the active rows when it depends on them)."""
    Lk = L[k]
    Mj = M[j]
    for i in range(k):
        Li = L[i]
        s = Mj[act[i]]
        for q in range(i):
            s -= Li[q] * Lk[q]
        Lk[i] = s / Li[i]
    d = Mj[j]
    for i in range(k):
        d -= Lk[i] * Lk[i]
    for i in range(k):
        coef[i] = Lk[i]
    for i in range(k - 1, -1, -1):  # L^T coef = L[k, :k]
        Li = L[i]
        x = coef[i] / Li[i]
        coef[i] = x
        for q in range(i):
            coef[q] -= Li[q] * x
    rel = d / Mj[j]
    if rel > 0.0:
        Lk[k] = math.sqrt(d)
    return rel


@njit(cache=True, error_model="numpy")
def _chol_delete(L: np.ndarray, k: int, pos: int, x: np.ndarray) -> None:
    """The factor of M[act, act] with the row at position pos removed, from that of the k
    rows, in place: the rows above stay, the trailing block gets the rank-one update
    T' T'^T = T T^T + x x^T (x: the removed column below the diagonal; Givens-like
    rotations, O((k - pos)^2)), then rows and columns shift by one."""
    n = k - pos - 1
    for i in range(n):
        x[i] = L[pos + 1 + i, pos]
    for i in range(n):
        ii = pos + 1 + i
        a, b = L[ii, ii], x[i]
        r = math.sqrt(a * a + b * b)
        c, s = r / a, b / a
        L[ii, ii] = r
        for j in range(i + 1, n):
            jj = pos + 1 + j
            v = (L[jj, ii] + s * x[j]) / c
            L[jj, ii] = v
            x[j] = c * x[j] - s * v
    for ii in range(pos + 1, k):
        for jj in range(pos):
            L[ii - 1, jj] = L[ii, jj]
        for jj in range(pos + 1, ii + 1):
            L[ii - 1, jj - 1] = L[ii, jj]


@njit(cache=True, error_model="numpy")
def _remove(act: np.ndarray, side: np.ndarray, lam: np.ndarray, in_act: np.ndarray, k: int,
            pos: int) -> int:
    in_act[act[pos]] = False
    for i in range(pos, k - 1):
        act[i] = act[i + 1]
        side[i] = side[i + 1]
        lam[i] = lam[i + 1]
    return k - 1


@njit(cache=True, error_model="numpy")
def walk_kernel(M: np.ndarray, Dt: tuple, lfin: np.ndarray, ufin: np.ndarray,
                mult_unit: float, nz: int, act0: np.ndarray, side0: np.ndarray,
                th0: np.ndarray,
                th: np.ndarray, max_steps: int, dep_tol: float, L0: np.ndarray, nL0: int,
                ) -> tuple[int, np.ndarray, np.ndarray, int, np.ndarray]:
    """:func:`_walk` from the active set (act0, side0), optimal at th0, to th.

    Dt = (ptr, col, val): the nonzeros of [N_theta; lo; up]^T by rows (one row per entry of
    theta, :class:`RegionWalk`; ~10 % of its entries) give the segment's data; the slopes
    count as zero below 1e-11 (1 + max |th - th0|). L0[:nL0, :nL0]: the Cholesky factor of the
    start's M[act0, act0] when known (a cached region's; nL0 = len(act0)), else nL0 = 0 (it
    is computed). Returns (status, act, side, steps, L), act and side the final active set (nz:
    the most rows an independent set can have) and L[:k, :k] (lower triangle; L is
    (nz + 1) x (nz + 1) work space) the Cholesky factor of its M[act, act] (for
    :func:`kkt_kernel`).
    """
    nrow = M.shape[0]
    k0 = act0.shape[0]
    act = np.zeros(nz, dtype=np.int64)
    side = np.zeros(nz, dtype=np.int64)
    L = np.empty((nz + 1, nz + 1))  # only lower triangles are ever read
    if k0 > nz:  # more rows than variables: not independent
        return WALK_DEPENDENT, act[:0], side[:0], 0, L
    act[:k0] = act0
    side[:k0] = side0
    p = th.shape[0]
    T = np.empty((2, p))
    dmax = 0.0
    for c in range(p):
        T[0, c] = th0[c]
        T[1, c] = th[c] - th0[c]
        dmax = max(dmax, abs(T[1, c]))
    # V (2 x 3 nrow) = T Dt: [N theta; lo; up] at theta_0 and for d, from Dt's nonzeros.
    ptr, col, val = Dt
    V = np.zeros((2, 3 * nrow))
    V0, V1 = V[0], V[1]
    for c in range(p):
        t0, t1 = T[0, c], T[1, c]
        for i in range(ptr[c], ptr[c + 1]):
            j = col[i]
            V0[j] += t0 * val[i]
            V1[j] += t1 * val[i]
    status, k, steps = _walk(M, V[:, :nrow], V[:, nrow : 2 * nrow], V[:, 2 * nrow :], lfin, ufin,
                             mult_unit, act, side, k0, max_steps, dep_tol,
                             1e-11 * (1.0 + dmax), L, L0, nL0)
    return status, act[:k], side[:k], steps, L


@njit(cache=True, error_model="numpy")
def _walk(M: np.ndarray, n2: np.ndarray, lo2: np.ndarray, up2: np.ndarray,
          lfin: np.ndarray, ufin: np.ndarray, mult_unit: float, act: np.ndarray,
          side: np.ndarray, k0: int, max_steps: int, dep_tol: float, slope_tol: float,
          L: np.ndarray, L0: np.ndarray, nL0: int) -> tuple[int, int, int]:
    """Follow the segment theta(t) = theta_0 + t d, t in [0, 1], facet by facet.

    Rows are those of [A; C] (row 0: the equality, always active). M = [A; C] H^-1 [A; C]^T
    (symmetric); n2[0], lo2[0], up2[0] hold [A; C] H^-1 G theta_0 and the bounds' values at
    theta_0, n2[1], lo2[1], up2[1] the same for d. For an active set a (sides in ``side``: +1
    upper, -1 lower, 0 the equality) the multipliers solve M[a, a] lam = -(n + bound[a])
    and the row values are [A; C] z = -n - M[:, a] lam, both affine in t. act[:k0],
    side[:k0]: the start's active set, optimal at theta_0 (written over with the result;
    act has room for nz rows, the most an independent set can have).

    The multipliers and row values at t = 0 are solved for once; each step solves for their
    derivatives in t only (one Cholesky solve with the factor of M[a, a], updated per change)
    and moves the values to the first crossing of zero on (t, 1] (an inactive row's slack, an
    active row's multiplier in units of mult_unit), where the active set changes: a multiplier
    reaching zero: its row leaves; a slack reaching zero: its row joins, or, when it depends on
    the active rows (relative Cholesky pivot <= dep_tol), it replaces the active row whose
    multiplier reaches zero first as the new row's grows (qpOASES' rule); z and the
    multipliers are continuous at every change. A row that has just left (joined) may not
    rejoin (leave) at a zero-length step.

    Returns (status, k, steps): ``WALK_OK`` with the active set at t = 1 in act[:k],
    side[:k], or ``WALK_DEPENDENT`` (the start's rows not independent to dep_tol),
    ``WALK_INFEASIBLE`` (a dependent row blocks and no multiplier can make room for it: the
    hard set is infeasible beyond), ``WALK_STEPS`` (max_steps changes were not enough).
    L ((nz + 1) x (nz + 1), work space) holds the Cholesky factor of M[act[:k], act[:k]];
    L0[:nL0, :nL0]: the start's factor when known (nL0 = k0; copied, its pivots checked).
    """
    nrow = M.shape[0]
    nmax = act.shape[0]
    k = k0
    in_act = np.zeros(nrow, dtype=np.bool_)
    for i in range(k):
        in_act[act[i]] = True
    if nL0 == k and k > 0:
        for i in range(k):
            Li, L0i = L[i], L0[i]
            for j in range(i + 1):
                Li[j] = L0i[j]
            if not Li[i] * Li[i] > dep_tol * M[act[i], act[i]]:
                return WALK_DEPENDENT, k, 0
    elif _chol_rebuild(M, act, k, L) <= dep_tol:
        return WALK_DEPENDENT, k, 0
    lam = np.empty(nmax + 1)  # multipliers at t
    lamd = np.empty(nmax + 1)  # and their derivatives
    coef = np.empty(nmax + 1)
    cz = np.empty(nrow)  # row values at t
    c_t = np.empty(2 * nrow + nmax)  # the ratio test's candidates
    c_row = np.empty(2 * nrow + nmax, dtype=np.int64)
    c_kind = np.empty(2 * nrow + nmax, dtype=np.int64)
    c_idx = np.empty(2 * nrow + nmax, dtype=np.int64)
    czd = np.empty(nrow)
    n0, nd = n2[0], n2[1]
    lo0, lod, up0, upd = lo2[0], lo2[1], up2[0], up2[1]
    _active_multipliers(L, act, side, k, n0, lo0, up0, lam)
    _row_values(M, act, k, lam, n0, cz)
    t = 0.0
    last_in, last_out = -1, -1
    zero, tie = 1e-12, 1e-10
    have_lamd = False  # lamd already updated for the current set (after a join)
    for step in range(max_steps + 1):
        if not have_lamd:
            _active_multipliers(L, act, side, k, nd, lod, upd, lamd)
        have_lamd = False
        _row_values(M, act, k, lamd, nd, czd)
        # Ratio test: the first row value to cross zero on (t, 1]; among crossings within
        # ``tie`` of the first one (degenerate vertices: at rest, many dependent speed and
        # position rows are at their bounds at once), the row of least index (as in Bland's
        # and Murty's least-index rules, against cycling).
        nc = 0  # candidates: crossing t, row of [A; C], kind (-1/+1 join, 0 leave), index
        best_t = 1.0
        for j in range(1, nrow):
            if in_act[j]:
                continue
            if lfin[j]:
                vd = czd[j] - lod[j]
                if vd < -slope_tol:
                    tj = t + max(cz[j] - (lo0[j] + t * lod[j]), 0.0) / -vd
                    if tj < best_t + tie and not (j == last_out and tj - t <= zero):
                        c_t[nc], c_row[nc], c_kind[nc], c_idx[nc] = tj, j, -1, j
                        nc += 1
                        best_t = min(best_t, tj)
            if ufin[j]:
                vd = upd[j] - czd[j]
                if vd < -slope_tol:
                    tj = t + max(up0[j] + t * upd[j] - cz[j], 0.0) / -vd
                    if tj < best_t + tie and not (j == last_out and tj - t <= zero):
                        c_t[nc], c_row[nc], c_kind[nc], c_idx[nc] = tj, j, 1, j
                        nc += 1
                        best_t = min(best_t, tj)
        for i in range(1, k):
            vd = side[i] * lamd[i] / mult_unit
            if vd < -slope_tol:
                ti = t + max(side[i] * lam[i] / mult_unit, 0.0) / -vd
                if ti < best_t + tie and not (act[i] == last_in and ti - t <= zero):
                    c_t[nc], c_row[nc], c_kind[nc], c_idx[nc] = ti, act[i], 0, i
                    nc += 1
                    best_t = min(best_t, ti)
        # np.int64(-1), not -1: a literal that reaches a call types it as Literal[int](-1)
        # and compiles the callee a second time (~seconds at the first run).
        best, kind, best_row = np.int64(-1), 0, nrow
        if best_t < 1.0:
            for c in range(nc):
                if c_t[c] <= best_t + tie and c_row[c] < best_row:
                    best, kind, best_row = c_idx[c], c_kind[c], c_row[c]
        if best < 0:
            return WALK_OK, k, step
        if step == max_steps:
            return WALK_STEPS, k, step
        dt = best_t - t
        t = best_t
        for i in range(k):
            lam[i] += dt * lamd[i]
        for j in range(nrow):
            cz[j] += dt * czd[j]
        if kind == 0:  # a multiplier reaches zero: its row leaves
            last_out, last_in = act[best], -1
            _chol_delete(L, k, best, coef)
            k = _remove(act, side, lam, in_act, k, best)
            continue
        j = best
        rel = _append_pivot(M, act, k, L, j, coef)
        if rel > dep_tol and k < nmax:  # independent: it joins, with multiplier 0
            # The new direction by the bordered system (no new solve): with x the old lamd,
            # m = M[a, j], c = coef = M[a, a]^-1 m and the pivot d, lamd_j = (rhs_j - m.x) / d
            # and lamd_a = x - c lamd_j.
            Mj = M[j]
            lj = -(nd[j] + (upd[j] if kind > 0 else lod[j]))
            for i in range(k):
                lj -= Mj[act[i]] * lamd[i]
            lj /= L[k, k] * L[k, k]
            for i in range(k):
                lamd[i] -= coef[i] * lj
            lamd[k] = lj
            have_lamd = True
            act[k], side[k], lam[k] = j, kind, 0.0
            in_act[j] = True
            k += 1
            last_in, last_out = j, -1
            continue
        # Row j depends on the active rows (j = sum coef_i a_i): it can join only in place of
        # a row whose multiplier reaches zero when j's grows (with the right sign): the
        # multipliers move by tau (-coef, kind), which keeps stationarity.
        cmax = 0.0
        for i in range(k):
            cmax = max(cmax, abs(coef[i]))
        tau = np.inf
        for i in range(1, k):
            r = kind * side[i] * coef[i]
            if r > 1e-9 * cmax:
                tau = min(tau, max(side[i] * lam[i], 0.0) / r)
        out = np.int64(-1)  # not a literal (see best)
        for i in range(1, k):  # least index among ties, as above
            r = kind * side[i] * coef[i]
            if r > 1e-9 * cmax and max(side[i] * lam[i], 0.0) / r <= tau + 1e-9 * mult_unit:
                if out < 0 or act[i] < act[out]:
                    out = i
        if out < 0:
            return WALK_INFEASIBLE, k, step
        for i in range(k):
            lam[i] -= tau * kind * coef[i]
        last_out = act[out]
        _chol_delete(L, k, out, lamd)
        k = _remove(act, side, lam, in_act, k, out)
        if not _append_pivot(M, act, k, L, j, coef) > dep_tol:
            return WALK_DEPENDENT, k, step
        act[k], side[k], lam[k] = j, kind, kind * tau
        in_act[j] = True
        k += 1
        last_in = j
    return WALK_STEPS, k, max_steps


@njit(cache=True, error_model="numpy")
def kkt_kernel(kkt: tuple, act: np.ndarray, side: np.ndarray, pivot_tol: float,
               X: np.ndarray, Lam: np.ndarray, L: np.ndarray, have_L: bool) -> bool:
    """The KKT solution of an active set as affine maps, by the range-space method.

    kkt = (M, N, lo, up, HiC, Call, Z0, H, Hi, G, used): with rows [A; C] = Call (row 0 the
    equality), HiC = Call H^-1, M = HiC Call^T, Z0 = -H^-1 G, N = HiC G (G: the objective's
    gradient map, one column per parameter), the bounds' maps lo, up (zero columns where G
    has extra ones) and used: the columns where Z0 is not zero. For the active rows a with
    sides, Lam = -M[a, a]^-1 (N[a] + bound[a]) and X = Z0 - H^-1 C_a^T Lam solve
    H X + G + C_a^T Lam = 0, C_a X = bound[a]; one step of iterative refinement on that KKT
    system brings its residual to round-off. Columns whose right-hand side vanishes (the
    positions of obstacles whose rows are inactive) are exactly zero in X and Lam and skipped
    in the arithmetic. L (at least k x k): the Cholesky factor of M[a, a] in L[:k, :k] when
    have_L (the walk's), else work space where it is computed (either way it is there on
    return True). Returns False (X, Lam undefined) when a pivot of M[a, a]'s Cholesky factor
    is <= pivot_tol of its diagonal entry (ill-conditioned).
    """
    M, N, lo, up, HiC, Call, Z0, H, Hi, G, used0 = kkt
    k = act.shape[0]
    nz, q = Z0.shape
    nb = lo.shape[1]
    if have_L:
        for i in range(k):
            if not L[i, i] * L[i, i] > pivot_tol * M[act[i], act[i]]:
                return False
    elif not _chol_rebuild(M, act, k, L) > pivot_tol:
        return False
    used = used0.copy()
    for i in range(k):
        a = act[i]
        for c in range(nb):
            if (up[a, c] if side[i] > 0 else lo[a, c]) != 0.0:
                used[c] = True
    cols = np.flatnonzero(used)
    nc = cols.shape[0]
    Ea = np.empty((k, nz))
    HiEa = np.empty((k, nz))
    R = np.zeros((k, nc))
    lam = np.empty((k, nc))
    for i in range(k):
        a = act[i]
        Ea[i] = Call[a]
        HiEa[i] = HiC[a]
        for cc in range(nc):
            c = cols[cc]
            b = 0.0
            if c < nb:
                b = up[a, c] if side[i] > 0 else lo[a, c]
            R[i, cc] = b
            lam[i, cc] = -(N[a, c] + b)
    Z0c = np.empty((nz, nc))
    Gc = np.empty((nz, nc))
    for i in range(nz):
        for cc in range(nc):
            Z0c[i, cc] = Z0[i, cols[cc]]
            Gc[i, cc] = G[i, cols[cc]]
    _chol_solve(L, k, lam)
    HiEat = np.ascontiguousarray(HiEa.T)
    Eat = np.ascontiguousarray(Ea.T)
    x = Z0c - HiEat @ lam
    # Refinement: residuals r1 = H X + G + E^T Lam, r2 = E X - R; correction from the same
    # factorisation: dl = S^-1 (r2 - E H^-1 r1), dx = -H^-1 (r1 + E^T dl).
    r1 = H @ x + Gc + Eat @ lam
    dl = Ea @ x - R - HiEa @ r1
    _chol_solve(L, k, dl)
    x -= Hi @ r1 + HiEat @ dl
    lam += dl
    X[:] = 0.0
    Lam[:] = 0.0
    for cc in range(nc):
        c = cols[cc]
        for i in range(nz):
            X[i, c] = x[i, cc]
        for i in range(k):
            Lam[i, c] = lam[i, cc]
    return True


class RegionWalk:
    """Range-space form of one QP (11) grid: critical regions' KKT maps and the region walk.

    With H positive definite (it is: 2I on s, w and the speed terms' positive definite
    curvature on u), the KKT system of an active set reduces to the Schur complement
    M[a, a] = C_a H^-1 C_a^T: M over all rows [A; C] is formed once per grid, so an active set
    costs the Cholesky factor of a k x k submatrix instead of an LU of the (nz + k)-square
    KKT matrix. Ill-conditioned sets (a relative pivot below ``pivot_tol``) are left to the
    caller's LU.

    Args:
        H: Hessian (nz x nz). A, B: the equality A z = B theta (1 x nz, 1 x p).
        C, Lm, Um, lfin, ufin: the inequalities Lm theta <= C z <= Um theta where finite.
        G, dg: the gradient g = G theta and its derivative with respect to the penalty scale.
        zscale: the multipliers' scale (1 + 2 alpha').
    """

    #: Relative Cholesky pivot below which a set of rows counts as dependent (walk) or as too
    #: ill-conditioned for the range-space KKT maps.
    pivot_tol = 1e-10

    def __init__(self, H: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                 Lm: np.ndarray, Um: np.ndarray, lfin: np.ndarray, ufin: np.ndarray,
                 G: np.ndarray, dg: np.ndarray, zscale: float) -> None:
        Lc = np.linalg.cholesky(H)
        Li = np.linalg.inv(Lc)
        Hi = Li.T @ Li
        self.Hi = np.ascontiguousarray(0.5 * (Hi + Hi.T))
        Call = np.vstack([A, C])
        self.HiC = np.ascontiguousarray(Call @ self.Hi)
        M = self.HiC @ Call.T
        self.M = np.ascontiguousarray(0.5 * (M + M.T))
        self.Call = np.ascontiguousarray(Call)
        self.H = np.ascontiguousarray(H)
        self.Gx = np.ascontiguousarray(np.column_stack([G, dg]))
        self.Z0 = np.ascontiguousarray(-self.Hi @ self.Gx)
        self.N = np.ascontiguousarray(self.HiC @ self.Gx)
        self.lo = np.ascontiguousarray(np.vstack([B, Lm]))
        self.up = np.ascontiguousarray(np.vstack([B, Um]))
        # The range-space KKT maps' data (kkt_kernel).
        self.kkt = (self.M, self.N, self.lo, self.up, self.HiC, self.Call, self.Z0, self.H,
                    self.Hi, self.Gx, np.any(self.Z0 != 0.0, axis=0))
        self.lfin = np.r_[False, lfin]
        self.ufin = np.r_[False, ufin]
        self.zscale = float(zscale)
        # The walk's unit of multipliers: slopes below 1e-11 of it per unit of t (2e-9 for
        # alpha' = 1e5, round-off for multipliers up to 2 alpha') count as zero. In units of
        # zscale, as the regions' rows, multipliers of ~1e-6 (a bus at rest asked for
        # v_des ~ 0) would be invisible and the walk could end at a wrong active set.
        self.mult_unit = 1e-3 * self.zscale
        p = G.shape[1]
        # The walk's per-segment data [N_theta; lo; up] [theta_0, d], from the nonzeros of
        # Dt = [N_theta; lo; up]^T by rows (walk_kernel): ~10 % of its entries (the speed
        # terms, v_0, a_0, v_des and the constant; one entry per obstacle position).
        Dt = np.vstack([self.N[:, :p], self.lo, self.up]).T
        nnz = Dt != 0.0
        self.Dt = (np.r_[0, np.cumsum(nnz.sum(axis=1))].astype(np.int64),
                   np.nonzero(nnz)[1].astype(np.int64), np.ascontiguousarray(Dt[nnz]))
        self.nrow = Call.shape[0]
        self.nz = H.shape[0]

    def maps(self, act: np.ndarray, side: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(X, Lam): the KKT solution of the active rows ``act`` of [A; C] (act[0] = 0, the
        equality; side +1 upper, -1 lower) as maps of (theta, penalty scale): X is nz x (p + 1),
        Lam k x (p + 1), the last columns the derivatives with respect to the penalty scale.
        None when the set is too ill-conditioned for the range-space method."""
        q = self.Gx.shape[1]
        X = np.empty((self.nz, q))
        Lam = np.empty((len(act), q))
        L = np.zeros((len(act), len(act)))
        ok = kkt_kernel(self.kkt, act, side, self.pivot_tol, X, Lam, L, False)
        return (X, Lam) if ok else None

    def walk(self, act: np.ndarray, side: np.ndarray, th0: np.ndarray, th: np.ndarray,
             max_steps: int, L0: np.ndarray | None = None,
             ) -> tuple[int, np.ndarray, np.ndarray, int, np.ndarray]:
        """The optimal active set at th, followed from the active set (act, side) optimal at
        th0 (as :meth:`maps`) along the segment from th0 to th (:func:`walk_kernel`; L0: the
        Cholesky factor of M[act, act] when known).

        Returns (status, act, side, steps, L); act and side are the result when status is
        ``WALK_OK``, L[:k, :k] the Cholesky factor of their M[act, act] (lower triangle; k =
        len(act)).
        """
        status, a, s, steps, L = walk_kernel(self.M, self.Dt, self.lfin, self.ufin,
                                             self.mult_unit, self.nz, act, side, th0, th,
                                             max_steps, self.pivot_tol,
                                             np.zeros((0, 0)) if L0 is None else L0,
                                             0 if L0 is None else len(act))
        return int(status), a, s, int(steps), L
