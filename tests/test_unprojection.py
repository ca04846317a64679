"""Unprojection (Rust, through the pyo3 module) against ManiSkill's own cameras: the
depth of a known box's pixels must land on the box's surface within a millimetre."""

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import chained_policy
from tasks import rig


def box_surface_distance(points_box_frame: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Unsigned distance of points to the surface of an axis-aligned box centred at 0."""
    q = np.abs(points_box_frame) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return np.abs(outside + inside)


@pytest.mark.render
@pytest.mark.parametrize("camera", ["left_shoulder", "right_shoulder", "wrist", "front"])
def test_box_pixels_unproject_onto_the_box(probe_observation, camera):
    o = probe_observation
    i = rig.CAMERA_NAMES.index(camera)
    mask = o["segmentation"][i] == o["box_id"]
    # interior pixels only: an edge pixel's depth may belong to the table behind it
    interior = binary_erosion(mask, iterations=1)
    assert interior.sum() >= 15, f"{camera}: box covers only {interior.sum()} interior pixels"
    points, valid = chained_policy.unproject_depth(o["depth"][i], o["intrinsics"][i], o["camera_to_world"][i])
    assert valid[interior].all()
    world = points[interior].astype(np.float64)
    box = o["box_pose"]
    r = box.to_transformation_matrix()
    local = (world - r[:3, 3]) @ r[:3, :3]
    d = box_surface_distance(local, np.asarray(o["box_half_size"]))
    # ManiSkill's depth is quantised to 1 mm: the error along a ray is at most that
    assert np.max(d) < 1.0e-3, f"{camera}: max distance to the box surface {np.max(d) * 1e3:.2f} mm"


@pytest.mark.render
def test_batched_unprojection_matches_per_camera(probe_observation):
    o = probe_observation
    points, valid = chained_policy.unproject_depth(o["depth"], o["intrinsics"], o["camera_to_world"])
    assert points.shape == o["depth"].shape + (3,) and points.dtype == np.float32
    for i in range(len(rig.CAMERA_NAMES)):
        p1, v1 = chained_policy.unproject_depth(o["depth"][i], o["intrinsics"][i], o["camera_to_world"][i])
        np.testing.assert_array_equal(p1, points[i])
        np.testing.assert_array_equal(v1, valid[i])


@pytest.mark.render
def test_table_pixels_lie_on_the_table_plane(probe_observation):
    """The table top is z = 0: its pixels from the static cameras must unproject there."""
    o = probe_observation
    for name in ("left_shoulder", "right_shoulder", "front"):
        i = rig.CAMERA_NAMES.index(name)
        points, valid = chained_policy.unproject_depth(o["depth"][i], o["intrinsics"][i], o["camera_to_world"][i])
        table = binary_erosion(o["segmentation"][i] == o["table_id"], iterations=1) & valid
        z = points[table][:, 2]
        assert table.sum() > 500
        assert np.percentile(np.abs(z), 99) < 1.5e-3, f"{name}: table z 99th pct {np.percentile(np.abs(z), 99) * 1e3:.2f} mm"


def test_a_subset_of_cameras_renders_only_those_and_the_same_pixels(probe_observation):
    """The executor renders only the policy's cameras (RigTask.render_cameras)."""
    import gymnasium as gym
    import numpy as np
    import pytest

    import tasks.probe  # noqa: F401
    from harness.observation import rig_observation

    env = gym.make("ProbeBox-v0", obs_mode="rgb+depth+segmentation", resolution=128)
    env.reset(seed=0)
    u = env.unwrapped
    u.render_cameras = ("wrist", "left_shoulder")
    obs = u.get_obs()
    assert sorted(obs["sensor_data"]) == ["left_shoulder", "wrist"]
    sub = rig_observation(obs, u.render_cameras)
    for i, name in enumerate(u.render_cameras):
        j = probe_observation["cameras"].index(name)
        assert np.array_equal(sub["images"][i], probe_observation["images"][j]), name
        assert np.allclose(sub["depth"][i], probe_observation["depth"][j]), name
    u.render_cameras = ("no_such_camera",)
    with pytest.raises(KeyError, match="no_such_camera"):
        u.get_obs()
    u.render_cameras = None
    assert len(u.get_obs()["sensor_data"]) == len(probe_observation["cameras"])
    env.close()
