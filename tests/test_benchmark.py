"""`make benchmark PRESET=smoke` end to end (the script the Makefile runs)."""

import subprocess
from pathlib import Path

import pytest

from tasks import registry

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.render
def test_smoke_benchmark_runs_every_built_task():
    out = subprocess.run(["bash", "scripts/benchmark.sh", "smoke"], cwd=ROOT, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    table = (ROOT / "runs/smoke/expert_check.md").read_text()
    assert "not a result" in table and "Commit:" in table and "Machine:" in table
    for task in registry.built_tasks():
        assert f"| {task} |" in table


def test_unknown_preset_is_refused():
    out = subprocess.run(["bash", "scripts/benchmark.sh", "huge"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "smoke, cpu or paper" in out.stderr
