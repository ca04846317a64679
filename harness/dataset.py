"""Reading episode files back (Python side; the Rust reader in policy/src/dataset.rs reads
the same files into the same samples). Every record is validated: a truncated or
malformed file raises EpisodeError naming the file and what was wrong."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from harness import mcap_schemas as S
from harness.segments import SEGMENT_LENGTH, resample_segment


class EpisodeError(ValueError):
    pass


def read_episode(path: str | Path) -> dict:
    from mcap.reader import make_reader

    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise EpisodeError(f"{path}: cannot open ({e.strerror})") from e
    with f:
        try:
            reader = make_reader(f, validate_crcs=True)
            messages = [(ch.topic, msg.log_time, msg.data) for _, ch, msg in reader.iter_messages(log_time_order=True)]
        except Exception as e:  # noqa: BLE001 - the mcap library raises many kinds
            raise EpisodeError(f"{path}: not a complete MCAP episode file ({type(e).__name__}: {e}); re-record it") from e
    ep = {"path": str(path), "robot_state": [], "frames": {}, "macro_steps": [], "views": [], "view_frames": {}}
    for topic, log_ns, data in messages:
        try:
            msg = json.loads(data)
        except ValueError as e:
            raise EpisodeError(f"{path}: message on {topic} at {log_ns} ns is not JSON") from e
        if topic == S.TOPIC_EPISODE:
            ep["key"] = msg
        elif topic == S.TOPIC_INSTRUCTION:
            ep["instruction"] = msg
        elif topic == S.TOPIC_KEYFRAMES:
            ep["keyframes"] = msg
        elif topic == S.TOPIC_ROBOT_STATE:
            ep["robot_state"].append(msg)
        elif topic == S.TOPIC_END:
            ep["end"] = msg
        elif topic == S.TOPIC_MACRO_STEP:
            ep["macro_steps"].append(msg)
        elif topic == S.TOPIC_VIEW_STATE:
            ep["views"].append(msg)
        elif topic.startswith(S.CAMERA_PREFIX + "/") or topic.startswith(S.VIEW_PREFIX + "/"):
            prefix, cam, kind = topic.rsplit("/", 2)
            frames = ep["frames"] if prefix == S.CAMERA_PREFIX else ep["view_frames"]
            frames.setdefault(log_ns, {}).setdefault(cam, {})[kind] = msg
    for required in ("key", "instruction", "keyframes", "end"):
        if required not in ep:
            raise EpisodeError(f"{path}: no {required} record; the file is incomplete, re-record it")
    steps = [m["step"] for m in ep["robot_state"]]
    if steps != list(range(len(steps))) or not steps:
        raise EpisodeError(f"{path}: robot_state steps are not 0..T-1 in order")
    return ep


def camera_arrays(path, ep, step: int, view: int | None = None) -> dict:
    """The cameras' arrays of the observation at `step`, or of its keyframe view `view`."""
    freq = ep["key"]["control_freq"]
    frame = ep["frames"].get(S.step_ns(step, freq)) if view is None else ep["view_frames"].get(S.view_ns(step, view, freq))
    cams = ep["key"]["cameras"]
    if frame is None or any(c not in frame for c in cams):
        raise EpisodeError(f"{path}: no camera frame at step {step}" + ("" if view is None else f", view {view}"))
    images, depth, ks, c2w = [], [], [], []
    from scipy.spatial.transform import Rotation

    for cam in cams:
        m = frame[cam]
        h, w = m["image"]["height"], m["image"]["width"]
        try:
            images.append(S.unb64(m["image"]["data"], np.uint8, (h, w, 3)))
            depth.append(S.unb64(m["depth"]["data"], "<f4", (h, w)).astype(np.float32))
        except ValueError as e:
            raise EpisodeError(f"{path}: camera {cam} at step {step}: {e}") from e
        ks.append(np.asarray(m["calibration"]["K"], dtype=np.float64).reshape(3, 3))
        p = m["pose"]["pose"]
        t = np.eye(4)
        o = p["orientation"]
        t[:3, :3] = Rotation.from_quat([o["x"], o["y"], o["z"], o["w"]]).as_matrix()
        t[:3, 3] = [p["position"]["x"], p["position"]["y"], p["position"]["z"]]
        c2w.append(t)
    return {"images": np.stack(images), "depth": np.stack(depth), "intrinsics": np.stack(ks), "camera_to_world": np.stack(c2w)}


def episode_samples(path: str | Path, segment_length: int = SEGMENT_LENGTH) -> list[dict]:
    """Training samples of one episode: for frame 0 and each keyframe k_i with a successor
    k_{i+1}: the observation at k_i, proprio at k_i, the target keypose at k_{i+1} and the
    dense segment k_i..k_{i+1} resampled to `segment_length` rows of [xyz, wxyz, gripper]
    (`view` None); then one sample per keyframe view of k_i (`view` its index): that view's
    observation and proprio, the same keypose, and the recorded segment, which a view's
    sample does not train (`keypose_only`)."""
    ep = read_episode(path)
    tcp = np.asarray([m["tcp_pose"] for m in ep["robot_state"]], dtype=np.float64)
    grip = np.asarray([m["gripper_target"] for m in ep["robot_state"]], dtype=np.float64)
    bounds = [0] + list(ep["keyframes"]["indices"])
    feats = S.unb64(ep["instruction"]["token_features"], "<f4", (ep["instruction"]["tokens"], ep["instruction"]["features"]))
    samples = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        common = {"episode": Path(path).name, "start": a, "end": b,
                  "keypose": np.concatenate([tcp[b], [grip[b]]]),
                  "segment": resample_segment(tcp[a : b + 1], grip[a : b + 1], segment_length),
                  "instruction_tokens": feats.astype(np.float32),
                  "instruction_mask": np.asarray(ep["instruction"]["mask"], dtype=bool)}
        samples.append({**common, **camera_arrays(path, ep, a), "proprio": np.concatenate([tcp[a], [grip[a]]]),
                        "view": None, "keypose_only": False})
        for v in sorted((v for v in ep["views"] if v["step"] == a), key=lambda v: v["view"]):
            samples.append({**common, **camera_arrays(path, ep, a, v["view"]), "view": v["view"], "keypose_only": True,
                            "proprio": np.concatenate([np.asarray(v["tcp_pose"], dtype=np.float64), [v["gripper_target"]]])})
    return samples


def folder_samples(folder: str | Path, segment_length: int = SEGMENT_LENGTH) -> list[dict]:
    files = sorted(Path(folder).glob("*.mcap"))
    if not files:
        raise EpisodeError(f"{folder}: no .mcap episode files")
    out = []
    for f in files:
        out += episode_samples(f, segment_length)
    return out
