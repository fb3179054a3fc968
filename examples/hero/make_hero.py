"""Regenerate the hero scene of ``make demo``: ``examples/hero/painted_metal_ball.usda``.

The five-layer painted metal of ``examples/materials/painted_metal.usda`` (base metal, rust, dirt,
oil and a decal, textured masks) on the shader ball of :func:`usdsmits.demo_scene.shader_ball_stage`
(22k triangles, pedestal, floor, sky dome ``sky.exr`` written beside it, key light, camera).  The
material's textures are referenced by relative path (``../materials/textures/*.png``), so the
scene works from any checkout.  Run: ``python examples/hero/make_hero.py``.
"""

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))


def main():
    from pxr import Usd

    import usdsmits  # noqa: F401
    from usdsmits.demo_scene import shader_ball_stage
    from usdsmits.usd.material import read_material, smits_materials

    src = os.path.join(HERE, "..", "materials", "painted_metal.usda")
    stage = Usd.Stage.Open(src)
    graph = read_material(smits_materials(stage)[0])
    out = shader_ball_stage(os.path.join(HERE, "painted_metal_ball.usda"), graph)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
