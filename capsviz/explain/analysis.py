"""``explain_episode``: the value of the recorded decisions of an episode, measured by branching, and its
pivotal window.

**Locating** (a scan of the success profile): own(K), the success probability from the recorded state s_K
under the policy's own sampling (S branches at temperature 1 from K to the episode's end), is estimated at
every chunk K, all T x S branches stepped together; own after the last chunk is the recorded outcome. The
**located chunk** is the one across which own dropped most (own(K) - own(K + 1), the latest on a tie). A scan
has no search misses: a bisection on own (what capsviz did before) assumes own falls monotonically and loses
a drop that a later rise hides (on [0.5, 0.5, 0, 0.4, ...] it follows the later fall); here the only error is
the estimates' own noise (each own(K) from S branches). The cost is T x S branches instead of
(1 + log2 T) x S, in one batch, so it grows with the episode's steps rather than with the number of probes.

**Valued chunks**: the located chunk and the chunks of the next largest drops (``VALUED_DROPS`` in all).

**Valuing** (at every valued chunk K, all batched together, each branch to the episode's end):

- **method**: S branches under the recorded method with fresh decoder seeds (when that method is random;
  for a deterministic one it is the executed chunk's value);
- the **executed** chunk, then the recorded method (once when that is deterministic, else S times);
- the alternatives at K, each followed by the recorded method: the **greedy** chunk and every distinct
  recorded System-2 **proposal** (R times each), **S chunks sampled** from the policy at temperature 1,
  and **System 2 forced**: S decisions of the recorded settings with the gate forced open (for a greedy or sampled
  recording: ``caps_always`` with its alpha and N).

The value of an alternative is its branches' success fraction (a Wilson 95 % interval with it). When the
recorded method is deterministic each sampled chunk is an alternative of its own (its value is exact);
otherwise the sampled chunks are pooled into one ("a chunk sampled at T = 1"), so that one lucky branch
does not count as a better chunk. System 2 forced is pooled always.

**Regret** at K, two of them: the **best-of-S regret**, the best alternative's value minus the executed
chunk's (0 when none is better), grows with S (with a deterministic continuation each sampled chunk is worth
exactly 0 or 1, so one success among S gives 1); the **expected regret**, the mean value of the chunks sampled
from the policy at K (each followed by the recorded method) minus the executed chunk's, is what deciding
differently at K gains on average, and does not grow with S. The **pivotal window** is the valued chunk of
largest expected regret; among ties, the located chunk, then the one across which own dropped most, then the
latest. No pivotal window when no valued chunk has a positive expected regret. ``Explanation.profile`` holds
own at every chunk; ``Explanation.chunks`` the valued ones.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from capsviz.caps import CapsConfig, preset
from capsviz.explain.estimate import Estimate
from capsviz.replay.branch import Branch, branch_key, greedy_chunk, proposal_chunk, run_branches
from capsviz.replay.recorded import Recorded
from capsviz.runtime.events import ChunkDecided
from capsviz.runtime.loop import chunk_seed, decision_events


@dataclass(frozen=True)
class Option:
    """One decision that could have been executed at a chunk, and its value."""

    label: str
    """``executed``, ``greedy``, ``proposal I``, ``sample I``, ``sampled chunk (T=1)`` or ``System 2 forced``."""
    value: Estimate
    """Success of its branches (executed there, then the recorded method)."""
    logp: float | None = None
    """Base log-probability (T = 1, natural log) of the chunk at that state; None for a pooled option."""


@dataclass(frozen=True)
class ChunkValue:
    """What branching found at one chunk."""

    chunk: int
    step: int
    gate_value: float
    gamma: float
    gate_fired: bool
    """Whether System 2 ran there in the recording."""
    own: Estimate
    """Success from this state on under the policy's own sampling."""
    method: Estimate
    """Success from this state on under the recorded method (this chunk decided again with fresh seeds)."""
    executed: Option
    options: list[Option]
    """The alternatives: greedy, proposals, sampled chunks, System 2 forced."""
    system2: Estimate
    """System 2 forced at this chunk (also among ``options``)."""
    executed_rank: int
    """Rank of the executed chunk's log-probability among the distinct candidate chunks (1 = most likely)."""
    candidates: int
    """Distinct candidate chunks ranked (executed, greedy, proposals, samples)."""
    expected: Estimate
    """Success of the chunks sampled from the policy here (T = 1), each followed by the recorded method, pooled."""

    @property
    def best(self) -> Option:
        """The alternative of highest value (the executed chunk when none has a value)."""
        valued = [o for o in self.options if o.value.trials]
        return max(valued, key=lambda o: o.value.p) if valued else self.executed

    @property
    def regret(self) -> float:
        """Best-of-S regret: best alternative's success probability minus the executed chunk's, at least 0."""
        return max(0.0, self.best.value.p - self.executed.value.p)

    @property
    def expected_regret(self) -> float:
        """Mean value of a sampled alternative minus the executed chunk's (negative: the executed chunk was better)."""
        return self.expected.p - self.executed.value.p


@dataclass
class Explanation:
    """``explain_episode``'s answer for one recording."""

    source: str
    recording_id: str
    task: str
    seed: int
    method: str
    success: bool | None
    steps: int
    samples: int
    repeats: int
    """Branches per greedy chunk and per proposal (1 when the recorded method is deterministic)."""
    deterministic: bool
    """The recorded method draws nothing at random (greedy): one branch gives an exact value."""
    system2_method: str
    """What "System 2 forced" ran: the recorded settings with the gate open, or ``caps_always``."""
    chunks: list[ChunkValue] = field(default_factory=list)
    """The valued chunks, in chunk order."""
    profile: list[tuple[int, int, Estimate]] = field(default_factory=list)
    """``(chunk, step, own)`` at every chunk the episode decided: the success profile the chunks were located on."""
    pivotal: int | None = None
    """Index into ``chunks`` of the pivotal window (None: no decision lost anything)."""
    branches: int = 0
    """Branches run in all (under a deterministic method, equal chunks at one chunk index run once)."""
    seconds: float = 0.0
    total_chunks: int = 0
    """Chunks the episode decided (``profile`` holds own at each; ``chunks`` the valued ones)."""
    located: int | None = None
    """Index into ``chunks`` of the located chunk, across which own dropped most (None without chunks)."""

    @property
    def pivotal_chunk(self) -> ChunkValue | None:
        return None if self.pivotal is None else self.chunks[self.pivotal]


def explain_episode(
    rec: Recorded,
    policy,  # TokenPolicy (or any policy with its decide / action_tokenizer / context_from_batch)
    *,
    samples: int = 32,
    batch_size: int = 512,
    progress: Callable[[str], None] | None = None,
) -> Explanation:
    """Scan own success at every chunk of ``rec``, value the chunks of the largest drops (the module docstring);
    name its pivotal window. ``progress`` hears one line per phase."""
    start = time.perf_counter()
    method, config = rec.config_at(0)
    deterministic = config.method == "greedy" or config.gate == "never"
    repeats = 1 if deterministic else max(1, samples // 4)
    forced, forced_name = _system2_config(method, config)
    recorded = [c for c in rec.chunks if c.step < rec.trace.n_steps]
    success = None if rec.trace.ended is None else rec.trace.ended.success
    say = progress or (lambda _: None)
    pool: list = []  # environments shared by every batch of branches

    say(f"own success at each of {len(recorded)} chunks: {len(recorded) * samples} branches under sampling")
    scan = [Branch(c.chunk, None, branch_key(rec.seed, c.chunk, i, "own"), "own") for c in recorded for i in range(samples)]
    scanned = run_branches(rec, policy, preset("sample"), scan, method="sample", batch_size=batch_size, pool=pool) if scan else []
    own = [_estimate([int(bool(e.success)) for e in scanned[pos * samples : (pos + 1) * samples]])  # no success signal: a failure
           for pos in range(len(recorded))]  # fmt: skip
    drops = _drops([o.p for o in own], float(bool(success)))
    located = _largest(drops, 1)[0] if drops else None
    positions = sorted(_largest(drops, VALUED_DROPS))
    chunks = [recorded[pos] for pos in positions]
    states = np.stack([rec.trace.steps[c.step].state for c in chunks]) if chunks else np.zeros((0, 0))  # [P, S] observations

    say(f"deciding {len(chunks)} x {samples} sampled and System-2 chunks")
    sampled = _decide_at(policy, rec, chunks, states, preset("sample"), samples, "sample", batch_size)
    system2 = _decide_at(policy, rec, chunks, states, forced, samples, "system2", batch_size)

    plan: list[tuple[int, str, int]] = []  # per branch of the recorded method: (probe index, option, index)
    branches: list[Branch] = []

    def add(pos: int, option: str, first: ChunkDecided | None, count: int, index: int = 0) -> None:
        c = chunks[pos]
        for i in range(count):
            branches.append(Branch(c.chunk, first, branch_key(rec.seed, c.chunk, i, f"{option}/{index}"), option))
            plan.append((pos, option, index))

    distinct: list[dict[str, tuple[np.ndarray, ChunkDecided]]] = []
    for pos, c in enumerate(chunks):
        add(pos, "executed", c, 1 if deterministic else samples)
        if not deterministic:
            add(pos, "method", None, samples)
        found = _distinct_alternatives(c)
        distinct.append(found)
        for label, (_, first) in found.items():
            add(pos, label, first, repeats)
        for i in range(samples):
            add(pos, "sample", sampled[pos][i], 1, i)
            add(pos, "system2", system2[pos][i], 1, i)
    unique, where = _unique_branches(branches, deterministic)
    say(f"running {len(unique)} branches under {method} at {len(chunks)} valued chunks ({len(branches)} before merging equal ones)")
    ended = run_branches(rec, policy, config, unique, method=method, batch_size=batch_size, pool=pool) if unique else []
    ended = [ended[k] for k in where]

    wins: dict[tuple[int, str, int], list[int]] = {}
    for key, e in zip(plan, ended, strict=True):
        wins.setdefault(key, []).append(int(bool(e.success)))
    logps = _chunk_log_probs(policy, rec, chunks, states, distinct, sampled)

    out = Explanation(str(rec.path), rec.trace.recording_id, rec.task, rec.seed, method, success, rec.trace.n_steps,
                      samples, repeats, deterministic, forced_name, branches=len(unique) + len(scan),
                      total_chunks=len(recorded), profile=[(c.chunk, c.step, o) for c, o in zip(recorded, own, strict=True)])  # fmt: skip
    for pos, c in enumerate(chunks):
        est = lambda option, index=0: _estimate(wins.get((pos, option, index), []))  # noqa: E731
        executed = Option("executed", est("executed"), logps[pos].of["executed"])
        options = [Option(label, est(label), logps[pos].of[label]) for label in distinct[pos]]
        sample_values = [est("sample", i) for i in range(samples)]
        sampled_value = _pool(sample_values)
        if deterministic:
            options += [Option(f"sample {i}", v, logps[pos].of[f"sample {i}"]) for i, v in enumerate(sample_values)]
        else:
            options.append(Option("sampled chunk (T=1)", sampled_value))
        forced_value = _pool([est("system2", i) for i in range(samples)])
        options.append(Option("System 2 forced", forced_value))
        method_value = executed.value if deterministic else est("method")
        ranked = sorted({round(v, 9) for v in logps[pos].distinct}, reverse=True)
        rank = 1 + sum(v > round(logps[pos].of["executed"], 9) for v in ranked)
        out.chunks.append(ChunkValue(c.chunk, c.step, c.gate_value, c.gamma, c.gate_fired, own[positions[pos]], method_value,
                                     executed, options, forced_value, rank, len(ranked), sampled_value))  # fmt: skip
    out.located = None if located is None else positions.index(located)
    out.pivotal = pivotal_window(out.chunks, [drops[pos] for pos in positions], located=out.located)
    out.seconds = time.perf_counter() - start
    return out


VALUED_DROPS = 3
"""Chunks valued with alternatives: the located chunk and those of the next largest drops of own."""


def locate_drop(profile: Sequence[float], *, outcome: float) -> int | None:
    """The chunk across which the success profile dropped most: ``profile[K]`` estimates the success
    probability at chunk K, ``outcome`` is its value after the last chunk (the recorded outcome). The latest
    chunk on a tie; a NaN never wins; None without chunks."""
    drops = _drops(profile, outcome)
    return _largest(drops, 1)[0] if drops else None


def largest_drops(profile: Sequence[float], *, outcome: float, count: int) -> list[int]:
    """The ``count`` chunks of largest drop (``locate_drop``'s first), in chunk order."""
    return sorted(_largest(_drops(profile, outcome), count))


def _drops(profile: Sequence[float], outcome: float) -> list[float]:
    """own(K) - own(K + 1) at every chunk K, own after the last chunk being ``outcome``."""
    after = list(profile[1:]) + [outcome]
    return [_drop(before, a) for before, a in zip(profile, after)]


def _largest(drops: list[float], count: int) -> list[int]:
    """The chunks of the ``count`` largest drops, largest first (the later chunk on a tie)."""
    return sorted(range(len(drops)), key=lambda k: (drops[k], k), reverse=True)[:count]


def _drop(before: float, after: float) -> float:
    return -math.inf if math.isnan(before) or math.isnan(after) else before - after


def pivotal_window(chunks: list[ChunkValue], drops: Sequence[float], *, located: int | None = None) -> int | None:
    """Index of the pivotal window among ``chunks`` (the valued chunks, in order; the module docstring's rule),
    None without a positive expected regret. ``drops``: own's drop across each; ``located``: index of the
    located chunk, first among ties."""
    regrets = [c.expected_regret for c in chunks]
    if not regrets or not any(r > 0 for r in regrets):
        return None
    top = max(r for r in regrets if not math.isnan(r))
    tied = [i for i, r in enumerate(regrets) if r >= top - 1e-12]
    return max(tied, key=lambda i: (i == located, drops[i], i))


def _unique_branches(branches: list[Branch], deterministic: bool) -> tuple[list[Branch], list[int]]:
    """The branches to run and, per branch, the index of the one whose outcome it shares: under a deterministic
    method a branch's outcome is a function of its chunk and the tokens executed there, so equal ones run once."""
    if not deterministic:
        return branches, list(range(len(branches)))
    index: dict[tuple[int, bytes], int] = {}
    unique: list[Branch] = []
    where: list[int] = []
    for b in branches:
        if b.first is None:
            where.append(len(unique))
            unique.append(b)
            continue
        key = (b.chunk, b.first.tokens.tobytes())
        if key not in index:
            index[key] = len(unique)
            unique.append(b)
        where.append(index[key])
    return unique, where


def _system2_config(method: str, config: CapsConfig) -> tuple[CapsConfig, str]:
    """System 2 forced: the recorded settings with the gate open; a greedy or sampled recording has no
    System 2, so ``caps_always`` with its alpha and N."""
    if config.method in ("greedy", "sample"):
        return preset("caps_always", alpha=config.alpha, n_mcmc=max(config.n_mcmc, 1)), "caps_always"
    return config.with_(gate="always"), f"{method} with the gate forced open"


def _decide_at(policy, rec: Recorded, chunks: list[ChunkDecided], states: np.ndarray, config: CapsConfig, samples: int, salt: str, batch_size: int) -> list[list[ChunkDecided]]:
    """Per chunk, ``samples`` decisions of ``config`` at its recorded observation, seeded per branch."""
    rows = [(pos, i) for pos in range(len(chunks)) for i in range(samples)]
    out: list[list[ChunkDecided]] = [[] for _ in chunks]
    instruction = rec.trace.started.instruction
    for start in range(0, len(rows), batch_size):
        part = rows[start : start + batch_size]
        seeds = [chunk_seed(branch_key(rec.seed, chunks[pos].chunk, i, f"{salt}-decision"), chunks[pos].chunk) for pos, i in part]
        batch = {"observation.state": torch.as_tensor(states[[pos for pos, _ in part]]), "task": [instruction] * len(part)}
        decision = policy.decide(batch, config, seeds=torch.tensor(seeds, dtype=torch.int64))
        for (pos, _), event in zip(part, decision_events(policy, decision, config, episode=0, step=0, chunk=0, seeds=seeds)):
            out[pos].append(event)
    return out


def _distinct_alternatives(c: ChunkDecided) -> dict[str, tuple[np.ndarray, ChunkDecided]]:
    """The greedy chunk and the recorded proposals that differ from the executed chunk and from each other."""
    seen = {c.tokens.tobytes()}
    out: dict[str, tuple[np.ndarray, ChunkDecided]] = {}
    for label, tokens, make in [("greedy", c.greedy_tokens, lambda: greedy_chunk(c))] + [(f"proposal {i}", c.proposals[i], lambda i=i: proposal_chunk(c, i)) for i in range(len(c.cut))]:
        if tokens.tobytes() not in seen:
            seen.add(tokens.tobytes())
            out[label] = (tokens, make())
    return out


@dataclass(frozen=True)
class _LogProbs:
    """The base log-probabilities of a probed chunk's candidates."""

    of: dict[str, float]
    """Label (``executed``, a distinct alternative's, ``sample I``) -> its log-probability."""
    distinct: list[float]
    """Those of every distinct candidate chunk (for the executed chunk's rank)."""


def _chunk_log_probs(policy, rec: Recorded, chunks, states, distinct, sampled) -> list[_LogProbs]:
    """Per chunk: the base log-probability of each candidate, and those of the distinct candidates."""
    from capsviz.caps.scoring import score_chunk

    instruction = rec.trace.started.instruction
    out = []
    for pos, c in enumerate(chunks):
        labelled = [("executed", c.tokens)] + [(k, v[0]) for k, v in distinct[pos].items()]
        labelled += [(f"sample {i}", e.tokens) for i, e in enumerate(sampled[pos])]
        tokens = torch.as_tensor(np.stack([t for _, t in labelled]))
        batch = {"observation.state": torch.as_tensor(np.repeat(states[pos : pos + 1], len(labelled), 0)),
                 "task": [instruction] * len(labelled)}  # fmt: skip
        with torch.no_grad():
            logp = score_chunk(policy, policy.context_from_batch(batch), tokens)[0].sum(1).tolist()
        unique: dict[bytes, float] = {}
        for (_, t), lp in zip(labelled, logp, strict=True):
            unique.setdefault(np.asarray(t).tobytes(), lp)
        out.append(_LogProbs(dict(zip([k for k, _ in labelled], logp, strict=True)), list(unique.values())))
    return out


def _estimate(outcomes: list[int]) -> Estimate:
    return Estimate(int(sum(outcomes)), len(outcomes))


def _pool(estimates: list[Estimate]) -> Estimate:
    return Estimate(sum(e.successes for e in estimates), sum(e.trials for e in estimates))
