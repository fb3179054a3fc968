"""Standin bake: analytic lighting / AO of a sphere in a uniform dome, UV-seam coverage and padding,
bad inputs (one-line errors, exit code 2)."""

import os

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
oiio = pytest.importorskip("OpenImageIO")

from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt  # noqa: E402

import usdsmits  # noqa: E402,F401  (registers the schemas and Sdr nodes)
from usdsmits.bake import default_padding, dilate, rasterize  # noqa: E402
from usdsmits.bake.job import MAX_RESOLUTION, BakeSettings, bake  # noqa: E402
from usdsmits.cli.main import main  # noqa: E402
from usdsmits.trace.scene import MeshInfo, Scene  # noqa: E402


def _stage(path):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    return stage


def _sphere(stage, path, nu=32, nv=16):
    """A UV sphere of radius 1 (vertex normals = positions, st over tile 1001, triangles only)."""
    pts, st = [], []
    for j in range(nv + 1):
        th = np.pi * j / nv
        for i in range(nu + 1):
            ph = 2 * np.pi * i / nu
            pts.append((np.sin(th) * np.cos(ph), np.cos(th), -np.sin(th) * np.sin(ph)))
            st.append((i / nu, 1 - j / nv))
    fvi = []
    for j in range(nv):
        for i in range(nu):
            a, b = j * (nu + 1) + i, (j + 1) * (nu + 1) + i
            if j > 0:
                fvi += [a, b, a + 1]
            if j < nv - 1:
                fvi += [a + 1, b, b + 1]
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pts]))
    m.CreateFaceVertexCountsAttr([3] * (len(fvi) // 3))
    m.CreateFaceVertexIndicesAttr(fvi)
    m.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pts]))
    m.SetNormalsInterpolation("vertex")
    m.CreateSubdivisionSchemeAttr("none")
    UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        Vt.Vec2fArray([Gf.Vec2f(*s) for s in st]))
    return m


def _white_diffuse(stage, path="/Root/Looks/White", color=0.8):
    mat = UsdShade.Material.Define(stage, path)
    sh = UsdShade.Shader.Define(stage, f"{path}/SmitsSurface")
    sh.CreateIdAttr("SmitsSurface")
    sh.CreateInput("color", Sdf.ValueTypeNames.Color3f).Set((color, color, color))
    sh.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    sh.CreateInput("specularScale", Sdf.ValueTypeNames.Float).Set(0.0)
    sh.CreateInput("reflectionScale", Sdf.ValueTypeNames.Float).Set(0.0)
    mat.CreateOutput("smits:surface", Sdf.ValueTypeNames.Token).ConnectToSource(
        sh.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    return mat


DOME = 1.5


@pytest.fixture(scope="module")
def dome_sphere(tmp_path_factory):
    """A white-ish diffuse sphere alone in a uniform (untextured) dome of radiance DOME."""
    d = tmp_path_factory.mktemp("dome")
    path = d / "sphere.usda"
    stage = _stage(path)
    m = _sphere(stage, "/Root/Ball")
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(_white_diffuse(stage))
    dome = UsdLux.DomeLight.Define(stage, "/Root/Sky")
    dome.CreateIntensityAttr(DOME)
    stage.GetRootLayer().Save()
    out = d / "o"
    rep = bake(path, out, settings=BakeSettings(resolution=32, products=("material", "lighting", "ao"), spp=32),
               threads=2, progress=False)
    assert rep.status == "baked"
    return path, out, rep


def _covered(job_out, path, name):
    """Per covered texel values of the texture ``name`` of the standin of ``path``."""
    from usdsmits.bake.job import _Job

    job = _Job(path, job_out, None, BakeSettings(resolution=32))
    tile = job.rasters[0].tiles[1001]
    img = oiio.ImageBuf(os.path.join(job_out, "Root_textures", name)).get_pixels(oiio.FLOAT)
    return img[tile.row, tile.col], tile.position


def test_ao_of_a_convex_sphere_is_one(dome_sphere):
    _path, _out, rep = dome_sphere
    # nothing occludes a convex sphere: AO is exactly 1 everywhere and collapses to a constant
    assert rep.constants["Ball:preview"]["occlusion"] == pytest.approx(1.0, abs=1e-9)
    assert not any(os.path.basename(p).startswith("Ball_ao") for p in rep.textures)


def test_lighting_of_a_diffuse_sphere_in_a_uniform_dome(dome_sphere):
    path, out, rep = dome_sphere
    prev = rep.constants["Ball:preview"]
    f0 = np.asarray(prev["specular_color"], np.float64)
    albedo = np.asarray(prev["diffuse_color"], np.float64) * (1 - f0) + f0 + (1 - f0) / 21.0
    assert 0.6 < albedo.mean() < 0.9                     # white-ish
    expected = DOME * albedo                             # E = pi L over the hemisphere, L_out = E / pi * A
    assert "emissive_color" not in prev                  # per-texel Monte Carlo estimates: a texture
    values, position = _covered(out, path, "Ball_preview_emissive_color.exr")
    values = values[:, :3].astype(np.float64)
    # the mean over the ~700 texels (32 samples each) is within a few percent of the analytic value,
    # on the whole sphere and on each half (no bias with the direction the texel faces)
    assert np.allclose(values.mean(axis=0), expected, rtol=0.03), (values.mean(axis=0), expected)
    for half in (position[:, 1] > 0.2, position[:, 1] < -0.2, position[:, 0] > 0.2):
        assert np.allclose(values[half].mean(axis=0), expected, rtol=0.05), (values[half].mean(axis=0), expected)
    # per texel: unbiased noise of 32 samples (relative spread about 0.23 for the dome's sampling)
    rel = values[:, 0] / expected[0] - 1.0
    assert np.std(rel) < 0.35


# ---------------------------------------------------------------------------------------------- seams

def _scene(pos, st):
    pos = np.asarray(pos, np.float32)
    st = np.asarray(st, np.float32)
    n = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    nrm = np.repeat(n[:, None], 3, axis=1).astype(np.float32)
    tan = np.zeros(pos.shape[:2] + (4,), np.float32)
    tan[..., 0], tan[..., 3] = 1.0, 1.0
    t = len(pos)
    flat = pos.reshape(-1, 3)
    return Scene(pos, nrm, st, tan, np.ones(t, bool), np.full(t, -1, np.int32), np.zeros(t, np.int32), [],
                 [MeshInfo("/islands", 0, t, True, "st")], np.stack([flat.min(0), flat.max(0)]), "test")


def _islands():
    """Three UV islands with edges at odd angles (a skewed quad of two triangles, a thin triangle, a
    triangle crossing into tile 1002) and their 3D triangles (a flat layout)."""
    st = np.array([
        [[0.071, 0.083], [0.412, 0.137], [0.377, 0.461]],
        [[0.071, 0.083], [0.377, 0.461], [0.052, 0.398]],
        [[0.55, 0.10], [0.93, 0.23], [0.57, 0.13]],          # a sliver
        [[0.62, 0.52], [1.27, 0.66], [0.71, 0.94]],          # crosses s = 1 (tiles 1001 and 1002)
    ])
    pos = np.concatenate([st, np.zeros(st.shape[:2] + (1,))], axis=-1)
    return pos, st


def _texels_touched(st, res, samples=40000, seed=1):
    """Texels (tile, row, col) whose square holds random interior points of the triangles."""
    rng = np.random.default_rng(seed)
    out = set()
    for tri in st:
        r = rng.random((samples, 2))
        flip = r.sum(axis=1) > 1
        r[flip] = 1 - r[flip]
        p = tri[0] + r[:, :1] * (tri[1] - tri[0]) + r[:, 1:] * (tri[2] - tri[0])
        tu, tv = np.floor(p[:, 0]).astype(int), np.floor(p[:, 1]).astype(int)
        col = np.floor((p[:, 0] - tu) * res).astype(int)
        row = res - 1 - np.floor((p[:, 1] - tv) * res).astype(int)
        for k in set(zip((1001 + tu + 10 * tv).tolist(), row.tolist(), col.tolist())):
            out.add(k)
    return out


@pytest.mark.parametrize("res", [32, 100])
def test_every_texel_touched_by_a_triangle_is_covered(res):
    pos, st = _islands()
    r = rasterize(_scene(pos, st), 0, res)
    covered = {(t, int(a), int(b)) for t, tile in r.tiles.items() for a, b in zip(tile.row, tile.col)}
    touched = _texels_touched(st, res)
    missing = touched - covered
    assert not missing, sorted(missing)[:10]
    assert sorted(r.tiles) == [1001, 1002]


@pytest.mark.parametrize("res", [32, 100])
def test_dilation_fills_the_texels_around_every_island(res):
    from scipy.ndimage import binary_dilation

    pos, st = _islands()
    r = rasterize(_scene(pos, st), 0, res)
    pad = default_padding(res)
    for tile in r.tiles.values():
        mask = tile.mask
        values = np.full((tile.count, 3), 0.25)       # the island's value
        img = tile.image(values)
        out, filled = dilate(img, mask, pad, return_mask=True)
        ring = binary_dilation(mask, structure=np.ones((3, 3), bool), iterations=pad)
        assert np.all(filled[ring]), "a texel within the padding of an island stayed unfilled"
        # every texel just outside an island (ring 1) and the whole padding carry the island's value
        ring1 = binary_dilation(mask, structure=np.ones((3, 3), bool)) & ~mask
        assert ring1.any()
        assert np.allclose(out[ring1], 0.25)
        assert np.allclose(out[ring], 0.25)
        assert np.all(out[~ring] == 0.0)                # nothing beyond the padding
        assert np.array_equal(out[mask], img[mask])     # covered texels unchanged


def test_baked_texture_has_no_unfilled_texel_at_the_seams(tmp_path):
    """Through the whole bake: the sphere's seam column and poles, dilated in the written texture."""
    path = tmp_path / "ball.usda"
    stage = _stage(path)
    m = _sphere(stage, "/Root/Ball", nu=12, nv=6)
    looks = stage.DefinePrim("/Root/Looks", "Scope")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    looks.GetReferences().AddReference(os.path.join(here, "examples", "materials", "painted_metal.usda"),
                                       "/Root/Materials")
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(
        UsdShade.Material(stage.GetPrimAtPath("/Root/Looks/PaintedMetal")))
    stage.GetRootLayer().Save()
    out = tmp_path / "o"
    rep = bake(path, out, settings=BakeSettings(resolution=24), threads=2, progress=False)
    tex = [p for p in rep.textures if p.endswith("Ball_preview_specular_color.exr")]
    assert tex
    img = oiio.ImageBuf(tex[0]).get_pixels(oiio.FLOAT)
    # the UV sphere's chart covers the whole tile (seam columns s = 0 and 1, pole rows): with
    # conservative coverage and dilation no texel keeps the background (0)
    assert np.all(np.any(img[..., :3] > 0.0, axis=-1))


# ---------------------------------------------------------------------------------------------- bad input

def _one_line_exit_2(capsys, argv, *needles):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err
    return err


def _plane(path, st=None, normals=None):
    stage = _stage(path)
    m = UsdGeom.Mesh.Define(stage, "/Root/Floor")
    m.CreatePointsAttr([(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    m.CreateSubdivisionSchemeAttr("none")
    UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        st if st is not None else [(0, 0), (1, 0), (1, 1), (0, 1)])
    if normals is not None:
        m.CreateNormalsAttr(normals)
        m.SetNormalsInterpolation("vertex")
    stage.GetRootLayer().Save()
    return path


def test_zero_area_uvs_are_a_one_line_error(tmp_path, capsys):
    p = _plane(tmp_path / "flat_st.usda", st=[(0.5, 0.5)] * 4)
    _one_line_exit_2(capsys, ["bake", str(p), "-o", str(tmp_path / "o"), "--resolution", "16", "--quiet"],
                     "zero UV area")
    assert not os.path.exists(tmp_path / "o" / "Root_standin.usda")


def test_nan_normals_are_a_one_line_error(tmp_path, capsys):
    nan = float("nan")
    p = _plane(tmp_path / "nan_n.usda", normals=[(0, 1, 0), (nan, nan, nan), (0, 1, 0), (0, 1, 0)])
    _one_line_exit_2(capsys, ["bake", str(p), "-o", str(tmp_path / "o"), "--resolution", "16", "--quiet"],
                     "/Root/Floor", "NaN")


def test_unwritable_output_folder_is_a_one_line_error(tmp_path, capsys):
    p = _plane(tmp_path / "plane.usda")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    _one_line_exit_2(capsys, ["bake", str(p), "-o", str(blocker / "sub"), "--resolution", "16", "--quiet"],
                     "output folder")
    if os.geteuid() != 0:          # permissions mean nothing to root
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            _one_line_exit_2(capsys, ["bake", str(p), "-o", str(ro / "sub"), "--resolution", "16", "--quiet"],
                             "not writable")
        finally:
            ro.chmod(0o755)


@pytest.mark.parametrize("res", ["0", str(MAX_RESOLUTION * 4), "-3"])
def test_resolution_out_of_range_is_a_one_line_error(tmp_path, capsys, res):
    p = _plane(tmp_path / "plane.usda")
    _one_line_exit_2(capsys, ["bake", str(p), "-o", str(tmp_path / "o"), "--resolution", res, "--quiet"],
                     "--resolution")
    assert MAX_RESOLUTION == 16384


# ---------------------------------------------------------------------------------------------- fit inputs

def _random_stacks(P, seed=5):
    """Stacks with per-point inputs: over and coat layers, masks with exact 0 and 1 regions,
    transmission, thin coats, anisotropy."""
    from usdsmits.model.layering import Layer, Stack
    from usdsmits.model.params import SmitsParams

    rng = np.random.default_rng(seed)

    def params(**kw):
        return SmitsParams(color=rng.uniform(0, 1, (P, 3)), roughness=rng.uniform(0, 1, P),
                           metallic=rng.uniform(0, 1, P), **kw)

    def mask():
        a = rng.uniform(0, 1, P)
        a[rng.uniform(size=P) < 0.2] = 0.0
        a[rng.uniform(size=P) < 0.2] = 1.0
        return a

    return {
        "over and coat": Stack([Layer(params()), Layer(params(), presence=mask()),
                                Layer(params(transmission=rng.uniform(0, 1, P)), presence=mask(), mode="coat"),
                                Layer(params(), presence=mask())]),
        "coats": Stack([Layer(params(anisotropy=rng.uniform(-1, 1, P))),
                        Layer(params(transmission=1.0), presence=mask(), mode="coat"),
                        Layer(params(transmission=0.7, thin=True), presence=mask(), mode="coat")]),
        "transmissive": Stack([Layer(params(transmission=rng.uniform(0, 1, P))), Layer(params(), presence=mask())]),
    }


def _fit_fields(src):
    import dataclasses

    from usdsmits.converters import fit

    prev, _ = fit.smits_to_preview(src, exact=False)
    opbr, _ = fit.smits_to_openpbr(src)
    one, _ = fit.smits_to_single_layer(src, openpbr=opbr)
    out = {}
    for prefix, p in (("preview", prev), ("openpbr", opbr), ("smits", one.layers[0].params)):
        for f in dataclasses.fields(p):
            v = getattr(p, f.name)
            if f.init and not isinstance(v, str):
                out[f"{prefix}.{f.name}"] = np.asarray(v)
    return out


def test_front_face_collapse_gives_the_fits_the_same_lobes_and_results():
    from usdsmits.converters import fit
    from usdsmits.model import layout as LY

    for name, stack in _random_stacks(600).items():
        both = stack.collapse(dtype=np.float64)
        front = stack.collapse(dtype=np.float64, faces="front")
        want = sorted(s for s in both.lobes if s < LY.SLOTS_PER_FACE)
        assert sorted(front.lobes) == want, name
        assert len(want) < len(both.lobes), name       # the full collapse has back-face lobes to skip
        for s in want:
            for f in ("cperp", "cpar", "normal", "tangent", "p_t", "p_b", "eta", "fresnel_p"):
                a, b = getattr(both.lobes[s], f), getattr(front.lobes[s], f)
                assert (a is None) == (b is None), (name, s, f)
                if a is not None:
                    assert np.array_equal(a, b), (name, s, f)
        full = _fit_fields(fit.prepare(stack, lobes=both))
        fast = _fit_fields(fit.prepare(stack, lobes=front))
        for k in full:
            assert np.array_equal(full[k], fast[k]), (name, k)


def test_compiled_lobe_merge_and_energy_equal_the_record_path():
    from usdsmits.model import layering as L
    from usdsmits.model import layout as LY

    P = 500
    lobes = _random_stacks(P)["over and coat"].collapse(dtype=np.float64).lobes
    slots = {"D": (LY.DIFFUSE, LY.DIFFUSE), "S": LY.SPECULAR, "R": LY.REFLECTION}
    for cat, (s0, s1) in slots.items():
        a, b = L._expand(lobes[s0], P), lobes[s1]        # one per-point lobe, one as the collapse gives it
        rec = np.empty((P, L.N_REC))
        L._merge_points(L._CAT_ID[cat], L._records_of([a, b], cat, P), rec)
        want = L._lobe_of_record(rec, cat)
        got = L.merge_lobes(a, b, cat, P)
        for f in ("cperp", "cpar", "normal", "tangent", "p_t", "p_b", "eta", "fresnel_p"):
            x, y = getattr(want, f), getattr(got, f)
            assert (x is None) == (y is None), (cat, f)
            if x is not None:
                assert np.array_equal(x, y), (cat, f)
        e = np.empty(P)
        L._energy_points(L._CAT_ID[cat], L._records_of([a], cat, P), e)
        assert np.array_equal(e, L.lobe_energy(a, cat)), cat


def test_texels_with_identical_inputs_are_fitted_once(monkeypatch):
    from usdsmits.bake import products
    from usdsmits.converters import fit

    P = 400
    stack = _random_stacks(P)["over and coat"]
    # every point four times, shuffled: 1600 texels, 400 distinct inputs
    rng = np.random.default_rng(2)
    order = rng.permutation(np.repeat(np.arange(P), 4))
    inputs = products._stack_inputs(stack, P)
    assert {(o, n) for o, n, _a in inputs} >= {(1, "presence"), (2, "presence"), (3, "color")}
    big = products._stack_rows(stack, P, inputs, order)
    rep, inv = products._distinct_texels(products._stack_inputs(big, len(order)), len(order))
    assert len(rep) == P
    assert np.array_equal(order[rep][inv], order)              # every texel grouped with its own inputs
    assert np.array_equal(np.sort(order[rep]), np.arange(P))
    fitted = []
    real = products._fit_stack
    monkeypatch.setattr(products, "_fit_stack", lambda s, m: (fitted.append(m), real(s, m))[1])

    def fit_all(stack, m):
        got = {}

        def put(key, v, rows, inv):
            if key not in got:
                got[key] = np.full((m,) + v.shape[1:], np.nan)
            if inv is None:
                got[key][rows] = v
            else:
                products.scatter_rows(v.reshape(len(v), -1), inv, got[key].reshape(m, -1))
        products._fit_distinct(stack, m, put)
        return got

    got = fit_all(big, len(order))
    assert fitted == [P]
    want = _fit_fields(fit.prepare(stack, lobes=fit.collapsed(stack)))
    for k, v in want.items():
        g = got[k]
        v = np.broadcast_to(v, (P,) + g.shape[1:])[order]
        # a point's fit is its own (up to the float rounding of a batch's order of work)
        np.testing.assert_allclose(g, v, rtol=1e-6, atol=1e-6, err_msg=k)
    # all distinct: fitted as they are
    fitted.clear()
    got = fit_all(stack, P)
    assert fitted == [P]
    for k, v in want.items():
        assert np.array_equal(got[k], np.broadcast_to(v, got[k].shape)), k
