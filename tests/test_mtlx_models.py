"""CPU target models (converters.openpbr) against the OpenPBR spec's stated behaviour."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from converters import openpbr as opbr  # noqa: E402
from usdsmits.errors import SmitsError  # noqa: E402

MU = np.array([1.0, 0.7, 0.3, 0.08])
WO = np.stack([np.sqrt(1 - MU ** 2), np.zeros_like(MU), MU], 1)
WHITE = [1.0, 1.0, 1.0]


def test_defaults_match_nodedef():
    mx = pytest.importorskip("MaterialX")
    path = os.path.join(os.path.dirname(mx.__file__), "libraries", "bxdf", "open_pbr_surface.mtlx")
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, path)
    nd = doc.getNodeDef("ND_open_pbr_surface_surfaceshader")
    p = opbr.OpenPBRParams()
    for name in opbr._SPEC:
        v = nd.getInput(name).getValue()
        ours = getattr(p, name)
        if isinstance(v, bool):
            assert bool(ours) == v, name
        elif isinstance(v, float):
            assert float(ours) == pytest.approx(v), name
        else:
            assert np.allclose(ours, list(v)), name


@pytest.mark.parametrize("kw", [
    dict(base_color=WHITE),
    dict(base_color=WHITE, specular_roughness=1.0, base_diffuse_roughness=1.0),
    dict(base_metalness=1.0, base_color=WHITE, specular_roughness=0.5),
    dict(base_metalness=1.0, base_color=WHITE, specular_roughness=1.0),
    dict(base_color=WHITE, coat_weight=1.0, coat_roughness=0.5),
    dict(transmission_weight=1.0, specular_roughness=0.5),
    dict(transmission_weight=1.0, geometry_thin_walled=True, specular_roughness=0.2),
])
def test_white_furnace(kw):
    r, t = opbr.openpbr_albedo(opbr.OpenPBRParams(**kw), WO)
    tot = r + t
    assert np.all(tot <= 1.0 + 4e-3), tot  # table/quadrature mismatch at grazing
    assert np.all(tot >= 0.9), tot


def test_metal_f0_is_base_color():
    c = np.array([0.9, 0.5, 0.2])
    r, t = opbr.openpbr_albedo(opbr.OpenPBRParams(base_metalness=1.0, base_color=c, specular_roughness=0.0),
                               [0, 0, 1.0])
    assert np.allclose(r[0], c, atol=1e-3)
    assert np.allclose(t, 0)


def test_dielectric_f0_from_ior():
    p = opbr.OpenPBRParams(base_color=[0, 0, 0], specular_roughness=0.0, specular_ior=1.5)
    r, _ = opbr.openpbr_albedo(p, [0, 0, 1.0])
    assert np.allclose(r, 0.04, atol=1e-3)
    r0, _ = opbr.openpbr_albedo(opbr.OpenPBRParams(base_color=[0, 0, 0], specular_roughness=0.0,
                                                   specular_weight=0.0), [0, 0, 1.0])
    assert np.allclose(r0, 0.0, atol=1e-4)


def test_coat_tints_and_darkens():
    base = dict(base_color=[0.5, 0.5, 0.5], specular_weight=0.0)
    r0, _ = opbr.openpbr_albedo(opbr.OpenPBRParams(**base), [0, 0, 1.0])
    cc = np.array([1.0, 0.5, 0.25])
    kw = dict(base, coat_weight=1.0, coat_color=cc, coat_ior=1.5)
    r1, _ = opbr.openpbr_albedo(opbr.OpenPBRParams(**kw, coat_darkening=0.0), [0, 0, 1.0])
    r2, _ = opbr.openpbr_albedo(opbr.OpenPBRParams(**kw, coat_darkening=1.0), [0, 0, 1.0])
    ec = 0.04
    assert np.allclose(r1[0], ec + (1 - ec) * cc * r0[0], atol=2e-3)
    K = 1 - (1 - 0.04) / 1.5 ** 2
    dark = (1 - K) / (1 - 0.5 * K)
    assert np.allclose(r2[0], ec + (1 - ec) * cc * r0[0] * dark, atol=2e-3)
    assert np.all(r2 < r1)


def test_thin_walled_goes_straight_through():
    wo = np.array([[np.sin(0.6), 0.0, np.cos(0.6)]])
    th = np.linspace(0.01, 1.5, 300)
    wi = np.stack([-np.sin(th), 0 * th, -np.cos(th)], 1)
    p = dict(transmission_weight=1.0, specular_roughness=0.2)
    thin = opbr.eval_openpbr(opbr.OpenPBRParams(**p, geometry_thin_walled=True), np.repeat(wo, 300, 0), wi)
    thick = opbr.eval_openpbr(opbr.OpenPBRParams(**p), np.repeat(wo, 300, 0), wi)
    assert abs(th[np.argmax(thin[:, 0])] - 0.6) < 0.02
    assert abs(th[np.argmax(thick[:, 0])] - np.arcsin(np.sin(0.6) / 1.5)) < 0.03
    _, t = opbr.openpbr_albedo(opbr.OpenPBRParams(transmission_weight=1.0, specular_roughness=0.0,
                                                  geometry_thin_walled=True), [0, 0, 1.0])
    assert np.allclose(t, 0.96, atol=1e-3)


def test_opacity_is_coverage():
    r, t = opbr.openpbr_albedo(opbr.OpenPBRParams(geometry_opacity=0.25), WO)
    r1, t1 = opbr.openpbr_albedo(opbr.OpenPBRParams(), WO)
    assert np.allclose(r, 0.25 * r1) and np.allclose(t, 0.75 + 0.25 * t1)


def test_emission_separate():
    p = opbr.OpenPBRParams(emission_luminance=10.0, emission_color=[1, 0.5, 0.25])
    assert np.allclose(opbr.emission_openpbr(p, [0, 0, 1.0]), [[10, 5, 2.5]])
    pc = opbr.OpenPBRParams(emission_luminance=10.0, coat_weight=1.0, coat_ior=1.5)
    assert np.allclose(opbr.emission_openpbr(pc, [0, 0, 1.0]), 9.6)


@pytest.mark.parametrize("kw", [
    dict(base_metalness=1.0, base_color=[0.9, 0.6, 0.3], specular_roughness=0.4),
    dict(base_color=[0.7, 0.4, 0.2], coat_weight=0.7, coat_roughness=0.3, base_diffuse_roughness=0.6),
])
def test_reciprocity_of_reflection(kw):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(64, 3)); a[:, 2] = np.abs(a[:, 2]) + 0.1
    b = rng.normal(size=(64, 3)); b[:, 2] = np.abs(b[:, 2]) + 0.1
    a /= np.linalg.norm(a, axis=1, keepdims=True); b /= np.linalg.norm(b, axis=1, keepdims=True)
    p = opbr.OpenPBRParams(**kw)
    f_ab = opbr.eval_openpbr(p, a, b, layering="reciprocal") / b[:, 2:3]
    f_ba = opbr.eval_openpbr(p, b, a, layering="reciprocal") / a[:, 2:3]
    assert np.allclose(f_ab, f_ba, rtol=1e-6, atol=1e-9)


def test_arrays_broadcast():
    p = opbr.OpenPBRParams(base_color=np.array([[1, 0, 0], [0, 1, 0]]), specular_roughness=[0.2, 0.8])
    f = opbr.eval_openpbr(p, [0, 0, 1.0], [0.6, 0, 0.8])
    assert f.shape == (2, 3)


@pytest.mark.parametrize("name,value", [
    ("base_weight", 1.5), ("base_color", [1, 2, 0]), ("specular_roughness", -0.1), ("specular_ior", 0.0),
    ("coat_weight", np.nan), ("specular_roughness_anisotropy", 0.5), ("geometry_opacity", 2.0),
])
def test_bad_params(name, value):
    with pytest.raises(SmitsError, match=name):
        opbr.eval_openpbr(opbr.OpenPBRParams(**{name: value}), [0, 0, 1.0], [0, 0, 1.0])
