"""capsviz: run an action-token policy under Context-Aware Power Sampling (CAPS) and see every decision.

Layers, each importing only the ones before it:

- ``capsviz.caps``: the CAPS decoder (pure torch; no viewer imports).
- ``capsviz.commands`` and ``capsviz.cli``: the ``capsviz`` command line.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("capsviz")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
