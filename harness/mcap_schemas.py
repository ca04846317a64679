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
    "chained_bench.KeyframeView": {
        "type": "object",
        "properties": {"step": {"type": "integer"}, "view": {"type": "integer"}, "tcp_pose": _NUMBERS, "qpos": _NUMBERS,
                       "gripper_target": {"type": "number"}},
        "description": "a perturbed arm state rendered at keyframe `step` (harness demos record --keyframe-views); "
                       "its images are on /keyframe_view/<camera>/..., logged at the keyframe's time + view + 1 ns",
    },
    "chained_bench.Instruction": {
        "type": "object",
        "properties": {"text": {"type": "string"}, "encoder": {"type": "string"}, "tokens": {"type": "integer"},
                       "features": {"type": "integer"}, "token_features": _BYTES, "mask": {"type": "array", "items": {"type": "boolean"}}},
        "description": "token_features: little-endian float32, shape (tokens, features)",
    },
    # rollouts of a policy (harness eval --record)
    "chained_bench.MacroStep": {
        "type": "object",
        "properties": {"macro_step": {"type": "integer"}, "control_step": {"type": "integer"}, "keypose": _NUMBERS,
                       "segment": {"type": ["array", "null"], "items": _NUMBERS}, "path": {"type": "array", "items": _NUMBERS},
                       "ghosts": {"type": ["array", "null"], "items": {"type": "object", "properties": {
                           "positions": {"type": "array", "items": _NUMBERS}, "probabilities": _NUMBERS}}}},
        "description": "what the policy returned at a macro step: keypose [xyz, wxyz, gripper], segment (S x 8) or null, "
                       "the control-rate path the executor followed (xyz), and per ghost stage its best points, best first",
    },
    "foxglove.SceneUpdate": {
        "type": "object",
        "properties": {"deletions": {"type": "array"}, "entities": {"type": "array", "items": {"type": "object"}}},
        "description": "Foxglove's 3D markers (entities with spheres, arrows and line strips)",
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
TOPIC_VIEW_STATE = "/keyframe_view/state"
TOPIC_MACRO_STEP = "/policy/macro_step"
TOPIC_MARKERS = "/policy/markers"
# the schema of each topic an episode writer registers when its first message comes
TOPIC_SCHEMAS = {TOPIC_END: "chained_bench.EpisodeEnd", TOPIC_VIEW_STATE: "chained_bench.KeyframeView", TOPIC_MACRO_STEP: "chained_bench.MacroStep",
                 TOPIC_MARKERS: "foxglove.SceneUpdate"}


CAMERA_PREFIX = "/camera"  # the recorded observation's cameras: /camera/<camera>/<kind>
VIEW_PREFIX = "/keyframe_view"  # a keyframe view's cameras: /keyframe_view/<camera>/<kind>


def topic_image(camera: str, prefix: str = CAMERA_PREFIX) -> str:
    return f"{prefix}/{camera}/image"


def topic_depth(camera: str, prefix: str = CAMERA_PREFIX) -> str:
    return f"{prefix}/{camera}/depth"


def topic_calibration(camera: str, prefix: str = CAMERA_PREFIX) -> str:
    return f"{prefix}/{camera}/calibration"


def topic_camera_pose(camera: str, prefix: str = CAMERA_PREFIX) -> str:
    return f"{prefix}/{camera}/pose"


def view_ns(step: int, view: int, control_freq: float) -> int:
    """The log time of keyframe view `view` (0-based) of the keyframe at `step`: just after
    the keyframe's own observation (views are far fewer than the nanoseconds of a step)."""
    return step_ns(step, control_freq) + view + 1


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


def _point(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _color(r, g, b, a=1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_GHOST_COLOURS = [(1.0, 0.9, 0.1), (1.0, 0.5, 0.0), (0.9, 0.1, 0.9)]  # stages 1-3


def scene_update(macro: dict, step: int, control_freq: float) -> dict:
    """A macro step's prediction (a chained_bench.MacroStep message) as Foxglove markers in
    the world frame: the keypose (sphere, green = gripper open, red = closed, and an arrow
    along the gripper's approach axis), the segment (blue line), the executed path (grey
    line) and each ghost stage's best points (yellow, orange, magenta; opacity = probability).
    Entities keep their ids from step to step, so each update replaces the last."""
    from scipy.spatial.transform import Rotation

    ts = stamp(step, control_freq)
    k = macro["keypose"]
    open_ = k[7] > 0.5
    # an arrow points along its pose's x axis; the TCP approaches along its z axis
    approach = Rotation.from_quat([k[4], k[5], k[6], k[3]]) * Rotation.from_euler("y", -90, degrees=True)
    qx, qy, qz, qw = approach.as_quat()

    def entity(name, **prims):
        return {"timestamp": ts, "frame_id": "world", "id": name, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                "metadata": [{"key": "macro_step", "value": str(macro["macro_step"])}], **prims}

    entities = [entity("keypose",
                       spheres=[{"pose": {"position": _point(k), "orientation": _IDENTITY}, "size": _point([0.02] * 3),
                                 "color": _color(0.1, 0.9, 0.2) if open_ else _color(0.9, 0.1, 0.1)}],
                       arrows=[{"pose": {"position": _point(k), "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}},
                                "shaft_length": 0.06, "shaft_diameter": 0.006, "head_length": 0.02, "head_diameter": 0.014,
                                "color": _color(0.1, 0.9, 0.2) if open_ else _color(0.9, 0.1, 0.1)}],
                       texts=[{"pose": {"position": _point([k[0], k[1], k[2] + 0.04]), "orientation": _IDENTITY},
                               "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _color(1, 1, 1),
                               "text": f"macro {macro['macro_step']}"}])]
    lines = lambda pts, c: [{"type": 0, "pose": {"position": _point([0, 0, 0]), "orientation": _IDENTITY},  # noqa: E731
                             "thickness": 2.0, "scale_invariant": True, "points": [_point(p) for p in pts],
                             "color": c, "colors": [], "indices": []}]
    entities.append(entity("segment", lines=lines(macro["segment"], _color(0.2, 0.4, 1.0)) if macro.get("segment") else []))
    entities.append(entity("path", lines=lines(macro["path"], _color(0.7, 0.7, 0.7)) if len(macro.get("path") or []) > 1 else []))
    for i, stage in enumerate(macro.get("ghosts") or []):
        r, g, b = _GHOST_COLOURS[i % 3]
        entities.append(entity(f"ghosts_stage_{i + 1}", spheres=[
            {"pose": {"position": _point(p), "orientation": _IDENTITY}, "size": _point([0.012 - 0.003 * i] * 3),
             "color": _color(r, g, b, max(0.15, float(pr)))} for p, pr in zip(stage["positions"], stage["probabilities"])]))
    return {"deletions": [], "entities": entities}
