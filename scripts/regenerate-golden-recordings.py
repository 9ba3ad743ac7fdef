"""Write tests/artifacts/schema<N>_fork_caps_always_seed0.rrd: one episode recorded by this version's writer.

The reader must keep reading every schema version it supports; each version's file is kept once it is
written (``schema2_fork_greedy.rrd`` was made by the schema-2 writer, which no longer exists), and
tests/test_golden_recordings.py reads them. Write a new one when ``SCHEMA_VERSION`` is bumped, and say so in
the commit message:

    .venv/bin/python scripts/regenerate-golden-recordings.py
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

ARTIFACTS = Path(__file__).resolve().parent.parent / "tests" / "artifacts"
SEED, N_MCMC = 0, 4
"""The seed and N of ``golden_episodes.json``'s ``fork/caps_always`` entry, which the test compares with."""


def main() -> int:
    import torch

    from capsviz.apps.record import record
    from capsviz.caps import preset
    from capsviz.policy.checkpoints import load_policy
    from capsviz.sinks.run_dir import episode_file, prepare_run_dir
    from capsviz.trace.schema import SCHEMA_VERSION

    torch.set_num_threads(1)
    target = ARTIFACTS / f"schema{SCHEMA_VERSION}_fork_caps_always_seed{SEED}.rrd"
    with tempfile.TemporaryDirectory() as tmp:
        out = prepare_run_dir(Path(tmp) / "run", False)
        record("fork", load_policy("fork"), preset("caps_always", n_mcmc=N_MCMC), [SEED], out, method="caps_always",
               policy_name="fork", progress=False)  # fmt: skip
        shutil.copyfile(out / episode_file(0), target)
    print(f"{target} ({target.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
