"""Converting a stage of constant-valued layered Smits materials to both targets (materials per second).

Builds ``--materials`` random materials (1 to 3 layers: a base, then ``over``/``coat`` layers with
random presence; all constants), writes them into one stage through Sdf, and times
``usdsmits.convert(stage, out, to=("preview", "mtlx"))`` (median of ``--repeat`` runs, the first
run's numba cache load excluded by a warm-up on a small stage). One JSON line per figure.
The issue's target: 1,000 materials in at most 2 s on the 2-core CI machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import usdsmits  # noqa: E402,F401
from usdsmits.conversion import convert  # noqa: E402
from usdsmits.usd.material import LayerRecord, MaterialGraph, write_material  # noqa: E402


def emit(**record):
    print(json.dumps(record), flush=True)


def random_graph(rng, path):
    layers = []
    for k in range(int(rng.integers(1, 4))):
        rec = LayerRecord(path=f"{path}/L{k}" if k else "", mode="coat" if k and rng.random() < 0.5 else "over")
        rec.inputs["color"] = tuple(float(x) for x in rng.uniform(0.05, 0.95, 3))
        rec.inputs["roughness"] = float(rng.uniform(0.0, 1.0))
        rec.inputs["metallic"] = float(rng.choice([0.0, 1.0]) if rng.random() < 0.7 else rng.random())
        if k:
            rec.presence = float(rng.uniform(0.2, 1.0))
        layers.append(rec)
    return MaterialGraph(layers, path=path)


def build(path, n, seed=0):
    from pxr import Usd

    rng = np.random.default_rng(seed)
    stage = Usd.Stage.CreateNew(path)
    stage.SetMetadata("upAxis", "Y")
    stage.SetMetadata("metersPerUnit", 1.0)
    for i in range(n):
        p = f"/Looks/M{i:05d}"
        write_material(stage, p, random_graph(rng, p))
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Looks"))
    stage.Save()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        warm = os.path.join(tmp, "warm.usda")
        build(warm, 4, seed=1)
        convert(warm, os.path.join(tmp, "warm_out.usda"))
        src = os.path.join(tmp, "stage.usda")
        build(src, args.materials)
        times = []
        for k in range(args.repeat):
            out = os.path.join(tmp, f"out{k}.usda")
            t0 = time.perf_counter()
            rep = convert(src, out, to=("preview", "mtlx"))
            times.append(time.perf_counter() - t0)
        assert len(rep.converted) == args.materials
        t = statistics.median(times)
        emit(figure="convert_constant_layered_materials", materials=args.materials, seconds=round(t, 3),
             materials_per_s=round(args.materials / t, 1), target_seconds_for_1000=2.0,
             met=bool(t * 1000 / args.materials <= 2.0))


if __name__ == "__main__":
    main()
