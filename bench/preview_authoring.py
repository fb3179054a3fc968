"""Authoring speed of UsdPreviewSurface networks through Sdf (converters/preview_usd.py, DESIGN §5).

Authors N materials (default 1,000) with ~10 non-default inputs each, every fourth one with a
diffuse texture and a normal map, into one new layer, and prints one JSON line:
``{"figure": "preview_authoring_materials_per_s", "value": …, "materials": N, "inputs": …,
"seconds": …}`` (median of ``--repeat`` runs into fresh layers). ``--save PATH`` keeps the layer.

    PYTHONPATH=. python bench/preview_authoring.py [--materials 1000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import median_time  # noqa: E402


def _load():
    try:
        import usdsmits.converters.preview_usd as mod  # installed layout
        return mod
    except ImportError:
        pass
    import usdsmits

    if "usdsmits.converters" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "usdsmits.converters", os.path.join(ROOT, "converters", "__init__.py"),
            submodule_search_locations=[os.path.join(ROOT, "converters")])
        pkg = importlib.util.module_from_spec(spec)
        sys.modules["usdsmits.converters"] = pkg
        spec.loader.exec_module(pkg)
        usdsmits.converters = pkg
    import usdsmits.converters.preview_usd as mod
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--save", default="")
    args = ap.parse_args(argv)
    pu = _load()
    from pxr import Sdf

    n = args.materials
    folder = tempfile.mkdtemp(prefix="preview_bench_")
    out = args.save or os.path.join(folder, "materials.usda")
    tex = os.path.join(folder, "textures", "base.png")
    records = []
    for i in range(n):
        f = i / max(1, n - 1)
        inputs = {"diffuse_color": (0.2 + 0.6 * f, 0.3, 0.4), "roughness": 0.1 + 0.8 * f, "metallic": f,
                  "clearcoat": 0.5, "clearcoat_roughness": 0.2, "ior": 1.4 + 0.1 * f, "opacity": 0.9,
                  "emissive_color": (0.01, 0.0, 0.0), "specular_color": (0.04, 0.04, 0.04),
                  "use_specular_workflow": i % 2}
        textures = None
        if i % 4 == 0:
            textures = {"diffuse_color": pu.TextureBinding(tex, "rgb", source_color_space="sRGB", resolved=tex),
                        "normal": pu.TextureBinding.normal_map(tex, resolved=tex)}
        records.append((f"/Looks/M{i}", inputs, textures))
    def author():
        layer = Sdf.Layer.CreateAnonymous(".usda")
        with Sdf.ChangeBlock():
            for path, inputs, textures in records:
                pu.author_preview_network(layer, path, inputs, textures, output_path=out)
        return layer

    seconds = median_time(author, args.repeat)  # median over fresh layers, after one warm-up
    layer = author()
    n_inputs = sum(len(inp) + (len(t) if t else 0) for _, inp, t in records)
    if args.save:
        layer.Export(args.save)
    print(json.dumps({"figure": "preview_authoring_materials_per_s", "value": round(n / seconds, 1),
                      "materials": n, "inputs": n_inputs, "seconds": round(seconds, 4), "repeat": args.repeat}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
