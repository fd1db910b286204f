"""The simulated bag's camera delay: the same images, stamped late (what camera.time_offset undoes)."""
import numpy as np

from fiducial_ins_ros.ros.sim_source import SimSettings, sim_messages


def _images(settings):
    return [(ns, bytes(m.data)) for ns, topic, m in sim_messages(settings)
            if topic == "/camera/image_raw"]


def test_camera_delay_stamps_the_same_images_late():
    on_time = _images(SimSettings(duration_s=0.3))
    late = _images(SimSettings(duration_s=0.3, camera_delay_s=0.02))
    assert len(late) == len(on_time) >= 9
    assert [ns for ns, _ in late] == [ns + 20_000_000 for ns, _ in on_time]
    assert all(a == b for (_, a), (_, b) in zip(late, on_time))
    stamps = [ns for ns, topic, _ in sim_messages(SimSettings(duration_s=0.3, camera_delay_s=0.02))]
    assert np.all(np.diff(stamps) >= 0)                  # still in stamp order for the bag
