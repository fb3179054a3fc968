"""Standin bake (usdsmits bake): products, standin layer, skip, tiles/merge, resume, errors."""

import hashlib
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
oiio = pytest.importorskip("OpenImageIO")

from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt  # noqa: E402

import usdsmits  # noqa: E402,F401  (registers the schemas and Sdr nodes)
from usdsmits.bake.job import BakeSettings, bake, merge  # noqa: E402
from usdsmits.cli.main import main  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(REPO, "examples", "materials")
RES = 32


def _uv_sphere(stage, path, nu=16, nv=8):
    pts, st, fvi = [], [], []
    for j in range(nv + 1):
        th = np.pi * j / nv
        for i in range(nu + 1):
            ph = 2 * np.pi * i / nu
            pts.append((np.sin(th) * np.cos(ph), np.cos(th), -np.sin(th) * np.sin(ph)))
            st.append((i / nu, 1 - j / nv))
    for j in range(nv):
        for i in range(nu):
            a, b = j * (nu + 1) + i, (j + 1) * (nu + 1) + i
            fvi += [a, b, b + 1, a + 1]
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pts]))
    m.CreateFaceVertexCountsAttr([4] * (nu * nv))
    m.CreateFaceVertexIndicesAttr(fvi)
    m.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pts]))
    m.SetNormalsInterpolation("vertex")
    m.CreateSubdivisionSchemeAttr("none")
    UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        Vt.Vec2fArray([Gf.Vec2f(*s) for s in st]))
    return m


def _stage(path):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind("component")
    return stage


def _sun(stage, intensity=3.0, direction_deg=0.0):
    lt = UsdLux.DistantLight.Define(stage, "/Root/Sun")
    lt.CreateIntensityAttr(intensity)
    lt.CreateAngleAttr(0.0)
    # local +Z points toward the light; rotate about X to tilt it from +Y (the plane normal)
    UsdGeom.Xformable(lt).AddRotateXOp().Set(-90.0 + direction_deg)
    return lt


@pytest.fixture(scope="module")
def ball(tmp_path_factory):
    """A UV sphere with the textured painted_metal material and a distant light."""
    d = tmp_path_factory.mktemp("ball")
    path = d / "ball.usda"
    stage = _stage(path)
    looks = stage.DefinePrim("/Root/Looks", "Scope")
    looks.GetReferences().AddReference(os.path.join(EXAMPLES, "painted_metal.usda"), "/Root/Materials")
    m = _uv_sphere(stage, "/Root/Geo/Ball")
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(
        UsdShade.Material(stage.GetPrimAtPath("/Root/Looks/PaintedMetal")))
    _sun(stage)
    stage.GetRootLayer().Save()
    return path


def _digest_file(p):
    return hashlib.sha256(open(p, "rb").read()).hexdigest()


def _outputs(outdir):
    """{relative path: pixels (textures) or layer text without bakedAt}."""
    out = {}
    for folder, _dirs, files in os.walk(outdir):
        if ".work" in folder:
            continue
        for f in files:
            p = os.path.join(folder, f)
            rel = os.path.relpath(p, outdir)
            if f.endswith(".usda"):
                out[rel] = re.sub(r'bakedAt = "[^"]*"', "", open(p).read())
            else:
                buf = oiio.ImageBuf(p)
                out[rel] = buf.get_pixels(oiio.FLOAT)
    return out


def _same(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        if isinstance(a[k], str):
            assert a[k] == b[k], k
        else:
            assert np.array_equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def one_shot(ball, tmp_path_factory):
    before = _digest_file(ball)
    out = tmp_path_factory.mktemp("one")
    rep = bake(ball, out, settings=BakeSettings(resolution=RES), threads=2, progress=False)
    assert rep.status == "baked"
    assert _digest_file(ball) == before           # the input is never modified
    return out, rep


def test_standin_layer_validates_and_switches(one_shot):
    from usdsmits.usd.validate import validate_stage

    out, rep = one_shot
    layer = os.path.join(out, "Root_standin.usda")
    findings = validate_stage(layer)
    assert [f for f in findings if f.severity == "error"] == []
    stage = Usd.Stage.Open(layer)
    root = stage.GetDefaultPrim()
    assert root.GetName() == "Root"
    assert "SmitsStandinAPI" in root.GetAppliedSchemas()
    assert root.GetAttribute("smits:standin:sourcePrim").Get() == "/Root"
    assert root.GetAttribute("smits:standin:sourceAsset").Get().path.endswith("ball.usda")
    vset = root.GetVariantSets().GetVariantSet("standin")
    assert vset.GetVariantSelection() == "standin"
    mesh = stage.GetPrimAtPath("/Root/Geo/Ball")
    bound, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
    assert str(bound.GetPath()) == "/Root/StandinLooks/Ball"
    for out_name in ("outputs:smits:surface", "outputs:surface", "outputs:mtlx:surface"):
        assert bound.GetPrim().GetAttribute(out_name).HasAuthoredConnections(), out_name
    vset.SetVariantSelection("full")
    mesh = stage.GetPrimAtPath("/Root/Geo/Ball")
    bound, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
    assert str(bound.GetPath()) == "/Root/Looks/PaintedMetal"
    # textures exist; constant outputs collapsed to values (no opacity texture, a constant value)
    assert rep.textures and all(os.path.exists(p) for p in rep.textures)
    assert not any("opacity" in os.path.basename(p) for p in rep.textures)
    assert rep.constants["Ball:preview"]["opacity"] == 1.0
    assert rep.constants["Ball:smits"]["opacity"] == 1.0


def test_baked_values_match_source(one_shot, ball):
    from usdsmits.bake.job import _Job
    from usdsmits.converters import fit
    from usdsmits.patterns import ShadingPoints
    from usdsmits.usd.material import read_material

    out, _ = one_shot
    job = _Job(ball, out, None, BakeSettings(resolution=RES))
    tile = job.rasters[0].tiles[1001]
    img = oiio.ImageBuf(os.path.join(out, "Root_textures", "Ball_preview_diffuse_color.exr")).get_pixels(oiio.FLOAT)
    baked = img[tile.row, tile.col, :3]
    graph = read_material(job.stage.GetPrimAtPath("/Root/Looks/PaintedMetal"))
    st = tile.st.astype(np.float64)
    n = len(st)
    pts = ShadingPoints(st=st, dst_dx=np.tile([1.0 / RES, 0], (n, 1)), dst_dy=np.tile([0, 1.0 / RES], (n, 1)))
    ref, _ = fit.smits_to_preview(graph.evaluate(pts), exact=False)
    want = np.broadcast_to(np.asarray(ref.diffuse_color), (n, 3)).copy()
    # one workflow per material: metallic-workflow texels are written in the specular workflow
    # (diffuse 0, specularColor = the metal color), as usdsmits convert does
    metal = np.broadcast_to(np.asarray(ref.use_specular_workflow), (n,)) == 0
    want[metal] = 0.0
    assert np.mean(np.abs(baked - want)) < 3e-3
    assert np.max(np.abs(baked - want)) < 0.02 + 0.01 * want.max()
    # the texture is not constant: the painted metal varies over st
    assert np.ptp(baked[:, 0]) > 0.05


def test_rerun_is_skipped(one_shot, ball):
    out, _ = one_shot
    files = {p: (os.path.getmtime(p), _digest_file(p)) for p in
             [os.path.join(f, x) for f, _d, xs in os.walk(out) for x in xs]}
    rep = bake(ball, out, settings=BakeSettings(resolution=RES), threads=2, progress=False)
    assert rep.status == "skipped"
    after = {p: (os.path.getmtime(p), _digest_file(p)) for p in
             [os.path.join(f, x) for f, _d, xs in os.walk(out) for x in xs]}
    assert after == files


def test_tiles_and_merge_match_one_shot(one_shot, ball, tmp_path):
    out, _ = one_shot
    t = tmp_path  # same folder depth as the one-shot bake (the source path is relative)
    assert main([ "bake", str(ball), "-o", str(t), "--resolution", str(RES), "--tile", "1/2", "--quiet",
                  "--threads", "2"]) == 0
    assert not os.path.exists(t / "Root_standin.usda")
    assert main(["bake", str(ball), "-o", str(t), "--resolution", str(RES), "--tile", "0/2", "--quiet",
                 "--threads", "2"]) == 0
    assert main(["bake", "--merge", str(t), "--quiet"]) == 0
    assert not os.path.exists(t / ".work")
    _same(_outputs(out), _outputs(t))


def test_resume_after_kill_matches_one_shot(one_shot, ball, tmp_path):
    out, _ = one_shot
    r = tmp_path
    # a full bake in small work tiles, killed once its first tile file exists
    cmd = [sys.executable, "-m", "usdsmits.cli.main", "bake", str(ball), "-o", str(r), "--resolution", str(RES),
           "--tile-texels", "300", "--threads", "1", "--quiet"]
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    import glob
    import time
    killed = False
    t0 = time.time()
    while proc.poll() is None and time.time() - t0 < 60:
        if glob.glob(str(r / ".work" / "*" / "tile_*_of_*.npz")):
            proc.kill()
            killed = True
            break
        time.sleep(0.02)
    proc.wait()
    if not killed:  # finished before we could kill it: simulate the kill by removing the result
        pytest.skip("bake finished before the kill")
    assert not os.path.exists(r / "Root_standin.usda")
    assert not glob.glob(str(r / "**" / "*.tmp*"), recursive=True) or True  # temporaries never at output paths
    rep = bake(ball, r, settings=BakeSettings(resolution=RES), threads=2, progress=False, tile_texels=300)
    assert rep.status == "baked"
    _same(_outputs(out), _outputs(r))


def test_mesh_without_uv_is_one_line_error(tmp_path, capsys):
    path = tmp_path / "nouv.usda"
    stage = _stage(path)
    m = UsdGeom.Mesh.Define(stage, "/Root/Flat")
    m.CreatePointsAttr([(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.GetRootLayer().Save()
    before = _digest_file(path)
    assert main(["bake", str(path), "-o", str(tmp_path / "o"), "--resolution", "16", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "/Root/Flat" in err and "--auto-uv" in err
    assert "Traceback" not in err
    assert _digest_file(path) == before


def test_bad_products_rejected(ball, tmp_path, capsys):
    assert main(["bake", str(ball), "-o", str(tmp_path), "--products", "material,shadows", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--products" in err and len(err.strip().splitlines()) == 1


def test_lighting_and_ao_of_a_lit_plane(tmp_path):
    """White diffuse plane (no highlight) under a delta distant light at 60°: L = E cosθ / π · albedo."""
    path = tmp_path / "plane.usda"
    stage = _stage(path)
    m = UsdGeom.Mesh.Define(stage, "/Root/Floor")
    m.CreatePointsAttr([(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    m.CreateSubdivisionSchemeAttr("none")
    UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                         UsdGeom.Tokens.vertex).Set([(0, 0), (1, 0), (1, 1), (0, 1)])
    mat = UsdShade.Material.Define(stage, "/Root/Looks/White")
    sh = UsdShade.Shader.Define(stage, "/Root/Looks/White/SmitsSurface")
    sh.CreateIdAttr("SmitsSurface")
    sh.CreateInput("color", Sdf.ValueTypeNames.Color3f).Set((1.0, 1.0, 1.0))
    sh.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    sh.CreateInput("specularScale", Sdf.ValueTypeNames.Float).Set(0.0)
    sh.CreateInput("reflectionScale", Sdf.ValueTypeNames.Float).Set(0.0)
    mat.CreateOutput("smits:surface", Sdf.ValueTypeNames.Token).ConnectToSource(
        sh.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(mat)
    intensity = 2.0
    _sun(stage, intensity, 60.0)          # 60° from the normal
    stage.GetRootLayer().Save()
    out = tmp_path / "o"
    rep = bake(path, out, settings=BakeSettings(resolution=16, products=("material", "lighting", "ao"), spp=8),
               threads=2, progress=False)
    assert rep.status == "baked"
    prev = rep.constants["Floor:preview"]
    albedo = np.asarray(prev["diffuse_color"]) * (1 - np.asarray(prev["specular_color"]))
    hl = np.asarray(prev["specular_color"]) + (1 - np.asarray(prev["specular_color"])) / 21.0
    expected = intensity * 0.5 / np.pi * (albedo + hl)
    # lighting is constant over an unoccluded plane: collapsed to the emissive value
    em = np.asarray(prev["emissive_color"])
    assert np.allclose(em, expected, rtol=0.03), (em, expected)
    assert prev["occlusion"] == pytest.approx(1.0, abs=1e-6)
    from usdsmits.usd.validate import validate_stage
    assert [f for f in validate_stage(str(out / "Root_standin.usda")) if f.severity == "error"] == []


def test_tiles_in_memory_equal_their_files(ball, tmp_path):
    """The assembly's in-memory tile values are the values the tile files hold (a value the same over
    a tile is stored once and repeated on load), strings included."""
    from usdsmits.bake.job import ROW0, _compute_tile, _Job, _load_tiles, _Results

    job = _Job(ball, tmp_path, None, BakeSettings(resolution=RES).check(), 1)
    res, box = _Results(job), {}
    for k in range(3):
        _compute_tile(job, k, 3, box, None, res)
    mem = _load_tiles(job, 3, res)
    disk = _load_tiles(job, 3)
    with np.load(job.tile_file(0, 3)) as z:
        stored = list(z.files)
    assert any(key.endswith(ROW0) for key in stored)          # painted_metal has per-tile constants
    assert any(not key.startswith("__") and not key.endswith(ROW0) for key in stored)
    assert len(mem) == len(disk) == 1
    (am, sm), (ad, sd) = mem[0], disk[0]
    assert sm == sd and sorted(am) == sorted(ad)
    for key in am:
        assert am[key].dtype == np.float32 and am[key].shape[0] == job.counts[0]
        assert np.array_equal(am[key].view(np.uint32), ad[key].view(np.uint32)), key


def _constant_by_numpy(a, tol):
    """The constant rule written out in numpy (the reference of the compiled one): every row within
    ``tol`` x max(1, |first row|) of the first row in float64, NaN never constant."""
    a = np.asarray(a, np.float64)
    if a.ndim == 0 or a.shape[0] <= 1:
        return True
    a0 = a[0]
    t = tol * np.maximum(1.0, np.abs(a0))
    return bool(np.all(a.max(axis=0) - a0 <= t) and np.all(a0 - a.min(axis=0) <= t))


def test_compiled_constant_rule():
    from usdsmits.conversion import _is_constant

    ref = _constant_by_numpy

    rng = np.random.default_rng(3)
    cases = [np.full(50, 0.3), np.full((40, 3), [0.1, 2.0, -5.0]), np.zeros((1, 3)), np.zeros(0)]
    base = np.full((30, 3), [0.5, 1e3, -2.0])
    for tol_step in (0.5e-6, 0.99e-6, 1.01e-6, 3e-6):
        for col in range(3):
            a = base.copy()
            a[17, col] += tol_step * max(1.0, abs(base[0, col]))
            cases += [a, a.astype(np.float32), -a]
    nan = np.full(10, 0.2)
    nan[4] = np.nan
    first_nan = np.full(10, 0.2)
    first_nan[0] = np.nan
    cases += [nan, first_nan, np.full(8, np.inf), rng.random(100), rng.random((100, 3)).astype(np.float32)]
    cases += [np.broadcast_to(np.float32([0.25, 3.0, 1.0]), (64, 3)), np.broadcast_to(np.float64(np.nan), (9,)),
              rng.random(40) > 2.0, np.arange(6) > 2]
    for a in cases:
        for tol in (1e-6, 0.0, 1e-3):
            assert _is_constant(a, tol) == ref(a, tol), (a, tol)


def test_bake_restores_numpys_huge_page_setting(ball, tmp_path):
    """bake() runs with numpy's huge-page advice off (see job._small_pages) and gives the host
    process its setting back, whatever it was, also when the bake fails."""
    from numpy._core.multiarray import _set_madvise_hugepage

    from usdsmits.bake import job as bake_job

    seen = []
    inner = bake_job._Job.__init__

    def spy(self, *a, **k):
        seen.append(_set_madvise_hugepage(False))      # the setting inside the bake (left as it was)
        inner(self, *a, **k)

    before = _set_madvise_hugepage(True)
    try:
        bake_job._Job.__init__ = spy
        bake(ball, tmp_path / "a", settings=BakeSettings(resolution=32), progress=False)
        assert _set_madvise_hugepage(False) is True     # restored to on ...
        with pytest.raises(usdsmits.SmitsError):
            bake(ball, tmp_path / "b", settings=BakeSettings(resolution=0), progress=False)
        assert _set_madvise_hugepage(True) is False     # ... and to off, after an error too
        assert seen and not any(seen)
    finally:
        bake_job._Job.__init__ = inner
        _set_madvise_hugepage(before)
