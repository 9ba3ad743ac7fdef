"""The main job of capsviz (`make demo` runs it): CAPS against its baselines, on data you can check.

Today it runs the decoder on the paper's negative pivotal window (`capsviz pivotal`); arguments are passed
through, e.g. `python app.py --alphas 2 4 8 --n-mcmc 40`.
"""

from __future__ import annotations

import sys

from capsviz.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["pivotal", *sys.argv[1:]]))
