"""Which path mode a policy's first segment takes on two-mode demos (`harness demos record
--detour`): for every episode's first sample (the free move from the start pose), the
signed bow of a segment = its largest offset from the start-to-end chord, along the
upward normal of the chord in its vertical plane (the detour's own axis: + over, - under).

    .venv/bin/python scripts/segment_modes.py CHECKPOINT DEMO_FOLDER [DEMO_FOLDER ...] [--samples N]

Prints the demos' bows and the policy's (N draws per observation for a diffuser; its DDPM
noise differs between calls) and how many fall near each mode or between the two.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def bow(segment: np.ndarray) -> float:
    from tasks.expert import detour_axis

    xyz = np.asarray(segment)[:, :3]
    move = xyz[-1] - xyz[0]
    up = detour_axis(move)
    chord = move / np.linalg.norm(move)
    rel = xyz - xyz[0]
    perp = rel - np.outer(rel @ chord, chord)
    i = int(np.argmax(np.linalg.norm(perp, axis=1)))
    return float(perp[i] @ up)


def main() -> None:
    import chained_policy as cp

    from harness.dataset import folder_samples, read_episode

    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("demos", nargs="+")
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--near", type=float, default=0.03, help="m: a bow this close to a demo mode counts as that mode")
    args = ap.parse_args()
    policy = cp.Policy.load(args.checkpoint)
    demo_bows, policy_bows = [], []
    for folder in args.demos:
        recorded = read_episode(sorted(Path(folder).glob("*.mcap"))[0])["key"]["cameras"]
        idx = [recorded.index(c) for c in policy.cameras]  # the policy's cameras, in its order
        for s in folder_samples(folder):
            if s["start"] != 0 or s["view"] is not None:  # the first segment as recorded
                continue
            demo_bows.append(bow(s["segment"]))
            obs = {k: s[k][idx] if k in ("images", "depth", "intrinsics", "camera_to_world") else s[k]
                   for k in ("images", "depth", "intrinsics", "camera_to_world", "proprio", "instruction_tokens", "instruction_mask")}
            obs["depth"] = obs["depth"].astype(np.float32)
            for _ in range(args.samples):
                out = policy.act(obs)
                if out["segment"] is not None:
                    policy_bows.append(bow(np.asarray(out["segment"])))
    demo_bows, policy_bows = np.array(demo_bows), np.array(policy_bows)
    modes = [float(np.median(demo_bows[demo_bows > 0])), float(np.median(demo_bows[demo_bows < 0]))]
    near = lambda b, m: int(np.sum(np.abs(b - m) < args.near))  # noqa: E731
    between = int(np.sum((policy_bows > modes[1] + args.near) & (policy_bows < modes[0] - args.near)))
    print(json.dumps({
        "checkpoint": args.checkpoint, "method": policy.meta["config"]["method"],
        "demo_bows_cm": np.round(100 * demo_bows, 1).tolist(), "demo_modes_cm": np.round(100 * np.array(modes), 1).tolist(),
        "policy_bows_cm": np.round(100 * policy_bows, 1).tolist(),
        "policy_segments": int(len(policy_bows)), "near_over_mode": near(policy_bows, modes[0]),
        "near_under_mode": near(policy_bows, modes[1]), "between_modes": between,
    }))


if __name__ == "__main__":
    main()
