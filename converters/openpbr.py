"""CPU model of the parts of OpenPBR Surface (v1.1) the converters use.

Follows the specification and its reference MaterialX graph
(``NG_open_pbr_surface_surfaceshader``, MaterialX 1.39):

- base: metal (GGX, F82-tint Fresnel with F0 = base_weight·base_color, F82 tint
  = specular_color, × specular_weight, plus Kulla–Conty multiple scattering)
  mixed by base_metalness with the dielectric base: GGX specular reflection
  (specular_color tint, IOR specular_ior modulated by specular_weight and made
  relative to the coat where coated, as in the graph) layered by albedo
  scaling over mix(EON diffuse (Lambert at base_diffuse_roughness 0),
  transmission, transmission_weight);
- specular roughness widened by the coat (the graph's
  mix(r, min(1, 2r_c⁴ + r⁴)^¼, coat_weight));
- coat: GGX dielectric reflection (coat_ior, coat_roughness) with weight
  coat_weight over the base × mix(1, coat_color, coat_weight) × the coat
  darkening factor mix(1, (1−K)/(1−E_base·K), coat_weight·coat_darkening),
  K = 1 − (1−F0_c)/η_c²;
- transmission: rough dielectric refraction (Walter) with (1 − F), tinted by
  transmission_color; geometry_thin_walled: straight through (the reflection
  lobe mirrored through the surface, with 1 − F);
- emission (``emission_openpbr``): emission_luminance·emission_color, under the
  coat mix(1, coat_color·(1−F0_c)(1−(1−μ)⁵), coat_weight) as in the graph;
- geometry_opacity: coverage; the uncovered share passes straight through.

Albedo scaling: ``layering="spec"`` (default) scales a lower layer by
1 − w·E_top(ωo) as the spec and MaterialX do (not reciprocal);
``layering="reciprocal"`` uses min(1 − w·E_top(ωo), 1 − w·E_top(ωi)), which is
reciprocal and still energy conserving.

Not modelled: anisotropy (nonzero raises), subsurface, fuzz, thin film,
transmission_depth/scatter/dispersion, coat normal, emission from below.
Directions are in the shading frame (normal +z); views from below (wo.z < 0)
give zero unless thin-walled (two-sided).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import microfacet as mf
from .microfacet import SmitsError
from .microfacet import color_default as _c

__all__ = ["OpenPBRParams", "eval_openpbr", "openpbr_albedo", "emission_openpbr"]


@dataclass
class OpenPBRParams:
    """open_pbr_surface inputs (spec names, spec defaults); scalars or arrays over N points."""

    base_weight: Any = 1.0
    base_color: Any = _c(0.8, 0.8, 0.8)
    base_diffuse_roughness: Any = 0.0
    base_metalness: Any = 0.0
    specular_weight: Any = 1.0
    specular_color: Any = _c(1.0, 1.0, 1.0)
    specular_roughness: Any = 0.3
    specular_ior: Any = 1.5
    specular_roughness_anisotropy: Any = 0.0
    transmission_weight: Any = 0.0
    transmission_color: Any = _c(1.0, 1.0, 1.0)
    coat_weight: Any = 0.0
    coat_color: Any = _c(1.0, 1.0, 1.0)
    coat_roughness: Any = 0.0
    coat_roughness_anisotropy: Any = 0.0
    coat_ior: Any = 1.6
    coat_darkening: Any = 1.0
    emission_luminance: Any = 0.0
    emission_color: Any = _c(1.0, 1.0, 1.0)
    geometry_opacity: Any = 1.0
    geometry_thin_walled: Any = False


_SPEC = {
    "base_weight": ("float", 0.0, 1.0),
    "base_color": ("color", 0.0, 1.0),
    "base_diffuse_roughness": ("float", 0.0, 1.0),
    "base_metalness": ("float", 0.0, 1.0),
    "specular_weight": ("float", 0.0, None),
    "specular_color": ("color", 0.0, 1.0),
    "specular_roughness": ("float", 0.0, 1.0),
    "specular_ior": ("float", 1e-3, None),
    "specular_roughness_anisotropy": ("float", 0.0, 1.0),
    "transmission_weight": ("float", 0.0, 1.0),
    "transmission_color": ("color", 0.0, 1.0),
    "coat_weight": ("float", 0.0, 1.0),
    "coat_color": ("color", 0.0, 1.0),
    "coat_roughness": ("float", 0.0, 1.0),
    "coat_roughness_anisotropy": ("float", 0.0, 1.0),
    "coat_ior": ("float", 1e-3, None),
    "coat_darkening": ("float", 0.0, 1.0),
    "emission_luminance": ("float", 0.0, None),
    "emission_color": ("color", 0.0, None),
    "geometry_opacity": ("float", 0.0, 1.0),
    "geometry_thin_walled": ("bool", None, None),
}

_NAMES = ("coat", "spec", "metal", "metal_ms", "diffuse", "trans")


def _derived(p):
    """Per-point quantities of the reference graph (roughnesses, IORs, weights)."""
    if not isinstance(p, OpenPBRParams):
        raise SmitsError(f"params: expected OpenPBRParams, got {type(p).__name__}")
    q, n = mf.prepare_fields("OpenPBRParams", p, _SPEC)
    for nm in ("specular_roughness_anisotropy", "coat_roughness_anisotropy"):
        if np.any(q[nm] != 0):
            raise SmitsError(f"OpenPBRParams.{nm}: anisotropy is not supported by this model (must be 0)")
    cw = q["coat_weight"]
    rs = q["specular_roughness"]
    rc = q["coat_roughness"]
    coat_r = np.minimum(1.0, 2.0 * rc ** 4 + rs ** 4) ** 0.25
    r_eff = rs + (coat_r - rs) * cw
    ratio = q["specular_ior"] / q["coat_ior"]
    ratio = np.where(ratio > 1.0, ratio, 1.0 / ratio)
    eta_s = q["specular_ior"] + (ratio - q["specular_ior"]) * cw
    f0 = ((eta_s - 1.0) / (eta_s + 1.0)) ** 2
    f0m = np.clip(q["specular_weight"] * f0, 0.0, 0.99999)
    eps = np.sign(eta_s - 1.0) * np.sqrt(f0m)
    eta_m = (1.0 + eps) / (1.0 - eps)
    f0c = mf.ior_to_f0(q["coat_ior"])
    K = 1.0 - (1.0 - f0c) / q["coat_ior"] ** 2
    metal = q["base_metalness"][:, None]
    e_base = metal * q["base_color"] * q["specular_weight"][:, None] + (1.0 - metal) * q["base_color"]
    dark = (1.0 - K)[:, None] / (1.0 - e_base * K[:, None])
    m = (cw * q["coat_darkening"])[:, None]
    atten = (1.0 + (dark - 1.0) * m) * (1.0 + (q["coat_color"] - 1.0) * cw[:, None])
    q = dict(q)
    q.update(r_spec=r_eff, a_spec=mf.alpha_from_roughness(r_eff), a_coat=mf.alpha_from_roughness(rc),
             eta=np.maximum(eta_m, 1e-3), atten=atten, f0c=f0c)
    q["thin"] = q["geometry_thin_walled"].astype(np.float64)
    return q, n


def _metal_fresnel(q):
    f0 = q["base_weight"][:, None] * q["base_color"]
    tint = q["specular_color"]
    return lambda mu: mf.fresnel_f82_tint(mu, f0, tint)


def _throughput(e_o, e_i, w, layering):
    t_o = 1.0 - w * e_o
    if layering == "reciprocal":
        return np.minimum(t_o, 1.0 - w * e_i)
    return t_o


def _components(q, wo, wi, only, layering="spec"):
    """Named contributions (N, 3) of the covered surface, BSDF × |cos θi|."""
    want = _NAMES if only is None else (only,)
    n = wo.shape[0]
    up = wi[:, 2] > 0
    mo, mi = wo[:, 2], wi[:, 2]
    cw = q["coat_weight"]
    metal = q["base_metalness"]
    out = {}
    ec_o = mf.diel_albedo(mo, q["coat_roughness"], q["coat_ior"])
    tc = _throughput(ec_o, mf.diel_albedo(mi, q["coat_roughness"], q["coat_ior"]), cw, layering)
    tc_t = 1.0 - cw * ec_o
    under = q["atten"] * np.where(up, tc, tc_t)[:, None]
    if "coat" in want:
        v, coh = mf.ggx_reflection(wo, wi, q["a_coat"], None)
        out["coat"] = (cw * v * mf.fresnel_dielectric(coh, q["coat_ior"]))[:, None] * np.ones(3)
    if "spec" in want:
        v, coh = mf.ggx_reflection(wo, wi, q["a_spec"], None)
        out["spec"] = under * ((1.0 - metal) * v * mf.fresnel_dielectric(coh, q["eta"]))[:, None] * q["specular_color"]
    if "metal" in want:
        v, coh = mf.ggx_reflection(wo, wi, q["a_spec"], None)
        out["metal"] = under * (metal * q["specular_weight"] * v)[:, None] * _metal_fresnel(q)(coh)
    if "metal_ms" in want:
        favg = mf.fresnel_avg(_metal_fresnel(q), n)
        ms = mf.kulla_conty(wo, wi, q["r_spec"], favg)
        out["metal_ms"] = under * (metal * q["specular_weight"])[:, None] * ms
    if "diffuse" in want:
        ts = _throughput(mf.diel_albedo(mo, q["r_spec"], q["eta"]), mf.diel_albedo(mi, q["r_spec"], q["eta"]),
                         1.0, layering)
        rho = q["base_weight"][:, None] * q["base_color"]
        d = mf.eon_diffuse(wo, wi, rho, q["base_diffuse_roughness"])
        out["diffuse"] = under * ((1.0 - metal) * (1.0 - q["transmission_weight"]) * ts)[:, None] * d
    if "trans" in want:
        thick = mf.ggx_transmission(wo, wi, q["a_spec"], q["eta"])
        v, coh = mf.ggx_reflection(wo, mf.flip_z(wi), q["a_spec"], None)
        thin = v * (1.0 - mf.fresnel_dielectric(coh, q["eta"]))
        t = np.where(q["thin"] > 0, thin, thick)
        t = np.where(up, 0.0, t)
        out["trans"] = under * ((1.0 - metal) * q["transmission_weight"] * t)[:, None] * q["transmission_color"]
    return out


def _front(q, wo, wi=None):
    """Two-sided for thin-walled points: views from below are mirrored."""
    flip = (wo[:, 2] < 0) & (q["thin"] > 0)
    s = np.where(flip, -1.0, 1.0)[:, None] * np.array([0.0, 0.0, 1.0]) + np.array([1.0, 1.0, 0.0])
    return wo * s, (None if wi is None else wi * s)


def eval_openpbr(params: OpenPBRParams, wo, wi, layering: str = "spec") -> np.ndarray:
    """BSDF × |cos θi| (N, 3) toward ``wi`` (reflected or transmitted), covered share × geometry_opacity."""
    if layering not in ("spec", "reciprocal"):
        raise SmitsError(f"layering: expected 'spec' or 'reciprocal', got {layering!r}")
    q, n = _derived(params)
    wo = mf.directions(wo, "wo")
    wi = mf.directions(wi, "wi")
    q, m, (wo, wi) = mf.pair(q, n, wo, wi)
    wo, wi = _front(q, wo, wi)
    parts = _components(q, wo, wi, None, layering)
    f = sum(parts.values())
    return f * q["geometry_opacity"][:, None]


def _strategy(q, name):
    if name == "coat":
        return "refl", q["a_coat"], q["eta"]
    if name in ("spec", "metal"):
        return "refl", q["a_spec"], q["eta"]
    if name in ("metal_ms", "diffuse"):
        return "cos", q["a_spec"], q["eta"]
    return np.where(q["thin"] > 0, "thin", "refr"), q["a_spec"], q["eta"]


def openpbr_albedo(params: OpenPBRParams, wo, samples: int = 32, layering: str = "spec"):
    """Directional albedo toward ``wo``: (reflected (N, 3), transmitted (N, 3)).

    Deterministic: each lobe is integrated on a ``samples``×``samples``
    stratified grid of its own sampling (visible normals for GGX, cosine for
    diffuse). Opacity is coverage: the uncovered share 1 − geometry_opacity
    is added to the transmitted albedo (straight through)."""
    if int(samples) < 2:
        raise SmitsError(f"samples: must be at least 2, got {samples}")
    if layering not in ("spec", "reciprocal"):
        raise SmitsError(f"layering: expected 'spec' or 'reciprocal', got {layering!r}")
    q, n = _derived(params)
    wo = mf.directions(wo, "wo")
    q, m, (wo,) = mf.pair(q, n, wo)
    wo, _ = _front(q, wo)
    wo = np.ascontiguousarray(wo)
    below = wo[:, 2] <= 0
    wo = np.where(below[:, None], np.array([0.0, 0.0, 1.0]), wo)
    comp = lambda qq, a, b, only: _components(qq, a, b, only, layering)  # noqa: E731
    r, t = mf.integrate(comp, _NAMES, _strategy, q, wo, int(samples))
    r = np.where(below[:, None], 0.0, r)
    t = np.where(below[:, None], 0.0, t)
    op = q["geometry_opacity"][:, None]
    return r * op, t * op + (1.0 - op)


def emission_openpbr(params: OpenPBRParams, wo) -> np.ndarray:
    """Emitted radiance toward ``wo`` (N, 3), × geometry_opacity; zero from below."""
    q, n = _derived(params)
    wo = mf.directions(wo, "wo")
    q, m, (wo,) = mf.pair(q, n, wo)
    wo, _ = _front(q, wo)
    mu = np.clip(wo[:, 2], 0.0, 1.0)
    e = q["emission_luminance"][:, None] * q["emission_color"]
    coated = e * q["coat_color"] * ((1.0 - q["f0c"]) * (1.0 - (1.0 - mu) ** 5))[:, None]
    cw = q["coat_weight"][:, None]
    out = e + (coated - e) * cw
    return np.where((wo[:, 2] > 0)[:, None], out, 0.0) * q["geometry_opacity"][:, None]
