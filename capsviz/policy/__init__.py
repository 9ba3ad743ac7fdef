"""Action-token policies: the autoregressive transformer capsviz trains and ships, as a LeRobot policy."""

from capsviz.policy.transformer import ActionTokenTransformer, KVCache, TransformerConfig

__all__ = ["ActionTokenTransformer", "KVCache", "TransformerConfig"]
