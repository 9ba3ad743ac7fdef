"""``capsviz eval``: paired evaluation of greedy, sampling, best-of-N, MH alpha=1, always-on and gated CAPS."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from capsviz.commands._backend import add_backend_options
from capsviz.commands._options import add_run_options, path_arg

if TYPE_CHECKING:
    from capsviz.apps.distributed import EvalInterrupted

EVAL_INFO = "eval_info.json"
"""The file ``--output-dir`` writes (lerobot-eval's name)."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "eval",
        help="paired evaluation of the decoding methods on a bundled task (success, 95%% CI, trigger rate, time)",
        description="Run every method on the same seeds with a trained policy and print success with 95% Wilson "
        "intervals, paired wins/losses against greedy, trigger rate and time per episode relative to greedy "
        "(timed after a warm-up, the methods interleaved block by block).",
    )
    add_run_options(parser, many_methods=True, episodes_default=200, episodes_help="paired seeds per method",
                    n_mcmc_default=10, alpha_default=2.0)  # fmt: skip
    parser.add_argument("--json", type=path_arg, default=None, metavar="FILE", help="also write the results to this JSON file")
    parser.add_argument("--output-dir", type=path_arg, default=None, metavar="DIR",
                        help=f"also write the results to DIR/{EVAL_INFO}, as lerobot-eval does (created); with --backend ray "
                             "also every episode's row as it ends, so that the same command resumes a killed run")  # fmt: skip
    add_backend_options(parser, resume="--output-dir")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.commands._options import OptionError, build_config, check_output_dir, check_output_file, check_run_options, load_run

    from capsviz.commands._backend import check_backend_options

    backend = check_backend_options(args)
    if args.resume and backend is None and args.output_dir is not None:  # a local evaluation keeps no rows to go on from
        raise OptionError("--resume needs --backend ray (a local evaluation writes its rows at the end only)")
    if args.resume and args.output_dir is None:
        raise OptionError("--resume needs --output-dir (the directory of the evaluation to go on with)")
    check_run_options(args)
    methods = tuple(dict.fromkeys(args.methods)) if args.methods else None
    for method in methods or ():
        build_config(args, method)  # a bad combination of the run options fails here, before any episode
    if args.json is not None:
        check_output_file(args.json, "--json")
    if args.output_dir is not None:
        check_output_dir(args.output_dir, "--output-dir")
        check_output_file(args.output_dir / EVAL_INFO, "--output-dir")
    scene, policy = load_run(args)
    from capsviz.apps.evaluate import DEFAULT_METHODS, eval_document, evaluate, format_table

    methods = methods or DEFAULT_METHODS
    run_configs: Any = None
    failed: tuple[type[Exception], ...]
    refused: tuple[type[Exception], ...]
    interrupted: tuple[type[EvalInterrupted], ...]
    if backend is not None:  # the episodes on Ray workers (gamma is still calibrated here)
        from capsviz.apps.distributed import EvalInterrupted, NothingToResume, WorkerFailed, evaluate_configs_distributed, load_args_of
        from capsviz.sinks.run_dir import RunDirError

        identity = {"policy": str(args.policy or args.task), "env": args.env}
        run_configs = evaluate_configs_distributed(backend, load_args_of(args), output_dir=args.output_dir, resume=args.resume, identity=identity)
        failed, refused, interrupted = (WorkerFailed,), (NothingToResume, RunDirError), (EvalInterrupted,)
    else:
        failed, refused, interrupted = (), (), ()
    try:
        results, gamma, episodes = evaluate(args.task, policy, methods, args.episodes, n_mcmc=args.n_mcmc, alpha=args.alpha,
                                            gamma=args.gamma, gate=args.gate, proposal_temperature=args.proposal_temp, target_rate=args.trigger_rate, seed=args.seed,
                                            scene=scene, run_configs=run_configs)  # fmt: skip
    except failed as exc:  # a Ray worker failed: one line
        print(f"capsviz eval: error: {exc}", file=sys.stderr)
        return 1
    except interrupted as exc:  # as record does: the signal's exit status, the finished rows kept
        print(f"capsviz eval: {exc}", file=sys.stderr)
        return 128 + exc.signum
    except refused as exc:  # another driver runs this evaluation, nothing to resume, --output-dir not writable
        raise OptionError(" ".join(str(exc).split())) from None
    print(format_table(args.task, results, gamma, scene, gate=args.gate))
    if any(e.success is None for runs in episodes.values() for e in runs):
        print(f"note: {args.task} reports no success (no info['success'] or info['is_success']): the success columns count "
              "none; compare the methods on trigger rate, acceptance and time, or add the signal to your env's info")  # fmt: skip
    text = json.dumps(eval_document(args.task, results, gamma, episodes, scene=scene, gate=args.gate), indent=2, allow_nan=False)
    if args.json is not None:
        _write(args.json, text)
    if args.output_dir is not None:
        args.output_dir.mkdir(parents=True, exist_ok=True)
        _write(args.output_dir / EVAL_INFO, text)
    return 0


def _write(path: Path, text: str) -> None:
    """Write ``text`` whole or not at all: a temporary file beside ``path``, then renamed over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
