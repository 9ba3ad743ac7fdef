from __future__ import annotations

import torch


def tv_distance(p: torch.Tensor, q: torch.Tensor) -> float:
    """Total variation distance between two distributions over the same support."""
    return 0.5 * float((p.to(torch.float64) - q.to(torch.float64)).abs().sum())
