"""MaterialX node ids in Sdr for usd-core, which has no usdMtlx (DESIGN §5).

``pxr.UsdValidation``'s ``usdShadeValidators:ShaderSdrCompliance`` looks a Shader's ``info:id`` up
with ``SdrRegistry::GetShaderNodeByIdentifier`` and checks each authored input's Sdf type against
the Sdr property's ``GetTypeAsSdfType()``; an id Sdr does not know is an error. usd-core discovers
no MaterialX nodes, and Sdr discovery plugins cannot be written in Python, so
:func:`register_mtlx_nodes` builds shader definitions from MaterialX's own nodedefs, the way
``usdsmits.usd.registration`` registers the Smits nodes: an anonymous USD layer with one ``Shader``
prim per nodedef (named by the nodedef, ``info:implementationSource = "sourceAsset"``,
``info:mtlx:sourceAsset`` = the library ``.mtlx`` defining it, typed inputs and outputs with the
nodedef defaults), then ``UsdShade.ShaderDefUtils.GetDiscoveryResults`` +
``Sdr.Registry().AddDiscoveryResult``. Sdr parses them lazily with usdShade's shader-def parser,
which reopens the layer by identifier, so the layers are kept alive for the process.

Types follow usdMtlx (``UsdMtlxGetUsdType``): boolean→bool, integer→int, float→float,
color3→color3f, color4→color4f, vector2→float2, vector3→float3, vector4→float4,
matrix33→matrix3d, matrix44→matrix4d, string→string, filename→asset, everything else (shader,
closure, material types) → token. A ``surfaceshader`` / ``displacementshader`` / ``volumeshader``
output ``out`` is named ``surface`` / ``displacement`` / ``volume`` as usdMtlx does. Source type
``mtlx``.
"""

from __future__ import annotations

import threading

from usdsmits.errors import SmitsError

__all__ = ["register_mtlx_nodes", "SDF_TYPES", "sdf_type", "output_name", "SOURCE_TYPE"]

SOURCE_TYPE = "mtlx"
SDF_TYPES = {"boolean": "bool", "integer": "int", "float": "float", "color3": "color3f", "color4": "color4f",
             "vector2": "float2", "vector3": "float3", "vector4": "float4", "matrix33": "matrix3d",
             "matrix44": "matrix4d", "string": "string", "filename": "asset", "color2": "float2",
             "floatarray": "float[]", "integerarray": "int[]", "color3array": "color3f[]",
             "stringarray": "string[]"}
_SHADER_OUTPUTS = {"surfaceshader": "surface", "displacementshader": "displacement", "volumeshader": "volume"}

_lock = threading.RLock()
_layers = []          # anonymous shader-def layers; Sdr reopens them by identifier when it parses
_registered: set = set()


def sdf_type(mtype: str):
    """Sdf value type name of a MaterialX type (usdMtlx's mapping)."""
    from pxr import Sdf

    return Sdf.ValueTypeNames.Find(SDF_TYPES.get(mtype, "token"))


def output_name(nodedef_output_name: str, mtype: str) -> str:
    """USD output name of a nodedef output (``out`` of a surfaceshader is ``surface``)."""
    if nodedef_output_name == "out" and mtype in _SHADER_OUTPUTS:
        return _SHADER_OUTPUTS[mtype]
    return nodedef_output_name


def _usd_value(inp, mtype):
    from pxr import Gf, Sdf

    from .mtlx_eval import to_python

    if not inp.hasAttribute("value"):
        return None
    try:
        v = to_python(inp.getValue())
    except Exception:  # noqa: BLE001
        return None
    if v is None:
        return None
    try:
        if mtype in ("color3", "vector3"):
            return Gf.Vec3f(*v)
        if mtype in ("vector2", "color2"):
            return Gf.Vec2f(*v)
        if mtype in ("color4", "vector4"):
            return Gf.Vec4f(*v)
        if mtype == "float":
            return float(v)
        if mtype == "integer":
            return int(v)
        if mtype == "boolean":
            return bool(v)
        if mtype == "string":
            return str(v)
        if mtype == "filename":
            return Sdf.AssetPath(str(v))
    except (TypeError, ValueError):
        return None
    return None


def _known_ids(registry):
    fn = getattr(registry, "GetShaderNodeIdentifiers", None) or registry.GetNodeIdentifiers
    return set(fn())


def register_mtlx_nodes(node_ids=None) -> tuple:
    """Add MaterialX nodedefs to Sdr (all of the standard libraries when ``node_ids`` is None).

    Ids Sdr already knows (from an earlier call, or a usdMtlx build) are skipped. Returns the ids
    added by this call. An id that is not a nodedef of the MaterialX libraries raises SmitsError.
    """
    from pxr import Sdf, Sdr, Usd, UsdShade

    from .mtlx_io import library

    lib = library()
    with _lock:
        if node_ids is None:
            wanted = [nd.getName() for nd in lib.getNodeDefs()]
        else:
            wanted = list(dict.fromkeys(str(i) for i in node_ids))
        todo = [i for i in wanted if i not in _registered]
        if not todo:
            return ()
        registry = Sdr.Registry()
        known = _known_ids(registry)
        todo = [i for i in todo if i not in known]
        defs = []
        for ident in todo:
            nd = lib.getNodeDef(ident)
            if nd is None:
                raise SmitsError(f"{ident}: not a nodedef of the MaterialX libraries")
            defs.append(nd)
        if not defs:
            _registered.update(wanted)
            return ()
        layer = Sdf.Layer.CreateAnonymous("usdsmits_mtlx_shaderDefs.usda")
        with Sdf.ChangeBlock():
            for nd in defs:
                _define(layer, nd)
        stage = Usd.Stage.Open(layer)
        added = []
        for nd in defs:
            shader = UsdShade.Shader(stage.GetPrimAtPath("/" + nd.getName()))
            results = UsdShade.ShaderDefUtils.GetDiscoveryResults(shader, layer.identifier)
            if not results:
                raise SmitsError(f"{nd.getName()}: the generated shader definition gives no Sdr discovery result")
            for result in results:
                registry.AddDiscoveryResult(result)
            added.append(nd.getName())
        _layers.append((layer, stage))
        _registered.update(wanted)
        return tuple(added)


def _define(layer, nd):
    from pxr import Sdf

    from .mtlx_io import library_dir

    ps = Sdf.CreatePrimInLayer(layer, "/" + nd.getName())
    ps.specifier = Sdf.SpecifierDef
    ps.typeName = "Shader"
    meta = {"role": "", "help": f"MaterialX {nd.getNodeString()} ({nd.getName()})"}
    if nd.getNodeGroup():
        meta["role"] = nd.getNodeGroup()
    ps.SetInfo("sdrMetadata", {k: v for k, v in meta.items() if v})
    a = Sdf.AttributeSpec(ps, "info:id", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
    a.default = nd.getName()
    a = Sdf.AttributeSpec(ps, "info:implementationSource", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
    a.default = "sourceAsset"
    a = Sdf.AttributeSpec(ps, f"info:{SOURCE_TYPE}:sourceAsset", Sdf.ValueTypeNames.Asset, Sdf.VariabilityUniform)
    a.default = Sdf.AssetPath(nd.getSourceUri() or f"{library_dir()}/libraries/stdlib/stdlib_defs.mtlx")
    for inp in nd.getActiveInputs():
        mtype = inp.getType()
        spec = Sdf.AttributeSpec(ps, "inputs:" + inp.getName(), sdf_type(mtype))
        value = _usd_value(inp, mtype)
        if value is not None:
            spec.default = value
    for out in nd.getActiveOutputs():
        Sdf.AttributeSpec(ps, "outputs:" + output_name(out.getName(), out.getType()), sdf_type(out.getType()))
