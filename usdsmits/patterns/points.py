"""Shading points: the per-point inputs that pattern nodes read.

A :class:`ShadingPoints` holds ``n`` points: texture coordinates ``st`` with
their screen (or texel-footprint) derivatives, the world-space position and
shading frame, and any number of named primvars.  Only ``st`` is required;
the other arrays default to zero derivatives, the origin and the canonical
frame (tangent +X, bitangent +Y, normal +Z).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["ShadingPoints"]


def _as_array(name, value, n, k, default):
    """Return ``value`` as a float64 C-contiguous (n, k) array (or the default)."""
    if value is None:
        out = np.empty((n, k), dtype=np.float64)
        out[:] = default
        return out
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SmitsError(f"ShadingPoints.{name}: not numeric ({exc})") from None
    if arr.shape != (n, k):
        raise SmitsError(
            f"ShadingPoints.{name}: expected shape ({n}, {k}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise SmitsError(f"ShadingPoints.{name}: non-finite value at point {bad}")
    return np.ascontiguousarray(arr)


@dataclass
class ShadingPoints:
    """``n`` shading points (all arrays have ``n`` rows).

    st         (N,2)  texture coordinates, USD convention (origin bottom-left)
    dst_dx     (N,2)  d(st)/dx: footprint derivative along screen/texel x
    dst_dy     (N,2)  d(st)/dy
    position   (N,3)  world-space position
    normal     (N,3)  world-space shading normal
    tangent    (N,3)  world-space tangent (direction of increasing s)
    bitangent  (N,3)  world-space bitangent (direction of increasing t)
    primvars   name -> (N,) or (N,k) array
    """

    st: np.ndarray
    dst_dx: np.ndarray | None = None
    dst_dy: np.ndarray | None = None
    position: np.ndarray | None = None
    normal: np.ndarray | None = None
    tangent: np.ndarray | None = None
    bitangent: np.ndarray | None = None
    primvars: dict = field(default_factory=dict)

    def __post_init__(self):
        try:
            st = np.asarray(self.st, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise SmitsError(f"ShadingPoints.st: not numeric ({exc})") from None
        if st.ndim != 2 or st.shape[1] != 2:
            raise SmitsError(f"ShadingPoints.st: expected shape (N, 2), got {st.shape}")
        n = st.shape[0]
        self.st = _as_array("st", st, n, 2, 0.0)
        self.dst_dx = _as_array("dst_dx", self.dst_dx, n, 2, 0.0)
        self.dst_dy = _as_array("dst_dy", self.dst_dy, n, 2, 0.0)
        self.position = _as_array("position", self.position, n, 3, 0.0)
        self.normal = _as_array("normal", self.normal, n, 3, (0.0, 0.0, 1.0))
        self.tangent = _as_array("tangent", self.tangent, n, 3, (1.0, 0.0, 0.0))
        self.bitangent = _as_array("bitangent", self.bitangent, n, 3, (0.0, 1.0, 0.0))
        if self.primvars is None:
            self.primvars = {}
        if not isinstance(self.primvars, dict):
            raise SmitsError(
                f"ShadingPoints.primvars: expected a dict of arrays, got {type(self.primvars).__name__}")
        checked = {}
        for name, value in self.primvars.items():
            if not isinstance(name, str) or not name:
                raise SmitsError(f"ShadingPoints.primvars: primvar names must be non-empty strings, got {name!r}")
            arr = np.asarray(value)
            if arr.ndim not in (1, 2) or arr.shape[0] != n:
                raise SmitsError(
                    f"ShadingPoints.primvars[{name!r}]: expected shape ({n},) or ({n}, k), got {arr.shape}")
            checked[name] = arr
        self.primvars = checked

    @property
    def n(self) -> int:
        """Number of points."""
        return self.st.shape[0]

    def __len__(self) -> int:
        return self.n

    def with_st(self, st, dst_dx=None, dst_dy=None) -> "ShadingPoints":
        """A copy with new texture coordinates (and derivatives, if given)."""
        st_arr = np.asarray(st) if st is not None else None
        if st_arr is not None and st_arr.shape == (self.n, 2):
            # the other arrays were checked when this set was made: check only the new ones
            out = copy.copy(self)
            n = self.n
            out.st = _as_array("st", st_arr, n, 2, 0.0)
            out.dst_dx = self.dst_dx if dst_dx is None else _as_array("dst_dx", dst_dx, n, 2, 0.0)
            out.dst_dy = self.dst_dy if dst_dy is None else _as_array("dst_dy", dst_dy, n, 2, 0.0)
            out.primvars = dict(self.primvars)
            return out
        return replace(
            self, st=st,
            dst_dx=self.dst_dx if dst_dx is None else dst_dx,
            dst_dy=self.dst_dy if dst_dy is None else dst_dy,
            primvars=dict(self.primvars))

    def world_from_tangent(self, v) -> np.ndarray:
        """Turn tangent-space vectors (N,3) (e.g. a decoded normal map) into world space.

        ``v[:,0]`` runs along ``tangent``, ``v[:,1]`` along ``bitangent`` and
        ``v[:,2]`` along ``normal``; the result is normalized.
        """
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (self.n, 3):
            raise SmitsError(f"world_from_tangent: expected shape ({self.n}, 3), got {v.shape}")
        w = (v[:, 0:1] * self.tangent + v[:, 1:2] * self.bitangent
             + v[:, 2:3] * self.normal)
        length = np.linalg.norm(w, axis=1, keepdims=True)
        return w / np.where(length > 0.0, length, 1.0)
