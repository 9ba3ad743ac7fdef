"""``CapsConfig``: every knob of the decoder, validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal, get_args

from capsviz.caps.errors import CapsInputError

GateMetric = Literal["mean_entropy", "max_entropy", "min_prob", "random", "always", "never"]
"""How the gate scores a greedy chunk, and when System 2 fires:

- ``mean_entropy`` (the paper's inverse contextual SNR): mean Shannon entropy (nats) of the per-token
  distributions along the greedy chunk; fires when it exceeds ``gamma``.
- ``max_entropy``: the largest per-token entropy (nats); fires when it exceeds ``gamma``.
- ``min_prob``: the smallest probability of a greedy token; fires when it is below ``gamma``.
- ``random``: a keyed uniform draw; fires when it is below ``gate_rate`` (the paper's random trigger).
- ``always`` / ``never``: fire on every / no chunk (the gate value reported is then ``mean_entropy``).
"""

Method = Literal["caps", "smc", "greedy", "sample", "best_of_n"]
"""What runs when the gate fires (System 2):

- ``caps``: ``n_mcmc`` Metropolis-Hastings steps on ``p(tau)^alpha`` from the greedy warm start.
- ``smc``: sequential Monte Carlo on ``p(tau)^alpha``: ``n_mcmc`` particles grown token by token at the
  proposal temperature, reweighted and resampled; one is picked by weight (``capsviz.caps.smc``).
- ``greedy``: nothing: System 2 never runs, whatever the gate says.
- ``sample``: one chunk sampled at temperature 1.
- ``best_of_n``: ``n_mcmc`` chunks sampled at temperature 1; the one of highest base log-prob wins.
"""

GATE_METRICS: tuple[str, ...] = get_args(GateMetric)
METHODS: tuple[str, ...] = get_args(Method)


@dataclass(frozen=True)
class CapsConfig:
    """Configuration of ``decode_chunk``. Invalid values raise ``CapsInputError`` naming the field."""

    method: Method = "caps"
    """System 2's algorithm; see ``Method``."""
    alpha: float = 2.0
    """Sharpening exponent of the power distribution ``p(tau)^alpha``; ``>= 1`` (the paper's sweet spot is 2-5)."""
    n_mcmc: int = 5
    """System 2's budget N: MH iterations for ``caps``, particles for ``smc``, samples for ``best_of_n``; ``>= 0``."""
    gate: GateMetric = "mean_entropy"
    """Gate metric; see ``GateMetric``."""
    gamma: float = 1.0
    """Gate threshold, in the gate metric's units (nats for entropies, a probability for ``min_prob``)."""
    gate_rate: float = 0.2
    """Trigger probability of the ``random`` gate, in [0, 1]."""
    proposal_temperature: float | None = None
    """Temperature of the MH suffix resampling; ``None`` means ``1 / alpha`` (the paper's proposal)."""
    cut_probs: tuple[float, ...] | None = None
    """Distribution of the MH cut index over [0, L); ``None`` is uniform. Must have L entries summing to 1.
    Any state-independent choice keeps MH exact, because it cancels in the Hastings ratio."""
    prefetch: int | None = None
    """MH iterations K drawn per batched pass (pre-fetching MH). ``None`` (with ``prefetch_depth`` None):
    the most likely proposals of the next iterations, as many as the row budget of G gated chains allows
    (``capsviz.caps.prefetch.prefetch_tree``). Only speed changes: decisions are identical for every value."""
    prefetch_depth: int | None = None
    """Moves one pre-fetch pass can follow (depth of a full proposal tree over K iterations); ``None``
    with a set ``prefetch`` picks the deepest tree that fits the row budget. Only speed changes:
    decisions are identical for every value."""
    use_prefix_cache: bool = True
    """Use the model's prefix cache (``start``/``extend``/``fork``) when it has one. Decisions are identical
    either way; ``False`` recomputes every prefix through ``next_logits`` (for benchmarks and checks)."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise CapsInputError(f"CapsConfig.method must be one of {', '.join(METHODS)} (got {self.method!r})")
        if self.gate not in GATE_METRICS:
            raise CapsInputError(f"CapsConfig.gate must be one of {', '.join(GATE_METRICS)} (got {self.gate!r})")
        if not (isinstance(self.alpha, (int, float)) and math.isfinite(self.alpha) and self.alpha >= 1.0):
            raise CapsInputError(f"CapsConfig.alpha must be a finite number >= 1 (got {self.alpha!r})")
        if isinstance(self.n_mcmc, bool) or not isinstance(self.n_mcmc, int) or self.n_mcmc < 0:
            raise CapsInputError(f"CapsConfig.n_mcmc must be an integer >= 0 (got {self.n_mcmc!r})")
        if not (isinstance(self.gamma, (int, float)) and not math.isnan(self.gamma)):
            raise CapsInputError(f"CapsConfig.gamma must be a number (got {self.gamma!r})")
        if not (isinstance(self.gate_rate, (int, float)) and 0.0 <= self.gate_rate <= 1.0):
            raise CapsInputError(f"CapsConfig.gate_rate must be in [0, 1] (got {self.gate_rate!r})")
        t = self.proposal_temperature
        if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
            raise CapsInputError(f"CapsConfig.proposal_temperature must be a finite number > 0 or None (got {t!r})")
        if self.cut_probs is not None:
            probs = tuple(self.cut_probs)
            if not probs or any(not math.isfinite(p) or p < 0 for p in probs) or abs(sum(probs) - 1.0) > 1e-6:
                raise CapsInputError(
                    f"CapsConfig.cut_probs must be non-negative and sum to 1 (got {self.cut_probs!r})"
                )
            object.__setattr__(self, "cut_probs", probs)
        p = self.prefetch
        if p is not None and (isinstance(p, bool) or not isinstance(p, int) or p < 1):
            raise CapsInputError(f"CapsConfig.prefetch must be an integer >= 1 or None (got {p!r})")
        d = self.prefetch_depth
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or d < 1):
            raise CapsInputError(f"CapsConfig.prefetch_depth must be an integer >= 1 or None (got {d!r})")

    @property
    def temperature(self) -> float:
        """The MH proposal temperature actually used (``proposal_temperature`` or ``1 / alpha``)."""
        return self.proposal_temperature if self.proposal_temperature is not None else 1.0 / self.alpha

    def with_(self, **changes: object) -> CapsConfig:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)  # type: ignore[arg-type]


PRESETS: dict[str, dict[str, object]] = {
    "greedy": {"method": "greedy"},
    "sample": {"method": "sample", "gate": "always"},
    "best_of_n": {"method": "best_of_n", "gate": "always"},
    "mh_alpha1": {"method": "caps", "alpha": 1.0, "gate": "always"},
    "caps_always": {"method": "caps", "gate": "always"},
    "caps": {"method": "caps"},
    "smc_always": {"method": "smc", "gate": "always"},
    "caps_smc": {"method": "smc"},
}
"""The paper's methods and baselines by name: greedy decoding, temperature-1 sampling, best-of-N, MH on
the unsharpened distribution (alpha = 1), always-on CAPS and gated CAPS; and System 2 by sequential Monte
Carlo on the same target instead of MH, always on and gated."""


def preset(name: str, **overrides: object) -> CapsConfig:
    """``CapsConfig`` for one of ``PRESETS`` (e.g. ``preset("caps", gamma=0.8, n_mcmc=10)``)."""
    if name not in PRESETS:
        raise CapsInputError(f"unknown method preset {name!r}; choose one of {', '.join(PRESETS)}")
    fields = dict(PRESETS[name])
    fields.update(overrides)
    return CapsConfig(**fields)  # type: ignore[arg-type]


__all__ = ["CapsConfig", "GateMetric", "Method", "GATE_METRICS", "METHODS", "PRESETS", "preset"]
