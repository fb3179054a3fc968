"""MaterialGraph.evaluate: pattern networks of the examples evaluated at shading points."""

import os

import numpy as np
import pytest
from pxr import Usd

import usdsmits as us
from usdsmits import SmitsError
from usdsmits.patterns import ShadingPoints, UVTexture
from usdsmits.usd.evaluate import evaluate_graph
from usdsmits.usd.material import read_material, smits_materials

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "materials")


def _graph(name):
    stage = Usd.Stage.Open(os.path.join(EXAMPLES, name))
    material = smits_materials(stage)[0]
    return read_material(material.GetPrim() if hasattr(material, "GetPrim") else material)


def _points(n=400, seed=0):
    rng = np.random.default_rng(seed)
    st = rng.random((n, 2))
    return ShadingPoints(st=st, dst_dx=np.full((n, 2), [1e-3, 0.0]), dst_dy=np.full((n, 2), [0.0, 1e-3]))


def test_textured_presence_masks_drive_the_layers():
    graph = _graph("painted_metal.usda")
    points = _points()
    stack = evaluate_graph(graph, points, fast=False)
    assert len(stack.layers) == 5
    rust = stack.layers[1]
    assert rust.presence.shape == (points.n,)
    assert rust.presence.min() < 0.2 and rust.presence.max() > 0.8  # a real mask, not a constant
    node = graph.layers[1].presence.node
    tex_file = node.inputs["file"]
    path = tex_file.resolved or os.path.join(EXAMPLES, tex_file.path)
    tex = UVTexture(path, sourceColorSpace=node.inputs.get("sourceColorSpace", "auto"),
                    wrapS=node.inputs.get("wrapS", "useMetadata"), wrapT=node.inputs.get("wrapT", "useMetadata"))
    np.testing.assert_allclose(rust.presence, np.clip(tex.output("r", points), 0, 1), atol=1e-6)
    lobes = stack.collapse(normal=points.normal, tangent=points.tangent)
    assert lobes.n_points == points.n
    f = us.eval_bsdf(lobes, np.tile([0.0, 0.3, 0.954], (points.n, 1)), np.tile([0.0, -0.3, 0.954], (points.n, 1)))
    assert np.all(np.isfinite(f)) and f.std(axis=0).max() > 0  # varies with the masks


def test_fast_path_matches_texture_system_path():
    graph = _graph("painted_metal.usda")
    points = _points(2000, seed=1)
    slow = evaluate_graph(graph, points, fast=False)
    fast = evaluate_graph(graph, points, fast=True)
    for a, b in zip(slow.layers[1:], fast.layers[1:]):
        assert np.abs(a.presence - b.presence).mean() < 1e-2


def test_normal_map_turns_into_world_space_normals():
    graph = _graph("lacquered_bumped_copper.usda")
    points = _points()
    stack = evaluate_graph(graph, points, fast=False)
    normals = [layer.normal for layer in stack.layers]
    bumped = [n for n in normals if n is not None and np.asarray(n).shape == (points.n, 3)
              and not np.allclose(n, points.normal)]
    assert bumped, "the copper layer should carry the normal map"
    n = bumped[0]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    assert (n @ np.array([0.0, 0.0, 1.0])).min() > 0.3  # tilted, not flipped


@pytest.mark.parametrize("name", sorted(f for f in os.listdir(EXAMPLES) if f.endswith(".usda")))
def test_every_example_evaluates_and_collapses(name):
    points = _points(64)
    stack = evaluate_graph(_graph(name), points, fast=False)
    lobes = stack.collapse(normal=points.normal, tangent=points.tangent)
    r, t = us.albedo(lobes, np.tile([0.0, 0.0, 1.0], (points.n, 1)), samples=256)
    assert np.all(r + t <= 1.05)


def test_missing_texture_falls_back_with_a_warning(tmp_path):
    graph = _graph("painted_metal.usda")
    node = graph.layers[1].presence.node
    from usdsmits.usd.material import Asset
    node.inputs["file"] = Asset(str(tmp_path / "gone.png"), "")
    node.inputs["fallback"] = (0.25, 0.25, 0.25, 1.0)
    with pytest.warns(UserWarning, match="gone.png"):
        stack = evaluate_graph(graph, _points(16), fast=False)
    np.testing.assert_allclose(stack.layers[1].presence, 0.25)


def test_leaf_veins_read_light_from_the_front_and_dark_from_behind():
    """The notes' leaf: veins brighter than the blade when lit from the viewer's side, darker when
    the light shines through from behind."""
    graph = _graph("leaf.usda")
    points = _points(4000, seed=3)
    stack = evaluate_graph(graph, points, fast=False)
    veins = stack.layers[1].presence
    on, off = veins > 0.8, veins < 0.05
    assert on.sum() > 20 and off.sum() > 20
    lobes = stack.collapse(normal=points.normal, tangent=points.tangent)
    n = points.n
    wo = np.tile([0.0, 0.2, 0.98], (n, 1))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    front_light = np.tile([0.3, -0.3, 0.906], (n, 1))
    back_light = -front_light
    lum = np.array([0.2126, 0.7152, 0.0722])
    lit_front = us.eval_bsdf(lobes, wo, front_light) @ lum
    lit_back = us.eval_bsdf(lobes, wo, back_light) @ lum
    assert lit_front[on].mean() > 1.2 * lit_front[off].mean()
    assert lit_back[on].mean() < 0.8 * lit_back[off].mean()


def test_compiled_graph_evaluates_like_the_graph_and_reuses_its_nodes():
    graph = _graph("painted_metal.usda")
    compiled = graph.compile()
    objects = dict(compiled._objects)
    assert len(objects) == len(graph.pattern_nodes())
    points = _points(300, seed=5)
    a = compiled.evaluate(points, fast=False)
    b = graph.evaluate(points, fast=False)
    for la, lb in zip(a.layers, b.layers):
        np.testing.assert_array_equal(np.asarray(la.presence), np.asarray(lb.presence))
    compiled.evaluate(_points(50, seed=6), fast=False)
    assert all(compiled._objects[k] is v for k, v in objects.items())  # built once


def test_unknown_pattern_node_is_reported_at_compile_time():
    from usdsmits.usd.material import PatternNode

    graph = _graph("painted_metal.usda")
    graph.layers[1].presence.node.id = "ND_noise3d_float"
    with pytest.raises(us.SmitsError, match="ND_noise3d_float"):
        graph.compile()


def test_texture_values_a_hair_out_of_range_are_clamped(tmp_path):
    """Filtering and half floats round a texture a hair past 1: clamped back; further is an error."""
    import OpenImageIO as oiio

    from usdsmits.patterns import ShadingPoints
    from usdsmits.usd.material import Asset, Connection, LayerRecord, MaterialGraph, PatternNode

    def graph_with(value):
        path = str(tmp_path / f"m{value}.exr")
        buf = oiio.ImageBuf(oiio.ImageSpec(2, 2, 1, oiio.FLOAT))
        buf.set_pixels(oiio.ROI(), np.full((2, 2, 1), value, np.float32))
        assert buf.write(path)
        node = PatternNode("/M/Metal", "UsdUVTexture", {"file": Asset(path, path), "sourceColorSpace": "raw"},
                           {"r": "float"})
        rec = LayerRecord()
        rec.inputs["metallic"] = Connection(node.path, node.id, "r", node)
        return MaterialGraph([rec], path="/M")

    pts = ShadingPoints(st=[[0.25, 0.25], [0.75, 0.75]])
    stack = graph_with(1.001).evaluate(pts)
    assert np.all(np.asarray(stack.layers[0].params.metallic) == 1.0)
    with pytest.raises(SmitsError, match="metallic"):
        graph_with(1.1).evaluate(pts)
