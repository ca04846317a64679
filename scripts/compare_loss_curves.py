"""Train the same config on the same demos with the same seed under two builds of the
policy module, and plot both loss curves in one PNG: the check that a faster training
path learns what the exact one learns (results/bench/train.md).

    .venv/bin/python scripts/compare_loss_curves.py --against DIR --demos demos/open_fridge \
        --method act3d_planner --steps 1000 --threads 1 --out results/bench/train_loss_curves.png

DIR holds the other build (`pip install --no-deps --target DIR WHEEL`). Both runs go at
once, one libtorch thread each (as the sweep's two workers), into runs/bench/curves/."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

RUN = r"""
import json, sys
import torch
a = json.loads(sys.argv[1])
torch.set_num_threads(a["threads"])
import chained_policy as cp
cfg = cp.default_config(a["preset"], a["method"])
cfg["training"].update(steps=a["steps"], log_every=a["log_every"], checkpoint_every=a["steps"])
if cfg.get("diffuser"):
    cfg["diffuser"]["keypose_steps"] = 0
for key, value in a["overrides"].items():
    node = cfg
    *path, last = key.split(".")
    for k in path:
        node = node[k]
    node[last] = value
print(json.dumps(cp.train(cfg, a["demos"], a["out"], resume=True)))
"""


def losses(out: Path) -> tuple[list[int], dict[str, list[float]], list[float]]:
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines() if line.strip()]
    rows = list({r["step"]: r for r in rows}.values())
    steps = [r["step"] for r in rows]
    return steps, {k: [r["losses"][k] for r in rows] for k in rows[-1]["losses"]}, [r["seconds"] for r in rows]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--against", required=True, help="folder with the other chained_policy build")
    p.add_argument("--demos", nargs="+", required=True)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--method", default="act3d_planner")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for this checkout's run only")
    p.add_argument("--runs", default="runs/bench/curves")
    p.add_argument("--out", default="results/bench/train_loss_curves.png")
    p.add_argument("--label", default=None, help="the other build's name in the plot (default: --against)")
    p.add_argument("--plot-only", action="store_true", help="plot the runs already in --runs, train nothing")
    a = p.parse_args()
    from harness.train_bench import parse_overrides

    overrides = parse_overrides(a.set)  # KEY=VALUE, the value as JSON else a string, as harness bench train
    runs = {"this checkout": (None, overrides), "against": (a.against, {})}
    procs = {}
    for label, (module, over) in runs.items():
        out = Path(a.runs) / f"{a.method}_{'this' if module is None else 'against'}"
        args = {"preset": a.preset, "method": a.method, "demos": [str(Path(d).resolve()) for d in a.demos], "steps": a.steps,
                "log_every": a.log_every, "threads": a.threads, "overrides": over, "out": str(out.resolve())}
        env = dict(os.environ)
        if module:
            env["PYTHONPATH"] = str(Path(module).resolve()) + os.pathsep + env.get("PYTHONPATH", "")
        out.parent.mkdir(parents=True, exist_ok=True)
        if a.plot_only:
            procs[label] = (out, None)
            continue
        procs[label] = (out, subprocess.Popen([sys.executable, "-c", RUN, json.dumps(args)], env=env, cwd="/",
                                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    for label, (out, proc) in procs.items():
        if proc is None:
            continue
        stdout, stderr = proc.communicate()
        if proc.returncode != 0:
            print(f"error: the {label} run failed:\n{stderr[-3000:]}", file=sys.stderr)
            return 1
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    summary = {}
    for (label, (out, _)), style in zip(procs.items(), ["-", "--"]):
        steps, curves, seconds = losses(out)
        for name, values in curves.items():
            if name in ("total", "ghost_1", "ghost_3", "rotation", "diffusion"):
                ax.plot(steps, values, style, label=f"{name} ({label})", lw=1.2)
        tail = max(1, len(steps) // 10)  # the mean of the last tenth of the logged steps
        summary[label] = {"final_total_mean_last_tenth": sum(curves["total"][-tail:]) / tail,
                          "seconds": seconds[-1], "steps": steps[-1]}
    a_, b_ = summary["this checkout"], summary["against"]
    summary["relative_difference"] = (a_["final_total_mean_last_tenth"] - b_["final_total_mean_last_tenth"]) / b_["final_total_mean_last_tenth"]
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{a.method} ({a.preset}), same demos and seed: this checkout (solid) vs {a.label or a.against} (dashed)", fontsize=9)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
