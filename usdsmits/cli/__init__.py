"""The ``usdsmits`` command."""
