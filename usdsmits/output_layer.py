"""New USD layers derived from an input layer, written atomically (DESIGN §5, §6).

:func:`derived_layer` copies the root layer of an input into a temporary file next to the output
(asset paths re-anchored so they resolve from the output's folder: sublayers, references,
payloads and asset-valued attributes); :func:`commit_layer` saves it and renames it over the
output path, so nothing partial is ever at the output path and the input is never touched.
"""

from __future__ import annotations

import os
import re

from usdsmits.errors import SmitsError

__all__ = ["same_file", "check_output", "derived_layer", "new_layer", "commit_layer", "discard_layer", "reanchor",
           "relative_asset", "USD_EXTENSIONS"]

USD_EXTENSIONS = (".usda", ".usdc", ".usd")
_PACKAGE = re.compile(r"^(.*?\.usdz)(\[.*\])$", re.I)


def same_file(a: str, b: str) -> bool:
    """True when ``a`` and ``b`` name the same file (or would, once ``b`` exists)."""
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)
    return os.path.realpath(a) == os.path.realpath(b)


def check_output(source: str, output: str, extensions=USD_EXTENSIONS, what="a USD layer"):
    """One-line errors for outputs that would overwrite the input, have another extension than
    ``extensions``, or lie in a folder that does not exist."""
    if same_file(source, output):
        raise SmitsError(f"{output}: refusing to write over the input {source}; choose another output path")
    ext = os.path.splitext(output)[1].lower()
    if ext not in extensions:
        raise SmitsError(f"{output}: output must be {what} ({', '.join(extensions)})")
    folder = os.path.dirname(os.path.abspath(output))
    if not os.path.isdir(folder):
        raise SmitsError(f"{output}: the output folder {folder} does not exist")


def relative_asset(resolved: str, out_dir: str) -> str:
    """The asset path that resolves to ``resolved`` from a layer in ``out_dir``: relative, ``./``- or
    ``../``-anchored so Ar does not take it for a search path, forward slashes, package members kept
    as ``pkg.usdz[member]``. Paths that are not absolute come back as they are, and so does
    ``resolved`` when no relative path exists (another drive)."""
    m = _PACKAGE.match(resolved)
    head, tail = (m.group(1), m.group(2)) if m else (resolved, "")
    if not os.path.isabs(head):
        return resolved
    try:
        rel = os.path.relpath(head, out_dir).replace(os.sep, "/")
    except ValueError:
        return resolved
    if not rel.startswith("../"):
        rel = "./" + rel
    return rel + tail


def reanchor(path: str, source_layer, out_dir: str) -> str:
    """An asset path authored in ``source_layer`` rewritten so it resolves from ``out_dir``."""
    if not path or "://" in path or os.path.isabs(path) or path.startswith("{"):
        return path
    absolute = source_layer.ComputeAbsolutePath(path)
    if not absolute or not os.path.isabs(_PACKAGE.sub(r"\1", absolute)):
        return path
    probe = _PACKAGE.sub(r"\1", absolute)
    if "<UDIM>" in probe:
        folder = os.path.dirname(probe)
        exists = os.path.isdir(folder)
    else:
        exists = os.path.exists(probe)
    if not exists:
        # search-path style assets ("textures/a.png" resolved by a resolver's search paths) stay as written
        return path
    return relative_asset(absolute, out_dir)


def _tmp_path(output: str) -> str:
    folder, name = os.path.split(os.path.abspath(output))
    stem, ext = os.path.splitext(name)
    return os.path.join(folder, f".{stem}.tmp{os.getpid()}{ext}")


def derived_layer(source_layer, output: str):
    """A new layer at a temporary path beside ``output`` holding the content of ``source_layer``
    with every asset path re-anchored for ``output``'s folder. Returns the Sdf.Layer."""
    from pxr import Sdf, UsdUtils

    tmp = _tmp_path(output)
    layer = Sdf.Layer.CreateNew(tmp)
    if layer is None:
        raise SmitsError(f"{output}: cannot create a layer in {os.path.dirname(tmp)}")
    layer.TransferContent(source_layer)
    out_dir = os.path.dirname(os.path.abspath(output))
    UsdUtils.ModifyAssetPaths(layer, lambda p: reanchor(p, source_layer, out_dir))
    return layer


def new_layer(output: str, default_prim: str = "", up_axis: str = "Y", meters_per_unit: float = 1.0):
    """An empty layer at a temporary path beside ``output`` with the stage metadata validation wants."""
    from pxr import Sdf

    tmp = _tmp_path(output)
    layer = Sdf.Layer.CreateNew(tmp)
    if layer is None:
        raise SmitsError(f"{output}: cannot create a layer in {os.path.dirname(tmp)}")
    if default_prim:
        layer.defaultPrim = default_prim
    layer.pseudoRoot.SetInfo("upAxis", up_axis)
    layer.pseudoRoot.SetInfo("metersPerUnit", float(meters_per_unit))
    return layer


def commit_layer(layer, output: str):
    """Save ``layer`` (created by :func:`derived_layer` / :func:`new_layer`) and move it to ``output``."""
    tmp = layer.realPath
    if not layer.Save():
        discard_layer(layer)
        raise SmitsError(f"{output}: cannot save the layer")
    os.replace(tmp, output)


def discard_layer(layer):
    """Remove the temporary file of an unfinished layer."""
    tmp = layer.realPath
    if tmp and os.path.exists(tmp):
        os.remove(tmp)
