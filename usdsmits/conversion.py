"""``usdsmits.convert``: every material of a USD stage or a ``.mtlx`` document, converted (DESIGN §5, §6).

Per Material the source network is, in order: the one named by an existing ``SmitsConversionAPI``
(``sourceContext``), else the Smits network (``outputs:smits:surface``), else the MaterialX network
(``outputs:mtlx:surface``), else the universal UsdPreviewSurface network. The source is never
rewritten; the other contexts are (re)written:

- Smits source → UsdPreviewSurface (``preview``) and MaterialX (``mtlx``: OpenPBR, or Standard
  Surface with ``mtlx_model="standard_surface"``), fitted by :mod:`usdsmits.converters.fit`;
- UsdPreviewSurface or MaterialX source → a Smits network (the truth from then on), plus the other
  requested target.

Constant inputs convert as values. Textured materials convert per texel: the source network is
evaluated on a texel grid over st ∈ [0, 1]² (resolution: the largest source texture times its UV
tiling, at most :data:`MAX_BAKE_RESOLUTION`), each texel is fitted, and every output that varies
is written as a new linear EXR next to the output layer (``<output stem>_textures/``); outputs that
do not vary become constants. UsdPreviewSurface sources whose Smits inputs are affine in one
texture keep that texture (UsdUVTexture scale/bias) instead of a bake.

Every converted Material gets ``SmitsConversionAPI`` (converter version, source context and its
digest, the worst error figures over the targets, the dropped features), which ``usdsmits
validate`` compares with the source so stale derived networks are flagged, and ``update=True``
reconverts only those. The output is a new layer holding the input's root layer (asset paths
re-anchored to the output folder, so references and textures keep resolving) plus the derived
networks; it is written to a temporary file and renamed, and the input is never modified.
"""

from __future__ import annotations

import math
import os
import time
import warnings

import numba
import numpy as np

from usdsmits.conversion_report import ConversionReport, MaterialReport, TargetReport, converter_version
from usdsmits.errors import SmitsError

__all__ = ["convert", "ConversionReport", "MAX_BAKE_RESOLUTION", "ConversionWarning"]

#: Largest texel grid a textured material is converted on (per side).
MAX_BAKE_RESOLUTION = 2048
#: Smallest texel grid (per side) for textured materials.
MIN_BAKE_RESOLUTION = 16
#: Texels whose fit errors are measured for a textured material (evenly spread over the grid).
ERROR_TEXELS = 64
MTLX_MODELS = {"open_pbr": "open_pbr_surface", "standard_surface": "standard_surface"}
TARGETS = ("preview", "mtlx")


class ConversionWarning(UserWarning):
    """Something a conversion could not carry and worked around (reported)."""


# ------------------------------------------------------------------------------------------------ helpers

def _converters():
    from usdsmits.converters import fit, mtlx_io, mtlx_usd, preview_usd

    return fit, mtlx_io, mtlx_usd, preview_usd


def _texel_points(res: int, varnames=()):
    """ShadingPoints at the texel centers of a res×res grid over st ∈ [0, 1]² (row 0 = top, v = 1),
    tangent frame = world frame (so layer normals come back in tangent space)."""
    from usdsmits.patterns import ShadingPoints

    c = (np.arange(res) + 0.5) / res
    s, t = np.meshgrid(c, c[::-1])
    st = np.stack([s.ravel(), t.ravel()], axis=1)
    d = np.zeros_like(st)
    dx = d.copy()
    dx[:, 0] = 1.0 / res
    dy = d.copy()
    dy[:, 1] = 1.0 / res
    return ShadingPoints(st=st, dst_dx=dx, dst_dy=dy, normal=np.tile([0.0, 0.0, 1.0], (len(st), 1)),
                         tangent=np.tile([1.0, 0.0, 0.0], (len(st), 1)),
                         bitangent=np.tile([0.0, 1.0, 0.0], (len(st), 1)),
                         primvars={v: st for v in varnames if v and v != "st"})


def _resolution_of(files_and_tiling, cap: int = MAX_BAKE_RESOLUTION) -> int:
    from usdsmits.patterns.texture import texture_info

    best = MIN_BAKE_RESOLUTION
    for path, tiling in files_and_tiling:
        try:
            w, h = texture_info(path)["resolution"]
        except SmitsError:
            continue
        best = max(best, int(math.ceil(max(w, h) * max(1.0, tiling))))
    return int(max(1, min(best, cap)))


def _graph_textures(graph):
    """(files with their UV tiling, st primvar names) of a Smits MaterialGraph."""
    from usdsmits.usd.material import Connection

    files, names = [], set()
    for node in graph.pattern_nodes():
        if node.id == "UsdUVTexture":
            asset = node.inputs.get("file")
            tiling = 1.0
            src = node.inputs.get("st")
            while isinstance(src, Connection):
                up = src.node
                if up.id == "UsdTransform2d":
                    sc = np.abs(np.asarray(up.inputs.get("scale", (1.0, 1.0)), dtype=np.float64))
                    tiling *= float(np.max(sc)) if sc.size else 1.0
                    src = up.inputs.get("in")
                    continue
                if up.id.startswith("UsdPrimvarReader"):
                    names.add(str(up.inputs.get("varname", "st")))
                break
            if asset is not None and getattr(asset, "resolved", ""):
                files.append((asset.resolved, tiling))
    return files, names


@numba.njit(cache=True, nogil=True)
def _rows_match_first(a, tol):
    """Every row of ``a`` (N, C) within ``tol * max(1, |first row|)`` of the first row, per column,
    in float64; stops at the first row that is not (NaN anywhere: not constant)."""
    n, c = a.shape
    a0 = np.empty(c, np.float64)
    t = np.empty(c, np.float64)
    for k in range(c):
        a0[k] = np.float64(a[0, k])
        t[k] = tol * max(1.0, abs(a0[k]))
        if not (t[k] >= 0.0):
            return False
    for i in range(1, n):
        for k in range(c):
            x = np.float64(a[i, k])
            if not (x - a0[k] <= t[k] and a0[k] - x <= t[k]):
                return False
    return True


@numba.njit(cache=True, nogil=True)
def _repeats_first_row(bits, c):
    """The flat integer view ``bits`` of C-ordered rows of ``c`` values: every row bit for bit the
    first (each value equals the one ``c`` before it), checked in blocks that vectorize."""
    n = bits.size
    for j0 in range(c, n, 4096):
        same = True
        for j in range(j0, min(n, j0 + 4096)):
            same &= bits[j] == bits[j - c]
        if not same:
            return False
    return True


def _is_constant(a, tol=1e-6):
    """Every row within ``tol`` × max(1, |first row|) of the first row (NaN: not constant), in
    float64, in compiled passes that stop at the first block that differs (a varying texture is
    usually told apart in its first texels): rows that repeat the first bit for bit (a constant
    texture) are found by an integer pass that vectorizes, the others by the tolerance pass. Rows
    broadcast from one (stride 0) are compared once."""
    a = np.asarray(a)
    if a.ndim == 0 or a.shape[0] <= 1:
        return True
    if a.strides[0] == 0:
        a = a[:2]
    if a.dtype not in (np.float32, np.float64):
        a = a.astype(np.float64)
    rows = a.reshape(a.shape[0], -1)
    if not _rows_match_first(rows[:2], float(tol)):
        return False                          # the second row already differs (or a NaN in the first two)
    if a.flags.c_contiguous and np.all(np.isfinite(rows[0])):
        bits = a.reshape(-1).view(np.uint32 if a.dtype == np.float32 else np.uint64)
        if _repeats_first_row(bits, rows.shape[1]):
            return True
    return bool(_rows_match_first(rows, float(tol)))


def _first(a):
    """The first row of a field value as a constant (a float or a tuple of floats)."""
    a = np.asarray(a)
    if a.ndim == 0:
        return float(a)
    v = a[0]
    return float(v) if np.ndim(v) == 0 else tuple(float(x) for x in v)


class _Baker:
    """Writes per-texel outputs as EXR textures beside the output layer (atomically, once)."""

    def __init__(self, output: str, max_res: int = MAX_BAKE_RESOLUTION):
        self.max_res = int(max_res)
        stem = os.path.splitext(os.path.basename(output))[0]
        self.folder = os.path.join(os.path.dirname(os.path.abspath(output)), f"{stem}_textures")
        self.written: list[str] = []

    def write(self, material_name: str, key: str, values: np.ndarray, res: int) -> str:
        import OpenImageIO as oiio

        os.makedirs(self.folder, exist_ok=True)
        v = np.asarray(values, dtype=np.float32)
        channels = 1 if v.ndim == 1 else v.shape[1]
        img = v.reshape(res, res, channels)
        path = os.path.join(self.folder, f"{_safe(material_name)}_{key}.exr")
        spec = oiio.ImageSpec(res, res, channels, oiio.HALF if key != "normal" else oiio.FLOAT)
        buf = oiio.ImageBuf(spec)
        buf.set_pixels(oiio.ROI(), np.ascontiguousarray(img))
        from usdsmits.preview import write_buf

        write_buf(buf, path)
        self.written.append(path)
        return path

    def discard(self):
        """Remove what this run wrote (a failed conversion leaves nothing behind)."""
        for path in self.written:
            if os.path.exists(path):
                os.remove(path)
        self.written.clear()
        if os.path.isdir(self.folder) and not os.listdir(self.folder):
            os.rmdir(self.folder)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "material"


# ------------------------------------------------------------------------------------------------ sources

class _Source:
    """One material's source: its context, model, and how to get a Stack at texels."""

    def __init__(self, context, model, *, graph=None, record=None, preview=None, digest=""):
        self.context = context       # smits | mtlx | universal | mtlx-document
        self.model = model           # SmitsSurface | open_pbr_surface | standard_surface | gltf_pbr | UsdPreviewSurface
        self.graph = graph           # MaterialGraph (Smits sources, and the derived graph of the others)
        self.record = record         # mtlx MaterialRecord
        self.preview = preview       # PreviewRecord
        self.digest = digest
        self.dropped: list[str] = []
        self.mx_params = None        # constant OpenPBR / Standard Surface params of a MaterialX source


def _classify(prim, forced_context=None):
    """(_Source or None, reason) for a Material prim."""
    _fit, _mio, musd, pu = _converters()
    from usdsmits.usd.material import network_digest, read_material

    has = {
        "smits": bool(prim.GetAttribute("outputs:smits:surface")
                      and prim.GetAttribute("outputs:smits:surface").HasAuthoredConnections()),
        "mtlx": bool(prim.GetAttribute("outputs:mtlx:surface")
                     and prim.GetAttribute("outputs:mtlx:surface").HasAuthoredConnections()),
        "universal": bool(prim.GetAttribute("outputs:surface")
                          and prim.GetAttribute("outputs:surface").HasAuthoredConnections()),
    }
    order = [forced_context] if forced_context else ["smits", "mtlx", "universal"]
    for ctx in order:
        if not has.get(ctx):
            continue
        digest = network_digest(prim, ctx)
        if ctx == "smits":
            return _Source("smits", "SmitsSurface", graph=read_material(prim), digest=digest), ""
        if ctx == "mtlx":
            rec = musd.read_mtlx_material(prim, missing_textures="keep")
            if rec is not None:
                return _Source("mtlx", rec.model, record=rec, digest=digest), ""
        if ctx == "universal":
            rec = pu.preview_record_from_material(prim, missing="warn")
            if rec is not None:
                return _Source("universal", "UsdPreviewSurface", preview=rec, digest=digest), ""
    if forced_context:
        return None, f"its SmitsConversionAPI names source context {forced_context}, which it no longer has"
    return None, "no Smits, MaterialX or UsdPreviewSurface network"


# ------------------------------------------------------------------------------------------------ to Smits

def _stack_to_graph(stack, path: str, file: str = "", baked=None, res: int = 0, name: str = ""):
    """A MaterialGraph of a Stack over 1 or res² texels (varying inputs → baked UsdUVTextures)."""
    from usdsmits.model.params import PARAM_SPECS
    from usdsmits.usd.material import (SURFACE_INPUTS, Asset, Connection, LayerRecord, MaterialGraph,
                                       PatternNode)

    reader = PatternNode(f"{path}/texCoordReader", "UsdPrimvarReader_float2", {"varname": "st"},
                         {"result": "float2"}, {"varname": "string"})
    st_conn = Connection(reader.path, reader.id, "result", reader)

    def value(key, v, color):
        arr = np.asarray(v, dtype=np.float64)
        if color and arr.ndim <= 1:
            return tuple(float(x) for x in np.broadcast_to(arr, (3,)))
        if _is_constant(arr) or baked is None:
            if color:
                return tuple(float(x) for x in arr.reshape(-1, 3)[0])
            return float(arr.ravel()[0])
        data = arr if arr.shape[0] == res * res else np.broadcast_to(arr, (res * res,) + arr.shape[1:])
        file_path = baked.write(name, key, data, res)
        node = PatternNode(f"{path}/{key}Texture", "UsdUVTexture",
                           {"file": Asset(file_path, file_path), "st": st_conn, "sourceColorSpace": "raw",
                            "wrapS": "repeat", "wrapT": "repeat"},
                           {"rgb": "float3", "r": "float"},
                           {"file": "asset", "sourceColorSpace": "token", "wrapS": "token", "wrapT": "token"})
        return Connection(node.path, node.id, "rgb" if color else "r", node)

    layers = []
    for k, layer in enumerate(stack.layers):
        rec = LayerRecord(path=f"{path}/Layer{k}" if k else "", mode=layer.mode)
        for spec in PARAM_SPECS:
            v = getattr(layer.params, spec.name)
            if spec.kind == "bool":
                arr = np.asarray(v)
                rec.inputs[spec.name] = bool(arr.ravel()[0]) if arr.size else bool(spec.default)
                continue
            rec.inputs[spec.name] = value(f"l{k}_{spec.name}", v, spec.kind == "color")
        for key in ("normal", "diffuse_normal"):
            n = getattr(layer, key)
            if n is not None:
                arr = np.asarray(n, dtype=np.float64)
                if not _is_constant(arr, 1e-5):
                    rec.inputs[key] = value(f"l{k}_{key}", arr, True)
                elif not np.allclose(_first(arr) if arr.ndim > 1 else arr, (0.0, 0.0, 1.0), atol=1e-5):
                    rec.inputs[key] = tuple(np.asarray(_first(arr) if arr.ndim > 1 else arr, float))
        if k:
            rec.presence = value(f"l{k}_presence", layer.presence, False)
        layers.append(rec)
    surface = {}
    for key in SURFACE_INPUTS:
        if key == "displacement":
            continue
        v = getattr(stack, key)
        surface[key] = value(key, v, key == "emissive_color") if key != "opacity_threshold" else float(v)
    graph = MaterialGraph(layers, surface={**{k: s[2] for k, s in SURFACE_INPUTS.items()}, **surface},
                          path=path, file=file)
    return graph


def _mtlx_params_at(record, points):
    """The target dataclass of an mtlx record with every Texture evaluated at ``points``."""
    import dataclasses

    from usdsmits.patterns import UVTexture

    _fit, mio, _musd, _pu = _converters()
    res = mio.record_params(record)
    params = res.params
    changes = {}
    wrap = {"periodic": "repeat", "clamp": "clamp", "mirror": "mirror", "constant": "black"}
    for field_name, tex in res.textures.items():
        if isinstance(tex, mio.NormalMap) or not hasattr(params, field_name):
            continue
        if not tex.exists:
            # a missing image: the input keeps its constant (the image node's default when authored)
            if tex.default is not None:
                changes[field_name] = tex.default
            continue
        uv = points.st * np.asarray(tex.uv_scale) + np.asarray(tex.uv_offset)
        t = UVTexture(tex.file if tex.exists else "", wrapS=wrap.get(tex.uaddressmode, "repeat"),
                      wrapT=wrap.get(tex.vaddressmode, "repeat"),
                      sourceColorSpace="sRGB" if "srgb" in (tex.colorspace or "").lower() else "raw")
        rgba = t.evaluate(points.with_st(uv))
        idx = ["rgba".index(c) for c in tex.channels]
        vals = rgba[:, idx] * np.asarray(tex.scale) + np.asarray(tex.bias)
        current = np.asarray(getattr(params, field_name))
        if current.shape[-1:] == (3,) and vals.shape[1] == 1:
            vals = np.repeat(vals, 3, axis=1)
        changes[field_name] = vals if current.shape[-1:] == (3,) else vals[:, 0]
    if changes:
        params = dataclasses.replace(params, **changes)
    return params, res


def _record_resolution(record, cap):
    _fit, mio, _musd, _pu = _converters()
    files = []
    for v in record.inputs.values():
        tex = v.texture if isinstance(v, mio.NormalMap) else v
        if isinstance(tex, mio.Texture) and tex.exists:
            files.append((tex.file, max(abs(tex.uv_scale[0]), abs(tex.uv_scale[1]))))
    return _resolution_of(files, cap)


def _to_smits(src: _Source, material_path: str, file: str, baker: _Baker):
    """Fill ``src.graph`` for non-Smits sources (fitted); returns the TargetReport of the Smits network."""
    fit, mio, _musd, pu = _converters()
    name = material_path.rsplit("/", 1)[-1]
    report = TargetReport(model="SmitsSurface", context="smits")
    if src.context == "universal":
        rec = src.preview
        src.dropped += [f"{d}" for d in rec.dropped]
        if rec.is_constant():
            params = pu.constant_params(rec)
            stack, dropped = fit.preview_to_smits(params, exact=False)
            src.graph = _stack_to_graph(stack, material_path, file)
            _add_normal(src.graph, rec)
            report.errors = _errors(fit, params, stack, exact=False)
            report.dropped = sorted(set(dropped))
            return report

        def mapping(p):
            stack, _ = fit.preview_to_smits(p, exact=False)
            layer = stack.layers[0].params
            out = {spec: getattr(layer, spec) for spec in _param_names()}
            out.update(emissive_color=stack.emissive_color, opacity=stack.opacity,
                       opacity_threshold=float(stack.opacity_threshold))
            return out

        try:
            src.graph = pu.preview_to_graph(rec, mapping)
            report.inputs = "textured"
        except SmitsError:
            src.graph = None  # not affine in single textures: bake per texel below
        res = _resolution_of([(b.resolved, 1.0) for b in rec.textures().values() if getattr(b, "resolved", "")],
                             baker.max_res)
        points = _texel_points(res, {b.varname for b in rec.textures().values() if getattr(b, "varname", None)})
        if src.graph is not None:  # kept its textures: only the texels whose errors are measured
            points = _subset(points, _error_picks(res * res))
        params, _normals = pu.evaluate_params(rec, points)
        stack, dropped = fit.preview_to_smits(params, exact=False)
        if src.graph is None:
            src.graph = _stack_to_graph(stack, material_path, file, baker, res, name)
            _add_normal(src.graph, rec)
            report.inputs = "textured"
            report.textures = [p for p in baker.written if os.path.basename(p).startswith(_safe(name) + "_")]
        if points.n > ERROR_TEXELS:
            points = _subset(points, _error_picks(points.n))
            params, _normals = pu.evaluate_params(rec, points)
            stack, _ = fit.preview_to_smits(params, exact=False)
        report.errors = _errors(fit, params, stack, exact=False)
        report.dropped = sorted(set(dropped))
        return report
    # MaterialX
    rec = src.record
    res_params = mio.record_params(rec)
    src.dropped += list(res_params.dropped)
    to = {"open_pbr_surface": fit.openpbr_to_smits, "gltf_pbr": fit.openpbr_to_smits,
          "standard_surface": fit.standard_surface_to_smits,
          "UsdPreviewSurface": lambda p: fit.preview_to_smits(p, exact=False)}[rec.model]
    textured = {k: v for k, v in res_params.textures.items() if not isinstance(v, mio.NormalMap) and v.exists}
    src.dropped += [f"{k}: texture {v.authored or v.file} not found, its default used"
                    for k, v in res_params.textures.items() if not isinstance(v, mio.NormalMap) and not v.exists]
    if not textured:
        stack, dropped = to(res_params.params)
        src.graph = _stack_to_graph(stack, material_path, file)
        if isinstance(res_params.params, (fit.OpenPBRParams, fit.StandardSurfaceParams)):
            src.mx_params = res_params.params
        report.errors = _errors(fit, res_params.params, stack, exact=False)
    else:
        res = _record_resolution(rec, baker.max_res)
        points = _texel_points(res)
        params, _ = _mtlx_params_at(rec, points)
        stack, dropped = to(params)
        src.graph = _stack_to_graph(stack, material_path, file, baker, res, name)
        report.inputs = "textured"
        sub = _subset(points, _error_picks(points.n))
        sub_params, _ = _mtlx_params_at(rec, sub)
        report.errors = _errors(fit, sub_params, to(sub_params)[0], exact=False)
    normals = [v for v in res_params.textures.values() if isinstance(v, mio.NormalMap)]
    if normals:
        _add_mtlx_normal(src.graph, normals[0])
    report.dropped = sorted(set(dropped))
    return report


def _param_names():
    from usdsmits.model.params import PARAM_SPECS

    return [s.name for s in PARAM_SPECS]


def _add_normal(graph, rec):
    """Carry a preview normal map onto the Smits base layer (both are tangent-space normals)."""
    from usdsmits.usd.material import Asset, Connection, PatternNode

    b = rec.inputs.get("normal")
    if not hasattr(b, "resolved") or not b.resolved:
        return
    reader = PatternNode(f"{graph.path}/normalReader", "UsdPrimvarReader_float2", {"varname": b.varname or "st"},
                         {"result": "float2"}, {"varname": "string"})
    node = PatternNode(f"{graph.path}/normalTexture", "UsdUVTexture",
                       {"file": Asset(b.resolved, b.resolved), "sourceColorSpace": "raw",
                        "scale": tuple(b.scale), "bias": tuple(b.bias), "wrapS": b.wrap_s, "wrapT": b.wrap_t,
                        "st": Connection(reader.path, reader.id, "result", reader)},
                       {"rgb": "float3"},
                       {"file": "asset", "sourceColorSpace": "token", "scale": "float4", "bias": "float4",
                        "wrapS": "token", "wrapT": "token"})
    graph.layers[0].inputs["normal"] = Connection(node.path, node.id, "rgb", node)


def _add_mtlx_normal(graph, nmap):
    from usdsmits.usd.material import Asset, Connection, PatternNode

    tex = nmap.texture
    if not tex.exists:
        return
    reader = PatternNode(f"{graph.path}/normalReader", "UsdPrimvarReader_float2", {"varname": "st"},
                         {"result": "float2"}, {"varname": "string"})
    s = float(np.asarray(nmap.scale).ravel()[0]) if np.size(nmap.scale) else 1.0
    node = PatternNode(f"{graph.path}/normalTexture", "UsdUVTexture",
                       {"file": Asset(tex.file, tex.file), "sourceColorSpace": "raw",
                        "scale": (2.0 * s, 2.0 * s, 2.0, 1.0), "bias": (-s, -s, -1.0, 0.0),
                        "st": Connection(reader.path, reader.id, "result", reader)},
                       {"rgb": "float3"},
                       {"file": "asset", "sourceColorSpace": "token", "scale": "float4", "bias": "float4"})
    graph.layers[0].inputs["normal"] = Connection(node.path, node.id, "rgb", node)


def _error_picks(n):
    return np.unique(np.linspace(0, n - 1, min(ERROR_TEXELS, n)).astype(int))


def _subset(points, idx):
    from dataclasses import replace

    return replace(points, st=points.st[idx], dst_dx=points.dst_dx[idx], dst_dy=points.dst_dy[idx],
                   position=points.position[idx], normal=points.normal[idx], tangent=points.tangent[idx],
                   bitangent=points.bitangent[idx], primvars={k: v[idx] for k, v in points.primvars.items()})


def _errors(fit, source, target, exact=False):
    """Error figures of ``target`` against ``source`` (N points each: the mean over the points, and
    the worst as ``<figure>_worst`` when N > 1), with :func:`usdsmits.converters.fit.conversion_errors_batch`."""
    rows = fit.conversion_errors_batch(source, target, exact=exact)
    out = {}
    n = 1
    for key, values in rows.items():
        v = np.asarray(values, dtype=np.float64).ravel()
        n = v.size
        out[key] = float(np.mean(v))
        if v.size > 1:
            out[f"{key}_worst"] = float(np.max(v))
    if n > 1:
        out["texels_measured"] = int(n)
    return out


# ------------------------------------------------------------------------------------------------ from Smits

def _smits_stack(graph, cap=MAX_BAKE_RESOLUTION):
    """(stack, res, error stack): the graph's Stack at one point (constant, res 0) or over a res² texel
    grid, and the Stack at the :data:`ERROR_TEXELS` texels the error figures are measured on."""
    if graph.is_constant():
        stack = graph.to_stack()
        return stack, 0, stack
    files, names = _graph_textures(graph)
    res = _resolution_of(files, cap)
    points = _texel_points(res, names)
    sub = _subset(points, _error_picks(points.n))
    return graph.evaluate(points), res, graph.evaluate(sub)


def _fit_target(target: str, mtlx_model: str, stack, exact=True, masks=False, lobes=None):
    """Fitted target params over the stack's points and the dropped features (names over all
    points, or with ``masks`` a dict of per-point masks). ``lobes``: the stack's collapse
    (``fit.collapsed``) when several targets are fitted from one stack."""
    fit, *_ = _converters()
    if target == "preview":
        return fit.smits_to_preview(stack, exact=exact, masks=masks, lobes=lobes)
    if mtlx_model == "open_pbr":
        return fit.smits_to_openpbr(stack, masks=masks, lobes=lobes)
    return fit.smits_to_standard_surface(stack, masks=masks, lobes=lobes)


def _split_params(params, name, key_prefix, res, baker, color_fields):
    """Constants (dict field → value) and baked textures (field → EXR path) of per-texel params."""
    consts, textures = {}, {}
    for field_name, v in _fields(params):
        is_color = field_name in color_fields
        arr = None if isinstance(v, str) else np.asarray(v)     # as it is: float32 bake rows stay float32
        per_point = bool(res) and arr is not None and (
            arr.ndim == 2 or (arr.ndim == 1 and not is_color and arr.shape[0] > 1))
        if per_point and not _is_constant(arr):
            textures[field_name] = baker.write(name, f"{key_prefix}_{field_name}", arr, res)
        else:
            consts[field_name] = _point(v, 0, is_color)
    return consts, textures


def _color_fields(params):
    import dataclasses

    # colors are the fields whose default is an RGB triple (the models use default factories)
    out = set()
    for f in dataclasses.fields(params):
        if not f.init:
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if default is not dataclasses.MISSING and np.shape(default) == (3,):
            out.add(f.name)
    return out


def _normal_texture(stack, res, baker, name):
    """The top layer's tangent-space normal baked for the targets (None when flat everywhere)."""
    n = None
    for layer in stack.layers:
        if layer.normal is not None:
            n = np.asarray(layer.normal, dtype=np.float64)
    if n is None or not res or n.ndim != 2 or _is_constant(n, 1e-5):
        return None
    enc = np.clip(n * 0.5 + 0.5, 0.0, 1.0)
    return baker.write(name, "normal", enc, res)


def _preview_outputs(params, name, res, baker, normal_path, varname="st"):
    """(constants for author_preview_network, textures) of fitted preview params."""
    _fit, _mio, _musd, pu = _converters()
    if res and params.n_points > 1:
        wf = np.asarray(params.use_specular_workflow).ravel()
        if not _is_constant(wf):
            # one workflow per material: metallic-workflow texels become specular-workflow ones
            # (F0 = the metal color, no diffuse); reported
            metal = wf == 0
            dc = np.array(params.diffuse_color)
            spec = np.array(params.specular_color)
            spec[metal] = dc[metal]
            dc[metal] = 0.0
            params = params.replace(use_specular_workflow=np.ones_like(wf), diffuse_color=dc, specular_color=spec,
                                    metallic=np.zeros(len(wf)))
    consts, tex = _split_params(params, name, "preview", res, baker, _color_fields(params))
    textures = {}
    for field_name, path in tex.items():
        color = field_name in _color_fields(params)
        textures[field_name] = pu.TextureBinding(path, "rgb" if color else "r", source_color_space="raw",
                                                 resolved=path, varname=varname, wrap_s="repeat", wrap_t="repeat")
    if normal_path:
        textures["normal"] = pu.TextureBinding.normal_map(normal_path, resolved=normal_path,
                                                          varname=varname, wrap_s="repeat", wrap_t="repeat")
    for key in ("use_specular_workflow",):
        if key in consts:
            consts[key] = int(round(float(consts[key])))
    return consts, textures


def _mtlx_outputs(params, name, res, baker, normal_path, mtlx_model):
    _fit, mio, _musd, _pu = _converters()
    import dataclasses

    consts, tex = _split_params(params, name, mtlx_model, res, baker, _color_fields(params))
    fields = {f.name for f in dataclasses.fields(params) if f.init}
    fixed = {k: v for k, v in consts.items() if k in fields}
    for k in tex:  # textured: the first texel stands as the constant the texture overrides
        fixed[k] = _first(getattr(params, k))
    cparams = dataclasses.replace(params, **fixed)
    textures = {}
    for field_name, path in tex.items():
        color = field_name in _color_fields(params)
        textures[field_name] = mio.Texture(path, "rgb" if color else "r", colorspace="lin_rec709" if color else "")
    if normal_path:
        key = "geometry_normal" if mtlx_model == "open_pbr" else "normal"
        textures[key] = mio.NormalMap(mio.Texture(normal_path, "rgb"), 1.0)
    return cparams, textures


def _targets_from_smits(src: _Source, targets, mtlx_model, name, baker, exact=True):
    """Fitted target params per target: {target: (kind, params/consts, textures, TargetReport)}."""
    fit, *_ = _converters()
    stack, res, err_stack = _smits_stack(src.graph, baker.max_res)
    normal_path = _normal_texture(stack, res, baker, name) if res else None
    out = {}
    for target in targets:
        params, dropped = _fit_target(target, mtlx_model, stack, exact)
        route = ""
        if target == "preview" and not res and src.mx_params is not None:
            # a constant MaterialX source: fitted against the source model itself (the better of the
            # Smits route and the direct mapping, refined; fit.mx_to_preview)
            params, _, picked = fit.mx_to_preview(src.mx_params, exact=exact)
            route = str(picked[0])
        tr = TargetReport(model="UsdPreviewSurface" if target == "preview" else MTLX_MODELS[mtlx_model],
                          context="universal" if target == "preview" else "mtlx",
                          dropped=sorted(set(dropped)), route=route)
        if res:
            tr.errors = _errors(fit, err_stack, _fit_target(target, mtlx_model, err_stack, exact)[0], exact=exact)
            tr.inputs = "textured"
        else:
            tr.errors = _errors(fit, src.mx_params if route else stack, params, exact=exact)
        before = len(baker.written)
        if target == "preview":
            consts, textures = _preview_outputs(params, name, res, baker, normal_path)
        else:
            consts, textures = _mtlx_outputs(params, name, res, baker, normal_path, mtlx_model)
        tr.textures = sorted(set(baker.written[before:]) | ({normal_path} if normal_path else set()))
        out[target] = (consts, textures, tr)
    return out


# ------------------------------------------------------------------------------------------------ authoring

def _spec_path(prim, layer):
    """Where to author ``prim`` in ``layer``: its own spec there (variant paths included), else an over."""
    from pxr import Sdf

    for spec in prim.GetPrimStack():
        if spec.layer == layer:
            return spec.path
    return Sdf.Path(str(prim.GetPath()))


def _replace_derived(layer, path, kind, author, drop=()):
    """Author a derived network with ``author()``: the Shader children an earlier conversion marked
    ``customData usdsmits:derived = kind`` (and the children named in ``drop``) are removed first,
    and the new Shader children are marked."""
    spec = layer.GetPrimAtPath(path)
    if spec is not None:
        for child in list(spec.nameChildren):
            derived = child.typeName == "Shader" and (child.GetInfo("customData") or {}).get("usdsmits:derived") == kind
            if derived or child.name in drop:
                del spec.nameChildren[child.name]
    before = set(spec.nameChildren.keys()) if spec is not None else set()
    author()
    for child in layer.GetPrimAtPath(path).nameChildren:
        if child.name not in before and child.typeName == "Shader":
            data = dict(child.GetInfo("customData") or {})
            data["usdsmits:derived"] = kind
            child.SetInfo("customData", data)


def _author_preview(layer, path, consts, textures):
    _fit, _mio, _musd, pu = _converters()
    # author_preview_network refuses an existing child named PreviewSurface: the old one goes
    _replace_derived(layer, path, "preview", lambda: pu.author_preview_network(layer, path, consts, textures),
                     drop=("PreviewSurface",))


def _author_smits(stage, layer, path, graph):
    from usdsmits.usd.material import write_material

    _replace_derived(layer, path, "smits", lambda: write_material(stage, str(path), graph))


def _apply_conversion_api(layer, path, mrep: MaterialReport, version: str):
    from pxr import Sdf, Vt

    spec = Sdf.CreatePrimInLayer(layer, path)
    ops = spec.GetInfo("apiSchemas") if spec.HasInfo("apiSchemas") else Sdf.TokenListOp()
    items = list(ops.prependedItems)
    if "SmitsConversionAPI" not in items and "SmitsConversionAPI" not in list(ops.explicitItems):
        items.append("SmitsConversionAPI")
        ops.prependedItems = items
        spec.SetInfo("apiSchemas", ops)
    V = Sdf.ValueTypeNames

    def put(name, type_name, value):
        full = f"smits:conversion:{name}"
        attr = spec.attributes.get(full) or Sdf.AttributeSpec(spec, full, type_name, Sdf.VariabilityUniform)
        attr.default = value

    contexts = sorted({t.context for t in mrep.targets.values()})
    dropped = sorted({f"{name}: {d}" for name, t in mrep.targets.items() for d in t.dropped})
    put("converterVersion", V.String, version)
    put("sourceDigest", V.String, mrep.source_digest)
    put("sourceContext", V.Token, mrep.source_context)
    put("targetContexts", V.TokenArray, Vt.TokenArray(contexts))
    put("albedoRmse", V.Float, _finite(mrep.worst("albedo_rmse")))
    put("brdfRelativeL1", V.Float, _finite(mrep.worst("bsdf_rel_l1")))
    put("litSphereRmse", V.Float, _finite(mrep.worst("sphere_rmse")))
    put("droppedFeatures", V.StringArray, Vt.StringArray(dropped))


def _finite(x):
    return float(x) if np.isfinite(x) else -1.0


# ------------------------------------------------------------------------------------------------ the job

def _check_args(source, output, to, mtlx_model):
    if isinstance(to, str):
        to = tuple(t.strip() for t in to.split(",") if t.strip())
    to = tuple(to)
    bad = [t for t in to if t not in TARGETS]
    if bad or not to:
        raise SmitsError(f"to: expected targets among {', '.join(TARGETS)}, got {', '.join(bad) or 'none'}")
    if mtlx_model not in MTLX_MODELS:
        raise SmitsError(f"mtlx_model: expected open_pbr or standard_surface, got {mtlx_model!r}")
    source = os.fspath(source)
    output = os.fspath(output)
    if not os.path.isfile(source):
        raise SmitsError(f"{source}: no such file")
    from usdsmits.output_layer import USD_EXTENSIONS, check_output

    check_output(source, output, USD_EXTENSIONS + (".mtlx",), "a USD layer or a .mtlx document")
    return source, output, to


def convert(source, output, to=TARGETS, mtlx_model="open_pbr", report=None, update=False, mtlx_dir=None,
            progress=None, exact=False, max_resolution=MAX_BAKE_RESOLUTION) -> ConversionReport:
    """Convert every material of ``source`` into the new layer (or ``.mtlx`` document) ``output``.

    ``to``: targets written for Smits sources (``"preview"``, ``"mtlx"``); ``mtlx_model``:
    ``"open_pbr"`` or ``"standard_surface"`` for the ``mtlx`` context and ``.mtlx`` documents;
    ``report``: also write the report as JSON there; ``update``: reconvert only materials whose
    ``SmitsConversionAPI`` source digest is stale (the others are copied as they are);
    ``mtlx_dir``: also write the MaterialX networks as ``<mtlx_dir>/<output stem>.mtlx``;
    ``progress``: a progress bar on stderr (None: when stderr is a terminal and the job is long);
    ``exact``: fit UsdPreviewSurface as Storm's shader renders it, epsilons included, instead of the
    textbook model (the default, what other renderers implement: Storm's NDF epsilon inflates smooth
    specular by orders of magnitude, and a fit to it would be wrong everywhere else). UsdPreviewSurface
    sources are always read as the textbook model. ``max_resolution``: cap of the texel grid of
    textured conversions (per side).
    Returns the :class:`ConversionReport`. Errors raise :class:`SmitsError` (one line naming the
    file and prim); nothing is written then.
    """
    t0 = time.time()
    source, output, to = _check_args(source, output, to, mtlx_model)
    rep = ConversionReport(source=source, output=output, converter_version=converter_version(),
                           mtlx_model=mtlx_model, targets=list(to))
    baker = _Baker(output, max_resolution)
    try:
        if source.lower().endswith(".mtlx"):
            _convert_document(source, output, to, mtlx_model, rep, mtlx_dir, progress, exact, baker)
        else:
            _convert_stage(source, output, to, mtlx_model, rep, update, mtlx_dir, progress, exact, baker)
    except BaseException:
        baker.discard()
        raise
    rep.seconds = round(time.time() - t0, 3)
    if report:
        rep.write(os.fspath(report))
    return rep


def _progress(items, enabled, what):
    if enabled is False or (enabled is None and len(items) < 50):
        return items
    from tqdm import tqdm

    return tqdm(items, desc=what, unit="material", disable=None if enabled is None else False, leave=False)


def _material_prims(stage):
    from pxr import Usd, UsdShade

    out, skipped = [], []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if prim.IsA(UsdShade.Material):
            (skipped if prim.IsInstanceProxy() else out).append(prim)
    return out, skipped


def _convert_stage(source, output, to, mtlx_model, rep, update, mtlx_dir, progress, exact, baker):
    from pxr import Sdf, Usd

    from usdsmits.output_layer import commit_layer, derived_layer, discard_layer
    from usdsmits.usd.validate import open_stage

    if output.lower().endswith(".mtlx"):
        src_stage = open_stage(source)
        materials, _ = _material_prims(src_stage)
        _materials_to_document(src_stage, materials, output, mtlx_model, rep, progress, exact, baker)
        return
    src_layer = _open_layer(source)
    layer = derived_layer(src_layer, output)
    try:
        _fit, _mio, musd, _pu = _converters()
        if musd.mtlx_references(layer):
            # usd-core cannot compose .mtlx arcs: author their materials as real mtlx networks
            musd.expand_mtlx_references(layer, strip=True, missing_textures="keep")
        stage = Usd.Stage.Open(layer)
        materials, proxies = _material_prims(stage)
        for prim in proxies:
            rep.materials.append(MaterialReport(str(prim.GetPath()), "", "", status="skipped",
                                                reason="inside a native instance (edit its prototype source)"))
        version = rep.converter_version
        documents = []
        jobs = []
        for prim in _progress(materials, progress, "read"):
            job = _prepare(stage, layer, prim, to, update, baker, source)
            rep.materials.append(job.mrep if isinstance(job, _Job) else job)
            if isinstance(job, _Job):
                jobs.append(job)
        _fit_jobs(jobs, mtlx_model, baker, exact, progress)
        with Sdf.ChangeBlock():
            for job in _progress(jobs, progress, "write"):
                record = _author_job(stage, layer, job, mtlx_model, version, want_record=bool(mtlx_dir))
                if record is not None:
                    documents.append(record)
        if mtlx_dir and documents:
            rep.documents.append(_write_document(mtlx_dir, output, documents, mtlx_model))
        commit_layer(layer, output)
    except BaseException:
        discard_layer(layer)
        raise


def _open_layer(source):
    from pxr import Sdf, Tf

    try:
        layer = Sdf.Layer.FindOrOpen(source)
    except Tf.ErrorException as exc:
        lines = [l.strip() for l in str(exc).splitlines() if l.strip()]
        raise SmitsError(f"{source}: cannot open as USD ({lines[-1][:200] if lines else 'unreadable'})") from None
    if layer is None:
        raise SmitsError(f"{source}: cannot open as USD")
    return layer


class _Job:
    """One material on its way through :func:`_convert_stage`."""

    def __init__(self, prim, src, mrep, spec_path, targets):
        self.prim = prim
        self.path = str(prim.GetPath())
        self.name = prim.GetName()
        self.src = src
        self.mrep = mrep
        self.spec_path = spec_path
        self.targets = targets
        self.fitted = None


def _catching(mrep, fn, *args):
    """Run ``fn`` and append its warnings (one line each) to ``mrep.reason``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn(*args)
    for w in caught:
        if not issubclass(w.category, DeprecationWarning):
            mrep.reason = (mrep.reason + "; " if mrep.reason else "") + str(w.message).splitlines()[0]
    return out


def _prepare(stage, layer, prim, to, update, baker, source_file):
    """A :class:`_Job` (its Smits graph ready), or a MaterialReport for skipped / up-to-date materials."""
    path = str(prim.GetPath())
    where = f"{source_file}: <{path}>"
    forced = None
    if "SmitsConversionAPI" in prim.GetAppliedSchemas():
        attr = prim.GetAttribute("smits:conversion:sourceContext")
        forced = (attr.Get() if attr else None) or "smits"
    try:
        src, reason = _classify(prim, forced)
        if src is None:
            return MaterialReport(path, "", forced or "", status="skipped", reason=reason)
        mrep = MaterialReport(path, src.model, src.context, source_digest=src.digest)
        if update and forced:
            recorded = prim.GetAttribute("smits:conversion:sourceDigest")
            if recorded and recorded.Get() == src.digest:
                mrep.status = "up-to-date"
                return mrep
        if src.context != "smits":
            mrep.targets["smits"] = _catching(mrep, _to_smits, src, path, source_file, baker)
            mrep.targets["smits"].dropped = sorted(set(mrep.targets["smits"].dropped) | set(src.dropped))
    except SmitsError as exc:
        msg = str(exc)
        raise SmitsError(msg if msg.startswith(source_file) else f"{where}: {msg}") from None
    targets = tuple(t for t in to if not (t == "preview" and src.context == "universal")
                    and not (t == "mtlx" and src.context == "mtlx"))
    return _Job(prim, src, mrep, _spec_path(prim, layer), targets)


def _batch_key(job):
    """Jobs with equal keys are fitted together (constant graphs, default normals, same layer modes)."""
    g = job.src.graph
    if not g.is_constant():
        return None
    for rec in g.layers:
        for key in ("normal", "diffuse_normal"):
            n = rec.inputs.get(key, (0.0, 0.0, 1.0))
            if tuple(float(x) for x in n) != (0.0, 0.0, 1.0) and \
                    not np.allclose(np.asarray(n, dtype=np.float64), (0.0, 0.0, 1.0)):
                return None
    return (job.targets, tuple(rec.mode for rec in g.layers), float(g.surface.get("opacity_threshold", 0.0)))


def _group_stack(graphs):
    """One Stack over len(graphs) points holding constant graphs of the same shape."""
    from usdsmits.model.layering import Layer, Stack
    from usdsmits.model.params import PARAM_SPECS, SmitsParams

    layers = []
    for k, rec0 in enumerate(graphs[0].layers):
        kw = {}
        for spec in PARAM_SPECS:
            vals = [g.layers[k].inputs.get(spec.name, spec.default) for g in graphs]
            kw[spec.name] = np.asarray(vals, dtype=bool if spec.kind == "bool" else np.float64)
        presence = np.asarray([g.layers[k].presence for g in graphs], dtype=np.float64) if k else 1.0
        layers.append(Layer(SmitsParams(**kw), presence=presence, mode=rec0.mode))
    emissive = np.asarray([g.surface.get("emissive_color", (0.0, 0.0, 0.0)) for g in graphs], dtype=np.float64)
    opacity = np.asarray([g.surface.get("opacity", 1.0) for g in graphs], dtype=np.float64)
    return Stack(layers, emissive_color=emissive, opacity=opacity,
                 opacity_threshold=float(graphs[0].surface.get("opacity_threshold", 0.0)))


def _row(params, i, color_fields):
    """Point ``i`` of N-point target params as constants (colors as tuples)."""
    return {name: _point(v, i, name in color_fields) for name, v in _fields(params)}


def _rows(params, n, color_fields):
    """``[_row(params, i, color_fields) for i in range(n)]``, read column by column (one ``tolist``
    per field instead of a numpy scalar per input): the same Python values."""
    cols = []
    for name, v in _fields(params):
        if isinstance(v, str):
            cols.append((name, [v] * n))
            continue
        arr = np.asarray(v)
        if name in color_fields:
            rows = arr.reshape(-1, 3)
            vals = [tuple(float(x) for x in r) for r in (rows if rows.shape[0] > 1 else rows[:1]).tolist()]
        else:
            flat = arr.ravel()
            flat = flat if flat.size > 1 else flat[:1]
            vals = [bool(x) for x in flat.tolist()] if arr.dtype == bool else [float(x) for x in flat.tolist()]
        cols.append((name, vals if len(vals) > 1 else vals * n))
    return [{name: vals[i] for name, vals in cols} for i in range(n)]


def _fields(params):
    """(name, value) of the init fields of a params dataclass."""
    import dataclasses

    return [(f.name, getattr(params, f.name)) for f in dataclasses.fields(params) if f.init]


def _point(v, i, is_color):
    """Point ``i`` of a field value (broadcast: a single value serves every point) as a constant."""
    if isinstance(v, str):
        return v
    arr = np.asarray(v)
    if is_color:
        rows = arr.reshape(-1, 3)
        return tuple(float(x) for x in rows[i if rows.shape[0] > 1 else 0])
    flat = arr.ravel()
    x = flat[i if flat.size > 1 else 0]
    return bool(x) if arr.dtype == bool else float(x)


def _dropped_rows(masks, n):
    """Per point, the sorted names of the features whose mask is set there."""
    rows = [[] for _ in range(n)]
    for name in sorted(masks):
        m = np.broadcast_to(np.asarray(masks[name], dtype=bool).ravel(), (n,)) if np.size(masks[name]) in (1, n) \
            else np.full(n, bool(np.any(masks[name])))
        for i in np.flatnonzero(m):
            rows[i].append(name)
    return rows


def _fit_group(jobs, mtlx_model, exact):
    """Fit every target of a batch of constant jobs at once."""
    fit, mio, _musd, _pu = _converters()
    import dataclasses

    stack = _group_stack([j.src.graph for j in jobs])
    n = len(jobs)
    for j in jobs:
        j.fitted = {}
    # one collapse (with its lobe descriptors and the stack's scalars) and one evaluation of the
    # source on the error grid for every target
    lobes = fit.collapsed(stack)
    prepared = fit.prepare(stack, lobes=lobes)
    source = fit.BatchValues(lobes, exact=exact)
    for target in jobs[0].targets:
        params, masks = _fit_target(target, mtlx_model, prepared, exact, masks=True)
        errors = fit.conversion_errors_batch(source, params, exact=exact)
        dropped = _dropped_rows(masks, n)
        colors = _color_fields(params)
        model = "UsdPreviewSurface" if target == "preview" else MTLX_MODELS[mtlx_model]
        mx_defaults = mio.nodedef_defaults(model) if target != "preview" else {}
        context = "universal" if target == "preview" else "mtlx"
        rows = _rows(params, n, colors)
        for i, j in enumerate(jobs):
            row = rows[i]
            tr = TargetReport(model=model, context=context, dropped=dropped[i],
                              errors={k: float(np.asarray(v).ravel()[i]) for k, v in errors.items()})
            if target == "preview":
                row["use_specular_workflow"] = int(round(row["use_specular_workflow"]))
                j.fitted[target] = (row, {}, tr)
            else:
                # only the inputs that differ from the nodedef's defaults are authored
                j.fitted[target] = ({k: v for k, v in row.items() if not _same_value(v, mx_defaults.get(k))}, {}, tr)


def _same_value(a, b, tol=1e-7):
    """a equals b within ``tol`` (numbers, bools, tuples of numbers, strings); plain Python, it runs per input."""
    if b is None or isinstance(a, str) or isinstance(b, str):
        return a == b
    ta = a if isinstance(a, (tuple, list)) else (a,)
    tb = b if isinstance(b, (tuple, list)) else (b,)
    if len(ta) != len(tb):
        return False
    try:
        return all(abs(float(x) - float(y)) <= tol for x, y in zip(ta, tb))
    except (TypeError, ValueError):
        return False


def _fit_jobs(jobs, mtlx_model, baker, exact, progress):
    groups: dict = {}
    single = []
    for j in jobs:
        key = _batch_key(j)
        (groups.setdefault(key, []) if key is not None else single).append(j)
    for key, members in groups.items():
        if len(members) == 1:
            single.append(members[0])
            continue
        for lo in range(0, len(members), 4096):
            try:
                _catching(members[lo].mrep, _fit_group, members[lo:lo + 4096], mtlx_model, exact)
            except SmitsError as exc:
                raise SmitsError(f"{members[lo].path}…: {exc}") from None
    for j in _progress(single, progress, "fit"):
        try:
            j.fitted = _catching(j.mrep, _targets_from_smits, j.src, list(j.targets), mtlx_model, j.name, baker,
                                 exact)
        except SmitsError as exc:
            raise SmitsError(f"<{j.path}>: {exc}") from None


def _author_job(stage, layer, job, mtlx_model, version, want_record=False):
    """Write a job's derived networks and its SmitsConversionAPI; returns its MaterialX record when
    ``want_record`` (for a .mtlx document), else None."""
    _fit, mio, musd, _pu = _converters()
    mtlx_record = None
    if job.src.context != "smits":
        _author_smits(stage, layer, job.spec_path, job.src.graph)
    for target, (consts, textures, tr) in job.fitted.items():
        job.mrep.targets[target] = tr
        if target == "preview":
            _author_preview(layer, job.spec_path, consts, textures)
        else:
            musd.author_mtlx_network(layer, job.spec_path, consts, model=mtlx_model, textures=textures or None)
            if want_record:
                mtlx_record = mio.record_from_params(_safe(job.name), consts, textures or None)
    _apply_conversion_api(layer, job.spec_path, job.mrep, version)
    return mtlx_record


def _write_document(mtlx_dir, output, records, mtlx_model):
    _fit, mio, _musd, _pu = _converters()
    os.makedirs(mtlx_dir, exist_ok=True)
    stem = os.path.splitext(os.path.basename(output))[0]
    path = os.path.join(mtlx_dir, f"{stem}.mtlx")
    mio.write_mtlx_document(path, records, model=mtlx_model)
    return path


def _materials_to_document(stage, materials, output, mtlx_model, rep, progress, exact, baker):
    """USD materials → a .mtlx document (fitted from their Smits source)."""
    _fit, mio, _musd, _pu = _converters()
    records = []
    for prim in _progress(materials, progress, "convert"):
        src, reason = _classify(prim)
        path = str(prim.GetPath())
        if src is None:
            rep.materials.append(MaterialReport(path, "", "", status="skipped", reason=reason))
            continue
        mrep = MaterialReport(path, src.model, src.context, source_digest=src.digest)
        if src.context != "smits":
            mrep.targets["smits"] = _to_smits(src, path, stage.GetRootLayer().identifier, baker)
        fitted = _targets_from_smits(src, ["mtlx"], mtlx_model, prim.GetName(), baker, exact)
        consts, textures, tr = fitted["mtlx"]
        tr.context = "mtlx-document"
        mrep.targets["mtlx"] = tr
        records.append(mio.record_from_params(_safe(prim.GetName()), consts, textures or None))
        rep.materials.append(mrep)
    if not records:
        raise SmitsError(f"{rep.source}: no material to write into {output}")
    mio.write_mtlx_document(output, records, model=mtlx_model)
    rep.documents.append(output)


def _convert_document(source, output, to, mtlx_model, rep, mtlx_dir, progress, exact, baker):
    """A .mtlx document → a new USD layer (/Materials/<name>: Smits + requested targets) or a .mtlx."""
    from pxr import Usd

    _fit, mio, musd, _pu = _converters()
    from usdsmits.output_layer import commit_layer, discard_layer, new_layer

    records = mio.read_mtlx(source, missing_textures="keep")
    if not records:
        raise SmitsError(f"{source}: no surfacematerial with a supported surface shader")
    if output.lower().endswith(".mtlx"):
        out_records = []
        for rec in _progress(records, progress, "convert"):
            src = _Source("mtlx-document", rec.model, record=rec)
            mrep = MaterialReport(f"{source}:{rec.name}", rec.model, "mtlx-document")
            mrep.targets["smits"] = _to_smits(src, f"/Materials/{_safe(rec.name)}", source, baker)
            fitted = _targets_from_smits(src, ["mtlx"], mtlx_model, rec.name, baker, exact)
            consts, textures, tr = fitted["mtlx"]
            tr.context = "mtlx-document"
            mrep.targets["mtlx"] = tr
            out_records.append(mio.record_from_params(_safe(rec.name), consts, textures or None))
            rep.materials.append(mrep)
        mio.write_mtlx_document(output, out_records, model=mtlx_model)
        rep.documents.append(output)
        return
    layer = new_layer(output, default_prim="Materials")
    try:
        from pxr import Sdf

        root = Sdf.CreatePrimInLayer(layer, "/Materials")
        root.specifier = Sdf.SpecifierDef
        root.typeName = "Scope"
        stage = Usd.Stage.Open(layer)
        docs = []
        for rec in _progress(records, progress, "convert"):
            path = f"/Materials/{_safe(rec.name)}"
            src = _Source("mtlx", rec.model, record=rec)
            mrep = MaterialReport(path, rec.model, "mtlx")
            mrep.targets["smits"] = _to_smits(src, path, source, baker)
            _author_smits(stage, layer, Sdf.Path(path), src.graph)
            musd.author_mtlx_network(layer, path, rec)
            targets = [t for t in to if t != "mtlx"]
            fitted = _targets_from_smits(src, targets, mtlx_model, rec.name, baker, exact)
            for target, (consts, textures, tr) in fitted.items():
                mrep.targets[target] = tr
                _author_preview(layer, Sdf.Path(path), consts, textures)
            from usdsmits.usd.material import network_digest

            mrep.source_digest = network_digest(stage.GetPrimAtPath(path), "mtlx")
            _apply_conversion_api(layer, Sdf.Path(path), mrep, rep.converter_version)
            rep.materials.append(mrep)
            docs.append(rec)
        if mtlx_dir and docs:
            rep.documents.append(_write_document(mtlx_dir, output, docs, mtlx_model))
        commit_layer(layer, output)
    except BaseException:
        discard_layer(layer)
        raise
