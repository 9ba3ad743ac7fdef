"""The gate metrics, one registry entry each: how a greedy chunk is scored and when System 2 fires.

Everything that knows about gates reads this table: ``CapsConfig`` validation, ``gate_value`` and
``gate_fires``, ``calibrate_gamma`` (only thresholded metrics calibrate), evaluation and the command
lines' help. A new metric is one ``GateSpec`` here plus its name in ``capsviz.caps.config.GateMetric``
(a test holds the two to the same names).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # this table loads without torch (the command lines' help reads it)
    import torch

Rule = Literal["above_gamma", "below_gamma", "below_rate", "always", "never"]
"""When a gate fires, given its value: above / below the threshold ``gamma``, below ``gate_rate``, always, never."""

GateValue = Callable[["torch.Tensor", "torch.Tensor", "torch.Tensor"], "torch.Tensor"]
"""``(entropy [B, L] nats, greedy_logp [B, L], seeds [B] int64) -> [B] float64`` gate value."""


@dataclass(frozen=True)
class GateSpec:
    """One gate metric."""

    name: str
    """The name ``CapsConfig.gate`` takes."""
    summary: str
    """One line for help texts and docs."""
    value: GateValue
    """The chunk's score."""
    rule: Rule
    """When System 2 fires."""
    units: str
    """Units of the value (and of gamma, for a thresholded rule)."""

    @property
    def thresholded(self) -> bool:
        """Fires on a threshold gamma, which ``calibrate_gamma`` can choose for a trigger rate."""
        return self.rule in ("above_gamma", "below_gamma")


def _mean_entropy(entropy: torch.Tensor, greedy_logp: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    return entropy.mean(dim=-1)


def _max_entropy(entropy: torch.Tensor, greedy_logp: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    return entropy.max(dim=-1).values


def _min_prob(entropy: torch.Tensor, greedy_logp: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    return greedy_logp.min(dim=-1).values.exp()


def _random(entropy: torch.Tensor, greedy_logp: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    from capsviz.caps import rng

    return rng.uniform(seeds, rng.STREAM_GATE)


GATES: dict[str, GateSpec] = {
    spec.name: spec
    for spec in (
        GateSpec("mean_entropy", "mean token entropy of the greedy chunk (the paper's inverse contextual SNR); fires above gamma",
                 _mean_entropy, "above_gamma", "nats"),
        GateSpec("max_entropy", "largest token entropy of the greedy chunk; fires above gamma", _max_entropy, "above_gamma", "nats"),
        GateSpec("min_prob", "smallest probability of a greedy token; fires below gamma", _min_prob, "below_gamma", "probability"),
        GateSpec("random", "a keyed uniform draw; fires below gate_rate (the paper's random trigger)", _random, "below_rate", "uniform draw"),
        GateSpec("always", "fires on every chunk (value reported: mean entropy)", _mean_entropy, "always", "nats"),
        GateSpec("never", "fires on no chunk (value reported: mean entropy)", _mean_entropy, "never", "nats"),
    )
}  # fmt: skip
"""Every gate metric by name, in the order help texts list them."""

THRESHOLDED_GATES: tuple[str, ...] = tuple(name for name, spec in GATES.items() if spec.thresholded)
"""The metrics whose gamma can be calibrated for a trigger rate."""


def gate_help() -> str:
    """The metrics and their rules, one clause each, for command-line help."""
    return "; ".join(f"{name}: {spec.summary}" for name, spec in GATES.items())


__all__ = ["GATES", "GateSpec", "Rule", "THRESHOLDED_GATES", "gate_help"]
