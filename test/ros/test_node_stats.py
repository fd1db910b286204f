"""The node's running statistics: whole-run latency quantiles and lost-message counting."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fiducial_ins_ros.ros.node_stats import LatencyHistogram, SequenceGaps


def test_latency_histogram_quantiles_match_numpy_to_a_bin():
    rng = np.random.default_rng(0)
    ms = np.concatenate((rng.gamma(2.0, 0.3, 20000), rng.uniform(3, 40, 300)))
    h = LatencyHistogram()
    for v in ms:
        h.add(float(v))
    assert h.n == ms.size
    for p in (0.5, 0.9, 0.99):
        q = h.quantile(p)
        assert np.percentile(ms, 100 * p) <= q <= np.percentile(ms, 100 * p) + LatencyHistogram.BIN_MS + 1e-9


def test_latency_histogram_edges():
    h = LatencyHistogram()
    assert h.quantile(0.99) == math.inf           # nothing yet
    h.add(-3.0)                                   # a stamp ahead of this clock counts as 0
    h.add(1e6)                                    # beyond the last bin: kept in it
    assert h.n == 2
    assert h.quantile(0.5) == pytest.approx(LatencyHistogram.BIN_MS)
    assert h.quantile(1.0) == pytest.approx((LatencyHistogram.N_BINS + 1) * LatencyHistogram.BIN_MS)


def test_sequence_gaps_count_missing_numbers_and_restarts():
    g = SequenceGaps()
    assert [g.feed(s) for s in (1, 2, 3, 7, 8, None, 9, 12)] == [0, 0, 0, 3, 0, 0, 0, 2]
    assert g.feed(1) == 0                         # publisher restarted
    assert g.feed(2) == 0 and g.feed(5) == 2


def test_latency_timeline_splits_start_up_steady_state_and_windows():
    from fiducial_ins_ros.ros.node_stats import LatencyTimeline
    tl = LatencyTimeline(startup_s=10.0)
    assert tl.values() == {} and tl.close_window(0.0) == {}
    for k in range(2000):                 # 20 s at 100 Hz: a 9 ms spike in the first seconds
        t = 100.0 + 0.01 * k
        tl.add(9.0 if k in (50, 51, 52) else 0.5, t)
        if k % 100 == 99:
            w = tl.close_window(t)
            assert w["window_count"] == 100 and w["window_end_s"] == pytest.approx(0.01 * k)
            assert w["window_max"] == (9.0 if k == 99 else 0.5)
            assert w["window_p99"] == pytest.approx(9.05 if k == 99 else 0.55)
    v = tl.values()
    assert v["run_count"] == 2000 and v["startup_count"] == 1000 and v["steady_count"] == 1000
    assert v["startup_p99"] == pytest.approx(0.55) and v["steady_p99"] == pytest.approx(0.55)
    assert v["run_p50"] == pytest.approx(0.55)
