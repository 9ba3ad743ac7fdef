"""System 2 of CAPS: exact Metropolis-Hastings on the power distribution ``p(tau)^alpha``.

One MH step from chunk x: draw a cut c (state-independent distribution over [0, L)), keep ``x[:c]``,
resample the suffix at the proposal temperature T (default 1/alpha) to get x', accept with
``min(1, exp(alpha * (log p(x'[c:]) - log p(x[c:])) + log q(x[c:] | x[:c]) - log q(x'[c:] | x[:c])))``.
The reverse proposal probability uses x's own conditionals under the shared prefix.

The pass itself (one model call per token position, rows forked at their cut, duplicates replayed) is
here; which proposals a pass draws, the *proposal tree*, is ``capsviz.caps.prefetch``. The same chain,
one proposal at a time and with none of this, is ``capsviz.caps.reference.reference_mh``: the tests hold
the two to identical decisions.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import torch

from capsviz.caps import rng
from capsviz.caps._buffers import CallCounter, System2Result
from capsviz.caps.config import CapsConfig
from capsviz.caps.decision import System2Trace
from capsviz.caps.model import PrefixInterface, check_finite, check_logits, grafting
from capsviz.caps.prefetch import ProposalTree, prefetch_tree
from capsviz.caps.stopping import chunk_lengths, stop_token_of


def acceptance_log_ratio(alpha: float, logp_new: torch.Tensor, logp_old: torch.Tensor, logq_fwd: torch.Tensor, logq_rev: torch.Tensor) -> torch.Tensor:
    """log of the Metropolis-Hastings ratio for the target ``p(tau)^alpha``:
    ``alpha * (log p(new suffix) - log p(old suffix)) + log q(old | new) - log q(new | old)``.
    The shared prefix and the (state-independent) cut probability cancel."""
    return alpha * (logp_new - logp_old) + logq_rev - logq_fwd


def cut_log_prob(cut_cdf: torch.Tensor, cut: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """log P(cut | the current chunk holds ``lengths`` tokens) for a variable-length chunk: the cut
    distribution restricted to [0, length) and renormalised. ``cut_cdf`` ``[L]`` float64 cumulative;
    ``cut``, ``lengths`` ``[R]`` int64 (``cut < lengths``). Returns ``[R]`` float64."""
    below = torch.where(cut > 0, cut_cdf[(cut - 1).clamp(min=0)], 0.0)
    return (cut_cdf[cut] - below).log() - cut_cdf[lengths - 1].log()


def metropolis_hastings(
    iface: PrefixInterface,
    state: Any,
    chunk: torch.Tensor | None,
    base_lp: torch.Tensor,
    seeds: torch.Tensor,
    config: CapsConfig,
    where: str,
    calls: CallCounter,
    *,
    decode_greedy: bool = False,
) -> System2Result:
    """``config.n_mcmc`` MH steps on ``p(tau)^alpha`` for G chains started at their greedy chunks.

    Args:
        state: cache state of the G current chunks, prefix length L - 1 (with ``decode_greedy``: the
            state of ``start``, prefix length 0).
        chunk: ``[G, L]`` int64 current chunks (the greedy warm start); None with ``decode_greedy``.
        base_lp: ``[G, L, V]`` float64 base log-probs at each position given the chunk's prefix (with
            ``decode_greedy``, only position 0 is read: the log-probs of ``start``'s logits).
        seeds: ``[G]`` int64 per-chain seeds.
        decode_greedy: the greedy chunks are not decoded yet. The first pass decodes them (System 1) in
            the same model calls as its proposals, which is possible when every item's gate is known to
            fire before System 1 (gate ``always``). The chain is the same as after a separate System 1:
            a proposal only reads the greedy prefix before its cut, which the pass has decoded by then.
            ``System2Result.greedy`` and ``.greedy_lp`` then hold System 1's output.
    """
    chains, length, vocab = base_lp.shape
    device = base_lp.device
    n_iter, alpha, temp = config.n_mcmc, config.alpha, config.temperature
    cut_cdf, positions = _cut_cdf(config.cut_probs, length, device), _positions(length, device)

    if chunk is None:  # decode_greedy: filled by the first pass
        chunk = torch.zeros((chains, length), dtype=torch.int64, device=device)
    chunk, base_lp = chunk.clone(), base_lp.clone()
    # Per-token base and proposal log-probs of the current chunks; the warm start's come from its logits.
    lp_tok = base_lp.gather(-1, chunk.unsqueeze(-1)).squeeze(-1)  # [G, L]
    lq_tok = torch.log_softmax(base_lp / temp, dim=-1).gather(-1, chunk.unsqueeze(-1)).squeeze(-1)
    greedy = greedy_lp = None
    first_pass_end = 0.0
    trace = System2Trace.empty(n_iter, chains, length, device)
    done = torch.zeros(chains, dtype=torch.int64, device=device)  # iterations consumed per chain
    active = torch.arange(chains, device=device)  # chains still running, in the row order of `state`

    u_cut_all, u_accept_all, u_token_all = rng.mh_uniforms(seeds, n_iter, length)  # [G, N], [G, N], [G, N, L]
    grafter = grafting(iface)
    stop = stop_token_of(iface)

    while active.numel() > 0:
        n_active = active.numel()
        # The tree fits the chains still running: the last few get big trees and finish in fewer passes.
        tree = prefetch_tree(config, n_active, from_root_only=stop is not None)
        span, width = tree.child.shape[1], tree.width
        tree_parent, tree_offset, tree_child = (x.to(device) for x in (tree.parent, tree.offset, tree.child))
        local = torch.arange(n_active, device=device)
        base_row = local * width  # row of each chain's root
        # Rows [A * W]: row a * W + n is node n of active chain a.
        row_chain = active.repeat_interleave(width)
        row_node_offset = tree_offset.repeat(n_active)
        row_iter = done[row_chain] + row_node_offset
        is_proposal = (row_node_offset >= 0) & (row_iter < n_iter)
        key = (row_chain, row_iter.clamp(0, n_iter - 1))  # the draws of iteration row_iter (unused rows: any)
        if stop is None:
            row_cut = torch.searchsorted(cut_cdf, u_cut_all[key] * cut_cdf[-1], right=True).clamp_(max=length - 1)
        else:  # the cut falls within the current chunk (every proposal's parent is its root here)
            n_old = chunk_lengths(chunk[row_chain], stop)  # [R]
            row_cut = torch.minimum(torch.searchsorted(cut_cdf, u_cut_all[key] * cut_cdf[n_old - 1], right=True), n_old - 1)
        row_cut = torch.where(is_proposal, row_cut, length)  # the root and unused nodes only replay
        row_parent = (base_row.unsqueeze(1) + tree_parent.unsqueeze(0)).reshape(-1)
        u_token = u_token_all[key]  # [R, L]
        row_group = torch.where(is_proposal, row_chain * n_iter + row_iter, -1)  # (chain, iteration)
        source, duplicate = _replay_sources(row_cut, row_parent, row_group, base_row, tree, length)  # [R, L], [R]
        join_cut = torch.where(duplicate, length, row_cut)  # a duplicate never runs: it replays its twin
        row_root = base_row.repeat_interleave(width)

        # The model runs only where a row's prefix is new: on the rows that resample from p or earlier,
        # and, without ``graft`` or while decoding the greedy chunks, on the roots (they hold the current
        # chunks' cache). A row joins at its cut, forked from its holder, the row whose prefix it shares
        # (its source at p - 1); before that it replays. With ``graft``, a row whose holder is its root
        # forks straight from ``state``, the roots' own cache, which the model then need not run again.
        # The schedule is read once, on the host: rows in order of their cut (at one cut, those held by a
        # proposal first), joined[p] of them cut <= p, grafted[p] of those at p held by their root.
        decoding = decode_greedy and greedy is None  # this pass also decodes the greedy chunks
        root_free = grafter is not None and not decoding
        roots = base_row
        if root_free:
            at_join = source.gather(1, (join_cut - 1).clamp(0, length - 1).unsqueeze(1)).squeeze(1)
            from_root = (join_cut == 0) | (at_join == row_root)
            order = torch.argsort(join_cut * 2 + from_root, stable=True)
            counts = torch.stack([torch.bincount(join_cut, minlength=length + 1),
                                  torch.bincount(join_cut[from_root], minlength=length + 1)]).tolist()  # fmt: skip
            grafted = counts[1]
        else:
            order = torch.argsort(join_cut, stable=True)
            counts = [torch.bincount(join_cut, minlength=length + 1).tolist()]
        joined = [sum(counts[0][: p + 1]) for p in range(length + 1)]
        start = 0 if decoding else next(p for p in range(length) if joined[p] > 0)
        extending = joined[length - 2] if length > 1 else 0  # rows that ever run the model, roots aside
        state_order = order[:extending] if root_free else torch.cat([roots, order[:extending]])  # pass_state's rows
        n_base = 0 if root_free else n_active
        slot = torch.full((row_cut.numel(),), -1, dtype=torch.int64, device=device)  # row -> pass_state row
        slot[state_order] = torch.arange(state_order.numel(), device=device)
        pass_state = None if root_free else iface.fork(state, local, start)
        tokens = chunk[row_chain]  # [R, L]; the root rows hold the current chunks (replay)
        lp_rows = base_lp[row_chain]  # [R, L, V]
        drawn = torch.zeros(row_cut.numel(), dtype=torch.int64, device=device)
        fresh = torch.empty((row_cut.numel(), vocab), dtype=torch.float64, device=device)
        outputs = []
        for p in range(start, length):
            before, upto = (joined[p - 1] if p > 0 else 0), joined[p]
            if upto > before and p < length - 1:  # rows joining at p (at L - 1 nothing is extended)
                joining = order[before:upto]
                kept = torch.arange(n_base + before, device=device)
                if root_free and grafter is not None:
                    held = upto - before - grafted[p]  # the first `held` of them fork from a proposal
                    holder = source[joining[:held], p - 1]
                    pass_state = grafter.graft(pass_state, torch.cat([kept, slot[holder]]), state, row_root[joining[held:]] // width, p)
                else:
                    holder = source[joining, p - 1] if p > 0 else row_root[joining]
                    pass_state = iface.fork(pass_state, torch.cat([kept, slot[holder]]), p)
            if decoding:  # System 1: the root's token at p is its argmax (its log-probs at p are known)
                tokens[roots, p] = lp_rows[roots, p].argmax(-1)
            drawing = order[:upto]  # the rows with cut <= p draw their token at p
            drawn[drawing] = rng.sample_categorical(lp_rows[drawing, p] / temp, u_token[drawing, p])
            drawn[roots] = tokens[roots, p]
            # Row r's token at p is the one drawn by its nearest ancestor-or-self that resamples at p,
            # or its root's when none does (then source[r, p] is the root).
            tokens[:, p] = drawn[source[:, p]]
            if p < length - 1 and n_base + min(upto, extending) > 0:
                running = state_order[: n_base + min(upto, extending)]
                pass_state, logits = iface.extend(pass_state, tokens[running, p])
                calls.count += 1
                logits = check_logits(logits, running.numel(), vocab, where)
                outputs.append(logits)
                fresh[running] = torch.log_softmax(logits.to(torch.float64), dim=-1)
                if not decoding:  # a root replays its chunk's log-probs (so the chain is batch-independent)
                    fresh[roots] = lp_rows[roots, p + 1]
                # ... and its log-probs at p + 1 are that row's (identical prefix).
                lp_rows[:, p + 1] = fresh[source[:, p]]
        check_finite(outputs, where, calls.count - len(outputs))
        if decoding:
            greedy, greedy_lp = tokens[roots].clone(), lp_rows[roots].clone()
            first_pass_end = time.perf_counter()

        row_lp_tok = lp_rows.gather(-1, tokens.unsqueeze(-1)).squeeze(-1)  # [R, L]
        row_lq_tok = torch.log_softmax(lp_rows / temp, dim=-1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
        suffix = positions.unsqueeze(0) >= row_cut.unsqueeze(1)  # [R, L]
        zero = torch.zeros((), dtype=torch.float64, device=device)
        logp_new = torch.where(suffix, row_lp_tok, zero).sum(-1)
        logq_fwd = torch.where(suffix, row_lq_tok, zero).sum(-1)
        logp_old = torch.where(suffix, row_lp_tok[row_parent], zero).sum(-1)
        logq_rev = torch.where(suffix, row_lq_tok[row_parent], zero).sum(-1)  # the old chunk's own conditionals
        if stop is not None:  # the cut's own probability given each chunk's length: the Hastings term of the cut
            proposed = row_cut.clamp(max=length - 1)
            logq_fwd = logq_fwd + cut_log_prob(cut_cdf, proposed, n_old)
            logq_rev = logq_rev + cut_log_prob(cut_cdf, proposed, chunk_lengths(tokens, stop))
        log_ratio = acceptance_log_ratio(alpha, logp_new, logp_old, logq_fwd, logq_rev)
        accept_prob = log_ratio.clamp(max=0.0).exp()
        accepted = (u_accept_all[key].log() < log_ratio) & is_proposal
        moves = accepted & (tokens != tokens[row_parent]).any(-1)

        # Walk each chain's tree in iteration order: this is the MH chain.
        node = torch.zeros(n_active, dtype=torch.int64, device=device)
        walking = torch.ones(n_active, dtype=torch.bool, device=device)
        path_rows, state_rows, path_ok = [], [], []
        remaining = n_iter - done[active]
        for k in range(span):
            nxt = tree_child[node, k]
            walking = walking & (nxt >= 0) & (k < remaining)
            row = base_row + nxt.clamp(min=0)
            node = torch.where(walking & moves[row], nxt, node)
            path_rows.append(row)
            state_rows.append(base_row + node)
            path_ok.append(walking)
        ok = torch.stack(path_ok)  # [K, A]
        k_idx, a_idx = ok.nonzero(as_tuple=True)
        row = torch.stack(path_rows)[k_idx, a_idx]
        m, g = done[active][a_idx] + k_idx, active[a_idx]
        trace.cut[m, g] = row_cut[row]
        trace.proposal[m, g] = tokens[row]
        trace.logp_new[m, g] = logp_new[row]
        trace.logp_old[m, g] = logp_old[row]
        trace.logq_fwd[m, g] = logq_fwd[row]
        trace.logq_rev[m, g] = logq_rev[row]
        trace.accept_prob[m, g] = accept_prob[row]
        trace.accepted[m, g] = accepted[row]
        trace.chain[m, g] = tokens[torch.stack(state_rows)[k_idx, a_idx]]
        consumed = ok.sum(0)

        final_row = base_row + node
        chunk[active] = tokens[final_row]
        base_lp[active] = lp_rows[final_row]
        lp_tok[active] = row_lp_tok[final_row]
        lq_tok[active] = row_lq_tok[final_row]
        done[active] += consumed
        keep = (done[active] < n_iter).nonzero().squeeze(1)
        if keep.numel() > 0:  # a chunk's cache is that of its source at L - 2 (same first L - 1 tokens)
            holder = source[final_row[keep], length - 2] if length > 1 else row_root[final_row[keep]]
            if root_free and grafter is not None:  # chains whose holder is their root keep their cache from `state`: put them last
                by_root = torch.argsort((holder == row_root[final_row[keep]]).to(torch.int8), stable=True)
                keep, holder = keep[by_root], holder[by_root]
                held = int((slot[holder] >= 0).sum())
                state = grafter.graft(pass_state, slot[holder[:held]], state, row_root[holder[held:]] // width, length - 1)
            else:
                state = iface.fork(pass_state, slot[holder], length - 1)
        active = active[keep]

    return System2Result(chunk, lp_tok.sum(-1), trace, greedy, greedy_lp, first_pass_end)


@functools.lru_cache(maxsize=16)
def _cut_cdf(cut_probs: tuple[float, ...] | None, length: int, device: torch.device) -> torch.Tensor:
    """``[L]`` float64 cumulative cut distribution (uniform over [0, L) when ``cut_probs`` is None)."""
    probs = cut_probs if cut_probs is not None else (1.0 / length,) * length
    return torch.tensor(probs, dtype=torch.float64, device=device).cumsum(0)


@functools.lru_cache(maxsize=16)
def _positions(length: int, device: torch.device) -> torch.Tensor:
    """``[L]`` int64 token positions 0 .. L - 1 (read only)."""
    return torch.arange(length, device=device)


@functools.lru_cache(maxsize=16)
def _hash_weights(width: int, device: torch.device) -> torch.Tensor:
    """``[width]`` fixed odd int64 multipliers: ``(keys * w).sum(1)`` (wrapping) hashes rows of small ints."""
    generator = torch.Generator().manual_seed(0x5EED)
    return (torch.randint(-(2**62), 2**62, (width,), generator=generator, dtype=torch.int64) | 1).to(device)


def _replay_sources(
    row_cut: torch.Tensor,
    row_parent: torch.Tensor,
    row_group: torch.Tensor,
    base_row: torch.Tensor,
    tree: ProposalTree,
    length: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each row's tokens and log-probs come from, with identical proposals computed once.

    Returns ``source`` ``[R, L]`` int64: for row r and position p, the nearest ancestor-or-self of r that
    resamples at p (its cut <= p), or r's root when none does; and ``duplicate`` ``[R]`` bool. Two
    proposals of one iteration of one chain (``row_group``, -1 for rows that are not proposals) whose
    prefixes before the cut come from the same rows are the same proposal: same prefix, cut and
    uniforms. Often many tree nodes are (a later iteration with an early cut does not see the earlier
    moves after it). All but the first (the shallowest) are duplicates: their source is the first's,
    so they replay it and never run the model. Built level by level, parents first."""
    device = row_cut.device
    positions = _positions(length, device)
    rows = torch.arange(row_cut.numel(), device=device)
    roots = base_row.repeat_interleave(tree.width)
    row_depth = tree.depth.to(device).repeat(base_row.numel())
    # depth <= 1: a node resamples itself from its cut on and replays the root before it
    source = torch.where(row_cut.unsqueeze(1) <= positions, rows.unsqueeze(1), roots.unsqueeze(1))
    duplicate = torch.zeros(row_cut.numel(), dtype=torch.bool, device=device)
    for depth, level in enumerate(tree.deep_levels, start=2):
        level_rows = (base_row.unsqueeze(1) + level.to(device).unsqueeze(0)).reshape(-1)
        own = row_cut[level_rows].unsqueeze(1) <= positions
        source[level_rows] = torch.where(own, level_rows.unsqueeze(1), source[row_parent[level_rows]])
        # this level's proposals against every proposal so far: same group and same prefix sources,
        # found through a 64-bit hash of both (one 1-D unique) and then checked, so a collision only
        # leaves two proposals computed apart
        candidates = ((row_depth <= depth) & (row_group >= 0)).nonzero().squeeze(1)
        prefix = torch.where(row_cut[candidates].unsqueeze(1) <= positions, -1, source[candidates])
        keys = torch.cat([row_group[candidates].unsqueeze(1), prefix], dim=1)  # [C, 1 + L]
        _, twin_of = torch.unique((keys * _hash_weights(length + 1, device)).sum(1), return_inverse=True)
        first = torch.full((int(twin_of.max()) + 1,), row_cut.numel(), dtype=torch.int64, device=device)
        first = first.scatter_reduce(0, twin_of, candidates, reduce="amin")[twin_of]  # shallowest twin (lowest row)
        slot_of = torch.empty(row_cut.numel(), dtype=torch.int64, device=device)
        slot_of[candidates] = torch.arange(candidates.numel(), device=device)
        twins = (first != candidates) & (keys[slot_of[first]] == keys).all(1)
        source[candidates[twins]] = source[first[twins]]
        duplicate[candidates[twins]] = True
    return source, duplicate
