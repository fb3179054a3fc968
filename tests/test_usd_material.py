"""MaterialGraph read/write round trips, bad networks, validate findings (usdsmits.usd.material / .validate)."""

import os

import numpy as np
import pytest

import usdsmits  # noqa: F401  (registers the Sdr nodes before any stage is opened)
from usdsmits import SmitsError
from usdsmits.usd.material import (
    Asset,
    Connection,
    LayerRecord,
    MaterialGraph,
    NetworkError,
    PatternNode,
    network_digest,
    read_material,
    write_material,
)
from usdsmits.usd.validate import validate_stage

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdValidation  # noqa: E402

OIIO = pytest.importorskip("OpenImageIO")


def _png(path, channels=1, value=128):
    spec = OIIO.ImageSpec(8, 8, channels, OIIO.UINT8)
    out = OIIO.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.full((8, 8, channels), value, dtype=np.uint8))
    out.close()
    return str(path)


def _layer(path="", mode="over", presence=1.0, **inputs):
    rec = LayerRecord(path=path, mode=mode, presence=presence)
    rec.inputs.update(inputs)
    return rec


def _conn(node, output):
    return Connection(node.path, node.id, output, node)


def _stage(tmp_path, name="s.usda"):
    path = str(tmp_path / name)
    stage = Usd.Stage.CreateNew(path)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    return stage, path


def _bind(stage, material):
    sphere = UsdGeom.Sphere.Define(stage, "/Root/Ball")
    sphere.CreateExtentAttr([(-1, -1, -1), (1, 1, 1)])
    UsdShade.MaterialBindingAPI.Apply(sphere.GetPrim()).Bind(material)


M = "/Root/M"


def graphs(tex_dir):
    uv = PatternNode(f"{M}/UV", "UsdPrimvarReader_float2", {"varname": "st"})
    xf = PatternNode(f"{M}/Xf", "UsdTransform2d", {"in": _conn(uv, "result"), "rotation": 30.0,
                                                   "scale": (2.0, 2.0)})
    mask = PatternNode(f"{M}/Mask", "UsdUVTexture", {"file": Asset(f"{tex_dir}/mask.png"), "st": _conn(xf, "result"),
                                                     "sourceColorSpace": "raw", "fallback": (0.25, 0, 0, 1)})
    nrm = PatternNode(f"{M}/Nrm", "UsdUVTexture", {"file": Asset(f"{tex_dir}/n.png"), "st": _conn(uv, "result"),
                                                   "sourceColorSpace": "raw", "scale": (2.0, 2.0, 2.0, 1.0),
                                                   "bias": (-1.0, -1.0, -1.0, 0.0)})
    col = PatternNode(f"{M}/Col", "UsdUVTexture", {"file": Asset(f"{tex_dir}/c.png"), "st": _conn(uv, "result"),
                                                   "sourceColorSpace": "sRGB"})
    copper = _layer(color=(0.955, 0.637, 0.538), roughness=0.25, metallic=1.0)
    bumped = _layer(color=(0.955, 0.637, 0.538), roughness=0.25, metallic=1.0, normal=_conn(nrm, "rgb"))
    return {
        "copper": MaterialGraph([copper], path=M),
        "dust": MaterialGraph([copper, _layer(f"{M}/Dust", presence=0.375, color=(0.5, 0.5, 0.45), roughness=1.0)],
                              path=M),
        "coat": MaterialGraph([bumped, _layer(f"{M}/Lacquer", "coat", roughness=0.0, transmission=1.0,
                                              color=(1.0, 1.0, 1.0))], path=M),
        "patterns": MaterialGraph([
            _layer(color=_conn(col, "rgb"), roughness=_conn(mask, "g"), anisotropy=-0.5, thin=True,
                   transmission=0.5, diffuse_normal=(0.0, 0.6, 0.8)),
            _layer(f"{M}/Rust", presence=_conn(mask, "r"), color=(0.35, 0.12, 0.05), roughness=0.875),
            _layer(f"{M}/Water", "coat", presence=0.5, transmission=1.0, fresnel_normal_scale=0.5),
        ], surface={"emissive_color": (0.5, 0.25, 0.0), "opacity": _conn(mask, "a"), "opacity_threshold": 0.5,
                    "displacement": 0.125}, path=M),
    }


@pytest.fixture
def tex_dir(tmp_path):
    d = tmp_path / "tex"
    d.mkdir()
    _png(d / "mask.png", 4)
    _png(d / "n.png", 3)
    _png(d / "c.png", 3)
    return str(d)


@pytest.mark.parametrize("name", ["copper", "dust", "coat", "patterns"])
def test_round_trip(tmp_path, tex_dir, name):
    graph = graphs(tex_dir)[name]
    stage, path = _stage(tmp_path)
    material = write_material(stage, M, graph)
    _bind(stage, material)
    stage.Save()
    reopened = Usd.Stage.Open(path)
    back = read_material(reopened.GetPrimAtPath(M))
    assert back == graph
    assert back.file == path
    assert len(back.layers) == len(graph.layers)
    # written then read then written again: the same layer text
    stage2, path2 = _stage(tmp_path, "again.usda")
    write_material(stage2, M, back)
    assert stage2.GetRootLayer().GetPrimAtPath(M) is not None
    assert read_material(stage2.GetPrimAtPath(M)) == graph
    # only non-default inputs are authored
    surface = stage.GetPrimAtPath(f"{M}/SmitsSurface")
    assert not surface.GetAttribute("inputs:specularScale").HasAuthoredValue()
    # UsdValidation has no errors on what we write
    errors = [e for e in UsdValidation.ValidationContext(
        UsdValidation.ValidationRegistry().GetOrLoadAllValidators()).Validate(Usd.Stage.Open(path))
        if e.GetType() == UsdValidation.ValidationErrorType.Error]
    assert not errors, [e.GetMessage() for e in errors]
    assert not [f for f in validate_stage(path) if f.severity == "error"]


def test_patterns_kept_as_data(tmp_path, tex_dir):
    stage, path = _stage(tmp_path)
    write_material(stage, M, graphs(tex_dir)["patterns"])
    g = read_material(stage.GetPrimAtPath(M))
    rough = g.layers[0].inputs["roughness"]
    assert isinstance(rough, Connection) and rough.node_id == "UsdUVTexture" and rough.output_name == "g"
    st = rough.node.inputs["st"]
    assert st.node_id == "UsdTransform2d" and st.node.inputs["rotation"] == 30.0
    assert st.node.inputs["in"].node.inputs["varname"] == "st"
    assert rough.node.inputs["file"].path.endswith("mask.png") and rough.node.inputs["file"].resolved
    assert g.layers[1].presence.node is rough.node  # shared node read once
    assert [n.id for n in g.pattern_nodes()][0] == "UsdPrimvarReader_float2"
    with pytest.raises(SmitsError, match=r"inputs:color\) is connected to .*Col\.outputs:rgb"):
        g.to_stack()


def test_to_stack_constant(tmp_path, tex_dir):
    stage, path = _stage(tmp_path)
    write_material(stage, M, graphs(tex_dir)["dust"])
    stack = read_material(stage.GetPrimAtPath(M)).to_stack()
    assert len(stack.layers) == 2 and stack.layers[1].presence == pytest.approx(0.375)
    assert stack.layers[0].params.metallic == 1.0
    assert stack.collapse().lobes


def test_digest_stable_and_sensitive(tmp_path, tex_dir):
    stage, _ = _stage(tmp_path)
    m = write_material(stage, M, graphs(tex_dir)["patterns"])
    d = network_digest(m)
    assert d == network_digest(m.GetPrim()) and len(d) == 64
    stage2, _ = _stage(tmp_path, "b.usda")
    assert network_digest(write_material(stage2, "/Root/Other", graphs(tex_dir)["patterns"])) == d
    stage.GetPrimAtPath(f"{M}/Rust").GetAttribute("inputs:roughness").Set(0.5)
    assert network_digest(m) != d
    d2 = network_digest(m)
    stage.GetPrimAtPath(f"{M}/Mask").GetAttribute("inputs:fallback").Set((0.5, 0, 0, 1))
    assert network_digest(m) != d2


# --- bad networks -------------------------------------------------------------------------


def _bad(tmp_path, edit, graph=None):
    stage, path = _stage(tmp_path)
    graph = graph or MaterialGraph([_layer(roughness=0.5), _layer(f"{M}/Top", presence=0.5)], path=M)
    material = write_material(stage, M, graph)
    _bind(stage, material)
    edit(stage)
    stage.Save()
    return path


def _expect(path, prim, attribute, pattern):
    stage = Usd.Stage.Open(path)
    with pytest.raises(NetworkError) as info:
        read_material(stage.GetPrimAtPath(M))
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(path + ": "), msg
    assert f"<{prim}>" in msg and (attribute in msg), msg
    assert info.value.prim == prim and info.value.attribute == attribute and info.value.file == path
    import re

    assert re.search(pattern, msg), msg
    findings = [f for f in validate_stage(path) if f.check == "smits-network"]
    assert findings and findings[0].severity == "error" and findings[0].prim == prim
    return msg


def _wire(stage, attr_path, *targets):
    attr = stage.GetAttributeAtPath(attr_path)
    attr.SetConnections([Sdf.Path(t) for t in targets])


def _shader(stage, path, shader_id, outputs=("rgb",)):
    s = UsdShade.Shader.Define(stage, path)
    s.SetShaderId(shader_id)
    for o in outputs:
        s.CreateOutput(o, Sdf.ValueTypeNames.Float3)
    return s


BAD_CASES = {
    "float3 roughness": (lambda st: st.GetPrimAtPath(f"{M}/Top").CreateAttribute(
        "inputs:roughness", Sdf.ValueTypeNames.Float3).Set((1, 1, 1)),
        f"{M}/Top", "inputs:roughness", r"expected a float input, got float3"),
    "unknown mode": (lambda st: st.GetPrimAtPath(f"{M}/Top").CreateAttribute(
        "inputs:mode", Sdf.ValueTypeNames.Token).Set("under"),
        f"{M}/Top", "inputs:mode", r"unknown mode 'under'"),
    "nan": (lambda st: st.GetPrimAtPath(f"{M}/SmitsSurface").CreateAttribute(
        "inputs:roughness", Sdf.ValueTypeNames.Float).Set(float("nan")),
            f"{M}/SmitsSurface", "inputs:roughness", r"NaN"),
    "range": (lambda st: st.GetPrimAtPath(f"{M}/Top").CreateAttribute(
        "inputs:metallic", Sdf.ValueTypeNames.Float).Set(1.5),
        f"{M}/Top", "inputs:metallic", r"above the maximum 1"),
    "negative color": (lambda st: st.GetPrimAtPath(f"{M}/Top").CreateAttribute(
        "inputs:color", Sdf.ValueTypeNames.Color3f).Set((0.5, -0.1, 0.5)),
        f"{M}/Top", "inputs:color", r"below the minimum 0"),
    "presence range": (lambda st: st.GetPrimAtPath(f"{M}/Top").GetAttribute("inputs:presence").Set(2.0),
                       f"{M}/Top", "inputs:presence", r"above the maximum 1"),
    "layer not SmitsLayer": (lambda st: (_shader(st, f"{M}/Tex", "UsdUVTexture"),
                                         _wire(st, f"{M}/SmitsSurface.inputs:layers", f"{M}/Top.outputs:layer",
                                               f"{M}/Tex.outputs:rgb")),
                             f"{M}/SmitsSurface", "inputs:layers", r"Tex \(UsdUVTexture\), not a SmitsLayer"),
    "unknown id": (lambda st: (_shader(st, f"{M}/Weird", "NoSuchNode"),
                               st.GetPrimAtPath(f"{M}/Top").CreateAttribute(
                                   "inputs:roughness", Sdf.ValueTypeNames.Float).SetConnections(
                                   [Sdf.Path(f"{M}/Weird.outputs:rgb")])),
                   f"{M}/Weird", "info:id", r"unknown shader id 'NoSuchNode'"),
    "surface not SmitsSurface": (lambda st: (_shader(st, f"{M}/Prev", "UsdPreviewSurface", ("surface",)),
                                             _wire(st, f"{M}.outputs:smits:surface", f"{M}/Prev.outputs:surface")),
                                 M, "outputs:smits:surface", r"not a SmitsSurface"),
}


def _cycle(st):
    a = _shader(st, f"{M}/A", "UsdTransform2d", ())
    b = _shader(st, f"{M}/B", "UsdTransform2d", ())
    for s in (a, b):
        s.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    a.CreateInput("in", Sdf.ValueTypeNames.Float2).ConnectToSource(b.GetOutput("result"))
    b.CreateInput("in", Sdf.ValueTypeNames.Float2).ConnectToSource(a.GetOutput("result"))
    tex = _shader(st, f"{M}/T", "UsdUVTexture", ("r",))
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(a.GetOutput("result"))
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("x.png")
    st.GetPrimAtPath(f"{M}/Top").GetAttribute("inputs:presence").SetConnections([Sdf.Path(f"{M}/T.outputs:r")])


BAD_CASES["cycle"] = (_cycle, f"{M}/A", "", r"cyclic connections")


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_networks(tmp_path, case, capsys):
    edit, prim, attribute, pattern = BAD_CASES[case]
    path = _bad(tmp_path, edit)
    _expect(path, prim, attribute, pattern)
    # the CLI: one line on stderr naming the file and the prim, no traceback; the exit codes
    from usdsmits.cli.main import main

    capsys.readouterr()
    assert main(["inspect", path]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and path in err[0] and f"<{prim}>" in err[0], err
    assert main(["validate", path]) == 1
    out = capsys.readouterr().out
    assert f"<{prim}>" in out and "Traceback" not in out


# --- validate findings ---------------------------------------------------------------------


def _validate_graph(tmp_path, graph, edit=None):
    stage, path = _stage(tmp_path)
    material = write_material(stage, M, graph)
    _bind(stage, material)
    if edit:
        edit(stage)
    stage.Save()
    return validate_stage(path)


def _tex(path, file, space="raw", **more):
    inputs = {"file": Asset(file), "sourceColorSpace": space}
    inputs.update(more)
    return PatternNode(path, "UsdUVTexture", inputs)


def _checks(findings, check):
    return [f for f in findings if f.check == check]


def test_validate_data_color_space(tmp_path, tex_dir):
    srgb = _tex(f"{M}/Rough", f"{tex_dir}/mask.png", "sRGB")
    auto = _tex(f"{M}/Metal", f"{tex_dir}/mask.png", "auto")
    col = _tex(f"{M}/Col", f"{tex_dir}/c.png", "sRGB")
    g = MaterialGraph([_layer(roughness=_conn(srgb, "r"), metallic=_conn(auto, "r"), color=_conn(col, "rgb"))],
                      path=M)
    found = _checks(_validate_graph(tmp_path, g), "data-color-space")
    assert {(f.prim, f.attribute, f.severity) for f in found} == {
        (f"{M}/SmitsSurface", "inputs:roughness", "warning"), (f"{M}/SmitsSurface", "inputs:metallic", "warning")}
    assert any("8-bit" in f.message for f in found)


def test_validate_normal_map_encoding(tmp_path, tex_dir):
    bad = _tex(f"{M}/N", f"{tex_dir}/n.png")
    good = _tex(f"{M}/G", f"{tex_dir}/n.png", scale=(2.0, 2.0, 2.0, 1.0), bias=(-1.0, -1.0, -1.0, 0.0))
    g = MaterialGraph([_layer(normal=_conn(bad, "rgb"), diffuse_normal=_conn(good, "rgb"))], path=M)
    found = _checks(_validate_graph(tmp_path, g), "normal-map-encoding")
    assert [(f.attribute, f.severity) for f in found] == [("inputs:normal", "warning")]
    # flipped green (DirectX-style) and a z kept in [0, 1] are valid decodings; a half-decoded one is not
    flipped = _tex(f"{M}/F", f"{tex_dir}/n.png", scale=(2.0, -2.0, 2.0, 1.0), bias=(-1.0, 1.0, -1.0, 0.0))
    z_unit = _tex(f"{M}/Z", f"{tex_dir}/n.png", scale=(2.0, 2.0, 1.0, 1.0), bias=(-1.0, -1.0, 0.0, 0.0))
    half = _tex(f"{M}/H", f"{tex_dir}/n.png", scale=(2.0, 2.0, 2.0, 1.0), bias=(-1.0, 0.0, -1.0, 0.0))
    for node, expected in ((flipped, []), (z_unit, []), (half, [("inputs:normal", "warning")])):
        g = MaterialGraph([_layer(normal=_conn(node, "rgb"))], path=M)
        found = _checks(_validate_graph(tmp_path, g), "normal-map-encoding")
        assert [(f.attribute, f.severity) for f in found] == expected, node.path


def test_validate_presence_transmission(tmp_path, tex_dir):
    t = _tex(f"{M}/T", f"{tex_dir}/n.png")
    named = _tex(f"{M}/Named", f"{tex_dir}/leaf_transmission.png")
    _png(f"{tex_dir}/leaf_transmission.png")
    g = MaterialGraph([_layer(transmission=_conn(t, "r")),
                       _layer(f"{M}/Top", presence=_conn(t, "r")),
                       _layer(f"{M}/Top2", presence=_conn(named, "r"))], path=M)
    found = _checks(_validate_graph(tmp_path, g), "presence-transmission")
    assert {(f.prim, f.severity) for f in found} == {(f"{M}/Top", "warning"), (f"{M}/Top2", "warning")}
    assert any("same texture" in f.message for f in found) and any("named as" in f.message for f in found)


def test_validate_energy_cheats(tmp_path):
    g = MaterialGraph([_layer(diffuse_scale=1.5, fresnel_grazing_scale=1.2, specular_scale=0.5)], path=M)
    found = _checks(_validate_graph(tmp_path, g), "energy")
    assert sorted(f.attribute for f in found) == ["inputs:diffuseScale", "inputs:fresnelGrazingScale"]
    assert all(f.severity == "warning" for f in found)


def test_validate_missing_texture(tmp_path):
    t = _tex(f"{M}/T", "./nowhere.png")
    found = _checks(_validate_graph(tmp_path, MaterialGraph([_layer(roughness=_conn(t, "r"))], path=M)),
                    "missing-texture")
    assert [(f.prim, f.attribute, f.severity) for f in found] == [(f"{M}/T", "inputs:file", "error")]


def test_validate_miswired_terminal(tmp_path):
    def edit(st):
        st.GetPrimAtPath(M).CreateAttribute("outputs:surface", Sdf.ValueTypeNames.Token).SetConnections(
            [Sdf.Path(f"{M}/SmitsSurface.outputs:surface")])
    found = _checks(_validate_graph(tmp_path, MaterialGraph([_layer()], path=M), edit), "smits-network")
    assert [(f.attribute, f.severity) for f in found] == [("outputs:surface", "error")]


def test_validate_stale_conversion(tmp_path):
    state = {}

    def edit(st):
        prim = st.GetPrimAtPath(M)
        prim.AddAppliedSchema("SmitsConversionAPI")
        prim.CreateAttribute("smits:conversion:sourceDigest", Sdf.ValueTypeNames.String,
                             variability=Sdf.VariabilityUniform).Set(network_digest(prim))
        state["fresh"] = True
    fresh = _validate_graph(tmp_path, MaterialGraph([_layer(roughness=0.3)], path=M), edit)
    assert not _checks(fresh, "stale-conversion")

    def edit_stale(st):
        edit(st)
        st.GetPrimAtPath(f"{M}/SmitsSurface").GetAttribute("inputs:roughness").Set(0.6)
    stale = _checks(_validate_graph(tmp_path, MaterialGraph([_layer(roughness=0.3)], path=M), edit_stale),
                    "stale-conversion")
    assert [(f.prim, f.attribute, f.severity) for f in stale] == [(M, "smits:conversion:sourceDigest", "error")]


def test_validate_unreadable(tmp_path):
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\n def Xform \"A\" {{{\n")
    with pytest.raises(SmitsError, match="bad.usda"):
        validate_stage(str(bad))
    with pytest.raises(SmitsError, match="no such file"):
        validate_stage(str(tmp_path / "missing.usda"))


# --- examples -------------------------------------------------------------------------------

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "materials")
EXAMPLE_FILES = sorted(f for f in os.listdir(EXAMPLES) if f.endswith(".usda")) if os.path.isdir(EXAMPLES) else []


def test_examples_present():
    assert {"copper.usda", "dusty_copper.usda", "lacquered_bumped_copper.usda", "painted_metal.usda", "leaf.usda",
            "chipped_lacquer.usda"} <= set(EXAMPLE_FILES)


@pytest.mark.parametrize("name", EXAMPLE_FILES)
def test_examples_validate_clean(name):
    path = os.path.join(EXAMPLES, name)
    errors = [f for f in validate_stage(path) if f.severity == "error"]
    assert not errors, [str(f) for f in errors]
    stage = Usd.Stage.Open(path)
    assert stage.GetDefaultPrim() and UsdGeom.GetStageUpAxis(stage) and stage.HasAuthoredMetadata("metersPerUnit")
    from usdsmits.usd.material import smits_materials

    (mat,) = smits_materials(stage)
    graph = read_material(mat)
    assert graph.layers


def test_example_layer_counts():
    from usdsmits.usd.material import smits_materials

    def count(name):
        stage = Usd.Stage.Open(os.path.join(EXAMPLES, name))
        return read_material(smits_materials(stage)[0])

    assert len(count("painted_metal.usda").layers) == 5
    g = count("chipped_lacquer.usda")
    assert [l.mode for l in g.layers] == ["over", "coat", "coat"] and g.layers[0].inputs["anisotropy"] > 0
    assert isinstance(g.layers[0].inputs["normal"], Connection)
    leaf = count("leaf.usda")
    assert leaf.layers[0].inputs["thin"] is True and leaf.layers[0].inputs["transmission"] > 0


def test_make_examples_deterministic(tmp_path):
    import subprocess
    import sys

    root = os.path.dirname(EXAMPLES)
    env = dict(os.environ, PYTHONPATH=os.path.dirname(root))
    subprocess.run([sys.executable, os.path.join(root, "make_examples.py"), "--output", str(tmp_path)],
                   check=True, env=env, capture_output=True)
    for name in EXAMPLE_FILES:
        with open(os.path.join(EXAMPLES, name)) as a, open(tmp_path / name) as b:
            assert a.read() == b.read(), name
    for name in os.listdir(os.path.join(EXAMPLES, "textures")):
        with open(os.path.join(EXAMPLES, "textures", name), "rb") as a, open(tmp_path / "textures" / name, "rb") as b:
            assert a.read() == b.read(), name


def test_relative_texture_paths_follow_the_written_layer(tmp_path):
    """A graph read from one folder and written into another keeps its textures resolving."""
    src_dir = tmp_path / "src"
    (src_dir / "tex").mkdir(parents=True)
    _png(src_dir / "tex" / "c.png", 3)
    stage, path = _stage(src_dir)
    node = PatternNode(f"{M}/Col", "UsdUVTexture", {"file": Asset("tex/c.png")}, {"rgb": "float3"})
    graph = MaterialGraph([LayerRecord(inputs={**LayerRecord().inputs,
                                               "color": Connection(node.path, node.id, "rgb", node)})], path=M)
    write_material(stage, M, graph)
    stage.Save()
    reopened = Usd.Stage.Open(path)
    back = read_material(reopened.GetPrimAtPath(M))
    out_dir = tmp_path / "elsewhere" / "deeper"
    out_dir.mkdir(parents=True)
    stage2, path2 = _stage(out_dir)
    write_material(stage2, M, back)
    stage2.Save()
    reopened2 = Usd.Stage.Open(path2)
    again = read_material(reopened2.GetPrimAtPath(M))
    asset = again.layers[0].inputs["color"].node.inputs["file"]
    assert asset.path == "../../src/tex/c.png"
    assert os.path.samefile(asset.resolved, src_dir / "tex" / "c.png")
    # written back beside the original, the authored path is kept as it was
    stage3, path3 = _stage(src_dir, "again.usda")
    write_material(stage3, M, back)
    stage3.Save()
    reopened3 = Usd.Stage.Open(path3)
    kept = read_material(reopened3.GetPrimAtPath(M)).layers[0].inputs["color"].node.inputs["file"]
    assert kept.path == "tex/c.png"
