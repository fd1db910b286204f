"""Small running statistics of the estimator node's inputs and outputs (no rclpy)."""
from __future__ import annotations

import bisect
import itertools
import math

__all__ = ["LatencyHistogram", "LatencyTimeline", "SequenceGaps"]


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
        if self.n == 0:
            return math.inf
        cumulative = list(itertools.accumulate(self.counts))       # in C: ~40 us, not ~400 us
        k = bisect.bisect_left(cumulative, max(p * self.n, 1))
        return (min(k, self.N_BINS) + 1) * self.BIN_MS


class LatencyTimeline:
    """Where in time a latency tail sits: histograms of the whole run, of its start-up (the first
    ``startup_s`` of wall time after the first sample: imports settling, caches, the first images,
    the filter's start) and of the steady state after it, plus a window that
    :meth:`close_window` ends (the node closes one per /diagnostics message, about once a second)
    with its p99, maximum and its place in the run. ``add`` runs in the IMU thread, the window
    is closed in the executor's: a swap of one reference, so at worst a sample lands in the
    window just closed."""

    def __init__(self, startup_s: float = 10.0) -> None:
        self.startup_s = startup_s
        self.run, self.startup, self.steady = LatencyHistogram(), LatencyHistogram(), LatencyHistogram()
        self._window, self._window_max = LatencyHistogram(), 0.0
        self.t0: float | None = None

    def add(self, ms: float, now: float) -> None:
        """One latency ``ms`` at ``now`` [s] (time.perf_counter, as :meth:`close_window`)."""
        if self.t0 is None:
            self.t0 = now
        (self.startup if now - self.t0 < self.startup_s else self.steady).add(ms)
        self.run.add(ms)
        self._window.add(ms)
        if ms > self._window_max:
            self._window_max = ms

    def close_window(self, now: float) -> dict[str, float]:
        """The window since the last call (empty dict when it saw no sample): its end in seconds
        since the first sample, count, p99 and maximum [ms]; a new window starts."""
        w, mx = self._window, self._window_max
        self._window, self._window_max = LatencyHistogram(), 0.0
        if not w.n or self.t0 is None:
            return {}
        return {"window_end_s": now - self.t0, "window_count": float(w.n),
                "window_p99": w.quantile(0.99), "window_max": mx}

    def values(self) -> dict[str, float]:
        """p50 / p99 / count of the run, the start-up and the steady state (where they have
        samples), keyed ``run_p99`` etc."""
        out: dict[str, float] = {}
        for name, h in (("run", self.run), ("startup", self.startup), ("steady", self.steady)):
            if h.n:
                out[f"{name}_p50"] = h.quantile(0.50)
                out[f"{name}_p99"] = h.quantile(0.99)
                out[f"{name}_count"] = float(h.n)
        return out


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
