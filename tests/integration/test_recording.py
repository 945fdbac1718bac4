"""Crash-safe recording: a recorder killed anywhere (SIGKILL, SIGTERM, Ctrl-C) re-runs to the dataset an
uninterrupted run writes (``lerobot_rl2/data/recording.py``, ``rl2-make-demos``, ``rl2-collect-rollouts``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_rl2.configs import bundled
from lerobot_rl2.data.recording import FAULT_ENV, CrashSafeRecorder, RecordingError, journal_dir, recover

BIN = Path(sys.executable).parent
DEMOS = ["--tasks=[cube_in_toolbox]", "--episodes_per_task=3", "--image_size=16", "--use_videos=false"]
FEATURES = {"observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]}}


def _rows(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def content(root: Path) -> dict:
    """Everything a reader gets from the dataset: frames (images as their PNG bytes), episode index, info, tasks;
    stats separately (compared to float precision)."""
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    out = {"files": files, "info": json.loads((root / "meta" / "info.json").read_text())}
    for rel in files:
        if rel.endswith(".parquet"):
            out[rel] = _rows(root / rel)
    return out


def assert_same_dataset(got: Path, want: Path) -> None:
    a, b = content(got), content(want)
    assert a["files"] == b["files"]
    assert a == b
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (got, want))
    assert sa.keys() == sb.keys()
    for k in sa:
        for s in sa[k]:
            np.testing.assert_allclose(np.asarray(sa[k][s]), np.asarray(sb[k][s]), rtol=1e-9, atol=1e-12)
    assert not journal_dir(got).exists()


def make_demos(root: Path, fault: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != FAULT_ENV} | ({FAULT_ENV: fault} if fault else {})
    return subprocess.run([str(BIN / "rl2-make-demos"), f"--root={root}", *DEMOS], capture_output=True, text=True,
                          env=env, timeout=600)  # fmt: skip


@pytest.fixture(scope="module")
def reference_demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ref") / "demos"
    r = make_demos(root)
    assert r.returncode == 0, r.stderr[-3000:]
    return root


@pytest.mark.parametrize(("fault", "sig"), [("frame:60", signal.SIGKILL), ("saved:2", signal.SIGTERM),
                                            ("finalized:1", signal.SIGKILL)])  # fmt: skip
def test_make_demos_killed_mid_episode_mid_save_or_after_finalize_resumes_exactly(reference_demos, tmp_path, fault,
                                                                                   sig):  # fmt: skip
    root = tmp_path / "demos"
    killed = make_demos(root, f"{fault}:TERM" if sig == signal.SIGTERM else fault)
    assert killed.returncode == -sig, killed.stderr[-2000:]
    assert journal_dir(root).is_dir()  # the unit in flight was not committed
    r = make_demos(root)
    assert r.returncode == 0, r.stderr[-3000:]
    assert_same_dataset(root, reference_demos)


def _collect(base: Path, root: Path, fault: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != FAULT_ENV} | ({FAULT_ENV: fault} if fault else {})
    return subprocess.run(
        [str(BIN / "rl2-collect-rollouts"), f"--policy.path={base}", "--policy.n_action_steps=5", "--env.type=piperx",
         f"--env.task_file={bundled('piperx_detector_smoke_tasks.yaml')}", "--env.terminate_on_success=false",
         "--env.episode_length=10", "--env.image_size=16", "--tasks=[cube_on_towel_or_not]", "--episodes_per_seed=4",
         "--seeds=[0]", "--batch_size=2", f"--root={root}"],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip


def test_collect_rollouts_killed_in_its_second_group_resumes_exactly(tiny_base_dirs, tmp_path):
    base = tiny_base_dirs["smolvla"]
    want = tmp_path / "ref"
    assert (r := _collect(base, want)).returncode == 0, r.stderr[-3000:]
    root = tmp_path / "rollouts"
    killed = _collect(base, root, "saved:2")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert (r := _collect(base, root)).returncode == 0, r.stderr[-3000:]
    assert_same_dataset(root, want)


def _episode(ds, value: float, n: int = 3) -> None:
    for i in range(n):
        ds.add_frame({"observation.state": np.array([value, i], np.float32), "task": f"task {value}"})
    ds.save_episode()


def test_ctrl_c_inside_a_unit_rolls_it_back_and_the_rerun_matches(tmp_path):
    straight = CrashSafeRecorder(tmp_path / "straight", "local/t", fps=10, features=FEATURES, use_videos=False)
    for v in (1.0, 2.0, 3.0):
        with straight.unit() as ds:
            _episode(ds, v)
    root = tmp_path / "interrupted"
    rec = CrashSafeRecorder(root, "local/t", fps=10, features=FEATURES, use_videos=False)
    with rec.unit() as ds:
        _episode(ds, 1.0)
    with pytest.raises(KeyboardInterrupt), rec.unit() as ds:
        _episode(ds, 2.0)
        raise KeyboardInterrupt
    assert rec.read().meta.total_episodes == 1 and not journal_dir(root).exists()
    rec = CrashSafeRecorder(root, "local/t", fps=10, features=FEATURES, use_videos=False)
    for v in (2.0, 3.0):
        with rec.unit() as ds:
            _episode(ds, v)
    assert_same_dataset(root, tmp_path / "straight")


def test_a_kill_before_the_first_episode_is_in_leaves_nothing(tmp_path):
    root = tmp_path / "ds"
    rec = CrashSafeRecorder(root, "local/t", fps=10, features=FEATURES, use_videos=False)
    with pytest.raises(RuntimeError, match="boom"), rec.unit() as ds:
        _episode(ds, 1.0)
        raise RuntimeError("boom")
    assert not root.exists() and not journal_dir(root).exists()


def test_leftovers_of_an_interrupted_snapshot_or_commit_are_dropped(tmp_path):
    root = tmp_path / "ds"
    rec = CrashSafeRecorder(root, "local/t", fps=10, features=FEATURES, use_videos=False)
    with rec.unit() as ds:
        _episode(ds, 1.0)
    before = content(root)
    for suffix in (".tmp", ".done"):  # a snapshot or a commit killed half way
        (journal_dir(root).with_name(journal_dir(root).name + suffix) / "meta_copy").mkdir(parents=True)
    assert recover(root) is False
    assert content(root) == before and not list(tmp_path.glob(".ds.rl2-journal*"))


def test_a_partly_written_dataset_without_journal_is_refused_with_what_to_do(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    ds = LeRobotDataset.create(repo_id="local/t", root=root, fps=10, features=FEATURES, use_videos=False)
    _episode(ds, 1.0)  # LeRobot's own writer, killed before its finalize: open files, no episode index
    msg = rf"{root} holds a partly written LeRobotDataset \(ArrowInvalid: .*no rl2 journal .* move {root} away"
    with pytest.raises(RecordingError, match=msg):
        CrashSafeRecorder(root, "local/t").dataset()
    ds.finalize()
    index = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    index[0].rename(tmp_path / "index.parquet")
    with pytest.raises(RecordingError, match=r"info.json: 1 episodes, 3 frames; on disk: 0 indexed episodes, 3 frames"):
        CrashSafeRecorder(root, "local/t").dataset()
    (tmp_path / "index.parquet").rename(index[0])
    assert CrashSafeRecorder(root, "local/t").dataset().meta.total_episodes == 1  # whole again: resumes


def test_rl2_pipeline_killed_in_its_demos_stage_resumes_exactly(tmp_path):
    """The pipeline's own demos stage (rl2-make-demos as it runs it) killed mid-recording: re-running the pipeline
    ends with the demos an uninterrupted pipeline records."""

    def pipeline(out: Path, fault: str | None = None) -> subprocess.CompletedProcess:
        env = {k: v for k, v in os.environ.items() if k != FAULT_ENV} | ({FAULT_ENV: fault} if fault else {})
        return subprocess.run([str(BIN / "rl2-pipeline"), "--scale=smoke", "--stages=[demos]", f"--output_dir={out}"],
                              capture_output=True, text=True, env=env, timeout=900)  # fmt: skip

    assert (r := pipeline(tmp_path / "straight")).returncode == 0, r.stderr[-3000:]
    killed = pipeline(tmp_path / "killed", "saved:4")
    assert killed.returncode != 0 and "rl2-make-demos" in killed.stderr + killed.stdout
    assert (r := pipeline(tmp_path / "killed")).returncode == 0, r.stderr[-3000:]
    assert "no results yet: the report stage writes results.md" in r.stdout
    assert_same_dataset(tmp_path / "killed" / "demos", tmp_path / "straight" / "demos")
