"""MaterialX's own shading-model translation, folded to values (DESIGN §6: benchmark reference).

MaterialX translates Standard Surface to UsdPreviewSurface with the graph
``libraries/bxdf/translation/standard_surface_to_usd.mtlx``
(``ND_standard_surface_to_UsdPreviewSurface``): ``ShaderTranslator.translateAllMaterials(doc,
"UsdPreviewSurface")`` replaces the shader by a UsdPreviewSurface whose inputs are connected to that
graph's outputs. The graph is constant arithmetic, so :func:`materialx_translate_standard_surface_to_preview`
folds it with the reader's evaluator (:mod:`.mtlx_eval`) to a :class:`PreviewSurfaceParams`:
diffuseColor = mix(base·base_color, subsurface_color, subsurface) · mix(1, coat_color, coat),
metallic = metalness, roughness = specular_roughness, clearcoat = dot(coat·coat_color, 1/3),
clearcoatRoughness = coat_roughness, emissiveColor = emission·emission_color · coat attenuation,
opacity = mean(opacity), ior = specular_IOR (the normal output is not a BSDF parameter).
"""

from __future__ import annotations

import dataclasses

from usdsmits.errors import SmitsError

from .mtlx_io import _constant, _mx_value, _nodedef_types, library, records_from_document, record_params
from .preview_surface import PreviewSurfaceParams
from .standard_surface import StandardSurfaceParams

__all__ = ["materialx_translate_standard_surface_to_preview", "translate_document"]


def translate_document(doc, dest: str = "UsdPreviewSurface"):
    """Run MaterialX's ShaderTranslator on every material of ``doc`` (in place) and return it."""
    from MaterialX import PyMaterialXGenShader as gen_shader

    if doc.getDataLibrary() is None:
        doc.setDataLibrary(library())
    try:
        gen_shader.ShaderTranslator.create().translateAllMaterials(doc, dest)
    except Exception as exc:  # noqa: BLE001 - MaterialX ExceptionShaderGenError
        raise SmitsError(f"MaterialX translation to {dest} failed ({' '.join(str(exc).split())})") from None
    return doc


def materialx_translate_standard_surface_to_preview(params: StandardSurfaceParams) -> PreviewSurfaceParams:
    """UsdPreviewSurface values MaterialX's translation graph gives for constant Standard Surface ``params``."""
    import MaterialX as mx

    if not isinstance(params, StandardSurfaceParams):
        raise SmitsError(f"params: expected StandardSurfaceParams, got {type(params).__name__}")
    doc = mx.createDocument()
    doc.setDataLibrary(library())
    types = _nodedef_types("standard_surface")
    shader = doc.addNode("standard_surface", "SR_translate", "surfaceshader")
    for f in dataclasses.fields(params):
        mtype = types[f.name]
        value = _constant(f"StandardSurfaceParams.{f.name}", getattr(params, f.name), mtype)
        shader.setInputValue(f.name, _mx_value(value, mtype), mtype)
    doc.addMaterialNode("M_translate", shader)
    translate_document(doc)
    recs = records_from_document(doc, "<standard_surface_to_UsdPreviewSurface>", "")
    if not recs or recs[0].model != "UsdPreviewSurface":
        raise SmitsError("MaterialX translation did not produce a UsdPreviewSurface")
    result = record_params(recs[0])
    if result.dropped and any("procedural" in d for d in result.dropped):
        raise SmitsError("the translation graph did not fold: " + "; ".join(result.dropped))
    return result.params
