"""The IMU simulator: noise levels from continuous densities, bias walks, determinism."""
import numpy as np

from fiducial_ins_ros.sim.imu import ImuNoiseModel, simulate_imu
from fiducial_ins_ros.sim.trajectory import hover, make_trajectory


def test_white_noise_and_bias_walk_have_the_stated_statistics():
    noise = ImuNoiseModel()
    rate = 200.0
    imu = simulate_imu(hover(), 100.0, rate, noise, seed=3)
    clean = simulate_imu(hover(), 100.0, rate, noise.scaled(0.0), seed=3)
    wg = imu.gyro - clean.gyro - imu.gyro_bias
    wa = imu.accel - clean.accel - imu.accel_bias
    np.testing.assert_allclose(wg.std(axis=0), noise.gyro_noise_density * np.sqrt(rate), rtol=0.03)
    np.testing.assert_allclose(wa.std(axis=0), noise.accel_noise_density * np.sqrt(rate), rtol=0.03)
    steps = np.diff(imu.gyro_bias, axis=0)
    np.testing.assert_allclose(steps.std(axis=0), noise.gyro_bias_random_walk / np.sqrt(rate),
                               rtol=0.03)


def test_deterministic_for_a_seed_and_different_across_seeds():
    traj = make_trajectory("figure8")
    a = simulate_imu(traj, 2.0, seed=1)
    b = simulate_imu(traj, 2.0, seed=1)
    c = simulate_imu(traj, 2.0, seed=2)
    np.testing.assert_array_equal(a.accel, b.accel)
    assert not np.array_equal(a.accel, c.accel)


def test_mounted_imu_reads_in_its_own_frame():
    from scipy.spatial.transform import Rotation
    D_BI = Rotation.from_euler("xyz", [10, 80, -30], degrees=True).as_matrix()
    traj = make_trajectory("figure8")
    base = simulate_imu(traj, 1.0, seed=0)
    rot = simulate_imu(traj, 1.0, seed=0, D_BI=D_BI)
    np.testing.assert_allclose(rot.accel @ D_BI.T, base.accel, atol=1e-12)
    np.testing.assert_allclose(rot.gyro @ D_BI.T, base.gyro, atol=1e-12)
