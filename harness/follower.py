"""The pose follower: the one stepping loop that moves the robot, shared by the scripted
experts (tasks/expert.py `ExpertRunner`) and the closed-loop executor (harness/evaluate.py
`Executor`). Part of the robot layer (with control.py and planner.py): it imports nothing
from tasks/ and nothing above it.

A move is a list of absolute end-effector pose targets (harness/control.py), one per
control step. The follower steps the env towards each, counts control steps against a
budget, checks that the physics stayed finite, notes success (ManiSkill's `info` after
each step), and after the last target lets the arm catch up and settle:

- `step(pose, gripper)`: one control step (gripper None keeps the current openness);
- `follow(poses, ...)`: one step per pose; `lag_limit`: repeat a pose (up to `max_lag_hold`
  extra steps) while the TCP trails it by more than that (the executor: the controller
  stalls on far targets);
- `arrive(pose)`: hold the last pose, up to MAX_CATCH_UP steps, until the TCP is within
  REACH_TOLERANCE of it (the controller lags its target by a few mm);
- `hold(steps, pose)`: hold a pose (a keyframe: the arm stops; a grip: the fingers move).

`stop_on_success` (the executor) ends a move at the first successful step; the experts run
their plan to its end.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from harness import control

REACH_TOLERANCE = 0.005  # m: after a move, hold its last pose until the TCP is this close ...
MAX_CATCH_UP = 20  # ... for up to this many control steps
SETTLE_STEPS = 5  # control steps held after every move (the arm stops: a keyframe)
GRIP_STEPS = 10  # control steps held to open or close the gripper (the fingers move)


def success_of(info: dict) -> bool:
    """The success flag of an `evaluate()` result, or of the info that `env.step` returns
    (ManiSkill fills it from `evaluate()` after the step: reading it there saves a second
    evaluation per control step)."""
    return bool(np.asarray(info["success"]).reshape(-1)[0])


class FollowFailure(Exception):
    """A move could not go on: `reason` is a failure reason (timeout, sim_unstable)."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class PoseFollower:
    """Steps `env` towards pose targets; `after_step(target)` (optional) is called after
    every control step with the 8-vector commanded (pose + gripper)."""

    def __init__(self, env, control_budget: int, after_step: Callable[[np.ndarray], None] | None = None):
        self.env = env
        self.control_budget = int(control_budget)
        self.after_step = after_step
        self.steps = 0
        self.success_once = False
        self.gripper = control.gripper_openness(env)  # the openness commanded
        self.physics_s = 0.0  # seconds inside env.step and its checks

    def step(self, pose: np.ndarray, gripper: float | None = None) -> None:
        if gripper is not None:
            self.gripper = float(gripper)
        if self.steps >= self.control_budget:
            raise FollowFailure("timeout", f"control step budget {self.control_budget} exhausted")
        t = time.perf_counter()
        info = self.env.step(control.ee_action(self.env, pose, self.gripper))[4]
        self.steps += 1
        if not np.all(np.isfinite(control.qpos(self.env))):
            raise FollowFailure("sim_unstable", f"non-finite robot state after control step {self.steps}")
        if success_of(info):
            self.success_once = True
        self.physics_s += time.perf_counter() - t
        if self.after_step is not None:
            self.after_step(np.concatenate([np.asarray(pose, float)[:7], [self.gripper]]))

    def done(self, stop_on_success: bool) -> bool:
        return stop_on_success and self.success_once

    def follow(self, poses, gripper: float | None = None, lag_limit: float | None = None, max_lag_hold: int = 0,
               stop_on_success: bool = False) -> None:
        """One control step per pose. `gripper`: the openness of every step (None: each
        pose's own 8th value where it has one, else the current openness)."""
        for p in poses:
            g = gripper if gripper is not None or len(p) < 8 else p[7]
            self.step(p[:7], g)
            if lag_limit is not None:
                for _ in range(max_lag_hold):
                    if self.done(stop_on_success) or self.distance(p) <= lag_limit:
                        break
                    self.step(p[:7], g)
            if self.done(stop_on_success):
                return

    def arrive(self, pose: np.ndarray, stop_on_success: bool = False) -> None:
        for _ in range(MAX_CATCH_UP):
            if self.done(stop_on_success) or self.distance(pose) <= REACH_TOLERANCE:
                return
            self.step(pose[:7])

    def hold(self, steps: int, pose: np.ndarray, gripper: float | None = None) -> None:
        for _ in range(steps):
            self.step(pose[:7], gripper)

    def distance(self, pose: np.ndarray) -> float:
        """How far (m) the TCP is from `pose`'s position."""
        return float(np.linalg.norm(control.tcp_pose(self.env)[:3] - np.asarray(pose[:3], float)))
