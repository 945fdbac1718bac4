"""The bundled PiperX simulator: kinematics vs piper_sdk, gym API, success detection, LeRobot env config."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from lerobot_rl2.configs import bundled
from lerobot_rl2.sim.env import PiperXEnv
from lerobot_rl2.sim.scene import JOINT_LIMITS
from lerobot_rl2.sim.tasks import TASKS, load_task_file, rephrased_tasks, save_task_file


@pytest.fixture(scope="module")
def env():
    e = PiperXEnv("cube_in_toolbox", image_size=32)
    yield e
    e.close()


def test_forward_kinematics_match_piper_sdk(env):
    from piper_sdk import C_PiperForwardKinematics

    fk = C_PiperForwardKinematics(0)  # the chain's zero convention (see lerobot_rl2.sim.scene)
    rng = np.random.default_rng(0)
    m, d = env.model, env.data
    for _ in range(25):
        lim = JOINT_LIMITS["piper"]
        q = rng.uniform(lim[:, 0], lim[:, 1])
        for i in range(6):
            d.qpos[env._qpos_adr(f"joint{i + 1}")] = q[i]
        mujoco.mj_kinematics(m, d)
        ours = d.xpos[m.body("link6").id]
        sdk = np.array(fk.CalFK(list(q))[-1][:3]) / 1000.0
        assert np.linalg.norm(ours - sdk) < 0.002, (q, ours, sdk)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_gymnasium_env_checker_passes(task):
    from gymnasium.utils.env_checker import check_env

    e = PiperXEnv(task, image_size=32)
    check_env(e, skip_render_check=True)
    obs, info = e.reset(seed=3)
    assert obs["pixels"]["front"].shape == (32, 32, 3) and obs["agent_pos"].shape == (7,)
    assert "is_success" in info and e.task_description == TASKS[task].instruction
    e.close()


@pytest.mark.parametrize("task", ["cube_in_toolbox", "carrot_on_plate", "green_cube_in_basket", "cube_on_towel"])
def test_success_is_detected_from_geometry(task):
    e = PiperXEnv(task, image_size=32)
    e.reset(seed=0)
    _, _, _, _, info = e.step(np.r_[e.joint_state()[:6], 0.05])
    assert info["is_success"] is False  # the object starts outside the container
    c = e.container_center()
    e._set_free("target", np.r_[c, 0.04], 0.0)
    e.data.qvel[:] = 0
    for _ in range(300):
        mujoco.mj_step(e.model, e.data)
    assert e.is_success()
    e._set_free("target", np.r_[c + np.array([0.2, 0.0]), 0.03], 0.0)  # next to it: not a success
    for _ in range(300):
        mujoco.mj_step(e.model, e.data)
    assert not e.is_success()
    e.close()


def test_randomized_poses_per_seed(env):
    a = env.reset(seed=1)[0]["agent_pos"], env.object_pos(), env.container_center()
    b = env.reset(seed=2)[0]["agent_pos"], env.object_pos(), env.container_center()
    c = env.reset(seed=1)[0]["agent_pos"], env.object_pos(), env.container_center()
    assert not np.allclose(a[1], b[1]) and not np.allclose(a[2], b[2])
    np.testing.assert_allclose(a[1], c[1])


def test_video_frames_at_the_observation_size_are_the_observations_own():
    """``video_size == image_size``: render() gives the front frame of the observation just returned (no second
    render); another size renders the same view afresh."""
    small, big = PiperXEnv("cube_in_toolbox", image_size=32, video_size=32), PiperXEnv("cube_in_toolbox", image_size=32)
    for e in (small, big):
        e.reset(seed=3)
    obs = small.reset(seed=3)[0]
    assert np.array_equal(small.render(), obs["pixels"]["front"]) and big.render().shape == (256, 256, 3)
    action = np.r_[small.joint_state()[:6] + 0.05, 0.03].astype(np.float32)
    obs = small.step(action)[0]
    frame = small.render()
    assert np.array_equal(frame, obs["pixels"]["front"]) and np.array_equal(frame, small.render_camera("front", 32))
    for e in (small, big):
        e.close()


def test_bad_actions_are_rejected(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="7 finite values"):
        env.step(np.full(7, np.nan))


def test_tasks_as_data_from_a_file(tmp_path):
    f = tmp_path / "tasks.yaml"
    f.write_text(
        "blue_ball_in_basket:\n"
        "  instruction: put the blue ball in the basket\n"
        "  object: {shape: sphere, size: [0.018], rgba: [0.1, 0.2, 0.9, 1]}\n"
        "  container: basket\n"
        "  split: custom\n"
    )
    tasks = load_task_file(f)
    e = PiperXEnv("blue_ball_in_basket", image_size=32, task_file=str(f))
    e.reset(seed=0)
    assert e.task_description == "put the blue ball in the basket" and tasks["blue_ball_in_basket"].split == "custom"
    e.close()
    f.write_text("oops:\n  instruction: x\n  object: {shape: box, size: [0.01], rgba: [1,0,0,1]}\n"
                 "  container: toolbox\n  colour: red\n")  # fmt: skip
    with pytest.raises(ValueError, match="unknown task fields"):
        load_task_file(f)


def test_rephrased_tasks_round_trip_through_a_task_file(tmp_path):
    from lerobot_rl2.data.rephrases import RephraseError, load_rephrases

    table = load_rephrases(bundled("rephrases_piperx.yaml"))
    variants = rephrased_tasks(["cube_in_toolbox", "carrot_on_plate"], table)
    cube = [v for k, v in variants.items() if k.startswith("cube_in_toolbox_rephrase")]
    assert [v.instruction for v in cube] == table["put the red cube in the toolbox"][1:]  # every rephrase, not itself
    assert all(v.object == TASKS["cube_in_toolbox"].object and v.container == "toolbox" for v in cube)
    back = load_task_file(save_task_file(variants, tmp_path / "t.yaml"))
    assert back == variants
    e = PiperXEnv("carrot_on_plate_rephrase3", image_size=32, task_file=str(tmp_path / "t.yaml"))
    e.reset(seed=0)
    assert e.task_description == table["put the carrot on the plate"][3]
    e.close()
    with pytest.raises(RephraseError, match="no rephrases of task 'tape_in_toolbox'"):
        rephrased_tasks(["tape_in_toolbox"], {k: v for k, v in table.items() if "tape" not in k})


def test_lerobot_env_config_builds_vector_envs():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.utils import env_to_policy_features

    import lerobot_rl2  # noqa: F401 - registers piperx

    cfg = EnvConfig.get_choice_class("piperx")(task="tape_in_toolbox", image_size=32)
    envs = cfg.create_envs(n_envs=2)
    vec = envs["piperx"][0]
    obs, _info = vec.reset(seed=[0, 1])
    assert obs["pixels"]["wrist"].shape == (2, 32, 32, 3)
    assert list(vec.call("task_description")) == [TASKS["tape_in_toolbox"].instruction] * 2
    assert vec.call("_max_episode_steps")[0] == 120
    feats = env_to_policy_features(cfg)
    assert feats["observation.images.front"].shape == (3, 32, 32) and feats["observation.state"].shape == (7,)
    vec.close()


def test_lerobot_eval_runs_rl2_on_piperx_and_reports_zero_for_a_random_policy(tiny_base_dirs, tmp_path):
    """The whole LeRobot path: --policy.path=<rl2 dir> --env.type=piperx. A random tiny base never succeeds,
    so pc_success must be 0 (LeRobot 0.6.1 would report 100 if the env forgot info['is_success'])."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors

    policy = RL2Policy(RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False))
    rl2_dir = tmp_path / "rl2"
    policy.save_pretrained(rl2_dir)
    for proc in make_rl2_pre_post_processors(policy.config):
        proc.save_pretrained(rl2_dir)
    out = tmp_path / "eval"
    r = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={rl2_dir}", "--env.type=piperx",
         "--env.task=carrot_on_plate", "--env.image_size=32", "--env.episode_length=20", "--eval.n_episodes=2",
         "--eval.batch_size=2", "--policy.device=cpu", f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["pc_success"] == 0.0 and info["overall"]["n_episodes"] == 2


@pytest.fixture(scope="module")
def never_succeeding_rl2(tiny_base_dirs, tmp_path_factory):
    from eval_helpers import save_rl2

    from lerobot_rl2 import RL2Config, RL2Policy

    policy = RL2Policy(RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), push_to_hub=False))
    return save_rl2(policy, tmp_path_factory.mktemp("rl2_pi0"))


@pytest.mark.parametrize("task", list(TASKS))
def test_lerobot_eval_runs_on_every_task(task, never_succeeding_rl2, tmp_path):
    """lerobot-eval --env.task=<task> for every bundled task (in-process CLI): 0 % for a random tiny base and an
    episode video per rendered episode."""
    from eval_helpers import lerobot_eval

    info = lerobot_eval(never_succeeding_rl2, tmp_path, task=task, episodes=2, episode_length=10)
    assert info["overall"]["pc_success"] == 0.0 and info["overall"]["n_episodes"] == 2
    assert all(Path(v).is_file() for v in info["overall"]["video_paths"])


@pytest.mark.parametrize("task", [n for n, t in TASKS.items() if t.split == "in_domain"])
def test_scripted_expert_succeeds(task):
    """The expert is the demo source: >= 9 of 10 seeds here (scripts/expert_success.py runs 100)."""
    from lerobot_rl2.sim.expert import ScriptedExpert, run_episode

    e = PiperXEnv(task, image_size=32)
    expert = ScriptedExpert(seed=0)
    assert sum(run_episode(e, expert, seed) for seed in range(10)) >= 9
    e.close()


def test_make_demos_writes_a_resumable_dataset_that_lerobot_trains_on(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.scripts.make_demos import MakeDemosConfig, run

    root = tmp_path / "demos"
    cfg = MakeDemosConfig(root=str(root), tasks=["cube_in_toolbox", "carrot_on_plate"], episodes_per_task=1,
                          image_size=32, use_videos=False)  # fmt: skip
    run(cfg)
    cfg.episodes_per_task = 2
    run(cfg)  # resumes: one more episode per task, none re-recorded
    ds = LeRobotDataset("local/piperx_demos", root=root)
    assert ds.meta.total_episodes == 4
    frame = ds[0]
    assert frame["observation.images.front"].shape == (3, 32, 32) and frame["action"].shape == (7,)
    assert {ds[i]["task"] for i in range(len(ds))} == {TASKS["cube_in_toolbox"].instruction,
                                                       TASKS["carrot_on_plate"].instruction}  # fmt: skip
    r = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=act",
         "--policy.pretrained_backbone_weights=null", "--policy.dim_model=32", "--policy.dim_feedforward=64",
         "--policy.n_heads=2", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.chunk_size=5",
         "--policy.n_action_steps=5", "--policy.latent_dim=8", "--policy.n_vae_encoder_layers=1",
         "--policy.push_to_hub=false", "--policy.device=cpu", "--dataset.repo_id=local/piperx_demos",
         f"--dataset.root={root}", "--steps=2", "--batch_size=2", "--num_workers=0", f"--output_dir={tmp_path / 'act'}",
         "--wandb.enable=false"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "act" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()


def test_make_demos_cycles_instruction_phrasings_and_resumes_across_them(tmp_path):
    """--instructions_path: episode k of a task gets phrasing k mod n (the instruction first); resuming counts the
    episodes of every phrasing, so nothing is re-recorded."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.scripts.make_demos import MakeDemosConfig, run

    table = tmp_path / "phrasings.yaml"
    instr = TASKS["cube_in_toolbox"].instruction
    table.write_text(f"{instr}:\n  - drop the red cube into the toolbox\n  - the red cube should go in the toolbox\n")
    cfg = MakeDemosConfig(root=str(tmp_path / "d"), tasks=["cube_in_toolbox"], episodes_per_task=2, image_size=32,
                          use_videos=False, instructions_path=str(table))  # fmt: skip
    run(cfg)
    cfg.episodes_per_task = 4
    run(cfg)
    ds = LeRobotDataset("local/piperx_demos", root=tmp_path / "d")
    per_episode = [t[0] for t in ds.meta.episodes["tasks"]]
    assert per_episode == [instr, "drop the red cube into the toolbox", "the red cube should go in the toolbox", instr]


@pytest.mark.parametrize("name", [n for n, t in TASKS.items() if t.split == "shift"])
def test_a_shift_task_changes_one_field_of_its_in_domain_task_outside_its_range(name):
    """A visual or placement shift keeps the in-domain task's instruction, object and container, and moves one field
    of its scene out of the range the demos were recorded in."""
    from dataclasses import asdict

    shift = TASKS[name]
    source = next(t for t in TASKS.values() if t.split == "in_domain" and name.startswith(t.name + "_"))
    changed = {k for k, v in asdict(shift).items() if v != asdict(source)[k]} - {"name", "split"}
    assert len(changed) == 1 and shift.instruction == source.instruction
    (field,) = changed
    new, old = getattr(shift, field), getattr(source, field)
    if field == "light":  # dimmer than any demo
        assert new[1] < old[0]
    elif field.endswith("_xy"):  # some positions no demo had
        assert any(hi > o_hi or lo < o_lo for (lo, hi), (o_lo, o_hi) in zip(new, old, strict=True))
    else:  # a colour no demo had
        assert field == "container_rgba"
