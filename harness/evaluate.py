"""Closed-loop evaluation (EVALUATION.md, "Episodes"): at each macro step render the
cameras, ask the policy for the next keypose and segment, then follow the segment open
loop with the absolute end-effector pose controller; physics runs without rendering
between macro steps. Stops on success or budget.

Policies behind one interface (`reset(env, key)`, `act(observation) -> MacroAction`):
- `RustPolicy`: a checkpoint of the Rust crate (every learned method);
- `RemotePolicy` (harness.remote_policy): whatever serves the policy protocol
  (docs/POLICY_PROTOCOL.md), e.g. the crate's `policy-server`;
- `ExpertPolicy`: the scripted expert, run once physics-only from the episode's initial
  state, returning its own keyposes and segments (checks the executor, not a learner).
`act3d_planner` returns a keypose only; the executor then moves there with mplib.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
import zlib

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from harness import control
from harness.follower import GRIP_STEPS, MAX_CATCH_UP, SETTLE_STEPS, FollowFailure, PoseFollower
from harness.keyframes import extract_keyframes
from harness.segments import SEGMENT_LENGTH, resample_segment

WAYPOINT_HZ = control.WAYPOINT_HZ
# The Panda's Cartesian velocity limits (harness.control): a segment whose waypoints, followed
# at 10 Hz, move the TCP faster ends the episode as `safety_limit`, as the robot's controller
# would refuse it, so a success reached by thrashing through the scene is not one. (How the
# executor joins the live TCP to a segment's first waypoint is the executor's, not the
# policy's, and is not checked.)
TCP_SPEED_LIMIT, TCP_ROTATION_SPEED_LIMIT = control.TCP_SPEED_LIMIT, control.TCP_ROTATION_SPEED_LIMIT
FAILURE_REASONS = ("timeout", "planner_failed", "ik_failed", "sim_unstable", "safety_limit", "policy_error", "harness_error")
LAG_LIMIT = 0.015  # m: while following a segment, hold a target the TCP trails by more than this ...
MAX_LAG_HOLD = 4  # ... for up to this many extra control steps (the controller stalls on far targets)
CONTACT_MOVE_M = 0.10  # act3d_planner: keyposes closer than this are reached by a straight line


@dataclasses.dataclass
class EpisodeKey:
    task: str
    variation: int
    episode_index: int
    seed: int

    def sampling_seed(self) -> int:
        """The seed of a policy's sampling in this episode: a function of the scene (task,
        variation, seed) only, so paired methods and reruns draw alike."""
        return zlib.crc32(f"{self.task}:{self.variation}:{self.seed}".encode())


@dataclasses.dataclass
class MacroAction:
    keypose: np.ndarray  # (8,) xyz, quaternion wxyz, gripper
    segment: np.ndarray | None  # (S, 8) or None: reach the keypose with the planner
    policy_s: float = 0.0
    ghosts: list | None = None  # per ghost stage {"positions": (K, 3), "probabilities": (K,)}, best first


class PolicyError(Exception):
    """The policy failed or returned something unusable."""


class EpisodeFailure(Exception):
    def __init__(self, reason: str, detail: str = ""):
        if reason not in FAILURE_REASONS:
            raise ValueError(f"failure reason {reason!r} is not one of {FAILURE_REASONS}")
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


# ------------------------------------------------------------------------------------
# Policies


def policy_inputs(views: dict, cameras: list[str], proprio, tokens, mask) -> dict:
    """What a learned policy reads (Policy.act, and the policy protocol's observation): the
    policy's `cameras`, in its order, out of `views` (images, depth, intrinsics,
    camera_to_world and their `cameras` names), the proprio and the instruction tokens."""
    idx = [views["cameras"].index(c) for c in cameras]
    return {"images": views["images"][idx], "depth": views["depth"][idx].astype(np.float32),
            "intrinsics": views["intrinsics"][idx], "camera_to_world": views["camera_to_world"][idx],
            "proprio": proprio, "instruction_tokens": tokens, "instruction_mask": mask}


class ExpertPolicy:
    """The scripted expert behind the policy interface: at reset it runs the expert with
    physics only from the same initial state, keeps its commanded end-effector targets and
    gripper, cuts them at the keyframes (MODEL.md) and returns, at macro step i, keypose
    k_{i+1} with the segment k_i..k_{i+1} resampled to S poses."""

    method = "expert"
    checkpoint_hash = "expert"

    def __init__(self, segment_length: int = SEGMENT_LENGTH, keyposes_only: bool = False):
        """`keyposes_only`: return the keyposes without their segments, so the executor
        reaches them as it reaches act3d_planner's (planner, straight line while holding):
        the ceiling of keypose-only execution on a task (method label `expert_keyposes`)."""
        self.segment_length = segment_length
        self.keyposes_only = keyposes_only
        if keyposes_only:
            self.method = self.checkpoint_hash = "expert_keyposes"
        self.macro = []

    def reset(self, env, key: EpisodeKey) -> None:
        from tasks.expert import ExpertRunner

        result = ExpertRunner(env).run()
        tr = result.trajectory
        commanded = tr["action"][:, :7].copy()
        commanded[0] = tr["tcp_pose"][0]  # step 0 has no command: the start pose
        gripper = tr["gripper_target"]
        bounds = [0] + [k.index for k in extract_keyframes(tr["qvel"][:, :7], gripper)]
        self.macro = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            seg = resample_segment(commanded[a:b + 1], gripper[a:b + 1], self.segment_length)
            self.macro.append(MacroAction(keypose=seg[-1].copy(), segment=None if self.keyposes_only else seg))
        self.expert_success = result.success_once
        # back to the episode's initial state (a pure function of the key)
        env.reset(seed=key.seed, options={"variation": key.variation})

    def act(self, observation: dict) -> MacroAction:
        i = observation["macro_step"]
        if i >= len(self.macro):
            # the expert's plan is spent: hold still (the budget ends the episode)
            last = self.macro[-1].keypose if self.macro else observation["proprio"]
            return MacroAction(keypose=last, segment=None if self.keyposes_only else np.repeat(last[None], self.segment_length, axis=0))
        return self.macro[i]


class RustPolicy:
    """A checkpoint of the Rust policy crate (chained_policy.Policy)."""

    def __init__(self, checkpoint: str, ghost_points=None, blend_ends: bool = False, sampling_steps=None):
        """`sampling_steps`: None, the checkpoint's own sampler; "ddpm", DDPM's ancestral
        sampler over all K steps (the paper's); N, DDIM in N steps (same weights)."""
        import chained_policy as cp

        from harness.text import TextEncoder

        self.checkpoint = checkpoint
        self.policy = cp.Policy.load(checkpoint)
        if ghost_points:
            self.policy.ghost_points = list(ghost_points)
        if blend_ends:
            self.policy.blend_ends = True  # refused, with the reason, for a checkpoint without a denoiser
        if sampling_steps is not None:
            if not (sampling_steps == "ddpm" or (isinstance(sampling_steps, int) and not isinstance(sampling_steps, bool))):
                raise ValueError(f"sampling steps {sampling_steps!r}: \"ddpm\" or a number of DDIM steps")
            self.policy.sampling_steps = None if sampling_steps == "ddpm" else sampling_steps
        meta = self.meta = self.policy.meta
        self.image_size = self.policy.image_size
        self.method = meta["config"]["method"]
        self.checkpoint_hash = meta["weights_crc32"]
        self.cameras = self.policy.cameras
        self.encoder = TextEncoder()

    def reset(self, env, key: EpisodeKey) -> None:
        feats, mask = self.encoder.encode(env.unwrapped.instruction)
        self.instruction = (feats, mask)
        # the episode's own sampling stream: its rollout is the same alone, after other
        # episodes, in any worker and in a resumed sweep
        self.policy.reseed(key.sampling_seed())

    def act_recorded(self, sample: dict) -> np.ndarray:
        """The keypose predicted from a demo sample's recorded observation (harness.trace),
        by a second copy of the checkpoint, so the rollout's own sampling is untouched."""
        import chained_policy as cp

        if getattr(self, "_twin", None) is None:
            self._twin = cp.Policy.load(self.checkpoint)
            self._twin.ghost_points = self.policy.ghost_points
            if self.policy.blend_ends:
                self._twin.blend_ends = True
        obs = self.inputs(sample, sample["proprio"], sample["instruction_tokens"], sample["instruction_mask"])
        return np.asarray(self._twin.act(obs)["keypose"])

    def inputs(self, views: dict, proprio, tokens, mask) -> dict:
        return policy_inputs(views, self.cameras, proprio, tokens, mask)

    def act(self, observation: dict) -> MacroAction:
        obs = self.inputs(observation, observation["proprio"], *self.instruction)
        out = self.policy.act(obs)
        ghosts = [{"positions": np.asarray(g["positions"]).tolist(), "probabilities": np.asarray(g["probabilities"]).tolist()}
                  for g in out.get("ghosts", [])]
        return MacroAction(keypose=np.asarray(out["keypose"]), segment=None if out["segment"] is None else np.asarray(out["segment"]),
                           policy_s=out["timings"]["total_s"], ghosts=ghosts or None)


# ------------------------------------------------------------------------------------
# The executor


@dataclasses.dataclass
class EpisodeResult:
    success_once: bool = False
    success_at_end: bool = False
    failure_reason: str | None = None
    failure_detail: str = ""
    macro_steps: int = 0
    control_steps: int = 0
    policy_s: float = 0.0
    physics_s: float = 0.0
    render_s: float = 0.0
    planner_s: float = 0.0
    wall_s: float = 0.0
    peak_arm_speed: float = 0.0  # the fastest arm joint speed measured, as a fraction of its limit
    frames: list = dataclasses.field(default_factory=list)  # (control step, rig observation) when recording
    states: list = dataclasses.field(default_factory=list)  # robot state per control step when recording
    macro_log: list = dataclasses.field(default_factory=list)  # per macro step when recording: its action and path


def check_macro_action(a: MacroAction) -> None:
    k = np.asarray(a.keypose, dtype=float)
    if k.shape != (8,) or not np.all(np.isfinite(k)):
        raise PolicyError(f"keypose: expected 8 finite values, got shape {k.shape}")
    if abs(np.linalg.norm(k[3:7]) - 1) > 1e-3:
        raise PolicyError(f"keypose: quaternion norm {np.linalg.norm(k[3:7]):.4f}")
    if a.segment is not None:
        s = np.asarray(a.segment, dtype=float)
        if s.ndim != 2 or s.shape[1] != 8 or s.shape[0] < 2 or not np.all(np.isfinite(s)):
            raise PolicyError(f"segment: expected (S, 8) finite values, got shape {s.shape}")
        if np.max(np.abs(np.linalg.norm(s[:, 3:7], axis=1) - 1)) > 1e-3:
            raise PolicyError("segment: quaternions are not unit")


def check_segment_speed(segment: np.ndarray, control_step: int, hz: float = WAYPOINT_HZ) -> None:
    """A `safety_limit` failure if following the segment's waypoints at `hz` needs a TCP
    speed over the Panda's Cartesian limits somewhere along it."""
    speed = np.linalg.norm(np.diff(segment[:, :3], axis=0), axis=1) * hz
    turn = np.radians(control.rotation_angle_deg(segment[1:, 3:7], segment[:-1, 3:7])) * hz
    i = int(np.argmax(np.maximum(speed / TCP_SPEED_LIMIT, turn / TCP_ROTATION_SPEED_LIMIT)))
    if speed[i] > TCP_SPEED_LIMIT or turn[i] > TCP_ROTATION_SPEED_LIMIT:
        raise EpisodeFailure("safety_limit", f"segment from waypoint {i} to {i + 1} commands {speed[i]:.2f} m/s, {turn[i]:.2f} rad/s at "
                             f"{hz:g} Hz (the Panda's limits: {TCP_SPEED_LIMIT} m/s, {TCP_ROTATION_SPEED_LIMIT} rad/s), "
                             f"macro step from control step {control_step}")


def segment_targets(segment: np.ndarray, control_freq: float, hz: float = WAYPOINT_HZ) -> list[np.ndarray]:
    """Control-rate pose targets (8: pose + gripper) that follow the segment's waypoints
    1..S-1 at `hz`, interpolating linearly (slerp for rotations) between them."""
    per = max(1, int(round(control_freq / hz)))
    out = []
    for j in range(1, len(segment)):
        a, b = segment[j - 1], segment[j]
        ra, rb = Rotation.from_quat(a[[4, 5, 6, 3]]), Rotation.from_quat(b[[4, 5, 6, 3]])
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([ra, rb]))
        for s in range(1, per + 1):
            u = s / per
            q = slerp(u).as_quat()
            out.append(np.concatenate([a[:3] + u * (b[:3] - a[:3]), [q[3], q[0], q[1], q[2]], [b[7]]]))
    return out


class Executor:
    """Runs one episode of a policy in an environment (obs_mode with cameras)."""

    def __init__(self, env, policy, macro_budget: int | None = None, control_budget: int | None = None,
                 record_every: int = 0, planner=None):
        self.env, self.policy = env, policy
        self.task = env.unwrapped
        self.freq = float(self.task.control_freq)
        self.macro_budget = macro_budget or self.task.MACRO_STEP_BUDGET
        per_macro = (SEGMENT_LENGTH - 1) * max(1, int(round(self.freq / WAYPOINT_HZ))) * 2 + MAX_CATCH_UP + GRIP_STEPS
        self.control_budget = control_budget or self.macro_budget * per_macro
        self.record_every = record_every
        self._planner = planner
        self.speed_limits = control.arm_speed_limits(env)

    def observe(self, res: EpisodeResult, macro_step: int) -> dict:
        from harness.observation import rig_observation

        t = time.perf_counter()
        # render only the cameras the policy reads; the expert and recorded rollouts get all
        cameras = getattr(self.policy, "cameras", None)
        cameras = tuple(cameras) if cameras and not self.record_every else tuple(self.task.camera_names)
        self.task.skip_observation, self.task.render_cameras = False, cameras
        try:
            obs = rig_observation(self.task.get_obs(), cameras)
        finally:
            self.task.skip_observation, self.task.render_cameras = True, None
        res.render_s += time.perf_counter() - t
        obs["proprio"] = np.concatenate([control.tcp_pose(self.env), [self.follower.gripper]])
        obs["macro_step"] = macro_step
        if self.record_every:
            res.frames.append((self.follower.steps, obs))
        return obs

    def after_step(self, res: EpisodeResult, target: np.ndarray) -> None:
        """The executor's bookkeeping after each of the follower's control steps."""
        if self.record_every:
            self.log_state(res, target)
        # measured, stored, not enforced: the experts' own moves pass the joint limits now and
        # then (inverse-kinematics branch flips of the pose controller; results/executor_speed)
        res.peak_arm_speed = max(res.peak_arm_speed, float(np.max(np.abs(control.qvel(self.env)[:control.ARM_JOINTS]) / self.speed_limits)))
        if self.record_every and self.follower.steps % self.record_every == 0:
            self.observe(res, -1)

    def log_state(self, res: EpisodeResult, target: np.ndarray | None) -> None:
        """The robot state after the follower's steps so far (demo schema's RobotState)."""
        res.states.append({"step": self.follower.steps, "tcp_pose": control.tcp_pose(self.env).tolist(),
                           "gripper": control.gripper_openness(self.env), "gripper_target": self.follower.gripper,
                           "qpos": control.qpos(self.env).tolist(), "qvel": control.qvel(self.env).tolist(),
                           "action": (np.zeros(8) if target is None else np.asarray(target, float)).tolist()})

    def planned_targets(self, res: EpisodeResult, keypose: np.ndarray) -> list[np.ndarray]:
        """act3d_planner: a collision-aware plan to the keypose (straight line for short
        moves and while holding something), screw motion as the fallback."""
        from harness.planner import PlanningFailure, panda_planner, plan_to_pose
        from tasks.expert import interpolate

        t = time.perf_counter()
        start = control.tcp_pose(self.env)
        try:
            if np.linalg.norm(keypose[:3] - start[:3]) < CONTACT_MOVE_M or self.follower.gripper < 0.5:
                poses = interpolate(start, keypose[:7], 1.0 / self.freq, 0.08)
            else:
                if self._planner is None:
                    self._planner = panda_planner()
                qpos = control.qpos(self.env)
                try:
                    poses = plan_to_pose(self._planner, self.task, qpos, keypose[:7], 1.0 / self.freq)
                except PlanningFailure:  # no joint solution or no path: the straight Cartesian line
                    poses = interpolate(start, keypose[:7], 1.0 / self.freq, 0.2)
        finally:
            res.planner_s += time.perf_counter() - t
        if not poses:
            poses = [keypose[:7]]
        return [np.concatenate([p, [self.follower.gripper]]) for p in poses[:-1]] + [np.concatenate([poses[-1], [keypose[7]]])]

    def run(self, key: EpisodeKey) -> EpisodeResult:
        res = EpisodeResult()
        t0 = time.perf_counter()
        self.follower = None
        try:
            self.env.reset(seed=key.seed, options={"variation": key.variation})
            self.task.skip_observation = True
            try:
                self.policy.reset(self.env, key)
            except Exception as e:  # noqa: BLE001 - a policy that cannot start is a policy error
                raise EpisodeFailure("policy_error", f"reset: {type(e).__name__}: {e}") from e
            self.follower = PoseFollower(self.env, self.control_budget, after_step=lambda target: self.after_step(res, target))
            if self.record_every:
                self.log_state(res, None)
            while res.macro_steps < self.macro_budget and not self.follower.success_once:
                obs = self.observe(res, res.macro_steps)
                try:
                    action = self.policy.act(obs)
                    check_macro_action(action)
                except EpisodeFailure:
                    raise
                except Exception as e:  # noqa: BLE001
                    raise EpisodeFailure("policy_error", f"{type(e).__name__}: {e}") from e
                res.policy_s += action.policy_s
                res.macro_steps += 1
                gripper_before = self.follower.gripper
                if action.segment is None:
                    targets = self.planned_targets(res, np.asarray(action.keypose, dtype=float))
                else:
                    segment = np.asarray(action.segment, dtype=float)
                    check_segment_speed(segment, self.follower.steps)
                    targets = segment_targets(segment, self.freq)
                if self.record_every:
                    res.macro_log.append({"macro_step": res.macro_steps - 1, "control_step": self.follower.steps,
                                          "keypose": np.asarray(action.keypose, float).tolist(),
                                          "segment": None if action.segment is None else np.asarray(action.segment, float).tolist(),
                                          "path": [np.asarray(t[:3], float).tolist() for t in targets],
                                          "ghosts": action.ghosts})
                self.follower.follow(targets, lag_limit=LAG_LIMIT, max_lag_hold=MAX_LAG_HOLD, stop_on_success=True)
                last = targets[-1] if targets else np.concatenate([control.tcp_pose(self.env), [self.follower.gripper]])
                self.follower.arrive(last, stop_on_success=True)
                settle = GRIP_STEPS if abs(last[7] - gripper_before) > 0.5 else SETTLE_STEPS
                self.follower.hold(0 if self.follower.success_once else settle, last)
            if not self.follower.success_once:
                res.failure_reason = "timeout"
                res.failure_detail = f"{res.macro_steps} macro steps: {self.task.failure_detail()}"
        except (EpisodeFailure, FollowFailure) as e:
            res.failure_reason, res.failure_detail = e.reason, e.detail
        except Exception as e:  # noqa: BLE001 - recorded, never hidden
            res.failure_reason = "harness_error"
            res.failure_detail = f"{type(e).__name__}: {e} | {traceback.format_exc(limit=3)[-600:]}"
        if self.follower is not None:  # the episode's steps, success and physics time are the follower's
            res.control_steps, res.success_once, res.physics_s = self.follower.steps, self.follower.success_once, self.follower.physics_s
        try:
            # an episode stopped at a safety fault ends there, whatever the scene looks like
            res.success_at_end = res.failure_reason != "safety_limit" and bool(self.task.is_success())
        except Exception:  # noqa: BLE001
            res.success_at_end = False
        res.success_once = res.success_once or res.success_at_end
        if res.success_once:
            res.failure_reason, res.failure_detail = None, ""
        res.wall_s = time.perf_counter() - t0
        return res
