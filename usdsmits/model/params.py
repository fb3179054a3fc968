"""Layer parameters of the Smits model (DESIGN §3, "Layer inputs").

``SmitsParams`` holds one layer's artist inputs. Each field takes a scalar or
an array over N shading points (colors ``(3,)`` or ``(N, 3)``, linear in the
working space) and broadcasts; invalid values raise :class:`SmitsError`
naming the field. Presence and mode belong to layers
(:class:`usdsmits.model.layering.Layer`), emission and opacity to the surface.

USD names are the camelCase of these fields (``diffuse_scale`` is
``inputs:diffuseScale``); :data:`USD_NAMES` maps one to the other.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["SmitsParams", "PARAM_SPECS", "USD_NAMES", "ParamSpec"]


@dataclass(frozen=True)
class ParamSpec:
    """Domain of one input: kind ('color', 'float', 'bool'), default, range."""

    name: str
    kind: str
    default: Any
    low: float | None = None
    high: float | None = None
    help: str = ""

    @property
    def usd_name(self) -> str:
        head, *rest = self.name.split("_")
        return head + "".join(w.capitalize() for w in rest)


_INF = math.inf
PARAM_SPECS = (
    ParamSpec("color", "color", (0.5, 0.5, 0.5), 0.0, _INF,
              "Surface color: diffuse color, and the highlight color of metals."),
    ParamSpec("roughness", "float", 0.5, 0.0, 1.0,
              "Perceptual roughness: widens both highlights and moves highlight energy into diffuse."),
    ParamSpec("metallic", "float", 0.0, 0.0, 1.0,
              "0 for dielectrics (white highlights, subsurface diffuse), 1 for metals (colored highlights, no subsurface)."),
    ParamSpec("diffuse_scale", "float", 1.0, 0.0, _INF, "Cheat: scales the diffuse lobe."),
    ParamSpec("specular_scale", "float", 1.0, 0.0, _INF, "Cheat: scales the broad specular lobe."),
    ParamSpec("reflection_scale", "float", 1.0, 0.0, _INF, "Cheat: scales the sharp reflection lobe."),
    ParamSpec("specular_tint", "color", (1.0, 1.0, 1.0), 0.0, _INF, "Cheat: tints the broad specular lobe."),
    ParamSpec("reflection_tint", "color", (1.0, 1.0, 1.0), 0.0, _INF, "Cheat: tints the sharp reflection lobe."),
    ParamSpec("specular_size", "float", 1.0, 0.0, _INF, "Cheat: scales the specular cone angle."),
    ParamSpec("reflection_size", "float", 1.0, 0.0, _INF, "Cheat: scales the reflection cone angle."),
    ParamSpec("fresnel_normal_scale", "float", 1.0, 0.0, _INF,
              "Cheat: scales the dielectric reflectance at normal incidence (an index-of-refraction knob)."),
    ParamSpec("fresnel_grazing_scale", "float", 1.0, 0.0, _INF,
              "Cheat: reflectance of the highlights at grazing angles (1 is physical)."),
    ParamSpec("anisotropy", "float", 0.0, -1.0, 1.0,
              "Stretches highlights along the tangent (> 0) or the bitangent (< 0)."),
    ParamSpec("anisotropy_rotation", "float", 0.0, -_INF, _INF,
              "Rotates the anisotropy direction around the normal, in turns (0..1)."),
    ParamSpec("transmission", "float", 0.0, 0.0, 1.0,
              "Share of the non-metallic energy that goes through the surface."),
    ParamSpec("transmission_color", "color", (1.0, 1.0, 1.0), 0.0, _INF, "Color of transmitted light."),
    ParamSpec("thin", "bool", False, help="Thin surface (leaf, paper): light goes straight through, no refraction."),
    ParamSpec("diffuse_transmission_scale", "float", 1.0, 0.0, _INF, "Cheat: scales transmitted diffuse."),
    ParamSpec("specular_transmission_scale", "float", 1.0, 0.0, _INF, "Cheat: scales transmitted specular."),
    ParamSpec("refraction_scale", "float", 1.0, 0.0, _INF, "Cheat: scales the sharp refraction lobe."),
)

USD_NAMES = {spec.name: spec.usd_name for spec in PARAM_SPECS}
_SPEC_BY_NAME = {spec.name: spec for spec in PARAM_SPECS}


def _check_field(spec: ParamSpec, value) -> np.ndarray:
    if spec.kind == "bool":
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise SmitsError(f"{spec.name}: expected a boolean, got {value!r}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise SmitsError(f"{spec.name}: not a finite value")
        if arr.ndim > 1:
            raise SmitsError(f"{spec.name}: expected a scalar or an (N,) array, got shape {arr.shape}")
        return arr.astype(bool)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SmitsError(f"{spec.name}: expected a number, got {value!r}") from None
    if spec.kind == "color":
        if arr.ndim == 0:
            arr = np.repeat(arr, 3)
        if arr.shape[-1:] != (3,) or arr.ndim > 2:
            raise SmitsError(f"{spec.name}: expected an RGB color (3,) or (N, 3), got shape {arr.shape}")
    elif arr.ndim > 1:
        raise SmitsError(f"{spec.name}: expected a scalar or an (N,) array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = "NaN" if np.any(np.isnan(arr)) else "an infinite value"
        raise SmitsError(f"{spec.name}: {bad} is not allowed")
    if spec.low is not None and np.any(arr < spec.low):
        what = "negative" if spec.low == 0.0 else f"below {spec.low:g}"
        raise SmitsError(f"{spec.name}: {what} values are not allowed (min {arr.min():g})")
    if spec.high is not None and np.isfinite(spec.high) and np.any(arr > spec.high):
        raise SmitsError(f"{spec.name}: values above {spec.high:g} are not allowed (max {arr.max():g})")
    return arr


@dataclass(frozen=True)
class SmitsParams:
    """Inputs of one Smits layer.

    Parameters
    ----------
    color : (3,) or (N, 3)
        Linear working-space color. Default 0.5 gray.
    roughness, metallic : scalar or (N,)
        Artist roughness ρ ∈ [0, 1] (model roughness r = ρ²) and metallic m ∈ [0, 1].
    diffuse_scale … refraction_scale
        The cheats of DESIGN §3, neutral by default.

    Notes
    -----
    Values are validated and converted to float64 arrays on construction;
    ``n_points`` is the broadcast length (1 when every field is a scalar).

    Examples
    --------
    >>> p = SmitsParams(color=(0.95, 0.64, 0.54), roughness=0.2, metallic=1.0)
    >>> p.n_points
    1
    >>> SmitsParams(roughness=1.5)
    Traceback (most recent call last):
    ...
    usdsmits.errors.SmitsError: roughness: values above 1 are not allowed (max 1.5)
    """

    color: Any = (0.5, 0.5, 0.5)
    roughness: Any = 0.5
    metallic: Any = 0.0
    diffuse_scale: Any = 1.0
    specular_scale: Any = 1.0
    reflection_scale: Any = 1.0
    specular_tint: Any = (1.0, 1.0, 1.0)
    reflection_tint: Any = (1.0, 1.0, 1.0)
    specular_size: Any = 1.0
    reflection_size: Any = 1.0
    fresnel_normal_scale: Any = 1.0
    fresnel_grazing_scale: Any = 1.0
    anisotropy: Any = 0.0
    anisotropy_rotation: Any = 0.0
    transmission: Any = 0.0
    transmission_color: Any = (1.0, 1.0, 1.0)
    thin: Any = False
    diffuse_transmission_scale: Any = 1.0
    specular_transmission_scale: Any = 1.0
    refraction_scale: Any = 1.0
    n_points: int = field(init=False, repr=False, compare=False, default=1)

    def __post_init__(self):
        n = 1
        for spec in PARAM_SPECS:
            arr = _check_field(spec, getattr(self, spec.name))
            object.__setattr__(self, spec.name, arr)
            length = arr.shape[0] if (arr.ndim == 2 or (arr.ndim == 1 and spec.kind != "color")) else 1
            if length != 1:
                if n not in (1, length):
                    raise SmitsError(f"{spec.name}: {length} points do not broadcast against {n}")
                n = length
        object.__setattr__(self, "n_points", n)

    def broadcast(self, n: int | None = None) -> dict[str, np.ndarray]:
        """Every field as an array over ``n`` points (colors (n, 3), others (n,))."""
        n = self.n_points if n is None else n
        if self.n_points not in (1, n):
            raise SmitsError(f"parameters over {self.n_points} points do not broadcast against {n}")
        out = {}
        for spec in PARAM_SPECS:
            arr = getattr(self, spec.name)
            shape = (n, 3) if spec.kind == "color" else (n,)
            out[spec.name] = np.broadcast_to(arr, shape)
        return out

    def replace(self, **changes) -> "SmitsParams":
        """A copy with some fields changed (validated again)."""
        values = {spec.name: getattr(self, spec.name) for spec in PARAM_SPECS}
        unknown = set(changes) - set(values)
        if unknown:
            raise SmitsError(f"{sorted(unknown)[0]}: not a Smits layer input")
        values.update(changes)
        return SmitsParams(**values)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(spec.name for spec in PARAM_SPECS)


def spec(name: str) -> ParamSpec:
    return _SPEC_BY_NAME[name]
