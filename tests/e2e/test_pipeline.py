"""``rl2-pipeline --scale=smoke`` end to end on a fresh directory: every stage's outputs exist and are well-formed
(not their values), and re-running skips finished work and redoes only what is missing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_rl2.data.rollouts import env_seed
from lerobot_rl2.heads.calibration import RL2State
from lerobot_rl2.pipeline import MODES, STAGES, SUITES, eval_start_seed
from lerobot_rl2.pipeline.jobs import RUN_THREADS
from lerobot_rl2.pipeline.stages import alpha, detector, training

SCALES = SUITES["piperx"].scales

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def _pipeline(out: Path, *args: str) -> subprocess.CompletedProcess:
    r = subprocess.run([str(BIN / "rl2-pipeline"), "--scale=smoke", f"--output_dir={out}", *args],
                       capture_output=True, text=True, env=ENV, timeout=1500)  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    return r


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "run"
    r = _pipeline(out, "--jobs=2")  # runs side by side, whatever the machine's cores
    return out, r


def test_smoke_run_writes_every_stage_and_a_well_formed_table(smoke):
    from lerobot_rl2 import RL2Config

    out, r = smoke
    s = SCALES["smoke"]
    assert all((out / f"{stage}.done.json").is_file() for stage in STAGES)
    assert (out / "demos" / "meta" / "info.json").is_file()
    assert (out / "base" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert (out / "latents" / "meta" / "rl2_latents.json").is_file()
    det = json.loads((out / "detector" / "detector_report.json").read_text())
    # the detector saw the in-domain rollouts, those under the deployment's rephrases and under unseen wordings
    assert det["rollouts"] == [str(out / name) for name in ("rollouts", "rollouts_rephrased",
                                                            "rollouts_unseen_wordings")]  # fmt: skip
    wordings = (out / "detector_wording_tasks.yaml").read_text()
    assert "the scarlet brick should end up lying on the cloth" in wordings  # the smoke detector tasks: the towel
    assert det["detect_by"] == s.detector_detect_by
    assert {g["lambda_reg"] for g in det["grid"]} == set(s.detector_lambda_regs)  # the scale's grid, not the default
    final = RL2Config.from_pretrained(out / "detector" / "pretrained_model")
    assert RL2State.load(out / "detector" / "pretrained_model").detector is not None
    assert final.base_policy_path == str(out / "base" / "checkpoints" / "last" / "pretrained_model")
    verifier = RL2Config.from_pretrained(out / "verifier" / "pretrained_model").verifier
    assert verifier.type == "contrastive" and RL2State.load(out / "verifier" / "pretrained_model").contrastive_verifier
    assert 0.0 <= json.loads((out / "verifier.done.json").read_text())["top1_all"] <= 1.0
    res = json.loads((out / "results.json").read_text())
    assert res["run"]["verifier"] == "contrastive"
    # what made the weights and the episodes: every stage and the run name the installed torch and this CPU
    from importlib.metadata import version

    from lerobot_rl2.pipeline.provenance import cpu_model

    made = [json.loads((out / f"{stage}.done.json").read_text())["environment"] for stage in STAGES]
    made.append(json.loads((out / "run.json").read_text())["environment"])
    assert all(e["packages"]["torch"] == version("torch") and e["cpu"] == cpu_model() for e in made)
    assert "ranked by the contrastive verifier" in (out / "results.md").read_text()
    assert res["modes"] == MODES and res["tasks"] == {"in_domain": s.in_domain, "ood": s.ood}
    for task in s.in_domain + s.ood:
        for mode in MODES:
            cell = res["cells"][task][mode]
            assert cell["n"] == s.eval_episodes * len(s.eval_seeds) and 0.0 <= cell["rate"] <= 100.0
    assert set(res["averages"]) == {"in_domain", "ood"} and set(res["averages"]["ood"]) == set(MODES)
    assert set(res["paired"]["ood"]) == set(MODES) - {"compose_adaptive"}
    table = (out / "results.md").read_text()
    assert "| task | split | " + " | ".join(f"`{m}`" for m in MODES) + " |" in table and table in r.stdout  # printed
    assert all(f"| {t} |" in table for t in s.in_domain + s.ood) and table.count("**average**") == 2
    assert (out / "results.png").stat().st_size > 10_000
    assert "lerobot-train --policy.type=rl2" in (out / "logs" / "steering.log").read_text()  # the user's commands
    # every episode recorded: eval seed k resets from its own part of the test block, recorded with the run
    from lerobot_rl2.evidence.records import load_episodes

    records = load_episodes(out / "episodes.jsonl")
    assert len(records) == len(MODES) * len(s.in_domain + s.ood) * len(s.eval_seeds) * s.eval_episodes
    for rec in records:
        assert rec["seed_block"] == "test" and rec["start_seed"] == eval_start_seed(rec["seed"])
        assert rec["env_seed"] == rec["start_seed"] + rec["episode_index"] and 1 <= rec["length"] <= s.episode_length
        assert rec["mode"] == "compose_adaptive" or rec["first_flagged_step"] is None
    assert any(not rec["success"] and rec["length"] == s.episode_length for rec in records)  # ran to the limit
    assert (out / "eval" / "compose_adaptive" / s.ood[0] / "seed0" / "telemetry" / "telemetry.jsonl").is_file()
    paper = SCALES["paper"]
    assert all(eval_start_seed(k) + paper.eval_episodes <= eval_start_seed(k + 1) for k in range(10))
    assert env_seed(max(paper.rollout_seeds) + 1, paper.rollout_episodes) < eval_start_seed(0)  # not a rollout's
    for f in (out / "eval").rglob("rl2_checkpoint.json"):
        assert json.loads(f.read_text())["start_seed"] == eval_start_seed(int(f.parent.name.removeprefix("seed")))
    assert f"--seed={eval_start_seed(s.eval_seeds[0])} " in (out / "logs" / "eval.log").read_text()
    # the alpha stage ran compose_adaptive for each of the detector's top α on the in-domain and unseen-wording
    # tasks (never the evaluated OOD prompts) and evaluated every mode with the winner
    # (per split: the in-domain tasks for their own bands' α, the unseen wordings for the combined band's) and
    # vanilla / compose_always on the same tasks, for the tie-break
    from lerobot_rl2.heads.conformal import COMBINED_GROUP
    from lerobot_rl2.sim.tasks import get_task

    sweep = json.loads((out / "alpha.done.json").read_text())
    final = RL2State.load(out / "alpha" / "pretrained_model").detector
    instruction = {t: get_task(t).instruction for t in s.in_domain}
    own = [t for t in s.in_domain if instruction[t] in final.instructions]  # tasks with a band of their own
    ranked = {t: det["top_alphas_per_task"].get(instruction[t], det["top_alphas"]) for t in own}
    ranked[COMBINED_GROUP] = det["top_alphas_unseen"]  # the unseen wordings (and in-domain tasks without a band)
    assert sweep["ranked"] == ranked and set(sweep["success"]) == set(ranked) == set(sweep["chosen"])
    for g, m in sweep["success"].items():
        assert set(m) == {f"alpha{a}" for a in ranked[g]} | {"vanilla", "compose_always"}
        assert m[f"alpha{sweep['chosen'][g]}"] == max(m[f"alpha{a}"] for a in ranked[g])
    assert final.task_alphas == {instruction[t]: sweep["chosen"][t] for t in own}
    assert (final.alpha, final.unseen_alpha) == (det["chosen_alpha"], sweep["chosen"][COMBINED_GROUP])
    group = {t: t if t in own else COMBINED_GROUP for t in s.in_domain}
    for t in s.in_domain:  # each in-domain task ran its own group's candidates, and the references
        assert all((out / "alpha" / f"alpha{a}" / t).is_dir() for a in ranked[group[t]])
        assert all((out / "alpha" / mode / t).is_dir() for mode in ("vanilla", "compose_always"))
    wordings = [p.name for p in (out / "alpha" / "vanilla").iterdir() if "_sweep_wording" in p.name]
    assert wordings and all((out / "alpha" / f"alpha{a}" / w).is_dir() for a in ranked[COMBINED_GROUP]
                            for w in wordings)  # fmt: skip
    assert not any(p.name in s.ood for p in (out / "alpha").glob("*/*"))  # never the evaluated OOD prompts
    assert f"--policy.path={out / 'alpha' / 'pretrained_model'} " in (out / "logs" / "eval.log").read_text()
    assert res["run"]["alpha"]["chosen"] == sweep["chosen"] and "chosen before the test eval" in table
    assert f"- {COMBINED_GROUP}: α = {sweep['chosen'][COMBINED_GROUP]} (" in table
    # the detector learnt from rollouts in the mode compose_adaptive runs unflagged, with the deployed verifier
    assert "--policy.mode=vanilla" in (out / "logs" / "detector.log").read_text()
    assert f"--policy.path={out / 'verifier' / 'pretrained_model'} " in (out / "logs" / "detector.log").read_text()
    detector_ckpt = RL2Config.from_pretrained(out / "detector" / "pretrained_model")
    assert RL2State.load(out / "detector" / "pretrained_model").contrastive_verifier
    assert detector_ckpt.sampling.adaptive_fallback == "vanilla"


def test_runs_made_side_by_side_equal_runs_made_alone_and_a_failed_run_names_its_command(smoke, tmp_path):
    """--jobs=2: the smoke run collected its rollout sets two at a time; collected alone, with the one torch thread
    every run gets (RUN_THREADS, whatever --jobs), the base's latents come out the same to the bit."""
    import shlex

    from lerobot_rl2.data.rollouts import load_rollouts
    from lerobot_rl2.pipeline.jobs import run_lerobot_evals

    out, _ = smoke
    lines = (out / "logs" / "detector.log").read_text().splitlines()
    made = shlex.split(next(x for x in lines if x.startswith("$ rl2-collect-rollouts") and "rollouts_rephrased" in x))
    argv = [f"--root={tmp_path / 'alone'}" if a.startswith("--root=") else a for a in made[1:]]
    env = {**ENV, "OMP_NUM_THREADS": str(RUN_THREADS)}
    r = subprocess.run([str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    side, alone = load_rollouts(out / "rollouts_rephrased")[0], load_rollouts(tmp_path / "alone")[0]
    assert len(side) == len(alone) > 1
    for a, b in zip(side, alone, strict=True):
        assert (a.task, a.seed, a.episode, a.success, a.length) == (b.task, b.seed, b.episode, b.success, b.length)
        np.testing.assert_array_equal(a.latents, b.latents)
        np.testing.assert_array_equal(a.per_step, b.per_step)
    bad = [["lerobot-eval", f"--policy.path={tmp_path / 'no_such_checkpoint'}", "--env.type=piperx"]] * 2
    with pytest.raises(RuntimeError, match=r"no_such_checkpoint.*its output is in"):
        list(run_lerobot_evals(bad, jobs=2, log=tmp_path / "eval.log", desc="bad"))
    assert (tmp_path / "eval.log").stat().st_size > 0  # the workers' output


def test_rerun_skips_finished_work_and_redoes_only_what_is_missing_or_from_other_seeds(smoke):
    out, _ = smoke
    infos = sorted((out / "eval").rglob("eval_info.json"))
    assert len(infos) == len(MODES) * len(SCALES["smoke"].in_domain + SCALES["smoke"].ood)
    before = {f: f.stat().st_mtime_ns for f in infos}
    missing = out / "eval" / "rephrase" / "cube_in_toolbox" / "seed0"
    (missing / "eval_info.json").unlink()
    older = out / "eval" / "vanilla" / "carrot_on_plate" / "seed0"  # as an older version wrote it: no start seed
    made = json.loads((older / "rl2_checkpoint.json").read_text())
    (older / "rl2_checkpoint.json").write_text(json.dumps({k: v for k, v in made.items() if k != "start_seed"}))
    base_done = (out / "base.done.json").read_text()
    _pipeline(out)  # the eval stage is done, but not all of its runs are
    assert (out / "base.done.json").read_text() == base_done  # earlier stages not re-run
    after = {f: f.stat().st_mtime_ns for f in sorted((out / "eval").rglob("eval_info.json"))}
    redone = [f for f in after if f not in before or after[f] != before[f]]
    assert redone == sorted([missing / "eval_info.json", older / "eval_info.json"])


def test_a_stage_run_again_makes_later_stages_and_other_checkpoints_eval_runs_stale(smoke, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos"))
    stale = out / "verifier" / "stale.txt"
    stale.write_text("from an older verifier")
    _pipeline(out, "--stages=[verifier]", "--redo=[verifier]")  # from scratch: its old outputs are removed first
    assert (out / "verifier.done.json").is_file() and not (out / "eval.done.json").exists() and not stale.exists()
    other = out / "eval" / "vanilla" / "cube_in_toolbox" / "seed0"  # as if run with another checkpoint
    ckpt = json.loads((other / "rl2_checkpoint.json").read_text())
    (other / "rl2_checkpoint.json").write_text(json.dumps({**ckpt, "fingerprint": "another"}))
    reseeded = out / "eval" / "repeated" / "cube_in_toolbox" / "seed0"  # as if run from another start seed
    (reseeded / "rl2_checkpoint.json").write_text(json.dumps({**ckpt, "start_seed": 0}))
    infos = sorted((out / "eval").rglob("eval_info.json"))
    before = {f: f.stat().st_mtime_ns for f in infos}
    _pipeline(out)
    redone = [f for f in infos if f.stat().st_mtime_ns != before[f]]
    # the verifier re-trains to the same weights (seeded), so only those two runs are redone
    assert redone == sorted([other / "eval_info.json", reseeded / "eval_info.json"])
    for run in (other, reseeded):  # recorded again, as this checkpoint's and this seed's
        made = json.loads((run / "rl2_checkpoint.json").read_text())
        assert (made["fingerprint"], made["start_seed"]) == (ckpt["fingerprint"], ckpt["start_seed"])


def test_more_eval_episodes_redo_the_eval_runs_and_a_missing_detector_is_reported(smoke, tmp_path):
    """--eval_episodes re-runs the (finished) eval stage at the new size; a detector stage that could not calibrate
    a band leaves compose_adaptive out of the table, with the reason, and evaluates the rest with the head alone."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos"))
    done = json.loads((out / "detector.done.json").read_text())
    (out / "detector.done.json").write_text(json.dumps({**done, "detector_problem": "too few successes (test)"}))
    r = _pipeline(out, "--eval_episodes=2", "--modes=[vanilla,compose_adaptive]")
    for f in (out / "eval" / "vanilla").rglob("eval_info.json"):
        assert json.loads(f.read_text())["overall"]["n_episodes"] == 2
    assert len(list((out / "eval" / "vanilla").rglob("eval_info.json"))) == 3
    assert all(json.loads(f.read_text())["overall"]["n_episodes"] == 1  # left from the smoke run, not re-run
               for f in (out / "eval" / "compose_adaptive").rglob("eval_info.json"))  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["run"]["episodes_per_seed"] == 2 and list(res["run"]["not_evaluated"]) == ["compose_adaptive"]
    assert res["modes"] == ["vanilla"]  # not the stale 1-episode compose_adaptive runs
    assert all(c["vanilla"]["n"] == 2 for c in res["cells"].values())
    table = (out / "results.md").read_text()
    assert "too few successes (test)" in table and "--eval_episodes=2" in table and table in r.stdout


def test_scaling_law_and_its_plot_on_the_smoke_run(smoke, tmp_path):
    import yaml

    from lerobot_rl2.data.rephrases import load_rephrases, phrasings

    out, _ = smoke
    ckpt = out / "verifier" / "pretrained_model"  # the steering head and the contrastive verifier
    # the demos were recorded with several phrasings per task: give each of them its task's test-time rephrases
    rephrases, trained = load_rephrases(SUITES["piperx"].rephrases), load_rephrases(SUITES["piperx"].instructions)
    table = {p: phrasings(rephrases, ps[0])[1:] for ps in trained.values() for p in ps}
    (tmp_path / "rephrases.yaml").write_text(yaml.safe_dump(table))
    r = subprocess.run([str(BIN / "rl2-scaling-law"), f"--policy_path={ckpt}",
                        f"--rephrases_path={tmp_path / 'rephrases.yaml'}", "--repo_id=local/rl2_pipeline_demos",
                        f"--root={out / 'demos'}", "--tuples=16", "--k=4", "--samples=[1,2,4]",
                        "--verifier_pick=true", f"--output_dir={out / 'scaling'}"],
                       capture_output=True, text=True, env=ENV, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "scaling" / "scaling_law.json").read_text())
    assert set(res["curves"]) == {"repeated", "rephrase", "rbf", "rl", "concat", "rl2"}
    assert len(res["failure"]) == len(res["success"]) == 4 and not set(res["failure"]) & set(res["success"])
    base = np.array(res["base_nrmse"])
    assert base[res["failure"]].min() >= base[res["success"]].max()  # sets from the base's own error
    for c in res["curves"].values():
        assert all(len(c[s]) == 3 and all(np.isfinite(c[s])) for s in ("failure", "success"))
    # the contrastive verifier ranked the same candidates, each tuple with its history from the dataset
    assert res["verifier"] == "contrastive" and set(res["verifier_curves"]) == set(res["curves"])
    for m, c in res["verifier_curves"].items():
        for s in ("failure", "success"):
            assert c[s][0] == res["curves"][m][s][0] and len(c[s]) == 3  # N = 1: one candidate, the same pick
    assert (out / "scaling" / "scaling_law.png").stat().st_size > 10_000
    text = (out / "scaling" / "scaling_law.md").read_text()
    assert "### failure tuples" in text and "Picked by the `contrastive` verifier among the same candidates" in text


def test_an_output_dir_of_another_scale_or_suite_is_refused(smoke):
    for other in ("--scale=small", "--suite=metaworld"):
        r = subprocess.run([str(BIN / "rl2-pipeline"), other, f"--output_dir={smoke[0]}"], capture_output=True,
                           text=True, env=ENV, timeout=300)  # fmt: skip
        assert r.returncode != 0 and "holds a --scale=smoke --suite=piperx run" in r.stderr, other
        assert "another --output_dir" in r.stderr


def test_language_tables_default_to_the_suites_and_none_records_the_instruction_only(tmp_path, monkeypatch):
    from lerobot_rl2.pipeline import SUITES, Pipeline, PipelineConfig

    for suite in SUITES:
        cfg = PipelineConfig(output_dir=str(tmp_path / suite), suite=suite)
        assert (cfg.instructions_path, cfg.rephrases_path) == (str(SUITES[suite].instructions),
                                                               str(SUITES[suite].rephrases))  # fmt: skip
    calls = []
    monkeypatch.setattr(Pipeline, "sh", lambda self, stage, *argv: calls.append(argv))
    training.demos(Pipeline(PipelineConfig(output_dir=str(tmp_path / "plain"), instructions_path="none")))
    training.demos(Pipeline(PipelineConfig(output_dir=str(tmp_path / "aug"))))
    assert not any(a.startswith("--instructions_path") for a in calls[0])
    assert f"--instructions_path={SUITES['piperx'].instructions}" in calls[1]


def test_an_alpha_stage_that_swept_nothing_without_compose_adaptive_runs_again_once_it_is_asked_for(tmp_path):
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig
    from lerobot_rl2.pipeline.runner import ALPHA_SKIPPED_NO_ADAPTIVE

    out = str(tmp_path / "run")
    without = Pipeline(PipelineConfig(output_dir=out, modes=["vanilla", "rephrase"]))
    skipped = alpha.alpha(without)
    assert skipped == {"alpha": None, "skipped": ALPHA_SKIPPED_NO_ADAPTIVE}
    without.done_file("alpha").write_text(json.dumps({"stage": "alpha", **skipped}))
    assert not without._stale("alpha")  # still not asked for: nothing to sweep
    assert Pipeline(PipelineConfig(output_dir=out))._stale("alpha")  # now it is: sweep
    without.done_file("alpha").write_text(json.dumps({"stage": "alpha", "alpha": 0.3, "novelty_alpha": 0.1}))
    assert not Pipeline(PipelineConfig(output_dir=out))._stale("alpha")  # swept, with the scale's novelty test: done
    assert Pipeline(PipelineConfig(output_dir=out, novelty_alpha=0))._stale("alpha")  # swept with the test on
    without.done_file("alpha").write_text(json.dumps({"stage": "alpha", "alpha": 0.3}))  # swept without the test
    assert Pipeline(PipelineConfig(output_dir=out))._stale("alpha")  # the scale's default now has it
    without.done_file("alpha").write_text(json.dumps({"stage": "alpha", "alpha": None, "alphas": [0.3]}))
    assert not Pipeline(PipelineConfig(output_dir=out, novelty_alpha=0))._stale("alpha")  # nothing to set either
    assert Pipeline(PipelineConfig(output_dir=out))._stale("alpha")  # the scale's novelty test is to be set


def test_an_alpha_stage_that_sweeps_nothing_sets_the_novelty_test_beside_the_detectors_own_alpha(smoke, tmp_path):
    """With fewer than 2 α to sweep the detector's balanced-accuracy pick stays; the stage writes the evaluated
    checkpoint only to set the novelty test, and writes none for SAFE's band alone."""
    import shutil

    from lerobot_rl2 import RL2Config
    from lerobot_rl2.heads.calibration import RL2State
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos", "alpha*", "eval*"))
    report = out / "detector" / "detector_report.json"
    det = json.loads(report.read_text())
    report.write_text(json.dumps({**det, "top_alphas": det["top_alphas"][:1]}))
    detector = RL2State.load(out / "detector" / "pretrained_model").detector
    safe_alone = Pipeline(PipelineConfig(output_dir=str(out), scale="smoke"))  # the smoke scale: no novelty test
    assert alpha.alpha(safe_alone) == {"alpha": None, "alphas": det["top_alphas"][:1]}
    final = out / "alpha" / "pretrained_model"
    assert not final.exists() and safe_alone.final_ckpt == out / "detector" / "pretrained_model"

    gated = Pipeline(PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0.1))
    done = alpha.alpha(gated)
    assert done == {"alpha": detector.alpha, "task_alphas": detector.task_alphas, "unseen_alpha": detector.unseen_alpha,
                    "unswept": f"the detector kept 1 α ({det['top_alphas'][:1]}), fewer than 2 to sweep",
                    "novelty_alpha": 0.1}  # fmt: skip
    assert not list((out / "alpha").rglob("eval_info.json"))  # no sweep run
    assert RL2Config.from_pretrained(final).detector.novelty_alpha == 0.1
    kept = RL2State.load(final).detector
    assert (kept.alpha, kept.task_alphas, kept.unseen_alpha) == (detector.alpha, detector.task_alphas,
                                                                 detector.unseen_alpha)  # fmt: skip
    gated.done_file("alpha").write_text(json.dumps({"stage": "alpha", **done}))
    assert gated.final_ckpt == final and gated.write_run_info()["novelty_alpha"] == 0.1
    assert not gated._stale("alpha") and Pipeline(PipelineConfig(output_dir=str(out), scale="smoke"))._stale("alpha")


def test_novelty_alpha_sweeps_alpha_with_the_test_on_and_sets_it_in_the_evaluated_checkpoint(smoke, tmp_path):
    """``--novelty_alpha`` makes a finished alpha stage stale; run again, its ``compose_adaptive`` runs have the
    novelty test on (in folders of their own), the base's and the head's reference runs are kept, and the final
    checkpoint carries the test, so its fingerprint (and the eval runs it makes stale) changes."""
    import shutil

    from lerobot_rl2 import RL2Config
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos"))
    assert Pipeline(PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0.1))._stale("alpha")
    assert not Pipeline(PipelineConfig(output_dir=str(out), scale="smoke"))._stale("alpha")
    kept = sorted((out / "alpha" / "vanilla").rglob("eval_info.json"))
    before = {f: f.stat().st_mtime_ns for f in kept}
    old_fp = Pipeline(PipelineConfig(output_dir=str(out), scale="smoke")).ckpt_fingerprint(mode="compose_adaptive")
    asked = Pipeline(PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0.1))
    assert "novelty_alpha" not in asked.write_run_info()  # what the evaluated checkpoint runs, not what is asked
    _pipeline(out, "--novelty_alpha=0.1", "--stages=[alpha]")
    done = json.loads((out / "alpha.done.json").read_text())
    assert done["novelty_alpha"] == 0.1 and done["chosen"]
    assert [f.stat().st_mtime_ns for f in kept] == [before[f] for f in kept]  # the references are not run again
    gated = sorted(p.name for p in (out / "alpha").iterdir() if p.name.endswith("_novelty0.1"))
    assert gated == sorted(f"alpha{a}_novelty0.1" for a in {a for r in done["ranked"].values() for a in r})
    assert "--policy.detector.novelty_alpha=0.1" in (out / "logs" / "alpha.log").read_text()
    assert RL2Config.from_pretrained(out / "alpha" / "pretrained_model").detector.novelty_alpha == 0.1
    pipe = Pipeline(PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0.1))
    assert not pipe._stale("alpha") and pipe.ckpt_fingerprint(mode="compose_adaptive") != old_fp
    assert pipe.cfg.command().endswith(f"--novelty_alpha=0.1 --output_dir={out}")
    assert pipe.write_run_info()["novelty_alpha"] == 0.1  # read from the evaluated checkpoint
    assert Pipeline(PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0))._stale("alpha")


def test_novelty_alpha_without_a_fitted_test_is_refused_before_the_sweep_runs(smoke, tmp_path):
    import shutil

    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos", "alpha", "eval"))
    state = out / "detector" / "pretrained_model" / "rl2_state.json"
    data = json.loads(state.read_text())
    assert data["detector"].pop("novelty") is not None  # the smoke detector stage fitted one
    state.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"--novelty_alpha=0.1: .*'s detector has no novelty test; its detector"):
        alpha.alpha(Pipeline(PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0.1)))
    assert not list((out / "alpha").rglob("eval_info.json"))  # no sweep run started


def test_a_new_detector_or_alpha_invalidates_only_the_runs_of_the_mode_that_detects(tmp_path):
    import torch
    from safetensors.torch import save_file

    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    p = Pipeline(PipelineConfig(output_dir=str(tmp_path / "run")))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    weights = {"steering.w": torch.zeros(3), "detector.lstm.w": torch.zeros(2)}
    learned = {"format": 1, "detector": {"alpha": 0.1, "bands": {"*": {"0.1": [0, 0, 0, 0]}}}}

    def fingerprints(config: dict | None = None, state: dict | None = None, **changed: torch.Tensor) -> dict[str, str]:
        save_file({**weights, **changed}, str(ckpt / "model.safetensors"))
        config = config or {"type": "rl2", "detector": {"hidden_dim": 8, "alpha": None}}
        (ckpt / "config.json").write_text(json.dumps(config))
        (ckpt / "rl2_state.json").write_text(json.dumps(state or learned))
        return {m: p.ckpt_fingerprint(ckpt, mode=m) for m in ("vanilla", "compose_always", "compose_adaptive")}

    a = fingerprints()
    for other in (
        fingerprints({"type": "rl2", "detector": {"hidden_dim": 8, "alpha": 0.3, "unseen_alpha": 0.25}}),
        fingerprints({"type": "rl2", "detector": {"hidden_dim": 16, "alpha": None}}),
        fingerprints(**{"detector.lstm.w": torch.ones(2)}),
        fingerprints(state={"format": 1, "detector": {"alpha": 0.1, "bands": {"*": {"0.1": [1, 1, 1, 1]}}}}),
        fingerprints(state={**learned, "detector": {**learned["detector"], "task_alphas": {"t": 0.1}}}),
    ):
        assert other["vanilla"] == a["vanilla"] and other["compose_always"] == a["compose_always"]
        assert other["compose_adaptive"] != a["compose_adaptive"]
    assert fingerprints() == a
    # anything else in the config or the weights still counts, for every mode
    for other in (
        fingerprints({"type": "rl2", "n_action_steps": 5, "detector": {"hidden_dim": 8, "alpha": 0.1}}),
        fingerprints(**{"steering.w": torch.ones(3)}),
        fingerprints(**{"steering.w": torch.zeros(1, 3)}),
        fingerprints(state={**learned, "contrastive_verifier": True}),
    ):
        assert all(other[m] != a[m] for m in a)


def test_a_checkpoint_is_the_same_wherever_its_run_dir_lies_and_changes_with_its_base_or_tables(tmp_path):
    """The fingerprint names the base by the weights fingerprint of the state's provenance and a rephrases table by
    its bytes, not by their paths: a copied or moved run dir keeps its finished runs; another base or table does
    not. Without that provenance the base's path still counts."""
    import torch
    from safetensors.torch import save_file

    from lerobot_rl2.pipeline.fingerprints import checkpoint_fingerprints

    table = tmp_path / "a" / "rephrases.yaml"
    table.parent.mkdir()
    table.write_text("t: [x]\n")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "rephrases.yaml").write_text("t: [x]\n")

    def fingerprint(base: str, rephrases: Path, base_weights: str | None = "7d91") -> str:
        ckpt = tmp_path / f"ckpt{len(list(tmp_path.iterdir()))}"
        ckpt.mkdir()
        save_file({"steering.w": torch.zeros(3)}, str(ckpt / "model.safetensors"))
        config = {"type": "rl2", "base_policy_path": base, "rephrases_path": str(rephrases)}
        (ckpt / "config.json").write_text(json.dumps(config))
        state = {"format": 1, "provenance": {"base_weights": base_weights} if base_weights else {}}
        (ckpt / "rl2_state.json").write_text(json.dumps(state))
        return checkpoint_fingerprints(ckpt, ["vanilla"])["vanilla"]

    here = fingerprint("/runs/a/base", table)
    assert fingerprint("/runs/b/base", tmp_path / "b" / "rephrases.yaml") == here  # a copy elsewhere
    assert fingerprint("/runs/a/base", table, base_weights="8e02") != here  # another base
    (tmp_path / "b" / "rephrases.yaml").write_text("t: [y]\n")
    assert fingerprint("/runs/a/base", tmp_path / "b" / "rephrases.yaml") != here  # another table
    assert fingerprint("/runs/a/base", table, None) != fingerprint("/runs/b/base", table, None)  # no provenance


def test_rephrase_fallback_collects_the_detectors_rollouts_in_rephrase_mode_with_rephrases_for_every_wording(tmp_path):
    """--adaptive_fallback=rephrase: every collection runs the policy in rephrase mode, and those under reworded
    instructions get a rephrases table in which each of their instructions has enough rephrases of its own."""
    import shlex

    from lerobot_rl2.data.rephrases import load_rephrases, prompts_for
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig
    from lerobot_rl2.sim.tasks import load_task_file

    p = Pipeline(PipelineConfig(scale="smoke", adaptive_fallback="rephrase", output_dir=str(tmp_path)))
    collect, _ = detector.collections(p)
    assert all("--policy.mode=rephrase" in argv for argv in collect) and len(collect) == 3
    for argv in collect:  # the instructions, their rephrases, unseen wordings: each has rephrases of its own
        opts = dict(a.split("=", 1) for a in argv[1:] if "=" in a)
        table = load_rephrases(opts["--policy.rephrases_path"])
        for spec in load_task_file(opts["--env.task_file"]).values():
            assert len(prompts_for(table, spec.instruction, spec.instruction, p.s.num_prompts)) == p.s.num_prompts
    assert f"--policy.rephrases_path={p.cfg.rephrases_path} " in shlex.join(collect[0])  # the deployment's table
    vanilla = detector.collections(Pipeline(PipelineConfig(scale="smoke", output_dir=str(tmp_path / "v"))))[0]
    assert all("--policy.mode=vanilla" in argv for argv in vanilla)


def test_steering_data_with_rollouts_trains_the_head_on_the_demos_and_the_bases_own_rollouts(smoke, tmp_path):
    """--steering_data=demos+rollouts on a finished run: the latents stage is stale and runs again (the demos' latents
    kept), collects the base's own rollouts on the in-domain tasks from training seeds, and the steering head trains
    on the merge of both."""
    import shutil

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos"))
    demo_latents = (out / "latents" / "meta" / "info.json").stat().st_mtime_ns
    mixed = PipelineConfig(scale="smoke", output_dir=str(out), steering_data="demos+rollouts")
    assert Pipeline(mixed)._stale("latents")  # made for the demos only
    _pipeline(out, "--steering_data=demos+rollouts", "--stages=[latents,steering]")
    s = SCALES["smoke"]
    assert (out / "latents" / "meta" / "info.json").stat().st_mtime_ns == demo_latents  # same inputs: kept
    rollouts = LeRobotDatasetMetadata("local/r", root=out / "steering_rollouts")
    assert rollouts.total_episodes == len(s.in_domain) * len(s.steering_rollout_seeds) * s.steering_rollout_episodes
    parts = [LeRobotDatasetMetadata("local/p", root=out / p).total_frames for p in ("latents", "latents_rollouts")]
    assert LeRobotDatasetMetadata("local/m", root=out / "latents_mixed").total_frames == sum(parts)
    assert json.loads((out / "latents.done.json").read_text())["steering_data"] == "demos+rollouts"
    train = json.loads((out / "steering/checkpoints/last/pretrained_model/train_config.json").read_text())
    assert train["dataset"]["root"] == str(out / "latents_mixed") and train["steps"] == s.steering_steps
    assert not (out / "verifier.done.json").exists()  # a later stage, of the demos-only head: stale
    assert mixed.command() == f"rl2-pipeline --scale=smoke --steering_data=demos+rollouts --output_dir={out}"
    assert not Pipeline(mixed)._stale("latents")
    assert Pipeline(PipelineConfig(scale="smoke", output_dir=str(out)))._stale("latents")  # back to demos only


def test_steering_steps_trains_a_finished_head_again_for_the_new_number_of_steps(smoke, tmp_path):
    """--steering_steps on a finished run: its steering stage is stale, is trained again from scratch (not resumed
    from the finished head's checkpoints) for the new number of steps, the stages after it are no longer done, and the
    command records the flag."""
    import shutil

    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    out = tmp_path / "run"
    shutil.copytree(smoke[0], out, ignore=shutil.ignore_patterns("videos"))
    longer = PipelineConfig(scale="smoke", output_dir=str(out), steering_steps=SCALES["smoke"].steering_steps + 2)
    default = PipelineConfig(scale="smoke", output_dir=str(out))
    assert Pipeline(longer)._stale("steering") and not Pipeline(default)._stale("steering")
    _pipeline(out, f"--steering_steps={longer.steering_steps}", "--stages=[steering]")
    train = json.loads((out / "steering/checkpoints/last/pretrained_model/train_config.json").read_text())
    assert train["steps"] == longer.steering_steps and train["resume"] is False
    assert (out / "steering/checkpoints/last").resolve().name == f"{longer.steering_steps:06d}"
    assert json.loads((out / "steering.done.json").read_text())["scale"]["steering_steps"] == longer.steering_steps
    assert not (out / "verifier.done.json").exists() and not Pipeline(longer)._stale("steering")
    assert longer.command() == f"rl2-pipeline --scale=smoke --steering_steps={longer.steering_steps} --output_dir={out}"


def test_ood_tasks_and_eval_seeds_override_the_scales_and_the_command_records_them(tmp_path):
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig

    out = tmp_path / "run"
    cfg = PipelineConfig(output_dir=str(out), ood_tasks=["tape_in_toolbox", "carrot_on_plate_dim_light"],
                         eval_seeds=[6, 7], eval_episodes=67)  # fmt: skip
    p = Pipeline(cfg)
    small = SCALES["small_strong"]  # the default scale
    assert (p.s.ood, p.s.eval_seeds, p.s.eval_episodes) == (cfg.ood_tasks, [6, 7], 67)
    assert p.s.in_domain == small.in_domain and p.s.base_steps == small.base_steps  # the rest: the scale's
    assert {(t, k) for _, t, k in p.eval_runs()} == {(t, k) for t in [*small.in_domain, *cfg.ood_tasks] for k in (6, 7)}
    assert cfg.command() == (f"rl2-pipeline --scale=small_strong --eval_episodes=67 --ood_tasks='[tape_in_toolbox,"
                             f"carrot_on_plate_dim_light]' --eval_seeds='[6,7]' --output_dir={out}")  # fmt: skip
    some = PipelineConfig(output_dir=str(out), eval_seeds=[9], modes=["vanilla", "compose_adaptive"])
    assert some.command() == (
        f"rl2-pipeline --scale=small_strong --eval_seeds='[9]' --modes='[vanilla,compose_adaptive]' --output_dir={out}"
    )  # a table of some modes names them


def test_novelty_alpha_defaults_to_the_scales_and_zero_turns_it_off_in_the_command_too(tmp_path):
    """The default run gates with the novelty test its suite table sets; ``--novelty_alpha=0`` is SAFE's band
    alone, and the command says so, so that it still gives that run once the table's default moves."""
    import draccus

    from lerobot_rl2.pipeline import PipelineConfig

    out = tmp_path / "run"
    assert SCALES["small_strong"].novelty_alpha == 0.1 and SCALES["smoke"].novelty_alpha == 0.0
    default, off = PipelineConfig(output_dir=str(out)), PipelineConfig(output_dir=str(out), novelty_alpha=0)
    smoke = PipelineConfig(output_dir=str(out), scale="smoke")
    assert (default.novelty, off.novelty, smoke.novelty) == (0.1, None, None)
    assert default.command() == f"rl2-pipeline --scale=small_strong --output_dir={out}"
    assert off.command() == f"rl2-pipeline --scale=small_strong --novelty_alpha=0 --output_dir={out}"
    parsed = draccus.parse(PipelineConfig, args=["--novelty_alpha=0", f"--output_dir={out}"])
    assert (parsed.novelty_alpha, parsed.novelty, parsed.command()) == (0.0, None, off.command())
    on = PipelineConfig(output_dir=str(out), scale="smoke", novelty_alpha=0.25)
    assert (on.novelty, on.command()) == (0.25, f"rl2-pipeline --scale=smoke --novelty_alpha=0.25 --output_dir={out}")
