"""`make benchmark PRESET=smoke` end to end (the script the Makefile runs): doctor, the
sweep (demos -> training -> evaluation for every method), the report. CI runs it on two
tasks, one per group; `make benchmark PRESET=smoke` runs every built task the same way."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = "close_door reach_target"  # the quickest experts, one per group (Tables 1, 2 and 4 fill in)


@pytest.mark.render
def test_smoke_benchmark_runs_the_whole_pipeline_and_reports():
    env = dict(os.environ, TASKS=TASKS)
    out = subprocess.run(["bash", "scripts/benchmark.sh", "smoke"], cwd=ROOT, capture_output=True, text=True, timeout=2400, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = (ROOT / "runs/benchmark/smoke/report/README.md").read_text()
    assert "not results" in report and "commit:" in report and "machine:" in report and "(wall time " in report
    assert "Table 1" in report and "Table 2" in report and "Table 4" in report and "McNemar" in report
    for method in ("chained_diffuser", "act3d_planner", "act3d_regression", "openloop_diffusion", "expert"):
        assert f"| {method} (measured) |" in report, method
    assert "reported (RLBench)" in report
    # the header's command remakes the whole store: every task it holds, not only this run's
    command = next(line for line in report.splitlines() if line.startswith("- command:"))
    for task in TASKS.split():
        assert task in report and task in command
    assert (ROOT / "runs/benchmark/smoke/report/per_task.csv").exists()
    assert (ROOT / "runs/benchmark/smoke/report/success_default.png").exists()


def test_unknown_preset_is_refused():
    out = subprocess.run(["bash", "scripts/benchmark.sh", "huge"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "smoke, cpu, paper, lead or multitask" in out.stderr
