"""Which input moves a keypose prediction? For a traced closed-loop rollout on a training seed
(`harness eval --record R --seed-start 0`), take the live observation at a macro step and the
demo's recorded observation of the same scene and macro step, and predict from hybrids: the
recorded observation with one part replaced by the live one (proprio, each camera), and the
live one with one part replaced by the recorded one. Prints the distance of each prediction
from the demo's keypose.

    python scripts/swap_inputs.py --checkpoint runs/aug/base --rollout runs/aug/rec_base/open_fridge_act3d_planner_v0_s0.mcap \
        --demos demos/open_fridge --macro-step 1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> int:
    import chained_policy as cp

    from harness.dataset import camera_arrays, read_episode
    from harness.trace import DemoIndex, pose_gap

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--rollout", required=True, help="an MCAP file written by harness eval --record")
    ap.add_argument("--demos", nargs="+", required=True)
    ap.add_argument("--macro-step", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    ep = read_episode(args.rollout)
    key = ep["key"]
    macro = next(m for m in ep["macro_steps"] if m["macro_step"] == args.macro_step)
    step = macro["control_step"]
    live = camera_arrays(ep["path"], ep, step)
    state = next(s for s in ep["robot_state"] if s["step"] == step)
    rec = DemoIndex(args.demos).recorded(key["variation"], key["seed"], args.macro_step)
    if rec is None:
        raise SystemExit(f"{args.demos}: no demo of variation {key['variation']} seed {key['seed']} with macro step {args.macro_step}")
    policy = cp.Policy.load(args.checkpoint)
    cams = policy.cameras
    li = [key["cameras"].index(c) for c in cams]
    ri = [rec["cameras"].index(c) for c in cams]
    live_obs = {"images": live["images"][li], "depth": live["depth"][li], "intrinsics": live["intrinsics"][li],
                "camera_to_world": live["camera_to_world"][li],
                "proprio": np.asarray(state["tcp_pose"] + [state["gripper_target"]], dtype=np.float64)}
    rec_obs = {k: rec[k][ri] for k in ("images", "depth", "intrinsics", "camera_to_world")}
    rec_obs["proprio"] = rec["proprio"]
    text = {"instruction_tokens": rec["instruction_tokens"], "instruction_mask": rec["instruction_mask"]}

    def predict(obs):
        return np.asarray(cp.Policy.load(args.checkpoint).act({**obs, **text})["keypose"])  # a fresh copy: same sampling each time

    def swap(base, other, part):
        out = {k: np.copy(v) for k, v in base.items()}
        if part == "proprio":
            out["proprio"] = other["proprio"]
        else:
            i = cams.index(part)
            for k in ("images", "depth", "intrinsics", "camera_to_world"):
                out[k][i] = other[k][i]
        return out

    rows = [("recorded observation", rec_obs), ("live observation", live_obs)]
    for part in ["proprio", *cams]:
        rows.append((f"recorded, live {part}", swap(rec_obs, live_obs, part)))
        rows.append((f"live, recorded {part}", swap(live_obs, rec_obs, part)))
    out = []
    for name, obs in rows:
        k = predict(obs)
        g = pose_gap(k, rec["keypose"])
        out.append({"input": name, "to_demo_keypose_cm": g["cm"], "deg": g["deg"], "gripper": round(float(k[7]), 3)})
    gap = pose_gap(live_obs["proprio"], rec_obs["proprio"])
    if args.json:
        print(json.dumps({"rollout": args.rollout, "macro_step": args.macro_step, "proprio_gap": gap, "rows": out}))
    else:
        print(f"{Path(args.rollout).name} macro step {args.macro_step}: live TCP {gap['cm']:.2f} cm / {gap['deg']:.1f} deg from the recorded one")
        for r in out:
            print(f"  {r['input']:<36} keypose {r['to_demo_keypose_cm']:7.2f} cm / {r['deg']:6.1f} deg from the demo's, gripper {r['gripper']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
