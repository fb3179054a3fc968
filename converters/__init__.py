"""Converters between Smits materials and UsdPreviewSurface / MaterialX (installed as ``usdsmits.converters``).

What exists so far: CPU models of the targets, each with eval and directional albedo, tested against
their specifications' stated behaviour:

- :mod:`.preview_surface`: UsdPreviewSurface as Storm's ``previewSurface.glslfx`` evaluates it
  (``exact=True``, with Storm's constants and epsilons) or as the textbook model it approximates;
- :mod:`.openpbr`: the parts of OpenPBR Surface the conversion uses (base metal/dielectric,
  specular, coat, transmission, thin-walled, emission, geometry_opacity), following MaterialX's
  ``open_pbr_surface`` graph; shared pieces in :mod:`.microfacet`;
- :mod:`.standard_surface`: Autodesk Standard Surface 1.0.1 as MaterialX defines it.

Not written yet: the fitting, the conversions themselves and their reports (see the converters issue).
"""
