"""Layering: presence and coat stacks collapsed to a fixed lobe budget (DESIGN §4)."""

import math

import numpy as np
import pytest

import usdsmits as us
from usdsmits import Layer, Stack
from usdsmits.model import layout as L
from usdsmits.model.layering import CAPACITY, lobe_energy, merge_lobes
from usdsmits.model.lobes import LobeSet

from lobe_quadrature import total_albedo

COPPER = us.SmitsParams(color=(0.955, 0.637, 0.538), roughness=0.1, metallic=1.0)
DUST = us.SmitsParams(color=(0.6, 0.55, 0.5), roughness=1.0)
LACQUER = us.SmitsParams(color=(1, 1, 1), roughness=0.0, transmission=1.0)
PAINT = us.SmitsParams(color=(0.7, 0.1, 0.1), roughness=0.6)


def _directions(seed, n, lower=False):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])
    if lower:
        v[::2, 2] *= -1
    return v


def _same_bsdf(a, b, rtol=1e-6):
    wo = _directions(1, 4000, lower=True)
    wi = _directions(2, 4000, lower=True)
    fa, pa = us.eval_pdf_bsdf(a, wo, wi)
    fb, pb = us.eval_pdf_bsdf(b, wo, wi)
    np.testing.assert_allclose(fa, fb, rtol=rtol, atol=1e-9)
    np.testing.assert_allclose(pa, pb, rtol=rtol, atol=1e-9)


@pytest.mark.parametrize("mode", ["over", "coat"])
def test_presence_zero_gives_the_layer_below_exactly(mode):
    stack = Stack([Layer(PAINT), Layer(COPPER, presence=0.0, mode=mode)])
    _same_bsdf(stack.collapse(dtype=np.float64), us.lobes_from_params(PAINT, dtype=np.float64))


def test_presence_one_over_gives_the_top_layer_exactly():
    stack = Stack([Layer(PAINT), Layer(COPPER, presence=1.0)])
    _same_bsdf(stack.collapse(dtype=np.float64), us.lobes_from_params(COPPER, dtype=np.float64))


def test_dust_over_copper_keeps_copper_reflection_and_dust_diffuse():
    lobes = Stack([Layer(COPPER), Layer(DUST, presence=0.5)]).collapse(dtype=np.float64)
    copper = us.lobes_from_params(COPPER, dtype=np.float64)
    dust = us.lobes_from_params(DUST, dtype=np.float64)
    diffuse = lobes.lobes[L.DIFFUSE]
    expected = 0.5 * dust.lobes[L.DIFFUSE].cpar + 0.5 * copper.lobes[L.DIFFUSE].cpar
    np.testing.assert_allclose(diffuse.cpar, expected, rtol=1e-12)
    refl = lobes.lobes[L.REFLECTION[0]]
    np.testing.assert_allclose(refl.p_t, copper.lobes[L.REFLECTION[0]].p_t, rtol=1e-12)  # keeps its cone
    np.testing.assert_allclose(refl.cperp, 0.5 * copper.lobes[L.REFLECTION[0]].cperp, rtol=1e-12)
    assert not any(k in lobes.lobes for k in L.SPECULAR)  # no broad specular that neither layer has


def test_lacquer_coat_over_bumped_copper():
    bump = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])
    stack = Stack([Layer(COPPER, normal=bump), Layer(LACQUER, mode="coat", normal=(0, 0, 1))])
    lobes = stack.collapse(dtype=np.float64)
    copper = us.lobes_from_params(COPPER, normal=bump, dtype=np.float64).lobes[L.REFLECTION[0]]
    sharp, tinted = (lobes.lobes[k] for k in L.REFLECTION)
    # the lacquer's own reflection: white, sharp, the lacquer's normal
    np.testing.assert_allclose(sharp.cperp[0], [0.05] * 3, rtol=1e-9)
    np.testing.assert_allclose(sharp.normal[0], [0, 0, 1], atol=1e-12)
    assert us.model.constants.exponent_to_cone(sharp.p_t[0]) == pytest.approx(0.5, rel=1e-6)
    # the copper's: tinted, at least as wide as before, the copper's normal
    ratio = tinted.cperp[0] / tinted.cperp[0].max()
    np.testing.assert_allclose(ratio, np.array([0.955, 0.637, 0.538]) / 0.955, rtol=1e-9)
    assert tinted.p_t[0] <= copper.p_t[0] and tinted.p_b[0] <= copper.p_b[0]
    np.testing.assert_allclose(tinted.normal[0], bump, atol=1e-12)
    # a rough white coat partly covering adds diffuse colored by the layers beneath
    matte = us.SmitsParams(color=(1, 1, 1), roughness=0.9, transmission=0.6)
    sprayed = Stack(list(stack.layers) + [Layer(matte, mode="coat", presence=0.5)]).collapse(dtype=np.float64)
    d = sprayed.lobes[L.DIFFUSE]
    base_d = lobes.lobes.get(L.DIFFUSE)
    added = d.cperp * (20 / 21) ** 2 + d.cpar - (0 if base_d is None else 0.5 * (base_d.cperp * (20 / 21) ** 2 + base_d.cpar))
    assert added[0].max() > 0.05
    matte_alone = Stack([Layer(us.SmitsParams(color=(0.0, 0.0, 0.0), roughness=0.9)),
                         Layer(matte, mode="coat", presence=0.5)]).collapse(dtype=np.float64)
    m = matte_alone.lobes[L.DIFFUSE]
    tinted_share = added[0] - (m.cperp * (20 / 21) ** 2 + m.cpar)[0]
    assert tinted_share[0] > tinted_share[2] * 1.3  # copper-colored light from beneath


def test_partial_lacquer_over_bumped_copper_keeps_each_normal():
    """A lacquer covering 0.7 of a bumped copper: three sharp reflections for two slots (the
    lacquer's, the copper's through it, the bare copper's). The bare and the coated copper, of
    one normal, merge; the lacquer's own reflection keeps the lacquer's normal and its cone
    (it used to be blended with the bare copper's, slot by slot, onto a normal in between)."""
    bump = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])
    stack = Stack([Layer(COPPER, normal=bump), Layer(LACQUER, mode="coat", normal=(0, 0, 1), presence=0.7)])
    lobes = stack.collapse(dtype=np.float64)
    refl = [lobes.lobes[k] for k in L.REFLECTION]
    own = [r for r in refl if np.allclose(r.normal[0], [0, 0, 1], atol=1e-12)]
    copper = [r for r in refl if np.allclose(r.normal[0], bump, atol=1e-12)]
    assert len(own) == 1 and len(copper) == 1
    np.testing.assert_allclose(own[0].cperp[0], [0.7 * 0.05] * 3, rtol=1e-9)
    assert us.model.constants.exponent_to_cone(own[0].p_t[0]) == pytest.approx(0.5, rel=1e-6)
    ratio = copper[0].cperp[0] / copper[0].cperp[0].max()
    np.testing.assert_allclose(ratio, np.array([0.955, 0.637, 0.538]) / 0.955, rtol=1e-6)


def _random_stack(rng, n_layers):
    layers = []
    for i in range(n_layers):
        params = us.SmitsParams(color=rng.uniform(0, 1, 3), roughness=rng.uniform(), metallic=rng.choice([0, rng.uniform(), 1]),
                                transmission=rng.choice([0, rng.uniform(), 1]), thin=bool(rng.integers(2)),
                                anisotropy=0.0)
        layers.append(Layer(params, presence=1.0 if i == 0 else rng.uniform(), mode=rng.choice(["over", "coat"])))
    return Stack(layers)


@pytest.mark.parametrize("seed", range(12))
def test_furnace_random_stacks_of_up_to_eight_layers(seed):
    rng = np.random.default_rng(seed)
    stack = _random_stack(rng, 1 + seed % 8)
    lobes = stack.collapse(dtype=np.float64)
    _assert_capacity(lobes)
    for deg in (0.0, 40.0, 75.0, 87.0):
        th = math.radians(deg)
        wo = np.array([math.sin(th), 0.0, math.cos(th)])
        refl, trans = total_albedo(lobes, wo, n_a=120, n_b=120)
        assert np.all(refl + trans <= 1.0 + 1e-3), (deg, refl + trans)
        refl, trans = total_albedo(lobes, -wo, n_a=120, n_b=120)
        assert np.all(refl + trans <= 1.0 + 1e-3), ("back", deg, refl + trans)


@pytest.mark.parametrize("base", ["white mirror", "white diffuse"])
def test_furnace_white_under_coats_at_grazing_views(base):
    """The brightest bases under clear coats of every roughness, whole or half present: the
    coat's grazing reflection and what passes through it must not add up past 1 by more than
    4e-3 (a rough coat over a white mirror reached 1.09 at 85° when the through-coat diffuse
    ignored the coat's Fresnel; what is left, ≤ 1.0033 on a white diffuse under a coat of
    roughness 0.25 at 75°, is the view-independent folding of the through-coat diffuse,
    documented in docs/layering-accuracy.md). Random stacks keep 1e-3 (test above)."""
    below = (us.SmitsParams(color=(1, 1, 1), roughness=0.05, metallic=1.0) if base == "white mirror"
             else us.SmitsParams(color=(1, 1, 1), roughness=1.0))
    for roughness in (0.0, 0.25, 0.5, 1.0):
        for presence in (1.0, 0.5):
            coat = us.SmitsParams(color=(1, 1, 1), roughness=roughness, transmission=1.0)
            lobes = Stack([Layer(below), Layer(coat, mode="coat", presence=presence)]).collapse(dtype=np.float64)
            for deg in (0.0, 45.0, 75.0, 85.0, 87.0):
                th = math.radians(deg)
                wo = np.array([math.sin(th), 0.0, math.cos(th)])
                refl, trans = total_albedo(lobes, wo, n_a=120, n_b=120)
                assert np.all(refl + trans <= 1.0 + 4e-3), (roughness, presence, deg, refl + trans)


def test_merge_keeps_total_energy():
    a = us.lobes_from_params(COPPER, dtype=np.float64).lobes[L.REFLECTION[0]]
    b = us.lobes_from_params(PAINT.replace(roughness=0.2), dtype=np.float64).lobes[L.REFLECTION[0]]
    for cat in ("R",):
        merged = merge_lobes(a, b, cat, 1)
        assert lobe_energy(merged, cat)[0] == pytest.approx(lobe_energy(a, cat)[0] + lobe_energy(b, cat)[0], rel=1e-6)
        ca, cb, cm = (us.model.constants.exponent_to_cone(x.p_t[0]) for x in (a, b, merged))
        assert min(ca, cb) <= cm <= max(ca, cb)


def _assert_capacity(lobes):
    from usdsmits.model.layering import _SLOTS
    for face in (0, L.SLOTS_PER_FACE):
        for cat, slots in _SLOTS.items():
            used = [k for k in lobes.lobes if k - face in slots]
            assert len(used) <= CAPACITY[cat]


def test_capacity_is_fixed_whatever_the_number_of_layers():
    rng = np.random.default_rng(5)
    counts = []
    for n in (1, 2, 4, 8, 16):
        lobes = _random_stack(rng, n).collapse()
        _assert_capacity(lobes)
        counts.append(len(lobes.lobes))
    assert max(counts) <= 2 * sum(CAPACITY.values())


def test_per_point_presence_mask():
    mask = np.array([0.0, 0.25, 1.0])
    stack = Stack([Layer(PAINT), Layer(COPPER, presence=mask)])
    lobes = stack.collapse(dtype=np.float64)
    assert lobes.n_points == 3
    wo = np.tile([0.0, 0.5, 0.866], (3, 1))
    wi = np.tile([0.0, -0.5, 0.866], (3, 1))
    f = us.eval_bsdf(lobes, wo, wi)
    paint = us.eval_bsdf(us.lobes_from_params(PAINT, dtype=np.float64), wo[:1], wi[:1])
    copper = us.eval_bsdf(us.lobes_from_params(COPPER, dtype=np.float64), wo[:1], wi[:1])
    np.testing.assert_allclose(f[0], paint[0], rtol=1e-9)
    np.testing.assert_allclose(f[2], copper[0], rtol=1e-9)


def test_stack_carries_emission_and_opacity():
    lobes = Stack([Layer(PAINT)], emissive_color=(1.0, 0.5, 0.0), opacity=0.5).collapse()
    np.testing.assert_allclose(lobes.emission[0], [1.0, 0.5, 0.0])
    np.testing.assert_allclose(lobes.opacity, [0.5])


def test_bad_layers_raise():
    with pytest.raises(us.SmitsError, match="mode"):
        Layer(PAINT, mode="multiply")
    with pytest.raises(us.SmitsError, match="presence"):
        Layer(PAINT, presence=1.5)
    with pytest.raises(us.SmitsError, match="presence"):
        Layer(PAINT, presence=float("nan"))
    with pytest.raises(us.SmitsError, match="layers"):
        Stack([])
    with pytest.warns(UserWarning, match="bottom layer"):
        Stack([Layer(PAINT, presence=0.5)])


# --- against the random-walk reference ---------------------------------------------

from usdsmits.model.reference import compare  # noqa: E402
from usdsmits.model.stacks import ACCURACY_STACKS  # noqa: E402

# Documented in docs/layering-accuracy.md: energy within 10% at these views; peaks
# within 1.5° and binned L1 below 0.4 except where a bumped lobe sits under a
# refracting coat (the collapse keeps the lobe's own normal, DESIGN §4); peaks are
# only defined for stacks with a sharp reflection lobe.
ENERGY_TOLERANCE = 0.10
PEAK_TOLERANCE_DEG = 1.5
L1_TOLERANCE = 0.4
BUMPED_UNDER_COAT = {"matte spray (0.5) over lacquered bumped copper", "amber lacquer (0.7) over bumped steel"}
# A bright white diffuse under a clear coat outweighs the coat's narrow reflection inside the
# peak search's 5° window at the pole (where 32 equal-area bins meet): both the reference's and
# the analytic peak land a few degrees off the normal. These stacks measure energy.
PEAK_UNDEFINED = {"lacquer over white paint", "rough lacquer over white paint"}


@pytest.mark.parametrize("name", sorted(ACCURACY_STACKS))
def test_collapse_agrees_with_random_walk_reference(name):
    stack = ACCURACY_STACKS[name]
    for deg in (0.0, 45.0):
        th = math.radians(deg)
        wo = np.array([math.sin(th), 0.0, math.cos(th)])
        r = compare(stack, wo, paths=150_000, seed=3, bins=(16, 32))
        assert abs(r["energy_error"]) <= ENERGY_TOLERANCE, (deg, r["energy_error"])
        sharp = any(k in stack.collapse().lobes for k in L.REFLECTION)  # broad-only stacks have no defined peak
        if name not in BUMPED_UNDER_COAT:
            if sharp and name not in PEAK_UNDEFINED:
                assert r["peak_error_deg"] <= PEAK_TOLERANCE_DEG, (deg, r["peak_error_deg"])
            assert r["l1"] <= L1_TOLERANCE, (deg, r["l1"])


# --- the compiled per-point collapse -------------------------------------------------

def _varying_stack(rng, n_layers, P):
    """Per-point parameters, presence masks with exact 0s and 1s, bumped normals on some layers."""
    layers = []
    for i in range(n_layers):
        params = us.SmitsParams(color=rng.uniform(0, 1, (P, 3)), roughness=rng.uniform(0, 1, P),
                                metallic=rng.choice([0.0, 1.0, float(rng.uniform())]),
                                transmission=rng.choice([0.0, 1.0, float(rng.uniform())]), thin=bool(rng.integers(2)),
                                anisotropy=rng.uniform(-1, 1, P) if i % 3 == 1 else 0.0,
                                anisotropy_rotation=rng.uniform(0, 1, P) if i % 3 == 1 else 0.0)
        u = rng.uniform(size=P)
        presence = np.where(u < 0.3, 0.0, np.where(u > 0.7, 1.0, rng.uniform(size=P)))
        normal = None
        if i % 2:
            normal = rng.normal(scale=0.2, size=(P, 3))
            normal[:, 2] = 1.0
        layers.append(Layer(params, presence=1.0 if i == 0 else presence, mode=rng.choice(["over", "coat"]),
                            normal=normal))
    return Stack(layers)


def _point(stack, i):
    """The stack at point i alone (every per-point input taken at i)."""
    def pick(v, color=False):
        v = np.asarray(v)
        return v[i] if (v.ndim == 2 or (v.ndim == 1 and not color)) and v.shape[0] > 1 else v
    layers = []
    for layer in stack.layers:
        values = {name: pick(getattr(layer.params, name), name in ("color", "specular_tint", "reflection_tint",
                                                                   "transmission_color"))
                  for name in us.SmitsParams.field_names()}
        layers.append(Layer(us.SmitsParams(**values), presence=pick(layer.presence), mode=layer.mode,
                            normal=None if layer.normal is None else pick(layer.normal)))
    return Stack(layers)


@pytest.mark.parametrize("stack_normal", [True, False])
@pytest.mark.parametrize("seed", range(6))
def test_collapse_is_pointwise(seed, stack_normal):
    """A point's collapsed lobes depend only on that point: collapsing points one at a time gives
    the lobes of collapsing them together (slots a point has no lobe in are black there). Without
    a stack normal, layers without their own normals share one frame input for all points while
    their rotation varies."""
    rng = np.random.default_rng(100 + seed)
    P = 9
    stack = _varying_stack(rng, 2 + seed, P)
    normal = rng.normal(scale=0.3, size=(P, 3)) + [0, 0, 1]
    if not stack_normal:
        normal = np.array([0.0, 0.0, 1.0])
    together = stack.collapse(normal=normal, dtype=np.float64)
    wo = _directions(3, P, lower=True)
    wi = _directions(4, P, lower=True)
    f_together = us.eval_bsdf(together, wo, wi)
    for i in range(P):
        alone = _point(stack, i).collapse(normal=normal if normal.ndim == 1 else normal[i], dtype=np.float64)
        for s in range(L.N_SLOTS):
            if alone.slot_row[s] >= 0:
                assert together.slot_row[s] >= 0
                ra, rt = alone.slot_row[s], together.slot_row[s]
                np.testing.assert_array_equal(together.F[rt:rt + L.FIELDS_PER_SLOT, i],
                                              alone.F[ra:ra + L.FIELDS_PER_SLOT, 0])
                fa, ft = alone.slot_frame[s], together.slot_frame[s]
                np.testing.assert_array_equal(together.F[ft:ft + L.FRAME_ROWS, i], alone.F[fa:fa + L.FRAME_ROWS, 0])
            elif together.slot_row[s] >= 0:
                rt = together.slot_row[s]
                assert not np.any(together.F[rt:rt + 6, i])  # black here
        np.testing.assert_allclose(f_together[i], us.eval_bsdf(alone, wo[i], wi[i])[0], rtol=1e-9, atol=1e-12)


def test_absent_layer_at_a_point_is_the_stack_without_it():
    """Where a layer's presence is 0 the collapse is that of the stack without the layer."""
    rng = np.random.default_rng(7)
    P = 12
    stack = _varying_stack(rng, 5, P)
    mask = np.arange(P) % 3 == 0
    k = 2
    layers = list(stack.layers)
    layers[k] = Layer(layers[k].params, presence=np.where(mask, 0.0, layers[k].presence), mode=layers[k].mode,
                      normal=layers[k].normal)
    with_layer = Stack(layers).collapse(dtype=np.float64)
    without = Stack(layers[:k] + layers[k + 1:]).collapse(dtype=np.float64)
    wo = _directions(5, P, lower=True)
    wi = _directions(6, P, lower=True)
    np.testing.assert_array_equal(us.eval_bsdf(with_layer, wo, wi)[mask], us.eval_bsdf(without, wo, wi)[mask])


def test_shared_input_arrays_and_copies_collapse_alike():
    """Layers that share the stack's normal and tangent arrays (as the material evaluator
    gives them) collapse as if each had its own copy."""
    rng = np.random.default_rng(3)
    P = 20
    n = rng.normal(scale=0.3, size=(P, 3)) + [0, 0, 1]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = np.cross(n, [0.0, 1.0, 0.0])
    params = [PAINT.replace(color=rng.uniform(0, 1, (P, 3))), COPPER, LACQUER]

    def stack(shared):
        return Stack([Layer(p, presence=1.0 if i == 0 else 0.5, mode="coat" if i == 2 else "over",
                            normal=n if shared else n.copy(), tangent=t if shared else t.copy(),
                            diffuse_normal=n if shared else n.copy())
                      for i, p in enumerate(params)])
    a = stack(True).collapse(normal=n, tangent=t, dtype=np.float64)
    b = stack(False).collapse(normal=n.copy(), tangent=t.copy(), dtype=np.float64)
    np.testing.assert_array_equal(a.F, b.F)
    np.testing.assert_array_equal(a.slot_row, b.slot_row)


def test_lobe_objects_and_dtypes_of_a_collapse():
    """``.lobes`` holds float64 Lobe objects whatever the kernels' dtype; astype repacks."""
    stack = ACCURACY_STACKS["matte spray (0.5) over lacquered bumped copper"]
    f32 = stack.collapse()
    f64 = stack.collapse(dtype=np.float64)
    assert f32.F.dtype == np.float32 and f64.F.dtype == np.float64
    assert sorted(f32.lobes) == sorted(f64.lobes) == [s for s in range(L.N_SLOTS) if f64.slot_row[s] >= 0]
    for s, lobe in f64.lobes.items():
        other = f32.lobes[s]
        for name in ("cperp", "cpar", "normal", "tangent", "p_t", "p_b", "eta", "fresnel_p"):
            x, y = getattr(lobe, name), getattr(other, name)
            assert (x is None) == (y is None), (s, name)
            if x is not None:
                assert np.asarray(x).dtype == np.float64
                np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(f32.astype(np.float64).F, f64.F)
    _same_bsdf(LobeSet(f64.lobes, f64.face_normal, dtype=np.float64), f64, rtol=1e-12)


def test_collapse_reports_bad_vectors():
    with pytest.raises(us.SmitsError, match="^normal: zero-length vector"):
        Stack([Layer(PAINT)]).collapse(normal=(0.0, 0.0, 0.0))
    with pytest.raises(us.SmitsError, match=r"^layers\[1\]\.tangent: NaN or infinite"):
        Stack([Layer(PAINT), Layer(COPPER, tangent=(np.nan, 0.0, 0.0))]).collapse()
    with pytest.raises(us.SmitsError, match=r"layers\[0\]\.normal: expected \(3,\) or \(N, 3\)"):
        Stack([Layer(PAINT, normal=(0.0, 1.0))]).collapse()
    with pytest.raises(us.SmitsError, match="do not broadcast"):
        Stack([Layer(PAINT.replace(roughness=np.zeros(3))), Layer(COPPER, presence=np.zeros(4))]).collapse()
