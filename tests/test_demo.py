"""`usdsmits demo` (what `make demo` runs) writes its pictures and summary."""

import json
import os

import numpy as np

from usdsmits.cli.main import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(ROOT, "examples", "materials")


def _read_png(path):
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    assert not buf.has_error, buf.geterror()
    return np.asarray(buf.get_pixels(oiio.FLOAT))


def _example_count():
    from pxr import Usd

    from usdsmits.usd.material import smits_materials

    return sum(len(smits_materials(Usd.Stage.Open(os.path.join(EXAMPLES, f))))
               for f in os.listdir(EXAMPLES) if f.endswith(".usda"))


def test_demo_writes_contact_sheet_and_summary(tmp_path):
    assert main(["demo", "-o", str(tmp_path), "--size", "24", "--spp", "2", "--no-trace"]) == 0
    for name in ("materials.png", "materials.exr", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "copper" in summary["materials"]
    assert any(m.endswith("(USD)") for m in summary["materials"])  # the USD examples rendered too
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]  # nothing partial left behind
    assert "shader_balls" not in summary and not (tmp_path / "shader_balls.png").exists()  # --no-trace


def test_demo_traces_the_usd_examples_on_shader_balls(tmp_path):
    from usdsmits.cli.main import SHADER_BALL_COLUMNS

    size, gap, strip = 32, 8, 24   # contact_sheet's gap and label strip
    assert main(["demo", "-o", str(tmp_path), "--size", "8", "--spp", "1",
                 "--trace-size", str(size), "--trace-spp", "2"]) == 0
    n = _example_count()
    assert n >= 6
    summary = json.loads((tmp_path / "summary.json").read_text())
    balls = summary["shader_balls"]
    assert len(balls["materials"]) == n and len(set(balls["scenes"])) == n
    assert (balls["size"], balls["spp"]) == (size, 2)
    for scene in balls["scenes"]:  # kept for usdview, beside the sky they reference
        assert os.path.dirname(scene) == str(tmp_path / "scenes") and os.path.getsize(scene) > 0
    assert (tmp_path / "scenes" / "sky.exr").stat().st_size > 0
    assert (tmp_path / "shader_balls.exr").stat().st_size > 0
    cols = min(n, SHADER_BALL_COLUMNS)
    rows = -(-n // cols)
    img = _read_png(tmp_path / "shader_balls.png")
    assert img.shape[:2] == (rows * (size + gap + strip) + gap, cols * (size + gap) + gap)
    for k in range(n):  # every cell holds a picture: lit, and with detail (the ball on the floor)
        r, c = divmod(k, cols)
        y, x = gap + r * (size + gap + strip), gap + c * (size + gap)
        cell = img[y:y + size, x:x + size, :3]
        assert cell.mean() > 0.2 and cell.std() > 0.02, (k, cell.mean(), cell.std())
    for folder in (tmp_path, tmp_path / "scenes"):
        assert not [f for f in os.listdir(folder) if ".tmp" in f]


def test_shader_ball_stage_validates_and_loads(tmp_path):
    from pxr import Usd, UsdShade

    from usdsmits.demo_scene import BALL_PATH, LOOKS_PATH, shader_ball_stage
    from usdsmits.trace import load_usd_scene
    from usdsmits.trace.lights import DistantLight, DomeLight, load_lights
    from usdsmits.usd.material import read_material, smits_materials
    from usdsmits.usd.validate import validate_stage

    source = Usd.Stage.Open(os.path.join(EXAMPLES, "painted_metal.usda"))
    graph = read_material(smits_materials(source)[0])
    (tmp_path / "elsewhere").mkdir()   # away from the examples: texture paths must be re-anchored
    path = shader_ball_stage(tmp_path / "elsewhere" / "painted.usda", graph)
    assert path == str(tmp_path / "elsewhere" / "painted.usda")
    assert [f for f in validate_stage(path) if f.severity == "error"] == []

    stage = Usd.Stage.Open(path)
    assert stage.GetDefaultPrim().GetPath() == "/ShaderBall"
    files = [UsdShade.Shader(p).GetInput("file").Get() for p in stage.Traverse()
             if p.IsA(UsdShade.Shader) and UsdShade.Shader(p).GetShaderId() == "UsdUVTexture"]
    assert files and all(f.resolvedPath and os.path.exists(f.resolvedPath) for f in files)

    scene = load_usd_scene(stage)
    meshes = {m.path: m for m in scene.meshes}
    ball = meshes[BALL_PATH]
    assert ball.has_uv and ball.uv_name == "st" and 2000 <= ball.count <= 30000
    mats = scene.material[ball.first:ball.first + ball.count]
    assert {scene.materials[i] for i in np.unique(mats)} == {f"{LOOKS_PATH}/PaintedMetal"}
    st = scene.st[ball.first:ball.first + ball.count]
    assert st[..., 1].min() >= 0.0 and st[..., 1].max() <= 1.0 and np.ptp(st[..., 0]) > 1.5   # wraps twice
    n = scene.normals[ball.first:ball.first + ball.count]
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    assert {"/ShaderBall/Floor", "/ShaderBall/Pedestal"} <= set(meshes)
    assert [c["path"] for c in scene.cameras] == ["/ShaderBall/Camera"]

    lights = load_lights(stage, add_default_dome=False)
    dome = [lt for lt in lights if isinstance(lt, DomeLight)]
    key = [lt for lt in lights if isinstance(lt, DistantLight)]
    assert len(dome) == 1 and dome[0].texture is not None and len(key) == 1 and key[0].angle_deg > 0


def test_demo_bad_output_folder_is_one_line_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "-o", str(blocker / "out"), "--size", "8", "--spp", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("usdsmits demo:")


def test_demo_bad_trace_size_is_one_line_exit_2(tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path), "--trace-size", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("usdsmits demo: --trace-size")
