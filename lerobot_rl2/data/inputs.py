"""Checks of a command's inputs at the edge, before any work: dataset roots and output folders."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def open_dataset(repo_id: str, root: str | Path | None, root_flag: str) -> Any:
    """``LeRobotDataset(repo_id, root=root)``, with a local ``root`` checked first: one that does not exist, is not a
    dataset or was left half written is reported as such (LeRobot would go to the Hub and report being offline)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.data.recording import check_resumable

    if root is not None:
        path = Path(root).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"{root_flag}={root} does not exist: give the folder of a local LeRobotDataset "
                                    "(the one that holds meta/info.json)")  # fmt: skip
        if not (path / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"{root_flag}={root} is not a LeRobotDataset: it has no meta/info.json")
        check_resumable(path)
    return LeRobotDataset(repo_id, root=root)


def check_writable(path: str | Path, flag: str) -> None:
    """Fail before any work when ``path`` (an output folder, existing or not) cannot be written: its nearest
    existing ancestor must be a folder this process may write into."""
    import os

    p = Path(path).expanduser().absolute()
    ancestor = p
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{flag}={path} cannot be created: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{flag}={path} is not writable (no write permission on {ancestor}): choose another")


def dataset_fingerprint(root: Path) -> str:
    """A short fingerprint of a LeRobotDataset on disk: its info.json and the names and sizes of its data and
    episode-index files."""
    import hashlib

    h = hashlib.sha256((root / "meta" / "info.json").read_bytes())
    for f in sorted([*(root / "data").rglob("*.parquet"), *(root / "meta" / "episodes").rglob("*.parquet")]):
        h.update(f"{f.relative_to(root).as_posix()}:{f.stat().st_size}".encode())
    return h.hexdigest()[:16]
