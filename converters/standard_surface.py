"""CPU model of Autodesk Standard Surface 1.0.1 as MaterialX defines it.

Follows ``ND_standard_surface_surfaceshader`` (version 1.0.1, the default:
base = 1.0, base_color = 0.8) and its graph ``NG_standard_surface_surfaceshader_100``
in MaterialX 1.39's ``libraries/bxdf/standard_surface.mtlx``:

- main roughness r = mix(specular_roughness, 1, coat_affect_roughness·coat·coat_roughness);
  transmission roughness = mix(clamp(specular_roughness + transmission_extra_roughness), 1, same);
- diffuse: ``oren_nayar_diffuse_bsdf`` (qualitative Oren–Nayar, σ = diffuse_roughness,
  Lambert at 0), weight ``base``, color max(base_color, 0)^(1 + coat·coat_affect_color);
- transmission: mix(diffuse, GGX refraction tinted by transmission_color, transmission);
  thin_walled: straight through (the reflection lobe mirrored through the surface);
- specular: GGX dielectric reflection, weight ``specular``, tint specular_color, IOR
  specular_IOR, layered over the above by albedo scaling 1 − specular·E_spec(ωo);
- metal: GGX conductor with Gulbrandsen's artistic IOR (reflectivity = base·base_color,
  edge color = specular·specular_color) plus Kulla–Conty multiple scattering;
  mix(dielectric stack, metal, metalness);
- coat: GGX dielectric reflection (coat_IOR, coat_roughness), weight ``coat``, over
  everything × mix(1, coat_color, coat) × (1 − coat·E_coat(ωo));
- emission: emission·emission_color, under the coat
  mix(1, coat_color·(1 − F0_c)(1 − (1 − μ)⁵), coat) (the graph's generalized Schlick EDF);
- opacity (color3): coverage, per channel (``opacity_mode="color"``, the Autodesk
  spec) or by its luminance as MaterialX's ``surface`` node does (``"luminance"``,
  ACEScg luma coefficients, MaterialX's default).

Approximations: the dielectric lobes (specular, coat, transmission) are single
scattering — MaterialX's GGX energy compensation factor on dielectric_bsdf is
omitted (it is < 1.5 % at roughness ≤ 0.5); the metal's multiple scattering is
Kulla–Conty instead of MaterialX's Turquin-style compensation factor; the
albedo tables are those of microfacet.py. As in MaterialX, transmission carries no
Fresnel of its own: it is the Walter lobe with F = 0, scaled by the specular
layer's 1 − specular·E_spec(ωo). Transmission uses the energy convention.

``layering="spec"`` (default) scales a lower layer by 1 − w·E(ωo) as MaterialX does
(not reciprocal); ``layering="reciprocal"`` uses min(1 − w·E(ωo), 1 − w·E(ωi)) for
the reflected lobes (reciprocal, still energy conserving).

Not modelled (a nonzero value raises): specular_anisotropy, coat_anisotropy,
subsurface, sheen, thin_film_thickness, transmission_depth. Other inputs the
graph has (rotations, transmission scatter/dispersion, subsurface color/radius,
coat normal) are not fields. Normal +z, directions away from the surface; views
from below give zero unless thin_walled (two-sided).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import microfacet as mf
from .microfacet import SmitsError
from .microfacet import color_default as _c

__all__ = ["StandardSurfaceParams", "eval_standard_surface", "standard_surface_albedo",
           "emission_standard_surface"]

_LUMA = np.array([0.2722287, 0.6740818, 0.0536895])   # MaterialX luminance default (ACEScg)


@dataclass
class StandardSurfaceParams:
    """standard_surface inputs (spec names, MaterialX 1.0.1 defaults); scalars or arrays over N points."""

    base: Any = 1.0
    base_color: Any = _c(0.8, 0.8, 0.8)
    diffuse_roughness: Any = 0.0
    metalness: Any = 0.0
    specular: Any = 1.0
    specular_color: Any = _c(1.0, 1.0, 1.0)
    specular_roughness: Any = 0.2
    specular_IOR: Any = 1.5
    specular_anisotropy: Any = 0.0
    transmission: Any = 0.0
    transmission_color: Any = _c(1.0, 1.0, 1.0)
    transmission_depth: Any = 0.0
    transmission_extra_roughness: Any = 0.0
    subsurface: Any = 0.0
    sheen: Any = 0.0
    coat: Any = 0.0
    coat_color: Any = _c(1.0, 1.0, 1.0)
    coat_roughness: Any = 0.1
    coat_anisotropy: Any = 0.0
    coat_IOR: Any = 1.5
    coat_affect_color: Any = 0.0
    coat_affect_roughness: Any = 0.0
    thin_film_thickness: Any = 0.0
    emission: Any = 0.0
    emission_color: Any = _c(1.0, 1.0, 1.0)
    opacity: Any = _c(1.0, 1.0, 1.0)
    thin_walled: Any = False


_SPEC = {
    "base": ("float", 0.0, 1.0),
    "base_color": ("color", 0.0, 1.0),
    "diffuse_roughness": ("float", 0.0, 1.0),
    "metalness": ("float", 0.0, 1.0),
    "specular": ("float", 0.0, 1.0),
    "specular_color": ("color", 0.0, 1.0),
    "specular_roughness": ("float", 0.0, 1.0),
    "specular_IOR": ("float", 1e-3, None),
    "specular_anisotropy": ("float", 0.0, 1.0),
    "transmission": ("float", 0.0, 1.0),
    "transmission_color": ("color", 0.0, 1.0),
    "transmission_depth": ("float", 0.0, None),
    "transmission_extra_roughness": ("float", -1.0, 1.0),
    "subsurface": ("float", 0.0, 1.0),
    "sheen": ("float", 0.0, 1.0),
    "coat": ("float", 0.0, 1.0),
    "coat_color": ("color", 0.0, 1.0),
    "coat_roughness": ("float", 0.0, 1.0),
    "coat_anisotropy": ("float", 0.0, 1.0),
    "coat_IOR": ("float", 1e-3, None),
    "coat_affect_color": ("float", 0.0, 1.0),
    "coat_affect_roughness": ("float", 0.0, 1.0),
    "thin_film_thickness": ("float", 0.0, None),
    "emission": ("float", 0.0, None),
    "emission_color": ("color", 0.0, None),
    "opacity": ("color", 0.0, 1.0),
    "thin_walled": ("bool", None, None),
}

_UNSUPPORTED = ("specular_anisotropy", "coat_anisotropy", "subsurface", "sheen",
                "thin_film_thickness", "transmission_depth")

_NAMES = ("coat", "spec", "metal", "metal_ms", "diffuse", "trans")


def _derived(p):
    if not isinstance(p, StandardSurfaceParams):
        raise SmitsError(f"params: expected StandardSurfaceParams, got {type(p).__name__}")
    q, n = mf.prepare_fields("StandardSurfaceParams", p, _SPEC)
    for nm in _UNSUPPORTED:
        if np.any(q[nm] != 0):
            raise SmitsError(f"StandardSurfaceParams.{nm}: not supported by this model (must be 0)")
    cw = q["coat"]
    k = q["coat_affect_roughness"] * cw * q["coat_roughness"]
    r_main = q["specular_roughness"] + (1.0 - q["specular_roughness"]) * k
    r_t0 = np.clip(q["specular_roughness"] + q["transmission_extra_roughness"], 0.0, 1.0)
    r_trans = r_t0 + (1.0 - r_t0) * k
    gamma = 1.0 + np.clip(cw, 0.0, 1.0) * q["coat_affect_color"]
    n_met, k_met = mf.artistic_ior(q["base"][:, None] * q["base_color"],
                                   q["specular"][:, None] * q["specular_color"])
    q = dict(q)
    q.update(r_main=r_main, a_main=mf.alpha_from_roughness(r_main), r_trans=r_trans,
             a_trans=mf.alpha_from_roughness(r_trans), a_coat=mf.alpha_from_roughness(q["coat_roughness"]),
             diff_color=np.maximum(q["base_color"], 0.0) ** gamma[:, None],
             atten=1.0 + (q["coat_color"] - 1.0) * cw[:, None],
             n_met=n_met, k_met=k_met, f0c=mf.ior_to_f0(q["coat_IOR"]),
             eta=q["specular_IOR"], thin=q["thin_walled"].astype(np.float64))
    return q, n


def _metal_fresnel(q):
    return lambda mu: mf.fresnel_conductor(mu, q["n_met"], q["k_met"])


def _throughput(e_o, e_i, w, layering, up):
    t_o = 1.0 - w * e_o
    if layering == "reciprocal":
        return np.where(up, np.minimum(t_o, 1.0 - w * e_i), t_o)
    return t_o


def _walter_no_fresnel(wo, wi, alpha, eta):
    """Walter et al. rough refraction × |cos θi| with F = 0 (energy convention)."""
    mo, mi = wo[:, 2], wi[:, 2]
    h = -(wo + eta[:, None] * wi)
    h = h / (np.linalg.norm(h, axis=1, keepdims=True) + 1e-12)
    h = np.where(h[:, 2:3] < 0, -h, h)
    coh = np.sum(wo * h, axis=1)
    cih = np.sum(wi * h, axis=1)
    ok = (mo > 0) & (mi < 0) & (coh > 0) & (cih < 0)
    val = mf.ggx_D(h[:, 2], alpha) * mf.smith_G2(mo, mi, alpha) * eta * eta * np.abs(cih) * coh \
        / (np.maximum(mo, 1e-9) * ((coh + eta * cih) ** 2 + 1e-12))
    return np.where(ok, val, 0.0)


def _components(q, wo, wi, only, layering="spec"):
    """Named contributions (N, 3) of the covered surface, BSDF × |cos θi|."""
    want = _NAMES if only is None else (only,)
    n = wo.shape[0]
    up = wi[:, 2] > 0
    mo, mi = wo[:, 2], wi[:, 2]
    cw = q["coat"]
    metal = q["metalness"]
    sw = q["specular"]
    out = {}
    tc = _throughput(mf.diel_albedo(mo, q["coat_roughness"], q["coat_IOR"]),
                     mf.diel_albedo(mi, q["coat_roughness"], q["coat_IOR"]), cw, layering, up)
    under = q["atten"] * tc[:, None]
    if "coat" in want:
        v, coh = mf.ggx_reflection(wo, wi, q["a_coat"], None)
        out["coat"] = (cw * v * mf.fresnel_dielectric(coh, q["coat_IOR"]))[:, None] * np.ones(3)
    if "spec" in want:
        v, coh = mf.ggx_reflection(wo, wi, q["a_main"], None)
        out["spec"] = under * ((1.0 - metal) * sw * v * mf.fresnel_dielectric(coh, q["eta"]))[:, None] \
            * q["specular_color"]
    if "metal" in want:
        v, coh = mf.ggx_reflection(wo, wi, q["a_main"], None)
        out["metal"] = under * (metal * v)[:, None] * _metal_fresnel(q)(coh)
    if "metal_ms" in want:
        favg = mf.fresnel_avg(_metal_fresnel(q), n)
        out["metal_ms"] = under * metal[:, None] * mf.kulla_conty(wo, wi, q["r_main"], favg)
    if "diffuse" in want or "trans" in want:
        ts = _throughput(mf.diel_albedo(mo, q["r_main"], q["eta"]), mf.diel_albedo(mi, q["r_main"], q["eta"]),
                         sw, layering, up)
        dia = under * ((1.0 - metal) * ts)[:, None]
    if "diffuse" in want:
        d = mf.oren_nayar_qualitative(wo, wi, q["diffuse_roughness"])
        out["diffuse"] = dia * ((1.0 - q["transmission"]) * q["base"] * d)[:, None] * q["diff_color"]
    if "trans" in want:
        thick = _walter_no_fresnel(wo, wi, q["a_trans"], q["eta"])
        thin, _ = mf.ggx_reflection(wo, mf.flip_z(wi), q["a_trans"], None)
        t = np.where(up, 0.0, np.where(q["thin"] > 0, thin, thick))
        out["trans"] = dia * (q["transmission"] * t)[:, None] * q["transmission_color"]
    return out


def _front(q, wo, wi=None):
    flip = (wo[:, 2] < 0) & (q["thin"] > 0)
    s = np.where(flip, -1.0, 1.0)[:, None] * np.array([0.0, 0.0, 1.0]) + np.array([1.0, 1.0, 0.0])
    return wo * s, (None if wi is None else wi * s)


def _coverage(q, opacity_mode):
    if opacity_mode == "color":
        return q["opacity"]
    if opacity_mode == "luminance":
        return np.broadcast_to((q["opacity"] @ _LUMA)[:, None], q["opacity"].shape)
    raise SmitsError(f"opacity_mode: expected 'color' or 'luminance', got {opacity_mode!r}")


def _check_layering(layering):
    if layering not in ("spec", "reciprocal"):
        raise SmitsError(f"layering: expected 'spec' or 'reciprocal', got {layering!r}")


def eval_standard_surface(params: StandardSurfaceParams, wo, wi, layering: str = "spec",
                          opacity_mode: str = "color") -> np.ndarray:
    """BSDF × |cos θi| (N, 3) toward ``wi`` (reflected or transmitted), × opacity coverage."""
    _check_layering(layering)
    q, n = _derived(params)
    wo = mf.directions(wo, "wo")
    wi = mf.directions(wi, "wi")
    q, m, (wo, wi) = mf.pair(q, n, wo, wi)
    cov = _coverage(q, opacity_mode)
    wo, wi = _front(q, wo, wi)
    f = sum(_components(q, wo, wi, None, layering).values())
    return f * cov


def _strategy(q, name):
    if name == "coat":
        return "refl", q["a_coat"], q["eta"]
    if name in ("spec", "metal"):
        return "refl", q["a_main"], q["eta"]
    if name in ("metal_ms", "diffuse"):
        return "cos", q["a_main"], q["eta"]
    return np.where(q["thin"] > 0, "thin", "refr"), q["a_trans"], q["eta"]


def standard_surface_albedo(params: StandardSurfaceParams, wo, samples: int = 32, layering: str = "spec",
                            opacity_mode: str = "color"):
    """Directional albedo toward ``wo``: (reflected (N, 3), transmitted (N, 3)).

    Deterministic per-lobe quadrature on ``samples``×``samples`` grids
    (microfacet.integrate). The uncovered share 1 − opacity is added to the
    transmitted albedo (straight through)."""
    if int(samples) < 2:
        raise SmitsError(f"samples: must be at least 2, got {samples}")
    _check_layering(layering)
    q, n = _derived(params)
    wo = mf.directions(wo, "wo")
    q, m, (wo,) = mf.pair(q, n, wo)
    cov = _coverage(q, opacity_mode)
    wo, _ = _front(q, wo)
    wo = np.ascontiguousarray(wo)
    below = wo[:, 2] <= 0
    wo = np.where(below[:, None], np.array([0.0, 0.0, 1.0]), wo)
    comp = lambda qq, a, b, only: _components(qq, a, b, only, layering)  # noqa: E731
    r, t = mf.integrate(comp, _NAMES, _strategy, q, wo, int(samples))
    r = np.where(below[:, None], 0.0, r)
    t = np.where(below[:, None], 0.0, t)
    return r * cov, t * cov + (1.0 - cov)


def emission_standard_surface(params: StandardSurfaceParams, wo, opacity_mode: str = "color") -> np.ndarray:
    """Emitted radiance toward ``wo`` (N, 3), × opacity coverage; zero from below (unless thin_walled)."""
    q, n = _derived(params)
    wo = mf.directions(wo, "wo")
    q, m, (wo,) = mf.pair(q, n, wo)
    cov = _coverage(q, opacity_mode)
    wo, _ = _front(q, wo)
    mu = np.clip(wo[:, 2], 0.0, 1.0)
    e = q["emission"][:, None] * q["emission_color"]
    coated = e * q["coat_color"] * ((1.0 - q["f0c"]) * (1.0 - (1.0 - mu) ** 5))[:, None]
    cw = q["coat"][:, None]
    out = e + (coated - e) * cw
    return np.where((wo[:, 2] > 0)[:, None], out, 0.0) * cov
