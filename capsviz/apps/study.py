"""The paper's studies on a bundled task: the ablation, the alpha / N / metric sweeps and threshold sensitivity.

Each study is one paired evaluation (``evaluate_configs``: the same seeds for every arm, methods interleaved
after a warm-up), with greedy as an arm so that every cost is a ratio to greedy measured in the same run.
Each study ends in a verdict per claim of the paper: *reproduces*, *does not reproduce* or *inconclusive*
(the paired 95% interval of the difference includes zero), worded plainly in the report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from capsviz.apps.evaluate import (
    CALIBRATION_EPISODES,
    TARGET_RATE,
    MethodResult,
    calibration_values,
    evaluate_configs,
    wilson_interval,
)
from capsviz.caps import CapsConfig, calibrate_gamma, preset
from capsviz.caps.config import GateMetric, ProposalTemperature
from capsviz.caps.gate_metrics import THRESHOLDED_GATES
from capsviz.runtime import EpisodeEnded

ALPHAS = (1.0, 2.0, 3.0, 5.0, 10.0)
PAPER_ACCEPTANCE = {1.0: 0.85, 2.0: 0.42, 3.0: 0.31, 5.0: 0.18, 10.0: 0.05}
"""MH acceptance rate the paper reports at each alpha."""
N_VALUES = (1, 5, 10, 20)
PAPER_COST = {1: 1.2, 20: 5.8}
"""CAPS's cost relative to greedy the paper reports at N = 1 and N = 20."""
METRICS: tuple[GateMetric, ...] = ("mean_entropy", "max_entropy", "min_prob", "random")
TRIGGER_RATES = (0.10, 0.15, 0.20, 0.25, 0.30, 0.40)
PAPER_THRESHOLD_BAND = 0.015
"""The paper: success stays within +-1.5 points for trigger rates of 15% to 30%."""


@dataclass(frozen=True)
class Verdict:
    """One of the paper's claims against this run."""

    claim: str
    outcome: str
    """``reproduces``, ``does not reproduce`` or ``inconclusive``."""
    evidence: str


@dataclass
class Study:
    """One study: its arms' results (greedy first) and the verdicts on the paper's claims."""

    name: str
    title: str
    results: list[MethodResult]
    parameter: dict[str, float] = field(default_factory=dict)
    """Arm label -> the swept value (alpha, N, trigger rate), where the study sweeps one."""
    verdicts: list[Verdict] = field(default_factory=list)
    per_episode: dict[str, list[bool]] = field(default_factory=dict)
    """Arm label -> success per seed, in seed order (paired across arms)."""

    def result(self, label: str) -> MethodResult:
        return next(r for r in self.results if r.method == label)

    def cost(self, label: str) -> float:
        """Seconds per control step relative to greedy in the same run (a method that fails more runs longer
        episodes, so time per episode would not compare costs)."""
        return self.result(label).seconds_per_step / self.result("greedy").seconds_per_step


def paired_difference(a: list[bool], b: list[bool], z: float = 1.96) -> tuple[float, float, float]:
    """Mean of ``a - b`` over paired seeds and its 95% interval: Newcombe's score interval for a difference of
    paired proportions (his method 10: the two success rates' Wilson intervals combined with the pairs'
    correlation). Unlike the normal approximation of the differences, it keeps a width when every seed
    agrees (with 4 seeds all won by both arms the difference is 0 in [-49%, +49%], not [0, 0])."""
    n = len(a)
    both = sum(x and y for x, y in zip(a, b, strict=True))
    only_a = sum(x and not y for x, y in zip(a, b, strict=True))
    only_b = sum(y and not x for x, y in zip(a, b, strict=True))
    neither = n - both - only_a - only_b
    p1, p2 = (both + only_a) / n, (both + only_b) / n
    (l1, u1), (l2, u2) = wilson_interval(both + only_a, n, z), wilson_interval(both + only_b, n, z)
    margins = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = (both * neither - only_a * only_b) / math.sqrt(margins) if margins > 0 else 0.0
    below = math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    above = math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    mean = p1 - p2
    return mean, max(mean - below, -1.0), min(mean + above, 1.0)


def compare(study: Study, better: str, worse: str, claim: str) -> Verdict:
    """Verdict on "``better`` succeeds more often than ``worse``" from the paired seeds."""
    ours, theirs = study.per_episode[better], study.per_episode[worse]
    mean, low, high = paired_difference(ours, theirs)
    agree = " (all seeds agree)" if ours == theirs else ""
    evidence = f"{better} {study.result(better).success_rate:.1%} vs {worse} {study.result(worse).success_rate:.1%}: " \
               f"difference {mean:+.1%} [{low:+.1%}, {high:+.1%}] over {len(ours)} paired seeds{agree}"  # fmt: skip
    outcome = "reproduces" if low > 0 else "does not reproduce" if high < 0 else "inconclusive"
    return Verdict(claim, outcome, evidence)


@dataclass
class StudyContext:
    """What every study of one run shares."""

    task: str
    policy: object
    episodes: int
    seed: int
    n_mcmc: int
    alpha: float
    scene: str | Path | None
    progress: bool
    gate_values: dict[str, list[float]] = field(default_factory=dict)

    def gamma(self, gate: GateMetric, rate: float) -> float:
        """gamma of ``gate`` at trigger ``rate``, from one set of greedy calibration rollouts per metric."""
        if gate not in self.gate_values:
            self.gate_values[gate], _ = calibration_values(self.task, self.policy, CALIBRATION_EPISODES, gate, self.scene)
        return calibrate_gamma(torch.tensor(self.gate_values[gate]), rate, gate)

    def run(self, name: str, title: str, configs: dict[str, CapsConfig], parameter: dict[str, float] | None = None) -> Study:
        results, per_method = evaluate_configs(self.task, self.policy, {"greedy": preset("greedy"), **configs}, self.episodes,
                                               seed=self.seed, progress=self.progress, scene=self.scene,
                                               desc=f"study {self.task}: {name}")  # fmt: skip
        return Study(name, title, results, parameter or {}, per_episode=_successes(per_method))


def _successes(per_method: dict[str, list[EpisodeEnded]]) -> dict[str, list[bool]]:
    return {name: [bool(e.success) for e in sorted(runs, key=lambda e: e.seed)] for name, runs in per_method.items()}


def ablation(ctx: StudyContext) -> Study:
    gamma = ctx.gamma("mean_entropy", TARGET_RATE)
    n, a = ctx.n_mcmc, ctx.alpha
    configs = {
        "sample": preset("sample"),
        "best_of_n": preset("best_of_n", n_mcmc=n),
        "mh_alpha1": preset("mh_alpha1", n_mcmc=n),
        "caps_always": preset("caps_always", n_mcmc=n, alpha=a),
        "caps": preset("caps", n_mcmc=n, alpha=a, gamma=gamma),
        "smc_always": preset("smc_always", n_mcmc=n, alpha=a),
        "caps_smc": preset("caps_smc", n_mcmc=n, alpha=a, gamma=gamma),
    }
    study = ctx.run("ablation", f"Ablation (N = {n}, alpha = {a:g}, gated at {TARGET_RATE:.0%} trigger rate)", configs)
    study.verdicts = [
        compare(study, "caps", "greedy", "gated CAPS succeeds more often than greedy decoding"),
        compare(study, "caps", "best_of_n", "gated CAPS succeeds more often than best-of-N"),
        compare(study, "caps_always", "mh_alpha1", "sharpening (alpha > 1) helps: always-on CAPS beats MH at alpha = 1"),
        compare(study, "caps", "sample", "gated CAPS succeeds more often than temperature-1 sampling"),
        compare(study, "caps_smc", "caps", "(not in the paper) SMC behind the same gate beats MH behind it"),
    ]
    gated = study.result("caps")
    study.verdicts.append(Verdict(
        "gated CAPS costs far less than always-on search", "reproduces" if study.cost("caps") < study.cost("caps_always") else "does not reproduce",
        f"gated {study.cost('caps'):.2f}x greedy at {gated.trigger_rate:.0%} trigger rate, always-on {study.cost('caps_always'):.2f}x"))  # fmt: skip
    return study


def alpha_sweep(ctx: StudyContext) -> Study:
    configs = {f"alpha={a:g}": preset("caps_always", n_mcmc=ctx.n_mcmc, alpha=a) for a in ALPHAS}
    study = ctx.run("alpha", f"Sharpening exponent alpha (always-on CAPS, N = {ctx.n_mcmc})", configs,
                    {f"alpha={a:g}": a for a in ALPHAS})  # fmt: skip
    rates = [study.result(f"alpha={a:g}").acceptance for a in ALPHAS]
    falling = all(x >= y for x, y in zip(rates, rates[1:]))
    ours = ", ".join(f"{r:.0%}" for r in rates)
    paper = ", ".join(f"{PAPER_ACCEPTANCE[a]:.0%}" for a in ALPHAS)
    study.verdicts = [
        Verdict("MH acceptance falls as alpha grows", "reproduces" if falling else "does not reproduce", f"acceptance at alpha {', '.join(f'{a:g}' for a in ALPHAS)}: {ours} (paper: {paper})")
    ]
    best = max(ALPHAS[1:], key=lambda a: study.result(f"alpha={a:g}").success_rate)
    study.verdicts.append(compare(study, f"alpha={best:g}", "alpha=1", f"sharpening helps: the best alpha ({best:g}) beats alpha = 1"))
    return study


def n_sweep(ctx: StudyContext) -> Study:
    gamma = ctx.gamma("mean_entropy", TARGET_RATE)
    configs = {f"N={n}": preset("caps", n_mcmc=n, alpha=ctx.alpha, gamma=gamma) for n in N_VALUES}
    study = ctx.run("n", f"System-2 budget N (gated CAPS, alpha = {ctx.alpha:g})", configs, {f"N={n}": n for n in N_VALUES})
    costs = [study.cost(f"N={n}") for n in N_VALUES]
    rising = all(x <= y for x, y in zip(costs, costs[1:]))
    study.verdicts = [
        Verdict("cost rises with N", "reproduces" if rising else "does not reproduce",
                f"cost at N {', '.join(map(str, N_VALUES))}: {', '.join(f'{c:.2f}x' for c in costs)} greedy "
                f"(paper: {PAPER_COST[1]}x at N = 1, {PAPER_COST[20]}x at N = 20)"),
        compare(study, f"N={N_VALUES[-1]}", f"N={N_VALUES[0]}", f"more steps help: N = {N_VALUES[-1]} beats N = {N_VALUES[0]}"),
    ]  # fmt: skip
    return study


def metric_sweep(ctx: StudyContext) -> Study:
    configs: dict[str, CapsConfig] = {}
    for metric in METRICS:
        if metric in THRESHOLDED_GATES:
            configs[metric] = preset("caps", gate=metric, n_mcmc=ctx.n_mcmc, alpha=ctx.alpha, gamma=ctx.gamma(metric, TARGET_RATE))
        else:
            configs[metric] = preset("caps", gate=metric, gate_rate=TARGET_RATE, n_mcmc=ctx.n_mcmc, alpha=ctx.alpha)
    study = ctx.run("metric", f"Uncertainty metric at equal trigger rate ({TARGET_RATE:.0%}, gated CAPS)", configs)
    study.verdicts = [compare(study, "mean_entropy", other, f"mean entropy gates better than {other} at equal trigger rate")
                      for other in METRICS if other != "mean_entropy"]  # fmt: skip
    return study


def threshold_sweep(ctx: StudyContext) -> Study:
    configs = {f"rate={r:.0%}": preset("caps", n_mcmc=ctx.n_mcmc, alpha=ctx.alpha, gamma=ctx.gamma("mean_entropy", r))
               for r in TRIGGER_RATES}  # fmt: skip
    study = ctx.run("threshold", "Threshold sensitivity (gated CAPS, mean entropy)", configs,
                    {f"rate={r:.0%}": r for r in TRIGGER_RATES})  # fmt: skip
    band = [study.result(f"rate={r:.0%}").success_rate for r in TRIGGER_RATES if 0.15 <= r <= 0.30]
    spread = max(band) - min(band)
    study.verdicts = [Verdict(
        f"success stays within +-{PAPER_THRESHOLD_BAND:.1%} for trigger rates 15-30%",
        "reproduces" if spread <= 2 * PAPER_THRESHOLD_BAND else "does not reproduce",
        f"success from {min(band):.1%} to {max(band):.1%} over 15-30% (spread {spread:.1%}); with "
        f"{ctx.episodes} seeds one seed is {1 / ctx.episodes:.1%}")]  # fmt: skip
    return study


PROPOSALS: tuple[ProposalTemperature, ...] = ("1/alpha", "alpha")
"""The paper's two proposals: its Method section's temperature 1/alpha and its Algorithm 1's high temperature."""


def proposal_sweep(ctx: StudyContext) -> Study:
    """Both readings of the paper's proposal against alpha (always-on CAPS) and behind the gate: which one gives
    the paper's acceptance figures, and which one works better here."""
    gamma = ctx.gamma("mean_entropy", TARGET_RATE)
    alphas = ALPHAS[1:]  # at alpha = 1 both proposals are temperature 1
    configs: dict[str, CapsConfig] = {}
    for t in PROPOSALS:
        configs |= {f"T={t} alpha={a:g}": preset("caps_always", n_mcmc=ctx.n_mcmc, alpha=a, proposal_temperature=t) for a in alphas}
        configs[f"caps T={t}"] = preset("caps", n_mcmc=ctx.n_mcmc, alpha=ctx.alpha, gamma=gamma, proposal_temperature=t)
    study = ctx.run("proposal", f"The paper's two proposals (T = 1/alpha: its text; T = alpha: its Algorithm 1), N = {ctx.n_mcmc}",
                    configs, {f"T={t} alpha={a:g}": a for t in PROPOSALS for a in alphas})  # fmt: skip
    paper = [PAPER_ACCEPTANCE[a] for a in alphas]
    gaps = {}
    for t in PROPOSALS:
        rates = [study.result(f"T={t} alpha={a:g}").acceptance for a in alphas]
        changed = [study.result(f"T={t} alpha={a:g}").changed_chunk_rate for a in alphas]
        gaps[t] = sum(abs(r - q) for r, q in zip(rates, paper)) / len(alphas)
        falling = all(x >= y for x, y in zip(rates, rates[1:]))
        study.verdicts.append(Verdict(
            f"MH acceptance falls as alpha grows (T = {t})", "reproduces" if falling else "does not reproduce",
            f"acceptance at alpha {', '.join(f'{a:g}' for a in alphas)}: {', '.join(f'{r:.0%}' for r in rates)} (paper: "
            f"{', '.join(f'{q:.0%}' for q in paper)}); chunks changed {', '.join(f'{c:.0%}' for c in changed)}"))  # fmt: skip
    closer = min(PROPOSALS, key=lambda t: gaps[t])
    study.verdicts.append(Verdict(
        "the paper's acceptance figures come from its Algorithm 1 (T = alpha), not its text (T = 1/alpha)",
        "reproduces" if closer == "alpha" else "does not reproduce",
        f"mean distance to the paper's acceptance over alpha {', '.join(f'{a:g}' for a in alphas)}: "
        + ", ".join(f"T = {t} {gaps[t]:.0%}" for t in PROPOSALS)))  # fmt: skip
    study.verdicts.append(compare(study, f"T=alpha alpha={ctx.alpha:g}", f"T=1/alpha alpha={ctx.alpha:g}",
                                  f"always-on CAPS at alpha = {ctx.alpha:g}: Algorithm 1's proposal beats the text's"))  # fmt: skip
    gated = compare(study, "caps T=alpha", "caps T=1/alpha", "gated CAPS: Algorithm 1's proposal beats the text's")
    study.verdicts.append(replace(gated, evidence=f"{gated.evidence}; cost {study.cost('caps T=alpha'):.2f}x and "
                                  f"{study.cost('caps T=1/alpha'):.2f}x greedy at {study.result('caps T=alpha').trigger_rate:.0%} "
                                  f"and {study.result('caps T=1/alpha').trigger_rate:.0%} trigger rate"))  # fmt: skip
    return study


STUDIES: dict[str, Callable[[StudyContext], Study]] = {
    "ablation": ablation,
    "alpha": alpha_sweep,
    "proposal": proposal_sweep,
    "n": n_sweep,
    "metric": metric_sweep,
    "threshold": threshold_sweep,
}
"""Every study by name, in report order."""


def run_studies(ctx: StudyContext, names: tuple[str, ...] = tuple(STUDIES), done: list[Study] | None = None, on_finished: Callable[[list[Study]], None] | None = None) -> list[Study]:
    """Run the studies ``names`` that ``done`` (finished earlier, e.g. read back by ``studies_from_document``)
    does not hold; after each one, ``on_finished`` gets every finished study so far, in report order, so that a
    run cut short keeps what it finished."""
    finished = {s.name: s for s in done or []}
    for name in names:
        if name in finished:
            continue
        finished[name] = STUDIES[name](ctx)
        if on_finished is not None:
            on_finished(in_report_order(finished.values()))
    return in_report_order(finished.values())


def in_report_order(studies: Iterable[Study]) -> list[Study]:
    order = list(STUDIES)
    return sorted(studies, key=lambda s: order.index(s.name))


def run_parameters(ctx: StudyContext) -> dict:
    """What a report records of its run, and what a continued run must share with the run it continues."""
    return {"task": ctx.task, "episodes": ctx.episodes, "seed": ctx.seed, "n_mcmc": ctx.n_mcmc, "alpha": ctx.alpha,
            "scene": str(ctx.scene) if ctx.scene else None}  # fmt: skip


def studies_from_document(doc: dict) -> list[Study]:
    """The studies of a ``study_document`` (a report's study.json), as they were run."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(MethodResult)}
    nan = float("nan")
    studies = []
    for s in doc["studies"]:
        if "per_episode" not in s:
            raise ValueError("it was written before reports kept each seed's outcome, so its verdicts cannot be extended")
        kept: list[dict[str, Any]] = [{k: (nan if v is None else v) for k, v in r.items() if k in fields} for r in s["results"]]
        results = [MethodResult(**r) for r in kept]
        verdicts = [Verdict(**v) for v in s["verdicts"]]
        studies.append(Study(s["name"], s["title"], results, s["parameter"], verdicts, s["per_episode"]))
    return studies


def study_document(ctx: StudyContext, studies: list[Study], seconds: float) -> dict:
    """The studies as one JSON-ready document (NaN written as null)."""
    from capsviz.apps.evaluate import _without_nan

    return _without_nan({
        **run_parameters(ctx), "seconds": seconds,
        "studies": [{
            "name": s.name, "title": s.title,
            "results": [asdict(r) | {"success_rate": r.success_rate, "cost_vs_greedy": s.cost(r.method)} for r in s.results],
            "parameter": s.parameter,
            "verdicts": [asdict(v) for v in s.verdicts],
            "per_episode": s.per_episode,
        } for s in studies],
    })  # fmt: skip
