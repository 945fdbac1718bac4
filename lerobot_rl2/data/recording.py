"""Crash-safe recording into a LeRobotDataset (``rl2-make-demos``, ``rl2-collect-rollouts``).

LeRobot's writer keeps its parquet files open between episodes and buffers the episode index, so a process killed
while recording leaves files without a footer and no ``meta/episodes/``: nothing of it can be read or resumed.
Here the recording advances in *units* (an episode, or a batch of episodes), and each unit ends with the dataset
finalized. Before a unit starts, a journal beside the dataset (``<parent>/.<name>.rl2-journal``) records what the
dataset was: the list of its files and a copy of ``meta/`` (less ``meta/episodes/``). Opening a dataset whose
journal is still there rolls it back to that state. After a finalize LeRobot starts new data, video and
episode-index files, so a unit only adds files and rewrites ``meta/``'s small ones, and a rollback removes the
unit's files and restores ``meta/``. An interrupted run re-run with the same arguments records the lost unit again
and ends with the same files as an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

FAULT_ENV = "LEROBOT_RL2_FAULT"  # testing aid: "<point>:<n>[:TERM]" kills this process at the n-th <point>
_fault_counts: dict[str, int] = {}


class RecordingError(RuntimeError):
    """A dataset root that cannot be resumed, with what to do about it."""


def fault_point(name: str) -> None:
    """Fault injection for the kill-and-resume tests: with ``LEROBOT_RL2_FAULT=<name>:<n>`` the process kills itself
    (SIGKILL, or SIGTERM with a ``:TERM`` suffix) the n-th time it passes ``name``. A no-op otherwise."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    point, n, *sig = spec.split(":")
    if point != name:
        return
    _fault_counts[name] = _fault_counts.get(name, 0) + 1
    if _fault_counts[name] == int(n):
        os.kill(os.getpid(), signal.SIGTERM if sig == ["TERM"] else signal.SIGKILL)


def journal_dir(root: Path) -> Path:
    return root.parent / f".{root.name}.rl2-journal"


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _write_snapshot(root: Path) -> None:
    """Record ``root``'s state in its journal, atomically (a temporary folder renamed into place)."""
    journal = journal_dir(root)
    tmp = journal.with_name(journal.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    state: dict[str, Any] = {"exists": root.is_dir(), "files": _files(root) if root.is_dir() else []}
    for rel in state["files"]:
        if rel.startswith("meta/") and not rel.startswith("meta/episodes/"):
            (tmp / "meta_copy" / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / rel, tmp / "meta_copy" / rel)
    fault_point("snapshot")
    (tmp / "state.json").write_text(json.dumps(state))
    tmp.rename(journal)


def _commit(root: Path) -> None:
    """The unit is in: drop the journal (renamed away first, so a half-deleted journal is never rolled back to)."""
    journal = journal_dir(root)
    done = journal.with_name(journal.name + ".done")
    shutil.rmtree(done, ignore_errors=True)
    journal.rename(done)
    shutil.rmtree(done, ignore_errors=True)


def recover(root: Path) -> bool:
    """Roll ``root`` back to its journal if a unit was interrupted; True if it did. Leftovers of an interrupted
    snapshot or commit are removed (the dataset was whole then)."""
    journal = journal_dir(root)
    for leftover in (journal.with_name(journal.name + ".tmp"), journal.with_name(journal.name + ".done")):
        shutil.rmtree(leftover, ignore_errors=True)
    if not journal.is_dir():
        return False
    state = json.loads((journal / "state.json").read_text())
    if not state["exists"]:
        shutil.rmtree(root, ignore_errors=True)
    elif root.is_dir():
        keep = set(state["files"])
        for rel in _files(root):
            if rel not in keep:
                (root / rel).unlink()
        for d in sorted((p for p in root.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
            if not any(d.iterdir()):
                d.rmdir()
        copies = journal / "meta_copy"
        if copies.is_dir():
            for src in copies.rglob("*"):
                if src.is_file():
                    dst = root / src.relative_to(copies)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src, dst)
    shutil.rmtree(journal)
    return True


def check_resumable(root: Path) -> None:
    """Raise :class:`RecordingError` unless ``root`` is a whole LeRobotDataset on disk (info, episode index and
    data files readable, their counts agreeing), which LeRobot can resume without the Hub."""
    import pyarrow.parquet as pq

    info_file = root / "meta" / "info.json"
    advice = f"move {root} away (or delete it) and record again, or choose another --root"
    try:
        info = json.loads(info_file.read_text())
        index = sorted((root / "meta" / "episodes").rglob("*.parquet"))
        episodes = sum(pq.read_metadata(f).num_rows for f in index)
        frames = sum(pq.read_metadata(f).num_rows for f in sorted((root / "data").rglob("*.parquet")))
    except Exception as e:  # unreadable JSON or a parquet file without its footer
        raise RecordingError(f"{root} holds a partly written LeRobotDataset ({type(e).__name__}: {e}) and no rl2 "
                             f"journal to roll it back: {advice}") from None  # fmt: skip
    if not index or episodes != info.get("total_episodes") or frames != info.get("total_frames"):
        raise RecordingError(
            f"{root} holds a partly written LeRobotDataset (info.json: {info.get('total_episodes')} episodes, "
            f"{info.get('total_frames')} frames; on disk: {episodes} indexed episodes, {frames} frames) and no rl2 "
            f"journal to roll it back: {advice}"
        )


class CrashSafeRecorder:
    """A LeRobotDataset at ``root`` recorded in units (see the module doc). ``create_kwargs`` go to
    ``LeRobotDataset.create`` the first time; an existing root is rolled back if interrupted, then resumed."""

    def __init__(self, root: str | Path, repo_id: str, **create_kwargs: Any):
        self.root, self.repo_id, self.create_kwargs = Path(root), repo_id, create_kwargs
        self.recovered = recover(self.root)
        self._ds: Any = None
        self._whole = False  # checked on the first open; every unit after that ends finalized by this recorder

    @property
    def exists(self) -> bool:
        return (self.root / "meta" / "info.json").is_file()

    def dataset(self) -> Any:
        """The dataset, resumed for writing (None while nothing has been recorded)."""
        if self._ds is None and self.exists:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            if not self._whole:
                check_resumable(self.root)
                self._whole = True
            self._ds = LeRobotDataset.resume(self.repo_id, root=self.root)
        return self._ds

    def read(self) -> Any:
        """The recorded dataset, read-only (``LeRobotDataset(repo_id, root=root)``)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if self._ds is not None:
            self._ds.finalize()
            self._ds = None
        return LeRobotDataset(self.repo_id, root=self.root)

    @contextmanager
    def unit(self, **create_kwargs: Any) -> Iterator[Any]:
        """One unit of recording: yields the dataset (created with ``create_kwargs`` on top of the constructor's if it
        does not exist yet) to add frames and save episodes to; on a normal exit the unit is finalized and kept, on an
        exception it is rolled back."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = self.dataset()
        _write_snapshot(self.root)
        try:
            if ds is None:
                ds = LeRobotDataset.create(repo_id=self.repo_id, root=self.root,
                                           **{**self.create_kwargs, **create_kwargs})  # fmt: skip
            yield ds
            fault_point("saved")
            ds.finalize()
        except BaseException:
            ds is not None and ds.finalize()  # release the files before removing them
            self._ds = None
            recover(self.root)
            raise
        self._ds = None  # finalized: the next unit resumes it
        fault_point("finalized")
        _commit(self.root)
