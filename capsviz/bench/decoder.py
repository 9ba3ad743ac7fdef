"""Decoder cost, side by side in one run: greedy vs CAPS (always-on, gated), with and without prefix
reuse, and batch 1 vs batch 64. Run it as ``capsviz bench decoder``.

Wall times are medians over repeats on whatever machine runs it; only the ratios measured here, in
this one run, are meant to be compared. Batch-1 settings are interleaved in blocks of 10 contexts (every
setting decides contexts i .. i + 9 before any decides i + 10), and each batch-64 setting is timed once
after every block, so that a slow spell of the machine hits them all alike. Each timed decision follows
one of its own setting, as in a control loop.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Sequence

import torch

from capsviz.caps import CapsConfig, calibrate_gamma, decode_chunk
from capsviz.policy import ActionTokenTransformer, TransformerConfig


def policy_contexts(task: str, policy, count: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """Contexts the shipped policy meets: states of its own greedy rollouts on ``task``."""
    from capsviz.caps import CapsConfig
    from capsviz.runtime import StepTaken, run_episodes
    from capsviz.runtime.events import EpisodeStarted

    seen: list[tuple[torch.Tensor, str]] = []
    instruction: dict[int, str] = {}

    def collect(event) -> None:
        if isinstance(event, EpisodeStarted):
            instruction[event.episode] = event.instruction
        elif isinstance(event, StepTaken):
            seen.append((torch.as_tensor(event.state), instruction[event.episode]))

    run_episodes(task, policy, CapsConfig(method="greedy"), list(range(seed, seed + 20)), sinks=[collect])
    picks = torch.randperm(len(seen), generator=torch.Generator().manual_seed(seed))[:count]
    return [policy.make_context(seen[i][0].unsqueeze(0), [seen[i][1]]) for i in picks.tolist()]


def random_contexts(model: ActionTokenTransformer, count: int, seed: int) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [
        {
            "state": torch.randn(1, model.cfg.state_dim, generator=g),
            "instruction": torch.randint(1, model.cfg.instruction_vocab, (1, 10), generator=g),
        }
        for _ in range(count)
    ]


def stack(contexts: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {key: torch.cat([c[key] for c in contexts]) for key in contexts[0]}


def interleaved(
    model,
    contexts: list[dict[str, torch.Tensor]],
    configs: dict[str, CapsConfig],
    batched: dict[str, Callable[[], object]],
    repeats: int,
    block: int = 10,
) -> tuple[dict[str, float], dict[str, float], dict[str, float]]:
    """Batch-1 decisions and batched runs, interleaved so that the machine's drift hits all of them alike.

    For each block of ``block`` contexts, every config in turn decides the block's contexts one after the
    other, after one untimed decision of its own. Then every batched run is timed once, right after an
    untimed run of its own. So every timed decision follows one of the same kind, as in a control loop: a
    decision after a different one pays for the caches and memory that one left, up to 10% here. A
    batch-64 ratio then compares timings taken within a second of each other. Before, the batch-64 runs were
    timed in a phase of their own, after the batch-1 ones. On the same code, greedy's batch-64 ratio then
    read 0.057 in one run and 0.085 in the next.

    Returns three dicts: the median over ``repeats`` rounds of each config's seconds for all contexts, each
    config's trigger rate, and the median seconds of each batched run (one sample per block and round). One
    untimed warm-up round comes first."""
    totals: dict[str, list[float]] = {key: [] for key in configs}
    samples: dict[str, list[float]] = {key: [] for key in batched}
    fired: dict[str, float] = {}
    for round_ in range(repeats + 1):
        seconds = dict.fromkeys(configs, 0.0)
        gated = dict.fromkeys(configs, 0)
        for first in range(0, len(contexts), block):
            for key, config in configs.items():
                decode_chunk(model, contexts[first], config, seeds=torch.tensor([first]))  # untimed: its own kind before
                for i in range(first, min(first + block, len(contexts))):
                    start = time.perf_counter()
                    decision = decode_chunk(model, contexts[i], config, seeds=torch.tensor([i]))
                    seconds[key] += time.perf_counter() - start
                    gated[key] += bool(decision.gate_fired[0])
            for key, run in batched.items():
                run()  # untimed: its own kind before
                start = time.perf_counter()
                run()
                if round_ > 0:
                    samples[key].append(time.perf_counter() - start)
        if round_ > 0:
            for key in configs:
                totals[key].append(seconds[key])
        fired = {key: gated[key] / len(contexts) for key in configs}
    medians = {key: statistics.median(t) for key, t in totals.items()}
    return medians, fired, {key: statistics.median(t) for key, t in samples.items()}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench decoder", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--model",
        default="fork",
        help="a shipped policy's task (fork: L=8, sequential/stack/sort: L=16; contexts from its own greedy rollouts) or 'random' (random weights, contexts and --chunk-len/--vocab; default fork)",
    )
    parser.add_argument("--chunk-len", type=int, default=8, help="L of the random model (default 8)")
    parser.add_argument("--vocab", type=int, default=33, help="action tokens of the random model (default 33 bins)")
    parser.add_argument("--contexts", type=int, default=50, help="batch-1 contexts timed per setting (default 50)")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (each times every batch-64 setting once per block of 10 contexts); the median is kept (default 5)")
    parser.add_argument("--trigger-rate", type=float, default=0.2, help="gated CAPS target trigger rate (default 0.2)")
    parser.add_argument("--logit-scale", type=float, default=6.0, help="scale of the random model's output layer, so that its token distributions are peaked like a trained policy's (default 6)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    if args.model == "random":
        model = ActionTokenTransformer(TransformerConfig(state_dim=16, vocab_size=args.vocab, chunk_len=args.chunk_len)).eval()
        with torch.no_grad():
            model.head.weight.mul_(args.logit_scale)
        contexts = random_contexts(model, args.contexts, seed=1)
        batch64 = stack(random_contexts(model, 64, seed=3))
        described = f"ActionTokenTransformer, {model.num_parameters():,} parameters, random weights (logit scale {args.logit_scale})"
    else:
        from capsviz.policy.checkpoints import load_policy

        model = load_policy(args.model)
        contexts = policy_contexts(args.model, model, args.contexts, seed=1)
        batch64 = stack(policy_contexts(args.model, model, 64, seed=3))
        described = f"shipped {args.model} policy, {sum(p.numel() for p in model.parameters()):,} parameters"
    # gamma is set on the timed contexts themselves, so that gated CAPS is timed at the target trigger rate
    # (a gamma from other contexts lands anywhere in a band around it on a sample of this size).
    timed = stack(contexts)
    gate_values = decode_chunk(model, timed, CapsConfig(method="greedy"), seeds=torch.arange(len(contexts))).gate_value
    gamma = calibrate_gamma(gate_values, args.trigger_rate)

    print(f"model: {described}, L={model.chunk_len}, V={model.vocab_size}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"greedy-chunk mean entropy over {gate_values.numel()} contexts: median {float(gate_values.median()):.3f} nats; gamma for a {args.trigger_rate:.0%} trigger rate: {gamma:.3f}")
    print()
    settings = [
        ("greedy", CapsConfig(method="greedy")),
        ("CAPS always-on N=5", CapsConfig(gate="always", n_mcmc=5)),
        ("CAPS always-on N=10", CapsConfig(gate="always", n_mcmc=10)),
        (f"CAPS gated N=5 (gamma {gamma:.2f})", CapsConfig(gamma=gamma, n_mcmc=5)),
        (f"CAPS gated N=10 (gamma {gamma:.2f})", CapsConfig(gamma=gamma, n_mcmc=10)),
    ]
    configs = {f"{name}|{reuse}": config.with_(use_prefix_cache=reuse) for name, config in settings for reuse in (True, False)}
    batched = [settings[0], settings[1], settings[2], settings[3]]  # greedy, always-on N=5 and 10, gated N=5
    runs: dict[str, Callable[[], object]] = {}
    fired64: dict[str, float] = {}
    for name, config in batched:

        def run(config: CapsConfig = config) -> object:
            return decode_chunk(model, batch64, config, seeds=torch.arange(64))

        runs[f"{name}|batch64"] = run
        fired64[name] = float(decode_chunk(model, batch64, config, seeds=torch.arange(64)).gate_fired.double().mean())
    seconds, fired, seconds64 = interleaved(model, contexts, configs, runs, args.repeats)
    seconds |= seconds64

    header = f"{'batch 1, per chunk':<34} {'prefix reuse':>14} {'ratio':>7} {'no reuse':>11} {'ratio':>7} {'trigger':>8}"
    print(header)
    print("-" * len(header))
    per_chunk = {key: t / len(contexts) for key, t in seconds.items() if not key.endswith("batch64")}
    for name, _ in settings:
        cells = []
        for reuse in (True, False):
            t = per_chunk[f"{name}|{reuse}"]
            cells.append(f"{t * 1e3:>{11 if reuse else 8}.2f} ms {t / per_chunk[f'greedy|{reuse}']:>6.2f}x")
        rate = fired[f"{name}|True"]
        print(f"{name:<34} {cells[0]} {cells[1]} {rate:>8.0%}")
    print()
    print("batch 64 vs batch 1 (prefix reuse), per item (64 other contexts from the same rollouts):")
    for name, _ in batched:
        single, per_item = per_chunk[f"{name}|True"], seconds[f"{name}|batch64"] / 64
        print(f"  {name:<32} batch 1 {single * 1e3:8.2f} ms   batch 64 {per_item * 1e3:8.3f} ms/item   ({per_item / single:.3f} of batch 1; trigger {fired64[name]:.0%} at batch 64)")
    greedy = per_chunk["greedy|True"]
    always, gated = per_chunk[f"{settings[1][0]}|True"] / greedy, per_chunk[f"{settings[3][0]}|True"] / greedy
    rate = fired[f"{settings[3][0]}|True"]
    print()
    print("targets (issue 2), from this run:")
    print(f"  always-on N=5 <= 2.5x greedy: {always:.2f}x, {'met' if always <= 2.5 else 'NOT met'}")
    verdict = ("met" if gated <= 1.4 else "NOT met") if 0.15 <= rate <= 0.30 else "not measured (trigger outside 15-30%)"
    print(f"  gated N=5 at a 15-30% trigger <= 1.4x greedy: {gated:.2f}x at {rate:.0%}, {verdict}")
    for name, _ in batched:
        share = seconds[f"{name}|batch64"] / 64 / per_chunk[f"{name}|True"]
        print(f"  batch-64 per item <= 0.1 of batch 1, {name}: {share:.3f}, {'met' if share <= 0.1 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
