"""Hostile inputs at the Rust boundary (issue 18), one or more cases per class:

1. sizes that could abort the interpreter or panic (ghost points, segment lengths, a policy
   used from another thread);
2. garbage that used to be accepted silently (non-rigid or mirrored camera poses, a
   transposed intrinsics matrix, a gripper of 1e6, an inverted workspace in a checkpoint,
   another method's weights or an untrained keypose head as a starting point);
3. messages that named the wrong culprit, and the Python exception of each error kind;
4. loading never modifies a checkpoint folder unless recovering an interrupted write is
   certain.

Every case runs in a child process (`CASES` below, one JSON line per case), so an abort or
a panic fails the test instead of killing pytest, and each case asserts the exception type
and that the message names the offending input."""

import json
import shutil
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import pytest

import chained_policy as cp

CHILD = textwrap.dedent(r'''
    import json, sys, threading
    import numpy as np
    import chained_policy as cp

    demos, ckpt, openloop = sys.argv[1:4]
    policy = cp.Policy.load(ckpt)
    sample = cp.read_dataset(demos)[0]
    idx = [sample["cameras"].index(c) for c in policy.cameras]
    good = {k: sample[k][idx] for k in ("images", "depth", "intrinsics", "camera_to_world")}
    good.update(proprio=sample["proprio"], instruction_tokens=sample["instruction_tokens"],
                instruction_mask=sample["instruction_mask"])

    def obs(**changes):
        o = {k: (v.copy() if hasattr(v, "copy") else v) for k, v in good.items()}
        for key, fn in changes.items():
            o[key] = fn(o[key])
        return o

    def with_item(index, value):
        def f(a):
            a[index] = value
            return a
        return f

    def mirrored(t):
        t[0, :3, 0] *= -1
        return t

    def cfg(path, value):
        c = cp.default_config("smoke")
        node = c
        *parents, last = path.split(".")
        for p in parents:
            node = node[p]
        node[last] = value
        return c

    def in_thread():
        out = {}
        t = threading.Thread(target=lambda: out.update(a=policy.act(good)))
        t.start()
        t.join()
        if "a" not in out:
            raise RuntimeError("act from another thread returned nothing")
        k = out["a"]["keypose"]  # ghost points are drawn anew per call: a valid keypose, not the same one
        return bool(k.shape == (8,) and np.all(np.isfinite(k))) or f"bad keypose {k}"

    def set_points(p):
        policy.ghost_points = p

    cases = {
        # class 1: sizes
        "ghost_points 1e7": lambda: set_points([10**7] * 3),
        "ghost_points 2**62": lambda: set_points([2**62] * 3),
        "config ghost points 1e7": lambda: cp.validate_config(cfg("ghost.inference_points", [10**7, 10, 10])),
        "segment_length 2**40": lambda: cp.read_dataset(demos, 2**40),
        "segment_length 2**64-1": lambda: cp.read_dataset(demos, 2**64 - 1),
        "act from another thread": in_thread,
        # class 2: garbage
        "camera_to_world mirrored": lambda: policy.act(obs(camera_to_world=mirrored)),
        "camera_to_world scaled": lambda: policy.act(obs(camera_to_world=lambda t: t * np.array([2.0, 2.0, 2.0, 1.0]))),
        "camera_to_world bottom row": lambda: policy.act(obs(camera_to_world=with_item((1, 3, 0), 0.5))),
        "intrinsics transposed": lambda: policy.act(obs(intrinsics=lambda k: np.ascontiguousarray(np.swapaxes(k, 1, 2)))),
        "intrinsics negative focal": lambda: policy.act(obs(intrinsics=lambda k: k * np.array([-1.0, 1.0, 1.0])[:, None])),
        "gripper 1e6": lambda: policy.act(obs(proprio=with_item(7, 1e6))),
        "untrained inverted workspace": lambda: cp.Policy.untrained(cp.default_config("smoke"), [1, 0, 0], [0, 1, 1]),
        # class 3: the right culprit
        "intrinsics all zero": lambda: policy.act(obs(intrinsics=lambda k: np.zeros_like(k))),
        "intrinsics fx 0": lambda: policy.act(obs(intrinsics=with_item((0, 0, 0), 0.0))),
        "depth 1e38": lambda: policy.act(obs(depth=with_item((0, 3, 3), 1e38))),
        "workspace 1e300": lambda: cp.Policy.untrained(cp.default_config("smoke"), [-1e300] * 3, [1e300] * 3),
        "config string for a number": lambda: cp.validate_config(cfg("training.learning_rate", "fast")),
        "missing checkpoint": lambda: cp.Policy.load(ckpt + "_nowhere"),
        "init_from an openloop checkpoint": lambda: cp.train(
            dict(cp.default_config("smoke", "chained_diffuser"), training=dict(cp.default_config("smoke")["training"], steps=2)),
            [demos], ckpt + "_from_openloop", init_from=openloop),
    }
    only = sys.argv[4:]
    for name, fn in cases.items():
        if only and name not in only:
            continue
        try:
            r = fn()
            print(json.dumps({"case": name, "ok": True, "result": r if isinstance(r, (bool, str)) else None}), flush=True)
        except BaseException as e:  # noqa: BLE001 - a panic is a BaseException: report it
            print(json.dumps({"case": name, "ok": False, "type": type(e).__name__, "message": str(e)}), flush=True)
''')

# case -> (expected exception type, words the message must contain); None: must succeed
EXPECTED = {
    "ghost_points 1e7": ("ValueError", ["ghost_points", "200000"]),
    "ghost_points 2**62": ("ValueError", ["ghost_points"]),
    "config ghost points 1e7": ("ValueError", ["ghost.inference_points[0]", "limit"]),
    "segment_length 2**40": ("ValueError", ["segment_length"]),
    "segment_length 2**64-1": ("ValueError", ["segment_length"]),
    "act from another thread": None,
    "camera_to_world mirrored": ("ValueError", ["camera 0", "camera_to_world", "not a rotation"]),
    "camera_to_world scaled": ("ValueError", ["camera_to_world", "not a rotation"]),
    "camera_to_world bottom row": ("ValueError", ["camera 1", "camera_to_world", "last row"]),
    "intrinsics transposed": ("ValueError", ["intrinsics", "pinhole"]),
    "intrinsics negative focal": ("ValueError", ["intrinsics", "fx, fy > 0"]),
    "gripper 1e6": ("ValueError", ["proprio", "gripper"]),
    "untrained inverted workspace": ("ValueError", ["workspace"]),
    "intrinsics all zero": ("ValueError", ["intrinsics"]),
    "intrinsics fx 0": ("ValueError", ["intrinsics"]),
    "depth 1e38": ("ValueError", ["depth", "beyond"]),
    "workspace 1e300": ("ValueError", ["workspace"]),
    "config string for a number": ("ValueError", ["training.learning_rate"]),
    "missing checkpoint": ("FileNotFoundError", ["no such checkpoint folder"]),
    "init_from an openloop checkpoint": ("ValueError", ["openloop_diffusion", "never trained"]),
}


def smoke(method="act3d_planner", steps=4):
    cfg = cp.default_config("smoke", method)
    cfg["training"].update(steps=steps, log_every=2, checkpoint_every=steps)
    return cfg


@pytest.fixture(scope="module")
def checkpoints(demo_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    cp.train(smoke(), [str(demo_dir)], str(root / "planner"))
    cp.train(smoke("openloop_diffusion"), [str(demo_dir)], str(root / "openloop"))
    return root


def test_every_hostile_input_gets_a_named_error_of_the_right_type_and_nothing_aborts(demo_dir, checkpoints):
    r = subprocess.run([sys.executable, "-c", CHILD, str(demo_dir), str(checkpoints / "planner"), str(checkpoints / "openloop")],
                       capture_output=True, text=True, timeout=600)
    seen = {}
    for line in r.stdout.splitlines():
        if line.startswith("{"):
            d = json.loads(line)
            seen[d.pop("case")] = d
    assert r.returncode == 0, f"the child died (exit {r.returncode}) after {list(seen)[-1:]}: {r.stderr[-2000:]}"
    assert set(seen) == set(EXPECTED), set(EXPECTED) ^ set(seen)
    problems = []
    for case, want in EXPECTED.items():
        got = seen[case]
        if want is None:
            if not got["ok"] or got["result"] is not True:
                problems.append(f"{case}: expected success, got {got}")
            continue
        kind, words = want
        if got["ok"] or got["type"] != kind or not all(w in got["message"] for w in words):
            problems.append(f"{case}: expected {kind} naming {words}, got {got}")
        if "damaged weights" in got.get("message", "") or "PanicException" in got.get("type", ""):
            problems.append(f"{case}: blames the weights or panics: {got}")
    assert not problems, "\n".join(problems)


def test_checkpoint_error_kinds_map_to_python_exceptions(demo_dir, checkpoints, tmp_path):
    """Missing -> FileNotFoundError; there but not fitting -> ValueError; another method's
    weights (CRC updated to match) -> ValueError; a diverged loss -> TrainingDiverged."""
    with pytest.raises(FileNotFoundError, match="config.json: missing"):
        (tmp_path / "empty").mkdir()
        cp.Policy.load(str(tmp_path / "empty"))
    swapped = tmp_path / "swapped"
    shutil.copytree(checkpoints / "planner", swapped)
    shutil.copy(checkpoints / "openloop" / "model.safetensors", swapped / "model.safetensors")
    with pytest.raises(ValueError, match="CRC32"):
        cp.Policy.load(str(swapped))
    meta = json.loads((swapped / "config.json").read_text())
    meta["weights_crc32"] = f"{zlib.crc32((swapped / 'model.safetensors').read_bytes()):08x}"
    (swapped / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another method's"):
        cp.Policy.load(str(swapped))
    inverted = tmp_path / "inverted"
    shutil.copytree(checkpoints / "planner", inverted)
    meta = json.loads((inverted / "config.json").read_text())
    meta["workspace"]["min"], meta["workspace"]["max"] = meta["workspace"]["max"], meta["workspace"]["min"]
    (inverted / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="workspace"):
        cp.Policy.load(str(inverted))
    cfg = smoke(steps=50)
    cfg["training"]["learning_rate"] = 1e30
    with pytest.raises(cp.TrainingDiverged, match="learning_rate"):
        cp.train(cfg, [str(demo_dir)], str(tmp_path / "diverged"))
    assert issubclass(cp.TrainingDiverged, RuntimeError)


def _snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_loading_never_modifies_a_checkpoint_unless_recovery_is_certain(checkpoints, tmp_path, capfd):
    folder = tmp_path / "ckpt"
    shutil.copytree(checkpoints / "planner", folder)
    # a leftover config.next.json that does not describe the weights: left alone
    meta = json.loads((folder / "config.json").read_text())
    (folder / "config.next.json").write_text(json.dumps(dict(meta, weights_crc32="00000000", steps_done=999)))
    before = _snapshot(folder)
    policy = cp.Policy.load(str(folder))
    assert policy.meta["steps_done"] == meta["steps_done"]
    assert _snapshot(folder) == before
    # a complete journal whose config names the CRC of its weights: completed, and said so
    (folder / "config.next.json").unlink()
    shutil.copy(folder / "model.safetensors", folder / "model.next.safetensors")
    (folder / "config.next.json").write_text(json.dumps(dict(meta, steps_done=meta["steps_done"] + 1)))
    capfd.readouterr()
    policy = cp.Policy.load(str(folder))
    assert policy.meta["steps_done"] == meta["steps_done"] + 1
    assert "completed a checkpoint write" in capfd.readouterr().err
    assert sorted(p.name for p in folder.iterdir()) == sorted(set(before) - {"config.next.json"})
