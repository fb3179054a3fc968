"""Inspection of Smits materials as data: layers, inputs, and the collapsed lobes' energies.

:func:`inspect_material` (one Material prim) and :func:`inspect_file` (every
Smits material of a file) return JSON-able dicts; the ``usdsmits inspect`` verb
formats them, and the usdview command prints the lobe energies. Connected
inputs are taken at their fallback for the energies (the texture's authored
``fallback``, or the input's default) and the result lists each substitution.
"""

from __future__ import annotations

import numpy as np

__all__ = ["inspect_material", "inspect_file", "lobe_energies"]

_CHANNEL = {"r": 0, "g": 1, "b": 2, "a": 3}


def _fallback(conn, default):
    """(value, how) standing in for a connected input."""
    fb = conn.node.inputs.get("fallback")
    if fb is None or hasattr(fb, "node") or isinstance(fb, str):
        return default, "default"
    arr = np.atleast_1d(np.asarray(fb, dtype=np.float64))
    if isinstance(default, tuple):
        rgb = arr[:3] if arr.size >= 3 else np.repeat(arr[0], 3)
        return tuple(float(x) for x in rgb), f"fallback of {conn.node_path}"
    k = _CHANNEL.get(conn.output_name, 0)
    return float(arr[min(k, arr.size - 1)]), f"fallback of {conn.node_path}"
    return default, "default"


def _constant_graph(graph):
    """A copy of ``graph`` with every connection replaced by its fallback, and what was replaced."""
    import copy

    from usdsmits.usd.material import LAYER_INPUTS, SURFACE_INPUTS, Connection

    g = copy.copy(graph)
    g.layers = [copy.copy(rec) for rec in graph.layers]
    g.surface = dict(graph.surface)
    replaced = []
    for k, rec in enumerate(g.layers):
        rec.inputs = dict(rec.inputs)
        for name, value in rec.inputs.items():
            if isinstance(value, Connection):
                default = LAYER_INPUTS[name][2]
                if name in ("normal", "diffuse_normal"):
                    new, how = default, "default"
                else:
                    new, how = _fallback(value, default)
                    new = _clip(name, new)
                rec.inputs[name] = new
                replaced.append({"layer": k, "input": name, "value": _plain(new), "from": how})
        if isinstance(rec.presence, Connection):
            new, how = _fallback(rec.presence, 1.0)
            rec.presence = min(max(float(new), 0.0), 1.0)
            replaced.append({"layer": k, "input": "presence", "value": rec.presence, "from": how})
    for name, value in g.surface.items():
        if isinstance(value, Connection):
            new, how = _fallback(value, SURFACE_INPUTS[name][2])
            g.surface[name] = new
            replaced.append({"layer": None, "input": name, "value": _plain(new), "from": how})
    return g, replaced


def _clip(name, value):
    from usdsmits.model.params import spec

    try:
        s = spec(name)
    except KeyError:
        return value
    lo = -np.inf if s.low is None else s.low
    hi = np.inf if s.high is None else s.high
    arr = np.clip(np.asarray(value, dtype=np.float64), lo, hi)
    return tuple(float(x) for x in arr) if arr.ndim else float(arr)


def _plain(v):
    from usdsmits.usd.material import _jsonable

    return _jsonable(v)


def lobe_energies(stack):
    """[(lobe name, energy, rgb)] of the collapsed stack, each lobe alone at normal incidence of its face."""
    import warnings

    from usdsmits import LOBE_NAMES, LobeSet, albedo
    from usdsmits.model import constants as K

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lobes = stack.collapse(dtype=np.float64)
    out = []
    for lobe_id in sorted(lobes.lobes):
        one = LobeSet({lobe_id: lobes.lobes[lobe_id]}, lobes.face_normal, dtype=np.float64)
        wo = (0.0, 0.0, 1.0) if lobe_id < 10 else (0.0, 0.0, -1.0)
        refl, trans = albedo(one, wo, samples=1024)
        rgb = (refl + trans)[0]
        out.append((LOBE_NAMES[lobe_id], float(K.luminance(rgb[None, :])[0]), tuple(float(x) for x in rgb)))
    return out


def _describe(value):
    from usdsmits.usd.material import Asset, Connection

    if isinstance(value, Connection):
        d = {"connection": value.source, "id": value.node_id}
        f = value.node.inputs.get("file")
        if isinstance(f, Asset):
            d["file"] = f.path
        return d
    return {"value": _plain(value)}


def _is_default(name, value, table):
    from usdsmits.usd.material import Connection, _same

    return not isinstance(value, Connection) and _same(value, table[name][2])


def inspect_material(prim) -> dict:
    from usdsmits.usd.material import LAYER_INPUTS, SURFACE_INPUTS, Connection, read_material

    graph = read_material(prim)
    layers = []
    for k, rec in enumerate(graph.layers):
        inputs = {}
        for name, value in rec.inputs.items():
            entry = _describe(value)
            entry["usd"] = f"inputs:{LAYER_INPUTS[name][0]}"
            entry["default"] = _is_default(name, value, LAYER_INPUTS)
            inputs[name] = entry
        layers.append({"index": k, "path": rec.path or graph.surface_path, "kind": "base" if k == 0 else "layer",
                       "mode": rec.mode, "presence": _describe(rec.presence), "inputs": inputs})
    surface = {}
    for name, value in graph.surface.items():
        entry = _describe(value)
        entry["usd"] = f"inputs:{SURFACE_INPUTS[name][0]}"
        entry["default"] = _is_default(name, value, SURFACE_INPUTS)
        surface[name] = entry
    const, replaced = _constant_graph(graph)
    lobes = [{"lobe": n, "energy": e, "rgb": list(rgb)} for n, e, rgb in lobe_energies(const.to_stack())]
    return {"path": graph.path, "file": graph.file, "surface_shader": graph.surface_path, "layers": layers,
            "surface": surface, "fallbacks": replaced, "lobes": lobes,
            "patterns": [{"path": n.path, "id": n.id} for n in graph.pattern_nodes()],
            "constant": not any(isinstance(v, Connection) for _, _, v in graph.connections())}


def inspect_file(path, material=None) -> dict:
    from usdsmits.errors import SmitsError
    from usdsmits.usd.material import smits_materials
    from usdsmits.usd.validate import open_stage

    stage = open_stage(path)
    if material:
        prim = stage.GetPrimAtPath(material)
        if not prim:
            raise SmitsError(f"{path}: <{material}>: no such prim")
        prims = [prim]
    else:
        prims = smits_materials(stage)
    return {"file": str(path), "materials": [inspect_material(p) for p in prims]}
