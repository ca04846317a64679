"""`harness bench train`: training steps per second and where one step's time goes, on
real demo samples, and the same speed measured side by side against another build of the
policy module (`--against DIR`, e.g. the starting commit of a change).

The split comes from `chained_policy.bench_train` (laps around each part of a step, the
backward pass run part by part through detached copies of the encoder's outputs). The
side-by-side speed uses only `chained_policy.train`, which every build has: a fresh
process per measurement, `training.log_every = 1`, and the steps between the end of the
warm-up and the last timed step, so the checkpoint written at the end is not counted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

DEFAULT_TASK = "open_fridge"
RECORDED_DEMOS = Path("runs/bench/demos")

# A fresh interpreter per speed measurement: PYTHONPATH picks which chained_policy build.
_PROBE = r"""
import json, sys, tempfile, time
import torch
args = json.loads(sys.argv[1])
if args["threads"]:
    torch.set_num_threads(args["threads"])
import chained_policy as cp
cfg = cp.default_config(args["preset"], args["method"])
cfg["training"].update(args["training"])
if cfg.get("diffuser"):
    cfg["diffuser"]["keypose_steps"] = 0  # joint steps from the first, as after --init-from
for key, value in args["overrides"].items():
    node = cfg
    *path, last = key.split(".")
    for k in path:
        node = node[k]
    node[last] = value
stamps = {}
def progress(p):
    stamps[p["step"]] = time.perf_counter()
with tempfile.TemporaryDirectory() as out:
    cp.train(cfg, args["demos"], out, progress=progress, resume=False)
first, last = args["warmup"], args["warmup"] + args["steps"]
seconds = stamps[last] - stamps[first]
print(json.dumps({"module": cp.__file__, "steps": args["steps"], "seconds": seconds,
                  "steps_per_s": args["steps"] / seconds, "threads": torch.get_num_threads()}))
"""


def bench_demos(task: str, demos: list[str] | None, episodes: int = 2) -> list[str]:
    """The demo folders to train on: the given ones, demos/TASK, or a few recorded now."""
    if demos:
        from harness.training import demo_folders

        return [str(f) for f in demo_folders(task, demos)]
    default = Path("demos") / task
    if default.is_dir() and any(default.glob("*.mcap")):
        return [str(default)]
    out = RECORDED_DEMOS / task
    if len(list(out.glob("*.mcap"))) < episodes:
        from harness import demos as demo_recorder

        print(f"no demos of {task} given: recording {episodes} into {out}", file=sys.stderr)
        demo_recorder.record(task, episodes, out, progress=False)
    return [str(out)]


def config_for(preset: str, method: str, batch_size: int | None, overrides: dict) -> dict:
    import chained_policy as cp

    from harness.training import apply_override

    cfg = cp.default_config(preset, method)
    if batch_size is not None:
        cfg["training"]["batch_size"] = batch_size
    for key, value in overrides.items():
        apply_override(cfg, f"{key}={json.dumps(value)}")
    return cp.validate_config(cfg)


def speed_of(module_dir: str | None, preset: str, method: str, demos: list[str], steps: int, warmup: int,
             threads: int | None, batch_size: int | None, overrides: dict) -> dict:
    """Steps/s of `chained_policy.train` in a fresh process, importing the build in
    `module_dir` (None: this checkout's)."""
    training = {"steps": warmup + steps + 1, "log_every": 1, "checkpoint_every": 10**9}
    if batch_size is not None:
        training["batch_size"] = batch_size
    args = {"preset": preset, "method": method, "demos": [str(Path(d).resolve()) for d in demos], "steps": steps,
            "warmup": warmup, "threads": threads, "training": training, "overrides": overrides}
    env = dict(os.environ)
    if module_dir:
        env["PYTHONPATH"] = str(Path(module_dir).resolve()) + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as cwd:  # no checkout on sys.path but the chosen build
        r = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(args)], capture_output=True, text=True, cwd=cwd, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"speed probe of {module_dir or 'this checkout'} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def parse_overrides(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. training.precision=bf16")
        key, raw = item.split("=", 1)
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def main(args) -> int:
    import chained_policy as cp

    from harness.provenance import git_commit, machine

    try:
        overrides = parse_overrides(args.set)
        cfg = config_for(args.preset, args.method, args.batch_size, overrides)
        demos = bench_demos(args.task, args.demos)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:  # demo_folders: its message says what to record
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        r = cp.bench_train(cfg, demos, steps=args.steps, warmup=args.warmup, split_steps=args.split_steps, threads=args.threads)
    except (ValueError, OSError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = {
        "preset": args.preset, "method": args.method, "demos": demos, "samples": r["samples"],
        "batch_size": cfg["training"]["batch_size"], "image_size": cfg["image_size"], "cameras": len(cfg["cameras"]),
        "threads": r["threads"], "overrides": overrides, "steps": r["steps"], "steps_per_s": round(r["steps_per_s"], 4),
        "seconds_per_step": round(1.0 / r["steps_per_s"], 4), "split_steps": r["split_steps"],
        "split_ms": {part: round(s * 1000.0, 2) for part, s in r["split_s"]}, "last_losses": r["last_losses"],
        "commit": git_commit(), "machine": machine(),
    }
    if r.get("denoiser_set_s") is not None:  # training.denoiser_only: its inputs computed once, before the steps
        result["denoiser_set_s"] = round(r["denoiser_set_s"], 2)
    if args.against:
        rounds = []
        for _ in range(args.rounds):  # alternate the two builds so drift hits both alike
            mine = speed_of(None, args.preset, args.method, demos, args.steps, args.warmup, args.threads, args.batch_size, overrides)
            theirs = speed_of(args.against, args.preset, args.method, demos, args.steps, args.warmup, args.threads,
                              args.batch_size, args.against_set and parse_overrides(args.against_set) or {})
            rounds.append({"this": mine["steps_per_s"], "against": theirs["steps_per_s"]})
        best = lambda key: max(x[key] for x in rounds)  # noqa: E731 - the least disturbed round
        result["side_by_side"] = {"against": args.against, "rounds": rounds, "this_steps_per_s": round(best("this"), 4),
                                  "against_steps_per_s": round(best("against"), 4),
                                  "speedup": round(best("this") / best("against"), 2)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{args.method} training, {args.preset} preset: batch {result['batch_size']}, {result['cameras']} cameras at "
          f"{result['image_size']}x{result['image_size']}, {r['samples']} samples, {result['threads']} threads, "
          f"{result['machine']}")
    print(f"  {result['steps_per_s']:.3f} steps/s ({result['seconds_per_step'] * 1000:.0f} ms per step, "
          f"{args.steps} steps after {args.warmup} warm-up)")
    if "denoiser_set_s" in result:
        print(f"  before the first step: the denoiser's inputs of every sample computed once in {result['denoiser_set_s']:.1f} s")
    total = sum(result["split_ms"].values())
    print(f"  one step, part by part (median of {args.split_steps}, backward split; sum {total:.0f} ms):")
    for part, ms in result["split_ms"].items():
        print(f"    {part:<46} {ms:9.1f} ms  {100 * ms / total:5.1f}%")
    if args.against:
        s = result["side_by_side"]
        print(f"  side by side ({args.rounds} alternating rounds, best of each): this checkout {s['this_steps_per_s']:.3f} "
              f"steps/s, {args.against} {s['against_steps_per_s']:.3f} steps/s: {s['speedup']:.2f}x")
    return 0
