"""A base in bfloat16 with fp32 heads (``--policy.base_dtype=bfloat16``, the dtype of LeRobot's pi0.5 checkpoints):
every mode, latent extraction and steering training, for the pi0, pi0.5 and SmolVLA tiny bases."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_batch, placeholder_state
from toy_data import write_toy_dataset

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
from lerobot_rl2.configuration_rl2 import MODES

KINDS = ("pi0", "pi05", "smolvla")
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
HEAD = ["--policy.steering.hidden_dim=32", "--policy.steering.num_layers=2", "--policy.steering.num_critics=2",
        "--policy.steering.flow_steps=4"]  # fmt: skip
TASK = "pick up the red cube and put it in the toolbox"


def _policy(base: Path, mode: str, dtype: str, rephrases: str | None = None, **kw) -> RL2Policy:
    cfg = RL2Config(base_policy_path=str(base), base_dtype=dtype, mode=mode, rephrases_path=rephrases,
                    push_to_hub=False, **kw)  # fmt: skip
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = 2, 2
    policy = RL2Policy(cfg, rl2_state=placeholder_state() if mode == "compose_adaptive" else None)
    if mode == "compose_adaptive":
        policy.set_detector_band(np.full(5, 0.5))
    return policy


def _dtypes(module: torch.nn.Module) -> set[torch.dtype]:
    return {p.dtype for p in module.parameters()}


@pytest.fixture(scope="module")
def rephrases(tmp_path_factory) -> str:
    f = tmp_path_factory.mktemp("reph") / "rephrases.json"
    f.write_text(json.dumps({TASK: ["move the red cube to the toolbox", "put the red cube inside the tool box"]}))
    return str(f)


@pytest.mark.parametrize("kind", KINDS)
def test_every_mode_runs_a_bf16_base_with_fp32_heads(kind, tiny_base_dirs, rephrases):
    for mode in MODES:
        policy = _policy(tiny_base_dirs[kind], mode, "bfloat16", rephrases)
        assert torch.bfloat16 in _dtypes(policy.base), (kind, "the base's matmuls run in bf16")
        assert _dtypes(policy.steering) == _dtypes(policy.detector) == {torch.float32}, (kind, mode)
        pre, post = make_rl2_pre_post_processors(policy.config)
        policy.reset()
        torch.manual_seed(0)
        with torch.inference_mode():
            chunk = post(policy.predict_action_chunk(pre(make_batch(2, task=TASK))))
        assert chunk.dtype == torch.float32 and chunk.shape == (2, 10, 7) and torch.isfinite(chunk).all(), (kind, mode)


@pytest.mark.parametrize("kind", KINDS)
def test_bf16_latents_are_fp32_and_near_the_fp32_bases(kind, tiny_base_dirs):
    """The same observation and noise through the base in each precision: the latents the heads read are fp32
    either way, and the bf16 ones differ from the fp32 ones by bf16 rounding only."""
    latents = {}
    for dtype in ("float32", "bfloat16"):
        policy = _policy(tiny_base_dirs[kind], "vanilla", dtype)
        pre, _ = make_rl2_pre_post_processors(policy.config)
        policy.record_latents = True
        policy.reset()
        torch.manual_seed(0)
        with torch.inference_mode():
            policy.predict_action_chunk(pre(make_batch(2, task=TASK)))
        latents[dtype] = policy.last_latents
    assert latents["float32"].keys() == latents["bfloat16"].keys() and latents["float32"]
    for name, f32 in latents["float32"].items():
        b16 = latents["bfloat16"][name]
        assert b16.dtype == f32.dtype == torch.float32 and b16.shape == f32.shape, name
        rel = ((b16 - f32).norm() / f32.norm()).item()
        assert 0 < rel < 0.05, (name, rel)  # bf16 took effect, and kept the values to its precision


def test_extraction_and_training_with_a_bf16_base(tiny_base_dirs, tmp_path):
    """rl2-extract-latents --base_dtype=bfloat16 records it in the latents' identity and writes fp32 columns near
    the fp32 extraction (latents made at the base's own precision keep their identity); lerobot-train
    --policy.base_dtype=bfloat16 trains the fp32 heads on them, and on latents computed on the fly by the bf16
    base."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from test_train_steering import BIN, ENV, HEAD

    from lerobot_rl2.data.extraction import LATENT
    from lerobot_rl2.scripts.extract_latents import META_FILE, ExtractLatentsConfig, run

    write_toy_dataset(tmp_path / "src", episodes=2, length=12)
    base = tiny_base_dirs["pi05"]
    cols = {}
    for dtype in ("auto", "bfloat16"):  # auto: the tiny pi0.5's config says float32
        out = run(ExtractLatentsConfig(repo_id="local/toy", root=str(tmp_path / "src"), base_policy_path=str(base),
                                       base_dtype=dtype, output_dir=str(tmp_path / dtype), batch_size=6))  # fmt: skip
        frames = LeRobotDataset("local/toy_rl2_latents", root=out).hf_dataset.with_format("numpy")
        cols[dtype] = np.asarray(frames[LATENT])
    identity = json.loads((tmp_path / "bfloat16" / "meta" / META_FILE).read_text())["identity"]
    assert identity["base_dtype"] == "bfloat16" and "base_dtype" not in json.loads(
        (tmp_path / "auto" / "meta" / META_FILE).read_text())["identity"]  # fmt: skip
    assert cols["bfloat16"].dtype == np.float32
    rel = np.linalg.norm(cols["bfloat16"] - cols["auto"]) / np.linalg.norm(cols["auto"])
    assert 0 < rel < 0.05, rel
    for source in ("dataset", "base"):
        r = subprocess.run([str(BIN / "lerobot-train"), "--policy.type=rl2", f"--policy.base_policy_path={base}",
                            "--policy.base_dtype=bfloat16", f"--policy.latent_source={source}", *HEAD,
                            "--dataset.repo_id=local/toy_rl2_latents", f"--dataset.root={tmp_path / 'bfloat16'}",
                            "--steps=2", "--batch_size=4", "--save_freq=2", "--num_workers=0",
                            "--policy.push_to_hub=false", f"--output_dir={tmp_path / f'train_{source}'}",
                            "--log_freq=1", "--wandb.enable=false"], capture_output=True, text=True, env=ENV,
                           timeout=600)  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
        ckpt = tmp_path / f"train_{source}" / "checkpoints" / "000002" / "pretrained_model"
        back = RL2Policy.from_pretrained(ckpt)
        assert back.config.base_dtype == "bfloat16" and _dtypes(back.steering) == {torch.float32}
        assert torch.bfloat16 in _dtypes(back.base)


def test_an_unknown_base_dtype_is_refused_with_the_choices(tiny_base_dirs):
    from lerobot_rl2.configuration_rl2 import RL2ConfigError

    msg = r"--policy.base_dtype='float16' is not valid; choose one of: auto, float32, bfloat16"
    with pytest.raises(RL2ConfigError, match=msg):
        RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), base_dtype="float16", push_to_hub=False)
