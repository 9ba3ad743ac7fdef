"""Restore, re-run and branch recorded episodes (schema 3 recordings: ``docs/recording-schema.md``).

- ``recorded``: open a recording for replay, refusing one that cannot be restored (``ReplayError``).
- ``verify``: re-run it from its first state with its decisions and compare everything it recorded.
- ``branch``: from the state at one chunk, run alternatives to the recorded decision to the episode's end.
"""

from __future__ import annotations

from capsviz.replay.recorded import Recorded, ReplayError, load_recorded

__all__ = ["Recorded", "ReplayError", "load_recorded"]
