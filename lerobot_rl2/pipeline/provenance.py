"""What made a run, recorded beside its results: the code (git commit, or the installed version) and the
environment (Python, the packages whose numerics the results depend on, the CPU). Two builds of one command that
differ in their weights can then be told apart by what changed between them (docs/results/README.md, "Reruns and
machines")."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[2]  # a clone's root (its git commit is recorded in run.json)
# the distributions whose kernels or physics a run's numbers depend on
NUMERIC_PACKAGES = ("torch", "numpy", "mujoco", "lerobot", "transformers", "gymnasium", "av")


def code_version() -> dict[str, Any]:
    """The git commit of this package's checkout and whether it had uncommitted changes, or, when the package is not
    a git checkout (e.g. an installed wheel), ``{"version": <its installed version>}``."""

    def git(*args: str) -> str:
        r = subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, timeout=30)
        return r.stdout.strip() if r.returncode == 0 else ""

    commit = git("rev-parse", "HEAD") if (REPO_ROOT / ".git").exists() else ""
    if not commit:
        return {"version": version("lerobot_policy_rl2")}
    return {"commit": commit, "uncommitted_changes": bool(git("status", "--porcelain", "--untracked-files=no"))}


def cpu_model() -> dict[str, str]:
    """The CPU's model name, family, model and stepping (``/proc/cpuinfo`` on Linux; elsewhere
    :func:`platform.processor`)."""
    fields = {"model name": "name", "cpu family": "family", "model": "model", "stepping": "stepping"}
    fallback = {"name": platform.processor() or platform.machine()}
    info: dict[str, str] = {}
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return fallback
    for line in lines:
        if not line.strip():
            break  # the first processor's block is enough
        key, _, value = line.partition(":")
        if key.strip() in fields:
            info[fields[key.strip()]] = value.strip()
    return info or fallback


@functools.cache
def environment() -> dict[str, Any]:
    """The Python version, the versions of :data:`NUMERIC_PACKAGES` (None where one is not installed), torch's CPU
    kernel level, the CPU and the number of cores this process may use (read once per process)."""
    import torch

    def installed(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    return {"python": platform.python_version(), "packages": {n: installed(n) for n in NUMERIC_PACKAGES},
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(), "cpu": cpu_model(),
            "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()}  # fmt: skip
