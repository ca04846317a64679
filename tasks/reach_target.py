"""reach_target (group A): touch the sphere of the named colour with the gripper.

RLBench: three spheres 5 cm in diameter (the target and two distractors) sampled in a
0.5 x 0.7 x 0.5 m box over the table, at least 0.2 m apart; 20 colour variations (the
target's colour). The spheres are not collidable. Success: the gripper tip within 5 cm
(horizontal radius) and +-4 cm (height) of the target's centre. Expert: one free move to
the target.

Departures:
- Colours: the target takes build.COLORS in order (variation i = colour i); the two
  distractors take two other colours of that list, drawn per episode.
- Every sphere is kept 0.12 m from the resting gripper tip (so no episode starts solved).
- The success zone is an exact vertical cylinder (radius 5 cm, half-height 4 cm) about the
  target's centre, tested on the TCP (ManiSkill's `panda_hand_tcp`, between the finger pads).
- The RLBench waypoint holds one fixed hand orientation; a top-down hand cannot reach the
  far, high corner of the box, so the expert picks the hand's pitch (top-down to level,
  turned towards the point) that the Panda reaches with the most room (harness.planner.reach_margin).

Task frame: the world frame (origin on the table top at the task root, x away from the
robot, z up); the sampling box is fixed, the spheres carry the randomness.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from harness.planner import reach_margin
from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

COLOR_NAMES = tuple(build.COLORS)  # variation i -> target colour i
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # TCP z pointing down


def visual_sphere(scene, name, radius, rgb):
    """A sphere that is seen but has no collision (RLBench's targets are not collidable)."""
    b = scene.create_actor_builder()
    b.add_sphere_visual(radius=radius, material=build.material(rgb, roughness=0.4))
    b.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.5])
    return b.build_kinematic(name=name)


@register_task
class ReachTarget(RigTask):
    NAME = "reach_target"
    GROUP = "A"
    VARIATIONS = tuple(
        (f"touch the {c} ball with the panda gripper", f"reach the {c} target", f"reach the {c} thing",
         f"reach the {c} sphere", f"move the gripper to the {c} ball")
        for c in COLOR_NAMES
    )
    CONTROL_STEP_BUDGET = 200
    MACRO_STEP_BUDGET = 3  # 1.5 x the most keyframes (2) in 10 expert demos

    SPHERE_RADIUS = 0.025  # m (5 cm diameter)
    N_DISTRACTORS = 2
    BOX_LOW = (-0.25, -0.35, 0.05)  # m, sphere centres are sampled in this 0.5 x 0.7 x 0.5 m box
    BOX_HIGH = (0.25, 0.35, 0.55)
    MIN_SPACING = 0.2  # m between sphere centres
    REST_CLEARANCE = 0.12  # m, every sphere centre from the resting TCP
    SUCCESS_RADIUS = 0.05  # m, horizontal
    SUCCESS_HALF_HEIGHT = 0.04  # m
    # the resting TCP (base.PANDA_REST_QPOS), for the clearance above
    REST_TCP = (0.095, 0.0, 0.170)
    PITCHES_DEG = (90.0, 60.0, 30.0, 0.0)  # expert hand pitches tried: 90 = top-down, 0 = level
    SHOULDER = (-0.52, 0.0, 0.333)  # m, the Panda's shoulder (the hand turns to face the point from here)

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        # one sphere per role; its colour is set per episode
        self.target = visual_sphere(self.scene, "target", self.SPHERE_RADIUS, (1.0, 1.0, 1.0))
        self.distractors = [
            visual_sphere(self.scene, f"distractor_{i}", self.SPHERE_RADIUS, (1.0, 1.0, 1.0)) for i in range(self.N_DISTRACTORS)
        ]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose()
        self.color_name = COLOR_NAMES[self.variation]
        others = [c for c in COLOR_NAMES if c != self.color_name]
        self.distractor_colors = [others[i] for i in rng.choice(len(others), size=self.N_DISTRACTORS, replace=False)]
        centres = []
        while len(centres) < 1 + self.N_DISTRACTORS:
            p = rng.uniform(self.BOX_LOW, self.BOX_HIGH)
            if np.linalg.norm(p - self.REST_TCP) < self.REST_CLEARANCE:
                continue
            if all(np.linalg.norm(p - c) >= self.MIN_SPACING for c in centres):
                centres.append(p)
        for actor, name, p in zip([self.target, *self.distractors], [self.color_name, *self.distractor_colors], centres):
            actor.set_pose(sapien.Pose(p=p.tolist()))
            build.set_color(actor, build.COLORS[name])

    # -- success -----------------------------------------------------------------------
    def target_position(self) -> np.ndarray:
        return self.target.pose.p[0].cpu().numpy().astype(np.float64)

    def _offset(self) -> np.ndarray:
        """TCP minus target centre (world)."""
        return self.tcp_pose()[:3] - self.target_position()

    def evaluate(self):
        d = self._offset()
        horizontal = float(np.linalg.norm(d[:2]))
        ok = horizontal <= self.SUCCESS_RADIUS and abs(d[2]) <= self.SUCCESS_HALF_HEIGHT
        return {"success": torch.tensor([ok]), "distance": torch.tensor([float(np.linalg.norm(d))])}

    def failure_detail(self) -> str:
        d = self._offset()
        return (f"gripper tip {np.linalg.norm(d[:2]):.3f} m from the {self.color_name} target horizontally "
                f"(needs <= {self.SUCCESS_RADIUS}) and {d[2]:+.3f} m in height (needs within +-{self.SUCCESS_HALF_HEIGHT})")

    # -- expert ------------------------------------------------------------------------
    def hand_rotation(self, p, pitch_deg: float) -> Rotation:
        """The hand pitched `pitch_deg` below level (90 = top-down), facing away from the shoulder."""
        yaw = np.arctan2(p[1] - self.SHOULDER[1], p[0] - self.SHOULDER[0])
        return Rotation.from_euler("z", yaw) * Rotation.from_euler("y", pitch_deg - 90.0, degrees=True) * TOP_DOWN

    def expert(self):
        p = self.target_position()
        goals = [expert.with_rotation(p, self.hand_rotation(p, pitch)) for pitch in self.PITCHES_DEG]
        best = max(goals, key=lambda g: reach_margin(self, g))
        yield expert.Plan(best)
