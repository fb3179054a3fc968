"""UV rasterization speed: texels per second for a ~100k-triangle mesh at 2048².

Prints JSON lines: for a displaced grid (one chart covering the whole tile) and for a UV sphere
split into UDIM tiles 1001/1002, the median wall time of :func:`usdsmits.bake.rasterize` (after a
warm-up call that also compiles the numba kernels), covered texels and texels per second; the
time of :func:`usdsmits.bake.dilate` with the default padding on a 3-channel image of the grid; and
with ``--atlas`` (needs xatlas) a torus of as many triangles unwrapped by xatlas into many charts
(the unwrap time is printed too).

Run: ``python bench/bake_raster.py [--triangles 100000] [--resolution 2048] [--repeat 3] [--atlas]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _timing import median_time  # noqa: E402
from usdsmits.bake import default_padding, dilate, rasterize  # noqa: E402
from usdsmits.trace.scene import MeshInfo, Scene  # noqa: E402


def scene_from_grid(points, uv, quads, name):
    """A Scene of one mesh from an indexed quad grid (points (V,3), uv (V,2), quads (Q,4))."""
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    pos = points[tris].astype(np.float32)
    st = uv[tris].astype(np.float32)
    n = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    nrm = np.repeat(n[:, None], 3, axis=1).astype(np.float32)
    tan = np.zeros(pos.shape[:2] + (4,), np.float32)
    tan[..., 0], tan[..., 3] = 1.0, 1.0
    t = len(pos)
    flat = pos.reshape(-1, 3)
    return Scene(pos, nrm, st, tan, np.ones(t, bool), np.full(t, -1, np.int32), np.zeros(t, np.int32), [],
                 [MeshInfo(name, 0, t, True, "st")], np.stack([flat.min(0), flat.max(0)]), "bench")


def grid(nu, nv):
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="xy")
    pts = np.stack([u, v, 0.05 * np.sin(7 * u) * np.cos(5 * v)], -1).reshape(-1, 3)
    uv = np.stack([u, v], -1).reshape(-1, 2)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nv + 1, nu + 1)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    return pts, uv, quads


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--triangles", type=int, default=100_000)
    ap.add_argument("--resolution", type=int, default=2048)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--atlas", action="store_true", help="also an xatlas-unwrapped torus (many charts)")
    args = ap.parse_args(argv)
    side = int(math.ceil(math.sqrt(args.triangles / 2)))
    res = args.resolution

    pts, uv, quads = grid(side, side)
    scene = scene_from_grid(pts, uv, quads, "/Grid")
    cases = [("grid", scene)]
    # a sphere-like tube spanning two UDIM tiles (s in 0..2)
    u = uv[:, 0] * 2 * math.pi
    tube_pts = np.stack([np.cos(u), np.sin(u), uv[:, 1] * 2], -1)
    cases.append(("tube_2_tiles", scene_from_grid(tube_pts, uv * [2.0, 1.0], quads, "/Tube")))
    for label, sc in cases:
        holder = {}

        def run():
            holder["r"] = rasterize(sc, 0, res)

        sec = median_time(run, args.repeat)
        r = holder["r"]
        print(json.dumps({"figure": "rasterize", "case": label, "triangles": sc.triangle_count, "resolution": res,
                          "tiles": r.report.tiles, "covered_texels": r.covered_texels, "seconds": sec,
                          "mtexels_per_s": r.covered_texels / sec / 1e6}), flush=True)
    r = rasterize(scene, 0, res)
    t = r[1001]
    img = t.image(t.normal)
    mask = np.zeros((res, res), bool)
    mask[res // 8: -res // 8, res // 8: -res // 8] = True       # pretend a chart border
    img[~mask] = 0
    pad = default_padding(res)
    sec = median_time(lambda: dilate(img, mask, pad), args.repeat)
    print(json.dumps({"figure": "dilate", "resolution": res, "channels": 3, "rings": pad, "seconds": sec}), flush=True)
    if args.atlas:
        import time

        from usdsmits.bake import auto_unwrap
        minor = max(4, int(math.sqrt(args.triangles / 8)))
        major = max(4, args.triangles // (2 * minor))
        a, b = np.meshgrid(np.linspace(0, 2 * math.pi, major, endpoint=False),
                           np.linspace(0, 2 * math.pi, minor, endpoint=False), indexing="ij")
        pts = np.stack([(1 + 0.3 * np.cos(b)) * np.cos(a), (1 + 0.3 * np.cos(b)) * np.sin(a), 0.3 * np.sin(b)],
                       -1).reshape(-1, 3)
        idx = np.arange(major * minor).reshape(major, minor)
        nxt_a, nxt_b = np.roll(idx, -1, axis=0), np.roll(idx, -1, axis=1)
        quads = np.stack([idx, nxt_a, np.roll(nxt_a, -1, axis=1), nxt_b], -1).reshape(-1, 4)
        torus = scene_from_grid(pts, np.zeros((len(pts), 2)), quads, "/Torus")
        t0 = time.perf_counter()
        st, tan = auto_unwrap(torus, 0, resolution=res)
        unwrap = time.perf_counter() - t0
        holder = {}

        def run_atlas():
            holder["r"] = rasterize(torus, 0, res, st=st, tangents=tan)

        sec = median_time(run_atlas, args.repeat)
        r = holder["r"]
        print(json.dumps({"figure": "rasterize", "case": "xatlas_torus", "triangles": torus.triangle_count,
                          "resolution": res, "tiles": r.report.tiles, "covered_texels": r.covered_texels,
                          "seconds": sec, "mtexels_per_s": r.covered_texels / sec / 1e6,
                          "xatlas_seconds": unwrap}), flush=True)


if __name__ == "__main__":
    main()
