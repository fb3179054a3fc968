"""The path tracer, its film and the ``render`` verb (DESIGN.md section 7).

Noise tolerances: every estimate is seeded (deterministic), and the bounds below are several standard
errors wide for the sample counts used (measured spreads are quoted next to each bound).  Delta
lights with a Lambertian surface are noise-free (one NEE sample per pixel is exact), so those
comparisons are tight.
"""

import json
import math
import os
import warnings

import numpy as np
import pytest

import usdsmits  # noqa: F401  (registers the plugin before stages are opened)
from usdsmits.cli.main import main
from usdsmits.model.layering import Layer, Stack
from usdsmits.model.params import SmitsParams
from usdsmits.trace.camera import Camera
from usdsmits.trace.film import EXR_CHANNELS, read_exr
from usdsmits.trace.integrator import Integrator, MaterialShader, RenderSettings, RenderWarning, render
from usdsmits.trace.lights import LightWarning, default_dome, load_lights
from usdsmits.trace.scene import SceneWarning, load_usd_scene

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COPPER = os.path.join(ROOT, "examples", "materials", "copper.usda")
from corpus_path import CORPUS as _CORPUS  # noqa: E402
CORPUS = os.path.join(_CORPUS, "test_assets", "MaterialXTest", "basic.usda")


def _shader(**params):
    return MaterialShader("test", stack=Stack([Layer(SmitsParams(**params))]))


def _integrate(stage, lights, shader, camera, **kw):
    scene = load_usd_scene(stage)
    kw.setdefault("threads", 1)
    settings = RenderSettings(**kw)
    return Integrator(scene, lights, [shader] * (len(scene.materials) + 1), camera, settings).render()


def _look_down(height, width_world):
    """Orthographic camera at y = height looking down -Y (image x = world +X, image up = world -Z)."""
    return Camera((0, height, 0), [(1, 0, 0), (0, 0, -1), (0, 1, 0)], ortho_width=width_world)


def _plane_stage(path, size=4.0):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    mesh = UsdGeom.Mesh.Define(stage, "/World/Plane")
    h = size / 2
    mesh.CreatePointsAttr([(-h, 0, -h), (h, 0, -h), (h, 0, h), (-h, 0, h)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 3, 2, 1])     # counter-clockwise seen from +Y: normal +Y
    return stage


# ----------------------------------------------------------------------------------------------
# radiometry


def test_white_diffuse_sphere_in_uniform_dome_returns_the_dome(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "s.usda"))
    UsdGeom.Sphere.Define(stage, "/S").GetRadiusAttr().Set(1.0)
    dome = default_dome(0.75)
    cam = Camera((0, 0, 4), np.eye(3), tan_half_x=math.tan(math.radians(15)))
    res = _integrate(stage, [dome], _shader(color=(1, 1, 1), roughness=1.0, metallic=0.0), cam,
                     width=24, height=24, spp=32, max_depth=2)
    b = res.aovs["beauty"]
    a = res.aovs["alpha"][..., 0]
    inside = a == 1.0
    assert inside.sum() > 150 and (~inside).sum() > 50
    # escaped camera rays see the dome exactly
    np.testing.assert_allclose(b[a == 0.0], 0.75, rtol=1e-6)
    # a convex white Lambertian sphere: outgoing radiance = dome radiance.  MIS noise per pixel at
    # 32 spp measured 4.7 % (the uniform dome sampling puts half its samples below the horizon), so
    # the mean over ~380 pixels has a standard error of 0.25 %: bound 1 %; RMS bound 8 %
    rel = b[inside][:, 0] / 0.75 - 1
    assert abs(rel.mean()) < 0.01
    assert np.sqrt(np.mean(rel ** 2)) < 0.08
    # the albedo AOV estimates a white surface's albedo: 1 per cosine sample of a Lambertian, but
    # for the rare sample that the interpolated normal sends below the facet (then 0)
    alb = res.aovs["albedo"][inside]
    assert alb.max() <= 1.0 + 1e-5 and alb.min() > 0.9 and alb.mean() > 0.99


def test_diffuse_plane_under_distant_light_matches_lambert(tmp_path):
    stage = _plane_stage(tmp_path / "p.usda")
    theta = math.radians(35)
    E = 3.0
    sun = UsdLux.DistantLight.Define(stage, "/Sun")
    sun.CreateIntensityAttr(E)
    sun.CreateAngleAttr(0.0)
    # the light's +Z (toward the light) tilted from +Y by theta about X
    UsdGeom.Xformable(sun).AddRotateXOp().Set(-90 + math.degrees(theta))
    lights = load_lights(stage, add_default_dome=False)
    assert len(lights) == 1 and lights[0].is_delta
    np.testing.assert_allclose(lights[0].direction @ [0, 1, 0], math.cos(theta), atol=1e-9)
    color = np.array([0.8, 0.5, 0.2])
    res = _integrate(stage, lights, _shader(color=tuple(color), roughness=1.0), _look_down(3, 2.0),
                     width=8, height=8, spp=2, max_depth=2)
    expect = color * E * math.cos(theta) / math.pi
    np.testing.assert_allclose(res.aovs["beauty"].reshape(-1, 3), np.broadcast_to(expect, (64, 3)), rtol=2e-4)
    np.testing.assert_allclose(res.aovs["normal"].reshape(-1, 3), np.broadcast_to([0, 1, 0], (64, 3)), atol=1e-6)
    np.testing.assert_allclose(res.aovs["depth"], 3.0, rtol=1e-5)


def test_rect_light_units_follow_usdlux(tmp_path):
    """RectLight of intensity I, normalize off, area A at distance d facing a white Lambertian plane:
    irradiance I*A/d^2 (small light), outgoing radiance I*A/(pi d^2)."""
    stage = _plane_stage(tmp_path / "r.usda", size=6.0)
    rect = UsdLux.RectLight.Define(stage, "/Rect")
    I, w, h, dist = 400.0, 0.2, 0.1, 2.0
    rect.CreateIntensityAttr(I)
    rect.CreateWidthAttr(w)
    rect.CreateHeightAttr(h)
    xf = UsdGeom.Xformable(rect)
    xf.AddTranslateOp().Set((0, dist, 0))
    xf.AddRotateXOp().Set(-90.0)              # local -Z (emission) -> world -Y, toward the plane
    lights = load_lights(stage, add_default_dome=False)
    # a small patch beside the light (seen from above, clear of the light, which blocks rays)
    x0 = 0.5
    cam = Camera((x0, 5, 0), [(1, 0, 0), (0, 0, -1), (0, 1, 0)], ortho_width=0.2)
    shader = _shader(color=(1, 1, 1), roughness=1.0)
    res = _integrate(stage, lights, shader, cam, width=4, height=4, spp=64, max_depth=2)
    # expected at the pixel centres: E = I A cos(theta_s) cos(theta_l) / r^2 = I A d^2 / r^4
    sx = (np.arange(4) + 0.5) / 4 * 2 - 1
    x = x0 + sx * 0.1
    z = sx[:, None] * 0.1                       # image rows run along +Z
    r2 = x[None, :] ** 2 + z ** 2 + dist ** 2
    expect = I * (w * h) * dist ** 2 / r2 ** 2 / math.pi
    # 64 light samples per pixel over a 0.2 x 0.1 light: noise ~0.3 %; finite light size < 0.5 %
    got = res.aovs["beauty"][..., 1]
    np.testing.assert_allclose(got, expect, rtol=0.02)
    # normalize on: the same light emits I / A, so the irradiance drops by A
    rect.CreateNormalizeAttr(True)
    res2 = _integrate(stage, load_lights(stage, add_default_dome=False), shader, cam, width=4, height=4, spp=64,
                      max_depth=2)
    np.testing.assert_allclose(res2.aovs["beauty"][..., 1], expect / (w * h), rtol=0.02)


def _sphere_on_plane(tmp_path):
    stage = _plane_stage(tmp_path / "sp.usda", size=6.0)
    sph = UsdGeom.Sphere.Define(stage, "/World/Ball")
    sph.GetRadiusAttr().Set(0.6)
    UsdGeom.Xformable(sph).AddTranslateOp().Set((0, 0.6, 0))
    rect = UsdLux.RectLight.Define(stage, "/Key")
    rect.CreateIntensityAttr(8.0)
    rect.CreateWidthAttr(1.5)
    rect.CreateHeightAttr(1.5)
    xf = UsdGeom.Xformable(rect)
    xf.AddTranslateOp().Set((1.0, 2.5, 0.5))
    xf.AddRotateXOp().Set(-90.0)
    dome = UsdLux.DomeLight.Define(stage, "/Sky")
    dome.CreateIntensityAttr(0.3)
    return stage


def test_nee_bsdf_and_mis_converge_to_the_same_image(tmp_path):
    stage = _sphere_on_plane(tmp_path)
    lights = load_lights(stage)
    cam = _look_down(4, 3.0)
    shader = _shader(color=(0.7, 0.6, 0.5), roughness=0.6)
    imgs = {}
    for strategy in ("nee", "bsdf", "mis"):
        res = _integrate(stage, lights, shader, cam, width=16, height=16, spp=640, max_depth=3, strategy=strategy,
                         threads=2)
        imgs[strategy] = res.aovs["beauty"].astype(np.float64)
    # 4x4 blocks of pixels (10240 samples each), differences relative to the image mean.  Measured
    # at 768 spp: two BSDF-only renders with different seeds differ by up to 6 % in a block (the
    # noisiest strategy: a small bright light), MIS ones by 2 %; BSDF-only vs MIS 4.6 %
    blocks = {k: v.reshape(4, 4, 4, 4, 3).mean(axis=(1, 3)) for k, v in imgs.items()}
    scale = imgs["mis"].mean()
    for k in ("nee", "bsdf"):
        rel = np.abs(blocks[k] - blocks["mis"]) / scale
        assert rel.max() < 0.12, (k, rel.max())
        assert abs(imgs[k].mean() / scale - 1) < 0.03
    # and the strategies really differ sample by sample (the option is not ignored)
    assert not np.array_equal(imgs["nee"], imgs["bsdf"])


def test_same_seed_same_image_any_thread_count(tmp_path):
    stage = _sphere_on_plane(tmp_path)
    lights = load_lights(stage)
    cam = _look_down(4, 3.0)
    shader = _shader(color=(0.7, 0.6, 0.5), roughness=0.3)
    kw = dict(width=12, height=10, spp=8, max_depth=4, rr_depth=2)
    a = _integrate(stage, lights, shader, cam, threads=1, **kw).aovs
    b = _integrate(stage, lights, shader, cam, threads=2, batch_paths=64, **kw).aovs
    c = _integrate(stage, lights, shader, cam, threads=1, seed=7, **kw).aovs
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["beauty"], c["beauty"])


@pytest.mark.parametrize("strategy", ["mis", "nee", "bsdf"])
def test_fast_path_matches_the_general_path(tmp_path, strategy):
    """The kernel path (scenes without cut-outs) and the general numpy path give the same image:
    rect light and dome (area-light hits and light sampling through the light objects, the dome in
    the kernels), then distant, cone and point lights (all in the kernels), Russian roulette on;
    an emissive material with "nee"."""
    from usdsmits.trace.lights import DistantLight, PointLight

    stage = _sphere_on_plane(tmp_path)
    cam = _look_down(4, 3.0)
    glow = MaterialShader("glow", stack=Stack([Layer(SmitsParams(color=(0.2, 0.5, 0.3), roughness=0.6))],
                                               emissive_color=(0.3, 0.2, 0.1)))
    shader = glow if strategy == "nee" else _shader(color=(0.7, 0.6, 0.5), roughness=0.3)
    scene = load_usd_scene(stage)
    for lights in (load_lights(stage),
                   [default_dome(0.4), DistantLight([2.0, 1.5, 1.0], [0.3, 0.8, 0.5]),
                    DistantLight([1.0, 1.0, 2.0], [-0.5, 0.7, 0.2], angle_deg=25.0), PointLight([3.0, 2, 1], [1, 2, 1])]):
        out = []
        for general in (False, True):
            settings = RenderSettings(width=12, height=10, spp=8, max_depth=4, rr_depth=2, strategy=strategy,
                                      batch_paths=256)
            integ = Integrator(scene, lights, [shader] * (len(scene.materials) + 1), cam, settings)
            assert not integ.cutouts
            integ.path = "general" if general else "fast"
            out.append(integ.render().aovs)
        for k in out[0]:
            np.testing.assert_array_equal(out[0][k], out[1][k], err_msg=k)
        assert out[0]["beauty"].max() > 0


def test_fast_path_with_two_materials_matches_the_general_path(tmp_path):
    stage = _sphere_on_plane(tmp_path)
    scene = load_usd_scene(stage)
    scene.materials = ["/A"]
    scene.material = np.where(np.arange(scene.triangle_count) % 3 == 0, 0, -1).astype(np.int32)
    shaders = [_shader(color=(0.9, 0.2, 0.2), roughness=0.2, metallic=1.0), _shader(color=(0.3, 0.6, 0.8))]
    out = []
    for general in (False, True):
        settings = RenderSettings(width=10, height=8, spp=8, max_depth=3, batch_paths=128)
        integ = Integrator(scene, load_lights(stage), shaders, _look_down(4, 3.0), settings)
        integ.path = "general" if general else "fast"
        out.append(integ.render().aovs)
    for k in out[0]:
        np.testing.assert_array_equal(out[0][k], out[1][k], err_msg=k)


# ----------------------------------------------------------------------------------------------
# scenes


def test_instanced_and_referenced_geometry_renders(tmp_path):
    asset = Usd.Stage.CreateNew(str(tmp_path / "ball.usda"))
    root = UsdGeom.Xform.Define(asset, "/Ball")
    UsdGeom.Sphere.Define(asset, "/Ball/Geom").GetRadiusAttr().Set(0.5)
    asset.SetDefaultPrim(root.GetPrim())
    asset.GetRootLayer().Save()
    stage = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    UsdGeom.SetStageUpAxis(stage, "Y")
    for name, x in (("Left", -1.0), ("Right", 1.0)):
        prim = stage.DefinePrim(f"/World/{name}")
        prim.GetReferences().AddReference("./ball.usda")
        prim.SetInstanceable(True)
        UsdGeom.Xformable(prim).AddTranslateOp().Set((x, 0, 0))
    cam = UsdGeom.Camera.Define(stage, "/Cam")
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    UsdGeom.Xformable(cam).AddTranslateOp().Set((0, 0, 4))
    stage.GetRootLayer().Save()
    res = render(str(tmp_path / "shot.usda"), settings=RenderSettings(width=32, height=16, spp=2, max_depth=2))
    assert res.stats["camera"] == "/Cam"
    alpha = res.aovs["alpha"][..., 0]
    left, right = alpha[:, :16], alpha[:, 16:]
    assert left.sum() > 20 and right.sum() > 20
    assert abs(left.sum() - right.sum()) < 0.1 * left.sum()       # mirror images
    assert alpha[:, 15:17].sum() == 0                               # the gap between the balls


def test_corpus_asset_renders(tmp_path):
    if not os.path.exists(CORPUS):
        pytest.skip("usd-wg-assets corpus not available")
    out = tmp_path / "corpus.exr"
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        rc = main(["render", CORPUS, "-o", str(out), "--res", "24x24", "--spp", "2", "--max-depth", "2",
                   "--quiet", "--threads", "1"])
    assert rc == 0
    ch = read_exr(out)
    assert ch["A"].sum() > 10 and np.isfinite(ch["R"]).all()


def test_mesh_file_with_material_file_and_outputs(tmp_path, capsys):
    import trimesh
    mesh = trimesh.creation.icosphere(subdivisions=2)
    obj = tmp_path / "ball.obj"
    mesh.export(obj)
    out, png, stats = tmp_path / "ball.exr", tmp_path / "ball.png", tmp_path / "stats.json"
    rc = main(["render", str(obj), "-o", str(out), "--png", str(png), "--material", COPPER, "--res", "20x16",
               "--spp", "4", "--max-depth", "3", "--threads", "2", "--stats", str(stats), "--quiet"])
    assert rc == 0
    ch = read_exr(out)
    assert set(ch) == set(EXR_CHANNELS) and tuple(ch)[:4] == ("R", "G", "B", "A")
    assert ch["R"].shape == (16, 20)
    cover = ch["A"] > 0.99
    assert cover.sum() > 30
    # copper under a white dome: red above blue
    assert ch["R"][cover].mean() > 1.2 * ch["B"][cover].mean()
    # escaped rays see the default dome (white, radiance 1)
    np.testing.assert_allclose(ch["R"][ch["A"] == 0], 1.0, rtol=1e-6)
    import OpenImageIO as oiio
    spec = oiio.ImageInput.open(str(png)).spec()
    assert (spec.width, spec.height, spec.nchannels) == (20, 16, 3)
    s = json.loads(stats.read_text())
    assert s["resolution"] == [20, 16] and s["spp"] == 4 and s["rays_cast"] >= 20 * 16 * 4
    assert s["seconds"] > 0 and s["paths_per_second"] > 0
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]


def test_unconverted_material_gets_the_default_with_one_warning(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "m.usda"))
    from pxr import UsdShade
    sph = UsdGeom.Sphere.Define(stage, "/World/S")
    mat = UsdShade.Material.Define(stage, "/World/Looks/Plain")
    UsdShade.MaterialBindingAPI.Apply(sph.GetPrim()).Bind(mat)
    stage.GetRootLayer().Save()
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = render(str(tmp_path / "m.usda"), settings=RenderSettings(width=8, height=8, spp=1, max_depth=2))
    mine = [w for w in rec if issubclass(w.category, RenderWarning)]
    assert len(mine) == 1 and "/World/Looks/Plain" in str(mine[0].message)
    assert res.aovs["alpha"].sum() > 5


# ----------------------------------------------------------------------------------------------
# bad input


def _cli_fails(args, capsys, out):
    rc = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("usdsmits render: ")
    assert not os.path.exists(out)
    assert not [p for p in os.listdir(os.path.dirname(out)) if ".tmp" in p]
    return err[0]


def test_bad_files_exit_2_without_output(tmp_path, capsys):
    out = str(tmp_path / "o.exr")
    junk = tmp_path / "junk.usda"
    junk.write_text("#usda 1.0\nthis is not usd {{{\n")
    assert "junk.usda" in _cli_fails(["render", str(junk), "-o", out, "--quiet"], capsys, out)
    assert "missing.usda" in _cli_fails(["render", str(tmp_path / "missing.usda"), "-o", out, "--quiet"],
                                        capsys, out)
    empty = Usd.Stage.CreateNew(str(tmp_path / "empty.usda"))
    UsdGeom.Xform.Define(empty, "/World")
    empty.GetRootLayer().Save()
    assert "no renderable geometry" in _cli_fails(["render", str(tmp_path / "empty.usda"), "-o", out, "--quiet"],
                                                  capsys, out)
    nan = _plane_stage(tmp_path / "nan.usda")
    UsdGeom.Mesh(nan.GetPrimAtPath("/World/Plane")).GetPointsAttr().Set(
        [(0, 0, 0), (1, 0, 0), (float("nan"), 0, 1), (0, 0, 1)])
    nan.GetRootLayer().Save()
    assert "NaN" in _cli_fails(["render", str(tmp_path / "nan.usda"), "-o", out, "--quiet"], capsys, out)
    ok = _plane_stage(tmp_path / "ok.usda")
    ok.GetRootLayer().Save()
    assert "--res" in _cli_fails(["render", str(tmp_path / "ok.usda"), "-o", out, "--res", "12by8"], capsys, out)
    assert "camera" in _cli_fails(["render", str(tmp_path / "ok.usda"), "-o", out, "--camera", "/Nope",
                                   "--quiet", "--res", "4x4"], capsys, out)
    nodir = str(tmp_path / "nodir" / "o.exr")
    rc = main(["render", str(tmp_path / "ok.usda"), "-o", nodir, "--res", "4x4", "--quiet"])
    assert rc == 2 and not os.path.exists(nodir)


def test_degenerate_triangles_and_missing_dome_texture_warn_and_render(tmp_path, capsys):
    stage = _plane_stage(tmp_path / "w.usda")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Plane"))
    mesh.GetPointsAttr().Set([(-2, 0, -2), (2, 0, -2), (2, 0, 2), (-2, 0, 2), (5, 0, 5)])
    mesh.GetFaceVertexCountsAttr().Set([4, 3])
    mesh.GetFaceVertexIndicesAttr().Set([0, 3, 2, 1, 4, 4, 4])          # a zero-area triangle
    dome = UsdLux.DomeLight.Define(stage, "/Sky")
    dome.CreateTextureFileAttr(Sdf.AssetPath("./nowhere.exr"))
    stage.GetRootLayer().Save()
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = render(str(tmp_path / "w.usda"), settings=RenderSettings(width=8, height=8, spp=2, max_depth=2))
    cats = {w.category for w in rec}
    assert SceneWarning in cats and LightWarning in cats
    assert np.isfinite(res.aovs["beauty"]).all()
    # the CLI prints each warning on one line and succeeds
    out = tmp_path / "w.exr"
    assert main(["render", str(tmp_path / "w.usda"), "-o", str(out), "--res", "8x8", "--spp", "1", "--quiet"]) == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert any("degenerate" in ln for ln in err) and any("nowhere.exr" in ln for ln in err)
    assert all(ln.startswith("usdsmits render: warning: ") for ln in err)


def test_each_surface_gets_its_own_material(tmp_path):
    """Hits are grouped by material: the plane and the ball shade with their own lobe sets."""
    from pxr import UsdShade
    stage = _sphere_on_plane(tmp_path)
    red = UsdShade.Material.Define(stage, "/Looks/Red")
    blue = UsdShade.Material.Define(stage, "/Looks/Blue")
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Ball")).Bind(blue)
    for prim in stage.Traverse():
        if prim.GetTypeName() == "Mesh":
            UsdShade.MaterialBindingAPI.Apply(prim).Bind(red)
    scene = load_usd_scene(stage)
    by_path = {"/Looks/Red": _shader(color=(0.8, 0.05, 0.05), roughness=1.0),
               "/Looks/Blue": _shader(color=(0.05, 0.05, 0.8), roughness=1.0)}
    shaders = [by_path[m] for m in scene.materials] + [_shader(color=(0.5, 0.5, 0.5))]
    cam = _look_down(4, 3.0)
    res = Integrator(scene, load_lights(stage), shaders, cam,
                     RenderSettings(width=16, height=16, spp=4, max_depth=2)).render()
    albedo = res.aovs["albedo"]
    corner, center = albedo[0, 0], albedo[8, 8]
    assert corner[0] > 3 * corner[2], corner     # the plane is red
    assert center[2] > 3 * center[0], center     # the ball is blue


# ----------------------------------------------------------------------------------------------
# textured materials, cut-outs and lat-long domes on the kernel path

PAINTED = os.path.join(ROOT, "examples", "materials", "painted_metal.usda")


def _painted_graph(opacity=None, threshold=0.0):
    """painted_metal's network; ``opacity``: "rust" connects the surface opacity to the rust mask."""
    from usdsmits.usd.material import Connection, read_material, smits_materials

    stage = Usd.Stage.Open(PAINTED)
    graph = read_material(smits_materials(stage)[0])
    if opacity == "rust":
        node = graph.layers[1].presence.node
        graph.surface["opacity"] = Connection(node.path, node.id, "r", node)
    elif opacity is not None:
        graph.surface["opacity"] = float(opacity)
    graph.surface["opacity_threshold"] = float(threshold)
    return graph


def _ball_material(scene, shader, floor=None):
    """``shader`` on the ball (triangles above the plane), ``floor`` (default gray) elsewhere."""
    scene.materials = ["/Ball"]
    above = scene.positions[:, :, 1].min(axis=1) > 1e-4
    scene.material = np.where(above, 0, -1).astype(np.int32)
    return [shader, floor or _shader(color=(0.5, 0.5, 0.5))]


def _sky(h=16, w=32, seed=5):
    from usdsmits.trace.lights import DomeLight
    rng = np.random.default_rng(seed)
    tex = 0.2 + rng.random((h, w, 3)) ** 4 * 3.0
    tex[3, 20] = 60.0
    rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    return DomeLight(np.array([0.5, 0.6, 0.7]), tex, to_local=rot)


def test_textured_materials_know_their_cutouts_and_emission():
    """A textured network without a connected opacity has no cut-outs (the integrator need not
    evaluate it for shadow rays); a connected or constant opacity below 1 does."""
    sh = MaterialShader("p", graph=_painted_graph())
    assert not sh.constant and not sh.has_cutout and not sh.has_emission and sh.presence is None
    sh = MaterialShader("p", graph=_painted_graph(0.25))
    assert sh.has_cutout and sh.presence == pytest.approx(0.25)
    sh = MaterialShader("p", graph=_painted_graph(0.25, threshold=0.5))
    assert sh.has_cutout and sh.presence == 0.0
    sh = MaterialShader("p", graph=_painted_graph("rust"))
    assert sh.has_cutout and sh.presence is None
    g = dict(st=np.array([[0.1, 0.2], [0.6, 0.3], [0.9, 0.9]]), position=np.zeros((3, 3)),
             normal=np.tile([0.0, 0.0, 1.0], (3, 1)), tangent=np.tile([1.0, 0.0, 0.0], (3, 1)),
             bitangent=np.tile([0.0, 1.0, 0.0], (3, 1)), ng=np.tile([0.0, 0.0, 1.0], (3, 1)))
    pres = sh.presence_at(g, None)
    np.testing.assert_array_equal(pres, sh.shade(g, None).presence)     # the opacity evaluated alone
    np.testing.assert_array_equal(sh.presence_at(g, np.array([2, 0])), pres[[2, 0]])


_MATERIALS = {
    "textured": lambda: MaterialShader("p", graph=_painted_graph()),
    "textured opacity": lambda: MaterialShader("p", graph=_painted_graph("rust")),
    "textured cutout": lambda: MaterialShader("p", graph=_painted_graph("rust", threshold=0.4)),
    "constant presence": lambda: MaterialShader("c", stack=Stack([Layer(SmitsParams(color=(0.8, 0.3, 0.2),
                                                                                    roughness=0.4))], opacity=0.35)),
}


@pytest.mark.parametrize("kind", sorted(_MATERIALS))
def test_fast_path_with_textured_and_cutout_materials_matches_the_general_path(tmp_path, kind):
    """Textured networks (evaluated and collapsed per hit), cut-outs (stochastic presence of
    camera and bounce rays, transmittance of shadow rays) and a lat-long dome: the kernel path
    and the general numpy path give the same image, whatever the batch partition and the number
    of threads."""
    from usdsmits.trace.lights import DistantLight

    stage = _sphere_on_plane(tmp_path)
    scene = load_usd_scene(stage)
    shaders = _ball_material(scene, _MATERIALS[kind]())
    lights = [_sky(), DistantLight([2.0, 1.8, 1.5], [0.4, 0.8, 0.3], angle_deg=12.0),
              DistantLight([0.5, 0.5, 0.6], [-0.5, 0.7, 0.2])] + [lt for lt in load_lights(stage) if lt.is_area]
    cam = Camera((0.3, 1.4, 3.0), [(1, 0, 0), (0, 0.92, -0.39), (0, 0.39, 0.92)], tan_half_x=0.5)
    out = []
    for path, threads, batch in (("fast", 1, 1 << 15), ("general", 1, 1 << 15), ("fast", 2, 96)):
        settings = RenderSettings(width=12, height=10, spp=8, max_depth=4, rr_depth=2, batch_paths=batch,
                                  threads=threads)
        integ = Integrator(scene, lights, shaders, cam, settings)
        assert integ.cutouts == (kind != "textured")
        integ.path = path
        out.append(integ.render().aovs)
    for other in out[1:]:
        for k in out[0]:
            np.testing.assert_array_equal(out[0][k], other[k], err_msg=k)
    assert out[0]["beauty"].max() > 0
    if kind != "textured":
        # the presence matters: the same render with the ball opaque differs
        integ = Integrator(scene, lights, shaders, cam, RenderSettings(width=12, height=10, spp=8, max_depth=4,
                                                                       rr_depth=2))
        integ.cutouts = False
        assert not np.array_equal(integ.render().aovs["beauty"], out[0]["beauty"])


def test_textured_hits_seeing_the_front_take_a_front_only_collapse_and_the_same_image(tmp_path, monkeypatch):
    """Hits of a textured network that surely see the front face are shaded from a front-only
    collapse, the others (here the inside of a cut-out ball, seen through its holes) from both
    faces; the image equals the one shaded from both faces everywhere, bit for bit."""
    from usdsmits.trace.lights import DistantLight

    stage = _sphere_on_plane(tmp_path)
    scene = load_usd_scene(stage)
    shaders = _ball_material(scene, _MATERIALS["textured cutout"]())
    lights = [_sky(), DistantLight([2.0, 1.8, 1.5], [0.4, 0.8, 0.3], angle_deg=12.0)]
    cam = Camera((0.3, 1.4, 3.0), [(1, 0, 0), (0, 0.92, -0.39), (0, 0.39, 0.92)], tan_half_x=0.5)
    settings = dict(width=12, height=10, spp=8, max_depth=4, rr_depth=2)
    parts = Integrator._face_parts
    seen = []

    def recorded(self, ws, mi, sel, ng, wo):
        out = parts(self, ws, mi, sel, ng, wo)
        if not self.shaders[mi].constant:
            seen.extend(faces for _, faces in out)
        return out

    monkeypatch.setattr(Integrator, "_face_parts", recorded)
    split = Integrator(scene, lights, shaders, cam, RenderSettings(**settings)).render().aovs
    assert "front" in seen and "both" in seen
    monkeypatch.setattr(Integrator, "_face_parts", lambda self, ws, mi, sel, ng, wo: ((sel, "both"),))
    both = Integrator(scene, lights, shaders, cam, RenderSettings(**settings)).render().aovs
    for k in split:
        np.testing.assert_array_equal(split[k], both[k], err_msg=k)
    assert split["beauty"].max() > 0


def _layers_stage(path, heights):
    """Horizontal quads [-1, 1]² at ``heights`` (y), normals +Y, st over [0, 1]²."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    for k, y in enumerate(heights):
        mesh = UsdGeom.Mesh.Define(stage, f"/World/Q{k}")
        mesh.CreatePointsAttr([(-1, y, -1), (1, y, -1), (1, y, 1), (-1, y, 1)])
        mesh.CreateFaceVertexCountsAttr([4])
        mesh.CreateFaceVertexIndicesAttr([0, 3, 2, 1])
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                UsdGeom.Tokens.vertex).Set([(0, 0), (1, 0), (1, 1), (0, 1)])
    return stage


def test_shadow_rays_see_the_product_of_one_minus_presence(tmp_path):
    """Shadow-ray transmittance: two sheets of presence 0.35 pass 0.65², an opaque one nothing,
    a cut-out (threshold) sheet all or nothing by its opacity texture."""
    stage = _layers_stage(tmp_path / "q.usda", [0.5, 1.0, 1.5])
    scene = load_usd_scene(stage)
    sheer = MaterialShader("c", stack=Stack([Layer(SmitsParams())], opacity=0.35))
    opaque = _shader()
    scene.materials = ["/Sheer"]
    low = scene.positions[:, :, 1].max(axis=1) < 1.2          # the sheets at 0.5 and 1.0
    scene.material = np.where(low, 0, -1).astype(np.int32)
    m = 7
    o = np.tile(np.float32([0.1, 0.0, 0.2]), (m, 1))
    d = np.tile(np.float32([0.0, 1.0, 0.0]), (m, 1))
    tmax = np.array([0.2, 0.7, 1.2, 1.7, 0.5, 1.2, 1e30])
    o[4] = (0.1, 0.75, 0.2)              # between the two sheers: the upper one
    o[5] = (3.0, 0.0, 0.0)               # beside the sheets
    d[6] = (0.0, -1.0, 0.0)              # away from them
    from usdsmits.trace.integrator import _Counters
    integ = Integrator(scene, [default_dome()], [sheer, opaque], _look_down(4, 3.0), RenderSettings())
    assert integ.cutouts
    tr = integ._transmittance(o, d, tmax, _Counters())
    np.testing.assert_allclose(tr, [1.0, 0.65, 0.65 ** 2, 0.0, 0.65, 1.0, 1.0], rtol=1e-12)
    # all sheets opaque: the plain occlusion query
    integ = Integrator(scene, [default_dome()], [opaque, opaque], _look_down(4, 3.0), RenderSettings())
    assert not integ.cutouts
    np.testing.assert_array_equal(integ._transmittance(o, d, tmax, _Counters()), [1, 0, 0, 0, 0, 1, 1])
    # a textured cut-out: the rust mask above 0.4 blocks, below passes
    rust = MaterialShader("p", graph=_painted_graph("rust", threshold=0.4))
    integ = Integrator(scene, [default_dome()], [rust, opaque], _look_down(4, 3.0), RenderSettings())
    rng = np.random.default_rng(2)
    n = 400
    o = np.column_stack([rng.uniform(-0.9, 0.9, n), np.zeros(n), rng.uniform(-0.9, 0.9, n)]).astype(np.float32)
    d = np.tile(np.float32([0.0, 1.0, 0.0]), (n, 1))
    tr = integ._transmittance(o, d, np.full(n, 0.7), _Counters())     # the sheet at 0.5 only
    tri, _t, u, v = integ._intersect(o, d, _Counters())
    g = integ._geometry(tri, u, v)
    expect = 1.0 - rust.shade(g, None).presence
    np.testing.assert_array_equal(tr, expect)
    assert 0 < tr.mean() < 1 and set(np.unique(tr)) <= {0.0, 1.0}


def test_texel_camera_rays_are_cosine_directions_about_the_texel_normal():
    """The bake's texel camera casts, in the integrator's kernels, the cosine-distributed
    directions of ``products.cosine_directions`` from the integrator's two camera uniforms,
    mirrored above the geometric normal."""
    from usdsmits.bake.products import TexelCamera, _above, cosine_directions
    from usdsmits.trace.integrator import _uniform

    rng = np.random.default_rng(4)
    n_tex, spp, first = 50, 6, 1000
    nrm = rng.normal(size=(n_tex, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tan = rng.normal(size=(n_tex, 3))
    tan[3] = nrm[3] * 2.0                     # degenerate tangent: any perpendicular
    ng = nrm + 0.3 * rng.normal(size=(n_tex, 3))
    ng /= np.linalg.norm(ng, axis=1, keepdims=True)
    org = rng.normal(size=(n_tex, 3))
    cam = TexelCamera(first, spp, org, nrm, tan)
    cam.ng = ng
    key = np.uint64(12345)
    p0 = first * spp
    m = n_tex * spp
    o, d, pid = np.empty((m, 3), np.float32), np.empty((m, 3), np.float32), np.empty(m, np.uint64)
    cam.path_rays(key, p0, 1, o, d, pid)
    np.testing.assert_array_equal(pid, np.arange(p0, p0 + m, dtype=np.uint64))
    texel = np.arange(m) // spp
    want = _above(cosine_directions(nrm[texel], tan[texel], _uniform(key, pid, 0, 2)), ng[texel])
    np.testing.assert_allclose(d, want, atol=1e-6)
    np.testing.assert_array_equal(o, org[texel].astype(np.float32))
    assert np.all(np.sum(d * ng[texel], axis=1) >= -1e-6)


def test_lighting_product_direct_light_and_determinism(tmp_path, monkeypatch):
    """The bake's lighting product: its direct light (the light kernels, area lights through their
    own ``sample``) is the per-sample, per-light sum of ``L cos / pdf`` times the shadow rays'
    transmittance, as a plain numpy loop computes it, bit for bit; the whole product does not
    depend on the batch size or the number of threads."""
    import usdsmits.bake.products as P
    from usdsmits.trace.integrator import _Counters
    from usdsmits.trace.lights import DistantLight

    stage = _sphere_on_plane(tmp_path)
    scene = load_usd_scene(stage)
    shaders = _ball_material(scene, _MATERIALS["textured opacity"]())
    lights = [_sky(), DistantLight([2.0, 1.8, 1.5], [0.4, 0.8, 0.3], angle_deg=12.0),
              DistantLight([0.5, 0.5, 0.6], [-0.5, 0.7, 0.2])] + [lt for lt in load_lights(stage) if lt.is_area]
    ball = np.flatnonzero(scene.material == 0)[::7]
    pos = scene.positions[ball].mean(axis=1)
    nrm = scene.geometric_normals()[ball].astype(np.float64)
    tan = np.cross(nrm, [0.3, 0.9, 0.1])
    alb = np.full((len(ball), 3), 0.5)

    def tracer(threads):
        tr = P.Tracer(scene, stage, lights, spp=6, max_depth=3, threads=threads, seed=3)
        tr.shaders = shaders
        return tr

    first = 40
    tr = tracer(1)
    res1 = P.lighting_product(tr, first, pos, nrm, tan, ball, alb)
    monkeypatch.setattr(P, "TRACE_BATCH", 6 * 5)
    res2 = P.lighting_product(tracer(2), first, pos, nrm, tan, ball, alb)
    for a, b in zip(res1, res2):
        np.testing.assert_array_equal(a, b)
    assert np.all(res1[1] > 0)
    # the direct part against a numpy loop over the samples and lights
    n = len(ball)
    org = tr.origins(pos, nrm, ball)
    integ = tr.integrator(P.TexelCamera(first, 6, org, nrm, tan), (first + n) * 6)
    ws = integ._workspace(0)
    got = np.zeros((n, 3))
    P._direct_light(tr, integ, first, 0, n, np.ascontiguousarray(org), np.ascontiguousarray(nrm), got, ws)
    want = np.zeros((n, 3))
    ids = (first + np.arange(n)).astype(np.uint64)
    for s in range(6):
        pid = ids * np.uint64(6) + np.uint64(s)
        for k, lt in enumerate(lights):
            wi, le, dist, pdf = lt.sample(org, P.hash_uniform(pid, 100 + k, 2))
            cos = np.sum(wi * nrm, axis=1)
            w = np.where(np.isinf(pdf), 1.0, 1.0 / np.where((pdf > 0) & np.isfinite(pdf), pdf, 1.0))
            w = np.where((pdf > 0) & (cos > 0), w, 0.0)
            contrib = le * (cos * w)[:, None]
            live = np.flatnonzero(np.any(contrib > 0, axis=1))
            tmax = np.where(np.isfinite(dist[live]), dist[live] * (1.0 - 1e-4) - tr.eps, 1e30)
            vis = integ._transmittance(np.ascontiguousarray(org[live], np.float32),
                                       np.ascontiguousarray(wi[live], np.float32), tmax, _Counters())
            want[live] += contrib[live] * vis[:, None]
    want /= 6
    np.testing.assert_array_equal(got, want)
    assert 0 < np.mean(got > 0)


def test_lighting_bake_tiles_blocks_and_threads_give_the_same_standin(tmp_path, monkeypatch):
    """A ``material,lighting`` bake of a textured ball on a lit floor (the bench scene, small):
    baked at once on two threads (its lighting traced while the main thread fits the material,
    one integrator and worker pool for all blocks) equals the same bake in two work tiles on one
    thread with small blocks and batches, merged -- every texture pixel and the layer."""
    import sys as _sys

    import OpenImageIO as oiio

    import usdsmits.bake.products as P
    from usdsmits.bake.job import BakeSettings, bake, merge

    _sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
    from bake import write_scene

    scene = write_scene(str(tmp_path / "lit.usda"), 1500, lit=True)
    settings = BakeSettings(resolution=24, products=("material", "lighting"), spp=4, max_depth=4)

    def outputs(folder):
        got = {}
        for root, _dirs, files in os.walk(folder):
            if ".work" in root:
                continue
            for f in files:
                p = os.path.join(root, f)
                if f.endswith(".usda"):
                    import re
                    got[os.path.relpath(p, folder)] = re.sub(r'bakedAt = "[^"]*"', "", open(p).read())
                else:
                    got[os.path.relpath(p, folder)] = oiio.ImageBuf(p).get_pixels(oiio.FLOAT)
        return got

    one = tmp_path / "one"
    rep = bake(scene, one, prim="/Root/Ball", settings=settings, threads=2, progress=False)
    assert rep.status == "baked" and any("emissive" in os.path.basename(t) for t in rep.textures)
    monkeypatch.setattr(P, "EVAL_BLOCK", 97)           # several lighting blocks per tile
    monkeypatch.setattr(P, "TRACE_BATCH", 4 * 13)      # several batches per block
    split = tmp_path / "split"
    for k in (1, 0):
        assert bake(scene, split, prim="/Root/Ball", settings=settings, tile=(k, 2), threads=1,
                    progress=False).status == "tile"
    assert merge(split).status == "merged"
    a, b = outputs(one), outputs(split)
    assert sorted(a) == sorted(b)
    for key in a:
        if isinstance(a[key], str):
            assert a[key] == b[key], key
        else:
            assert np.array_equal(a[key], b[key]), key
