"""Bad inputs get a clear, early error that names the input and what to do (no Hub detour, no silent fallback)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from lerobot_rl2.inputs import open_dataset
from lerobot_rl2.latent_extraction import RewardConvention, convention_rewards
from lerobot_rl2.modeling_rl2 import RL2Policy
from lerobot_rl2.recording import RecordingError


def test_a_local_dataset_root_that_does_not_exist_is_named_not_sent_to_the_hub(tmp_path):
    msg = rf"--root={tmp_path / 'nope'} does not exist: give the folder of a local LeRobotDataset \(the one that holds"
    with pytest.raises(FileNotFoundError, match=msg):
        open_dataset("local/x", tmp_path / "nope", "--root")


def test_a_folder_that_is_not_a_dataset_or_half_written_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"--dataset_root=.*empty is not a LeRobotDataset: it has no "
                                                r"meta/info.json"):  # fmt: skip
        open_dataset("local/x", tmp_path / "empty", "--dataset_root")
    (tmp_path / "half" / "meta").mkdir(parents=True)
    (tmp_path / "half" / "meta" / "info.json").write_text('{"total_episodes": 2, "total_frames": 10}')
    with pytest.raises(RecordingError, match=r"half holds a partly written LeRobotDataset \(info.json: 2 episodes, "
                                             r"10 frames; on disk: 0 indexed episodes, 0 frames\)"):  # fmt: skip
        open_dataset("local/x", tmp_path / "half", "--root")


def _meta(lengths: list[int], root=None, **features) -> types.SimpleNamespace:
    to = np.cumsum(lengths)
    return types.SimpleNamespace(root=root, features=features, episodes={"dataset_from_index": list(to - lengths),
                                                                         "dataset_to_index": list(to)})  # fmt: skip


def _write_rewards(root, reward, done=None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "data" / "chunk-000").mkdir(parents=True)
    cols = {"index": list(range(len(reward)))[::-1], "next.reward": list(reward)[::-1]}  # stored out of order
    if done is not None:
        cols["next.done"] = list(done)[::-1]
    pq.write_table(pa.table(cols), root / "data" / "chunk-000" / "file-000.parquet")


def test_on_the_fly_targets_use_the_datasets_rewards_or_the_convention(tmp_path):
    reward, done, ends = RL2Policy._td_table(types.SimpleNamespace(), _meta([3, 4]))
    want_reward, want_done = convention_rewards(np.array([0, 0, 0, 1, 1, 1, 1]), RewardConvention())
    np.testing.assert_array_equal(reward, want_reward)
    np.testing.assert_array_equal(done, want_done)
    np.testing.assert_array_equal(ends, [2, 2, 2, 6, 6, 6, 6])
    own = [0.5, 1.0, 2.0, 0.0, 0.0, 3.0, 1.0]
    _write_rewards(tmp_path / "own", own, [0, 0, 1, 0, 0, 0, 1])
    reward, done, _ = RL2Policy._td_table(
        types.SimpleNamespace(), _meta([3, 4], tmp_path / "own", **{"next.reward": {}})
    )
    np.testing.assert_array_equal(reward, own)
    np.testing.assert_array_equal(done, [0, 0, 1, 0, 0, 0, 1])
    _write_rewards(tmp_path / "half", own)
    with pytest.raises(ValueError, match=r"half has next.reward but no next.done: chunked-TD targets need both"):
        RL2Policy._td_table(types.SimpleNamespace(), _meta([3, 4], tmp_path / "half", **{"next.reward": {}}))


BIN = Path(sys.executable).parent


def _cases(tmp: Path) -> list[tuple[str, list[str], str]]:
    """(command, arguments, what the last line says) for bad inputs caught before any work."""
    a_file = tmp / "a_file"
    a_file.write_text("not a folder")
    missing = tmp / "missing"
    return [
        ("rl2-pipeline", ["--scale=smal"], r"rl2-pipeline: error: --scale='smal': choose one of \['paper', 'small'"),
        ("rl2-pipeline", ["--stages=[demos,evals]"], r"unknown --stages / --redo \['evals'\]; stages are \['demos'"),
        ("rl2-pipeline", ["--jobs=0"], r"--jobs=0: give at least 1"),
        ("rl2-pipeline", [f"--output_dir={a_file}/run"], r"--output_dir=.*a_file/run cannot be created: .* is a file"),
        ("rl2-make-demos", ["--episodes_per_task=0"], r"--episodes_per_task=0: give a positive number"),
        ("rl2-make-demos", [f"--root={tmp / 'd'}", "--tasks=[nope]"], r"unknown piperx task 'nope'; known: \["),
        ("rl2-make-demos", [f"--root={a_file}/demos"], r"--root=.*a_file/demos cannot be created"),
        (
            "rl2-make-demos",
            [f"--root={tmp / 'd'}", "--instructions_path=configs/rephrases_piperx.yaml"],
            r"--policy.rephrases_path='configs/rephrases_piperx.yaml' does not exist .*rl2:rephrases_piperx.yaml",
        ),
        (
            "rl2-collect-rollouts",
            ["--episodes_per_seed=0", "--policy.path=x", "--env.type=piperx"],
            r"--episodes_per_seed=0: give a positive number",
        ),
        ("rl2-collect-rollouts", ["--seeds=[]", "--policy.path=x", "--env.type=piperx"], r"--seeds is empty"),
        (
            "rl2-extract-latents",
            ["--repo_id=x", f"--root={missing}", "--base_policy_path=b", f"--output_dir={tmp}/o"],
            rf"--root={missing} does not exist: give the folder of a local LeRobotDataset",
        ),
        (
            "rl2-extract-latents",
            ["--repo_id=x", "--base_policy_path=b", f"--output_dir={a_file}/o"],
            r"--output_dir=.*a_file/o cannot be created",
        ),
        (
            "rl2-train-verifier",
            [f"--dataset_root={missing}", "--policy.path=x", f"--output_dir={tmp}/v"],
            rf"--dataset_root={missing} does not exist",
        ),
        ("rl2-train-detector", ["--rollouts=[r]", f"--output_dir={a_file}/det"], r"--output_dir=.*cannot be created"),
        ("rl2-convert-checkpoint", [f"--path={missing}"], r"holds no config.json: give an rl2 checkpoint folder"),
        ("rl2-report", [f"--episodes={missing}.jsonl"], r"no such episodes file"),
    ]


def _entry_point(command: str):
    import importlib
    import tomllib

    target = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"][command]
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def test_bad_command_lines_are_refused_with_a_clear_message(tmp_path, monkeypatch, capsys):
    """Every case fails before any work with a deliberate error (the rl2-* commands print it as their one last line,
    see the next test); run in this process, through each command's entry point."""
    from lerobot_rl2.scripts import user_error

    failures = []
    for command, args, message in _cases(tmp_path):
        monkeypatch.setattr(sys, "argv", [command, *args])
        try:
            out = _entry_point(command)()
        except SystemExit as e:  # the commands that print their own one-line error
            got = str(e.code) if not isinstance(e.code, int) else capsys.readouterr().err.strip().splitlines()[-1]
        except BaseException as e:
            error = user_error(e)
            got = f"{command}: error: {error}" if error is not None else f"NOT A USER ERROR: {e!r}"
        else:
            got = f"no error (returned {out!r})"
        if not re.search(message, got):
            failures.append(f"{command} {args}: {got!r}")
    assert not failures, "\n".join(failures)
    assert not (tmp_path / "d").exists()  # refused before anything was written


def test_a_bad_command_line_ends_with_one_line_and_no_traceback(tmp_path):
    """As a user runs them: the message is the last line, with no traceback before it (RL2_TRACEBACK=1 shows one)."""
    env = {k: v for k, v in os.environ.items() if k != "RL2_TRACEBACK"}
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--scale=smal"], capture_output=True, text=True, env=env,
                       timeout=300, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        "rl2-pipeline: error: --scale='smal': choose one of ['paper', 'small', 'smoke']",
        "(RL2_TRACEBACK=1 shows the traceback)",
    ]
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--scale=smal"], capture_output=True, text=True,
                       env={**env, "RL2_TRACEBACK": "1"}, timeout=300, cwd=tmp_path)  # fmt: skip
    assert "Traceback" in r.stderr and "choose one of" in r.stderr
