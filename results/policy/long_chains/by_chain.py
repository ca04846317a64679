"""Open-loop keypose errors by position in the chain: reads the per-sample errors that
`harness eval-keyposes --out FILE` writes and prints, for each chain index (the i-th sample
of each episode, in time order; recorded observations only), the median position and
rotation errors, the gripper accuracy and every episode's position error in cm.

    python results/policy/long_chains/by_chain.py runs/put_cup_in_cabinet/openloop_3000.json
"""

import collections
import json
import statistics
import sys


def main(path: str) -> None:
    errors = json.load(open(path))["keypose_errors"]
    episodes = collections.defaultdict(list)
    for r in errors:
        if r["view"] is None:
            episodes[r["episode"]].append(r)
    by_index = collections.defaultdict(list)
    for rows in episodes.values():
        for i, r in enumerate(sorted(rows, key=lambda r: r["start"])):
            by_index[i].append(r)
    print("index  n  position cm (median)  rotation deg (median)  gripper accuracy  position cm per episode")
    for i in sorted(by_index):
        rows = by_index[i]
        pos = statistics.median(100 * r["position_error_m"] for r in rows)
        rot = statistics.median(r["rotation_error_deg"] for r in rows)
        grip = sum(r["gripper_correct"] for r in rows) / len(rows)
        each = " ".join(f"{100 * r['position_error_m']:.0f}" for r in rows)
        print(f"{i:5d} {len(rows):2d} {pos:21.1f} {rot:22.1f} {grip:17.2f}  {each}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
