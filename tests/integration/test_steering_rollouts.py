"""The steering head's rollouts: rl2-collect-rollouts --keep_images --like, rl2-extract-latents on rollouts (the demos'
reward convention with the rollouts' success labels) and rl2-merge-latents, on the bundled sim with a tiny base."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from eval_helpers import run_script

from lerobot_rl2.configs import bundled
from lerobot_rl2.data.extraction import CHUNK_REWARD, LATENT, META_FILE, NEXT_MASK
from lerobot_rl2.data.merging import merge_latent_datasets
from lerobot_rl2.data.rollouts import EPISODE_SUCCESS, RolloutError, _as_in, _step_success, env_seed

TASK_FILE = str(bundled("piperx_detector_smoke_tasks.yaml"))
TASKS = ["cube_on_towel_or_not", "carrot_on_plate_or_not"]
LENGTH = 20
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def _collect(base: Path, root: Path, *extra: str) -> None:
    run_script("collect_rollouts", f"--policy.path={base}", "--policy.n_action_steps=5", "--env.type=piperx",
               f"--env.task_file={TASK_FILE}", f"--env.episode_length={LENGTH}", "--env.image_size=32",
               f"--tasks=[{','.join(TASKS)}]", "--seeds=[0]", "--batch_size=4", f"--root={root}",
               *extra)  # fmt: skip


def _extract(source: Path, base: Path, out: Path, repo_id: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([str(BIN / "rl2-extract-latents"), f"--repo_id={repo_id}", f"--root={source}",
                        f"--base_policy_path={base}", f"--output_dir={out}", "--horizon=4", "--keep_images=false"],
                       capture_output=True, text=True, env=ENV, timeout=600)  # fmt: skip
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def _frames(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf = LeRobotDataset("local/any", root=root).hf_dataset.with_format("numpy")
    return {k: np.asarray(hf[k]) for k in columns}


@pytest.fixture(scope="module")
def made(tiny_base_dirs, tmp_path_factory):
    """Demos of one task, the tiny base's rollouts with their frames, both datasets' latents and their merge."""
    tmp = tmp_path_factory.mktemp("steering_rollouts")
    base = tiny_base_dirs["smolvla"]
    run_script("make_demos", f"--root={tmp / 'demos'}", "--repo_id=local/demos", "--tasks=[cube_in_toolbox]",
               "--episodes_per_task=2", "--image_size=32", "--use_videos=false")  # fmt: skip
    _collect(base, tmp / "rollouts", "--episodes_per_seed=4", "--keep_images=true", f"--like={tmp / 'demos'}")
    _extract(tmp / "demos", base, tmp / "demos_latents", "local/demos")
    _extract(tmp / "rollouts", base, tmp / "rollouts_latents", "local/rollouts")
    merge_latent_datasets([tmp / "demos_latents", tmp / "rollouts_latents"], tmp / "mixed", "local/mixed")
    return tmp


def test_kept_frames_are_the_envs_own_and_take_the_demos_names_and_robot_type(made):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.sim.env import PiperXEnv

    ds = LeRobotDataset("local/rollouts", root=made / "rollouts")
    demos = LeRobotDataset("local/demos", root=made / "demos")
    assert ds.meta.robot_type == demos.meta.robot_type == "piperx"
    for k in ("observation.state", "action", "observation.images.front", "observation.images.wrist"):
        assert ds.meta.features[k]["names"] == demos.meta.features[k]["names"]
    first = ds[0]  # episode 0 of seed 0 on the first task: its first frame is the env's reset observation
    env = PiperXEnv(TASKS[0], image_size=32, task_file=TASK_FILE, episode_length=LENGTH)
    obs, _ = env.reset(seed=env_seed(0, 0))
    env.close()
    for cam in ("front", "wrist"):
        stored = (first[f"observation.images.{cam}"] * 255).round().byte().permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(stored, obs["pixels"][cam])


def test_an_episode_the_env_ended_early_is_labelled_a_success(made):
    """The env ends an episode before its time limit only on success (terminate_on_success): LeRobot's vector env
    then reports that step in info['final_info'], and the label must come from there."""
    cols = _frames(made / "rollouts", ["episode_index", EPISODE_SUCCESS, "next.success"])
    ep = cols["episode_index"].reshape(-1)
    lengths = np.bincount(ep)
    label = np.array([cols[EPISODE_SUCCESS].reshape(-1)[ep == e][0] for e in range(len(lengths))])
    early = lengths < LENGTH
    assert early.any() and (~label).any()  # the task file makes both outcomes likely
    last = np.flatnonzero(np.r_[np.diff(ep) != 0, True])
    assert label[early].all() and cols["next.success"].reshape(-1)[last][early].all()
    # a success on the last step of the time limit is one too: the label is "succeeded at some step"
    np.testing.assert_array_equal(label, [cols["next.success"].reshape(-1)[ep == e].any() for e in range(len(label))])


def test_step_success_reads_the_final_step_of_an_env_that_just_ended():
    info = {"is_success": np.array([False, True, False]),
            "final_info": {"is_success": np.array([True, False, False])}}  # fmt: skip
    np.testing.assert_array_equal(_step_success(info, 3), [True, True, False])
    np.testing.assert_array_equal(_step_success({"is_success": np.array([False, True])}, 2), [False, True])


def test_rollouts_latents_follow_the_demos_reward_convention_with_their_labels(made):
    """A success: -1 per frame, 0 and terminal on its last 3; a failure: -1 everywhere, never terminal. The
    rollouts' own latents, env reward and labels are left out, so both derived datasets have the same columns."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    roll = LeRobotDatasetMetadata("local/r", root=made / "rollouts_latents")
    demo = LeRobotDatasetMetadata("local/d", root=made / "demos_latents")
    assert roll.features == demo.features
    assert not [k for k in roll.features if k.startswith(("rl2.", "observation.rl2.per_step", "next.success"))]
    cols = _frames(made / "rollouts_latents", ["episode_index", "next.reward", "next.done", NEXT_MASK])
    labels = _frames(made / "rollouts", ["episode_index", EPISODE_SUCCESS])
    ep = cols["episode_index"].reshape(-1)
    for e in np.unique(ep):
        n = int((ep == e).sum())
        success = bool(labels[EPISODE_SUCCESS].reshape(-1)[labels["episode_index"].reshape(-1) == e][0])
        tail = min(3, n) if success else 0
        np.testing.assert_array_equal(cols["next.reward"].reshape(-1)[ep == e], [-1.0] * (n - tail) + [0.0] * tail)
        np.testing.assert_array_equal(cols["next.done"].reshape(-1)[ep == e], [False] * (n - tail) + [True] * tail)
        assert (cols[NEXT_MASK].reshape(-1)[ep == e] == 1).all() != success  # a success's last chunks stop
    meta = json.loads((made / "rollouts_latents" / "meta" / META_FILE).read_text())
    assert meta["reward_source"].endswith("failed rollouts never terminal")


def test_the_merge_holds_every_frame_of_its_parts_in_order(made):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    cols = [LATENT, CHUNK_REWARD, NEXT_MASK, "action", "observation.state"]
    parts = [_frames(made / p, cols) for p in ("demos_latents", "rollouts_latents")]
    merged = _frames(made / "mixed", [*cols, "episode_index", "index"])
    for k in cols:
        np.testing.assert_array_equal(merged[k], np.concatenate([p[k] for p in parts]))
    n = sum(len(p[LATENT]) for p in parts)
    np.testing.assert_array_equal(merged["index"].reshape(-1), np.arange(n))
    meta = LeRobotDatasetMetadata("local/m", root=made / "mixed")
    assert meta.total_episodes == 2 + 2 * 4 and meta.total_frames == n
    assert set(meta.tasks.index) == {"put the red cube in the toolbox", "put the red cube on the towel",
                                     "put the carrot on the plate"}  # fmt: skip
    info = json.loads((made / "mixed" / "meta" / META_FILE).read_text())
    assert [p["frames"] for p in info["parts"]] == [len(p[LATENT]) for p in parts]
    stamp = (made / "mixed" / "meta" / "info.json").stat().st_mtime_ns
    merge_latent_datasets([made / "demos_latents", made / "rollouts_latents"], made / "mixed", "local/mixed")
    assert (made / "mixed" / "meta" / "info.json").stat().st_mtime_ns == stamp  # the same parts: nothing to do
    with pytest.raises(ValueError, match="holds a merge of other parts"):
        merge_latent_datasets([made / "rollouts_latents", made / "demos_latents"], made / "mixed", "local/mixed")


def _edited(made: Path, tmp_path: Path, edit) -> Path:
    """A copy of the rollouts' latents with ``edit`` applied to its (meta/rl2_latents.json, meta/info.json)."""
    part = tmp_path / "edited"
    shutil.copytree(made / "rollouts_latents", part)
    files = [part / "meta" / META_FILE, part / "meta" / "info.json"]
    tables = [json.loads(f.read_text()) for f in files]
    edit(*tables)
    for f, t in zip(files, tables, strict=True):
        f.write_text(json.dumps(t))
    return part


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m, i: m.update(horizon=3), r"the parts were extracted with different horizon \(\[4, 3\]\)"),
    (lambda m, i: m["identity"].update(base_fingerprint="0" * 16), r"the parts' latents come from different base "
                                                                   r"weights"),
    (lambda m, i: i.update(robot_type="so100"), r"is of robot type 'so100', .* of 'piperx': LeRobot merges one robot "
                                                r"type \(record rollouts with rl2-collect-rollouts --like=<demos "),
    (lambda m, i: i["features"]["action"].update(names=None), r"differ in the columns \['action'\]"),
])  # fmt: skip
def test_parts_that_do_not_fit_together_are_refused_naming_what_differs(made, tmp_path, edit, message):
    part = _edited(made, tmp_path, edit)
    with pytest.raises(ValueError, match=message):
        merge_latent_datasets([made / "demos_latents", part], tmp_path / "out", "local/out")
    assert not (tmp_path / "out").exists()


def test_a_folder_not_written_by_rl2_extract_latents_is_refused(made, tmp_path):
    with pytest.raises(ValueError, match=r"rollouts was not written by rl2-extract-latents \(no meta/rl2_latents"):
        merge_latent_datasets([made / "demos_latents", made / "rollouts"], tmp_path / "out", "local/out")


def test_rollouts_without_frames_get_a_clear_error_at_extraction(tiny_base_dirs, tmp_path):
    _collect(tiny_base_dirs["smolvla"], tmp_path / "plain", "--episodes_per_seed=1")
    r = _extract(tmp_path / "plain", tiny_base_dirs["smolvla"], tmp_path / "out", "local/plain", check=False)
    assert r.returncode != 0
    assert "holds rollouts without camera frames: collect them with `rl2-collect-rollouts --keep_images=true`" in (
        r.stderr
    )


def test_a_dataset_to_match_with_other_cameras_or_shapes_is_refused():
    ours = {"observation.images.front": {"dtype": "image", "shape": (32, 32, 3), "names": None},
            "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
            "action": {"dtype": "float32", "shape": (7,), "names": None}}  # fmt: skip
    like = {**ours, "observation.images.wrist": ours["observation.images.front"]}
    with pytest.raises(
        RolloutError,
        match=r"the env gives the cameras \['observation.images.front'\], the dataset "
        r"to match has \['observation.images.front', 'observation.images.wrist'\]",
    ):
        _as_in(ours, like)
    like = {**ours, "action": {"dtype": "float32", "shape": (6,), "names": ["a"] * 6}}
    with pytest.raises(RolloutError, match=r"action: the env gives shape \(7,\), the dataset to match has \(6,\)"):
        _as_in(ours, like)
    named = {**ours, "action": {**ours["action"], "names": list("abcdefg")}}
    assert _as_in(ours, named)["action"]["names"] == list("abcdefg")
