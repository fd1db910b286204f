"""The shared pipeline and the offline commands: a simulated bag in, odometry out.

The bag is rendered images + IMU from the simulator (4 s of figure8), written once per module.
"""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.cli import main as cli_main
from fiducial_ins_ros.core.rotations import quat_xyzw_to_euler
from fiducial_ins_ros.errors import BagError
from fiducial_ins_ros.io.bag import BagReader
from fiducial_ins_ros.offline import load_params_file, run_bag
from fiducial_ins_ros.pipeline import OK, TimeBase
from fiducial_ins_ros.ros.conversions import odometry_to_record

DURATION = 4.0


def read_odometry(path) -> tuple[dict[int, object], dict[int, object]]:
    """(estimates, truth) by stamp [ns] from an output bag."""
    est, truth = {}, {}
    with BagReader(path) as r:
        for m in r.messages(["/fiducial_ins/odom", "/ground_truth/odom"]):
            rec = odometry_to_record(m.decode())
            (est if m.topic == "/fiducial_ins/odom" else truth)[rec.stamp_ns] = rec
    return est, truth


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "sim.mcap"
    assert cli_main(["simulate", "--scenario", "figure8", "--duration", str(DURATION),
                     "--out", str(out), "--quiet"]) == 0
    return out


def test_simulated_bag_has_the_sim_topics(sim_bag):
    with BagReader(sim_bag) as r:
        topics = r.topics()
        counts: dict[str, int] = {}
        for m in r.messages():
            counts[m.topic] = counts.get(m.topic, 0) + 1
    assert topics == {"/imu/data": "sensor_msgs/msg/Imu", "/ground_truth/odom": "nav_msgs/msg/Odometry",
                      "/ground_truth/imu_bias": "sensor_msgs/msg/Imu",
                      "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
                      "/camera/image_raw": "sensor_msgs/msg/Image"}
    assert counts["/imu/data"] == counts["/ground_truth/odom"] == int(DURATION * 200) + 1
    assert counts["/ground_truth/imu_bias"] == len(range(0, counts["/imu/data"], 10))
    assert counts["/camera/image_raw"] == counts["/camera/camera_info"] == int(DURATION * 30)


def test_run_converges_to_ground_truth(sim_bag, tmp_path):
    out = tmp_path / "out.mcap"
    s = run_bag(sim_bag, out, progress=False)
    assert s.error == "" and s.imu == int(DURATION * 200) + 1 and s.rejected_images == 0
    est, truth = read_odometry(out)
    assert len(est) == s.odom and len(truth) == s.truth == s.imu
    assert len(est) > 0.95 * s.imu                 # initialised within the first images
    common = sorted(set(est) & set(truth))
    assert len(common) == len(est)                 # one estimate per IMU stamp
    late = common[len(common) // 2:]
    pos = np.array([est[k].r_G - truth[k].r_G for k in late])
    att = np.array([quat_xyzw_to_euler(est[k].quat_xyzw) - quat_xyzw_to_euler(truth[k].quat_xyzw)
                    for k in late])
    att = (att + np.pi) % (2 * np.pi) - np.pi
    assert np.sqrt((pos ** 2).sum(1).mean()) < 0.02          # [m]
    assert np.degrees(np.sqrt((att ** 2).sum(1).mean())) < 1.0
    # the published covariance is consistent with the error (3 sigma per axis, almost always)
    sig = np.array([np.sqrt(np.diag(est[k].pose_cov)[:3]) for k in late])
    assert np.mean(np.abs(pos) < 3 * sig) > 0.95


def test_run_is_deterministic_whatever_the_detection_processes(sim_bag, tmp_path):
    """In this process, in one worker, or in three (jobs sent in batches): the same output."""
    outs = []
    for n in (0, 1, 3):
        out = tmp_path / f"w{n}.mcap"
        s = run_bag(sim_bag, out, progress=False, workers=n)
        assert s.error == "" and s.detector_restarts == 0 and not s.detector_errors
        outs.append(read_odometry(out)[0])
    ref = outs[0]
    assert len(ref) > 0.95 * int(DURATION * 200)
    for est in outs[1:]:
        assert est.keys() == ref.keys()
        assert all(np.array_equal(est[k].as_vector(), ref[k].as_vector()) for k in ref)


def test_run_with_tracking_is_deterministic_and_as_accurate(sim_bag, tmp_path):
    """vision.tracking (the default): frames of one chain wait for each other's results,
    chains run in parallel; the output is the same in this process, one worker or three, most
    frames are tracked, and the estimate is as good as with full-frame detection (tracking
    off)."""
    params = load_params_file(None)
    params["vision.tracking"] = True
    outs, summaries = [], []
    for n in (0, 1, 3):
        out = tmp_path / f"t{n}.mcap"
        s = run_bag(sim_bag, out, params, progress=False, workers=n)
        assert s.error == "" and s.detector_restarts == 0 and not s.detector_errors
        outs.append(read_odometry(out)[0])
        summaries.append(s)
    ref = outs[0]
    for est in outs[1:]:
        assert est.keys() == ref.keys()
        assert all(np.array_equal(est[k].as_vector(), ref[k].as_vector()) for k in ref)
    counts = summaries[0].tracking
    assert counts == summaries[2].tracking and sum(counts.values()) == summaries[0].images
    assert counts["tracked"] > 0.7 * summaries[0].images, counts
    assert "tracked" in summaries[0].text()
    full = tmp_path / "full.mcap"
    s_full = run_bag(sim_bag, full, {**params, "vision.tracking": False}, progress=False,
                     workers=1)
    assert s_full.tracking == {} and "tracked" not in s_full.text()
    est_full, truth = read_odometry(full)
    common = sorted(set(ref) & set(truth))[len(ref) // 2:]
    rmse = lambda est: np.sqrt(np.mean([np.sum((est[k].r_G - truth[k].r_G) ** 2)  # noqa: E731
                                        for k in common]))
    assert rmse(ref) < 1.2 * rmse(est_full) + 1e-4, (rmse(ref), rmse(est_full))
    assert summaries[0].markers_accepted > 0.9 * s_full.markers_accepted


def test_tracked_chains_are_spread_over_the_workers(sim_bag, tmp_path, monkeypatch):
    """With tracking, the run's chains go to both workers: the busiest-first choice sent every
    tracked frame to the first worker (its slots never filled), and the other one idled through
    the run (issue 13). Now every job goes to the least busy worker that has a free slot:
    checked at each submission, which holds whatever the machine's speed (how the jobs split
    follows how fast each worker answers: about half each on a quiet machine, 33 / 87 of 120
    seen with another test file beside it, which a test must not depend on)."""
    from fiducial_ins_ros.detection_worker import DetectorProcess

    workers: list = []
    loads: list[tuple[int, int]] = []              # (the chosen one's jobs, the least of all)
    init, submit = DetectorProcess.__init__, DetectorProcess.submit

    def registered(self, *args, **kwargs):
        init(self, *args, **kwargs)
        workers.append(self)

    def checked(self, *args, **kwargs):
        loads.append((self.busy, min(d.busy for d in workers if d.has_free_slot())))
        return submit(self, *args, **kwargs)

    monkeypatch.setattr(DetectorProcess, "__init__", registered)
    monkeypatch.setattr(DetectorProcess, "submit", checked)
    params = load_params_file(None)
    params["vision.tracking"] = True
    s = run_bag(sim_bag, tmp_path / "o.mcap", params, progress=False, workers=2)
    assert s.error == "" and s.detector_restarts == 0
    assert len(workers) == 2 and len(loads) == s.images
    assert all(chosen == least for chosen, least in loads), \
        [k for k, (c, m) in enumerate(loads) if c != m][:10]
    assert any(chosen > 0 for chosen, _ in loads)     # jobs were in flight together


def test_a_detection_worker_killed_during_a_run_is_restarted_and_counted(sim_bag, tmp_path):
    """The run goes on to the end: the images the dead worker had are counted as detector
    errors, the worker is restarted, and odometry keeps coming at every IMU sample."""
    import os
    import signal
    from pathlib import Path

    killed = []

    def kill_a_worker(_msg) -> None:
        if killed:
            return
        for task in Path(f"/proc/{os.getpid()}/task").iterdir():
            for child in (task / "children").read_text().split():
                cmd = Path(f"/proc/{child}/cmdline").read_bytes()
                if b"fiducial_ins_ros.detection_worker" in cmd:
                    os.kill(int(child), signal.SIGKILL)
                    killed.append(int(child))
                    return

    out = tmp_path / "out.mcap"
    s = run_bag(sim_bag, out, progress=False, workers=2, on_output=kill_a_worker)
    assert killed and s.error == ""
    assert s.detector_restarts == 1
    assert all("died" in e or "gone" in e for e in s.detector_errors)
    assert len(s.detector_errors) <= 2 * 6           # at most the two batches it held
    est, _ = read_odometry(out)
    assert len(est) == s.odom and s.odom > 0.95 * s.imu


def test_truncated_input_gives_a_clear_error_and_a_valid_output(sim_bag, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = sim_bag.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "out.mcap"
    code = cli_main(["run", str(cut), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1
    assert "truncated or damaged" in err and "Traceback" not in err
    est, truth = read_odometry(out)                # a complete, readable bag
    assert 0 < len(est) < int(DURATION * 200) and len(truth) > len(est)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert cli_main(["run", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o.mcap"),
                     "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
    bad = tmp_path / "p.yaml"
    bad.write_text("fiducial_ins:\n  ros__parameters:\n    gate:\n      probability: 2.0\n")
    assert cli_main(["run", "x.mcap", "--out", "o.mcap", "--params", str(bad)]) == 1
    assert "gate.probability" in capsys.readouterr().err
    assert cli_main(["simulate", "--scenario", "loop", "--out", str(tmp_path / "s.mcap")]) == 1
    assert "unknown scenario" in capsys.readouterr().err


def test_time_base_is_exact_and_shared():
    a, b = TimeBase(), TimeBase()
    t = a.seconds(1_797_176_837_373_998_606)
    assert b.seconds(1_797_176_837_500_000_000) > 0 and a.epoch_ns == b.epoch_ns
    assert a.ns(t) == 1_797_176_837_373_998_606
    assert abs(t) < 1000.0


def test_pipeline_status_policy_and_bad_images(sim_bag):
    """Feed the bag by hand: diagnostics say why before initialisation, then OK; then an outage
    of markers turns WARN then ERROR per the policy; bad images are counted by reason."""
    from fiducial_ins_ros.pipeline import ERROR, WARN, pipeline_from_params
    from fiducial_ins_ros.ros import feed

    values = load_params_file(None)
    pipe = pipeline_from_params(values)
    level, message, _ = pipe.status()
    assert level == WARN and "IMU" in message
    msgs = []
    with BagReader(sim_bag) as r:
        for m in r.messages(["/imu/data", "/camera/image_raw", "/camera/camera_info"]):
            msgs.append((m.topic, m.decode()))
    outage_from = 1.5        # [s] after the first IMU sample: no markers from then on
    t_first = None
    ok_seen = False
    for topic, msg in msgs:
        if topic == "/imu/data":
            sample = feed.imu_sample(pipe, msg)
            t_first = sample.t if t_first is None else t_first
            pipe.add_imu(sample)
        elif topic == "/camera/camera_info":
            feed.camera_info(pipe, msg)
        elif t_first is not None:
            t, img, _ = feed.image_mono(pipe, msg, False)
            if t - t_first < outage_from:
                pipe.process_image(t, img)
                level, message, _ = pipe.status()
                ok_seen |= level == OK
    assert ok_seen
    level, message, values_ = pipe.status()
    tsm = values_["time_since_marker_update"]
    assert tsm > values["diagnostics.error_after"] - 0.1
    assert level in (WARN, ERROR) and "no marker update" in message
    # a wrong encoding and a size mismatch are rejected with their reasons
    topic, img_msg = next(x for x in msgs if x[0] == "/camera/image_raw")
    img_msg.encoding = "yuv422"
    assert feed.image_mono(pipe, img_msg, False) is None
    assert pipe.counters["image_bad_encoding"] == 1
    with pytest.raises(Exception, match="image_size_mismatch"):
        pipe.measure(0.0, np.zeros((10, 10), np.uint8))
    assert pipe.counters["image_size_mismatch"] == 1


def test_load_params_rejects_unknown_keys(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("fiducial_ins:\n  ros__parameters:\n    no_such_key: 1\n")
    with pytest.raises(Exception, match="no_such_key"):
        load_params_file(p)
    with pytest.raises(BagError):
        run_bag(tmp_path / "missing.mcap", tmp_path / "o.mcap", progress=False)
