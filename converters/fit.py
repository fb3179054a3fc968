"""Fitted conversions between Smits materials and UsdPreviewSurface / OpenPBR / Standard Surface.

Pure parameters (no USD or MaterialX IO). Every function works on N shading points at once, so
a textured material converts per texel; per point the work is table lookups and closed-form
linear maps (no optimisation runs at conversion time).

How the fit works (DESIGN §6)
-----------------------------
*Objective.* Target parameters minimise the difference of cosine-weighted BSDFs over view and
light directions. Directions: view cosines μo on an 8-node Gauss–Legendre rule, light
directions on a half-vector grid around the normal (θh log-spaced from 1e-4 rad to 0.15 rad,
then uniform to π/2; φh uniform), mapped to ωi = reflect(ωo, h) with dωi = 4(ωo·h) dωh, so
mirror-sharp lobes (Smits' 0.5° reflection cone) are resolved as well as the diffuse. The fitted
residual is the reported figure itself, the relative L1 Σ W |k·f_target − f_smits| / Σ W f_smits,
with the gain k matching the energy (Σ W k·f_target = Σ W f_smits; capped at 2, 4 for the
Lambertian table, where the target cannot resolve the lobe or keeps little energy single-scattered).
A single Smits lobe (a Gaussian in sin θh) fitted by one GGX lobe leaves 0.3–0.4 of relative L1
whatever the parameters (GGX tails); that floor is in the tables' residuals. (An earlier relative
L2 weighted by 1/(f_smits + 0.1) let the tails dominate: sharp lobes got 12–26 % of their energy.)

*What is tabulated* (``converters/tables/fits.npz``, built by ``converters/precompute_fits.py``,
deterministic, ~2 minutes on one core):

- ``merge_<family>[i, j, k] = (roughness, gain, residual)``: the best single GGX lobe of the
  target's lobe family for two white Smits highlight lobes of cones ``cones[i] ≤ cones[j]``
  (degrees) holding energy shares ``shares[k]`` (sharp) and 1 − shares[k] (broad): gain × GGX
  (roughness) ≈ Smits. Families: ``storm`` (Storm's previewSurface with its ε's), ``ggx``
  (textbook UsdPreviewSurface), ``mx`` (MaterialX GGX with height-correlated Smith, used by
  OpenPBR and Standard Surface). A single lobe is the ``k = last`` (share 1) slice.
- ``lambert_<family>[i, k] = (roughness, gain, residual)``: one white Smits lobe of cone
  ``cones[i]`` holding energy share ``lambert_shares[k]`` plus a white Lambertian (μi/π) holding
  the rest. A metal target has no diffuse, so a metal-like highlight takes the Smits layer's
  Lambertian r part along (:func:`_lambert_merge`); it is also how GGX lobes rougher than a 120°
  Smits cone fits (≈ 0.72) are represented: up to ≈ 0.93 (Lambertian alone) for UsdPreviewSurface
  metals, ≈ 0.8 for OpenPBR metals (there the Lambertian's color is the highlight's C⊥/C∥ ratio).
- ``preview_diffuse_<family> = (a⊥, a∥)``: the linear map of the Smits diffuse lobe (its two
  folded colors) to UsdPreviewSurface's diffuseColor × (1 − F0).

*Colors.* The Smits BSDF is linear in every folded lobe color, and the targets' Fresnel terms are
Schlick-like in F0 / F90, so colors map per channel by linear maps: target F0 = gain·C⊥ and
F90 = gain·C∥ of the merged highlight (colors of merged lobes add), and the diffuse color is
a⊥·C⊥ + a∥·C∥ divided by what the target's layering takes away (Preview: 1 − F0; OpenPBR /
Standard Surface: the cosine-weighted average of 1 − E_spec(μo), computed per point from
MaterialX's albedo table).

*Metals in OpenPBR / Standard Surface.* OpenPBR's metal is specular_weight × the F82-tint Schlick
curve (F0 = base_color, F90 = 1, F(1/7) = tint·Schlick(1/7)): specular_weight = max F90 of the
fitted Schlick pair, base_color = F0 / specular_weight, specular_color (the tint) matches the fitted
curve at μ = 1/7. Both targets add Kulla–Conty multiple scattering to metals; the fitted colors
are divided by its share (:func:`_ms_scale`). The inverse maps apply the same relations backwards.

*Metal diffuse share (OpenPBR).* A rough Smits metal is a highlight plus a Lambertian r = ρ²
share in the metal's own color. OpenPBR holds that exactly as base_metalness m < 1 with
base_color the metal's color and a dielectric share whose specular reflects nothing
(specular_ior 1): (1 − m)·base_color is the Lambertian, m·specular_weight·base_color the
highlight's F0. Where the tables say the pair fits better apart (the highlight's own residual ×
its energy share, below the merged lobe + Lambertian residual; :func:`_lambert_apart_better`)
and the weight stays ≤ ``APART_WEIGHT_MAX``, an uncoated metal point takes that form instead of
merging the Lambertian into the metal lobe (:func:`_lambert_merge`); the albedo refit below
then treats it as any partly metallic point. (Rough metals over the 200 random materials of the
fidelity bench: median BSDF L1 ratio fitted / copy 0.60 → 0.51.)

*OpenPBR albedo refit.* The closed form above matches each highlight's energy as a whole; the
directional albedo over view cosines (grazing ones included) is what it leaves off: Smits' lobes
are normalized to keep their albedo up to grazing, single-scattering GGX is not. So for OpenPBR,
at uncoated points with metalness > 0 (partly metallic ones only where the stack has no coat
layer), the colors are refitted per point to the source's directional albedo on the 16 GL view
cosines (``_smits_albedo_nodes``: the diffuse in closed form, highlights from the model's own
A / B tables) by ridge-regularized linear least squares, anchored at the closed form's values
(``REFIT_RIDGE``, ``REFIT_RIDGE_METAL``): metals in (specular_weight·F0, specular_weight·F82 term,
specular_weight) with the target albedo from ``microfacet._schlick_tables`` (GGX moments of
(1 − h·wo)⁵ and (h·wo)(1 − h·wo)⁶, Kulla–Conty share from the previous iterate); partly metallic
points in (base_color, specular_color) per channel for each of a few specular IORs and weights,
the least residual winning. ``openpbr_to_smits`` takes fixed-point steps so that this refit gives
its OpenPBR parameters back (round trips). Dielectrics keep the closed form (their refit lowered
the albedo error but raised the BSDF L1).

*Inverse fits and roughness.* ``preview_to_smits`` / ``openpbr_to_smits`` keep the Smits roughness
ρ ≤ ``RHO_MAX`` (at ρ = 1, r = ρ² = 1 leaves no highlight energy; rough targets once came back
black) and set the cone with the size cheats; the cone comes from the exact inverse of the
single-lobe lookup (linear in g over ln cone). Targets rougher than the tables can return come
back at the roughest reachable value with the highlight energy kept (dielectrics above ≈ 0.72,
UsdPreviewSurface metals above ≈ 0.93).

*Lobes to slots.* The Smits source (a :class:`usdsmits.Stack`, a :class:`usdsmits.SmitsParams`
or a collapsed :class:`usdsmits.LobeSet`) is collapsed to its front reflected lobes (1 diffuse,
≤ 2 specular, ≤ 2 reflection). The sharpest highlight goes to the target's coat / clearcoat when
it is achromatic and merging it with the others would cost more than ``COAT_SPLIT`` in residual
(the table's merged residual minus the residuals of the lobes fitted alone), or, for Storm, its
fitted F90 is far below 1 (the ε-inflated base specular cannot scale F90, the clearcoat weight
can); every other highlight merges into the base specular (pairwise, sharpest first, through the
merge table).

*Which UsdPreviewSurface.* By default the fit targets Storm's shader exactly (``exact=True``,
family ``storm``), since that is what renders UsdPreviewSurface in usdview: Storm's NDF
numerator ε inflates smooth lobes ((α²+0.001)/α²), and the fitted gain takes it back where F0
allows (F90 is fixed at 1 in the specular workflow, so smooth grazing highlights stay too bright
in Storm whatever the fit does). ``exact=False`` fits the textbook model; errors are reported
against both in the fidelity bench. Workflow per point: specular workflow (F0 = specularColor,
F90 = 1, free diffuse) unless the highlight is metal-like with F0 ≈ F90 and no diffuse, where the
metallic workflow (F0 = F90 = diffuseColor, the Smits Lambertian r part merged into the lobe) fits
better.

Public API
----------
``smits_to_preview(src, exact=True) -> (PreviewSurfaceParams, dropped)``
``smits_to_openpbr(src) -> (OpenPBRParams, dropped)``
``smits_to_standard_surface(src) -> (StandardSurfaceParams, dropped)``
``preview_to_smits(params, exact=True) -> (Stack, dropped)``
``openpbr_to_smits(params) -> (Stack, dropped)``; ``standard_surface_to_smits(params) -> (Stack, dropped)``
``copy_to_preview(src)``, ``copy_to_openpbr(src)``, ``copy_to_standard_surface(src)``: the
value-copy baselines (color → base/diffuse color, roughness, metallic; coat layers → coat weight).
``conversion_errors(source, target, render=True) -> dict(albedo_rmse, bsdf_rel_l1, sphere_rmse)``
with models made by :func:`model` (or any callable ``f(wo, wi) -> (M, 3)`` BSDF × cos).
``sphere_render(model) -> (64, 64, 3)``: the fixed lit-sphere render.

``prepare(src, lobes=None) -> FitSource``: a source prepared once for several of the fits above
(its collapse, the collapse's reflected lobes packed for the compiled fits, the stack's
presence-weighted scalars), passed as their ``src``; a bake fits every target of a block of
texels from one.

``src`` on the Smits side is a Stack (layers bottom to top), a SmitsParams, or a LobeSet;
``dropped`` is a sorted list of feature names the target could not hold (see
:data:`FEATURES`), over all points. Invalid input raises :class:`usdsmits.SmitsError` naming the
field.

*Compiled fits.* The forward fits (Smits → UsdPreviewSurface, OpenPBR, Standard Surface, one Smits
layer) run per point in numba kernels (nogil, cached), one pass over the points per fit, a few
hundred nanoseconds a point; the table lookups the inverse fits use from numpy are the same
compiled per-point functions. tests/test_fit.py::test_compiled_fits_reproduce_the_numpy_reference
holds them to the numbers of the numpy implementation they replaced.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model import constants as K
from usdsmits.model import layout as LY
from usdsmits.model.layering import Layer, Stack, lobe_energy
from usdsmits.model.lobes import Lobe, LobeSet
# views without a reference count for the fits' per-point functions (see lobes.unmanaged)
from usdsmits.model.lobes import unmanaged as _unmanaged
from usdsmits.model.params import SmitsParams
from usdsmits.model.bsdf import eval_bsdf

from . import microfacet as mf
from .openpbr import OpenPBRParams, eval_openpbr
from .preview_surface import PreviewSurfaceParams, eval_preview
from .standard_surface import StandardSurfaceParams, eval_standard_surface

__all__ = [
    "smits_to_preview", "smits_to_openpbr", "smits_to_standard_surface",
    "preview_to_smits", "openpbr_to_smits", "standard_surface_to_smits",
    "copy_to_preview", "copy_to_openpbr", "copy_to_standard_surface",
    "conversion_errors", "conversion_errors_batch", "BatchValues", "BATCH_QUADRATURE", "model", "sphere_render", "load_tables", "FEATURES", "TABLE_PATH",
    "prepare", "FitSource",
]

TABLE_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tables", "fits.npz")
FAMILIES = ("storm", "ggx", "mx")
#: merge penalty (residual of the merged fit minus the energy-weighted residuals of the lobes fitted
#: alone) above which the sharpest achromatic highlight goes to the coat slot
COAT_SPLIT = 0.12
FEATURES = ("anisotropy", "transmission", "transmission_color", "thin", "diffuse_normal", "normal",
            "fresnel_grazing", "fresnel_chroma", "highlight_lobes", "coat_tint", "clearcoat_fresnel",
            "diffuse_under_metal", "emission", "opacity_color", "specular_tint")
#: largest Smits roughness the inverse fits use (highlight energy (1 − ρ²) stays ≥ 0.36)
RHO_MAX = 0.8


# ----------------------------------------------------------------------------- quadrature


def _theta_cells(n_log, n_lin, lo=1e-4, split=0.15):
    edges = np.concatenate([[0.0], np.geomspace(lo, split, n_log + 1), np.linspace(split, math.pi / 2, n_lin + 1)[1:]])
    a, b = edges[:-1], edges[1:]
    mid = np.where(a > 0, np.sqrt(a * np.maximum(b, 1e-300)), 0.5 * b)
    return mid, np.cos(a) - np.cos(b)


@lru_cache(maxsize=8)
def direction_grid(n_mu=8, n_log=12, n_lin=16, n_phi=12, half_phi=True, view_azimuths=(0.0,)):
    """(wo, wi, weight, mu_index) arrays of the fit / error quadrature (see module notes).

    ``weight`` integrates over μo (Gauss–Legendre on (0, 1)) and ωi; directions with ωi below the
    horizon are left out. ``half_phi`` uses the mirror symmetry of isotropic lobes (φh ∈ [0, π],
    weights doubled); with several ``view_azimuths`` the weights are averaged over them.
    """
    x, w = np.polynomial.legendre.leggauss(n_mu)
    mu, wmu = 0.5 * (x + 1.0), 0.5 * w
    th, wth = _theta_cells(n_log, n_lin)
    span = math.pi if half_phi else 2.0 * math.pi
    ph = (np.arange(n_phi) + 0.5) * span / n_phi
    wph = span / n_phi * (2.0 if half_phi else 1.0)
    H = np.stack(np.meshgrid(th, ph, indexing="ij"), -1).reshape(-1, 2)
    Wh = np.repeat(wth, n_phi) * wph
    h = np.stack([np.sin(H[:, 0]) * np.cos(H[:, 1]), np.sin(H[:, 0]) * np.sin(H[:, 1]), np.cos(H[:, 0])], 1)
    out = []
    for az in view_azimuths:
        for k, (m, wm) in enumerate(zip(mu, wmu)):
            s = math.sqrt(1 - m * m)
            wo = np.array([s * math.cos(az), s * math.sin(az), m])
            oh = h @ wo
            wi = 2.0 * oh[:, None] * h - wo
            ok = (oh > 0) & (wi[:, 2] > 1e-6)
            out.append((np.broadcast_to(wo, (ok.sum(), 3)), wi[ok], (Wh * 4.0 * oh)[ok] * wm / len(view_azimuths),
                        np.full(ok.sum(), k + len(mu) * list(view_azimuths).index(az))))
    wo, wi, W, idx = (np.concatenate([o[i] for o in out]) for i in range(4))
    wi = wi / np.linalg.norm(wi, axis=1, keepdims=True)
    return np.ascontiguousarray(wo), np.ascontiguousarray(wi), W, idx


# ----------------------------------------------------------------------------- models


class Model:
    """A single-point material as a callable ``f(wo, wi) -> (M, 3)`` (BSDF × cos, normal +z)."""

    def __init__(self, fn, name=""):
        self.fn = fn
        self.name = name

    def __call__(self, wo, wi):
        return np.asarray(self.fn(np.asarray(wo, dtype=np.float64), np.asarray(wi, dtype=np.float64)),
                          dtype=np.float64)


def _pick(obj, i):
    """Point ``i`` of a params dataclass (fields broadcast)."""
    import dataclasses

    vals = {}
    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        v = getattr(obj, f.name)
        if isinstance(v, str):
            vals[f.name] = v
            continue
        a = np.asarray(v)
        color = _color_field(obj, f)
        if a.ndim == 2 or (a.ndim == 1 and not color):
            a = a[i] if a.shape[0] > 1 else a[0]
        vals[f.name] = a
    return type(obj)(**vals)


def _color_field(obj, f):
    import dataclasses
    import sys as _sys

    spec = getattr(_sys.modules[type(obj).__module__], "_SPEC", None)
    if isinstance(spec, dict) and f.name in spec:
        return spec[f.name][0] == "color"
    d = f.default if f.default is not dataclasses.MISSING else (
        f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
    return np.asarray(d).shape == (3,)


def model(material, point=0, exact=True):
    """A :class:`Model` for point ``point`` of any supported material.

    Accepts Stack / SmitsParams / LobeSet (Smits), PreviewSurfaceParams (``exact`` selects Storm's
    shader or the textbook model), OpenPBRParams, StandardSurfaceParams, or a callable.
    """
    if isinstance(material, Model):
        return material
    if isinstance(material, (Stack, SmitsParams, Layer)):
        lobes = _collapse(material)
        return model(lobes, point)
    if isinstance(material, LobeSet):
        if material.n_points > 1:
            lobes = LobeSet({k: _lobe_at(v, point) for k, v in material.lobes.items()},
                            material.face_normal[min(point, material.face_normal.shape[0] - 1)], dtype=np.float64)
        else:
            lobes = material.astype(np.float64)
        return Model(lambda wo, wi: eval_bsdf(lobes, wo, wi), "smits")
    if isinstance(material, PreviewSurfaceParams):
        p = _pick(material, point) if material.n_points > 1 else material
        return Model(lambda wo, wi: eval_preview(p, wo, wi, exact=exact), "preview")
    if isinstance(material, OpenPBRParams):
        p = _pick(material, point)
        return Model(lambda wo, wi: eval_openpbr(p, wo, wi), "openpbr")
    if isinstance(material, StandardSurfaceParams):
        p = _pick(material, point)
        return Model(lambda wo, wi: eval_standard_surface(p, wo, wi), "standard_surface")
    if callable(material):
        return Model(material, "callable")
    raise SmitsError(f"material: expected a Smits Stack/SmitsParams/LobeSet or target params, got "
                     f"{type(material).__name__}")


def _lobe_at(lobe, i):
    def g(x):
        if x is None:
            return None
        x = np.asarray(x)
        return x[i:i + 1] if x.shape[0] > 1 else x
    return Lobe(cperp=g(lobe.cperp), cpar=g(lobe.cpar), normal=g(lobe.normal), tangent=g(lobe.tangent),
                p_t=g(lobe.p_t), p_b=g(lobe.p_b), eta=g(lobe.eta), fresnel_p=g(lobe.fresnel_p))


# ----------------------------------------------------------------------------- error figures


def _sky(w):
    """Fixed lighting of the lit sphere: a sky gradient (up = +y) plus a soft key blob."""
    up = w[..., 1]
    sky = np.where(up[..., None] >= 0, np.array([0.35, 0.45, 0.6]) * (0.6 + 0.4 * up[..., None]),
                   np.array([0.12, 0.1, 0.08]))
    key_dir = np.array([-0.45, 0.55, 0.70])
    key_dir = key_dir / np.linalg.norm(key_dir)
    c = w @ key_dir
    key = 8.0 * np.exp((c - 1.0) / 0.015)
    return sky + key[..., None] * np.array([1.0, 0.95, 0.85])


@lru_cache(maxsize=2)
def _sphere_setup(res=64, n_log=8, n_lin=6, n_phi=12):
    y, x = np.mgrid[0:res, 0:res]
    px = (x + 0.5) / res * 2 - 1
    py = 1 - (y + 0.5) / res * 2
    r2 = px * px + py * py
    inside = r2 < 1.0
    n = np.stack([px[inside], py[inside], np.sqrt(1 - r2[inside])], 1)
    view = np.array([0.0, 0.0, 1.0])
    # per pixel frame: z = n, x = projection of the view (so wo lies in the xz plane)
    t = view - (n @ view)[:, None] * n
    tl = np.linalg.norm(t, axis=1)
    alt = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    alt = alt - np.sum(alt * n, 1, keepdims=True) * n
    t = np.where(tl[:, None] > 1e-6, t / np.maximum(tl, 1e-12)[:, None], alt / np.linalg.norm(alt, axis=1, keepdims=True))
    b = np.cross(n, t)
    mu = np.clip(n @ view, 1e-4, 1.0)
    wo_l = np.stack([np.sqrt(1 - mu * mu), np.zeros_like(mu), mu], 1)
    th, wth = _theta_gauss(n_log, n_lin)
    ph = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    H = np.stack(np.meshgrid(th, ph, indexing="ij"), -1).reshape(-1, 2)
    Wh = np.repeat(wth, n_phi) * (2 * math.pi / n_phi)
    h = np.stack([np.sin(H[:, 0]) * np.cos(H[:, 1]), np.sin(H[:, 0]) * np.sin(H[:, 1]), np.cos(H[:, 0])], 1)
    oh = wo_l @ h.T  # (P, S)
    wi_l = 2 * oh[..., None] * h[None] - wo_l[:, None, :]
    ok = (oh > 0) & (wi_l[..., 2] > 1e-6)
    W = np.where(ok, Wh[None] * 4 * oh, 0.0)
    wi_w = wi_l[..., 0:1] * t[:, None] + wi_l[..., 1:2] * b[:, None] + wi_l[..., 2:3] * n[:, None]
    L = _sky(wi_w)  # (P, S, 3)
    P, S = ok.shape
    sel = ok.ravel()
    wo_rep = np.repeat(wo_l, S, axis=0)[sel]
    wi_rep = wi_l.reshape(-1, 3)[sel]
    wi_rep = wi_rep / np.linalg.norm(wi_rep, axis=1, keepdims=True)
    weight = (W[..., None] * L).reshape(-1, 3)[sel]
    pix = np.repeat(np.arange(P), S)[sel]
    return inside, np.ascontiguousarray(wo_rep), np.ascontiguousarray(wi_rep), weight, pix, P


def sphere_render(material, point=0, res=64):
    """The fixed lit-sphere render (res × res × 3, float64) of one material point.

    Orthographic unit sphere seen along −z, lit by :func:`_sky` (sky gradient + a soft key light
    ~7° wide), each pixel integrated on a fixed half-vector grid around the mirror direction
    (θh: 8 Gauss–Legendre nodes in ln θh on [1e-4, 0.15] rad + 6 on [0.15, π/2], :func:`_theta_gauss`;
    × 12 φh); no shadowing, background 0. The same quadrature is used
    for source and target models.
    """
    f = model(material, point)
    inside, wo, wi, weight, pix, P = _sphere_setup(res)
    val = f(wo, wi) * weight
    rad = np.zeros((P, 3))
    np.add.at(rad, pix, val)
    img = np.zeros((res, res, 3))
    img[inside] = rad
    return img


def conversion_errors(source, target, render=True, source_point=0, target_point=0, exact=True):
    """Error figures of ``target`` against ``source`` (single points; see :func:`model`).

    - ``albedo_rmse``: RMSE over view cosines (8 Gauss–Legendre μo × RGB) of the directional albedo;
    - ``bsdf_rel_l1``: ∫∫|f_t − f_s| dωi dμo / ∫∫ f_s (cosine-weighted BSDFs, RGB summed), with
      view azimuths 0° and 90° (anisotropic sources);
    - ``sphere_rmse``: RMSE of the lit-sphere renders over the sphere's pixels, relative to the mean
      of the source render (``render=False`` skips it: NaN).
    """
    fs = model(source, source_point, exact=exact)
    ft = model(target, target_point, exact=exact)
    wo, wi, W, idx = direction_grid(8, 20, 16, 24, False, (0.0, math.pi / 2))
    a = fs(wo, wi)
    b = ft(wo, wi)
    l1 = float(np.sum(W[:, None] * np.abs(a - b)) / max(np.sum(W[:, None] * a), 1e-12))
    n_idx = int(idx.max()) + 1
    ea = np.zeros((n_idx, 3))
    eb = np.zeros((n_idx, 3))
    np.add.at(ea, idx, a * W[:, None])
    np.add.at(eb, idx, b * W[:, None])
    x, w = np.polynomial.legendre.leggauss(8)
    wm = np.tile(0.5 * w, 2) / 2.0  # the grid's weights carry 1/2 per view azimuth
    ea /= wm[:, None]
    eb /= wm[:, None]
    albedo_rmse = float(np.sqrt(np.mean((ea - eb) ** 2)))
    out = dict(albedo_rmse=albedo_rmse, bsdf_rel_l1=l1, sphere_rmse=float("nan"))
    if render:
        inside = _sphere_setup(64)[0]
        ra = sphere_render(fs)[inside]
        rb = sphere_render(ft)[inside]
        out["sphere_rmse"] = float(np.sqrt(np.mean((ra - rb) ** 2)) / max(float(np.mean(ra)), 1e-9))
    return out


# ----------------------------------------------------------------------------- batch error figures
#
# conversion_errors_batch: the three figures of :func:`conversion_errors` for N material pairs at
# once, on one coarser direction set shared by all N (see BATCH_QUADRATURE), with the targets'
# per-pair arithmetic in numba kernels (the per-point parts come from the models' own code:
# openpbr._derived, standard_surface._derived, preview_surface._resolve, microfacet tables) and the
# Smits side through usdsmits.eval_bsdf on the expanded lobe fields.

#: quadrature of :func:`conversion_errors_batch` (documented in its docstring)
BATCH_QUADRATURE = dict(n_mu=8, n_log=12, n_lin=6, n_phi_half=4, sphere_res=24)

import cmath  # noqa: E402

import numba as _nb  # noqa: E402

_NJ = dict(cache=True, nogil=True)
#: the forward fits' kernels: numpy's division semantics (inf / nan, as the numpy code they replaced),
#: and no exception paths, so that the small per-point functions inline into the loops. (They inline
#: microfacet's per-point table functions too: numba's cache notices edits of this file only, so an
#: edit of those needs this file touched, or its __pycache__ cleared.)
_NJF = dict(cache=True, nogil=True, error_model="numpy")



@_nb.njit(**_NJ)
def _nb_ggx_v(hz, t2o, t2i, mo, alpha):
    a2 = alpha * alpha
    if hz <= 0.0:
        return 0.0
    d = hz * hz * (a2 - 1.0) + 1.0
    D = a2 / (math.pi * d * d + 1e-12)
    lo = 0.5 * (math.sqrt(1.0 + a2 * t2o) - 1.0)
    li = 0.5 * (math.sqrt(1.0 + a2 * t2i) - 1.0)
    return D / (1.0 + lo + li) / (4.0 * max(mo, 1e-9))


@_nb.njit(**_NJ)
def _nb_fdiel(c, eta):
    c = min(max(abs(c), 0.0), 1.0)
    s2 = (1.0 - c * c) / (eta * eta)
    if s2 >= 1.0:
        return 1.0
    ct = math.sqrt(min(max(1.0 - s2, 0.0), 1.0))
    rs = (c - eta * ct) / (c + eta * ct + 1e-12)
    rp = (eta * c - ct) / (eta * c + ct + 1e-12)
    return 0.5 * (rs * rs + rp * rp)


@_nb.njit(**_NJ)
def _nb_kc_ei(ew, n, imu, fmu):
    return (1.0 - fmu) * ew[n, imu] + fmu * ew[n, imu + 1]


_C1_FON = 0.5 - 2.0 / (3.0 * math.pi)


@_nb.njit(**_NJ)
def _nb_efon(mu, r):
    m = 1.0 - mu
    g = m * (0.0571085289 + m * (0.491881867 + m * (-0.332181442 + m * 0.0714429953)))
    return (1.0 + r * g) / (1.0 + _C1_FON * r)


@_nb.njit(**_NJ)
def _nb_openpbr(kk, mo, mi, hz, coh, t2o, t2i, sdot, imu, fmu,
                cw, a_coat, coat_ior, a_spec, eta, metal, sw, spec_color, f0m, b82, atten,
                ec_o, es_o, eo, ew, kc_den, fms, rho, dr, avg, rho_ms, tw, op, out):
    N = cw.shape[0]
    M = mo.shape[0]
    mb = 1.0 / 7.0
    for n in range(N):
        for j in range(M):
            k = kk[j]
            m_o = mo[j]
            m_i = mi[j]
            c = min(max(coh[j], 0.0), 1.0)
            tc = 1.0 - cw[n] * ec_o[n, k]
            res0 = 0.0
            res1 = 0.0
            res2 = 0.0
            if cw[n] > 0.0:
                v = _nb_ggx_v(hz[j], t2o[j], t2i[j], m_o, a_coat[n])
                cv = cw[n] * v * _nb_fdiel(c, coat_ior[n])
                res0 += cv
                res1 += cv
                res2 += cv
            vs = _nb_ggx_v(hz[j], t2o[j], t2i[j], m_o, a_spec[n])
            sp = (1.0 - metal[n]) * vs * _nb_fdiel(c, eta[n])
            mw = metal[n] * sw[n]
            u = 1.0 - c
            u5 = u * u * u * u * u
            u6 = c * u5 * u
            ei = _nb_kc_ei(ew, n, imu[j], fmu[j])
            shape = (1.0 - eo[n, k]) * (1.0 - ei) / kc_den[n] * max(m_i, 0.0)
            ts = 1.0 - es_o[n, k]
            # EON diffuse
            r = dr[n]
            moc = min(max(m_o, 1e-9), 1.0)
            mic = min(max(m_i, 1e-9), 1.0)
            s = sdot[j]
            st = s / max(moc, mic) if s > 0 else s
            AF = 1.0 / (1.0 + _C1_FON * r)
            fss = AF * (1.0 + r * st) / math.pi
            if r > 0:
                ms = (max(1e-7, 1.0 - _nb_efon(moc, r)) * max(1e-7, 1.0 - _nb_efon(mic, r))
                      / max(1e-7, 1.0 - avg[n]) / math.pi)
            else:
                ms = 0.0
            dw = (1.0 - metal[n]) * (1.0 - tw[n]) * ts
            for ch in range(3):
                fs_ = f0m[n, ch] + (1.0 - f0m[n, ch]) * u5
                f82 = min(max(fs_ - u6 * b82[n, ch], 0.0), 1.0)
                under = atten[n, ch] * tc
                val = sp * spec_color[n, ch] + mw * vs * f82 + mw * fms[n, ch] * shape
                dif = (rho[n, ch] * fss + (rho_ms[n, ch] * ms if r > 0 else 0.0)) * m_i
                val = under * (val + dw * dif)
                if ch == 0:
                    res0 += val
                elif ch == 1:
                    res1 += val
                else:
                    res2 += val
            out[n, j, 0] = res0 * op[n]
            out[n, j, 1] = res1 * op[n]
            out[n, j, 2] = res2 * op[n]


@_nb.njit(**_NJ)
def _nb_standard_surface(kk, mo, mi, hz, coh, t2o, t2i, sdot, imu, fmu,
                         cw, a_coat, coat_ior, a_main, eta, metal, sw, spec_color, n_met, k_met, atten,
                         ec_o, es_o, eo, ew, kc_den, fms, sigma, base, diff_color, trans, cov, out):
    N = cw.shape[0]
    M = mo.shape[0]
    for n in range(N):
        s2 = sigma[n] * sigma[n]
        A = 1.0 - 0.5 * s2 / (s2 + 0.33)
        B = 0.45 * s2 / (s2 + 0.09)
        for j in range(M):
            k = kk[j]
            m_o = mo[j]
            m_i = mi[j]
            c = min(max(coh[j], 0.0), 1.0)
            tc = 1.0 - cw[n] * ec_o[n, k]
            coat = 0.0
            if cw[n] > 0.0:
                coat = cw[n] * _nb_ggx_v(hz[j], t2o[j], t2i[j], m_o, a_coat[n]) * _nb_fdiel(c, coat_ior[n])
            vm = _nb_ggx_v(hz[j], t2o[j], t2i[j], m_o, a_main[n])
            sp = (1.0 - metal[n]) * sw[n] * vm * _nb_fdiel(c, eta[n])
            ei = _nb_kc_ei(ew, n, imu[j], fmu[j])
            shape = (1.0 - eo[n, k]) * (1.0 - ei) / kc_den[n] * max(m_i, 0.0)
            ts = 1.0 - sw[n] * es_o[n, k]
            s = sdot[j]
            st = s / max(max(m_o, m_i), 1e-9) if s > 0 else 0.0
            on = (A + B * st) * m_i / math.pi
            dw = (1.0 - metal[n]) * ts * (1.0 - trans[n]) * base[n] * on
            cc = min(max(abs(c), 1e-9), 1.0)
            for ch in range(3):
                fc = 0.0
                if metal[n] > 0.0:
                    e = complex(n_met[n, ch], k_met[n, ch])
                    e2 = e * e
                    root = cmath.sqrt(e2 - (1.0 - cc * cc))
                    rs = (cc - root) / (cc + root)
                    rp = (e2 * cc - root) / (e2 * cc + root)
                    fc = 0.5 * (abs(rs) ** 2 + abs(rp) ** 2)
                    fc = min(max(fc, 0.0), 1.0)
                under = atten[n, ch] * tc
                val = coat + under * (sp * spec_color[n, ch] + metal[n] * vm * fc + metal[n] * fms[n, ch] * shape
                                      + dw * diff_color[n, ch])
                out[n, j, ch] = val * cov[n, ch]


@_nb.njit(**_NJ)
def _nb_storm_w(alpha, nh2, s2, ne, nl, pi, eps, exact):
    a2 = alpha * alpha
    den = nh2 * a2 + s2
    if exact:
        d = (a2 + 0.001) / (pi * den * den)
    else:
        d = a2 / (pi * den * den)
    kq = 0.5 * alpha
    g = ne / (ne * (1.0 - kq) + kq) * (nl / (nl * (1.0 - kq) + kq))
    return g * d / (4.0 * nl * ne + eps) * nl


@_nb.njit(**_NJ)
def _nb_preview(mo, mi, nh2, s2, eh, diffuse, f0, f90, rough, coat, coat_f0, coat_rough, scale, exact, out):
    N = rough.shape[0]
    M = mo.shape[0]
    pi = 3.1415 if exact else math.pi
    eps = 0.001 if exact else 0.0
    for n in range(N):
        a_s = rough[n] * rough[n]
        a_c = coat_rough[n] * coat_rough[n]
        for j in range(M):
            ne = mo[j]
            nl = mi[j]
            fres = max(0.0, 1.0 - eh[j]) ** 5
            # specular weights (evaluateDirectSpecular × N·L)
            ws = _nb_storm_w(a_s, nh2[j], s2[j], ne, nl, pi, eps, exact)
            wc = _nb_storm_w(a_c, nh2[j], s2[j], ne, nl, pi, eps, exact) if coat[n] != 0.0 else 0.0
            cf = coat_f0[n] + (1.0 - coat_f0[n]) * fres
            for ch in range(3):
                f = f0[n, ch] + (f90[n, ch] - f0[n, ch]) * fres
                val = diffuse[n, ch] * (1.0 - f) * nl / pi + f * ws + coat[n] * cf * wc
                out[n, j, ch] = val * scale[n]


def _theta_gauss(n_log, n_lin, lo=1e-4, split=0.15):
    """θh nodes and solid-angle weights (per unit φ): Gauss–Legendre in ln θ on [lo, split]
    (dω = sin θ · θ d(ln θ)), Gauss–Legendre in θ on [split, π/2], plus the cap [0, lo]."""
    x, w = np.polynomial.legendre.leggauss(n_log)
    a, b = math.log(lo), math.log(split)
    u = a + (b - a) * 0.5 * (x + 1)
    t1 = np.exp(u)
    w1 = (b - a) * 0.5 * w * np.sin(t1) * t1
    x, w = np.polynomial.legendre.leggauss(n_lin)
    t2 = split + (math.pi / 2 - split) * 0.5 * (x + 1)
    w2 = (math.pi / 2 - split) * 0.5 * w * np.sin(t2)
    return np.concatenate([[0.5 * lo], t1, t2]), np.concatenate([[1 - math.cos(lo)], w1, w2])


class _BatchGrid:
    """One shared direction set: view cosines × half vectors, weights, per-direction angle terms,
    and the lit-sphere operator. ``full``: φh over [0, 2π) at view azimuths 0 and π/2 (for
    anisotropic or tilted Smits lobes); else φh over [0, π] with doubled weights (isotropic)."""

    def __init__(self, n_mu, n_log, n_lin, n_phi_half, sphere_res, full):
        x, w = np.polynomial.legendre.leggauss(n_mu)
        mu, wmu = 0.5 * (x + 1.0), 0.5 * w
        th, wth = _theta_gauss(n_log, n_lin)
        n_phi = 2 * n_phi_half if full else n_phi_half
        span = 2 * math.pi if full else math.pi
        ph = (np.arange(n_phi) + 0.5) * span / n_phi
        wph = span / n_phi * (1.0 if full else 2.0)
        TH, PH = np.meshgrid(th, ph, indexing="ij")
        TH, PH = TH.ravel(), PH.ravel()
        lin = np.repeat(np.arange(len(th)) > n_log, n_phi)  # the uniform θh cells
        Wh = np.repeat(wth, n_phi) * wph
        h = np.stack([np.sin(TH) * np.cos(PH), np.sin(TH) * np.sin(PH), np.cos(TH)], 1)
        azs = (0.0, math.pi / 2) if full else (0.0,)
        S = h.shape[0]
        wo, wi, W, kk, cols = [], [], [], [], []
        for a, az in enumerate(azs):
            for k, (m, wm) in enumerate(zip(mu, wmu)):
                s = math.sqrt(1 - m * m)
                o = np.array([s * math.cos(az), s * math.sin(az), m])
                # rotate the half-vector grid with the view azimuth (the grid is symmetric anyway)
                ca, sa = math.cos(az), math.sin(az)
                hr = np.stack([ca * h[:, 0] - sa * h[:, 1], sa * h[:, 0] + ca * h[:, 1], h[:, 2]], 1)
                oh = hr @ o
                v = 2.0 * oh[:, None] * hr - o
                ok = (oh > 0) & (v[:, 2] > 1e-6)
                wgt = Wh * 4.0 * oh
                # calibrate the coarse uniform cells so that a Lambertian integrates to 1 exactly
                # (the log cells near the mirror direction, where sharp lobes live, are kept)
                vz = np.where(ok, v[:, 2] / np.maximum(np.linalg.norm(v, axis=1), 1e-12), 0.0) / math.pi
                e_log = np.sum((wgt * vz)[ok & ~lin])
                e_lin = np.sum((wgt * vz)[ok & lin])
                wgt = np.where(lin, wgt * (1.0 - e_log) / max(e_lin, 1e-12), wgt)
                wo.append(np.broadcast_to(o, (ok.sum(), 3)))
                wi.append(v[ok])
                W.append(wgt[ok] * wm / len(azs))
                kk.append(np.full(ok.sum(), k + n_mu * a))
                # column index of (a, k, s) for the sphere operator (-1: dropped)
                col = np.full(S, -1)
                col[ok] = np.arange(ok.sum()) + sum(len(c) for c in wo[:-1])
                cols.append(col)
        self.wo = np.ascontiguousarray(np.concatenate(wo))
        wi = np.concatenate(wi)
        self.wi = np.ascontiguousarray(wi / np.linalg.norm(wi, axis=1, keepdims=True))
        self.W = np.concatenate(W)
        self.k = np.concatenate(kk).astype(np.int64)
        self.n_nodes = n_mu * len(azs)
        self.M = self.W.shape[0]
        self.wmu_nodes = np.tile(wmu, len(azs)) / len(azs)
        # albedo operator: E[node] = Σ_j f_j W_j / wmu[node]
        Q = np.zeros((self.M, self.n_nodes))
        Q[np.arange(self.M), self.k] = self.W / self.wmu_nodes[self.k]
        self.Q = Q
        self._angles()
        self._sphere(mu, h, Wh, cols[:n_mu], n_phi_half, full, sphere_res)

    def _angles(self):
        wo, wi = self.wo, self.wi
        mo, mi = wo[:, 2], wi[:, 2]
        hv = wo + wi
        hn = hv / (np.linalg.norm(hv, axis=1, keepdims=True) + 1e-12)
        self.mo, self.mi = mo.copy(), mi.copy()
        self.hz = hn[:, 2].copy()
        self.coh = np.clip(np.sum(wo * hn, axis=1), 0.0, 1.0)
        t2 = lambda m: (1.0 - np.clip(np.abs(m), 1e-9, 1) ** 2) / np.clip(np.abs(m), 1e-9, 1) ** 2  # noqa: E731
        self.t2o, self.t2i = t2(mo), t2(mi)
        self.sdot = np.sum(wo * wi, axis=1) - mo * mi
        i, f = mf._lerp_idx(np.abs(mi), mf._MU)
        self.imu, self.fmu = i.astype(np.int64), f
        from .preview_surface import _half_angles

        self.nh2, self.s2, self.eh = _half_angles(wo, wi, np.array([0.0, 0.0, 1.0]))

    def _sphere(self, mu, h, Wh, cols, n_phi_half, full, res):
        """Lit-sphere operator A (3, M, P): render[p, c] = Σ_j A[c, j, p] f_j[c]."""
        y, x = np.mgrid[0:res, 0:res]
        px = (x + 0.5) / res * 2 - 1
        py = 1 - (y + 0.5) / res * 2
        r2 = px * px + py * py
        inside = r2 < 1.0
        n = np.stack([px[inside], py[inside], np.sqrt(1 - r2[inside])], 1)
        view = np.array([0.0, 0.0, 1.0])
        t = view - (n @ view)[:, None] * n
        tl = np.linalg.norm(t, axis=1)
        alt = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        alt = alt - np.sum(alt * n, 1, keepdims=True) * n
        t = np.where(tl[:, None] > 1e-6, t / np.maximum(tl, 1e-12)[:, None],
                     alt / np.linalg.norm(alt, axis=1, keepdims=True))
        b = np.cross(n, t)
        mp = np.clip(n @ view, 1e-4, 1.0)
        P = mp.shape[0]
        # full half-vector set of the lighting (φh over 2π) and its column in the evaluation grid
        if full:
            hs, ws, smap = h, Wh, np.arange(h.shape[0])
        else:
            mirror = h * np.array([1.0, -1.0, 1.0])
            hs = np.concatenate([h, mirror])
            ws = np.concatenate([Wh, Wh]) * 0.5
            smap = np.concatenate([np.arange(h.shape[0])] * 2)
        wo_l = np.stack([np.sqrt(1 - mp * mp), np.zeros(P), mp], 1)
        oh = wo_l @ hs.T
        wil = 2 * oh[..., None] * hs[None] - wo_l[:, None, :]
        ok = (oh > 0) & (wil[..., 2] > 1e-6)
        Wp = np.where(ok, ws[None] * 4 * oh, 0.0)
        wiw = wil[..., 0:1] * t[:, None] + wil[..., 1:2] * b[:, None] + wil[..., 2:3] * n[:, None]
        L = _sky(wiw) * Wp[..., None]  # (P, S', 3)
        # interpolate f between the two view-cosine rings around each pixel (at the same half vector)
        i = np.clip(np.searchsorted(mu, mp) - 1, 0, len(mu) - 2)
        f = np.clip((mp - mu[i]) / (mu[i + 1] - mu[i]), 0.0, 1.0)
        A = np.zeros((3, self.M, P))
        cols = np.stack(cols)  # (n_mu, S)
        pix = np.arange(P)
        for s_ in range(hs.shape[0]):
            c0 = cols[i, smap[s_]]
            c1 = cols[i + 1, smap[s_]]
            w0 = np.where(c0 >= 0, 1 - f, 0.0)
            w1 = np.where(c1 >= 0, f, 0.0)
            tot = w0 + w1
            w0 = np.where(tot > 0, w0 / np.maximum(tot, 1e-12), 0.0)
            w1 = np.where(tot > 0, w1 / np.maximum(tot, 1e-12), 0.0)
            for cc, ww in ((c0, w0), (c1, w1)):
                sel = (cc >= 0) & (ww > 0)
                for ch in range(3):
                    np.add.at(A[ch], (cc[sel], pix[sel]), ww[sel] * L[sel, s_, ch])
        self.A = A
        self.A32 = np.ascontiguousarray(A, dtype=np.float32)
        self.A_sum = A.sum(2)
        self.n_pix = P
        # the operator by blocks of pixels between the same two view-cosine rings: a pixel reads
        # only those rings' columns, so each block is a dense (3, its columns, its pixels) matrix
        # (a quarter of A's entries for 8 rings; the render is the same sums without the zeros)
        blocks = []
        for ring in np.unique(i):
            px_ = np.flatnonzero(i == ring)
            rows = np.flatnonzero(np.any(A[:, :, px_] != 0.0, axis=(0, 2)))
            blocks.append((rows, np.ascontiguousarray(self.A32[:, rows][:, :, px_])))
        self.blocks = blocks


@lru_cache(maxsize=4)
def _batch_grid(full=False, **kw):
    q = dict(BATCH_QUADRATURE)
    q.update(kw)
    return _BatchGrid(q["n_mu"], q["n_log"], q["n_lin"], q["n_phi_half"], q["sphere_res"], bool(full))


def _rows(d, n):
    """Broadcast a dict of per-point arrays (first axis 1 or n) to n points, contiguous float64."""
    out = {}
    for k, v in d.items():
        a = np.asarray(v)
        if a.dtype == bool:
            a = a.astype(np.float64)
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 0:
            a = a.reshape(1)
        if a.shape[0] != n:
            a = np.broadcast_to(a[:1], (n,) + a.shape[1:])
        out[k] = np.ascontiguousarray(a)
    return out


def _mu_tab(fn, n):
    """fn(μ (n, K)) on the table's μ axis for the Kulla–Conty lookups."""
    return np.ascontiguousarray(fn(np.broadcast_to(mf._MU, (n, mf._MU.size))))


def _mx_albedos(node_mu, n, coat_rough, coat_ior, rough, eta, metal_fresnel):
    """The albedo terms OpenPBR and Standard Surface share on the batch grid's view cosines
    ``node_mu``: coat and specular dielectric albedos and the white GGX albedo per node, the white
    albedo table over μ, the Kulla–Conty denominator and the multiple-scattering Fresnel."""
    K = node_mu.size
    at = lambda fn: np.ascontiguousarray(fn(np.broadcast_to(node_mu, (n, K))))  # noqa: E731
    ec_o = at(lambda mu: mf.diel_albedo(mu, coat_rough[:, None], coat_ior[:, None]))
    es_o = at(lambda mu: mf.diel_albedo(mu, rough[:, None], eta[:, None]))
    eo = at(lambda mu: mf.ggx_albedo_white(mu, rough[:, None]))
    ew = _mu_tab(lambda mu: mf.ggx_albedo_white(mu, rough[:, None]), n)
    eavg = mf.ggx_albedo_avg(rough)
    favg = mf.fresnel_avg(metal_fresnel, n)
    fms = favg * favg * eavg[:, None] / (1.0 - favg * (1.0 - eavg[:, None]))
    kc_den = np.pi * np.maximum(1.0 - eavg, 1e-6)
    return ec_o, es_o, eo, ew, kc_den, fms


def _eval_targets_batch(mat, G, n, exact):
    """(n, M, 3) values of target params ``mat`` on the batch grid ``G``."""
    out = np.empty((n, G.M, 3))
    K = G.n_nodes
    # view cosine of each node (node k → mu); azimuth copies share it
    node_mu = np.zeros(K)
    node_mu[G.k] = G.mo
    if isinstance(mat, PreviewSurfaceParams):
        from .preview_surface import _resolve

        r = _rows(_resolve(mat, n if mat.n_points == 1 else mat.n_points, True), n)
        _nb_preview(G.mo, G.mi, G.nh2, G.s2, G.eh, r["diffuse"], r["f0"], r["f90"], r["rough"], r["coat"],
                    r["coat_f0"], r["coat_rough"], r["scale"], bool(exact), out)
        return out
    if isinstance(mat, OpenPBRParams):
        from .openpbr import _derived as _od, _metal_fresnel as _omf

        q, m = _od(mat)
        q = _rows(q, n)
        ec_o, es_o, eo, ew, kc_den, fms = _mx_albedos(node_mu, n, q["coat_roughness"], q["coat_ior"],
                                                      q["r_spec"], q["eta"], _omf(q))
        f0m = q["base_weight"][:, None] * q["base_color"]
        mb = 1.0 / 7.0
        fsb = f0m + (1.0 - f0m) * (1.0 - mb) ** 5
        b82 = fsb * (1.0 - q["specular_color"]) / (mb * (1.0 - mb) ** 6)
        rho = f0m
        r = q["base_diffuse_roughness"]
        AF = 1.0 / (1.0 + mf._C1_FON * r)
        avg = AF * (1.0 + mf._C2_FON * r)
        rho_ms = rho * rho * avg[:, None] / (1.0 - rho * (1.0 - avg[:, None]))
        c = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        _nb_openpbr(G.k, G.mo, G.mi, G.hz, G.coh, G.t2o, G.t2i, G.sdot, G.imu, G.fmu,
                    q["coat_weight"], q["a_coat"], q["coat_ior"], q["a_spec"], q["eta"], q["base_metalness"],
                    q["specular_weight"], q["specular_color"], c(f0m), c(b82), c(q["atten"]), ec_o, es_o, eo, ew,
                    c(kc_den), c(fms), c(rho), r, c(avg), c(rho_ms), q["transmission_weight"],
                    q["geometry_opacity"], out)
        return out
    if isinstance(mat, StandardSurfaceParams):
        from .standard_surface import _derived as _sd, _metal_fresnel as _smf

        q, m = _sd(mat)
        q = _rows(q, n)
        ec_o, es_o, eo, ew, kc_den, fms = _mx_albedos(node_mu, n, q["coat_roughness"], q["coat_IOR"],
                                                      q["r_main"], q["eta"], _smf(q))
        c = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        _nb_standard_surface(G.k, G.mo, G.mi, G.hz, G.coh, G.t2o, G.t2i, G.sdot, G.imu, G.fmu,
                             q["coat"], q["a_coat"], q["coat_IOR"], q["a_main"], q["eta"], q["metalness"],
                             q["specular"], q["specular_color"], c(q["n_met"]), c(q["k_met"]), c(q["atten"]),
                             ec_o, es_o, eo, ew, c(kc_den), c(fms), q["diffuse_roughness"], q["base"],
                             c(q["diff_color"]), q["transmission"], c(q["opacity"]), out)
        return out
    raise SmitsError(f"material: expected target params, got {type(mat).__name__}")


def _smits_full_mask(ls):
    """Points whose lobes are anisotropic or not aligned with +z (need the full grid)."""
    P = ls.n_points
    z = np.array([0.0, 0.0, 1.0])
    full = np.zeros(P, dtype=bool)
    fnrm = np.broadcast_to(ls.face_normal, (P, 3))
    full |= np.abs(fnrm - z).max(1) > 1e-9
    for lobe in ls.lobes.values():
        nr = np.broadcast_to(np.asarray(lobe.normal, dtype=np.float64), (P, 3))
        full |= np.abs(nr - z).max(1) > 1e-9
        if lobe.p_t is not None and lobe.p_b is not None:
            full |= np.broadcast_to(np.abs(np.log(np.asarray(lobe.p_t) / np.asarray(lobe.p_b))) > 1e-9, (P,))
    return full


def _eval_smits_batch(ls, G, idx, chunk=16_000):
    """(len(idx), M, 3) values of points ``idx`` of the LobeSet ``ls`` on the grid ``G``
    (float32 kernels: the figures need ~1e-6 relative, not float64; chunks small enough for the
    expanded lobe fields to stay in cache)."""
    import copy

    n = len(idx)
    out = np.empty((n, G.M, 3))
    ls32 = ls if ls.dtype == np.float32 else _as32(ls)
    per = max(1, chunk // G.M)
    wo = np.tile(G.wo, (min(per, n), 1))
    wi = np.tile(G.wi, (min(per, n), 1))
    if ls32.F.shape[1] == 1:
        one = eval_bsdf(ls32, G.wo, G.wi)
        out[:] = one[None]
        return out
    sub = copy.copy(ls32)
    for lo in range(0, n, per):
        sl = idx[lo:lo + per]
        k = len(sl)
        sub.F = np.ascontiguousarray(np.repeat(ls32.F[:, sl], G.M, axis=1))
        sub.n_points = k * G.M
        out[lo:lo + k] = eval_bsdf(sub, wo[:k * G.M], wi[:k * G.M]).reshape(k, G.M, 3)
    return out


def _as32(ls):
    import copy

    c = copy.copy(ls)
    c.dtype = np.dtype(np.float32)
    c.F = np.ascontiguousarray(ls.F, dtype=np.float32)
    c.norm_table, c.fresnel_table, c.aniso_table = (np.ascontiguousarray(t, dtype=np.float32) for t in
                                                    (ls.norm_table, ls.fresnel_table, ls.aniso_table))
    return c


def _batch_n(mat):
    if isinstance(mat, BatchValues):
        return mat.n
    if isinstance(mat, (Stack, SmitsParams, Layer, LobeSet)):
        return _collapse(mat).n_points
    if isinstance(mat, (PreviewSurfaceParams,)):
        return mat.n_points
    if isinstance(mat, (OpenPBRParams, StandardSurfaceParams)):
        from .openpbr import _derived as _od
        from .standard_surface import _derived as _sd

        return (_od if isinstance(mat, OpenPBRParams) else _sd)(mat)[1]
    raise SmitsError(f"material: expected a Smits Stack/SmitsParams/LobeSet or target params, got "
                     f"{type(mat).__name__}")


class BatchValues:
    """A material's values (its own N points) on the batch grid; pass it as ``source`` (or
    ``target``) of :func:`conversion_errors_batch` to reuse it for several targets."""

    def __init__(self, material, exact=True):
        self.exact = bool(exact)
        if isinstance(material, (Stack, SmitsParams, Layer)):
            material = _collapse(material)
        self.material = material
        self.n = _batch_n(material)
        G = _batch_grid(False)
        if isinstance(material, LobeSet):
            self.full = _smits_full_mask(material)
            self.half = self._smits(G, np.arange(self.n))
        else:
            self.full = np.zeros(self.n, dtype=bool)
            self.half = _eval_targets_batch(material, G, self.n, self.exact)

    def _smits(self, G, idx):
        ls = self.material
        if ls.n_points == 1:
            one = _eval_smits_batch(ls, G, np.zeros(1, int))
            return np.broadcast_to(one, (len(idx),) + one.shape[1:])
        return _eval_smits_batch(ls, G, idx)

    def full_values(self, idx):
        """(len(idx), M_full, 3) values on the full grid for points ``idx``."""
        G = _batch_grid(True)
        if isinstance(self.material, LobeSet):
            return self._smits(G, idx)
        if self.n == 1:
            one = _eval_targets_batch(self.material, G, 1, self.exact)
            return np.broadcast_to(one, (len(idx),) + one.shape[1:])
        return _eval_targets_batch(_take_points(self.material, idx), G, len(idx), self.exact)


def _take_points(mat, idx):
    """Points ``idx`` of target params (fields broadcast)."""
    import dataclasses

    n = _batch_n(mat)
    vals = {}
    for f in dataclasses.fields(mat):
        if not f.init:
            continue
        v = getattr(mat, f.name)
        if isinstance(v, str):
            vals[f.name] = v
            continue
        a = np.asarray(v)
        color = _color_field(mat, f)
        if (a.ndim == 2) or (a.ndim == 1 and not color):
            a = a[idx] if a.shape[0] == n and n > 1 else np.broadcast_to(a[:1], (len(idx),) + a.shape[1:])
        vals[f.name] = a
    return type(mat)(**vals)


def _figures(fs, ft, G, render):
    n, M, _ = fs.shape
    d = ft - fs
    l1 = np.abs(d).sum(2) @ G.W / np.maximum(fs.sum(2) @ G.W, 1e-12)
    dE = (d.transpose(0, 2, 1).reshape(n * 3, M) @ G.Q)
    alb = np.sqrt(np.mean(dE.reshape(n, -1) ** 2, axis=1))
    sph = np.full(n, np.nan)
    if render:
        # mean of the source render: one vector; the difference render: float32 matrix products
        mean_a = sum(fs[:, :, c] @ G.A_sum[c] for c in range(3)) / (3 * G.n_pix)
        # (per channel contiguous, by the operator's ring blocks: see _BatchGrid._sphere)
        d32 = np.ascontiguousarray(d.transpose(2, 0, 1), dtype=np.float32)
        sq = np.zeros(n)
        for rows, blk in G.blocks:
            for c in range(3):
                r = d32[c][:, rows] @ blk[c]
                sq += np.einsum("ij,ij->i", r, r, dtype=np.float64)
        sph = np.sqrt(sq / (3 * G.n_pix)) / np.maximum(mean_a, 1e-9)
    return dict(albedo_rmse=alb, bsdf_rel_l1=l1, sphere_rmse=sph)


_LAST_SOURCE = []


def _values(mat, exact):
    """BatchValues of ``mat``, reusing the last one made for the same object (a source converted
    to several targets is evaluated once)."""
    if isinstance(mat, BatchValues):
        return mat
    for obj, ex, bv in _LAST_SOURCE:
        if obj is mat and ex == exact:
            return bv
    bv = BatchValues(mat, exact)
    if isinstance(mat, (Stack, SmitsParams, Layer, LobeSet)):
        _LAST_SOURCE[:] = [(mat, exact, bv)]
    return bv


def conversion_errors_batch(source, target, exact=True, render=True):
    """The figures of :func:`conversion_errors` for N material pairs at once: dict of (N,) arrays.

    ``source`` / ``target``: materials over N points (Stack / SmitsParams / LobeSet, or
    PreviewSurfaceParams / OpenPBRParams / StandardSurfaceParams; a 1-point one broadcasts), or a
    :class:`BatchValues` made once and reused for several targets. ``exact`` selects Storm's
    UsdPreviewSurface (as in :func:`conversion_errors`).

    Quadrature (:data:`BATCH_QUADRATURE`, shared by all N): 8 Gauss–Legendre view cosines × a
    half-vector grid of 6 log-spaced θh cells (1e-4…0.15 rad) + 6 uniform cells (…π/2) × 6 φh
    cells over [0, π] (isotropic mirror symmetry, weights doubled) — 576 direction pairs. Points
    whose Smits lobes are anisotropic or tilted are evaluated on the full φh range at view
    azimuths 0 and π/2 (1152 pairs each) as the accurate figures do. The lit sphere is rendered
    at 24×24 pixels (452 inside) with the same half vectors (mirrored to the full circle) around
    each pixel's mirror direction, the BSDF value at the pixel's view cosine interpolated
    linearly between the two neighbouring view-cosine rings of the grid; one fixed linear
    operator (3 × 576 × 452) applied to the N × 576 values. Agreement with the accurate
    :func:`conversion_errors` (tests/test_fit.py::test_batch_errors_agree): within 15 %
    relative or 0.01 absolute for each figure. The albedo RMSE is over 8 view cosines × RGB.
    """
    S = _values(source, exact)
    T = _values(target, exact)
    n = max(S.n, T.n)
    if S.n not in (1, n) or T.n not in (1, n):
        raise SmitsError(f"source/target: {S.n} and {T.n} points do not pair")
    fs = np.broadcast_to(S.half, (n,) + S.half.shape[1:])
    ft = np.broadcast_to(T.half, (n,) + T.half.shape[1:])
    out = _figures(fs, ft, _batch_grid(False), render)
    full = np.broadcast_to(S.full, (n,)) | np.broadcast_to(T.full, (n,))
    if np.any(full):
        idx = np.nonzero(full)[0]
        sidx = idx if S.n > 1 else np.zeros(len(idx), int)
        tidx = idx if T.n > 1 else np.zeros(len(idx), int)
        sub = _figures(S.full_values(sidx), T.full_values(tidx), _batch_grid(True), render)
        for k in out:
            out[k][idx] = sub[k]
    return out


# ----------------------------------------------------------------------------- tables


@lru_cache(maxsize=1)
def load_tables(path=None):
    """The fit tables (dict of arrays) from ``converters/tables/fits.npz``."""
    path = TABLE_PATH if path is None else path
    if not os.path.exists(path):
        raise SmitsError(f"tables: {path} is missing; run converters/precompute_fits.py")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


#: A family's tables as the compiled fits read them: one float64 buffer (:func:`_family_buffer`; one
#: array, so that the per-point functions take it without the reference counting a tuple of arrays
#: costs). Header (_FB_HEAD values): 0–2 the sizes nc, ns, nls; 3–4 the cones' range (degrees);
#: 5–6 ln of the single-lobe roughness at its ends; 7–8 the cone clamp (K.CONE_MIN/MAX_DEGREES);
#: 9–10 the single-lobe roughness at its ends; 11–13 the inverse node spacing of the ln-cone, share
#: and Lambertian-share axes. Then ln cones (nc), shares (ns), the single-lobe roughness made
#: monotone (nc), Lambertian shares (nls), the merge table (nc·nc·ns·3), the Lambertian table
#: (nc·nls·3) and the slopes of ln cone over the single-lobe roughness (nc − 1).
_FB_HEAD = 16


@lru_cache(maxsize=4)
def _family_buffer(family):
    T = load_tables()
    cones, shares, lshares = T["cones"], T["shares"], T["lambert_shares"]
    nc, ns, nls = len(cones), len(shares), len(lshares)
    if shares[-1] != 1.0:
        raise SmitsError("tables: the share axis must end at 1 (see _nb_single_ij)")
    # the single-lobe roughness over the cones (made monotone) for the inverse lookup
    g = np.maximum.accumulate(T[f"merge_{family}"][np.arange(nc), np.arange(nc), -1, 0])
    lg = np.log(np.maximum(g, 1e-6))
    gc = np.maximum(g, 1e-6)
    lc = _log_cones()
    gx = g + np.arange(nc) * 1e-9
    head = [nc, ns, nls, cones[0], cones[-1], lg[0], lg[-1], K.CONE_MIN_DEGREES, K.CONE_MAX_DEGREES, gc[0], gc[-1],
            (nc - 1) / (lc[-1] - lc[0]), (ns - 1) / (shares[-1] - shares[0]), (nls - 1) / (lshares[-1] - lshares[0]),
            0, 0]
    assert len(head) == _FB_HEAD
    parts = (head, lc, shares, gx, lshares, T[f"merge_{family}"].ravel(), T[f"lambert_{family}"].ravel(),
             (lc[1:] - lc[:-1]) / (gx[1:] - gx[:-1]))
    return np.ascontiguousarray(np.concatenate([np.asarray(x, np.float64).ravel() for x in parts]))


@_nb.njit(**_NJF)
def _nb_axis(x, buf, off, n, inv):
    """(index, fraction) of ``x`` on the increasing axis ``buf[off:off + n]``: ``x`` clamped to the
    axis, the cell left of ``searchsorted(axis, x)`` (a node ends the cell below it). The cell is
    guessed as on a uniform axis of ``inv`` nodes per unit and moved to the one ``searchsorted``
    gives (the tables' axes are uniform in ln cone and in share: the moves are rare)."""
    a0, an = buf[off], buf[off + n - 1]
    if x < a0:
        x = a0
    if x > an:
        x = an
    u = (x - a0) * inv
    i = int(u) if u >= 0.0 else 0           # (a NaN x: the first cell, as searchsorted's)
    i = min(max(i, 0), n - 2)
    while i > 0 and buf[off + i] >= x:
        i -= 1
    while i < n - 2 and buf[off + i + 1] < x:
        i += 1
    return i, (x - buf[off + i]) / (buf[off + i + 1] - buf[off + i])


@_nb.njit(**_NJF)
def _nb_cone_at(fb, cone):
    """(index, fraction) of a cone (degrees, clamped to the table's) on the tables' ln-cone axis."""
    return _nb_axis(math.log(min(max(cone, fb[3]), fb[4])), fb, _FB_HEAD, int(fb[0]), fb[11])


@_nb.njit(**_NJF)
def _nb_merge_ij(fb, i, fi, j, fj, share):
    """The merge table at cone coordinates (i, fi), (j, fj) (:func:`_nb_cone_at`) and ``share``:
    (roughness, gain, residual), trilinear."""
    nc, ns, nls = int(fb[0]), int(fb[1]), int(fb[2])
    k, fk = _nb_axis(share, fb, _FB_HEAD + nc, ns, fb[12])
    mg = _FB_HEAD + 2 * nc + ns + nls
    a0 = a1 = a2 = 0.0
    for di in range(2):
        wi_ = fi if di else 1.0 - fi
        for dj in range(2):
            wj = fj if dj else 1.0 - fj
            for dk in range(2):
                w = wi_ * wj * (fk if dk else 1.0 - fk)
                o = mg + (((i + di) * nc + j + dj) * ns + k + dk) * 3
                a0 += w * fb[o]
                a1 += w * fb[o + 1]
                a2 += w * fb[o + 2]
    return a0, a1, a2


@_nb.njit(**_NJF)
def _nb_single_ij(fb, i, fi):
    """``_nb_merge_ij(fb, i, fi, i, fi, 1.0)``: share 1 is the share axis's last node (fraction
    exactly 1 in the last cell), so the terms left out are exact zeros."""
    nc, ns, nls = int(fb[0]), int(fb[1]), int(fb[2])
    mg = _FB_HEAD + 2 * nc + ns + nls
    a0 = a1 = a2 = 0.0
    for di in range(2):
        wi_ = fi if di else 1.0 - fi
        for dj in range(2):
            w = wi_ * (fi if dj else 1.0 - fi) * 1.0
            o = mg + (((i + di) * nc + i + dj) * ns + ns - 1) * 3
            a0 += w * fb[o]
            a1 += w * fb[o + 1]
            a2 += w * fb[o + 2]
    return a0, a1, a2


@_nb.njit(**_NJF)
def _nb_merge_at(fb, c_sharp, c_broad, share):
    """:func:`merge_lookup` of one point: (roughness, gain, residual), trilinear in
    ln cone × ln cone × share (cones clamped to the table's)."""
    i, fi = _nb_cone_at(fb, c_sharp)
    j, fj = _nb_cone_at(fb, c_broad)
    return _nb_merge_ij(fb, i, fi, j, fj, share)


@_nb.njit(**_NJF)
def _nb_lambert_ij(fb, i, fi, share):
    """The Lambertian-merge table at cone coordinates (i, fi) and ``share``, bilinear."""
    nc, ns, nls = int(fb[0]), int(fb[1]), int(fb[2])
    ls = _FB_HEAD + 2 * nc + ns
    k, fk = _nb_axis(min(max(share, 0.0), 1.0), fb, ls, nls, fb[13])
    lb = ls + nls + nc * nc * ns * 3
    a0 = a1 = a2 = 0.0
    for di in range(2):
        wi_ = fi if di else 1.0 - fi
        for dk in range(2):
            w = wi_ * (fk if dk else 1.0 - fk)
            o = lb + ((i + di) * nls + k + dk) * 3
            a0 += w * fb[o]
            a1 += w * fb[o + 1]
            a2 += w * fb[o + 2]
    return a0, a1, a2


@_nb.njit(**_NJF)
def _nb_lambert_residual_end(fb, i, fi, end):
    """The residual of ``_nb_lambert_ij(fb, i, fi, share)`` at share 0 (``end`` 0) or 1 (``end`` 1):
    the shares' first and last nodes (fraction exactly 0 in the first cell, 1 in the last), so
    the terms left out are exact zeros."""
    nc, ns, nls = int(fb[0]), int(fb[1]), int(fb[2])
    lb = _FB_HEAD + 2 * nc + ns + nls + nc * nc * ns * 3
    k = (nls - 1) * end
    a2 = 0.0
    for di in range(2):
        a2 += (fi if di else 1.0 - fi) * 1.0 * fb[lb + ((i + di) * nls + k) * 3 + 2]
    return a2


@_nb.njit(**_NJF)
def _nb_lambert_at(fb, cone, share):
    """:func:`lambert_lookup` of one point: (roughness, gain, residual), bilinear in ln cone × share."""
    i, fi = _nb_cone_at(fb, cone)
    return _nb_lambert_ij(fb, i, fi, share)


@_nb.njit(**_NJF)
def _nb_cone_for_roughness(fb, roughness):
    """:func:`cone_for_roughness` of one point."""
    nc, ns = int(fb[0]), int(fb[1])
    # the lookups interpolate g linearly in ln(cone): invert exactly that
    nls = int(fb[2])
    slopes = _FB_HEAD + 2 * nc + ns + nls + nc * nc * ns * 3 + nc * nls * 3
    c = math.exp(mf._nb_interp_at(roughness, fb, _FB_HEAD + nc + ns, fb, _FB_HEAD, nc, fb, slopes))
    rr = max(roughness, 1e-6)
    if not (rr >= fb[9] and rr <= fb[10]):  # (inside the table's range, ln rr is inside too)
        r = math.log(rr)
        # extrapolate proportionally beyond the table (cone ∝ roughness for narrow lobes)
        if r < fb[5]:
            c = fb[3] * math.exp(r - fb[5])
        if r > fb[6]:
            c = fb[4]
    return min(max(c, fb[7]), fb[8])


@_nb.njit(**_NJF)
def _nb_merge_lookup(fb, cs, cb, sh, out):
    for p in range(cs.shape[0]):
        out[p, 0], out[p, 1], out[p, 2] = _nb_merge_at(fb, cs[p], cb[p], sh[p])


@_nb.njit(**_NJF)
def _nb_lambert_lookup(fb, cone, share, out):
    for p in range(cone.shape[0]):
        out[p, 0], out[p, 1], out[p, 2] = _nb_lambert_at(fb, cone[p], share[p])


@_nb.njit(**_NJF)
def _nb_cones_for_roughness(fb, g, out):
    for p in range(g.shape[0]):
        out[p] = _nb_cone_for_roughness(fb, g[p])


def _flat(*arrays):
    """Broadcast arrays, their shape, and each as a contiguous float64 vector."""
    b = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    return b[0].shape, [np.ascontiguousarray(a).ravel() for a in b]


def merge_lookup(family, c_sharp, c_broad, share):
    """(roughness, gain, residual) of the best single target lobe for two white Smits lobes
    (trilinear in ln cone × ln cone × share on the ``merge_<family>`` table)."""
    shape, (cs, cb, sh) = _flat(c_sharp, c_broad, share)
    out = np.empty((cs.size, 3))
    _nb_merge_lookup(_family_buffer(family), cs, cb, sh, out)
    out = out.reshape(shape + (3,))
    return out[..., 0], out[..., 1], out[..., 2]


@lru_cache(maxsize=1)
def _log_cones():
    return np.ascontiguousarray(np.log(load_tables()["cones"]))


def single_lookup(family, cone):
    """(roughness, gain) of the best single target lobe for one white Smits lobe of ``cone`` degrees."""
    g, k, _ = merge_lookup(family, cone, cone, np.ones_like(np.asarray(cone, dtype=np.float64)))
    return g, k


def lambert_lookup(family, cone, share):
    """(roughness, gain, residual) of the best single target lobe for one white Smits lobe of
    ``cone`` degrees holding energy share ``share`` plus a white Lambertian holding 1 − share."""
    shape, (c, s) = _flat(cone, share)
    out = np.empty((c.size, 3))
    _nb_lambert_lookup(_family_buffer(family), c, s, out)
    out = out.reshape(shape + (3,))
    return out[..., 0], out[..., 1], out[..., 2]


def cone_for_roughness(family, roughness):
    """Inverse of :func:`single_lookup`: the Smits cone (degrees) whose best fit is ``roughness``."""
    shape, (g,) = _flat(roughness)
    out = np.empty(g.size)
    _nb_cones_for_roughness(_family_buffer(family), g, out)
    return out.reshape(shape)


# ----------------------------------------------------------------------------- Smits side


def collapsed(src):
    """The float64 :class:`LobeSet` the fits use for ``src`` (pass it as ``lobes=`` to fit one source
    to several targets with a single collapse)."""
    return _collapse(src)


def _collapse(src):
    if isinstance(src, FitSource):
        return src.lobes
    if isinstance(src, LobeSet):
        return src.astype(np.float64) if src.dtype != np.float64 else src
    if isinstance(src, SmitsParams):
        src = Stack([Layer(src)])
    elif isinstance(src, Layer):
        src = Stack([src])
    if not isinstance(src, Stack):
        raise SmitsError(f"src: expected a usdsmits.Stack, SmitsParams or LobeSet, got {type(src).__name__}")
    return src.collapse(dtype=np.float64)


def _stack_of(src):
    if isinstance(src, FitSource):
        src = src.src
    if isinstance(src, SmitsParams):
        return Stack([Layer(src)])
    if isinstance(src, Layer):
        return Stack([src])
    return src if isinstance(src, Stack) else None


def _lum(c):
    return np.asarray(c, dtype=np.float64) @ np.asarray(K.LUMINANCE_REC709)


class FitSource:
    """A Smits source prepared once for several fits (:func:`prepare`).

    Holds the source, its float64 collapse ``lobes`` and, made on first use and then shared by
    every fit of it, the collapse's front reflected lobes packed for the compiled fits
    (:attr:`desc`) and the stack's presence-weighted scalars (:attr:`sc`)."""

    def __init__(self, src, lobes=None):
        self.src = src
        self.lobes = _collapse(src if lobes is None else lobes)
        self.P = self.lobes.n_points
        self._desc = None
        self._sc = None

    @property
    def desc(self):
        if self._desc is None:
            self._desc = _descriptors(self.lobes)
        return self._desc

    @property
    def sc(self):
        if self._sc is None:
            self._sc = _stack_scalars(self.src, self.P)
        return self._sc


def prepare(src, lobes=None):
    """``src`` (Stack / SmitsParams / LobeSet; ``lobes``: its float64 collapse when the caller has it,
    :func:`collapsed`) prepared once for several fits: pass the returned :class:`FitSource` as the
    source of :func:`smits_to_preview`, :func:`smits_to_openpbr`, :func:`smits_to_standard_surface`
    and :func:`smits_to_single_layer` (a bake fits every target of one block of texels). A
    FitSource comes back as it is (``lobes`` is then not read)."""
    return src if isinstance(src, FitSource) else FitSource(src, lobes)


def _descriptors(ls):
    """Front reflected lobes of the collapsed source ``ls``, per point: the diffuse's colors ``D``
    and the highlights packed for the compiled fits (``Hp``/``Hq`` (n, P, 3) C⊥/C∥, ``Hc`` (n, P)
    cone degrees, ``He`` (n, P) energy, ``Hi``/``Hf`` (n, P) the cones' cells on the tables' ln-cone
    axis, ``order`` the highlights by mean cone, sharpest first)."""
    P = ls.n_points
    z3 = np.zeros((P, 3))
    lobes = ls.lobes

    def bc(x, shape):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), shape))

    d = lobes.get(LY.DIFFUSE)
    D = (bc(d.cperp, (P, 3)), bc(d.cpar, (P, 3))) if d is not None else (z3, z3)
    slots = [s for s in LY.SPECULAR + LY.REFLECTION if s in lobes]
    n = len(slots)
    Hp, Hq = np.empty((n, P, 3)), np.empty((n, P, 3))
    Hc, He = np.empty((n, P)), np.empty((n, P))
    aniso = np.zeros(P, dtype=bool)
    for h, slot in enumerate(slots):
        lobe = lobes[slot]
        pt, pb = bc(lobe.p_t, (P,)), bc(lobe.p_b, (P,))
        aniso |= np.abs(np.log(pt / pb)) > 1e-6
        Hc[h] = K.exponent_to_cone(np.sqrt(pt * pb))
        Hp[h] = lobe.cperp
        Hq[h] = lobe.cpar
        He[h] = lobe_energy(lobe, "S" if slot in LY.SPECULAR else "R")
    order = np.array(sorted(range(n), key=lambda i: float(np.mean(Hc[i]))), dtype=np.int64)
    Hi, Hf = np.empty((n, P), np.int64), np.empty((n, P))
    _nb_cone_cells(_family_buffer("mx"), Hc, Hi, Hf)
    trans = np.zeros((P, 3))
    for slot in (LY.TRANSMITTED_DIFFUSE,) + LY.TRANSMITTED_SPECULAR + LY.REFRACTION:
        lobe = lobes.get(slot)
        if lobe is not None:
            trans += bc(lobe.cperp + (lobe.cpar - lobe.cperp) / 21.0, (P, 3))
    return dict(P=P, D=D, Hp=Hp, Hq=Hq, Hc=Hc, He=He, Hi=Hi, Hf=Hf, order=order, aniso=aniso, trans=trans, lobeset=ls,
                emission=bc(ls.emission, (P, 3)), opacity=bc(ls.opacity, (P,)))


def _layer_rows(x, P, dtype, color=False):
    """A layer input as contiguous rows, one (a constant) or one per point of P (see :func:`_at`)."""
    a = np.ascontiguousarray(np.asarray(x, dtype=dtype).reshape((-1, 3) if color else -1))
    if a.shape[0] not in (1, P):
        raise SmitsError(f"src: a layer input over {a.shape[0]} points does not match the lobes' {P}")
    return a


@_nb.njit(**_NJF)
def _at(x, p):
    """Row ``p`` of a layer input held as one row (a constant) or one per point."""
    return p if x.shape[0] > 1 else 0


@_nb.njit(**_NJF)
def _tinted(x, p):
    """A chromatic tint the targets cannot hold: a channel more than 0.05 off the mean."""
    i = _at(x, p)
    c0, c1, c2 = x[i, 0], x[i, 1], x[i, 2]
    mean = (c0 + c1 + c2) / 3
    return max(max(abs(c0 - mean), abs(c1 - mean)), abs(c2 - mean)) > 0.05


@_nb.njit(**_NJF)
def _nb_over_scalars(first, a, metallic, transmission, tcol, thin, st, rt, m, t, tc, thin_out, tint):
    """One layer's share of :func:`_stack_scalars` (in place, per point): the presence-weighted
    metallic ``m``, transmission ``t`` and transmission color ``tc``, whether it is a thin
    transmitter and whether its tints are chromatic."""
    for p in range(m.shape[0]):
        ap, mp = a[_at(a, p)], metallic[_at(metallic, p)]
        m[p] = mp if first else ap * mp + (1 - ap) * m[p]
        tt = transmission[_at(transmission, p)] * (1 - mp)
        t[p] = ap * tt + (1 - ap) * t[p]
        i = _at(tcol, p)
        for c in range(3):
            tc[p, c] = ap * tcol[i, c] + (1 - ap) * tc[p, c]
        thin_out[p] = thin_out[p] or (thin[_at(thin, p)] and tt > 0)
        tint[p] = tint[p] or _tinted(st, p) or _tinted(rt, p)


@_nb.njit(**_NJF)
def _nb_coat_scalars(a, tcol, cc):
    """A coat layer's share of :func:`_stack_scalars`: its transmission color over the coat color."""
    for p in range(cc.shape[0]):
        ap, i = a[_at(a, p)], _at(tcol, p)
        for c in range(3):
            cc[p, c] = cc[p, c] * (1 - ap + ap * tcol[i, c])


def _stack_scalars(src, P):
    """Presence-weighted scalars of a stack's layers for the parts the lobes cannot tell
    (metallic share, transmission, thin, transmission color), per point."""
    st = _stack_of(src)
    out = dict(metallic=None, transmission=np.zeros(P), transmission_color=np.ones((P, 3)), thin=np.zeros(P, bool),
               diffuse_normal=False, normal=False, coat_color=np.ones((P, 3)), specular_tint=False,
               coated=np.zeros(P, bool))
    if st is None:
        return out
    m, tint = np.empty(P), np.zeros(P, bool)
    f64 = np.float64
    for k, layer in enumerate(st.layers):
        prm = layer.params
        a = _layer_rows(layer.presence if k else 1.0, P, f64)
        if layer.mode == "coat" and k:
            _nb_coat_scalars(a, _layer_rows(prm.transmission_color, P, f64, True), out["coat_color"])
            out["coated"] = out["coated"] | np.broadcast_to(a > 0, (P,))
            continue
        _nb_over_scalars(k == 0, a, _layer_rows(prm.metallic, P, f64), _layer_rows(prm.transmission, P, f64),
                         _layer_rows(prm.transmission_color, P, f64, True), _layer_rows(prm.thin, P, np.bool_),
                         _layer_rows(prm.specular_tint, P, f64, True), _layer_rows(prm.reflection_tint, P, f64, True),
                         m, out["transmission"], out["transmission_color"], out["thin"], tint)
        if layer.diffuse_normal is not None:
            out["diffuse_normal"] = True
        if layer.normal is not None and k:
            out["normal"] = True
    out.update(metallic=m, specular_tint=tint)
    return out


def _common_dropped(desc, sc, dropped, has_transmission=False, has_thin=False):
    dropped.flag("anisotropy", desc["aniso"])
    if not has_transmission:
        dropped.flag("transmission", _lum(desc["trans"]) > 1e-3)
    if not has_thin:
        dropped.flag("thin", sc["thin"])
    dropped.flag("diffuse_normal", sc["diffuse_normal"])
    dropped.flag("normal", sc["normal"])
    dropped.flag("specular_tint", sc["specular_tint"])


class _Dropped:
    """Features a fit could not carry, per point: ``flag(name, mask)`` (a scalar flags every point)."""

    def __init__(self):
        self.masks = {}

    def flag(self, name, mask):
        m = np.asarray(mask, dtype=bool)
        m = m.any(axis=-1) if m.ndim == 2 else m.ravel()   # per-channel conditions: any channel
        prev = self.masks.get(name)
        self.masks[name] = m if prev is None else np.logical_or(prev, m)

    def add(self, name):
        self.flag(name, True)

    def names(self):
        return sorted(name for name, m in self.masks.items() if np.any(m))


# Fresnel moments of t = (1 − cosθ)^5 under the cosine-weighted hemisphere
_ET, _ET2 = 1.0 / 21.0, 1.0 / 66.0


def _metal_hint(sc, P):
    """The stack's metal decision per point for the compiled fits: 1 metal (presence-weighted
    metallic ≥ ½), 0 not, −1 unknown (a bare LobeSet)."""
    if sc["metallic"] is None:
        return np.full(P, -1, dtype=np.int8)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(sc["metallic"]) >= 0.5, (P,)), dtype=np.int8)


def _hl_scratch(desc):
    """Per-highlight scratch of the compiled fits, the single-lobe lookups (allocated here: the
    kernels hold their arrays as views without reference counts)."""
    return np.empty((max(desc["Hc"].shape[0], 1), 3))


#: Per-point dropped-feature columns of the compiled fits
_PREVIEW_FLAGS = ("fresnel_grazing", "diffuse_under_metal", "highlight_lobes", "clearcoat_fresnel", "fresnel_chroma")
_MX_FLAGS = ("diffuse_under_metal", "highlight_lobes")


def smits_to_preview(src, exact=True, masks=False, lobes=None):
    """Fitted UsdPreviewSurface parameters (N points) and the dropped features.

    ``exact``: fit Storm's shader (default) or the textbook model (family ``ggx``). ``lobes``: the
    float64 collapse of ``src`` (:func:`collapsed`) when the caller fits one source to several
    targets and collapses it once; ``src`` may be a :class:`FitSource` (:func:`prepare`).
    """
    family = "storm" if exact else "ggx"
    fs = prepare(src, lobes)
    desc, sc, P = fs.desc, fs.sc, fs.P
    a1, a2 = (float(x) for x in load_tables()[f"preview_diffuse_{family}"])
    dc, f0c = np.empty((P, 3)), np.empty((P, 3))
    sv = np.empty((P, 5))
    flags = np.empty((P, len(_PREVIEW_FLAGS)), dtype=np.bool_)
    Dp, Dq = desc["D"]
    _nb_preview_fit(_family_buffer(family), bool(exact), _lum_weights(), a1, a2, desc["Hp"], desc["Hq"], desc["Hc"],
                    desc["He"], desc["Hi"], desc["Hf"], desc["order"], Dp, Dq, _hl_scratch(desc), dc, f0c, sv, flags)
    metal_wf = sv[:, 0] > 0.5
    out = PreviewSurfaceParams(
        diffuse_color=dc, use_specular_workflow=(~metal_wf).astype(int), specular_color=f0c,
        metallic=sv[:, 0].copy(), roughness=sv[:, 1].copy(), clearcoat=sv[:, 2].copy(),
        clearcoat_roughness=sv[:, 3].copy(), ior=sv[:, 4].copy(), emissive_color=desc["emission"],
        opacity=np.clip(desc["opacity"], 0, 1),
        opacity_mode="presence" if np.any(desc["opacity"] < 1) else "transparent")
    dropped = _Dropped()
    _common_dropped(desc, sc, dropped)
    for j, name in enumerate(_PREVIEW_FLAGS):
        dropped.flag(name, flags[:, j])
    dropped.flag("coat_tint", np.abs(sc["coat_color"] - 1).max(-1) > 0.02)
    return out, (dropped.masks if masks else dropped.names())


_GLMU, _GLW = np.polynomial.legendre.leggauss(16)
_GLMU, _GLW = 0.5 * (_GLMU + 1), 0.5 * _GLW
# diffuse basis moments: Smits diffuse ⊥ part ∝ g(μo)g(μi)μi/π, ∥ part ∝ μi/π, target ∝ t(μo)μi/π;
# with the azimuth integral done, <u, v> = ∫∫ u v dμi dμo over 2π μi-weighted ... (plain L2)
_G = 1 - (1 - _GLMU) ** 5
_I_GG = np.sum(_GLW * _G * _GLMU ** 2)   # ∫ g(μ) μ² dμ
_I_G1 = np.sum(_GLW * _GLMU ** 2)


@lru_cache(maxsize=1)
def _mu_tables():
    """What the compiled coat / diffuse terms read: the dielectric albedo table, the GL view cosines
    with their weights and moments (rows μ, w, g(μ) = 1 − (1 − μ)⁵, μ·g, μ·(1 − g)), the albedo
    average over roughness (axis, values) and the diffuse basis moments (∫gμ², ∫μ²)."""
    q = np.ascontiguousarray(np.stack([_GLMU, _GLW, _G, _GLMU * _G, _GLMU * (1 - _G)]))
    return mf._tables(), q, mf._R, mf._avg_table(), (float(_I_GG), float(_I_G1))


def _smits_albedo_nodes(desc):
    """(P, GL nodes, 3) directional albedo of the source's front reflected lobes on the fits' view
    cosines (:data:`_GLMU`): the diffuse (C⊥·g(μo)·g(μi) + C∥)·μi/π has albedo C⊥·g(μo)·20/21 + C∥
    (g(μ) = 1 − (1 − μ)⁵), a normalized highlight C⊥·A(μ; p) + (C∥ − C⊥)·B(μ; p) with the model's
    own tables (``usdsmits.model.tables``: A the albedo its normalization reaches, B the Schlick
    blend), bilinear in (√μ, ln p). One compiled pass per point."""
    Dp, Dq, Hc, Hp, Hq = _albedo_lobes(desc)
    out = np.empty((Dp.shape[0], _GLMU.size, 3))
    _nb_albedo_nodes(Dp, Dq, Hc, Hp, Hq, *_albedo_tables(), out)
    return out


def _albedo_lobes(desc):
    """The lobes :func:`_smits_albedo_nodes` reads: (Dp, Dq, Hc, Hp, Hq), contiguous float64."""
    Dp, Dq = (np.ascontiguousarray(x, dtype=np.float64) for x in desc["D"])
    P = Dp.shape[0]
    H = desc["Hc"].shape[0]
    Hc = np.ascontiguousarray(np.broadcast_to(desc["Hc"], (H, P)), dtype=np.float64)
    Hp = np.ascontiguousarray(np.broadcast_to(desc["Hp"], (H, P, 3)), dtype=np.float64)
    Hq = np.ascontiguousarray(np.broadcast_to(desc["Hq"], (H, P, 3)), dtype=np.float64)
    return Dp, Dq, Hc, Hp, Hq


@lru_cache(maxsize=1)
def _albedo_tables():
    """The tables and GL-node constants of :func:`_smits_albedo_nodes`: (g·20/21, the nodes' √μ
    cells, ln p axis start and step, A, B, ln(1/peak fraction))."""
    from usdsmits.model.tables import highlight_tables

    ht = highlight_tables()
    fx = np.clip((np.sqrt(_GLMU) - ht.x[0]) / (ht.x[1] - ht.x[0]), 0.0, ht.n_x - 1 - 1e-9)
    return (_G * (20.0 / 21.0), fx, float(ht.log_p_min), float(ht.log_p_step), ht.albedo, ht.fresnel,
            math.log(1.0 / K.CONE_PEAK_FRACTION))


@_nb.njit(**_NJF)
def _albedo_point(Dp, Dq, Hc, Hp, Hq, g2021, fx, log_p_min, log_p_step, TA, TB, ln_peak, i, out):
    """Point ``i``'s rows of :func:`_smits_albedo_nodes` into ``out`` (GL nodes × RGB)."""
    n_p = TA.shape[0]
    nmu = fx.shape[0]
    for n in range(nmu):
        for c in range(3):
            out[n, c] = Dp[i, c] * g2021[n] + Dq[i, c]
    for h in range(Hc.shape[0]):
        half = math.radians(Hc[h, i]) * 0.5
        sh = math.sin(half)
        p = ln_peak / (sh * sh) if sh != 0.0 else 1e300
        lp = math.log(max(p, 1e-300))
        fp = min(max((lp - log_p_min) / log_p_step, 0.0), n_p - 1 - 1e-9)
        j = int(fp)
        b = fp - math.floor(fp)
        for n in range(nmu):
            k = int(fx[n])
            a = fx[n] - k
            A = ((1 - a) * (1 - b) * TA[j, k] + a * (1 - b) * TA[j, k + 1] + (1 - a) * b * TA[j + 1, k]
                 + a * b * TA[j + 1, k + 1])
            B = ((1 - a) * (1 - b) * TB[j, k] + a * (1 - b) * TB[j, k + 1] + (1 - a) * b * TB[j + 1, k]
                 + a * b * TB[j + 1, k + 1])
            for c in range(3):
                cp = Hp[h, i, c]
                out[n, c] += cp * A + (Hq[h, i, c] - cp) * B


@_nb.njit(**_NJF)
def _nb_albedo_nodes(Dp, Dq, Hc, Hp, Hq, g2021, fx, log_p_min, log_p_step, TA, TB, ln_peak, out):
    for i in range(Dp.shape[0]):
        _albedo_point(Dp, Dq, Hc, Hp, Hq, g2021, fx, log_p_min, log_p_step, TA, TB, ln_peak, i, out[i])


@lru_cache(maxsize=1)
def _lum_weights():
    return tuple(float(x) for x in K.LUMINANCE_REC709)


def _coat_pair_moments(coat_t, cw, gc, coat_ior):
    """(T(1), A, B) per point for a coat that passes T(μ) = 1 − cw·E_c(μ) of the light below:
    T at normal incidence and the moments A = ∫2μ(1 − (1−μ)⁵)T dμ, B = ∫2μ(1−μ)⁵T dμ that give the
    cosine-weighted mean of a Schlick pair seen through the coat, F0·A + F90·B."""
    coat_t = np.ascontiguousarray(coat_t, dtype=np.float64)
    P = coat_t.shape[0]
    out = np.empty((P, 3))
    _nb_coat_moments_points(*_mu_tables(), coat_t, *(np.ascontiguousarray(np.broadcast_to(np.asarray(x, np.float64), (P,)))
                                                   for x in (cw, gc, coat_ior)), out)
    return out[:, 0], out[:, 1], out[:, 2]


def _through_coat(f0, f90, mom):
    """The Schlick pair (F0', F90') of a base pair (F0, F90) seen through a coat: F0' = F0·T(1) and
    the same cosine-weighted mean, F0'(1 − 1/21) + F90'/21 = F0·A + F90·B (see
    :func:`_coat_pair_moments`). A coat reflects most at grazing, so it takes more of the base's
    grazing reflection than of its normal one; a constant factor (its mean transmission) would
    leave a coated base too bright at grazing. (The forward fit applies the inverse, in
    :func:`_nb_mx_fit`.)"""
    t1, A, B = mom
    mean = f0 * A[:, None] + f90 * B[:, None]
    f0p = f0 * t1[:, None]
    f90p = 21.0 * mean - 20.0 * f0p
    # a base the coat darkens at grazing below what F90 = 0 gives: keep the mean, F90' = 0
    neg = f90p < 0
    return np.where(neg, mean * (21.0 / 20.0), f0p), np.where(neg, 0.0, f90p)


def _diffuse_coeffs(tmu):
    """Linear map (a⊥, a∥) of the Smits diffuse (C⊥, C∥) to a target diffuse whose shape is
    t(μo)·μi/π (t per point on the GL μo nodes), by L2 projection: (P,), (P,)."""
    tmu = np.ascontiguousarray(tmu, dtype=np.float64)
    out = np.empty((tmu.shape[0], 2))
    _nb_diffuse_coeffs_points(*_mu_tables(), tmu, out)
    return out[:, 0], out[:, 1]


def _ms_scale(f0, f90, g, forward):
    """Per-channel factor on a metal's Schlick colors for the targets' Kulla–Conty term: with
    E the white single-scattering albedo average at roughness g and F the Schlick average,
    the total is F'·E + F'²E(1−E)/(1 − F'(1−E)); matching F·E gives F' = F/(1 + F(1−E))
    (``forward``), and F = F'/(1 − F'(1−E)) back."""
    f0 = np.ascontiguousarray(f0, dtype=np.float64)
    P = f0.shape[0]
    out = np.empty((P, 3))
    _nb_ms_scale_points(*_mu_tables(), f0, np.ascontiguousarray(np.broadcast_to(f90, (P, 3)), dtype=np.float64),
                        np.ascontiguousarray(np.broadcast_to(np.asarray(g, np.float64), (P,))), bool(forward), out)
    return out


def _mx_fit(src, model_name, lobes=None):
    """Shared OpenPBR / Standard Surface fit: the prepared source, a dict of target fields and the
    dropped set."""
    fs = prepare(src, lobes)
    desc, sc, P = fs.desc, fs.sc, fs.P
    Dp, Dq = desc["D"]
    c3 = lambda: np.empty((P, 3))  # noqa: E731
    base_color, spec_color, f0, f90 = c3(), c3(), c3(), c3()
    sv = np.empty((P, 10))
    flags = np.empty((P, len(_MX_FLAGS)), dtype=np.bool_)
    metallic = sc["metallic"]
    m_in = np.zeros(P) if metallic is None else np.ascontiguousarray(np.broadcast_to(metallic, (P,)), dtype=np.float64)
    model = {"openpbr": 0, "ss": 1}.get(model_name, 2)
    # OpenPBR's colors are refitted to the source's directional albedo ("OpenPBR albedo refit", module
    # docstring), made in the kernel for the points the refit reaches (_albedo_point)
    _nb_mx_fit(_family_buffer("mx"), *_mu_tables(), _lum_weights(), model,
               desc["Hp"], desc["Hq"], desc["Hc"], desc["He"], desc["Hi"], desc["Hf"], desc["order"], Dp, Dq,
               _metal_hint(sc, P), m_in,
               np.ascontiguousarray(np.broadcast_to(sc["transmission"], (P,)), dtype=np.float64),
               _hl_scratch(desc), np.empty((6, _GLMU.size)), base_color, spec_color, f0, f90, sv, flags,
               *_albedo_tables(), mf._schlick_tables(),
               np.ascontiguousarray(np.broadcast_to(sc["coated"], (P,)), dtype=np.bool_),
               np.empty((8, 8)), np.empty((3, _GLMU.size)), np.array([REFIT_RIDGE, REFIT_RIDGE_METAL]),
               np.empty(3 * _GLMU.size + 16), np.empty((REFIT_ROWS, REFIT_CHUNK)),
               np.empty(REFIT_CHUNK, np.int64), np.empty((COAT_ROWS, REFIT_CHUNK)), np.empty(REFIT_CHUNK, np.int64))
    out = dict(m=sv[:, 0], base_color=base_color, rough=sv[:, 1], eta=sv[:, 2], spec_color=spec_color, cw=sv[:, 3],
               coat_ior=sv[:, 4], gc=sv[:, 5], f90=f90, f0=f0, use_coat=sv[:, 6] > 0.5, spec_roughness=sv[:, 7],
               spec_ior=sv[:, 8], spec_weight=sv[:, 9])
    dropped = _Dropped()
    for j, name in enumerate(_MX_FLAGS):
        dropped.flag(name, flags[:, j])
    _common_dropped(desc, sc, dropped, has_transmission=True, has_thin=True)
    if model_name == "none":
        dropped.flag("coat_tint", np.abs(sc["coat_color"] - 1).max(-1) > 0.02)
    return desc, sc, out, dropped


def smits_to_openpbr(src, masks=False, lobes=None):
    """Fitted OpenPBR Surface parameters (N points) and the dropped features (``lobes``, a
    :class:`FitSource` ``src``: as :func:`smits_to_preview`)."""
    desc, sc, q, dropped = _mx_fit(src, "openpbr", lobes)
    out = OpenPBRParams(
        base_weight=1.0, base_color=np.clip(q["base_color"], 0, 1), base_metalness=q["m"],
        specular_weight=q["spec_weight"],
        specular_color=q["spec_color"], specular_roughness=np.clip(q["spec_roughness"], 0, 1),
        specular_ior=q["spec_ior"], transmission_weight=np.clip(sc["transmission"], 0, 1),
        transmission_color=np.clip(sc["transmission_color"], 0, 1), coat_weight=q["cw"],
        coat_color=np.clip(sc["coat_color"], 0, 1), coat_roughness=q["gc"], coat_ior=q["coat_ior"],
        coat_darkening=0.0, emission_luminance=np.where(desc["emission"].max(1) > 0, 1.0, 0.0),
        emission_color=desc["emission"], geometry_opacity=np.clip(desc["opacity"], 0, 1),
        geometry_thin_walled=sc["thin"])
    return out, (dropped.masks if masks else dropped.names())


def smits_to_standard_surface(src, masks=False, lobes=None):
    """Fitted Standard Surface parameters (N points) and the dropped features."""
    desc, sc, q, dropped = _mx_fit(src, "ss", lobes)
    metal = q["m"] >= 0.5
    f90 = q["f90"]
    out = StandardSurfaceParams(
        base=1.0, base_color=np.clip(q["base_color"], 0, 1), metalness=q["m"],
        specular=np.where(metal, 1.0, np.clip(_lum(f90), 0, 1)),
        specular_color=np.where(metal[:, None], np.clip(f90, 0, 1),
                                np.clip(f90 / np.maximum(_lum(f90)[:, None], 1e-9), 0, 1)),
        specular_roughness=q["rough"], specular_IOR=q["eta"],
        transmission=np.clip(sc["transmission"], 0, 1), transmission_color=np.clip(sc["transmission_color"], 0, 1),
        coat=q["cw"], coat_color=np.clip(sc["coat_color"], 0, 1), coat_roughness=q["gc"], coat_IOR=q["coat_ior"],
        emission=np.where(desc["emission"].max(1) > 0, 1.0, 0.0), emission_color=desc["emission"],
        opacity=np.repeat(np.clip(desc["opacity"], 0, 1)[:, None], 3, 1), thin_walled=sc["thin"])
    return out, (dropped.masks if masks else dropped.names())


# ----------------------------------------------------------------------------- compiled forward fits
#
# The forward fits run per point in the kernels below, one pass over the points per fit, with the
# numbers of the numpy implementation they replaced (tests/test_fit.py::
# test_compiled_fits_reproduce_the_numpy_reference); the numpy functions that remain
# (merge_lookup, lambert_lookup, cone_for_roughness, _ms_scale, _coat_pair_moments,
# _diffuse_coeffs, for the inverse fits) call the same per-point functions. Colors are 3-tuples,
# ``L`` the luminance weights, ``fb`` a family's table buffer (_family_buffer); ``ET, q, R, A, ii``
# the albedo tables and view-cosine quadrature (_mu_tables). The kernels hold their arrays as
# views without reference counts (_unmanaged) and are compiled with numpy's division semantics
# (_NJF): otherwise every call of a small per-point function costs atomic reference counting and
# exception paths, several times the arithmetic.


_TB82 = (6.0 / 7.0) ** 5          # Schlick's (1 − μ̄)⁵ at OpenPBR's F82 angle μ̄ = 1/7
_K2021 = (20.0 / 21.0) ** 2       # weight of the Smits diffuse's C⊥ in its mean color (one-layer fit)


@_nb.njit(**_NJF)
def _row3(a, p):
    return (a[p, 0], a[p, 1], a[p, 2])


@_nb.njit(**_NJF)
def _hl3(a, h, p):
    return (a[h, p, 0], a[h, p, 1], a[h, p, 2])


@_nb.njit(**_NJF)
def _put3(a, p, v):
    a[p, 0], a[p, 1], a[p, 2] = v[0], v[1], v[2]


@_nb.njit(**_NJF)
def _add3(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@_nb.njit(**_NJF)
def _sub3(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@_nb.njit(**_NJF)
def _mul3(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@_nb.njit(**_NJF)
def _prod3(a, b):
    return (a[0] * b[0], a[1] * b[1], a[2] * b[2])


@_nb.njit(**_NJF)
def _div3(a, s):
    return (a[0] / s, a[1] / s, a[2] / s)


@_nb.njit(**_NJF)
def _clip3(a, lo, hi):
    return (min(max(a[0], lo), hi), min(max(a[1], lo), hi), min(max(a[2], lo), hi))


@_nb.njit(**_NJF)
def _max3(a):
    return max(max(a[0], a[1]), a[2])


@_nb.njit(**_NJF)
def _lum3(L, c):
    return c[0] * L[0] + c[1] * L[1] + c[2] * L[2]


@_nb.njit(**_NJF)
def _achromatic3(c, tol):
    mx = max(max(c[0], c[1]), c[2])
    mn = min(min(c[0], c[1]), c[2])
    return (mx - mn) <= tol * max(mx, 1e-9)


@_nb.njit(**_NJF)
def _mean_color3(a, b):
    """Cosine-weighted mean of a Schlick pair, a(1 − 1/21) + b/21, per channel."""
    return (a[0] * (1 - _ET) + b[0] * _ET, a[1] * (1 - _ET) + b[1] * _ET, a[2] * (1 - _ET) + b[2] * _ET)


@_nb.njit(**_NJF)
def _schlick_fit_error(a, b, a2, b2):
    """Cosine-weighted squared error of the Schlick pair (a2, b2) fitted to (a, b), one channel."""
    da, db = a - a2, b - b2
    return da * da * (1 - 2 * _ET + _ET2) + 2 * da * db * (_ET - _ET2) + db * db * _ET2


@_nb.njit(**_NJF)
def _nb_cone_cells(fb, Hc, Hi, Hf):
    """The highlights' cone coordinates on the tables' ln-cone axis (the same for every family):
    ``Hi``, ``Hf`` (n, P), made once per source (:func:`_descriptors`)."""
    for h in range(Hc.shape[0]):
        for p in range(Hc.shape[1]):
            Hi[h, p], Hf[h, p] = _nb_cone_at(fb, Hc[h, p])


@_nb.njit(**_NJF)
def _singles(fb, Hi, Hf, p, single):
    """The single-lobe lookups (``single`` (n, 3): roughness, gain, residual) of the highlights of
    point ``p``, each made once per point."""
    for h in range(Hi.shape[0]):
        single[h, 0], single[h, 1], single[h, 2] = _nb_single_ij(fb, Hi[h, p], Hf[h, p])


@_nb.njit(**_NJF)
def _merge_group(fb, Hp, Hq, Hc, He, Hi, Hf, order, first, p, single):
    """Merge the highlights ``order[first:]`` (sharpest first) of point ``p`` into one target lobe:
    (roughness, gain-applied C⊥, C∥, merge residual, energy). ``single``: the highlights'
    single-lobe lookups (:func:`_singles`)."""
    n = order.shape[0]
    if n <= first:
        return 0.5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0
    h = order[first]
    cp, cq, cone, en = _hl3(Hp, h, p), _hl3(Hq, h, p), Hc[h, p], He[h, p]
    i, fi = Hi[h, p], Hf[h, p]            # the current lobe: cone cell and single-lobe lookup
    g, k, r_cur = single[h, 0], single[h, 1], single[h, 2]
    res = 0.0
    for t in range(first + 1, n):
        h = order[t]
        eb, cn = He[h, p], Hc[h, p]
        tot = en + eb
        if cone <= cn:
            si, sf, bi, bf, es, r_s, r_b = i, fi, Hi[h, p], Hf[h, p], en, r_cur, single[h, 2]
        else:
            si, sf, bi, bf, es, r_s, r_b = Hi[h, p], Hf[h, p], i, fi, eb, single[h, 2], r_cur
        share = es / tot if tot > 0 else 0.5
        g, k, r = _nb_merge_ij(fb, si, sf, bi, bf, share)
        # what merging costs over fitting each lobe alone (a single Smits lobe already leaves the
        # Gaussian-vs-GGX shape residual, which no slot assignment changes)
        d = r - (share * r_s + (1 - share) * r_b)
        if d > res:
            res = d
        cp = _add3(cp, _hl3(Hp, h, p))
        cq = _add3(cq, _hl3(Hq, h, p))
        # equivalent single Smits lobe: cone of the same fitted roughness, energy rescaled
        c_eq = _nb_cone_for_roughness(fb, g)
        i, fi = _nb_cone_at(fb, c_eq)
        _, k_eq, r_cur = _nb_single_ij(fb, i, fi)
        scale = k / max(k_eq, 1e-9)
        cp, cq, cone, en = _mul3(cp, scale), _mul3(cq, scale), c_eq, tot * scale
        k = k_eq
    return g, _mul3(cp, k), _mul3(cq, k), res, en


@_nb.njit(**_NJF)
def _highlights(fb, storm, L, Hp, Hq, Hc, He, Hi, Hf, order, metal, p, single):
    """Point ``p``: base lobe (g, F0, F90), coat lobe (g, F0, F90), coat used, merge residual.

    The sharpest highlight goes to the coat when it is achromatic and merging it with the others
    would cost more than COAT_SPLIT (or, for Storm, its fitted F90 is far below 1), or when its
    Fresnel curve cannot be the rest's (see the module notes); ``metal``: 1 / 0 the stack's metal
    decision, −1 unknown. ``single``: scratch for :func:`_singles`."""
    z = (0.0, 0.0, 0.0)
    _singles(fb, Hi, Hf, p, single)
    gA, pA, qA, rA, _ = _merge_group(fb, Hp, Hq, Hc, He, Hi, Hf, order, 0, p, single)
    n = order.shape[0]
    if n < 2:
        return gA, pA, qA, 0.01, z, z, False, rA
    s = order[0]
    sp, sq, se = _hl3(Hp, s, p), _hl3(Hq, s, p), He[s, p]
    tot = 0.0
    for h in range(n):
        tot += He[h, p]
    split = rA > COAT_SPLIT
    if storm:
        # Storm's NDF ε inflates a sharp lobe, and the base specular cannot scale its F90 (fixed at 1
        # in the specular workflow) while the clearcoat weight scales the whole lobe: a sharp white
        # highlight whose fitted F90 (gain·C∥) is far below 1 goes to the clearcoat
        split = split or (_lum3(L, _mul3(sq, single[s, 1])) < 0.5 * max(_lum3(L, sq), 1e-9))
    # two highlights with different Fresnel curves cannot share one target lobe whatever their
    # cones: a sharp dielectric-like lobe goes to the coat over a colored metal highlight, or over a
    # base reflecting under a quarter of its C⊥/C∥ at normal incidence
    rp, rq = z, z
    for t in range(1, n):
        rp = _add3(rp, _hl3(Hp, order[t], p))
        rq = _add3(rq, _hl3(Hq, order[t], p))
    r_s = _lum3(L, sp) / max(_lum3(L, sq), 1e-12)
    r_b = _lum3(L, rp) / max(_lum3(L, rq), 1e-12)
    over_metal = (not _achromatic3(rp, 0.08)) and r_b >= 0.25
    if metal >= 0:
        over_metal = over_metal and metal == 1
    split = split or (r_s <= 0.25 and (over_metal or r_b < 0.25 * r_s))
    # (a slot without energy at this point is no second highlight)
    use = (_achromatic3(sp, 0.08) and _achromatic3(sq, 0.08) and split and se > 0.02 * tot
           and tot - se > 1e-3 * tot)
    if not use:
        return gA, pA, qA, 0.01, z, z, False, rA
    gB, pB, qB, rB, _ = _merge_group(fb, Hp, Hq, Hc, He, Hi, Hf, order, 1, p, single)
    gc, kc = single[s, 0], single[s, 1]
    return gB, pB, qB, gc, _mul3(sp, kc), _mul3(sq, kc), True, rB


@_nb.njit(**_NJF)
def _lambert_merge(fb, L, g, f0, f90, lam):
    """Merge a fitted highlight (roughness ``g``, gain-applied ``f0``/``f90``) with a Lambertian of
    color ``lam`` into one target lobe: (roughness, F0, F90, merged). Used where the target is a
    metal (no diffuse to hold the Smits metal's Lambertian part)."""
    el = _lum3(L, lam)
    if not el > 1e-9:                       # (nothing to merge: the lookups below cannot change that)
        return g, f0, f90, False
    i, fi = _nb_cone_at(fb, _nb_cone_for_roughness(fb, g))
    k = max(_nb_single_ij(fb, i, fi)[1], 1e-9)
    hp, hq = _div3(f0, k), _div3(f90, k)
    eh = _lum3(L, _mean_color3(hp, hq))
    tot = eh + el
    share = eh / tot if tot > 0 else 1.0
    g2, k2, r2 = _nb_lambert_ij(fb, i, fi, share)
    # only where one lobe holds both well (a broad highlight): what merging costs over fitting the
    # highlight and the Lambertian alone stays under COAT_SPLIT; else the Lambertian stays a diffuse
    # (a sharp highlight under dust keeps its roughness)
    r_h = _nb_lambert_residual_end(fb, i, fi, 1)
    r_l = _nb_lambert_residual_end(fb, i, fi, 0)
    if r2 - (share * r_h + (1 - share) * r_l) <= COAT_SPLIT:
        return g2, _mul3(_add3(hp, lam), k2), _mul3(_add3(hq, lam), k2), True
    return g, f0, f90, False


@_nb.njit(**_NJF)
def _lambert_apart_better(fb, L, g, f0, f90, lam):
    """Whether a fitted highlight (roughness ``g``, gain-applied ``f0``/``f90``) and a Lambertian
    of color ``lam`` (at least APART_MIN_SHARE of the pair's energy) fit better as two target lobes (the highlight alone, the Lambertian held
    exactly by a diffuse) than merged into one (:func:`_lambert_merge`): by the tables' residuals,
    share·r(highlight alone) against r(merged), both relative to the pair's energy."""
    el = _lum3(L, lam)
    if not el > 1e-9:
        return False
    i, fi = _nb_cone_at(fb, _nb_cone_for_roughness(fb, g))
    k = max(_nb_single_ij(fb, i, fi)[1], 1e-9)
    eh = _lum3(L, _mean_color3(_div3(f0, k), _div3(f90, k)))
    share = eh / (eh + el)
    if share > 1.0 - APART_MIN_SHARE:
        return False
    r2 = _nb_lambert_ij(fb, i, fi, share)[2]
    return share * _nb_lambert_residual_end(fb, i, fi, 1) < r2


@_nb.njit(**_NJF)
def _nb_preview_fit(fb, storm, L, a1, a2, Hp, Hq, Hc, He, Hi, Hf, order, Dp, Dq, single, out_dc, out_f0, out_s,
                    flags):
    """UsdPreviewSurface per point. ``single``: scratch (:func:`_hl_scratch`);
    out_s columns: metallic (workflow), roughness, clearcoat, clearcoat roughness, ior; flags:
    _PREVIEW_FLAGS. (Every array is used as a view without reference count: see _unmanaged.)"""
    fb, single = _unmanaged(fb), _unmanaged(single)
    Hp, Hq, Hc, He, order = _unmanaged(Hp), _unmanaged(Hq), _unmanaged(Hc), _unmanaged(He), _unmanaged(order)
    Hi, Hf = _unmanaged(Hi), _unmanaged(Hf)
    Dp, Dq, out_dc, out_f0 = _unmanaged(Dp), _unmanaged(Dq), _unmanaged(out_dc), _unmanaged(out_f0)
    z = (0.0, 0.0, 0.0)
    for p in range(Dp.shape[0]):
        g, f0, f90, gc, cf0, cf90, use_coat, res = _highlights(fb, storm, L, Hp, Hq, Hc, He, Hi, Hf, order, -1, p,
                                                               single)
        dp, dq = _row3(Dp, p), _row3(Dq, p)
        f0c = _clip3(f0, 0.0, 1.0)
        lin = _add3(_mul3(dp, a1), _mul3(dq, a2))
        dc_spec = (max(lin[0] / max(1.0 - f0c[0], 0.01), 0.0), max(lin[1] / max(1.0 - f0c[1], 0.01), 0.0),
                   max(lin[2] / max(1.0 - f0c[2], 0.01), 0.0))
        # metallic workflow (F0 = F90 = diffuseColor, no diffuse) where it fits better; for a
        # metal-like highlight the Smits Lambertian part (a rough metal's r share) merges into the
        # specular lobe
        metal_like = _lum3(L, f0) > 0.25 * _lum3(L, f90)
        gL, f0L, f90L, merged = _lambert_merge(fb, L, g, f0, f90, dq if metal_like else z)
        dq_left = z if merged else dq
        err_spec = (_schlick_fit_error(f0[0], f90[0], f0c[0], 1.0) * L[0]
                    + _schlick_fit_error(f0[1], f90[1], f0c[1], 1.0) * L[1]
                    + _schlick_fit_error(f0[2], f90[2], f0c[2], 1.0) * L[2])
        metal_dc = _clip3(_mean_color3(f0L, f90L), 0.0, 1.0)
        left = _lum3(L, _add3(_mul3(dp, a1), _mul3(dq_left, a2)))
        err_metal = (_schlick_fit_error(f0L[0], f90L[0], metal_dc[0], metal_dc[0]) * L[0]
                     + _schlick_fit_error(f0L[1], f90L[1], metal_dc[1], metal_dc[1]) * L[1]
                     + _schlick_fit_error(f0L[2], f90L[2], metal_dc[2], metal_dc[2]) * L[2]) + left ** 2
        metal_wf = err_metal < err_spec
        if metal_wf:
            g = gL
        _put3(out_dc, p, metal_dc if metal_wf else dc_spec)
        _put3(out_f0, p, f0c)
        # clearcoat: weight scales the whole lobe, ior gives its F0 (in the specular workflow ior
        # only affects the clearcoat; in the metallic workflow at metallic = 1 it does not matter)
        cc = min(max(_lum3(L, cf90), 0.0), 1.0)
        ratio = min(max(_lum3(L, cf0) / max(_lum3(L, cf90), 1e-9), 0.0), 0.95)
        sq = math.sqrt(ratio)
        ior = (1 + sq) / max(1 - sq, 1e-3) if (use_coat and cc > 0) else 1.5
        if not (metal_wf or use_coat):
            ior = 1.5
        out_s[p, 0] = 1.0 if metal_wf else 0.0
        out_s[p, 1] = min(max(g, 0.0), 1.0)
        out_s[p, 2] = cc if use_coat else 0.0
        out_s[p, 3] = min(max(gc if use_coat else 0.01, 0.0), 1.0)
        out_s[p, 4] = max(ior, 1.0001)
        hl_energy = _lum3(L, _mean_color3(f0, f90))
        flags[p, 0] = (((not metal_wf) and abs(_lum3(L, f90) - 1.0) > 0.25 and hl_energy > 0.01)
                       or (metal_wf and _lum3(L, _sub3(f90, f0)) > 0.1))
        flags[p, 1] = metal_wf and left > 0.02
        flags[p, 2] = res > COAT_SPLIT
        flags[p, 3] = use_coat and not _achromatic3(cf0, 0.08)
        flags[p, 4] = (not metal_wf) and (not _achromatic3(f90, 0.15)) and hl_energy > 0.01


@_nb.njit(**_NJF)
def _ms_factor(E, f0, f90, forward):
    """:func:`_ms_scale` of one channel (E: the white albedo average at the lobe's roughness)."""
    fa = max(f0 * (1 - _ET) + f90 * _ET, 0.0)
    if forward:
        fb = fa / (1 + fa * (1 - E))
    else:
        fb = fa / max(1 - min(fa, 1.0) * (1 - E), 1e-6)
    return fb / max(fa, 1e-12) if fa > 1e-9 else 1.0


@_nb.njit(**_NJF)
def _nb_ms_scale_points(ET, q, R, A, ii, f0, f90, g, forward, out):
    R, A, f0, f90 = _unmanaged(R), _unmanaged(A), _unmanaged(f0), _unmanaged(f90)
    for p in range(f0.shape[0]):
        E = mf._nb_ggx_albedo_avg(R, A, min(max(g[p], 0.0), 1.0))
        for c in range(3):
            out[p, c] = _ms_factor(E, f0[p, c], f90[p, c], forward)


@_nb.njit(**_NJF)
def _mu_cells(ET, q, out):
    """The albedo table's μ cell (index as a float, fraction) of each GL view cosine: rows 0, 1 of
    ``out`` (made once per kernel call)."""
    for n in range(q.shape[1]):
        i, f = mf._nb_lerp(abs(q[0, n]), 0.0, 1.0, ET.shape[0])
        out[0, n], out[1, n] = float(i), f


@_nb.njit(**_NJF)
def _diel_nodes(ET, cells, rough, eta, out):
    """out[n] = diel_albedo(μ_n, rough, eta) on the GL view cosines (``cells``: :func:`_mu_cells`)."""
    j, fj, k, fk = mf._nb_diel_coords(ET.shape[1], ET.shape[2], rough, eta)
    for n in range(out.shape[0]):
        out[n] = mf._nb_diel_cell(ET, int(cells[0, n]), cells[1, n], j, fj, k, fk)


@_nb.njit(**_NJF)
def _moments(q, coat_t):
    """A = ∫2μ(1 − (1−μ)⁵)T dμ and B = ∫2μ(1−μ)⁵T dμ of :func:`_coat_pair_moments`."""
    A = 0.0
    B = 0.0
    for n in range(coat_t.shape[0]):
        A += 2 * (coat_t[n] * q[3, n]) * q[1, n]
        B += 2 * (coat_t[n] * q[4, n]) * q[1, n]
    return A, B


@_nb.njit(**_NJF)
def _coat_moments(ET, q, coat_t, cw, gc, coat_ior):
    """(T(1), A, B) of :func:`_coat_pair_moments` for one point (``coat_t`` on the GL nodes)."""
    j, fj, k, fk = mf._nb_diel_coords(ET.shape[1], ET.shape[2], min(max(gc, 0.0), 1.0), coat_ior)
    t1 = 1 - cw * mf._nb_diel_at(ET, 1.0, j, fj, k, fk)
    A, B = _moments(q, coat_t)
    return t1, A, B


@_nb.njit(**_NJF)
def _nb_coat_moments_points(ET, q, R, A, ii, coat_t, cw, gc, coat_ior, out):
    ET, q, coat_t = _unmanaged(ET), _unmanaged(q), _unmanaged(coat_t)
    for p in range(coat_t.shape[0]):
        out[p, 0], out[p, 1], out[p, 2] = _coat_moments(ET, q, coat_t[p], cw[p], gc[p], coat_ior[p])


@_nb.njit(**_NJF)
def _diffuse_coeffs1(q, ii, tmu):
    """(a⊥, a∥) of :func:`_diffuse_coeffs` for one point."""
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    for n in range(tmu.shape[0]):
        s1 += tmu[n] * q[2, n] * q[1, n]
        s2 += tmu[n] * q[1, n]
        s3 += tmu[n] * tmu[n] * q[1, n]
    den = s3 * ii[1]
    return s1 * ii[0] / den, s2 * ii[1] / den


@_nb.njit(**_NJF)
def _nb_diffuse_coeffs_points(ET, q, R, A, ii, tmu, out):
    q, tmu = _unmanaged(q), _unmanaged(tmu)
    for p in range(tmu.shape[0]):
        out[p, 0], out[p, 1] = _diffuse_coeffs1(q, ii, tmu[p])


@_nb.njit(**_NJF)
def _widen(r, rc4, cw):
    """OpenPBR's base roughness widened by a coat: mix(r, (2 rc⁴ + r⁴)^¼, cw)."""
    r2 = r * r
    return r + (math.sqrt(math.sqrt(min(1.0, rc4 + r2 * r2))) - r) * cw


@_nb.njit(**_NJF)
def _relative_ior(s, c, cw):
    """OpenPBR's specular IOR relative to the coat: mix(s, max(s/c, c/s), cw)."""
    return s + (max(s / c, c / s) - s) * cw


#: albedo refit of OpenPBR's colors (see _nb_mx_fit): ridge weight per unknown toward the closed
#: form's values (relative to the mean squared albedo residual over the view cosines) for partly
#: metallic points and for metals (heavier: with openpbr_to_smits' fixed-point steps an OpenPBR gold
#: read into Smits and fitted back keeps its lit sphere within 1.7 %, the copper roughness sweep
#: within 0.1 %; at 1.0 gold was 2.4 %, at 0.05 3.6 % without the steps), the specular IORs and
#: weights a partly metallic point tries, and F82's (1/7)(6/7)⁶
REFIT_RIDGE = 0.05
REFIT_RIDGE_METAL = 1.5
_REFIT_IORS = (1.3, 1.5, 1.8, 2.2, 3.0)
_REFIT_WEIGHTS = (0.8, 1.0, 1.2)
#: largest OpenPBR specular_weight the metal diffuse share may need (the refit's largest weight)
APART_WEIGHT_MAX = 1.2
#: least energy share of the Lambertian for it to be held apart: below it the uncoated metal's own
#: albedo refit (three terms, ridge REFIT_RIDGE_METAL), which keeps a metal's grazing albedo better
#: than the partly metallic one, wins (smooth metals, ρ ≲ 0.2: r = ρ² under 4 %)
APART_MIN_SHARE = 0.05
_KB82 = (1.0 / 7.0) * (6.0 / 7.0) ** 6


@_nb.njit(**_NJF)
def _schlick_nodes(ST, cells, rough, out):
    """Rows 0–2 of ``out``: (E, E₅, E₆) of mf._schlick_tables on the GL view cosines (``cells``:
    :func:`_mu_cells`) at roughness ``rough``."""
    j, fj = mf._nb_lerp(rough, 0.0, 1.0, ST.shape[1])
    for n in range(out.shape[1]):
        i = int(cells[0, n])
        fi = cells[1, n]
        for k in range(3):
            out[k, n] = ((1 - fi) * (1 - fj) * ST[i, j, k] + fi * (1 - fj) * ST[i + 1, j, k]
                         + (1 - fi) * fj * ST[i, j + 1, k] + fi * fj * ST[i + 1, j + 1, k])


@_nb.njit(**_NJF)
def _solve_in_place(M, n):
    """Solve the n×n system M[:n, :n]·x = M[:n, n] (Gaussian elimination, partial pivoting); x in
    M[:n, n]."""
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[piv, c]):
                piv = r
        if piv != c:
            for k in range(n + 1):
                M[c, k], M[piv, k] = M[piv, k], M[c, k]
        d = M[c, c] if abs(M[c, c]) > 1e-300 else 1e-300
        for r in range(c + 1, n):
            f = M[r, c] / d
            if f != 0.0:
                for k in range(c, n + 1):
                    M[r, k] -= f * M[c, k]
    for c in range(n - 1, -1, -1):
        acc = M[c, n]
        for k in range(c + 1, n):
            acc -= M[c, k] * M[k, n]
        d = M[c, c] if abs(M[c, c]) > 1e-300 else 1e-300
        M[c, n] = acc / d


@_nb.njit(**_NJF)
def _f82_moments(b, t, eavg):
    """(z, fms) of one channel of OpenPBR's metal with F0 ``b`` and F82 tint ``t``: the tint's
    coefficient z = F_s(1/7)(1 − t)/((1/7)(6/7)⁶) and the Kulla–Conty albedo share
    F̄²·E/(1 − F̄(1 − E)) of the cosine-weighted mean F̄ = b + (1 − b)/21 − z/126."""
    z = (b + (1 - b) * _TB82) * (1 - t) / _KB82
    fa = min(max(b + (1 - b) / 21.0 - z / 126.0, 0.0), 1.0)
    return z, fa * fa * eavg / max(1 - fa * (1 - eavg), 1e-9)


@_nb.njit(**_NJF)
def _refit_metal(a, q, sn, eavg, sw, b, t, M, ridge, x0, fms):
    """A metal's (specular_weight, base_color, F82 tint) refitted to the source albedo ``a`` (GL
    nodes × RGB): linear least squares in (sw·F0, sw·z, sw) with the albedo
    sw·[F0(E − E₅) + E₅ − z·E₆ + fms(1 − E)] (``sn``: E, E₅, E₆ on the nodes; fms from the previous
    iterate, three iterations), ridge toward the closed-form fit's values. ``x0`` (7), ``fms`` (3):
    scratch."""
    nmu = a.shape[0]
    for c in range(3):
        z, fm = _f82_moments(b[c], t[c], eavg)
        x0[c] = sw * b[c]
        x0[3 + c] = sw * z
    x0[6] = sw
    for _ in range(3):
        for c in range(3):
            z, fm = _f82_moments(b[c], t[c], eavg)
            fms[c] = fm
        for r in range(8):
            for k in range(8):
                M[r, k] = 0.0
        for c in range(3):
            # a node's row has three entries (at c, 3 + c and 6): accumulate only those
            i0, i1 = c, 3 + c
            for n in range(nmu):
                r0 = sn[0, n] - sn[1, n]
                r1 = -sn[2, n]
                r2 = sn[1, n] + fms[c] * (1 - sn[0, n])
                y = a[n, c]
                M[i0, i0] += r0 * r0
                M[i0, i1] += r0 * r1
                M[i0, 6] += r0 * r2
                M[i0, 7] += r0 * y
                M[i1, i0] += r1 * r0
                M[i1, i1] += r1 * r1
                M[i1, 6] += r1 * r2
                M[i1, 7] += r1 * y
                M[6, i0] += r2 * r0
                M[6, i1] += r2 * r1
                M[6, 6] += r2 * r2
                M[6, 7] += r2 * y
        lam = ridge * nmu
        for r in range(7):
            M[r, r] += lam
            M[r, 7] += lam * x0[r]
        _solve_in_place(M, 7)
        sw = max(M[6, 7], 1e-4)
        for c in range(3):
            b[c] = min(max(M[c, 7] / sw, 0.0), 1.0)
            fsb = b[c] + (1 - b[c]) * _TB82
            t[c] = min(max(1 - max(M[3 + c, 7] / sw, 0.0) * _KB82 / max(fsb, 1e-9), 0.0), 1.0)
    return sw


@_nb.njit(**_NJF)
def _solve2(r1, r2, a11, a12, a22, det):
    """The 2×2 system [[a11, a12], [a12, a22]]·(b, s) = (r1, r2) (``det`` its determinant), each
    clipped to [0, 1]."""
    return (min(max((r1 * a22 - r2 * a12) / det, 0.0), 1.0), min(max((a11 * r2 - a12 * r1) / det, 0.0), 1.0))


#: partly metallic points refitted side by side (:func:`_refit_mixed_chunk`): the kernel collects
#: their inputs as it meets them and refits a chunk at a time, every loop over the chunk's points
#: (independent: they vectorize, each point's sums in the order of one point at a time)
REFIT_CHUNK = 128
_NMU = _GLMU.size
# rows of the chunk buffer (one column a point): source albedo a[n, c] (channel-major), the
# Schlick nodes sn[r, n], the first iteration's F82 part per channel (the same for every candidate:
# it starts from the fit's colors), the candidate's dielectric albedo and normal-matrix weights,
# then one row per scalar
_RA = 0
_RSN = _RA + 3 * _NMU
_RG = _RSN + 3 * _NMU
_RED = _RG + 3 * _NMU
_RPB = _RED + _NMU
_RPS = _RPB + _NMU
_RS = _RPS + _NMU
(_R_ROUGH, _R_EAVG, _R_M, _R_TW, _R_ETA, _R_SW, _R_E, _R_W, _R_MW, _R_A11, _R_A12, _R_A22, _R_DET, _R_RES,
 _R_OK, _R_BEST, _R_BE, _R_BW, _R_J, _R_FJ, _R_K, _R_FK) = range(_RS, _RS + 22)
_R_B0 = _RS + 22          # 3 rows each: the fit's colors, the iterate, its F82 part, the sums, the best
_R_S0 = _R_B0 + 3
_R_XB = _R_S0 + 3
_R_XS = _R_XB + 3
_R_Z = _R_XS + 3
_R_FM = _R_Z + 3
_R_R1 = _R_FM + 3
_R_R2 = _R_R1 + 3
_R_BB = _R_R2 + 3
_R_BS = _R_BB + 3
REFIT_ROWS = _R_BS + 3


@_nb.njit(**_NJF)
def _chunk_albedos(ET, cells, RB, nb):
    """Each point's dielectric albedo on the GL nodes (rows _RED) at its candidate's IOR (row _R_E)
    as its weight (row _R_W) modulates it (the table coordinates first, rows _R_J … _R_FK; then a
    node at a time, the loop over the points inner)."""
    for j in range(nb):
        e = RB[_R_E, j]
        f0 = ((e - 1.0) / (e + 1.0)) ** 2
        eta_eff = mf._nb_f0_to_ior(min(RB[_R_W, j] * f0, 0.99999))
        jr, fj, k, fk = mf._nb_diel_coords(ET.shape[1], ET.shape[2], RB[_R_ROUGH, j], eta_eff)
        RB[_R_J, j] = jr
        RB[_R_FJ, j] = fj
        RB[_R_K, j] = k
        RB[_R_FK, j] = fk
    for n in range(_NMU):
        i = int(cells[0, n])
        fi = cells[1, n]
        for j in range(nb):
            RB[_RED + n, j] = mf._nb_diel_cell(ET, i, fi, int(RB[_R_J, j]), RB[_R_FJ, j], int(RB[_R_K, j]),
                                               RB[_R_FK, j])


@_nb.njit(**_NJF)
def _chunk_candidate(q, RB, nb, lam):
    """Each point's candidate (rows _R_W, _RED) of :func:`_refit_mixed_chunk` fitted: its two
    iterations (rows _R_XB, _R_XS the colors, _R_Z, _R_FM the F82 part of the last) and its residual
    (row _R_RES), channel after channel."""
    for j in range(nb):
        RB[_R_MW, j] = RB[_R_M, j] * RB[_R_W, j]
        RB[_R_A11, j] = 0.0
        RB[_R_A12, j] = 0.0
        RB[_R_A22, j] = 0.0
    # the normal matrix is the same for every channel and iteration
    for n in range(_NMU):
        wn = q[1, n] * _NMU
        for j in range(nb):
            m = RB[_R_M, j]
            ed = RB[_RED + n, j]
            pb = RB[_R_MW, j] * (RB[_RSN + n, j] - RB[_RSN + _NMU + n, j]) + (1 - m) * (1 - RB[_R_TW, j]) * (1 - ed)
            ps = (1 - m) * ed
            u = wn * pb
            v = wn * ps
            RB[_RPB + n, j] = u
            RB[_RPS + n, j] = v
            RB[_R_A11, j] += u * pb
            RB[_R_A12, j] += u * ps
            RB[_R_A22, j] += v * ps
    for j in range(nb):
        a11 = RB[_R_A11, j] + lam
        a22 = RB[_R_A22, j] + lam
        RB[_R_A11, j] = a11
        RB[_R_A22, j] = a22
        det = a11 * a22 - RB[_R_A12, j] * RB[_R_A12, j]
        RB[_R_DET, j] = 1e-300 if abs(det) < 1e-300 else det
    for it in range(2):
        # the three channels in one pass over the nodes (independent sums, each in the nodes' order)
        for j in range(nb):
            for ch in range(3):
                RB[_R_R1 + ch, j] = 0.0
                RB[_R_R2 + ch, j] = 0.0
        if it == 0:
            for n in range(_NMU):
                for j in range(nb):
                    mw = RB[_R_MW, j]
                    u = RB[_RPB + n, j]
                    v = RB[_RPS + n, j]
                    for ch in range(3):
                        rhs = RB[_RA + ch * _NMU + n, j] - mw * RB[_RG + ch * _NMU + n, j]
                        RB[_R_R1 + ch, j] += u * rhs
                        RB[_R_R2 + ch, j] += v * rhs
        else:
            # (the F82 part of the first iterate's colors)
            for j in range(nb):
                for ch in range(3):
                    z, fm = _f82_moments(RB[_R_XB + ch, j], RB[_R_XS + ch, j], RB[_R_EAVG, j])
                    RB[_R_Z + ch, j] = z
                    RB[_R_FM + ch, j] = fm
            for n in range(_NMU):
                for j in range(nb):
                    mw = RB[_R_MW, j]
                    u = RB[_RPB + n, j]
                    v = RB[_RPS + n, j]
                    s0n = RB[_RSN + n, j]
                    s1n = RB[_RSN + _NMU + n, j]
                    s2n = RB[_RSN + 2 * _NMU + n, j]
                    for ch in range(3):
                        rhs = RB[_RA + ch * _NMU + n, j] - mw * (s1n - RB[_R_Z + ch, j] * s2n
                                                                 + RB[_R_FM + ch, j] * (1 - s0n))
                        RB[_R_R1 + ch, j] += u * rhs
                        RB[_R_R2 + ch, j] += v * rhs
        for j in range(nb):
            for ch in range(3):
                xb, xs = _solve2(RB[_R_R1 + ch, j] + lam * RB[_R_B0 + ch, j], RB[_R_R2 + ch, j] + lam * RB[_R_S0 + ch, j],
                                 RB[_R_A11, j], RB[_R_A12, j], RB[_R_A22, j], RB[_R_DET, j])
                RB[_R_XB + ch, j] = xb
                RB[_R_XS + ch, j] = xs
    # the last iteration's residual: one sum per point, the channels one after the other
    for j in range(nb):
        RB[_R_RES, j] = 0.0
    for ch in range(3):
        for n in range(_NMU):
            wn = q[1, n] * _NMU
            for j in range(nb):
                s0n = RB[_RSN + n, j]
                s1n = RB[_RSN + _NMU + n, j]
                ed = RB[_RED + n, j]
                xb = RB[_R_XB + ch, j]
                pred = (RB[_R_MW, j] * (xb * (s0n - s1n) + s1n - RB[_R_Z + ch, j] * RB[_RSN + 2 * _NMU + n, j]
                                        + RB[_R_FM + ch, j] * (1 - s0n))
                        + (1 - RB[_R_M, j]) * (RB[_R_XS + ch, j] * ed + (1 - RB[_R_TW, j]) * xb * (1 - ed)))
                RB[_R_RES, j] += wn * (pred - RB[_RA + ch * _NMU + n, j]) ** 2
        for j in range(nb):
            RB[_R_RES, j] += lam * ((RB[_R_XB + ch, j] - RB[_R_B0 + ch, j]) ** 2
                                    + (RB[_R_XS + ch, j] - RB[_R_S0 + ch, j]) ** 2)


@_nb.njit(**_NJF)
def _chunk_keep(RB, nb):
    """Each point's candidate becomes its best where it is valid (row _R_OK) and its residual is
    below the best so far (the first of equal ones stays)."""
    for j in range(nb):
        if RB[_R_OK, j] != 0.0 and RB[_R_RES, j] < RB[_R_BEST, j]:
            RB[_R_BEST, j] = RB[_R_RES, j]
            RB[_R_BE, j] = RB[_R_E, j]
            RB[_R_BW, j] = RB[_R_W, j]
            for c in range(3):
                RB[_R_BB + c, j] = RB[_R_XB + c, j]
                RB[_R_BS + c, j] = RB[_R_XS + c, j]


@_nb.njit(**_NJF)
def _refit_mixed_chunk(q, ET, cells, RB, nb, ridge):
    """The partly metallic points of a chunk (columns j < nb of RB: rows _RA the source albedo,
    _RSN the Schlick nodes, _R_ROUGH … _R_SW, _R_B0, _R_S0 the fit's values) refitted to their
    source albedo: for each specular IOR and weight tried (in two stages: _REFIT_IORS and the
    fit's own IOR at the fit's weight, then _REFIT_WEIGHTS at the best of those IORs) per channel
    the linear least squares in (base color b, specular color s) of
    m·sw·[b(E − E₅) + E₅ − z·E₆ + fms(1 − E)] + (1 − m)[s·E_d + (1 − tw)·b·(1 − E_d)]
    (E_d the dielectric albedo at the IOR sw modulates; z, fms of the F82 tint, which is s, from
    the previous iterate, two iterations), GL-weighted, ridge toward the fit; the least residual
    wins (the first of equal ones, in the order tried): rows _R_BE, _R_BW its IOR and weight,
    _R_BB, _R_BS its colors."""
    lam = ridge * _NMU
    for j in range(nb):
        for ch in range(3):
            z, fm = _f82_moments(RB[_R_B0 + ch, j], RB[_R_S0 + ch, j], RB[_R_EAVG, j])
            for n in range(_NMU):
                RB[_RG + ch * _NMU + n, j] = (RB[_RSN + _NMU + n, j] - z * RB[_RSN + 2 * _NMU + n, j]
                                             + fm * (1 - RB[_RSN + n, j]))
            RB[_R_BB + ch, j] = RB[_R_B0 + ch, j]
            RB[_R_BS + ch, j] = RB[_R_S0 + ch, j]
        RB[_R_BEST, j] = 1e300
        RB[_R_BE, j] = RB[_R_ETA, j]
        RB[_R_BW, j] = RB[_R_SW, j]
        RB[_R_OK, j] = 1.0
    ni = len(_REFIT_IORS)
    # the first stage: the IORs at the fit's own weight
    for k in range(ni + 1):
        for j in range(nb):
            RB[_R_E, j] = RB[_R_ETA, j] if k == ni else _REFIT_IORS[k]
            RB[_R_W, j] = RB[_R_SW, j]
        _chunk_albedos(ET, cells, RB, nb)
        _chunk_candidate(q, RB, nb, lam)
        _chunk_keep(RB, nb)
    # the second: the weights at the best IOR, a point's t-th candidate its t-th weight other than
    # its own (the first stage had that one: the same residual again, which cannot be below the best)
    for t in range(len(_REFIT_WEIGHTS)):
        any_ok = False
        for j in range(nb):
            sw = RB[_R_SW, j]
            cnt = 0
            w_t = sw
            for w in _REFIT_WEIGHTS:
                if w != sw:
                    if cnt == t:
                        w_t = w
                    cnt += 1
            RB[_R_E, j] = RB[_R_BE, j]
            RB[_R_W, j] = w_t
            RB[_R_OK, j] = 1.0 if cnt > t else 0.0
            any_ok = any_ok or cnt > t
        if not any_ok:
            break
        _chunk_albedos(ET, cells, RB, nb)
        _chunk_candidate(q, RB, nb, lam)
        _chunk_keep(RB, nb)


@_nb.njit(**_NJF)
def _chunk_source_albedo(Dp, Dq, Hc, Hp, Hq, g2021, fx, log_p_min, log_p_step, TA, TB, ln_peak, pidx, RB, nb):
    """:func:`_albedo_point` of the chunk's points (``pidx``) into rows _RA, the loops over the
    points inner (a highlight's table row first, rows _R_J, _R_FJ; then a GL node at a time),
    each value's arithmetic that of :func:`_albedo_point`."""
    n_p = TA.shape[0]
    for j in range(nb):
        i = pidx[j]
        for n in range(_NMU):
            for c in range(3):
                RB[_RA + c * _NMU + n, j] = Dp[i, c] * g2021[n] + Dq[i, c]
    for h in range(Hc.shape[0]):
        for j in range(nb):
            half = math.radians(Hc[h, pidx[j]]) * 0.5
            sh = math.sin(half)
            pk = ln_peak / (sh * sh) if sh != 0.0 else 1e300
            lp = math.log(max(pk, 1e-300))
            fp = min(max((lp - log_p_min) / log_p_step, 0.0), n_p - 1 - 1e-9)
            RB[_R_J, j] = int(fp)
            RB[_R_FJ, j] = fp - math.floor(fp)
        for n in range(_NMU):
            k = int(fx[n])
            a = fx[n] - k
            for j in range(nb):
                i = pidx[j]
                jt = int(RB[_R_J, j])
                b = RB[_R_FJ, j]
                A = ((1 - a) * (1 - b) * TA[jt, k] + a * (1 - b) * TA[jt, k + 1] + (1 - a) * b * TA[jt + 1, k]
                     + a * b * TA[jt + 1, k + 1])
                B = ((1 - a) * (1 - b) * TB[jt, k] + a * (1 - b) * TB[jt, k + 1] + (1 - a) * b * TB[jt + 1, k]
                     + a * b * TB[jt + 1, k + 1])
                for c in range(3):
                    cp = Hp[h, i, c]
                    RB[_RA + c * _NMU + n, j] += cp * A + (Hq[h, i, c] - cp) * B


@_nb.njit(**_NJF)
def _flush_mixed(q, ET, cells, RB, nb, ridge, pidx, out_base, out_spec, out_s, Dp, Dq, Hc, Hp, Hq, g2021, afx, alp0,
                 alps, TA, TB, ln_peak):
    """The chunk's source albedo (:func:`_chunk_source_albedo`) and :func:`_refit_mixed_chunk`,
    written to their rows of the fit's outputs (``pidx``: the points): base and specular colors,
    specular IOR and weight."""
    _chunk_source_albedo(Dp, Dq, Hc, Hp, Hq, g2021, afx, alp0, alps, TA, TB, ln_peak, pidx, RB, nb)
    _refit_mixed_chunk(q, ET, cells, RB, nb, ridge)
    for j in range(nb):
        p = pidx[j]
        for c in range(3):
            out_base[p, c] = RB[_R_BB + c, j]
            out_spec[p, c] = RB[_R_BS + c, j]
        out_s[p, 8] = RB[_R_BE, j]
        out_s[p, 9] = RB[_R_BW, j]


#: rows of the coat inversions' chunk buffer (:func:`_flush_coated`)
(_C_RC4, _C_CW, _C_ROUGH, _C_TARGET, _C_CIOR, _C_LO, _C_HI, _C_LO2, _C_HI2) = range(9)
COAT_ROWS = 9


@_nb.njit(**_NJF)
def _flush_coated(CB, nb, cidx, out_s):
    """OpenPBR's specular roughness and IOR (columns 7, 8 of ``out_s``) of a chunk's coated points
    (``cidx``; CB columns j < nb: rows _C_RC4, _C_CW the coat's 2·rc⁴ and weight, _C_ROUGH the
    fitted roughness, _C_TARGET the fitted IOR, _C_CIOR the coat's): the inverses of the coat's
    widening and relative IOR, each a 40-step bisection (the points side by side: the loop over
    them vectorizes, each point's steps those of one point at a time). A full coat sees only
    max(s/c, c/s): s = c/η below the coat's IOR gives the same surface; whichever of the two lies
    nearer the usual 1.5 is taken."""
    for j in range(nb):
        CB[_C_LO, j] = 0.0
        CB[_C_HI, j] = 1.0
        CB[_C_LO2, j] = max(CB[_C_CIOR, j], 1.0001)
        CB[_C_HI2, j] = 6.0
    for _ in range(40):
        for j in range(nb):
            lo = CB[_C_LO, j]
            hi = CB[_C_HI, j]
            mid = 0.5 * (lo + hi)
            below = _widen(mid, CB[_C_RC4, j], CB[_C_CW, j]) < CB[_C_ROUGH, j]
            CB[_C_LO, j] = mid if below else lo
            CB[_C_HI, j] = hi if below else mid
            lo2 = CB[_C_LO2, j]
            hi2 = CB[_C_HI2, j]
            mid2 = 0.5 * (lo2 + hi2)
            below2 = _relative_ior(mid2, CB[_C_CIOR, j], CB[_C_CW, j]) < CB[_C_TARGET, j]
            CB[_C_LO2, j] = mid2 if below2 else lo2
            CB[_C_HI2, j] = hi2 if below2 else mid2
    for j in range(nb):
        s_ior = 0.5 * (CB[_C_LO2, j] + CB[_C_HI2, j])
        low = CB[_C_CIOR, j] / CB[_C_TARGET, j]
        if CB[_C_CW, j] >= 1 - 1e-9 and low >= 1.0001 and abs(low - 1.5) < abs(s_ior - 1.5):
            s_ior = low
        p = cidx[j]
        out_s[p, 7] = 0.5 * (CB[_C_LO, j] + CB[_C_HI, j])
        out_s[p, 8] = s_ior


@_nb.njit(**_NJF)
def _nb_mx_fit(fb, ET, q, R, A, ii, L, model, Hp, Hq, Hc, He, Hi, Hf, order, Dp, Dq, metal_hint, metallic,
               transmission, single, mus, out_base, out_spec, out_f0, out_f90, out_s, flags, g2021, afx, alp0, alps,
               TA, TB, ln_peak, ST, coated, lsq, nodes, ridges, tmp, RB, pidx, CB, cidx):
    """OpenPBR (``model`` 0) / Standard Surface (1) per point. ``single``, ``mus``: scratch
    (:func:`_hl_scratch`, (6, GL nodes)), ``lsq`` (8, 8), ``nodes`` (3, GL nodes), ``tmp`` (GL nodes × 3 + 16),
    ``RB`` (REFIT_ROWS, REFIT_CHUNK), ``pidx`` (REFIT_CHUNK): the partly metallic refit's chunk
    (:func:`_refit_mixed_chunk`), ``CB`` (COAT_ROWS, REFIT_CHUNK), ``cidx`` (REFIT_CHUNK): the coat
    inversions' (:func:`_flush_coated`);
    ``g2021`` … ``ln_peak``: :func:`_albedo_tables` (the source albedo of a point the refit reaches is
    made there, :func:`_albedo_point`); out_s columns: metalness, roughness, η, coat
    weight, coat IOR, coat roughness, coat used, OpenPBR specular roughness and IOR (the inverses
    of its coat's widening and relative IOR; Standard Surface: roughness and η); flags: _MX_FLAGS.
    (Every array is used as a view without reference count: see _unmanaged.)"""
    fb, ET, q, R, A = _unmanaged(fb), _unmanaged(ET), _unmanaged(q), _unmanaged(R), _unmanaged(A)
    Hp, Hq, Hc, He, order = _unmanaged(Hp), _unmanaged(Hq), _unmanaged(Hc), _unmanaged(He), _unmanaged(order)
    Hi, Hf, single = _unmanaged(Hi), _unmanaged(Hf), _unmanaged(single)
    Dp, Dq, metal_hint, metallic = _unmanaged(Dp), _unmanaged(Dq), _unmanaged(metal_hint), _unmanaged(metallic)
    out_base, out_spec = _unmanaged(out_base), _unmanaged(out_spec)
    ST, coated, lsq, nodes = _unmanaged(ST), _unmanaged(coated), _unmanaged(lsq), _unmanaged(nodes)
    RB, pidx, CB, cidx = _unmanaged(RB), _unmanaged(pidx), _unmanaged(CB), _unmanaged(cidx)
    nmix = 0
    ncoat = 0
    g2021, afx, TA, TB, tmp = _unmanaged(g2021), _unmanaged(afx), _unmanaged(TA), _unmanaged(TB), _unmanaged(tmp)
    out_f0, out_f90 = _unmanaged(out_f0), _unmanaged(out_f90)
    nmu = q.shape[1]
    Ec, E, coat_t, tmu = _unmanaged(mus[0]), _unmanaged(mus[1]), _unmanaged(mus[2]), _unmanaged(mus[3])
    cells = _unmanaged(mus[4:6])
    a_p = _unmanaged(tmp[:3 * nmu].reshape((nmu, 3)))
    bcol, scol, x6, x3 = tmp[3 * nmu:3 * nmu + 3], tmp[3 * nmu + 3:3 * nmu + 6], tmp[3 * nmu + 6:3 * nmu + 13], tmp[3 * nmu + 13:3 * nmu + 16]
    _mu_cells(ET, q, cells)
    # no coat (weight 0): it passes T(μ) = 1 − 0·E_c = 1 exactly, whose moments are these
    for n in range(nmu):
        coat_t[n] = 1.0
    A1, B1 = _moments(q, coat_t)
    z = (0.0, 0.0, 0.0)
    for p in range(Dp.shape[0]):
        hint = metal_hint[p]
        g, f0, f90, gc, cf0, cf90, use_coat, res = _highlights(fb, False, L, Hp, Hq, Hc, He, Hi, Hf, order, hint, p,
                                                               single)
        dp, dq = _row3(Dp, p), _row3(Dq, p)
        if hint >= 0:
            m = min(max(metallic[p], 0.0), 1.0)
        else:
            m = min(max((_lum3(L, f0) / max(_lum3(L, f90), 1e-9) - 0.1) / 0.4, 0.0), 1.0)
        metal = m >= 0.5
        # an OpenPBR metal has no diffuse, but base_metalness < 1 with a dielectric share whose
        # specular reflects nothing (specular_ior 1) is one: a Smits metal's Lambertian r part (its
        # color the metal's own, as in OpenPBR) is held there where that fits better than merging it
        # into the metal lobe ("metal diffuse share", module docstring)
        # (only where the metal share's specular_weight stays within the refit's range, ≤ 1.2: a
        # highlight brighter than its own Fresnel allows (the scale cheats) merges as before)
        apart = (model == 0 and metal and m >= 1 - 1e-9 and not coated[p] and not use_coat
                 and transmission[p] <= 0.0 and _lambert_apart_better(fb, L, g, f0, f90, dq))
        if apart:
            hw = max(_max3(f90), _max3(f0))
            m_est = 1.0 - min(_lum3(L, dq) / max(_lum3(L, _div3(f0, max(hw, 1e-9))), 1e-9), 0.95)
            apart = hw <= APART_WEIGHT_MAX * m_est
        # a metal target has no diffuse: a metal-like highlight takes the Smits Lambertian part along
        if not apart:
            g, f0, f90, merged = _lambert_merge(fb, L, g, f0, f90, dq if metal else z)
            if merged:
                dq = z
        # OpenPBR / Standard Surface metals add Kulla–Conty multiple scattering to the fitted
        # single-scattering lobe: take that energy back out of the Fresnel colors
        if metal:
            Eavg = mf._nb_ggx_albedo_avg(R, A, min(max(g, 0.0), 1.0))
            msk = (_ms_factor(Eavg, f0[0], f90[0], True), _ms_factor(Eavg, f0[1], f90[1], True),
                   _ms_factor(Eavg, f0[2], f90[2], True))
            f0, f90 = _prod3(f0, msk), _prod3(f90, msk)
        cw = min(max(_lum3(L, cf90), 0.0), 1.0) if use_coat else 0.0
        cratio = min(max(_lum3(L, cf0) / max(_lum3(L, cf90), 1e-9), 1e-4), 0.9)
        coat_ior = mf._nb_f0_to_ior(cratio) if use_coat else 1.5
        if not use_coat:
            gc = 0.1
        # the coat takes 1 − cw·E_c(μo) from everything below: undo its average on the base colors
        if cw != 0.0:
            _diel_nodes(ET, cells, min(max(gc, 0.0), 1.0), coat_ior, Ec)
            for n in range(nmu):
                coat_t[n] = 1 - cw * Ec[n]
            t1, mA, mB = _coat_moments(ET, q, coat_t, cw, gc, coat_ior)
        else:
            for n in range(nmu):
                coat_t[n] = 1.0
            t1, mA, mB = 1.0, A1, B1
        f0p, f90p = f0, f90
        f0 = _div3(f0p, max(t1, 1e-6))
        mean = _add3(_mul3(f0p, 20.0 / 21.0), _div3(f90p, 21.0))
        bb = max(mB, 1e-9)
        f90 = (max((mean[0] - f0[0] * mA) / bb, 0.0), max((mean[1] - f0[1] * mA) / bb, 0.0),
               max((mean[2] - f0[2] * mA) / bb, 0.0))
        # highlight: metal share m with base F0 = C⊥/C∥ and weight from C∥; dielectric share with ior
        metal_color = (min(max(f0[0] / max(f90[0], 1e-9), 0.0), 1.0), min(max(f0[1] / max(f90[1], 1e-9), 0.0), 1.0),
                       min(max(f0[2] / max(f90[2], 1e-9), 0.0), 1.0))
        diel_ratio = min(max(_lum3(L, f0) / max(_lum3(L, f90), 1e-9), 1e-4), 0.9)
        eta_d = mf._nb_f0_to_ior(0.04 if metal else diel_ratio)
        if apart:
            eta_d = 1.0001
        rough = min(max(g, 0.0), 1.0)
        # diffuse under the dielectric specular (albedo scaling 1 − w·E(μo)) and the coat
        _diel_nodes(ET, cells, rough, eta_d, E)
        if model == 1:
            spec_w = min(max(1.0 if metal else _lum3(L, f90), 0.0), 1.0)
            for n in range(nmu):
                tmu[n] = (1 - spec_w * E[n]) * coat_t[n]
        else:
            for n in range(nmu):
                tmu[n] = (1 - E[n]) * coat_t[n]
        a1, a2 = _diffuse_coeffs1(q, ii, tmu)
        diff = (max(a1 * dp[0] + a2 * dq[0], 0.0), max(a1 * dp[1] + a2 * dq[1], 0.0),
                max(a1 * dp[2] + a2 * dq[2], 0.0))
        one_m = max((1 - m) * (1 - min(max(transmission[p], 0.0), 0.999)), 1e-6)
        diel_color = _clip3(_div3(diff, one_m), 0.0, 1.0)
        if model == 1:
            metal_color = _clip3(f0, 0.0, 1.0)
        mtint = z
        if model == 0:
            # OpenPBR's metal: specular_weight × F82-tint Schlick (F0 = base_color, F(1/7) = tint ×
            # Schlick(1/7), F90 = 1). Match F90 = sw, F0 = sw·base_color and the Smits Schlick at
            # μ̄ = 1/7 (Hoffman's definition of the tint). F90 = specular_weight ≥ F0: a base
            # highlight darker at grazing than at normal incidence (a metal under a coat, whose
            # collapse already took the coat's grazing reflection out of C∥) keeps its F0 and gets
            # the drop through the F82 tint
            msw = max(max(_max3(f90), _max3(f0)), 1e-6)
            mf0 = _clip3(_div3(f0, msw), 0.0, 1.0)
            want = _add3(f0, _mul3(_sub3(f90, f0), _TB82))
            mtint = (min(max(want[0] / max(msw * (mf0[0] + (1 - mf0[0]) * _TB82), 1e-9), 0.0), 1.0),
                     min(max(want[1] / max(msw * (mf0[1] + (1 - mf0[1]) * _TB82), 1e-9), 0.0), 1.0),
                     min(max(want[2] / max(msw * (mf0[2] + (1 - mf0[2]) * _TB82), 1e-9), 0.0), 1.0))
            metal_color = mf0
            if apart:
                # the dielectric share 1 − m holds the Lambertian with the metal's base color:
                # (1 − m)·base_color = the diffuse, m·specular_weight·base_color = F0
                m = 1.0 - min(_lum3(L, diff) / max(_lum3(L, metal_color), 1e-9), 0.95)
                diel_color = _clip3(_div3(diff, max(1.0 - m, 1e-6)), 0.0, 1.0)
        em = m * _lum3(L, _mean_color3(f0, f90))
        ed = (1 - m) * _lum3(L, diff)
        wm = em / max(em + ed, 1e-12)
        if m >= 1 - 1e-9:
            wm = 1.0
        elif m <= 1e-9:
            wm = 0.0
        _put3(out_base, p, _add3(_mul3(metal_color, wm), _mul3(diel_color, 1 - wm)))
        flags[p, 0] = (m > 0.01 and m < 0.99 and ed > 0.01
                       and max(max(abs(metal_color[0] - diel_color[0]), abs(metal_color[1] - diel_color[1])),
                               abs(metal_color[2] - diel_color[2])) > 0.1)
        flags[p, 1] = res > COAT_SPLIT
        if metal:
            spec = mtint if model == 0 else _clip3(_div3(f90, max(_max3(f90), 1e-9)), 0.0, 1.0)
        else:
            spec = _clip3(f90, 0.0, 1.0)
        _put3(out_spec, p, spec)
        _put3(out_f0, p, f0)
        _put3(out_f90, p, f90)
        gc = min(max(gc, 0.0), 1.0)
        out_s[p, 0] = m
        out_s[p, 1] = rough
        out_s[p, 2] = eta_d
        out_s[p, 3] = cw
        out_s[p, 4] = coat_ior
        out_s[p, 5] = gc
        out_s[p, 6] = 1.0 if use_coat else 0.0
        s_rough, s_ior = rough, max(eta_d, 1.0001)
        if model == 0 and cw > 0:
            # base roughness widened by the coat and specular IOR relative to it: both inverted by
            # bisection, a chunk of coated points side by side (_flush_coated writes their
            # columns 7 and 8 when the chunk is full or the points end)
            CB[_C_RC4, ncoat] = 2 * (gc * gc) * (gc * gc)
            CB[_C_CW, ncoat] = cw
            CB[_C_ROUGH, ncoat] = rough
            CB[_C_TARGET, ncoat] = s_ior
            CB[_C_CIOR, ncoat] = coat_ior
            cidx[ncoat] = p
            ncoat += 1
        out_s[p, 7] = s_rough
        out_s[p, 8] = s_ior if model == 0 else eta_d
        sw_out = 1.0
        if model == 0 and metal:
            sw_out = max(max(_max3(f90), _max3(f0)), 0.0) / (m if apart else 1.0)
        if model == 0 and m > 1e-9 and cw == 0.0 and (m >= 1 - 1e-9 or not coated[p]):
            # the albedo refit (module docstring): OpenPBR's colors refitted to the source's albedo over
            # the view cosines (the closed form above matches the highlight's energy as a whole; the
            # albedo figure weighs each view cosine, grazing ones included)
            _schlick_nodes(ST, cells, rough, nodes)
            eavg = mf._nb_ggx_albedo_avg(R, A, rough)
            for c in range(3):
                bcol[c] = out_base[p, c]
                scol[c] = out_spec[p, c]
            if m >= 1 - 1e-9:
                _albedo_point(Dp, Dq, Hc, Hp, Hq, g2021, afx, alp0, alps, TA, TB, ln_peak, p, a_p)
                sw_out = _refit_metal(a_p, q, nodes, eavg, max(sw_out, 1e-4), bcol, scol, lsq, ridges[1], x6, x3)
            else:
                # a partly metallic point joins the chunk refitted side by side (_flush_mixed: its
                # source albedo and _refit_mixed_chunk), which writes its colors, IOR and weight
                # when the chunk is full or the points end
                j = nmix
                for n in range(nmu):
                    for c in range(3):
                        RB[_RSN + c * _NMU + n, j] = nodes[c, n]
                for c in range(3):
                    RB[_R_B0 + c, j] = bcol[c]
                    RB[_R_S0 + c, j] = scol[c]
                RB[_R_ROUGH, j] = rough
                RB[_R_EAVG, j] = eavg
                RB[_R_M, j] = m
                RB[_R_TW, j] = min(max(transmission[p], 0.0), 0.999)
                RB[_R_ETA, j] = s_ior
                RB[_R_SW, j] = sw_out
                pidx[j] = p
                nmix += 1
            _put3(out_base, p, (bcol[0], bcol[1], bcol[2]))
            _put3(out_spec, p, (scol[0], scol[1], scol[2]))
        out_s[p, 9] = sw_out
        if nmix == REFIT_CHUNK:
            _flush_mixed(q, ET, cells, RB, nmix, ridges[0], pidx, out_base, out_spec, out_s, Dp, Dq, Hc, Hp, Hq,
                         g2021, afx, alp0, alps, TA, TB, ln_peak)
            nmix = 0
        if ncoat == REFIT_CHUNK:
            _flush_coated(CB, ncoat, cidx, out_s)
            ncoat = 0
    if nmix > 0:
        _flush_mixed(q, ET, cells, RB, nmix, ridges[0], pidx, out_base, out_spec, out_s, Dp, Dq, Hc, Hp, Hq,
                         g2021, afx, alp0, alps, TA, TB, ln_peak)
    if ncoat > 0:
        _flush_coated(CB, ncoat, cidx, out_s)


@_nb.njit(**_NJF)
def _single_front(L, dr, cones, rho_max, hint, Sp, Sq, cs, Rp, Rq, cr, Dp, Dq):
    """The one-layer fit of one point up to its roughness ρ (see :func:`smits_to_single_layer`):
    (metal, fresnel_grazing_scale, fresnel_normal_scale, metal C⊥ ratio, highlight C⊥, (1 − C⊥d)²,
    mean colors of the two highlights, which highlights carry energy, ρ)."""
    Es = _add3(Sp, _mul3(_sub3(Sq, Sp), _ET))          # cosine-weighted mean colors of the highlights
    Er = _add3(Rp, _mul3(_sub3(Rq, Rp), _ET))
    es, er = _lum3(L, Es), _lum3(L, Er)
    has_s, has_r = es > 1e-7, er > 1e-7
    # the shared Fresnel ratio C⊥/C∥ per channel
    num, den = _add3(Sp, Rp), _add3(Sq, Rq)
    ratio = (num[0] / max(den[0], 1e-12) if den[0] > 1e-12 else 0.0,
             num[1] / max(den[1], 1e-12) if den[1] > 1e-12 else 0.0,
             num[2] / max(den[2], 1e-12) if den[2] > 1e-12 else 0.0)
    # metal or dielectric: the stack's presence-weighted metallic, else (a bare LobeSet) a Fresnel
    # ratio with luminance above 0.25
    metal = hint == 1 if hint >= 0 else _lum3(L, ratio) > 0.25
    fgs = min(max(1.0 / max(_max3(ratio), 1e-12), 0.0), 1.0)
    c_perp_metal = _clip3(_mul3(ratio, fgs), 0.0, 1.0)
    fns = max(_lum3(L, ratio) * fgs / dr, 0.0)
    c_perp_diel = min(max(dr * fns, 0.0), 1.0)
    c_perp_s = c_perp_metal if metal else (c_perp_diel, c_perp_diel, c_perp_diel)
    c_perp_d = 1.0 if metal else c_perp_diel
    # roughness: the energy-weighted ρ at which each lobe is natural (its cone from ρ alone, the
    # dielectric diffuse's ∥/⊥ split r = ρ²), kept where the lobe weights are well away from 0
    dp, dq = _lum3(L, Dp), _lum3(L, Dq)
    q = dq / max(dp, 1e-12) if dp > 1e-12 else (1e6 if dq > 0 else 0.0)
    k2 = (1.0 - c_perp_d) ** 2
    r = q * k2 / (1.0 + q * k2)
    rho_s = min(max((cs - cones[0]) / cones[1], 0.0), 1.0)
    rho_r = min(max((cr - cones[2]) / cones[3], 0.0), 1.0)
    rho_d = math.sqrt(min(max(r, 0.0), 1.0))
    ed = 0.0 if metal else _lum3(L, _add3(_mul3(Dp, _K2021), Dq))
    tot = es + er + ed
    rho = (es * rho_s + er * rho_r + ed * rho_d) / max(tot, 1e-12) if tot > 1e-12 else 0.5
    tot_h = max(es + er, 1e-12)
    small_s, small_r = has_s and es <= 0.01 * tot_h, has_r and er <= 0.01 * tot_h
    has_s, has_r = has_s and not small_s, has_r and not small_r
    Es, Er = (_add3(Es, Er) if small_r and has_s else Es), (_add3(Er, Es) if small_s and has_r else Er)
    if has_s and has_r:
        rho = min(max(rho, 0.2), 0.4)
    elif has_s:
        rho = min(max(rho, 0.3), rho_max)
    elif has_r:
        rho = min(rho, 0.3)
    rho = min(rho, rho_max if (has_s or has_r) else 1.0)
    return metal, fgs, fns, c_perp_metal, c_perp_s, k2, Es, Er, has_s, has_r, rho


@_nb.njit(**_NJF)
def _nb_single_layer_rho(L, dr, cones, rho_max, hint, Sp, Sq, cs, Rp, Rq, cr, Dp, Dq, out):
    Sp, Sq, Rp, Rq, Dp, Dq = (_unmanaged(Sp), _unmanaged(Sq), _unmanaged(Rp), _unmanaged(Rq), _unmanaged(Dp),
                              _unmanaged(Dq))
    for p in range(Dp.shape[0]):
        out[p] = _single_front(L, dr, cones, rho_max, hint[p], _row3(Sp, p), _row3(Sq, p), cs[p], _row3(Rp, p),
                               _row3(Rq, p), cr[p], _row3(Dp, p), _row3(Dq, p))[10]


@_nb.njit(**_NJF)
def _nb_single_layer_fit(L, dr, cones, rho_max, hint, Sp, Sq, cs, Rp, Rq, cr, Dp, Dq, w, cs_nat, cr_nat,
                         out_color, out_st, out_rt, out_s, flags):
    """The one-layer fit per point, given the reflection weight ``w`` and the natural cones of its
    ρ (:func:`_nb_single_layer_rho`). out_s columns: roughness, metallic, diffuse_scale,
    specular_scale, reflection_scale, specular_size, reflection_size, fresnel_normal_scale,
    fresnel_grazing_scale; flags: diffuse_under_metal."""
    Sp, Sq, Rp, Rq, Dp, Dq = (_unmanaged(Sp), _unmanaged(Sq), _unmanaged(Rp), _unmanaged(Rq), _unmanaged(Dp),
                              _unmanaged(Dq))
    out_color, out_st, out_rt = _unmanaged(out_color), _unmanaged(out_st), _unmanaged(out_rt)
    for p in range(Dp.shape[0]):
        Dp_, Dq_ = _row3(Dp, p), _row3(Dq, p)
        metal, fgs, fns, c_perp_metal, c_perp_s, k2, Es, Er, has_s, has_r, rho = _single_front(
            L, dr, cones, rho_max, hint[p], _row3(Sp, p), _row3(Sq, p), cs[p], _row3(Rp, p), _row3(Rq, p), cr[p],
            Dp_, Dq_)
        r = rho * rho
        wp = w[p]
        # highlights: mean colors through scale × tint over the mean of the unit-weight Fresnel curve
        u = _add3(c_perp_s, _mul3(_sub3((fgs, fgs, fgs), c_perp_s), _ET))
        Ws = (Es[0] / max(u[0], 1e-12), Es[1] / max(u[1], 1e-12), Es[2] / max(u[2], 1e-12))
        Wr = (Er[0] / max(u[0], 1e-12), Er[1] / max(u[1], 1e-12), Er[2] / max(u[2], 1e-12))
        ws_max, wr_max = _max3(Ws), _max3(Wr)
        one = (1.0, 1.0, 1.0)
        st = _clip3(_div3(Ws, max(ws_max, 1e-12)), 0.0, np.inf) if has_s else one
        rt = _clip3(_div3(Wr, max(wr_max, 1e-12)), 0.0, np.inf) if has_r else one
        # diffuse: mean color C⊥d (20/21)² + C∥d kept through color × diffuse_scale
        Ed = _add3(_mul3(Dp_, _K2021), Dq_)
        kd = (1 - r) * k2 * _K2021 + r
        want = _div3(Ed, max(kd, 1e-12))
        ds_diel = _max3(want)
        col_diel = _div3(want, max(ds_diel, 1e-12)) if ds_diel > 1e-12 else one
        le = _lum3(L, Ed)
        ds_metal = le / max(_lum3(L, c_perp_metal) * r, 1e-12) if le > 1e-12 else 0.0
        _put3(out_color, p, _clip3(c_perp_metal if metal else col_diel, 0.0, 1.0))
        _put3(out_st, p, st)
        _put3(out_rt, p, rt)
        out_s[p, 0] = min(max(rho, 0.0), 1.0)
        out_s[p, 1] = 1.0 if metal else 0.0
        out_s[p, 2] = ds_metal if metal else ds_diel
        out_s[p, 3] = ws_max / max((1 - r) * (1 - wp), 1e-12) if has_s else 0.0
        out_s[p, 4] = wr_max / max((1 - r) * wp, 1e-12) if has_r else 0.0
        out_s[p, 5] = cs[p] / cs_nat[p] if has_s else 1.0
        out_s[p, 6] = cr[p] / cr_nat[p] if has_r else 1.0
        out_s[p, 7] = 1.0 if metal else fns
        out_s[p, 8] = fgs
        # a metal's diffuse takes the metal's color: dropped where it differed
        tint_d = _div3(Ed, max(_max3(Ed), 1e-12))
        cn = _div3(c_perp_metal, max(_max3(c_perp_metal), 1e-12))
        flags[p, 0] = (metal and le > 0.01
                       and max(max(abs(tint_d[0] - cn[0]), abs(tint_d[1] - cn[1])), abs(tint_d[2] - cn[2])) > 0.1)


# ----------------------------------------------------------------------------- copy baselines


def _copy_fields(src):
    st = _stack_of(src)
    if st is None:
        raise SmitsError("src: the value-copy baseline needs a Stack or SmitsParams")
    n = max([l.params.n_points for l in st.layers] + [np.asarray(l.presence).reshape(-1).shape[0] for l in st.layers])
    color = rough = metal = None
    coat_w = np.zeros(n)
    coat_r = np.full(n, 0.01)
    for k, layer in enumerate(st.layers):
        b = layer.params.broadcast(n)
        a = np.broadcast_to(layer.presence, (n,)) if k else np.ones(n)
        if layer.mode == "coat" and k:
            coat_w = np.maximum(coat_w, a)
            coat_r = b["roughness"]
            continue
        if color is None:
            color, rough, metal = b["color"], b["roughness"], b["metallic"]
        else:
            color = a[:, None] * b["color"] + (1 - a[:, None]) * color
            rough = a * b["roughness"] + (1 - a) * rough
            metal = a * b["metallic"] + (1 - a) * metal
    return np.clip(color, 0, 1), rough, metal, coat_w, coat_r, st


def smits_to_single_layer(src, lobes=None, openpbr=None):
    """One Smits layer (a one-layer :class:`usdsmits.Stack`, N points) with the reflected look of
    the collapsed source, fitted in the Smits lobe space itself, and the dropped features.

    A one-layer Smits material has the shape of a collapsed stack with one slot per category
    (diffuse, specular, reflection), so no target model sits between the two: the collapse's two
    specular slots and two reflection slots merge into one each (:func:`usdsmits.model.layering.
    merge_lobes`: colors add, cones blend by energy), and the layer's inputs are solved from those
    lobes by inverting :func:`usdsmits.model.lobes.layer_lobes`:

    * both highlights share one Fresnel ratio C⊥/C∥ per channel (the layer's ``c_perp_s`` over
      ``fresnel_grazing_scale``): the energy-weighted one of the two lobes, with
      ``fresnel_grazing_scale`` = min(1, 1 / max ratio) where a coat made C∥ < C⊥; a metal
      (presence-weighted ``metallic`` ≥ 0.5; for a bare LobeSet, a ratio whose luminance is above
      0.25) gets ``color`` = the ratio, a dielectric ``fresnel_normal_scale`` from its luminance;
    * each highlight keeps its cosine-weighted mean color (C⊥ + (C∥ − C⊥)/21) through
      ``specular_scale``·``specular_tint`` / ``reflection_scale``·``reflection_tint`` and its cone
      through ``specular_size`` / ``reflection_size``;
    * ρ: the energy-weighted roughness at which each lobe is natural (a highlight's cone from ρ
      alone, a dielectric diffuse's ∥/⊥ split r = ρ²), so that the cheats stay near 1 and vary
      smoothly across a standin's (filtered) textures; kept in [0.2, 0.4] when both highlights carry
      energy (both lobe weights well above 0), ≥ 0.3 with the specular lobe only, ≤ 0.3 with the
      reflection lobe only, ≤ ``RHO_MAX`` (a highlight under 1% of the highlight energy is folded
      into the other); the diffuse keeps its mean color
      through ``color``·``diffuse_scale`` (a metal's diffuse takes the metal's color: dropped as
      ``diffuse_under_metal`` where it differed).

    A single-layer isotropic source without transmission and with ρ in the ranges above comes back
    exactly (to float round-off); elsewhere the cheats absorb the difference (the diffuse's ∥/⊥
    split is then the only approximation).
    Points with transmitted light go through :func:`smits_to_openpbr` and :func:`openpbr_to_smits`
    (one layer with transmission); anisotropy and tilted normals are dropped as in the other fits.
    ``lobes``: the float64 collapse of ``src`` (:func:`collapsed`), or ``src`` a :class:`FitSource`
    (:func:`prepare`); ``openpbr``: its OpenPBR fit, when the caller has both already (a bake fits
    every target from one collapse).
    """
    from usdsmits.model.layering import _expand, merge_lobes

    fs = prepare(src, lobes)
    desc, sc, P = fs.desc, fs.sc, fs.P
    ls = desc["lobeset"]
    dropped = _Dropped()
    _common_dropped(desc, sc, dropped, has_transmission=True, has_thin=True)
    z3 = np.zeros((P, 3))

    def merged(cat, slots):
        got = [_expand(ls.lobes[k], P) for k in slots if k in ls.lobes]
        if not got:
            return z3, z3, np.ones(P)
        cur = got[0]
        for nxt in got[1:]:
            cur = merge_lobes(cur, nxt, cat, P)
        cone = K.exponent_to_cone(np.sqrt(cur.p_t * cur.p_b))
        c = np.ascontiguousarray
        return (c(cur.cperp, dtype=np.float64), c(cur.cpar, dtype=np.float64),
                c(np.broadcast_to(cone, (P,)), dtype=np.float64))

    Sp, Sq, cone_s = merged("S", LY.SPECULAR)
    Rp, Rq, cone_r = merged("R", LY.REFLECTION)
    Dp, Dq = desc["D"]
    args = (_lum_weights(), float(K.DIELECTRIC_REFLECTANCE), tuple(float(x) for x in K.SPECULAR_CONE + K.REFLECTION_CONE),
            float(RHO_MAX), _metal_hint(sc, P), Sp, Sq, cone_s, Rp, Rq, cone_r, Dp, Dq)
    # ρ per point, then the layer's lobe weights and natural cones at that ρ (the model's own
    # functions), then the layer's inputs
    rho = np.empty(P)
    _nb_single_layer_rho(*args, rho)
    c = lambda a: np.ascontiguousarray(np.broadcast_to(a, (P,)), dtype=np.float64)  # noqa: E731
    color, st, rt = np.empty((P, 3)), np.empty((P, 3)), np.empty((P, 3))
    sv = np.empty((P, 9))
    flags = np.empty((P, 1), dtype=np.bool_)
    _nb_single_layer_fit(*args, c(K.reflection_weight(rho)), c(K.specular_cone_degrees(rho)),
                         c(K.reflection_cone_degrees(rho)), color, st, rt, sv, flags)
    dropped.flag("diffuse_under_metal", flags[:, 0])
    params = SmitsParams(
        color=color, roughness=sv[:, 0].copy(), metallic=sv[:, 1].copy(), diffuse_scale=sv[:, 2].copy(),
        specular_scale=sv[:, 3].copy(), reflection_scale=sv[:, 4].copy(), specular_tint=st, reflection_tint=rt,
        specular_size=sv[:, 5].copy(), reflection_size=sv[:, 6].copy(), fresnel_normal_scale=sv[:, 7].copy(),
        fresnel_grazing_scale=sv[:, 8].copy())
    out = Stack([Layer(params)], emissive_color=desc["emission"], opacity=np.clip(desc["opacity"], 0, 1))
    through = _lum(desc["trans"]) > 1e-3
    if np.any(through):
        # transmitted light: the one-layer network made from the OpenPBR fit (it has transmission)
        sel = np.flatnonzero(through)
        opbr = smits_to_openpbr(_subset_stack(fs.src, sel, P))[0] if openpbr is None else _subset_openpbr(openpbr, sel)
        t_stack, t_drop = openpbr_to_smits(opbr)
        out = _splice_layer(out, t_stack, sel, P)
        for name in t_drop:
            dropped.flag(name, through)
    return out, dropped.names()


def _subset_stack(src, sel, P):
    """The points ``sel`` of a Stack (or SmitsParams / Layer) over P points."""
    st = _stack_of(src)
    if st is None:
        raise SmitsError("smits_to_single_layer: transmitted light needs the source Stack, not a LobeSet")

    def vec(v):
        return None if v is None else np.broadcast_to(np.asarray(v, np.float64).reshape(-1, 3), (P, 3))[sel]

    layers = []
    for layer in st.layers:
        b = layer.params.broadcast(P)
        params = SmitsParams(**{k: v[sel] for k, v in b.items()})
        pres = np.asarray(layer.presence, np.float64)
        pres = pres if pres.ndim == 0 else np.broadcast_to(pres, (P,))[sel]
        layers.append(Layer(params, presence=pres, mode=layer.mode, normal=vec(layer.normal),
                            tangent=vec(layer.tangent), diffuse_normal=vec(layer.diffuse_normal)))
    em = np.broadcast_to(np.asarray(st.emissive_color, np.float64).reshape(-1, 3), (P, 3))[sel]
    op = np.asarray(st.opacity, np.float64)
    op = op if op.ndim == 0 else np.broadcast_to(op, (P,))[sel]
    return Stack(layers, emissive_color=em, opacity=op)


def _subset_openpbr(params, sel):
    """The points ``sel`` of OpenPBR ``params``."""
    from .openpbr import _SPEC

    q, n = mf.prepare_fields("OpenPBRParams", params, _SPEC)
    return params if n == 1 else OpenPBRParams(**{k: v[sel] for k, v in q.items()})


def _splice_layer(base, part, sel, P):
    """``base`` (one-layer Stack over P points) with the points ``sel`` taken from ``part``."""
    a = base.layers[0].params.broadcast(P)
    b = part.layers[0].params.broadcast(len(sel))
    kw = {}
    for k, v in a.items():
        v = np.array(np.broadcast_to(v, np.shape(v)), copy=True)
        v[sel] = b[k]
        kw[k] = v
    em = np.array(np.broadcast_to(np.asarray(base.emissive_color, np.float64).reshape(-1, 3), (P, 3)))
    em[sel] = np.broadcast_to(np.asarray(part.emissive_color, np.float64).reshape(-1, 3), (len(sel), 3))
    op = np.array(np.broadcast_to(np.asarray(base.opacity, np.float64), (P,)))
    op[sel] = np.broadcast_to(np.asarray(part.opacity, np.float64), (len(sel),))
    return Stack([Layer(SmitsParams(**kw))], emissive_color=em, opacity=op)


def copy_to_preview(src):
    """Value copy: color → diffuseColor, roughness → roughness, metallic → metallic; coat → clearcoat."""
    color, rough, metal, cw, cr, st = _copy_fields(src)
    return PreviewSurfaceParams(diffuse_color=color, roughness=rough, metallic=metal, clearcoat=cw,
                                clearcoat_roughness=cr, emissive_color=st.emissive_color)


def copy_to_openpbr(src):
    """Value copy: color → base_color, roughness → specular_roughness, metallic → base_metalness."""
    color, rough, metal, cw, cr, st = _copy_fields(src)
    return OpenPBRParams(base_color=color, specular_roughness=rough, base_metalness=metal, coat_weight=cw,
                         coat_roughness=cr)


def copy_to_standard_surface(src):
    """Value copy: color → base_color, roughness → specular_roughness, metallic → metalness."""
    color, rough, metal, cw, cr, st = _copy_fields(src)
    return StandardSurfaceParams(base_color=color, specular_roughness=rough, metalness=metal, coat=cw,
                                 coat_roughness=cr)


# ----------------------------------------------------------------------------- target → Smits


def _natural_curve(family, n=101):
    """Fitted target roughness of a neutral Smits layer's two highlights over ρ ∈ [0, 1]."""
    rho = np.linspace(0, 1, n)
    cs = K.specular_cone_degrees(rho)
    cr = K.reflection_cone_degrees(rho)
    w = K.reflection_weight(rho)
    g, k, _ = merge_lookup(family, cr, cs, w)
    return rho, np.maximum.accumulate(g)


def _lambert_split(family, g, f0, f90, metal):
    """For metal points whose target roughness ``g`` exceeds what one Smits lobe fits: the split
    into a 120° highlight (pre-gain colors A = ρ·B, B) and a Lambertian L = λ·ρ such that
    :func:`_lambert_merge` returns (g, f0, f90): (mask, ρ, B, λ), or None where no point needs it.
    The Smits layer ties the Lambertian's color to the highlight's C⊥/C∥ ratio ρ (both come from
    ``color``), hence the fixed point on ρ."""
    T = load_tables()
    cones = T["cones"]
    g_top = float(np.max(T[f"merge_{family}"][np.arange(len(cones)), np.arange(len(cones)), -1, 0]))
    on = metal & (g > g_top + 1e-6)
    if not np.any(on):
        return None
    P = g.shape[0]
    lt = T[f"lambert_{family}"][-1]  # (shares, 3) at the largest cone
    ls = T["lambert_shares"]
    # g(share) decreases with the share: invert the piecewise-linear lookup exactly
    s_need = np.interp(-np.minimum(g, lt[0, 0]), -lt[:, 0], ls)

    def split(lmb, f0p, f90p):
        rho = np.clip(f0p / f90p, 0, 1)
        for _ in range(12):
            A = np.maximum(f0p - lmb[:, None] * rho, 0.0)
            B = np.maximum(f90p - lmb[:, None] * rho, 1e-9)
            rho = np.clip(A / B, 0, 1)
        return A, B, rho

    def share(lmb, f0p, f90p):
        A, B, rho = split(lmb, f0p, f90p)
        eh = _lum(A * (1 - _ET) + B * _ET)
        el = lmb * _lum(rho)
        return eh / np.maximum(eh + el, 1e-12)

    # a Lambertian beyond the darkest channel of the highlight cannot be carried (its color is
    # the highlight's ratio): there the share stops short and the fitted roughness with it; the
    # gain is then that of the share reached, so the colors still come back
    s_cur = s_need
    for _ in range(3):
        _, k2, _ = lambert_lookup(family, np.full(P, cones[-1]), s_cur)
        k2 = np.maximum(k2, 1e-9)[:, None]
        f0p, f90p = np.clip(f0, 1e-6, None) / k2, np.clip(f90, 1e-6, None) / k2
        hi = 0.97 * (f0p / np.maximum(np.clip(f0p / f90p, 1e-6, 1), 1e-6)).min(1)
        a = np.zeros(P)
        b = hi.copy()
        for _ in range(40):
            mid = 0.5 * (a + b)
            big = share(mid, f0p, f90p) > s_need  # too much highlight: more Lambertian
            a = np.where(big, mid, a)
            b = np.where(big, b, mid)
        lmb = np.where(on, 0.5 * (a + b), 0.0)
        s_cur = np.where(on, share(lmb, f0p, f90p), 1.0)
    A, B, rho = split(lmb, f0p, f90p)
    if family in ("storm", "ggx"):
        # UsdPreviewSurface's metallic workflow keeps only the average of the merged F0 and F90
        # (diffuseColor = F0·(1 − 1/21) + F90/21): with a highlight that has no grazing part
        # (fresnelGrazingScale 0) the Lambertian can take the highlight's own color, and every
        # share is reachable
        avg = f0 * (1 - _ET) + f90 * _ET
        s_need = np.maximum(s_need, 0.01)  # a trace of highlight keeps the point metal-like
        _, k2, _ = lambert_lookup(family, np.full(P, cones[-1]), s_need)
        k2 = np.maximum(k2, 1e-9)[:, None]
        A = s_need[:, None] * avg / (k2 * (1 - _ET))
        Lc = (1 - s_need)[:, None] * avg / k2
        cmax = np.maximum(avg.max(1, keepdims=True), 1e-9)
        col = np.clip(avg / cmax, 1e-6, 1)
        g_got = np.interp(-s_need, -ls[::-1], lt[::-1, 0])
        e = _energy_ratio(g, np.where(on, g_got, g))
        # pre-gain highlight C⊥ = tint·color (C∥ = 0), Lambertian = λ·color
        return on, col, A / col * e[:, None], _lum(Lc) / np.maximum(_lum(col), 1e-9) * e, np.zeros(P)
    # where the share stops short, the lobe comes back smoother: keep its energy
    g_got = np.interp(-np.clip(s_cur, 0, 1), -ls[::-1], lt[::-1, 0])
    e = _energy_ratio(g, np.where(on, g_got, g))
    return on, rho, B * e[:, None], lmb * e, np.ones(P)


def _energy_ratio(g, g_got):
    """Cosine-weighted albedo of a white GGX lobe of roughness ``g`` over that of ``g_got``: the
    factor that keeps the highlight's energy where a fit can only return the smoother ``g_got``."""
    return mf.ggx_albedo_avg(np.clip(g, 0, 1)) / np.maximum(mf.ggx_albedo_avg(np.clip(g_got, 0, 1)), 1e-6)


def _smits_layer(family, g, f0, f90, diffuse_target, tmu_fn, coat=None):
    """One Smits layer whose forward fit returns (g, F0, F90, diffuse) — see :func:`preview_to_smits`.

    ``g``: target base roughness; ``f0``/``f90``: target base Fresnel colors (P, 3);
    ``diffuse_target``: the target diffuse color the forward map should return; ``tmu_fn(F0)``:
    the target diffuse shape t(μo) on the GL nodes for the forward diffuse map (None: Preview's
    table constants); ``coat``: optional (gc, cw, cf0_ratio) for a second, sharp white lobe.
    """
    P = g.shape[0]
    # a Smits layer has C⊥ = color·C∥ with color ≤ 1, so F90 ≥ F0; a target darker at grazing than
    # at normal incidence (an OpenPBR metal whose F82 tint drops below F0) gets the flat pair with
    # the same cosine-weighted mean, F0 + (F90 − F0)/21
    # (a metal whose highlight keeps the 120° cone keeps the drop instead: C∥ = fresnel_grazing_scale
    # below C⊥ = color, see below)
    T_ = load_tables()
    nc_ = len(T_["cones"])
    g_top = float(np.max(T_[f"merge_{family}"][np.arange(nc_), np.arange(nc_), -1, 0]))
    metal0 = _lum(f0 / np.maximum(f90, 1e-9)) > 0.25
    lo = (f90 < f0) & ~(metal0 & (g <= g_top))[:, None]
    if np.any(lo):
        flat = f0 + (f90 - f0) * _ET
        f0, f90 = np.where(lo, flat, f0), np.where(lo, flat, f90)
    # dielectrics rougher than a 120° Smits cone fits come back at that cone's roughness: keep the
    # highlight's energy (metals go through _lambert_split below)
    ratio0 = f0 / np.maximum(f90, 1e-9)
    diel_hi = (_lum(ratio0) <= 0.25) & (g > g_top)
    e = np.where(diel_hi, _energy_ratio(g, np.minimum(g, g_top)), 1.0)
    f0, f90 = f0 * e[:, None], f90 * e[:, None]
    rho_tab, g_tab = _natural_curve(family)
    rho = np.interp(g, g_tab + np.arange(len(g_tab)) * 1e-9, rho_tab)
    # the natural curve ends near 0.53 at ρ = 1, where r = ρ² = 1 leaves no highlight energy at all
    # ((1 − r) factors): rougher targets keep ρ ≤ RHO_MAX and get their cone from the size cheats
    rho = np.minimum(rho, RHO_MAX)
    has_coat = coat is not None and np.any(coat[1] > 0)
    if has_coat:
        rho = np.where(coat[1] > 0, np.clip(rho, 0.15, 0.45), rho)
    r = rho * rho
    w = K.reflection_weight(rho)
    cone = cone_for_roughness(family, g)
    _, kb = single_lookup(family, cone)
    use_refl = (w >= 0.5)
    if has_coat:
        use_refl = np.where(coat[1] > 0, False, use_refl)
    size_s = cone / K.specular_cone_degrees(rho)
    size_r = cone / K.reflection_cone_degrees(rho)
    # Fresnel: C⊥s/C∥s from the ratio, tint carries the color of F90
    ratio = f0 / np.maximum(f90, 1e-9)
    metal = _lum(ratio) > 0.25
    # a metal darker at grazing than at normal incidence (ratio > 1 in some channel): C⊥ = tint·color,
    # C∥ = tint·fresnel_grazing_scale with the scale = 1 / max ratio, so that color ≤ 1
    # (F90 floored at 10⁻³·F0 so that F90 → 0 has a limit)
    f90m = np.maximum(f90, 1e-3 * f0)
    ratio_m = f0 / np.maximum(f90m, 1e-12)
    fgs_lo = np.where(metal, np.clip(1.0 / np.maximum(ratio_m.max(1), 1e-12), 0.0, 1.0), 1.0)
    ratio = np.where(metal[:, None] & (fgs_lo < 1)[:, None], ratio_m, ratio)
    tint = np.clip(np.where(metal[:, None], f90m, f90), 0, None) / fgs_lo[:, None]
    fns = np.clip(_lum(ratio), 0, None) / K.DIELECTRIC_REFLECTANCE
    color_metal = np.clip(ratio * fgs_lo[:, None], 0, 1)
    share_s = np.where(use_refl, 0.0, 1.0)
    lobe_w = (1 - r) * np.where(use_refl, w, 1 - w)
    scale = 1.0 / np.maximum(lobe_w * kb, 1e-9)
    spec_scale = np.where(use_refl, 0.0, scale)
    refl_scale = np.where(use_refl, scale, 0.0)
    refl_size = np.where(use_refl, size_r, 1.0)
    refl_tint = tint.copy()
    if has_coat:
        gc, cw, cratio = coat
        ccone = cone_for_roughness(family, gc)
        _, kc = single_lookup(family, ccone)
        on = cw > 0
        refl_size = np.where(on, ccone / K.reflection_cone_degrees(rho), refl_size)
        # coat lobe colors: C⊥ = wR·rs·rt·C⊥s, C∥ = wR·rs·rt·fgs; the ratio is shared with the base
        cr_scale = cw / np.maximum((1 - r) * w * kc, 1e-9)
        refl_scale = np.where(on, cr_scale, refl_scale)
        refl_tint = np.where(on[:, None], np.ones((P, 3)), refl_tint)
        # a metal layer shares its metal ratio (color) with the coat lobe, so the coat cannot keep
        # its dielectric Fresnel curve: it gets the coat's cosine-weighted mean reflectance
        # F0c + (1 − F0c)/21 instead (the tint divides the layer's own Schlick mean back out)
        cf0 = np.full(P, 0.04) if cratio is None else np.broadcast_to(np.asarray(cratio, np.float64), (P,))
        mean_c = cf0 + (1 - cf0) * _ET
        metal_mean = color_metal * (1 - _ET) + fgs_lo[:, None] * _ET
        refl_tint = np.where((on & metal)[:, None], mean_c[:, None] / np.maximum(metal_mean, 1e-6), refl_tint)
    # diffuse: Smits (C⊥d, C∥d) = ds·color·((1−r)(1−C⊥d)², r); the forward map returns a⊥C⊥ + a∥C∥ (/ norm)
    c_perp_d = np.where(metal, 1.0, np.clip(K.DIELECTRIC_REFLECTANCE * fns, 0, 1))
    color = np.where(metal[:, None], color_metal, np.clip(diffuse_target, 0, None))
    basis = ((1 - r) * (1 - c_perp_d) ** 2, r)
    a1, a2, norm = tmu_fn(np.clip(f0, 0, 1))
    denom = a1 * basis[0][:, None] + a2 * basis[1][:, None]
    want = diffuse_target * norm
    got = color * denom
    ds = np.where(_lum(got) > 1e-9, _lum(want) / np.maximum(_lum(got), 1e-12), 0.0)
    # metals rougher than a 120° Smits cone fits: the highlight at 120° plus the layer's Lambertian
    # r part, which the forward fit merges back into the target lobe (see _lambert_merge)
    lam = _lambert_split(family, g, f0, f90, metal)
    fgs = fgs_lo
    if lam is not None:
        on, rho_l, tint_l, ds_l, fgs_l = lam
        fgs = np.where(on, fgs_l, fgs_lo)
        color = np.where(on[:, None], rho_l, color)
        tint = np.where(on[:, None], tint_l * kb[:, None], tint)
        refl_tint = np.where(on[:, None], tint, refl_tint)
        ds = np.where(on, ds_l / np.maximum(r, 1e-9), ds)
    params = SmitsParams(
        color=color, roughness=rho, metallic=metal.astype(np.float64), diffuse_scale=ds,
        specular_scale=spec_scale, reflection_scale=refl_scale, specular_tint=np.clip(tint, 0, None),
        reflection_tint=np.clip(refl_tint, 0, None), specular_size=np.where(use_refl, 1.0, size_s),
        reflection_size=refl_size, fresnel_normal_scale=np.where(metal, 1.0, fns), fresnel_grazing_scale=fgs)
    return params, metal


def preview_to_smits(params, exact=True):
    """A one-layer Smits :class:`usdsmits.Stack` (N points) whose fit back to UsdPreviewSurface
    returns ``params``, and the dropped features.

    The base specular becomes one Smits highlight (specular or reflection lobe, whichever the
    roughness naturally favours; the other is scaled to 0) with its cone from the inverse of the
    single-lobe table, the clearcoat the reflection lobe of the same layer (roughness kept in
    [0.15, 0.45] so both lobes exist), the diffuse the diffuse lobe with ``diffuse_scale`` making the
    forward linear map exact. Intermediate metallic values (0 < m < 1) are approximated by the
    Smits layer's own metallic blend.
    """
    if not isinstance(params, PreviewSurfaceParams):
        raise SmitsError(f"params: expected PreviewSurfaceParams, got {type(params).__name__}")
    family = "storm" if exact else "ggx"
    P = params.n_points
    p = params.broadcast(P)
    dc = np.asarray(p["diffuse_color"], dtype=np.float64)
    m = np.asarray(p["metallic"], dtype=np.float64)
    spec_wf = np.asarray(p["use_specular_workflow"], dtype=bool)
    R = (1 - p["ior"]) / (1 + p["ior"])
    R2 = (R * R)[:, None]
    sc = 1 + (dc - 1) * m[:, None]
    f0 = np.where(spec_wf[:, None], p["specular_color"], R2 * sc + (sc - R2 * sc) * m[:, None])
    f90 = np.where(spec_wf[:, None], 1.0, sc)
    diffuse = np.where(spec_wf[:, None], dc, dc * (1 - m[:, None]))
    T = load_tables()
    a1, a2 = T[f"preview_diffuse_{family}"]

    def tmu(f0c):
        return a1, a2, np.maximum(1 - f0c, 0.01)

    coat = (np.asarray(p["clearcoat_roughness"], np.float64), np.asarray(p["clearcoat"], np.float64), None)
    layer, metal = _smits_layer(family, np.asarray(p["roughness"], np.float64), f0, f90, diffuse, tmu, coat)
    dropped = set()
    if np.any((m > 0.01) & (m < 0.99) & ~spec_wf):
        dropped.add("metallic_blend")
    if np.any((np.asarray(p["clearcoat"]) > 0) & metal):
        dropped.add("clearcoat_fresnel")
    if np.any(np.asarray(p["occlusion"]) < 1):
        dropped.add("occlusion")
    opacity = np.asarray(p["opacity"], np.float64)
    stack = Stack([Layer(layer)], emissive_color=p["emissive_color"], opacity=opacity,
                  opacity_threshold=float(np.max(p["opacity_threshold"])))
    return stack, sorted(dropped)


#: Presence of the coat-highlight layer of :func:`_coat_pair` (the base's lobes are scaled by
#: 1/(1 − α), the coat's by 1/α, so ``over`` returns both exactly).
COAT_PAIR_ALPHA = 0.5


def _coat_pair(family, base, coat):
    """A coated OpenPBR / Standard Surface material as two Smits layers: ``[base, top]`` with the
    top ``over`` at presence α, so that the collapse is (1 − α)·base + α·top lobe by lobe.

    A Smits layer's two highlights share one Fresnel ratio C⊥/C∥, but a coat's reflection has the
    coat's dielectric Fresnel curve while the base highlight has the base's (a dielectric under a
    coat of about the same IOR reflects almost nothing at normal incidence; a metal reflects its
    color). The base layer (highlight in the specular slot, see :func:`_smits_layer`) loses its
    coat lobe; the top layer holds only that lobe, in its reflection slot, with the coat's ratio
    (metallic as the base so the stack's metallic share and transmission read the same, its
    color the coat's F0 so that C⊥ = F0 either way, no diffuse, no transmitted lobes). Scales are
    divided by the presences so nothing else changes; the forward fit then finds the coat lobe
    (sharp, white) with its own Fresnel curve.
    """
    gc, cw, cratio = coat
    P = base.n_points
    a = COAT_PAIR_ALPHA
    b = base.broadcast(P)
    on = np.broadcast_to(np.asarray(cw, np.float64), (P,)) > 0
    cf0 = np.full(P, 0.04) if cratio is None else np.broadcast_to(np.asarray(cratio, np.float64), (P,))
    cf0 = np.clip(cf0, 1e-4, 0.9)
    # the top's roughness puts its sharp lobe in the reflection slot (w ≥ ½) and its size cheat
    # gives the coat's cone
    rho = np.full(P, 0.15)
    r = rho * rho
    w = K.reflection_weight(rho)
    ccone = cone_for_roughness(family, np.broadcast_to(np.asarray(gc, np.float64), (P,)))
    _, kc = single_lookup(family, ccone)
    scale = np.where(on, np.broadcast_to(cw, (P,)) / np.maximum((1 - r) * w * kc, 1e-9), 0.0) / a
    top = SmitsParams(
        color=np.repeat(cf0[:, None], 3, axis=1), roughness=rho, metallic=b["metallic"],
        diffuse_scale=0.0, specular_scale=0.0, reflection_scale=scale, reflection_tint=(1.0, 1.0, 1.0),
        reflection_size=ccone / K.reflection_cone_degrees(rho), fresnel_normal_scale=cf0 / K.DIELECTRIC_REFLECTANCE,
        fresnel_grazing_scale=1.0, transmission=b["transmission"], transmission_color=b["transmission_color"],
        thin=b["thin"], diffuse_transmission_scale=0.0, specular_transmission_scale=0.0, refraction_scale=0.0)
    k = 1.0 / (1 - a)
    base = base.replace(
        diffuse_scale=b["diffuse_scale"] * k, specular_scale=b["specular_scale"] * k,
        reflection_scale=np.where(on, 0.0, b["reflection_scale"] * k),
        diffuse_transmission_scale=b["diffuse_transmission_scale"] * k,
        specular_transmission_scale=b["specular_transmission_scale"] * k, refraction_scale=b["refraction_scale"] * k)
    return [Layer(base), Layer(top, presence=a, mode="over")]


def _mx_to_smits(q, family, tmu_fn, coat, dropped, emission, opacity, transmission=None):
    layer, metal = _smits_layer(family, q["g"], q["f0"], q["f90"], q["diffuse"], tmu_fn, coat)
    if transmission is not None:
        t, tcol, thin = transmission
        t = np.where(metal, 0.0, np.clip(t, 0, 1))
        ds = layer.diffuse_scale / np.maximum(1 - t, 1e-3)
        layer = layer.replace(transmission=t, transmission_color=tcol, thin=thin, diffuse_scale=np.where(t < 0.999, ds, 0))
    layers = [Layer(layer)]
    if coat is not None and np.any(np.asarray(coat[1]) > 0):
        layers = _coat_pair(family, layer, coat)
    stack = Stack(layers, emissive_color=emission, opacity=opacity)
    return stack, sorted(dropped)


#: fixed-point steps of openpbr_to_smits against the forward fit's albedo refit
INVERSE_STEPS = 3


def openpbr_to_smits(params):
    """A one-layer Smits Stack (N points) for OpenPBR ``params`` (inverse of :func:`smits_to_openpbr`
    for the parameters that function produces), and the dropped features.

    The closed-form inverse (:func:`_openpbr_to_smits_closed`) undoes the forward fit's closed
    form; the forward fit then refits uncoated metallic points' colors to the Smits albedo
    (:func:`_nb_mx_fit`), which that inverse does not undo. So where the refit applies, the inverse
    takes ``INVERSE_STEPS`` fixed-point steps: the OpenPBR inputs given to the closed form are
    moved by what the forward fit of the current Smits result misses (base color, specular color,
    weight and IOR, within their ranges), so that the forward fit gives the OpenPBR parameters back."""
    if not isinstance(params, OpenPBRParams):
        raise SmitsError(f"params: expected OpenPBRParams, got {type(params).__name__}")
    from .openpbr import _derived

    st, dropped = _openpbr_to_smits_closed(params)
    qd, P = _derived(params)
    refit = (qd["base_metalness"] > 1e-9) & (qd["coat_weight"] <= 0)
    if not np.any(refit) or INVERSE_STEPS <= 0:
        return st, dropped
    import dataclasses

    names = ("base_color", "specular_color", "specular_weight", "specular_ior")
    want = {k: np.array(qd[k], dtype=np.float64) for k in names}
    lo = dict(base_color=0.0, specular_color=0.0, specular_weight=0.0, specular_ior=1.0001)
    hi = dict(base_color=1.0, specular_color=1.0, specular_weight=None, specular_ior=None)

    def forward(cur):
        kw = {f.name: getattr(params, f.name) for f in dataclasses.fields(params) if f.init}
        kw.update(cur)
        s_, _ = _openpbr_to_smits_closed(OpenPBRParams(**kw))
        back, _ = smits_to_openpbr(s_)
        got = {k: np.broadcast_to(np.asarray(getattr(back, k), dtype=np.float64), want[k].shape) for k in names}
        miss = sum(np.abs(want[k] - got[k]).reshape(P, -1).max(1) for k in names)
        return s_, got, miss

    # per point, a step is kept only where it brings the forward fit nearer the given parameters
    best = {k: v.copy() for k, v in want.items()}
    _, got, miss = forward(best)
    for _ in range(INVERSE_STEPS):
        trial = {k: np.clip(best[k] + (want[k] - got[k]), lo[k], hi[k]) for k in names}
        _, got_t, miss_t = forward(trial)
        keep = refit & (miss_t < miss)
        for k in names:
            sel = keep[:, None] if best[k].ndim == 2 else keep
            best[k] = np.where(sel, trial[k], best[k])
            got[k] = np.where(sel, got_t[k], got[k])
        miss = np.where(keep, miss_t, miss)
    kw = {f.name: getattr(params, f.name) for f in dataclasses.fields(params) if f.init}
    kw.update(best)
    st, _ = _openpbr_to_smits_closed(OpenPBRParams(**kw))
    return st, dropped


def _openpbr_to_smits_closed(params):
    """The closed-form inverse of :func:`smits_to_openpbr` (without its albedo refit)."""
    from .openpbr import _derived

    qd, P = _derived(params)
    metal = qd["base_metalness"]
    bc = qd["base_weight"][:, None] * qd["base_color"]
    cw = qd["coat_weight"]
    # the coat's average transmission, as the forward fit divides it out
    Ec = mf.diel_albedo_nodes(_GLMU, np.broadcast_to(qd["coat_roughness"], (P,)), qd["coat_ior"])
    coat_t = 1 - cw[:, None] * Ec
    f0_d = mf.ior_to_f0(qd["eta"])
    is_metal = metal >= 0.5
    sw = qd["specular_weight"]
    f0 = np.where(is_metal[:, None], bc * sw[:, None], (qd["specular_color"] * f0_d[:, None]))
    # metal: the Schlick pair (F0, F90) that agrees with the F82-tint curve at μ = 1 and μ̄ = 1/7
    tb = (6.0 / 7.0) ** 5
    f82 = sw[:, None] * qd["specular_color"] * (bc + (1 - bc) * tb)
    f90_m = np.maximum(f0 + (f82 - f0) / tb, 0.0)
    f90 = np.where(is_metal[:, None], f90_m, qd["specular_color"])
    msk = np.where(is_metal[:, None], _ms_scale(f0, f90, qd["r_spec"], forward=False), 1.0)
    f0, f90 = f0 * msk, f90 * msk
    f0, f90 = _through_coat(f0, f90, _coat_pair_moments(coat_t, cw, qd["coat_roughness"], qd["coat_ior"]))
    rough = qd["r_spec"]
    E = mf.diel_albedo_nodes(_GLMU, np.broadcast_to(rough, (P,)), np.where(is_metal, 1.5, qd["eta"]))
    tm = (1 - E) * coat_t

    def tmu(_f0):
        a1, a2 = _diffuse_coeffs(tm)
        return a1[:, None], a2[:, None], 1.0

    diffuse = np.where(is_metal[:, None], 0.0, bc * (1 - metal)[:, None] * (1 - qd["transmission_weight"])[:, None])
    dropped = set()
    if np.any((metal > 0.01) & (metal < 0.99)):
        dropped.add("metallic_blend")
    if np.any(qd["base_diffuse_roughness"] > 0):
        dropped.add("base_diffuse_roughness")
    if np.any((cw > 0) & (qd["coat_darkening"] > 0)):
        dropped.add("coat_darkening")
    if np.any(np.abs(qd["coat_color"] - 1) > 1e-3):
        dropped.add("coat_tint")
    coat = (qd["coat_roughness"], cw * 1.0, mf.ior_to_f0(qd["coat_ior"]))
    qq = dict(g=np.clip(rough, 0, 1), f0=f0, f90=f90, diffuse=diffuse)
    return _mx_to_smits(qq, "mx", tmu, coat, dropped, qd["emission_luminance"][:, None] * qd["emission_color"],
                        qd["geometry_opacity"],
                        (qd["transmission_weight"], np.maximum(qd["transmission_color"], 0), qd["thin"] > 0))


def standard_surface_to_smits(params):
    """A one-layer Smits Stack (N points) for Standard Surface ``params``, and the dropped features."""
    if not isinstance(params, StandardSurfaceParams):
        raise SmitsError(f"params: expected StandardSurfaceParams, got {type(params).__name__}")
    from .standard_surface import _derived

    qd, P = _derived(params)
    metal = qd["metalness"]
    bc = qd["base"][:, None] * qd["base_color"]
    cw = qd["coat"]
    Ec = mf.diel_albedo_nodes(_GLMU, np.broadcast_to(qd["coat_roughness"], (P,)), qd["coat_IOR"])
    coat_t = 1 - cw[:, None] * Ec
    is_metal = metal >= 0.5
    f0_d = mf.ior_to_f0(qd["eta"])
    sw = qd["specular"]
    f0 = np.where(is_metal[:, None], bc, sw[:, None] * qd["specular_color"] * f0_d[:, None])
    f90 = np.where(is_metal[:, None], sw[:, None] * qd["specular_color"], sw[:, None] * qd["specular_color"])
    msk = np.where(is_metal[:, None], _ms_scale(f0, f90, qd["r_main"], forward=False), 1.0)
    f0, f90 = f0 * msk, f90 * msk
    f0, f90 = _through_coat(f0, f90, _coat_pair_moments(coat_t, cw, qd["coat_roughness"], qd["coat_IOR"]))
    rough = qd["r_main"]
    E = mf.diel_albedo_nodes(_GLMU, np.broadcast_to(rough, (P,)), qd["eta"])
    tm = (1 - sw[:, None] * E) * coat_t

    def tmu(_f0):
        a1, a2 = _diffuse_coeffs(tm)
        return a1[:, None], a2[:, None], 1.0

    diffuse = np.where(is_metal[:, None], 0.0, bc * (1 - qd["transmission"])[:, None])
    dropped = set()
    if np.any((metal > 0.01) & (metal < 0.99)):
        dropped.add("metallic_blend")
    if np.any(qd["diffuse_roughness"] > 0):
        dropped.add("diffuse_roughness")
    if np.any(qd["coat_affect_color"] > 0) or np.any(np.abs(qd["coat_color"] - 1) > 1e-3):
        dropped.add("coat_tint")
    coat = (qd["coat_roughness"], cw * 1.0, mf.ior_to_f0(qd["coat_IOR"]))
    qq = dict(g=np.clip(rough, 0, 1), f0=f0, f90=f90, diffuse=diffuse)
    return _mx_to_smits(qq, "mx", tmu, coat, dropped, qd["emission"][:, None] * qd["emission_color"],
                        np.clip(qd["opacity"] @ np.array([0.2126, 0.7152, 0.0722]), 0, 1),
                        (qd["transmission"], np.maximum(qd["transmission_color"], 0), qd["thin"] > 0))


# ----------------------------------------------------------------------------- MaterialX → UsdPreviewSurface

#: coordinate-search rounds of :func:`mx_to_preview` (steps halve each round)
MX_PREVIEW_ROUNDS = 8


def _mx_direct_preview(params):
    """UsdPreviewSurface by parameter mapping (what MaterialX's translation graphs do): base color ×
    weight → diffuseColor, metalness, roughness, IOR, coat → clearcoat, emission, opacity."""
    if isinstance(params, StandardSurfaceParams):
        from .standard_surface import _derived

        q, n = _derived(params)
        return PreviewSurfaceParams(
            diffuse_color=q["base"][:, None] * q["base_color"], metallic=q["metalness"],
            roughness=q["specular_roughness"], ior=np.maximum(q["specular_IOR"], 1.0),
            clearcoat=q["coat"] * q["coat_color"].mean(1), clearcoat_roughness=q["coat_roughness"],
            emissive_color=q["emission"][:, None] * q["emission_color"], opacity=q["opacity"].mean(1))
    from .openpbr import _derived

    q, n = _derived(params)
    return PreviewSurfaceParams(
        diffuse_color=q["base_weight"][:, None] * q["base_color"], metallic=q["base_metalness"],
        roughness=q["specular_roughness"], ior=np.maximum(q["specular_ior"], 1.0),
        clearcoat=q["coat_weight"], clearcoat_roughness=q["coat_roughness"],
        emissive_color=q["emission_luminance"][:, None] * q["emission_color"], opacity=q["geometry_opacity"])


def _preview_points(p, n):
    """Every init field of PreviewSurfaceParams ``p`` broadcast to ``n`` points (float copies)."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(p):
        if not f.init:
            continue
        v = getattr(p, f.name)
        if isinstance(v, str):
            out[f.name] = v
            continue
        a = np.asarray(v, dtype=np.float64)
        shape = (n, 3) if _color_field(p, f) else (n,)
        out[f.name] = np.array(np.broadcast_to(a.reshape(-1, 3)[:1] if a.size == 3 and shape[1:] == (3,) and a.ndim < 2
                                               else a, shape))
    return out


def mx_to_preview(params, exact=True):
    """UsdPreviewSurface for OpenPBR / Standard Surface ``params`` (N points) fitted against the
    source model itself: ``(PreviewSurfaceParams, dropped, route)``.

    Two candidates per point, each measured against the source (:func:`conversion_errors_batch`,
    BSDF relative L1): the Smits route (``standard_surface_to_smits`` / ``openpbr_to_smits``, then
    :func:`smits_to_preview`) and the direct parameter mapping MaterialX's translation graphs use
    (:func:`_mx_direct_preview`). The better one is then refined per point by a coordinate search on
    the diffuse color's scale and the roughness (``MX_PREVIEW_ROUNDS`` rounds, steps halving from
    0.08), which minimises the same L1 against the source; a step is kept only where it lowers it.
    ``route``: (N,) ``"smits"`` or ``"direct"``, the candidate each point started from. (The
    Smits route carries what the tables fit, the direct one what the source's dielectric and
    Storm's share: Fresnel from the IOR and the diffuse under it; on plastics the latter is
    closer, on metals and coats the former.)"""
    if isinstance(params, StandardSurfaceParams):
        stack, dropped = standard_surface_to_smits(params)
    elif isinstance(params, OpenPBRParams):
        stack, dropped = openpbr_to_smits(params)
    else:
        raise SmitsError(f"params: expected OpenPBRParams or StandardSurfaceParams, got {type(params).__name__}")
    via, d2 = smits_to_preview(stack, exact=exact)
    dropped = sorted(set(dropped) | set(d2))
    src = BatchValues(params, exact=exact)
    n = src.n

    def l1(p):
        return conversion_errors_batch(src, p, exact=exact, render=False)["bsdf_rel_l1"]

    a, b = _preview_points(via, n), _preview_points(_mx_direct_preview(params), n)
    ea, eb = l1(PreviewSurfaceParams(**a)), l1(PreviewSurfaceParams(**b))
    direct = eb < ea
    cur = {k: (v if isinstance(v, str) else np.where(direct[:, None] if np.ndim(v) == 2 else direct, b[k], v))
           for k, v in a.items()}
    best = np.where(direct, eb, ea)
    base_dc = cur["diffuse_color"].copy()
    scale = np.ones(n)
    step = 0.08
    for _ in range(MX_PREVIEW_ROUNDS):
        for field in ("scale", "roughness"):
            for sgn in (1.0, -1.0):
                trial = dict(cur)
                if field == "scale":
                    s_try = np.maximum(scale * (1.0 + sgn * step), 0.0)
                    trial["diffuse_color"] = np.clip(base_dc * s_try[:, None], 0.0, 1.0)
                else:
                    trial["roughness"] = np.clip(cur["roughness"] + sgn * step * 0.5, 0.0, 1.0)
                e = l1(PreviewSurfaceParams(**trial))
                ok = e < best
                if not np.any(ok):
                    continue
                best = np.where(ok, e, best)
                if field == "scale":
                    scale = np.where(ok, s_try, scale)
                    cur["diffuse_color"] = np.where(ok[:, None], trial["diffuse_color"], cur["diffuse_color"])
                else:
                    cur["roughness"] = np.where(ok, trial["roughness"], cur["roughness"])
        step *= 0.5
    return PreviewSurfaceParams(**cur), dropped, np.where(direct, "direct", "smits")
