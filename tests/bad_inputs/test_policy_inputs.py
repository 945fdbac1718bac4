"""Bad policy configurations and checkpoints: each fails before any work with a message that names the value and
what to do (``--policy.*`` flags, saved configs, base checkpoints)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_rl2 import RL2Config, RL2Policy
from lerobot_rl2.bases.loading import BaseCheckpointError

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def _run(args: list[str], timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=ENV)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mode=fancy"], "--policy.mode='fancy' is not valid"),
        (["--steering.algo=ppo"], "--policy.steering.algo='ppo' is not valid"),
        (["--latent.token_agg=median"], "--policy.latent.token_agg='median' is not valid"),
        (["--verifier.type=remote"], "needs --policy.verifier.remote_url"),
        (["--sampling.compose_weight=1.5"], "compose_weight must be in"),
    ],
)
def test_bad_config_values_fail_clearly(args, message):
    import re

    import draccus
    from draccus.utils import DecodingError

    from lerobot_rl2.configuration_rl2 import RL2ConfigError

    # sub-config errors arrive wrapped in draccus' DecodingError, which keeps our message
    with pytest.raises((RL2ConfigError, DecodingError), match=re.escape(message)):
        draccus.parse(RL2Config, args=[*args, "--push_to_hub=false"])


def test_cli_shows_the_reason():
    r = _run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=rl2",
            "--policy.mode=fancy",
            "--dataset.repo_id=x/y",
            "--policy.push_to_hub=false",
        ]
    )
    assert r.returncode != 0 and "--policy.mode='fancy' is not valid; choose one of: vanilla" in r.stderr


def test_unknown_field_in_saved_config_fails(tmp_path, tiny_base_dirs):
    from lerobot.configs.policies import PreTrainedConfig

    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False)
    cfg._save_pretrained(tmp_path)
    data = json.loads((tmp_path / "config.json").read_text())
    data["steering"]["not_a_field"] = 3
    (tmp_path / "config.json").write_text(json.dumps(data))
    with pytest.raises(Exception, match="not_a_field"):
        PreTrainedConfig.from_pretrained(tmp_path)


def test_cli_unknown_flag_fails():
    r = _run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=rl2",
            "--policy.steering.not_a_flag=1",
            "--dataset.repo_id=x/y",
            "--policy.push_to_hub=false",
        ]
    )
    assert r.returncode != 0
    assert "not_a_flag" in r.stderr


def test_missing_base_is_a_clear_error():
    from lerobot_rl2.configuration_rl2 import RL2ConfigError

    with pytest.raises(RL2ConfigError, match=r"set --policy\.base_policy_path"):
        RL2Policy(RL2Config(push_to_hub=False))


def test_missing_base_weights_name_the_path(tiny_base_dirs, tmp_path):
    import shutil

    bad = tmp_path / "base_without_weights"
    shutil.copytree(tiny_base_dirs["smolvla"], bad)
    (bad / "model.safetensors").unlink()
    with pytest.raises(BaseCheckpointError, match=str(bad)):
        RL2Policy(RL2Config(base_policy_path=str(bad), push_to_hub=False))


def test_action_dim_mismatch_is_caught(tiny_base_dirs):
    from lerobot.configs.types import FeatureType, PolicyFeature

    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False)
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(6,))}
    with pytest.raises(ValueError, match="Action dim mismatch"):
        RL2Policy(cfg)


def test_heads_loaded_over_another_base_are_refused_naming_both_fingerprints(tiny_base_dirs, tmp_path):
    """Same architecture, other weights (a fine-tune): the heads would steer latents they never saw."""
    from lerobot_rl2.bases.loading import weights_fingerprint
    from lerobot_rl2.bases.tiny import make_tiny_base
    from lerobot_rl2.heads.calibration import RL2State

    base = tiny_base_dirs["pi0"]
    RL2Policy(RL2Config(base_policy_path=str(base), push_to_hub=False)).save_pretrained(tmp_path / "rl2")
    assert RL2State.load(tmp_path / "rl2").provenance["base_weights"] == weights_fingerprint(base)
    other = make_tiny_base("pi0", tmp_path / "other", seed=2)
    with pytest.raises(
        ValueError,
        match=rf"trained with a base whose weights fingerprint is {weights_fingerprint(base)}"
        rf", and --policy.base_policy_path={other} has {weights_fingerprint(other)}",
    ):
        RL2Policy.from_pretrained(tmp_path / "rl2", config=RL2Config(base_policy_path=str(other), push_to_hub=False))
    RL2Policy.from_pretrained(tmp_path / "rl2")  # its own base still loads


def test_a_provenance_that_is_not_an_object_names_the_file(tmp_path):
    from lerobot_rl2.heads.calibration import CalibrationError, RL2State

    RL2State().save(tmp_path)
    data = json.loads((tmp_path / "rl2_state.json").read_text())
    (tmp_path / "rl2_state.json").write_text(json.dumps({**data, "provenance": [1]}))
    with pytest.raises(CalibrationError, match=r"rl2_state.json: provenance must be an object, got list"):
        RL2State.load(tmp_path)
