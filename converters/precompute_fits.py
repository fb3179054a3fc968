"""Build the fit tables of :mod:`converters.fit` (``converters/tables/fits.npz``). Deterministic.

Usage: ``PYTHONPATH=. python converters/precompute_fits.py [--out PATH] [--quick]``

For each target lobe family (``storm``: Storm's previewSurface specular with its ε's; ``ggx``: the
textbook UsdPreviewSurface specular; ``mx``: MaterialX GGX with height-correlated Smith, as OpenPBR
and Standard Surface use), and each pair of white Smits highlight lobes (cones ``cones[i] ≤
cones[j]`` degrees, energy share ``shares[k]`` in the sharp one), find the roughness g and gain k
minimising Σ W (k·T_g − S)² / (S + 0.1) on the fit quadrature (:func:`converters.fit.direction_grid`):
the gain in closed form (variable projection), g by a log-spaced scan refined with bounded Brent.
Also the UsdPreviewSurface diffuse linear map (a⊥, a∥) per family (plain L2 projection).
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
G_MIN = 0.002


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


def fit_lobe(family, S, wo, wi, W):
    inv = W / (S + F._FIT_EPS)

    def solve(u):
        T = target_white(family, math.exp(u), wo, wi)
        k = max(float(np.sum(inv * T * S) / max(np.sum(inv * T * T), 1e-300)), 0.0)
        return float(np.sum(inv * (k * T - S) ** 2)), k, T

    us = np.linspace(math.log(G_MIN), 0.0, 28)
    vals = [solve(u)[0] for u in us]
    i = int(np.argmin(vals))
    lo, hi = us[max(i - 1, 0)], us[min(i + 1, len(us) - 1)]
    if hi > lo:
        r = minimize_scalar(lambda u: solve(u)[0], bounds=(lo, hi), method="bounded", options=dict(xatol=1e-3))
        u = float(r.x) if r.fun <= vals[i] else us[i]
    else:
        u = us[i]
    _, k, T = solve(u)
    resid = float(np.sum(W * np.abs(k * T - S)) / max(np.sum(W * S), 1e-300))
    return math.exp(u), k, resid


def build(families=F.FAMILIES, cones=CONES, shares=SHARES, log=print):
    wo, wi, W, _ = fit_grid()
    out = {"cones": cones, "shares": shares}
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
        log(f"merge_{fam}: {time.time() - t0:.1f} s")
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
