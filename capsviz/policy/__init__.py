"""Action-token policies: the autoregressive transformer that capsviz trains and ships."""

from capsviz.policy.transformer import ActionTokenTransformer, TransformerConfig

__all__ = ["ActionTokenTransformer", "TransformerConfig"]
