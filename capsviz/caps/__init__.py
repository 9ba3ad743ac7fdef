"""The CAPS decoder: Context-Aware Power Sampling for any autoregressive action-token policy.

Pure torch: nothing here imports a viewer. Wrap a policy as a ``TokenModel``, pick a ``CapsConfig``, call
``decode_chunk``; the returned ``ChunkDecision`` holds the executed chunk and everything behind it.
"""

from capsviz.caps.config import GATE_METRICS, METHODS, PRESETS, CapsConfig, GateMetric, Method, preset
from capsviz.caps.decision import ChunkDecision, Diagnostics, System2Trace
from capsviz.caps.decoder import decode_chunk
from capsviz.caps.mh import acceptance_log_ratio
from capsviz.caps.errors import CapsInputError
from capsviz.caps.gate import calibrate_gamma, token_entropy
from capsviz.caps.model import Context, GraftingPrefixCache, PrefixCacheModel, TokenModel, index_context
from capsviz.caps.scoring import score_chunk
from capsviz.caps.tabular import TabularTokenModel

__all__ = [
    "GATE_METRICS",
    "METHODS",
    "PRESETS",
    "CapsConfig",
    "CapsInputError",
    "ChunkDecision",
    "Context",
    "Diagnostics",
    "GateMetric",
    "GraftingPrefixCache",
    "Method",
    "PrefixCacheModel",
    "System2Trace",
    "TabularTokenModel",
    "TokenModel",
    "acceptance_log_ratio",
    "calibrate_gamma",
    "decode_chunk",
    "index_context",
    "preset",
    "score_chunk",
    "token_entropy",
]
