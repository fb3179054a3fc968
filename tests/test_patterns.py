"""Tests of usdsmits.patterns: UsdUVTexture, UsdPrimvarReader_*, UsdTransform2d, MIP kernel."""

import os
import warnings

import numpy as np
import pytest

oiio = pytest.importorskip("OpenImageIO")

from usdsmits.errors import SmitsError  # noqa: E402
from usdsmits.patterns import (  # noqa: E402
    WORKING_SPACES, MipTexture, PrimvarReader, ShadingPoints, Transform2d, UVTexture,
    clear_texture_caches, convert_linear, make_tx, srgb_decode, srgb_encode, texture_info,
    to_working_space,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import colour

from corpus_path import CORPUS  # noqa: E402
ASSETS = os.path.join(CORPUS, "test_assets")
TTT = os.path.join(ASSETS, "TextureTransformTest")
NTBS = os.path.join(ASSETS, "NormalsTextureBiasAndScale")
needs_assets = pytest.mark.skipif(not os.path.isdir(TTT) or not os.path.isdir(NTBS),
                                  reason="usd-wg test assets not available")


def _points(st, fw=0.0, rng=None):
    st = np.asarray(st, dtype=np.float64).reshape(-1, 2)
    n = st.shape[0]
    fw = np.broadcast_to(np.asarray(fw, dtype=np.float64), (n,))
    dx = np.stack([fw, np.zeros(n)], axis=1)
    dy = np.stack([np.zeros(n), fw], axis=1)
    return ShadingPoints(st, dst_dx=dx, dst_dy=dy)


def _write(path, pixels, fmt, attrs=None):
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    for k, v in (attrs or {}).items():
        spec.attribute(k, v)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(0, w, 0, h, 0, 1, 0, c), pixels)
    assert buf.write(str(path)), buf.geterror()
    return str(path)


@pytest.fixture(autouse=True)
def _fresh_caches():
    clear_texture_caches()
    yield


# --------------------------------------------------------------------- ShadingPoints
def test_shading_points_defaults_and_validation():
    p = ShadingPoints(np.zeros((3, 2)))
    assert p.n == 3 and len(p) == 3
    assert p.normal.shape == (3, 3) and np.all(p.normal == [0, 0, 1])
    assert np.all(p.tangent == [1, 0, 0]) and np.all(p.bitangent == [0, 1, 0])
    assert np.all(p.dst_dx == 0)
    with pytest.raises(SmitsError, match=r"ShadingPoints.st: expected shape \(N, 2\)"):
        ShadingPoints(np.zeros((3, 3)))
    with pytest.raises(SmitsError, match=r"ShadingPoints.normal: expected shape \(3, 3\)"):
        ShadingPoints(np.zeros((3, 2)), normal=np.zeros((2, 3)))
    with pytest.raises(SmitsError, match="ShadingPoints.dst_dx: non-finite value at point 1"):
        ShadingPoints(np.zeros((3, 2)), dst_dx=[[0, 0], [np.nan, 0], [0, 0]])
    with pytest.raises(SmitsError, match=r"primvars\['uv2'\]"):
        ShadingPoints(np.zeros((3, 2)), primvars={"uv2": np.zeros((4, 2))})
    # tangent frame: tangent-space +X goes along the tangent
    p = ShadingPoints(np.zeros((1, 2)), normal=[[1, 0, 0]], tangent=[[0, 0, -1]], bitangent=[[0, 1, 0]])
    assert np.allclose(p.world_from_tangent([[1, 0, 0]]), [[0, 0, -1]])
    assert np.allclose(p.world_from_tangent([[0, 0, 2]]), [[1, 0, 0]])


# ----------------------------------------------------------------------- colour
def test_colour_conversions_match_colour_science_and_round_trip():
    rng = np.random.default_rng(1)
    rgb = rng.random((50, 3)) * 2.0
    for cat_src, cat_dst, ours_src, ours_dst in (
            ("ITU-R BT.709", "ACEScg", "lin_rec709", "acescg"),
            ("ACEScg", "ITU-R BT.709", "acescg", "lin_rec709")):
        ref = colour.RGB_to_RGB(rgb, cat_src, cat_dst, chromatic_adaptation_transform="Bradford")
        assert np.allclose(to_working_space(rgb, ours_src, ours_dst), ref, atol=1e-12)
    back = convert_linear(convert_linear(rgb, "lin_rec709", "acescg"), "acescg", "lin_rec709")
    assert np.allclose(back, rgb, atol=1e-12)
    enc = rng.random((50, 3))
    ours = to_working_space(enc, "sRGB", "acescg")
    ref = colour.RGB_to_RGB(colour.cctf_decoding(enc, function="sRGB"), "ITU-R BT.709", "ACEScg",
                            chromatic_adaptation_transform="Bradford")
    assert np.allclose(ours, ref, atol=1e-12)
    # colour-science's "sRGB" colourspace carries IEC 61966-2-1's rounded matrix: same within 2e-4
    ref = colour.RGB_to_RGB(enc, "sRGB", "ACEScg", chromatic_adaptation_transform="Bradford",
                            apply_cctf_decoding=True)
    assert np.allclose(ours, ref, atol=2e-4)
    assert np.allclose(srgb_encode(srgb_decode(enc)), enc, atol=1e-10)
    assert np.allclose(to_working_space(enc, "sRGB"), srgb_decode(enc))
    assert np.array_equal(to_working_space(rgb, "raw", "acescg"), rgb)
    assert WORKING_SPACES == ("lin_rec709", "acescg")
    with pytest.raises(SmitsError, match="source must be one of"):
        to_working_space(rgb, "rec2020")
    with pytest.raises(SmitsError, match="expected"):
        to_working_space(np.zeros((3, 4)), "raw")


# ---------------------------------------------------------------- primvar readers
def test_primvar_readers_all_types_and_fallback_warning():
    n = 4
    p = ShadingPoints(np.zeros((n, 2)), primvars={
        "f": np.arange(n, dtype=np.float32), "f2": np.ones((n, 2)), "f3": np.ones((n, 3)),
        "f4": np.ones((n, 4)), "i": np.arange(n), "s": np.array(["a", "b", "c", "d"]),
        "N": np.tile([0, 0, 1.0], (n, 1))})
    assert np.array_equal(PrimvarReader("f", "float").evaluate(p), np.arange(n))
    assert PrimvarReader("f2", "float2").evaluate(p).shape == (n, 2)
    assert PrimvarReader("f3", "float3").evaluate(p).shape == (n, 3)
    assert PrimvarReader("f4", "float4").evaluate(p).shape == (n, 4)
    iv = PrimvarReader("i", "int").evaluate(p)
    assert iv.dtype.kind == "i" and list(iv) == [0, 1, 2, 3]
    assert list(PrimvarReader("s", "string").evaluate(p)) == ["a", "b", "c", "d"]
    for t in ("normal", "point", "vector"):
        assert np.array_equal(PrimvarReader("N", t).evaluate(p)[:, 2], np.ones(n))
    reader = PrimvarReader("missing", "float3", fallback=(1, 2, 3))
    with pytest.warns(UserWarning, match="primvar 'missing' not found"):
        v = reader.evaluate(p)
    assert np.array_equal(v, np.tile([1.0, 2, 3], (n, 1)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reader.evaluate(p)  # warns only once
    with pytest.warns(UserWarning):
        assert list(PrimvarReader("nope", "string", "x").evaluate(p)) == ["x"] * n
    with pytest.raises(SmitsError, match="has shape"):
        PrimvarReader("f3", "float2").evaluate(p)
    with pytest.raises(SmitsError, match="needs 2 component"):
        PrimvarReader("f2", "float2", fallback=(1, 2, 3))
    with pytest.raises(SmitsError, match="PrimvarReader.type"):
        PrimvarReader("f", "double")


def test_transform2d_order_and_derivatives():
    # scale, then rotate counter-clockwise, then translate
    tr = Transform2d(rotation=90.0, scale=(2.0, 3.0), translation=(10.0, 20.0))
    out = tr.apply([[1.0, 1.0]])
    # (1,1) -> scale (2,3) -> rot90 (-3,2) -> translate (7,22)
    assert np.allclose(out, [[7.0, 22.0]])
    p = ShadingPoints([[1.0, 1.0]], dst_dx=[[0.1, 0.0]], dst_dy=[[0.0, 0.1]])
    q = tr.transform_points(p)
    assert np.allclose(q.st, [[7.0, 22.0]])
    assert np.allclose(q.dst_dx, [[0.0, 0.2]]) and np.allclose(q.dst_dy, [[-0.3, 0.0]])
    assert np.allclose(Transform2d().evaluate(p), p.st)


def _ttt_stage():
    from pxr import Usd, UsdShade
    stage = Usd.Stage.Open(os.path.join(TTT, "TextureTransformTest.usd"))
    transforms, textures = {}, {}
    for prim in stage.Traverse():
        if prim.GetTypeName() != "Shader":
            continue
        sh = UsdShade.Shader(prim)
        mat = prim.GetParent().GetName().rsplit("_", 1)[0]
        if sh.GetIdAttr().Get() == "UsdTransform2d":
            transforms[mat] = Transform2d(sh.GetInput("rotation").Get(), tuple(sh.GetInput("scale").Get()),
                                          tuple(sh.GetInput("translation").Get()))
        elif sh.GetIdAttr().Get() == "UsdUVTexture":
            textures[mat] = (sh.GetInput("file").Get().resolvedPath, sh.GetInput("wrapS").Get(),
                             sh.GetInput("wrapT").Get())
    return stage, transforms, textures


def _marker_st(stage, name):
    """st of a marker quad's centre on its parent quad (local points (+-0.5) with st (0.5 - x, y + 0.5))."""
    from pxr import UsdGeom
    m = UsdGeom.Xformable(stage.GetPrimAtPath(f"/TextureTransformTest/{name}")).GetLocalTransformation()
    x, y = m.ExtractTranslation()[0], m.ExtractTranslation()[1]
    return np.array([[0.5 - x, y + 0.5]])


@needs_assets
def test_transform2d_reproduces_texture_transform_test():
    stage, transforms, textures = _ttt_stage()
    # The arrow points at the spot where an untransformed lookup puts the "Not Supported" marker;
    # with the transform done right, that spot lands on the "Correct" marker.
    target = _marker_st(stage, "Rotation___Not_Supported")
    assert np.allclose(target, _marker_st(stage, "Scale___Not_Supported"))
    for quad, tol in (("Rotation", 0.01), ("Scale", 0.01), ("All", 0.05)):
        tr = transforms[quad]
        correct = _marker_st(stage, f"{quad}___Correct")
        got = tr.apply(correct)
        assert np.linalg.norm(got - target) < tol, (quad, got, target)
        # the wrong order (translate, rotate, then scale) misses the target
        wrong = ((correct + tr.translation) @ Transform2d(tr.rotation).linear.T) * tr.scale
        assert np.linalg.norm(wrong - target) > 0.05, quad
    if "Rotation" in transforms:
        err = Transform2d(transforms["Rotation"].rotation, (1, 1),
                          transforms["Rotation"].translation)
        assert np.linalg.norm(err.apply(_marker_st(stage, "Rotation___Error")) - target) > 0.1

    # Offset quads cover st [0, .5] x [.5, 1]; the transform must show the U / V / UV quadrants
    # of the UV texture (green, blue, teal) instead of the "not supported" one (yellow).
    st = np.array([[0.05, 0.95], [0.125, 0.985], [0.015, 0.875]])  # quadrant corners, off the glyphs
    expect = {"Offset_U": (0.0, 1.0, 0.0), "Offset_V": (0.0, 0.0, 1.0), "Offset_UV": (0.0, 1.0, 1.0)}
    for quad, colour_dir in expect.items():
        file, ws, wt = textures[quad]
        tex = UVTexture(file, ws, wt, sourceColorSpace="auto")
        pts = transforms[quad].transform_points(_points(st, 1.0 / 512))
        for fast in (False, True):
            rgb = tex.evaluate(pts, fast=fast)[:, :3]
            dirn = rgb / np.linalg.norm(rgb, axis=1, keepdims=True)
            ref = np.asarray(colour_dir) / np.linalg.norm(colour_dir)
            assert np.all(dirn @ ref > 0.9), (quad, fast, rgb)
        ident = UVTexture(file, ws, wt).evaluate(_points(st, 1.0 / 512))[:, :3]
        assert np.all(ident[:, 0] > 0.3) and np.all(ident[:, 2] < 0.1)  # yellow


@needs_assets
def test_normal_maps_bias_and_scale_agree():
    from pxr import Usd, UsdShade
    stage = Usd.Stage.Open(os.path.join(NTBS, "NormalsTextureBiasAndScale.usda"))
    texs = []
    for prim in stage.Traverse():
        sh = UsdShade.Shader(prim)
        if prim.GetTypeName() == "Shader" and sh.GetIdAttr().Get() == "UsdUVTexture":
            texs.append(UVTexture(sh.GetInput("file").Get().resolvedPath, sh.GetInput("wrapS").Get(),
                                  sh.GetInput("wrapT").Get(), scale=tuple(sh.GetInput("scale").Get()),
                                  bias=tuple(sh.GetInput("bias").Get()),
                                  sourceColorSpace=sh.GetInput("sourceColorSpace").Get()))
    assert len(texs) == 3
    g = (np.arange(64) + 0.5) / 64
    st = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    pts = _points(st, 1.0 / 256)
    normals = [t.evaluate(pts)[:, :3] for t in texs]
    for nrm in normals:
        # flat areas are (127,127,255) -> (0, 0, 1)
        assert np.allclose(nrm[0], [0.0, 0.0, 1.0], atol=0.01)
    ref = normals[0]
    for other in normals[1:]:
        diff = np.abs(other - ref)
        assert diff.mean() < 0.02 and np.percentile(diff, 95) < 0.05
    # the bumps matter: the R has strongly tilted normals, the same on all three cubes
    assert np.abs(ref[:, 0]).max() > 0.8
    world = pts.world_from_tangent(ref)
    assert np.allclose(np.linalg.norm(world, axis=1), 1.0)


@needs_assets
def test_uvtexture_ts_path_equals_direct_texture_system_call():
    file = os.path.join(TTT, "0", "TextureTransformTest UV_244266e87c0f006acef7f70b1ae83a8f.png")
    rng = np.random.default_rng(5)
    st = rng.random((64, 2))
    pts = _points(st, 10 ** rng.uniform(-3, -1, 64))
    got = UVTexture(file, "repeat", "repeat", sourceColorSpace="raw").evaluate(pts)
    ts = oiio.TextureSystem(shared=False)
    ts.attribute("automip", 1)
    opt = oiio.TextureOpt()
    opt.swrap = opt.twrap = oiio.Wrap.Periodic
    opt.mipmode = oiio.MipMode.Trilinear
    opt.interpmode = oiio.InterpMode.Bilinear
    ref = np.array([ts.texture(file, opt, s, 1.0 - t, d[0], -d[1], e[0], -e[1], 4)
                    for (s, t), d, e in zip(st, pts.dst_dx, pts.dst_dy)])
    assert np.allclose(got, ref, atol=1e-6)
    info = texture_info(file)
    assert info["resolution"] == (256, 256) and info["channels"] == 4 and info["format"] == "uint8"
    assert info["tiles"] is None


# ------------------------------------------------------------------ wrap modes
def test_wrap_modes_on_checker(tmp_path):
    vals = np.array([[(x + y) % 2 * 0.5 + 0.05 * x + 0.2 * y for x in range(4)] for y in range(4)])
    # file rows go top to bottom: row 0 is t in [0.75, 1]
    path = _write(tmp_path / "checker.exr", vals, "float")
    col = lambda i: (i + 0.5) / 4.0  # noqa: E731
    row_t = lambda r: 1.0 - (r + 0.5) / 4.0  # noqa: E731
    t0 = row_t(1)
    cases = {  # s -> expected column index (None = black)
        "repeat": {col(4): 0, col(-1): 3, col(9): 1},
        "clamp": {col(4): 3, col(-1): 0, col(9): 3},
        "mirror": {col(4): 3, col(-1): 0, col(5): 2, col(9): 1, col(-5): 3},
        "black": {col(4): None, col(-1): None, col(2): 2},
    }
    for mode, exp in cases.items():
        ss = np.array(list(exp))
        pts = _points(np.stack([ss, np.full_like(ss, t0)], axis=1), 0.0)
        want = np.array([0.0 if c is None else vals[1, c] for c in exp.values()])
        for fast in (False, True):
            got = UVTexture(path, mode, "clamp").evaluate(pts, fast=fast)
            assert np.allclose(got[:, 0], want, atol=1e-6), (mode, fast, got[:, 0], want)
            assert np.allclose(got[:, 1], got[:, 0]) and np.allclose(got[:, 3], 1.0)  # 1 channel
    # wrapT with USD's bottom-left origin: t slightly above 1 repeats into the bottom row
    pts = _points([[col(0), 1.0 + 0.125]], 0.0)
    for fast in (False, True):
        assert np.isclose(UVTexture(path, "clamp", "repeat").evaluate(pts, fast=fast)[0, 0], vals[3, 0])
        assert np.isclose(UVTexture(path, "clamp", "mirror").evaluate(pts, fast=fast)[0, 0], vals[0, 0])
    # useMetadata reads OpenImageIO's "wrapmodes"; without it, black
    meta = _write(tmp_path / "meta.exr", vals, "float", {"wrapmodes": "periodic,mirror"})
    pts = _points([[col(4), 1.125]], 0.0)
    for fast in (False, True):
        assert np.isclose(UVTexture(meta).evaluate(pts, fast=fast)[0, 0], vals[0, 0])
        assert np.isclose(UVTexture(path).evaluate(pts, fast=fast)[0, 0], 0.0)
    with pytest.raises(SmitsError, match="UVTexture.wrapS"):
        UVTexture(path, "periodic")


# ------------------------------------------------------------- colour decoding
def test_srgb_versus_raw_decoding(tmp_path):
    v = 128.0 / 255.0
    rgb8 = _write(tmp_path / "gray8.png", np.full((4, 4, 3), v), "uint8")
    mono8 = _write(tmp_path / "mono8.png", np.full((4, 4), v), "uint8")
    half = _write(tmp_path / "gray.exr", np.full((4, 4, 3), v), "half")
    pts = _points([[0.5, 0.5]], 0.0)
    lin = float(srgb_decode(np.array([v]))[0])
    for fast in (False, True):
        assert np.allclose(UVTexture(rgb8).evaluate(pts, fast=fast)[0, :3], lin, atol=1e-6)
        assert np.allclose(UVTexture(rgb8, sourceColorSpace="sRGB").evaluate(pts, fast=fast)[0, :3], lin)
        assert np.allclose(UVTexture(rgb8, sourceColorSpace="raw").evaluate(pts, fast=fast)[0, :3], v,
                           atol=1e-6)
        assert np.allclose(UVTexture(mono8).evaluate(pts, fast=fast)[0, :3], v, atol=1e-6)  # data
        assert np.allclose(UVTexture(mono8, sourceColorSpace="sRGB").evaluate(pts, fast=fast)[0, :3],
                           lin, atol=1e-6)
        assert np.allclose(UVTexture(half).evaluate(pts, fast=fast)[0, :3], v, atol=1e-3)  # float: raw
        aces = UVTexture(rgb8, working_space="acescg").evaluate(pts, fast=fast)[0, :3]
        assert np.allclose(aces, to_working_space(np.full((1, 3), v), "sRGB", "acescg")[0], atol=1e-6)
        # alpha never decoded; scale and bias after decoding
        sb = UVTexture(rgb8, scale=(2, 2, 2, 3), bias=(-1, 0, 0, 0.5)).evaluate(pts, fast=fast)[0]
        assert np.allclose(sb, [2 * lin - 1, 2 * lin, 2 * lin, 3.5], atol=1e-5)


# ------------------------------------------------------------------------ UDIM
def test_udim_tiles(tmp_path):
    _write(tmp_path / "tex.1001.exr", np.full((8, 8, 3), 0.25), "float")
    _write(tmp_path / "tex.1002.exr", np.full((8, 8, 3), 0.75), "float")
    pattern = str(tmp_path / "tex.<UDIM>.exr")
    info = texture_info(pattern)
    assert info["tiles"] == [1001, 1002] and info["resolution"] == (8, 8)
    pts = _points([[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [-0.5, 0.5], [1.999, 0.001], [10.5, 0.5]], 0.001)
    tex = UVTexture(pattern, "repeat", "repeat", fallback=(9, 9, 9, 9))
    for fast in (False, True):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # missing tiles are normal: no warning
            out = tex.evaluate(pts, fast=fast)
        assert np.allclose(out[:, 0], [0.25, 0.75, 9, 9, 0.75, 9], atol=1e-6), (fast, out[:, 0])
        assert np.allclose(out[[0, 1, 4], 3], 1.0)


# --------------------------------------------------------------- missing files
def test_missing_file_gives_fallback_and_one_warning(tmp_path):
    missing = str(tmp_path / "nothere.png")
    tex = UVTexture(missing, fallback=(0.1, 0.2, 0.3, 0.4), scale=(2, 2, 2, 2))
    pts = _points(np.random.default_rng(0).random((5, 2)))
    with pytest.warns(UserWarning, match="nothere.png"):
        out = tex.evaluate(pts)
    assert np.allclose(out, [0.1, 0.2, 0.3, 0.4])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.allclose(tex.evaluate(pts, fast=True), [0.1, 0.2, 0.3, 0.4])
        assert np.allclose(UVTexture(missing).evaluate(pts), [0, 0, 0, 1])
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png at all")
    with pytest.warns(UserWarning, match="broken.png"):
        assert np.allclose(UVTexture(str(bad)).evaluate(pts, fast=True), [0, 0, 0, 1])
    with pytest.raises(SmitsError, match="no such file"):
        texture_info(missing)
    outs = UVTexture(missing).outputs(pts)
    assert outs["rgb"].shape == (5, 3) and outs["a"].shape == (5,)


# ------------------------------------------------------------ MIP kernel vs OIIO
# Documented tolerance: on a .tx built by make_texture, the kernel matches TextureSystem in
# MipMode.Trilinear / InterpMode.Bilinear to float rounding (measured max |diff| ~1e-6 on 8-bit
# textures); asserted mean < 1e-5, max < 1e-4.  Against TextureSystem on the original PNG
# (automip pyramid in float vs make_texture's 8-bit levels) mean < 1e-3, max < 1e-2.
@needs_assets
@pytest.mark.parametrize("name,wrap", [
    ("NormalsTextureBiasAndScale/r_normal_map.png", "repeat"),
    ("NormalsTextureBiasAndScale/r_bump_map.png", "mirror"),
    ("TextureTransformTest/0/TextureTransformTest UV_244266e87c0f006acef7f70b1ae83a8f.png", "black"),
    ("TextureTransformTest/0/TextureTransformTest Arrow_3f19c4b30ba512b6ada648d0556dd5cb.png", "clamp"),
])
def test_mip_kernel_matches_texture_system(tmp_path, name, wrap):
    src = os.path.join(ASSETS, name)
    tx = make_tx(src, str(tmp_path / "t.tx"))
    mip = MipTexture.load(tx)
    assert mip.nlevels > 1 and mip.width == texture_info(src)["resolution"][0]
    rng = np.random.default_rng(11)
    n = 3000
    s = rng.uniform(-0.5, 1.5, n)
    t = rng.uniform(-0.5, 1.5, n)
    fw = 10 ** rng.uniform(-4, 0.3, n)  # magnification to beyond the coarsest level
    ang = rng.uniform(0, 2 * np.pi, n)
    aspect = rng.uniform(0.2, 1.0, n)
    dsdx, dtdx = fw * np.cos(ang), fw * np.sin(ang)
    dsdy, dtdy = -fw * aspect * np.sin(ang), fw * aspect * np.cos(ang)
    got = mip.sample(s, t, dsdx, dtdx, dsdy, dtdy, wrap, wrap)
    ts = oiio.TextureSystem(shared=False)
    opt = oiio.TextureOpt()
    opt.swrap = opt.twrap = {"repeat": oiio.Wrap.Periodic, "mirror": oiio.Wrap.Mirror,
                             "black": oiio.Wrap.Black, "clamp": oiio.Wrap.Clamp}[wrap]
    opt.mipmode = oiio.MipMode.Trilinear
    opt.interpmode = oiio.InterpMode.Bilinear
    c = mip.nchannels
    ref = np.array([ts.texture(tx, opt, s[i], t[i], dsdx[i], dtdx[i], dsdy[i], dtdy[i], c)
                    for i in range(n)])
    diff = np.abs(got - ref)
    assert diff.mean() < 1e-5 and diff.max() < 1e-4, (diff.mean(), diff.max())

    # UVTexture fast path (kernel) vs TextureSystem path on the original image
    st = np.stack([s, 1.0 - t], axis=1)
    pts = ShadingPoints(st, dst_dx=np.stack([dsdx, -dtdx], 1), dst_dy=np.stack([dsdy, -dtdy], 1))
    tex = UVTexture(src, wrap, wrap, sourceColorSpace="raw")
    d2 = np.abs(tex.evaluate(pts, fast=True) - tex.evaluate(pts))
    assert d2.mean() < 1e-3 and d2.max() < 1e-2, (d2.mean(), d2.max())


def test_mip_load_builds_pyramid_and_reads_levels(tmp_path):
    img = np.random.default_rng(2).random((16, 32, 2))
    path = _write(tmp_path / "r.exr", img, "float")
    mip = MipTexture.load(path)
    assert (mip.width, mip.height, mip.nchannels) == (32, 16, 2)
    assert [lv.shape[:2] for lv in mip.levels][:3] == [(16, 32), (8, 16), (4, 8)]
    assert np.allclose(mip.levels[0], img, atol=1e-6)
    # a texel centre at level 0 with zero footprint returns that texel
    out = mip.lookup([[(3 + 0.5) / 32, 1 - (5 + 0.5) / 16]], [[0, 0]], [[0, 0]], "clamp", "clamp")
    assert np.allclose(out[0], img[5, 3], atol=1e-6)
    with pytest.raises(SmitsError, match="no such file"):
        MipTexture.load(str(tmp_path / "none.exr"))
    with pytest.raises(SmitsError, match="wrap_s"):
        mip.sample([0.5], [0.5], [0], [0], [0], [0], "repeatx", "clamp")


def test_primvar_reader_matrix_reads_4x4_and_falls_back_to_identity():
    from usdsmits.patterns import PrimvarReader, ShadingPoints

    n = 3
    mats = np.tile(np.arange(16.0).reshape(1, 4, 4), (n, 1, 1))
    points = ShadingPoints(st=np.zeros((n, 2)), primvars={"xf": mats.reshape(n, 16)})
    np.testing.assert_array_equal(PrimvarReader("xf", "matrix").evaluate(points), mats)
    with pytest.warns(UserWarning, match="missing_xf"):
        fb = PrimvarReader("missing_xf", "matrix").evaluate(points)
    np.testing.assert_array_equal(fb, np.tile(np.eye(4), (n, 1, 1)))


def test_with_st_checks_only_the_new_arrays_and_equals_a_fresh_set():
    rng = np.random.default_rng(5)
    n = 20
    p = ShadingPoints(st=rng.random((n, 2)), dst_dx=rng.random((n, 2)), dst_dy=rng.random((n, 2)),
                      position=rng.random((n, 3)), primvars={"uv2": rng.random((n, 2))})
    st = rng.random((n, 2))
    q = p.with_st(st)
    assert np.array_equal(q.st, st) and q.dst_dx is p.dst_dx and q.position is p.position
    assert q.primvars is not p.primvars and np.array_equal(q.primvars["uv2"], p.primvars["uv2"])
    r = p.with_st(st, np.zeros((n, 2)), np.ones((n, 2)))
    fresh = ShadingPoints(st=st, dst_dx=np.zeros((n, 2)), dst_dy=np.ones((n, 2)), position=p.position,
                          primvars=p.primvars)
    for name in ("st", "dst_dx", "dst_dy", "position", "normal", "tangent", "bitangent"):
        assert np.array_equal(getattr(r, name), getattr(fresh, name)), name
    bad = st.copy()
    bad[3, 1] = np.nan
    with pytest.raises(SmitsError, match="st: non-finite value at point 3"):
        p.with_st(bad)
    with pytest.raises(SmitsError, match="dst_dx"):
        p.with_st(st, np.zeros((n, 3)))
    with pytest.raises(SmitsError):
        p.with_st(rng.random((n + 1, 2)))          # a new length: every array must match it


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_compiled_finish_equals_the_numpy_expansion(channels):
    """UVTexture's compiled raw path (channel expansion, * scale + bias) gives numpy's values."""
    from usdsmits.patterns.texture import _expand_scale_bias

    rng = np.random.default_rng(channels)
    raw = rng.random((257, channels)).astype(np.float32)
    scale = np.array([2.0, -1.5, 0.3, 1.1])
    bias = np.array([-1.0, 0.25, 0.1, -0.05])
    out = np.empty((257, 4))
    _expand_scale_bias(raw, scale, bias, out)
    rgba = np.empty((257, 4))
    src = raw.astype(np.float64)
    rgba[:, :3] = src[:, :1] if channels <= 2 else src[:, :3]
    rgba[:, 3] = 1.0 if channels in (1, 3) else src[:, 1 if channels == 2 else 3]
    assert np.array_equal(out, rgba * scale + bias)
