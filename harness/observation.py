"""Observations in the policy's convention (ARCHITECTURE.md, "The Rust/Python boundary"):
images (ncam, H, W, 3) uint8, depth (ncam, H, W) float32 metres (0 = no return),
segmentation (ncam, H, W) int32, intrinsics (ncam, 3, 3), camera_to_world (ncam, 4, 4) in
the OpenCV camera frame (x right, y down, z forward), all float64 for the matrices.
"""

from __future__ import annotations

import numpy as np


def _np(x):
    if hasattr(x, "cpu"):
        x = x.cpu().numpy()
    return np.asarray(x)


def camera_to_world_cv(extrinsic_cv: np.ndarray) -> np.ndarray:
    """Invert ManiSkill's world-to-camera extrinsic (3x4 or 4x4, OpenCV frame)."""
    e = np.asarray(extrinsic_cv, dtype=np.float64)
    if e.shape not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsic_cv: expected shape (3, 4) or (4, 4), got {e.shape}")
    r, t = e[:3, :3], e[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def rig_observation(obs: dict, cameras) -> dict:
    """Convert a ManiSkill `sensor_data`/`sensor_param` observation (batch of one env)
    into the policy's arrays, cameras in the given order."""
    sensor_data, sensor_param = obs["sensor_data"], obs["sensor_param"]
    missing = [c for c in cameras if c not in sensor_data]
    if missing:
        raise KeyError(f"cameras {missing} not in the observation; it has {sorted(sensor_data)}")
    rgb, depth, seg, k, c2w = [], [], [], [], []
    for name in cameras:
        data, param = sensor_data[name], sensor_param[name]
        rgb.append(_np(data["rgb"])[0, ..., :3].astype(np.uint8))
        # ManiSkill's depth texture is int16 millimetres
        depth.append(_np(data["depth"])[0, ..., 0].astype(np.float32) / 1000.0)
        if "segmentation" in data:
            seg.append(_np(data["segmentation"])[0, ..., 0].astype(np.int32))
        k.append(_np(param["intrinsic_cv"])[0].astype(np.float64))
        c2w.append(camera_to_world_cv(_np(param["extrinsic_cv"])[0]))
    out = {
        "cameras": tuple(cameras),
        "images": np.stack(rgb),
        "depth": np.stack(depth),
        "intrinsics": np.stack(k),
        "camera_to_world": np.stack(c2w),
    }
    if len(seg) == len(cameras):
        out["segmentation"] = np.stack(seg)
    return out
