"""push_button (group A): push the button down.

RLBench: a base 10 x 10 x 2 cm with a cap 5.6 cm in diameter on a prismatic z joint,
range -7 to +3 mm, held up by a spring (k = 250 N/m); 18 colour variations (the cap's
colour). Success: the joint moved > 3 mm. Expert: gripper nearly closed, above the cap ->
straight down to ~1 cm below the cap's top.

Departures:
- Colours: variation i is build.COLORS' colour i (the first 18 of the list).
- The spring is the joint's drive: stiffness 250 N/m towards the rest position (q = 0),
  light damping; gravity on the 25 g cap sags it ~1 mm, well short of the 3 mm test.
- The cap's height (2 cm, bottom at the base's top) is not in TASKS.md: our choice. Parent
  and child links of an articulation do not collide, so the cap sinks into the base.
- "~1 cm below the cap's top" is taken for the finger ends: ManiSkill's TCP sits 9.5 mm
  above them, so the expert's last TCP target is FINGER_REACH higher; the cap then stops
  at its -7 mm limit with the fingers 3 mm short of their target.

Button frame: origin on the table under the middle of the base, z up; x, y along the
base's sides (yaw drawn per episode).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

COLOR_NAMES = tuple(build.COLORS)[:18]  # variation i -> cap colour i
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # TCP z pointing down


@register_task
class PushButton(RigTask):
    NAME = "push_button"
    GROUP = "A"
    VARIATIONS = tuple(
        (f"push the {c} button", f"push down the {c} button", f"press the {c} button", f"press down on the {c} button")
        for c in COLOR_NAMES
    )
    CONTROL_STEP_BUDGET = 200
    MACRO_STEP_BUDGET = 6  # 1.5 x the most keyframes (4) in 10 expert demos

    BASE_HALF = (0.05, 0.05, 0.01)  # m, 10 x 10 x 2 cm
    CAP_RADIUS = 0.028  # m, 5.6 cm diameter
    CAP_HALF_HEIGHT = 0.01  # m (our choice)
    CAP_DENSITY = 500.0  # kg/m^3: ~25 g
    TRAVEL = (-0.007, 0.003)  # m, joint limits
    SPRING = 250.0  # N/m
    SPRING_DAMPING = 2.0  # N s/m
    SUCCESS_PRESS = 0.003  # m the cap must move down
    FINGER_REACH = 0.0095  # m, finger ends below the TCP (ManiSkill's Panda)
    PRESS_DEPTH = 0.01  # m, finger ends below the cap's top at the end of the push
    APPROACH = 0.06  # m, TCP above the cap's top before the push
    GRIP_NEARLY_CLOSED = 0.1  # openness

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        base = b.create_link_builder()
        base.set_name("button_base")
        build.link_box(base, self.BASE_HALF, (0.25, 0.25, 0.27), sapien.Pose(p=[0.0, 0.0, self.BASE_HALF[2]]))
        cap = b.create_link_builder(base)
        cap.set_name("button_cap")
        cap.set_joint_name("button_slide")
        # the joint at the base's top; positive q moves the cap up
        in_parent, in_child = build.joint_frames([0.0, 0.0, 2 * self.BASE_HALF[2]], "z")
        cap.set_joint_properties("prismatic", limits=[list(self.TRAVEL)], pose_in_parent=in_parent,
                                 pose_in_child=in_child, friction=0.0, damping=0.0)
        upright = sapien.Pose(p=[0.0, 0.0, self.CAP_HALF_HEIGHT], q=build.AXIS_FRAME["z"])  # cylinders run along x
        size = dict(radius=self.CAP_RADIUS, half_length=self.CAP_HALF_HEIGHT)
        cap.add_cylinder_collision(pose=upright, density=self.CAP_DENSITY, **size)
        cap.add_cylinder_visual(pose=upright, material=build.material((1.0, 1.0, 1.0)), **size)  # coloured per episode
        b.initial_pose = sapien.Pose()
        self.button = b.build(name="button", fix_root_link=True)
        self.slide = self.button.active_joints_map["button_slide"]
        self.cap = self.button.links_map["button_cap"]
        self.slide.set_drive_properties(stiffness=self.SPRING, damping=self.SPRING_DAMPING, force_limit=1e3, mode="force")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.color_name = COLOR_NAMES[self.variation]
        build.set_color(self.cap, build.COLORS[self.color_name])
        x, y = rng.uniform(-0.10, 0.20), rng.uniform(-0.20, 0.20)
        self.yaw = rng.uniform(-np.pi / 4, np.pi / 4)
        self.frame = sapien.Pose(p=[x, y, 0.0], q=build.yaw_quat(self.yaw))
        self.button.set_pose(self.frame)
        self.button.set_qpos(torch.zeros(1, 1))
        self.button.set_qvel(torch.zeros(1, 1))
        self.slide.set_drive_target(0.0)

    # -- success -----------------------------------------------------------------------
    def pressed(self) -> float:
        """How far the cap is below its rest position (m)."""
        return -float(self.slide.qpos[0])

    def evaluate(self):
        d = self.pressed()
        return {"success": torch.tensor([d > self.SUCCESS_PRESS]), "pressed": torch.tensor([d])}

    def failure_detail(self) -> str:
        return f"{self.color_name} button pressed {1000 * self.pressed():.1f} mm (needs > {1000 * self.SUCCESS_PRESS:.0f})"

    # -- expert ------------------------------------------------------------------------
    def expert(self):
        top = 2 * self.BASE_HALF[2] + 2 * self.CAP_HALF_HEIGHT
        hand = Rotation.from_euler("z", self.yaw) * TOP_DOWN
        to_world = lambda z: expert.with_rotation(build.pose_to_world(self.frame, [0.0, 0.0, z])[:3], hand)  # noqa: E731
        yield expert.Grip(self.GRIP_NEARLY_CLOSED)
        yield expert.Plan(to_world(top + self.APPROACH))
        yield expert.Line(to_world(top - self.PRESS_DEPTH + self.FINGER_REACH), speed=expert.CONTACT_SPEED)
