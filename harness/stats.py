"""Statistics for success rates (EVALUATION.md, "Statistics")."""

from __future__ import annotations

import math


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (scipy's); (0, 1) when n == 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return 0.0, 1.0
    from scipy.stats import binomtest

    ci = binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(min(ci.high, 1.0))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b and c."""
    from scipy.stats import binomtest

    n = b + c
    return 1.0 if n == 0 else float(binomtest(b, n, 0.5).pvalue)


def discordant(a: dict, b: dict, episodes) -> tuple[int, int]:
    """The discordant counts (b, c of McNemar) of two entries' outcomes ({episode: success})
    over `episodes`: solved by a only, solved by b only."""
    return sum(a[e] and not b[e] for e in episodes), sum(b[e] and not a[e] for e in episodes)


def paired_difference(b: int, c: int, n: int) -> tuple[float, float, float]:
    """Difference of paired success rates (b - c) / n with a 95% Wald interval."""
    if n == 0:
        return 0.0, -1.0, 1.0
    d = (b - c) / n
    se = math.sqrt(max((b + c) - (b - c) ** 2 / n, 0.0)) / n
    return d, max(-1.0, d - 1.96 * se), min(1.0, d + 1.96 * se)
