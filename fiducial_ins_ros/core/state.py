"""The 15-state layout of seed (8), named once. Use these slices, never bare indices.

``x = [r_G^{B/G} (3), v_G^{B/G} (3), alpha^{B/G} (3), beta_a (3), beta_g (3)]``
position [m], velocity [m/s], Euler 1-2-3 angles [rad], accelerometer bias [m/s^2] and
gyro bias [rad/s], both biases in body coordinates.
"""

POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
BIAS_ACC = slice(9, 12)
BIAS_GYR = slice(12, 15)
N_STATE = 15

#: A pose fix's 6-vector [r_G^{B/G}, alpha^{B/G}] and its (6, 6) covariance
#: (:class:`.initialization.PoseFix`): position, attitude.
FIX_POS, FIX_ATT = slice(0, 3), slice(3, 6)

#: The process noise vector w of seed (8): [w_a, w_g, w_{beta_a}, w_{beta_g}].
W_ACC = slice(0, 3)
W_GYR = slice(3, 6)
W_BIAS_ACC = slice(6, 9)
W_BIAS_GYR = slice(9, 12)
N_NOISE = 12

BLOCKS = {"position": POS, "velocity": VEL, "attitude": ATT,
          "accel_bias": BIAS_ACC, "gyro_bias": BIAS_GYR}

STATE_LABELS = tuple(
    f"{block}.{axis}"
    for block, axes in (("r", "xyz"), ("v", "xyz"), ("alpha", ("phi", "theta", "psi")),
                        ("beta_a", "xyz"), ("beta_g", "xyz"))
    for axis in axes
)
