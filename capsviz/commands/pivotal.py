"""``capsviz pivotal``: every method on the paper's negative pivotal window, against the exact answer.

A first action a_good (probability eps) leads to one certain future; a_bad (eps' > eps) to N dispersed
futures. Greedy takes a_bad; the power distribution p^alpha prefers a_good once alpha is large enough.
This runs greedy, sampling, best-of-N, MH at alpha = 1, CAPS (MH) and sequential Monte Carlo (SMC) at
several alphas on many independent decisions and prints how often each executes a_good, next to the exact
probabilities, and the model calls each decision cost.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from capsviz.commands._options import proposal_temperature

ACCEPTANCE_ALPHAS = (1.0, 2.0, 3.0, 5.0, 10.0)
"""The alphas of the acceptance table (those of the paper's acceptance figures)."""
ACCEPTANCE_MODEL = (8, 4, 1.5)
"""Vocabulary, chunk length and logit scale of the acceptance table's random model (``TabularTokenModel.random``)."""

MAX_FUTURES = 256
"""Largest N of futures: the tabular model holds a table of vocab x vocab conditionals."""
MAX_DECISIONS = 1_000_000


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "pivotal",
        help="CAPS vs the baselines on the paper's negative pivotal window (no download, seconds)",
        description=__doc__.split("\n", 2)[2],  # the docstring without its title line (which has backticks)
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--eps", type=float, default=0.4, help="p(a_good), the first action with one certain future (default 0.4)")
    parser.add_argument("--futures", type=int, default=4, help=f"futures after a_bad, each 1/N likely, 2 to {MAX_FUTURES} (default 4)")
    parser.add_argument("--alphas", type=float, nargs="+", default=[2.0, 4.0], help="CAPS sharpening exponents (default 2 4)")
    parser.add_argument("--proposal-temps", type=proposal_temperature, nargs="+", default=["1/alpha", "alpha"], metavar="T",
                        help="System 2's resampling temperatures, side by side: 1/alpha (the paper's text), alpha (its "
                             "Algorithm 1) or numbers (default both readings: 1/alpha alpha)")  # fmt: skip
    parser.add_argument("--n-mcmc", type=int, default=10, help="System-2 budget N per decision (default 10)")
    parser.add_argument("--decisions", type=int, default=4000, help="independent decisions per method (default 4000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the decisions (default 0)")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    import time

    import torch
    from tqdm import tqdm

    from capsviz.caps import CapsInputError, decode_chunk, preset
    from capsviz.caps.decoder import check_system2_memory
    from capsviz.caps.tabular import PIVOT_GOOD, TabularTokenModel

    from capsviz.commands._options import MAX_N_MCMC, OptionError

    if not (math.isfinite(args.eps) and 0.0 < args.eps < 1.0):
        raise OptionError(f"--eps must be strictly between 0 and 1, got {args.eps!r}")
    if not 2 <= args.futures <= MAX_FUTURES:
        raise OptionError(f"--futures must be in 2..{MAX_FUTURES}, got {args.futures}")
    if not 1 <= args.decisions <= MAX_DECISIONS:
        raise OptionError(f"--decisions must be in 1..{MAX_DECISIONS:,}, got {args.decisions}")
    if not 0 <= args.n_mcmc <= MAX_N_MCMC:
        raise OptionError(f"--n-mcmc must be in 0..{MAX_N_MCMC:,}, got {args.n_mcmc}")
    if not 0 <= args.seed <= (1 << 62) // args.decisions:
        raise OptionError(f"--seed must be in 0..{(1 << 62) // args.decisions:,} with --decisions {args.decisions}, got {args.seed}")
    eps, eps_bad, n_futures = args.eps, 1.0 - args.eps, args.futures
    temps = list(dict.fromkeys(args.proposal_temps))
    try:
        model = TabularTokenModel.pivotal_window(eps, eps_bad, n_futures)
        methods = (
            [
                ("greedy", preset("greedy"), 0.0),
                ("sample (T = 1)", preset("sample"), eps),
                (f"best-of-N (N = {args.n_mcmc})", preset("best_of_n", n_mcmc=args.n_mcmc), None),
                (f"MH alpha = 1 (N = {args.n_mcmc})", preset("mh_alpha1", n_mcmc=args.n_mcmc), eps),
            ]
            + [(f"CAPS a={a:g} T={t} (N = {args.n_mcmc})", preset("caps_always", alpha=a, n_mcmc=args.n_mcmc, proposal_temperature=t), None) for a in args.alphas for t in temps]  # fmt: skip
            + [(f"SMC a={a:g} T={t} (K = {args.n_mcmc})", preset("smc_always", alpha=a, n_mcmc=args.n_mcmc, proposal_temperature=t), None) for a in args.alphas for t in temps]  # fmt: skip
        )
        for _, config, _ in methods:  # refuse a budget beyond the memory before any output
            check_system2_memory(config, args.decisions, model.chunk_len, torch.device("cpu"))
    except CapsInputError as exc:
        print(f"capsviz pivotal: {exc}", file=sys.stderr)
        return 2

    def stationary(alpha: float) -> float:
        return eps**alpha / (eps**alpha + n_futures ** (1 - alpha) * eps_bad**alpha)

    chunk_logp = model.chunk_log_prob(model.all_chunks())
    good_is_top = float(chunk_logp[model.all_chunks()[:, 0] == PIVOT_GOOD].max()) > float(chunk_logp[model.all_chunks()[:, 0] != PIVOT_GOOD].max())
    critical = math.log(n_futures) / (math.log(n_futures) - math.log(eps_bad / eps)) if math.log(n_futures) > math.log(eps_bad / eps) else math.inf
    print(f"Negative pivotal window: a_good p={eps:.2f} -> 1 certain future; a_bad p={eps_bad:.2f} -> {n_futures} futures of p={eps_bad / n_futures:.3f}")
    print(f"p^alpha prefers a_good for alpha > {critical:.3f} (the paper's first-order formula says {math.log(eps_bad / eps) / math.log(n_futures) + 1:.3f})\n")

    rows = []
    seeds = torch.arange(args.decisions) + args.seed * args.decisions
    for name, config, exact in tqdm(methods, desc="methods", unit="method", file=sys.stderr, leave=False):
        start = time.perf_counter()
        decision = decode_chunk(model, torch.zeros(args.decisions), config, seeds=seeds)
        seconds = time.perf_counter() - start
        good = float((decision.tokens[:, 0] == PIVOT_GOOD).double().mean())
        if config.method in ("caps", "smc"):  # SMC: the limit as its particles grow
            exact = stationary(config.alpha)
        elif config.method == "best_of_n" and good_is_top:
            exact = 1 - (1 - eps) ** config.n_mcmc  # any a_good sample wins
        diag = decision.diagnostics
        mh = config.method == "caps"
        rows.append(
            (
                name,
                good,
                exact,
                float(diag.acceptance_rate.mean()) if mh else None,
                float(diag.moves.double().mean()) if mh else None,
                float(diag.distinct_chunks.double().mean()),
                seconds / args.decisions * 1e6,
                decision.model_calls,
            )
        )
    width = max(28, *(len(r[0]) + 1 for r in rows))
    print(f"{'method':<{width}} {'executes a_good':>15} {'exact':>7} {'acceptance':>11} {'moves':>6} {'distinct chunks':>16} {'us/decision':>12} {'model calls':>12}")
    for name, good, exact, accept, moves, distinct, us, calls in rows:
        exact_s = f"{exact:7.3f}" if exact is not None else f"{'-':>7}"
        accept_s = f"{accept:11.2f}" if accept is not None else f"{'-':>11}"
        moves_s = f"{moves:6.2f}" if moves is not None else f"{'-':>6}"
        print(f"{name:<{width}} {good:15.3f} {exact_s} {accept_s} {moves_s} {distinct:16.2f} {us:12.1f} {calls:12d}")
    print(
        f"\n'exact' is the long-run (stationary) probability for MH/CAPS; with N = {args.n_mcmc} steps from the greedy "
        "warm start the chain may not have forgotten a_bad yet (the paper's finite-N sampling bias). "
        "Raise --n-mcmc to watch it converge. Acceptance counts accepted re-proposals of the same chunk; "
        "moves counts only the accepted proposals that changed it. SMC's 'exact' is its limit as K grows. "
        "Model calls are batched calls per batch of decisions (each System-2 method's cost in calls). "
        "T is the temperature System 2 resamples at: 1/alpha is the paper's Method section (q ∝ p^alpha), alpha its "
        "Algorithm 1 (q ∝ p^(1/alpha)); both are exact for p^alpha, and differ in how fast the chain mixes."
    )
    acceptance_table(temps, args.n_mcmc, min(args.decisions, 2000), args.seed)
    return 0


def acceptance_table(temps: list, n_mcmc: int, decisions: int, seed: int) -> None:
    """MH acceptance against alpha for each proposal temperature, on a random tabular model (the shape of the
    paper's acceptance figures: which reading of its proposal reproduces them)."""
    import torch

    from capsviz.caps import CapsConfig, TabularTokenModel, decode_chunk

    vocab, length, scale = ACCEPTANCE_MODEL
    model = TabularTokenModel.random(vocab, length, torch.Generator().manual_seed(seed), scale)
    seeds = torch.arange(decisions) + seed * decisions
    print(f"\nMH acceptance, {n_mcmc} steps from the greedy chunk, {decisions} decisions, on a random model "
          f"(vocab {vocab}, L {length}, logits N(0, {scale:g}^2)):")  # fmt: skip
    print(f"{'proposal T':<12}" + "".join(f"{f'alpha {a:g}':>10}" for a in ACCEPTANCE_ALPHAS))
    for t in temps:
        rates = []
        for alpha in ACCEPTANCE_ALPHAS:
            config = CapsConfig(alpha=alpha, gate="always", n_mcmc=n_mcmc, proposal_temperature=t)
            rates.append(float(decode_chunk(model, torch.zeros(decisions), config, seeds=seeds).diagnostics.acceptance_rate.mean()))
        print(f"{t!s:<12}" + "".join(f"{r:>10.0%}" for r in rates))
