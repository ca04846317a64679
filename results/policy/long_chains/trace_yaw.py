"""The hand's yaw in a closed-loop trace (`harness eval --trace DIR --trace-demos DEMOS`), per macro step: the
keypose the head predicted from the live observation, the one it predicts from the recorded observation of the same
macro step, and the demo's keypose there. For a top-down hand, the yaw is the direction of the tool's y axis (the
fingers' closing direction) in the table plane, in degrees modulo 180 (the two fingers are alike).

    python results/policy/long_chains/trace_yaw.py runs/wipe_desk/trace_lead --macro-steps 3

wipe_desk's sponge lies at a yaw drawn in +-30 deg (tasks/wipe_desk.py) and the expert's grasp follows it: a head
that has learned the grasp tracks the demo's column; one that has not stays at one value whatever the scene."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def tool_yaw_deg(keypose) -> float:
    """Yaw (degrees, 0-180) of the tool's y axis of a keypose [x, y, z, qw, qx, qy, qz, ...]."""
    from harness.control import quat_wxyz_to_rotation

    y = quat_wxyz_to_rotation(keypose[3:7]).apply([0.0, 1.0, 0.0])
    return float(np.degrees(np.arctan2(y[1], y[0])) % 180.0)


def yaw_cell(keypose) -> str:
    return "-" if keypose is None else f"{tool_yaw_deg(keypose):.0f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace_dir", help="a folder of harness eval --trace files (*.jsonl)")
    p.add_argument("--macro-steps", type=int, default=4, help="the first N macro steps of each episode")
    args = p.parse_args()
    files = sorted(Path(args.trace_dir).glob("*.jsonl"))
    if not files:
        raise SystemExit(f"error: no trace files (*.jsonl) in {args.trace_dir}; write them with harness eval --trace DIR")
    print("episode | macro step: yaw live / from the recorded observation / demo (deg, mod 180)")
    for f in files:
        cells = []
        for line in f.read_text().splitlines()[: args.macro_steps]:
            row = json.loads(line)
            rec = row.get("recorded") or {}
            from_rec = (rec.get("prediction_on_recorded_observation") or {}).get("keypose")
            cells.append(f"{row['macro_step']}: {yaw_cell(row['keypose'])} / {yaw_cell(from_rec)} / {yaw_cell(rec.get('keypose'))}")
        print(f"{f.stem} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
