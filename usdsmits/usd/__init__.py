"""USD side of usdsmits (DESIGN §5).

- :mod:`usdsmits.usd.registration`: registers the ``usdSmits`` USD plugin
  (codeless API schemas ``SmitsConversionAPI`` and ``SmitsStandinAPI``) with
  Plug and adds the ``SmitsSurface`` / ``SmitsLayer`` shader definitions to Sdr,
  once per process; ``plugin_dir()`` and ``env_lines()`` tell other ``pxr``
  processes (usdview, usdchecker, farm jobs) where the plugin lives.
- :mod:`usdsmits.usd.summary`: a text summary of the Smits network bound to a
  prim (used by the usdview plugin).
- :mod:`usdsmits.usd.usdview_plugin`: the usdview ``PluginContainer``.

Nothing here imports :mod:`usdsmits.model`.
"""
