"""Bad ``rl2-pipeline`` options and tables: unknown stages and scales, suite tables with unknown or missing
fields, unseen-wording tables that would leak a test prompt."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from lerobot_rl2.data.rephrases import load_reworded_tasks
from lerobot_rl2.pipeline.stages import detector
from lerobot_rl2.pipeline.wordings import unseen_wordings

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def test_bad_stage_or_scale_is_a_clear_error(tmp_path):
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--scale=huge", f"--output_dir={tmp_path}"], capture_output=True,
                       text=True, env=ENV, timeout=300)  # fmt: skip
    assert r.returncode != 0 and "--scale='huge'" in r.stderr and "smoke" in r.stderr
    from lerobot_rl2.pipeline import PipelineConfig

    with pytest.raises(ValueError, match="leaves out; add them there"):
        PipelineConfig(output_dir=str(tmp_path), stages=["eval", "report"], redo=["verifier"])
    with pytest.raises(ValueError, match="unknown --stages / --redo"):
        PipelineConfig(output_dir=str(tmp_path), redo=["verfier"])


def test_the_detector_wordings_are_unseen_and_a_test_prompt_among_them_is_refused(tmp_path):
    import yaml

    from lerobot_rl2.data.rephrases import load_rephrases, phrasings
    from lerobot_rl2.pipeline import SUITES, Pipeline, PipelineConfig
    from lerobot_rl2.sim.tasks import get_task

    ok = Pipeline(PipelineConfig(output_dir=str(tmp_path / "ok")))
    shipped = unseen_wordings(ok, ok.cfg.detector_wordings_path, ["cube_on_towel"])
    assert {len(ws) - 1 for ws in shipped.values()} == {8} and len(shipped) == 3  # 8 of each instruction it covers
    sweep = unseen_wordings(ok, ok.cfg.alpha_wordings_path, ["cube_in_toolbox"])  # held out from the detector's
    assert {len(ws) - 1 for ws in sweep.values()} == {4} and len(sweep) == 2
    # the alpha stage's wordings must not be the detector's: the detector would have seen α's test prompts
    cfg = PipelineConfig(output_dir=str(tmp_path / "same"), alpha_wordings_path=ok.cfg.detector_wordings_path)
    with pytest.raises(ValueError, match="the detector's"):
        unseen_wordings(Pipeline(cfg), cfg.alpha_wordings_path, ["cube_in_toolbox"])
    assert PipelineConfig(output_dir=str(tmp_path / "no"), detector_wordings_path="none").detector_wordings_path == ""
    mw = Pipeline(PipelineConfig(output_dir=str(tmp_path / "mw"), suite="metaworld"))
    assert mw.cfg.detector_wordings_path == str(SUITES["metaworld"].detector_wordings)
    # LeRobot's Meta-World env fixes its instruction: the reworded rollouts tell it theirs (--reworded_tasks)
    (own, *reworded), roots = detector.collections(mw)
    reworded, others = reworded[:4], reworded[4:]
    assert not any(a.startswith("--reworded_tasks") for a in own) and len(set(roots)) == len(roots) == 8
    tables = [SUITES["metaworld"].rephrases] * 2 + [SUITES["metaworld"].detector_wordings] * 2  # one run per task
    for argv, table, task in zip(reworded, tables, mw.s.in_domain * 2, strict=True):
        told = load_reworded_tasks(next(a.split("=", 1)[1] for a in argv if a.startswith("--reworded_tasks=")))
        names = [n for n, (t, _) in told.items() if t == task]
        assert f"--tasks=[{','.join(names)}]" in argv and f"--env.task={task}" in argv
        words = [told[n][1] for n in names]
        assert words == phrasings(load_rephrases(table), mw.instruction(task))[1:] and len(words) >= 7
    # and the base on tasks it never saw and no mode is evaluated on, under their own instructions: scene failures
    assert len(others) == len(mw.s.detector_other_tasks) == 3
    for argv, task in zip(others, mw.s.detector_other_tasks, strict=True):
        assert task not in [*mw.s.in_domain, *mw.s.ood] and f"--env.task={task}" in argv and f"--tasks=[{task}]" in argv
        assert not any(a.startswith("--reworded_tasks") for a in argv)
    mw.s = replace(mw.s, detector_other_tasks=[*mw.s.detector_other_tasks, mw.s.ood[0]])
    with pytest.raises(ValueError, match=r"\['button-press-wall-v3'\] are trained or evaluated on"):
        detector.collections(mw)
    # an other task whose instruction is a test-time rephrase of an evaluated one is refused too
    table = yaml.safe_load(SUITES["metaworld"].rephrases.read_text())
    table["Press a button"] = [*table["Press a button"], mw.instruction("coffee-button-v3").lower()]
    (tmp_path / "mw_rephrases.yaml").write_text(yaml.safe_dump(table))
    cfg = PipelineConfig(output_dir=str(tmp_path / "mw2"), suite="metaworld",
                         rephrases_path=str(tmp_path / "mw_rephrases.yaml"))  # fmt: skip
    with pytest.raises(ValueError, match="Push a button on the coffee machine"):
        detector.collections(Pipeline(cfg))
    # a rephrase of an OOD prompt (what `rephrase` mode samples at test time), in another case and spacing
    ood = get_task("cube_in_toolbox_ood_prompt").instruction
    leaked = phrasings(load_rephrases(SUITES["piperx"].rephrases), ood)[2]
    table = {"put the red cube in the toolbox": ["stow the red cube with the wrenches", "  " + leaked.upper()]}
    (tmp_path / "leaky.yaml").write_text(yaml.safe_dump(table))
    cfg = PipelineConfig(output_dir=str(tmp_path / "leaky"), detector_wordings_path=str(tmp_path / "leaky.yaml"))
    with pytest.raises(ValueError, match="are not unseen wordings") as e:
        unseen_wordings(Pipeline(cfg), cfg.detector_wordings_path, ["cube_in_toolbox"])
    assert leaked.upper() in str(e.value) and "wrenches" not in str(e.value)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"jobs": 0}, r"--jobs=0: give at least 1"),
    ({"eval_episodes": 0}, r"--eval_episodes=0: give a positive number of episodes"),
    ({"steering_steps": 0}, r"--steering_steps=0: give a positive number of training steps"),
    ({"suite": "libero"}, r"--suite='libero': choose one of \['metaworld', 'piperx'\]"),
    ({"verifier": "oracle"}, r"--verifier='oracle': choose one of \['contrastive', 'critic'\]"),
    ({"adaptive_fallback": "rl"}, r"--adaptive_fallback='rl': choose one of"),
    ({"ood_tasks": []}, r"--ood_tasks is empty: name the eval's OOD tasks"),
    ({"ood_tasks": ["cube_in_toolbox"]}, r"--ood_tasks names the in-domain tasks \['cube_in_toolbox'\]"),
    ({"ood_tasks": ["tape_in_tolbox"]}, r"--ood_tasks names \['tape_in_tolbox'\], not PiperX tasks; choose from"),
    ({"eval_seeds": [-1]}, r"--eval_seeds=\[-1\]: give eval seeds >= 0"),
    ({"steering_data": "rollouts"}, r"--steering_data='rollouts': choose one of \['demos', 'demos\+rollouts'\]"),
    ({"novelty_alpha": 1.0}, r"--novelty_alpha=1.0: give an α in \(0, 1\), e.g. 0.1, or 0 for SAFE's band alone"),
    ({"novelty_alpha": -0.1}, r"--novelty_alpha=-0.1: give an α in \(0, 1\), e.g. 0.1, or 0 for SAFE's band"),
    ({"stages": ["demos"], "redo": ["base"]}, r"--redo=\['base'\] names stages that --stages=\['demos'\] leaves out"),
    ({"suite": "metaworld", "scale": "small_strong"}, r"--scale='small_strong': choose one of \['paper', 'small', 'sm"),
])  # fmt: skip
def test_bad_pipeline_options_are_refused_before_any_work(kwargs, message, tmp_path):
    from lerobot_rl2.pipeline import PipelineConfig

    with pytest.raises(ValueError, match=message):
        PipelineConfig(output_dir=str(tmp_path / "run"), **kwargs)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t["scales"]["smoke"].update(demos_per_tusk=3), r"scales.smoke: unknown Scale fields \['demos_per_t"),
    (lambda t: t["scales"]["small"].pop("eval_seeds"), r"scales.small: .*missing 1 required .*'eval_seeds'"),
    (lambda t: t["scales"]["small"].update(novelty_alpha=1.5), r"scales.small.novelty_alpha=1.5: give an α in \(0, "),
    (lambda t: t["scales"]["smoke"].update(detector_task_file="rl2:no.yaml"),
     r"scales.smoke.detector_task_file='rl2:no.yaml': the package ships no table"),
    (lambda t: t.update(default_scale="medium"),
     r"default_scale='medium' must name one of its scales, \['paper', 'small', 'small_strong', 'smoke'\]"),
])  # fmt: skip
def test_a_bad_suite_table_names_the_file_the_scale_and_the_field(edit, message, monkeypatch):
    import copy

    from lerobot_rl2.pipeline import config

    table = copy.deepcopy(config._suite_table("piperx"))
    edit(table)
    monkeypatch.setattr(config, "_suite_table", lambda name: table)
    with pytest.raises((ValueError, FileNotFoundError), match=r"lerobot_rl2/configs/suite_piperx.yaml: " + message):
        config.load_suite("piperx")


def test_each_suite_runs_its_default_scale_and_inherits_only_the_scales_it_names(monkeypatch, tmp_path):
    import copy

    from lerobot_rl2.pipeline import PipelineConfig, config

    assert PipelineConfig(output_dir=str(tmp_path / "a")).scale == "small_strong"  # chosen on validation seeds
    assert PipelineConfig(output_dir=str(tmp_path / "b"), suite="metaworld").scale == "small"
    assert sorted(config.SUITES["metaworld"].scales) == ["paper", "small", "smoke"]  # not piperx's small_strong
    tables = {name: copy.deepcopy(config._suite_table(name)) for name in ("piperx", "metaworld")}
    tables["metaworld"]["scale_overrides"]["huge"] = {"demos_per_task": 3}
    monkeypatch.setattr(config, "_suite_table", lambda name: tables[name])
    with pytest.raises(ValueError, match=r"suite_metaworld.yaml: scale_overrides names \['huge'\], not scales of "
                                         r"suite_piperx.yaml"):  # fmt: skip
        config.load_suite("metaworld")


def test_a_copied_run_dir_says_which_base_its_heads_load_and_refuses_a_gone_one(tmp_path, caplog):
    import json
    import logging

    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    made, copy = tmp_path / "made", tmp_path / "copy"
    for run in (made, copy):
        Pipeline(PipelineConfig(output_dir=str(run))).base_ckpt.mkdir(parents=True)
    pipe = Pipeline(PipelineConfig(output_dir=str(copy), stages=["alpha"]))
    config = pipe.out / "detector" / "pretrained_model" / "config.json"
    config.parent.mkdir(parents=True)
    named = Pipeline(PipelineConfig(output_dir=str(made))).base_ckpt
    config.write_text(json.dumps({"type": "rl2", "base_policy_path": str(named)}))
    with caplog.at_level(logging.WARNING), pytest.raises(ValueError, match="stage alpha reads what stage detector"):
        pipe.run()  # the prerequisites are checked after the warning
    assert f"heads of {pipe.out} name the base {named}, outside it (a copied or moved run dir)" in caplog.text
    named.rename(tmp_path / "elsewhere")
    with pytest.raises(FileNotFoundError, match=rf"names the base {named}, which is gone: .* --redo=steering"):
        pipe.run()
    report = Pipeline(PipelineConfig(output_dir=str(copy), stages=["report"]))  # loads no head: not refused
    with pytest.raises(ValueError, match="stage report reads what stage eval writes"):
        report.run()
    remedy = Pipeline(PipelineConfig(output_dir=str(copy), stages=["steering", "alpha"], redo=["steering"]))
    with pytest.raises(ValueError, match="stage steering reads what stage latents writes"):  # the head is made again
        remedy.run()
    config.write_text(json.dumps({"type": "rl2", "base_policy_path": str(pipe.base_ckpt)}))  # its own base: silent
    caplog.clear()
    with caplog.at_level(logging.WARNING), pytest.raises(ValueError, match="stage alpha reads"):
        pipe.run()
    assert "name the base" not in caplog.text
