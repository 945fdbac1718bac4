"""Recording scripted-expert demos into a LeRobotDataset, shared by the PiperX and Meta-World experts
(``rl2-make-demos``): open or resume the dataset, then keep each task's successful episodes until it has enough.

Episode k of a task is stored under phrasing k mod (1 + n) of its instruction (the instruction itself first), and
a resumed dataset counts a task's episodes over all of its phrasings. Each episode is one unit of
:class:`~lerobot_rl2.data.recording.CrashSafeRecorder`: an interrupted recording re-run with the same arguments ends
with the episodes of an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lerobot_rl2.data.recording import CrashSafeRecorder, fault_point

# one attempt of an episode: (episodes kept so far, attempt since the last kept one) → its frames, or None (failed)
Attempt = Callable[[int, int], "list[dict] | None"]


def open_demo_dataset(root: Path, repo_id: str, **create_kwargs: Any) -> tuple[CrashSafeRecorder, dict[str, int]]:
    """The recorder of the dataset at ``root`` (rolled back if interrupted; created with
    ``LeRobotDataset.create(**create_kwargs)`` at its first episode), and how many episodes it already holds per
    task string."""
    rec = CrashSafeRecorder(root, repo_id, **create_kwargs)
    done: dict[str, int] = {}
    ds = rec.dataset()
    if ds is not None:
        for t in ds.meta.episodes["tasks"]:
            done[t[0]] = done.get(t[0], 0) + 1
    return rec, done


def record_task(rec: CrashSafeRecorder, done: dict[str, int], name: str, options: list[str], episodes: int,
                attempt: Attempt, give_up: str, max_attempts_factor: int = 3) -> None:  # fmt: skip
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
        with rec.unit() as ds:
            for f in frames:
                ds.add_frame({**f, "task": options[have % len(options)]})
                fault_point("frame")
            ds.save_episode()
        have, tries = have + 1, 0
        bar.update(1)
    bar.close()
