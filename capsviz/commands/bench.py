"""``capsviz bench NAME [ARGS]``: run one of the benchmarks in ``capsviz.bench``."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from capsviz.bench import BENCHMARKS


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<10} {what}" for name, what in BENCHMARKS.items())
    parser = subparsers.add_parser(
        "bench",
        help=f"run a benchmark ({', '.join(BENCHMARKS)})",
        description=f"Run a benchmark; it prints costs and ratios measured side by side in one run.\n\n{lines}\n\nArguments after NAME go to the benchmark: 'capsviz bench decoder --help'.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("name", choices=sorted(BENCHMARKS), metavar="NAME", help=", ".join(sorted(BENCHMARKS)))
    parser.add_argument("bench_args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"capsviz.bench.{args.name}")
    return int(module.main(args.bench_args) or 0)
