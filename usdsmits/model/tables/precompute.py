"""Regenerate ``highlight.npz``: normalization of the Gaussian highlight lobe.

The lobe is the Ashikhmin–Premože dBRDF with a Gaussian distribution (DESIGN §3)::

    D_p(h) = p·exp(−p(1 − (n·h)²)) / (π(1 − e^{−p}))
    G(wo, wi) = D_p(h) / (4(μi + μo − μi·μo))

Unnormalized it keeps only about μ/(2 − μ) of its energy at view cosine μ.
We find N(μ; p) with N(μo)·∫G·N(μi)·μi dωi = 1 for every μo by symmetric
Sinkhorn–Knopp iterations (N ← √(N / T(N))), so G·N(μi)·N(μo) is reciprocal
and has albedo 1.

The integral over wi is taken over half vectors: with s = (1 − e^{−p·u})/(1 − e^{−p}),
u = sin²θh, the measure D(h)·(n·h)·dωh is ds·dφ/(2π), so the quadrature is
exact in the lobe's own variable whatever p is (0.05° to 120° cones). The
azimuth range where wi stays above the horizon is found in closed form, so
the φ integrand is smooth and Gauss–Legendre converges fast.

Run: ``python -m usdsmits.model.tables.precompute [--check]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numba
import numpy as np

from usdsmits.model.constants import cone_to_exponent, CONE_MAX_DEGREES, CONE_MIN_DEGREES

N_X = 257  # x = √μ grid
N_P = 257  # log p grid (linear interpolation in log p must stay within 1e-4)
N_S = 256  # quadrature over the lobe variable s
N_PHI = 48  # quadrature over the valid azimuth range
MU_FLOOR = 1e-4
ITERATIONS = 60


def grids():
    x = np.linspace(0.0, 1.0, N_X)
    # Cones from 120° (widest, also the coat cap) to below 0.05° so that
    # anisotropic geometric means and layer merges stay inside the table.
    p_lo = cone_to_exponent(CONE_MAX_DEGREES) * 0.999
    p_hi = cone_to_exponent(CONE_MIN_DEGREES) * 1.001
    log_p = np.linspace(math.log(p_lo), math.log(p_hi), N_P)
    return x, log_p


@numba.njit(cache=True, inline="always")
def _interp_x(table_row, mu):
    x = math.sqrt(max(mu, 0.0)) * (table_row.size - 1)
    i = min(int(x), table_row.size - 2)
    f = x - i
    return table_row[i] * (1.0 - f) + table_row[i + 1] * f


@numba.njit(cache=True, parallel=True)
def _lobe_integrals(x, log_p, norm, s_nodes, s_weights, t_nodes, t_weights):
    """T(N)(μo) and the Schlick-weighted version for every (p, μo)."""
    n_p, n_x = norm.shape
    t_plain = np.zeros((n_p, n_x))
    t_schlick = np.zeros((n_p, n_x))
    for job in numba.prange(n_p * n_x):
        ip = job // n_x
        ix = job % n_x
        p = math.exp(log_p[ip])
        mu_o = max(x[ix] * x[ix], MU_FLOOR)
        sin_o = math.sqrt(max(0.0, 1.0 - mu_o * mu_o))
        one_minus_e = -math.expm1(-p)
        row = norm[ip]
        acc = 0.0
        acc_s = 0.0
        for js in range(s_nodes.size):
            s = s_nodes[js]
            u = -math.log1p(-s * one_minus_e) / p  # sin²θh
            if u >= 1.0:
                continue
            cos_h = math.sqrt(1.0 - u)
            sin_h = math.sqrt(u)
            # wi above horizon ⟺ cos φ > −cosθo·cos2θh / (sinθo·sin2θh)
            cos2h = 1.0 - 2.0 * u
            sin2h = 2.0 * sin_h * cos_h
            denom = sin_o * sin2h
            if denom <= 1e-300:
                phi_max = math.pi if cos2h > 0.0 else 0.0
            else:
                k = -mu_o * cos2h / denom
                if k <= -1.0:
                    phi_max = math.pi
                elif k >= 1.0:
                    phi_max = 0.0
                else:
                    phi_max = math.acos(k)
            if phi_max <= 0.0:
                continue
            inner = 0.0
            inner_s = 0.0
            for jt in range(t_nodes.size):
                phi = t_nodes[jt] * phi_max
                h_dot_o = sin_o * sin_h * math.cos(phi) + mu_o * cos_h
                mu_i = 2.0 * h_dot_o * cos_h - mu_o
                if mu_i <= 0.0 or h_dot_o <= 0.0:
                    continue
                g = h_dot_o * mu_i / ((mu_i + mu_o - mu_i * mu_o) * cos_h)
                v = g * _interp_x(row, mu_i) * t_weights[jt]
                inner += v
                inner_s += v * (1.0 - h_dot_o) ** 5
            # φ ∈ [−φmax, φmax]; measure ds·dφ/(2π)
            scale = s_weights[js] * 2.0 * phi_max / (2.0 * math.pi)
            acc += inner * scale
            acc_s += inner_s * scale
        t_plain[ip, ix] = acc
        t_schlick[ip, ix] = acc_s
    return t_plain, t_schlick


def _gauss_01(n):
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return 0.5 * (nodes + 1.0), 0.5 * weights


def solve(verbose=True):
    x, log_p = grids()
    s_nodes, s_weights = _gauss_01(N_S)
    t_nodes, t_weights = _gauss_01(N_PHI)
    norm = np.ones((N_P, N_X))
    t_plain, _ = _lobe_integrals(x, log_p, norm, s_nodes, s_weights, t_nodes, t_weights)
    norm = 1.0 / np.sqrt(np.maximum(t_plain, 1e-12))
    for it in range(ITERATIONS):
        t_plain, t_schlick = _lobe_integrals(x, log_p, norm, s_nodes, s_weights, t_nodes, t_weights)
        albedo = norm * t_plain
        err = np.abs(albedo - 1.0).max()
        if verbose:
            print(f"iteration {it}: max |albedo - 1| = {err:.2e}", file=sys.stderr)
        if err < 2e-6:
            break
        norm = np.sqrt(norm / np.maximum(t_plain, 1e-12))
    t_plain, t_schlick = _lobe_integrals(x, log_p, norm, s_nodes, s_weights, t_nodes, t_weights)
    return {
        "x": x,
        "log_p": log_p,
        "norm": norm,
        "albedo": norm * t_plain,
        "fresnel": norm * t_schlick,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with the stored table instead of writing")
    args = ap.parse_args(argv)
    t0 = time.time()
    data = solve()
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(here, "highlight.npz")
    if args.check:
        with np.load(path) as old:
            diff = max(float(np.abs(old[k] - data[k]).max()) for k in ("norm", "fresnel"))
        print(f"max difference to stored table: {diff:.3e}")
        return 0 if diff < 1e-6 else 1
    np.savez_compressed(path, **data)
    print(f"wrote {path} in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
