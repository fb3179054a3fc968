"""Standin fidelity: each example material on a shader ball, full asset against its ``material`` standin.

For every material of ``examples/materials/*.usda``: a shader-ball scene
(:func:`usdsmits.demo_scene.shader_ball_stage`), ``usdsmits bake --prim /ShaderBall/Ball --products
material`` at ``--bake-res`` (default 256 texels per UDIM tile; the ball's st wraps twice, so two
tiles), then the full scene and the standin scene (the scene with the ball swapped for the standin
layer's root, variant ``standin``: see ``examples/hero/side_by_side.py``) path-traced by
``usdsmits.trace`` from three viewpoints at a background distance (the ball about 50 px across a
``--res`` (default 144) pixel image; front, left and back-top), ``--spp`` (default 32) samples per
pixel, the same seed for both.  Figure: the relative RMSE (RMSE over the pixels whose center ray
hits the ball, all channels, divided by the mean of the full render there) of the *displayed*
pixels (the filmic tone curve and sRGB of :func:`usdsmits.preview.tonemap`, as the pictures show
them); ``linear_rmse`` is the same on the linear radiance, which the key light's highlight and its
Monte Carlo noise dominate.  ``noise`` is the figure between two full renders with different seeds
(independent noise; the same-seed comparison shares part of it).

Prints one JSON line per figure and writes ``docs/standin-fidelity.md`` (table, summary: median and
worst, the bar of 5 %) and ``docs/images/standin/<material>.png`` (full | standin | 4 x |difference|
per viewpoint, the ball cropped).  Run: ``python bench/standin_fidelity.py [--res 144] [--spp 32]
[--bake-res 256] [--threads 2] [--only NAME]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "examples", "hero"))

from side_by_side import asset_mask, relative_rmse, render_beauty, standin_scene  # noqa: E402

BAR = 0.05
PRIM = "/ShaderBall/Ball"
#: Viewpoints: (name, azimuth degrees from +Z toward +X, elevation degrees).
VIEWS = (("front", 0.0, 12.0), ("left", -70.0, 20.0), ("back-top", 150.0, 40.0))
DISTANCE = 14.0       # scene units (the ball has radius 1): ~49 px across 144 px at 50 mm


def view_cameras(center):
    cams = {}
    for k, (name, az, el) in enumerate(VIEWS):
        a, e = np.radians(az), np.radians(el)
        eye = center + DISTANCE * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
        cams[f"/Views/View{k}"] = (eye, center)
    return cams


def materials(only=None):
    from pxr import Usd

    from usdsmits.usd.material import read_material, smits_materials

    folder = os.path.join(REPO, "examples", "materials")
    out = []
    for f in sorted(os.listdir(folder)):
        if not f.endswith(".usda"):
            continue
        stem = f[:-5]
        if only and stem not in only:
            continue
        stage = Usd.Stage.Open(os.path.join(folder, f))
        for k, prim in enumerate(smits_materials(stage)):
            out.append((stem if k == 0 else f"{stem}_{k + 1}", read_material(prim)))
    return out


def _crop(img, mask, pad=4):
    rows, cols = np.nonzero(mask)
    r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, img.shape[0])
    c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, img.shape[1])
    return r0, r1, c0, c1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=144)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--bake-res", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated material file stems")
    ap.add_argument("--docs", default=os.path.join(REPO, "docs"))
    ap.add_argument("--keep", help="work folder to keep (default: a temporary one)")
    args = ap.parse_args(argv)

    import usdsmits  # noqa: F401
    from usdsmits.bake.job import BakeSettings, bake
    from usdsmits.demo_scene import BALL_CENTER, shader_ball_stage
    from usdsmits.preview import contact_sheet, tonemap, write_images

    t_all = time.time()
    work = args.keep or tempfile.mkdtemp(prefix="usdsmits_fidelity_")
    os.makedirs(work, exist_ok=True)
    imgdir = os.path.join(args.docs, "images", "standin")
    os.makedirs(imgdir, exist_ok=True)
    cams = view_cameras(BALL_CENTER)
    rows, pictures = [], []
    try:
        for name, graph in materials({s for s in args.only.split(",") if s}):
            folder = os.path.join(work, name)
            os.makedirs(folder, exist_ok=True)
            scene = shader_ball_stage(os.path.join(folder, "scene.usda"), graph)
            t0 = time.perf_counter()
            rep = bake(scene, os.path.join(folder, "standin"), prim=PRIM,
                       settings=BakeSettings(resolution=args.bake_res, products=("material",)),
                       threads=args.threads, force=True, progress=False)
            t_bake = time.perf_counter() - t0
            full_scene = standin_scene(scene, None, os.path.join(folder, "full_views.usda"), variant=None,
                                       cameras=cams)
            stand_scene = standin_scene(scene, rep.output, os.path.join(folder, "standin_views.usda"), prim=PRIM,
                                        cameras=cams)
            panels = []
            for k, (view, _az, _el) in enumerate(VIEWS):
                cam = f"/Views/View{k}"
                full, t_full = render_beauty(full_scene, cam, args.res, args.res, args.spp, threads=args.threads)
                stand, t_stand = render_beauty(stand_scene, cam, args.res, args.res, args.spp,
                                               threads=args.threads)
                mask = asset_mask(full_scene, cam, PRIM, args.res, args.res)
                err = relative_rmse(tonemap(full), tonemap(stand), mask)
                err_lin = relative_rmse(full, stand, mask)
                noise = noise_lin = None
                if k == 0:      # the Monte Carlo floor, once per material
                    again, _ = render_beauty(full_scene, cam, args.res, args.res, args.spp, seed=1,
                                             threads=args.threads)
                    noise = relative_rmse(tonemap(full), tonemap(again), mask)
                    noise_lin = relative_rmse(full, again, mask)
                row = dict(material=name, view=view, relative_rmse=round(err, 4), linear_rmse=round(err_lin, 4),
                           noise=None if noise is None else round(noise, 4),
                           noise_linear=None if noise_lin is None else round(noise_lin, 4), ball_pixels=int(mask.sum()),
                           ball_width_px=int(np.ptp(np.nonzero(mask)[1]) + 1), res=args.res, spp=args.spp,
                           bake_res=args.bake_res, bake_texels=rep.texels, bake_s=round(t_bake, 2),
                           render_s=round(t_full + t_stand, 2))
                print(json.dumps(row), flush=True)
                rows.append(row)
                r0, r1, c0, c1 = _crop(full, mask)
                panels += [full[r0:r1, c0:c1], stand[r0:r1, c0:c1], 4.0 * np.abs(full - stand)[r0:r1, c0:c1]]
            h = max(p.shape[0] for p in panels)
            w = max(p.shape[1] for p in panels)
            padded = []
            for p in panels:
                q = np.full((h, w, 3), 0.02)
                q[:p.shape[0], :p.shape[1]] = p
                padded.append(q)
            sheet, _spots = contact_sheet(padded, columns=9, gap=4)
            sheet = sheet[:-20]       # no label strip
            png = os.path.join(imgdir, f"{name}.png")
            write_images(sheet, png)
            pictures.append((name, os.path.relpath(png, args.docs)))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    errs = np.array([r["relative_rmse"] for r in rows])
    noises = [r["noise"] for r in rows if r["noise"] is not None]
    summary = dict(figure="summary", median=round(float(np.median(errs)), 4), worst=round(float(errs.max()), 4),
                   worst_at=f"{rows[int(errs.argmax())]['material']} / {rows[int(errs.argmax())]['view']}",
                   bar=BAR, met=bool(np.median(errs) <= BAR), within_bar=int(np.sum(errs <= BAR)), figures=len(rows),
                   linear_median=round(float(np.median([r["linear_rmse"] for r in rows])), 4),
                   noise_median=round(float(np.median(noises)), 4), seconds=round(time.time() - t_all, 1))
    print(json.dumps(summary), flush=True)
    write_doc(args, rows, pictures, summary)
    return 0


def write_doc(args, rows, pictures, s):
    lines = [
        "# Standin fidelity",
        "",
        "`bench/standin_fidelity.py` (regenerates this page): every material of `examples/materials/` on the",
        "shader ball of `usdsmits/demo_scene.py` (sky dome, 8° key light, floor, pedestal), baked with",
        f"`usdsmits bake --prim {PRIM} --products material --resolution {args.bake_res}` (two UDIM tiles: the",
        "ball's st wraps twice), then the full scene and the standin scene (the ball swapped for the standin",
        "layer's root with `standin = \"standin\"`, the baked single-layer Smits network) path-traced by",
        f"`usdsmits.trace` at {args.res}×{args.res} pixels, {args.spp} samples per pixel, 4 path segments, the",
        "same seed, from three viewpoints at a background distance (the ball about 50 pixels across).",
        "",
        "**Relative RMSE** = RMSE over the pixels whose center ray hits the ball (all channels) divided by the",
        "mean of the full render there, on the displayed values (the filmic tone curve and sRGB of",
        "`usdsmits.preview.tonemap`, as in the pictures). **Linear** = the same on linear radiance: the 8° key",
        "light's reflection is hundreds of times the mean and its Monte Carlo noise dominates that figure.",
        "**Noise** = the figure between two full renders with different seeds (once per material, front view):",
        "independent Monte Carlo noise, an upper estimate of the noise inside each figure (the full and standin",
        "renders share their seed, hence part of their noise).",
        "",
        f"**Summary: median {s['median']:.1%}, worst {s['worst']:.1%} ({s['worst_at']}); "
        f"{s['within_bar']} of {s['figures']} figures within the {s['bar']:.0%} bar for `material`"
        f" (median {'meets' if s['met'] else 'misses'} it); noise floor median {s['noise_median']:.1%}.**",
        "",
        "| material | viewpoint | relative RMSE | noise | linear | linear noise | ball pixels |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        noise = "" if r["noise"] is None else f"{r['noise']:.1%}"
        noise_lin = "" if r["noise_linear"] is None else f"{r['noise_linear']:.0%}"
        lines.append(f"| {r['material']} | {r['view']} | {r['relative_rmse']:.1%} | {noise} | {r['linear_rmse']:.0%} | "
                     f"{noise_lin} | {r['ball_pixels']} |")
    lines += ["", "Pictures (per viewpoint: full | standin | 4 × |difference|; front, left, back-top; tone-mapped, "
              "cropped to the ball):", ""]
    for name, rel in pictures:
        lines += [f"**{name}**", "", f"![{name}]({rel})", ""]
    lines += [f"Run time: {s['seconds']:.0f} s on {os.cpu_count()} cores (`--threads {args.threads}`).", ""]
    path = os.path.join(args.docs, "standin-fidelity.md")
    with open(path + ".tmp", "w") as fh:
        fh.write("\n".join(lines))
    os.replace(path + ".tmp", path)


if __name__ == "__main__":
    sys.exit(main())
