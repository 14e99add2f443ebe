"""Exception type of the bag helpers."""

from __future__ import annotations


class BagError(RuntimeError):
    """A bag cannot be written, read or salvaged. The message names the file or parameter."""
