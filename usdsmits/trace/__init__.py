"""Tracer scene and ray queries (see DESIGN.md section 7).

``load_usd_scene`` / ``load_mesh_file`` build a :class:`Scene` of flat per-triangle-corner arrays;
``Bvh`` wraps Embree for closest-hit and occlusion queries and interpolates surface attributes.
"""

from usdsmits.trace.scene import (MeshInfo, Scene, SceneWarning, load_mesh_file, load_scene,
                                  load_usd_scene)


def __getattr__(name):  # embreex is imported only when ray queries are wanted
    if name == "Bvh":
        from usdsmits.trace.bvh import Bvh
        return Bvh
    raise AttributeError(name)


__all__ = ["Scene", "MeshInfo", "SceneWarning", "load_usd_scene", "load_mesh_file", "load_scene", "Bvh"]
