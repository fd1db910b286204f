# fiducial_ins_ros estimator parameters (ROS 2 params file; load with
#   ros2 run fiducial_ins_ros estimator_node --ros-args --params-file config/estimator.yaml
# and `fiducial_ins run IN.mcap --params config/estimator.yaml`). Every key is shown with its
# default; units in brackets. Frames: G = world (ENU, z up), B = body (FLU), C = camera optical.
fiducial_ins:
  ros__parameters:
    # Magnitude of gravity g [m/s^2]; the model uses g_G = -g e3. Default 9.80665.
    gravity: 9.80665

    imu:
      # Rotation of the IMU frame in the body frame as a quaternion [x, y, z, w]: the rotation of
      # the TF transform body -> imu (it rotates IMU-frame vectors into body coordinates). Any
      # 3-D mounting, applied to both gyro and accelerometer. Default [0, 0, 0, 1] (aligned).
      orientation_in_body_xyzw: [0.0, 0.0, 0.0, 1.0]
      # Gyro white-noise density sqrt(Q^g) [rad/s/sqrt(Hz)]. Default 1.7e-4 (ADIS16448 class).
      gyro_noise_density: 1.7e-4
      # Gyro bias random walk sqrt(Q^beta_g) [rad/s^2/sqrt(Hz)]. Default 1.9e-5.
      gyro_bias_random_walk: 1.9e-5
      # Accelerometer white-noise density sqrt(Q^a) [m/s^2/sqrt(Hz)]. Default 2.0e-3.
      accel_noise_density: 2.0e-3
      # Accelerometer bias random walk sqrt(Q^beta_a) [m/s^3/sqrt(Hz)]. Default 3.0e-3.
      accel_bias_random_walk: 3.0e-3
      # Longest interval integrated in one step [s]; a longer gap is bridged in steps of this
      # length holding the last reading, and counted as imu_gap. Default 0.05.
      max_dt: 0.05
      # Readings whose specific-force norm exceeds this are rejected [m/s^2]. Default 490 (50 g).
      max_accel: 490.0
      # Readings whose rate norm exceeds this are rejected [rad/s]. Default 35.
      max_gyro: 35.0

    camera:
      # Rotation of the camera optical frame in the body frame, quaternion [x, y, z, w] of the TF
      # transform body -> camera_optical. Default [1, 0, 0, 0]: looking down (camera x = body x,
      # camera z = -body z), i.e. D^{C/B} = D1(pi).
      orientation_in_body_xyzw: [1.0, 0.0, 0.0, 0.0]
      # Camera origin in body coordinates r_B^{C/B} [m]. Default [0, 0, 0].
      position_in_body: [0.0, 0.0, 0.0]

    gate:
      # Chi-square gate per marker (3 dof): markers whose NIS exceeds this quantile are rejected
      # and counted as marker_gated. Default 0.999 (NIS 16.27).
      probability: 0.999

    update:
      # "stacked" (all markers of an image in one update) or "sequential" (one by one); the
      # results are identical. Default stacked.
      mode: stacked
      # Iterated-EKF relinearisations per image at most; used only after a large correction
      # (start-up, after an outage). 1 gives the plain EKF. Default 5.
      max_iterations: 5

    initial:
      # 1-sigma of each position axis when the pose is given (set_pose without covariance)
      # rather than solved from markers [m]. Default 0.1.
      position_sigma: 0.1
      # 1-sigma of each velocity axis at start; the filter starts at rest, so this must cover
      # the speed the platform may have then [m/s]. Default 1.0.
      velocity_sigma: 1.0
      # 1-sigma of each Euler angle when the pose is given rather than solved [rad]. Default 0.035.
      attitude_sigma: 0.035
      # 1-sigma of each accelerometer bias axis at start [m/s^2]. Default 0.05.
      accel_bias_sigma: 0.05
      # 1-sigma of each gyro bias axis at start [rad/s]. Default 5.0e-3.
      gyro_bias_sigma: 5.0e-3
