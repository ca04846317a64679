"""Closed-loop evaluation runs: the paired episode keys of a task, the policy a method is
evaluated with, which episodes a results store still lacks, and running episodes into it
(one row appended per finished episode). `harness eval` (eval_cli) and the sweep call these."""

from __future__ import annotations

import collections
import json
import sys
from pathlib import Path

from harness import results as store
from harness.evaluate import EpisodeKey, Executor, ExpertPolicy, PolicyError, RustPolicy
from harness.methods import EXPERT_METHODS, REMOTE_METHOD
from harness.stats import wilson_interval

RECORD_EVERY = 4  # control steps between recorded frames (--record)


def episode_keys(task: str, episodes: int, seed_start: int | None) -> list[EpisodeKey]:
    """The paired episodes: index i has seed seed_start + i and variation i mod |variations|."""
    from tasks import registry

    cls = registry.task_class(task)
    start = registry.TEST_SEED_START if seed_start is None else seed_start
    return [EpisodeKey(task, i % len(cls.VARIATIONS), i, start + i) for i in range(episodes)]


def make_policy(method: str, checkpoint: str | None, ghost_points=None, blend_ends: bool = False, sampling_steps=None,
                policy_address: str | None = None, policy_timeout: float | None = None):
    """The policy `harness eval` runs. With `blend_ends` (diffuser.blend_ends on the same
    weights) its rows carry the label "METHOD diffuser.blend_ends=true", and with
    `sampling_steps` (N DDIM steps, or "ddpm": RustPolicy) "METHOD diffuser.sampling_steps=N",
    as an ablation arm's, so they pair with the plain method's on the same episodes and never
    mix with them. `remote`: the policy server at `policy_address` (harness.remote_policy),
    whose settings are the server's own."""
    if method == REMOTE_METHOD:
        if checkpoint or blend_ends or sampling_steps is not None or ghost_points:
            raise ValueError("--method remote takes no --checkpoint, --blend-ends or --sampling-steps: the server loads "
                             "the checkpoint and owns its settings (policy-server --help)")
        if not policy_address:
            raise ValueError("--method remote needs --policy-address HOST:PORT (a running policy server)")
        from harness.remote_policy import DEFAULT_TIMEOUT_S, RemotePolicy

        try:
            return RemotePolicy(policy_address, policy_timeout or DEFAULT_TIMEOUT_S)
        except PolicyError as e:
            raise ValueError(str(e)) from e
    if policy_address:
        raise ValueError(f"--policy-address is for --method remote, not {method}")
    if method in EXPERT_METHODS:
        if checkpoint or blend_ends or sampling_steps is not None:
            raise ValueError(f"--method {method} takes no --checkpoint, --blend-ends or --sampling-steps (it is the scripted expert)")
        return ExpertPolicy(keyposes_only=method == "expert_keyposes")
    if not checkpoint:
        raise ValueError(f"--method {method} needs --checkpoint DIR (train one with harness train)")
    p = RustPolicy(checkpoint, ghost_points, blend_ends, sampling_steps)
    if p.method != method:
        raise ValueError(f"{checkpoint}: is a {p.method} checkpoint, not {method}")
    if blend_ends:
        p.method = store.arm_label(p.method, "diffuser.blend_ends", True)
    if sampling_steps is not None:
        p.method = store.arm_label(p.method, "diffuser.sampling_steps", sampling_steps)
    return p


def write_recording(out_dir: Path, key: EpisodeKey, method: str, res, freq: float, instruction: str, encoder,
                    checkpoint_hash: str = "") -> list[str]:
    """The rollout as an MCAP episode file in the demo schemas (it opens in `harness demos
    inspect`: the macro steps are its keyframes), plus per macro step the policy's
    prediction (/policy/macro_step) and the same as Foxglove markers (/policy/markers:
    keypose, segment, planned path, top ghost points), and a GIF of the left shoulder camera."""
    from PIL import Image

    from harness import mcap_schemas as S
    from harness.demos import EpisodeWriter, _camera_messages

    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{key.task}_{method}_v{key.variation}_s{key.seed}"
    cams = res.frames[0][1]["cameras"] if res.frames else []
    feats, mask = encoder.encode(instruction)
    frame_steps = sorted({step for step, _ in res.frames})
    macro = [m for m in res.macro_log if m["macro_step"] > 0]
    keyframes = [m["control_step"] for m in macro]
    reasons = [f"macro step {m['macro_step']}" for m in macro]
    if frame_steps and (not keyframes or frame_steps[-1] > keyframes[-1]):
        keyframes.append(frame_steps[-1])
        reasons.append("end")
    mcap_path = out_dir / f"{stem}.mcap"
    with open(mcap_path, "wb") as f:
        w = EpisodeWriter(f, cams)
        w.add(S.TOPIC_EPISODE, {"format_version": S.FORMAT_VERSION, "task": key.task, "variation": key.variation,
                                "seed": key.seed, "instruction": instruction, "control_freq": freq, "cameras": cams,
                                "resolution": int(res.frames[0][1]["images"].shape[1]) if res.frames else None,
                                "method": method, "checkpoint_hash": checkpoint_hash, "rollout": True}, 0)
        w.add(S.TOPIC_INSTRUCTION, {"text": instruction, "encoder": encoder.name, "tokens": int(feats.shape[0]),
                                    "features": int(feats.shape[1]), "token_features": S.b64(feats.astype("<f4")),
                                    "mask": [bool(m) for m in mask]}, 0)
        w.add(S.TOPIC_KEYFRAMES, {"indices": keyframes, "reasons": reasons}, 0)
        for state in res.states:
            ns = S.step_ns(state["step"], freq)
            w.add(S.TOPIC_ROBOT_STATE, state, ns)
            w.add(S.TOPIC_TCP, S.pose_in_frame(state["tcp_pose"], "world", state["step"], freq), ns)
        for step, obs in res.frames:
            for topic, msg in _camera_messages(obs, step, freq):
                w.add(topic, msg, S.step_ns(step, freq))
        for m in res.macro_log:
            ns = S.step_ns(m["control_step"], freq)
            w.add(S.TOPIC_MACRO_STEP, m, ns)
            w.add(S.TOPIC_MARKERS, S.scene_update(m, m["control_step"], freq), ns)
        w.add(S.TOPIC_END, {"control_steps": res.control_steps, "success": bool(res.success_once),
                            "failure_reason": res.failure_reason}, S.step_ns(res.control_steps, freq))
        w.finish()
    paths = [str(mcap_path)]
    if res.frames:
        cam = "left_shoulder" if "left_shoulder" in cams else cams[0]  # the front view is often blocked by the scene
        i = cams.index(cam)
        images = [Image.fromarray(obs["images"][i]) for _, obs in res.frames]
        gif = out_dir / f"{stem}_{cam}.gif"
        images[0].save(gif, save_all=True, append_images=images[1:], duration=int(1000 * RECORD_EVERY / freq), loop=0)
        paths.append(str(gif))
    return paths


def pending_keys(results_path: str, task: str, method: str, checkpoint_hash: str, camera: str,
                 keys: list[EpisodeKey]) -> list[EpisodeKey]:
    """The keys with no row in the results store yet (what a rerun still has to do)."""
    done = store.done_keys(results_path, task=task, method=method, checkpoint_hash=checkpoint_hash, camera=camera)
    return [k for k in keys if (task, method, checkpoint_hash, camera, k.variation, k.episode_index, k.seed) not in done]


def trace_demo_folders(task: str, folders: list[str] | None) -> list[str]:
    """The demos a trace compares with: those given, else demos/TASK when it holds demos."""
    if folders:
        return folders
    default = Path("demos") / task
    return [str(default)] if default.is_dir() and any(default.glob("*.mcap")) else []


def run_keys(task: str, policy, checkpoint: str | None, keys: list[EpisodeKey], camera_perturb: bool,
             results_path: str, record: str | None, progress=None, macro_budget: int | None = None,
             trace: str | None = None, trace_demos: list[str] | None = None) -> None:
    """Run these episodes of a policy (from make_policy) and append each row as it ends;
    with `trace`, also write each episode's per-macro-step trace (harness.trace). The policy
    runs on one libtorch thread (harness.workers.policy_threads: a rollout is reproducible at
    one thread count only)."""
    from harness.provenance import git_commit, machine
    from harness.workers import policy_threads
    from tasks import registry

    tracer = None
    if trace:
        from harness.trace import DemoIndex, Tracer, describe

        folders = trace_demo_folders(task, trace_demos)
        tracer = policy = Tracer(policy, DemoIndex(folders) if folders else None)

    method = policy.method
    inner = tracer.policy if tracer is not None else policy
    resolution = getattr(inner, "image_size", None)  # a learned policy's (None: the task's default)
    meta = getattr(inner, "meta", {})  # its checkpoint's config.json: preset, training seed
    commit, host = git_commit(), machine()
    env = None
    encoder = getattr(inner, "encoder", None)  # a RustPolicy's text encoder; loaded on demand otherwise
    with policy_threads():
        try:
            for key in keys:
                if env is None or camera_perturb:
                    if env is not None:
                        env.close()
                    env, _ = registry.make_env(task, obs_mode="rgb+depth+segmentation", resolution=resolution,
                                               camera_perturb_seed=key.seed if camera_perturb else None)
                res = Executor(env, policy, macro_budget=macro_budget, record_every=RECORD_EVERY if record else 0).run(key)
                if record:
                    if encoder is None:
                        from harness.text import TextEncoder

                        encoder = TextEncoder()
                    write_recording(Path(record), key, method, res, float(env.unwrapped.control_freq), env.unwrapped.instruction,
                                    encoder, policy.checkpoint_hash)
                if tracer is not None:
                    path = tracer.write(Path(trace), res)
                    print(f"trace {path}:\n" + describe([json.loads(line) for line in path.read_text().splitlines()]), file=sys.stderr)
                row = {
                    "task": task, "method": method, "checkpoint_hash": policy.checkpoint_hash,
                    "camera": "perturbed" if camera_perturb else "default",
                    "variation": key.variation, "episode_index": key.episode_index, "seed": key.seed,
                    "checkpoint": checkpoint, "preset": meta.get("config", {}).get("preset"),
                    "train_seed": meta.get("config", {}).get("training", {}).get("seed"),
                    "success_once": res.success_once, "success_at_end": res.success_at_end,
                    "failure_reason": res.failure_reason, "failure_detail": res.failure_detail[:2000],
                    "macro_steps": res.macro_steps, "control_steps": res.control_steps,
                    "policy_s": round(res.policy_s, 4), "physics_s": round(res.physics_s, 4), "render_s": round(res.render_s, 4),
                    "planner_s": round(res.planner_s, 4), "wall_s": round(res.wall_s, 4), "peak_arm_speed": round(res.peak_arm_speed, 4), "commit_id": commit, "machine": host,
                }
                store.append(results_path, row)
                if progress is not None:
                    progress(row)
        finally:
            if env is not None:
                env.close()


def summarize(results_path: str, task: str, method: str, checkpoint_hash: str, camera: str, keys: list[EpisodeKey]) -> dict:
    wanted = {(k.variation, k.episode_index, k.seed) for k in keys}
    rows = [r for r in store.rows(results_path) if r["task"] == task and r["method"] == method and r["checkpoint_hash"] == checkpoint_hash
            and r["camera"] == camera and (r["variation"], r["episode_index"], r["seed"]) in wanted]
    n = len(rows)
    k = sum(r["success_once"] for r in rows)
    lo, hi = wilson_interval(k, n) if n else (0.0, 1.0)
    return {
        "task": task, "method": method, "checkpoint_hash": checkpoint_hash, "camera": camera,
        "episodes": n, "planned": len(keys), "successes": k, "success_rate": k / n if n else None,
        "wilson_95": [round(lo, 4), round(hi, 4)],
        "success_at_end": sum(r["success_at_end"] for r in rows),
        "failures": dict(collections.Counter(r["failure_reason"] for r in rows if not r["success_once"])),
        "seconds_per_episode": round(sum(r["wall_s"] for r in rows) / n, 2) if n else None,
        "results": results_path,
    }
