"""The Extended Kalman Filter of seed (8)-(9): predict at every IMU sample, update per image.

Steps are numbered as in the textbook (Bar-Shalom, Li, Kirubarajan, "Estimation with
Applications to Tracking and Navigation", 2001, sections 5.2 and 10.3):

Predict (one IMU interval, see :mod:`.model` for the discretisation):
    (1) x(k+1|k) = x(k|k) integrated with f of (8)
    (2) P(k+1|k) = Phi P Phi^T + Qd
Update (all markers of one image, linearised once at the prior):
    (3) nu = y - h(x),  S = H P H^T + R                innovation and its covariance
    (4) NIS = nu^T S^-1 nu <= chi2_3(p)                 gate per marker
    (5) K = P H^T S^-1                                   gain
    (6) x = x + K nu,  P = (I - K H) P (I - K H)^T + K R K^T   (Joseph form, then symmetrised)
    (7) after a large correction, relinearise at the new estimate and repeat (5)-(6) from the
        prior: the iterated EKF (Bar-Shalom et al. 10.5.2). ``update.max_iterations = 1`` gives
        the plain EKF.

With ``update.measurement: corners`` a marker that carries its corners is measured by them
instead (:mod:`.corners`: 8 dof per marker, gated at chi2_8(p)), through the same gain (5) and
Joseph form (6), all markers of the image linearised at one point (applied one after the other
about it, :func:`_sequential_update`, which equals the stacked update) and iterated as in (7);
markers without corners (the ideal signal-level simulator's) keep measurement (7).

Rejected inputs never touch the state; each rejection is counted by reason.
"""
from __future__ import annotations

import math
from collections import Counter
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

from .config import EstimatorConfig
from .corners import block_nis, corner_arrays, corner_noise, has_corners, linearize_corners
from .marker_yaw import yaw_measurements
from .measurements import ImuSample, MarkerFrame, MarkerObservation
from .model import (_F_CONST, _F_IDX, SINGULARITY_COS, F_matrix, attitude_noise_entries,
                    linearize_markers, propagate_mean, transition_matrix)
from .predict_kernel import predict_step as _PREDICT
from .state import BIAS_ACC, BIAS_GYR, N_STATE, VEL
from .update_kernel import frame_update as _KERNEL



class PredictResult(NamedTuple):
    """What one IMU sample did: accepted, or rejected with a reason (state untouched).

    (NamedTuples here rather than frozen dataclasses: as immutable, and cheaper to build, which
    counts at the IMU rate and per marker.)
    """

    accepted: bool
    reason: str | None = None
    dt: float = 0.0


class UpdateResult(NamedTuple):
    """One marker's update: innovation nu (dof,), S (dof, dof), NIS, gate decision, reason and
    the measurement's dof: 3 for measurement (7) (nu in m), 8 for the corners (nu in normalised
    image coordinates, :mod:`.corners`)."""

    marker_id: int
    innovation: np.ndarray
    S: np.ndarray
    nis: float
    accepted: bool
    reason: str | None = None
    dof: int = 3


class FrameUpdate(NamedTuple):
    """One image's update: per-marker results, in input order."""

    t: float
    results: tuple[UpdateResult, ...]

    @property
    def n_accepted(self) -> int:
        return sum(r.accepted for r in self.results)

    @property
    def n_rejected(self) -> int:
        return len(self.results) - self.n_accepted

    @property
    def nis_accepted(self) -> float:
        """Sum of the NIS of the accepted markers (chi-square with :attr:`dof_accepted` dof)."""
        return float(sum(r.nis for r in self.results if r.accepted))

    @property
    def dof_accepted(self) -> int:
        """Degrees of freedom of the accepted markers' measurements (3 or 8 each)."""
        return sum(r.dof for r in self.results if r.accepted)


class EkfSnapshot(NamedTuple):
    """A frozen copy of everything the filter carries from one step to the next."""

    t: float
    x: np.ndarray
    P: np.ndarray
    u_last: tuple[float, ...] | None    # last body-frame IMU reading [a, omega], held until the next


_OK = PredictResult(True)
_ATT_IDX = np.array([r * N_STATE + c for r in range(6, 9) for c in range(6, 9)])


class Ekf:
    """The seed's EKF. Not thread-safe: one owner feeds it in stamp order.

    ``x`` (15,) and ``P`` (15, 15) are replaced by new arrays at every step and never edited in
    place, so that snapshots and published estimates can share them without copies.
    """

    def __init__(self, config: EstimatorConfig | None = None):
        self.config = config or EstimatorConfig.default()
        c = self.config
        self._g = c.gravity
        self._Q = c.Q_c
        self._D_BI = c.D_BI
        self._imu_is_body = bool(np.allclose(c.D_BI, np.eye(3)))
        self._gate = c.gate_nis
        self._gate_1 = NormalDist().inv_cdf(0.5 + 0.5 * c.gate_probability) ** 2   # 1 dof
        self._corners = c.update_measurement == "corners"
        self._gate_8 = c.gate_nis_dof(8)
        self._max_iterations = c.update_max_iterations
        self._use_kernel = _KERNEL is not None and c.update_mode == "stacked"
        self._D_CB = c.D_CB
        self._r_B_CB = c.r_B_CB
        self._c_C = c.D_CB @ c.r_B_CB
        self.set_process_noise_scale(1.0)
        self.counters: Counter[str] = Counter()
        self.t: float | None = None
        self.x = np.zeros(N_STATE)
        self.P = c.initial_covariance()
        self._u_last: tuple[float, ...] | None = None
        self._warm_up()

    def _warm_up(self) -> None:
        """Call the compiled steps once with arguments of exactly the types and memory layouts
        the filter passes them, so that numba compiles (or loads from its cache) the versions
        used now: otherwise the first image (or IMU sample) would, with the GIL held, which
        stalled the node's IMU thread for 2.7 s after the kernel's source changed."""
        if _PREDICT is not None:
            u = (0.0, 0.0, float(self._g), 0.0, 0.0, 0.0)
            _PREDICT(np.zeros(N_STATE), np.eye(N_STATE), u, u, 0.005, self._g, self._Qc_const,
                     _F_CONST, _F_IDX, _ATT_IDX, self._q_gyr)
        if self._use_kernel:
            obs = MarkerObservation(0, np.array([0.0, 0.0, 1.0]), np.eye(3) * 1e-4, np.zeros(3))
            Y, R, G = _stack_observations([obs])
            _KERNEL(np.zeros(N_STATE), np.eye(N_STATE), Y, G, R, self._D_CB, self._c_C,
                    self._gate, self._max_iterations)

    # ---- life cycle -----------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self.t is not None

    def initialize(self, t: float, x0: np.ndarray, P0: np.ndarray | None = None,
                   imu: ImuSample | None = None) -> None:
        """Start at time ``t`` [s] from state ``x0`` (15,) and covariance ``P0`` (15, 15).

        ``imu``, if given, is the reading held from ``t`` to the next sample (otherwise the
        first predicted sample is held back over its own interval).
        """
        x0 = np.asarray(x0, dtype=float).reshape(N_STATE)
        P0 = self.config.initial_covariance() if P0 is None else np.asarray(P0, float)
        if not (math.isfinite(t) and np.all(np.isfinite(x0)) and np.all(np.isfinite(P0))):
            raise ValueError("initial time, state and covariance must be finite")
        if P0.shape != (N_STATE, N_STATE):
            raise ValueError(f"P0 must be ({N_STATE}, {N_STATE}), got {P0.shape}")
        P0 = 0.5 * (P0 + P0.T)
        try:
            np.linalg.cholesky(P0)
        except np.linalg.LinAlgError:
            raise ValueError("P0 must be positive definite") from None
        self.t = float(t)
        self.x = x0.copy()
        self.P = P0.copy()
        self._u_last = None if imu is None else self._to_body(imu)

    def reset(self) -> None:
        """Back to uninitialised; counters are kept."""
        self.t = None
        self._u_last = None
        self.x = np.zeros(N_STATE)
        self.P = self.config.initial_covariance()

    def snapshot(self) -> EkfSnapshot:
        """The current state, without copying: the filter replaces ``x`` and ``P`` at every step
        and never edits them in place, so a snapshot stays valid (and costs nothing)."""
        assert self.t is not None, "snapshot of an uninitialised filter"
        return EkfSnapshot(self.t, self.x, self.P, self._u_last)

    def restore(self, snap: EkfSnapshot) -> None:
        self.t = snap.t
        self.x = snap.x
        self.P = snap.P
        self._u_last = snap.u_last

    # ---- predict --------------------------------------------------------------------------
    def check_imu(self, sample: ImuSample) -> str | None:
        """Why ``sample`` cannot be used, or None. Does not look at time."""
        a, w = sample.accel, sample.gyro
        ax, ay, az = float(a[0]), float(a[1]), float(a[2])
        wx, wy, wz = float(w[0]), float(w[1]), float(w[2])
        na2 = ax * ax + ay * ay + az * az
        nw2 = wx * wx + wy * wy + wz * wz
        if not (math.isfinite(na2) and math.isfinite(nw2) and math.isfinite(sample.t)):
            return "imu_non_finite"
        c = self.config
        if na2 > c.imu_max_accel ** 2:
            return "imu_accel_out_of_range"
        if nw2 > c.imu_max_gyro ** 2:
            return "imu_gyro_out_of_range"
        return None

    def _to_body(self, sample: ImuSample) -> tuple[float, ...]:
        """u = [a_meas, omega_meas] in body coordinates, 6 floats: the IMU mounting applied."""
        a, w = sample.accel, sample.gyro
        if self._imu_is_body:
            return (float(a[0]), float(a[1]), float(a[2]), float(w[0]), float(w[1]), float(w[2]))
        D = self._D_BI
        return tuple((D @ np.asarray(a, float)).tolist() + (D @ np.asarray(w, float)).tolist())

    def _reject(self, reason: str, dt: float = 0.0) -> PredictResult:
        self.counters[reason] += 1
        return PredictResult(False, reason, dt)

    def predict(self, sample: ImuSample) -> PredictResult:
        """Propagate from the filter time to ``sample.t`` with seed (8); see :mod:`.model`.

        The readings are held linear between the previous sample and this one. Rejected
        (state untouched, counted): non-finite or absurd readings, a stamp not after the filter
        time. A gap longer than ``imu.max_dt`` is bridged in steps of ``imu.max_dt`` holding
        the previous reading, and counted as ``imu_gap``.
        """
        if self.t is None:
            return self._reject("not_initialized")
        reason = self.check_imu(sample)
        if reason is not None:
            return self._reject(reason)
        dt = sample.t - self.t
        if dt <= 0.0:
            return self._reject("imu_duplicate_stamp" if dt == 0.0 else "imu_out_of_order", dt)
        u1 = self._to_body(sample)
        u0 = self._u_last if self._u_last is not None else u1
        max_dt = self.config.imu_max_dt
        if dt > max_dt:
            self.counters["imu_gap"] += 1
            n = int(math.ceil(dt / max_dt - 1e-9))
            h = dt / n
            for _ in range(n - 1):
                self._step(u0, u0, h)
            self._step(u0, u1, h)
        else:
            self._step(u0, u1, dt)
        self.t = float(sample.t)
        self._u_last = u1
        if abs(math.cos(self.x[7])) < SINGULARITY_COS:
            self.counters["near_euler_singularity"] += 1
        return _OK if dt <= max_dt else PredictResult(True, "imu_gap", dt)

    def _step(self, u0: tuple[float, ...], u1: tuple[float, ...], dt: float) -> None:
        if _PREDICT is not None:                   # compiled (predict_kernel), same steps
            ok, x_new, P_new = _PREDICT(self.x, self.P, u0, u1, dt, self._g, self._Qc_const,
                                        _F_CONST, _F_IDX, _ATT_IDX, self._q_gyr)
            if ok:
                self.x, self.P = x_new, P_new
            else:
                self.counters["predict_non_finite"] += 1
            return
        self._step_numpy(u0, u1, dt)

    def _step_numpy(self, u0: tuple[float, ...], u1: tuple[float, ...], dt: float) -> None:
        """One interval in numpy: the reference for :mod:`.predict_kernel`."""
        x = self.x
        F = F_matrix(x, [(a + b) * 0.5 for a, b in zip(u0, u1)])
        Phi = transition_matrix(F, dt)
        Qh = self._half_process_noise(x, dt)
        x_new = propagate_mean(x, u0, u1, dt, self._g)                    # (1)
        # (2) with Qd = (Phi Qc Phi^T + Qc) dt/2:  P = Phi (P + Qc dt/2) Phi^T + Qc dt/2
        P = Phi @ (self.P + Qh) @ Phi.T
        P += Qh
        if not (math.isfinite(float(x_new[6:9].sum())) and math.isfinite(float(P.trace()))):
            # Only reachable at the Euler singularity; keep the last good state.
            self.counters["predict_non_finite"] += 1
            return
        self.x = x_new
        P += P.T
        P *= 0.5
        self.P = P

    def set_process_noise_scale(self, scale: float) -> None:
        """Use ``scale`` times the configured PSDs Q of seed (8) (all four: accelerometer and
        gyro white noise, both bias random walks) from the next predict on. 1 is the
        configuration; :mod:`.adaptation` sets it from the innovations."""
        c = self.config
        self.process_noise_scale = float(scale)
        self._q_gyr = scale * c.gyro_noise_density ** 2
        Qc = np.zeros((N_STATE, N_STATE))
        Qc[VEL, VEL] = np.eye(3) * (scale * c.accel_noise_density ** 2)
        Qc[BIAS_ACC, BIAS_ACC] = np.eye(3) * (scale * c.accel_bias_random_walk ** 2)
        Qc[BIAS_GYR, BIAS_GYR] = np.eye(3) * (scale * c.gyro_bias_random_walk ** 2)
        self._Qc_const = Qc

    def _half_process_noise(self, x: np.ndarray, dt: float) -> np.ndarray:
        """``Qc dt / 2`` with ``Qc = G Q G^T`` (seed 8), by blocks.

        G is block diagonal and each 3-block of Q a multiple of I: the velocity block is
        ``q_a D^T D = q_a I``, the attitude block ``q_g A A^T``, the biases ``q I``.
        """
        Qh = self._Qc_const * (0.5 * dt)
        Qh.put(_ATT_IDX, attitude_noise_entries(float(x[7]), self._q_gyr * 0.5 * dt))
        return Qh

    # ---- update ---------------------------------------------------------------------------
    def update(self, frame: MarkerFrame) -> FrameUpdate:
        """Apply all markers of one image (seed 9) at the current filter time.

        Each marker is gated on its own NIS against the prior (3 dof, ``gate.probability``);
        the accepted ones are then applied together, stacked or sequentially per
        ``update.mode`` (identical results: both linearise once at the prior). Stacked, with
        numba installed, the steps run compiled (:mod:`.update_kernel`; same results).
        With ``update.measurement: corners`` the markers that carry corners are measured by them
        (:meth:`_update_corners`), after measurement (7) of any that do not.
        """
        obs = frame.observations
        if not obs:
            return FrameUpdate(frame.t, ())
        if self.t is None:
            self.counters["not_initialized"] += len(obs)
            return FrameUpdate(frame.t, tuple(_rejected(o.marker_id, "not_initialized") for o in obs))
        if self._corners:
            with_c = [has_corners(o) for o in obs]
            if any(with_c):
                results: list[UpdateResult | None] = [None] * len(obs)
                rest = [i for i, c in enumerate(with_c) if not c]
                if rest:
                    fu = self._update_positions(MarkerFrame(frame.t, tuple(obs[i] for i in rest)))
                    for i, r in zip(rest, fu.results):
                        results[i] = r
                idx = [i for i, c in enumerate(with_c) if c]
                for i, r in zip(idx, self._update_corners([obs[i] for i in idx])):
                    results[i] = r
                return FrameUpdate(frame.t, tuple(results))  # type: ignore[arg-type]
        return self._update_positions(frame)

    def _update_positions(self, frame: MarkerFrame) -> FrameUpdate:
        """Measurement (7) of every marker of ``frame`` (:meth:`update`), the filter running."""
        obs = frame.observations
        arrays = _stack_observations(obs)
        results: list[UpdateResult | None] = [None] * len(obs)
        if arrays is not None and self._use_kernel:
            out = self._kernel(*arrays)
            if out[0] != -2:                        # -2: some observation is unusable
                self._apply_kernel(obs, range(len(obs)), results, out)
                return FrameUpdate(frame.t, tuple(results))  # type: ignore[arg-type]
        if arrays is not None and _all_usable(*arrays):
            valid = list(range(len(obs)))          # the usual case: one vectorised check
        else:
            arrays = None
            reasons = [self.check_observation(o) for o in obs]
            valid = [i for i, r in enumerate(reasons) if r is None]
            results = [None if r is None else _rejected(obs[i].marker_id, r)
                       for i, r in enumerate(reasons)]
            for r in reasons:
                if r is not None:
                    self.counters[r] += 1
        if valid:
            if arrays is None:
                arrays = _stack_observations([obs[i] for i in valid])
            if self._use_kernel:
                self._apply_kernel(obs, valid, results, self._kernel(*arrays))
            else:
                self._update_valid(obs, valid, results, *arrays)
        return FrameUpdate(frame.t, tuple(results))  # type: ignore[arg-type]

    def _kernel(self, Y: np.ndarray, Rm: np.ndarray, r_G: np.ndarray) -> tuple:
        return _KERNEL(self.x, self.P, Y, r_G, Rm, self._D_CB, self._c_C, self._gate,
                       self._max_iterations)

    def _apply_kernel(self, obs, valid, results: list, out: tuple) -> None:
        """Results and new state from :func:`.update_kernel.frame_update`'s answer."""
        status, x_new, P_new, nu, S, nis, keep, iterations = out
        nis_l, keep_l = nis.tolist(), keep.tolist()
        for j, i in enumerate(valid):
            ok = keep_l[j]
            if not ok:
                self.counters["marker_gated"] += 1
            k = 3 * j
            results[i] = UpdateResult(obs[i].marker_id, nu[j], S[k:k + 3, k:k + 3], nis_l[j], ok,
                                      None if ok else "marker_gated")
        if status == 0:
            return
        if iterations > 1:
            self.counters["update_iterated"] += 1
        self._accept(x_new, P_new, status == 1, valid, results)

    def _accept(self, x_new: np.ndarray, P_new: np.ndarray, ok: bool, valid, results: list) -> None:
        """Take the updated state if it is finite; otherwise keep the prior and say why."""
        if ok and math.isfinite(float(x_new.sum())) and math.isfinite(float(P_new.trace())):
            self.x, self.P = _normalize_angles(x_new), P_new
            return
        self.counters["update_non_finite"] += 1
        for i in valid:
            r = results[i]
            if r.accepted:
                results[i] = UpdateResult(r.marker_id, r.innovation, r.S, r.nis, False,
                                          "update_non_finite")

    def _update_corners(self, obs) -> list[UpdateResult]:
        """The corners of the markers ``obs`` (all :func:`.corners.has_corners`): each gated on
        its 8-dof NIS against the prior, the accepted ones applied together, all linearised at
        the same point, relinearised (iterated EKF, up to ``update.max_iterations``) while the
        model's curvature over the correction exceeds a tenth of the smallest corner sigma:
        ``|h(x+) - h(x_lin) - H (x+ - x_lin)|``. Applied marker after marker about that common
        linearisation (:func:`_sequential_update`: the stacked update's result, R being block
        diagonal): one 8q x 8q solve for a dozen markers ran multi-threaded in BLAS and took
        30 ms on the loaded 2-core machine, twelve 8 x 8 solves take well under one.
        Returns the results in the order of ``obs``."""
        results: list[UpdateResult] = [None] * len(obs)  # type: ignore[list-item]
        y, C, r_G, R_GM, size = corner_arrays(obs)
        finite = (np.isfinite(y).all(1) & np.isfinite(C).reshape(len(obs), -1).all(1)
                  & np.isfinite(r_G).all(1) & np.isfinite(R_GM).reshape(len(obs), -1).all(1))
        positive = np.ones(len(obs), bool)
        try:
            if finite.all():
                np.linalg.cholesky(C)                  # the usual case: all at once
        except np.linalg.LinAlgError:
            positive[:] = False
        valid = []
        for i, o in enumerate(obs):
            reason = None if finite[i] else "marker_non_finite"
            if reason is None and not (positive[i] and finite.all()):
                try:
                    np.linalg.cholesky(C[i])
                except np.linalg.LinAlgError:
                    reason = "marker_covariance_not_positive"
            if reason is None:
                valid.append(i)
            else:
                self.counters[reason] += 1
                results[i] = UpdateResult(o.marker_id, np.full(8, np.nan), np.full((8, 8), np.nan),
                                          math.nan, False, reason, 8)
        if not valid:
            return results
        if len(valid) < len(obs):
            y, C, r_G, R_GM, size = y[valid], C[valid], r_G[valid], R_GM[valid], size[valid]
        x, P = self.x, self.P
        sigma_m = self.config.map_position_sigma
        lin = (self._D_CB, self._r_B_CB, self._c_C)
        h, H, J_m = linearize_corners(x, r_G, R_GM, size, *lin)
        R = corner_noise(C, J_m, sigma_m)
        nu = y - h                                                                    # (3)
        S_blocks = (H @ P) @ H.transpose(0, 2, 1) + R
        nis = block_nis(S_blocks, nu)                                                 # (4)
        keep = nis <= self._gate_8
        for j, i in enumerate(valid):
            ok = bool(keep[j])
            if not ok:
                self.counters["marker_gated"] += 1
            results[i] = UpdateResult(obs[i].marker_id, nu[j], S_blocks[j], float(nis[j]), ok,
                                      None if ok else "marker_gated", 8)
        if not keep.any():
            return results
        y, C, r_G, R_GM, size = y[keep], C[keep], r_G[keep], R_GM[keep], size[keep]
        h, H, R = h[keep], H[keep], R[keep]
        tol = 0.1 * math.sqrt(float(np.min(np.diagonal(R, axis1=1, axis2=2))))
        try:
            x_new, P_new = _sequential_update(x, P, H.reshape(-1, N_STATE), y - h, R)  # (5)-(6)
            iterations = 1
            x_lin = x
            while iterations < self._max_iterations:                                  # (7)
                h2, H2, J2 = linearize_corners(x_new, r_G, R_GM, size, *lin)
                curvature = h2 - h - (H @ (x_new - x_lin))
                if not float(np.max(np.abs(curvature))) > tol:
                    break
                x_lin, h, H = x_new, h2, H2
                nu2 = y - h - H @ (x - x_lin)                  # the innovation about the prior
                x_new, P_new = _sequential_update(x, P, H.reshape(-1, N_STATE), nu2,
                                                  corner_noise(C, J2, sigma_m))
                iterations += 1
            if iterations > 1:
                self.counters["update_iterated"] += 1
        except np.linalg.LinAlgError:
            self._accept(x, P, False, valid, results)
            return results
        self._accept(x_new, P_new, True, valid, results)
        return results

    def update_marker_yaw(self, observations) -> int:
        """The in-plane rotation of the given markers (:mod:`.marker_yaw`), each gated at the
        filter's gate probability (1 dof), the accepted ones applied together. Returns how many
        were applied; the gated ones are counted as ``marker_yaw_gated``."""
        nu, H, var = yaw_measurements(self.x, observations, self._D_CB)
        if nu.size == 0:
            return 0
        S = np.einsum("ij,jk,ik->i", H, self.P, H) + var
        keep = nu * nu / S <= self._gate_1
        self.counters["marker_yaw_gated"] += int((~keep).sum())
        if not keep.any():
            return 0
        try:
            x_new, P_new = linear_update(self.x, self.P, nu[keep], H[keep], np.diag(var[keep]))
        except np.linalg.LinAlgError:
            self.counters["update_non_finite"] += 1
            return 0
        if not (math.isfinite(float(x_new.sum())) and math.isfinite(float(P_new.trace()))):
            self.counters["update_non_finite"] += 1
            return 0
        self.x, self.P = _normalize_angles(x_new), P_new
        return int(keep.sum())

    def check_observation(self, obs: MarkerObservation) -> str | None:
        """Why one observation cannot be used, or None."""
        y, R, r = obs.r_C_iC, obs.R_C, obs.r_G_iG
        if np.shape(y) != (3,) or np.shape(R) != (3, 3) or np.shape(r) != (3,):
            return "marker_bad_shape"
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(R)) and np.all(np.isfinite(r))):
            return "marker_non_finite"
        R = 0.5 * (np.asarray(R, float) + np.asarray(R, float).T)
        try:
            np.linalg.cholesky(R)
        except np.linalg.LinAlgError:
            return "marker_covariance_not_positive"
        return None

    def _update_valid(self, obs, valid: list[int], results: list, Y: np.ndarray, Rm: np.ndarray,
                      r_G: np.ndarray) -> None:
        """Gate and apply the usable observations ``valid``; Y, Rm, r_G stacked in that order.
        The numpy steps: the reference for :mod:`.update_kernel`, and the sequential mode."""
        x, P = self.x, self.P
        h, H = linearize_markers(x, r_G, self._D_CB, self._r_B_CB, self._c_C)        # (9)
        nu = Y - h                                                                    # (3)
        Rb = _block_diag(Rm)
        HP = H @ P
        S = HP @ H.T
        S += Rb
        S_rows = S.tolist()
        keep = []
        for j, (i, nuj) in enumerate(zip(valid, nu.tolist())):
            k = 3 * j
            r0, r1, r2 = S_rows[k], S_rows[k + 1], S_rows[k + 2]
            nis = _nis3(r0[k], r0[k + 1], r0[k + 2], r1[k + 1], r1[k + 2], r2[k + 2], nuj)  # (4)
            ok = nis <= self._gate                                                    # NaN fails
            keep.append(ok)
            if not ok:
                self.counters["marker_gated"] += 1
            results[i] = UpdateResult(obs[i].marker_id, nu[j], S[k:k + 3, k:k + 3], nis, ok,
                                      None if ok else "marker_gated")
        if not any(keep):
            return
        # for (7): the largest squared range and the smallest variance of the usable markers
        d_max = math.sqrt(float(np.max(np.sum(Y * Y, axis=1))))
        tol = 0.1 * math.sqrt(float(np.min(np.diagonal(Rm, axis1=1, axis2=2))))
        if not all(keep):
            sel = np.flatnonzero(keep)
            rows = (sel[:, None] * 3 + np.arange(3)).ravel()
            H, HP, nu, Rm, Y, r_G = H[rows], HP[rows], nu[sel], Rm[sel], Y[sel], r_G[sel]
            S = S[np.ix_(rows, rows)]
            Rb = Rb[np.ix_(rows, rows)]
        sequential = self.config.update_mode == "sequential"
        try:
            x_new, P_new = _linearized_update(x, P, H, HP, S, nu, Rm, Rb, sequential)
            # Iterated EKF (Gauss-Newton on the MAP cost): relinearise at the new estimate while
            # the second-order terms of (9) the correction implies exceed a tenth of the smallest
            # measurement sigma. After convergence this never triggers, so the cost stays one
            # linearisation; after a large correction (initialisation, outage) it matters.
            iterations = 1
            x_lin = x
            while iterations < self._max_iterations and \
                    _second_order_error(x_new, x_lin, d_max) > tol:
                x_lin = x_new
                h, H = linearize_markers(x_lin, r_G, self._D_CB, self._r_B_CB, self._c_C)
                nu = Y - h - (H @ (x - x_lin)).reshape(-1, 3)      # innovation about the prior
                HP = H @ P
                S = HP @ H.T
                S += Rb
                x_new, P_new = _linearized_update(x, P, H, HP, S, nu, Rm, Rb, sequential)
                iterations += 1
            if iterations > 1:
                self.counters["update_iterated"] += 1
        except np.linalg.LinAlgError:
            self._accept(x, P, False, valid, results)
            return
        self._accept(x_new, P_new, True, valid, results)


def _stack_observations(obs) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(Y (q, 3), R (q, 3, 3), r_G (q, 3)) of the observations, or None if a shape is wrong."""
    try:
        YG = np.array([(o.r_C_iC, o.r_G_iG) for o in obs], dtype=float)
        R = np.array([o.R_C for o in obs], dtype=float)
    except (ValueError, TypeError):
        return None
    q = len(obs)
    if YG.shape != (q, 2, 3) or R.shape != (q, 3, 3):
        return None
    return YG[:, 0], R, YG[:, 1]


def _all_usable(Y: np.ndarray, R: np.ndarray, G: np.ndarray) -> bool:
    """True when every observation is finite with a positive definite covariance."""
    if not (math.isfinite(float(Y.sum())) and math.isfinite(float(G.sum()))
            and math.isfinite(float(R.sum()))):
        return False
    for (a, b, c), (b2, d, e), (c2, e2, f) in R.tolist():
        b, c, e = (b + b2) * 0.5, (c + c2) * 0.5, (e + e2) * 0.5
        m2 = a * d - b * b
        if not (a > 0.0 and m2 > 0.0 and a * (d * f - e * e) + b * (c * e - b * f)
                + c * (b * e - c * d) > 0.0):
            return False
    return True


def _nis3(a: float, b: float, c: float, d: float, e: float, f: float, nu: list) -> float:
    """``nu^T S^-1 nu`` for the symmetric S = [[a, b, c], [b, d, e], [c, e, f]], by the adjugate;
    inf if S is not positive definite."""
    x, y, z = nu
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not det > 0.0:
        return math.inf
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return (A * x * x + D * y * y + F * z * z + 2.0 * (B * x * y + C * x * z + E * y * z)) / det


def _rejected(marker_id: int, reason: str) -> UpdateResult:
    return UpdateResult(marker_id, np.full(3, np.nan), np.full((3, 3), np.nan), math.nan, False, reason)


def _block_diag(Rm: np.ndarray) -> np.ndarray:
    m = Rm.shape[0]
    out = np.zeros((3 * m, 3 * m))
    for j in range(m):
        out[3 * j:3 * j + 3, 3 * j:3 * j + 3] = Rm[j]
    return out


def _joseph(P: np.ndarray, K: np.ndarray, H: np.ndarray, R: np.ndarray,
            HP: np.ndarray | None = None) -> np.ndarray:
    """(6) ``(I - K H) P (I - K H)^T + K R K^T``, symmetrised.

    Evaluated as ``A + (K R - A H^T) K^T`` with ``A = (I - K H) P = P - K (H P)``: the same
    expression re-associated so that every product is 15 x 3q rather than 15 x 15 (valid for any
    gain K, like the textbook form).
    """
    A = P - K @ (H @ P if HP is None else HP)
    P_new = A + (K @ R - A @ H.T) @ K.T
    P_new += P_new.T
    P_new *= 0.5
    return P_new


def _gain(S: np.ndarray, HP: np.ndarray) -> np.ndarray:
    """(5) ``K = P H^T S^-1`` from ``HP = H P``, via LAPACK's Cholesky solve (S is SPD). (The
    numpy path: without numba, or in sequential mode. scipy.linalg is imported when it first
    runs, not with the filter: 0.15 s of start-up that the compiled path does not need.)"""
    from scipy.linalg.lapack import dposv

    _, KT, info = dposv(S, HP)
    if info != 0:
        raise np.linalg.LinAlgError(f"innovation covariance not positive definite (info {info})")
    return KT.T


def linear_update(x: np.ndarray, P: np.ndarray, nu: np.ndarray, H: np.ndarray, R: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman update for any measurement linearised as innovation nu (m,), Jacobian H (m, 15)
    and noise covariance R (m, m): gain (5), state, Joseph form (6). Returns (x, P)."""
    HP = H @ P
    K = _gain(HP @ H.T + R, HP)                                                       # (5)
    return x + K @ nu, _joseph(P, K, H, R, HP)                                         # (6)


def _second_order_error(x_new: np.ndarray, x_lin: np.ndarray, d_max: float) -> float:
    """Bound on the neglected second-order terms of (9) for the change x_lin -> x_new: attitude
    times (position + range times attitude) [m]."""
    a, b = x_new[0:9].tolist(), x_lin[0:9].tolist()
    da = max(abs(a[6] - b[6]), abs(a[7] - b[7]), abs(a[8] - b[8]))
    dr = max(abs(a[0] - b[0]), abs(a[1] - b[1]), abs(a[2] - b[2]))
    return da * (dr + d_max * da)


def _linearized_update(x, P, H, HP, S, nu, Rm, Rb, sequential: bool):
    if sequential:
        return _sequential_update(x, P, H, nu, Rm)
    return _stacked_update(x, P, H, HP, S, nu, Rb)


def _stacked_update(x, P, H, HP, S, nu, R):
    """All accepted markers in one update: H (3q, 15), S and R (3q, 3q), nu (q, 3)."""
    K = _gain(S, HP)                                                                  # (5)
    return x + K @ nu.ravel(), _joseph(P, K, H, R, HP)                                 # (6)


def _sequential_update(x, P, H, nu, Rm):
    """One marker at a time, all linearised at the prior (so equal to the stacked update):
    nu (q, k), H (k q, 15), Rm (q, k, k), k = 3 for (7), 8 for the corners."""
    x0 = x
    k = Rm.shape[1]
    for i in range(nu.shape[0]):
        Hi = H[k * i:k * i + k]
        nu_i = nu[i] - Hi @ (x - x0)   # innovation w.r.t. the running estimate, same linearisation
        HP = Hi @ P
        K = _gain(HP @ Hi.T + Rm[i], HP)                                              # (5)
        x = x + K @ nu_i
        P = _joseph(P, K, Hi, Rm[i], HP)                                              # (6)
    return x, P


def _normalize_angles(x: np.ndarray) -> np.ndarray:
    """phi and psi wrapped to [-pi, pi), in place (a 2 pi shift leaves the covariance as it is)."""
    phi, psi = float(x[6]), float(x[8])
    if not (-math.pi <= phi < math.pi and -math.pi <= psi < math.pi):
        x[6] = (phi + math.pi) % (2 * math.pi) - math.pi
        x[8] = (psi + math.pi) % (2 * math.pi) - math.pi
    return x


__all__ = ["Ekf", "EkfSnapshot", "FrameUpdate", "PredictResult", "UpdateResult", "SINGULARITY_COS"]
