"""``capsviz eval``: paired evaluation of greedy, sampling, best-of-N, MH alpha=1, always-on and gated CAPS."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "eval",
        help="paired evaluation of the decoding methods on a bundled task (success, 95%% CI, trigger rate, time)",
        description="Run every method on the same seeds with a trained policy and print success with 95% Wilson "
        "intervals, paired wins/losses against greedy, trigger rate and time per episode relative to greedy.",
    )
    parser.add_argument("--task", required=True, help="bundled task (fork, sequential, stack)")
    parser.add_argument("--policy", default=None, help="checkpoint folder (default: the task's shipped checkpoint)")
    parser.add_argument("--scene", type=Path, default=None, metavar="PATH",
                        help="MJCF file to use instead of the task's bundled scene (scenes/<task>.xml); it must keep "
                             "the task's named parts (bodies, sites, joints, actuators, welds)")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=200, help="paired seeds per method (default 200)")
    parser.add_argument("--methods", nargs="+", default=None, help="method presets (default: all six)")
    parser.add_argument("--n-mcmc", type=int, default=10, help="System-2 budget N (default 10)")
    parser.add_argument("--alpha", type=float, default=2.0, help="CAPS sharpening exponent (default 2)")
    parser.add_argument("--gamma", type=float, default=None, help="gate threshold (default: calibrated on greedy rollouts)")
    parser.add_argument("--trigger-rate", type=float, default=0.25, help="target trigger rate of the calibration (default 0.25)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from capsviz.apps.evaluate import DEFAULT_METHODS, evaluate, format_table
    from capsviz.commands._common import task_method_error
    from capsviz.envs import check_scene
    from capsviz.policy.checkpoints import CheckpointError, load_policy
    from capsviz.sim import SceneError

    methods = tuple(args.methods or DEFAULT_METHODS)
    for method in methods:
        if (error := task_method_error(args.task, method)) is not None:
            print(f"capsviz eval: {error}", file=sys.stderr)
            return 2
    try:
        scene = None if args.scene is None else check_scene(args.task, args.scene)
    except SceneError as exc:
        print(f"capsviz eval: {exc}", file=sys.stderr)
        return 2
    try:
        policy = load_policy(args.policy or args.task, task=args.task)
    except CheckpointError as exc:
        print(f"capsviz eval: {exc}", file=sys.stderr)
        return 2
    results, gamma = evaluate(args.task, policy, methods, args.episodes, n_mcmc=args.n_mcmc, alpha=args.alpha,
                              gamma=args.gamma, target_rate=args.trigger_rate, seed=args.seed, scene=scene)  # fmt: skip
    print(format_table(args.task, results, gamma, scene))
    if args.json:
        args.json.write_text(json.dumps({"task": args.task, "scene": str(scene) if scene else None, "gamma": gamma,
                                         "results": [asdict(r) | {"success_rate": r.success_rate} for r in results]}, indent=2))  # fmt: skip
    return 0
