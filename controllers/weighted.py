"""The paper's single weighted QP (11), solved with proxsuite's dense QP: :class:`WeightedMPC`.

Problem (11) over z = (u, s, w), u = (a_1..a_{K-1}) (acceleration parameterisation (15)/(16),
:mod:`lexbus.controllers.motion`), s = (s_1..s_{K-1}), w = (w_1..w_K)::

    minimise  sum_k (w_k + alpha)^2 + (s_k + beta)^2
                    + gamma^(K-k+1/2) (v_{k-1/2} - v_des)^2 + gamma^(K-k) (v_k - v_des)^2
    s.t.      |a_k| <= a_max, |a_k| <= a_c + s_k          (k = 1..K-1)
              0 <= v_{k/2} <= v_max                        (k = 1..2K-1)
              x_k <= x_obs,k + w_k                         (k = 1..K)
              w, s >= 0,   v_K = 0,   a_K = 0 (eliminated)

with alpha = beta = 5e7, gamma = 1.5 (``BusParams``) and K = N (or N + 1 with the closed loop's
shorter first interval, whose K replaces N in the exponents). Up to the constant sum alpha^2 +
beta^2, the objective is Q(z) + 2 (alpha sum w + beta sum s) with the well-scaled quadratic
Q = |w|^2 + |s|^2 + speed terms.

Rescaling (why it is exact)
---------------------------
The linear terms 2 alpha w, 2 beta s are 1e8 while Q's gradient is ~1e2..1e4, and no diagonal
scaling of variables, rows or objective changes that ratio: the optimal multipliers of the
comfort / obstacle rows are ~2 alpha and must cancel to the 1e-8 relative level in the
stationarity condition, which is why a naive rescaling (dividing the objective by alpha) still
loses ~1e-2. Instead the QP that is solved has the penalty weights divided by a common factor c:
alpha' = alpha / c, beta' = beta / c, with alpha' = ``WeightedSettings.penalty`` = 1e5.

Why the minimiser does not change: write L(z) = alpha sum w + beta sum s, P for the feasible
polyhedron and L* = min_P L. Q is strictly convex (v_1..v_{K-1} determine u; s, w enter
squared), so min {Q : z in P, L(z) <= L*} has a unique solution z*, and since the constraints
are linear it has a Lagrange multiplier mu* >= 0 for L <= L*. For every rho >= mu* and z in P,
Q(z) + rho L(z) >= Q(z) + mu* (L(z) - L*) + rho L* >= Q(z*) + rho L* (the first step uses
L(z) >= L*, the second that z* minimises the Lagrangian over P). So z* is the unique minimiser
of Q + rho L for *every* rho >= mu*: (11) is rho = 2 and the solved QP is rho = 2/c, with the
same minimiser whenever 2/c >= mu* (the exact-penalty threshold). With alpha = beta, per unit of
sum w + sum s the penalty is 2 alpha = 1e8 in (11) and 2 alpha' = 2e5 in the solved QP, and the
threshold (the marginal value of the speed terms per unit of sum w + sum s) is bounded by about
2 (sum of the gamma weights) v_max ~ 1e4; measured: at most 1.1e4 over 300 random states on
grids of 12 and 13 intervals. So alpha' = 1e5 keeps a margin of ~20 while the QP's multipliers
drop from 1e8 to 2e5.

Certificate: this is checked per plan, not taken on trust. For the optimal active set of the
rescaled QP the derivative of the KKT solution with respect to the penalty scale (g moving along
(0, 2 beta', 2 alpha')) is computed: when it has dz = 0 and multiplier derivatives of the right
signs, the same z and active set stay optimal for every larger scale, in particular for the
paper's alpha = beta = 5e7, so z is the minimiser of (11) itself. A plan whose active set fails
this test is returned with status ``"inaccurate"``. (For a degenerate active set whose KKT
basis cannot be formed, the plan is verified for the rescaled QP and the margin above is
relied on.) For a plan found by the active-set polish (below) whose basis fails the derivative
test (a degenerate vertex), the active-set method is restarted from the plan with the paper's
alpha, beta: the scales at which a point is optimal form an interval (the KKT conditions are
linear in the scale and the multipliers), so a plan it does not move is certified. The margin
is not universal: at a few closed-loop states (e.g. v_0 = 2 m/s, 2 m from a stop line, first
interval 0.5 s) the minimiser at alpha' = 1e5..1e6 differs from the one at alpha >= 1e7
(0.32 m/s^2, Clarabel on (11) agrees); such plans are ``"inaccurate"``.

proxsuite, the critical regions and the region walk
---------------------------------------------------
proxsuite is the solver of (11) for everything the critical regions (below) cannot settle: the
first plan on a grid, misses whose region walk fails, infeasible hard sets; its results are
verified (and, if need be, finished exactly) here. One proxsuite ``dense.QP`` per interval grid
(and env limits) is built once (all bounds as general rows, so that every multiplier can be
warm-started); per solve only g, b, l, u are updated. All of them are affine in theta = (v_0,
a_0, v_des, x_obs,1..K, 1) (a missing obstacle is a bound no plan can reach), so they come from
one precomputed matrix-vector product. proxsuite's augmented-Lagrangian iterations cost ~40-60 us
each here with the primal-dual factorisation (``DenseBackend.PrimalDualLDLT``; the automatic
choice, the primal one, costs ~3x more on these problems) and a cold solve takes 30-100 of them
(1-5 ms) on random states but 10^3-10^4 (0.1-1.5 s, for eps_abs = 1e-8) on the states a closed
loop visits most (at rest at a stop line, creeping to it: degenerate speed rows, multipliers
~2e5), far above the 0.2 ms target.

So the solves are remembered as an exact explicit-MPC layer: after each solve, the optimal
active set (rows with nonzero multipliers, made linearly independent as by Gram-Schmidt)
defines a *critical region*: the KKT solution of that active set as an affine map of theta
(primal and multipliers), and the inequalities under which it is the minimiser: every finite
bound of every row met (hard and soft rows alike; the equality v_K = 0 too, which the KKT
system imposes up to round-off) and every active multiplier of the right sign (in units of
(1 + 2 alpha') / 1000, ~200, so that ``region_tol`` = 1e-9 accepts a wrong sign of at most
2e-7: relative to the penalty, multipliers of ~1e-6, a bus at rest asked for v_des ~ 0, would
go unchecked). Stationarity and complementarity hold by construction of the map (inactive
rows carry no multiplier), and the QP is strictly convex, so at a theta where all of those
inequalities hold to ``region_tol`` the map's value is the minimiser itself: such a *region
hit* returns it without calling any solver (a proxsuite solve warm-started there used to
confirm it in 0 iterations, ~0.1 ms; the regions' rows already check everything that
confirmation and the hard-constraint check covered, the latter to 1e-5 where the rows hold to
1e-9). A hit's status is the region's certificate (above): ``"optimal"`` or ``"inaccurate"``.
Up to ``max_regions`` regions are cached per grid (least recently used evicted); one scan of
all of them picks the least violated region, whose full check decides (:class:`_Regions`).

The maps come from the range-space form of the KKT system (H is positive definite: M = [A; C]
H^-1 [A; C]^T is formed once per grid, an active set costs the Cholesky factor of its k x k
block and one step of iterative refinement, :class:`lexbus.controllers.weighted_polish.RegionWalk`;
its residuals are ~1e-16 relative, those of the LU of the full KKT matrix used before ~1e-11),
compiled with the check at theta and the storage of the region (:func:`_region_kernel`); a set
too ill-conditioned for it (a relative Cholesky pivot below 1e-10) gets the LU.

A miss (no region contains theta) is first given to the *region walk*, a parametric
active-set method (qpOASES' online active-set strategy): from the active set of the least
violated region, optimal at the theta_0 it was made at, it follows the segment theta_0 ->
theta, changing the active set at each facet crossed (a slack reaching zero: its row joins; a
multiplier reaching zero: its row leaves; a row that depends on the active ones replaces the
one whose multiplier reaches zero first; least index among ties), up to ``walk_max_steps``
changes. Its final active set goes through the same region computation and check at theta as
every solver result (slacks to 1e-9, multipliers to 2e-8) and is cached; a plan whose basis
fails the certificate is certified as the polish's are (the active-set method at the paper's
alpha must not move it). The walk starts from the region's stored Cholesky factor of its
M[a, a] (no refactoring) and costs ~12-20 us plus ~3.5-5 us per change (compiled,
:func:`lexbus.controllers.weighted_polish.walk_kernel`), the whole miss ~0.1-0.3 ms instead of 1-4
ms.

Seeded regions
--------------
A miss walks from the least violated cached region, and the walk is long when that region is
far: the first misses on a new grid, when the only region is that of the first plan, took
20-38 changes. So when a grid's QP is built, the regions of a fixed grid of canonical braking
states are cached first (``WeightedSettings.seed_regions``, :meth:`_WeightedQP.seed_states`:
5 speeds x cruising or comfortable braking x no obstacle or one at 8 distances, all derived
from ``BusParams``; 90 states, ~47 distinct regions on the paper's grid, ~10-20 ms per grid,
solved as any plan is). Measured over 6 x 1000 states of ``python -m lexbus.evaluation.perf mpc``:
misses per 1000 plans 63 -> 26, walks of more than 10 changes 9 -> 1.7. The seeds are
ordinary cache entries (least recently used ones are evicted), so the steady state is
unchanged.

When the walk fails (a start too ill-conditioned, a dependent row with nothing to replace, the
step bound, a result that fails the check), proxsuite's vectors are updated and it starts from
the least violated region's primal-dual solution, then cold, each with a bounded budget
(``max_iter`` x ``max_iter_in``, <= 200 iterations); each result is verified here: the KKT
system of the active set its multipliers indicate must reproduce it to 1e-9 and meet every
optimality condition (its region is cached). Otherwise the result is polished exactly by the
primal active-set method of :mod:`lexbus.controllers.active_set`
(:mod:`lexbus.controllers.weighted_polish`: projection onto the hinted hard rows, an elastic
variable for what remains, so any iterate is a valid start), whose working set defines the region
that is cached. Only when that fails without proving the hard set infeasible does proxsuite
continue from its previous result with ``long_max_iter`` x ``long_max_iter_in`` iterations, and its
result is checked as before (KKT system to ``feasibility_tol``, or stationarity and complementarity
residuals directly). proxsuite's own status is never trusted and its infeasibility detection is
switched off (it flags feasible problems of this family).

Measured on this 2-core machine (shared with other jobs; its speed varies ~1.6x): ``python -m
evaluation.perf mpc`` (3 runs of 1000 random states, each a fresh controller): median
0.036-0.07 ms per plan (a hit: the region scan ~17 us, the plan ~13 us, the rest glue). The
misses (~3 % after seeding, 6.3 % before; first visits of regions) were proxsuite from the
nearest region (~1.4 ms) or proxsuite + polish (2-4 ms), p99 2.1-3.2 ms (55-60x the median);
the region walk settles all of them, ~0.1-0.3 ms in the benchmark (the kernel's data is out
of the CPU caches after the hits in between: ~1.5x its cost when timed back to back, and the
region's storage ~20 us). p99 / median of all calls: 3.4-4.6 over 10 invocations (each run's
own 3.3-4.6, none of 30 above 5; 3.6-4.8 with the first 60 seeds, 2 of 42 runs above 5);
before the seeded regions 4.0-6.4 over single runs (under 5 in about half of the
same-process A/B runs). What is left in the tail: walks of
15-30 changes from a far region (~5 per 1000 plans; no cheap choice of start shortens them:
restarting from a second candidate after a few changes measured worse) and the fixed cost of
any miss (~3x a hit: the walk's start, the region's maps and rows, their storage).
In closed loop (``lexbus bench --controllers weighted-mpc --episodes 12``, 7 suites) the
decision time has median 0.03-0.04 ms (most decisions follow the previous plan) and p99
0.43-0.73 ms per suite (0.57-1.43 before the seeded regions, same episodes): what remains
above that are walks that fail (proxsuite as before).

Failures
--------
If no attempt gives a finite result meeting the hard constraints (|a| <= a_max, speed bounds,
v_K = 0) within ``feasibility_tol``, the plan is :class:`lexbus.controllers.mpc.LexMPC`
``"strict"``'s
(10), which has the same hard set and returns the least-violating plan when it is infeasible:
status ``"infeasible"`` (hard set infeasible, e.g. an initial deceleration the bound v >= 0
cannot absorb) or ``"fallback"`` (proxsuite failed on a feasible problem). A result that meets
the hard constraints but could not be verified optimal has status ``"inaccurate"``.
``plan.policy`` is ``"weighted"`` in every case.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import proxsuite
from numba import njit

from lexbus.bus_env.params import BusParams
from lexbus.controllers.closed_loop import ClosedLoopMPC, LeadVehicle, _finite
from lexbus.controllers.motion import AffineMotion, interval_grid
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.plan import Plan
from lexbus.controllers.weighted_polish import (
    WALK_OK,
    ElasticPolish,
    RegionWalk,
    kkt_kernel,
    walk_kernel,
)

_PQP = proxsuite.proxqp

#: Region check results (:func:`_region_kernel`).
_REJECT, _ACCEPT, _ACCEPT_CACHE, _ILL_CONDITIONED = 0, 1, 2, 3


@njit(cache=True, error_model="numpy")
def _scan_insert(buf: np.ndarray, sizes: np.ndarray, starts: np.ndarray, count: int, r: int,
                 block: np.ndarray, const_tol: float) -> tuple[float, int]:
    """Region r's scan rows (:class:`_Regions`) from its rows ``block`` (n_check x p).

    The theta-dependent rows (some |coefficient| of theta's first p - 1 entries above
    const_tol) go, transposed, into columns [starts[r], starts[r] + sizes[r]) of buf; columns
    it does not need are filled with a row that never binds (0, .., 0, inf), so a region that
    replaces one with at least as many columns is written in place (the least recently used
    region of a full cache: no other region's columns move), and only a region that needs
    more moves the later regions' columns to make room. A region without any theta-dependent
    row gets one row that never binds. Updates sizes and starts (of regions 0..count - 1) and
    returns the minimum of the constant rows' values (inf: none) and the number of columns in
    use.
    """
    n_check, p = block.shape
    varies = np.zeros(n_check, dtype=np.bool_)
    nvar = 0
    cmin = np.inf
    for i in range(n_check):
        for c in range(p - 1):
            if abs(block[i, c]) > const_tol:
                varies[i] = True
                break
        if varies[i]:
            nvar += 1
        else:
            cmin = min(cmin, block[i, p - 1])
    start = 0
    for i in range(r):
        start += sizes[i]
    total = 0
    for i in range(count):
        total += sizes[i]
    end = start + sizes[r]
    new = max(nvar, 1, sizes[r])  # a region's columns never shrink
    shift = new - sizes[r]
    if shift > 0:
        for c in range(p):  # move the later regions' columns (rows of buf are contiguous)
            row = buf[c]
            for col in range(total - 1, end - 1, -1):
                row[col + shift] = row[col]
    rows = np.flatnonzero(varies)
    for c in range(p):  # row by row of buf: contiguous writes
        row = buf[c]
        for n in range(nvar):
            row[start + n] = block[rows[n], c]
        pad = np.inf if c == p - 1 else 0.0
        for n in range(nvar, new):
            row[start + n] = pad
    sizes[r] = new
    acc = 0
    for i in range(count):
        starts[i] = acc
        acc += sizes[i]
    return cmin, total + shift


@njit(cache=True, error_model="numpy")
def _region_kernel(kkt: tuple, pivot_tol: float, have_maps: bool, w_rows: np.ndarray,
                   w_sign: np.ndarray, X: np.ndarray, Lam: np.ndarray, act: np.ndarray,
                   side: np.ndarray, th: np.ndarray, zscale: float, mult_unit: float,
                   z: np.ndarray, slack_tol: float, mult_tol: float, W: np.ndarray,
                   exact: np.ndarray, store: tuple, r: int, count: int, const_tol: float,
                   L: np.ndarray, have_L: bool) -> tuple[int, bool, float, int]:
    """The region of an active set, its check at theta and its storage in the cache
    (:meth:`_WeightedQP._region_of`).

    act, side: the active rows of [A; C] (act[0] = 0, the equality) and their sides (+1
    upper, -1 lower). X (nz x (p + 1)), Lam (k x (p + 1)): the KKT maps of theta and, last
    column, their derivatives with respect to the penalty scale: given (have_maps) or
    computed here by :func:`lexbus.controllers.weighted_polish.kkt_kernel` from kkt (with the
    Cholesky factor of M[act, act] in L when have_L, else computed into L, work space of at
    least k x k; result ``_ILL_CONDITIONED`` when it declines).
    Writes the region's rows W (the primal rows: for row j = w_rows[i] of [A; C] with sign
    sigma = w_sign[i], sigma (row_j X - bound_j), the bound lo_j for sigma = +1 and up_j for
    -1; then sign * Lam[1:] / mult_unit) and exact = X theta. Returns (result, certified,
    const_min, total):
    ``_REJECT`` when a map is not finite, a primal row is below -slack_tol or a multiplier
    row below -mult_tol at theta, or exact is more than 1e-4 from z (z empty: not checked);
    else ``_ACCEPT_CACHE`` when every row holds to 1e-7 (then, when r >= 0, the region is
    written into slot r of the cache's arrays ``store`` = (W, X, Y, scan buffer, sizes,
    starts, theta_0, active sets, their sizes, certificates, constant minima, Cholesky
    factors and their sizes; :class:`_Regions`, which holds ``count`` regions with it) and
    its scan rows inserted), ``_ACCEPT`` otherwise. certified: dX = 0 and the multiplier
    derivatives of the right signs (module docstring). const_min, total:
    :func:`_scan_insert`'s (inf and 0 when nothing was stored).
    """
    if not have_maps and not kkt_kernel(kkt, act, side, pivot_tol, X, Lam, L, have_L):
        return _ILL_CONDITIONED, False, np.inf, 0
    nz, q = X.shape
    p = q - 1
    k = Lam.shape[0]
    ns = w_rows.shape[0]
    lo, up, Call = kkt[2], kkt[3], kkt[5]
    used = np.zeros(p, dtype=np.bool_)
    for i in range(nz):
        for c in range(q):
            v = X[i, c]
            if not math.isfinite(v):
                return _REJECT, False, np.inf, 0
            if c < p and v != 0.0:
                used[c] = True
    for i in range(k):
        for c in range(q):
            if not math.isfinite(Lam[i, c]):
                return _REJECT, False, np.inf, 0
    # W's primal rows from the columns of X that are not zero (the positions of obstacles
    # whose rows are inactive are).
    cols = np.flatnonzero(used)
    nc = cols.shape[0]
    Xc = np.empty((nz, nc))
    for i in range(nz):
        for cc in range(nc):
            Xc[i, cc] = X[i, cols[cc]]
    RXc = Call @ Xc  # the rows' values [A; C] X, once for both sides of a row
    for i in range(ns):
        j = w_rows[i]
        sg = w_sign[i]
        bound = lo[j] if sg > 0.0 else up[j]
        for c in range(p):
            W[i, c] = -sg * bound[c]
        for cc in range(nc):
            W[i, cols[cc]] += sg * RXc[j, cc]
    for i in range(1, k):
        f = side[i] / mult_unit
        for c in range(p):
            W[ns + i - 1, c] = f * Lam[i, c]
    exact[:] = np.ascontiguousarray(X[:, :p]) @ th  # as a region hit computes it
    wt = W @ th
    min_s, min_m = np.inf, 0.0
    for i in range(ns):
        min_s = min(min_s, wt[i])
    for i in range(ns, ns + k - 1):
        min_m = min(min_m, wt[i])
    if min_s < -slack_tol or min_m < -mult_tol:
        return _REJECT, False, np.inf, 0
    if z.shape[0] > 0:
        for i in range(nz):
            if abs(exact[i] - z[i]) > 1e-4:
                return _REJECT, False, np.inf, 0
    big, dmax = 0.0, 0.0
    for i in range(nz):
        big = max(big, abs(exact[i]))
        dmax = max(dmax, abs(X[i, p]))
    certified = dmax <= 1e-7 * (1.0 + big)
    for i in range(1, k):
        if side[i] * Lam[i, p] < -1e-9 * zscale:
            certified = False
    if min(min_s, min_m) < -1e-7:
        return _ACCEPT, certified, np.inf, 0
    if r < 0:
        return _ACCEPT_CACHE, certified, np.inf, 0
    W_all, X_all, Y_all, buf, sizes, starts, th0_all, act_all, side_all, nact, cert_all, \
        cmin_all, L_all, nL = store
    block = W_all[r]
    nw = ns + k - 1
    block[:nw] = W[:nw]
    block[nw:] = 0.0
    Xr = X_all[r]
    for i in range(nz):
        for c in range(p):
            Xr[i, c] = X[i, c]
    Yr = Y_all[r]
    Yr[:] = 0.0
    for i in range(k):
        for c in range(p):
            Yr[act[i], c] = Lam[i, c]
    cmin, total = _scan_insert(buf, sizes, starts, count, r, block, const_tol)
    # Where it was made, its active set and the factor of its M[act, act]: the region
    # walk's start (none from the LU: have_maps).
    th0_all[r] = th
    for i in range(k):
        act_all[r, i] = act[i]
        side_all[r, i] = side[i]
    nact[r] = k
    cert_all[r] = certified
    cmin_all[r] = cmin
    nL[r] = 0
    if not have_maps:
        Lr = L_all[r]
        for i in range(k):
            for j in range(i + 1):
                Lr[i, j] = L[i, j]
        nL[r] = k
    return _ACCEPT_CACHE, certified, cmin, total


@njit(cache=True, error_model="numpy")
def _walk_region_kernel(M: np.ndarray, Dt: tuple, lfin: np.ndarray, ufin: np.ndarray,
                        mult_unit: float, r0: int, th: np.ndarray, max_steps: int,
                        pivot_tol: float, kkt: tuple, w_rows: np.ndarray, w_sign: np.ndarray,
                        zscale: float, slack_tol: float, mult_tol: float, store: tuple, r: int,
                        count: int, const_tol: float) -> tuple:
    """The region walk (:func:`lexbus.controllers.weighted_polish.walk_kernel`) from cached region
    r0 (its theta_0, active set and Cholesky factor, from ``store``; r0 < 0: from the
    equality alone at th, a walk of no step) and, when it ends, its final active set's
    region and check at th (:func:`_region_kernel`, with the walk's Cholesky factor), in one
    call (:meth:`_WeightedQP._walk`).

    Returns (walk status, steps, act, side, result, certified, const_min, total, exact); the
    last five are :func:`_region_kernel`'s (result ``_REJECT`` when the walk failed).
    """
    nz, q = kkt[6].shape  # Z0: nz x (p + 1)
    p = q - 1
    th0_all, act_all, side_all, nact, L_all, nL = (store[6], store[7], store[8], store[9],
                                                   store[12], store[13])
    if r0 >= 0:
        k0 = nact[r0]
        act0, side0, th0 = act_all[r0, :k0], side_all[r0, :k0], th0_all[r0]
        L0, nL0 = L_all[r0], nL[r0]
    else:
        act0 = np.zeros(1, dtype=np.int64)
        side0 = np.zeros(1, dtype=np.int64)
        th0, L0, nL0 = th, np.empty((0, 0)), 0
    status, act, side, steps, L = walk_kernel(M, Dt, lfin, ufin, mult_unit, nz, act0, side0,
                                              th0, th, max_steps, pivot_tol, L0, nL0)
    k = act.shape[0]
    exact = np.empty(nz)
    if status != WALK_OK:
        return status, steps, act, side, _REJECT, False, np.inf, 0, exact
    X = np.empty((nz, q))
    Lam = np.empty((k, q))
    W = np.empty((w_rows.shape[0] + k - 1, p))
    # Runtime booleans (the maps are to be computed; the walk's factor is there), not the
    # literals False / True: those would compile _region_kernel and kkt_kernel a second time
    # for Literal[bool] arguments (~10 s at a first run).
    have_L = status == WALK_OK
    result, certified, cmin, total = _region_kernel(
        kkt, pivot_tol, not have_L, w_rows, w_sign, X, Lam, act, side, th, zscale, mult_unit,
        np.zeros(0), slack_tol, mult_tol, W, exact, store, r, count, const_tol, L, have_L)
    return status, steps, act, side, result, certified, cmin, total, exact


@dataclass(frozen=True)
class WeightedSettings:
    """Numerical settings of :class:`WeightedMPC`.

    Attributes:
        penalty: alpha' of the solved QP; beta' = penalty * beta / alpha (the common factor keeps
            the minimiser, see the module docstring). Must stay above the exact-penalty
            threshold (~1e4); each plan's active set is certified against it.
        eps_abs: proxsuite's absolute KKT accuracy.
        max_iter, max_iter_in: proxsuite's bounds on outer and inner iterations (a budget:
            the active-set polish finishes a truncated solve exactly).
        long_max_iter, long_max_iter_in: iteration bounds of the last attempt, after a polish
            that failed without proving the hard set infeasible; when it proved it, a primal
            residual above ``stall_residual`` (m/s, m/s^2) leaves it to the fallback at once.
        max_regions: critical regions (active sets) cached per interval grid (0: none).
        region_tol: a region contains theta when its inequalities hold to this (m, m/s,
            m/s^2; multipliers in units of (1 + 2 alpha') / 1000, module docstring).
        feasibility_tol: a result is accepted when it meets the hard constraints to this
            (m/s, m/s^2); otherwise the next attempt, finally the fallback, takes over.
        polish_max_iter: bound on the active-set changes of the exact polish.
        elastic: penalty of the polish's elastic variable, relative to 1 + 2 alpha' (it must
            exceed the sum of the hard rows' multipliers).
        walk_max_steps: bound on the active-set changes of the region walk that settles a
            region miss from the least violated cached region (0: no walk, every miss goes
            to proxsuite).
        seed_regions: when a grid's QP is built, cache the critical regions of the canonical
            braking states (:meth:`_WeightedQP.seed_states`, 90 states, ~10-20 ms per grid), so
            that the first misses walk from a nearby region instead of from the only one
            there is (module docstring, "Seeded regions").
    """

    penalty: float = 1.0e5
    eps_abs: float = 1e-8
    max_iter: int = 10
    max_iter_in: int = 20
    long_max_iter: int = 1500
    long_max_iter_in: int = 200
    stall_residual: float = 1e-3
    max_regions: int = 64
    region_tol: float = 1e-9
    feasibility_tol: float = 1e-5
    polish_max_iter: int = 200
    elastic: float = 1e5
    walk_max_steps: int = 40
    seed_regions: bool = True

    def __post_init__(self) -> None:
        for name in ("penalty", "eps_abs", "region_tol", "feasibility_tol", "stall_residual",
                     "elastic"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"WeightedSettings.{name} must be a positive number, got {value!r}"
                )
        for name in ("max_iter", "max_iter_in", "long_max_iter", "long_max_iter_in",
                     "max_regions", "polish_max_iter", "walk_max_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"WeightedSettings.{name} must be an int >= 0, got {value!r}")
        if min(self.max_iter, self.max_iter_in, self.long_max_iter, self.long_max_iter_in,
               self.polish_max_iter) < 1:
            raise ValueError("WeightedSettings iteration bounds must be >= 1")
        if not isinstance(self.seed_regions, bool):
            raise ValueError(
                f"WeightedSettings.seed_regions must be a bool, got {self.seed_regions!r}")


class _Regions:
    """Critical regions of one QP: affine solution maps and the inequalities where they hold.

    Region r holds for theta when ``W[r] @ theta >= -tol`` (every row). ``find`` picks one
    candidate by a scan of all regions and decides by the check of that candidate alone. The
    scan skips the rows that do not depend on theta (theta's last entry is 1: the rows of the
    active set, which vanish, the zero padding and constant rows are folded into one constant
    per region), so it holds only the theta-dependent rows, about half of them, transposed
    (one contiguous pass; float64, so that the scan's minima are the checks' own values up
    to round-off and the least violated region is the one picked). Each region also keeps
    the theta it was made at and its active set: the start of the region walk of a miss.
    """

    #: |coefficient| (per unit of theta) below which a row counts as constant for the scan.
    _CONST = 1e-12

    def __init__(self, capacity: int, n_check: int, nz: int, ndual: int, p: int) -> None:
        self.capacity = capacity
        self.n_check = n_check
        self.p = p
        self.count = 0
        # np.full, not np.zeros: the memory is written now, so that a region's first store
        # does not pay the page faults (~20 us per region).
        self.W = np.full((capacity, n_check, p), 0.0)  # checks, W[r] theta >= 0 inside
        self.X = np.full((capacity, nz, p), 0.0)
        self.Y = np.full((capacity, ndual, p), 0.0)
        self.certified = np.zeros(capacity, dtype=bool)
        self.last_hit = np.zeros(capacity, dtype=np.int64)
        # Where each region was made and its active set (rows of [A; C], row 0 the equality;
        # sides +1 upper, -1 lower, 0 the equality): the start of the region walk. nact = 0:
        # none stored.
        self.theta0 = np.zeros((capacity, p))
        self.act = np.zeros((capacity, nz), dtype=np.int64)
        self.side = np.zeros((capacity, nz), dtype=np.int64)
        self.nact = np.zeros(capacity, dtype=np.intp)
        # The Cholesky factor of each region's M[act, act] (RegionWalk), where the walk from it
        # starts; nL[r] = 0: none (the LU's regions).
        self.L = np.full((capacity, nz, nz), 0.0)
        self.nL = np.zeros(capacity, dtype=np.intp)
        self.clock = 0
        # The scan: theta-dependent rows of every region, transposed, regions in order, in a
        # buffer allocated once (columns [starts[r], starts[r] + sizes[r]) are region r's);
        # and the minimum of each region's constant rows.
        self._buf = np.full((p, max(capacity * n_check, 1)), 0.0)
        self._sizes = np.zeros(capacity, dtype=np.intp)
        self._starts_buf = np.zeros(capacity, dtype=np.intp)
        self._starts = self._starts_buf[:0]
        self._scan_t = self._buf[:, :0]
        self._const_min = np.zeros(capacity)
        # What the compiled region check writes a new region into (_region_kernel).
        self.store = (self.W, self.X, self.Y, self._buf, self._sizes, self._starts_buf,
                      self.theta0, self.act, self.side, self.nact, self.certified,
                      self._const_min, self.L, self.nL)

    def find(self, theta: np.ndarray, tol: float) -> tuple[int, bool]:
        """The region containing theta (or the least violated one) and whether it contains it.

        One pass over all regions' theta-dependent rows picks the least violated region,
        whose check of all its rows decides.
        """
        if self.count == 0:
            return -1, False
        vals = theta @ self._scan_t
        mins = np.minimum.reduceat(vals, self._starts)
        np.minimum(mins, self._const_min[: self.count], out=mins)
        r = int(mins.argmax())
        inside = float((self.W[r] @ theta).min()) >= -tol
        if inside:
            self.clock += 1
            self.last_hit[r] = self.clock
        return r, inside

    def slot(self) -> tuple[int, int]:
        """Where the next region goes (the least recently used one's place when full; -1:
        no cache) and how many regions there are then."""
        if self.capacity == 0:
            return -1, 0
        if self.count < self.capacity:
            return self.count, self.count + 1
        return int(self.last_hit.argmin()), self.count

    def add(self, W: np.ndarray, X: np.ndarray, Y: np.ndarray, certified: bool,
            theta: np.ndarray | None = None, act: np.ndarray | None = None,
            side: np.ndarray | None = None) -> None:
        """Cache a region (replacing the least recently used one when full); theta, act,
        side: where it was made and its active set, the region walk's start (no Cholesky
        factor: the walk computes it). (:meth:`_WeightedQP._region_of` has its regions
        written by the compiled check, then commits.)"""
        r, count = self.slot()
        if r < 0:
            return
        block = self.W[r]
        block[:] = 0.0
        block[: len(W)] = W
        self.X[r] = X
        self.Y[r] = Y
        # Scan rows: the theta-dependent ones; the others (zero padding included) are constant.
        const_min, total = _scan_insert(self._buf, self._sizes, self._starts_buf, count, r,
                                        block, self._CONST)
        self.certified[r] = certified
        self._const_min[r] = const_min
        self.nL[r] = 0
        if theta is not None and act is not None and side is not None:
            self.theta0[r] = theta
            self.act[r, : len(act)] = act
            self.side[r, : len(act)] = side
            self.nact[r] = len(act)
        else:
            self.nact[r] = 0
        self.commit(r, total)

    def commit(self, r: int, total: int) -> None:
        """Region r (from :meth:`slot`) has been written (``store``: W, X, Y, its scan rows,
        theta_0, active set, certificate, factor); total: the scan columns in use. Counts
        it and marks it as the most recently used."""
        if r == self.count:
            self.count += 1
        self.clock += 1
        self.last_hit[r] = self.clock
        self._starts = self._starts_buf[: self.count]
        self._scan_t = self._buf[:, :total]


class _WeightedQP:
    """QP (11), rescaled, on one interval grid: matrices, the proxsuite object, the regions."""

    def __init__(
        self,
        intervals: np.ndarray,
        params: BusParams,
        accel_bounds: tuple[float, float] | None,
        max_jerk: float | None,
        settings: WeightedSettings,
    ) -> None:
        self.params = params
        self.settings = settings
        self.motion = m = AffineMotion.build(intervals)
        K = m.K
        n = K - 1
        nz = 2 * n + K
        p = K + 4  # theta = (v0, a0, vdes, x_obs_1..x_obs_K, 1)
        self.K, self.n, self.nz, self.p = K, n, nz, p
        iv, ia, ides, i1 = 0, 1, 2, p - 1
        X, Xv, Xa = m.position
        V, Vv, Va = m.speed
        Vm, Vmv, Vma = m.mid_speed
        Aq, _, Aa = m.accel
        g_ = params.gamma
        scale = settings.penalty / params.alpha
        self.alpha_s = params.alpha * scale
        self.beta_s = params.beta * scale
        # A position bound that no plan can reach stands for "no obstacle" (keeps theta finite).
        self.far = 10.0 * params.max_speed * m.times[-1] + 1e3

        # Objective 1/2 z'Hz + g'z: speed terms over the 2K half-point speeds, |s|^2 + |w|^2,
        # linear penalties 2 beta' s, 2 alpha' w.
        rows, cv, ca, wts = [], [], [], []
        for k in range(1, K + 1):
            rows += [Vm[k - 1], V[k]]
            cv += [Vmv[k - 1], Vv[k]]
            ca += [Vma[k - 1], Va[k]]
            wts += [g_ ** (K - k + 0.5), g_ ** (K - k)]
        R, Rv, Ra, Wt = np.array(rows), np.array(cv), np.array(ca), np.array(wts)
        H = np.zeros((nz, nz))
        H[:n, :n] = 2.0 * R.T @ (Wt[:, None] * R)
        H[n:, n:] = 2.0 * np.eye(nz - n)
        self.H = H
        G = np.zeros((nz, p))
        G[:n, iv] = 2.0 * R.T @ (Wt * Rv)
        G[:n, ia] = 2.0 * R.T @ (Wt * Ra)
        G[:n, ides] = -2.0 * R.T @ Wt
        G[n : 2 * n, i1] = 2.0 * self.beta_s
        G[2 * n :, i1] = 2.0 * self.alpha_s
        self.G = G
        # d g / d(penalty scale): direction in which the penalties grow with the ratio kept.
        self.dg = np.zeros(nz)
        self.dg[n : 2 * n] = 2.0 * self.beta_s
        self.dg[2 * n :] = 2.0 * self.alpha_s
        self.speed_obj = (R, Rv, Ra, Wt)

        # Equality v_K = 0.
        self.A = np.zeros((1, nz))
        self.A[0, :n] = V[K]
        B = np.zeros((1, p))
        B[0, iv], B[0, ia] = -Vv[K], -Va[K]

        # Inequalities l <= C z <= u; l = Lm theta, u = Um theta where finite.
        crow: list[np.ndarray] = []
        lrow: list[np.ndarray] = []
        urow: list[np.ndarray] = []
        lfin: list[bool] = []
        ufin: list[bool] = []
        kinds: list[str] = []

        def add(c: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None, kind: str) -> None:
            crow.append(c)
            lrow.append(np.zeros(p) if lo is None else lo)
            urow.append(np.zeros(p) if hi is None else hi)
            lfin.append(lo is not None)
            ufin.append(hi is not None)
            kinds.append(kind)

        def const(cv_: float, ca_: float, c1: float) -> np.ndarray:
            t = np.zeros(p)
            t[iv], t[ia], t[i1] = cv_, ca_, c1
            return t

        def zrow(u_part: np.ndarray | None = None) -> np.ndarray:
            c = np.zeros(nz)
            if u_part is not None:
                c[:n] = u_part
            return c

        vmax = params.max_speed
        for k in range(1, K):  # (5) at the boundaries
            add(zrow(V[k]), const(-Vv[k], -Va[k], 0.0), const(-Vv[k], -Va[k], vmax), "speed")
        for k in range(K):  # (5) at mid-interval
            add(
                zrow(Vm[k]), const(-Vmv[k], -Vma[k], 0.0), const(-Vmv[k], -Vma[k], vmax), "speed"
            )
        a_c = params.comfort_accel
        for k in range(n):  # a_k - s_k <= a_c,  a_k + s_k >= -a_c
            c = zrow()
            c[k], c[n + k] = 1.0, -1.0
            add(c, None, const(0.0, 0.0, a_c), "comfort")
        for k in range(n):
            c = zrow()
            c[k], c[n + k] = 1.0, 1.0
            add(c, const(0.0, 0.0, -a_c), None, "comfort")
        for k in range(K):  # x_k - w_k <= x_obs,k
            c = zrow(X[k + 1])
            c[2 * n + k] = -1.0
            hi = const(-Xv[k + 1], -Xa[k + 1], 0.0)
            hi[3 + k] = 1.0
            add(c, None, hi, "obstacle")
        lo_a, hi_a = -params.safety_accel, params.safety_accel
        if accel_bounds is not None:
            lo_a, hi_a = max(lo_a, accel_bounds[0]), min(hi_a, accel_bounds[1])
        self.accel_limits = (lo_a, hi_a)
        for k in range(n):  # |a_k| <= a_max (and the vehicle's limits when bound to an env)
            c = zrow()
            c[k] = 1.0
            add(c, const(0.0, 0.0, lo_a), const(0.0, 0.0, hi_a), "accel")
        for k in range(n + K):  # s, w >= 0
            c = zrow()
            c[n + k] = 1.0
            add(c, const(0.0, 0.0, 0.0), None, "slack")
        if max_jerk is not None:  # |a_{k+1} - a_k| <= j_max h_k, as LexMPC when bound to an env
            D = Aq[1:] - Aq[:-1]
            Da = Aa[1:] - Aa[:-1]
            for k in range(K):
                jh = max_jerk * m.intervals[k]
                add(zrow(D[k]), const(0.0, -Da[k], -jh), const(0.0, -Da[k], jh), "jerk")
        self.C = np.array(crow)
        self.kinds = np.array(kinds)
        self.hard = np.isin(self.kinds, ("speed", "accel", "slack", "jerk"))
        self.hard_idx = np.flatnonzero(self.hard)
        self.C_hard = np.vstack([self.A, self.C[self.hard_idx]])
        self.row_norms = np.sqrt(np.einsum("ij,ij->i", self.C, self.C))
        Lm, Um = np.array(lrow), np.array(urow)
        self.lfin, self.ufin = np.array(lfin), np.array(ufin)
        self.Lm, self.Um = Lm, Um
        self.m = m_in = len(crow)
        self.l_off = np.where(self.lfin, 0.0, -np.inf)
        self.u_off = np.where(self.ufin, 0.0, np.inf)
        # All QP vectors from theta with one product: [g; b; l; u] = D theta (+ inf offsets).
        self.D = np.vstack([G, B, Lm, Um])
        self.sl = (slice(0, nz), slice(nz, nz + 1), slice(nz + 1, nz + 1 + m_in),
                   slice(nz + 1 + m_in, nz + 1 + 2 * m_in))
        self.B = B
        # Plan maps, stacked: [accel; speed; position; mid_speed] = M u + Mc [v0, a0].
        self.plan_M = np.vstack([m.accel[0], m.speed[0], m.position[0], m.mid_speed[0]])
        self.plan_c = np.vstack([
            np.column_stack(m.accel[1:]), np.column_stack(m.speed[1:]),
            np.column_stack(m.position[1:]), np.column_stack(m.mid_speed[1:]),
        ])
        self.plan_sl = np.cumsum([0, K + 1, K + 1, K + 1, K])

        s = settings
        # The primal-dual factorisation: proxsuite's automatic choice for m_in > nz (the primal
        # one) costs ~3x more per iteration on these problems (measured 5-7 ms vs 2 ms for
        # the same ~35 iterations, identical iterates).
        qp = _PQP.dense.QP(nz, 1, m_in, False, _PQP.dense.HessianType.Dense,
                           _PQP.dense.DenseBackend.PrimalDualLDLT)
        qs = qp.settings
        qs.eps_abs = s.eps_abs
        qs.eps_rel = 0.0
        qs.max_iter = s.max_iter
        qs.max_iter_in = s.max_iter_in
        qs.verbose = False
        qs.nb_iterative_refinement = 2
        qs.default_mu_in = 1e-2
        # proxsuite's infeasibility detection flags feasible problems of this family: off.
        qs.eps_primal_inf = 1e-300
        qs.eps_dual_inf = 1e-300
        qs.initial_guess = _PQP.InitialGuess.NO_INITIAL_GUESS
        self.qp = qp
        self.initialised = False
        self.walk_failures = 0  # misses the region walk left to proxsuite
        self.last_walk: tuple[int, int] | None = None  # (status, steps) of the last walk
        n_check = int(self.lfin.sum() + self.ufin.sum()) + 2 + nz + 1
        self.regions = _Regions(s.max_regions, n_check, nz, 1 + m_in, p)
        self.zscale = 1.0 + 2.0 * max(self.alpha_s, self.beta_s)
        # A region's primal rows: sigma (row X - bound) for the rows of [A; C] (row 0 the
        # equality) with a finite lower bound (sigma = +1), then those with a finite upper bound
        # (sigma = -1), then the equality both ways.
        lfi, ufi = np.flatnonzero(self.lfin), np.flatnonzero(self.ufin)
        self.w_rows = np.r_[1 + lfi, 1 + ufi, 0, 0].astype(np.int64)
        self.w_sign = np.r_[np.ones(lfi.size), -np.ones(ufi.size), 1.0, -1.0]
        self._no_z = np.zeros(0)
        self._L_work = np.zeros((nz, nz))  # a region's Cholesky factor (_region_of)
        self.walker = RegionWalk(H, self.A, B, self.C, Lm, Um, self.lfin, self.ufin, G,
                                 self.dg, self.zscale)
        # Load the compiled walk now (once per process it costs ~10-50 ms), not at the first
        # miss: a walk of no step from the equality alone, nothing stored.
        w = self.walker
        _walk_region_kernel(w.M, w.Dt, w.lfin, w.ufin, w.mult_unit, -1, np.zeros(p), 0,
                            w.pivot_tol, w.kkt, self.w_rows, self.w_sign, self.zscale, 1e-9,
                            1e-10, self.regions.store, -1, 0, self.regions._CONST)
        obstacle_rows = np.flatnonzero(self.kinds == "obstacle")
        self.polisher = ElasticPolish(
            H, self.A, self.C, np.isin(self.kinds, ("speed", "accel", "jerk")), self.lfin,
            self.ufin, n, params.comfort_accel, obstacle_rows, s.elastic * self.zscale,
        )

    # ---------------------------------------------------------------- seeding
    def seed_states(self) -> list[tuple[float, float, float, float | None]]:
        """The canonical braking states (v_0, a_0, v_des, obstacle) whose regions seed the cache.

        Derived from the bus constants, not from any benchmark: speeds v_0 = 0.2, 0.4, .., 1.0
        v_max, cruising (a_0 = 0) or braking comfortably (a_0 = -a_c), asked for v_max, with
        no obstacle, or a static one at 0.25, 0.5, 0.75, 1 and 2 times the comfortable
        stopping distance from v_max, d = v_max^2 / (2 a_c), or at 0.35, 0.45 and 0.55 times
        the state's own, v_0^2 / (2 a_c) (where a_max braking and collision slacks take over:
        the misses that walked longest were there). 90 states, ~47 distinct regions on the
        paper's grid.
        """
        p = self.params
        vmax, a_c = p.max_speed, p.comfort_accel
        d = vmax * vmax / (2.0 * a_c)
        states: list[tuple[float, float, float, float | None]] = []
        for f in (0.2, 0.4, 0.6, 0.8, 1.0):
            v0 = f * vmax
            own = v0 * v0 / (2.0 * a_c)
            for a0 in (-a_c, 0.0):
                states.append((v0, a0, vmax, None))
                states += [(v0, a0, vmax, o * d) for o in (0.25, 0.5, 0.75, 1.0, 2.0)]
                states += [(v0, a0, vmax, o * own) for o in (0.35, 0.45, 0.55)]
        return states

    def seed(self) -> int:
        """Cache the regions of :meth:`seed_states` (solved as any plan); returns the number
        of regions cached."""
        for v0, a0, vdes, obs in self.seed_states():
            x_obs = np.full(self.K, math.inf if obs is None else obs)
            self.solve(self.theta(v0, a0, vdes, x_obs))
        return self.regions.count

    # ---------------------------------------------------------------- data
    def theta(self, v0: float, a0: float, vdes: float, x_obs: np.ndarray) -> np.ndarray:
        th = np.empty(self.p)
        th[0], th[1], th[2], th[-1] = v0, a0, vdes, 1.0
        th[3:-1] = np.minimum(x_obs, self.far)
        return th

    def vectors(self, th: np.ndarray) -> tuple[np.ndarray, ...]:
        d = self.D @ th
        sg, sb, sl, su = self.sl
        return d[sg], d[sb], d[sl] + self.l_off, d[su] + self.u_off

    # ---------------------------------------------------------------- solve
    def solve(self, th: np.ndarray) -> tuple[np.ndarray | None, str, str]:
        """Solve at theta: (z or None, status, source).

        status: ``"optimal"`` (KKT point verified here, active set certified for (11)),
        ``"inaccurate"`` (hard constraints met, optimality not verified or not certified) or
        ``"failed"`` (z is None: no finite point meeting the hard constraints).
        source: ``"region"`` (theta in a cached critical region: its exact KKT solution, no
        solver call), ``"walk"`` (the region walk from the least violated region settled the
        miss, no solver call), ``"near"`` (proxsuite warm-started from the least violated region),
        ``"cold"``, ``"polish"`` (a truncated proxsuite solve finished by the active-set method)
        or ``"long"``.
        """
        regions = self.regions
        r, inside = regions.find(th, self.settings.region_tol)
        if inside:
            # The region's affine map is the exact KKT solution of its active set and all its
            # inequalities hold at theta: the minimiser (module docstring). No solver call.
            return (regions.X[r] @ th, "optimal" if regions.certified[r] else "inaccurate",
                    "region")
        if r >= 0 and self.settings.walk_max_steps > 0 and regions.nact[r] > 0:
            # A miss: the region walk from the least violated region, verified at theta.
            exact, certified = self._walk(r, th)
            if exact is not None:
                return exact, ("optimal" if certified else "inaccurate"), "walk"
            self.walk_failures += 1
        # proxsuite solves (11); its vectors are brought up to date only here.
        g, b, l, u = self.vectors(th)
        qp = self.qp
        if not self.initialised:
            qp.init(self.H, g, self.A, b, self.C, l, u)
            self.initialised = True
        else:
            qp.update(g=g, b=b, l=l, u=u, update_preconditioner=False)
        best: np.ndarray | None = None
        infeasible = False
        attempts = ("near", "cold", "long") if r >= 0 else ("cold", "long")
        for source in attempts:
            if source == "near":
                qp.settings.initial_guess = _PQP.InitialGuess.WARM_START
                qp.solve(self.regions.X[r] @ th, *np.split(self.regions.Y[r] @ th, [1]))
            elif source == "cold":
                qp.settings.initial_guess = _PQP.InitialGuess.NO_INITIAL_GUESS
                qp.solve()
            else:  # the polish failed without proving infeasibility: proxsuite much longer
                if infeasible and not qp.results.info.pri_res <= self.settings.stall_residual:
                    break  # the elastic QP kept tau > 0: an infeasible hard set
                qp.settings.initial_guess = _PQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                qp.settings.max_iter = self.settings.long_max_iter
                qp.settings.max_iter_in = self.settings.long_max_iter_in
                try:
                    qp.solve()
                finally:
                    qp.settings.max_iter = self.settings.max_iter
                    qp.settings.max_iter_in = self.settings.max_iter_in
            res = qp.results
            z = res.x
            if not np.all(np.isfinite(z)):
                continue
            # Never trust the solver's status. The KKT system of the active set its multipliers
            # indicate gives the exact solution, verified by the region's inequalities (primal
            # feasibility of every row, multiplier signs); that also polishes a solve stopped
            # by the iteration bound.
            exact, certified = self._add_region(z.copy(), res.z.copy(), th, l, u, 1e-9)
            if exact is not None and self._feasible(exact, b, l, u):
                return exact, ("optimal" if certified else "inaccurate"), source
            # Exact polishing: the primal active-set method from proxsuite's iterate.
            exact, certified = self._polish(z, res.z, th, g, b, l, u)
            if exact is not None:
                return exact, ("optimal" if certified else "inaccurate"), "polish"
            infeasible = infeasible or self.polisher.infeasible
            exact, certified = self._add_region(z.copy(), res.z.copy(), th, l, u)
            if exact is not None and self._feasible(exact, b, l, u):
                return exact, ("optimal" if certified else "inaccurate"), source
            if not self._feasible(z, b, l, u):
                continue
            if self._kkt_ok(z, res.y, res.z, g, l, u):
                return z.copy(), "optimal", source
            if best is None:
                best = z.copy()
        if best is not None:
            return best, "inaccurate", attempts[-1]
        return None, "failed", attempts[-1]

    def _kkt_ok(self, z: np.ndarray, y: np.ndarray, zc: np.ndarray, g: np.ndarray,
                l: np.ndarray, u: np.ndarray) -> bool:
        """Stationarity, multiplier signs and complementarity of proxsuite's result."""
        scale = 1.0 + float(np.max(np.abs(g)))
        rd = self.H @ z + g + self.A[0] * y[0] + self.C.T @ zc
        if not np.all(np.isfinite(rd)) or float(np.max(np.abs(rd))) > 1e-7 * scale:
            return False
        big = np.abs(zc) > 1e-9 * scale
        if not np.any(big):
            return True
        cz = self.C[big] @ z
        zb = zc[big]
        bound = np.where(zb > 0, u[big], l[big])
        if not np.all(np.isfinite(bound)):
            return False  # a multiplier on an infinite bound
        return bool(np.all(np.abs(zb * (bound - cz)) <= 1e-6 * scale))

    def _feasible(self, z: np.ndarray, b: np.ndarray, l: np.ndarray, u: np.ndarray,
                  tol: float | None = None) -> bool:
        """Hard constraints within tol; obstacle and comfort rows are soft through w, s."""
        tol = self.settings.feasibility_tol if tol is None else tol
        cz = self.C_hard @ z
        h = self.hard_idx
        return bool(
            abs(cz[0] - b[0]) <= tol
            and np.all(cz[1:] >= l[h] - tol)
            and np.all(cz[1:] <= u[h] + tol)
        )

    def _polish(self, z: np.ndarray, dual: np.ndarray, th: np.ndarray, g: np.ndarray,
                b: np.ndarray, l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """Exact solution from an approximate one by the active-set method, verified.

        :mod:`lexbus.controllers.weighted_polish` ends at an exact vertex/face of the QP; its
        working set is then the active set of :meth:`_region` (exact KKT solution, region
        cached, certificate for (11)). Returns (solution or None, certified).
        """
        out = self.polisher.solve(z, dual, g, b, l, u, self.settings.polish_max_iter)
        if out is None:
            return None, False
        zp, rows, upper = out
        # The active-set method's point meets every row to round-off and its multipliers have
        # the right signs. The region's affine map (a KKT solve with the 2e5-scale penalties)
        # reproduces it only to ~1e-8 (m, m/s), so the map's slacks are checked to 1e-7 and
        # the point returned is the active-set method's.
        exact, certified = self._region(np.array(rows, dtype=int), np.array(upper, dtype=bool),
                                        th, zp, slack_tol=1e-7)
        if (exact is None or float(np.max(np.abs(exact - zp))) > 1e-7
                or not self._feasible(zp, b, l, u, tol=1e-9)):
            return None, False
        if not certified:
            certified = self._stays_optimal_for_11(zp, rows, upper, g, b, l, u)
        return zp, certified

    def _stays_optimal_for_11(self, z: np.ndarray, rows: Any, upper: Any, g: np.ndarray,
                              b: np.ndarray, l: np.ndarray, u: np.ndarray) -> bool:
        """The certificate for a point whose basis fails the derivative test.

        A degenerate vertex: the basis' derivative test is inconclusive. The set of penalty
        scales at which z is optimal is an interval (the KKT conditions are linear in the
        scale and the multipliers), so z optimal at the paper's alpha, beta as well certifies
        it for (11): the active-set method from z (feasible, working set rows, upper) must not
        move.
        """
        g_paper = g + (self.params.alpha / self.alpha_s - 1.0) * self.dg
        return self.polisher.stays_optimal(z, rows, upper, g_paper, b, l, u,
                                           self.settings.polish_max_iter)

    def _add_region(self, z: np.ndarray, dual: np.ndarray, th: np.ndarray, l: np.ndarray,
                    u: np.ndarray, slack_tol: float | None = None
                    ) -> tuple[np.ndarray | None, bool]:
        """Verify an approximate solution through the KKT system of its active set.

        Returns the exact KKT solution of that active set at theta when it satisfies all the
        optimality conditions (then its critical region is cached), else None; and whether the
        active set is certified for every larger penalty scale, i.e. for (11) itself.
        """
        cz = self.C @ z
        ztol = 1e-7 * self.zscale * 1e-3
        cand = np.flatnonzero(np.abs(dual) > ztol)
        upper = dual[cand] > 0
        slack = np.where(upper, u[cand] - cz[cand], cz[cand] - l[cand])
        keep = slack <= 1e-3  # loose: the region check below decides
        cand, upper = cand[keep], upper[keep]
        order = np.argsort(-np.abs(dual[cand]))
        tol = self.settings.feasibility_tol if slack_tol is None else slack_tol
        return self._region(cand[order], upper[order], th, z, slack_tol=tol)

    def _independent(self, cand: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows of cand (in order) that Gram-Schmidt keeps after the equality.

        A row is kept when its component orthogonal to the equality and the rows kept before
        it exceeds 1e-9 of its norm; at most nz - 1 rows. Usually every candidate is kept:
        then the diagonal of one QR factorisation of the first nz - 1 candidates (the norms
        of those components) shows it, and the row-by-row Gram-Schmidt runs only otherwise.
        """
        nz = self.nz
        k = min(len(cand), nz - 1)
        if k:
            M = np.empty((nz, k + 1))
            M[:, 0] = self.A[0]
            M[:, 1:] = self.C[cand[:k]].T
            d = np.abs(np.diagonal(np.linalg.qr(M, mode="r")))[1:]
            if np.all(d > 1e-9 * self.row_norms[cand[:k]]):
                return cand[:k], upper[:k]
        Qb = np.zeros((nz, nz))
        Qb[0] = self.A[0] / np.linalg.norm(self.A[0])
        nb = 1
        rows, sides = [], []
        for i, up in zip(cand, upper, strict=True):
            if nb == nz:
                break
            c = self.C[i]
            v = c - (Qb[:nb] @ c) @ Qb[:nb]
            nv = float(np.sqrt(v @ v))
            if nv > 1e-9 * float(np.sqrt(c @ c)):
                Qb[nb] = v / nv
                nb += 1
                rows.append(int(i))
                sides.append(bool(up))
        return np.array(rows, dtype=int), np.array(sides, dtype=bool)

    def _kkt_lu(self, rows_a: np.ndarray, sides_a: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray] | None:
        """The KKT maps of an active set by one LU of the full KKT matrix (p + 1 right-hand
        sides: theta's columns and the penalty scale), for the sets too ill-conditioned for
        the range-space method of :meth:`RegionWalk.maps` (same output)."""
        nz, p = self.nz, self.p
        E = np.vstack([self.A, self.C[rows_a]])
        ne = E.shape[0]
        KKT = np.zeros((nz + ne, nz + ne))
        KKT[:nz, :nz] = self.H
        KKT[:nz, nz:] = E.T
        KKT[nz:, :nz] = E
        RHS = np.zeros((nz + ne, p + 1))
        RHS[:nz, :p] = -self.G
        RHS[nz, :p] = self.B[0]
        RHS[nz + 1 :, :p] = np.where(sides_a[:, None], self.Um[rows_a], self.Lm[rows_a])
        RHS[:nz, p] = -self.dg
        try:
            S = np.linalg.solve(KKT, RHS)
        except np.linalg.LinAlgError:
            return None
        return S[:nz], S[nz:]

    def _region(self, cand: np.ndarray, upper: np.ndarray, th: np.ndarray,
                z: np.ndarray | None, slack_tol: float) -> tuple[np.ndarray | None, bool]:
        """The exact KKT solution of an active set at theta, verified, and its certificate.

        cand, upper: candidate active rows of C (in order of preference) and their sides
        (True: upper bound); a linearly independent subset, with the equality, is the active
        set. Returns (exact solution or None, certified) as :meth:`_add_region`; the region is
        cached when its inequalities hold to 1e-7 at theta. slack_tol: the inactive rows'
        slacks accepted at theta (m, m/s, m/s^2). z: the approximate solution the set came
        from (its distance to the exact one is checked), or None.
        """
        rows_a, sides_a = self._independent(np.asarray(cand, dtype=int),
                                            np.asarray(upper, dtype=bool))
        k = len(rows_a)
        act = np.empty(k + 1, dtype=np.int64)
        act[0] = 0
        act[1:] = rows_a + 1
        side = np.empty(k + 1, dtype=np.int64)
        side[0] = 0
        side[1:] = np.where(sides_a, 1, -1)
        return self._region_of(act, side, th, z, slack_tol)

    def _region_of(self, act: np.ndarray, side: np.ndarray, th: np.ndarray,
                   z: np.ndarray | None, slack_tol: float, mult_tol: float = 1e-9,
                   ) -> tuple[np.ndarray | None, bool]:
        """:meth:`_region` for an independent active set given as rows of [A; C] (act[0] = 0,
        the equality) with sides (+1 upper, -1 lower, 0 the equality). mult_tol: the wrong
        sign accepted on an active multiplier at theta, in the regions' unit of multipliers,
        (1 + 2 alpha') / 1000 (1e-9: 2e-7 for alpha' = 1e5).

        The KKT maps come from the range-space method (:meth:`RegionWalk.maps`: Cholesky of
        the k x k Schur complement, one refinement step), or from an LU of the full KKT
        matrix for a set too ill-conditioned for it.
        """
        p = self.p
        k = len(act) - 1
        X = np.empty((self.nz, p + 1))
        Lam = np.empty((k + 1, p + 1))
        # The region: every finite side's slack >= 0, the equality (both ways; zero up to
        # round-off: the KKT system imposes v_K = 0), the multiplier signs; its check at
        # theta and the certificate (z and the active set stay optimal for every larger
        # penalty scale). A KKT point of the active set that meets every condition at theta
        # is the minimiser. Slacks within slack_tol are accepted (a degenerate stop, v = 0
        # at several half-points, may leave one dependent row at -1e-6 with the chosen
        # basis); only regions valid to 1e-7 at their own theta are cached.
        W = np.empty((self.w_rows.shape[0] + k, p))
        exact = np.empty(self.nz)
        zz = self._no_z if z is None else z
        w, regions = self.walker, self.regions
        r, count = regions.slot()
        args = (self.w_rows, self.w_sign, X, Lam, act, side, th, self.zscale, w.mult_unit, zz,
                slack_tol, mult_tol, W, exact, regions.store, r, count, regions._CONST,
                self._L_work, False)
        result, certified, const_min, total = _region_kernel(w.kkt, w.pivot_tol, False, *args)
        if result == _ILL_CONDITIONED:
            maps = self._kkt_lu(act[1:] - 1, side[1:] > 0)
            if maps is None:
                return None, False
            X[:], Lam[:] = maps
            result, certified, const_min, total = _region_kernel(w.kkt, w.pivot_tol, True,
                                                                 *args)
        if result == _REJECT:
            return None, False
        if result == _ACCEPT_CACHE and r >= 0:
            regions.commit(r, total)
        return exact, certified

    def _walk(self, r: int, th: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """A region miss settled by the region walk from region r (module docstring).

        The walk follows the segment from the theta region r was made at to th, changing the
        active set one facet at a time; its final set is checked at th exactly as every
        solver result (:meth:`_region`, slacks to 1e-9). Returns (exact solution or None,
        certified); None when the walk failed or its result did not pass.
        """
        regions, w = self.regions, self.walker
        slot, count = regions.slot()
        # The walk and the check of its result (as _region_of's), compiled in one call.
        status, steps, act, side, result, certified, const_min, total, exact = (
            _walk_region_kernel(
                w.M, w.Dt, w.lfin, w.ufin, w.mult_unit, r, th, self.settings.walk_max_steps,
                w.pivot_tol, w.kkt, self.w_rows, self.w_sign, self.zscale, 1e-9, 1e-10,
                regions.store, slot, count, regions._CONST))
        self.last_walk = (int(status), int(steps))
        if status != WALK_OK or result == _REJECT:
            return None, False
        if result == _ILL_CONDITIONED:  # the LU's maps, checked by _region_of
            exact, certified = self._region_of(act, side, th, None, 1e-9, 1e-10)
        elif result == _ACCEPT_CACHE and slot >= 0:
            regions.commit(slot, total)
        if exact is not None and not certified:
            # As for the polish's result: certified when it is optimal for (11)'s alpha too.
            g, b, l, u = self.vectors(th)
            certified = self._feasible(exact, b, l, u, tol=1e-9) and self._stays_optimal_for_11(
                exact, (act[1:] - 1).tolist(), (side[1:] > 0).tolist(), g, b, l, u)
        return exact, certified

    # ---------------------------------------------------------------- plan
    def to_plan(self, z: np.ndarray, v0: float, a0: float, x_obs: np.ndarray, status: str,
                t0: float) -> Plan:
        n = self.n
        allv = self.plan_M @ z[:n] + self.plan_c @ np.array([v0, a0])
        i = self.plan_sl
        accel, speed = allv[i[0] : i[1]], allv[i[1] : i[2]]
        pos, mid = allv[i[2] : i[3]], allv[i[3] : i[4]]
        return Plan(
            times=self.motion.times.copy(),
            accel=accel,
            speed=speed,
            position=pos,
            mid_speed=mid,
            comfort_slack=np.maximum(np.abs(accel[1:-1]) - self.params.comfort_accel, 0.0),
            collision_slack=np.maximum(pos[1:] - x_obs, 0.0),
            obstacle=x_obs.copy(),
            status=status,
            solve_time=time.perf_counter() - t0,
            policy="weighted",
            levels={},
        )


class WeightedMPC(ClosedLoopMPC):
    """The paper's weighted QP (11) (Sec. V) as a planner and as a policy.

    Args:
        params: the bus constants (alpha, beta, gamma of (11) among them).
        env: an env to drive (:meth:`predict`), as for :class:`lexbus.controllers.mpc.LexMPC`.
        lead_brake_decel: worst-case braking of a lead vehicle (m/s^2).
        gap: distance kept to a lead vehicle (m).
        stop_margin: distance kept to static obstacles and stop lines in closed loop (m).
        replan_tolerance: in closed loop the previous plan is followed while the measured speed
            (m/s) and acceleration (m/s^2) stay this close to it and the world is unchanged.
        settings: numerical settings (:class:`WeightedSettings`).
        compensation: actuator delay / offset pre-compensation (Sec. VI,
            :mod:`lexbus.controllers.compensation`): ``"auto"`` (default: the env's actuator model,
            nothing for an ideal one), ``None`` / ``"off"``, or an ``ActuatorModel``-like
            object (``delay`` s, ``offset`` m/s^2; e.g. an identified ``ActuatorEstimate``),
            a dict or a ``(delay, offset)`` pair.

    Attributes:
        stats: counts of plans by how they were obtained (``"region"``: a cached critical
            region's exact solution, no solver call, ``"walk"``: a miss settled by the region
            walk, no solver call, ``"near"`` / ``"cold"``: proxsuite alone, ``"polish"``:
            proxsuite then the active-set polish, ``"long"``, ``"fallback"``;
            ``"inaccurate"``: not certified). The misses the walk left to proxsuite are
            counted per grid in ``_WeightedQP.walk_failures``.
    """

    _env_hint = "WeightedMPC(env=env)"

    def __init__(
        self,
        params: BusParams | None = None,
        env: Any = None,
        *,
        lead_brake_decel: float = 6.0,
        gap: float = 2.0,
        stop_margin: float = 0.0,
        replan_tolerance: float = 1e-3,
        settings: WeightedSettings | None = None,
        compensation: Any = "auto",
    ) -> None:
        self.policy = "weighted"
        self.params = params or BusParams()
        self.settings = settings or WeightedSettings()
        self._qps: dict[tuple, _WeightedQP] = {}
        self._fallback: LexMPC | None = None
        self.stats = {"region": 0, "walk": 0, "near": 0, "cold": 0, "long": 0, "polish": 0,
                      "fallback": 0, "inaccurate": 0}
        self._init_closed_loop(env, lead_brake_decel, gap, stop_margin, replan_tolerance,
                               compensation)

    def _plan_policy(self, obstacle_is_person: bool) -> str:
        return "weighted"

    def _qp(self, first_interval: float | None) -> _WeightedQP:
        """The QP of the grid with this first interval (built once per grid and env limits)."""
        key0 = (first_interval, self._accel_bounds, self._max_jerk)
        q = self._qps.get(key0)
        if q is None:
            intervals = interval_grid(self.params.T, self.params.N, first_interval)
            key = (tuple(np.round(intervals, 9)), self._accel_bounds, self._max_jerk)
            q = self._qps.get(key)
            if q is None:
                q = _WeightedQP(intervals, self.params, self._accel_bounds, self._max_jerk,
                                self.settings)
                if self.settings.seed_regions and self.settings.max_regions > 0:
                    q.seed()
                self._qps[key] = q
            if len(self._qps) < 4096:
                self._qps[key0] = q
        return q

    def _fallback_plan(self, *args: Any, **kwargs: Any) -> Plan:
        if self._fallback is None:
            fb = LexMPC("strict", params=self.params, lead_brake_decel=self.lead_brake_decel,
                        gap=self.gap)
            fb.set_actuator_limits(*self.actuator_limits)
            self._fallback = fb
        return self._fallback.plan(*args, **kwargs)

    def plan(
        self,
        speed: float,
        accel: float,
        desired_speed: float,
        obstacle: float | None = None,
        *,
        stop_line: float | None = None,
        lead: LeadVehicle | None = None,
        obstacle_is_person: bool = False,
        first_interval: float | None = None,
        initial_guess: np.ndarray | None = None,
    ) -> Plan:
        """Solve QP (11) from the current state.

        Args:
            speed: v_0 (m/s); accel: a_0 (m/s^2); desired_speed: v_des (m/s).
            obstacle: distance (m) from the bus front to a static obstacle ahead, or None.
            stop_line: distance (m) to a stop line (red light, bus stop), or None.
            lead: a lead vehicle, constrained under the worst-case braking assumption.
            obstacle_is_person: ignored ((11) weighs every obstacle alike); accepted so that the
                shared closed loop can pass it.
            first_interval: time to the next grid point (s) in (0, T]; None for the paper's grid.
            initial_guess: accelerations a_1..a_{K-1}; unused (the warm start is the cached
                active set's exact solution, see the module docstring), accepted for the API.
        """
        t0 = time.perf_counter()
        v0 = _finite("speed", speed)
        a0 = _finite("accel", accel)
        vdes = _finite("desired_speed", desired_speed)
        q = self._qp(first_interval)
        x_obs = self.obstacle_bounds(q.motion.times, obstacle, stop_line, lead)
        th = q.theta(v0, a0, vdes, x_obs)
        z, status, source = q.solve(th)
        if z is not None:
            self.stats[source] += 1
            if status != "optimal":
                self.stats["inaccurate"] += 1
            return q.to_plan(z, v0, a0, x_obs, status, t0)
        self.stats["fallback"] += 1
        fb = self._fallback_plan(v0, a0, vdes, obstacle, stop_line=stop_line, lead=lead,
                                 first_interval=first_interval)
        fb.status = "infeasible" if fb.status == "infeasible" else "fallback"
        fb.policy = "weighted"
        fb.levels = {}
        fb.solve_time = time.perf_counter() - t0
        return fb
