"""The Smits evaluator: energy, reciprocity, sampling, the model's visual rules."""

import math

import numpy as np
import pytest

import usdsmits as us
from usdsmits.model import constants as K
from usdsmits.model import layout as L
from usdsmits.model import kernels
from usdsmits.model.kernels import transmit_center

from chi2 import goodness_of_fit
from lobe_quadrature import lobe_albedo, total_albedo

ROUGHNESS = (0.0, 0.1, 0.3, 0.6, 1.0)
METALLIC = (0.0, 0.5, 1.0)
TRANSMISSION = (0.0, 0.5, 1.0)
GRID = [(r, m, t) for r in ROUGHNESS for m in METALLIC for t in TRANSMISSION]
VIEW_DEGREES = (0.0, 30.0, 60.0, 80.0)
RANDOM_VIEW_SEED = 7
# Documented albedo band of one highlight lobe alone (cones 0.1°–120°, views 0°–85°).
ISOTROPIC_BAND = (0.997, 1.001)
# Anisotropic lobes (|a| ≤ 1, any azimuth): measured [0.994, 1.002] with this quadrature.
ANISOTROPIC_BAND = (0.99, 1.003)


def view(deg, azimuth=0.0):
    th = math.radians(deg)
    return np.array([math.sin(th) * math.cos(azimuth), math.sin(th) * math.sin(azimuth), math.cos(th)])


def white(rough, metal, trans, **kw):
    return us.SmitsParams(color=(1, 1, 1), roughness=rough, metallic=metal, transmission=trans, **kw)


# --- energy -----------------------------------------------------------------

@pytest.mark.parametrize("rough,metal,trans", GRID)
def test_white_furnace_reflected_plus_transmitted_at_most_one(rough, metal, trans):
    lobes = us.lobes_from_params(white(rough, metal, trans), dtype=np.float64)
    for deg in np.linspace(0.0, 87.0, 16):
        refl, tr = total_albedo(lobes, view(deg), n_a=160, n_b=160)
        assert np.all(refl + tr <= 1.0 + 1e-3), (deg, refl + tr)
        assert np.all(refl + tr >= 0.5)


@pytest.mark.parametrize("cone", [0.1, 0.5, 2.0, 5.0, 15.0, 30.0, 60.0, 90.0, 120.0])
def test_highlight_lobe_albedo_stays_in_documented_band(cone):
    params = us.SmitsParams(color=(1, 1, 1), metallic=1.0, roughness=0.0, reflection_size=cone / 0.5)
    lobes = us.lobes_from_params(params, dtype=np.float64)
    for deg in np.linspace(0.0, 85.0, 16):
        a = lobe_albedo(lobes, L.REFLECTION[0], view(deg), n_a=300, n_b=300)[0][0]
        assert ISOTROPIC_BAND[0] <= a <= ISOTROPIC_BAND[1], (cone, deg, a)


@pytest.mark.parametrize("anisotropy", [0.25, -0.5, 1.0])
def test_anisotropic_lobe_albedo_stays_in_documented_band(anisotropy):
    for cone in (0.5, 30.0, 120.0):
        params = us.SmitsParams(color=(1, 1, 1), metallic=1.0, roughness=0.0, reflection_size=cone / 0.5,
                                anisotropy=anisotropy, anisotropy_rotation=0.1)
        lobes = us.lobes_from_params(params, dtype=np.float64)
        for deg in (0.0, 45.0, 85.0):
            for az in (0.0, 0.7, 1.6):
                a = lobe_albedo(lobes, L.REFLECTION[0], view(deg, az), n_a=160, n_b=160)[0][0]
                assert ANISOTROPIC_BAND[0] <= a <= ANISOTROPIC_BAND[1], (cone, deg, az, a)


def test_public_albedo_estimate_matches_quadrature():
    lobes = us.lobes_from_params(us.SmitsParams(color=(0.9, 0.5, 0.2), roughness=0.4, metallic=0.3,
                                                transmission=0.4), dtype=np.float64)
    wo = view(50.0)
    refl, trans = us.albedo(lobes, wo, samples=1 << 18)
    q_refl, q_trans = total_albedo(lobes, wo)
    np.testing.assert_allclose(refl[0], q_refl, atol=4e-3)
    np.testing.assert_allclose(trans[0], q_trans, atol=4e-3)


LOCAL_BINS_BELOW_DEGREES = 10.0  # sphere-wide bins cannot resolve narrower lobes (3° asked; 10° is stricter)


def _caps(lobes, params, wo):
    """Narrow lobes need bins local to the lobe."""
    caps = []
    rho = float(params.roughness)
    cone_r = float(K.reflection_cone_degrees(rho))
    if cone_r < LOCAL_BINS_BELOW_DEGREES and L.REFLECTION[0] in lobes.lobes:
        caps.append((L.REFLECTION[0], np.array([-wo[0], -wo[1], wo[2]]), cone_r))
    if cone_r < LOCAL_BINS_BELOW_DEGREES and L.REFRACTION[0] in lobes.lobes:
        eta = float(lobes.lobes[L.REFRACTION[0]].eta[0])
        d = transmit_center(eta, 0.0, 0.0, 1.0, wo[0], wo[1], wo[2], wo[2])
        caps.append((L.REFRACTION[0], np.array(d[:3]), cone_r))
    return caps


# --- reciprocity, pdf, weights ---------------------------------------------------

def _random_hemisphere(rng, n):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])
    return v


@pytest.mark.parametrize("params", [
    dict(color=(0.9, 0.6, 0.3), roughness=0.35, metallic=0.4),
    dict(color=(0.2, 0.5, 0.9), roughness=0.05, metallic=0.0, transmission=0.5),
    dict(color=(0.8, 0.8, 0.8), roughness=0.7, metallic=1.0, anisotropy=0.8, anisotropy_rotation=0.1),
])
def test_reflected_part_is_reciprocal(params):
    rng = np.random.default_rng(3)
    n = 10_000
    lobes = us.lobes_from_params(us.SmitsParams(**params), normal=(0.1, -0.2, 1.0), dtype=np.float64,
                                 face_normal=(0, 0, 1))
    nrm = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    wo = _random_hemisphere(rng, n)
    wi = _random_hemisphere(rng, n)
    f_oi = us.eval_bsdf(lobes, wo, wi) / np.abs(wi @ nrm)[:, None]
    f_io = us.eval_bsdf(lobes, wi, wo) / np.abs(wo @ nrm)[:, None]
    live = (f_oi > 1e-8).any(axis=1)
    assert live.mean() > 0.5
    np.testing.assert_allclose(f_oi[live], f_io[live], rtol=1e-6)


@pytest.mark.parametrize("rough,metal,trans", [(0.3, 0.0, 0.0), (0.6, 1.0, 0.0), (1.0, 0.0, 1.0),
                                               (0.6, 0.0, 1.0), (0.3, 0.5, 0.5), (0.0, 0.0, 1.0)])
def test_pdf_integrates_to_one(rough, metal, trans):
    params = white(rough, metal, trans)
    lobes = us.lobes_from_params(params, dtype=np.float64)
    for deg in (0.0, 45.0, 80.0):
        wo = view(deg)
        _, mass = goodness_of_fit(lobes, lobes, wo, 1000, seed=0, caps=_caps(lobes, params, wo))
        assert abs(mass - 1.0) < 1e-3, (deg, mass)


@pytest.mark.parametrize("params,dtype", [
    (dict(color=(0.7, 0.4, 0.2), roughness=0.3, metallic=0.5, transmission=0.6, anisotropy=-0.4), np.float64),
    # a float32 lobe set of the fused path: the one-pass sampler (kernels.sample_fused32)
    (dict(color=(0.7, 0.4, 0.2), roughness=0.2, metallic=0.5), np.float32),
])
def test_weight_equals_eval_over_pdf(params, dtype):
    rng = np.random.default_rng(11)
    lobes = us.lobes_from_params(us.SmitsParams(**params), dtype=dtype)
    wo = _random_hemisphere(rng, 20_000)
    s = us.sample_bsdf(lobes, wo, rng.random((20_000, 3)))
    f, pdf = us.eval_pdf_bsdf(lobes, wo, s.wi)
    ok = s.pdf > 1e-6
    np.testing.assert_allclose(s.pdf[ok], pdf[ok], rtol=1e-5)
    np.testing.assert_allclose(s.weight[ok], f[ok] / pdf[ok, None], rtol=1e-5, atol=1e-9)
    assert set(np.unique(s.lobe)) <= set(range(L.N_SLOTS))


# --- χ² goodness of fit -----------------------------------------------------

CHI2_SAMPLES = 1_000_000
_views = list(VIEW_DEGREES) + [float(np.random.default_rng(RANDOM_VIEW_SEED).uniform(0, 89))]
# float32 lobe sets the fused one-pass sampler holds (kernels.sample_fused32: no transmission), sampled
# against the double pdf
FLOAT32_CHI2 = [(0.0, 1.0), (0.3, 0.5), (1.0, 0.0)]
# sphere bins, and per narrow lobe a binomial and local bins
N_CHI2 = (len(GRID) + len(FLOAT32_CHI2)) * len(_views) * 5 + 1
ALPHA = 0.01 / N_CHI2  # Bonferroni over the suite


@pytest.mark.parametrize("rough,metal,trans", GRID)
def test_sampling_matches_pdf_chi2(rough, metal, trans):
    params = white(rough, metal, trans)
    lobes = us.lobes_from_params(params, dtype=np.float64)
    for k, deg in enumerate(_views):
        wo = view(deg, azimuth=0.3 * k)
        pvalues, _ = goodness_of_fit(lobes, lobes, wo, CHI2_SAMPLES, seed=100 + k, caps=_caps(lobes, params, wo))
        assert min(pvalues) > ALPHA, (deg, pvalues)


@pytest.mark.parametrize("rough,metal", FLOAT32_CHI2)
def test_float32_one_pass_sampling_matches_pdf_chi2(rough, metal):
    params = white(rough, metal, 0.0)
    lobes = us.lobes_from_params(params, dtype=np.float64)
    lobes32 = us.lobes_from_params(params)
    assert lobes32.dtype == np.float32 and kernels.fused_takes(*lobes32.kernel_args()[:3])
    for k, deg in enumerate(_views):
        wo = view(deg, azimuth=0.3 * k + 0.1)
        pvalues, _ = goodness_of_fit(lobes, lobes32, wo, CHI2_SAMPLES, seed=200 + k, caps=_caps(lobes, params, wo))
        assert min(pvalues) > ALPHA, (deg, pvalues)


def test_chi2_rejects_a_sampler_five_percent_too_narrow():
    params = us.SmitsParams(color=(1, 1, 1), roughness=0.6, metallic=1.0)
    truth = us.lobes_from_params(params, dtype=np.float64)
    narrow = us.lobes_from_params(params.replace(specular_size=0.95), dtype=np.float64)
    pvalues, _ = goodness_of_fit(truth, narrow, view(30.0), CHI2_SAMPLES, seed=5)
    assert min(pvalues) < ALPHA


# --- the model's rules ---------------------------------------------------------

@pytest.mark.parametrize("cone", [0.5, 5.0, 30.0, 90.0])
def test_cone_rule_ten_percent_of_peak_at_cone_angle(cone):
    params = us.SmitsParams(color=(1, 1, 1), metallic=1.0, roughness=0.0, reflection_size=cone / 0.5)
    lobes = us.lobes_from_params(params, dtype=np.float64)
    wo = np.array([0.0, 0.0, 1.0])
    c = math.radians(cone)
    wi = np.array([[0.0, 0.0, 1.0], [math.sin(c), 0.0, math.cos(c)]])
    f = us.eval_bsdf(lobes, np.broadcast_to(wo, wi.shape), wi)[:, 0]
    # remove what is not the exponential factor: cos θi, the dBRDF denominator, N(μi)
    from usdsmits.model.tables import highlight_tables
    from usdsmits.model.kernels import table_lookup
    tab = highlight_tables()
    coord = (math.log(float(lobes.lobes[L.REFLECTION[0]].p_t[0])) - tab.log_p_min) / tab.log_p_step
    mi = wi[:, 2]
    geometric = mi / (4 * (mi + 1 - mi)) * np.array([table_lookup(tab.norm, coord, m) for m in mi])
    ratio = (f[1] / geometric[1]) / (f[0] / geometric[0])
    assert ratio == pytest.approx(0.1, rel=1e-6)
    assert K.exponent_to_cone(K.cone_to_exponent(cone)) == pytest.approx(cone)


def test_fresnel_color_fold_is_linear():
    from usdsmits.model.kernels import pow5
    rng = np.random.default_rng(0)
    for _ in range(100):
        a, b, x, y, c = rng.uniform(-1, 2, 5)
        cos_t = rng.uniform(0, 1)
        schlick = lambda p, q: p + (q - p) * pow5(1 - cos_t)
        assert a + b * schlick(x, y) == pytest.approx(schlick(a + b * x, a + b * y), abs=1e-12)


def test_highlights_go_white_at_grazing():
    lobes = us.lobes_from_params(us.SmitsParams(color=(0.9, 0.3, 0.1), roughness=0.2, metallic=1.0),
                                 dtype=np.float64)
    wo_n = view(0.0)
    f_n = us.eval_bsdf(lobes, wo_n, np.array([[0, 0, 1.0]]))[0]
    assert f_n[0] / f_n[2] == pytest.approx(9.0, rel=1e-3)  # tinted at normal incidence
    ratios = []
    for deg in (30.0, 60.0, 80.0, 89.5):
        f = us.eval_bsdf(lobes, view(deg), view(deg, azimuth=math.pi)[None])[0]
        ratios.append(f[0] / f[2])
    assert all(a > b for a, b in zip(ratios, ratios[1:]))  # desaturates toward grazing
    assert ratios[-1] < 1.05  # white at grazing


def test_metal_has_no_subsurface_diffuse():
    lobes = us.lobes_from_params(us.SmitsParams(color=(0.9, 0.6, 0.3), roughness=0.0, metallic=1.0))
    assert L.DIFFUSE not in lobes.lobes
    rough = us.lobes_from_params(us.SmitsParams(color=(0.9, 0.6, 0.3), roughness=0.7, metallic=1.0),
                                 dtype=np.float64)
    d = rough.lobes[L.DIFFUSE]
    np.testing.assert_allclose(d.cperp, 0.0, atol=1e-15)  # no Fresnel-shaped subsurface part
    np.testing.assert_allclose(d.cpar, 0.49 * np.array([[0.9, 0.6, 0.3]]))  # multiple bounces only


def test_smooth_dielectric_diffuse_fades_at_grazing():
    params = us.SmitsParams(color=(0.8, 0.2, 0.2), roughness=0.0, metallic=0.0)
    lobes = us.lobes_from_params(params, dtype=np.float64)
    diffuse_only = us.LobeSet({L.DIFFUSE: lobes.lobes[L.DIFFUSE]}, lobes.face_normal, dtype=np.float64)
    wi = np.array([[0.0, 0.0, 1.0]])
    f0 = us.eval_bsdf(diffuse_only, view(0.0), wi)[0, 0]
    f89 = us.eval_bsdf(diffuse_only, view(89.5), wi)[0, 0]
    assert f89 < 0.05 * f0


def test_float32_agrees_with_float64():
    rng = np.random.default_rng(1)
    params = us.SmitsParams(color=(0.7, 0.5, 0.3), roughness=0.4, metallic=0.3, transmission=0.5,
                            anisotropy=0.3)
    l32 = us.lobes_from_params(params)
    l64 = us.lobes_from_params(params, dtype=np.float64)
    wo = _random_hemisphere(rng, 5000)
    wi = _random_hemisphere(rng, 5000)
    wi[::2, 2] *= -1
    f32, p32 = us.eval_pdf_bsdf(l32, wo, wi)
    f64, p64 = us.eval_pdf_bsdf(l64, wo, wi)
    assert f32.dtype == np.float32 and f64.dtype == np.float64
    big = f64 > 1e-3 * f64.max()
    np.testing.assert_allclose(f32[big], f64[big], rtol=1e-4)
    np.testing.assert_allclose(p32[p64 > 1e-3], p64[p64 > 1e-3], rtol=1e-4)


def test_one_lobe_set_broadcasts_against_many_directions():
    rng = np.random.default_rng(2)
    params = us.SmitsParams(color=np.tile([0.5, 0.4, 0.3], (100, 1)), roughness=0.3)
    per_point = us.lobes_from_params(params)
    shared = us.lobes_from_params(us.SmitsParams(color=(0.5, 0.4, 0.3), roughness=0.3))
    wo = _random_hemisphere(rng, 100)
    wi = _random_hemisphere(rng, 100)
    # one lobe set goes through the float32 fused path, a lobe set per point through the per-slot path:
    # the same values to float32 round-off (≤ 2e-6 relative here)
    np.testing.assert_allclose(us.eval_bsdf(per_point, wo, wi), us.eval_bsdf(shared, wo, wi), rtol=1e-5)


# Golden values (float64), guarding against silent changes of the look.
GOLDEN = [
    (dict(color=(0.95, 0.64, 0.54), roughness=0.25, metallic=1.0), 20.0, 25.0, None),
    (dict(color=(0.8, 0.1, 0.1), roughness=0.4, metallic=0.0), 45.0, 30.0, None),
    (dict(color=(0.2, 0.6, 0.1), roughness=0.5, metallic=0.0, transmission=0.7, thin=True), 30.0, 160.0, None),
    (dict(color=(0.9, 0.9, 0.9), roughness=0.3, metallic=1.0, anisotropy=0.6), 60.0, 55.0, None),
]


def _golden_eval(params, deg_o, deg_i):
    lobes = us.lobes_from_params(us.SmitsParams(**params), dtype=np.float64)
    wo = view(deg_o)
    wi = view(deg_i, azimuth=math.pi) if deg_i <= 90 else -view(180 - deg_i, azimuth=0.0)
    return us.eval_bsdf(lobes, wo, wi[None])[0]


@pytest.mark.parametrize("index", range(len(GOLDEN)))
def test_golden_values(index):
    from golden_values import VALUES
    params, deg_o, deg_i, _ = GOLDEN[index]
    np.testing.assert_allclose(_golden_eval(params, deg_o, deg_i), VALUES[index], rtol=1e-6)


# --- bad input -----------------------------------------------------------------

@pytest.mark.parametrize("field,value", [
    ("roughness", float("nan")), ("roughness", 1.2), ("metallic", -0.1), ("transmission", 2.0),
    ("anisotropy", -1.5), ("color", (1.0, -0.1, 0.0)), ("specular_scale", -1.0), ("color", (0.1, 0.2)),
    ("transmission_color", (np.inf, 0, 0)), ("reflection_size", -0.5),
])
def test_bad_parameters_raise_smits_error_naming_the_field(field, value):
    with pytest.raises(us.SmitsError, match=field):
        us.SmitsParams(**{field: value})
    assert issubclass(us.SmitsError, ValueError)


def test_bad_directions_and_normals_raise():
    lobes = us.lobes_from_params(us.SmitsParams())
    with pytest.raises(us.SmitsError, match="wo"):
        us.eval_bsdf(lobes, np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(us.SmitsError, match="normal"):
        us.lobes_from_params(us.SmitsParams(), normal=(0, 0, 0))
    with pytest.raises(us.SmitsError, match="normal"):
        us.lobes_from_params(us.SmitsParams(), normal=(np.nan, 0, 1))
