"""The message schemas of an episode file (ARCHITECTURE.md, "Demos"): JSON-encoded MCAP
messages, Foxglove's well-known schemas where one fits (images, camera calibration,
poses) so an episode opens in Foxglove as it is, and our own for the rest. One source of
truth for topic names and schemas: the recorder, the Python reader and the Rust reader
(policy/src/dataset.rs) all follow this file."""

from __future__ import annotations

import base64
import json

import numpy as np

FORMAT_VERSION = 1

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_NUMBERS = {"type": "array", "items": {"type": "number"}}

SCHEMAS = {
    # Foxglove's well-known schemas (the fields we write)
    "foxglove.RawImage": {
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
                       "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
                       "data": _BYTES},
    },
    "foxglove.CameraCalibration": {
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
                       "height": {"type": "integer"}, "distortion_model": {"type": "string"}, "D": _NUMBERS,
                       "K": _NUMBERS, "R": _NUMBERS, "P": _NUMBERS},
    },
    "foxglove.PoseInFrame": {
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}},
    },
    # ours
    "chained_bench.EpisodeKey": {
        "type": "object",
        "properties": {"format_version": {"type": "integer"}, "task": {"type": "string"}, "variation": {"type": "integer"},
                       "seed": {"type": "integer"}, "instruction": {"type": "string"}, "control_freq": {"type": "number"},
                       "cameras": {"type": "array", "items": {"type": "string"}}, "resolution": {"type": "integer"}},
    },
    "chained_bench.RobotState": {
        "type": "object",
        "properties": {"step": {"type": "integer"}, "tcp_pose": _NUMBERS, "gripper": {"type": "number"},
                       "gripper_target": {"type": "number"}, "qpos": _NUMBERS, "qvel": _NUMBERS, "action": _NUMBERS},
        "description": "tcp_pose is [x, y, z, qw, qx, qy, qz] in the world; action is the commanded [pose, gripper]",
    },
    "chained_bench.Keyframes": {
        "type": "object",
        "properties": {"indices": {"type": "array", "items": {"type": "integer"}},
                       "reasons": {"type": "array", "items": {"type": "string"}}},
    },
    "chained_bench.Instruction": {
        "type": "object",
        "properties": {"text": {"type": "string"}, "encoder": {"type": "string"}, "tokens": {"type": "integer"},
                       "features": {"type": "integer"}, "token_features": _BYTES, "mask": {"type": "array", "items": {"type": "boolean"}}},
        "description": "token_features: little-endian float32, shape (tokens, features)",
    },
    "chained_bench.EpisodeEnd": {
        "type": "object",
        "properties": {"control_steps": {"type": "integer"}, "success": {"type": "boolean"}, "expert_seconds": {"type": "number"}},
        "description": "written last: a file without it is incomplete",
    },
}

TOPIC_EPISODE = "/episode"
TOPIC_ROBOT_STATE = "/robot_state"
TOPIC_TCP = "/tcp"
TOPIC_KEYFRAMES = "/keyframes"
TOPIC_INSTRUCTION = "/instruction"
TOPIC_END = "/episode_end"


def topic_image(camera: str) -> str:
    return f"/camera/{camera}/image"


def topic_depth(camera: str) -> str:
    return f"/camera/{camera}/depth"


def topic_calibration(camera: str) -> str:
    return f"/camera/{camera}/calibration"


def topic_camera_pose(camera: str) -> str:
    return f"/camera/{camera}/pose"


def stamp(step: int, control_freq: float) -> dict:
    ns = step_ns(step, control_freq)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def step_ns(step: int, control_freq: float) -> int:
    return int(round(step * 1e9 / control_freq))


def encode(message: dict) -> bytes:
    return json.dumps(message, separators=(",", ":")).encode()


def b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode()


def unb64(text: str, dtype, shape) -> np.ndarray:
    raw = base64.b64decode(text)
    arr = np.frombuffer(raw, dtype=dtype)
    if arr.size != int(np.prod(shape)):
        raise ValueError(f"expected {int(np.prod(shape))} values of {np.dtype(dtype).name}, got {arr.size}")
    return arr.reshape(shape)


def pose_in_frame(pose_wxyz, frame_id: str, step: int, control_freq: float) -> dict:
    p = [float(v) for v in pose_wxyz]
    return {"timestamp": stamp(step, control_freq), "frame_id": frame_id,
            "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]},
                     "orientation": {"w": p[3], "x": p[4], "y": p[5], "z": p[6]}}}
