"""UsdPreviewSurface networks in USD: read them into records, evaluate them, author them (DESIGN §5, §6).

Reading (:func:`preview_record_from_material`): the Material's universal-render-context surface
(``UsdShade.Material.ComputeSurfaceSource("")``) must be a ``UsdPreviewSurface`` shader. Every
input of the spec becomes, in a :class:`PreviewRecord`, either a constant (the authored value, the
value of the Material/NodeGraph interface input it is connected to, or the spec default) or a
binding:

- :class:`TextureBinding`: a ``UsdUVTexture`` node (file as authored and resolved by the layer's
  resolver, output channel, scale, bias, wrapS/T, sourceColorSpace, fallback) with its st chain:
  an optional ``UsdTransform2d`` (:class:`Transform2dRecord`) and the ``UsdPrimvarReader_float2``
  varname (interface connections such as ``inputs:frame:stPrimvarName`` resolved);
- :class:`PrimvarBinding`: a ``UsdPrimvarReader_*`` node driving the input directly
  (``displayColor`` → diffuseColor).

Connections are followed with the Smits reader's machinery (:mod:`usdsmits.usd.material`), so
interface inputs, NodeGraph outputs and cycles behave the same and bad networks raise
:class:`~usdsmits.usd.material.NetworkError` (a :class:`~usdsmits.errors.SmitsError`) whose
one-line message is ``file: <prim>.attribute: what``: cycles, a surface shader that is not
UsdPreviewSurface, unknown shader ids, inputs of the wrong kind (non-numeric, wrong width, arrays),
float inputs fed by a 3-channel output, unknown wrap / color-space tokens, st chains other than
[UsdTransform2d →] UsdPrimvarReader_float2, pattern nodes other than the three above.

Missing textures: Storm binds the UsdUVTexture ``fallback`` when a texture cannot be loaded, so the
reader does the same: ``missing="warn"`` (default) keeps the binding (``found`` false), adds a
line to ``record.warnings`` and issues a Python warning; evaluation then returns the fallback
(unscaled, as :class:`usdsmits.patterns.UVTexture` does). ``missing="error"`` raises instead.
Textures inside ``.usdz`` packages resolve to ``pkg.usdz[file]``; they are extracted once to a
cache folder for evaluation. Legacy ``inputs:isSRGB`` is ignored (Storm reads sourceColorSpace).
An unconnected, unauthored UsdUVTexture ``st`` (Mini Car Kit) reads the shading points' own st,
the convention of :mod:`usdsmits.usd.evaluate`.

Constants are not range-checked when read (Storm uses what is authored); :func:`constant_params`
and :func:`evaluate_params` validate them through :class:`PreviewSurfaceParams`.

Dropped for the Smits mapping: ``displacement`` and ``occlusion`` are read (so networks round-trip)
and listed in ``record.dropped`` when they differ from the defaults; ``opacityThreshold`` is kept.

Evaluating: :func:`evaluate_inputs` (every input as arrays over :class:`usdsmits.patterns.ShadingPoints`,
through the pattern evaluator of Smits graphs, ``usdsmits.usd.evaluate._Evaluator``) and :func:`evaluate_params`
(:class:`PreviewSurfaceParams` per point); :func:`constant_params` for all-constant records.

To Smits: :func:`preview_to_graph` builds a :class:`~usdsmits.usd.material.MaterialGraph` from a
record and a mapping PreviewSurfaceParams → Smits inputs; inputs that depend affinely on one
texture keep it as a UsdUVTexture with folded scale/bias. :func:`smits_graph_from_material`.

Writing: :func:`author_preview_network` authors the universal network through Sdf (one change
block; only non-default inputs), with asset paths relative to the output layer
(:func:`relative_asset_path`).

Public: :class:`PreviewRecord`, :class:`TextureBinding`, :class:`PrimvarBinding`,
:class:`Transform2dRecord`, :data:`PREVIEW_INPUTS`, :func:`preview_record_from_material`,
:func:`preview_materials`, :func:`constant_params`, :func:`evaluate_inputs`,
:func:`evaluate_params`, :func:`preview_to_graph`, :func:`smits_graph_from_material`,
:func:`author_preview_network`, :func:`relative_asset_path`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.usd.material import (
    LAYER_INPUTS,
    SURFACE_INPUTS,
    Asset,
    Connection,
    LayerRecord,
    MaterialGraph,
    NetworkError,
    PatternNode,
    _file_of,
    _Reader,
    _rounded,
)

from .preview_surface import PreviewSurfaceParams

__all__ = [
    "PREVIEW_ID",
    "PREVIEW_INPUTS",
    "PreviewRecord",
    "TextureBinding",
    "PrimvarBinding",
    "Transform2dRecord",
    "preview_record_from_material",
    "preview_materials",
    "constant_params",
    "evaluate_inputs",
    "evaluate_params",
    "preview_to_graph",
    "smits_graph_from_material",
    "author_preview_network",
    "relative_asset_path",
]

PREVIEW_ID = "UsdPreviewSurface"
TEXTURE_ID = "UsdUVTexture"
TRANSFORM_ID = "UsdTransform2d"
ST_READER_ID = "UsdPrimvarReader_float2"

#: USD input name -> (record key, kind, Sdf type of the spec, spec default). Kinds: "color" (3),
#: "vector" (normal, 3), "float", "int" (useSpecularWorkflow), "token" (opacityMode).
PREVIEW_INPUTS: dict[str, tuple[str, str, str, Any]] = {
    "diffuseColor": ("diffuse_color", "color", "color3f", (0.18, 0.18, 0.18)),
    "emissiveColor": ("emissive_color", "color", "color3f", (0.0, 0.0, 0.0)),
    "useSpecularWorkflow": ("use_specular_workflow", "int", "int", 0),
    "specularColor": ("specular_color", "color", "color3f", (0.0, 0.0, 0.0)),
    "metallic": ("metallic", "float", "float", 0.0),
    "roughness": ("roughness", "float", "float", 0.5),
    "clearcoat": ("clearcoat", "float", "float", 0.0),
    "clearcoatRoughness": ("clearcoat_roughness", "float", "float", 0.01),
    "opacity": ("opacity", "float", "float", 1.0),
    "opacityThreshold": ("opacity_threshold", "float", "float", 0.0),
    "ior": ("ior", "float", "float", 1.5),
    "normal": ("normal", "vector", "normal3f", (0.0, 0.0, 1.0)),
    "displacement": ("displacement", "float", "float", 0.0),
    "occlusion": ("occlusion", "float", "float", 1.0),
    "opacityMode": ("opacity_mode", "token", "token", "transparent"),
}
_BY_KEY = {v[0]: (usd, *v[1:]) for usd, v in PREVIEW_INPUTS.items()}
#: Record keys that are not PreviewSurfaceParams fields (geometry).
GEOMETRY_KEYS = ("normal", "displacement")
#: Inputs that cannot be driven by a pattern.
_CONSTANT_ONLY = ("use_specular_workflow", "opacity_mode")
#: Inputs the Smits mapping drops (reported when not at their defaults).
DROPPED_KEYS = ("displacement", "occlusion")

WRAP_MODES = ("black", "clamp", "repeat", "mirror", "useMetadata")
COLOR_SPACES = ("raw", "sRGB", "auto")
TEXTURE_OUTPUTS = {"r": "float", "g": "float", "b": "float", "a": "float", "rgb": "float3"}
_TEXTURE_DEFAULTS = {"scale": (1.0, 1.0, 1.0, 1.0), "bias": (0.0, 0.0, 0.0, 0.0),
                     "fallback": (0.0, 0.0, 0.0, 1.0), "wrapS": "useMetadata", "wrapT": "useMetadata",
                     "sourceColorSpace": "auto"}
#: The usual 8-bit normal-map decoding (scale (2,2,2,1), bias (-1,-1,-1,0)).
NORMAL_MAP_SCALE = (2.0, 2.0, 2.0, 1.0)
NORMAL_MAP_BIAS = (-1.0, -1.0, -1.0, 0.0)


# --------------------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Transform2dRecord:
    """``UsdTransform2d``: st' = rotate(scale · st) + translation (rotation in degrees)."""

    rotation: float = 0.0
    scale: tuple = (1.0, 1.0)
    translation: tuple = (0.0, 0.0)

    def is_identity(self) -> bool:
        return self.rotation == 0.0 and tuple(self.scale) == (1.0, 1.0) and tuple(self.translation) == (0.0, 0.0)


@dataclass(frozen=True)
class TextureBinding:
    """A ``UsdUVTexture`` driving one input through ``output`` (``r g b a rgb``).

    ``file`` is the asset path as authored, ``resolved`` the real path ('' when not found; a
    ``<UDIM>`` pattern anchored to its layer; ``pkg.usdz[file]`` inside packages), ``found``
    whether the texture exists. ``varname`` is the st primvar (``None``: st is not connected;
    then ``st`` is the authored constant st, or ``None`` for the shading points' own st);
    ``st_fallback`` is the reader's fallback. Equality compares the texture by :attr:`texture`
    (the resolved path when known, so networks authored in different folders compare equal)
    and every setting, not the node paths.
    """

    file: str = field(compare=False)
    output: str = "rgb"
    scale: tuple = (1.0, 1.0, 1.0, 1.0)
    bias: tuple = (0.0, 0.0, 0.0, 0.0)
    wrap_s: str = "useMetadata"
    wrap_t: str = "useMetadata"
    source_color_space: str = "auto"
    fallback: tuple = (0.0, 0.0, 0.0, 1.0)
    varname: str | None = "st"
    st: tuple | None = None
    st_fallback: tuple = (0.0, 0.0)
    transform: Transform2dRecord | None = None
    resolved: str = field(default="", compare=False)
    found: bool = field(default=True, compare=False)
    node_path: str = field(default="", compare=False)
    reader_path: str = field(default="", compare=False)
    transform_path: str = field(default="", compare=False)

    @property
    def texture(self) -> str:
        """What equality compares for the file: the normalized resolved path, else the authored one."""
        return os.path.normpath(self.resolved) if self.resolved else self.file

    def __eq__(self, other):
        if not isinstance(other, TextureBinding):
            return NotImplemented
        return self.texture == other.texture and all(
            getattr(self, f.name) == getattr(other, f.name) for f in dataclasses.fields(self) if f.compare)

    def __hash__(self):
        return hash(tuple(getattr(self, f.name) for f in dataclasses.fields(self) if f.compare))

    def replace(self, **changes) -> "TextureBinding":
        return dataclasses.replace(self, **changes)

    @classmethod
    def normal_map(cls, file, **kw) -> "TextureBinding":
        """A tangent-space normal map with the usual 8-bit decoding (raw, scale 2, bias −1)."""
        kw.setdefault("scale", NORMAL_MAP_SCALE)
        kw.setdefault("bias", NORMAL_MAP_BIAS)
        kw.setdefault("source_color_space", "raw")
        return cls(os.fspath(file), "rgb", **kw)


@dataclass(frozen=True)
class PrimvarBinding:
    """A ``UsdPrimvarReader_<type>`` driving one input directly (e.g. displayColor)."""

    varname: str
    type: str = "float3"
    fallback: Any = None
    node_path: str = field(default="", compare=False)


_Binding = (TextureBinding, PrimvarBinding)


def default_inputs() -> dict:
    """Every record key with the spec default."""
    return {v[0]: v[3] for v in PREVIEW_INPUTS.values()}


@dataclass(eq=False)
class PreviewRecord:
    """The UsdPreviewSurface network of one Material.

    ``inputs`` maps every record key (:class:`PreviewSurfaceParams` field names plus ``normal``
    and ``displacement``) to a constant or a binding; ``authored`` the keys authored on the
    shader (value or connection); ``warnings`` what the reader noticed (missing textures);
    ``dropped`` the non-default inputs the Smits mapping drops. Equality compares
    :meth:`to_dict` (values rounded to 6 digits, paths left out).
    """

    inputs: dict = field(default_factory=default_inputs)
    path: str = ""
    file: str = ""
    shader_path: str = ""
    authored: frozenset = frozenset()
    warnings: list = field(default_factory=list)
    dropped: list = field(default_factory=list)

    def bindings(self) -> dict:
        return {k: v for k, v in self.inputs.items() if isinstance(v, _Binding)}

    def textures(self) -> dict:
        return {k: v for k, v in self.inputs.items() if isinstance(v, TextureBinding)}

    def is_constant(self) -> bool:
        return not self.bindings()

    def to_dict(self) -> dict:
        out = {}
        for key, value in self.inputs.items():
            if isinstance(value, _Binding):
                d = {"kind": type(value).__name__}
                if isinstance(value, TextureBinding):
                    d["texture"] = value.texture
                for f in dataclasses.fields(value):
                    if f.compare:
                        v = getattr(value, f.name)
                        d[f.name] = dataclasses.asdict(v) if isinstance(v, Transform2dRecord) else v
                out[key] = _plain(d)
            else:
                out[key] = _plain(value)
        return out

    def __eq__(self, other):
        if not isinstance(other, PreviewRecord):
            return NotImplemented
        return _rounded(self.to_dict()) == _rounded(other.to_dict())

    __hash__ = None


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


# --------------------------------------------------------------------------------------- reading


class _PreviewReader(_Reader):
    """The Smits reader's connection following, with preview-network wording."""

    def _pattern(self, prim):
        shader_id = self._shader_id(prim)
        if not shader_id or self.registry.GetShaderNodeByIdentifier(shader_id) is None:
            raise self.error(prim, "info:id", f"unknown shader id {shader_id!r} in the UsdPreviewSurface network")
        return super()._pattern(prim)


def _type_class(type_name) -> tuple[str, int]:
    """('real' | 'int' | 'bool' | 'text' | 'asset' | 'other', width) of an Sdf value type."""
    from pxr import Sdf

    tn = type_name if isinstance(type_name, Sdf.ValueTypeName) else Sdf.ValueTypeNames.Find(str(type_name))
    if not tn or tn.isArray:
        return "other", 0
    name = str(tn.scalarType)
    if name in ("token", "string"):
        return "text", 1
    if name == "asset":
        return "asset", 1
    if name == "bool":
        return "bool", 1
    if name in ("int", "uint", "int64", "uint64", "uchar"):
        return "int", 1
    m = re.fullmatch(r"(float|double|half)([234]?)", name)
    if m:
        return "real", int(m.group(2) or 1)
    m = re.fullmatch(r"(color|normal|vector|point|texCoord)([234])([fdh])", name)
    if m:
        return "real", int(m.group(2))
    return "other", 0


def _kind_ok(kind: str, type_name) -> bool:
    cls, width = _type_class(type_name)
    if kind in ("color", "vector"):
        return cls == "real" and width == 3
    if kind == "float":
        return cls in ("real", "int") and width == 1
    if kind == "int":
        return cls in ("int", "bool") and width == 1
    if kind == "token":
        return cls == "text"
    return False


def _as_tuple(value, n, what, reader, prim, attr):
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise reader.error(prim, attr, f"{what}: expected {n} numbers, got {value!r}") from None
    if arr.size != n:
        raise reader.error(prim, attr, f"{what}: expected {n} number{'s' if n > 1 else ''}, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise reader.error(prim, attr, f"{'NaN' if np.any(np.isnan(arr)) else 'an infinite value'} is not allowed")
    return tuple(float(x) for x in arr)


def _check_constant(reader, prim, attr_name, key, kind, value):
    """A constant of input ``key`` as a plain Python value (tuple / float / int / str)."""
    if kind in ("color", "vector"):
        out = _as_tuple(value, 3, key, reader, prim, attr_name)
        if kind == "vector" and math.sqrt(sum(x * x for x in out)) < 1e-12:
            raise reader.error(prim, attr_name, "zero-length normal")
        return out
    if kind == "float":
        out = _as_tuple(value, 1, key, reader, prim, attr_name)[0]
        return out
    if kind == "int":
        if isinstance(value, (bool, np.bool_)):
            return int(value)
        if not isinstance(value, (int, np.integer)) or int(value) not in (0, 1):
            raise reader.error(prim, attr_name, f"expected 0 or 1, got {value!r}")
        return int(value)
    if kind == "token":
        if value not in ("transparent", "presence"):
            raise reader.error(prim, attr_name, f"expected 'transparent' or 'presence', got {value!r}")
        return str(value)
    raise AssertionError(kind)


def _stage_prim(reader, path):
    return reader.material.GetStage().GetPrimAtPath(path)


def _resolve_asset(reader, node, asset: Asset):
    """(resolved, found) of a UsdUVTexture file asset."""
    from pxr import Sdf

    path, resolved = asset.path, asset.resolved
    if not path:
        return "", False
    if not resolved and "<UDIM>" in path:
        prim = _stage_prim(reader, node.path)
        attr = prim.GetAttribute("inputs:file") if prim else None
        stack = attr.GetPropertyStack() if attr else []
        layer = stack[0].layer if stack else reader.material.GetStage().GetRootLayer()
        anchored = Sdf.ComputeAssetPathRelativeToLayer(layer, path)
        from usdsmits.patterns.texture import _udim_tiles

        return anchored, bool(_udim_tiles(anchored))
    if not resolved:
        return "", False
    if _package_parts(resolved) is not None:
        return resolved, True  # Ar resolved it inside the package
    return resolved, os.path.isfile(resolved)


def _package_parts(path):
    m = re.fullmatch(r"(.+?\.usdz)\[(.+)\]", path or "")
    return (m.group(1), m.group(2)) if m else None


def _real_texture_path(resolved: str) -> str:
    """A path OpenImageIO can read: package members are extracted once to a cache folder."""
    parts = _package_parts(resolved)
    if parts is None:
        return resolved
    from pxr import Ar

    digest = hashlib.sha256(resolved.encode()).hexdigest()[:16]
    folder = os.path.join(tempfile.gettempdir(), "usdsmits-usdz", digest)
    target = os.path.join(folder, os.path.basename(parts[1].replace("]", "").replace("[", "_")))
    if os.path.isfile(target):
        return target
    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved))
    if asset is None:
        return ""
    os.makedirs(folder, exist_ok=True)
    tmp = target + f".{os.getpid()}.part"
    with open(tmp, "wb") as fh:
        fh.write(bytes(asset.GetBuffer()))
    os.replace(tmp, target)
    return target


def _binding_from_connection(reader, key, kind, conn: Connection, shader_prim, attr_name, missing):
    node = conn.node
    prim = _stage_prim(reader, node.path)
    if node.id == TEXTURE_ID:
        return _texture_binding(reader, key, kind, conn, shader_prim, attr_name, missing)
    if node.id.startswith("UsdPrimvarReader_"):
        ptype = node.id[len("UsdPrimvarReader_"):]
        width = {"float": 1, "float2": 2, "float3": 3, "normal": 3, "vector": 3, "point": 3, "float4": 4}.get(ptype)
        need = 3 if kind in ("color", "vector") else 1
        if width not in (need, 1):
            raise reader.error(shader_prim, attr_name,
                               f"connected to {node.path} ({node.id}), whose result does not fit a {kind} input")
        varname = node.inputs.get("varname", "")
        if isinstance(varname, Connection) or not isinstance(varname, str):
            raise reader.error(prim, "inputs:varname", f"expected a string, got {varname!r}")
        fallback = node.inputs.get("fallback")
        if isinstance(fallback, Connection):
            raise reader.error(prim, "inputs:fallback", "cannot be connected")
        if fallback is not None:
            fallback = _as_tuple(fallback, width, "fallback", reader, prim, "inputs:fallback")
            fallback = fallback[0] if width == 1 else fallback
        return PrimvarBinding(varname, ptype, fallback, node.path)
    raise reader.error(shader_prim, attr_name,
                       f"connected to {node.path} ({node.id}); supported: {TEXTURE_ID}, UsdPrimvarReader_*")


def _texture_binding(reader, key, kind, conn, shader_prim, attr_name, missing):
    node = conn.node
    prim = _stage_prim(reader, node.path)
    out = conn.output_name
    if out not in TEXTURE_OUTPUTS:
        raise reader.error(shader_prim, attr_name, f"connected to {node.path}.outputs:{out}, not one of "
                           f"{', '.join(TEXTURE_OUTPUTS)}")
    if kind == "float" and out == "rgb":
        raise reader.error(shader_prim, attr_name,
                           f"float input connected to the float3 output {node.path}.outputs:rgb")
    values = {}
    for name, default in _TEXTURE_DEFAULTS.items():
        v = node.inputs.get(name, default)
        if isinstance(v, Connection):
            raise reader.error(prim, f"inputs:{name}", f"connected to {v.source}; only constants are supported")
        if v is None:
            v = default
        if isinstance(default, tuple):
            v = _as_tuple(v, 4, name, reader, prim, f"inputs:{name}")
        else:
            allowed = COLOR_SPACES if name == "sourceColorSpace" else WRAP_MODES
            if v not in allowed:
                raise reader.error(prim, f"inputs:{name}",
                                   f"unknown value {v!r} (expected one of {', '.join(allowed)})")
        values[name] = v
    file_value = node.inputs.get("file")
    if isinstance(file_value, Connection):
        raise reader.error(prim, "inputs:file", f"connected to {file_value.source}; expected an asset")
    if file_value is not None and not isinstance(file_value, Asset):
        raise reader.error(prim, "inputs:file", f"expected an asset path, got {file_value!r}")
    asset = file_value or Asset("")
    resolved, found = _resolve_asset(reader, node, asset)
    if not found:
        what = "has no file" if not asset.path else f"texture file {asset.path} not found"
        if missing == "error":
            raise reader.error(prim, "inputs:file", what)
        message = f"{_file_of(prim)}: <{node.path}>.inputs:file: {what}; Storm uses the fallback " \
                  f"{_fmt(values['fallback'])}"
        reader.warnings.append(message)
        warnings.warn(message, stacklevel=4)
    varname, st, st_fallback, transform, reader_path, transform_path = _st_chain(reader, node, prim)
    return TextureBinding(asset.path, out, values["scale"], values["bias"], values["wrapS"], values["wrapT"],
                          values["sourceColorSpace"], values["fallback"], varname, st, st_fallback, transform,
                          resolved, found, node.path, reader_path, transform_path)


def _st_chain(reader, node, prim):
    """(varname, st constant, reader fallback, transform, reader path, transform path) of a texture."""
    src = node.inputs.get("st")
    transform = None
    transform_path = ""
    if src is None:
        return None, None, (0.0, 0.0), None, "", ""
    if not isinstance(src, Connection):
        return None, _as_tuple(src, 2, "st", reader, prim, "inputs:st"), (0.0, 0.0), None, "", ""
    upstream = src.node
    if upstream.id == TRANSFORM_ID:
        tprim = _stage_prim(reader, upstream.path)
        vals = {}
        for name, default, n in (("rotation", 0.0, 1), ("scale", (1.0, 1.0), 2), ("translation", (0.0, 0.0), 2)):
            v = upstream.inputs.get(name, default)
            if isinstance(v, Connection):
                raise reader.error(tprim, f"inputs:{name}", f"connected to {v.source}; only constants are supported")
            t = _as_tuple(default if v is None else v, n, name, reader, tprim, f"inputs:{name}")
            vals[name] = t[0] if n == 1 else t
        transform = Transform2dRecord(vals["rotation"], vals["scale"], vals["translation"])
        transform_path = upstream.path
        inner = upstream.inputs.get("in")
        if inner is None:
            return None, None, (0.0, 0.0), transform, "", transform_path
        if not isinstance(inner, Connection):
            # a constant st through a transform: fold it
            st = _as_tuple(inner, 2, "in", reader, tprim, "inputs:in")
            from usdsmits.patterns import Transform2d

            folded = Transform2d(transform.rotation, transform.scale, transform.translation).apply(np.array([st]))[0]
            return None, (float(folded[0]), float(folded[1])), (0.0, 0.0), None, "", transform_path
        src = inner
        upstream = inner.node
        where = (tprim, "inputs:in")
    else:
        where = (prim, "inputs:st")
    if upstream.id != ST_READER_ID:
        raise reader.error(where[0], where[1], f"connected to {upstream.path} ({upstream.id}); supported st chains: "
                           f"[{TRANSFORM_ID} ->] {ST_READER_ID}")
    rprim = _stage_prim(reader, upstream.path)
    varname = upstream.inputs.get("varname", "")
    if isinstance(varname, Connection) or not isinstance(varname, str):
        raise reader.error(rprim, "inputs:varname", f"expected a string primvar name, got {varname!r}")
    fb = upstream.inputs.get("fallback", (0.0, 0.0))
    if isinstance(fb, Connection):
        raise reader.error(rprim, "inputs:fallback", "cannot be connected")
    fb = _as_tuple(fb, 2, "fallback", reader, rprim, "inputs:fallback")
    return varname, None, fb, transform, upstream.path, transform_path


def _fmt(values):
    return "(" + ", ".join(f"{float(x):g}" for x in values) + ")"


def preview_record_from_material(material_prim, *, missing: str = "warn") -> PreviewRecord | None:
    """The :class:`PreviewRecord` of a Material's universal surface, or ``None`` when the Material
    has no universal ``outputs:surface`` connected to a shader.

    ``missing``: ``"warn"`` (Storm's behaviour: the texture's fallback is used) or ``"error"``.
    Raises :class:`~usdsmits.usd.material.NetworkError` (one line: file, prim, attribute) for
    a surface shader that is not UsdPreviewSurface, cycles, bad input types and unsupported nodes.
    """
    from pxr import UsdShade

    if missing not in ("warn", "error"):
        raise SmitsError(f"missing: expected 'warn' or 'error', got {missing!r}")
    prim = material_prim
    if prim is None or not prim.IsValid():
        raise SmitsError(f"material_prim: expected a valid Usd.Prim, got {prim!r}")
    reader = _PreviewReader(material_prim)
    reader.warnings = []
    if not prim.IsA(UsdShade.Material):
        raise NetworkError(reader.file, str(prim.GetPath()), None,
                           f"not a Material ({prim.GetTypeName() or 'no type'})")
    material = UsdShade.Material(prim)
    terminal = prim.GetAttribute("outputs:surface")
    if not terminal or not terminal.GetConnections():
        return None
    shader, _name, _type = material.ComputeSurfaceSource("")
    if not shader:
        raise reader.error(prim, "outputs:surface",
                           f"connected to {', '.join(str(p) for p in terminal.GetConnections())}, "
                           "which no shader drives (or the connections form a cycle)")
    sprim = shader.GetPrim()
    shader_id = str(shader.GetShaderId() or "")
    if shader_id != PREVIEW_ID:
        known = shader_id and reader.registry.GetShaderNodeByIdentifier(shader_id) is not None
        raise reader.error(sprim, "info:id", f"universal surface shader has {'' if known else 'unknown '}id "
                           f"{shader_id!r}, not {PREVIEW_ID}")
    inputs = default_inputs()
    authored = set()
    for usd_name, (key, kind, _sdf_type, default) in PREVIEW_INPUTS.items():
        attr_name = f"inputs:{usd_name}"
        attr = sprim.GetAttribute(attr_name)
        if not attr:
            continue
        connected = attr.HasAuthoredConnections() and bool(attr.GetConnections())
        if connected:
            value = reader._follow(attr)
            if isinstance(value, Connection):
                if key in _CONSTANT_ONLY:
                    raise reader.error(sprim, attr_name, "cannot be connected to a shader (interfaceOnly)")
                inputs[key] = _binding_from_connection(reader, key, kind, value, sprim, attr_name, missing)
                authored.add(key)
                continue
            if value is None:  # interface input without a value: the spec default
                continue
            src = attr.GetConnections()[0]
            iattr = sprim.GetStage().GetAttributeAtPath(src)
            if iattr and not _kind_ok(kind, iattr.GetTypeName()) and kind != "token":
                raise reader.error(sprim, attr_name, f"connected to {src} of type {iattr.GetTypeName()}, "
                                   f"not a {kind} value")
            inputs[key] = _check_constant(reader, sprim, attr_name, key, kind, value)
            authored.add(key)
            continue
        if not _kind_ok(kind, attr.GetTypeName()):
            sdf_type = PREVIEW_INPUTS[usd_name][2]
            raise reader.error(sprim, attr_name, f"expected {'an' if sdf_type == 'int' else 'a'} {sdf_type} input, "
                               f"got {attr.GetTypeName()}")
        if not attr.HasAuthoredValue():
            continue
        value = attr.Get()
        if kind in ("color", "vector"):
            value = tuple(float(f"{x:.7g}") for x in value)
        elif kind == "float":
            value = float(f"{float(value):.7g}")
        elif kind == "token":
            value = str(value)
        inputs[key] = _check_constant(reader, sprim, attr_name, key, kind, value)
        authored.add(key)
    dropped = [k for k in DROPPED_KEYS if isinstance(inputs[k], _Binding) or not _same(inputs[k], _BY_KEY[k][3])]
    return PreviewRecord(inputs, str(prim.GetPath()), reader.file, str(sprim.GetPath()), frozenset(authored),
                         list(reader.warnings), dropped)


def preview_materials(stage):
    """Material prims of ``stage`` whose universal ``outputs:surface`` is connected."""
    from pxr import Usd, UsdShade

    out = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdShade.Material):
            attr = prim.GetAttribute("outputs:surface")
            if attr and attr.GetConnections():
                out.append(prim)
    return out


def _same(a, b, atol=1e-6) -> bool:
    """Equal constants (numbers within ``atol``, tokens exactly); bindings are never 'the same'."""
    if isinstance(a, _Binding) or isinstance(b, _Binding):
        return False
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    if isinstance(a, np.ndarray):
        a = a.tolist()
    if isinstance(b, np.ndarray):
        b = b.tolist()
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        if not (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple))) or len(a) != len(b):
            return False
        try:
            return all(abs(float(x) - float(y)) <= atol for x, y in zip(a, b))
        except (TypeError, ValueError):
            return False
    try:
        return abs(float(a) - float(b)) <= atol
    except (TypeError, ValueError):
        return False


# --------------------------------------------------------------------------------------- params


def _params_kwargs(values: dict) -> dict:
    return {k: v for k, v in values.items() if k not in GEOMETRY_KEYS}


def constant_params(record: PreviewRecord) -> PreviewSurfaceParams:
    """The :class:`PreviewSurfaceParams` of a record whose BSDF inputs are all constant.

    ``normal`` and ``displacement`` are geometry and not part of the params (see
    ``record.is_constant()`` for a fully constant network). Raises SmitsError naming the
    first textured input.
    """
    for key, value in record.inputs.items():
        if key not in GEOMETRY_KEYS and isinstance(value, _Binding):
            src = value.node_path or getattr(value, "file", "")
            raise SmitsError(f"{record.file}: <{record.shader_path}>.inputs:{_BY_KEY[key][0]}: driven by {src}; "
                             "use evaluate_params() at shading points")
    try:
        return PreviewSurfaceParams(**_params_kwargs(record.inputs))
    except SmitsError as exc:
        raise SmitsError(f"{record.file}: <{record.shader_path}>: {exc}") from None


def _texture_nodes(binding: TextureBinding, base: str, name: str, real_path: str | None = None):
    """(UsdUVTexture PatternNode, output) for a binding; upstream nodes built too."""
    st_node = None
    if binding.varname is not None:
        reader = PatternNode(f"{base}/{name}_st", ST_READER_ID,
                             {"varname": binding.varname, "fallback": tuple(binding.st_fallback)},
                             {"result": "float2"}, {"varname": "string", "fallback": "float2"})
        st_node = Connection(reader.path, reader.id, "result", reader)
    if binding.transform is not None:
        t = binding.transform
        tinputs = {"rotation": float(t.rotation), "scale": tuple(t.scale), "translation": tuple(t.translation)}
        if st_node is not None:
            tinputs["in"] = st_node
        tnode = PatternNode(f"{base}/{name}_transform", TRANSFORM_ID, tinputs, {"result": "float2"},
                            {"in": "float2", "rotation": "float", "scale": "float2", "translation": "float2"})
        st_node = Connection(tnode.path, tnode.id, "result", tnode)
    path = binding.resolved if real_path is None else real_path
    inputs = {"file": Asset(path or binding.file, path or ""), "scale": tuple(binding.scale),
              "bias": tuple(binding.bias), "fallback": tuple(binding.fallback), "wrapS": binding.wrap_s,
              "wrapT": binding.wrap_t, "sourceColorSpace": binding.source_color_space}
    if st_node is not None:
        inputs["st"] = st_node
    elif binding.st is not None:
        inputs["st"] = tuple(binding.st)
    node = PatternNode(f"{base}/{name}", TEXTURE_ID, inputs, dict(TEXTURE_OUTPUTS))
    return node


def _primvar_node(binding: PrimvarBinding, base, name):
    inputs = {"varname": binding.varname}
    if binding.fallback is not None:
        inputs["fallback"] = binding.fallback
    return PatternNode(f"{base}/{name}", f"UsdPrimvarReader_{binding.type}", inputs)


def _evaluation_nodes(record):
    """Pattern nodes of the record's bindings, built once per set of bindings (kept on the record)."""
    signature = tuple(record.bindings().items())
    cached = record.__dict__.get("_eval_nodes")
    if cached is not None and cached[0] == signature:
        return cached[1]
    base = record.path or "/Material"
    out = {}
    for key, b in record.bindings().items():
        if isinstance(b, TextureBinding):
            real = _real_texture_path(b.resolved) if (b.found and b.resolved) else ""
            out[key] = (_texture_nodes(b, base, f"{key}_texture", real), b.output)
        else:
            out[key] = (_primvar_node(b, base, f"{key}_primvar"), "result")
    record.__dict__["_eval_nodes"] = (signature, out)
    return out


def evaluate_inputs(record: PreviewRecord, points, working_space: str = "lin_rec709",
                    fast: bool | None = None) -> dict:
    """Every input of ``record`` at N :class:`~usdsmits.patterns.ShadingPoints`.

    Returns record key → array: colors and ``normal`` (N, 3) (``normal`` in tangent space, as the
    spec defines it), floats (N,), ``use_specular_workflow`` (N,) int, ``opacity_mode`` the token.
    Textures go through the evaluator of :mod:`usdsmits.usd.evaluate` (``fast``: the vectorized
    MIP path; default when N ≥ 4096). Missing textures give their fallback.
    """
    from usdsmits.patterns import ShadingPoints
    from usdsmits.usd.evaluate import _Evaluator

    if not isinstance(points, ShadingPoints):
        raise SmitsError(f"points: expected ShadingPoints, got {type(points).__name__}")
    n = points.n
    ev = _Evaluator(MaterialGraph([], file=record.file), points, working_space,
                    n >= 4096 if fast is None else fast)
    nodes = _evaluation_nodes(record)
    out = {}
    for key, value in record.inputs.items():
        kind = _BY_KEY[key][1]
        if key in nodes:
            node, output = nodes[key]
            try:
                result = ev.node(node)
            except SmitsError as exc:
                raise SmitsError(f"{record.file}: <{record.shader_path}>.inputs:{_BY_KEY[key][0]}: {exc}") from None
            v = np.asarray(result[output], dtype=np.float64)
            if kind in ("color", "vector"):
                v = np.repeat(v[:, None], 3, axis=1) if v.ndim == 1 else v[:, :3]
            elif v.ndim == 2:
                v = v[:, 0]
            out[key] = np.ascontiguousarray(v)
        elif kind in ("color", "vector"):
            out[key] = np.broadcast_to(np.asarray(value, dtype=np.float64), (n, 3))
        elif kind == "token":
            out[key] = value
        elif kind == "int":
            out[key] = np.full(n, int(value), dtype=np.int64)
        else:
            out[key] = np.full(n, float(value))
    return out


#: Spec ranges used by evaluate_params(clip=True): key -> (low, high).
_RANGES = {"diffuse_color": (0.0, math.inf), "emissive_color": (0.0, math.inf),
           "specular_color": (0.0, math.inf), "metallic": (0.0, 1.0), "roughness": (0.0, 1.0),
           "clearcoat": (0.0, 1.0), "clearcoat_roughness": (0.0, 1.0), "opacity": (0.0, 1.0),
           "opacity_threshold": (0.0, 1.0), "ior": (1e-6, math.inf), "occlusion": (0.0, 1.0)}


def evaluate_params(record: PreviewRecord, points, working_space: str = "lin_rec709", fast: bool | None = None,
                    clip: bool = True):
    """(:class:`PreviewSurfaceParams` over the N points, world-space normals (N, 3)).

    ``clip``: texture values outside the spec ranges (a bias below 0, filtering overshoot) are
    clamped, as a GPU would use them, instead of raising. Normals: the tangent-space ``normal``
    turned into world space with the points' frame.
    """
    values = evaluate_inputs(record, points, working_space, fast)
    kwargs = _params_kwargs(values)
    if clip:
        for key, (lo, hi) in _RANGES.items():
            if key in record.bindings():
                kwargs[key] = np.clip(kwargs[key], lo, hi)
    try:
        params = PreviewSurfaceParams(**kwargs)
    except SmitsError as exc:
        raise SmitsError(f"{record.file}: <{record.shader_path}>: {exc}") from None
    normal = values["normal"]
    if "normal" in record.bindings() or not np.allclose(normal[:1], (0.0, 0.0, 1.0)):
        world = points.world_from_tangent(np.array(normal))
    else:
        world = points.normal
    return params, world


# --------------------------------------------------------------------------------------- to Smits

_PROBE_LO, _PROBE_MID, _PROBE_HI = 0.25, 0.5, 0.75


def _channel_count(key):
    return 3 if _BY_KEY[key][1] in ("color", "vector") else 1


def preview_to_graph(record: PreviewRecord, smits_params_from_preview: Callable, *,
                     tolerance: float = 1e-6) -> MaterialGraph:
    """A one-layer Smits :class:`MaterialGraph` from a preview record and a parameter mapping.

    ``smits_params_from_preview(params)`` takes :class:`PreviewSurfaceParams` over N points and
    returns a dict of Smits inputs (keys of :data:`usdsmits.usd.material.LAYER_INPUTS` and of the
    surface-only ``emissive_color`` / ``opacity`` / ``opacity_threshold``), each a scalar, a color
    or an array over the N points. Unreturned inputs keep the Smits defaults.

    Constant records map once. For textured records every output is probed (each textured preview
    channel set to 0.25 / 0.5 / 0.75 in turn, plus a joint point): outputs that do not move are
    constants; an output that moves affinely with a single texture (per channel, or one channel
    broadcast) keeps that texture as a UsdUVTexture with the mapping folded into its scale, bias
    and fallback (same file, st chain, wrap and color space). Anything else (depending on several
    textures, or nonlinearly) needs a per-texel bake, which is not implemented: SmitsError naming
    the input. A textured ``normal`` the mapping does not return is connected directly (both are
    tangent-space normals); ``displacement`` and ``occlusion`` are dropped (``record.dropped``).
    """
    base = record.path or "/Material"
    tex = {k: v for k, v in record.bindings().items() if k not in GEOMETRY_KEYS}
    for key, b in tex.items():
        if not isinstance(b, TextureBinding):
            raise SmitsError(f"{record.file}: <{record.shader_path}>.inputs:{_BY_KEY[key][0]}: driven by the "
                             f"primvar reader {b.node_path}; only textures map to Smits inputs")
    consts = {k: v for k, v in record.inputs.items() if k not in GEOMETRY_KEYS and k not in tex}

    # probe points: 0 = all low; then per (key, channel): hi, mid; then one joint point (all mid)
    probes = [(None, None, None)]
    for key in tex:
        for c in range(_channel_count(key)):
            probes.append((key, c, _PROBE_HI))
            probes.append((key, c, _PROBE_MID))
    probes.append(("*", None, _PROBE_MID))
    n = len(probes)
    kwargs = {}
    for key, value in consts.items():
        kwargs[key] = value
    for key in tex:
        k = _channel_count(key)
        arr = np.full((n, k), _PROBE_LO)
        for i, (pk, pc, pv) in enumerate(probes):
            if pk == key:
                arr[i, pc] = pv
            elif pk == "*":
                arr[i, :] = pv
        kwargs[key] = arr if k == 3 else arr[:, 0]
    try:
        params = PreviewSurfaceParams(**kwargs)
    except SmitsError as exc:
        raise SmitsError(f"{record.file}: <{record.shader_path}>: {exc}") from None
    mapped = smits_params_from_preview(params)
    if not isinstance(mapped, dict):
        raise SmitsError(f"smits_params_from_preview: expected a dict of Smits inputs, got {type(mapped).__name__}")

    layer = LayerRecord(path=f"{base}/SmitsSurface")
    surface = {k: v[2] for k, v in SURFACE_INPUTS.items()}
    nodes: dict = {}
    for name, value in mapped.items():
        if name in LAYER_INPUTS:
            kind = "color" if LAYER_INPUTS[name][1] in ("color3f", "normal3f") else LAYER_INPUTS[name][1]
            target = layer.inputs
        elif name in SURFACE_INPUTS and name != "displacement":
            kind = "color" if SURFACE_INPUTS[name][1] == "color3f" else SURFACE_INPUTS[name][1]
            target = surface
        else:
            raise SmitsError(f"smits_params_from_preview: {name!r} is not a Smits layer or surface input")
        target[name] = _fold_output(record, name, kind, value, probes, tex, base, nodes, tolerance)
    normal = record.inputs.get("normal")
    if "normal" not in mapped:
        if isinstance(normal, TextureBinding):
            node = _texture_nodes(normal, base, "normal_texture")
            layer.inputs["normal"] = Connection(node.path, TEXTURE_ID, "rgb", node)
        elif isinstance(normal, tuple):
            layer.inputs["normal"] = normal
    return MaterialGraph([layer], surface, base, record.file, f"{base}/SmitsSurface")


def _fold_output(record, name, kind, value, probes, tex, base, nodes, tol):
    n = len(probes)
    where = f"{record.file}: <{record.shader_path}>: Smits input {name}"
    if kind == "bool":
        arr = np.asarray(value)
        if arr.ndim and not np.all(arr == arr.reshape(-1)[0]):
            raise SmitsError(f"{where}: a bool input cannot follow a texture")
        return bool(arr.reshape(-1)[0]) if arr.ndim else bool(arr)
    if kind == "token":
        return value
    width = 3 if kind == "color" else 1
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SmitsError(f"{where}: expected numbers, got {value!r}") from None
    if width == 3:
        arr = np.broadcast_to(arr if arr.ndim != 1 or arr.shape[0] == 3 else arr[:, None], (n, 3))
    else:
        arr = np.broadcast_to(arr.reshape(-1) if arr.ndim else arr, (n,))[:, None]
    spread = np.max(np.abs(arr - arr[0]), axis=0)
    if np.all(spread <= tol):
        v = arr[0]
        return tuple(float(x) for x in v) if width == 3 else float(v[0])
    # which probes move the output
    deps = set()
    for i, (pk, pc, pv) in enumerate(probes):
        if pk not in (None, "*") and pv == _PROBE_HI and np.any(np.abs(arr[i] - arr[0]) > tol):
            deps.add((pk, pc))
    keys = {k for k, _ in deps}
    if len(keys) != 1:
        what = "several textures (" + ", ".join(sorted(keys)) + ")" if keys else "the textures jointly"
        raise SmitsError(f"{where} depends on {what}; baking per texel is not implemented")
    key = keys.pop()
    binding = tex[key]
    k = _channel_count(key)
    index = {(pk, pc, pv): i for i, (pk, pc, pv) in enumerate(probes)}
    slope = np.zeros((k, width))
    for c in range(k):
        hi = arr[index[(key, c, _PROBE_HI)]]
        mid = arr[index[(key, c, _PROBE_MID)]]
        slope[c] = (hi - arr[0]) / (_PROBE_HI - _PROBE_LO)
        if np.any(np.abs(mid - (arr[0] + slope[c] * (_PROBE_MID - _PROBE_LO))) > 1e2 * tol + 1e-9):
            raise SmitsError(f"{where} is not affine in inputs:{_BY_KEY[key][0]}; baking per texel is not implemented")
    joint = arr[index[("*", None, _PROBE_MID)]]
    predicted = arr[0] + slope.sum(axis=0) * (_PROBE_MID - _PROBE_LO)
    if np.any(np.abs(joint - predicted) > 1e2 * tol + 1e-9):
        raise SmitsError(f"{where} is not affine in inputs:{_BY_KEY[key][0]}; baking per texel is not implemented")
    offset = arr[0] - slope.sum(axis=0) * _PROBE_LO  # output = offset + q @ slope
    chan = {"r": 0, "g": 1, "b": 2, "a": 3}
    scale = np.array(binding.scale, dtype=np.float64)
    bias = np.array(binding.bias, dtype=np.float64)
    fallback = np.array(binding.fallback, dtype=np.float64)
    if k == 3 and width == 3:
        off_diag = slope - np.diag(np.diag(slope))
        if np.any(np.abs(off_diag) > tol):
            raise SmitsError(f"{where} mixes the color channels of inputs:{_BY_KEY[key][0]}; "
                             "baking per texel is not implemented")
        a = np.diag(slope)
        output = "rgb"
        new_scale = np.concatenate([a * scale[:3], scale[3:]])
        new_bias = np.concatenate([a * bias[:3] + offset, bias[3:]])
        new_fallback = np.concatenate([a * fallback[:3] + offset, fallback[3:]])
    elif k == 1 and width == 1:
        c = chan[binding.output]
        a, off = slope[0, 0], offset[0]
        output = binding.output
        new_scale, new_bias, new_fallback = scale.copy(), bias.copy(), fallback.copy()
        new_scale[c], new_bias[c], new_fallback[c] = a * scale[c], a * bias[c] + off, a * fallback[c] + off
    elif k == 3 and width == 1:
        moving = [c for c in range(3) if abs(slope[c, 0]) > tol]
        if len(moving) != 1:
            raise SmitsError(f"{where} mixes the color channels of inputs:{_BY_KEY[key][0]}; "
                             "baking per texel is not implemented")
        c = moving[0]
        a, off = slope[c, 0], offset[0]
        output = "rgb"[c]
        new_scale, new_bias, new_fallback = scale.copy(), bias.copy(), fallback.copy()
        new_scale[c], new_bias[c], new_fallback[c] = a * scale[c], a * bias[c] + off, a * fallback[c] + off
    else:  # scalar texture channel -> color output: equal slopes and offsets only
        a = slope[0]
        if np.any(np.abs(a - a[0]) > tol) or np.any(np.abs(offset - offset[0]) > tol):
            raise SmitsError(f"{where} needs different scales per channel of the single channel "
                             f"{binding.output} of inputs:{_BY_KEY[key][0]}; baking per texel is not implemented")
        c = chan[binding.output]
        output = binding.output
        new_scale, new_bias, new_fallback = scale.copy(), bias.copy(), fallback.copy()
        new_scale[c], new_bias[c] = a[0] * scale[c], a[0] * bias[c] + offset[0]
        new_fallback[c] = a[0] * fallback[c] + offset[0]
    folded = binding.replace(scale=tuple(float(x) for x in new_scale), bias=tuple(float(x) for x in new_bias),
                             fallback=tuple(float(x) for x in new_fallback))
    signature = (folded, binding.resolved)
    node = nodes.get(signature)
    if node is None:
        node = _texture_nodes(folded, base, f"{name}_texture")
        nodes[signature] = node
    return Connection(node.path, TEXTURE_ID, output, node)


def smits_graph_from_material(material_prim, smits_params_from_preview: Callable | None = None):
    """The Smits graph of a Material: its ``smits`` network when it has one, otherwise its
    UsdPreviewSurface network mapped by ``smits_params_from_preview`` (see
    :func:`preview_to_graph`); ``None`` when neither exists (or no mapping is given)."""
    from usdsmits.usd.material import read_material

    if material_prim.GetAttribute("outputs:smits:surface"):
        return read_material(material_prim)
    if smits_params_from_preview is None:
        return None
    record = preview_record_from_material(material_prim)
    if record is None:
        return None
    return preview_to_graph(record, smits_params_from_preview)


# --------------------------------------------------------------------------------------- writing


def relative_asset_path(asset_resolved_path: str, output_layer_path: str) -> str:
    """The asset path to author in the layer at ``output_layer_path`` so that it resolves to
    ``asset_resolved_path``: relative (``./`` or ``../``, forward slashes), package members kept
    as ``pkg.usdz[member]``. Absolute when no relative path exists (another drive) or the output
    has no path (see :func:`usdsmits.output_layer.relative_asset`)."""
    from usdsmits.output_layer import relative_asset

    path = os.fspath(asset_resolved_path)
    if not output_layer_path or not path:
        return path
    return relative_asset(path, os.path.dirname(os.path.abspath(os.fspath(output_layer_path))))


class _Types:
    """Sdf value type names, looked up once."""

    def __init__(self):
        from pxr import Gf, Sdf

        V = Sdf.ValueTypeNames
        self.Sdf, self.Gf = Sdf, Gf
        self.by_name = {"color3f": V.Color3f, "normal3f": V.Normal3f, "float": V.Float, "int": V.Int,
                        "token": V.Token, "float2": V.Float2, "float3": V.Float3, "float4": V.Float4,
                        "string": V.String, "asset": V.Asset}
        self.uniform = Sdf.VariabilityUniform


_TYPES = None


def _types():
    global _TYPES
    if _TYPES is None:
        _TYPES = _Types()
    return _TYPES


def _coerce_record(params_or_record) -> PreviewRecord:
    if isinstance(params_or_record, PreviewRecord):
        return params_or_record
    if isinstance(params_or_record, PreviewSurfaceParams) or type(params_or_record).__name__ == "PreviewSurfaceParams":
        p = params_or_record
        if p.n_points != 1:
            raise SmitsError(f"params: {p.n_points} points; author one material per constant parameter set "
                             "(or pass textures)")
        inputs = default_inputs()
        for name in p.field_names():
            v = getattr(p, name)
            if name == "opacity_mode":
                inputs[name] = v
                continue
            arr = np.asarray(v)
            if _BY_KEY[name][1] == "color":
                inputs[name] = tuple(float(x) for x in arr.reshape(-1)[:3])
            elif _BY_KEY[name][1] == "int":
                inputs[name] = int(arr.reshape(-1)[0])
            else:
                inputs[name] = float(arr.reshape(-1)[0])
        return PreviewRecord(inputs)
    if isinstance(params_or_record, dict):
        inputs = default_inputs()
        for key, value in params_or_record.items():
            k = _key_of(key)
            inputs[k] = value
        return PreviewRecord(inputs)
    raise SmitsError(f"params_or_record: expected PreviewSurfaceParams, PreviewRecord or a dict, got "
                     f"{type(params_or_record).__name__}")


def _key_of(name: str) -> str:
    name = name[len("inputs:"):] if name.startswith("inputs:") else name
    if name in PREVIEW_INPUTS:
        return PREVIEW_INPUTS[name][0]
    if name in _BY_KEY:
        return name
    raise SmitsError(f"{name}: not a UsdPreviewSurface input")


def _sdf_constant(T, kind, value):
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if kind == "color" or kind == "vector":
        if not isinstance(value, (list, tuple)):
            value = (value, value, value)
        if len(value) != 3:
            raise SmitsError(f"expected 3 numbers, got {value!r}")
        return T.Gf.Vec3f(float(value[0]), float(value[1]), float(value[2]))
    if isinstance(value, (list, tuple)):
        if len(value) != 1:
            raise SmitsError(f"expected a number, got {value!r}")
        value = value[0]
    if kind == "float":
        return float(value)
    if kind == "int":
        return int(value)
    return str(value)


def author_preview_network(layer, material_path, params_or_record, textures: dict | None = None, *,
                           output_path: str | None = None, shader_name: str = "PreviewSurface"):
    """Author a UsdPreviewSurface network at ``material_path`` in ``layer`` (an Sdf.Layer, or a
    Usd.Stage: its edit target's layer), through Sdf in one change block.

    ``params_or_record``: :class:`PreviewSurfaceParams` (one point), a :class:`PreviewRecord`
    (round trip) or a dict of inputs (record keys or USD names). ``textures`` maps inputs to
    :class:`TextureBinding` (overriding constants). Layout: ``def Material`` with
    ``outputs:surface`` → ``<material>/<shader_name>.outputs:surface`` (info:id UsdPreviewSurface,
    only non-default inputs authored); per texture a ``UsdUVTexture`` ``<input>Texture`` (file,
    non-default scale/bias/fallback/wrap/sourceColorSpace, the outputs it drives), a
    ``UsdPrimvarReader_float2`` per st primvar and a ``UsdTransform2d`` per distinct transform;
    identical textures (same file and settings) share one node. Asset paths are written
    relative to ``output_path`` (default: the layer's real path; see :func:`relative_asset_path`)
    when the binding is resolved. Ancestors that are not defined become ``def Scope``. The
    material may already hold other contexts (the Smits network): node names avoid its children;
    a child already named ``shader_name`` is a SmitsError. Dict inputs are written as given (no
    range checks; PreviewSurfaceParams validates). Returns the material's Sdf.Path.
    """
    T = _types()
    Sdf = T.Sdf
    if not isinstance(layer, Sdf.Layer):
        if hasattr(layer, "GetEditTarget"):
            layer = layer.GetEditTarget().GetLayer()
        else:
            raise SmitsError(f"layer: expected an Sdf.Layer or a Usd.Stage, got {type(layer).__name__}")
    record = _coerce_record(params_or_record)
    inputs = dict(record.inputs)
    for name, binding in (textures or {}).items():
        if not isinstance(binding, _Binding):
            raise SmitsError(f"textures[{name!r}]: expected a TextureBinding or PrimvarBinding, got "
                             f"{type(binding).__name__}")
        inputs[_key_of(name)] = binding
    out_path = output_path if output_path is not None else (layer.realPath or "")
    path = material_path if isinstance(material_path, Sdf.Path) else Sdf.Path(str(material_path))
    if not path.IsPrimPath():
        raise SmitsError(f"material_path: {material_path!r} is not a prim path")
    by_name = T.by_name
    with Sdf.ChangeBlock():
        parent = path.GetParentPath()
        if parent != Sdf.Path.absoluteRootPath:
            for p in parent.GetPrefixes():
                spec = layer.GetPrimAtPath(p)
                if spec is None:
                    spec = Sdf.PrimSpec(layer.GetPrimAtPath(p.GetParentPath()) if p.GetParentPath() !=
                                        Sdf.Path.absoluteRootPath else layer.pseudoRoot, p.name,
                                        Sdf.SpecifierDef, "Scope")
                elif spec.specifier != Sdf.SpecifierDef:
                    spec.specifier = Sdf.SpecifierDef
                    if not spec.typeName:
                        spec.typeName = "Scope"
        mspec = layer.GetPrimAtPath(path)
        existed = mspec is not None
        if mspec is None:
            parent_spec = layer.pseudoRoot if parent == Sdf.Path.absoluteRootPath else layer.GetPrimAtPath(parent)
            mspec = Sdf.PrimSpec(parent_spec, path.name, Sdf.SpecifierDef, "Material")
        else:
            mspec.specifier = Sdf.SpecifierDef
            mspec.typeName = "Material"
        used = set(mspec.nameChildren.keys()) if existed else set()  # other contexts' nodes live here too
        if shader_name in used:
            raise SmitsError(f"{layer.identifier}: <{path}>: already has a child {shader_name!r}; author the "
                             "preview network into a fresh material or pass another shader_name")
        used.add(shader_name)
        shader_path = path.AppendChild(shader_name)
        sspec = Sdf.PrimSpec(mspec, shader_name, Sdf.SpecifierDef, "Shader")
        Sdf.AttributeSpec(sspec, "info:id", by_name["token"], T.uniform).default = PREVIEW_ID
        Sdf.AttributeSpec(sspec, "outputs:surface", by_name["token"])
        term = mspec.attributes["outputs:surface"] if existed and "outputs:surface" in mspec.attributes else None
        if term is None:
            term = Sdf.AttributeSpec(mspec, "outputs:surface", by_name["token"])
        term.connectionPathList.explicitItems = [shader_path.AppendProperty("outputs:surface")]

        nodes = {}  # signature -> (prim spec, path, outputs set)
        readers = {}
        transforms = {}

        def unique(name):
            base, k = name, 1
            while name in used:
                k += 1
                name = f"{base}{k}"
            used.add(name)
            return name

        def shader(name, shader_id):
            spec = Sdf.PrimSpec(mspec, name, Sdf.SpecifierDef, "Shader")
            Sdf.AttributeSpec(spec, "info:id", by_name["token"], T.uniform).default = shader_id
            return spec

        def put(spec, name, type_name, value):
            Sdf.AttributeSpec(spec, f"inputs:{name}", by_name[type_name]).default = value

        def st_source(b: TextureBinding):
            src = None
            if b.varname is not None:
                rkey = (b.varname, tuple(b.st_fallback))
                src = readers.get(rkey)
                if src is None:
                    rname = unique("stReader" if b.varname == "st" else f"{_safe(b.varname)}Reader")
                    rspec = shader(rname, ST_READER_ID)
                    put(rspec, "varname", "string", b.varname)
                    if not _same(tuple(b.st_fallback), (0.0, 0.0)):
                        put(rspec, "fallback", "float2", T.Gf.Vec2f(*b.st_fallback))
                    Sdf.AttributeSpec(rspec, "outputs:result", by_name["float2"])
                    src = path.AppendChild(rname).AppendProperty("outputs:result")
                    readers[rkey] = src
            if b.transform is not None:
                t = b.transform
                tkey = (src, float(t.rotation), tuple(t.scale), tuple(t.translation))
                tsrc = transforms.get(tkey)
                if tsrc is None:
                    tname = unique("stTransform")
                    tspec = shader(tname, TRANSFORM_ID)
                    if src is not None:
                        conn = Sdf.AttributeSpec(tspec, "inputs:in", by_name["float2"])
                        conn.connectionPathList.explicitItems = [src]
                    if float(t.rotation) != 0.0:
                        put(tspec, "rotation", "float", float(t.rotation))
                    if tuple(t.scale) != (1.0, 1.0):
                        put(tspec, "scale", "float2", T.Gf.Vec2f(*t.scale))
                    if tuple(t.translation) != (0.0, 0.0):
                        put(tspec, "translation", "float2", T.Gf.Vec2f(*t.translation))
                    Sdf.AttributeSpec(tspec, "outputs:result", by_name["float2"])
                    tsrc = path.AppendChild(tname).AppendProperty("outputs:result")
                    transforms[tkey] = tsrc
                src = tsrc
            return src

        def texture_output(key, b: TextureBinding):
            file_path = b.file
            if b.resolved and b.found:
                file_path = relative_asset_path(b.resolved, out_path) if out_path else b.resolved
            sig = (file_path, b.scale, b.bias, b.wrap_s, b.wrap_t, b.source_color_space, b.fallback, b.varname,
                   b.st, b.st_fallback, b.transform)
            entry = nodes.get(sig)
            if entry is None:
                tname = unique(f"{_BY_KEY[key][0]}Texture")
                tspec = shader(tname, TEXTURE_ID)
                put(tspec, "file", "asset", Sdf.AssetPath(file_path))
                for attr, value, default in (("scale", b.scale, _TEXTURE_DEFAULTS["scale"]),
                                             ("bias", b.bias, _TEXTURE_DEFAULTS["bias"]),
                                             ("fallback", b.fallback, _TEXTURE_DEFAULTS["fallback"])):
                    if not _same(tuple(value), default):
                        put(tspec, attr, "float4", T.Gf.Vec4f(*[float(x) for x in value]))
                for attr, value in (("wrapS", b.wrap_s), ("wrapT", b.wrap_t),
                                    ("sourceColorSpace", b.source_color_space)):
                    if value != _TEXTURE_DEFAULTS[attr]:
                        put(tspec, attr, "token", value)
                src = st_source(b)
                if src is not None:
                    Sdf.AttributeSpec(tspec, "inputs:st", by_name["float2"]).connectionPathList.explicitItems = [src]
                elif b.st is not None:
                    put(tspec, "st", "float2", T.Gf.Vec2f(*b.st))
                entry = (tspec, path.AppendChild(tname), set())
                nodes[sig] = entry
            tspec, tpath, outs = entry
            if b.output not in outs:
                outs.add(b.output)
                Sdf.AttributeSpec(tspec, f"outputs:{b.output}", by_name[TEXTURE_OUTPUTS[b.output]])
            return tpath.AppendProperty(f"outputs:{b.output}")

        def primvar_output(key, b: PrimvarBinding):
            shader_id = f"UsdPrimvarReader_{b.type}"
            fallback_type, result_type = _reader_types(shader_id)
            rname = unique(f"{_BY_KEY[key][0]}Primvar")
            rspec = shader(rname, shader_id)
            put(rspec, "varname", "string", b.varname)
            if b.fallback is not None:
                tn = Sdf.ValueTypeNames.Find(fallback_type)
                fb = b.fallback
                value = float(fb) if fallback_type == "float" else type(tn.defaultValue)(*[float(x) for x in fb])
                Sdf.AttributeSpec(rspec, "inputs:fallback", tn).default = value
            Sdf.AttributeSpec(rspec, "outputs:result", Sdf.ValueTypeNames.Find(result_type))
            return path.AppendChild(rname).AppendProperty("outputs:result")

        for key, value in inputs.items():
            usd_name, kind, sdf_type, default = _BY_KEY[key]
            if isinstance(value, _Binding):
                if key in _CONSTANT_ONLY:
                    raise SmitsError(f"{key} (inputs:{usd_name}): cannot be driven by a texture")
                src = texture_output(key, value) if isinstance(value, TextureBinding) else primvar_output(key, value)
                attr = Sdf.AttributeSpec(sspec, f"inputs:{usd_name}", by_name[sdf_type])
                attr.connectionPathList.explicitItems = [src]
                continue
            if _same(value, default):
                continue
            try:
                sdf_value = _sdf_constant(T, kind, value)
            except (TypeError, ValueError) as exc:  # SmitsError included
                raise SmitsError(f"{key} (inputs:{usd_name}): cannot author {value!r} ({exc})") from None
            Sdf.AttributeSpec(sspec, f"inputs:{usd_name}", by_name[sdf_type]).default = sdf_value
    return path


_READER_TYPES: dict = {}


def _reader_types(shader_id: str) -> tuple[str, str]:
    """(fallback, result) Sdf type names of a UsdPrimvarReader_* node, from Sdr."""
    if shader_id not in _READER_TYPES:
        from pxr import Sdr

        from usdsmits.usd.material import _sdr_type

        node = Sdr.Registry().GetShaderNodeByIdentifier(shader_id)
        if node is None:
            raise SmitsError(f"{shader_id}: unknown primvar reader")
        _READER_TYPES[shader_id] = (_sdr_type(node.GetShaderInput("fallback")),
                                    _sdr_type(node.GetShaderOutput("result")))
    return _READER_TYPES[shader_id]


def _safe(name: str) -> str:
    out = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return out if out and not out[0].isdigit() else f"_{out}"
