"""A Smits material as data: read from and written to UsdShade networks (DESIGN §5).

:class:`MaterialGraph` is the layer stack of one Material, bottom to top, with
every input either a constant (Python value) or a :class:`Connection` to a
pattern node (:class:`PatternNode`: UsdUVTexture, UsdPrimvarReader_*,
UsdTransform2d or anything else Sdr knows, recorded generically with its own
inputs, so a pattern evaluator can be plugged in later). ``graph.to_stack()``
gives a :class:`usdsmits.Stack` when every input is constant.

- :func:`read_material` follows ``outputs:smits:surface`` → ``SmitsSurface`` →
  ``inputs:layers`` (ordered multi-connection) → ``SmitsLayer`` shaders;
  unauthored inputs take their Sdr defaults. Bad networks raise
  :class:`NetworkError` (a :class:`~usdsmits.errors.SmitsError`) whose one-line
  message names the file (layer identifier), the prim and the attribute.
- :func:`write_material` authors the network through Sdf (one change block),
  writing only inputs that differ from the Sdr defaults.
- :func:`network_digest` is a stable sha256 of the Smits network's authored
  values and connections (paths relative to the material), the value kept in
  ``smits:conversion:sourceDigest`` by converters.

Connections whose source is a Material/NodeGraph interface input are resolved
to that input's value (or its own connection); NodeGraph outputs are followed
to the shader behind them. The writer puts every node directly under the
Material, so such networks read back flattened.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model.params import PARAM_SPECS, USD_NAMES

__all__ = [
    "MaterialGraph",
    "LayerRecord",
    "PatternNode",
    "Connection",
    "Asset",
    "NetworkError",
    "read_material",
    "write_material",
    "network_digest",
    "smits_materials",
    "SURFACE_ID",
    "LAYER_ID",
    "LAYER_INPUTS",
    "SURFACE_INPUTS",
]

SMITS_CONTEXT = "smits"
SURFACE_ID = "SmitsSurface"
LAYER_ID = "SmitsLayer"
SMITS_IDS = (SURFACE_ID, LAYER_ID)

#: Python name -> (USD input name, Sdf type name, default, low, high) of every layer input.
LAYER_INPUTS: dict[str, tuple[str, str, Any, float | None, float | None]] = {}
for _spec in PARAM_SPECS:
    _type = {"color": "color3f", "float": "float", "bool": "bool"}[_spec.kind]
    LAYER_INPUTS[_spec.name] = (USD_NAMES[_spec.name], _type, _spec.default, _spec.low, _spec.high)
LAYER_INPUTS["normal"] = ("normal", "normal3f", (0.0, 0.0, 1.0), None, None)
LAYER_INPUTS["diffuse_normal"] = ("diffuseNormal", "normal3f", (0.0, 0.0, 1.0), None, None)
#: Layer-only inputs (SmitsLayer).
PRESENCE = ("presence", "float", 1.0, 0.0, 1.0)
MODE = ("mode", "token", "over", None, None)
MODES = ("over", "coat")
#: Surface-only inputs (SmitsSurface), keyed by the Stack keyword.
SURFACE_INPUTS: dict[str, tuple[str, str, Any, float | None, float | None]] = {
    "emissive_color": ("emissiveColor", "color3f", (0.0, 0.0, 0.0), 0.0, math.inf),
    "opacity": ("opacity", "float", 1.0, 0.0, 1.0),
    "opacity_threshold": ("opacityThreshold", "float", 0.0, 0.0, 1.0),
    "displacement": ("displacement", "float", 0.0, None, None),
}
#: Inputs that cannot be driven by a pattern (Sdr connectability interfaceOnly).
INTERFACE_ONLY = ("thin", "mode", "opacityThreshold")


class NetworkError(SmitsError):
    """A bad Smits network. ``str()`` is one line: ``file: <prim>.attribute: what``."""

    def __init__(self, file: str, prim: str, attribute: str | None, what: str):
        self.file, self.prim, self.attribute, self.what = file, prim, attribute or "", what
        where = f"<{prim}>" + (f".{attribute}" if attribute else "")
        super().__init__(f"{file}: {where}: {what}")


@dataclass(frozen=True)
class Asset:
    """An asset-valued constant (texture file): the authored path and where it resolved ('' if not)."""

    path: str
    resolved: str = field(default="", compare=False)


@dataclass(eq=False)
class PatternNode:
    """A pattern shader: its path, shader id, inputs (constants or :class:`Connection`) and outputs.

    ``types`` maps input names to Sdf type names (``"float4"``); ``outputs``
    maps output names to Sdf type names. Missing types are taken from Sdr when
    written.
    """

    path: str
    id: str
    inputs: dict[str, Any] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.path.rstrip("/").rsplit("/", 1)[-1]


@dataclass(eq=False)
class Connection:
    """An input driven by ``output_name`` of the pattern ``node`` (at ``node_path``, id ``node_id``)."""

    node_path: str
    node_id: str
    output_name: str
    node: PatternNode

    @property
    def source(self) -> str:
        return f"{self.node_path}.outputs:{self.output_name}"


Value = Union[Any, Connection]


def _default_layer_inputs():
    return {name: spec[2] for name, spec in LAYER_INPUTS.items()}


@dataclass(eq=False)
class LayerRecord:
    """One layer: ``inputs`` maps every :data:`LAYER_INPUTS` name (PARAM_SPECS names plus
    ``normal`` / ``diffuse_normal``, tangent space) to a constant or a :class:`Connection`."""

    inputs: dict[str, Value] = field(default_factory=_default_layer_inputs)
    presence: Value = 1.0
    mode: str = "over"
    path: str = ""

    @property
    def normal(self):
        return self.inputs.get("normal", (0.0, 0.0, 1.0))

    @property
    def diffuse_normal(self):
        return self.inputs.get("diffuse_normal", (0.0, 0.0, 1.0))

    @property
    def name(self) -> str:
        return self.path.rstrip("/").rsplit("/", 1)[-1] if self.path else ""


@dataclass(eq=False)
class MaterialGraph:
    """The Smits stack of one Material, as data.

    ``layers[0]`` is the base layer (the ``SmitsSurface`` shader's layer
    inputs), then the ``SmitsLayer`` shaders bottom to top. ``surface`` holds
    the surface-only inputs keyed by the :class:`usdsmits.Stack` keywords
    (``emissive_color``, ``opacity``, ``opacity_threshold``, ``displacement``).
    Equality compares :meth:`to_dict` (paths relative to the material).
    """

    layers: list[LayerRecord]
    surface: dict[str, Value] = field(default_factory=lambda: {k: v[2] for k, v in SURFACE_INPUTS.items()})
    path: str = ""
    file: str = ""
    surface_path: str = ""

    # -- queries -------------------------------------------------------------------
    def connections(self):
        """Every connected input: (layer index or None for the surface, input name, Connection)."""
        out = []
        for k, layer in enumerate(self.layers):
            for name, value in layer.inputs.items():
                if isinstance(value, Connection):
                    out.append((k, name, value))
            if isinstance(layer.presence, Connection):
                out.append((k, "presence", layer.presence))
        for name, value in self.surface.items():
            if isinstance(value, Connection):
                out.append((None, name, value))
        return out

    def pattern_nodes(self) -> list[PatternNode]:
        """Every pattern node, upstream first (each once)."""
        seen: dict[int, PatternNode] = {}
        order: list[PatternNode] = []

        def visit(node, stack=()):
            if id(node) in seen:
                return
            if id(node) in stack:
                raise SmitsError(f"<{node.path}>: cyclic pattern connections")
            for value in node.inputs.values():
                if isinstance(value, Connection):
                    visit(value.node, stack + (id(node),))
            seen[id(node)] = node
            order.append(node)

        for _, _, conn in self.connections():
            visit(conn.node)
        return order

    def is_constant(self) -> bool:
        return not self.connections()

    def compile(self, working_space="lin_rec709"):
        """Prepare the pattern network once (:class:`usdsmits.usd.evaluate.CompiledGraph`)."""
        from usdsmits.usd.evaluate import compile_graph

        return compile_graph(self, working_space)

    def evaluate(self, points, working_space="lin_rec709", fast=None):
        """The :class:`usdsmits.Stack` at N shading points (:func:`usdsmits.usd.evaluate.evaluate_graph`)."""
        from usdsmits.usd.evaluate import evaluate_graph

        return evaluate_graph(self, points, working_space, fast)

    def to_stack(self):
        """A :class:`usdsmits.Stack` of the constant inputs (SmitsError naming the first connected input)."""
        from usdsmits.model.layering import Layer, Stack
        from usdsmits.model.params import SmitsParams

        first = self.connections()
        if first:
            k, name, conn = first[0]
            where = "surface" if k is None else f"layers[{k}]"
            usd = (SURFACE_INPUTS[name][0] if k is None else
                   ("presence" if name == "presence" else LAYER_INPUTS[name][0]))
            raise SmitsError(f"{where}.{name} (inputs:{usd}) is connected to {conn.source} ({conn.node_id}); "
                             "evaluate the patterns first")
        layers = []
        for k, rec in enumerate(self.layers):
            kwargs = {spec.name: rec.inputs.get(spec.name, spec.default) for spec in PARAM_SPECS}
            try:
                params = SmitsParams(**kwargs)
            except SmitsError as exc:
                raise SmitsError(f"layers[{k}].{exc}") from None
            normal = _world_normal(rec.normal)
            dnormal = _world_normal(rec.diffuse_normal)
            layers.append(Layer(params, presence=rec.presence if k else 1.0, mode=rec.mode,
                                normal=normal, diffuse_normal=dnormal))
        return Stack(layers, **{k: v for k, v in self.surface.items()})

    # -- comparison / serialization -------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-able description (node paths relative to the material)."""
        base = self.path.rstrip("/")

        def rel(path):
            if base and (path == base or path.startswith(base + "/")):
                return path[len(base) + 1:] or "."
            return path.rstrip("/").rsplit("/", 1)[-1]  # the writer puts nodes under the material

        nodes: dict[str, dict] = {}

        def val(v):
            if isinstance(v, Connection):
                node_dict(v.node)
                return {"connect": f"{rel(v.node_path)}.outputs:{v.output_name}", "id": v.node_id}
            return _jsonable(v)

        def node_dict(node):
            key = rel(node.path)
            if key in nodes:
                return
            nodes[key] = None  # cycle guard
            nodes[key] = {"id": node.id, "inputs": {k: val(v) for k, v in sorted(node.inputs.items())}}

        layers = []
        for k, rec in enumerate(self.layers):
            layers.append({"name": (rel(rec.path) if rec.path else "") if k else "", "mode": rec.mode,
                           "presence": val(rec.presence),
                           "inputs": {k: val(v) for k, v in rec.inputs.items()}})
        surface = {k: val(v) for k, v in self.surface.items()}
        return {"layers": layers, "surface": surface, "nodes": dict(sorted(nodes.items()))}

    def __eq__(self, other):
        if not isinstance(other, MaterialGraph):
            return NotImplemented
        return _rounded(self.to_dict()) == _rounded(other.to_dict())

    __hash__ = None


def _world_normal(n):
    """Tangent-space (0,0,1) is the stack normal: None; other constants are used as given
    (in the default frame, tangent space and world space coincide)."""
    v = np.asarray(n, dtype=np.float64)
    if v.shape == (3,) and np.allclose(v, (0.0, 0.0, 1.0)):
        return None
    return v


def _jsonable(v):
    if isinstance(v, Asset):
        return {"asset": v.path}
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, str):
        return v
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "__len__"):
        return [_jsonable(x) for x in v]
    return v


def _rounded(obj):
    if isinstance(obj, float):
        return float(f"{obj:.6g}")
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    return obj


# --------------------------------------------------------------------------------------
# reading


def _file_of(prim) -> str:
    """Identifier of the layer holding the strongest spec of ``prim`` (the root layer otherwise)."""
    stack = prim.GetPrimStack()
    if stack:
        layer = stack[0].layer
        return layer.realPath or layer.identifier
    root = prim.GetStage().GetRootLayer()
    return root.realPath or root.identifier


def _py_value(value, type_name: str):
    """A USD value as a plain Python value (floats rounded to float32 precision)."""
    from pxr import Sdf

    if value is None:
        return None
    if isinstance(value, Sdf.AssetPath):
        return Asset(value.path, value.resolvedPath or "")
    if type_name == "bool":
        return bool(value)
    if isinstance(value, bool):
        return value
    if isinstance(value, float):
        return value if type_name.startswith("double") or type_name[-1:] == "d" else float(f"{value:.7g}")
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        return str(value)
    try:
        items = list(value)
    except TypeError:
        return value
    return tuple(_py_value(x, type_name) for x in items)


_DEFAULTS_CACHE: dict = {}


class _Reader:
    def __init__(self, material_prim):
        from pxr import Sdr

        self.material = material_prim
        self.file = _file_of(material_prim)
        self.registry = Sdr.Registry()
        self.nodes: dict[str, PatternNode] = {}
        self.visiting: list[str] = []

    def error(self, prim, attribute, what):
        path = str(prim.GetPath()) if hasattr(prim, "GetPath") else str(prim)
        file = _file_of(prim) if hasattr(prim, "GetPrimStack") else self.file
        return NetworkError(file, path, attribute, what)

    # -- connections -----------------------------------------------------------
    def _sources(self, attr):
        """The (prim, kind, name) sources of an attribute: kind 'output' or 'input'."""
        from pxr import UsdShade

        paths = attr.GetConnections()
        out = []
        for path in paths:
            prim = attr.GetStage().GetPrimAtPath(path.GetPrimPath())
            name = path.name
            if not prim:
                raise self.error(attr.GetPrim(), attr.GetName(), f"connected to {path}, which does not exist")
            if name.startswith("outputs:"):
                out.append((prim, "output", name[len("outputs:"):]))
            elif name.startswith("inputs:"):
                out.append((prim, "input", name[len("inputs:"):]))
            else:
                raise self.error(attr.GetPrim(), attr.GetName(), f"connected to {path}, not a shading attribute")
        del UsdShade
        return out

    def _shader_id(self, prim) -> str:
        from pxr import UsdShade

        return str(UsdShade.Shader(prim).GetShaderId() or "")

    def value_of(self, prim, name, type_name, default, check=None):
        """Constant or Connection of ``inputs:name`` on a Smits shader."""
        attr = prim.GetAttribute(f"inputs:{name}")
        if not attr:
            return default
        self._check_type(attr, type_name)
        if attr.HasAuthoredConnections() and attr.GetConnections():
            return self._follow(attr, interface_only=name in INTERFACE_ONLY, check=check, type_name=type_name)
        if not attr.HasAuthoredValue():
            return default
        value = _py_value(attr.Get(), type_name)
        if check is not None:
            check(attr, value)
        return value

    def _check_type(self, attr, type_name):
        from pxr import Sdf

        expected = Sdf.ValueTypeNames.Find(type_name)
        got = attr.GetTypeName()
        if got.type != expected.type:
            raise self.error(attr.GetPrim(), attr.GetName(), f"expected a {type_name} input, got {got}")

    def _follow(self, attr, interface_only=False, check=None, type_name=""):
        sources = self._sources(attr)
        if len(sources) > 1:
            raise self.error(attr.GetPrim(), attr.GetName(),
                             f"{len(sources)} connections; only inputs:layers takes several")
        prim, kind, name = sources[0]
        from pxr import UsdShade

        if kind == "input":
            # an interface input of a Material / NodeGraph: its value, or where it is connected
            iattr = prim.GetAttribute(f"inputs:{name}")
            key = str(iattr.GetPath())
            if key in self.visiting:
                raise self.error(attr.GetPrim(), attr.GetName(), f"cyclic connection through {key}")
            self.visiting.append(key)
            try:
                if iattr.HasAuthoredConnections() and iattr.GetConnections():
                    return self._follow(iattr, interface_only, check, type_name)
                if type_name:
                    self._check_type(iattr, type_name)
                value = _py_value(iattr.Get(), str(iattr.GetTypeName()))
                if check is not None:
                    check(iattr, value)
                return value
            finally:
                self.visiting.pop()
        if prim.IsA(UsdShade.NodeGraph) and not prim.IsA(UsdShade.Shader):
            out = UsdShade.NodeGraph(prim).GetOutput(name)
            producers = [a for a in out.GetValueProducingAttributes(shaderOutputsOnly=True)] if out else []
            if not producers:
                raise self.error(attr.GetPrim(), attr.GetName(), f"connected to {prim.GetPath()}.outputs:{name}, "
                                 "which no shader drives")
            prim = producers[0].GetPrim()
            name = producers[0].GetBaseName()
        if not prim.IsA(UsdShade.Shader):
            raise self.error(attr.GetPrim(), attr.GetName(), f"connected to {prim.GetPath()}, not a Shader")
        if interface_only:
            raise self.error(attr.GetPrim(), attr.GetName(), "cannot be connected to a shader (interfaceOnly)")
        shader_id = self._shader_id(prim)
        if shader_id in SMITS_IDS:
            raise self.error(attr.GetPrim(), attr.GetName(),
                             f"connected to the {shader_id} shader {prim.GetPath()}, not a pattern")
        node = self._pattern(prim)
        if name not in node.outputs:
            raise self.error(attr.GetPrim(), attr.GetName(),
                             f"connected to {prim.GetPath()}.outputs:{name}, which {shader_id} does not have")
        return Connection(str(prim.GetPath()), shader_id, name, node)

    def _pattern(self, prim) -> PatternNode:
        path = str(prim.GetPath())
        if path in self.visiting:
            raise self.error(prim, None, "cyclic connections (" + " -> ".join(self.visiting[self.visiting.index(path):]
                                                                              + [path]) + ")")
        if path in self.nodes:
            return self.nodes[path]
        shader_id = self._shader_id(prim)
        sdr_node = self.registry.GetShaderNodeByIdentifier(shader_id) if shader_id else None
        if sdr_node is None:
            raise self.error(prim, "info:id", f"unknown shader id {shader_id!r} in the smits network")
        self.visiting.append(path)
        try:
            node = PatternNode(path, shader_id)
            for name in sdr_node.GetShaderOutputNames():
                node.outputs[str(name)] = _sdr_type(sdr_node.GetShaderOutput(name))
            for attr in prim.GetAttributes():
                full = attr.GetName()
                if full.startswith("outputs:"):
                    node.outputs.setdefault(full[len("outputs:"):], str(attr.GetTypeName()))
            for attr in sorted(prim.GetAttributes(), key=lambda a: a.GetName()):
                full = attr.GetName()
                if not full.startswith("inputs:"):
                    continue
                name = full[len("inputs:"):]
                node.types[name] = str(attr.GetTypeName())
                if attr.HasAuthoredConnections() and attr.GetConnections():
                    node.inputs[name] = self._follow(attr)
                elif attr.HasAuthoredValue():
                    value = _py_value(attr.Get(), str(attr.GetTypeName()))
                    if isinstance(value, Asset) and not value.resolved and value.path:
                        value = Asset(value.path, "")
                    node.inputs[name] = value
            self.nodes[path] = node
            return node
        finally:
            self.visiting.pop()

    # -- Smits shaders --------------------------------------------------------
    def _range_check(self, spec):
        usd_name, type_name, default, low, high = spec

        def check(attr, value):
            if type_name in ("token", "bool", "string"):
                return
            # plain floats and tuples first (most inputs): numpy only when something is off
            vals = value if isinstance(value, (tuple, list)) else (value,)
            try:
                fine = all(math.isfinite(float(v)) and (low is None or float(v) >= low)
                           and (high is None or not math.isfinite(high) or float(v) <= high) for v in vals)
            except (TypeError, ValueError):
                fine = False
            if fine and type_name != "normal3f":
                return
            arr = np.asarray(value, dtype=np.float64)
            if not np.all(np.isfinite(arr)):
                what = "NaN" if np.any(np.isnan(arr)) else "an infinite value"
                raise self.error(attr.GetPrim(), attr.GetName(), f"{what} is not allowed")
            if low is not None and np.any(arr < low):
                raise self.error(attr.GetPrim(), attr.GetName(),
                                 f"{_fmt(value)} is below the minimum {low:g}")
            if high is not None and math.isfinite(high) and np.any(arr > high):
                raise self.error(attr.GetPrim(), attr.GetName(),
                                 f"{_fmt(value)} is above the maximum {high:g}")
            if type_name == "normal3f" and float(np.linalg.norm(arr)) < 1e-12:
                raise self.error(attr.GetPrim(), attr.GetName(), "zero-length normal")
        return check

    def _defaults(self, shader_id):
        # the Smits nodes' Sdr defaults do not change within a process: read them once per id
        cached = _DEFAULTS_CACHE.get(shader_id)
        if cached is not None:
            return dict(cached)
        node = self.registry.GetShaderNodeByIdentifierAndType(shader_id, SMITS_CONTEXT)
        out = {}
        if node is None:
            return out
        for name in node.GetShaderInputNames():
            prop = node.GetShaderInput(name)
            out[str(name)] = _py_value(prop.GetDefaultValue(), _sdr_type(prop))
        _DEFAULTS_CACHE[shader_id] = dict(out)
        return out

    def read_layer_inputs(self, prim, defaults) -> dict:
        # an input with nothing authored (no value, no connection) takes its default, as value_of would
        # give it: asking the prim once for its authored names skips the attribute queries of the ~25
        # inputs a layer usually leaves alone (a third of reading 1,000 materials)
        authored = set(prim.GetAuthoredPropertyNames())
        inputs = {}
        for key, spec in LAYER_INPUTS.items():
            usd_name, type_name, default = spec[0], spec[1], spec[2]
            default = defaults.get(usd_name, default)
            if f"inputs:{usd_name}" not in authored:
                inputs[key] = default
                continue
            inputs[key] = self.value_of(prim, usd_name, type_name, default, self._range_check(spec))
        return inputs

    def _mode(self, prim, defaults):
        def check(attr, value):
            if value not in MODES:
                raise self.error(attr.GetPrim(), attr.GetName(),
                                 f"unknown mode {value!r} (expected {' or '.join(MODES)})")
        return self.value_of(prim, "mode", "token", defaults.get("mode", "over"), check)

    def read(self) -> MaterialGraph:
        from pxr import UsdShade

        mat = self.material
        if not mat or not mat.IsA(UsdShade.Material):
            raise NetworkError(self.file, str(mat.GetPath()) if mat else "?", None, "not a Material")
        terminal = mat.GetAttribute(f"outputs:{SMITS_CONTEXT}:surface")
        if not terminal or not terminal.GetConnections():
            raise self.error(mat, f"outputs:{SMITS_CONTEXT}:surface", "missing or not connected")
        sources = self._sources(terminal)
        prim, kind, name = sources[0]
        if kind == "output" and prim.IsA(UsdShade.NodeGraph) and not prim.IsA(UsdShade.Shader):
            producers = UsdShade.NodeGraph(prim).GetOutput(name).GetValueProducingAttributes(shaderOutputsOnly=True)
            if not producers:
                raise self.error(mat, terminal.GetName(), f"connected to {prim.GetPath()}, which no shader drives")
            prim = producers[0].GetPrim()
        if len(sources) != 1 or not prim.IsA(UsdShade.Shader):
            raise self.error(mat, terminal.GetName(), f"must connect to one {SURFACE_ID} shader")
        surface_id = self._shader_id(prim)
        if surface_id != SURFACE_ID:
            what = "an unknown shader id" if self.registry.GetShaderNodeByIdentifier(surface_id) is None else "a"
            raise self.error(mat, terminal.GetName(),
                             f"connected to {prim.GetPath()} ({what} {surface_id!r}), not a {SURFACE_ID}")
        surface_prim = prim
        defaults = self._defaults(SURFACE_ID)
        base = LayerRecord(self.read_layer_inputs(surface_prim, defaults), 1.0, "over", str(surface_prim.GetPath()))
        surface = {}
        for key, spec in SURFACE_INPUTS.items():
            surface[key] = self.value_of(surface_prim, spec[0], spec[1], defaults.get(spec[0], spec[2]),
                                         self._range_check(spec))
        layers = [base]
        layers_attr = surface_prim.GetAttribute("inputs:layers")
        if layers_attr and layers_attr.GetConnections():
            layer_defaults = self._defaults(LAYER_ID)
            seen = set()
            for prim, kind, name in self._sources(layers_attr):
                shader_id = self._shader_id(prim) if prim.IsA(UsdShade.Shader) else prim.GetTypeName()
                if kind != "output" or not prim.IsA(UsdShade.Shader) or shader_id != LAYER_ID:
                    raise self.error(surface_prim, "inputs:layers",
                                     f"connected to {prim.GetPath()} ({shader_id or 'no id'}), not a {LAYER_ID}")
                if name != "layer":
                    raise self.error(surface_prim, "inputs:layers",
                                     f"connected to {prim.GetPath()}.outputs:{name}, not outputs:layer")
                path = str(prim.GetPath())
                if path in seen:
                    raise self.error(surface_prim, "inputs:layers", f"{path} is connected twice")
                seen.add(path)
                rec = LayerRecord(self.read_layer_inputs(prim, layer_defaults), path=path)
                rec.presence = self.value_of(prim, "presence", "float", layer_defaults.get("presence", 1.0),
                                             self._range_check(PRESENCE))
                rec.mode = self._mode(prim, layer_defaults)
                layers.append(rec)
        return MaterialGraph(layers, surface, str(mat.GetPath()), self.file, str(surface_prim.GetPath()))


def _sdr_type(prop) -> str:
    t = prop.GetTypeAsSdfType()
    t = t.GetSdfType() if hasattr(t, "GetSdfType") else t[0] if isinstance(t, tuple) else t
    return str(t)


def _fmt(value) -> str:
    if isinstance(value, (tuple, list)):
        return "(" + ", ".join(f"{float(x):g}" for x in value) + ")"
    return f"{float(value):g}"


def read_material(material_prim) -> MaterialGraph:
    """The :class:`MaterialGraph` of a Material prim's ``outputs:smits:surface`` network.

    Raises :class:`NetworkError` (a SmitsError, one line naming file, prim and
    attribute) for cyclic connections, ``inputs:layers`` wired to anything but
    SmitsLayer outputs, wrong input types, unknown modes, NaN or out-of-range
    values, interfaceOnly inputs driven by shaders and unknown shader ids.
    """
    return _Reader(material_prim).read()


def smits_materials(stage):
    """Material prims of ``stage`` that have an ``outputs:smits:surface`` terminal."""
    from pxr import Usd, UsdShade

    out = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdShade.Material) and prim.GetAttribute(f"outputs:{SMITS_CONTEXT}:surface"):
            out.append(prim)
    return out


# --------------------------------------------------------------------------------------
# writing


def _asset_for_layer(value: "Asset", layer) -> str:
    """The path to author for ``value`` in ``layer``: a relative authored path is re-anchored to the
    layer's folder when the asset resolved to a file and the layer is on disk (so it resolves
    wherever the layer is written); absolute paths stay as written."""
    import os

    from usdsmits.output_layer import relative_asset

    real = getattr(layer, "realPath", "") if layer is not None else ""
    if not value.resolved or not real or "://" in value.path:
        return value.path
    authored = value.path.split("[", 1)[0]
    if os.path.isabs(authored) or not os.path.isabs(value.resolved.split("[", 1)[0]):
        return value.path
    rel = relative_asset(value.resolved, os.path.dirname(real))
    if os.path.normpath(authored) == os.path.normpath(rel.split("[", 1)[0]):
        return value.path  # already resolves from this layer's folder: keep it as written
    return rel


def _sdf_value(value, type_name: str, layer=None):
    from pxr import Gf, Sdf

    if isinstance(value, Asset):
        return Sdf.AssetPath(_asset_for_layer(value, layer))
    t = Sdf.ValueTypeNames.Find(type_name)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        cls = type(t.defaultValue)
        return cls(*[float(x) for x in value]) if cls not in (type(None),) else tuple(value)
    if type_name in ("float", "double", "half"):
        return float(value)
    if type_name == "bool":
        return bool(value)
    if type_name == "int":
        return int(value)
    del Gf
    return value


def _guess_type(value) -> str:
    if isinstance(value, Asset):
        return "asset"
    if isinstance(value, (bool, np.bool_)):
        return "bool"
    if isinstance(value, (int, np.integer)):
        return "int"
    if isinstance(value, (float, np.floating)):
        return "float"
    if isinstance(value, str):
        return "token"
    n = len(value)
    return {2: "float2", 3: "float3", 4: "float4"}.get(n, "float[]")


def _same(a, b) -> bool:
    if isinstance(a, Connection) or isinstance(b, Connection):
        return False
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    # plain Python for numbers and short tuples (this runs per authored input): |a − b| ≤ 1e-7
    # elementwise with equal shapes, as the numpy path below
    ta = a if isinstance(a, (tuple, list)) else ((a,) if isinstance(a, (int, float, np.number)) else None)
    tb = b if isinstance(b, (tuple, list)) else ((b,) if isinstance(b, (int, float, np.number)) else None)
    if ta is not None and tb is not None and all(isinstance(x, (int, float, np.number)) for x in (*ta, *tb)):
        if len(ta) != len(tb) or (isinstance(a, (tuple, list)) != isinstance(b, (tuple, list))):
            return False
        return all(float(x) == float(y) or abs(float(x) - float(y)) <= 1e-7 for x, y in zip(ta, tb))
    try:
        return bool(np.allclose(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64),
                                rtol=0, atol=1e-7)) and np.shape(a) == np.shape(b)
    except (TypeError, ValueError):
        return a == b


def write_material(stage, path, graph: MaterialGraph):
    """Author ``graph`` as a Smits network at ``path`` on the stage's edit target (through Sdf).

    Layout: ``<path>`` Material with ``outputs:smits:surface`` → ``<path>/SmitsSurface``
    (base layer + surface-only inputs, ``inputs:layers`` connected bottom to top to
    ``<path>/<layer name>.outputs:layer``), pattern nodes as Shaders ``<path>/<node name>``.
    Only inputs that differ from the Sdr defaults are written. Returns the UsdShade.Material.
    """
    from pxr import Sdf, Sdr, UsdShade

    path = Sdf.Path(str(path))
    layer = stage.GetEditTarget().GetLayer()
    registry = Sdr.Registry()
    V = Sdf.ValueTypeNames
    surface_defaults = _Reader.__new__(_Reader)
    surface_defaults.registry = registry
    sdefs = _Reader._defaults(surface_defaults, SURFACE_ID)
    ldefs = _Reader._defaults(surface_defaults, LAYER_ID)

    used_names = {"SmitsSurface"}
    node_paths: dict[int, Sdf.Path] = {}

    def unique(name):
        base, k = name, 1
        while name in used_names:
            k += 1
            name = f"{base}_{k}"
        used_names.add(name)
        return name

    layer_names = []
    for k, rec in enumerate(graph.layers[1:], start=1):
        layer_names.append(unique(rec.name if rec.name and rec.name != "SmitsSurface" else f"Layer{k}"))
    nodes = graph.pattern_nodes()
    for node in nodes:
        node_paths[id(node)] = path.AppendChild(unique(Sdf.Path.IsValidIdentifier(node.name) and node.name
                                                       or "Node"))

    def shader(prim_path, shader_id):
        spec = Sdf.CreatePrimInLayer(layer, prim_path)
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "Shader"
        attr = Sdf.AttributeSpec(spec, "info:id", V.Token, Sdf.VariabilityUniform)
        attr.default = shader_id
        return spec

    def put(spec, name, type_name, value, default=None):
        if isinstance(value, Connection):
            attr = Sdf.AttributeSpec(spec, f"inputs:{name}", V.Find(type_name))
            src = node_paths[id(value.node)].AppendProperty(f"outputs:{value.output_name}")
            attr.connectionPathList.explicitItems = [src]
            return
        if default is not None and _same(value, default):
            return
        attr = Sdf.AttributeSpec(spec, f"inputs:{name}", V.Find(type_name))
        attr.default = _sdf_value(value, type_name, layer)

    missing = [p for p in path.GetParentPath().GetPrefixes()
               if not (stage.GetPrimAtPath(p) and stage.GetPrimAtPath(p).IsDefined())]
    with Sdf.ChangeBlock():
        for p in missing:  # undefined ancestors would hide the material from traversals
            pspec = Sdf.CreatePrimInLayer(layer, p)
            if pspec.specifier != Sdf.SpecifierDef:
                pspec.specifier = Sdf.SpecifierDef
            if not pspec.typeName:
                pspec.typeName = "Scope"
        mspec = Sdf.CreatePrimInLayer(layer, path)
        mspec.specifier = Sdf.SpecifierDef
        mspec.typeName = "Material"
        surface_path = path.AppendChild("SmitsSurface")
        term = Sdf.AttributeSpec(mspec, f"outputs:{SMITS_CONTEXT}:surface", V.Token)
        term.connectionPathList.explicitItems = [surface_path.AppendProperty("outputs:surface")]
        disp = graph.surface.get("displacement", 0.0)
        if isinstance(disp, Connection) or not _same(disp, 0.0):
            dterm = Sdf.AttributeSpec(mspec, f"outputs:{SMITS_CONTEXT}:displacement", V.Token)
            dterm.connectionPathList.explicitItems = [surface_path.AppendProperty("outputs:displacement")]

        # pattern nodes
        for node in nodes:
            spec = shader(node_paths[id(node)], node.id)
            sdr_node = registry.GetShaderNodeByIdentifier(node.id)
            for name, value in sorted(node.inputs.items()):
                type_name = node.types.get(name)
                if type_name is None and sdr_node is not None and sdr_node.GetShaderInput(name) is not None:
                    type_name = _sdr_type(sdr_node.GetShaderInput(name))
                if type_name is None:
                    type_name = _guess_type(value)
                put(spec, name, type_name, value)
            outputs = dict(node.outputs)
            if not outputs and sdr_node is not None:
                outputs = {str(n): _sdr_type(sdr_node.GetShaderOutput(n)) for n in sdr_node.GetShaderOutputNames()}
            for name, type_name in sorted(outputs.items()):
                Sdf.AttributeSpec(spec, f"outputs:{name}", V.Find(type_name) or V.Token)

        def put_layer(spec, rec, defs):
            for key, (usd_name, type_name, default, _lo, _hi) in LAYER_INPUTS.items():
                put(spec, usd_name, type_name, rec.inputs.get(key, default), defs.get(usd_name, default))

        sspec = shader(surface_path, SURFACE_ID)
        put_layer(sspec, graph.layers[0], sdefs)
        for key, (usd_name, type_name, default, _lo, _hi) in SURFACE_INPUTS.items():
            put(sspec, usd_name, type_name, graph.surface.get(key, default), sdefs.get(usd_name, default))
        Sdf.AttributeSpec(sspec, "outputs:surface", V.Token)
        Sdf.AttributeSpec(sspec, "outputs:displacement", V.Token)
        layer_outputs = []
        for rec, name in zip(graph.layers[1:], layer_names):
            lpath = path.AppendChild(name)
            lspec = shader(lpath, LAYER_ID)
            put_layer(lspec, rec, ldefs)
            put(lspec, "presence", "float", rec.presence, ldefs.get("presence", 1.0))
            put(lspec, "mode", "token", rec.mode, ldefs.get("mode", "over"))
            Sdf.AttributeSpec(lspec, "outputs:layer", V.Token)
            layer_outputs.append(lpath.AppendProperty("outputs:layer"))
        if layer_outputs:
            lattr = Sdf.AttributeSpec(sspec, "inputs:layers", V.Token)
            lattr.connectionPathList.explicitItems = layer_outputs
    return UsdShade.Material(stage.GetPrimAtPath(path))


# --------------------------------------------------------------------------------------
# digest


def _digest_value(value) -> str:
    from pxr import Sdf

    if isinstance(value, Sdf.AssetPath):
        return "@" + value.path + "@"
    if isinstance(value, float):
        return f"{value:.9g}"
    if isinstance(value, (bool, int, str)):
        return repr(value)
    try:
        return "(" + ",".join(_digest_value(float(x) if not isinstance(x, (str, bool)) else x) for x in value) + ")"
    except TypeError:
        return repr(value)


def network_digest(material, context: str = SMITS_CONTEXT) -> str:
    """sha256 hex of the network of ``material`` (UsdShade.Material or prim) in ``context``.

    ``context`` is a render context: ``smits`` (default), ``mtlx``, or ``universal`` / ``""``
    (the plain ``outputs:surface`` network). Covers every prim reached from
    ``outputs:<context>:surface`` / ``outputs:<context>:displacement`` through connections: its shader id and, per authored ``inputs:*`` attribute (sorted), the
    type, value and connection targets. Paths are written relative to the material, so moving
    or renaming the material does not change the digest; anything else authored on the
    network does.
    """
    from pxr import Sdf

    prim = material.GetPrim() if hasattr(material, "GetPrim") else material
    stage = prim.GetStage()
    base = prim.GetPath()

    def rel(p):
        p = Sdf.Path(p)
        return str(p.MakeRelativePath(base)) if p.HasPrefix(base) else str(p)

    h = hashlib.sha256()
    todo = []
    prefix = "outputs:" if context in ("", "universal") else f"outputs:{context}:"
    for name in (f"{prefix}surface", f"{prefix}displacement"):
        attr = prim.GetAttribute(name)
        if attr:
            targets = list(attr.GetConnections())
            h.update(f"{name}->{','.join(rel(t) for t in targets)}\n".encode())
            todo += [t.GetPrimPath() for t in targets]
    done = set()
    lines = []
    while todo:
        p = todo.pop()
        if p in done:
            continue
        done.add(p)
        node = stage.GetPrimAtPath(p)
        if not node:
            lines.append(f"{rel(p)} missing")
            continue
        attr = node.GetAttribute("info:id")
        sid = attr.Get() if attr and attr.HasAuthoredValue() else ""
        parts = [f"{rel(p)} id={sid}"]
        for attr in sorted(node.GetAttributes(), key=lambda a: a.GetName()):
            name = attr.GetName()
            if not name.startswith("inputs:"):
                continue
            conns = list(attr.GetConnections())
            if conns:
                parts.append(f"  {name}:{attr.GetTypeName()}->{','.join(rel(t) for t in conns)}")
                todo += [t.GetPrimPath() for t in conns if t.GetPrimPath() != p]
            if attr.HasAuthoredValue():
                parts.append(f"  {name}:{attr.GetTypeName()}={_digest_value(attr.Get())}")
        lines.append("\n".join(parts))
    for line in sorted(lines):
        h.update(line.encode() + b"\n")
    return h.hexdigest()
