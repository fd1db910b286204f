"""The Kalman update, steps (3)-(7) of :mod:`.ekf`: one implementation for every measurement.

* :func:`cholesky`, :func:`positive_definite`: the one positivity test (of R and of S).
* :func:`block_nis` / :func:`gate_blocks`: step (4), ``NIS_j = nu_j^T S_jj^-1 nu_j`` per
  measurement block (3 dof for (7), 8 for the corners, 1 for the marker yaw), kept where
  ``NIS_j <= gate`` (NaN fails).
* :func:`gain_step`: steps (5)-(6), ``K^T = S^-1 (H P)`` by Cholesky, ``x+ = x + K nu`` and the
  Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, evaluated re-associated as
  ``(P - K H P) + (K S - (H P)^T) K^T`` (expand it and use ``S = H P H^T + R``; it holds for
  any K), symmetrised. :func:`kalman_update` builds S for it; :func:`sequential_update`
  applies blocks one after the other about one linearisation (equal to the stacked update,
  R being block diagonal).
* :func:`frame_update`: one image's measurements (7) of seed (9) (:func:`.model.fill_markers`),
  gated, applied stacked or sequentially, iterated (7): relinearised at x+ while the bound of
  :func:`second_order_error` exceeds a tenth of the smallest measurement sigma, with the
  innovation taken about the prior, ``nu = y - h(x_lin) - H (x - x_lin)``, on the kept markers.

Everything here is plain Python that numba compiles (:func:`.jit.compiled`); without numba the
same functions run as they are.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .jit import AVAILABLE, compiled
from .model import fill_markers
from .state import ATT, N_STATE, POS

__all__ = ["AVAILABLE", "FrameSolution", "GainStep", "cholesky_into", "cholesky",
           "positive_definite", "positive_definite_blocks", "innovation_blocks", "block_nis",
           "gate_blocks", "gain_step", "kalman_update", "sequential_update", "second_order_error",
           "finite_state", "frame_update"]


class GainStep(NamedTuple):
    """Steps (5)-(6): ``ok`` False (x, P returned unchanged) when S is not positive definite."""

    ok: bool
    x: np.ndarray
    P: np.ndarray


class FrameSolution(NamedTuple):
    """:func:`frame_update`'s answer. ``usable``: every observation finite with R positive
    definite (False: nothing was computed, the caller finds out which and why); ``applied``:
    the kept markers moved x and P (False: x, P are the prior, because every marker was gated,
    ``keep`` all False, or because the kept markers' S was not positive definite). Then x+ (15,),
    P+ (15, 15), innovations nu (q, 3) and S (3q, 3q) at the prior, NIS (q,), gate decisions
    (q,), linearisations used."""

    usable: bool
    applied: bool
    x: np.ndarray
    P: np.ndarray
    nu: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    keep: np.ndarray
    iterations: int


def cholesky_into(S, L):
    """Factor ``(S + S^T) / 2 = L L^T`` into the lower triangle of L (m, m); False (L partial)
    when that is not positive definite or not finite."""
    m = S.shape[0]
    for i in range(m):
        for j in range(i + 1):
            s = 0.5 * (S[i, j] + S[j, i])
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    return True


def cholesky(S):
    """``(ok, L)`` with ``(S + S^T) / 2 = L L^T``, L lower triangular; ok False (L partial) when
    that is not positive definite or not finite."""
    L = np.zeros(S.shape)
    return cholesky_into(S, L), L


def positive_definite(R) -> bool:
    """Whether the symmetric part of R is positive definite (and finite)."""
    return cholesky(R)[0]


def positive_definite_blocks(R_blocks):
    """:func:`positive_definite` of each block of R_blocks (q, m, m): (q,) booleans."""
    q, m = R_blocks.shape[0], R_blocks.shape[1]
    out = np.zeros(q, np.bool_)
    L = np.zeros((m, m))
    for j in range(q):
        out[j] = cholesky_into(R_blocks[j], L)
    return out


def innovation_blocks(H, P, R):
    """Step (3)'s ``S_j = H_j P H_j^T + R_j`` (q, m, m) of q measurement blocks, H (q, m, n),
    P (n, n), R (q, m, m); each block on its own (its gate, step (4))."""
    S = np.empty(R.shape)
    for j in range(H.shape[0]):
        S[j] = (H[j] @ P) @ H[j].T + R[j]
    return S


def _forward_norm2(L, b, w):
    """``|L^-1 b|^2`` for lower-triangular L, with w (m,) as workspace."""
    v = 0.0
    for i in range(b.shape[0]):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * w[k]
        w[i] = s / L[i, i]
        v += w[i] * w[i]
    return v


def _cholesky_solve(L, B):
    """``S^-1 B`` (m, n) from the Cholesky factor L of S: two triangular solves per column."""
    m = B.shape[0]
    X = B.copy()
    for i in range(m):              # row by row, all columns at once (contiguous rows of X)
        for k in range(i):          # L y = B
            _row_minus(X, i, k, L[i, k])
        _row_divide(X, i, L[i, i])
    for i in range(m - 1, -1, -1):  # L^T x = y
        for k in range(i + 1, m):
            _row_minus(X, i, k, L[k, i])
        _row_divide(X, i, L[i, i])
    return X


def _row_minus(X, i, k, a):
    """``X[i] -= a X[k]``."""
    for c in range(X.shape[1]):
        X[i, c] -= a * X[k, c]


def _row_divide(X, i, d):
    """``X[i] /= d``."""
    for c in range(X.shape[1]):
        X[i, c] /= d


def block_nis(S_blocks, nu):
    """Step (4): ``nu_j^T S_j^-1 nu_j`` per block, S_blocks (q, m, m), nu (q, m); inf where a
    block is not positive definite or anything is not finite."""
    q, m = nu.shape
    out = np.full(q, np.inf)
    L, w = np.zeros((m, m)), np.empty(m)
    for j in range(q):
        if cholesky_into(S_blocks[j], L):
            v = _forward_norm2(L, nu[j], w)
            if math.isfinite(v):
                out[j] = v
    return out


def gate_blocks(S_blocks, nu, gate):
    """``(nis (q,), keep (q,))``: :func:`block_nis` and the chi-square gate ``nis <= gate``."""
    nis = block_nis(S_blocks, nu)
    return nis, nis <= gate


def gain_step(x, P, H, HP, S, nu, n_est):
    """Steps (5)-(6) for innovation nu (m,), Jacobian H (m, n), ``HP = H P`` and
    ``S = H P H^T + R`` (m, m): a :class:`GainStep` (module docstring). Only the first
    ``n_est`` states move: the gain of the others is zero (considered states, Schmidt; the
    Joseph form keeps P exact for that gain)."""
    ok, L = cholesky(S)                                                       # (5)
    if not ok:
        return GainStep(False, x, P)
    KT = _cholesky_solve(L, HP)
    for c in range(n_est, KT.shape[1]):
        KT[:, c] = 0.0
    K = KT.T.copy()
    x_new = x + K @ nu                                                        # (6)
    P_new = (P - K @ HP) + (K @ S - HP.T) @ KT
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P_new[i, j] + P_new[j, i])
            P_new[i, j] = v
            P_new[j, i] = v
    return GainStep(True, x_new, P_new)


def kalman_update(x, P, H, nu, R, n_est):
    """Steps (5)-(6) for any linearised measurement: nu (m,), H (m, n), R (m, m); the first
    ``n_est`` states move (:func:`gain_step`)."""
    HP = H @ P
    return gain_step(x, P, H, HP, HP @ H.T + R, nu, n_est)


def sequential_update(x, P, H, nu, R_blocks, n_est):
    """The blocks of nu (q m,), H (q m, n), R_blocks (q, m, m) applied one after the other, all
    linearised at x (the innovation of each taken w.r.t. the running estimate): the stacked
    update's result, R being block diagonal."""
    m = R_blocks.shape[1]
    x0 = x
    for i in range(R_blocks.shape[0]):
        Hi = H[m * i:m * i + m].copy()
        step = kalman_update(x, P, Hi, nu[m * i:m * i + m] - Hi @ (x - x0), R_blocks[i].copy(),
                             n_est)
        if not step.ok:
            return step
        x, P = step.x, step.P
    return GainStep(True, x, P)


def finite_state(x, P):
    """Whether every entry of x and the trace of P are finite (an update's result is taken only
    then)."""
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] + P[i, i]
    return math.isfinite(s)


def second_order_error(x_new, x_lin, d_max):
    """Bound on the neglected second-order terms of (9) for the change x_lin -> x_new [m]:
    attitude change times (position change + range times attitude change)."""
    da, dr = 0.0, 0.0
    for k in range(3):
        da = max(da, abs(x_new[ATT.start + k] - x_lin[ATT.start + k]))
        dr = max(dr, abs(x_new[POS.start + k] - x_lin[POS.start + k]))
    return da * (dr + d_max * da)


def _usable(Y, G, Rm):
    """``(ok, largest squared range, smallest variance)`` of the observations: ok False when one
    is non-finite or its R not positive definite."""
    d2_max, var_min = 0.0, np.inf
    L = np.zeros((3, 3))
    for j in range(Y.shape[0]):
        for r in range(3):
            if not (math.isfinite(Y[j, r]) and math.isfinite(G[j, r])):
                return False, d2_max, var_min
        if not cholesky_into(Rm[j], L):
            return False, d2_max, var_min
        d2_max = max(d2_max, Y[j, 0] ** 2 + Y[j, 1] ** 2 + Y[j, 2] ** 2)
        var_min = min(var_min, Rm[j, 0, 0], Rm[j, 1, 1], Rm[j, 2, 2])
    return True, d2_max, var_min


def _kept_system(x, x_lin, P, Y, G, Rm, D_CB, c_C, kept, Hd):
    """``(H, HP, S, nu)`` of the markers ``kept`` linearised at x_lin, the innovation about x:
    ``nu = y - h(x_lin) - H (x - x_lin)`` (``y - h(x)`` at the prior). A state longer than the
    15 navigation states carries the time offset t_d last: marker j then predicts
    ``h_j + Hd_j t_d`` (:mod:`.time_offset`; Y holds ``y + Hd s``)."""
    mk = 3 * kept.size
    h = np.empty((kept.size, 3))
    H = np.empty((mk, x.shape[0]))
    fill_markers(x_lin, G, D_CB, c_C, kept, h, H)
    if x.shape[0] > N_STATE:
        for i in range(kept.size):
            for r in range(3):
                h[i, r] += Hd[kept[i], r] * x_lin[N_STATE]
                H[3 * i + r, N_STATE] = Hd[kept[i], r]
    nu = np.empty(mk)
    for i in range(kept.size):
        for r in range(3):
            nu[3 * i + r] = Y[kept[i], r] - h[i, r]
    if x_lin is not x:
        nu -= H @ (x - x_lin)
    HP = H @ P
    S = HP @ H.T
    for i in range(kept.size):
        for r in range(3):
            for c in range(3):
                S[3 * i + r, 3 * i + c] += Rm[kept[i], r, c]
    return H, HP, S, nu


def _apply(x, P, H, HP, S, nu, Rm, kept, sequential, n_est):
    """Steps (5)-(6) on the kept markers, stacked or one after the other."""
    if sequential:
        return sequential_update(x, P, H, nu, Rm[kept], n_est)
    return gain_step(x, P, H, HP, S, nu, n_est)


def _gate_markers(x, P, Y, G, Rm, D_CB, c_C, gate, Hd):
    """Steps (3)-(4) for every marker at the prior: ``(H, HP, S (3q, 3q), nu (3q,), nis, keep)``."""
    q = Y.shape[0]
    H, HP, S, nu = _kept_system(x, x, P, Y, G, Rm, D_CB, c_C, np.arange(q), Hd)  # (3)
    S_blocks = np.empty((q, 3, 3))
    for j in range(q):
        S_blocks[j] = S[3 * j:3 * j + 3, 3 * j:3 * j + 3]
    nis, keep = gate_blocks(S_blocks, nu.reshape(q, 3), gate)                   # (4)
    return H, HP, S, nu, nis, keep


def _frame_update(x, P, Y, G, Rm, D_CB, c_C, gate, max_iterations, sequential, Hd, n_est):
    """One image's update (module docstring): Y (q, 3) measured, G (q, 3) mapped positions,
    Rm (q, 3, 3) their covariances; with the time offset appended to x, Hd (q, 3) its column
    (:func:`_kept_system`; otherwise unused, may be empty) and ``n_est`` the states that move
    (:func:`gain_step`). The fields of a :class:`FrameSolution` as a plain tuple (numba returns
    no NamedTuple of the caller's class): ``FrameSolution(*out)``."""
    q = Y.shape[0]
    usable, d2_max, var_min = _usable(Y, G, Rm)
    if not usable:
        return (False, False, x, P, np.zeros((q, 3)), np.zeros((3 * q, 3 * q)),
                np.full(q, np.inf), np.zeros(q, np.bool_), 0)
    H, HP, S, nu, nis, keep = _gate_markers(x, P, Y, G, Rm, D_CB, c_C, gate, Hd)
    kept = np.flatnonzero(keep)
    nu_q = nu.reshape(q, 3)
    if kept.size == 0:
        return (True, False, x, P, nu_q, S, nis, keep, 0)
    if kept.size < q:
        H, HP, Sk, nuk = _kept_system(x, x, P, Y, G, Rm, D_CB, c_C, kept, Hd)
    else:
        Sk, nuk = S, nu
    step = _apply(x, P, H, HP, Sk, nuk, Rm, kept, sequential, n_est)
    iterations = 1
    d_max, tol = math.sqrt(d2_max), 0.1 * math.sqrt(var_min)
    x_lin = x
    while step.ok and iterations < max_iterations and \
            second_order_error(step.x, x_lin, d_max) > tol:                  # (7)
        x_lin = step.x
        H, HP, Sk, nuk = _kept_system(x, x_lin, P, Y, G, Rm, D_CB, c_C, kept, Hd)
        step = _apply(x, P, H, HP, Sk, nuk, Rm, kept, sequential, n_est)
        iterations += 1
    if not step.ok:
        return (True, False, x, P, nu_q, S, nis, keep, iterations)
    return (True, True, step.x, step.P, nu_q, S, nis, keep, iterations)


frame_update = compiled(_frame_update)
positive_definite_c = compiled(positive_definite)
positive_definite_blocks_c = compiled(positive_definite_blocks)
innovation_blocks_c = compiled(innovation_blocks)
gate_blocks_c = compiled(gate_blocks)
kalman_update_c = compiled(kalman_update)
sequential_update_c = compiled(sequential_update)
finite_state_c = compiled(finite_state)
