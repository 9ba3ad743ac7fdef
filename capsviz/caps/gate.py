"""The gate: score a greedy chunk's uncertainty and decide whether System 2 runs."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from capsviz.caps.config import CapsConfig, GateMetric
from capsviz.caps.gate_metrics import GATES, THRESHOLDED_GATES, GateSpec
from capsviz.caps.errors import CapsInputError


def token_entropy(log_probs: torch.Tensor) -> torch.Tensor:
    """Shannon entropy (nats) over the last dim of normalised log-probs ``[..., V]`` -> ``[...]``."""
    return -(log_probs.exp() * log_probs).sum(dim=-1)


def gate_value(metric: GateMetric, entropy: torch.Tensor, greedy_logp: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    """``[B]`` float64 gate metric from ``[B, L]`` entropies and greedy-token log-probs (``GATES[metric].value``)."""
    return _spec(metric).value(entropy, greedy_logp, seeds)


def gate_fires(config: CapsConfig, value: torch.Tensor) -> torch.Tensor:
    """``[B]`` bool: System 2 runs on this item (by ``GATES[config.gate].rule``; never under greedy)."""
    rule = _spec(config.gate).rule
    if config.method == "greedy" or rule == "never":
        return torch.zeros_like(value, dtype=torch.bool)
    if rule == "always":
        return torch.ones_like(value, dtype=torch.bool)
    if rule == "above_gamma":
        return value > config.gamma
    if rule == "below_gamma":
        return value < config.gamma
    if rule == "below_rate":
        return value < config.gate_rate
    raise CapsInputError(f"gate {config.gate!r} has an unknown firing rule {rule!r}")


def _spec(metric: str) -> GateSpec:
    if metric not in GATES:
        raise CapsInputError(f"unknown gate metric {metric!r}; valid gates: {', '.join(GATES)}")
    return GATES[metric]


def calibrate_gamma(gate_values: torch.Tensor | Sequence[float], target_rate: float, gate: GateMetric = "mean_entropy") -> float:
    """The threshold gamma at which the gate fires on ``target_rate`` of the observed chunks.

    Args:
        gate_values: gate metric of observed greedy chunks (e.g. ``ChunkDecision.gate_value`` collected
            over calibration episodes), any shape.
        target_rate: wanted trigger rate in (0, 1); the paper keeps it within 15-30%.
        gate: the metric the values were measured with (``min_prob`` fires below gamma, entropies above).

    Returns:
        gamma such that ``mean(value > gamma)`` (``value < gamma`` for a metric that fires below gamma,
        such as ``min_prob``) is as close to the target as the data's ties allow.
    """
    if not isinstance(gate, str) or gate not in THRESHOLDED_GATES:
        raise CapsInputError(
            f"calibrate_gamma needs a thresholded gate metric ({', '.join(THRESHOLDED_GATES)}); got {gate!r}"
            + ("" if isinstance(gate, str) and gate in GATES else f" (valid gates: {', '.join(GATES)})")
        )
    if isinstance(target_rate, bool) or not (isinstance(target_rate, (int, float)) and 0.0 < target_rate < 1.0):
        raise CapsInputError(f"calibrate_gamma target_rate must be a number in (0, 1) (got {target_rate!r})")
    if isinstance(gate_values, (str, bytes)):
        raise CapsInputError(f"calibrate_gamma gate_values must be a tensor or a sequence of numbers (got {gate_values!r})")
    try:
        values = torch.as_tensor(gate_values, dtype=torch.float64).flatten()
    except (TypeError, ValueError, RuntimeError) as exc:
        raise CapsInputError(f"calibrate_gamma gate_values must be a tensor or a sequence of numbers (got {type(gate_values).__name__}: {exc})") from None
    if values.numel() == 0 or not bool(torch.isfinite(values).all()):
        raise CapsInputError("calibrate_gamma needs at least one gate value, all finite")
    ordered = values.sort().values
    n = ordered.numel()
    k = min(max(int(round(target_rate * n)), 0), n)  # number of chunks that should fire
    if GATES[gate].rule == "below_gamma":  # gamma sits just above the k-th smallest value
        return math.nextafter(float(ordered[k - 1]), math.inf) if k > 0 else float(ordered[0])
    # fires above gamma: gamma sits at the (n-k)-th smallest value (strictly-above leaves exactly k, ties aside)
    return float(ordered[n - k - 1]) if k < n else math.nextafter(float(ordered[0]), -math.inf)
