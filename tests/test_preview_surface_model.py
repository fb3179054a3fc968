"""CPU model of UsdPreviewSurface as Storm evaluates it (converters/preview_surface.py).

Tests the spec's stated behaviour and Storm's previewSurface.glslfx: F0 from
ior, metallic and specular workflows, mirror limit, additive white clearcoat,
opacity/coverage, reciprocity, the measured energy band, the quadrature, and
input validation. The module is loaded from its file: the repository is not
installed, and ``converters`` is only importable as ``usdsmits.converters``
once installed (pyproject ``package-dir``).
"""

import importlib.util
import math
import os
import sys

import numpy as np
import pytest

from usdsmits.errors import SmitsError

_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     "converters", "preview_surface.py")


def _load():
    try:
        import usdsmits.converters.preview_surface as mod  # installed layout
        return mod
    except ImportError:
        pass
    name = "_usdsmits_converters_preview_surface"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, _PATH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


ps = _load()
P = ps.PreviewSurfaceParams
N = np.array([0.0, 0.0, 1.0])


def d(theta, phi=0.0):
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])


def schlick(f0, cos):
    return f0 + (1.0 - f0) * (1.0 - cos) ** 5


def random_dirs(rng, n):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v[:, 2] = np.abs(v[:, 2]) + 1e-3
    return v / np.linalg.norm(v, axis=1)[:, None]


# ----------------------------------------------------------------- spec defaults


def test_defaults_match_usd_shader_definition():
    p = P()
    expected = {
        "diffuse_color": (0.18, 0.18, 0.18), "emissive_color": (0, 0, 0), "use_specular_workflow": 0,
        "specular_color": (0, 0, 0), "metallic": 0.0, "roughness": 0.5, "clearcoat": 0.0,
        "clearcoat_roughness": 0.01, "opacity": 1.0, "opacity_threshold": 0.0, "ior": 1.5, "occlusion": 1.0,
    }
    for k, v in expected.items():
        np.testing.assert_allclose(getattr(p, k), v, err_msg=k)
    assert p.opacity_mode == "transparent"
    try:
        from pxr import Sdr
    except ImportError:  # pragma: no cover
        pytest.skip("pxr not available")
    node = Sdr.Registry().GetShaderNodeByIdentifier("UsdPreviewSurface")
    if node is None:  # pragma: no cover
        pytest.skip("UsdPreviewSurface not registered")
    for field, usd in ps.USD_NAMES.items():
        inp = node.GetShaderInput(usd)
        assert inp is not None, usd
        default = inp.GetDefaultValue()
        if field == "opacity_mode":
            assert default == p.opacity_mode
        else:
            np.testing.assert_allclose(np.asarray(getattr(p, field), float), np.asarray(default, float),
                                       rtol=1e-6, err_msg=usd)


def test_from_usd_inputs():
    p = ps.PreviewSurfaceParams.from_usd_inputs(
        {"inputs:diffuseColor": (1, 0, 0), "roughness": 0.2, "opacityMode": "presence", "normal": (0, 0, 1)})
    np.testing.assert_allclose(p.diffuse_color, (1, 0, 0))
    assert p.opacity_mode == "presence" and float(p.roughness) == 0.2
    with pytest.raises(SmitsError, match="specularWorkflow"):
        ps.PreviewSurfaceParams.from_usd_inputs({"specularWorkflow": 1})


# ----------------------------------------------------------------- Fresnel / workflows


def _spec_ratio(p, q, wo, wi):
    return ps.eval_preview(p, wo, wi, lobes="s") / ps.eval_preview(q, wo, wi, lobes="s")


@pytest.mark.parametrize("ior", [1.5, 1.33, 2.0, 1.0])
def test_dielectric_f0_from_ior_at_normal_incidence(ior):
    p = P(diffuse_color=0.7, roughness=0.3, ior=ior)
    white = P(use_specular_workflow=1, specular_color=1.0, roughness=0.3)  # F0 = F90 = 1
    r = _spec_ratio(p, white, N, N)
    np.testing.assert_allclose(r, ((1 - ior) / (1 + ior)) ** 2, rtol=1e-12, atol=1e-15)
    if ior == 1.5:
        np.testing.assert_allclose(r, 0.04, rtol=1e-12)


def test_dielectric_fresnel_is_schlick_of_half_angle():
    p = P(diffuse_color=0.7, roughness=0.4)
    white = P(use_specular_workflow=1, specular_color=1.0, roughness=0.4)
    wo, wi = d(1.2, 0.0), d(0.3, math.pi)
    h = (wo + wi) / np.linalg.norm(wo + wi)
    np.testing.assert_allclose(_spec_ratio(p, white, wo, wi), schlick(0.04, wo @ h), rtol=1e-12)


def test_metallic_one_no_diffuse_and_tinted_specular():
    c = np.array([0.95, 0.64, 0.54])
    metal = P(diffuse_color=c, metallic=1.0, roughness=0.35)
    white = P(use_specular_workflow=1, specular_color=1.0, roughness=0.35)
    assert np.all(ps.eval_preview(metal, d(0.4), d(0.7, 2.0), lobes="d") == 0.0)
    np.testing.assert_allclose(ps.preview_albedo(metal, d(0.5), lobes="d"), 0.0)
    # both F0 and F90 are the albedo: the tint is the same at every angle
    for wo, wi in [(N, N), (d(1.4), d(1.4, math.pi)), (d(1.5), d(0.2, 1.0))]:
        np.testing.assert_allclose(_spec_ratio(metal, white, wo, wi)[0], c, rtol=1e-12)


def test_metallic_blend_interpolates_f0_and_removes_diffuse():
    c = np.array([0.9, 0.5, 0.1])
    p = P(diffuse_color=c, metallic=0.5, roughness=0.5)
    white = P(use_specular_workflow=1, specular_color=1.0, roughness=0.5)
    spec_color = 0.5 + 0.5 * c
    f0 = 0.5 * 0.04 * spec_color + 0.5 * spec_color
    np.testing.assert_allclose(_spec_ratio(p, white, N, N)[0], f0, rtol=1e-12)
    # diffuse: c·(1 − m)·(1 − F)/π·cos, Storm's PI = 3.1415
    wo, wi = N, d(0.6, 1.0)
    h = (wo + wi) / np.linalg.norm(wo + wi)
    fres = (1 - wo @ h) ** 5
    f = f0 + (spec_color - f0) * fres
    want = c * 0.5 * (1 - f) / 3.1415 * wi[2]
    np.testing.assert_allclose(ps.eval_preview(p, wo, wi, lobes="d")[0], want, rtol=1e-12)


def test_specular_workflow_uses_specular_color_as_f0_and_ignores_metallic():
    s = np.array([0.2, 0.4, 0.6])
    p = P(diffuse_color=0.5, use_specular_workflow=1, specular_color=s, metallic=1.0, roughness=0.3)
    white = P(use_specular_workflow=1, specular_color=1.0, roughness=0.3)
    np.testing.assert_allclose(_spec_ratio(p, white, N, N)[0], s, rtol=1e-12)
    wo, wi = d(1.3), d(0.9, math.pi)
    h = (wo + wi) / np.linalg.norm(wo + wi)
    np.testing.assert_allclose(_spec_ratio(p, white, wo, wi)[0], schlick(s, wo @ h), rtol=1e-12)  # F90 white
    # metallic is ignored in the specular workflow: diffuse stays, × (1 − F)
    f = schlick(s, wo @ h)
    np.testing.assert_allclose(ps.eval_preview(p, wo, wi, lobes="d")[0], 0.5 * (1 - f) / 3.1415 * wi[2],
                               rtol=1e-12)


def test_specular_lobe_matches_storm_formula():
    r, wo, wi = 0.45, d(0.8, 0.3), d(0.5, 2.5)
    p = P(use_specular_workflow=1, specular_color=1.0, roughness=r)
    h = (wo + wi) / np.linalg.norm(wo + wi)
    nl, ne, nh = wi[2], wo[2], h[2]
    a = r * r
    dd = (a * a + 0.001) / (3.1415 * (nh * nh * (a * a - 1) + 1) ** 2)
    k = a / 2
    g = ne / (ne * (1 - k) + k) * nl / (nl * (1 - k) + k)
    want = g * dd / (4 * nl * ne + 0.001) * nl
    np.testing.assert_allclose(ps.eval_preview(p, wo, wi)[0], want, rtol=1e-10)
    want_tb = g * (a * a / (math.pi * (nh * nh * (a * a - 1) + 1) ** 2)) / (4 * nl * ne) * nl
    np.testing.assert_allclose(ps.eval_preview(p, wo, wi, exact=False)[0], want_tb, rtol=1e-10)


# ----------------------------------------------------------------- mirror limit


@pytest.mark.parametrize("theta", [0.0, 0.5, 1.0, 1.3, 1.5])
def test_roughness_zero_is_a_mirror_textbook(theta):
    p = P(diffuse_color=0.0, roughness=0.0)
    a = ps.preview_albedo(p, d(theta), exact=False)
    np.testing.assert_allclose(a[0], schlick(0.04, math.cos(theta)), atol=1e-4)


def test_roughness_zero_storm_exact_gains_the_ndf_epsilon():
    # Storm's (α² + EPSILON) numerator: a mirror with (α²+ε)/α² ≈ 1e9 times the energy
    p = P(diffuse_color=0.0, roughness=0.0)
    a = ps.preview_albedo(p, N)[0, 0]
    want = 0.04 * float(ps.storm_ndf_gain(0.0)) * 4.0 / (4.0 + 0.001)
    np.testing.assert_allclose(a, want, rtol=1e-4)
    assert a > 1e7


# ----------------------------------------------------------------- clearcoat


def test_clearcoat_is_additive_white_lobe():
    rng = np.random.default_rng(3)
    wo, wi = random_dirs(rng, 64), random_dirs(rng, 64)
    base = dict(diffuse_color=(0.8, 0.2, 0.1), metallic=0.3, roughness=0.6, clearcoat_roughness=0.2)
    without = ps.eval_preview(P(**base), wo, wi)
    with_cc = ps.eval_preview(P(**base, clearcoat=0.7), wo, wi)
    coat = ps.eval_preview(P(**base, clearcoat=0.7), wo, wi, lobes="c")
    np.testing.assert_allclose(with_cc - without, coat, rtol=1e-12, atol=1e-15)  # base not attenuated
    assert np.all(coat >= 0) and np.any(coat > 0)
    np.testing.assert_allclose(coat[:, 0], coat[:, 1], rtol=1e-12)
    np.testing.assert_allclose(coat[:, 0], coat[:, 2], rtol=1e-12)
    # linear in the amount, F0 from the same ior (0.04 at 1.5), own roughness
    half = ps.eval_preview(P(**base, clearcoat=0.35), wo, wi, lobes="c")
    np.testing.assert_allclose(half, coat / 2, rtol=1e-12)
    white = P(use_specular_workflow=1, specular_color=1.0, roughness=0.2)
    cc = P(diffuse_color=0.5, clearcoat=1.0, clearcoat_roughness=0.2, ior=1.5)
    r = ps.eval_preview(cc, N, N, lobes="c") / ps.eval_preview(white, N, N, lobes="s")
    np.testing.assert_allclose(r, 0.04, rtol=1e-12)
    cc2 = cc.replace(ior=2.0)
    r2 = ps.eval_preview(cc2, N, N, lobes="c") / ps.eval_preview(white, N, N, lobes="s")
    np.testing.assert_allclose(r2, (1 / 3) ** 2, rtol=1e-12)


def test_clearcoat_albedo_adds():
    p = P(diffuse_color=0.5, roughness=0.5, clearcoat=1.0, clearcoat_roughness=0.3)
    a = ps.preview_albedo(p, d(0.7))
    parts = sum(ps.preview_albedo(p, d(0.7), lobes=k) for k in "dsc")
    np.testing.assert_allclose(a, parts, rtol=1e-12)
    assert np.all(ps.preview_albedo(p, d(0.7), lobes="c") > 0.03)


# ----------------------------------------------------------------- reciprocity / horizon / broadcast


@pytest.mark.parametrize("exact", [True, False])
def test_reciprocity(exact):
    rng = np.random.default_rng(7)
    n = 200
    p = P(diffuse_color=rng.random((n, 3)), metallic=rng.random(n), roughness=rng.random(n),
          clearcoat=rng.random(n), clearcoat_roughness=rng.random(n), ior=1 + rng.random(n),
          use_specular_workflow=rng.random(n) < 0.3, specular_color=rng.random((n, 3)))
    wo, wi = random_dirs(rng, n), random_dirs(rng, n)
    a = ps.eval_preview(p, wo, wi, exact=exact)
    b = ps.eval_preview(p, wi, wo, exact=exact)
    np.testing.assert_allclose(a / wi[:, 2:3], b / wo[:, 2:3], rtol=1e-10)


def test_zero_below_either_horizon_and_arbitrary_normal():
    p = P(diffuse_color=0.8, clearcoat=1.0)
    up, down = d(0.4), -d(0.4)
    assert np.all(ps.eval_preview(p, up, down) == 0)
    assert np.all(ps.eval_preview(p, down, up) == 0)
    assert np.all(ps.preview_albedo(p, down) == 0)
    # rotating everything together changes nothing
    rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    wo, wi = d(0.9, 0.2), d(0.4, 2.0)
    np.testing.assert_allclose(ps.eval_preview(p, rot @ wo, rot @ wi, normal=rot @ N),
                               ps.eval_preview(p, wo, wi), rtol=1e-12)
    np.testing.assert_allclose(ps.preview_albedo(p, rot @ wo, normal=rot @ N),
                               ps.preview_albedo(p, wo), rtol=1e-9)


def test_points_broadcast_like_one_at_a_time():
    rough = np.array([0.1, 0.5, 0.9])
    p = P(diffuse_color=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], roughness=rough)
    wo = np.stack([d(0.2), d(0.8), d(1.2)])
    wi = d(0.5, 2.0)
    all_at_once = ps.eval_preview(p, wo, wi)
    alb = ps.preview_albedo(p, wo, samples=4096)
    for k in range(3):
        q = P(diffuse_color=np.eye(3)[k], roughness=rough[k])
        np.testing.assert_allclose(all_at_once[k], ps.eval_preview(q, wo[k], wi)[0], rtol=1e-12)
        np.testing.assert_allclose(alb[k], ps.preview_albedo(q, wo[k], samples=4096)[0], rtol=1e-12)
    assert ps.eval_preview(P(), wo, wi).shape == (3, 3)


# ----------------------------------------------------------------- quadrature accuracy


def _brute_albedo(p, wo, exact, m=360):
    """Gauss–Legendre in cos θi × periodic trapezoid in φ over the hemisphere."""
    x, w = np.polynomial.legendre.leggauss(m)
    mu = 0.5 * (x + 1)
    wmu = 0.5 * w
    phis = (np.arange(2 * m) + 0.5) * (2 * math.pi / (2 * m))
    MU, PHI = np.meshgrid(mu, phis, indexing="ij")
    s = np.sqrt(1 - MU ** 2)
    wi = np.stack([s * np.cos(PHI), s * np.sin(PHI), MU], -1).reshape(-1, 3)
    f = ps.eval_preview(p, wo, wi, exact=exact)
    weights = (wmu[:, None] * np.full(2 * m, 2 * math.pi / (2 * m))[None, :]).reshape(-1)
    return (f * weights[:, None]).sum(0)  # eval = f·cos θi and dω = dμ dφ: ∫ eval dμ dφ


@pytest.mark.parametrize("rough,theta", [(0.3, 0.0), (0.5, 1.1), (0.8, 1.4), (1.0, 0.6)])
def test_albedo_matches_brute_force_quadrature(rough, theta):
    p = P(diffuse_color=(0.9, 0.5, 0.2), metallic=0.2, roughness=rough, clearcoat=0.5,
          clearcoat_roughness=min(1.0, rough + 0.1))
    wo = d(theta, 0.3)
    for exact in (True, False):
        ref = _brute_albedo(p, wo, exact)
        np.testing.assert_allclose(ps.preview_albedo(p, wo, exact=exact)[0], ref, atol=1e-3)


@pytest.mark.parametrize("rough", [0.05, 0.2, 0.5])
def test_albedo_converged_at_default_samples(rough):
    p = P(diffuse_color=1.0, roughness=rough, clearcoat=1.0, clearcoat_roughness=rough)
    for theta in (0.0, 1.0, 1.45):
        a = ps.preview_albedo(p, d(theta), exact=False)
        ref = ps.preview_albedo(p, d(theta), exact=False, samples=400 ** 2)
        np.testing.assert_allclose(a, ref, atol=1e-3)


# ----------------------------------------------------------------- energy (measured band)

_ROUGH = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
_THETA = np.radians([0.0, 30.0, 60.0, 75.0, 85.0, 89.0])


def _white_grid(exact, **kw):
    R, T = np.meshgrid(_ROUGH, _THETA, indexing="ij")
    wo = np.stack([np.sin(T.ravel()), np.zeros(T.size), np.cos(T.ravel())], 1)
    p = P(roughness=R.ravel(), **kw)
    return ps.preview_albedo(p, wo, exact=exact, samples=4096)[:, 0].reshape(R.shape)


def test_energy_white_metal_textbook_never_gains():
    # F = 1 GGX with Schlick–Smith G (k = α/2): loses energy, never gains
    a = _white_grid(False, diffuse_color=1.0, metallic=1.0)
    assert a.max() <= 1.0 + 1e-3
    assert 0.30 <= a.min() <= 0.32  # roughness 1 at normal incidence: 0.307


def test_energy_white_dielectric_measured_band():
    # Lambert × (1 − F(h)) plus a Schlick specular: near 1 at normal view, gains toward grazing
    a = _white_grid(False, diffuse_color=1.0)
    assert 0.97 <= a.min() and a.max() <= 1.86
    assert np.all(a[:, 0] <= 1.0 + 1e-3)  # normal view: within 1 + tol at every roughness
    assert np.all(np.abs(a[:, 0] - 1.0) <= 0.03)
    ex = _white_grid(True, diffuse_color=1.0)
    rough_enough = _ROUGH >= 0.4
    assert 0.97 <= ex[rough_enough].min() and ex[rough_enough].max() <= 1.15


def test_energy_storm_exact_gain_at_low_roughness():
    # Storm's NDF epsilon: the specular energy is × (α²+0.001)/α² (×11 at roughness 0.1)
    metal_ex = _white_grid(True, diffuse_color=1.0, metallic=1.0)
    metal_tb = _white_grid(False, diffuse_color=1.0, metallic=1.0)
    gain = ps.storm_ndf_gain(_ROUGH)
    np.testing.assert_allclose(metal_ex[:, 0] / metal_tb[:, 0], gain, rtol=0.01)
    assert metal_ex[1, 0] > 10.0  # roughness 0.1
    assert metal_ex[_ROUGH >= 0.5].max() <= 1.0  # rough Storm metals lose energy like the textbook


# ----------------------------------------------------------------- opacity / coverage


def test_coverage_cutout_and_translucent():
    p = P(opacity=[0.2, 0.5, 0.8], opacity_threshold=0.5)
    np.testing.assert_array_equal(ps.preview_coverage(p), [0.0, 1.0, 1.0])
    q = P(opacity=[0.2, 0.5, 0.8])
    np.testing.assert_allclose(ps.preview_coverage(q), [0.2, 0.5, 0.8])
    np.testing.assert_allclose(ps.preview_coverage(q.replace(opacity_mode="presence")), [0.2, 0.5, 0.8])


def test_opacity_modes_in_the_lit_color():
    wo, wi = d(0.5), d(0.3, 2.0)
    base = dict(diffuse_color=(0.6, 0.4, 0.2), roughness=0.4, clearcoat=0.5)
    opaque = P(**base)
    trans = P(**base, opacity=0.25)
    pres = P(**base, opacity=0.25, opacity_mode="presence")
    # transparent: diffuse × opacity, specular and clearcoat unchanged (glass keeps its highlight)
    np.testing.assert_allclose(ps.eval_preview(trans, wo, wi, lobes="d"),
                               0.25 * ps.eval_preview(opaque, wo, wi, lobes="d"), rtol=1e-12)
    np.testing.assert_allclose(ps.eval_preview(trans, wo, wi, lobes="sc"),
                               ps.eval_preview(opaque, wo, wi, lobes="sc"), rtol=1e-12)
    # presence: everything × opacity
    np.testing.assert_allclose(ps.eval_preview(pres, wo, wi), 0.25 * ps.eval_preview(opaque, wo, wi),
                               rtol=1e-12)
    # apply_opacity=False: the opaque BSDF
    np.testing.assert_allclose(ps.eval_preview(trans, wo, wi, apply_opacity=False),
                               ps.eval_preview(opaque, wo, wi), rtol=1e-12)
    # masked: opacity ignored where kept, nothing where discarded, whatever the mode
    kept = P(**base, opacity=0.6, opacity_threshold=0.5, opacity_mode="presence")
    gone = P(**base, opacity=0.4, opacity_threshold=0.5)
    np.testing.assert_allclose(ps.eval_preview(kept, wo, wi), ps.eval_preview(opaque, wo, wi), rtol=1e-12)
    assert np.all(ps.eval_preview(gone, wo, wi) == 0)
    assert np.all(ps.preview_albedo(gone, wo) == 0)


def test_transparent_metal_f0_uses_premultiplied_diffuse_color():
    # Storm multiplies diffuseColor by opacity before lighting, and metals take F0 from it
    c = np.array([0.9, 0.6, 0.3])
    opaque = P(diffuse_color=c, metallic=1.0)
    trans = P(diffuse_color=c, metallic=1.0, opacity=0.5)
    np.testing.assert_allclose(ps.eval_preview(trans, N, N), 0.5 * ps.eval_preview(opaque, N, N), rtol=1e-12)


def test_occlusion_and_emission():
    wo, wi = d(0.5), d(0.3, 2.0)
    p = P(diffuse_color=0.5, occlusion=0.3, emissive_color=(1, 2, 3))
    np.testing.assert_allclose(ps.eval_preview(p, wo, wi), 0.3 * ps.eval_preview(p.replace(occlusion=1.0), wo, wi),
                               rtol=1e-12)
    np.testing.assert_allclose(ps.preview_emission(p), [[1, 2, 3]])
    np.testing.assert_allclose(ps.preview_emission(p.replace(opacity=0.5, opacity_mode="presence")),
                               [[0.5, 1, 1.5]])
    np.testing.assert_allclose(ps.preview_emission(p.replace(opacity=0.4, opacity_threshold=0.5)), [[0, 0, 0]])


# ----------------------------------------------------------------- validation


@pytest.mark.parametrize("kwargs,field", [
    (dict(roughness=1.5), "roughness"),
    (dict(metallic=-0.1), "metallic"),
    (dict(ior=0.0), "ior"),
    (dict(ior=-1.5), "ior"),
    (dict(diffuse_color=(np.nan, 0, 0)), "diffuse_color"),
    (dict(specular_color=(-1, 0, 0)), "specular_color"),
    (dict(opacity=2.0), "opacity"),
    (dict(opacity_threshold=-0.5), "opacity_threshold"),
    (dict(clearcoat_roughness=math.inf), "clearcoat_roughness"),
    (dict(use_specular_workflow=2), "use_specular_workflow"),
    (dict(opacity_mode="vanish"), "opacity_mode"),
    (dict(diffuse_color=(1, 0)), "diffuse_color"),
    (dict(roughness=[0.1, 0.2], metallic=[0.0, 0.5, 1.0]), "roughness"),
    (dict(roughness="rough"), "roughness"),
])
def test_bad_params_raise_naming_the_field(kwargs, field):
    with pytest.raises(SmitsError, match=field):
        P(**kwargs)


def test_bad_call_arguments_raise():
    p = P(roughness=[0.1, 0.2])
    with pytest.raises(SmitsError, match="wo"):
        ps.eval_preview(P(), np.zeros((2, 2)), N)
    with pytest.raises(SmitsError, match="params"):
        ps.eval_preview(p, np.tile(N, (3, 1)), N)
    with pytest.raises(SmitsError, match="normal"):
        ps.eval_preview(P(), N, N, normal=(0, 0, 0))
    with pytest.raises(SmitsError, match="samples"):
        ps.preview_albedo(P(), N, samples=0)
    with pytest.raises(SmitsError, match="params"):
        ps.preview_coverage({"opacity": 1})
    with pytest.raises(SmitsError, match="not a UsdPreviewSurface input"):
        P().replace(colour=1)
