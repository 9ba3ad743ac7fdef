"""The one error type the CAPS core raises for bad input."""

from __future__ import annotations


class CapsInputError(ValueError):
    """Bad input to the CAPS core: a wrong config value, a model that breaks the ``TokenModel`` contract
    (NaN/inf logits, a logits shape other than ``[B, vocab_size]``), or tokens out of range.

    The message always names the offending field or call and the value it got."""
