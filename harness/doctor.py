"""`harness doctor`: one line per component with its version and a real check.

Each check runs in its own subprocess, so a component that crashes the interpreter
(mplib under numpy 2 segfaults, a missing Vulkan driver aborts) is reported as a failed
line with its fix instead of taking the doctor down with it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

MIN_MESA = (24, 3)
SETUP_FIX = "run `make setup` in the checkout"
VULKAN_FIX = (
    "SAPIEN needs Mesa's software Vulkan driver >= 24.3 (VK_KHR_external_semaphore_fd): "
    "`make setup` installs mesa-vulkan-drivers from bookworm-backports and libvulkan1"
)


@dataclasses.dataclass
class CheckResult:
    component: str
    ok: bool
    version: str = ""
    detail: str = ""
    fix: str = ""
    seconds: float = 0.0


def parse_mesa_version(debian_version: str) -> tuple[int, int] | None:
    """'25.0.7-2~bpo12+1' -> (25, 0); None if unparsable."""
    head = debian_version.split(":")[-1].split("-")[0].split("~")[0]
    parts = head.split(".")
    try:
        return int(parts[0]), int(parts[1]) if len(parts) > 1 else 0
    except ValueError:
        return None


def mesa_version_ok(debian_version: str) -> bool:
    v = parse_mesa_version(debian_version)
    return v is not None and v >= MIN_MESA


# -- the checks (each runs inside a child process) -------------------------------------


def check_vulkan() -> CheckResult:
    try:
        out = subprocess.run(
            ["dpkg-query", "-W", "-f=${Version}", "mesa-vulkan-drivers"], capture_output=True, text=True
        )
        version = out.stdout.strip() if out.returncode == 0 else ""
    except FileNotFoundError:
        version = "unknown (no dpkg)"
    if version and not version.startswith("unknown") and not mesa_version_ok(version):
        return CheckResult("vulkan", False, version, f"mesa-vulkan-drivers {version} is older than 24.3", VULKAN_FIX)
    if not version:
        return CheckResult("vulkan", False, "missing", "mesa-vulkan-drivers is not installed", VULKAN_FIX)
    import sapien

    summary = sapien.render.get_device_summary()
    if "llvmpipe" not in summary.lower() and "render" not in summary.lower():
        return CheckResult("vulkan", False, version, f"no rendering device: {summary.strip()}", VULKAN_FIX)
    first = next((line.strip() for line in summary.splitlines() if line.strip()), "")
    return CheckResult("vulkan", True, f"mesa {version}", first)


def _probe_env(obs_mode: str, resolution: int = 64):
    import gymnasium as gym

    import tasks.probe  # noqa: F401  (registers ProbeBox-v0)

    return gym.make("ProbeBox-v0", obs_mode=obs_mode, resolution=resolution, render_mode=None)


def check_render() -> CheckResult:
    import numpy as np
    import sapien

    from harness.observation import rig_observation
    from tasks import rig

    env = _probe_env("rgb+depth+segmentation")
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    obs = env.unwrapped.get_obs()
    dt = time.perf_counter() - t0
    o = rig_observation(obs, rig.CAMERA_NAMES)
    env.close()
    valid = float((o["depth"] > 0).mean())
    if o["images"].shape != (4, 64, 64, 3) or valid < 0.2 or o["images"].max() == 0:
        return CheckResult("render", False, sapien.__version__, f"bad frame: shape {o['images'].shape}, valid depth {valid:.0%}", VULKAN_FIX)
    return CheckResult(
        "render", True, f"sapien {sapien.__version__}",
        f"4 RGB-D cameras 64x64 rendered in {dt * 1e3:.0f} ms, {valid:.0%} pixels with depth, mean rgb {np.mean(o['images']):.0f}",
    )


def check_physics() -> CheckResult:
    import mani_skill
    import numpy as np

    env = _probe_env("state_dict")
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    steps = 20
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    dt = (time.perf_counter() - t0) / steps
    qpos = env.unwrapped.agent.robot.get_qpos().cpu().numpy()
    env.close()
    if not np.all(np.isfinite(qpos)):
        return CheckResult("physics", False, mani_skill.__version__, "non-finite robot state after 20 steps", SETUP_FIX)
    return CheckResult("physics", True, f"mani-skill {mani_skill.__version__}", f"{steps} control steps, {dt * 1e3:.1f} ms per step")


def check_planner() -> CheckResult:
    import mplib
    import numpy as np

    from harness.planner import panda_planner
    from tasks.base import PANDA_REST_QPOS

    version = getattr(mplib, "__version__", "0.1.1")
    planner = panda_planner()
    goal = np.array([0.45, 0.10, 0.30, 0.0, 1.0, 0.0, 0.0])  # xyz + wxyz, in the robot base frame, pointing down
    t0 = time.perf_counter()
    result = planner.plan_qpos_to_pose(goal, PANDA_REST_QPOS, time_step=0.05)
    dt = time.perf_counter() - t0
    if result["status"] != "Success":
        return CheckResult("planner", False, version, f"planning failed: {result['status']}", "mplib 0.1.1 needs numpy<2: " + SETUP_FIX)
    n = len(result["position"])
    return CheckResult("planner", True, f"mplib {version} numpy {np.__version__}", f"planned a {n}-waypoint motion for the Panda in {dt * 1e3:.0f} ms")


def check_policy() -> CheckResult:
    import numpy as np
    import torch

    import chained_policy

    r = chained_policy.forward_check(0)
    if list(r["shape"]) != [2, 16, 24] or not np.isfinite(r["checksum"]):
        return CheckResult("policy", False, chained_policy.__version__, f"unexpected forward output {r}", SETUP_FIX)
    ident = chained_policy.pose_compose(np.array([0.1, 0.2, 0.3, 0.0, 1.0, 0.0, 0.0]), chained_policy.pose_inverse(np.array([0.1, 0.2, 0.3, 0.0, 1.0, 0.0, 0.0])))
    if not np.allclose(ident, [0, 0, 0, 1, 0, 0, 0], atol=1e-9):
        return CheckResult("policy", False, chained_policy.__version__, f"pose * inverse = {ident}", SETUP_FIX)
    return CheckResult(
        "policy", True, f"chained_policy {chained_policy.__version__} torch {torch.__version__}",
        f"tch attention forward ok (checksum {r['checksum']:.4f}, {r['torch_threads']} threads, cuda {r['cuda_available']})",
    )


def check_text_encoder() -> CheckResult:
    from harness.text import TextEncoder

    enc = TextEncoder()
    feats, mask = enc.encode("open the top fridge door")
    if feats.shape[1] != 384 or mask.sum() < 3:
        return CheckResult("text_encoder", False, enc.name, f"unexpected token features {feats.shape}", SETUP_FIX)
    return CheckResult("text_encoder", True, enc.name, f"{int(mask.sum())} tokens x {feats.shape[1]} features, offline")


CHECKS = {
    "vulkan": check_vulkan,
    "render": check_render,
    "physics": check_physics,
    "planner": check_planner,
    "policy": check_policy,
    "text_encoder": check_text_encoder,
}


def _run_child(name: str) -> None:
    """Entry point inside the child: print one JSON CheckResult."""
    t0 = time.perf_counter()
    try:
        result = CHECKS[name]()
    except ImportError as e:
        result = CheckResult(name, False, "missing", f"{type(e).__name__}: {e}", SETUP_FIX)
    except Exception as e:  # noqa: BLE001 - the doctor reports every failure
        fix = VULKAN_FIX if name in ("vulkan", "render") or "vulkan" in str(e).lower() else SETUP_FIX
        result = CheckResult(name, False, "", f"{type(e).__name__}: {e}", fix)
    result.seconds = time.perf_counter() - t0
    print("DOCTOR-RESULT " + json.dumps(dataclasses.asdict(result)), flush=True)


def run_check(name: str, timeout: float = 300.0) -> CheckResult:
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, "-c", f"from harness.doctor import _run_child; _run_child({name!r})"],
            capture_output=True, text=True, timeout=timeout, env=os.environ.copy(),
        )
    except subprocess.TimeoutExpired:
        return CheckResult(name, False, "", f"timed out after {timeout:.0f} s", SETUP_FIX, timeout)
    for line in proc.stdout.splitlines():
        if line.startswith("DOCTOR-RESULT "):
            return CheckResult(**json.loads(line[len("DOCTOR-RESULT "):]))
    tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
    how = f"crashed with signal {-proc.returncode}" if proc.returncode < 0 else f"exited with code {proc.returncode}"
    fix = VULKAN_FIX if name in ("vulkan", "render") else SETUP_FIX
    if name == "planner":
        fix = "mplib 0.1.1 segfaults under numpy 2.x; " + SETUP_FIX + " (pins numpy<2)"
    return CheckResult(name, False, "", f"{how}: {tail}", fix, time.perf_counter() - t0)


def main(args) -> int:
    names = args.only or list(CHECKS)
    unknown = [n for n in names if n not in CHECKS]
    if unknown:
        print(f"unknown component(s) {unknown}; the doctor checks {list(CHECKS)}", file=sys.stderr)
        return 2
    results = []
    for name in names:
        r = run_check(name)
        results.append(r)
        if not args.json:
            mark = "ok  " if r.ok else "FAIL"
            print(f"{mark} {r.component:<13} {r.version:<40} {r.detail} ({r.seconds:.1f} s)", flush=True)
            if not r.ok:
                print(f"     fix: {r.fix}", flush=True)
    ok = all(r.ok for r in results)
    if args.json:
        print(json.dumps({"ok": ok, "components": [dataclasses.asdict(r) for r in results]}))
    elif not ok:
        print(f"{sum(not r.ok for r in results)} component(s) failed; see the fix lines above")
    return 0 if ok else 1
