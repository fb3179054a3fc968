"""Conversion fidelity: fitted vs value-copy conversions, and round trips (converters/fit.py).

Usage: ``PYTHONPATH=. python bench/conversion_fidelity.py [--random 200] [--seed 7] [--no-write]``

Prints one JSON line per material and direction, and writes ``docs/conversion-fidelity.md``.
Materials: the constant examples of ``examples/materials`` (textured ones at 3 fixed texture
coordinates) and ``--random`` seeded random Smits materials (see :func:`random_material`).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from converters import fit as F  # noqa: E402
from converters.openpbr import OpenPBRParams  # noqa: E402
from converters.preview_surface import PreviewSurfaceParams  # noqa: E402
from usdsmits import Layer, SmitsParams, Stack  # noqa: E402

METRICS = ("albedo_rmse", "bsdf_rel_l1", "sphere_rmse")


def random_material(rng):
    """One seeded random Smits material (a Stack of 1 or 2 layers)."""
    metal = rng.random()
    m = 0.0 if metal < 0.45 else (1.0 if metal < 0.8 else float(rng.random()))
    kw = dict(color=rng.uniform(0.02, 0.95, 3), roughness=float(rng.random()), metallic=m)
    if rng.random() < 0.3:
        kw.update(specular_scale=float(rng.uniform(0.5, 1.5)), fresnel_normal_scale=float(rng.uniform(0.5, 2.0)),
                  specular_size=float(rng.uniform(0.7, 1.5)))
    if rng.random() < 0.15:
        kw["anisotropy"] = float(rng.uniform(-0.8, 0.8))
    if rng.random() < 0.1:
        kw.update(transmission=float(rng.uniform(0.0, 0.6)), thin=bool(rng.random() < 0.5))
    layers = [Layer(SmitsParams(**kw))]
    if rng.random() < 0.15:
        layers.append(Layer(SmitsParams(color=(1, 1, 1), roughness=float(rng.uniform(0, 0.2)), transmission=1.0),
                            presence=float(rng.uniform(0.5, 1.0)), mode="coat"))
    return Stack(layers)


def example_materials():
    from pxr import Usd

    from usdsmits.patterns import ShadingPoints
    from usdsmits.usd.material import read_material, smits_materials

    out = []
    for path in sorted(glob.glob(os.path.join(ROOT, "examples", "materials", "*.usda"))):
        stage = Usd.Stage.Open(path)
        for prim in smits_materials(stage):
            graph = read_material(prim)
            name = os.path.basename(path)[:-5]
            if graph.is_constant():
                out.append((name, graph.to_stack()))
                continue
            st = np.array([[0.23, 0.31], [0.52, 0.77], [0.81, 0.12]])
            full = graph.evaluate(ShadingPoints(st=st))
            for i in range(st.shape[0]):
                layers = []
                for k, l in enumerate(full.layers):
                    p = l.params.broadcast(st.shape[0])
                    pr = SmitsParams(**{kk: (v[i] if kk != "thin" else bool(v[i])) for kk, v in p.items()})
                    layers.append(Layer(pr, presence=float(np.broadcast_to(l.presence, (st.shape[0],))[i]) if k else 1.0,
                                        mode=l.mode))
                out.append((f"{name}@{i}", Stack(layers)))
    return out


def preview_suite():
    P = PreviewSurfaceParams
    return [
        ("red_plastic_0.3", P(diffuse_color=(0.6, 0.08, 0.05), roughness=0.3)),
        ("red_plastic_0.6", P(diffuse_color=(0.6, 0.08, 0.05), roughness=0.6)),
        ("white_matte", P(diffuse_color=(0.8, 0.8, 0.8), roughness=0.9)),
        ("gold", P(diffuse_color=(1.0, 0.77, 0.33), metallic=1.0, roughness=0.3)),
        ("aluminium_rough", P(diffuse_color=(0.91, 0.92, 0.92), metallic=1.0, roughness=0.7)),
        ("car_paint", P(diffuse_color=(0.05, 0.1, 0.4), roughness=0.5, clearcoat=1.0, clearcoat_roughness=0.05)),
        ("spec_workflow", P(diffuse_color=(0.2, 0.5, 0.2), use_specular_workflow=1, specular_color=(0.06, 0.06, 0.06),
                            roughness=0.4)),
        ("glossy_black", P(diffuse_color=(0.02, 0.02, 0.02), roughness=0.15)),
    ]


def openpbr_suite():
    O = OpenPBRParams
    return [
        ("plastic", O(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3)),
        ("matte", O(base_color=(0.8, 0.8, 0.8), specular_roughness=0.8)),
        ("gold", O(base_color=(1.0, 0.77, 0.33), base_metalness=1.0, specular_roughness=0.3)),
        ("steel_rough", O(base_color=(0.6, 0.6, 0.62), base_metalness=1.0, specular_roughness=0.6)),
        ("car_paint", O(base_color=(0.05, 0.1, 0.4), specular_roughness=0.45, coat_weight=1.0, coat_roughness=0.05,
                        coat_darkening=0.0)),
        ("glossy", O(base_color=(0.2, 0.4, 0.2), specular_roughness=0.15)),
    ]


def standard_surface_suite():
    from converters.standard_surface import StandardSurfaceParams as S

    return [
        ("gold", S(base_color=(1.0, 0.77, 0.33), metalness=1.0, specular_roughness=0.3)),
        ("steel_rough", S(base_color=(0.6, 0.6, 0.62), metalness=1.0, specular_roughness=0.6)),
        ("copper_polished", S(base_color=(0.95, 0.64, 0.54), metalness=1.0, specular_roughness=0.1)),
        ("red_plastic", S(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3)),
        ("white_plastic_rough", S(base_color=(0.8, 0.8, 0.8), specular_roughness=0.7)),
        ("glossy_black", S(base_color=(0.02, 0.02, 0.02), specular_roughness=0.1)),
        ("car_paint", S(base_color=(0.05, 0.1, 0.4), specular_roughness=0.45, coat=1.0, coat_roughness=0.05)),
        ("coated_metal", S(base_color=(0.9, 0.6, 0.5), metalness=1.0, specular_roughness=0.4, coat=1.0,
                           coat_roughness=0.02)),
        ("glass", S(base_color=(1.0, 1.0, 1.0), specular_roughness=0.02, transmission=1.0)),
    ]


SWEEP = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def roughness_sweep():
    """Round trips over roughness (batch figures): UsdPreviewSurface (textbook and Storm) and OpenPBR,
    a green dielectric and a copper-colored metal."""
    r = np.asarray(SWEEP)
    n = len(r)
    out = []
    cases = [("preview textbook", "dielectric", PreviewSurfaceParams(diffuse_color=(0.3, 0.5, 0.3), roughness=r), False),
             ("preview textbook", "metal", PreviewSurfaceParams(diffuse_color=(0.91, 0.6, 0.4), metallic=np.ones(n),
                                                                roughness=r), False),
             ("preview Storm", "dielectric", PreviewSurfaceParams(diffuse_color=(0.3, 0.5, 0.3), roughness=r), True),
             ("preview Storm", "metal", PreviewSurfaceParams(diffuse_color=(0.91, 0.6, 0.4), metallic=np.ones(n),
                                                             roughness=r), True),
             ("openpbr", "dielectric", OpenPBRParams(base_color=(0.3, 0.5, 0.3), specular_roughness=r), None),
             ("openpbr", "metal", OpenPBRParams(base_color=(0.91, 0.6, 0.4), base_metalness=np.ones(n),
                                                specular_roughness=r), None)]
    for target, kind, p, exact in cases:
        if exact is None:
            back = F.smits_to_openpbr(F.openpbr_to_smits(p)[0])[0]
            e = F.conversion_errors_batch(p, back)
            g = np.broadcast_to(back.specular_roughness, (n,))
        else:
            back = F.smits_to_preview(F.preview_to_smits(p, exact=exact)[0], exact=exact)[0]
            e = F.conversion_errors_batch(p, back, exact=exact)
            g = np.broadcast_to(back.roughness, (n,))
        out.append(dict(direction=f"{target} round trip", kind=kind, roughness=list(SWEEP),
                        sphere_rmse=[float(x) for x in e["sphere_rmse"]], roughness_back=[float(x) for x in g]))
    return out


def _summ(vals):
    v = np.asarray(vals, dtype=np.float64)
    return dict(median=float(np.median(v)), worst=float(np.max(v)), mean=float(np.mean(v)))


def run(n_random=200, seed=7, write=True, render=True):
    rng = np.random.default_rng(seed)
    mats = [("ex:" + n, s) for n, s in example_materials()]
    mats += [(f"rand{i:03d}", random_material(rng)) for i in range(n_random)]
    t0 = time.time()
    directions = {
        "preview": (lambda s: F.smits_to_preview(s)[0], F.copy_to_preview, True),
        "openpbr": (lambda s: F.smits_to_openpbr(s)[0], F.copy_to_openpbr, True),
        "standard_surface": (lambda s: F.smits_to_standard_surface(s)[0], F.copy_to_standard_surface, True),
    }
    rows = []
    def errs(s, t, render=True, exact=True):
        return {k: float(v[0]) for k, v in F.conversion_errors_batch(s, t, exact=exact, render=render).items()}

    for name, stack in mats:
        # every Smits → target figure is the batch one (conversion_errors_batch; its agreement with
        # the accurate conversion_errors is tested); the round trips below use the accurate
        # figures
        for dname, (fitf, copyf, _) in directions.items():
            fitted = fitf(stack)
            copied = copyf(stack)
            ef = errs(stack, fitted, render=render)
            ec = errs(stack, copied, render=render)
            row = dict(material=name, direction=f"smits->{dname}", fitted=ef, copy=ec,
                       dropped=_dropped(stack, dname))
            row["figures"] = "batch"
            if dname == "preview":
                row["fitted_vs_textbook"] = errs(stack, fitted, render=render, exact=False)
            rows.append(row)
            print(json.dumps(row))
    single = []
    for name, stack in mats:
        # the standins' one-layer Smits network: fitted in the Smits lobe space, and (for comparison)
        # made from the OpenPBR fit as before
        direct, _ = F.smits_to_single_layer(stack)
        detour, _ = F.openpbr_to_smits(F.smits_to_openpbr(stack)[0])
        row = dict(material=name, direction="smits->smits (one layer)", direct=errs(stack, direct, render=render),
                   via_openpbr=errs(stack, detour, render=render))
        single.append(row)
        print(json.dumps(row))
    rt = []
    for name, p in preview_suite():
        s, _ = F.preview_to_smits(p)
        back, _ = F.smits_to_preview(s)
        e = F.conversion_errors(p, back, render=True)
        e_smits = F.conversion_errors(p, s, render=True)
        row = dict(material=name, direction="preview->smits->preview", roundtrip=e, one_way=e_smits)
        rt.append(row)
        print(json.dumps(row))
    for name, p in openpbr_suite():
        s, _ = F.openpbr_to_smits(p)
        back, _ = F.smits_to_openpbr(s)
        e = F.conversion_errors(p, back, render=True)
        e_smits = F.conversion_errors(p, s, render=True)
        row = dict(material=name, direction="openpbr->smits->openpbr", roundtrip=e, one_way=e_smits)
        rt.append(row)
        print(json.dumps(row))
    sweep = roughness_sweep()
    for row in sweep:
        print(json.dumps(row))
    mx = []
    from converters.mtlx_translate import materialx_translate_standard_surface_to_preview as mx_translate

    for name, ss in standard_surface_suite():
        ours, _, route = F.mx_to_preview(ss)
        theirs = mx_translate(ss)
        bv = F.BatchValues(ss)  # the source evaluated once for both targets
        row = dict(material=name, direction="standard_surface->preview", route=str(route[0]),
                   usdsmits={k: float(v[0]) for k, v in F.conversion_errors_batch(bv, ours, render=render).items()},
                   materialx={k: float(v[0]) for k, v in F.conversion_errors_batch(bv, theirs, render=render).items()})
        mx.append(row)
        print(json.dumps(row))
    elapsed = time.time() - t0
    summary = summarize(rows, rt)
    print(json.dumps(dict(summary=summary, seconds=elapsed)))
    if write:
        write_doc(summary, rows, rt, n_random, seed, elapsed, mx, sweep, single)
    return summary, rows, rt


_DROP_CACHE = {}


def _dropped(stack, dname):
    fn = {"preview": F.smits_to_preview, "openpbr": F.smits_to_openpbr,
          "standard_surface": F.smits_to_standard_surface}[dname]
    return fn(stack)[1]


def summarize(rows, rt):
    out = {}
    for d in sorted({r["direction"] for r in rows}):
        sub = [r for r in rows if r["direction"] == d]
        s = {}
        for m in METRICS:
            fv = [r["fitted"][m] for r in sub]
            cv = [r["copy"][m] for r in sub]
            ratio = [f / max(c, 1e-12) for f, c in zip(fv, cv)]
            s[m] = dict(fitted=_summ(fv), copy=_summ(cv), ratio=_summ(ratio),
                        mean_ratio=float(np.mean(fv) / max(np.mean(cv), 1e-12)))
        out[d] = s
    for d in sorted({r["direction"] for r in rt}):
        sub = [r for r in rt if r["direction"] == d]
        out[d] = {m: _summ([r["roundtrip"][m] for r in sub]) for m in METRICS}
    return out


def write_doc(summary, rows, rt, n_random, seed, elapsed, mx=(), sweep=(), single=()):
    L = ["# Conversion fidelity", "",
         "Generated by `bench/conversion_fidelity.py` (fits: `converters/fit.py`, tables: "
         "`converters/tables/fits.npz`, builder `converters/precompute_fits.py`).", "",
         f"Materials: the examples of `examples/materials` (textured ones at 3 texture coordinates) and "
         f"{n_random} random Smits materials (seed {seed}). Run time {elapsed:.0f} s.", "",
         "Error figures (single shading points, normal +z): **albedo RMSE** of the directional albedo over 8 "
         "Gauss–Legendre view cosines × RGB; **BSDF rel. L1** ∫∫|f_t − f_s| dωi dμo / ∫∫ f_s of the cosine-"
         "weighted BSDFs on a half-vector grid that resolves mirror lobes; **sphere RMSE**: RMSE of a lit-sphere "
         "render (64×64 in the accurate figures, 24×24 in the batch ones) — orthographic (sky gradient + soft key light, fixed quadrature around the mirror "
         "direction), relative to the source render's mean. UsdPreviewSurface is evaluated as Storm's shader "
         "(exact) unless noted.", "",
         "## Smits → target: fitted vs value copy", "",
         "| direction | metric | fitted median | copy median | ratio median | ratio worst | mean-error ratio |",
         "|---|---|---|---|---|---|---|"]
    for d, s in summary.items():
        if "->smits->" in d:
            continue
        for m in METRICS:
            x = s[m]
            L.append(f"| {d} | {m} | {x['fitted']['median']:.4f} | {x['copy']['median']:.4f} | "
                     f"{x['ratio']['median']:.3f} | {x['ratio']['worst']:.3f} | {x['mean_ratio']:.3f} |")
    L += ["", "Acceptance (issue): fitted error ≤ ½ × copy error for Smits → UsdPreviewSurface and → OpenPBR; "
          "the ratio columns are fitted / copy per material (median, worst) and of the mean errors.", "",
          ]
    if single:
        L += ["## Smits → one-layer Smits (the standin network)", "",
              "`fit.smits_to_single_layer` (fitted in the Smits lobe space; what `usdsmits bake` writes) against "
              "the one-layer network made from the OpenPBR fit (`openpbr_to_smits(smits_to_openpbr(·))`), same "
              "materials, batch figures:", "",
              "| route | metric | median | worst | mean |", "|---|---|---|---|---|"]
        for key, label in (("direct", "smits_to_single_layer"), ("via_openpbr", "via OpenPBR")):
            for m in METRICS:
                x = _summ([r[key][m] for r in single])
                L.append(f"| {label} | {m} | {x['median']:.4f} | {x['worst']:.4f} | {x['mean']:.4f} |")
        worse = sum(r["direct"]["bsdf_rel_l1"] > r["via_openpbr"]["bsdf_rel_l1"] * 1.05 + 1e-3 for r in single)
        L += ["", f"The direct fit has the higher BSDF L1 (by more than 5%) on {worse} of {len(single)} materials.", ""]
    L += ["## Round trips", "", "| round trip | material | sphere RMSE | BSDF rel. L1 | albedo RMSE |", "|---|---|---|---|---|"]
    for r in rt:
        e = r["roundtrip"]
        L.append(f"| {r['direction']} | {r['material']} | {e['sphere_rmse']:.4f} | {e['bsdf_rel_l1']:.4f} | "
                 f"{e['albedo_rmse']:.4f} |")
    L += ["", "Acceptance (issue): round trips change the lit-sphere render by less than 2 % RMSE (relative to "
          "the render's mean)."]
    if sweep:
        L += ["", "### Roughness sweep", "",
              "Round trips target → Smits → target over roughness (batch figures, 24×24 sphere): a dielectric "
              "(color (0.3, 0.5, 0.3)) and a copper-colored metal ((0.91, 0.6, 0.4)). Each cell: sphere RMSE / "
              "roughness that comes back.", "",
              "| round trip | kind | " + " | ".join(f"{x:g}" for x in SWEEP) + " |",
              "|---|---|" + "---|" * len(SWEEP)]
        for r in sweep:
            L.append(f"| {r['direction']} | {r['kind']} | " + " | ".join(
                f"{e:.3f} / {g:.2f}" for e, g in zip(r["sphere_rmse"], r["roughness_back"])) + " |")
    L += ["", "## Examples", "",
          "| material | direction | fitted L1 | copy L1 | fitted sphere | copy sphere | dropped |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["material"].startswith("ex:"):
            L.append(f"| {r['material'][3:]} | {r['direction']} | {r['fitted']['bsdf_rel_l1']:.3f} | "
                     f"{r['copy']['bsdf_rel_l1']:.3f} | {r['fitted']['sphere_rmse']:.3f} | "
                     f"{r['copy']['sphere_rmse']:.3f} | {', '.join(r['dropped']) or '—'} |")
    prev = [r for r in rows if r["direction"] == "smits->preview"]
    if prev and "fitted_vs_textbook" in prev[0]:
        tb = np.median([r["fitted_vs_textbook"]["bsdf_rel_l1"] for r in prev])
        ex = np.median([r["fitted"]["bsdf_rel_l1"] for r in prev])
        L += ["", f"Fits to Storm's shader measured against the textbook UsdPreviewSurface: median BSDF rel. L1 "
              f"{tb:.4f} (against Storm itself: {ex:.4f})."]
    if mx:
        L += ["", "## Standard Surface → UsdPreviewSurface: usdsmits vs MaterialX's translation graph", "",
              "Ours: `fit.mx_to_preview` (Storm-exact): of the Smits route (`standard_surface_to_smits` then "
              "`smits_to_preview`) and the direct parameter mapping, the one with the lower BSDF L1 against the "
              "source (column *route*), refined by a coordinate search on diffuse scale and roughness against "
              "the source. MaterialX: "
              "`NG_standard_surface_to_UsdPreviewSurface` folded to values "
              "(`converters/mtlx_translate.py`). Both measured against the Standard Surface source "
              "(batch figures, UsdPreviewSurface as Storm's shader).", "",
              "| material | route | usdsmits BSDF L1 | MaterialX BSDF L1 | usdsmits sphere | MaterialX sphere | "
              "usdsmits albedo | MaterialX albedo |", "|---|---|---|---|---|---|---|---|"]
        for r in mx:
            a, b = r["usdsmits"], r["materialx"]
            L.append(f"| {r['material']} | {r.get('route', '')} | {a['bsdf_rel_l1']:.3f} | {b['bsdf_rel_l1']:.3f} | "
                     f"{a['sphere_rmse']:.3f} | {b['sphere_rmse']:.3f} | {a['albedo_rmse']:.4f} | {b['albedo_rmse']:.4f} |")
        wins = {m: sum(r["usdsmits"][m] < r["materialx"][m] for r in mx) for m in METRICS}
        all3 = sum(all(r["usdsmits"][m] < r["materialx"][m] for m in METRICS) for r in mx)
        L += ["", f"usdsmits has the lower BSDF L1 on {wins['bsdf_rel_l1']} of {len(mx)} materials (median "
              f"{np.median([r['usdsmits']['bsdf_rel_l1'] for r in mx]):.3f} vs "
              f"{np.median([r['materialx']['bsdf_rel_l1'] for r in mx]):.3f}), the lower sphere RMSE on "
              f"{wins['sphere_rmse']}, the lower albedo RMSE on {wins['albedo_rmse']}; lower on all three on "
              f"{all3} of {len(mx)}."]
    L += ["", "Figures: the Smits → target tables (examples and random materials) and the roughness sweep use "
          "`conversion_errors_batch` (coarser shared quadrature, see its docstring; agreement with the accurate "
          "figures is tested in tests/test_fit.py), and so does the MaterialX comparison; the round-trip "
          "table uses the accurate `conversion_errors`."]
    path = os.path.join(ROOT, "docs", "conversion-fidelity.md")
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--random", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--no-render", action="store_true")
    a = ap.parse_args(argv)
    run(a.random, a.seed, not a.no_write, not a.no_render)


if __name__ == "__main__":
    main()
