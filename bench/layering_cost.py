"""Cost of layering: eval time of collapsed 1- and 8-layer stacks, and collapse time against layers.

Prints JSON lines: eval of a collapsed 1-layer and 8-layer stack on N = 10⁶
directions (medians, and their ratio: the design's point is that it stays
within 1.1), and collapse time per point for 1…8 layers over N points (with a
linear fit, the growth must be linear).

Run: ``python bench/layering_cost.py [--n 1000000] [--points 20000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import usdsmits as us  # noqa: E402
from _timing import median_time  # noqa: E402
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
    times = {}
    for n_layers in (1, 8):
        lobes = stack_of(n_layers).collapse()
        times[n_layers] = median_time(lambda: us.eval_bsdf(lobes, wo, wi), args.repeat)
        print(json.dumps({"figure": "eval_collapsed", "layers": n_layers, "lobes": len(lobes.lobes), "n": args.n,
                          "seconds": times[n_layers], "mevals_per_s": args.n / times[n_layers] / 1e6}), flush=True)
    print(json.dumps({"figure": "eval_ratio_8_to_1_layers", "ratio": times[8] / times[1]}), flush=True)
    per_layer = []
    for n_layers in range(1, 9):
        stack = stack_of(n_layers, n_points=args.points)
        t = median_time(lambda: stack.collapse(), max(3, args.repeat // 2))
        per_layer.append(t / args.points)
        print(json.dumps({"figure": "collapse_time", "layers": n_layers, "points": args.points,
                          "us_per_point": t / args.points * 1e6}), flush=True)
    x = np.arange(1, 9)
    slope, intercept = np.polyfit(x, per_layer, 1)
    fit = slope * x + intercept
    r2 = 1 - np.sum((per_layer - fit) ** 2) / np.sum((per_layer - np.mean(per_layer)) ** 2)
    print(json.dumps({"figure": "collapse_growth", "us_per_point_per_layer": slope * 1e6,
                      "us_per_point_intercept": intercept * 1e6, "linear_fit_r2": float(r2)}), flush=True)


if __name__ == "__main__":
    main()
