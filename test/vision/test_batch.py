"""Several images at once (MarkerDetector.detect_many, MarkerMeasurer.process_many, the
worker's batches) give exactly what one image at a time gives, and the worker's packed form
(vision/packed.py) unpacks to what process() returns."""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.errors import InputRejected
from fiducial_ins_ros.vision.detector import MarkerDetector
from fiducial_ins_ros.vision.packed import pack_frame, unpack_frame
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig


def _same_packed(a, b) -> bool:
    return (a.t == b.t and a.ids == b.ids and a.status == b.status and a.has == b.has
            and a.rejections == b.rejections and a.unmapped_ids == b.unmapped_ids
            and a.error == b.error and np.array_equal(a.corners, b.corners)
            and np.array_equal(a.sol, b.sol, equal_nan=True))


def test_detect_many_equals_one_at_a_time(dense_map, camera, rendered_frames):
    det = MarkerDetector(dense_map, camera)
    images = [f[0] for f in rendered_frames[:12]]
    images.insert(5, np.zeros((0, 0), np.uint8))                       # unusable
    images.insert(8, np.full((480, 640), 128, np.uint8))               # nothing in it
    for size in (2, 3, 5):
        for j in range(0, len(images), size):
            got = det.detect_many(images[j:j + size])
            assert len(got) == len(images[j:j + size])
            for image, d in zip(images[j:j + size], got):
                if image.size == 0:
                    assert isinstance(d, InputRejected)
                    with pytest.raises(InputRejected):
                        det.detect(image)
                    continue
                ref = det.detect(image)
                assert np.array_equal(d.ids, ref.ids) and d.unmapped_ids == ref.unmapped_ids
                assert np.array_equal(d.corners, ref.corners)
                assert np.array_equal(d.refined, ref.refined)


def test_process_many_equals_one_at_a_time(dense_map, camera, rendered_frames):
    m = MarkerMeasurer(dense_map, camera)
    items = [(0.1 * k, f[0]) for k, f in enumerate(rendered_frames[:9])]
    items.insert(4, (9.0, np.zeros(5, np.uint8)))
    ref = [pack_frame(*m.process(t, image)) for t, image in items]
    assert ref[4].rejections == {"bad_image": 1} and ref[4].error
    assert sum(len(p.ids) for p in ref) > 100
    for size in (2, 3, 4):
        got = []
        for j in range(0, len(items), size):
            got += [pack_frame(*fr) for fr in m.process_many(items[j:j + size])]
        assert all(_same_packed(a, b) for a, b in zip(got, ref))
    # the packed form unpacks to what process() returns
    for (t, image), p in zip(items, ref):
        frame, report = unpack_frame(p)
        f0, r0 = m.process(t, image)
        assert frame.t == f0.t and report.rejections == r0.rejections
        assert report.unmapped_ids == r0.unmapped_ids and report.error == r0.error
        assert [(r.marker_id, r.status) for r in report.results] == \
            [(r.marker_id, r.status) for r in r0.results]
        for a, b in zip(report.results, r0.results):
            assert np.array_equal(a.corners, b.corners)
            assert (a.r_C_iC is None) == (b.r_C_iC is None)
            if a.r_C_iC is not None:
                assert np.array_equal(a.r_C_iC, b.r_C_iC) and np.array_equal(a.R_C, b.R_C)
        assert len(frame.observations) == len(f0.observations) == report.n_accepted
        for a, b in zip(frame.observations, f0.observations):
            assert a.marker_id == b.marker_id and np.array_equal(a.r_G_iG, b.r_G_iG)
            assert np.array_equal(a.r_C_iC, b.r_C_iC) and np.array_equal(a.R_C, b.R_C)


def test_worker_batches_give_the_in_process_results(dense_map, camera, rendered_frames):
    """Three jobs in flight: the worker measures those waiting together; every answer is the
    in-process one for its own image, in submission order."""
    from fiducial_ins_ros.detection_worker import DetectorProcess

    cfg = MeasurementConfig()
    ref = MarkerMeasurer(dense_map, camera, cfg)
    images = [f[0] for f in rendered_frames[:10]]
    w = DetectorProcess(dense_map, cfg, slots=3)
    try:
        got, k = {}, 0
        while len(got) < len(images):
            while k < len(images) and w.submit(k, 0.1 * k, images[k], camera):
                k += 1
            res = w.recv()
            got[res[1]] = res
    finally:
        w.close()
    for i, image in enumerate(images):
        kind, job, frame, report = got[i]
        f0, r0 = ref.process(0.1 * i, image)
        assert kind == "ok" and job == i and frame.t == pytest.approx(0.1 * i)
        assert report.rejections == r0.rejections
        assert [o.marker_id for o in frame.observations] == [o.marker_id for o in f0.observations]
        for a, b in zip(frame.observations, f0.observations):
            assert np.array_equal(a.r_C_iC, b.r_C_iC) and np.array_equal(a.R_C, b.R_C)
