"""The chunked eval kernel's grouped path for lobe sets shared by a batch (kernels._frame_pass,
_norm_lookup, _highlight_group) against the general paths it replaces: the per-slot vectorized
loop (a lobe set with its fields per point) and the per-point scalar loop; and the float32 fused path
(kernels.fused_plan, eval_fused32) against double precision."""

import dataclasses
import math

import numpy as np
import pytest

import usdsmits as us
from usdsmits import Layer, Stack
from usdsmits.model import kernels
from usdsmits.model.lobes import LobeSet

COPPER = us.SmitsParams(color=(0.955, 0.637, 0.538), roughness=0.1, metallic=1.0)
LACQUER = us.SmitsParams(color=(1, 1, 1), roughness=0.0, transmission=1.0)
PAINT = us.SmitsParams(color=(0.7, 0.1, 0.1), roughness=0.6)


def _eight_layers():
    """The collapsed 8-layer stack of bench/layering_cost.py (2 specular + 2 reflection lobes)."""
    rng = np.random.default_rng(0)
    layers = [Layer(us.SmitsParams(color=(0.9, 0.6, 0.5), roughness=0.2, metallic=1.0))]
    for k in range(1, 8):
        mode = "coat" if k % 2 else "over"
        params = us.SmitsParams(color=rng.uniform(0.2, 0.9, 3), roughness=float(rng.uniform(0.0, 0.9)),
                                transmission=1.0 if mode == "coat" else 0.0)
        layers.append(Layer(params, presence=float(rng.uniform(0.2, 0.9)), mode=mode))
    return Stack(layers).collapse()


CASES = {
    "one_layer": lambda: us.lobes_from_params(us.SmitsParams(color=(0.9, 0.6, 0.5), roughness=0.2, metallic=1.0)),
    "mirror_metal": lambda: us.lobes_from_params(us.SmitsParams(color=(0.9, 0.6, 0.5), roughness=0.0,
                                                                metallic=1.0)),
    "glass": lambda: us.lobes_from_params(us.SmitsParams(roughness=0.3, transmission=1.0)),
    "eight_layers": _eight_layers,
    # highlights with two frames (a bumped metal under a smooth lacquer): one group per frame
    "bumped_coat": lambda: Stack([Layer(COPPER, normal=(0.3, -0.2, 1.0)), Layer(LACQUER, mode="coat")]).collapse(),
    # frames A, B, A in slot order: three groups, evaluated in slot order
    "frames_interleaved": lambda: Stack([Layer(COPPER), Layer(PAINT, presence=0.5),
                                         Layer(LACQUER, mode="coat", normal=(0.1, 0.2, 1.0))]).collapse(),
    # an anisotropic highlight between isotropic ones goes through the general path
    "anisotropic_between": lambda: _with_anisotropic_specular1(_eight_layers()),
}


def _with_anisotropic_specular1(lobes):
    d = dict(lobes.lobes)
    s = d[2]
    d[2] = dataclasses.replace(s, p_t=np.asarray(s.p_t) * 2.0, p_b=np.asarray(s.p_b) * 0.5)
    return LobeSet(d, lobes.face_normal, dtype=lobes.dtype)


def _tiled(lobes, n):
    """The same lobe set with its fields repeated over n points (the per-point, per-slot path)."""
    def rep(a):
        return None if a is None else np.repeat(np.atleast_1d(np.asarray(a, np.float64))[:1], n, axis=0)
    d = {k: dataclasses.replace(l, **{f.name: rep(getattr(l, f.name)) for f in dataclasses.fields(l)})
         for k, l in lobes.lobes.items()}
    return LobeSet(d, np.repeat(lobes.face_normal[:1], n, axis=0), dtype=lobes.dtype)


def _directions(seed, n):
    """Unit vectors over the whole sphere (both faces, wi on either side)."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _kernel(fn, lobes, wo, wi, want_pdf=True):
    dt = lobes.dtype
    soa = [np.ascontiguousarray(a, dtype=dt) for a in (*wo.T, *wi.T)]
    out = np.empty((4, wo.shape[0]), dt)
    fn(*lobes.kernel_args(), *soa, out[0], out[1], out[2], out[3], want_pdf)
    return out


N = 3001  # not a multiple of the chunk: the padded tail goes through the same path


# The per-point path takes h·n in float32 when the normal is a float32 field (sharp lobes around a
# bumped normal: up to 2.5e-4 relative, before and after the grouped path came); the shared path in
# double. Elsewhere the two agree to float32 round-off.
F32_RTOL = {"bumped_coat": 5e-4}


# The lobe sets a float32 eval takes through the fused path (one frame of isotropic highlights a
# face, no transmission); the others go through the grouped and per-slot paths.
FUSED = {"one_layer", "mirror_metal", "eight_layers"}
# The fused path against double precision: float32 parameters and directions, float32 arithmetic
# (≤ 8e-6 measured on these cases; the per-point float32 path is off by up to 6e-3 on the mirror,
# where it takes 1 − (h·n)² in float32).
FUSED_RTOL = 2e-5


@pytest.mark.parametrize("name", sorted(CASES))
def test_fused_path_takes_the_shared_float32_lobe_sets_it_can_hold(name):
    lobes = CASES[name]()
    F, slot_row, slot_frame, norm_tab, _, _ = lobes.kernel_args()
    assert (kernels.fused_plan(F, slot_row, slot_frame, norm_tab)[0] >= 0) == (name in FUSED)
    # never a lobe set per point
    F, slot_row, slot_frame, norm_tab, _, _ = _tiled(lobes, 4).kernel_args()
    assert F.shape[1] == 4


def _near_mirror(wo, seed):
    """Directions around the mirror of ``wo`` about +z, at angles from 1e-4 to 0.3 rad (inside the cones of
    the sharp lobes, where random directions never go)."""
    rng = np.random.default_rng(seed)
    r = wo * np.array([-1.0, -1.0, 1.0])
    v = r + 10.0 ** rng.uniform(-4.0, -0.5, (len(wo), 1)) * rng.normal(size=wo.shape)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("name", sorted(FUSED))
def test_fused_float32_path_agrees_with_double(name):
    lobes = CASES[name]()
    wo = _directions(7, N)
    wi = _directions(8, N)
    wi[::2] = _near_mirror(wo[::2], 9)
    wo = wo.astype(np.float32)
    wi = wi.astype(np.float32)
    fused = _kernel(kernels.eval_pdf_chunked, lobes.astype(np.float32), wo, wi)
    double = _kernel(kernels.eval_pdf_points, lobes.astype(np.float64), wo.astype(np.float64),
                     wi.astype(np.float64))
    scale = np.abs(double[:3]).max()
    assert scale > 0 and np.count_nonzero(fused[0]) > N // 4  # the lobes are reached
    np.testing.assert_allclose(fused[:3], double[:3], rtol=FUSED_RTOL, atol=1e-7 * scale)
    np.testing.assert_allclose(fused[3], double[3], rtol=FUSED_RTOL, atol=1e-7 * double[3].max())
    # eval without the pdf gives the same values
    np.testing.assert_array_equal(_kernel(kernels.eval_pdf_chunked, lobes.astype(np.float32), wo, wi,
                                          want_pdf=False)[:3], fused[:3])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", sorted(CASES))
def test_grouped_highlights_match_the_per_slot_path(name, dtype):
    rtol = F32_RTOL.get(name, 1e-6) if dtype == np.float32 else 1e-12
    shared = CASES[name]().astype(dtype)
    assert shared.n_points == 1
    wo = _directions(1, N)
    wi = _directions(2, N)
    fast = _kernel(kernels.eval_pdf_chunked, shared, wo, wi)
    general = _kernel(kernels.eval_pdf_chunked, _tiled(shared, N), wo, wi)
    scale = np.abs(general[:3]).max()
    assert scale > 0
    if dtype == np.float32 and name in FUSED:
        # values from the fused path (more accurate than the per-slot float32 path: the test above);
        # the pdf from the grouped path
        double = _kernel(kernels.eval_pdf_points, shared.astype(np.float64), wo, wi)
        # (values below 1e-25 are floors: the double paths clamp exp at e⁻⁸⁷, the fused one flushes to 0)
        for rows in (slice(0, 3), 3):
            err_fast = np.abs(fast[rows] - double[rows]).max()
            err_general = np.abs(general[rows] - double[rows]).max()
            assert err_fast <= err_general + 1e-7 * np.abs(double[rows]).max() + 1e-25
        return
    np.testing.assert_allclose(fast[:3], general[:3], rtol=rtol, atol=rtol * 1e-3 * scale)
    np.testing.assert_allclose(fast[3], general[3], rtol=rtol, atol=rtol * 1e-3 * np.abs(general[3]).max())
    # eval without the pdf gives the same values
    np.testing.assert_array_equal(_kernel(kernels.eval_pdf_chunked, shared, wo, wi, want_pdf=False)[:3], fast[:3])


@pytest.mark.parametrize("name", sorted(CASES))
def test_grouped_highlights_match_the_scalar_path_in_double(name):
    shared = CASES[name]().astype(np.float64)
    wo = _directions(3, N)
    wi = _directions(4, N)
    fast = _kernel(kernels.eval_pdf_chunked, shared, wo, wi)
    scalar = _kernel(kernels.eval_pdf_points, shared, wo, wi)
    scale = np.abs(scalar[:3]).max()
    np.testing.assert_allclose(fast[:3], scalar[:3], rtol=1e-10, atol=1e-13 * scale)


@pytest.mark.parametrize("name", ["eight_layers", "frames_interleaved"])
def test_grouped_result_of_a_point_does_not_depend_on_the_batch(name):
    lobes = CASES[name]()
    wo = _directions(5, 2500)
    wi = _directions(6, 2500)
    whole = us.eval_bsdf(lobes, wo, wi)
    for lo, hi in ((0, 7), (1000, 2100), (2047, 2500)):
        np.testing.assert_array_equal(us.eval_bsdf(lobes, wo[lo:hi], wi[lo:hi]), whole[lo:hi])


def test_exp2_nonpos_accuracy_and_clamp():
    import numba

    @numba.njit
    def run(t):
        out = np.empty_like(t)
        for k in range(t.size):
            out[k] = kernels._exp2_nonpos(t[k])
        return out

    t = -np.concatenate([np.linspace(0.0, 87.0 * math.log2(math.e), 200001), [0.0, 1e-300, 0.5, 1.5]])
    rel = np.abs(run(t) / np.exp2(t) - 1.0)
    assert rel.max() < 3e-9
    floor = run(np.array([-87.0 * math.log2(math.e), -200.0, -1e30]))
    np.testing.assert_allclose(floor, math.exp(-87.0), rtol=3e-9)


def test_exp_neg_power_of_two_is_exact():
    import numba

    @numba.njit
    def pow2(n):
        out = np.empty_like(n)
        for k in range(n.size):
            out[k] = kernels._pow2(n[k])
        return out

    n = np.arange(-126.0, 1.0)
    np.testing.assert_array_equal(pow2(n), 2.0 ** n)
    x = -np.linspace(0.0, 87.0, 100001)
    assert np.max(np.abs(np.array([kernels.exp_neg(v) for v in x[::97]]) / np.exp(x[::97]) - 1.0)) < 1e-8


@pytest.mark.parametrize("name", sorted(CASES))
def test_one_pass_sampler_gives_the_directions_of_the_four_pass_sampler(name):
    """sample_directions takes one pass a chunk for the lobe sets of the fused path (kernels._sample_fused):
    the same directions and lobe ids, bit for bit, as the four passes (kernels._sample_chunked), on both
    faces and through the padded tail."""
    lobes = CASES[name]().astype(np.float32)
    n = 2 * kernels.SAMPLE_CHUNK + 37
    wo = _directions(11, n).astype(np.float32)
    u = np.random.default_rng(12).random((n, 3)).astype(np.float32)
    ins = [np.ascontiguousarray(a) for a in (*wo.T, *u.T)]
    got = [np.zeros(n, np.float32) for _ in range(3)] + [np.zeros(n, np.int32)]
    want = [np.zeros(n, np.float32) for _ in range(3)] + [np.zeros(n, np.int32)]
    args = lobes.kernel_args()
    kernels.sample_directions(*args, *ins, *got)
    F, slot_row, slot_frame, _, fresnel_tab, _ = args
    kernels._sample_chunked(F, slot_row, slot_frame, fresnel_tab, *ins, *want, 0, kernels.SAMPLE_CHUNK)
    full = (n // kernels.SAMPLE_CHUNK) * kernels.SAMPLE_CHUNK
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a[:full], b[:full])
    assert np.count_nonzero(got[3] >= 0) > n // 2 and np.all(np.isfinite(got[0]))
    # the tail: a point's direction does not depend on where the batch ends
    part = [np.zeros(n - full, np.float32) for _ in range(3)] + [np.zeros(n - full, np.int32)]
    kernels.sample_directions(*args, *[a[full:] for a in ins], *part)
    for a, b in zip(got, part):
        np.testing.assert_array_equal(a[full:], b)


SHARED_FUSED = {
    **{name: CASES[name] for name in sorted(FUSED)},
    "smooth_plastic": lambda: us.lobes_from_params(us.SmitsParams(color=(0.2, 0.5, 0.9), roughness=0.05)),
    "rough_paint": lambda: us.lobes_from_params(PAINT.replace(roughness=1.0)),
    "bench_material": lambda: us.lobes_from_params(us.SmitsParams(color=(0.95, 0.64, 0.54), roughness=0.3,
                                                                  metallic=0.7)),
}


@pytest.mark.parametrize("name", sorted(SHARED_FUSED))
def test_float32_sampler_follows_the_double_sampler_and_weighs_by_eval_over_pdf(name):
    """sample_points takes one float32 pass a chunk for the lobe sets of the fused path
    (kernels.sample_fused32): the lobe ids of the double one-pass sampler (sample_directions) but where
    float32 weights move a choice's boundary, directions within a few float32 ulps of its, and value and
    pdf those of eval_pdf_chunked at the sampled directions, on both faces and through the padded tail."""
    lobes = SHARED_FUSED[name]().astype(np.float32)
    args = lobes.kernel_args()
    assert kernels.fused_takes(*args[:3])
    n = 3 * kernels.CHUNK + 37
    wo = _directions(13, n).astype(np.float32)
    u = np.random.default_rng(14).random((n, 3)).astype(np.float32)
    ins = [np.ascontiguousarray(a) for a in (*wo.T, *u.T)]
    got = [np.zeros(n, np.float32) for _ in range(7)] + [np.zeros(n, np.int32)]
    kernels.sample_points(*args, *ins, *got)
    ref = [np.zeros(n, np.float32) for _ in range(3)] + [np.zeros(n, np.int32)]
    kernels.sample_directions(*args, *ins, *ref)
    same = got[7] == ref[3]
    assert same.mean() > 0.999 and np.count_nonzero(got[7] >= 0) > n // 2
    for k in range(3):
        np.testing.assert_allclose(got[k][same], ref[k][same], rtol=0, atol=1e-6)
    f = np.empty((4, n), np.float32)
    kernels.eval_pdf_chunked(*args, *ins[:3], *got[:3], *f, True)
    ok = got[6] > 0
    assert ok.mean() > 0.5
    np.testing.assert_allclose(got[6][ok], f[3][ok], rtol=1e-6)
    for k in range(3):
        np.testing.assert_allclose(got[3 + k][ok], f[k][ok] / f[3][ok], rtol=1e-6, atol=1e-30)
    assert np.all(got[3][~ok] == 0) and np.all(got[6][~ok] == 0)
    # the tail: a point's sample does not depend on where the batch ends
    full = (n // kernels.CHUNK) * kernels.CHUNK
    part = [np.zeros(n - full, np.float32) for _ in range(7)] + [np.zeros(n - full, np.int32)]
    kernels.sample_points(*args, *[a[full:] for a in ins], *part)
    for a, b in zip(got, part):
        np.testing.assert_array_equal(a[full:], b)


def test_float32_sin_cos_and_log():
    import numba

    @numba.njit
    def run(u, x):
        c = np.empty_like(u)
        s = np.empty_like(u)
        g = np.empty_like(x)
        for k in range(u.size):
            c[k], s[k] = kernels.sincos_turns32(u[k])
        for k in range(x.size):
            g[k] = kernels.log32(x[k])
        return c, s, g

    u = np.concatenate([np.linspace(0.0, 1.0, 100001), [0.125, 0.375, 0.625, 0.875, 1.0 - 2.0 ** -24]])
    u = u.astype(np.float32)
    x = np.concatenate([np.geomspace(2.0 ** -126, 1.0, 100001), 1.0 - np.geomspace(2.0 ** -24, 0.5, 1001),
                        [1.0, 0.5, 2.0 ** -126]]).astype(np.float32)
    c, s, g = run(u, x)
    phi = 2.0 * np.pi * u.astype(np.float64)
    assert np.abs(c - np.cos(phi)).max() < 3e-7 and np.abs(s - np.sin(phi)).max() < 3e-7
    exact = np.log(x.astype(np.float64))
    assert np.all(np.abs(g - exact) <= 4e-7 * np.maximum(np.abs(exact), 1e-30) + 1e-12)
    assert g[-3] == 0.0
