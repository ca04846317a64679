"""Scripted experts: the RLBench waypoint sequence of a task turned into dense
end-effector pose targets (the action space the policies use, harness/control.py).

A task's `expert()` is a generator of segments; the runner executes each one against the
live simulation and hands the next `expert()` step the state it reached, so an expert can
look at where things actually are (a grasped handle, an opened door) before its next move.

Segment kinds, as TASKS.md prescribes:
- `Plan(pose)`: a free move, planned collision-aware by mplib (RRTConnect, the scene's
  boxes as obstacles), the joint path turned into end-effector poses by forward kinematics;
- `Line(pose)`: a straight Cartesian move (pre-grasp to grasp, lifts, pulls, pushes);
- `Arc(pivot, axis, angle)`: the hand rotating with a hinged part about its axis;
- `Grip(openness)`: hold the pose and open/close the gripper.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import ClassVar, Iterator

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from harness import control
from harness.follower import GRIP_STEPS, SETTLE_STEPS, FollowFailure, PoseFollower
from harness.planner import PlanningFailure, panda_planner, plan_to_pose, plan_via_pose

LINEAR_SPEED = 0.20  # m/s, Cartesian moves
CONTACT_SPEED = 0.08  # m/s, moves in contact (pushes, pulls, wipes)
ANGULAR_SPEED = 1.2  # rad/s
DETOUR_MIN_MOVE = 0.15  # m: shorter free moves are never detoured (ExpertRunner's `detour`)
PERTURBATION_STREAM = 11  # random stream of a perturbed demonstration (apart from the task's own draws)


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """Noise injected into the expert's free moves (DART-style), so that demonstrations
    show the network states that closed loop meets and the expert's way back from them.

    - `posture_std` (rad): each planned move's inverse kinematics starts from the current
      arm joints plus Gaussian noise of this size, and its solutions are ranked by nearness
      to that perturbed posture: the same hand pose reached with another elbow and wrist
      configuration (a learned policy's plans reach its keyposes in postures that differ
      from the demo's by up to ~18 degrees a joint, results/policy/closed_loop).
    - `position_std` (m), `rotation_std_deg`: each planned move's goal pose is displaced
      by Gaussian noise of this size (position per axis; rotation about a random axis). The
      expert's next segments aim at absolute poses (the handle, the button), so the demo
      shows the correction from a displaced keypose.

    The draws come from a generator seeded by (`seed`, PERTURBATION_STREAM): a perturbed
    demonstration is a pure function of its episode seed and these settings."""

    posture_std: float = 0.0
    position_std: float = 0.0
    rotation_std_deg: float = 0.0
    seed: int = 0
    SETTINGS: ClassVar[tuple[str, ...]] = ("posture_std", "position_std", "rotation_std_deg")  # all but the seed

    def __post_init__(self):
        for name in self.SETTINGS:
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"perturbation {name}={v}: expected a finite value >= 0")
        if self.posture_std > 1.0 or self.position_std > 0.1 or self.rotation_std_deg > 45:
            raise ValueError(f"perturbation {self}: beyond the ranges closed loop produces "
                             "(posture_std <= 1 rad, position_std <= 0.1 m, rotation_std_deg <= 45)")

    @property
    def active(self) -> bool:
        return any(getattr(self, name) > 0 for name in self.SETTINGS)

    def settings(self) -> dict:
        return {name: getattr(self, name) for name in self.SETTINGS}


def detour_axis(move: np.ndarray) -> np.ndarray:
    """The unit vector a detour bows along: perpendicular to the move in the vertical plane
    through it, pointing up (+1 detours go over the straight line, -1 under it); a vertical
    move bows along world x."""
    move = np.asarray(move, dtype=float)
    up = np.array([0.0, 0.0, 1.0]) * (move @ move) - move * move[2]
    return up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 * (move @ move) else np.array([1.0, 0.0, 0.0])


class ExpertFailure(Exception):
    """The expert could not carry out its plan; `reason` is a failure reason."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclasses.dataclass
class Plan:
    pose: np.ndarray
    gripper: float | None = None  # None: keep the current openness
    ignore: tuple[str, ...] = ()  # entities the plan may touch (e.g. the one held)
    speed_scale: float = 1.0  # fraction of the planner's joint speed limits (slower when carrying)


@dataclasses.dataclass
class Line:
    pose: np.ndarray
    gripper: float | None = None
    speed: float = LINEAR_SPEED


@dataclasses.dataclass
class Arc:
    pivot: np.ndarray  # a point on the hinge axis (world)
    axis: np.ndarray  # hinge axis (world, unit)
    angle: float  # radians, right-handed about axis
    gripper: float | None = None
    speed: float = CONTACT_SPEED
    # how much of the part's rotation the hand takes on (1 = rigidly with the part; less
    # when the hand cages a round handle that turns between the fingers)
    hand_turn: float = 1.0


@dataclasses.dataclass
class Grip:
    openness: float
    steps: int = GRIP_STEPS


@dataclasses.dataclass
class Path:
    """An explicit dense list of poses (e.g. a wiping pattern), followed at `speed`."""

    poses: list
    gripper: float | None = None
    speed: float = CONTACT_SPEED


def pose(p, q_wxyz) -> np.ndarray:
    return np.concatenate([np.asarray(p, float), np.asarray(q_wxyz, float)])


def rot(pose_: np.ndarray) -> Rotation:
    return control.quat_wxyz_to_rotation(pose_[3:])


def with_rotation(p, r: Rotation) -> np.ndarray:
    return pose(p, control.rotation_to_quat_wxyz(r))


def retreat(pose_: np.ndarray, distance: float) -> np.ndarray:
    """The pose moved back along its own approach axis (the TCP's -z)."""
    return pose(pose_[:3] - rot(pose_).apply([0.0, 0.0, distance]), pose_[3:])


def open_caged_lid(task, bar_world, pivot, axis, retreat_distance: float, opened):
    """Segments that open a hinged lid by a bar on its front edge, as the box tasks do:
    approach, close the fingers to `task.CAGE_OPENNESS` (a cage around the bar, not a
    grip), arc `task.OPEN_ANGLE` about the hinge with the hand turning `task.HAND_TURN`,
    let go, retreat. The bar sometimes escapes the cage and the lid falls back: then once
    more, keeping the hand's orientation (the bar turns more between the fingers).
    `bar_world(offset)` is the TCP pose at the bar moved by `offset` (task frame);
    `opened()` says whether the lid is open far enough."""
    for attempt in range(2):
        yield Grip(1.0, steps=3)
        yield Plan(bar_world([-0.10, 0.0, 0.0]))
        yield Line(bar_world([0.0, 0.0, 0.0]), speed=CONTACT_SPEED)
        yield Grip(task.CAGE_OPENNESS)
        yield Arc(pivot=pivot, axis=axis, angle=task.OPEN_ANGLE, hand_turn=task.HAND_TURN if attempt == 0 else 0.0)
        yield Grip(1.0)
        yield Line(retreat(task.tcp_pose(), retreat_distance))
        if opened():
            return


def interpolate(start: np.ndarray, goal: np.ndarray, dt: float, speed: float) -> list[np.ndarray]:
    """Poses from start (excluded) to goal (included), position linear and rotation slerp,
    paced so neither LINEAR speed nor ANGULAR_SPEED is exceeded."""
    dist = np.linalg.norm(goal[:3] - start[:3])
    r0, r1 = rot(start), rot(goal)
    ang = (r0.inv() * r1).magnitude()
    n = max(1, int(np.ceil(max(dist / (speed * dt), ang / (ANGULAR_SPEED * dt)))))
    slerp = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))
    out = []
    for i in range(1, n + 1):
        s = i / n
        out.append(with_rotation(start[:3] + s * (goal[:3] - start[:3]), slerp([s])[0]))
    return out


def arc_poses(start: np.ndarray, pivot, axis, angle: float, dt: float, speed: float, hand_turn: float = 1.0) -> list[np.ndarray]:
    """The hand carried about a hinge axis, in steps no faster than `speed`; its orientation
    turns by `hand_turn` times the part's rotation."""
    pivot, axis = np.asarray(pivot, float), np.asarray(axis, float) / np.linalg.norm(axis)
    radius = np.linalg.norm(np.cross(start[:3] - pivot, axis))
    n = max(1, int(np.ceil(max(abs(angle) * radius / (speed * dt), abs(angle) / (ANGULAR_SPEED * dt)))))
    r0 = rot(start)
    out = []
    for i in range(1, n + 1):
        turn = Rotation.from_rotvec(axis * angle * i / n)
        hand = Rotation.from_rotvec(axis * angle * hand_turn * i / n)
        out.append(with_rotation(pivot + turn.apply(start[:3] - pivot), hand * r0))
    return out


@dataclasses.dataclass
class ExpertResult:
    success_once: bool
    success_at_end: bool
    failure_reason: str | None
    detail: str
    control_steps: int
    seconds: float
    trajectory: dict  # per control step: tcp pose, gripper, qpos, qvel, action
    plans: dict  # how many free moves were planned as a straight joint line, by RRTConnect, as a screw

    def digest(self) -> str:
        """A checksum of the trajectory (every recorded value's bytes): equal digests mean the
        same episode, step for step."""
        import hashlib

        h = hashlib.sha256()
        for key in sorted(self.trajectory):
            h.update(key.encode())
            h.update(np.ascontiguousarray(self.trajectory[key], dtype=np.float64).tobytes())
        return h.hexdigest()[:16]


class ExpertRunner:
    """Executes a task's expert in its environment and records what happened."""

    def __init__(self, env, max_control_steps: int | None = None, detour: float = 0.0, detour_sign: int = 1,
                 perturbation: Perturbation | None = None):
        """`detour` (m): free moves longer than DETOUR_MIN_MOVE pass, without stopping, through
        a via point that far from their midpoint, perpendicular to the move in its vertical
        plane: over the straight line for `detour_sign` +1, under it for -1. Demonstrations
        with two path modes between the same keyposes. 0 (the default): the planner's path.
        `perturbation`: DART-style noise on the free moves (Perturbation); None: none."""
        self.env = env
        self.detour, self.detour_sign = float(detour), int(np.sign(detour_sign) or 1)
        self.detours = {"taken": 0, "blocked": 0}
        self.perturbation = perturbation if perturbation is not None and perturbation.active else None
        self.perturbations: list[dict] = []  # per planned move: what was drawn
        self._rng = np.random.default_rng([perturbation.seed, PERTURBATION_STREAM]) if self.perturbation else None
        self.task = env.unwrapped
        self.dt = 1.0 / self.task.control_freq
        self.follower = PoseFollower(env, max_control_steps or self.task.CONTROL_STEP_BUDGET, after_step=self._after_step)
        self.record = {"tcp_pose": [], "gripper": [], "qpos": [], "qvel": [], "action": [], "gripper_target": []}
        self._planner = None
        self.plans = collections.Counter()  # kinds of free-move plan (harness.planner.plan_to_pose)
        self.on_step = None  # optional callback(runner) after every control step

    # -- bookkeeping -------------------------------------------------------------------
    def _log_state(self, action=None):
        self.record["tcp_pose"].append(control.tcp_pose(self.env))
        self.record["gripper"].append(control.gripper_openness(self.env))
        self.record["qpos"].append(control.qpos(self.env))
        self.record["qvel"].append(control.qvel(self.env))
        self.record["gripper_target"].append(self.follower.gripper)
        self.record["action"].append(np.zeros(8) if action is None else action)

    def _after_step(self, target: np.ndarray) -> None:
        self._log_state(target)
        if self.on_step is not None:
            self.on_step(self)

    # -- segments ----------------------------------------------------------------------
    def planner(self):
        if self._planner is None:
            self._planner = panda_planner()
        return self._planner

    def planned_poses(self, goal: np.ndarray, ignore=(), speed_scale: float = 1.0) -> list[np.ndarray]:
        qpos = control.qpos(self.env)
        planner = self.planner()
        goal, posture = self.perturbed(goal, qpos, len(planner.move_group_joint_indices))
        vel, acc = np.array(planner.joint_vel_limits), np.array(planner.joint_acc_limits)
        planner.joint_vel_limits, planner.joint_acc_limits = vel * speed_scale, acc * speed_scale
        try:
            via = self.detour_via(goal)
            if via is not None:
                try:
                    poses = plan_via_pose(planner, self.task, qpos, via, goal, self.dt, ignore=ignore)
                    self.detours["taken"] += 1
                    return poses
                except PlanningFailure:
                    self.detours["blocked"] += 1  # this move keeps the planner's path
            return plan_to_pose(planner, self.task, qpos, goal, self.dt, ignore=ignore, posture=posture, kinds=self.plans)
        finally:
            planner.joint_vel_limits, planner.joint_acc_limits = vel, acc

    def perturbed(self, goal: np.ndarray, qpos: np.ndarray, arm: int) -> tuple[np.ndarray, np.ndarray | None]:
        """A planned move's goal and the posture its IK starts from, with the perturbation's
        noise drawn (the goal unchanged and no posture without one)."""
        if self.perturbation is None:
            return goal, None
        pert, rng = self.perturbation, self._rng
        posture = np.array(qpos, dtype=np.float64)
        posture[:arm] += rng.normal(0.0, pert.posture_std, arm)
        shift = rng.normal(0.0, pert.position_std, 3)
        axis = rng.normal(size=3)
        angle = np.deg2rad(rng.normal(0.0, pert.rotation_std_deg))
        turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle)
        goal = with_rotation(np.asarray(goal[:3]) + shift, turn * rot(goal))
        self.perturbations.append({"position_m": float(np.linalg.norm(shift)), "rotation_deg": float(abs(np.rad2deg(angle))),
                                   "posture_rad": float(np.max(np.abs(posture[:arm] - qpos[:arm])))})
        return goal, posture

    def detour_via(self, goal: np.ndarray) -> np.ndarray | None:
        """The via pose of a detoured free move from the commanded pose to `goal`, or None."""
        start = self.commanded
        move = np.asarray(goal[:3]) - start[:3]
        if self.detour <= 0 or np.linalg.norm(move) < DETOUR_MIN_MOVE:
            return None
        halfway = Slerp([0.0, 1.0], Rotation.concatenate([rot(start), rot(goal)]))(0.5)
        return with_rotation(start[:3] + move / 2 + self.detour_sign * self.detour * detour_axis(move), halfway)

    def run_segment(self, seg):
        if isinstance(seg, Grip):
            self.follower.hold(seg.steps, self.commanded, gripper=seg.openness)
            return
        if isinstance(seg, Plan):
            poses = self.planned_poses(seg.pose, seg.ignore, seg.speed_scale)
        elif isinstance(seg, Line):
            poses = interpolate(self.commanded, seg.pose, self.dt, seg.speed)
        elif isinstance(seg, Arc):
            poses = arc_poses(self.commanded, seg.pivot, seg.axis, seg.angle, self.dt, seg.speed, seg.hand_turn)
        elif isinstance(seg, Path):
            poses = []
            start = self.commanded
            for p in seg.poses:
                poses += interpolate(start, p, self.dt, seg.speed)
                start = p
        else:
            raise TypeError(f"unknown expert segment {seg!r}")
        self.follower.follow(poses, getattr(seg, "gripper", None))
        self.commanded = poses[-1] if poses else self.commanded
        self.follower.arrive(self.commanded)
        self.follower.hold(SETTLE_STEPS, self.commanded)

    def run(self) -> ExpertResult:
        t0 = time.perf_counter()
        self.commanded = control.tcp_pose(self.env)
        self._log_state()
        reason, detail = None, ""
        try:
            plan: Iterator = self.task.expert()
            for seg in plan:
                self.run_segment(seg)
            self.follower.hold(SETTLE_STEPS, self.commanded)
        except (ExpertFailure, FollowFailure, PlanningFailure) as e:
            reason, detail = e.reason, e.detail
        success_at_end = bool(self.task.is_success())
        self.success_once = self.follower.success_once or success_at_end
        if reason is None and not self.success_once:
            reason, detail = "not_solved", self.task.failure_detail()
        return ExpertResult(
            success_once=self.success_once,
            success_at_end=success_at_end,
            failure_reason=None if self.success_once else reason,
            detail=detail,
            control_steps=self.follower.steps,
            seconds=time.perf_counter() - t0,
            trajectory={k: np.asarray(v) for k, v in self.record.items()},
            plans=dict(self.plans),
        )
