"""``usdsmits``: one verb per job, errors as one line on stderr.

Exit codes follow usdchecker: 0 success, 1 the job found problems, 2 the
input could not be used (bad arguments, unreadable or invalid input).

Verbs available now:
  demo    render the example materials to a contact sheet (PNG + EXR)
  env     print the shell lines that make usdview and other pxr processes load the plugin
  inspect list the Smits materials of a USD file (layers, inputs, collapsed lobe energies)
  validate  UsdValidation plus the usdsmits checks (exit 1 when errors are found)
  render  path-trace a USD stage or mesh file to EXR (+ PNG, AOVs, stats)
  convert convert materials to and from UsdPreviewSurface and MaterialX, with a report
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

__all__ = ["main"]


def _demo(args):
    from usdsmits.errors import SmitsError
    from usdsmits.model.presets import PRESETS
    from usdsmits.preview import contact_sheet, render_graph_sphere, render_sphere, write_images

    for flag, value in (("--size", args.size), ("--spp", args.spp), ("--trace-size", args.trace_size),
                        ("--trace-spp", args.trace_spp)):
        if value < 1:
            raise SmitsError(f"{flag}: must be a positive integer, got {value}")
    os.makedirs(args.output, exist_ok=True)
    t0 = time.time()
    names = list(PRESETS)
    images = []
    for name in names:
        images.append(render_sphere(PRESETS[name], size=args.size, spp=args.spp))
        print(f"rendered {name}", file=sys.stderr)
    examples = _example_materials(args.examples)
    columns = max(len(PRESETS), len(examples))
    if examples:  # the USD examples on a row of their own
        images += [None] * (columns - len(images))
        names += [""] * (columns - len(names))
    for name, graph in examples:
        images.append(render_graph_sphere(graph, size=args.size, spp=args.spp))
        names.append(f"{name} (USD)")
        print(f"rendered {name} (USD)", file=sys.stderr)
    sheet, spots = contact_sheet(images, columns=columns)
    png = os.path.join(args.output, "materials.png")
    exr = os.path.join(args.output, "materials.exr")
    _write_sheet(write_images, sheet, png, exr, names, spots)
    summary = {"materials": [n for n in names if n], "png": png, "exr": exr, "size": args.size, "spp": args.spp}
    print(f"wrote {png} and {exr}")
    if examples and not args.no_trace:
        summary["shader_balls"] = _demo_shader_balls(args, examples, contact_sheet, write_images)
    summary["seconds"] = round(time.time() - t0, 2)
    tmp = os.path.join(args.output, "summary.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(summary, fh, indent=2)
    os.replace(tmp, os.path.join(args.output, "summary.json"))
    return 0


def _write_sheet(write_images, sheet, png, exr, labels, spots):
    try:
        write_images(sheet, png, exr, labels=labels, label_spots=spots)
    except RuntimeError:  # render_text without a font: the sheet unlabeled
        write_images(sheet, png, exr)


#: Shader-ball contact sheet columns (the USD examples wrap onto more rows past this).
SHADER_BALL_COLUMNS = 6


def _demo_shader_balls(args, examples, contact_sheet, write_images):
    """Path-trace each USD example on the shader ball of :mod:`usdsmits.demo_scene` (scenes kept in
    OUT/scenes for usdview) and write OUT/shader_balls.png + .exr; returns the summary entry."""
    import warnings

    import numpy as np

    from usdsmits.demo_scene import shader_ball_stage
    from usdsmits.trace.integrator import RenderSettings, render

    t0 = time.time()
    folder = os.path.join(args.output, "scenes")
    os.makedirs(folder, exist_ok=True)
    settings = RenderSettings(width=args.trace_size, height=args.trace_size, spp=args.trace_spp, max_depth=4,
                              seed=0, threads=os.cpu_count() or 1)

    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"usdsmits demo: warning: {str(message).splitlines()[0]}", file=sys.stderr)

    images, labels, scenes, used = [], [], [], set()
    for name, graph in examples:
        stem = "".join(ch if ch.isalnum() else "_" for ch in name).strip("_") or "material"
        base, k = stem, 1
        while stem in used:  # several materials in one file
            k += 1
            stem = f"{base}_{k}"
        used.add(stem)
        scene = shader_ball_stage(os.path.join(folder, f"{stem}.usda"), graph)
        t1 = time.time()
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = one_line
            result = render(scene, settings=settings)
        images.append(result.aovs["beauty"].astype(np.float64))
        labels.append(name)
        scenes.append(scene)
        print(f"traced {name} ({time.time() - t1:.1f} s)", file=sys.stderr)
    columns = min(len(images), SHADER_BALL_COLUMNS)
    sheet, spots = contact_sheet(images, columns=columns)
    png = os.path.join(args.output, "shader_balls.png")
    exr = os.path.join(args.output, "shader_balls.exr")
    _write_sheet(write_images, sheet, png, exr, labels, spots)
    print(f"wrote {png} and {exr}")
    return {"materials": labels, "png": png, "exr": exr, "scenes": scenes, "columns": columns,
            "size": args.trace_size, "spp": args.trace_spp, "max_depth": settings.max_depth,
            "threads": settings.threads, "seconds": round(time.time() - t0, 2)}


def _example_materials(folder):
    """(name, MaterialGraph) of every Smits material in the .usda files of ``folder``."""
    if not folder or not os.path.isdir(folder):
        return []
    from pxr import Usd

    from usdsmits.usd.material import read_material, smits_materials

    out = []
    for fname in sorted(os.listdir(folder)):
        if fname.endswith(".usda"):
            stage = Usd.Stage.Open(os.path.join(folder, fname))
            for prim in smits_materials(stage):
                out.append((os.path.splitext(fname)[0].replace("_", " "), read_material(prim)))
    return out


def _env(args):
    from usdsmits.usd.registration import env_lines

    for line in env_lines():
        print(line)
    return 0


def _default_examples():
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    path = os.path.join(here, "examples", "materials")
    return path if os.path.isdir(path) else ""


def build_parser():
    ap = argparse.ArgumentParser(prog="usdsmits", description="The Smits layered reflection model for USD pipelines.")
    from usdsmits import __version__

    ap.add_argument("--version", action="version", version=f"usdsmits {__version__}")
    sub = ap.add_subparsers(dest="verb", metavar="VERB")
    demo = sub.add_parser("demo", help="render the example materials to a contact sheet",
                          description="Render the example materials (copper, red plastic, rough rubber, brushed "
                                      "aluminium, leaf, and the USD examples) as analytic spheres under a key "
                                      "light and a sky (materials.png), then path-trace each USD example on a "
                                      "shader ball under a dome and a key light (shader_balls.png; the scenes are "
                                      "kept in OUT/scenes).")
    demo.add_argument("-o", "--output", default="out", help="output folder (default: out)")
    demo.add_argument("--size", type=int, default=256, help="pixels per sphere (default: 256)")
    demo.add_argument("--spp", type=int, default=64, help="sky samples per pixel (default: 64)")
    demo.add_argument("--examples", default=_default_examples(),
                      help="folder of USD Smits materials to render as a second row (default: the repository's "
                           "examples/materials when present)")
    demo.add_argument("--trace-size", type=int, default=176,
                      help="pixels per shader ball, path-traced (default: 176, the width of the longest label)")
    demo.add_argument("--trace-spp", type=int, default=24, help="path-traced samples per pixel (default: 24)")
    demo.add_argument("--no-trace", action="store_true",
                      help="skip the path-traced shader balls (shader_balls.png and OUT/scenes)")
    demo.set_defaults(run=_demo)
    env = sub.add_parser("env", help="print the lines that make usdview load the usdsmits plugin",
                         description="Print PXR_PLUGINPATH_NAME and PYTHONPATH lines for a shell "
                                     "(eval \"$(usdsmits env)\" before starting usdview).")
    env.set_defaults(run=_env)
    from usdsmits.cli.inspect_validate import add_parsers

    add_parsers(sub)
    from usdsmits.cli.render import add_parsers as add_render_parser

    add_render_parser(sub)
    from usdsmits.cli.bake import add_parsers as add_bake_parser
    add_bake_parser(sub)
    from usdsmits.cli.convert import add_parsers as add_convert_parser

    add_convert_parser(sub)
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "verb", None):
        ap.print_help(sys.stderr)
        return 2
    from usdsmits.errors import SmitsError

    try:
        return args.run(args)
    except SmitsError as exc:
        print(f"usdsmits {args.verb}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"usdsmits {args.verb}: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"usdsmits {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
