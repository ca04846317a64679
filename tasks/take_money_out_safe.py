"""take_money_out_safe (group A): take the stack of bank notes off the chosen shelf of the
safe and put it on the table.

RLBench: the open-front safe of put_money_in_safe (tasks/safe.py: 29 x 23.6 x 49.4 cm,
shelves at z 0.01 / 0.156 / 0.311 / 0.482) with one note stack (12.6 x 5.3 x 3.2 cm, 0.5
kg) on each shelf. Variations: which shelf's stack to take (bottom / middle / top).
Success: the chosen stack inside a 22.3 x 28.3 cm zone on the table and the gripper empty.
Expert: grasp -> retract 21.8 cm -> place in the zone -> open.

Our zone lies on the table to the safe's left, marked by a thin pale-blue patch (28.3 cm along
the safe's depth, 22.3 cm across); "inside" is tested as the stack's centre within its
footprint and below 5 cm, i.e. resting on the table. The hand grasps a stack by its near
end, pitched 55 degrees down (tasks/safe.py), coming in straight from 10 cm outside the
shelf. The 21.8 cm retract rises at 25 degrees: the stack lifts off the shelf at once and
the arm ends clear of its wrist limit (a level retract from the bottom shelf ends low and
close to the robot, where the pitched hand nears that limit).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from tasks import build, expert, safe
from tasks.base import RigTask
from tasks.registry import register_task

ZONE_RGB = (0.55, 0.62, 0.85)  # pale blue: apart from the notes' green


@register_task
class TakeMoneyOutSafe(RigTask):
    NAME = "take_money_out_safe"
    GROUP = "A"
    VARIATIONS = tuple(
        (f"take the money out of the safe's {s} shelf",
         f"take the stack of bank notes off the {s} shelf of the safe and put it on the table",
         f"remove the money from the {s} shelf of the safe",
         f"get the cash out of the safe from its {s} shelf and leave it on the table")
        for s in safe.SHELVES
    )
    CONTROL_STEP_BUDGET = 600
    MACRO_STEP_BUDGET = 14  # 1.5 x the most keyframes in 10 expert demos (9)

    ZONE_HALF = (0.1415, 0.1115)  # m, the 28.3 x 22.3 cm zone (safe x, safe y)
    ON_TABLE_Z = 0.05  # m, a stack's centre below this rests on the table
    PRE_GRASP = 0.10  # m, TCP in front of the grasp before the straight move in
    RETRACT = 0.218  # m, the straight retract after the grasp
    RETRACT_RISE = np.deg2rad(25.0)  # its climb
    ABOVE = 0.10  # m, TCP above the placing pose before lowering the stack
    DROP = 0.005  # m, the stack's bottom above the table when released

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.safe = safe.build_safe(self.scene)
        self.stacks = [safe.build_stack(self.scene, f"money_{s}") for s in safe.SHELVES]
        self.zone_marker = build.visual_box(self.scene, "zone", (*self.ZONE_HALF, 0.0005), ZONE_RGB)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.shelf = self.variation
        self.frame = safe.draw_frame(rng)
        self.safe.set_pose(self.frame)
        # one stack lying on each shelf, its near end just inside the opening
        for i, stack in enumerate(self.stacks):
            local = [rng.uniform(0.068, 0.076), rng.uniform(-0.02, 0.02), safe.shelf_floor(i) + safe.STACK_HALF[2] + 0.0005]
            stack.set_pose(self.frame * sapien.Pose(p=local, q=build.yaw_quat(rng.uniform(-np.deg2rad(8), np.deg2rad(8)))))
            stack.set_linear_velocity(torch.zeros(1, 3))
            stack.set_angular_velocity(torch.zeros(1, 3))
        # the zone on the table to the safe's left, >= 1.5 cm clear of its side; forward
        # enough that the stack carried there stays in front of the safe's corner
        self.zone_local = np.array([rng.uniform(-0.11, -0.08), rng.uniform(0.27, 0.31), 0.0])
        self.zone_marker.set_pose(self.frame * sapien.Pose(p=list(self.zone_local + [0.0, 0.0, 0.0005])))

    def _stack_local(self) -> np.ndarray:
        return np.asarray(safe.local_pose(self.frame, self.stacks[self.shelf]).p, dtype=float)

    def _in_zone(self, c) -> bool:
        d = np.abs(c[:2] - self.zone_local[:2])
        return bool(d[0] <= self.ZONE_HALF[0] and d[1] <= self.ZONE_HALF[1] and c[2] < self.ON_TABLE_Z)

    def evaluate(self):
        # the contact query only where it decides (it costs more than the physics step)
        ok = bool(self._in_zone(self._stack_local())) and not bool(self.agent.is_grasping(self.stacks[self.shelf])[0])
        return {"success": torch.tensor([ok])}

    def failure_detail(self) -> str:
        c = self._stack_local()
        held = " (still held)" if bool(self.agent.is_grasping(self.stacks[self.shelf])[0]) else ""
        return (f"{safe.SHELVES[self.shelf]} stack centre {np.round(c, 3).tolist()}{held}, zone centre "
                f"{np.round(self.zone_local[:2], 3).tolist()} +- {list(self.ZONE_HALF)} (safe frame)")

    def expert(self):
        stack = self.stacks[self.shelf]
        lp = safe.local_pose(self.frame, stack)
        centre, yaw = np.asarray(lp.p, dtype=float), safe.yaw_of(lp)
        placed = np.array([self.zone_local[0], self.zone_local[1], safe.STACK_HALF[2] + self.DROP])
        hand = safe.best_roll(self, [(self.frame, centre, yaw), (self.frame, placed, 0.0)])
        grasp = safe.grasp_pose(self.frame, centre, yaw, hand)
        place = safe.grasp_pose(self.frame, placed, 0.0, hand)
        retract = [-self.RETRACT * np.cos(self.RETRACT_RISE), 0.0, self.RETRACT * np.sin(self.RETRACT_RISE)]
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(safe.moved(grasp, self.frame, [-self.PRE_GRASP, 0.0, 0.0]))
        yield expert.Line(grasp, speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(safe.moved(grasp, self.frame, retract), speed=expert.CONTACT_SPEED)
        yield expert.Plan(place + np.r_[0.0, 0.0, self.ABOVE, 0.0, 0.0, 0.0, 0.0], ignore=(stack.name,), speed_scale=0.5)
        yield expert.Line(place, speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(expert.retreat(place, 0.10))
