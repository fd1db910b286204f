"""One IMU interval of :meth:`.ekf.Ekf.predict`, steps (1)-(2), as one function.

It strings together the model's equations (:func:`.model.propagate`, :func:`.model.fill_F`,
:func:`.model.transition_matrix`, :func:`.model.half_process_noise`); :func:`.jit.compiled`
hands numba these very functions, so the compiled and the plain path (without numba) run one
source. With ``Qd = (Phi Qc Phi^T + Qc) dt/2`` (:mod:`.model`) step (2) is
``P = Phi (P + Qc dt/2) Phi^T + Qc dt/2``, symmetrised.
"""
from __future__ import annotations

import numpy as np

from .jit import AVAILABLE, compiled
from .model import fill_F, half_process_noise, propagate, transition_matrix
from .state import ATT, N_STATE

__all__ = ["AVAILABLE", "compiled", "predict_step"]


def _predict_step(x, P, u0, u1, dt, g, Qc_const, q_gyr, cross):
    """Steps (1)-(2) over ``dt`` from x (15,), P (15, 15) with the body-frame readings u0, u1
    (6 floats each) at the interval's ends: ``(ok, x+, P+, cross+)``, ok False when a number
    came out non-finite (only reachable at the Euler singularity; the caller keeps its state).
    ``cross`` (m, 15): the cross covariances of m constant states (the time offset of
    :mod:`.time_offset`; m = 0 without) with the 15, propagated as ``Phi c``."""
    um = ((u0[0] + u1[0]) * 0.5, (u0[1] + u1[1]) * 0.5, (u0[2] + u1[2]) * 0.5,
          (u0[3] + u1[3]) * 0.5, (u0[4] + u1[4]) * 0.5, (u0[5] + u1[5]) * 0.5)
    Phi = transition_matrix(fill_F(np.zeros((N_STATE, N_STATE)), x, um), dt)
    Qh = half_process_noise(Qc_const, x, q_gyr, dt)
    m = propagate(x, u0, u1, dt, g)                                          # (1)
    x_new = x.copy()
    for i in range(ATT.stop):                                                  # r, v, alpha
        x_new[i] = m[i]
    P_new = Phi @ (P + Qh) @ Phi.T                                            # (2)
    tr = 0.0
    for i in range(N_STATE):
        for j in range(i, N_STATE):
            v = 0.5 * (P_new[i, j] + P_new[j, i]) + Qh[i, j]
            P_new[i, j] = v
            P_new[j, i] = v
        tr += P_new[i, i]
    a = ATT.start
    ok = np.isfinite(x_new[a] + x_new[a + 1] + x_new[a + 2]) and np.isfinite(tr)
    return ok, x_new, P_new, cross @ Phi.T


predict_step = compiled(_predict_step)
