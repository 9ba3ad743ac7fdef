"""``score_chunk``: the base model's view of given chunks (e.g. the one a robot executed)."""

from __future__ import annotations

import torch

from capsviz.caps.errors import CapsInputError
from capsviz.caps.gate import token_entropy
from capsviz.caps.model import Context, TokenModel, check_finite, check_logits, prefix_interface


def score_chunk(model: TokenModel, context: Context, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token log-probs and entropies of ``tokens`` under the model, by teacher forcing.

    Args:
        tokens: ``[B, L]`` int64 chunks, each token in [0, vocab_size).

    Returns:
        ``([B, L] float64 log p(token_t | tokens_<t), [B, L] float64 entropy (nats) at each position)``.
    """
    iface = prefix_interface(model, use_cache=True)
    vocab, length = model.vocab_size, model.chunk_len
    tokens = torch.as_tensor(tokens)
    if tokens.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8) or tokens.ndim != 2 or tokens.shape[1] != length:
        raise CapsInputError(f"score_chunk tokens must be an integer tensor [B, {length}] (got {tokens.dtype} {tuple(tokens.shape)})")
    if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= vocab):
        raise CapsInputError(f"score_chunk tokens out of range: values span [{int(tokens.min())}, {int(tokens.max())}], vocab_size is {vocab}")
    where = f"{type(model).__name__} (score_chunk)"
    state, logits = iface.start(context)
    batch = tokens.shape[0]
    logp = torch.empty((batch, length), dtype=torch.float64, device=tokens.device)
    entropy = torch.empty_like(logp)
    outputs = []
    for t in range(length):
        logits = check_logits(logits, batch, vocab, where)
        outputs.append(logits)
        lp = torch.log_softmax(logits.to(torch.float64), -1)
        logp[:, t] = lp.gather(-1, tokens[:, t : t + 1].to(torch.int64).to(lp.device)).squeeze(-1)
        entropy[:, t] = token_entropy(lp)
        if t < length - 1:
            state, logits = iface.extend(state, tokens[:, t].to(torch.int64))
    check_finite(outputs, where)
    return logp, entropy
