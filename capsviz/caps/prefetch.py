"""Pre-fetching MH: which proposals one batched pass draws, as a *proposal tree* per chain.

MH is sequential, yet the next K iterations' proposals can be drawn in one batched pass:
every draw is keyed by its iteration (``capsviz.caps.rng``), so iteration j's proposal from a given chunk
is the same whenever it is drawn. A pass grows a *proposal tree* per chain: the root is the current chunk;
a node proposed at iteration j has children for iterations j+1, j+2, ... (the proposals the chain would
draw if that node were accepted). A walk through the tree in iteration order then
replays the exact chain: at each iteration it looks up the child of the current node, accepts or not,
and moves only when a proposal is accepted *and* differs from the current chunk (an accepted identical
chunk changes nothing, so later proposals from it stay valid). When the walk reaches a node without the
needed child, the next pass starts from there. Which nodes a tree holds changes only the speed: by
default, the ones the chain most likely needs (``likely_tree``); a full tree of depth K covers K
iterations whatever they accept.

A pass makes one model call per token position from the smallest cut on, so it costs at most L - 1
calls, whatever the tree. Only rows with a new prefix run the model: each proposal from its cut on,
which joins the batch at its cut as a fork of the row whose prefix it shares (with a model that can
``graft``, straight from the current chunk's cache when that is the row; without it, the roots re-run
in every pass to hold that cache). Before its cut a row replays that row's tokens and log-probs, so the
chain does not depend on how it was batched.
Nodes of one iteration whose prefixes come from the same rows propose the same chunk (an earlier move
whose cut is after this iteration's, or that a later move overwrote, does not reach its prefix): the
first is computed and the others replay it (``capsviz.caps.mh._replay_sources``).

The row-budget constants below trade a model call's fixed cost against its per-row compute; their values
were chosen with ``capsviz bench decoder`` (which prints the model calls and ratios they give).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from capsviz.caps.config import CapsConfig


@dataclass(frozen=True)
class ProposalTree:
    """The shape of one chain's pre-fetch tree (the same for every chain). Node 0 is the root."""

    parent: torch.Tensor
    """``[W]`` int64 parent node (the root is its own parent)."""
    offset: torch.Tensor
    """``[W]`` int64 iteration offset k of the node's proposal within the pass (-1 for the root)."""
    child: torch.Tensor
    """``[W, K]`` int64: the node proposed at offset k from this node, or -1 (beyond the depth)."""
    deep_levels: tuple[torch.Tensor, ...]
    """Node indices at depth 2, 3, ...: rows whose parent is itself a proposal, in dependency order."""
    depth: torch.Tensor
    """``[W]`` int64 moves from the root to the node's parent, plus 1 (the root: 0; its children: 1)."""

    @property
    def width(self) -> int:
        return int(self.parent.numel())


def _tree_of(span: int, nodes: list[tuple[int, int]]) -> ProposalTree:
    """The tree of the given proposal nodes. Node ``(k, moved)`` is iteration k's proposal from the chunk
    the chain holds after moving at exactly the iterations in the bit mask ``moved`` (all < k). Every
    node's parent, ``(highest bit of moved, moved without it)`` or the root, must be in ``nodes``."""
    nodes = sorted(nodes, key=lambda n: (n[1].bit_count(), n[0], n[1]))  # parents before children
    index = {node: i + 1 for i, node in enumerate(nodes)}
    parent, offset, level = [0], [-1], [0]
    child = [[-1] * span for _ in range(len(nodes) + 1)]
    for k, moved in nodes:
        last = moved.bit_length() - 1
        holder = 0 if moved == 0 else index[(last, moved & ~(1 << last))]
        parent.append(holder)
        offset.append(k)
        level.append(moved.bit_count() + 1)
        child[holder][k] = index[(k, moved)]
    levels = torch.tensor(level)
    deep = tuple((levels == d).nonzero().squeeze(1) for d in range(2, int(levels.max()) + 1) if bool((levels == d).any()))
    return ProposalTree(torch.tensor(parent), torch.tensor(offset), torch.tensor(child), deep, levels)


@functools.lru_cache(maxsize=64)
def proposal_tree(span: int, depth: int) -> ProposalTree:
    """Tree of the proposals for K = ``span`` iterations, down to ``depth`` moves."""
    return _tree_of(span, [(k, m) for k in range(span) for m in range(1 << k) if m.bit_count() < depth])


@functools.lru_cache(maxsize=64)
def likely_tree(span: int, rows: int, move_rate: float) -> ProposalTree:
    """The ``rows``-node tree (root included) of the proposals a chain most likely needs in its next
    ``span`` iterations, if it moves at each iteration with probability ``move_rate``: node ``(k, moved)``
    is needed with probability ``move_rate**|moved| * (1 - move_rate)**(k - |moved|)``. A node's parent
    is strictly more likely than the node, so the most likely nodes form a tree."""

    def likelihood(node: tuple[int, int]) -> float:
        k, moved = node
        return move_rate ** moved.bit_count() * (1.0 - move_rate) ** (k - moved.bit_count())

    candidates = [(k, m) for k in range(span) for m in range(1 << k)]
    candidates.sort(key=lambda n: (-likelihood(n), n[0], n[1]))
    return _tree_of(span, candidates[: rows - 1])


ROWS_PER_CHAIN = 32
"""Most tree rows (root included) per chain. A few chains are latency-bound (a call's fixed cost is that of
many rows), so a tree big enough for one pass wins, all the more as duplicate proposals are computed once."""
ROWS_AT_ONE_CHAIN = 56
"""The row budget of a chain is ``ROWS_AT_ONE_CHAIN / sqrt(chains)``, within ``MIN_ROWS_PER_CHAIN`` and
``ROWS_PER_CHAIN``: a call's cost is mostly overhead for a few rows and mostly compute for many, which unused
tree rows waste."""
MIN_ROWS_PER_CHAIN = 4
"""The smallest tree a chain gets, however many chains run."""
MOVE_RATE = 0.6
"""Prior probability that an MH iteration moves the chain, which shapes the automatic pre-fetch tree. It is
below the rate at which chains really move because nodes that assume fewer moves are often duplicates, which
cost nothing; the bench's call and row counts are the measure."""


def _rows_per_chain(chains: int) -> int:
    """Row budget of one chain's tree: big trees for a few chains (latency: small calls cost their
    overhead, whatever their rows), small ones for many (throughput: rows are real compute)."""
    return max(MIN_ROWS_PER_CHAIN, min(ROWS_PER_CHAIN, int(ROWS_AT_ONE_CHAIN / math.sqrt(max(chains, 1)))))


MAX_SPAN = 8
"""Most MH iterations one automatic pass pre-fetches."""


def prefetch_tree(config: CapsConfig, chains: int, *, from_root_only: bool = False) -> ProposalTree:
    """The pre-fetch tree for ``chains`` gated chains.

    Automatic (``prefetch`` and ``prefetch_depth`` None): the ``_rows_per_chain`` most likely nodes of
    the next ``min(n_mcmc, MAX_SPAN)`` iterations (``likely_tree``). A set ``prefetch`` K keeps its K, with
    ``prefetch_depth`` moves or the deepest full tree that fits the row budget. ``from_root_only`` (chunks of
    variable length, whose cut depends on the chunk a proposal is drawn from): K proposals from the root alone."""
    budget = _rows_per_chain(chains)
    if from_root_only:  # every proposal drawn from the current chunk (a depth-1 tree), which the pass already knows
        span = config.prefetch if config.prefetch is not None else max(1, min(config.n_mcmc, MAX_SPAN, budget - 1))
        return proposal_tree(span, 1)
    if config.prefetch is None and config.prefetch_depth is None:
        return likely_tree(max(1, min(config.n_mcmc, MAX_SPAN)), budget, MOVE_RATE)
    span = config.prefetch if config.prefetch is not None else max(1, min(config.n_mcmc, budget.bit_length() - 1))
    if config.prefetch_depth is not None:
        return proposal_tree(span, min(config.prefetch_depth, span))
    depth = 1
    while depth < span and proposal_tree(span, depth + 1).width <= budget:
        depth += 1
    return proposal_tree(span, depth)
