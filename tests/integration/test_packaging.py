"""The wheel: a non-editable install finds its tables (package data) and the pipeline's defaults resolve from it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from lerobot_rl2.configs import TableNotFoundError, bundled, bundled_names, resolve_table
from lerobot_rl2.data.rephrases import load_rephrases

REPO = Path(__file__).resolve().parents[2]

CHECK = """
import json, sys
from pathlib import Path
import lerobot_policy_rl2, lerobot_rl2
from lerobot.configs.policies import PreTrainedConfig
from lerobot_rl2.configs import resolve_table
from lerobot_rl2.evidence.seeds import seed_blocks
from lerobot_rl2.pipeline import SUITES, PipelineConfig
from lerobot_rl2.data.rephrases import load_rephrases

PreTrainedConfig.get_choice_class("rl2")
cfg = PipelineConfig(output_dir="unused")
paths = [cfg.rephrases_path, cfg.instructions_path, *(str(s.detector_wordings) for s in SUITES.values()),
         str(resolve_table("rl2:piperx_detector_smoke_tasks.yaml", "--env.task_file"))]
print(json.dumps({"package": lerobot_rl2.__file__, "paths": paths, "exist": [Path(p).is_file() for p in paths],
                  "rephrases": len(load_rephrases("rl2:rephrases_piperx.yaml")),
                  "test_block": list(seed_blocks("piperx").test)}))
"""


def test_every_shipped_table_is_declared_package_data():
    """The tables the code names are the ones pyproject ships (``*.yaml`` in ``lerobot_rl2/configs``)."""
    on_disk = sorted(p.name for p in (REPO / "lerobot_rl2" / "configs").glob("*.yaml"))
    assert bundled_names() == on_disk and len(on_disk) >= 10
    assert '"lerobot_rl2.configs" = ["*.yaml", "README.md"]' in (REPO / "pyproject.toml").read_text()


def test_table_paths_resolve_or_name_the_bundled_form(tmp_path):
    assert resolve_table("rl2:rephrases_piperx.yaml", "--x") == bundled("rephrases_piperx.yaml")
    own = tmp_path / "mine.yaml"
    own.write_text("a: [b]\n")
    assert resolve_table(own, "--x") == own
    with pytest.raises(TableNotFoundError, match=r"--policy.rephrases_path='configs/rephrases_piperx.yaml' does "
                                                 r"not exist .*rl2:rephrases_piperx.yaml"):  # fmt: skip
        resolve_table("configs/rephrases_piperx.yaml", "--policy.rephrases_path")
    with pytest.raises(TableNotFoundError, match=r"--env.task_file='rl2:nope.yaml': the package ships no table "
                                                 r"'nope.yaml'; shipped: .*suite_piperx.yaml"):  # fmt: skip
        resolve_table("rl2:nope.yaml", "--env.task_file")


def test_wheel_install_resolves_the_pipeline_defaults(tmp_path):
    """Build the wheel, install it (not editable) into a folder of its own, and run the pipeline's defaults from it,
    outside the clone: every default table exists inside the installed package."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", str(REPO),
                    "-w", str(tmp_path / "dist")], check=True, capture_output=True, cwd=tmp_path)  # fmt: skip
    (wheel,) = (tmp_path / "dist").glob("lerobot_policy_rl2-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "lerobot_rl2/configs/rephrases_piperx.yaml" in names and "lerobot_rl2/templates/rl2_modelcard.md" in names
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, cwd=tmp_path, env=env,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(got["package"]).is_relative_to(site), got["package"]  # the installed copy, not the clone
    assert all(Path(p).is_relative_to(site) for p in got["paths"]) and all(got["exist"]), got
    assert got["rephrases"] == len(load_rephrases(bundled("rephrases_piperx.yaml"))) > 0
    assert got["test_block"] == [1_000_000_000, 2_000_000_000]
