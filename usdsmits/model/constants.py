"""Show-wide constants and derived quantities of the Smits model (DESIGN §3).

Everything that a shading TD would call "the show look" lives here, in one
module, so that a change to a cone angle or to the dielectric reflectance is
one edit and one failing golden test.

Public functions
----------------
- :func:`reflection_cone_degrees`, :func:`specular_cone_degrees`
- :func:`cone_to_exponent`
- :func:`reflection_weight`
- :func:`anisotropic_exponents`
- :func:`fresnel_hemispherical_average`
- :func:`luminance`

References
----------
B. Smits, "Reflection Model Design for WALL-E and Up", SIGGRAPH 2010 course
notes (``shared/seed``), slides "Highlight Lobes", "Partitioning Specular
Energy", "Subsurface Diffuse".
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DIELECTRIC_REFLECTANCE",
    "CONE_MIN_DEGREES",
    "CONE_MAX_DEGREES",
    "REFLECTION_CONE",
    "SPECULAR_CONE",
    "ANISOTROPY_STRETCH",
    "CONE_PEAK_FRACTION",
    "REFLECTION_FADE",
    "MAX_COAT_SIN2_HALF",
    "LUMINANCE_REC709",
    "reflection_cone_degrees",
    "specular_cone_degrees",
    "cone_to_exponent",
    "exponent_to_cone",
    "reflection_weight",
    "anisotropic_exponents",
    "fresnel_hemispherical_average",
    "luminance",
]

#: Reflectance of a default dielectric at normal incidence (notes: ".05").
DIELECTRIC_REFLECTANCE = 0.05
#: Cone half-angles are clamped to this range (degrees).
CONE_MIN_DEGREES = 0.05
CONE_MAX_DEGREES = 120.0
#: Reflection cone c_R(ρ) = a + b·ρ degrees (ρ the artist roughness).
REFLECTION_CONE = (0.5, 14.5)
#: Specular cone c_S(ρ) = a + b·ρ degrees.
SPECULAR_CONE = (3.0, 57.0)
#: Anisotropy a stretches sin²(c/2) by 1/(1 − k|a|) along one axis.
ANISOTROPY_STRETCH = 0.9
#: At the cone angle the lobe's exponential factor is this share of its peak.
CONE_PEAK_FRACTION = 0.1
#: Reflection weight w(ρ) = 1 − smoothstep(lo, hi, ρ).
REFLECTION_FADE = (0.1, 0.5)
#: Layering widens cones by adding sin²(c/2); this is the cap (sin² 60°).
MAX_COAT_SIN2_HALF = 0.75
#: Rec.709 / sRGB luminance weights (linear).
LUMINANCE_REC709 = (0.2126, 0.7152, 0.0722)


def _clamp_cone(degrees):
    return np.clip(degrees, CONE_MIN_DEGREES, CONE_MAX_DEGREES)


def reflection_cone_degrees(roughness, size=1.0):
    """Half-angle of the sharp reflection lobe, degrees.

    c_R(ρ) = 0.5° + 14.5°·ρ, times ``size`` (the ``reflectionSize`` cheat),
    clamped to [0.05°, 120°]. Linear in ρ so highlight size changes evenly
    as an artist drags roughness (notes: "Highlight Lobes").
    """
    a, b = REFLECTION_CONE
    return _clamp_cone((a + b * np.asarray(roughness)) * np.asarray(size))


def specular_cone_degrees(roughness, size=1.0):
    """Half-angle of the broad specular lobe, degrees: 3° + 57°·ρ, scaled, clamped."""
    a, b = SPECULAR_CONE
    return _clamp_cone((a + b * np.asarray(roughness)) * np.asarray(size))


def cone_to_exponent(cone_degrees):
    """Gaussian exponent p of a lobe whose cone half-angle is ``cone_degrees``.

    At normal incidence a direction ``c`` away from the mirror direction has
    a half vector ``c/2`` away from the normal, where the lobe's exponential
    factor exp(−p·(1 − (n·h)²)) = exp(−p·sin²(c/2)) must equal 10% of its
    peak: p(c) = ln 10 / sin²(c/2).
    """
    half = np.radians(np.asarray(cone_degrees, dtype=np.float64)) * 0.5
    return np.log(1.0 / CONE_PEAK_FRACTION) / np.sin(half) ** 2


def exponent_to_cone(exponent):
    """Inverse of :func:`cone_to_exponent` (degrees)."""
    s2 = np.log(1.0 / CONE_PEAK_FRACTION) / np.asarray(exponent, dtype=np.float64)
    return np.degrees(2.0 * np.arcsin(np.sqrt(np.clip(s2, 0.0, 1.0))))


def _smoothstep(lo, hi, x):
    t = np.clip((np.asarray(x, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def reflection_weight(roughness):
    """Share of highlight energy in the sharp reflection lobe.

    w(ρ) = 1 − smoothstep(0.1, 0.5, ρ): all sharp reflection when smooth, none
    above ρ = 0.5 so rough objects need no traced reflection rays (notes:
    "Partitioning Specular Energy").
    """
    lo, hi = REFLECTION_FADE
    return 1.0 - _smoothstep(lo, hi, roughness)


def anisotropic_exponents(exponent, anisotropy):
    """Exponents (p_t, p_b) along tangent and bitangent.

    Anisotropy a stretches sin²(c/2) by 1/(1 − 0.9|a|) along the tangent
    (a > 0) or the bitangent (a < 0) and shrinks it by (1 − 0.9|a|) across,
    so p_t·p_b = p²; each axis's cone is then clamped to [0.05°, 120°] like
    the isotropic cones, so the product holds away from those limits.
    """
    p = np.asarray(exponent, dtype=np.float64)
    a = np.asarray(anisotropy, dtype=np.float64)
    k = 1.0 - ANISOTROPY_STRETCH * np.abs(a)
    wide = p * k
    narrow = p / k
    p_t = np.where(a >= 0.0, wide, narrow)
    p_b = np.where(a >= 0.0, narrow, wide)
    # each axis's cone stays inside the documented [0.05°, 120°] range
    lo = cone_to_exponent(CONE_MAX_DEGREES)
    hi = cone_to_exponent(CONE_MIN_DEGREES)
    return np.clip(p_t, lo, hi), np.clip(p_b, lo, hi)


def fresnel_hemispherical_average(c_perp, c_par):
    """Cosine-weighted hemispherical average of F(C⊥, C∥, θ) = C⊥ + (C∥ − C⊥)/21.

    This is the view-independent energy of a lobe used by layering (DESIGN §3).
    """
    c_perp = np.asarray(c_perp, dtype=np.float64)
    return c_perp + (np.asarray(c_par, dtype=np.float64) - c_perp) / 21.0


def luminance(rgb):
    """Luminance of linear Rec.709 colors (last axis RGB)."""
    return np.asarray(rgb, dtype=np.float64) @ np.asarray(LUMINANCE_REC709)
