"""Small containers the decoder passes between its phases."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from capsviz.caps.decision import System2Trace


@dataclass
class CallCounter:
    """Model calls (start/extend or next_logits) made for one decision."""

    count: int = 0


@dataclass(frozen=True)
class System2Result:
    """What System 2 returns for its G gated items."""

    tokens: torch.Tensor
    """``[G, L]`` int64 chunks to execute."""
    tokens_logp: torch.Tensor
    """``[G]`` float64 log p of those chunks."""
    trace: System2Trace
    """The trace, batch G."""
    greedy: torch.Tensor | None = None
    """``[G, L]`` int64 greedy chunks, when System 2 decoded them itself (``decode_greedy``)."""
    greedy_lp: torch.Tensor | None = None
    """``[G, L, V]`` float64 base log-probs along them, likewise."""
    first_pass_end: float = 0.0
    """``time.perf_counter()`` when that first pass (System 1 included) ended, likewise."""
