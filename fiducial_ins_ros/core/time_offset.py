"""The camera-IMU time offset t_d as an estimated state (issue 12, part 4).

An image stamped ``t_cam`` was taken at ``t_cam + t_d`` on the IMU clock (OpenVINS'
convention; ``camera.time_offset`` is the prior, or the fixed value). With
``camera.estimate_time_offset`` the filter carries t_d beside its 15 navigation states, as
OpenVINS carries ``calib_camimu_dt``: a 16th, calibration state, kept apart as its mean, its
variance and its cross covariance with the 15 (:class:`TimeOffset`), so that everything that
reads the navigation state (outputs, smoother, NEES) still sees 15. An image is applied at
``t_a = t_cam + s``, s being the estimate when the image came, and its model is

    y = h(x(t_a + (t_d - s))) + n  ~=  h(x(t_a)) + (dh/dt)(t_a) (t_d - s) + n,

so the Jacobian of a measurement with respect to t_d is the rate at which its prediction moves
along the motion. For a point p_G seen at ``p_C = D^{C/B} (D(alpha) (p_G - r) - r_B^{C/B})``
(seed (9)) :func:`point_rates` takes the rotation's part of that rate,
``-D^{C/B} [omega x] D (p_G - r)`` (``dD/dt = -[omega x] D``, omega the bias-corrected body
rate); a corner's image coordinates move at ``Pi dp_C/dt`` (:func:`.corners.corner_rates`).
Between images t_d is constant: its cross covariance propagates with the navigation states'
transition matrix, ``c+ = Phi c``.

What makes t_d observable is rotation: the camera's attitude lags the gyro's by omega t_d
(the translation's lag at a steady velocity is a position offset the filter takes up anyway).
Measured on the realistic profile (20 ms late camera, 14 s, 3 seeds): on the aggressive
trajectory the estimate is within 0.7 ms at a sigma of 0.3 ms after a few seconds; on the
1 m/s figure-eight its sigma is still 3-4 ms after 14 s; hovering, t_d is barely observable
(sigma 6-10 ms) and the estimate stays near its prior.

Two things keep the estimate honest; both were found on the realistic profile, where without
them t_d's sigma shrank to 0.7 ms while the estimate stayed 17 ms off:

* omega in that Jacobian is the gyro's mean over a window centred on the image
  (:meth:`.history.FilterHistory.mean_body_rate`,
  ``camera.time_offset_rate_window``; a frame waits until the IMU has passed the window), not one sample: a sample's white
  noise and vibration give the Jacobian a new random direction at every image that no
  navigation state can absorb, which the filter reads as information about t_d;
* the translation's part of the rate, ``-D^{C/B} D v``, is left out of t_d's column (its
  velocity noise would inform t_d) but its effect is *considered*: each marker's R gets
  ``q var(t_d) r r^T`` (q markers in the image: the error is common to them, see
  :func:`with_translation_noise`), r that rate (for corners, its projection), so that a t_d
  still uncertain counts as the position error ``v (t_d - s)`` it causes (:class:`Motion`).
  Without it the realistic dense figure-eight's output (camera on time, t_d estimated) had a
  pose NEES of 17 (5 runs; 9.2 with it; the 15-state filter without t_d: 6.4);
* for ``camera.time_offset_hold`` seconds after each (re)start t_d is *considered*, not
  estimated (a Schmidt state): its variance widens S and its cross covariance is kept, but the
  update does not move it, because a filter that has just started (its velocity poorly known)
  reads its own transient as a time offset and locks onto it.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .rotations import euler_to_D
from .state import ATT, N_STATE, POS, VEL


class TimeOffset(NamedTuple):
    """t_d's estimate [s], its variance [s^2], its cross covariance with the 15 navigation
    states (15,), and the filter time from which updates may move it (before: considered)."""

    mean: float
    var: float
    cross: np.ndarray
    free_from: float

    @staticmethod
    def prior(mean: float, sigma: float, t: float, hold: float) -> "TimeOffset":
        return TimeOffset(float(mean), float(sigma) ** 2, np.zeros(N_STATE), float(t) + hold)

    def restarted(self, t: float, hold: float) -> "TimeOffset":
        """After a re-initialisation of the navigation state at ``t``: the estimate and its
        variance are kept (like the biases), the cross covariance is gone, the hold starts
        again."""
        return TimeOffset(self.mean, self.var, np.zeros(N_STATE), float(t) + hold)


class Motion(NamedTuple):
    """What an update with t_d estimated takes of the motion at the image
    (:meth:`.ekf.Ekf.motion`): the bias-corrected body rate ``omega`` (3,) [rad/s] for t_d's
    column, the offset ``s`` [s] the frame's stamp was moved by, and for the translation's
    considered part the rate of every point in C from the velocity, ``v_rate = -D^{C/B} D v``
    (3,) [m/s] (:func:`translation_rate`), t_d's variance ``var`` [s^2] and the image's number
    of markers ``markers`` (:func:`with_translation_noise`)."""

    omega: np.ndarray
    s: float
    v_rate: np.ndarray
    var: float
    markers: int = 1


def translation_rate(x: np.ndarray, D_CB: np.ndarray) -> np.ndarray:
    """``-D^{C/B} D(alpha) v`` (3,): how fast every point moves in the camera from the
    body's velocity (the part of the rate :func:`point_rates` leaves out)."""
    return -(np.asarray(D_CB, float) @ (euler_to_D(x[ATT]) @ np.asarray(x[VEL], float)))


def with_translation_noise(R: np.ndarray, motion: Motion | None) -> np.ndarray:
    """The marker positions' R (n, 3, 3) with t_d's uncertainty through the translation added
    (module docstring): ``q var(t_d) r r^T`` each, r = ``motion.v_rate``, q =
    ``motion.markers``; R as it is without t_d.

    The error ``r (t_d - s)`` is the same for every marker of the image, where R is block
    diagonal per marker: each block gets q times the variance, which gives the image's q
    markers together the information along r that one common error of ``var(t_d)`` leaves
    them (``q / (q var |r|^2 + sigma^2) = 1 / (var |r|^2 + sigma^2 / q)`` for equal markers).
    q counts every marker of the image (the update and the monitors judging it then agree
    whichever are gated), a little more than the common error where some are gated."""
    if motion is None:
        return R
    r = np.asarray(motion.v_rate, float)
    return R + (motion.markers * motion.var) * np.outer(r, r)


def point_rates(x: np.ndarray, p_G: np.ndarray, D_CB: np.ndarray, omega_B: np.ndarray
                ) -> np.ndarray:
    """``dp_C/dt`` (n, 3) of the points p_G (n, 3) in the camera from the body's rotation at the
    bias-corrected rate ``omega_B``: ``-D^{C/B} [omega x] D (p_G - r)``: t_d's column (module
    docstring). The translation's part ``-D^{C/B} D v`` is left out (and considered instead,
    :func:`with_translation_noise`): a lag at a steady velocity
    is a steady position offset, which the position state takes up, while the velocity
    estimate's frame-to-frame noise in that column would read as information about t_d (on the
    realistic profile's figure-eight the estimates came out 11-22 ms off at a sigma of 3-4 ms
    with it, 3-10 ms without; on the aggressive one the same within 0.1 ms)."""
    D = euler_to_D(x[ATT])
    q = (np.asarray(p_G, float).reshape(-1, 3) - x[POS]) @ D.T          # D (p_G - r), rows
    return -np.cross(np.asarray(omega_B, float), q) @ np.asarray(D_CB, float).T


def augmented(x: np.ndarray, P: np.ndarray, td: TimeOffset) -> tuple[np.ndarray, np.ndarray]:
    """``(x_a (16,), P_a (16, 16))``: the navigation state with t_d appended."""
    xa = np.empty(N_STATE + 1)
    xa[:N_STATE], xa[N_STATE] = x, td.mean
    Pa = np.empty((N_STATE + 1, N_STATE + 1))
    Pa[:N_STATE, :N_STATE] = P
    Pa[:N_STATE, N_STATE] = Pa[N_STATE, :N_STATE] = td.cross
    Pa[N_STATE, N_STATE] = td.var
    return xa, Pa


def split(xa: np.ndarray, Pa: np.ndarray, td: TimeOffset
          ) -> tuple[np.ndarray, np.ndarray, TimeOffset]:
    """The inverse of :func:`augmented` (``td`` gives what is not in the arrays)."""
    return (xa[:N_STATE].copy(), np.ascontiguousarray(Pa[:N_STATE, :N_STATE]),
            TimeOffset(float(xa[N_STATE]), float(Pa[N_STATE, N_STATE]),
                       Pa[:N_STATE, N_STATE].copy(), td.free_from))
