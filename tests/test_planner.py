"""Planning is a pure function of its inputs: the experts' free moves (and act3d_planner's)
come out the same in every process, RRTConnect's included."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# An RRTConnect query on open_fridge (seed 0): from the start posture to a hand pose 30 cm
# aside and 15 cm down, asked directly (plan_to_pose would take the straight joint line).
QUERY = """
import hashlib
import numpy as np
from harness import control
from harness.planner import _prepare, _ranked_solutions, panda_planner, rrt_plan, stdout_to_stderr
from tasks import registry

env, _ = registry.make_env("open_fridge")
env.reset(seed=0)
task = env.unwrapped
planner = panda_planner()
qpos = control.qpos(env)
root = _prepare(planner, task)
tcp = task.agent.tcp.pose
goal = np.concatenate([tcp.p[0].cpu().numpy() + [0.0, 0.3, -0.15], tcp.q[0].cpu().numpy()])
goals = _ranked_solutions(planner, root, goal, qpos)[:1]
with stdout_to_stderr():
    paths = [rrt_plan(planner, goals, qpos, 0.05) for _ in range(2)]
assert all(p["status"] == "Success" for p in paths), [p["status"] for p in paths]
assert np.array_equal(paths[0]["position"], paths[1]["position"]), "the same query twice in one process differs"
print(hashlib.sha256(np.ascontiguousarray(paths[0]["position"]).tobytes()).hexdigest(), len(paths[0]["position"]))
"""


def test_an_rrt_query_plans_the_same_path_in_two_fresh_processes():
    # unseeded, mplib's RRTConnect returned paths of 30-31 waypoints that differed on every call
    out = [subprocess.run([sys.executable, "-c", QUERY], capture_output=True, text=True, cwd=ROOT, timeout=300) for _ in range(2)]
    for r in out:
        assert r.returncode == 0, r.stderr[-3000:]
    assert out[0].stdout.split() == out[1].stdout.split()
