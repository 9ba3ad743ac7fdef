"""capsviz: run an action-token policy under Context-Aware Power Sampling (CAPS) and see every decision.

Layers, each importing only the ones before it:

- ``capsviz.caps``: the CAPS decoder (pure torch; no viewer imports).
- ``capsviz.Recorder`` (``capsviz.apps.instrument``): CAPS and a recording inside your own control loop.
- ``capsviz.commands`` and ``capsviz.cli``: the ``capsviz`` command line.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from capsviz.apps.instrument import Recorder

try:
    __version__ = version("capsviz")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"


__all__ = ["Recorder", "__version__"]


def __getattr__(name: str) -> Any:
    """``capsviz.Recorder`` on first use: importing capsviz itself stays cheap (the CLI does, for --help)."""
    if name == "Recorder":
        from capsviz.apps.instrument import Recorder

        return Recorder
    raise AttributeError(f"module 'capsviz' has no attribute {name!r}")
