"""The Rust keypose policy from Python: training on recorded demos (tiny preset), exact
resumption, load + act, bad inputs named, and the CLI (train, eval-keyposes, bench)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import chained_policy as cp

HARNESS = [sys.executable, "-m", "harness.cli"]


def run(*args, timeout=900):
    return subprocess.run(HARNESS + list(args), capture_output=True, text=True, timeout=timeout)


def smoke(steps=20, **training):
    cfg = cp.default_config("smoke")
    cfg["training"].update(steps=steps, **training)
    return cfg


@pytest.fixture(scope="module")
def trained(demo_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "smoke"
    reports = []
    summary = cp.train(smoke(60, log_every=10, checkpoint_every=30), [str(demo_dir)], str(out), progress=reports.append)
    return out, summary, reports


def observation(sample: dict, cameras: list[str]) -> dict:
    idx = [sample["cameras"].index(c) for c in cameras]
    return {
        "images": sample["images"][idx],
        "depth": sample["depth"][idx],
        "intrinsics": sample["intrinsics"][idx],
        "camera_to_world": sample["camera_to_world"][idx],
        "proprio": sample["proprio"],
        "instruction_tokens": sample["instruction_tokens"],
        "instruction_mask": sample["instruction_mask"],
    }


def test_training_reports_progress_checkpoints_and_learns(trained):
    out, summary, reports = trained
    assert summary["steps_done"] == 60 and summary["resumed_from"] == 0
    assert [r["step"] for r in reports] == [10, 20, 30, 40, 50, 60]
    assert [r["checkpoint"] for r in reports] == [False, False, True, False, False, True]
    for name in ("model.safetensors", "optimizer.safetensors", "config.json", "train_log.jsonl"):
        assert (out / name).exists(), name
    meta = json.loads((out / "config.json").read_text())
    assert meta["steps_done"] == 60 and meta["data"]["episodes"] == 2
    ws = meta["workspace"]
    assert all(lo < hi for lo, hi in zip(ws["min"], ws["max"]))
    # the coarse ghost-point loss falls well below that of a uniform guess (log 64 = 4.16:
    # 64 stage-1 ghost points in the smoke preset) as the model learns; most of the drop
    # comes in the first 10 steps, so compare with the uniform value, not with step 10
    losses = [r["losses"]["ghost_1"] for r in reports]
    assert all(np.isfinite(losses)) and min(losses[-2:]) < np.log(64) - 0.5, losses


def test_resumed_training_equals_uninterrupted_bit_for_bit(demo_dir, trained, tmp_path):
    out, _, _ = trained
    cfg = smoke(60, log_every=10, checkpoint_every=30)
    part = tmp_path / "part"
    s1 = cp.train(cfg, [str(demo_dir)], str(part), stop_after=30)
    assert s1["steps_done"] == 30
    s2 = cp.train(cfg, [str(demo_dir)], str(part))
    assert s2["resumed_from"] == 30 and s2["steps_done"] == 60 and s2["loaded_samples"]
    assert (part / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    assert (part / "optimizer.safetensors").read_bytes() == (out / "optimizer.safetensors").read_bytes()


def test_a_rerun_of_a_finished_training_checks_it_without_loading_the_demos(demo_dir, trained):
    # a sweep rerun calls train on every finished checkpoint: it answers from the checkpoint's record
    # (config, demo files' hash, weights' CRC), and its refusals stay those of a resume
    # (test_resume_refuses_other_data_or_config runs on this finished checkpoint too)
    out, summary, _ = trained
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    reports = []
    again = cp.train(smoke(60, log_every=10, checkpoint_every=30), [str(demo_dir)], str(out), progress=reports.append)
    assert not again["loaded_samples"] and reports == []
    assert again["steps_done"] == again["resumed_from"] == 60
    for key in ("samples", "episodes", "data_hash", "workspace"):
        assert again[key] == summary[key], key
    assert again["last_losses"] == json.loads((out / "config.json").read_text())["last_losses"]
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    # fewer steps asked than done: also only checked (the checkpoint keeps its 60)
    assert not cp.train(smoke(30, log_every=10, checkpoint_every=30), [str(demo_dir)], str(out))["loaded_samples"]


def as_format1(folder: Path):
    """Rewrite a checkpoint folder as format 1 wrote it (policy/src/checkpoint.rs: the
    encoder's and the keypose head's tensors at the root of the names)."""
    import zlib

    from safetensors.numpy import load_file, save_file

    def old(name: str) -> str:
        prefix, _, var = name.partition(".") if name[:2] in ("m.", "v.") else ("", "", name)
        for group in ("encoder.", "keypose."):
            var = var.removeprefix(group)
        return f"{prefix}.{var}" if prefix else var

    for file in ("model.safetensors", "optimizer.safetensors"):
        tensors = load_file(str(folder / file))
        save_file({old(n): t for n, t in tensors.items()}, str(folder / file))
    meta = json.loads((folder / "config.json").read_text())
    meta["format"] = 1
    meta["weights_crc32"] = f"{zlib.crc32((folder / 'model.safetensors').read_bytes()):08x}"
    (folder / "config.json").write_text(json.dumps(meta))


def test_a_format_1_checkpoint_loads_and_resumes_to_the_same_weights(demo_dir, trained, tmp_path):
    """Checkpoints written before the tensor layout of format 2 (2026-12-20) load as they
    are and resume exactly (weights and optimizer moments mapped to the new names)."""
    out, _, _ = trained
    cfg = smoke(60, log_every=10, checkpoint_every=30)
    part = tmp_path / "part"
    cp.train(cfg, [str(demo_dir)], str(part), stop_after=30)
    as_format1(part)
    assert json.loads((part / "config.json").read_text())["format"] == 1
    assert cp.Policy.load(str(part)).meta["steps_done"] == 30
    s = cp.train(cfg, [str(demo_dir)], str(part))
    assert s["resumed_from"] == 30 and json.loads((part / "config.json").read_text())["format"] == 2
    assert (part / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    assert (part / "optimizer.safetensors").read_bytes() == (out / "optimizer.safetensors").read_bytes()


def test_resume_refuses_other_data_or_config(demo_dir, trained, tmp_path):
    out, _, _ = trained
    other = tmp_path / "other"
    other.mkdir()
    first = sorted(Path(demo_dir).glob("*.mcap"))[0]
    (other / first.name).write_bytes(first.read_bytes())
    with pytest.raises(ValueError, match="other demos"):
        cp.train(smoke(60, log_every=10, checkpoint_every=30), [str(other)], str(out))
    cfg = smoke(60, log_every=10, checkpoint_every=30)
    cfg["embedding_dim"] = 48
    with pytest.raises(ValueError, match="another config"):
        cp.train(cfg, [str(demo_dir)], str(out))
    with pytest.raises(ValueError, match="already holds"):
        cp.train(smoke(60, log_every=10, checkpoint_every=30), [str(demo_dir)], str(out), resume=False)


def test_a_raising_progress_callback_stops_training_with_a_checkpoint(demo_dir, tmp_path):
    def stop(p):
        if p["step"] == 10:
            raise RuntimeError("user asked to stop")

    with pytest.raises(RuntimeError, match="user asked to stop"):
        cp.train(smoke(20, log_every=5, checkpoint_every=100), [str(demo_dir)], str(tmp_path / "c"), progress=stop)
    assert json.loads((tmp_path / "c" / "config.json").read_text())["steps_done"] == 10


def test_loaded_policy_acts_with_a_valid_keypose(demo_dir, trained):
    out, _, _ = trained
    policy = cp.Policy.load(str(out))
    sample = cp.read_dataset(str(demo_dir))[0]
    a = policy.act(observation(sample, policy.cameras))
    assert a["position"].shape == (3,) and a["quaternion"].shape == (4,) and a["keypose"].shape == (8,)
    assert abs(np.linalg.norm(a["quaternion"]) - 1) < 1e-5 and a["quaternion"][0] >= 0
    assert 0.0 <= a["gripper"] <= 1.0
    ws = policy.meta["workspace"]
    assert np.all(a["position"] >= np.array(ws["min"]) - 1e-6) and np.all(a["position"] <= np.array(ws["max"]) + 1e-6)
    assert set(a["timings"]) == {"encoder_s", "ghost_stage_1_s", "ghost_stage_2_s", "ghost_stage_3_s", "total_s"}
    policy.ghost_points = [500, 100, 100]
    assert policy.ghost_points == [500, 100, 100]
    errors = cp.open_loop_errors(str(out), [str(demo_dir)])["keypose"]
    assert len(errors) == len(cp.read_dataset(str(demo_dir)))
    assert all(np.isfinite(e["position_error_m"]) for e in errors)


def test_bad_observations_raise_exceptions_that_name_the_problem(demo_dir, trained):
    out, _, _ = trained
    policy = cp.Policy.load(str(out))
    sample = cp.read_dataset(str(demo_dir))[0]
    good = observation(sample, policy.cameras)
    four = observation(sample, sample["cameras"])  # all four rig cameras
    with pytest.raises(ValueError, match="4 cameras, but the policy reads 3"):
        policy.act(four)
    bad = dict(good, depth=good["depth"].copy())
    bad["depth"][1, 5, 5] = np.nan
    with pytest.raises(ValueError, match="depth: non-finite"):
        policy.act(bad)
    with pytest.raises(TypeError, match="images: expected uint8"):
        policy.act(dict(good, images=good["images"].astype(np.uint16)))
    missing = dict(good)
    del missing["instruction_tokens"]
    with pytest.raises(ValueError, match="missing 'instruction_tokens'"):
        policy.act(missing)
    with pytest.raises(ValueError, match="instruction_mask: no token"):
        policy.act(dict(good, instruction_mask=np.zeros_like(good["instruction_mask"])))
    with pytest.raises(ValueError, match="proprio: expected shape"):
        policy.act(dict(good, proprio=good["proprio"][:7]))
    with pytest.raises(FileNotFoundError, match="harness train"):
        cp.Policy.load("/nonexistent/checkpoint")
    with pytest.raises(ValueError, match="num_heads"):
        cp.validate_config(dict(cp.default_config("cpu"), num_heads=5))


def test_keypose_errors_by_rank_in_the_episode_chain():
    from harness.policy_cli import error_summary

    e = lambda ep, start, cm, view=None: {"episode": ep, "start": start, "position_error_m": cm / 100, "view": view,  # noqa: E731
                                          "rotation_error_deg": 0.0, "gripper_correct": True}
    errors = [e("a", 0, 1.0), e("a", 40, 5.0), e("a", 40, 7.0, view=0), e("a", 90, 2.0),
              e("b", 0, 3.0), e("b", 30, 9.0), e("b", 70, 4.0)]
    # ranks: a's starts 0/40/90 and b's 0/30/70; a's view at 40 shares its keyframe's rank
    assert error_summary(errors)["position_error_cm_median_by_keypose"] == [2.0, 7.0, 3.0]


def test_cli_train_eval_keyposes_and_bench(demo_dir, tmp_path):
    out = tmp_path / "cli"
    r = run("train", "--task", "close_door", "--method", "act3d_planner", "--preset", "smoke", "--demos", str(demo_dir),
            "--valid-demos", str(demo_dir), "--steps", "10", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["steps_done"] == 10 and s["method"] == "act3d_planner"
    assert s["validation"]["samples"] > 0 and s["validation"]["position_error_cm_median"] >= 0
    r = run("eval-keyposes", "--checkpoint", str(out), "--demos", str(demo_dir), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    k = json.loads(r.stdout)
    assert k["samples"] == s["validation"]["samples"]
    # per ghost stage, where its best point lands: three medians, over all keyposes and the first
    assert len(k["stage_position_error_cm_median"]) == 3 and len(k["first_keypose_stage_position_error_cm_median"]) == 3
    assert abs(k["stage_position_error_cm_median"][2] - k["position_error_cm_median"]) <= 1e-3  # the keypose is stage 3's best
    assert len(k["position_error_cm_median_by_keypose"]) >= 2  # close_door's chain has several keyposes
    r = run("bench", "policy", "--preset", "smoke", "--repeats", "2", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    b = json.loads(r.stdout)
    assert set(b["median_s"]) >= {"encoder_s", "ghost_stage_1_s", "ghost_stage_3_s", "total_s"} and b["median_s"]["total_s"] > 0
    r = run("bench", "policy", "--checkpoint", str(out), "--repeats", "1")
    assert r.returncode == 0 and "act3d_planner latency per macro step" in r.stdout, r.stderr[-2000:]
    # the diffuser methods start from the keypose checkpoint and report their segments
    r = run("train", "--task", "close_door", "--method", "chained_diffuser", "--preset", "smoke", "--demos", str(demo_dir),
            "--init-from", str(out), "--valid-demos", str(demo_dir), "--steps", "5", "--out", str(tmp_path / "cd"), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    v = json.loads(r.stdout)["validation"]
    assert v["segment_end_to_keypose_cm_median"] >= 0 and v["segment_to_nearest_demo_cm_mean"] <= v["segment_to_own_demo_cm_mean"]
    assert v["segment_max_step_cm_median"] > 0 and v["segment_path_length_ratio_median"] > 0
    # how it turns, beside its demo: an untrained denoiser's segments turn far faster than the demos'
    assert v["segment_max_turn_deg_median"] > v["demo_segment_max_turn_deg_median"] >= 0
    assert 0 <= v["segment_turn_over_limit_share"] <= 1 and 0 <= v["segment_max_turn_at_ends_share"] <= 1
    r = run("bench", "policy", "--preset", "smoke", "--method", "chained_diffuser", "--repeats", "1", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["median_s"]["denoising_s"] > 0, r.stderr[-2000:]
    # the same weights sampled by DDIM in a few steps: segments open loop and latency
    r = run("eval-keyposes", "--checkpoint", str(tmp_path / "cd"), "--demos", str(demo_dir), "--sampling-steps", "4", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(r.stdout)
    assert d["segment_max_step_cm_median"] > 0 and d["samples"] == v["samples"]
    r = run("bench", "policy", "--preset", "smoke", "--method", "chained_diffuser", "--sampling-steps", "4", "--repeats", "1", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["sampling_steps"] == 4, r.stderr[-2000:]
    # the same weights with their segments bent to the held ends: no jump at an end, rows under their own label
    r = run("eval-keyposes", "--checkpoint", str(tmp_path / "cd"), "--demos", str(demo_dir), "--blend-ends", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    blended = json.loads(r.stdout)
    assert blended["segment_max_turn_at_ends_share"] < v["segment_max_turn_at_ends_share"] or v["segment_max_turn_at_ends_share"] == 0
    assert blended["segment_max_step_cm_median"] <= v["segment_max_step_cm_median"] + 0.5
    db = tmp_path / "blend.sqlite"
    r = run("eval", "--task", "close_door", "--method", "chained_diffuser", "--checkpoint", str(tmp_path / "cd"), "--episodes", "1",
            "--seed-start", "0", "--macro-budget", "1", "--results", str(db), "--blend-ends", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["method"] == "chained_diffuser diffuser.blend_ends=true"
    from harness import results as store
    assert [row["method"] for row in store.rows(db)] == ["chained_diffuser diffuser.blend_ends=true"]
    # DDIM in 4 steps on the same weights (with blended ends): rows under the label of both settings
    r = run("eval", "--task", "close_door", "--method", "chained_diffuser", "--checkpoint", str(tmp_path / "cd"), "--episodes", "1",
            "--seed-start", "0", "--macro-budget", "1", "--results", str(db), "--blend-ends", "--sampling-steps", "4", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["method"] == "chained_diffuser diffuser.blend_ends=true diffuser.sampling_steps=4"
    r = run("eval", "--task", "close_door", "--method", "act3d_planner", "--checkpoint", str(out), "--episodes", "1",
            "--results", str(db), "--blend-ends")
    assert r.returncode == 2 and "no denoiser" in r.stderr, r.stderr[-2000:]
    r = run("eval", "--task", "close_door", "--method", "chained_diffuser", "--checkpoint", str(tmp_path / "cd"), "--episodes", "1",
            "--results", str(db), "--sampling-steps", "1")
    assert r.returncode == 2 and "sampling_steps" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    for bad in ("1", "1000"):
        r = run("bench", "policy", "--preset", "smoke", "--method", "chained_diffuser", "--sampling-steps", bad, "--repeats", "1")
        assert r.returncode != 0 and "sampling_steps" in r.stderr, r.stderr[-2000:]
    # what is missing is said plainly
    r = run("train", "--task", "no_such_task", "--method", "act3d_planner", "--out", str(tmp_path / "y"))
    assert r.returncode == 2 and "unknown task" in r.stderr
    r = run("train", "--task", "open_box", "--method", "act3d_planner", "--demos", str(tmp_path / "none"), "--out", str(tmp_path / "z"))
    assert r.returncode != 0 and "harness demos record" in r.stderr


@pytest.mark.parametrize("method", ["chained_diffuser", "act3d_regression", "openloop_diffusion"])
def test_every_trajectory_method_trains_jointly_and_returns_segments(demo_dir, tmp_path, method):
    cfg = cp.default_config("smoke", method)
    cfg["training"].update(steps=14, log_every=7, checkpoint_every=14, start_noise=[0.01, 5.0])
    if method != "openloop_diffusion":  # a keypose to perturb
        cfg["training"]["keypose_noise"] = [0.02, 10.0]
    reports = []
    cp.train(cfg, [str(demo_dir)], str(tmp_path / method), progress=reports.append)
    # Eq. 7's schedule: keypose terms first, the diffusion term joins after keypose_steps
    first, last = reports[0]["losses"], reports[-1]["losses"]
    assert ("diffusion" in last) and ("ghost_1" in last) == (method != "openloop_diffusion")
    assert ("diffusion" in first) == (method == "openloop_diffusion")
    policy = cp.Policy.load(str(tmp_path / method))
    sample = cp.read_dataset(str(demo_dir))[0]
    a = policy.act(observation(sample, policy.cameras))
    seg = a["segment"]
    assert seg.shape == (50, 8) and np.all(np.isfinite(seg))
    assert np.allclose(np.linalg.norm(seg[:, 3:7], axis=1), 1.0, atol=1e-6)
    assert a["timings"]["denoising_s"] > 0


def test_denoiser_only_trains_the_denoiser_alone_from_a_keypose_checkpoint(demo_dir, trained, tmp_path):
    """training.denoiser_only (here with keypose_noise): the encoder and keypose head keep the
    --init-from checkpoint's weights bit for bit, the denoiser's change, a stop and resume
    equals the uninterrupted run (each sample's inputs computed again give the same), and
    what it cannot do is said."""
    from safetensors.numpy import load_file

    head, _, _ = trained
    cfg = cp.default_config("smoke", "chained_diffuser")
    cfg["training"].update(steps=6, log_every=3, checkpoint_every=3, denoiser_only=True, segment_share=0.5, keypose_noise=[0.02, 10.0], start_noise=[0.01, 5.0])
    cfg["diffuser"]["prediction_type"] = "sample"
    whole, part = tmp_path / "whole", tmp_path / "part"
    reports = []
    cp.train(cfg, [str(demo_dir)], str(whole), init_from=str(head), progress=reports.append)
    assert set(reports[-1]["losses"]) == {"diffusion", "segment_gripper", "total"}
    assert all(np.isfinite(r["losses"]["total"]) for r in reports)
    cp.train(cfg, [str(demo_dir)], str(part), init_from=str(head), stop_after=3)
    w3 = load_file(str(part / "model.safetensors"))
    s = cp.train(cfg, [str(demo_dir)], str(part))
    assert s["resumed_from"] == 3 and (part / "model.safetensors").read_bytes() == (whole / "model.safetensors").read_bytes()
    before, after = load_file(str(head / "model.safetensors")), load_file(str(whole / "model.safetensors"))
    frozen = [k for k in after if not k.startswith("diffuser.")]
    assert frozen and all(np.array_equal(before[k], after[k]) for k in frozen)
    assert any(not np.array_equal(w3[k], after[k]) for k in after if k.startswith("diffuser."))
    opt = load_file(str(whole / "optimizer.safetensors"))
    assert all(k == "step" or k[2:].startswith("diffuser.") for k in opt)  # no state for frozen weights
    policy = cp.Policy.load(str(whole))
    assert policy.act(observation(cp.read_dataset(str(demo_dir))[0], policy.cameras))["segment"].shape == (50, 8)
    # without a trained head to freeze, with augmentation, or with no denoiser: refused, named
    with pytest.raises(ValueError, match="--init-from"):
        cp.train(cfg, [str(demo_dir)], str(tmp_path / "no_init"))
    aug = json.loads(json.dumps(cfg))
    aug["training"]["augment"]["crop_scale"] = [0.9, 1.0]
    with pytest.raises(ValueError, match="training.augment"):
        cp.train(aug, [str(demo_dir)], str(tmp_path / "aug"), init_from=str(head))
    # a head whose weights the config's network would not hold in full (here its visual-instruction layers)
    other = json.loads(json.dumps(cfg))
    other["ghost"]["language_layers"] = 1
    with pytest.raises(ValueError, match="differs from this config in ghost.language_layers"):
        cp.train(other, [str(demo_dir)], str(tmp_path / "other"), init_from=str(head))
    # the same check, on two configs (the sweep runs it when a spec loads)
    assert cp.keypose_architecture_difference(cfg, other) == "ghost.language_layers"
    assert cp.keypose_architecture_difference(cp.default_config("smoke", "act3d_planner"), cfg) is None  # method and training may differ
    planner = cp.default_config("smoke", "act3d_planner")
    planner["training"]["denoiser_only"] = True
    with pytest.raises(ValueError, match="denoiser_only.*no denoiser"):
        cp.validate_config(planner)
    planner = cp.default_config("smoke", "act3d_planner")
    planner["training"]["keypose_noise"] = [0.01, 0.0]
    with pytest.raises(ValueError, match="keypose_noise"):
        cp.validate_config(planner)


def test_bench_train_reports_steps_per_second_and_the_split_of_a_step(demo_dir):
    r = run("bench", "train", "--preset", "smoke", "--method", "chained_diffuser", "--demos", str(demo_dir), "--steps", "2",
            "--warmup", "1", "--split-steps", "1", "--threads", "1", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    b = json.loads(r.stdout)
    assert b["steps_per_s"] > 0 and b["threads"] == 1 and b["batch_size"] == 2
    parts = b["split_ms"]
    for part in ("data assembly", "backbone forward", "ghost stage 1 attention", "ghost stage 3 fine tokens + attention",
                 "keypose prediction for the denoiser (no grad)", "denoiser forward + loss", "keypose head backward",
                 "denoiser backward", "backbone + FPN + tokens backward", "optimizer step"):
        assert parts.get(part, 0) > 0, (part, parts)
    assert np.isfinite(b["last_losses"]["total"]) and "diffusion" in b["last_losses"]
    # the side-by-side probe: chained_policy.train's own pace, in a fresh process
    from harness.train_bench import speed_of

    s = speed_of(None, "smoke", "act3d_planner", [str(demo_dir)], steps=2, warmup=1, threads=1, batch_size=None, overrides={})
    assert s["steps_per_s"] > 0 and s["threads"] == 1
    r = run("bench", "train", "--preset", "smoke", "--demos", str(demo_dir), "--set", "training.no_such_key=1")
    assert r.returncode == 2 and "no_such_key" in r.stderr


def test_eval_record_and_trace_of_a_learned_policy_on_its_training_seed(demo_dir, trained, tmp_path):
    """`harness eval --record --trace` on a demo's own seed: the rollout opens in `harness
    demos inspect` (its macro steps as keyframes, predictions drawn on the contact sheet)
    and the trace compares each macro step with the recorded demo, including what the
    policy predicts from the recorded observation."""
    out, _, _ = trained
    rec, trace = tmp_path / "rec", tmp_path / "trace"
    r = run("eval", "--task", "close_door", "--method", "act3d_planner", "--checkpoint", str(out), "--episodes", "1",
            "--seed-start", "0", "--macro-budget", "2", "--results", str(tmp_path / "r.sqlite"),
            "--record", str(rec), "--trace", str(trace), "--trace-demos", str(demo_dir), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [json.loads(line) for line in (trace / "close_door_act3d_planner_v0_s0.jsonl").read_text().splitlines()]
    steps, end = lines[:-1], lines[-1]
    assert [s["macro_step"] for s in steps] == [0, 1] and end["episode_end"] and end["macro_steps"] == 2
    first = steps[0]
    assert len(first["ghosts"]) == 3 and first["ghosts"][0][0]["p"] >= first["ghosts"][0][1]["p"]
    assert first["nearest_demo_keypose"]["cm"] >= 0
    gap = first["recorded"]["observation_gap"]
    # macro step 0 is the episode's initial state: the same scene the demo recorded
    assert gap["tcp"]["cm"] < 0.1 and gap["image_mean_abs"] < 1.0
    pred = first["recorded"]["prediction_on_recorded_observation"]
    assert pred["vs_recorded_keypose"]["cm"] >= 0 and "vs_live_prediction" in pred
    mcap = rec / "close_door_act3d_planner_v0_s0.mcap"
    r = run("demos", "inspect", str(mcap), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads(r.stdout)
    assert info["rollout"]["method"] == "act3d_planner" and info["rollout"]["macro_steps"] == 2
    assert [k["reason"] for k in info["keyframes"]][0] == "macro step 1"
    assert info["channels"]["/policy/markers"] == 2 and info["channels"]["/policy/macro_step"] == 2
    assert Path(info["contact_sheet"]).stat().st_size > 0


def test_an_episode_rolls_out_the_same_alone_and_after_other_episodes(trained):
    """The policy's sampling restarts from the episode's own seed: episode 1 after episode 0
    in one process (a sweep's worker) predicts what it predicts alone (a resumed sweep)."""
    from harness.evaluate import EpisodeKey, Executor, RustPolicy
    from tasks import registry

    out, _, _ = trained
    env, _ = registry.make_env("close_door", obs_mode="rgb+depth+segmentation")

    def keyposes(keys):
        policy, seen = RustPolicy(str(out)), []
        act = policy.act
        policy.act = lambda obs: (lambda a: (seen.append(np.round(a.keypose, 6).tolist()), a)[1])(act(obs))
        for k in keys:
            seen.clear()
            Executor(env, policy, macro_budget=2).run(k)
        return seen

    try:
        first, second = (EpisodeKey("close_door", 0, i, i) for i in range(2))
        assert keyposes([first, second]) == keyposes([second])
    finally:
        env.close()


def test_augmented_training_runs_and_bad_augmentation_is_refused(demo_dir, tmp_path):
    cfg = smoke(4, log_every=2, checkpoint_every=4)
    cfg["training"]["augment"] = {"crop_scale": [0.8, 1.1], "proprio_position_std": 0.01, "proprio_rotation_std_deg": 3.0}
    reports = []
    cp.train(cfg, [str(demo_dir)], str(tmp_path / "aug"), progress=reports.append)
    assert all(np.isfinite(r["losses"]["total"]) for r in reports)
    meta = json.loads((tmp_path / "aug" / "config.json").read_text())
    assert meta["config"]["training"]["augment"]["crop_scale"] == [0.8, 1.1]
    for bad, word in [({"crop_scale": [0.2, 1.0]}, "crop_scale"), ({"proprio_rotation_std_deg": -1.0}, "proprio_rotation_std_deg")]:
        c = smoke(4)
        c["training"]["augment"] = {**cfg["training"]["augment"], **bad}
        with pytest.raises(ValueError, match=word):
            cp.validate_config(c)
    for bad in (-0.1, 1.5, float("nan")):
        c = smoke(4)
        c["training"]["segment_share"] = bad
        with pytest.raises(ValueError, match="training.segment_share"):
            cp.validate_config(c)
    c = smoke(4)
    c["ghost"]["ball_diameters"][1] = float("inf")
    with pytest.raises(ValueError, match=r"ghost.ball_diameters\[1\] is not a finite number"):
        cp.validate_config(c)
