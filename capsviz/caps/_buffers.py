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
