"""Bad evidence inputs: impossible counts, runs outside their seed block, malformed episode records."""

from __future__ import annotations

import json

import pytest

from lerobot_rl2.evidence.records import RecordError, load_episodes
from lerobot_rl2.evidence.seeds import SeedBlockError, SeedBlocks
from lerobot_rl2.evidence.stats import exact_mcnemar, wilson_interval


def _record(**kw) -> dict:
    r = {"suite": "piperx", "scale": "small", "task": "a", "split": "in_domain", "mode": "vanilla",
         "seed_block": "test", "seed": 0, "start_seed": 10, "episode_index": 0, "env_seed": 10, "success": True,
         "length": 5, "first_flagged_step": None, "fingerprint": "f"}  # fmt: skip
    return {**r, **kw}


def test_statistics_refuse_impossible_counts():
    with pytest.raises(ValueError, match="need n >= 1"):
        wilson_interval(3, 2)
    with pytest.raises(ValueError, match="counts must be >= 0"):
        exact_mcnemar(-1, 2)


def test_a_run_outside_its_block_is_refused_with_the_block_named():
    b = SeedBlocks(train=(0, 100), validation=(100, 200), test=(200, 1000), test_stride=10)
    b.require("validation", 150, 50, "sweep")
    with pytest.raises(SeedBlockError, match=r"sweep: env seeds 200..209 lie in the test block.*validation block"):
        b.require("validation", b.test_start(0), 10, "sweep")
    with pytest.raises(SeedBlockError, match="lie in no single block"):
        b.require("validation", 190, 20, "sweep")  # straddles validation and test
    with pytest.raises(ValueError, match="overlap or are out of order"):
        SeedBlocks(train=(0, 150), validation=(100, 200), test=(200, 300), test_stride=1)
    with pytest.raises(ValueError, match="env seeds are 32-bit"):
        SeedBlocks(train=(0, 1), validation=(1, 2), test=(2, 2**32), test_stride=1)


def test_the_pipeline_refuses_a_selection_run_on_test_seeds(tmp_path):
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    p = Pipeline(PipelineConfig(scale="smoke", output_dir=str(tmp_path)))
    start = p.blocks.test_start(0)
    argv = p.eval_argv(tmp_path / "ckpt", "compose_adaptive", "cube_in_toolbox", 5, start, tmp_path / "a")
    with pytest.raises(SeedBlockError, match=r"stage alpha: .* lie in the test block"):
        p.evaluate_runs("alpha", [(argv, tmp_path / "a", start, "f")], tmp_path / "ckpt", block="validation")
    assert not (tmp_path / "logs" / "alpha.log").exists()  # refused before anything ran


@pytest.mark.parametrize(("line", "message"), [
    ("{not json", "not JSON"),
    (json.dumps({k: v for k, v in _record().items() if k != "length"}), r"missing fields \['length'\]"),
    (json.dumps(_record(success=1)), "field success=1 should be bool"),
    (json.dumps(_record(length=True)), "field length=True should be int"),
    (json.dumps(_record(split="test")), "split 'test' is not one of"),
    (json.dumps(_record()) + "\n" + json.dumps(_record()), "is recorded twice"),
])  # fmt: skip
def test_a_bad_episodes_file_is_refused_with_its_line(tmp_path, line, message):
    path = tmp_path / "episodes.jsonl"
    path.write_text(line + "\n")
    with pytest.raises(RecordError, match=message):
        load_episodes(path)
