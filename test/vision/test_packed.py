"""The packed form (vision/packed.py): pack_frame then unpack_frame gives
back every number of the MarkerFrame and FrameReport, for every kind of detection."""
from __future__ import annotations

import math
import pickle

import numpy as np

from fiducial_ins_ros.vision.packed import (ACCEPTED_ONLY, SOL, PackedFrame, pack_frame,
                                            unpack_frame)
from fiducial_ins_ros.sim.render import true_corners_px
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.detector import Detections
from fiducial_ins_ros.vision.markers import MarkerMap
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig

DOWN = np.diag([1.0, -1.0, -1.0])
OBS_FIELDS = ("r_C_iC", "R_C", "r_G_iG", "R_CM", "R_GM", "pose_cov", "corners_n", "corners_cov")


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True)


def _inputs():
    """A measurer and two frames' detections: accepted markers, a raw-cornered one, one too
    far, one too small, a duplicate and an unmapped id."""
    mm = MarkerMap.grid(5, 5, 0.5, 0.2)
    cam = CameraModel.from_fov()
    m = MarkerMeasurer(mm, cam, MeasurementConfig(max_range_m=1.5))
    ids = np.array([12, 7, 13, 18, 8, 8])
    _, uv, _ = true_corners_px(mm, cam, DOWN, np.array([0.1, 0.0, 1.2]), ids=ids)
    uv[1, 2] += [0.7, -0.3]
    uv[3] = uv[3].mean(0) + 0.02 * (uv[3] - uv[3].mean(0))              # too small
    det = Detections(ids, uv, np.array([True, True, False, True, True, True]), unmapped_ids=(999,))
    far = Detections(np.array([12]), true_corners_px(mm, cam, DOWN, np.array([0.0, 0.0, 1.6]),
                                                     ids=np.array([12]))[1], np.ones(1, bool))
    return m, det, far


def _measured():
    m, det, far = _inputs()
    return m.measure_many([0.25, 0.5], [det, far])


def test_pack_then_unpack_gives_back_every_number():
    measured = _measured()
    statuses = {r.status for _, rep in measured for r in rep.results}
    assert {"ok", "too_small", "duplicate", "too_far"} <= statuses, statuses
    for frame, report in measured:
        packed = pickle.loads(pickle.dumps(pack_frame(frame, report)))   # as the socket has it
        assert isinstance(packed, PackedFrame)
        f2, r2 = unpack_frame(packed)
        assert f2.t == frame.t and r2.t == report.t
        assert (r2.rejections, r2.unmapped_ids, r2.error) == \
            (report.rejections, report.unmapped_ids, report.error)
        assert len(r2.results) == len(report.results)
        for a, b in zip(r2.results, report.results):
            assert (a.marker_id, a.status, a.refined) == (b.marker_id, b.status, b.refined)
            assert _same(a.corners, b.corners)
            assert (a.r_C_iC is None) == (b.r_C_iC is None)
            if b.r_C_iC is not None:
                assert _same(a.r_C_iC, b.r_C_iC) and _same(a.R_C, b.R_C)
                assert a.resid2_px2 == b.resid2_px2 and a.sigma_px == b.sigma_px
            else:
                assert math.isnan(a.resid2_px2)
        assert [o.marker_id for o in f2.observations] == [o.marker_id for o in frame.observations]
        for a, b in zip(f2.observations, frame.observations):
            for name in OBS_FIELDS:
                assert _same(getattr(a, name), getattr(b, name)), name
            assert a.size == b.size
    assert sum(len(f.observations) for f, _ in measured) >= 2


def test_an_empty_frame_packs_too():
    from fiducial_ins_ros.core.measurements import MarkerFrame
    from fiducial_ins_ros.vision.measurement import FrameReport

    frame, report = MarkerFrame(1.0, ()), FrameReport(1.0, (), {"bad_image": 1}, (), "too small")
    f2, r2 = unpack_frame(pack_frame(frame, report))
    assert f2.observations == () and r2.results == () and r2.error == "too small"
    assert r2.rejections == {"bad_image": 1}


def test_the_measurement_writes_what_packing_its_objects_gives():
    """measure_many_packed writes the rows straight (the worker sends them as they are): they
    are exactly pack_frame of the objects unpacked from them, NaN where a detection has no
    solution or is not accepted."""
    m, det, far = _inputs()
    packed = m.measure_many_packed([0.25, 0.5], [det, far])
    assert {s for p in packed for s in p.status} >= {"ok", "too_small", "duplicate", "too_far"}
    for p in packed:
        again = pack_frame(*unpack_frame(p))
        assert (again.t, again.ids, again.status, again.has, again.rejections,
                again.unmapped_ids) == (p.t, p.ids, p.status, p.has, p.rejections, p.unmapped_ids)
        assert _same(again.corners, p.corners) and _same(again.sol, p.sol)
    too_far = packed[1]
    assert too_far.status == ["too_far"] and too_far.has == [True]
    for name in ACCEPTED_ONLY:                              # solved, but not accepted
        assert np.isnan(too_far.sol[0, SOL[name]]).all(), name
    assert np.isfinite(too_far.sol[0, SOL["r_C"]]).all()


def test_unpacked_objects_equal_the_constructors():
    """unpack_frame fills its MarkerResult / MarkerObservation objects a field at a time
    (packed._build): each field, and its type, is what the constructor given the packed
    row's numbers holds, and a detection without a solution has the constructor's defaults
    (a field set out of order fails here)."""
    import dataclasses

    from fiducial_ins_ros.core.measurements import MarkerObservation
    from fiducial_ins_ros.vision.packed import MarkerResult
    mm = MarkerMap.grid(3, 3, 0.5, 0.2)
    cam = CameraModel.from_fov(640, 480, 90.0)
    meas = MarkerMeasurer(mm, cam, MeasurementConfig())
    ids, corners, _ = true_corners_px(mm, cam, DOWN, np.array([0.5, 0.5, 1.2]),
                                      sorted(mm.markers)[:3])
    det = Detections(np.append(ids, 999), np.concatenate((corners, corners[:1] + 40.0)),
                     np.ones(4, bool))
    p = meas.measure_many_packed([1.0], [det])[0]
    frame, report = unpack_frame(p)
    assert len(frame.observations) == 3 and len(report.results) == 4
    for k, r in enumerate(report.results[:3]):
        o = frame.observations[k]
        want_r = MarkerResult(p.ids[k], p.corners[k], "ok", p.sol[k, SOL["r_C"]],
                              p.sol[k, SOL["R_C"]].reshape(3, 3), float(p.sol[k, SOL["resid2"]]),
                              float(p.sol[k, SOL["sigma"]]), True)
        want_o = MarkerObservation(p.ids[k], p.sol[k, SOL["r_C"]],
                                   p.sol[k, SOL["R_C"]].reshape(3, 3), p.sol[k, SOL["r_G"]],
                                   p.sol[k, SOL["R_CM"]].reshape(3, 3),
                                   p.sol[k, SOL["R_GM"]].reshape(3, 3),
                                   p.sol[k, SOL["pose_cov"]].reshape(6, 6),
                                   p.sol[k, SOL["corners_n"]].reshape(4, 2), o.corners_cov,
                                   float(p.sol[k, SOL["size"]]))
        for obj, want in ((r, want_r), (o, want_o)):
            assert type(obj) is type(want)
            for f in dataclasses.fields(want):
                v, w = getattr(obj, f.name), getattr(want, f.name)
                assert type(v) is type(w) and (v == w if not isinstance(w, np.ndarray)
                                               else np.array_equal(v, w)), f.name
    unsolved = report.results[3]
    default = MarkerResult(unsolved.marker_id, unsolved.corners, unsolved.status)
    assert unsolved.status == "unmapped" and unsolved.r_C_iC is None and unsolved.R_C is None
    assert math.isnan(unsolved.resid2_px2) and math.isnan(unsolved.sigma_px)
    assert unsolved.refined is default.refined is True
