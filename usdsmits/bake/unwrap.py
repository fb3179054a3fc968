"""Automatic UV unwrap for meshes without UVs (``--auto-uv``), through xatlas.

xatlas (https://github.com/jpcy/xatlas, Python bindings ``xatlas`` on PyPI, MIT) segments the mesh
into charts, parametrizes them (LSCM) and packs them into one atlas in ``[0, 1]^2`` (UDIM tile 1001)
with ``padding`` texels between charts at the bake resolution, so charts do not overlap and
dilation has room.  The scene's triangles are per corner, so corners are first welded by exact
position into a vertex list (xatlas needs connectivity to grow charts); face order is kept.
Tangents are recomputed from the new UVs the way :mod:`usdsmits.trace.scene` does it.  xatlas
runs in a child Python process (arrays through a temporary ``.npz``), because it crashes on some
inputs; a crash or failure is a :class:`~usdsmits.errors.SmitsError` naming the mesh.  xatlas is
slow on big meshes (about 6 s for 80k triangles, 27 s for 180k on one core here).
"""

from __future__ import annotations

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["auto_unwrap", "xatlas_available"]


def xatlas_available() -> bool:
    import importlib.util
    return importlib.util.find_spec("xatlas") is not None


# xatlas runs in a child process: it crashes (SIGSEGV) on some inputs (jpcy/xatlas#151; here e.g. a
# 6-times subdivided icosphere), which must become an error naming the mesh, not kill the bake.
_CHILD = r"""
import sys
import numpy as np
import xatlas
src, dst, res, pad = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
d = np.load(src)
verts, faces = np.ascontiguousarray(d["verts"], np.float32), np.ascontiguousarray(d["faces"], np.uint32)
def run(resolution):
    atlas = xatlas.Atlas()
    atlas.add_mesh(verts, faces)
    pack = xatlas.PackOptions()
    pack.resolution = resolution
    pack.padding = pad
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    return atlas
atlas = run(res)
if atlas.atlas_count != 1:   # charts did not fit one atlas at this density: let xatlas pick the size
    atlas = run(0)
vmapping, indices, uvs = atlas[0]
np.savez(dst, vmapping=vmapping, indices=indices, uvs=uvs)
"""


def _run_xatlas(verts, faces, resolution, padding, where):
    import os
    import signal
    import subprocess
    import sys
    import tempfile
    with tempfile.TemporaryDirectory(prefix="usdsmits-xatlas-") as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        np.savez(src, verts=verts, faces=faces)
        proc = subprocess.run([sys.executable, "-c", _CHILD, src, dst, str(resolution), str(padding)],
                              capture_output=True, text=True)
        if proc.returncode != 0 or not os.path.exists(dst):
            if proc.returncode < 0:
                try:
                    why = f"xatlas crashed ({signal.Signals(-proc.returncode).name})"
                except ValueError:
                    why = f"xatlas crashed (signal {-proc.returncode})"
            else:
                lines = (proc.stderr or "").strip().splitlines()
                why = f"xatlas failed ({lines[-1] if lines else 'exit status %d' % proc.returncode})"
            raise SmitsError(f"{where}: automatic UV unwrap failed: {why}; author UVs for this mesh")
        with np.load(dst) as out:
            return out["vmapping"], out["indices"], out["uvs"]


def auto_unwrap(scene, mesh, resolution: int = 1024, padding: int = 2):
    """Unwrap one mesh of ``scene`` (index, MeshInfo, prim path or ``(first, count)``).

    Returns ``(st, tangents)``: ``(count, 3, 2)`` float32 corner st in ``[0, 1]^2`` and
    ``(count, 3, 4)`` float32 tangents (xyz and bitangent sign) matching them.
    """
    from usdsmits.bake.raster import _resolve_mesh
    from usdsmits.trace.scene import _uv_tangents
    name, first, count, _, _ = _resolve_mesh(scene, mesh)
    where = f"{scene.source}: {name}" if scene.source else name
    if not xatlas_available():
        raise SmitsError(f"{where}: --auto-uv needs the xatlas package (pip install xatlas)")
    pos = np.asarray(scene.positions[first:first + count], np.float32)
    verts, inverse = np.unique(pos.reshape(-1, 3), axis=0, return_inverse=True)
    faces = inverse.reshape(count, 3).astype(np.uint32)
    vmapping, indices, uvs = _run_xatlas(verts.astype(np.float32), faces, int(resolution), int(padding), where)
    if indices.shape != faces.shape or not np.array_equal(vmapping[indices], faces):
        raise SmitsError(f"{where}: automatic UV unwrap changed the triangles ({len(indices)} for {count})")
    st = np.asarray(uvs, np.float64)[indices]                        # (count, 3, 2)
    st = np.clip(st, 0.0, 1.0)
    p64 = pos.astype(np.float64)
    n64 = np.asarray(scene.normals[first:first + count], np.float64)
    tangents = _uv_tangents(p64, faces.astype(np.int64), st, n64)
    return st.astype(np.float32), tangents.astype(np.float32)
