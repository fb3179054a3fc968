"""Standin baking (DESIGN.md section 7): UV rasterization of the real mesh, dilation, UDIM tiles.

:func:`rasterize` gives, per mesh and UDIM tile, every covered texel with its surface point
(triangle, barycentrics, position, shading frame, st, footprints); :func:`dilate` pads baked images
so MIP levels do not bleed the background; :func:`auto_unwrap` (xatlas) makes UVs for meshes
without them.
"""

from usdsmits.bake.raster import (INSIDE_TOLERANCE, OVERLAP_WARN_SHARE, UDIM_FIRST, UDIM_LAST, BakeWarning,
                                  Raster, RasterReport, TileRaster, default_padding, dilate, rasterize,
                                  tile_origin, udim_tile)
from usdsmits.bake.unwrap import auto_unwrap, xatlas_available

__all__ = ["rasterize", "Raster", "TileRaster", "RasterReport", "BakeWarning", "dilate", "default_padding",
           "udim_tile", "tile_origin", "auto_unwrap", "xatlas_available", "OVERLAP_WARN_SHARE",
           "INSIDE_TOLERANCE", "UDIM_FIRST", "UDIM_LAST"]
