"""Keyframes on synthetic trajectories, and segment resampling invariants."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from harness.keyframes import STOP_VELOCITY, extract_keyframes
from harness.segments import continuous_quaternions, resample_segment, segments_between


def moving(n, speed=0.5, joints=7):
    return np.full((n, joints), speed)


def still(n, joints=7):
    return np.zeros((n, joints))


def test_a_stop_gives_one_keyframe():
    qvel = np.concatenate([moving(20), still(8), moving(20)])
    kf = extract_keyframes(qvel, np.ones(len(qvel)))
    assert [(k.index, k.reason) for k in kf] == [(20, "stop"), (47, "last")]


def test_gripper_toggle_is_a_keyframe_even_while_moving():
    qvel = moving(30)
    g = np.ones(30)
    g[12:] = 0.0
    kf = extract_keyframes(qvel, g)
    assert [(k.index, k.reason) for k in kf] == [(12, "gripper"), (29, "last")]


def test_stop_while_gripper_changes_is_not_a_second_keyframe():
    # the arm holds still while the gripper closes: the toggle marks the hold, no stop follows
    qvel = np.concatenate([moving(10), still(12), moving(10)])
    g = np.ones(32)
    g[10:] = 0.0
    kf = extract_keyframes(qvel, g)
    assert [(k.index, k.reason) for k in kf] == [(10, "gripper"), (31, "last")]


def test_holding_still_at_the_start_is_not_a_keyframe():
    qvel = np.concatenate([still(6), moving(10), still(6), moving(5)])
    kf = extract_keyframes(qvel, np.ones(27))
    assert [(k.index, k.reason) for k in kf] == [(16, "stop"), (26, "last")]


def test_stop_at_the_very_end_is_the_last_keyframe_only():
    qvel = np.concatenate([moving(20), still(6)])
    kf = extract_keyframes(qvel, np.ones(26))
    assert [k.index for k in kf if k.reason == "stop"] in ([20], [])
    assert kf[-1].index == 25 and kf[-1].reason == "last"
    assert all(b.index - a.index > 1 for a, b in zip(kf[:-1], kf[1:]))


def test_jitter_below_the_threshold_is_still_and_above_it_is_moving():
    rng = np.random.default_rng(0)
    jitter = rng.uniform(-0.5, 0.5, size=(60, 7)) * STOP_VELOCITY * 1.9  # up to 0.095 rad/s: still
    kf = extract_keyframes(np.abs(jitter) + 0.2 * (np.arange(60)[:, None] < 10), np.ones(60))
    # one long still stretch: stops fire at most once per STOP_BUFFER + 1 frames, not per frame
    stops = [k.index for k in kf if k.reason == "stop"]
    assert all(b - a >= 5 for a, b in zip(stops[:-1], stops[1:]))
    noisy_motion = 0.3 + rng.uniform(-0.1, 0.1, size=(60, 7))  # never below 0.2 rad/s
    kf = extract_keyframes(noisy_motion, np.ones(60))
    assert [k.reason for k in kf] == ["last"]


def test_keyframes_reject_bad_input():
    with pytest.raises(ValueError, match="frames"):
        extract_keyframes(moving(10), np.ones(9))
    with pytest.raises(ValueError, match="NaN"):
        extract_keyframes(np.full((5, 7), np.nan), np.ones(5))


def trajectory(n=37, seed=0):
    rng = np.random.default_rng(seed)
    xyz = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    rot = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0))
    q = rot.as_quat()[:, [3, 0, 1, 2]]
    q[::3] *= -1  # sign flips in the raw data, as simulators produce
    g = np.clip(np.linspace(1.2, -0.2, n), 0, 1)
    return np.concatenate([xyz, q], axis=1), g


def test_segment_invariants():
    poses, g = trajectory()
    seg = resample_segment(poses, g, 50)
    assert seg.shape == (50, 8) and np.all(np.isfinite(seg))
    np.testing.assert_allclose(seg[0, :3], poses[0, :3], atol=0)
    np.testing.assert_allclose(seg[-1, :3], poses[-1, :3], atol=0)
    # endpoint rotations exact up to sign
    assert abs(np.dot(seg[0, 3:7], poses[0, 3:]) / np.linalg.norm(poses[0, 3:])) == pytest.approx(1.0, abs=1e-12)
    assert abs(np.dot(seg[-1, 3:7], poses[-1, 3:]) / np.linalg.norm(poses[-1, 3:])) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(np.linalg.norm(seg[:, 3:7], axis=1), 1.0, atol=1e-12)
    assert np.all(np.sum(seg[1:, 3:7] * seg[:-1, 3:7], axis=1) > 0)  # no sign flips
    assert seg[0, 3] >= 0
    assert seg[0, 7] == g[0] and seg[-1, 7] == g[-1] and np.all(np.diff(seg[:, 7]) <= 1e-12)


def test_segment_is_uniform_in_time_and_the_spline_passes_through_the_frames():
    t = np.arange(11, dtype=float)
    xyz = np.stack([t**3 / 100, 2 * t, np.sin(t)], axis=1)
    q = np.tile([1.0, 0, 0, 0], (11, 1))
    seg = resample_segment(np.concatenate([xyz, q], 1), np.ones(11), 21)  # every other row is a frame
    ts = np.linspace(0, 10, 21)
    np.testing.assert_allclose(seg[:, 1], 2 * ts, atol=1e-9)  # linear motion: equal steps
    np.testing.assert_allclose(seg[::2, :3], xyz, atol=1e-12)
    two = resample_segment(np.concatenate([xyz[:2], q[:2]], 1), np.ones(2), 5)  # two frames: a line
    np.testing.assert_allclose(two[:, 1], np.linspace(0, 2, 5), atol=1e-12)


def test_segments_between_keyframes_chain():
    poses, g = trajectory(40)
    segs = segments_between([10, 25, 39], poses, g, 50)
    assert [(a, b) for a, b, _ in segs] == [(0, 10), (10, 25), (25, 39)]
    for (_, _, s1), (_, _, s2) in zip(segs[:-1], segs[1:]):
        np.testing.assert_allclose(s1[-1, :3], s2[0, :3])


def test_continuous_quaternions_rejects_zero():
    with pytest.raises(ValueError, match="zero-norm"):
        continuous_quaternions(np.zeros((3, 4)))
