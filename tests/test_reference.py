"""The stochastic layering reference (model/reference.py): it must agree with the
single-layer evaluator to Monte Carlo noise before it can measure the collapse."""

import math

import numpy as np
import pytest

from usdsmits import SmitsError, albedo, lobes_from_params
from usdsmits.model.layering import Layer, Stack
from usdsmits.model.params import SmitsParams
from usdsmits.model.reference import (_LUM, analytic_binned, binned_l1, compare, peak_direction,
                                      random_walk)


def _dir(theta_deg, phi_deg=0.0):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


MATERIALS = {
    "red plastic": SmitsParams(color=(0.60, 0.04, 0.03), roughness=0.2),
    "copper": SmitsParams(color=(0.955, 0.637, 0.538), roughness=0.25, metallic=1.0),
    "rough rubber": SmitsParams(color=(0.05, 0.05, 0.05), roughness=0.85),
    "leaf (thin)": SmitsParams(color=(0.10, 0.28, 0.04), roughness=0.45, transmission=0.55,
                               transmission_color=(0.55, 0.85, 0.15), thin=True),
    "glass (solid)": SmitsParams(color=(1.0, 1.0, 1.0), roughness=0.1, transmission=1.0),
    "frosted (solid)": SmitsParams(color=(0.9, 0.8, 0.7), roughness=0.6, transmission=0.8),
}


def _albedo_with_error(lobes, wo, samples=1 << 16, seeds=4):
    """Mean of a few rotated QMC albedos and a conservative error (their spread)."""
    rs, ts = zip(*(albedo(lobes, wo, samples=samples, seed=s) for s in range(seeds)))
    rs = np.array([r[0] for r in rs])
    ts = np.array([t[0] for t in ts])
    return rs.mean(0), ts.mean(0), rs.std(0) + 1e-6, ts.std(0) + 1e-6


@pytest.mark.parametrize("name", sorted(MATERIALS))
@pytest.mark.parametrize("theta", [35.0, 70.0])
def test_single_layer_energy_matches_albedo(name, theta):
    params = MATERIALS[name]
    wo = _dir(theta, 20.0)
    res = random_walk(Stack([Layer(params)]), wo, paths=60_000, seed=3, bins=(4, 8))
    lobes = lobes_from_params(params, dtype=np.float64)
    r, t, r_err, t_err = _albedo_with_error(lobes, wo)
    assert np.all(np.abs(res.reflected - r) <= 3.0 * np.hypot(res.reflected_se, r_err) + 1e-9), (res.reflected, r)
    assert np.all(np.abs(res.transmitted - t) <= 3.0 * np.hypot(res.transmitted_se, t_err) + 1e-9), (
        res.transmitted, t)
    tot_err = float(np.hypot(r_err, t_err) @ _LUM)
    # floor: the analytic side is a QMC integral whose spread over 4 rotations underestimates its error
    assert abs(float(res.total @ _LUM) - float((r + t) @ _LUM)) <= 3.0 * math.hypot(res.total_se, tot_err) + 5e-5
    assert res.mean_bounces == 1.0
    # the histograms carry exactly the recorded energy
    np.testing.assert_allclose(res.binned.energy("reflected"), res.reflected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.binned.energy("transmitted"), res.transmitted, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name,params,theta", [
    ("red plastic", MATERIALS["red plastic"], 35.0),
    ("leaf (thin)", MATERIALS["leaf (thin)"], 50.0),
    ("glass (solid)", MATERIALS["glass (solid)"], 35.0),
    ("mirror-smooth, normal incidence", SmitsParams(color=(0.8, 0.2, 0.1), roughness=0.0), 0.0),
])
def test_single_layer_binned_matches_analytic(name, params, theta):
    wo = _dir(theta, 0.0)
    stack = Stack([Layer(params)])
    lobes = lobes_from_params(params, dtype=np.float64)
    res = random_walk(stack, wo, paths=150_000, seed=1, bins=(8, 16))
    ana = analytic_binned(lobes, wo, bins=(8, 16))
    l1, noise = binned_l1(res.binned, ana)
    assert l1 <= noise + 0.02, (name, l1, noise)
    assert l1 <= 0.05, (name, l1, noise)
    # the analytic integration carries the lobes' energy
    r_alb, t_alb = albedo(lobes, wo, samples=1 << 16)
    np.testing.assert_allclose(ana.energy("reflected") @ _LUM, r_alb[0] @ _LUM, rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(ana.energy("transmitted") @ _LUM, t_alb[0] @ _LUM, rtol=2e-3, atol=1e-4)
    if name == "leaf (thin)":
        return  # a broad lobe: its f·cos peak is off-specular and ill-defined on coarse bins
    # a sharp highlight peaks at the mirror direction, in both (to a fraction of these coarse
    # bins: the broad background inside the peak bins adds noise to the reference's peak)
    mirror = np.array([-wo[0], -wo[1], wo[2]])
    for peak, tol in ((res.peak, 3.0), (peak_direction(ana), 0.2)):
        assert math.degrees(math.acos(min(1.0, float(peak @ mirror)))) < tol, (name, peak)


def test_compare_single_layer_against_its_own_lobes():
    params = MATERIALS["leaf (thin)"]
    wo = _dir(40.0, 10.0)
    stack = Stack([Layer(params)])
    out = compare(stack, wo, paths=150_000, seed=2, bins=(8, 16),
                  analytic=lobes_from_params(params, dtype=np.float64))
    assert abs(out["energy_error"]) <= 3.0 * out["sigma"] + 1e-4
    assert out["l1"] <= out["l1_noise"] + 0.02
    # peak direction of a sharp highlight
    params = MATERIALS["red plastic"]
    out = compare(Stack([Layer(params)]), wo, paths=100_000, seed=2, bins=(16, 32),
                  analytic=lobes_from_params(params, dtype=np.float64))
    assert abs(out["energy_error"]) <= 3.0 * out["sigma"] + 1e-4
    assert out["peak_error_deg"] < 0.5


def test_presence_zero_top_gives_the_layer_below():
    below = MATERIALS["red plastic"]
    wo = _dir(30.0)
    r, t, r_err, t_err = _albedo_with_error(lobes_from_params(below, dtype=np.float64), wo)
    for mode in ("over", "coat"):
        stack = Stack([Layer(below), Layer(MATERIALS["copper"], presence=0.0, mode=mode)])
        res = random_walk(stack, wo, paths=60_000, seed=5, bins=(4, 8))
        assert np.all(np.abs(res.reflected - r) <= 3.0 * np.hypot(res.reflected_se, r_err)), (mode, res.reflected, r)
        assert res.mean_bounces == 1.0


def test_presence_blends_over_layers():
    """over with presence α: a mixture of the two single layers' energies (α·top + (1−α)·below)."""
    below, top = MATERIALS["red plastic"], MATERIALS["copper"]
    wo = _dir(45.0)
    alpha = 0.3
    rb = albedo(lobes_from_params(below, dtype=np.float64), wo, samples=1 << 16)[0][0]
    rt = albedo(lobes_from_params(top, dtype=np.float64), wo, samples=1 << 16)[0][0]
    res = random_walk(Stack([Layer(below), Layer(top, presence=alpha)]), wo, paths=100_000, seed=7, bins=(4, 8))
    expected = alpha * rt + (1.0 - alpha) * rb
    assert np.all(np.abs(res.reflected - expected) <= 3.0 * res.reflected_se + 2e-4), (res.reflected, expected)


def test_deterministic_with_seed():
    stack = Stack([Layer(MATERIALS["red plastic"]),
                   Layer(MATERIALS["glass (solid)"], mode="coat"),
                   Layer(MATERIALS["rough rubber"], presence=0.4)])
    wo = _dir(25.0, 40.0)
    a = random_walk(stack, wo, paths=20_000, seed=11, bins=(4, 8))
    b = random_walk(stack, wo, paths=20_000, seed=11, bins=(4, 8))
    c = random_walk(stack, wo, paths=20_000, seed=12, bins=(4, 8))
    np.testing.assert_array_equal(a.reflected, b.reflected)
    np.testing.assert_array_equal(a.binned.reflected, b.binned.reflected)
    np.testing.assert_array_equal(a.peak, b.peak)
    assert not np.array_equal(a.reflected, c.reflected)


def test_white_coat_stack_conserves_energy():
    white_base = SmitsParams(color=(1.0, 1.0, 1.0), roughness=0.5, transmission=0.5, thin=True)
    white_coat = SmitsParams(color=(1.0, 1.0, 1.0), roughness=0.1, transmission=1.0)
    for wo in (_dir(10.0), _dir(75.0, 30.0)):
        res = random_walk(Stack([Layer(white_base), Layer(white_coat, mode="coat")]), wo, paths=50_000, seed=4,
                          bins=(4, 8))
        total = float(res.total @ _LUM)
        assert total <= 1.0 + 3.0 * res.total_se, (total, res.total_se)
        assert total > 0.5
        assert res.mean_bounces > 2.0  # light does bounce between the layers
        assert float(res.truncated @ _LUM) < 1e-3


def test_russian_roulette_is_unbiased():
    stack = Stack([Layer(SmitsParams(color=(0.9, 0.6, 0.3), roughness=0.5)),
                   Layer(SmitsParams(color=(1.0, 1.0, 1.0), roughness=0.2, transmission=1.0), mode="coat")])
    wo = _dir(60.0)
    rr = random_walk(stack, wo, paths=80_000, seed=8, bins=(4, 8), rr_depth=1)
    plain = random_walk(stack, wo, paths=80_000, seed=9, bins=(4, 8), russian_roulette=False, max_bounces=256)
    assert float(plain.truncated @ _LUM) < 1e-4
    assert rr.mean_bounces < plain.mean_bounces
    assert np.all(np.abs(rr.reflected - plain.reflected) <= 3.0 * np.hypot(rr.reflected_se, plain.reflected_se))


def test_input_errors():
    stack = Stack([Layer(MATERIALS["red plastic"])])
    with pytest.raises(SmitsError):
        random_walk(stack, np.array([0.0, 0.0, -1.0]), paths=10)
    with pytest.raises(SmitsError):
        random_walk(stack, _dir(10.0), paths=10, bins=(0, 4))
    multi = Stack([Layer(SmitsParams(roughness=np.array([0.1, 0.5])))])
    with pytest.raises(SmitsError):
        random_walk(multi, _dir(10.0), paths=10)
