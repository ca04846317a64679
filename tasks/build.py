"""Building scenes from primitives (nothing is downloaded at run time). SAPIEN cylinders
and joint axes run along local x (TASKS.md): the helpers here say so where it matters."""

from __future__ import annotations

import numpy as np
import sapien
from scipy.spatial.transform import Rotation

# One shared colour list (RLBench's colour variations draw from it).
COLORS = {
    "red": (1.0, 0.0, 0.0), "maroon": (0.5, 0.0, 0.0), "lime": (0.0, 1.0, 0.0), "green": (0.0, 0.5, 0.0),
    "blue": (0.0, 0.0, 1.0), "navy": (0.0, 0.0, 0.5), "yellow": (1.0, 1.0, 0.0), "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0), "silver": (0.75, 0.75, 0.75), "gray": (0.5, 0.5, 0.5), "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0), "purple": (0.5, 0.0, 0.5), "teal": (0.0, 0.5, 0.5), "azure": (0.0, 0.5, 1.0),
    "violet": (0.5, 0.0, 1.0), "rose": (1.0, 0.0, 0.5), "black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0),
}


def material(rgb, roughness: float = 0.6) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=[*rgb, 1.0], roughness=roughness)


def yaw_quat(yaw: float) -> list[float]:
    """wxyz quaternion of a rotation about world z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def quat_wxyz(r: Rotation) -> list[float]:
    x, y, z, w = r.as_quat()
    return [float(w), float(x), float(y), float(z)]


def box_actor(scene, name, half_size, rgb, kind="dynamic", mass=None, density=1000.0, friction=None, pose=None):
    """A box actor; kind is 'dynamic', 'kinematic' or 'static'."""
    b = scene.create_actor_builder()
    mat = None
    if friction is not None:
        mat = sapien.physx.PhysxMaterial(friction, friction, 0.0)
    if kind == "dynamic" and mass is not None:
        volume = 8 * np.prod(half_size)
        density = mass / volume
    b.add_box_collision(half_size=list(half_size), material=mat, density=density)
    b.add_box_visual(half_size=list(half_size), material=material(rgb))
    b.initial_pose = pose or sapien.Pose()
    return {"dynamic": b.build, "kinematic": b.build_kinematic, "static": b.build_static}[kind](name=name)


def visual_box(scene, name, half_size, rgb, pose=None):
    """A box that is seen but has no collision (markers, dirt spots)."""
    b = scene.create_actor_builder()
    b.add_box_visual(half_size=list(half_size), material=material(rgb))
    b.initial_pose = pose or sapien.Pose()
    return b.build_kinematic(name=name)


def hinge_frame(axis: str) -> sapien.Pose:
    """A joint frame whose local x (SAPIEN's joint axis) points along world `axis`."""
    if axis == "x":
        return sapien.Pose()
    if axis == "y":
        return sapien.Pose(q=quat_wxyz(Rotation.from_euler("z", 90, degrees=True)))
    if axis == "z":
        return sapien.Pose(q=quat_wxyz(Rotation.from_euler("y", -90, degrees=True)))
    raise ValueError(f"axis must be x, y or z, got {axis!r}")
