"""A small evaluator of MaterialX node graphs: constants fold, textures stay symbolic (DESIGN §6).

Values met while evaluating an input are one of

- a constant: ``numpy`` float64 array (shape ``()`` for float/integer, ``(k,)`` for colorN/vectorN),
  or a ``str`` / ``bool`` for string, filename and boolean inputs;
- :class:`Affine`: ``scale · source[channels] + bias`` of one symbolic source, a :class:`TexSource`
  (an ``image`` / ``tiledimage`` node) or a :class:`UVSource` (``texcoord`` / ``geompropvalue``);
- :class:`NormalMapValue`: a ``normalmap`` node over an image;
- :class:`Opaque`: what the evaluator cannot express (procedural graphs, non-linear functions of a
  texture); it keeps the names of the nodes involved so a caller can report them as dropped.

Nodes evaluated natively (the documented set, :data:`ARITHMETIC`): ``constant``, ``dot``,
``convert``, ``extract``, ``combine2/3/4``, ``multiply``, ``add``, ``subtract``, ``divide``,
``mix``, ``invert``, ``clamp``, ``power``, ``min``, ``max``, ``absval``, ``sqrt``, ``floor``,
``ceil``, ``dotproduct``, ``normalize``, ``magnitude``, ``ifgreater``, ``ifgreatereq``,
``ifequal``, ``rotate2d`` (angle 0 only on symbolic inputs); all of them on constants, the linear
ones (``dot``, ``convert``, ``extract``, ``multiply``/``divide`` by a constant, ``add``,
``subtract``, ``mix`` with one symbolic side or a symbolic mix amount between constants, ``invert``)
also on :class:`Affine` values. Texture nodes: ``image``, ``tiledimage`` (uvtiling/uvoffset and
the realworld sizes folded into the UV transform), ``normalmap``; UV sources ``texcoord`` and
``geompropvalue`` (vector2). Any other node whose nodedef is implemented by a nodegraph
(``place2d``, the translation graphs, ...) is expanded through that graph; anything else is
:class:`Opaque`. A node without a nodedef in the document or the MaterialX libraries raises
:class:`~usdsmits.errors.SmitsError` naming the file and the node; so does a cycle.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["TexSource", "UVSource", "Affine", "NormalMapValue", "Opaque", "Evaluator", "ARITHMETIC",
           "to_python", "WIDTH"]

#: Number of float components per MaterialX type.
WIDTH = {"float": 1, "integer": 1, "boolean": 1, "color3": 3, "color4": 4, "vector2": 2, "vector3": 3,
         "vector4": 4, "color2": 2}
ARITHMETIC = ("constant", "dot", "convert", "extract", "combine2", "combine3", "combine4", "multiply", "add",
              "subtract", "divide", "mix", "invert", "clamp", "power", "min", "max", "absval", "sqrt", "floor",
              "ceil", "dotproduct", "normalize", "magnitude", "ifgreater", "ifgreatereq", "ifequal", "rotate2d")
_CHANNELS = "rgba"
# metres per unit, for the realworld sizes of tiledimage (MaterialX's distance unit names)
_METERS = {"nanometer": 1e-9, "micron": 1e-6, "millimeter": 1e-3, "centimeter": 1e-2, "inch": 0.0254,
           "foot": 0.3048, "yard": 0.9144, "meter": 1.0, "kilometer": 1e3, "mile": 1609.344}


@dataclasses.dataclass(frozen=True)
class TexSource:
    """One image lookup: everything about the image node except what the graph does to its output."""

    node: str                       # node path in the document
    file: str                       # resolved path (absolute when the document has a location)
    authored: str                   # the file value as written
    exists: bool
    type: str                       # MaterialX type of the image node (color3, float, vector3, color4)
    colorspace: str                 # active color space of the file input ('' when none)
    texcoord: Any = 0               # uv set: int index (texcoord node, UV0 default) or geomprop name
    uv_scale: tuple = (1.0, 1.0)    # uv' = uv · uv_scale + uv_offset
    uv_offset: tuple = (0.0, 0.0)
    uaddressmode: str = "periodic"
    vaddressmode: str = "periodic"
    filtertype: str = "linear"
    default: Any = None             # the image node's default (value where the file cannot be read)


@dataclasses.dataclass(frozen=True)
class UVSource:
    set: Any                        # int texcoord index or geomprop name
    node: str = ""


@dataclasses.dataclass(frozen=True)
class Affine:
    """``scale · source[channels] + bias`` (per component; width = len(channels))."""

    source: Any
    channels: str
    scale: tuple
    bias: tuple

    @property
    def width(self) -> int:
        return len(self.channels)


@dataclasses.dataclass(frozen=True)
class NormalMapValue:
    texture: Affine                 # the image (vector3, usually rgb, scale 1, bias 0)
    scale: Any = 1.0                # normalmap scale (float or (2,))
    node: str = ""


@dataclasses.dataclass(frozen=True)
class Opaque:
    nodes: tuple
    reason: str


def to_python(value):
    """A MaterialX value (Color3, Vector2, float, ...) as float / tuple of floats / str / bool / int."""
    if value is None or isinstance(value, (str, bool)):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return float(value)
    if hasattr(value, "asTuple"):
        return tuple(float(x) for x in value.asTuple())
    if isinstance(value, (list, tuple)):
        return tuple(value)
    return value


def _arr(x):
    return np.asarray(x, dtype=np.float64)


def _num(v):
    return isinstance(v, (np.ndarray, np.generic))


def _widen_const(c, k):
    c = _arr(c)
    if c.ndim == 0:
        return np.full(k, float(c))
    if c.shape[0] == k:
        return c
    if c.shape[0] > k:
        return c[:k]
    raise ValueError("width")


def _widen_aff(a: Affine, k: int) -> Affine:
    if a.width == k:
        return a
    if a.width == 1:
        return Affine(a.source, a.channels * k, a.scale * k, a.bias * k)
    if a.width > k:
        return Affine(a.source, a.channels[:k], a.scale[:k], a.bias[:k])
    raise ValueError("width")


def _aff(source, channels, scale, bias):
    return Affine(source, channels, tuple(float(x) for x in np.atleast_1d(scale)),
                  tuple(float(x) for x in np.atleast_1d(bias)))


def _lin(a: Affine, mul, add, k):
    """mul · a + add for constant mul/add (broadcast to width k)."""
    a = _widen_aff(a, k)
    m = _widen_const(mul, k)
    d = _widen_const(add, k)
    return _aff(a.source, a.channels, m * _arr(a.scale), m * _arr(a.bias) + d)


def _sum(a: Affine, b: Affine, k, sign=1.0):
    a, b = _widen_aff(a, k), _widen_aff(b, k)
    if a.source != b.source or a.channels != b.channels:
        return None
    return _aff(a.source, a.channels, _arr(a.scale) + sign * _arr(b.scale), _arr(a.bias) + sign * _arr(b.bias))


class Evaluator:
    """Evaluates inputs of one document (which must have the MaterialX libraries as data library).

    ``file`` names the document in error messages; ``base_dir`` anchors relative texture paths;
    ``missing_textures`` is ``"error"`` (raise SmitsError naming the file, node and texture) or
    ``"keep"`` (``TexSource.exists`` is False).
    """

    def __init__(self, doc, file: str, base_dir: str, missing_textures: str = "error"):
        if missing_textures not in ("error", "keep"):
            raise SmitsError(f"missing_textures: expected 'error' or 'keep', got {missing_textures!r}")
        self.doc = doc
        self.file = file
        self.base_dir = base_dir
        self.missing = missing_textures
        self._stack: list[str] = []
        self._memo: dict = {}

    # ---------------------------------------------------------------- errors
    def _err(self, node, what):
        path = node.getNamePath() if hasattr(node, "getNamePath") else str(node)
        return SmitsError(f"{self.file}: node {path}: {what}")

    # ---------------------------------------------------------------- inputs
    def input_value(self, inp, scope=None):
        """Evaluated value of a MaterialX Input (or a nodegraph Output) in ``scope``; None when unset."""
        owner = inp.getParent()
        container = owner if inp.getCategory() == "output" else owner.getParent()
        if inp.hasAttribute("interfacename"):
            name = inp.getAttribute("interfacename")
            if scope is not None and name in scope.bindings:
                return scope.bindings[name]()
            if container is not None and container.getCategory() == "nodegraph":
                ginp = container.getInput(name)
                if ginp is not None:
                    return self.input_value(ginp, scope.parent if scope is not None else None)
            raise self._err(owner, f"input {inp.getName()}: interface input {name!r} not found")
        ng_name = inp.getAttribute("nodegraph")
        if ng_name:
            graph = self.doc.getNodeGraph(ng_name)
            if graph is None:
                raise self._err(owner, f"input {inp.getName()}: nodegraph {ng_name!r} not found")
            out_name = inp.getAttribute("output")
            outs = graph.getOutputs()
            out = graph.getOutput(out_name) if out_name else (outs[0] if outs else None)
            if out is None:
                raise self._err(owner, f"input {inp.getName()}: nodegraph {ng_name} has no output {out_name!r}")
            return self.output_value(out, _Scope(graph, {}, scope))
        node_name = inp.getAttribute("nodename")
        if node_name:
            node = container.getChild(node_name) if container is not None else None
            if node is None or node.getCategory() in ("input", "output"):
                raise self._err(owner, f"input {inp.getName()}: node {node_name!r} not found")
            return self.node_value(node, inp.getAttribute("output") or "", scope)
        if inp.getValueString() != "" or (inp.getType() in ("string", "filename") and inp.hasAttribute("value")):
            return self._const(inp)
        return None  # unconnected, no value: the nodedef default applies

    def output_value(self, out, scope):
        if not (out.hasAttribute("interfacename") or out.hasAttribute("nodename") or out.hasAttribute("value")):
            raise self._err(out, "output is not connected")
        return self.input_value(out, scope)

    def _const(self, inp):
        t = inp.getType()
        if t == "filename":
            return inp.getResolvedValueString()
        v = to_python(inp.getValue())
        if t in ("string", "boolean"):
            return v
        if v is None or isinstance(v, str):
            raise self._err(inp.getParent(), f"input {inp.getName()}: cannot read value "
                                             f"{inp.getValueString()!r} as {t}")
        return _arr(v)

    def _in(self, node, name, scope, nd=None):
        """Value of input ``name`` of ``node``, falling back to its nodedef default."""
        inp = node.getInput(name)
        v = self.input_value(inp, scope) if inp is not None else None
        if v is None:
            nd = nd or node.getNodeDef()
            dinp = nd.getActiveInput(name) if nd is not None else None
            if dinp is None:
                return None
            if dinp.hasAttribute("defaultgeomprop"):
                gp = dinp.getAttribute("defaultgeomprop")
                if gp.startswith("UV"):
                    return Affine(UVSource(int(gp[2:] or 0)), "rg", (1.0, 1.0), (0.0, 0.0))
                return Opaque((node.getNamePath(),), f"geometric default {gp} of input {name}")
            if not dinp.hasAttribute("value"):
                return None
            return self._const(dinp)
        return v

    # ---------------------------------------------------------------- nodes
    def node_value(self, node, output: str, scope):
        path = node.getNamePath()
        key = (path, output, id(scope.graph) if scope is not None else 0,
               tuple(sorted(scope.bindings)) if scope is not None else ())
        if key in self._memo and scope is None:
            return self._memo[key]
        if path in self._stack:
            raise self._err(node, "cycle in the node graph (" + " -> ".join(self._stack[self._stack.index(path):]
                                                                          + [path]) + ")")
        nd = node.getNodeDef()
        if nd is None:
            raise self._err(node, f"no nodedef for <{node.getCategory()}> of type {node.getType()} in the "
                                  "document or the MaterialX libraries")
        self._stack.append(path)
        try:
            value = self._node(node, nd, output, scope)
        finally:
            self._stack.pop()
        if scope is None:
            self._memo[key] = value
        return value

    def _opaque_inputs(self, node, vals, reason=None):
        nodes = [node.getNamePath()]
        for v in vals:
            if isinstance(v, Opaque):
                nodes += [n for n in v.nodes if n not in nodes]
        return Opaque(tuple(nodes), reason or f"<{node.getCategory()}> of a procedural input is not evaluated")

    def _node(self, node, nd, output, scope):
        cat = node.getCategory()
        t = node.getType()
        k = WIDTH.get(t, 1)
        if cat in ("image", "tiledimage"):
            return self._image(node, nd, scope)
        if cat == "normalmap":
            v = self._in(node, "in", scope, nd)
            s = self._in(node, "scale", scope, nd)
            if isinstance(v, Affine) and isinstance(v.source, TexSource) and _num(s):
                return NormalMapValue(v, to_python(s.tolist()) if s.ndim else float(s), node.getNamePath())
            return self._opaque_inputs(node, [v, s], "normalmap over something other than an image")
        if cat == "texcoord":
            idx = self._in(node, "index", scope, nd)
            return Affine(UVSource(int(idx) if _num(idx) else 0, node.getNamePath()), "rg", (1.0, 1.0), (0.0, 0.0))
        if cat == "geompropvalue" and t == "vector2":
            gp = self._in(node, "geomprop", scope, nd)
            return Affine(UVSource(str(gp), node.getNamePath()), "rg", (1.0, 1.0), (0.0, 0.0))
        if cat in ARITHMETIC:
            names = [i.getName() for i in nd.getActiveInputs()]
            vals = {n: self._in(node, n, scope, nd) for n in names}
            if any(isinstance(v, (Opaque, NormalMapValue)) for v in vals.values()):
                return self._opaque_inputs(node, list(vals.values()))
            try:
                out = _arith(cat, t, k, vals, node)
            except (ValueError, TypeError, ZeroDivisionError, IndexError):
                out = None
            if isinstance(out, (np.generic, float, int)) and not isinstance(out, bool):
                out = _arr(out)
            if out is None:
                return self._opaque_inputs(node, list(vals.values()),
                                           f"<{cat}> of a texture is not linear, or its inputs do not fold")
            return out
        impl = nd.getImplementation()
        if impl is not None and impl.getCategory() == "nodegraph":
            return self._expand(node, nd, impl, output, scope)
        return Opaque((node.getNamePath(),), f"<{cat}> is not evaluated")

    def _expand(self, node, nd, graph, output, scope):
        bindings = {}
        for dinp in nd.getActiveInputs():
            name = dinp.getName()
            bindings[name] = (lambda n=name: self._in(node, n, scope, nd))
        outs = graph.getOutputs()
        out = graph.getOutput(output) if output else (outs[0] if outs else None)
        if out is None:
            raise self._err(node, f"implementation {graph.getName()} has no output {output!r}")
        value = self.output_value(out, _Scope(graph, _Memo(bindings), scope))
        if isinstance(value, Opaque) and node.getNamePath() not in value.nodes:
            return Opaque((node.getNamePath(),) + value.nodes, value.reason)
        return value

    def _image(self, node, nd, scope):
        finp = node.getInput("file")
        holder = finp
        while holder is not None and holder.hasAttribute("interfacename"):
            name = holder.getAttribute("interfacename")
            graph = holder.getParent().getParent()
            nxt = graph.getInput(name) if graph is not None and graph.getCategory() == "nodegraph" else None
            holder = nxt
        if holder is None or not holder.getValueString():
            return Opaque((node.getNamePath(),), "image without a file")
        authored = holder.getValueString()
        resolved = holder.getResolvedValueString()
        file = self._anchor(resolved)
        exists = os.path.isfile(file)
        if not exists and "<UDIM>" in resolved:
            exists = True  # resolved per tile by the consumer
        if not exists and resolved != authored and os.path.isfile(self._anchor(authored)):
            file, exists = self._anchor(authored), True   # usdMtlx-style: fileprefix ignored
        if not exists and self.missing == "error":
            raise self._err(node, f"texture file {authored!r} not found (looked for {file})")
        cs = holder.getActiveColorSpace() or ""
        uv = self._in(node, "texcoord", scope, nd)
        if isinstance(uv, Opaque):
            return self._opaque_inputs(node, [uv], "image texcoord is procedural")
        if uv is None:
            uv = Affine(UVSource(0), "rg", (1.0, 1.0), (0.0, 0.0))
        if not (isinstance(uv, Affine) and isinstance(uv.source, UVSource) and uv.channels == "rg"):
            return Opaque((node.getNamePath(),), "image texcoord is not a linear function of a uv set")
        uv_scale, uv_offset = _arr(uv.scale), _arr(uv.bias)
        modes = {}
        for name in ("uaddressmode", "vaddressmode", "filtertype"):
            v = self._in(node, name, scope, nd)
            modes[name] = v if isinstance(v, str) else "periodic"
        if node.getCategory() == "tiledimage":
            tiling = self._in(node, "uvtiling", scope, nd)
            offset = self._in(node, "uvoffset", scope, nd)
            sizes = []
            for name in ("realworldimagesize", "realworldtilesize"):
                v = self._in(node, name, scope, nd)
                inp = node.getInput(name)
                unit = inp.getAttribute("unit") if inp is not None else ""
                if _num(v):
                    v = v * _METERS.get(unit, 1.0)
                sizes.append(v)
            if not all(_num(x) for x in (tiling, offset, *sizes)):
                return Opaque((node.getNamePath(),), "tiledimage with procedural tiling")
            ratio = sizes[1] / sizes[0]
            # uv'' = (uv' · tiling − offset) / imagesize · tilesize, uv' = uv · uv_scale + uv_offset
            uv_scale, uv_offset = uv_scale * tiling * ratio, (uv_offset * tiling - offset) * ratio
            modes["uaddressmode"] = modes["vaddressmode"] = "periodic"
        default = self._in(node, "default", scope, nd)
        src = TexSource(node=node.getNamePath(), file=file, authored=authored, exists=exists, type=node.getType(),
                        colorspace=cs, texcoord=uv.source.set, uv_scale=tuple(float(x) for x in uv_scale),
                        uv_offset=tuple(float(x) for x in uv_offset), uaddressmode=modes["uaddressmode"],
                        vaddressmode=modes["vaddressmode"], filtertype=modes["filtertype"],
                        default=to_python(default.tolist()) if _num(default) else default)
        k = WIDTH.get(node.getType(), 3)
        return Affine(src, _CHANNELS[:k], (1.0,) * k, (0.0,) * k)

    def _anchor(self, path):
        if not path or os.path.isabs(path) or "://" in path:
            return path
        return os.path.normpath(os.path.join(self.base_dir, path))


class _Memo(dict):
    """Bindings whose thunks are evaluated once."""

    def __init__(self, thunks):
        super().__init__()
        self._thunks = thunks
        for k in thunks:
            dict.__setitem__(self, k, self._get(k))

    def _get(self, k):
        cache = []

        def f():
            if not cache:
                cache.append(self._thunks[k]())
            return cache[0]
        return f


@dataclasses.dataclass
class _Scope:
    graph: Any
    bindings: dict
    parent: Any = None


# ---------------------------------------------------------------------------------------------- arithmetic


def _arith(cat, t, k, v, node):
    """Fold one arithmetic node; None when it cannot be expressed."""
    syms = [x for x in v.values() if isinstance(x, Affine)]
    if cat == "constant":
        return v.get("value")
    if cat == "dot":
        return v.get("in")
    if cat == "convert":
        x = v["in"]
        if isinstance(x, Affine):
            return _widen_aff(x, k) if x.width in (1, k) or x.width > k else None
        x = _arr(x)
        if x.ndim == 0:
            return np.full(k, float(x)) if k > 1 else x
        if x.shape[0] >= k:
            return x[:k] if k > 1 else x[0]
        if x.shape[0] == 3 and k == 4:
            return np.append(x, 1.0)
        return None
    if cat == "extract":
        x, i = v["in"], int(v["index"])
        if isinstance(x, Affine):
            return Affine(x.source, x.channels[i], (x.scale[i],), (x.bias[i],))
        return _arr(x)[i]
    if cat in ("combine2", "combine3", "combine4"):
        parts = [v[n] for n in ("in1", "in2", "in3", "in4") if n in v]
        if syms:
            return None
        return np.concatenate([np.atleast_1d(_arr(p)) for p in parts])[:k]
    if not syms:
        return _fold(cat, k, v)
    a, b = v.get("in1"), v.get("in2")
    if cat == "multiply":
        if isinstance(a, Affine) and _num(b):
            return _lin(a, b, 0.0, k)
        if isinstance(b, Affine) and _num(a):
            return _lin(b, a, 0.0, k)
        return None
    if cat == "divide":
        if isinstance(a, Affine) and _num(b):
            return _lin(a, 1.0 / _arr(b), 0.0, k)
        return None
    if cat in ("add", "subtract"):
        sign = 1.0 if cat == "add" else -1.0
        if isinstance(a, Affine) and _num(b):
            return _lin(a, 1.0, sign * _arr(b), k)
        if isinstance(b, Affine) and _num(a):
            return _lin(b, sign, a, k)
        return _sum(a, b, k, sign)
    if cat == "invert":
        x, amount = v["in"], v["amount"]
        if isinstance(x, Affine) and _num(amount):
            return _lin(x, -1.0, amount, k)
        return None
    if cat == "mix":
        fg, bg, m = v["fg"], v["bg"], v["mix"]
        if _num(m):
            m = _arr(m)
            parts = []
            for x, w in ((fg, m), (bg, 1.0 - m)):
                parts.append(_lin(x, w, 0.0, k) if isinstance(x, Affine) else _widen_const(_arr(x) * w, k))
            if all(isinstance(p, Affine) for p in parts):
                return _sum(parts[0], parts[1], k)
            aff = [p for p in parts if isinstance(p, Affine)][0]
            const = [p for p in parts if not isinstance(p, Affine)][0]
            return _lin(aff, 1.0, const, k)
        if isinstance(m, Affine) and _num(fg) and _num(bg):
            # bg + (fg − bg) · m
            return _lin(m, _widen_const(fg, k) - _widen_const(bg, k), _widen_const(bg, k), k)
        return None
    if cat == "rotate2d":
        if isinstance(v["in"], Affine) and _num(v["amount"]) and float(v["amount"]) == 0.0:
            return v["in"]
        return None
    return None


def _fold(cat, k, v):
    def g(n):
        return _arr(v[n])
    if cat == "multiply":
        return g("in1") * g("in2")
    if cat == "add":
        return g("in1") + g("in2")
    if cat == "subtract":
        return g("in1") - g("in2")
    if cat == "divide":
        b = g("in2")
        return g("in1") / np.where(b == 0, np.inf, b)
    if cat == "mix":
        m = g("mix")
        return g("bg") * (1.0 - m) + g("fg") * m
    if cat == "invert":
        return g("amount") - g("in")
    if cat == "clamp":
        return np.minimum(np.maximum(g("in"), g("low")), g("high"))
    if cat == "power":
        return np.power(g("in1"), g("in2"))
    if cat == "min":
        return np.minimum(g("in1"), g("in2"))
    if cat == "max":
        return np.maximum(g("in1"), g("in2"))
    if cat == "absval":
        return np.abs(g("in"))
    if cat == "sqrt":
        return np.sqrt(g("in"))
    if cat == "floor":
        return np.floor(g("in"))
    if cat == "ceil":
        return np.ceil(g("in"))
    if cat == "dotproduct":
        return _arr(float(np.dot(g("in1"), g("in2"))))
    if cat == "magnitude":
        return _arr(float(np.linalg.norm(g("in"))))
    if cat == "normalize":
        x = g("in")
        n = np.linalg.norm(x)
        return x / n if n > 0 else x
    if cat in ("ifgreater", "ifgreatereq", "ifequal"):
        a, b = g("value1"), g("value2")
        cond = {"ifgreater": a > b, "ifgreatereq": a >= b, "ifequal": a == b}[cat]
        return g("in1") if bool(np.all(cond)) else g("in2")
    if cat == "rotate2d":
        x, ang = g("in"), np.radians(float(g("amount")))
        c, s = np.cos(ang), np.sin(ang)
        return np.array([c * x[0] - s * x[1], s * x[0] + c * x[1]])
    return None
