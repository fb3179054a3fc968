"""Validate a stage: ``pxr.UsdValidation`` plus the usdsmits checks (DESIGN §3, §5).

:func:`validate_stage` returns :class:`Finding` records (severity ``error`` or
``warning``, file, prim, attribute, message, check). Project checks:

- ``smits-network`` (error): the Smits network does not read (cycles, miswired
  layers, wrong types, bad modes, NaN or out-of-range values, unknown shader ids);
  a SmitsSurface driving a terminal other than ``outputs:smits:surface``.
- ``missing-texture`` (error): a UsdUVTexture whose file does not resolve.
- ``stale-conversion`` (error): a Material with ``SmitsConversionAPI`` whose
  ``smits:conversion:sourceDigest`` differs from :func:`network_digest` of the network in
  ``smits:conversion:sourceContext`` (smits when unset).
- ``data-color-space`` (warning): a data input (roughness, metallic, presence,
  transmission, normals, …) fed by a texture read as sRGB (``sourceColorSpace``
  sRGB, or auto on an 8-bit image).
- ``normal-map-encoding`` (warning): ``normal`` / ``diffuseNormal`` fed by an
  8-bit texture whose scale/bias do not decode [0, 1] to [−1, 1] (scale ±2, bias ∓1 per
  channel; z may also be scale 1, bias 0).
- ``presence-transmission`` (warning): presence and transmission driven by the same
  texture file and channel, or presence by a texture named for transmission (and
  the reverse).
- ``energy`` (warning): cheats above 1 that break energy conservation
  (diffuse/specular/reflection and transmission scales, tints, fresnelGrazingScale,
  colors above 1).

An unreadable file raises :class:`~usdsmits.errors.SmitsError`.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import re

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.usd.material import (
    LAYER_INPUTS,
    SURFACE_ID,
    Asset,
    Connection,
    NetworkError,
    network_digest,
    read_material,
    smits_materials,
)

__all__ = ["Finding", "validate_stage", "open_stage", "DATA_INPUTS", "ENERGY_CHEATS"]

#: Layer inputs (python names) that carry data, not color: textures feeding them must be raw.
DATA_INPUTS = tuple(k for k, v in LAYER_INPUTS.items() if v[1] != "color3f") + ("presence", "opacity",
                                                                              "displacement")
#: Cheats whose values above 1 may break energy conservation.
ENERGY_CHEATS = ("diffuse_scale", "specular_scale", "reflection_scale", "fresnel_grazing_scale",
                 "diffuse_transmission_scale", "specular_transmission_scale", "refraction_scale",
                 "specular_tint", "reflection_tint", "color", "transmission_color")
_NORMAL_INPUTS = ("normal", "diffuse_normal")
_TRANSMISSION_WORDS = re.compile(r"transmi|translu", re.I)
_PRESENCE_WORDS = re.compile(r"presence|mask|alpha|opacity|coverage", re.I)


@dataclasses.dataclass(frozen=True)
class Finding:
    severity: str  # "error" or "warning"
    file: str
    prim: str
    attribute: str
    message: str
    check: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __str__(self) -> str:
        where = f"<{self.prim}>" + (f".{self.attribute}" if self.attribute else "") if self.prim else ""
        head = f"{self.severity}: {self.file}"
        return f"{head}: {where}: {self.message}" + (f" [{self.check}]" if self.check else "") if where else \
            f"{head}: {self.message}" + (f" [{self.check}]" if self.check else "")


def open_stage(path):
    """``Usd.Stage.Open`` with a one-line SmitsError naming the file when it cannot be read."""
    from pxr import Tf, Usd

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SmitsError(f"{path}: no such file")
    try:
        stage = Usd.Stage.Open(path)
    except Tf.ErrorException as exc:
        # pxr: "Error in '<function>' at line N in file F : '<message>'", one line per error
        messages = []
        for part in re.split(r"\s*Error in ", str(exc)):
            at = part.find(" : '")
            if at >= 0:
                messages.append(" ".join(part[at + 4:].strip().rstrip("'").split()))
        detail = messages[0].replace(path + ":", "line ", 1) if messages else ""
        raise SmitsError(f"{path}: cannot open the stage" + (f" ({detail})" if detail else "")) from None
    if stage is None:
        raise SmitsError(f"{path}: cannot open the stage")
    return stage


def _usd_validation(stage, root_file):
    from pxr import UsdValidation

    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    out = []
    for err in context.Validate(stage):
        etype = err.GetType()
        if etype == UsdValidation.ValidationErrorType.Error:
            severity = "error"
        elif etype == UsdValidation.ValidationErrorType.Warn:
            severity = "warning"
        else:
            continue
        prim = attr = ""
        file = root_file
        for site in err.GetSites():
            if site.IsProperty():
                prop = site.GetProperty()
                prim, attr = str(prop.GetPrim().GetPath()), prop.GetName()
            elif site.IsPrim():
                prim = str(site.GetPrim().GetPath())
            layer = site.GetLayer()
            if layer:
                file = layer.realPath or layer.identifier
            break
        message = " ".join(err.GetMessage().split())
        out.append(Finding(severity, file, prim, attr, message, err.GetIdentifier() or "UsdValidation"))
    return out


# --- textures ---------------------------------------------------------------------


def _resolve_udim(layer, path):
    from pxr import Sdf

    anchored = Sdf.ComputeAssetPathRelativeToLayer(layer, path) if layer else path
    pattern = anchored.replace("<UDIM>", "[0-9][0-9][0-9][0-9]")
    hits = sorted(glob.glob(pattern))
    return hits[0] if hits else ""


def _texture_file(prim):
    """(authored path, resolved path or '', attribute) of a UsdUVTexture's inputs:file."""
    attr = prim.GetAttribute("inputs:file")
    if not attr:
        return "", "", attr
    value = attr.Get()
    if value is None:
        return "", "", attr
    path = value.path
    resolved = value.resolvedPath or ""
    if not resolved and "<UDIM>" in path:
        spec_layer = None
        for spec in attr.GetPropertyStack():
            spec_layer = spec.layer
            break
        resolved = _resolve_udim(spec_layer, path)
    return path, resolved, attr


_bits_cache: dict[str, int | None] = {}


def _bits(resolved: str):
    """Bits per channel of an image file (None when unknown)."""
    if not resolved:
        return None
    if resolved in _bits_cache:
        return _bits_cache[resolved]
    bits = None
    try:
        import OpenImageIO as oiio

        inp = oiio.ImageInput.open(resolved)
        if inp:
            fmt = inp.spec().format
            bits = {oiio.UINT8: 8, oiio.INT8: 8, oiio.UINT16: 16, oiio.INT16: 16, oiio.HALF: 16}.get(
                fmt.basetype, 32)
            inp.close()
    except Exception:  # noqa: BLE001 - unknown depth is not a finding
        bits = None
    if bits is None and os.path.splitext(resolved)[1].lower() in (".jpg", ".jpeg", ".bmp", ".gif"):
        bits = 8
    _bits_cache[resolved] = bits
    return bits


def _feeding_textures(conn: Connection, seen=None):
    """UsdUVTexture nodes whose outputs reach ``conn`` (through non-st inputs), with their output."""
    seen = set() if seen is None else seen
    node = conn.node
    if id(node) in seen:
        return []
    seen.add(id(node))
    if node.id == "UsdUVTexture":
        return [(node, conn.output_name)]
    out = []
    for name, value in node.inputs.items():
        if isinstance(value, Connection) and name not in ("st", "in", "uv", "texcoord"):
            out += _feeding_textures(value, seen)
    return out


def _normal_decoding(scale, bias) -> bool:
    """True when scale/bias map [0, 1] onto [−1, 1] per channel (flips allowed: s = ±2, b = −s/2);
    z may also stay in [0, 1] (s = 1, b = 0), an encoding some tools write."""
    try:
        s = np.asarray(scale, dtype=np.float64)[:3]
        b = np.asarray(bias, dtype=np.float64)[:3]
    except (TypeError, ValueError):
        return False
    if s.shape != (3,) or b.shape != (3,):
        return False
    full = (np.abs(np.abs(s) - 2.0) < 1e-4) & (np.abs(b + s / 2.0) < 1e-4)
    z_unit = abs(s[2] - 1.0) < 1e-4 and abs(b[2]) < 1e-4
    return bool(full[0] and full[1] and (full[2] or z_unit))


def _close(values, target, k=3) -> bool:
    if values is None:
        return False
    try:
        return bool(np.allclose(np.asarray(values, dtype=np.float64)[:k], target, atol=1e-4))
    except (TypeError, ValueError):
        return False


def _asset_of(node):
    value = node.inputs.get("file")
    return value if isinstance(value, Asset) else Asset("")


def _inputs_of(graph):
    """(shader path, usd attribute, python name, value) of every layer and surface input."""
    from usdsmits.usd.material import SURFACE_INPUTS

    for k, layer in enumerate(graph.layers):
        path = layer.path or graph.surface_path
        for name, value in layer.inputs.items():
            yield path, f"inputs:{LAYER_INPUTS[name][0]}", name, value, k
        if k:
            yield path, "inputs:presence", "presence", layer.presence, k
    for name, value in graph.surface.items():
        yield graph.surface_path, f"inputs:{SURFACE_INPUTS[name][0]}", name, value, None


def _graph_checks(graph, file):
    out = []
    presence_src, transmission_src = {}, {}
    for prim, attr, name, value, k in _inputs_of(graph):
        if isinstance(value, Connection):
            for node, output in _feeding_textures(value):
                asset = _asset_of(node)
                key = (asset.resolved or asset.path, output if output != "rgb" else "rgb")
                if name == "presence":
                    presence_src.setdefault(key, (prim, attr, node))
                if name == "transmission":
                    transmission_src.setdefault(key, (prim, attr, node))
                if name in DATA_INPUTS:
                    space = node.inputs.get("sourceColorSpace", "auto")
                    bits = _bits(asset.resolved)
                    if space == "sRGB" or (space == "auto" and bits == 8):
                        why = "sourceColorSpace sRGB" if space == "sRGB" else "sourceColorSpace auto on an 8-bit image"
                        out.append(Finding("warning", file, prim, attr,
                                           f"data input fed by {node.path} ({asset.path}) with {why}: "
                                           "it is decoded as color; use sourceColorSpace raw",
                                           "data-color-space"))
                if name in _NORMAL_INPUTS:
                    bits = _bits(asset.resolved)
                    eight = bits == 8 or (bits is None and os.path.splitext(asset.path)[1].lower()
                                          in (".png", ".jpg", ".jpeg", ".tga", ".bmp"))
                    scale = node.inputs.get("scale", (1.0, 1.0, 1.0, 1.0))
                    bias = node.inputs.get("bias", (0.0, 0.0, 0.0, 0.0))
                    if eight and not _normal_decoding(scale, bias):
                        out.append(Finding("warning", file, prim, attr,
                                           f"normal map {node.path} ({asset.path}) is an 8-bit encoding without "
                                           "scale (2, 2, 2, 1) and bias (-1, -1, -1, 0)", "normal-map-encoding"))
                if name == "presence" and _TRANSMISSION_WORDS.search(os.path.basename(asset.path) or node.name):
                    out.append(Finding("warning", file, prim, attr,
                                       f"presence is driven by {node.path} ({asset.path}), named as a transmission "
                                       "map; presence is coverage, not transmission", "presence-transmission"))
                if name == "transmission" and _PRESENCE_WORDS.search(os.path.basename(asset.path) or node.name):
                    out.append(Finding("warning", file, prim, attr,
                                       f"transmission is driven by {node.path} ({asset.path}), named as a "
                                       "presence/opacity mask; transmission is not coverage",
                                       "presence-transmission"))
        elif name in ENERGY_CHEATS:
            arr = np.asarray(value, dtype=np.float64)
            if np.any(arr > 1.0 + 1e-6):
                out.append(Finding("warning", file, prim, attr,
                                   f"{_fmt(value)} above 1 breaks energy conservation (the surface may reflect "
                                   "more light than it receives)", "energy"))
    for key in sorted(set(presence_src) & set(transmission_src), key=str):
        prim, attr, node = presence_src[key]
        tprim, tattr, _ = transmission_src[key]
        out.append(Finding("warning", file, prim, attr,
                           f"presence and transmission (<{tprim}>.{tattr}) are driven by the same texture "
                           f"{key[0]} channel {key[1]}", "presence-transmission"))
    return out


def _fmt(value):
    if isinstance(value, (tuple, list, np.ndarray)):
        return "(" + ", ".join(f"{float(x):g}" for x in value) + ")"
    return f"{float(value):g}"


def _file_of(prim):
    from usdsmits.usd.material import _file_of as f

    return f(prim)


def validate_stage(path) -> list[Finding]:
    """Findings of UsdValidation and the usdsmits checks on the stage at ``path``.

    Raises SmitsError (one line naming the file) when the file cannot be read.
    """
    from pxr import Usd, UsdShade

    stage = open_stage(path)
    root = stage.GetRootLayer()
    root_file = root.realPath or root.identifier
    _register_mtlx_ids(stage)
    findings = _usd_validation(stage, root_file)

    materials = smits_materials(stage)
    for prim in materials:
        try:
            graph = read_material(prim)
        except NetworkError as exc:
            findings.append(Finding("error", exc.file, exc.prim, exc.attribute, exc.what, "smits-network"))
            continue
        except SmitsError as exc:
            findings.append(Finding("error", _file_of(prim), str(prim.GetPath()), "", str(exc), "smits-network"))
            continue
        findings += _graph_checks(graph, _file_of(prim))

    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdShade.Material):
            findings += _terminal_checks(prim)
            findings += _conversion_checks(prim)
        elif prim.IsA(UsdShade.Shader) and UsdShade.Shader(prim).GetShaderId() == "UsdUVTexture":
            authored, resolved, attr = _texture_file(prim)
            if not authored:
                findings.append(Finding("error", _file_of(prim), str(prim.GetPath()), "inputs:file",
                                        "UsdUVTexture without a file", "missing-texture"))
            elif not resolved or not os.path.exists(resolved) and "<UDIM>" not in authored:
                findings.append(Finding("error", _file_of(prim), str(prim.GetPath()), "inputs:file",
                                        f"texture file {authored} not found", "missing-texture"))
    return findings


def _register_mtlx_ids(stage):
    """MaterialX node ids (``ND_*``) used on the stage, added to Sdr from MaterialX's nodedefs (usd-core
    has no usdMtlx); ids that are no MaterialX nodedef stay unknown, so UsdValidation reports them."""
    from pxr import Usd, UsdShade

    ids = set()
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdShade.Shader):
            ident = UsdShade.Shader(prim).GetShaderId()
            if ident and ident.startswith("ND_"):
                ids.add(str(ident))
    if not ids:
        return
    try:
        from usdsmits.converters.mtlx_sdr import register_mtlx_nodes
    except ImportError:  # a source checkout without the installed package layout
        return
    for ident in sorted(ids):
        try:
            register_mtlx_nodes([ident])
        except SmitsError:
            pass


def _terminal_checks(prim):
    from pxr import UsdShade

    out = []
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not name.startswith("outputs:") or name == "outputs:smits:surface":
            continue
        for target in attr.GetConnections():
            src = prim.GetStage().GetPrimAtPath(target.GetPrimPath())
            if src and src.IsA(UsdShade.Shader) and UsdShade.Shader(src).GetShaderId() in (SURFACE_ID, "SmitsLayer"):
                if name == "outputs:smits:displacement" and UsdShade.Shader(src).GetShaderId() == SURFACE_ID:
                    continue
                out.append(Finding("error", _file_of(prim), str(prim.GetPath()), name,
                                   f"drives {UsdShade.Shader(src).GetShaderId()} shader {src.GetPath()}; Smits "
                                   "shaders belong on outputs:smits:surface", "smits-network"))
    return out


def _conversion_checks(prim):
    if "SmitsConversionAPI" not in prim.GetAppliedSchemas():
        return []
    attr = prim.GetAttribute("smits:conversion:sourceDigest")
    recorded = attr.Get() if attr else None
    ctx_attr = prim.GetAttribute("smits:conversion:sourceContext")
    context = (ctx_attr.Get() if ctx_attr else None) or "smits"
    terminal = "outputs:surface" if context == "universal" else f"outputs:{context}:surface"
    if not prim.GetAttribute(terminal):
        return [Finding("error", _file_of(prim), str(prim.GetPath()), "smits:conversion:sourceDigest",
                        f"SmitsConversionAPI names source context {context} but the material has no {terminal}",
                        "stale-conversion")]
    current = network_digest(prim, context)
    if recorded != current:
        what = "no source digest" if not recorded else f"source digest {recorded[:12]}… differs from {current[:12]}…"
        return [Finding("error", _file_of(prim), str(prim.GetPath()), "smits:conversion:sourceDigest",
                        f"derived networks are older than their {context} source ({what}); run usdsmits convert "
                        "--update", "stale-conversion")]
    return []
    attr = prim.GetAttribute("smits:conversion:sourceDigest")
    recorded = attr.Get() if attr else None
    if not prim.GetAttribute("outputs:smits:surface"):
        return [Finding("error", _file_of(prim), str(prim.GetPath()), "smits:conversion:sourceDigest",
                        "SmitsConversionAPI on a material without outputs:smits:surface", "stale-conversion")]
    current = network_digest(prim)
    if recorded != current:
        what = "no source digest" if not recorded else f"source digest {recorded[:12]}… differs from {current[:12]}…"
        return [Finding("error", _file_of(prim), str(prim.GetPath()), "smits:conversion:sourceDigest",
                        f"derived networks are older than their Smits source ({what}); convert again",
                        "stale-conversion")]
    return []
