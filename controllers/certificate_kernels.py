"""The compiled polish and certificate of :mod:`lexbus.controllers.certificate`:
:func:`polish_kernel` and :func:`certify_kernel`.

Why compiled: a certificate is ~15 levels of KKT checks on n = 11 coordinates and 60-100 rows.
Written with NumPy it is ~100 array calls, an LU, a triangular inverse and ~5 NNLS calls per
plan, each on vectors of ten entries: the interpreter and call overhead were an order of
magnitude more than DAQP's own solve (docs/performance.md, "Solvers"). Compiled by numba
(``cache=True``: once per installation, then loaded from ``__pycache__``). The rules, the order
of the checks and the tolerances are exactly those of the module docstring of
:mod:`lexbus.controllers.certificate` (the specification; its NumPy implementation is kept as the
test oracle tests/certificate_reference.py); only the linear algebra is written out here:

* the LU with partial pivoting of the reversed active rows (LAPACK's dgetrf: the largest |entry|
  of the column is the pivot, the first one on ties; computed column by column like OpenBLAS's
  getf2, multipliers scaled by the pivot's reciprocal) and the rows of inv(L) that the tasks need
  (what LAPACK's dtrtri computes: row p of inv(L) by x_p = 1, x_c = -sum_{r=c+1..p} x_r L[r, c]);
* one Householder QR (:func:`_qr`, optionally with column pivoting), shared by the NNLS and the
  polish;
* the Lawson-Hanson NNLS (the algorithm of scipy's ``nnls``: the column of the largest dual enters
  the passive set if it is independent, |pivot| > 100 ulp(|the column's part in the passive
  span|), and its tentative value is positive; entries of the passive least squares <= 0 are
  stepped towards and dropped; iteration cap ``50 x columns``, which means "no verdict": not
  certified). scipy updates one triangular factorisation (Householder on entry, Givens rotations
  on exit); here each passive set's least squares is factorised afresh by :func:`_qr` (the
  columns in the same order, so the same R up to signs and round-off: at most 11 columns);
* the polish's minimum-norm corrections (the face, then each step of the null-space cascade) by
  a complete orthogonal factorisation (:func:`_qr` with column pivoting, rank = the diagonal
  entries above ``rank_tol`` times the first, then :func:`_qr` of the leading rows' transpose;
  the oracle uses an SVD: both give the minimum-norm least squares, their rank decisions can
  differ only at round-off level, and the certificate decides either way).

Every product is a plain loop in index order, so results agree with the NumPy code to round-off,
not bit for bit. Floating-point errors follow NumPy (``error_model="numpy"``: inf/nan, never an
exception); a non-finite candidate fails the hard-feasibility check. Arrays are copied element by
element, never by slice assignment (``A[k, :] = c``): numba compiles a formatted shape-mismatch
error for every slice assignment (:mod:`lexbus.controllers.active_set_kernels`).

Compile time (the first plan of a process with an empty cache pays it; numba's and LLVM's work
grows with every loop and every inlined helper): the code is kept small on purpose.
Three functions only (:func:`certify_kernel` and :func:`polish_kernel`, each one flat function,
and the shared :func:`_qr`): numba re-optimises every helper inside each caller, and a helper
of a helper again. Arrays are float64 or int64 only (flags are 0/1 integers), created by
``np.empty`` and filled by loops (no ``zeros``/``arange``/``copy``/slicing), :func:`_qr` is called
with one signature (its boolean argument is always an expression, never a literal), the
outputs are arrays the caller passes in, and numba's rewrite passes (array expressions,
constant folding of branches: nothing here uses them) are off (``no_rewrites``).

The hierarchy's structure arrives as tables built once per
:class:`~lexbus.controllers.certificate.Blocks` (``Blocks.tables``): per row of A the integers
``rows[i] = (reach, rank, eqlike, ineq, task, is_E)``; per objective block (C first when
relaxed) ``objt[o] = (start, stop, is_equality_task, rank, j)`` with rank and j those of its
NNLS check (rank: the active rows of lower rank constrain it; j: its first free coordinate in
Q); per run of one-row tasks ``runs[r] = (first item, end item, rank, j0)`` and per task of a
run ``items[t] = (level, row, j, own)``. A's rows are in priority order (E, C, the levels), so
the ranks never decrease along the rows and "the active rows of rank below r" are a prefix of
the active rows.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: columns of the per-row table ``rows``
REACH, RANK, EQLIKE, INEQ, TASK, IS_E = 0, 1, 2, 3, 4, 5
#: columns of the objective table ``objt``
O_START, O_STOP, O_EQ, O_RANK, O_J = 0, 1, 2, 3, 4

_UNFIT = 2.0 ** -10  # the weight of a row that opposes the task of its own first coordinate


@njit(cache=True, error_model="numpy", no_rewrites=True)
def _qr(R: np.ndarray, X: np.ndarray, pivot: bool, perm: np.ndarray) -> None:
    """Householder QR of R (r x c) in place, with column pivoting (the remaining column of
    largest norm first) when ``pivot``; every reflection is applied to X (r x t) too, which
    becomes Q^T X. ``perm`` (c) receives the column order (R = Q^T M[:, perm])."""
    r, c = R.shape
    for j in range(c):
        perm[j] = j
    for k in range(min(r, c)):
        if pivot:
            best = -1.0
            jb = k
            for j in range(k, c):
                s = 0.0
                for i in range(k, r):
                    s += R[i, j] * R[i, j]
                if s > best:
                    best = s
                    jb = j
            for i in range(r):
                tmp = R[i, k]
                R[i, k] = R[i, jb]
                R[i, jb] = tmp
            tp = perm[k]
            perm[k] = perm[jb]
            perm[jb] = tp
        s = 0.0
        for i in range(k + 1, r):
            s += R[i, k] * R[i, k]
        if s == 0.0:
            continue
        alpha = R[k, k]
        beta = -math.copysign(math.sqrt(alpha * alpha + s), alpha)
        v0 = alpha - beta  # v = (v0, R[k+1:, k]), H = I - 2 v v^T / (v^T v)
        f2 = 2.0 / (v0 * v0 + s)
        for j in range(k + 1, c + X.shape[1]):
            Y = R if j < c else X
            jj = j if j < c else j - c
            d = v0 * Y[k, jj]
            for i in range(k + 1, r):
                d += R[i, k] * Y[i, jj]
            d *= f2
            Y[k, jj] -= d * v0
            for i in range(k + 1, r):
                Y[i, jj] -= d * R[i, k]
        R[k, k] = beta
        for i in range(k + 1, r):
            R[i, k] = 0.0



@njit(cache=True, error_model="numpy", no_rewrites=True)
def certify_kernel(A: np.ndarray, AQ: np.ndarray, AQn: np.ndarray, lead: np.ndarray,
                   row_norm: np.ndarray, rows: np.ndarray, objt: np.ndarray, shift: int,
                   runs: np.ndarray, items: np.ndarray, hard_rows: int, z: np.ndarray,
                   lower: np.ndarray, upper: np.ndarray, scale: np.ndarray, feas_tol: float,
                   active_tol: float, zero_tol: float, kkt_tol: float, out: np.ndarray,
                   values: np.ndarray) -> tuple[int, int]:
    """KKT of every level at z (:func:`lexbus.controllers.certificate.certify`).

    ``hard_rows``: the rows that must hold (E's, and C's unless relaxed). Fills ``out`` (m) per
    row with its violation read from z (signed for E and the equality tasks, |.| for the
    inequality rows) and ``values`` (per objective block) with its |viol|^2. Returns
    (failed, nnls): the first objective block without certificate (-1: none, i.e. certified;
    -2: hard rows violated or z not finite) and the number of NNLS checks.

    Three phases: the active rows and the levels to check; the basic candidates of the runs of
    one-row tasks (one LU per run); an NNLS for every task whose candidate failed, then for
    every other level (the order of the module docstring; the first failure is the verdict)."""
    m, n = A.shape
    n_obj = objt.shape[0]
    sv = np.empty(m)
    # the active rows, oriented (negated at their lower bound), in Q's coordinates: B, whether
    # sign-constrained (else free: the implied equalities lo = hi and the violated rows of
    # objective blocks), their entry at their last coordinate, that coordinate, their rank
    B = np.empty((m, n))
    sgn = np.empty(m, dtype=np.int64)
    leadB = np.empty(m)
    reach = np.empty(m, dtype=np.int64)
    rank = np.empty(m, dtype=np.int64)
    na = 0
    total = 0.0
    for i in range(m):
        v = 0.0
        for c in range(n):
            v += A[i, c] * z[c]
        dh = v - upper[i]
        dl = lower[i] - v
        # max(., 0) with NaN kept, as np.maximum
        s = dh if rows[i, EQLIKE] else (dh if not dh <= 0.0 else 0.0) - (
            dl if not dl <= 0.0 else 0.0)
        sv[i] = s
        out[i] = s if rows[i, EQLIKE] else abs(s)
        total += abs(s)
        atol = active_tol * scale[i]
        if rows[i, INEQ] and (dh >= -atol or dl >= -atol):
            signed = not ((dh >= -atol and dl >= -atol)
                          or (rows[i, RANK] >= 1 - shift and abs(s) > atol))
            f = -1.0 if signed and dh < -atol else 1.0
            for c in range(n):
                B[na, c] = f * AQn[i, c]
            sgn[na] = signed
            leadB[na] = f * lead[i]
            reach[na] = rows[i, REACH]
            rank[na] = rows[i, RANK]
            na += 1
    need = np.empty(n_obj, dtype=np.int64)  # 1: the level must be checked (and is not yet)
    any_need = False
    for o in range(n_obj):
        values[o] = 0.0
        mx = 0.0
        msc = -np.inf
        for i in range(objt[o, O_START], objt[o, O_STOP]):
            values[o] += sv[i] * sv[i]
            mx = max(mx, abs(sv[i]))
            msc = max(msc, scale[i])
        need[o] = objt[o, O_STOP] > objt[o, O_START] and mx > zero_tol * msc
        any_need = any_need or need[o] != 0
    # hard feasibility: E exactly, C unless relaxed (and z finite)
    hard_ok = math.isfinite(total)
    for i in range(hard_rows):
        hard_ok = hard_ok and abs(sv[i]) <= feas_tol * scale[i]
    if not hard_ok:
        return -2, 0
    # the NNLS checks to make, in order: (level, active rows B[:ma] that count, the first
    # coordinate they must reach, the level's first coordinate j0, 1 for a run's task whose
    # limit is lims[.]; 0: kkt_tol |g|)
    jobs = np.empty((n_obj, 5), dtype=np.int64)
    lims = np.empty(n_obj)
    nj = 0
    for ru in range(runs.shape[0] if any_need else 0):
        # the tasks of the run to check, their gradients in Q's coordinates and limits
        L = 0
        for t in range(runs[ru, 0], runs[ru, 1]):
            L += need[items[t, 0] + shift]
        if L == 0:
            continue
        ma = 0  # the active rows of rank below the run's
        while ma < na and rank[ma] < runs[ru, 2]:
            ma += 1
        tsel = np.empty(L, dtype=np.int64)
        gq = np.empty((n, L))
        lim2 = np.empty(L)
        at = np.empty(n + 1)  # per coordinate: the target of the task it belongs to (or 0)
        for c in range(n + 1):
            at[c] = 0.0
        q = 0
        for t in range(runs[ru, 0], runs[ru, 1]):
            if need[items[t, 0] + shift]:
                s2 = 2.0 * sv[items[t, 1]]
                for c in range(n):
                    gq[c, q] = AQ[items[t, 1], c] * s2
                lim2[q] = (kkt_tol * row_norm[items[t, 1]] * s2) ** 2
                tsel[q] = t
                jc = min(items[t, 2], n - 1)
                if items[t, 3]:
                    at[jc] = -gq[jc, q]
                q += 1
        # The basic candidates from one LU (module docstring of
        # :mod:`lexbus.controllers.certificate`): task k's equations are
        # B[:, j_k:]^T lam = -g_k[j_k:], nonzero at j_k only; with the coordinates reversed
        # (Brev = B[:, n-1..j0]) they are Brev[:, :p]^T lam = target e_{p-1}, p = n - j_k, and
        # with P Brev = L U row p-1 of inv(L) P combines the first p pivot rows into
        # (0, .., 0, U[p-1, p-1]). A sign-constrained row whose lead opposes the target of the
        # task owning its last coordinate is weighted by 2^-10 so that partial pivoting picks
        # any other row there.
        d = n - runs[ru, 3]
        w = np.empty(ma)
        lu = np.empty((ma, d))
        perm = np.empty(ma, dtype=np.int64)
        for r in range(ma):
            perm[r] = r
            w[r] = _UNFIT if sgn[r] and leadB[r] * at[reach[r] if reach[r] >= 0 else n] < 0.0 \
                else 1.0
            for c in range(d):
                lu[r, c] = B[r, n - 1 - c] * w[r]
        # LU with partial pivoting, column by column (OpenBLAS getf2): U[:j, j] by forward
        # substitution, the rest of column j updated, the pivot the first largest |entry|.
        k = min(ma, d)
        for j in range(k):
            for i in range(1, ma):
                s = lu[i, j]
                for t in range(min(i, j)):
                    s -= lu[i, t] * lu[t, j]
                lu[i, j] = s
            jp = j
            for i in range(j + 1, ma):
                if abs(lu[i, j]) > abs(lu[jp, j]):
                    jp = i
            pv = lu[jp, j]
            if pv != 0.0:
                for c in range(d):
                    tmp = lu[j, c]
                    lu[j, c] = lu[jp, c]
                    lu[jp, c] = tmp
                tp = perm[j]
                perm[j] = perm[jp]
                perm[jp] = tp
                for i in range(j + 1, ma):
                    lu[i, j] *= 1.0 / pv
        udmax = 0.0
        for c in range(k):
            udmax = max(udmax, abs(lu[c, c]))
        lam = np.empty(ma)
        x = np.empty(max(k, 1))
        for q in range(L):
            js = items[tsel[q], 2]
            p = max(n - 1 - js, 0)
            for r in range(ma):
                lam[r] = 0.0
            if items[tsel[q], 3] and p < k and abs(lu[p, p]) > 1e-12 * udmax:
                coef = -gq[min(js, n - 1), q] / lu[p, p]
                x[p] = 1.0  # row p of inv(L)
                for c in range(p - 1, -1, -1):
                    s = 0.0
                    for r in range(c + 1, p + 1):
                        s += x[r] * lu[r, c]
                    x[c] = -s
                for c in range(p + 1):
                    lam[perm[c]] = coef * x[c] * w[perm[c]]
            # do the clipped multipliers balance the gradient on coordinates >= j_q?
            s = 0.0
            for c in range(js, n):
                t = gq[c, q]
                for r in range(ma):
                    t += B[r, c] * (0.0 if sgn[r] and lam[r] < 0.0 else lam[r])
                s += t * t
            o = items[tsel[q], 0] + shift
            need[o] = 0
            if not s <= lim2[q]:
                # no basic certificate: NNLS on the active rows that reach the task's
                # coordinates (a row without any counts as reaching the last)
                jobs[nj, 0] = o
                jobs[nj, 1] = ma
                jobs[nj, 2] = js
                jobs[nj, 3] = js
                jobs[nj, 4] = 1
                lims[nj] = math.sqrt(lim2[q])
                nj += 1
    # every other level (slack levels, multi-row tasks, relaxed C): NNLS on all its active rows
    for o in range(n_obj):
        if need[o]:
            ma = 0
            while ma < na and rank[ma] < objt[o, O_RANK]:
                ma += 1
            jobs[nj, 0] = o
            jobs[nj, 1] = ma
            jobs[nj, 2] = 0
            jobs[nj, 3] = objt[o, O_J]
            jobs[nj, 4] = 0
            nj += 1
    g = np.empty(n)
    for jb in range(nj):
        # KKT of level o by NNLS: are there multipliers of the active rows B[:ma] that reach
        # coordinate jr with |g[j0:] + P lam| <= lim, lam >= 0 (sign-constrained rows; the free
        # rows enter twice, as themselves and negated)? P's columns: the free rows, their
        # negatives, the signed rows (that order), on the coordinates >= j0.
        o, ma, jr, j0 = jobs[jb, 0], jobs[jb, 1], jobs[jb, 2], jobs[jb, 3]
        gn = 0.0
        for c in range(n):  # the gradient 2 M^T sv in Q's coordinates
            s = 0.0
            for i in range(objt[o, O_START], objt[o, O_STOP]):
                s += sv[i] * AQ[i, c]
            g[c] = 2.0 * s
            gn += g[c] * g[c]
        lim = lims[jb] if jobs[jb, 4] else kkt_tol * math.sqrt(gn)
        mm = n - j0
        nf = 0
        nc = 0
        for r in range(ma):
            if (reach[r] if reach[r] >= 0 else n - 1) >= jr:
                nc += 1
                nf += 1 - sgn[r]
        P = np.empty((mm, nc + nf))
        cf = 0
        cs = 2 * nf
        for r in range(ma):
            if (reach[r] if reach[r] >= 0 else n - 1) >= jr:
                for i in range(mm):
                    if sgn[r]:
                        P[i, cs] = B[r, j0 + i]
                    else:
                        P[i, cf] = B[r, j0 + i]
                        P[i, cf + nf] = -B[r, j0 + i]
                cs += sgn[r]
                cf += 1 - sgn[r]
        nc += nf
        # Lawson-Hanson (module docstring): x >= 0 minimising |P x - b|, b = -g[j0:]
        res = np.empty(mm)
        zz = np.empty(mm)
        cols = np.empty(mm, dtype=np.int64)  # the passive columns cols[:k], in order of entry
        x = np.empty(nc)
        w = np.empty(nc)
        for q in range(nc):
            x[q] = 0.0
        k = 0
        it = 0
        step = 0  # 0: a new dual, 1: the next column after a rejection, 2: after a drop
        ok = True
        while True:
            if step != 2:
                if step == 0:
                    if k >= min(mm, nc):
                        break
                    for i in range(mm):  # the dual w = P^T (b - P x) of the columns outside
                        s = -g[j0 + i]
                        for q in range(nc):
                            s -= P[i, q] * x[q]
                        res[i] = s
                    for q in range(nc):
                        s = 0.0
                        for i in range(mm):
                            s += P[i, q] * res[i]
                        w[q] = s
                    for q in range(k):
                        w[cols[q]] = 0.0
                jnew = -1  # the largest dual enters if independent, with a positive value
                wmax = 0.0
                for q in range(nc):
                    if w[q] > wmax:
                        wmax = w[q]
                        jnew = q
                if jnew < 0:  # wmax <= 0: the dual is a KKT certificate
                    break
                cols[k] = jnew
                kk = k + 1
            else:
                kk = k
            # the least squares of b on P[:, cols[:kk]] (R by _qr) into zz[:kk]
            R = np.empty((mm, kk))
            X = np.empty((mm, 1))
            perm = np.empty(kk, dtype=np.int64)
            for i in range(mm):
                X[i, 0] = -g[j0 + i]
                for q in range(kk):
                    R[i, q] = P[i, cols[q]]
            _qr(R, X, kk < 0, perm)
            for i in range(kk - 1, -1, -1):
                s = X[i, 0]
                for q in range(i + 1, kk):
                    s -= R[i, q] * zz[q]
                zz[i] = s / R[i, i]
            if step != 2:
                # independent: |R[k, k]| above 100 ulp of the norm of its part in the passive
                # span R[:k, k]
                u = 0.0
                for i in range(k):
                    u += R[i, k] * R[i, k]
                u = math.sqrt(u)
                _, ex = math.frexp(u)
                spacing = math.ldexp(1.0, ex - 53) if u > 0.0 else 0.0
                if not (abs(R[k, k]) > 100.0 * spacing and zz[k] > 0.0):
                    w[jnew] = 0.0
                    step = 1
                    continue
                k += 1
            # inner loop: keep the passive least squares feasible
            it += 1
            if it >= 50 * nc:  # the iteration cap: no verdict
                ok = False
                break
            alpha = 2.0
            jj = 0
            for q in range(k):
                if zz[q] <= 0.0:
                    t = -x[cols[q]] / (zz[q] - x[cols[q]])
                    if alpha > t:
                        alpha = t
                        jj = q
            if alpha == 2.0:
                for q in range(k):
                    x[cols[q]] = zz[q]
                step = 0
                continue
            for q in range(k):
                x[cols[q]] += alpha * (zz[q] - x[cols[q]])
            x[cols[jj]] = 0.0
            kk = 0
            for q in range(k):  # drop it, and any other that round-off left <= 0
                if x[cols[q]] > 0.0:
                    cols[kk] = cols[q]
                    kk += 1
                else:
                    x[cols[q]] = 0.0
            k = kk
            step = 2
        s = 0.0
        for i in range(mm):
            t = g[j0 + i]
            for q in range(nc):
                t += P[i, q] * x[q]
            s += t * t
        if not (ok and math.sqrt(s) <= lim):
            return o, jb + 1
    return -1, nj


@njit(cache=True, error_model="numpy", no_rewrites=True)
def polish_kernel(A: np.ndarray, rows: np.ndarray, objt: np.ndarray, zp: np.ndarray,
                  lower: np.ndarray, upper: np.ndarray, scale: np.ndarray, classify_tol: float,
                  feas_tol: float, rank_tol: float) -> bool:
    """z moved onto the face of its active set (:func:`lexbus.controllers.certificate.polish`);
    ``zp`` holds z on entry and the polished point on return.

    The face: every row within ``classify_tol * scale`` of a bound (at that bound), every
    equality task already met (a multi-row task only when all its rows are) and E, imposed as
    S z = t by the minimum-norm correction; then, while the face leaves freedom Z
    (orthonormal), each objective block in priority order takes the least squares of its
    violated rows (classified at the input z) or of its unmet task within span(Z) (minimum norm
    in Z's coordinates), and Z shrinks to what that block leaves free. Returns False when the
    face's equations are inconsistent (a residual above 1e3 feas_tol scale).

    Every step (the face with Z = I, then the blocks) solves M y = e with the minimum norm by a
    complete orthogonal factorisation, and spans M's null space: M P = Q R (:func:`_qr` with
    column pivoting), rank k: |R_ii| > rank_tol |R_00|; the rows W = R[:k] give
    W y' = (Q^T e)[:k] for y' = P^T y, whose minimum-norm solution, by W^T = Q2 [T; 0], is
    y' = Q2[:, :k] T^-T (Q^T e)[:k]; the null space is P Q2[:, k:]."""
    m, n = A.shape
    v = np.empty(m)
    side = np.empty(m, dtype=np.int64)  # per row: 1 at upper, -1 at lower, 0 neither
    face = np.empty(m, dtype=np.int64)  # 1: imposed as an equation
    for i in range(m):
        s = 0.0
        for c in range(n):
            s += A[i, c] * zp[c]
        v[i] = s
        tol = classify_tol * scale[i]
        side[i] = 1 if abs(s - upper[i]) <= tol else (-1 if abs(s - lower[i]) <= tol else 0)
        face[i] = rows[i, IS_E] != 0 or (rows[i, TASK] != 0 and side[i] == 1) or (
            rows[i, INEQ] != 0 and side[i] != 0)
    for o in range(objt.shape[0]):  # a multi-row task is met when all its rows are
        met = True
        for i in range(objt[o, O_START], objt[o, O_STOP]):
            met = met and face[i] != 0
        for i in range(objt[o, O_START], objt[o, O_STOP]):
            face[i] = face[i] != 0 and (met or objt[o, O_EQ] == 0
                                        or objt[o, O_STOP] - objt[o, O_START] == 1)
    Z = np.empty((n, n))  # the freedom left (orthonormal columns Z[:, :nz])
    for c in range(n):
        for q in range(n):
            Z[c, q] = 1.0 if c == q else 0.0
    nz = n
    N = np.empty((n, n + 1))  # a step's solution (column 0) and null space
    tgt = np.empty(m, dtype=np.int64)  # per row of a step: 1 its upper bound, -1 lower, 0 none
    for o in range(-1, objt.shape[0]):  # -1: the face
        a0 = 0 if o < 0 else objt[o, O_START]
        b0 = m if o < 0 else objt[o, O_STOP]
        eq = o >= 0 and objt[o, O_EQ] != 0
        if o >= 0 and (nz == 0 or (eq and (b0 <= a0 or face[a0]))):
            if nz == 0:
                break
            continue
        mo = 0
        for i in range(a0, b0):
            tol = classify_tol * scale[i]
            if o < 0:
                tgt[i] = 0 if not face[i] else (1 if side[i] == 1 else -1)
            else:
                tgt[i] = 1 if eq or v[i] > upper[i] + tol else (
                    -1 if v[i] < lower[i] - tol else 0)
            mo += tgt[i] != 0
        if mo == 0:
            continue
        M = np.empty((mo, nz))
        X = np.empty((mo, 1))
        big = 0.0
        omax = 1.0
        k = 0
        for i in range(a0, b0):
            if tgt[i] == 0:
                continue
            f = upper[i] if tgt[i] == 1 else lower[i]
            if o < 0:
                f -= v[i]
            else:
                for c in range(n):
                    f -= A[i, c] * zp[c]
                    omax = max(omax, abs(A[i, c]))
            X[k, 0] = f
            for q in range(nz):
                if o < 0:
                    f = A[i, q]
                else:
                    f = 0.0
                    for c in range(n):
                        f += A[i, c] * Z[c, q]
                M[k, q] = f
                big = max(big, abs(f))
            k += 1
        if o >= 0 and big <= rank_tol * omax:
            continue
        # the minimum-norm least squares of M y = X and M's null space (docstring)
        perm = np.empty(nz, dtype=np.int64)
        _qr(M, X, nz > 0, perm)
        k = 0
        while k < min(mo, nz) and abs(M[k, k]) > rank_tol * abs(M[0, 0]):
            k += 1
        WT = np.empty((nz, k))
        Q2T = np.empty((nz, nz))
        for j in range(nz):
            for i in range(k):
                WT[j, i] = M[i, j]
            for i in range(nz):
                Q2T[j, i] = 1.0 if i == j else 0.0
        perm2 = np.empty(k, dtype=np.int64)
        _qr(WT, Q2T, nz < 0, perm2)
        u = np.empty(k)
        for i in range(k):  # T^T u = (Q^T e)[:k]
            s = X[i, 0]
            for j in range(i):
                s -= WT[j, i] * u[j]
            u[i] = s / WT[i, i]
        for j in range(nz):
            s = 0.0
            for i in range(k):
                s += Q2T[i, j] * u[i]
            N[perm[j], 0] = s
            for q in range(nz - k):
                N[perm[j], 1 + q] = Q2T[k + q, j]
        # z += Z y, Z <- Z (null space)
        Zn = np.empty((n, nz - k))
        for c in range(n):
            f = N[c, 0]
            if o >= 0:
                f = 0.0
                for q in range(nz):
                    f += Z[c, q] * N[q, 0]
            zp[c] += f
            for q2 in range(nz - k):
                f = N[c, 1 + q2]
                if o >= 0:
                    f = 0.0
                    for q in range(nz):
                        f += Z[c, q] * N[q, 1 + q2]
                Zn[c, q2] = f
        Z = Zn
        nz -= k
        for i in range(m if o < 0 else 0):  # the face's residuals
            if face[i]:
                f = -(upper[i] if side[i] == 1 else lower[i])
                for c in range(n):
                    f += A[i, c] * zp[c]
                if abs(f) > 1e3 * feas_tol * scale[i]:
                    return False
    return True
