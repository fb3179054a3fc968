"""CPU model converters.standard_surface against Standard Surface 1.0.1's stated behaviour."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from converters import standard_surface as ss  # noqa: E402
from usdsmits.errors import SmitsError  # noqa: E402

MU = np.array([1.0, 0.7, 0.3, 0.08])
WO = np.stack([np.sqrt(1 - MU ** 2), np.zeros_like(MU), MU], 1)
WHITE = [1.0, 1.0, 1.0]
N0 = [0, 0, 1.0]
P = ss.StandardSurfaceParams


def test_defaults_match_nodedef():
    mx = pytest.importorskip("MaterialX")
    path = os.path.join(os.path.dirname(mx.__file__), "libraries", "bxdf", "standard_surface.mtlx")
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, path)
    nd = doc.getNodeDef("ND_standard_surface_surfaceshader")
    assert nd.getVersionString() == "1.0.1"
    p = P()
    for name in ss._SPEC:
        inp = nd.getActiveInput(name)       # follows the inherit= chain to 1.0.0
        assert inp is not None, name
        v = inp.getValue()
        ours = getattr(p, name)
        if isinstance(v, bool):
            assert bool(ours) == v, name
        elif isinstance(v, float):
            assert float(ours) == pytest.approx(v), name
        else:
            assert np.allclose(ours, list(v)), name
    assert p.base == 1.0 and np.allclose(p.base_color, 0.8)


# (kwargs, lower, upper) of r + t over μo ∈ {1, 0.7, 0.3, 0.08}; measured bands in the comments.
@pytest.mark.parametrize("kw,lo,hi", [
    (dict(base_color=WHITE), 0.998, 1.004),                                        # 0.9994..1.0020
    (dict(base_color=WHITE, specular_roughness=1.0), 0.998, 1.002),                # 0.9996..0.9998
    (dict(base_color=WHITE, coat=1.0, coat_roughness=0.5), 0.998, 1.004),          # 0.9989..1.0019
    (dict(metalness=1.0, base_color=WHITE, specular_roughness=0.5), 0.985, 1.0),   # 0.9898..0.9929
    (dict(metalness=1.0, base_color=WHITE, specular_roughness=1.0), 0.975, 1.0),   # 0.9793..0.9870
    (dict(transmission=1.0, specular_roughness=0.0), 0.997, 1.002),                # 0.9986..1.0002
    (dict(transmission=1.0, specular_roughness=0.5), 0.96, 1.002),                 # 0.9640..0.9991
    (dict(transmission=1.0, thin_walled=True, specular_roughness=0.2), 0.95, 1.0),  # 0.9570..0.9984
    # qualitative Oren–Nayar (MaterialX's, no energy compensation) loses energy: 0.6387..0.9076
    (dict(base_color=WHITE, diffuse_roughness=1.0), 0.63, 0.92),
])
def test_white_furnace(kw, lo, hi):
    r, t = ss.standard_surface_albedo(P(**kw), WO)
    tot = r + t
    assert np.all(tot >= lo) and np.all(tot <= hi), tot


def test_metal_f0_is_base_times_base_color():
    c = np.array([0.9, 0.5, 0.2])
    r, t = ss.standard_surface_albedo(P(metalness=1.0, base=0.8, base_color=c, specular_roughness=0.0), N0)
    assert np.allclose(r[0], 0.8 * c, atol=1e-3)
    assert np.allclose(t, 0)


def test_dielectric_f0_from_ior():
    r, _ = ss.standard_surface_albedo(P(base_color=[0, 0, 0], specular_roughness=0.0, specular_IOR=1.5), N0)
    assert np.allclose(r, 0.04, atol=1e-3)
    r0, _ = ss.standard_surface_albedo(P(base_color=[0, 0, 0], specular_roughness=0.0, specular=0.0), N0)
    assert np.allclose(r0, 0.0, atol=1e-4)
    rc, _ = ss.standard_surface_albedo(P(base_color=[0, 0, 0], specular_roughness=0.0, specular_color=[1, 0.5, 0]), N0)
    assert np.allclose(rc[0], 0.04 * np.array([1, 0.5, 0]), atol=1e-3)


def test_coat_tints_and_darkens():
    base = dict(base_color=[0.5, 0.5, 0.5], specular=0.0)
    r0, _ = ss.standard_surface_albedo(P(**base), N0)
    assert np.allclose(r0, 0.5, atol=1e-3)
    cc = np.array([1.0, 0.5, 0.25])
    kw = dict(base, coat=1.0, coat_color=cc, coat_IOR=1.5, coat_roughness=0.0)
    r1, _ = ss.standard_surface_albedo(P(**kw), N0)
    assert np.allclose(r1[0], 0.04 + 0.96 * cc * 0.5, atol=2e-3)      # tint, no darkening
    r2, _ = ss.standard_surface_albedo(P(**kw, coat_affect_color=1.0), N0)
    assert np.allclose(r2[0], 0.04 + 0.96 * cc * 0.5 ** 2, atol=2e-3)  # base_color^(1+coat·affect)
    # half coat: tint mix(1, cc, 0.5), gamma 1.5
    r3, _ = ss.standard_surface_albedo(P(**dict(kw, coat=0.5), coat_affect_color=1.0), N0)
    assert np.allclose(r3[0], 0.5 * 0.04 + (1 - 0.5 * 0.04) * (0.5 + 0.5 * cc) * 0.5 ** 1.5, atol=2e-3)
    # metal: base_color is not coat-gamma'd (the graph feeds base_color to artistic_ior)
    m1, _ = ss.standard_surface_albedo(P(metalness=1.0, base_color=[0.5] * 3, specular_roughness=0.0, coat=1.0,
                                         coat_roughness=0.0, coat_affect_color=1.0), N0)
    assert np.allclose(m1, 0.04 + 0.96 * 0.5, atol=2e-3)


def test_coat_affect_roughness():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(32, 3)); a[:, 2] = np.abs(a[:, 2]) + 0.1
    b = rng.normal(size=(32, 3)); b[:, 2] = np.abs(b[:, 2]) + 0.1
    # coat_IOR 1 makes the coat itself invisible; main roughness → mix(0.2, 1, 1·1·0.5) = 0.6
    coated = ss.eval_standard_surface(P(base_color=[0, 0, 0], coat=1.0, coat_IOR=1.0, coat_roughness=0.5,
                                        coat_affect_roughness=1.0), a, b)
    plain = ss.eval_standard_surface(P(base_color=[0, 0, 0], specular_roughness=0.6), a, b)
    assert np.allclose(coated, plain, rtol=1e-9, atol=1e-12)


def test_thin_walled_goes_straight_through():
    wo = np.array([[np.sin(0.6), 0.0, np.cos(0.6)]])
    th = np.linspace(0.01, 1.5, 300)
    wi = np.stack([-np.sin(th), 0 * th, -np.cos(th)], 1)
    p = dict(transmission=1.0, specular_roughness=0.2)
    thin = ss.eval_standard_surface(P(**p, thin_walled=True), np.repeat(wo, 300, 0), wi)
    thick = ss.eval_standard_surface(P(**p), np.repeat(wo, 300, 0), wi)
    assert abs(th[np.argmax(thin[:, 0])] - 0.6) < 0.02
    assert abs(th[np.argmax(thick[:, 0])] - np.arcsin(np.sin(0.6) / 1.5)) < 0.03
    r, t = ss.standard_surface_albedo(P(transmission=1.0, specular_roughness=0.0, thin_walled=True,
                                        transmission_color=[1, 0.5, 0.25]), N0)
    assert np.allclose(t[0], 0.96 * np.array([1, 0.5, 0.25]), atol=1e-3)
    assert np.allclose(r, 0.04, atol=1e-3)
    # two-sided: seen from below it behaves as from above
    rb, tb = ss.standard_surface_albedo(P(transmission=1.0, specular_roughness=0.0, thin_walled=True), [0, 0, -1.0])
    assert np.allclose(rb, 0.04, atol=1e-3) and np.allclose(tb, 0.96, atol=1e-3)


def test_transmission_extra_roughness_widens_only_transmission():
    wo = np.repeat([[np.sin(0.6), 0.0, np.cos(0.6)]], 3, 0)
    wi_t = np.array([[-0.3, 0.0, -np.sqrt(1 - 0.09)]] * 3)
    wi_r = np.array([[-np.sin(0.6), 0.0, np.cos(0.6)]] * 3)
    p0 = P(transmission=1.0, specular_roughness=0.2)
    p1 = P(transmission=1.0, specular_roughness=0.2, transmission_extra_roughness=0.4)
    assert np.allclose(ss.eval_standard_surface(p0, wo, wi_r), ss.eval_standard_surface(p1, wo, wi_r))
    assert not np.allclose(ss.eval_standard_surface(p0, wo, wi_t), ss.eval_standard_surface(p1, wo, wi_t))


def test_opacity_is_coverage():
    op = np.array([0.25, 0.5, 1.0])
    r, t = ss.standard_surface_albedo(P(opacity=op), WO)
    r1, t1 = ss.standard_surface_albedo(P(), WO)
    assert np.allclose(r, op * r1) and np.allclose(t, (1 - op) + op * t1)
    rl, tl = ss.standard_surface_albedo(P(opacity=op), WO, opacity_mode="luminance")
    lum = op @ ss._LUMA
    assert np.allclose(rl, lum * r1) and np.allclose(tl, (1 - lum) + lum * t1)


def test_emission():
    p = P(emission=10.0, emission_color=[1, 0.5, 0.25])
    assert np.allclose(ss.emission_standard_surface(p, N0), [[10, 5, 2.5]])
    pc = P(emission=10.0, coat=1.0, coat_IOR=1.5, coat_color=[1, 0.5, 1])
    assert np.allclose(ss.emission_standard_surface(pc, N0), [[9.6, 4.8, 9.6]])
    assert np.allclose(ss.emission_standard_surface(p, [0, 0, -1.0]), 0)
    assert np.allclose(ss.emission_standard_surface(P(emission=1.0, opacity=0.5), N0), 0.5)


@pytest.mark.parametrize("kw", [
    dict(metalness=1.0, base_color=[0.9, 0.6, 0.3], specular_roughness=0.4),
    dict(base_color=[0.7, 0.4, 0.2], coat=0.7, coat_roughness=0.3, diffuse_roughness=0.6, coat_affect_color=0.5),
])
def test_reciprocity_of_reflection(kw):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(64, 3)); a[:, 2] = np.abs(a[:, 2]) + 0.1
    b = rng.normal(size=(64, 3)); b[:, 2] = np.abs(b[:, 2]) + 0.1
    a /= np.linalg.norm(a, axis=1, keepdims=True); b /= np.linalg.norm(b, axis=1, keepdims=True)
    p = P(**kw)
    f_ab = ss.eval_standard_surface(p, a, b, layering="reciprocal") / b[:, 2:3]
    f_ba = ss.eval_standard_surface(p, b, a, layering="reciprocal") / a[:, 2:3]
    assert np.allclose(f_ab, f_ba, rtol=1e-6, atol=1e-9)


def test_arrays_broadcast():
    p = P(base_color=np.array([[1, 0, 0], [0, 1, 0]]), specular_roughness=[0.2, 0.8])
    f = ss.eval_standard_surface(p, N0, [0.6, 0, 0.8])
    assert f.shape == (2, 3)
    r, t = ss.standard_surface_albedo(p, N0, samples=8)
    assert r.shape == (2, 3) and r[0, 0] > r[0, 1] and r[1, 1] > r[1, 0]


@pytest.mark.parametrize("name,value", [
    ("base", 1.5), ("base_color", [1, 2, 0]), ("specular_roughness", -0.1), ("specular_IOR", 0.0),
    ("coat", np.nan), ("specular_anisotropy", 0.5), ("opacity", [2.0, 1, 1]), ("subsurface", 0.5),
    ("sheen", 1.0), ("coat_affect_color", 2.0), ("base_color", [[1, 0]]),
])
def test_bad_params(name, value):
    with pytest.raises(SmitsError, match=name):
        ss.eval_standard_surface(P(**{name: value}), N0, N0)


def test_bad_options():
    with pytest.raises(SmitsError, match="layering"):
        ss.eval_standard_surface(P(), N0, N0, layering="x")
    with pytest.raises(SmitsError, match="opacity_mode"):
        ss.standard_surface_albedo(P(), N0, opacity_mode="x")
    with pytest.raises(SmitsError, match="params"):
        ss.eval_standard_surface(object(), N0, N0)
