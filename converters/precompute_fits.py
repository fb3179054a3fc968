"""Build the fit tables of :mod:`converters.fit` (``converters/tables/fits.npz``). Deterministic.

Usage: ``PYTHONPATH=. python converters/precompute_fits.py [--out PATH] [--quick]``

For each target lobe family (``storm``: Storm's previewSurface specular with its ε's; ``ggx``: the
textbook UsdPreviewSurface specular; ``mx``: MaterialX GGX with height-correlated Smith, as OpenPBR
and Standard Surface use), and each pair of white Smits highlight lobes (cones ``cones[i] ≤
cones[j]`` degrees, energy share ``shares[k]`` in the sharp one), find the roughness g and gain k
minimising the relative L1 Σ W |k·T_g − S| / Σ W S on the fit quadrature
(:func:`converters.fit.direction_grid`), the gain matching the energy (Σ W k T_g = Σ W S), g by a
log-spaced scan refined with bounded Brent.
``lambert_<family>[i, k]``: the same for one Smits lobe of cone ``cones[i]`` holding energy share
``lambert_shares[k]`` plus a white Lambertian holding the rest. Also the UsdPreviewSurface diffuse
linear map (a⊥, a∥) per family (plain L2 projection).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from converters import fit as F  # noqa: E402
    from converters import microfacet as mf  # noqa: E402
    from converters.preview_surface import PreviewSurfaceParams, eval_preview, STORM_PI  # noqa: E402
else:
    from . import fit as F
    from . import microfacet as mf
    from .preview_surface import PreviewSurfaceParams, eval_preview, STORM_PI

from scipy.optimize import minimize_scalar  # noqa: E402

from usdsmits.model import constants as K  # noqa: E402
from usdsmits.model import layout as LY  # noqa: E402
from usdsmits.model.bsdf import eval_bsdf  # noqa: E402
from usdsmits.model.lobes import Lobe, LobeSet  # noqa: E402

CONES = np.geomspace(0.05, 120.0, 14)
SHARES = np.linspace(0.0, 1.0, 6)
#: energy shares of the Smits lobe in the lobe + Lambertian table
LSHARES = np.linspace(0.0, 1.0, 11)
G_MIN = 0.002
#: MaterialX GGX clamps α ≥ 1e-4 (roughness 0.01) and its D carries a 1e-12 in the denominator, so
#: below ~0.01 every roughness evaluates alike: scan from there
G_MIN_FAMILY = {"mx": 0.01}
#: gains above this are not representable (F0 ≤ 1) and only arise where the target cannot resolve
#: the lobe (MaterialX GGX under 0.2°): the energy match is capped there
GAIN_MAX = 2.0
#: the Lambertian table needs more: the roughest GGX lobes keep little of their energy single-scattered
LAMBERT_GAIN_MAX = 4.0


def fit_grid():
    return F.direction_grid(8, 20, 16, 12, True, (0.0,))


def smits_white(c_sharp, c_broad, share, wo, wi):
    """Two white Smits highlight lobes (sharp: reflection slot, broad: specular slot)."""
    n = np.array([[0.0, 0.0, 1.0]])
    t = np.array([[1.0, 0.0, 0.0]])
    lobes = {}
    for slot, cone, s in ((LY.REFLECTION[0], c_sharp, share), (LY.SPECULAR[0], c_broad, 1.0 - share)):
        if s <= 0:
            continue
        p = np.array([float(K.cone_to_exponent(cone))])
        col = np.full((1, 3), s)
        lobes[slot] = Lobe(cperp=col, cpar=col.copy(), normal=n, tangent=t, p_t=p, p_b=p.copy())
    ls = LobeSet(lobes, n, dtype=np.float64)
    return eval_bsdf(ls, wo, wi)[:, 0]


def target_white(family, g, wo, wi):
    if family in ("storm", "ggx"):
        p = PreviewSurfaceParams(use_specular_workflow=1, specular_color=(1.0, 1.0, 1.0), diffuse_color=(0, 0, 0),
                                 roughness=float(g))
        return eval_preview(p, wo, wi, exact=(family == "storm"), lobes="s")[:, 0]
    return mf.ggx_reflection(wo, wi, mf.alpha_from_roughness(float(g)), None)[0]


def _l1_energy(family, u, S, wo, wi, W, SW, gain_max=None):
    """(relative L1, gain, T) of gain × target lobe of roughness e^u against S, gain matching energy."""
    T = target_white(family, math.exp(u), wo, wi)
    cap = GAIN_MAX if gain_max is None else gain_max
    k = min(max(float(np.sum(W * S) / max(np.sum(W * T), 1e-300)), 0.0), cap)
    return float(np.sum(W * np.abs(k * T - S)) / SW), k, T


def fit_lobe(family, S, wo, wi, W, gain_max=None):
    """Best (roughness, gain, residual) of one target lobe for the Smits values ``S``.

    Objective: the reported figure itself, the relative L1 of the cosine-weighted BSDFs
    Σ W |k·T_g − S| / Σ W S, with the gain k matching the energy (Σ W k T_g = Σ W S, capped at
    GAIN_MAX or ``gain_max``; so the directional albedo averaged over view cosines is kept); g by a log-spaced scan refined
    with bounded Brent. (An earlier relative-L2 objective weighted by 1/(S + 0.1) let the
    GGX tails dominate and fitted sharp lobes with a fraction of their energy.)
    """
    SW = max(float(np.sum(W * S)), 1e-300)
    g_lo = G_MIN_FAMILY.get(family, G_MIN)
    us = np.linspace(math.log(g_lo), 0.0, 40)
    vals = [_l1_energy(family, u, S, wo, wi, W, SW, gain_max)[0] for u in us]
    i = int(np.argmin(vals))
    lo, hi = us[max(i - 1, 0)], us[min(i + 1, len(us) - 1)]
    r = minimize_scalar(lambda u: _l1_energy(family, u, S, wo, wi, W, SW, gain_max)[0], bounds=(lo, hi),
                        method="bounded", options=dict(xatol=1e-4))
    u = float(r.x) if r.fun <= vals[i] else us[i]
    resid, k, _ = _l1_energy(family, u, S, wo, wi, W, SW, gain_max)
    return math.exp(u), k, resid


def build(families=F.FAMILIES, cones=CONES, shares=SHARES, log=print):
    wo, wi, W, _ = fit_grid()
    out = {"cones": cones, "shares": shares, "lambert_shares": LSHARES}
    nc, ns = len(cones), len(shares)
    for fam in families:
        t0 = time.time()
        tab = np.zeros((nc, nc, ns, 3))
        for i in range(nc):
            S = smits_white(cones[i], cones[i], 1.0, wo, wi)
            tab[i, i, :] = fit_lobe(fam, S, wo, wi, W)
            for j in range(i + 1, nc):
                for k, s in enumerate(shares):
                    if s >= 1.0:
                        tab[i, j, k] = tab[i, i, 0]
                        continue
                    if s <= 0.0:
                        tab[i, j, k] = fit_lobe(fam, smits_white(cones[j], cones[j], 1.0, wo, wi), wo, wi, W)
                        continue
                    S = smits_white(cones[i], cones[j], s, wo, wi)
                    tab[i, j, k] = fit_lobe(fam, S, wo, wi, W)
                    # symmetric entry: the "sharp" index holds the broader lobe
                for k in range(ns):
                    tab[j, i, ns - 1 - k] = tab[i, j, k]
        out[f"merge_{fam}"] = tab
        # a Smits lobe (share s) plus a white Lambertian μi/π (share 1 − s): how a metal target,
        # which has no diffuse, holds a rough Smits metal's Lambertian part (and rougher GGX lobes
        # than a 120° Smits cone can give)
        lam = np.zeros((nc, len(LSHARES), 3))
        lamb = wi[:, 2] / math.pi
        for i in range(nc):
            one = smits_white(cones[i], cones[i], 1.0, wo, wi)
            for k, s in enumerate(LSHARES):
                lam[i, k] = fit_lobe(fam, s * one + (1.0 - s) * lamb, wo, wi, W, LAMBERT_GAIN_MAX)
        out[f"lambert_{fam}"] = lam
        log(f"merge_{fam} + lambert_{fam}: {time.time() - t0:.1f} s")
    # UsdPreviewSurface diffuse map: Ψ = (1 − (1 − h·wo)^5)·μi/π_f against the Smits bases
    h = wo + wi
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    fres = np.maximum(0.0, 1.0 - np.sum(wo * h, axis=1)) ** 5
    g = lambda mu: 1.0 - (1.0 - mu) ** 5  # noqa: E731
    phi1 = g(wo[:, 2]) * g(wi[:, 2]) * wi[:, 2] / math.pi
    phi2 = wi[:, 2] / math.pi
    for fam, pi in (("storm", STORM_PI), ("ggx", math.pi)):
        psi = (1.0 - fres) * wi[:, 2] / pi
        den = np.sum(W * psi * psi)
        out[f"preview_diffuse_{fam}"] = np.array([np.sum(W * psi * phi1) / den, np.sum(W * psi * phi2) / den])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=F.TABLE_PATH)
    args = ap.parse_args(argv)
    t0 = time.time()
    tables = build()
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    np.savez_compressed(args.out, **tables)
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes) in {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
