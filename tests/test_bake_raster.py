"""UV rasterization for standin bakes (usdsmits.bake.raster)."""

import math
import warnings

import numpy as np
import pytest

from usdsmits.bake import (BakeWarning, default_padding, dilate, rasterize, tile_origin, udim_tile)
from usdsmits.errors import SmitsError
from usdsmits.trace.scene import MeshInfo, Scene, load_mesh_file, load_usd_scene


def make_scene(pos, st, name="/World/Mesh", has_uv=True, source="mem.usda"):
    pos = np.asarray(pos, np.float32)
    t = len(pos)
    n = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.tile([0, 0, 1.0], (t, 1)), where=length > 0)
    nrm = np.repeat(n[:, None], 3, axis=1).astype(np.float32)
    tan = np.zeros((t, 3, 4), np.float32)
    tan[..., 0], tan[..., 3] = 1.0, 1.0
    st = np.zeros((t, 3, 2), np.float32) if st is None else np.asarray(st, np.float32)
    flat = pos.reshape(-1, 3)
    return Scene(pos, nrm, st, tan, np.full(t, has_uv), np.full(t, -1, np.int32), np.zeros(t, np.int32), [],
                 [MeshInfo(name, 0, t, has_uv, "st" if has_uv else None)],
                 np.stack([flat.min(0), flat.max(0)]), source)


QUAD_ST = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)


def quad(sx=2.0, sy=3.0, z=0.0, st=QUAD_ST):
    """Two triangles mapping st (s, t) linearly to world (sx * s, sy * t, z)."""
    pos = np.concatenate([QUAD_ST * [sx, sy], np.full((2, 3, 1), z)], axis=-1)
    return pos, np.asarray(st, float)


def test_unit_quad_covers_every_texel_once_with_the_analytic_mapping():
    pos, st = quad()
    with warnings.catch_warnings():
        warnings.simplefilter("error", BakeWarning)
        r = rasterize(make_scene(pos, st), 0, 16)
    assert list(r) == [1001] and r.report.tiles == [1001]
    t = r[1001]
    assert t.count == 256 and r.report.covered_texels == 256
    assert np.bincount(t.flat_index, minlength=256).tolist() == [1] * 256
    assert t.inside.all() and not t.overlap.any() and r.report.overlap_share == 0.0
    # texel centers: row 0 is the top of the image (t close to 1), as OpenImageIO stores images
    centers = t.texel_st()
    top_left = (t.row == 0) & (t.col == 0)
    np.testing.assert_allclose(centers[top_left][0], [0.5 / 16, 1 - 0.5 / 16])
    np.testing.assert_allclose(t.st, centers, atol=1e-6)
    np.testing.assert_allclose(t.position, np.column_stack([2 * centers[:, 0], 3 * centers[:, 1],
                                                            np.zeros(256)]), atol=1e-5)
    # barycentrics in Embree's convention reproduce the position
    p = np.asarray(pos)[t.triangle]
    u, v = t.bary[:, :1], t.bary[:, 1:]
    np.testing.assert_allclose((1 - u - v) * p[:, 0] + u * p[:, 1] + v * p[:, 2], t.position, atol=1e-5)
    np.testing.assert_allclose(t.normal, np.tile([0, 0, 1.0], (256, 1)), atol=1e-6)
    np.testing.assert_allclose(t.tangent, np.tile([1.0, 0, 0], (256, 1)), atol=1e-6)
    np.testing.assert_allclose(t.bitangent, np.tile([0, 1.0, 0], (256, 1)), atol=1e-6)
    np.testing.assert_allclose(t.dpdx, np.tile([2 / 16, 0, 0], (256, 1)), atol=1e-6)
    np.testing.assert_allclose(t.dpdy, np.tile([0, 3 / 16, 0], (256, 1)), atol=1e-6)
    np.testing.assert_allclose(t.dst_dx, [1 / 16, 0])
    np.testing.assert_allclose(t.dst_dy, [0, 1 / 16])
    assert t.mask.all()
    img = t.image(t.position)
    np.testing.assert_allclose(img[0, 0], [2 * 0.5 / 16, 3 * (1 - 0.5 / 16), 0], atol=1e-6)


def test_non_square_resolution_and_row_order():
    pos, st = quad()
    t = rasterize(make_scene(pos, st), 0, (8, 4))[1001]
    assert t.count == 32 and t.width == 8 and t.height == 4
    rows_t = {int(r): float(s) for r, s in zip(t.row, t.st[:, 1])}
    assert [rows_t[r] for r in range(4)] == pytest.approx([0.875, 0.625, 0.375, 0.125])


def test_sliver_smaller_than_a_texel_still_covers_texels():
    # a triangle of 1e-4 texel^2 inside texel (5, 7) of a 16x16 tile, with no texel center in it
    c = np.array([5.2, 7.3]) / 16
    st = np.array([[c, c + [0.01 / 16, 0], c + [0, 0.02 / 16]]])
    pos = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float)
    r = rasterize(make_scene(pos, st), 0, 16)
    t = r[1001]
    assert t.count >= 1
    assert (5, 16 - 1 - 7) in set(zip(t.col.tolist(), t.row.tolist()))
    assert not t.inside.any()
    assert (t.bary >= -1e-6).all() and (t.bary.sum(axis=1) <= 1 + 1e-6).all()   # clamped onto it
    # the sample is the point of the triangle nearest the texel center (brute force over the sliver)
    a, b = np.meshgrid(np.linspace(0, 1, 401), np.linspace(0, 1, 401))
    keep = a + b <= 1
    pts = st[0, 0] + a[keep][:, None] * (st[0, 1] - st[0, 0]) + b[keep][:, None] * (st[0, 2] - st[0, 0])
    for k in range(t.count):
        nearest = pts[np.argmin(np.linalg.norm(pts - t.texel_st()[k], axis=1))]
        np.testing.assert_allclose(t.st[k], nearest, atol=2e-6)
    # a long needle 1e-3 texels wide crossing the tile covers every column it passes through
    st = np.array([[[0.05, 0.5], [0.95, 0.5], [0.95, 0.5 + 1e-3 / 64]]])
    t = rasterize(make_scene(pos, st), 0, 64)[1001]
    cols = set(t.col.tolist())
    assert set(range(4, 61)) <= cols
    assert np.all(t.position[:, :2] >= -1e-6) and np.all(t.position.sum(axis=1) <= 1 + 1e-5)


def test_conservative_border_texels_take_the_nearest_triangle():
    # a triangle covering only part of the tile: texels cut by its edges are covered, centers outside
    st = np.array([[[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]])
    pos = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float)
    t = rasterize(make_scene(pos, st), 0, 32)[1001]
    centers = t.texel_st()
    inside_exact = (centers[:, 0] > 0.1) & (centers[:, 1] > 0.1) & (centers.sum(axis=1) < 1.0)
    assert np.array_equal(t.inside, inside_exact)
    # every texel whose square touches the triangle (brute force on a fine sample of it) is covered
    rng = np.random.default_rng(0)
    a, b = rng.random((2, 200_000))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    pts = st[0, 0] + a[:, None] * (st[0, 1] - st[0, 0]) + b[:, None] * (st[0, 2] - st[0, 0])
    need = set(zip(np.floor(pts[:, 0] * 32).astype(int).tolist(),
                   (31 - np.floor(pts[:, 1] * 32).astype(int)).tolist()))
    got = set(zip(t.col.tolist(), t.row.tolist()))
    assert need <= got
    assert len(got) <= len(need) + 4       # and nothing far away (grazed corners at most)
    # outside samples lie on the triangle's boundary (clamped)
    out = ~t.inside
    assert out.any()
    s = t.st[out].astype(float)
    on_edge = (np.abs(s[:, 0] - 0.1) < 1e-6) | (np.abs(s[:, 1] - 0.1) < 1e-6) | (np.abs(s.sum(1) - 1) < 1e-6)
    assert on_edge.all()


def test_overlapping_uvs_warn_with_the_share_of_texels():
    pos_a, st_a = quad()
    pos_b, st_b = quad(z=1.0, st=QUAD_ST * [0.5, 1.0])            # second quad on the left half
    scene = make_scene(np.concatenate([pos_a, pos_b]), np.concatenate([st_a, st_b]), name="/World/Overlap")
    with pytest.warns(BakeWarning, match=r"/World/Overlap.*overlapping UVs"):
        r = rasterize(scene, 0, 16)
    assert r.report.overlap_share == pytest.approx(0.5, abs=0.04)
    assert r.report.overlap_texels == int(np.count_nonzero(r[1001].overlap))
    assert not r[1001].overlap[r[1001].col >= 8].any()
    # a clean mesh whose triangles share edges (a 9x9 grid) does not warn and reports zero
    n = 9
    g = np.linspace(0, 1, n + 1)
    tris_st = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = (g[i], g[j]), (g[i + 1], g[j]), (g[i + 1], g[j + 1]), (g[i], g[j + 1])
            tris_st += [[a, b, c], [a, c, d]]
    tris_st = np.array(tris_st)
    pos = np.concatenate([tris_st, np.zeros(tris_st.shape[:2] + (1,))], axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", BakeWarning)
        r = rasterize(make_scene(pos, tris_st), 0, 37)
    assert r.report.overlap_texels == 0 and r.covered_texels == 37 * 37


def test_udim_tiles_and_clipping():
    st = QUAD_ST * [1.0, 1.0] + [0.5, 0.0]                       # s in 0.5..1.5: tiles 1001 and 1002
    pos, _ = quad()
    r = rasterize(make_scene(pos, st), 0, 16)
    assert sorted(r.tiles) == [1001, 1002]
    left, right = r[1001], r[1002]
    assert left.count == 128 and right.count == 128
    assert set(left.col.tolist()) == set(range(8, 16)) and set(right.col.tolist()) == set(range(8))
    assert (right.st[:, 0] >= 1.0).all() and (right.st[:, 0] <= 1.5).all()
    np.testing.assert_allclose(right.position[:, 0], 2 * (right.texel_st()[:, 0] - 0.5), atol=1e-5)
    # t across tiles 1001 / 1011, and a quad touching s = 1 exactly stays in tile 1001
    r = rasterize(make_scene(pos, QUAD_ST * [1.0, 2.0]), 0, 8)
    assert sorted(r.tiles) == [1001, 1011] and r[1011].count == 64
    assert list(rasterize(make_scene(pos, QUAD_ST), 0, 8)) == [1001]
    # far tile: 1100 is s in 9..10, t in 9..10
    r = rasterize(make_scene(pos, QUAD_ST + 9.0), 0, 4)
    assert list(r) == [1100] and r[1100].count == 16 and r[1100].origin == (9, 9)
    assert udim_tile(9.5, 9.5) == 1100 and udim_tile(0.0, 0.0) == 1001 and tile_origin(1012) == (1, 1)
    with pytest.raises(SmitsError, match=r"mem.usda: /World/Neg: st spans .* UDIM"):
        rasterize(make_scene(pos, QUAD_ST - 0.25, name="/World/Neg"), 0, 8)


def test_degenerate_triangles_are_skipped_and_counted():
    pos, st = quad()
    line_st = np.array([[[0.1, 0.1], [0.5, 0.5], [0.9, 0.9]]])              # zero UV area
    flat_pos = np.array([[[0, 0, 0], [1, 1, 0], [2, 2, 0]]], float)         # zero world area
    good_pos = np.array([[[0, 0, 5], [1, 0, 5], [0, 1, 5]]], float)
    scene = make_scene(np.concatenate([pos, good_pos, flat_pos]),
                       np.concatenate([st, line_st, QUAD_ST[:1] * 0.5]))
    r = rasterize(scene, 0, 16)
    assert r.report.degenerate_uv == 1 and r.report.degenerate_3d == 1 and r.report.rasterized == 2
    assert r.covered_texels == 256 and set(np.unique(r[1001].triangle).tolist()) == {0, 1}


def test_dilation_keeps_covered_texels_and_fills_n_rings():
    from scipy import ndimage
    rng = np.random.default_rng(3)
    h, w = 40, 50
    yy, xx = np.mgrid[:h, :w]
    mask = (yy - 20) ** 2 + (xx - 22) ** 2 < 60
    mask[5, 40] = True                                                 # a lone texel too
    img = rng.random((h, w, 3)).astype(np.float32)
    img[~mask] = 0.0
    out, filled = dilate(img, mask, pixels=3, return_mask=True)
    assert out.dtype == img.dtype and out.shape == img.shape
    assert np.array_equal(out[mask], img[mask])
    expect = ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool), iterations=3)
    assert np.array_equal(filled, expect)
    ring = expect & ~mask
    assert (out[ring] > 0).all()
    lo, hi = img[mask].min(axis=0), img[mask].max(axis=0)
    assert (out[ring] >= lo - 1e-6).all() and (out[ring] <= hi + 1e-6).all()
    assert (out[~expect] == 0).all()
    # the first ring next to the lone texel copies it exactly
    np.testing.assert_array_equal(out[4, 41], img[5, 40])
    # 2-D images, fill-all, defaults
    full = dilate(img[..., 0], mask, pixels=-1)
    assert full.shape == (h, w) and (full > 0).all() and np.array_equal(full[mask], img[mask, 0])
    assert default_padding(512) == 4 and default_padding(1024) == 8 and default_padding(4096) == 16
    assert default_padding(64) == 4 and default_padding(2048, mip_levels=3) == 8


def _write_usd_mesh(path, with_st=True):
    from pxr import Sdf, Usd, UsdGeom, Vt
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/World")
    mesh = UsdGeom.Mesh.Define(stage, "/World/Plane")
    n = 4
    pts, st, counts, idx = [], [], [], []
    for j in range(n + 1):
        for i in range(n + 1):
            pts.append((i / n * 2.0, j / n * 2.0, 0.0))
            st.append((i / n, j / n))
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            counts.append(4)
            idx += [a, a + 1, a + n + 2, a + n + 1]
    mesh.CreatePointsAttr(pts)
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(idx)
    if with_st:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.vertex)
        pv.Set(Vt.Vec2fArray(st))
    stage.GetRootLayer().Save()
    return path


def test_mesh_without_uvs_is_a_one_line_error_naming_the_mesh(tmp_path):
    path = _write_usd_mesh(tmp_path / "nouv.usda", with_st=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = load_usd_scene(path)
    with pytest.raises(SmitsError) as err:
        rasterize(scene, 0, 32)
    msg = str(err.value)
    assert "\n" not in msg and "/World/Plane" in msg and "nouv.usda" in msg and "auto-uv" in msg


def test_auto_uv_unwraps_with_xatlas(tmp_path):
    pytest.importorskip("xatlas")
    import trimesh
    from usdsmits.bake import auto_unwrap
    ico = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / "ico.ply"
    ico.export(path)
    scene = load_mesh_file(path)
    assert not scene.meshes[0].has_uv
    with pytest.raises(SmitsError, match="no texture coordinates"):
        rasterize(scene, 0, 64)
    st, tan = auto_unwrap(scene, 0, resolution=128)
    assert st.shape == (scene.triangle_count, 3, 2) and tan.shape == (scene.triangle_count, 3, 4)
    assert st.min() >= 0 and st.max() <= 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", BakeWarning)       # xatlas charts do not overlap
        r = rasterize(scene, 0, 128, auto_uv=True)
    assert r.report.auto_uv and list(r) == [1001] and r.st.shape == st.shape
    t = r[1001]
    assert t.count > 0.3 * 128 * 128
    np.testing.assert_allclose(np.linalg.norm(t.position, axis=1), 1.0, atol=0.03)
    np.testing.assert_allclose(np.abs(np.sum(t.tangent * t.normal, axis=1)), 0.0, atol=1e-5)
    # the new tangents follow the new UVs: dP/ds of each texel's triangle is along +tangent
    assert np.mean(np.sum(t.dpdx * t.tangent, axis=1) > 0) > 0.99
    # xatlas runs in a child process; its failures (and crashes) become one-line errors naming the mesh
    from usdsmits.bake.unwrap import _run_xatlas
    with pytest.raises(SmitsError, match=r"^x\.usda: /M: automatic UV unwrap failed: xatlas failed") as err:
        _run_xatlas(np.zeros((3, 3), np.float32), np.array([[0, 1, 7]], np.uint32), 64, 2, "x.usda: /M")
    assert "\n" not in str(err.value)


def _uv_area(st):
    d1, d2 = st[:, 1] - st[:, 0], st[:, 2] - st[:, 0]
    return 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]).sum()


def test_usd_sphere_coverage_matches_its_uv_area(tmp_path):
    from pxr import Usd, UsdGeom
    path = tmp_path / "sphere.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Sphere.Define(stage, "/World/Ball").CreateRadiusAttr(2.0)
    stage.GetRootLayer().Save()
    scene = load_usd_scene(path)
    assert scene.meshes[0].has_uv and scene.meshes[0].path == "/World/Ball"
    res = 128
    with warnings.catch_warnings():
        warnings.simplefilter("error", BakeWarning)
        r = rasterize(scene, "/World/Ball", res)
    assert list(r) == [1001]
    t = r[1001]
    area = _uv_area(scene.st.astype(float))
    assert area == pytest.approx(1 - 1 / 24, rel=1e-4)             # the pole triangles are dropped
    # texel centers inside the charts: the UV area in texels, up to pixel-boundary effects
    assert abs(r.report.inside_texels - area * res * res) < 2 * res
    assert r.report.covered_texels >= r.report.inside_texels
    # on the tessellated sphere: chord sag of a 48 x 24 cell is at most 1 - cos(pi/48)^2 ~ 0.43 %
    np.testing.assert_allclose(np.linalg.norm(t.position, axis=1), 2.0, rtol=5e-3)
    np.testing.assert_allclose(np.sum(t.normal * t.position / 2.0, axis=1), 1.0, atol=6e-3)
    np.testing.assert_allclose(np.linalg.norm(t.bitangent, axis=1), 1.0, atol=1e-5)


def test_usd_mesh_and_obj_file_through_the_loaders(tmp_path):
    path = _write_usd_mesh(tmp_path / "plane.usda")
    r = rasterize(load_usd_scene(path), 0, 32)
    t = r[1001]
    assert t.count == 32 * 32 and r.uv_name == "st"
    np.testing.assert_allclose(t.position[:, :2], 2.0 * t.texel_st(), atol=1e-5)
    # OBJ with vt: a UV sphere (trimesh's has no UVs), two UV triangles per latitude-longitude cell
    nu, nv = 24, 12
    lines = []
    for j in range(nv + 1):
        for i in range(nu + 1):
            th, ph = math.pi * j / nv, 2 * math.pi * i / nu
            lines.append(f"v {math.sin(th) * math.cos(ph)} {math.sin(th) * math.sin(ph)} {-math.cos(th)}")
            lines.append(f"vt {i / nu} {j / nv}")
    for j in range(nv):
        for i in range(nu):
            a = j * (nu + 1) + i + 1
            b, c, d = a + 1, a + nu + 2, a + nu + 1
            lines.append(f"f {a}/{a} {b}/{b} {c}/{c}")
            lines.append(f"f {a}/{a} {c}/{c} {d}/{d}")
    obj = tmp_path / "ball.obj"
    obj.write_text("\n".join(lines) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the loader drops the pole triangles (zero area)
        scene = load_mesh_file(obj)
    assert scene.meshes[0].has_uv
    res = 96
    r = rasterize(scene, 0, res)
    area = _uv_area(scene.st.astype(float))
    assert abs(r.report.inside_texels - area * res * res) < 2 * res
    t = r[1001]
    th, ph = math.pi * t.st[:, 1].astype(float), 2 * math.pi * t.st[:, 0].astype(float)
    analytic = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
    assert np.linalg.norm(t.position - analytic, axis=1).max() < 0.03      # chord sag of 24 x 12 cells
    np.testing.assert_allclose(np.linalg.norm(t.position, axis=1), 1.0, atol=0.02)


def test_baked_image_reads_back_through_openimageio(tmp_path):
    """Write each UDIM tile's st with OpenImageIO and look it up at the texel centers again."""
    import OpenImageIO as oiio
    from usdsmits.patterns.mip import MipTexture
    pos, _ = quad()
    st = QUAD_ST + [0.5, 0.0]
    r = rasterize(make_scene(pos, st), 0, (16, 8))
    for tile in r:
        t = r[tile]
        img = t.image(np.column_stack([t.st, np.zeros(t.count)]))
        img = dilate(img, t.mask, pixels=-1)
        path = str(tmp_path / f"st.{tile}.exr")
        buf = oiio.ImageBuf(np.ascontiguousarray(img))
        assert buf.write(path), buf.geterror()
        tu, tv = tile_origin(tile)
        local = t.texel_st() - [tu, tv]
        tiny = np.full((t.count, 2), 1e-7) * [1, 0]
        got = MipTexture.load(path).lookup(local, tiny, tiny[:, ::-1], "clamp", "clamp")
        np.testing.assert_allclose(got[:, :2], t.st, atol=1e-5)


def test_mesh_selection_by_range_and_errors():
    pos, st = quad()
    scene = make_scene(pos, st)
    a = rasterize(scene, (0, 2), 8)
    b = rasterize(scene, slice(0, 2), 8)
    c = rasterize(scene, "/World/Mesh", 8)
    assert a.covered_texels == b.covered_texels == c.covered_texels == 64 and a.mesh == "/World/Mesh"
    one = rasterize(scene, range(1, 2), 8)[1001]
    assert set(one.triangle.tolist()) == {1}
    with pytest.raises(SmitsError, match="no mesh /Nope"):
        rasterize(scene, "/Nope", 8)
    with pytest.raises(SmitsError, match="st override"):
        rasterize(scene, 0, 8, st=np.zeros((3, 3, 2)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("pixels", [0, 1, 3, 16, -1])
def test_band_dilation_equals_the_full_scan_kernel(dtype, pixels):
    """The band kernel (float images) gives the full-scan float64 kernel's values bit for bit, and
    the same filled mask: sparse islands, a thin diagonal, covered texels at the borders, 1 and 3
    channels, values that round differently in float32."""
    from usdsmits.bake.raster import _dilate_kernel

    rng = np.random.default_rng(7)
    h, w = 37, 53
    mask = rng.random((h, w)) < 0.04
    mask[np.arange(20), np.arange(20) + 5] = True
    mask[0, w - 1] = mask[h - 1, 0] = True
    for nc in (1, 3):
        img = np.zeros((h, w, nc), dtype)
        img[mask] = rng.random((int(mask.sum()), nc)) * 3.7 - 1.1
        out, filled = dilate(img, mask, pixels, return_mask=True)
        rings = 2 * max(h, w) if pixels < 0 else pixels
        ref = img.astype(np.float64)
        ref_filled = _dilate_kernel(ref, mask, rings) if rings > 0 else mask.copy()
        ref = ref.astype(dtype)
        assert out.dtype == dtype
        assert np.array_equal(filled, ref_filled)
        assert np.array_equal(out.view(np.uint8), ref.view(np.uint8))
    # no texel covered: nothing changes
    empty = np.full((5, 6), 0.5, dtype)
    out, filled = dilate(empty, np.zeros((5, 6), bool), 3, return_mask=True)
    assert np.array_equal(out, empty) and not filled.any()
