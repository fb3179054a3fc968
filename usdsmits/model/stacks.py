"""The layered stacks of the accuracy suite (lacquer over metal, dust over copper, …).

Shared by ``bench/layering_accuracy.py`` (which publishes the table) and the
tests (which enforce its tolerances), so both measure the same stacks.
"""

import numpy as np

from usdsmits.model.layering import Layer, Stack
from usdsmits.model.params import SmitsParams

__all__ = ["ACCURACY_STACKS"]

_COPPER = SmitsParams(color=(0.955, 0.637, 0.538), roughness=0.15, metallic=1.0)
_GOLD = SmitsParams(color=(1.0, 0.766, 0.336), roughness=0.05, metallic=1.0)
_PAINT = SmitsParams(color=(0.6, 0.05, 0.04), roughness=0.5)
_WHITE_PAINT = SmitsParams(color=(0.85, 0.85, 0.85), roughness=0.7)
_LACQUER = SmitsParams(color=(1, 1, 1), roughness=0.0, transmission=1.0)
_BLUE_LACQUER = SmitsParams(color=(1, 1, 1), roughness=0.05, transmission=1.0, transmission_color=(0.3, 0.45, 0.95))
_AMBER = SmitsParams(color=(1, 1, 1), roughness=0.25, transmission=1.0, transmission_color=(0.95, 0.75, 0.35))
_DUST = SmitsParams(color=(0.55, 0.5, 0.45), roughness=1.0)
_MATTE = SmitsParams(color=(1, 1, 1), roughness=0.8, transmission=0.6)
_RUST = SmitsParams(color=(0.35, 0.12, 0.05), roughness=0.85)
_WATER = SmitsParams(color=(1, 1, 1), roughness=0.02, transmission=1.0, fresnel_normal_scale=0.4)
_LEAF = SmitsParams(color=(0.1, 0.3, 0.05), roughness=0.5, transmission=0.5, transmission_color=(0.5, 0.9, 0.2),
                    thin=True)
_VEIN = SmitsParams(color=(0.35, 0.45, 0.15), roughness=0.6, transmission=0.2, thin=True)
_STEEL = SmitsParams(color=(0.56, 0.57, 0.58), roughness=0.2, metallic=1.0)
_BUMP = np.array([0.25, 0.1, 1.0]) / np.linalg.norm([0.25, 0.1, 1.0])

#: name -> Stack. Views are given per stack by the bench (several angles).
ACCURACY_STACKS = {
    "lacquer over copper": Stack([Layer(_COPPER), Layer(_LACQUER, mode="coat")]),
    "lacquer over red paint": Stack([Layer(_PAINT), Layer(_LACQUER, mode="coat")]),
    "dust over copper (0.5)": Stack([Layer(_COPPER), Layer(_DUST, presence=0.5)]),
    "two coats over gold": Stack([Layer(_GOLD), Layer(_LACQUER, mode="coat"), Layer(_BLUE_LACQUER, mode="coat")]),
    "rough coat over smooth gold": Stack([Layer(_GOLD), Layer(_AMBER, mode="coat")]),
    "tinted coat over white paint": Stack([Layer(_WHITE_PAINT), Layer(_BLUE_LACQUER, mode="coat")]),
    "lacquer over white paint": Stack([Layer(_WHITE_PAINT), Layer(_LACQUER.replace(roughness=0.05), mode="coat")]),
    "rough lacquer over white paint": Stack([Layer(_WHITE_PAINT),
                                             Layer(_LACQUER.replace(roughness=0.5), mode="coat")]),
    "matte spray (0.5) over lacquered bumped copper": Stack([
        Layer(_COPPER, normal=_BUMP), Layer(_LACQUER, mode="coat"), Layer(_MATTE, mode="coat", presence=0.5)]),
    "leaf with veins (0.4)": Stack([Layer(_LEAF), Layer(_VEIN, presence=0.4)]),
    "rust (0.6) over painted steel": Stack([Layer(_STEEL), Layer(_PAINT, presence=0.8), Layer(_RUST, presence=0.6)]),
    "water drops (0.3) over rough steel": Stack([Layer(_STEEL.replace(roughness=0.5)),
                                                 Layer(_WATER, mode="coat", presence=0.3)]),
    "amber lacquer (0.7) over bumped steel": Stack([Layer(_STEEL, normal=_BUMP),
                                                    Layer(_AMBER, mode="coat", presence=0.7)]),
}
