"""usdsmits.convert and the ``convert`` verb: every direction on the examples and the corpus,
validated outputs, provenance, --update, and bad input."""

import json
import os
import shutil

import numpy as np
import pytest

import usdsmits  # noqa: F401  (registers the Sdr nodes)
from usdsmits import SmitsError
from usdsmits.cli.main import main
from usdsmits.conversion import convert
from usdsmits.usd.validate import validate_stage

from pxr import Sdf, Usd, UsdShade  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
EXAMPLES = os.path.join(os.path.dirname(HERE), "examples", "materials")
from corpus_path import CORPUS  # noqa: E402
CAR_KIT = os.path.join(CORPUS, "full_assets", "Vehicles", "USD_Mini_Car_Kit")
MTLX_TEST = os.path.join(CORPUS, "test_assets", "MaterialXTest")
needs_corpus = pytest.mark.skipif(not os.path.isdir(CORPUS), reason="../shared/corpus is not present")
RES = 16  # texel grid of textured conversions in tests (the product default is up to 2048)


def _errors(path):
    return [f for f in validate_stage(path) if f.severity == "error"]


def _new_errors(source, output):
    """Errors of the output that the input did not already have (same prim and attribute)."""
    before = {(f.prim, f.attribute, f.check) for f in _errors(source)}
    return [f for f in _errors(output) if (f.prim, f.attribute, f.check) not in before]


def _contexts(prim):
    out = set()
    for name, ctx in (("outputs:smits:surface", "smits"), ("outputs:mtlx:surface", "mtlx"),
                      ("outputs:surface", "universal")):
        attr = prim.GetAttribute(name)
        if attr and attr.HasAuthoredConnections():
            out.add(ctx)
    return out


@pytest.mark.parametrize("name", ["copper", "dusty_copper", "lacquered_bumped_copper", "leaf"])
def test_examples_convert_to_both_targets_and_validate(tmp_path, name):
    src = os.path.join(EXAMPLES, f"{name}.usda")
    before = open(src, "rb").read()
    out = tmp_path / "sub" / f"{name}_converted.usda"
    out.parent.mkdir()
    rep = convert(src, out, report=tmp_path / "r.json", max_resolution=RES)
    assert open(src, "rb").read() == before  # the input is never touched
    assert not _errors(str(out))
    stage = Usd.Stage.Open(str(out))
    for m in rep.converted:
        prim = stage.GetPrimAtPath(m.path)
        assert _contexts(prim) == {"smits", "mtlx", "universal"}
        assert "SmitsConversionAPI" in prim.GetAppliedSchemas()
        assert prim.GetAttribute("smits:conversion:sourceContext").Get() == "smits"
        assert set(m.targets) == {"preview", "mtlx"}
        for t in m.targets.values():
            assert set(t.errors) >= {"albedo_rmse", "bsdf_rel_l1", "sphere_rmse"}
            assert all(np.isfinite(t.errors[k]) for k in ("albedo_rmse", "bsdf_rel_l1", "sphere_rmse"))
        # the mtlx network reads back as OpenPBR and the preview network as UsdPreviewSurface
        from usdsmits.converters import mtlx_usd, preview_usd

        assert mtlx_usd.read_mtlx_material(prim).model == "open_pbr_surface"
        assert preview_usd.preview_record_from_material(prim) is not None
        for tex in m.targets["preview"].textures:
            assert os.path.isfile(tex)
    data = json.load(open(tmp_path / "r.json"))
    assert data["materials"][0]["targets"]["preview"]["model"] == "UsdPreviewSurface"
    assert data["converter_version"].startswith("usdsmits ")


def test_standard_surface_model_and_mtlx_document(tmp_path):
    src = os.path.join(EXAMPLES, "copper.usda")
    out = tmp_path / "c.usda"
    rep = convert(src, out, mtlx_model="standard_surface", mtlx_dir=tmp_path / "mx")
    stage = Usd.Stage.Open(str(out))
    from usdsmits.converters import mtlx_io, mtlx_usd

    prim = stage.GetPrimAtPath(rep.materials[0].path)
    assert mtlx_usd.read_mtlx_material(prim).model == "standard_surface"
    doc_path = tmp_path / "mx" / "c.mtlx"
    assert rep.documents == [str(doc_path)]
    recs = mtlx_io.read_mtlx(str(doc_path))
    assert [r.model for r in recs] == ["standard_surface"]
    doc = mtlx_io.read_mtlx_document(str(doc_path))
    ok, message = doc.validate()
    assert ok, message
    assert mtlx_io.generate_code(str(doc_path), "glsl")


def test_fitted_preview_beats_copying_values_on_the_examples(tmp_path):
    """The converted UsdPreviewSurface is closer to the Smits source than a value copy."""
    from usdsmits.converters import fit
    from usdsmits.patterns import ShadingPoints
    from usdsmits.usd.material import read_material, smits_materials

    for name in ("copper", "dusty_copper", "lacquered_bumped_copper"):
        stage = Usd.Stage.Open(os.path.join(EXAMPLES, f"{name}.usda"))
        stack = read_material(smits_materials(stage)[0]).evaluate(ShadingPoints(st=[[0.3, 0.6]]))
        fitted, _ = fit.smits_to_preview(stack, exact=False)
        copied = fit.copy_to_preview(stack)
        e_fit = fit.conversion_errors(stack, fitted, exact=False)["bsdf_rel_l1"]
        e_copy = fit.conversion_errors(stack, copied, exact=False)["bsdf_rel_l1"]
        assert e_fit < e_copy, name


def test_preview_round_trip_reads_only_the_smits_network(tmp_path):
    """UsdPreviewSurface → Smits → UsdPreviewSurface changes the lit sphere by < 2 % (constant
    materials), and the way back sees nothing but the Smits network."""
    from usdsmits.converters import fit, preview_usd
    from usdsmits.converters.preview_surface import PreviewSurfaceParams
    from usdsmits.usd.material import read_material, write_material

    cases = {"plastic": PreviewSurfaceParams(diffuse_color=(0.6, 0.1, 0.1), roughness=0.4),
             "metal": PreviewSurfaceParams(diffuse_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.3),
             "rough": PreviewSurfaceParams(diffuse_color=(0.3, 0.5, 0.3), roughness=0.8)}
    src = tmp_path / "p.usda"
    layer = Sdf.Layer.CreateNew(str(src))
    layer.defaultPrim = "Looks"
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    for name, params in cases.items():
        preview_usd.author_preview_network(layer, f"/Looks/{name}", params)
    layer.Save()
    mid = tmp_path / "mid.usda"
    convert(src, mid, to=("preview",))
    # keep only the Smits networks: a new stage with them alone
    only = tmp_path / "only.usda"
    st_mid = Usd.Stage.Open(str(mid))
    st_only = Usd.Stage.CreateNew(str(only))
    st_only.SetMetadata("upAxis", "Y")
    st_only.SetMetadata("metersPerUnit", 1.0)
    for name in cases:
        write_material(st_only, f"/Looks/{name}", read_material(st_mid.GetPrimAtPath(f"/Looks/{name}")))
    st_only.SetDefaultPrim(st_only.GetPrimAtPath("/Looks"))
    st_only.Save()
    back = tmp_path / "back.usda"
    convert(only, back, to=("preview",))
    st_back = Usd.Stage.Open(str(back))
    for name, params in cases.items():
        rec = preview_usd.preview_record_from_material(st_back.GetPrimAtPath(f"/Looks/{name}"))
        again = preview_usd.constant_params(rec)
        a = fit.sphere_render(fit.model(params, exact=False))
        b = fit.sphere_render(fit.model(again, exact=False))
        inside = np.any(a > 0, axis=-1)
        rmse = np.sqrt(np.mean((a[inside] - b[inside]) ** 2)) / np.mean(a[inside])
        assert rmse < 0.02, (name, rmse)


@needs_corpus
def test_referenced_materials_keep_bindings_and_textures_from_another_folder(tmp_path):
    src = os.path.join(CAR_KIT, "assets", "wheels", "wheelRed", "asset", "wheelRedAsset.usda")
    out = tmp_path / "elsewhere" / "wheel.usda"
    out.parent.mkdir()
    rep = convert(src, out, report=tmp_path / "r.json", max_resolution=RES)
    assert len(rep.converted) == 3
    assert not _new_errors(src, str(out))
    stage = Usd.Stage.Open(str(out))
    source = Usd.Stage.Open(src)
    assert {str(p.GetPath()) for p in source.Traverse()} <= {str(p.GetPath()) for p in stage.Traverse()}
    for m in rep.converted:
        prim = stage.GetPrimAtPath(m.path)
        assert m.source_context == "universal"
        assert _contexts(prim) == {"smits", "mtlx", "universal"}
    bound = 0
    for prim in stage.Traverse():
        if prim.GetTypeName() in ("Mesh", "GeomSubset"):
            mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
            if mat:
                bound += 1
                assert mat.GetPrim().GetAttribute("outputs:smits:surface").HasAuthoredConnections()
    assert bound >= 3


@needs_corpus
@pytest.mark.parametrize("rel", [
    "test_assets/MaterialXTest/basic.usda",
    "test_assets/TextureTransformTest/TextureTransformTest.usd",
    "test_assets/NormalsTextureBiasAndScale/NormalsTextureBiasAndScale.usda",
])
def test_corpus_files_convert_without_new_validation_errors(tmp_path, rel):
    src = os.path.join(CORPUS, rel)
    out = tmp_path / "out.usda"
    rep = convert(src, out, max_resolution=RES)
    assert rep.converted
    assert not _new_errors(src, str(out))


@needs_corpus
def test_mtlx_document_to_usd(tmp_path):
    src = os.path.join(MTLX_TEST, "usd_preview_surface_plastic.mtlx")
    out = tmp_path / "plastic.usda"
    rep = convert(src, out)
    assert len(rep.converted) == 1
    assert not _errors(str(out))
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath(rep.materials[0].path)
    assert _contexts(prim) == {"smits", "mtlx", "universal"}
    assert prim.GetAttribute("smits:conversion:sourceContext").Get() == "mtlx"


def test_stale_networks_are_flagged_and_update_refreshes_only_them(tmp_path):
    one = tmp_path / "two.usda"
    stage = Usd.Stage.CreateNew(str(one))
    stage.SetMetadata("upAxis", "Y")
    stage.SetMetadata("metersPerUnit", 1.0)
    from usdsmits.usd.material import LayerRecord, MaterialGraph, write_material

    for name, rough in (("A", 0.3), ("B", 0.6)):
        rec = LayerRecord()
        rec.inputs["roughness"] = rough
        write_material(stage, f"/Looks/{name}", MaterialGraph([rec], path=f"/Looks/{name}"))
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Looks"))
    stage.Save()
    conv = tmp_path / "conv.usda"
    convert(one, conv)
    assert not _errors(str(conv))
    # an artist edits the Smits source of A in the converted file
    edited = Usd.Stage.Open(str(conv))
    edited.GetPrimAtPath("/Looks/A/SmitsSurface").GetAttribute("inputs:roughness").Set(0.9)
    edited.Save()
    stale = [f for f in validate_stage(str(conv)) if f.check == "stale-conversion"]
    assert [f.prim for f in stale] == ["/Looks/A"]
    fresh = tmp_path / "fresh.usda"
    rep = convert(conv, fresh, update=True)
    status = {m.path: m.status for m in rep.materials}
    assert status == {"/Looks/A": "converted", "/Looks/B": "up-to-date"}
    assert not [f for f in validate_stage(str(fresh)) if f.check == "stale-conversion"]
    fresh_stage = Usd.Stage.Open(str(fresh))
    def rough(name):
        return fresh_stage.GetPrimAtPath(f"/Looks/{name}/PreviewSurface").GetAttribute("inputs:roughness").Get()
    assert rough("A") > rough("B")  # A (now Smits roughness 0.9) was refitted, rougher than B (0.6)


def test_refuses_to_overwrite_the_input(tmp_path, capsys):
    src = tmp_path / "c.usda"
    shutil.copy(os.path.join(EXAMPLES, "copper.usda"), src)
    before = src.read_bytes()
    with pytest.raises(SmitsError, match="refusing to write over the input"):
        convert(src, src)
    assert main(["convert", str(src), "-o", str(src)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing" in err
    assert src.read_bytes() == before


def _bad_mtlx(tmp_path, text, name="bad.mtlx"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("case", ["unparsable", "unknown_nodedef", "cycle"])
def test_bad_mtlx_gives_one_line_and_exit_2(tmp_path, capsys, case):
    texts = {
        "unparsable": "<materialx version='1.39'><surfacematerial name='M' type='material'",
        "unknown_nodedef": """<?xml version="1.0"?>
<materialx version="1.39">
  <no_such_surface name="S" type="surfaceshader"/>
  <surfacematerial name="M" type="material"><input name="surfaceshader" type="surfaceshader" nodename="S"/></surfacematerial>
</materialx>""",
        "cycle": """<?xml version="1.0"?>
<materialx version="1.39">
  <multiply name="a" type="float"><input name="in1" type="float" nodename="b"/><input name="in2" type="float" value="1"/></multiply>
  <multiply name="b" type="float"><input name="in1" type="float" nodename="a"/><input name="in2" type="float" value="1"/></multiply>
  <open_pbr_surface name="S" type="surfaceshader"><input name="base_weight" type="float" nodename="a"/></open_pbr_surface>
  <surfacematerial name="M" type="material"><input name="surfaceshader" type="surfaceshader" nodename="S"/></surfacematerial>
</materialx>""",
    }
    src = _bad_mtlx(tmp_path, texts[case])
    out = tmp_path / "out.usda"
    assert main(["convert", str(src), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(src) in err, err
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".out")]


def test_missing_texture_falls_back_with_a_report(tmp_path):
    from usdsmits.converters import preview_usd

    src = tmp_path / "m.usda"
    layer = Sdf.Layer.CreateNew(str(src))
    layer.defaultPrim = "Looks"
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    binding = preview_usd.TextureBinding("./missing.png", "rgb", fallback=(0.2, 0.4, 0.6, 1.0), found=False)
    preview_usd.author_preview_network(layer, "/Looks/M", {"roughness": 0.5}, {"diffuse_color": binding})
    layer.Save()
    out = tmp_path / "o.usda"
    with pytest.warns(UserWarning):
        rep = convert(src, out, max_resolution=RES)
    m = rep.materials[0]
    assert m.status == "converted"
    assert "missing.png" in m.reason or any("missing" in d for t in m.targets.values() for d in t.dropped)


def test_convert_cli_writes_the_report(tmp_path, capsys):
    out = tmp_path / "c.usda"
    report = tmp_path / "r.json"
    assert main(["convert", os.path.join(EXAMPLES, "copper.usda"), "-o", str(out), "--to", "preview",
                 "--report", str(report)]) == 0
    data = json.loads(report.read_text())
    (m,) = data["materials"]
    assert set(m["targets"]) == {"preview"} and m["source_model"] == "SmitsSurface"
    assert "converted 1 material" in capsys.readouterr().out


def test_materials_fitted_together_report_their_own_dropped_features(tmp_path):
    """Constant materials are fitted in one batch; each keeps its own figures and dropped list."""
    from usdsmits.usd.material import LayerRecord, MaterialGraph, write_material

    src = tmp_path / "many.usda"
    stage = Usd.Stage.CreateNew(str(src))
    stage.SetMetadata("upAxis", "Y")
    stage.SetMetadata("metersPerUnit", 1.0)
    for name, aniso in (("Plain", 0.0), ("Brushed", 0.6), ("Plain2", 0.0)):
        rec = LayerRecord()
        rec.inputs.update(roughness=0.4, metallic=1.0, anisotropy=aniso)
        write_material(stage, f"/Looks/{name}", MaterialGraph([rec], path=f"/Looks/{name}"))
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Looks"))
    stage.Save()
    rep = convert(src, tmp_path / "out.usda")
    drops = {m.path: m.targets["preview"].dropped for m in rep.materials}
    assert "anisotropy" in drops["/Looks/Brushed"]
    assert "anisotropy" not in drops["/Looks/Plain"] and "anisotropy" not in drops["/Looks/Plain2"]
    # the same figures as converting the material alone
    from usdsmits.converters import fit
    alone = fit.conversion_errors_batch(MaterialGraph([LayerRecord(inputs={**LayerRecord().inputs, "roughness": 0.4,
                                                                            "metallic": 1.0, "anisotropy": 0.6})],
                                                      path="/x").to_stack(),
                                        fit.smits_to_preview(MaterialGraph([LayerRecord(inputs={
                                            **LayerRecord().inputs, "roughness": 0.4, "metallic": 1.0,
                                            "anisotropy": 0.6})], path="/x").to_stack(), exact=False)[0],
                                        exact=False)
    got = rep.material("/Looks/Brushed").targets["preview"].errors
    assert abs(got["bsdf_rel_l1"] - float(alone["bsdf_rel_l1"][0])) < 1e-6


def test_constant_materialx_source_to_preview_is_fitted_against_the_source(tmp_path):
    """A constant Standard Surface document → UsdPreviewSurface: the report names the route the fit
    took (fit.mx_to_preview) and its errors are against the Standard Surface source, at most those of
    the route through the Smits network; the authored values are the fit's."""
    import MaterialX as mx

    from converters import fit as F
    from converters.standard_surface import StandardSurfaceParams

    doc = mx.createDocument()
    sh = doc.addNode("standard_surface", "SR_red", "surfaceshader")
    sh.setInputValue("base_color", mx.Color3(0.6, 0.08, 0.05), "color3")
    sh.setInputValue("specular_roughness", 0.3, "float")
    doc.addMaterialNode("M_red", sh)
    src = tmp_path / "red.mtlx"
    mx.writeToXmlFile(doc, str(src))
    out = tmp_path / "red.usda"
    rep = convert(src, out)
    assert not _errors(str(out))
    tr = rep.materials[0].targets["preview"]
    assert tr.route in ("smits", "direct")
    ss = StandardSurfaceParams(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3)
    fitted, _, route = F.mx_to_preview(ss, exact=False)
    assert tr.route == route[0]
    via = F.smits_to_preview(F.standard_surface_to_smits(ss)[0], exact=False)[0]
    e_via = F.conversion_errors_batch(ss, via, exact=False)["bsdf_rel_l1"][0]
    assert tr.errors["bsdf_rel_l1"] <= e_via + 1e-9
    np.testing.assert_allclose(tr.errors["bsdf_rel_l1"],
                               F.conversion_errors_batch(ss, fitted, exact=False)["bsdf_rel_l1"][0], rtol=1e-6)
    stage = Usd.Stage.Open(str(out))
    mats = [p for p in stage.Traverse() if p.IsA(UsdShade.Material)]
    assert len(mats) == 1
    shader = UsdShade.Material(mats[0]).ComputeSurfaceSource()[0]
    np.testing.assert_allclose(shader.GetInput("roughness").Get(), np.ravel(fitted.roughness)[0], rtol=1e-6)
