"""Where a checkpoint's wipe segment turns, open loop: for each demo in a folder, the
chained_diffuser checkpoint samples the wipe (the demo's longest segment: the six lanes)
from the demo's own recorded observation, and the far turns (the lanes' ends away from
the robot, +x) of the sampled segment are printed beside the demo's segment's, each
resampled to the 50 poses the denoiser learns. A sampled zigzag whose far turns fall short
of the demo's from the recorded observation is the denoiser's doing; one that turns where
the demo does leaves the closed-loop shortfall to the live observation.

    python results/policy/long_chains/wipe_far_turns.py CHECKPOINT [CHECKPOINT ...] \
        --demos demos/wipe_desk_valid10 --samples 2 [--no-blend]
"""

import argparse
from pathlib import Path

import numpy as np


def far_turns(x: np.ndarray, min_swing: float = 0.05) -> list[float]:
    """x at the zigzag's far turns (local maxima of x whose swing from the neighbouring
    minima is at least `min_swing` metres), in order."""
    turns, direction, last = [], 0, 0
    extrema = [0]
    for i in range(1, len(x)):
        d = np.sign(x[i] - x[last]) if abs(x[i] - x[last]) > 1e-4 else 0
        if d == 0:
            continue
        if direction and d != direction:
            extrema.append(last)
        direction, last = d, i
    extrema.append(len(x) - 1)
    for j in range(1, len(extrema) - 1):
        a, b, c = x[extrema[j - 1]], x[extrema[j]], x[extrema[j + 1]]
        if b > a and b > c and min(b - a, b - c) >= min_swing:
            turns.append(float(b))
    return turns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--demos", required=True, help="a demo folder (e.g. demos/wipe_desk_valid10)")
    ap.add_argument("--samples", type=int, default=2, help="segments sampled per demo (seeds 0..N-1)")
    ap.add_argument("--no-blend", action="store_true", help="the sampled segment as it is (diffuser.blend_ends off)")
    args = ap.parse_args()
    import chained_policy as cp

    from harness.evaluate import policy_inputs
    from harness.workers import policy_threads  # the thread count closed-loop evaluation samples at

    wipes = {}
    for s in cp.read_dataset(args.demos):
        if s["view"] is not None or s.get("segment") is None:
            continue
        seg = np.asarray(s["segment"])
        length = float(np.linalg.norm(np.diff(seg[:, :3], axis=0), axis=1).sum())
        name = Path(s["episode"]).name
        if length > wipes.get(name, (0.0, None))[0]:
            wipes[name] = (length, s)
    if not wipes:
        raise SystemExit(f"{args.demos}: no demo samples with segments")
    with policy_threads():
        for ckpt in args.checkpoints:
            policy = cp.Policy.load(ckpt)
            if args.no_blend:
                policy.blend_ends = False
            print(f"\n{ckpt} (blend_ends {policy.blend_ends})")
            short = []
            for name, (_, s) in sorted(wipes.items()):
                demo = far_turns(np.asarray(s["segment"])[:, 0])
                obs = policy_inputs(s, list(policy.cameras), s["proprio"], s["instruction_tokens"], s["instruction_mask"])
                rows = []
                for k in range(args.samples):
                    policy.reseed(k)
                    rows.append(far_turns(np.asarray(policy.act(obs)["segment"])[:, 0]))
                    short += [d - t for d, t in zip(demo, rows[-1])]
                fmt = lambda xs: "[" + ", ".join(f"{100 * v:.1f}" for v in xs) + "]"
                print(f"{name}: demo far turns (cm, world x) {fmt(demo)}; sampled " + "; ".join(fmt(r) for r in rows))
            if short:
                print(f"far turns short of the demo's (cm, paired in order): median {100 * np.median(short):.1f}, "
                      f"mean {100 * np.mean(short):.1f}, n {len(short)}")


if __name__ == "__main__":
    main()
