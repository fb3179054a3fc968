"""Evaluate a :class:`~usdsmits.usd.material.MaterialGraph` at N shading points into a Stack.

``compile_graph(graph)`` (also ``graph.compile()``) builds each pattern node's
evaluator once (validating its inputs); ``compiled.evaluate(points)``, like
``evaluate_graph(graph, points)`` and ``graph.evaluate(points)``, walks the
pattern network of each connected input once per call (each node is computed
once and shared), turns tangent-space ``normal`` / ``diffuseNormal`` into world
space with the points' tangent frame, validates every evaluated input (NaN or
out-of-range texture values raise :class:`SmitsError` naming the layer and the
input) and returns a :class:`usdsmits.Stack` over the N points; collapse it
with ``stack.collapse(normal=points.normal, tangent=points.tangent)``.

Supported nodes: ``UsdUVTexture`` (through :class:`usdsmits.patterns.UVTexture`,
the vectorized MIP path when ``fast`` is true), ``UsdPrimvarReader_*``
(``varname`` ``st`` falls back to the points' own st and derivatives) and
``UsdTransform2d`` (st and its derivatives). Any other node id raises
SmitsError naming the node.
"""

from __future__ import annotations

import os

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model.params import PARAM_SPECS, SmitsParams
from usdsmits.patterns import PrimvarReader, ShadingPoints, Transform2d, UVTexture
from usdsmits.usd.material import Asset, Connection, MaterialGraph

__all__ = ["evaluate_graph", "compile_graph", "CompiledGraph"]

_COLOR_INPUTS = {spec.name for spec in PARAM_SPECS if spec.kind == "color"} | {"emissive_color"}


class _Evaluator:
    def __init__(self, graph: MaterialGraph, points: ShadingPoints, working_space: str, fast: bool,
                 objects: dict | None = None):
        self.graph = graph
        self.points = points
        self.working_space = working_space
        self.fast = fast
        self.cache: dict[int, dict] = {}
        self.objects = {} if objects is None else objects  # pattern node -> its evaluator object
        self.base_dir = os.path.dirname(os.path.abspath(graph.file)) if graph.file else os.getcwd()

    def build(self, node):
        """The evaluator object of a pattern node (built once, kept in ``objects``)."""
        obj = self.objects.get(id(node))
        if obj is not None:
            return obj
        inputs = {k: self.constant(v) for k, v in node.inputs.items() if not isinstance(v, Connection)}
        ident = node.id
        if ident == "UsdUVTexture":
            path = inputs.get("file", "")
            if path and not os.path.isabs(path):
                resolved = node.inputs.get("file")
                path = resolved.resolved if isinstance(resolved, Asset) and resolved.resolved else \
                    os.path.normpath(os.path.join(self.base_dir, path))
            obj = UVTexture(path, wrapS=inputs.get("wrapS", "useMetadata"), wrapT=inputs.get("wrapT", "useMetadata"),
                            fallback=inputs.get("fallback", (0, 0, 0, 1)), scale=inputs.get("scale", (1, 1, 1, 1)),
                            bias=inputs.get("bias", (0, 0, 0, 0)),
                            sourceColorSpace=inputs.get("sourceColorSpace", "auto"),
                            working_space=self.working_space)
        elif ident.startswith("UsdPrimvarReader_"):
            varname = str(inputs.get("varname", ""))
            obj = PrimvarReader(varname, ident[len("UsdPrimvarReader_"):], inputs.get("fallback"))
        elif ident == "UsdTransform2d":
            obj = Transform2d(rotation=inputs.get("rotation", 0.0), scale=inputs.get("scale", (1.0, 1.0)),
                              translation=inputs.get("translation", (0.0, 0.0)))
        else:
            raise SmitsError(f"{self.where(node)}: cannot evaluate pattern node {ident!r} "
                             "(supported: UsdUVTexture, UsdPrimvarReader_*, UsdTransform2d)")
        self.objects[id(node)] = obj
        return obj

    def where(self, node):
        return f"{self.graph.file or '<graph>'}: <{node.path}>"

    def constant(self, value):
        return value.path if isinstance(value, Asset) else value

    def st_of(self, node):
        """(st, dst_dx, dst_dy) feeding a node's ``st``/``in`` input."""
        src = node.inputs.get("st", node.inputs.get("in"))
        p = self.points
        if isinstance(src, Connection):
            out = self.node(src.node)
            st = np.asarray(out.get(src.output_name, out.get("result")), dtype=np.float64)
            return st, out.get("_dx", p.dst_dx), out.get("_dy", p.dst_dy)
        if src is None:
            return p.st, p.dst_dx, p.dst_dy
        st = np.broadcast_to(np.asarray(src, dtype=np.float64), (p.n, 2))
        return st, np.zeros((p.n, 2)), np.zeros((p.n, 2))

    def node(self, node):
        key = id(node)
        if key in self.cache:
            return self.cache[key]
        self.cache[key] = None  # cycle guard
        ident = node.id
        try:
            obj = self.build(node)
            if ident == "UsdUVTexture":
                st, dx, dy = self.st_of(node)
                p = self.points
                pts = p if (st is p.st and dx is p.dst_dx and dy is p.dst_dy) else p.with_st(st, dx, dy)
                out = obj.outputs(pts, fast=self.fast)
            elif ident.startswith("UsdPrimvarReader_"):
                if obj.varname == "st" and "st" not in self.points.primvars:
                    out = {"result": self.points.st, "_dx": self.points.dst_dx, "_dy": self.points.dst_dy}
                else:
                    out = {"result": obj.evaluate(self.points)}
            else:
                st, dx, dy = self.st_of(node)
                out = {"result": obj.apply(st), "_dx": obj.apply_vectors(dx), "_dy": obj.apply_vectors(dy)}
        except SmitsError as exc:
            message = str(exc)
            if not message.startswith(self.graph.file or "\0"):
                message = f"{self.where(node)}: {message}"
            raise SmitsError(message) from None
        self.cache[key] = out
        return out

    def value(self, value, name, where):
        if not isinstance(value, Connection):
            return self.constant(value)
        if self.cache.get(id(value.node), 0) is None:
            raise SmitsError(f"{where}: cyclic pattern connections at <{value.node_path}>")
        out = self.node(value.node)
        if value.output_name not in out:
            raise SmitsError(f"{where}: <{value.node_path}> has no output {value.output_name!r}")
        v = np.asarray(out[value.output_name], dtype=np.float64)
        if name in _COLOR_INPUTS or name in ("normal", "diffuse_normal"):
            if v.ndim == 1:
                v = np.repeat(v[:, None], 3, axis=1)
            v = v[:, :3]
        elif v.ndim == 2:
            v = v[:, 0]
        return v

    def normal(self, value, where):
        v = self.value(value, "normal", where)
        arr = np.asarray(v, dtype=np.float64)
        if arr.shape == (3,) and np.allclose(arr, (0.0, 0.0, 1.0)):
            return self.points.normal
        arr = np.broadcast_to(arr, (self.points.n, 3))
        if not np.all(np.isfinite(arr)):
            raise SmitsError(f"{where}: NaN in the tangent-space normal")
        return self.points.world_from_tangent(arr)


class CompiledGraph:
    """A material's pattern network prepared once: every node's evaluator object built (and its
    inputs validated); :meth:`evaluate` then runs it over any batch of shading points."""

    def __init__(self, graph: MaterialGraph, working_space: str = "lin_rec709"):
        self.graph = graph
        self.working_space = working_space
        self._objects: dict = {}
        probe = _Evaluator(graph, ShadingPoints(st=np.zeros((1, 2))), working_space, False, self._objects)
        for node in graph.pattern_nodes():
            try:
                probe.build(node)
            except SmitsError as exc:
                message = str(exc)
                raise SmitsError(message if message.startswith(graph.file or "\0")
                                 else f"{probe.where(node)}: {message}") from None

    def evaluate(self, points: ShadingPoints, fast: bool | None = None):
        return evaluate_graph(self.graph, points, self.working_space, fast, _objects=self._objects)


def compile_graph(graph: MaterialGraph, working_space: str = "lin_rec709") -> CompiledGraph:
    """Prepare ``graph`` once for repeated evaluation (:class:`CompiledGraph`)."""
    return CompiledGraph(graph, working_space)


#: How far outside its range a texture-driven input may land and still be clamped back (texture
#: filtering and half-float storage round a hair past 0 and 1); anything further is an error.
RANGE_SLACK = 2e-3


def _snap_to_range(value, spec):
    arr = np.asarray(value, dtype=np.float64)
    if spec.kind == "bool" or not np.all(np.isfinite(arr)):
        return value  # SmitsParams names the field
    lo = -np.inf if spec.low is None else spec.low
    hi = np.inf if spec.high is None else spec.high
    near = (arr >= lo - RANGE_SLACK) & (arr <= hi + RANGE_SLACK)
    return np.where(near, np.clip(arr, lo, hi), arr)


def evaluate_graph(graph: MaterialGraph, points: ShadingPoints, working_space: str = "lin_rec709",
                   fast: bool | None = None, _objects: dict | None = None):
    """The :class:`usdsmits.Stack` of ``graph`` at ``points`` (every connected input evaluated)."""
    from usdsmits.model.layering import Layer, Stack

    if not isinstance(points, ShadingPoints):
        raise SmitsError(f"points: expected ShadingPoints, got {type(points).__name__}")
    ev = _Evaluator(graph, points, working_space, points.n >= 4096 if fast is None else fast, _objects)
    layers = []
    for k, rec in enumerate(graph.layers):
        where = f"{graph.file or '<graph>'}: <{rec.path or graph.surface_path or graph.path}>"
        kwargs = {}
        for spec in PARAM_SPECS:
            raw = rec.inputs.get(spec.name, spec.default)
            value = ev.value(raw, spec.name, where)
            if isinstance(raw, Connection):
                value = _snap_to_range(value, spec)
            kwargs[spec.name] = value
        try:
            params = SmitsParams(**kwargs)
        except SmitsError as exc:
            raise SmitsError(f"{where}: {exc}") from None
        presence = ev.value(rec.presence, "presence", where) if k else 1.0
        if k and np.any(~np.isfinite(np.asarray(presence, dtype=np.float64))):
            raise SmitsError(f"{where}: presence: NaN from the pattern network")
        if k:
            # filtering rounds a mask a hair outside [0, 1]; anything further is an error (Layer checks it)
            presence = np.asarray(presence, dtype=np.float64)
            presence = np.where((presence > -1e-4) & (presence < 1.0 + 1e-4), np.clip(presence, 0.0, 1.0), presence)
        else:
            presence = 1.0
        layers.append(Layer(params, presence=presence, mode=rec.mode,
                            normal=ev.normal(rec.normal, where), diffuse_normal=ev.normal(rec.diffuse_normal, where),
                            tangent=points.tangent))
    surface = {name: ev.value(value, name, f"{graph.file or '<graph>'}: <{graph.surface_path or graph.path}>")
               for name, value in graph.surface.items()}
    try:
        return Stack(layers, **surface)
    except SmitsError as exc:
        raise SmitsError(f"{graph.file or '<graph>'}: <{graph.surface_path or graph.path}>: {exc}") from None

