"""Ray queries over a :class:`~usdsmits.trace.scene.Scene` with Embree (embreex).

Barycentrics follow Embree: a hit on triangle ``i`` at ``(u, v)`` is
``(1 - u - v) * P[i, 0] + u * P[i, 1] + v * P[i, 2]``.  Rays start at ``t = 0`` (callers offset
secondary rays themselves).  Misses: ``tri_id = -1``, ``t = inf``, ``u = v = 0``.
"""

from __future__ import annotations

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["Bvh"]


def _rays(origins, directions):
    o = np.ascontiguousarray(np.asarray(origins, dtype=np.float32).reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(directions, dtype=np.float32).reshape(-1, 3))
    if o.shape != d.shape:
        raise SmitsError(f"rays: origins {o.shape} and directions {d.shape} differ in shape")
    return o, d


class Bvh:
    """Embree BVH over all triangles of ``scene`` (one geometry; prim id = triangle index)."""

    def __init__(self, scene):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
        self.scene = scene
        self._embree = rtcore_scene.EmbreeScene()
        tris = np.ascontiguousarray(scene.positions, dtype=np.float32)
        self._mesh = TriangleMesh(self._embree, tris)

    def intersect(self, origins, directions, tmax=None):
        """Closest hits: ``(tri_id int32 (N,), t float32 (N,), u (N,), v (N,))``."""
        o, d = _rays(origins, directions)
        n = len(o)
        if n == 0:
            return (np.zeros(0, np.int32),) + tuple(np.zeros(0, np.float32) for _ in range(3))
        dists = None
        if tmax is not None:
            dists = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32), (n,)))
        res = self._embree.run(o, d, dists=dists, output=1)
        tri = np.asarray(res["primID"], np.int32)
        miss = np.asarray(res["geomID"]) < 0
        tri = np.where(miss, -1, tri).astype(np.int32)
        t = np.where(miss, np.inf, res["tfar"]).astype(np.float32)
        u = np.where(miss, 0.0, res["u"]).astype(np.float32)
        v = np.where(miss, 0.0, res["v"]).astype(np.float32)
        return tri, t, u, v

    def occluded(self, origins, directions, tmax):
        """``True`` where something lies on the ray within ``(0, tmax)``; ``tmax`` scalar or (N,)."""
        o, d = _rays(origins, directions)
        n = len(o)
        if n == 0:
            return np.zeros(0, bool)
        dists = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32), (n,)).copy())
        res = self._embree.run(o, d, dists=dists, query="OCCLUDED")
        return np.asarray(res) >= 0

    def surface(self, hit):
        """Interpolated attributes at hits.

        ``hit`` is the tuple from :meth:`intersect`.  Returns a dict of arrays over all N rays
        (zeros where ``valid`` is False): ``valid``, ``tri_id``, ``t``, ``position`` (N,3),
        ``normal`` (N,3, unit shading normal), ``geometric_normal`` (N,3, unit, winding side),
        ``st`` (N,2), ``tangent`` (N,4: unit xyz orthogonalized against the shading normal, w =
        bitangent sign), ``bitangent`` (N,3), ``has_uv`` (N,), ``material`` (N, -1 unbound or miss),
        ``mesh`` (N, -1 on miss).
        """
        tri, t, u, v = hit
        tri = np.asarray(tri)
        valid = tri >= 0
        idx = np.where(valid, tri, 0)
        s = self.scene
        u = np.asarray(u, np.float32)[:, None]
        v = np.asarray(v, np.float32)[:, None]
        w = 1.0 - u - v

        def interp(a):
            c = a[idx]
            out = w * c[:, 0] + u * c[:, 1] + v * c[:, 2]
            return np.where(valid[:, None], out, 0.0).astype(np.float32)

        p = interp(s.positions)
        n = interp(s.normals)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        tri_p = s.positions[idx]
        ng = np.cross(tri_p[:, 1] - tri_p[:, 0], tri_p[:, 2] - tri_p[:, 0])
        ng /= np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-30)
        ng[~valid] = 0
        tan = interp(s.tangents[..., :3])
        tan -= n * np.sum(tan * n, axis=1, keepdims=True)
        tn = np.linalg.norm(tan, axis=1, keepdims=True)
        tan = np.where(tn > 1e-12, tan / np.maximum(tn, 1e-30), 0.0)
        sign = np.where(s.tangents[idx, 0, 3] < 0, -1.0, 1.0).astype(np.float32)
        bit = np.cross(n, tan) * sign[:, None]
        return dict(
            valid=valid, tri_id=tri, t=np.asarray(t), position=p, normal=n.astype(np.float32),
            geometric_normal=ng.astype(np.float32), st=interp(s.st),
            tangent=np.concatenate([tan, sign[:, None]], axis=1).astype(np.float32),
            bitangent=bit.astype(np.float32),
            has_uv=np.where(valid, s.has_uv[idx], False),
            material=np.where(valid, s.material[idx], -1).astype(np.int32),
            mesh=np.where(valid, s.mesh[idx], -1).astype(np.int32))
