"""Paired evaluation of decoding methods on a task: success with 95% intervals, trigger rate, time.

Every method runs the same seeds (paired by seed). Gated CAPS takes gamma from greedy rollouts on separate
calibration seeds, at a target trigger rate over all their chunks (the paper keeps 15-30%).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from capsviz.caps import PRESETS, CapsConfig, calibrate_gamma, preset
from capsviz.caps.config import PAPER_METHODS, GateMetric, ProposalTemperature
from capsviz.caps.gate_metrics import THRESHOLDED_GATES
from capsviz.runtime import EpisodeEnded, run_episodes
from capsviz.runtime.events import ChunkDecided

DEFAULT_METHODS = PAPER_METHODS
CALIBRATION_SEED_OFFSET = 1_000_000


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class MethodResult:
    method: str
    config: dict
    episodes: int
    successes: int
    ci_low: float
    ci_high: float
    trigger_rate: float
    acceptance: float
    changed_chunk_rate: float
    seconds_per_episode: float
    decision_ms_per_chunk: float
    wins_vs_greedy: int
    losses_vs_greedy: int
    first_chunk_trigger_rate: float
    seconds_per_step: float = math.nan
    """Wall time per control step: what "x greedy" compares (methods that fail more run longer episodes)."""

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else math.nan


def method_config(name: str, n_mcmc: int, alpha: float, gamma: float, gate: GateMetric | None = None,
                  proposal_temperature: ProposalTemperature | None = None) -> CapsConfig:  # fmt: skip
    """The preset ``name`` with the run's N and gamma; its alpha where it samples p^alpha and does not fix
    alpha (mh_alpha1 keeps 1), ``gate`` where it gates on one (the others fix theirs), and the proposal
    temperature where it resamples suffixes (MH and SMC; None: the preset's)."""
    fixed = PRESETS[name]
    overrides: dict[str, object] = {"n_mcmc": n_mcmc, "gamma": gamma}
    if fixed.get("method") in ("caps", "smc") and "alpha" not in fixed:
        overrides["alpha"] = alpha
    if fixed.get("method") in ("caps", "smc") and proposal_temperature is not None:
        overrides["proposal_temperature"] = proposal_temperature
    if gate is not None and "gate" not in fixed and fixed.get("method") != "greedy":
        overrides["gate"] = gate
    return preset(name, **overrides)


def calibration_values(task: str, policy, episodes: int, gate: GateMetric = "mean_entropy", scene: str | Path | None = None) -> tuple[list[float], list[float]]:
    """The gate values of every chunk of greedy rollouts on the calibration seeds (in ``scene``, an MJCF file
    instead of the task's bundled scene, when given), and those of the episodes' first chunks."""
    values: list[float] = []
    first: list[float] = []

    def collect(event) -> None:
        if isinstance(event, ChunkDecided):
            values.append(event.gate_value)
            if event.chunk == 0:
                first.append(event.gate_value)

    seeds = [CALIBRATION_SEED_OFFSET + s for s in range(episodes)]
    run_episodes(task, policy, CapsConfig(method="greedy", gate=gate), seeds, sinks=[collect], scene=scene)
    return values, first


def calibrate(task: str, policy, episodes: int, target_rate: float, gate: GateMetric = "mean_entropy", scene: str | Path | None = None) -> tuple[float, list[float]]:
    """gamma at ``target_rate`` over every chunk of ``calibration_values``; also returns the gate values of the
    episodes' first chunks."""
    values, first = calibration_values(task, policy, episodes, gate, scene)
    return calibrate_gamma(torch.tensor(values), target_rate, gate), first


CALIBRATION_EPISODES, TARGET_RATE = 50, 0.25
"""How ``capsviz eval``, ``record`` and ``live`` calibrate gamma when none is given."""


def with_calibrated_gamma(task: str, policy, config: CapsConfig, scene: str | Path | None = None, *, target_rate: float = TARGET_RATE) -> tuple[CapsConfig, bool]:
    """``config`` with gamma calibrated (``target_rate`` of the chunks of ``CALIBRATION_EPISODES`` greedy
    episodes) when its method is gated on a threshold; returns (config, whether gamma was calibrated)."""
    if config.method == "greedy" or config.gate not in THRESHOLDED_GATES:
        return config, False
    gamma, _ = calibrate(task, policy, CALIBRATION_EPISODES, target_rate, config.gate, scene=scene)
    return replace(config, gamma=gamma), True


WARMUP_EPISODES = 2
"""Untimed episodes each method runs before the timed ones (first calls allocate, compile and fill caches)."""
MIN_ROUNDS, MIN_BLOCK = 4, 8
"""The seeds run in at least ``MIN_ROUNDS`` blocks (of at least ``MIN_BLOCK`` seeds, at most ``batch_size``), every
method on each block in turn: a slow phase of a shared machine then lands on every method, not on one."""


def evaluate(
    task: str,
    policy,
    methods: tuple[str, ...] = DEFAULT_METHODS,
    episodes: int = 200,
    *,
    n_mcmc: int = 10,
    alpha: float = 2.0,
    gamma: float | None = None,
    gate: GateMetric | None = None,
    proposal_temperature: ProposalTemperature | None = None,
    target_rate: float = TARGET_RATE,
    calibration_episodes: int = CALIBRATION_EPISODES,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = True,
    scene: str | Path | None = None,
    run_configs: Callable[..., tuple[list[MethodResult], dict[str, list[EpisodeEnded]]]] | None = None,
) -> tuple[list[MethodResult], float, dict[str, list[EpisodeEnded]]]:
    """Every method on the same seeds; ``scene``: an MJCF file to run the task in instead of its bundled one.

    Timing is fair between methods: each first runs ``WARMUP_EPISODES`` untimed episodes, then the seeds run
    in blocks (``MIN_ROUNDS``), every method on each block before the next block, in an order that rotates
    from block to block, so that no method absorbs the warm-up or a slow phase of the machine alone. The
    cost ratio is per control step, since a method that fails more runs longer episodes.

    ``run_configs``: what runs the configurations (``evaluate_configs``'s signature; default it, in this
    process; ``capsviz.apps.distributed`` passes its Ray backend's).

    Returns the per-method results, gamma, and every method's episodes (in seed order).
    """
    if episodes < 1:
        raise ValueError(f"evaluate needs at least one episode (got {episodes})")
    if gamma is None:
        gamma, _ = calibrate(task, policy, calibration_episodes, target_rate, gate or "mean_entropy", scene=scene)
    configs = {name: method_config(name, n_mcmc, alpha, gamma, gate, proposal_temperature) for name in methods}
    results, per_method = (run_configs or evaluate_configs)(task, policy, configs, episodes, seed=seed, batch_size=batch_size,
                                                            progress=progress, scene=scene)  # fmt: skip
    return results, gamma, per_method


def evaluate_configs(
    task: str,
    policy,
    configs: dict[str, CapsConfig],
    episodes: int,
    *,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = True,
    scene: str | Path | None = None,
    desc: str | None = None,
) -> tuple[list[MethodResult], dict[str, list[EpisodeEnded]]]:
    """Every configuration (by label; "greedy" is the reference of the paired columns) on the same seeds, timed
    fairly as ``evaluate`` describes. Returns the per-label results and every label's episodes (in seed order)."""
    from tqdm import tqdm

    if episodes < 1:
        raise ValueError(f"evaluate needs at least one episode (got {episodes})")
    methods = tuple(configs)
    seeds = list(range(seed, seed + episodes))
    per_method: dict[str, list[EpisodeEnded]] = {name: [] for name in methods}
    first_fired: dict[str, list[bool]] = {name: [] for name in methods}
    seconds: dict[str, float] = dict.fromkeys(methods, 0.0)
    warmup = [CALIBRATION_SEED_OFFSET - 1 - s for s in range(WARMUP_EPISODES)]  # seeds neither evaluated nor calibrated on
    for name, config in configs.items():
        run_episodes(task, policy, config, warmup, method=name, scene=scene)
    bar = tqdm(total=episodes * len(methods), desc=desc or f"eval {task}", unit="ep", file=sys.stderr, disable=not progress)
    names = list(configs)
    block_size = min(batch_size, max(MIN_BLOCK, math.ceil(episodes / MIN_ROUNDS)))  # several rounds, each method in turn
    for block, start in enumerate(range(0, episodes, block_size)):
        block_seeds = seeds[start : start + block_size]
        for name in names[block % len(names) :] + names[: block % len(names)]:
            bar.set_postfix(method=name)

            def first_chunk(event, fired=first_fired[name]) -> None:
                if isinstance(event, ChunkDecided) and event.chunk == 0:
                    fired.append(event.gate_fired)

            began = time.perf_counter()
            per_method[name] += run_episodes(task, policy, configs[name], block_seeds, sinks=[first_chunk], method=name,
                                             progress=bar.update, batch_size=batch_size, scene=scene)  # fmt: skip
            seconds[name] += time.perf_counter() - began
    bar.close()
    return method_results(configs, per_method, first_fired, seconds, episodes), per_method


def method_results(
    configs: dict[str, CapsConfig],
    per_method: dict[str, list[EpisodeEnded]],
    first_fired: dict[str, list[bool]],
    seconds: dict[str, float],
    episodes: int,
) -> list[MethodResult]:
    """Each label's ``MethodResult`` from its episodes, whether each first chunk's gate fired, and the
    seconds its timed episodes took (the local and the distributed backends both summarise here)."""
    greedy = {r.seed: r.success for r in per_method.get("greedy", [])}
    results = []
    for name, config in configs.items():
        runs = per_method[name]
        successes = sum(bool(r.success) for r in runs)  # an env without a success signal (None) has none
        chunks = sum(r.chunks for r in runs)
        proposals = sum(r.proposals for r in runs)
        low, high = wilson_interval(successes, len(runs))
        results.append(MethodResult(
            method=name, config=asdict(config), episodes=len(runs), successes=successes, ci_low=low, ci_high=high,
            trigger_rate=sum(r.gated_chunks for r in runs) / max(chunks, 1),
            acceptance=(sum(r.accepted for r in runs) / proposals) if proposals and config.method == "caps" else math.nan,
            changed_chunk_rate=sum(r.changed_chunks for r in runs) / max(chunks, 1),
            seconds_per_episode=seconds[name] / episodes,
            seconds_per_step=seconds[name] / max(sum(r.steps for r in runs), 1),
            decision_ms_per_chunk=sum(r.decision_ms for r in runs) / max(chunks, 1),
            wins_vs_greedy=sum(1 for r in runs if r.success and not greedy.get(r.seed, True)),
            losses_vs_greedy=sum(1 for r in runs if not r.success and greedy.get(r.seed, False)),
            first_chunk_trigger_rate=sum(first_fired[name]) / max(len(first_fired[name]), 1),
        ))  # fmt: skip
    return results


def eval_document(
    task: str, results: list[MethodResult], gamma: float, per_method: dict[str, list[EpisodeEnded]], *,
    scene: str | Path | None = None, gate: GateMetric | None = None,
) -> dict:  # fmt: skip
    """The evaluation as one JSON-ready document (``capsviz eval --json``, ``eval_info.json``): the run, one
    row per method, and lerobot-eval's ``per_episode`` rows (with the method) and per-method ``aggregated``
    (``pc_success``). Every NaN (e.g. an acceptance rate where nothing was proposed) is None (JSON null)."""
    doc = {
        "task": task,
        "scene": str(scene) if scene else None,
        "gamma": gamma,
        "gate": gate or "mean_entropy",
        "timing": f"per method: {WARMUP_EPISODES} untimed warm-up episodes, then blocks of seeds run by every method in turn; seconds_per_step is the cost compared",
        "results": [asdict(r) | {"success_rate": r.success_rate} for r in results],
        "aggregated": {r.method: {"pc_success": 100.0 * r.success_rate, "n_episodes": r.episodes, "eval_ep_s": r.seconds_per_episode} for r in results},  # fmt: skip
        "per_episode": [
            {
                "method": name,
                "episode_ix": i,
                "seed": e.seed,
                "success": None if e.success is None else bool(e.success),
                "steps": e.steps,
                "chunks": e.chunks,
                "gated_chunks": e.gated_chunks,
                "wall_seconds": e.wall_seconds,
            }
            for name, runs in per_method.items()
            for i, e in enumerate(runs)
        ],  # fmt: skip
    }
    return _without_nan(doc)


def _without_nan(value):
    """``value`` with every float NaN or infinity replaced by None, in nested dicts and lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _without_nan(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_without_nan(v) for v in value]
    return value


def format_table(task: str, results: list[MethodResult], gamma: float, scene: str | Path | None = None, *, gate: GateMetric | None = None) -> str:
    """The results as a text table; its header names ``scene`` when the task ran in a user's MJCF."""
    greedy_time = next((r.seconds_per_step for r in results if r.method == "greedy"), math.nan)
    lines = [
        f"task {task}: {results[0].episodes} paired seeds; gated CAPS gamma = {gamma:.3f} ({gate or 'mean_entropy'}){f'; scene {scene}' if scene else ''}",
        "times after a warm-up, the methods interleaved block by block; x greedy: time per control step against greedy's",
        f"{'method':<12} {'success':>8} {'95% CI':>15} {'vs greedy +/-':>14} {'trigger':>8} {'1st-chunk':>9} {'accept':>7} {'changed':>8} {'time/ep':>9} {'x greedy':>9}",
    ]
    for r in results:
        accept = f"{r.acceptance:7.2f}" if not math.isnan(r.acceptance) else f"{'-':>7}"
        ratio = f"{r.seconds_per_step / greedy_time:8.2f}x" if math.isfinite(greedy_time) else f"{'-':>9}"
        lines.append(
            f"{r.method:<12} {r.success_rate:8.1%} {f'[{r.ci_low:.1%}, {r.ci_high:.1%}]':>15} "
            f"{f'+{r.wins_vs_greedy} / -{r.losses_vs_greedy}':>14} {r.trigger_rate:8.1%} {r.first_chunk_trigger_rate:9.1%} "
            f"{accept} {r.changed_chunk_rate:8.1%} {r.seconds_per_episode:8.3f}s {ratio}"
        )
    return "\n".join(lines)
