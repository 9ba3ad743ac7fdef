"""Why did an episode fail: the value of every recorded decision, measured by branching, and the pivotal window.

- ``estimate``: success counts with Wilson 95 % intervals.
- ``analysis``: ``explain_episode`` branches every chunk of a recording and names the pivotal window.
- ``report``: the summary table, the JSON, the PNG plot and the sidecar recording of an ``Explanation``.
"""

from __future__ import annotations

from capsviz.explain.analysis import ChunkValue, Explanation, Option, explain_episode
from capsviz.explain.estimate import Estimate

__all__ = ["ChunkValue", "Estimate", "Explanation", "Option", "explain_episode"]
