"""Analytic preview: spheres of materials under a key light and a sky, to PNG/EXR.

No ray tracing is involved: each pixel of an orthographic view of a unit
sphere gets its normal and tangent analytically, the key light is evaluated
with :func:`usdsmits.eval_bsdf` and the sky is integrated with
:func:`usdsmits.sample_bsdf` (the same kernels the tracer uses). Transmitted
directions see the sky too, so thin leaves glow when back-lit.

Public: :func:`render_sphere`, :func:`render_graph_sphere` (a USD Smits material, textures
included), :func:`contact_sheet`, :func:`tonemap`, :func:`write_images`.
"""

from __future__ import annotations

import numpy as np

import usdsmits as us
from usdsmits.errors import SmitsError

__all__ = ["render_sphere", "render_graph_sphere", "contact_sheet", "tonemap", "write_images", "write_buf",
           "KEY_LIGHT"]

#: Key light: direction toward the light and irradiance (RGB) on a surface facing it.
KEY_LIGHT = (np.array([-0.45, 0.55, 0.70]), np.array([3.0, 2.85, 2.6]))


def sky(w):
    """Radiance of a simple sky: blue zenith, bright horizon, dark brown ground."""
    up = w[:, 1]
    t = np.clip(up, 0.0, 1.0)[:, None]
    zenith = np.array([0.55, 0.65, 0.85])
    horizon = np.array([1.0, 0.96, 0.9])
    ground = np.array([0.2, 0.17, 0.14])
    skyc = horizon * (1 - t) ** 3 + zenith * (1 - (1 - t) ** 3)
    return np.where(up[:, None] >= 0.0, skyc, ground)


def _sphere_pixels(size):
    ys, xs = np.mgrid[0:size, 0:size]
    x = (xs + 0.5) / size * 2 - 1
    y = 1 - (ys + 0.5) / size * 2
    r2 = x * x + y * y
    mask = r2 < 1.0
    n = np.stack([x[mask], y[mask], np.sqrt(1 - r2[mask])], axis=1)
    # brushed direction / u tangent: around the vertical axis
    t = np.cross(np.array([0.0, 1.0, 0.0]), n)
    bad = np.linalg.norm(t, axis=1) < 1e-6
    t[bad] = [1.0, 0.0, 0.0]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return mask, n, t


def _shade(lobes, mask, size, spp, seed):
    count = int(mask.sum())
    wo = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (count, 3))
    light_dir, irradiance = KEY_LIGHT
    light_dir = light_dir / np.linalg.norm(light_dir)
    color = us.eval_bsdf(lobes, wo, np.broadcast_to(light_dir, (count, 3))).astype(np.float64) * irradiance
    rng = np.random.default_rng(seed)
    env = np.zeros((count, 3))
    for _ in range(spp):
        s = us.sample_bsdf(lobes, wo, rng.random((count, 3)))
        env += s.weight * sky(s.wi.astype(np.float64))
    color += env / spp
    if lobes.emission.shape[0] in (1, count):
        color += np.broadcast_to(lobes.emission, (count, 3))
    image = np.zeros((size, size, 3))
    image[mask] = color
    background = sky(np.broadcast_to(np.array([0.0, 0.15, -1.0]) / np.linalg.norm([0, 0.15, -1]), (1, 3)))[0] * 0.25
    image[~mask] = background
    return image


def render_sphere(params: us.SmitsParams, size=256, spp=64, seed=0):
    """Linear RGB image (size, size, 3) of a sphere of ``params`` seen along −z."""
    mask, n, t = _sphere_pixels(size)
    return _shade(us.lobes_from_params(params, normal=n, tangent=t), mask, size, spp, seed)


def render_graph_sphere(graph, size=256, spp=64, seed=0, uv_repeat=(2.0, 1.0)):
    """A sphere of a USD Smits material (:class:`usdsmits.usd.material.MaterialGraph`).

    Texture coordinates wrap the sphere (u around, v from pole to pole,
    ``uv_repeat`` times), with per-pixel derivatives for filtering; the
    tangent frame follows u, so normal maps and anisotropy are oriented.
    """
    from usdsmits.patterns import ShadingPoints

    mask, n, t = _sphere_pixels(size)
    u = (np.arctan2(n[:, 0], n[:, 2]) / (2 * np.pi) + 0.5) * uv_repeat[0]
    v = (np.arcsin(np.clip(n[:, 1], -1, 1)) / np.pi + 0.5) * uv_repeat[1]
    st_img = np.zeros((size, size, 2))
    st_img[mask] = np.stack([u, v], axis=1)
    d_dx = np.zeros_like(st_img)
    d_dy = np.zeros_like(st_img)
    d_dx[:, :-1] = st_img[:, 1:] - st_img[:, :-1]
    d_dy[:-1, :] = st_img[1:, :] - st_img[:-1, :]
    d_dx = np.where(np.abs(d_dx) > 0.5, 0.0, d_dx)  # the u seam
    d_dy = np.where(np.abs(d_dy) > 0.5, 0.0, d_dy)
    b = np.cross(n, t)
    points = ShadingPoints(st=np.stack([u, v], axis=1), dst_dx=d_dx[mask], dst_dy=d_dy[mask], normal=n, tangent=t,
                           bitangent=b)
    stack = graph.evaluate(points)
    return _shade(stack.collapse(normal=n, tangent=t), mask, size, spp, seed)


def tonemap(linear, exposure=0.0):
    """Filmic tone curve (Narkowicz's ACES fit) and the sRGB transfer function."""
    x = np.maximum(linear * 2.0 ** exposure, 0.0) * 0.6
    mapped = np.clip((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)
    return np.where(mapped <= 0.0031308, 12.92 * mapped, 1.055 * mapped ** (1 / 2.4) - 0.055)


def contact_sheet(images, labels=None, gap=8, columns=None):
    """Images on a grid with dark gaps and a 24-pixel label strip under each row.

    ``None`` entries leave their cell empty. Returns the sheet and the (x, y)
    of each label's baseline.
    """
    columns = columns or len(images)
    h = max(im.shape[0] for im in images if im is not None)
    w = max(im.shape[1] for im in images if im is not None)
    rows = (len(images) + columns - 1) // columns
    sheet = np.full((rows * (h + gap + 24) + gap, columns * (w + gap) + gap, 3), 0.02)
    spots = []
    for k, im in enumerate(images):
        r, c = divmod(k, columns)
        x = gap + c * (w + gap)
        y = gap + r * (h + gap + 24)
        if im is not None:  # None leaves a cell empty (to start a new row)
            sheet[y:y + im.shape[0], x:x + im.shape[1]] = im
        spots.append((x + 4, y + h + 18))
    return sheet, spots


def write_images(linear, png_path, exr_path=None, labels=None, label_spots=None):
    """Write the linear image as EXR (half) and a tone-mapped PNG, through OpenImageIO."""
    import OpenImageIO as oiio

    if exr_path:
        spec = oiio.ImageSpec(linear.shape[1], linear.shape[0], 3, oiio.HALF)
        buf = oiio.ImageBuf(spec)
        buf.set_pixels(oiio.ROI(), linear.astype(np.float32))
        write_buf(buf, exr_path)
    ldr = tonemap(linear).astype(np.float32)
    spec = oiio.ImageSpec(ldr.shape[1], ldr.shape[0], 3, oiio.UINT8)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(), ldr)
    if labels:
        for text, (x, y) in zip(labels, label_spots):
            # render_text needs a font; without one the sheet is still written, unlabeled
            oiio.ImageBufAlgo.render_text(buf, int(x), int(y), text, 14, "", [0.85, 0.85, 0.85])
    write_buf(buf, png_path)


def write_buf(buf, path):
    """Write an OpenImageIO ImageBuf to ``path`` atomically: a hidden temporary file beside it, then a
    rename (the temporary is removed if anything fails). One-line SmitsError when it cannot."""
    import os

    folder, base = os.path.split(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise SmitsError(f"{path}: output folder {folder} does not exist")
    tmp = os.path.join(folder, f".{base}.tmp{os.getpid()}{os.path.splitext(base)[1]}")
    try:
        if not buf.write(tmp):
            raise SmitsError(f"{path}: cannot write image: {buf.geterror().strip()}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)

