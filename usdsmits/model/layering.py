"""Layering: presence (``over``) and coat (``coat``) stacks collapsed to a fixed lobe budget (DESIGN §4).

A :class:`Stack` lists :class:`Layer` objects bottom to top. ``Stack.collapse``
returns one :class:`~usdsmits.model.lobes.LobeSet` with at most 1 diffuse,
2 specular and 2 reflection lobes per side (reflected, transmitted) and face,
whatever the number of layers, so lighting cost does not grow with layers.

How the collapse runs
---------------------
One compiled pass over the points (numba, ``nogil``, cached), the layers looped
inside; no Python objects per lobe. ``Stack.collapse`` packs every layer's
validated, broadcast inputs (the :class:`~usdsmits.model.params.SmitsParams`
fields, presence, the optional normals) into one buffer
(:func:`~usdsmits.model.lobes.pack_entries`: inputs shared by all points are
stored once, arrays given to several layers once) and calls
:func:`_collapse_points`. Per point:

1. each layer's six front lobes come from
   :func:`~usdsmits.model.lobes.layer_point` (computed once per call for a layer
   whose parameters do not vary, then given the point's frame); the back face has
   the same lobes with η inverted;
2. ``over``: α·L + (1 − α)·below, the closest lobes of the two paired (:func:`_over`);
   ``coat``: the paths of :func:`_coat` through the interaction table, then back to
   capacity; then blended by presence. A layer whose presence is 0 at a point is
   skipped there (the result is what is below, exactly) and one whose presence is 1
   replaces what is below;
3. :func:`_to_capacity`: each category sorted sharpest first and, while over
   capacity, the two closest lobes merged (energy-weighted, total energy kept):
   closest in cone angle plus the angle between their mirror directions, so lobes of
   one normal merge by cone angle (DESIGN §4) and a lobe keeps its own normal where a
   lobe of its frame is there to merge with. Lobes with no color at the point take
   no slot.

Lobes are records of a flat work array (colors, exponents, η, Fresnel exponent,
frame, cached cone angles); lists hold record addresses, so sorting and passing
lists on moves no data. Each point's lobes go to a full layout (every slot with
its own frame rows); after the pass, the slots that hold a lobe at some point are
kept, slots whose frames agree wherever both hold a lobe share frame rows, and the
field array of :mod:`usdsmits.model.layout` is copied out. A point's lobes depend
only on that point's inputs: a slot that is occupied elsewhere in the batch is
black at a point where the point has no lobe for it.

The :class:`~usdsmits.model.lobes.Lobe` objects of ``LobeSet.lobes`` (float64) are
made when first read (a float32 collapse runs again in float64 for them).

Public: :class:`Layer`, :class:`Stack`, :data:`CAPACITY`, :func:`merge_lobes`,
:func:`lobe_energy` (the collapse's merge and energy on Lobe objects).
"""

from __future__ import annotations

import math
import threading
import warnings
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Sequence

import numba
import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model.params import SmitsParams

__all__ = ["Layer", "Stack", "MODES"]

MODES = ("over", "coat")


@dataclass
class Layer:
    """One layer of a stack.

    Parameters
    ----------
    params : SmitsParams
    presence : scalar or (N,)
        Coverage α ∈ [0, 1] (a mask). Meaningless on the bottom layer (a warning).
    mode : "over" or "coat"
        ``over`` blends this layer with what is below by presence (rust, dirt,
        decals); ``coat`` lets light through this layer to the layers below
        and back (lacquer, varnish, water).
    normal, tangent, diffuse_normal : (3,) or (N, 3), optional
        World-space vectors of this layer; default: the stack's.
    """

    params: SmitsParams
    presence: Any = 1.0
    mode: str = "over"
    normal: Any = None
    tangent: Any = None
    diffuse_normal: Any = None

    def __post_init__(self):
        if not isinstance(self.params, SmitsParams):
            raise SmitsError(f"params: expected SmitsParams, got {type(self.params).__name__}")
        if self.mode not in MODES:
            raise SmitsError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        a = np.asarray(self.presence, dtype=np.float64)
        if a.ndim > 1:
            raise SmitsError(f"presence: expected a scalar or an (N,) array, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SmitsError("presence: NaN or infinite values are not allowed")
        if np.any(a < 0.0) or np.any(a > 1.0):
            raise SmitsError(f"presence: values must lie in [0, 1] (got {a.min():g}..{a.max():g})")
        self.presence = a


@dataclass
class Stack:
    """Layers bottom to top plus the surface-only inputs (DESIGN §3).

    ``emissive_color`` (rgb, (3,) or (N, 3)) and ``opacity`` (coverage, a
    cutout) ride along on the collapsed lobe set for the tracer; they are not
    part of :func:`usdsmits.eval_bsdf`.
    """

    layers: Sequence[Layer]
    emissive_color: Any = (0.0, 0.0, 0.0)
    opacity: Any = 1.0
    opacity_threshold: float = 0.0
    displacement: Any = 0.0

    def __post_init__(self):
        self.layers = [l if isinstance(l, Layer) else Layer(l) for l in self.layers]
        if not self.layers:
            raise SmitsError("layers: a stack needs at least one layer")
        e = np.asarray(self.emissive_color, dtype=np.float64)
        if e.shape[-1:] != (3,) or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise SmitsError("emissive_color: expected finite, non-negative RGB (3,) or (N, 3)")
        o = np.asarray(self.opacity, dtype=np.float64)
        if not np.all(np.isfinite(o)) or np.any(o < 0) or np.any(o > 1):
            raise SmitsError("opacity: values must lie in [0, 1]")
        if not np.isfinite(self.opacity_threshold) or not 0.0 <= float(self.opacity_threshold) <= 1.0:
            raise SmitsError("opacity_threshold: must lie in [0, 1]")
        self.emissive_color = e
        self.opacity = o
        if np.any(self.layers[0].presence != 1.0):
            warnings.warn("presence on the bottom layer means nothing (use the surface opacity for a cutout)",
                          stacklevel=2)


# --- the collapse -------------------------------------------------------------------

from usdsmits.model import constants as K  # noqa: E402
from usdsmits.model import layout as LY  # noqa: E402
from usdsmits.model import lobes as LB  # noqa: E402
from usdsmits.model.lobes import (  # noqa: E402
    CAT_D, CAT_S, CAT_R, CAT_TD, CAT_TS, CAT_TR, N_CATS, N_REC, R_CPERP, R_CPAR, R_PT, R_PB, R_ETA,
    R_FP, R_N, R_T, R_SCRATCH, R_CONE, R_CT, R_CB, R_CF, Lobe, LobeSet, _n_points, entry_table,
    exponent_to_cone, cone_to_exponent, layer_colors, set_frames, layer_angle, orthonormal_tangent,
    pack_entries, unmanaged)

#: Lobe categories per face: reflected diffuse/specular/reflection, transmitted ditto.
CATEGORIES = ("D", "S", "R", "TD", "TS", "TR")
#: Capacity of each category (slots of :mod:`usdsmits.model.layout`).
CAPACITY = {"D": 1, "S": 2, "R": 2, "TD": 1, "TS": 2, "TR": 2}
_SLOTS = {"D": (LY.DIFFUSE,), "S": LY.SPECULAR, "R": LY.REFLECTION, "TD": (LY.TRANSMITTED_DIFFUSE,),
          "TS": LY.TRANSMITTED_SPECULAR, "TR": LY.REFRACTION}
_CAT_ID = {name: k for k, name in enumerate(CATEGORIES)}
assert all(_SLOTS[c][0] == LB.CAT_FIRST_SLOT[k] for k, c in enumerate(CATEGORIES))
_CAP = (1, 2, 2, 1, 2, 2)
#: Sharpness class: diffuse 0, specular 1, sharp (reflection/refraction) 2. An
#: interaction's result has the smallest class of its operands (DESIGN §4 table).
_CLASS = (0, 1, 2, 0, 1, 2)
_LN10 = LB._LN10
_DIFFUSE_AVG2 = (20.0 / 21.0) ** 2
_LUM0, _LUM1, _LUM2 = LB._LUM
_MAX_SIN2 = float(K.MAX_COAT_SIN2_HALF)
#: Lobes one category can gather in a coat before it is brought back to capacity: the coat's
#: own (≤ 2) plus 5 lobes down × 3 below × 5 up (the back face of a coat).
_MAXN = 80
#: Records one layer of one point may create: two coats' copies, paths and merges (≤ 125 for
#: the front face, ≤ 185 for the back) and two blends by presence (≤ 20).
_POOL = 512
# The working lists of the per-point collapse: entry _at(b, c, j) of LA is the address in W of
# lobe j of category c of list b, C[b·6 + c] the count.
_FRONT, _BACK, _TMP, _LF, _LB, _NF, _NB, _N_LISTS = 0, 1, 2, 3, 4, 5, 6, 7
_jit = dict(cache=True, nogil=True, error_model="numpy")
#: The full layout the collapse fills before compacting it: face normal rows, then per slot
#: 6 frame rows and its fields; then one row per slot for transmitted highlights' Fresnel
#: exponents. Rows are padded (a row length of a power of two puts a point's rows in one
#: cache set).
_SLOT_ROWS = LY.FRAME_ROWS + LY.FIELDS_PER_SLOT
_FULL_ROWS = LY.FACE_ROWS + LY.N_SLOTS * _SLOT_ROWS + LY.N_SLOTS
_PAD = 16
_LOG_P_MIN = LB.highlight_tables().log_p_min
_LOG_P_STEP = LB.highlight_tables().log_p_step
_A_LOG_P_MIN = LB.anisotropic_table().log_p_min
_A_ZETA_A = LB.anisotropic_table().zeta_a
_A_ZETA_L = LB.anisotropic_table().zeta_l
_A_ZETA_STEP = LB.anisotropic_table().zeta_step
_TWO_LN10 = 2.0 * math.log(10.0)

_EMPTY_COORD = (math.log(LB.P_EMPTY) - _LOG_P_MIN) / _LOG_P_STEP
_inline = dict(cache=True, nogil=True, error_model="numpy", inline="always")  # tiny helpers only


@numba.njit(**_inline)
def _full_row(s):
    return LY.FACE_ROWS + s * _SLOT_ROWS


@numba.njit(**_inline)
def _extra_row(s):
    return LY.FACE_ROWS + LY.N_SLOTS * _SLOT_ROWS + s


@numba.njit(**_inline)
def _at(b, c, j):
    """Entry j of category c of list b (lists hold record addresses in ``W``)."""
    return (b * N_CATS + c) * _MAXN + j


@numba.njit(**_inline)
def _avg(cat, W, a, q):
    """Component q of the cosine-weighted hemispherical average color of the lobe at ``a``.

    Transmitted highlights seen from inside a solid (η < 1) only pass within the critical
    cone: a cosine-weighted share η² of the hemisphere; the rest is totally reflected.
    """
    cp = W[a + R_CPERP + q]
    cq = W[a + R_CPAR + q]
    if cat == CAT_D:
        return cp * _DIFFUSE_AVG2 + cq
    if cat == CAT_TD:
        return cp
    v = cp + (cq - cp) / 21.0
    if cat >= CAT_TS:
        e = min(W[a + R_ETA], 1.0)
        v = v * (e * e)
    return v


@numba.njit(**_inline)
def _energy(cat, W, a):
    """View-independent energy of a lobe: luminance of its average color (DESIGN §3)."""
    return _energy_of(cat, W[a + R_CPERP], W[a + R_CPERP + 1], W[a + R_CPERP + 2], W[a + R_CPAR],
                      W[a + R_CPAR + 1], W[a + R_CPAR + 2], W[a + R_ETA])


@numba.njit(**_inline)
def _energy_of(cat, cp0, cp1, cp2, cq0, cq1, cq2, eta):
    """:func:`_energy` of a lobe's C⊥, C∥ and η (η read only by transmitted highlights)."""
    if cat == CAT_D:
        return (_LUM0 * (cp0 * _DIFFUSE_AVG2 + cq0) + _LUM1 * (cp1 * _DIFFUSE_AVG2 + cq1)
                + _LUM2 * (cp2 * _DIFFUSE_AVG2 + cq2))
    if cat == CAT_TD:
        return _LUM0 * cp0 + _LUM1 * cp1 + _LUM2 * cp2
    lum = (_LUM0 * (cp0 + (cq0 - cp0) / 21.0) + _LUM1 * (cp1 + (cq1 - cp1) / 21.0)
           + _LUM2 * (cp2 + (cq2 - cp2) / 21.0))
    if cat >= CAT_TS:
        e = min(eta, 1.0)
        lum *= e * e
    return lum


@numba.njit(**_inline)
def _alive(W, a):
    return (W[a] > 0.0 or W[a + 1] > 0.0 or W[a + 2] > 0.0 or W[a + 3] > 0.0 or W[a + 4] > 0.0
            or W[a + 5] > 0.0)


@numba.njit(**_inline)
def _alloc(st):
    """A new record of the current pool (``st``: next address, end of the pool, overflow flag)."""
    a = st[0]
    if a >= st[1]:
        st[2] = 1
        return st[1]  # the spare record past the pool: results are wrong, the caller raises
    st[0] = a + N_REC
    return a


@numba.njit(**_inline)
def _free_last(st, a):
    if a + N_REC == st[0]:
        st[0] = a


@numba.njit(**_jit)
def _copy_list(LA, C, src, dst):
    for cat in range(N_CATS):
        n = C[src * N_CATS + cat]
        for j in range(n):
            LA[_at(dst, cat, j)] = LA[_at(src, cat, j)]
        C[dst * N_CATS + cat] = n


@numba.njit(**_jit)
def _blend(k, W, a, b, fp, fc, o):
    """cone_to_exponent(k·cone(pa) + (1 − k)·cone(pb)) into field ``fp`` of ``o`` (its cone into
    ``fc``): cone angles, not exponents, blend (closer to a perceptual blend; notes: "Blend
    Visual Phenomena"). Cone angles already known are reused."""
    pa = W[a + fp]
    pb = W[b + fp]
    if pa == pb:
        c = W[a + fc]
        W[o + fc] = c if c == c else W[b + fc]
        W[o + fp] = pa
        return
    ca = W[a + fc]
    if ca != ca:
        ca = exponent_to_cone(pa)
        W[a + fc] = ca  # a pure function of the record: kept for the next blend
    cb = W[b + fc]
    if cb != cb:
        cb = exponent_to_cone(pb)
        W[b + fc] = cb
    c = k * ca + (1.0 - k) * cb
    W[o + fc] = c
    W[o + fp] = cone_to_exponent(c)


@numba.njit(**_jit)
def _combine(cat, W, a, wa, b, wb, o):
    """wa·a + wb·b into record ``o`` (``o`` may be ``a``): colors linear; cones, normals,
    tangents and η weighted by the energy share k of a."""
    ea = wa * _energy(cat, W, a)
    eb = wb * _energy(cat, W, b)
    tot = ea + eb
    if tot > 0.0:
        k = ea / tot
    elif wa + wb > 0:
        k = wa / max(wa + wb, 1e-300)
    else:
        k = 0.5
    if k == 1.0 or k == 0.0:
        src = a if k == 1.0 else b
        if src != o:
            for f in range(R_PT, N_REC):
                W[o + f] = W[src + f]
    else:
        same = True
        for f in range(R_N, R_N + 6):
            if W[a + f] != W[b + f]:
                same = False
        if same:
            if o != a:
                for f in range(R_N, R_N + 6):
                    W[o + f] = W[a + f]
        else:
            nx = k * W[a + R_N] + (1.0 - k) * W[b + R_N]
            ny = k * W[a + R_N + 1] + (1.0 - k) * W[b + R_N + 1]
            nz = k * W[a + R_N + 2] + (1.0 - k) * W[b + R_N + 2]
            length = math.sqrt(nx * nx + ny * ny + nz * nz)
            if length > 1e-12:
                nx, ny, nz = nx / length, ny / length, nz / length
            tx = k * W[a + R_T] + (1.0 - k) * W[b + R_T]
            ty = k * W[a + R_T + 1] + (1.0 - k) * W[b + R_T + 1]
            tz = k * W[a + R_T + 2] + (1.0 - k) * W[b + R_T + 2]
            d = tx * nx + ty * ny + tz * nz
            tx, ty, tz = tx - d * nx, ty - d * ny, tz - d * nz
            length = math.sqrt(tx * tx + ty * ty + tz * tz)
            if length > 1e-12:
                tx, ty, tz = tx / length, ty / length, tz / length
            W[o + R_N], W[o + R_N + 1], W[o + R_N + 2] = nx, ny, nz
            W[o + R_T], W[o + R_T + 1], W[o + R_T + 2] = tx, ty, tz
        if cat == CAT_D or cat == CAT_TD:
            _no_cone(W, o)
        elif cat == CAT_S or cat == CAT_R:
            iso = W[a + R_PT] == W[a + R_PB] and W[b + R_PT] == W[b + R_PB]
            _blend(k, W, a, b, R_PT, R_CT, o)
            if iso:
                W[o + R_PB] = W[o + R_PT]  # isotropic lobes blend to an isotropic one
                W[o + R_CB] = W[o + R_CT]
            else:
                _blend(k, W, a, b, R_PB, R_CB, o)
            W[o + R_ETA] = 1.0
            W[o + R_FP] = 0.0
        else:
            W[o + R_ETA] = k * W[a + R_ETA] + (1.0 - k) * W[b + R_ETA]
            _blend(k, W, a, b, R_PT, R_CT, o)
            _blend(k, W, a, b, R_FP, R_CF, o)
            W[o + R_PB] = W[o + R_PT]
            W[o + R_CB] = W[o + R_CT]
        W[o + R_CONE] = np.nan
    for q in range(6):
        W[o + q] = wa * W[a + q] + wb * W[b + q]


@numba.njit(**_inline)
def _no_cone(W, o):
    """The cone fields of a diffuse record: no exponents, η 1, no Fresnel exponent."""
    W[o + R_PT] = 0.0
    W[o + R_PB] = 0.0
    W[o + R_ETA] = 1.0
    W[o + R_FP] = 0.0


@numba.njit(**_inline)
def _scaled(W, a, w, o):
    for f in range(R_PT, N_REC):
        W[o + f] = W[a + f]
    for q in range(6):
        W[o + q] = W[a + q] * w


@numba.njit(**_inline)
def _key(cat, W, a):
    """Sort key, sharpest first: −p_t·p_b (the order of the cone angles)."""
    return -(W[a + R_PT] * W[a + R_PB])


@numba.njit(**_inline)
def _cone(W, a):
    """Cone angle (degrees) of the geometric mean exponent (kept in the record; for an
    isotropic lobe it is also the cone of p_t and p_b)."""
    c = W[a + R_CONE]
    if c != c:
        p_t = W[a + R_PT]
        if p_t == W[a + R_PB]:
            c = W[a + R_CT]
            if c != c:
                c = exponent_to_cone(p_t)  # √(p·p) is p
                W[a + R_CT] = c
                W[a + R_CB] = c
        else:
            c = exponent_to_cone(math.sqrt(p_t * W[a + R_PB]))
        W[a + R_CONE] = c
    return c


@numba.njit(**_inline)
def _mirror_gap(W, a, b):
    """Degrees between the mirror directions of two lobes' normals (twice the angle between
    the normals): 0 for lobes of one frame, so those merge by cone angle alone."""
    if W[a + R_N] == W[b + R_N] and W[a + R_N + 1] == W[b + R_N + 1] and W[a + R_N + 2] == W[b + R_N + 2]:
        return 0.0
    d = W[a + R_N] * W[b + R_N] + W[a + R_N + 1] * W[b + R_N + 1] + W[a + R_N + 2] * W[b + R_N + 2]
    if d >= 1.0:
        return 0.0
    return 2.0 * math.degrees(math.acos(max(d, -1.0)))


@numba.njit(**_jit)
def _reposition(W, LA, b, cat, n, j):
    """Move lobe j of an otherwise sorted list of n to its place (a stable sort's result)."""
    x = LA[_at(b, cat, j)]
    key = _key(cat, W, x)
    while j > 0 and _key(cat, W, LA[_at(b, cat, j - 1)]) > key:
        LA[_at(b, cat, j)] = LA[_at(b, cat, j - 1)]
        j -= 1
    while j + 1 < n and _key(cat, W, LA[_at(b, cat, j + 1)]) < key:
        LA[_at(b, cat, j)] = LA[_at(b, cat, j + 1)]
        j += 1
    LA[_at(b, cat, j)] = x


@numba.njit(**_jit)
def _to_capacity(W, LA, C, st, b):
    """Sort each category sharpest first; while it holds more lobes than its capacity, merge
    the two closest (energy-weighted, total energy kept): closest in cone angle plus the angle
    between their mirror directions, so lobes of one normal merge by cone angle as DESIGN §4
    says, and a lobe does not borrow the normal of another layer's lobe when one of its own
    frame is there to merge with (a bumped metal half under a lacquer)."""
    for cat in range(N_CATS):
        n = C[b * N_CATS + cat]
        if n <= 1:
            continue
        if _CAP[cat] == 1:
            # diffuse: one sharpness, so merges go left to right; lobes of one frame just add
            o = _alloc(st)
            a0 = LA[_at(b, cat, 0)]
            one_frame = True
            for j in range(1, n):
                a = LA[_at(b, cat, j)]
                for f in range(R_N, R_N + 6):
                    if W[a + f] != W[a0 + f]:
                        one_frame = False
            if one_frame:
                for f in range(N_REC):
                    W[o + f] = W[a0 + f]
                for j in range(1, n):
                    a = LA[_at(b, cat, j)]
                    for q in range(6):
                        W[o + q] = W[o + q] + W[a + q]
                _no_cone(W, o)
            else:
                _combine(cat, W, a0, 1.0, LA[_at(b, cat, 1)], 1.0, o)
                for j in range(2, n):
                    _combine(cat, W, o, 1.0, LA[_at(b, cat, j)], 1.0, o)
            LA[_at(b, cat, 0)] = o
            C[b * N_CATS + cat] = 1
            continue
        if n == 2:
            a0, a1 = LA[_at(b, cat, 0)], LA[_at(b, cat, 1)]
            if _key(cat, W, a1) < _key(cat, W, a0):
                LA[_at(b, cat, 0)], LA[_at(b, cat, 1)] = a1, a0
            continue
        for j in range(1, n):
            _reposition(W, LA, b, cat, j + 1, j)
        C[b * N_CATS + cat] = _merge_closest(W, LA, st, b, cat, n, 2, True)


@numba.njit(**_jit)
def _merge_closest(W, LA, st, b, cat, n, target, sorted_list):
    """Merge the two closest lobes of category ``cat`` of list ``b`` (cone angle plus the angle
    between their mirror directions) until ``target`` remain; returns the count. A sorted list
    stays sorted."""
    # lobes of one frame in a sorted list: the closest pair is a neighbouring one
    adjacent = sorted_list
    if adjacent:
        a0 = LA[_at(b, cat, 0)]
        for j in range(1, n):
            if _mirror_gap(W, a0, LA[_at(b, cat, j)]) != 0.0:
                adjacent = False
                break
    while n > target:
        best, other = 0, 1
        gap = np.inf
        for i in range(n - 1):
            ai = LA[_at(b, cat, i)]
            ci = _cone(W, ai)
            for j in range(i + 1, i + 2 if adjacent else n):
                aj = LA[_at(b, cat, j)]
                g = abs(_cone(W, aj) - ci) + _mirror_gap(W, ai, aj)
                if g < gap:
                    gap = g
                    best, other = i, j
        o = _alloc(st)
        _combine(cat, W, LA[_at(b, cat, best)], 1.0, LA[_at(b, cat, other)], 1.0, o)
        LA[_at(b, cat, best)] = o
        for j in range(other, n - 1):
            LA[_at(b, cat, j)] = LA[_at(b, cat, j + 1)]
        n -= 1
        if sorted_list:
            _reposition(W, LA, b, cat, n, best)
    return n


@numba.njit(**_jit)
def _over(W, LA, C, st, top, below, alpha, out):
    """α·top + (1 − α)·below within a category (black results dropped): the lobes of both,
    the closest pairs merged until there are as many as the layer with more had, so a blend
    by presence holds no more lobes than its layers (DESIGN §4's slot-by-slot blend, with the
    pairs chosen by closeness rather than by position)."""
    for cat in range(N_CATS):
        m = 0
        for src, w in ((top, alpha), (below, 1.0 - alpha)):
            for j in range(C[src * N_CATS + cat]):
                o = _alloc(st)
                _scaled(W, LA[_at(src, cat, j)], w, o)
                if _alive(W, o):
                    LA[_at(out, cat, m)] = o
                    m += 1
                else:
                    _free_last(st, o)
        keep = max(C[top * N_CATS + cat], C[below * N_CATS + cat])
        if cat != CAT_D and cat != CAT_TD:
            m = _merge_closest(W, LA, st, out, cat, m, keep, False)
        C[out * N_CATS + cat] = m


@numba.njit(**_inline)
def _operands(W, LA, C, lst, c0, c1, X, XI, base):
    """Gather the lobes of categories c0..c1−1 of list ``lst`` as operands of the coat's paths
    (at rows base…): record address and category, their average colors and sin²(c/2) along
    tangent and bitangent. Returns how many."""
    k = base
    for cat in range(c0, c1):
        for j in range(C[lst * N_CATS + cat]):
            a = LA[_at(lst, cat, j)]
            XI[k, 0] = a
            XI[k, 1] = cat
            for q in range(3):
                X[k, q] = _avg(cat, W, a, q)
            if cat != CAT_D and cat != CAT_TD:
                X[k, 3] = min(_LN10 / W[a + R_PT], 1.0)
                X[k, 4] = min(_LN10 / W[a + R_PB], 1.0)
            k += 1
    return k - base


@numba.njit(**_inline)
def _shaped_share(W, a, cat, q):
    """Share of a transmitted lobe's average color that falls off toward grazing: its Schlick
    pair C∥ + (C⊥ − C∥)·(1 − (1 − μ)⁵) averages C∥ + (20/21)·(C⊥ − C∥), of which the second
    term falls off. A transmitted diffuse does not."""
    if cat == CAT_TD:
        return 0.0
    cp = W[a + R_CPERP + q]
    cq = W[a + R_CPAR + q]
    shaped = (cp - cq) * (20.0 / 21.0)
    total = cq + shaped
    if total <= 0.0:
        return 0.0
    return min(max(shaped / total, 0.0), 1.0)


@numba.njit(**_jit)
def _coat(W, LA, C, st, top, up, bottom, bottom_t, out, trapped, lost, FL, X, XI):
    """top.reflected + T↑ ⊗ bottom.reflected ⊗ T↓, and top.T ⊗ bottom_t.T (DESIGN §4), into
    list ``out`` (not yet brought to capacity). T↓ is ``top``'s transmitted lobes, T↑ ``up``'s.

    Each path goes through the interaction table: down through the coat (d), off the layer
    beneath (b) and back up (u) gives a reflected lobe; through the coat (d) and the
    transmission beneath (b) a transmitted one. The result's type is the smallest sharpness
    class of its lobes, its frame b's. Diffuse results: colors multiply by the others' average
    colors, and the coat's Fresnel shapes them (in and out through its top, whether its
    transmission is diffuse or a highlight); diffuse light reaching the coat's underside (off a
    diffuse beneath, or down through the coat's transmitted diffuse) bounces in closed form,
    × 1 / (1 − A·R), with R what the underside sends back (``trapped``: its Fresnel reflection
    and the total internal reflection outside the critical cone) and A the whole reflected
    albedo beneath (diffuse and highlights). Highlight results: colors multiply per ⊥ and ∥,
    sin²(c/2) adds per pass (the lobe below magnified by η² through a refracting coat), capped
    at sin²(60°).
    """
    for cat in range(CAT_TD):
        # copies: ``top`` may be the stack below (the back face), whose records live in the
        # pool of an earlier layer
        n = C[top * N_CATS + cat]
        for j in range(n):
            o = _alloc(st)
            a = LA[_at(top, cat, j)]
            for f in range(N_REC):
                W[o + f] = W[a + f]
            LA[_at(out, cat, j)] = o
        C[out * N_CATS + cat] = n
    for cat in range(CAT_TD, N_CATS):
        C[out * N_CATS + cat] = 0
    # share of diffuse light from below that the coat sends back down: its totally reflected
    # part (outside the critical cone)
    for q in range(3):
        trapped[q] = 0.0
    for cat in (CAT_TS, CAT_TR):
        for j in range(C[up * N_CATS + cat]):
            a = LA[_at(up, cat, j)]
            e = min(W[a + R_ETA], 1.0)
            for q in range(3):
                cp = W[a + R_CPERP + q]
                trapped[q] += (cp + (W[a + R_CPAR + q] - cp) / 21.0) * (1.0 - e * e)
    # plus what the coat's underside reflects by Fresnel (inside and outside the cone)
    for cat in (CAT_S, CAT_R):
        for j in range(C[up * N_CATS + cat]):
            a = LA[_at(up, cat, j)]
            for q in range(3):
                trapped[q] += _avg(cat, W, a, q)
    nd = _operands(W, LA, C, top, CAT_TD, N_CATS, X, XI, 0)
    if nd == 0:
        return
    nu = _operands(W, LA, C, up, CAT_TD, N_CATS, X, XI, 8)
    nb = _operands(W, LA, C, bottom, 0, CAT_TD, X, XI, 16)
    nt = _operands(W, LA, C, bottom_t, CAT_TD, N_CATS, X, XI, 24)
    # light the coat sends back down meets everything below (diffuse and highlights alike):
    # the closed-form bounces use the whole reflected albedo beneath
    # (what the underside returns and what it lets out are at most all of it)
    for q in range(3):
        below = 0.0
        for kb in range(16, 16 + nb):
            below += X[kb, q]
        out_share = 0.0
        for ku in range(8, 8 + nu):
            out_share += X[ku, q]
        back = min(trapped[q], 1.0 - out_share)
        trapped[q] = min(max(below * back, 0.0), 0.999)
    for q in range(3):
        lost[q] = 1.0 - trapped[q]
    # diffuse results of one frame (the coat's own diffuse and every lobe beneath sharing it):
    # :func:`_to_capacity` would add them up in list order into a copy of the first, so they
    # are added up here as they are made (d_first: the first, d_sum: the sum, once there are
    # two; path: a record each path's colors are made in)
    fuse = True
    ref = LA[_at(out, CAT_D, 0)] if C[out * N_CATS + CAT_D] > 0 else XI[16, 0]
    for kb in range(16, 16 + nb):
        for f in range(R_N, R_N + 6):
            if W[XI[kb, 0] + f] != W[ref + f]:
                fuse = False
    d_first = d_sum = path = -1
    if fuse:
        d_first = LA[_at(out, CAT_D, 0)] if C[out * N_CATS + CAT_D] > 0 else -1
        path = _alloc(st)
    # the diffuse results' Fresnel shaping depends on the down and up lobes alone: per pair,
    # the flat share off a diffuse beneath (columns 0-2) and off a highlight (3-5)
    for kd in range(nd):
        for ku in range(8, 8 + nu):
            for q in range(3):
                sd = _shaped_share(W, XI[kd, 0], XI[kd, 1], q)
                su = _shaped_share(W, XI[ku, 0], XI[ku, 1], q)
                FL[kd * 8 + ku - 8, q] = 1.0 - 0.5 * (sd + su)
                FL[kd * 8 + ku - 8, 3 + q] = 1.0 - max(sd, su)
    for kd in range(nd):
        d, dc = XI[kd, 0], XI[kd, 1]
        magnify = 1.0
        if dc != CAT_TD:
            e = max(W[d + R_ETA], 1.0)
            magnify = e * e
        for kb in range(16, 16 + nb):
            b, bc = XI[kb, 0], XI[kb, 1]
            for ku in range(8, 8 + nu):
                u, uc = XI[ku, 0], XI[ku, 1]
                cls = min(_CLASS[dc], _CLASS[bc], _CLASS[uc])
                cat = CAT_D + cls
                o = path if cls == 0 and fuse else _alloc(st)
                if cls == 0:
                    # diffuse light reaching the coat's underside bounces (closed form)
                    bounces = bc == CAT_D or dc == CAT_TD
                    # in and out through the coat's top: what falls off toward grazing (where
                    # the coat's reflection grows) takes the Fresnel-shaped diffuse, the rest the
                    # flat one. Off a diffuse beneath, a path and its reverse are one diffuse
                    # exchange: half the falloff of each pass; off a highlight, the falloff of
                    # either pass shapes it
                    fl = kd * 8 + ku - 8
                    c0 = 0 if bc == CAT_D else 3
                    for q in range(3):
                        scale = X[kd, q] * X[ku, q]
                        if bounces:
                            scale = scale / lost[q]
                        energy = scale * X[kb, q]
                        flat = FL[fl, c0 + q]
                        W[o + R_CPERP + q] = energy * (1.0 - flat) / _DIFFUSE_AVG2
                        W[o + R_CPAR + q] = energy * flat
                    _no_cone(W, o)
                    if fuse:
                        if not _alive(W, o):
                            continue
                        if d_first < 0:
                            # the first diffuse result: a record of its own, b's frame
                            d_first = o
                            _finish(W, LA, C, st, o, b, cat, out)
                            path = _alloc(st)
                            continue
                        if d_sum < 0:
                            d_sum = _alloc(st)
                            for f in range(N_REC):
                                W[d_sum + f] = W[d_first + f]
                        for q in range(6):
                            W[d_sum + q] = W[d_sum + q] + W[o + q]
                        continue
                else:
                    for q in range(6):
                        W[o + q] = W[d + q] * W[b + q] * W[u + q]
                    s_t = min(X[kd, 3] + X[kb, 3] * magnify + X[ku, 3], _MAX_SIN2)
                    s_b = min(X[kd, 4] + X[kb, 4] * magnify + X[ku, 4], _MAX_SIN2)
                    W[o + R_PT] = _LN10 / s_t
                    W[o + R_PB] = _LN10 / s_b
                    W[o + R_ETA] = 1.0
                    W[o + R_FP] = 0.0
                _finish(W, LA, C, st, o, b, cat, out)
        for kb in range(24, 24 + nt):
            b, bc = XI[kb, 0], XI[kb, 1]
            cls = min(_CLASS[dc], _CLASS[bc])
            cat = CAT_TD + cls
            o = _alloc(st)
            if cls == 0:
                for q in range(3):
                    energy = X[kd, q] * X[kb, q]
                    W[o + R_CPERP + q] = energy
                    W[o + R_CPAR + q] = energy
                _no_cone(W, o)
            else:
                for q in range(6):
                    W[o + q] = W[d + q] * W[b + q]
                s_t = min(X[kd, 3] + X[kb, 3], _MAX_SIN2)
                s_b = min(X[kd, 4] + X[kb, 4], _MAX_SIN2)
                p = _LN10 / math.sqrt(s_t * s_b)
                W[o + R_PT] = p
                W[o + R_PB] = p
                W[o + R_ETA] = W[b + R_ETA]
                W[o + R_FP] = W[d + R_FP]
            _finish(W, LA, C, st, o, b, cat, out)
    if d_sum >= 0:
        _no_cone(W, d_sum)
        LA[_at(out, CAT_D, 0)] = d_sum
        C[out * N_CATS + CAT_D] = 1


@numba.njit(**_inline)
def _finish(W, LA, C, st, o, b, cat, out):
    """A path's result ``o``: b's frame, no cached cones; appended to ``out`` unless black."""
    for f in range(R_SCRATCH, N_REC):
        W[o + f] = np.nan
    for f in range(R_N, R_N + 6):
        W[o + f] = W[b + f]
    if _alive(W, o):
        n_out = C[out * N_CATS + cat]
        LA[_at(out, cat, n_out)] = o
        C[out * N_CATS + cat] = n_out + 1
    else:
        _free_last(st, o)


@numba.njit(**_inline)
def _unit3(buf, off, strd, e, i):
    """Vector entry ``e`` at point ``i``, divided by its length (as ``as_unit_vectors``)."""
    o = off[e] + strd[e] * i
    x, y, z = buf[o], buf[o + 1], buf[o + 2]
    n = math.sqrt(x * x + y * y + z * z)
    return x / n, y / n, z / n


@numba.njit(**_jit)
def _check_vectors(buf, off, sizes, meta, entries):
    """0, or (1: not finite, 2: zero length, entry) for the first bad vector of ``entries``
    (an entry that shares an earlier one's array is that one)."""
    for e in entries:
        if meta[e, 1] == 2:
            continue
        zero = False
        for k in range(sizes[e] // 3):
            o = off[e] + 3 * k
            x, y, z = buf[o], buf[o + 1], buf[o + 2]
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                return 1, e
            zero |= math.sqrt(x * x + y * y + z * z) < 1e-12
        if zero:
            return 2, e
    return 0, -1


#: A frame's inputs as bits: the normal, the tangent, the diffuse normal (or a marker: none).
_KEY = 9


@numba.njit(**_inline)
def _frame_key(bits, off, strd, e_n, e_t, e_d, i, key):
    """The raw normal, tangent and diffuse normal (entries ``e_n``, ``e_t``, ``e_d``; ``e_d``
    −1: none) at point ``i`` as the bits of their float64 components (``bits``: the buffer
    viewed as int64), into ``key``: equal keys give equal frames, bit for bit."""
    o = off[e_n] + strd[e_n] * i
    key[0], key[1], key[2] = bits[o], bits[o + 1], bits[o + 2]
    o = off[e_t] + strd[e_t] * i
    key[3], key[4], key[5] = bits[o], bits[o + 1], bits[o + 2]
    if e_d >= 0:
        o = off[e_d] + strd[e_d] * i
        key[6], key[7], key[8] = bits[o], bits[o + 1], bits[o + 2]
    else:
        # not the bits of a finite float64 (vectors are checked finite): no diffuse normal
        key[6] = key[7] = key[8] = -1


@numba.njit(**_inline)
def _same_key(key, keys, at):
    """``key`` equals the key at ``keys[at:]``."""
    for q in range(_KEY):
        if keys[at + q] != key[q]:
            return False
    return True


@numba.njit(**_jit)
def _collapse_loop(buf_, off_, strd_, sizes_, modes, P, F_, alive, memo_, W_, LA_, C_, st_, vec_, cached_live_,
                   X_, XI_, FL_, front_only):
    """The loop over points of :func:`_collapse_points` (scratch arrays from the caller, used
    through :func:`~usdsmits.model.lobes.unmanaged` views).

    Records live in ``W``: first each layer's six front lobes (of this point, or of all points
    when the layer's parameters do not vary) and, after all of them, the back-face copies of
    its transmitted highlights (η inverted), then two pools that the layers of a point fill in
    turn (a layer's results only refer to its own pool, the layer records and the pool of the
    layer before). Lists hold record addresses.

    ``front_only``: the stack's back-face lists are not combined (nor stored): the front face's
    lobes never read them (a coat's front sees the layer's own back face, not the stack's), so
    they come out the same.
    """
    buf, off, strd, sizes = unmanaged(buf_), unmanaged(off_), unmanaged(strd_), unmanaged(sizes_)
    W, LA, C, st = unmanaged(W_), unmanaged(LA_), unmanaged(C_), unmanaged(st_)
    vec, memo, F, cached_live = unmanaged(vec_), unmanaged(memo_), unmanaged(F_), unmanaged(cached_live_)
    X, XI = unmanaged(X_), unmanaged(XI_)
    trapped = vec[0:3]
    lost = vec[3:6]
    FL = unmanaged(FL_)
    n_layers = modes.size
    E = LB.ENTRIES_PER_LAYER
    e_n, e_t = n_layers * E, n_layers * E + 1
    layer_size = N_CATS * N_REC
    back_base = n_layers * layer_size
    pool_base = 2 * n_layers * layer_size
    pool_size = (W.size - pool_base - N_REC) // 2
    layers3 = W[:back_base].reshape((n_layers, N_CATS, N_REC))
    # per layer: what varies over the points (parameters, frames), and the lobes of layers
    # whose parameters do not vary, computed once
    vary_params = np.zeros(n_layers, dtype=np.bool_)
    vary_frames = np.zeros(n_layers, dtype=np.bool_)
    has_dn = np.zeros(n_layers, dtype=np.bool_)
    framed = np.zeros(n_layers, dtype=np.bool_)
    stack_varies = strd[e_n] != 0 or strd[e_t] != 0
    for l in range(n_layers):
        e0 = l * E
        for e in range(LB.E_PRESENCE):
            if strd[e0 + e] != 0:
                vary_params[l] = True
        has_dn[l] = sizes[e0 + LB.E_DIFFUSE_NORMAL] > 0
        for e in (LB.E_NORMAL, LB.E_TANGENT, LB.E_DIFFUSE_NORMAL):
            if strd[e0 + e] != 0:
                vary_frames[l] = True
        if stack_varies and (sizes[e0 + LB.E_NORMAL] == 0 or sizes[e0 + LB.E_TANGENT] == 0):
            vary_frames[l] = True
        if not vary_params[l]:
            rec = layers3[l]
            layer_colors(buf, off, strd, e0, 0, rec, cached_live[l])
            for cat in range(N_CATS):
                for f in range(R_SCRATCH, N_REC):
                    rec[cat, f] = np.nan
            for cat in (CAT_S, CAT_R, CAT_TS, CAT_TR):
                rec[cat, R_CT] = exponent_to_cone(rec[cat, R_PT])
                rec[cat, R_CB] = exponent_to_cone(rec[cat, R_PB])
                if cat >= CAT_TS:
                    rec[cat, R_CF] = exponent_to_cone(rec[cat, R_FP])

    # frames are a pure function of their inputs' values (the raw normal, tangent and diffuse
    # normal, the rotation): a layer whose inputs at this point are bit for bit those it was
    # last given keeps the frame in its records, and one whose inputs are the last computed
    # frame's (layers given equal arrays, a bake's per-texel copies of one tangent) takes it
    bits = buf_.view(np.int64)
    layer_key = np.zeros(n_layers * _KEY, dtype=np.int64)
    key = np.zeros(_KEY, dtype=np.int64)
    last_key = np.zeros(_KEY, dtype=np.int64)
    last_angle = 0.0
    has_last = False
    layer_angle_of = np.zeros(n_layers)
    nx = ny = nz = dnx = dny = dnz = tx = ty = tz = dtx = dty = dtz = 0.0
    for i in range(P):
        if i == 0 or stack_varies:
            n0x, n0y, n0z = _unit3(buf, off, strd, e_n, i)
            t0x, t0y, t0z = _unit3(buf, off, strd, e_t, i)
        front, back, tmp = _FRONT, _BACK, _TMP
        pool = 0
        for l in range(n_layers):
            e0 = l * E
            alpha = 1.0
            if l > 0:
                alpha = buf[off[e0 + LB.E_PRESENCE] + strd[e0 + LB.E_PRESENCE] * i]
                if alpha == 0.0:
                    continue  # α·L + (1 − α)·below is what is below, exactly
            st[0] = pool_base + pool * pool_size
            st[1] = st[0] + pool_size - N_REC
            pool = 1 - pool
            # this layer's lobes: computed per point, or once and given this point's frames
            fa = l * layer_size
            ba = back_base + l * layer_size
            rec = layers3[l]
            if vary_params[l]:
                layer_colors(buf, off, strd, e0, i, rec, cached_live[l])
                for cat in range(N_CATS):
                    for f in range(R_SCRATCH, N_REC):
                        rec[cat, f] = np.nan
            new_frames = False
            if vary_params[l] or vary_frames[l] or not framed[l]:
                # (a layer's rotation is one of its parameters)
                angle = layer_angle(buf, off, strd, e0, i if vary_params[l] else 0)
                e_ln, e_lt, e_ld = e0 + LB.E_NORMAL, e0 + LB.E_TANGENT, e0 + LB.E_DIFFUSE_NORMAL
                own_n, own_t, own_d = sizes[e_ln] > 0, sizes[e_lt] > 0, sizes[e_ld] > 0
                _frame_key(bits, off, strd, e_ln if own_n else e_n, e_lt if own_t else e_t, e_ld if own_d else -1,
                           i, key)
                if not framed[l] or angle != layer_angle_of[l] or not _same_key(key, layer_key, l * _KEY):
                    if not has_last or angle != last_angle or not _same_key(key, last_key, 0):
                        if own_n:
                            nx, ny, nz = _unit3(buf, off, strd, e_ln, i)
                        else:
                            nx, ny, nz = n0x, n0y, n0z
                        if own_t:
                            t_x, t_y, t_z = _unit3(buf, off, strd, e_lt, i)
                        else:
                            t_x, t_y, t_z = t0x, t0y, t0z
                        tx, ty, tz = orthonormal_tangent(nx, ny, nz, t_x, t_y, t_z, angle)
                        if own_d and angle == 0.0 and key[6] == key[0] and key[7] == key[1] and key[8] == key[2]:
                            # the layer's diffuse normal is its normal (the same values)
                            dnx, dny, dnz = nx, ny, nz
                            dtx, dty, dtz = tx, ty, tz
                        elif own_d:
                            dnx, dny, dnz = _unit3(buf, off, strd, e_ld, i)
                            dtx, dty, dtz = orthonormal_tangent(dnx, dny, dnz, t_x, t_y, t_z, 0.0)
                        else:
                            dnx, dny, dnz = nx, ny, nz
                            dtx, dty, dtz = tx, ty, tz
                        for q in range(_KEY):
                            last_key[q] = key[q]
                        last_angle = angle
                        has_last = True
                    set_frames(rec, nx, ny, nz, tx, ty, tz, dnx, dny, dnz, dtx, dty, dtz)
                    for q in range(_KEY):
                        layer_key[l * _KEY + q] = key[q]
                    layer_angle_of[l] = angle
                    framed[l] = True
                    new_frames = True
            if vary_params[l] or new_frames:
                # the back face's transmitted highlights: η inverted
                for cat in (CAT_TS, CAT_TR):
                    if cached_live[l, cat]:
                        a, b = fa + cat * N_REC, ba + cat * N_REC
                        for f in range(N_REC):
                            W[b + f] = W[a + f]
                        W[b + R_ETA] = 1.0 / W[a + R_ETA]
            lf, lb = (front, back) if l == 0 else (_LF, _LB)
            for cat in range(N_CATS):
                if cached_live[l, cat]:
                    LA[_at(lf, cat, 0)] = fa + cat * N_REC
                    LA[_at(lb, cat, 0)] = (ba if cat >= CAT_TS else fa) + cat * N_REC
                    C[lf * N_CATS + cat] = 1
                    C[lb * N_CATS + cat] = 1
                else:
                    C[lf * N_CATS + cat] = 0
                    C[lb * N_CATS + cat] = 0
            if l == 0:
                continue
            if modes[l] == 0:
                new_front, new_back = _LF, _LB
            else:
                _coat(W, LA, C, st, _LF, _LB, front, front, _NF, trapped, lost, FL, X, XI)
                _to_capacity(W, LA, C, st, _NF)
                new_front, new_back = _NF, _NB
                if not front_only:
                    # seen from below: the stack beneath lies on top of this layer's back face
                    _coat(W, LA, C, st, back, front, _LB, _LB, _NB, trapped, lost, FL, X, XI)
                    _to_capacity(W, LA, C, st, _NB)
            if alpha == 1.0:
                # α·L + (1 − α)·below is L, exactly
                _copy_list(LA, C, new_front, tmp)
                front, tmp = tmp, front
                if not front_only:
                    _copy_list(LA, C, new_back, tmp)
                    back, tmp = tmp, back
                continue
            _over(W, LA, C, st, new_front, front, alpha, tmp)
            _to_capacity(W, LA, C, st, tmp)
            front, tmp = tmp, front
            if not front_only:
                _over(W, LA, C, st, new_back, back, alpha, tmp)
                _to_capacity(W, LA, C, st, tmp)
                back, tmp = tmp, back
        # this point's lobes into the full layout (each slot its own frame)
        for face in range(1 if front_only else 2):
            lst = front if face == 0 else back
            for cat in range(N_CATS):
                first = face * LY.SLOTS_PER_FACE + LB.CAT_FIRST_SLOT[cat]
                for j in range(C[lst * N_CATS + cat]):
                    s = first + j
                    _put_lobe(W, LA[_at(lst, cat, j)], s, i, F, memo)
                    alive[s, i] = True


@numba.njit(**_inline)
def _table_coord(p, memo, k):
    """(ln p − ln p₀)/Δ of the isotropic table (remembers the last p of memo slot k)."""
    if p != memo[k, 0]:
        memo[k, 0] = p
        memo[k, 1] = (math.log(p) - _LOG_P_MIN) / _LOG_P_STEP
    return memo[k, 1]


@numba.njit(**_inline)
def _put_lobe(W, a, s, i, F, memo):
    """Lobe record ``a`` as slot ``s`` at point ``i`` of the full layout (rows of
    :mod:`usdsmits.model.layout`: colors, exponents, η, table coordinate), its frame in the
    slot's frame rows; transmitted highlights also keep their Fresnel exponent (extra row)."""
    r = _full_row(s)
    for q in range(6):
        F[r + q, i] = W[a + R_N + q]
        F[r + 6 + q, i] = W[a + R_CPERP + q]
    f = r + 6
    kind = LY.SLOT_KIND[s % LY.SLOTS_PER_FACE]
    if kind == LY.KIND_HIGHLIGHT:
        p_t = W[a + R_PT]
        p_b = W[a + R_PB]
        F[f + LY.F_P_T, i] = p_t
        F[f + LY.F_P_B, i] = p_b
        iso = _table_coord(p_t, memo, 2 * s)
        if p_t != p_b:
            # anisotropic: row coordinate and signed anisotropy of the anisotropic table
            # (usdsmits.model.aniso_norm.aniso_coords)
            lt = math.log(p_t)
            lb = math.log(p_b)
            ell = 0.5 * (lt + lb)
            z = ell + _A_ZETA_A * (1.0 - math.exp(-(ell - _A_LOG_P_MIN) / _A_ZETA_L))
            beta = min(abs(lb - lt) / _TWO_LN10, 1.0)
            F[f + LY.F_TABLE, i] = (z - _A_LOG_P_MIN) / _A_ZETA_STEP
            F[f + LY.F_ETA, i] = beta if lt <= lb else -beta
        else:
            F[f + LY.F_TABLE, i] = iso
            F[f + LY.F_ETA, i] = iso
    elif kind == LY.KIND_TRANSMITTED_HIGHLIGHT:
        F[f + LY.F_P_T, i] = W[a + R_PT]
        F[f + LY.F_P_B, i] = W[a + R_PT]
        F[f + LY.F_ETA, i] = W[a + R_ETA]
        F[f + LY.F_TABLE, i] = _table_coord(W[a + R_FP], memo, 2 * s)
        F[_extra_row(s), i] = W[a + R_FP]
    else:
        for q in range(6, LY.FIELDS_PER_SLOT):
            F[f + q, i] = 0.0


@numba.njit(**_inline)
def _empty_field(s, q):
    """Field q of slot ``s`` where it holds no lobe: black, exponents inside the tables."""
    kind = LY.SLOT_KIND[s % LY.SLOTS_PER_FACE]
    if kind == LY.KIND_HIGHLIGHT:
        if q == LY.F_P_T or q == LY.F_P_B:
            return LB.P_EMPTY
        if q == LY.F_TABLE or q == LY.F_ETA:
            return _EMPTY_COORD
    elif kind == LY.KIND_TRANSMITTED_HIGHLIGHT:
        if q == LY.F_P_T or q == LY.F_P_B:
            return LB.P_EMPTY
        if q == LY.F_ETA:
            return 1.0
        if q == LY.F_TABLE:
            return _EMPTY_COORD
    return 0.0


@numba.njit(**_jit)
def _collapse_points(buf, meta, comps, modes, P, like, front_only, scratch):
    """The per-point collapse (see :func:`_collapse`). Returns (F, full, n_rows, slot_row,
    slot_frame, face_normal, error, error_entry): the kernels' field array F (n_rows, P) in the
    dtype of ``like``, the full layout it was compacted from (its last rows hold the Fresnel
    exponents of transmitted highlights); error ≠ 0 means a bad vector or an exhausted record
    pool (nothing else is valid then). ``front_only``: the back face's slots stay empty.
    ``scratch``: a flat array of ``like``'s dtype of at least ``_FULL_ROWS·(P + _PAD)`` that
    holds the full layout (:func:`_full_scratch`); its contents do not matter."""
    n_layers = modes.size
    n_entries = meta.shape[0]
    E = LB.ENTRIES_PER_LAYER
    off = np.empty(n_entries, dtype=np.int64)
    strd = np.empty(n_entries, dtype=np.int64)
    entry_table(meta, comps, P, off, strd)
    sizes = meta[:, 0].copy()
    e_n, e_t, e_fn = n_layers * E, n_layers * E + 1, n_layers * E + 2
    vec_entries = np.empty(3 + 3 * n_layers, dtype=np.int64)
    vec_entries[0], vec_entries[1], vec_entries[2] = e_n, e_t, e_fn
    for l in range(n_layers):
        vec_entries[3 + 3 * l] = l * E + LB.E_NORMAL
        vec_entries[4 + 3 * l] = l * E + LB.E_TANGENT
        vec_entries[5 + 3 * l] = l * E + LB.E_DIFFUSE_NORMAL
    slot_row = np.full(LY.N_SLOTS, -1, dtype=np.int32)
    slot_frame = np.full(LY.N_SLOTS, -1, dtype=np.int32)
    e_face = e_fn if sizes[e_fn] > 0 else e_n
    n_face = sizes[e_face] // 3
    face_normal = np.empty((n_face, 3))
    err, err_entry = _check_vectors(buf, off, sizes, meta, vec_entries)
    if err:
        empty = np.empty((0, P), dtype=like.dtype)
        return empty, empty, 0, slot_row, slot_frame, face_normal, err, err_entry
    for k in range(n_face):
        face_normal[k, 0], face_normal[k, 1], face_normal[k, 2] = _unit3(buf, off, strd, e_face, k)
    # the full layout: face normal, then for every slot its frame rows and its fields; rows
    # only of slots that hold a lobe somewhere are ever touched
    F = scratch[:_FULL_ROWS * (P + _PAD)].reshape((_FULL_ROWS, P + _PAD))
    for c in range(3):
        for i in range(P):
            F[c, i] = face_normal[i if n_face > 1 else 0, c]
    alive = np.zeros((LY.N_SLOTS, P + _PAD), dtype=np.bool_)
    memo = np.full((2 * LY.N_SLOTS, 2), -1.0)
    W = np.empty(2 * n_layers * N_CATS * N_REC + 2 * _POOL * N_REC + N_REC)
    st = np.zeros(3, dtype=np.int64)
    _collapse_loop(buf, off, strd, sizes, modes, P, F, alive, memo, W,
                   np.zeros(_N_LISTS * N_CATS * _MAXN, dtype=np.int64), np.zeros(_N_LISTS * N_CATS, dtype=np.int64),
                   st, np.zeros(6), np.zeros((n_layers, N_CATS), dtype=np.bool_), np.zeros((32, 5)),
                   np.zeros((32, 2), dtype=np.int64), np.zeros((64, 6)), front_only)
    if st[2]:
        return F[:0, :P], F, 0, slot_row, slot_frame, face_normal, 3, -1
    # the layout: occupied slots (a lobe at some point) in slot order, each preceded by its
    # frame the first time the frame is used; a slot shares the frame of an earlier one where
    # their normals and tangents are equal at every point both have a lobe
    occupied = np.zeros(LY.N_SLOTS, dtype=np.bool_)
    for s in range(LY.N_SLOTS):
        for i in range(P):
            if alive[s, i]:
                occupied[s] = True
                break
    founder = np.full(LY.N_SLOTS, -1, dtype=np.int64)  # slot whose frame rows each slot uses
    defined = np.zeros((LY.N_SLOTS, P), dtype=np.bool_)
    for s in range(LY.N_SLOTS):
        if not occupied[s]:
            continue
        rs = _full_row(s)
        for g in range(s):
            if founder[g] != g:
                continue
            rg = _full_row(g)
            ok = True
            for q in range(LY.FRAME_ROWS):
                bad = False
                for i in range(P):  # branch-free: vectorizes
                    bad |= (F[rs + q, i] != F[rg + q, i]) & alive[s, i] & defined[g, i]
                if bad:
                    ok = False
                    break
            if ok:
                founder[s] = g
                for i in range(P):
                    if alive[s, i] and not defined[g, i]:
                        defined[g, i] = True
                        for q in range(6):
                            F[rg + q, i] = F[rs + q, i]
                break
        if founder[s] < 0:
            founder[s] = s
            for i in range(P):
                defined[s, i] = alive[s, i]
    # the compact layout, copied out of the full one
    n_rows = LY.FACE_ROWS
    for s in range(LY.N_SLOTS):
        if occupied[s]:
            if founder[s] == s:
                slot_frame[s] = n_rows
                n_rows += LY.FRAME_ROWS
            else:
                slot_frame[s] = slot_frame[founder[s]]
            slot_row[s] = n_rows
            n_rows += LY.FIELDS_PER_SLOT
    out = np.empty((n_rows, P), dtype=like.dtype)
    for r in range(LY.FACE_ROWS):
        for i in range(P):
            out[r, i] = F[r, i]
    for s in range(LY.N_SLOTS):
        if occupied[s]:
            r = _full_row(s)
            # where the slot holds no lobe: black, a valid frame (+z, +x) and exponents inside
            # the tables (written here, not into the full layout first)
            if founder[s] == s:
                for q in range(LY.FRAME_ROWS):
                    _copy_where(F, r + q, out, slot_frame[s] + q, P, defined, s, 1.0 if q == 2 or q == 3 else 0.0)
            for q in range(LY.FIELDS_PER_SLOT):
                _copy_where(F, r + LY.FRAME_ROWS + q, out, slot_row[s] + q, P, alive, s, _empty_field(s, q))
            if LY.SLOT_KIND[s % LY.SLOTS_PER_FACE] == LY.KIND_TRANSMITTED_HIGHLIGHT:
                _copy_where(F, _extra_row(s), F, _extra_row(s), P, alive, s, LB.P_EMPTY)
    return out, F, n_rows, slot_row, slot_frame, face_normal, 0, -1


@numba.njit(**_jit)
def _copy_where(src_, r, dst_, q, P, mask_, s, value):
    """Row ``r`` of ``src`` into row ``q`` of ``dst`` where ``mask[s]``, ``value`` elsewhere."""
    src, dst, mask = unmanaged(src_), unmanaged(dst_), unmanaged(mask_)
    for i in range(P):
        dst[q, i] = src[r, i] if mask[s, i] else value


def _vector_entry(value, name, layer=None):
    """``value`` as a float64 array of (3,) or (N, 3) vectors; SmitsError naming ``name`` (of
    ``layers[layer]``) otherwise."""
    v = np.asarray(value, dtype=np.float64)
    if not (v.ndim == 1 and v.shape[0] == 3 or v.ndim == 2 and v.shape[1] == 3):
        where = name if layer is None else f"layers[{layer}].{name}"
        raise SmitsError(f"{where}: expected (3,) or (N, 3) vectors, got shape {np.shape(value)}")
    return v


_DEFAULT_NORMAL = np.array([0.0, 0.0, 1.0])
_DEFAULT_TANGENT = np.array([1.0, 0.0, 0.0])
_VECTOR_NAMES = {LB.E_NORMAL: "normal", LB.E_TANGENT: "tangent", LB.E_DIFFUSE_NORMAL: "diffuse_normal"}


@lru_cache(maxsize=64)
def _entry_comps(n_layers):
    """Components per point of the entries of a stack of ``n_layers``, and its vector entries
    (the stack's first, so a layer's vectors that are the stack's are stored once)."""
    E = LB.ENTRIES_PER_LAYER
    vectors = [n_layers * E, n_layers * E + 1, n_layers * E + 2] + [
        l * E + e for l in range(n_layers) for e in (LB.E_NORMAL, LB.E_TANGENT, LB.E_DIFFUSE_NORMAL)]
    return np.array(LB.ENTRY_COMPS * n_layers + (3, 3, 3), dtype=np.int64), frozenset(vectors)


def _collapse(self: Stack, normal=None, tangent=None, face_normal=None, dtype=np.float32, faces="both") -> LobeSet:
    """Collapse the stack to one lobe set of fixed capacity (DESIGN §4), point by point.

    Parameters
    ----------
    normal, tangent : (3,) or (N, 3), optional
        Stack normal (default +z) and tangent (default +x); layers without
        their own normals use these. Each lobe keeps the normal of the layer it
        came from.
    face_normal : optional
        Decides the face (default ``normal``).
    dtype : float32 (default) or float64
        Of the kernels' field array; the :class:`Lobe` objects of ``.lobes`` are float64.
    faces : "both" (default) or "front"
        ``"front"``: only the front face's lobes (the back face's slots stay empty; about half
        the work), for callers that read the front face alone (the bake's fits). They are the
        same lobes, bit for bit, as those of a ``"both"`` collapse.

    Returns
    -------
    LobeSet
        At most 1 diffuse, 2 specular and 2 reflection lobes per side and
        face (:data:`CAPACITY`), carrying the stack's emission and opacity.
        Each point's lobes depend only on that point's inputs; a slot that
        holds a lobe at some points is black at the others.
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise SmitsError(f"dtype: float32 or float64, not {dtype}")
    if faces not in ("both", "front"):
        raise SmitsError(f"faces: 'both' or 'front', not {faces!r}")
    n = _DEFAULT_NORMAL if normal is None else _vector_entry(normal, "normal")
    t = _DEFAULT_TANGENT if tangent is None else _vector_entry(tangent, "tangent")
    fn = None if face_normal is None else _vector_entry(face_normal, "face_normal")
    sizes = [n.size // 3, t.size // 3, n.size // 3 if fn is None else fn.size // 3,
             self.emissive_color.size // 3, self.opacity.size]
    arrays = []
    modes = []
    for index, layer in enumerate(self.layers):
        d = layer.params.__dict__
        arrays += [d[name] for name in LB.PARAM_NAMES]
        arrays.append(layer.presence)
        sizes += [d["n_points"], layer.presence.size]
        for v, what in ((layer.normal, "normal"), (layer.tangent, "tangent"), (layer.diffuse_normal, "diffuse_normal")):
            if v is not None:
                v = _vector_entry(v, what, index)
                sizes.append(v.size // 3)
            arrays.append(v)
        modes.append(layer.mode == "coat")
    P = _n_points(*sizes)
    arrays += [n, t, fn]
    comps, shared = _entry_comps(len(self.layers))
    buf, meta = pack_entries(arrays, shared)
    source = (buf, meta, comps, np.array(modes, dtype=np.int64), P)
    return _lobe_set(source, dtype, self.emissive_color, self.opacity, len(self.layers), faces == "front")


_LIKE = {np.dtype(np.float32): np.empty(0, np.float32), np.dtype(np.float64): np.empty(0, np.float64)}
#: Collapses of up to this many points keep their full layout in a per-thread scratch array
#: (one per dtype) from call to call: a fresh one is hundreds of megabytes of address space
#: whose touched pages the kernel maps and clears on every call (about a tenth of a bake's
#: collapse time). The bake collapses 32,768 points at a time; larger calls allocate.
_SCRATCH_POINTS = 1 << 15
_scratch = threading.local()


def _full_scratch(dtype, P):
    """A flat array for :func:`_collapse_points`' full layout of P points (see _SCRATCH_POINTS)."""
    need = _FULL_ROWS * (P + _PAD)
    if P > _SCRATCH_POINTS:
        return np.empty(need, dtype=dtype)
    kept = getattr(_scratch, "arrays", None)
    if kept is None:
        kept = _scratch.arrays = {}
    a = kept.get(dtype)
    if a is None or a.size < need:
        a = kept[dtype] = np.empty(_FULL_ROWS * (_SCRATCH_POINTS + _PAD), dtype=dtype)
    return a


def _run_collapse(source, dtype, front_only):
    """:func:`_collapse_points` of packed inputs (its full layout, the second value returned, is
    the calling thread's scratch: read it before this thread's next collapse)."""
    return _collapse_points(*source, _LIKE[dtype], front_only, _full_scratch(dtype, source[4]))


def _lobe_set(source, dtype, emission, opacity, n_layers, front_only=False):
    """Run the compiled collapse on packed inputs; the LobeSet of its field array."""
    F, full, n_rows, slot_row, slot_frame, face, err, entry = _run_collapse(source, dtype, front_only)
    if err == 3:
        raise RuntimeError("layer collapse: record pool exhausted (a bug)")
    if err:
        k = n_layers * LB.ENTRIES_PER_LAYER
        if entry >= k:
            name = ("normal", "tangent", "face_normal")[entry - k]
        else:
            name = f"layers[{entry // LB.ENTRIES_PER_LAYER}].{_VECTOR_NAMES[entry % LB.ENTRIES_PER_LAYER]}"
        raise SmitsError(f"{name}: NaN or infinite components" if err == 1 else f"{name}: zero-length vector")
    fresnel = full[_FULL_ROWS - LY.N_SLOTS:, :F.shape[1]].copy() if dtype == np.float64 else None
    del full

    def lobes():
        # float64 Lobe objects: of this field array, or of the same collapse in float64
        if dtype == np.float64:
            return _lobes_of_fields(F, fresnel, slot_row, slot_frame)
        F64, full64, _, rows, frames, _, _, _ = _run_collapse(source, np.dtype(np.float64), front_only)
        return _lobes_of_fields(F64, full64[_FULL_ROWS - LY.N_SLOTS:, :F64.shape[1]], rows, frames)

    def astype(new_dtype):
        return _lobe_set(source, np.dtype(new_dtype), emission, opacity, n_layers, front_only)

    return LobeSet.from_fields(F, slot_row, slot_frame, face, dtype=dtype, emission=emission, opacity=opacity,
                               lobes=lobes, astype=astype)


def _lobes_of_fields(F, fresnel, slot_row, slot_frame):
    """The :class:`Lobe` objects (float64 copies) of a collapse's field array (``fresnel``: the
    Fresnel exponents of transmitted highlights, a row per slot)."""
    out = {}
    for s in range(LY.N_SLOTS):
        row = int(slot_row[s])
        if row < 0:
            continue
        fr = int(slot_frame[s])
        lobe = Lobe(cperp=np.ascontiguousarray(F[row:row + 3].T), cpar=np.ascontiguousarray(F[row + 3:row + 6].T),
                    normal=np.ascontiguousarray(F[fr:fr + 3].T), tangent=np.ascontiguousarray(F[fr + 3:fr + 6].T))
        kind = LY.SLOT_KIND[s % LY.SLOTS_PER_FACE]
        if kind == LY.KIND_HIGHLIGHT:
            lobe.p_t, lobe.p_b = F[row + LY.F_P_T].copy(), F[row + LY.F_P_B].copy()
        elif kind == LY.KIND_TRANSMITTED_HIGHLIGHT:
            lobe.p_t, lobe.eta = F[row + LY.F_P_T].copy(), F[row + LY.F_ETA].copy()
            lobe.fresnel_p = np.array(fresnel[s], dtype=np.float64)
        out[s] = lobe
    return out


Stack.collapse = _collapse


# --- lobe-object helpers (converters, tests) -----------------------------------------

def _records_of(lobes, cat, P):
    """(len(lobes), P, N_REC) records of Lobe objects over P points."""
    out = np.zeros((len(lobes), P, N_REC))
    out[:, :, R_SCRATCH:] = np.nan
    for j, lobe in enumerate(lobes):
        out[j, :, R_CPERP:R_CPERP + 3] = np.broadcast_to(lobe.cperp, (P, 3))
        out[j, :, R_CPAR:R_CPAR + 3] = np.broadcast_to(lobe.cpar, (P, 3))
        out[j, :, R_N:R_N + 3] = np.broadcast_to(lobe.normal, (P, 3))
        out[j, :, R_T:R_T + 3] = np.broadcast_to(lobe.tangent, (P, 3))
        out[j, :, R_ETA] = 1.0
        if cat in ("S", "R", "TS", "TR"):
            out[j, :, R_PT] = np.broadcast_to(lobe.p_t, (P,))
            out[j, :, R_PB] = np.broadcast_to(lobe.p_b if cat in ("S", "R") else lobe.p_t, (P,))
        if cat in ("TS", "TR"):
            out[j, :, R_ETA] = np.broadcast_to(lobe.eta, (P,))
            out[j, :, R_FP] = np.broadcast_to(lobe.fresnel_p, (P,))
    return out


@numba.njit(**_jit)
def _merge_points(cat, recs, out):
    W = np.empty(3 * N_REC)
    for i in range(recs.shape[1]):
        for f in range(N_REC):
            W[f] = recs[0, i, f]
            W[N_REC + f] = recs[1, i, f]
        _combine(cat, W, 0, 1.0, N_REC, 1.0, 2 * N_REC)
        for f in range(N_REC):
            out[i, f] = W[2 * N_REC + f]


@numba.njit(**_jit)
def _energy_points(cat, recs, out):
    W = np.empty(N_REC)
    for i in range(recs.shape[1]):
        for f in range(N_REC):
            W[f] = recs[0, i, f]
        out[i] = _energy(cat, W, 0)


@numba.njit(**_inline)
def _load_record(W, o, i, cat, cp, cq, nn, tt, pt, pb, eta, fp):
    """Point ``i`` of a Lobe's arrays (broadcast to the points) as the record at ``W[o:]``, the
    fields :func:`_records_of` sets (scratch NaN)."""
    for f in range(R_SCRATCH):
        W[o + f] = 0.0
    for f in range(R_SCRATCH, N_REC):
        W[o + f] = np.nan
    for c in range(3):
        W[o + R_CPERP + c] = cp[i, c]
        W[o + R_CPAR + c] = cq[i, c]
        W[o + R_N + c] = nn[i, c]
        W[o + R_T + c] = tt[i, c]
    W[o + R_ETA] = 1.0
    if cat == CAT_S or cat == CAT_R:
        W[o + R_PT] = pt[i]
        W[o + R_PB] = pb[i]
    elif cat == CAT_TS or cat == CAT_TR:
        W[o + R_PT] = pt[i]
        W[o + R_PB] = pt[i]
        W[o + R_ETA] = eta[i]
        W[o + R_FP] = fp[i]


@numba.njit(**_jit)
def _merge_lobe_arrays(cat, a_cp, a_cq, a_n, a_t, a_pt, a_pb, a_eta, a_fp, b_cp, b_cq, b_n, b_t, b_pt, b_pb, b_eta,
                       b_fp, cp, cq, nn, tt, pt, pb, eta, fp):
    """:func:`_merge_points` read from and written to the Lobe arrays themselves (no records over
    all points in between)."""
    W = np.empty(3 * N_REC)
    o = 2 * N_REC
    for i in range(cp.shape[0]):
        _load_record(W, 0, i, cat, a_cp, a_cq, a_n, a_t, a_pt, a_pb, a_eta, a_fp)
        _load_record(W, N_REC, i, cat, b_cp, b_cq, b_n, b_t, b_pt, b_pb, b_eta, b_fp)
        _combine(cat, W, 0, 1.0, N_REC, 1.0, o)
        for c in range(3):
            cp[i, c] = W[o + R_CPERP + c]
            cq[i, c] = W[o + R_CPAR + c]
            nn[i, c] = W[o + R_N + c]
            tt[i, c] = W[o + R_T + c]
        pt[i] = W[o + R_PT]
        pb[i] = W[o + R_PB]
        eta[i] = W[o + R_ETA]
        fp[i] = W[o + R_FP]


@numba.njit(**_jit)
def _energy_lobe_arrays(cat, cp, cq, nn, tt, pt, pb, eta, fp, out):
    """:func:`_energy` of a Lobe's arrays (broadcast to the points; the arguments of
    :func:`_load_record`), point by point, from the colors and η alone (no record built)."""
    transmitted = cat == CAT_TS or cat == CAT_TR
    for i in range(out.shape[0]):
        out[i] = _energy_of(cat, cp[i, 0], cp[i, 1], cp[i, 2], cq[i, 0], cq[i, 1], cq[i, 2],
                            eta[i] if transmitted else 1.0)


_ZERO1 = np.zeros(1)


def _lobe_arrays(lobe: Lobe, cat: str, P: int):
    """The arrays of ``lobe`` broadcast to P points as float64 views (no copies), in the order
    the compiled merge and energy take them; the fields its category does not use as zeros."""
    b, f = np.broadcast_to, np.float64

    def vec(x):
        return b(np.asarray(x, f), (P, 3))

    def sc(x, used):
        return b(np.asarray(x, f), (P,)) if used else b(_ZERO1, (P,))

    hl = cat in ("S", "R", "TS", "TR")
    tr = cat in ("TS", "TR")
    return (vec(lobe.cperp), vec(lobe.cpar), vec(lobe.normal), vec(lobe.tangent), sc(lobe.p_t, hl),
            sc(lobe.p_b, cat in ("S", "R")), sc(lobe.eta, tr), sc(lobe.fresnel_p, tr))


def _lobe_of_record(r, cat):
    lobe = Lobe(cperp=r[:, R_CPERP:R_CPERP + 3].copy(), cpar=r[:, R_CPAR:R_CPAR + 3].copy(),
                normal=r[:, R_N:R_N + 3].copy(), tangent=r[:, R_T:R_T + 3].copy())
    if cat in ("S", "R"):
        lobe.p_t, lobe.p_b = r[:, R_PT].copy(), r[:, R_PB].copy()
    elif cat in ("TS", "TR"):
        lobe.p_t, lobe.eta, lobe.fresnel_p = r[:, R_PT].copy(), r[:, R_ETA].copy(), r[:, R_FP].copy()
    return lobe


def merge_lobes(a: Lobe, b: Lobe, cat: str, P: int) -> Lobe:
    """Merge two lobes of one category: colors add (total energy kept exactly),
    cones, normals, tangents and η blend weighted by energy (the collapse's merge, per point)."""
    cp, cq, nn, tt = (np.empty((P, 3)) for _ in range(4))
    pt, pb, eta, fp = (np.empty(P) for _ in range(4))
    _merge_lobe_arrays(_CAT_ID[cat], *_lobe_arrays(a, cat, P), *_lobe_arrays(b, cat, P), cp, cq, nn, tt, pt, pb, eta,
                       fp)
    lobe = Lobe(cperp=cp, cpar=cq, normal=nn, tangent=tt)
    if cat in ("S", "R"):
        lobe.p_t, lobe.p_b = pt, pb
    elif cat in ("TS", "TR"):
        lobe.p_t, lobe.eta, lobe.fresnel_p = pt, eta, fp
    return lobe


def lobe_energy(lobe: Lobe, cat: str) -> np.ndarray:
    """View-independent energy (luminance of the average color), (P,)."""
    P = _n_points(*(np.shape(x)[0] if np.ndim(x) > 1 or x is lobe.eta else 1
                    for x in (lobe.cperp, lobe.cpar, lobe.eta) if x is not None))
    out = np.empty(P)
    _energy_lobe_arrays(_CAT_ID[cat], *_lobe_arrays(lobe, cat, P), out)
    return out


def _expand(lobe: Lobe, P: int) -> Lobe:
    """A lobe with every array over P points (contiguous float64 copies)."""
    def b(x, shape):
        return None if x is None else np.ascontiguousarray(np.broadcast_to(x, shape), dtype=np.float64)
    return Lobe(cperp=b(lobe.cperp, (P, 3)), cpar=b(lobe.cpar, (P, 3)), normal=b(lobe.normal, (P, 3)),
                tangent=b(lobe.tangent, (P, 3)), p_t=b(lobe.p_t, (P,)), p_b=b(lobe.p_b, (P,)),
                eta=b(lobe.eta, (P,)), fresnel_p=b(lobe.fresnel_p, (P,)))
