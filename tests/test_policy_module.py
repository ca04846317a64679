"""The pyo3 boundary: numpy in and out, and bad input raised as Python exceptions that
name the argument."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import chained_policy as cp


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    xyzw = Rotation.random(n, random_state=seed).as_quat()
    wxyz = xyzw[:, [3, 0, 1, 2]]
    return np.concatenate([rng.normal(size=(n, 3)), wxyz], axis=1)


def test_compose_matches_matrix_product():
    a, b = random_poses(5, 1), random_poses(5, 2)
    ab = cp.pose_compose(a, b)
    for i in range(5):
        m = cp.pose_to_matrix(a[i]) @ cp.pose_to_matrix(b[i])
        np.testing.assert_allclose(cp.pose_to_matrix(ab[i]), m, atol=1e-12)


def test_quaternions_are_wxyz_and_canonical():
    # scipy is xyzw; 90 degrees about z in wxyz is (c, 0, 0, s)
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()[[3, 0, 1, 2]]
    m = cp.pose_to_matrix(np.concatenate([[0, 0, 0], q]))
    np.testing.assert_allclose(m[:3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-12)
    p = random_poses(100, 3)
    p[:, 3:] *= -1  # the same rotations with the other sign
    c = cp.pose_canonical(p)
    assert (c[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(c[:, 3:] * p[:, 3:], axis=1)), 1.0, atol=1e-12)


def test_inverse_and_matrix_round_trip():
    p = random_poses(8, 4)
    ident = cp.pose_compose(p, cp.pose_inverse(p))
    np.testing.assert_allclose(ident, np.tile([0, 0, 0, 1, 0, 0, 0], (8, 1)), atol=1e-12)
    back = cp.pose_from_matrix(cp.pose_to_matrix(p[0]))
    np.testing.assert_allclose(back, cp.pose_canonical(p[0]), atol=1e-12)


@pytest.mark.parametrize(
    "call, exc, words",
    [
        (lambda: cp.pose_inverse(np.zeros(6)), ValueError, ["pose", "(7,)"]),
        (lambda: cp.pose_inverse(np.zeros(7)), ValueError, ["pose", "quaternion"]),
        (lambda: cp.pose_inverse(np.array([0, np.nan, 0, 1, 0, 0, 0.0])), ValueError, ["pose", "NaN"]),
        (lambda: cp.pose_inverse(np.zeros(7, dtype=np.int64)), TypeError, ["pose", "int64"]),
        (lambda: cp.pose_inverse([0, 0, 0, 1, 0, 0, 0]), TypeError, ["pose", "list"]),
        (lambda: cp.pose_compose(random_poses(2), random_poses(3)), ValueError, ["batch"]),
        (lambda: cp.pose_from_matrix(np.eye(4) * 2), ValueError, ["matrix", "rotation"]),
        (lambda: cp.unproject_depth(np.zeros((4, 4), np.uint16), np.eye(3), np.eye(4)), TypeError, ["depth", "uint16", "metres"]),
        (lambda: cp.unproject_depth(np.full((4, 4), np.nan, np.float32), np.eye(3), np.eye(4)), ValueError, ["depth", "NaN"]),
        (lambda: cp.unproject_depth(np.ones((4, 4), np.float32), np.eye(4), np.eye(4)), ValueError, ["intrinsics", "(3, 3)"]),
        (lambda: cp.unproject_depth(np.ones((2, 4, 4), np.float32), np.stack([np.eye(3)] * 2), np.stack([np.eye(4)] * 3)), ValueError, ["camera_to_world", "ncam"]),
        (lambda: cp.unproject_depth(np.ones((4,), np.float32), np.eye(3), np.eye(4)), ValueError, ["depth", "(H, W)"]),
        (lambda: cp.unproject_depth(np.ones((4, 4), np.float32), np.eye(3) * np.nan, np.eye(4)), ValueError, ["intrinsics", "non-finite"]),
    ],
)
def test_bad_input_names_the_argument(call, exc, words):
    with pytest.raises(exc) as info:
        call()
    for w in words:
        assert w in str(info.value), f"{w!r} not in {info.value}"


def test_unproject_synthetic_camera():
    k = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    depth = np.full((24, 32), 2.0, np.float32)
    depth[0, 0] = 0.0
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    points, valid = cp.unproject_depth(depth, k, pose)
    assert points.shape == (24, 32, 3) and valid.shape == (24, 32)
    assert not valid[0, 0] and valid.sum() == 24 * 32 - 1
    # the pixel whose centre is the principal point looks straight down the z axis
    np.testing.assert_allclose(points[12, 16] - [1, 2, 3], [0.5 / 50 * 2, 0.5 / 50 * 2, 2.0], atol=1e-6)


def test_forward_check_is_seeded():
    a, b = cp.forward_check(3), cp.forward_check(3)
    assert a["checksum"] == b["checksum"] and a["shape"] == [2, 16, 24]


def test_the_crate_and_the_harness_name_the_same_methods_and_presets():
    from harness.methods import LEARNED_METHODS, PRESETS

    assert tuple(cp.METHODS) == LEARNED_METHODS and tuple(cp.PRESETS) == PRESETS


def test_the_harness_defaults_are_the_crate_presets(tmp_path):
    """The Python side keeps its own copies of two preset facts (importing the crate costs
    seconds, too much for building an env): the rig's default image size (the cpu preset's)
    and the segment length S of demos and expert segments. They must be the crate's; a sweep
    records its demos at its preset's image size."""
    from harness import sweep_plan
    from harness.segments import SEGMENT_LENGTH
    from tasks import rig

    for preset in cp.PRESETS:
        cfg = cp.default_config(preset, "chained_diffuser")
        assert cfg["diffuser"]["segment_length"] == SEGMENT_LENGTH
        spec = tmp_path / f"{preset}.toml"
        spec.write_text(f'name = "p"\npreset = "{preset}"\ntasks = ["close_door"]\nmethods = ["act3d_planner"]\ntrain_seeds = [0]\n'
                        f'episodes = 1\ncameras = ["default"]\ndemos = 1\nout = "{tmp_path / preset}"\n')
        demos = [j for j in sweep_plan.plan(sweep_plan.Spec.load(spec)) if j.kind == "demos"]
        assert [j.args["resolution"] for j in demos] == [cfg["image_size"]], preset
    assert cp.default_config("cpu", "act3d_planner")["image_size"] == rig.DEFAULT_RESOLUTION
