"""Write a study run as a report directory: ``report.md``, ``study.json`` and one PNG per study."""

from __future__ import annotations

import json
import math
from pathlib import Path

from capsviz import palette
from capsviz.apps.study import PROPOSALS, Study, StudyContext, study_document


def write_report(out: Path, ctx: StudyContext, studies: list[Study], seconds: float, pending: tuple[str, ...] = ()) -> list[Path]:
    """Write the report into ``out`` (created); returns the files written. Each file is written whole or not
    at all (a temporary name, then renamed). ``pending`` names the studies still to run, which the report
    lists with the command that continues it."""
    out.mkdir(parents=True, exist_ok=True)
    written = [_write(out / "study.json", json.dumps(study_document(ctx, studies, seconds), indent=2, allow_nan=False) + "\n")]
    for study in studies:
        written.append(_plot(out / f"{study.name}.png", ctx, study))
    written.append(_write(out / "report.md", markdown(ctx, studies, seconds, pending)))
    return written


def verdict_lines(task: str, studies: list[Study]) -> list[str]:
    """The plain-words summary: one line per claim."""
    return [f"[{task}] {v.outcome.upper()}: {v.claim} ({v.evidence})" for s in studies for v in s.verdicts]


def markdown(ctx: StudyContext, studies: list[Study], seconds: float, pending: tuple[str, ...] = ()) -> str:
    lines = [
        f"# The paper's studies on `{ctx.task}`",
        "",
        f"{ctx.episodes} paired seeds from {ctx.seed} per arm (every arm runs the same seeds), N = {ctx.n_mcmc}, "
        f"alpha = {ctx.alpha:g} unless swept; gamma calibrated on greedy rollouts of separate seeds. Costs are seconds "
        f"per control step relative to greedy in the same study (methods interleaved after a warm-up). 95% intervals: "
        f"Wilson for a success rate, Newcombe's score interval for paired proportions (his method 10) for a comparison. "
        f"Running them took {seconds / 60:.1f} min (summed over the runs a `--resume` continued).",
        "",
        *([f"**Not finished**: {', '.join(pending)} still to run; `capsviz study` with the same options and `--resume` runs them and keeps the studies below.", ""] if pending else []),
        "## What reproduces",
        "",
        *(f"- **{v.outcome}**: {v.claim}. {v.evidence}." for s in studies for v in s.verdicts),
    ]
    for study in studies:
        lines += ["", f"## {study.title}", "", f"![{study.name}]({study.name}.png)", "",
                  "| arm | success | 95% CI | vs greedy +/- | trigger | acceptance | cost vs greedy |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in study.results:
            accept = f"{r.acceptance:.0%}" if not math.isnan(r.acceptance) else "-"
            lines.append(f"| {r.method} | {r.success_rate:.1%} | [{r.ci_low:.1%}, {r.ci_high:.1%}] | +{r.wins_vs_greedy} / "
                         f"-{r.losses_vs_greedy} | {r.trigger_rate:.0%} | {accept} | {study.cost(r.method):.2f}x |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _plot(path: Path, ctx: StudyContext, study: Study) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    arms = [r for r in study.results if r.method != "greedy"] if study.parameter else study.results
    greedy = study.result("greedy")
    if study.name == "proposal":  # both proposals against alpha: success, and acceptance on the second axis
        twin = ax.twinx()
        for t, marker in zip(PROPOSALS, "os"):
            swept = [r for r in study.results if r.method in study.parameter and r.method.startswith(f"T={t} ")]
            xs = [study.parameter[r.method] for r in swept]
            ys = [r.success_rate for r in swept]
            err = [[y - r.ci_low for y, r in zip(ys, swept)], [r.ci_high - y for y, r in zip(ys, swept)]]
            ax.errorbar(xs, ys, yerr=err, marker=marker, capsize=3, label=f"success, T = {t}")
            twin.plot(xs, [r.acceptance for r in swept], marker=marker, linestyle="--", color=palette.css(palette.STUDY_SECOND_AXIS),
                      label=f"acceptance, T = {t}")  # fmt: skip
        ax.axhspan(greedy.ci_low, greedy.ci_high, color=palette.css(palette.STUDY_GREEDY_BAND), label=f"greedy {greedy.success_rate:.0%}")
        ax.set_xlabel("alpha (always-on CAPS)")
        twin.set_ylabel("acceptance")
        twin.set_ylim(0, 1.05)
        twin.legend(loc="lower right", fontsize=8)
    elif study.parameter:  # a sweep: success against the swept value, greedy as a band
        xs = [study.parameter[r.method] for r in arms]
        ys = [r.success_rate for r in arms]
        err = [[y - r.ci_low for y, r in zip(ys, arms)], [r.ci_high - y for y, r in zip(ys, arms)]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label="success (95% CI)")
        ax.axhspan(greedy.ci_low, greedy.ci_high, color=palette.css(palette.STUDY_GREEDY_BAND), label=f"greedy {greedy.success_rate:.0%}")
        ax.set_xlabel(next(iter(study.parameter)).split("=")[0])
        twin = ax.twinx()
        if study.name == "alpha":
            twin.plot(xs, [r.acceptance for r in arms], "s--", color=palette.css(palette.STUDY_SECOND_AXIS), label="MH acceptance")
            twin.set_ylabel("acceptance")
        else:
            twin.plot(xs, [study.cost(r.method) for r in arms], "s--", color=palette.css(palette.STUDY_SECOND_AXIS), label="cost vs greedy")
            twin.set_ylabel("cost (x greedy)")
        twin.legend(loc="lower right", fontsize=8)
    else:
        names = [r.method for r in arms]
        ys = [r.success_rate for r in arms]
        err = [[y - r.ci_low for y, r in zip(ys, arms)], [r.ci_high - y for y, r in zip(ys, arms)]]
        ax.bar(names, ys, yerr=err, capsize=3, color=[palette.css(palette.STUDY_GREEDY if n == "greedy" else palette.STUDY_BAR) for n in names])
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success")
    ax.set_title(f"{ctx.task}: {study.title}", fontsize=9)
    ax.legend(loc="upper left", fontsize=8) if study.parameter else None
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def _write(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path
