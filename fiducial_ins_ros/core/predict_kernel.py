"""One IMU interval of :meth:`.ekf.Ekf.predict` (steps (1)-(2)) as one compiled function.

The scalar parts are not rewritten here: :func:`compiled` hands numba the very functions the
numpy path runs (:func:`.model._f_entries`, :func:`.model._propagate`,
:func:`.model.attitude_noise_entries` and the rotation helpers they call), with their callees
bound to the compiled versions, so there is one source for the model. What is added is the
matrix part, ``Phi = I + F dt + (F dt)^2 / 2`` and ``P = Phi (P + Qc dt/2) Phi^T + Qc dt/2``
(:mod:`.model` docstring), in one call instead of about fifteen numpy calls. Used by
:class:`.ekf.Ekf` when numba is importable; test/core/test_predict_kernel.py checks it against
the numpy step.
"""
from __future__ import annotations

import types

import numpy as np

from . import model, rotations
from .update_kernel import AVAILABLE

__all__ = ["AVAILABLE", "compiled", "predict_step"]


def compiled(fn, **callees):
    """``fn`` compiled by numba (cached on disk), its global names ``callees`` rebound (numba
    cannot call plain Python functions)."""
    from numba import njit

    g = dict(fn.__globals__)
    g.update(callees)
    f = types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__, fn.__closure__)
    f.__qualname__ = "compiled_" + fn.__name__
    return njit(cache=True, nogil=True)(f)


def _predict_step(x, P, u0, u1, dt, g, Qc_const, F_const, F_idx, att_idx, q_gyr):
    """``(ok, x+, P+)`` for one interval; ok False when a number is not finite (the caller
    keeps its state)."""
    n = P.shape[0]
    um = ((u0[0] + u1[0]) * 0.5, (u0[1] + u1[1]) * 0.5, (u0[2] + u1[2]) * 0.5,
          (u0[3] + u1[3]) * 0.5, (u0[4] + u1[4]) * 0.5, (u0[5] + u1[5]) * 0.5)
    e = _f_entries(x, um)
    Fdt = F_const.copy()
    flat = Fdt.reshape(-1)
    for i in range(len(e)):
        flat[F_idx[i]] = e[i]
    Fdt *= dt
    Phi = Fdt @ Fdt
    for i in range(n):
        for j in range(n):
            Phi[i, j] = 0.5 * Phi[i, j] + Fdt[i, j]
        Phi[i, i] += 1.0
    Qh = Qc_const * (0.5 * dt)
    a = attitude_noise_entries(x[7], q_gyr * 0.5 * dt)
    qf = Qh.reshape(-1)
    for i in range(9):
        qf[att_idx[i]] = a[i]
    m = _propagate(x, u0, u1, dt, g)                    # (1)
    x_new = x.copy()
    for i in range(9):
        x_new[i] = m[i]
    P_new = Phi @ (P + Qh) @ Phi.T                       # (2)
    ok = np.isfinite(x_new[6] + x_new[7] + x_new[8])
    tr = 0.0
    for i in range(n):
        for j in range(i, n):
            v = 0.5 * (P_new[i, j] + P_new[j, i]) + Qh[i, j]
            P_new[i, j] = v
            P_new[j, i] = v
        tr += P_new[i, i]
    return ok and np.isfinite(tr), x_new, P_new


if AVAILABLE:
    _ccos = compiled(model.clamped_cos)
    _mul = compiled(model._mul)
    _dtt = compiled(model._DT_times)
    _f_entries = compiled(model._f_entries, clamped_cos=_ccos)
    _propagate = compiled(model._propagate, _mul=_mul, _DT_times=_dtt,
                          euler_entries=compiled(rotations.euler_entries),
                          frame_rotation_entries=compiled(rotations.frame_rotation_entries))
    attitude_noise_entries = compiled(model.attitude_noise_entries, clamped_cos=_ccos)
    predict_step = compiled(_predict_step, _f_entries=_f_entries, _propagate=_propagate,
                            attitude_noise_entries=attitude_noise_entries)
else:                                                  # pragma: no cover
    predict_step = None
