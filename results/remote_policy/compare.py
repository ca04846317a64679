"""Per episode, the in-process and the remote policy's rows side by side, and the largest
difference between their traced keyposes (run.sh's traces). Prints CSV."""

import csv
import glob
import json
import sqlite3
import sys
from pathlib import Path

import numpy as np

out = Path(sys.argv[1])
con = sqlite3.connect(out / "results.sqlite")
rows = {(m, s): (ok, macro, ctrl, pol) for m, s, ok, macro, ctrl, pol in
        con.execute("select method, seed, success_once, macro_steps, control_steps, policy_s from episodes")}
w = csv.writer(sys.stdout)
w.writerow(["seed", "success_local", "success_remote", "macro_steps_local", "macro_steps_remote", "control_steps_local",
            "control_steps_remote", "policy_s_local", "policy_s_remote", "max_keypose_abs_diff"])
for f in sorted(glob.glob(str(out / "trace_local" / "*.jsonl"))):
    seed = int(f.rsplit("_s", 1)[1].split(".")[0])
    g = f.replace("trace_local", "trace_remote").replace("_chained_diffuser_", "_remote:chained_diffuser_")
    ka = [json.loads(x)["keypose"] for x in open(f) if "keypose" in json.loads(x)]
    kb = [json.loads(x)["keypose"] for x in open(g) if "keypose" in json.loads(x)]
    diff = float(np.abs(np.array(ka) - np.array(kb)).max()) if len(ka) == len(kb) else float("nan")
    a, b = rows[("chained_diffuser", seed)], rows[("remote:chained_diffuser", seed)]
    w.writerow([seed, a[0], b[0], a[1], b[1], a[2], b[2], round(a[3], 2), round(b[3], 2), diff])
