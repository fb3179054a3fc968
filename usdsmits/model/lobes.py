"""Per-layer lobes in the folded form of DESIGN §3, packed for the kernels.

Every lobe is (C⊥, C∥, cone exponent(s), normal, tangent, anisotropy): weights
that do not depend on angle are folded into the two colors, which is what lets
layering blend lobes by blending numbers (notes: "Fresnel", "BRDF Lobe
Parameters"). One layer gives 3 reflected and 3 transmitted lobes per face.

What the colors mean per kind (μ = cosine to the lobe's normal):

- diffuse: value = (C⊥·g(μo)·g(μi) + C∥)·μi/π with g(μ) = 1 − (1 − μ)⁵; C⊥ is
  the Fresnel-attenuated subsurface part (1 − r)(1 − C⊥d)²·W and C∥ the
  multiple-bounce part r·W, W = diffuseScale·color·(1 − t');
- specular / reflection: value = F(C⊥, C∥, h·wo)·G·N(μi)·N(μo)·μi;
- transmitted diffuse: value = C·|μi|/π on the far side (C⊥ = C∥ = C);
- transmitted specular / refraction: value = (C⊥ + (C∥ − C⊥)·B(μo))·cone(wi)
  with B the tabulated Schlick blend of the paired reflected lobe, so that the
  reflected and transmitted energies of a pair add to the pair's share.

The per-layer arithmetic is one compiled function on one point,
:func:`layer_point` (numba, ``nogil``, cached), on inputs packed by
:func:`pack_entries`; :func:`layer_lobes` runs it over a layer's points and the
stack collapse (:mod:`usdsmits.model.layering`) inside its own per-point loop.

Public: :class:`Lobe`, :class:`LobeSet`, :func:`lobes_from_params`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

from usdsmits.errors import SmitsError
from usdsmits.model import constants as K
from usdsmits.model import layout as L
from usdsmits.model.params import PARAM_SPECS, SmitsParams
from usdsmits.model.aniso_norm import anisotropic_table
from usdsmits.model.tables import highlight_tables

__all__ = ["Lobe", "LobeSet", "lobes_from_params", "as_unit_vectors"]


@dataclass
class Lobe:
    """One lobe of one face, arrays over P points (P = 1 broadcasts)."""

    cperp: np.ndarray  # (P, 3)
    cpar: np.ndarray  # (P, 3)
    normal: np.ndarray  # (P, 3), oriented to the front face
    tangent: np.ndarray  # (P, 3)
    p_t: np.ndarray | None = None  # (P,) highlight exponents; transmitted use p_t only
    p_b: np.ndarray | None = None
    eta: np.ndarray | None = None  # (P,) transmitted highlights: relative index (1 = thin)
    fresnel_p: np.ndarray | None = None  # (P,) transmitted highlights: exponent of the B table


def as_unit_vectors(value, name, default):
    """(P, 3) float64 unit vectors from ``value`` (or ``default``); SmitsError naming ``name``."""
    v = np.asarray(default if value is None else value, dtype=np.float64)
    if v.ndim == 1:
        v = v[None, :]
    if v.ndim != 2 or v.shape[1] != 3:
        raise SmitsError(f"{name}: expected (3,) or (N, 3) vectors, got shape {np.shape(value)}")
    if not np.all(np.isfinite(v)):
        raise SmitsError(f"{name}: NaN or infinite components")
    length = np.linalg.norm(v, axis=1)
    if np.any(length < 1e-12):
        raise SmitsError(f"{name}: zero-length vector")
    return v / length[:, None]


def _n_points(*sizes):
    n = 1
    for s in sizes:
        if s != 1:
            if n not in (1, s):
                raise SmitsError(f"arrays over {s} points do not broadcast against {n}")
            n = s
    return n


class LobeSet:
    """A collapsed set of lobes (one layer, or a whole stack), ready for the kernels.

    ``lobes`` maps a lobe id (``10·face + slot``, see :mod:`.layout`) to a
    :class:`Lobe`; missing ids are empty slots. ``face_normal`` decides which
    face a view direction sees. ``emission`` and ``opacity`` ride along for the
    tracer; they are not part of :func:`usdsmits.eval_bsdf`.

    Capacity: 1 diffuse, 2 specular, 2 reflection reflected lobes and the same
    transmitted, per face, whatever the number of layers collapsed into it.

    The kernels read the packed field array ``F`` (rows of :mod:`.layout`, a column per
    point), ``slot_row`` and ``slot_frame``. A stack collapse builds those directly
    (:meth:`from_fields`) and makes the :class:`Lobe` objects of ``lobes`` only when they are
    read.
    """

    def __init__(self, lobes: dict, face_normal, dtype=np.float32, emission=None, opacity=None):
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float32, np.float64):
            raise SmitsError(f"dtype: float32 or float64, not {self.dtype}")
        self._lobes = {int(k): v for k, v in lobes.items() if v is not None}
        self._make_lobes = self._astype = None
        self.face_normal = np.asarray(face_normal, dtype=np.float64).reshape(-1, 3)
        sizes = [self.face_normal.shape[0]]
        for lobe in self._lobes.values():
            sizes += [lobe.cperp.shape[0], lobe.normal.shape[0]]
        self.n_points = _n_points(*sizes)
        self.emission = np.zeros((1, 3)) if emission is None else np.asarray(emission, np.float64).reshape(-1, 3)
        self.opacity = np.ones(1) if opacity is None else np.asarray(opacity, np.float64).reshape(-1)
        self._pack()

    @classmethod
    def from_fields(cls, F, slot_row, slot_frame, face_normal, dtype=np.float32, emission=None, opacity=None,
                    lobes=None, astype=None):
        """A lobe set from a packed field array (what a stack collapse builds). ``lobes`` and
        ``astype``: callables that make the :class:`Lobe` dict and a copy in another dtype."""
        self = cls.__new__(cls)
        self.dtype = np.dtype(dtype)
        self._lobes = None
        self._make_lobes = lobes
        self._astype = astype
        self.face_normal = face_normal
        self.n_points = F.shape[1]
        self.emission = np.zeros((1, 3)) if emission is None else np.asarray(emission, np.float64).reshape(-1, 3)
        self.opacity = np.ones(1) if opacity is None else np.asarray(opacity, np.float64).reshape(-1)
        self.F = F
        self.slot_row = slot_row
        self.slot_frame = slot_frame
        self.norm_table, self.fresnel_table, self.aniso_table = _grids(self.dtype)
        return self

    @property
    def lobes(self) -> dict:
        if self._lobes is None:
            self._lobes = self._make_lobes()
        return self._lobes

    @lobes.setter
    def lobes(self, value):
        self._lobes = value

    def _pack(self):
        tables = highlight_tables()
        aniso = anisotropic_table()
        P = self.n_points
        rows = [np.broadcast_to(self.face_normal, (P, 3)).T]
        n_rows = L.FACE_ROWS
        slot_row = np.full(L.N_SLOTS, -1, dtype=np.int32)
        slot_frame = np.full(L.N_SLOTS, -1, dtype=np.int32)
        frames: list[tuple[np.ndarray, np.ndarray, int]] = []
        for lobe_id in sorted(self._lobes):
            lobe = self._lobes[lobe_id]
            kind = L.SLOT_KIND[lobe_id % L.SLOTS_PER_FACE]
            frame_row = None
            for n_arr, t_arr, r in frames:
                if (n_arr is lobe.normal or np.array_equal(n_arr, lobe.normal)) and (
                        t_arr is lobe.tangent or np.array_equal(t_arr, lobe.tangent)):
                    frame_row = r
                    break
            if frame_row is None:
                frame_row = n_rows
                frames.append((lobe.normal, lobe.tangent, frame_row))
                rows.append(np.broadcast_to(lobe.normal, (P, 3)).T)
                rows.append(np.broadcast_to(lobe.tangent, (P, 3)).T)
                n_rows += L.FRAME_ROWS
            block = np.zeros((L.FIELDS_PER_SLOT, P))
            block[0:3] = np.broadcast_to(lobe.cperp, (P, 3)).T
            block[3:6] = np.broadcast_to(lobe.cpar, (P, 3)).T
            if kind == L.KIND_HIGHLIGHT:
                block[L.F_P_T] = lobe.p_t
                block[L.F_P_B] = lobe.p_b
                # reflected highlights (η is unused): isotropic lobes store their row of
                # the isotropic table twice; anisotropic ones the row coordinate and the
                # signed anisotropy of the anisotropic table (usdsmits.model.aniso_norm)
                iso_coord = _table_coord(tables, lobe.p_t)
                a_coord, b_signed = aniso.coords(lobe.p_t, lobe.p_b)
                aniso_lobe = np.broadcast_to(lobe.p_t != lobe.p_b, (P,))
                block[L.F_TABLE] = np.where(aniso_lobe, a_coord, iso_coord)
                block[L.F_ETA] = np.where(aniso_lobe, b_signed, iso_coord)
            elif kind == L.KIND_TRANSMITTED_HIGHLIGHT:
                block[L.F_P_T] = lobe.p_t
                block[L.F_P_B] = lobe.p_t
                block[L.F_ETA] = lobe.eta
                block[L.F_TABLE] = _table_coord(tables, lobe.fresnel_p)
            slot_row[lobe_id] = n_rows
            slot_frame[lobe_id] = frame_row
            rows.append(block)
            n_rows += L.FIELDS_PER_SLOT
        self.F = np.ascontiguousarray(np.concatenate(rows, axis=0), dtype=self.dtype)
        self.slot_row = slot_row
        self.slot_frame = slot_frame
        self.norm_table, self.fresnel_table, self.aniso_table = _grids(self.dtype)

    def astype(self, dtype) -> "LobeSet":
        if self._astype is not None:
            return self._astype(dtype)
        return LobeSet(self.lobes, self.face_normal, dtype=dtype, emission=self.emission, opacity=self.opacity)

    def kernel_args(self):
        return (self.F, self.slot_row, self.slot_frame, self.norm_table, self.fresnel_table, self.aniso_table)

    def active(self):
        """Names of the occupied lobe ids."""
        return [L.LOBE_NAMES[i] for i in range(L.N_SLOTS) if self.slot_row[i] >= 0]

    def __repr__(self):
        return f"LobeSet(points={self.n_points}, lobes={self.active()}, dtype={self.dtype.name})"


@lru_cache(maxsize=None)
def _grids(dtype):
    """(norm, fresnel, aniso) tables in ``dtype``, converted once per process and shared by
    every lobe set (the kernels only read them)."""
    norm, fresnel, _, _ = highlight_tables().grid(dtype)
    return norm, fresnel, anisotropic_table().grid(dtype)


def _table_coord(tables, p):
    return (np.log(np.asarray(p, dtype=np.float64)) - tables.log_p_min) / tables.log_p_step


def lobes_from_params(params: SmitsParams, normal=None, tangent=None, diffuse_normal=None,
                      face_normal=None, dtype=np.float32) -> LobeSet:
    """The lobes of one layer (DESIGN §3, "Reflected lobes", "Transmitted lobes").

    Parameters
    ----------
    params : SmitsParams
    normal, tangent, diffuse_normal : (3,) or (N, 3), optional
        World-space unit vectors: the highlight normal (default +z), the
        anisotropy tangent (default +x, made orthogonal to the normal and
        rotated by ``anisotropy_rotation`` turns) and the diffuse normal
        (default: ``normal``).
    face_normal : (3,) or (N, 3), optional
        Decides which face a view direction sees (default ``normal``); the
        tracer passes the geometric normal here when normals are bumped.
    dtype : float32 (default) or float64

    Returns
    -------
    LobeSet
        Front face: the layer as given. Back face: the same layer seen from the
        other side, normals flipped; when ``thin`` is false η inverts there, so
        refraction beyond the critical angle turns into total reflection.
    """
    if not isinstance(params, SmitsParams):
        raise SmitsError(f"params: expected SmitsParams, got {type(params).__name__}")
    n = as_unit_vectors(normal, "normal", (0.0, 0.0, 1.0))
    dn = n if diffuse_normal is None else as_unit_vectors(diffuse_normal, "diffuse_normal", None)
    t_in = as_unit_vectors(tangent, "tangent", (1.0, 0.0, 0.0))
    fn = n if face_normal is None else as_unit_vectors(face_normal, "face_normal", None)
    P = _n_points(params.n_points, n.shape[0], dn.shape[0], t_in.shape[0], fn.shape[0])
    front, back = layer_lobes(params, n, dn, t_in, P)
    lobes = dict(front)
    lobes.update({L.SLOTS_PER_FACE + k: v for k, v in back.items()})
    return LobeSet(lobes, fn, dtype=dtype)


# --- one layer's lobes, compiled, one point at a time ------------------------------------------
#
# The per-layer arithmetic of DESIGN §3 lives once, in :func:`layer_point`, a numba function on
# one point. :func:`layer_lobes` runs it over the points of a layer; the stack collapse
# (:mod:`usdsmits.model.layering`) calls it inside its own per-point loop. Parameters arrive
# packed: every input of a layer is an *entry* of one flat float64 buffer (``buf``), found at
# ``off[e]`` with stride ``strd[e]`` per point (0 when the input is shared by all points;
# :func:`pack_entries` builds them).

#: Lobe categories of a face, in the order the records and the collapse use: reflected
#: diffuse / specular / reflection, transmitted diffuse / specular / refraction.
CAT_D, CAT_S, CAT_R, CAT_TD, CAT_TS, CAT_TR = range(6)
N_CATS = 6
#: Slot of a face that holds a category's first lobe (the second, if any, is the next slot).
CAT_FIRST_SLOT = (L.DIFFUSE, L.SPECULAR[0], L.REFLECTION[0], L.TRANSMITTED_DIFFUSE, L.TRANSMITTED_SPECULAR[0],
                  L.REFRACTION[0])

# A lobe record: one lobe at one point (float64). Reflected highlights use p_t, p_b; transmitted
# ones p_t (p_b = p_t), η and the exponent of their Fresnel table; diffuse lobes only the colors
# and the frame. The fields from SCRATCH on are the collapse's caches, NaN until computed: the
# cone angle (degrees) of the geometric mean exponent, and those of p_t, p_b and the Fresnel
# exponent.
R_CPERP, R_CPAR, R_PT, R_PB, R_ETA, R_FP, R_N, R_T = 0, 3, 6, 7, 8, 9, 10, 13
R_SCRATCH = R_CONE = 16
R_CT, R_CB, R_CF = 17, 18, 19
N_REC = 20

# Entries of one layer in the packed buffer: the SmitsParams fields in PARAM_SPECS order, then
# presence and the layer's three optional vectors (an absent one has size 0).
E_COLOR, E_ROUGHNESS, E_METALLIC, E_DIFFUSE_SCALE, E_SPECULAR_SCALE, E_REFLECTION_SCALE = range(6)
E_SPECULAR_TINT, E_REFLECTION_TINT, E_SPECULAR_SIZE, E_REFLECTION_SIZE = range(6, 10)
E_FRESNEL_NORMAL_SCALE, E_FRESNEL_GRAZING_SCALE, E_ANISOTROPY, E_ANISOTROPY_ROTATION = range(10, 14)
E_TRANSMISSION, E_TRANSMISSION_COLOR, E_THIN = range(14, 17)
E_DIFFUSE_TRANSMISSION_SCALE, E_SPECULAR_TRANSMISSION_SCALE, E_REFRACTION_SCALE = range(17, 20)
E_PRESENCE, E_NORMAL, E_TANGENT, E_DIFFUSE_NORMAL = range(20, 24)
ENTRIES_PER_LAYER = 24
PARAM_NAMES = tuple(spec.name for spec in PARAM_SPECS)
#: Components per point of each entry of a layer.
ENTRY_COMPS = tuple(3 if spec.kind == "color" else 1 for spec in PARAM_SPECS) + (1, 3, 3, 3)
assert PARAM_NAMES.index("transmission_color") == E_TRANSMISSION_COLOR and len(PARAM_NAMES) == E_PRESENCE

_LN10 = float(np.log(1.0 / K.CONE_PEAK_FRACTION))
_DEG = float(np.pi / 180.0)
_P_LO = float(K.cone_to_exponent(K.CONE_MAX_DEGREES))  # the anisotropic exponents' clip range
_P_HI = float(K.cone_to_exponent(K.CONE_MIN_DEGREES))
_F0 = float(K.DIELECTRIC_REFLECTANCE)
_STRETCH = float(K.ANISOTROPY_STRETCH)
_FADE_LO, _FADE_HI = (float(x) for x in K.REFLECTION_FADE)
_SPEC_A, _SPEC_B = (float(x) for x in K.SPECULAR_CONE)
_REFL_A, _REFL_B = (float(x) for x in K.REFLECTION_CONE)
_CONE_MIN, _CONE_MAX = float(K.CONE_MIN_DEGREES), float(K.CONE_MAX_DEGREES)
_LUM = tuple(float(x) for x in K.LUMINANCE_REC709)
_TWO_PI = 2.0 * float(np.pi)
_jit = dict(cache=True, nogil=True, error_model="numpy")
_inline = dict(cache=True, nogil=True, error_model="numpy", inline="always")  # tiny helpers only


@intrinsic
def unmanaged(typingctx, arr):
    """A view of ``arr`` without a reference count, for the hot loops of compiled code: passing
    it to another compiled function costs no atomic reference counting. The caller keeps ``arr``
    alive (an argument of the enclosing function is)."""
    def codegen(context, builder, sig, args):
        src = make_array(arr)(context, builder, value=args[0])
        dst = make_array(arr)(context, builder)
        populate_array(dst, data=src.data, shape=src.shape, strides=src.strides, itemsize=src.itemsize,
                       meminfo=None)
        return dst._getvalue()
    return arr(arr), codegen


def pack_entries(arrays, shared=frozenset()):
    """(buf, meta) of a list of entry arrays (None: absent): one float64 buffer, and per entry
    (size, kind, position): kind 0 stored among the small arrays at the buffer's start, 1
    among the larger ones after them, 2 the same array object as the earlier entry at
    ``position`` (looked for among the entry indices in ``shared``; stored once)."""
    small = []
    large = []
    meta = []
    put, put_all, add, note = small.append, small.extend, large.append, meta.extend
    at = 0
    seen = {}
    for e, a in enumerate(arrays):
        if a is None:
            note((0, 0, 0))
            continue
        s = a.size
        if e in shared:
            first = seen.setdefault(id(a), e)
            if first != e:
                note((s, 2, first))
                continue
        if s == 1:
            note((1, 0, len(small)))
            put(a.item())
        elif s <= 3:
            note((s, 0, len(small)))
            put_all(a.tolist() if a.ndim == 1 else a.ravel().tolist())
        else:
            note((s, 1, at))
            add(a)
            at += s
    head = np.array(small, dtype=np.float64)
    buf = np.concatenate([head] + large, axis=None).astype(np.float64, copy=False) if large else head
    return buf, np.fromiter(meta, dtype=np.int64, count=len(meta)).reshape(-1, 3)


def layer_entries(params: SmitsParams, presence=None, normal=None, tangent=None, diffuse_normal=None):
    """The entry arrays of one layer (see :data:`ENTRIES_PER_LAYER`)."""
    d = params.__dict__
    return [d[name] for name in PARAM_NAMES] + [presence, normal, tangent, diffuse_normal]


@numba.njit(**_jit)
def entry_table(meta, comps, P, off, strd):
    """Offsets and per-point strides of entries packed by :func:`pack_entries`; an entry of
    neither 1 nor P points gets stride −1 (the caller has checked the point counts, so this
    does not happen)."""
    n = meta.shape[0]
    head = 0
    for e in range(n):
        if meta[e, 1] == 0:
            head += meta[e, 0]
    for e in range(n):
        c = comps[e]
        s = meta[e, 0]
        if s == 0 or s == c:
            strd[e] = 0
        elif s == c * P:
            strd[e] = c
        else:
            strd[e] = -1
        if meta[e, 1] == 0:
            off[e] = meta[e, 2]
        elif meta[e, 1] == 1:
            off[e] = head + meta[e, 2]
    for e in range(n):
        if meta[e, 1] == 2:
            off[e] = off[meta[e, 2]]


@numba.njit(**_inline)
def _val(buf, off, strd, e, i, c):
    return buf[off[e] + strd[e] * i + c]


@numba.njit(**_jit)
def cone_to_exponent(cone_degrees):
    """p(c) = ln 10 / sin²(c/2), c in degrees (as :func:`usdsmits.model.constants.cone_to_exponent`)."""
    s = math.sin(cone_degrees * _DEG * 0.5)
    return _LN10 / (s * s)


@numba.njit(**_jit)
def exponent_to_cone(p):
    """Inverse of :func:`cone_to_exponent`, degrees (as :func:`usdsmits.model.constants.exponent_to_cone`)."""
    s2 = min(max(_LN10 / p, 0.0), 1.0)
    return math.degrees(2.0 * math.asin(math.sqrt(s2)))


@numba.njit(**_jit)
def orthonormal_tangent(nx, ny, nz, tx, ty, tz, angle):
    """``t`` made orthogonal to the unit normal ``n`` (any perpendicular when parallel) and
    rotated by ``angle`` radians about it."""
    d = tx * nx + ty * ny + tz * nz
    ux, uy, uz = tx - d * nx, ty - d * ny, tz - d * nz
    length = math.sqrt(ux * ux + uy * uy + uz * uz)
    if length < 1e-6:
        ax, ay, az = (1.0, 0.0, 0.0) if abs(nx) < 0.9 else (0.0, 1.0, 0.0)
        d = ax * nx + ay * ny + az * nz
        ux, uy, uz = ax - d * nx, ay - d * ny, az - d * nz
        length = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / length, uy / length, uz / length
    if angle != 0.0:
        bx, by, bz = ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux
        c = math.cos(angle)
        s = math.sin(angle)
        ux, uy, uz = c * ux + s * bx, c * uy + s * by, c * uz + s * bz
    return ux, uy, uz


@numba.njit(**_jit)
def _anisotropic(p, a):
    k = 1.0 - _STRETCH * abs(a)
    wide = p * k
    narrow = p / k
    p_t, p_b = (wide, narrow) if a >= 0.0 else (narrow, wide)
    return min(max(p_t, _P_LO), _P_HI), min(max(p_b, _P_LO), _P_HI)


@numba.njit(**_jit)
def layer_frames(rec, n, dn, has_dn, t_in, angle):
    """Frames of a layer's six lobe records: the highlights' (normal ``n``, tangent ``t_in``
    made orthogonal to it and rotated by ``angle`` radians), the diffuse lobes' (``dn``; its
    tangent unrotated when ``has_dn``, else the highlights' frame)."""
    tx, ty, tz = orthonormal_tangent(n[0], n[1], n[2], t_in[0], t_in[1], t_in[2], angle)
    if has_dn:
        dtx, dty, dtz = orthonormal_tangent(dn[0], dn[1], dn[2], t_in[0], t_in[1], t_in[2], 0.0)
    else:
        dtx, dty, dtz = tx, ty, tz
    set_frames(rec, n[0], n[1], n[2], tx, ty, tz, dn[0], dn[1], dn[2], dtx, dty, dtz)


@numba.njit(**_inline)
def set_frames(rec, nx, ny, nz, tx, ty, tz, dnx, dny, dnz, dtx, dty, dtz):
    """The frames of :func:`layer_frames` from unit normals and orthonormal tangents."""
    for cat in range(N_CATS):
        if cat == CAT_D or cat == CAT_TD:
            rec[cat, R_N], rec[cat, R_N + 1], rec[cat, R_N + 2] = dnx, dny, dnz
            rec[cat, R_T], rec[cat, R_T + 1], rec[cat, R_T + 2] = dtx, dty, dtz
        else:
            rec[cat, R_N], rec[cat, R_N + 1], rec[cat, R_N + 2] = nx, ny, nz
            rec[cat, R_T], rec[cat, R_T + 1], rec[cat, R_T + 2] = tx, ty, tz


@numba.njit(**_jit)
def layer_angle(buf, off, strd, e0, i):
    """The anisotropy rotation of a layer at point ``i``, radians."""
    return _TWO_PI * _val(buf, off, strd, e0 + E_ANISOTROPY_ROTATION, i, 0)


@numba.njit(**_jit)
def layer_point(buf, off, strd, e0, i, n, dn, has_dn, t_in, rec, alive):
    """The six front lobes of one layer at point ``i`` (DESIGN §3, "Reflected lobes",
    "Transmitted lobes") as records ``rec[cat]`` (:data:`N_REC` fields), ``alive[cat]`` true
    where a lobe has any color above 0.

    ``e0``: the layer's first entry; ``n``, ``dn``, ``t_in``: unit highlight normal, diffuse
    normal and tangent (3,); ``has_dn``: the diffuse normal is the layer's own (its tangent is
    then ``t_in`` made orthogonal to it, unrotated). The back face has the same lobes with η
    inverted. Only the frames depend on the vectors (:func:`layer_frames`).
    """
    layer_colors(buf, off, strd, e0, i, rec, alive)
    layer_frames(rec, n, dn, has_dn, t_in, layer_angle(buf, off, strd, e0, i))


@numba.njit(**_jit)
def layer_colors(buf, off, strd, e0, i, rec, alive):
    """Everything of :func:`layer_point` but the frames."""
    rho = _val(buf, off, strd, e0 + E_ROUGHNESS, i, 0)
    m = _val(buf, off, strd, e0 + E_METALLIC, i, 0)
    r = rho * rho
    x = min(max((rho - _FADE_LO) / (_FADE_HI - _FADE_LO), 0.0), 1.0)
    w = 1.0 - x * x * (3.0 - 2.0 * x)
    t_share = _val(buf, off, strd, e0 + E_TRANSMISSION, i, 0) * (1.0 - m)

    f0 = _F0 * _val(buf, off, strd, e0 + E_FRESNEL_NORMAL_SCALE, i, 0)
    c_par_s = _val(buf, off, strd, e0 + E_FRESNEL_GRAZING_SCALE, i, 0)
    c_perp_d = min(max(f0 * (1.0 - m) + m, 0.0), 1.0)
    rho_s = _val(buf, off, strd, e0 + E_SPECULAR_SIZE, i, 0)
    rho_r = _val(buf, off, strd, e0 + E_REFLECTION_SIZE, i, 0)
    p_spec = cone_to_exponent(min(max((_SPEC_A + _SPEC_B * rho) * rho_s, _CONE_MIN), _CONE_MAX))
    p_refl = cone_to_exponent(min(max((_REFL_A + _REFL_B * rho) * rho_r, _CONE_MIN), _CONE_MAX))
    a = _val(buf, off, strd, e0 + E_ANISOTROPY, i, 0)
    spec_t, spec_b = _anisotropic(p_spec, a)
    refl_t, refl_b = _anisotropic(p_refl, a)

    spec_w = (1.0 - r) * (1.0 - w) * _val(buf, off, strd, e0 + E_SPECULAR_SCALE, i, 0)
    refl_w = (1.0 - r) * w * _val(buf, off, strd, e0 + E_REFLECTION_SCALE, i, 0)
    diff_w = _val(buf, off, strd, e0 + E_DIFFUSE_SCALE, i, 0) * (1.0 - t_share)
    d_perp = (1.0 - r) * ((1.0 - c_perp_d) * (1.0 - c_perp_d))
    td_w = r * _val(buf, off, strd, e0 + E_DIFFUSE_TRANSMISSION_SCALE, i, 0)
    ts_w = (1.0 - r) * (1.0 - w) * _val(buf, off, strd, e0 + E_SPECULAR_TRANSMISSION_SCALE, i, 0)
    tr_w = (1.0 - r) * w * _val(buf, off, strd, e0 + E_REFRACTION_SCALE, i, 0)
    comp_par = max(1.0 - c_par_s, 0.0)
    lum = 0.0
    for c in range(3):
        color = _val(buf, off, strd, e0 + E_COLOR, i, c)
        c_perp_s = min(max(f0 * (1.0 - m) + color * m, 0.0), 1.0)
        lum += _LUM[c] * c_perp_s
        dw = diff_w * color
        rec[CAT_D, R_CPERP + c] = dw * d_perp
        rec[CAT_D, R_CPAR + c] = dw * r
        sw = spec_w * _val(buf, off, strd, e0 + E_SPECULAR_TINT, i, c)
        rec[CAT_S, R_CPERP + c] = sw * c_perp_s
        rec[CAT_S, R_CPAR + c] = sw * c_par_s
        rw = refl_w * _val(buf, off, strd, e0 + E_REFLECTION_TINT, i, c)
        rec[CAT_R, R_CPERP + c] = rw * c_perp_s
        rec[CAT_R, R_CPAR + c] = rw * c_par_s
        through = t_share * _val(buf, off, strd, e0 + E_TRANSMISSION_COLOR, i, c)
        td = through * td_w
        rec[CAT_TD, R_CPERP + c] = td
        rec[CAT_TD, R_CPAR + c] = td
        ts = through * ts_w
        rec[CAT_TS, R_CPERP + c] = ts * (1.0 - c_perp_s)
        rec[CAT_TS, R_CPAR + c] = ts * comp_par
        tr = through * tr_w
        rec[CAT_TR, R_CPERP + c] = tr * (1.0 - c_perp_s)
        rec[CAT_TR, R_CPAR + c] = tr * comp_par
    if _val(buf, off, strd, e0 + E_THIN, i, 0) != 0.0:
        eta = 1.0
    else:
        # η = (1 + √F0)/(1 − √F0), F0 = min(luminance(C⊥s), 0.9)
        s = math.sqrt(max(min(lum, 0.9), 0.0))
        eta = (1.0 + s) / (1.0 - s)
    for cat in range(N_CATS):
        rec[cat, R_PT] = 0.0
        rec[cat, R_PB] = 0.0
        rec[cat, R_ETA] = 1.0
        rec[cat, R_FP] = 0.0
        rec[cat, R_CT] = np.nan
        rec[cat, R_CB] = np.nan
        rec[cat, R_CF] = np.nan
    rec[CAT_S, R_PT] = spec_t
    rec[CAT_S, R_PB] = spec_b
    rec[CAT_R, R_PT] = refl_t
    rec[CAT_R, R_PB] = refl_b
    rec[CAT_TS, R_PT] = p_spec
    rec[CAT_TS, R_PB] = p_spec
    rec[CAT_TS, R_ETA] = eta
    rec[CAT_TS, R_FP] = p_spec
    rec[CAT_TR, R_PT] = p_refl
    rec[CAT_TR, R_PB] = p_refl
    rec[CAT_TR, R_ETA] = eta
    rec[CAT_TR, R_FP] = p_refl
    for cat in range(N_CATS):
        live = False
        for c in range(6):
            if rec[cat, R_CPERP + c] > 0.0:
                live = True
        alive[cat] = live


@numba.njit(**_jit)
def _layer_points(buf, off, strd, P, has_dn, out, alive_any):
    """:func:`layer_point` over P points into ``out`` (P, 6, N_REC); the entries' vectors are unit."""
    rec = np.empty((N_CATS, N_REC))
    alive = np.zeros(N_CATS, dtype=np.bool_)
    n = np.empty(3)
    dn = np.empty(3)
    t = np.empty(3)
    for i in range(P):
        for c in range(3):
            n[c] = _val(buf, off, strd, E_NORMAL, i, c)
            t[c] = _val(buf, off, strd, E_TANGENT, i, c)
            dn[c] = _val(buf, off, strd, E_DIFFUSE_NORMAL, i, c) if has_dn else n[c]
        layer_point(buf, off, strd, 0, i, n, dn, has_dn, t, rec, alive)
        for cat in range(N_CATS):
            for f in range(N_REC):
                out[i, cat, f] = rec[cat, f]
            if alive[cat]:
                alive_any[cat] = True


def layer_lobes(params: SmitsParams, n, dn, t_in, P):
    """Front and back lobes of one layer as {slot: Lobe} dicts (float64 arrays over P points).

    ``n``, ``dn``, ``t_in``: unit vectors (3,) or (P, 3): the highlight normal, the diffuse
    normal (``dn is n`` when the layer has none of its own) and the tangent. A lobe that is
    black at every point is left out. The values are those :func:`layer_point` computes, the
    function the stack collapse runs per point.
    """
    has_dn = dn is not n
    buf, meta = pack_entries(layer_entries(params, None, n, t_in, dn if has_dn else None))
    comps = _LAYER_COMPS
    off = np.empty(meta.shape[0], dtype=np.int64)
    strd = np.empty(meta.shape[0], dtype=np.int64)
    entry_table(meta, comps, P, off, strd)
    out = np.empty((P, N_CATS, N_REC))
    alive = np.zeros(N_CATS, dtype=np.bool_)
    _layer_points(buf, off, strd, P, has_dn, out, alive)
    front, back = {}, {}
    for cat in range(N_CATS):
        if not alive[cat]:
            continue
        r = out[:, cat]
        lobe = Lobe(cperp=np.ascontiguousarray(r[:, R_CPERP:R_CPERP + 3]),
                    cpar=np.ascontiguousarray(r[:, R_CPAR:R_CPAR + 3]),
                    normal=np.ascontiguousarray(r[:, R_N:R_N + 3]), tangent=np.ascontiguousarray(r[:, R_T:R_T + 3]))
        if cat in (CAT_S, CAT_R):
            lobe.p_t, lobe.p_b = r[:, R_PT].copy(), r[:, R_PB].copy()
        elif cat in (CAT_TS, CAT_TR):
            lobe.p_t, lobe.eta, lobe.fresnel_p = r[:, R_PT].copy(), r[:, R_ETA].copy(), r[:, R_FP].copy()
        slot = CAT_FIRST_SLOT[cat]
        front[slot] = lobe
        back[slot] = lobe if lobe.eta is None else dataclasses.replace(lobe, eta=1.0 / lobe.eta)
    return front, back


_LAYER_COMPS = np.array(ENTRY_COMPS, dtype=np.int64)


#: p_t = p_b = Fresnel exponent of a slot at a point where it holds no lobe (its colors are 0);
#: any exponent of the tables' range would do.
P_EMPTY = float(K.cone_to_exponent(30.0))
