"""Baselines on the same signal-level data as the EKF.

* Tag-only: what ``apriltag_ros`` plus a pose solver gives, the body pose from each frame's
  markers alone, no IMU, at the camera rate only
  (:func:`fiducial_ins_ros.core.initialization.pose_from_markers`: Kabsch then Gauss-Newton on
  seed (9), with its Fisher-information covariance). Frames with fewer than three markers (or
  collinear ones) give no pose; the share of frames with a pose is reported.
* IMU alone (dead reckoning): the EKF's predict step only, from the *true* initial state
  (biases included), i.e. the best an IMU-only estimate can start from.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.config import EstimatorConfig
from ..core.ekf import Ekf
from ..core.initialization import pose_from_markers
from ..sim.scenario import SignalRun
from .metrics import EvaluationError

__all__ = ["TagOnlyResult", "tag_only", "DeadReckoningResult", "dead_reckoning"]


@dataclass(frozen=True)
class TagOnlyResult:
    """Per-frame marker poses: t (m,) [s], r_G (m, 3) [m], alpha (m, 3) [rad], cov (m, 6, 6) of
    [r_G, alpha], x_true (m, 15) at those stamps; ``frames`` = all frames, ``m`` of them solved."""

    t: np.ndarray
    r_G: np.ndarray
    alpha: np.ndarray
    cov: np.ndarray
    x_true: np.ndarray
    frames: int

    @property
    def availability(self) -> float:
        """Share of camera frames that gave a pose [0..1]."""
        return len(self.t) / self.frames if self.frames else 0.0


def tag_only(run: SignalRun, config: EstimatorConfig) -> TagOnlyResult:
    """Solve every frame of ``run`` on its own; truth from the trajectory at the frame stamps."""
    fixes = [f for f in (pose_from_markers(fr, config) for fr in run.frames) if f is not None]
    if not fixes:
        z = np.zeros((0, 3))
        return TagOnlyResult(np.zeros(0), z, z, np.zeros((0, 6, 6)), np.zeros((0, 15)), len(run.frames))
    t = np.array([f.t for f in fixes])
    truth = np.zeros((len(t), 15))
    truth[:, :9] = np.array([run.trajectory.state(tt) for tt in t])
    return TagOnlyResult(t, np.array([f.r_G_BG for f in fixes]), np.array([f.alpha for f in fixes]),
                         np.array([f.cov for f in fixes]), truth, len(run.frames))


@dataclass(frozen=True)
class DeadReckoningResult:
    """IMU-only states at every IMU stamp after the first: t (n,), x (n, 15), x_true (n, 15)."""

    t: np.ndarray
    x: np.ndarray
    x_true: np.ndarray


def dead_reckoning(run: SignalRun, config: EstimatorConfig) -> DeadReckoningResult:
    """Predict-only EKF from the true state at the first IMU sample (no marker updates)."""
    ekf = Ekf(config)
    first = run.imu.sample(0)
    ekf.initialize(first.t, run.true_state(0), config.initial_covariance(), first)
    xs, truth = [], []
    for k in range(1, len(run.imu.t)):
        res = ekf.predict(run.imu.sample(k))
        if not res.accepted:
            raise EvaluationError(f"IMU sample {k} rejected in dead reckoning: {res.reason}")
        xs.append(ekf.x)
        truth.append(run.true_state(k))
    return DeadReckoningResult(np.asarray(run.imu.t[1:], float), np.array(xs), np.array(truth))
