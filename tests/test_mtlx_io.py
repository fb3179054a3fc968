"""MaterialX input/output: .mtlx read/write, codegen, Sdr registration, the USD mtlx context, translation."""

import os
import shutil
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

mx = pytest.importorskip("MaterialX")
pytest.importorskip("pxr")

from converters import mtlx_io as mio  # noqa: E402
from converters import mtlx_usd as musd  # noqa: E402
from converters.mtlx_sdr import register_mtlx_nodes  # noqa: E402
from converters.mtlx_translate import materialx_translate_standard_surface_to_preview  # noqa: E402
from converters.openpbr import OpenPBRParams  # noqa: E402
from converters.standard_surface import StandardSurfaceParams  # noqa: E402
from usdsmits.errors import SmitsError  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from corpus_path import CORPUS as _CORPUS  # noqa: E402
CORPUS = os.path.join(_CORPUS, "test_assets")
if not os.path.isdir(CORPUS):
    CORPUS = "/work/shared/corpus/usd-wg-assets/test_assets"
MXTEST = os.path.join(CORPUS, "MaterialXTest")
TEXCOORD = os.path.join(CORPUS, "TextureCoordinateTest")


def _tex(tmp_path, name="tex.png"):
    path = tmp_path / name
    path.write_bytes(b"\x89PNG\r\n\x1a\n")  # existence is all the reader checks
    return str(path)


def _materials(tmp_path, model):
    t = _tex(tmp_path)
    color = mio.Texture(t, "rgb", scale=(0.5, 0.25, 1.0), bias=(0.1, 0.0, 0.2), colorspace="srgb_texture",
                        uv_scale=(2.0, 3.0), uv_offset=(0.5, 0.0), uaddressmode="clamp")
    rough = mio.Texture(t, "g", scale=0.5, bias=0.25, texcoord=1)
    normal = mio.NormalMap(mio.Texture(t, "rgb"), 0.75)
    if model == "open_pbr":
        a = OpenPBRParams(base_color=(0.2, 0.3, 0.4), specular_roughness=0.45, coat_weight=0.3, coat_ior=1.4,
                          geometry_thin_walled=True)
        tex = {"base_color": color, "specular_roughness": rough, "geometry_normal": normal}
        b = OpenPBRParams(base_metalness=1.0, base_color=(0.9, 0.6, 0.3))
    else:
        a = StandardSurfaceParams(base_color=(0.2, 0.3, 0.4), specular_roughness=0.45, coat=0.3, coat_IOR=1.4,
                                  opacity=(0.5, 0.6, 0.7), thin_walled=True)
        tex = {"base_color": color, "specular_roughness": rough, "normal": normal}
        b = StandardSurfaceParams(metalness=1.0, base_color=(0.9, 0.6, 0.3))
    return [("Textured", a, tex), ("Plain", b, None)], a, b, tex


def _same_constants(rec, params):
    res = mio.record_params(rec)
    for f in type(params).__dataclass_fields__:
        got, want = getattr(res.params, f), getattr(params, f)
        assert np.allclose(np.asarray(got, float), np.asarray(want, float), atol=1e-6), f
    return res


@pytest.mark.parametrize("model", ["open_pbr", "standard_surface"])
def test_write_read_round_trip_and_codegen(tmp_path, model):
    mats, a, b, tex = _materials(tmp_path, model)
    path = mio.write_mtlx_document(tmp_path / "out.mtlx", mats, model=model)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]
    doc = mio.read_mtlx_document(path)
    ok, msg = doc.validate()
    assert ok, msg
    recs = {r.name: r for r in mio.read_mtlx(path)}
    assert set(recs) == {"Textured", "Plain"}
    assert recs["Plain"].model == ("open_pbr_surface" if model == "open_pbr" else "standard_surface")
    _same_constants(recs["Plain"], b)
    res = mio.record_params(recs["Textured"])
    for key, want in tex.items():
        got = res.textures[key]
        assert type(got) is type(want)
        if isinstance(want, mio.NormalMap):
            assert got.scale == pytest.approx(want.scale)
            got, want = got.texture, want.texture
        assert os.path.samefile(got.file, want.file)
        assert got.channels == want.channels
        assert np.allclose(got.scale, want.scale) and np.allclose(got.bias, want.bias)
        assert np.allclose(got.uv_scale, want.uv_scale) and np.allclose(got.uv_offset, want.uv_offset)
        assert got.texcoord == want.texcoord
        assert got.uaddressmode == want.uaddressmode
    assert res.textures["base_color"].colorspace == "srgb_texture"
    # the written file names the texture relative to the document
    assert 'value="tex.png"' in open(path).read()
    for target in ("glsl", "osl", "mdl"):
        code = mio.generate_code(path, target)
        assert set(code) == {"Textured", "Plain"}
        src = "\n".join(code["Textured"].values())
        assert len(src) > 1000
        assert "tex.png" in src or target == "glsl"  # GLSL binds files as uniforms


def test_constant_arrays_are_rejected(tmp_path):
    with pytest.raises(SmitsError, match="specular_roughness"):
        mio.write_mtlx_document(tmp_path / "x.mtlx", [("M", OpenPBRParams(specular_roughness=[0.1, 0.2]))])
    assert not os.path.exists(tmp_path / "x.mtlx")


FOLD = """<?xml version="1.0"?>
<materialx version="1.39" fileprefix="tex/">
  <nodegraph name="NG">
    <image name="img" type="color3"><input name="file" type="filename" value="a.png" colorspace="srgb_texture"/></image>
    <image name="mask" type="float"><input name="file" type="filename" value="a.png"/></image>
    <multiply name="m" type="color3"><input name="in1" type="color3" nodename="img"/>
      <input name="in2" type="float" nodename="half"/></multiply>
    <divide name="half" type="float"><input name="in1" type="float" value="1"/><input name="in2" type="float" value="2"/></divide>
    <add name="a" type="color3"><input name="in1" type="color3" nodename="m"/><input name="in2" type="color3" value="0.1, 0.2, 0.3"/></add>
    <mix name="mx" type="float"><input name="fg" type="float" value="0.9"/><input name="bg" type="float" value="0.1"/>
      <input name="mix" type="float" nodename="mask"/></mix>
    <noise2d name="n" type="float"/>
    <clamp name="c" type="float"><input name="in" type="float" nodename="mask"/><input name="high" type="float" value="0.5"/></clamp>
    <output name="color" type="color3" nodename="a"/>
    <output name="rough" type="float" nodename="mx"/>
    <output name="noise" type="float" nodename="n"/>
    <output name="clamped" type="float" nodename="c"/>
  </nodegraph>
  <multiply name="k" type="float"><input name="in1" type="float" value="0.25"/><input name="in2" type="float" value="2"/></multiply>
  <open_pbr_surface name="SR" type="surfaceshader">
    <input name="base_color" type="color3" nodegraph="NG" output="color"/>
    <input name="specular_roughness" type="float" nodegraph="NG" output="rough"/>
    <input name="coat_weight" type="float" nodename="k"/>
    <input name="base_metalness" type="float" nodegraph="NG" output="noise"/>
    <input name="transmission_weight" type="float" nodegraph="NG" output="clamped"/>
  </open_pbr_surface>
  <surfacematerial name="M" type="material"><input name="surfaceshader" type="surfaceshader" nodename="SR"/></surfacematerial>
</materialx>
"""


def test_fold_constants_scale_bias_and_procedurals(tmp_path):
    (tmp_path / "tex").mkdir()
    _tex(tmp_path / "tex", "a.png")
    (tmp_path / "f.mtlx").write_text(FOLD)
    (rec,) = mio.read_mtlx(tmp_path / "f.mtlx")
    assert rec.inputs["coat_weight"] == pytest.approx(0.5)
    bc = rec.inputs["base_color"]
    assert isinstance(bc, mio.Texture) and bc.channels == "rgb" and bc.colorspace == "srgb_texture"
    assert bc.file == str(tmp_path / "tex" / "a.png")
    assert np.allclose(bc.scale, 0.5) and np.allclose(bc.bias, (0.1, 0.2, 0.3))
    r = rec.inputs["specular_roughness"]                    # mix(0.1, 0.9, mask) = 0.1 + 0.8 mask
    assert r.channels == "r" and np.allclose(r.scale, 0.8) and np.allclose(r.bias, 0.1)
    for key, node in (("base_metalness", "NG/n"), ("transmission_weight", "NG/c")):
        u = rec.inputs[key]
        assert isinstance(u, mio.Unresolved) and node in u.nodes
    res = mio.record_params(rec)
    assert res.params.base_metalness == 0.0 and res.params.coat_weight == pytest.approx(0.5)
    assert any(d.startswith("base_metalness: procedural") and "NG/n" in d for d in res.dropped)
    assert set(res.textures) == {"base_color", "specular_roughness"}


def test_bad_documents(tmp_path):
    bad = tmp_path / "bad.mtlx"
    bad.write_text("<materialx version='1.39'><open_pbr_surface name='x'")
    with pytest.raises(SmitsError) as e:
        mio.read_mtlx(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)
    body = FOLD.replace('<noise2d name="n" type="float"/>', '<frobnicate name="n" type="float"/>')
    (tmp_path / "u.mtlx").write_text(body)
    (tmp_path / "tex").mkdir()
    _tex(tmp_path / "tex", "a.png")
    with pytest.raises(SmitsError, match=r"u\.mtlx: node NG/n: no nodedef for <frobnicate>"):
        mio.read_mtlx(tmp_path / "u.mtlx")
    cyc = FOLD.replace('<input name="in2" type="float" value="2"/></divide>',
                       '<input name="in2" type="float" nodename="half"/></divide>')
    (tmp_path / "c.mtlx").write_text(cyc)
    with pytest.raises(SmitsError, match=r"c\.mtlx: node NG/half: cycle"):
        mio.read_mtlx(tmp_path / "c.mtlx")
    wrong = FOLD.replace("open_pbr_surface", "disney_principled")
    (tmp_path / "d.mtlx").write_text(wrong)
    with pytest.raises(SmitsError, match=r"d\.mtlx: node SR: unsupported surface shader <disney_principled>"):
        mio.read_mtlx(tmp_path / "d.mtlx")
    os.unlink(tmp_path / "tex" / "a.png")
    (tmp_path / "f.mtlx").write_text(FOLD)
    with pytest.raises(SmitsError, match=r"f\.mtlx: node NG/img: texture file 'a.png' not found"):
        mio.read_mtlx(tmp_path / "f.mtlx")
    (rec,) = mio.read_mtlx(tmp_path / "f.mtlx", missing_textures="keep")
    assert rec.inputs["base_color"].exists is False
    with pytest.raises(SmitsError, match="no such file"):
        mio.read_mtlx(tmp_path / "nothere.mtlx")


@pytest.mark.skipif(not os.path.isdir(MXTEST), reason="usd-wg-assets corpus not present")
def test_corpus_documents():
    (plastic,) = mio.read_mtlx(os.path.join(MXTEST, "usd_preview_surface_plastic.mtlx"))
    assert plastic.model == "UsdPreviewSurface"
    p = mio.record_params(plastic).params
    assert np.allclose(p.diffuse_color, (0.10470402, 0.24188282, 0.818), atol=1e-6)
    assert float(p.roughness) == pytest.approx(0.32467532) and float(p.metallic) == 0.0
    brass = os.path.join(MXTEST, "standard_surface_brass_tiled.mtlx")
    # brass_color.jpg is not in the corpus (and its path repeats the fileprefix)
    with pytest.raises(SmitsError, match="brass_color.jpg"):
        mio.read_mtlx(brass)
    (rec,) = mio.read_mtlx(brass, missing_textures="keep")
    assert rec.inputs["coat_color"].exists is False
    rough = rec.inputs["specular_roughness"]
    assert rough.exists and rough.file.endswith(os.path.join("textures", "brass_roughness.jpg"))
    assert rec.inputs["coat_roughness"] == rough
    # realworldtilesize 0.5 inch over realworldimagesize 0.5 foot
    assert np.allclose(rec.inputs["coat_color"].uv_scale, 1 / 12)
    recs = mio.read_mtlx(os.path.join(TEXCOORD, "TextureCoordinateTest.mtlx"))
    assert len(recs) == 5
    tex = {r.name: r for r in recs}["TopLeftMat"].inputs["base_color"]
    assert tex.exists and os.path.basename(tex.file) == "TextureCoordinateTemplate.png"


def test_gltf_mapping(tmp_path):
    (tmp_path / "g.mtlx").write_text("""<?xml version="1.0"?>
<materialx version="1.39">
  <gltf_pbr name="SR" type="surfaceshader">
    <input name="base_color" type="color3" value="0.5, 0.4, 0.3"/>
    <input name="roughness" type="float" value="0.3"/>
    <input name="clearcoat" type="float" value="0.5"/>
    <input name="emissive" type="color3" value="1, 0.5, 0"/>
    <input name="emissive_strength" type="float" value="3"/>
    <input name="alpha" type="float" value="0.4"/><input name="alpha_mode" type="integer" value="2"/>
    <input name="sheen_color" type="color3" value="0.5, 0.5, 0.5"/>
  </gltf_pbr>
  <surfacematerial name="G" type="material"><input name="surfaceshader" type="surfaceshader" nodename="SR"/></surfacematerial>
</materialx>""")
    (rec,) = mio.read_mtlx(tmp_path / "g.mtlx")
    res = mio.record_params(rec)
    p = res.params
    assert isinstance(p, OpenPBRParams)
    assert p.base_metalness == 1.0                 # glTF default metallic
    assert p.specular_roughness == pytest.approx(0.3) and p.coat_weight == 0.5 and p.coat_darkening == 0.0
    assert p.emission_luminance == 3.0 and np.allclose(p.emission_color, (1, 0.5, 0))
    assert p.geometry_opacity == pytest.approx(0.4)
    assert any(d.startswith("sheen_color") for d in res.dropped)
    s = mio.record_params(rec, "standard_surface").params
    assert isinstance(s, StandardSurfaceParams) and s.metalness == 1.0 and np.allclose(s.opacity, 0.4)


def _stage_layer(path):
    from pxr import Sdf

    layer = Sdf.Layer.CreateNew(str(path))
    layer.defaultPrim = "Root"
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    root = Sdf.CreatePrimInLayer(layer, "/Root")
    root.specifier = Sdf.SpecifierDef
    root.typeName = "Scope"
    return layer


def _errors(path):
    from usdsmits.usd.validate import validate_stage

    return [str(f) for f in validate_stage(str(path)) if f.severity == "error"]


@pytest.mark.parametrize("model", ["open_pbr", "standard_surface"])
def test_usd_mtlx_network_validates_and_reads_back(tmp_path, model):
    mats, a, b, tex = _materials(tmp_path, model)
    layer = _stage_layer(tmp_path / "m.usda")
    musd.author_mtlx_network(layer, "/Root/Textured", a, model, textures=tex)
    musd.author_mtlx_network(layer, "/Root/Plain", a, model, textures=tex)
    musd.author_mtlx_network(layer, "/Root/Plain", b)      # authoring again replaces the network
    layer.Save()
    assert _errors(tmp_path / "m.usda") == []
    back = musd.read_usd_mtlx(tmp_path / "m.usda")
    assert set(back) == {"/Root/Textured", "/Root/Plain"}
    _same_constants(back["/Root/Plain"], b)
    assert not back["/Root/Plain"].textures
    res = mio.record_params(back["/Root/Textured"])
    for key, want in tex.items():
        got = res.textures[key]
        if isinstance(want, mio.NormalMap):
            assert got.scale == pytest.approx(want.scale)
            got, want = got.texture, want.texture
        assert os.path.samefile(got.file, want.file) and got.channels == want.channels
        assert np.allclose(got.scale, want.scale) and np.allclose(got.bias, want.bias)
        assert np.allclose(got.uv_scale, want.uv_scale) and got.texcoord == want.texcoord
    assert res.textures["base_color"].colorspace == "srgb_texture"
    assert back["/Root/Textured"].inputs["base_color"].node == "/Root/Textured/mtlx_base_color_image"


def test_unregistered_id_fails_validation(tmp_path):
    """The check is real: a MaterialX id Sdr does not know is a UsdValidation error."""
    from pxr import Sdf

    layer = _stage_layer(tmp_path / "x.usda")
    musd.author_mtlx_network(layer, "/Root/M", OpenPBRParams())
    spec = layer.GetPrimAtPath("/Root/M/mtlx_open_pbr_surface")
    spec.attributes["info:id"].default = "ND_no_such_node_surfaceshader"
    layer.Save()
    errs = _errors(tmp_path / "x.usda")
    assert any("ND_no_such_node_surfaceshader" in e for e in errs)
    assert register_mtlx_nodes(["ND_open_pbr_surface_surfaceshader"]) == ()
    with pytest.raises(SmitsError, match="not a nodedef"):
        register_mtlx_nodes(["ND_no_such_node_surfaceshader"])
    del Sdf


@pytest.mark.skipif(not os.path.isdir(MXTEST), reason="usd-wg-assets corpus not present")
def test_usd_layers_referencing_mtlx(tmp_path):
    refs = musd.mtlx_references(os.path.join(MXTEST, "basicTextured.usda"))
    assert {(r.prim_path, os.path.basename(r.file), r.target) for r in refs} == {
        ("/MaterialX", "standard_surface_brass_tiled.mtlx", "/MaterialX"),
        ("/MaterialX", "usd_preview_surface_plastic.mtlx", "/MaterialX")}
    recs = musd.read_mtlx_references(os.path.join(TEXCOORD, "TextureCoordinateTestMaterialX.usda"))
    assert "/Asset/Materials/MaterialX/Materials/BottomLeftMat" in recs
    # expand basic.usda into real networks, next to a copy of its document
    for name in ("basic.usda", "usd_preview_surface_plastic.mtlx"):
        shutil.copy(os.path.join(MXTEST, name), tmp_path / name)
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "basic.usda"))
    out = musd.expand_mtlx_references(layer)
    assert set(out) == {"/MaterialX/Materials/USD_Plastic"}
    layer.Save()
    assert musd.mtlx_references(layer) == []
    assert _errors(tmp_path / "basic.usda") == []
    back = musd.read_usd_mtlx(tmp_path / "basic.usda")
    p = mio.record_params(back["/MaterialX/Materials/USD_Plastic"]).params
    assert float(p.roughness) == pytest.approx(0.32467532, abs=1e-6)


def test_materialx_translation_folds_to_values():
    sp = StandardSurfaceParams(base=0.5, base_color=(0.8, 0.4, 0.2), metalness=0.3, specular_roughness=0.35,
                               coat=0.5, coat_color=(1.0, 0.5, 0.5), coat_roughness=0.2, specular_IOR=1.45,
                               emission=2.0, emission_color=(1.0, 1.0, 0.0), opacity=(0.3, 0.6, 0.9))
    p = materialx_translate_standard_surface_to_preview(sp)
    atten = np.array([1.0, 0.75, 0.75])                      # mix(1, coat_color, coat)
    assert np.allclose(p.diffuse_color, 0.5 * np.array([0.8, 0.4, 0.2]) * atten)
    assert np.allclose(p.emissive_color, 2.0 * np.array([1.0, 1.0, 0.0]) * atten)
    assert float(p.metallic) == pytest.approx(0.3) and float(p.roughness) == pytest.approx(0.35)
    assert float(p.clearcoat) == pytest.approx(0.5 * 2.0 / 3.0)
    assert float(p.clearcoat_roughness) == pytest.approx(0.2) and float(p.ior) == pytest.approx(1.45)
    assert float(p.opacity) == pytest.approx(0.6)
    d = materialx_translate_standard_surface_to_preview(StandardSurfaceParams())
    assert np.allclose(d.diffuse_color, 0.8) and float(d.clearcoat) == 0.0


@pytest.mark.skipif(not os.path.isfile(os.path.join(MXTEST, "basic_flatten.usda")), reason="corpus not present")
def test_reads_usdmtlx_flattened_networks():
    """usdMtlx's composed form: shader inputs connected to Material interface inputs, NodeGraph images."""
    recs = musd.read_usd_mtlx(os.path.join(MXTEST, "basicTextured_flatten.usda"), missing_textures="keep")
    plastic = mio.record_params(recs["/MaterialX/Materials/USD_Plastic"]).params
    assert np.allclose(plastic.diffuse_color, (0.104704, 0.241883, 0.818), atol=1e-6)
    brass = recs["/MaterialX/Materials/Tiled_Brass"]
    assert brass.model == "standard_surface" and brass.inputs["metalness"] == 1.0
    rough = brass.inputs["specular_roughness"]
    assert isinstance(rough, mio.Texture) and rough.exists and rough.channels == "r"
    assert rough.node == "/MaterialX/Materials/Tiled_Brass/NG_brass1/image_roughness"
