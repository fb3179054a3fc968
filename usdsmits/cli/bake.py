"""The ``bake`` verb of the ``usdsmits`` command: standin bakes.

``usdsmits bake INPUT -o OUTDIR [--prim PATH] [--resolution N] [--products material,lighting,ao]
[--spp N] [--max-depth N] [--tile K/N] [--threads N] [--force] [--auto-uv] [--tx] [--quiet] [--json]``
and ``usdsmits bake --merge OUTDIR``.

Writes ``OUTDIR/<name>_standin.usda`` and its textures (see :mod:`usdsmits.bake.job`).  A rerun
with the same inputs and settings is skipped (``skipped`` on stdout); ``--tile K/N`` bakes one
share of the texels for a farm task and ``--merge OUTDIR`` assembles the shares.  Errors: one
line on stderr, exit 2.
"""

from __future__ import annotations

import json
import os
import re
import sys
import warnings

from usdsmits.errors import SmitsError

__all__ = ["add_parsers", "run_bake", "parse_tile"]


def parse_tile(text):
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m or int(m.group(2)) < 1 or int(m.group(1)) >= int(m.group(2)):
        raise SmitsError(f"--tile: expected K/N with 0 <= K < N (e.g. 0/4), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def run_bake(args) -> int:
    from usdsmits.bake.job import BakeSettings, bake, merge
    from usdsmits.bake.products import check_products

    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"usdsmits bake: warning: {str(message).splitlines()[0]}", file=sys.stderr)

    progress = False if args.quiet else None
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = one_line
        if args.merge:
            if args.input or args.output or args.tile:
                raise SmitsError("--merge OUTDIR takes no INPUT, -o or --tile")
            rep = merge(args.merge, threads=args.threads, progress=progress)
        else:
            if not args.input or not args.output:
                raise SmitsError("expected INPUT -o OUTDIR (or --merge OUTDIR)")
            products = check_products(tuple(p.strip() for p in args.products.split(",") if p.strip()))
            settings = BakeSettings(resolution=args.resolution, products=products, spp=args.spp,
                                    max_depth=args.max_depth, auto_uv=args.auto_uv, tx=args.tx)
            tile = parse_tile(args.tile) if args.tile else None
            rep = bake(args.input, args.output, prim=args.prim, settings=settings, tile=tile, threads=args.threads,
                       force=args.force, progress=progress, tile_texels=args.tile_texels)
    if args.json:
        print(json.dumps(rep.as_dict(), indent=2))
    elif rep.status == "skipped":
        print(f"skipped {rep.output} (up to date)")
    elif rep.status == "tile":
        print(f"baked tile {rep.tiles} ({rep.texels} texels, {rep.seconds:.2f} s) into {os.path.dirname(rep.output)}")
    else:
        print(f"{rep.status} {rep.output} ({rep.texels} texels, {len(rep.textures)} texture files, {rep.seconds:.2f} s)")
    return 0


def add_parsers(sub):
    """Add the ``bake`` sub-command to an argparse subparsers object."""
    b = sub.add_parser("bake", help="bake a standin (material textures, lighting, ambient occlusion)",
                       description="Bake the prim of INPUT into OUTDIR/<name>_standin.usda: the collapsed "
                                   "material as UsdPreviewSurface, OpenPBR and single-layer Smits textures, "
                                   "optionally view-independent lighting and ambient occlusion, with a 'standin' "
                                   "variant (full/standin) and SmitsStandinAPI provenance. Reruns with the same "
                                   "inputs and settings are skipped; --tile K/N bakes one share for a farm, "
                                   "--merge OUTDIR assembles them; a killed bake resumes.")
    b.add_argument("input", nargs="?", help="USD file")
    b.add_argument("-o", "--output", help="output folder")
    b.add_argument("--merge", metavar="OUTDIR", help="assemble the --tile shares baked into OUTDIR")
    b.add_argument("--prim", help="prim to bake (default: the defaultPrim)")
    b.add_argument("--resolution", type=int, default=512, help="texels per UDIM tile side, 1..16384 (default 512)")
    b.add_argument("--products", default="material",
                   help="comma-separated: material, lighting, ao (default material)")
    b.add_argument("--spp", type=int, default=16, help="samples per texel for lighting and ao (default 16)")
    b.add_argument("--max-depth", type=int, default=5, help="path segments of the lighting paths (default 5)")
    b.add_argument("--tile", help="bake share K of N (K/N, 0-based) into OUTDIR/.work and stop")
    b.add_argument("--tile-texels", type=int, default=65536,
                   help="texels per work tile of a full bake, the resume granularity (default 65536)")
    b.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="worker threads (default: all cores)")
    b.add_argument("--force", action="store_true", help="bake even when the standin is up to date")
    b.add_argument("--auto-uv", action="store_true", help="unwrap meshes without UVs with xatlas")
    b.add_argument("--tx", action="store_true", help="also write mipmapped .tx textures and use them")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--json", action="store_true", help="print the bake report as JSON")
    b.set_defaults(run=run_bake)
    return b


if __name__ == "__main__":  # pragma: no cover
    from usdsmits.cli.main import main

    sys.exit(main())
