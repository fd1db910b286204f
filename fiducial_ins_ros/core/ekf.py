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
about it, which equals the stacked update) and iterated as in (7); markers without corners (the
ideal signal-level simulator's) keep measurement (7).

Steps (1)-(2) are :func:`.predict_kernel.predict_step`; (3)-(7) are :mod:`.update_kernel`, the
one update implementation (gain, NIS, gate, Joseph form) that measurement (7), the corners, the
marker yaw and the start-up's pose fix all use. This module checks inputs, keeps the state and
turns the kernels' answers into the per-marker results.

Rejected inputs never touch the state; each rejection is counted by reason.
"""
from __future__ import annotations

import math
from collections import Counter
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

from .config import EstimatorConfig
from .corners import (corner_arrays, corner_noise, corner_rates, corners_G, finite_markers_c,
                      has_corners, linearize_corners)
from .marker_yaw import yaw_measurements
from .measurements import ImuSample, MarkerFrame, MarkerObservation
from .model import SINGULARITY_COS, linearize_markers
from .predict_kernel import predict_step
from .rotations import wrap_angle
from .state import ATT, BIAS_ACC, BIAS_GYR, N_STATE, VEL
from .time_offset import (Motion, TimeOffset, augmented, point_rates, split, translation_rate,
                          with_translation_noise)
from .update_kernel import (FrameSolution, GainStep, finite_state_c, frame_update,
                            gate_blocks_c, innovation_blocks_c, kalman_update_c,
                            positive_definite_blocks_c, positive_definite_c, sequential_update_c)

_NO_CROSS = np.zeros((0, N_STATE))       # no time offset: no cross covariance, no t_d column
_NO_HD = np.zeros((0, 3))


class PredictResult(NamedTuple):
    """What one IMU sample did: accepted, or rejected with a reason (state untouched)."""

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
    time_offset: TimeOffset | None = None   # t_d when it is estimated (:mod:`.time_offset`)


_OK = PredictResult(True)


class Ekf:
    """The seed's EKF. Not thread-safe: one owner feeds it in stamp order.

    ``x`` (15,) and ``P`` (15, 15) are replaced by new arrays at every step and never edited in
    place, so that snapshots and published estimates can share them without copies.
    """

    def __init__(self, config: EstimatorConfig | None = None):
        self.config = config or EstimatorConfig.default()
        c = self.config
        self._g = c.gravity
        self._D_BI = c.D_BI
        self._imu_is_body = bool(np.allclose(c.D_BI, np.eye(3)))
        self._gate = c.gate_nis
        self._gate_1 = NormalDist().inv_cdf(0.5 + 0.5 * c.gate_probability) ** 2   # 1 dof
        self._corners = c.update_measurement == "corners"
        self._gate_8 = c.gate_nis_dof(8)
        self._max_iterations = c.update_max_iterations
        self._sequential = c.update_mode == "sequential"
        self._D_CB = np.ascontiguousarray(c.D_CB, dtype=float)
        self._r_B_CB = c.r_B_CB
        self._c_C = self._D_CB @ c.r_B_CB
        Qc = np.zeros((N_STATE, N_STATE))      # the state-independent blocks of Qc = G Q G^T
        Qc[VEL, VEL] = np.eye(3) * c.accel_noise_density ** 2
        Qc[BIAS_ACC, BIAS_ACC] = np.eye(3) * c.accel_bias_random_walk ** 2
        Qc[BIAS_GYR, BIAS_GYR] = np.eye(3) * c.gyro_bias_random_walk ** 2
        self._Qc_unit = Qc                     # at scale 1 (:meth:`set_process_noise_scale`)
        self.set_process_noise_scale(1.0)
        self.counters: Counter[str] = Counter()
        self.t: float | None = None
        self.x = np.zeros(N_STATE)
        self.P = c.initial_covariance()
        self._u_last: tuple[float, ...] | None = None
        #: t_d, when ``camera.estimate_time_offset`` (:mod:`.time_offset`): set at the start
        self.time_offset: TimeOffset | None = None
        self._warm_up()

    def _warm_up(self) -> None:
        """Call every compiled step once with arguments of exactly the types and memory layouts
        the filter passes them, so that numba compiles (or loads from its cache) the versions
        used now: otherwise the first image or IMU sample would, with the GIL held (a stalled
        IMU thread in the node)."""
        u = (0.0, 0.0, float(self._g), 0.0, 0.0, 0.0)
        x, P = np.zeros(N_STATE), np.eye(N_STATE)
        predict_step(x, P, u, u, 0.005, self._g, self._Qc_const, self._q_gyr, _NO_CROSS)
        obs = MarkerObservation(0, np.array([0.0, 0.0, 1.0]), np.eye(3) * 1e-4, np.zeros(3))
        Y, R, G = _stack_observations([obs])
        frame_update(x, P, Y, G, R, self._D_CB, self._c_C, self._gate, self._max_iterations,
                     self._sequential, _NO_HD, N_STATE)
        positive_definite_c(R[0])
        positive_definite_blocks_c(np.eye(8)[None])
        h, H, J_m = linearize_corners(x, np.zeros((1, 3)), np.eye(3)[None], np.ones(1),
                                      self._D_CB, self._r_B_CB, self._c_C)
        linearize_markers(x, np.zeros((1, 3)), self._D_CB, self._r_B_CB)   # the watchers' (7)
        corners_G(np.zeros((1, 3)), np.eye(3)[None], np.ones(1))            # t_d's corner rates
        R8 = corner_noise(np.eye(8)[None], J_m, 1e-3)
        finite_markers_c(h, R8, np.zeros((1, 3)), np.eye(3)[None], np.ones(1))
        innovation_blocks_c(H, P, R8)
        gate_blocks_c(R, Y, self._gate)
        kalman_update_c(x, P, np.eye(3, N_STATE), Y[0], R[0], N_STATE)
        sequential_update_c(x, P, np.eye(3, N_STATE), Y[0], R, N_STATE)
        finite_state_c(x, P)

    # ---- life cycle -----------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self.t is not None

    @property
    def near_singularity(self) -> bool:
        """theta within :data:`.model.SINGULARITY_COS` of +-90 deg, where A(alpha) of seed (1)
        is singular and the attitude covariance unreliable."""
        return abs(math.cos(self.x[ATT.start + 1])) < SINGULARITY_COS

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
        P0 = np.ascontiguousarray(0.5 * (P0 + P0.T))
        if not positive_definite_c(P0):
            raise ValueError("P0 must be positive definite")
        self.t = float(t)
        self.x = x0.copy()
        self.P = P0
        self._u_last = None if imu is None else self._to_body(imu)
        c = self.config
        if c.camera_estimate_time_offset:       # kept over re-initialisations, like the biases
            self.time_offset = (
                TimeOffset.prior(c.camera_time_offset, c.camera_time_offset_sigma, t,
                                 c.camera_time_offset_hold) if self.time_offset is None
                else self.time_offset.restarted(t, c.camera_time_offset_hold))

    def reset(self) -> None:
        """Back to uninitialised; counters are kept."""
        self.t = None
        self._u_last = None
        self.x = np.zeros(N_STATE)
        self.P = self.config.initial_covariance()
        self.time_offset = None

    def snapshot(self) -> EkfSnapshot:
        """The current state, without copying: the filter replaces ``x`` and ``P`` at every step
        and never edits them in place, so a snapshot stays valid (and costs nothing)."""
        assert self.t is not None, "snapshot of an uninitialised filter"
        return EkfSnapshot(self.t, self.x, self.P, self._u_last, self.time_offset)

    def restore(self, snap: EkfSnapshot) -> None:
        self.t = snap.t
        self.x = snap.x
        self.P = snap.P
        self._u_last = snap.u_last
        self.time_offset = snap.time_offset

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

    def predict(self, sample: ImuSample, checked: bool = False) -> PredictResult:
        """Propagate from the filter time to ``sample.t`` with seed (8); see :mod:`.model`.

        The readings are held linear between the previous sample and this one. Rejected
        (state untouched, counted): non-finite or absurd readings, a stamp not after the filter
        time. A gap longer than ``imu.max_dt`` is bridged in steps of ``imu.max_dt`` holding
        the previous reading, and counted as ``imu_gap``. ``checked``: the caller has had the
        reading pass :meth:`check_imu` already (:class:`.history.FilterHistory`'s samples).
        """
        if self.t is None:
            return self._reject("not_initialized")
        reason = None if checked else self.check_imu(sample)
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
        if self.near_singularity:
            self.counters["near_euler_singularity"] += 1
        return _OK if dt <= max_dt else PredictResult(True, "imu_gap", dt)

    def _step(self, u0: tuple[float, ...], u1: tuple[float, ...], dt: float) -> None:
        """Steps (1)-(2) over one interval; a non-finite result (only reachable at the Euler
        singularity) keeps the last good state."""
        td = self.time_offset
        ok, x, P, cross = predict_step(self.x, self.P, u0, u1, dt, self._g, self._Qc_const,
                                       self._q_gyr, _NO_CROSS if td is None else td.cross[None])
        if ok:
            self.x, self.P = x, P
            if td is not None:
                self.time_offset = td._replace(cross=cross[0])
        else:
            self.counters["predict_non_finite"] += 1

    def set_process_noise_scale(self, scale: float) -> None:
        """Use ``scale`` times the configured PSDs Q of seed (8) (all four: accelerometer and
        gyro white noise, both bias random walks) from the next predict on. 1 is the
        configuration; :mod:`.adaptation` sets it from the innovations."""
        c = self.config
        self.process_noise_scale = float(scale)
        self._q_gyr = scale * c.gyro_noise_density ** 2
        self._Qc_const = self._Qc_unit * scale

    # ---- update ---------------------------------------------------------------------------
    def update(self, frame: MarkerFrame, rate: np.ndarray | None = None) -> FrameUpdate:
        """Apply all markers of one image (seed 9) at the current filter time.

        Each marker is gated on its own NIS against the prior (3 dof, ``gate.probability``);
        the accepted ones are then applied together, stacked or sequentially per
        ``update.mode`` (identical results: both linearise once at the prior), by
        :func:`.update_kernel.frame_update`. With ``update.measurement: corners`` the markers
        that carry corners are measured by them (:meth:`_update_corners`), after measurement (7)
        of any that do not. With the time offset estimated, ``rate`` is the gyro's mean around
        the image in body coordinates (:meth:`.history.FilterHistory.mean_body_rate`; default:
        the last reading) and the update runs on the state with t_d appended.
        """
        obs = frame.observations
        if not obs:
            return FrameUpdate(frame.t, ())
        if self.t is None:
            self.counters["not_initialized"] += len(obs)
            return FrameUpdate(frame.t, tuple(_rejected(o.marker_id, "not_initialized") for o in obs))
        motion = self.motion(frame, rate)
        with_c = [has_corners(o) for o in obs] if self._corners else []
        if not any(with_c):
            return self._update_positions(frame, motion)
        results: list[UpdateResult | None] = [None] * len(obs)
        rest = [i for i, c in enumerate(with_c) if not c]
        if rest:
            fu = self._update_positions(MarkerFrame(frame.t, tuple(obs[i] for i in rest)), motion)
            for i, r in zip(rest, fu.results):
                results[i] = r
        idx = [i for i, c in enumerate(with_c) if c]
        for i, r in zip(idx, self._update_corners([obs[i] for i in idx], motion)):
            results[i] = r
        return FrameUpdate(frame.t, tuple(results))  # type: ignore[arg-type]

    def motion(self, frame: MarkerFrame, rate: np.ndarray | None = None) -> Motion | None:
        """With t_d estimated: the :class:`~.time_offset.Motion` at the current state (the
        bias-corrected body rate for its Jacobian, the offset s the frame's stamp was moved by,
        the translation's rate and t_d's variance), as :meth:`update` takes it; None
        otherwise. What watches an update (:mod:`.policy`) asks for it at the prior, with the
        same ``rate``, to judge the frame as the update did (:func:`position_innovations`)."""
        if self.time_offset is None:
            return None
        if rate is None:                        # the last reading (none yet: at rest)
            rate = self._u_last[3:6] if self._u_last is not None else (0.0, 0.0, 0.0)
        w = np.asarray(rate, float) - self.x[BIAS_GYR]
        return Motion(w, float(frame.time_offset), translation_rate(self.x, self._D_CB),
                      float(self.time_offset.var), len(frame.observations))

    def _working_state(self) -> tuple[np.ndarray, np.ndarray, int]:
        """``(x, P, n_est)`` an update works on: the 15 navigation states, or with t_d appended
        (:func:`.time_offset.augmented`), t_d moving only after its hold (``n_est``)."""
        td = self.time_offset
        if td is None:
            return self.x, self.P, N_STATE
        xa, Pa = augmented(self.x, self.P, td)
        return xa, Pa, N_STATE + 1 if self.t >= td.free_from else N_STATE

    def _update_positions(self, frame: MarkerFrame, motion=None) -> FrameUpdate:
        """Measurement (7) of every marker of ``frame`` (:meth:`update`), the filter running."""
        obs = frame.observations
        arrays = _stack_observations(obs)
        results: list[UpdateResult | None] = [None] * len(obs)
        if arrays is not None:                      # the usual case: every marker usable
            solution = self._solve(*arrays, motion)
            if solution.usable:
                self._take(obs, range(len(obs)), results, solution)
                return FrameUpdate(frame.t, tuple(results))  # type: ignore[arg-type]
        valid = []
        for i, o in enumerate(obs):
            reason = self.check_observation(o)
            if reason is None:
                valid.append(i)
            else:
                self.counters[reason] += 1
                results[i] = _rejected(o.marker_id, reason)
        if valid:
            arrays = _stack_observations([obs[i] for i in valid])
            self._take(obs, valid, results, self._solve(*arrays, motion))
        return FrameUpdate(frame.t, tuple(results))  # type: ignore[arg-type]

    def _solve(self, Y: np.ndarray, Rm: np.ndarray, r_G: np.ndarray, motion=None
               ) -> FrameSolution:
        x, P, n_est = self._working_state()
        Hd, Y = time_offset_column(self.x, r_G, self._D_CB, motion, Y)
        Rm = with_translation_noise(Rm, motion)
        return FrameSolution(*frame_update(x, P, Y, r_G, Rm, self._D_CB, self._c_C, self._gate,
                                           self._max_iterations, self._sequential, Hd, n_est))

    def _take(self, obs, valid, results: list, solution: FrameSolution) -> None:
        """Per-marker results and the new state from :func:`.update_kernel.frame_update`."""
        nu, S = solution.nu, solution.S
        for j, (i, nis, ok) in enumerate(zip(valid, solution.nis.tolist(), solution.keep.tolist())):
            if not ok:
                self.counters["marker_gated"] += 1
            k = 3 * j
            results[i] = UpdateResult(obs[i].marker_id, nu[j], S[k:k + 3, k:k + 3], nis, ok,
                                      None if ok else "marker_gated")
        if not solution.keep.any():     # every marker gated: the prior stays
            return
        if solution.iterations > 1:
            self.counters["update_iterated"] += 1
        self._accept(solution.x, solution.P, solution.applied, valid, results)

    def _set_state(self, x: np.ndarray, P: np.ndarray) -> None:
        """Take an update's state, the working state of :meth:`_working_state`."""
        if x.shape[0] > N_STATE:
            x, P, self.time_offset = split(x, P, self.time_offset)
        self.x, self.P = _normalize_angles(x), P

    def _accept(self, x_new: np.ndarray, P_new: np.ndarray, ok: bool, valid, results: list) -> None:
        """Take the updated state if it is finite; otherwise keep the prior and say why."""
        if ok and finite_state_c(x_new, P_new):
            self._set_state(x_new, P_new)
            return
        self.counters["update_non_finite"] += 1
        for i in valid:
            r = results[i]
            if r.accepted:
                results[i] = UpdateResult(r.marker_id, r.innovation, r.S, r.nis, False,
                                          "update_non_finite")

    def _usable_corners(self, obs, results: list):
        """``(valid, arrays)``: indices of the corner observations that are finite with positive
        definite corner and position (7) covariances (the monitor and the adaptation read (7)
        for every accepted marker), and their :func:`.corners.corner_arrays`; the others get
        their rejection (counted) in ``results``."""
        arrays = corner_arrays(obs)
        R_C = np.array([o.R_C for o in obs], float)          # shapes: has_corners
        r_C = np.array([o.r_C_iC for o in obs], float)
        finite = (finite_markers_c(*arrays) & np.isfinite(R_C).reshape(len(obs), 9).all(1)
                  & np.isfinite(r_C).all(1))
        usable = finite.copy()
        if finite.any():
            usable[finite] = (positive_definite_blocks_c(np.ascontiguousarray(arrays[1][finite]))
                              & positive_definite_blocks_c(np.ascontiguousarray(R_C[finite])))
        if usable.all():
            return list(range(len(obs))), arrays
        for i in np.flatnonzero(~usable).tolist():
            reason = "marker_non_finite" if not finite[i] else "marker_covariance_not_positive"
            self.counters[reason] += 1
            results[i] = UpdateResult(obs[i].marker_id, np.full(8, np.nan),
                                      np.full((8, 8), np.nan), math.nan, False, reason, 8)
        return np.flatnonzero(usable).tolist(), tuple(a[usable] for a in arrays)

    def _corner_model(self, markers, motion):
        """``lin(x) -> (h (q, 8), H (q, 8, n), J_m)`` of the corners of ``markers`` (centres,
        attitudes, edges) at the working state x (:meth:`_working_state`): with t_d appended,
        ``h + rate (t_d - s)`` and t_d's column ``rate`` (:func:`.corners.corner_rates`, taken
        once at the prior)."""
        args = (*markers, self._D_CB, self._r_B_CB, self._c_C)
        if motion is None:
            return lambda x: linearize_corners(x, *args)
        col = corner_rates(self.x, *markers, self._D_CB, self._r_B_CB, motion.omega)
        s = motion.s

        def lin(x):
            h, H, J_m = linearize_corners(x[:N_STATE], *args)
            return (h + col * (x[N_STATE] - s), np.concatenate((H, col[:, :, None]), axis=2), J_m)
        return lin

    def _update_corners(self, obs, motion=None) -> list[UpdateResult]:
        """The corners of the markers ``obs`` (all :func:`.corners.has_corners`): each gated on
        its 8-dof NIS against the prior, the accepted ones applied together
        (:meth:`_apply_corners`). Returns the results in the order of ``obs``."""
        results: list[UpdateResult] = [None] * len(obs)  # type: ignore[list-item]
        valid, (y, C, r_G, R_GM, size) = self._usable_corners(obs, results)
        if not valid:
            return results
        x, P, _ = self._working_state()
        model = self._corner_model((r_G, R_GM, size), motion)
        h, H, J_m = model(x)
        R_td = self._translation_noise((r_G, R_GM, size), motion)
        R = corner_noise(C, J_m, self.config.map_position_sigma) + R_td
        nu = y - h                                                                    # (3)
        S_blocks = innovation_blocks_c(H, P, R)
        nis, keep = gate_blocks_c(S_blocks, nu, self._gate_8)                         # (4)
        for j, (i, ok) in enumerate(zip(valid, keep.tolist())):
            if not ok:
                self.counters["marker_gated"] += 1
            results[i] = UpdateResult(obs[i].marker_id, nu[j], S_blocks[j], float(nis[j]), ok,
                                      None if ok else "marker_gated", 8)
        if keep.any():
            if not keep.all():
                y, C, h, H, R = y[keep], C[keep], h[keep], H[keep], R[keep]
                R_td = R_td[keep] if motion is not None else R_td
                model = self._corner_model((r_G[keep], R_GM[keep], size[keep]), motion)
            step = self._apply_corners(y, C, model, h, H, R, R_td)
            self._accept(step.x, step.P, step.ok, valid, results)
        return results

    def _translation_noise(self, markers, motion) -> np.ndarray | float:
        """What t_d's uncertainty adds to the corners' R through the translation, ``q var(t_d)
        r r^T`` per marker (q, 8, 8), r its corners' rate from the velocity, q the markers
        (the error is common to them: :func:`.time_offset.with_translation_noise`, the same
        for positions); 0 without t_d."""
        if motion is None:
            return 0.0
        r = corner_rates(self.x, *markers, self._D_CB, self._r_B_CB, None, motion.v_rate)
        return (motion.markers * motion.var) * (r[:, :, None] * r[:, None, :])

    def _apply_corners(self, y, C, lin, h, H, R, R_td=0.0) -> GainStep:
        """Steps (5)-(7) for the kept corner measurements y (q, 8) with noise C (q, 8, 8),
        modelled by ``lin`` (:meth:`_corner_model`), linearised at the prior as h, H, R
        (``R_td``: t_d's part of R, :meth:`_translation_noise`, held at the prior's while the
        update relinearises).

        Applied marker after marker about one linearisation (:func:`.update_kernel.
        sequential_update`: the stacked result, R being block diagonal, at a fraction of one
        8q x 8q solve), relinearised (iterated EKF, up to ``update.max_iterations``) while the
        model's curvature over the correction exceeds a tenth of the smallest corner sigma:
        ``|h(x+) - h(x_lin) - H (x+ - x_lin)|``."""
        x, P, n_est = self._working_state()
        n = x.shape[0]
        tol = 0.1 * math.sqrt(float(np.min(np.diagonal(R, axis1=1, axis2=2))))
        step = sequential_update_c(x, P, H.reshape(-1, n), (y - h).ravel(), R, n_est)  # (5)-(6)
        iterations, x_lin = 1, x
        while step.ok and iterations < self._max_iterations:                          # (7)
            h2, H2, J2 = lin(step.x)
            if not float(np.max(np.abs(h2 - h - H @ (step.x - x_lin)))) > tol:
                break
            x_lin, h, H = step.x, h2, H2
            nu = y - h - H @ (x - x_lin)                        # the innovation about the prior
            step = sequential_update_c(x, P, H.reshape(-1, n), nu.ravel(),
                                       corner_noise(C, J2, self.config.map_position_sigma) + R_td,
                                       n_est)
            iterations += 1
        if iterations > 1:
            self.counters["update_iterated"] += 1
        return step

    def update_marker_yaw(self, observations) -> int:
        """The in-plane rotation of the given markers (:mod:`.marker_yaw`), each gated at the
        filter's gate probability (1 dof), the accepted ones applied together. Returns how many
        were applied; the gated ones are counted as ``marker_yaw_gated``."""
        nu, H, var = yaw_measurements(self.x, observations, self._D_CB)
        if nu.size == 0:
            return 0
        S = innovation_blocks_c(np.ascontiguousarray(H[:, None, :]), self.P,
                                np.ascontiguousarray(var[:, None, None]))            # (3)
        _, keep = gate_blocks_c(S, nu.reshape(-1, 1), self._gate_1)                  # (4)
        self.counters["marker_yaw_gated"] += int((~keep).sum())
        if not keep.any():
            return 0
        x, P, n_est = self._working_state()       # t_d's column zero: it moves by correlation
        Hk = np.zeros((int(keep.sum()), x.shape[0]))
        Hk[:, :N_STATE] = H[keep]
        step = kalman_update_c(x, P, Hk, nu[keep], np.diag(var[keep]), n_est)
        if not (step.ok and finite_state_c(step.x, step.P)):
            self.counters["update_non_finite"] += 1
            return 0
        self._set_state(step.x, step.P)
        return int(keep.sum())

    def check_observation(self, obs: MarkerObservation) -> str | None:
        """Why one observation cannot be used, or None."""
        y, R, r = obs.r_C_iC, obs.R_C, obs.r_G_iG
        if np.shape(y) != (3,) or np.shape(R) != (3, 3) or np.shape(r) != (3,):
            return "marker_bad_shape"
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(R)) and np.all(np.isfinite(r))):
            return "marker_non_finite"
        if not positive_definite_c(np.ascontiguousarray(R, dtype=float)):
            return "marker_covariance_not_positive"
        return None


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
    # contiguous copies, not strided views: numba compiles the update once per array layout
    return np.ascontiguousarray(YG[:, 0]), R, np.ascontiguousarray(YG[:, 1])


def time_offset_column(x: np.ndarray, r_G: np.ndarray, D_CB: np.ndarray, motion,
                       Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Hd (q, 3), Y + Hd s)``: measurement (7)'s column for t_d of the markers mapped at r_G
    (q, 3) seen from the navigation state x (15,) (:func:`.time_offset.point_rates` at the
    bias-corrected rate of ``motion``, :meth:`Ekf.motion`), and the measurements
    Y (q, 3) shifted by it, so that with t_d appended to the state marker j predicts
    ``h_j + Hd_j t_d`` against ``y_j + Hd_j s`` (:func:`.update_kernel._kept_system`):
    innovation ``y - h - Hd (t_d - s)``. No motion (t_d not estimated): no column, Y as it is."""
    if motion is None:
        return _NO_HD, Y
    Hd = point_rates(x, r_G, D_CB, motion.omega)
    return Hd, Y + Hd * motion.s


def position_innovations(x: np.ndarray, P: np.ndarray, observations, D_CB: np.ndarray,
                         r_B_CB: np.ndarray, motion=None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(nu (q, 3), S (q, 3, 3), H (q, 3, n))``: measurement (7)'s innovation of each
    observation against the state x (n,), P (n, n), its covariance ``H P H^T + R`` and its
    Jacobian, whatever measurement the update used.
    What watches the filter (:mod:`.recovery`, :mod:`.adaptation`) judges every marker by it,
    so that its statistic does not change with ``update.measurement``.

    With t_d estimated x, P are the update's augmented prior (n = 16, t_d last:
    :func:`.time_offset.augmented`) and ``motion`` the update's (:meth:`Ekf.motion`): H then has t_d's
    column and nu the update's shift (:func:`time_offset_column`), so that S is the S the
    update gated the marker with (measurement (7)). Judged by the 15 states alone, S lacks
    t_d's variance: with a t_d sigma of 5 ms and a 3 rad/s turn one axis came out 13x too
    small (test/core/test_time_offset_state.py), and the monitor and the adaptation saw
    divergence that was not there."""
    n = np.shape(x)[0]
    if (n > N_STATE) != (motion is not None):
        raise ValueError("t_d appended to the state and its motion go together "
                         f"(state of {n}, motion {'given' if motion is not None else 'None'})")
    r_G = np.array([o.r_G_iG for o in observations], float).reshape(-1, 3)
    x15 = np.asarray(x, float)[:N_STATE]
    h, H15 = linearize_markers(x15, r_G, D_CB, r_B_CB)
    Y = np.array([o.r_C_iC for o in observations], float).reshape(-1, 3)
    Hd, Y = time_offset_column(x15, r_G, D_CB, motion, Y)
    H = H15.reshape(-1, 3, N_STATE)
    if n > N_STATE:
        H = np.concatenate((H, Hd[:, :, None]), axis=2)
        h = h + Hd * x[N_STATE]
    R = with_translation_noise(np.array([o.R_C for o in observations], float).reshape(-1, 3, 3),
                               motion)
    S = innovation_blocks_c(H, np.ascontiguousarray(P, dtype=float), R)
    return Y - h, S, H


def _rejected(marker_id: int, reason: str) -> UpdateResult:
    return UpdateResult(marker_id, np.full(3, np.nan), np.full((3, 3), np.nan), math.nan, False, reason)


def linear_update(x: np.ndarray, P: np.ndarray, nu: np.ndarray, H: np.ndarray, R: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman update for any measurement linearised as innovation nu (m,), Jacobian H (m, 15)
    and noise covariance R (m, m): gain (5), state, Joseph form (6)
    (:func:`.update_kernel.kalman_update`). Returns (x, P); raises ``numpy.linalg.LinAlgError``
    when S is not positive definite."""
    def c(a):
        return np.ascontiguousarray(a, dtype=float)
    step = kalman_update_c(c(x), c(P), c(H), c(nu), c(R), np.shape(x)[0])
    if not step.ok:
        raise np.linalg.LinAlgError("innovation covariance not positive definite")
    return step.x, step.P


def _normalize_angles(x: np.ndarray) -> np.ndarray:
    """phi and psi wrapped to [-pi, pi), in place (a 2 pi shift leaves the covariance as it is)."""
    i_phi, i_psi = ATT.start, ATT.start + 2
    phi, psi = float(x[i_phi]), float(x[i_psi])
    if not (-math.pi <= phi < math.pi and -math.pi <= psi < math.pi):
        x[i_phi], x[i_psi] = wrap_angle(phi), wrap_angle(psi)
    return x


__all__ = ["Ekf", "EkfSnapshot", "FrameUpdate", "PredictResult", "UpdateResult", "SINGULARITY_COS",
           "position_innovations", "time_offset_column",
           "linear_update"]
