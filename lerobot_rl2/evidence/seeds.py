"""The three seed blocks of a suite: training / rollouts, validation (every choice), test (the final eval only).

The blocks are defined once, in the suite's package-data table (``lerobot_rl2/configs/suite_<suite>.yaml``). A run that
resets its episodes ``i = 0 .. n-1`` with env seed ``start + i`` lies in a block when all of them do; the pipeline
calls :meth:`SeedBlocks.require` before every run of a selection stage (validation) and of the eval stage (test).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib import resources
from itertools import pairwise

BLOCKS = ("train", "validation", "test")


class SeedBlockError(ValueError):
    """A run's seeds lie outside the block its stage may use."""


@dataclass(frozen=True)
class SeedBlocks:
    """``[start, stop)`` of each block; eval seed ``k`` starts its episodes at ``test[0] + k * test_stride``."""

    train: tuple[int, int]
    validation: tuple[int, int]
    test: tuple[int, int]
    test_stride: int

    def __post_init__(self) -> None:
        spans = [getattr(self, name) for name in BLOCKS]
        for name, (start, stop) in zip(BLOCKS, spans, strict=True):
            if not (isinstance(start, int) and isinstance(stop, int) and 0 <= start < stop <= 2**31):
                raise ValueError(f"seed block {name}={[start, stop]}: give [start, stop) with 0 <= start < stop "
                                 "<= 2^31 (env seeds are 32-bit)")  # fmt: skip
        if any(a[1] > b[0] for a, b in pairwise(spans)):
            raise ValueError(f"seed blocks {dict(zip(BLOCKS, spans, strict=True))} overlap or are out of order: "
                             "train, validation and test must be disjoint, in that order")  # fmt: skip
        if self.test_stride < 1:
            raise ValueError(f"test_stride={self.test_stride}: give a positive number of seeds")

    def test_start(self, seed: int) -> int:
        """lerobot-eval's ``--seed`` for eval seed ``seed`` (0, 1, ...)."""
        if seed < 0:
            raise SeedBlockError(f"eval seed {seed}: give 0, 1, 2, ...")
        return self.test[0] + seed * self.test_stride

    def validation_start(self) -> int:
        """The ``--seed`` of a selection stage's runs (the alpha stage)."""
        return self.validation[0]

    def block_of(self, start: int, episodes: int) -> str | None:
        """The block holding every env seed ``start .. start + episodes - 1``, or None (outside, or straddling)."""
        last = start + max(episodes, 1) - 1
        return next((name for name in BLOCKS if getattr(self, name)[0] <= start and last < getattr(self, name)[1]),
                    None)  # fmt: skip

    def require(self, block: str, start: int, episodes: int, what: str) -> None:
        """Refuse ``what`` (a run of ``episodes`` from env seed ``start``) unless all its seeds are in ``block``."""
        found = self.block_of(start, episodes)
        if found != block:
            where = f"the {found} block" if found else "no single block"
            raise SeedBlockError(f"{what}: env seeds {start}..{start + episodes - 1} lie in {where}, and it may only "
                                 f"use the {block} block {list(getattr(self, block))} (choices are made on "
                                 "validation seeds, test seeds are read only by the final eval)")  # fmt: skip


@cache
def seed_blocks(suite: str) -> SeedBlocks:
    """The seed blocks of ``suite`` from its package-data table."""
    import yaml

    table = resources.files("lerobot_rl2.configs").joinpath(f"suite_{suite}.yaml")
    if not table.is_file():
        raise ValueError(f"no seed blocks for suite {suite!r}: lerobot_rl2/configs/suite_{suite}.yaml is missing")
    raw = yaml.safe_load(table.read_text())["seed_blocks"]
    return SeedBlocks(**{name: tuple(raw[name]) for name in BLOCKS}, test_stride=raw["test_stride"])
