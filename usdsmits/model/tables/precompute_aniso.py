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
  when no axis is clipped), over the whole range of :mod:`.precompute`
  (cones 120° to 0.05°): anisotropy still changes N by ~1e-3 at 85° view for
  a 0.5° cone with a = 1, so there is no cut-off row. Rows are uniform in
  ζ = ln g + 4(1 − e^{−(ln g − ln g₀)/2}) (:func:`zeta`): 3× denser at the
  wide end, where N curves most in ln g;
- β = log10(p_hi/p_lo)/2 ∈ [0, 1] (p_lo = min(p_t, p_b), p_hi = max), i.e.
  p_lo = g·k, p_hi = g/k with k = 10^−β (= 1 − 0.9|a| for an unclipped lobe).
  N follows the wide axis' exponent ln p_lo = ln g + ln k, so a grid uniform
  in ln k is far better than one uniform in |a| (which crowds the change
  into |a| → 1); clipped lobes simply get a smaller β;
- x = √μ (as in the isotropic table);
- s = |w_n|/(|w_w| + |w_n|) = tanφ/(1 + tanφ) ∈ [0, 1], w_w and w_n the
  direction's components along the wide and the narrow axis. N is even in φ
  and in φ − π/2 (negative anisotropy is the same table with the axes
  swapped). At grazing views close to the narrow axis N has features ~0.1 rad
  wide in φ, which cos²φ (quadratic in φ there) cannot resolve on a uniform
  grid; s is nearly proportional to φ.

The nodes use the exact exponents p_lo = g·k, p_hi = g/k without the cone
clip (g·k may fall below the 120° exponent at the widest rows: still a valid
lobe), so interpolation between rows needs no special case.

Quadrature. The wi integral is done over half vectors with the lobe's own
measure, D(h)(n·h) dωh = du1 du2 in the sampler's variables of
``sample_highlight`` (ψ = 2π·u1, tan φh = √(p_t/p_b)·tan ψ,
q = p_t cos²φh + p_b sin²φh, u = sin²θh = −ln(1 − u2(1 − e^{−q}))/q), and
dωi = 4|h·wo| dωh, so that

    T(N)(wo) = ∫∫ N(wi)·μi·(h·wo) / ((μi + μo − μi μo)·(n·h)) du1 du2

over the h with μi > 0: bounded and continuous at the horizon (the μi factor)
for any width. Three changes of variable keep the integrand analytic, which
took the error at 96×96 points from ~1e-3 to ~1e-6 for wide lobes (checked
against 384×384 and 1024×1024):

- the horizon is found in closed form: μi = A·sin 2θh + μo·cos 2θh with
  A = sinθo·cos(φh − φo), so θh < θmax = (atan2(A, μo) + π/2)/2, which also
  implies h·wo > 0; the radial integral stops exactly there;
- radially, two Gauss–Legendre panels: u ∈ [0, u₁] with u = u₁·v²,
  u₁ = min(u_max/2, 20/q) (du2 = q e^{−qu}/(1 − e^{−q}) du; the sampler's u2
  itself has a log singularity at u2 → 1 and √u one at 0), then θh ∈ [θ₁, θmax]
  in θh (no √(1 − u) branch point near grazing);
- in azimuth, the sampler's map with r = √(p_t/p_b) squeezes the narrow
  direction into a small part of ψ for r → 0.1; we use tan φh = √r·tan ψ
  (midpoint rule, periodic) and carry the ratio of the two φh densities.

For every (g, β) slice the discretized operator is assembled once as a dense
matrix K over the (x, s) nodes, each sample's weight scattered onto the nodes
with the weights of the lookup (bilinear in (x, s) on S = N·x, see below), so
the solution is exactly self-consistent with the lookup inside a slice; the
Sinkhorn iterations (≤ 17 to 2e-6 from N₀ = 1/√T(1)) are then matrix–vector
products.

Stored quantity. For narrow lobes N ≈ √((2 − μ)/μ) away from grazing, steep
in x near 0; the table stores S = N·x (≈ √(2 − μ) there, linear in x near 0
for wide lobes) and the lookup returns S/x.

Bias. Multilinear interpolation between (ln g, β) nodes overshoots (N is
convex there) by up to ~3e-3 in albedo on this grid, while the required band
is [0.97, 1.001]. Nodes with β ≥ β₁ (the first anisotropic node) are scaled by
√(1 − ε) (albedo 1 − ε at the nodes), ε = BIAS = 2e-3 for narrow lobes and up
to 2.5·BIAS at the widest rows (:func:`target_scale`), linearly less below
β₁; the isotropic β = 0 nodes are left exact, so a = 0 reproduces
``highlight.npz``.

Cost: 77 × 9 slices (ln g steps 0.07 at 120° to 0.26 at 0.05°) of 65 × 33 nodes, 64 × 64 samples per node, about 4
minutes on 2 cores; 1.5 M float32 entries, ~5 MB compressed.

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

N_P = 77  # ln g rows (step ≈ 0.2)
N_A = 9  # β nodes in [0, 1], β = log10(p_hi/p_lo)/2 (k = 10^−β)
N_X = 65  # x = √μ nodes in [0, 1]
N_C = 33  # s nodes in [0, 1], s = |w_n|/(|w_w| + |w_n|) (w: wide axis, n: narrow axis)
N_U1 = 64  # midpoint nodes in u1 (periodic azimuth)
N_U2 = 32  # Gauss–Legendre nodes per radial panel
MU_FLOOR = 1e-4
RADIAL_CUT = 20.0  # the radial panel in u ends at RADIAL_CUT/q (tail weight e^-20)
ITERATIONS = 200
ZETA_A = 4.0  # row coordinate ζ = ln g + A(1 − e^{−(ln g − ln g₀)/L})
ZETA_L = 2.0
TOLERANCE = 2e-6
# Target albedo 1 − BIAS at anisotropic nodes (β ≥ first node, linear below):
# multilinear interpolation in (ln g, β) overshoots between nodes by up to
# ~2·BIAS; the allowed band is asymmetric ([0.97, 1.001]), so aim low.
BIAS = 2e-3
BIAS_WIDE = 1.5  # ... times 1 + 1.5·e^{−(ln g − ln g₀)/2} (2.5× at the widest rows)


def zeta(log_g, log_g0, a=ZETA_A, length=ZETA_L):
    """Row coordinate ζ(ln g) = ln g + A·(1 − e^{−(ln g − ln g₀)/L}), uniform over the rows.

    Linear interpolation in ln g overshoots most at the widest lobes (N's
    curvature in ln g there is ~10× that of narrow lobes), so rows are
    (1 + A/L) = 3× denser at the wide end, relaxing to uniform in ln g.
    """
    return log_g + a * (1.0 - np.exp(-(np.asarray(log_g) - log_g0) / length))


def grids(n_p=N_P, n_a=N_A, n_x=N_X, n_c=N_C):
    """(ln g, β, x, s) nodes; the ln g rows are uniform in :func:`zeta`."""
    p_lo = float(cone_to_exponent(CONE_MAX_DEGREES)) * 0.999
    p_hi = float(cone_to_exponent(CONE_MIN_DEGREES)) * 1.001
    l0, l1 = math.log(p_lo), math.log(p_hi)
    z = np.linspace(float(zeta(l0, l0)), float(zeta(l1, l0)), n_p)
    # invert ζ (monotone) by bisection-free Newton steps
    log_p = z.copy()
    for _ in range(50):
        f = zeta(log_p, l0) - z
        df = 1.0 + ZETA_A / ZETA_L * np.exp(-(log_p - l0) / ZETA_L)
        log_p = log_p - f / df
    log_p[0] = l0
    beta = np.linspace(0.0, 1.0, n_a)
    x = np.linspace(0.0, 1.0, n_x)
    c = np.linspace(0.0, 1.0, n_c)
    return log_p, beta, x, c


def axis_exponents(g, beta):
    """(p_wide, p_narrow) of a table node: g·k and g/k, k = 10^−β."""
    k = 10.0 ** (-beta)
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
        # azimuth coordinate s = |w_b|/(|w_t| + |w_b|) = tanφ/(1 + tanφ)
        ln_ = math.sqrt((1.0 - c[ic]) ** 2 + c[ic] ** 2)
        co = (1.0 - c[ic]) / ln_
        so = c[ic] / ln_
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
                ci = (abs(wiy) + 0.5e-300) / (abs(wix) + abs(wiy) + 1e-300) * sc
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


def solve_grid(log_p, beta, x, c, quad, verbose=True):
    norm = np.empty((log_p.size, beta.size, x.size, c.size))
    albedo = np.empty_like(norm)
    worst = 0
    for ip in range(log_p.size):
        g = math.exp(log_p[ip])
        for ia in range(beta.size):
            pw, pn = axis_exponents(g, beta[ia])
            norm[ip, ia], albedo[ip, ia], it = solve_slice(pw, pn, x, c, quad)
            worst = max(worst, it)
        if verbose:
            print(f"row {ip}/{log_p.size} (cone {2 * math.degrees(math.asin(min(1.0, math.sqrt(math.log(10) / g)))):.3g}°): "
                  f"max |albedo - 1| = {np.abs(albedo[ip] - 1).max():.2e}, iterations <= {worst}", file=sys.stderr)
    return norm, albedo


def target_scale(log_p, beta):
    """√(1 − ε) per (ln g, β) node: N is scaled by this after solving.

    ε = BIAS·w(g)·min(1, β/β₁), w = 1 + 1.5·e^{−(ln g − ln g₀)/2}: the widest
    lobes overshoot most between β = 0 (left exact) and β₁.
    """
    log_p = np.asarray(log_p, dtype=np.float64)[:, None]
    beta = np.asarray(beta, dtype=np.float64)[None, :]
    w = 1.0 + BIAS_WIDE * np.exp(-(log_p - log_p[0, 0]) / ZETA_L)
    return np.sqrt(1.0 - BIAS * w * np.minimum(1.0, beta * (N_A - 1)))


def solve(verbose=True):
    log_p, beta, x, c = grids()
    norm, albedo = solve_grid(log_p, beta, x, c, quadrature(), verbose)
    scale = target_scale(log_p, beta)[:, :, None, None]
    norm = norm * scale
    # stored: S = N·x (N at x = 0 is not needed by the lookup)
    table = norm * x[None, None, :, None]
    return {
        "log_p": log_p,
        "zeta": np.array([log_p[0], ZETA_A, ZETA_L, (float(zeta(log_p[-1], log_p[0])) - log_p[0]) / (log_p.size - 1)]),
        "beta": beta,
        "x": x,
        "s": c,
        "table": table.astype(np.float32),
        "bias": np.float64(BIAS),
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
