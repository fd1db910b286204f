"""Small running statistics of the estimator node's inputs and outputs (no rclpy)."""
from __future__ import annotations

import math

__all__ = ["LatencyHistogram", "SequenceGaps"]


class LatencyHistogram:
    """Latencies since start in 0.05 ms bins up to 200 ms (beyond: the last bin), for quantiles
    over the whole run at the cost of one list increment per sample (the deques above keep only
    the last 5000). A quantile is the upper edge of its bin. Stamps ahead of the clock count as
    0 (the stamp is the sender's clock)."""

    BIN_MS = 0.05
    N_BINS = 4000

    def __init__(self) -> None:
        self.counts = [0] * (self.N_BINS + 1)
        self.n = 0

    def add(self, ms: float) -> None:
        k = int(ms / self.BIN_MS) if ms > 0.0 else 0
        self.counts[k if k < self.N_BINS else self.N_BINS] += 1
        self.n += 1

    def quantile(self, p: float) -> float:
        target, acc = p * self.n, 0
        for k, c in enumerate(self.counts):
            acc += c
            if acc >= target and acc > 0:
                return (k + 1) * self.BIN_MS
        return math.inf


class SequenceGaps:
    """Messages missing from a stream of publication sequence numbers (rmw message info)."""

    def __init__(self) -> None:
        self.last: int | None = None

    def feed(self, seq: int | None) -> int:
        """How many numbers were skipped before ``seq`` (0 for the first, for None, and after
        a number that goes back: a restarted publisher starts again at 1)."""
        if seq is None:
            return 0
        last, self.last = self.last, seq
        return seq - last - 1 if last is not None and seq > last + 1 else 0
