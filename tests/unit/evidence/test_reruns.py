"""Comparing a rerun with a published run episode by episode (``lerobot_rl2.evidence.reruns``): known counts, the
cells and fingerprints, and the errors of records that cannot be compared."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_rl2.evidence.records import RecordError, load_episodes, write_episodes
from lerobot_rl2.evidence.reruns import compare_reruns, reruns_markdown

REPO = Path(__file__).resolve().parents[3]


def _record(task: str, mode: str, env_seed: int, success: bool, length: int, fingerprint: str = "f0") -> dict:
    return {"suite": "piperx", "scale": "small", "task": task, "split": "in_domain", "mode": mode,
            "seed_block": "validation", "seed": 0, "start_seed": 700, "episode_index": env_seed - 700,
            "env_seed": env_seed, "success": success, "length": length, "first_flagged_step": None,
            "fingerprint": fingerprint}  # fmt: skip


def _published() -> list[dict]:
    return [_record("cube", "vanilla", 700 + i, i % 2 == 0, 40 + i) for i in range(6)] + [
        _record("carrot", "rephrase", 700 + i, i < 2, 80) for i in range(4)
    ]


def test_counts_reproduced_changed_and_each_sides_success():
    rerun = _published()
    rerun[1] = {**rerun[1], "length": 99}  # same outcome, another length: not reproduced
    rerun[2] = {**rerun[2], "success": False, "length": 80}  # outcome changed
    rerun[8] = {**rerun[8], "success": True, "fingerprint": "f1"}  # carrot: outcome changed, another checkpoint
    rerun.append(_record("tape", "vanilla", 700, True, 30))  # not in the published records: left out
    comparison = compare_reruns(rerun, _published())
    cells = {(c["task"], c["mode"]): c for c in comparison["cells"]}
    assert set(cells) == {("cube", "vanilla"), ("carrot", "rephrase")}
    assert cells["cube", "vanilla"] == {"task": "cube", "mode": "vanilla", "seed_block": "validation", "episodes": 6,
                                        "reproduced": 4, "outcome_changed": 1, "rerun_successes": 2,
                                        "published_successes": 3}  # fmt: skip
    assert cells["carrot", "rephrase"]["reproduced"] == 3 and cells["carrot", "rephrase"]["rerun_successes"] == 3
    assert comparison["total"] == {"episodes": 10, "reproduced": 7, "outcome_changed": 2, "rerun_successes": 5,
                                   "published_successes": 5}  # fmt: skip
    assert comparison["same_fingerprint"] == {"rephrase": False, "vanilla": True}
    by_mode = comparison["by_split"]["in_domain"]
    assert (by_mode["vanilla"]["pairs"], by_mode["vanilla"]["only_reference"], by_mode["vanilla"]["only_other"]) == (
        6, 0, 1)  # fmt: skip
    assert by_mode["vanilla"]["difference"] == pytest.approx(-100 / 6) and by_mode["vanilla"]["p"] == 1.0
    assert by_mode["rephrase"]["difference"] == pytest.approx(25.0)
    table = reruns_markdown(comparison)
    assert "| cube | vanilla | validation | 6 | 4 | 1 | 33.3 % | 50.0 % |" in table
    assert "| **all** |  |  | 10 | 7 | 2 | 50.0 % | 50.0 % |" in table
    assert "`rephrase` no, `vanilla` yes" in table
    assert "| in_domain | vanilla | 6 | 0 | 1 | -16.7 | 1 |" in table


def test_records_that_cannot_be_compared_are_refused():
    with pytest.raises(RecordError, match="share no episode"):
        compare_reruns([_record("cube", "vanilla", 900, True, 40)], _published())
    twice = [*_published(), _published()[0]]
    with pytest.raises(RecordError, match=r"the rerun's records hold the episode .* twice"):
        compare_reruns(twice, _published())
    with pytest.raises(RecordError, match=r"the published records hold the episode .* twice"):
        compare_reruns(_published(), twice)


def test_the_script_writes_the_comparison_and_its_table(tmp_path):
    for d in ("pub", "rerun"):
        (tmp_path / d).mkdir()
    published = write_episodes(_published(), tmp_path / "pub" / "episodes.jsonl")
    rerun = write_episodes(_published()[:3], tmp_path / "rerun" / "episodes.jsonl")
    out = tmp_path / "cmp" / "reruns.json"
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "compare_reruns.py"), f"--rerun={rerun}",
                          f"--published={published}", f"--output={out}"], capture_output=True, text=True)  # fmt: skip
    assert run.returncode == 0, run.stderr
    written = json.loads(out.read_text())
    assert (
        written["total"]["reproduced"] == 3
        and written["rerun"] == str(rerun)
        and written["published"] == str(published)
    )
    assert out.with_suffix(".md").read_text() == run.stdout.rstrip("\n") + "\n"


RESULTS = REPO / "docs" / "results"
COMMITTED = sorted(RESULTS.rglob("reruns.json"))


@pytest.mark.parametrize("path", COMMITTED, ids=[str(p.parent.relative_to(RESULTS)) for p in COMMITTED])
def test_committed_comparisons_are_what_their_episodes_give(path):
    written = json.loads(path.read_text())
    rerun, published = (load_episodes(REPO / written.pop(k)) for k in ("rerun", "published"))
    comparison = compare_reruns(rerun, published)
    assert written == json.loads(json.dumps(comparison))
    assert path.with_suffix(".md").read_text() == reruns_markdown(comparison)
