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
    from usdsmits.model.presets import PRESETS
    from usdsmits.preview import contact_sheet, render_graph_sphere, render_sphere, write_images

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
    try:
        write_images(sheet, png, exr, labels=names, label_spots=spots)
    except RuntimeError:
        write_images(sheet, png, exr)
    summary = {"materials": [n for n in names if n], "png": png, "exr": exr, "size": args.size, "spp": args.spp,
               "seconds": round(time.time() - t0, 2)}
    tmp = os.path.join(args.output, "summary.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(summary, fh, indent=2)
    os.replace(tmp, os.path.join(args.output, "summary.json"))
    print(f"wrote {png} and {exr}")
    return 0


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
                                      "aluminium, leaf) as spheres under a key light and a sky.")
    demo.add_argument("-o", "--output", default="out", help="output folder (default: out)")
    demo.add_argument("--size", type=int, default=256, help="pixels per sphere (default: 256)")
    demo.add_argument("--spp", type=int, default=64, help="sky samples per pixel (default: 64)")
    demo.add_argument("--examples", default=_default_examples(),
                      help="folder of USD Smits materials to render as a second row (default: the repository's "
                           "examples/materials when present)")
    demo.set_defaults(run=_demo)
    env = sub.add_parser("env", help="print the lines that make usdview load the usdsmits plugin",
                         description="Print PXR_PLUGINPATH_NAME and PYTHONPATH lines for a shell "
                                     "(eval \"$(usdsmits env)\" before starting usdview).")
    env.set_defaults(run=_env)
    from usdsmits.cli.inspect_validate import add_parsers

    add_parsers(sub)
    from usdsmits.cli.render import add_parsers as add_render_parser

    add_render_parser(sub)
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
