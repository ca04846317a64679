"""`harness demos record | inspect`: scripted-expert demonstrations as MCAP episode files.

One file per successful episode, named by its key. The expert runs with physics only; the
simulator state is kept at every control step, and after the episode the cameras are
rendered at the keyframes (every step with `all_frames`) by restoring those states, so
recording costs a handful of renders per episode instead of one per step.

A file is written under a `.partial` name and renamed when complete, so a killed recorder
never leaves a file that looks complete; a rerun skips complete episodes and redoes the
rest.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from harness import mcap_schemas as S
from harness.keyframes import extract_keyframes
from tasks import registry, rig

PARTIAL_SUFFIX = ".partial"
DETOUR_STREAM = 7  # random stream of the detour side (apart from the task's own draws)


def episode_name(task: str, variation: int, seed: int) -> str:
    return f"{task}_v{variation}_s{seed}.mcap"


@dataclasses.dataclass
class RecordOutcome:
    seed: int
    variation: int
    status: str  # "recorded" | "skipped" | "failed"
    path: str | None = None
    failure_reason: str | None = None
    detail: str = ""
    seconds: float = 0.0


def is_complete(path: Path) -> bool:
    """A file is complete when it parses and carries its end-of-episode message."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                return False
            return any(c.topic == S.TOPIC_END for c in summary.channels.values())
    except Exception:  # noqa: BLE001 - any parse failure means "not complete"
        return False


class EpisodeWriter:
    """Registers the schemas and channels of one episode and writes its messages."""

    def __init__(self, f, cameras):
        from mcap.writer import CompressionType, Writer

        self.w = Writer(f, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="chained-diffuser-bench")
        self.schema_ids = {name: self.w.register_schema(name, "jsonschema", json.dumps(s).encode()) for name, s in S.SCHEMAS.items()}
        self.channels = {}
        for topic, schema in [(S.TOPIC_EPISODE, "chained_bench.EpisodeKey"), (S.TOPIC_ROBOT_STATE, "chained_bench.RobotState"),
                              (S.TOPIC_TCP, "foxglove.PoseInFrame"), (S.TOPIC_KEYFRAMES, "chained_bench.Keyframes"),
                              (S.TOPIC_INSTRUCTION, "chained_bench.Instruction")]:
            self._channel(topic, schema)
        for cam in cameras:
            self._channel(S.topic_image(cam), "foxglove.RawImage")
            self._channel(S.topic_depth(cam), "foxglove.RawImage")
            self._channel(S.topic_calibration(cam), "foxglove.CameraCalibration")
            self._channel(S.topic_camera_pose(cam), "foxglove.PoseInFrame")

    def _channel(self, topic, schema):
        self.channels[topic] = self.w.register_channel(topic, "json", self.schema_ids[schema])

    def add(self, topic: str, message: dict, log_ns: int):
        if topic not in self.channels:
            self._channel(topic, S.TOPIC_SCHEMAS[topic])
        self.w.add_message(self.channels[topic], log_time=log_ns, data=S.encode(message), publish_time=log_ns)

    def finish(self):
        self.w.finish()


def _camera_messages(obs_arrays: dict, step: int, freq: float) -> list[tuple[str, dict]]:
    out = []
    st = S.stamp(step, freq)
    for i, cam in enumerate(obs_arrays["cameras"]):
        img = obs_arrays["images"][i]
        depth = obs_arrays["depth"][i].astype("<f4")
        h, w = depth.shape
        k = obs_arrays["intrinsics"][i]
        out.append((S.topic_image(cam), {"timestamp": st, "frame_id": cam, "width": w, "height": h, "encoding": "rgb8",
                                         "step": 3 * w, "data": S.b64(img.astype(np.uint8))}))
        out.append((S.topic_depth(cam), {"timestamp": st, "frame_id": cam, "width": w, "height": h, "encoding": "32FC1",
                                         "step": 4 * w, "data": S.b64(depth)}))
        p = np.zeros((3, 4))
        p[:, :3] = k
        out.append((S.topic_calibration(cam), {"timestamp": st, "frame_id": cam, "width": w, "height": h,
                                               "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": k.reshape(-1).tolist(),
                                               "R": np.eye(3).reshape(-1).tolist(), "P": p.reshape(-1).tolist()}))
        c2w = obs_arrays["camera_to_world"][i]
        from scipy.spatial.transform import Rotation

        x, y, z, qw = Rotation.from_matrix(c2w[:3, :3]).as_quat()
        out.append((S.topic_camera_pose(cam), S.pose_in_frame([*c2w[:3, 3], qw, x, y, z], "world", step, freq)))
    return out


def detour_side(seed: int) -> int:
    """The side (+1 over, -1 under) of a detoured demonstration, a pure function of its seed."""
    return 1 if np.random.default_rng([seed, DETOUR_STREAM]).random() < 0.5 else -1


def record_episode(env, task: str, variation: int, seed: int, out_dir: Path, all_frames: bool, encoder,
                   detour: float = 0.0, detour_sign: int | None = None, perturbation=None) -> RecordOutcome:
    """`perturbation`: a tasks.expert.Perturbation whose draws are seeded here by the episode's seed."""
    from harness.observation import rig_observation
    from tasks.expert import ExpertRunner

    t0 = time.perf_counter()
    u = env.unwrapped
    env.reset(seed=seed, options={"variation": variation})
    u.skip_observation = True
    states = [u.get_state().clone()]
    sign = detour_side(seed) if detour_sign is None else detour_sign
    if perturbation is not None:
        perturbation = dataclasses.replace(perturbation, seed=seed)
    runner = ExpertRunner(env, detour=detour, detour_sign=sign, perturbation=perturbation)
    runner.on_step = lambda r: states.append(u.get_state().clone())
    result = runner.run()
    if not result.success_once:
        return RecordOutcome(seed, variation, "failed", failure_reason=result.failure_reason, detail=result.detail,
                             seconds=time.perf_counter() - t0)
    tr = result.trajectory
    keyframes = extract_keyframes(tr["qvel"][:, :7], tr["gripper_target"])
    freq = float(u.control_freq)
    frames = range(len(states)) if all_frames else sorted({0} | {k.index for k in keyframes})
    final = out_dir / episode_name(task, variation, seed)
    partial = final.with_name(final.name + PARTIAL_SUFFIX)
    feats, mask = encoder.encode(u.instruction)
    with open(partial, "wb") as f:
        w = EpisodeWriter(f, u.camera_names)
        w.add(S.TOPIC_EPISODE, {"format_version": S.FORMAT_VERSION, "task": task, "variation": variation, "seed": seed,
                                "instruction": u.instruction, "control_freq": freq, "cameras": list(u.camera_names),
                                "resolution": u.resolution,
                                "detour": {"distance": detour, "sign": sign, **runner.detours} if detour else None,
                                "perturbation": {**runner.perturbation.settings(), "moves": runner.perturbations}
                                if runner.perturbation else None}, 0)
        w.add(S.TOPIC_INSTRUCTION, {"text": u.instruction, "encoder": encoder.name, "tokens": int(feats.shape[0]),
                                    "features": int(feats.shape[1]), "token_features": S.b64(feats.astype("<f4")),
                                    "mask": [bool(m) for m in mask]}, 0)
        w.add(S.TOPIC_KEYFRAMES, {"indices": [k.index for k in keyframes], "reasons": [k.reason for k in keyframes]}, 0)
        for i in range(len(tr["tcp_pose"])):
            ns = S.step_ns(i, freq)
            w.add(S.TOPIC_ROBOT_STATE, {"step": i, "tcp_pose": tr["tcp_pose"][i].tolist(), "gripper": float(tr["gripper"][i]),
                                        "gripper_target": float(tr["gripper_target"][i]), "qpos": tr["qpos"][i].tolist(),
                                        "qvel": tr["qvel"][i].tolist(), "action": tr["action"][i].tolist()}, ns)
            w.add(S.TOPIC_TCP, S.pose_in_frame(tr["tcp_pose"][i], "world", i, freq), ns)
        u.skip_observation = False
        for i in frames:
            u.set_state(states[i])
            o = rig_observation(u.get_obs(), u.camera_names)
            for topic, msg in _camera_messages(o, i, freq):
                w.add(topic, msg, S.step_ns(i, freq))
        u.skip_observation = True
        w.add(S.TOPIC_END, {"control_steps": result.control_steps, "success": True,
                            "expert_seconds": round(result.seconds, 3)}, S.step_ns(len(tr["tcp_pose"]) - 1, freq))
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, final)
    return RecordOutcome(seed, variation, "recorded", str(final), seconds=time.perf_counter() - t0)


def _record_shard(task, jobs, out_dir, all_frames, resolution, detour=0.0, detour_sign=None, perturbation=None):
    from harness.text import TextEncoder

    env, _ = registry.make_env(task, obs_mode="rgb+depth+segmentation", resolution=resolution)
    encoder = TextEncoder()
    outcomes = []
    try:
        for variation, seed in jobs:
            outcomes.append(record_episode(env, task, variation, seed, Path(out_dir), all_frames, encoder, detour, detour_sign,
                                           perturbation))
            yield outcomes[-1]
    finally:
        env.close()


def _shard_worker(args):
    return [dataclasses.asdict(o) for o in _record_shard(*args)]


def recorded_perturbation(path: Path) -> dict | None:
    """The perturbation settings an episode file was recorded with (None: a plain demo)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[S.TOPIC_EPISODE]):
            from tasks.expert import Perturbation

            pert = json.loads(msg.data).get("perturbation")
            return None if pert is None else {k: pert[k] for k in Perturbation.SETTINGS}
    return None


def record(task: str, episodes: int, out_dir: Path, seed_start: int | None = None, workers: int = 1,
           all_frames: bool = False, resolution: int | None = None, progress: bool = True,
           detour: float = 0.0, detour_sign: int | None = None, perturbation=None) -> list[RecordOutcome]:
    """Record `episodes` successful-or-not expert attempts on consecutive seeds; failed
    attempts are reported, not written. Complete files already present are skipped.
    `detour` > 0 records two-mode demonstrations (ExpertRunner's detour; the side from
    `detour_sign`, or drawn from each seed when None). `perturbation` (tasks.expert.Perturbation,
    its seed ignored: each episode's draws are seeded by the episode's seed) records
    DART-style perturbed demonstrations; None or one with every setting 0: plain demos."""
    if perturbation is not None and not perturbation.active:
        perturbation = None
    wanted = None if perturbation is None else perturbation.settings()
    cls = registry.task_class(task)
    seed_start = registry.TRAIN_SEED_START if seed_start is None else seed_start
    resolution = resolution or rig.RESOLUTIONS["cpu"]
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(f"{task}_*{PARTIAL_SUFFIX}"):
        stale.unlink()  # left by a killed run: never complete, redo it
    outcomes, todo = [], []
    for ep in range(episodes):
        seed, variation = seed_start + ep, ep % len(cls.VARIATIONS)
        path = out_dir / episode_name(task, variation, seed)
        if path.exists() and is_complete(path):
            found = recorded_perturbation(path)
            if found != wanted:
                raise ValueError(f"{path} was recorded with perturbation {found}, not {wanted}: "
                                 "record these settings into another folder")
            outcomes.append(RecordOutcome(seed, variation, "skipped", str(path)))
        else:
            todo.append((variation, seed))
    from tqdm import tqdm

    bar = tqdm(total=episodes, initial=len(outcomes), desc=f"record {task}", unit="ep", disable=not progress, file=sys.stderr)
    if workers <= 1 or len(todo) <= 1:
        for o in _record_shard(task, todo, out_dir, all_frames, resolution, detour, detour_sign, perturbation):
            outcomes.append(o)
            bar.update(1)
    else:
        import multiprocessing as mp

        shards = [todo[i::workers] for i in range(workers)]
        with mp.get_context("spawn").Pool(workers) as pool:
            for shard in pool.imap_unordered(_shard_worker, [(task, s, str(out_dir), all_frames, resolution, detour, detour_sign, perturbation)
                                                              for s in shards if s]):
                for o in shard:
                    outcomes.append(RecordOutcome(**o))
                    bar.update(1)
    bar.close()
    return sorted(outcomes, key=lambda o: o.seed)
