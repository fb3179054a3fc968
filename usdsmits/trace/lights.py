"""UsdLux lights for the tracer: loading, next-event sampling, pdfs and emitted radiance.

Rules implemented (reference: the UsdLux schema text shipped with usd-core 26.11,
``pxr/pluginfo/usdLux/resources/usdLux/schema.usda``, the same text as
https://openusd.org/release/api/usd_lux_page_front.html and the per-schema pages such as
https://openusd.org/release/user_guides/schemas/usdLux/DistantLight.html):

* **Scalar emission** (LightAPI ``inputs:intensity``, ``inputs:exposure``): ``L = intensity * 2**exposure``,
  a luminance in nits; a directly seen light of intensity 1 gives pixel value 1.
* **Color** (``inputs:color``): multiplies the emission, in the rendering colour space (taken as linear
  Rec.709/sRGB primaries, D65).
* **Colour temperature** (``inputs:enableColorTemperature``, ``inputs:colorTemperature`` in K, valid
  1000..10000, clamped to that range): when enabled, a colour that multiplies ``color``.  Computed with
  colour-science: the Planckian spectrum ``colour.sd_blackbody(T)`` -> CIE 1931 2° XYZ -> linear Rec.709 RGB;
  then, as the schema asks ("normalized such that the default value of 6500 will always result in
  white"), divided channel by channel by the RGB of 6500 K, and finally scaled to Rec.709 luminance 1
  (so temperature changes hue, not brightness).  6500 K gives exactly (1, 1, 1).
* **normalize** (``inputs:normalize``): ``L /= sizeFactor`` with
  - area lights (Sphere, Rect, Disk): sizeFactor = world-space surface area (transform scale included):
    sphere ``4 pi r^2``, rect ``|X' x Y'| * width * height``, disk ``pi r^2 |X' x Y'|`` where ``X', Y'``
    are the world images of the local unit axes.  So the emitted power does not change with size.
  - DistantLight: ``theta_max = clamp(radians(angle) / 2, 0, pi)``; sizeFactor = 1 if ``theta_max == 0``,
    ``pi sin^2 theta_max`` if ``theta_max <= pi/2``, else ``(2 - sin^2 theta_max) pi``.
  - DomeLight: ignored (sizeFactor 1).
* **DistantLight**: emits along its local **-Z** (so ``wi`` toward the light is the world image of local
  +Z); ``inputs:angle`` is the angular *diameter* in degrees (fallback 0.53, fallback intensity 50000).
  With ``angle > 0`` it is a cone of directions of half-angle ``theta_max`` with uniform radiance ``L``,
  sampled uniformly in solid angle; so without normalize the irradiance on a plane facing it is
  ``L * pi sin^2 theta_max``, and with normalize it is exactly ``intensity * 2**exposure`` (the schema:
  "the intensity property becomes a measure of the illuminance, expressed in lux").  With ``angle == 0``
  it is a delta light whose irradiance on a surface normal to it is ``L`` (sizeFactor 1), i.e.
  ``E = L cos(theta)`` on a tilted plane.
* **SphereLight**: radius ``inputs:radius`` (fallback 0.5) times the mean world scale of the three axes
  (non-uniform scale is approximated by a sphere); uniform radiance ``L`` outward.  Sampled by the cone
  of directions subtending the sphere (pdf ``1 / (2 pi (1 - cos theta_max))``); irradiance at distance
  ``d`` facing the centre is ``L pi r^2 / d^2``.  Points inside the sphere receive nothing from sampling.
  ``treatAsPoint = true``: a delta point light with the same radiant intensity as the sphere it stands
  for (``I = L pi r^2``, ``L`` normalized by ``4 pi r^2`` when normalize is on), so ``E = I cos / d^2``.
* **RectLight**: ``inputs:width`` (local X) by ``inputs:height`` (local Y), centred in the XY plane,
  emitting from one side along local **-Z**; uniform-area sampled.  ``inputs:texture:file`` on rect
  lights is not supported (a :class:`LightWarning`, emission stays uniform).
* **DiskLight**: ``inputs:radius`` in the XY plane, emitting along local -Z; uniform-area sampled
  (concentric mapping).
* **DomeLight**: radiance ``intensity * 2**exposure * color (* temperature) * texture(direction)``.  The
  lat-long texture (``inputs:texture:file``, ``inputs:texture:format`` ``latlong`` or ``automatic``) is read
  with OpenImageIO (first three channels; one channel is replicated).  Orientation (the OpenEXR
  lat-long convention the schema quotes): **+Y is the top pole**; latitude 0 / longitude 0 is **+Z** (the
  texture's centre faces +Z), longitude +pi/2 is **+X**; the image's left edge is longitude +pi and its
  top row latitude +pi/2.  With ``u = x / width``, ``v = y / height`` measured over the whole image
  (pixel ``i`` covers ``[i, i+1) / width``; OpenEXR puts pixel *centres* on the edges, a difference
  under one pixel), ``lon = pi (1 - 2u)``, ``lat = pi (1/2 - v)`` and the local direction is
  ``(cos lat sin lon, sin lat, cos lat cos lon)``; the dome prim's world rotation then applies.
  ``DomeLight_1`` with ``poleAxis`` "Z" (or "scene" on a Z-up stage) is rotated so the pole is +Z and the
  centre faces -Y, as its schema says.  Importance sampling: a piecewise-constant 2-D distribution over
  the pixels proportional to luminance x sin(theta) (marginal over rows, conditional within a row);
  solid-angle pdf ``p(u, v) / (2 pi^2 sin theta)``.  Nearest-pixel lookup (no filtering) so the pdf and
  the radiance agree exactly.  A texture file that cannot be found gives a :class:`LightWarning` naming
  it and a constant dome of the light's colour; a file that exists but cannot be read, a
  :class:`usdsmits.errors.SmitsError`.  Other texture formats (mirroredBall, angular, cube cross) give a
  warning and a constant dome.
* **ShapingAPI** (cone, focus, IES) is not implemented: a light with it applied gets a warning and is
  used unshaped.  ``inputs:diffuse`` / ``inputs:specular`` multipliers, light linking and light filters
  are ignored.  CylinderLight, GeometryLight, MeshLightAPI / VolumeLightAPI lights and PortalLight are
  skipped with a warning.

Loading: :func:`load_lights` traverses the stage (instance proxies included), applies world transforms
(``UsdGeom.XformCache``), skips prims whose computed visibility is ``invisible``, and appends
:func:`default_dome` (a constant white dome of radiance 1) when the stage has no dome light and
``add_default_dome`` is true.

Vectorized API (``N`` shading points, float64 numpy arrays, world space):

* ``light.sample(points (N,3), u (N,2)) -> (wi (N,3), radiance (N,3), distance (N,), pdf (N,))``:
  ``wi`` unit toward the light; ``radiance`` arriving along ``-wi`` (zero where the sample is not lit,
  e.g. behind a one-sided rect); ``distance`` to the sampled light point (``inf`` for distant and dome);
  ``pdf`` the solid-angle density.  **Delta lights** (distant with angle 0, treatAsPoint sphere) return
  ``pdf = inf`` and ``light.is_delta`` is true; their ``radiance`` is the *irradiance on a surface normal
  to wi* -- the estimator is ``f * cos * radiance`` with no division by the pdf.
* ``light.pdf(points, wi) -> (N,)``: solid-angle density of ``sample`` producing ``wi`` (for MIS); 0 for
  delta lights.
* Area lights are intersected **analytically** by the integrator: ``light.intersect(origins, dirs) ->
  t (N,)`` (``inf`` on a miss; one-sided shapes are hit from both sides) and ``light.radiance(wi)``
  gives the emitted radiance seen along ``-wi`` (zero from the back of a rect or disk).  They are not
  emitter triangles in the :class:`~usdsmits.trace.scene.Scene`.
* Distant lights with ``angle > 0`` and the dome: ``light.radiance(wi)`` for escaped rays (``wi`` is the
  ray direction of the escaped ray, i.e. toward the environment).
"""

from __future__ import annotations

import functools
import math
import os
import warnings

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["Light", "DistantLight", "SphereLight", "PointLight", "RectLight", "DiskLight", "DomeLight",
           "LightWarning", "load_lights", "default_dome", "color_temperature_rgb", "REC709_LUMA"]

REC709_LUMA = np.array([0.2126, 0.7152, 0.0722])
_INV_4PI = 1.0 / (4.0 * math.pi)


class LightWarning(UserWarning):
    """A light feature was ignored or replaced (missing texture, unsupported light type, shaping)."""


# ----------------------------------------------------------------------------------------------
# helpers

def _as_points(points):
    return np.asarray(points, dtype=np.float64).reshape(-1, 3)


def _normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _frame(n):
    """Orthonormal (t, b) around unit vector(s) n (Duff et al. 2017)."""
    n = np.asarray(n, dtype=np.float64)
    sign = np.where(n[..., 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    t = np.stack([1 + sign * n[..., 0] ** 2 * a, sign * b, -sign * n[..., 0]], -1)
    bt = np.stack([b, sign + n[..., 1] ** 2 * a, -n[..., 1]], -1)
    return t, bt


def _sincos(x):
    """(sin x, cos x) as the light kernels compute them (:func:`usdsmits.trace._wavefront.sincos`),
    so a light's own ``sample`` and the integrator's kernels give the same directions."""
    from usdsmits.trace import _wavefront as _wf

    x = np.ascontiguousarray(x, np.float64)
    s, c = np.empty_like(x), np.empty_like(x)
    _wf.sincos_many(x.reshape(-1), s.reshape(-1), c.reshape(-1))
    return s, c


def _sample_cone(axis, cos_max, u):
    """Uniform directions in the cone around unit ``axis`` (3,) or (N,3); returns (N,3)."""
    cos_t = 1.0 - u[:, 0] * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    s_phi, c_phi = _sincos(2 * math.pi * u[:, 1])
    axis = np.broadcast_to(axis, u.shape[:1] + (3,))
    t, b = _frame(axis)
    return (t * (sin_t * c_phi)[:, None] + b * (sin_t * s_phi)[:, None]
            + axis * cos_t[:, None])


def _cone_pdf(cos_max):
    return 1.0 / (2 * math.pi * np.maximum(1.0 - cos_max, 1e-300))


@functools.lru_cache(maxsize=64)
def _blackbody_rgb_raw(kelvin: float):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
        xyz = colour.sd_to_XYZ(colour.sd_blackbody(kelvin))
        m = colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB
    return np.asarray(m, float) @ np.asarray(xyz, float)


def color_temperature_rgb(kelvin: float) -> np.ndarray:
    """Linear Rec.709 colour of a blackbody at ``kelvin`` (clamped to 1000..10000 K), white at 6500 K,
    Rec.709 luminance 1.  See the module docstring."""
    k = float(min(max(kelvin, 1000.0), 10000.0))
    rgb = _blackbody_rgb_raw(round(k, 3)) / _blackbody_rgb_raw(6500.0)
    rgb = np.maximum(rgb, 0.0)
    return rgb / float(REC709_LUMA @ rgb)


def _luminance(rgb):
    return np.asarray(rgb, float)[..., :3] @ REC709_LUMA


# ----------------------------------------------------------------------------------------------
# lights

class Light:
    """Base class.  ``emission`` is the RGB scale ``intensity * 2**exposure * color * temperature``
    after ``normalize``; see the subclasses for their geometry."""

    kind = "light"
    is_delta = False
    is_area = False
    is_infinite = False

    def __init__(self, emission, path=""):
        self.emission = np.asarray(emission, dtype=np.float64).reshape(3)
        self.path = path

    def __repr__(self):
        return f"{type(self).__name__}({self.path!r}, emission={self.emission.tolist()})"

    def _zeros(self, n):
        return np.zeros(n)


class DistantLight(Light):
    """Directional light: ``direction`` is the unit world vector *toward* the light (local +Z)."""

    kind = "distant"
    is_infinite = True

    def __init__(self, emission, direction, angle_deg=0.0, path=""):
        super().__init__(emission, path)
        self.direction = _normalize(np.asarray(direction, float).reshape(3))
        self.angle_deg = float(min(max(angle_deg, 0.0), 360.0))
        self.theta_max = min(math.radians(self.angle_deg) / 2.0, math.pi)
        self.cos_max = math.cos(self.theta_max)
        self.is_delta = self.theta_max <= 0.0

    @staticmethod
    def size_factor(angle_deg):
        th = min(max(math.radians(angle_deg) / 2.0, 0.0), math.pi)
        if th == 0.0:
            return 1.0
        s2 = math.sin(th) ** 2
        return s2 * math.pi if th <= math.pi / 2 else (2.0 - s2) * math.pi

    def sample(self, points, u):
        p = _as_points(points)
        n = len(p)
        u = np.asarray(u, float).reshape(n, 2)
        if self.is_delta:
            wi = np.broadcast_to(self.direction, (n, 3)).copy()
            pdf = np.full(n, np.inf)
        else:
            wi = _sample_cone(self.direction, self.cos_max, u)
            pdf = np.full(n, _cone_pdf(self.cos_max))
        return wi, np.broadcast_to(self.emission, (n, 3)).copy(), np.full(n, np.inf), pdf

    def _inside(self, wi):
        return _normalize(np.asarray(wi, float).reshape(-1, 3)) @ self.direction >= self.cos_max

    def pdf(self, points, wi):
        wi = np.asarray(wi, float).reshape(-1, 3)
        if self.is_delta:
            return np.zeros(len(wi))
        return np.where(self._inside(wi), _cone_pdf(self.cos_max), 0.0)

    def radiance(self, wi):
        """Radiance seen by an escaped ray travelling along ``wi`` (zero for the delta case)."""
        wi = np.asarray(wi, float).reshape(-1, 3)
        if self.is_delta:
            return np.zeros((len(wi), 3))
        return np.where(self._inside(wi)[:, None], self.emission, 0.0)


class PointLight(Light):
    """Delta point light (SphereLight with treatAsPoint); ``emission`` is the radiant intensity
    (irradiance at distance 1 facing it)."""

    kind = "point"
    is_delta = True

    def __init__(self, emission, position, path=""):
        super().__init__(emission, path)
        self.position = np.asarray(position, float).reshape(3)

    def sample(self, points, u):
        p = _as_points(points)
        d = self.position - p
        dist = np.linalg.norm(d, axis=-1)
        wi = _normalize(d)
        inv = np.divide(1.0, dist * dist, out=np.zeros_like(dist), where=dist > 0)
        return wi, self.emission * inv[:, None], dist, np.full(len(p), np.inf)

    def pdf(self, points, wi):
        return np.zeros(len(np.asarray(wi).reshape(-1, 3)))


class SphereLight(Light):
    kind = "sphere"
    is_area = True

    def __init__(self, emission, center, radius, path=""):
        super().__init__(emission, path)
        self.center = np.asarray(center, float).reshape(3)
        self.radius = float(radius)
        self.area = 4 * math.pi * self.radius ** 2

    def _cone(self, p):
        d = self.center - p
        dist2 = np.sum(d * d, axis=-1)
        outside = dist2 > self.radius ** 2
        sin2 = np.where(outside, self.radius ** 2 / np.where(outside, dist2, 1.0), 1.0)
        cos_max = np.sqrt(np.maximum(0.0, 1.0 - sin2))
        return d, dist2, outside, cos_max

    def sample(self, points, u):
        p = _as_points(points)
        n = len(p)
        u = np.asarray(u, float).reshape(n, 2)
        d, dist2, outside, cos_max = self._cone(p)
        axis = _normalize(d)
        wi = _sample_cone(axis, cos_max, u)
        t = self.intersect(p, wi)
        ok = outside & np.isfinite(t)
        t = np.where(ok, t, np.sqrt(dist2))
        radiance = np.where(ok[:, None], self.emission, 0.0)
        pdf = np.where(outside, _cone_pdf(cos_max), 0.0)
        return wi, radiance, t, pdf

    def pdf(self, points, wi):
        p = _as_points(points)
        wi = _normalize(np.asarray(wi, float).reshape(-1, 3))
        d, dist2, outside, cos_max = self._cone(p)
        inside_cone = np.sum(_normalize(d) * wi, axis=-1) >= cos_max
        return np.where(outside & inside_cone, _cone_pdf(cos_max), 0.0)

    def intersect(self, origins, directions):
        o = _as_points(origins)
        dv = _normalize(np.asarray(directions, float).reshape(-1, 3))
        oc = o - self.center
        b = np.sum(oc * dv, axis=-1)
        c = np.sum(oc * oc, axis=-1) - self.radius ** 2
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0, t1 = -b - sq, -b + sq
        t = np.where(t0 > 0, t0, np.where(t1 > 0, t1, np.inf))
        return np.where(disc >= 0, t, np.inf)

    def radiance(self, wi):
        return np.broadcast_to(self.emission, (len(np.asarray(wi).reshape(-1, 3)), 3)).copy()


class _PlanarLight(Light):
    """One-sided planar emitter: ``center``, world axes ``ex``, ``ey`` (half extents for the rect,
    radius vectors for the disk); emits along ``normal`` = normalize(ey x ex) (local -Z)."""

    is_area = True

    def __init__(self, emission, center, ex, ey, path="", z_axis=None):
        super().__init__(emission, path)
        self.center = np.asarray(center, float).reshape(3)
        self.ex = np.asarray(ex, float).reshape(3)
        self.ey = np.asarray(ey, float).reshape(3)
        cr = np.cross(self.ex, self.ey)
        self.normal = -cr / np.linalg.norm(cr)          # local -Z
        if z_axis is not None and float(np.dot(cr, z_axis)) < 0:   # mirrored transform
            self.normal = -self.normal
        self._n_plane = cr / np.linalg.norm(cr)
        # dual basis for plane coordinates of a point
        g = np.array([[self.ex @ self.ex, self.ex @ self.ey], [self.ex @ self.ey, self.ey @ self.ey]])
        self._ginv = np.linalg.inv(g)

    def _surface(self, u):
        raise NotImplementedError

    def _contains(self, a, b):
        raise NotImplementedError

    def sample(self, points, u):
        p = _as_points(points)
        n = len(p)
        u = np.asarray(u, float).reshape(n, 2)
        q = self._surface(u)
        d = q - p
        dist = np.linalg.norm(d, axis=-1)
        wi = _normalize(d)
        cos_l = -(wi @ self.normal)
        lit = (cos_l > 0) & (dist > 0)
        pdf = np.where(lit, dist * dist / (self.area * np.where(lit, cos_l, 1.0)), 0.0)
        radiance = np.where(lit[:, None], self.emission, 0.0)
        return wi, radiance, dist, pdf

    def intersect(self, origins, directions):
        o = _as_points(origins)
        dv = _normalize(np.asarray(directions, float).reshape(-1, 3))
        denom = dv @ self._n_plane
        ok = np.abs(denom) > 1e-12
        t = np.where(ok, ((self.center - o) @ self._n_plane) / np.where(ok, denom, 1.0), np.inf)
        q = o + dv * np.where(np.isfinite(t), t, 0.0)[:, None] - self.center
        ab = np.stack([q @ self.ex, q @ self.ey], -1) @ self._ginv
        hit = ok & (t > 0) & self._contains(ab[:, 0], ab[:, 1])
        return np.where(hit, t, np.inf)

    def pdf(self, points, wi):
        p = _as_points(points)
        wi = _normalize(np.asarray(wi, float).reshape(-1, 3))
        t = self.intersect(p, wi)
        cos_l = -(wi @ self.normal)
        ok = np.isfinite(t) & (cos_l > 0)
        return np.where(ok, np.where(ok, t, 0.0) ** 2 / (self.area * np.where(ok, cos_l, 1.0)), 0.0)

    def radiance(self, wi):
        wi = _normalize(np.asarray(wi, float).reshape(-1, 3))
        front = -(wi @ self.normal) > 0
        return np.where(front[:, None], self.emission, 0.0)


class RectLight(_PlanarLight):
    """``ex``/``ey`` are the world half-extent vectors (local X * width/2, local Y * height/2)."""

    kind = "rect"

    def __init__(self, emission, center, ex, ey, path="", z_axis=None):
        super().__init__(emission, center, ex, ey, path, z_axis)
        self.area = 4.0 * float(np.linalg.norm(np.cross(self.ex, self.ey)))

    def _surface(self, u):
        return self.center + (2 * u[:, :1] - 1) * self.ex + (2 * u[:, 1:2] - 1) * self.ey

    def _contains(self, a, b):
        return (np.abs(a) <= 1.0) & (np.abs(b) <= 1.0)


class DiskLight(_PlanarLight):
    """``ex``/``ey`` are the world radius vectors (local X and Y times the radius)."""

    kind = "disk"

    def __init__(self, emission, center, ex, ey, path="", z_axis=None):
        super().__init__(emission, center, ex, ey, path, z_axis)
        self.area = math.pi * float(np.linalg.norm(np.cross(self.ex, self.ey)))

    def _surface(self, u):
        a, b = 2 * u[:, 0] - 1, 2 * u[:, 1] - 1          # Shirley-Chiu concentric mapping
        use_a = np.abs(a) > np.abs(b)
        r = np.where(use_a, a, b)
        safe_a = np.where(a == 0, 1.0, a)
        safe_b = np.where(b == 0, 1.0, b)
        phi = np.where(use_a, (math.pi / 4) * (b / safe_a), math.pi / 2 - (math.pi / 4) * (a / safe_b))
        phi = np.where((a == 0) & (b == 0), 0.0, phi)
        return self.center + (r * np.cos(phi))[:, None] * self.ex + (r * np.sin(phi))[:, None] * self.ey

    def _contains(self, a, b):
        return a * a + b * b <= 1.0


class DomeLight(Light):
    """Environment light.  ``texture`` (H, W, 3) float lat-long image or None (constant);
    ``to_local`` (3,3) maps world row vectors to the dome's texture frame (``d_local = d_world @ to_local``)."""

    kind = "dome"
    is_infinite = True

    def __init__(self, emission, texture=None, to_local=None, path="", texture_file=""):
        super().__init__(emission, path)
        self.to_local = np.eye(3) if to_local is None else np.asarray(to_local, float).reshape(3, 3)
        self.texture_file = texture_file
        self.texture = None
        if texture is not None:
            tex = np.asarray(texture, dtype=np.float64)
            if tex.ndim == 2:
                tex = tex[:, :, None]
            if tex.shape[2] < 3:
                tex = np.repeat(tex[:, :, :1], 3, axis=2)
            self.texture = np.ascontiguousarray(np.maximum(tex[:, :, :3], 0.0))
            self._build_distribution()

    # -- texture distribution
    def _build_distribution(self):
        h, w, _ = self.texture.shape
        self.height, self.width = h, w
        theta = (np.arange(h) + 0.5) / h * math.pi
        f = _luminance(self.texture) * np.sin(theta)[:, None]
        if not np.any(f > 0):
            f = np.broadcast_to(np.sin(theta)[:, None], (h, w)).copy()
        self._f = f
        row = f.sum(axis=1)
        self._total = float(row.sum())
        self._row_cdf = np.concatenate([[0.0], np.cumsum(row)]) / self._total
        with np.errstate(invalid="ignore", divide="ignore"):
            cond = np.cumsum(f, axis=1) / row[:, None]
        cond = np.where(row[:, None] > 0, cond, (np.arange(1, w + 1) / w)[None, :])
        self._col_cdf = np.concatenate([np.zeros((h, 1)), cond], axis=1)
        self._col_cdf[:, -1] = 1.0
        self._row_cdf[-1] = 1.0
        # the record the numba kernels of usdsmits.trace._wavefront read (the integrator's and ours)
        from usdsmits.trace import _wavefront as _wf
        self._record = _wf.dome_record(self.to_local, self._row_cdf, self._col_cdf, self._f, self.texture)
        self._par = np.zeros((1, _wf.LIGHT_PARAMS))
        self._par[0, :3] = self.emission
        self._par[0, 3:7] = (0, w, h, self._total)

    def _to_world(self, d_local):
        # to_local is orthonormal (rotation), so its inverse is its transpose
        return _normalize(d_local @ self.to_local.T)

    @staticmethod
    def _dir_from_uv(u, v):
        s_lat, cl = _sincos(math.pi * (0.5 - v))
        s_lon, c_lon = _sincos(math.pi * (1 - 2 * u))
        return np.stack([cl * s_lon, s_lat, cl * c_lon], -1)

    @staticmethod
    def _uv_from_dir(d):
        lat = np.arcsin(np.clip(d[:, 1], -1.0, 1.0))
        lon = np.arctan2(d[:, 0], d[:, 2])
        u = (1 - lon / math.pi) / 2
        v = 0.5 - lat / math.pi
        return u, v

    def _pixel(self, u, v):
        x = np.clip((u * self.width).astype(np.int64), 0, self.width - 1)
        y = np.clip((v * self.height).astype(np.int64), 0, self.height - 1)
        return x, y

    def local_direction(self, wi):
        return _normalize(np.asarray(wi, float).reshape(-1, 3) @ self.to_local)

    def _eval(self, wi):
        from usdsmits.trace import _wavefront as _wf
        wi = np.ascontiguousarray(np.asarray(wi, float).reshape(-1, 3))
        le = np.empty((len(wi), 3))
        pdf = np.empty(len(wi))
        _wf.dome_tex_eval_many(self._par, self._record, wi, le, pdf)
        return le, pdf

    def radiance(self, wi):
        """Radiance arriving from direction ``wi`` (the escaped ray's direction)."""
        wi = np.asarray(wi, float).reshape(-1, 3)
        if self.texture is None:
            return np.broadcast_to(self.emission, (len(wi), 3)).copy()
        # nearest pixel of (u, v) = _uv_from_dir(local_direction(wi)), times the emission
        return self._eval(wi)[0]

    def sample(self, points, u):
        p = _as_points(points)
        n = len(p)
        u = np.asarray(u, float).reshape(n, 2)
        if self.texture is None:
            z = 1 - 2 * u[:, 0]
            r = np.sqrt(np.maximum(0.0, 1 - z * z))
            s_phi, c_phi = _sincos(2 * math.pi * u[:, 1])
            wi = np.stack([r * c_phi, r * s_phi, z], -1)
            return (wi, np.broadcast_to(self.emission, (n, 3)).copy(), np.full(n, np.inf),
                    np.full(n, _INV_4PI))
        # the kernel of the integrator (usdsmits.trace._wavefront.dome_tex_sample): the row from
        # _row_cdf, the column from the row's _col_cdf, continuous within the pixel; the direction
        # _to_world(_dir_from_uv(u, v)); pdf p(u, v) / (2 pi^2 sin theta), p(u, v) = _f w h / total
        from usdsmits.trace import _wavefront as _wf
        wi = np.empty((n, 3))
        radiance = np.empty((n, 3))
        pdf = np.empty(n)
        _wf.dome_tex_sample_many(self._par, self._record, np.ascontiguousarray(u), wi, radiance, pdf)
        return wi, radiance, np.full(n, np.inf), pdf

    def pdf(self, points, wi):
        wi = np.asarray(wi, float).reshape(-1, 3)
        if self.texture is None:
            return np.full(len(wi), _INV_4PI)
        return self._eval(wi)[1]


def default_dome(intensity: float = 1.0, color=(1.0, 1.0, 1.0)) -> DomeLight:
    """A constant dome (no texture) of radiance ``intensity * color``; white radiance 1 by default."""
    return DomeLight(float(intensity) * np.asarray(color, float), None, path="<default dome>")


# ----------------------------------------------------------------------------------------------
# USD

def _get(prim, name, time, default):
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue() and not attr.HasFallbackValue():
        return default
    v = attr.Get(time)
    return default if v is None else v


def _read_latlong(path: str):
    import OpenImageIO as oiio
    buf = oiio.ImageBuf(path)
    if buf.has_error:
        raise SmitsError(f"{path}: dome texture could not be read: {buf.geterror().strip()}")
    pixels = buf.get_pixels(oiio.FLOAT)
    if pixels is None or buf.has_error:
        raise SmitsError(f"{path}: dome texture could not be read: {buf.geterror().strip()}")
    return np.asarray(pixels, dtype=np.float64).reshape(buf.spec().height, buf.spec().width, -1)


def _resolve_asset(prim, attr_name, time):
    attr = prim.GetAttribute(attr_name)
    if not attr or not attr.HasAuthoredValue():
        return None, None
    asset = attr.Get(time)
    if asset is None or not asset.path:
        return None, None
    resolved = asset.resolvedPath
    if not resolved:
        # anchor to the layer that authored it, for a readable message and non-resolver files
        authored = asset.path
        for spec in attr.GetPropertyStack(time):
            layer_path = spec.layer.realPath
            if layer_path:
                authored = os.path.normpath(os.path.join(os.path.dirname(layer_path), asset.path))
                break
        return None, authored
    return resolved, asset.path


def _emission(prim, time, size_factor):
    intensity = float(_get(prim, "inputs:intensity", time, 1.0))
    exposure = float(_get(prim, "inputs:exposure", time, 0.0))
    color = np.asarray(_get(prim, "inputs:color", time, (1.0, 1.0, 1.0)), float)
    e = intensity * 2.0 ** exposure * color
    if bool(_get(prim, "inputs:enableColorTemperature", time, False)):
        e = e * color_temperature_rgb(float(_get(prim, "inputs:colorTemperature", time, 6500.0)))
    if bool(_get(prim, "inputs:normalize", time, False)) and size_factor is not None:
        if size_factor <= 0:
            return np.zeros(3)
        e = e / size_factor
    return e


def _mean_scale(m3):
    return float(np.mean(np.linalg.norm(m3, axis=1)))


def load_lights(stage, time=None, add_default_dome: bool = True) -> list[Light]:
    """All supported UsdLux lights of ``stage`` in world space (see the module docstring)."""
    from pxr import Usd, UsdGeom, UsdLux
    time = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    xf = UsdGeom.XformCache(time)
    lights: list[Light] = []
    has_dome = False
    source = stage.GetRootLayer().identifier
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if not prim.HasAPI(UsdLux.LightAPI):
            continue
        path = str(prim.GetPath())
        img = UsdGeom.Imageable(prim)
        if img and img.ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        m = np.array(xf.GetLocalToWorldTransform(prim), dtype=np.float64)
        m3, origin = m[:3, :3], m[3, :3]
        if prim.HasAPI(UsdLux.ShapingAPI):
            warnings.warn(f"{source}: {path}: UsdLux ShapingAPI is not supported; light used unshaped",
                          LightWarning, stacklevel=2)
        if prim.IsA(UsdLux.DistantLight):
            angle = float(_get(prim, "inputs:angle", time, 0.53))
            e = _emission(prim, time, DistantLight.size_factor(angle))
            lights.append(DistantLight(e, m3[2], angle, path))
        elif prim.IsA(UsdLux.SphereLight):
            r = float(_get(prim, "inputs:radius", time, 0.5)) * _mean_scale(m3)
            area = 4 * math.pi * r * r
            e = _emission(prim, time, area)
            if bool(_get(prim, "treatAsPoint", time, False)):
                lights.append(PointLight(e * math.pi * r * r, origin, path))
            elif r > 0:
                lights.append(SphereLight(e, origin, r, path))
        elif prim.IsA(UsdLux.RectLight):
            w = float(_get(prim, "inputs:width", time, 1.0))
            h = float(_get(prim, "inputs:height", time, 1.0))
            ex, ey = m3[0] * (w / 2), m3[1] * (h / 2)
            area = 4.0 * float(np.linalg.norm(np.cross(ex, ey)))
            if area <= 0:
                continue
            if _resolve_asset(prim, "inputs:texture:file", time) != (None, None):
                warnings.warn(f"{source}: {path}: RectLight inputs:texture:file is not supported; "
                              "emission is uniform", LightWarning, stacklevel=2)
            lights.append(RectLight(_emission(prim, time, area), origin, ex, ey, path, m3[2]))
        elif prim.IsA(UsdLux.DiskLight):
            r = float(_get(prim, "inputs:radius", time, 0.5))
            ex, ey = m3[0] * r, m3[1] * r
            area = math.pi * float(np.linalg.norm(np.cross(ex, ey)))
            if area <= 0:
                continue
            lights.append(DiskLight(_emission(prim, time, area), origin, ex, ey, path, m3[2]))
        elif prim.IsA(UsdLux.DomeLight) or prim.GetTypeName() == "DomeLight_1":
            has_dome = True
            lights.append(_load_dome(prim, time, m3, stage, source, path))
        else:
            warnings.warn(f"{source}: {path}: light type {prim.GetTypeName() or 'LightAPI'} is not "
                          "supported; skipped", LightWarning, stacklevel=2)
    if add_default_dome and not has_dome:
        lights.append(default_dome())
    return lights


def _load_dome(prim, time, m3, stage, source, path):
    from pxr import UsdGeom
    e = _emission(prim, time, None)
    rot = _normalize(m3)                     # rows: world images of local axes, scale removed
    to_local = rot.T                         # d_local = d_world @ R^T for a rotation R
    if prim.GetTypeName() == "DomeLight_1":
        pole = str(_get(prim, "poleAxis", time, "scene"))
        if pole == "Z" or (pole == "scene" and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z):
            # Z-up dome: texture frame Y (pole) -> world Z, texture +Z (centre) -> world -Y
            zup = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])   # rows: images of local x, y, z
            to_local = (zup @ rot).T
    fmt = str(_get(prim, "inputs:texture:format", time, "automatic"))
    resolved, authored = _resolve_asset(prim, "inputs:texture:file", time)
    if resolved is None and authored is None:
        return DomeLight(e, None, to_local, path)
    if resolved is None or not os.path.exists(resolved):
        warnings.warn(f"{source}: {path}: dome texture {authored or resolved} not found; using a constant "
                      "dome of the light's colour", LightWarning, stacklevel=3)
        return DomeLight(e, None, to_local, path, texture_file=authored or resolved)
    if fmt not in ("latlong", "automatic"):
        warnings.warn(f"{source}: {path}: dome texture format {fmt!r} is not supported (latlong only); "
                      "using a constant dome of the light's colour", LightWarning, stacklevel=3)
        return DomeLight(e, None, to_local, path, texture_file=resolved)
    tex = _read_latlong(resolved)
    return DomeLight(e, tex, to_local, path, texture_file=resolved)
