"""The evidence protocol: seed blocks, episode records, their statistics and ``rl2-report`` (known answers, the
errors bad records get, and the committed results reproduced from their committed episodes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_rl2.evidence.records import (
    FIELDS,
    RecordError,
    first_flagged_steps,
    load_episodes,
    run_records,
    write_episodes,
)
from lerobot_rl2.evidence.report import build_report, report_markdown, write_report
from lerobot_rl2.evidence.seeds import seed_blocks
from lerobot_rl2.evidence.stats import exact_mcnemar, paired_difference_interval, wilson_interval

REPO = Path(__file__).resolve().parents[3]
RESULTS = REPO / "docs" / "results"
BIN = Path(sys.executable).parent


# ------------------------------------------------------------------------------------------------ statistics
@pytest.mark.parametrize(("k", "n", "lo", "hi"), [(0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634),
                                                    (10, 10, 0.7225, 1.0), (45, 100, 0.3561, 0.5476)])  # fmt: skip
def test_wilson_interval_known_answers(k, n, lo, hi):
    assert wilson_interval(k, n) == pytest.approx((lo, hi), abs=5e-5)


@pytest.mark.parametrize("n", [7, 60, 100, 201])
def test_wilson_interval_holds_the_rate_exactly_at_its_edges(n):
    # rounding put the lower bound at none of n a hair above 0 (3.5e-18 for n = 100): the figure then refused it
    assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0
    assert all(lo <= k / n <= hi for k in range(n + 1) for lo, hi in [wilson_interval(k, n)])


def test_the_report_figure_draws_a_task_no_episode_solved(tmp_path):
    from lerobot_rl2.evidence.plotting import plot_report

    rep = build_report(_records({("a_ood", "vanilla"): [False] * 100, ("a_ood", "compose_adaptive"): [True] * 100}))
    assert plot_report(rep, tmp_path / "results.png").stat().st_size > 0


def test_exact_mcnemar_known_answers_and_scipy():
    from scipy.stats import binomtest

    assert exact_mcnemar(9, 1) == pytest.approx(22 / 1024)  # 2 * (C(10,0) + C(10,1)) / 2^10
    assert exact_mcnemar(9, 0) == pytest.approx(2 / 512)
    assert exact_mcnemar(0, 0) == 1.0 and exact_mcnemar(3, 3) == 1.0
    for a in range(0, 30, 3):
        for b in range(0, 30, 4):
            if a + b:
                assert exact_mcnemar(a, b) == pytest.approx(binomtest(a, a + b, 0.5).pvalue, rel=1e-9), (a, b)


def test_paired_difference_interval_known_answer_and_bad_counts():
    # Agresti-Min: b' = 10.5, c' = 2.5, n' = 52; d = 8/52; half = z * sqrt(13 - 64/52) / 52
    assert paired_difference_interval(10, 2, 50) == pytest.approx((0.024540, 0.283152), abs=5e-6)
    assert paired_difference_interval(0, 0, 10) == pytest.approx((-1.959964 / 12, 1.959964 / 12), abs=5e-6)
    with pytest.raises(ValueError, match=r"need 0 <= only_a \+ only_b <= pairs"):
        paired_difference_interval(6, 5, 10)


# ------------------------------------------------------------------------------------------------ seed blocks
def test_the_suites_blocks_hold_every_stage_of_the_pipeline():
    from lerobot_rl2.data.rollouts import env_seed
    from lerobot_rl2.pipeline import SUITES

    for suite in ("piperx", "metaworld"):
        b = seed_blocks(suite)
        for s in SUITES[suite].scales.values():
            assert b.block_of(env_seed(max(s.rollout_seeds) + 3, s.rollout_episodes), 1) == "train"
            assert b.block_of(b.validation_start(), s.alpha_sweep_episodes) == "validation"
            for k in range(10):  # eval seeds: in the test block, no two sharing an initial state
                assert b.block_of(b.test_start(k), s.eval_episodes) == "test"
                assert b.test_start(k) + s.eval_episodes <= b.test_start(k + 1)


# ------------------------------------------------------------------------------------------------ records
def _telemetry(path: Path, steps: list[tuple[int, int, int, str]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps({"episode_batch": b, "env": e, "step": s, "branch": br}) + "\n"
                            for b, e, s, br in steps))  # fmt: skip
    return path


def test_first_flagged_step_counts_only_steps_inside_the_episode(tmp_path):
    # two batches of two envs, 10 actions per replanning step; episode lengths 30, 12, 50, 50
    steps = [(0, 0, 0, "rephrase"), (0, 1, 0, "rephrase"), (0, 0, 1, "compose"), (0, 1, 1, "rephrase"),
             (0, 0, 2, "compose"), (0, 1, 2, "compose"),  # env 1 ended at step 12: its step 2 starts at 20
             (1, 0, 0, "compose"), (1, 1, 0, "rephrase"), (1, 0, 1, "rephrase"), (1, 1, 1, "rephrase")]  # fmt: skip
    t = _telemetry(tmp_path / "telemetry.jsonl", steps)
    assert first_flagged_steps(t, [30, 12, 50, 50], 10) == [1, None, 0, None]
    assert first_flagged_steps(t, [30, 12, 50], 10) == [1, None, 0]  # --eval.n_episodes cuts the last batch


def _eval_run(run: Path, successes: list[bool], lengths: list[int], start: int, ckpt: Path) -> Path:
    run.mkdir(parents=True)
    metrics = {"sum_rewards": [0.0] * len(successes), "successes": successes}  # lerobot-eval 0.6's layout
    (run / "eval_info.json").write_text(json.dumps({"per_task": [{"task_group": "piperx", "task_id": 0,
                                                                  "metrics": metrics}]}))  # fmt: skip
    (run / "episode_lengths.json").write_text(json.dumps(lengths))
    (run / "rl2_checkpoint.json").write_text(json.dumps({"path": str(ckpt), "fingerprint": "abc", "start_seed": start}))
    return run


def test_run_records_from_an_eval_run(tmp_path):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"n_action_steps": 10}))
    run = _eval_run(tmp_path / "run", [True, False], [25, 80], 1000, ckpt)
    _telemetry(run / "telemetry" / "telemetry.jsonl", [(0, 0, 0, "compose"), (0, 1, 0, "rephrase"),
                                                        (0, 0, 1, "compose"), (0, 1, 1, "compose")])  # fmt: skip
    meta = {"suite": "piperx", "scale": "small", "task": "t", "split": "ood", "mode": "compose_adaptive",
            "seed_block": "test", "seed": 0}  # fmt: skip
    records = run_records(run, **meta)
    assert [(r["episode_index"], r["env_seed"], r["success"], r["length"], r["first_flagged_step"]) for r in records] \
        == [(0, 1000, True, 25, 0), (1, 1001, False, 80, 1)]  # fmt: skip
    assert all(r["fingerprint"] == "abc" and r["start_seed"] == 1000 for r in records)
    path = write_episodes(records, tmp_path / "episodes.jsonl")
    assert load_episodes(path) == records  # a round trip
    (run / "episode_lengths.json").unlink()
    with pytest.raises(RecordError, match=r"not a finished eval run .*episode_lengths.json"):
        run_records(run, **meta)


def _record(**kw) -> dict:
    r = {"suite": "piperx", "scale": "small", "task": "a", "split": "in_domain", "mode": "vanilla",
         "seed_block": "test", "seed": 0, "start_seed": 10, "episode_index": 0, "env_seed": 10, "success": True,
         "length": 5, "first_flagged_step": None, "fingerprint": "f"}  # fmt: skip
    return {**r, **kw}


# ------------------------------------------------------------------------------------------------ report
def _records(outcomes: dict[tuple[str, str], list[bool]], flagged: list[int | None] = ()) -> list[dict]:
    out = []
    for (task, mode), successes in outcomes.items():
        for i, s in enumerate(successes):
            step = flagged[i] if mode == "compose_adaptive" and flagged else None
            split = "ood" if task.endswith("_ood") else "in_domain"
            out.append(_record(task=task, split=split, mode=mode, episode_index=i, success=s, first_flagged_step=step))
    return out


def test_report_known_answers():
    t, f = True, False
    recs = _records({("a_ood", "vanilla"): [f, f, f, f, t, t, f, f, f, f],
                     ("a_ood", "compose_adaptive"): [t, t, t, t, t, f, t, t, t, f],
                     ("b", "vanilla"): [t, t, f, f], ("b", "compose_adaptive"): [t, t, f, t]},
                    flagged=[0, 0, 1, None, 0, None, 2, 0, 0, None])  # fmt: skip
    rep = build_report(recs)
    assert rep["modes"] == ["vanilla", "compose_adaptive"] and rep["tasks"] == {"in_domain": ["b"], "ood": ["a_ood"]}
    c = rep["cells"]["a_ood"]["compose_adaptive"]
    assert (c["n"], c["successes"], c["rate"]) == (10, 8, 80.0)
    assert c["ci"] == pytest.approx([100 * x for x in wilson_interval(8, 10)])
    # OOD pairs: adaptive alone solved episodes 0,1,2,3,6,7,8 (7), vanilla alone episode 5 (1)
    p = rep["paired"]["ood"]["vanilla"]
    assert (p["pairs"], p["only_reference"], p["only_other"]) == (10, 7, 1)
    assert p["difference"] == pytest.approx(60.0) and p["p"] == pytest.approx(exact_mcnemar(7, 1))
    assert rep["averages"]["in_domain"]["compose_adaptive"]["successes"] == 3
    # flags (episode i of each task: flagged[i]): OOD 0,1,4,7,8 at the first step; in-domain episodes 0-3
    # OOD failures (episodes 5, 9) unflagged: all 7 flags fell on successes; in-domain failure 2 flagged at step 1
    assert rep["flagged"]["ood"] == {"episodes": 10, "at_first_step": 5, "ever": 7, "failures": 2,
                                     "failures_flagged": 0, "failures_median_first_step": None,
                                     "successes_flagged": 7}  # fmt: skip
    assert rep["flagged"]["in_domain"] == {"episodes": 4, "at_first_step": 2, "ever": 3, "failures": 1,
                                           "failures_flagged": 1, "failures_median_first_step": 1,
                                           "successes_flagged": 2}  # fmt: skip
    page = report_markdown(rep)
    assert "| a_ood | ood | 20.0 [5.7, 51.0] | 80.0 [49.0, 94.3] |" in page
    assert "| ood | `vanilla` | 10 | 7 | 1 | +60.0 | 0.070 |" in page
    with pytest.raises(ValueError, match="mix suites"):
        build_report([*recs, _record(suite="metaworld", episode_index=99)])


def test_the_flags_are_counted_by_outcome_with_the_failures_median_first_flagged_step():
    t, f = True, False
    recs = _records({("a_ood", "vanilla"): [f] * 6, ("a_ood", "compose_adaptive"): [t, t, f, f, f, f]},
                    flagged=[None, 2, 6, None, 4, 7])  # fmt: skip
    rep = build_report(recs)
    # failures: episodes 2-5, flagged at 6, 4, 7 (median 6); one of the two successes flagged
    assert rep["flagged"]["ood"] == {"episodes": 6, "at_first_step": 0, "ever": 4, "failures": 4,
                                     "failures_flagged": 3, "failures_median_first_step": 6,
                                     "successes_flagged": 1}  # fmt: skip
    recs[-1]["first_flagged_step"] = None  # failures flagged at 6 and 4: the median of an even count is their mean
    rep = build_report(recs)
    assert rep["flagged"]["ood"]["failures_median_first_step"] == 5
    assert (
        "ood: 0 of 6 at the first replanning step, 3 ever: 2 of its 4 failures, from replanning step 5 "
        "(median), 1 of its 2 successes."
    ) in report_markdown(rep)


def test_the_targets_are_judged_from_the_report_with_how_far_each_falls_short():
    t, f = True, False
    recs = _records({("a_ood", "vanilla"): [f] * 20, ("a_ood", "repeated"): [t] * 3 + [f] * 17,
                     ("a_ood", "rephrase"): [t] * 4 + [f] * 16, ("a_ood", "compose_always"): [t] * 17 + [f] * 3,
                     ("a_ood", "compose_adaptive"): [t] * 16 + [f] * 4,
                     ("b", "vanilla"): [t] * 5 + [f] * 5, ("b", "compose_adaptive"): [t] * 5 + [f] * 5})  # fmt: skip
    rows = build_report(recs)["targets"]
    # OOD: rephrase (20 %) is the better plain mode; adaptive alone solved episodes 4-15: +60 points, p = 2 / 2^12
    assert rows[0]["measured"] == "+60.0 points against `rephrase`, p = 0.000488" and rows[0]["met"]
    # in-domain: no discordant pair among 10: the interval is ±z/12, far wider than the 1-point margin
    assert rows[1]["measured"] == "+0.0 points [-16.3, +16.3]" and rows[1]["short_by"] == pytest.approx(15.3)
    assert rows[2]["measured"].startswith("-5.0 points") and rows[2]["short_by"] == 5.0  # behind compose_always
    assert [(r["measured"], r["short_by"]) for r in rows[3:]] == [("10 episodes", 190), ("1 tasks", 1),
                                                                ("1 tasks", 5)]  # fmt: skip
    page = report_markdown(build_report(recs))
    assert "| OOD: `compose_adaptive` not behind `compose_always` | -5.0 points, p = 1 | no | 5 |" in page
    pilot = [{**r, "seed_block": "validation"} for r in recs]  # a pilot decides a choice: no targets
    assert "targets" not in build_report(pilot) and "Targets" not in report_markdown(build_report(pilot))
    assert "targets" not in build_report([*recs, _record(task="c", seed_block="validation")])


def test_meta_worlds_targets_judge_the_share_of_compose_always_gain_that_compose_adaptive_keeps():
    t, f = True, False

    def rows(adaptive: int, always: int = 8) -> list[dict]:
        recs = _records({("a_ood", "vanilla"): [t] * 2 + [f] * 8,
                         ("a_ood", "compose_always"): [t] * always + [f] * (10 - always),
                         ("a_ood", "compose_adaptive"): [t] * adaptive + [f] * (10 - adaptive),
                         ("b", "vanilla"): [t] * 10, ("b", "compose_adaptive"): [t] * 10})  # fmt: skip
        return build_report([{**r, "suite": "metaworld"} for r in recs])["targets"]

    # compose_always +60 points over vanilla; compose_adaptive +40 keeps 67 %, short of 80 % (48 points) by 8
    short = rows(adaptive=6)
    assert short[0]["measured"] == "+40.0 points against `compose_always`'s +60.0: keeps 67 %"
    assert (short[0]["met"], short[0]["short_by"]) == (False, 8.0)
    assert rows(adaptive=7)[0]["measured"].endswith("keeps 83 %") and rows(adaptive=7)[0]["met"]
    nothing = rows(adaptive=3, always=2)[0]  # compose_always gains nothing: nothing is kept, whatever adaptive does
    assert nothing["measured"].endswith("no gain to keep") and not nothing["met"]
    # its in-domain row is the PiperX sim's; no row compares with repeated / rephrase; 50 episodes per cell, 2 + 2 tasks
    assert short[1]["target"].startswith("in-domain: `compose_adaptive` within 1 point of `vanilla`")
    size = [(r["target"], r["short_by"]) for r in short[2:]]
    assert size == [(">= 50 episodes per (task, mode)", 40), (">= 2 in_domain tasks", 1), (">= 2 ood tasks", 1)]


def test_another_reference_mode_is_compared_with_every_other_and_flags_stay_compose_adaptives():
    t, f = True, False
    recs = _records({("a_ood", "vanilla"): [f, f, t, f], ("a_ood", "compose_always"): [t, t, t, f],
                     ("a_ood", "compose_adaptive"): [t, f, f, f]}, flagged=[0, None, 1, None])  # fmt: skip
    rep = build_report(recs, reference="compose_always")
    assert set(rep["paired"]["ood"]) == {"vanilla", "compose_adaptive"} and rep["reference"] == "compose_always"
    assert "targets" not in rep  # the targets judge compose_adaptive as the reference only
    p = rep["paired"]["ood"]["vanilla"]
    assert (p["pairs"], p["only_reference"], p["only_other"]) == (4, 2, 0)
    assert rep["flagged"]["ood"] == {"episodes": 4, "at_first_step": 1, "ever": 2, "failures": 3,
                                     "failures_flagged": 1, "failures_median_first_step": 1,
                                     "successes_flagged": 1}  # fmt: skip
    assert "| split | other mode | pairs | only `compose_always` | only other |" in report_markdown(rep)
    with pytest.raises(ValueError, match=r"reference mode 'rephrase' has no episodes here; the episodes hold"):
        build_report(recs, reference="rephrase")


def test_each_mode_is_compared_with_the_same_mode_of_a_baseline_run_from_the_same_initial_states(tmp_path):
    t, f = True, False

    def run(outcomes: dict[str, list[bool]], extra: int = 0) -> list[dict]:
        recs = [_record(task="a_ood", split="ood", mode=m, episode_index=i, env_seed=10 + i, success=o)
                for m, os_ in outcomes.items() for i, o in enumerate(os_)]  # fmt: skip
        return recs + [_record(task="a_ood", split="ood", mode="compose_always", episode_index=99, env_seed=99 + k,
                               success=True) for k in range(extra)]  # fmt: skip

    this = run({"vanilla": [t, f, f, t, f], "compose_always": [t, t, f, f, t], "rephrase": [t, t, t, t, t]})
    base = run({"vanilla": [t, f, f, t, f], "compose_always": [f, t, f, t, f]}, extra=1)  # one unpaired episode
    rep = build_report(this, reference="compose_always", baseline=base)
    assert set(rep["baseline"]["ood"]) == {"vanilla", "compose_always"}  # rephrase: not in the baseline
    c = rep["baseline"]["ood"]["compose_always"]
    assert (c["pairs"], c["only_reference"], c["only_other"], c["difference"]) == (5, 2, 1, 20.0)
    assert c["p"] == pytest.approx(1.0)
    v = rep["baseline"]["ood"]["vanilla"]
    assert (v["pairs"], v["only_reference"], v["only_other"]) == (5, 0, 0)  # the same base: the same episodes
    (tmp_path / "this").mkdir()
    write_episodes(this, tmp_path / "this" / "episodes.jsonl")
    write_episodes(base, tmp_path / "base.jsonl")
    page = write_report(tmp_path / "this" / "episodes.jsonl", reference="compose_always",
                        baseline=tmp_path / "base.jsonl").read_text()  # fmt: skip
    assert f"Against the baseline run (`{tmp_path / 'base.jsonl'}`)" in page
    assert "| ood | `compose_always` | 5 | 2 | 1 | +20.0 | 1.000 |" in page
    assert "baseline" not in build_report(this, reference="compose_always")


def test_write_report_is_deterministic_and_rl2_report_refuses_a_missing_file(tmp_path):
    recs = _records({("a", "vanilla"): [True, False], ("a", "compose_adaptive"): [True, True]}, flagged=[0, None])
    write_episodes(recs, tmp_path / "episodes.jsonl")
    (tmp_path / "run.json").write_text(json.dumps({"command": "rl2-pipeline --scale=small", "verifier": "critic"}))
    write_report(tmp_path / "episodes.jsonl")
    first = {n: (tmp_path / n).read_bytes() for n in ("results.md", "results.json", "results.png")}
    write_report(tmp_path / "episodes.jsonl")
    assert first == {n: (tmp_path / n).read_bytes() for n in first}
    assert b"Command: `rl2-pipeline --scale=small`" in first["results.md"] and b"critic verifier" in first["results.md"]
    r = subprocess.run([str(BIN / "rl2-report"), f"--episodes={tmp_path / 'none.jsonl'}"], capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 1 and "rl2-report: " in r.stderr and "no such episodes file" in r.stderr


def test_the_report_says_whether_alpha_was_swept_and_where_the_novelty_test_ran(tmp_path):
    from lerobot_rl2.evidence.report import _choices_lines

    unswept = {"novelty_alpha": 0.1, "alpha": {"alpha": 0.3, "unswept": "the scale small sets no alpha_sweep_episodes"}}
    swept = {"novelty_alpha": 0.1, "alpha": {"alpha": 0.2, "chosen": {"a": 0.2}, "seed": 5, "ranked": {"a": [0.2]},
                                             "success": {"a": {"alpha0.2": 50.0, "vanilla": 40.0,
                                                               "compose_always": 45.0}}}}  # fmt: skip
    text = "\n".join(_choices_lines(unswept))
    assert "a flag from either steers." in text and "alpha stage's runs" not in text
    assert "Detector α: the detector's pick by balanced accuracy, 0.3, not swept (the scale small sets no " in text
    text = "\n".join(_choices_lines(swept))
    assert "a flag from either steers, in the alpha stage's runs too." in text and "not swept" not in text
    assert "- a: α = 0.2 (0.2: 50.0; `vanilla` 40.0, `compose_always` 45.0)." in text


# ------------------------------------------------------------------------------------------------ committed results
# a published run: a folder with its records and its run.json (pilots and screens have no run.json)
PUBLISHED = sorted(p.parent for p in RESULTS.rglob("run.json") if (p.parent / "episodes.jsonl").is_file())


def test_results_are_published():
    assert {"piperx-small", "metaworld-small"} <= {p.name for p in PUBLISHED}


@pytest.mark.parametrize("run", PUBLISHED, ids=[str(p.relative_to(RESULTS)) for p in PUBLISHED])
def test_rl2_report_reproduces_the_committed_results(run, tmp_path):
    import shutil

    for name in ("episodes.jsonl", "run.json"):
        if (run / name).is_file():
            shutil.copy(run / name, tmp_path / name)
    r = subprocess.run([str(BIN / "rl2-report"), f"--episodes={tmp_path / 'episodes.jsonl'}"], capture_output=True,
                       text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "results.md").read_text() == (run / "results.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads((run / "results.json").read_text())
    assert all(set(rec) == set(FIELDS) and rec["seed_block"] == "test" for rec in load_episodes(run / "episodes.jsonl"))


# (run, its baseline run, the folder of the page comparing them): rl2-report --baseline, from the repo root
AGAINST = [
    ("piperx-small-novelty", "piperx-small-novelty/safe_alone", "piperx-small-novelty/against_safe_alone"),
    ("piperx-small-kept/novelty", "piperx-small-kept", "piperx-small-kept/novelty/against_safe_alone"),
    ("piperx-small_strong", "piperx-small-novelty", "piperx-small_strong/against_small"),
    ("piperx-small_strong-kept", "piperx-small-kept", "piperx-small_strong-kept/against_small"),
]
README_RUN = "piperx-small_strong-kept"  # the run whose results.md is the README's results table


@pytest.mark.parametrize(("run", "baseline", "page"), AGAINST, ids=[a[2] for a in AGAINST])
def test_a_committed_run_against_its_baseline_is_reproduced(run, baseline, page, tmp_path):
    cmd = [str(BIN / "rl2-report"), f"--episodes=docs/results/{run}/episodes.jsonl",
           f"--baseline=docs/results/{baseline}/episodes.jsonl", f"--output_dir={tmp_path}"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("results.md", "results.json"):
        assert (tmp_path / name).read_text() == (RESULTS / page / name).read_text(), name


def test_the_readme_table_is_the_committed_report():
    readme = (REPO / "README.md").read_text()
    begin, end = f"<!-- results: docs/results/{README_RUN}/results.md -->\n", "<!-- /results -->"
    assert begin in readme and end in readme
    block = readme.split(begin, 1)[1].split(end, 1)[0]
    page = (RESULTS / README_RUN / "results.md").read_text()
    assert block == page.split("\n", 2)[2]  # the page less its title line and the blank line after it


def test_compare_fallbacks_applies_its_written_rule(tmp_path):
    def run(name: str, chosen: dict, success: dict) -> Path:
        (tmp_path / name).mkdir()
        (tmp_path / name / "alpha.done.json").write_text(json.dumps({"chosen": chosen, "success": success}))
        return tmp_path / name

    a = run("a", {"t": 0.1, "combined": 0.2}, {"t": {"alpha0.1": 60.0}, "combined": {"alpha0.2": 10.0}})
    b = run("b", {"t": 0.3, "combined": 0.2}, {"t": {"alpha0.3": 50.0}, "combined": {"alpha0.2": 20.0}})
    script = REPO / "scripts" / "compare_fallbacks.py"

    def compare(vanilla: Path, rephrase: Path) -> str:
        r = subprocess.run([sys.executable, str(script), "--runs", f"vanilla={vanilla}", f"rephrase={rephrase}",
                            "--output", str(tmp_path / "choice.md")], capture_output=True, text=True,
                           timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        return (tmp_path / "choice.md").read_text()

    tie = compare(a, b)  # 35.0 each: a tie goes to vanilla
    assert "| `vanilla` | 35.0 | 60.0 | 10.0 |" in tie and "Chosen: `vanilla`" in tie
    c = run("c", {"t": 0.1, "combined": 0.2}, {"t": {"alpha0.1": 60.0}, "combined": {"alpha0.2": 12.0}})
    assert "Chosen: `rephrase`" in compare(a, c)
