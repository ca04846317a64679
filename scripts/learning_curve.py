"""Closed-loop success against training steps, for one task, method and demo set (issue 16).

Trains one checkpoint folder step by step (`harness train` resumes it and only
`training.steps` changes, the learning rate is constant), keeps a copy of the checkpoint at
every requested step count, and evaluates each copy in closed loop on the given seed ranges
(`harness eval`, rows in one results store, so a rerun skips what is done: the whole curve is
resumable). Writes OUT/curve.csv (one row per step count and split) and OUT/curve.png.

Splits name seed ranges: `train` (the demos' own seeds: "does it solve the scenes it learned
from?"), `valid` (registry.VALID_SEED_START: the checkpoint rule reads only these), `test`
(registry.TEST_SEED_START: reported, never used to choose). With `--valid-demos` (demos
recorded on validation seeds, e.g. with keyframe views) each checkpoint's open-loop keypose
errors on them are added to its rows (`harness eval-keyposes`). The checkpoint rule: the
step count with the most validation successes; on ties, the lowest open-loop position error
median of the keyposes on the validation demos (when given), then the lowest mean distance of
the segments to their demo's (methods with a denoiser: under a frozen head the keypose errors
are equal at every step); then the earliest (`best` in the CSV).

    python scripts/learning_curve.py --task open_fridge --method act3d_planner \\
        --demos demos/open_fridge_p20 --steps 1000 2000 3000 --out runs/curves/p20 \\
        --split train:0:10 --split valid:500000:10
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

HARNESS = [sys.executable, "-m", "harness.cli"]


def run_json(args: list[str], log: Path) -> dict:
    """One harness command with --json; its stderr appended to `log`; its JSON reply."""
    with open(log, "a") as err:
        err.write(f"\n$ harness {' '.join(args)}\n")
        err.flush()
        r = subprocess.run(HARNESS + args + ["--json"], stdout=subprocess.PIPE, stderr=err, text=True)
    if r.returncode != 0:
        raise SystemExit(f"harness {' '.join(args)} failed (exit {r.returncode}); see {log}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def parse_split(text: str) -> tuple[str, int, int]:
    try:
        name, start, n = text.split(":")
        return name, int(start), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--split {text!r}: expected NAME:SEED_START:EPISODES, e.g. valid:500000:10")


def checkpoint_rule(valid_rows: list[dict]) -> int | None:
    """The step count with the most validation successes; on ties the lowest open-loop keypose
    position error median on the validation demos, then (a denoiser trained under a frozen head
    has the same keypose errors at every step) the lowest mean distance of its segments to their
    own demo's, then the earliest. None without validation rows."""
    if not valid_rows:
        return None
    return max(valid_rows, key=lambda r: (r["successes"], -r.get("valid_pos_cm_median", 0.0),
                                          -r.get("valid_segment_to_own_demo_cm_mean", 0.0), -r["steps"]))["steps"]


def recipe_overrides(spec_path: str | None, task: str, method: str) -> list[str]:
    """The spec's config overrides for `method`'s training on `task` (train_overrides,
    method_overrides, task_overrides: what its sweep trains with), as --set items."""
    if spec_path is None:
        return []
    from harness.sweep_plan import Spec

    try:
        spec = Spec.load(spec_path)
    except (OSError, ValueError) as e:
        raise SystemExit(f"--recipe {spec_path}: {e}")
    return [f"{key}={json.dumps(value)}" for key, value in spec.overrides_for(task, method).items()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--method", required=True)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--demos", nargs="+", required=True)
    p.add_argument("--steps", type=int, nargs="+", required=True, help="step counts to evaluate, increasing")
    p.add_argument("--out", required=True)
    p.add_argument("--split", type=parse_split, action="append", required=True, help="NAME:SEED_START:EPISODES")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--init-from", default=None, help="keypose checkpoint the training starts from (harness train --init-from)")
    p.add_argument("--recipe", default=None, metavar="SPEC",
                   help="a sweep spec (e.g. benchmarks/lead.toml) whose config overrides for this task and method "
                        "the training takes, as the spec's sweep does (before any --set)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (harness train --set)")
    p.add_argument("--valid-demos", nargs="+", default=None,
                   help="demos on validation seeds: open-loop keypose errors per checkpoint, the rule's tie-break")
    args = p.parse_args(argv)
    overrides = recipe_overrides(args.recipe, args.task, args.method) + args.set
    steps = sorted(set(args.steps))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log, store, folder = out / "log.txt", out / "results.sqlite", out / "train"
    train_s = {}
    rows = []
    for n in steps:
        snap = out / f"step_{n}"
        if not (snap / "config.json").exists():
            t = time.perf_counter()
            cmd = ["train", "--task", args.task, "--method", args.method, "--preset", args.preset, "--out", str(folder),
                   "--steps", str(n), "--demos", *args.demos]
            if args.init_from:
                cmd += ["--init-from", args.init_from]
            for s in overrides:
                cmd += ["--set", s]
            run_json(cmd, log)
            train_s[n] = time.perf_counter() - t
            tmp = snap.with_name(snap.name + ".partial")
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(folder, tmp)
            tmp.rename(snap)
        open_loop = {}
        if args.valid_demos:
            e = run_json(["eval-keyposes", "--checkpoint", str(snap), "--demos", *args.valid_demos], log)
            open_loop = {"valid_pos_cm_median": e["position_error_cm_median"], "valid_pos_cm_p90": e["position_error_cm_p90"],
                         "valid_rot_deg_median": e["rotation_error_deg_median"], "valid_gripper_accuracy": e["gripper_accuracy"]}
            for k in ("segment_to_own_demo_cm_mean", "segment_max_step_cm_median", "segment_path_length_ratio_median",
                      "segment_max_turn_deg_median", "segment_turn_over_limit_share", "segment_max_turn_at_ends_share"):
                if k in e:  # methods with a denoiser: the shape of its segments on the validation demos
                    open_loop[f"valid_{k}"] = e[k]
            if "keyframe_views" in e:
                v = e["keyframe_views"]
                open_loop.update({"valid_views_pos_cm_median": v["position_error_cm_median"],
                                  "valid_views_rot_deg_median": v["rotation_error_deg_median"],
                                  "valid_views_gripper_accuracy": v["gripper_accuracy"]})
        for name, start, episodes in args.split:
            s = run_json(["eval", "--task", args.task, "--method", args.method, "--checkpoint", str(snap),
                          "--episodes", str(episodes), "--seed-start", str(start), "--results", str(store),
                          "--workers", str(args.workers)], log)
            rows.append({"steps": n, "split": name, "seed_start": start, "episodes": s["episodes"], "successes": s["successes"],
                         "success_rate": s["success_rate"], "wilson_lo": s["wilson_95"][0], "wilson_hi": s["wilson_95"][1],
                         "failures": json.dumps(s["failures"]), "checkpoint_hash": s["checkpoint_hash"],
                         "train_seconds_this_call": round(train_s.get(n, 0.0), 1), **open_loop})
            print(f"{args.method} {n} steps, {name}: {s['successes']}/{s['episodes']} {s['failures']}", flush=True)
    valid = [r for r in rows if r["split"] == "valid"]
    best = checkpoint_rule(valid)
    for r in rows:
        r["best"] = int(r["steps"] == best)
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, out / "curve.png", f"{args.task} {args.method} ({', '.join(args.demos)})")
    print(f"checkpoint rule (most validation successes, then the lowest open-loop validation error of the keyposes, then "
          f"of the segments, then the earliest): "
          f"{best} steps; {out / 'curve.csv'}")
    return 0


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for split in dict.fromkeys(r["split"] for r in rows):
        rs = [r for r in rows if r["split"] == split]
        x = [r["steps"] for r in rs]
        y = [r["success_rate"] for r in rs]
        err = [[y_ - r["wilson_lo"] for y_, r in zip(y, rs)], [r["wilson_hi"] - y_ for y_, r in zip(y, rs)]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"{split} seeds (n={rs[0]['episodes']})")
    ax.set_xlabel("training steps")
    ax.set_ylabel("closed-loop success (Wilson 95%)")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
