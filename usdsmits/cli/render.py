"""The ``render`` verb of the ``usdsmits`` command.

``usdsmits render FILE -o OUT.exr [--png OUT.png] [--camera PATH] [--res WxH] [--spp N]
[--max-depth N] [--threads N] [--seed N] [--strategy mis|nee|bsdf] [--material FILE.usda]
[--stats STATS.json] [--quiet]``

FILE is USD (``.usd``, ``.usda``, ``.usdc``, ``.usdz``) or a mesh file trimesh reads (OBJ, PLY, glTF);
``--material`` binds the first Smits material of a USD file to everything.  The EXR holds every AOV
as extra channels (``R G B A``, ``albedo.*``, ``N.*``, ``Z``; see :mod:`usdsmits.trace.film`); the PNG
is the beauty through the filmic tone curve.  A progress bar goes to stderr (``--quiet`` turns it
off).  ``--stats`` writes a JSON object: resolution, samples, rays cast, seconds, paths per second
(and the share of time in Embree).  Warnings are one line each on stderr.  Errors: one line, exit 2,
and no output file is written (files are written to a temporary name and renamed at the end).
"""

from __future__ import annotations

import json
import os
import re
import sys
import warnings

from usdsmits.errors import SmitsError

__all__ = ["add_parsers", "run_render", "parse_resolution"]


def parse_resolution(text) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise SmitsError(f"--res: expected WxH with positive integers (e.g. 640x480), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _check_output(path, what, ext):
    if not str(path).lower().endswith(ext):
        raise SmitsError(f"{path}: {what} must end in {ext}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise SmitsError(f"{path}: output folder {folder} does not exist")


def _write_json(path, data):
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)), f".{os.path.basename(path)}.tmp{os.getpid()}")
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=2)
        fh.write("\n")
    os.replace(tmp, path)


def run_render(args) -> int:
    from usdsmits.trace.film import write_exr, write_png
    from usdsmits.trace.integrator import RenderSettings, render

    width, height = parse_resolution(args.res)
    _check_output(args.output, "-o", ".exr")
    if args.png:
        _check_output(args.png, "--png", ".png")
    if args.stats:
        _check_output(args.stats, "--stats", ".json")
    settings = RenderSettings(width=width, height=height, spp=args.spp, max_depth=args.max_depth,
                              seed=args.seed, threads=args.threads, strategy=args.strategy)

    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"usdsmits render: warning: {str(message).splitlines()[0]}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = one_line
        result = render(args.file, material=args.material, camera=args.camera, settings=settings,
                        progress=not args.quiet)
    write_exr(args.output, result.aovs)
    if args.png:
        write_png(args.png, result.aovs["beauty"])
    st = result.stats
    if args.stats:
        _write_json(args.stats, st)
    print(f"wrote {args.output}" + (f" and {args.png}" if args.png else "")
          + f" ({width}x{height}, {args.spp} spp, {st['seconds']:.2f} s, {st['paths_per_second']:.3g} paths/s)")
    return 0


def add_parsers(sub):
    """Add the ``render`` sub-command to an argparse subparsers object."""
    ren = sub.add_parser("render", help="path-trace a USD stage or a mesh file to EXR (+ PNG)",
                         description="Path-trace FILE (USD, or OBJ/PLY/glTF with --material) with the Smits "
                                     "materials: next-event estimation with MIS, Russian roulette, deterministic "
                                     "per-pixel seeding. One float EXR with the AOVs as channels (R G B A, "
                                     "albedo.*, N.*, Z), optionally a tone-mapped PNG.")
    ren.add_argument("file", help="USD file or mesh file (OBJ, PLY, glTF/GLB)")
    ren.add_argument("-o", "--output", required=True, help="linear EXR (all AOVs as channels)")
    ren.add_argument("--png", help="tone-mapped PNG of the beauty")
    ren.add_argument("--camera", help="camera prim path or name (default: the stage's first camera, "
                                      "else one framing the scene)")
    ren.add_argument("--res", default="512x512", help="resolution WxH (default 512x512)")
    ren.add_argument("--spp", type=int, default=16, help="samples per pixel (default 16)")
    ren.add_argument("--max-depth", type=int, default=5,
                     help="path segments, Mitsuba's convention: 1 emitters only, 2 direct light (default 5)")
    ren.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="worker threads (default: all cores)")
    ren.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ren.add_argument("--strategy", choices=("mis", "nee", "bsdf"), default="mis",
                     help="light transport sampling (default mis)")
    ren.add_argument("--material", help="Smits material file: its first Smits material is bound to everything")
    ren.add_argument("--stats", help="write render statistics as JSON here")
    ren.add_argument("--quiet", action="store_true", help="no progress bar")
    ren.set_defaults(run=run_render)
    return ren


if __name__ == "__main__":  # pragma: no cover
    from usdsmits.cli.main import main

    sys.exit(main())
