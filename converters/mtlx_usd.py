"""The ``mtlx`` render context of USD Materials, for usd-core (no usdMtlx) (DESIGN §5).

- :func:`author_mtlx_network`: a :class:`~.mtlx_io.MaterialRecord` (constants, textures, normal
  maps) as Shader prims with MaterialX ids (``ND_open_pbr_surface_surfaceshader``,
  ``ND_image_color3``, ``ND_texcoord_vector2``, ``ND_multiply_color3``, ``ND_normalmap_float``, ...)
  under a Material, authored through Sdf in one ``Sdf.ChangeBlock``, with the Material's
  ``outputs:mtlx:surface`` connected to the surface shader's ``outputs:surface``. Input types
  follow usdMtlx (:data:`.mtlx_sdr.SDF_TYPES`); the ids used are added to Sdr
  (:func:`.mtlx_sdr.register_mtlx_nodes`) so ``pxr.UsdValidation`` passes.
- :func:`read_usd_mtlx`: the mtlx networks of a stage back into records (the network is rebuilt as
  a MaterialX document and read by the same evaluator as ``.mtlx`` files; material-interface and
  NodeGraph connections, as usdMtlx composes them, are followed).
- :func:`mtlx_references` / :func:`read_mtlx_references` / :func:`expand_mtlx_references`: USD
  layers that reference ``.mtlx`` documents (``references = @foo.mtlx@</MaterialX>``) compose to
  nothing in usd-core (with composition errors); the arcs are found in the layer's prim specs
  (variants included) without composing, the documents are read with :func:`.mtlx_io.read_mtlx`,
  and materials are placed where usdMtlx would (``/MaterialX/Materials/<name>`` of the
  document's namespace, re-rooted at the referencing prim).
"""

from __future__ import annotations

import dataclasses
import functools
import os

from usdsmits.errors import SmitsError

from .mtlx_eval import WIDTH
from .mtlx_io import (SURFACE_NODEDEFS, MaterialRecord, NormalMap, Texture, Unresolved, _constant, _mx_name,
                      library, read_mtlx, record_from_params, records_from_document)
from .mtlx_sdr import output_name, register_mtlx_nodes, sdf_type

__all__ = ["author_mtlx_network", "read_usd_mtlx", "read_mtlx_material", "MtlxReference", "mtlx_references",
           "read_mtlx_references", "expand_mtlx_references", "MTLX_TERMINAL"]

MTLX_TERMINAL = "outputs:mtlx:surface"


# ----------------------------------------------------------------------------------------------- authoring


def _gf(value, mtype):
    from pxr import Gf, Sdf

    if mtype in ("color3", "vector3"):
        return Gf.Vec3f(*value)
    if mtype in ("vector2", "color2"):
        return Gf.Vec2f(*value)
    if mtype in ("color4", "vector4"):
        return Gf.Vec4f(*value)
    if mtype == "float":
        return float(value)
    if mtype == "integer":
        return int(value)
    if mtype == "boolean":
        return bool(value)
    if mtype == "filename":
        return Sdf.AssetPath(str(value))
    return str(value)


class _Author:
    def __init__(self, layer, material_path, prefix):
        from pxr import Sdf

        self.layer = layer
        self.mat = Sdf.Path(str(material_path))
        self.prefix = prefix
        self.ids = set()
        self._names = set()
        base = layer.realPath or ""
        self.dir = os.path.dirname(base) if base else ""

    def shader(self, base, ident):
        from pxr import Sdf

        name = _mx_name(f"{self.prefix}{base}")
        stem, n = name, 1
        while name in self._names:
            n += 1
            name = f"{stem}_{n}"
        self._names.add(name)
        path = self.mat.AppendChild(name)
        spec = Sdf.CreatePrimInLayer(self.layer, path)
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "Shader"
        a = spec.attributes.get("info:id") or Sdf.AttributeSpec(spec, "info:id", Sdf.ValueTypeNames.Token,
                                                                 Sdf.VariabilityUniform)
        a.default = ident
        self.ids.add(ident)
        return spec

    @staticmethod
    def attr(spec, name, mtype, value=None, conn=None, colorspace=None):
        from pxr import Sdf

        a = spec.attributes.get(name)
        if a is None:
            a = Sdf.AttributeSpec(spec, name, sdf_type(mtype))
        if value is not None:
            a.default = _gf(value, mtype)
        if conn is not None:
            a.connectionPathList.explicitItems = [conn]
        if colorspace:
            a.SetInfo("colorSpace", colorspace)
        return a

    def out(self, spec, mtype, name="out"):
        self.attr(spec, f"outputs:{name}", mtype)
        return spec.path.AppendProperty(f"outputs:{name}")

    def binary(self, cat, mtype, src, const, base):
        spec = self.shader(base, f"ND_{cat}_{mtype}")
        self.attr(spec, "inputs:in1", mtype, conn=src)
        self.attr(spec, "inputs:in2", mtype, value=const)
        return self.out(spec, mtype)

    def file_value(self, tex: Texture):
        path = tex.file or tex.authored
        if self.dir and os.path.isabs(path):
            rel = os.path.relpath(path, self.dir)
            if not rel.startswith(os.pardir + os.sep + os.pardir + os.sep + os.pardir):
                return "./" + rel.replace(os.sep, "/") if not rel.startswith(".") else rel.replace(os.sep, "/")
        return path

    def texture(self, tex: Texture, mtype, base):
        k = WIDTH[mtype]
        ch = tex.channels
        if len(ch) != k:
            raise SmitsError(f"<{self.mat}>: {base}: a {len(ch)}-channel texture cannot feed a {mtype} input")
        if k == 1 and ch == "r":
            itype, post = "float", None
        elif k == 1 and ch in "gba":
            itype, post = ("color4" if ch == "a" else "color3"), "extract"
        elif set(ch) == {"r"}:
            itype, post = "float", "convert"
        elif ch == "rgba"[:k]:
            itype, post = mtype, None
        else:
            raise SmitsError(f"<{self.mat}>: {base}: channels {ch!r} are not supported")
        img = self.shader(f"{base}_image", f"ND_image_{itype}")
        self.attr(img, "inputs:file", "filename", value=self.file_value(tex), colorspace=tex.colorspace or None)
        for mode in ("uaddressmode", "vaddressmode", "filtertype"):
            default = "linear" if mode == "filtertype" else "periodic"
            if getattr(tex, mode) != default:
                self.attr(img, f"inputs:{mode}", "string", value=getattr(tex, mode))
        uv = self.uv(tex, base)
        if uv is not None:
            self.attr(img, "inputs:texcoord", "vector2", conn=uv)
        src = self.out(img, itype)
        if post == "extract":
            spec = self.shader(f"{base}_extract", f"ND_extract_{itype}")
            self.attr(spec, "inputs:in", itype, conn=src)
            self.attr(spec, "inputs:index", "integer", value="rgba".index(ch))
            src = self.out(spec, mtype)
        elif post == "convert":
            spec = self.shader(f"{base}_convert", f"ND_convert_float_{mtype}")
            self.attr(spec, "inputs:in", "float", conn=src)
            src = self.out(spec, mtype)
        if any(s != 1.0 for s in tex.scale):
            src = self.binary("multiply", mtype, src, tex.scale if k > 1 else tex.scale[0], f"{base}_scale")
        if any(b != 0.0 for b in tex.bias):
            src = self.binary("add", mtype, src, tex.bias if k > 1 else tex.bias[0], f"{base}_bias")
        return src

    def uv(self, tex: Texture, base):
        if isinstance(tex.texcoord, str):
            spec = self.shader(f"{base}_uv", "ND_geompropvalue_vector2")
            self.attr(spec, "inputs:geomprop", "string", value=tex.texcoord)
        elif tex.texcoord != 0 or tex.uv_scale != (1.0, 1.0) or tex.uv_offset != (0.0, 0.0):
            spec = self.shader(f"{base}_uv", "ND_texcoord_vector2")
            self.attr(spec, "inputs:index", "integer", value=int(tex.texcoord))
        else:
            return None
        src = self.out(spec, "vector2")
        if tex.uv_scale != (1.0, 1.0):
            src = self.binary("multiply", "vector2", src, tex.uv_scale, f"{base}_uvscale")
        if tex.uv_offset != (0.0, 0.0):
            src = self.binary("add", "vector2", src, tex.uv_offset, f"{base}_uvoffset")
        return src


@functools.lru_cache(maxsize=None)
def _input_types(ident):
    """{input name: MaterialX type} of the standard library's nodedef ``ident`` (read once: the
    library is loaded once and not modified)."""
    nd = library().getNodeDef(ident)
    return {i.getName(): i.getType() for i in nd.getActiveInputs()}


def author_mtlx_network(layer, material_path, record, model: str | None = None, *, prefix: str = "mtlx_",
                        textures: dict | None = None):
    """Author ``record`` as the ``mtlx`` network of the Material at ``material_path`` in ``layer``.

    ``record``: a MaterialRecord (any model of :data:`.mtlx_io.MODELS`; Unresolved inputs are left
    unset), or OpenPBRParams / StandardSurfaceParams / a dict of inputs (then ``model`` names it, and
    ``textures`` may bind inputs). Shader prims are named ``<prefix><what>`` under the Material
    (created when missing); Shader children named ``<prefix>…`` from an earlier call are removed
    first, so authoring again replaces the network. Returns the surface shader's Sdf.Path.
    """
    from pxr import Sdf

    if not isinstance(record, MaterialRecord):
        record = record_from_params(str(Sdf.Path(str(material_path)).name), record, textures, model)
    elif textures:
        raise SmitsError("textures: only with params; a MaterialRecord carries its own textures")
    ident = SURFACE_NODEDEFS.get(record.model)
    if ident is None:
        raise SmitsError(f"material {record.name}: unknown model {record.model!r}")
    types = _input_types(ident)
    au = _Author(layer, material_path, prefix)
    with Sdf.ChangeBlock():
        mspec = Sdf.CreatePrimInLayer(layer, au.mat)
        mspec.specifier = Sdf.SpecifierDef
        if not mspec.typeName:
            mspec.typeName = "Material"
        for child in list(mspec.nameChildren):   # a previous mtlx network of this material
            if child.name.startswith(prefix) and child.typeName == "Shader":
                del mspec.nameChildren[child.name]
        surf = au.shader(record.model, ident)
        for key, value in record.inputs.items():
            mtype = types.get(key)
            if mtype is None:
                raise SmitsError(f"material {record.name}: {key}: not an input of {record.model}")
            if isinstance(value, Unresolved):
                continue
            if isinstance(value, NormalMap):
                src = au.texture(value.texture, "vector3", key)
                nm = au.shader(f"{key}_normalmap", "ND_normalmap_float")
                au.attr(nm, "inputs:in", "vector3", conn=src)
                if value.scale != 1.0:
                    au.attr(nm, "inputs:scale", "float", value=float(value.scale))
                au.attr(surf, f"inputs:{key}", mtype, conn=au.out(nm, "vector3"))
            elif isinstance(value, Texture):
                au.attr(surf, f"inputs:{key}", mtype, conn=au.texture(value, mtype, key))
            else:
                au.attr(surf, f"inputs:{key}", mtype, value=_constant(f"material {record.name}: {key}", value, mtype))
        out = au.out(surf, "surfaceshader", "surface")
        term = mspec.attributes.get(MTLX_TERMINAL) or Sdf.AttributeSpec(mspec, MTLX_TERMINAL,
                                                                         Sdf.ValueTypeNames.Token)
        term.connectionPathList.explicitItems = [out]
    register_mtlx_nodes(sorted(au.ids))
    return surf.path


# ----------------------------------------------------------------------------------------------- reading


def _file_of(prim):
    for spec in prim.GetPrimStack():
        if spec.layer and spec.layer.realPath:
            return spec.layer.realPath
    layer = prim.GetStage().GetRootLayer()
    return layer.realPath or layer.identifier


def _py(value):
    if hasattr(value, "__len__") and not isinstance(value, str):
        return tuple(float(x) for x in value)
    return value


class _Rebuild:
    """A USD mtlx network rebuilt as a MaterialX document."""

    def __init__(self, file):
        import MaterialX as mx

        self.doc = mx.createDocument()
        self.doc.setDataLibrary(library())
        self.file = file
        self.nodes = {}    # prim path -> mx node
        self.paths = {}    # mx name -> prim path

    def node(self, prim, stack=()):
        from pxr import UsdShade

        key = str(prim.GetPath())
        if key in self.nodes:
            return self.nodes[key]
        if key in stack:
            raise SmitsError(f"{self.file}: <{key}>: cycle in the shading network")
        shader = UsdShade.Shader(prim)
        ident = shader.GetShaderId() if shader else None
        nd = library().getNodeDef(ident) if ident else None
        if nd is None:
            raise SmitsError(f"{self.file}: <{key}>: info:id {ident!r} is not a MaterialX nodedef")
        name = self.doc.createValidChildName(_mx_name(prim.GetName()))
        node = self.doc.addNode(nd.getNodeString(), name, nd.getType())
        node.setNodeDefString(nd.getName())
        self.nodes[key] = node
        self.paths[name] = key
        for inp in shader.GetInputs():
            dinp = nd.getActiveInput(inp.GetBaseName())
            if dinp is None:
                continue
            self.connect(node, dinp, inp, stack + (key,))
        return node

    def connect(self, node, dinp, inp, stack):
        from pxr import UsdShade

        mtype = dinp.getType()
        attrs = inp.GetValueProducingAttributes(False)
        if not attrs:
            return
        attr = attrs[0]
        prim = attr.GetPrim()
        if UsdShade.Output.IsOutput(attr) and prim.IsA(UsdShade.Shader):
            src = self.node(prim, stack)
            mi = node.addInput(dinp.getName(), mtype)
            mi.setNodeName(src.getName())
            outs = src.getNodeDef().getActiveOutputs()
            oname = UsdShade.Output(attr).GetBaseName()
            if len(outs) > 1:
                for o in outs:
                    if output_name(o.getName(), o.getType()) == oname:
                        mi.setOutputString(o.getName())
            return
        if UsdShade.Output.IsOutput(attr):
            return  # an unconnected output: nothing
        value = attr.Get()
        if value is None:
            return
        if mtype == "filename":
            path = value.resolvedPath or value.path
            if not value.resolvedPath and value.path and not os.path.isabs(value.path):
                for spec in attr.GetPropertyStack():
                    if spec.layer and spec.layer.realPath:
                        path = os.path.normpath(os.path.join(os.path.dirname(spec.layer.realPath), value.path))
                        break
            mi = node.setInputValue(dinp.getName(), path, "filename")
            cs = attr.GetColorSpace() if attr.HasColorSpace() else ""
            if cs:
                mi.setColorSpace(str(cs))
            return
        from .mtlx_io import _mx_value

        try:
            node.setInputValue(dinp.getName(), _mx_value(_py(value), mtype), mtype)
        except (TypeError, ValueError):
            raise SmitsError(f"{self.file}: <{attr.GetPath()}>: cannot read {value!r} as {mtype}") from None


def read_mtlx_material(prim, *, missing_textures: str = "error"):
    """The record of a Material prim's ``mtlx`` network, or None when it has none."""
    from pxr import UsdShade

    mat = UsdShade.Material(prim)
    out = mat.GetOutput("mtlx:surface") if mat else None
    if not out:
        return None
    sources, _invalid = out.GetConnectedSources()
    if not sources:
        return None
    src = sources[0].source.GetPrim()
    file = _file_of(prim)
    if src.IsA(UsdShade.NodeGraph) and not src.IsA(UsdShade.Material):
        inner = UsdShade.Output(src.GetAttribute(f"outputs:{sources[0].sourceName}")).GetValueProducingAttributes()
        if not inner:
            return None
        src = inner[0].GetPrim()
    rb = _Rebuild(file)
    shader = rb.node(src)
    rb.doc.addMaterialNode(_mx_name(prim.GetName()), shader)
    recs = records_from_document(rb.doc, file, os.path.dirname(file), missing_textures=missing_textures)
    if not recs:
        return None
    rec = recs[0]
    rec.name = prim.GetName()
    rec.shader = rb.paths.get(rec.shader, rec.shader)
    rec.inputs = {k: _back(v, rb.paths) for k, v in rec.inputs.items()}
    return rec


def _back(value, paths):
    if isinstance(value, Texture):
        return dataclasses.replace(value, node=paths.get(value.node, value.node))
    if isinstance(value, NormalMap):
        return dataclasses.replace(value, texture=_back(value.texture, paths), node=paths.get(value.node, value.node))
    if isinstance(value, Unresolved):
        return dataclasses.replace(value, nodes=tuple(paths.get(n, n) for n in value.nodes))
    return value


def read_usd_mtlx(stage_or_path, *, missing_textures: str = "error") -> dict:
    """{material prim path: MaterialRecord} of every Material with an ``outputs:mtlx:surface`` network."""
    from pxr import Usd, UsdShade

    if isinstance(stage_or_path, Usd.Stage):
        stage = stage_or_path
    else:
        from usdsmits.usd.validate import open_stage

        stage = open_stage(stage_or_path)
    out = {}
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdShade.Material):
            rec = read_mtlx_material(prim, missing_textures=missing_textures)
            if rec is not None:
                out[str(prim.GetPath())] = rec
    return out


# ----------------------------------------------------------------------------------------------- .mtlx arcs


@dataclasses.dataclass(frozen=True)
class MtlxReference:
    """A reference or payload to a ``.mtlx`` document authored on ``prim_path`` of ``layer``."""

    layer: str
    spec_path: str       # the prim spec holding the arc (may include a variant selection)
    prim_path: str       # the composed prim path (variant selections stripped)
    asset: str           # as authored
    file: str            # resolved against the layer ('' when it does not resolve)
    target: str          # the referenced prim in the document's usdMtlx namespace ('/MaterialX' by default)
    kind: str            # 'reference' or 'payload'


def _open_layer(layer_or_path):
    from pxr import Sdf

    if isinstance(layer_or_path, Sdf.Layer):
        return layer_or_path
    path = os.fspath(layer_or_path)
    if not os.path.isfile(path):
        raise SmitsError(f"{path}: no such file")
    layer = Sdf.Layer.FindOrOpen(path)
    if layer is None:
        raise SmitsError(f"{path}: cannot open the layer")
    return layer


def _items(list_op):
    seen = []
    for field in ("explicitItems", "prependedItems", "appendedItems", "addedItems"):
        for item in getattr(list_op, field, []) or []:
            seen.append((field, item))
    return seen


def mtlx_references(layer_or_path) -> list:
    """The ``.mtlx`` references and payloads authored in a layer (found in its specs; nothing composes)."""
    from pxr import Sdf

    layer = _open_layer(layer_or_path)
    found = []

    def visit(path):
        if not (path.IsPrimPath() or path.IsPrimVariantSelectionPath()):
            return
        spec = layer.GetPrimAtPath(path)
        if spec is None:
            return
        for kind, list_op in (("reference", spec.referenceList), ("payload", spec.payloadList)):
            for _field, item in _items(list_op):
                asset = item.assetPath
                if not asset or not asset.lower().split("?")[0].endswith(".mtlx"):
                    continue
                resolved = Sdf.ComputeAssetPathRelativeToLayer(layer, asset)
                if resolved and not os.path.isfile(resolved):
                    resolved = ""
                target = str(item.primPath) if item.primPath and not item.primPath.isEmpty else "/MaterialX"
                found.append(MtlxReference(layer.realPath or layer.identifier, str(path),
                                           str(path.StripAllVariantSelections()), asset, resolved or "", target,
                                           kind))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return sorted(set(found), key=lambda r: (r.prim_path, r.asset, r.spec_path))


def read_mtlx_references(layer_or_path, *, missing_textures: str = "error") -> dict:
    """{composed material path: MaterialRecord} for the materials the layer's ``.mtlx`` arcs bring in.

    A referenced document that does not exist raises SmitsError naming the layer and the asset.
    """
    from pxr import Sdf

    layer = _open_layer(layer_or_path)
    out = {}
    for ref in mtlx_references(layer):
        if not ref.file:
            raise SmitsError(f"{ref.layer}: <{ref.spec_path}>: referenced MaterialX document {ref.asset} not found")
        target = Sdf.Path(ref.target)
        for rec in read_mtlx(ref.file, missing_textures=missing_textures):
            mpath = Sdf.Path("/MaterialX/Materials").AppendChild(_mx_name(rec.name))
            if not mpath.HasPrefix(target):
                continue
            composed = mpath.ReplacePrefix(target, Sdf.Path(ref.prim_path))
            out.setdefault(str(composed), rec)
    return out


def expand_mtlx_references(layer_or_path, dst_layer=None, *, strip: bool = True,
                           missing_textures: str = "error") -> dict:
    """Author the materials of the layer's ``.mtlx`` arcs as real mtlx networks (where usdMtlx puts them).

    ``dst_layer``: where to author (default: the layer itself). ``strip``: remove the ``.mtlx`` arcs
    from the source layer (edited in memory; save it yourself). Missing ancestors of a material are
    defined as Scopes. Returns {material path: MaterialRecord}.
    """
    from pxr import Sdf

    layer = _open_layer(layer_or_path)
    dst = layer if dst_layer is None else dst_layer
    records = read_mtlx_references(layer, missing_textures=missing_textures)
    refs = mtlx_references(layer)
    with Sdf.ChangeBlock():
        if strip:
            for ref in refs:
                spec = layer.GetPrimAtPath(ref.spec_path)
                list_op = spec.referenceList if ref.kind == "reference" else spec.payloadList
                for field in ("explicitItems", "prependedItems", "appendedItems"):
                    items = list(getattr(list_op, field))
                    kept = [i for i in items if i.assetPath != ref.asset]
                    if len(kept) != len(items):
                        setattr(list_op, field, kept)
    for path in sorted(records):
        p = Sdf.Path(path).GetParentPath()
        while p != Sdf.Path.absoluteRootPath:
            spec = Sdf.CreatePrimInLayer(dst, p)
            if spec.specifier != Sdf.SpecifierDef:
                spec.specifier = Sdf.SpecifierDef
            p = p.GetParentPath()
        author_mtlx_network(dst, path, records[path])
    return records

