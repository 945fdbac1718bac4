"""The statistics of the report: Wilson intervals for success rates, the exact McNemar test for paired episodes, an
interval for the difference of paired rates, and Fisher's exact test for two independent groups of episodes."""

from __future__ import annotations

import math
from fractions import Fraction

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a success rate ``successes / n`` (95 % by default), as fractions in [0, 1]; it
    always holds the rate itself (exactly 0 below at no success, 1 above at all, where rounding would miss them)."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval({successes}, {n}): need n >= 1 and 0 <= successes <= n")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def exact_mcnemar(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of paired binary outcomes: ``only_a`` pairs where only A succeeded and
    ``only_b`` where only B did (the discordant pairs; a sign test on them). 1.0 when there are none."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"exact_mcnemar({only_a}, {only_b}): counts must be >= 0")
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_difference_interval(only_a: int, only_b: int, pairs: int, z: float = Z95) -> tuple[float, float]:
    """95 % interval of the difference of two paired success rates, A − B, as fractions: the Wald interval with
    Agresti and Min's adjustment (half an episode added to each cell of the 2 × 2 table), from the discordant
    counts ``only_a`` / ``only_b`` among ``pairs`` pairs."""
    if pairs < 1 or only_a < 0 or only_b < 0 or only_a + only_b > pairs:
        raise ValueError(f"paired_difference_interval({only_a}, {only_b}, {pairs}): need 0 <= only_a + only_b <= pairs")
    b, c, n = only_a + 0.5, only_b + 0.5, pairs + 2.0
    d = (b - c) / n
    half = z * math.sqrt(max(0.0, (b + c) - (b - c) ** 2 / n)) / n
    return max(-1.0, d - half), min(1.0, d + half)


def fisher_exact(successes_a: int, n_a: int, successes_b: int, n_b: int) -> float:
    """Two-sided p-value of Fisher's exact test that two independent groups (``successes_a`` of ``n_a`` episodes,
    ``successes_b`` of ``n_b``) share one success rate: the total probability, with the margins fixed, of the tables
    no more likely than the observed one."""
    if min(n_a, n_b) < 1 or not (0 <= successes_a <= n_a and 0 <= successes_b <= n_b):
        raise ValueError(f"fisher_exact({successes_a}, {n_a}, {successes_b}, {n_b}): need n >= 1 and "
                         "0 <= successes <= n in each group")  # fmt: skip
    total = successes_a + successes_b
    lo, hi = max(0, total - n_b), min(total, n_a)
    prob = {k: math.comb(n_a, k) * math.comb(n_b, total - k) for k in range(lo, hi + 1)}
    observed = prob[successes_a]  # exact integers: tables as likely as the observed one count, whatever the size
    tail = sum(p for p in prob.values() if p <= observed)
    return min(1.0, float(Fraction(tail, math.comb(n_a + n_b, total))))
