"""What a conversion did, per material: the :class:`ConversionReport` of :func:`usdsmits.convert`.

Per material and target: the target model and render context, the error figures of the fit
(``albedo_rmse``: RMSE of the directional albedo, RGB, over view angles; ``bsdf_rel_l1``: relative
L1 of the cosine-weighted BSDF over view and light directions; ``sphere_rmse``: RMSE of a lit-sphere
render relative to its mean), the features the target dropped, the textures written, and how the
inputs were carried (``constant``, ``textured``: per-texel lookups baked into new textures). The
same figures go onto the Material as ``SmitsConversionAPI`` (worst over the targets).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field

__all__ = ["TargetReport", "MaterialReport", "ConversionReport", "CONVERTER_REVISION", "converter_version"]

#: Bumped whenever a converter's output changes for the same input.
CONVERTER_REVISION = 2


def converter_version() -> str:
    from usdsmits import __version__

    return f"usdsmits {__version__} converters r{CONVERTER_REVISION}"


@dataclass
class TargetReport:
    model: str                      # UsdPreviewSurface, open_pbr_surface, standard_surface, SmitsSurface
    context: str                    # universal, mtlx, smits, or "mtlx-document"
    errors: dict = field(default_factory=dict)
    dropped: list = field(default_factory=list)
    textures: list = field(default_factory=list)
    inputs: str = "constant"        # constant | textured
    #: UsdPreviewSurface from a constant MaterialX source: the candidate the fit started from
    #: ("smits": through the Smits network, "direct": the parameter mapping; fit.mx_to_preview),
    #: its errors then against the MaterialX source itself; "" otherwise
    route: str = ""


@dataclass
class MaterialReport:
    path: str
    source_model: str
    source_context: str
    source_digest: str = ""
    status: str = "converted"       # converted | up-to-date | skipped
    reason: str = ""
    targets: dict = field(default_factory=dict)   # target name -> TargetReport

    def worst(self, key: str) -> float:
        values = [t.errors[key] for t in self.targets.values() if key in t.errors]
        return max(values) if values else 0.0


@dataclass
class ConversionReport:
    source: str
    output: str
    converter_version: str
    mtlx_model: str
    targets: list = field(default_factory=list)
    materials: list = field(default_factory=list)  # MaterialReport
    documents: list = field(default_factory=list)  # .mtlx documents written
    seconds: float = 0.0

    def material(self, path: str) -> MaterialReport:
        for m in self.materials:
            if m.path == path:
                return m
        raise KeyError(path)

    @property
    def converted(self) -> list:
        return [m for m in self.materials if m.status == "converted"]

    def to_dict(self) -> dict:
        return asdict(self)

    def write(self, path: str):
        """Write the report as JSON (atomically)."""
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as fh:
            json.dump(self.to_dict(), fh, indent=2, sort_keys=False)
            fh.write("\n")
        os.replace(tmp, path)

    def summary(self) -> str:
        n = len(self.converted)
        fresh = sum(m.status == "up-to-date" for m in self.materials)
        skipped = sum(m.status == "skipped" for m in self.materials)
        worst = max((m.worst("sphere_rmse") for m in self.converted), default=0.0)
        parts = [f"converted {n} material(s)"]
        if fresh:
            parts.append(f"{fresh} up to date")
        if skipped:
            parts.append(f"{skipped} skipped")
        parts.append(f"worst lit-sphere RMSE {worst:.3g}")
        return f"{self.output}: " + ", ".join(parts)
