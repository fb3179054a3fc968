"""Pattern nodes that drive Smits layer inputs: UsdUVTexture, UsdPrimvarReader_*,
UsdTransform2d, evaluated over :class:`ShadingPoints` (OpenImageIO for images)."""

from usdsmits.patterns.colorspace import (
    CHROMATIC_ADAPTATION, WORKING_SPACES, convert_linear, rgb_matrix, srgb_decode,
    srgb_encode, to_working_space,
)
from usdsmits.patterns.mip import MipTexture, make_tx
from usdsmits.patterns.points import ShadingPoints
from usdsmits.patterns.primvar import PRIMVAR_READER_TYPES, PrimvarReader, Transform2d
from usdsmits.patterns.texture import (
    SOURCE_COLOR_SPACES, WRAP_MODES, UVTexture, clear_texture_caches, resolve_udim,
    texture_info,
)

__all__ = [
    "ShadingPoints",
    "WORKING_SPACES", "CHROMATIC_ADAPTATION", "to_working_space", "convert_linear",
    "rgb_matrix", "srgb_decode", "srgb_encode",
    "UVTexture", "texture_info", "resolve_udim", "clear_texture_caches",
    "WRAP_MODES", "SOURCE_COLOR_SPACES",
    "MipTexture", "make_tx",
    "PrimvarReader", "PRIMVAR_READER_TYPES", "Transform2d",
]
