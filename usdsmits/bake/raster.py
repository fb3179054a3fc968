"""UV rasterization of a mesh for baking: texel centers on the real surface (DESIGN.md section 7).

:func:`rasterize` walks one mesh (one :class:`usdsmits.trace.MeshInfo`, or a triangle range) of a
:class:`usdsmits.trace.Scene` in UV space and returns, per UDIM tile, every covered texel with the
surface point it bakes: triangle, barycentrics, world position, shading frame, st and footprints.

Conventions
-----------

* **Tiles.**  UDIM numbering as ``UsdUVTexture`` resolves ``<UDIM>``: texel st in tile
  ``1001 + floor(s) + 10 * floor(t)`` for ``0 <= floor(s) < 10`` and ``0 <= floor(t) < 10`` (tiles
  1001..1100).  Every tile has the same ``resolution`` (``int`` for square, or ``(width, height)``).
  A tile appears in the result only when at least one texel of it is covered.  st outside
  ``[0, 10] x [0, 10]`` is an error naming the mesh (no wrapping: a baked texture must not silently
  alias two parts of the surface).  Triangles straddling tile borders are clipped per tile (each tile
  gets the texels of the part of the triangle inside it; barycentrics always refer to the whole
  triangle).
* **Texel centers and image rows.**  USD st has its origin at the bottom-left of the image;
  OpenImageIO (like every image file) stores row 0 at the *top*.  Texel ``(row, col)`` of tile
  ``(tu, tv)`` (``tu = (tile - 1001) % 10``, ``tv = (tile - 1001) // 10``) has its center at
  ``s = tu + (col + 0.5) / width``, ``t = tv + 1 - (row + 0.5) / height``; so row 0 is ``t = tv + 1``
  (top) and an ``(height, width, C)`` array indexed ``[row, col]`` can be written with
  ``ImageBuf``/``ImageOutput`` as it is and read back by ``UsdUVTexture`` (whose lookups use
  ``t' = 1 - t``, see :mod:`usdsmits.patterns.texture`).
* **Conservative coverage.**  A texel is covered by a triangle when its closed square
  ``[col, col+1] x [j, j+1]`` (texel units, ``j = height - 1 - row``) overlaps the triangle's UV
  footprint with positive area (separating-axis test on the two box axes and the three edge
  normals; a square that only touches an edge or a corner is not covered).  So a sliver much thinner
  than a texel still covers every texel it passes through.
* **Which triangle wins a texel.**  The triangle containing the texel *center* wins (center on a
  shared edge: the lower triangle id, so shared edges are deterministic); when no triangle contains
  the center, the one *nearest* the center (Euclidean distance in texel units from the center to the
  triangle) wins, ties to the lower id.  Overlapping UVs (several triangles containing a center):
  the lowest triangle id wins, and the overlap is reported (below).
* **Barycentrics.**  Embree's ``(u, v)``: ``p = (1 - u - v) P0 + u P1 + v P2``.  For a texel whose
  center lies outside its triangle they are those of the point of the triangle nearest the center
  (clamped onto the triangle, so attributes never extrapolate); ``inside`` says which texels had
  their center in the triangle.  ``st`` is the st of that (possibly clamped) sample point.
* **Frames.**  ``normal`` is the interpolated corner normal, normalized; ``tangent`` the interpolated
  corner tangent made orthonormal to it (Gram-Schmidt); ``bitangent = w * cross(normal, tangent)``
  with ``w`` the sign of the interpolated tangent ``w`` (the glTF / :mod:`usdsmits.trace.scene`
  convention).
* **Footprints.**  One texel step: ``dst_dx = (1/width, 0)`` and ``dst_dy = (0, 1/height)`` (``y``
  is +t, i.e. one row *up* in the image); ``dpdx = dP/ds / width`` and ``dpdy = dP/dt / height``,
  the world-space position change over one texel step (constant per triangle, from the triangle's
  UV Jacobian), for filter widths and normal-variance estimates.

Overlap detection
-----------------

A texel is *overlapped* when its center lies strictly inside (farther than
:data:`INSIDE_TOLERANCE` texels from every edge) two or more triangles of the mesh.  Triangles that
share an edge in UV (continuous charts) never count: a center is at most on their common edge,
never strictly inside both.  Folded charts, mirrored or stacked UV islands do count.  The report
gives ``overlap_texels`` and ``overlap_share`` (overlapped / covered texels over all tiles), and when
the share exceeds ``overlap_threshold`` (default :data:`OVERLAP_WARN_SHARE`, 0.1 %) a
:class:`BakeWarning` names the file, the mesh and the share.

Degenerate triangles
--------------------

Triangles with zero UV area (``|2 * area| <= 1e-10 * longest edge^2`` in st, or a zero edge) or
zero world area (``|2 * area| <= 1e-12 * scale^2`` as the scene loader uses) are skipped and
counted in the report (``degenerate_uv``, ``degenerate_3d``).

Meshes without UVs
------------------

:class:`usdsmits.errors.SmitsError` on one line naming the source file and the mesh prim path,
unless ``auto_uv=True``: then :func:`usdsmits.bake.unwrap.auto_unwrap` (xatlas) makes a chart atlas
in tile 1001, tangents are recomputed from it, and the new corner st and tangents are returned on
the :class:`Raster` (``st``, ``tangents``) so the standin can author them.

Dilation
--------

:func:`dilate` pushes the values of edge texels outward ring by ring (each new texel the mean of its
already-filled 8-neighbours), leaving covered texels bit-for-bit unchanged, so that the background
never bleeds into the charts through bilinear filtering and MIP levels.  :func:`default_padding`
gives the ring count for a resolution (see there).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numba
import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["rasterize", "Raster", "TileRaster", "RasterReport", "BakeWarning", "dilate",
           "default_padding", "udim_tile", "tile_origin", "OVERLAP_WARN_SHARE", "INSIDE_TOLERANCE",
           "UDIM_FIRST", "UDIM_LAST"]

UDIM_FIRST = 1001
UDIM_LAST = 1100
OVERLAP_WARN_SHARE = 1e-3       # warn when more than 0.1 % of the covered texels are overlapped
INSIDE_TOLERANCE = 1e-6         # texels: a center this close to an edge is not "strictly inside"
_COVER_EPS = 1e-7               # texels: squares that overlap by less than this only touch
_UV_DEGENERATE = 1e-10
_POS_DEGENERATE = 1e-12


class BakeWarning(UserWarning):
    """Something in the input makes the bake lossy (overlapping UVs, ...)."""


def udim_tile(s: float, t: float) -> int:
    """UDIM tile number of the st point ``(s, t)`` (tiles 1001..1100; raises outside them)."""
    u, v = math.floor(s), math.floor(t)
    if not (0 <= u < 10 and 0 <= v < 10):
        raise SmitsError(f"st ({s}, {t}) is outside the UDIM tiles 1001-1100")
    return UDIM_FIRST + u + 10 * v


def tile_origin(tile: int) -> tuple[int, int]:
    """``(s, t)`` of the bottom-left corner of a UDIM tile."""
    if not (UDIM_FIRST <= tile <= UDIM_LAST):
        raise SmitsError(f"UDIM tile {tile} outside 1001-1100")
    k = tile - UDIM_FIRST
    return k % 10, k // 10


def default_padding(resolution, mip_levels: int | None = None) -> int:
    """Dilation rings for a bake: ``2 ** mip_levels`` when the MIP levels that must stay clean are
    given, else ``resolution / 128`` clamped to 4..16 texels (512 -> 4, 1024 -> 8, >= 2048 -> 16).

    At MIP level ``L`` one texel averages ``2^L x 2^L`` base texels and a bilinear lookup reads one
    more texel around it, so ``2^L`` rings of padding keep levels ``0 .. L-1`` (and bilinear lookups
    in them) free of background; the default keeps levels 0..2 clean at 512 and 0..3 at >= 2048,
    the levels a standin is seen at before charts shrink below a few texels anyway.
    """
    if mip_levels is not None:
        return int(2 ** max(int(mip_levels), 0))
    res = max(resolution) if isinstance(resolution, (tuple, list)) else int(resolution)
    return int(min(16, max(4, res // 128)))


# ----------------------------------------------------------------------------------------------
# results

@dataclass
class RasterReport:
    mesh: str
    source: str
    triangles: int
    rasterized: int                  # triangles that went through the rasterizer
    degenerate_uv: int
    degenerate_3d: int
    covered_texels: int              # over all tiles
    inside_texels: int               # covered texels whose center lies in their triangle
    overlap_texels: int
    overlap_share: float
    tiles: list[int] = field(default_factory=list)
    auto_uv: bool = False

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TileRaster:
    """The covered texels of one UDIM tile, as flat arrays in row-major image order (row 0 = top)."""
    tile: int
    width: int
    height: int
    row: np.ndarray          # (N,) int32 image row, 0 = top (t = tv + 1)
    col: np.ndarray          # (N,) int32
    triangle: np.ndarray     # (N,) int32 scene triangle index
    bary: np.ndarray         # (N, 2) float32 Embree (u, v)
    inside: np.ndarray       # (N,) bool: texel center inside its triangle (else clamped sample)
    position: np.ndarray     # (N, 3) float32 world
    normal: np.ndarray       # (N, 3) float32
    tangent: np.ndarray      # (N, 3) float32
    bitangent: np.ndarray    # (N, 3) float32
    st: np.ndarray           # (N, 2) float32 st of the sample point (absolute, with the tile offset)
    dpdx: np.ndarray         # (N, 3) float32 world position change over one texel in +s
    dpdy: np.ndarray         # (N, 3) float32 ... over one texel in +t (one row up)
    overlap: np.ndarray      # (N,) bool: center strictly inside 2+ triangles

    @property
    def count(self) -> int:
        return int(self.row.shape[0])

    @property
    def origin(self) -> tuple[int, int]:
        return tile_origin(self.tile)

    @property
    def dst_dx(self) -> np.ndarray:
        return np.array([1.0 / self.width, 0.0], np.float32)

    @property
    def dst_dy(self) -> np.ndarray:
        return np.array([0.0, 1.0 / self.height], np.float32)

    @property
    def mask(self) -> np.ndarray:
        """``(height, width)`` bool coverage."""
        m = np.zeros((self.height, self.width), bool)
        m[self.row, self.col] = True
        return m

    @property
    def flat_index(self) -> np.ndarray:
        return self.row.astype(np.int64) * self.width + self.col

    def texel_st(self) -> np.ndarray:
        """st of the texel centers (not clamped), ``(N, 2)`` float64."""
        tu, tv = self.origin
        return np.stack([tu + (self.col + 0.5) / self.width, tv + 1.0 - (self.row + 0.5) / self.height], axis=1)

    def image(self, values, fill=0.0, dtype=np.float32) -> np.ndarray:
        """Scatter per-texel ``values`` (``(N,)`` or ``(N, C)``) into a ``(height, width, C)`` image."""
        values = np.asarray(values)
        if values.shape[0] != self.count:
            raise SmitsError(f"tile {self.tile}: {values.shape[0]} values for {self.count} texels")
        vals = values.reshape(self.count, -1)
        img = np.full((self.height, self.width, vals.shape[1]), fill, dtype)
        if np.dtype(dtype) in (np.float32, np.float64) and vals.dtype in (np.float32, np.float64) and self.count:
            _scatter_rows(img.reshape(-1, vals.shape[1]), np.ascontiguousarray(self.row),
                          np.ascontiguousarray(self.col), self.width, np.ascontiguousarray(vals))
        else:
            img[self.row, self.col] = vals
        return img


@dataclass
class Raster:
    """Per-tile rasters of one mesh; ``raster[1001]`` is a :class:`TileRaster`."""
    mesh: str
    source: str
    first: int
    count: int
    width: int
    height: int
    uv_name: str | None
    tiles: dict[int, TileRaster]
    report: RasterReport
    st: np.ndarray | None = None         # (count, 3, 2) corner st made by auto_uv (None: the scene's)
    tangents: np.ndarray | None = None   # (count, 3, 4) tangents recomputed for auto_uv st

    def __getitem__(self, tile: int) -> TileRaster:
        return self.tiles[tile]

    def __iter__(self):
        return iter(sorted(self.tiles))

    def __len__(self) -> int:
        return len(self.tiles)

    @property
    def covered_texels(self) -> int:
        return sum(t.count for t in self.tiles.values())


# ----------------------------------------------------------------------------------------------
# kernels

@numba.njit(cache=True, nogil=True)
def _scatter_rows(img, row, col, width, vals):
    """``img[row * width + col] = vals`` (the numpy cast of each value to the image's dtype)."""
    for i in range(row.shape[0]):
        q = np.int64(row[i]) * width + col[i]
        for k in range(vals.shape[1]):
            img[q, k] = vals[i, k]


@numba.njit(cache=True, inline="always")
def _closest_bary(px, py, ax, ay, bx, by, cx, cy):
    """Barycentrics (weights of b and c) of the point of triangle abc nearest p (Ericson 5.1.5)."""
    abx, aby = bx - ax, by - ay
    acx, acy = cx - ax, cy - ay
    apx, apy = px - ax, py - ay
    d1 = abx * apx + aby * apy
    d2 = acx * apx + acy * apy
    if d1 <= 0.0 and d2 <= 0.0:
        return 0.0, 0.0
    bpx, bpy = px - bx, py - by
    d3 = abx * bpx + aby * bpy
    d4 = acx * bpx + acy * bpy
    if d3 >= 0.0 and d4 <= d3:
        return 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return d1 / (d1 - d3), 0.0
    cpx, cpy = px - cx, py - cy
    d5 = abx * cpx + aby * cpy
    d6 = acx * cpx + acy * cpy
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return 0.0, d2 / (d2 - d6)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 1.0 - w, w
    denom = 1.0 / (va + vb + vc)
    return vb * denom, vc * denom


@numba.njit(cache=True)
def _raster_pass(x, y, width, height, best_d2, best_tri, inside_count):
    """Conservative scan of triangles (texel coordinates x, y of the tile; y up) into the tile.

    best_d2 / best_tri / inside_count are flat (height * width) arrays in image order (row 0 top).
    """
    n = x.shape[0]
    for t in range(n):
        x0, x1, x2 = x[t, 0], x[t, 1], x[t, 2]
        y0, y1, y2 = y[t, 0], y[t, 1], y[t, 2]
        area2 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        sgn = 1.0 if area2 > 0.0 else -1.0
        # edge k: from vertex k to k+1, E = A x + B y + C, positive inside
        a0, b0 = -sgn * (y1 - y0), sgn * (x1 - x0)
        a1, b1 = -sgn * (y2 - y1), sgn * (x2 - x1)
        a2, b2 = -sgn * (y0 - y2), sgn * (x0 - x2)
        c0 = -(a0 * x0 + b0 * y0)
        c1 = -(a1 * x1 + b1 * y1)
        c2 = -(a2 * x2 + b2 * y2)
        l0 = math.sqrt(a0 * a0 + b0 * b0)
        l1 = math.sqrt(a1 * a1 + b1 * b1)
        l2 = math.sqrt(a2 * a2 + b2 * b2)
        h0 = 0.5 * (abs(a0) + abs(b0)) - 1e-7 * l0
        h1 = 0.5 * (abs(a1) + abs(b1)) - 1e-7 * l1
        h2 = 0.5 * (abs(a2) + abs(b2)) - 1e-7 * l2
        s0, s1, s2 = 1e-6 * l0, 1e-6 * l1, 1e-6 * l2
        xmin = min(x0, min(x1, x2))
        xmax = max(x0, max(x1, x2))
        ymin = min(y0, min(y1, y2))
        ymax = max(y0, max(y1, y2))
        i_lo = max(0, int(math.floor(xmin)))
        i_hi = min(width - 1, int(math.ceil(xmax)) - 1)
        j_lo = max(0, int(math.floor(ymin)))
        j_hi = min(height - 1, int(math.ceil(ymax)) - 1)
        for j in range(j_lo, j_hi + 1):
            cy = j + 0.5
            row = (height - 1 - j) * width
            for i in range(i_lo, i_hi + 1):
                cx = i + 0.5
                e0 = a0 * cx + b0 * cy + c0
                if e0 + h0 <= 0.0:
                    continue
                e1 = a1 * cx + b1 * cy + c1
                if e1 + h1 <= 0.0:
                    continue
                e2 = a2 * cx + b2 * cy + c2
                if e2 + h2 <= 0.0:
                    continue
                idx = row + i
                if e0 >= 0.0 and e1 >= 0.0 and e2 >= 0.0:
                    d2 = 0.0
                    if e0 > s0 and e1 > s1 and e2 > s2 and inside_count[idx] < 255:
                        inside_count[idx] += 1
                else:
                    u, v = _closest_bary(cx, cy, x0, y0, x1, y1, x2, y2)
                    qx = x0 + u * (x1 - x0) + v * (x2 - x0)
                    qy = y0 + u * (y1 - y0) + v * (y2 - y0)
                    d2 = (qx - cx) * (qx - cx) + (qy - cy) * (qy - cy)
                if d2 < best_d2[idx]:
                    best_d2[idx] = d2
                    best_tri[idx] = t


@numba.njit(cache=True, parallel=True)
def _texel_attributes(flat, tri, width, height, x, y, pos, nrm, tan, st, dpds, dpdt,
                      bary, o_pos, o_nrm, o_tan, o_bit, o_st, o_dpdx, o_dpdy):
    n = flat.shape[0]
    inv_w = 1.0 / width
    inv_h = 1.0 / height
    for k in numba.prange(n):
        t = tri[k]
        r = flat[k] // width
        i = flat[k] - r * width
        j = height - 1 - r
        u, v = _closest_bary(i + 0.5, j + 0.5, x[t, 0], y[t, 0], x[t, 1], y[t, 1], x[t, 2], y[t, 2])
        w0 = 1.0 - u - v
        bary[k, 0] = u
        bary[k, 1] = v
        for c in range(3):
            o_pos[k, c] = w0 * pos[t, 0, c] + u * pos[t, 1, c] + v * pos[t, 2, c]
            o_dpdx[k, c] = dpds[t, c] * inv_w
            o_dpdy[k, c] = dpdt[t, c] * inv_h
        for c in range(2):
            o_st[k, c] = w0 * st[t, 0, c] + u * st[t, 1, c] + v * st[t, 2, c]
        nx = w0 * nrm[t, 0, 0] + u * nrm[t, 1, 0] + v * nrm[t, 2, 0]
        ny = w0 * nrm[t, 0, 1] + u * nrm[t, 1, 1] + v * nrm[t, 2, 1]
        nz = w0 * nrm[t, 0, 2] + u * nrm[t, 1, 2] + v * nrm[t, 2, 2]
        ln = math.sqrt(nx * nx + ny * ny + nz * nz)
        if ln > 0.0:
            nx, ny, nz = nx / ln, ny / ln, nz / ln
        else:
            nx, ny, nz = nrm[t, 0, 0], nrm[t, 0, 1], nrm[t, 0, 2]
        tx = w0 * tan[t, 0, 0] + u * tan[t, 1, 0] + v * tan[t, 2, 0]
        ty = w0 * tan[t, 0, 1] + u * tan[t, 1, 1] + v * tan[t, 2, 1]
        tz = w0 * tan[t, 0, 2] + u * tan[t, 1, 2] + v * tan[t, 2, 2]
        tw = w0 * tan[t, 0, 3] + u * tan[t, 1, 3] + v * tan[t, 2, 3]
        d = tx * nx + ty * ny + tz * nz
        tx, ty, tz = tx - d * nx, ty - d * ny, tz - d * nz
        lt = math.sqrt(tx * tx + ty * ty + tz * tz)
        if lt <= 1e-12:     # any perpendicular
            if abs(nx) < 0.9:
                tx, ty, tz = 1.0 - nx * nx, -nx * ny, -nx * nz
            else:
                tx, ty, tz = -ny * nx, 1.0 - ny * ny, -ny * nz
            lt = math.sqrt(tx * tx + ty * ty + tz * tz)
        tx, ty, tz = tx / lt, ty / lt, tz / lt
        sw = -1.0 if tw < 0.0 else 1.0
        o_nrm[k, 0], o_nrm[k, 1], o_nrm[k, 2] = nx, ny, nz
        o_tan[k, 0], o_tan[k, 1], o_tan[k, 2] = tx, ty, tz
        o_bit[k, 0] = sw * (ny * tz - nz * ty)
        o_bit[k, 1] = sw * (nz * tx - nx * tz)
        o_bit[k, 2] = sw * (nx * ty - ny * tx)


@numba.njit(cache=True, nogil=True)
def _dilate_kernel(img, filled, rings):
    h, w, nc = img.shape
    cur = filled.copy()
    acc = np.zeros(nc, np.float64)
    new_r = np.empty(h * w, np.int64)
    new_c = np.empty(h * w, np.int64)
    for _ in range(rings):
        m = 0
        for r in range(h):
            for c in range(w):
                if cur[r, c]:
                    continue
                cnt = 0
                for k in range(nc):
                    acc[k] = 0.0
                for dr in range(-1, 2):
                    rr = r + dr
                    if rr < 0 or rr >= h:
                        continue
                    for dc in range(-1, 2):
                        cc = c + dc
                        if cc < 0 or cc >= w or not cur[rr, cc]:
                            continue
                        cnt += 1
                        for k in range(nc):
                            acc[k] += img[rr, cc, k]
                if cnt > 0:
                    for k in range(nc):
                        img[r, c, k] = acc[k] / cnt
                    new_r[m] = r
                    new_c[m] = c
                    m += 1
        if m == 0:
            break
        for q in range(m):
            cur[new_r[q], new_c[q]] = True
    return cur


@numba.njit(cache=True, nogil=True)
def _dilate_band(img, mask, rings, out):
    """:func:`_dilate_kernel`'s rings, visiting only the band being filled (not the whole image per
    ring): ``img`` (H, W, C) float32 or float64 is read, ``out`` (a copy of it) gets the dilated
    texels.  Dilated values are kept in float64 until the end, neighbours are summed in the same
    order and each ring reads only the texels filled before it, so the result is the float64
    kernel's, rounded once.  Returns the filled mask."""
    h, w, nc = img.shape
    # state: -1 covered; s >= 1 dilated (slot s - 1); 0 untouched; <= -2 queued for ring -state - 2
    state = np.zeros((h, w), np.int32)
    uncovered = 0
    for r in range(h):
        for c in range(w):
            if mask[r, c]:
                state[r, c] = -1
            else:
                uncovered += 1
    vals = np.empty((max(uncovered, 1), nc), np.float64)
    slot_ring = np.empty(max(uncovered, 1), np.int32)
    cand = np.empty(max(uncovered, 1), np.int32)
    nxt = np.empty(max(uncovered, 1), np.int32)
    acc = np.zeros(nc, np.float64)
    ncand = 0
    if rings > 0:
        for r in range(h):
            for c in range(w):
                if state[r, c] != 0:
                    continue
                hit = False
                for dr in range(-1, 2):
                    rr = r + dr
                    if rr < 0 or rr >= h:
                        continue
                    for dc in range(-1, 2):
                        cc = c + dc
                        if cc >= 0 and cc < w and state[rr, cc] == -1:
                            hit = True
                if hit:
                    state[r, c] = -2
                    cand[ncand] = r * w + c
                    ncand += 1
    nslot = 0
    for ring in range(rings):
        if ncand == 0:
            break
        first = nslot
        for q in range(ncand):
            r = cand[q] // w
            c = cand[q] - r * w
            cnt = 0
            for k in range(nc):
                acc[k] = 0.0
            for dr in range(-1, 2):
                rr = r + dr
                if rr < 0 or rr >= h:
                    continue
                for dc in range(-1, 2):
                    cc = c + dc
                    if cc < 0 or cc >= w:
                        continue
                    sv = state[rr, cc]
                    if sv == -1:
                        cnt += 1
                        for k in range(nc):
                            acc[k] += np.float64(img[rr, cc, k])
                    elif sv >= 1 and slot_ring[sv - 1] < ring:
                        cnt += 1
                        for k in range(nc):
                            acc[k] += vals[sv - 1, k]
            # every candidate touches a texel filled before this ring
            for k in range(nc):
                vals[nslot, k] = acc[k] / cnt
            slot_ring[nslot] = ring
            nslot += 1
        # mark this ring's texels filled, then queue their untouched neighbours for the next ring
        for q in range(ncand):
            r = cand[q] // w
            c = cand[q] - r * w
            state[r, c] = first + q + 1
        nn = 0
        if ring + 1 < rings:
            for q in range(ncand):
                r = cand[q] // w
                c = cand[q] - r * w
                for dr in range(-1, 2):
                    rr = r + dr
                    if rr < 0 or rr >= h:
                        continue
                    for dc in range(-1, 2):
                        cc = c + dc
                        if cc >= 0 and cc < w and state[rr, cc] == 0:
                            state[rr, cc] = -(ring + 1) - 2
                            nxt[nn] = rr * w + cc
                            nn += 1
        cand, nxt = nxt, cand
        ncand = nn
    filled = np.zeros((h, w), np.bool_)
    for r in range(h):
        for c in range(w):
            sv = state[r, c]
            if sv == -1:
                filled[r, c] = True
            elif sv >= 1:
                filled[r, c] = True
                for k in range(nc):
                    out[r, c, k] = vals[sv - 1, k]
    return filled


def dilate(image, mask, pixels: int | None = None, return_mask: bool = False):
    """Push the values of covered texels outward by ``pixels`` rings (8-neighbourhood).

    ``image`` is ``(H, W)`` or ``(H, W, C)``; ``mask`` ``(H, W)`` bool says which texels are covered.
    Each ring gives every uncovered texel touching the filled region (Chebyshev distance 1) the mean
    of its filled neighbours; covered texels are returned bit-for-bit unchanged.  ``pixels=None``
    uses :func:`default_padding` of the image size; ``pixels < 0`` fills the whole image.  Returns a
    new array of the input's dtype (and the filled mask when ``return_mask``).
    """
    img = np.asarray(image)
    mask = np.asarray(mask, bool)
    squeeze = img.ndim == 2
    work = img[..., None] if squeeze else img
    if work.ndim != 3 or work.shape[:2] != mask.shape:
        raise SmitsError(f"dilate: image {img.shape} and mask {mask.shape} do not match")
    if pixels is None:
        pixels = default_padding(max(mask.shape))
    rings = int(max(mask.shape)) * 2 if pixels < 0 else int(pixels)
    if work.dtype in (np.float32, np.float64):
        # the band kernel: same values, only the texels near the charts visited per ring
        src = np.ascontiguousarray(work)
        out = src.copy()
        filled = _dilate_band(src, np.ascontiguousarray(mask), rings, out) if rings > 0 else mask.copy()
        if squeeze:
            out = out[..., 0]
        return (out, filled) if return_mask else out
    out = np.array(work, dtype=np.float64, order="C")       # one copy (the kernel fills it in place)
    filled = _dilate_kernel(out, np.ascontiguousarray(mask), rings) if mask.any() and rings > 0 else mask.copy()
    out = out.astype(img.dtype)
    if img.dtype.kind not in "f" or img.dtype.itemsize > 8:
        out[mask] = work[mask]  # exact, whatever the float64 round trip did (floats up to 64 bits come back exact)
    if squeeze:
        out = out[..., 0]
    return (out, filled) if return_mask else out


# ----------------------------------------------------------------------------------------------
# driver

def _resolve_mesh(scene, mesh):
    """(name, first, count, uv_name, has_uv) of a mesh index, MeshInfo, prim path or range."""
    from usdsmits.trace.scene import MeshInfo
    if isinstance(mesh, (int, np.integer)):
        if not 0 <= int(mesh) < len(scene.meshes):
            raise SmitsError(f"{scene.source}: mesh index {mesh} out of range ({len(scene.meshes)} meshes)")
        mesh = scene.meshes[int(mesh)]
    elif isinstance(mesh, str):
        found = [m for m in scene.meshes if m.path == mesh]
        if not found:
            raise SmitsError(f"{scene.source}: no mesh {mesh} in the scene")
        mesh = found[0]
    if isinstance(mesh, MeshInfo):
        first, count = mesh.first, mesh.count
        name, uv_name = mesh.path, mesh.uv_name
        has_uv = bool(mesh.has_uv)
    else:
        if isinstance(mesh, slice):
            first, stop, step = mesh.indices(scene.triangle_count)
            if step != 1:
                raise SmitsError("rasterize: a triangle slice must have step 1")
            count = stop - first
        elif isinstance(mesh, range):
            if mesh.step != 1:
                raise SmitsError("rasterize: a triangle range must have step 1")
            first, count = mesh.start, len(mesh)
        else:
            first, count = (int(v) for v in mesh)
        if first < 0 or count <= 0 or first + count > scene.triangle_count:
            raise SmitsError(f"{scene.source}: triangle range {first}..{first + count} outside "
                             f"0..{scene.triangle_count}")
        ids = np.unique(scene.mesh[first:first + count])
        names = [scene.meshes[i].path for i in ids if 0 <= i < len(scene.meshes)]
        name = names[0] if len(names) == 1 else f"triangles {first}..{first + count}"
        uv_name = scene.meshes[ids[0]].uv_name if len(ids) == 1 and 0 <= ids[0] < len(scene.meshes) else None
        has_uv = bool(np.all(scene.has_uv[first:first + count]))
    return name, first, count, uv_name, has_uv


def _resolution(resolution):
    if isinstance(resolution, (tuple, list)):
        w, h = (int(v) for v in resolution)
    else:
        w = h = int(resolution)
    if w < 1 or h < 1:
        raise SmitsError(f"rasterize: resolution must be positive, got {resolution}")
    return w, h


def _uv_jacobian(p, st):
    """dP/ds and dP/dt per triangle (float64 (T, 3) each); zero where the UV map is singular."""
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = st[:, 1] - st[:, 0], st[:, 2] - st[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = det != 0
    r = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    dpds = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r
    dpdt = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r
    return dpds, dpdt


def rasterize(scene, mesh, resolution, *, st=None, tangents=None, uv_name=None, auto_uv: bool = False,
              overlap_threshold: float = OVERLAP_WARN_SHARE, warn: bool = True) -> Raster:
    """Rasterize one mesh of ``scene`` in UV space at ``resolution`` texels per UDIM tile.

    ``mesh``: an index into ``scene.meshes``, a :class:`~usdsmits.trace.MeshInfo`, a prim path, or a
    triangle range (``(first, count)``, ``range`` or ``slice``).  ``resolution``: ``int`` (square) or
    ``(width, height)``, the same for every tile.  ``st`` (``(count, 3, 2)``) rasterizes another UV
    set than the scene's (the scene holds one per mesh; ``uv_name`` names it, ``tangents``
    ``(count, 3, 4)`` optionally goes with it, else the scene's tangents are kept); ``auto_uv``
    unwraps meshes without UVs with xatlas (:func:`usdsmits.bake.unwrap.auto_unwrap`) instead of
    raising.  See the module docstring for
    the conventions; the overlap warning fires above ``overlap_threshold`` (share of covered texels).
    """
    width, height = _resolution(resolution)
    name, first, count, scene_uv_name, has_uv = _resolve_mesh(scene, mesh)
    sl = slice(first, first + count)
    where = f"{scene.source}: {name}" if scene.source else name
    auto = False
    if st is not None:
        st_c = np.asarray(st, np.float64)
        if st_c.shape != (count, 3, 2):
            raise SmitsError(f"{where}: st override has shape {st_c.shape}, expected {(count, 3, 2)}")
        tan = np.asarray(tangents, np.float32) if tangents is not None else None
        uv_used = uv_name or "st"
    elif has_uv:
        st_c = scene.st[sl].astype(np.float64)
        tan = None
        uv_used = uv_name or scene_uv_name
    elif auto_uv:
        from usdsmits.bake.unwrap import auto_unwrap
        st_c, tan = auto_unwrap(scene, (first, count), resolution=max(width, height))
        st_c = st_c.astype(np.float64)
        uv_used = uv_name or "st"
        auto = True
    else:
        raise SmitsError(f"{where}: mesh has no texture coordinates (no primvars:st or texCoord2f[] primvar) "
                         f"to bake into; author UVs or use --auto-uv")
    if tan is None:
        tan = scene.tangents[sl]
    if not np.isfinite(st_c).all():
        raise SmitsError(f"{where}: st has NaN or infinite values")
    lo, hi = st_c.reshape(-1, 2).min(axis=0), st_c.reshape(-1, 2).max(axis=0)
    if lo.min() < 0.0 or hi.max() > 10.0:
        raise SmitsError(f"{where}: st spans s {lo[0]:g}..{hi[0]:g}, t {lo[1]:g}..{hi[1]:g}, outside the UDIM "
                         f"tiles 1001-1100 (0 <= s, t <= 10)")

    pos = scene.positions[sl]
    p64 = pos.astype(np.float64)
    # degenerate triangles
    cross = np.cross(p64[:, 1] - p64[:, 0], p64[:, 2] - p64[:, 0])
    area3 = np.linalg.norm(cross, axis=-1)
    scale = float(np.max(np.abs(p64))) if count else 1.0
    bad3 = area3 <= _POS_DEGENERATE * max(scale, 1e-30) ** 2
    d1, d2 = st_c[:, 1] - st_c[:, 0], st_c[:, 2] - st_c[:, 0]
    area_uv = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    e3 = st_c[:, 2] - st_c[:, 1]
    longest2 = np.maximum(np.maximum(np.sum(d1 * d1, -1), np.sum(d2 * d2, -1)), np.sum(e3 * e3, -1))
    bad_uv = (longest2 == 0) | (np.abs(area_uv) <= _UV_DEGENERATE * longest2)
    live = ~(bad3 | bad_uv)
    n_bad_uv = int(np.count_nonzero(bad_uv))
    n_bad3 = int(np.count_nonzero(bad3 & ~bad_uv))

    live_idx = np.nonzero(live)[0]
    st_live = st_c[live_idx]
    smin, smax = st_live[..., 0].min(axis=1), st_live[..., 0].max(axis=1)
    tmin, tmax = st_live[..., 1].min(axis=1), st_live[..., 1].max(axis=1)
    tu_lo = np.clip(np.floor(smin), 0, 9).astype(np.int64)
    tu_hi = np.clip(np.ceil(smax) - 1, 0, 9).astype(np.int64)
    tv_lo = np.clip(np.floor(tmin), 0, 9).astype(np.int64)
    tv_hi = np.clip(np.ceil(tmax) - 1, 0, 9).astype(np.int64)
    candidate = np.zeros((10, 10), bool)
    for a, b, c, d in set(zip(tu_lo.tolist(), tu_hi.tolist(), tv_lo.tolist(), tv_hi.tolist())):
        candidate[c:d + 1, a:b + 1] = True

    dpds, dpdt = _uv_jacobian(p64, st_c)
    nrm_c = np.ascontiguousarray(scene.normals[sl])
    tan_c = np.ascontiguousarray(tan)
    pos_c = np.ascontiguousarray(pos)
    st32 = np.ascontiguousarray(st_c.astype(np.float32))
    tiles: dict[int, TileRaster] = {}
    covered = inside_total = overlap_total = 0
    for tv, tu in zip(*np.nonzero(candidate)):
        sel = live_idx[(tu_lo <= tu) & (tu <= tu_hi) & (tv_lo <= tv) & (tv <= tv_hi)]
        if len(sel) == 0:
            continue
        x = np.ascontiguousarray((st_c[sel, :, 0] - tu) * width)
        y = np.ascontiguousarray((st_c[sel, :, 1] - tv) * height)
        best_d2 = np.full(width * height, np.inf, np.float64)
        best_tri = np.full(width * height, -1, np.int32)
        inside_count = np.zeros(width * height, np.uint8)
        _raster_pass(x, y, width, height, best_d2, best_tri, inside_count)
        flat = np.nonzero(best_tri >= 0)[0]
        if len(flat) == 0:
            continue
        local = best_tri[flat]                      # index into sel
        n = len(flat)
        out = {k: np.empty((n, 3), np.float32) for k in ("pos", "nrm", "tan", "bit", "dpdx", "dpdy")}
        bary = np.empty((n, 2), np.float32)
        o_st = np.empty((n, 2), np.float32)
        _texel_attributes(flat, local, width, height, x, y, pos_c[sel], nrm_c[sel], tan_c[sel], st32[sel],
                          dpds[sel], dpdt[sel], bary, out["pos"], out["nrm"], out["tan"], out["bit"], o_st,
                          out["dpdx"], out["dpdy"])
        overlap = inside_count[flat] >= 2
        inside = best_d2[flat] == 0.0
        tile = int(UDIM_FIRST + tu + 10 * tv)
        tiles[tile] = TileRaster(
            tile=tile, width=width, height=height,
            row=(flat // width).astype(np.int32), col=(flat % width).astype(np.int32),
            triangle=(first + sel[local]).astype(np.int32), bary=bary, inside=inside,
            position=out["pos"], normal=out["nrm"], tangent=out["tan"], bitangent=out["bit"], st=o_st,
            dpdx=out["dpdx"], dpdy=out["dpdy"], overlap=overlap)
        covered += n
        inside_total += int(np.count_nonzero(inside))
        overlap_total += int(np.count_nonzero(overlap))

    share = overlap_total / covered if covered else 0.0
    report = RasterReport(mesh=name, source=scene.source, triangles=count, rasterized=int(len(live_idx)),
                          degenerate_uv=n_bad_uv, degenerate_3d=n_bad3, covered_texels=covered,
                          inside_texels=inside_total, overlap_texels=overlap_total, overlap_share=share,
                          tiles=sorted(tiles), auto_uv=auto)
    if warn and covered and share > overlap_threshold:
        warnings.warn(f"{where}: overlapping UVs: {share:.2%} of the covered texels ({overlap_total} of {covered}) "
                      f"lie in 2+ triangles; the bake keeps one surface point per texel", BakeWarning, stacklevel=2)
    return Raster(mesh=name, source=scene.source, first=first, count=count, width=width, height=height,
                  uv_name=uv_used, tiles=tiles, report=report,
                  st=st_c.astype(np.float32) if auto else None, tangents=tan if auto else None)
