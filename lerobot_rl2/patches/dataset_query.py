"""A faster, same-output ``LeRobotDataset`` delta query (installed where :mod:`lerobot_rl2.patches` says).

LeRobot 0.6.1 fetches a key's neighbouring frames (``delta_timestamps``, e.g. a policy's action chunk) with
``hf_dataset[key][indices]``. Under the dataset's ``hf_transform_to_torch`` format, ``datasets`` decodes every
column of those rows to answer it, images included: a 10-step action chunk on our two-camera demos decodes 20 PNGs
it throws away, and ``lerobot-train`` spends ~85 % of a step of the pipeline's base in its dataloader. This module
answers the same query on a view of the dataset holding that one column (``select_columns``, same format), cached
per reader. The tensors are the same (``tests/unit/patches/test_dataset_query.py``); on the pipeline's demos an item
with a
10-step action chunk costs 1.2 ms instead of 8.3 ms (``scripts/bench_dataset_query.py``).
"""

from __future__ import annotations

import logging
from typing import Any

logger = logging.getLogger(__name__)


def column_query(self: Any, query_indices: dict[str, list[int]]) -> dict:
    """``DatasetReader._query_hf_dataset`` (same keys, same tensors), reading each key from a one-column view."""
    import torch

    result: dict = {}
    views = self.__dict__.setdefault("_rl2_column_views", {})
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        rel = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        hf = self.hf_dataset
        view = views.get(key)
        if view is None or view[0] is not hf:  # a reloaded dataset gets a new view
            try:
                view = views[key] = (hf, hf.select_columns([key]))
            except (AttributeError, KeyError, ValueError):  # not a plain column: LeRobot's own query answers
                result.update(self._lerobot_query_hf_dataset({key: q_idx}))
                continue
        result[key] = torch.stack(view[1][rel][key])
    return result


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
    return True
