"""Push to the Hub (a local file-based fake of the Hub API) and pull back with --policy.path semantics."""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from safetensors import safe_open

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors

HEADS = ("steering.", "detector.")  # all an rl2 checkpoint's weights may hold (learned state: rl2_state.json)


class LocalHub:
    """The two HfApi calls LeRobot's push code makes, writing to ``root/<repo_id>`` instead of the Hub."""

    def __init__(self, root: Path):
        self.root = root
        self.commits: list[list[str]] = []

    def __call__(self, *args, **kwargs):  # used as the HfApi class: HfApi(token=...) -> self
        return self

    def create_repo(self, repo_id, private=None, exist_ok=False, **kwargs):
        (self.root / repo_id).mkdir(parents=True, exist_ok=True)
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
        uploaded = []
        for f in Path(folder_path).rglob("*"):
            rel = str(f.relative_to(folder_path))
            if not f.is_file() or (allow_patterns and not any(fnmatch.fnmatch(rel, p) for p in allow_patterns)):
                continue
            if ignore_patterns and any(fnmatch.fnmatch(rel, p) for p in ignore_patterns):
                continue
            dest = self.root / repo_id / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dest)
            uploaded.append(rel)
        self.commits.append(sorted(uploaded))
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"file://{self.root / repo_id}"), oid="0" * 40)


def test_push_uploads_heads_config_processors_and_card_then_reloads(tiny_base_dirs, tmp_path, monkeypatch):
    import lerobot.policies.pretrained as pretrained_mod
    import lerobot.utils.hub as hub_mod
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    hub = LocalHub(tmp_path / "hub")
    monkeypatch.setattr(pretrained_mod, "HfApi", hub)
    monkeypatch.setattr(hub_mod, "HfApi", hub)

    cfg = RL2Config(
        base_policy_path=str(tiny_base_dirs["pi0"]), base_policy_revision=None, repo_id="me/rl2-tiny", push_to_hub=True
    )
    cfg.steering.hidden_dim, cfg.steering.num_critics = 32, 2
    policy = RL2Policy(cfg)
    policy.set_detector_bands({"*": {0.1: np.arange(5.0) + 1, 0.2: np.arange(5.0)}}, alpha=0.2, replan_steps=5)
    pre, post = make_rl2_pre_post_processors(policy.config)
    train_cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/toy"), policy=policy.config, steps=10)
    # what lerobot-train does at the end of training with --policy.push_to_hub=true
    policy.push_model_to_hub(train_cfg)
    pre.push_to_hub(cfg.repo_id)
    post.push_to_hub(cfg.repo_id)

    repo = tmp_path / "hub" / "me/rl2-tiny"
    files = sorted(str(p.relative_to(repo)) for p in repo.rglob("*") if p.is_file())
    assert files == [
        "README.md",
        "config.json",
        "model.safetensors",
        "policy_postprocessor.json",
        "policy_preprocessor.json",
        "rl2_state.json",
        "train_config.json",
    ], files
    with safe_open(str(repo / "model.safetensors"), framework="pt") as f:
        assert all(k.startswith(HEADS) for k in f.keys())  # noqa: SIM118 - heads only, no base weights
    card = (repo / "README.md").read_text()
    assert str(tiny_base_dirs["pi0"]) in card and "local/toy" in card and "qam" in card
    assert "lerobot-eval --policy.path=me/rl2-tiny" in card

    # --policy.path=<repo> restores the heads (and loads the referenced base)
    reloaded = RL2Policy.from_pretrained(repo)
    e, x = torch.randn(4, policy.steering.obs_dim), torch.randn(4, policy.steering.act_dim)
    with torch.no_grad():
        torch.testing.assert_close(reloaded.steering.velocity(e, x, 0.5), policy.steering.velocity(e, x, 0.5))
    assert reloaded.config.base_policy_path == str(tiny_base_dirs["pi0"])

    # and by its Hub id: the learned state (rl2_state.json) comes down with the weights
    import huggingface_hub
    import lerobot.configs.policies as policies_mod

    def download(repo_id: str, filename: str, **_: object) -> str:
        path = tmp_path / "hub" / repo_id / filename
        if not path.is_file():
            raise huggingface_hub.errors.EntryNotFoundError(f"{filename} not in {repo_id}")
        return str(path)

    for mod in (huggingface_hub, policies_mod, pretrained_mod):
        monkeypatch.setattr(mod, "hf_hub_download", download)
    pulled = RL2Policy.from_pretrained("me/rl2-tiny")
    assert pulled.rl2_state.detector.to_json() == policy.rl2_state.detector.to_json()
    torch.testing.assert_close(pulled.band_limits(0, ["any task"]), torch.tensor([0.0]))  # alpha 0.2, step 0
