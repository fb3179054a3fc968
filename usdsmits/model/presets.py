"""Example materials used by the demo and the documentation (linear Rec.709).

These are the evaluator-level examples; the USD examples under
``examples/materials/`` describe the same looks as Smits networks.
"""

from usdsmits.model.params import SmitsParams

__all__ = ["PRESETS"]

PRESETS = {
    "copper": SmitsParams(color=(0.955, 0.637, 0.538), roughness=0.25, metallic=1.0),
    "red plastic": SmitsParams(color=(0.60, 0.04, 0.03), roughness=0.2, metallic=0.0),
    "rough rubber": SmitsParams(color=(0.05, 0.05, 0.05), roughness=0.85, metallic=0.0),
    "brushed aluminium": SmitsParams(color=(0.913, 0.922, 0.924), roughness=0.35, metallic=1.0, anisotropy=0.8),
    "leaf": SmitsParams(color=(0.10, 0.28, 0.04), roughness=0.45, metallic=0.0, transmission=0.55,
                        transmission_color=(0.55, 0.85, 0.15), thin=True),
}
