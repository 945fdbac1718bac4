"""Bad base checkpoints: wrong sizes, missing files, an unreachable Hub id: each named with its path."""

from __future__ import annotations

import json
import shutil

import pytest

from lerobot_rl2.bases.loading import BaseCheckpointError, load_base_policy
from lerobot_rl2.bases.tiny import TINY_SPEC_FILENAME


def test_wrong_sizes_are_caught_not_silently_random(tiny_base_dirs, tmp_path):
    """LeRobot's pi0 swallows a shape mismatch and returns random weights; our loader refuses."""
    bad = tmp_path / "bad_pi0"
    shutil.copytree(tiny_base_dirs["pi0"], bad)
    spec = json.loads((bad / TINY_SPEC_FILENAME).read_text())
    spec["vision"]["hidden_size"] = 48
    (bad / TINY_SPEC_FILENAME).write_text(json.dumps(spec))
    with pytest.raises(BaseCheckpointError, match="did not load"):
        load_base_policy(bad)


@pytest.mark.parametrize("missing", ["model.safetensors", "config.json"])
def test_missing_base_files_name_the_path(tiny_base_dirs, tmp_path, missing, capsys):
    bad = tmp_path / f"no_{missing}"
    shutil.copytree(tiny_base_dirs["pi0"], bad)
    (bad / missing).unlink()
    with pytest.raises(BaseCheckpointError) as e:
        load_base_policy(bad)
    assert str(bad) in str(e.value) and missing in str(e.value)
    assert "Returning model without loading pretrained weights" not in capsys.readouterr().out


def test_unreachable_hub_base_is_a_clear_error():
    with pytest.raises(BaseCheckpointError, match="Could not fetch base VLA 'nobody/no-such-vla'"):
        load_base_policy("nobody/no-such-vla")
