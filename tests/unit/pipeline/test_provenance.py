"""What a run records of its making (``lerobot_rl2.pipeline.provenance``): the installed versions and this CPU, read
from the sources they come from, and the git commit of this checkout."""

from __future__ import annotations

import os
import subprocess
from importlib.metadata import version
from pathlib import Path

import torch

from lerobot_rl2.pipeline.provenance import NUMERIC_PACKAGES, REPO_ROOT, code_version, cpu_model, environment


def test_environment_names_the_installed_versions_and_this_cpu():
    env = environment()
    assert env["packages"]["torch"] == version("torch") and env["packages"]["mujoco"] == version("mujoco")
    assert set(env["packages"]) == set(NUMERIC_PACKAGES)
    assert env["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert env["cores"] == len(os.sched_getaffinity(0))
    first = Path("/proc/cpuinfo").read_text().split("\n\n")[0] if Path("/proc/cpuinfo").is_file() else ""
    families = [line.split(":", 1)[1].strip() for line in first.splitlines() if line.startswith("cpu family")]
    if families:  # x86 Linux
        assert env["cpu"]["family"] == families[0] and env["cpu"] == cpu_model()


def test_code_version_is_this_checkouts_commit():
    if not (REPO_ROOT / ".git").exists():
        assert code_version() == {"version": version("lerobot_policy_rl2")}
        return
    head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert code_version()["commit"] == head.strip()
