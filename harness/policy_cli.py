"""`harness train`, `harness eval-keyposes` and `harness bench policy`: the Rust policy
(policy/, module `chained_policy`) driven from the command line."""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import numpy as np

from harness import control
from harness.training import apply_override, demo_folders


def error_summary(errors: list[dict]) -> dict:
    pos = np.array([e["position_error_m"] for e in errors]) * 100.0
    rot = np.array([e["rotation_error_deg"] for e in errors])
    return {
        "samples": len(errors),
        "episodes": len({e["episode"] for e in errors}),
        "position_error_cm_median": round(float(np.median(pos)), 3),
        "position_error_cm_p90": round(float(np.percentile(pos, 90)), 3),
        "rotation_error_deg_median": round(float(np.median(rot)), 2),
        "gripper_accuracy": round(float(np.mean([e["gripper_correct"] for e in errors])), 4),
        "position_error_cm_median_by_keypose": by_keypose(errors, pos),
        **stage_summary(errors),
    }


def by_keypose(errors: list[dict], pos_cm: np.ndarray) -> list[float]:
    """The median position error (cm) of each episode's 1st, 2nd, ... keypose (the rank of
    a sample's start step among its episode's; a keyframe's views share its rank): which
    keypose of the chain a head loses, e.g. push_button's 2nd, the first the images must
    place (its 1st is the grip at the start pose)."""
    starts: dict[str, list[int]] = {}
    for e in errors:
        starts.setdefault(e["episode"], []).append(e["start"])
    rank = {ep: {s: i for i, s in enumerate(sorted(set(v)))} for ep, v in starts.items()}
    ranks = np.array([rank[e["episode"]][e["start"]] for e in errors])
    return [round(float(np.median(pos_cm[ranks == r])), 3) for r in range(int(ranks.max()) + 1)] if len(errors) else []


def stage_summary(errors: list[dict]) -> dict:
    """Per ghost stage, the median distance of its best point from the target, over all
    keyposes and over each episode's first (from the start state, where only the images
    can place the target: the proprio is the same in every episode)."""
    stages = [e["stage_position_errors_m"] for e in errors if e.get("stage_position_errors_m")]
    if not stages:
        return {}
    first = [e["stage_position_errors_m"] for e in errors if e.get("stage_position_errors_m") and e["start"] == 0]
    med = lambda rows: [round(float(v), 3) for v in np.median(np.array(rows) * 100.0, axis=0)]  # noqa: E731
    return {"stage_position_error_cm_median": med(stages), "first_keypose_stage_position_error_cm_median": med(first) if first else None}


# The executor's speed check (harness.evaluate.check_segment_speed) as a turn between
# consecutive waypoints: the Panda's rotation speed limit at the waypoint rate (14.3 degrees).
MAX_TURN_PER_WAYPOINT_DEG = float(np.degrees(control.TCP_ROTATION_SPEED_LIMIT / control.WAYPOINT_HZ))


def segment_summary(errors: list[dict]) -> dict:
    cm = lambda key: np.array([e[key] for e in errors]) * 100.0  # noqa: E731
    # the segments from each episode's start: the free moves, where demos recorded with
    # `--detour` have two modes (the later segments are Cartesian lines and arcs)
    first = cm("to_nearest_demo_m")[np.array([e["start"] for e in errors]) == 0]
    out = {
        "segment_end_to_keypose_cm_median": round(float(np.median(cm("end_to_keypose_m"))), 3),
        "segment_end_to_keypose_cm_p90": round(float(np.percentile(cm("end_to_keypose_m"), 90)), 3),
        "segment_to_own_demo_cm_mean": round(float(np.mean(cm("to_own_demo_m"))), 3),
        "segment_to_nearest_demo_cm_mean": round(float(np.mean(cm("to_nearest_demo_m"))), 3),
        "first_segment_to_nearest_demo_cm_mean": round(float(np.mean(first)), 3) if len(first) else None,
        # is it a path? the longest waypoint step, and path length over the demo segment's
        "segment_max_step_cm_median": round(float(np.median(cm("max_step_m"))), 3),
        "segment_path_length_ratio_median": round(float(np.median([e["path_length_ratio"] for e in errors])), 3),
    }
    # how fast it turns: the largest turn between waypoints, beside its demo segment's; the
    # share of segments the executor's speed check refuses on it; and the share whose largest
    # turn is the step off the start or onto the end (the waypoints inpainting holds)
    turn = np.array([e["max_turn_deg"] for e in errors])
    out.update({
        "segment_max_turn_deg_median": round(float(np.median(turn)), 3),
        "demo_segment_max_turn_deg_median": round(float(np.median([e["demo_max_turn_deg"] for e in errors])), 3),
        "segment_turn_over_limit_share": round(float(np.mean(turn > MAX_TURN_PER_WAYPOINT_DEG)), 3),
        "segment_max_turn_at_ends_share": round(float(np.mean([e["max_turn_at_ends"] for e in errors])), 3),
    })
    return out


def train(args) -> int:
    import chained_policy as cp
    from tqdm import tqdm

    from harness.provenance import git_commit
    from tasks import registry

    if args.task not in registry.TASKS:
        print(f"error: unknown task {args.task!r}; the suite has {', '.join(sorted(registry.TASKS))}", file=sys.stderr)
        return 2
    try:
        folders = demo_folders(args.task, args.demos)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg = cp.default_config(args.preset, args.method)
    if args.steps is not None:
        cfg["training"]["steps"] = args.steps
    if args.seed is not None:
        cfg["training"]["seed"] = args.seed
    if args.backbone_weights:
        cfg["backbone"]["weights"] = str(Path(args.backbone_weights).resolve())
    try:
        for item in args.set or []:
            apply_override(cfg, item)
        cp.validate_config(cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    steps = cfg["training"]["steps"]
    bar = tqdm(total=steps, desc=f"train {args.task} {args.method} ({args.preset})", unit="step", disable=args.json, file=sys.stderr)

    def progress(p: dict) -> None:
        bar.n = p["step"]
        bar.set_postfix(loss=f"{p['losses']['total']:.3f}", refresh=False)
        bar.refresh()

    try:
        summary = cp.train(cfg, [str(f) for f in folders], str(out), progress=progress, resume=not args.no_resume,
                           commit=git_commit(), init_from=args.init_from)
    except cp.TrainingDiverged as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (ValueError, OSError) as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    bar.close()
    summary.update({"task": args.task, "method": args.method, "preset": args.preset})
    if args.valid_demos:
        summary["validation"], raw = open_loop_summary(str(out), [str(Path(d)) for d in args.valid_demos])
        (out / "keypose_errors_valid.json").write_text(json.dumps(raw["keypose"], indent=1))
        if raw["segment"] is not None:
            (out / "segment_errors_valid.json").write_text(json.dumps(raw["segment"], indent=1))
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"trained {summary['steps_done']} steps on {summary['samples']} samples from {summary['episodes']} episodes "
              f"in {summary['seconds']:.0f} s (resumed from step {summary['resumed_from']}); checkpoint: {out}")
        print("last losses: " + ", ".join(f"{k} {v:.4f}" for k, v in summary["last_losses"].items()))
        if "validation" in summary:
            print("validation: " + describe_open_loop(summary["validation"]))
    return 0


def open_loop_summary(checkpoint: str, demos: list[str], ghost_points=None, sampling_steps=None,
                      blend_ends: bool = False) -> tuple[dict, dict]:
    """Keypose (and segment) error summary of a checkpoint on demo samples, and the raw
    per-sample errors, from one prediction pass (segments by DDIM in `sampling_steps` steps
    when given; bent to their held ends with `blend_ends`)."""
    import chained_policy as cp

    raw = cp.open_loop_errors(checkpoint, demos, ghost_points=ghost_points, sampling_steps=sampling_steps,
                              blend_ends=blend_ends)
    recorded = [e for e in raw["keypose"] if e["view"] is None]
    views = [e for e in raw["keypose"] if e["view"] is not None]
    s = error_summary(recorded)
    if views:  # keyframe views (perturbed states, harness demos record --keyframe-views): robustness, apart
        s["keyframe_views"] = error_summary(views)
    if raw["segment"] is not None:
        s.update(segment_summary(raw["segment"]))
    return s, raw


def describe_open_loop(s: dict) -> str:
    text = (f"{s['samples']} keyposes of {s['episodes']} episodes: position error median {s['position_error_cm_median']:.2f} cm, "
            f"p90 {s['position_error_cm_p90']:.2f} cm; rotation median {s['rotation_error_deg_median']:.1f} deg; "
            f"gripper accuracy {s['gripper_accuracy']:.2f}")
    if s.get("stage_position_error_cm_median"):
        text += "\nbest ghost point of stages 1/2/3 from the target, median: " + " / ".join(f"{v:.2f}" for v in s["stage_position_error_cm_median"]) + " cm"
        if s.get("first_keypose_stage_position_error_cm_median"):
            text += "; each episode's first keypose: " + " / ".join(f"{v:.2f}" for v in s["first_keypose_stage_position_error_cm_median"]) + " cm"
    if "keyframe_views" in s:
        v = s["keyframe_views"]
        text += (f"\nkeyframe views ({v['samples']} perturbed states): position error median {v['position_error_cm_median']:.2f} cm, "
                 f"p90 {v['position_error_cm_p90']:.2f} cm; rotation median {v['rotation_error_deg_median']:.1f} deg; "
                 f"gripper accuracy {v['gripper_accuracy']:.2f}")
    if "segment_to_nearest_demo_cm_mean" in s:
        text += (f"\nsegments: end to keypose median {s['segment_end_to_keypose_cm_median']:.2f} cm (p90 "
                 f"{s['segment_end_to_keypose_cm_p90']:.2f}); mean distance to the nearest demo segment "
                 f"{s['segment_to_nearest_demo_cm_mean']:.2f} cm, to its own {s['segment_to_own_demo_cm_mean']:.2f} cm"
                 + (f"; first segments (free moves) to the nearest demo {s['first_segment_to_nearest_demo_cm_mean']:.2f} cm"
                    if s.get("first_segment_to_nearest_demo_cm_mean") is not None else "")
                 + f"\nsegment shape: longest waypoint step median {s['segment_max_step_cm_median']:.2f} cm; path length "
                 f"{s['segment_path_length_ratio_median']:.2f}x its demo segment's (median); largest turn between waypoints "
                 f"median {s['segment_max_turn_deg_median']:.1f} deg (its demo's {s['demo_segment_max_turn_deg_median']:.1f}), "
                 f"over the speed limit in {100 * s['segment_turn_over_limit_share']:.0f}%, at a held end in "
                 f"{100 * s['segment_max_turn_at_ends_share']:.0f}%")
    return text


def eval_keyposes(args) -> int:
    """Open-loop errors on demo samples: keyposes, and segments for methods that have them."""
    try:
        s, raw = open_loop_summary(args.checkpoint, args.demos, ghost_points=args.ghost_points, sampling_steps=args.sampling_steps,
                                   blend_ends=args.blend_ends)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    s.update({"checkpoint": args.checkpoint, "method": raw["method"], "demos": args.demos})
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": s, "keypose_errors": raw["keypose"], "segment_errors": raw["segment"]}, indent=1))
    if args.json:
        print(json.dumps(s))
    else:
        print(f"{raw['method']}: " + describe_open_loop(s))
    return 0


def synthetic_observation(cameras: int, size: int, seed: int = 0) -> dict:
    """A table-top-like observation: cameras 1 m away looking at a plane, random colours.
    Latency does not depend on the content, only on shapes and valid-depth coverage."""
    rng = np.random.default_rng(seed)
    f = size / 2.0  # 90 degree field of view
    k = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], dtype=np.float64)
    c2w = []
    for c in range(cameras):
        t = np.eye(4)
        t[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down -z (OpenCV camera frame)
        t[:3, 3] = [0.3 * c - 0.3, 0.0, 1.0]
        c2w.append(t)
    mask = np.zeros(32, dtype=bool)
    mask[:8] = True
    return {
        "images": rng.integers(0, 256, (cameras, size, size, 3), dtype=np.uint8),
        "depth": (1.0 + 0.05 * rng.random((cameras, size, size))).astype(np.float32),
        "intrinsics": np.stack([k] * cameras),
        "camera_to_world": np.stack(c2w),
        "proprio": np.array([0.0, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0, 1.0]),
        "instruction_tokens": rng.standard_normal((32, 384)).astype(np.float32),
        "instruction_mask": mask,
    }


def bench_policy(args) -> int:
    import chained_policy as cp
    import torch

    from harness.provenance import machine

    if args.checkpoint:
        if args.set:
            raise SystemExit("error: --set changes an untrained network's config; a checkpoint's is its own")
        policy = cp.Policy.load(args.checkpoint)
        preset = policy.meta["config"]["preset"]
        source = args.checkpoint
    else:
        preset = args.preset
        cfg = cp.default_config(preset, args.method)
        try:
            for item in args.set or []:
                apply_override(cfg, item)
            cp.validate_config(cfg)
        except ValueError as e:
            raise SystemExit(f"error: {e}")
        policy = cp.Policy.untrained(cfg, [-0.3, -0.4, 0.0], [0.4, 0.4, 0.7])
        source = "untrained"
    if args.ghost_points:
        policy.ghost_points = args.ghost_points
    if args.sampling_steps is not None:
        try:
            policy.sampling_steps = args.sampling_steps
        except ValueError as e:
            raise SystemExit(f"error: --sampling-steps {args.sampling_steps}: {e}")
    obs = synthetic_observation(len(policy.cameras), policy.image_size)
    policy.act(obs)  # warm-up: first-call allocations and kernel selection
    runs = []
    for _ in range(args.repeats):
        runs.append(policy.act(obs)["timings"])
    parts = list(runs[0].keys())
    median = {k: statistics.median(r[k] for r in runs) for k in parts}
    result = {
        "preset": preset,
        "method": policy.meta["config"]["method"],
        "source": source,
        "cameras": len(policy.cameras),
        "image_size": policy.image_size,
        "ghost_points": policy.ghost_points,
        "sampling_steps": policy.sampling_steps,
        "backbone": policy.meta["config"]["backbone"]["kind"],
        "overrides": args.set or [],
        "repeats": args.repeats,
        "torch_threads": torch.get_num_threads(),
        "median_s": {k: round(v, 5) for k, v in median.items()},
        "machine": machine(),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['method']} latency per macro step, {preset} preset ({source}), {result['cameras']} cameras at "
              f"{policy.image_size}x{policy.image_size}, ghost points {policy.ghost_points}, median of {args.repeats} "
              f"on {result['machine']} ({result['torch_threads']} torch threads):")
        for k, v in median.items():
            print(f"  {k:<18} {v * 1000:9.1f} ms")
    return 0


def plot_training(args) -> int:
    """Loss curves of a checkpoint's train_log.jsonl as a PNG (one line per loss term)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = Path(args.checkpoint) / "train_log.jsonl"
    if not log.exists():
        print(f"error: {log} not found; is {args.checkpoint} a checkpoint folder written by harness train?", file=sys.stderr)
        return 2
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    rows = list({r["step"]: r for r in rows}.values())  # a resumed run may log a step twice
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    for name in rows[0]["losses"]:
        ax.plot(steps, [r["losses"][name] for r in rows], label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(args.title or f"training losses: {args.checkpoint}")
    out = Path(args.out or Path(args.checkpoint) / "losses.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(out)
    return 0


def main(args) -> int:
    if args.command == "plot-training":
        return plot_training(args)
    if args.command == "train":
        return train(args)
    if args.command == "eval-keyposes":
        return eval_keyposes(args)
    if args.command == "bench":
        return bench_policy(args)
    raise AssertionError(args.command)
