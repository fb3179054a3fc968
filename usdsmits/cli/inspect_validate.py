"""The ``inspect`` and ``validate`` verbs of the ``usdsmits`` command.

``usdsmits inspect FILE [--material PATH] [--json]`` lists each Smits material:
its layers bottom to top (mode, presence), every input that is not at its
default (constant, or the source it is connected to), and the energy of each
lobe of the collapsed stack at normal incidence. Connected inputs are
evaluated at their fallback for this (the texture's authored ``fallback``, or
the input's default) and the output says so.

``usdsmits validate FILE [--json]`` prints the findings of
:func:`usdsmits.usd.validate.validate_stage`; exit 0 when there is no error
(warnings allowed), 1 when errors were found, 2 when the file could not be read.
"""

from __future__ import annotations

import json
import sys

from usdsmits.usd.inspect import inspect_file, inspect_material  # noqa: F401  (re-exported)

__all__ = ["add_parsers", "inspect_file", "run_inspect", "run_validate"]

def _fmt(v):
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return str(v)


def _entry_text(entry):
    if "connection" in entry:
        extra = f", {entry['file']}" if "file" in entry else ""
        return f"<- <{entry['connection']}> ({entry['id']}{extra})"
    return f"= {_fmt(entry['value'])}"


def format_inspect(report) -> str:
    lines = [f"{report['file']}: {len(report['materials'])} Smits material(s)"]
    for m in report["materials"]:
        lines.append(f"Material <{m['path']}>: {len(m['layers'])} layer(s), bottom to top")
        for layer in m["layers"]:
            title = "base" if layer["kind"] == "base" else f"layer {layer['index']}"
            lines.append(f"  {title} <{layer['path']}>  mode {layer['mode']}  presence "
                         f"{_entry_text(layer['presence']).lstrip('= ')}")
            n_default = 0
            for name, entry in layer["inputs"].items():
                if entry["default"]:
                    n_default += 1
                    continue
                lines.append(f"    {entry['usd']} {_entry_text(entry)}")
            if n_default:
                lines.append(f"    ({n_default} inputs at their defaults)")
        shown = [(n, e) for n, e in m["surface"].items() if not e["default"]]
        if shown:
            lines.append("  surface: " + "; ".join(f"{e['usd']} {_entry_text(e)}" for _, e in shown))
        if m["fallbacks"]:
            parts = []
            for f in m["fallbacks"]:
                where = "surface" if f["layer"] is None else f"layer {f['layer']}"
                parts.append(f"{where} {f['input']}={_fmt(f['value'])} ({f['from']})")
            lines.append("  connected inputs taken at their fallbacks for the energies: " + "; ".join(parts))
        lines.append("  collapsed lobes, energy at normal incidence (front: view +n, back: view -n):")
        for lobe in m["lobes"]:
            lines.append(f"    {lobe['lobe']:<28} {lobe['energy']:.4f}  rgb {_fmt(lobe['rgb'])}")
    return "\n".join(lines)


def run_inspect(args) -> int:
    report = inspect_file(args.file, args.material)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_inspect(report))
    return 0


def run_validate(args) -> int:
    from usdsmits.usd.validate import validate_stage

    findings = validate_stage(args.file)
    errors = sum(1 for f in findings if f.severity == "error")
    warnings = len(findings) - errors
    if args.json:
        print(json.dumps({"file": str(args.file), "errors": errors, "warnings": warnings,
                          "findings": [f.to_dict() for f in findings]}, indent=2))
    else:
        for f in findings:
            print(str(f))
        print(f"{args.file}: {errors} error(s), {warnings} warning(s)")
    return 1 if errors else 0


def add_parsers(sub):
    """Add the ``inspect`` and ``validate`` sub-commands to an argparse subparsers object."""
    ins = sub.add_parser("inspect", help="list the Smits materials of a USD file",
                         description="List each Smits material: layers (mode, presence), inputs (constants or "
                                     "connection sources) and the energy of each collapsed lobe at normal "
                                     "incidence (connected inputs at their fallbacks).")
    ins.add_argument("file", help="USD file")
    ins.add_argument("--material", help="only this Material prim path")
    ins.add_argument("--json", action="store_true", help="JSON on stdout")
    ins.set_defaults(run=run_inspect)
    val = sub.add_parser("validate", help="check a USD file (UsdValidation plus the usdsmits checks)",
                         description="Run pxr.UsdValidation and the usdsmits checks. Exit 0: no errors (warnings "
                                     "allowed); 1: errors found; 2: the file could not be read.")
    val.add_argument("file", help="USD file")
    val.add_argument("--json", action="store_true", help="JSON on stdout")
    val.set_defaults(run=run_validate)
    return ins, val


if __name__ == "__main__":  # pragma: no cover
    from usdsmits.cli.main import main

    sys.exit(main())
