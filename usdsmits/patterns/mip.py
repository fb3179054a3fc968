"""MIP-mapped textures held in memory and a numba kernel for millions of lookups.

OpenImageIO builds the pyramid (``ImageBufAlgo.make_texture`` for images that
have none) and reads its levels (``ImageBuf(path, subimage, miplevel)``); the
levels are kept as float32 arrays, concatenated in one buffer.  The kernel
reproduces OpenImageIO's ``TextureSystem`` in ``MipMode.Trilinear`` with
``InterpMode.Bilinear``:

* coordinates follow OpenImageIO (``t`` = 0 at the top row of the image);
  :meth:`MipTexture.lookup` takes USD ``st`` (origin bottom-left) and maps
  ``t' = 1 - t``, ``dt' = -dt``;
* the filter width is ``max(|ds/dx|, |ds/dy|, |dt/dx|, |dt/dy|)``; at level
  ``m`` it spans ``w_m = width * min(level width, level height)`` texels; the
  two levels bracketing ``w_m = 1`` are blended with weight
  ``clamp(2 w_m - 1, 0, 1)`` on the coarser one (OpenImageIO's rule, linear in
  the width rather than in its log); footprints under one texel magnify level 0
  and footprints wider than the coarsest level use the coarsest level;
* bilinear interpolation between texel centres ``(i + 0.5) / width``;
* wrap modes black, clamp, periodic (``repeat``) and mirror per axis.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import numba
import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["MipTexture", "make_tx", "WRAP_CODES", "mip_lookup_kernel"]

WRAP_CODES = {"black": 0, "clamp": 1, "repeat": 2, "periodic": 2, "mirror": 3}


def _oiio():
    import OpenImageIO as oiio
    return oiio


def make_tx(path: str, tx_path: str) -> str:
    """Build a tiled, MIP-mapped ``.tx`` of ``path`` at ``tx_path`` with OpenImageIO.

    The texture keeps the source pixel type (8-bit stays 8-bit).  Written to a
    temporary name first, then moved into place.
    """
    oiio = _oiio()
    tmp = tx_path + ".tmp.tx"
    config = oiio.ImageSpec()
    ok = oiio.ImageBufAlgo.make_texture(oiio.MakeTxTexture, path, tmp, config)
    if not ok:
        err = oiio.geterror()
        if os.path.exists(tmp):
            os.remove(tmp)
        raise SmitsError(f"make_tx: OpenImageIO could not build a texture from {path!r}: {err}")
    os.replace(tmp, tx_path)
    return tx_path


@numba.njit(inline="always", cache=True)
def _wrap(i, n, mode):
    # returns the wrapped index, or -1 for a black (outside) texel
    if mode == 0:  # black
        if i < 0 or i >= n:
            return -1
        return i
    if mode == 1:  # clamp
        if i < 0:
            return 0
        if i >= n:
            return n - 1
        return i
    if mode == 2:  # periodic
        r = i % n
        if r < 0:
            r += n
        return r
    # mirror (OpenImageIO's wrap_mirror)
    if i < 0:
        i = -i - 1
    it = i // n
    i -= it * n
    if it & 1:
        i = n - 1 - i
    return i


@numba.njit(inline="always", cache=True)
def _bilinear_accum(data, off, w, h, nch, s, t, ws, wt, weight, out, p):
    x = s * w - 0.5
    y = t * h - 0.5
    fx0 = np.floor(x)
    fy0 = np.floor(y)
    fx = x - fx0
    fy = y - fy0
    ix0 = int(fx0)
    iy0 = int(fy0)
    xa = _wrap(ix0, w, ws)
    xb = _wrap(ix0 + 1, w, ws)
    ya = _wrap(iy0, h, wt)
    yb = _wrap(iy0 + 1, h, wt)
    w00 = (1.0 - fx) * (1.0 - fy) * weight
    w10 = fx * (1.0 - fy) * weight
    w01 = (1.0 - fx) * fy * weight
    w11 = fx * fy * weight
    if ya >= 0:
        if xa >= 0:
            base = off + (ya * w + xa) * nch
            for c in range(nch):
                out[p, c] += w00 * data[base + c]
        if xb >= 0:
            base = off + (ya * w + xb) * nch
            for c in range(nch):
                out[p, c] += w10 * data[base + c]
    if yb >= 0:
        if xa >= 0:
            base = off + (yb * w + xa) * nch
            for c in range(nch):
                out[p, c] += w01 * data[base + c]
        if xb >= 0:
            base = off + (yb * w + xb) * nch
            for c in range(nch):
                out[p, c] += w11 * data[base + c]


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def mip_lookup_kernel(data, offsets, widths, heights, nch, s, t, dsdx, dtdx, dsdy, dtdy,
                      wrap_s, wrap_t, out):
    """Trilinear lookups of N points (OpenImageIO coordinates) into ``out`` (N, nch)."""
    n = s.shape[0]
    nlev = widths.shape[0]
    for p in numba.prange(n):
        for c in range(nch):
            out[p, c] = 0.0
        sf = max(abs(dsdx[p]), abs(dsdy[p]))
        tf = max(abs(dtdx[p]), abs(dtdy[p]))
        fw = max(sf, tf)
        lo = 0
        hi = 0
        blend = 0.0
        found = False
        for m in range(nlev):
            fr = fw * min(widths[m], heights[m])
            if fr <= 1.0:
                found = True
                if m == 0:
                    lo = 0
                    hi = 0
                    blend = 0.0
                else:
                    lo = m - 1
                    hi = m
                    blend = min(max(2.0 * fr - 1.0, 0.0), 1.0)
                break
        if not found:
            lo = nlev - 1
            hi = nlev - 1
            blend = 0.0
        if blend < 1.0:
            _bilinear_accum(data, offsets[lo], widths[lo], heights[lo], nch, s[p], t[p],
                            wrap_s, wrap_t, 1.0 - blend, out, p)
        if blend > 0.0:
            _bilinear_accum(data, offsets[hi], widths[hi], heights[hi], nch, s[p], t[p],
                            wrap_s, wrap_t, blend, out, p)


def _wrap_code(mode, what):
    if isinstance(mode, (int, np.integer)) and 0 <= int(mode) <= 3:
        return int(mode)
    try:
        return WRAP_CODES[mode]
    except (KeyError, TypeError):
        raise SmitsError(
            f"MipTexture: {what} must be one of black, clamp, repeat, mirror; got {mode!r}") from None


class MipTexture:
    """A texture's MIP pyramid in memory (float32) with vectorized trilinear lookups."""

    def __init__(self, levels, path: str = "", format: str = "float", metadata=None):
        if not levels:
            raise SmitsError("MipTexture: no levels")
        levels = [np.ascontiguousarray(lv, dtype=np.float32) for lv in levels]
        nch = levels[0].shape[2]
        for lv in levels:
            if lv.ndim != 3 or lv.shape[2] != nch:
                raise SmitsError(f"MipTexture: level of shape {lv.shape} does not match {nch} channels")
        self.levels = levels
        self.path = path
        self.format = format
        self.metadata = dict(metadata or {})
        self.nchannels = nch
        self.width = levels[0].shape[1]
        self.height = levels[0].shape[0]
        self._data = np.concatenate([lv.reshape(-1) for lv in levels])
        sizes = [lv.size for lv in levels]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._widths = np.array([lv.shape[1] for lv in levels], dtype=np.int64)
        self._heights = np.array([lv.shape[0] for lv in levels], dtype=np.int64)

    @property
    def nlevels(self) -> int:
        return len(self.levels)

    @classmethod
    def load(cls, path: str, subimage: int = 0, tx_path: str | None = None) -> "MipTexture":
        """Load ``path``'s MIP levels; images without a pyramid get one from ``make_texture``.

        ``tx_path``: where to keep the built ``.tx`` (default: a temporary file,
        removed after reading).
        """
        oiio = _oiio()
        if not os.path.isfile(path):
            raise SmitsError(f"MipTexture.load: no such file {path!r}")
        inp = oiio.ImageInput.open(path)
        if inp is None:
            raise SmitsError(f"MipTexture.load: OpenImageIO cannot read {path!r}: {oiio.geterror()}")
        try:
            spec = inp.spec()
            fmt = str(spec.format)
            nmips = 1
            while inp.seek_subimage(subimage, nmips):
                nmips += 1
        finally:
            inp.close()
        tmpdir = None
        src = path
        if nmips <= 1:
            if tx_path is None:
                tmpdir = tempfile.mkdtemp(prefix="usdsmits_tx_")
                tx_path = os.path.join(tmpdir, "texture.tx")
            src = make_tx(path, tx_path)
        try:
            levels = []
            m = 0
            while True:
                buf = oiio.ImageBuf(src, subimage, m)
                if m > 0 and (buf.has_error or buf.spec().width == 0):
                    break
                px = buf.get_pixels(oiio.FLOAT)
                if buf.has_error or px is None:
                    if m == 0:
                        raise SmitsError(f"MipTexture.load: cannot read {src!r}: {buf.geterror()}")
                    break
                px = np.asarray(px, dtype=np.float32)
                if px.ndim == 2:
                    px = px[:, :, None]
                levels.append(px)
                if buf.nmiplevels <= m + 1:
                    break
                m += 1
            metadata = {}
            wm = buf.spec().get_string_attribute("wrapmodes", "")
            if wm:
                metadata["wrapmodes"] = wm
        finally:
            if tmpdir is not None:
                shutil.rmtree(tmpdir, ignore_errors=True)
        return cls(levels, path=path, format=fmt, metadata=metadata)

    def sample(self, s, t, dsdx, dtdx, dsdy, dtdy, wrap_s="black", wrap_t="black") -> np.ndarray:
        """Lookups in OpenImageIO coordinates (t = 0 at the top); returns (N, nchannels) float32."""
        arrs = [np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1))
                for a in (s, t, dsdx, dtdx, dsdy, dtdy)]
        n = arrs[0].shape[0]
        if any(a.shape[0] != n for a in arrs):
            raise SmitsError("MipTexture.sample: s, t and derivatives must have the same length")
        out = np.empty((n, self.nchannels), dtype=np.float32)
        if n:
            mip_lookup_kernel(self._data, self._offsets, self._widths, self._heights,
                              self.nchannels, *arrs,
                              _wrap_code(wrap_s, "wrap_s"), _wrap_code(wrap_t, "wrap_t"), out)
        return out

    def lookup(self, st, dst_dx, dst_dy, wrap_s="black", wrap_t="black") -> np.ndarray:
        """Lookups at USD ``st`` (origin bottom-left) with derivatives; (N, nchannels)."""
        st = np.asarray(st, dtype=np.float64)
        dx = np.asarray(dst_dx, dtype=np.float64)
        dy = np.asarray(dst_dy, dtype=np.float64)
        return self.sample(st[:, 0], 1.0 - st[:, 1], dx[:, 0], -dx[:, 1], dy[:, 0], -dy[:, 1],
                           wrap_s, wrap_t)
