"""Write the example Smits materials under ``examples/materials/`` (rerunnable, deterministic).

    PYTHONPATH=. python examples/make_examples.py [--output examples/materials]

Each example is a ``.usda`` with defaultPrim, upAxis and metersPerUnit, one
Material (the Smits network, written by :func:`usdsmits.usd.material.write_material`)
bound to a small UV sphere mesh; textures are 64×64 PNGs (masks and normal maps
raw, colors sRGB) in ``textures/``, written with OpenImageIO from seeded noise.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import usdsmits  # noqa: E402,F401  (registers the Sdr nodes)
from usdsmits.usd.material import Asset, Connection, LayerRecord, MaterialGraph, PatternNode, write_material  # noqa: E402

SIZE = 64


# --- textures ---------------------------------------------------------------------


def _noise(seed, octaves=4):
    """Tileable value noise in [0, 1], (SIZE, SIZE)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((SIZE, SIZE))
    amp, total = 1.0, 0.0
    for k in range(octaves):
        n = 4 * 2 ** k
        grid = rng.random((n, n))
        x = np.arange(SIZE) * n / SIZE
        i0 = np.floor(x).astype(int)
        f = x - i0
        f = f * f * (3 - 2 * f)
        i1 = (i0 + 1) % n
        rows = grid[i0][:, i0] * (1 - f)[None, :] + grid[i0][:, i1] * f[None, :]
        rows1 = grid[i1][:, i0] * (1 - f)[None, :] + grid[i1][:, i1] * f[None, :]
        out += amp * (rows * (1 - f)[:, None] + rows1 * f[:, None])
        total += amp
        amp *= 0.5
    return out / total


def _smooth_mask(field, threshold, width=0.06):
    return np.clip((field - threshold) / width + 0.5, 0.0, 1.0)


def _normal_map(height, strength):
    gy, gx = np.gradient(height * strength)
    n = np.stack([-gx, -gy, np.ones_like(height)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n * 0.5 + 0.5


def _write_png(path, pixels):
    import OpenImageIO as oiio

    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    data = np.ascontiguousarray(np.round(np.clip(pixels, 0, 1) * 255).astype(np.uint8))
    spec = oiio.ImageSpec(SIZE, SIZE, data.shape[2], oiio.UINT8)
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec):
        raise RuntimeError(f"cannot write {path}: {oiio.geterror()}")
    out.write_image(data)
    out.close()


def _textures(folder):
    os.makedirs(folder, exist_ok=True)
    h = _noise(1, 5)
    _write_png(os.path.join(folder, "bump_normal.png"), _normal_map(h, 12.0))
    brushed = np.repeat(_noise(2, 5)[:1], SIZE, axis=0) * 0.6 + _noise(3, 3) * 0.4
    _write_png(os.path.join(folder, "brushed_normal.png"), _normal_map(brushed, 6.0))
    _write_png(os.path.join(folder, "rust_mask.png"), _smooth_mask(_noise(4), 0.6))
    _write_png(os.path.join(folder, "dirt_mask.png"), _smooth_mask(_noise(5, 3), 0.55, 0.3))
    _write_png(os.path.join(folder, "oil_mask.png"), _smooth_mask(_noise(6, 2), 0.62, 0.1))
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / (SIZE - 1.0)
    decal = ((np.abs(xx - 0.5) < 0.2) & (np.abs(yy - 0.5) < 0.12)).astype(float)
    _write_png(os.path.join(folder, "decal_mask.png"), decal)
    decal_color = np.stack([0.9 * np.ones_like(xx), 0.75 - 0.5 * xx, 0.1 + 0.0 * xx], axis=-1)
    _write_png(os.path.join(folder, "decal_color.png"), decal_color)
    veins = np.maximum(1.0 - np.abs(yy - 0.5) * 40, 0)
    veins = np.maximum(veins, np.maximum(1.0 - np.abs((yy - 0.5) - 0.6 * np.abs(xx - 0.5) * np.sign(
        np.sin(xx * 25.0))) * 25, 0) * (np.abs(xx - 0.5) > 0.03))
    _write_png(os.path.join(folder, "leaf_veins.png"), np.clip(veins, 0, 1))
    leaf = np.stack([0.10 + 0.05 * h, 0.25 + 0.1 * h, 0.04 + 0.02 * h], axis=-1)
    _write_png(os.path.join(folder, "leaf_color.png"), leaf ** (1 / 2.2))
    _write_png(os.path.join(folder, "chip_mask.png"), 1.0 - _smooth_mask(_noise(7, 5), 0.68, 0.02))
    drops = np.zeros((SIZE, SIZE))
    rng = np.random.default_rng(8)
    for cx, cy, r in zip(rng.random(14) * SIZE, rng.random(14) * SIZE, 1.5 + rng.random(14) * 4):
        dx = np.minimum(np.abs(np.arange(SIZE)[None, :] - cx), SIZE - np.abs(np.arange(SIZE)[None, :] - cx))
        dy = np.minimum(np.abs(np.arange(SIZE)[:, None] - cy), SIZE - np.abs(np.arange(SIZE)[:, None] - cy))
        drops = np.maximum(drops, np.clip((r - np.hypot(dx, dy)) / 1.2, 0, 1))
    _write_png(os.path.join(folder, "water_drops.png"), drops)


# --- networks ---------------------------------------------------------------------


def _uv(mat):
    return PatternNode(f"{mat}/UV", "UsdPrimvarReader_float2", {"varname": "st"})


def _tex(mat, name, file, uv, color=False, normal=False):
    inputs = {"file": Asset(f"./textures/{file}"), "st": Connection(uv.path, uv.id, "result", uv),
              "sourceColorSpace": "sRGB" if color else "raw", "wrapS": "repeat", "wrapT": "repeat"}
    if normal:
        inputs["scale"] = (2.0, 2.0, 2.0, 1.0)
        inputs["bias"] = (-1.0, -1.0, -1.0, 0.0)
    return PatternNode(f"{mat}/{name}", "UsdUVTexture", inputs)


def _out(node, output):
    return Connection(node.path, node.id, output, node)


def _layer(path="", mode="over", presence=1.0, **inputs):
    rec = LayerRecord(path=path, mode=mode, presence=presence)
    rec.inputs.update(inputs)
    return rec


COPPER = dict(color=(0.955, 0.637, 0.538), roughness=0.25, metallic=1.0)


def _copper(mat):
    return MaterialGraph([_layer(**COPPER)], path=mat)


def _dusty_copper(mat):
    return MaterialGraph([_layer(**COPPER),
                          _layer(f"{mat}/Dust", "over", 0.45, color=(0.55, 0.5, 0.45), roughness=1.0)], path=mat)


def _lacquered_bumped_copper(mat):
    uv = _uv(mat)
    bump = _tex(mat, "BumpNormal", "bump_normal.png", uv, normal=True)
    base = _layer(**COPPER)
    base.inputs["normal"] = _out(bump, "rgb")
    lacquer = _layer(f"{mat}/Lacquer", "coat", 1.0, color=(1.0, 1.0, 1.0), roughness=0.0, transmission=1.0)
    return MaterialGraph([base, lacquer], path=mat)


def _painted_metal(mat):
    uv = _uv(mat)
    rust = _tex(mat, "RustMask", "rust_mask.png", uv)
    dirt = _tex(mat, "DirtMask", "dirt_mask.png", uv)
    oil = _tex(mat, "OilMask", "oil_mask.png", uv)
    decal_mask = _tex(mat, "DecalMask", "decal_mask.png", uv)
    decal_color = _tex(mat, "DecalColor", "decal_color.png", uv, color=True)
    return MaterialGraph([
        _layer(color=(0.08, 0.22, 0.45), roughness=0.35, metallic=0.0),  # painted metal (the paint)
        _layer(f"{mat}/Rust", "over", _out(rust, "r"), color=(0.35, 0.12, 0.05), roughness=0.85, metallic=0.2),
        _layer(f"{mat}/Dirt", "over", _out(dirt, "r"), color=(0.2, 0.16, 0.12), roughness=0.95),
        _layer(f"{mat}/Oil", "coat", _out(oil, "r"), color=(1.0, 1.0, 1.0), roughness=0.05, transmission=1.0,
               transmission_color=(0.55, 0.45, 0.3)),
        _layer(f"{mat}/Decal", "over", _out(decal_mask, "r"), color=_out(decal_color, "rgb"), roughness=0.4),
    ], path=mat)


def _leaf(mat):
    uv = _uv(mat)
    color = _tex(mat, "LeafColor", "leaf_color.png", uv, color=True)
    veins = _tex(mat, "VeinMask", "leaf_veins.png", uv)
    base = _layer(color=_out(color, "rgb"), roughness=0.45, transmission=0.55, transmission_color=(0.55, 0.85, 0.15),
                  thin=True)
    vein = _layer(f"{mat}/Veins", "over", _out(veins, "r"), color=(0.35, 0.45, 0.15), roughness=0.6,
                  transmission=0.2, transmission_color=(0.6, 0.8, 0.3), thin=True)
    return MaterialGraph([base, vein], path=mat)


def _chipped_lacquer(mat):
    uv = _uv(mat)
    brushed = _tex(mat, "BrushedNormal", "brushed_normal.png", uv, normal=True)
    chips = _tex(mat, "ChipMask", "chip_mask.png", uv)
    drops = _tex(mat, "DropsMask", "water_drops.png", uv)
    metal = _layer(color=(0.91, 0.92, 0.92), roughness=0.15, metallic=1.0, anisotropy=0.7,
                   anisotropy_rotation=0.25)
    metal.inputs["normal"] = _out(brushed, "rgb")
    lacquer = _layer(f"{mat}/YellowedLacquer", "coat", _out(chips, "r"), color=(1.0, 1.0, 1.0), roughness=0.3,
                     transmission=1.0, transmission_color=(0.95, 0.82, 0.5))
    water = _layer(f"{mat}/WaterDrops", "coat", _out(drops, "r"), color=(1.0, 1.0, 1.0), roughness=0.02,
                   transmission=1.0, fresnel_normal_scale=0.4)
    return MaterialGraph([metal, lacquer, water], path=mat)


EXAMPLES = {
    "copper": ("Copper", _copper),
    "dusty_copper": ("DustyCopper", _dusty_copper),
    "lacquered_bumped_copper": ("LacqueredBumpedCopper", _lacquered_bumped_copper),
    "painted_metal": ("PaintedMetal", _painted_metal),
    "leaf": ("Leaf", _leaf),
    "chipped_lacquer": ("ChippedLacquer", _chipped_lacquer),
}


# --- geometry ---------------------------------------------------------------------


def _uv_sphere(nu=16, nv=8, radius=1.0):
    points, st, normals = [], [], []
    for j in range(nv + 1):
        v = j / nv
        theta = np.pi * v
        for i in range(nu + 1):
            u = i / nu
            phi = 2 * np.pi * u
            n = (np.sin(theta) * np.cos(phi), -np.cos(theta), np.sin(theta) * np.sin(phi))
            n = tuple(0.0 if abs(c) < 1e-12 else round(float(c), 6) for c in n)
            normals.append(n)
            points.append(tuple(radius * c for c in n))
            st.append((round(u, 6), round(v, 6)))
    counts, indices = [], []
    for j in range(nv):
        for i in range(nu):
            a = j * (nu + 1) + i
            b, c, d = a + 1, a + nu + 2, a + nu + 1
            counts.append(4)
            indices += [a, d, c, b]
    return points, normals, st, counts, indices


def write_example(folder, stem):
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    name, build = EXAMPLES[stem]
    path = os.path.join(folder, f"{stem}.usda")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = Usd.Stage.Open(layer)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.Scope.Define(stage, "/Root/Materials")
    mat_path = f"/Root/Materials/{name}"
    material = write_material(stage, mat_path, build(mat_path))
    mesh = UsdGeom.Mesh.Define(stage, "/Root/Ball")
    points, normals, st, counts, indices = _uv_sphere()
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
    mesh.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(*n) for n in normals]))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr([(-1, -1, -1), (1, 1, 1)])
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    pv.Set(Vt.Vec2fArray([Gf.Vec2f(*t) for t in st]))
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    binding.Bind(material)
    layer.documentation = f"usdsmits example: {name} (written by examples/make_examples.py)"
    layer.Export(path)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--output", default=os.path.join(HERE, "materials"))
    args = ap.parse_args(argv)
    os.makedirs(args.output, exist_ok=True)
    _textures(os.path.join(args.output, "textures"))
    for stem in EXAMPLES:
        print(write_example(args.output, stem))
    return 0


if __name__ == "__main__":
    sys.exit(main())
