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
import numba.extending
import numpy as np
from llvmlite import ir as llvm_ir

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


def _exponent_bits(float_type, ir_float, bits, bias, mantissa):
    """An intrinsic: 2ⁿ for an integer-valued float n in the normal range of ``float_type``, built from
    its exponent bits (vectorizes; numba's ``**`` does not)."""

    @numba.extending.intrinsic
    def pow2(typingctx, n):
        sig = float_type(float_type)

        def codegen(context, builder, signature, args):
            it = llvm_ir.IntType(bits)
            e = builder.add(builder.fptosi(args[0], it), llvm_ir.Constant(it, bias))
            return builder.bitcast(builder.shl(e, llvm_ir.Constant(it, mantissa)), ir_float)
        return sig, codegen
    return pow2


_pow2 = _exponent_bits(numba.types.float64, llvm_ir.DoubleType(), 64, 1023, 52)  # n in [−1022, 1023]
_pow2f = _exponent_bits(numba.types.float32, llvm_ir.FloatType(), 32, 127, 23)  # n in [−126, 127]


@numba.njit(**_inline)
def exp_neg(x):
    """exp(x) for x ≤ 0 (clamped at −87), relative error below 1e-8."""
    x = min(max(x, -87.0), 0.0)
    t = x * LOG2E
    n = math.floor(t + 0.5)
    y = (t - n) * LN2
    p = 1.0 + y * (1.0 + y * (0.5 + y * (1.0 / 6.0 + y * (1.0 / 24.0 + y * (
        1.0 / 120.0 + y * (1.0 / 720.0 + y * (1.0 / 5040.0)))))))
    # 2ⁿ exactly (n in [−126, 0]); a product of seven bit-selected powers of two gave the same bits
    # at twice the cost
    return p * _pow2(n)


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
    """Sample N directions (chunked, vectorized: :func:`sample_directions`), then f and pdf of all of them
    through the vectorized :func:`eval_pdf_chunked`; weight = f·|cos|/pdf. A shared float32 lobe set that
    the fused path holds goes through :func:`sample_fused32` (all three in one chunked pass)."""
    if F.shape[1] == 1 and F.dtype == np.float32 and fused_takes(F, slot_row, slot_frame):
        n_l, consts, tab = fused_plan(F, slot_row, slot_frame, norm_tab)
        sc, ids = sample_plan32(F, slot_row, slot_frame)
        mx = np.float32(norm_tab.shape[1] - 1)
        _by_chunks(F, 0, (wox, woy, woz, u0, u1, u2), (wix, wiy, wiz, w_r, w_g, w_b, pdf, lobe),
                   lambda Fc, i, o: sample_fused32(n_l, consts, tab, sc, ids, F[0, 0], F[1, 0], F[2, 0], mx, *i,
                                                   *o, numba.get_num_threads()))
        return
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
# lookups run in a short pass of their own before the vectorized pass (for a
# shared lobe set, one pass for all the highlights of a group: see below).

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


# --- shared lobe set: isotropic highlights in groups ----------------------------------------------
#
# With a lobe set shared by the batch, the isotropic highlights of one face and frame (normal,
# tangent) see the same μo, μi and half vector; only p, the table row and the colors differ. A
# collapsed stack fills more of them (2 specular + 2 reflection against 1 + 1 for one layer), so
# the work that does not depend on the lobe runs once per chunk and group, not once per lobe:
#
# - :func:`_frame_pass`: sin²θh, the Schlick blend (1 − h·wo)⁵, the geometric factor
#   μi/(μi + μo − μi·μo) (zero below either horizon or on the other face) and the table cells and
#   weights of √μo, √μi;
# - :func:`_norm_lookup`: N(μi)·N(μo) of all the group's lobes at once, times d4 (the D
#   normalization, a per-lobe constant) and the geometric factor, from a table that holds the
#   lobes' rows side by side: a point's lookups are a few vector loads (:func:`_lane_lookup`), not
#   four scalar gathers and index computations a lobe;
# - :func:`_highlight_group`: per lobe only exp(−p·sin²θh) and its colors, all lobes in one
#   vectorized loop (the frame and the outputs read once), summed in double and rounded to the
#   output type once.
#
# Cost (one thread, 10⁶ directions, this machine): the collapsed 8-layer stack's two extra
# highlights add ~2 ms to a ~14 ms kernel; one lobe at a time they added ~28 ms to ~34 ms.
# The values are those of :func:`_highlight_vec` one lobe after the other, to float32 round-off
# (float32: its own exp, :func:`_exp2_nonpos`, N not rounded to float32 on the way, and one rounding
# a group instead of one a lobe: ≤ 2 ulps; float64: the same exp as the general path, ~1e-16).
# Groups keep the slot order (a run of a face's isotropic highlights with one frame; another slot
# in between starts a new group).


@numba.njit(**_jit)
def _frame_pass(nx, ny, nz, n_x, face_same, wox, woy, woz, wix, wiy, wiz, s2, f5, geo, ii, fi, io, fo):
    """The lobe-independent part of the isotropic highlights of one frame (see above)."""
    mx = n_x - 1
    for k in range(face_same.size):
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        ix = wix[k]
        iy = wiy[k]
        iz = wiz[k]
        mo = nx * ox + ny * oy + nz * oz
        mi = nx * ix + ny * iy + nz * iz
        hx = ox + ix
        hy = oy + iy
        hz = oz + iz
        inv = 1.0 / math.sqrt(max(hx * hx + hy * hy + hz * hz, 1e-30))
        hn = (hx * nx + hy * ny + hz * nz) * inv
        hwo = (hx * ox + hy * oy + hz * oz) * inv
        s2[k] = max(1.0 - hn * hn, 0.0)
        f5[k] = pow5(max(0.0, 1.0 - hwo))
        ok = (mo > 0.0) & (mi > 0.0)
        geo[k] = face_same[k] * mi / max(mi + mo - mi * mo, 1e-30) if ok else 0.0
        xo = math.sqrt(min(max(mo, 0.0), 1.0)) * mx
        xi = math.sqrt(min(max(mi, 0.0), 1.0)) * mx
        jo = min(int(xo), mx - 1)
        ji = min(int(xi), mx - 1)
        io[k] = jo
        ii[k] = ji
        fo[k] = xo - jo
        fi[k] = xi - ji


GROUP = 4  # highlight slots of a face (the table layout of _norm_lookup assumes 4)


def _lane_lookup(lanes, scaled):
    """An intrinsic: lanes l < ``lanes`` of (tab[a+l] + tab[a+4+l]·wa)·(tab[b+l] + tab[b+4+l]·wb), times
    d4[l]·g when ``scaled`` (float64 tables, :func:`_norm_lookup`), plain for the float32 tables of the
    fused path; computed as one vector (numba runs no SLP vectorizer, and LLVM emits no gathers for this
    CPU, so lookups vectorized across points or across lobes are otherwise scalar code). No bounds
    check: the caller keeps a, b ≤ len(tab) − 8 and len(d4) ≥ lanes."""
    nb_float = numba.types.float64 if scaled else numba.types.float32
    ir_float = llvm_ir.DoubleType() if scaled else llvm_ir.FloatType()
    index = numba.types.intp if scaled else numba.types.int32

    def typed(tab, d4):
        return all(isinstance(arr, numba.types.Array) and arr.ndim == 1 and arr.layout == "C"
                   and arr.dtype == nb_float for arr in (tab, d4))

    def codegen(context, builder, signature, args):
        tab_v, a, b, wa, wb = args[:5]
        data = context.make_array(signature.args[0])(context, builder, tab_v).data
        vt = llvm_ir.VectorType(ir_float, lanes)
        i32 = llvm_ir.IntType(32)
        fast = ("fast",)

        def load(ptr, i):
            return builder.load(builder.bitcast(builder.gep(ptr, [i], inbounds=True), vt.as_pointer()),
                                align=8 if scaled else 4)

        def splat(x):
            v = builder.insert_element(llvm_ir.Constant(vt, llvm_ir.Undefined), x, llvm_ir.Constant(i32, 0))
            return builder.shuffle_vector(v, llvm_ir.Constant(vt, llvm_ir.Undefined),
                                          llvm_ir.Constant(llvm_ir.VectorType(i32, lanes), [0] * lanes))

        four = llvm_ir.Constant(a.type, 4)
        xa = builder.fadd(load(data, a), builder.fmul(load(data, builder.add(a, four)), splat(wa), flags=fast),
                          flags=fast)
        xb = builder.fadd(load(data, b), builder.fmul(load(data, builder.add(b, four)), splat(wb), flags=fast),
                          flags=fast)
        r = builder.fmul(xa, xb, flags=fast)
        if scaled:
            d4_data = context.make_array(signature.args[5])(context, builder, args[5]).data
            r = builder.fmul(r, builder.fmul(load(d4_data, llvm_ir.Constant(a.type, 0)), splat(args[6]), flags=fast),
                             flags=fast)
        return context.make_tuple(builder, signature.return_type,
                                  [builder.extract_element(r, llvm_ir.Constant(i32, l)) for l in range(lanes)])

    out = numba.types.UniTuple(nb_float, lanes)
    if scaled:
        @numba.extending.intrinsic
        def lookup(typingctx, tab, a, b, wa, wb, d4, g):
            if not typed(tab, d4):
                return None
            return out(tab, index, index, nb_float, nb_float, d4, nb_float), codegen
    else:
        @numba.extending.intrinsic
        def lookup(typingctx, tab, a, b, wa, wb):
            if not typed(tab, tab):
                return None
            return out(tab, index, index, nb_float, nb_float), codegen
    return lookup


_lookup2 = _lane_lookup(2, True)
_lookup4 = _lane_lookup(4, True)


@numba.njit(**_jit)
def _norm_lookup(n_l, tab, d4, ii, fi, io, fo, geo, nng):
    """d4·N(μi)·N(μo)·geometry of the ``n_l`` (≤ 4) lobes of a group, one pass.

    ``tab[8j:8j+8]`` holds the four lobes' table values at cell j, then their differences to cell
    j + 1, so a point's lookups are contiguous loads, done as one vector (:func:`_lane_lookup`)."""
    if n_l <= 2:
        for k in range(ii.size):
            r0, r1 = _lookup2(tab, ii[k] * 8, io[k] * 8, fi[k], fo[k], d4, geo[k])
            nng[0, k] = r0
            nng[1, k] = r1
    else:
        for k in range(ii.size):
            r0, r1, r2, r3 = _lookup4(tab, ii[k] * 8, io[k] * 8, fi[k], fo[k], d4, geo[k])
            nng[0, k] = r0
            nng[1, k] = r1
            nng[2, k] = r2
            nng[3, k] = r3


# 2^f on |f| ≤ 1/2, degree 6, relative error 1.9e-9 (minimax by Lawson iterations)
_EXP2_C = (1.000000000554173, 0.6931472057374551, 0.24022646890606045, 0.05550328776557625,
           0.00961848895869489, 0.0013399931384741803, 0.0001534581196550253)


@numba.njit(**_inline)
def _exp2_nonpos(t):
    """2^t for t ≤ 0, clamped at −87·log₂e (where :func:`exp_neg` clamps): round to nearest and a
    degree-6 minimax polynomial, relative error 2e-9 (exp_neg: 7e-9), five operations fewer."""
    t = max(t, -87.0 * LOG2E)
    n = np.rint(t)
    f = t - n
    p = _EXP2_C[0] + f * (_EXP2_C[1] + f * (_EXP2_C[2] + f * (_EXP2_C[3] + f * (_EXP2_C[4] + f * (
        _EXP2_C[5] + f * _EXP2_C[6])))))
    return p * _pow2(n)


def _lobe_exp(c, s, like):  # pragma: no cover - replaced by the overload below inside jitted code
    return math.exp(-c[6] * s)


@numba.extending.overload(_lobe_exp, inline="always")
def _lobe_exp_overload(c, s, like):
    """exp(−p·sin²θh) of a group lobe: :func:`_exp2_nonpos` for float32 outputs, :func:`exp_neg` (the
    general path's exp) for float64 ones, so that double-precision results stay those of the general
    path to ~1e-12."""
    if like.dtype == numba.types.float32:
        return lambda c, s, like: _exp2_nonpos(-c[7] * s)
    return lambda c, s, like: exp_neg(-c[6] * s)


@numba.njit(**_inline)
def _lobe_add(c, s, nng, f, r, gg, b, like):
    """(r, g, b) plus one isotropic highlight; ``c`` = (C⊥ rgb, C∥ − C⊥ rgb, p, p·log₂e), s = sin²θh ≥ 0,
    nng = d4·N(μi)·N(μo)·geometry; ``like`` the output array (its type picks the exp)."""
    lobe = _lobe_exp(c, s, like) * nng
    return r + lobe * (c[0] + c[3] * f), gg + lobe * (c[1] + c[4] * f), b + lobe * (c[2] + c[5] * f)


@numba.njit(**_jit)
def _highlight_group(n_l, c0, c1, c2, c3, s2, f5, nng, out_r, out_g, out_b):
    """The ``n_l`` lobes of a group from their frame's pass, in one loop over the points: the values of
    :func:`_highlight_vec`, summed in double and rounded to the output type once (not once a lobe).
    One loop per lobe count: a loop over the lobes inside the loop over the points does not vectorize."""
    nn0 = nng[0]
    nn1 = nng[1]
    nn2 = nng[2]
    nn3 = nng[3]
    if n_l == 1:
        for k in range(s2.size):
            s = s2[k]
            f = f5[k]
            r, gg, b = _lobe_add(c0, s, nn0[k], f, np.float64(out_r[k]), np.float64(out_g[k]),
                                 np.float64(out_b[k]), out_r)
            out_r[k] = r
            out_g[k] = gg
            out_b[k] = b
    elif n_l == 2:
        for k in range(s2.size):
            s = s2[k]
            f = f5[k]
            r, gg, b = _lobe_add(c0, s, nn0[k], f, np.float64(out_r[k]), np.float64(out_g[k]),
                                 np.float64(out_b[k]), out_r)
            r, gg, b = _lobe_add(c1, s, nn1[k], f, r, gg, b, out_r)
            out_r[k] = r
            out_g[k] = gg
            out_b[k] = b
    elif n_l == 3:
        for k in range(s2.size):
            s = s2[k]
            f = f5[k]
            r, gg, b = _lobe_add(c0, s, nn0[k], f, np.float64(out_r[k]), np.float64(out_g[k]),
                                 np.float64(out_b[k]), out_r)
            r, gg, b = _lobe_add(c1, s, nn1[k], f, r, gg, b, out_r)
            r, gg, b = _lobe_add(c2, s, nn2[k], f, r, gg, b, out_r)
            out_r[k] = r
            out_g[k] = gg
            out_b[k] = b
    else:
        for k in range(s2.size):
            s = s2[k]
            f = f5[k]
            r, gg, b = _lobe_add(c0, s, nn0[k], f, np.float64(out_r[k]), np.float64(out_g[k]),
                                 np.float64(out_b[k]), out_r)
            r, gg, b = _lobe_add(c1, s, nn1[k], f, r, gg, b, out_r)
            r, gg, b = _lobe_add(c2, s, nn2[k], f, r, gg, b, out_r)
            r, gg, b = _lobe_add(c3, s, nn3[k], f, r, gg, b, out_r)
            out_r[k] = r
            out_g[k] = gg
            out_b[k] = b


@numba.njit(**_inline)
def _group_colors(F, slot_row, grp_slots, grp_n, g, l):
    """(C⊥ rgb, C∥ − C⊥ rgb, p, p·log₂e) in double of lobe l of group g (lobe 0's if it has fewer)."""
    r = slot_row[grp_slots[g, l if l < grp_n[g] else 0]]
    cpr = F[r, 0]
    cpg = F[r + 1, 0]
    cpb = F[r + 2, 0]
    return (np.float64(cpr), np.float64(cpg), np.float64(cpb), np.float64(F[r + 3, 0] - cpr),
            np.float64(F[r + 4, 0] - cpg), np.float64(F[r + 5, 0] - cpb), np.float64(F[r + L.F_P_T, 0]),
            np.float64(F[r + L.F_P_T, 0]) * LOG2E)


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
                wox, woy, woz, wix, wiy, wiz, a, b, c, d, e, f, o_r, o_g, o_b, sel_tot, pdf_acc, nn, want_pdf):
    """One slot over one chunk: vectorized for diffuse and isotropic highlights (a shared lobe set's
    isotropic highlights go through their group instead, see :func:`_frame_pass`)."""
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
            _diffuse_vec(c0, c1, c2, c3, c4, c5, nx, ny, nz, face_same, a, b, c, d, e, f, o_r, o_g, o_b)
            if want_pdf:
                _diffuse_pdf_vec(c0, c1, c2, c3, c4, c5, nx, ny, nz, on, a, b, c, d, e, f, sel_tot, pdf_acc)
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
    # shared lobe set: isotropic highlights go in groups (see _frame_pass); d4 = p/(4π(1 − e^−p))
    shared_hl = np.zeros(L.N_SLOTS, dtype=np.bool_)
    d4 = np.zeros(L.N_SLOTS, dtype=np.float64)
    for s in range(L.N_SLOTS):
        if slot_row[s] >= 0 and _SLOT_KIND[s % L.SLOTS_PER_FACE] == L.KIND_HIGHLIGHT:
            iso[s] = _isotropic(F, slot_row[s], stride, n)
            if stride == 0:
                # the shared lobe's row of the table, interpolated in log p once
                for ix in range(n_x):
                    coord = F[slot_row[s] + L.F_TABLE, 0]
                    mu = (ix / (n_x - 1)) ** 2
                    rows1d[s, ix] = table_lookup(norm_tab, coord, mu)
                if iso[s]:
                    shared_hl[s] = True
                    p = F[slot_row[s] + L.F_P_T, 0]
                    d4[s] = p * (0.25 * INV_PI) / (1.0 - exp_neg(-p))
    # the groups: runs of one face's shared isotropic highlights with one frame, in slot order, each
    # evaluated where its first slot comes; grp_tab[g, j] = the lobes' table rows at cell j, then
    # their differences to cell j + 1 (as the per-lobe lookup took them)
    grp_first = np.full(L.N_SLOTS, -1, dtype=np.int64)
    grp_skip = np.zeros(L.N_SLOTS, dtype=np.bool_)
    grp_slots = np.zeros((L.N_SLOTS, GROUP), dtype=np.int64)
    grp_n = np.zeros(L.N_SLOTS, dtype=np.int64)
    n_groups = 0
    for face in range(2):
        cur = -1
        for slot in range(L.SLOTS_PER_FACE):
            s = face * L.SLOTS_PER_FACE + slot
            if slot_row[s] < 0:
                continue
            if not shared_hl[s]:
                cur = -1
            elif cur >= 0 and slot_frame[s] == slot_frame[grp_slots[cur, 0]] and grp_n[cur] < GROUP:
                grp_slots[cur, grp_n[cur]] = s
                grp_n[cur] += 1
                grp_skip[s] = True
            else:
                cur = n_groups
                n_groups += 1
                grp_first[s] = cur
                grp_slots[cur, 0] = s
                grp_n[cur] = 1
    grp_tab = np.zeros((max(n_groups, 1), n_x * 2 * GROUP), dtype=np.float64)
    grp_d4 = np.zeros((max(n_groups, 1), GROUP), dtype=np.float64)
    for g in range(n_groups):
        for l in range(grp_n[g]):
            s = grp_slots[g, l]
            grp_d4[g, l] = d4[s]
            for ix in range(n_x):
                grp_tab[g, ix * 2 * GROUP + l] = rows1d[s, ix]
                if ix + 1 < n_x:
                    grp_tab[g, ix * 2 * GROUP + GROUP + l] = rows1d[s, ix + 1] - rows1d[s, ix]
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
        mf = m if n_groups > 0 else 0
        frame = np.empty((5, mf), dtype=np.float64)  # sin²θh, (1 − h·wo)⁵, geometry, table weights
        cells = np.empty((2, mf), dtype=np.int32)
        nng = np.empty((GROUP, mf), dtype=np.float64)  # d4·N(μi)·N(μo)·geometry per lobe of a group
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
                if row < 0 or grp_skip[s]:
                    continue
                g = grp_first[s]
                if g >= 0:
                    fr = slot_frame[s]
                    nx = sgn * F[fr, 0]
                    ny = sgn * F[fr + 1, 0]
                    nz = sgn * F[fr + 2, 0]
                    _frame_pass(nx, ny, nz, n_x, face_same, a, b, c, d, e, f, frame[0], frame[1], frame[2],
                                cells[0], frame[3], cells[1], frame[4])
                    _norm_lookup(grp_n[g], grp_tab[g], grp_d4[g], cells[0], frame[3], cells[1], frame[4], frame[2],
                                 nng)
                    _highlight_group(grp_n[g], _group_colors(F, slot_row, grp_slots, grp_n, g, 0),
                                     _group_colors(F, slot_row, grp_slots, grp_n, g, 1),
                                     _group_colors(F, slot_row, grp_slots, grp_n, g, 2),
                                     _group_colors(F, slot_row, grp_slots, grp_n, g, 3),
                                     frame[0], frame[1], nng, o_r, o_g, o_b)
                    if want_pdf:
                        for l in range(grp_n[g]):
                            r = slot_row[grp_slots[g, l]]
                            _highlight_pdf_vec(F[r, 0], F[r + 1, 0], F[r + 2, 0], F[r + 3, 0], F[r + 4, 0],
                                               F[r + 5, 0], F[r + L.F_P_T, 0], nx, ny, nz, on, a, b, c, d, e, f,
                                               sel_tot, pdf_acc)
                    continue
                _slot_chunk(_SLOT_KIND[slot], iso[s], F, row, slot_frame[s], stride, sgn, lo, hi, same, on,
                            face_same, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz,
                            a, b, c, d, e, f, o_r, o_g, o_b, sel_tot, pdf_acc, nn, want_pdf)
        if want_pdf:
            for k in range(m):
                t = sel_tot[k]
                out_pdf[lo + k] = pdf_acc[k] / t if t > 0.0 else 0.0


def _padded_tail(F, stride, n, full, size, inputs, outputs):
    """The last partial chunk as full-size copies (its last point repeated): (F, inputs, outputs)."""
    m = n - full

    def pad(a):
        out = np.empty(size, dtype=a.dtype)
        out[:m] = a[full:]
        out[m:] = a[n - 1]
        return out

    Ft = F
    if stride:
        Ft = np.empty((F.shape[0], size), dtype=F.dtype)
        Ft[:, :m] = F[:, full:n]
        Ft[:, m:] = F[:, n - 1:n]
    return Ft, [pad(a) for a in inputs], [np.empty(size, dtype=a.dtype) for a in outputs]


def eval_pdf_chunked(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, wix, wiy, wiz,
                     out_r, out_g, out_b, out_pdf, want_pdf):
    """Vectorized eval (and pdf) over N directions; same results as :func:`eval_pdf_points`.

    A last partial chunk is padded to a full one, so every point goes through the vectorized
    loop bodies and its result does not depend on where the batch ends (see
    :func:`sample_directions`). A shared float32 lobe set that the fused path holds (see
    :func:`fused_plan`) goes through :func:`eval_fused32`."""
    stride = 1 if F.shape[1] > 1 else 0
    ins = (wox, woy, woz, wix, wiy, wiz)
    plan = fused_plan(F, slot_row, slot_frame, norm_tab) if stride == 0 and F.dtype == np.float32 else None
    fused = plan if plan is not None and plan[0] >= 0 else None
    if fused is None:
        _by_chunks(F, stride, ins, (out_r, out_g, out_b, out_pdf), lambda Fc, i, o: _eval_pdf_chunked(
            Fc, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, *i, *o, bool(want_pdf), stride))
        return
    n_l, consts, tab = fused
    face = F[:3, 0]
    mx = np.float32(norm_tab.shape[1] - 1)
    _by_chunks(F, stride, ins, (out_r, out_g, out_b, out_pdf), lambda Fc, i, o: eval_fused32(
        n_l, consts, tab, face[0], face[1], face[2], mx, *i, *o, bool(want_pdf), numba.get_num_threads()))


def _by_chunks(F, stride, inputs, outputs, run):
    """``run(F, inputs, outputs)`` over the whole chunks, then over the last partial one padded to a
    full chunk (copied back)."""
    n = inputs[0].size
    full = (n // CHUNK) * CHUNK
    if full:
        run(F, [a[:full] for a in inputs], [a[:full] for a in outputs])
    if full == n:
        return
    Ft, ins, tmp = _padded_tail(F, stride, n, full, CHUNK, inputs, outputs)
    run(Ft, ins, tmp)
    for a, b in zip(outputs, tmp):
        a[full:] = b[:n - full]

# --- shared lobe set, float32: one fused path ----------------------------------------------------
#
# The common case of the public eval (one material over a batch, no transmission, isotropic
# highlights on one frame a face) has its own path in float32 arithmetic. The grouped path above
# computes its frame in double (√ and ÷ in double are ~0.7 ns an element even vectorized) and walks
# a chunk in six passes; this one walks it in three, all float32:
#
# - :func:`_fused_frame32`: the face of each point (its constants chosen lane by lane with selects,
#   so both faces go through one loop), the diffuse lobe written to the outputs, and the highlights'
#   frame: sin²θh as |h × n|²/|h|² (no cancellation near the peak, where 1 − (h·n)² in float32 would
#   lose the exponent of a sharp lobe), (1 − h·wo)⁵, the geometric factor, the table cells of √μo, √μi;
# - :func:`_fused_lookup32`: N(μi)·N(μo) of the face's lobes from rows laid side by side (one short
#   vector load per direction, :func:`_lane_lookup`);
# - :func:`_fused_lobes32`: exp(−p·sin²θh) (:func:`_exp2f`, a float32 polynomial) and the colors;
# - with the pdf, :func:`_fused_pdf32`: the selection weights and the sampling density of
#   :func:`sample_direction` (the dot products of its half-vector Jacobians in double: they cancel where
#   the folded half vector meets wo at a right angle, and the density spikes there).
#
# Accuracy against the double paths on the same float32 inputs, random and near-mirror directions:
# eval and pdf ≤ 2e-5 relative, ≤ 8e-6 on most cases (tests/test_eval_kernels.py; the per-slot float32
# path, which takes 1 − (h·n)² in float32, is off by up to 6e-3 on a mirror). What it does not take (a
# transmitted slot, an anisotropic highlight, two highlight frames on a face, more than four
# highlights, a lobe set per point, float64) goes through the paths above.

FUSED_G = 4  # highlight lobes of a face the fused path holds
_FC = 12 + 8 * FUSED_G  # constants of a face: diffuse normal, C⊥, C∥; highlight normal; 8 per lobe


@numba.njit(**_inline)
def _exp2f(t):
    """2^t in float32 for t ≤ 0: round to nearest and a degree-5 polynomial, relative error below 3e-7
    (2 ulps); exactly 0 below 2⁻¹⁰⁰. The double paths clamp at e⁻⁸⁷ ≈ 2⁻¹²⁵·⁵ instead; in float32 that
    floor times the lobe's other factors falls into subnormal numbers, which cost ~100 cycles an
    operation here (the pdf pass of a sharp lobe over random directions ran 4× slower)."""
    c = max(t, np.float32(-100.0))
    n = np.rint(c)
    f = c - n
    p = np.float32(1.0) + f * (np.float32(0.6931472057) + f * (np.float32(0.2402264689) + f * (
        np.float32(0.0555032878) + f * (np.float32(0.0096184890) + f * np.float32(0.0013399931)))))
    return p * _pow2f(n) if t > np.float32(-100.0) else np.float32(0.0)


@numba.njit(**_jit)
def fused_takes(F, slot_row, slot_frame):
    """Whether the fused paths (eval, pdf, one-pass sampling) hold a shared lobe set: per face a diffuse
    and at most FUSED_G isotropic highlights on one frame, nothing transmitted."""
    for face in range(2):
        frame = -1
        count = 0
        for slot in range(L.SLOTS_PER_FACE):
            r = slot_row[face * L.SLOTS_PER_FACE + slot]
            if r < 0 or _SLOT_KIND[slot] == L.KIND_DIFFUSE:
                continue
            fr = slot_frame[face * L.SLOTS_PER_FACE + slot]
            if (_SLOT_KIND[slot] != L.KIND_HIGHLIGHT or F[r + L.F_P_T, 0] != F[r + L.F_P_B, 0] or count == FUSED_G
                    or (frame >= 0 and fr != frame)):
                return False
            frame = fr
            count += 1
    return True


@numba.njit(**_jit)
def fused_plan(F, slot_row, slot_frame, norm_tab):
    """(n_l, constants (2, _FC), tables) of the fused path for a shared float32 lobe set; n_l = −1 where
    the path does not apply (:func:`fused_takes`). ``tables[(face·n_x + j)·2G + l]`` holds lobe l's row of
    the normalization table at cell j, ``+ G`` its difference to cell j + 1."""
    n_x = norm_tab.shape[1]
    G = FUSED_G
    consts = np.zeros((2, _FC), dtype=np.float32)
    tab = np.zeros(2 * n_x * 2 * G, dtype=np.float32)
    if not fused_takes(F, slot_row, slot_frame):
        return -1, consts, tab
    n_l = 0
    for face in range(2):
        sgn = 1.0 if face == 0 else -1.0
        count = 0
        for slot in range(L.SLOTS_PER_FACE):
            s = face * L.SLOTS_PER_FACE + slot
            r = slot_row[s]
            if r < 0:
                continue
            fr = slot_frame[s]
            if _SLOT_KIND[slot] == L.KIND_DIFFUSE:
                for a in range(3):
                    consts[face, a] = sgn * F[fr + a, 0]
                    consts[face, 3 + a] = F[r + a, 0]
                    consts[face, 6 + a] = F[r + 3 + a, 0]
                continue
            for a in range(3):
                consts[face, 9 + a] = sgn * F[fr + a, 0]
            p = F[r + L.F_P_T, 0]
            c = 12 + 8 * count
            for a in range(3):
                consts[face, c + a] = F[r + a, 0]
                consts[face, c + 3 + a] = F[r + 3 + a, 0] - F[r + a, 0]
            consts[face, c + 6] = np.float32(np.float64(p) * LOG2E)
            consts[face, c + 7] = np.float32(np.float64(p) * (0.25 * INV_PI) / (1.0 - exp_neg(-np.float64(p))))
            coord = F[r + L.F_TABLE, 0]
            prev = np.float32(0.0)
            for ix in range(n_x):
                v = np.float32(table_lookup(norm_tab, coord, (ix / (n_x - 1)) ** 2))
                base = (face * n_x + ix) * 2 * G
                tab[base + count] = v
                if ix > 0:
                    tab[base - 2 * G + G + count] = v - prev
                prev = v
            count += 1
        n_l = max(n_l, count)
    return n_l, consts, tab


@numba.njit(**_inline)
def _sel(front, a, b, i):
    return a[i] if front else b[i]


@numba.njit(**_inline)
def _row12(c, face):
    return (c[face, 0], c[face, 1], c[face, 2], c[face, 3], c[face, 4], c[face, 5], c[face, 6], c[face, 7],
            c[face, 8], c[face, 9], c[face, 10], c[face, 11])


@numba.njit(**_inline)
def _row8(c, face, l):
    o = 12 + 8 * l
    return (c[face, o], c[face, o + 1], c[face, o + 2], c[face, o + 3], c[face, o + 4], c[face, o + 5],
            c[face, o + 6], c[face, o + 7])


@numba.njit(**_jit)
def _fused_frame32(a, b, fnx, fny, fnz, mx, wox, woy, woz, wix, wiy, wiz, out_r, out_g, out_b,
                   s2, f5, geo, fi, fo, side, ii, io):
    """Pass 1 of the fused path: faces, the diffuse lobe (written to the outputs) and the highlights' frame."""
    one = np.float32(1.0)
    zero = np.float32(0.0)
    inv_pi = np.float32(INV_PI)
    tiny = np.float32(1e-30)
    last = mx - one
    stride = np.float32(2 * FUSED_G)
    back_cells = (mx + one) * stride
    for k in range(s2.size):
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        ix = wix[k]
        iy = wiy[k]
        iz = wiz[k]
        so = fnx * ox + fny * oy + fnz * oz
        si = fnx * ix + fny * iy + fnz * iz
        front = so >= zero
        same = front == (si >= zero)
        side[k] = zero if front else one
        dx = _sel(front, a, b, 0)
        dy = _sel(front, a, b, 1)
        dz = _sel(front, a, b, 2)
        mo = dx * ox + dy * oy + dz * oz
        mi = dx * ix + dy * iy + dz * iz
        ok = (mo > zero) & (mi > zero) & same
        gg = (one - pow5(one - mo)) * (one - pow5(one - mi))
        w = mi * inv_pi if ok else zero
        out_r[k] = w * (_sel(front, a, b, 3) * gg + _sel(front, a, b, 6))
        out_g[k] = w * (_sel(front, a, b, 4) * gg + _sel(front, a, b, 7))
        out_b[k] = w * (_sel(front, a, b, 5) * gg + _sel(front, a, b, 8))
        nx = _sel(front, a, b, 9)
        ny = _sel(front, a, b, 10)
        nz = _sel(front, a, b, 11)
        mo = nx * ox + ny * oy + nz * oz
        mi = nx * ix + ny * iy + nz * iz
        hx = ox + ix
        hy = oy + iy
        hz = oz + iz
        h2 = max(hx * hx + hy * hy + hz * hz, tiny)
        cx = hy * nz - hz * ny
        cy = hz * nx - hx * nz
        cz = hx * ny - hy * nx
        s2[k] = (cx * cx + cy * cy + cz * cz) / h2
        hwo = (hx * ox + hy * oy + hz * oz) / np.sqrt(h2)
        f5[k] = pow5(max(zero, one - hwo))
        ok = (mo > zero) & (mi > zero) & same
        geo[k] = mi / max(mi + mo - mi * mo, tiny) if ok else zero
        # cells and weights in float32 arithmetic, one conversion to int32 (integer arithmetic on the
        # cells went through 64-bit lanes)
        xo = np.sqrt(min(max(mo, zero), one)) * mx
        xi = np.sqrt(min(max(mi, zero), one)) * mx
        jo = min(np.floor(xo), last)
        ji = min(np.floor(xi), last)
        fo[k] = xo - jo
        fi[k] = xi - ji
        base = zero if front else back_cells
        io[k] = np.int32(jo * stride + base)
        ii[k] = np.int32(ji * stride + base)


_lookup2f = _lane_lookup(2, False)  # FUSED_G = 4: the tables of the fused path have the same layout
_lookup4f = _lane_lookup(4, False)


@numba.njit(**_jit)
def _fused_lookup32(n_l, tab, ii, fi, io, fo, nn):
    """Pass 2: N(μi)·N(μo) of the point's face's lobes."""
    if n_l <= 2:
        for k in range(ii.size):
            r0, r1 = _lookup2f(tab, ii[k], io[k], fi[k], fo[k])
            nn[0, k] = r0
            nn[1, k] = r1
    else:
        for k in range(ii.size):
            r0, r1, r2, r3 = _lookup4f(tab, ii[k], io[k], fi[k], fo[k])
            nn[0, k] = r0
            nn[1, k] = r1
            nn[2, k] = r2
            nn[3, k] = r3


@numba.njit(**_inline)
def _fused_lobe(a, s, f, g, r, gg, bb):
    """(r, g, b) plus one lobe (constants ``a``: C⊥ rgb, C∥ − C⊥ rgb, p·log₂e, d4):
    exp(−p·s)·d4·g·(C⊥ + (C∥ − C⊥)·f), g = N(μi)·N(μo)·geometry (0 off the lobe's face)."""
    e = _exp2f(-a[6] * s) * a[7] * g
    return r + e * (a[0] + a[3] * f), gg + e * (a[1] + a[4] * f), bb + e * (a[2] + a[5] * f)


@numba.njit(**_jit)
def _fused_lobes32(n_l, c, face, s2, f5, geo, side, nn, out_r, out_g, out_b):
    """Pass 3: the highlights of one face added to the outputs at the points that see it (one sweep a face,
    so that a sweep holds one face's constants in registers; one loop per lobe count: a loop over the
    lobes inside the loop over the points does not vectorize)."""
    a0 = _row8(c, face, 0)
    a1 = _row8(c, face, 1)
    a2 = _row8(c, face, 2)
    a3 = _row8(c, face, 3)
    which = np.float32(face)
    zero = np.float32(0.0)
    if n_l == 1:
        for k in range(s2.size):
            q = geo[k] if side[k] == which else zero
            r, g, b = _fused_lobe(a0, s2[k], f5[k], nn[0, k] * q, out_r[k], out_g[k], out_b[k])
            out_r[k] = r
            out_g[k] = g
            out_b[k] = b
    elif n_l == 2:
        for k in range(s2.size):
            q = geo[k] if side[k] == which else zero
            s = s2[k]
            f = f5[k]
            r, g, b = _fused_lobe(a0, s, f, nn[0, k] * q, out_r[k], out_g[k], out_b[k])
            r, g, b = _fused_lobe(a1, s, f, nn[1, k] * q, r, g, b)
            out_r[k] = r
            out_g[k] = g
            out_b[k] = b
    elif n_l == 3:
        for k in range(s2.size):
            q = geo[k] if side[k] == which else zero
            s = s2[k]
            f = f5[k]
            r, g, b = _fused_lobe(a0, s, f, nn[0, k] * q, out_r[k], out_g[k], out_b[k])
            r, g, b = _fused_lobe(a1, s, f, nn[1, k] * q, r, g, b)
            r, g, b = _fused_lobe(a2, s, f, nn[2, k] * q, r, g, b)
            out_r[k] = r
            out_g[k] = g
            out_b[k] = b
    else:
        for k in range(s2.size):
            q = geo[k] if side[k] == which else zero
            s = s2[k]
            f = f5[k]
            r, g, b = _fused_lobe(a0, s, f, nn[0, k] * q, out_r[k], out_g[k], out_b[k])
            r, g, b = _fused_lobe(a1, s, f, nn[1, k] * q, r, g, b)
            r, g, b = _fused_lobe(a2, s, f, nn[2, k] * q, r, g, b)
            r, g, b = _fused_lobe(a3, s, f, nn[3, k] * q, r, g, b)
            out_r[k] = r
            out_g[k] = g
            out_b[k] = b


@numba.njit(**_inline)
def _fused_pdf_common(a, sa, ox, oy, oz, ix, iy, iz):
    """The pdf of :func:`sample_direction` at one point, the part the lobes share (the rule of
    :func:`_diffuse_pdf_vec` and :func:`_highlight_pdf_vec` in float32, sin² from cross products):
    (selection total and pdf sum of the diffuse, sin² of the direct and folded half vectors, their
    density factors hn/|h·wo|, (1 − μo)⁵, μo > 0, μi > 0), with the constants of the point's face."""
    one = np.float32(1.0)
    zero = np.float32(0.0)
    dx = a[0]
    dy = a[1]
    dz = a[2]
    dmo = dx * ox + dy * oy + dz * oz
    dmi = dx * ix + dy * iy + dz * iz
    sel = max(sa[0] * (one - pow5(one - dmo)) + sa[1], zero) if dmo > zero else zero
    acc = sel * dmi * np.float32(INV_PI) if dmi > zero else zero
    nx = a[9]
    ny = a[10]
    nz = a[11]
    mo = nx * ox + ny * oy + nz * oz
    mi = nx * ix + ny * iy + nz * iz
    # the density factors |h·n|/|h·wo| of the direct and the folded half vector (g = h − 2μi·n) cancel
    # where h·wo → 0 (the folded one spikes there: 1e4 and more): their dot products in double
    dox = np.float64(ox)
    doy = np.float64(oy)
    doz = np.float64(oz)
    dix = np.float64(ix)
    diy = np.float64(iy)
    diz = np.float64(iz)
    umo = np.float64(nx) * dox + np.float64(ny) * doy + np.float64(nz) * doz
    umi = np.float64(nx) * dix + np.float64(ny) * diy + np.float64(nz) * diz
    oi = dox * dix + doy * diy + doz * diz
    hwo = dox * dox + doy * doy + doz * doz + oi
    h2 = max(hwo + dix * dix + diy * diy + diz * diz + oi, 1e-30)
    gwo = hwo - 2.0 * umi * umo
    g2 = max(h2 - 4.0 * umi * umo, 1e-30)
    qd = abs(umo + umi) / abs(hwo) if abs(hwo) > 1e-12 * math.sqrt(h2) else 0.0
    qf = abs(umo - umi) / abs(gwo) if abs(gwo) > 1e-12 * math.sqrt(g2) else 0.0
    # sin² of both from |h × n| (= |g × n|): h's components are exact sums where they cancel
    hx = ox + ix
    hy = oy + iy
    hz = oz + iz
    cx = hy * nz - hz * ny
    cy = hz * nx - hx * nz
    cz = hx * ny - hy * nx
    c2 = cx * cx + cy * cy + cz * cz
    s2 = c2 / np.float32(h2)
    gs2 = c2 / np.float32(g2)
    return sel, acc, s2, gs2, np.float32(qd), np.float32(qf), pow5(max(zero, one - mo)), mo > zero, mi > zero


@numba.njit(**_inline)
def _fused_pdf_lobe(la, sl, v, tot, acc):
    """(selection total, pdf sum) plus one highlight: its weight at μo (mean C⊥, mean C∥ blended by
    (1 − μo)⁵) times d4·(e^(−p·sin²)·factor) of the direct and the folded half vector."""
    zero = np.float32(0.0)
    f5o = v[6]
    lsel = max(sl[0] * (np.float32(1.0) - f5o) + sl[1] * f5o, zero) if v[7] else zero
    lp = la[7] * (_exp2f(-la[6] * v[2]) * v[4] + _exp2f(-la[6] * v[3]) * v[5]) if v[8] else zero
    return tot + lsel, acc + lsel * lp


@numba.njit(**_inline)
def _mean_pair(a, o):
    t = np.float32(1.0 / 3.0)
    cp = (a[o] + a[o + 1] + a[o + 2]) * t
    return cp, cp + (a[o + 3] + a[o + 4] + a[o + 5]) * t


@numba.njit(**_inline)
def _pdf_of(tot, acc, on, old):
    return (acc / tot if tot > np.float32(0.0) else np.float32(0.0)) if on else old


@numba.njit(**_jit)
def _fused_pdf32(n_l, c, face, fnx, fny, fnz, wox, woy, woz, wix, wiy, wiz, out_pdf):
    """The pdf pass of the fused path for the points that see ``face`` (one sweep a face, one loop per
    lobe count, as :func:`_fused_lobes32`)."""
    a = _row12(c, face)
    d, dc = _mean_pair(a, 3)
    sa = (d * np.float32(DIFFUSE_AVERAGE), dc - d)
    l0 = _row8(c, face, 0)
    l1 = _row8(c, face, 1)
    l2 = _row8(c, face, 2)
    l3 = _row8(c, face, 3)
    s0 = _mean_pair(l0, 0)
    s1 = _mean_pair(l1, 0)
    s2 = _mean_pair(l2, 0)
    s3 = _mean_pair(l3, 0)
    zero = np.float32(0.0)
    front = face == 0
    if n_l <= 1:
        for k in range(out_pdf.size):
            on = (fnx * wox[k] + fny * woy[k] + fnz * woz[k] >= zero) == front
            v = _fused_pdf_common(a, sa, wox[k], woy[k], woz[k], wix[k], wiy[k], wiz[k])
            tot, acc = _fused_pdf_lobe(l0, s0, v, v[0], v[1])
            out_pdf[k] = _pdf_of(tot, acc, on, out_pdf[k])
    elif n_l == 2:
        for k in range(out_pdf.size):
            on = (fnx * wox[k] + fny * woy[k] + fnz * woz[k] >= zero) == front
            v = _fused_pdf_common(a, sa, wox[k], woy[k], woz[k], wix[k], wiy[k], wiz[k])
            tot, acc = _fused_pdf_lobe(l0, s0, v, v[0], v[1])
            tot, acc = _fused_pdf_lobe(l1, s1, v, tot, acc)
            out_pdf[k] = _pdf_of(tot, acc, on, out_pdf[k])
    elif n_l == 3:
        for k in range(out_pdf.size):
            on = (fnx * wox[k] + fny * woy[k] + fnz * woz[k] >= zero) == front
            v = _fused_pdf_common(a, sa, wox[k], woy[k], woz[k], wix[k], wiy[k], wiz[k])
            tot, acc = _fused_pdf_lobe(l0, s0, v, v[0], v[1])
            tot, acc = _fused_pdf_lobe(l1, s1, v, tot, acc)
            tot, acc = _fused_pdf_lobe(l2, s2, v, tot, acc)
            out_pdf[k] = _pdf_of(tot, acc, on, out_pdf[k])
    else:
        for k in range(out_pdf.size):
            on = (fnx * wox[k] + fny * woy[k] + fnz * woz[k] >= zero) == front
            v = _fused_pdf_common(a, sa, wox[k], woy[k], woz[k], wix[k], wiy[k], wiz[k])
            tot, acc = _fused_pdf_lobe(l0, s0, v, v[0], v[1])
            tot, acc = _fused_pdf_lobe(l1, s1, v, tot, acc)
            tot, acc = _fused_pdf_lobe(l2, s2, v, tot, acc)
            tot, acc = _fused_pdf_lobe(l3, s3, v, tot, acc)
            out_pdf[k] = _pdf_of(tot, acc, on, out_pdf[k])


@numba.njit(parallel=True, **_jit)
def eval_fused32(n_l, c, tab, fnx, fny, fnz, mx, wox, woy, woz, wix, wiy, wiz, out_r, out_g, out_b, out_pdf,
                 want_pdf, threads):
    """Eval of the fused path over whole chunks (``wox.size`` a multiple of CHUNK); the constants from
    :func:`fused_plan`, (fnx, fny, fnz) the face normal, mx = n_x − 1 of the table. The chunks go in
    4·``threads`` runs, each with its scratch allocated once."""
    n_chunks = wox.size // CHUNK
    parts = min(n_chunks, 4 * threads)
    for part in numba.prange(parts):
        scratch = np.empty((6, CHUNK), dtype=np.float32)  # s2, f5, geometry, table weights, face
        cells = np.empty((2, CHUNK), dtype=np.int32)
        nn = np.empty((FUSED_G, CHUNK), dtype=np.float32)
        front = _row12(c, 0)
        back = _row12(c, 1)
        for ci in range(part * n_chunks // parts, (part + 1) * n_chunks // parts):
            lo = ci * CHUNK
            hi = lo + CHUNK
            o_r = out_r[lo:hi]
            o_g = out_g[lo:hi]
            o_b = out_b[lo:hi]
            _fused_frame32(front, back, fnx, fny, fnz, mx, wox[lo:hi], woy[lo:hi], woz[lo:hi], wix[lo:hi], wiy[lo:hi],
                           wiz[lo:hi], o_r, o_g, o_b, scratch[0], scratch[1], scratch[2], scratch[3], scratch[4],
                           scratch[5], cells[0], cells[1])
            n_back = 0.0
            for k in range(CHUNK):
                n_back += scratch[5, k]
            if n_l > 0:
                _fused_lookup32(n_l, tab, cells[0], scratch[3], cells[1], scratch[4], nn)
                if n_back < CHUNK:
                    _fused_lobes32(n_l, c, 0, scratch[0], scratch[1], scratch[2], scratch[5], nn, o_r, o_g, o_b)
                if n_back > 0.0:
                    _fused_lobes32(n_l, c, 1, scratch[0], scratch[1], scratch[2], scratch[5], nn, o_r, o_g, o_b)
            if want_pdf:
                for face in range(2):
                    if (n_back < CHUNK) if face == 0 else (n_back > 0.0):
                        _fused_pdf32(n_l, c, face, fnx, fny, fnz, wox[lo:hi], woy[lo:hi], woz[lo:hi], wix[lo:hi],
                                     wiy[lo:hi], wiz[lo:hi], out_pdf[lo:hi])


# --- chunked, vectorized sampling ------------------------------------------------
#
# The same idea as the chunked eval: a chunk of points is walked in short
# passes, each straight-line arithmetic over 1-D arrays. (1) one pass per
# active slot computes its selection weight at μo (zero for points that see the
# other face); (2) one pass per slot position picks the slot from u0 (same
# cumulative rule, same order as :func:`sample_direction`); (3) one pass per
# active slot copies the chosen slot's parameters into per-point arrays (see
# :func:`_param_pass`); (4) one pass samples every point with all lobe kinds
# folded into one branch-free formula: a direction (r·cos φ, r·sin φ, z) in a
# frame (A, C×A, C), then a reflection about it (highlights) and the fold. The
# result is the distribution of :func:`sample_direction` (directions agree to
# ~1e-13 in double, to the last float32 bit in float32; same slot choices).
#
# What it costs and why: the transcendental functions are the inlined
# polynomials below (pip's numba has no vector math); double sqrt and division
# are slow even vectorized (~0.6-0.8 ns an element), so :func:`rsqrt` and
# :func:`recip` take a float32 estimate and one Newton step in double; the
# parts only anisotropic or transmitted lobes need are compiled out of the
# sampling pass when no point of the chunk chose such a lobe (isotropic and
# transmitted lobes use a per-slot e^(−p) instead of an exp per point); a kind
# test inside a loop, or ``out[k] += max(..) if c else 0``, kept loops scalar;
# one scratch allocation per chunk (twenty were ~2 µs a chunk).

SAMPLE_CHUNK = 1024
assert CHUNK % SAMPLE_CHUNK == 0  # sample_directions pads a last partial chunk to CHUNK (_by_chunks)


@numba.njit(**_inline)
def rsqrt(x):
    """1/√x for x in the float32 range: a float32 estimate and one Newton step in double (rel. error < 2e-13)."""
    y = np.float64(np.float32(1.0) / math.sqrt(np.float32(x)))
    return y * (1.5 - 0.5 * x * y * y)


@numba.njit(**_inline)
def recip(x):
    """1/x for |x| in the float32 range, as :func:`rsqrt` (rel. error < 1e-13); double division is slow."""
    y = np.float64(np.float32(1.0) / np.float32(x))
    return y * (2.0 - x * y)


@numba.njit(**_inline)
def sqrt_fast(x):
    """√x for 0 ≤ x ≤ 1e30 through :func:`rsqrt` (absolute error below 1e-15 for x < 1e-30)."""
    return x * rsqrt(max(x, 1e-30))


@numba.njit(**_inline)
def sincos_turns(u):
    """(cos 2πu, sin 2πu); absolute error below 1e-12 for any u (exact reduction to ±1/8 turn)."""
    q = math.floor(4.0 * u + 0.5)
    x = (u - 0.25 * q) * TWO_PI  # |x| ≤ π/4
    x2 = x * x
    s = x * (1.0 + x2 * (-1.0 / 6.0 + x2 * (1.0 / 120.0 + x2 * (-1.0 / 5040.0 + x2 * (
        1.0 / 362880.0 + x2 * (-1.0 / 39916800.0 + x2 * (1.0 / 6227020800.0)))))))
    c = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24.0 + x2 * (-1.0 / 720.0 + x2 * (1.0 / 40320.0 + x2 * (
        -1.0 / 3628800.0 + x2 * (1.0 / 479001600.0 + x2 * (-1.0 / 87178291200.0)))))))
    qi = int(q) & 3
    odd = (qi & 1) == 1
    cc = s if odd else c
    ss = c if odd else s
    cc = -cc if (qi == 1) | (qi == 2) else cc
    ss = -ss if (qi & 2) == 2 else ss
    return cc, ss


@numba.njit(**_inline)
def log_unit(x):
    """log x for 0 < x < 2 (x clamped to ≥ 2⁻¹²⁷); relative error below 1e-13, accurate near x = 1."""
    y = max(x, 5.877471754111438e-39)
    e = 0.0
    t = y * 1.8446744073709552e+19 < 2.0
    y = y * 1.8446744073709552e+19 if t else y
    e = e + 64.0 if t else e
    t = y * 4294967296.0 < 2.0
    y = y * 4294967296.0 if t else y
    e = e + 32.0 if t else e
    t = y * 65536.0 < 2.0
    y = y * 65536.0 if t else y
    e = e + 16.0 if t else e
    t = y * 256.0 < 2.0
    y = y * 256.0 if t else y
    e = e + 8.0 if t else e
    t = y * 16.0 < 2.0
    y = y * 16.0 if t else y
    e = e + 4.0 if t else e
    t = y * 4.0 < 2.0
    y = y * 4.0 if t else y
    e = e + 2.0 if t else e
    t = y * 2.0 < 2.0
    y = y * 2.0 if t else y
    e = e + 1.0 if t else e
    t = y > 1.4142135623730951  # y in (1/√2, √2]
    y = y * 0.5 if t else y
    e = e - 1.0 if t else e
    f = y - 1.0
    s = f * recip(2.0 + f)  # |s| ≤ 0.1716
    s2 = s * s
    lm = 2.0 * s * (1.0 + s2 * (1.0 / 3.0 + s2 * (1.0 / 5.0 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0 + s2 * (
        1.0 / 11.0 + s2 * (1.0 / 13.0 + s2 * (1.0 / 15.0))))))))
    return lm - e * LN2


@numba.njit(**_jit)
def _face_pass(fnx, fny, fnz, wox, woy, woz, front):
    """1 where wo sees the front face; returns how many do."""
    n_front = 0
    for k in range(front.size):
        fo = _at(fnx, k) * wox[k] + _at(fny, k) * woy[k] + _at(fnz, k) * woz[k]
        front[k] = 1.0 if fo >= 0.0 else 0.0
        n_front += 1 if fo >= 0.0 else 0
    return n_front


@numba.njit(**_jit)
def _weight_pass(kind, face, c0, c1, c2, c3, c4, c5, sgn, nx, ny, nz, coord, fresnel_tab, front, wox, woy, woz, out):
    """Selection weight of one slot at μo (as :func:`_lobe_weight`), for the points seeing its face.

    One loop per kind: a kind test inside the loop stops it from vectorizing."""
    m = front.size
    fsel = 1.0 if face == 0 else 0.0
    if kind == L.KIND_TRANSMITTED_HIGHLIGHT:
        for k in range(m):  # table lookups: scalar
            mo = sgn * (_at(nx, k) * wox[k] + _at(ny, k) * woy[k] + _at(nz, k) * woz[k])
            f = table_lookup(fresnel_tab, _at(coord, k), mo)
            pr = _at(c0, k)
            pg = _at(c1, k)
            pb = _at(c2, k)
            sel = max(((pr + (_at(c3, k) - pr) * f) + (pg + (_at(c4, k) - pg) * f) + (pb + (_at(c5, k) - pb) * f))
                      * (1.0 / 3.0), 0.0)
            ok = (mo > 0.0) & (front[k] == fsel)
            out[k] = out[k] + (sel if ok else 0.0)
    elif kind == L.KIND_DIFFUSE:
        for k in range(m):
            mo = sgn * (_at(nx, k) * wox[k] + _at(ny, k) * woy[k] + _at(nz, k) * woz[k])
            g = (1.0 - pow5(1.0 - mo)) * DIFFUSE_AVERAGE
            sel = ((_at(c0, k) * g + _at(c3, k)) + (_at(c1, k) * g + _at(c4, k)) + (_at(c2, k) * g + _at(c5, k))) * (
                1.0 / 3.0)
            sel = max(sel, 0.0)
            ok = (mo > 0.0) & (front[k] == fsel)
            out[k] = out[k] + (sel if ok else 0.0)
    elif kind == L.KIND_HIGHLIGHT:
        for k in range(m):
            mo = sgn * (_at(nx, k) * wox[k] + _at(ny, k) * woy[k] + _at(nz, k) * woz[k])
            f = pow5(1.0 - mo)
            pr = _at(c0, k)
            pg = _at(c1, k)
            pb = _at(c2, k)
            sel = ((pr + (_at(c3, k) - pr) * f) + (pg + (_at(c4, k) - pg) * f) + (pb + (_at(c5, k) - pb) * f)) * (
                1.0 / 3.0)
            sel = max(sel, 0.0)
            ok = (mo > 0.0) & (front[k] == fsel)
            out[k] = out[k] + (sel if ok else 0.0)
    else:
        for k in range(m):
            mo = sgn * (_at(nx, k) * wox[k] + _at(ny, k) * woy[k] + _at(nz, k) * woz[k])
            sel = (_at(c0, k) + _at(c1, k) + _at(c2, k)) * (1.0 / 3.0)
            sel = max(sel, 0.0)
            ok = (mo > 0.0) & (front[k] == fsel)
            out[k] = out[k] + (sel if ok else 0.0)


# internal lobe code of the sampling pass: anisotropic highlights apart (their q depends on the azimuth)
_CODE_ANISO = 4


@numba.njit(**_inline)
def _take(take, kd, ax, ay, az, bx, by, bz, spb, spt, iq, ex, ie, k,
          o_kind, o_nx, o_ny, o_nz, o_tx, o_ty, o_tz, o_spb, o_spt, o_iq, o_ex, o_ie):
    o_kind[k] = kd if take else o_kind[k]
    o_nx[k] = ax if take else o_nx[k]
    o_ny[k] = ay if take else o_ny[k]
    o_nz[k] = az if take else o_nz[k]
    o_tx[k] = bx if take else o_tx[k]
    o_ty[k] = by if take else o_ty[k]
    o_tz[k] = bz if take else o_tz[k]
    o_spb[k] = spb if take else o_spb[k]
    o_spt[k] = spt if take else o_spt[k]
    o_iq[k] = iq if take else o_iq[k]
    o_ex[k] = ex if take else o_ex[k]
    o_ie[k] = ie if take else o_ie[k]


@numba.njit(**_jit)
def _param_pass(s, kind, sgn, nx, ny, nz, tx, ty, tz, p_t, p_b, eta, slot,
                o_kind, o_nx, o_ny, o_nz, o_tx, o_ty, o_tz, o_spb, o_spt, o_iq, o_ex, o_ie):
    """Copy slot s's sampling parameters into the per-point arrays where it was chosen; returns how many
    anisotropic highlight samples it took.

    Per point: code, signed normal n, a vector A ⊥ n (the tangent, or the first vector of basis(n) for
    cosine lobes), √p_b, √p_t, iq = 1/(p_t·p_b) (isotropic and transmitted lobes: √p = 1 and iq = 1/p,
    so q = p), e^(−p) (not for anisotropic highlights) and 1/η."""
    n_aniso = 0
    if kind == L.KIND_HIGHLIGHT:
        for k in range(slot.size):
            take = slot[k] == s
            pt = _at(p_t, k)
            pb = _at(p_b, k)
            iso = pt == pb
            n_aniso += 1 if take & (not iso) else 0
            _take(take, L.KIND_HIGHLIGHT if iso else _CODE_ANISO, sgn * _at(nx, k), sgn * _at(ny, k),
                  sgn * _at(nz, k), _at(tx, k), _at(ty, k), _at(tz, k), 1.0 if iso else math.sqrt(pb),
                  1.0 if iso else math.sqrt(pt), 1.0 / pt if iso else 1.0 / (pt * pb), exp_neg(-pt), 1.0, k,
                  o_kind, o_nx, o_ny, o_nz, o_tx, o_ty, o_tz, o_spb, o_spt, o_iq, o_ex, o_ie)
    elif kind == L.KIND_TRANSMITTED_HIGHLIGHT:
        for k in range(slot.size):
            pt = _at(p_t, k)
            _take(slot[k] == s, kind, sgn * _at(nx, k), sgn * _at(ny, k), sgn * _at(nz, k), 1.0, 0.0, 0.0, 1.0,
                  1.0, 1.0 / pt, exp_neg(-pt), 1.0 / _at(eta, k), k,
                  o_kind, o_nx, o_ny, o_nz, o_tx, o_ty, o_tz, o_spb, o_spt, o_iq, o_ex, o_ie)
    else:
        flip = -sgn if kind == L.KIND_TRANSMITTED_DIFFUSE else sgn
        for k in range(slot.size):
            ax = flip * _at(nx, k)
            ay = flip * _at(ny, k)
            az = flip * _at(nz, k)
            sign = 1.0 if az >= 0.0 else -1.0
            a = -1.0 / (sign + az)
            _take(slot[k] == s, L.KIND_DIFFUSE, ax, ay, az, 1.0 + sign * ax * ax * a, sign * ax * ay * a,
                  -sign * ax, 1.0, 1.0, 1.0, 1.0, 1.0, k,
                  o_kind, o_nx, o_ny, o_nz, o_tx, o_ty, o_tz, o_spb, o_spt, o_iq, o_ex, o_ie)
    return n_aniso


@numba.njit(**_inline)
def _frame_direction(hl, tr, tir, r, z, cphi, sphi, cax, cay, caz, ccx, ccy, ccz, cnx, cny, cnz, ox, oy, oz):
    """The sampled direction, normalized: (r·cos φ, r·sin φ, z) in the frame (A, C × A, C), reflected
    about it for a highlight, then folded about the normal n (a highlight below the horizon; a
    transmitted lobe on the wrong side, ``tir`` its total internal reflection)."""
    cbx = ccy * caz - ccz * cay
    cby = ccz * cax - ccx * caz
    cbz = ccx * cay - ccy * cax
    lx = r * cphi
    ly = r * sphi
    vx = lx * cax + ly * cbx + z * ccx
    vy = lx * cay + ly * cby + z * ccy
    vz = lx * caz + ly * cbz + z * ccz
    hwo = vx * ox + vy * oy + vz * oz
    wx = 2.0 * hwo * vx - ox if hl else vx
    wy = 2.0 * hwo * vy - oy if hl else vy
    wz = 2.0 * hwo * vz - oz if hl else vz
    mi = wx * cnx + wy * cny + wz * cnz
    fold = (mi < 0.0) if hl else (tr & ((mi > 0.0) != tir))
    wx = wx - 2.0 * mi * cnx if fold else wx
    wy = wy - 2.0 * mi * cny if fold else wy
    wz = wz - 2.0 * mi * cnz if fold else wz
    inv = rsqrt(wx * wx + wy * wy + wz * wz)
    return wx * inv, wy * inv, wz * inv


@numba.njit(**_inline)
def _sample_vec(has_transmit, has_aniso, kind, nx, ny, nz, tx, ty, tz, spb, spt, iq, exq, ie, wox, woy, woz,
                u1, u2, wix, wiy, wiz):
    """Every lobe kind in one branch-free formula (see the section comment)."""
    for k in range(kind.size):
        kd = kind[k]
        hl = (kd == L.KIND_HIGHLIGHT) | (kd == _CODE_ANISO)
        tr = kd == L.KIND_TRANSMITTED_HIGHLIGHT
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        v1 = u1[k]
        v2 = u2[k]
        cnx = nx[k]
        cny = ny[k]
        cnz = nz[k]
        cos_a, sin_a = sincos_turns(v1 if hl else v2)
        inv_q = iq[k]
        ex = exq[k]
        cphi = cos_a
        sphi = sin_a
        if has_aniso:
            # anisotropic: φ from tan φ = √(p_t/p_b)·tan ψ, q = p_t cos²φ + p_b sin²φ = p_t p_b / d2
            cx = spb[k] * cos_a
            cy = spt[k] * sin_a
            d2 = cx * cx + cy * cy
            rinv = rsqrt(d2)
            cphi = cx * rinv
            sphi = cy * rinv
            aniso = kd == _CODE_ANISO
            inv_q = inv_q * d2 if aniso else inv_q
            ex = exp_neg(-recip(inv_q)) if aniso else ex
        lg = log_unit(1.0 - v2 * (1.0 - ex) if hl else v1 + (1.0 - v1) * ex)
        # highlight: sin²θh on a truncated exponential; cosine: r² = u1
        ra = min(max(-lg * inv_q, 0.0), 1.0) if hl else v1
        r = sqrt_fast(ra)
        z = sqrt_fast(max(0.0, 1.0 - ra))
        # frame (A, C × A, C): highlight (t, n); cosine (basis(n), n); transmitted (basis(d), d)
        cax = tx[k]
        cay = ty[k]
        caz = tz[k]
        ccx = cnx
        ccy = cny
        ccz = cnz
        tir = False
        if has_transmit:
            cz = min(max(1.0 + lg * 2.0 * inv_q, -1.0), 1.0)  # cosine to the lobe axis (κ = p/2)
            r = sqrt_fast(max(0.0, 1.0 - cz * cz)) if tr else r
            z = cz if tr else z
            mo = max(cnx * ox + cny * oy + cnz * oz, 0.0)
            inv_eta = ie[k]
            sin2t = (1.0 - mo * mo) * inv_eta * inv_eta
            plain = inv_eta == 1.0
            tir = (sin2t >= 1.0) & (not plain)
            kk = mo * inv_eta - sqrt_fast(max(1.0 - sin2t, 0.0))
            dx = -ox if plain else (2.0 * mo * cnx - ox if tir else -ox * inv_eta + kk * cnx)
            dy = -oy if plain else (2.0 * mo * cny - oy if tir else -oy * inv_eta + kk * cny)
            dz = -oz if plain else (2.0 * mo * cnz - oz if tir else -oz * inv_eta + kk * cnz)
            sign = 1.0 if dz >= 0.0 else -1.0
            a = -recip(sign + dz)
            cax = 1.0 + sign * dx * dx * a if tr else cax
            cay = sign * dx * dy * a if tr else cay
            caz = -sign * dx if tr else caz
            ccx = dx if tr else ccx
            ccy = dy if tr else ccy
            ccz = dz if tr else ccz
        wix[k], wiy[k], wiz[k] = _frame_direction(hl, tr, tir, r, z, cphi, sphi, cax, cay, caz, ccx, ccy, ccz,
                                                  cnx, cny, cnz, ox, oy, oz)


@numba.njit(**_jit)
def _sample_pass(has_transmit, has_aniso, kind, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie, wox, woy, woz,
                 u1, u2, wix, wiy, wiz):
    """:func:`_sample_vec` compiled without the parts the chunk does not need."""
    if has_transmit:
        if has_aniso:
            _sample_vec(True, True, kind, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie, wox, woy, woz, u1, u2,
                        wix, wiy, wiz)
        else:
            _sample_vec(True, False, kind, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie, wox, woy, woz, u1, u2,
                        wix, wiy, wiz)
    elif has_aniso:
        _sample_vec(False, True, kind, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie, wox, woy, woz, u1, u2,
                    wix, wiy, wiz)
    else:
        _sample_vec(False, False, kind, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie, wox, woy, woz, u1, u2,
                    wix, wiy, wiz)


@numba.njit(**_jit)
def _choose_pass(w, positions, n_pos, front, u0, slot, total, acc, done):
    """Slot id (10·face + position) chosen from u0 as in :func:`sample_direction`; −1 when all weights are 0."""
    m = slot.size
    for k in range(m):
        total[k] = 0.0
        acc[k] = 0.0
        done[k] = 0.0
    for j in range(n_pos):
        row = w[positions[j]]
        for k in range(m):
            total[k] += row[k]
    for k in range(m):
        slot[k] = -1
        total[k] *= u0[k]  # the target
    for j in range(n_pos):
        pos = positions[j]
        row = w[pos]
        for k in range(m):
            sel = row[k]
            live = sel > 0.0
            slot[k] = pos if live & (done[k] == 0.0) else slot[k]
            done[k] = 1.0 if live & (total[k] < acc[k] + sel) else done[k]
            acc[k] += sel
    for k in range(m):
        ok = slot[k] >= 0
        slot[k] = slot[k] + (0 if front[k] > 0.0 else L.SLOTS_PER_FACE) if ok else -1


@numba.njit(**_jit)
def _sample_chunk(F, slot_row, slot_frame, fresnel_tab, stride, lo, hi, wox, woy, woz, u0, u1, u2,
                  wix, wiy, wiz, lobe):
    m = hi - lo
    # one scratch allocation per chunk, in double (the math is double: the constants are)
    scratch = np.empty((L.SLOTS_PER_FACE + 16, m), dtype=np.float64)
    w = scratch[:L.SLOTS_PER_FACE]
    front = scratch[L.SLOTS_PER_FACE]
    if stride == 0:
        n_front = _face_pass(F[0, 0], F[1, 0], F[2, 0], wox, woy, woz, front)
    else:
        n_front = _face_pass(F[0, lo:hi], F[1, lo:hi], F[2, lo:hi], wox, woy, woz, front)
    # (1) selection weights per slot position
    positions = np.empty(L.SLOTS_PER_FACE, dtype=np.int64)
    n_pos = 0
    for pos in range(L.SLOTS_PER_FACE):
        used = False
        for face in range(2):
            if (face == 0 and n_front == 0) or (face == 1 and n_front == m):
                continue
            s = face * L.SLOTS_PER_FACE + pos
            row = slot_row[s]
            if row < 0:
                continue
            if not used:
                wp = w[pos]
                for k in range(m):
                    wp[k] = 0.0
            used = True
            fr = slot_frame[s]
            sgn = 1.0 if face == 0 else -1.0
            kind = _SLOT_KIND[pos]
            if stride == 0:
                _weight_pass(kind, face, F[row, 0], F[row + 1, 0], F[row + 2, 0], F[row + 3, 0], F[row + 4, 0],
                             F[row + 5, 0], sgn, F[fr, 0], F[fr + 1, 0], F[fr + 2, 0], F[row + L.F_TABLE, 0],
                             fresnel_tab, front, wox, woy, woz, w[pos])
            else:
                _weight_pass(kind, face, F[row, lo:hi], F[row + 1, lo:hi], F[row + 2, lo:hi], F[row + 3, lo:hi],
                             F[row + 4, lo:hi], F[row + 5, lo:hi], sgn, F[fr, lo:hi], F[fr + 1, lo:hi],
                             F[fr + 2, lo:hi], F[row + L.F_TABLE, lo:hi], fresnel_tab, front, wox, woy, woz, w[pos])
        if used:
            positions[n_pos] = pos
            n_pos += 1
    # (2) the slot of each point
    t = L.SLOTS_PER_FACE
    _choose_pass(w, positions, n_pos, front, u0, lobe, scratch[t + 1], scratch[t + 2], scratch[t + 3])
    # (3) the chosen slot's parameters per point (defaults: a harmless cosine lobe)
    kind_k = scratch[t + 4]
    nx = scratch[t + 5]
    ny = scratch[t + 6]
    nz = scratch[t + 7]
    tx = scratch[t + 8]
    ty = scratch[t + 9]
    tz = scratch[t + 10]
    spb = scratch[t + 11]
    spt = scratch[t + 12]
    iq = scratch[t + 13]
    ex = scratch[t + 14]
    ie = scratch[t + 15]
    for k in range(m):
        kind_k[k] = L.KIND_DIFFUSE
        nx[k] = 0.0
        ny[k] = 0.0
        nz[k] = 1.0
        tx[k] = 1.0
        ty[k] = 0.0
        tz[k] = 0.0
        spb[k] = 1.0
        spt[k] = 1.0
        iq[k] = 1.0
        ex[k] = 1.0
        ie[k] = 1.0
    has_transmit = False
    n_aniso = 0
    for face in range(2):
        if (face == 0 and n_front == 0) or (face == 1 and n_front == m):
            continue
        sgn = 1.0 if face == 0 else -1.0
        for j in range(n_pos):
            pos = positions[j]
            s = face * L.SLOTS_PER_FACE + pos
            row = slot_row[s]
            if row < 0:
                continue
            kind = _SLOT_KIND[pos]
            fr = slot_frame[s]
            if kind == L.KIND_TRANSMITTED_HIGHLIGHT:
                for k in range(m):
                    if lobe[k] == s:
                        has_transmit = True
                        break
            if stride == 0:
                a0 = F[fr, 0]
                a1 = F[fr + 1, 0]
                a2 = F[fr + 2, 0]
                if kind == L.KIND_HIGHLIGHT:
                    n_aniso += _param_pass(s, kind, sgn, a0, a1, a2, F[fr + 3, 0], F[fr + 4, 0], F[fr + 5, 0],
                                F[row + L.F_P_T, 0], F[row + L.F_P_B, 0], 1.0, lobe,
                                kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie)
                elif kind == L.KIND_TRANSMITTED_HIGHLIGHT:
                    n_aniso += _param_pass(s, kind, sgn, a0, a1, a2, 1.0, 0.0, 0.0,
                                F[row + L.F_P_T, 0], F[row + L.F_P_T, 0], F[row + L.F_ETA, 0], lobe,
                                kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie)
                else:
                    n_aniso += _param_pass(s, kind, sgn, a0, a1, a2, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, lobe,
                                kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie)
            else:
                v0 = F[fr, lo:hi]
                v1 = F[fr + 1, lo:hi]
                v2 = F[fr + 2, lo:hi]
                if kind == L.KIND_HIGHLIGHT:
                    n_aniso += _param_pass(s, kind, sgn, v0, v1, v2, F[fr + 3, lo:hi], F[fr + 4, lo:hi],
                                           F[fr + 5, lo:hi], F[row + L.F_P_T, lo:hi], F[row + L.F_P_B, lo:hi],
                                           1.0, lobe, kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie)
                elif kind == L.KIND_TRANSMITTED_HIGHLIGHT:
                    n_aniso += _param_pass(s, kind, sgn, v0, v1, v2, 1.0, 0.0, 0.0,
                                F[row + L.F_P_T, lo:hi], F[row + L.F_P_T, lo:hi], F[row + L.F_ETA, lo:hi], lobe,
                                kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie)
                else:
                    n_aniso += _param_pass(s, kind, sgn, v0, v1, v2, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, lobe,
                                kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie)
    # (4) the directions
    _sample_pass(has_transmit, n_aniso > 0, kind_k, nx, ny, nz, tx, ty, tz, spb, spt, iq, ex, ie, wox, woy, woz, u1, u2,
                 wix, wiy, wiz)
    for k in range(m):
        none = lobe[k] < 0
        wix[k] = 0.0 if none else wix[k]
        wiy[k] = 0.0 if none else wiy[k]
        wiz[k] = 1.0 if none else wiz[k]


@numba.njit(parallel=True, **_jit)
def _sample_chunked(F, slot_row, slot_frame, fresnel_tab, wox, woy, woz, u0, u1, u2, wix, wiy, wiz, lobe, stride,
                    chunk):
    n = wox.size
    n_chunks = (n + chunk - 1) // chunk
    for ci in numba.prange(n_chunks):
        lo = ci * chunk
        hi = min(n, lo + chunk)
        _sample_chunk(F, slot_row, slot_frame, fresnel_tab, stride, lo, hi, wox[lo:hi], woy[lo:hi], woz[lo:hi],
                      u0[lo:hi], u1[lo:hi], u2[lo:hi], wix[lo:hi], wiy[lo:hi], wiz[lo:hi], lobe[lo:hi])


# --- shared lobe set: sampling in one pass ------------------------------------------------------------
#
# For the lobe sets the fused eval path holds (one material: a diffuse and up to four isotropic
# highlights on one frame a face, nothing transmitted), the four passes above collapse into one loop
# over a chunk: the five selection weights, the choice, the chosen lobe's parameters (selects among
# the five, no per-point parameter arrays) and the direction. Every expression is the one of
# :func:`_weight_pass`, :func:`_choose_pass`, :func:`_param_pass` and :func:`_sample_vec` on the same
# operand types (float32 fields, double arithmetic), so the directions and lobe ids are the same
# (tests/test_eval_kernels.py compares them); a face a sweep, as the fused eval.


@numba.njit(**_jit)
def _sample_plan(F, slot_row, slot_frame, face):
    """The constants of one face for :func:`_sample_fused_face`: diffuse (C⊥ rgb, C∥ rgb, normal),
    its basis vector (double, as :func:`_param_pass`), the highlights' (C⊥ rgb, C∥ rgb, normal,
    tangent), their (1/p, e^−p) and the slot positions (diffuse first)."""
    wd = np.zeros(9, dtype=F.dtype)
    td = np.zeros(3, dtype=np.float64)
    wh = np.zeros((FUSED_G, 12), dtype=F.dtype)
    qh = np.ones((FUSED_G, 2), dtype=np.float64)
    pos = np.zeros(FUSED_G + 1, dtype=np.int64)
    sgn = 1.0 if face == 0 else -1.0
    count = 0
    td[0] = 1.0
    for slot in range(L.SLOTS_PER_FACE):
        s = face * L.SLOTS_PER_FACE + slot
        r = slot_row[s]
        if r < 0:
            continue
        fr = slot_frame[s]
        if _SLOT_KIND[slot] == L.KIND_DIFFUSE:
            for a in range(6):
                wd[a] = F[r + a, 0]
            for a in range(3):
                wd[6 + a] = F[fr + a, 0]
            ax = sgn * F[fr, 0]
            ay = sgn * F[fr + 1, 0]
            az = sgn * F[fr + 2, 0]
            sign = 1.0 if az >= 0.0 else -1.0
            a = -1.0 / (sign + az)
            td[0] = 1.0 + sign * ax * ax * a
            td[1] = sign * ax * ay * a
            td[2] = -sign * ax
        elif _SLOT_KIND[slot] == L.KIND_HIGHLIGHT:
            for a in range(6):
                wh[count, a] = F[r + a, 0]
            for a in range(6):
                wh[count, 6 + a] = F[fr + a, 0]
            pt = F[r + L.F_P_T, 0]
            qh[count, 0] = 1.0 / pt
            qh[count, 1] = exp_neg(-pt)
            pos[1 + count] = slot
            count += 1
    return wd, td, wh, qh, pos


@numba.njit(**_inline)
def _hl_weight(c, sgn, ox, oy, oz):
    """:func:`_weight_pass`'s highlight weight at wo of a lobe with fields ``c`` (0 below the horizon)."""
    mo = sgn * (c[6] * ox + c[7] * oy + c[8] * oz)
    f = pow5(1.0 - mo)
    pr = c[0]
    pg = c[1]
    pb = c[2]
    sel = ((pr + (c[3] - pr) * f) + (pg + (c[4] - pg) * f) + (pb + (c[5] - pb) * f)) * (1.0 / 3.0)
    return max(sel, 0.0) if mo > 0.0 else 0.0


@numba.njit(**_inline)
def _pick(take, a, b):
    return a if take else b


@numba.njit(**_inline)
def _row12f(w, l):
    return (w[l, 0], w[l, 1], w[l, 2], w[l, 3], w[l, 4], w[l, 5], w[l, 6], w[l, 7], w[l, 8], w[l, 9], w[l, 10],
            w[l, 11])


@numba.njit(**_jit)
def _sample_fused_face(face, wd, td, wh, qh, pos, fnx, fny, fnz, wox, woy, woz, u0, u1, u2, wix, wiy, wiz, lobe):
    """One face's sweep of the one-pass sampler: the points that see ``face`` get their direction and lobe id."""
    sgn = 1.0 if face == 0 else -1.0
    d = (wd[0], wd[1], wd[2], wd[3], wd[4], wd[5], wd[6], wd[7], wd[8])
    dt = (td[0], td[1], td[2])
    h0 = _row12f(wh, 0)
    h1 = _row12f(wh, 1)
    h2 = _row12f(wh, 2)
    h3 = _row12f(wh, 3)
    iq0 = qh[0, 0]
    iq1 = qh[1, 0]
    iq2 = qh[2, 0]
    iq3 = qh[3, 0]
    ex0 = qh[0, 1]
    ex1 = qh[1, 1]
    ex2 = qh[2, 1]
    ex3 = qh[3, 1]
    base = 0 if face == 0 else L.SLOTS_PER_FACE
    p1 = pos[1] + base
    p2 = pos[2] + base
    p3 = pos[3] + base
    p4 = pos[4] + base
    for k in range(wox.size):
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        on = (fnx * ox + fny * oy + fnz * oz >= 0.0) == (face == 0)
        # (1) weights, as _weight_pass
        mo = sgn * (d[6] * ox + d[7] * oy + d[8] * oz)
        g = (1.0 - pow5(1.0 - mo)) * DIFFUSE_AVERAGE
        s0 = max(((d[0] * g + d[3]) + (d[1] * g + d[4]) + (d[2] * g + d[5])) * (1.0 / 3.0), 0.0) if mo > 0.0 else 0.0
        s1 = _hl_weight(h0, sgn, ox, oy, oz)
        s2 = _hl_weight(h1, sgn, ox, oy, oz)
        s3 = _hl_weight(h2, sgn, ox, oy, oz)
        s4 = _hl_weight(h3, sgn, ox, oy, oz)
        # (2) the choice, as _choose_pass
        target = ((((0.0 + s0) + s1) + s2) + s3 + s4) * u0[k]
        slot = -1
        done = False
        acc = 0.0
        slot = _pick((s0 > 0.0) & (not done), 0 + base, slot)
        done = done | ((s0 > 0.0) & (target < acc + s0))
        acc += s0
        slot = _pick((s1 > 0.0) & (not done), p1, slot)
        done = done | ((s1 > 0.0) & (target < acc + s1))
        acc += s1
        slot = _pick((s2 > 0.0) & (not done), p2, slot)
        done = done | ((s2 > 0.0) & (target < acc + s2))
        acc += s2
        slot = _pick((s3 > 0.0) & (not done), p3, slot)
        done = done | ((s3 > 0.0) & (target < acc + s3))
        acc += s3
        slot = _pick((s4 > 0.0) & (not done), p4, slot)
        # (3) the chosen lobe's parameters, as _param_pass (defaults: the diffuse's)
        hl = slot != base
        c1 = slot == p1
        c2 = slot == p2
        c3 = slot == p3
        cnx = sgn * _pick(c1, h0[6], _pick(c2, h1[6], _pick(c3, h2[6], h3[6]))) if hl else sgn * d[6]
        cny = sgn * _pick(c1, h0[7], _pick(c2, h1[7], _pick(c3, h2[7], h3[7]))) if hl else sgn * d[7]
        cnz = sgn * _pick(c1, h0[8], _pick(c2, h1[8], _pick(c3, h2[8], h3[8]))) if hl else sgn * d[8]
        cax = np.float64(_pick(c1, h0[9], _pick(c2, h1[9], _pick(c3, h2[9], h3[9])))) if hl else dt[0]
        cay = np.float64(_pick(c1, h0[10], _pick(c2, h1[10], _pick(c3, h2[10], h3[10])))) if hl else dt[1]
        caz = np.float64(_pick(c1, h0[11], _pick(c2, h1[11], _pick(c3, h2[11], h3[11])))) if hl else dt[2]
        inv_q = _pick(c1, iq0, _pick(c2, iq1, _pick(c3, iq2, iq3))) if hl else 1.0
        ex = _pick(c1, ex0, _pick(c2, ex1, _pick(c3, ex2, ex3))) if hl else 1.0
        # (4) the direction, as _sample_vec without transmission and anisotropy
        v1 = u1[k]
        v2 = u2[k]
        cphi, sphi = sincos_turns(v1 if hl else v2)
        lg = log_unit(1.0 - v2 * (1.0 - ex) if hl else v1 + (1.0 - v1) * ex)
        ra = min(max(-lg * inv_q, 0.0), 1.0) if hl else v1
        r = sqrt_fast(ra)
        z = sqrt_fast(max(0.0, 1.0 - ra))
        dx, dy, dz = _frame_direction(hl, False, False, r, z, cphi, sphi, cax, cay, caz, cnx, cny, cnz, cnx, cny,
                                      cnz, ox, oy, oz)
        none = slot < 0
        wix[k] = _pick(on, 0.0 if none else dx, wix[k])
        wiy[k] = _pick(on, 0.0 if none else dy, wiy[k])
        wiz[k] = _pick(on, 1.0 if none else dz, wiz[k])
        lobe[k] = _pick(on, slot, lobe[k])


@numba.njit(parallel=True, **_jit)
def _sample_fused(F, slot_row, slot_frame, wox, woy, woz, u0, u1, u2, wix, wiy, wiz, lobe):
    wd0, td0, wh0, qh0, pos0 = _sample_plan(F, slot_row, slot_frame, 0)
    wd1, td1, wh1, qh1, pos1 = _sample_plan(F, slot_row, slot_frame, 1)
    fnx = F[0, 0]
    fny = F[1, 0]
    fnz = F[2, 0]
    n_chunks = wox.size // SAMPLE_CHUNK
    for ci in numba.prange(n_chunks):
        lo = ci * SAMPLE_CHUNK
        hi = lo + SAMPLE_CHUNK
        n_front = 0
        for k in range(lo, hi):
            n_front += 1 if fnx * wox[k] + fny * woy[k] + fnz * woz[k] >= 0.0 else 0
        if n_front > 0:
            _sample_fused_face(0, wd0, td0, wh0, qh0, pos0, fnx, fny, fnz, wox[lo:hi], woy[lo:hi], woz[lo:hi],
                               u0[lo:hi], u1[lo:hi], u2[lo:hi], wix[lo:hi], wiy[lo:hi], wiz[lo:hi], lobe[lo:hi])
        if n_front < SAMPLE_CHUNK:
            _sample_fused_face(1, wd1, td1, wh1, qh1, pos1, fnx, fny, fnz, wox[lo:hi], woy[lo:hi], woz[lo:hi],
                               u0[lo:hi], u1[lo:hi], u2[lo:hi], wix[lo:hi], wiy[lo:hi], wiz[lo:hi], lobe[lo:hi])


# --- shared lobe set, float32: sampling, value and pdf in one chunked pass ---------------------------
#
# :func:`sample_points` for the lobe sets of the fused eval path, in float32: per chunk the directions
# (:func:`_sample32_face`: the weights, the choice and the chosen lobe's direction of
# :func:`_sample_fused_face`, in float32 arithmetic with float32 polynomials for sin/cos and log), then
# the value and pdf of those directions by the fused eval's own passes (so they are exactly what
# :func:`eval_pdf_chunked` gives for them) and the weights, while the chunk is in cache. The lobe ids are
# those of the double sampler but where the float32 weights move a choice's boundary (~1e-7 of the
# points); the directions agree with it to a few float32 ulps (tests/test_eval_kernels.py).
# :func:`sample_directions` (:func:`_sample_fused`, double arithmetic) stays the reference.

@numba.extending.intrinsic
def _split_log2(typingctx, x):
    """(e, m) with x = 2^e·m, m in [√½, √2), for a positive normal float32 x, as float32s (integer
    arithmetic on the bits, 32-bit lanes; numba's own integer arithmetic widens to 64 bits)."""
    if x != numba.types.float32:
        return None

    def codegen(context, builder, signature, args):
        i32 = llvm_ir.IntType(32)
        b = builder.sub(builder.bitcast(args[0], i32), llvm_ir.Constant(i32, 0x3F3504F3))  # bits of √½
        e = builder.ashr(b, llvm_ir.Constant(i32, 23))
        m = builder.add(builder.sub(b, builder.shl(e, llvm_ir.Constant(i32, 23))), llvm_ir.Constant(i32, 0x3F3504F3))
        return context.make_tuple(builder, signature.return_type,
                                  [builder.sitofp(e, llvm_ir.FloatType()), builder.bitcast(m, llvm_ir.FloatType())])
    return numba.types.UniTuple(numba.types.float32, 2)(numba.types.float32), codegen


@numba.njit(**_inline)
def _poly32(x, c):
    """c[0] + c[1]·x + … + c[4]·x⁴ in float32 (Horner)."""
    return np.float32(c[0]) + x * (np.float32(c[1]) + x * (np.float32(c[2]) + x * (np.float32(c[3]) + x * np.float32(
        c[4]))))


@numba.njit(**_inline)
def sincos_turns32(u):
    """(cos 2πu, sin 2πu) in float32 for u in [0, 1]: reduction to ±1/8 turn, odd degree-9 / even degree-8
    Taylor polynomials (truncation below 3e-8 at π/4)."""
    q = np.floor(u * np.float32(4.0) + np.float32(0.5))
    x = (u - np.float32(0.25) * q) * np.float32(TWO_PI)
    x2 = x * x
    s = x * _poly32(x2, (1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0))
    c = _poly32(x2, (1.0, -0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0))
    odd = (q == np.float32(1.0)) | (q == np.float32(3.0))
    cc = s if odd else c
    ss = c if odd else s
    cc = -cc if (q == np.float32(1.0)) | (q == np.float32(2.0)) else cc
    ss = -ss if (q == np.float32(2.0)) | (q == np.float32(3.0)) else ss
    return cc, ss


_LN2_HI = np.float32(0.693145751953125)  # 11 significant bits: e·LN2_HI is exact for |e| < 2¹³
_LN2_LO = np.float32(LN2 - 0.693145751953125)


@numba.njit(**_inline)
def log32(x):
    """log x in float32 for 0 < x (clamped to ≥ 2⁻¹²⁶), relative error a few ulps: the exponent from the
    bits, the mantissa in [√½, √2) and 2·atanh((m − 1)/(m + 1)) to degree 9."""
    ef, m = _split_log2(max(x, np.float32(1.1754944e-38)))
    f = m - np.float32(1.0)
    s = f / (np.float32(2.0) + f)
    s2 = s * s
    lm = np.float32(2.0) * s * _poly32(s2, (1.0, 1.0 / 3.0, 1.0 / 5.0, 1.0 / 7.0, 1.0 / 9.0))
    return ef * _LN2_HI + (lm + ef * _LN2_LO)


_SC = 14 + 4 * FUSED_G  # sampling constants of a face (see sample_plan32)


@numba.njit(**_jit)
def sample_plan32(F, slot_row, slot_frame):
    """Float32 sampling constants of both faces for a lobe set the fused path holds, and the lobe ids.

    Per face: the diffuse's signed normal, its basis vector A (as basis(n)), its selection weight's
    constants (mean C⊥·20/21, mean C∥: weight = a·(1 − (1 − μo)⁵) + b), the highlights' signed normal and
    tangent, then per highlight (mean C⊥, mean C∥ − mean C⊥, 1/p, e^−p). A missing lobe has zero
    weight constants. ``ids[face, 0]`` is the diffuse's lobe id, ``ids[face, 1 + l]`` highlight l's."""
    sc = np.zeros((2, _SC), dtype=np.float32)
    ids = np.zeros((2, 1 + FUSED_G), dtype=np.int32)
    for face in range(2):
        sgn = 1.0 if face == 0 else -1.0
        base = face * L.SLOTS_PER_FACE
        sc[face, 2] = sgn
        sc[face, 3] = 1.0
        sc[face, 10] = sgn
        sc[face, 11] = 1.0
        for l in range(1 + FUSED_G):
            ids[face, l] = base
        count = 0
        for slot in range(L.SLOTS_PER_FACE):
            s = base + slot
            r = slot_row[s]
            if r < 0:
                continue
            fr = slot_frame[s]
            cp = (np.float64(F[r, 0]) + np.float64(F[r + 1, 0]) + np.float64(F[r + 2, 0])) / 3.0
            ca = (np.float64(F[r + 3, 0]) + np.float64(F[r + 4, 0]) + np.float64(F[r + 5, 0])) / 3.0
            if _SLOT_KIND[slot] == L.KIND_DIFFUSE:
                ax = sgn * np.float64(F[fr, 0])
                ay = sgn * np.float64(F[fr + 1, 0])
                az = sgn * np.float64(F[fr + 2, 0])
                sign = 1.0 if az >= 0.0 else -1.0
                a = -1.0 / (sign + az)
                sc[face, 0] = ax
                sc[face, 1] = ay
                sc[face, 2] = az
                sc[face, 3] = 1.0 + sign * ax * ax * a
                sc[face, 4] = sign * ax * ay * a
                sc[face, 5] = -sign * ax
                sc[face, 6] = cp * DIFFUSE_AVERAGE
                sc[face, 7] = ca
                ids[face, 0] = s
                continue
            for a in range(3):
                sc[face, 8 + a] = sgn * F[fr + a, 0]
                sc[face, 11 + a] = F[fr + 3 + a, 0]
            pt = np.float64(F[r + L.F_P_T, 0])
            o = 14 + 4 * count
            sc[face, o] = cp
            sc[face, o + 1] = ca - cp
            sc[face, o + 2] = 1.0 / pt
            sc[face, o + 3] = exp_neg(-pt)
            ids[face, 1 + count] = s
            count += 1
    return sc, ids


@numba.njit(**_inline)
def _lobe_sel(a, o, f5, live):
    return max(a[o] + a[o + 1] * f5, np.float32(0.0)) if live else np.float32(0.0)


@numba.njit(**_jit)
def _sample32_face(face, a, ids, fnx, fny, fnz, wox, woy, woz, u0, u1, u2, wix, wiy, wiz, lobe):
    """Directions and lobe ids, float32, for the points that see ``face``."""
    one = np.float32(1.0)
    zero = np.float32(0.0)
    front = face == 0
    d0 = ids[0]
    d1 = ids[1]
    d2 = ids[2]
    d3 = ids[3]
    d4 = ids[4]
    for k in range(wox.size):
        ox = wox[k]
        oy = woy[k]
        oz = woz[k]
        on = (fnx * ox + fny * oy + fnz * oz >= zero) == front
        dmo = a[0] * ox + a[1] * oy + a[2] * oz
        s0 = max(a[6] * (one - pow5(one - dmo)) + a[7], zero) if dmo > zero else zero
        hmo = a[8] * ox + a[9] * oy + a[10] * oz
        f5 = pow5(one - hmo)
        live = hmo > zero
        s1 = _lobe_sel(a, 14, f5, live)
        s2 = _lobe_sel(a, 18, f5, live)
        s3 = _lobe_sel(a, 22, f5, live)
        s4 = _lobe_sel(a, 26, f5, live)
        c1 = s0 + s1
        c2 = c1 + s2
        c3 = c2 + s3
        c4 = c3 + s4
        target = c4 * u0[k]
        # the first live lobe whose cumulative weight passes the target (the last live one if rounding
        # leaves none), as sample_direction
        k4 = s4 > zero
        k3 = (s3 > zero) & ((target < c3) | (not k4))
        k2 = (s2 > zero) & ((target < c2) | (not (k3 | k4)))
        k1 = (s1 > zero) & ((target < c1) | (not (k2 | k3 | k4)))
        k0 = (s0 > zero) & ((target < s0) | (not (k1 | k2 | k3 | k4)))
        # chosen: the first of k0..k4 that holds
        hl = not k0
        slot = d0 if k0 else (d1 if k1 else (d2 if k2 else (d3 if k3 else (d4 if k4 else np.int32(-1)))))
        iq = a[16] if k1 else (a[20] if k2 else (a[24] if k3 else a[28]))
        ex = a[17] if k1 else (a[21] if k2 else (a[25] if k3 else a[29]))
        v1 = u1[k]
        v2 = u2[k]
        cphi, sphi = sincos_turns32(v1 if hl else v2)
        # log(1 − x), x = u2·(1 − e^−p), of the truncated exponential, accurate at both ends in float32:
        # 1 − x as (1 − u2) + u2·e^−p (no cancellation as u2 → 1, where 1 − x in float32 was off by 5e-4
        # relative) and log w·x/(1 − w) (log1p as Goldberg's: no cancellation as x → 0)
        x = v2 * (one - ex)
        w = (one - v2) + v2 * ex
        lg = log32(w) * (x / (one - w)) if w < one else -x
        ra = min(max(-lg * iq, zero), one) if hl else v1
        r = np.sqrt(ra)
        z = np.sqrt(max(one - ra, zero))
        cax = a[11] if hl else a[3]
        cay = a[12] if hl else a[4]
        caz = a[13] if hl else a[5]
        ccx = a[8] if hl else a[0]
        ccy = a[9] if hl else a[1]
        ccz = a[10] if hl else a[2]
        cbx = ccy * caz - ccz * cay
        cby = ccz * cax - ccx * caz
        cbz = ccx * cay - ccy * cax
        lx = r * cphi
        ly = r * sphi
        vx = lx * cax + ly * cbx + z * ccx
        vy = lx * cay + ly * cby + z * ccy
        vz = lx * caz + ly * cbz + z * ccz
        hwo = vx * ox + vy * oy + vz * oz
        wx = np.float32(2.0) * hwo * vx - ox if hl else vx
        wy = np.float32(2.0) * hwo * vy - oy if hl else vy
        wz = np.float32(2.0) * hwo * vz - oz if hl else vz
        mi = wx * ccx + wy * ccy + wz * ccz
        fold = hl & (mi < zero)
        wx = wx - np.float32(2.0) * mi * ccx if fold else wx
        wy = wy - np.float32(2.0) * mi * ccy if fold else wy
        wz = wz - np.float32(2.0) * mi * ccz if fold else wz
        inv = one / np.sqrt(wx * wx + wy * wy + wz * wz)
        none = slot < 0
        wix[k] = (zero if none else wx * inv) if on else wix[k]
        wiy[k] = (zero if none else wy * inv) if on else wiy[k]
        wiz[k] = (one if none else wz * inv) if on else wiz[k]
        lobe[k] = slot if on else lobe[k]


@numba.njit(parallel=True, **_jit)
def sample_fused32(n_l, c, tab, sc, ids, fnx, fny, fnz, mx, wox, woy, woz, u0, u1, u2, wix, wiy, wiz,
                   w_r, w_g, w_b, pdf, lobe, threads):
    """Samples of the fused path over whole chunks (``wox.size`` a multiple of CHUNK): per chunk the
    directions and lobe ids (:func:`_sample32_face`, a face a sweep), then the passes of
    :func:`eval_fused32` on them while they are in cache, then weight = value/pdf (0 and pdf 0 where the
    pdf is 0 or no lobe was chosen, as :func:`_weights`). (n_l, c, tab) from :func:`fused_plan`,
    (sc, ids) from :func:`sample_plan32`."""
    n_chunks = wox.size // CHUNK
    parts = min(n_chunks, 4 * threads)
    for part in numba.prange(parts):
        scratch = np.empty((6, CHUNK), dtype=np.float32)  # as eval_fused32
        cells = np.empty((2, CHUNK), dtype=np.int32)
        nn = np.empty((FUSED_G, CHUNK), dtype=np.float32)
        front = _row12(c, 0)
        back = _row12(c, 1)
        a0 = (sc[0, 0], sc[0, 1], sc[0, 2], sc[0, 3], sc[0, 4], sc[0, 5], sc[0, 6], sc[0, 7], sc[0, 8], sc[0, 9],
              sc[0, 10], sc[0, 11], sc[0, 12], sc[0, 13], sc[0, 14], sc[0, 15], sc[0, 16], sc[0, 17], sc[0, 18],
              sc[0, 19], sc[0, 20], sc[0, 21], sc[0, 22], sc[0, 23], sc[0, 24], sc[0, 25], sc[0, 26], sc[0, 27],
              sc[0, 28], sc[0, 29])
        a1 = (sc[1, 0], sc[1, 1], sc[1, 2], sc[1, 3], sc[1, 4], sc[1, 5], sc[1, 6], sc[1, 7], sc[1, 8], sc[1, 9],
              sc[1, 10], sc[1, 11], sc[1, 12], sc[1, 13], sc[1, 14], sc[1, 15], sc[1, 16], sc[1, 17], sc[1, 18],
              sc[1, 19], sc[1, 20], sc[1, 21], sc[1, 22], sc[1, 23], sc[1, 24], sc[1, 25], sc[1, 26], sc[1, 27],
              sc[1, 28], sc[1, 29])
        i0 = (ids[0, 0], ids[0, 1], ids[0, 2], ids[0, 3], ids[0, 4])
        i1 = (ids[1, 0], ids[1, 1], ids[1, 2], ids[1, 3], ids[1, 4])
        for ci in range(part * n_chunks // parts, (part + 1) * n_chunks // parts):
            lo = ci * CHUNK
            hi = lo + CHUNK
            ox = wox[lo:hi]
            oy = woy[lo:hi]
            oz = woz[lo:hi]
            ix = wix[lo:hi]
            iy = wiy[lo:hi]
            iz = wiz[lo:hi]
            o_r = w_r[lo:hi]
            o_g = w_g[lo:hi]
            o_b = w_b[lo:hi]
            o_p = pdf[lo:hi]
            lb = lobe[lo:hi]
            n_front = 0
            for k in range(CHUNK):
                n_front += 1 if fnx * ox[k] + fny * oy[k] + fnz * oz[k] >= np.float32(0.0) else 0
            if n_front > 0:
                _sample32_face(0, a0, i0, fnx, fny, fnz, ox, oy, oz, u0[lo:hi], u1[lo:hi], u2[lo:hi], ix, iy, iz, lb)
            if n_front < CHUNK:
                _sample32_face(1, a1, i1, fnx, fny, fnz, ox, oy, oz, u0[lo:hi], u1[lo:hi], u2[lo:hi], ix, iy, iz, lb)
            _fused_frame32(front, back, fnx, fny, fnz, mx, ox, oy, oz, ix, iy, iz, o_r, o_g, o_b, scratch[0],
                           scratch[1], scratch[2], scratch[3], scratch[4], scratch[5], cells[0], cells[1])
            if n_l > 0:
                _fused_lookup32(n_l, tab, cells[0], scratch[3], cells[1], scratch[4], nn)
                if n_front > 0:
                    _fused_lobes32(n_l, c, 0, scratch[0], scratch[1], scratch[2], scratch[5], nn, o_r, o_g, o_b)
                if n_front < CHUNK:
                    _fused_lobes32(n_l, c, 1, scratch[0], scratch[1], scratch[2], scratch[5], nn, o_r, o_g, o_b)
            if n_front > 0:
                _fused_pdf32(n_l, c, 0, fnx, fny, fnz, ox, oy, oz, ix, iy, iz, o_p)
            if n_front < CHUNK:
                _fused_pdf32(n_l, c, 1, fnx, fny, fnz, ox, oy, oz, ix, iy, iz, o_p)
            for k in range(CHUNK):
                ok = (o_p[k] > np.float32(0.0)) & (lb[k] >= 0)
                inv = np.float32(1.0) / o_p[k] if ok else np.float32(0.0)
                o_r[k] *= inv
                o_g[k] *= inv
                o_b[k] *= inv
                o_p[k] = o_p[k] if ok else np.float32(0.0)


def sample_directions(F, slot_row, slot_frame, norm_tab, fresnel_tab, aniso_tab, wox, woy, woz, u0, u1, u2,
                      wix, wiy, wiz, lobe):
    """Sample N directions (chunked, vectorized; same distribution as :func:`sample_direction`).

    Every point goes through the vectorized loop bodies: a last partial chunk is padded to a full
    one (its last point repeated), because LLVM's scalar remainder loop may contract
    multiply-adds differently, and a point's result must not depend on where the batch ends
    (the tracer's images are the same whatever the batch partition and thread count)."""
    stride = 1 if F.shape[1] > 1 else 0
    n = wox.size
    one_pass = stride == 0 and F.dtype == np.float32 and fused_takes(F, slot_row, slot_frame)

    def run(Fc, ins, outs):
        if one_pass:
            _sample_fused(Fc, slot_row, slot_frame, *ins, *outs)
        else:
            _sample_chunked(Fc, slot_row, slot_frame, fresnel_tab, *ins, *outs, stride, SAMPLE_CHUNK)
    _by_chunks(F, stride, (wox, woy, woz, u0, u1, u2), (wix, wiy, wiz, lobe), run)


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

