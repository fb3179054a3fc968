"""Numba kernels: eval, pdf and sample of a lobe set (DESIGN §3).

The kernels work on structure-of-arrays inputs (separate x, y, z arrays) and a
field array ``F`` of shape (rows, P) laid out as in :mod:`.layout`; P is 1
when one lobe set is shared by the whole batch and N when every point has its
own. They are compiled for float32 (the default) and float64 (reference work).

One lobe, one place: each lobe kind has a value function and a pdf function
next to its sampler. The per-point loop (:func:`eval_pdf_points`) serves
every case.

``exp_neg`` is an inlined polynomial exp for non-positive arguments: pip's
numba has no vectorized ``exp`` (no SVML), and this one vectorizes.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from usdsmits.model import layout as L
from usdsmits.model.aniso_norm import aniso_norm_dir

__all__ = [
    "exp_neg",
    "eval_pdf_points",
    "sample_points",
    "albedo_points",
]

INV_PI = 1.0 / math.pi
INV_2PI = 0.5 / math.pi
TWO_PI = 2.0 * math.pi
LOG2E = 1.4426950408889634
LN2 = 0.6931471805599453
DIFFUSE_AVERAGE = 20.0 / 21.0  # ∫(1 − (1 − μ)⁵)·2μ dμ

_jit = dict(cache=True, nogil=True, fastmath=True, error_model="numpy")
# small helpers used inside vectorized loops are inlined at the numba IR level:
# an out-of-line call in a loop body stops LLVM from vectorizing it
_inline = dict(_jit, inline="always")
_SLOT_KIND = np.array(L.SLOT_KIND, dtype=np.int32)


@numba.njit(**_inline)
def exp_neg(x):
    """exp(x) for x ≤ 0 (clamped at −87), relative error below 1e-8."""
    x = min(max(x, -87.0), 0.0)
    t = x * LOG2E
    n = math.floor(t + 0.5)
    y = (t - n) * LN2
    p = 1.0 + y * (1.0 + y * (0.5 + y * (1.0 / 6.0 + y * (1.0 / 24.0 + y * (
        1.0 / 120.0 + y * (1.0 / 720.0 + y * (1.0 / 5040.0)))))))
    m = int(-n)
    s = 1.0
    s *= 0.5 if m & 1 else 1.0
    s *= 0.25 if m & 2 else 1.0
    s *= 0.0625 if m & 4 else 1.0
    s *= 0.00390625 if m & 8 else 1.0
    s *= 1.52587890625e-05 if m & 16 else 1.0
    s *= 2.3283064365386963e-10 if m & 32 else 1.0
    s *= 5.421010862427522e-20 if m & 64 else 1.0
    return p * s


@numba.njit(**_inline)
def pow5(x):
    x2 = x * x
    return x2 * x2 * x


@numba.njit(**_inline)
def table_lookup(tab, coord, mu):
    """Bilinear lookup of a (log p, √μ) table; ``coord`` is the fractional p row."""
    n_p, n_x = tab.shape
    c = min(max(coord, 0.0), n_p - 1.000001)
    jp = int(c)
    g = c - jp
    x = math.sqrt(min(max(mu, 0.0), 1.0)) * (n_x - 1)
    ix = min(int(x), n_x - 2)
    f = x - ix
    lo = tab[jp, ix] * (1.0 - f) + tab[jp, ix + 1] * f
    hi = tab[jp + 1, ix] * (1.0 - f) + tab[jp + 1, ix + 1] * f
    return lo * (1.0 - g) + hi * g


# --- diffuse -----------------------------------------------------------------

@numba.njit(**_jit)
def diffuse_factor(mo, mi):
    """(1 − (1 − μo)⁵)(1 − (1 − μi)⁵) · μi/π, and μi/π; zero below either horizon."""
    if mo <= 0.0 or mi <= 0.0:
        return 0.0, 0.0
    go = 1.0 - pow5(1.0 - mo)
    gi = 1.0 - pow5(1.0 - mi)
    k = mi * INV_PI
    return go * gi * k, k


@numba.njit(**_jit)
def cosine_pdf(mi):
    return mi * INV_PI if mi > 0.0 else 0.0


@numba.njit(**_inline)
def sample_cosine(u1, u2, nx, ny, nz):
    """Cosine-weighted direction around n (Malley)."""
    r = math.sqrt(u1)
    phi = TWO_PI * u2
    lx = r * math.cos(phi)
    ly = r * math.sin(phi)
    lz = math.sqrt(max(0.0, 1.0 - u1))
    ax, ay, az, bx, by, bz = basis(nx, ny, nz)
    return (lx * ax + ly * bx + lz * nx, lx * ay + ly * by + lz * ny, lx * az + ly * bz + lz * nz)


@numba.njit(**_inline)
def basis(nx, ny, nz):
    """An orthonormal pair perpendicular to n (Duff et al. 2017)."""
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return (1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny)


# --- reflected highlight: normalized Gaussian dBRDF ---------------------------

@numba.njit(**_jit)
def gaussian_d(p_t, p_b, ht, hb):
    """Anisotropic Gaussian D normalized so that ∫D·(n·h) dωh = 1 exactly."""
    e = p_t * ht * ht + p_b * hb * hb
    s2 = ht * ht + hb * hb
    pg = math.sqrt(p_t * p_b)
    q = (e + pg * 1e-12) / (s2 + 1e-12)
    return pg * exp_neg(-e) * INV_PI / (1.0 - exp_neg(-q))


@numba.njit(**_jit)
def highlight_eval(p_t, p_b, coord_t, coord_b, norm_tab, aniso_tab, nx, ny, nz, tx, ty, tz, wox, woy, woz, wix, wiy, wiz):
    """Normalized lobe G·N(μi)·N(μo)·μi and the Schlick blend (1 − h·wo)⁵."""
    mo = nx * wox + ny * woy + nz * woz
    mi = nx * wix + ny * wiy + nz * wiz
    if mo <= 0.0 or mi <= 0.0:
        return 0.0, 0.0
    hx = wox + wix
    hy = woy + wiy
    hz = woz + wiz
    inv = 1.0 / math.sqrt(hx * hx + hy * hy + hz * hz)
    hx *= inv
    hy *= inv
    hz *= inv
    bx = ny * tz - nz * ty
    by = nz * tx - nx * tz
    bz = nx * ty - ny * tx
    ht = hx * tx + hy * ty + hz * tz
    hb = hx * bx + hy * by + hz * bz
    hwo = hx * wox + hy * woy + hz * woz
    d = gaussian_d(p_t, p_b, ht, hb)
    g = d / (4.0 * (mi + mo - mi * mo))
    if p_t == p_b:
        nn = table_lookup(norm_tab, coord_t, mi) * table_lookup(norm_tab, coord_t, mo)
    else:
        # anisotropic: N(μ, azimuth; p_t, p_b) from its own Sinkhorn table
        # (coord_t = row coordinate, coord_b = signed anisotropy β, see aniso_norm)
        nn = aniso_norm_dir(aniso_tab, coord_t, coord_b, mi, wix * tx + wiy * ty + wiz * tz,
                            wix * bx + wiy * by + wiz * bz) * aniso_norm_dir(
            aniso_tab, coord_t, coord_b, mo, wox * tx + woy * ty + woz * tz, wox * bx + woy * by + woz * bz)
    return g * nn * mi, pow5(max(0.0, 1.0 - hwo))


@numba.njit(**_jit)
def _half_vector_pdf(p_t, p_b, nx, ny, nz, tx, ty, tz, wox, woy, woz, wx, wy, wz):
    """Density of w = reflect(wo, h) with h ~ D(h)(n·h), either orientation of h."""
    hx = wox + wx
    hy = woy + wy
    hz = woz + wz
    l2 = hx * hx + hy * hy + hz * hz
    if l2 <= 1e-20:
        return 0.0
    inv = 1.0 / math.sqrt(l2)
    hx *= inv
    hy *= inv
    hz *= inv
    hn = hx * nx + hy * ny + hz * nz
    if hn < 0.0:
        hx = -hx
        hy = -hy
        hz = -hz
        hn = -hn
    bx = ny * tz - nz * ty
    by = nz * tx - nx * tz
    bz = nx * ty - ny * tx
    ht = hx * tx + hy * ty + hz * tz
    hb = hx * bx + hy * by + hz * bz
    hwo = abs(hx * wox + hy * woy + hz * woz)
    if hwo <= 1e-12:
        return 0.0
    return gaussian_d(p_t, p_b, ht, hb) * hn / (4.0 * hwo)


@numba.njit(**_jit)
def highlight_pdf(p_t, p_b, nx, ny, nz, tx, ty, tz, wox, woy, woz, wix, wiy, wiz):
    """Density of :func:`sample_highlight`: reflected half-vector samples folded above the horizon."""
    mi = nx * wix + ny * wiy + nz * wiz
    if mi <= 0.0:
        return 0.0
    direct = _half_vector_pdf(p_t, p_b, nx, ny, nz, tx, ty, tz, wox, woy, woz, wix, wiy, wiz)
    mx = wix - 2.0 * mi * nx
    my = wiy - 2.0 * mi * ny
    mz = wiz - 2.0 * mi * nz
    folded = _half_vector_pdf(p_t, p_b, nx, ny, nz, tx, ty, tz, wox, woy, woz, mx, my, mz)
    return direct + folded


@numba.njit(**_inline)
def sample_highlight(p_t, p_b, nx, ny, nz, tx, ty, tz, wox, woy, woz, u1, u2):
    """h from D(h)(n·h) (exact anisotropic Gaussian), wi = reflect(wo, h), folded above the horizon."""
    psi = TWO_PI * u1
    cx = math.sqrt(p_b) * math.cos(psi)
    cy = math.sqrt(p_t) * math.sin(psi)
    r = math.sqrt(cx * cx + cy * cy)
    cphi = cx / r
    sphi = cy / r
    q = p_t * cphi * cphi + p_b * sphi * sphi
    one_minus = 1.0 - exp_neg(-q)
    u = -math.log(1.0 - u2 * one_minus) / q  # sin²θh, truncated exponential on [0, 1]
    u = min(max(u, 0.0), 1.0)
    sh = math.sqrt(u)
    ch = math.sqrt(1.0 - u)
    bx = ny * tz - nz * ty
    by = nz * tx - nx * tz
    bz = nx * ty - ny * tx
    hx = sh * (cphi * tx + sphi * bx) + ch * nx
    hy = sh * (cphi * ty + sphi * by) + ch * ny
    hz = sh * (cphi * tz + sphi * bz) + ch * nz
    hwo = hx * wox + hy * woy + hz * woz
    wx = 2.0 * hwo * hx - wox
    wy = 2.0 * hwo * hy - woy
    wz = 2.0 * hwo * hz - woz
    mi = wx * nx + wy * ny + wz * nz
    if mi < 0.0:
        wx -= 2.0 * mi * nx
        wy -= 2.0 * mi * ny
        wz -= 2.0 * mi * nz
    return wx, wy, wz


# --- transmitted highlight: normalized cone (von Mises–Fisher) around the refracted direction

@numba.njit(**_inline)
def transmit_center(eta, nx, ny, nz, wox, woy, woz, mo):
    """Center of the transmitted lobe and whether it is totally reflected."""
    if eta == 1.0:
        return -wox, -woy, -woz, False
    inv = 1.0 / eta
    sin2t = (1.0 - mo * mo) * inv * inv
    if sin2t >= 1.0:
        return 2.0 * mo * nx - wox, 2.0 * mo * ny - woy, 2.0 * mo * nz - woz, True
    k = mo * inv - math.sqrt(1.0 - sin2t)
    return -wox * inv + k * nx, -woy * inv + k * ny, -woz * inv + k * nz, False


@numba.njit(**_jit)
def vmf(kappa, cos_angle):
    """von Mises–Fisher density with concentration κ = p/2 (same cone rule as the highlights)."""
    return kappa * INV_2PI / (1.0 - exp_neg(-2.0 * kappa)) * exp_neg(kappa * (cos_angle - 1.0))


@numba.njit(**_jit)
def transmit_value_pdf(p, eta, nx, ny, nz, wox, woy, woz, wix, wiy, wiz):
    """(lobe value, pdf) of a transmitted highlight; value excludes its Fresnel weight."""
    mo = nx * wox + ny * woy + nz * woz
    if mo <= 0.0:
        return 0.0, 0.0
    dx, dy, dz, tir = transmit_center(eta, nx, ny, nz, wox, woy, woz, mo)
    mi = nx * wix + ny * wiy + nz * wiz
    if (mi > 0.0) != tir or mi == 0.0:
        return 0.0, 0.0
    kappa = 0.5 * p
    value = vmf(kappa, dx * wix + dy * wiy + dz * wiz)
    mx = wix - 2.0 * mi * nx
    my = wiy - 2.0 * mi * ny
    mz = wiz - 2.0 * mi * nz
    return value, value + vmf(kappa, dx * mx + dy * my + dz * mz)


@numba.njit(**_inline)
def sample_transmit(p, eta, nx, ny, nz, wox, woy, woz, u1, u2):
    mo = nx * wox + ny * woy + nz * woz
    dx, dy, dz, tir = transmit_center(eta, nx, ny, nz, wox, woy, woz, max(mo, 0.0))
    kappa = 0.5 * p
    c = 1.0 + math.log(u1 + (1.0 - u1) * exp_neg(-2.0 * kappa)) / kappa
    c = min(max(c, -1.0), 1.0)
    s = math.sqrt(max(0.0, 1.0 - c * c))
    phi = TWO_PI * u2
    ax, ay, az, bx, by, bz = basis(dx, dy, dz)
    cp = s * math.cos(phi)
    sp = s * math.sin(phi)
    wx = cp * ax + sp * bx + c * dx
    wy = cp * ay + sp * by + c * dy
    wz = cp * az + sp * bz + c * dz
    mi = wx * nx + wy * ny + wz * nz
    if (mi > 0.0) != tir:
        wx -= 2.0 * mi * nx
        wy -= 2.0 * mi * ny
        wz -= 2.0 * mi * nz
    return wx, wy, wz


# --- the lobe set -------------------------------------------------------------

@numba.njit(**_inline)
def _lobe_weight(kind, F, row, j, mo, coord_fresnel, fresnel_tab):
    """RGB weight of a slot seen from μo for lobe selection (and transmitted Fresnel)."""
    cpr = F[row, j]
    cpg = F[row + 1, j]
    cpb = F[row + 2, j]
    car = F[row + 3, j]
    cag = F[row + 4, j]
    cab = F[row + 5, j]
    if mo <= 0.0:
        return 0.0, 0.0, 0.0
    if kind == L.KIND_DIFFUSE:
        k = (1.0 - pow5(1.0 - mo)) * DIFFUSE_AVERAGE
        return cpr * k + car, cpg * k + cag, cpb * k + cab
    if kind == L.KIND_HIGHLIGHT:
        f = pow5(1.0 - mo)
    elif kind == L.KIND_TRANSMITTED_DIFFUSE:
        f = 0.0
    else:
        f = table_lookup(fresnel_tab, coord_fresnel, mo)
    return cpr + (car - cpr) * f, cpg + (cag - cpg) * f, cpb + (cab - cpb) * f


@numba.njit(**_jit)
def slot_value_pdf(kind, F, row, fr, j, sgn, same_side, norm_tab, fresnel_tab, aniso_tab,
                   wox, woy, woz, wix, wiy, wiz, want_pdf):
    """One slot: value (rgb), selection weight and the slot's own sampling pdf."""
    nx = sgn * F[fr, j]
    ny = sgn * F[fr + 1, j]
    nz = sgn * F[fr + 2, j]
    mo = nx * wox + ny * woy + nz * woz
    mi = nx * wix + ny * wiy + nz * wiz
    coord = F[row + L.F_TABLE, j]
    sr, sg, sb = _lobe_weight(kind, F, row, j, mo, coord, fresnel_tab)
    sel = max((sr + sg + sb) * (1.0 / 3.0), 0.0)
    vr = 0.0
    vg = 0.0
    vb = 0.0
    lpdf = 0.0
    if kind == L.KIND_DIFFUSE:
        fac, k = diffuse_factor(mo, mi)
        if same_side:
            vr = F[row, j] * fac + F[row + 3, j] * k
            vg = F[row + 1, j] * fac + F[row + 4, j] * k
            vb = F[row + 2, j] * fac + F[row + 5, j] * k
        lpdf = cosine_pdf(mi)
    elif kind == L.KIND_HIGHLIGHT:
        tx = F[fr + 3, j]
        ty = F[fr + 4, j]
        tz = F[fr + 5, j]
        p_t = F[row + L.F_P_T, j]
        p_b = F[row + L.F_P_B, j]
        if same_side:
            lobe, f5 = highlight_eval(p_t, p_b, coord, F[row + L.F_ETA, j], norm_tab, aniso_tab, nx, ny, nz, tx, ty, tz,
                                      wox, woy, woz, wix, wiy, wiz)
            vr = lobe * (F[row, j] + (F[row + 3, j] - F[row, j]) * f5)
            vg = lobe * (F[row + 1, j] + (F[row + 4, j] - F[row + 1, j]) * f5)
            vb = lobe * (F[row + 2, j] + (F[row + 5, j] - F[row + 2, j]) * f5)
        if want_pdf and sel > 0.0:
            lpdf = highlight_pdf(p_t, p_b, nx, ny, nz, tx, ty, tz, wox, woy, woz, wix, wiy, wiz)
    elif kind == L.KIND_TRANSMITTED_DIFFUSE:
        if (not same_side) and mo > 0.0:
            k_t = max(-mi, 0.0) * INV_PI
            vr = F[row, j] * k_t
            vg = F[row + 1, j] * k_t
            vb = F[row + 2, j] * k_t
        lpdf = cosine_pdf(-mi)
    else:
        value, lpdf = transmit_value_pdf(F[row + L.F_P_T, j], F[row + L.F_ETA, j], nx, ny, nz,
                                         wox, woy, woz, wix, wiy, wiz)
        if (mi > 0.0) == same_side:
            vr = value * sr
            vg = value * sg
            vb = value * sb
    return vr, vg, vb, sel, lpdf


@numba.njit(**_jit)
def eval_pdf_point(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, j,
                   wox, woy, woz, wix, wiy, wiz, want_pdf=True):
    """BSDF·|cos θi| (rgb) and the sampling pdf of one point's lobe set."""
    fo = F[0, j] * wox + F[1, j] * woy + F[2, j] * woz
    fi = F[0, j] * wix + F[1, j] * wiy + F[2, j] * wiz
    sgn = 1.0 if fo >= 0.0 else -1.0
    base = 0 if fo >= 0.0 else L.SLOTS_PER_FACE
    same_side = (fo >= 0.0) == (fi >= 0.0)
    vr = 0.0
    vg = 0.0
    vb = 0.0
    pdf = 0.0
    total = 0.0
    for k in range(L.SLOTS_PER_FACE):
        row = slot_row[base + k]
        if row < 0:
            continue
        r, g, b, sel, lpdf = slot_value_pdf(_SLOT_KIND[k], F, row, slot_frame[base + k], j, sgn, same_side,
                                            norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz, want_pdf)
        vr += r
        vg += g
        vb += b
        total += sel
        pdf += sel * lpdf
    if total > 0.0:
        pdf /= total
    else:
        pdf = 0.0
    return vr, vg, vb, pdf


@numba.njit(**_inline)
def _selection(F, slot_row, slot_frame, fresnel_tab, j, base, k, sgn, wox, woy, woz):
    row = slot_row[base + k]
    if row < 0:
        return 0.0
    fr = slot_frame[base + k]
    mo = sgn * (F[fr, j] * wox + F[fr + 1, j] * woy + F[fr + 2, j] * woz)
    sr, sg, sb = _lobe_weight(_SLOT_KIND[k], F, row, j, mo, F[row + L.F_TABLE, j], fresnel_tab)
    return max((sr + sg + sb) * (1.0 / 3.0), 0.0)


@numba.njit(**_inline)
def sample_direction(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, j, wox, woy, woz, u0, u1, u2):
    """Choose a lobe with probability ∝ its weight at μo and sample wi from it: (wi, slot id or −1)."""
    fo = F[0, j] * wox + F[1, j] * woy + F[2, j] * woz
    sgn = 1.0 if fo >= 0.0 else -1.0
    base = 0 if fo >= 0.0 else L.SLOTS_PER_FACE
    # two passes over the slots (total, then the pick) rather than a per-point array
    total = 0.0
    for k in range(L.SLOTS_PER_FACE):
        total += _selection(F, slot_row, slot_frame, fresnel_tab, j, base, k, sgn, wox, woy, woz)
    if total <= 0.0:
        return 0.0, 0.0, 1.0, -1
    target = u0 * total
    chosen = -1
    acc = 0.0
    for k in range(L.SLOTS_PER_FACE):
        sel = _selection(F, slot_row, slot_frame, fresnel_tab, j, base, k, sgn, wox, woy, woz)
        if sel > 0.0:
            chosen = k
            if target < acc + sel:
                break
        acc += sel
    k = chosen
    row = slot_row[base + k]
    fr = slot_frame[base + k]
    nx = sgn * F[fr, j]
    ny = sgn * F[fr + 1, j]
    nz = sgn * F[fr + 2, j]
    kind = _SLOT_KIND[k]
    if kind == L.KIND_DIFFUSE:
        wx, wy, wz = sample_cosine(u1, u2, nx, ny, nz)
    elif kind == L.KIND_TRANSMITTED_DIFFUSE:
        wx, wy, wz = sample_cosine(u1, u2, -nx, -ny, -nz)
    elif kind == L.KIND_HIGHLIGHT:
        wx, wy, wz = sample_highlight(F[row + L.F_P_T, j], F[row + L.F_P_B, j], nx, ny, nz,
                                      F[fr + 3, j], F[fr + 4, j], F[fr + 5, j], wox, woy, woz, u1, u2)
    else:
        wx, wy, wz = sample_transmit(F[row + L.F_P_T, j], F[row + L.F_ETA, j], nx, ny, nz,
                                     wox, woy, woz, u1, u2)
    inv = 1.0 / math.sqrt(wx * wx + wy * wy + wz * wz)
    return wx * inv, wy * inv, wz * inv, base + k


@numba.njit(**_jit)
def sample_point(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, j, wox, woy, woz, u0, u1, u2):
    """One sample: (wi, weight rgb, pdf, lobe id); the scalar path used by :func:`albedo_points`."""
    wx, wy, wz, lobe = sample_direction(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, j,
                                        wox, woy, woz, u0, u1, u2)
    if lobe < 0:
        return 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1
    vr, vg, vb, pdf = eval_pdf_point(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, j,
                                     wox, woy, woz, wx, wy, wz)
    if pdf <= 0.0:
        return wx, wy, wz, 0.0, 0.0, 0.0, 0.0, lobe
    inv_pdf = 1.0 / pdf
    return wx, wy, wz, vr * inv_pdf, vg * inv_pdf, vb * inv_pdf, pdf, lobe


@numba.njit(parallel=True, **_jit)
def sample_directions(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, u0, u1, u2,
                      wix, wiy, wiz, lobe):
    n = wox.size
    stride = 1 if F.shape[1] > 1 else 0
    for i in numba.prange(n):
        wix[i], wiy[i], wiz[i], lobe[i] = sample_direction(
            F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, i * stride, wox[i], woy[i], woz[i],
            u0[i], u1[i], u2[i])


@numba.njit(parallel=True, **_jit)
def _weights(w_r, w_g, w_b, pdf, lobe):
    for i in numba.prange(pdf.size):
        ok = pdf[i] > 0.0 and lobe[i] >= 0
        inv = 1.0 / pdf[i] if ok else 0.0
        w_r[i] *= inv
        w_g[i] *= inv
        w_b[i] *= inv
        if not ok:
            pdf[i] = 0.0


def sample_points(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, u0, u1, u2,
                  wix, wiy, wiz, w_r, w_g, w_b, pdf, lobe):
    """Sample N directions (scalar per point), then f and pdf of all of them through the vectorized
    :func:`eval_pdf_chunked`; weight = f·|cos|/pdf."""
    sample_directions(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, u0, u1, u2,
                      wix, wiy, wiz, lobe)
    eval_pdf_chunked(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz,
                     w_r, w_g, w_b, pdf, True)
    _weights(w_r, w_g, w_b, pdf, lobe)


@numba.njit(parallel=True, **_jit)
def eval_pdf_points(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab,
                    wox, woy, woz, wix, wiy, wiz, out_r, out_g, out_b, out_pdf, want_pdf):
    n = wox.size
    stride = 1 if F.shape[1] > 1 else 0
    for i in numba.prange(n):
        vr, vg, vb, pdf = eval_pdf_point(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, i * stride,
                                         wox[i], woy[i], woz[i], wix[i], wiy[i], wiz[i], want_pdf)
        out_r[i] = vr
        out_g[i] = vg
        out_b[i] = vb
        if want_pdf:
            out_pdf[i] = pdf


@numba.njit(parallel=True, **_jit)
def albedo_points(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, samples, shifts,
                  refl, trans):
    """Directional albedo by importance sampling along a rotated Kronecker (R3) sequence."""
    n = wox.size
    stride = 1 if F.shape[1] > 1 else 0
    a1 = 0.8191725133961645
    a2 = 0.6710436067037893
    a3 = 0.5497004779019703
    for i in numba.prange(n):
        j = i * stride
        fo = F[0, j] * wox[i] + F[1, j] * woy[i] + F[2, j] * woz[i]
        rr = 0.0
        rg = 0.0
        rb = 0.0
        tr = 0.0
        tg = 0.0
        tb = 0.0
        for s in range(samples):
            u0 = (shifts[i, 0] + a1 * (s + 1)) % 1.0
            u1 = (shifts[i, 1] + a2 * (s + 1)) % 1.0
            u2 = (shifts[i, 2] + a3 * (s + 1)) % 1.0
            wx, wy, wz, xr, xg, xb, pdf, lobe = sample_point(
                F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, j, wox[i], woy[i], woz[i], u0, u1, u2)
            fi = F[0, j] * wx + F[1, j] * wy + F[2, j] * wz
            if (fi >= 0.0) == (fo >= 0.0):
                rr += xr
                rg += xg
                rb += xb
            else:
                tr += xr
                tg += xg
                tb += xb
        inv = 1.0 / samples
        refl[i, 0] = rr * inv
        refl[i, 1] = rg * inv
        refl[i, 2] = rb * inv
        trans[i, 0] = tr * inv
        trans[i, 1] = tg * inv
        trans[i, 2] = tb * inv



# --- chunked, vectorized eval/pdf ------------------------------------------------
#
# Scalar lobe code is latency bound (a chain of square roots, divisions and
# exps per lobe). The chunked kernel walks lobes outside and a chunk of points
# inside, so each inner loop is straight-line arithmetic over separate 1-D
# x/y/z arrays that LLVM vectorizes. What stops vectorization here, found the
# hard way: loops over ``range(lo, hi)`` (numba must allow negative-index
# wraparound), 2-D field loads ``F[row, i*stride]`` (no alias analysis), and
# table lookups (this LLVM emits no gathers for this CPU). So chunks are
# sliced into 1-D views iterated with ``range(m)``, lobe parameters are
# scalars (shared lobe set) or 1-D rows (per point), and the normalization
# lookups run in a short scalar pass of their own before the vectorized pass.

CHUNK = 1024


def _at(x, k):  # pragma: no cover - replaced by the overload below inside jitted code
    return x[k] if isinstance(x, np.ndarray) else x


@numba.extending.overload(_at, inline="always")
def _at_overload(x, k):
    if isinstance(x, numba.types.Array):
        return lambda x, k: x[k]
    return lambda x, k: x


@numba.njit(**_jit)
def _diffuse_vec(csr, csg, csb, cmr, cmg, cmb, nx, ny, nz, face_same, wox, woy, woz, wix, wiy, wiz,
                 out_r, out_g, out_b):
    for k in range(face_same.size):
        nxk = _at(nx, k)
        nyk = _at(ny, k)
        nzk = _at(nz, k)
        mo = nxk * wox[k] + nyk * woy[k] + nzk * woz[k]
        mi = nxk * wix[k] + nyk * wiy[k] + nzk * wiz[k]
        ok = (mo > 0.0) & (mi > 0.0)
        gg = (1.0 - pow5(1.0 - mo)) * (1.0 - pow5(1.0 - mi))
        w = face_same[k] * mi * INV_PI if ok else 0.0
        out_r[k] += w * (_at(csr, k) * gg + _at(cmr, k))
        out_g[k] += w * (_at(csg, k) * gg + _at(cmg, k))
        out_b[k] += w * (_at(csb, k) * gg + _at(cmb, k))


@numba.njit(**_jit)
def _diffuse_pdf_vec(csr, csg, csb, cmr, cmg, cmb, nx, ny, nz, face_on, wox, woy, woz, wix, wiy, wiz,
                     sel_tot, pdf_acc):
    for k in range(face_on.size):
        nxk = _at(nx, k)
        nyk = _at(ny, k)
        nzk = _at(nz, k)
        mo = nxk * wox[k] + nyk * woy[k] + nzk * woz[k]
        mi = nxk * wix[k] + nyk * wiy[k] + nzk * wiz[k]
        cs = (_at(csr, k) + _at(csg, k) + _at(csb, k)) * (1.0 / 3.0)
        cm = (_at(cmr, k) + _at(cmg, k) + _at(cmb, k)) * (1.0 / 3.0)
        sel = max(cs * (1.0 - pow5(1.0 - mo)) * DIFFUSE_AVERAGE + cm, 0.0) * face_on[k] if mo > 0.0 else 0.0
        sel_tot[k] += sel
        pdf_acc[k] += sel * mi * INV_PI if mi > 0.0 else 0.0


@numba.njit(**_jit)
def _norm_pass_row(row, nx, ny, nz, wox, woy, woz, wix, wiy, wiz, nn):
    """N(μi)·N(μo) from one lobe's 1-D table row (shared lobe set): scalar, short."""
    m = row.size - 1
    for k in range(nn.size):
        mo = min(max(nx * wox[k] + ny * woy[k] + nz * woz[k], 0.0), 1.0)
        mi = min(max(nx * wix[k] + ny * wiy[k] + nz * wiz[k], 0.0), 1.0)
        xo = math.sqrt(mo) * m
        xi = math.sqrt(mi) * m
        io = min(int(xo), m - 1)
        ii = min(int(xi), m - 1)
        fo = xo - io
        fi = xi - ii
        nn[k] = (row[ii] + (row[ii + 1] - row[ii]) * fi) * (row[io] + (row[io + 1] - row[io]) * fo)


@numba.njit(**_jit)
def _norm_pass_points(tab, coord, nx, ny, nz, wox, woy, woz, wix, wiy, wiz, nn):
    """N(μi)·N(μo) with a table coordinate per point (per-point lobe sets)."""
    for k in range(nn.size):
        mo = nx[k] * wox[k] + ny[k] * woy[k] + nz[k] * woz[k]
        mi = nx[k] * wix[k] + ny[k] * wiy[k] + nz[k] * wiz[k]
        nn[k] = table_lookup(tab, coord[k], mi) * table_lookup(tab, coord[k], mo)


@numba.njit(**_jit)
def _highlight_vec(cpr, cpg, cpb, car, cag, cab, p, nx, ny, nz, nn, face_same, wox, woy, woz, wix, wiy, wiz,
                   out_r, out_g, out_b):
    """Isotropic reflected highlight, branch free (N from the pass before)."""
    for k in range(nn.size):
        pk = _at(p, k)
        nxk = _at(nx, k)
        nyk = _at(ny, k)
        nzk = _at(nz, k)
        d4 = pk * (0.25 * INV_PI) / (1.0 - exp_neg(-pk))
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        ix = wix[k]
        iy = wiy[k]
        iz = wiz[k]
        mo = nxk * ox + nyk * oy + nzk * oz
        mi = nxk * ix + nyk * iy + nzk * iz
        hx = ox + ix
        hy = oy + iy
        hz = oz + iz
        inv = 1.0 / math.sqrt(max(hx * hx + hy * hy + hz * hz, 1e-30))
        hn = (hx * nxk + hy * nyk + hz * nzk) * inv
        hwo = (hx * ox + hy * oy + hz * oz) * inv
        d = d4 * exp_neg(-pk * max(1.0 - hn * hn, 0.0))
        ok = (mo > 0.0) & (mi > 0.0)
        lobe = d / max(mi + mo - mi * mo, 1e-30) * nn[k] * mi
        lobe = lobe * face_same[k] if ok else 0.0
        f5 = pow5(max(0.0, 1.0 - hwo))
        pr = _at(cpr, k)
        pg = _at(cpg, k)
        pb = _at(cpb, k)
        out_r[k] += lobe * (pr + (_at(car, k) - pr) * f5)
        out_g[k] += lobe * (pg + (_at(cag, k) - pg) * f5)
        out_b[k] += lobe * (pb + (_at(cab, k) - pb) * f5)


@numba.njit(**_jit)
def _highlight_pdf_vec(cpr, cpg, cpb, car, cag, cab, p, nx, ny, nz, face_on, wox, woy, woz, wix, wiy, wiz,
                       sel_tot, pdf_acc):
    """Selection weight and sampling pdf of an isotropic highlight (half vector + fold)."""
    for k in range(face_on.size):
        pk = _at(p, k)
        nxk = _at(nx, k)
        nyk = _at(ny, k)
        nzk = _at(nz, k)
        d4 = pk * (0.25 * INV_PI) / (1.0 - exp_neg(-pk))
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        ix = wix[k]
        iy = wiy[k]
        iz = wiz[k]
        mo = nxk * ox + nyk * oy + nzk * oz
        mi = nxk * ix + nyk * iy + nzk * iz
        hx = ox + ix
        hy = oy + iy
        hz = oz + iz
        inv = 1.0 / math.sqrt(max(hx * hx + hy * hy + hz * hz, 1e-30))
        hn = abs(hx * nxk + hy * nyk + hz * nzk) * inv
        hwo = abs(hx * ox + hy * oy + hz * oz) * inv
        direct = d4 * exp_neg(-pk * max(1.0 - hn * hn, 0.0)) * hn / max(hwo, 1e-12)
        direct = direct if hwo > 1e-12 else 0.0
        fx = ix - 2.0 * mi * nxk
        fy = iy - 2.0 * mi * nyk
        fz = iz - 2.0 * mi * nzk
        gx = ox + fx
        gy = oy + fy
        gz = oz + fz
        ginv = 1.0 / math.sqrt(max(gx * gx + gy * gy + gz * gz, 1e-30))
        gn = abs(gx * nxk + gy * nyk + gz * nzk) * ginv
        gwo = abs(gx * ox + gy * oy + gz * oz) * ginv
        folded = d4 * exp_neg(-pk * max(1.0 - gn * gn, 0.0)) * gn / max(gwo, 1e-12)
        folded = folded if gwo > 1e-12 else 0.0
        lpdf = direct + folded if mi > 0.0 else 0.0
        f5o = pow5(max(0.0, 1.0 - mo))
        sel = ((_at(cpr, k) + _at(cpg, k) + _at(cpb, k)) * (1.0 - f5o)
               + (_at(car, k) + _at(cag, k) + _at(cab, k)) * f5o) * (1.0 / 3.0)
        sel = max(sel, 0.0) * face_on[k] if mo > 0.0 else 0.0
        sel_tot[k] += sel
        pdf_acc[k] += sel * lpdf


@numba.njit(**_jit)
def _generic_chunk(kind, F, row, fr, stride, sgn, lo, hi, same, face_on, norm_tab, fresnel_tab, aniso_tab,
                   wox, woy, woz, wix, wiy, wiz, out_r, out_g, out_b, sel_tot, pdf_acc, want_pdf):
    """Any slot through the scalar lobe functions (anisotropic, transmitted)."""
    for i in range(lo, hi):
        q = i - lo
        if face_on[q] == 0.0:
            continue
        r, g, b, sel, lpdf = slot_value_pdf(kind, F, row, fr, i * stride, sgn, same[q] > 0.0, norm_tab,
                                            fresnel_tab, aniso_tab, wox[i], woy[i], woz[i], wix[i], wiy[i], wiz[i],
                                            want_pdf)
        out_r[i - lo] += r
        out_g[i - lo] += g
        out_b[i - lo] += b
        sel_tot[q] += sel
        pdf_acc[q] += sel * lpdf


@numba.njit(**_jit)
def _isotropic(F, row, stride, n):
    if stride == 0:
        return F[row + L.F_P_T, 0] == F[row + L.F_P_B, 0]
    for i in range(n):
        if F[row + L.F_P_T, i] != F[row + L.F_P_B, i]:
            return False
    return True


@numba.njit(**_jit)
def _slot_chunk(kind, iso, F, row, fr, stride, sgn, lo, hi, same, on, face_same, norm_tab, fresnel_tab, aniso_tab,
                rows1d, s, wox, woy, woz, wix, wiy, wiz, a, b, c, d, e, f, o_r, o_g, o_b, sel_tot, pdf_acc, nn,
                want_pdf):
    """One slot over one chunk: vectorized for diffuse and isotropic highlights."""
    if kind == L.KIND_DIFFUSE or (kind == L.KIND_HIGHLIGHT and iso):
        if stride == 0:
            c0 = F[row, 0]
            c1 = F[row + 1, 0]
            c2 = F[row + 2, 0]
            c3 = F[row + 3, 0]
            c4 = F[row + 4, 0]
            c5 = F[row + 5, 0]
            nx = sgn * F[fr, 0]
            ny = sgn * F[fr + 1, 0]
            nz = sgn * F[fr + 2, 0]
            if kind == L.KIND_DIFFUSE:
                _diffuse_vec(c0, c1, c2, c3, c4, c5, nx, ny, nz, face_same, a, b, c, d, e, f, o_r, o_g, o_b)
                if want_pdf:
                    _diffuse_pdf_vec(c0, c1, c2, c3, c4, c5, nx, ny, nz, on, a, b, c, d, e, f, sel_tot, pdf_acc)
            else:
                p = F[row + L.F_P_T, 0]
                _norm_pass_row(rows1d[s], nx, ny, nz, a, b, c, d, e, f, nn)
                _highlight_vec(c0, c1, c2, c3, c4, c5, p, nx, ny, nz, nn, face_same, a, b, c, d, e, f, o_r, o_g, o_b)
                if want_pdf:
                    _highlight_pdf_vec(c0, c1, c2, c3, c4, c5, p, nx, ny, nz, on, a, b, c, d, e, f, sel_tot, pdf_acc)
        else:
            c0 = F[row, lo:hi]
            c1 = F[row + 1, lo:hi]
            c2 = F[row + 2, lo:hi]
            c3 = F[row + 3, lo:hi]
            c4 = F[row + 4, lo:hi]
            c5 = F[row + 5, lo:hi]
            m = hi - lo
            nx = np.empty(m, dtype=F.dtype)
            ny = np.empty(m, dtype=F.dtype)
            nz = np.empty(m, dtype=F.dtype)
            for k in range(m):
                nx[k] = sgn * F[fr, lo + k]
                ny[k] = sgn * F[fr + 1, lo + k]
                nz[k] = sgn * F[fr + 2, lo + k]
            if kind == L.KIND_DIFFUSE:
                _diffuse_vec(c0, c1, c2, c3, c4, c5, nx, ny, nz, face_same, a, b, c, d, e, f, o_r, o_g, o_b)
                if want_pdf:
                    _diffuse_pdf_vec(c0, c1, c2, c3, c4, c5, nx, ny, nz, on, a, b, c, d, e, f, sel_tot, pdf_acc)
            else:
                p = F[row + L.F_P_T, lo:hi]
                _norm_pass_points(norm_tab, F[row + L.F_TABLE, lo:hi], nx, ny, nz, a, b, c, d, e, f, nn)
                _highlight_vec(c0, c1, c2, c3, c4, c5, p, nx, ny, nz, nn, face_same, a, b, c, d, e, f, o_r, o_g, o_b)
                if want_pdf:
                    _highlight_pdf_vec(c0, c1, c2, c3, c4, c5, p, nx, ny, nz, on, a, b, c, d, e, f, sel_tot, pdf_acc)
    else:
        _generic_chunk(kind, F, row, fr, stride, sgn, lo, hi, same, on, norm_tab, fresnel_tab, aniso_tab,
                       wox, woy, woz, wix, wiy, wiz, o_r, o_g, o_b, sel_tot, pdf_acc, want_pdf)


@numba.njit(parallel=True, **_jit)
def _eval_pdf_chunked(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz,
                      out_r, out_g, out_b, out_pdf, want_pdf, stride):
    n = wox.size
    n_chunks = (n + CHUNK - 1) // CHUNK
    iso = np.zeros(L.N_SLOTS, dtype=np.bool_)
    n_x = norm_tab.shape[1]
    rows1d = np.zeros((L.N_SLOTS, n_x), dtype=F.dtype)
    for s in range(L.N_SLOTS):
        if slot_row[s] >= 0 and _SLOT_KIND[s % L.SLOTS_PER_FACE] == L.KIND_HIGHLIGHT:
            iso[s] = _isotropic(F, slot_row[s], stride, n)
            if stride == 0:
                # the shared lobe's row of the table, interpolated in log p once
                for ix in range(n_x):
                    coord = F[slot_row[s] + L.F_TABLE, 0]
                    mu = (ix / (n_x - 1)) ** 2
                    rows1d[s, ix] = table_lookup(norm_tab, coord, mu)
    for ci in numba.prange(n_chunks):
        lo = ci * CHUNK
        hi = min(n, lo + CHUNK)
        m = hi - lo
        a = wox[lo:hi]
        b = woy[lo:hi]
        c = woz[lo:hi]
        d = wix[lo:hi]
        e = wiy[lo:hi]
        f = wiz[lo:hi]
        o_r = out_r[lo:hi]
        o_g = out_g[lo:hi]
        o_b = out_b[lo:hi]
        front = np.empty(m, dtype=F.dtype)
        same = np.empty(m, dtype=F.dtype)
        sel_tot = np.zeros(m, dtype=F.dtype)
        pdf_acc = np.zeros(m, dtype=F.dtype)
        nn = np.empty(m, dtype=F.dtype)
        on = np.empty(m, dtype=F.dtype)
        face_same = np.empty(m, dtype=F.dtype)
        n_front = 0
        for k in range(m):
            j = (lo + k) * stride
            fo = F[0, j] * a[k] + F[1, j] * b[k] + F[2, j] * c[k]
            fi = F[0, j] * d[k] + F[1, j] * e[k] + F[2, j] * f[k]
            front[k] = 1.0 if fo >= 0.0 else 0.0
            same[k] = 1.0 if (fo >= 0.0) == (fi >= 0.0) else 0.0
            n_front += 1 if fo >= 0.0 else 0
            o_r[k] = 0.0
            o_g[k] = 0.0
            o_b[k] = 0.0
        for face in range(2):
            if (face == 0 and n_front == 0) or (face == 1 and n_front == m):
                continue
            sgn = 1.0 if face == 0 else -1.0
            for k in range(m):
                on[k] = front[k] if face == 0 else 1.0 - front[k]
                face_same[k] = on[k] * same[k]
            for slot in range(L.SLOTS_PER_FACE):
                s = face * L.SLOTS_PER_FACE + slot
                row = slot_row[s]
                if row < 0:
                    continue
                _slot_chunk(_SLOT_KIND[slot], iso[s], F, row, slot_frame[s], stride, sgn, lo, hi, same, on,
                            face_same, norm_tab, fresnel_tab, aniso_tab, rows1d, s, wox, woy, woz, wix, wiy, wiz,
                            a, b, c, d, e, f, o_r, o_g, o_b, sel_tot, pdf_acc, nn, want_pdf)
        if want_pdf:
            for k in range(m):
                t = sel_tot[k]
                out_pdf[lo + k] = pdf_acc[k] / t if t > 0.0 else 0.0


def eval_pdf_chunked(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz,
                     out_r, out_g, out_b, out_pdf, want_pdf):
    """Vectorized eval (and pdf) over N directions; same results as :func:`eval_pdf_points`."""
    stride = 1 if F.shape[1] > 1 else 0
    return _eval_pdf_chunked(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz,
                             out_r, out_g, out_b, out_pdf, bool(want_pdf), stride)


# --- layout conversions for the public API (parallel: single-threaded numpy copies halved the
# API's two-thread throughput) ------------------------------------------------------------

@numba.njit(parallel=True, **_jit)
def split_xyz(a, x, y, z):
    """(N, 3) or (1, 3) rows into separate x, y, z arrays of length N (broadcasting one row)."""
    n = x.size
    stride = 0 if a.shape[0] == 1 else 1
    for i in numba.prange(n):
        j = i * stride
        x[i] = a[j, 0]
        y[i] = a[j, 1]
        z[i] = a[j, 2]


@numba.njit(parallel=True, **_jit)
def join_xyz(x, y, z, out):
    """Separate x, y, z arrays into an (N, 3) array."""
    for i in numba.prange(x.size):
        out[i, 0] = x[i]
        out[i, 1] = y[i]
        out[i, 2] = z[i]

