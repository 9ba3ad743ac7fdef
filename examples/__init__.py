"""Runnable examples of capsviz on pieces it did not write (``python -m examples.<name>``)."""
