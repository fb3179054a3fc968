"""UsdUVTexture evaluation: filtered texture lookups through OpenImageIO.

Two paths give the same answer (to float rounding, see ``tests/test_patterns.py``):

* ``evaluate(points)``: OpenImageIO's ``TextureSystem``, one point at a time
  (about 1 us per lookup plus Python overhead), with the st derivatives;
* ``evaluate(points, fast=True)``: the vectorized :class:`~usdsmits.patterns.mip.MipTexture`
  kernel over the MIP levels, for bakes of millions of points.

Conventions (UsdUVTexture, usdShaders' shaderDefs.usda): USD st has its origin
at the bottom-left, OpenImageIO's t at the top, so lookups use ``t' = 1 - t``
(and negated t derivatives).  Channels expand as the spec says (1 channel:
rgb = r, a = 1; 2 channels: rgb = first, a = second; 3 channels: a = 1).  The
colour decoding (``sourceColorSpace``) is applied to rgb after filtering, then
``value * scale + bias`` to all four channels.  A texture that cannot be read
gives ``fallback`` (unscaled) and one warning per file.  ``<UDIM>`` in the file
name selects tile ``1001 + floor(s) + 10 floor(t)`` per point (tiles 1001-1100;
within a tile the lookup clamps); missing tiles give the fallback.
"""

from __future__ import annotations

import glob
import os
import re
import threading
import warnings

import numba
import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.patterns.colorspace import WORKING_SPACES, to_working_space
from usdsmits.patterns.mip import MipTexture
from usdsmits.patterns.points import ShadingPoints

__all__ = ["UVTexture", "texture_info", "WRAP_MODES", "SOURCE_COLOR_SPACES",
           "resolve_udim", "clear_texture_caches"]

WRAP_MODES = ("black", "clamp", "repeat", "mirror", "useMetadata")
SOURCE_COLOR_SPACES = ("raw", "sRGB", "auto")
_EXTRA_SOURCES = ("lin_rec709", "acescg")  # linear colour textures (extension)
OUTPUTS = ("r", "g", "b", "a", "rgb", "rgba")
UDIM_TOKEN = "<UDIM>"

_lock = threading.Lock()
_warned_files: set = set()
_mip_cache: dict = {}
_info_cache: dict = {}
_ts = None

# OpenImageIO "wrapmodes" metadata words -> our wrap names
_OIIO_WRAP_WORDS = {"black": "black", "clamp": "clamp", "periodic": "repeat",
                    "mirror": "mirror", "default": "black"}


def _oiio():
    import OpenImageIO as oiio
    return oiio


def _texture_system():
    global _ts
    with _lock:
        if _ts is None:
            oiio = _oiio()
            _ts = oiio.TextureSystem(shared=False)
            # Untiled, un-MIP-mapped images (PNG, JPEG) get a pyramid built in memory.
            _ts.attribute("automip", 1)
            _ts.attribute("autotile", 64)
        return _ts


def clear_texture_caches():
    """Forget loaded textures, file information and the warn-once memory."""
    global _ts
    with _lock:
        _mip_cache.clear()
        _info_cache.clear()
        _warned_files.clear()
        if _ts is not None:
            _ts.invalidate_all(True)


def _warn_once(path: str, why: str):
    with _lock:
        if path in _warned_files:
            return
        _warned_files.add(path)
    warnings.warn(f"UsdUVTexture: {why} {path!r}; using the fallback", stacklevel=3)


def _file_key(path):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (os.path.abspath(path), st.st_mtime_ns, st.st_size)


def _image_info(path):
    """(width, height, nchannels, format, nmiplevels, wrapmodes) or None if unreadable."""
    key = _file_key(path)
    if key is None:
        return None
    with _lock:
        if key in _info_cache:
            return _info_cache[key]
    oiio = _oiio()
    inp = oiio.ImageInput.open(path)
    if inp is None:
        oiio.geterror()
        info = None
    else:
        try:
            spec = inp.spec()
            nmips = 1
            while inp.seek_subimage(0, nmips):
                nmips += 1
            info = {
                "resolution": (spec.width, spec.height),
                "channels": spec.nchannels,
                "channel_names": tuple(spec.channelnames),
                "format": str(spec.format),
                "miplevels": nmips,
                "wrapmodes": spec.get_string_attribute("wrapmodes", ""),
            }
        finally:
            inp.close()
    with _lock:
        _info_cache[key] = info
    return info


def _udim_pattern(path):
    return re.compile("^" + re.escape(path).replace(re.escape(UDIM_TOKEN), r"(1\d\d\d)") + "$")


def resolve_udim(path: str, tile: int) -> str:
    """The file name of UDIM ``tile`` (1001-1100) for a path with ``<UDIM>``."""
    return path.replace(UDIM_TOKEN, str(int(tile)))


def _udim_tiles(path):
    pat = _udim_pattern(path)
    tiles = []
    for f in glob.glob(glob.escape(path).replace(glob.escape(UDIM_TOKEN), "1[0-9][0-9][0-9]")):
        m = pat.match(f)
        if m and 1001 <= int(m.group(1)) <= 1100:
            tiles.append(int(m.group(1)))
    return sorted(tiles)


def texture_info(path: str) -> dict:
    """Resolution, channels, pixel format, MIP levels and UDIM tiles of a texture.

    For a ``<UDIM>`` path the figures are those of the lowest tile and
    ``tiles`` lists the tiles found; for a plain file ``tiles`` is ``None``.
    Raises :class:`SmitsError` when nothing can be read.
    """
    path = os.fspath(path)
    if UDIM_TOKEN in path:
        tiles = _udim_tiles(path)
        if not tiles:
            raise SmitsError(f"texture_info: no UDIM tiles found for {path!r}")
        info = _image_info(resolve_udim(path, tiles[0]))
        if info is None:
            raise SmitsError(f"texture_info: cannot read tile {tiles[0]} of {path!r}")
        return dict(info, tiles=tiles)
    if not os.path.isfile(path):
        raise SmitsError(f"texture_info: no such file {path!r}")
    info = _image_info(path)
    if info is None:
        raise SmitsError(f"texture_info: OpenImageIO cannot read {path!r}")
    return dict(info, tiles=None)


def _vec4(name, value):
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SmitsError(f"UVTexture.{name}: expected 4 numbers, got {value!r}") from None
    if v.size != 4 or not np.all(np.isfinite(v)):
        raise SmitsError(f"UVTexture.{name}: expected 4 finite numbers, got {value!r}")
    return v


@numba.njit(cache=True, nogil=True)
def _expand_scale_bias(raw, scale, bias, out):
    """(n, C) filtered channels -> (n, 4) rgba (1 channel: rgb = r, a = 1; 2: rgb = first, a =
    second; 3: a = 1; 4+: the first four), each widened to float64, then ``* scale + bias``."""
    n, c = raw.shape
    for i in range(n):
        if c == 1:
            v = np.float64(raw[i, 0])
            r, g, b, a = v, v, v, 1.0
        elif c == 2:
            v = np.float64(raw[i, 0])
            r, g, b, a = v, v, v, np.float64(raw[i, 1])
        elif c == 3:
            r, g, b, a = np.float64(raw[i, 0]), np.float64(raw[i, 1]), np.float64(raw[i, 2]), 1.0
        else:
            r, g, b, a = np.float64(raw[i, 0]), np.float64(raw[i, 1]), np.float64(raw[i, 2]), np.float64(raw[i, 3])
        out[i, 0] = r * scale[0] + bias[0]
        out[i, 1] = g * scale[1] + bias[1]
        out[i, 2] = b * scale[2] + bias[2]
        out[i, 3] = a * scale[3] + bias[3]


class UVTexture:
    """``UsdUVTexture`` (inputs as in usdShaders' shaderDefs.usda).

    ``file`` may contain ``<UDIM>``.  ``working_space`` is where colour
    (non-raw) texture values end up (``lin_rec709`` or ``acescg``).
    ``filter``: ``"trilinear"`` (TextureSystem in MipMode.Trilinear,
    InterpMode.Bilinear: the same filter as the fast path) or ``"aniso"``
    (OpenImageIO's default anisotropic filter, TextureSystem path only).
    """

    def __init__(self, file, wrapS="useMetadata", wrapT="useMetadata",
                 fallback=(0.0, 0.0, 0.0, 1.0), scale=(1.0, 1.0, 1.0, 1.0),
                 bias=(0.0, 0.0, 0.0, 0.0), sourceColorSpace="auto",
                 working_space="lin_rec709", filter="trilinear"):
        self.file = os.fspath(file) if file is not None else ""
        for name, mode in (("wrapS", wrapS), ("wrapT", wrapT)):
            if mode not in WRAP_MODES:
                raise SmitsError(f"UVTexture.{name}: expected one of {WRAP_MODES}, got {mode!r}")
        self.wrapS = wrapS
        self.wrapT = wrapT
        self.fallback = _vec4("fallback", fallback)
        self.scale = _vec4("scale", scale)
        self.bias = _vec4("bias", bias)
        if sourceColorSpace not in SOURCE_COLOR_SPACES + _EXTRA_SOURCES:
            raise SmitsError(
                f"UVTexture.sourceColorSpace: expected one of {SOURCE_COLOR_SPACES}, got {sourceColorSpace!r}")
        self.sourceColorSpace = sourceColorSpace
        if working_space not in WORKING_SPACES:
            raise SmitsError(
                f"UVTexture.working_space: expected one of {WORKING_SPACES}, got {working_space!r}")
        self.working_space = working_space
        if filter not in ("trilinear", "aniso"):
            raise SmitsError(f"UVTexture.filter: expected 'trilinear' or 'aniso', got {filter!r}")
        self.filter = filter

    # ------------------------------------------------------------------ helpers
    def _wraps(self, info):
        words = [w.strip() for w in (info.get("wrapmodes") or "").split(",") if w.strip()]
        out = []
        for i, mode in enumerate((self.wrapS, self.wrapT)):
            if mode == "useMetadata":
                word = words[i] if i < len(words) else (words[0] if words else "black")
                mode = _OIIO_WRAP_WORDS.get(word, "black")
            out.append(mode)
        return out

    def source_space(self, info) -> str:
        """The colour space the texture's rgb is decoded from ('raw', 'sRGB', ...)."""
        if self.sourceColorSpace != "auto":
            return self.sourceColorSpace
        if info["format"] == "uint8" and info["channels"] >= 3:
            return "sRGB"
        return "raw"

    def _groups(self, st):
        """[(filename, indices, local st, is_udim)] for the points."""
        if UDIM_TOKEN not in self.file:
            return [(self.file, None, st, False)]
        fs = np.floor(st[:, 0])
        ft = np.floor(st[:, 1])
        valid = (fs >= 0) & (fs <= 9) & (ft >= 0) & (ft <= 9)
        tile = np.where(valid, 1001 + fs + 10 * ft, -1).astype(np.int64)
        local = st - np.stack([fs, ft], axis=1)
        groups = []
        for tnum in np.unique(tile[valid]):
            idx = np.flatnonzero(tile == tnum)
            groups.append((resolve_udim(self.file, tnum), idx, local[idx], True))
        return groups

    def _lookup_ts(self, fname, info, st, dx, dy, wraps):
        oiio = _oiio()
        ts = _texture_system()
        opt = oiio.TextureOpt()
        names = {"black": oiio.Wrap.Black, "clamp": oiio.Wrap.Clamp,
                 "repeat": oiio.Wrap.Periodic, "mirror": oiio.Wrap.Mirror}
        opt.swrap = names[wraps[0]]
        opt.twrap = names[wraps[1]]
        if self.filter == "trilinear":
            opt.mipmode = oiio.MipMode.Trilinear
            opt.interpmode = oiio.InterpMode.Bilinear
        nch = min(info["channels"], 4)
        n = st.shape[0]
        out = np.empty((n, nch), dtype=np.float64)
        s = st[:, 0].tolist()
        t = (1.0 - st[:, 1]).tolist()
        dsdx = dx[:, 0].tolist()
        dtdx = (-dx[:, 1]).tolist()
        dsdy = dy[:, 0].tolist()
        dtdy = (-dy[:, 1]).tolist()
        tex = ts.texture
        for i in range(n):
            out[i] = tex(fname, opt, s[i], t[i], dsdx[i], dtdx[i], dsdy[i], dtdy[i], nch)
        if ts.has_error():
            err = ts.geterror()
            _warn_once(fname, f"OpenImageIO TextureSystem error ({err}) reading")
            return None
        return out

    def _lookup_mip(self, fname, st, dx, dy, wraps):
        key = _file_key(fname)
        with _lock:
            mip = _mip_cache.get(key)
        if mip is None:
            try:
                mip = MipTexture.load(fname)
            except SmitsError as exc:
                _warn_once(fname, f"cannot load ({exc})")
                return None
            with _lock:
                _mip_cache[key] = mip
        return mip.lookup(st, dx, dy, wraps[0], wraps[1])       # float32 (n, C); _finish widens it

    def _finish(self, raw, info):
        """Raw filtered channels (n, C) -> (n, 4) rgba in the working space, scaled and biased."""
        src = self.source_space(info)
        if src == "raw" and raw.dtype in (np.float32, np.float64) and raw.shape[0]:
            # one compiled pass: the channel expansion and value * scale + bias of the lines below
            out = np.empty((raw.shape[0], 4), dtype=np.float64)
            _expand_scale_bias(np.ascontiguousarray(raw), self.scale, self.bias, out)
            return out
        n, c = raw.shape
        rgba = np.empty((n, 4), dtype=np.float64)
        if c == 1:
            rgba[:, :3] = raw[:, :1]
            rgba[:, 3] = 1.0
        elif c == 2:
            rgba[:, :3] = raw[:, :1]
            rgba[:, 3] = raw[:, 1]
        elif c == 3:
            rgba[:, :3] = raw
            rgba[:, 3] = 1.0
        else:
            rgba[:] = raw[:, :4]
        src = self.source_space(info)
        if src != "raw":
            rgba[:, :3] = to_working_space(rgba[:, :3], src, self.working_space)
        return rgba * self.scale + self.bias

    # ---------------------------------------------------------------- evaluate
    def evaluate(self, points: ShadingPoints, st=None, *, fast: bool = False) -> np.ndarray:
        """rgba (N,4) at ``st`` (default ``points.st``) with ``points``' st derivatives.

        To carry a UsdTransform2d through to the derivatives, evaluate with
        ``Transform2d.transform_points(points)`` rather than passing ``st``.
        """
        if not isinstance(points, ShadingPoints):
            raise SmitsError(f"UVTexture.evaluate: expected ShadingPoints, got {type(points).__name__}")
        if st is None:
            st = points.st
        else:
            st = np.asarray(st, dtype=np.float64)
            if st.shape != (points.n, 2):
                raise SmitsError(f"UVTexture.evaluate: st must have shape ({points.n}, 2), got {st.shape}")
            if not np.all(np.isfinite(st)):
                raise SmitsError("UVTexture.evaluate: st has non-finite values")
        if not self.file:
            return np.tile(self.fallback, (points.n, 1))
        out = None          # the fallback where no image answers (made only when some point needs it)
        groups = self._groups(st)
        if UDIM_TOKEN in self.file and not any(os.path.isfile(g[0]) for g in groups) \
                and not _udim_tiles(self.file):
            _warn_once(self.file, "no UDIM tiles found for")
        for fname, idx, lst, is_udim in groups:
            if not os.path.isfile(fname):
                if not is_udim:
                    _warn_once(fname, "texture file not found:")
                continue
            info = _image_info(fname)
            if info is None:
                _warn_once(fname, "OpenImageIO cannot read")
                continue
            wraps = ["clamp", "clamp"] if is_udim else self._wraps(info)
            dx = points.dst_dx if idx is None else points.dst_dx[idx]
            dy = points.dst_dy if idx is None else points.dst_dy[idx]
            if fast:
                raw = self._lookup_mip(fname, lst, dx, dy, wraps)
            else:
                raw = self._lookup_ts(fname, info, lst, dx, dy, wraps)
            if raw is None:
                continue
            vals = self._finish(raw, info)
            if idx is None:
                out = vals
            else:
                if out is None:
                    out = np.tile(self.fallback, (points.n, 1))
                out[idx] = vals
        return np.tile(self.fallback, (points.n, 1)) if out is None else out

    def outputs(self, points: ShadingPoints, st=None, *, fast: bool = False) -> dict:
        """All outputs: r, g, b, a (N,), rgb (N,3) and rgba (N,4)."""
        rgba = self.evaluate(points, st, fast=fast)
        return {"r": rgba[:, 0], "g": rgba[:, 1], "b": rgba[:, 2], "a": rgba[:, 3],
                "rgb": rgba[:, :3], "rgba": rgba}

    def output(self, name: str, points: ShadingPoints, st=None, *, fast: bool = False) -> np.ndarray:
        """One output by name (``r``, ``g``, ``b``, ``a``, ``rgb``)."""
        if name not in OUTPUTS:
            raise SmitsError(f"UVTexture.output: expected one of {OUTPUTS}, got {name!r}")
        return self.outputs(points, st, fast=fast)[name]
