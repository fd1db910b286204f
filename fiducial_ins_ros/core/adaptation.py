"""Process-noise adaptation from the marker innovations (issue 12, part 2): covariance matching.

Why the cross terms. The innovation of marker i, ``nu_i = y_i - h_i(x_prior)``, is
``-H_i e + n_i``: the prior's error e, which the process noise Q of (8) drives, seen through H_i,
plus the marker's own error n_i (corner noise and map error). Matching the per-marker NIS
``nu_i^T S_i^-1 nu_i`` to its 3 dof would attribute any error of R to Q; it does: on the realistic
profile the tuned filter's NIS is 0.6 per dof (its R, with the 3 mm map allowance, is larger
than the truth's 2 mm), and adapting to it drove Q to its lower bound and the pose NEES to 15x
its dof. The markers of one image have independent n_i but share e, so for two markers
``E[nu_i nu_j^T] = H_i P H_j^T``: R is not in it. The statistic is that cross covariance, over the
accepted markers of the frames of the last ``adapt.window``, each marker whitened by its own S
(``L_i L_i^T = S_i``, so that every axis counts by its information):

    a = sum_{frames} sum_{i<j} (L_i^-1 nu_i) . (L_j^-1 nu_j),
    e = sum_{frames} sum_{i<j} tr(L_i^-1 H_i P H_j^T L_j^-T),      k = a / e,

k > 1: the prior's error is larger than its P says (Q too small); k < 1: smaller. One correction:
the map errors are static, so the prior has already been pulled towards the markers in view,
and their innovations are anti-correlated by about ``sigma_map^2 / q`` per axis and pair (q
markers; the residuals of q values about their mean). ``map.position_sigma`` gives that term, and
it is added back to a (without it, k is 0.5-0.6 for the tuned filter on the realistic profile).

Control: ``log q += (dt / time_constant_s) * (log k + var(k) / (2 max(k, 1)^2))`` per frame
(``dt`` the time since the last frame, k clipped to [1/20, 20], one frame's cross term to 20
times its expectation, var(k) from the spread of the window's frames about k; the second term
undoes the downward bias of the log of a noisy ratio): an integrator on the log of the PSD scale
q, at rest where the innovations match P. It moves only while ``sigma(k) <= 0.3 max(k, 1)``:
where R dominates S (the ideal profile's quiet IMU) the ratio swings 0.05-1.9 from window to
window, and acting on it drove the matched filter's 15-state NEES from 15 to 61 (or, with the
log corrected, to 10); gated so, the scale stays at 1 there. q multiplies all four PSDs of
seed (8) and stays within ``[adapt.min_scale^2, adapt.max_scale^2]`` (the bounds are on the
densities, sqrt(q)). Robust: only accepted markers enter (the gate has removed the outliers;
gated markers are counted); a frame is clipped; the window holds about 120 frames; the time
constant is seconds.

One marker in view (a sparse map): no cross term, so the same marker's innovations in successive
frames are used instead (Mehra's innovation autocorrelation). For a filter with the right Q the
innovation sequence is white; if the prior error is k times P, the posterior error of frame k
still holds part of the innovation nu_k and carries it into frame k+1:

    E[e_k^+ nu_k^T] = (k - 1) P_k^+ H_k^T,      E[nu_{k+1} nu_k^T] = (k - 1) H_{k+1} Phi_k P_k^+ H_k^T

(with ``K = P^- H^T S^-1`` and R right: ``(I - K H) k P^- H^T - K R = (k - 1) P^+ H^T``; R does
not enter at k = 1). The marker's map error b is the same in both frames and would add
``E[b b^T]`` to that lag, so the earlier innovation is replaced by its difference to the mean of
the ones before it, ``nu_k - m_k`` with ``m_k = (1 - w) m_{k-1} + w nu_{k-1}`` (w =
``LAG_MEAN_WEIGHT``, 1/n while the track holds fewer than 1/w innovations), in which b cancels.
The statistic of a marker seen in at least three successive frames:

    a = (L_{k+1}^-1 nu_{k+1}) . (L_k^-1 (nu_k - m_k)),
    e = tr(L_{k+1}^-1 H_{k+1} Phi_k (G_k - M_k) L_k^-T),      E[a] = (k - 1) e,

``G_k = P_k^+ H_k^T`` and ``M_k = E[e_k^+ m_k^T] / (k - 1) = T_k Phi_{k-1} ((1 - w) M_{k-1} + w
G_{k-1})``, ``T_k = P_k^+ (P_k^-)^-1`` the ``I - K H`` of frame k's update (whatever measurement
it used; only the older innovation's own frame needs the hypothesis, the rest is the filter's
linear response). Phi over a frame interval: first order in dt on the rows H reads (``r += v
dt``, ``alpha -= A(alpha) beta_g dt``); the accelerometer's dt^2 terms are below a micrometre per
milliradian at 30 Hz. Against the plain increment (w = 1) the mean doubles e (the lag-1 and
lag-2 terms nearly cancel in ``G_k - T_k Phi G_{k-1}``) and halves the spread of a: one window's
k is known to 0.1-0.2 on the realistic sparse runs instead of 0.4-0.55. Measured on them (one
seed, `bench`-like 30 s runs, k over the run): the same k with the simulated map errors and
without (the one marker's b is a position offset the filter has absorbed), tuned hover 1.25,
densities 10x 0.92, 0.1x 3.8; the figure-eight 1.4 / 1.07 / 2.7. Each pair enters the window
as ``a + e`` against ``e`` (so that ``sum a / sum e`` is k again), clipped like a frame's cross
term; the window's k weighs the frames' cross terms and the pairs by their expectations.

Lag terms are taken only from frames with one accepted marker; a frame with a cross term uses it
alone, and a window that holds ``adapt.min_frames`` frames with a cross term takes its k from
them alone (with the lag terms in it too, densities 10x on the sparse figure-eight, 1-2 markers
in view, came back less far: RMSE 1.83x the tuned filter's against 1.63x without them). Why: the cross term is the stronger statistic where it exists (figure-eight, dense map, one
seed, k over the run: 7.0 / 0.81 / 0.04 for densities 0.1x / 1x / 10x, where the lag terms say
3.8 / 1.25 / 0.92 on the sparse hover: they see too large a Q only faintly, and read 1.4 on
the tuned sparse figure-eight, whose NEES is honest; not from the map errors, the same without
them; the cause is not known); the dense map's behaviour and cost stay as they were (a
track costs two small solves per marker and frame). A marker's track breaks when it is not the one
accepted marker of an applied frame, when frames are more than ``MAX_LAG_GAP`` apart, and at every
hold or restart.

Observability, what one scale can and cannot separate: marker positions observe position and
attitude, and between two images their predicted covariance grows from the accelerometer's white
noise (through v) and the gyro's (through alpha) alike; the bias random walks add a drift over
seconds that the same innovations see only through its slow effect. Which of them is off cannot
be told apart from the innovation covariance of an image interval, so one common scale keeps the
configured ratios (the datasheet's or the user's) and corrects their level: the usual error, a
vehicle's vibration or a copied datasheet, moves them all together.

With :mod:`.recovery`: recovery owns the transients (a bias step: inflate the bias covariance
once; divergence: restart from the markers), adaptation the steady level of Q, slowly. So that
they do not fight: the window is emptied at every start, recovery and bias inflation (whose
larger P lowers the cross terms' expectation on purpose, for a while), and the scale does not
move for ``adapt.settle`` after a start or recovery (a fresh filter's P is the prior's, not Q's).
The scale is kept through restarts: it belongs to the sensor, not to the trajectory.

Deterministic: a function of the frames in the order they are applied (node and offline run
alike).
"""
from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from .config import EstimatorConfig
from .ekf import FrameUpdate, position_innovations
from .jit import compiled
from .measurements import MarkerFrame
from .rotations import A_matrix
from .state import ATT, BIAS_GYR, N_STATE, POS, VEL
from .update_kernel import cholesky_into

#: one frame's cross term is clipped to this many times its expectation
MAX_FRAME_RATIO = 20.0
#: largest factor one window may ask for (its log is what the integrator adds up)
MAX_STEP_FACTOR = 20.0
#: the scale moves only while the window's ratio k is known to this sigma, relative to max(k, 1)
MAX_RELATIVE_SIGMA = 0.3
#: a marker's lag term needs it in successive applied frames at most this far apart [s]
MAX_LAG_GAP = 0.25
#: weight of the newest innovation in a marker's running mean m_k (about 5 frames)
LAG_MEAN_WEIGHT = 0.2


class _Track(NamedTuple):
    """One marker's last innovation, for its lag term in the next frame (module docstring)."""

    frame: int                    # index of the applied frame it was seen in (k)
    t: float
    nu: np.ndarray                # nu_k (3,)
    Li: np.ndarray                # L_k^-1 (3, 3)
    A: np.ndarray                 # A(alpha_k) (3, 3), for Phi_k
    G: np.ndarray                 # P_k^+ H_k^T (15, 3)
    mean: np.ndarray | None       # m_k, the weighted mean of nu_{k-1}, nu_{k-2}, ... (3,)
    M: np.ndarray | None          # E[e_k^+ m_k^T] / (k - 1) (15, 3); both None: first frame
    n: int                        # innovations of the track before nu_k


class ProcessNoiseAdapter:
    """Fed every applied frame with its update result (:meth:`observe`); :attr:`scale` is the
    PSD scale q to apply to Q (1 = the configuration). Its settings are the ``adapt.`` keys of
    ``config`` (window, time constant, scale bounds on the densities, min frames, settle time)
    and ``map.position_sigma``."""

    def __init__(self, config: EstimatorConfig):
        self.config = config
        self.map_sigma = float(config.map_position_sigma)
        self.scale = 1.0
        self._log_min = 2.0 * math.log(config.adapt_scale_bounds[0])
        self._log_max = 2.0 * math.log(config.adapt_scale_bounds[1])
        self._window: deque[float] = deque()      # the frames' stamps, and of each frame its
        self._a: deque[float] = deque()           # cross term a (lag pairs: a + e)
        self._e: deque[float] = deque()           # and its expectation e
        self._cross: deque[bool] = deque()        # a cross term (True) or lag terms
        self._t_last: float | None = None
        self._t_start = -math.inf
        self.last_ratio = math.nan         # k of the last window
        self.last_ratio_sigma = math.nan   # its sigma from the window's spread
        self.updates = 0                   # frames that moved the scale
        self.markers_gated = 0             # gated markers seen (not used by the statistic)
        self.lag_pairs = 0                 # lag terms entered (one marker in 3 frames)
        self._tracks: dict[int, _Track] = {}
        self._frames = 0                   # applied frames observed
        # compiled now (or loaded from numba's cache), not at the first frame with the GIL held
        _cross_terms_c(np.zeros((2, 3)), np.repeat(np.eye(3)[None], 2, axis=0),
                       np.zeros((2, 3, N_STATE)), np.eye(N_STATE), 0.0)
        _window_ratio_c(np.ones(2), np.ones(2))
        _inverse_cholesky_c(np.repeat(np.eye(3)[None], 1, axis=0))

    @property
    def density_scale(self) -> float:
        """sqrt(q): the factor on the configured noise densities and random walks."""
        return math.sqrt(self.scale)

    def restart(self, t: float) -> None:
        """The filter (re)started at ``t``: forget the window, wait ``adapt.settle``."""
        self.hold()
        self._t_start = t

    def hold(self) -> None:
        """A recovery action (bias inflation): forget the window (it predates the larger P)."""
        for d in (self._window, self._a, self._e, self._cross):
            d.clear()
        self._t_last = None
        self._tracks.clear()

    def observe(self, frame: MarkerFrame, fu: FrameUpdate, x_prior: np.ndarray,
                P_prior: np.ndarray, D_CB: np.ndarray, innovations=None,
                P_post: np.ndarray | None = None) -> bool:
        """Add one applied frame; True when the scale moved. ``x_prior`` (15,) and ``P_prior``
        (15, 15): the state the innovations were computed at (with t_d estimated, the update's
        augmented prior, 16 states, and ``innovations`` given: :meth:`.policy.FaultPolicy.
        after_update`). ``innovations``: measurement
        (7)'s ``(nu, S, H)`` of the frame's accepted markers at that prior, in their order
        (:func:`.ekf.position_innovations`), if the caller has them already (with t_d it must:
        they need the update's motion). ``P_post``: the filter's covariance after this frame's
        update, with t_d appended like the prior; without it no lag terms (module docstring),
        only the cross terms of frames with two or more accepted markers."""
        c = self.config
        t = fu.t
        self._frames += 1
        if t - self._t_start < c.adapt_settle:
            return False
        idx = [i for i, r in enumerate(fu.results) if r.accepted]
        self.markers_gated += sum(r.reason == "marker_gated" for r in fu.results)
        if not self._add_frame_terms(t, frame, fu, idx, x_prior, P_prior, D_CB, innovations,
                                     P_post):
            return False
        while self._window and self._window[0] < t - c.adapt_window:
            for d in (self._window, self._a, self._e, self._cross):
                d.popleft()
        dt = 0.0 if self._t_last is None else t - self._t_last
        self._t_last = t
        if len(self._window) < c.adapt_min_frames or dt <= 0.0:
            return False
        return self._step_scale(dt)

    def _add_frame_terms(self, t, frame, fu, idx, x_prior, P_prior, D_CB, innovations,
                         P_post) -> bool:
        """The frame's cross terms (two or more accepted markers) or lag terms (one, with
        ``P_post``) into the window; False where an S was not positive definite (the frame
        teaches nothing and ends the tracks)."""
        c = self.config
        lag = P_post is not None
        if len(idx) < (1 if lag else 2):
            if lag:
                self._tracks.clear()
            return True
        if innovations is None:     # measurement (7)'s innovations at the prior
            if np.shape(x_prior)[0] != N_STATE:
                raise ValueError("with t_d in the prior, observe() needs the innovations "
                                 "the update used (policy.FaultPolicy.after_update)")
            innovations = position_innovations(x_prior, P_prior,
                                               [frame.observations[i] for i in idx], D_CB,
                                               c.r_B_CB)
        nu, S, H = (np.ascontiguousarray(v, dtype=float) for v in innovations)
        if len(idx) >= 2:
            ok, a, e = _cross_terms_c(nu, S, H, np.ascontiguousarray(P_prior), self.map_sigma)
            self._tracks.clear()
            if not ok:              # an S not positive definite: nothing to learn here
                return False
            if not (math.isfinite(a) and e > 0.0):
                a = e = 0.0
            # one frame moves the window by at most MAX_FRAME_RATIO times its expectation
            a = min(max(a, -MAX_FRAME_RATIO * e), MAX_FRAME_RATIO * e)
        else:
            ids = [fu.results[i].marker_id for i in idx]
            a, e = self._lag_terms(t, ids, x_prior, P_prior, P_post, nu, S, H)
        if e > 0.0:
            self._window.append(t)
            self._a.append(a)
            self._e.append(e)
            self._cross.append(len(idx) >= 2)
        return True

    def _step_scale(self, dt: float) -> bool:
        """One step of log q towards the window's ratio (module docstring); True when it
        moved."""
        c = self.config
        n = len(self._window)
        a_w, e_w = np.fromiter(self._a, float, n), np.fromiter(self._e, float, n)
        cross = np.fromiter(self._cross, bool, n)
        if c.adapt_min_frames <= cross.sum() < n:   # enough cross terms: they alone (docstring)
            a_w, e_w = a_w[cross], e_w[cross]
        ratio, var_k = _window_ratio_c(np.ascontiguousarray(a_w), np.ascontiguousarray(e_w))
        k = min(max(ratio, 1.0 / MAX_STEP_FACTOR), MAX_STEP_FACTOR)
        self.last_ratio = k
        # log k of a noisy k is low by var(k) / (2 k^2) on average (delta method; here bounded,
        # with max(k, 1) for k); and where R dominates S the window's k is too noisy to act on
        # (the ideal profile: k 0.05-1.9 from window to window): there the scale stays
        self.last_ratio_sigma = math.sqrt(var_k)
        ref = max(k, 1.0)
        if var_k > (MAX_RELATIVE_SIGMA * ref) ** 2:     # the window cannot tell: do not move
            return False
        step = math.log(k) + var_k / (2.0 * ref * ref)
        log_q = math.log(self.scale) + min(dt, c.adapt_window) / c.adapt_time_constant * step
        self.scale = math.exp(min(max(log_q, self._log_min), self._log_max))
        self.updates += 1
        return True

    def _lag_terms(self, t, ids, x_prior, P_prior, P_post, nu, S, H) -> tuple[float, float]:
        """The frame's lag terms ``(sum (a + e), sum e)`` over its accepted markers seen in the
        frames before it (module docstring), each pair clipped to MAX_FRAME_RATIO times its e;
        the markers' tracks updated for the next frame (``ids``: their map ids, in the order of
        ``nu``, ``S``, ``H``)."""
        prev = self._tracks
        tracks: dict[int, _Track] = {}
        A = A_matrix(x_prior[ATT])
        ok, Li = _inverse_cholesky_c(S)                         # L_i^-1, (q, 3, 3)
        if not ok:
            self._tracks = tracks
            return 0.0, 0.0
        chol_P = None
        a_sum = e_sum = 0.0
        for j, m in enumerate(ids):
            tr = prev.get(m)
            if tr is not None and (tr.frame != self._frames - 1 or t - tr.t > MAX_LAG_GAP
                                   or t <= tr.t):
                tr = None
            G = P_post @ H[j].T                                  # P_{k+1}^+ H_{k+1}^T
            if tr is None:
                tracks[m] = _Track(self._frames, t, nu[j].copy(), Li[j], A, G, None, None, 0)
                continue
            dt = t - tr.t
            if tr.mean is not None:
                a, e = lag_pair(Li[j] @ nu[j], Li[j], H[j], tr.Li @ (tr.nu - tr.mean), tr.Li,
                                tr.G - tr.M, tr.A, dt)
                if math.isfinite(a) and e > 0.0:
                    a = min(max(a, -MAX_FRAME_RATIO * e), MAX_FRAME_RATIO * e)
                    a_sum += a + e
                    e_sum += e
                    self.lag_pairs += 1
            if chol_P is None:
                try:
                    chol_P = np.linalg.cholesky(P_prior)
                except np.linalg.LinAlgError:
                    break
            # m_{k+1} and E[e_k^+ m_{k+1}^T], carried through frame k+1's update:
            # M_{k+1} = T_{k+1} Phi_k (...), T = P^+ (P^-)^-1
            w = max(LAG_MEAN_WEIGHT, 1.0 / (tr.n + 1))
            if tr.mean is None:
                mean, M0 = tr.nu.copy(), tr.G
            else:
                mean, M0 = (1.0 - w) * tr.mean + w * tr.nu, (1.0 - w) * tr.M + w * tr.G
            y = np.linalg.solve(chol_P, interval_transition(M0, tr.A, dt))
            M = P_post @ np.linalg.solve(chol_P.T, y)
            tracks[m] = _Track(self._frames, t, nu[j].copy(), Li[j], A, G, mean, M, tr.n + 1)
        self._tracks = tracks
        return a_sum, e_sum

    def diagnostics(self) -> dict[str, float]:
        return {"adapt.noise_density_scale": self.density_scale,
                "adapt.window_ratio": self.last_ratio,
                "adapt.window_ratio_sigma": self.last_ratio_sigma,
                "adapt.window_frames": len(self._window),
                "adapt.updates": self.updates,
                "adapt.markers_gated": self.markers_gated,
                "adapt.lag_pairs": self.lag_pairs}


def inverse_cholesky(S):
    """``(ok, L^-1)`` for 3x3 blocks S (q, 3, 3): each block's inverse Cholesky factor,
    ``L_i L_i^T = S_i``, by forward substitution; ok False when a block is not positive
    definite. The whitening of the cross and the lag terms (module docstring)."""
    q = S.shape[0]
    L = np.zeros((3, 3))
    Li = np.zeros((q, 3, 3))
    for i in range(q):
        if not cholesky_into(S[i], L):
            return False, Li
        for c in range(3):                         # L_i^-1 e_c
            for r in range(c, 3):
                s = 1.0 if r == c else 0.0
                for k in range(c, r):
                    s -= L[r, k] * Li[i, k, c]
                Li[i, r, c] = s / L[r, r]
    return True, Li


def cross_terms(nu, S, H, P, map_sigma):
    """The frame's ``(ok, a, e)`` of the module docstring for q accepted markers: measurement
    (7)'s innovations nu (q, 3), their S (q, 3, 3) and Jacobians H (q, 3, n) at the prior P
    (n, n); ``a`` includes the map term ``sigma_m^2 / q sum_{i<j} tr(L_i^-1 L_j^-T)``. ok False
    when an S is not positive definite. Plain loops: numba compiles them (:mod:`.jit`)."""
    q, n = H.shape[0], H.shape[2]
    ok, Li = inverse_cholesky(S)                   # L_i^-1, L_i L_i^T = S_i
    if not ok:
        return False, 0.0, 0.0
    w = np.empty((q, 3))                           # whitened innovations L_i^-1 nu_i
    Hw = np.empty((q, 3, n))                       # whitened Jacobians L_i^-1 H_i
    for i in range(q):
        w[i] = Li[i] @ nu[i]
        Hw[i] = Li[i] @ H[i]
    a, e, m = 0.0, 0.0, 0.0
    for i in range(q):
        HwP = Hw[i] @ P
        for j in range(i + 1, q):
            for r in range(3):
                a += w[i, r] * w[j, r]
                for k in range(n):
                    e += HwP[r, k] * Hw[j, r, k]           # tr(L_i^-1 H_i P H_j^T L_j^-T)
                for k in range(3):
                    m += Li[i, r, k] * Li[j, r, k]         # tr(L_i^-1 L_j^-T)
    if map_sigma > 0.0:
        a += map_sigma * map_sigma / q * m
    return True, a, e


def interval_transition(G, A, dt):
    """``Phi G`` for a frame interval dt on the rows measurement (7) reads, first order in dt
    (module docstring): position rows ``+ dt`` velocity rows, attitude rows ``- dt A`` gyro-bias
    rows; G (15, m), A = A(alpha) (3, 3) at the earlier frame."""
    out = np.array(G, dtype=float)
    out[POS] += dt * G[VEL]
    out[ATT] -= dt * (A @ G[BIAS_GYR])
    return out


def lag_pair(w, Li, H, d_prev, Li_prev, D_prev, A_prev, dt):
    """One marker's lag term ``(a, e)`` (module docstring): ``w = L_{k+1}^-1 nu_{k+1}``, its
    ``Li = L_{k+1}^-1`` and H (3, n) at frame k+1; of frame k ``d_prev = L_k^-1 (nu_k -
    m_k)`` (m_k the track's running mean of its innovations before k), ``Li_prev = L_k^-1``,
    ``D_prev = G_k - M_k`` (n, 3: the cross covariance of the state error with nu_k less that
    with m_k) and ``A_prev = A(alpha_k)``; dt the interval from k to k+1.
    ``E[a] = (k - 1) e``."""
    J = interval_transition(D_prev, A_prev, dt)          # Phi_k (G_k - M_k)
    e = float(np.trace(Li @ H @ J @ Li_prev.T))
    return float(w @ d_prev), e


def window_ratio(a, e):
    """The window's ``(k, var(k))`` from its frames' cross terms a (n,) and expectations e (n,):
    ``k = sum a / sum e`` and ``var(k) = sum (a - k e)^2 / (sum e)^2`` (module docstring)."""
    sum_a, sum_e = 0.0, 0.0
    for i in range(a.shape[0]):
        sum_a += a[i]
        sum_e += e[i]
    ratio = sum_a / sum_e
    v = 0.0
    for i in range(a.shape[0]):
        v += (a[i] - ratio * e[i]) ** 2
    return ratio, v / (sum_e * sum_e)


_cross_terms_c = compiled(cross_terms)
_inverse_cholesky_c = compiled(inverse_cholesky)
_window_ratio_c = compiled(window_ratio)
