"""Ground truth: analytic derivatives, the inverse of seed (1), and the specific force (5)."""
import numpy as np
import pytest

from fiducial_ins_ros.core.rotations import A_matrix, euler_to_D
from fiducial_ins_ros.sim.trajectory import TRAJECTORIES, make_trajectory


@pytest.mark.parametrize("name", sorted(TRAJECTORIES))
def test_derivatives_are_consistent(name):
    traj = make_trajectory(name)
    h = 1e-5
    for t in np.linspace(0.0, 20.0, 15):
        s, sp, sm = traj.sample(t), traj.sample(t + h), traj.sample(t - h)
        np.testing.assert_allclose((sp.r_G - sm.r_G) / (2 * h), s.v_G, atol=1e-6)
        np.testing.assert_allclose((sp.v_G - sm.v_G) / (2 * h), s.a_G, atol=1e-6)
        alpha_dot = (sp.alpha - sm.alpha) / (2 * h)
        np.testing.assert_allclose(A_matrix(s.alpha) @ s.omega_B, alpha_dot, atol=1e-6)
        np.testing.assert_allclose(s.specific_force_B,
                                   euler_to_D(s.alpha) @ (s.a_G + [0, 0, 9.80665]), atol=1e-12)


def test_figure_eight_matches_its_description():
    traj = make_trajectory("figure8")
    s = traj.sample_many(np.linspace(0, 16, 801))
    speed = np.array([np.linalg.norm(x.v_G) for x in s])
    alt = np.array([x.r_G[2] for x in s])
    att = np.degrees(np.array([x.alpha for x in s]))
    assert 0.7 < speed.mean() < 1.3
    assert abs(alt.mean() - 1.5) < 0.05
    assert 15 < np.abs(att[:, :2]).max() < 25
    with pytest.raises(ValueError, match="figure8"):
        make_trajectory("loop")


@pytest.mark.parametrize("name", sorted(TRAJECTORIES))
def test_still_start_holds_then_eases_into_the_same_motion(name):
    """``still_s``: the first pose, at rest (zero rate, specific force = g up in the body), then
    a smooth ramp (the derivatives stay consistent through it), then the motion as it was,
    shifted by the still time plus half the ramp."""
    base, traj = make_trajectory(name), make_trajectory(name, still_s=3.0)
    for t in (0.0, 1.5, 2.999):
        s = traj.sample(t)
        np.testing.assert_array_equal(s.v_G, 0.0)
        np.testing.assert_array_equal(s.omega_B, 0.0)
        np.testing.assert_allclose(s.r_G, base.sample(0.0).r_G, atol=1e-15)
        np.testing.assert_allclose(s.specific_force_B, euler_to_D(s.alpha) @ [0, 0, 9.80665])
    h = 1e-5
    for t in np.linspace(2.5, 8.0, 23):
        s, sp, sm = traj.sample(t), traj.sample(t + h), traj.sample(t - h)
        np.testing.assert_allclose((sp.r_G - sm.r_G) / (2 * h), s.v_G, atol=1e-6)
        np.testing.assert_allclose((sp.v_G - sm.v_G) / (2 * h), s.a_G, atol=1e-5)
        np.testing.assert_allclose(A_matrix(s.alpha) @ s.omega_B, (sp.alpha - sm.alpha) / (2 * h),
                                   atol=1e-6)
    for t in (5.0, 9.0):
        a, b = traj.sample(t), base.sample(t - 3.0 - 1.0)
        np.testing.assert_allclose(a.r_G, b.r_G, atol=1e-12)
        np.testing.assert_allclose(a.a_G, b.a_G, atol=1e-12)
    with pytest.raises(ValueError, match="still"):
        make_trajectory(name, still_s=-1.0)
