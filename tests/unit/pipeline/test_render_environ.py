"""On Meta-World the pipeline's runs that read frames only when the policy replans (lerobot-eval, the detector's
rollouts) render the camera every ``n_action_steps`` of the evaluated checkpoint; other suites and commands are not
told anything."""

from __future__ import annotations

import json
import os

import pytest

from lerobot_rl2.pipeline import Pipeline, PipelineConfig
from lerobot_rl2.sim.metaworld import RENDER_EVERY, render_environ


def _ckpt(tmp_path, n_action_steps):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir(exist_ok=True)
    (ckpt / "config.json").write_text(json.dumps({"type": "rl2", "n_action_steps": n_action_steps}))
    return ckpt


def test_metaworld_runs_render_every_n_action_steps_of_the_checkpoint_and_piperx_runs_are_not_told(tmp_path):
    metaworld = Pipeline(PipelineConfig(suite="metaworld", output_dir=str(tmp_path / "mw")))
    assert render_environ(_ckpt(tmp_path, 10)) == {RENDER_EVERY: "10"}
    assert render_environ(_ckpt(tmp_path, 10), "piperx") == {}
    assert RENDER_EVERY not in metaworld.env  # the demos' and the training commands' environment
    for bad in (None, 0):
        with pytest.raises(ValueError, match=rf"config.json: n_action_steps={bad!r}, not the positive number"):
            render_environ(_ckpt(tmp_path, bad))


def test_a_lerobot_eval_run_and_a_stages_commands_get_the_environment_they_are_given(tmp_path, monkeypatch):
    from lerobot.scripts import lerobot_eval

    from lerobot_rl2.pipeline import jobs, runner

    seen = []
    monkeypatch.setattr(lerobot_eval, "main", lambda: seen.append(os.environ.get(RENDER_EVERY)))
    monkeypatch.delenv(RENDER_EVERY, raising=False)
    jobs.run_lerobot_eval(["lerobot-eval"], {RENDER_EVERY: "10"})
    jobs.run_lerobot_eval(["lerobot-eval"])
    assert seen == ["10", None] and RENDER_EVERY not in os.environ  # set while it ran only

    envs = []
    monkeypatch.setattr(runner, "run_commands", lambda argvs, n, log, env, what: envs.append(env))
    pipe = Pipeline(PipelineConfig(suite="metaworld", output_dir=str(tmp_path / "mw")))
    pipe.sh_many("detector", [["rl2-collect-rollouts"]], threads=1, environ={RENDER_EVERY: "10"})
    pipe.sh("demos", "rl2-make-demos")
    assert envs[0][RENDER_EVERY] == "10" and envs[0]["OMP_NUM_THREADS"] == "1"
    assert RENDER_EVERY not in envs[1] and envs[0]["LEROBOT_RL2_PATCHES"] == envs[1]["LEROBOT_RL2_PATCHES"]
