"""UsdPreviewSurface networks in USD (converters/preview_usd.py): reading the corpus, evaluating
textures, write→read round trips, UsdValidation of authored stages, relative asset paths, the
linear-texture mapping to Smits graphs and one-line errors for bad networks.

``converters`` installs as ``usdsmits.converters`` (pyproject ``package-dir``); when the
repository is not installed the package is registered from its folder so the module's relative
imports work as in the installed layout.
"""

import glob
import importlib.util
import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from usdsmits.errors import SmitsError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from corpus_path import CORPUS  # noqa: E402
CAR_KIT = os.path.join(CORPUS, "full_assets", "Vehicles", "USD_Mini_Car_Kit")
TRANSFORM_TEST = os.path.join(CORPUS, "test_assets", "TextureTransformTest", "TextureTransformTest.usd")
NORMALS_DIR = os.path.join(CORPUS, "test_assets", "NormalsTextureBiasAndScale")
NORMALS_USDA = os.path.join(NORMALS_DIR, "NormalsTextureBiasAndScale.usda")
NORMALS_USDZ = os.path.join(NORMALS_DIR, "NormalsTextureBiasAndScale.usdz")


def _load():
    try:
        import usdsmits.converters.preview_usd as mod  # installed layout
        return mod
    except ImportError:
        pass
    import usdsmits

    if "usdsmits.converters" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "usdsmits.converters", os.path.join(ROOT, "converters", "__init__.py"),
            submodule_search_locations=[os.path.join(ROOT, "converters")])
        pkg = importlib.util.module_from_spec(spec)
        sys.modules["usdsmits.converters"] = pkg
        spec.loader.exec_module(pkg)
        usdsmits.converters = pkg
    import usdsmits.converters.preview_usd as mod
    return mod


pu = _load()
from pxr import Sdf, Usd, UsdShade  # noqa: E402  (after usdsmits registered its plugin)

from usdsmits.patterns import ShadingPoints, Transform2d, UVTexture  # noqa: E402
from usdsmits.usd.material import Connection, NetworkError  # noqa: E402
from usdsmits.usd.validate import validate_stage  # noqa: E402

needs_corpus = pytest.mark.skipif(not os.path.isdir(CORPUS), reason="usd-wg-assets corpus not present")


def _points(n=64, seed=3):
    rng = np.random.default_rng(seed)
    return ShadingPoints(st=rng.random((n, 2)), dst_dx=np.full((n, 2), [1e-3, 0.0]),
                         dst_dy=np.full((n, 2), [0.0, 1e-3]))


def _material(stage, path):
    prim = stage.GetPrimAtPath(path)
    assert prim, path
    return prim


def _new_layer(path, default_prim="Looks"):
    layer = Sdf.Layer.CreateNew(str(path))
    layer.defaultPrim = default_prim
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    return layer


def _png(path, rgba):
    import OpenImageIO as oiio

    arr = np.asarray(rgba, dtype=np.uint8)
    spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], arr.shape[2], oiio.UINT8)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    out.write_image(arr)
    out.close()
    return str(path)


# --------------------------------------------------------------------------------------- spec


def test_spec_defaults_and_types_match_sdr():
    from pxr import Sdr

    from usdsmits.usd.material import _sdr_type

    node = Sdr.Registry().GetShaderNodeByIdentifier("UsdPreviewSurface")
    names = {str(n) for n in node.GetShaderInputNames()}
    assert names == set(pu.PREVIEW_INPUTS)
    for usd_name, (_key, _kind, sdf_type, default) in pu.PREVIEW_INPUTS.items():
        prop = node.GetShaderInput(usd_name)
        assert _sdr_type(prop) == sdf_type, usd_name
        sdr_default = prop.GetDefaultValue()
        if isinstance(default, str):
            assert sdr_default == default
        else:
            np.testing.assert_allclose(np.asarray(sdr_default, dtype=float), default, atol=1e-6, err_msg=usd_name)


# --------------------------------------------------------------------------------------- corpus


@needs_corpus
def test_car_kit_every_material_reads_with_resolved_textures():
    files = sorted(glob.glob(os.path.join(CAR_KIT, "**", "*.usd*"), recursive=True))
    assert len(files) > 30
    n_materials = n_textures = 0
    for f in files:
        stage = Usd.Stage.Open(f)
        for prim in pu.preview_materials(stage):
            record = pu.preview_record_from_material(prim)
            assert record is not None and not record.warnings, (f, prim.GetPath(), record.warnings)
            n_materials += 1
            for key, b in record.textures().items():
                assert b.found and os.path.isfile(b.resolved), (f, key, b)
                assert b.resolved.startswith(os.path.join(CAR_KIT, "textures"))
                n_textures += 1
    assert n_materials > 100 and n_textures == n_materials  # every car-kit material is one diffuse texture


@needs_corpus
def test_car_kit_red_texture_evaluates_to_a_red_diffuse_color():
    stage = Usd.Stage.Open(os.path.join(CAR_KIT, "materials", "red.usda"))
    record = pu.preview_record_from_material(_material(stage, "/materials/redMaterial"))
    b = record.inputs["diffuse_color"]
    assert isinstance(b, pu.TextureBinding) and b.output == "rgb" and b.varname is None and b.st is None
    assert b.file == "../textures/global-colors/red.jpg"
    assert b.resolved == os.path.join(CAR_KIT, "textures", "global-colors", "red.jpg")
    params, normal = pu.evaluate_params(record, _points(8))
    dc = params.diffuse_color
    assert dc.shape == (8, 3)
    assert np.all(dc[:, 0] > 0.3) and np.all(dc[:, 1] < 0.1) and np.all(dc[:, 2] < 0.1)
    np.testing.assert_allclose(normal, np.tile([0.0, 0.0, 1.0], (8, 1)))
    with pytest.raises(SmitsError, match=r"red\.usda: </materials/redMaterial/redShader>\.inputs:diffuseColor"):
        pu.constant_params(record)


_TRANSFORMS = {  # as authored in TextureTransformTest.usd
    "Offset_U_53148": (0.0, (1.0, 1.0), (0.5, 0.0)),
    "Offset_V_53152": (0.0, (1.0, 1.0), (0.0, -0.5)),
    "Offset_UV_53150": (0.0, (1.0, 1.0), (0.5, -0.5)),
    "Rotation_53154": (22.5, (1.0, 1.0), (0.38268343, 0.076120496)),
    "Scale_53156": (0.0, (1.5, 1.5), (0.0, -0.5)),
    "All_53140": (17.188734, (1.5, 1.5), (0.24328034, -0.33300462)),
    "Correct_53142": None,
    "Not_Supported_53146": None,
    "Error_53144": None,
}


@needs_corpus
def test_texture_transform_test_recovers_every_transform2d():
    stage = Usd.Stage.Open(TRANSFORM_TEST)
    prims = pu.preview_materials(stage)
    assert sorted(p.GetName() for p in prims) == sorted(_TRANSFORMS)
    for prim in prims:
        record = pu.preview_record_from_material(prim)
        b = record.inputs["diffuse_color"]
        assert b.found and os.path.isfile(b.resolved)
        assert b.varname == "st"
        expected = _TRANSFORMS[prim.GetName()]
        if expected is None:
            assert b.transform is None
            assert (b.wrap_s, b.wrap_t) == ("repeat", "repeat")
        else:
            assert (b.wrap_s, b.wrap_t) == ("clamp", "clamp")
            rot, scale, trans = expected
            assert b.transform.rotation == pytest.approx(rot, abs=1e-5)
            np.testing.assert_allclose(b.transform.scale, scale, atol=1e-6)
            np.testing.assert_allclose(b.transform.translation, trans, atol=1e-6)
        # the authored float3 diffuseColor (not color3f) and int useSpecularWorkflow are accepted
        assert record.inputs["use_specular_workflow"] == 1 and record.inputs["roughness"] == 1.0


@needs_corpus
def test_transform2d_is_applied_when_evaluating():
    stage = Usd.Stage.Open(TRANSFORM_TEST)
    record = pu.preview_record_from_material(_material(stage, "/TextureTransformTest/Materials/All_53140"))
    b = record.inputs["diffuse_color"]
    points = _points(200)
    got = pu.evaluate_inputs(record, points, fast=False)["diffuse_color"]
    t = Transform2d(b.transform.rotation, b.transform.scale, b.transform.translation)
    tex = UVTexture(b.resolved, wrapS="clamp", wrapT="clamp")
    want = tex.evaluate(t.transform_points(points))[:, :3]
    np.testing.assert_allclose(got, want, atol=1e-6)
    untransformed = tex.evaluate(points)[:, :3]
    assert np.abs(got - untransformed).max() > 0.1  # the transform matters on this texture


_NORMAL_ENCODINGS = {
    "RNormals": ((2, 2, 2, 2), (-1, -1, -1, -1)),
    "RNormalsReversedX0BiasZ": ((-2, 2, 1, 2), (1, -1, 0, -1)),
    "RNormalsReversedY": ((2, -2, 2, 2), (-1, 1, -1, -1)),
}


@needs_corpus
@pytest.mark.parametrize("path", [NORMALS_USDA, NORMALS_USDZ], ids=["usda", "usdz"])
def test_normal_map_scale_and_bias_are_recovered_and_decode_the_same_normals(path):
    stage = Usd.Stage.Open(path)
    points = _points(300, seed=11)
    decoded = {}
    for name, (scale, bias) in _NORMAL_ENCODINGS.items():
        record = pu.preview_record_from_material(_material(stage, f"/NormalsTextureBiasAndScale/Looks/{name}"))
        b = record.inputs["normal"]
        assert isinstance(b, pu.TextureBinding) and b.found and b.output == "rgb"
        assert b.scale == scale and b.bias == bias and b.source_color_space == "raw"
        assert (b.wrap_s, b.wrap_t) == ("repeat", "repeat") and b.varname == "st"
        if path.endswith(".usdz"):
            assert b.resolved.endswith(f".usdz[{os.path.basename(b.file)}]")
        n = pu.evaluate_inputs(record, points, fast=False)["normal"]
        decoded[name] = n
        length = np.linalg.norm(n, axis=1)
        assert np.median(np.abs(length - 1.0)) < 0.03  # a correct decoding gives unit normals
        assert record.is_constant() is False
        params = pu.constant_params(record)  # normal is geometry: the BSDF inputs are constant
        np.testing.assert_allclose(params.diffuse_color, [0.486275] * 3, atol=1e-6)
    # three encodings of the same normal map decode to the same normals
    for name in ("RNormalsReversedX0BiasZ", "RNormalsReversedY"):
        assert np.median(np.linalg.norm(decoded[name] - decoded["RNormals"], axis=1)) < 0.03


# --------------------------------------------------------------------------------------- round trips


def _read_back(path, material_path):
    stage = Usd.Stage.Open(str(path))
    return pu.preview_record_from_material(stage.GetPrimAtPath(material_path)), stage


def test_constant_round_trip_authors_only_non_defaults(tmp_path):
    params = pu.PreviewSurfaceParams(diffuse_color=(0.8, 0.1, 0.05), roughness=0.25, metallic=1.0,
                                     clearcoat=0.5, clearcoat_roughness=0.2, ior=1.33, opacity=0.7,
                                     opacity_threshold=0.3, emissive_color=(0.0, 0.5, 1.0),
                                     opacity_mode="presence")
    layer = _new_layer(tmp_path / "constants.usda")
    pu.author_preview_network(layer, "/Looks/Paint", params)
    layer.Save()
    record, stage = _read_back(tmp_path / "constants.usda", "/Looks/Paint")
    assert record == pu.PreviewRecord(pu._coerce_record(params).inputs)
    back = pu.constant_params(record)
    for name in params.field_names():
        np.testing.assert_allclose(np.asarray(getattr(back, name), dtype=object).astype(float)
                                   if name != "opacity_mode" else 0,
                                   np.asarray(getattr(params, name), dtype=object).astype(float)
                                   if name != "opacity_mode" else 0, atol=1e-6, err_msg=name)
    assert back.opacity_mode == "presence"
    shader = stage.GetPrimAtPath("/Looks/Paint/PreviewSurface")
    authored = {a.GetName() for a in shader.GetAuthoredAttributes() if a.GetName().startswith("inputs:")}
    assert "inputs:specularColor" not in authored and "inputs:useSpecularWorkflow" not in authored
    assert "inputs:roughness" in authored and len(authored) == 10
    source, _, _ = UsdShade.Material(stage.GetPrimAtPath("/Looks/Paint")).ComputeSurfaceSource("")
    assert source.GetPath() == Sdf.Path("/Looks/Paint/PreviewSurface")


def test_default_params_author_no_inputs(tmp_path):
    layer = _new_layer(tmp_path / "d.usda")
    pu.author_preview_network(layer, "/Looks/Default", pu.PreviewSurfaceParams())
    spec = layer.GetPrimAtPath("/Looks/Default/PreviewSurface")
    assert [p.name for p in spec.properties if p.name.startswith("inputs:")] == []


@pytest.fixture
def textures_dir(tmp_path):
    folder = tmp_path / "textures"
    folder.mkdir()
    ramp = np.zeros((16, 16, 4), dtype=np.uint8)
    ramp[..., 0] = np.arange(16)[None, :] * 16
    ramp[..., 1] = np.arange(16)[:, None] * 16
    ramp[..., 2] = 200
    ramp[..., 3] = 255 - np.arange(16)[:, None] * 8  # OpenImageIO premultiplies: keep alpha high
    _png(folder / "base.png", ramp)
    rough = np.zeros((8, 8, 3), dtype=np.uint8)
    rough[..., 0] = 60
    rough[..., 1] = np.arange(8)[None, :] * 32
    _png(folder / "orm.png", rough)
    nrm = np.zeros((8, 8, 3), dtype=np.uint8)
    nrm[...] = (128, 128, 255)
    _png(folder / "normal.png", nrm)
    return folder


def _textured_bindings(folder):
    base = str(folder / "base.png")
    transform = pu.Transform2dRecord(30.0, (2.0, 2.0), (0.25, -0.5))
    return {
        "diffuse_color": pu.TextureBinding(base, "rgb", source_color_space="sRGB", wrap_s="repeat",
                                           wrap_t="mirror", transform=transform, resolved=base),
        "opacity": pu.TextureBinding(base, "a", source_color_space="sRGB", wrap_s="repeat", wrap_t="mirror",
                                     transform=transform, resolved=base),
        "roughness": pu.TextureBinding(str(folder / "orm.png"), "g", scale=(0.5, 0.5, 0.5, 1.0),
                                       bias=(0.1, 0.1, 0.1, 0.0), source_color_space="raw",
                                       varname="uv1", st_fallback=(0.5, 0.5), resolved=str(folder / "orm.png")),
        "normal": pu.TextureBinding.normal_map(folder / "normal.png", resolved=str(folder / "normal.png")),
    }


def test_textured_round_trip_and_relative_asset_paths(tmp_path, textures_dir):
    out_dir = tmp_path / "out" / "looks"
    out_dir.mkdir(parents=True)
    out = out_dir / "textured.usda"
    layer = _new_layer(out)
    bindings = _textured_bindings(textures_dir)
    pu.author_preview_network(layer, "/Looks/Painted", {"metallic": 0.2}, textures=bindings)
    layer.Save()
    record, stage = _read_back(out, "/Looks/Painted")
    assert not record.warnings
    for key, b in bindings.items():
        got = record.inputs[key]
        assert got == b, key
        assert got.found and os.path.samefile(got.resolved, b.resolved), key
        assert got.file.startswith("../../textures/"), got.file
    assert record.inputs["metallic"] == pytest.approx(0.2)
    # diffuse rgb and opacity a share one UsdUVTexture; roughness has its own reader (uv1)
    shaders = [p for p in stage.GetPrimAtPath("/Looks/Painted").GetChildren()]
    ids = sorted(UsdShade.Shader(p).GetShaderId() for p in shaders)
    assert ids.count("UsdUVTexture") == 3 and ids.count("UsdPrimvarReader_float2") == 2
    assert ids.count("UsdTransform2d") == 1
    assert record.inputs["diffuse_color"].node_path == record.inputs["opacity"].node_path
    # write -> read -> write gives the same record again (into another folder)
    other = tmp_path / "elsewhere.usda"
    layer2 = _new_layer(other)
    pu.author_preview_network(layer2, "/Looks/Painted", record)
    layer2.Save()
    again, _ = _read_back(other, "/Looks/Painted")
    assert again == record
    assert again.inputs["roughness"].file == "./textures/orm.png"


def test_authored_stage_passes_usd_validation_with_zero_errors(tmp_path, textures_dir):
    out = tmp_path / "valid.usda"
    layer = _new_layer(out)
    pu.author_preview_network(layer, "/Looks/Painted", {"ior": 1.45, "useSpecularWorkflow": 1,
                                                        "specularColor": (0.04, 0.04, 0.04)},
                              textures=_textured_bindings(textures_dir))
    pu.author_preview_network(layer, "/Looks/Plain", pu.PreviewSurfaceParams(roughness=0.3))
    layer.Save()
    findings = validate_stage(str(out))
    errors = [str(f) for f in findings if f.severity == "error"]
    assert errors == []
    assert not [f for f in findings if f.check == "usdShadeValidators:NormalMapTextureValidator"]


def test_authored_network_with_a_wrong_normal_map_is_flagged_by_validation(tmp_path, textures_dir):
    # the check above can fail: an 8-bit normal map without the decoding is a UsdValidation finding
    out = tmp_path / "bad_normal.usda"
    layer = _new_layer(out)
    raw = pu.TextureBinding(str(textures_dir / "normal.png"), "rgb", source_color_space="sRGB",
                            resolved=str(textures_dir / "normal.png"))
    pu.author_preview_network(layer, "/Looks/M", {}, textures={"normal": raw})
    layer.Save()
    findings = validate_stage(str(out))
    assert any("NormalMap" in f.check for f in findings)


def test_relative_asset_path():
    assert pu.relative_asset_path("/a/b/tex/c.png", "/a/b/out.usda") == "./tex/c.png"
    assert pu.relative_asset_path("/a/tex/c.png", "/a/b/looks/out.usda") == "../../tex/c.png"
    assert pu.relative_asset_path("/a/pkg.usdz[t/n.png]", "/a/b/out.usda") == "../pkg.usdz[t/n.png]"
    assert pu.relative_asset_path("/a/c.png", "") == "/a/c.png"


def test_interface_inputs_are_resolved_for_values_and_the_st_primvar_name(tmp_path, textures_dir):
    tex = str(textures_dir / "base.png")
    path = tmp_path / "interface.usda"
    path.write_text(f"""#usda 1.0
(
    defaultPrim = "M"
    metersPerUnit = 1
    upAxis = "Y"
)
def Material "M"
{{
    string inputs:frame:stPrimvarName = "uvMap"
    float inputs:rough = 0.35
    token outputs:surface.connect = </M/Surface.outputs:surface>
    def Shader "Surface"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </M/Tex.outputs:rgb>
        float inputs:roughness.connect = </M.inputs:rough>
        token outputs:surface
    }}
    def Shader "Tex"
    {{
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @{tex}@
        float2 inputs:st.connect = </M/Reader.outputs:result>
        float3 outputs:rgb
    }}
    def Shader "Reader"
    {{
        uniform token info:id = "UsdPrimvarReader_float2"
        string inputs:varname.connect = </M.inputs:frame:stPrimvarName>
        float2 outputs:result
    }}
}}
""")
    record, _ = _read_back(path, "/M")
    assert record.inputs["roughness"] == pytest.approx(0.35)
    assert record.inputs["diffuse_color"].varname == "uvMap"
    # the primvar is read from the shading points
    n = 5
    points = ShadingPoints(st=np.zeros((n, 2)), primvars={"uvMap": np.tile([0.97, 0.5], (n, 1))})
    got = pu.evaluate_inputs(record, points, fast=False)["diffuse_color"]
    at_origin = pu.evaluate_inputs(record, ShadingPoints(st=np.zeros((n, 2)), primvars={
        "uvMap": np.zeros((n, 2))}), fast=False)["diffuse_color"]
    assert got[0, 0] > at_origin[0, 0] + 0.3  # red ramps along s


def test_missing_texture_warns_and_evaluates_to_the_fallback(tmp_path):
    layer = _new_layer(tmp_path / "missing.usda")
    b = pu.TextureBinding("./nowhere/gone.png", "rgb", fallback=(0.2, 0.3, 0.4, 1.0))
    pu.author_preview_network(layer, "/Looks/M", {}, textures={"diffuseColor": b})
    layer.Save()
    stage = Usd.Stage.Open(str(tmp_path / "missing.usda"))
    with pytest.warns(UserWarning, match="gone.png not found; Storm uses the fallback"):
        record = pu.preview_record_from_material(stage.GetPrimAtPath("/Looks/M"))
    got = record.inputs["diffuse_color"]
    assert not got.found and got.resolved == "" and got.file == "./nowhere/gone.png"
    assert len(record.warnings) == 1 and "\n" not in record.warnings[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        values = pu.evaluate_inputs(record, _points(4))["diffuse_color"]
    np.testing.assert_allclose(values, np.tile([0.2, 0.3, 0.4], (4, 1)))
    with pytest.raises(NetworkError, match=r"missing\.usda: </Looks/M/diffuseColorTexture>\.inputs:file: "
                                           r"texture file \./nowhere/gone\.png not found"):
        pu.preview_record_from_material(stage.GetPrimAtPath("/Looks/M"), missing="error")


def test_material_without_a_universal_surface_gives_none():
    stage = Usd.Stage.CreateInMemory()
    UsdShade.Material.Define(stage, "/M")
    assert pu.preview_record_from_material(stage.GetPrimAtPath("/M")) is None


# --------------------------------------------------------------------------------------- errors

_HEADER = '#usda 1.0\n(\n    defaultPrim = "M"\n    metersPerUnit = 1\n    upAxis = "Y"\n)\n'


def _bad(tmp_path, body, name="bad.usda"):
    path = tmp_path / name
    path.write_text(_HEADER + body)
    stage = Usd.Stage.Open(str(path))
    with pytest.raises(SmitsError) as info:
        pu.preview_record_from_material(stage.GetPrimAtPath("/M"))
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(path) + ": <")
    return message


def _surface(inputs="", extra=""):
    return f"""def Material "M"
{{
    token outputs:surface.connect = </M/S.outputs:surface>
    def Shader "S"
    {{
        uniform token info:id = "UsdPreviewSurface"
        {inputs}
        token outputs:surface
    }}
    {extra}
}}
"""


def test_cycle_in_the_st_chain_is_a_one_line_error(tmp_path):
    extra = """def Shader "Tex"
    {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @x.png@
        float2 inputs:st.connect = </M/Xf.outputs:result>
        float3 outputs:rgb
    }
    def Shader "Xf"
    {
        uniform token info:id = "UsdTransform2d"
        float2 inputs:in.connect = </M/Tex.outputs:rgb>
        float2 outputs:result
    }"""
    message = _bad(tmp_path, _surface("color3f inputs:diffuseColor.connect = </M/Tex.outputs:rgb>", extra))
    assert "</M/Tex>: cyclic connections (/M/Tex -> /M/Xf -> /M/Tex)" in message


def test_surface_shader_with_another_id_is_a_one_line_error(tmp_path):
    body = _surface().replace('"UsdPreviewSurface"', '"ND_standard_surface_surfaceshader"')
    message = _bad(tmp_path, body)
    assert "</M/S>.info:id" in message and "not UsdPreviewSurface" in message


def test_unknown_pattern_id_is_a_one_line_error(tmp_path):
    extra = """def Shader "Tex"
    {
        uniform token info:id = "NoSuchTexture"
        float3 outputs:rgb
    }"""
    message = _bad(tmp_path, _surface("color3f inputs:diffuseColor.connect = </M/Tex.outputs:rgb>", extra))
    assert "</M/Tex>.info:id" in message and "unknown shader id 'NoSuchTexture'" in message


@pytest.mark.parametrize("decl, what", [
    ('string inputs:roughness = "rough"', "expected a float input, got string"),
    ("float3 inputs:roughness = (1, 1, 1)", "expected a float input, got float3"),
    ("float inputs:diffuseColor = 0.5", "expected a color3f input, got float"),
    ("float[] inputs:metallic = [0.5]", "expected a float input, got float[]"),
    ('string inputs:useSpecularWorkflow = "yes"', "expected an int input, got string"),
    ("int inputs:useSpecularWorkflow = 3", "expected 0 or 1, got 3"),
    ('token inputs:opacityMode = "bogus"', "expected 'transparent' or 'presence', got 'bogus'"),
    ("float inputs:metallic = nan", "NaN is not allowed"),
])
def test_non_numeric_or_wrong_width_inputs_are_one_line_errors(tmp_path, decl, what):
    message = _bad(tmp_path, _surface(decl))
    assert "</M/S>.inputs:" in message and what in message


def test_float_input_fed_by_rgb_and_bad_wrap_tokens_are_errors(tmp_path):
    extra = """def Shader "Tex"
    {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @x.png@
        float3 outputs:rgb
    }"""
    message = _bad(tmp_path, _surface("float inputs:roughness.connect = </M/Tex.outputs:rgb>", extra))
    assert "</M/S>.inputs:roughness" in message and "float3 output" in message
    extra_wrap = extra.replace("asset inputs:file = @x.png@", 'token inputs:wrapS = "wobble"')
    message = _bad(tmp_path, _surface("color3f inputs:diffuseColor.connect = </M/Tex.outputs:rgb>", extra_wrap),
                   name="wrap.usda")
    assert "</M/Tex>.inputs:wrapS" in message and "'wobble'" in message


def test_out_of_range_constant_is_reported_by_constant_params(tmp_path):
    path = tmp_path / "range.usda"
    path.write_text(_HEADER + _surface("float inputs:roughness = 1.5"))
    stage = Usd.Stage.Open(str(path))
    record = pu.preview_record_from_material(stage.GetPrimAtPath("/M"))
    with pytest.raises(SmitsError, match=r"range\.usda: </M/S>: roughness \(inputs:roughness\): values above 1"):
        pu.constant_params(record)


# --------------------------------------------------------------------------------------- to Smits


def _linear_mapping(p):
    return {"color": np.asarray(p.diffuse_color) * 0.8 + 0.1, "roughness": np.asarray(p.roughness) * 0.5 + 0.25,
            "metallic": p.metallic, "opacity": p.opacity}


def test_linear_mapping_keeps_textures_with_folded_scale_and_bias(tmp_path, textures_dir):
    out = tmp_path / "t.usda"
    layer = _new_layer(out)
    bindings = _textured_bindings(textures_dir)
    pu.author_preview_network(layer, "/Looks/Painted", {"metallic": 0.2}, textures=bindings)
    layer.Save()
    record, _ = _read_back(out, "/Looks/Painted")
    graph = pu.preview_to_graph(record, _linear_mapping)
    base = graph.layers[0].inputs
    assert isinstance(base["color"], Connection) and base["color"].output_name == "rgb"
    assert isinstance(base["roughness"], Connection) and base["roughness"].output_name == "g"
    assert base["metallic"] == pytest.approx(0.2)
    assert isinstance(graph.surface["opacity"], Connection) and graph.surface["opacity"].output_name == "a"
    assert isinstance(base["normal"], Connection)  # the normal map is kept as it is
    color_node = base["color"].node
    np.testing.assert_allclose(color_node.inputs["scale"], (0.8, 0.8, 0.8, 1.0), atol=1e-9)
    np.testing.assert_allclose(color_node.inputs["bias"], (0.1, 0.1, 0.1, 0.0), atol=1e-9)
    rough_node = base["roughness"].node
    np.testing.assert_allclose(rough_node.inputs["scale"][1], 0.25, atol=1e-9)
    np.testing.assert_allclose(rough_node.inputs["bias"][1], 0.3, atol=1e-9)
    # the graph evaluates to the mapping of the evaluated preview inputs
    points = ShadingPoints(st=np.random.default_rng(5).random((50, 2)), primvars={
        "uv1": np.random.default_rng(6).random((50, 2))})
    stack = graph.evaluate(points, fast=False)
    params, _ = pu.evaluate_params(record, points)
    want = _linear_mapping(params)
    np.testing.assert_allclose(stack.layers[0].params.color, want["color"], atol=1e-6)
    np.testing.assert_allclose(stack.layers[0].params.roughness, want["roughness"], atol=1e-6)
    np.testing.assert_allclose(stack.opacity, params.opacity, atol=1e-6)


def test_constant_record_maps_to_a_constant_graph():
    record = pu._coerce_record(pu.PreviewSurfaceParams(diffuse_color=(0.5, 0.2, 0.1), roughness=0.4))
    graph = pu.preview_to_graph(record, _linear_mapping)
    assert graph.is_constant()
    stack = graph.to_stack()
    np.testing.assert_allclose(stack.layers[0].params.color, [0.5, 0.26, 0.18], atol=1e-9)
    np.testing.assert_allclose(stack.layers[0].params.roughness, 0.45, atol=1e-9)


def test_nonlinear_mapping_of_a_texture_needs_a_bake(tmp_path, textures_dir):
    bindings = _textured_bindings(textures_dir)
    record = pu._coerce_record({})
    record.inputs["roughness"] = bindings["roughness"]
    with pytest.raises(SmitsError, match="roughness is not affine in inputs:roughness; baking per texel"):
        pu.preview_to_graph(record, lambda p: {"roughness": np.asarray(p.roughness) ** 2})
    record.inputs["metallic"] = bindings["opacity"]
    with pytest.raises(SmitsError, match=r"depends on several textures \(metallic, roughness\)"):
        pu.preview_to_graph(record, lambda p: {"roughness": (np.asarray(p.roughness) + p.metallic) / 2})


# --------------------------------------------------------------------------------------- bench


def test_bench_prints_one_json_figure():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    run = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "preview_authoring.py"), "--materials", "50", "--repeat", "1"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    line = json.loads(run.stdout.strip().splitlines()[-1])
    assert line["figure"] == "preview_authoring_materials_per_s" and line["value"] > 0


def test_primvar_reader_driving_diffuse_color_round_trips_and_evaluates(tmp_path):
    out = tmp_path / "primvar.usda"
    layer = _new_layer(out)
    binding = pu.PrimvarBinding("displayColor", "float3", (0.1, 0.2, 0.3))
    pu.author_preview_network(layer, "/Looks/M", {"roughness": 0.6}, textures={"diffuseColor": binding})
    layer.Save()
    record, _ = _read_back(out, "/Looks/M")
    assert record.inputs["diffuse_color"] == binding
    colors = np.array([[0.9, 0.1, 0.1], [0.1, 0.9, 0.1]])
    got = pu.evaluate_inputs(record, ShadingPoints(st=np.zeros((2, 2)), primvars={"displayColor": colors}))
    np.testing.assert_allclose(got["diffuse_color"], colors)
    assert not [f for f in validate_stage(str(out)) if f.severity == "error"]


def test_smits_graph_from_material_maps_the_preview_network(tmp_path, textures_dir):
    out = tmp_path / "m.usda"
    layer = _new_layer(out)
    pu.author_preview_network(layer, "/Looks/Painted", {"metallic": 0.2}, textures=_textured_bindings(textures_dir))
    layer.Save()
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/Looks/Painted")
    graph = pu.smits_graph_from_material(prim, _linear_mapping)
    assert isinstance(graph.layers[0].inputs["color"], Connection)
    assert graph.path == "/Looks/Painted" and graph.file == str(out)
    assert pu.smits_graph_from_material(prim) is None  # no mapping given, no smits network
    bare = UsdShade.Material.Define(stage, "/Looks/Bare").GetPrim()
    assert pu.smits_graph_from_material(bare, _linear_mapping) is None


def test_preview_network_coexists_with_the_smits_network_on_one_material(tmp_path):
    from usdsmits.usd.material import MaterialGraph, LayerRecord, read_material, write_material

    out = tmp_path / "both.usda"
    stage = Usd.Stage.CreateNew(str(out))
    stage.GetRootLayer().defaultPrim = "Looks"
    stage.GetRootLayer().pseudoRoot.SetInfo("upAxis", "Y")
    stage.GetRootLayer().pseudoRoot.SetInfo("metersPerUnit", 1.0)
    rec = LayerRecord()
    rec.inputs["roughness"] = 0.3
    write_material(stage, "/Looks/M", MaterialGraph([rec]))
    pu.author_preview_network(stage, "/Looks/M", pu.PreviewSurfaceParams(roughness=0.3))
    stage.Save()
    again = Usd.Stage.Open(str(out))
    prim = again.GetPrimAtPath("/Looks/M")
    assert read_material(prim).layers[0].inputs["roughness"] == pytest.approx(0.3)
    assert pu.constant_params(pu.preview_record_from_material(prim)).roughness == pytest.approx(0.3)
    assert not [f for f in validate_stage(str(out)) if f.severity == "error"]
    with pytest.raises(SmitsError, match="already has a child 'PreviewSurface'"):
        pu.author_preview_network(again, "/Looks/M", pu.PreviewSurfaceParams())
