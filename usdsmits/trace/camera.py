"""Cameras for the tracer: UsdGeom cameras and a default camera that frames the scene.

Conventions (USD): the camera looks down its local **-Z** with **+Y** up; the world matrix is a
row-vector matrix (``p_world = p_local @ M``, rows 0..2 the world images of the local axes, row 3
the position).  Perspective: ``tan(fov_x / 2) = horizontalAperture / (2 focalLength)`` (both in the
same units).  The image keeps the horizontal aperture and derives the vertical extent from the
render resolution (``tan(fov_y / 2) = tan(fov_x / 2) * H / W``: the aperture is conformed to the
image by its width).  Orthographic: the view is ``horizontalAperture / 10`` world units wide (USD
apertures are in tenths of a scene unit).  Clipping range, depth of field and shutter are ignored.

Pixel ``(x, y)`` covers ``[x, x+1) x [y, y+1)`` with ``y = 0`` the top row.
"""

from __future__ import annotations

import math

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["Camera", "camera_from_usd", "framing_camera", "find_camera"]


def _normalize(v):
    v = np.asarray(v, np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


class Camera:
    """A pinhole (or orthographic) camera: ``axes`` rows = world x (right), y (up), z (backward)."""

    def __init__(self, position, axes, tan_half_x=None, ortho_width=None, path="<default camera>"):
        self.position = np.asarray(position, np.float64).reshape(3)
        a = np.asarray(axes, np.float64).reshape(3, 3)
        self.axes = np.stack([_normalize(a[0]), _normalize(a[1]), _normalize(a[2])])
        self.tan_half_x = tan_half_x
        self.ortho_width = ortho_width
        self.path = path
        if (tan_half_x is None) == (ortho_width is None):
            raise SmitsError(f"{path}: a camera needs a field of view or an orthographic width")

    @property
    def forward(self):
        return -self.axes[2]

    def rays(self, px, py, width, height):
        """World rays through image positions ``(px, py)`` in pixels (floats, (N,)): (origins, dirs)."""
        sx = (np.asarray(px, np.float64) / width) * 2.0 - 1.0
        sy = 1.0 - (np.asarray(py, np.float64) / height) * 2.0
        aspect = height / width
        if self.ortho_width is None:
            tx = self.tan_half_x
            ty = tx * aspect
            d = (sx * tx)[:, None] * self.axes[0] + (sy * ty)[:, None] * self.axes[1] - self.axes[2]
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = np.broadcast_to(self.position, d.shape)
        else:
            hw = self.ortho_width / 2
            hh = hw * aspect
            o = self.position + (sx * hw)[:, None] * self.axes[0] + (sy * hh)[:, None] * self.axes[1]
            d = np.broadcast_to(-self.axes[2], o.shape)
        return np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)

    def __repr__(self):
        kind = "ortho" if self.ortho_width is not None else f"fov_x={math.degrees(2 * math.atan(self.tan_half_x)):.1f}"
        return f"Camera({self.path!r}, {kind}, position={self.position.round(4).tolist()})"


def camera_from_usd(info: dict, source="") -> Camera:
    """A :class:`Camera` from one entry of ``Scene.cameras`` (see :mod:`usdsmits.trace.scene`)."""
    m = np.asarray(info["matrix"], np.float64).reshape(4, 4)
    path = info.get("path", "<camera>")
    h_ap = float(info.get("horizontal_aperture", 20.955))
    f = float(info.get("focal_length", 50.0))
    where = f"{source}: {path}" if source else path
    if not np.isfinite(m).all() or abs(np.linalg.det(m[:3, :3])) < 1e-30:
        raise SmitsError(f"{where}: camera transform is singular or not finite")
    if "ortho" in str(info.get("projection", "perspective")).lower():
        if h_ap <= 0:
            raise SmitsError(f"{where}: horizontalAperture must be positive")
        return Camera(m[3, :3], m[:3, :3], ortho_width=h_ap / 10.0, path=path)
    if h_ap <= 0 or f <= 0:
        raise SmitsError(f"{where}: focalLength and horizontalAperture must be positive "
                         f"(got {f:g} and {h_ap:g})")
    return Camera(m[3, :3], m[:3, :3], tan_half_x=h_ap / (2.0 * f), path=path)


def find_camera(scene, name: str | None, source="") -> Camera | None:
    """The scene camera named by prim path (or prim name); the first camera when ``name`` is None;
    None when the scene has none and no name was asked for."""
    cams = list(scene.cameras or [])
    if name is None:
        return camera_from_usd(cams[0], source) if cams else None
    for info in cams:
        p = info.get("path", "")
        if p == name or p.rsplit("/", 1)[-1] == name:
            return camera_from_usd(info, source)
    have = ", ".join(c.get("path", "?") for c in cams) or "none"
    raise SmitsError(f"{source}: no camera {name} (cameras in the scene: {have})")


def framing_camera(bounds, width, height, up_axis="Y", fov_y_deg=35.0) -> Camera:
    """A perspective camera that frames ``bounds`` ((2, 3) min/max) from the front, a little above
    and to the right, with the whole bounding sphere in view.  ``up_axis`` "Y" or "Z"."""
    b = np.asarray(bounds, np.float64).reshape(2, 3)
    center = (b[0] + b[1]) / 2
    radius = max(float(np.linalg.norm(b[1] - b[0])) / 2, 1e-6)
    if str(up_axis).upper() == "Z":
        up = np.array([0.0, 0.0, 1.0])
        view = _normalize([0.35, -1.0, 0.3])        # eye direction from the centre
    else:
        up = np.array([0.0, 1.0, 0.0])
        view = _normalize([0.35, 0.3, 1.0])
    tan_y = math.tan(math.radians(fov_y_deg) / 2)
    tan_x = tan_y * width / height
    half = math.atan(min(tan_x, tan_y))
    dist = radius / math.sin(half) * 1.05
    eye = center + view * dist
    z = view                                          # camera +Z points backward (toward the eye)
    x = _normalize(np.cross(up, z))
    y = np.cross(z, x)
    return Camera(eye, np.stack([x, y, z]), tan_half_x=tan_x)
