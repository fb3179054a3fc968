"""Embree queries callable from numba ``nogil`` kernels.

embreex's ``EmbreeScene.run`` holds the GIL for the whole query, so the tracer's worker threads
could not cast rays concurrently.  This module opens the Embree library that embreex ships (Embree 4,
``embreex.libs/libembree4*.so``) with ctypes, builds a triangle scene with it (the scene flags and
build quality Mitsuba 3 uses; see :data:`ROBUST`), and exposes
``rtcIntersect8`` / ``rtcOccluded8`` as raw function addresses that :func:`call4` invokes from
numba code -- so a kernel that casts rays runs without the GIL and with no per-ray Python work.
Rays go in packets of 8 (lanes past the end masked off): ~10-15 % faster than one ray at a time
for camera and bounce rays here, with the same results.

The function addresses are kernel *arguments* (not constants baked into the compiled code), so the
kernels stay cacheable.  :func:`open_scene` returns None when the library cannot be found or is not
Embree 4 (older embreex wheels ship Embree 3); the integrator then uses embreex.

Packet layout (``RTCRayHit8`` of Embree 4's ``rtcore_ray.h``, structure of arrays, 4-byte fields,
8 lanes each): ``org_x org_y org_z tnear dir_x dir_y dir_z time tfar mask id flags`` (the rays),
then ``Ng_x Ng_y Ng_z u v primID geomID instID...`` (the hits).  Rays start at ``tnear = 0``; a miss
leaves ``geomID`` at ``RTC_INVALID_GEOMETRY_ID``; an occluded ray gets ``tfar = -inf``.
"""

from __future__ import annotations

import ctypes
import glob
import os
import threading

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["EmbreeScene", "open_scene", "call4", "intersect_rays", "occluded_rays", "PACKET"]

PACKET = 8                     # rays per rtcIntersect8 / rtcOccluded8 call
_INVALID = np.uint32(0xFFFFFFFF)
_RTC_GEOMETRY_TYPE_TRIANGLE = 0
_RTC_BUFFER_TYPE_INDEX = 0
_RTC_BUFFER_TYPE_VERTEX = 1
_RTC_FORMAT_UINT3 = 0x5003
_RTC_FORMAT_FLOAT3 = 0x9003
_RTC_DEVICE_PROPERTY_VERSION_MAJOR = 1
_RTC_SCENE_FLAG_ROBUST = 1 << 2
_RTC_BUILD_QUALITY_HIGH = 2
#: Robust (watertight) traversal, as embreex builds its scenes (bit-identical hits to embreex's):
#: the default, since a bake must not leak light through the edges of a real mesh.
#: ``USDSMITS_EMBREE_ROBUST=0`` selects Mitsuba 3's configuration (``RTC_SCENE_FLAG_NONE``, build
#: quality high), ~15 % faster queries here; its hits differ from the robust ones for a few rays in
#: a million (at triangle edges).
ROBUST = bool(int(os.environ.get("USDSMITS_EMBREE_ROBUST", "1") or 0))

_jit = dict(cache=True, nogil=True, error_model="numpy")


@intrinsic
def call4(typingctx, fn, a0, a1, a2, a3):
    """Call the C function at address ``fn`` (``void f(void*, void*, void*, void*)``)."""
    for a in (fn, a0, a1, a2, a3):
        if not isinstance(a, types.Integer):
            return None
    sig = types.void(fn, a0, a1, a2, a3)

    def codegen(context, builder, signature, args):
        vp = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [vp, vp, vp, vp])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(a, vp) for a in args[1:]])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(**_jit)
def _aligned_f32(n):
    """A 64-byte aligned float32 array of ``n`` elements and its address."""
    raw = np.empty(n + 16, np.float32)
    off = ((64 - (raw.ctypes.data & 63)) & 63) // 4
    buf = raw[off:off + n]
    return buf, buf.ctypes.data


@numba.njit(**_jit)
def _aligned_i32(n):
    raw = np.empty(n + 16, np.int32)
    off = ((64 - (raw.ctypes.data & 63)) & 63) // 4
    buf = raw[off:off + n]
    return buf, buf.ctypes.data


@numba.njit(**_jit)
def _load_packet(W, base, cnt, o, d, tmax, buf, ubuf, valid):
    """Rays ``base .. base+cnt-1`` into an SoA packet of width W (lanes past cnt repeat ray ``base``
    and are masked off)."""
    for k in range(W):
        i = base + k if k < cnt else base
        valid[k] = -1 if k < cnt else 0
        buf[k] = o[i, 0]
        buf[W + k] = o[i, 1]
        buf[2 * W + k] = o[i, 2]
        buf[3 * W + k] = 0.0
        buf[4 * W + k] = d[i, 0]
        buf[5 * W + k] = d[i, 1]
        buf[6 * W + k] = d[i, 2]
        buf[7 * W + k] = 0.0
        buf[8 * W + k] = np.float32(tmax[i]) if tmax.size else np.inf
        ubuf[9 * W + k] = _INVALID          # mask: all
        ubuf[10 * W + k] = 0
        ubuf[11 * W + k] = 0
        ubuf[17 * W + k] = _INVALID         # primID, geomID, instID (hit part)
        ubuf[18 * W + k] = _INVALID
        ubuf[19 * W + k] = _INVALID


@numba.njit(**_jit)
def intersect_rays(scene, fn, o, d, tri, t, u, v):
    """Closest hits of rays ``o + t d`` (float32 (m, 3)) in packets of :data:`PACKET` rays
    (``fn``: ``rtcIntersect8``): ``tri`` (int64, -1 on a miss), ``t`` (float64, inf on a miss),
    barycentrics ``u``, ``v`` (float32, 0 on a miss)."""
    W = PACKET
    buf, addr = _aligned_f32(W * 24)
    ubuf = buf.view(np.uint32)
    valid, vaddr = _aligned_i32(W)
    none = np.empty(0)
    n = o.shape[0]
    for base in range(0, n, W):
        cnt = min(W, n - base)
        _load_packet(W, base, cnt, o, d, none, buf, ubuf, valid)
        call4(fn, vaddr, scene, addr, 0)
        for k in range(cnt):
            i = base + k
            if ubuf[18 * W + k] == _INVALID:
                tri[i] = -1
                t[i] = np.inf
                u[i] = 0.0
                v[i] = 0.0
            else:
                tri[i] = np.int64(ubuf[17 * W + k])
                t[i] = np.float64(buf[8 * W + k])
                u[i] = buf[15 * W + k]
                v[i] = buf[16 * W + k]


@numba.njit(**_jit)
def occluded_rays(scene, fn, o, d, tmax, out):
    """``out[i] = True`` where something lies on ray ``i`` within ``(0, tmax[i])`` (``fn``:
    ``rtcOccluded8``)."""
    W = PACKET
    buf, addr = _aligned_f32(W * 24)
    ubuf = buf.view(np.uint32)
    valid, vaddr = _aligned_i32(W)
    n = o.shape[0]
    for base in range(0, n, W):
        cnt = min(W, n - base)
        _load_packet(W, base, cnt, o, d, tmax, buf, ubuf, valid)
        call4(fn, vaddr, scene, addr, 0)
        for k in range(cnt):
            out[base + k] = buf[8 * W + k] == -np.inf


def _library_candidates():
    try:
        import embreex
    except ImportError:
        return []
    here = os.path.dirname(os.path.abspath(embreex.__file__))
    pats = [os.path.join(here, "..", "embreex.libs", "libembree4*.so*"), os.path.join(here, "libembree4*.so*"),
            os.path.join(here, "..", "embreex.libs", "embree4*.dll"), os.path.join(here, "embree4*.dll"),
            os.path.join(here, ".dylibs", "libembree4*.dylib"), os.path.join(here, "libembree4*.dylib")]
    out = []
    for p in pats:
        out += sorted(glob.glob(p))
    return out


_lib = None
_lib_lock = threading.Lock()


def _library():
    global _lib
    with _lib_lock:
        if _lib is None:
            _lib = False
            if os.environ.get("USDSMITS_EMBREEX_ONLY"):
                return None
            for path in _library_candidates():
                try:
                    lib = ctypes.CDLL(path)
                    _declare(lib)
                except (OSError, AttributeError):
                    continue
                _lib = lib
                break
        return _lib or None


def _declare(lib):
    vp, u32, sz = ctypes.c_void_p, ctypes.c_uint32, ctypes.c_size_t
    lib.rtcNewDevice.restype = vp
    lib.rtcNewDevice.argtypes = [ctypes.c_char_p]
    lib.rtcGetDeviceProperty.restype = ctypes.c_ssize_t
    lib.rtcGetDeviceProperty.argtypes = [vp, ctypes.c_int]
    lib.rtcGetDeviceError.restype = ctypes.c_int
    lib.rtcGetDeviceError.argtypes = [vp]
    lib.rtcReleaseDevice.argtypes = [vp]
    lib.rtcNewScene.restype = vp
    lib.rtcNewScene.argtypes = [vp]
    lib.rtcReleaseScene.argtypes = [vp]
    lib.rtcCommitScene.argtypes = [vp]
    lib.rtcSetSceneFlags.argtypes = [vp, ctypes.c_int]
    lib.rtcSetSceneBuildQuality.argtypes = [vp, ctypes.c_int]
    lib.rtcNewGeometry.restype = vp
    lib.rtcNewGeometry.argtypes = [vp, ctypes.c_int]
    lib.rtcSetNewGeometryBuffer.restype = vp
    lib.rtcSetNewGeometryBuffer.argtypes = [vp, ctypes.c_int, u32, ctypes.c_int, sz, sz]
    lib.rtcCommitGeometry.argtypes = [vp]
    lib.rtcAttachGeometry.restype = u32
    lib.rtcAttachGeometry.argtypes = [vp, vp]
    lib.rtcReleaseGeometry.argtypes = [vp]
    # touch the query entry points (AttributeError if absent)
    lib.rtcIntersect8, lib.rtcOccluded8


class EmbreeScene:
    """One Embree 4 triangle geometry over ``positions`` ((T, 3, 3) float32, prim id = triangle).

    ``scene``, ``intersect_fn``, ``occluded_fn``: addresses (numpy uint64) for the kernels above."""

    def __init__(self, lib, positions):
        self._lib = lib
        P = np.ascontiguousarray(positions, np.float32).reshape(-1, 3, 3)
        n = P.shape[0]
        self.device = lib.rtcNewDevice(None)
        if not self.device:
            raise OSError("rtcNewDevice failed")
        if lib.rtcGetDeviceProperty(self.device, _RTC_DEVICE_PROPERTY_VERSION_MAJOR) != 4:
            lib.rtcReleaseDevice(self.device)
            self.device = None
            raise OSError("not Embree 4")
        self._scene = lib.rtcNewScene(self.device)
        lib.rtcSetSceneFlags(self._scene, _RTC_SCENE_FLAG_ROBUST if ROBUST else 0)
        lib.rtcSetSceneBuildQuality(self._scene, _RTC_BUILD_QUALITY_HIGH)
        geom = lib.rtcNewGeometry(self.device, _RTC_GEOMETRY_TYPE_TRIANGLE)
        vb = lib.rtcSetNewGeometryBuffer(geom, _RTC_BUFFER_TYPE_VERTEX, 0, _RTC_FORMAT_FLOAT3, 12, 3 * n)
        ib = lib.rtcSetNewGeometryBuffer(geom, _RTC_BUFFER_TYPE_INDEX, 0, _RTC_FORMAT_UINT3, 12, n)
        if not vb or not ib:
            raise OSError(f"Embree buffer allocation failed (error {lib.rtcGetDeviceError(self.device)})")
        ctypes.memmove(vb, P.ctypes.data, P.nbytes)
        idx = np.arange(3 * n, dtype=np.uint32)
        ctypes.memmove(ib, idx.ctypes.data, idx.nbytes)
        lib.rtcCommitGeometry(geom)
        lib.rtcAttachGeometry(self._scene, geom)
        lib.rtcReleaseGeometry(geom)
        lib.rtcCommitScene(self._scene)
        err = lib.rtcGetDeviceError(self.device)
        if err:
            raise OSError(f"Embree error {err}")
        self.scene = np.uint64(self._scene)
        self.intersect_fn = np.uint64(ctypes.cast(lib.rtcIntersect8, ctypes.c_void_p).value)
        self.occluded_fn = np.uint64(ctypes.cast(lib.rtcOccluded8, ctypes.c_void_p).value)

    def intersect(self, o, d):
        m = o.shape[0]
        tri = np.empty(m, np.int64)
        t = np.empty(m, np.float64)
        u = np.empty(m, np.float32)
        v = np.empty(m, np.float32)
        intersect_rays(self.scene, self.intersect_fn, o, d, tri, t, u, v)
        return tri, t, u, v

    def occluded(self, o, d, tmax):
        out = np.empty(o.shape[0], np.bool_)
        occluded_rays(self.scene, self.occluded_fn, o, d, np.asarray(tmax, np.float64), out)
        return out

    def __del__(self):
        lib = getattr(self, "_lib", None)
        if lib is None:
            return
        try:
            if getattr(self, "_scene", None):
                lib.rtcReleaseScene(self._scene)
                self._scene = None
            if getattr(self, "device", None):
                lib.rtcReleaseDevice(self.device)
                self.device = None
        except Exception:   # interpreter shutdown
            pass


def open_scene(positions):
    """An :class:`EmbreeScene` over ``positions``, or None when Embree 4 is not reachable."""
    lib = _library()
    if lib is None:
        return None
    try:
        return EmbreeScene(lib, positions)
    except OSError:
        return None
