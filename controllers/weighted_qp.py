"""QP (11) on one interval grid, rescaled: its data, the check of a solution, the certificate.

Problem (11) over z = (u, s, w), u = (a_1..a_{K-1}) (acceleration parameterisation (15)/(16),
:mod:`lexbus.controllers.motion`), s = (s_1..s_{K-1}), w = (w_1..w_K)::

    minimise  sum_k (w_k + alpha)^2 + (s_k + beta)^2
                    + gamma^(K-k+1/2) (v_{k-1/2} - v_des)^2 + gamma^(K-k) (v_k - v_des)^2
    s.t.      |a_k| <= a_max, |a_k| <= a_c + s_k          (k = 1..K-1)
              0 <= v_{k/2} <= v_max                        (k = 1..2K-1)
              x_k <= x_obs,k + w_k                         (k = 1..K)
              w, s >= 0,   v_K = 0,   a_K = 0 (eliminated)

with alpha = beta = 5e7, gamma = 1.5 (``BusParams``) and K = N (or N + 1 with the closed loop's
shorter first interval, whose K replaces N in the exponents); bound to an env, the vehicle's
acceleration limits tighten |a_k| <= a_max and its jerk limit adds |a_{k+1} - a_k| <= j h_k.
Up to the constant sum alpha^2 + beta^2 the objective is Q(z) + 2 (alpha sum w + beta sum s)
with the well-scaled quadratic Q = |w|^2 + |s|^2 + speed terms: 1/2 z'Hz + f'z with H positive
definite (v_1..v_{K-1} determine u; s, w enter squared).

Layout (DAQP's): every variable has a simple bound (u in [a_lo, a_hi], s >= 0, w >= 0), then
the general rows: v_K = 0 (an equality), the speed bounds (5), the comfort rows a_k - s_k <= a_c,
a_k + s_k >= -a_c, the obstacle rows x_k - w_k <= x_obs,k and the jerk rows. All bounds and f
are affine in theta = (v_0, a_0, v_des, x_obs,1..K, 1) (a missing obstacle is a bound no plan
can reach, :attr:`WeightedQP.far`; a missing side of a row is +-``NO_BOUND``), so the vectors
of a plan are one matrix-vector product (:meth:`WeightedQP.vectors`).

Rescaling (why it is exact)
---------------------------
The linear terms 2 alpha w, 2 beta s are 1e8 while Q's gradient is ~1e2..1e4, and no diagonal
scaling of variables, rows or objective changes that ratio: the optimal multipliers of the
comfort / obstacle rows are ~2 alpha and must cancel to the 1e-8 relative level in the
stationarity condition, which is why a naive rescaling (dividing the objective by alpha) still
loses ~1e-2. Instead the QP that is solved has the penalty weights divided by a common factor c:
alpha' = alpha / c, beta' = beta / c, with alpha' = ``penalty`` (1e5 by default). Write the
penalty scale t for f(t) = f_Q + t d, d = (0, 2 beta', 2 alpha'): the solved QP is t = 1, (11)
is t_11 = alpha / alpha'.

Why the minimiser does not change: write L(z) = alpha sum w + beta sum s, P for the feasible
polyhedron and L* = min_P L. Q is strictly convex, so min {Q : z in P, L(z) <= L*} has a unique
solution z*, and since the constraints are linear it has a Lagrange multiplier mu* >= 0 for
L <= L*. For every rho >= mu* and z in P, Q(z) + rho L(z) >= Q(z) + mu* (L(z) - L*) + rho L*
>= Q(z*) + rho L* (the first step uses L(z) >= L*, the second that z* minimises the Lagrangian
over P). So z* is the unique minimiser of Q + rho L for *every* rho >= mu*: (11) is rho = 2 and
the solved QP is rho = 2/c, with the same minimiser whenever 2/c >= mu* (the exact-penalty
threshold, the marginal value of the speed terms per unit of sum w + sum s, bounded by about
2 (sum of the gamma weights) v_max ~ 1e4; alpha' = 1e5 keeps a margin of ~20 while the QP's
multipliers drop from 1e8 to 2e5).

Check and certificate
---------------------
A solver's result (z, lambda) is never taken on trust: :meth:`WeightedQP.kkt_ok` checks the KKT
conditions of the rescaled QP from the problem's own data: every row within its bounds,
lambda_i > 0 only on a met upper bound and < 0 only on a met lower one (complementarity), and
the stationarity H z + f + [I; A]' lambda = 0.

The margin is not universal (at a few closed-loop states the minimiser at alpha' = 1e5..1e6
differs from the one at alpha >= 1e7), so each plan is certified for (11) itself
(:class:`PenaltyCertificate`): with W the rows of nonzero multipliers (sides sigma_i = sign
lambda_i; the equality free) and E their matrix, the KKT solution of that active set does not
move with t (dz/dt = 0) exactly when d = -E' delta for some delta (the multipliers'
derivative). Then H z + f(t) + E'(lambda + (t - 1) delta) = 0 for every t, so z is the
minimiser at t_11 when sigma_i (lambda_i + (t_11 - 1) delta_i) >= 0 on W, and for every t >= 1
when sigma_i delta_i >= 0 (a property of the active set alone, cached per grid). At a
degenerate vertex (more rows met than W holds) the same KKT conditions at t_11 are tested over
every row met at z, a non-negative least-squares problem. A plan that fails both is the
rescaled QP's minimiser but not certified: status ``"inaccurate"``.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy.linalg import lapack
from scipy.optimize import nnls

from lexbus.bus_env.params import BusParams
from lexbus.controllers.motion import AffineMotion
from lexbus.controllers.plan import Plan

#: The value of a missing bound (DAQP reads |b| >= 1e30 as none); finite, so that the checks'
#: products stay finite (0 * NO_BOUND = 0).
NO_BOUND = 1e30

#: DAQP's ``sense`` flag of an equality row.
EQUALITY = 5

_MISSING = object()


class WeightedQP:
    """The rescaled QP (11) on one interval grid (module docstring): matrices, vectors from
    theta, the KKT check, the plan of a solution.

    Attributes:
        H (nz x nz), A_all (m x nz, the identity of the simple bounds on top, then the general
            rows ``A``), sense (DAQP's flags, the equality marked), hard (rows whose bounds are
            hard constraints of (11)), n (= K - 1), nz, m, p (len(theta)).
    """

    def __init__(self, intervals: np.ndarray, params: BusParams,
                 accel_bounds: tuple[float, float] | None, max_jerk: float | None,
                 penalty: float) -> None:
        self.params = params
        self.motion = mo = AffineMotion.build(intervals)
        K = mo.K
        self.K, self.n, self.nz, self.p = K, K - 1, 3 * K - 2, K + 4
        self.alpha_s = penalty
        self.beta_s = penalty * params.beta / params.alpha
        self.t_11 = params.alpha / penalty  # (11)'s penalty scale
        #: a position bound no plan can reach: "no obstacle" (keeps theta finite)
        self.far = 10.0 * params.max_speed * mo.times[-1] + 1e3
        self.H, G = self._objective()
        #: d f / d t (the penalty scale)
        self.dg = G[:, -1] * (np.arange(self.nz) >= self.n)
        self.A_all, L, U, kinds = self._rows(accel_bounds, max_jerk)
        nz, m = self.nz, len(kinds)
        self.m = m
        self.A = self.A_all[nz:]
        self.kinds = np.array(kinds)
        self.hard = ~np.isin(self.kinds, ("comfort", "obstacle"))
        self.eq_row = nz  # index of v_K = 0 in A_all
        self.sense = np.zeros(m, dtype=np.int32)
        self.sense[self.eq_row] = EQUALITY
        # All vectors with one product: [blower; bupper; -blower; f] = D theta; its part
        # [bupper; -blower] bounds [A_all; -A_all] z (the check).
        self.D = np.vstack([L, U, -L, G])
        self.n_data = nz + 3 * m
        self._rows2 = np.vstack([self.A_all, -self.A_all])
        self._stat = np.hstack([self.H, self.A_all.T, np.eye(nz)])  # [H A_all' I] [z; lambda; f]
        self._zlf = np.empty(2 * nz + m)  # work space of the check
        self._lam2 = np.empty(2 * m)
        #: the scale of f (its penalty entries 2 alpha', 2 beta'; the speed terms' are smaller)
        self.f_scale = 1.0 + 2.0 * max(self.alpha_s, self.beta_s)
        # Plan maps, stacked: [accel; speed; position; mid_speed] = P [u; v0; a0].
        maps = (mo.accel, mo.speed, mo.position, mo.mid_speed)
        self._P = np.hstack([np.vstack([q[0] for q in maps]),
                             np.vstack([np.column_stack(q[1:]) for q in maps])])
        self._ua = np.empty(self.n + 2)
        self.plan_sl = np.cumsum([0, K + 1, K + 1, K + 1, K])

    def _objective(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, G) of 1/2 z'Hz + f'z, f = G theta: the speed terms over the 2K half-point
        speeds, |s|^2 + |w|^2 and the linear penalties 2 beta' s, 2 alpha' w."""
        mo, params, K, n, nz = self.motion, self.params, self.K, self.n, self.nz
        rows, cv, ca, wts = [], [], [], []
        for k in range(1, K + 1):
            rows += [mo.mid_speed[0][k - 1], mo.speed[0][k]]
            cv += [mo.mid_speed[1][k - 1], mo.speed[1][k]]
            ca += [mo.mid_speed[2][k - 1], mo.speed[2][k]]
            wts += [params.gamma ** (K - k + 0.5), params.gamma ** (K - k)]
        R, Rv, Ra, Wt = np.array(rows), np.array(cv), np.array(ca), np.array(wts)
        H = np.zeros((nz, nz))
        H[:n, :n] = 2.0 * R.T @ (Wt[:, None] * R)
        H[n:, n:] = 2.0 * np.eye(nz - n)
        G = np.zeros((nz, self.p))
        G[:n, 0] = 2.0 * R.T @ (Wt * Rv)
        G[:n, 1] = 2.0 * R.T @ (Wt * Ra)
        G[:n, 2] = -2.0 * R.T @ Wt
        G[n : 2 * n, -1] = 2.0 * self.beta_s
        G[2 * n :, -1] = 2.0 * self.alpha_s
        return 0.5 * (H + H.T), G

    def _rows(self, accel_bounds: tuple[float, float] | None, max_jerk: float | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """(A_all, L, U, kinds): the rows in DAQP's layout (module docstring), block by block,
        with their bounds blower = L theta, bupper = U theta (+-NO_BOUND where none)."""
        mo, params, K, n, nz, p = self.motion, self.params, self.K, self.n, self.nz, self.p
        lo_a, hi_a = -params.safety_accel, params.safety_accel
        if accel_bounds is not None:
            lo_a, hi_a = max(lo_a, accel_bounds[0]), min(hi_a, accel_bounds[1])
        blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray, str]] = []

        def bounds(rows: int, v0: np.ndarray | float = 0.0, a0: np.ndarray | float = 0.0,
                   const: np.ndarray | float = 0.0) -> np.ndarray:
            """Bounds of a block: rows x p, entries on theta's v0, a0 and 1 columns."""
            b = np.zeros((rows, p))
            b[:, 0], b[:, 1], b[:, -1] = v0, a0, const
            return b

        def add(C: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None, kind: str) -> None:
            r = C.shape[0]
            blocks.append((C, bounds(r, const=-NO_BOUND) if lo is None else lo,
                           bounds(r, const=NO_BOUND) if hi is None else hi, kind))

        def on_u(Q: np.ndarray) -> np.ndarray:
            C = np.zeros((Q.shape[0], nz))
            C[:, :n] = Q
            return C

        eye_n, eye_k = np.eye(n), np.eye(K)
        # simple bounds: |a_k| <= a_max (and the env's limits), s, w >= 0
        add(np.eye(nz)[:n], bounds(n, const=lo_a), bounds(n, const=hi_a), "accel")
        add(np.eye(nz)[n:], bounds(nz - n), None, "slack")
        V, Vv, Va = (q[K : K + 1] for q in mo.speed)  # v_K = 0
        add(on_u(V), bounds(1, -Vv, -Va), bounds(1, -Vv, -Va), "terminal")
        # (5) at the boundaries k = 1..K-1, then at mid-interval
        for Q, qv, qa in ((q[1:K] for q in mo.speed), mo.mid_speed):
            add(on_u(Q), bounds(len(qv), -qv, -qa),
                bounds(len(qv), -qv, -qa, params.max_speed), "speed")
        a_c = params.comfort_accel
        add(np.hstack([eye_n, -eye_n, np.zeros((n, K))]), None, bounds(n, const=a_c),
            "comfort")  # a_k - s_k <= a_c
        add(np.hstack([eye_n, eye_n, np.zeros((n, K))]), bounds(n, const=-a_c), None,
            "comfort")  # a_k + s_k >= -a_c
        X, Xv, Xa = (q[1:] for q in mo.position)  # x_k - w_k <= x_obs,k
        hi = bounds(K, -Xv, -Xa)
        hi[:, 3 : 3 + K] = eye_k
        add(np.hstack([X, np.zeros((K, n)), -eye_k]), None, hi, "obstacle")
        if max_jerk is not None:  # |a_{k+1} - a_k| <= j_max h_k, as LexMPC bound to an env
            Aq, _, Aa = mo.accel
            jh = max_jerk * mo.intervals
            add(on_u(Aq[1:] - Aq[:-1]), bounds(K, 0.0, Aa[:-1] - Aa[1:], -jh),
                bounds(K, 0.0, Aa[:-1] - Aa[1:], jh), "jerk")
        kinds = [kind for C, _, _, kind in blocks for _ in range(C.shape[0])]
        return (np.vstack([b[0] for b in blocks]), np.vstack([b[1] for b in blocks]),
                np.vstack([b[2] for b in blocks]), kinds)

    # ------------------------------------------------------------------ data
    def theta(self, v0: float, a0: float, vdes: float, x_obs: np.ndarray) -> np.ndarray:
        """theta = (v_0, a_0, v_des, x_obs,1..K (capped at :attr:`far`), 1)."""
        th = np.empty(self.p)
        th[0], th[1], th[2], th[-1] = v0, a0, vdes, 1.0
        np.minimum(x_obs, self.far, out=th[3:-1])
        return th

    def fill(self, th: np.ndarray, data: np.ndarray) -> None:
        """Write the vectors at theta into data (length ``n_data``, :meth:`split`)."""
        np.dot(self.D, th, out=data)

    def split(self, data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f, bupper, blower): views of data filled by :meth:`fill`."""
        m = self.m
        return data[3 * m :], data[m : 2 * m], data[:m]

    def vectors(self, th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f, bupper, blower) at theta."""
        data = np.empty(self.n_data)
        self.fill(th, data)
        return self.split(data)

    # ------------------------------------------------------------------ check
    def kkt_ok(self, z: np.ndarray, lam: np.ndarray, data: np.ndarray, primal_tol: float,
               dual_tol: float) -> bool:
        """The KKT conditions of the rescaled QP at (z, lambda), from the problem's data
        (vectors ``data``, :meth:`fill`).

        Every row within primal_tol of its bounds (m, m/s, m/s^2); the stationarity residual
        |H z + f + A_all' lambda|_2 at most dual_tol ``f_scale``; the multipliers' signs and
        complementarity in one sum, sum_i lambda_i+ (bupper_i - row_i) + lambda_i- (blower_i
        - row_i) <= primal_tol ``f_scale`` (lambda+- the positive / negative parts: every
        term >= -primal_tol |lambda_i| on a feasible z, and a multiplier on a missing bound
        makes it ~NO_BOUND).
        """
        nz, m = self.nz, self.m
        viol = self._rows2 @ z
        viol -= data[m : 3 * m]  # [row - bupper; blower - row]
        if not viol.max() <= primal_tol:
            return False
        zlf = self._zlf
        zlf[:nz] = z
        zlf[nz : nz + m] = lam
        zlf[nz + m :] = data[3 * m :]
        stat = self._stat @ zlf  # H z + A_all' lambda + f
        scale = self.f_scale
        if not float(stat @ stat) <= (dual_tol * scale) ** 2:
            return False
        lam2 = self._lam2
        lam2[:m] = lam
        np.negative(lam, out=lam2[m:])
        np.maximum(lam2, 0.0, out=lam2)  # [lambda+; -lambda-]
        return -float(lam2 @ viol) <= primal_tol * scale

    def hard_ok(self, z: np.ndarray, data: np.ndarray, tol: float) -> bool:
        """The hard constraints of (11) (simple bounds, v_K = 0, speeds, jerk) within tol
        (vectors ``data``)."""
        f, bu, bl = self.split(data)
        r = self.A_all[self.hard] @ z
        return bool(np.all(r <= bu[self.hard] + tol) and np.all(r >= bl[self.hard] - tol))

    # ------------------------------------------------------------------ plan
    def to_plan(self, z: np.ndarray, v0: float, a0: float, x_obs: np.ndarray, status: str,
                t0: float) -> Plan:
        """The plan of a solution z (``solve_time`` from perf_counter t0; x_obs is kept, not
        copied)."""
        n = self.n
        ua = self._ua
        ua[:n] = z[:n]
        ua[n], ua[n + 1] = v0, a0
        allv = self._P @ ua
        i = self.plan_sl
        accel, speed = allv[i[0] : i[1]], allv[i[1] : i[2]]
        pos, mid = allv[i[2] : i[3]], allv[i[3] : i[4]]
        return Plan.from_trajectory(self.motion.times.copy(), accel, speed, pos, mid, x_obs,
                                    self.params.comfort_accel, status, t0, "weighted", {})


class PenaltyCertificate:
    """Whether a minimiser of the rescaled QP is (11)'s own (module docstring, "Check and
    certificate").

    First the derivative test of the multipliers' active set W (cached per W); when it fails
    (a degenerate vertex: more rows are met than W holds), the KKT conditions at (11)'s scale
    over every row met at z: some multipliers of the right signs on those rows with
    H z + f(t_11) + E' lambda_11 = 0. Written as lambda_11 = lambda + (t_11 - 1) 2 alpha' delta,
    that is E' delta = -d / (2 alpha') with sigma_i delta_i >= -|lambda_i| / (2 alpha' (t_11 - 1)),
    a non-negative least-squares problem in y_i = sigma_i delta_i + |lambda_i| / (2 alpha'
    (t_11 - 1)) (the equality's multiplier free), which is well scaled (|d| / (2 alpha') = 1).

    Args:
        qp: the grid's QP.
        capacity: active sets remembered (least recently used forgotten).
        tol: sign tolerance on the multipliers' derivatives, in units of 2 alpha', and the
            residual accepted in E' delta = -d / (2 alpha').
        active_tol: a row is met at z when within this of a bound (m, m/s, m/s^2).
    """

    def __init__(self, qp: WeightedQP, capacity: int = 256, tol: float = 1e-9,
                 active_tol: float = 1e-8) -> None:
        self.qp = qp
        self.capacity = capacity
        self.tol = tol
        self.active_tol = active_tol
        self.unit = 2.0 * qp.alpha_s
        self._d = qp.dg / self.unit
        self._ineq = np.ones(qp.m, dtype=bool)
        self._ineq[qp.eq_row] = False
        #: active-set key -> None (dz/dt != 0), True (sigma delta >= 0: every t >= 1) or
        #: (rows, sigma delta) (to be checked at t_11 with the plan's multipliers)
        self._cache: OrderedDict[bytes, object] = OrderedDict()
        self.degenerate_tests = 0  # plans that needed the test over every row met

    def __len__(self) -> int:
        return len(self._cache)

    def _derivative(self, rows: np.ndarray, sigma: np.ndarray) -> object:
        """The cached entry of an active set (:attr:`_cache`): delta from E' delta = -d /
        (2 alpha') (E has independent rows, DAQP's working set: solved directly when square,
        else by the normal equations E E' delta = -E d / (2 alpha'); least squares when
        singular), dz/dt = 0 when its residual vanishes."""
        E = self.qp.A_all[rows]
        d = self._d
        if len(rows) == len(d):
            delta, info = lapack.dgesv(E.T, -d)[2:]
        else:
            delta, info = lapack.dposv(E @ E.T, -(E @ d))[1:]
        if info != 0 or not float(np.abs(E.T @ delta + d).max()) <= self.tol:
            delta = np.linalg.lstsq(E.T, -d, rcond=None)[0]
            if not float(np.abs(E.T @ delta + d).max()) <= self.tol:
                return None  # the KKT point of this active set moves with t
        sd = sigma * delta
        ineq = self._ineq[rows]
        if np.all(sd[ineq] >= -self.tol):
            return True
        return rows[ineq], sd[ineq]

    def certified(self, lam: np.ndarray, z: np.ndarray, data: np.ndarray) -> bool:
        """Whether z, the minimiser of the rescaled QP with multipliers lam (layout of
        ``A_all``; vectors ``data``), is the minimiser of (11)."""
        sign = np.sign(lam)
        key = sign.tobytes()
        entry = self._cache.get(key, _MISSING)
        if entry is _MISSING:
            sign[self.qp.eq_row] = 1.0  # the equality: always in the active set
            rows = np.flatnonzero(sign)
            entry = self._derivative(rows, sign[rows])
            self._cache[key] = entry
            if len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        if entry is True:
            return True
        t1 = self.qp.t_11 - 1.0
        if entry is not None:
            rows, sd = entry  # type: ignore[misc]
            if np.all(np.abs(lam[rows]) / self.unit + t1 * sd >= -self.tol * t1):
                return True
        return self._degenerate(lam, z, data)

    def _degenerate(self, lam: np.ndarray, z: np.ndarray, data: np.ndarray) -> bool:
        """The KKT test at t_11 over every row met at z (class docstring)."""
        self.degenerate_tests += 1
        qp = self.qp
        _, bu, bl = qp.split(data)
        r = qp.A_all @ z
        upper = (bu - r <= self.active_tol) & self._ineq
        lower = (r - bl <= self.active_tol) & self._ineq
        eq = qp.A_all[qp.eq_row]
        M = np.column_stack([qp.A_all[upper].T, -qp.A_all[lower].T, eq, -eq])
        t1 = qp.t_11 - 1.0
        rhs = -self._d + qp.A_all.T @ lam / (self.unit * t1)
        y, _ = nnls(M, rhs, maxiter=20 * M.shape[1])
        return bool(float(np.abs(M @ y - rhs).max()) <= self.tol)
