"""Tracer throughput: paths per second of ``usdsmits.trace.integrator`` against Mitsuba 3.

Scene: a noisy sphere (a trimesh icosphere, 6 subdivisions = 81,920 triangles, vertices displaced
along the normal by a sum of sines) under a constant white environment, the default gray material
(Smits: color 0.5, roughness 0.5, dielectric), 256x256, 64 spp, max depth 3 (Mitsuba's convention:
camera segment plus two bounces).  ``--res``, ``--spp``, ``--subdivisions`` and ``--max-depth`` override.

Prints one JSON line per figure: paths/s with 1 and 2 worker threads (``--threads``), the share of
worker time spent in Embree ray casting (intersection and occlusion calls; ``embree`` says which
backend cast them, ``path`` which integrator path ran), and Mitsuba 3's ``path`` integrator with a
``principled`` BSDF on the same mesh (written to a temporary PLY), same resolution, spp and depth,
in a subprocess (its LLVM variant; ``DRJIT_LIBLLVM_PATH`` is found when unset), timed on a second
render after a warm-up render compiles its kernels.  ``{"figure": "peer", "available": false,
"reason": "peer not installed"}`` when ``mitsuba`` is absent.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))


def emit(**kw):
    print(json.dumps(kw), flush=True)


def noisy_sphere(subdivisions=6, seed=3):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices, np.float64)
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(12, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = rng.uniform(3, 14, 12)
    phase = rng.uniform(0, 2 * np.pi, 12)
    disp = 0.03 * np.sin(v @ dirs.T * freq + phase).sum(axis=1) / np.sqrt(12)
    return trimesh.Trimesh(v * (1.0 + disp)[:, None], m.faces, process=False)


def find_libllvm():
    """A libLLVM for drjit's LLVM backend (Debian: ``apt-get install libllvm19``)."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    pats = ["/usr/lib/llvm-*/lib/libLLVM.so", "/usr/lib/*/libLLVM.so.1[5-9]*", "/usr/lib/*/libLLVM-1[5-9]*.so*",
            "/usr/lib/*/libLLVM.so.2*", "/usr/lib/llvm-*/lib/libLLVM-*.so*"]
    found = []
    for p in pats:
        found += glob.glob(p)
    found = sorted(set(found), key=lambda p: ("19" not in p, p))
    return found[0] if found else None


def camera_for(width, height):
    from usdsmits.trace.camera import Camera
    import math
    # looking at the origin from +Z, 30 degrees vertical field of view
    tan_y = math.tan(math.radians(15))
    return Camera((0, 0, 4.0), np.eye(3), tan_half_x=tan_y * width / height)


def run_ours(mesh_path, width, height, spp, depth, threads):
    from usdsmits.trace.integrator import Integrator, RenderSettings, material_shaders
    from usdsmits.trace.lights import default_dome
    from usdsmits.trace.scene import load_mesh_file

    scene = load_mesh_file(mesh_path)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shaders = material_shaders(scene)
    settings = RenderSettings(width=width, height=height, spp=spp, max_depth=depth, threads=threads,
                              rr_depth=depth + 1)
    integ = Integrator(scene, [default_dome()], shaders, camera_for(width, height), settings)
    return integ.render(), scene.triangle_count


MITSUBA_CHILD = r"""
import json, sys, time, math
import mitsuba as mi
variant = next((v for v in ("llvm_ad_rgb", "llvm_rgb", "scalar_rgb") if v in mi.variants()), None)
mi.set_variant(variant)
ply, w, h, spp, depth = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
scene = mi.load_dict({
    "type": "scene",
    "integrator": {"type": "path", "max_depth": depth, "rr_depth": depth + 1},
    "sensor": {"type": "perspective", "fov": 30, "fov_axis": "y",
               "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
               "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}},
               "sampler": {"type": "independent", "sample_count": spp}},
    "mesh": {"type": "ply", "filename": ply,
             "bsdf": {"type": "principled", "base_color": {"type": "rgb", "value": [0.5, 0.5, 0.5]},
                      "roughness": 0.5, "metallic": 0.0}},
    "env": {"type": "constant", "radiance": {"type": "rgb", "value": [1, 1, 1]}},
})
import drjit as dr
img = mi.render(scene, spp=spp, seed=0); dr.eval(img); dr.sync_thread()
t0 = time.perf_counter()
img = mi.render(scene, spp=spp, seed=1); dr.eval(img); dr.sync_thread()
sec = time.perf_counter() - t0
import numpy as np
arr = np.asarray(img)
print(json.dumps({"variant": variant, "seconds": sec, "mean": float(arr[..., :3].mean())}))
"""


def run_peer(ply, width, height, spp, depth):
    try:
        import importlib.util
        if importlib.util.find_spec("mitsuba") is None:
            raise ImportError
    except ImportError:
        emit(figure="peer", available=False, reason="peer not installed")
        return
    env = dict(os.environ)
    lib = find_libllvm()
    if lib:
        env["DRJIT_LIBLLVM_PATH"] = lib
    proc = subprocess.run([sys.executable, "-c", MITSUBA_CHILD, ply, str(width), str(height), str(spp), str(depth)],
                          capture_output=True, text=True, env=env, timeout=1800)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        emit(figure="peer", available=False, reason=f"mitsuba failed: {tail}")
        return
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    paths = width * height * spp
    emit(figure="peer", name="mitsuba3 path + principled", variant=r["variant"], threads=os.cpu_count(),
         libllvm=lib, seconds=round(r["seconds"], 3), paths_per_s=paths / r["seconds"], image_mean=r["mean"])
    return paths / r["seconds"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", default="256x256")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--max-depth", type=int, default=3)
    ap.add_argument("--subdivisions", type=int, default=6)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--no-peer", action="store_true")
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.res.lower().split("x"))
    mesh = noisy_sphere(args.subdivisions)
    tmp = tempfile.mkdtemp(prefix="usdsmits_bench_")
    ply = os.path.join(tmp, "noisy_sphere.ply")
    mesh.export(ply)
    emit(figure="scene", triangles=int(len(mesh.faces)), resolution=[w, h], spp=args.spp, max_depth=args.max_depth)
    # warm-up (numba compile / cache load) on a tiny image
    run_ours(ply, 16, 16, 1, args.max_depth, 1)
    best = None
    for threads in [int(t) for t in args.threads.split(",")]:
        res, ntri = run_ours(ply, w, h, args.spp, args.max_depth, threads)
        st = res.stats
        emit(figure="ours", threads=threads, seconds=st["seconds"], paths_per_s=st["paths_per_second"],
             rays_cast=st["rays_cast"], embree_fraction=round(st["embree_fraction"], 3),
             image_mean=float(res.aovs["beauty"].mean()), embree=st.get("embree"), path=st.get("path"))
        best = max(best or 0, st["paths_per_second"])
    if not args.no_peer:
        peer = run_peer(ply, w, h, args.spp, args.max_depth)
        if peer:
            emit(figure="ratio", ours_best_over_peer=best / peer, target=0.5, met=best / peer >= 0.5)


if __name__ == "__main__":
    main()
