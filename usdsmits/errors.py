"""Errors raised by usdsmits.

``SmitsError`` is a ``ValueError`` so that callers who validate inputs with
``except ValueError`` keep working; its message always names the offending
field (and, for USD input, the file and prim).
"""

__all__ = ["SmitsError"]


class SmitsError(ValueError):
    """Invalid input to the Smits model or one of its readers."""
