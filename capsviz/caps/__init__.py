"""The CAPS decoder: Context-Aware Power Sampling for any autoregressive action-token policy.

Pure torch: nothing here imports a viewer. Wrap a policy as a ``TokenModel``, pick a ``CapsConfig``, call
``decode_chunk``; the returned ``ChunkDecision`` holds the executed chunk and everything behind it.

Names are imported on first use, so that ``capsviz.caps.config`` (the presets and gate metrics the command
line lists in its help) loads without torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from capsviz.caps.config import GATE_METRICS, METHODS, PRESETS, PROPOSAL_TEMPERATURES, CapsConfig, GateMetric, Method, ProposalTemperature, preset
    from capsviz.caps.decision import ChunkDecision, Diagnostics, System2Trace
    from capsviz.caps.decoder import decode_chunk
    from capsviz.caps.errors import CapsInputError
    from capsviz.caps.gate import calibrate_gamma, token_entropy
    from capsviz.caps.gate_metrics import GATES, GateSpec
    from capsviz.caps.mh import acceptance_log_ratio
    from capsviz.caps.model import Context, GraftingPrefixCache, PrefixCacheModel, TokenModel, index_context
    from capsviz.caps.scoring import score_chunk
    from capsviz.caps.tabular import TabularTokenModel

# public name -> the module under capsviz.caps that defines it
_MODULE_OF: dict[str, str] = {
    **dict.fromkeys(("GATE_METRICS", "METHODS", "PRESETS", "PROPOSAL_TEMPERATURES", "CapsConfig", "GateMetric", "Method", "ProposalTemperature", "preset"), "config"),
    **dict.fromkeys(("ChunkDecision", "Diagnostics", "System2Trace"), "decision"),
    "decode_chunk": "decoder",
    "CapsInputError": "errors",
    **dict.fromkeys(("calibrate_gamma", "token_entropy"), "gate"),
    **dict.fromkeys(("GATES", "GateSpec"), "gate_metrics"),
    "acceptance_log_ratio": "mh",
    **dict.fromkeys(("Context", "GraftingPrefixCache", "PrefixCacheModel", "TokenModel", "index_context"), "model"),
    "score_chunk": "scoring",
    "TabularTokenModel": "tabular",
}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'capsviz.caps' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"capsviz.caps.{module}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_MODULE_OF])
