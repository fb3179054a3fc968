"""Working colour spaces for pattern outputs, through colour-science.

Texture colours are brought into a linear working space: ``lin_rec709``
(linear Rec.709 / sRGB primaries, D65) or ``acescg`` (ACES AP1, D60).  The
sRGB decoding (IEC 61966-2-1 EOTF) and the Rec.709 <-> ACEScg matrices come
from colour-science; the chromatic adaptation is Bradford, the one the ACES
reference matrices use.  ``raw`` data (normal maps, roughness, masks) passes
through unchanged.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np

from usdsmits.errors import SmitsError

with warnings.catch_warnings():
    # colour-science warns at import when matplotlib is missing; irrelevant here.
    warnings.simplefilter("ignore")
    import colour

__all__ = [
    "WORKING_SPACES", "SOURCE_SPACES", "CHROMATIC_ADAPTATION",
    "srgb_decode", "srgb_encode", "rgb_matrix", "convert_linear",
    "to_working_space",
]

WORKING_SPACES = ("lin_rec709", "acescg")
SOURCE_SPACES = ("raw", "sRGB", "lin_rec709", "acescg")
CHROMATIC_ADAPTATION = "Bradford"

# our names -> colour-science RGB colourspace names (primaries and whitepoint only;
# no transfer function is ever applied through these).
_COLOUR_NAMES = {"lin_rec709": "ITU-R BT.709", "acescg": "ACEScg"}


def _rgb(rgb, what):
    arr = np.asarray(rgb, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise SmitsError(f"{what}: expected (..., 3) RGB values, got shape {arr.shape}")
    return arr


def srgb_decode(rgb) -> np.ndarray:
    """sRGB-encoded values -> linear (the sRGB EOTF, colour-science)."""
    return np.asarray(colour.models.eotf_sRGB(np.asarray(rgb, dtype=np.float64)),
                      dtype=np.float64)


def srgb_encode(rgb) -> np.ndarray:
    """Linear values -> sRGB-encoded (the inverse sRGB EOTF, colour-science)."""
    return np.asarray(colour.models.eotf_inverse_sRGB(np.asarray(rgb, dtype=np.float64)),
                      dtype=np.float64)


@functools.lru_cache(maxsize=None)
def _matrix(source: str, target: str) -> np.ndarray:
    m = colour.matrix_RGB_to_RGB(
        colour.RGB_COLOURSPACES[_COLOUR_NAMES[source]],
        colour.RGB_COLOURSPACES[_COLOUR_NAMES[target]],
        chromatic_adaptation_transform=CHROMATIC_ADAPTATION)
    m = np.asarray(m, dtype=np.float64)
    m.setflags(write=False)
    return m


def rgb_matrix(source: str, target: str) -> np.ndarray:
    """The 3x3 matrix taking linear ``source`` RGB to linear ``target`` RGB."""
    for name, value in (("source", source), ("target", target)):
        if value not in WORKING_SPACES:
            raise SmitsError(f"rgb_matrix: {name} must be one of {WORKING_SPACES}, got {value!r}")
    return _matrix(source, target)


def convert_linear(rgb, source: str, target: str) -> np.ndarray:
    """Convert linear RGB (..., 3) between the working spaces."""
    arr = _rgb(rgb, "convert_linear")
    m = rgb_matrix(source, target)
    if source == target:
        return arr.copy()
    return arr @ m.T


def to_working_space(rgb, source: str, working: str = "lin_rec709") -> np.ndarray:
    """Bring RGB values (..., 3) encoded in ``source`` into the linear ``working`` space.

    ``source`` is one of ``"raw"`` (data: returned unchanged), ``"sRGB"``
    (decoded with the sRGB EOTF, then Rec.709 primaries), ``"lin_rec709"`` or
    ``"acescg"`` (already linear).
    """
    if working not in WORKING_SPACES:
        raise SmitsError(f"to_working_space: working must be one of {WORKING_SPACES}, got {working!r}")
    if source not in SOURCE_SPACES:
        raise SmitsError(f"to_working_space: source must be one of {SOURCE_SPACES}, got {source!r}")
    arr = _rgb(rgb, "to_working_space")
    if source == "raw":
        return arr.copy()
    if source == "sRGB":
        return convert_linear(srgb_decode(arr), "lin_rec709", working)
    return convert_linear(arr, source, working)
