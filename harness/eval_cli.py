"""`harness eval`: paired closed-loop episodes of one policy on one task, each finished
episode appended to the results store at once; a rerun skips what is stored."""

from __future__ import annotations

import json
import sys

from harness.episodes import episode_keys, make_policy, pending_keys, run_keys, summarize
from harness.workers import worker_pool


def _shard(args):
    task, method, checkpoint, inference, keys, *rest = args
    run_keys(task, make_policy(method, checkpoint, **inference), checkpoint, keys, *rest)
    return len(keys)


def main(args) -> int:
    from tqdm import tqdm

    from tasks import registry

    if args.task not in registry.TASKS:
        print(f"error: unknown task {args.task!r}; the suite has {', '.join(sorted(registry.TASKS))}", file=sys.stderr)
        return 2
    keys = episode_keys(args.task, args.episodes, args.seed_start)
    if args.only_seeds:
        wanted = set(args.only_seeds)
        outside = sorted(wanted - {k.seed for k in keys})
        if outside:
            seeds = f"{keys[0].seed}-{keys[-1].seed}" if keys else "(none)"
            print(f"error: --only-seeds {' '.join(map(str, outside))}: not in the range's seeds {seeds} (--seed-start, "
                  f"--episodes); give the range the episodes ran in", file=sys.stderr)
            return 2
        keys = [k for k in keys if k.seed in wanted]
    try:
        inference = {"blend_ends": args.blend_ends, "sampling_steps": args.sampling_steps,
                     "policy_address": args.policy_address, "policy_timeout": args.policy_timeout}
        policy = make_policy(args.method, args.checkpoint, **inference)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ckpt_hash = policy.checkpoint_hash
    label = policy.method  # the method, or "METHOD diffuser.blend_ends=true" (an inference setting)
    camera = "perturbed" if args.camera_perturb else "default"
    todo = pending_keys(args.results, args.task, label, ckpt_hash, camera, keys)
    bar = tqdm(total=len(keys), initial=len(keys) - len(todo), desc=f"eval {args.task} {label} ({camera})",
               unit="episode", disable=args.json, file=sys.stderr)
    if todo:
        if args.workers <= 1:
            run_keys(args.task, policy, args.checkpoint, todo, args.camera_perturb, args.results, args.record,
                     progress=lambda row: bar.update(1), macro_budget=args.macro_budget, trace=args.trace, trace_demos=args.trace_demos)
        else:
            shards = [todo[i::args.workers] for i in range(args.workers)]
            jobs = [(args.task, args.method, args.checkpoint, inference, s, args.camera_perturb, args.results, args.record, None,
                     args.macro_budget, args.trace, args.trace_demos) for s in shards if s]
            with worker_pool(len(jobs)) as pool:
                for n in pool.imap_unordered(_shard, jobs):
                    bar.update(n)
    bar.close()
    s = summarize(args.results, args.task, label, ckpt_hash, camera, keys)
    if args.json:
        print(json.dumps(s))
    else:
        lo, hi = s["wilson_95"]
        fails = ", ".join(f"{k} x{v}" for k, v in s["failures"].items()) or "-"
        print(f"{args.task} {label} ({camera}): {s['successes']}/{s['episodes']} = {100 * (s['success_rate'] or 0):.0f}% "
              f"[{lo:.2f}, {hi:.2f}]; failures: {fails}; {s['seconds_per_episode']} s/episode; rows in {args.results}")
    return 0
