"""One image's marker update, steps (3)-(7) of :mod:`.ekf`, as one compiled function.

At 4 markers the numpy update is about seventy small calls, and each costs around a microsecond
of interpreter overhead whatever its size: the arithmetic itself is a few thousand flops.
Compiled with numba (when it is installed; ``cache=True`` keeps the machine code on disk, so
only the first start compiles) the whole update costs about ten microseconds.
:func:`frame_update` is that kernel; :class:`.ekf.Ekf` calls it when numba is importable and the
update mode is ``stacked``, and otherwise runs its numpy steps, which are the reference:
test/core/test_update_kernel.py checks that both give the same state, covariance, innovations,
S, NIS and gate decisions to rounding (random states and maps, gated markers, the iterated
update, a covariance that is not positive definite, non-finite input).

Per marker j (seed (9), :func:`.model.linearize_markers`): h_j = D_CB D(alpha) (r_G_j - r) - c_C,
H_j = [-D_CB D, 0, (D_CB dD/dalpha_k (r_G_j - r))_k, 0, 0]. Then, with R = blockdiag(Rm):
    S = H P H^T + R;  NIS_j = nu_j^T S_jj^-1 nu_j  (kept: NIS_j <= gate; NaN fails)
    on the kept rows:  S = L L^T (Cholesky),  K^T = S^-1 (H P),  x+ = x + K nu,
    P+ = A + (K S - (H P)^T) K^T  with  A = P - K (H P), symmetrised.
The last line is the Joseph form (I - K H) P (I - K H)^T + K R K^T, re-associated (expand it and
use S = H P H^T + R); it holds for any K. The iterated EKF step (7) relinearises at x+ while the
bound of :func:`.ekf._second_order_error` exceeds a tenth of the smallest measurement sigma,
with the innovation taken about the prior, nu = y - h(x_lin) - H (x - x_lin), on the kept markers.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["AVAILABLE", "frame_update"]

try:                                                   # numba is optional (see module docstring)
    from numba import njit
    AVAILABLE = True
except ImportError:                                    # pragma: no cover - exercised without numba
    AVAILABLE = False


def _linearize(x, G, D_CB, c_C, rows, h, H):
    """h (q, 3) and H (3q, 15) of the markers ``rows`` of G at x (zeros elsewhere in H)."""
    cf, sf = math.cos(x[6]), math.sin(x[6])
    ct, st = math.cos(x[7]), math.sin(x[7])
    cp, sp = math.cos(x[8]), math.sin(x[8])
    B = np.empty((3, 12))
    B[0, 0], B[0, 1], B[0, 2] = cp * ct, cp * st * sf + sp * cf, -cp * st * cf + sp * sf
    B[1, 0], B[1, 1], B[1, 2] = -sp * ct, -sp * st * sf + cp * cf, sp * st * cf + cp * sf
    B[2, 0], B[2, 1], B[2, 2] = st, -ct * sf, ct * cf
    for r in range(3):                                 # dD/dphi = [0, -D col 2, D col 1]
        B[r, 3], B[r, 4], B[r, 5] = 0.0, -B[r, 2], B[r, 1]
    B[0, 6], B[0, 7], B[0, 8] = -cp * st, cp * ct * sf, -cp * ct * cf
    B[1, 6], B[1, 7], B[1, 8] = sp * st, -sp * ct * sf, sp * ct * cf
    B[2, 6], B[2, 7], B[2, 8] = ct, st * sf, -st * cf
    for c in range(3):                                 # dD/dpsi = [D row 1; -D row 0; 0]
        B[0, 9 + c], B[1, 9 + c], B[2, 9 + c] = B[1, c], -B[0, c], 0.0
    M = D_CB @ B
    H[:, :] = 0.0
    for j in rows:
        d0, d1, d2 = G[j, 0] - x[0], G[j, 1] - x[1], G[j, 2] - x[2]
        for r in range(3):
            h[j, r] = M[r, 0] * d0 + M[r, 1] * d1 + M[r, 2] * d2 - c_C[r]
            H[3 * j + r, 0], H[3 * j + r, 1], H[3 * j + r, 2] = -M[r, 0], -M[r, 1], -M[r, 2]
            for k in range(3):
                o = 3 + 3 * k
                H[3 * j + r, 6 + k] = M[r, o] * d0 + M[r, o + 1] * d1 + M[r, o + 2] * d2


def _gain_update(x, P, H, nu, S, kept):
    """Steps (5)-(6) on the rows of the markers ``kept``: (ok, x+, P+)."""
    n = P.shape[0]
    mk = 3 * kept.size
    rows = np.empty(mk, np.int64)
    for i in range(kept.size):
        rows[3 * i], rows[3 * i + 1], rows[3 * i + 2] = 3 * kept[i], 3 * kept[i] + 1, 3 * kept[i] + 2
    Hk = np.empty((mk, n))
    nuk = np.empty(mk)
    Sk = np.empty((mk, mk))
    for i in range(mk):
        nuk[i] = nu[rows[i] // 3, rows[i] % 3]
        Hk[i, :] = H[rows[i], :]
        for jj in range(mk):
            Sk[i, jj] = S[rows[i], rows[jj]]
    HP = Hk @ P
    L = np.zeros((mk, mk))                             # (5) S = L L^T
    for i in range(mk):
        for jj in range(i + 1):
            s = Sk[i, jj]
            for k in range(jj):
                s -= L[i, k] * L[jj, k]
            if i == jj:
                if not s > 0.0:
                    return False, x, P
                L[i, i] = math.sqrt(s)
            else:
                L[i, jj] = s / L[jj, jj]
    KT = HP.copy()                                     # K^T = S^-1 HP: two triangular solves
    for c in range(n):
        for i in range(mk):
            s = KT[i, c]
            for k in range(i):
                s -= L[i, k] * KT[k, c]
            KT[i, c] = s / L[i, i]
        for i in range(mk - 1, -1, -1):
            s = KT[i, c]
            for k in range(i + 1, mk):
                s -= L[k, i] * KT[k, c]
            KT[i, c] = s / L[i, i]
    K = KT.T.copy()
    x_new = x + K @ nuk                                # (6)
    P_new = (P - K @ HP) + (K @ Sk - HP.T) @ KT
    for i in range(n):
        for jj in range(i + 1, n):
            v = 0.5 * (P_new[i, jj] + P_new[jj, i])
            P_new[i, jj] = v
            P_new[jj, i] = v
    return True, x_new, P_new


def _frame_update(x, P, Y, G, Rm, D_CB, c_C, gate, max_iterations):
    """The whole update of one image (module docstring).

    Returns ``(status, x+, P+, nu (q, 3), S (3q, 3q), nis (q,), keep (q,), iterations)``:
    status 1 applied, 0 nothing kept (x, P returned), -1 the kept S is not positive definite
    (x, P returned), -2 some observation is non-finite or its R not positive definite (nothing
    computed: the caller finds out which, with reasons).
    """
    q = Y.shape[0]
    n = P.shape[0]
    nu = np.zeros((q, 3))
    S = np.zeros((3 * q, 3 * q))
    nis = np.full(q, np.inf)
    keep = np.zeros(q, np.bool_)
    d2_max, var_min = 0.0, np.inf
    for j in range(q):                                 # usable? (as Ekf.check_observation)
        for r in range(3):
            if not (math.isfinite(Y[j, r]) and math.isfinite(G[j, r])):
                return -2, x, P, nu, S, nis, keep, 0
            for c in range(3):
                if not math.isfinite(Rm[j, r, c]):
                    return -2, x, P, nu, S, nis, keep, 0
        a, d, f = Rm[j, 0, 0], Rm[j, 1, 1], Rm[j, 2, 2]
        b = 0.5 * (Rm[j, 0, 1] + Rm[j, 1, 0])
        c = 0.5 * (Rm[j, 0, 2] + Rm[j, 2, 0])
        e = 0.5 * (Rm[j, 1, 2] + Rm[j, 2, 1])
        if not (a > 0.0 and a * d - b * b > 0.0
                and a * (d * f - e * e) + b * (c * e - b * f) + c * (b * e - c * d) > 0.0):
            return -2, x, P, nu, S, nis, keep, 0
        d2_max = max(d2_max, Y[j, 0] ** 2 + Y[j, 1] ** 2 + Y[j, 2] ** 2)
        var_min = min(var_min, a, d, f)
    h = np.empty((q, 3))
    H = np.empty((3 * q, n))
    _linearize(x, G, D_CB, c_C, np.arange(q), h, H)
    nu[:, :] = Y - h                                   # (3)
    HP = H @ P
    S[:, :] = HP @ H.T
    for j in range(q):
        for a_ in range(3):
            for b_ in range(3):
                S[3 * j + a_, 3 * j + b_] += Rm[j, a_, b_]
    n_keep = 0
    for j in range(q):                                 # (4): NIS by the adjugate of S_jj
        k = 3 * j
        a, b, c = S[k, k], S[k, k + 1], S[k, k + 2]
        d, e, f = S[k + 1, k + 1], S[k + 1, k + 2], S[k + 2, k + 2]
        u, v, w = nu[j, 0], nu[j, 1], nu[j, 2]
        A0, B0, C0 = d * f - e * e, c * e - b * f, b * e - c * d
        det = a * A0 + b * B0 + c * C0
        if det > 0.0:
            D0, E0, F0 = a * f - c * c, b * c - a * e, a * d - b * b
            nis[j] = (A0 * u * u + D0 * v * v + F0 * w * w
                      + 2.0 * (B0 * u * v + C0 * u * w + E0 * v * w)) / det
        keep[j] = nis[j] <= gate
        if keep[j]:
            n_keep += 1
    if n_keep == 0:
        return 0, x, P, nu, S, nis, keep, 0
    kept = np.flatnonzero(keep)
    ok, x_new, P_new = _gain_update(x, P, H, nu, S, kept)
    if not ok:
        return -1, x, P, nu, S, nis, keep, 1
    iterations = 1
    if max_iterations > 1:                             # (7) the iterated EKF
        d_max = math.sqrt(d2_max)
        tol = 0.1 * math.sqrt(var_min)
        x_lin = x
        h2 = np.empty((q, 3))
        H2 = np.empty((3 * q, n))
        nu2 = np.zeros((q, 3))
        S2 = np.zeros((3 * q, 3 * q))
        while iterations < max_iterations:
            da = max(abs(x_new[6] - x_lin[6]), abs(x_new[7] - x_lin[7]), abs(x_new[8] - x_lin[8]))
            dr = max(abs(x_new[0] - x_lin[0]), abs(x_new[1] - x_lin[1]), abs(x_new[2] - x_lin[2]))
            if not da * (dr + d_max * da) > tol:
                break
            x_lin = x_new
            _linearize(x_lin, G, D_CB, c_C, kept, h2, H2)
            dx = x - x_lin
            HPl = H2 @ P
            S2[:, :] = HPl @ H2.T
            for j in kept:
                for r in range(3):
                    s = 0.0
                    for k in range(n):
                        s += H2[3 * j + r, k] * dx[k]
                    nu2[j, r] = Y[j, r] - h2[j, r] - s
                    for c in range(3):
                        S2[3 * j + r, 3 * j + c] += Rm[j, r, c]
            ok, x_new, P_new = _gain_update(x, P, H2, nu2, S2, kept)
            iterations += 1
            if not ok:
                return -1, x, P, nu, S, nis, keep, iterations
    return 1, x_new, P_new, nu, S, nis, keep, iterations


if AVAILABLE:
    _linearize = njit(cache=True, nogil=True)(_linearize)
    _gain_update = njit(cache=True, nogil=True)(_gain_update)
    frame_update = njit(cache=True, nogil=True)(_frame_update)
else:                                                  # pragma: no cover
    frame_update = None
