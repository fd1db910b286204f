# Default simulated camera: 640x480, 90 deg horizontal field of view, square pixels, no
# distortion (CameraModel.from_fov(640, 480, 90.0)). camera_calibration / ROS camera_info YAML
# layout; `fiducial_ins detect --camera-info` and CameraModel.from_camera_info_dict read it.
image_width: 640
image_height: 480
camera_name: fiducial_ins_sim
camera_matrix:
  rows: 3
  cols: 3
  data: [320.0, 0.0, 319.5, 0.0, 320.0, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [320.0, 0.0, 319.5, 0.0, 0.0, 320.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
