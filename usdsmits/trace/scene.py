"""Scene loading for the tracer: USD stages and mesh files into flat triangle arrays.

Layout (``T`` triangles, everything ``float32`` unless stated, world space):

* ``positions``  ``(T, 3, 3)`` -- the three corners of each triangle (un-indexed, one row per corner).
* ``normals``    ``(T, 3, 3)`` -- unit shading normal per corner.  Authored normals are honoured with
  their interpolation (``primvars:normals`` before ``normals``; vertex, varying, faceVarying, uniform,
  constant); a mesh without normals gets its face normals.
* ``st``         ``(T, 3, 2)`` -- texture coordinates per corner (``primvars:st``, else the first
  ``texCoord2*`` primvar).  Zero where the mesh has none; ``has_uv`` ``(T,)`` bool says which.
* ``tangents``   ``(T, 3, 4)`` -- unit tangent ``xyz`` orthogonal to the normal and the bitangent sign
  ``w`` (``bitangent = w * cross(normal, tangent)``, the glTF convention).  Authored
  ``primvars:tangents`` are used when present; otherwise they come from the UVs (per-triangle UV
  derivatives accumulated per vertex -- a vertex being a point with one st value, so UV seams split --
  then Gram-Schmidt against the corner normal).  Without UVs an arbitrary frame around the normal.
* ``material``   ``(T,)`` int32 -- index into ``materials`` (bound Material prim paths, or material
  names for mesh files); ``-1`` when unbound.
* ``mesh``       ``(T,)`` int32 -- index into ``meshes`` (one :class:`MeshInfo` per emitted mesh
  instance: prim path, triangle range, whether it has UVs, which primvar gave them).
* ``bounds``     ``(2, 3)`` -- world min and max corner.

Warnings (``warnings.warn`` with :class:`SceneWarning`, one line each): degenerate (zero-area)
triangles dropped, naming the mesh and the count; primvars of the wrong size ignored; unsupported
gprims (curves, points, NURBS) skipped.  Errors (:class:`usdsmits.errors.SmitsError`, one line naming
the file and prim): NaN/inf points, face-vertex indices out of range, counts that do not add up, a
stage or file with no renderable triangles, a file that does not open.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["Scene", "MeshInfo", "SceneWarning", "load_usd_scene", "load_mesh_file", "load_scene"]

# Tessellation of the implicit gprims (segments around the axis, along a half circle).
SEGMENTS_AROUND = 48
SEGMENTS_HALF_CIRCLE = 24


class SceneWarning(UserWarning):
    """Something in the input was dropped or ignored while building the scene."""


@dataclass
class MeshInfo:
    path: str               # prim path (instance proxy path for native instances)
    first: int              # first triangle
    count: int              # number of triangles
    has_uv: bool
    uv_name: str | None     # primvar (or "uv" for mesh files) that gave st
    instance: int = -1      # PointInstancer instance index, -1 otherwise
    kind: str = "Mesh"      # schema type name


@dataclass
class Scene:
    positions: np.ndarray
    normals: np.ndarray
    st: np.ndarray
    tangents: np.ndarray
    has_uv: np.ndarray
    material: np.ndarray
    mesh: np.ndarray
    materials: list[str]
    meshes: list[MeshInfo]
    bounds: np.ndarray
    source: str = ""
    cameras: list[dict] = field(default_factory=list)

    @property
    def triangle_count(self) -> int:
        return int(self.positions.shape[0])

    def geometric_normals(self) -> np.ndarray:
        p = self.positions
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        return _normalize(n)


# ----------------------------------------------------------------------------------------------
# geometry helpers

def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    a = np.where(np.abs(n[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    return _normalize(a - n * np.sum(a * n, axis=-1, keepdims=True))


@dataclass
class _Part:
    """One mesh in its own space, before the world transform: corners indexed into points."""
    path: str
    kind: str
    points: np.ndarray                  # (V, 3) float64
    corners: np.ndarray                 # (T, 3) int64 point index per corner
    normals: np.ndarray | None          # (T, 3, 3) or None
    st: np.ndarray | None               # (T, 3, 2) or None
    tangents: np.ndarray | None         # (T, 3, 3|4) or None
    material: np.ndarray                # (T,) int32
    uv_name: str | None = None
    left_handed: bool = False
    quiet_degenerate: bool = False      # generated shapes: poles make zero-area triangles on purpose


@dataclass
class _Finished:
    positions: np.ndarray
    normals: np.ndarray
    st: np.ndarray
    tangents: np.ndarray
    has_uv: bool
    material: np.ndarray


def _finish(part: _Part, matrix: np.ndarray, where: str) -> _Finished | None:
    """World transform, winding, degenerate triangles, face normals, tangents."""
    m3 = matrix[:3, :3]
    pts = part.points @ m3 + matrix[3, :3]
    corners = part.corners
    normals, st, tangents = part.normals, part.st, part.tangents
    flip = part.left_handed != (np.linalg.det(m3) < 0)
    if flip:  # keep counter-clockwise winding consistent with the outward normal
        order = [0, 2, 1]
        corners = corners[:, order]
        normals = None if normals is None else normals[:, order]
        st = None if st is None else st[:, order]
        tangents = None if tangents is None else tangents[:, order]
    p = pts[corners]                                   # (T, 3, 3)
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area2 = np.linalg.norm(cross, axis=-1)
    scale = float(np.max(np.abs(pts))) if len(pts) else 1.0
    keep = area2 > (1e-12 * max(scale, 1e-30) ** 2)
    if not np.all(keep):
        dropped = int(np.count_nonzero(~keep))
        if not part.quiet_degenerate:
            warnings.warn(f"{where}: {part.path}: dropped {dropped} degenerate (zero-area) triangle(s)",
                          SceneWarning, stacklevel=3)
        p, corners, cross, area2 = p[keep], corners[keep], cross[keep], area2[keep]
        normals = None if normals is None else normals[keep]
        st = None if st is None else st[keep]
        tangents = None if tangents is None else tangents[keep]
        material = part.material[keep]
    else:
        material = part.material
    if len(p) == 0:
        return None
    face_n = cross / area2[:, None]
    if normals is None:
        n = np.repeat(face_n[:, None, :], 3, axis=1)
    else:
        inv_t = np.linalg.inv(m3).T
        n = _normalize(normals @ inv_t.T)
        bad = ~np.isfinite(n).all(axis=-1) | (np.linalg.norm(n, axis=-1) < 0.5)
        if bad.any():
            n[bad] = np.broadcast_to(face_n[:, None, :], n.shape)[bad]
    has_uv = st is not None
    st_out = st if has_uv else np.zeros(p.shape[:2] + (2,))
    if tangents is not None:
        t3 = tangents[..., :3] @ m3
        w = tangents[..., 3] if tangents.shape[-1] == 4 else np.ones(t3.shape[:2])
        if flip:
            w = -w
        t = _orthonormal_tangent(t3, n)
        tan = np.concatenate([t, np.where(w < 0, -1.0, 1.0)[..., None]], axis=-1)
    elif has_uv:
        tan = _uv_tangents(p, corners, st, n)
    else:
        t = _any_perpendicular(n)
        tan = np.concatenate([t, np.ones(t.shape[:2] + (1,))], axis=-1)
    return _Finished(p.astype(np.float32), n.astype(np.float32), st_out.astype(np.float32),
                     tan.astype(np.float32), has_uv, material.astype(np.int32))


def _orthonormal_tangent(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    t = t - n * np.sum(t * n, axis=-1, keepdims=True)
    length = np.linalg.norm(t, axis=-1, keepdims=True)
    bad = length[..., 0] <= 1e-12
    t = t / np.where(bad[..., None], 1.0, length)
    if bad.any():
        t[bad] = _any_perpendicular(n[bad])
    return t


def _uv_tangents(p, corners, st, n):
    """Per-triangle UV derivatives, accumulated per (point, st) vertex, orthonormalized per corner."""
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = st[:, 1] - st[:, 0], st[:, 2] - st[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    r = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    tri_t = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r
    tri_b = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r
    # weight each triangle's contribution by its corner angle would be MikkTSpace-like; area (the
    # unnormalized derivative magnitude) weighting is the classic Lengyel accumulation.
    flat_pt = corners.reshape(-1)
    flat_st = st.reshape(-1, 2).astype(np.float32)
    by_point = np.zeros((int(flat_pt.max()) + 1, 2), np.float32)
    by_point[flat_pt] = flat_st
    if np.array_equal(by_point[flat_pt], flat_st):
        inverse = flat_pt                       # one st per point: the point is the vertex
    else:                                       # UV seams: a vertex is a (point, st) pair
        key = np.column_stack([flat_pt.astype(np.float64), flat_st.astype(np.float64)])
        _, inverse = np.unique(key, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
    count = int(inverse.max()) + 1
    rep_t = np.repeat(tri_t, 3, axis=0)
    rep_b = np.repeat(tri_b, 3, axis=0)
    acc_t = np.stack([np.bincount(inverse, rep_t[:, k], count) for k in range(3)], axis=1)
    acc_b = np.stack([np.bincount(inverse, rep_b[:, k], count) for k in range(3)], axis=1)
    t = acc_t[inverse].reshape(p.shape)
    b = acc_b[inverse].reshape(p.shape)
    t = _orthonormal_tangent(t, n)
    sign = np.where(np.sum(np.cross(n, t) * b, axis=-1) < 0, -1.0, 1.0)
    return np.concatenate([t, sign[..., None]], axis=-1)


def _assemble(finished: list[tuple[_Finished, MeshInfo]], materials: list[str], source: str,
              cameras: list[dict]) -> Scene:
    if not finished:
        raise SmitsError(f"{source}: no renderable geometry (no meshes or gprims with triangles)")
    meshes = []
    first = 0
    for f, info in finished:
        info.first, info.count = first, len(f.positions)
        first += info.count
        meshes.append(info)
    pos = np.concatenate([f.positions for f, _ in finished])
    mesh_ids = np.concatenate([np.full(len(f.positions), i, np.int32) for i, (f, _) in enumerate(finished)])
    flat = pos.reshape(-1, 3)
    return Scene(
        positions=pos,
        normals=np.concatenate([f.normals for f, _ in finished]),
        st=np.concatenate([f.st for f, _ in finished]),
        tangents=np.concatenate([f.tangents for f, _ in finished]),
        has_uv=np.concatenate([np.full(len(f.positions), f.has_uv) for f, _ in finished]),
        material=np.concatenate([f.material for f, _ in finished]),
        mesh=mesh_ids, materials=materials, meshes=meshes,
        bounds=np.stack([flat.min(axis=0), flat.max(axis=0)]).astype(np.float32),
        source=source, cameras=cameras)


# ----------------------------------------------------------------------------------------------
# implicit gprims

def _revolve(profile_rz, profile_n, v0, v1, seg_around):
    """Revolve a (r, z) polyline around +z.  Returns points, normals, st (indexed) and triangles."""
    m = len(profile_rz)
    phi = np.linspace(0.0, 2 * math.pi, seg_around + 1)
    c, s = np.cos(phi), np.sin(phi)
    r, z = profile_rz[:, 0], profile_rz[:, 1]
    pts = np.stack([r[None, :] * c[:, None], r[None, :] * s[:, None],
                    np.broadcast_to(z[None, :], (seg_around + 1, m))], axis=-1)
    nr, nz = profile_n[:, 0], profile_n[:, 1]
    nrm = np.stack([nr[None, :] * c[:, None], nr[None, :] * s[:, None],
                    np.broadcast_to(nz[None, :], (seg_around + 1, m))], axis=-1)
    uu = np.broadcast_to((phi / (2 * math.pi))[:, None], (seg_around + 1, m))
    vv = np.broadcast_to(np.linspace(v0, v1, m)[None, :], (seg_around + 1, m))
    st = np.stack([uu, vv], axis=-1)
    idx = np.arange((seg_around + 1) * m).reshape(seg_around + 1, m)
    a, b = idx[:-1, :-1], idx[1:, :-1]
    cc, d = idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate([np.stack([a, b, cc], -1).reshape(-1, 3), np.stack([a, cc, d], -1).reshape(-1, 3)])
    return pts.reshape(-1, 3), nrm.reshape(-1, 3), st.reshape(-1, 2), tris


def _merge(pieces):
    pts, nrm, st, tris, off = [], [], [], [], 0
    for p, n, s, t in pieces:
        pts.append(p); nrm.append(n); st.append(s); tris.append(t + off)
        off += len(p)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(st), np.concatenate(tris)


def _arc(radius, z_center, theta0, theta1, count):
    th = np.linspace(theta0, theta1, count + 1)
    n = np.stack([np.cos(th), np.sin(th)], -1)
    n[:, 0] = np.maximum(n[:, 0], 0.0)
    rz = np.stack([radius * np.cos(th), z_center + radius * np.sin(th)], -1)
    rz[:, 0] = np.maximum(rz[:, 0], 0.0)
    return rz, _normalize(n)


def _frustum(r_bottom, r_top, height, caps=True):
    h2 = height / 2
    side_n = _normalize(np.array([height, r_bottom - r_top], float))
    pieces = [_revolve(np.array([[r_bottom, -h2], [r_top, h2]]), np.array([side_n, side_n]), 0.25, 0.75,
                       SEGMENTS_AROUND)]
    if caps and r_bottom > 0:
        pieces.append(_revolve(np.array([[0.0, -h2], [r_bottom, -h2]]), np.array([[0, -1.0]] * 2), 0.0, 0.25,
                               SEGMENTS_AROUND))
    if caps and r_top > 0:
        pieces.append(_revolve(np.array([[r_top, h2], [0.0, h2]]), np.array([[0, 1.0]] * 2), 0.75, 1.0,
                               SEGMENTS_AROUND))
    return _merge(pieces)


def _capsule(r_bottom, r_top, height):
    h2 = height / 2
    lo_rz, lo_n = _arc(r_bottom, -h2, -math.pi / 2, 0.0, SEGMENTS_HALF_CIRCLE // 2)
    hi_rz, hi_n = _arc(r_top, h2, 0.0, math.pi / 2, SEGMENTS_HALF_CIRCLE // 2)
    side_n = _normalize(np.array([height, r_bottom - r_top], float))
    return _merge([
        _revolve(lo_rz, lo_n, 0.0, 0.25, SEGMENTS_AROUND),
        _revolve(np.array([[r_bottom, -h2], [r_top, h2]]), np.array([side_n, side_n]), 0.25, 0.75,
                 SEGMENTS_AROUND),
        _revolve(hi_rz, hi_n, 0.75, 1.0, SEGMENTS_AROUND)])


def _sphere(radius):
    rz, n = _arc(radius, 0.0, -math.pi / 2, math.pi / 2, SEGMENTS_HALF_CIRCLE)
    return _merge([_revolve(rz, n, 0.0, 1.0, SEGMENTS_AROUND)])


def _cube(size):
    h = size / 2
    pts, nrm, st, tris = [], [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3); n[axis] = sign
            u = np.zeros(3); u[(axis + 1) % 3] = 1.0
            v = np.cross(n, u)
            base = len(pts) * 4
            quad = [n * h + (2 * a - 1) * h * u + (2 * b - 1) * h * v for a, b in ((0, 0), (1, 0), (1, 1), (0, 1))]
            pts.append(np.array(quad)); nrm.append(np.tile(n, (4, 1)))
            st.append(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
            tris.append(np.array([[0, 1, 2], [0, 2, 3]]) + base)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(st), np.concatenate(tris)


def _plane(width, length):
    w, l = width / 2, length / 2
    pts = np.array([[-w, -l, 0], [w, -l, 0], [w, l, 0], [-w, l, 0]], float)
    return (pts, np.tile([0, 0, 1.0], (4, 1)), np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float),
            np.array([[0, 1, 2], [0, 2, 3]]))


def _axis_permute(arr, axis):
    """Canonical +Z-axis shapes to the authored axis by a cyclic (orientation-keeping) permutation."""
    if axis == "X":
        return arr[:, [2, 0, 1]]
    if axis == "Y":
        return arr[:, [1, 2, 0]]
    return arr


# ----------------------------------------------------------------------------------------------
# USD

def _get(attr, time, default=None):
    if not attr or not attr.HasValue():
        return default
    v = attr.Get(time)
    return default if v is None else v


def _to_corners(values, interp, counts_face_of_tri, corner_fv, corner_pt, n_points, n_fv, n_faces):
    """Map a flattened primvar to (T, 3, k) triangle corners; None when its size does not fit."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if interp in ("vertex", "varying"):
        return values[corner_pt] if len(values) >= n_points else None
    if interp == "faceVarying":
        return values[corner_fv] if len(values) >= n_fv else None
    if interp == "uniform":
        if len(values) < n_faces:
            return None
        return np.repeat(values[counts_face_of_tri][:, None, :], 3, axis=1)
    if interp == "constant":
        return np.broadcast_to(values[0], corner_fv.shape + values.shape[1:]).copy() if len(values) else None
    return None


class _UsdLoader:
    def __init__(self, stage, time, purposes, material_purpose, source):
        from pxr import Usd, UsdGeom, UsdShade
        self.Usd, self.UsdGeom, self.UsdShade = Usd, UsdGeom, UsdShade
        self.stage, self.time, self.source = stage, time, source
        self.purposes = set(purposes)
        self.material_purpose = material_purpose
        self.xf = UsdGeom.XformCache(time)
        self.materials: list[str] = []
        self.material_index: dict[str, int] = {}
        self.finished: list[tuple[_Finished, MeshInfo]] = []
        self.cameras: list[dict] = []
        self.skipped: dict[str, int] = {}
        self.predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)

    # -- materials
    def _bound(self, prim) -> int:
        mat, _ = self.UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial(self.material_purpose)
        if not mat:
            return -1
        path = str(mat.GetPath())
        if path not in self.material_index:
            self.material_index[path] = len(self.materials)
            self.materials.append(path)
        return self.material_index[path]

    # -- traversal
    def _matrix(self, prim, base, extra):
        if base is None:
            m = self.xf.GetLocalToWorldTransform(prim)
        else:
            m, _ = self.xf.ComputeRelativeTransform(prim, base)
        return np.array(m, dtype=np.float64) @ extra

    def walk(self, root, base=None, extra=np.eye(4), instance=-1, depth=0):
        UsdGeom = self.UsdGeom
        it = iter(self.Usd.PrimRange(root, self.predicate))
        for prim in it:
            if prim.IsA(UsdGeom.Imageable):
                img = UsdGeom.Imageable(prim)
                if img.ComputeVisibility(self.time) == UsdGeom.Tokens.invisible or \
                        img.ComputePurpose() not in self.purposes:
                    it.PruneChildren()
                    continue
            if prim.IsA(UsdGeom.PointInstancer):
                it.PruneChildren()
                if depth < 8:
                    self._instancer(prim, base, extra, depth)
                continue
            if prim.IsA(UsdGeom.Camera):
                self._camera(prim, base, extra)
                continue
            if not prim.IsA(UsdGeom.Gprim):
                continue
            part = self._part(prim)
            if part is None:
                continue
            where = self.source
            fin = _finish(part, self._matrix(prim, base, extra), where)
            if fin is not None:
                self.finished.append((fin, MeshInfo(str(prim.GetPath()), 0, 0, fin.has_uv, part.uv_name,
                                                    instance, part.kind)))

    def _instancer(self, prim, base, extra, depth):
        pi = self.UsdGeom.PointInstancer(prim)
        targets = pi.GetPrototypesRel().GetForwardedTargets()
        protos = [self.stage.GetPrimAtPath(t) for t in targets]
        indices = np.asarray(_get(pi.GetProtoIndicesAttr(), self.time, []), dtype=np.int64)
        if len(indices) == 0 or not protos:
            return
        # ExcludeProtoXform: the prototype root's own transform comes from the walk below (relative
        # to the prototype's parent), so nested prims of the prototype get it exactly once.
        xforms = pi.ComputeInstanceTransformsAtTime(self.time, self.time,
                                                    self.UsdGeom.PointInstancer.ExcludeProtoXform,
                                                    self.UsdGeom.PointInstancer.IgnoreMask)
        inst = np.array([np.array(m, dtype=np.float64) for m in xforms]).reshape(-1, 4, 4)
        if len(inst) != len(indices):
            raise SmitsError(f"{self.source}: {prim.GetPath()}: PointInstancer transforms ({len(inst)}) "
                             f"do not match protoIndices ({len(indices)})")
        mask = pi.ComputeMaskAtTime(self.time)
        mask = np.ones(len(indices), bool) if mask is None or len(mask) == 0 else np.asarray(mask, bool)
        world = self._matrix(prim, base, extra)
        for k, (pidx, m) in enumerate(zip(indices, inst)):
            if not mask[k]:
                continue
            if not (0 <= pidx < len(protos)) or not protos[pidx]:
                raise SmitsError(f"{self.source}: {prim.GetPath()}: protoIndices[{k}] = {pidx} has no prototype")
            proto = protos[pidx]
            self.walk(proto, base=proto.GetParent(), extra=m @ world, instance=k, depth=depth + 1)

    def _camera(self, prim, base, extra):
        cam = self.UsdGeom.Camera(prim).GetCamera(self.time)
        self.cameras.append(dict(
            path=str(prim.GetPath()), matrix=self._matrix(prim, base, extra),
            focal_length=cam.focalLength, horizontal_aperture=cam.horizontalAperture,
            vertical_aperture=cam.verticalAperture, clipping_range=(cam.clippingRange.min, cam.clippingRange.max),
            projection=str(cam.projection), f_stop=cam.fStop, focus_distance=cam.focusDistance))

    # -- geometry
    def _part(self, prim) -> _Part | None:
        if prim.IsA(self.UsdGeom.Mesh):
            return self._mesh(prim)
        return self._implicit(prim)

    def _implicit(self, prim) -> _Part | None:
        UsdGeom, t = self.UsdGeom, self.time
        kind = prim.GetTypeName()
        gp = UsdGeom.Gprim(prim)
        axis = None
        if prim.IsA(UsdGeom.Sphere):
            shape = _sphere(float(_get(UsdGeom.Sphere(prim).GetRadiusAttr(), t, 1.0)))
        elif prim.IsA(UsdGeom.Cube):
            shape = _cube(float(_get(UsdGeom.Cube(prim).GetSizeAttr(), t, 2.0)))
        elif prim.IsA(UsdGeom.Cylinder):
            g = UsdGeom.Cylinder(prim)
            r = float(_get(g.GetRadiusAttr(), t, 1.0))
            shape, axis = _frustum(r, r, float(_get(g.GetHeightAttr(), t, 2.0))), _get(g.GetAxisAttr(), t, "Z")
        elif hasattr(UsdGeom, "Cylinder_1") and prim.IsA(UsdGeom.Cylinder_1):
            g = UsdGeom.Cylinder_1(prim)
            shape = _frustum(float(_get(g.GetRadiusBottomAttr(), t, 1.0)), float(_get(g.GetRadiusTopAttr(), t, 1.0)),
                             float(_get(g.GetHeightAttr(), t, 2.0)))
            axis = _get(g.GetAxisAttr(), t, "Z")
        elif prim.IsA(UsdGeom.Cone):
            g = UsdGeom.Cone(prim)
            shape = _frustum(float(_get(g.GetRadiusAttr(), t, 1.0)), 0.0, float(_get(g.GetHeightAttr(), t, 2.0)))
            axis = _get(g.GetAxisAttr(), t, "Z")
        elif prim.IsA(UsdGeom.Capsule):
            g = UsdGeom.Capsule(prim)
            r = float(_get(g.GetRadiusAttr(), t, 0.5))
            shape, axis = _capsule(r, r, float(_get(g.GetHeightAttr(), t, 1.0))), _get(g.GetAxisAttr(), t, "Z")
        elif hasattr(UsdGeom, "Capsule_1") and prim.IsA(UsdGeom.Capsule_1):
            g = UsdGeom.Capsule_1(prim)
            shape = _capsule(float(_get(g.GetRadiusBottomAttr(), t, 0.5)), float(_get(g.GetRadiusTopAttr(), t, 0.5)),
                             float(_get(g.GetHeightAttr(), t, 1.0)))
            axis = _get(g.GetAxisAttr(), t, "Z")
        elif prim.IsA(UsdGeom.Plane):
            g = UsdGeom.Plane(prim)
            shape = _plane(float(_get(g.GetWidthAttr(), t, 2.0)), float(_get(g.GetLengthAttr(), t, 2.0)))
            axis = _get(g.GetAxisAttr(), t, "Z")
        else:
            self.skipped[kind] = self.skipped.get(kind, 0) + 1
            return None
        pts, nrm, st, tris = shape
        if axis:
            pts, nrm = _axis_permute(pts, str(axis)), _axis_permute(nrm, str(axis))
        left = _get(gp.GetOrientationAttr(), t, "rightHanded") == "leftHanded"
        return _Part(str(prim.GetPath()), kind, pts, tris, nrm[tris], st[tris], None,
                     np.full(len(tris), self._bound(prim), np.int32), "st", left, quiet_degenerate=True)

    def _mesh(self, prim) -> _Part | None:
        UsdGeom, t = self.UsdGeom, self.time
        mesh = UsdGeom.Mesh(prim)
        path = str(prim.GetPath())
        where = f"{self.source}: {path}"
        pts = _get(mesh.GetPointsAttr(), t)
        counts = _get(mesh.GetFaceVertexCountsAttr(), t)
        fvi = _get(mesh.GetFaceVertexIndicesAttr(), t)
        if pts is None or counts is None or fvi is None or len(pts) == 0 or len(counts) == 0:
            warnings.warn(f"{where}: mesh has no points or faces; skipped", SceneWarning, stacklevel=4)
            return None
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        counts = np.asarray(counts, dtype=np.int64)
        fvi = np.asarray(fvi, dtype=np.int64)
        if not np.isfinite(pts).all():
            bad = int(np.count_nonzero(~np.isfinite(pts).all(axis=1)))
            raise SmitsError(f"{where}: points has {bad} NaN or infinite value(s)")
        if counts.sum() != len(fvi) or (counts < 0).any():
            raise SmitsError(f"{where}: faceVertexCounts sum to {int(counts.sum())} but faceVertexIndices "
                             f"has {len(fvi)} entries")
        if len(fvi) and (fvi.min() < 0 or fvi.max() >= len(pts)):
            raise SmitsError(f"{where}: faceVertexIndices out of range (points has {len(pts)} entries)")
        n_faces, n_fv = len(counts), len(fvi)
        face_live = counts >= 3
        holes = _get(mesh.GetHoleIndicesAttr(), t)
        if holes is not None and len(holes):
            h = np.asarray(holes, np.int64)
            face_live[h[(h >= 0) & (h < n_faces)]] = False
        # fan triangulation: face f with c corners starting at o -> (o, o+k, o+k+1), k = 1..c-2
        ntri = np.where(face_live, counts - 2, 0)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        face_of_tri = np.repeat(np.arange(n_faces), ntri)
        if len(face_of_tri) == 0:
            warnings.warn(f"{where}: mesh has no triangles; skipped", SceneWarning, stacklevel=4)
            return None
        tri_first = np.concatenate([[0], np.cumsum(ntri)[:-1]])
        k = np.arange(len(face_of_tri)) - tri_first[face_of_tri] + 1
        o = starts[face_of_tri]
        corner_fv = np.stack([o, o + k, o + k + 1], axis=1)
        corner_pt = fvi[corner_fv]
        mapping = (face_of_tri, corner_fv, corner_pt, len(pts), n_fv, n_faces)

        pvapi = UsdGeom.PrimvarsAPI(prim)

        def primvar_corners(pv, what):
            vals = pv.ComputeFlattened(t)
            if vals is None or len(vals) == 0:
                return None
            out = _to_corners(vals, pv.GetInterpolation(), *mapping)
            if out is None:
                warnings.warn(f"{where}: {what} {pv.GetName()} has {len(vals)} values, too few for "
                              f"{pv.GetInterpolation()} interpolation; ignored", SceneWarning, stacklevel=5)
            elif not np.isfinite(out).all():
                warnings.warn(f"{where}: {what} {pv.GetName()} has NaN values; ignored", SceneWarning, stacklevel=5)
                out = None
            return out

        normals = None
        npv = pvapi.GetPrimvar("normals")
        if npv and npv.HasValue():
            normals = primvar_corners(npv, "normals")
        else:
            nattr = mesh.GetNormalsAttr()
            nv = _get(nattr, t)
            if nv is not None and len(nv):
                normals = _to_corners(nv, mesh.GetNormalsInterpolation(), *mapping)
                if normals is None or not np.isfinite(normals).all():
                    warnings.warn(f"{where}: normals do not fit {mesh.GetNormalsInterpolation()} "
                                  f"interpolation or hold NaN; ignored", SceneWarning, stacklevel=4)
                    normals = None

        st, uv_name = None, None
        stpv = pvapi.GetPrimvar("st")
        candidates = [stpv] if stpv and stpv.HasValue() else []
        if not candidates:
            for pv in sorted(pvapi.GetPrimvarsWithValues(), key=lambda p: str(p.GetPrimvarName())):
                if pv.GetTypeName().role == "TextureCoordinate":
                    candidates.append(pv)
                    break
        if candidates:
            st = primvar_corners(candidates[0], "st primvar")
            if st is not None:
                st = st[..., :2]
                uv_name = str(candidates[0].GetPrimvarName())

        tangents = None
        tpv = pvapi.GetPrimvar("tangents")
        if tpv and tpv.HasValue():
            tangents = primvar_corners(tpv, "tangents")

        material = np.full(len(face_of_tri), self._bound(prim), np.int32)
        subsets = self.UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets()
        if subsets:
            face_mat = np.full(n_faces, material[0], np.int32)
            for sub in subsets:
                idx = np.asarray(_get(sub.GetIndicesAttr(), t, []), np.int64)
                idx = idx[(idx >= 0) & (idx < n_faces)]
                face_mat[idx] = self._bound(sub.GetPrim())
            material = face_mat[face_of_tri]
        left = _get(mesh.GetOrientationAttr(), t, "rightHanded") == "leftHanded"
        return _Part(path, "Mesh", pts, corner_pt, normals, st, tangents, material, uv_name, left)


def load_usd_scene(path_or_stage, time=None, purposes=("default", "render"), material_purpose="full") -> Scene:
    """Load every renderable gprim of a USD stage at ``time`` into a :class:`Scene`.

    ``time`` defaults to ``Usd.TimeCode.Default()``.  ``purposes`` are the UsdGeom imageable purposes
    kept (prims of other purposes, and invisible prims, are pruned with their subtrees);
    ``material_purpose`` is passed to ``UsdShade.MaterialBindingAPI.ComputeBoundMaterial`` ("full"
    falls back to all-purpose bindings as USD specifies).  Native instances are expanded through
    instance proxies; PointInstancers expand their prototypes (mask honoured) with
    ``ComputeInstanceTransformsAtTime``.
    """
    from pxr import Usd
    if time is None:
        time = Usd.TimeCode.Default()
    elif not isinstance(time, Usd.TimeCode):
        time = Usd.TimeCode(float(time))
    if isinstance(path_or_stage, Usd.Stage):
        stage = path_or_stage
        layer = stage.GetRootLayer()
        source = layer.realPath or layer.identifier
    else:
        source = os.fspath(path_or_stage)
        if not os.path.exists(source):
            raise SmitsError(f"{source}: no such file")
        try:
            stage = Usd.Stage.Open(source)
        except Exception as exc:  # pxr raises Tf.ErrorException
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise SmitsError(f"{source}: cannot open as USD ({msg})") from None
        if stage is None:
            raise SmitsError(f"{source}: cannot open as USD")
    loader = _UsdLoader(stage, time, purposes, material_purpose, source)
    loader.walk(stage.GetPseudoRoot())
    if loader.skipped:
        kinds = ", ".join(f"{n} {k}" for k, n in sorted(loader.skipped.items()))
        warnings.warn(f"{source}: skipped unsupported gprims ({kinds})", SceneWarning, stacklevel=2)
    return _assemble(loader.finished, loader.materials, source, loader.cameras)


# ----------------------------------------------------------------------------------------------
# mesh files

def load_mesh_file(path) -> Scene:
    """OBJ, PLY, glTF/GLB (anything trimesh loads) into a :class:`Scene`.

    Each trimesh geometry node becomes one mesh with its scene-graph transform; ``materials`` holds
    trimesh material names (``material`` indexes it, -1 where a geometry has none).  Vertex normals
    come from the file when it has them (trimesh otherwise computes smooth ones from faces).
    """
    import trimesh
    source = os.fspath(path)
    if not os.path.exists(source):
        raise SmitsError(f"{source}: no such file")
    try:
        loaded = trimesh.load(source, force="scene", process=False)
    except Exception as exc:
        raise SmitsError(f"{source}: cannot load as a mesh file ({type(exc).__name__}: {exc})") from None
    materials: list[str] = []
    index: dict[str, int] = {}
    finished = []
    for node in loaded.graph.nodes_geometry:
        matrix, geom_name = loaded.graph[node]
        geom = loaded.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        name = f"{node}"
        verts = np.asarray(geom.vertices, np.float64)
        if not np.isfinite(verts).all():
            raise SmitsError(f"{source}: {name}: vertices have NaN or infinite values")
        faces = np.asarray(geom.faces, np.int64)
        normals = None
        try:
            vn = np.asarray(geom.vertex_normals, np.float64)
            if vn.shape == verts.shape and np.isfinite(vn).all():
                normals = vn[faces]
        except Exception:
            normals = None
        st = None
        uv = getattr(geom.visual, "uv", None)
        if uv is not None and len(uv) == len(verts):
            st = np.asarray(uv, np.float64)[faces][..., :2]
        mat = getattr(geom.visual, "material", None)
        mi = -1
        if mat is not None:
            mname = getattr(mat, "name", None) or f"material{len(materials)}"
            if mname not in index:
                index[mname] = len(materials)
                materials.append(mname)
            mi = index[mname]
        part = _Part(name, "Mesh", verts, faces, normals, st, None, np.full(len(faces), mi, np.int32),
                     "uv" if st is not None else None)
        # trimesh matrices are column-vector (M @ p); the USD-style helpers use row vectors (p @ M)
        fin = _finish(part, np.asarray(matrix, np.float64).T, source)
        if fin is not None:
            finished.append((fin, MeshInfo(name, 0, 0, fin.has_uv, part.uv_name)))
    return _assemble(finished, materials, source, [])


def load_scene(path, **kwargs) -> Scene:
    """USD (.usd, .usda, .usdc, .usdz) through :func:`load_usd_scene`, anything else through trimesh."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext in (".usd", ".usda", ".usdc", ".usdz"):
        return load_usd_scene(path, **kwargs)
    return load_mesh_file(path)
