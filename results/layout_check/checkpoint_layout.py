"""Checkpoint format 2 (policy/src/checkpoint.rs) against format 1: what a build of
chained_policy computes, written as JSON, so two builds can be compared.

    python results/layout_check/checkpoint_layout.py OUT.json [CHECKPOINT ...]

For every preset x learned method: an untrained policy (its seeded initialisation; format 2
builds openloop_diffusion without a keypose head but draws the same numbers first) acting on
one recorded demo observation after `reseed(0)`. For every CHECKPOINT folder (format 1 ones
written by an older build): the same, loaded. Run once with each build (the older one
installed in .venv, the newer one first on PYTHONPATH) and diff the two files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

import chained_policy as cp

DEMOS = Path("runs/benchmark/lead/demos")


def observation(sample: dict, cameras: list[str]) -> dict:
    idx = [sample["cameras"].index(c) for c in cameras]
    keys = ("images", "depth", "intrinsics", "camera_to_world")
    return {**{k: sample[k][idx] for k in keys}, "proprio": sample["proprio"],
            "instruction_tokens": sample["instruction_tokens"], "instruction_mask": sample["instruction_mask"]}


def action(policy, sample: dict) -> dict:
    policy.reseed(0)
    a = policy.act(observation(sample, policy.cameras))
    return {k: None if v is None else np.asarray(v).tolist() for k, v in a.items() if k in ("position", "quaternion", "gripper", "segment")}


def main() -> None:
    out, checkpoints = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
    samples = {}

    def sample_of(task: str) -> dict:
        if task not in samples:
            samples[task] = cp.read_dataset(str(next(iter(sorted((DEMOS / task).glob("*.mcap")))).parent))[0]
        return samples[task]

    result = {"build": cp.__file__}
    s = sample_of("close_door")
    lo, hi = np.asarray(s["proprio"][:3]) - 0.3, np.asarray(s["proprio"][:3]) + 0.3
    for preset in cp.PRESETS:
        for method in cp.METHODS:
            cfg = cp.default_config(preset, method)
            if cfg["image_size"] != s["images"].shape[1]:
                continue  # the demos' image size: only presets that read these recordings
            result[f"untrained {preset} {method}"] = action(cp.Policy.untrained(cfg, lo.tolist(), hi.tolist()), s)
    for ckpt in checkpoints:
        task = ckpt.parts[ckpt.parts.index("checkpoints") + 1]
        result[f"checkpoint {ckpt}"] = action(cp.Policy.load(str(ckpt)), sample_of(task))
    out.write_text(json.dumps(result, indent=1, sort_keys=True))
    print(f"{out}: {len(result) - 1} actions")


if __name__ == "__main__":
    main()
