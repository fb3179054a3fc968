"""Regenerate ``anisotropic.npz``: normalization of the anisotropic highlight lobe.

The lobe (DESIGN §3) is the Ashikhmin–Premože dBRDF with an anisotropic
Gaussian distribution, exponents p_t along the tangent and p_b along the
bitangent::

    D(h) = √(p_t p_b)·exp(−(p_t h_t² + p_b h_b²)) / (π(1 − e^{−q})),
    q = (p_t h_t² + p_b h_b²)/(h_t² + h_b²)                   (∫D·(n·h) dωh = 1)
    G(wo, wi) = D(h) / (4(μi + μo − μi·μo))

and it is normalized symmetrically, value = G·N(wi)·N(wo)·μi, with N solving

    N(wo)·∫G(wo, wi)·N(wi)·μi dωi = 1        for every wo,

by symmetric Sinkhorn–Knopp iterations N ← √(N / T(N)), T(N)(wo) = ∫G·N·μi dωi.
The isotropic table (:mod:`.precompute`) does this for N(μ); an anisotropic
lobe needs N(μ, φ), φ the azimuth of the direction in the tangent frame.

Parameterization. N depends only on the lobe's shape, i.e. on (p_t, p_b):

- g = √(p_t·p_b), the geometric-mean exponent (the isotropic p of the layer
  when the axes are not clipped), on a uniform ln g grid over the whole range
  of :mod:`.precompute` (cones 120° to 0.05°);
- α = (1 − √(p_lo/p_hi))/0.9 ∈ [0, 1] with p_lo = min(p_t, p_b), p_hi = max:
  the artist |anisotropy| when the axes are not clipped (p_lo = g·k,
  p_hi = g/k, k = 1 − 0.9|a|); clipped lobes simply get a smaller α;
- x = √μ (as in the isotropic table) and c = cos²φ measured from the WIDE axis
  (the one with exponent p_lo): N is even in φ and in φ − π/2, so it is a
  smooth function of c = (1 + cos 2φ)/2 ∈ [0, 1]. Negative anisotropy (wide
  bitangent) is the same table with c → 1 − c.

The tabulated nodes use the exact exponents p_lo = g·k, p_hi = g/k (no clip;
g·k may fall below the 120° exponent at the widest rows, which is a valid
lobe, so interpolation between rows needs no special case).

Quadrature. The wi integral is done in the sampler's own variables
(u1, u2) ∈ [0, 1)² (``sample_highlight``): ψ = 2π·u1, (cos φh, sin φh) ∝
(√p_b cos ψ, √p_t sin ψ), q = p_t cos²φh + p_b sin²φh,
u = sin²θh = −ln(1 − u2(1 − e^{−q}))/q, for which D(h)(n·h) dωh = du1 du2.
With dωi = 4|h·wo| dωh,

    T(N)(wo) = ∫∫ N(wi)·μi·(h·wo) / ((μi + μo − μi μo)·(n·h)) du1 du2

over the h with μi > 0: bounded and continuous at the horizon (the μi factor),
for any width. u1 is periodic (midpoint rule, spectrally accurate away from
the horizon cut), u2 uses Gauss–Legendre. For every (g, α) slice the
discretized operator is assembled once as a dense matrix K over the (x, c)
nodes, scattering each sample's weight onto the nodes with the bilinear
weights of the lookup (so the solved table is exactly self-consistent with
bilinear interpolation in (x, c) inside a slice); the Sinkhorn iterations are
then matrix–vector products.

Stored quantity. For narrow lobes N ≈ √((2 − μ)/μ) away from grazing, steep
in x near 0, so linear interpolation of N itself overshoots (albedo > 1).
The table stores S = N·x instead (smooth: ≈ √(2 − μ) for narrow lobes, linear
in x near 0 for wide ones) and the lookup returns S/max(x, x₁) with x₁ the
first node, i.e. N is held constant below the first node.

Run: ``python -m usdsmits.model.tables.precompute_aniso [--check]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numba
import numpy as np

from usdsmits.model.constants import ANISOTROPY_STRETCH, CONE_MAX_DEGREES, CONE_MIN_DEGREES, cone_to_exponent

N_P = 49  # ln g rows
N_A = 9  # α = |a| nodes in [0, 1]
N_X = 65  # x = √μ nodes in [0, 1]
N_C = 9  # c = cos²φ nodes in [0, 1] (φ from the wide axis)
N_U1 = 96  # midpoint nodes in u1 (periodic azimuth)
N_U2 = 48  # Gauss–Legendre nodes in u2
MU_FLOOR = 1e-4
RADIAL_CUT = 20.0  # the radial panel in u ends at RADIAL_CUT/q (tail weight e^-20)
ITERATIONS = 200
TOLERANCE = 2e-6


def grids():
    p_lo = float(cone_to_exponent(CONE_MAX_DEGREES)) * 0.999
    p_hi = float(cone_to_exponent(CONE_MIN_DEGREES)) * 1.001
    log_p = np.linspace(math.log(p_lo), math.log(p_hi), N_P)
    a = np.linspace(0.0, 1.0, N_A)
    x = np.linspace(0.0, 1.0, N_X)
    c = np.linspace(0.0, 1.0, N_C)
    return log_p, a, x, c


def axis_exponents(g, a):
    """(p_wide, p_narrow) of a table node: g·k and g/k, k = 1 − 0.9·α."""
    k = 1.0 - ANISOTROPY_STRETCH * a
    return g * k, g / k


def _gauss_01(n):
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return 0.5 * (nodes + 1.0), 0.5 * weights


@numba.njit(cache=True, parallel=True)
def _kernel_matrix(p_t, p_b, x, c, u1, w1, u2, w2):
    """K[j, k]: T(N)(node j) = Σ_k K[j, k]·N[k] over the flattened (x, c) nodes.

    The wide axis is t (p_t ≤ p_b); node j = ix·n_c + ic has μo = max(x², floor)
    and cos²φo = c. Each sample's weight goes to the four (x, c) nodes around
    wi with bilinear weights, matching the lookup.
    """
    n_x = x.size
    n_c = c.size
    m = n_x * n_c
    K = np.zeros((m, m))
    r_lobe = math.sqrt(p_t / p_b)
    r_map = math.sqrt(r_lobe)
    sx = n_x - 1.0
    sc = n_c - 1.0
    for j in numba.prange(m):
        ix = j // n_c
        ic = j % n_c
        mu_o = max(x[ix] * x[ix], MU_FLOOR)
        sin_o = math.sqrt(max(0.0, 1.0 - mu_o * mu_o))
        co = math.sqrt(c[ic])
        so = math.sqrt(max(0.0, 1.0 - c[ic]))
        wox = sin_o * co
        woy = sin_o * so
        woz = mu_o
        row = K[j]
        for a1 in range(u1.size):
            # Azimuth: the sampler maps ψ = 2π·u1 to tan φh = r·tan ψ with
            # r = √(p_t/p_b), i.e. φh has density r/(r²cos²φh + sin²φh)/(2π).
            # For strongly anisotropic lobes (r down to 0.1) that map squeezes
            # the narrow direction, where the horizon bound still varies, into
            # a small part of ψ; we map with r' = √r instead and carry the
            # ratio of the two densities (smooth and periodic).
            psi = 2.0 * math.pi * u1[a1]
            cx = math.cos(psi)
            cy = r_map * math.sin(psi)
            rr = math.sqrt(cx * cx + cy * cy)
            cphi = cx / rr
            sphi = cy / rr
            c2 = cphi * cphi
            s2h = sphi * sphi
            w_phi = (r_lobe / (r_lobe * r_lobe * c2 + s2h)) * ((r_map * r_map * c2 + s2h) / r_map)
            q = p_t * cphi * cphi + p_b * sphi * sphi
            # μi = A·sin 2θh + μo·cos 2θh with A = sinθo·cos(φh − φo): wi is above
            # the horizon for θh < (atan2(A, μo) + π/2)/2, which also gives h·wo > 0
            big_a = sin_o * (cphi * co + sphi * so)
            th_max = 0.5 * (math.atan2(big_a, mu_o) + 0.5 * math.pi)
            u_max = math.sin(th_max) ** 2
            # Radial integral (du2 = q·e^{−q u}/(1 − e^{−q}) du) on two panels:
            # [0, u1] with u = u1·v², u1 = min(u_max/2, R/q), where the integrand
            # e^{−q u1 v²}·2v·(smooth) is analytic in v whatever the width (the
            # sampler's own u2 would put a log singularity at u2 → 1 for wide
            # lobes), and [θ1, θmax] in θh itself, which avoids the √(1 − u)
            # branch point near grazing; beyond R/q the weight is below e^{−R}.
            u_mid = min(0.5 * u_max, RADIAL_CUT / q)
            th_mid = math.asin(math.sqrt(u_mid))
            inv_norm = -1.0 / math.expm1(-q)
            for a2 in range(2 * u2.size):
                if a2 < u2.size:
                    v = u2[a2]
                    u = u_mid * v * v
                    jac = q * math.exp(-q * u) * inv_norm * 2.0 * u_mid * v * w2[a2]
                else:
                    th = th_mid + (th_max - th_mid) * u2[a2 - u2.size]
                    u = math.sin(th) ** 2
                    jac = q * math.exp(-q * u) * math.sin(2.0 * th) * inv_norm * (th_max - th_mid) * w2[a2 - u2.size]
                sh = math.sqrt(u)
                ch = math.sqrt(1.0 - u)
                hx = sh * cphi
                hy = sh * sphi
                hwo = hx * wox + hy * woy + ch * woz
                mu_i = 2.0 * hwo * ch - woz
                if mu_i <= 0.0 or hwo <= 0.0:
                    continue
                wix = 2.0 * hwo * hx - wox
                wiy = 2.0 * hwo * hy - woy
                wgt = jac * w_phi * w1[a1] * mu_i * hwo / ((mu_i + mu_o - mu_i * mu_o) * ch)
                # scatter onto the nodes with the lookup's weights: in cell kx the
                # lookup returns (S_k (1 − f) + S_k+1 f)/x with S = N·x
                xw = math.sqrt(min(mu_i, 1.0))
                xi = xw * sx
                kx = min(int(xi), n_x - 2)
                fx = xi - kx
                wx0 = x[kx] * (1.0 - fx) / xw
                wx1 = x[kx + 1] * fx / xw
                s2 = wix * wix + wiy * wiy
                ci = (wix * wix + 0.5e-300) / (s2 + 1e-300) * sc
                kc = min(int(ci), n_c - 2)
                fc = ci - kc
                b0 = kx * n_c + kc
                b1 = b0 + n_c
                row[b0] += wgt * wx0 * (1.0 - fc)
                row[b0 + 1] += wgt * wx0 * fc
                row[b1] += wgt * wx1 * (1.0 - fc)
                row[b1 + 1] += wgt * wx1 * fc
    return K


def quadrature(n_u1=N_U1, n_u2=N_U2):
    u1 = (np.arange(n_u1) + 0.5) / n_u1
    w1 = np.full(n_u1, 1.0 / n_u1)
    u2, w2 = _gauss_01(n_u2)
    return u1, w1, u2, w2


def solve_slice(p_wide, p_narrow, x, c, quad, verbose=False):
    """N on the (x, c) nodes of one lobe, and the albedo it reaches there."""
    K = _kernel_matrix(p_wide, p_narrow, x, c, *quad)
    t = K.sum(1)
    norm = 1.0 / np.sqrt(np.maximum(t, 1e-12))
    for it in range(ITERATIONS):
        t = K @ norm
        err = float(np.abs(norm * t - 1.0).max())
        if err < TOLERANCE:
            break
        norm = np.sqrt(norm / np.maximum(t, 1e-12))
    if verbose:
        print(f"  p=({p_wide:.4g}, {p_narrow:.4g}): {it} iterations, max |albedo - 1| = {err:.2e}", file=sys.stderr)
    return norm.reshape(x.size, c.size), (norm * (K @ norm)).reshape(x.size, c.size), it


def solve(verbose=True, n_u1=N_U1, n_u2=N_U2):
    log_p, a, x, c = grids()
    quad = quadrature(n_u1, n_u2)
    norm = np.empty((N_P, N_A, N_X, N_C))
    albedo = np.empty_like(norm)
    worst = 0
    for ip in range(N_P):
        g = math.exp(log_p[ip])
        for ia in range(N_A):
            pw, pn = axis_exponents(g, a[ia])
            norm[ip, ia], albedo[ip, ia], it = solve_slice(pw, pn, x, c, quad)
            worst = max(worst, it)
        if verbose:
            print(f"row {ip}/{N_P} (cone {2 * math.degrees(math.asin(math.sqrt(math.log(10) / g))):.3g}°): "
                  f"max |albedo - 1| = {np.abs(albedo[ip] - 1).max():.2e}, iterations <= {worst}", file=sys.stderr)
    # stored: S = N·x (N at x = 0 is not needed by the lookup)
    table = norm * x[None, None, :, None]
    return {
        "log_p": log_p,
        "a": a,
        "x": x,
        "c": c,
        "table": table.astype(np.float32),
        "albedo_error": np.float64(np.abs(albedo - 1.0).max()),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with the stored table instead of writing")
    args = ap.parse_args(argv)
    t0 = time.time()
    data = solve()
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(here, "anisotropic.npz")
    if args.check:
        with np.load(path) as old:
            diff = float(np.abs(old["table"].astype(np.float64) - data["table"]).max())
        print(f"max difference to stored table: {diff:.3e}")
        return 0 if diff < 1e-5 else 1
    np.savez_compressed(path, **data)
    print(f"wrote {path} in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
