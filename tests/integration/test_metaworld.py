"""LeRobot's Meta-World suite with this plugin: the MuJoCo-4 fix (in-process and in async workers), the scripted-expert
demos (what the base is trained on is what it sees at evaluation), and ``rl2-pipeline --suite=metaworld`` end to end
(outputs well-formed, not their values)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from lerobot_rl2.patches import install
from lerobot_rl2.pipeline import SUITES, PipelineConfig

install("metaworld")  # what the rl2-* commands do, and LEROBOT_RL2_PATCHES=metaworld asks of lerobot-eval

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
TASK = "button-press-v3"


def _env_cfg(task: str = TASK):
    from lerobot.envs.configs import MetaworldEnv

    return MetaworldEnv(task=task)


@pytest.mark.parametrize("use_async", [False, True])
def test_lerobot_metaworld_envs_reset_and_step_on_this_mujoco(use_async):
    from lerobot.envs.factory import make_env

    envs = make_env(_env_cfg(), n_envs=1, use_async_envs=use_async)
    vec = next(iter(next(iter(envs.values())).values()))
    try:
        obs, _ = vec.reset(seed=[3])
        assert obs["pixels"].shape == (1, 480, 480, 3) and obs["agent_pos"].shape == (1, 4)
        _, _, _, _, info = vec.step(np.zeros((1, 4), np.float32))
        assert "is_success" in info or "final_info" in info
        assert vec.call("task_description")[0] == "Press a button"
    finally:
        vec.close()


def test_the_weld_fix_writes_metaworlds_values_in_the_wider_rows():
    import mujoco

    from lerobot_rl2.sim.metaworld import _WELD
    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    env = MetaworldEnv(task=TASK)
    env.reset(seed=0)
    model = env._env.model
    welds = [i for i in range(model.neq) if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD]
    assert welds
    for i in welds:
        assert np.allclose(model.eq_data[i][: len(_WELD)], _WELD) and not model.eq_data[i][len(_WELD) :].any()
    env.close()


def test_expert_demos_hold_what_the_base_sees_at_evaluation(tmp_path):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.common.vla_utils import resize_with_pad
    from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

    from lerobot_rl2.scripts.make_demos import MakeDemosConfig, run
    from lerobot_rl2.sim.metaworld import run_expert_episode
    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    root = tmp_path / "demos"
    instructions = str(SUITES["metaworld"].instructions)
    ds = run(MakeDemosConfig(env="metaworld", root=str(root), repo_id="local/mw", tasks=[TASK], episodes_per_task=2,
                             image_size=32, use_videos=False, instructions_path=instructions))  # fmt: skip
    ds = LeRobotDataset("local/mw", root=root)
    assert ds.meta.total_episodes == 2
    assert [t[0] for t in ds.meta.episodes["tasks"]] == ["Press a button", "press the button"]  # phrasing k of k
    assert ds.features[OBS_IMAGE]["shape"] == (32, 32, 3) and ds.features[OBS_STATE]["shape"] == (4,)
    frame0 = ds[0]
    assert frame0[ACTION].abs().max() <= 1.0

    # the same episode again: its first frame, as SmolVLA resizes the env's 480² frame at evaluation
    env = MetaworldEnv(task=TASK, obs_type="pixels_agent_pos")
    seen = []
    ok = run_expert_episode(env, 10_000_000, np.random.default_rng(10_000_000), 0.005,
                            on_step=lambda obs, action: seen.append((obs, action)))  # fmt: skip
    env.close()
    assert ok and len(seen) == ds.meta.episodes["length"][0]  # the episode ended when the task succeeded
    img = torch.from_numpy(seen[0][0]["pixels"].copy()).permute(2, 0, 1)[None].float() / 255.0
    at_eval = resize_with_pad(img, 32, 32, pad_value=0)[0]
    assert (frame0[OBS_IMAGE] - at_eval).abs().max() <= 0.5 / 255 + 1e-6  # rounding to uint8 only
    assert np.allclose(frame0[OBS_STATE].numpy(), seen[0][0]["agent_pos"], atol=1e-6)
    assert np.allclose(frame0[ACTION].numpy(), seen[0][1])


def test_unknown_metaworld_task_or_videos_is_a_clear_error(tmp_path):
    from lerobot_rl2.scripts.make_demos import MakeDemosConfig, run

    with pytest.raises(ValueError, match="unknown Meta-World tasks"):
        run(MakeDemosConfig(env="metaworld", root=str(tmp_path / "a"), tasks=["press-v9"], use_videos=False))
    with pytest.raises(ValueError, match="--use_videos=false"):
        run(MakeDemosConfig(env="metaworld", root=str(tmp_path / "b"), tasks=[TASK]))
    with pytest.raises(ValueError, match="--suite="):
        PipelineConfig(suite="libero")


@pytest.mark.slow  # ~18 min on 2 CPU cores (500-step episodes rendered at 480²): RL2_SLOW=1 runs it
def test_pipeline_on_metaworld_smoke(tmp_path):
    out = tmp_path / "run"
    s = PipelineConfig(suite="metaworld", scale="smoke").sizes
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--suite=metaworld", "--scale=smoke", "--modes=[compose_always]",
                        f"--output_dir={out}"], capture_output=True, text=True, env=ENV, timeout=1500)  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    assert s.in_domain == ["button-press-v3", "button-press-topdown-v3"] and s.ood == ["button-press-wall-v3"]
    assert "--env.type=metaworld" in (out / "logs" / "detector.log").read_text()
    assert "rl2-make-demos --env=metaworld" in (out / "logs" / "demos.log").read_text()
    res = json.loads((out / "results.json").read_text())
    assert res["run"]["suite_title"] == SUITES["metaworld"].title
    assert res["tasks"] == {"in_domain": s.in_domain, "ood": s.ood}
    for task in s.in_domain + s.ood:
        info = json.loads((out / "eval" / "compose_always" / task / "seed0" / "eval_info.json").read_text())
        assert info["overall"]["n_episodes"] == s.eval_episodes
        assert res["cells"][task]["compose_always"]["n"] == s.eval_episodes
    table = (out / "results.md").read_text()
    assert table.startswith("# RL² on Meta-World") and "--suite=metaworld" in table
    assert (out / "results.png").stat().st_size > 10_000


def test_render_returns_the_frame_a_second_render_would_give():
    from lerobot.envs.metaworld import MetaworldEnv as LeRobotMetaworldEnv

    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    env = MetaworldEnv(task=TASK)
    obs, _ = env.reset(seed=5)
    frames = [(env.render(), LeRobotMetaworldEnv.render(env), obs["pixels"])]
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5, 0.2, -0.3, 0.0], np.float32))
        frames.append((env.render(), LeRobotMetaworldEnv.render(env), obs["pixels"]))
    env.close()
    for cached, rendered, observed in frames:
        assert np.array_equal(cached, rendered) and np.array_equal(cached, observed)
    assert not np.array_equal(frames[0][0], frames[-1][0])  # the arm moved: the frames are not all one


def test_rendering_every_kth_step_gives_those_steps_frames_and_holds_them_between():
    from unittest import mock

    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    k, steps = 3, 7
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 4)).astype(np.float32)

    def episode(env: MetaworldEnv) -> list[tuple]:
        obs, _ = env.reset(seed=11)
        seen = [(obs["pixels"], obs["agent_pos"], None)]
        for a in actions:
            obs, reward, *_ = env.step(a)
            seen.append((obs["pixels"], obs["agent_pos"], reward))
        return seen

    full = MetaworldEnv(task=TASK, obs_type="pixels_agent_pos", render_every=1)
    lazy = MetaworldEnv(task=TASK, obs_type="pixels_agent_pos", render_every=k)
    every, kth = episode(full), episode(lazy)
    lazy._ensure_env()
    cls, renders = type(lazy._env), []
    real = cls.render
    with mock.patch.object(cls, "render", lambda self: renders.append(1) or real(self)):
        again = episode(lazy)  # a second episode of the same env: the count starts again at its reset
    full.close(), lazy.close()
    assert len(renders) == len(range(0, steps + 1, k))  # steps 0, 3 and 6 of 0..7
    for t, ((_, pos, reward), (lazy_pixels, lazy_pos, lazy_reward)) in enumerate(zip(every, kth, strict=True)):
        assert np.array_equal(lazy_pixels, every[t - t % k][0])  # the frame of the last step due
        assert np.array_equal(pos, lazy_pos) and reward == lazy_reward  # the physics is every step's
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(kth, again, strict=True))
    assert not np.array_equal(every[1][0], every[0][0])  # the arm moved: holding a frame is not a no-op


def test_an_envs_frames_do_not_depend_on_the_other_envs_of_the_process():
    """Another env made, stepped, closed and garbage-collected in the middle of an episode leaves its frames as they
    are alone (before: frames rendered in the last-made GL context, and black once a closed env was collected)."""
    import gc

    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    actions = np.random.default_rng(1).uniform(-1, 1, (6, 4)).astype(np.float32)

    def episode(env: MetaworldEnv, between=lambda t: None) -> list[np.ndarray]:
        frames = [env.reset(seed=7)[0]["pixels"]]
        for t, a in enumerate(actions):
            between(t)
            frames.append(env.step(a)[0]["pixels"])
        return frames

    alone_env = MetaworldEnv(task=TASK, render_every=2)
    alone = episode(alone_env)
    alone_env.close()
    env, others = MetaworldEnv(task=TASK, render_every=2), {}

    def other(t: int) -> None:
        if t == 1:  # made after env: its GL context is the current one
            others["env"] = MetaworldEnv(task=TASK)
            others["env"].reset(seed=3)
        elif t == 3:  # closed, collected later by the garbage collector
            others["env"].close()
        elif t == 4:
            del others["env"]
            gc.collect()
        if "env" in others and t < 3:
            others["env"].step(actions[t])

    beside = episode(env, other)
    env.close()
    assert all(np.array_equal(a, b) for a, b in zip(alone, beside, strict=True))
    assert beside[-1].any()  # not black


def test_a_closed_env_is_freed_with_its_last_reference_not_by_the_garbage_collector():
    """No reference cycle: the env (and its renderer) goes when its last reference does, whatever render_every."""
    import gc
    import weakref

    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    gc.disable()
    try:
        for every in (1, 10):
            env = MetaworldEnv(task=TASK, render_every=every)
            env.reset(seed=1)
            ref = weakref.ref(env._env)
            env.close()
            del env
            assert ref() is None, f"render_every={every}"
    finally:
        gc.enable()


def test_render_every_comes_from_the_environment_and_a_bad_value_is_a_clear_error(monkeypatch):
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

    from lerobot_rl2.data.rollouts import collect_rollouts
    from lerobot_rl2.sim.metaworld import RENDER_EVERY
    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    assert MetaworldEnv(task=TASK).render_every == 1
    monkeypatch.setenv(RENDER_EVERY, "10")
    assert MetaworldEnv(task=TASK).render_every == 10
    assert MetaworldEnv(task=TASK, render_every=1).render_every == 1  # the demos keep every frame
    with pytest.raises(
        ValueError,
        match=r"--keep_images=true keeps every step's frame, and "
        rf"{RENDER_EVERY}=10 renders every 10th only: unset {RENDER_EVERY}",
    ):
        collect_rollouts(None, MetaworldEnvConfig(task=TASK), [TASK], Path("unused"), 1, [0], keep_images=True)
    for bad in ("0", "ten", "2.5", "-3"):
        monkeypatch.setenv(RENDER_EVERY, bad)
        with pytest.raises(ValueError, match=rf"{RENDER_EVERY}='{bad}': give a positive integer, the policy's "):
            MetaworldEnv(task=TASK)
