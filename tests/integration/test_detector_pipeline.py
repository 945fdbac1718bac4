"""rl2-collect-rollouts -> rl2-train-detector on the bundled sim with a tiny base, and the band lookup."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from eval_helpers import run_script

from lerobot_rl2.configs import bundled
from lerobot_rl2.data.rollouts import Rollout, RolloutError, load_rollouts
from lerobot_rl2.heads.calibration import CalibrationError
from lerobot_rl2.heads.conformal import COMBINED_BAND
from lerobot_rl2.heads.detector_training import (
    DetectorGrid,
    check_labels,
    first_steps,
    fit_novelty_test,
    train_and_calibrate,
)

TASK_FILE = str(bundled("piperx_detector_smoke_tasks.yaml"))
TASKS = ["cube_on_towel_or_not", "carrot_on_plate_or_not"]


def _collect(base: Path, root: Path, episodes: int) -> None:
    run_script("collect_rollouts", f"--policy.path={base}", "--policy.n_action_steps=5", "--env.type=piperx",
               f"--env.task_file={TASK_FILE}", "--env.terminate_on_success=false", "--env.episode_length=20",
               "--env.image_size=32", f"--tasks=[{','.join(TASKS)}]", f"--episodes_per_seed={episodes}",
               "--seeds=[0,1]", "--batch_size=8", f"--root={root}")  # fmt: skip


@pytest.fixture(scope="module")
def rollouts_root(tiny_base_dirs, tmp_path_factory):
    root = tmp_path_factory.mktemp("rollouts") / "ds"
    _collect(tiny_base_dirs["smolvla"], root, episodes=4)
    first, _ = load_rollouts(root)
    _collect(tiny_base_dirs["smolvla"], root, episodes=16)  # resumes: only the missing episodes run
    return root, first


def test_collect_rollouts_writes_a_resumable_lerobot_dataset(rollouts_root, tiny_base_dirs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, first = rollouts_root
    rollouts, meta = load_rollouts(root)
    assert len(rollouts) == 2 * 2 * 16 and len(first) == 2 * 2 * 4
    keys = Counter((r.env_task, r.seed, r.episode) for r in rollouts)
    assert max(keys.values()) == 1  # no episode recorded twice across the resume
    by_key = {(r.env_task, r.seed, r.episode): r for r in rollouts}
    for r in first:  # the first run's episodes are kept as they were
        np.testing.assert_array_equal(by_key[(r.env_task, r.seed, r.episode)].latents, r.latents)
    assert meta["n_action_steps"] == 5 and meta["mode"] == "vanilla"
    assert {r.length for r in rollouts} == {20} and {len(r.latents) for r in rollouts} == {4}  # 20 steps / 5
    steps, feat = meta["per_step_shape"]
    assert rollouts[0].per_step.shape == (4, steps, feat)
    # the stored latent is the per-step latent aggregated as the policy does (mean tokens, first step)
    np.testing.assert_allclose(rollouts[0].latents, rollouts[0].per_step[:, 0], atol=1e-6)
    assert {r.task for r in rollouts} == {"put the red cube on the towel", "put the carrot on the plate"}
    outcomes = Counter(r.success for r in rollouts)
    assert outcomes[True] >= 8 and outcomes[False] >= 8  # the task file makes both outcomes likely
    ds = LeRobotDataset("local/rl2_rollouts", root=root)
    assert ds.meta.total_episodes == 64 and ds[0]["observation.rl2.latent"].shape == (feat,)


def test_collect_rollouts_refuses_a_different_policy_setup_on_resume(rollouts_root, tiny_base_dirs):
    root, _ = rollouts_root
    with pytest.raises(RolloutError, match="other settings"):
        run_script("collect_rollouts", f"--policy.path={tiny_base_dirs['pi0']}", "--env.type=piperx",
                   f"--env.task_file={TASK_FILE}", f"--tasks=[{','.join(TASKS)}]", f"--root={root}")  # fmt: skip


def _collect_one(policy: Path, root: Path, *extra: str) -> None:
    run_script("collect_rollouts", f"--policy.path={policy}", "--policy.n_action_steps=5", "--env.type=piperx",
               f"--env.task_file={TASK_FILE}", "--env.episode_length=10", "--env.image_size=32",
               f"--tasks=[{TASKS[0]}]",
               "--episodes_per_seed=1", "--seeds=[0]", "--batch_size=1", f"--root={root}", *extra)  # fmt: skip


def test_a_resume_with_other_base_weights_at_the_same_path_is_refused_and_so_is_the_detector(tmp_path):
    """A fine-tune written over the base's folder: the path is the same, the latents are not."""
    from lerobot_rl2.bases.loading import weights_fingerprint
    from lerobot_rl2.bases.tiny import make_tiny_base

    base, root = tmp_path / "base", tmp_path / "ds"
    make_tiny_base("smolvla", base, seed=1)
    before = weights_fingerprint(base)
    _collect_one(base, root)
    assert load_rollouts(root)[1]["base_weights"] == before
    make_tiny_base("smolvla", base, seed=2)
    after = weights_fingerprint(base)
    with pytest.raises(RolloutError, match=rf"'base_weights': \('{before}', '{after}'\).*Use another --root"):
        _collect_one(base, root, "--episodes_per_seed=2")
    with pytest.raises(RolloutError, match=rf"weights fingerprint is {before}, and {base} now has {after}"):
        run_script("train_detector", f"--rollouts=[{root}]", f"--output_dir={tmp_path / 'det'}")
    # the novelty test's in-domain rollouts must come from the same base as --rollouts
    _collect_one(base, tmp_path / "ds2")
    with pytest.raises(RolloutError, match=rf"{root} was collected with another base_weights than --rollouts"):
        run_script("train_detector", f"--rollouts=[{tmp_path / 'ds2'}]", f"--novelty_rollouts=[{root}]",
                   f"--output_dir={tmp_path / 'det'}")  # fmt: skip


def test_a_resume_with_other_heads_is_refused_and_vanilla_rollouts_ignore_the_heads(tiny_base_dirs, tmp_path):
    """Rollouts in a mode that uses the heads (here ``repeated``: the critic verifier picks) depend on their
    weights; the base alone (``vanilla``) does not, so its rollouts record no heads."""
    from lerobot_rl2 import RL2Config, RL2Policy

    ckpts = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        cfg = RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), n_action_steps=5, push_to_hub=False)
        RL2Policy(cfg).save_pretrained(tmp_path / f"rl2_{seed}")
        ckpts.append(tmp_path / f"rl2_{seed}")
    _collect_one(ckpts[0], tmp_path / "repeated", "--policy.mode=repeated")
    made = load_rollouts(tmp_path / "repeated")[1]["heads"]
    assert made is not None
    with pytest.raises(RolloutError, match=rf"'heads': \('{made}', '[0-9a-f]{{16}}'\)"):
        _collect_one(ckpts[1], tmp_path / "repeated", "--policy.mode=repeated", "--episodes_per_seed=2")
    _collect_one(ckpts[0], tmp_path / "vanilla")
    assert load_rollouts(tmp_path / "vanilla")[1]["heads"] is None
    _collect_one(ckpts[1], tmp_path / "vanilla", "--episodes_per_seed=2")  # the base alone: the same rollouts
    assert len(load_rollouts(tmp_path / "vanilla")[0]) == 2


def test_reworded_tasks_tell_the_env_another_instruction_and_nothing_else(rollouts_root, tiny_base_dirs, tmp_path):
    """``--reworded_tasks`` (how rollouts run Meta-World under other wordings): told its own instruction, a task
    gives the first collection's episodes bit for bit; told another, the same episodes record it and its latents."""
    from lerobot_rl2.data.rephrases import save_reworded_tasks

    _, first = rollouts_root
    told = {"same_words": (TASKS[0], "put the red cube on the towel"), "new_words": (TASKS[1], "plate up the carrot")}
    root = tmp_path / "reworded"
    run_script("collect_rollouts", f"--policy.path={tiny_base_dirs['smolvla']}", "--policy.n_action_steps=5",
               "--env.type=piperx", f"--env.task_file={TASK_FILE}", "--env.terminate_on_success=false",
               "--env.episode_length=20", "--env.image_size=32", "--tasks=[same_words,new_words]",
               f"--reworded_tasks={save_reworded_tasks(told, tmp_path / 'told.yaml')}", "--episodes_per_seed=4",
               "--seeds=[0,1]", "--batch_size=8", f"--root={root}")  # fmt: skip
    rollouts, meta = load_rollouts(root)
    assert meta["reworded"] == {k: list(v) for k, v in told.items()}
    before = {(r.env_task, r.seed, r.episode): r for r in first}
    for r in rollouts:
        orig = before[(told[r.env_task][0], r.seed, r.episode)]  # the same env task, seeds and noise
        assert r.task == told[r.env_task][1]
        if r.env_task == "same_words":
            np.testing.assert_array_equal(r.latents, orig.latents)
        else:
            assert orig.task == "put the carrot on the plate" and not np.allclose(r.latents[0], orig.latents[0])


def test_train_detector_writes_checkpoint_bands_and_plots(rollouts_root, tmp_path):
    from eval_helpers import lerobot_eval

    from lerobot_rl2 import RL2Policy

    root, _ = rollouts_root
    out = tmp_path / "det"
    run_script("train_detector", f"--rollouts=[{root}]", f"--output_dir={out}", "--grid.lrs=[1e-3]",
               "--grid.lambda_regs=[1e-3,1e-1]", "--grid.step_aggs=[first,mean]", "--grid.seeds=[0,1]",
               "--epochs=60", "--detector.hidden_dim=32", "--alphas=[0.05,0.1,0.2,0.3]",
               f"--novelty_rollouts=[{root}]")  # fmt: skip
    report = json.loads((out / "detector_report.json").read_text())
    assert len(report["grid"]) == 4 and all(len(g["val_auc"]) == 2 for g in report["grid"])
    best = max(report["grid"], key=lambda g: g["mean_val_auc"])
    assert (report["step_agg"], report["lambda_reg"]) == (best["step_agg"], best["lambda_reg"])
    assert report["chosen_alpha"] == report["top_alphas"][0] and len(report["top_alphas"]) == 3
    # the combined band's own ranking, for unseen instructions (the paper: pooled α for OOD tasks)
    combined = max(report["metrics"]["combined"], key=lambda m: m["balanced_accuracy"])["balanced_accuracy"]
    unseen = next(m for m in report["metrics"]["combined"] if m["alpha"] == report["chosen_unseen_alpha"])
    assert report["chosen_unseen_alpha"] == report["top_alphas_unseen"][0] and unseen["balanced_accuracy"] == combined
    for name in ("scores_and_bands.png", "alpha_selection.png", "roc.png"):
        assert (out / "plots" / name).stat().st_size > 5000

    ckpt = out / "pretrained_model"
    policy = RL2Policy.from_pretrained(ckpt)
    cal = policy.rl2_state.detector  # rl2_state.json, next to the weights; the config holds hyperparameters only
    assert cal.alpha == report["chosen_alpha"] and policy.config.detector.hidden_dim == 32 and cal.replan_steps == 5
    assert cal.unseen_alpha == report["chosen_unseen_alpha"] and policy.config.detector.alpha is None
    assert COMBINED_BAND in cal.bands and cal.alphas == [0.05, 0.1, 0.2, 0.3]
    assert "band" not in json.dumps(json.loads((ckpt / "config.json").read_text())["detector"]).replace('"band":', "")
    for task, per_alpha in report["bands"].items():  # the checkpoint holds exactly the calibrated bands
        stored = cal.bands[task][cal.alpha][: len(per_alpha[str(cal.alpha)])]
        np.testing.assert_allclose(stored, per_alpha[str(cal.alpha)], rtol=1e-6)
    # the novelty test: fitted on the given rollouts' first steps, split as the detector's rollouts are
    known = load_rollouts(root)[0]
    again = fit_novelty_test(known, report["step_agg"])
    assert len(cal.novelty.reference) + len(cal.novelty.calibration) == len(known) == 64
    assert report["novelty"]["n_calibration"] == len(cal.novelty.calibration)
    firsts = first_steps(known, report["step_agg"])
    np.testing.assert_allclose(cal.novelty.p_value(firsts), again.p_value(firsts), rtol=1e-12)
    # and it runs adaptive steering (SAFE's band and the novelty test) under lerobot-eval on the same tasks
    info = lerobot_eval(ckpt, tmp_path / "eval", "--policy.mode=compose_adaptive", "--policy.sampling.num_prompts=1",
                        "--policy.detector.novelty_alpha=0.2",
                        "--policy.sampling.samples_per_prompt=2", f"--env.task_file={TASK_FILE}",
                        task=TASKS[0], episodes=2, episode_length=10)  # fmt: skip
    assert info["overall"]["n_episodes"] == 2


def _synthetic(n: int, success: bool, task: str = "t") -> list[Rollout]:
    rng = np.random.default_rng(0 if success else 1)
    return [Rollout(i, task, task, 0, i, success, 10, rng.normal(size=(5, 3)).astype(np.float32),
                    rng.normal(size=(5, 2, 3)).astype(np.float32)) for i in range(n)]  # fmt: skip


@pytest.mark.parametrize("success", [True, False])
def test_rollouts_with_one_outcome_only_get_a_clear_error(success):
    with pytest.raises(RolloutError, match="needs both"):
        check_labels(_synthetic(10, success))
    with pytest.raises(RolloutError, match="needs both"):
        train_and_calibrate(_synthetic(10, success), _det_cfg(), DetectorGrid([1e-3], [1e-3], ["first"], [0]), epochs=2)


def test_too_few_successes_to_calibrate_are_refused_before_training():
    """2 successes of 32 split 60/40 leave < 4 in validation: no band can be calibrated, and training says so first."""
    from lerobot_rl2.heads.detector_training import check_trainable

    few = _synthetic(2, True) + _synthetic(30, False)
    with pytest.raises(RolloutError, match="needs >= 4"):
        check_trainable(few)
    with pytest.raises(RolloutError, match="needs >= 4"):
        train_and_calibrate(few, _det_cfg(), DetectorGrid([1e-3], [1e-3], ["first"], [0]), epochs=2)
    train, val = check_trainable(_synthetic(12, True) + _synthetic(30, False))  # 12 -> 5 in validation: enough
    assert sum(r.success for r in val) >= 4 and len(train) + len(val) == 42


def _det_cfg():
    from lerobot_rl2.configuration_rl2 import DetectorConfig

    return DetectorConfig(hidden_dim=8)


def test_band_lookup_per_task_combined_fallback_and_env_time(tiny_base_dirs):
    from lerobot_rl2 import RL2Config, RL2Policy

    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), push_to_hub=False, n_action_steps=10)
    policy = RL2Policy(cfg)
    ramp = np.arange(6, dtype=np.float32)
    two = {"*": {0.1: ramp + 10, 0.2: ramp}, "seen task": {0.1: ramp + 200, 0.2: ramp + 100}}  # lower at larger α
    policy.set_detector_bands(two, alpha=0.2, replan_steps=5)
    # replanning every 10 env steps = every 2 calibration steps; unknown tasks use the combined band
    assert policy.band_limits(1, ["seen task", "new task"]).tolist() == [102.0, 2.0]
    assert policy.band_limits(9, ["seen task"]).tolist() == [105.0]  # held past the calibrated horizon
    policy.config.detector.band = "combined"
    assert policy.band_limits(1, ["seen task"]).tolist() == [2.0]
    # an unseen instruction runs the combined band at unseen_alpha; a seen one its own band at alpha
    policy.config.detector.band = "per_task"
    policy.set_detector_bands(two, alpha=0.2, replan_steps=5, unseen_alpha=0.1)
    assert policy.band_limits(1, ["seen task", "new task"]).tolist() == [102.0, 12.0]
    policy.config.detector.band = "combined"  # every instruction on the combined band: alpha for all
    assert policy.band_limits(1, ["seen task", "new task"]).tolist() == [2.0, 2.0]
    with pytest.raises(CalibrationError, match=r"detector.alpha=0.3 has no calibrated band; choose one of \[0.1\]"):
        policy.set_detector_bands({"*": {0.1: ramp}}, alpha=0.3)
    with pytest.raises(CalibrationError, match=r"unseen_alpha=0\.3 has no calibrated band"):
        policy.set_detector_bands({"*": {0.1: ramp}}, alpha=0.1, unseen_alpha=0.3)
    # a task's own α (the alpha stage's per-task pick) overrides alpha on that task's band only
    policy.config.detector.band = "per_task"
    three = {**two, "other task": {0.1: ramp + 400, 0.2: ramp + 300}}
    policy.set_detector_bands(three, alpha=0.2, replan_steps=5, unseen_alpha=0.1)
    policy.rl2_state.detector.task_alphas = {"seen task": 0.1}
    assert policy.band_limits(1, ["seen task", "other task", "new task"]).tolist() == [202.0, 302.0, 12.0]
    policy.config.detector.alpha = 0.1  # --policy.detector.alpha: every instruction with a band of its own
    assert policy.band_limits(1, ["seen task", "other task", "new task"]).tolist() == [202.0, 402.0, 12.0]


def _calibration(**kw):
    from lerobot_rl2.heads.calibration import DetectorCalibration

    bands = {"*": {0.1: np.array([3.0, 3.0]), 0.2: np.array([2.0, 2.0])}, "a": {0.1: np.ones(2), 0.2: np.zeros(2)}}
    return DetectorCalibration(**{"bands": bands, "replan_steps": 5, "alpha": 0.1, **kw})


def test_calibrations_are_validated_by_name():
    assert _calibration(task_alphas={"a": 0.2}).band("a").tolist() == [0.0, 0.0]
    with pytest.raises(CalibrationError, match=r"task_alphas names \['b'\], which have no band of their own"):
        _calibration(task_alphas={"b": 0.1})
    with pytest.raises(CalibrationError, match=r"task_alphas\['a'\]=0.3 has no calibrated band"):
        _calibration(task_alphas={"a": 0.3})
    with pytest.raises(CalibrationError, match=r"task_alphas\['a'\] must be an α in \(0, 1\), got 1.5"):
        _calibration(task_alphas={"a": 1.5})
    nan = {"*": {0.1: np.array([np.nan, 1.0])}}
    with pytest.raises(CalibrationError, match=r"bands\['\*'\]\[0.1\] must be a non-empty list of numbers, no NaN"):
        _calibration(bands=nan)
    # each α's band is calibrated on its own, so a larger α's may lie above a smaller one's (SAFE's bands are not
    # nested): such a calibration is what rl2-train-detector writes, and it loads
    rising = {"*": {0.1: np.array([1.0, 1.0]), 0.2: np.array([1.0, 1.5])}}
    assert _calibration(bands=rising).band("new task", alpha=0.2).tolist() == [1.0, 1.5]
    with pytest.raises(CalibrationError, match=r"bands\['a'\] has α \[0.1\], the others \[0.1, 0.2\]"):
        _calibration(bands={**_calibration().bands, "a": {0.1: np.ones(2)}})
    with pytest.raises(CalibrationError, match=r'needs the combined band "\*"'):
        _calibration(bands={"a": {0.1: np.ones(2)}})


def test_rl2_state_round_trips_and_a_bad_file_names_its_path_and_field(tmp_path):
    from lerobot_rl2.heads.calibration import STATE_FILE, RL2State

    state = RL2State(detector=_calibration(unseen_alpha=0.2, task_alphas={"a": 0.2}), contrastive_verifier=True)
    state.save(tmp_path)
    back = RL2State.load(tmp_path)
    assert back.contrastive_verifier and back.detector.to_json() == state.detector.to_json()
    assert RL2State.load(tmp_path / "nothing_here") == RL2State()  # an untrained checkpoint
    path = tmp_path / STATE_FILE
    data = json.loads(path.read_text())
    # reordering instructions or α changes nothing: bands are found by name
    data["detector"]["bands"] = dict(reversed(list(data["detector"]["bands"].items())))
    path.write_text(json.dumps(data))
    assert RL2State.load(tmp_path).detector.band("a").tolist() == [0.0, 0.0]
    data["detector"]["bands"]["a"]["0.1"][1] = float("nan")
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=rf"{path}: detector.bands\['a'\]\[0.1\] must be a non-empty list"):
        RL2State.load(tmp_path)
    data["detector"]["bands"]["a"]["0.1"] = "high"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=rf"{path}: detector.bands\['a'\]\[0.1\] must be a list of numbers"):
        RL2State.load(tmp_path)
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match=rf"{path} is not valid JSON"):
        RL2State.load(tmp_path)


def test_per_task_alpha_ranking_uses_each_tasks_own_rollouts_and_band():
    """Task a: successes score 0, failures 5 from step 2 on; its band flags them at every α. Task b's rollouts
    (successes only) get no ranking; and adding task c's rollouts leaves task a's ranking as it was."""
    from types import SimpleNamespace

    from lerobot_rl2.heads.conformal import COMBINED_BAND, calibrate_band, evaluate_band, select_alphas
    from lerobot_rl2.heads.detector_training import rank_alphas_per_task

    alphas = [0.1, 0.2, 0.3, 0.4]
    rng = np.random.default_rng(0)

    def rollouts(task: str, n_succ: int, n_fail: int) -> list[tuple]:
        out = [(SimpleNamespace(task=task, success=True), rng.uniform(0, 1, 8).astype(np.float32))
               for _ in range(n_succ)]  # fmt: skip
        out += [(SimpleNamespace(task=task, success=False), np.r_[rng.uniform(0, 1, 2), np.full(6, 5.0)])
                for _ in range(n_fail)]  # fmt: skip
        return out

    val = rollouts("a", 6, 3) + rollouts("b", 5, 0)
    bands = {t: {x: calibrate_band([c for r, c in val if r.task == t and r.success], x) for x in alphas}
             for t in ("a", "b")}  # fmt: skip
    bands[COMBINED_BAND] = bands["a"]
    ranked = rank_alphas_per_task(bands, [r for r, _ in val], [c for _, c in val], alphas, 1.0, 3, True)
    assert list(ranked) == ["a"] and len(ranked["a"]) == 3
    own = [c for r, c in val if r.task == "a"]
    failed = [not r.success for r, _ in val if r.task == "a"]
    expected = select_alphas([evaluate_band(bands["a"][x], own, failed) for x in alphas], k=3)
    assert ranked["a"] == expected
    more = val + rollouts("c", 4, 4)
    bands["c"] = bands["a"]
    again = rank_alphas_per_task(bands, [r for r, _ in more], [c for _, c in more], alphas, 1.0, 3, True)
    assert again["a"] == ranked["a"] and set(again) == {"a", "c"}


def test_a_checkpoint_of_the_earlier_layout_is_named_and_converts_exactly(tiny_base_dirs, tmp_path):
    """Before rl2_state.json, the bands sat in the weights (detector_bands) and the α in config.json: such a
    checkpoint fails with the command that converts it, and converted it runs the same bands."""
    from safetensors.torch import load_file, save_file

    from lerobot_rl2 import RL2Config, RL2Policy
    from lerobot_rl2.scripts.common import rl2_config_from_path
    from lerobot_rl2.scripts.convert_checkpoint import ConvertCheckpointConfig, run

    policy = RL2Policy(RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), push_to_hub=False))
    ramp = np.arange(4, dtype=np.float32)
    bands = {"*": {0.1: ramp + 10, 0.2: ramp}, "seen task": {0.1: ramp + 200, 0.2: ramp + 100}}
    policy.set_detector_bands(bands, alpha=0.2, replan_steps=5, unseen_alpha=0.1)
    policy.rl2_state.detector.task_alphas = {"seen task": 0.1}
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    want = policy.band_limits(1, ["seen task", "new task"])
    # the earlier layout, as its code wrote it
    config = json.loads((ckpt / "config.json").read_text())
    config["detector"] |= {"band_tasks": ["*", "seen task"], "band_alphas": [0.1, 0.2], "band_length": 4,
                           "band_replan_steps": 5, "task_alphas": {"seen task": 0.1}, "alpha": 0.2,
                           "unseen_alpha": 0.1}  # fmt: skip
    config["verifier"]["contrastive_trained"] = False
    (ckpt / "config.json").write_text(json.dumps(config))
    stacked = torch.tensor(np.array([[bands[t][a] for a in (0.1, 0.2)] for t in ("*", "seen task")]))
    save_file(
        {**load_file(str(ckpt / "model.safetensors")), "detector_bands": stacked}, str(ckpt / "model.safetensors")
    )
    (ckpt / "rl2_state.json").unlink()

    msg = (
        r"holds learned state in its config \(detector.band_tasks, .*verifier.contrastive_trained\), the layout "
        rf"before rl2_state.json: convert it once with `rl2-convert-checkpoint --path={ckpt}`"
    )
    with pytest.raises(CalibrationError, match=msg):
        rl2_config_from_path(str(ckpt))
    from draccus.utils import DecodingError
    from lerobot.configs.policies import PreTrainedConfig

    with pytest.raises(DecodingError, match=r"The fields `band_tasks`.* are not valid for DetectorConfig"):
        PreTrainedConfig.from_pretrained(ckpt)  # lerobot-eval's parse: draccus's words (docs/detector.md)
    assert "converted" in run(ConvertCheckpointConfig(path=str(ckpt)))
    back = RL2Policy.from_pretrained(ckpt)
    torch.testing.assert_close(back.band_limits(1, ["seen task", "new task"]), want)
    assert back.rl2_state.detector.task_alphas == {"seen task": 0.1} and "detector_bands" not in load_file(
        str(ckpt / "model.safetensors"))  # fmt: skip
    assert "already has the current layout" in run(ConvertCheckpointConfig(path=str(ckpt)))
