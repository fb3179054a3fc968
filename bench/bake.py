"""Standin bake speed: the ``material`` and ``lighting`` products, and MaterialX's TextureBaker.

Prints one JSON line per figure (``figure``, ``seconds`` (wall), ``cpu_s`` (process CPU of the
timed bake, all threads: the figure to compare on a shared, loaded machine), ``texels``,
``texels_per_s``, ``target_s``, ``met``, and what was baked):

* ``material``: :func:`usdsmits.bake.bake` of the five-layer textured example
  (``examples/materials/painted_metal.usda``: base metal, rust, dirt, oil and a decal with texture
  masks) at ``--resolution`` (default 2048²) on a UV sphere of about ``--triangles`` (default
  100k) triangles whose st covers tile 1001 once; target 10 s.
* ``lighting``: the same sphere standing on a floor under the shader-ball dome and key light
  (:func:`usdsmits.demo_scene.write_sky`), products ``material,lighting`` at
  ``--lighting-resolution`` (default 1024²) and ``--spp`` (default 64) samples per texel; target 60 s.
  The seconds are the whole bake (the material part included); with ``--split``,
  ``material_part_s`` is a ``material``-only bake of the same texels.
* ``peer``: MaterialX's ``baketextures`` (TextureBaker, GLSL) on the OpenPBR document that
  ``usdsmits convert --mtlx-dir`` writes for the same material, at the material resolution, under
  ``xvfb-run`` (it needs an OpenGL context); ``peer unavailable: <reason>`` when it cannot run.

Every timed bake runs with ``force=True`` after a small warm-up bake (numba compilation and module
imports are not counted).  Threads: ``--threads`` (default 2).

Run: ``python bench/bake.py [--resolution 2048] [--lighting-resolution 1024] [--spp 64]
[--triangles 100000] [--threads 2] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

EXAMPLE = os.path.join(REPO, "examples", "materials", "painted_metal.usda")
MATERIAL_TARGET_S = 10.0
LIGHTING_TARGET_S = 60.0


def sphere_mesh(triangles):
    """A UV sphere (radius 1) of about ``triangles`` triangles: points, normals, st (s and t in
    [0, 1], one chart over tile 1001), triangle indices (counter-clockwise from outside, fans at the
    poles, no degenerate triangle)."""
    # 2 * nu * (nv - 1) triangles with nu = 2 nv
    nv = max(4, int(round(math.sqrt(triangles / 4.0))))
    nu = 2 * nv
    th = np.linspace(0.0, np.pi, nv + 1)                 # from the north pole
    ph = np.linspace(0.0, 2.0 * np.pi, nu + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    pts = np.stack([np.sin(T) * np.sin(P), np.cos(T), np.sin(T) * np.cos(P)], -1).reshape(-1, 3)
    st = np.stack([P / (2 * np.pi), 1.0 - T / np.pi], -1).reshape(-1, 2)
    idx = np.arange((nv + 1) * (nu + 1)).reshape(nv + 1, nu + 1)
    tris = []
    for j in range(nv):
        a, b = idx[j, :-1], idx[j, 1:]
        c, d = idx[j + 1, :-1], idx[j + 1, 1:]
        if j > 0:
            tris.append(np.stack([a, c, b], 1))
        if j < nv - 1:
            tris.append(np.stack([b, c, d], 1))
    return pts, pts.copy(), st, np.concatenate(tris)


def write_scene(path, triangles, lit):
    """``/Root`` with ``/Root/Ball`` (the sphere, painted_metal), and when ``lit`` a floor, the
    shader-ball sky dome and key light."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

    from usdsmits.demo_scene import KEY_DIRECTION, _look_at, write_sky

    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 0.1)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    looks = stage.DefinePrim("/Root/Looks", "Scope")
    looks.GetReferences().AddReference(EXAMPLE, "/Root/Materials")
    mat = UsdShade.Material(stage.GetPrimAtPath("/Root/Looks/PaintedMetal"))

    def mesh(prim_path, p, n, s, t, material):
        m = UsdGeom.Mesh.Define(stage, prim_path)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(t), 3, np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(t.astype(np.int32).ravel()))
        m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n.astype(np.float32)))
        m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                             UsdGeom.Tokens.vertex).Set(Vt.Vec2fArray.FromNumpy(s.astype(np.float32)))
        if material is not None:
            UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(material)
        return m

    p, n, s, t = sphere_mesh(triangles)
    mesh("/Root/Ball", p + np.array([0.0, 1.0, 0.0]), n, s, t, mat)
    if lit:
        half = 20.0
        fp = np.array([[-half, 0, half], [half, 0, half], [half, 0, -half], [-half, 0, -half]])
        mesh("/Root/Floor", fp, np.tile([0.0, 1.0, 0.0], (4, 1)), np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float),
             np.array([[0, 1, 2], [0, 2, 3]]), None)
        write_sky(os.path.join(os.path.dirname(path), "sky.exr"))
        dome = UsdLux.DomeLight.Define(stage, "/Root/Sky")
        dome.CreateTextureFileAttr(Sdf.AssetPath("./sky.exr"))
        dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
        key = UsdLux.DistantLight.Define(stage, "/Root/Key")
        key.CreateAngleAttr(8.0)
        key.CreateIntensityAttr(3.0)
        key.CreateNormalizeAttr(True)
        key.CreateColorAttr(Gf.Vec3f(1.0, 0.95, 0.87))
        key.AddTransformOp().Set(_look_at(np.zeros(3), -KEY_DIRECTION / np.linalg.norm(KEY_DIRECTION)))
    stage.GetRootLayer().Save()
    return path


def timed_bake(scene, out, resolution, products, spp, threads):
    from usdsmits.bake.job import BakeSettings, bake

    settings = BakeSettings(resolution=resolution, products=tuple(products), spp=spp)
    t0, c0 = time.perf_counter(), time.process_time()
    rep = bake(scene, out, prim="/Root/Ball", settings=settings, threads=threads, force=True, progress=False)
    timed_bake.cpu_s = time.process_time() - c0
    return time.perf_counter() - t0, rep


def emit(record):
    print(json.dumps(record), flush=True)
    return record


def peer(work, resolution, timeout):
    """MaterialX TextureBaker on the converted OpenPBR document, or the reason it cannot run."""
    exe = shutil.which("baketextures") or os.path.join(os.path.dirname(sys.executable), "baketextures")
    xvfb = shutil.which("xvfb-run")
    base = dict(figure="peer", tool="MaterialX baketextures (TextureBaker, GLSL)", resolution=resolution)
    if not os.path.exists(exe):
        return dict(base, peer="peer unavailable: no baketextures executable (MaterialX Python package)")
    if not xvfb and not os.environ.get("DISPLAY"):
        return dict(base, peer="peer unavailable: no OpenGL context (no DISPLAY and no xvfb-run; "
                               "apt-get install xvfb libgl1-mesa-dri)")
    from usdsmits.cli.main import main as cli

    mdir = os.path.join(work, "mtlx")
    os.makedirs(mdir, exist_ok=True)
    rc = cli(["convert", EXAMPLE, "-o", os.path.join(work, "converted.usda"), "--to", "mtlx", "--mtlx-dir", mdir])
    docs = [f for f in os.listdir(mdir) if f.endswith(".mtlx")]
    if rc != 0 or not docs:
        return dict(base, peer=f"peer unavailable: usdsmits convert --mtlx-dir wrote no document (exit {rc})")
    doc = _hdr_textures(os.path.join(mdir, docs[0]))
    import MaterialX
    lib = os.path.join(os.path.dirname(MaterialX.__file__))
    outdoc = os.path.join(work, "peer", "baked.mtlx")
    os.makedirs(os.path.dirname(outdoc), exist_ok=True)
    cmd = [xvfb, "-a", "-s", "-screen 0 640x480x24"] if xvfb else []
    cmd += [exe, doc, outdoc, "--width", str(resolution), "--height", str(resolution), "--path", lib, mdir]
    env = dict(os.environ, LIBGL_ALWAYS_SOFTWARE="1")

    def run():
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=mdir)
        return time.perf_counter() - t0, p

    try:
        run_small = [c if c != str(resolution) else "64" for c in cmd]
        subprocess.run(run_small, capture_output=True, text=True, timeout=timeout, env=env, cwd=mdir)  # warm-up
        secs, p = run()
    except subprocess.TimeoutExpired:
        return dict(base, peer=f"peer unavailable: baketextures did not finish in {timeout} s")
    images = [f for f in os.listdir(os.path.dirname(outdoc)) if f.endswith((".png", ".exr", ".hdr"))]
    if p.returncode != 0 or not images:
        tail = " ".join((p.stderr or p.stdout or "").strip().splitlines()[-2:])[:300]
        return dict(base, peer=f"peer unavailable: baketextures exit {p.returncode}, {len(images)} images ({tail})")
    renderer = ""
    probe = subprocess.run((cmd[:4] if xvfb else []) + ["glxinfo", "-B"], capture_output=True, text=True, env=env) \
        if shutil.which("glxinfo") else None
    if probe is not None and probe.returncode == 0:
        for line in probe.stdout.splitlines():
            if "renderer string" in line:
                renderer = line.split(":", 1)[1].strip()
    texels = resolution * resolution
    return dict(base, seconds=round(secs, 3), images=len(images), texels=texels,
                texels_per_s=round(texels / secs), document=os.path.basename(doc), renderer=renderer or "unknown",
                note="process wall time incl. Xvfb start, GLSL compile and image writes; bakes every "
                     "connected input of the OpenPBR surface over the whole square (no mesh)")


def _hdr_textures(doc):
    """A copy of the .mtlx document ``doc`` whose EXR textures are Radiance .hdr copies (the MaterialX
    wheel's image loader is stb_image: PNG, JPEG, HDR, no OpenEXR); returns the new document path."""
    import re

    import OpenImageIO as oiio

    folder = os.path.dirname(doc)
    text = open(doc).read()

    def swap(m):
        rel = m.group(1)
        src = os.path.normpath(os.path.join(folder, rel))
        dst = src[:-4] + ".hdr"
        buf = oiio.ImageBuf(src)
        nc = buf.spec().nchannels
        order = (0, 1, 2) if nc >= 3 else (0, 0, 0)
        rgb = oiio.ImageBufAlgo.channels(buf, order)
        if not rgb.write(dst):
            raise RuntimeError(f"{dst}: {rgb.geterror()}")
        return f'value="{rel[:-4]}.hdr"'

    text = re.sub(r'value="([^"]+\.exr)"', swap, text)
    out = doc[:-5] + "_hdr.mtlx"
    with open(out, "w") as fh:
        fh.write(text)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=2048)
    ap.add_argument("--lighting-resolution", type=int, default=1024)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--triangles", type=int, default=100_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip", default="", help="comma-separated figures to skip: material,lighting,peer")
    ap.add_argument("--peer-timeout", type=int, default=600)
    ap.add_argument("--split", action="store_true",
                    help="also time a material-only bake of the lighting figure's texels (material_part_s)")
    ap.add_argument("--keep", help="bake into this folder (kept) instead of a temporary one")
    args = ap.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}

    import usdsmits  # noqa: F401  (registers the schemas)

    work = args.keep or tempfile.mkdtemp(prefix="usdsmits_bench_bake_")
    os.makedirs(work, exist_ok=True)
    try:
        bare = write_scene(os.path.join(work, "sphere.usda"), args.triangles, lit=False)
        lit = write_scene(os.path.join(work, "sphere_lit.usda"), args.triangles, lit=True)
        from pxr import Usd
        stage = Usd.Stage.Open(bare)
        tris = len(stage.GetPrimAtPath("/Root/Ball").GetAttribute("faceVertexCounts").Get())
        del stage
        common = dict(mesh=f"UV sphere, {tris} triangles", material="painted_metal (5 layers, 5 textures)",
                      threads=args.threads, cpus=os.cpu_count())
        if "material" not in skip:
            timed_bake(bare, os.path.join(work, "warm"), 64, ("material",), 1, args.threads)
            secs, rep = timed_bake(bare, os.path.join(work, "material"), args.resolution, ("material",), 1,
                                   args.threads)
            emit(dict(figure="material", resolution=args.resolution, products="material", seconds=round(secs, 3),
                      cpu_s=round(timed_bake.cpu_s, 3),
                      texels=rep.texels, texels_per_s=round(rep.texels / secs), textures=len(rep.textures),
                      target_s=MATERIAL_TARGET_S, met=secs <= MATERIAL_TARGET_S, **common))
        if "lighting" not in skip:
            timed_bake(lit, os.path.join(work, "warm_lit"), 32, ("material", "lighting"), 2, args.threads)
            mat_s = None
            if args.split:
                mat_s, _ = timed_bake(lit, os.path.join(work, "lighting_mat"), args.lighting_resolution,
                                      ("material",), args.spp, args.threads)
            secs, rep = timed_bake(lit, os.path.join(work, "lighting"), args.lighting_resolution,
                                   ("material", "lighting"), args.spp, args.threads)
            emit(dict(figure="lighting", resolution=args.lighting_resolution, products="material,lighting",
                      spp=args.spp, seconds=round(secs, 3), cpu_s=round(timed_bake.cpu_s, 3), material_part_s=None if mat_s is None else round(mat_s, 3), texels=rep.texels,
                      texels_per_s=round(rep.texels / secs), samples_per_s=round(rep.texels * args.spp / secs),
                      target_s=LIGHTING_TARGET_S, met=secs <= LIGHTING_TARGET_S,
                      scene="sphere on a floor, lat-long sky dome + 8° distant key light", **common))
        if "peer" not in skip:
            emit(peer(work, args.resolution, args.peer_timeout))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
