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

from lerobot_rl2.data.extraction import RewardConvention, convention_rewards, td_table
from lerobot_rl2.data.inputs import open_dataset
from lerobot_rl2.data.recording import RecordingError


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
    reward, done, ends = td_table(_meta([3, 4]))
    want_reward, want_done = convention_rewards(np.array([0, 0, 0, 1, 1, 1, 1]), RewardConvention())
    np.testing.assert_array_equal(reward, want_reward)
    np.testing.assert_array_equal(done, want_done)
    np.testing.assert_array_equal(ends, [2, 2, 2, 6, 6, 6, 6])
    own = [0.5, 1.0, 2.0, 0.0, 0.0, 3.0, 1.0]
    _write_rewards(tmp_path / "own", own, [0, 0, 1, 0, 0, 0, 1])
    reward, done, _ = td_table(_meta([3, 4], tmp_path / "own", **{"next.reward": {}}))
    np.testing.assert_array_equal(reward, own)
    np.testing.assert_array_equal(done, [0, 0, 1, 0, 0, 0, 1])
    _write_rewards(tmp_path / "half", own)
    with pytest.raises(ValueError, match=r"half has next.reward but no next.done: chunked-TD targets need both"):
        td_table(_meta([3, 4], tmp_path / "half", **{"next.reward": {}}))


BIN = Path(sys.executable).parent


def _cases(tmp: Path) -> list[tuple[str, list[str], str]]:
    """(command, arguments, what the last line says) for bad inputs caught before any work."""
    a_file = tmp / "a_file"  # a file where a folder is expected (the test writes it)
    missing = tmp / "missing"
    return [
        ("rl2-pipeline", ["--scale=smal"], r"rl2-pipeline: error: --scale='smal': choose one of \['paper', 'small'"),
        ("rl2-pipeline", ["--stages=[demos,evals]"], r"unknown --stages / --redo \['evals'\]; stages are \['demos'"),
        ("rl2-pipeline", ["--jobs=0"], r"--jobs=0: give at least 1"),
        (
            "rl2-pipeline",
            [f"--output_dir={tmp / 'p'}", "--stages=[eval,report]"],
            r"stage eval reads what stage alpha writes, and alpha has not run in .*: add it to --stages",
        ),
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

    target = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"]["scripts"][command]
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


CASE_IDS = [f"{i}-{c}" for i, (c, _, _) in enumerate(_cases(Path("tmp")))]


@pytest.mark.parametrize("case", range(len(CASE_IDS)), ids=CASE_IDS)
def test_bad_command_lines_are_refused_with_a_clear_message(case, tmp_path, monkeypatch, capsys):
    """Each case fails before any work with a deliberate error (the rl2-* commands print it as their one last line,
    see the next test); run in this process, through each command's entry point."""
    from lerobot_rl2.scripts import user_error

    (tmp_path / "a_file").write_text("not a folder")
    command, args, message = _cases(tmp_path)[case]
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
    assert re.search(message, got), f"{command} {args}: {got!r}"
    assert not (tmp_path / "d").exists()  # refused before anything was written


def test_a_bad_command_line_ends_with_one_line_and_no_traceback(tmp_path):
    """As a user runs them: the message is the last line, with no traceback before it (RL2_TRACEBACK=1 shows one)."""
    env = {k: v for k, v in os.environ.items() if k != "RL2_TRACEBACK"}
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--scale=smal"], capture_output=True, text=True, env=env,
                       timeout=300, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        "rl2-pipeline: error: --scale='smal': choose one of ['paper', 'small', 'small_strong', 'smoke']",
        "(RL2_TRACEBACK=1 shows the traceback)",
    ]
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--scale=smal"], capture_output=True, text=True,
                       env={**env, "RL2_TRACEBACK": "1"}, timeout=300, cwd=tmp_path)  # fmt: skip
    assert "Traceback" in r.stderr and "choose one of" in r.stderr


GOOD_TASK = {"instruction": "put the cube in the toolbox", "container": "toolbox",
             "object": {"shape": "box", "size": [0.015, 0.015, 0.015], "rgba": [1, 0, 0, 1]}}  # fmt: skip


@pytest.mark.parametrize(("change", "message"), [
    ({"object": {**GOOD_TASK["object"], "size": [0.01, "a", 0.01]}},
     r"object.size \(a box\) must be a list of 3 numbers, got \[0.01, 'a', 0.01\]"),
    ({"object": {**GOOD_TASK["object"], "shape": "cone"}}, r"object.shape='cone': choose one of \['box'"),
    ({"object": {**GOOD_TASK["object"], "rgba": [1, 0, 0]}}, r"object.rgba must be a list of 4 numbers"),
    ({"object": {**GOOD_TASK["object"], "mass": 0}}, r"object.mass must be a positive number"),
    ({"object": "cube"}, r"object must be a mapping with shape, size and rgba"),
    ({"object_xy": [[0.3, 0.2], [0.0, 0.1]]}, r"object_xy\[0\] is a range \[low, high\] and its low 0.3 is above its "
                                              r"high 0.2"),
    ({"light": [0.5]}, r"light must be a list of 2 numbers"),
    ({"container": "bucket"}, r"container='bucket': choose one of \['toolbox', 'basket', 'plate', 'towel'\]"),
    ({"max_steps": -1}, r"max_steps must be a positive integer, got -1"),
    ({"container": None, "_drop": "container"}, r"missing task fields \['container'\]"),
    ({"wheels": 4}, r"unknown task fields \['wheels'\]"),
    ({"distractors": {"tape": {"shape": "cylinder", "size": [0.02], "rgba": [1, 1, 0, 1]}}},
     r"distractors\['tape'\].size \(a cylinder\) must be a list of 2 numbers"),
])  # fmt: skip
def test_task_file_errors_name_the_file_the_task_and_the_field(tmp_path, change, message):
    import yaml

    from lerobot_rl2.sim.tasks import TaskSpecError, load_task_file

    task = {**GOOD_TASK, **{k: v for k, v in change.items() if not k.startswith("_")}}
    task.pop(change.get("_drop", "_none"), None)
    path = tmp_path / "tasks.yaml"
    path.write_text(yaml.safe_dump({"good": GOOD_TASK, "bad": task}))
    with pytest.raises(TaskSpecError, match=rf"{path}: task 'bad': {message}"):
        load_task_file(path)


def test_a_task_file_that_is_not_yaml_or_not_a_mapping_is_named(tmp_path):
    from lerobot_rl2.sim.tasks import TaskSpecError, load_task_file

    (tmp_path / "a.yaml").write_text("good: [unclosed")
    with pytest.raises(TaskSpecError, match=r"a.yaml is not valid YAML"):
        load_task_file(tmp_path / "a.yaml")
    (tmp_path / "b.yaml").write_text("- just\n- a list\n")
    with pytest.raises(TaskSpecError, match=r"b.yaml must map task names to their fields, got list"):
        load_task_file(tmp_path / "b.yaml")
    (tmp_path / "c.yaml").write_text("good: 3\n")
    with pytest.raises(TaskSpecError, match=r"c.yaml: task 'good': a task must be a mapping of its fields, got 3"):
        load_task_file(tmp_path / "c.yaml")


def test_a_truncated_weights_file_is_named_before_loading(tiny_base_dirs, tmp_path):
    import shutil

    from lerobot_rl2.bases.loading import BaseCheckpointError, load_base_policy

    base = tmp_path / "base"
    shutil.copytree(tiny_base_dirs["pi0"], base)
    weights = base / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1000])  # a download cut short
    with pytest.raises(BaseCheckpointError, match=rf"Base VLA weights '{weights}' is truncated: \d+ bytes, its header "
                                                  r"needs \d+; .*save or download it again"):  # fmt: skip
        load_base_policy(base)
    weights.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(BaseCheckpointError, match=rf"'{weights}' is not a readable safetensors file"):
        load_base_policy(base)


def test_a_garbage_or_missing_qam_pickle_is_named(tmp_path):
    from lerobot_rl2.heads.qam_import import load_qam_pickle

    (tmp_path / "params.pkl").write_bytes(b"this is not a pickle")
    with pytest.raises(ValueError, match=r"params.pkl is not a QAM checkpoint pickle \(UnpicklingError"):
        load_qam_pickle(tmp_path / "params.pkl")
    with pytest.raises(FileNotFoundError, match=r"--pickle=.*nope.pkl does not exist"):
        load_qam_pickle(tmp_path / "nope.pkl")
