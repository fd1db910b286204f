"""The job runner: the same results in this process, in local processes and on a Dask cluster
(a LocalCluster), and a clear error without dask.distributed or without a scheduler."""
from __future__ import annotations

import sys

import pytest

from fiducial_ins_ros.errors import ConfigError
from fiducial_ins_ros.eval.jobs import JobRunner, dask_client
from fiducial_ins_ros.eval.study import StudyCase, run_study


def _affine(shared, a, b):
    return shared["scale"] * a + b


def _power(a, b):
    return a ** b


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as c:
        yield c


def test_runner_gives_the_same_results_everywhere(cluster):
    jobs = [(a, b) for a in range(4) for b in (0.5, -2.0)]
    expected = [3 * a + b for a, b in jobs]
    shared = {"scale": 3}
    with JobRunner(_affine, shared=shared, workers=1) as r:
        assert r.where == "this process"
        assert r.map(jobs) == expected
    with JobRunner(_affine, shared=shared, workers=2) as r:
        assert r.where == "2 local processes"
        assert r.map(jobs) == expected
        assert r.map(jobs[:3]) == expected[:3]          # the pool serves several batches
    with JobRunner(_affine, shared=shared, scheduler=cluster.scheduler_address) as r:
        assert r.where.startswith(("dask scheduler tcp://", "dask scheduler inproc://"))
        assert r.map(jobs) == expected
        assert r.map([]) == []
    with JobRunner(_power, scheduler=cluster.scheduler_address) as r:
        assert r.map([(2, 3), (3, 2)]) == [8, 9]


def test_study_on_a_local_cluster_equals_local_processes(cluster):
    case = [StudyCase("hover", 10.0, "dense")]
    kw = dict(runs=2, duration=3.0, smoother=False, baselines=False)
    local, _ = run_study(case, workers=2, **kw)
    dask, _ = run_study(case, scheduler=cluster.scheduler_address, **kw)
    assert local[0].runs["ekf_pos"] == dask[0].runs["ekf_pos"]
    assert local[0].runs["ekf_nees"] == dask[0].runs["ekf_nees"]
    assert len(dask[0].runs["ekf_pos"]) == 2


def test_clear_error_without_dask(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)       # import distributed fails
    with pytest.raises(ConfigError, match="dask"):
        JobRunner(_power, scheduler="tcp://127.0.0.1:1")


def test_clear_error_when_the_scheduler_is_not_there():
    pytest.importorskip("distributed")
    with pytest.raises(ConfigError, match="cannot reach the Dask scheduler"):
        dask_client("tcp://127.0.0.1:9", timeout_s=2.0)           # discard port: nobody listens
