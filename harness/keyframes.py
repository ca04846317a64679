"""Keyframe extraction from a demonstration (MODEL.md, "Keyframes").

Frame i is a keyframe if the gripper's open state changed from frame i-1, or the arm has
stopped (every joint velocity <= 0.1 rad/s, the gripper state unchanged over i-2..i+1), or
i is the last frame. Frame 0 starts the first segment and is never a keyframe itself.

"One stop gives one keyframe": a stop fires once per still stretch (the first frame of
the stretch where the gripper is steady), not again within STOP_BUFFER frames even if
joint jitter breaks the stretch, and only after the arm has moved since frame 0 or the
previous keyframe (a gripper toggle during a hold already marks that hold). (A buffer alone, as in RLBench's keypoint discovery,
re-fires every 5 frames during a long hold; our experts hold for several frames after
every segment, so we make the rule explicit.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

STOP_VELOCITY = 0.1  # rad/s, every joint at or below this counts as stopped
STOP_BUFFER = 4  # frames after a stop during which no new stop keyframe fires
GRIPPER_OPEN_THRESHOLD = 0.5  # openness above this is "open"


@dataclasses.dataclass(frozen=True)
class Keyframe:
    index: int
    reason: str  # "gripper" | "stop" | "last"


def gripper_open_states(gripper: np.ndarray) -> np.ndarray:
    """Binary open state per frame from the commanded gripper openness in [0, 1]."""
    g = np.asarray(gripper, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(g)):
        raise ValueError("gripper: contains NaN or inf")
    return g > GRIPPER_OPEN_THRESHOLD


def extract_keyframes(joint_velocities: np.ndarray, gripper: np.ndarray) -> list[Keyframe]:
    """Keyframes of one demo. joint_velocities: (T, J) rad/s of the arm joints; gripper:
    (T,) commanded openness. Returns keyframes in increasing index order."""
    qvel = np.asarray(joint_velocities, dtype=np.float64)
    if qvel.ndim != 2:
        raise ValueError(f"joint_velocities: expected shape (T, J), got {qvel.shape}")
    is_open = gripper_open_states(gripper)
    n = len(is_open)
    if qvel.shape[0] != n:
        raise ValueError(f"joint_velocities has {qvel.shape[0]} frames but gripper has {n}")
    if not np.all(np.isfinite(qvel)):
        raise ValueError("joint_velocities: contains NaN or inf")
    keyframes: list[Keyframe] = []
    buffer = 0
    fired_in_stretch = True  # the start is not a stop: the arm must move first
    for i in range(n):
        slow = bool(np.all(np.abs(qvel[i]) <= STOP_VELOCITY))
        if not slow:
            fired_in_stretch = False
        steady = 2 <= i < n - 2 and is_open[i - 2] == is_open[i - 1] == is_open[i] == is_open[i + 1]
        # a stop just before the last frame is left to the last frame's keyframe
        stopped = buffer <= 0 and slow and steady and not fired_in_stretch and i != n - 2
        fired_in_stretch = fired_in_stretch or stopped
        buffer = STOP_BUFFER if stopped else buffer - 1
        if i == 0:
            continue
        if i == n - 1:
            keyframes.append(Keyframe(i, "last"))
        elif is_open[i] != is_open[i - 1]:
            keyframes.append(Keyframe(i, "gripper"))
            fired_in_stretch = fired_in_stretch or slow
        elif stopped:
            keyframes.append(Keyframe(i, "stop"))
    # a keyframe right before the last one would make a one-frame segment: drop it
    if len(keyframes) > 1 and keyframes[-1].index - keyframes[-2].index == 1:
        keyframes.pop(-2)
    return keyframes
