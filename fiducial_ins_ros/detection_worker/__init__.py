"""Detection in worker processes: the process and its protocol (:mod:`.process`); what a
worker sends back is :mod:`..vision.packed`. No rclpy here."""
from .process import DetectorProcess, WorkerDied, serve

__all__ = ["DetectorProcess", "WorkerDied", "serve"]
