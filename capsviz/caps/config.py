"""``CapsConfig``: every knob of the decoder, validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal, get_args

from capsviz.caps.errors import CapsInputError
from capsviz.caps.gate_metrics import GATES

GateMetric = Literal["mean_entropy", "max_entropy", "min_prob", "random", "always", "never"]
"""How the gate scores a greedy chunk, and when System 2 fires (the registry ``capsviz.caps.gate_metrics.GATES``
holds each one's value and rule; the names here are the same, for type checkers):

- ``mean_entropy`` (the paper's inverse contextual SNR): mean Shannon entropy (nats) of the per-token
  distributions along the greedy chunk; fires when it exceeds ``gamma``.
- ``max_entropy``: the largest per-token entropy (nats); fires when it exceeds ``gamma``.
- ``min_prob``: the smallest probability of a greedy token; fires when it is below ``gamma``.
- ``random``: a keyed uniform draw; fires when it is below ``gate_rate`` (the paper's random trigger).
- ``always`` / ``never``: fire on every / no chunk (the gate value reported is then ``mean_entropy``).
"""

ProposalTemperature = Literal["1/alpha", "alpha"] | float
"""System 2's resampling temperature: a name that follows ``alpha``, or a number (``CapsConfig.proposal_temperature``)."""

PROPOSAL_TEMPERATURES: dict[str, str] = {
    "1/alpha": "the paper's Method section: the suffix resampled at temperature 1/alpha, q ∝ p^alpha (sharp)",
    "alpha": "the paper's Algorithm 1: resampled 'with high temperature', q ∝ p^(1/alpha) (exploring)",
}
"""The two readings of the paper's proposal by name (the paper states both; ``docs/system2-samplers.md``)."""

Method = Literal["caps", "smc", "greedy", "sample", "best_of_n"]
"""What runs when the gate fires (System 2):

- ``caps``: ``n_mcmc`` Metropolis-Hastings steps on ``p(tau)^alpha`` from the greedy warm start.
- ``smc``: sequential Monte Carlo on ``p(tau)^alpha``: ``n_mcmc`` particles grown token by token at the
  proposal temperature, reweighted and resampled; one is picked by weight (``capsviz.caps.smc``).
- ``greedy``: nothing: System 2 never runs, whatever the gate says.
- ``sample``: one chunk sampled at temperature 1.
- ``best_of_n``: ``n_mcmc`` chunks sampled at temperature 1; the one of highest base log-prob wins.
"""

GATE_METRICS: tuple[str, ...] = tuple(GATES)
METHODS: tuple[str, ...] = get_args(Method)
MAX_ALPHA = 1000.0
"""Largest sharpening exponent: beyond it ``alpha * log p`` differences overflow float64 for masked tokens
and the power distribution is greedy decoding to float precision anyway."""


def _is_number(value: object) -> bool:
    """A finite real number, not a bool (``True`` is an int to Python, never a meant alpha or gamma)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class CapsConfig:
    """Configuration of ``decode_chunk``. Invalid values raise ``CapsInputError`` naming the field."""

    method: Method = "caps"
    """System 2's algorithm; see ``Method``."""
    alpha: float = 2.0
    """Sharpening exponent of the power distribution ``p(tau)^alpha``; in [1, ``MAX_ALPHA``] (the paper's sweet
    spot is 2-5)."""
    n_mcmc: int = 5
    """System 2's budget N: MH iterations for ``caps``, particles for ``smc``, samples for ``best_of_n``; ``>= 0``."""
    gate: GateMetric = "mean_entropy"
    """Gate metric; see ``GateMetric``."""
    gamma: float = 1.0
    """Gate threshold, in the gate metric's units (nats for entropies, a probability for ``min_prob``)."""
    gate_rate: float = 0.2
    """Trigger probability of the ``random`` gate, in [0, 1]."""
    proposal_temperature: ProposalTemperature = "1/alpha"
    """Temperature T at which System 2 resamples a suffix (MH proposals, SMC particles): ``"1/alpha"`` (the
    paper's Method section; q ∝ p^alpha), ``"alpha"`` (its Algorithm 1, "resample with high temperature";
    q ∝ p^(1/alpha)) or a number > 0. Every value keeps MH exact: the Hastings ratio uses q at the same T."""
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
        if not isinstance(self.gate, str) or self.gate not in GATES:
            raise CapsInputError(f"CapsConfig.gate must be one of {', '.join(GATES)} (got {self.gate!r})")
        if not (_is_number(self.alpha) and 1.0 <= self.alpha <= MAX_ALPHA):
            raise CapsInputError(f"CapsConfig.alpha must be a number from 1 to {MAX_ALPHA:g} (got {self.alpha!r})")
        if not (_is_int(self.n_mcmc) and self.n_mcmc >= 0):
            raise CapsInputError(f"CapsConfig.n_mcmc must be an integer >= 0 (got {self.n_mcmc!r})")
        if not _is_number(self.gamma):
            raise CapsInputError(f"CapsConfig.gamma must be a finite number (got {self.gamma!r})")
        if not (_is_number(self.gate_rate) and 0.0 <= self.gate_rate <= 1.0):
            raise CapsInputError(f"CapsConfig.gate_rate must be a number in [0, 1] (got {self.gate_rate!r})")
        t = self.proposal_temperature
        if not (t in PROPOSAL_TEMPERATURES if isinstance(t, str) else _is_number(t) and t > 0):
            raise CapsInputError(f"CapsConfig.proposal_temperature must be {' or '.join(map(repr, PROPOSAL_TEMPERATURES))} "
                                 f"or a finite number > 0 (got {t!r})")  # fmt: skip
        if self.cut_probs is not None:
            probs = self.cut_probs
            if (isinstance(probs, (str, bytes)) or not hasattr(probs, "__iter__") or not (probs := tuple(probs))
                    or not all(_is_number(p) and p >= 0 for p in probs) or abs(sum(probs) - 1.0) > 1e-6):  # fmt: skip
                raise CapsInputError(f"CapsConfig.cut_probs must be a sequence of non-negative numbers summing to 1 (got {self.cut_probs!r})")
            object.__setattr__(self, "cut_probs", tuple(float(p) for p in probs))
        p = self.prefetch
        if p is not None and not (_is_int(p) and p >= 1):
            raise CapsInputError(f"CapsConfig.prefetch must be an integer >= 1 or None (got {p!r})")
        d = self.prefetch_depth
        if d is not None and not (_is_int(d) and d >= 1):
            raise CapsInputError(f"CapsConfig.prefetch_depth must be an integer >= 1 or None (got {d!r})")
        if not isinstance(self.use_prefix_cache, bool):
            raise CapsInputError(f"CapsConfig.use_prefix_cache must be True or False (got {self.use_prefix_cache!r})")

    @property
    def temperature(self) -> float:
        """The proposal temperature T as a number (``proposal_temperature`` with its name resolved at ``alpha``)."""
        t = self.proposal_temperature
        return 1.0 / self.alpha if t == "1/alpha" else self.alpha if t == "alpha" else float(t)

    def with_(self, **changes: Any) -> CapsConfig:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


PRESETS: dict[str, dict[str, Any]] = {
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


PAPER_METHODS: tuple[str, ...] = ("greedy", "sample", "best_of_n", "mh_alpha1", "caps_always", "caps")
"""The presets of the paper's comparison (``capsviz eval``'s default)."""


def preset(name: str, **overrides: Any) -> CapsConfig:
    """``CapsConfig`` for one of ``PRESETS`` (e.g. ``preset("caps", gamma=0.8, n_mcmc=10)``)."""
    if name not in PRESETS:
        raise CapsInputError(f"unknown method preset {name!r}; choose one of {', '.join(PRESETS)}")
    fields = dict(PRESETS[name])
    fields.update(overrides)
    return CapsConfig(**fields)


__all__ = ["CapsConfig", "GateMetric", "Method", "PROPOSAL_TEMPERATURES", "ProposalTemperature", "GATE_METRICS", "MAX_ALPHA", "METHODS", "PAPER_METHODS", "PRESETS", "preset"]
