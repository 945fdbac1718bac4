"""A faster, same-output ``LeRobotDataset`` delta query (installed where :mod:`lerobot_rl2.patches` says).

LeRobot 0.6.1 fetches a key's neighbouring frames (``delta_timestamps``, e.g. a policy's action chunk) with
``hf_dataset[key][indices]``. Under the dataset's ``hf_transform_to_torch`` format, ``datasets`` decodes every
column of those rows to answer it, images included: a 10-step action chunk on our two-camera demos decodes 20 PNGs
it throws away, and ``lerobot-train`` spends ~85 % of a step of the pipeline's base in its dataloader. This module
answers the same query on a view of the dataset holding that one column (``select_columns``, same format), cached
per reader. The tensors are the same (``tests/unit/patches/test_dataset_query.py``); on the pipeline's demos an item
with a 10-step action chunk costs 1.2 ms instead of 8.3 ms (``scripts/bench_dataset_query.py``).

A dataset whose columns are all fixed-size numbers or 8-bit images (the latents the steering head trains on, the
demos the base trains on) and whose rows fit in :data:`PRELOAD_MAX_BYTES` decoded is read into memory once per
reader, one tensor per column (:class:`PreloadedRows`), and its items are answered from there: the same tensors as
the datasets' format gives (dtypes included), without an Arrow or PNG decode per item: a row leaves out the columns
the delta query answers, consecutive rows are read as one slice, and an unpadded item's padding masks are built
without a per-element conversion. The episodes' bounds are read once per reader too.
"""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace
from typing import Any

import torch
from torch import Tensor

logger = logging.getLogger(__name__)


def column_query(self: Any, query_indices: dict[str, list[int]]) -> dict:
    """``DatasetReader._query_hf_dataset`` (same keys, same tensors), reading each key from a one-column view."""
    result: dict = {}
    views = self.__dict__.setdefault("_rl2_column_views", {})
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        rel = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        hf = self.hf_dataset
        if isinstance(hf, PreloadedRows):  # read from memory (see preloaded_get_item)
            result[key] = hf.rows(key, rel)
            continue
        view = views.get(key)
        if view is None or view[0] is not hf:  # a reloaded dataset gets a new view
            try:
                view = views[key] = (hf, hf.select_columns([key]))
            except (AttributeError, KeyError, ValueError):  # not a plain column: LeRobot's own query answers
                result.update(self._lerobot_query_hf_dataset({key: q_idx}))
                continue
        result[key] = torch.stack(view[1][rel][key])
    return result


PRELOAD_MAX_BYTES = 4 * 2**30  # a dataset larger than this (its Arrow data) is read from disk as LeRobot does


class PreloadedRows:
    """A dataset's rows as one tensor per column, giving what the ``hf_transform_to_torch`` format gives: an int
    row is a dict of each column's tensor (a copy, never a view of the column). Images are kept decoded as uint8
    (C, H, W) and given as ``ToTensor`` gives them (float32 in [0, 1], the same arithmetic).

    ``replaced`` names the columns the reader's delta query answers for the item being read (LeRobot's ``get_item``
    overwrites the row's value of each): a row gives ``None`` in their place, keeping the key order, instead of
    copying and converting a value that is thrown away."""

    def __init__(self, columns: dict[str, Any], images: set[str], n_rows: int):
        self.columns, self.images, self.n_rows = columns, images, n_rows
        self.replaced: frozenset[str] = frozenset()

    def __len__(self) -> int:
        return self.n_rows

    def rows(self, name: str, index: list[int]) -> Tensor:
        """Column ``name`` at the row numbers ``index``, as the torch format gives it: a new tensor, read as one
        slice where the rows are consecutive (a frame, an action chunk inside its episode), else gathered."""
        column, n = self.columns[name], len(index)
        if n and index == list(range(index[0], index[0] + n)):
            value = column[index[0] : index[0] + n]
            return value.div(255) if name in self.images else value.clone()  # uint8 / 255: float32, as ToTensor's
        value = column.index_select(0, torch.tensor(index, dtype=torch.long))
        return value.div(255) if name in self.images else value

    def __getitem__(self, index: int) -> dict:
        images, replaced = self.images, self.replaced
        return {name: None if name in replaced else column[index].div(255) if name in images else column[index].clone()
                for name, column in self.columns.items()}  # fmt: skip


def _decoded_bytes(meta: Any, hf: Any) -> int:
    """The size of ``hf``'s rows in memory: Arrow's for numbers, decoded pixels for the images."""
    pixels = sum(math.prod(meta.features[k]["shape"]) for k in meta.image_keys if k in hf.column_names)
    return hf.data.nbytes + pixels * len(hf)


def preload(hf: Any, meta: Any) -> PreloadedRows | None:
    """``hf`` (a LeRobot reader's ``hf_dataset``) in memory, or None when a column is not a fixed-size number or an
    8-bit image (a string, a ragged list, a depth map), or the rows take over :data:`PRELOAD_MAX_BYTES`. Floats become
    float32, ints int64 and bools bool, the dtypes ``torch.tensor`` gives the Python values the torch format reads."""
    import numpy as np

    if hf is None or meta.depth_keys or _decoded_bytes(meta, hf) > PRELOAD_MAX_BYTES:
        return None
    table = hf.with_format("numpy")[:]  # every row at once: {column: ndarray}, images decoded (N, H, W, C)
    columns, images = {}, set()
    for name in hf.column_names:
        values = table[name]
        if not isinstance(values, np.ndarray) or values.dtype == object:
            return None
        if name in meta.image_keys:
            if values.dtype != np.uint8 or values.ndim != 4:
                return None
            columns[name] = torch.from_numpy(values).permute(0, 3, 1, 2).contiguous()
            images.add(name)
        elif np.issubdtype(values.dtype, np.floating):
            columns[name] = torch.from_numpy(values.astype(np.float32, copy=False).copy())
        elif np.issubdtype(values.dtype, np.bool_):
            columns[name] = torch.from_numpy(values.copy())
        elif np.issubdtype(values.dtype, np.integer):
            columns[name] = torch.from_numpy(values.astype(np.int64))
        else:
            return None
    return PreloadedRows(columns, images, len(hf))


class _TaskNames:
    """``meta.tasks.iloc[i].name`` (how LeRobot's ``get_item`` names an item's task) from a list, not a pandas row."""

    def __init__(self, tasks: Any):
        self.source, self._names = tasks, [str(name) for name in tasks.index]

    @property
    def iloc(self) -> _TaskNames:
        return self

    def __getitem__(self, i: int) -> SimpleNamespace:
        return SimpleNamespace(name=self._names[i])


class _MetaWithTaskNames:
    """A reader's metadata with :class:`_TaskNames` for ``tasks``; every other attribute is the metadata's own."""

    def __init__(self, meta: Any):
        self._meta, self.tasks = meta, _TaskNames(meta.tasks)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._meta, name)


def preloaded_get_item(self: Any, idx: int) -> dict:
    """``DatasetReader.get_item`` (same item) with the reader's rows from memory when :func:`preload` takes the
    dataset, and its task names from a list; else LeRobot's own read."""
    cached = self.__dict__.get("_rl2_rows")
    if cached is None or cached[0] is not self.hf_dataset:  # first read, or a reloaded dataset
        rows = preload(self.hf_dataset, self._meta)
        if rows is not None:
            logger.info("read %d rows x %d columns of %s into memory", len(rows), len(rows.columns), self.root)
        cached = self.__dict__["_rl2_rows"] = (self.hf_dataset, rows)
    on_disk, rows = cached
    if rows is None:
        return self._lerobot_get_item(idx)
    meta = self._meta
    fast = self.__dict__.get("_rl2_meta")
    if fast is None or fast._meta is not meta or fast.tasks.source is not meta.tasks:  # tasks added: read again
        fast = self.__dict__["_rl2_meta"] = _MetaWithTaskNames(meta)
    self.hf_dataset, self._meta = rows, fast
    rows.replaced = frozenset(self.delta_indices or ())
    try:
        return self._lerobot_get_item(idx)
    finally:
        self.hf_dataset, self._meta = on_disk, meta


def cached_query_indices(self: Any, abs_idx: int, ep_idx: int) -> tuple[dict[str, list[int]], dict]:
    """``DatasetReader._get_query_indices`` (same indices, same padding) with the episodes' bounds read once per
    reader, not a metadata row per item."""
    bounds = self.__dict__.get("_rl2_episode_bounds")
    if bounds is None or bounds[0] is not self._meta.episodes:
        episodes = self._meta.episodes
        bounds = self.__dict__["_rl2_episode_bounds"] = (
            episodes,
            [int(i) for i in episodes["dataset_from_index"]],
            [int(i) for i in episodes["dataset_to_index"]],
        )
    ep_start, ep_end = bounds[1][ep_idx], bounds[2][ep_idx]
    query_indices = {key: [max(ep_start, min(ep_end - 1, abs_idx + d)) for d in delta]
                     for key, delta in self.delta_indices.items()}  # fmt: skip
    padding = {f"{key}_is_pad": _pad_mask([(abs_idx + d < ep_start) | (abs_idx + d >= ep_end) for d in delta])
               for key, delta in self.delta_indices.items()}  # fmt: skip
    return query_indices, padding


def _pad_mask(pad: list[bool]) -> Tensor:
    """``torch.BoolTensor(pad)``, built without a per-element conversion where nothing is padded (most items)."""
    return torch.tensor(pad, dtype=torch.bool) if any(pad) else torch.zeros(len(pad), dtype=torch.bool)


def install() -> bool:
    """Use :func:`column_query` for LeRobot's delta queries; False (LeRobot's own query kept) when this LeRobot has
    no ``DatasetReader._query_hf_dataset``."""
    try:
        from lerobot.datasets.dataset_reader import DatasetReader
    except ImportError:
        return False
    if not hasattr(DatasetReader, "_query_hf_dataset"):
        logger.debug("this LeRobot has no DatasetReader._query_hf_dataset: its own delta query is kept")
        return False
    if getattr(DatasetReader._query_hf_dataset, "__name__", "") != column_query.__name__:
        DatasetReader._lerobot_query_hf_dataset = DatasetReader._query_hf_dataset
        DatasetReader._query_hf_dataset = column_query
    if (hasattr(DatasetReader, "_get_query_indices")
            and DatasetReader._get_query_indices.__name__ != cached_query_indices.__name__):  # fmt: skip
        DatasetReader._lerobot_get_query_indices = DatasetReader._get_query_indices
        DatasetReader._get_query_indices = cached_query_indices
    if hasattr(DatasetReader, "get_item") and DatasetReader.get_item.__name__ != preloaded_get_item.__name__:
        DatasetReader._lerobot_get_item = DatasetReader.get_item
        DatasetReader.get_item = preloaded_get_item
    return True
