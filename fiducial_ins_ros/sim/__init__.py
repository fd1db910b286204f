"""The simulator: ground-truth trajectories and synthetic sensors (IMU, marker measurements,
camera images). It drives the very same estimator code as live topics and bags."""
