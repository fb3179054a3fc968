"""MaterialX documents in and out (DESIGN §5, §6): read ``.mtlx`` into plain records, write them back.

Reading (:func:`read_mtlx`) gives one :class:`MaterialRecord` per ``surfacematerial``: the surface
shader's model (``open_pbr_surface``, ``standard_surface``, ``gltf_pbr`` or ``UsdPreviewSurface``),
and per *authored or connected* input one of

- a constant (float, int, bool, str or tuple of floats);
- :class:`Texture`: an image lookup with the channels it feeds, ``value = scale · image[channels] +
  bias`` (multiply/add/subtract/divide/mix/invert/convert/extract/constant nodes between the image
  and the input are folded into scale and bias), the resolved file, color space, uv set and UV
  transform (tiledimage uvtiling/uvoffset, texcoord arithmetic), wrap modes;
- :class:`NormalMap`: a ``normalmap`` node over an image (its :class:`Texture` and scale);
- :class:`Unresolved`: a graph the evaluator cannot fold (procedurals, non-linear functions of a
  texture); it keeps the node names so the conversion can report them as dropped, and ``fallback``
  is the nodedef default the Smits side uses instead.

Unset inputs take the nodedef defaults (:meth:`MaterialRecord.values`). Errors are one-line
:class:`~usdsmits.errors.SmitsError` naming the file (and the node): a file that does not parse,
an unknown surface shader category, a node without nodedef, a cycle, and — by default
(``missing_textures="error"``) — a texture file that does not exist (``"keep"`` reads it anyway
with ``Texture.exists`` False). Texture paths are resolved like MaterialX does (``fileprefix``
applied, relative to the document); when that file does not exist but the path without the
fileprefix does (usdMtlx ignores fileprefix, and assets written for it repeat the prefix), that one
is used.

:func:`record_params` turns a record into the target dataclass (``OpenPBRParams``,
``StandardSurfaceParams``, ``PreviewSurfaceParams``) for its constants; gltf_pbr maps onto OpenPBR
(default) or Standard Surface with :data:`GLTF_TO_OPENPBR` / :data:`GLTF_TO_STANDARD_SURFACE`.

Writing (:func:`write_mtlx_document`) makes a document of ``open_pbr_surface`` or
``standard_surface`` materials with image / multiply / add / normalmap nodes for textured inputs
that passes ``doc.validate()``; :func:`generate_code` runs MaterialX's GLSL, OSL, MDL (and MSL)
generators on a document headless.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import tempfile
import threading
from typing import Any

import numpy as np

from usdsmits.errors import SmitsError

from .mtlx_eval import WIDTH, Affine, Evaluator, NormalMapValue, Opaque, TexSource, to_python
from .openpbr import OpenPBRParams
from .preview_surface import USD_NAMES as PREVIEW_USD_NAMES
from .preview_surface import PreviewSurfaceParams
from .standard_surface import StandardSurfaceParams

__all__ = [
    "MODELS", "SURFACE_NODEDEFS", "Texture", "NormalMap", "Unresolved", "MaterialRecord", "ParamsResult",
    "library", "library_dir", "read_mtlx", "read_mtlx_document", "records_from_document", "record_params",
    "record_from_params", "write_mtlx_document", "build_document", "generate_code", "GLTF_TO_OPENPBR",
    "GLTF_TO_STANDARD_SURFACE", "mx_type_of",
]

#: Surface shader categories read, with the target model name used by :func:`record_params`.
MODELS = {"open_pbr_surface": "open_pbr", "standard_surface": "standard_surface", "gltf_pbr": "gltf_pbr",
          "UsdPreviewSurface": "preview"}
#: MaterialX nodedef of each surface category.
SURFACE_NODEDEFS = {"open_pbr_surface": "ND_open_pbr_surface_surfaceshader",
                    "standard_surface": "ND_standard_surface_surfaceshader",
                    "gltf_pbr": "ND_gltf_pbr_surfaceshader",
                    "UsdPreviewSurface": "ND_UsdPreviewSurface_surfaceshader"}
_WRITE_MODELS = {"open_pbr": "open_pbr_surface", "open_pbr_surface": "open_pbr_surface",
                 "standard_surface": "standard_surface"}
_NORMAL_INPUTS = ("normal", "geometry_normal", "coat_normal", "geometry_coat_normal", "clearcoat_normal")


# --------------------------------------------------------------------------------------------- records


@dataclasses.dataclass(frozen=True)
class Texture:
    """``value = scale · image(file)[channels] + bias`` (``len(channels)`` components).

    ``channels`` picks image channels per output component (``"rgb"``, ``"r"``, ``"g"``, ``"rrr"``
    for a float image feeding a color); ``texcoord`` is the uv set (int index, or a geomprop
    name); the lookup coordinate is ``uv · uv_scale + uv_offset``.
    """

    file: str
    channels: str = "rgb"
    scale: tuple = ()
    bias: tuple = ()
    colorspace: str = ""
    texcoord: Any = 0
    uv_scale: tuple = (1.0, 1.0)
    uv_offset: tuple = (0.0, 0.0)
    uaddressmode: str = "periodic"
    vaddressmode: str = "periodic"
    filtertype: str = "linear"
    default: Any = None
    authored: str = ""
    exists: bool = True
    node: str = ""
    image_type: str = ""

    def __post_init__(self):
        k = len(self.channels)
        if not self.scale:
            object.__setattr__(self, "scale", (1.0,) * k)
        if not self.bias:
            object.__setattr__(self, "bias", (0.0,) * k)
        object.__setattr__(self, "scale", tuple(float(x) for x in np.broadcast_to(self.scale, (k,))))
        object.__setattr__(self, "bias", tuple(float(x) for x in np.broadcast_to(self.bias, (k,))))
        object.__setattr__(self, "uv_scale", tuple(float(x) for x in self.uv_scale))
        object.__setattr__(self, "uv_offset", tuple(float(x) for x in self.uv_offset))

    @property
    def is_identity(self) -> bool:
        return all(s == 1.0 for s in self.scale) and all(b == 0.0 for b in self.bias)


@dataclasses.dataclass(frozen=True)
class NormalMap:
    """A tangent-space normal map: ``normalmap(in=image(texture.file), scale)``."""

    texture: Texture
    scale: Any = 1.0
    node: str = ""


@dataclasses.dataclass(frozen=True)
class Unresolved:
    """A graph the reader cannot evaluate; ``fallback`` (the nodedef default) is used instead."""

    nodes: tuple
    reason: str
    fallback: Any = None


@dataclasses.dataclass
class MaterialRecord:
    """One MaterialX material: ``model`` is the surface shader category."""

    name: str
    model: str
    inputs: dict = dataclasses.field(default_factory=dict)
    shader: str = ""
    source: str = ""

    def values(self) -> dict:
        """Every nodedef input: authored values/bindings over the nodedef defaults."""
        out = dict(nodedef_defaults(self.model))
        out.update(self.inputs)
        return out

    @property
    def textures(self) -> dict:
        return {k: v for k, v in self.inputs.items() if isinstance(v, (Texture, NormalMap))}

    @property
    def unresolved(self) -> dict:
        return {k: v for k, v in self.inputs.items() if isinstance(v, Unresolved)}


@dataclasses.dataclass
class ParamsResult:
    """Constants of a record as a target dataclass.

    ``params``: the dataclass; textured and unresolved inputs hold the dataclass default.
    ``textures``: field name (or MaterialX input name for inputs without a field, e.g. normals)
    → Texture / NormalMap, with the scale/bias of any gltf mapping applied.
    ``dropped``: one line per input the target cannot express (non-default value of an input without
    field, unresolved procedural graphs).
    """

    params: Any
    textures: dict
    dropped: list


# --------------------------------------------------------------------------------------------- library

_lock = threading.RLock()


def library_dir() -> str:
    """The MaterialX package's data folder (holding ``libraries/``)."""
    import MaterialX as mx

    for path in mx.getDefaultDataSearchPath().asString().split(os.pathsep):
        if os.path.isdir(os.path.join(path, "libraries")):
            return path
    pkg = os.path.dirname(mx.__file__)
    if os.path.isdir(os.path.join(pkg, "libraries")):
        return pkg
    raise SmitsError("MaterialX: the standard libraries folder was not found next to the MaterialX package")


@functools.lru_cache(maxsize=1)
def library():
    """A document holding MaterialX's standard libraries (loaded once; do not modify it)."""
    import MaterialX as mx

    with _lock:
        lib = mx.createDocument()
        search = mx.FileSearchPath(library_dir())
        mx.loadLibraries(mx.getDefaultDataLibraryFolders(), search, lib)
        return lib


@functools.lru_cache(maxsize=None)
def nodedef_defaults(model: str) -> dict:
    """{input: default} of a surface category's nodedef (tuples for colors/vectors)."""
    nd = library().getNodeDef(SURFACE_NODEDEFS[model])
    out = {}
    for inp in nd.getActiveInputs():
        if inp.hasAttribute("value"):
            out[inp.getName()] = to_python(inp.getValue())
    return out


@functools.lru_cache(maxsize=None)
def _nodedef_types(model: str) -> dict:
    nd = library().getNodeDef(SURFACE_NODEDEFS[model])
    return {inp.getName(): inp.getType() for inp in nd.getActiveInputs()}


def mx_type_of(model: str, name: str) -> str:
    return _nodedef_types(model).get(name, "")


# --------------------------------------------------------------------------------------------- reading


def _one_line(text) -> str:
    return " ".join(str(text).split())


def read_mtlx_document(path):
    """Parse ``path`` into a MaterialX document with the standard libraries as data library."""
    import MaterialX as mx

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SmitsError(f"{path}: no such file")
    doc = mx.createDocument()
    try:
        mx.readFromXmlFile(doc, path, mx.FileSearchPath(os.path.dirname(os.path.abspath(path))))
    except Exception as exc:  # noqa: BLE001 - ExceptionParseError, ExceptionFileMissing, ...
        raise SmitsError(f"{path}: not a readable MaterialX document ({_one_line(exc)})") from None
    doc.setDataLibrary(library())
    return doc


def read_mtlx(path, *, missing_textures: str = "error") -> list[MaterialRecord]:
    """The materials of the ``.mtlx`` document at ``path`` (see the module docstring)."""
    path = os.path.abspath(os.fspath(path))
    doc = read_mtlx_document(path)
    return records_from_document(doc, path, os.path.dirname(path), missing_textures=missing_textures)


def records_from_document(doc, file: str, base_dir: str, *, missing_textures: str = "error",
                          materials=None) -> list[MaterialRecord]:
    """Records of the ``surfacematerial`` nodes of a document (all, or those named in ``materials``)."""
    ev = Evaluator(doc, file, base_dir, missing_textures)
    out = []
    for mat in doc.getMaterialNodes():
        if materials is not None and mat.getName() not in materials:
            continue
        sinp = mat.getInput("surfaceshader")
        if sinp is None or not sinp.getAttribute("nodename"):
            continue
        shader = doc.getChild(sinp.getAttribute("nodename"))
        if shader is None:
            raise SmitsError(f"{file}: material {mat.getName()}: surface shader "
                             f"{sinp.getAttribute('nodename')!r} not found")
        out.append(_record(ev, mat.getName(), shader, file))
    return out


def _record(ev: Evaluator, name, shader, file) -> MaterialRecord:
    cat = shader.getCategory()
    if cat not in MODELS:
        raise SmitsError(f"{file}: node {shader.getNamePath()}: unsupported surface shader <{cat}> (supported: "
                         + ", ".join(MODELS) + ")")
    if shader.getNodeDef() is None:
        raise SmitsError(f"{file}: node {shader.getNamePath()}: no nodedef for <{cat}> of type "
                         f"{shader.getType()} in the document or the MaterialX libraries")
    defaults = nodedef_defaults(cat)
    inputs = {}
    for inp in shader.getInputs():
        value = ev.input_value(inp, None)
        if value is None:
            continue
        inputs[inp.getName()] = _to_record_value(value, defaults.get(inp.getName()))
    return MaterialRecord(name=name, model=cat, inputs=inputs, shader=shader.getNamePath(), source=file)


def _texture_from(a: Affine) -> Texture:
    s: TexSource = a.source
    return Texture(file=s.file, channels=a.channels, scale=a.scale, bias=a.bias, colorspace=s.colorspace,
                   texcoord=s.texcoord, uv_scale=s.uv_scale, uv_offset=s.uv_offset, uaddressmode=s.uaddressmode,
                   vaddressmode=s.vaddressmode, filtertype=s.filtertype, default=s.default, authored=s.authored,
                   exists=s.exists, node=s.node, image_type=s.type)


def _to_record_value(value, fallback):
    if isinstance(value, Affine):
        if isinstance(value.source, TexSource):
            return _texture_from(value)
        return Unresolved((value.source.node,) if value.source.node else (), "input fed by texture coordinates",
                          fallback)
    if isinstance(value, NormalMapValue):
        return NormalMap(_texture_from(value.texture), value.scale, value.node)
    if isinstance(value, Opaque):
        return Unresolved(value.nodes, value.reason, fallback)
    if isinstance(value, np.ndarray):
        return float(value) if value.ndim == 0 else tuple(float(x) for x in value)
    return value


# --------------------------------------------------------------------------------------------- to params

#: gltf_pbr input → (OpenPBR field). Fixed values: coat_ior 1.5, coat_darkening 0 (glTF clearcoat does not
#: darken), base_weight 1; emissive·emissive_strength → emission_color·emission_luminance; alpha (alpha_mode
#: blend, or mask: alpha ≥ alpha_cutoff) → geometry_opacity; thickness 0 with transmission → thin-walled.
GLTF_TO_OPENPBR = {"base_color": "base_color", "metallic": "base_metalness", "roughness": "specular_roughness",
                   "ior": "specular_ior", "specular": "specular_weight", "specular_color": "specular_color",
                   "transmission": "transmission_weight", "clearcoat": "coat_weight",
                   "clearcoat_roughness": "coat_roughness", "emissive": "emission_color",
                   "emissive_strength": "emission_luminance", "alpha": "geometry_opacity",
                   "normal": "normal", "clearcoat_normal": "coat_normal"}
GLTF_TO_STANDARD_SURFACE = {"base_color": "base_color", "metallic": "metalness", "roughness": "specular_roughness",
                            "ior": "specular_IOR", "specular": "specular", "specular_color": "specular_color",
                            "transmission": "transmission", "clearcoat": "coat",
                            "clearcoat_roughness": "coat_roughness", "emissive": "emission_color",
                            "emissive_strength": "emission", "alpha": "opacity", "normal": "normal",
                            "clearcoat_normal": "coat_normal"}
_GLTF_IGNORED = {"occlusion": 1.0, "alpha_mode": 0, "alpha_cutoff": 0.5, "thickness": 0.0, "tangent": None,
                 "attenuation_distance": None, "attenuation_color": None, "dispersion": 0.0}
_GLTF_ZERO = ("iridescence", "sheen_color", "sheen_roughness", "anisotropy")


def _field_types(cls):
    return {f.name for f in dataclasses.fields(cls) if f.init}


def _close(a, b):
    try:
        return bool(np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float)))
    except (TypeError, ValueError):
        return a == b


def record_params(record: MaterialRecord, target: str | None = None) -> ParamsResult:
    """Constants of ``record`` as the target dataclass.

    ``target``: ``None`` (the record's own model; gltf_pbr → open_pbr), ``"open_pbr"``,
    ``"standard_surface"`` (only for gltf_pbr records, or the record's model) or ``"preview"``
    (UsdPreviewSurface records). Inputs the dataclass has no field for are reported in ``dropped``
    when they differ from the nodedef default (normals are returned in ``textures`` instead).
    """
    model = record.model
    own = MODELS[model]
    target = target or ("open_pbr" if own == "gltf_pbr" else own)
    if own != "gltf_pbr" and target != own:
        raise SmitsError(f"{record.source}: material {record.name}: a {model} record converts to {own!r}, "
                         f"not {target!r} (that is a fitted conversion)")
    values = record.values()
    defaults = nodedef_defaults(model)
    label = f"{record.source}: material {record.name}" if record.source else f"material {record.name}"
    if own == "gltf_pbr":
        if target not in ("open_pbr", "standard_surface"):
            raise SmitsError(f"{label}: gltf_pbr maps onto 'open_pbr' or 'standard_surface', not {target!r}")
        values, dropped = _gltf_values(values, defaults, target)
        cls = OpenPBRParams if target == "open_pbr" else StandardSurfaceParams
        names = {k: k for k in values}
    elif own == "preview":
        cls = PreviewSurfaceParams
        by_usd = {v: k for k, v in PREVIEW_USD_NAMES.items()}
        names = {k: by_usd.get(k, k) for k in values}
        dropped = []
    else:
        cls = OpenPBRParams if own == "open_pbr" else StandardSurfaceParams
        names = {k: k for k in values}
        dropped = []
    fields = _field_types(cls)
    kwargs, textures = {}, {}
    for name, value in values.items():
        field = names[name]
        if isinstance(value, (Texture, NormalMap)):
            textures[field] = value
            continue
        if isinstance(value, Unresolved):
            dropped.append(f"{name}: procedural graph ({', '.join(value.nodes) or 'uv'}) not evaluated "
                           f"({value.reason}); default {value.fallback!r} used")
            value = value.fallback
            if value is None:
                continue
        if field in fields:
            if field == "use_specular_workflow":
                value = int(value)
            elif field == "opacity_mode" and not isinstance(value, str):
                value = ("transparent", "presence")[int(value)] if int(value) in (0, 1) else value
            kwargs[field] = value
        elif name not in _NORMAL_INPUTS and name in defaults and not _close(value, defaults[name]) \
                and not isinstance(value, str):
            dropped.append(f"{name}: {value!r} is not expressed by {cls.__name__} (ignored)")
    try:
        params = cls(**kwargs)
    except SmitsError as exc:
        raise SmitsError(f"{label}: {exc}") from None
    return ParamsResult(params, textures, dropped)


def _gltf_values(values, defaults, target):
    table = GLTF_TO_OPENPBR if target == "open_pbr" else GLTF_TO_STANDARD_SURFACE
    out, dropped = {}, []
    for name, value in values.items():
        if name in table:
            dst = table[name]
            if name == "alpha" and not isinstance(value, (Texture, NormalMap, Unresolved)):
                mode = int(values.get("alpha_mode", 0) or 0)
                a = float(value)
                a = 1.0 if mode == 0 else (float(a >= float(values.get("alpha_cutoff", 0.5))) if mode == 1 else a)
                value = (a, a, a) if target == "standard_surface" else a
            elif name == "alpha" and isinstance(value, Texture) and target == "standard_surface":
                value = dataclasses.replace(value, channels=value.channels * 3, scale=value.scale * 3,
                                            bias=value.bias * 3)
            out[dst] = value
        elif name in _GLTF_IGNORED:
            if name == "occlusion" and (isinstance(value, (Texture, Unresolved)) or not _close(value, 1.0)):
                dropped.append("occlusion: ambient occlusion is not part of the BSDF (ignored)")
        elif any(name.startswith(p) for p in _GLTF_ZERO):
            if isinstance(value, (Texture, Unresolved)) or (not _close(value, defaults.get(name, 0.0))
                                                             and name in ("iridescence", "sheen_color",
                                                                          "anisotropy_strength")
                                                             and not _close(value, 0.0)):
                dropped.append(f"{name}: {value!r} is not expressed by the target (ignored)")
    if target == "open_pbr":
        out["coat_ior"] = 1.5
        out["coat_darkening"] = 0.0
        out["base_weight"] = 1.0
    else:
        out["coat_IOR"] = 1.5
        out["base"] = 1.0
    thick = values.get("thickness", 0.0)
    trans = values.get("transmission", 0.0)
    if not isinstance(thick, (Texture, Unresolved)) and float(thick) == 0.0 and \
            (isinstance(trans, Texture) or (not isinstance(trans, Unresolved) and float(trans) > 0)):
        out["geometry_thin_walled" if target == "open_pbr" else "thin_walled"] = True
    return out, dropped


def record_from_params(name: str, params, textures: dict | None = None, model: str | None = None) -> MaterialRecord:
    """A record of constants (and optional Texture / NormalMap bindings keyed by input name) to write.

    ``params``: OpenPBRParams, StandardSurfaceParams or a dict of MaterialX inputs (then ``model``
    is required: ``"open_pbr"`` or ``"standard_surface"``). Field values must be scalars / single
    colors (per-point arrays are textures, not constants).
    """
    if isinstance(params, OpenPBRParams):
        cat = "open_pbr_surface"
    elif isinstance(params, StandardSurfaceParams):
        cat = "standard_surface"
    elif isinstance(params, dict):
        if model not in _WRITE_MODELS:
            raise SmitsError(f"model: expected 'open_pbr' or 'standard_surface', got {model!r}")
        cat = _WRITE_MODELS[model]
    else:
        raise SmitsError(f"params: expected OpenPBRParams, StandardSurfaceParams or a dict, got "
                         f"{type(params).__name__}")
    if model is not None and _WRITE_MODELS.get(model) != cat:
        raise SmitsError(f"model {model!r} does not match params of type {type(params).__name__}")
    items = params.items() if isinstance(params, dict) else \
        ((f.name, getattr(params, f.name)) for f in dataclasses.fields(params))
    types = _nodedef_types(cat)
    inputs = {}
    for key, value in items:
        if key not in types:
            raise SmitsError(f"material {name}: {key}: not an input of {cat}")
        inputs[key] = _constant(f"material {name}: {key}", value, types[key])
    for key, tex in (textures or {}).items():
        if key not in types:
            raise SmitsError(f"material {name}: {key}: not an input of {cat}")
        if not isinstance(tex, (Texture, NormalMap)):
            raise SmitsError(f"material {name}: {key}: expected a Texture or NormalMap, got {type(tex).__name__}")
        inputs[key] = tex
    return MaterialRecord(name=name, model=cat, inputs=inputs)


def _constant(label, value, mtype):
    if mtype == "boolean":
        arr = np.asarray(value)
        if arr.size != 1:
            raise SmitsError(f"{label}: expected a single value, got shape {arr.shape}")
        return bool(arr.reshape(()))
    if mtype in ("string", "filename"):
        return str(value)
    arr = np.asarray(value, dtype=np.float64)
    k = WIDTH.get(mtype, 1)
    if k == 1:
        if arr.size != 1:
            raise SmitsError(f"{label}: expected a constant, got an array of shape {arr.shape} (use a texture)")
        v = float(arr.reshape(()))
        return int(v) if mtype == "integer" else v
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape == (1, k):
        arr = arr[0]
    if arr.shape != (k,):
        raise SmitsError(f"{label}: expected a constant {mtype}, got an array of shape {arr.shape} (use a texture)")
    return tuple(float(x) for x in arr)


# --------------------------------------------------------------------------------------------- writing

_SAFE = re.compile(r"[^A-Za-z0-9_]")


def _mx_name(s: str) -> str:
    s = _SAFE.sub("_", s)
    return s if s and not s[0].isdigit() else "_" + s


def _mx_value(value, mtype):
    import MaterialX as mx

    if mtype == "color3":
        return mx.Color3(*value)
    if mtype == "color4":
        return mx.Color4(*value)
    if mtype == "vector2":
        return mx.Vector2(*value)
    if mtype == "vector3":
        return mx.Vector3(*value)
    if mtype == "vector4":
        return mx.Vector4(*value)
    if mtype == "boolean":
        return bool(value)
    if mtype == "integer":
        return int(value)
    if mtype == "float":
        return float(value)
    return str(value)


def _file_value(tex: Texture, doc_dir):
    path = tex.file or tex.authored
    if doc_dir and os.path.isabs(path):
        try:
            rel = os.path.relpath(path, doc_dir)
            if not rel.startswith(".." + os.sep + ".." + os.sep + ".."):
                return rel.replace(os.sep, "/")
        except ValueError:
            pass
    return path.replace(os.sep, "/") if doc_dir else path


class _GraphWriter:
    """Adds texture nodes to one nodegraph per material."""

    def __init__(self, doc, mat_name, doc_dir):
        self.doc = doc
        self.doc_dir = doc_dir
        self.graph = None
        self.mat = mat_name
        self._n = 0

    def _g(self):
        if self.graph is None:
            self.graph = self.doc.addNodeGraph(self.doc.createValidChildName(f"NG_{self.mat}"))
        return self.graph

    def name(self, base):
        self._n += 1
        return self._g().createValidChildName(_mx_name(base))

    def uv(self, tex: Texture, base):
        g = self._g()
        if isinstance(tex.texcoord, str):
            node = g.addNode("geompropvalue", self.name(f"{base}_uv"), "vector2")
            node.setInputValue("geomprop", tex.texcoord, "string")
        elif tex.texcoord != 0 or tex.uv_scale != (1.0, 1.0) or tex.uv_offset != (0.0, 0.0):
            node = g.addNode("texcoord", self.name(f"{base}_uv"), "vector2")
            node.setInputValue("index", int(tex.texcoord), "integer")
        else:
            return None
        if tex.uv_scale != (1.0, 1.0):
            m = g.addNode("multiply", self.name(f"{base}_uvscale"), "vector2")
            m.setConnectedNode("in1", node)
            m.setInputValue("in2", _mx_value(tex.uv_scale, "vector2"), "vector2")
            node = m
        if tex.uv_offset != (0.0, 0.0):
            a = g.addNode("add", self.name(f"{base}_uvoffset"), "vector2")
            a.setConnectedNode("in1", node)
            a.setInputValue("in2", _mx_value(tex.uv_offset, "vector2"), "vector2")
            node = a
        return node

    def image(self, tex: Texture, mtype: str, base: str):
        """Node whose output of type ``mtype`` is ``tex`` (image → extract/convert → multiply → add)."""
        g = self._g()
        k = WIDTH[mtype]
        ch = tex.channels
        if len(ch) != k:
            raise SmitsError(f"material {self.mat}: {base}: a {len(ch)}-channel texture cannot feed a {mtype} input")
        if k == 1 and ch == "r":
            itype, post = "float", None
        elif k == 1 and ch in "gba":
            itype, post = ("color4" if ch == "a" else "color3"), ("extract", "rgba".index(ch))
        elif set(ch) == {"r"}:
            itype, post = "float", ("convert", None)
        elif ch == "rgba"[:k]:
            itype, post = mtype, None
        else:
            raise SmitsError(f"material {self.mat}: {base}: channels {ch!r} are not supported by the writer")
        img = g.addNode("image", self.name(f"{base}_image"), itype)
        f = img.setInputValue("file", _file_value(tex, self.doc_dir), "filename")
        if tex.colorspace:
            f.setColorSpace(tex.colorspace)
        for mode in ("uaddressmode", "vaddressmode"):
            if getattr(tex, mode) != "periodic":
                img.setInputValue(mode, getattr(tex, mode), "string")
        if tex.filtertype != "linear":
            img.setInputValue("filtertype", tex.filtertype, "string")
        if tex.default is not None and itype == (tex.image_type or itype):
            try:
                img.setInputValue("default", _mx_value(tex.default, itype), itype)
            except (TypeError, ValueError):
                pass
        uv = self.uv(tex, base)
        if uv is not None:
            img.setConnectedNode("texcoord", uv)
        node = img
        if post is not None:
            kind, idx = post
            p = g.addNode(kind, self.name(f"{base}_{kind}"), mtype)
            p.setConnectedNode("in", node)
            if kind == "extract":
                p.setInputValue("index", idx, "integer")
            node = p
        if any(s != 1.0 for s in tex.scale):
            m = g.addNode("multiply", self.name(f"{base}_scale"), mtype)
            m.setConnectedNode("in1", node)
            m.setInputValue("in2", _mx_value(tex.scale if k > 1 else tex.scale[0], mtype), mtype)
            node = m
        if any(b != 0.0 for b in tex.bias):
            a = g.addNode("add", self.name(f"{base}_bias"), mtype)
            a.setConnectedNode("in1", node)
            a.setInputValue("in2", _mx_value(tex.bias if k > 1 else tex.bias[0], mtype), mtype)
            node = a
        return node

    def output(self, node, mtype, base):
        out = self._g().addOutput(self._g().createValidChildName(_mx_name(f"{base}_out")), mtype)
        out.setConnectedNode(node)
        return out


def build_document(materials, model: str = "open_pbr", doc_dir: str = ""):
    """A MaterialX document (libraries as data library, not included) of ``materials``.

    ``materials``: MaterialRecord (constants, Texture, NormalMap; Unresolved inputs are left unset) or
    ``(name, params, textures)`` tuples. Texture paths are written relative to ``doc_dir`` when given.
    """
    import MaterialX as mx

    cat = _WRITE_MODELS.get(model)
    if cat is None:
        raise SmitsError(f"model: expected 'open_pbr' or 'standard_surface', got {model!r}")
    doc = mx.createDocument()
    doc.setDataLibrary(library())
    doc.setColorSpace("lin_rec709")
    types = _nodedef_types(cat)
    seen = set()
    for item in materials:
        rec = item if isinstance(item, MaterialRecord) else record_from_params(item[0], item[1],
                                                                                item[2] if len(item) > 2 else None,
                                                                                model)
        if rec.model != cat:
            raise SmitsError(f"material {rec.name}: a {rec.model} material cannot be written as {cat}")
        mname = _mx_name(rec.name)
        if mname in seen:
            raise SmitsError(f"material {rec.name}: duplicate material name")
        seen.add(mname)
        shader = doc.addNode(cat, doc.createValidChildName(f"SR_{mname}"), "surfaceshader")
        gw = _GraphWriter(doc, mname, doc_dir)
        for key, value in rec.inputs.items():
            mtype = types.get(key)
            if mtype is None:
                raise SmitsError(f"material {rec.name}: {key}: not an input of {cat}")
            if isinstance(value, Unresolved):
                continue
            if isinstance(value, NormalMap):
                img = gw.image(value.texture, "vector3", key)
                nm = gw._g().addNode("normalmap", gw.name(f"{key}_normalmap"), "vector3")
                nm.setConnectedNode("in", img)
                if value.scale != 1.0:
                    nm.setInputValue("scale", float(value.scale), "float")
                out = gw.output(nm, "vector3", key)
            elif isinstance(value, Texture):
                out = gw.output(gw.image(value, mtype, key), mtype, key)
            else:
                shader.setInputValue(key, _mx_value(_constant(f"material {rec.name}: {key}", value, mtype), mtype),
                                     mtype)
                continue
            inp = shader.addInput(key, mtype)
            inp.setConnectedOutput(out)
        doc.addMaterialNode(doc.createValidChildName(mname), shader)
    ok, msg = doc.validate()
    if not ok:
        raise SmitsError(f"the MaterialX document does not validate: {_one_line(msg)}")
    return doc


def write_mtlx_document(path, materials, model: str = "open_pbr") -> str:
    """Write ``materials`` (see :func:`build_document`) as a ``.mtlx`` at ``path``, atomically.

    Returns the path. Texture files are written relative to the document's folder.
    """
    import MaterialX as mx

    path = os.path.abspath(os.fspath(path))
    directory = os.path.dirname(path)
    doc = build_document(materials, model, directory)
    text = mx.writeToXmlString(doc)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".mtlx", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


# --------------------------------------------------------------------------------------------- codegen

_GENERATORS = {"glsl": ("PyMaterialXGenGlsl", "GlslShaderGenerator"),
               "osl": ("PyMaterialXGenOsl", "OslShaderGenerator"),
               "mdl": ("PyMaterialXGenMdl", "MdlShaderGenerator"),
               "msl": ("PyMaterialXGenMsl", "MslShaderGenerator")}


def generate_code(doc_or_path, target: str = "glsl") -> dict:
    """Generate shader code for every material of a document with MaterialX's generators (headless).

    Returns ``{material name: {stage name: source}}``; raises SmitsError (one line) when a material
    does not generate.
    """
    import importlib

    import MaterialX as mx
    from MaterialX import PyMaterialXGenShader as gen_shader

    if target not in _GENERATORS:
        raise SmitsError(f"target: expected one of {sorted(_GENERATORS)}, got {target!r}")
    if isinstance(doc_or_path, (str, os.PathLike)):
        doc = read_mtlx_document(doc_or_path)
        label = os.fspath(doc_or_path)
    else:
        doc = doc_or_path
        if doc.getDataLibrary() is None:
            doc.setDataLibrary(library())
        label = "document"
    module, cls = _GENERATORS[target]
    generator = getattr(importlib.import_module(f"MaterialX.{module}"), cls).create()
    context = gen_shader.GenContext(generator)
    context.registerSourceCodeSearchPath(mx.FileSearchPath(library_dir()))
    out = {}
    for mat in doc.getMaterialNodes():
        try:
            shader = generator.generate(_mx_name(mat.getName()), mat, context)
        except Exception as exc:  # noqa: BLE001 - MaterialX ExceptionShaderGenError
            raise SmitsError(f"{label}: material {mat.getName()}: {target} code generation failed "
                             f"({_one_line(exc)})") from None
        if shader is None:
            raise SmitsError(f"{label}: material {mat.getName()}: {target} code generation gave nothing")
        stages = {}
        for i in range(shader.numStages()):
            stage = shader.getStage(i)
            stages[stage.getName()] = shader.getSourceCode(stage.getName())
        out[mat.getName()] = stages
    return out
