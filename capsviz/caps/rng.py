"""Counter-based randomness: every random draw of the decoder is a pure function of a key.

A draw is ``uniform(seeds, stream, i, j)``: a float64 in [0, 1) computed by hashing the batch item's
seed, the purpose of the draw (``stream``) and its coordinates (MH iteration, token position, ...), with
splitmix64. Nothing depends on the order in which draws are made, which gives the decoder its guarantees:

- a batch of B items decides exactly as B batch-1 calls with the matching ``seeds[b]``;
- pre-fetched Metropolis-Hastings (proposals for several iterations drawn in one batched pass) decides
  exactly as one-proposal-at-a-time MH, because iteration m's cut, suffix and acceptance uniform are keyed
  by m, never by when they were drawn;
- cached and uncached model paths see the same uniforms.
"""

from __future__ import annotations

import functools

import torch

# Streams: one per purpose, so that no two kinds of draw ever share a key.
STREAM_GATE = 1
STREAM_CUT = 2
STREAM_PROPOSAL_TOKEN = 3
STREAM_ACCEPT = 4
STREAM_SAMPLE_TOKEN = 5
STREAM_SMC_TOKEN = 6
STREAM_SMC_RESAMPLE = 7
STREAM_SMC_PICK = 8

_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64
_M1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_M2 = -7723592293110705685  # 0x94D049BB133111EB
_MASK53 = (1 << 53) - 1


def _shr(x: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic)."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def _as_int64(value: int) -> int:
    """A Python int reduced modulo 2**64 into int64's range."""
    value &= (1 << 64) - 1
    return value - (1 << 64) if value >= 1 << 63 else value


def _mix64(x: torch.Tensor) -> torch.Tensor:
    """splitmix64's finaliser on int64 tensors (multiplication wraps modulo 2**64)."""
    x = x ^ _shr(x, 30)
    x = x * _M1
    x = x ^ _shr(x, 27)
    x = x * _M2
    return x ^ _shr(x, 31)


def uniform(seeds: torch.Tensor, stream: int, *counters: torch.Tensor | int) -> torch.Tensor:
    """Uniform [0, 1) float64 draws keyed by ``(seed, stream, *counters)``.

    Args:
        seeds: int64 seeds, any shape; broadcast against every counter.
        stream: which kind of draw (one of the ``STREAM_*`` constants).
        counters: int64 tensors or ints (iteration index, token position, ...), broadcastable.

    Returns:
        float64 tensor of the broadcast shape, on ``seeds.device``.
    """
    h = _mix64(seeds.to(torch.int64) + _as_int64(stream * _GOLDEN))
    for counter in counters:
        c = torch.as_tensor(counter, dtype=torch.int64, device=seeds.device)
        h = _mix64(h ^ _mix64(c + _GOLDEN))  # c + _GOLDEN wraps in int64 arithmetic, as intended
    return (_shr(h, 11) & _MASK53).to(torch.float64) * (1.0 / (1 << 53))


def mh_uniforms(seeds: torch.Tensor, n_iter: int, length: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every uniform that ``n_iter`` MH iterations of a chain can use, for each of G seeds at once:
    ``uniform(seeds, STREAM_CUT, m)``, ``uniform(seeds, STREAM_ACCEPT, m)`` and
    ``uniform(seeds, STREAM_PROPOSAL_TOKEN, m, p)``, the same values, with the hash stages that the three
    share computed once.

    Returns:
        ``[G, n_iter]`` cut uniforms, ``[G, n_iter]`` acceptance uniforms, ``[G, n_iter, length]`` token uniforms.
    """
    streams, iterations, positions = _mh_keys(n_iter, length, seeds.device)
    h = _mix64(seeds.to(torch.int64).unsqueeze(1) + streams)  # [G, 3]
    h = _mix64(h.unsqueeze(2) ^ iterations)  # [G, 3, n_iter]
    token = _mix64(h[:, 2].unsqueeze(2) ^ positions)  # [G, n_iter, L]
    unit = (_shr(torch.cat([h[:, :2].reshape(-1), token.reshape(-1)]), 11) & _MASK53).to(torch.float64) * (1.0 / (1 << 53))
    g = seeds.numel()
    cuts_and_accepts = unit[: 2 * g * n_iter].view(g, 2, n_iter)
    return cuts_and_accepts[:, 0], cuts_and_accepts[:, 1], unit[2 * g * n_iter :].view(g, n_iter, length)


@functools.lru_cache(maxsize=32)
def _mh_keys(n_iter: int, length: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The seed-independent parts of ``mh_uniforms``' hashes: the three streams' offsets ``[3]`` and the
    mixed counters of the iterations ``[n_iter]`` and token positions ``[length]``."""
    streams = torch.tensor([_as_int64(k * _GOLDEN) for k in (STREAM_CUT, STREAM_ACCEPT, STREAM_PROPOSAL_TOKEN)], device=device)
    counters = (_mix64(torch.arange(n, device=device) + _GOLDEN) for n in (n_iter, length))
    return streams, *counters


def draw_seeds(batch_size: int, generator: torch.Generator | None, device: torch.device | str = "cpu") -> torch.Tensor:
    """``[batch_size]`` int64 seeds in [0, 2**62) from ``generator`` (torch's default generator if None)."""
    seeds = torch.randint(0, 1 << 62, (batch_size,), generator=generator, dtype=torch.int64)
    return seeds.to(device)


def sample_categorical(log_probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF sampling: ``[R, V]`` log-probs (any normalisation) and ``[R]`` uniforms -> ``[R]`` int64."""
    probs = torch.softmax(log_probs.to(torch.float64), dim=-1)
    cdf = probs.cumsum(dim=-1)
    index = torch.searchsorted(cdf, (u * cdf[:, -1]).unsqueeze(-1), right=True).squeeze(-1)
    return index.clamp_(max=log_probs.shape[-1] - 1)
