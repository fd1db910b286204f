"""Detection in worker processes: the process and its protocol (:mod:`.process`), and what a
worker sends back (:mod:`.transport`). No rclpy here."""
from .process import DetectorProcess, WorkerDied, serve

__all__ = ["DetectorProcess", "WorkerDied", "serve"]
