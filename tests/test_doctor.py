"""`harness doctor` end to end: passes here, fails with the fix when Vulkan is broken."""

import json
import os
import subprocess
import sys

import pytest

from harness.doctor import mesa_version_ok, parse_mesa_version

HARNESS = [sys.executable, "-m", "harness.cli"]


def test_mesa_version_rule():
    assert parse_mesa_version("25.0.7-2~bpo12+1") == (25, 0)
    assert mesa_version_ok("25.0.7-2~bpo12+1")
    assert mesa_version_ok("24.3.0-1")
    assert not mesa_version_ok("22.3.6-1+deb12u1")  # bookworm's own Mesa: no rendering device
    assert not mesa_version_ok("garbage")


@pytest.mark.render
def test_doctor_passes_here():
    out = subprocess.run(HARNESS + ["doctor", "--json"], capture_output=True, text=True, timeout=600)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    failed = [c for c in report["components"] if not c["ok"]]
    assert out.returncode == 0 and report["ok"], failed
    assert {c["component"] for c in report["components"]} == {"vulkan", "render", "physics", "planner", "policy", "text_encoder"}


@pytest.mark.render
def test_doctor_fails_with_the_fix_when_vulkan_is_missing():
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json")
    out = subprocess.run(HARNESS + ["doctor", "--only", "vulkan", "render"], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 1
    assert "FAIL render" in out.stdout and "mesa-vulkan-drivers" in out.stdout and "bookworm-backports" in out.stdout


def test_doctor_rejects_unknown_component():
    out = subprocess.run(HARNESS + ["doctor", "--only", "gpu"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "text_encoder" in out.stderr
