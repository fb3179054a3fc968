"""The anisotropic highlight normalization table (usdsmits.model.aniso_norm).

The albedo check uses its own quadrature, written here from the formulas of
DESIGN §3 and independent of the generator's (which integrates in the
sampler's variables) and of usdsmits.eval_bsdf: half vectors on a uniform
azimuth grid times a Gauss–Legendre radial grid in √u (u = sin²θh) scaled to
the lobe's width along each azimuth, D evaluated directly, wi = reflect(wo, h).
"""

import math

import numba
import numpy as np
import pytest

from usdsmits.model.aniso_norm import (
    aniso_coords,
    aniso_norm_dir,
    aniso_norm_lookup,
    aniso_norm_numpy,
    anisotropic_table,
)
from usdsmits.model.constants import anisotropic_exponents, cone_to_exponent
from usdsmits.model.tables import highlight_tables


@numba.njit(cache=True)
def _lookup_many(table, p, b, mu, s):
    out = np.empty(p.size)
    for i in range(p.size):
        out[i] = aniso_norm_lookup(table, p[i], b[i], mu[i], s[i])
    return out


@numba.njit(cache=True)
def _dir_many(table, p, b, mu, wt, wb):
    out = np.empty(p.size)
    for i in range(p.size):
        out[i] = aniso_norm_dir(table, p[i], b[i], mu[i], wt[i], wb[i])
    return out


def _s_of(b_signed, wt, wb):
    sb = (np.abs(wb) + 0.5e-12) / (np.abs(wt) + np.abs(wb) + 1e-12)
    return np.where(b_signed < 0, 1.0 - sb, sb)


def test_lookup_matches_numpy_reference():
    tab = anisotropic_table()
    rng = np.random.default_rng(1)
    n = 4000
    p = rng.uniform(-2.0, tab.n_p + 1.0, n)  # includes out-of-range rows (clamped)
    b = rng.uniform(-0.1, 1.1, n)
    mu = rng.uniform(-0.05, 1.05, n) ** 2
    s = rng.uniform(-0.1, 1.1, n)
    # exact node values and the x = 1, s = 1 edges
    p[:4] = [0, tab.n_p - 1, 3, 10]
    b[:4] = [0, 1, 0.5, 1]
    mu[:4] = [1.0, 1.0, tab.x[5] ** 2, 1e-3]
    s[:4] = [0, 1, 1, 0.5]
    ref = aniso_norm_numpy(tab.table, p, b, mu, s)
    got64 = _lookup_many(tab.grid(np.float64), p, b, mu, s)
    np.testing.assert_allclose(got64, ref, rtol=1e-10)
    t32 = tab.grid(np.float32)
    got32 = _lookup_many(t32, p.astype(np.float32), b.astype(np.float32), mu.astype(np.float32), s.astype(np.float32))
    np.testing.assert_allclose(got32, ref, rtol=2e-5)
    # per-direction helper: the sign of b_signed picks the wide axis
    wt = rng.normal(size=n)
    wb = rng.normal(size=n)
    bs = np.where(rng.random(n) < 0.5, -1.0, 1.0) * np.clip(b, 0, 1)
    got = _dir_many(tab.table, p, bs, mu, wt, wb)
    np.testing.assert_allclose(got, aniso_norm_numpy(tab.table, p, np.abs(bs), mu, _s_of(bs, wt, wb)), rtol=1e-10)
    np.testing.assert_allclose(_dir_many(tab.table, p, -bs, mu, wb, wt), got, rtol=1e-10)


def test_coords_of_layer_lobes():
    tab = anisotropic_table()
    # the table's node exponents map to integer rows
    g = np.exp(tab.log_p)
    pc, bs = tab.coords(g, g)
    np.testing.assert_allclose(pc, np.arange(tab.n_p), atol=1e-9)
    assert np.all(bs == 0)
    p = float(cone_to_exponent(10.0))
    for a in (-1.0, -0.5, 0.0, 0.25, 0.75):
        p_t, p_b = anisotropic_exponents(p, a)
        pc, bs = tab.coords(p_t, p_b)
        pc_iso, _ = tab.coords(p, p)
        assert abs(pc - pc_iso) < 1e-9  # unclipped: √(p_t p_b) = p
        assert abs(bs - math.copysign(-math.log10(1 - 0.9 * abs(a)), a if a else 1.0)) < 1e-12


def test_isotropic_slice_matches_highlight_table():
    tab = anisotropic_table()
    iso = highlight_tables()
    n_iso = tab.table[:, 0, 1:, :] / tab.x[None, 1:, None]  # N at the β = 0 nodes, x > 0
    mu = tab.x[1:] ** 2
    view = mu >= 0.087  # views up to 85°
    # no azimuth dependence at β = 0 (up to the quadrature, least accurate at grazing)
    spread = np.abs(n_iso / n_iso[:, :, :1] - 1)
    assert spread[:, view].max() < 1e-4
    assert spread.max() < 5e-3
    # the isotropic table at the same (p, μ): its x grid contains ours, p is interpolated
    rows = (tab.log_p - iso.log_p_min) / iso.log_p_step
    ix = np.rint(tab.x[1:] * (iso.n_x - 1)).astype(int)
    assert np.allclose(iso.x[ix], tab.x[1:])
    i0 = np.clip(np.floor(rows).astype(int), 0, iso.n_p - 2)
    f = (rows - i0)[:, None]
    ref = iso.norm[i0][:, ix] * (1 - f) + iso.norm[i0 + 1][:, ix] * f
    rel = np.abs(n_iso[:, :, 0] / ref - 1)
    # Both tables solve the same problem, each self-consistently with its own
    # interpolation (N·x on 65 x nodes here, N on 257 there; the reference is
    # also interpolated in ln p): they agree to ~1e-4 (worst: 50° cones),
    # 4e-4 down to 85°, less at the last grazing nodes.
    assert np.median(rel[:, mu >= 0.25]) < 2e-5
    assert rel[:, mu >= 0.25].max() < 2e-4
    assert rel[:, view].max() < 5e-4
    assert rel.max() < 3e-2


def _albedo(tab, p_t, p_b, wo, n_phi=256, n_r=160):
    """∫ G·N(wi)·N(wo)·μi dωi for each row of wo (tangent-frame coordinates)."""
    p_coord, b_signed = tab.coords(p_t, p_b)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    r, wr = np.polynomial.legendre.leggauss(n_r)
    r = 0.5 * (r + 1)
    wr = 0.5 * wr
    cp, sp = np.cos(phi), np.sin(phi)
    umax = np.minimum(1.0, 30.0 / (p_t * cp ** 2 + p_b * sp ** 2))
    u = umax[:, None] * r[None, :] ** 2
    du = umax[:, None] * 2 * r[None, :] * wr[None, :]
    sh, ch = np.sqrt(u), np.sqrt(1 - u)
    ht, hb = sh * cp[:, None], sh * sp[:, None]
    g = math.sqrt(p_t * p_b)
    e = p_t * ht ** 2 + p_b * hb ** 2
    q = np.where(u > 0, e / np.maximum(u, 1e-300), g)
    D = g * np.exp(-e) / (np.pi * -np.expm1(-q))
    dwh = du * (2 * np.pi / n_phi) / (2 * ch)  # dωh = du dφ / (2 cosθh)
    ht, hb, hn, D, dwh = (v.ravel() for v in (ht, hb, ch, D, dwh))
    out = np.empty(len(wo))
    for k, (ot, ob, on) in enumerate(wo):
        hwo = ht * ot + hb * ob + hn * on
        it, ib, mi = 2 * hwo * ht - ot, 2 * hwo * hb - ob, 2 * hwo * hn - on
        ok = (hwo > 0) & (mi > 0)
        mi = mi[ok]
        G = D[ok] / (4 * (mi + on - mi * on))
        ni = aniso_norm_numpy(tab.table, p_coord, abs(b_signed), mi, _s_of(b_signed, it[ok], ib[ok]))
        no = aniso_norm_numpy(tab.table, p_coord, abs(b_signed), on, _s_of(b_signed, ot, ob))
        out[k] = np.sum(G * ni * no * mi * 4 * hwo[ok] * dwh[ok])  # dωi = 4|h·wo| dωh
    return out


def _views(thetas, phis):
    wo = [(0.0, 0.0, 1.0)]
    for th in np.radians(thetas):
        for ph in np.radians(phis):
            wo.append((math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)))
    return np.array(wo)


def test_quadrature_is_converged():
    tab = anisotropic_table()
    wo = _views([40, 85], [0, 45, 80])
    p_t, p_b = anisotropic_exponents(cone_to_exponent(60.0), 1.0)
    a = _albedo(tab, float(p_t), float(p_b), wo)
    b = _albedo(tab, float(p_t), float(p_b), wo, n_phi=512, n_r=400)
    assert np.abs(a - b).max() < 1e-4


@pytest.mark.parametrize("a", [-1.0, -0.75, -0.5, -0.25, 0.25, 0.5, 0.75, 1.0])
def test_albedo_band(a):
    tab = anisotropic_table()
    wo = _views([30, 60, 75, 85], [0, 30, 60, 80, 135, 250])
    lo, hi = np.inf, -np.inf
    for cone in (0.1, 0.5, 2.0, 8.0, 25.0, 60.0, 120.0):
        p_t, p_b = anisotropic_exponents(cone_to_exponent(cone), a)
        alb = _albedo(tab, float(p_t), float(p_b), wo)
        lo, hi = min(lo, alb.min()), max(hi, alb.max())
    assert 0.97 <= lo and hi <= 1.001, (lo, hi)
