"""Exact polishing of an approximate solution of QP (11) by the primal active-set method.

:class:`controllers.weighted.WeightedMPC` solves the rescaled QP (11) with proxsuite. On the
states a closed loop visits most (at rest at a stop line, creeping to it, short first
intervals) proxsuite's augmented-Lagrangian iterations converge slowly: thousands of inner
iterations (0.1-1.5 s) for eps_abs = 1e-8, because the multipliers of the comfort / obstacle
rows are ~2 alpha' = 2e5 and the speed rows v_{k/2} >= 0 are degenerate (at rest all 2K - 1 of
them are active with K - 1 free accelerations). A few of its iterations still identify most of
the active set, so its result, with a bounded iteration budget, is the warm start of
:func:`controllers.active_set.solve_active_set`, which ends at an exact vertex/face.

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
  :mod:`controllers.weighted`) its minimiser has tau = 0 and is the minimiser of (11) when the
  hard set is feasible; tau > 0 at the end means an infeasible hard set (or a penalty too
  small), and the caller falls back.

The final working set (mapped back to the rows of (11)) is the active set whose KKT system
the caller solves exactly and verifies (:meth:`controllers.weighted._WeightedQP._region`).
"""

from __future__ import annotations

import numpy as np

from controllers.active_set import solve_active_set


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
