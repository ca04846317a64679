"""How a checkpoint's sampled segment turns the hand, beside its demo segment, for every demo
segment that turns the hand more than --min-turn degrees in all (put_cup_in_cabinet: the cup
approach's 180 deg turn). Open loop, on the demos' recorded observations, sampling seed 0.

    python results/policy/long_chains/turn_profile.py CHECKPOINT demos/put_cup_in_cabinet_valid10

One line per segment: its largest turn between two waypoints (the executor's speed check
refuses more than 2.5 rad/s at 10 Hz, 14.3 deg), then the angle from the first waypoint every
fourth waypoint, demo and sampled."""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    import chained_policy as cp

    from harness.control import rotation_angle_deg
    from harness.evaluate import RustPolicy
    from harness.policy_cli import MAX_TURN_PER_WAYPOINT_DEG

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("demos", nargs="+")
    p.add_argument("--min-turn", type=float, default=90.0)
    args = p.parse_args()
    policy = RustPolicy(args.checkpoint)

    def turns(x):
        return rotation_angle_deg(x[1:, 3:7], x[:-1, 3:7])

    def from_first(x):
        return rotation_angle_deg(x[:, 3:7], np.repeat(x[:1, 3:7], len(x), 0))

    over = n = 0
    for folder in args.demos:
        for s in cp.read_dataset(folder):
            demo = np.asarray(s["segment"])
            if s["view"] is not None or from_first(demo)[-1] < args.min_turn:
                continue
            policy.policy.reseed(0)
            out = policy.policy.act(policy.inputs(s, s["proprio"], s["instruction_tokens"], s["instruction_mask"]))
            seg = np.asarray(out["segment"])
            n += 1
            over += float(np.max(turns(seg))) > MAX_TURN_PER_WAYPOINT_DEG
            print(f"{s['episode'].split('/')[-1]} from step {s['start']}: largest turn between waypoints demo "
                  f"{np.max(turns(demo)):.1f} deg, sampled {np.max(turns(seg)):.1f} deg")
            print("  from the first waypoint, demo   ", np.round(from_first(demo)[::4]).astype(int).tolist())
            print("  from the first waypoint, sampled", np.round(from_first(seg)[::4]).astype(int).tolist())
    print(f"{over} of {n} turning segments over the speed check's {MAX_TURN_PER_WAYPOINT_DEG:.1f} deg between waypoints")


if __name__ == "__main__":
    main()
