"""The ``convert`` verb: ``usdsmits convert INPUT -o OUTPUT [--to preview,mtlx] [--mtlx-model M]
[--mtlx-dir DIR] [--report FILE] [--update]`` (see :func:`usdsmits.convert`)."""

from __future__ import annotations

import sys

__all__ = ["add_parsers", "run_convert"]

TARGETS = ("preview", "mtlx")


def _targets(text):
    import argparse

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in names if t not in TARGETS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown target {', '.join(bad) or '(none)'}; choose from "
                                         f"{', '.join(TARGETS)}")
    return names


def run_convert(args) -> int:
    from usdsmits.conversion import convert

    report = convert(args.input, args.output, to=args.to, mtlx_model=args.mtlx_model, report=args.report,
                     update=args.update, mtlx_dir=args.mtlx_dir, progress=None)
    print(report.summary())
    if args.report:
        print(f"wrote {args.report}", file=sys.stderr)
    return 0


def add_parsers(sub):
    p = sub.add_parser(
        "convert", help="convert materials to and from UsdPreviewSurface and MaterialX, fitted, with a report",
        description="Convert every material of INPUT (a USD file or a .mtlx document): Smits networks to "
                    "UsdPreviewSurface and MaterialX (OpenPBR or Standard Surface) fitted with the evaluator; "
                    "UsdPreviewSurface and MaterialX networks to Smits. OUTPUT is a new USD layer (or a .mtlx "
                    "document) and never the input.")
    p.add_argument("input", help="USD file (usda, usdc, usdz) or .mtlx document")
    p.add_argument("-o", "--output", required=True, help="new USD layer (.usda/.usdc/.usd) or .mtlx document")
    p.add_argument("--to", type=_targets, default=TARGETS,
                   help="targets written for Smits sources, comma separated (default: preview,mtlx)")
    p.add_argument("--mtlx-model", choices=("open_pbr", "standard_surface"), default="open_pbr",
                   help="MaterialX surface model of the mtlx context and .mtlx documents (default: open_pbr)")
    p.add_argument("--mtlx-dir", default=None,
                   help="also write the MaterialX networks as a .mtlx document into this folder")
    p.add_argument("--report", default=None, help="write the conversion report as JSON to this file")
    p.add_argument("--update", action="store_true",
                   help="refresh only derived networks whose SmitsConversionAPI source digest is stale")
    p.set_defaults(run=run_convert)
