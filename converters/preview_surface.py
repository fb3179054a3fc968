"""CPU model of UsdPreviewSurface as Storm (hdSt) evaluates it for direct lights.

This is the *target* model the Smits → UsdPreviewSurface converter fits against
(DESIGN §6): it reproduces Storm's ``previewSurface.glslfx``, not a generic
Disney/OpenPBR model. Source followed (line numbers of the copy shipped in the
``usd-core`` 0.26.11 wheel, ``pxr/pluginfo/usdShaders/resources/shaders/
previewSurface.glslfx``; the same code is in OpenUSD's
``pxr/usdImaging/plugin/usdShaders/shaders/previewSurface.glslfx``):

- ``SchlickFresnel`` (l.158–162): ``fresnel = pow(max(0, 1 − E·H), 5)``, with the
  half vector ``H = normalize(E + L)`` (l.420–423), so the Fresnel weight is
  the same for both directions (the model is reciprocal).
- ``NormalDistribution`` (l.164–175): GGX with ``α = roughness²``,
  ``D = (α² + EPSILON) / (PI·(N·H²(α² − 1) + 1)²)``, ``EPSILON = 0.001``
  (l.155) and ``PI = 3.1415`` (hdSt ``surfaceHelpers.glslfx``,
  ``SurfaceHelpers.Lighting``).
- ``Geometric`` (l.177–190): Schlick–Smith, ``k = α/2``,
  ``G = N·E/(N·E(1 − k) + k) · N·L/(N·L(1 − k) + k)``.
- ``evaluateDirectSpecular`` (l.198–215): ``F = mix(F0, F90, fresnel)``,
  ``F·G·D / (4·N·L·N·E + EPSILON)``.
- ``evaluateLight`` (l.217–292): roughness and clearcoatRoughness clamped to
  ≥ 0.001 (l.237–238); diffuse ``diffuseColor/PI`` (l.193–196, 243);
  ``R = (1 − ior)/(1 + ior)`` (l.247); specular workflow: ``F0 = specularColor``,
  ``F90 = 1`` (l.249–250); metallic workflow (l.252–259):
  ``specColor = mix(1, diffuseColor, metallic)``,
  ``F0 = mix(R²·specColor, specColor, metallic)``, ``F90 = specColor`` and the
  diffuse × ``(1 − metallic)``; then diffuse × ``(1 − mix(F0, F90, fresnel))``
  in both workflows (l.268–269); clearcoat (l.272–281):
  ``clearcoat · evaluateDirectSpecular(R²·1, 1, clearcoatRoughness, …)`` — a
  white lobe whose F0 comes from the *same* ``ior`` input (0.04 at 1.5), simply
  *added*: it does not attenuate the base; everything × ``occlusion · N·L``
  (l.285–289).
- ``surfaceShader`` (l.46–141): opacity. With ``opacityThreshold > 0`` Storm
  uses the *masked* material tag: fragments with ``opacity < opacityThreshold``
  are discarded, the others get ``opacity = 1`` (l.66–72). Otherwise
  ``opacityMode = "transparent"`` multiplies ``diffuseColor`` by ``opacity``
  *before* lighting (l.106–110) — so in the metallic workflow the metal's F0
  is darkened too, because F0 is derived from the premultiplied diffuseColor —
  and ``"presence"`` multiplies the whole lit color (l.135–138). The alpha
  written is ``opacity`` (l.140); it is what :func:`preview_coverage` returns.

Not modelled: the dome-light (IBL) path ``evaluateIndirectLighting``
(l.304–381, split-sum LUT and prefiltered environment), normal mapping and
displacement (give the perturbed normal as ``normal``), selection highlighting.

Conventions are those of :func:`usdsmits.eval_bsdf`: directions point away
from the surface, ``wo`` toward the viewer, ``wi`` toward the light, world
space unit vectors (N, 3) or (3,); results are BSDF × |cos θi| as RGB (N, 3),
zero when either direction is at or below the horizon of ``normal``.
``exact=True`` (default) keeps Storm's float constants (``PI = 3.1415``, the two
``EPSILON = 0.001``); ``exact=False`` gives the textbook model they
approximate (true π, no epsilons). The difference is large for smooth
surfaces: Storm's ``+EPSILON`` in the NDF numerator scales the whole GGX lobe
by ``(α² + 0.001)/α²`` — ×1.6 at roughness 0.2, ×11 at 0.1, ×10⁹ at the
roughness clamp 0.001 — so Storm's smooth highlights carry far more than unit
energy (see :func:`storm_ndf_gain`).

Public: :class:`PreviewSurfaceParams`, :func:`eval_preview`,
:func:`preview_albedo`, :func:`preview_coverage`, :func:`preview_emission`,
:func:`storm_ndf_gain`, :data:`USD_NAMES`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np

from usdsmits.errors import SmitsError

__all__ = [
    "PreviewSurfaceParams",
    "eval_preview",
    "preview_albedo",
    "preview_coverage",
    "preview_emission",
    "storm_ndf_gain",
    "USD_NAMES",
    "STORM_PI",
    "STORM_EPSILON",
    "STORM_MIN_ROUGHNESS",
]

STORM_PI = 3.1415  # hdSt surfaceHelpers.glslfx: #define PI 3.1415
STORM_EPSILON = 0.001  # previewSurface.glslfx l.155: #define EPSILON 0.001
STORM_MIN_ROUGHNESS = 0.001  # previewSurface.glslfx l.237-238

_INF = math.inf

# name, kind, default, low, high, low_inclusive
_FIELDS = (
    ("diffuse_color", "color", (0.18, 0.18, 0.18), 0.0, _INF, True),
    ("emissive_color", "color", (0.0, 0.0, 0.0), 0.0, _INF, True),
    ("use_specular_workflow", "bool", 0, None, None, True),
    ("specular_color", "color", (0.0, 0.0, 0.0), 0.0, _INF, True),
    ("metallic", "float", 0.0, 0.0, 1.0, True),
    ("roughness", "float", 0.5, 0.0, 1.0, True),
    ("clearcoat", "float", 0.0, 0.0, 1.0, True),
    ("clearcoat_roughness", "float", 0.01, 0.0, 1.0, True),
    ("opacity", "float", 1.0, 0.0, 1.0, True),
    ("opacity_threshold", "float", 0.0, 0.0, 1.0, True),
    ("ior", "float", 1.5, 0.0, _INF, False),
    ("occlusion", "float", 1.0, 0.0, 1.0, True),
)
_OPACITY_MODES = ("transparent", "presence")


def _usd_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(w.capitalize() for w in rest)


#: field name → UsdPreviewSurface input name (``inputs:`` prefix left off).
USD_NAMES = {f[0]: _usd_name(f[0]) for f in _FIELDS}
USD_NAMES["opacity_mode"] = "opacityMode"


def _label(name):
    return f"{name} (inputs:{USD_NAMES[name]})"


def _check(name, kind, value, low, high, low_inclusive):
    label = _label(name)
    if kind == "bool":
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise SmitsError(f"{label}: expected 0 or 1, got {value!r}")
        if arr.ndim > 1:
            raise SmitsError(f"{label}: expected a scalar or an (N,) array, got shape {arr.shape}")
        if not np.all((arr == 0) | (arr == 1)):
            raise SmitsError(f"{label}: expected 0 or 1, got {value!r}")
        return arr.astype(bool)
    try:
        arr = np.asarray(value)
        if arr.dtype != np.float32:           # float32 arrays (bake rows) are kept as they are
            arr = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError):
        raise SmitsError(f"{label}: expected a number, got {value!r}") from None
    if kind == "color":
        if arr.ndim == 0:
            arr = np.repeat(arr, 3)
        if arr.shape[-1:] != (3,) or arr.ndim > 2:
            raise SmitsError(f"{label}: expected an RGB color (3,) or (N, 3), got shape {arr.shape}")
    elif arr.ndim > 1:
        raise SmitsError(f"{label}: expected a scalar or an (N,) array, got shape {arr.shape}")
    if arr.size >= _COMPILED_CHECK_SIZE and not _any_bad_value(
            arr.reshape(-1), -_INF if low is None else float(low), _INF if high is None else float(high),
            bool(low_inclusive)):
        return arr                            # one compiled pass found nothing to report
    if not np.all(np.isfinite(arr)):
        bad = "NaN" if np.any(np.isnan(arr)) else "an infinite value"
        raise SmitsError(f"{label}: {bad} is not allowed")
    if low is not None:
        below = arr < low if low_inclusive else arr <= low
        if np.any(below):
            if low_inclusive:
                what = "negative values are" if low == 0.0 else f"values below {low:g} are"
            else:
                what = f"values at or below {low:g} are"
            raise SmitsError(f"{label}: {what} not allowed (min {arr.min():g})")
    if high is not None and np.isfinite(high) and np.any(arr > high):
        raise SmitsError(f"{label}: values above {high:g} are not allowed (max {arr.max():g})")
    return arr


#: Arrays of at least this many values are checked by :func:`_any_bad_value` (small ones by numpy).
_COMPILED_CHECK_SIZE = 4096


@numba.njit(cache=True, nogil=True)
def _any_bad_value(flat, low, high, low_inclusive):
    """True when some value is NaN, infinite, below ``low`` (at or below when not
    ``low_inclusive``) or above ``high``: the checks :func:`_check` reports, in one pass (blocks
    of 4096 values without branches, so that they vectorize)."""
    n = flat.size
    for i0 in range(0, n, 4096):
        good = True
        for i in range(i0, min(n, i0 + 4096)):
            x = flat[i]
            # NaN and infinities fail x - x == 0; NaN fails every comparison
            good &= (x - x == 0.0) & ((x >= low) if low_inclusive else (x > low)) & (x <= high)
        if not good:
            return True
    return False


@dataclass(frozen=True)
class PreviewSurfaceParams:
    """UsdPreviewSurface inputs that shape its reflection, with the spec's fallbacks.

    Each field takes a scalar or an array over N shading points (colors (3,)
    or (N, 3), linear); fields broadcast like :class:`usdsmits.SmitsParams`.
    ``opacity_mode`` is a uniform token (``"transparent"``, the 2.6 default, or
    ``"presence"``). Invalid values raise :class:`usdsmits.SmitsError` naming
    the field and its USD input. Ranges: colors ≥ 0; metallic, roughness,
    clearcoat, clearcoatRoughness, opacity, opacityThreshold, occlusion in
    [0, 1]; ior > 0; useSpecularWorkflow 0 or 1. ``normal`` and
    ``displacement`` are geometry: pass the shading normal to the functions.
    float32 arrays are kept in float32 (a bake's texel rows); everything else
    is stored in float64, and :meth:`broadcast` gives float64 in every case.

    >>> PreviewSurfaceParams(roughness=[0.1, 0.5]).n_points
    2
    """

    diffuse_color: Any = (0.18, 0.18, 0.18)
    emissive_color: Any = (0.0, 0.0, 0.0)
    use_specular_workflow: Any = 0
    specular_color: Any = (0.0, 0.0, 0.0)
    metallic: Any = 0.0
    roughness: Any = 0.5
    clearcoat: Any = 0.0
    clearcoat_roughness: Any = 0.01
    opacity: Any = 1.0
    opacity_threshold: Any = 0.0
    ior: Any = 1.5
    occlusion: Any = 1.0
    opacity_mode: str = "transparent"
    n_points: int = field(init=False, repr=False, compare=False, default=1)

    def __post_init__(self):
        n = 1
        for name, kind, _default, low, high, low_inc in _FIELDS:
            arr = _check(name, kind, getattr(self, name), low, high, low_inc)
            object.__setattr__(self, name, arr)
            length = arr.shape[0] if (arr.ndim == 2 or (arr.ndim == 1 and kind != "color")) else 1
            if length != 1:
                if n not in (1, length):
                    raise SmitsError(f"{_label(name)}: {length} points do not broadcast against {n}")
                n = length
        mode = self.opacity_mode
        if not isinstance(mode, str) or mode not in _OPACITY_MODES:
            raise SmitsError(f"{_label('opacity_mode')}: expected 'transparent' or 'presence', got {mode!r}")
        object.__setattr__(self, "n_points", n)

    def broadcast(self, n: int | None = None) -> dict[str, np.ndarray]:
        """Every array field over ``n`` points (colors (n, 3), others (n,))."""
        n = self.n_points if n is None else int(n)
        if self.n_points not in (1, n):
            raise SmitsError(f"parameters over {self.n_points} points do not broadcast against {n}")
        out = {}
        for name, kind, *_ in _FIELDS:
            shape = (n, 3) if kind == "color" else (n,)
            v = getattr(self, name)
            out[name] = np.broadcast_to(v.astype(np.float64) if v.dtype == np.float32 else v, shape)
        return out

    def replace(self, **changes) -> "PreviewSurfaceParams":
        """A copy with some fields changed (validated again)."""
        values = {name: getattr(self, name) for name in self.field_names()}
        unknown = set(changes) - set(values)
        if unknown:
            raise SmitsError(f"{sorted(unknown)[0]}: not a UsdPreviewSurface input")
        values.update(changes)
        return PreviewSurfaceParams(**values)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f[0] for f in _FIELDS) + ("opacity_mode",)

    @classmethod
    def from_usd_inputs(cls, inputs: dict) -> "PreviewSurfaceParams":
        """From ``{"diffuseColor": …, "inputs:roughness": …}``; unknown BSDF-less inputs
        (normal, displacement) are ignored, anything else raises."""
        by_usd = {v: k for k, v in USD_NAMES.items()}
        values = {}
        for key, value in inputs.items():
            name = key[len("inputs:"):] if key.startswith("inputs:") else key
            if name in ("normal", "displacement"):
                continue
            if name not in by_usd:
                raise SmitsError(f"inputs:{name}: not a UsdPreviewSurface input")
            if name == "useSpecularWorkflow":
                value = np.asarray(value)
            values[by_usd[name]] = value
        return cls(**values)


# --------------------------------------------------------------------------- helpers


def _directions(v, name, n=None):
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise SmitsError(f"{name}: expected (N, 3) directions, got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise SmitsError(f"{name}: directions must be finite")
    if n is not None and a.shape[0] != n:
        if a.shape[0] != 1:
            raise SmitsError(f"{name}: {a.shape[0]} directions do not match {n}")
        a = np.broadcast_to(a, (n, 3))
    return a


def _normals(normal, n):
    a = _directions(normal, "normal", n)
    length = np.linalg.norm(a, axis=1)
    if np.any(length < 1e-12):
        raise SmitsError("normal: zero-length normal")
    return a / length[:, None]


def _count(params, *arrays):
    if not isinstance(params, PreviewSurfaceParams):
        raise SmitsError(f"params: expected PreviewSurfaceParams, got {type(params).__name__}")
    sizes = [np.atleast_2d(np.asarray(a)).shape[0] for a in arrays]
    n = max(sizes + [params.n_points])
    if params.n_points not in (1, n):
        raise SmitsError(f"params: {params.n_points} points do not pair with {n} directions")
    return n


def _resolve(params: PreviewSurfaceParams, n: int, apply_opacity: bool) -> dict:
    """Per-point quantities of Storm's ``surfaceShader`` / ``evaluateLight``."""
    p = params.broadcast(n)
    opacity = p["opacity"]
    masked = p["opacity_threshold"] > 0.0
    presence = params.opacity_mode == "presence"
    dc = np.array(p["diffuse_color"], dtype=np.float64)
    scale = np.array(p["occlusion"], dtype=np.float64)
    if apply_opacity:
        kept = ~masked | (opacity >= p["opacity_threshold"])  # l.66-72: discard below threshold
        eff_opacity = np.where(masked, 1.0, opacity)
        if not presence:
            dc = dc * eff_opacity[:, None]  # l.108-110: transparent → diffuseColor × opacity
        else:
            scale = scale * eff_opacity  # l.136-138: presence → c × opacity
        scale = scale * kept
    metal_wf = ~p["use_specular_workflow"]
    m = p["metallic"][:, None]
    r = (1.0 - p["ior"]) / (1.0 + p["ior"])
    r2 = (r * r)[:, None]
    spec_color = 1.0 + (dc - 1.0) * m  # mix(1, diffuseColor, metallic)
    f0_metal = r2 * spec_color + (spec_color - r2 * spec_color) * m
    f0 = np.where(metal_wf[:, None], f0_metal, p["specular_color"])
    f90 = np.where(metal_wf[:, None], spec_color, 1.0)
    dweight = np.where(metal_wf, 1.0 - p["metallic"], 1.0)
    return {
        "diffuse": dc * dweight[:, None],
        "f0": f0,
        "f90": f90,
        "rough": np.maximum(STORM_MIN_ROUGHNESS, p["roughness"]),
        "coat": np.array(p["clearcoat"], dtype=np.float64),
        "coat_f0": np.array(r2[:, 0]),
        "coat_rough": np.maximum(STORM_MIN_ROUGHNESS, p["clearcoat_roughness"]),
        "scale": scale,
    }


def _ggx_d(alpha2, nh2, s2, exact):
    """Storm's NormalDistribution with DDenom = NH²(α²−1)+1 written as NH²α² + sin²θh."""
    den = nh2 * alpha2 + s2
    if exact:
        return (alpha2 + STORM_EPSILON) / (STORM_PI * den * den)
    return alpha2 / (math.pi * den * den)


def _specular(f0, f90, rough, fres, nl, ne, nh2, s2, exact):
    """evaluateDirectSpecular × N·L (shapes broadcast; colors on the last axis)."""
    alpha = rough * rough
    d = _ggx_d(alpha * alpha, nh2, s2, exact)
    k = 0.5 * alpha
    g = ne / (ne * (1.0 - k) + k) * (nl / (nl * (1.0 - k) + k))
    den = 4.0 * nl * ne + (STORM_EPSILON if exact else 0.0)
    w = g * d / den * nl
    return (f0 + (f90 - f0) * fres[..., None]) * w[..., None]


def _terms(res, nl, ne, nh2, s2, eh, exact, which):
    """Storm's diffuse, specular and clearcoat contributions × N·L, each (..., 3).

    ``res`` fields are per point (n,) / (n, 3); the angle arrays are (n,) or
    (n, S) and the point fields get a sample axis to match.
    """
    extra = nl.ndim - 1

    def per(a, color=False):
        a = np.asarray(a)
        if extra == 0:
            return a
        return a.reshape(a.shape[:1] + (1,) * extra + ((3,) if color else ()))

    fres = np.maximum(0.0, 1.0 - eh) ** 5
    out = {}
    f0, f90 = per(res["f0"], True), per(res["f90"], True)
    if "d" in which:
        f = f0 + (f90 - f0) * fres[..., None]
        pi = STORM_PI if exact else math.pi
        out["d"] = per(res["diffuse"], True) * (1.0 - f) * (nl / pi)[..., None]
    if "s" in which:
        out["s"] = _specular(f0, f90, per(res["rough"]), fres, nl, ne, nh2, s2, exact)
    if "c" in which:
        cf0 = per(res["coat_f0"])[..., None]
        out["c"] = per(res["coat"])[..., None] * _specular(
            cf0, 1.0, per(res["coat_rough"]), fres, nl, ne, nh2, s2, exact)
    return out


def _half_angles(wo, wi, nz):
    """N·H², sin²θh and E·H from unnormalized h = wo + wi (stable near h = n)."""
    h = wo + wi
    hh = np.sum(h * h, axis=-1)
    hn = np.sum(h * nz, axis=-1)
    t = h - hn[..., None] * nz
    s2 = np.sum(t * t, axis=-1) / hh
    nh2 = hn * hn / hh
    eh = np.maximum(0.0, np.sum(wo * h, axis=-1) / np.sqrt(hh))
    return nh2, s2, eh


# --------------------------------------------------------------------------- public


def eval_preview(params: PreviewSurfaceParams, wo, wi, normal=(0.0, 0.0, 1.0), *,
                 exact: bool = True, apply_opacity: bool = True, lobes: str = "dsc") -> np.ndarray:
    """BSDF × |cos θi| of UsdPreviewSurface as Storm lights it, RGB (N, 3).

    ``exact``: Storm's constants (see the module notes). ``apply_opacity``:
    include what Storm does with opacity to the *color* (transparent: diffuse ×
    opacity; presence: all × opacity; masked: 0 where discarded) — the
    coverage itself is :func:`preview_coverage`. ``lobes``: any of ``"d"``
    (diffuse), ``"s"`` (specular), ``"c"`` (clearcoat), to evaluate a part.
    """
    n = _count(params, wo, wi, normal)
    wo = _directions(wo, "wo", n)
    wi = _directions(wi, "wi", n)
    nz = _normals(normal, n)
    res = _resolve(params, n, apply_opacity)
    ne = np.sum(nz * wo, axis=1)
    nl = np.sum(nz * wi, axis=1)
    above = (ne > 0.0) & (nl > 0.0)
    ne_s = np.where(above, ne, 1.0)
    nl_s = np.where(above, nl, 1.0)
    wi_s = np.where(above[:, None], wi, nz)
    wo_s = np.where(above[:, None], wo, nz)
    nh2, s2, eh = _half_angles(wo_s, wi_s, nz)
    parts = _terms(res, nl_s, ne_s, nh2, s2, eh, exact, lobes)
    total = np.zeros((n, 3))
    for v in parts.values():
        total = total + v
    return total * (res["scale"] * above)[:, None]


def _frame(nz):
    """Orthonormal tangents (Duff et al. 2017) for unit normals (n, 3)."""
    x, y, z = nz[:, 0], nz[:, 1], nz[:, 2]
    sign = np.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=1)
    s = np.stack([b, sign + y * y * a, -y], axis=1)
    return t, s


def _grid(samples):
    m = max(2, int(math.ceil(math.sqrt(int(samples)))))
    u = (np.arange(m) + 0.5) / m
    u1, u2 = np.meshgrid(u, u, indexing="ij")
    return u1.ravel(), u2.ravel()


def _vndf_sample(wo_l, alpha, u1, u2):
    """Heitz 2018 visible-normal sampling of isotropic GGX; wo_l (c, 3) local, u (S,)."""
    a = alpha[:, None]
    vx, vy, vz = a * wo_l[:, 0:1], a * wo_l[:, 1:2], wo_l[:, 2:3]
    vlen = np.sqrt(vx * vx + vy * vy + vz * vz)
    vx, vy, vz = vx / vlen, vy / vlen, vz / vlen
    lensq = vx * vx + vy * vy
    inv = np.where(lensq > 0.0, 1.0 / np.sqrt(np.where(lensq > 0.0, lensq, 1.0)), 0.0)
    t1x = np.where(lensq > 0.0, -vy * inv, 1.0)
    t1y = np.where(lensq > 0.0, vx * inv, 0.0)
    t1z = np.zeros_like(t1x)
    t2x, t2y, t2z = vy * t1z - vz * t1y, vz * t1x - vx * t1z, vx * t1y - vy * t1x
    r = np.sqrt(u1)[None, :]
    phi = 2.0 * math.pi * u2[None, :]
    p1 = r * np.cos(phi)
    p2 = r * np.sin(phi)
    s = 0.5 * (1.0 + vz)
    p2 = (1.0 - s) * np.sqrt(np.maximum(0.0, 1.0 - p1 * p1)) + s * p2
    p3 = np.sqrt(np.maximum(0.0, 1.0 - p1 * p1 - p2 * p2))
    nx = p1 * t1x + p2 * t2x + p3 * vx
    ny = p1 * t1y + p2 * t2y + p3 * vy
    nzz = p1 * t1z + p2 * t2z + p3 * vz
    hx, hy, hz = a * nx, a * ny, np.maximum(0.0, nzz)
    hl = np.sqrt(hx * hx + hy * hy + hz * hz)
    h = np.stack([hx / hl, hy / hl, hz / hl], axis=-1)
    return h


def _lobe_albedo(res, lobe, rough, wo_l, u1, u2, exact):
    """∫ lobe × cos over wi by VNDF sampling on a fixed grid; (c, 3)."""
    alpha = rough * rough
    alpha2 = alpha * alpha
    h = _vndf_sample(wo_l, alpha, u1, u2)  # (c, S, 3)
    wo_b = np.broadcast_to(wo_l[:, None, :], h.shape)
    oh = np.sum(wo_b * h, axis=-1)
    wi = 2.0 * oh[..., None] * h - wo_b
    nl = wi[..., 2]
    ne = np.broadcast_to(wo_l[:, None, 2], nl.shape)
    ok = (nl > 0.0) & (oh > 0.0)
    nl_s = np.where(ok, nl, 1.0)
    nz = np.array([0.0, 0.0, 1.0])
    nh2, s2, eh = _half_angles(wo_b, np.where(ok[..., None], wi, nz), nz)
    f = _terms(res, nl_s, ne, nh2, s2, eh, exact, lobe)[lobe]
    # pdf(wi) = G1(wo) D(h) / (4 wo_z) with the normalized GGX the sampler draws from
    woz = wo_l[:, 2:3]
    g1 = 2.0 * woz / (woz + np.sqrt(alpha2[:, None] + (1.0 - alpha2[:, None]) * woz * woz))
    pdf = g1 * _ggx_d(alpha2[:, None], nh2, s2, False) / (4.0 * woz)
    w = np.where(ok[..., None], f / np.where(ok, pdf, 1.0)[..., None], 0.0)
    return w.mean(axis=1)


def _diffuse_albedo(res, wo_l, u1, u2, exact):
    c = wo_l.shape[0]
    r = np.sqrt(u1)
    phi = 2.0 * math.pi * u2
    wi = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u1))], axis=-1)
    wi = np.broadcast_to(wi[None], (c,) + wi.shape)
    wo_b = np.broadcast_to(wo_l[:, None, :], wi.shape)
    nl = wi[..., 2]
    ne = wo_b[..., 2]
    nz = np.array([0.0, 0.0, 1.0])
    nh2, s2, eh = _half_angles(wo_b, wi, nz)
    f = _terms(res, nl, ne, nh2, s2, eh, exact, "d")["d"]
    return (f / (nl / math.pi)[..., None]).mean(axis=1)


def preview_albedo(params: PreviewSurfaceParams, wo, normal=(0.0, 0.0, 1.0), samples: int = 16384, *,
                   exact: bool = True, apply_opacity: bool = True, lobes: str = "dsc") -> np.ndarray:
    """Directional albedo ∫ :func:`eval_preview` dωi toward ``wo``, RGB (N, 3).

    Deterministic: each part is integrated on a fixed ⌈√samples⌉² midpoint grid,
    the diffuse by cosine mapping, the specular and clearcoat by GGX
    visible-normal mapping (Heitz 2018) of their own roughness, and summed.
    With the default 16384 points the error is below 1e-3 (tests). Zero when
    ``wo`` is at or below the horizon.
    """
    if int(samples) < 4:
        raise SmitsError(f"samples: must be at least 4, got {samples}")
    for ch in lobes:
        if ch not in "dsc":
            raise SmitsError(f"lobes: expected letters of 'dsc', got {lobes!r}")
    n = _count(params, wo, normal)
    wo = _directions(wo, "wo", n)
    nz = _normals(normal, n)
    res_all = _resolve(params, n, apply_opacity)
    t, s = _frame(nz)
    wo_l = np.stack([np.sum(wo * t, axis=1), np.sum(wo * s, axis=1), np.sum(wo * nz, axis=1)], axis=1)
    wlen = np.linalg.norm(wo_l, axis=1)
    wo_l = wo_l / np.where(wlen > 0.0, wlen, 1.0)[:, None]
    above = wo_l[:, 2] > 0.0
    u1, u2 = _grid(samples)
    out = np.zeros((n, 3))
    chunk = max(1, 1_000_000 // u1.size)
    for lo in range(0, n, chunk):
        sl = slice(lo, min(n, lo + chunk))
        idx = np.nonzero(above[sl])[0] + lo
        if idx.size == 0:
            continue
        res = {k: v[idx] for k, v in res_all.items()}
        w = wo_l[idx]
        acc = np.zeros((idx.size, 3))
        if "d" in lobes:
            acc += _diffuse_albedo(res, w, u1, u2, exact)
        if "s" in lobes:
            acc += _lobe_albedo(res, "s", res["rough"], w, u1, u2, exact)
        if "c" in lobes and np.any(res["coat"] > 0.0):
            acc += _lobe_albedo(res, "c", res["coat_rough"], w, u1, u2, exact)
        out[idx] = acc * res["scale"][:, None]
    return out


def preview_coverage(params: PreviewSurfaceParams) -> np.ndarray:
    """Coverage (alpha) per point, (n_points,): Storm's written alpha.

    ``opacityThreshold > 0`` is a cutout: 1 where ``opacity ≥ opacityThreshold``,
    0 elsewhere (the fragment is discarded); otherwise ``opacity`` in both
    opacity modes (spec: "opacityMode is ignored" when the threshold is set).
    """
    if not isinstance(params, PreviewSurfaceParams):
        raise SmitsError(f"params: expected PreviewSurfaceParams, got {type(params).__name__}")
    p = params.broadcast()
    masked = p["opacity_threshold"] > 0.0
    return np.where(masked, (p["opacity"] >= p["opacity_threshold"]).astype(np.float64), p["opacity"])


def preview_emission(params: PreviewSurfaceParams, *, apply_opacity: bool = True) -> np.ndarray:
    """Emitted radiance (n_points, 3): ``emissiveColor``, × opacity in presence mode, 0 if discarded."""
    if not isinstance(params, PreviewSurfaceParams):
        raise SmitsError(f"params: expected PreviewSurfaceParams, got {type(params).__name__}")
    p = params.broadcast()
    e = np.array(p["emissive_color"], dtype=np.float64)
    if not apply_opacity:
        return e
    masked = p["opacity_threshold"] > 0.0
    kept = ~masked | (p["opacity"] >= p["opacity_threshold"])
    scale = kept.astype(np.float64)
    if params.opacity_mode == "presence":
        scale = scale * np.where(masked, 1.0, p["opacity"])
    return e * scale[:, None]


def storm_ndf_gain(roughness) -> np.ndarray:
    """Energy factor of Storm's NDF over the normalized GGX: (α² + ε)/α² · π/3.1415.

    α = max(0.001, roughness)²; this is what ``exact=True`` multiplies the
    specular and clearcoat lobes by (before the ``+ε`` in 4·N·L·N·E, which
    only matters at grazing angles).
    """
    r = np.maximum(STORM_MIN_ROUGHNESS, np.asarray(roughness, dtype=np.float64))
    a2 = r ** 4
    return (a2 + STORM_EPSILON) / a2 * (math.pi / STORM_PI)
