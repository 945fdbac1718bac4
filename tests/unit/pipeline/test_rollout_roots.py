"""The detector stage's rollout roots know which checkpoint collects them: a root of another checkpoint is collected
again, a root an interrupted run of the same checkpoint left resumes."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

from lerobot_rl2.pipeline.stages.detector import claim_rollout_roots


def _pipe(tmp_path: Path, fingerprint: str) -> SimpleNamespace:
    return SimpleNamespace(verified_ckpt=tmp_path / "verifier" / "pretrained_model",
                           cfg=SimpleNamespace(adaptive_fallback="rephrase"),
                           ckpt_fingerprint=lambda ckpt, mode: f"{fingerprint}:{mode}")  # fmt: skip


def test_rollouts_of_another_checkpoint_are_removed_and_the_same_checkpoints_are_kept(tmp_path):
    roots = [tmp_path / "rollouts", tmp_path / "rollouts_other_tasks" / "carrot_on_plate"]
    claim_rollout_roots(_pipe(tmp_path, "a"), roots)
    for root in roots:
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text("{}")  # what a collection leaves
    claim_rollout_roots(_pipe(tmp_path, "a"), roots)  # the same checkpoint, resumed: kept
    assert all((root / "meta" / "info.json").is_file() for root in roots)
    claim_rollout_roots(_pipe(tmp_path, "b"), roots)  # a retrained one: collected again
    assert not any(root.exists() for root in roots)
    marker = json.loads((tmp_path / "rollouts.made_by.json").read_text())
    assert marker == {"path": str(tmp_path / "verifier" / "pretrained_model"), "fingerprint": "b:rephrase"}
    assert (tmp_path / "rollouts_other_tasks" / "carrot_on_plate.made_by.json").is_file()


def test_a_root_without_a_marker_is_from_an_older_run_and_collected_again(tmp_path):
    root = tmp_path / "rollouts"
    (root / "meta").mkdir(parents=True)
    claim_rollout_roots(_pipe(tmp_path, "a"), [root])
    assert not root.exists() and (tmp_path / "rollouts.made_by.json").is_file()
