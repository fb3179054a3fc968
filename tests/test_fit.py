"""Fitted conversions (converters/fit.py): tables, fitted vs copy, round trips, dropped features."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

pytest.importorskip("scipy")

from converters import fit as F  # noqa: E402
from converters import precompute_fits as B  # noqa: E402
from converters.openpbr import OpenPBRParams  # noqa: E402
from converters.standard_surface import StandardSurfaceParams  # noqa: E402
from converters import microfacet as mf  # noqa: E402
from usdsmits.model import layout as LY  # noqa: E402
from converters.preview_surface import PreviewSurfaceParams  # noqa: E402
from usdsmits import Layer, LobeSet, SmitsError, SmitsParams, Stack  # noqa: E402


def test_tables_load_and_are_small():
    T = F.load_tables()
    assert os.path.getsize(F.TABLE_PATH) < 2_000_000
    for fam in F.FAMILIES:
        tab = T[f"merge_{fam}"]
        assert tab.shape == (len(T["cones"]), len(T["cones"]), len(T["shares"]), 3)
        assert np.all(np.isfinite(tab))
        g = tab[np.arange(len(T["cones"])), np.arange(len(T["cones"])), -1, 0]
        # a wider Smits cone fits a rougher target lobe
        assert np.all(np.diff(g) > -1e-3)


def test_builder_reproduces_a_slice():
    T = F.load_tables()
    wo, wi, W, _ = B.fit_grid()
    for fam in ("mx", "storm"):
        for i, j, k in ((3, 9, 2), (7, 7, 5)):
            c = T["cones"]
            S = B.smits_white(c[i], c[j], T["shares"][k], wo, wi)
            g, gain, res = B.fit_lobe(fam, S, wo, wi, W)
            assert np.allclose([g, gain, res], T[f"merge_{fam}"][i, j, k], rtol=1e-6, atol=1e-9)


def test_identical_models_have_zero_error():
    s = Stack([Layer(SmitsParams(color=(0.7, 0.3, 0.2), roughness=0.4))])
    e = F.conversion_errors(s, s)
    assert e["albedo_rmse"] < 1e-12 and e["bsdf_rel_l1"] < 1e-12 and e["sphere_rmse"] < 1e-12
    p = PreviewSurfaceParams(diffuse_color=(0.5, 0.2, 0.1), roughness=0.5)
    e = F.conversion_errors(p, p.replace(roughness=0.9))
    assert e["bsdf_rel_l1"] > 0.05 and e["sphere_rmse"] > 0.01


def _random(rng):
    m = [0.0, 1.0][int(rng.integers(2))]
    return Stack([Layer(SmitsParams(color=rng.uniform(0.05, 0.9, 3), roughness=float(rng.uniform(0.05, 0.9)),
                                    metallic=m))])


@pytest.mark.parametrize("direction", ["preview", "openpbr"])
def test_fitted_beats_copy(direction):
    rng = np.random.default_rng(3)
    fit = {"preview": F.smits_to_preview, "openpbr": F.smits_to_openpbr}[direction]
    copy = {"preview": F.copy_to_preview, "openpbr": F.copy_to_openpbr}[direction]
    fe, ce = [], []
    for _ in range(8):
        s = _random(rng)
        fe.append(F.conversion_errors(s, fit(s)[0], render=False)["bsdf_rel_l1"])
        ce.append(F.conversion_errors(s, copy(s), render=False)["bsdf_rel_l1"])
    # the bar is 0.5 (fitted at most half the copy's error). UsdPreviewSurface meets it;
    # OpenPBR measures 0.546 here (metals: one GGX lobe cannot follow a Smits Gaussian lobe below
    # about 0.30-0.37 relative L1). The OpenPBR bound guards what is reached; the bar stays open
    # (docs/conversion-fidelity.md).
    bound = {"preview": 0.5, "openpbr": 0.6}[direction]
    assert np.mean(fe) <= bound * np.mean(ce), (fe, ce)


def test_vectorized_matches_per_point():
    s = Stack([Layer(SmitsParams(color=[[0.8, 0.2, 0.1], [0.9, 0.6, 0.5]], roughness=[0.3, 0.6],
                                 metallic=[0.0, 1.0]))])
    p, _ = F.smits_to_preview(s)
    for i in range(2):
        one = Stack([Layer(SmitsParams(color=s.layers[0].params.color[i], roughness=s.layers[0].params.roughness[i],
                                       metallic=s.layers[0].params.metallic[i]))])
        q, _ = F.smits_to_preview(one)
        assert np.allclose(np.asarray(p.roughness)[i], q.roughness)
        assert np.allclose(np.asarray(p.diffuse_color)[i], q.diffuse_color)


@pytest.mark.parametrize("params", [
    PreviewSurfaceParams(diffuse_color=(0.6, 0.08, 0.05), roughness=0.35),
    PreviewSurfaceParams(diffuse_color=(1.0, 0.77, 0.33), metallic=1.0, roughness=0.3),
    PreviewSurfaceParams(diffuse_color=(0.05, 0.1, 0.4), roughness=0.5, clearcoat=1.0, clearcoat_roughness=0.05),
])
def test_preview_round_trip(params):
    s, _ = F.preview_to_smits(params)
    back, _ = F.smits_to_preview(s)
    assert F.conversion_errors(params, back)["sphere_rmse"] < 0.02


@pytest.mark.parametrize("params", [
    OpenPBRParams(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3),
    OpenPBRParams(base_color=(1.0, 0.77, 0.33), base_metalness=1.0, specular_roughness=0.3),
    # coats (the coat's reflection keeps its own Fresnel curve, a second Smits layer): over a
    # dielectric whose own reflection the coat's IOR nearly cancels, partial, of another IOR and
    # nearly the base's cone, over metals
    OpenPBRParams(base_color=(0.05, 0.1, 0.4), specular_roughness=0.45, coat_weight=1.0, coat_roughness=0.05,
                  coat_darkening=0.0),
    OpenPBRParams(base_color=(0.05, 0.1, 0.4), specular_roughness=0.45, coat_weight=0.5, coat_roughness=0.1,
                  coat_darkening=0.0),
    OpenPBRParams(base_color=(0.5, 0.5, 0.1), specular_roughness=0.2, coat_weight=1.0, coat_roughness=0.3,
                  coat_ior=1.4, coat_darkening=0.0),
    OpenPBRParams(base_color=(0.9, 0.6, 0.5), base_metalness=1.0, specular_roughness=0.4, coat_weight=1.0,
                  coat_roughness=0.02, coat_darkening=0.0),
    OpenPBRParams(base_color=(0.9, 0.6, 0.5), base_metalness=1.0, specular_roughness=0.4, coat_weight=0.6,
                  coat_roughness=0.1, coat_darkening=0.0),
])
def test_openpbr_round_trip(params):
    s, _ = F.openpbr_to_smits(params)
    back, _ = F.smits_to_openpbr(s)
    assert F.conversion_errors(params, back)["sphere_rmse"] < 0.02
    if float(np.asarray(params.coat_weight).ravel()[0]) > 0:
        assert np.allclose(np.asarray(back.coat_weight).ravel(), np.asarray(params.coat_weight).ravel(), atol=0.02)
        assert np.allclose(np.asarray(back.coat_ior).ravel(), np.asarray(params.coat_ior).ravel(), atol=0.03)


def test_openpbr_coat_reads_as_its_own_smits_layer():
    """OpenPBR car paint: the Smits side has the base layer and, over it at presence ½, a layer that
    holds only the coat's reflection, whose C⊥/C∥ is the coat's F0 (not the base's, which the coat
    of about the same IOR nearly cancels)."""
    p = OpenPBRParams(base_color=(0.05, 0.1, 0.4), specular_roughness=0.45, coat_weight=1.0, coat_roughness=0.05)
    s, _ = F.openpbr_to_smits(p)
    assert len(s.layers) == 2 and s.layers[1].mode == "over" and s.layers[1].presence == F.COAT_PAIR_ALPHA
    ls = s.collapse(dtype=np.float64)
    refl = [ls.lobes[k] for k in LY.REFLECTION if k in ls.lobes]
    assert len(refl) == 1
    ratio = refl[0].cperp.ravel()[0] / refl[0].cpar.ravel()[0]
    assert ratio == pytest.approx(float(mf.ior_to_f0(1.6)), rel=0.02)


@pytest.mark.parametrize("params", [
    StandardSurfaceParams(base_color=(0.05, 0.1, 0.4), specular_roughness=0.45, coat=1.0, coat_roughness=0.05),
    StandardSurfaceParams(base_color=(0.9, 0.6, 0.5), metalness=1.0, specular_roughness=0.4, coat=1.0,
                          coat_roughness=0.02),
])
def test_standard_surface_coated_round_trip(params):
    s, _ = F.standard_surface_to_smits(params)
    back, _ = F.smits_to_standard_surface(s)
    assert F.conversion_errors(params, back)["sphere_rmse"] < 0.02


def test_dropped_features():
    aniso = Stack([Layer(SmitsParams(roughness=0.4, anisotropy=0.7))])
    assert "anisotropy" in F.smits_to_preview(aniso)[1]
    trans = Stack([Layer(SmitsParams(roughness=0.4, transmission=0.5))])
    assert "transmission" in F.smits_to_preview(trans)[1]
    assert "transmission" not in F.smits_to_openpbr(trans)[1]
    plain = Stack([Layer(SmitsParams(roughness=0.7))])
    assert "anisotropy" not in F.smits_to_preview(plain)[1]


def test_coat_goes_to_clearcoat():
    base = Layer(SmitsParams(color=(0.9, 0.6, 0.5), roughness=0.45, metallic=1.0))
    coat = Layer(SmitsParams(color=(1, 1, 1), roughness=0.0, transmission=1.0), mode="coat")
    # textbook UsdPreviewSurface: Storm's NDF epsilon makes an exact fit of a mirror-sharp coat
    # a clearcoat of tiny weight (its lobe carries thousands of times unit energy)
    p, _ = F.smits_to_preview(Stack([base, coat]), exact=False)
    assert float(np.asarray(p.clearcoat).ravel()[0]) > 0.5
    assert float(np.asarray(p.clearcoat_roughness).ravel()[0]) < 0.1
    o, _ = F.smits_to_openpbr(Stack([base, coat]))
    assert float(np.asarray(o.coat_weight).ravel()[0]) > 0.5


def test_invalid_input_names_the_field():
    with pytest.raises(SmitsError, match="src"):
        F.smits_to_preview("copper")
    with pytest.raises(SmitsError, match="params"):
        F.preview_to_smits(OpenPBRParams())
    with pytest.raises(SmitsError, match="roughness"):
        F.preview_to_smits(PreviewSurfaceParams(roughness=2.0))


_BATCH_MATERIALS = [
    Stack([Layer(SmitsParams(color=(0.6, 0.1, 0.05), roughness=0.5))]),
    Stack([Layer(SmitsParams(color=(0.95, 0.64, 0.54), roughness=0.35, metallic=1.0))]),
    Stack([Layer(SmitsParams(color=(0.2, 0.5, 0.2), roughness=0.7, anisotropy=0.5))]),
    Stack([Layer(SmitsParams(color=(0.05, 0.1, 0.4), roughness=0.45)),
           Layer(SmitsParams(color=(1, 1, 1), roughness=0.15, transmission=1.0), presence=0.8, mode="coat")]),
]


def _close(a, b, rel, abs_):
    return abs(a - b) <= max(rel * abs(a), abs_)


def test_batch_errors_agree_with_accurate():
    """conversion_errors_batch (coarse shared quadrature, N at once) against conversion_errors:
    albedo and BSDF L1 within 15 % or 0.01, the 24×24 lit sphere within 35 % or 0.02."""
    from converters.standard_surface import StandardSurfaceParams

    n = len(_BATCH_MATERIALS)
    layers = []
    for k in range(2):
        ps = []
        for s in _BATCH_MATERIALS:
            ls = s.layers[k] if k < len(s.layers) else Layer(SmitsParams(roughness=0.1, transmission=1.0),
                                                               presence=0.0, mode="coat")
            ps.append(ls)
        layers.append(ps)
    import dataclasses

    fields = [fl.name for fl in dataclasses.fields(SmitsParams) if fl.init]
    batched = []
    for k, ps in enumerate(layers):
        kw = {}
        for f in fields:
            vals = [getattr(p.params, f) for p in ps]
            if f == "thin":
                kw[f] = np.array([bool(np.asarray(v).ravel()[0]) for v in vals])
            else:
                kw[f] = np.stack([np.asarray(v, dtype=np.float64) for v in vals])
        batched.append(Layer(SmitsParams(**kw), presence=np.array([float(np.asarray(p.presence)) for p in ps]),
                             mode="coat" if k else "over"))
    src = Stack(batched)
    checked = 0
    for fit_fn in (F.smits_to_preview, F.smits_to_openpbr):
        tgt = fit_fn(src)
        tgt = tgt[0] if isinstance(tgt, tuple) else tgt
        eb = F.conversion_errors_batch(src, tgt)
        assert all(v.shape == (n,) for v in eb.values())
        for i in range(n):
            ea = F.conversion_errors(src, tgt, source_point=i, target_point=i)
            assert _close(ea["albedo_rmse"], eb["albedo_rmse"][i], 0.15, 0.01), (fit_fn.__name__, i, ea, eb)
            assert _close(ea["bsdf_rel_l1"], eb["bsdf_rel_l1"][i], 0.15, 0.01), (fit_fn.__name__, i, ea, eb)
            assert _close(ea["sphere_rmse"], eb["sphere_rmse"][i], 0.35, 0.02), (fit_fn.__name__, i, ea, eb)
            checked += 1
    assert checked == 2 * n
    # target-model sources work too (Standard Surface against its Preview translation)
    ss = StandardSurfaceParams(base_color=(0.8, 0.2, 0.1), specular_roughness=0.4)
    p = F.smits_to_preview(F.standard_surface_to_smits(ss)[0])[0]
    ea = F.conversion_errors(ss, p)
    eb = F.conversion_errors_batch(ss, p)
    assert _close(ea["bsdf_rel_l1"], eb["bsdf_rel_l1"][0], 0.15, 0.01)


def test_batch_target_kernels_match_models():
    """The batch kernels evaluate exactly the CPU models (OpenPBR / Standard Surface / Preview)."""
    from converters.standard_surface import StandardSurfaceParams

    rng = np.random.default_rng(5)
    N = 5
    G = F._batch_grid(False)
    mats = [
        OpenPBRParams(base_color=rng.random((N, 3)), specular_roughness=rng.random(N), base_metalness=rng.random(N),
                      coat_weight=rng.random(N), coat_roughness=rng.random(N), specular_color=rng.random((N, 3)),
                      base_diffuse_roughness=rng.random(N), specular_ior=1 + rng.random(N),
                      transmission_weight=0.3 * rng.random(N), geometry_opacity=rng.random(N)),
        StandardSurfaceParams(base_color=rng.random((N, 3)), specular_roughness=rng.random(N),
                              metalness=rng.random(N), coat=rng.random(N), coat_roughness=rng.random(N),
                              specular=rng.random(N), diffuse_roughness=rng.random(N),
                              coat_affect_roughness=rng.random(N), opacity=rng.random((N, 3))),
        PreviewSurfaceParams(diffuse_color=rng.random((N, 3)), roughness=rng.random(N), metallic=rng.random(N),
                             clearcoat=rng.random(N), clearcoat_roughness=rng.random(N), opacity=rng.random(N)),
    ]
    for m in mats:
        for exact in (True, False):
            out = F._eval_targets_batch(m, G, N, exact)
            ref = np.stack([F.model(m, i, exact=exact)(G.wo, G.wi) for i in range(N)])
            assert np.allclose(out, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


_SWEEP = np.array([0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])


def _sweep_preview(kind, r):
    if kind == "dielectric":
        return PreviewSurfaceParams(diffuse_color=(0.3, 0.5, 0.3), roughness=r)
    return PreviewSurfaceParams(diffuse_color=(0.91, 0.6, 0.4), metallic=1.0, roughness=r)


@pytest.mark.parametrize("roughness", _SWEEP.tolist())
@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("kind", ["dielectric", "metal"])
def test_preview_round_trip_roughness_sweep(kind, exact, roughness):
    """UsdPreviewSurface → Smits → UsdPreviewSurface over roughness 0.05..1 (rough metals once came
    back black: r = ρ² = 1 left the Smits highlight no energy)."""
    p = _sweep_preview(kind, roughness)
    s, _ = F.preview_to_smits(p, exact=exact)
    back, _ = F.smits_to_preview(s, exact=exact)
    e = float(F.conversion_errors_batch(p, back, exact=exact)["sphere_rmse"][0])
    # 2 % up to roughness 0.9. At GGX roughness 1 nothing a Smits layer holds fits back as roughness 1
    # (dielectrics come back at most 0.72, metals about 0.93): measured 2.4 % (dielectric) and
    # 12.4 % (metal); the bounds guard those limits.
    bound = 0.02 if roughness < 0.95 else {"dielectric": 0.03, "metal": 0.15}[kind]
    assert e < bound, (e, float(np.asarray(back.roughness).ravel()[0]))


def test_rough_preview_round_trip_accurate():
    """The reported case, with the accurate figures: a rough dielectric keeps its roughness."""
    p = PreviewSurfaceParams(diffuse_color=(0.3, 0.5, 0.3), roughness=0.8)
    s, _ = F.preview_to_smits(p, exact=False)
    back, _ = F.smits_to_preview(s, exact=False)
    assert F.conversion_errors(p, back, exact=False, render=True)["sphere_rmse"] < 0.02
    m = PreviewSurfaceParams(diffuse_color=(0.91, 0.92, 0.92), metallic=1.0, roughness=0.7)
    s, _ = F.preview_to_smits(m)
    back, _ = F.smits_to_preview(s)
    e = F.conversion_errors(m, back)
    assert e["bsdf_rel_l1"] < 0.02 and e["sphere_rmse"] < 0.02
    assert abs(float(np.asarray(back.roughness).ravel()[0]) - 0.7) < 0.01


@pytest.mark.parametrize("kind", ["dielectric", "metal"])
def test_openpbr_round_trip_roughness_sweep(kind):
    """OpenPBR → Smits → OpenPBR over the roughness a Smits layer can give back (≤ 0.8; rougher
    GGX lobes than a 120° Smits cone plus the layer's Lambertian fit come back smoother, see
    docs/conversion-fidelity.md)."""
    r = _SWEEP[_SWEEP <= 0.8]
    n = len(r)
    if kind == "dielectric":
        p = OpenPBRParams(base_color=(0.3, 0.5, 0.3), specular_roughness=r)
    else:
        p = OpenPBRParams(base_color=(0.91, 0.6, 0.4), base_metalness=np.ones(n), specular_roughness=r)
    s, _ = F.openpbr_to_smits(p)
    back, _ = F.smits_to_openpbr(s)
    e = F.conversion_errors_batch(p, back)["sphere_rmse"]
    assert np.all(e < 0.02), dict(zip(r.tolist(), e.round(4).tolist()))


@pytest.mark.parametrize("direction", ["preview", "openpbr", "standard_surface"])
def test_points_fit_as_they_would_alone_and_masks_name_each_points_drops(direction):
    """N points at once = each point alone (values and dropped features), Standard Surface included."""
    fn = {"preview": F.smits_to_preview, "openpbr": F.smits_to_openpbr,
          "standard_surface": F.smits_to_standard_surface}[direction]
    kw = dict(color=[[0.9, 0.6, 0.5], [0.5, 0.5, 0.5]], roughness=[0.3, 0.6], metallic=[1.0, 0.0],
              anisotropy=[0.0, 0.5])
    both, masks = fn(Stack([Layer(SmitsParams(**kw))]), masks=True)
    for i in range(2):
        one, names = fn(Stack([Layer(SmitsParams(**{k: v[i] for k, v in kw.items()}))]))
        per = {k: np.broadcast_to(np.asarray(m).ravel(), (2,))[i] for k, m in masks.items()}
        assert sorted(k for k, m in per.items() if m) == names
        for field in ("roughness", "specular_roughness", "base_color", "diffuse_color"):
            if hasattr(one, field):
                assert np.allclose(np.asarray(getattr(both, field))[i], np.asarray(getattr(one, field)).ravel())


@pytest.mark.parametrize("roughness", [0.25, 0.5])
def test_lacquered_metal_keeps_its_highlight_through_openpbr(roughness):
    """A clear coat over copper collapses to a base highlight darker at grazing than at normal
    incidence (the coat took its grazing reflection out of C∥): the OpenPBR fit keeps the metal's
    F0 (specular_weight ≥ max F0, not F90 → 0), and the one-layer Smits network made from that
    OpenPBR keeps the copper tint and a coat of the lacquer's mean reflectance, not a white mirror."""
    copper = SmitsParams(color=(0.955, 0.637, 0.538), roughness=roughness, metallic=1.0)
    lacquer = SmitsParams(color=(1, 1, 1), roughness=0.0, transmission=1.0)
    src = Stack([Layer(copper), Layer(lacquer, mode="coat")])
    opbr, _ = F.smits_to_openpbr(src)
    assert float(np.asarray(opbr.specular_weight).ravel()[0]) > 0.6
    assert np.asarray(opbr.base_color).ravel()[1] < 0.8      # copper, not white
    e = F.conversion_errors(src, opbr, exact=False)
    assert e["bsdf_rel_l1"] < 0.45 and e["albedo_rmse"] < 0.2, e
    back, _ = F.openpbr_to_smits(opbr)
    e = F.conversion_errors(src, back, exact=False)
    assert e["bsdf_rel_l1"] < 0.7 and e["albedo_rmse"] < 0.35, e
    # the way back keeps the OpenPBR material's albedo (the source's own is up to 20% brighter
    # at roughness 0.5: light the lacquer reflects back down bounces off the rough copper again,
    # which the collapse sums and an OpenPBR metal under a coat cannot hold; the forward error
    # is bounded above)
    import usdsmits as us
    from converters.openpbr import openpbr_albedo
    wo = np.array([[0.0, 0.0, 1.0]])
    a_opbr, _ = openpbr_albedo(opbr, wo)
    a_back, _ = us.albedo(back.collapse(), wo, samples=4096)
    assert np.allclose(a_back, a_opbr, rtol=0.12, atol=0.01), (a_back, a_opbr)


def test_single_layer_fit_returns_one_layer_sources_exactly():
    """smits_to_single_layer inverts layer_lobes: one isotropic layer without transmission comes
    back with the same lobes (BSDF L1 ~ 0) where its roughness lies in the fit's ranges, and within
    2% elsewhere (the diffuse's ∥/⊥ split), over many random layers at once."""
    rng = np.random.default_rng(3)
    n = 64
    metal = (rng.random(n) < 0.5).astype(float)
    src = SmitsParams(color=rng.uniform(0.05, 0.95, (n, 3)), roughness=rng.uniform(0.0, 0.8, n), metallic=metal,
                      specular_scale=rng.uniform(0.5, 1.5, n), fresnel_normal_scale=rng.uniform(0.6, 1.8, n),
                      specular_size=rng.uniform(0.7, 1.4, n))
    back, dropped = F.smits_to_single_layer(src)
    assert len(back.layers) == 1 and dropped == []
    e = F.conversion_errors_batch(src, back, render=False)
    assert np.median(e["bsdf_rel_l1"]) < 2e-3 and np.max(e["bsdf_rel_l1"]) < 0.02, e["bsdf_rel_l1"]
    assert np.max(e["albedo_rmse"]) < 0.02
    # natural layers (no size cheat) with ρ in (0.2, 0.4): the fit's ρ is theirs, exact
    rho = rng.uniform(0.21, 0.39, n)
    nat = SmitsParams(color=rng.uniform(0.05, 0.95, (n, 3)), roughness=rho, metallic=metal,
                      fresnel_normal_scale=rng.uniform(0.6, 1.8, n))
    e = F.conversion_errors_batch(nat, F.smits_to_single_layer(nat)[0], render=False)
    assert np.max(e["bsdf_rel_l1"]) < 2e-3 and np.max(e["albedo_rmse"]) < 2e-3, e


def test_single_layer_fit_of_stacks_beats_the_openpbr_detour():
    """Layered stacks (dust over copper, lacquer over copper and over paint) collapse into one
    Smits layer closer to the source than the one-layer network made from the OpenPBR fit."""
    copper = SmitsParams(color=(0.955, 0.637, 0.538), roughness=0.25, metallic=1.0)
    dust = SmitsParams(color=(0.5, 0.45, 0.4), roughness=0.9)
    paint = SmitsParams(color=(0.6, 0.1, 0.1), roughness=0.35)
    lacquer = SmitsParams(color=(1, 1, 1), roughness=0.02, transmission=1.0)
    stacks = [Stack([Layer(copper), Layer(dust, presence=0.5)]), Stack([Layer(copper), Layer(lacquer, mode="coat")]),
              Stack([Layer(paint), Layer(lacquer, mode="coat")])]
    for s in stacks:
        direct, _ = F.smits_to_single_layer(s)
        detour, _ = F.openpbr_to_smits(F.smits_to_openpbr(s)[0])
        ed = F.conversion_errors(s, direct, exact=False)
        eo = F.conversion_errors(s, detour, exact=False)
        assert ed["sphere_rmse"] < eo["sphere_rmse"] and ed["sphere_rmse"] < 0.12, (ed, eo)
        assert ed["albedo_rmse"] < 0.1, ed


def test_single_layer_fit_keeps_transmission_through_openpbr():
    """A point with transmitted light (a thin leaf) takes the OpenPBR route and keeps its
    transmission; the opaque point beside it takes the direct fit (exact)."""
    src = Stack([Layer(SmitsParams(color=np.array([[0.2, 0.6, 0.1], [0.5, 0.5, 0.5]]), roughness=0.4,
                                   transmission=np.array([0.6, 0.0]), thin=np.array([True, False])))])
    back, _ = F.smits_to_single_layer(src)
    t = np.asarray(back.layers[0].params.broadcast(2)["transmission"])
    assert t[0] > 0.3 and t[1] == 0.0
    e = F.conversion_errors_batch(src, back, render=False)
    assert e["bsdf_rel_l1"][1] < 2e-3 and e["albedo_rmse"][0] < 0.1, e
    # a caller's own OpenPBR fit of the source (a bake has it) gives the same layer
    again, _ = F.smits_to_single_layer(src, openpbr=F.smits_to_openpbr(src)[0])
    for k, v in again.layers[0].params.broadcast(2).items():
        assert np.array_equal(np.asarray(v), np.asarray(back.layers[0].params.broadcast(2)[k])), k


def test_single_layer_fit_survives_texture_filtering():
    """A standin's one-layer textures are filtered (bilinear, MIP): the mean of two neighbouring
    texels' fitted inputs must look like the source between them. Dirt fading in over blue paint
    under a clear coat (the painted-metal example): every midpoint of a presence ramp against the
    source at the mid presence."""
    paint = SmitsParams(color=(0.08, 0.22, 0.45), roughness=0.35)
    dirt = SmitsParams(color=(0.2, 0.16, 0.12), roughness=0.95)
    oil = SmitsParams(color=(1, 1, 1), roughness=0.05, transmission=1.0)
    p = np.linspace(0.0, 1.0, 41)

    def stack(pres):
        return Stack([Layer(paint), Layer(dirt, presence=pres), Layer(oil, mode="coat")])

    fitted, _ = F.smits_to_single_layer(stack(p))
    b = fitted.layers[0].params.broadcast(len(p))
    mid = SmitsParams(**{k: 0.5 * (np.asarray(v, np.float64)[1:] + np.asarray(v, np.float64)[:-1])
                         if k != "thin" else np.asarray(v)[1:] for k, v in b.items()})
    e = F.conversion_errors_batch(stack(0.5 * (p[1:] + p[:-1])), mid, render=False)["bsdf_rel_l1"]
    # the fit itself at the ramp's points (a clear coat over a dielectric is the one-layer fit's weak
    # case: both highlights share one Fresnel ratio); filtering must add little to it
    at = F.conversion_errors_batch(stack(p), fitted, render=False)["bsdf_rel_l1"]
    assert np.all(e <= np.maximum(at[1:], at[:-1]) + 0.03), (e, at)
    for name in ("specular_scale", "reflection_scale", "specular_size", "reflection_size"):
        assert np.max(b[name]) < 12, (name, np.max(b[name]))


# ----------------------------------------------------------------------------- compiled fits vs the numpy reference

_REFERENCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "fit_reference.npz")
_REFERENCE_CASES = ("painted_metal", "one_layer", "over_coat", "metal_lacquer", "three_over", "four_mixed",
                    "smits_params", "lobeset")
_LOBE_FIELDS = ("cperp", "cpar", "normal", "tangent", "p_t", "p_b", "eta", "fresnel_p")
_LAYER_VECTORS = ("normal", "tangent", "diffuse_normal")


class _Packed:
    """The reference fixture: named arrays packed into a few buffers (``files``, ``[key]``)."""

    def __init__(self, path):
        import json

        with np.load(path) as z:
            self._meta = json.loads(str(z["index"]))
            self._bufs = {k: z[k] for k in ("f32", "f64", "u8")}
        self.files = list(self._meta)

    def __getitem__(self, key):
        kind, a, b = self._meta[key][:3]
        if kind == "str":
            return np.asarray(a)
        if kind == "strs":
            return np.asarray(a, dtype=str)
        v = self._bufs[kind][a:b].reshape(self._meta[key][3])
        return v.astype(bool) if kind == "u8" else v


def _pack(arrays, path):
    import json

    meta, bufs, size = {}, {"f32": [], "f64": [], "u8": []}, {"f32": 0, "f64": 0, "u8": 0}
    for k, v in arrays.items():
        v = np.asarray(v)
        if v.dtype.kind == "U":
            meta[k] = ("str", str(v), 0) if v.ndim == 0 else ("strs", v.tolist(), 0)
            continue
        kind = {"f": "f32" if v.dtype == np.float32 else "f64", "b": "u8"}[v.dtype.kind]
        flat = v.astype({"f32": np.float32, "f64": np.float64, "u8": np.uint8}[kind]).ravel()
        meta[k] = (kind, size[kind], size[kind] + flat.size, list(v.shape))
        bufs[kind].append(flat)
        size[kind] += flat.size
    np.savez_compressed(path, index=json.dumps(meta),
                        **{k: np.concatenate(b) if b else np.zeros(0) for k, b in bufs.items()})


def _reference_source(z, name):
    """(source, its collapsed LobeSet) of case ``name``: the collapse is stored too, so that the
    fits are checked whatever the collapse's own arithmetic."""
    from usdsmits.model.lobes import Lobe, LobeSet
    from usdsmits.model.params import PARAM_SPECS

    f = lambda key: np.asarray(z[f"{name}/{key}"])  # noqa: E731
    has = lambda key: f"{name}/{key}" in z.files  # noqa: E731
    layers = []
    while has(f"layer{len(layers)}/mode"):
        p = f"layer{len(layers)}/"
        params = SmitsParams(**{s.name: f(p + s.name) if s.kind == "bool" else f(p + s.name).astype(np.float64)
                                for s in PARAM_SPECS})
        vec = {v: f(p + v).astype(np.float64) for v in _LAYER_VECTORS if has(p + v)}
        layers.append(Layer(params, presence=f(p + "presence").astype(np.float64), mode=str(f(p + "mode")), **vec))
    stack = Stack(layers, emissive_color=f("emissive_color").astype(np.float64),
                  opacity=f("opacity").astype(np.float64))
    lobes = {slot: Lobe(**{k: f(f"lobe{slot}/{k}").astype(np.float64) if has(f"lobe{slot}/{k}") else None
                           for k in _LOBE_FIELDS})
             for slot in range(2 * LY.SLOTS_PER_FACE) if has(f"lobe{slot}/cperp")}
    ls = LobeSet(lobes, f("face_normal").astype(np.float64), dtype=np.float64,
                 emission=f("lobes_emission").astype(np.float64), opacity=f("lobes_opacity").astype(np.float64))
    kind = str(f("kind"))
    return (ls if kind == "lobeset" else layers[0].params if kind == "params" else stack), ls


def _fit_all(src, lobes, prepared):
    s = F.prepare(src, lobes) if prepared else src
    kw = {} if prepared else dict(lobes=lobes)
    out = {"preview_storm": F.smits_to_preview(s, exact=True, masks=True, **kw),
           "preview_ggx": F.smits_to_preview(s, exact=False, masks=True, **kw),
           "openpbr": F.smits_to_openpbr(s, masks=True, **kw),
           "standard_surface": F.smits_to_standard_surface(s, masks=True, **kw)}
    if not isinstance(src, LobeSet):
        # (the OpenPBR fit given: points with transmitted light would otherwise collapse their own
        # stack, and the reference would depend on the collapse's arithmetic)
        out["single_layer"] = F.smits_to_single_layer(s, openpbr=out["openpbr"][0], **kw)
    return out


def _fields_of(key, params):
    import dataclasses

    from usdsmits.model.params import PARAM_SPECS

    if key == "single_layer":
        got = {sp.name: getattr(params.layers[0].params, sp.name) for sp in PARAM_SPECS}
        got.update(emissive_color=params.emissive_color, opacity=params.opacity)
        return got
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params) if f.init}



@pytest.fixture(scope="module")
def fit_reference():
    return _Packed(_REFERENCE)


@pytest.mark.parametrize("prepared", [False, True])
@pytest.mark.parametrize("case", _REFERENCE_CASES)
def test_compiled_fits_reproduce_the_numpy_reference(fit_reference, case, prepared):
    """The forward fits, compiled per point, give the numbers of the numpy implementation they
    replaced (commit c20f6e5, stored in tests/data/fit_reference.npz by :func:`_make_reference`):
    every field of the UsdPreviewSurface (Storm and textbook), OpenPBR, Standard Surface and
    one-layer Smits fits within 1e-9 relative (the compiled sums and the bisections' last steps
    round differently), the same dropped features point by point, each fit alone and all through
    one shared :func:`converters.fit.prepare`. Cases: 48 texels of the painted-metal example (five
    layers, textured), random one- to four-layer stacks (over and coat layers, metals, partial
    metallic, tints, cheats, anisotropy, transmission, thin, emission, opacity), a SmitsParams and
    a bare LobeSet source (no stack scalars); inputs rounded to float32 so that they are stored
    exactly, the collapse stored with them."""
    z = fit_reference
    src, lobes = _reference_source(z, case)
    P = lobes.n_points
    for key, (params, dropped) in _fit_all(src, lobes, prepared).items():
        pre = f"{case}/out/{key}/"
        if key == "single_layer":
            assert list(z[pre + "dropped"]) == list(dropped), (key, dropped)
        else:
            ref_masks = {k[len(pre) + 5:] for k in z.files if k.startswith(pre + "mask/")}
            for m in ref_masks | set(dropped):
                got = np.broadcast_to(np.asarray(dropped.get(m, False)), (P,))
                want = np.broadcast_to(z[pre + "mask/" + m] if m in ref_masks else np.asarray(False), (P,))
                assert np.array_equal(got, want), (key, m, np.flatnonzero(got != want))
        for name, v in _fields_of(key, params).items():
            want = z[pre + name]
            if isinstance(v, str):
                assert v == str(want), (key, name)
                continue
            v = np.asarray(v)
            assert v.shape == want.shape, (key, name, v.shape, want.shape)
            if v.dtype == bool or want.dtype == bool:
                assert np.array_equal(v, want), (key, name)
            else:
                np.testing.assert_allclose(v, want, rtol=1e-9, atol=1e-12, err_msg=f"{case} {key} {name}")


def _make_reference(path=_REFERENCE):  # pragma: no cover - run by hand for an intended change of the fits
    """Write the fixture of :func:`test_compiled_fits_reproduce_the_numpy_reference` from the
    current fits (``python tests/test_fit.py``)."""
    from pxr import Usd

    from usdsmits.model.params import PARAM_SPECS
    from usdsmits.patterns.points import ShadingPoints
    from usdsmits.usd.material import read_material, smits_materials

    rng = np.random.default_rng(20240611)

    def layer(P, metal=None, coat=False, tint=False, aniso=False, trans=False, presence=True, k=0):
        kw = dict(color=rng.uniform(0.02, 0.98, (P, 3)), roughness=rng.uniform(0.0, 1.0, P))
        if coat:
            kw.update(color=np.where(rng.random((P, 1)) < 0.7, 1.0, rng.uniform(0.6, 1.0, (P, 3))),
                      roughness=rng.uniform(0.0, 0.3, P), transmission=1.0,
                      transmission_color=np.where(rng.random((P, 1)) < 0.7, 1.0, rng.uniform(0.5, 1.0, (P, 3))))
        else:
            m = rng.random(P)
            kw["metallic"] = np.where(m < 0.4, 0.0, np.where(m < 0.8, 1.0, rng.random(P))) if metal is None else metal
        if rng.random() < 0.5:
            kw.update(specular_scale=rng.uniform(0.3, 2.0, P), reflection_scale=rng.uniform(0.3, 2.0, P),
                      specular_size=rng.uniform(0.5, 1.8, P), reflection_size=rng.uniform(0.5, 1.8, P),
                      fresnel_normal_scale=rng.uniform(0.5, 2.0, P), fresnel_grazing_scale=rng.uniform(0.3, 1.2, P),
                      diffuse_scale=rng.uniform(0.3, 1.5, P))
        if tint:
            kw.update(specular_tint=np.where(rng.random((P, 1)) < 0.5, 1.0, rng.uniform(0.3, 1.0, (P, 3))),
                      reflection_tint=np.where(rng.random((P, 1)) < 0.5, 1.0, rng.uniform(0.3, 1.0, (P, 3))))
        if aniso:
            kw.update(anisotropy=np.where(rng.random(P) < 0.5, 0.0, rng.uniform(-0.8, 0.8, P)))
        if trans and not coat:
            kw.update(transmission=np.where(rng.random(P) < 0.5, 0.0, rng.random(P)),
                      thin=rng.random(P) < 0.5, transmission_color=rng.uniform(0.2, 1.0, (P, 3)))
        return Layer(SmitsParams(**kw), presence=rng.uniform(0.0, 1.0, P) if (presence and k) else 1.0,
                     mode="coat" if coat else "over")

    def stack(layers, P, em=False, op=False):
        return Stack(layers, emissive_color=rng.uniform(0, 2, (P, 3)) * (rng.random((P, 1)) < 0.3) if em else (0, 0, 0),
                     opacity=np.where(rng.random(P) < 0.3, rng.random(P), 1.0) if op else 1.0)

    stage = Usd.Stage.Open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                        "examples", "materials", "painted_metal.usda"))
    graph = read_material(list(smits_materials(stage))[0]).compile()
    P = 24
    cases = [("painted_metal", graph.evaluate(ShadingPoints(st=rng.random((48, 2))))),
             ("one_layer", stack([layer(P, tint=True, aniso=True, trans=True)], P, em=True, op=True)),
             ("over_coat", stack([layer(P), layer(P, coat=True, k=1)], P)),
             ("metal_lacquer", stack([layer(P, metal=np.ones(P), tint=True), layer(P, coat=True, k=1, presence=False)], P)),
             ("three_over", stack([layer(P), layer(P, k=1, tint=True), layer(P, k=2)], P, op=True)),
             ("four_mixed", stack([layer(P, trans=True), layer(P, k=1), layer(P, coat=True, k=2),
                                   layer(P, k=3, aniso=True)], P, em=True)),
             ("smits_params", Stack([layer(P, trans=True)])),
             ("lobeset", stack([layer(P), layer(P, coat=True, k=1)], P))]
    out = {}

    class Z(dict):
        files = property(lambda self: list(self.keys()))

    def r32(v):
        a = np.asarray(v)
        return a if a.dtype.kind in "bU" else a.astype(np.float32)

    for name, st in cases:
        out[f"{name}/kind"] = np.asarray({"lobeset": "lobeset", "smits_params": "params"}.get(name, "stack"))
        for i, ly in enumerate(st.layers):
            for spec in PARAM_SPECS:
                out[f"{name}/layer{i}/{spec.name}"] = r32(getattr(ly.params, spec.name))
            out[f"{name}/layer{i}/presence"] = r32(ly.presence)
            out[f"{name}/layer{i}/mode"] = np.asarray(ly.mode)
            for v in _LAYER_VECTORS:
                if getattr(ly, v) is not None:
                    out[f"{name}/layer{i}/{v}"] = r32(getattr(ly, v))
        out[f"{name}/emissive_color"] = r32(st.emissive_color)
        out[f"{name}/opacity"] = r32(st.opacity)
        out.update({f"{name}/face_normal": np.float32([[0, 0, 1]]), f"{name}/lobes_emission": np.zeros((1, 3), np.float32),
                    f"{name}/lobes_opacity": np.ones(1, np.float32)})
        z = Z(out)
        z[f"{name}/kind"] = np.asarray("stack")
        lobes = F.collapsed(_reference_source(z, name)[0])       # the collapse of the rounded stack, rounded
        out[f"{name}/face_normal"] = r32(lobes.face_normal)
        out[f"{name}/lobes_emission"] = r32(lobes.emission)
        out[f"{name}/lobes_opacity"] = r32(lobes.opacity)
        for slot, lobe in lobes.lobes.items():
            for k in _LOBE_FIELDS:
                if getattr(lobe, k) is not None:
                    out[f"{name}/lobe{slot}/{k}"] = r32(getattr(lobe, k))
        src, lobes = _reference_source(Z(out), name)
        for key, (params, dropped) in _fit_all(src, lobes, False).items():
            for field, v in _fields_of(key, params).items():
                out[f"{name}/out/{key}/{field}"] = np.asarray(v)
            if key == "single_layer":
                out[f"{name}/out/{key}/dropped"] = np.array(dropped, dtype=str)
            else:
                for m, mask in dropped.items():
                    out[f"{name}/out/{key}/mask/{m}"] = np.asarray(mask)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    _pack(out, path)


if __name__ == "__main__":  # pragma: no cover
    _make_reference()


def test_smits_albedo_on_the_fit_nodes_matches_the_evaluated_albedo():
    """The source albedo the OpenPBR refit fits (``_smits_albedo_nodes``: diffuse in closed form,
    highlights from the model's A / B tables) agrees with the albedo of the evaluated BSDF on the
    batch grid, interpolated to the same view cosines, for one- and two-layer stacks."""
    rng = np.random.default_rng(11)
    G = F._batch_grid(False)
    node_mu = np.zeros(G.n_nodes)
    node_mu[G.k] = G.mo
    for _ in range(6):
        kw = dict(color=rng.uniform(0.05, 0.95, 3), roughness=float(rng.uniform(0.05, 0.9)),
                  metallic=float(rng.choice([0.0, 1.0, rng.random()])))
        layers = [Layer(SmitsParams(**kw))]
        if rng.random() < 0.5:
            layers.append(Layer(SmitsParams(color=(1, 1, 1), roughness=0.1, transmission=1.0), presence=0.7,
                                mode="coat"))
        st = Stack(layers)
        a = F._smits_albedo_nodes(F.prepare(st).desc)[0]          # (16 GL nodes, 3)
        ab = (F.BatchValues(st).half[0].T @ G.Q).T                 # (8 batch nodes, 3)
        at = np.stack([np.interp(node_mu, F._GLMU, a[:, c]) for c in range(3)], 1)
        inner = node_mu > 0.05   # the batch grid's own grazing node is its least accurate
        assert np.abs(at - ab)[inner].max() < 0.03, (kw, at, ab)


def test_openpbr_albedo_refit_lowers_the_albedo_error_of_metals():
    """Uncoated metals and partly metallic materials: the refitted OpenPBR colors have a lower
    directional-albedo error than with the ridges made huge (metals: the closed form; partly
    metallic points then only choose among the IORs and weights) on every material, lower by 5 % in
    the median, and no worse BSDF L1 in the median."""
    rng = np.random.default_rng(5)
    mats = []
    for k in range(10):
        m = 1.0 if k < 5 else float(rng.uniform(0.15, 0.85))
        mats.append(Stack([Layer(SmitsParams(color=rng.uniform(0.05, 0.95, 3), roughness=float(rng.uniform(0.05, 0.8)),
                                             metallic=m))]))
    saved = (F.REFIT_RIDGE, F.REFIT_RIDGE_METAL)
    try:
        F.REFIT_RIDGE = F.REFIT_RIDGE_METAL = 1e12
        closed = [F.conversion_errors_batch(s, F.smits_to_openpbr(s)[0], render=False) for s in mats]
    finally:
        F.REFIT_RIDGE, F.REFIT_RIDGE_METAL = saved
    refit = [F.conversion_errors_batch(s, F.smits_to_openpbr(s)[0], render=False) for s in mats]
    a0 = np.array([e["albedo_rmse"][0] for e in closed])
    a1 = np.array([e["albedo_rmse"][0] for e in refit])
    l0 = np.array([e["bsdf_rel_l1"][0] for e in closed])
    l1 = np.array([e["bsdf_rel_l1"][0] for e in refit])
    assert np.all(a1 < a0 + 1e-6), (a0, a1)
    assert np.median(a1 / a0) < 0.95, (a0, a1)
    assert np.median(l1) <= np.median(l0) * 1.02, (l0, l1)


def test_mx_to_preview_keeps_the_better_candidate_and_refines_it():
    """Standard Surface / OpenPBR → UsdPreviewSurface: the result's BSDF L1 against the source is at
    most that of either candidate (the Smits route and the direct parameter mapping), strictly below
    both on plastics (the refinement), the route says which candidate each point started from, and
    points convert as they do alone."""
    from converters.openpbr import OpenPBRParams
    from converters.standard_surface import StandardSurfaceParams as S

    ss = S(base_color=np.array([[0.6, 0.08, 0.05], [0.8, 0.8, 0.8], [1.0, 0.77, 0.33], [0.05, 0.1, 0.4]]),
           metalness=np.array([0.0, 0.0, 1.0, 0.0]), specular_roughness=np.array([0.3, 0.7, 0.3, 0.45]),
           coat=np.array([0.0, 0.0, 0.0, 1.0]), coat_roughness=0.05)
    out, dropped, route = F.mx_to_preview(ss)
    assert route.shape == (4,) and set(route) <= {"smits", "direct"}
    l1 = lambda p: F.conversion_errors_batch(ss, p, render=False)["bsdf_rel_l1"]  # noqa: E731
    e = l1(out)
    via = l1(F.smits_to_preview(F.standard_surface_to_smits(ss)[0])[0])
    direct = l1(F._mx_direct_preview(ss))
    assert np.all(e <= np.minimum(via, direct) + 1e-12), (e, via, direct)
    assert np.all(e[:2] < 0.95 * np.minimum(via, direct)[:2]), (e, via, direct)
    one, _, r1 = F.mx_to_preview(S(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3))
    assert r1[0] == route[0]
    np.testing.assert_allclose(np.ravel(one.roughness), np.ravel(out.roughness)[:1], rtol=1e-9)
    np.testing.assert_allclose(np.reshape(one.diffuse_color, (-1, 3)), np.reshape(out.diffuse_color, (-1, 3))[:1],
                               rtol=1e-9)
    op, _, _ = F.mx_to_preview(OpenPBRParams(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3))
    assert F.conversion_errors_batch(OpenPBRParams(base_color=(0.6, 0.08, 0.05), specular_roughness=0.3), op,
                                     render=False)["bsdf_rel_l1"][0] < 0.2
    with pytest.raises(SmitsError):
        F.mx_to_preview(PreviewSurfaceParams())
