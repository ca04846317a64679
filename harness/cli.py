"""The `harness` command line (ARCHITECTURE.md, "The command line")."""

from __future__ import annotations

import argparse
import sys

from harness.methods import EVAL_METHODS, LEARNED_METHODS, PRESETS


def _add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _add_sampling_steps(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sampling-steps", type=int, default=None, metavar="N",
                   help="sample segments with N deterministic DDIM steps instead of DDPM's K (same weights)")


def _add_blend_ends(p: argparse.ArgumentParser) -> None:
    p.add_argument("--blend-ends", action="store_true",
                   help="bend sampled segments to their held ends instead of jumping onto them (diffuser.blend_ends; same weights)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="harness", description="ChainedDiffuser benchmark harness")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("doctor", help="check renderer, physics, planner, policy module, text encoder")
    p.add_argument("--only", nargs="+", metavar="COMPONENT", help="check only these components")
    _add_json(p)

    t = sub.add_parser("tasks", help="the task suite").add_subparsers(dest="tasks_command", required=True)
    p = t.add_parser("list", help="every task with its variations and group")
    _add_json(p)
    p = t.add_parser("check", help="run the scripted expert on N seeds and report its success")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default: the test range)")
    p.add_argument("--variation", type=int, default=None, help="only this variation (default: cycle through all)")
    p.add_argument("--render-out", default=None, help="write first/last frame PNGs of the first episode here")
    _add_json(p)
    p = t.add_parser("table", help="expert check of every built task, as a Markdown table")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed-start", type=int, default=None)
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks (default: every built task)")
    p.add_argument("--out", required=True, help="Markdown file to write; the raw summaries go beside it as JSON")
    p.add_argument("--title", default="Scripted expert success per task")
    _add_json(p)
    d = sub.add_parser("demos", help="expert demonstrations as MCAP episode files").add_subparsers(dest="demos_command", required=True)
    p = d.add_parser("record", help="record scripted-expert episodes (successful ones are written)")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default: the training range)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--all-frames", action="store_true", help="camera images at every control step, not only keyframes")
    p.add_argument("--resolution", type=int, default=None)
    p.add_argument("--detour", type=float, default=0.0, metavar="M",
                   help="two-mode demos: free moves pass M metres to one side of their midpoint (default 0: off)")
    p.add_argument("--detour-sign", type=int, choices=(-1, 1), default=None,
                   help="the detour's side: +1 over the straight line, -1 under it (default: drawn from each seed)")
    p.add_argument("--posture-noise", type=float, default=0.0, metavar="RAD",
                   help="DART-style: each planned move's IK starts from the arm joints plus Gaussian noise of this "
                        "std (rad), reaching the same hand pose in other arm postures (default 0: off)")
    p.add_argument("--pose-noise", type=float, nargs=2, default=(0.0, 0.0), metavar=("M", "DEG"),
                   help="DART-style: each planned move's goal displaced by Gaussian noise of this std (m per axis, "
                        "degrees of rotation); the expert's next segments correct it (default 0 0: off)")
    p.add_argument("--keyframe-views", type=int, default=0, metavar="N",
                   help="N extra observations per free keyframe (gripper open) of the arm set to a perturbed hand pose, "
                        "labelled with that keyframe's next keypose (keypose samples only; default 0: off)")
    p.add_argument("--held-views", type=int, default=0, metavar="N",
                   help="N extra observations per held keyframe (gripper closed) of the arm in another posture, the "
                        "hand moved by a quarter of --view-noise, labelled like --keyframe-views (default 0: off)")
    p.add_argument("--view-noise", type=float, nargs=3, default=(0.01, 8.0, 0.3), metavar=("M", "DEG", "RAD"),
                   help="the keyframe views' Gaussian noise: hand position (m per axis), hand rotation (degrees), "
                        "IK start posture (rad per joint) (default 0.01 8 0.3)")
    _add_json(p)
    p = d.add_parser("export-lerobot", help="a demo folder as a LeRobot dataset (format v3.0: parquet + mp4)")
    p.add_argument("demos", help="a folder of episode files (recorded with --all-frames for the camera videos)")
    p.add_argument("--out", required=True, help="a new folder for the dataset")
    p.add_argument("--no-video", action="store_true", help="the robot columns only (demos recorded at keyframes only)")
    _add_json(p)
    p = d.add_parser("inspect", help="episode key, keyframes, channels, and a contact-sheet PNG")
    p.add_argument("path")
    p.add_argument("--sheet", default=None, help="contact sheet path (default: beside the episode, .png)")
    p.add_argument("--no-sheet", action="store_true")
    _add_json(p)
    p = sub.add_parser("train", help="train a policy on a task's demos (resumable)")
    p.add_argument("--task", required=True)
    p.add_argument("--method", required=True, choices=LEARNED_METHODS)
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--out", required=True, help="checkpoint folder (a rerun resumes from its last checkpoint)")
    p.add_argument("--demos", nargs="+", default=None, help="demo folders (default: demos/TASK)")
    p.add_argument("--valid-demos", nargs="+", default=None, help="held-out demo folders: report keypose errors on them")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the preset's)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--backbone-weights", default=None, help="safetensors file loaded into the backbone slot")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. diffuser.prediction_type=sample")
    p.add_argument("--no-resume", action="store_true", help="refuse to continue a checkpoint already in --out")
    p.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                   help="start from a keypose checkpoint of the same demos (act3d_planner) and skip the keypose-only phase")
    _add_json(p)
    p = sub.add_parser("eval-keyposes", help="keypose (and segment) errors of a checkpoint on demo episodes, open loop")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--demos", nargs="+", required=True)
    p.add_argument("--ghost-points", type=int, nargs=3, default=None, metavar=("S1", "S2", "S3"))
    _add_sampling_steps(p)
    _add_blend_ends(p)
    p.add_argument("--out", default=None, help="write the per-sample errors here (JSON)")
    _add_json(p)
    p = sub.add_parser("plot-training", help="loss curves of a checkpoint as a PNG")
    p.add_argument("checkpoint")
    p.add_argument("--out", default=None, help="PNG path (default: CHECKPOINT/losses.png)")
    p.add_argument("--title", default=None)
    p = sub.add_parser("eval", help="closed-loop episodes of a policy on a task, into the results store")
    p.add_argument("--task", required=True)
    p.add_argument("--method", required=True, choices=EVAL_METHODS,
                   help="expert_keyposes: the expert's keyposes reached as act3d_planner reaches its own (its ceiling); "
                        "remote: a policy server (docs/POLICY_PROTOCOL.md) at --policy-address")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (not for --method expert or remote)")
    p.add_argument("--policy-address", default=None, metavar="HOST:PORT", help="with --method remote: the policy server")
    p.add_argument("--policy-timeout", type=float, default=None, metavar="S",
                   help="with --method remote: seconds to wait for one reply before the episode is a policy_error (default 300)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--camera-perturb", action="store_true", help="shoulder cameras turned 20-30 deg (paper Table 4)")
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default: the test range)")
    p.add_argument("--only-seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="run only these seeds of the range, each with the variation the range gives it: a sweep's "
                        "episode as it ran (e.g. to --trace it)")
    p.add_argument("--results", default="runs/results.sqlite", help="results store (SQLite, one row per episode)")
    p.add_argument("--record", default=None, metavar="DIR", help="write each rollout as MCAP + a GIF of the left shoulder camera")
    p.add_argument("--trace", default=None, metavar="DIR",
                   help="write a per-macro-step trace of each episode (predicted keypose, nearest demo keypose, live vs recorded observation) as JSONL")
    p.add_argument("--trace-demos", nargs="+", default=None, metavar="DEMOS",
                   help="demo folders the trace compares with (default: demos/TASK when it exists)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--macro-budget", type=int, default=None, help="macro steps per episode (default: the task's budget)")
    _add_blend_ends(p)
    _add_sampling_steps(p)
    _add_json(p)
    p = sub.add_parser("sweep", help="a resumable grid of demo, training and evaluation jobs (TOML spec)")
    p.add_argument("spec")
    p.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="local: a process pool (the spec's workers); ray: Ray tasks (a local Ray instance, or --address)")
    p.add_argument("--address", default=None, help="with --backend ray: a running Ray cluster (e.g. auto or HOST:6379)")
    p.add_argument("--workers", type=int, default=None, help="override the spec's workers")
    p.add_argument("--tasks", nargs="+", default=None, help="only these of the spec's tasks")
    p.add_argument("--methods", nargs="+", default=None, help="only these of the spec's methods")
    p.add_argument("--demos", type=int, default=None, metavar="N",
                   help="demos per task instead of the spec's (seeds 0..N-1); give --out too, a store holds one count")
    p.add_argument("--out", default=None, help="output folder instead of the spec's out")
    _add_json(p)
    p = sub.add_parser("report", help="success tables, paired comparisons and plots from a results store")
    p.add_argument("results")
    p.add_argument("--out", default="results")
    p.add_argument("--title", default="Benchmark results")
    p.add_argument("--label", default=None, help="a line shown in bold under the title (e.g. 'pipeline check, not results')")
    p.add_argument("--demos", default=None, help="demos per task, for the header")
    p.add_argument("--command-line", default=None, help="the command that produced the results, for the header")
    p.add_argument("--wall", default=None, help="its wall time, for the header (default: the sweep's own record of its runs)")
    _add_json(p)
    r = sub.add_parser("results", help="a results store's episode rows as CSV, to commit, and back into a store").add_subparsers(dest="results_command", required=True)
    p = r.add_parser("export", help="the store's rows (every column) as CSV: the form a table's episodes are committed in")
    p.add_argument("store", help="results store (results.sqlite)")
    p.add_argument("csv", help="CSV file to write")
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks' rows")
    p.add_argument("--methods", nargs="+", default=None, help="only these methods' rows")
    _add_json(p)
    p = r.add_parser("import", help="rows of CSV exports into a store (a new checkout's store goes on from committed rows)")
    p.add_argument("csv", nargs="+", help="CSV files written by harness results export")
    p.add_argument("--into", required=True, help="results store to add them to (created if absent)")
    _add_json(p)
    p = sub.add_parser("leaderboard", help="one paired ranking per task across results stores of different runs")
    p.add_argument("stores", nargs="+", help="results stores (results.sqlite) of runs, machines or commits")
    p.add_argument("--out", required=True, help="folder for README.md, index.html, ranking.csv, episodes.csv, plots/")
    p.add_argument("--title", default="Leaderboard across runs")
    _add_json(p)
    b = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True)
    p = b.add_parser("policy", help="latency per macro step (encoder, each ghost stage, all denoising steps)")
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--method", default="chained_diffuser", choices=LEARNED_METHODS)
    p.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: an untrained network of --preset)")
    p.add_argument("--ghost-points", type=int, nargs=3, default=None, metavar=("S1", "S2", "S3"))
    _add_sampling_steps(p)
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override the untrained network's config, e.g. backbone.kind=small")
    p.add_argument("--repeats", type=int, default=5)
    _add_json(p)
    p = b.add_parser("train", help="training steps/s and the time of each part of a step, on real demo samples")
    p.add_argument("--preset", default="cpu", choices=PRESETS)
    p.add_argument("--method", default="act3d_planner", choices=LEARNED_METHODS)
    p.add_argument("--task", default="open_fridge", help="whose demos (default: demos/TASK, else 2 recorded into runs/bench/demos)")
    p.add_argument("--demos", nargs="+", default=None, help="demo folders to train on")
    p.add_argument("--steps", type=int, default=20, help="timed steps")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--split-steps", type=int, default=5, help="steps timed part by part (median)")
    p.add_argument("--threads", type=int, default=None, help="libtorch threads (default: libtorch's, one per core)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override, e.g. training.precision=bf16")
    p.add_argument("--against", default=None, metavar="DIR",
                   help="a folder holding another build of chained_policy (pip install --target DIR WHEEL): steps/s of both, side by side")
    p.add_argument("--against-set", action="append", metavar="KEY=VALUE", help="config override for the --against build only")
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds of the side-by-side measurement")
    _add_json(p)
    p = b.add_parser("control", help="milliseconds per control step of each task's env, split into controller, physics and success test")
    p.add_argument("--tasks", nargs="+", default=None, help="default: every built task")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=1000000)
    p.add_argument("--controllers", nargs="+", default=None, help="default: every controller harness.control drives, side by side")
    _add_json(p)
    p = b.add_parser("tracking", help="the expert's commanded poses replayed under another controller: TCP distance per step")
    p.add_argument("--tasks", nargs="+", default=None, help="default: every built task")
    p.add_argument("--controller", default="pd_joint_pos")
    p.add_argument("--seed", type=int, default=1000000)
    _add_json(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "doctor":
        from harness import doctor

        return doctor.main(args)
    if args.command == "demos":
        from harness import demo_cli

        return demo_cli.main(args)
    if args.command == "tasks":
        from harness import task_cli

        return task_cli.main(args)
    if args.command == "report":
        from harness import report

        return report.main(args)
    if args.command == "results":
        from harness import results

        return results.main(args)
    if args.command == "leaderboard":
        from harness import leaderboard

        return leaderboard.main(args)
    if args.command == "sweep":
        from harness import sweep

        return sweep.main(args)
    if args.command == "eval":
        from harness import eval_cli

        return eval_cli.main(args)
    if args.command == "bench" and args.bench_command == "train":
        from harness import train_bench

        return train_bench.main(args)
    if args.command == "bench" and args.bench_command == "control":
        from harness import task_cli

        return task_cli.bench_control_main(args)
    if args.command == "bench" and args.bench_command == "tracking":
        from harness import task_cli

        return task_cli.bench_tracking_main(args)
    if args.command in ("train", "eval-keyposes", "bench", "plot-training"):
        from harness import policy_cli

        return policy_cli.main(args)
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
