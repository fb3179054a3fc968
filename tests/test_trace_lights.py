"""UsdLux lights: units, normalize, sampling pdfs, dome orientation, colour temperature, warnings."""

import math

import numpy as np
import pytest
from scipy import stats

from usdsmits.trace import lights as L

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux  # noqa: E402


def _stage():
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    return stage


def _irradiance(light, point, normal, n=20000, seed=0):
    rng = np.random.default_rng(seed)
    p = np.broadcast_to(np.asarray(point, float), (n, 3))
    wi, rad, dist, pdf = light.sample(p, rng.random((n, 2)))
    cos = np.maximum(wi @ np.asarray(normal, float), 0.0)
    if light.is_delta:
        assert np.all(np.isinf(pdf))
        return (rad * cos[:, None]).mean(axis=0)
    w = np.where(pdf > 0, cos / np.where(pdf > 0, pdf, 1.0), 0.0)
    return (rad * w[:, None]).mean(axis=0)


def _only(lights, kind):
    got = [x for x in lights if x.kind == kind]
    assert len(got) == 1, lights
    return got[0]


def test_intensity_exposure_color():
    stage = _stage()
    r = UsdLux.RectLight.Define(stage, "/R")
    r.CreateIntensityAttr(3.0)
    r.CreateExposureAttr(2.0)
    r.CreateColorAttr(Gf.Vec3f(0.5, 1.0, 0.25))
    d = UsdLux.DomeLight.Define(stage, "/D")
    d.CreateIntensityAttr(0.5)
    d.CreateExposureAttr(-1.0)
    d.CreateColorAttr(Gf.Vec3f(1.0, 0.5, 2.0))
    lights = L.load_lights(stage)
    assert len(lights) == 2                                   # stage has a dome: no default added
    rect = _only(lights, "rect")
    np.testing.assert_allclose(rect.emission, 3.0 * 4.0 * np.array([0.5, 1.0, 0.25]))
    # arriving radiance in front of the light (it emits along -Z)
    wi, rad, dist, pdf = rect.sample(np.tile([0, 0, -2.0], (8, 1)), np.full((8, 2), 0.5))
    np.testing.assert_allclose(rad, np.tile(rect.emission, (8, 1)))
    np.testing.assert_allclose(wi, np.tile([0, 0, 1.0], (8, 1)), atol=1e-12)
    np.testing.assert_allclose(dist, 2.0)
    # behind: nothing
    _, rad_b, _, pdf_b = rect.sample(np.tile([0, 0, 2.0], (8, 1)), np.full((8, 2), 0.5))
    assert np.all(rad_b == 0) and np.all(pdf_b == 0)
    dome = _only(lights, "dome")
    np.testing.assert_allclose(dome.radiance(np.eye(3)), np.tile(0.25 * np.array([1.0, 0.5, 2.0]), (3, 1)))


def _rect_stage(size, normalize):
    stage = _stage()
    r = UsdLux.RectLight.Define(stage, "/R")
    r.CreateWidthAttr(size)
    r.CreateHeightAttr(size)
    r.CreateIntensityAttr(10.0)
    r.CreateNormalizeAttr(normalize)
    return stage


@pytest.mark.parametrize("normalize", [True, False])
def test_rect_normalize_keeps_power(normalize):
    point, normal = [0.3, -0.2, -20.0], [0, 0, 1.0]
    e1 = _irradiance(_only(L.load_lights(_rect_stage(1.0, normalize)), "rect"), point, normal)
    e2 = _irradiance(_only(L.load_lights(_rect_stage(2.0, normalize)), "rect"), point, normal)
    ratio = e2[0] / e1[0]
    assert ratio == pytest.approx(1.0 if normalize else 4.0, rel=0.01)
    # far field: E ~ L * A / d^2
    a1 = 1.0
    expect = 10.0 * (1.0 if normalize else a1) / 20.0 ** 2
    assert e1[0] == pytest.approx(expect, rel=0.01)


def test_disk_normalize_and_scale():
    stage = _stage()
    d = UsdLux.DiskLight.Define(stage, "/D")
    d.CreateRadiusAttr(0.5)
    d.CreateIntensityAttr(2.0)
    d.CreateNormalizeAttr(True)
    UsdGeom.Xformable(d).AddScaleOp().Set(Gf.Vec3f(3, 3, 3))
    disk = _only(L.load_lights(stage), "disk")
    assert disk.area == pytest.approx(math.pi * 1.5 ** 2)
    np.testing.assert_allclose(disk.emission, 2.0 / disk.area)
    e = _irradiance(disk, [0, 0, -30.0], [0, 0, 1.0])
    assert e[0] == pytest.approx(2.0 / 900.0, rel=0.01)


def _distant(angle, normalize, tilt_deg=0.0):
    stage = _stage()
    d = UsdLux.DistantLight.Define(stage, "/Sun")
    d.CreateIntensityAttr(7.0)
    d.CreateAngleAttr(angle)
    d.CreateNormalizeAttr(normalize)
    UsdGeom.Xformable(d).AddRotateXOp().Set(-tilt_deg)
    return _only(L.load_lights(stage), "distant")


@pytest.mark.parametrize("angle,normalize", [(0.0, False), (0.0, True), (0.53, True), (20.0, True)])
def test_distant_irradiance_is_intensity_cos(angle, normalize):
    # UsdLux: normalized distant intensity is illuminance (lux); an angle-0 light has sizeFactor 1.
    for tilt in (0.0, 40.0):
        light = _distant(angle, normalize, tilt)
        e = _irradiance(light, [0, 0, 0], [0, 0, 1.0], n=20000)
        assert e[0] == pytest.approx(7.0 * math.cos(math.radians(tilt)), rel=2e-3 if angle < 1 else 0.02)


def test_distant_unnormalized_cone_radiance():
    light = _distant(10.0, False)
    th = math.radians(5.0)
    e = _irradiance(light, [0, 0, 0], [0, 0, 1.0])
    assert e[0] == pytest.approx(7.0 * math.pi * math.sin(th) ** 2, rel=1e-3)
    assert light.pdf(np.zeros((1, 3)), [[0, 0, 1.0]])[0] > 0
    assert light.pdf(np.zeros((1, 3)), [[0, 1.0, 0]])[0] == 0
    assert light.radiance([[0, 0, 1.0]])[0, 0] == pytest.approx(7.0)


def test_distant_direction_follows_transform():
    light = _distant(0.0, False, tilt_deg=90.0)      # rotateX(-90): local +Z -> world +Y
    np.testing.assert_allclose(light.direction, [0, 1.0, 0], atol=1e-6)


def test_sphere_irradiance_analytic_and_point():
    stage = _stage()
    s = UsdLux.SphereLight.Define(stage, "/S")
    s.CreateRadiusAttr(0.5)
    s.CreateIntensityAttr(4.0)
    UsdGeom.Xformable(s).AddTranslateOp().Set(Gf.Vec3d(1, 2, 3))
    sph = _only(L.load_lights(stage), "sphere")
    for d in (0.8, 3.0):
        p = np.array([1.0, 2.0, 3.0 - d])
        e = _irradiance(sph, p, [0, 0, 1.0], n=40000)
        assert e[0] == pytest.approx(4.0 * math.pi * (0.5 / d) ** 2, rel=5e-3)
    # sample pdf equals pdf(), distances land on the surface
    rng = np.random.default_rng(1)
    p = np.tile([1.0, 2.0, 0.0], (500, 1))
    wi, rad, dist, pdf = sph.sample(p, rng.random((500, 2)))
    np.testing.assert_allclose(sph.pdf(p, wi), pdf)
    np.testing.assert_allclose(np.linalg.norm(p + wi * dist[:, None] - sph.center, axis=1), 0.5, atol=1e-9)
    # treatAsPoint: same far field
    s.CreateTreatAsPointAttr(True)
    pt = _only(L.load_lights(stage), "point")
    e = _irradiance(pt, [1.0, 2.0, -7.0], [0, 0, 1.0], n=4)
    assert e[0] == pytest.approx(4.0 * math.pi * 0.25 / 100.0, rel=1e-9)


@pytest.mark.parametrize("kind", ["rect", "disk"])
def test_planar_pdf_matches_sample_and_intersect(kind):
    stage = _stage()
    if kind == "rect":
        prim = UsdLux.RectLight.Define(stage, "/A")
        prim.CreateWidthAttr(2.0)
        prim.CreateHeightAttr(0.5)
    else:
        prim = UsdLux.DiskLight.Define(stage, "/A")
        prim.CreateRadiusAttr(0.7)
    UsdGeom.Xformable(prim).AddRotateYOp().Set(30.0)
    light = _only(L.load_lights(stage), kind)
    rng = np.random.default_rng(2)
    p = np.tile(light.center + 2.0 * light.normal + [0.1, 0.2, 0.0], (300, 1))
    wi, rad, dist, pdf = light.sample(p, rng.random((300, 2)))
    assert np.all(rad > 0)
    np.testing.assert_allclose(light.intersect(p, wi), dist, rtol=1e-9)
    np.testing.assert_allclose(light.pdf(p, wi), pdf, rtol=1e-9)
    np.testing.assert_allclose(light.radiance(wi), rad)


def _spot_texture(h, w, x, y, value=100.0, background=0.1):
    """Bright 2x2 block whose shared corner is at texel-grid point (x, y): the exact direction of
    that grid point falls in the block whichever way rounding goes (x wraps, y clips)."""
    tex = np.full((h, w, 3), background)
    for yy in (y - 1, y):
        tex[min(max(yy, 0), h - 1), [(x - 1) % w, x % w]] = value
    return tex


def test_dome_direction_convention():
    h, w = 32, 64
    # centre of the texture faces +Z; u = 1/4 faces +X; u = 3/4 faces -X; top row +Y; left edge -Z
    cases = [((w // 2, h // 2), [0, 0, 1.0]), ((w // 4, h // 2), [1.0, 0, 0]),
             ((3 * w // 4, h // 2), [-1.0, 0, 0]), ((0, h // 2), [0, 0, -1.0]), ((5, 0), [0, 1.0, 0]),
             ((5, h), [0, -1.0, 0])]
    for (x, y), direction in cases:
        tex = _spot_texture(h, w, x, y, background=0.01)
        if direction[1]:                      # a pole is every texel of the top / bottom row
            tex[min(y, h - 1)] = 100.0
        dome = L.DomeLight(np.ones(3), tex)
        got = dome.radiance(np.asarray([direction], float))[0, 0]
        assert got == pytest.approx(100.0), (x, y, direction)
        # importance sampling concentrates on the bright pixel
        wi, rad, _, _ = dome.sample(np.zeros((2000, 3)), np.random.default_rng(3).random((2000, 2)))
        hits = np.mean(rad[:, 0] == 100.0)
        assert hits > 0.5, (x, y, hits)
        # and the sampled directions are the bright texels' directions
        assert np.mean(wi[rad[:, 0] == 100.0] @ np.asarray(direction, float) > 0.97) > 0.99


def test_dome_orientation_from_usd_rotation(tmp_path):
    import OpenImageIO as oiio
    h, w = 16, 32
    tex = _spot_texture(h, w, w // 2, h // 2).astype(np.float32)
    path = str(tmp_path / "spot.exr")
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(w, h, 3, oiio.FLOAT))
    out.write_image(tex)
    out.close()
    stage = Usd.Stage.CreateNew(str(tmp_path / "dome.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    d = UsdLux.DomeLight.Define(stage, "/Dome")
    d.CreateTextureFileAttr(Sdf.AssetPath("spot.exr"))
    d.CreateTextureFormatAttr("latlong")
    d.CreateIntensityAttr(2.0)
    UsdGeom.Xformable(d).AddRotateYOp().Set(90.0)          # local +Z -> world +X
    dome = _only(L.load_lights(stage), "dome")
    assert dome.texture.shape == (h, w, 3)
    assert dome.radiance([[1.0, 0.0, 0.0]])[0, 0] == pytest.approx(200.0)
    assert dome.radiance([[0.0, 0.0, 1.0]])[0, 0] == pytest.approx(0.2)


def _dome_for_stats():
    rng = np.random.default_rng(7)
    h, w = 24, 48
    tex = rng.random((h, w, 3)) ** 3
    tex[5, 30] = 40.0
    tex[18, 3] = 15.0
    rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])   # a 90° turn about Y
    return L.DomeLight(np.array([1.0, 2.0, 0.5]), tex, to_local=rot)


def _sphere_grid(nt, nphi, sub):
    z = -1 + 2 * (np.arange(nt * sub) + 0.5) / (nt * sub)
    ph = 2 * np.pi * (np.arange(nphi * sub) + 0.5) / (nphi * sub)
    Z, P = np.meshgrid(z, ph, indexing="ij")
    S = np.sqrt(1 - Z * Z)
    return np.stack([S * np.cos(P), S * np.sin(P), Z], -1)


def test_dome_pdf_integrates_to_one():
    dome = _dome_for_stats()
    nt, nphi, sub = 100, 200, 4
    W = _sphere_grid(nt, nphi, sub).reshape(-1, 3)
    pdf = dome.pdf(np.zeros_like(W), W)
    integral = pdf.sum() * (4 * np.pi) / len(W)
    assert integral == pytest.approx(1.0, abs=5e-3)


def test_dome_sampling_chi2():
    dome = _dome_for_stats()
    nt, nphi, sub = 40, 80, 8                      # 3200 equal-area bins
    n = 300000
    rng = np.random.default_rng(11)
    wi, rad, dist, pdf = dome.sample(np.zeros((n, 3)), rng.random((n, 2)))
    np.testing.assert_allclose(np.linalg.norm(wi, axis=1), 1.0, atol=1e-9)
    assert np.all(np.isinf(dist))
    np.testing.assert_allclose(dome.pdf(np.zeros((n, 3)), wi), pdf, rtol=1e-6)
    np.testing.assert_allclose(rad, dome.radiance(wi), rtol=1e-9)
    it = np.clip(((wi[:, 2] + 1) / 2 * nt).astype(int), 0, nt - 1)
    ip = np.clip(((np.arctan2(wi[:, 1], wi[:, 0]) % (2 * np.pi)) / (2 * np.pi) * nphi).astype(int), 0, nphi - 1)
    observed = np.bincount(it * nphi + ip, minlength=nt * nphi).astype(float)
    G = _sphere_grid(nt, nphi, sub)                 # (nt*sub, nphi*sub, 3)
    p = dome.pdf(np.zeros((G.size // 3, 3)), G.reshape(-1, 3)).reshape(nt, sub, nphi, sub)
    expected = p.mean(axis=(1, 3)).reshape(-1) * (4 * np.pi / (nt * nphi)) * n
    assert expected.sum() == pytest.approx(n, rel=5e-3)
    expected *= n / expected.sum()
    keep = expected >= 5
    chi2 = np.sum((observed[keep] - expected[keep]) ** 2 / expected[keep])
    dof = int(keep.sum()) - 1
    assert dof > 2000
    assert stats.chi2.sf(chi2, dof) > 1e-4, (chi2, dof)
    assert observed[~keep].sum() <= 3 * max(expected[~keep].sum(), 1.0) + 10


def test_dome_kernels_follow_the_documented_formulas():
    """A lat-long dome's ``sample`` / ``radiance`` / ``pdf`` run the integrator's numba kernels;
    they are the module text's formulas (marginal row cdf by ``searchsorted``, the row's column
    cdf, ``_dir_from_uv`` turned into the world, ``p(u, v) / (2 pi^2 sin theta)``, nearest
    pixel), to rounding -- checked here against those formulas written with numpy."""
    rng = np.random.default_rng(1)
    h, w = 24, 40
    tex = rng.gamma(0.5, size=(h, w, 3))
    tex[:3] = 0.0                               # black rows and a black column: empty cdf steps
    tex[:, 7] = 0.0
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    dome = L.DomeLight(np.array([1.5, 1.0, 0.7]), tex, to_local=rot)
    n = 50000
    u = rng.random((n, 2))
    u[:20] = np.repeat(dome._row_cdf[1:21, None], 2, axis=1)     # exactly on cdf entries
    wi, rad, dist, pdf = dome.sample(np.zeros((n, 3)), u)
    # the numpy formulas
    y = np.clip(np.searchsorted(dome._row_cdf, u[:, 0], side="right") - 1, 0, h - 1)
    c0, c1 = dome._row_cdf[y], dome._row_cdf[y + 1]
    fy = np.clip((u[:, 0] - c0) / np.where(c1 > c0, c1 - c0, 1.0), 0.0, 1.0 - 1e-12)
    cdf = dome._col_cdf[y]
    x = np.clip(np.sum(cdf[:, 1:] <= u[:, 1:2], axis=1), 0, w - 1)
    a, b = cdf[np.arange(n), x], cdf[np.arange(n), x + 1]
    fx = np.clip((u[:, 1] - a) / np.where(b > a, b - a, 1.0), 0.0, 1.0 - 1e-12)
    d_local = dome._dir_from_uv((x + fx) / w, (y + fy) / h)
    want_wi = dome._to_world(d_local)
    sin_t = np.sqrt(np.maximum(0.0, 1 - d_local[:, 1] ** 2))
    want_pdf = dome._f[y, x] * (w * h) / dome._total / (2 * math.pi ** 2 * np.maximum(sin_t, 1e-300))
    np.testing.assert_allclose(wi, want_wi, atol=1e-13)
    np.testing.assert_array_equal(rad, tex[y, x] * dome.emission)
    np.testing.assert_allclose(pdf, want_pdf, rtol=1e-13)
    assert np.all(np.isinf(dist))
    # radiance and pdf of directions: the nearest pixel of _uv_from_dir
    d = rng.normal(size=(n, 3))
    uu, vv = dome._uv_from_dir(dome.local_direction(d))
    px, py = dome._pixel(uu, vv)
    got = dome.radiance(d)
    same = np.all(got == tex[py, px] * dome.emission, axis=1)
    assert same.mean() > 0.999                  # a pixel edge may round either way
    sin_t = np.sqrt(np.maximum(0.0, 1 - dome.local_direction(d)[:, 1] ** 2))
    want = dome._f[py, px] * (w * h) / dome._total / (2 * math.pi ** 2 * sin_t)
    np.testing.assert_allclose(dome.pdf(np.zeros((n, 3)), d)[same], want[same], rtol=1e-12)


def test_constant_dome_and_default():
    dd = L.default_dome()
    np.testing.assert_allclose(dd.radiance([[0, 1.0, 0]]), [[1.0, 1.0, 1.0]])
    wi, rad, dist, pdf = dd.sample(np.zeros((10, 3)), np.random.default_rng(0).random((10, 2)))
    np.testing.assert_allclose(pdf, 1 / (4 * np.pi))
    stage = _stage()
    UsdLux.DistantLight.Define(stage, "/Sun")
    lights = L.load_lights(stage)
    assert [x.kind for x in lights] == ["distant", "dome"]
    assert [x.kind for x in L.load_lights(stage, add_default_dome=False)] == ["distant"]
    # fallback distant intensity 50000, angle 0.53, not normalized: L = 50000 over the cone
    np.testing.assert_allclose(lights[0].emission, 50000.0)
    assert lights[0].angle_deg == pytest.approx(0.53)


def test_color_temperature():
    np.testing.assert_allclose(L.color_temperature_rgb(6500.0), [1.0, 1.0, 1.0], atol=1e-9)
    warm = L.color_temperature_rgb(2700.0)
    assert warm[0] > warm[1] > warm[2] > 0
    assert float(L.REC709_LUMA @ warm) == pytest.approx(1.0)
    cool = L.color_temperature_rgb(10000.0)
    assert cool[2] > cool[1] > cool[0]
    # agrees in hue with USD's own table (normalized the same way) to a few percent
    ref = np.array(UsdLux.BlackbodyTemperatureAsRgb(2700.0)) / np.array(UsdLux.BlackbodyTemperatureAsRgb(6500.0))
    ref /= L.REC709_LUMA @ ref
    np.testing.assert_allclose(warm, ref, rtol=0.1, atol=0.02)
    stage = _stage()
    r = UsdLux.SphereLight.Define(stage, "/S")
    r.CreateEnableColorTemperatureAttr(True)
    r.CreateColorTemperatureAttr(2700.0)
    r.CreateColorAttr(Gf.Vec3f(1, 0.5, 1))
    s = _only(L.load_lights(stage), "sphere")
    np.testing.assert_allclose(s.emission, warm * [1, 0.5, 1], rtol=1e-6)


def test_missing_dome_texture_warns(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "s.usda"))
    d = UsdLux.DomeLight.Define(stage, "/Dome")
    d.CreateTextureFileAttr(Sdf.AssetPath("no_such_sky.exr"))
    d.CreateColorAttr(Gf.Vec3f(0.2, 0.4, 0.6))
    with pytest.warns(L.LightWarning, match="no_such_sky.exr") as rec:
        lights = L.load_lights(stage)
    assert len(str(rec[0].message).splitlines()) == 1
    dome = _only(lights, "dome")
    assert dome.texture is None
    np.testing.assert_allclose(dome.radiance([[0, 0, 1.0]]), [[0.2, 0.4, 0.6]], rtol=1e-6)


def test_unreadable_dome_texture_errors(tmp_path):
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an image")
    stage = Usd.Stage.CreateNew(str(tmp_path / "s.usda"))
    d = UsdLux.DomeLight.Define(stage, "/Dome")
    d.CreateTextureFileAttr(Sdf.AssetPath("bad.exr"))
    from usdsmits.errors import SmitsError
    with pytest.raises(SmitsError, match="bad.exr"):
        L.load_lights(stage)


def test_invisible_and_unsupported_lights():
    stage = _stage()
    a = UsdLux.SphereLight.Define(stage, "/Hidden/S")
    UsdGeom.Xform.Define(stage, "/Hidden").MakeInvisible()
    UsdLux.RectLight.Define(stage, "/Shown")
    UsdLux.CylinderLight.Define(stage, "/Cyl")
    with pytest.warns(L.LightWarning, match="CylinderLight"):
        lights = L.load_lights(stage, add_default_dome=False)
    assert [x.path for x in lights] == ["/Shown"]
    assert a  # defined, but skipped as invisible
