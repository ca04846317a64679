"""Demonstrations end to end: record, inspect, read back in Rust and in Python (same
samples), truncated files, and resuming after kill -9."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import chained_policy as cp
from harness.dataset import EpisodeError, folder_samples, read_episode

HARNESS = [sys.executable, "-m", "harness.cli"]
TASK = "close_door"  # the quickest expert


def run(*args, timeout=900):
    return subprocess.run(HARNESS + list(args), capture_output=True, text=True, timeout=timeout)


@pytest.mark.render
def test_recorded_episode_has_keyframes_where_expected(demo_dir, tmp_path):
    files = sorted(demo_dir.glob("*.mcap"))
    assert [f.name for f in files] == [f"{TASK}_v0_s0.mcap", f"{TASK}_v0_s1.mcap"]
    sheet = tmp_path / "sheet.png"
    r = run("demos", "inspect", str(files[0]), "--json", "--sheet", str(sheet))
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    reasons = [k["reason"] for k in info["keyframes"]]
    # close_door: stop at the pre-grasp, grasp (gripper), stop after the arc, release (gripper), last
    assert reasons.count("gripper") == 2 and reasons[-1] == "last" and "stop" in reasons
    assert info["channels"]["/robot_state"] == info["control_steps"]
    n_frames = len(info["keyframes"]) + 1  # frame 0 + keyframes (no --all-frames)
    assert info["channels"]["/camera/wrist/image"] == n_frames
    assert sheet.exists() and sheet.stat().st_size > 10_000


@pytest.mark.render
def test_rust_and_python_read_the_same_samples(demo_dir):
    rust, python = cp.read_dataset(str(demo_dir)), folder_samples(demo_dir)
    assert len(rust) == len(python) > 4
    for a, b in zip(rust, python):
        assert (a["episode"], a["start"], a["end"]) == (b["episode"], b["start"], b["end"])
        for k in ("images", "depth", "intrinsics", "camera_to_world", "proprio", "keypose", "segment",
                  "instruction_tokens", "instruction_mask"):
            assert np.asarray(a[k]).shape == np.asarray(b[k]).shape, k
            np.testing.assert_allclose(np.asarray(a[k], dtype=float), np.asarray(b[k], dtype=float), atol=1e-9, err_msg=k)
        seg = a["segment"]
        assert seg.shape == (50, 8)
        np.testing.assert_allclose(seg[0, :3], a["proprio"][:3])
        np.testing.assert_allclose(seg[-1, :3], a["keypose"][:3])
        assert a["images"].dtype == np.uint8 and a["depth"].dtype == np.float32


@pytest.mark.render
def test_truncated_file_is_a_clear_error_naming_the_file(demo_dir, tmp_path):
    src = sorted(demo_dir.glob("*.mcap"))[0]
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    bad = bad_dir / src.name
    bad.write_bytes(src.read_bytes()[:-1])  # one byte short
    with pytest.raises(ValueError, match=rf"{bad.name}.*(truncated|Bad magic|footer)"):
        cp.read_dataset(str(bad_dir))
    with pytest.raises(EpisodeError, match=bad.name):
        read_episode(bad)
    r = run("demos", "inspect", str(bad))
    assert r.returncode == 2 and bad.name in r.stderr and "re-record" in r.stderr
    # a corrupted byte inside the data: an error with the file and offset, never a crash
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(src.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF  # inside the first chunk
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{bad.name}: malformed record at byte offset {chunk.chunk_start_offset}"):
        cp.read_dataset(str(bad_dir))
    with pytest.raises(EpisodeError, match=bad.name):
        read_episode(bad)


@pytest.mark.render
def test_record_resumes_after_kill_without_losing_or_duplicating(tmp_path):
    out = tmp_path / "demos"
    cmd = HARNESS + ["demos", "record", "--task", TASK, "--episodes", "3", "--out", str(out), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and not list(out.glob("*.mcap")):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # kill -9 mid-run, whatever it was writing
    proc.wait()
    before = {p.name for p in out.glob("*.mcap")}
    assert before, "the recorder wrote nothing before it was killed"
    r = run("demos", "record", "--task", TASK, "--episodes", "3", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    assert summary["skipped"] >= len(before) and summary["skipped"] + summary["recorded"] == 3
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"{TASK}_v0_s{i}.mcap" for i in range(3)]  # no partial files, no duplicates
    for p in out.glob("*.mcap"):
        read_episode(p)


def test_demos_of_another_version_of_the_task_are_not_mixed_in(demo_dir, monkeypatch):
    """Each file records the hash of the task's file (its scene and expert); recording into
    a folder that another version of the task filled is refused, naming both hashes."""
    from harness import demos
    from tasks import registry

    files = sorted(demo_dir.glob("*.mcap"))
    source = registry.task_source(TASK)
    assert len(source) == 12 and all(demos.recorded_settings(p)["task_source"] == source for p in files)
    kept = [o.status for o in demos.record(TASK, len(files), demo_dir, progress=False)]
    assert kept == ["skipped"] * len(files)  # the same version: complete files are kept
    with pytest.raises(KeyError, match="unknown task"):
        registry.task_source("no_such_task")
    monkeypatch.setattr(registry, "task_source", lambda task: "0123456789ab")
    with pytest.raises(ValueError, match=f"another version of tasks/{TASK}.py.*{source}, now 0123456789ab.*DEMOS_SAME_AS"):
        demos.record(TASK, len(files) + 1, demo_dir, progress=False)
    assert sorted(demo_dir.glob("*")) == files  # nothing recorded, nothing removed
    # a version the task declares equal (an edit to nothing a demo holds) keeps the folder
    monkeypatch.setattr(registry.task_class(TASK), "DEMOS_SAME_AS", (source,))
    assert registry.demo_sources(TASK) == ("0123456789ab", source)
    kept = [o.status for o in demos.record(TASK, len(files), demo_dir, progress=False)]
    assert kept == ["skipped"] * len(files)


def test_declared_earlier_versions_are_hashes_of_other_versions():
    from tasks import registry

    for task in registry.TASKS:
        current, *same = registry.demo_sources(task)
        assert all(len(h) == 12 and set(h) <= set("0123456789abcdef") and h != current for h in same), task


def test_reader_rejects_empty_folder(tmp_path):
    with pytest.raises(ValueError, match="no .mcap episode files"):
        cp.read_dataset(str(tmp_path))


@pytest.mark.render
def test_all_frames_records_every_control_step(tmp_path):
    r = run("demos", "record", "--task", TASK, "--episodes", "1", "--out", str(tmp_path), "--all-frames", "--resolution", "32", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    ep = read_episode(next(tmp_path.glob("*.mcap")))
    assert len(ep["frames"]) == len(ep["robot_state"])  # one camera frame per control step
    assert ep["key"]["resolution"] == 32


def _expert_path(env, seed, detour, sign, perturbation=None):
    from tasks.expert import ExpertRunner
    from harness.keyframes import extract_keyframes

    env.reset(seed=seed, options={"variation": 0})
    runner = ExpertRunner(env, detour=detour, detour_sign=sign, perturbation=perturbation)
    result = runner.run()
    tr = result.trajectory
    keyframes = [k.index for k in extract_keyframes(tr["qvel"][:, :7], tr["gripper_target"])]
    return result, runner, tr["tcp_pose"][:, :3], keyframes


def test_detour_gives_two_path_modes_between_the_same_keyposes(envs):
    """`--detour`: the free move bows over (+1) or under (-1) its straight line without a
    stop at the via point, so both demos have the keyframes of the plain expert and the same
    first keypose, and their paths differ in the middle by about twice the detour."""
    env = envs("open_fridge")
    plain, _, path0, keys0 = _expert_path(env, 3, 0.0, 1)
    runs = {sign: _expert_path(env, 3, 0.08, sign) for sign in (1, -1)}
    assert plain.success_once
    mids = {}
    for sign, (result, runner, path, keys) in runs.items():
        assert result.success_once, result.detail
        assert runner.detours == {"taken": 1, "blocked": 0}
        assert len(keys) == len(keys0), (keys, keys0)  # no extra stop at the via point
        assert np.linalg.norm(path[keys[0]] - path0[keys0[0]]) < 0.01  # same first keypose
        # the point of the first move farthest from the start-to-keypose chord
        a, b = path[0], path[keys[0]]
        chord = (b - a) / np.linalg.norm(b - a)
        off = [(p - a) - ((p - a) @ chord) * chord for p in path[: keys[0]]]
        mids[sign] = off[int(np.argmax([np.linalg.norm(o) for o in off]))]
        assert 0.05 < np.linalg.norm(mids[sign]) < 0.12, np.linalg.norm(mids[sign])
    assert mids[1][2] > 0 > mids[-1][2]  # over, then under
    assert np.linalg.norm(mids[1] - mids[-1]) > 0.12


def test_perturbed_expert_reaches_its_keyposes_in_other_postures_and_still_succeeds(envs):
    """DART-style perturbation (`--posture-noise`, `--pose-noise`): the free move ends at a
    displaced pose in another arm posture, the expert corrects from there and succeeds, and
    the draws are a pure function of the seed (the same settings and seed: the same demo)."""
    from tasks.expert import Perturbation

    env = envs("open_fridge")
    plain, _, path0, keys0 = _expert_path(env, 3, 0.0, 1)
    pert = Perturbation(posture_std=0.3, position_std=0.02, rotation_std_deg=5.0, seed=3)
    result, runner, path, keys = _expert_path(env, 3, 0.0, 1, pert)
    assert plain.success_once and result.success_once, result.detail
    assert len(runner.perturbations) == 1  # open_fridge's one free move
    drawn = runner.perturbations[0]
    shift = np.linalg.norm(path[keys[0]] - path0[keys0[0]])
    assert shift > 0.003 and abs(shift - drawn["position_m"]) < 0.005, (shift, drawn)
    q0 = plain.trajectory["qpos"][keys0[0], :7]
    q1 = result.trajectory["qpos"][keys[0], :7]
    assert np.max(np.abs(q1 - q0)) > np.deg2rad(3)  # another arm posture
    # the grasp (the next keyframe) is where the plain expert grasps: the correction
    assert np.linalg.norm(path[keys[1]] - path0[keys0[1]]) < 0.01
    again, runner2, path2, _ = _expert_path(env, 3, 0.0, 1, pert)
    assert runner2.perturbations == runner.perturbations and np.allclose(path2, path, atol=1e-6)


@pytest.mark.parametrize("settings", [{"posture_std": -0.1}, {"position_std": float("nan")}, {"rotation_std_deg": 90.0}])
def test_perturbation_refuses_bad_settings(settings):
    from tasks.expert import Perturbation

    with pytest.raises(ValueError, match="perturbation"):
        Perturbation(**settings)


def test_detour_side_is_a_pure_function_of_the_seed():
    from harness.demos import detour_side

    sides = [detour_side(s) for s in range(200)]
    assert sides == [detour_side(s) for s in range(200)]
    assert 70 < sides.count(1) < 130  # both modes, about evenly


@pytest.mark.render
def test_keyframe_views_add_perturbed_keypose_samples_at_the_free_keyframes(tmp_path):
    """`--keyframe-views N`: at each sample start with the gripper open, N extra observations
    of the arm set to a perturbed hand pose, labelled with the same next keypose and trained
    as keypose samples only; Rust and Python read them alike; the draws are a pure function
    of the seed; a folder keeps one setting; and they train."""
    folders = [tmp_path / "v", tmp_path / "v_again"]
    for folder in folders:
        r = run("demos", "record", "--task", TASK, "--episodes", "1", "--out", str(folder), "--keyframe-views", "2", "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["recorded"] == 1, r.stderr[-3000:]
    rust, python = cp.read_dataset(str(folders[0])), folder_samples(folders[0])
    assert len(rust) == len(python)
    for a, b in zip(rust, python):
        assert (a["start"], a["view"], a["keypose_only"]) == (b["start"], b["view"], b["keypose_only"])
        for k in ("images", "depth", "camera_to_world", "proprio", "keypose"):
            np.testing.assert_allclose(np.asarray(a[k], dtype=float), np.asarray(b[k], dtype=float), atol=1e-9, err_msg=k)
    recorded = {s["start"]: s for s in rust if s["view"] is None}
    views = [s for s in rust if s["view"] is not None]
    open_starts = [a for a, s in recorded.items() if s["proprio"][7] > 0.5]
    assert len(open_starts) >= 2 and len(open_starts) < len(recorded)  # close_door closes the gripper on the handle
    assert sorted({v["start"] for v in views}) == sorted(open_starts)
    for v in views:
        s = recorded[v["start"]]
        assert v["keypose_only"] and not s["keypose_only"] and v["view"] in (0, 1)
        np.testing.assert_array_equal(v["keypose"], s["keypose"])  # the same target: the way back
        moved = np.linalg.norm(v["proprio"][:3] - s["proprio"][:3])
        assert 0 < moved < 0.1 and v["proprio"][7] == s["proprio"][7]
        assert np.abs(v["images"].astype(int) - s["images"]).mean() > 0.1  # the arm is seen elsewhere
    again = [s for s in cp.read_dataset(str(folders[1])) if s["view"] is not None]
    assert [v["proprio"].tolist() for v in again] == [v["proprio"].tolist() for v in views]
    r = run("demos", "record", "--task", TASK, "--episodes", "1", "--out", str(folders[0]))
    assert r.returncode == 2 and "keyframe_views" in r.stderr and "another folder" in r.stderr, r.stderr[-2000:]
    r = run("train", "--task", TASK, "--method", "chained_diffuser", "--preset", "smoke", "--demos", str(folders[0]),
            "--valid-demos", str(folders[0]), "--steps", "3", "--out", str(tmp_path / "ckpt"), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["samples"] == len(rust) and s["validation"]["samples"] == len(recorded)
    assert s["validation"]["keyframe_views"]["samples"] == len(views)
    assert all(np.isfinite(v) for v in s["last_losses"].values())


@pytest.mark.render
def test_held_views_show_the_held_state_in_other_arm_postures(tmp_path):
    """`--held-views N`: at each sample start with the gripper closed (close_door holds its
    handle), N extra observations of the arm in another posture with the hand within a few
    millimetres of the recorded one (what the hand holds may touch it), labelled with the
    same next keypose; none at the free starts when --keyframe-views is 0."""
    folder = tmp_path / "held"
    r = run("demos", "record", "--task", TASK, "--episodes", "1", "--out", str(folder), "--held-views", "2", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["recorded"] == 1, r.stderr[-3000:]
    samples = cp.read_dataset(str(folder))
    recorded = {s["start"]: s for s in samples if s["view"] is None}
    views = [s for s in samples if s["view"] is not None]
    held_starts = [a for a, s in recorded.items() if s["proprio"][7] <= 0.5]
    assert held_starts and views
    assert sorted({v["start"] for v in views}) == sorted(held_starts)
    for v in views:
        s = recorded[v["start"]]
        assert v["keypose_only"] and v["view"] in (0, 1) and v["proprio"][7] == s["proprio"][7]
        np.testing.assert_array_equal(v["keypose"], s["keypose"])
        assert np.linalg.norm(v["proprio"][:3] - s["proprio"][:3]) < 0.02  # a quarter of the 1 cm noise, 2 mm IK
        assert np.abs(v["images"].astype(int) - s["images"]).mean() > 0.1  # the arm is seen in another posture


@pytest.mark.parametrize("settings", [{"count": -1}, {"count": 33}, {"position_std": 0.5}, {"rotation_std_deg": float("nan")},
                                      {"held_count": -1}, {"held_count": True}])
def test_keyframe_views_refuse_bad_settings(settings):
    from harness.demos import KeyframeViews

    with pytest.raises(ValueError, match="keyframe views"):
        KeyframeViews(**{"count": 2, **settings})


@pytest.mark.parametrize("center_x", [0.03, 0.07])
def test_wipe_desk_expert_wipes_in_one_segment_across_the_area_range(envs, monkeypatch, center_x):
    """wipe_desk's six lanes are one segment (no stop keyframe between the first lane's start
    and the last lane's end) wherever the area's centre is drawn: with it farther than the
    range, the lanes' far ends were out of the arm's reach and the arm stalled there."""
    from tasks.wipe_desk import WipeDesk

    monkeypatch.setattr(WipeDesk, "AREA_CENTER_X", (center_x, center_x))
    result, _, _, keyframes = _expert_path(envs("wipe_desk"), 0, 0.0, 1)
    assert result.success_once, result.detail
    # above the sponge, at it, grip, lift, above the first lane, on it, the wipe's end, lift, the last frame
    assert len(keyframes) == 9, keyframes
