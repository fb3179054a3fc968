"""Cost of layering: eval time of collapsed 1- and 8-layer stacks, and collapse time against layers.

Prints JSON lines:

- ``eval_collapsed`` / ``eval_ratio_8_to_1_layers``: eval of a collapsed 1-layer and 8-layer
  stack on N = 10⁶ directions (medians, and their ratio: the design's point is that it stays
  within 1.1);
- ``collapse_time`` (per added layer, with what was added) and ``collapse_growth`` (linear fit):
  collapse time per point of a random stack of 1…8 layers over N points (coats and overs in
  turn, random roughness: a rough coat, whose transmitted diffuse and specular open many more
  paths, costs several times a smooth one or an ``over``);
- ``collapse_growth_by_kind``: the same for stacks that repeat one kind of layer (an ``over``,
  a rough ``coat``), where every added layer does the same work: time must grow linearly;
- ``collapse_painted_metal``: the five-layer textured example
  (``examples/materials/painted_metal.usda``, evaluated at random texture coordinates and
  normals) collapsed in batches of N = 16, 64, 4096 points, as the tracer does.

Collapse times are medians of the calling thread's CPU time (``time.thread_time``: the
per-thread cost, which other processes on a busy machine do not inflate); eval times are wall
medians of interleaved rounds (1-layer, 8-layer, 1-layer, …).

Run: ``python bench/layering_cost.py [--n 1000000] [--points 20000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import usdsmits as us  # noqa: E402
from _timing import interleaved_median_times, median_time  # noqa: E402
from usdsmits import Layer, Stack  # noqa: E402


def stack_of(n_layers, n_points=1, seed=0):
    rng = np.random.default_rng(seed)
    layers = [Layer(us.SmitsParams(color=(0.9, 0.6, 0.5), roughness=0.2, metallic=1.0))]
    for k in range(1, n_layers):
        mode = "coat" if k % 2 else "over"
        params = us.SmitsParams(color=rng.uniform(0.2, 0.9, 3), roughness=float(rng.uniform(0.0, 0.9)),
                                transmission=1.0 if mode == "coat" else 0.0)
        presence = rng.uniform(0.2, 0.9, n_points) if n_points > 1 else float(rng.uniform(0.2, 0.9))
        layers.append(Layer(params, presence=presence, mode=mode))
    return Stack(layers)


def _added(stack):
    top = stack.layers[-1]
    if len(stack.layers) == 1:
        return "base"
    rough = float(top.params.roughness) > 0.1  # a rough coat transmits diffuse and specular too
    return f"{top.mode} ({'rough' if rough else 'smooth'})" if top.mode == "coat" else top.mode


def repeated(kind, n_layers, n_points, seed=0):
    """A metal base (per-point color) under ``n_layers − 1`` layers of one kind."""
    rng = np.random.default_rng(seed)
    base = np.array([0.9, 0.6, 0.5]) * rng.uniform(0.9, 1.0, (n_points, 1))
    layers = [Layer(us.SmitsParams(color=base, roughness=0.2, metallic=1.0))]
    for _ in range(1, n_layers):
        if kind == "coat":
            params = us.SmitsParams(color=(0.8, 0.7, 0.6), roughness=0.4, transmission=1.0)
        else:
            params = us.SmitsParams(color=(0.5, 0.4, 0.3), roughness=0.6)
        layers.append(Layer(params, presence=rng.uniform(0.2, 0.9, n_points), mode=kind))
    return Stack(layers)


def cpu_median(fn, repeat):
    """Median thread CPU seconds of ``repeat`` calls of ``fn`` after one warm-up call."""
    return median_time(fn, repeat, clock=time.thread_time)


def _fit(x, y):
    slope, intercept = np.polyfit(x, y, 1)
    fit = slope * x + intercept
    r2 = 1 - np.sum((y - fit) ** 2) / np.sum((y - np.mean(y)) ** 2)
    return slope, intercept, float(r2)


def painted_metal_points(n, seed=0):
    """The painted_metal stack at n random shading points (None without the USD example)."""
    try:
        from pxr import Usd

        from usdsmits.patterns import ShadingPoints
        from usdsmits.usd.material import read_material, smits_materials
    except ImportError:
        return None
    path = os.path.join(ROOT, "examples", "materials", "painted_metal.usda")
    if not os.path.exists(path):
        return None
    stage = Usd.Stage.Open(path)
    materials = smits_materials(stage)
    graph = materials[0] if isinstance(materials, list) else next(iter(materials.values()))
    if not hasattr(graph, "compile"):
        graph = read_material(graph)  # while the stage is open
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(n, 3))
    normal[:, 2] = np.abs(normal[:, 2]) + 2.0
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    tangent = np.cross(normal, [0.0, 1.0, 0.0])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    points = ShadingPoints(st=rng.uniform(0, 1, (n, 2)), normal=normal, tangent=tangent,
                           bitangent=np.cross(normal, tangent), position=np.zeros((n, 3)))
    return graph.compile().evaluate(points), points


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(1)
    wo = rng.normal(size=(args.n, 3)).astype(np.float32)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    wo[:, 2] = np.abs(wo[:, 2])
    wi = rng.normal(size=(args.n, 3)).astype(np.float32)
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wi[:, 2] = np.abs(wi[:, 2])
    collapsed = {n_layers: stack_of(n_layers).collapse() for n_layers in (1, 8)}
    # interleaved rounds (1, 8, 1, 8, …): the two medians see the same moments of the machine
    times = dict(zip(collapsed, interleaved_median_times(
        [lambda lobes=lobes: us.eval_bsdf(lobes, wo, wi) for lobes in collapsed.values()], 5 * args.repeat)))
    for n_layers, lobes in collapsed.items():
        print(json.dumps({"figure": "eval_collapsed", "layers": n_layers, "lobes": len(lobes.lobes), "n": args.n,
                          "seconds": times[n_layers], "mevals_per_s": args.n / times[n_layers] / 1e6}), flush=True)
    print(json.dumps({"figure": "eval_ratio_8_to_1_layers", "ratio": times[8] / times[1]}), flush=True)
    x = np.arange(1, 9)
    per_layer = []
    for n_layers in x:
        stack = stack_of(n_layers, n_points=args.points)
        t = cpu_median(lambda: stack.collapse(), args.repeat)
        per_layer.append(t / args.points)
        print(json.dumps({"figure": "collapse_time", "layers": int(n_layers), "points": args.points,
                          "us_per_point": t / args.points * 1e6, "added": _added(stack)}), flush=True)
    slope, intercept, r2 = _fit(x, np.array(per_layer))
    print(json.dumps({"figure": "collapse_growth", "us_per_point_per_layer": slope * 1e6,
                      "us_per_point_intercept": intercept * 1e6, "linear_fit_r2": r2}), flush=True)
    for kind in ("over", "coat"):
        ys = []
        for n_layers in x:
            stack = repeated(kind, n_layers, args.points)
            ys.append(cpu_median(lambda: stack.collapse(), args.repeat) / args.points * 1e6)
        slope, intercept, r2 = _fit(x, np.array(ys))
        print(json.dumps({"figure": "collapse_growth_by_kind", "kind": kind, "points": args.points,
                          "us_per_point": [round(y, 4) for y in ys], "us_per_point_per_layer": slope,
                          "linear_fit_r2": r2}), flush=True)
    for n in (16, 64, 4096):
        made = painted_metal_points(n)
        if made is None:
            print(json.dumps({"figure": "collapse_painted_metal", "skipped": "needs usd-core and the examples"}))
            break
        stack, points = made
        calls = max(5, 40_000 // n)

        def batch():
            for _ in range(calls):
                stack.collapse(normal=points.normal, tangent=points.tangent)
        t = cpu_median(batch, args.repeat) / calls
        print(json.dumps({"figure": "collapse_painted_metal", "layers": len(stack.layers), "points": n,
                          "us_per_call": t * 1e6, "us_per_point": t / n * 1e6}), flush=True)


if __name__ == "__main__":
    main()
