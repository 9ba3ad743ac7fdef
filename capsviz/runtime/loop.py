"""The CAPS control loop: B environments stepped together, one batched CAPS decision per chunk boundary.

It knows nothing about viewers: it emits ``capsviz.runtime.events`` to the sinks it is given (any callable
taking an event). With no sink it builds no events, which keeps evaluation cheap. ``capsviz.Recorder`` (a
user's own loop) builds its events with the same helpers: ``DecisionArrays``, ``BinTable``, ``chunk_event``,
``step_signals``.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import torch

from capsviz.caps import CapsConfig, ChunkDecision
from capsviz.envs import CapsEnv, make_env
from capsviz.envs.endings import unknown_reason
from capsviz.sim import GHOST_HORIZON, Lookahead, integration_state, model_hash
from capsviz.runtime.determinism import DecisionSettings
from capsviz.runtime.events import ChunkDecided, ConfigChanged, EpisodeEnded, EpisodeStarted, Event, StepTaken

Sink = Callable[[Event], None]


class EpisodeStats(TypedDict):
    """What ``ControlLoop`` counts of one running episode (``EpisodeEnded``'s totals)."""

    steps: int
    chunks: int
    gated: int
    proposals: int
    accepted: int
    changed: int
    decision_ms: float
    success: bool | None


class StepSignals(TypedDict):
    """``StepTaken``'s task-signal fields (``step_signals``)."""

    subgoal: str | None
    subgoal_index: int | None
    subgoal_distance: float | None
    progress: float | None


def chunk_seed(episode_seed: int, chunk: int) -> int:
    """Seed of one chunk decision: a function of the episode's seed and the chunk index only, so an
    episode decides identically whatever else runs in its batch."""
    return (episode_seed * 1_000_003 + chunk * 7919 + 1) % (1 << 62)


def run_episodes(
    task: str,
    policy,  # TokenPolicy
    config: CapsConfig,
    seeds: Sequence[int],
    *,
    sinks: Sequence[Sink] = (),
    method: str = "custom",
    policy_name: str = "",
    batch_size: int = 64,
    lookahead: bool = False,
    cameras: bool = False,
    progress: Callable[[int], None] | None = None,
    scene: str | Path | None = None,
    indices: Sequence[int] | None = None,
) -> list[EpisodeEnded]:
    """Run one episode per seed, ``batch_size`` environments at a time; returns their summaries.

    Args:
        indices: each seed's episode index (default 0, 1, ...: a resumed run passes those it has left);
            a batch holds consecutive indices only.
        lookahead: roll every proposal out in scratch MuJoCo data for ghost paths, ``GHOST_HORIZON`` control
            steps each (``capsviz.sim.lookahead``; needs sinks to matter);
            without it a sink stage may compute them from each ``ChunkDecided.sim_state``
            (``capsviz.sinks.GhostPaths``, e.g. in a recording process).
        cameras: render the env's camera into every ``StepTaken`` (MUJOCO_GL must work).
        progress: called with the number of episodes just finished.
        scene: MJCF file to run the task in instead of its bundled scene (``CapsEnv``'s ``scene``).
    """
    index = list(range(len(seeds)) if indices is None else indices)
    if len(index) != len(seeds):
        raise ValueError(f"indices needs one episode index per seed ({len(seeds)}), got {len(index)}")
    batches, start = [], 0
    while start < len(seeds):  # runs of consecutive indices, at most batch_size long
        end = start + 1
        while end < len(seeds) and end - start < batch_size and index[end] == index[end - 1] + 1:
            end += 1
        batches.append((start, end))
        start = end
    results: list[EpisodeEnded] = []
    for start, end in batches:
        loop = ControlLoop(task, policy, config, seeds[start:end], first_index=index[start], sinks=sinks,
                           method=method, policy_name=policy_name, lookahead=lookahead, cameras=cameras,
                           scene=scene)  # fmt: skip
        while not loop.done:
            ended = loop.step()
            if progress and ended:
                progress(len(ended))
        results += sorted(loop.results, key=lambda e: e.episode)  # seed order, whatever order they ended in
    return results


class ControlLoop:
    """B environments (one per seed) advanced together one control step at a time.

    Whenever an environment has no queued action left, one batched CAPS decision is made for every such
    environment, its chunk queued and a ``ChunkDecided`` emitted; then each running environment executes
    one action (``StepTaken``). ``run_episodes`` drives it to the end; an interactive viewer calls
    ``step`` at its own pace and may change ``config`` or set ``force_system2`` between steps.

    Args:
        scripts: per environment, chunk index -> a recorded (or made-up) ``ChunkDecided`` to execute at that
            chunk instead of deciding: its actions are queued and it is emitted again with this run's step,
            episode and MuJoCo state. Replay, branching and explain drive a recorded episode with it.
        decoder_keys: per environment, the key its chunk seeds derive from (``chunk_seed(key, chunk)``);
            default its episode seed, as a recording was made.
        envs: environments of ``task`` (and ``scene``) to reuse, one per seed, instead of making new ones
            (each is reset with its seed; branching runs many loops and makes thousands of environments).
    """

    def __init__(
        self,
        task: str,
        policy,  # TokenPolicy
        config: CapsConfig,
        seeds: Sequence[int],
        *,
        first_index: int = 0,
        sinks: Sequence[Sink] = (),
        method: str = "custom",
        policy_name: str = "",
        lookahead: bool = False,
        cameras: bool = False,
        scene: str | Path | None = None,
        scripts: Sequence[Mapping[int, ChunkDecided]] | None = None,
        decoder_keys: Sequence[int] | None = None,
        envs: Sequence[CapsEnv] | None = None,
    ) -> None:
        self.task, self.policy, self.seeds = task, policy, list(seeds)
        self.scripts: list[Mapping[int, ChunkDecided]] = list(scripts) if scripts is not None else [{}] * len(self.seeds)
        self.decoder_keys: list[int] = list(decoder_keys) if decoder_keys is not None else list(self.seeds)
        if len(self.scripts) != len(self.seeds) or len(self.decoder_keys) != len(self.seeds):
            raise ValueError(f"scripts and decoder_keys need one entry per seed ({len(self.seeds)})")
        self.config = config
        """Used by every later decision (a viewer may replace it between steps: each episode then gets a
        ``ConfigChanged`` before its next chunk)."""
        self.method = method
        """Name of ``config``'s method, reported with it (a viewer replacing ``config`` sets it too)."""
        self.force_system2 = False
        """When set, the next decision runs System 2 whatever the gate says (then it clears itself)."""
        self.sinks = list(sinks)
        if envs is not None and len(envs) != len(self.seeds):
            raise ValueError(f"envs needs one environment per seed ({len(self.seeds)}), got {len(envs)}")
        self.envs: list[CapsEnv] = list(envs) if envs is not None else [make_env(task, render_camera=cameras, scene=scene) for _ in self.seeds]
        self.obs = [env.reset(seed=seed)[0] for env, seed in zip(self.envs, self.seeds)]
        n = len(self.envs)
        self.episode_ids = list(range(first_index, first_index + n))
        self.looker: list[Lookahead | None] | None = None
        self._decode: BinTable | None = None  # made at the first decision (a fully scripted run needs no policy)
        if lookahead and self.sinks:
            self.looker = [Lookahead(env) if env.physics is not None else None for env in self.envs]  # None: no roll-outs
        self.queue: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._announced = [(method, config)] * n  # the settings each episode's sinks last heard of
        self.finished = [False] * n
        self.stats = [EpisodeStats(steps=0, chunks=0, gated=0, proposals=0, accepted=0, changed=0, decision_ms=0.0, success=False)
                      for _ in range(n)]  # fmt: skip
        self.results: list[EpisodeEnded] = []
        """Summaries of the finished episodes, in the order they finished."""
        self.event_seconds = 0.0
        """Wall seconds this loop spent building trace events and in its sinks' calls (0 without sinks):
        the in-process cost of instrumentation, which ``capsviz bench recording`` reports."""
        self._t0 = time.perf_counter()
        if self.sinks:
            t = time.perf_counter()
            fingerprint = model_hash(self.envs[0].model) if self.envs else ""  # every env loads the same scene
            decided_with = None if policy is None else DecisionSettings.current(policy, len(self.envs))
            for i, env in enumerate(self.envs):
                names = tuple(env.model.body(b).name for b in range(env.model.nbody))
                _send(self.sinks, EpisodeStarted(episode=self.episode_ids[i], seed=self.seeds[i], task=task, instruction=env.instruction, method=method,
                                                 config=asdict(config), policy=policy_name, scene=str(env.scene_file), control_dt=env.control_dt, body_names=names,
                                                 model_hash=fingerprint, decided_with=decided_with, **chunk_layout(policy)))  # fmt: skip
            self.event_seconds += time.perf_counter() - t

    @property
    def done(self) -> bool:
        return all(self.finished)

    @property
    def chunk_boundary(self) -> bool:
        """True when the next ``step`` starts with a decision for every running environment."""
        return all(f or not q for f, q in zip(self.finished, self.queue))

    def step(self) -> list[EpisodeEnded]:
        """Decide where needed, then execute one action in every running environment; returns the
        episodes that ended in this step."""
        need = [i for i in range(len(self.envs)) if not self.finished[i] and not self.queue[i]]
        scripted = [i for i in need if self.stats[i]["chunks"] in self.scripts[i]]
        if scripted:
            self._execute_scripted(scripted)
            need = [i for i in need if not self.queue[i]]
        if need:
            self._decide(need)
        ended: list[EpisodeEnded] = []
        for i, env in enumerate(self.envs):
            if self.finished[i]:
                continue
            action = self.queue[i].pop(0)
            state_before = self.obs[i]["state"]
            self.obs[i], _, terminated, truncated, info = env.step(action)
            s = self.stats[i]
            if self.sinks:
                t = time.perf_counter()
                _send(self.sinks, StepTaken(
                    episode=self.episode_ids[i], step=s["steps"], sim_time=float(env.data.time), action=np.asarray(action, np.float32), state=state_before,
                    ee_pos=env.ee_position(), body_pos=env.data.xpos.copy(), body_quat=env.data.xquat.copy(),
                    **step_signals(info), image=self.obs[i].get("image"),
                ))  # fmt: skip
                self.event_seconds += time.perf_counter() - t
            s["steps"] += 1
            if terminated or truncated:
                self.finished[i] = True
                s["success"] = None if info.get("success") is None else bool(info["success"])  # None: the env has no success signal
                ended.append(self._end(i))
        return ended

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _execute_scripted(self, items: list[int]) -> None:
        for i in items:
            s = self.stats[i]
            e = self.scripts[i][s["chunks"]]
            self.queue[i] = list(e.actions)
            s["gated"] += bool(e.gate_fired)
            s["proposals"] += len(e.cut)
            s["accepted"] += int(e.accepted.sum())
            s["changed"] += e.changed
            if self.sinks:
                t = time.perf_counter()
                env = self.envs[i]
                _send(self.sinks, replace(e, episode=self.episode_ids[i], step=s["steps"], chunk=s["chunks"],
                                          sim_state=integration_state(env.model, env.data)))  # fmt: skip
                self.event_seconds += time.perf_counter() - t
            s["chunks"] += 1

    def _decide(self, need: list[int]) -> None:
        config = self.config
        if self.force_system2:
            config, self.force_system2 = replace(config, gate="always"), False
        envs, obs, stats, tokenizer = self.envs, self.obs, self.stats, self.policy.action_tokenizer
        batch = {"observation.state": torch.as_tensor(np.stack([obs[i]["state"] for i in need])),
                 "task": [envs[i].instruction for i in need]}  # fmt: skip
        seeds = [chunk_seed(self.decoder_keys[i], stats[i]["chunks"]) for i in need]
        seeds_t = torch.tensor(seeds, dtype=torch.int64)
        decision = self.policy.decide(batch, config, seeds=seeds_t)
        actions = tokenizer.decode(decision.tokens).numpy()
        changed = decision.changed.tolist()  # once per decision, not per item
        arrays = None
        if self.sinks:
            t = time.perf_counter()
            if self._decode is None:
                self._decode = BinTable(tokenizer)
            arrays = DecisionArrays.of(decision, self._decode, actions)
            self.event_seconds += time.perf_counter() - t
        for j, i in enumerate(need):
            self.queue[i] = list(actions[j])
            s = stats[i]
            s["gated"] += bool(decision.gate_fired[j])
            s["proposals"] += int((decision.system2.cut[:, j] >= 0).sum())
            s["accepted"] += int(decision.system2.accepted[:, j].sum())
            s["changed"] += changed[j]
            s["decision_ms"] += 1e3 * (decision.system1_seconds + decision.system2_seconds) / len(need)
            t = time.perf_counter()
            if self.sinks and self._announced[i] != (self.method, self.config):
                previous = self._announced[i][1]
                _send(self.sinks, ConfigChanged(episode=self.episode_ids[i], step=s["steps"], chunk=s["chunks"], method=self.method,
                                                config=asdict(self.config), previous=asdict(previous)))  # fmt: skip
                self._announced[i] = (self.method, self.config)
            if arrays is not None:  # made when there are sinks
                _send(self.sinks, chunk_event(self.episode_ids[i], s["steps"], s["chunks"], arrays, j, actions[j], config,
                                               envs[i], self.looker[i] if self.looker else None, seeds[j]))  # fmt: skip
                self.event_seconds += time.perf_counter() - t
            s["chunks"] += 1

    def _end(self, i: int) -> EpisodeEnded:
        s = self.stats[i]
        wall = (time.perf_counter() - self._t0) / len(self.envs)
        end = EpisodeEnded(episode=self.episode_ids[i], seed=self.seeds[i], success=s["success"], steps=s["steps"], chunks=s["chunks"], gated_chunks=s["gated"],
                           proposals=s["proposals"], accepted=s["accepted"], changed_chunks=s["changed"], decision_ms=s["decision_ms"], wall_seconds=wall,
                           reason=self.envs[i].ending or unknown_reason())  # fmt: skip
        if self.sinks:
            t = time.perf_counter()
            _send(self.sinks, end)
            self.event_seconds += time.perf_counter() - t
        self.results.append(end)
        if self.done:
            self.close()
        return end


def decision_events(policy, decision: ChunkDecision, config: CapsConfig, *, episode: int, step: int, chunk: int, seeds: Sequence[int]) -> list[ChunkDecided]:  # policy: TokenPolicy
    """One ``ChunkDecided`` per item of a batched ``decision`` (made with ``seeds``), as the loop emits them
    but without a MuJoCo state: the decisions to execute later through ``ControlLoop(scripts=...)``."""
    tokenizer = policy.action_tokenizer
    actions = tokenizer.decode(decision.tokens).numpy()
    arrays = DecisionArrays.of(decision, BinTable(tokenizer), actions)
    return [chunk_event(episode, step, chunk, arrays, j, actions[j], config, None, None, int(seed))
            for j, seed in enumerate(seeds)]  # fmt: skip


@dataclass(frozen=True)
class System2Arrays:
    """The System-2 trace of a batched decision as numpy arrays."""

    ran: np.ndarray  # [N, B] bool: the System-2 iteration ran
    proposals: np.ndarray  # [N, B, L]
    proposal_actions: np.ndarray  # [N, B, A, D]
    scores: tuple[np.ndarray, ...]  # 5 x [N, B]: logp_new, logp_old, logq_fwd, logq_rev, accept_prob
    cut: np.ndarray  # [N, B]
    accepted: np.ndarray  # [N, B]


@dataclass(frozen=True)
class DecisionArrays:
    """A batched decision as numpy arrays and lists, converted once per decision (per-item events then
    slice them). ``system2`` is None when no item's gate fired: no event reads it then."""

    tokens: np.ndarray  # [B, L]
    greedy_tokens: np.ndarray  # [B, L]
    greedy_actions: np.ndarray  # [B, A, D]
    entropy: np.ndarray  # [B, L]
    gate_value: list[float]  # [B]
    gate_fired: list[bool]  # [B]
    system2: System2Arrays | None
    system1_ms: float
    system2_ms: float

    @classmethod
    def of(cls, decision: ChunkDecision, decode: BinTable, actions: np.ndarray | None = None) -> DecisionArrays:
        """The decision's tensors as numpy arrays (the per-item scalars as lists), the greedy chunks and
        the proposals decoded by table lookup. ``actions``: the executed chunks' ``[B, A, D]`` actions when
        the caller has decoded them already; an item whose greedy chunk is the executed one reuses them.

        It runs right after the decision, with the caches cold, once per chunk: hence lists rather than
        numpy calls for the scalars, and no System-2 field when no gate fired."""
        tokens, greedy = decision.tokens.numpy(), decision.greedy_tokens.numpy()
        if actions is None:
            greedy_actions = decode(greedy)
        else:  # most chunks keep the greedy chunk: decoding it again (a user's detokenizer, often) is wasted
            same = (greedy == tokens).all(-1)
            greedy_actions = np.asarray(actions, np.float32)
            if not same.all():
                greedy_actions = greedy_actions.copy()
                greedy_actions[~same] = decode(greedy[~same])
        fired = decision.gate_fired.tolist()
        system2 = None
        if True in fired:
            trace = decision.system2
            cut = trace.cut.numpy()
            proposal = trace.proposal.numpy()  # -1 where the iteration did not run: decoded, never read
            scores = (trace.logp_new.numpy(), trace.logp_old.numpy(), trace.logq_fwd.numpy(), trace.logq_rev.numpy(),
                      trace.accept_prob.numpy())  # fmt: skip
            system2 = System2Arrays(cut >= 0, proposal, decode(proposal), scores, cut, trace.accepted.numpy())
        return cls(
            tokens, greedy, greedy_actions, decision.entropy.numpy(), decision.gate_value.tolist(),
            fired, system2, 1e3 * decision.system1_seconds, 1e3 * decision.system2_seconds,
        )  # fmt: skip


class BinTable:
    """``[..., L]`` int64 tokens -> ``[..., A, D]`` float32 actions by table lookup: element for element
    what ``tokenizer.decode`` gives (the table is made by it). A tokenizer that is not per-token bins (no
    ``n_bins``: a user's own), or one whose actions depend on where the chunk ends (a ``stop_token``), is
    called on the tokens instead."""

    def __init__(self, tokenizer) -> None:  # ActionTokenizer, or anything with decode / actions_per_chunk / action_dim
        self.tokenizer = tokenizer
        self.chunk = (tokenizer.actions_per_chunk, tokenizer.action_dim)
        self.values = None
        if isinstance(getattr(tokenizer, "n_bins", None), int) and getattr(tokenizer, "stop_token", None) is None:
            n, length = tokenizer.n_bins, tokenizer.chunk_len
            self.values = tokenizer.decode(torch.arange(n).unsqueeze(1).expand(n, length)).reshape(n, length)[:, 0].numpy()

    def __call__(self, tokens: np.ndarray) -> np.ndarray:
        """Tokens in ``[0, n_bins)``; a -1 (an iteration that did not run) gives the last bin's value (the
        first token's, through ``decode``): never read."""
        if self.values is not None:
            return self.values[tokens].reshape(*tokens.shape[:-1], *self.chunk)
        flat = torch.from_numpy(np.maximum(tokens, 0).reshape(-1, tokens.shape[-1]))
        actions = np.asarray(self.tokenizer.decode(flat), np.float32) if len(flat) else np.zeros((0, *self.chunk), np.float32)
        return actions.reshape(*tokens.shape[:-1], *self.chunk)


SYSTEM2_FIELDS = ("proposals", "proposal_actions", "cut", "logp_new", "logp_old", "logq_fwd", "logq_rev", "accept_prob", "accepted")
"""``ChunkDecided``'s System-2 fields, in the order the decoder's results hold them."""


@functools.cache
def _no_proposals(length: int, chunk: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """The System-2 fields of a chunk whose gate did not fire, in ``ChunkDecided``'s order: proposals
    ``[0, L]``, their actions ``[0, A, D]``, cut, the five scores, accepted; empty, read-only, shared."""
    arrays: tuple[np.ndarray, ...] = (np.zeros((0, length), np.int64), np.zeros((0, *chunk), np.float32), np.zeros(0, np.int64),
              *(np.zeros(0, np.float64) for _ in range(5)), np.zeros(0, np.bool_))  # fmt: skip
    for a in arrays:
        a.flags.writeable = False
    return arrays


def chunk_event(episode: int, step: int, chunk: int, d: DecisionArrays, j: int, actions: np.ndarray, config: CapsConfig, env: Any,
                looker: Lookahead | None, seed: int) -> ChunkDecided:  # fmt: skip
    """The ``ChunkDecided`` of item ``j`` of a batched decision (``d``), executing ``[A, D]`` ``actions``: with the
    MuJoCo state of ``env`` (anything with ``model`` and ``data``; None: no state), and ghost paths when
    ``looker`` (a ``Lookahead``) is given. The loop and ``capsviz.Recorder`` build their events with it."""
    fired, s2 = d.gate_fired[j], d.system2
    if fired and s2 is not None:  # some item's gate fired: the System-2 arrays are there
        ran = s2.ran[:, j]
        system2 = (s2.proposals[ran, j], s2.proposal_actions[ran, j], s2.cut[ran, j], *(x[ran, j] for x in s2.scores),
                   s2.accepted[ran, j])  # fmt: skip
    else:
        system2 = _no_proposals(d.tokens.shape[1], d.greedy_actions.shape[1:])
    ghost = executed = greedy = None
    if looker is not None:
        chunks = np.concatenate([actions[None], d.greedy_actions[j : j + 1], system2[1]])
        paths = looker(env.data, chunks, horizon=GHOST_HORIZON).ee_path
        executed, greedy, ghost = paths[0], paths[1], paths[2:]
    return ChunkDecided(
        episode=episode, step=step, chunk=chunk, tokens=d.tokens[j], greedy_tokens=d.greedy_tokens[j], actions=actions,
        greedy_actions=d.greedy_actions[j], entropy=d.entropy[j], gate_value=d.gate_value[j], gate_fired=fired,
        gamma=float(config.gamma), **dict(zip(SYSTEM2_FIELDS, system2, strict=True)), system1_ms=d.system1_ms,
        system2_ms=d.system2_ms, ghost_paths=ghost, executed_path=executed, greedy_path=greedy,
        sim_state=integration_state(env.model, env.data) if env is not None else None, decoder_seed=seed,
    )  # fmt: skip


class ChunkLayout(TypedDict):
    """``EpisodeStarted``'s chunk-length fields (``docs/variable-length-chunks.md``)."""

    stop_token: int | None
    tokens_per_action: int | None


def chunk_layout(policy: Any) -> ChunkLayout:  # TokenPolicy, ExternalPolicy, or None (a scripted run)
    """``EpisodeStarted``'s ``stop_token`` and ``tokens_per_action`` for ``policy`` (both None: fixed-length chunks)."""
    stop = getattr(policy, "stop_token", None)
    per_action = getattr(getattr(policy, "action_tokenizer", None), "tokens_per_action", None) if stop is not None else None
    return ChunkLayout(stop_token=stop, tokens_per_action=per_action)


def step_signals(info: Mapping[str, Any]) -> StepSignals:
    """``StepTaken``'s task-signal fields (``subgoal``, ``subgoal_index``, ``subgoal_distance``, ``progress``) from
    a step's ``info``; None where the env has no such signal (an environment capsviz did not write)."""
    index, distance, progress = info.get("subgoal_index"), info.get("subgoal_distance"), info.get("progress")
    return StepSignals(subgoal=info.get("subgoal"), subgoal_index=None if index is None else int(index),
                       subgoal_distance=None if distance is None else float(distance),
                       progress=None if progress is None else float(progress))  # fmt: skip


def _send(sinks: Sequence[Sink], event: Event) -> None:
    for sink in sinks:
        sink(event)
