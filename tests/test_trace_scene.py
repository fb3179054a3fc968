"""Tracer scene loading (usdsmits.trace.scene) and Embree ray queries (usdsmits.trace.bvh)."""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt  # noqa: E402

from usdsmits.errors import SmitsError  # noqa: E402
from usdsmits.trace import SceneWarning, load_mesh_file, load_usd_scene  # noqa: E402

from corpus_path import CORPUS as _CORPUS  # noqa: E402
CORPUS = Path(_CORPUS)
CAR = CORPUS / "full_assets/Vehicles/USD_Mini_Car_Kit/assets/vehicles/tractor/asset/tractorFullAsset.usda"


def _stage(tmp_path, name="s.usda"):
    stage = Usd.Stage.CreateNew(str(tmp_path / name))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    return stage


def _material(stage, path):
    return UsdShade.Material.Define(stage, path)


def _bind(prim, mat):
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)


def _quad_mesh(stage, path, z=0.0):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr([(0, 0, z), (1, 0, z), (1, 1, z), (0, 1, z)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    return m


def _bvh(scene):
    pytest.importorskip("embreex")
    from usdsmits.trace.bvh import Bvh
    return Bvh(scene)


# ---------------------------------------------------------------- synthetic stages

def test_ngon_fan_triangulation_and_face_varying_st(tmp_path):
    stage = _stage(tmp_path)
    m = UsdGeom.Mesh.Define(stage, "/Hex")
    ang = np.arange(6) * math.pi / 3
    m.CreatePointsAttr([Gf.Vec3f(math.cos(a), math.sin(a), 0) for a in ang] + [Gf.Vec3f(0, 0, 1)] * 0)
    m.CreateFaceVertexCountsAttr([6])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 4, 5])
    st = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                             UsdGeom.Tokens.faceVarying)
    st.Set([(float(i), 10.0 + i) for i in range(6)])
    s = load_usd_scene(stage)
    assert s.triangle_count == 4
    assert s.positions.dtype == np.float32 and s.positions.shape == (4, 3, 3)
    # fan from corner 0: (0,1,2), (0,2,3), (0,3,4), (0,4,5); faceVarying st follows the corners
    np.testing.assert_allclose(s.st[:, :, 0], [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    np.testing.assert_allclose(s.st[:, :, 1] - s.st[:, :, 0], 10.0)
    assert s.has_uv.all() and s.meshes[0].uv_name == "st"
    # no authored normals: face normals (+z, counter-clockwise)
    np.testing.assert_allclose(s.normals.reshape(-1, 3), np.tile([0, 0, 1], (12, 1)), atol=1e-6)
    assert (s.material == -1).all() and s.materials == []
    np.testing.assert_allclose(s.bounds, [[-1, -math.sqrt(3) / 2, 0], [1, math.sqrt(3) / 2, 0]], atol=1e-6)


def test_indexed_vertex_st_other_name_and_vertex_normals(tmp_path):
    stage = _stage(tmp_path)
    m = _quad_mesh(stage, "/Q")
    pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("uvmap", Sdf.ValueTypeNames.TexCoord2fArray,
                                             UsdGeom.Tokens.vertex)
    pv.Set([(0, 0), (1, 1)])
    pv.SetIndices(Vt.IntArray([0, 1, 1, 0]))
    m.CreateNormalsAttr([(0, 0, 1), (0, 0, 1), (0, 1, 1), (0, 1, 1)])
    m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    s = load_usd_scene(stage)
    assert s.meshes[0].uv_name == "uvmap"
    np.testing.assert_allclose(s.st[0], [[0, 0], [1, 1], [1, 1]])
    np.testing.assert_allclose(s.normals[0, 2], [0, 1 / math.sqrt(2), 1 / math.sqrt(2)], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=-1), 1.0, atol=1e-6)


def test_tangents_follow_uvs_and_are_orthonormal(tmp_path):
    stage = _stage(tmp_path)
    m = _quad_mesh(stage, "/Q")
    st = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    # u runs along -y, v along +x: tangent = -y, bitangent = +x = sign * cross(n=+z, t=-y) -> sign +1
    st.Set([(0, 0), (0, 1), (-1, 1), (-1, 0)])
    s = load_usd_scene(stage)
    np.testing.assert_allclose(s.tangents[..., :3].reshape(-1, 3), np.tile([0, -1, 0], (6, 1)), atol=1e-6)
    np.testing.assert_allclose(s.tangents[..., 3], 1.0)
    # mirrored v (v along -x) keeps the tangent and flips the bitangent sign
    st.Set([(0, 0), (0, -1), (-1, -1), (-1, 0)])
    s = load_usd_scene(stage)
    np.testing.assert_allclose(s.tangents[..., :3].reshape(-1, 3), np.tile([0, -1, 0], (6, 1)), atol=1e-6)
    np.testing.assert_allclose(s.tangents[..., 3], -1.0)


def test_no_uvs_flagged_and_tangent_frame_still_orthonormal(tmp_path):
    stage = _stage(tmp_path)
    _quad_mesh(stage, "/Q")
    s = load_usd_scene(stage)
    assert not s.has_uv.any() and s.meshes[0].uv_name is None
    t, n = s.tangents[..., :3], s.normals
    np.testing.assert_allclose(np.sum(t * n, axis=-1), 0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1, atol=1e-6)


def test_geomsubset_binding(tmp_path):
    stage = _stage(tmp_path)
    m = UsdGeom.Mesh.Define(stage, "/World/M")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)])
    m.CreateFaceVertexCountsAttr([4, 4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5, 2])
    red, blue = _material(stage, "/World/Looks/Red"), _material(stage, "/World/Looks/Blue")
    _bind(m.GetPrim(), red)
    sub = UsdGeom.Subset.CreateGeomSubset(m, "right", UsdGeom.Tokens.face, Vt.IntArray([1]),
                                          UsdShade.Tokens.materialBind)
    _bind(sub.GetPrim(), blue)
    s = load_usd_scene(stage)
    names = [s.materials[i] for i in s.material]
    assert names == ["/World/Looks/Red"] * 2 + ["/World/Looks/Blue"] * 2


def test_binding_inherited_and_purposes(tmp_path):
    stage = _stage(tmp_path)
    root = UsdGeom.Xform.Define(stage, "/World")
    mat = _material(stage, "/World/Looks/Mat")
    _bind(root.GetPrim(), mat)
    _quad_mesh(stage, "/World/Render")
    proxy = _quad_mesh(stage, "/World/Proxy", z=1)
    proxy.CreatePurposeAttr(UsdGeom.Tokens.proxy)
    hidden = _quad_mesh(stage, "/World/Hidden", z=2)
    hidden.MakeInvisible()
    s = load_usd_scene(stage)
    assert [mi.path for mi in s.meshes] == ["/World/Render"]
    assert (s.material == 0).all() and s.materials == ["/World/Looks/Mat"]
    s = load_usd_scene(stage, purposes=("default", "proxy"))
    assert sorted(mi.path for mi in s.meshes) == ["/World/Proxy", "/World/Render"]


def test_native_instances(tmp_path):
    stage = _stage(tmp_path)
    proto = UsdGeom.Xform.Define(stage, "/Protos/Thing")
    proto.GetPrim().SetSpecifier(Sdf.SpecifierClass)
    _quad_mesh(stage, "/Protos/Thing/Geo")
    mat = _material(stage, "/Looks/M")
    for i, x in enumerate((0.0, 5.0)):
        inst = UsdGeom.Xform.Define(stage, f"/World/I{i}")
        inst.GetPrim().GetInherits().AddInherit("/Protos/Thing")
        inst.GetPrim().SetInstanceable(True)
        UsdGeom.XformCommonAPI(inst).SetTranslate((x, 0, 0))
        _bind(inst.GetPrim(), mat)
    s = load_usd_scene(stage)
    assert [mi.path for mi in s.meshes] == ["/World/I0/Geo", "/World/I1/Geo"]
    assert s.triangle_count == 4
    np.testing.assert_allclose(s.bounds, [[0, 0, 0], [6, 1, 0]])
    assert (s.material == 0).all()


def test_point_instancer_three_instances(tmp_path):
    stage = _stage(tmp_path)
    pi = UsdGeom.PointInstancer.Define(stage, "/World/PI")
    UsdGeom.XformCommonAPI(pi).SetTranslate((0, 0, 10))
    cube = UsdGeom.Cube.Define(stage, "/World/PI/Protos/Box")
    cube.CreateSizeAttr(1.0)
    UsdGeom.XformCommonAPI(cube).SetTranslate((0, 0, 0.5))   # prototype root transform is included
    pi.CreatePrototypesRel().SetTargets([cube.GetPath()])
    pi.CreateProtoIndicesAttr([0, 0, 0])
    pi.CreatePositionsAttr([(0, 0, 0), (3, 0, 0), (6, 0, 0)])
    pi.CreateScalesAttr([(1, 1, 1), (2, 2, 2), (1, 1, 1)])
    s = load_usd_scene(stage)
    assert s.triangle_count == 36
    assert [mi.instance for mi in s.meshes] == [0, 1, 2]
    b = [s.positions[s.mesh == k].reshape(-1, 3) for k in range(3)]
    np.testing.assert_allclose(b[0].min(0), [-0.5, -0.5, 10], atol=1e-6)
    np.testing.assert_allclose(b[1].min(0), [2, -1, 10], atol=1e-6)   # scale applies to the root offset
    np.testing.assert_allclose(b[1].max(0), [4, 1, 12], atol=1e-6)
    np.testing.assert_allclose(b[2].max(0), [6.5, 0.5, 11], atol=1e-6)
    pi.InvisId(1, Usd.TimeCode.Default())                          # the mask drops instance 1
    s = load_usd_scene(stage)
    assert [mi.instance for mi in s.meshes] == [0, 2]


def test_uv_seam_splits_tangent_accumulation(tmp_path):
    # two quads share an edge whose st jumps (faceVarying seam); each side keeps its own tangent
    stage = _stage(tmp_path)
    m = UsdGeom.Mesh.Define(stage, "/M")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)])
    m.CreateFaceVertexCountsAttr([4, 4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5, 2])
    st = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set([(0, 0), (1, 0), (1, 1), (0, 1),          # left quad: u along +x
            (0, 0), (0, 1), (1, 1), (1, 0)])         # right quad: u along +y
    s = load_usd_scene(stage)
    np.testing.assert_allclose(s.tangents[:2, :, :3].reshape(-1, 3), np.tile([1, 0, 0], (6, 1)), atol=1e-6)
    np.testing.assert_allclose(s.tangents[2:, :, :3].reshape(-1, 3), np.tile([0, 1, 0], (6, 1)), atol=1e-6)
    np.testing.assert_allclose(s.tangents[:2, :, 3], 1)
    np.testing.assert_allclose(s.tangents[2:, :, 3], -1)


def test_time_sampled_xform(tmp_path):
    stage = _stage(tmp_path)
    xf = UsdGeom.Xform.Define(stage, "/World/X")
    op = xf.AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 0), 1.0)
    op.Set(Gf.Vec3d(10, 0, 0), 11.0)
    _quad_mesh(stage, "/World/X/Q")
    for time, x in ((1.0, 0.0), (6.0, 5.0), (Usd.TimeCode(11.0), 10.0)):
        s = load_usd_scene(stage, time=time)
        assert s.bounds[0, 0] == pytest.approx(x)


IMPLICIT = [
    ("Sphere", dict(radius=2.0), [[-2, -2, -2], [2, 2, 2]]),
    ("Cube", dict(size=3.0), [[-1.5] * 3, [1.5] * 3]),
    ("Cylinder", dict(radius=1.0, height=4.0, axis="X"), [[-2, -1, -1], [2, 1, 1]]),
    ("Cone", dict(radius=1.0, height=2.0, axis="Y"), [[-1, -1, -1], [1, 1, 1]]),
    ("Capsule", dict(radius=0.5, height=2.0, axis="Z"), [[-0.5, -0.5, -1.5], [0.5, 0.5, 1.5]]),
    ("Plane", dict(width=4.0, length=2.0, axis="Z"), [[-2, -1, 0], [2, 1, 0]]),
]


@pytest.mark.parametrize("kind,attrs,bounds", IMPLICIT, ids=[k for k, _, _ in IMPLICIT])
def test_implicit_gprims(tmp_path, kind, attrs, bounds):
    stage = _stage(tmp_path)
    g = getattr(UsdGeom, kind).Define(stage, f"/{kind}")
    for name, value in attrs.items():
        getattr(g, f"Create{name[0].upper()}{name[1:]}Attr")(value)
    mat = _material(stage, "/M")
    _bind(g.GetPrim(), mat)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)    # pole triangles are dropped silently
        s = load_usd_scene(stage)
    np.testing.assert_allclose(s.bounds, bounds, atol=1e-5)
    assert s.has_uv.all() and (s.material == 0).all() and s.meshes[0].kind == kind
    assert s.st.min() >= 0 and s.st.max() <= 1
    # normals point outward (away from the centroid) on average, and tangents are orthonormal
    c = s.positions.mean(axis=1)
    gn = s.geometric_normals()
    assert np.all(np.sum(gn * s.normals.mean(axis=1), axis=-1) > 0)
    if kind != "Plane":
        assert np.mean(np.sum(gn * c, axis=-1) > 0) > 0.99
    t = s.tangents[..., :3]
    np.testing.assert_allclose(np.sum(t * s.normals, axis=-1), 0, atol=1e-5)


# ---------------------------------------------------------------- bad input

def test_nan_points_error_names_file_and_prim(tmp_path):
    stage = _stage(tmp_path, "nan.usda")
    m = _quad_mesh(stage, "/World/Bad")
    m.GetPointsAttr().Set([(0, 0, 0), (1, float("nan"), 0), (1, 1, 0), (0, 1, 0)])
    stage.Save()
    with pytest.raises(SmitsError, match=r"nan\.usda: /World/Bad: points has 1 NaN"):
        load_usd_scene(tmp_path / "nan.usda")


def test_no_geometry_is_an_error(tmp_path):
    stage = _stage(tmp_path, "empty.usda")
    UsdGeom.Xform.Define(stage, "/World")
    stage.Save()
    with pytest.raises(SmitsError, match="empty.usda: no renderable geometry"):
        load_usd_scene(str(tmp_path / "empty.usda"))
    with pytest.raises(SmitsError, match="no such file"):
        load_usd_scene(tmp_path / "missing.usda")


def test_bad_indices_error(tmp_path):
    stage = _stage(tmp_path)
    m = _quad_mesh(stage, "/M")
    m.GetFaceVertexIndicesAttr().Set([0, 1, 2, 7])
    with pytest.raises(SmitsError, match="/M: faceVertexIndices out of range"):
        load_usd_scene(stage)
    m.GetFaceVertexIndicesAttr().Set([0, 1, 2])
    with pytest.raises(SmitsError, match="/M: faceVertexCounts sum to 4"):
        load_usd_scene(stage)


def test_degenerate_triangles_dropped_with_one_warning(tmp_path):
    stage = _stage(tmp_path)
    m = UsdGeom.Mesh.Define(stage, "/World/Deg")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (2, 0, 0), (3, 0, 0)])
    m.CreateFaceVertexCountsAttr([3, 3, 3])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 0, 3, 4, 1, 1, 2])
    with pytest.warns(SceneWarning, match=r"/World/Deg: dropped 2 degenerate") as rec:
        s = load_usd_scene(stage)
    assert len([w for w in rec if issubclass(w.category, SceneWarning)]) == 1
    assert s.triangle_count == 1


# ---------------------------------------------------------------- corpus and mesh files

@pytest.mark.skipif(not CAR.exists(), reason="usd-wg-assets corpus not present")
def test_corpus_car_loads_with_bound_materials():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)  # the asset has a few zero-area triangles
        s = load_usd_scene(CAR)
    assert s.triangle_count > 1000
    assert len(s.materials) >= 10 and (s.material >= 0).all()
    assert all(p.startswith("/tractor") for p in s.materials)
    assert s.has_uv.all()
    assert np.isfinite(s.positions).all() and np.isfinite(s.tangents).all()
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=-1), 1, atol=1e-4)


def test_mesh_file_obj(tmp_path):
    obj = tmp_path / "q.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                   "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1 4/4/1\n")
    s = load_mesh_file(obj)
    assert s.triangle_count == 2 and s.has_uv.all()
    np.testing.assert_allclose(s.bounds, [[0, 0, 0], [1, 1, 0]])
    np.testing.assert_allclose(s.tangents[..., :3].reshape(-1, 3), np.tile([1, 0, 0], (6, 1)), atol=1e-6)
    ply = tmp_path / "t.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                   "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    s = load_mesh_file(ply)
    assert s.triangle_count == 1 and not s.has_uv.any() and (s.material == -1).all()
    with pytest.raises(SmitsError, match="no such file"):
        load_mesh_file(tmp_path / "nope.obj")


def test_mesh_file_gltf_node_transform(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    box = trimesh.creation.box(extents=(1, 1, 1))
    sc = trimesh.Scene()
    sc.add_geometry(box, node_name="box", transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    sc.export(str(tmp_path / "b.glb"))
    s = load_mesh_file(tmp_path / "b.glb")
    assert s.triangle_count == 12
    np.testing.assert_allclose(s.bounds, [[4.5, -0.5, -0.5], [5.5, 0.5, 0.5]], atol=1e-6)


# ---------------------------------------------------------------- ray queries

def test_ray_hits_unit_sphere_analytically(tmp_path):
    stage = _stage(tmp_path)
    UsdGeom.Sphere.Define(stage, "/S").CreateRadiusAttr(1.0)
    s = load_usd_scene(stage)
    assert s.triangle_count >= 400
    bvh = _bvh(s)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tri, t, u, v = bvh.intersect(np.zeros_like(d), d)
    assert (tri >= 0).all()
    # chord sagitta of the tessellation: 1 - cos(pi / segments) bounds the radial error
    err = 1 - math.cos(math.pi / 24)
    assert np.all(t <= 1 + 1e-5) and np.all(t >= 1 - err - 1e-5)
    hit = bvh.surface((tri, t, u, v))
    np.testing.assert_allclose(hit["position"], d * t[:, None], atol=1e-5)
    assert np.all(np.sum(hit["normal"] * d, axis=1) > 0.99)       # smooth normal ~ radial
    np.testing.assert_allclose(np.sum(hit["tangent"][:, :3] * hit["normal"], axis=1), 0, atol=1e-5)
    # from outside: ray from z = 5 down hits the north pole at t ~ 4
    tri, t, u, v = bvh.intersect([[0, 0, 5], [3, 0, 5]], [[0, 0, -1], [0, 0, -1]])
    assert tri[0] >= 0 and t[0] == pytest.approx(4.0, abs=err + 1e-5)
    assert tri[1] == -1 and np.isinf(t[1])
    assert bvh.surface((tri, t, u, v))["valid"].tolist() == [True, False]


def test_occluded_and_surface_st_material(tmp_path):
    stage = _stage(tmp_path)
    m = _quad_mesh(stage, "/Q")
    UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                         UsdGeom.Tokens.vertex).Set([(0, 0), (1, 0), (1, 1), (0, 1)])
    _bind(m.GetPrim(), _material(stage, "/Mat"))
    s = load_usd_scene(stage)
    bvh = _bvh(s)
    o = np.array([[0.25, 0.75, 1.0], [0.25, 0.75, 1.0], [5, 5, 1.0]])
    d = np.array([[0, 0, -1.0]] * 3)
    np.testing.assert_array_equal(bvh.occluded(o, d, [2.0, 0.5, 2.0]), [True, False, False])
    hit = bvh.surface(bvh.intersect(o, d))
    np.testing.assert_allclose(hit["st"][0], [0.25, 0.75], atol=1e-6)
    np.testing.assert_allclose(hit["position"][0], [0.25, 0.75, 0], atol=1e-6)
    assert hit["material"].tolist() == [0, 0, -1]
    np.testing.assert_allclose(hit["tangent"][0], [1, 0, 0, 1], atol=1e-6)


def test_nogil_embree_matches_embreex():
    """The Embree scene the integrator casts rays with (Embree 4 called from numba kernels) finds
    the hits embreex finds."""
    embree = pytest.importorskip("usdsmits.trace.embree")
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3)
    P = np.ascontiguousarray(np.asarray(m.vertices)[m.faces], np.float32)
    es = embree.open_scene(P)
    if es is None:
        pytest.skip("no Embree 4 library next to embreex")
    ref = rtcore_scene.EmbreeScene()
    TriangleMesh(ref, P)
    rng = np.random.default_rng(5)
    n = 4099                                   # not a multiple of the packet width
    o = (rng.normal(size=(n, 3)) * np.where(rng.random((n, 1)) < 0.5, 0.3, 3.0)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    tri, t, u, v = es.intersect(o, d)
    r = ref.run(o, d, output=1)
    want = np.where(r["geomID"] < 0, -1, r["primID"])
    assert np.mean(tri == want) > 0.999 and (tri < 0).any() and (tri >= 0).any()
    same = (tri == want) & (tri >= 0)
    np.testing.assert_allclose(t[same], r["tfar"][same], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(u[same], r["u"][same], atol=1e-4)
    assert np.all(np.isinf(t[tri < 0])) and np.all(u[tri < 0] == 0)
    tmax = rng.uniform(0.01, 5.0, n)
    occ = es.occluded(o, d, tmax)
    occ_ref = ref.run(o, d, dists=tmax.astype(np.float32), query="OCCLUDED") >= 0
    assert np.mean(occ == occ_ref) > 0.999 and occ.any() and (~occ).any()
