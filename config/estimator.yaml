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
      # The IMU defaults are for a sensor on a vehicle, not its datasheet: vibration multiplies the
      # effective white noise 10-30x (VINS-Mono's EuRoC settings are 24x / 40x the ADIS16448
      # datasheet), and scale-factor errors and temperature drift make the biases wander. Datasheet
      # values (a still sensor) diverge on real flights. Measure yours if you can.
      # Gyro white-noise density sqrt(Q^g) [rad/s/sqrt(Hz)]. Default 3.4e-3 (20x ADIS16448).
      gyro_noise_density: 3.4e-3
      # Gyro bias random walk sqrt(Q^beta_g) [rad/s^2/sqrt(Hz)]. Default 1.0e-4.
      gyro_bias_random_walk: 1.0e-4
      # Accelerometer white-noise density sqrt(Q^a) [m/s^2/sqrt(Hz)]. Default 4.0e-2 (20x).
      accel_noise_density: 4.0e-2
      # Accelerometer bias random walk sqrt(Q^beta_a) [m/s^3/sqrt(Hz)]. Default 6.0e-3.
      accel_bias_random_walk: 6.0e-3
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
      # Camera-IMU time offset t_d [s]: an image stamped t_cam was taken at t_cam + t_d on the
      # IMU clock (OpenVINS's calib_camimu_dt convention). A camera stamped 20 ms late (driver
      # or USB latency) has -0.02. Range [-0.5, 0.5]. Default 0.0.
      time_offset: 0.0
      # Estimate t_d online (a 16th, calibration state beside the 15; time_offset is then its
      # prior), for a camera whose stamps are suspect. Rotation makes it observable: within
      # 1 ms in a few seconds of aggressive flight; after 14 s of a 1 m/s figure-eight its
      # sigma is still 3-4 ms; hovering, it stays near its prior (README). Each image's update
      # then waits time_offset_rate_window for the IMU; the output meanwhile has the waiting
      # images applied ahead (core/preview.py). Default false.
      estimate_time_offset: false
      # Prior 1-sigma of t_d when it is estimated. Range [1e-06, 0.5]. Default 0.02.
      time_offset_sigma: 0.02
      # After each (re)start t_d is only considered (its uncertainty counted, its estimate
      # held) for this long, so the start's transient is not read as an offset. Range
      # [0.0, 60.0]. Default 2.0.
      time_offset_hold: 2.0
      # Half width of the window centred on an image over which the gyro is averaged for
      # t_d's Jacobian: one sample's noise would read as information about t_d (narrower
      # windows left the figure-eight's estimate 13 ms off at a sigma of 2 ms). Range
      # [0.0, 0.5]. Default 0.1.
      time_offset_rate_window: 0.1

    gate:
      # Chi-square gate per marker (3 dof): markers whose NIS exceeds this quantile are rejected
      # and counted as marker_gated. Default 0.999 (NIS 16.27).
      probability: 0.999

    map:
      # 1-sigma of each axis of a mapped marker position: how well the map is known (a floor laid
      # out with a tape measure and printed tags: a few mm). Added to the covariance R of every
      # marker measurement [m]. Default 0.003.
      position_sigma: 0.003

    update:
      # "stacked" (all markers of an image in one update) or "sequential" (one by one); the
      # results are identical. Default stacked.
      mode: stacked
      # When an image gives fewer than three markers accepted by their position (7), also use
      # their in-plane rotation from their four corners (the part of a marker's attitude the
      # planar pose ambiguity leaves alone) after the position update: with one marker in view it
      # is what observes yaw; three or more positions observe it already. Markers measured by
      # their corners (update.measurement corners) have it in them and never get it. Default true.
      marker_yaw: true
      # What a marker contributes: "position" (its position relative to the camera, seed (7), 3
      # numbers) or "corners" (its four corners' undistorted image coordinates predicted from the
      # state through its mapped pose and size, 8 numbers, gated on 8 dof: one marker observes
      # yaw). Markers without corners (the signal-level simulator) give their position. Corners,
      # realistic profile, 20 runs per case: pose NEES (6 dof) 6.7-9.5 in every case against
      # 8.1-12.1, position RMSE lower in 5 of 6 cases (figure-eight sparse 16.0 against 22.9 mm);
      # the injected faults of issue 11 are recovered in both modes (README). Default corners.
      measurement: corners
      # Iterated-EKF relinearisations per image at most; used only after a large correction
      # (start-up, after an outage). 1 gives the plain EKF. Default 5.
      max_iterations: 5

    initial:
      # 1-sigma of each position axis when the pose is given (set_pose without covariance)
      # rather than solved from markers [m]. Default 0.1.
      position_sigma: 0.1
      # 1-sigma of each velocity axis at start; the filter starts at rest, so this must cover
      # the speed the platform may have then [m/s]. Default 2.0.
      velocity_sigma: 2.0
      # 1-sigma of each Euler angle when the pose is given rather than solved [rad]. Default 0.035.
      attitude_sigma: 0.035
      # 1-sigma of each accelerometer bias axis at start [m/s^2] (MEMS turn-on offsets reach
      # 0.2 m/s^2). Default 0.12.
      accel_bias_sigma: 0.12
      # 1-sigma of each gyro bias axis at start [rad/s] (MEMS turn-on biases reach 0.1 rad/s; a
      # still IMU before the start measures it, see README). Default 0.06.
      gyro_bias_sigma: 0.06

    adapt:
      # Process-noise adaptation (core/adaptation.py): one common factor on the four IMU noise
      # densities above, moved slowly so that the prior's error the markers show (the cross
      # covariance of the markers of one image, which R does not enter; with one marker in view,
      # the correlation of its successive innovations) matches P. Off by
      # default: the densities above hold on the realistic profile; turn it on when yours are
      # unknown (started 10x off, it comes back within a factor of 2). Reported in /diagnostics
      # (adapt.noise_density_scale) and by `fiducial_ins run`; to freeze it, multiply the four
      # densities by the reported factor and set this false. Default false.
      process_noise: false
      # Sliding window of the adaptation's statistic [s]. Range [0.1, 60.0]. Default 4.0.
      window: 4.0
      # Time constant of the adaptation [s]: how slowly the factor follows the statistic.
      # Range [0.1, 600.0]. Default 4.0.
      time_constant: 4.0
      # Smallest factor the adaptation may put on the configured densities. Range [0.001, 1].
      # Default 0.05.
      min_scale: 0.05
      # Largest factor the adaptation may put on the configured densities. Range [1, 1000].
      # Default 20.
      max_scale: 20.0
      # Frames with a statistic (a cross term: two or more accepted markers; or, one marker in
      # view, its lag term: the same marker in three or more successive frames) the window must
      # hold before the factor may move. Range [1, 10000]. Default 10.
      min_frames: 10
      # After a start or recovery the factor does not move for this long [s]: a fresh filter's P
      # is its prior's, not Q's. Range [0, 600]. Default 2.0.
      settle: 2.0

    recovery:
      # Divergence detection and recovery (core/recovery.py). A frame fails when more than this
      # fraction of its usable (accepted or gated) markers is gated. Range [0, 1]. Default 0.5.
      fail_fraction: 0.5
      # Failing frames in a row before the filter restarts from the markers' pose fixes.
      # Range [1, 1000]. Default 5.
      min_frames: 5
      # Failing frames in a row before a frame showing one marker alone may give that fix (a
      # sparse map; a lone wrong map entry must fail this long first). Range [1, 10000]. Default 15.
      min_frames_single: 15
      # Frames over which the accepted markers' NIS is summed. Range [1, 10000]. Default 15.
      window_frames: 15
      # That windowed NIS per dof above this also counts as divergence (its chi-square band is
      # about 0.7-1.4). Range [1, 1e6]. Default 6.0.
      max_window_nis: 6.0
      # After a recovery the next one waits at least this long [s]. Range [0, 3600]. Default 1.0.
      holdoff: 1.0
      # The wait doubles after each recovery that did not hold, up to this [s]. Range [0, 3600].
      # Default 4.0.
      max_holdoff: 4.0
      # The bias covariance is inflated (once per window) when the windowed NIS exceeds its
      # chi-square quantile at this many standard normal deviates (about 1e-6). Range [0, 100].
      # Default 4.75.
      inflate_tail_z: 4.75
      # That inflation adds this fraction of the initial bias covariance. Range [0, 100].
      # Default 0.25.
      inflate_fraction: 0.25
      # The last two failing frames' pose fixes must agree within this in position [m].
      # Range [0, 100]. Default 0.3.
      fix_agreement: 0.3
      # ... and within this in attitude [rad]. Range [0, 3.2]. Default 0.17.
      fix_agreement_angle: 0.17

    # ==== node (estimator_node; fiducial_ins_ros/ros/node_params.py) ====

    frames:
      # World frame G: header.frame_id of odometry, path, markers and the TF parent. Default "map".
      world: "map"
      # Body frame B: child_frame_id of odometry (its twist is in this frame) and the TF child.
      # Default "base_link".
      body: "base_link"
      # IMU frame: with extrinsics_from_tf, the mounting imu.orientation_in_body_xyzw is read from
      # the TF transform frames.body -> this. Default "imu_link".
      imu: "imu_link"
      # Camera optical frame: with extrinsics_from_tf, camera.orientation_in_body_xyzw and
      # camera.position_in_body are read from the TF transform frames.body -> this. Default
      # "camera_optical_frame".
      camera: "camera_optical_frame"
    # Read the IMU and camera mountings from /tf_static (tf2_ros; a robot's URDF through
    # robot_state_publisher) instead of the imu./camera. parameters; a transform not found within
    # extrinsics_tf_timeout keeps its parameters; the node logs which it used. Default false.
    extrinsics_from_tf: false
    # How long to wait for each mounting transform at start-up [s]. Range [0.0, 60.0]. Default 2.0.
    extrinsics_tf_timeout: 2.0
    # Broadcast world -> body on /tf (needs tf2_ros; without it the node says once that TF is
    # off). Default true.
    publish_tf: true
    # Marker map YAML file; empty: the package's config/markers.yaml. Default "".
    marker_map: ""
    # Camera intrinsics YAML (camera_calibration layout or CameraInfo fields) used until
    # /camera/camera_info arrives; empty: wait for the topic. Default "".
    camera_info_file: ""
    # Rclpy executor for the IMU path: single (SingleThreadedExecutor), multi, or events
    # (rclpy.experimental.EventsExecutor: less CPU per message, but in this rclpy build its
    # steady-clock timers spin and it ignores SIGINT); detection always runs in a worker process.
    # One of: single, multi, events. Default "single".
    executor: "single"
    # Who serves /imu/data: thread (a thread of its own waiting on that subscription alone: no
    # executor round per message, the lowest latency) or executor (a callback of the executor,
    # like the other inputs). One of: thread, executor. Default "thread".
    imu_reader: "thread"
    # Before subscribing to the sensors, run a throwaway pipeline over 0.5 s of the synthetic stream
    # so that every compiled step is compiled or loaded from numba's cache (about 0.6 s when cached;
    # without it the first images after an install stalled the IMU path while numba compiled).
    # Default true.
    warm_up: true
    # Subscription depth of /imu/data (best effort, volatile: sensor-data QoS with a deeper queue,
    # so that a 1 kHz burst is not dropped). Range [1, 10000]. Default 200.
    imu_queue_depth: 200
    # Subscription depth of the image topic (best effort, volatile: sensor-data QoS); an image
    # overwritten in it before the executor took it is counted as image_lost_before_take. Range [1,
    # 1000]. Default 5.
    image_queue_depth: 5
    # History depth of the /fiducial_ins/odom publisher (reliable): a subscriber further behind
    # than this loses states. Raise it where states come in bursts to a recorder, as in a
    # reproducible replay (image.max_wait_for_detection > 0 releases held IMU samples together).
    # Range [1, 100000]. Default 100.
    odom_queue_depth: 100

    vision:
      # Auto: the corner noise of R (7) is scaled to what the markers' own pose-fit residuals
      # measure (robust, over the last vision.corner_noise_window markers; vision.sigma_px is the
      # prior); fixed: R from vision.sigma_px as given (the estimate is still reported in
      # /diagnostics as vision.corner_sigma_px). One of: auto, fixed. Default "auto".
      corner_noise: "auto"
      # Markers the corner noise estimate is based on (the last ones; the estimate is recomputed
      # every 10). Range [50, 1000000]. Default 1000.
      corner_noise_window: 1000
      # Corner noise floor per pixel coordinate of the measurement covariance R of seed (7) [px]
      # (real cameras, with sigma_edge_px 10: 0.54 / 0.39 / 0.28 px at 20 / 30 / 50 px edges; the
      # package's own renders need only 0.045 and 1.43; with vision.corner_noise auto the prior,
      # until 10 markers were seen). Range [0.0001, 10.0]. Default 0.2.
      sigma_px: 0.2
      # Corner noise that falls with the marker's edge e: sigma = sqrt(sigma_px^2 + (sigma_edge_px /
      # e)^2) [px]. Range [0.0, 100.0]. Default 10.0.
      sigma_edge_px: 10.0
      # Markers farther from the camera are rejected (too_far) [m]. Range [0.01, 1000.0]. Default
      # 15.0.
      max_range: 15.0
      # Markers with a shorter edge in the image are rejected (too_small) [px]. Range [0.0,
      # 10000.0]. Default 12.0.
      min_edge_px: 12.0
      # Markers seen more obliquely are rejected (too_oblique) [deg]. Range [1.0, 90.0]. Default
      # 75.0.
      max_view_angle: 75.0
      # Between keyframes, measure the mapped markers where the previous frames' camera poses
      # predict them (refined and verified by their code, ids known) instead of detecting over
      # the whole frame; falls back to a full-frame detection when a prediction is uncertain or
      # a marker predicted in view is not found. Deterministic: the node and fiducial_ins run
      # still agree. Default true.
      tracking: true
      # With vision.tracking, a full-frame detection every this many images. Range [1, 1000].
      # Default 20.
      keyframe_interval: 20

    image:
      # Subscribe /camera/image_raw/compressed (sensor_msgs/CompressedImage, jpeg or png) instead of
      # /camera/image_raw. Default false.
      compressed: false
      # Images waiting for detection; when the detector falls behind the oldest waiting image is
      # dropped and counted (image_dropped_busy). Range [1, 100]. Default 2.
      queue_size: 2
      # The detection worker process runs this much below the node in scheduling priority (nice):
      # when the cores are busy the IMU path gets one first (a shorter latency tail at start-up)
      # and detection waits: its images are dropped and counted (image_dropped_busy) and the
      # position is worse, so 0 unless the latency matters more than the accuracy. Range [0, 19].
      # Default 0.
      worker_nice: 0
      # 0: the IMU path never waits (default). > 0: reproducible replays, the published odometry
      # exactly that of the offline 'fiducial_ins run': an IMU sample waits until an image stamped
      # after it has arrived and the images before it are applied, up to this long after it arrived
      # [s] (held samples go out together: a recorder may need odom_queue_depth raised; at the end
      # of a replay, once the IMU and camera publishers are gone, they go at once).
      # Range [0.0, 60.0]. Default 0.0.
      max_wait_for_detection: 0.0
      # With image.max_wait_for_detection > 0: an IMU sample is processed only after this many newer
      # ones arrived as well (or it waited image.max_wait_for_detection). Range [0, 1000].
      # Default 5.
      imu_lag_samples: 5

    history:
      # How far back a late image can still be applied at its own stamp (IMU samples and states kept
      # for roll-back and replay) [s]. Range [0.05, 30.0]. Default 1.0.
      seconds: 1.0
      # IMU samples (and filter states) older than history.seconds kept before the history is
      # trimmed: it is cut in batches of this many, one list deletion per batch instead of one per
      # IMU sample. Range [1, 100000]. Default 64.
      extra_samples: 64

    init:
      # Markers needed in one image to initialise automatically from it (and for a recovery's
      # multi-marker fix). Range [3, 100]. Default 3.
      min_markers: 3
      # When no image shows init.min_markers markers, start from the best single marker's four
      # corners (the planar ambiguity resolved by the accelerometer's up direction). Default true.
      single_marker: true
      # Before the start, a window this long over which the IMU stood still gives the gyro bias
      # (and, when it ends at the start, roll and pitch) [s]. Range [0.05, 60]. Default 1.0.
      still_window: 1.0
      # The IMU counts as still over that window when its gyro spread stays below this [rad/s]
      # Range [1e-6, 10]. Default 0.1.
      still_gyro_std: 0.1
      # ... and its specific-force spread below this [m/s^2]: a vehicle standing with its motors
      # running vibrates (0.5 m/s^2 in the realistic profile, which 0.3 never took for still);
      # slow motion is told apart by its drifting quarter means (core/initialization.py,
      # STILL_DRIFT_CHI2). Range [1e-6, 100]. Default 1.5.
      still_accel_std: 1.5
      # A still window that ended longer than this before the start is not used [s].
      # Range [0, 3600]. Default 60.
      still_max_age: 60.0
      # A still window that ended at most this long before the start also gives roll and pitch
      # [s]. Range [0, 10]. Default 0.25.
      still_at_start: 0.25
      # The mean specific force over this long before a fix gives 'up' (a start in motion, the
      # single-marker ambiguity) [s]. Range [0.001, 10]. Default 0.1.
      up_window: 0.1
      # At a start in motion, the acceleration that mean holds beyond gravity, per axis
      # (1-sigma) [m/s^2]: it still fixes a small single marker's tilt to about 6 deg.
      # Range [0.001, 100]. Default 1.0.
      start_accel_allowance: 1.0
      # Start from init.position / init.orientation_xyzw at the first IMU sample instead of waiting
      # for markers (sigmas: initial.*). Default false.
      use_given_pose: false
      # The given initial position of B in G [m]. Range [-1000000.0, 1000000.0]. Default [0.0, 0.0,
      # 0.0].
      position: [0.0, 0.0, 0.0]
      # The given initial attitude (quaternion rotating body vectors into G). Range [-1.0, 1.0].
      # Default [0.0, 0.0, 0.0, 1.0].
      orientation_xyzw: [0.0, 0.0, 0.0, 1.0]

    time:
      # An IMU stamp this much older than the last one (a bag restarted) resets the filter; smaller
      # steps back are dropped and counted [s]. Range [0.0, 3600.0]. Default 1.0.
      max_backward_jump: 1.0
      # No IMU sample for this long resets the filter [s]. Range [0.01, 3600.0]. Default 1.0.
      max_imu_gap: 1.0

    diagnostics:
      # Period of /diagnostics (wall clock) [s]. Range [0.05, 60.0]. Default 1.0.
      period: 1.0
      # Loss-of-markers policy: WARN when no marker update was accepted for this long [s]. Range
      # [0.0, 3600.0]. Default 0.5.
      warn_after: 0.5
      # Loss-of-markers policy: ERROR when no marker update was accepted for this long [s]. Range
      # [0.0, 3600.0]. Default 2.0.
      error_after: 2.0
      # ERROR when the largest position 1-sigma exceeds this [m]. Range [0.0001, 1000.0]. Default
      # 0.5.
      max_position_sigma: 0.5

    path:
      # Stamp interval between poses kept in /fiducial_ins/path [s]. Range [0.0, 60.0]. Default 0.1.
      period: 0.1
      # Poses kept in /fiducial_ins/path (oldest dropped). Range [1, 100000]. Default 1000.
      max_length: 1000
      # Period of /fiducial_ins/path (wall clock) [s]. Range [0.05, 60.0]. Default 0.5.
      publish_period: 0.5

    markers:
      # The whole map is included in /fiducial_ins/markers at most this often (seen and used markers
      # after every image) [s]. Range [0.1, 3600.0]. Default 2.0.
      map_period: 2.0
