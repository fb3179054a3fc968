"""``usdsmits inspect`` and ``usdsmits validate``: output, JSON, exit codes, one-line errors."""

import json
import os

import pytest

import usdsmits  # noqa: F401
from usdsmits.cli.main import main

pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdShade  # noqa: E402

from usdsmits.usd.material import LayerRecord, MaterialGraph, write_material  # noqa: E402

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "materials")


def _run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_inspect_text_copper(capsys):
    rc, out, err = _run(capsys, "inspect", os.path.join(EXAMPLES, "copper.usda"))
    assert rc == 0, err
    assert "Material </Root/Materials/Copper>: 1 layer(s)" in out
    assert "inputs:metallic = 1" in out and "mode over" in out
    assert "front.reflection0" in out and "energy at normal incidence" in out


def test_inspect_text_connected(capsys):
    rc, out, err = _run(capsys, "inspect", os.path.join(EXAMPLES, "painted_metal.usda"))
    assert rc == 0, err
    assert "presence <- </Root/Materials/PaintedMetal/RustMask.outputs:r> (UsdUVTexture" in out
    assert "mode coat" in out
    assert "taken at their fallbacks" in out and "(default)" in out


def test_inspect_json_examples(capsys):
    for name in sorted(os.listdir(EXAMPLES)):
        if not name.endswith(".usda"):
            continue
        rc, out, err = _run(capsys, "inspect", os.path.join(EXAMPLES, name), "--json")
        assert rc == 0, (name, err)
        report = json.loads(out)
        (mat,) = report["materials"]
        assert mat["layers"][0]["kind"] == "base"
        assert mat["lobes"] and all(0.0 <= l["energy"] <= 1.0 + 1e-3 for l in mat["lobes"])
        for layer in mat["layers"]:
            assert set(layer["inputs"]) >= {"color", "roughness", "normal"}
            assert layer["mode"] in ("over", "coat")
        if not mat["constant"]:
            assert mat["fallbacks"]
    rc, out, _ = _run(capsys, "inspect", os.path.join(EXAMPLES, "chipped_lacquer.usda"), "--json")
    mat = json.loads(out)["materials"][0]
    assert mat["layers"][0]["inputs"]["normal"]["id"] == "UsdUVTexture"
    assert [l["mode"] for l in mat["layers"]] == ["over", "coat", "coat"]


def test_inspect_material_option(capsys):
    path = os.path.join(EXAMPLES, "dusty_copper.usda")
    rc, out, _ = _run(capsys, "inspect", path, "--material", "/Root/Materials/DustyCopper", "--json")
    assert rc == 0 and json.loads(out)["materials"][0]["layers"][1]["presence"]["value"] == pytest.approx(0.45)
    rc, out, err = _run(capsys, "inspect", path, "--material", "/Nope")
    assert rc == 2 and err.count("\n") == 1 and "/Nope" in err and path in err


def test_validate_examples_clean(capsys):
    for name in sorted(os.listdir(EXAMPLES)):
        if name.endswith(".usda"):
            rc, out, err = _run(capsys, "validate", os.path.join(EXAMPLES, name))
            assert rc == 0, (name, out, err)
            assert "0 error(s)" in out


def _stage_with_bad_mode(tmp_path):
    path = str(tmp_path / "bad.usda")
    stage = Usd.Stage.CreateNew(path)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Root").GetPrim())
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    top = LayerRecord(path="/Root/M/Top", presence=0.5)
    write_material(stage, "/Root/M", MaterialGraph([LayerRecord(), top], path="/Root/M"))
    stage.GetPrimAtPath("/Root/M/Top").CreateAttribute("inputs:mode", Sdf.ValueTypeNames.Token).Set("sideways")
    stage.Save()
    return path


def test_validate_errors_exit_1(tmp_path, capsys):
    path = _stage_with_bad_mode(tmp_path)
    rc, out, err = _run(capsys, "validate", path)
    assert rc == 1
    assert "</Root/M/Top>.inputs:mode" in out and "sideways" in out
    rc, out, _ = _run(capsys, "validate", path, "--json")
    report = json.loads(out)
    assert rc == 1 and report["errors"] >= 1
    assert any(f["attribute"] == "inputs:mode" and f["file"] == path for f in report["findings"])


def test_inspect_bad_network_exit_2(tmp_path, capsys):
    path = _stage_with_bad_mode(tmp_path)
    rc, out, err = _run(capsys, "inspect", path)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert path in err and "</Root/M/Top>.inputs:mode" in err


def test_warnings_allowed(tmp_path, capsys):
    path = str(tmp_path / "warn.usda")
    stage = Usd.Stage.CreateNew(path)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Root").GetPrim())
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    base = LayerRecord()
    base.inputs["diffuse_scale"] = 2.0
    m = write_material(stage, "/Root/M", MaterialGraph([base], path="/Root/M"))
    sphere = UsdGeom.Sphere.Define(stage, "/Root/S")
    UsdShade.MaterialBindingAPI.Apply(sphere.GetPrim()).Bind(m)
    stage.Save()
    rc, out, _ = _run(capsys, "validate", path)
    assert rc == 0 and "warning" in out and "inputs:diffuseScale" in out


@pytest.mark.parametrize("verb", ["inspect", "validate"])
def test_unreadable_exit_2(tmp_path, capsys, verb):
    bad = tmp_path / "garbage.usda"
    bad.write_text("this is not usd\n")
    rc, out, err = _run(capsys, verb, str(bad))
    assert rc == 2 and err.count("\n") == 1 and str(bad) in err and "Traceback" not in err
    rc, out, err = _run(capsys, verb, str(tmp_path / "missing.usda"))
    assert rc == 2 and "missing.usda" in err and err.count("\n") == 1
