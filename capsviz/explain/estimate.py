"""``Estimate``: a success probability estimated from branch outcomes, with its Wilson 95 % interval."""

from __future__ import annotations

import math
from dataclasses import dataclass

Z95 = 1.959963984540054
"""Two-sided 95 % normal quantile."""


@dataclass(frozen=True)
class Estimate:
    """``successes`` out of ``trials`` branches."""

    successes: int
    trials: int

    @property
    def p(self) -> float:
        """The success fraction (NaN without trials)."""
        return self.successes / self.trials if self.trials else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        """Wilson score 95 % interval (it stays inside [0, 1] and is honest at 0 or n successes)."""
        n = self.trials
        if not n:
            return (math.nan, math.nan)
        p, z2 = self.p, Z95 * Z95
        centre = (p + z2 / (2 * n)) / (1 + z2 / n)
        half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
        return (max(0.0, centre - half), min(1.0, centre + half))

    def as_dict(self) -> dict[str, float | int]:
        low, high = self.interval
        return {"p": self.p, "low": low, "high": high, "successes": self.successes, "trials": self.trials}
