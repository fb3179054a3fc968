"""Layering: presence (``over``) and coat (``coat``) stacks collapsed to a fixed lobe budget (DESIGN §4).

A :class:`Stack` lists :class:`Layer` objects bottom to top. ``Stack.collapse``
returns one :class:`~usdsmits.model.lobes.LobeSet` with at most 1 diffuse,
2 specular and 2 reflection lobes per side (reflected, transmitted) and face,
whatever the number of layers, so lighting cost does not grow with layers.

Public: :class:`Layer`, :class:`Stack`, :data:`CAPACITY`, :func:`merge_lobes`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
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
from usdsmits.model.lobes import Lobe, LobeSet, as_unit_vectors, layer_lobes, _n_points  # noqa: E402

#: Lobe categories per face: reflected diffuse/specular/reflection, transmitted ditto.
CATEGORIES = ("D", "S", "R", "TD", "TS", "TR")
#: Capacity of each category (slots of :mod:`usdsmits.model.layout`).
CAPACITY = {"D": 1, "S": 2, "R": 2, "TD": 1, "TS": 2, "TR": 2}
_SLOTS = {"D": (LY.DIFFUSE,), "S": LY.SPECULAR, "R": LY.REFLECTION, "TD": (LY.TRANSMITTED_DIFFUSE,),
          "TS": LY.TRANSMITTED_SPECULAR, "TR": LY.REFRACTION}
_CATEGORY_OF_SLOT = {slot: cat for cat, slots in _SLOTS.items() for slot in slots}
#: Sharpness class: diffuse 0, specular 1, sharp (reflection/refraction) 2. An
#: interaction's result has the smallest class of its operands (DESIGN §4 table).
_CLASS = {"D": 0, "S": 1, "R": 2, "TD": 0, "TS": 1, "TR": 2}
_REFLECTED = ("D", "S", "R")
_TRANSMITTED = ("TD", "TS", "TR")
_LN10 = float(np.log(1.0 / K.CONE_PEAK_FRACTION))
_DIFFUSE_AVG2 = (20.0 / 21.0) ** 2
_LUM = tuple(float(x) for x in K.LUMINANCE_REC709)


def _average_color(lobe: Lobe, cat: str) -> np.ndarray:
    """Cosine-weighted hemispherical average color of a lobe (P, 3).

    Transmitted highlights seen from inside a solid (η < 1) only pass within
    the critical cone: a cosine-weighted share η² of the hemisphere; the rest
    is totally reflected.
    """
    if cat == "D":
        return lobe.cperp * _DIFFUSE_AVG2 + lobe.cpar
    if cat == "TD":
        return lobe.cperp
    avg = lobe.cperp + (lobe.cpar - lobe.cperp) / 21.0
    if cat in ("TS", "TR"):
        avg = avg * np.minimum(lobe.eta, 1.0)[:, None] ** 2
    return avg


def _trapped_reflectance(t_up: dict, P) -> np.ndarray:
    """Share of diffuse light from below that a coat sends back down (P, 3):
    its totally reflected part (outside the critical cone)."""
    out = np.zeros((P, 3))
    for cat in ("TS", "TR"):
        for lobe in t_up[cat]:
            full = lobe.cperp + (lobe.cpar - lobe.cperp) / 21.0
            out += full * (1.0 - np.minimum(lobe.eta, 1.0)[:, None] ** 2)
    return out


def lobe_energy(lobe: Lobe, cat: str) -> np.ndarray:
    """View-independent energy (luminance of the average color), (P,)."""
    return K.luminance(_average_color(lobe, cat))


def _sin2(lobe: Lobe, cat: str):
    """sin²(c/2) along tangent and bitangent of a highlight lobe."""
    p_b = lobe.p_b if cat in ("S", "R") else lobe.p_t
    return np.minimum(_LN10 / lobe.p_t, 1.0), np.minimum(_LN10 / p_b, 1.0)


def _cone_degrees(p):
    return K.exponent_to_cone(p)


def _sharpness_key(lobe: Lobe, cat: str) -> float:
    if cat in ("D", "TD"):
        return 0.0
    p_b = lobe.p_b if cat in ("S", "R") else lobe.p_t
    return float(np.mean(_cone_degrees(np.sqrt(lobe.p_t * p_b))))


def _unit(v):
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(length > 1e-12, length, 1.0)


#: _average_color's cases, by category, for the compiled combine
_AVG_KIND = {"D": 0, "TD": 1, "S": 2, "R": 2, "TS": 3, "TR": 3}


@numba.njit(cache=True, nogil=True)
def _nb_avg_lum(kind, cp, cq, eta, i):
    """luminance(_average_color(lobe, cat)) at point i (kind from :data:`_AVG_KIND`)."""
    lum = 0.0
    for c in range(3):
        if kind == 0:
            v = cp[i, c] * _DIFFUSE_AVG2 + cq[i, c]
        elif kind == 1:
            v = cp[i, c]
        else:
            v = cp[i, c] + (cq[i, c] - cp[i, c]) / 21.0
        lum += _LUM[c] * v
    if kind == 3:
        e = min(eta[i], 1.0)
        lum *= e * e
    return lum


@numba.njit(cache=True, nogil=True)
def _nb_cone(p):
    s2 = _LN10 / p
    s2 = min(max(s2, 0.0), 1.0)
    return math.degrees(2.0 * math.asin(math.sqrt(s2)))


@numba.njit(cache=True, nogil=True)
def _nb_exponent(cone):
    h = math.radians(cone) * 0.5
    s = math.sin(h)
    return _LN10 / (s * s)


@numba.njit(cache=True, nogil=True)
def _nb_combine(kind, ap, aq, an, at, a_eta, bp, bq, bn, bt, b_eta, wa, wb, cp, cq, nn, tt, k):
    """Colors, energy share k, normal and tangent of wa·a + wb·b (see :func:`_combine`)."""
    for i in range(cp.shape[0]):
        ea = wa[i] * _nb_avg_lum(kind, ap, aq, a_eta, i)
        eb = wb[i] * _nb_avg_lum(kind, bp, bq, b_eta, i)
        tot = ea + eb
        if tot > 0.0:
            ki = ea / tot
        elif wa[i] + wb[i] > 0:
            ki = wa[i] / max(wa[i] + wb[i], 1e-300)
        else:
            ki = 0.5
        k[i] = ki
        for c in range(3):
            cp[i, c] = wa[i] * ap[i, c] + wb[i] * bp[i, c]
            cq[i, c] = wa[i] * aq[i, c] + wb[i] * bq[i, c]
            nn[i, c] = ki * an[i, c] + (1.0 - ki) * bn[i, c]
        _nb_unit_row(nn, i)
        d = 0.0
        for c in range(3):
            tt[i, c] = ki * at[i, c] + (1.0 - ki) * bt[i, c]
            d += tt[i, c] * nn[i, c]
        for c in range(3):
            tt[i, c] -= d * nn[i, c]
        _nb_unit_row(tt, i)


@numba.njit(cache=True, nogil=True, inline="always")
def _nb_unit_row(v, i):
    """Row i of v divided by its length where that is above 1e-12 (as :func:`_unit`)."""
    n = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2])
    if n > 1e-12:
        for c in range(3):
            v[i, c] /= n


@numba.njit(cache=True, nogil=True)
def _nb_blend_exponent(k, pa, pb, out):
    """cone_to_exponent(k·cone(pa) + (1 − k)·cone(pb)): cone angles, not exponents, blend."""
    for i in range(out.shape[0]):
        out[i] = _nb_exponent(k[i] * _nb_cone(pa[i]) + (1.0 - k[i]) * _nb_cone(pb[i]))


def _pv(x, P, tail=()):
    """``x`` as a float64 array over P points (a broadcast view where it is shared)."""
    a = np.asarray(x, dtype=np.float64)
    return np.broadcast_to(a, (P,) + tail) if a.shape != (P,) + tail else a


def _combine(a: Lobe, b: Lobe, cat: str, wa, wb, P) -> Lobe:
    """wa·a + wb·b: colors linear; cones, normals, tangents, η weighted by energy (one compiled
    pass per point; the energy share is that of :func:`lobe_energy`)."""
    wa = _pv(wa, P)
    wb = _pv(wb, P)
    cperp, cpar = np.empty((P, 3)), np.empty((P, 3))
    normal, tangent = np.empty((P, 3)), np.empty((P, 3))
    k = np.empty(P)
    one = np.ones(P)
    a_eta = _pv(a.eta, P) if a.eta is not None else one
    b_eta = _pv(b.eta, P) if b.eta is not None else one
    _nb_combine(_AVG_KIND[cat], _pv(a.cperp, P, (3,)), _pv(a.cpar, P, (3,)), _pv(a.normal, P, (3,)),
                _pv(a.tangent, P, (3,)), a_eta, _pv(b.cperp, P, (3,)), _pv(b.cpar, P, (3,)), _pv(b.normal, P, (3,)),
                _pv(b.tangent, P, (3,)), b_eta, wa, wb, cperp, cpar, normal, tangent, k)
    out = Lobe(cperp=cperp, cpar=cpar, normal=normal, tangent=tangent)

    def blend(pa, pb):
        o = np.empty(P)
        _nb_blend_exponent(k, _pv(pa, P), _pv(pb, P), o)
        return o

    if cat in ("S", "R", "TS", "TR"):
        # cone angles (not exponents) blend: closer to a perceptual blend (notes: "Blend Visual Phenomena")
        out.p_t = blend(a.p_t, b.p_t)
        if cat in ("S", "R"):
            out.p_b = blend(a.p_b, b.p_b)
        else:
            out.eta = k * a.eta + (1 - k) * b.eta
            out.fresnel_p = blend(a.fresnel_p, b.fresnel_p)
    return out


def merge_lobes(a: Lobe, b: Lobe, cat: str, P: int) -> Lobe:
    """Merge two lobes of one category: colors add (total energy kept exactly),
    cones, normals, tangents and η blend weighted by energy."""
    return _combine(a, b, cat, 1.0, 1.0, P)


def _scaled(lobe: Lobe, w, P) -> Lobe:
    w = np.broadcast_to(np.asarray(w, dtype=np.float64), (P,))
    return Lobe(cperp=lobe.cperp * w[:, None], cpar=lobe.cpar * w[:, None], normal=lobe.normal,
                tangent=lobe.tangent, p_t=lobe.p_t, p_b=lobe.p_b, eta=lobe.eta, fresnel_p=lobe.fresnel_p)


def _expand(lobe: Lobe, P: int) -> Lobe:
    def b(x, shape):
        return None if x is None else np.ascontiguousarray(np.broadcast_to(x, shape), dtype=np.float64)
    return Lobe(cperp=b(lobe.cperp, (P, 3)), cpar=b(lobe.cpar, (P, 3)), normal=b(lobe.normal, (P, 3)),
                tangent=b(lobe.tangent, (P, 3)), p_t=b(lobe.p_t, (P,)), p_b=b(lobe.p_b, (P,)),
                eta=b(lobe.eta, (P,)), fresnel_p=b(lobe.fresnel_p, (P,)))


def _face_from_slots(slots: dict, P: int) -> dict:
    face = {cat: [] for cat in CATEGORIES}
    for slot, lobe in sorted(slots.items()):
        face[_CATEGORY_OF_SLOT[slot]].append(_expand(lobe, P))
    return face


def _to_capacity(face: dict, P: int) -> dict:
    """Sort each category sharpest first and merge the two closest cones until it fits."""
    out = {}
    for cat in CATEGORIES:
        lobes = sorted(face[cat], key=lambda l: _sharpness_key(l, cat))
        while len(lobes) > CAPACITY[cat]:
            keys = [_sharpness_key(l, cat) for l in lobes]
            i = int(np.argmin(np.diff(keys)))
            lobes[i:i + 2] = [merge_lobes(lobes[i], lobes[i + 1], cat, P)]
            lobes.sort(key=lambda l: _sharpness_key(l, cat))
        out[cat] = lobes
    return out


def _over(top: dict, below: dict, alpha, P) -> dict:
    """α·top + (1 − α)·below, slot by slot within a category."""
    out = {}
    for cat in CATEGORIES:
        a_list, b_list = top[cat], below[cat]
        merged = []
        for i in range(max(len(a_list), len(b_list))):
            a = a_list[i] if i < len(a_list) else None
            b = b_list[i] if i < len(b_list) else None
            if a is not None and b is not None:
                merged.append(_combine(a, b, cat, alpha, 1.0 - alpha, P))
            elif a is not None:
                merged.append(_scaled(a, alpha, P))
            else:
                merged.append(_scaled(b, 1.0 - alpha, P))
        out[cat] = merged
    return out


def _interact(lobes_cats, P, trapped=None):
    """One path through the interaction table: [(lobe, cat), ...] in the order light meets them.

    ``trapped`` is the coat's downward reflectance for diffuse light from
    below; a diffuse result bounces between it and the diffuse beneath, summed
    in closed form: × 1 / (1 − A·R).
    """
    cls = min(_CLASS[c] for _, c in lobes_cats)
    transmitted_result = all(c in _TRANSMITTED for _, c in lobes_cats)
    names = _TRANSMITTED if transmitted_result else _REFLECTED
    cat = names[cls]
    base, base_cat = lobes_cats[-1] if transmitted_result else next(
        (l, c) for l, c in lobes_cats if c in _REFLECTED)
    if cls == 0:
        scale = np.ones((P, 3))
        others = [(lobe, c) for lobe, c in lobes_cats if lobe is not base]
        for lobe, c in others:
            scale = scale * _average_color(lobe, c)
        energy = scale * _average_color(base, base_cat)
        if cat == "TD":
            cperp = cpar = energy
        elif others and all(c in ("TS", "TR") for _, c in others):
            # through a smooth interface both ways: the coat's Fresnel shapes the
            # diffuse (it fades at grazing, where the coat reflects everything)
            if trapped is not None and base_cat == "D":
                energy = energy / (1.0 - np.clip(_average_color(base, base_cat) * trapped, 0.0, 0.999))
            cperp = energy / _DIFFUSE_AVG2
            cpar = np.zeros((P, 3))
        elif base_cat == "D":
            cperp = base.cperp * scale
            cpar = base.cpar * scale
        else:
            cperp = np.zeros((P, 3))
            cpar = energy
        return cat, Lobe(cperp=cperp, cpar=cpar, normal=base.normal, tangent=base.tangent)
    cperp = np.ones((P, 3))
    cpar = np.ones((P, 3))
    s_t = np.zeros(P)
    s_b = np.zeros(P)
    # a lobe seen through a refracting interface above it is magnified: a cone
    # of width c inside leaves about η·c wide, so its sin²(c/2) scales by η²
    first = lobes_cats[0]
    magnify = np.ones(P)
    if not transmitted_result and first[1] in ("TS", "TR"):
        magnify = np.maximum(first[0].eta, 1.0) ** 2
    for lobe, c in lobes_cats:
        cperp = cperp * lobe.cperp
        cpar = cpar * lobe.cpar
        a, b = _sin2(lobe, c)
        if lobe is base and not transmitted_result:
            a = a * magnify
            b = b * magnify
        s_t = s_t + a
        s_b = s_b + b
    # cones only widen: sin²(c/2) adds at each pass, capped at sin²(60°)
    s_t = np.minimum(s_t, K.MAX_COAT_SIN2_HALF)
    s_b = np.minimum(s_b, K.MAX_COAT_SIN2_HALF)
    lobe = Lobe(cperp=cperp, cpar=cpar, normal=base.normal, tangent=base.tangent, p_t=_LN10 / s_t)
    if cat in ("S", "R"):
        lobe.p_b = _LN10 / s_b
    else:
        top = lobes_cats[0][0]
        lobe.p_t = _LN10 / np.sqrt(s_t * s_b)
        lobe.eta = base.eta
        lobe.fresnel_p = top.fresnel_p
    return cat, lobe


def _alive(lobe: Lobe) -> bool:
    return bool(np.any(lobe.cperp > 0.0) or np.any(lobe.cpar > 0.0))


def _coat(top: dict, t_up: dict, bottom: dict, bottom_t: dict, P) -> dict:
    """top.reflected + T↑ ⊗ bottom.reflected ⊗ T↓, and top.T ⊗ bottom.T (DESIGN §4)."""
    out = {cat: list(top[cat]) for cat in _REFLECTED}
    out.update({cat: [] for cat in _TRANSMITTED})
    downs = [(l, c) for c in _TRANSMITTED for l in top[c] if _alive(l)]
    ups = [(l, c) for c in _TRANSMITTED for l in t_up[c] if _alive(l)]
    trapped = _trapped_reflectance(t_up, P)
    for d in downs:
        for c in _REFLECTED:
            for b in bottom[c]:
                if not _alive(b):
                    continue
                for u in ups:
                    cat, lobe = _interact([d, (b, c), u], P, trapped)
                    out[cat].append(lobe)
        for c in _TRANSMITTED:
            for b in bottom_t[c]:
                if _alive(b):
                    cat, lobe = _interact([d, (b, c)], P)
                    out[cat].append(lobe)
    return out


def _collapse_faces(stack: Stack, normal, tangent, P):
    front = back = None
    for index, layer in enumerate(stack.layers):
        n = normal if layer.normal is None else as_unit_vectors(layer.normal, f"layers[{index}].normal", None)
        t = tangent if layer.tangent is None else as_unit_vectors(layer.tangent, f"layers[{index}].tangent", None)
        dn = n if layer.diffuse_normal is None else as_unit_vectors(
            layer.diffuse_normal, f"layers[{index}].diffuse_normal", None)
        f_slots, b_slots = layer_lobes(layer.params, n, dn, t, P)
        lf = _face_from_slots(f_slots, P)
        lb = _face_from_slots(b_slots, P)
        if front is None:
            front, back = lf, lb
            continue
        alpha = np.broadcast_to(layer.presence, (P,))
        if layer.mode == "over":
            new_front, new_back = lf, lb
        else:
            new_front = _to_capacity(_coat(lf, lb, front, front, P), P)
            # seen from below: the stack beneath lies on top of this layer's back face
            new_back = _to_capacity(_coat(back, front, lb, lb, P), P)
        front = _to_capacity(_over(new_front, front, alpha, P), P)
        back = _to_capacity(_over(new_back, back, alpha, P), P)
    return front, back


def _collapse(self: Stack, normal=None, tangent=None, face_normal=None, dtype=np.float32) -> LobeSet:
    """Collapse the stack to one lobe set of fixed capacity (DESIGN §4).

    Parameters
    ----------
    normal, tangent : (3,) or (N, 3), optional
        Stack normal (default +z) and tangent (default +x); layers without
        their own normals use these. Each lobe keeps the normal of the layer it
        came from.
    face_normal : optional
        Decides the face (default ``normal``).

    Returns
    -------
    LobeSet
        At most 1 diffuse, 2 specular and 2 reflection lobes per side and
        face (:data:`CAPACITY`), carrying the stack's emission and opacity.
    """
    n = as_unit_vectors(normal, "normal", (0.0, 0.0, 1.0))
    t = as_unit_vectors(tangent, "tangent", (1.0, 0.0, 0.0))
    fn = n if face_normal is None else as_unit_vectors(face_normal, "face_normal", None)
    sizes = [n.shape[0], t.shape[0], fn.shape[0], self.emissive_color.reshape(-1, 3).shape[0],
             self.opacity.reshape(-1).shape[0]]
    for layer in self.layers:
        sizes += [layer.params.n_points, layer.presence.reshape(-1).shape[0]]
        for v in (layer.normal, layer.tangent, layer.diffuse_normal):
            if v is not None:
                sizes.append(np.atleast_2d(np.asarray(v)).shape[0])
    P = _n_points(*sizes)
    front, back = _collapse_faces(self, n, t, P)
    lobes = {}
    for offset, face in ((0, front), (LY.SLOTS_PER_FACE, back)):
        for cat in CATEGORIES:
            for slot, lobe in zip(_SLOTS[cat], face[cat]):
                if _alive(lobe):
                    lobes[offset + slot] = lobe
    return LobeSet(lobes, fn, dtype=dtype, emission=self.emissive_color, opacity=self.opacity)


Stack.collapse = _collapse
