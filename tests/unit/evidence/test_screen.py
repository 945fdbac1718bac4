"""The OOD screen (lerobot_rl2.evidence.screen): the rule's known answers at its edges, the records it refuses, and
the committed screen reproduced from its committed episodes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_rl2.evidence.records import RecordError, write_episodes
from lerobot_rl2.evidence.screen import KEEP, kept_tasks, screen_table

REPO = Path(__file__).resolve().parents[3]
RESULTS = REPO / "docs" / "results"
# each run's screen, of its own base
SCREENS = [
    "piperx-small/older_expert/ood_screen",
    "piperx-small-kept/ood_screen",
    "piperx-small/ood_screen",
    "piperx-small_strong/ood_screen",
]


def _records(outcomes: dict[str, tuple[str, int, int]], **kw) -> list[dict]:
    """``outcomes``: task -> (split, successes, episodes)."""
    out = []
    for task, (split, k, n) in outcomes.items():
        for i in range(n):
            out.append({"suite": "piperx", "scale": "small", "task": task, "split": split, "mode": "vanilla",
                        "seed_block": "validation", "seed": 0, "start_seed": 700, "episode_index": i,
                        "env_seed": 700 + i, "success": i < k, "length": 5, "first_flagged_step": None,
                        "fingerprint": "f", **kw})  # fmt: skip
    return out


def test_the_rule_keeps_the_candidates_inside_its_range_edges_included(tmp_path):
    assert KEEP == (0.10, 0.70)
    recs = _records({"a": ("in_domain", 5, 10), "never": ("ood", 0, 10), "one": ("ood", 1, 10),
                     "seven": ("ood", 7, 10), "eight": ("ood", 8, 10), "half": ("ood", 10, 20)})  # fmt: skip
    assert kept_tasks(recs) == ["one", "seven", "half"]  # 10 % and 70 % are in; the in-domain task is no candidate
    table = screen_table(write_episodes(recs, tmp_path / "episodes.jsonl"), {"one": "shift"})
    assert "| one | ood | shift | 10.0 [1.8, 40.4] | 10 | yes |" in table  # Wilson 95 % of 1 / 10
    assert "| eight | ood |  | 80.0 [49.0, 94.3] | 10 | no |" in table
    assert "| a | in_domain |  | 50.0 [23.7, 76.3] | 10 | — |" in table
    assert table.rstrip().endswith("Kept: one, seven, half (3 of 5 candidates).")


@pytest.mark.parametrize(("field", "value"), [("seed_block", "test"), ("mode", "compose_adaptive")])
def test_the_screen_reads_the_base_alone_on_validation_seeds_only(tmp_path, field, value):
    recs = _records({"a": ("ood", 1, 2)}, **{field: value})
    with pytest.raises(RecordError, match=r"the screen reads the base alone \(vanilla\) on validation seeds only"):
        screen_table(write_episodes(recs, tmp_path / "episodes.jsonl"))


@pytest.mark.parametrize("screen", SCREENS)
def test_the_committed_screen_is_reproduced_from_its_episodes(tmp_path, screen):
    """``scripts/screen_ood_tasks.py --from_episodes`` on a copy of the committed episodes writes the committed
    screen.md, byte for byte."""
    screen = RESULTS / screen
    (tmp_path / "episodes.jsonl").write_bytes((screen / "episodes.jsonl").read_bytes())
    cmd = [
        sys.executable,
        str(REPO / "scripts" / "screen_ood_tasks.py"),
        f"--from_episodes={tmp_path / 'episodes.jsonl'}",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "screen.md").read_text() == (screen / "screen.md").read_text()


# as given, from the repo root
BASELINE = "--baseline=docs/results/piperx-small/older_expert/ood_screen/pilot/episodes.jsonl"
KEPT_BASELINE = "--baseline=docs/results/piperx-small-kept/ood_screen/pilot/episodes.jsonl"
NOVELTY_BASELINE = "--baseline=docs/results/piperx-small/ood_screen/pilot/episodes.jsonl"
STRONG_BASELINE = "--baseline=docs/results/piperx-small/ood_screen/pilot_novelty/episodes.jsonl"
PILOTS = [  # (folder, the mode every other is compared with, more rl2-report arguments)
    ("piperx-small/older_expert/ood_screen/pilot", "compose_always", ()),
    ("piperx-small/older_expert/ood_screen/pilot_rollouts", "compose_always", (BASELINE,)),
    ("piperx-small/older_expert/ood_screen/pilot_rollouts_critic", "compose_always", (BASELINE,)),
    ("piperx-small-kept/ood_screen/pilot", "compose_adaptive", ()),
    ("piperx-small-kept/ood_screen/pilot_rephrase_fallback", "compose_adaptive", (KEPT_BASELINE,)),
    ("piperx-small/ood_screen/pilot", "compose_adaptive", ()),
    ("piperx-small/ood_screen/pilot_novelty", "compose_adaptive", (NOVELTY_BASELINE,)),
    ("piperx-small_strong/ood_screen/pilot", "compose_adaptive", (STRONG_BASELINE,)),
]


@pytest.mark.parametrize(("folder", "reference", "extra"), PILOTS, ids=[p[0] for p in PILOTS])
def test_the_committed_pilot_is_reproduced_by_rl2_report(tmp_path, folder, reference, extra):
    """A pilot's page is ``rl2-report --reference=<its last pilot mode>`` of its committed episodes (a lever's pilot:
    with ``--baseline`` the pilot without it), byte for byte."""
    pilot = RESULTS / folder
    (tmp_path / "episodes.jsonl").write_bytes((pilot / "episodes.jsonl").read_bytes())
    cmd = [str(Path(sys.executable).parent / "rl2-report"), f"--episodes={tmp_path / 'episodes.jsonl'}",
           f"--reference={reference}", *extra]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("results.md", "results.json"):
        assert (tmp_path / name).read_text() == (pilot / name).read_text(), name


def test_the_screen_runs_at_the_scale_its_run_dir_was_made_at(tmp_path):
    import json

    (tmp_path / "base.done.json").write_text(json.dumps({"stage": "base", "scale_name": "small", "suite": "piperx"}))
    script = [sys.executable, str(REPO / "scripts" / "screen_ood_tasks.py"), f"--output_dir={tmp_path}"]
    done = subprocess.run(script, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and f"(rl2-pipeline --scale=small --output_dir={tmp_path})" in done.stderr
    done = subprocess.run([*script, "--scale=small_strong"], capture_output=True, text=True, timeout=300)
    refused = (f"{tmp_path} holds a --scale=small --suite=piperx run (base.done.json); this is "
               "--scale=small_strong --suite=piperx: give --scale=small --suite=piperx to resume it")  # fmt: skip
    assert done.returncode != 0 and refused in done.stderr


def test_the_screen_refuses_a_pilot_longer_than_the_screen():
    cmd = [sys.executable, str(REPO / "scripts" / "screen_ood_tasks.py"), "--output_dir=nowhere", "--episodes=20",
           "--pilot_modes=rephrase", "--pilot_episodes=50"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "the pilot's no more than the screen's" in done.stderr


def _screen_script():
    """``scripts/screen_ood_tasks.py`` as a module (scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("screen_ood_tasks", REPO / "scripts" / "screen_ood_tasks.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_a_compose_adaptive_pilot_runs_the_final_checkpoint_and_needs_the_alpha_stage(tmp_path):
    import json

    from lerobot_rl2.pipeline.config import PipelineConfig
    from lerobot_rl2.pipeline.runner import Pipeline

    script = _screen_script()
    pipe = Pipeline(PipelineConfig(output_dir=str(tmp_path), scale="small", suite="piperx"))
    assert script._pilot_ckpt(pipe, "rephrase") == pipe.verified_ckpt
    with pytest.raises(SystemExit, match=r"has not run: rl2-pipeline .* --stages='\[detector,alpha\]' first"):
        script._pilot_ckpt(pipe, "compose_adaptive")
    (tmp_path / "detector.done.json").write_text(json.dumps({"stage": "detector"}))
    (tmp_path / "alpha.done.json").write_text(json.dumps({"stage": "alpha", "alpha": 0.2}))
    assert script._pilot_ckpt(pipe, "compose_adaptive") == tmp_path / "alpha" / "pretrained_model"
    (tmp_path / "detector.done.json").write_text(json.dumps({"detector_problem": "too few failures"}))
    with pytest.raises(SystemExit, match="trained no detector"):
        script._pilot_ckpt(pipe, "compose_adaptive")


def test_pilot_tasks_must_be_screened_so_their_episodes_pair_with_the_screens():
    script = _screen_script()
    screened = ["cube_in_toolbox", "carrot_on_plate", "cube_in_toolbox_ood_prompt"]
    assert script.pilot_tasks("cube_in_toolbox,cube_in_toolbox_ood_prompt", screened) == [
        "cube_in_toolbox", "cube_in_toolbox_ood_prompt"]  # fmt: skip
    with pytest.raises(SystemExit, match=r"--pilot_tasks names \['tape_in_toolbox'\], which this screen does not run"):
        script.pilot_tasks("cube_in_toolbox,tape_in_toolbox", screened)


def test_pilot_args_run_in_a_folder_of_their_own_and_only_policy_arguments_are_taken():
    script = _screen_script()
    assert script.pilot_args(None, None) == ((), "pilot")
    assert script.pilot_args("--policy.sampling.compose_weight=0.25  --policy.temperature=1", "w025") == (
        ("--policy.sampling.compose_weight=0.25", "--policy.temperature=1"), "pilot_w025")  # fmt: skip
    with pytest.raises(SystemExit, match=r"--pilot_args has \['--eval.n_episodes=3'\]: give --policy.<field>=<value>"):
        script.pilot_args("--policy.sampling.compose_weight=0.25 --eval.n_episodes=3", "w")
    with pytest.raises(SystemExit, match="--pilot_args needs --pilot_name=<letters, digits, _> for its folder"):
        script.pilot_args("--policy.sampling.compose_weight=0.25", "../up")
    with pytest.raises(SystemExit, match="--pilot_name=w025 names a pilot with --pilot_args: give both, or neither"):
        script.pilot_args(None, "w025")
