"""Render an asset and its baked standin with ``usdsmits.trace`` and put them side by side.

``python examples/hero/side_by_side.py SCENE STANDIN_DIR -o OUT.png [--prim /ShaderBall/Ball]
[--camera /ShaderBall/Camera] [--res 192] [--spp 24] [--summary OUT.json] [--step NAME=REPORT.json ...]``

* ``SCENE``: the full asset's scene (a shader-ball scene of :mod:`usdsmits.demo_scene`: lights, floor,
  camera); ``STANDIN_DIR``: the ``-o`` folder of ``usdsmits bake SCENE --prim PRIM``, holding
  ``<name>_standin.usda``.
* The *full* picture renders ``SCENE`` as it is.  The *standin* picture renders a small wrapper layer
  (written beside the standin, ``<name>_standin_scene.usda``) that sublayers ``SCENE``, deactivates
  ``PRIM`` and references the standin layer's root (variant ``standin = "standin"``) as its sibling
  ``<PRIM>Standin``: same lights, floor and camera, the baked single-layer Smits network in place of
  the layered material (the tracer reads the ``outputs:smits:surface`` context).
* ``OUT.png``: full | standin | 4 x |full - standin| (tone-mapped, labelled when OpenImageIO has a
  font); ``OUT.exr`` beside it holds the linear pixels.
* ``--summary``: a JSON file with what was done (the renders: seconds, relative RMSE over the pixels
  the asset covers, of the tone-mapped values as ``docs/standin-fidelity.md`` measures, and linear) plus, for every ``--step NAME=FILE`` (e.g. the JSON reports of ``usdsmits demo``,
  ``usdsmits bake --json`` and ``usdsmits convert --report``), the file and the seconds it records.

The helpers (:func:`standin_scene`, :func:`add_cameras`, :func:`asset_mask`, :func:`relative_rmse`)
are shared with ``bench/standin_fidelity.py``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

__all__ = ["standin_scene", "add_cameras", "asset_mask", "relative_rmse", "render_beauty", "main"]


def standin_scene(scene, standin, out_path, prim="/ShaderBall/Ball", variant="standin", cameras=None):
    """Write ``out_path``: ``scene`` sublayered, ``prim`` deactivated, the standin layer's root prim
    referenced at ``<prim>Standin`` with ``standin = variant``; ``cameras`` as for :func:`add_cameras`.
    ``variant=None`` writes the full scene with the cameras only (nothing deactivated)."""
    from pxr import Sdf, Usd, UsdGeom

    src = Usd.Stage.Open(scene)
    folder = os.path.dirname(os.path.abspath(out_path))
    layer = Sdf.Layer.CreateNew(out_path) if not os.path.exists(out_path) else Sdf.Layer.FindOrOpen(out_path)
    layer.Clear()
    layer.subLayerPaths.append(os.path.relpath(os.path.abspath(scene), folder).replace(os.sep, "/"))
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(src))
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.GetStageMetersPerUnit(src))
    if src.GetDefaultPrim():
        stage.SetDefaultPrim(stage.GetPrimAtPath(src.GetDefaultPrim().GetPath()))
    if variant is not None:
        stage.OverridePrim(prim).SetActive(False)
        holder = stage.DefinePrim(prim + "Standin")
        holder.GetReferences().AddReference(os.path.relpath(os.path.abspath(standin), folder).replace(os.sep, "/"))
        holder.GetVariantSets().GetVariantSet("standin").SetVariantSelection(variant)
    if cameras:
        add_cameras(stage, cameras)
    layer.Save()
    return out_path


def add_cameras(stage, cameras):
    """``cameras``: {prim path: (eye, target)} — 50 mm cameras (aperture 20.955 mm) looking at target."""
    from pxr import Gf, UsdGeom

    from usdsmits.demo_scene import _look_at

    for path, (eye, target) in cameras.items():
        cam = UsdGeom.Camera.Define(stage, path)
        cam.CreateFocalLengthAttr(50.0)
        cam.CreateHorizontalApertureAttr(20.955)
        cam.CreateVerticalApertureAttr(20.955)
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 10000.0))
        cam.AddTransformOp().Set(_look_at(eye, target))


def asset_mask(scene_path, camera, prim, width, height):
    """(height, width) bool: pixels whose center ray first hits a mesh at or under ``prim``."""
    from usdsmits.trace.bvh import Bvh
    from usdsmits.trace.camera import find_camera
    from usdsmits.trace.scene import load_usd_scene

    scene = load_usd_scene(scene_path)
    cam = find_camera(scene, camera, scene_path)
    bvh = Bvh(scene)
    y, x = np.mgrid[0:height, 0:width]
    o, d = cam.rays(x.ravel() + 0.5, y.ravel() + 0.5, width, height)
    tri, _t, _u, _v = bvh.intersect(o, d)
    ids = {i for i, m in enumerate(scene.meshes) if m.path == prim or m.path.startswith(prim.rstrip("/") + "/")}
    hit = np.zeros(len(tri), bool)
    ok = tri >= 0
    hit[ok] = np.isin(scene.mesh[tri[ok]], list(ids))
    return hit.reshape(height, width)


def relative_rmse(full, standin, mask):
    """RMSE over the masked pixels (all channels) divided by the mean of ``full`` there."""
    a, b = full[mask], standin[mask]
    return float(np.sqrt(np.mean((a - b) ** 2)) / max(float(np.mean(a)), 1e-12))


def render_beauty(path, camera, width, height, spp, seed=0, threads=None, max_depth=4):
    """(linear beauty (H, W, 3) float64, seconds) of ``path`` through ``camera``."""
    import warnings

    from usdsmits.trace.integrator import RenderSettings, render

    settings = RenderSettings(width=width, height=height, spp=spp, max_depth=max_depth, seed=seed,
                              threads=threads or os.cpu_count() or 1)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = render(path, camera=camera, settings=settings)
    return res.aovs["beauty"].astype(np.float64), time.perf_counter() - t0


def _standin_layer(standin_dir):
    found = sorted(glob.glob(os.path.join(standin_dir, "*_standin.usda")))
    if not found:
        raise SystemExit(f"side_by_side: {standin_dir}: no *_standin.usda (run usdsmits bake first)")
    return found[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("standin_dir")
    ap.add_argument("-o", "--output", required=True, help="side-by-side PNG (an EXR is written beside it)")
    ap.add_argument("--prim", default="/ShaderBall/Ball")
    ap.add_argument("--camera", default="/ShaderBall/Camera")
    ap.add_argument("--res", type=int, default=192)
    ap.add_argument("--spp", type=int, default=24)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--summary", help="write a JSON summary of the demo here")
    ap.add_argument("--step", action="append", default=[], metavar="NAME=REPORT.json",
                    help="a step of the demo and its JSON report (repeatable), listed in the summary")
    ap.add_argument("--copy-to", help="also copy the PNG here (e.g. docs/images/standin_side_by_side.png)")
    args = ap.parse_args(argv)

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    import usdsmits  # noqa: F401
    from usdsmits.preview import contact_sheet, write_images

    t0 = time.time()
    standin = _standin_layer(args.standin_dir)
    wrapper = standin_scene(args.scene, standin, standin[:-len(".usda")] + "_scene.usda", prim=args.prim)
    full, t_full = render_beauty(args.scene, args.camera, args.res, args.res, args.spp, threads=args.threads)
    print(f"rendered full asset ({t_full:.1f} s)", file=sys.stderr)
    stand, t_stand = render_beauty(wrapper, args.camera, args.res, args.res, args.spp, threads=args.threads)
    print(f"rendered standin ({t_stand:.1f} s)", file=sys.stderr)
    mask = asset_mask(args.scene, args.camera, args.prim, args.res, args.res)
    from usdsmits.preview import tonemap
    rmse = relative_rmse(tonemap(full), tonemap(stand), mask)      # displayed values, as the fidelity page
    rmse_linear = relative_rmse(full, stand, mask)
    diff = 4.0 * np.abs(full - stand)
    labels = ["full (layered)", "standin (baked)", "4 x |difference|"]
    sheet, spots = contact_sheet([full, stand, diff], columns=3)
    png = os.path.abspath(args.output)
    os.makedirs(os.path.dirname(png), exist_ok=True)
    exr = png[:-4] + ".exr" if png.endswith(".png") else png + ".exr"
    try:
        write_images(sheet, png, exr, labels=labels, label_spots=spots)
    except RuntimeError:
        write_images(sheet, png, exr)
    if args.copy_to:
        import shutil
        os.makedirs(os.path.dirname(os.path.abspath(args.copy_to)), exist_ok=True)
        shutil.copyfile(png, args.copy_to)
    print(f"wrote {png} (relative RMSE over the asset's pixels: {rmse:.2%} displayed, {rmse_linear:.2%} linear)")
    if args.summary:
        steps = []
        for item in args.step:
            name, _, path = item.partition("=")
            entry = {"step": name, "report": path}
            try:
                with open(path) as fh:
                    data = json.load(fh)
                entry["seconds"] = data.get("seconds")
                for key in ("status", "output", "texels", "png", "materials"):
                    if key in data and not isinstance(data[key], (dict,)):
                        entry[key] = data[key] if key != "materials" or isinstance(data[key][0], str) \
                            else len(data[key])
                if "textures" in data:
                    entry["textures"] = len(data["textures"])
            except (OSError, ValueError, IndexError, TypeError) as exc:
                entry["error"] = str(exc)
            steps.append(entry)
        steps.append({"step": "side_by_side", "scene": os.path.abspath(args.scene), "standin": standin,
                      "standin_scene": wrapper, "png": png, "exr": exr, "copied_to": args.copy_to,
                      "resolution": args.res, "spp": args.spp, "camera": args.camera,
                      "full_render_s": round(t_full, 2), "standin_render_s": round(t_stand, 2),
                      "asset_pixels": int(mask.sum()), "relative_rmse": round(rmse, 4),
                      "relative_rmse_linear": round(rmse_linear, 4),
                      "seconds": round(time.time() - t0, 2)})
        total = sum(float(s.get("seconds") or 0.0) for s in steps)
        summary = {"demo": "make demo", "steps": steps, "seconds_total_of_steps": round(total, 2),
                   "cpus": os.cpu_count()}
        tmp = args.summary + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(summary, fh, indent=2)
        os.replace(tmp, args.summary)
        print(f"wrote {args.summary}")
    return 0


def _cli():
    from usdsmits.errors import SmitsError

    try:
        return main()
    except SmitsError as exc:
        print(f"side_by_side: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_cli())
