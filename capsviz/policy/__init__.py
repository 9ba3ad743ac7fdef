"""Action-token policies: the autoregressive transformer capsviz trains and ships (``token_policy``, run
without LeRobot; ``modeling_caps_token``, the same module as a LeRobot policy for training)."""

from capsviz.policy.transformer import ActionTokenTransformer, KVCache, TransformerConfig

__all__ = ["ActionTokenTransformer", "KVCache", "TransformerConfig"]
