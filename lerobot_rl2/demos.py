"""Recording scripted-expert demos into a LeRobotDataset, shared by the PiperX and Meta-World experts
(``rl2-make-demos``): open or resume the dataset, then keep each task's successful episodes until it has enough.

Episode k of a task is stored under phrasing k mod (1 + n) of its instruction (the instruction itself first), and
a resumed dataset counts a task's episodes over all of its phrasings.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

# one attempt of an episode: (episodes kept so far, attempt since the last kept one) → its frames, or None (failed)
Attempt = Callable[[int, int], "list[dict] | None"]


def open_demo_dataset(root: Path, repo_id: str, **create_kwargs: Any) -> tuple[Any, dict[str, int]]:
    """The dataset at ``root`` resumed, or a new one (``LeRobotDataset.create(**create_kwargs)``), and how many
    episodes it already holds per task string."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not (root / "meta" / "info.json").is_file():
        return LeRobotDataset.create(repo_id=repo_id, root=root, **create_kwargs), {}
    ds = LeRobotDataset.resume(repo_id, root=root)
    done: dict[str, int] = {}
    for t in ds.meta.episodes["tasks"]:
        done[t[0]] = done.get(t[0], 0) + 1
    return ds, done


def record_task(ds: Any, done: dict[str, int], name: str, options: list[str], episodes: int, attempt: Attempt,
                give_up: str, max_attempts_factor: int = 3) -> None:  # fmt: skip
    """Append successful episodes of one task until it has ``episodes`` over its phrasings ``options``; raises
    ``RuntimeError(give_up)`` after ``max_attempts_factor * episodes`` failed attempts in a row."""
    max_attempts = max_attempts_factor * episodes
    have = sum(done.get(t, 0) for t in set(options))
    bar = tqdm(total=episodes, initial=have, desc=name)
    tries = 0
    while have < episodes:
        if tries >= max_attempts:
            raise RuntimeError(f"{give_up} ({tries} failed attempts in a row on {name!r})")
        frames = attempt(have, tries)
        tries += 1
        if frames is None:
            continue
        for f in frames:
            ds.add_frame({**f, "task": options[have % len(options)]})
        ds.save_episode()
        have, tries = have + 1, 0
        bar.update(1)
    bar.close()
