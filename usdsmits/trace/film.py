"""Film of the tracer: the accumulated AOVs and their files.

AOVs (each ``(H, W, C)`` float32, row 0 at the top):

* ``beauty`` (RGB): mean radiance per pixel, linear, in the rendering space (linear Rec.709).
* ``alpha``: fraction of the pixel's camera samples that hit a surface or an area light (escaped
  rays, which see the dome, count 0).
* ``albedo`` (RGB): mean over the samples of the first hit's BSDF sample weight ``f |cos| / pdf`` --
  an unbiased estimate of the directional albedo toward the camera (the usual denoiser guide);
  0 where the camera ray escaped.
* ``normal`` (XYZ): mean world-space shading normal at the first hit (not renormalized); 0 on escape.
* ``depth``: camera-space depth (distance along the view axis) of the first hit, averaged over the
  samples that hit; ``inf`` where no sample hit.

Files: **one EXR** holds every AOV as extra channels, 32-bit float, in this order: ``R G B A``
(beauty and alpha), ``albedo.R albedo.G albedo.B``, ``N.X N.Y N.Z``, ``Z`` (depth) -- written in that
order; OpenEXR stores channels by name, so readers list ``R G B A`` first and the rest in their own
order (look channels up by name, as :func:`read_exr` does).  The PNG is the
beauty through :func:`usdsmits.preview.tonemap` (Narkowicz's ACES fit and the sRGB transfer curve; not
a clamp).  Both are written to a temporary file in the target folder and renamed into place, so an
output path never holds a partial file.
"""

from __future__ import annotations

import os

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["Film", "EXR_CHANNELS", "write_exr", "write_png", "read_exr"]

EXR_CHANNELS = ("R", "G", "B", "A", "albedo.R", "albedo.G", "albedo.B", "N.X", "N.Y", "N.Z", "Z")


class Film:
    """Per-pixel sums filled by batches of pixels (disjoint ranges of the flat pixel index)."""

    def __init__(self, width, height):
        self.width, self.height = int(width), int(height)
        n = self.width * self.height
        self.beauty = np.zeros((n, 3), np.float64)
        self.alpha = np.zeros(n, np.float64)
        self.albedo = np.zeros((n, 3), np.float64)
        self.normal = np.zeros((n, 3), np.float64)
        self.depth = np.full(n, np.inf, np.float64)

    def put(self, p0, p1, values: dict):
        for name in ("beauty", "alpha", "albedo", "normal", "depth"):
            getattr(self, name)[p0:p1] = values[name]

    def aovs(self) -> dict:
        h, w = self.height, self.width
        return {
            "beauty": self.beauty.reshape(h, w, 3).astype(np.float32),
            "alpha": self.alpha.reshape(h, w, 1).astype(np.float32),
            "albedo": self.albedo.reshape(h, w, 3).astype(np.float32),
            "normal": self.normal.reshape(h, w, 3).astype(np.float32),
            "depth": self.depth.reshape(h, w, 1).astype(np.float32),
        }


def _write_buf(buf, path):
    from usdsmits.preview import write_buf

    write_buf(buf, path)


def write_exr(path, aovs: dict):
    """All AOVs in one float EXR (channels :data:`EXR_CHANNELS`), written then renamed."""
    import OpenImageIO as oiio

    beauty = aovs["beauty"]
    h, w = beauty.shape[:2]
    planes = [beauty, aovs["alpha"], aovs["albedo"], aovs["normal"], aovs["depth"]]
    pixels = np.ascontiguousarray(np.concatenate([np.asarray(p, np.float32).reshape(h, w, -1) for p in planes],
                                                 axis=2))
    spec = oiio.ImageSpec(w, h, len(EXR_CHANNELS), oiio.FLOAT)
    spec.channelnames = EXR_CHANNELS
    spec.alpha_channel = 3
    spec.z_channel = len(EXR_CHANNELS) - 1
    spec.attribute("compression", "zip")
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(), pixels)
    _write_buf(buf, path)


def write_png(path, beauty, exposure=0.0):
    """The beauty through the filmic tone curve as an 8-bit sRGB PNG (written then renamed)."""
    import OpenImageIO as oiio

    from usdsmits.preview import tonemap

    ldr = np.ascontiguousarray(tonemap(np.asarray(beauty, np.float64), exposure).astype(np.float32))
    h, w = ldr.shape[:2]
    spec = oiio.ImageSpec(w, h, 3, oiio.UINT8)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(), ldr)
    _write_buf(buf, path)


def read_exr(path) -> dict:
    """Channel name -> (H, W) float32 array of an EXR (for tests and tools)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(os.fspath(path))
    if buf.has_error:
        raise SmitsError(f"{path}: cannot read: {buf.geterror().strip()}")
    px = np.asarray(buf.get_pixels(oiio.FLOAT))
    names = list(buf.spec().channelnames)
    return {n: px[:, :, k] for k, n in enumerate(names)}
