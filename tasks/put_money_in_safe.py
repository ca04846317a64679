"""put_money_in_safe (group A): put the stack of bank notes on the chosen shelf of the safe.

RLBench: an open-front safe 29 x 23.6 x 49.4 cm with shelves at z 0.01 / 0.156 / 0.311 /
0.482 (tasks/safe.py, shared with take_money_out_safe); a note stack 12.6 x 5.3 x 3.2 cm,
0.5 kg. Variations: the target shelf (bottom / middle / top). Success: the stack inside the
chosen shelf's 20 x 20 cm zone and the gripper empty. Expert: pitched grasp of the stack's
edge -> retreat -> pre-insert 12.6 cm outside the shelf -> insert -> open.

Our stack starts lying on the table to the left of the safe's opening, its length pointing
away from the robot. "Inside the zone" is tested as the stack's centre within the zone's
20 x 20 cm footprint and between the shelf and the board above (RLBench's proximity sensor
there). The hand holds the stack by its near end, pitched 55 degrees down, and keeps that
pitch throughout so the stack stays level (tasks/safe.py says why 55). The "retreat" after
the grasp is 14 cm straight back along the approach (up and towards the robot, so the held
stack swings clear of the safe's front corner on the way over); at the pre-insert pose the
TCP is 12.6 cm in front of the opening and the held stack entirely outside the safe. The
planner does not see the held stack, so for the bottom shelf the carry ends above the
pre-insert pose and a straight move lowers it there (one waypoint more than RLBench: planned
paths straight to it dragged the stack along the table).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from tasks import build, expert, safe
from tasks.base import RigTask
from tasks.registry import register_task


@register_task
class PutMoneyInSafe(RigTask):
    NAME = "put_money_in_safe"
    GROUP = "A"
    VARIATIONS = tuple(
        (f"put the money away in the safe on the {s} shelf", f"leave the money on the {s} shelf on the safe",
         f"place the stack of bank notes on the {s} shelf of the safe", f"put the cash in the safe, on its {s} shelf")
        for s in safe.SHELVES
    )
    CONTROL_STEP_BUDGET = 450
    MACRO_STEP_BUDGET = 15  # 1.5 x the most keyframes in 10 expert demos (10)

    PRE_GRASP = 0.08  # m, back along the approach from the grasp, before the straight move in
    RETREAT = 0.14  # m, back along the approach after the grasp (11.5 cm up, 8 cm towards the robot)
    PRE_INSERT = 0.126  # m, TCP in front of the safe's opening before the insert
    INSERT_DEPTH = 0.068  # m, the placed stack's centre behind the opening (the TCP 3 cm inside)
    CARRY_Z = 0.15  # m, lowest TCP height of the carry's planned move (the stack clears the table)
    DROP = 0.008  # m, the stack's bottom above the shelf when carried in and released

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.safe = safe.build_safe(self.scene)
        self.money = safe.build_stack(self.scene, "money")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.shelf = self.variation
        self.frame = safe.draw_frame(rng)
        self.safe.set_pose(self.frame)
        # the stack lying on the table to the safe's left, in front of its opening (so that,
        # held, it swings clear of the safe's front corner), >= 5 cm from its side
        local = [rng.uniform(-0.06, -0.015), rng.uniform(0.25, 0.32), safe.STACK_HALF[2] + 0.0005]
        yaw = rng.uniform(-np.deg2rad(20), np.deg2rad(20))
        self.money.set_pose(self.frame * sapien.Pose(p=local, q=build.yaw_quat(yaw)))
        self.money.set_linear_velocity(torch.zeros(1, 3))
        self.money.set_angular_velocity(torch.zeros(1, 3))

    def _money_local(self) -> np.ndarray:
        return np.asarray(safe.local_pose(self.frame, self.money).p, dtype=float)

    def evaluate(self):
        inside = safe.in_shelf_zone(self._money_local(), self.shelf)
        # the contact query only where it decides (it costs more than the physics step)
        return {"success": torch.tensor([bool(inside) and not bool(self.agent.is_grasping(self.money)[0])])}

    def failure_detail(self) -> str:
        c = self._money_local()
        on = [s for i, s in enumerate(safe.SHELVES) if safe.in_shelf_zone(c, i)]
        held = " (still held)" if bool(self.agent.is_grasping(self.money)[0]) else ""
        return (f"stack centre {np.round(c, 3).tolist()} in the safe frame, in the zone of {on or 'no shelf'}{held}; "
                f"target: the {safe.SHELVES[self.shelf]} shelf")

    def expert(self):
        world = sapien.Pose()
        start = safe.actor_pose(self.money)
        centre, yaw = np.asarray(start.p, dtype=float), safe.yaw_of(start)
        placed = np.array([self.INSERT_DEPTH, 0.0, safe.shelf_floor(self.shelf) + safe.STACK_HALF[2] + self.DROP])
        hand = safe.best_roll(self, [(world, centre, yaw), (self.frame, placed, 0.0)])
        grasp = safe.grasp_pose(world, centre, yaw, hand)
        insert = safe.grasp_pose(self.frame, placed, 0.0, hand)
        # the TCP PRE_INSERT in front of the opening: the held stack entirely outside
        outside = np.array([-self.PRE_INSERT - safe.GRASP_OFFSET[0], placed[1], placed[2]])
        pre_insert = safe.grasp_pose(self.frame, outside, 0.0, hand)
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(expert.retreat(grasp, self.PRE_GRASP))
        yield expert.Line(grasp, speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(expert.retreat(grasp, self.RETREAT))
        # the planner does not see the held stack: carry it high, then lower it in front of the bottom shelf
        above = pre_insert.copy()
        above[2] = max(above[2], self.CARRY_Z)
        yield expert.Plan(above, ignore=("money",), speed_scale=0.5)
        if above[2] > pre_insert[2]:
            yield expert.Line(pre_insert)
        yield expert.Line(insert, speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(pre_insert)
