"""The main job of capsviz (`make demo` runs it): the live CAPS demo on the bundled `fork` scene.

It runs 20 episodes of the shipped fork policy under always-on CAPS (N = 10, alpha 2: the configuration
docs/evaluation.md evaluates; the viser panel names it with its evaluated success rate) at real-time pace,
serves the viser view (scene, ghost paths, controls, proposal review) and the Rerun web viewer (gRPC stream
from this process, viewer from the rerun-sdk wheel), prints both URLs and records every episode to
`recordings/live-<time>/`; then it keeps serving until Ctrl-C. Any `capsviz live` option can be added and
wins, e.g. `python app.py --method greedy`, `python app.py --episodes 200 --fast`,
`python app.py --task sequential --method caps` (gated; gamma is calibrated at a 25% trigger rate unless
`--gamma` sets it).

Why always-on on `fork`: on this task the mean-entropy gate at a 25% trigger rate never fires on the
first chunk, where the route is chosen (docs/evaluation.md; `capsviz eval --task fork`).
"""

from __future__ import annotations

import sys

from capsviz.cli import main

DEMO_ARGS = ["live", "--task", "fork", "--method", "caps_always", "--n-mcmc", "10", "--episodes", "20"]
"""N = 10 and alpha 2 (the preset's) are what `capsviz eval` measured: the viser panel shows that figure."""

if __name__ == "__main__":
    raise SystemExit(main([*DEMO_ARGS, *sys.argv[1:]]))
