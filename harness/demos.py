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
from typing import ClassVar

import numpy as np

from harness import mcap_schemas as S
from harness.keyframes import extract_keyframes
from tasks import registry, rig

PARTIAL_SUFFIX = ".partial"
DETOUR_STREAM = 7  # random stream of the detour side (apart from the task's own draws)
VIEW_STREAM = 13  # random stream of the keyframe views' draws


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
        self.cameras = tuple(cameras)
        self.camera_channels(S.CAMERA_PREFIX)

    def camera_channels(self, prefix: str):
        """Register the image, depth, calibration and pose channels of every camera under `prefix`."""
        for cam in self.cameras:
            self._channel(S.topic_image(cam, prefix), "foxglove.RawImage")
            self._channel(S.topic_depth(cam, prefix), "foxglove.RawImage")
            self._channel(S.topic_calibration(cam, prefix), "foxglove.CameraCalibration")
            self._channel(S.topic_camera_pose(cam, prefix), "foxglove.PoseInFrame")

    def _channel(self, topic, schema):
        self.channels[topic] = self.w.register_channel(topic, "json", self.schema_ids[schema])

    def add(self, topic: str, message: dict, log_ns: int):
        if topic not in self.channels:
            self._channel(topic, S.TOPIC_SCHEMAS[topic])
        self.w.add_message(self.channels[topic], log_time=log_ns, data=S.encode(message), publish_time=log_ns)

    def finish(self):
        self.w.finish()


def _camera_messages(obs_arrays: dict, step: int, freq: float, prefix: str = S.CAMERA_PREFIX) -> list[tuple[str, dict]]:
    out = []
    st = S.stamp(step, freq)
    for i, cam in enumerate(obs_arrays["cameras"]):
        img = obs_arrays["images"][i]
        depth = obs_arrays["depth"][i].astype("<f4")
        h, w = depth.shape
        k = obs_arrays["intrinsics"][i]
        out.append((S.topic_image(cam, prefix), {"timestamp": st, "frame_id": cam, "width": w, "height": h, "encoding": "rgb8",
                                                 "step": 3 * w, "data": S.b64(img.astype(np.uint8))}))
        out.append((S.topic_depth(cam, prefix), {"timestamp": st, "frame_id": cam, "width": w, "height": h, "encoding": "32FC1",
                                                 "step": 4 * w, "data": S.b64(depth)}))
        p = np.zeros((3, 4))
        p[:, :3] = k
        out.append((S.topic_calibration(cam, prefix), {"timestamp": st, "frame_id": cam, "width": w, "height": h,
                                                       "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": k.reshape(-1).tolist(),
                                                       "R": np.eye(3).reshape(-1).tolist(), "P": p.reshape(-1).tolist()}))
        c2w = obs_arrays["camera_to_world"][i]
        from scipy.spatial.transform import Rotation

        x, y, z, qw = Rotation.from_matrix(c2w[:3, :3]).as_quat()
        out.append((S.topic_camera_pose(cam, prefix), S.pose_in_frame([*c2w[:3, 3], qw, x, y, z], "world", step, freq)))
    return out


@dataclasses.dataclass(frozen=True)
class KeyframeViews:
    """Extra observations of states off the demonstration, at its sample starts (frame 0 and
    every keyframe with a successor). Where the gripper is open (nothing held), the arm is set
    (not driven: no physics step, the scene is untouched) to `count` hand poses displaced by
    Gaussian noise (`position_std` m per axis, `rotation_std_deg` about a random axis), each
    reached by the inverse-kinematics solution found from the arm joints plus `posture_std`
    rad of noise, collision-free against the scene; each is rendered and labelled with that
    keyframe's own target, the next keypose. So the keypose head sees the hand where closed
    loop leaves it (results/policy/learning_curves: 7-15 degrees and millimetres to
    centimetres off the demo) and the keypose to go back to.
    Where the gripper is closed (something held, e.g. the fridge handle), `held_count` views
    do the same with the hand moved by only HELD_POSE_SHARE of that noise (a hand moved
    further would drag what it holds, which a view without physics cannot show) and the
    same posture noise: the held state in other arm postures, which closed loop also
    reaches (results/policy/open_fridge: holding the handle 0.3 cm / 2.3 deg and one arm
    posture away from the demo, the head lost the chain). The shapes the hand touches in
    the recorded state (what it holds) are allowed to touch it in the view.
    Keypose samples only: the path from there was never executed, so the trajectory
    denoiser does not train on them. The draws are a pure function of the episode seed."""

    count: int = 0
    position_std: float = 0.01
    rotation_std_deg: float = 8.0
    posture_std: float = 0.3
    held_count: int = 0
    SETTINGS: ClassVar[tuple[str, ...]] = ("count", "position_std", "rotation_std_deg", "posture_std", "held_count")
    HELD_POSE_SHARE: ClassVar[float] = 0.25
    MAX_COUNT: ClassVar[int] = 32
    ATTEMPTS: ClassVar[int] = 4  # draws per wanted view (a draw whose pose has no collision-free solution is dropped)

    def __post_init__(self):
        for name in ("count", "held_count"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= self.MAX_COUNT):
                raise ValueError(f"keyframe views: {name} {v!r} must be an integer in 0..{self.MAX_COUNT}")
        for name, hi in (("position_std", 0.1), ("rotation_std_deg", 45.0), ("posture_std", 1.0)):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"keyframe views: {name}={v} must be in [0, {hi}]")

    @property
    def active(self) -> bool:
        return bool(self.count or self.held_count)

    def settings(self) -> dict:
        return {name: getattr(self, name) for name in self.SETTINGS}

    @classmethod
    def recorded(cls, settings: dict | None) -> dict | None:
        """Settings read from a file, completed with the defaults of settings added since
        (a folder recorded before `held_count` existed has held_count 0)."""
        return None if settings is None else {"held_count": 0, **settings}


def render_keyframe_views(env, planner, views: KeyframeViews, rng, held: bool = False) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """(tcp_pose, qpos, observation) of up to `views.count` (`held`: `views.held_count`)
    perturbed arm states around the current (restored keyframe) state, KeyframeViews' draws
    from `rng`. Leaves the arm moved: the caller restores the simulator state."""
    import torch
    from scipy.spatial.transform import Rotation

    from harness import control
    from harness.observation import rig_observation
    from harness.planner import ik_near

    u = env.unwrapped
    tcp0, q0 = control.tcp_pose(env), control.qpos(env)
    arm = len(planner.move_group_joint_indices)
    count, share = (views.held_count, views.HELD_POSE_SHARE) if held else (views.count, 1.0)
    out = []
    for _ in range(count * views.ATTEMPTS):
        if len(out) == count:
            break
        axis = rng.normal(size=3)
        angle = np.deg2rad(rng.normal(0.0, share * views.rotation_std_deg))
        turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle)
        q = (turn * Rotation.from_quat(tcp0[[4, 5, 6, 3]])).as_quat()
        goal = np.concatenate([tcp0[:3] + rng.normal(0.0, share * views.position_std, 3), q[[3, 0, 1, 2]]])
        posture = q0.copy()
        posture[:arm] += rng.normal(0.0, views.posture_std, arm)
        solution = ik_near(planner, u, goal, posture, allow_touching=q0 if held else None)
        if solution is None:
            continue
        qpos = q0.copy()
        qpos[:arm] = solution[:arm]
        u.agent.robot.set_qpos(torch.tensor(qpos[None], dtype=torch.float32))
        out.append((control.tcp_pose(env), qpos, rig_observation(u.get_obs(), u.camera_names)))
    return out


def detour_side(seed: int) -> int:
    """The side (+1 over, -1 under) of a detoured demonstration, a pure function of its seed."""
    return 1 if np.random.default_rng([seed, DETOUR_STREAM]).random() < 0.5 else -1


def record_episode(env, task: str, variation: int, seed: int, out_dir: Path, all_frames: bool, encoder,
                   detour: float = 0.0, detour_sign: int | None = None, perturbation=None,
                   views: KeyframeViews | None = None) -> RecordOutcome:
    """`perturbation`: a tasks.expert.Perturbation whose draws are seeded here by the episode's
    seed; `views`: KeyframeViews to render at the sample starts (None: none)."""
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
    starts = [0] + [k.index for k in keyframes[:-1]]  # the sample starts
    # the sample starts that get views, each with whether it holds something (gripper closed)
    view_starts = {} if views is None else {
        i: held for i in starts for held in [bool(tr["gripper_target"][i] <= 0.5)]
        if (views.held_count if held else views.count)}
    final = out_dir / episode_name(task, variation, seed)
    partial = final.with_name(final.name + PARTIAL_SUFFIX)
    feats, mask = encoder.encode(u.instruction)
    with open(partial, "wb") as f:
        w = EpisodeWriter(f, u.camera_names)
        if view_starts:
            w.camera_channels(S.VIEW_PREFIX)
        w.add(S.TOPIC_EPISODE, {"format_version": S.FORMAT_VERSION, "task": task, "variation": variation, "seed": seed,
                                "instruction": u.instruction, "control_freq": freq, "cameras": list(u.camera_names),
                                "resolution": u.resolution,
                                "detour": {"distance": detour, "sign": sign, **runner.detours} if detour else None,
                                "perturbation": {**runner.perturbation.settings(), "moves": runner.perturbations}
                                if runner.perturbation else None,
                                "keyframe_views": views.settings() if view_starts else None,
                                "task_source": registry.task_source(task)}, 0)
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
        view_rng = np.random.default_rng([seed, VIEW_STREAM])
        for i in frames:
            u.set_state(states[i])
            o = rig_observation(u.get_obs(), u.camera_names)
            for topic, msg in _camera_messages(o, i, freq):
                w.add(topic, msg, S.step_ns(i, freq))
            if i in view_starts:
                rendered = render_keyframe_views(env, runner.planner(), views, view_rng, held=view_starts[i])
                for j, (tcp, qpos, vo) in enumerate(rendered):
                    ns = S.view_ns(i, j, freq)
                    w.add(S.TOPIC_VIEW_STATE, {"step": i, "view": j, "tcp_pose": tcp.tolist(), "qpos": qpos.tolist(),
                                               "gripper_target": float(tr["gripper_target"][i])}, ns)
                    for topic, msg in _camera_messages(vo, i, freq, S.VIEW_PREFIX):
                        w.add(topic, msg, ns)
        u.skip_observation = True
        w.add(S.TOPIC_END, {"control_steps": result.control_steps, "success": True,
                            "expert_seconds": round(result.seconds, 3)}, S.step_ns(len(tr["tcp_pose"]) - 1, freq))
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, final)
    return RecordOutcome(seed, variation, "recorded", str(final), seconds=time.perf_counter() - t0)


def _record_shard(task, jobs, out_dir, all_frames, resolution, detour=0.0, detour_sign=None, perturbation=None, views=None):
    from harness.text import TextEncoder

    env, _ = registry.make_env(task, obs_mode="rgb+depth+segmentation", resolution=resolution)
    encoder = TextEncoder()
    outcomes = []
    try:
        for variation, seed in jobs:
            outcomes.append(record_episode(env, task, variation, seed, Path(out_dir), all_frames, encoder, detour, detour_sign,
                                           perturbation, views))
            yield outcomes[-1]
    finally:
        env.close()


def _shard_worker(args):
    return [dataclasses.asdict(o) for o in _record_shard(*args)]


def recorded_settings(path: Path) -> dict:
    """The data settings an episode file was recorded with: {"perturbation": its
    Perturbation settings or None, "keyframe_views": its KeyframeViews settings or None,
    "task_source": the hash of the task's file that recorded it (registry.task_source), None
    in files recorded before it was kept}."""
    from mcap.reader import make_reader

    from tasks.expert import Perturbation

    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[S.TOPIC_EPISODE]):
            key = json.loads(msg.data)
            pert, views = key.get("perturbation"), key.get("keyframe_views")
            return {"perturbation": None if pert is None else {k: pert[k] for k in Perturbation.SETTINGS},
                    "keyframe_views": KeyframeViews.recorded(views), "task_source": key.get("task_source")}
    return {"perturbation": None, "keyframe_views": None, "task_source": None}


def record(task: str, episodes: int, out_dir: Path, seed_start: int | None = None, workers: int = 1,
           all_frames: bool = False, resolution: int | None = None, progress: bool = True,
           detour: float = 0.0, detour_sign: int | None = None, perturbation=None,
           views: KeyframeViews | None = None) -> list[RecordOutcome]:
    """Record `episodes` successful-or-not expert attempts on consecutive seeds; failed
    attempts are reported, not written. Complete files already present are skipped.
    `detour` > 0 records two-mode demonstrations (ExpertRunner's detour; the side from
    `detour_sign`, or drawn from each seed when None). `perturbation` (tasks.expert.Perturbation,
    its seed ignored: each episode's draws are seeded by the episode's seed) records
    DART-style perturbed demonstrations; None or one with every setting 0: plain demos.
    `views` (KeyframeViews) adds perturbed observations at the sample starts. A folder holds
    one setting of both, and demos of one version of the task's file (registry.task_source:
    its scene and expert; or of the earlier versions the task declares equal,
    registry.demo_sources): recording other settings into it, or into a folder whose files
    another version of the task recorded, is refused (files older than the hash are taken
    as they are)."""
    if perturbation is not None and not perturbation.active:
        perturbation = None
    if views is not None and not views.active:
        views = None
    wanted = {"perturbation": None if perturbation is None else perturbation.settings(),
              "keyframe_views": None if views is None else views.settings()}
    cls = registry.task_class(task)
    source, *same = registry.demo_sources(task)
    seed_start = registry.TRAIN_SEED_START if seed_start is None else seed_start
    resolution = resolution or rig.DEFAULT_RESOLUTION
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(f"{task}_*{PARTIAL_SUFFIX}"):
        stale.unlink()  # left by a killed run: never complete, redo it
    outcomes, todo = [], []
    for ep in range(episodes):
        seed, variation = seed_start + ep, ep % len(cls.VARIATIONS)
        path = out_dir / episode_name(task, variation, seed)
        if path.exists() and is_complete(path):
            found = recorded_settings(path)
            found_source = found.pop("task_source")
            if found_source not in (None, source, *same):
                raise ValueError(f"{path} was recorded by another version of tasks/{task}.py (its scene or expert: "
                                 f"file hash {found_source}, now {source}), so it would mix two "
                                 f"versions' demos: record into another folder, or delete this folder's {task} files to "
                                 f"record them again (or, where that version differs from this one in nothing a demo "
                                 f"holds, list {found_source} in the task's DEMOS_SAME_AS)")
            if found != wanted:
                diff = [k for k in wanted if found[k] != wanted[k]]
                raise ValueError(f"{path} was recorded with {', '.join(f'{k} {found[k]}' for k in diff)}, not "
                                 f"{', '.join(f'{k} {wanted[k]}' for k in diff)}: record these settings into another folder")
            outcomes.append(RecordOutcome(seed, variation, "skipped", str(path)))
        else:
            todo.append((variation, seed))
    from tqdm import tqdm

    bar = tqdm(total=episodes, initial=len(outcomes), desc=f"record {task}", unit="ep", disable=not progress, file=sys.stderr)
    if workers <= 1 or len(todo) <= 1:
        for o in _record_shard(task, todo, out_dir, all_frames, resolution, detour, detour_sign, perturbation, views):
            outcomes.append(o)
            bar.update(1)
    else:
        from harness.workers import worker_pool

        shards = [todo[i::workers] for i in range(workers)]
        with worker_pool(workers) as pool:
            for shard in pool.imap_unordered(_shard_worker, [(task, s, str(out_dir), all_frames, resolution, detour, detour_sign, perturbation,
                                                               views)
                                                              for s in shards if s]):
                for o in shard:
                    outcomes.append(RecordOutcome(**o))
                    bar.update(1)
    bar.close()
    return sorted(outcomes, key=lambda o: o.seed)
