"""Shared pieces of the CPU target models (OpenPBR, Standard Surface).

Isotropic GGX (Trowbridge–Reitz) with α = roughness², height-correlated
Smith masking-shadowing, exact dielectric and conductor Fresnel, the F82-tint
metal Fresnel, Kulla–Conty multiple-scattering for metals, Lambert /
Oren–Nayar / EON diffuse, and deterministic quadrature (stratified grids of
visible-normal and cosine samples).

Conventions: shading frame with normal +z, directions point away from the
surface, arrays of shape (N, 3) for directions and colors, (N,) for scalars.
Evaluators return BSDF × |cos θi| like ``usdsmits.eval_bsdf``. Transmission
is in the energy (throughput) convention, no 1/η² radiance scaling, so the
transmitted albedo is the share of energy that goes through.
"""

from __future__ import annotations

from functools import lru_cache

import math

import numba as _nb
import numpy as np

ALPHA_MIN = 1e-4
#: compiled table lookups: numpy's division semantics and no exception paths (they inline into the
#: converters' per-point kernels)
_NJF = dict(cache=True, nogil=True, error_model="numpy")
_EPS = 1e-12

__all__ = [
    "color_default",
    "ALPHA_MIN", "alpha_from_roughness", "ggx_D", "ggx_lambda", "smith_G1", "smith_G2",
    "fresnel_dielectric", "fresnel_conductor", "fresnel_f82_tint", "artistic_ior",
    "ior_to_f0", "f0_to_ior", "ggx_reflection", "ggx_transmission", "refract",
    "diel_albedo", "ggx_albedo_white", "ggx_albedo_avg", "fresnel_avg", "kulla_conty",
    "lambert", "oren_nayar_qualitative", "eon_diffuse", "vndf_grid", "cosine_grid",
]


def color_default(*v):
    """A dataclass default of a color (a fresh float64 array per instance)."""
    from dataclasses import field

    return field(default_factory=lambda: np.array(v, dtype=np.float64))


# --------------------------------------------------------------------- GGX --

def alpha_from_roughness(r):
    """α = roughness², clamped below to keep lobes finite (smooth limit)."""
    return np.maximum(np.asarray(r, dtype=np.float64) ** 2, ALPHA_MIN)


def ggx_D(cos_h, alpha):
    c2 = cos_h * cos_h
    a2 = alpha * alpha
    d = c2 * (a2 - 1.0) + 1.0
    return np.where(cos_h > 0, a2 / (np.pi * d * d + _EPS), 0.0)


def ggx_lambda(mu, alpha):
    mu = np.clip(np.abs(mu), 1e-9, 1.0)
    t2 = (1.0 - mu * mu) / (mu * mu)
    return 0.5 * (np.sqrt(1.0 + alpha * alpha * t2) - 1.0)


def smith_G1(mu, alpha):
    return 1.0 / (1.0 + ggx_lambda(mu, alpha))


def smith_G2(mu_o, mu_i, alpha):
    """Height-correlated Smith masking-shadowing (symmetric in its arguments)."""
    return 1.0 / (1.0 + ggx_lambda(mu_o, alpha) + ggx_lambda(mu_i, alpha))


# ----------------------------------------------------------------- Fresnel --

def ior_to_f0(eta):
    eta = np.asarray(eta, dtype=np.float64)
    return ((eta - 1.0) / (eta + 1.0)) ** 2


@_nb.njit(**_NJF)
def _nb_f0_to_ior(f0):
    """:func:`f0_to_ior` of one value."""
    s = math.sqrt(min(max(f0, 0.0), 0.999999))
    return (1.0 + s) / (1.0 - s)


@_nb.njit(**_NJF)
def _nb_f0_to_ior_points(f0, out):
    for i in range(f0.shape[0]):
        out[i] = _nb_f0_to_ior(f0[i])


def f0_to_ior(f0):
    """Relative IOR of a dielectric with normal-incidence reflectance ``f0`` (clamped to
    [0, 0.999999]); the inverse of :func:`ior_to_f0`."""
    a = np.asarray(f0, dtype=np.float64)
    flat = np.ascontiguousarray(a).ravel()
    out = np.empty_like(flat)
    _nb_f0_to_ior_points(flat, out)
    return out.reshape(a.shape)[()]


def fresnel_dielectric(cos_i, eta):
    """Unpolarized Fresnel reflectance for light arriving from the outside
    (relative IOR ``eta`` = inside / outside); 1 under total internal reflection."""
    c = np.clip(np.abs(cos_i), 0.0, 1.0)
    eta = np.asarray(eta, dtype=np.float64)
    s2 = (1.0 - c * c) / (eta * eta)
    tir = s2 >= 1.0
    ct = np.sqrt(np.clip(1.0 - s2, 0.0, 1.0))
    rs = (c - eta * ct) / (c + eta * ct + _EPS)
    rp = (eta * c - ct) / (eta * c + ct + _EPS)
    return np.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))


def fresnel_conductor(cos_i, n, k):
    """Unpolarized Fresnel reflectance of a conductor of complex IOR n + ik.
    ``cos_i`` (N,), ``n``/``k`` (N, 3) → (N, 3)."""
    c = np.clip(np.abs(cos_i), 1e-9, 1.0)[:, None]
    eta = n + 1j * k
    s2 = 1.0 - c * c
    root = np.sqrt(eta * eta - s2)
    rs = (c - root) / (c + root)
    rp = (eta * eta * c - root) / (eta * eta * c + root)
    return np.clip(0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2), 0.0, 1.0)


def fresnel_f82_tint(cos_i, f0, f82_tint):
    """OpenPBR's metal Fresnel: Schlick with Hoffman's F82 tint.

    F(μ) = F_s(μ) − μ(1−μ)⁶ · F_s(μ̄)(1 − tint)/(μ̄(1−μ̄)⁶), μ̄ = 1/7, so that
    F(μ̄) = tint · F_s(μ̄) and F(1) = F0."""
    mu = np.clip(np.abs(cos_i), 0.0, 1.0)[:, None]
    fs = f0 + (1.0 - f0) * (1.0 - mu) ** 5
    mb = 1.0 / 7.0
    fsb = f0 + (1.0 - f0) * (1.0 - mb) ** 5
    b = fsb * (1.0 - f82_tint) / (mb * (1.0 - mb) ** 6)
    return np.clip(fs - mu * (1.0 - mu) ** 6 * b, 0.0, 1.0)


def artistic_ior(reflectivity, edge_color):
    """Gulbrandsen's artist-friendly metallic Fresnel mapping → (n, k), as
    MaterialX's ``artistic_ior`` node (reflectivity clamped to 0.99)."""
    r = np.clip(reflectivity, 0.0, 0.99)
    rs = np.sqrt(r)
    n_min = (1.0 - r) / (1.0 + r)
    n_max = (1.0 + rs) / (1.0 - rs)
    n = n_max + (n_min - n_max) * edge_color
    k2 = ((n + 1.0) ** 2 * r - (n - 1.0) ** 2) / (1.0 - r)
    return n, np.sqrt(np.maximum(k2, 0.0))


# ----------------------------------------------------------------- lobes --

def ggx_reflection(wo, wi, alpha, fresnel):
    """Microfacet reflection × cos θi (scalar, (N,)) without Fresnel, and the
    half-vector cosine o·h to evaluate it: returns (value, cos_oh). Zero unless
    both directions are above the surface. ``fresnel`` is unused here and kept
    for call symmetry (pass None)."""
    mo, mi = wo[:, 2], wi[:, 2]
    ok = (mo > 0) & (mi > 0)
    h = wo + wi
    h = h / (np.linalg.norm(h, axis=1, keepdims=True) + _EPS)
    coh = np.clip(np.sum(wo * h, axis=1), 0.0, 1.0)
    val = ggx_D(h[:, 2], alpha) * smith_G2(mo, mi, alpha) / (4.0 * np.maximum(mo, 1e-9))
    return np.where(ok, val, 0.0), coh


def refract(wo, h, eta):
    """Refract ``wo`` (outside, +z side) through a microfacet ``h`` into a medium
    of relative IOR ``eta``; returns (wi, valid)."""
    c = np.sum(wo * h, axis=1)
    s2 = (1.0 - c * c) / (eta * eta)
    valid = (s2 < 1.0) & (c > 0)
    ct = np.sqrt(np.clip(1.0 - s2, 0.0, 1.0))
    wi = -wo / eta[:, None] + (c / eta - ct)[:, None] * h
    return wi, valid


def ggx_transmission(wo, wi, alpha, eta):
    """Rough dielectric transmission (Walter et al. 2007) × |cos θi|, energy
    convention, Fresnel (1 − F) included. ``wo`` above, ``wi`` below. (N,)."""
    mo, mi = wo[:, 2], wi[:, 2]
    e = eta[:, None]
    h = -(wo + e * wi)
    h = h / (np.linalg.norm(h, axis=1, keepdims=True) + _EPS)
    h = np.where(h[:, 2:3] < 0, -h, h)
    coh = np.sum(wo * h, axis=1)
    cih = np.sum(wi * h, axis=1)
    ok = (mo > 0) & (mi < 0) & (coh > 0) & (cih < 0)
    denom = (coh + eta * cih) ** 2 + _EPS
    F = fresnel_dielectric(coh, eta)
    val = (1.0 - F) * ggx_D(h[:, 2], alpha) * smith_G2(mo, mi, alpha) * eta * eta \
        * np.abs(cih) * coh / (np.maximum(mo, 1e-9) * denom)
    return np.where(ok, val, 0.0)


# -------------------------------------------------------------- diffuse --

def lambert(wo, wi):
    return np.where((wo[:, 2] > 0) & (wi[:, 2] > 0), wi[:, 2] / np.pi, 0.0)


def oren_nayar_qualitative(wo, wi, sigma):
    """MaterialX's ``oren_nayar_diffuse_bsdf`` without energy compensation
    (qualitative Oren–Nayar, σ = roughness) × cos θi, for unit albedo."""
    mo, mi = wo[:, 2], wi[:, 2]
    s = np.sum(wo * wi, axis=1) - mo * mi
    st = np.where(s > 0, s / np.maximum(np.maximum(mo, mi), 1e-9), 0.0)
    s2 = sigma * sigma
    A = 1.0 - 0.5 * s2 / (s2 + 0.33)
    B = 0.45 * s2 / (s2 + 0.09)
    return np.where((mo > 0) & (mi > 0), (A + B * st) * mi / np.pi, 0.0)


_C1_FON = 0.5 - 2.0 / (3.0 * np.pi)
_C2_FON = 2.0 / 3.0 - 28.0 / (15.0 * np.pi)


def _e_fon(mu, r):
    m = 1.0 - mu
    g = m * (0.0571085289 + m * (0.491881867 + m * (-0.332181442 + m * 0.0714429953)))
    return (1.0 + r * g) / (1.0 + _C1_FON * r)


def eon_diffuse(wo, wi, rho, r):
    """Energy-preserving Oren–Nayar (EON, Portsmouth–Kutz–Hill 2024), the
    diffuse of OpenPBR; Lambert exactly at r = 0. ρ (N, 3) → (N, 3) × cos θi."""
    mo, mi = wo[:, 2], wi[:, 2]
    ok = (mo > 0) & (mi > 0)
    moc, mic = np.clip(mo, 1e-9, 1.0), np.clip(mi, 1e-9, 1.0)
    s = np.sum(wo * wi, axis=1) - mo * mi
    st = np.where(s > 0, s / np.maximum(moc, mic), s)
    AF = 1.0 / (1.0 + _C1_FON * r)
    rr = r[:, None]
    f_ss = rho / np.pi * (AF * (1.0 + r * st))[:, None]
    avg = AF * (1.0 + _C2_FON * r)
    rho_ms = rho * rho * avg[:, None] / (1.0 - rho * (1.0 - avg[:, None]))
    eps = 1e-7
    f_ms = rho_ms / np.pi * (np.maximum(eps, 1.0 - _e_fon(moc, r)) * np.maximum(eps, 1.0 - _e_fon(mic, r))
                             / np.maximum(eps, 1.0 - avg))[:, None]
    f_ms = np.where(rr > 0, f_ms, 0.0)
    return np.where(ok[:, None], (f_ss + f_ms) * mi[:, None], 0.0)


# ------------------------------------------------------------ sampling --

def _grid(m):
    u = (np.arange(m) + 0.5) / m
    a, b = np.meshgrid(u, u, indexing="ij")
    return a.ravel(), b.ravel()


_U1_POWER = 2


def _u1_rows(m):
    """Rows of the VNDF grid in u1 (radius² on Heitz's disk) and their weights.

    u1 = 1 − (1 − v)^k on a midpoint grid in v, weight k(1 − v)^(k−1)/m (the
    exact cell width to second order; the weights sum to 1 exactly). k = 2
    refines the grazing tail moderately. (An earlier version used
    u1 = 1 − e^(−s), s ∈ [0, 14]: for rough lobes ~80 % of the rows then fell
    on half vectors whose reflection is under the horizon, the lobe body and
    the horizon cut-off got a handful of rows, and the result aliased with m:
    E(μ=1, r=0.5) = 0.9116 at 32×32 vs 0.9158 exact, 0.284 vs 0.307 at r=1.)"""
    k = _U1_POWER
    v = (np.arange(m) + 0.5) / m
    return 1.0 - (1.0 - v) ** k, k * (1.0 - v) ** (k - 1) / m


def vndf_grid(wo, alpha, m):
    """Visible GGX normals for each wo (N, 3) on an m×m stratified grid (Heitz
    2018): returns h (N, S, 3) and the density of h in the visible-normal
    distribution D_wo(h) divided by the sample's quadrature weight (N, S), so
    that the mean of f/density over the grid is the integral."""
    u1r, W = _u1_rows(m)
    uu1, uu2 = np.meshgrid(u1r, (np.arange(m) + 0.5) / m, indexing="ij")
    u1, u2 = uu1.ravel(), uu2.ravel()
    wq = np.repeat(W * m, m)          # relative weight per sample (mean of wq = 1)
    a = alpha[:, None]
    vh = np.stack([a * wo[:, 0:1], a * wo[:, 1:2], np.broadcast_to(wo[:, 2:3], a.shape).copy()], axis=-1)
    vh = vh / np.linalg.norm(vh, axis=-1, keepdims=True)
    lensq = vh[..., 0] ** 2 + vh[..., 1] ** 2
    inv = 1.0 / np.sqrt(np.maximum(lensq, 1e-20))
    t1 = np.where(lensq[..., None] > 1e-14,
                  np.stack([-vh[..., 1] * inv, vh[..., 0] * inv, np.zeros_like(lensq)], -1),
                  np.array([1.0, 0.0, 0.0]))
    t2 = np.cross(vh, t1)
    r = np.sqrt(u1)[None, :]
    phi = 2.0 * np.pi * u2[None, :]
    p1 = r * np.cos(phi)
    p2 = r * np.sin(phi)
    s = 0.5 * (1.0 + vh[..., 2])
    p2 = (1.0 - s) * np.sqrt(np.maximum(1.0 - p1 * p1, 0.0)) + s * p2
    p3 = np.sqrt(np.maximum(0.0, 1.0 - p1 * p1 - p2 * p2))
    nh = p1[..., None] * t1 + p2[..., None] * t2 + p3[..., None] * vh
    h = np.stack([a * nh[..., 0], a * nh[..., 1], np.maximum(nh[..., 2], 1e-9)], -1)
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    mo = wo[:, 2:3]
    coh = np.maximum(np.sum(wo[:, None, :] * h, axis=-1), 0.0)
    d_vis = smith_G1(mo, a) * coh * ggx_D(h[..., 2], a) / np.maximum(mo, 1e-9)
    return h, d_vis / wq[None, :]


def cosine_grid(n, m):
    """Cosine-weighted directions on an m×m grid, same for all n points:
    (n, S, 3) directions and their density (n, S)."""
    u1, u2 = _grid(m)
    r = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    d = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1.0 - u1)], -1)
    return np.broadcast_to(d, (n,) + d.shape), np.broadcast_to(d[:, 2] / np.pi, (n, d.shape[0]))


# ------------------------------------------------------- albedo tables --

_MU = np.linspace(0.0, 1.0, 33)
_R = np.linspace(0.0, 1.0, 33)            # roughness axis (α = r²)
_SF0 = np.linspace(0.0, 1.0, 17)          # sqrt(F0) axis


def _vndf_quadrature():
    """The VNDF quadrature of :func:`_tables` and :func:`_schlick_tables` on their (μ, r) axes
    (flattened): cosines μ, h·wo per node, the G2/G1 weight (0 below the horizon) and the node
    weights."""
    mu = np.maximum(_MU, 1e-3)
    M, Rr = np.meshgrid(mu, _R, indexing="ij")
    M, Rr = M.ravel(), Rr.ravel()
    wo = np.stack([np.sqrt(1.0 - M * M), np.zeros_like(M), M], -1)
    alpha = alpha_from_roughness(Rr)
    h, _ = vndf_grid(wo, alpha, 32)
    _, W = _u1_rows(32)
    wq = np.repeat(W * 32, 32)
    coh = np.maximum(np.sum(wo[:, None, :] * h, -1), 0.0)
    wi = 2.0 * coh[..., None] * h - wo[:, None, :]
    g = np.where(wi[..., 2] > 0, smith_G2(M[:, None], wi[..., 2], alpha[:, None]) / smith_G1(M[:, None], alpha[:, None]), 0.0)
    return M, coh, g, wq


@lru_cache(maxsize=1)
def _tables():
    """E(μ, r, √F0): single-scattering GGX albedo with dielectric Fresnel of
    F0 = √F0² (last column: F = 1). Built once by VNDF quadrature (24×24)."""
    M, coh, g, wq = _vndf_quadrature()
    out = np.empty((M.size, _SF0.size))
    for j, s in enumerate(_SF0):
        if j == _SF0.size - 1:
            F = 1.0
        else:
            F = fresnel_dielectric(coh, np.full(coh.shape, (1.0 + s) / (1.0 - s)))
        out[:, j] = np.mean(F * g * wq, axis=1)
    return out.reshape(_MU.size, _R.size, _SF0.size)


@lru_cache(maxsize=1)
def _schlick_tables():
    """(E, E₅, E₆) over (μ, r) on the axes of :func:`_tables`: the single-scattering GGX albedo
    moments ∫G·w, ∫(1 − h·wo)⁵·G·w and ∫(h·wo)(1 − h·wo)⁶·G·w of the same VNDF quadrature, so that
    a Schlick / F82-tint Fresnel F0·(1 − u⁵) + u⁵ − b·c·u⁶ (u = 1 − c, c = h·wo) has directional
    albedo F0·(E − E₅) + E₅ − b·E₆ (OpenPBR's metal, before the clamp to [0, 1])."""
    _, coh, g, wq = _vndf_quadrature()
    u = 1.0 - coh
    gw = g * wq
    out = np.stack([np.mean(gw, axis=1), np.mean(u ** 5 * gw, axis=1), np.mean(coh * u ** 6 * gw, axis=1)], -1)
    return np.ascontiguousarray(out.reshape(_MU.size, _R.size, 3))


@lru_cache(maxsize=1)
def _avg_table():
    """A_j = 2∫E(μ, r_j)μ dμ (32-point Gauss–Legendre in μ) per roughness node: E is bilinear in
    (μ, r) on the table, so the average is exactly linear in r between nodes."""
    T = _tables()[:, :, -1]
    i, fi = _lerp_idx(_GL_MU, _MU)
    e = (1 - fi)[:, None] * T[i] + fi[:, None] * T[i + 1]           # (n_gl, n_r)
    return 2.0 * np.sum(e * (_GL_MU * _GL_W)[:, None], axis=0)


@_nb.njit(**_NJF)
def _nb_lerp(x, lo, hi, n):
    """(index, fraction) of ``x`` on the uniform axis of ``n`` nodes from ``lo`` to ``hi``."""
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    f = (x - lo) / ((hi - lo) / (n - 1))
    i = int(math.floor(f))
    if i > n - 2:
        i = n - 2
    if i < 0:
        i = 0
    return i, f - i


@_nb.njit(**_NJF)
def _nb_diel_coords(nr, ns, rough, eta):
    """(j, fj, k, fk): the roughness and √F0 coordinates of a point on the albedo table of
    :func:`diel_albedo` (``nr`` roughness and ``ns`` √F0 nodes; η < 1 is read as 1/η)."""
    e = eta
    if e < 1.0:
        e = 1.0 / max(e, 1e-6)
    sf0 = math.sqrt(((e - 1.0) / (e + 1.0)) ** 2)
    s_hi = (ns - 2) / (ns - 1)
    if sf0 > s_hi:
        sf0 = s_hi
    j, fj = _nb_lerp(rough, 0.0, 1.0, nr)
    k, fk = _nb_lerp(sf0, 0.0, 1.0, ns)
    return j, fj, k, fk


@_nb.njit(**_NJF)
def _nb_diel_at(T, mu, j, fj, k, fk):
    """diel_albedo at view cosine ``mu`` for table coordinates from :func:`_nb_diel_coords`."""
    i, fi = _nb_lerp(abs(mu), 0.0, 1.0, T.shape[0])
    return _nb_diel_cell(T, i, fi, j, fj, k, fk)


@_nb.njit(**_NJF)
def _nb_diel_cell(T, i, fi, j, fj, k, fk):
    """diel_albedo at the table coordinates (i, fi) of μ and (j, fj, k, fk) of the point."""
    acc = 0.0
    for di in range(2):
        wi_ = fi if di else 1.0 - fi
        for dj in range(2):
            wj = fj if dj else 1.0 - fj
            for dk in range(2):
                wk = fk if dk else 1.0 - fk
                acc += wi_ * wj * wk * T[i + di, j + dj, k + dk]
    return acc


@_nb.njit(**_NJF)
def _nb_diel_albedo(T, mu, rough, eta, out):
    """out[p, q] = diel_albedo(mu[q], rough[p], eta[p]) (trilinear on the uniform-axis table)."""
    nm, nr, ns = T.shape
    for p in range(rough.shape[0]):
        j, fj, k, fk = _nb_diel_coords(nr, ns, rough[p], eta[p])
        for q in range(mu.shape[0]):
            out[p, q] = _nb_diel_at(T, mu[q], j, fj, k, fk)


def diel_albedo_nodes(mu_nodes, roughness, eta):
    """(N, len(mu_nodes)): :func:`diel_albedo` at each view cosine of ``mu_nodes`` for N points of
    ``roughness`` and ``eta`` (one compiled pass instead of one numpy pass per node)."""
    r = np.ascontiguousarray(np.asarray(roughness, dtype=np.float64).ravel())
    e = np.ascontiguousarray(np.broadcast_to(np.asarray(eta, dtype=np.float64).ravel(), r.shape))
    out = np.empty((r.size, len(mu_nodes)))
    _nb_diel_albedo(_tables(), np.ascontiguousarray(mu_nodes, dtype=np.float64), r, e, out)
    return out


def _lerp_idx(x, axis):
    x = np.clip(x, axis[0], axis[-1])
    step = axis[1] - axis[0]
    f = (x - axis[0]) / step
    i = np.clip(np.floor(f).astype(int), 0, axis.size - 2)
    return i, f - i


def diel_albedo(mu, roughness, eta):
    """Directional albedo of GGX reflection off a dielectric of relative IOR
    ``eta`` (≥ 1; η < 1 is treated as 1/η), trilinear from the table."""
    eta = np.asarray(eta, dtype=np.float64)
    eta = np.where(eta < 1.0, 1.0 / np.maximum(eta, 1e-6), eta)
    sf0 = np.sqrt(ior_to_f0(eta))
    T = _tables()
    i, fi = _lerp_idx(np.abs(mu), _MU)
    j, fj = _lerp_idx(roughness, _R)
    k, fk = _lerp_idx(np.minimum(sf0, _SF0[-2]), _SF0)
    out = 0.0
    for di, wi_ in ((0, 1 - fi), (1, fi)):
        for dj, wj in ((0, 1 - fj), (1, fj)):
            for dk, wk in ((0, 1 - fk), (1, fk)):
                out = out + wi_ * wj * wk * T[i + di, j + dj, k + dk]
    return out


def ggx_albedo_white(mu, roughness):
    """Single-scattering GGX albedo with F = 1, E(μ, α)."""
    T = _tables()[:, :, -1]
    i, fi = _lerp_idx(np.abs(mu), _MU)
    j, fj = _lerp_idx(roughness, _R)
    return ((1 - fi) * (1 - fj) * T[i, j] + fi * (1 - fj) * T[i + 1, j]
            + (1 - fi) * fj * T[i, j + 1] + fi * fj * T[i + 1, j + 1])


_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)
_GL_MU = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


@_nb.njit(**_NJF)
def _nb_interp_at(x, xb, xo, fb, fo, n, sb, so):
    """``np.interp(x, xp, fp)`` for one value, ``xp = xb[xo:xo + n]``, ``fp = fb[fo:fo + n]`` (the
    same arithmetic as numpy's: ends held, exact at nodes). ``sb[so:so + n - 1]``: the cells'
    slopes computed as numpy's, (fp[j + 1] − fp[j])/(xp[j + 1] − xp[j]), or ``so`` < 0 to compute
    them here."""
    if x > xb[xo + n - 1]:
        return fb[fo + n - 1]
    if x < xb[xo]:
        return fb[fo]
    j = -1                             # the last j with xp[j] <= x (xp increasing), without branches
    for t in range(n):
        j += 1 if xb[xo + t] <= x else 0
    if j == n - 1 or xb[xo + j] == x:
        return fb[fo + j]
    if so >= 0:
        slope = sb[so + j]
    else:
        slope = (fb[fo + j + 1] - fb[fo + j]) / (xb[xo + j + 1] - xb[xo + j])
    res = slope * (x - xb[xo + j]) + fb[fo + j]
    if math.isnan(res):
        res = slope * (x - xb[xo + j + 1]) + fb[fo + j + 1]
        if math.isnan(res) and fb[fo + j] == fb[fo + j + 1]:
            res = fb[fo + j]
    return res


@_nb.njit(**_NJF)
def _nb_interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one value."""
    return _nb_interp_at(x, xp, 0, fp, 0, xp.shape[0], fp, -1)


@_nb.njit(**_NJF)
def _nb_ggx_albedo_avg(R, A, r):
    """:func:`ggx_albedo_avg` of one roughness (``R``, ``A``: the roughness axis and :func:`_avg_table`)."""
    return _nb_interp(min(max(r, R[0]), R[R.shape[0] - 1]), R, A)


@_nb.njit(**_NJF)
def _nb_ggx_albedo_avg_points(R, A, r, out):
    for p in range(r.shape[0]):
        out[p] = _nb_ggx_albedo_avg(R, A, r[p])


def ggx_albedo_avg(roughness):
    """Cosine-weighted hemispherical average 2∫E(μ)μ dμ, (N,) (32-point Gauss–Legendre in μ of the
    bilinear table, which is linear in roughness between the table's nodes: see :func:`_avg_table`)."""
    r = np.ascontiguousarray(np.asarray(roughness, dtype=np.float64).ravel())
    out = np.empty(r.shape[0])
    _nb_ggx_albedo_avg_points(_R, _avg_table(), r, out)
    return out


def fresnel_avg(fresnel_of_mu, n):
    """2∫F(μ)μ dμ of an (N,)→(N, 3) Fresnel function, by 32-point Gauss–Legendre."""
    acc = np.zeros((n, 3))
    for x, w in zip(_GL_MU, _GL_W):
        acc += 2.0 * w * x * fresnel_of_mu(np.full(n, x))
    return acc


def kulla_conty(wo, wi, roughness, f_avg):
    """Kulla–Conty multiple-scattering lobe × cos θi (reciprocal; restores the
    energy GGX single scattering loses, tinted by the average Fresnel)."""
    mo, mi = wo[:, 2], wi[:, 2]
    ok = (mo > 0) & (mi > 0)
    eo = ggx_albedo_white(mo, roughness)
    ei = ggx_albedo_white(mi, roughness)
    eavg = ggx_albedo_avg(roughness)
    shape = (1.0 - eo) * (1.0 - ei) / (np.pi * np.maximum(1.0 - eavg, 1e-6))
    fms = f_avg * f_avg * eavg[:, None] / (1.0 - f_avg * (1.0 - eavg[:, None]))
    return np.where(ok[:, None], fms * (shape * np.maximum(mi, 0.0))[:, None], 0.0)


# ------------------------------------------------- parameters & quadrature --

try:  # installed as usdsmits.converters
    from ..errors import SmitsError
except ImportError:  # loaded from the repository root as converters.*
    from usdsmits.errors import SmitsError


def prepare_fields(model, params, spec):
    """Validate and broadcast the fields of a params dataclass.

    ``spec``: {field: (kind, lo, hi)} with kind 'float', 'color' or 'bool'.
    Returns ({field: array (N,) or (N, 3)}, N). Raises SmitsError naming the
    field for a bad shape, a non-finite value or a value out of range."""
    raw = {}
    n = 1
    for name, (kind, lo, hi) in spec.items():
        v = getattr(params, name)
        try:
            a = np.asarray(v, dtype=bool if kind == "bool" else np.float64)
        except (TypeError, ValueError) as exc:
            raise SmitsError(f"{model}.{name}: not a number ({v!r})") from exc
        if kind == "color":
            if a.ndim == 0:
                a = np.full(3, float(a))
            if a.shape[-1] != 3 or a.ndim > 2:
                raise SmitsError(f"{model}.{name}: expected a color (3,) or (N, 3), got shape {a.shape}")
            a = a.reshape(-1, 3)
        else:
            if a.ndim > 1:
                raise SmitsError(f"{model}.{name}: expected a scalar or (N,), got shape {a.shape}")
            a = a.reshape(-1)
        if kind != "bool":
            if not np.all(np.isfinite(a)):
                raise SmitsError(f"{model}.{name}: must be finite, got {v!r}")
            if (lo is not None and np.any(a < lo)) or (hi is not None and np.any(a > hi)):
                raise SmitsError(f"{model}.{name}: must lie in [{lo}, {hi}], got {v!r}")
        if a.shape[0] != 1:
            if n not in (1, a.shape[0]):
                raise SmitsError(f"{model}.{name}: {a.shape[0]} values do not match {n} points")
            n = a.shape[0]
        raw[name] = a
    out = {k: (np.broadcast_to(a, (n,) + a.shape[1:]) if a.shape[0] == 1 else a) for k, a in raw.items()}
    return out, n


def directions(v, name, n=None):
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise SmitsError(f"{name}: expected (N, 3) directions, got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise SmitsError(f"{name}: directions must be finite")
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise SmitsError(f"{name}: zero-length direction")
    return a / norm


def pair(q, n, *dirs):
    """Broadcast params (n points) and direction arrays to a common count."""
    m = max([n] + [d.shape[0] for d in dirs])
    for d, nm in zip(dirs, ("wo", "wi")):
        if d.shape[0] not in (1, m):
            raise SmitsError(f"{nm}: {d.shape[0]} directions do not match {m}")
    if n not in (1, m):
        raise SmitsError(f"params: {n} points do not pair with {m} directions")
    q = {k: (np.broadcast_to(v[:1], (m,) + v.shape[1:]) if v.shape[0] != m else v) for k, v in q.items()}
    return q, m, [np.broadcast_to(d, (m, 3)) for d in dirs]


def flip_z(w):
    return w * np.array([1.0, 1.0, -1.0])


def sample_strategy(kind, wo, alpha, eta, m):
    """Deterministic directions wi (N, S, 3) and their solid-angle density (N, S)."""
    n = wo.shape[0]
    if kind == "cos":
        d, p = cosine_grid(n, m)
        return d, p
    h, dv = vndf_grid(wo, alpha, m)
    coh = np.maximum(np.sum(wo[:, None, :] * h, -1), 1e-12)
    if kind in ("refl", "thin"):
        wi = 2.0 * coh[..., None] * h - wo[:, None, :]
        pdf = dv / (4.0 * coh)
        if kind == "thin":
            wi = flip_z(wi)
        return wi, pdf
    # refraction
    S = h.shape[1]
    e = np.repeat(eta, S)
    wi, valid = refract(np.repeat(wo, S, axis=0), h.reshape(-1, 3), e)
    wi = wi.reshape(n, S, 3)
    cih = np.sum(wi * h, -1)
    jac = (eta[:, None] ** 2) * np.abs(cih) / ((coh + eta[:, None] * cih) ** 2 + 1e-12)
    pdf = np.where(valid.reshape(n, S), dv * jac, 0.0)
    return wi, pdf


def integrate(components, names, strategy_of, q, wo, m, chunk=60000):
    """Directional albedo by per-component deterministic quadrature.

    ``components(q, wo, wi, only)`` → {name: (N, 3)} for each of ``names``; ``strategy_of(q, name)``
    → (kind, alpha (N,), eta (N,)), kind per point being one of 'cos', 'refl',
    'thin', 'refr' (a kind array allowed). Returns (reflected, transmitted)."""
    n = wo.shape[0]
    refl = np.zeros((n, 3))
    trans = np.zeros((n, 3))
    S = m * m
    step = max(1, chunk // S)
    for lo in range(0, n, step):
        sl = slice(lo, min(n, lo + step))
        qs = {k: v[sl] for k, v in q.items()}
        w = wo[sl]
        k = w.shape[0]
        idx = np.repeat(np.arange(k), S)
        qr = {kk: v[idx] for kk, v in qs.items()}
        wor = np.repeat(w, S, axis=0)
        for name in names:
            kinds, alpha, eta = strategy_of(qs, name)
            kinds = np.broadcast_to(np.asarray(kinds), (k,))
            wi = np.zeros((k, S, 3))
            pdf = np.zeros((k, S))
            for kind in np.unique(kinds):
                sel = kinds == kind
                d, p = sample_strategy(str(kind), w[sel], alpha[sel], eta[sel], m)
                wi[sel] = d
                pdf[sel] = p
            wif = wi.reshape(-1, 3)
            nrm = np.linalg.norm(wif, axis=1, keepdims=True)
            wif = wif / np.maximum(nrm, 1e-12)
            f = components(qr, wor, wif, name)[name]
            pf = pdf.reshape(-1)
            est = np.where((pf > 1e-300)[:, None], f / np.maximum(pf, 1e-300)[:, None], 0.0)
            est = est.reshape(k, S, 3).mean(axis=1)
            down = (wi[..., 2] < 0).reshape(k, S)
            if np.all(down) or name == "trans":
                trans[sl] += est
            else:
                refl[sl] += est
    return refl, trans
