"""capsviz study: the paper's studies on a bundled task, written as a report directory.

Runs, each as one paired evaluation with greedy alongside (the same seeds for every arm):
  ablation   greedy, temperature-1 sampling, best-of-N, MH at alpha = 1, always-on and gated CAPS (and SMC)
  alpha      always-on CAPS at alpha = 1, 2, 3, 5, 10: success and MH acceptance
  n          gated CAPS at N = 1, 5, 10, 20: success and cost
  metric     gated CAPS gated by mean entropy, max entropy, min probability and at random, at equal trigger rate
  threshold  gated CAPS at trigger rates 10% to 40%
and prints which of the paper's claims reproduce on this task, in plain words. DIR gets report.md, study.json
and one PNG per study, and report.md records how long the run took. The report is rewritten as each study
finishes, so a run cut short keeps the studies it finished; --resume continues it.

QUICK_TIME
"""

from __future__ import annotations

import argparse
import sys
import textwrap
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from capsviz.commands._options import path_arg

if TYPE_CHECKING:
    from capsviz.apps.study import Study, StudyContext

QUICK_EPISODES, FULL_EPISODES = 40, 200
QUICK_TIME = (
    "--quick on fork took 1.4 min on the 2-core CPU machine at load average 1 (29 arms of 40 seeds, plus 150 "
    "greedy calibration episodes). The full run (200 seeds per arm) took 3.1 min on fork at load 1, and at load 2-6 "
    "13.4 min on fork, 14.2 on stack, 36.9 on sequential and 99.5 on sort, whose episodes run up to 180 steps "
    "(fork's about 30); a cut run continues with --resume."
)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from capsviz.commands._options import SCENE_HELP, THREADS_HELP

    parser = subparsers.add_parser(
        "study",
        help="the paper's ablation, alpha / N / metric sweeps and threshold sensitivity on a bundled task",
        description=__doc__.replace("QUICK_TIME", textwrap.fill(f"Time: {QUICK_TIME}", 110)),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, metavar="TASK", help="bundled task: {tasks}")
    parser.add_argument("--out", type=path_arg, required=True, metavar="DIR", help="report directory (created)")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_EPISODES} seeds per arm instead of {FULL_EPISODES}")
    parser.add_argument("--episodes", type=int, default=None, metavar="N",
                        help=f"paired seeds per arm (default {FULL_EPISODES}, {QUICK_EPISODES} with --quick)")  # fmt: skip
    parser.add_argument("--studies", nargs="+", default=None, metavar="NAME",
                        help="which studies (default all): ablation, alpha, proposal, n, metric, threshold")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--n-mcmc", type=int, default=10, metavar="N", help="System-2 budget N where not swept (default 10)")
    parser.add_argument("--alpha", type=float, default=2.0, help="sharpening exponent where not swept (default 2)")
    parser.add_argument("--policy", default=None, help="checkpoint folder (default: the task's shipped checkpoint)")
    parser.add_argument("--scene", type=path_arg, default=None, metavar="PATH", help=SCENE_HELP)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="policy device (default cpu)")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help=THREADS_HELP)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing report in DIR")
    parser.add_argument("--resume", action="store_true",
                        help="continue the report in DIR: keep its finished studies, run the rest (the same options)")  # fmt: skip
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.caps.config import MAX_ALPHA
    from capsviz.commands._options import MAX_N_MCMC, OptionError, check_episodes, check_output_dir, check_threads, load_run
    from capsviz.envs.registry import TASKS

    names = ("ablation", "alpha", "proposal", "n", "metric", "threshold")
    if args.task not in TASKS:
        raise OptionError(f"unknown task {args.task!r}; valid tasks: {', '.join(TASKS)}")
    studies = tuple(dict.fromkeys(args.studies)) if args.studies else names
    unknown = [s for s in studies if s not in names]
    if unknown:
        raise OptionError(f"unknown study {unknown[0]!r}; choose from {', '.join(names)}")
    episodes = args.episodes if args.episodes is not None else QUICK_EPISODES if args.quick else FULL_EPISODES
    check_episodes(episodes, args.seed)
    check_threads(args.threads)
    if episodes < 2:
        raise OptionError("--episodes must be at least 2 (paired intervals need two seeds)")
    if not 1 <= args.n_mcmc <= MAX_N_MCMC:
        raise OptionError(f"--n-mcmc must be in 1..{MAX_N_MCMC:,}, got {args.n_mcmc}")
    if not 1.0 <= args.alpha <= MAX_ALPHA:  # also refuses NaN
        raise OptionError(f"--alpha must be in [1, {MAX_ALPHA:g}], got {args.alpha}")
    if args.resume and args.overwrite:
        raise OptionError("--resume keeps the report in --out and --overwrite replaces it: pass one of them")
    check_output_dir(args.out, "--out")
    if (args.out / "report.md").exists() and not (args.overwrite or args.resume):
        raise OptionError(f"--out {args.out} already holds a report; pass --resume to continue it, --overwrite to replace it, "
                          f"or choose another DIR")  # fmt: skip
    from capsviz.sinks.run_dir import RunDirError, RunLock, make_writable

    try:
        if args.out.is_dir():
            RunLock.check_free(args.out)  # refused now, not after loading the policy
        scene, policy = load_run(args)
        make_writable(args.out)
        lock = RunLock(args.out)  # one study writing the report at a time; held until this process ends
        lock.acquire()
    except RunDirError as exc:
        raise OptionError(str(exc)) from None

    from capsviz.apps.study import StudyContext, run_studies
    from capsviz.apps.study_report import verdict_lines, write_report

    ctx = StudyContext(args.task, policy, episodes, args.seed, args.n_mcmc, args.alpha, scene, progress=True)
    done, earlier = _finished(args.out, ctx) if args.resume else ([], 0.0)
    if done:
        print(f"capsviz study: --resume keeps {', '.join(s.name for s in done)} from {args.out / 'study.json'}", file=sys.stderr)
    began = time.perf_counter()

    def save(finished: list[Study]) -> None:
        names = {s.name for s in finished}
        write_report(args.out, ctx, finished, earlier + time.perf_counter() - began, tuple(s for s in studies if s not in names))

    results = run_studies(ctx, studies, done, on_finished=save)
    seconds = earlier + time.perf_counter() - began
    for line in verdict_lines(args.task, results):
        print(line)
    written = write_report(args.out, ctx, results, seconds)
    print(f"capsviz study: {len(written)} files in {args.out} ({seconds / 60:.1f} min)", file=sys.stderr)
    lock.release()
    return 0


def _finished(out: Path, ctx: StudyContext) -> tuple[list[Study], float]:
    """The studies a report in ``out`` finished and the seconds they took, for --resume (none without a
    study.json); one clear error when its study.json is unreadable or was run with other options."""
    import json

    from capsviz.apps.study import run_parameters, studies_from_document
    from capsviz.commands._options import OptionError

    path = out / "study.json"
    if not path.exists():
        return [], 0.0
    try:
        doc = json.loads(path.read_text())
        studies = studies_from_document(doc)
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise OptionError(f"--resume: {path} is not a study report capsviz can read ({error}); pass --overwrite to start again") from None
    ours = run_parameters(ctx)
    differ = [f"{k} {doc.get(k)!r} (now {ours[k]!r})" for k in ours if doc.get(k) != ours[k]]
    if differ:
        raise OptionError(f"--resume: {path} was run with other options: {', '.join(differ)}; pass the same options, "
                          f"or --overwrite to start again")  # fmt: skip
    return studies, float(doc.get("seconds") or 0.0)
