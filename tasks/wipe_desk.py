"""wipe_desk (group B): grasp the sponge and wipe every dirt spot off the desk.

RLBench: sponge 12.5 x 5.8 x 3.3 cm, 93 g; 50 dirt spots 5 x 5 mm in a 30 x 30 cm area; a
spot is removed when the sponge's footprint (10 x 4.2 cm) passes over it within 8 mm of
the table. Success: all 50 spots wiped. Expert: grasp the sponge -> back and forth over six
lanes in contact with the table.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # TCP pointing down, fingers closing along world y


@register_task
class WipeDesk(RigTask):
    NAME = "wipe_desk"
    GROUP = "B"
    VARIATIONS = (("wipe dirt off the desk", "use the sponge to clean up the desk", "remove the dirt from the desk"),)
    CONTROL_STEP_BUDGET = 1400
    MACRO_STEP_BUDGET = 18  # 1.5 x the most keyframes in 10 expert demos

    SPONGE_HALF = (0.029, 0.0625, 0.0165)  # m (x, y, z): the 5.8 cm side is pinched
    SPONGE_MASS = 0.093  # kg
    FOOTPRINT_HALF = (0.021, 0.05)  # m, the wiping footprint (4.2 x 10 cm) in the sponge frame
    WIPE_HEIGHT = 0.008  # m, sponge bottom must be this close to the table
    N_SPOTS = 50
    SPOT_HALF = 0.0025  # m, 5 x 5 mm
    AREA_HALF = 0.15  # m, the 30 x 30 cm dirt area
    AREA_CENTER_X = (0.03, 0.07)  # m, where the area's centre is drawn along x (was 0.02-0.12: see _initialize_episode)
    GRASP_DEPTH = 0.012  # m, TCP below the sponge top when grasping
    HIDDEN_Z = -0.5  # where a wiped spot goes
    LISTED_LEFT = 10  # failure_detail lists the spots left when there are at most this many
    # 711ddbffbd35: before failure_detail listed the spots left; 2f299f695d39: before this
    # list (nothing else changed in either)
    DEMOS_SAME_AS = ("711ddbffbd35", "2f299f695d39")

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.sponge = build.box_actor(
            self.scene, "sponge", self.SPONGE_HALF, (0.95, 0.85, 0.2), mass=self.SPONGE_MASS, friction=1.0
        )
        self.spots = [
            build.visual_box(self.scene, f"dirt_{i}", (self.SPOT_HALF, self.SPOT_HALF, 0.0005), (0.35, 0.22, 0.1))
            for i in range(self.N_SPOTS)
        ]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        # the dirt area and the sponge beside it (left or right, drawn per episode). The area's
        # centre stays within AREA_CENTER_X: with it farther, the lanes' far ends (2 cm above the
        # table) are at the edge of the arm's reach and the arm stalls there (an expert demo's wipe
        # then cut into pieces by stop keyframes: all 24 of 98 demos with the centre past 0.095 m);
        # nearer, it stalls at the first lane's start
        self.area_center = np.array([rng.uniform(*self.AREA_CENTER_X), rng.uniform(-0.08, 0.08), 0.0])
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        sponge_xy = self.area_center[:2] + [rng.uniform(-0.08, 0.08), side * rng.uniform(0.23, 0.27)]
        self.sponge_yaw = rng.uniform(-np.pi / 6, np.pi / 6)
        self.sponge.set_pose(sapien.Pose(p=[*sponge_xy, self.SPONGE_HALF[2]], q=build.yaw_quat(self.sponge_yaw)))
        self.spot_xy = self.area_center[:2] + rng.uniform(-self.AREA_HALF + self.SPOT_HALF, self.AREA_HALF - self.SPOT_HALF, size=(self.N_SPOTS, 2))
        self.wiped = np.zeros(self.N_SPOTS, dtype=bool)
        for spot, xy in zip(self.spots, self.spot_xy):
            spot.set_pose(sapien.Pose(p=[*xy, 0.0005]))

    # -- success -----------------------------------------------------------------------
    def _sponge_pose(self):
        p = self.sponge.pose
        return p.p[0].cpu().numpy().astype(np.float64), p.q[0].cpu().numpy().astype(np.float64)

    def _after_control_step(self):
        """A spot is wiped (and hidden) once the sponge's bottom passes over it: updated after
        every control step (ManiSkill's hook, before its `evaluate()`, which only reads it)."""
        pos, q = self._sponge_pose()
        r = Rotation.from_quat([q[1], q[2], q[3], q[0]])
        # lowest point of the sponge box (its bottom face when it lies flat)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * self.SPONGE_HALF
        bottom = np.min(r.apply(corners)[:, 2] + pos[2])
        if bottom > self.WIPE_HEIGHT:
            return
        local = r.inv().apply(np.c_[self.spot_xy - pos[:2], np.zeros(self.N_SPOTS)])
        under = (np.abs(local[:, 0]) <= self.FOOTPRINT_HALF[0]) & (np.abs(local[:, 1]) <= self.FOOTPRINT_HALF[1])
        newly = under & ~self.wiped
        for i in np.flatnonzero(newly):
            self.spots[i].set_pose(sapien.Pose(p=[*self.spot_xy[i], self.HIDDEN_Z]))
        self.wiped |= under

    def evaluate(self):
        return {"success": torch.tensor([bool(self.wiped.all())]), "spots_wiped": torch.tensor([int(self.wiped.sum())])}

    def failure_detail(self) -> str:
        """The count, and where the spots left lie (cm from the dirt area's centre, world x then y;
        the expert's lanes run along x and step along y), so a row says which part of the wipe fell short."""
        detail = f"{int(self.wiped.sum())}/{self.N_SPOTS} spots wiped"
        left = (self.spot_xy[~self.wiped] - self.area_center[:2]) * 100.0
        if len(left) == 0 or len(left) > self.LISTED_LEFT:
            return detail
        return detail + "; left at (cm from the area's centre) " + ", ".join(f"({x:+.1f}, {y:+.1f})" for x, y in left)

    # -- expert ------------------------------------------------------------------------
    def expert(self):
        pos, _ = self._sponge_pose()
        # fingers close across the sponge's 5.8 cm side (its local x)
        grasp_rot = Rotation.from_euler("z", self.sponge_yaw + np.pi / 2) * TOP_DOWN
        top = pos[2] + self.SPONGE_HALF[2]
        above = expert.with_rotation(pos + [0, 0, 0.10], grasp_rot)
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(above)
        yield expert.Line(expert.with_rotation([pos[0], pos[1], top - self.GRASP_DEPTH], grasp_rot))
        yield expert.Grip(0.0)
        yield expert.Line(expert.with_rotation(pos + [0, 0, 0.06], grasp_rot))
        # six lanes across the area: sponge long axis along world y, sweeping along x...
        # the footprint is 10 cm along the sponge's long axis, so lanes 5 cm apart in y
        # overlap by half a footprint; each lane runs past the area edge by the footprint.
        wipe_rot = Rotation.from_euler("z", np.pi / 2) * TOP_DOWN  # sponge long axis along world y
        tcp_z = top - self.GRASP_DEPTH - 0.004  # press a little into the table
        c = self.area_center
        lanes = c[1] + np.linspace(-self.AREA_HALF + 0.025, self.AREA_HALF - 0.025, 6)
        x0 = c[0] - self.AREA_HALF - self.FOOTPRINT_HALF[0] - 0.01
        x1 = c[0] + self.AREA_HALF + self.FOOTPRINT_HALF[0] + 0.01
        yield expert.Plan(expert.with_rotation([x0, lanes[0], tcp_z + 0.05], wipe_rot), ignore=("sponge",))  # held
        yield expert.Line(expert.with_rotation([x0, lanes[0], tcp_z], wipe_rot), speed=expert.CONTACT_SPEED)
        path = []
        for i, y in enumerate(lanes):
            xs = (x0, x1) if i % 2 == 0 else (x1, x0)
            path.append(expert.with_rotation([xs[0], y, tcp_z], wipe_rot))
            path.append(expert.with_rotation([xs[1], y, tcp_z], wipe_rot))
        yield expert.Path(path, speed=0.15)
        yield expert.Line(expert.with_rotation([path[-1][0], path[-1][1], tcp_z + 0.08], wipe_rot))
