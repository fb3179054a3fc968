"""UsdPrimvarReader_* and UsdTransform2d evaluation over shading points."""

from __future__ import annotations

import math
import warnings

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.patterns.points import ShadingPoints

__all__ = ["PrimvarReader", "PRIMVAR_READER_TYPES", "Transform2d"]

# type -> (components, numpy dtype, default fallback) as in usdShaders' shaderDefs.usda
PRIMVAR_READER_TYPES = {
    "float": (1, np.float64, 0.0),
    "float2": (2, np.float64, (0.0, 0.0)),
    "float3": (3, np.float64, (0.0, 0.0, 0.0)),
    "float4": (4, np.float64, (0.0, 0.0, 0.0, 0.0)),
    "int": (1, np.int64, 0),
    "string": (1, object, ""),
    "normal": (3, np.float64, (0.0, 0.0, 0.0)),
    "point": (3, np.float64, (0.0, 0.0, 0.0)),
    "vector": (3, np.float64, (0.0, 0.0, 0.0)),
    # matrix4d; the result is (N, 4, 4) (row-major, as Gf.Matrix4d)
    "matrix": (16, np.float64, tuple(np.eye(4).ravel())),
}


class PrimvarReader:
    """``UsdPrimvarReader_<type>``: read ``varname`` from ``points.primvars``.

    ``evaluate(points)`` returns (N,) for float/int/string and (N,k) for the
    tuple types.  A missing primvar gives the fallback (with one warning per
    reader); a primvar of the wrong width raises :class:`SmitsError`.
    """

    def __init__(self, varname: str, type: str = "float", fallback=None):
        if type not in PRIMVAR_READER_TYPES:
            raise SmitsError(
                f"PrimvarReader.type: expected one of {sorted(PRIMVAR_READER_TYPES)}, got {type!r}")
        if not isinstance(varname, str):
            raise SmitsError(f"PrimvarReader.varname: expected a string, got {varname!r}")
        k, dtype, default = PRIMVAR_READER_TYPES[type]
        self.varname = varname
        self.type = type
        if fallback is None:
            fallback = default
        if dtype is object:
            if not isinstance(fallback, str):
                raise SmitsError(f"PrimvarReader.fallback: expected a string, got {fallback!r}")
            self.fallback = fallback
        else:
            fb = np.asarray(fallback, dtype=dtype).reshape(-1)
            if fb.size != k:
                raise SmitsError(
                    f"PrimvarReader.fallback: UsdPrimvarReader_{type} needs {k} component(s), got {fb.size}")
            self.fallback = fb
        self._warned = False

    @property
    def shader_id(self) -> str:
        return f"UsdPrimvarReader_{self.type}"

    def _fallback_array(self, n):
        k, dtype, _ = PRIMVAR_READER_TYPES[self.type]
        if dtype is object:
            out = np.empty(n, dtype=object)
            out[:] = self.fallback
            return out
        if k == 1:
            return np.full(n, self.fallback[0], dtype=dtype)
        if self.type == "matrix":
            return np.tile(self.fallback.reshape(1, 4, 4), (n, 1, 1))
        return np.tile(self.fallback, (n, 1))

    def evaluate(self, points: ShadingPoints) -> np.ndarray:
        n = points.n
        value = points.primvars.get(self.varname) if self.varname else None
        if value is None:
            if not self._warned:
                warnings.warn(
                    f"{self.shader_id}: primvar {self.varname!r} not found on the shading points; "
                    f"using the fallback {self.fallback!r}", stacklevel=2)
                self._warned = True
            return self._fallback_array(n)
        k, dtype, _ = PRIMVAR_READER_TYPES[self.type]
        arr = np.asarray(value)
        if dtype is object:
            return arr.reshape(n).astype(object)
        if k == 1:
            if arr.ndim == 2 and arr.shape[1] != 1:
                raise SmitsError(
                    f"{self.shader_id}: primvar {self.varname!r} has {arr.shape[1]} components, expected 1")
            return arr.reshape(n).astype(dtype)
        if self.type == "matrix":
            if arr.shape not in ((n, 16), (n, 4, 4)):
                raise SmitsError(
                    f"{self.shader_id}: primvar {self.varname!r} has shape {arr.shape}, expected ({n}, 4, 4)")
            return arr.reshape(n, 4, 4).astype(dtype)
        if arr.ndim != 2 or arr.shape[1] != k:
            raise SmitsError(
                f"{self.shader_id}: primvar {self.varname!r} has shape {arr.shape}, expected ({n}, {k})")
        return arr.astype(dtype)


class Transform2d:
    """``UsdTransform2d``: ``result = in * scale * rotate + translation``.

    That is: scale about the origin, then rotate counter-clockwise by
    ``rotation`` degrees about the origin, then translate.
    """

    def __init__(self, rotation: float = 0.0, scale=(1.0, 1.0), translation=(0.0, 0.0)):
        try:
            self.rotation = float(rotation)
            self.scale = np.asarray(scale, dtype=np.float64).reshape(2)
            self.translation = np.asarray(translation, dtype=np.float64).reshape(2)
        except (TypeError, ValueError) as exc:
            raise SmitsError(f"Transform2d: bad inputs ({exc})") from None
        if not (math.isfinite(self.rotation) and np.all(np.isfinite(self.scale))
                and np.all(np.isfinite(self.translation))):
            raise SmitsError("Transform2d: rotation, scale and translation must be finite")

    @property
    def linear(self) -> np.ndarray:
        """The 2x2 matrix M with result = M @ in + translation."""
        a = math.radians(self.rotation)
        c, s = math.cos(a), math.sin(a)
        rot = np.array([[c, -s], [s, c]])
        return rot @ np.diag(self.scale)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 homogeneous matrix acting on column vectors (s, t, 1)."""
        m = np.eye(3)
        m[:2, :2] = self.linear
        m[:2, 2] = self.translation
        return m

    def apply(self, st) -> np.ndarray:
        """Transform (N,2) coordinates."""
        st = np.asarray(st, dtype=np.float64)
        if st.ndim != 2 or st.shape[1] != 2:
            raise SmitsError(f"Transform2d.apply: expected (N, 2) coordinates, got shape {st.shape}")
        return st @ self.linear.T + self.translation

    def apply_vectors(self, d) -> np.ndarray:
        """Transform (N,2) derivatives (linear part only)."""
        d = np.asarray(d, dtype=np.float64)
        return d @ self.linear.T

    def transform_points(self, points: ShadingPoints) -> ShadingPoints:
        """A copy of ``points`` with st and its derivatives transformed."""
        return points.with_st(self.apply(points.st),
                              self.apply_vectors(points.dst_dx),
                              self.apply_vectors(points.dst_dy))

    def evaluate(self, points: ShadingPoints, st=None) -> np.ndarray:
        """``outputs:result`` for ``in`` = ``st`` (default ``points.st``)."""
        return self.apply(points.st if st is None else st)
