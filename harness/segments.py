"""Trajectory segments between keyframes, resampled to a fixed length (MODEL.md, "Local
trajectory diffuser"): S poses uniform in time from keyframe k_i (index 0) to k_{i+1}
(index S-1); natural cubic spline in time for xyz, slerp for the rotation (kept on one hemisphere and
normalised), linear for the gripper. A row is [x, y, z, qw, qx, qy, qz, gripper]."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

SEGMENT_LENGTH = 50  # S


def continuous_quaternions(q_wxyz: np.ndarray) -> np.ndarray:
    """Normalised quaternions with the first canonical (w >= 0) and each next one on the
    previous one's hemisphere (no sign flips along a trajectory)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    norms = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norms < 1e-9) or not np.all(np.isfinite(q)):
        raise ValueError("quaternions: zero-norm or non-finite quaternion in the trajectory")
    q = q / norms
    out = q.copy()
    if out[0, 0] < 0:
        out[0] = -out[0]
    for i in range(1, len(out)):
        if np.dot(out[i], out[i - 1]) < 0:
            out[i] = -out[i]
    return out


def _linear(t, ts, values):
    return np.stack([np.interp(ts, t, values[:, k]) for k in range(values.shape[1])], axis=1)


def resample_segment(poses: np.ndarray, gripper: np.ndarray, length: int = SEGMENT_LENGTH) -> np.ndarray:
    """poses (T, 7) [xyz, wxyz] and gripper (T,) at consecutive control steps, T >= 2
    -> (length, 8) uniform in time, endpoints exactly the first and last frame."""
    poses = np.asarray(poses, dtype=np.float64)
    gripper = np.asarray(gripper, dtype=np.float64).reshape(-1)
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"poses: expected shape (T, 7), got {poses.shape}")
    if len(poses) < 2 or len(gripper) != len(poses):
        raise ValueError(f"need T >= 2 poses and one gripper value each, got {len(poses)} and {len(gripper)}")
    if length < 2:
        raise ValueError(f"length must be at least 2, got {length}")
    t = np.arange(len(poses), dtype=np.float64)
    ts = np.linspace(0.0, t[-1], length)
    # natural boundary conditions: the Rust reader (policy/src/dataset.rs) solves the same spline
    xyz = CubicSpline(t, poses[:, :3], axis=0, bc_type="natural")(ts) if len(t) > 2 else _linear(t, ts, poses[:, :3])
    q = continuous_quaternions(poses[:, 3:])
    rot = Slerp(t, Rotation.from_quat(q[:, [1, 2, 3, 0]]))(ts)
    q_out = continuous_quaternions(rot.as_quat()[:, [3, 0, 1, 2]])
    g = np.interp(ts, t, gripper)
    out = np.concatenate([xyz, q_out, g[:, None]], axis=1)
    # exact endpoints (the spline and slerp reproduce them up to rounding)
    out[0, :3], out[-1, :3] = poses[0, :3], poses[-1, :3]
    out[0, 3:7] = q[0] if np.dot(q[0], q_out[0]) >= 0 else -q[0]
    out[-1, 3:7] = q[-1] if np.dot(q[-1], q_out[-2]) >= 0 else -q[-1]
    out[0, 7], out[-1, 7] = gripper[0], gripper[-1]
    return out


def segments_between(keyframe_indices, poses: np.ndarray, gripper: np.ndarray, length: int = SEGMENT_LENGTH):
    """[(k_i, k_{i+1}, segment)] for frame 0 and the keyframes, in order."""
    bounds = [0] + [int(k) for k in keyframe_indices]
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        out.append((a, b, resample_segment(poses[a : b + 1], gripper[a : b + 1], length)))
    return out
