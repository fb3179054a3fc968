"""Converters between Smits materials and UsdPreviewSurface / MaterialX.

Installed as ``usdsmits.converters``. Not implemented yet: see the
converters issue. Importing this package gives nothing but this note.
"""
