"""Where the detector's data comes from: policy rollouts in a LeRobot env, recorded with per-step latents.

:func:`collect_rollouts` runs an :class:`~lerobot_rl2.modeling_rl2.RL2Policy` (any mode; ``vanilla`` is the
base VLA alone) in vectorised LeRobot envs and writes a LeRobotDataset, one frame per env step:

=================================  ======================================================================
column                             content
=================================  ======================================================================
``observation.state``, ``action``  as the env gives / receives them
``observation.rl2.latent``         the steering head's latent of the current prompt at the last replanning
``observation.rl2.per_step``       the same probe's latent reduced over tokens only, (denoising steps, F)
                                   flattened: any step aggregation can be recomputed from it
``rl2.replan``                     1 on frames where the policy replanned (one inference step)
``rl2.inference_step``             index of the last replanning step in the episode
``next.reward`` / ``next.done``    from the env; ``next.success`` = ``info["is_success"]``
``rl2.episode_success``            the episode's label (success at any step), on every frame
``rl2.seed``, ``rl2.episode``      the collection seed and episode number within it
``rl2.env_task_index``             index into ``env_tasks`` of ``meta/rl2_rollouts.json``
``observation.images.*``           with ``keep_images``: each camera's frame as the policy saw it (before its
                                   preprocessor), so that ``rl2-extract-latents`` can compute the steering head's
                                   latents at every frame, as it does for demos (the steering head then learns from
                                   the base's own successes and failures: ``rl2-merge-latents``)
=================================  ======================================================================

Each group of ``batch_size`` episodes (one vectorised env) is one unit of
:class:`~lerobot_rl2.data.recording.CrashSafeRecorder`: after any interruption (Ctrl-C, SIGTERM, SIGKILL) re-running
with the same arguments rolls back the unfinished group and resumes after the last complete one (the episode list
is read back from the data, so the record cannot drift from it), ending with the episodes of an uninterrupted run.
:func:`load_rollouts` reads the inference-step sequences back for :mod:`lerobot_rl2.heads.detector_training`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.utils.constants import OBS_IMAGE
from tqdm import tqdm

from lerobot_rl2.data.extraction import LATENT, RL2_PREFIX
from lerobot_rl2.data.recording import CrashSafeRecorder, fault_point

logger = logging.getLogger(__name__)

META = "rl2_rollouts.json"
PER_STEP = f"{RL2_PREFIX}per_step"
REPLAN, INFERENCE_STEP = "rl2.replan", "rl2.inference_step"
EPISODE_SUCCESS, SEED, EPISODE, ENV_TASK = "rl2.episode_success", "rl2.seed", "rl2.episode", "rl2.env_task_index"

log = logging.getLogger(__name__)


class RolloutError(RuntimeError):
    """Rollouts cannot be collected or used as asked (the message says what to change)."""


@dataclass
class Rollout:
    """One episode at inference-step resolution."""

    episode_index: int
    env_task: str
    task: str  # the instruction
    seed: int
    episode: int
    success: bool
    length: int  # env steps
    latents: np.ndarray  # (T_inf, D) the steering head's latent
    per_step: np.ndarray  # (T_inf, steps, F) token-aggregated, for re-aggregating over denoising steps


def _features(state_dim: int, action_dim: int, latent_dim: int, per_step_dim: int,
              cameras: dict[str, tuple[int, ...]] | None = None) -> dict:  # fmt: skip
    """The dataset's features; ``cameras``: ``{key: (height, width, channels)}`` of the frames kept."""

    def f(dtype: str, n: int) -> dict:
        return {"dtype": dtype, "shape": (n,), "names": None}

    images = {k: {"dtype": "image", "shape": tuple(hwc), "names": ["height", "width", "channels"]}
              for k, hwc in (cameras or {}).items()}  # fmt: skip
    return {**images,
        "observation.state": f("float32", state_dim), "action": f("float32", action_dim),
        LATENT: f("float32", latent_dim), PER_STEP: f("float32", per_step_dim),
        REPLAN: f("int64", 1), INFERENCE_STEP: f("int64", 1), "next.reward": f("float32", 1),
        "next.done": f("bool", 1), "next.success": f("bool", 1), EPISODE_SUCCESS: f("bool", 1),
        SEED: f("int64", 1), EPISODE: f("int64", 1), ENV_TASK: f("int64", 1),
    }  # fmt: skip


def _as_in(features: dict, like: dict) -> dict:
    """``features`` with the names of ``like``'s (another dataset's features, e.g. the demos') state, action and
    cameras, so that LeRobot can merge the two datasets; RolloutError when their cameras or shapes differ."""
    ours = {k for k in features if k.startswith(OBS_IMAGE)}
    theirs = {k for k, ft in like.items() if ft.get("dtype") in ("image", "video")}
    if ours != theirs:
        raise RolloutError(f"the env gives the cameras {sorted(ours)}, the dataset to match has {sorted(theirs)}: "
                           "collect with --keep_images=true, from an env with that dataset's cameras")  # fmt: skip
    out = dict(features)
    for k in ("observation.state", "action", *sorted(ours)):
        want = tuple(like[k]["shape"]) if k in like else None
        if tuple(features[k]["shape"]) != want:
            raise RolloutError(f"{k}: the env gives shape {tuple(features[k]['shape'])}, the dataset to match has "
                               f"{want}; match a dataset recorded in this env")  # fmt: skip
        out[k] = {**features[k], "names": like[k]["names"]}
    return out


def _read_frames(root: Path, columns: list[str]) -> Any:
    import pandas as pd

    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        return pd.DataFrame(columns=columns)
    return pd.concat([pd.read_parquet(f, columns=columns) for f in files], ignore_index=True)


def _scalar(col: Any) -> np.ndarray:
    return np.asarray([np.asarray(v).reshape(-1)[0] for v in col])


def episodes_done(root: Path) -> set[tuple[int, int, int]]:
    """(env task index, seed, episode) of every complete episode already in the dataset."""
    df = _read_frames(root, [ENV_TASK, SEED, EPISODE])
    return {tuple(int(x) for x in row) for row in zip(_scalar(df[ENV_TASK]), _scalar(df[SEED]), _scalar(df[EPISODE]),
                                                      strict=True)}  # fmt: skip


def env_seed(seed: int, episode: int) -> int:
    """The env's reset seed for episode ``episode`` of collection seed ``seed`` (disjoint per seed)."""
    return seed * 1_000_000 + episode


def _check_success_key(info: dict, env_name: str) -> None:
    if "is_success" not in info and "final_info" not in info:
        raise RolloutError(
            f"The env {env_name!r} does not report info['is_success'], so rollouts cannot be labelled (LeRobot's eval "
            "would silently count them as failures). Add is_success to the env's step() info."
        )


def _static_meta(policy: Any, env_cfg: Any, env_tasks: list[str], reworded: dict[str, tuple[str, str]],
                 keep_images: bool = False) -> dict:  # fmt: skip
    """The settings a collection is written with (``meta/rl2_rollouts.json``), its provenance among them (the base's
    weights fingerprint, :func:`~lerobot_rl2.heads.calibration.heads_fingerprint`); ``per_step_shape`` still unset."""
    from lerobot_rl2.heads.calibration import heads_fingerprint

    config = policy.config
    return {
        "env_type": env_cfg.type, "env_tasks": list(env_tasks), "mode": config.mode,
        "base_policy_path": str(config.base_policy_path), "latent": dataclasses.asdict(config.latent),
        "n_action_steps": config.n_action_steps, "per_step_shape": None,
        "base_weights": policy.rl2_state.provenance.get("base_weights"), "heads": heads_fingerprint(policy),
        **({"reworded": {k: list(v) for k, v in reworded.items() if k in env_tasks}} if reworded else {}),
        **({"images": True} if keep_images else {}),
    }  # fmt: skip


def _check_root(root: Path, rec: Any, meta_file: Path, static: dict) -> None:
    """Raise unless ``root`` is empty or holds rollouts collected with ``static``'s settings; on a resume, copy the
    stored ``per_step_shape`` into ``static``."""
    if meta_file.is_file():
        old = json.loads(meta_file.read_text())
        diff = {k: (old.get(k), v) for k, v in static.items() if k != "per_step_shape" and old.get(k) != v}
        if diff:
            raise RolloutError(
                f"{root} holds rollouts collected with other settings ({diff}: stored vs now; base_weights / heads "
                "are fingerprints of the base's and the heads' weights). Use another --root, or the same policy, "
                "mode and tasks to resume."
            )
        static["per_step_shape"] = old["per_step_shape"]
    elif rec.exists or (root.exists() and any(root.iterdir())):
        raise RolloutError(f"{root} exists and is not an rl2 rollout dataset; choose an empty --root.")


def _roll_group(
    policy: Any, cfg: Any, instruction: str | None, ti: int, group: list[tuple[int, int, int]], procs: tuple
) -> list[dict]:
    """Run the episodes ``group`` of env task ``ti`` in one vectorised env made from ``cfg`` (told ``instruction``
    when not None), seeded as the module doc says; the episodes as :func:`_run_group` returns them."""
    from lerobot.envs.factory import make_env

    vec = _one_vec_env(make_env(cfg, n_envs=len(group)))
    if instruction is not None:
        _set_instruction(vec, instruction)
    torch.manual_seed(env_seed(group[0][1], group[0][2]) + 7919 * ti)
    episodes = _run_group(policy, vec, [env_seed(s, e) for _, s, e in group], procs, cfg.type)
    vec.close()
    return episodes


def _record_group(rec: Any, meta_file: Path, static: dict, ti: int, group: list[tuple[int, int, int]],
                  episodes: list[dict], like: dict | None = None) -> None:  # fmt: skip
    """Write ``episodes`` (those of ``group``, env task ``ti``) as one unit of ``rec``; the metadata with the first
    (``like``: features whose names the state, action and cameras take, see :func:`_as_in`)."""
    first = episodes[0]
    frame = first["frames"][0]
    feats = {k: len(frame[k]) for k in ("observation.state", "action", LATENT, PER_STEP)}
    cameras = {k: v.shape for k, v in frame.items() if k.startswith(OBS_IMAGE)}
    features = _features(*feats.values(), cameras=cameras)
    features = features if like is None else _as_in(features, like)
    with rec.unit(features=features) as ds:  # one group: one unit of the recording
        if not meta_file.is_file():
            static["per_step_shape"] = list(first["per_step_shape"])
            meta_file.write_text(json.dumps(static, indent=2))
        for (_, s, e), ep in zip(group, episodes, strict=True):
            for fr in ep["frames"]:
                ds.add_frame({**fr, EPISODE_SUCCESS: np.array([ep["success"]]), SEED: np.array([s]),
                              EPISODE: np.array([e]), ENV_TASK: np.array([ti])})  # fmt: skip
                fault_point("frame")
            ds.save_episode()


def collect_rollouts(
    policy: Any, env_cfg: Any, env_tasks: list[str], root: Path, episodes_per_seed: int, seeds: list[int],
    batch_size: int = 10, repo_id: str = "local/rl2_rollouts", preprocessor: Any = None, postprocessor: Any = None,
    reworded: dict[str, tuple[str, str]] | None = None, keep_images: bool = False, like: str | Path | None = None,
) -> Any:  # fmt: skip
    """Run ``policy`` on every (task, seed, episode) not yet in ``root`` and record it (see the module doc).
    ``reworded``: ``{name: (env task, instruction)}``: an ``env_tasks`` entry named there runs that env task with
    that instruction in place of the env's own (for envs, like LeRobot's Meta-World, that fix their instruction).
    ``keep_images``: also record the cameras; ``like``: the root of a LeRobotDataset (the demos) whose robot type and
    state, action and camera names the rollouts take, so that LeRobot can merge the two (``rl2-merge-latents``)."""
    reworded = reworded or {}
    if keep_images and getattr(env_cfg, "type", None) == "metaworld":
        from lerobot_rl2.sim.metaworld import check_every_frame_rendered

        check_every_frame_rendered()
    from lerobot.envs.factory import make_env_pre_post_processors

    from lerobot_rl2.processor_rl2 import make_rl2_pre_post_processors

    root = Path(root)
    if preprocessor is None:
        preprocessor, postprocessor = make_rl2_pre_post_processors(policy.config)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    meta_file = root / "meta" / META
    static = _static_meta(policy, env_cfg, env_tasks, reworded, keep_images)
    like_meta = None
    if like is not None:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        like_meta = LeRobotDatasetMetadata("local/like", root=Path(like))
    robot_type = like_meta.robot_type if like_meta else None
    rec = CrashSafeRecorder(root, repo_id, fps=getattr(env_cfg, "fps", 10), use_videos=False, robot_type=robot_type)
    _check_root(root, rec, meta_file, static)
    done = episodes_done(root) if rec.exists else set()
    plan = [(ti, s, e) for ti in range(len(env_tasks)) for s in seeds for e in range(episodes_per_seed)]
    todo = [k for k in plan if k not in done]
    if not plan:
        raise RolloutError("nothing to collect: no task, seed or episode was given")
    if not todo:  # complete already: the re-run of a finished collection
        logger.info("%s already holds all %d episodes", root, len(plan))
        return rec.read()
    bar = tqdm(total=len(plan), initial=len(plan) - len(todo), desc="rollouts", unit="ep")
    procs = (preprocessor, postprocessor, env_pre, env_post, keep_images)
    policy.record_latents = True
    try:
        for ti in range(len(env_tasks)):
            mine = [k for k in todo if k[0] == ti]
            env_task, instruction = reworded.get(env_tasks[ti], (env_tasks[ti], None))
            cfg = dataclasses.replace(env_cfg, task=env_task) if hasattr(env_cfg, "task") else env_cfg
            for start in range(0, len(mine), batch_size):
                group = mine[start : start + batch_size]
                episodes = _roll_group(policy, cfg, instruction, ti, group, procs)
                _record_group(rec, meta_file, static, ti, group, episodes, like_meta and like_meta.features)
                bar.update(len(group))
    finally:
        policy.record_latents = False
        bar.close()
    return rec.read()


def _set_instruction(vec: Any, instruction: str) -> None:
    """Tell every sub-env of ``vec`` ``instruction`` instead of its own (what ``task_description`` answers)."""
    vec.set_attr("task_description", [instruction] * vec.num_envs)
    told = list(vec.call("task_description"))
    if told != [instruction] * vec.num_envs:
        raise RolloutError(f"this env does not take another instruction (it still says {told[0]!r}); use its own "
                           "task file if it has one (PiperX: --env.task_file)")  # fmt: skip


def _one_vec_env(envs: dict) -> Any:
    """make_env returns {suite: {task_id: VectorEnv}}; rollouts run one task at a time."""
    vecs = [v for suite in envs.values() for v in suite.values()]
    if len(vecs) != 1:
        raise RolloutError(
            f"expected one vector env per task, the env config made {len(vecs)}; pass one --tasks entry each"
        )
    return vecs[0]


@torch.no_grad()
def _run_group(policy: Any, vec: Any, reset_seeds: list[int], procs: tuple, env_name: str) -> list[dict]:
    """One batch of episodes (one per sub-env) until each is done; frames kept per episode. ``procs``: the policy's
    and the env's pre/post-processors, applied as lerobot-eval does, and whether to keep the camera frames."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.constants import ACTION, OBS_STATE

    pre, post, env_pre, env_post, keep_images = procs
    n = len(reset_seeds)
    obs, _ = vec.reset(seed=reset_seeds)
    policy.reset()
    max_steps = int(vec.call("_max_episode_steps")[0])
    done = np.zeros(n, dtype=bool)
    success = np.zeros(n, dtype=bool)
    frames: list[list[dict]] = [[] for _ in range(n)]
    latent = per_step = None
    for _ in range(max_steps):
        batch = preprocess_observation(obs)
        batch["task"] = list(vec.call("task_description"))
        state = batch[OBS_STATE].float().numpy()
        images = _camera_frames(batch) if keep_images else {}
        batch = pre(env_pre(batch))
        before = policy.inference_step
        with torch.inference_mode():
            action = policy.select_action(batch)
        replanned = policy.inference_step != before
        if replanned:
            lat = policy.last_latents
            latent = lat["latent"].float().cpu().numpy()
            ps = lat["per_step"].float().cpu()  # (steps, B, F)
            per_step_shape = (ps.shape[0], ps.shape[2])
            per_step = ps.transpose(0, 1).reshape(n, -1).numpy()
        action = env_post({ACTION: post(action)})[ACTION]
        act = action.to("cpu").numpy()
        obs, reward, terminated, truncated, info = vec.step(act)
        _check_success_key(info, env_name)
        step_success = _step_success(info, n)
        for i in np.flatnonzero(~done):
            frames[i].append({
                "observation.state": state[i], "action": act[i].astype(np.float32), LATENT: latent[i],
                PER_STEP: per_step[i], REPLAN: np.array([int(replanned)]),
                INFERENCE_STEP: np.array([policy.inference_step - 1]),
                "next.reward": np.array([reward[i]], dtype=np.float32),
                "next.done": np.array([bool(terminated[i] or truncated[i])]),
                "next.success": np.array([bool(step_success[i])]), "task": batch["task"][i],
                **{k: v[i] for k, v in images.items()},
            })  # fmt: skip
            success[i] |= step_success[i]
        done |= np.asarray(terminated) | np.asarray(truncated)
        if done.all():
            break
    return [{"frames": frames[i], "success": bool(success[i]), "per_step_shape": per_step_shape} for i in range(n)]


def _step_success(info: dict, n: int) -> np.ndarray:
    """Per sub-env, whether this step succeeded. A sub-env that just ended (LeRobot's vector envs reset it in the
    same step) reports its last step in ``info["final_info"]``, and ``info["is_success"]`` is then its new episode's."""
    success = np.asarray(info.get("is_success", np.zeros(n)), dtype=bool).reshape(n)
    final = info.get("final_info")
    if isinstance(final, dict) and "is_success" in final:
        success = success | np.asarray(final["is_success"], dtype=bool).reshape(n)
    return success


def _camera_frames(batch: dict[str, Any]) -> dict[str, np.ndarray]:
    """Each camera of a :func:`~lerobot.envs.utils.preprocess_observation` batch as the env gave it: (B, H, W, C)
    uint8 (that function divides the env's uint8 frames by 255, so this is exact)."""
    out = {}
    for k, v in batch.items():
        if k.startswith(OBS_IMAGE) and not k.endswith("_is_pad"):
            out[k] = (v.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
    return out


def load_rollouts(root: str | Path) -> tuple[list[Rollout], dict]:
    """Inference-step sequences of every episode in an ``rl2-collect-rollouts`` dataset, and its metadata."""
    root = Path(root)
    meta_file = root / "meta" / META
    if not meta_file.is_file():
        raise RolloutError(
            f"{root} is not an rl2 rollout dataset (no meta/{META}); write one with rl2-collect-rollouts."
        )
    meta = json.loads(meta_file.read_text())
    cols = ["episode_index", "task_index", LATENT, PER_STEP, REPLAN, EPISODE_SUCCESS, SEED, EPISODE, ENV_TASK]
    df = _read_frames(root, cols)
    import pandas as pd

    task_names = pd.read_parquet(root / "meta" / "tasks.parquet")
    index_to_task = {int(i): str(t) for t, i in zip(task_names.index, task_names["task_index"], strict=True)}
    steps, feat = meta["per_step_shape"]
    out = []
    for ep, g in df.groupby("episode_index", sort=True):
        rows = g[_scalar(g[REPLAN]) == 1]
        out.append(Rollout(
            episode_index=int(ep), env_task=meta["env_tasks"][int(_scalar(g[ENV_TASK])[0])],
            task=index_to_task[int(_scalar(g["task_index"])[0])], seed=int(_scalar(g[SEED])[0]),
            episode=int(_scalar(g[EPISODE])[0]), success=bool(_scalar(g[EPISODE_SUCCESS])[0]), length=len(g),
            latents=np.stack(rows[LATENT].to_numpy()).astype(np.float32),
            per_step=np.stack(rows[PER_STEP].to_numpy()).astype(np.float32).reshape(len(rows), steps, feat),
        ))  # fmt: skip
    return out, meta
