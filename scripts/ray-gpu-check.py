"""A short Ray recording on the GPU, verified: for a machine with CUDA (and ray installed).

Run: ``python scripts/ray-gpu-check.py [OUT_DIR] [--episodes 4] [--workers 2] [--gpus-per-worker 0.5]``.
It runs ``capsviz record --backend ray --device cuda`` (a local Ray instance; the workers share the GPU at
``--gpus-per-worker``), then checks that every episode is listed once, in seed order, that every file ends
with Rerun's footer and passes ``rerun rrd verify``, that no partial is listed, and reports how many episodes the CPU
backend decides the same way (GPU arithmetic may break a near tie otherwise).
Exit 0 when everything holds; one line per failed check otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMPARED = ("seed", "success", "steps", "chunks", "gated_chunks", "accepted", "end_reason")


def record(out: Path, device: str, args: argparse.Namespace) -> float:
    cmd = [sys.executable, "-m", "capsviz", "record", "--task", "fork", "--method", "caps", "--gamma", "1.2",
           "--episodes", str(args.episodes), "--no-lookahead", "--out", str(out), "--backend", "ray", "--workers",
           str(args.workers), "--device", device, "--quiet"]  # fmt: skip
    if device == "cuda":
        cmd += ["--gpus-per-worker", str(args.gpus_per_worker)]
    began = time.perf_counter()
    done = subprocess.run(cmd, env=os.environ | {"RAY_AUTH_MODE": "disabled"}, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"ray-gpu-check: {' '.join(cmd)} exited {done.returncode}: {done.stderr.strip()[-2000:]}")
    return time.perf_counter() - began


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path, default=None)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--gpus-per-worker", type=float, default=0.5)
    args = parser.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("ray-gpu-check: no CUDA device here; run it on a machine with a GPU", file=sys.stderr)
        return 2
    from capsviz.trace.rrd import has_footer

    base = args.out or Path(tempfile.mkdtemp(prefix="capsviz-ray-gpu-"))
    gpu_s = record(base / "cuda", "cuda", args)
    cpu_s = record(base / "cpu", "cpu", args)
    failures = []
    tables = {d: json.loads((base / d / "results.json").read_text()) for d in ("cuda", "cpu")}
    rows = tables["cuda"]["per_episode"]
    if [r["seed"] for r in rows] != list(range(args.episodes)):
        failures.append(f"listed seeds {[r['seed'] for r in rows]}, expected 0..{args.episodes - 1} once each")
    if tables["cuda"]["info"]["backend"]["device"] != "cuda":
        failures.append(f"the run's backend says device {tables['cuda']['info']['backend']['device']!r}")
    for r in rows:
        path = base / "cuda" / r["file"]
        if r["file"].endswith(".partial") or not has_footer(path) or path.stat().st_size != r["file_bytes"]:
            failures.append(f"{path}: not a complete file of the listed size")
    rerun = str(Path(sys.executable).parent / "rerun")
    verify = subprocess.run([rerun, "rrd", "verify", *(str(base / "cuda" / r["file"]) for r in rows)], capture_output=True, text=True)
    if verify.returncode != 0:
        failures.append(f"rerun rrd verify: {verify.stderr.strip()[-500:]}")
    same = sum({k: g[k] for k in COMPARED} == {k: c[k] for k in COMPARED} for g, c in zip(rows, tables["cpu"]["per_episode"]))
    # GPU and CPU arithmetic differ in the last bits, so a near tie may decide otherwise: reported, not a failure
    print(f"ray-gpu-check: {same} of {len(rows)} episodes decided as on the CPU ({', '.join(COMPARED)})")
    for line in failures:
        print(f"ray-gpu-check: FAILED: {line}", file=sys.stderr)
    print(f"ray-gpu-check: {torch.cuda.get_device_name(0)}: {args.episodes} episodes on {args.workers} worker(s) at "
          f"{args.gpus_per_worker} GPU each in {gpu_s:.1f} s (cpu: {cpu_s:.1f} s, both including Ray's start); "
          f"{'all checks passed' if not failures else f'{len(failures)} check(s) failed'}; files in {base}")  # fmt: skip
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
