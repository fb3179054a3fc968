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

Public: :class:`Lobe`, :class:`LobeSet`, :func:`lobes_from_params`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model import constants as K
from usdsmits.model import layout as L
from usdsmits.model.params import SmitsParams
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


def _orthonormal_tangent(normal, tangent, rotation_turns):
    t = tangent - np.sum(tangent * normal, axis=1, keepdims=True) * normal
    length = np.linalg.norm(t, axis=1)
    bad = length < 1e-6
    if np.any(bad):
        # tangent parallel to the normal: any perpendicular will do
        alt = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        alt = alt - np.sum(alt * normal, axis=1, keepdims=True) * normal
        t = np.where(bad[:, None], alt, t)
        length = np.linalg.norm(t, axis=1)
    t = t / length[:, None]
    angle = 2.0 * np.pi * np.asarray(rotation_turns, dtype=np.float64)
    if np.any(angle != 0.0):
        b = np.cross(normal, t)
        c = np.cos(angle)[..., None] if np.ndim(angle) else np.cos(angle)
        s = np.sin(angle)[..., None] if np.ndim(angle) else np.sin(angle)
        t = c * t + s * b
    return t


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
    """

    def __init__(self, lobes: dict, face_normal, dtype=np.float32, emission=None, opacity=None):
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float32, np.float64):
            raise SmitsError(f"dtype: float32 or float64, not {self.dtype}")
        self.lobes = {int(k): v for k, v in lobes.items() if v is not None}
        self.face_normal = np.asarray(face_normal, dtype=np.float64).reshape(-1, 3)
        sizes = [self.face_normal.shape[0]]
        for lobe in self.lobes.values():
            sizes += [lobe.cperp.shape[0], lobe.normal.shape[0]]
        self.n_points = _n_points(*sizes)
        self.emission = np.zeros((1, 3)) if emission is None else np.asarray(emission, np.float64).reshape(-1, 3)
        self.opacity = np.ones(1) if opacity is None else np.asarray(opacity, np.float64).reshape(-1)
        self._pack()

    def _pack(self):
        tables = highlight_tables()
        aniso = anisotropic_table()
        P = self.n_points
        rows = [np.broadcast_to(self.face_normal, (P, 3)).T]
        n_rows = L.FACE_ROWS
        slot_row = np.full(L.N_SLOTS, -1, dtype=np.int32)
        slot_frame = np.full(L.N_SLOTS, -1, dtype=np.int32)
        frames: list[tuple[np.ndarray, np.ndarray, int]] = []
        for lobe_id in sorted(self.lobes):
            lobe = self.lobes[lobe_id]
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
        self.norm_table, self.fresnel_table, _, _ = tables.grid(self.dtype)
        self.aniso_table = aniso.grid(self.dtype)

    def astype(self, dtype) -> "LobeSet":
        return LobeSet(self.lobes, self.face_normal, dtype=dtype, emission=self.emission, opacity=self.opacity)

    def kernel_args(self):
        return (self.F, self.slot_row, self.slot_frame, self.norm_table, self.fresnel_table, self.aniso_table)

    def active(self):
        """Names of the occupied lobe ids."""
        return [L.LOBE_NAMES[i] for i in sorted(self.lobes)]

    def __repr__(self):
        return f"LobeSet(points={self.n_points}, lobes={self.active()}, dtype={self.dtype.name})"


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


def layer_lobes(params: SmitsParams, n, dn, t_in, P):
    """Front and back lobes of one layer as {slot: Lobe} dicts (float64)."""
    b = params.broadcast(P)
    rho = b["roughness"]
    m = b["metallic"]
    color = b["color"]
    r = rho * rho
    w = K.reflection_weight(rho)
    t_share = b["transmission"] * (1.0 - m)

    n = np.broadcast_to(n, (P, 3))
    dn = np.broadcast_to(dn, (P, 3))
    tangent = _orthonormal_tangent(n, np.broadcast_to(t_in, (P, 3)), b["anisotropy_rotation"])
    d_tangent = tangent if dn is n else _orthonormal_tangent(dn, np.broadcast_to(t_in, (P, 3)), 0.0)

    f0 = K.DIELECTRIC_REFLECTANCE * b["fresnel_normal_scale"]
    c_perp_s = np.clip(f0[:, None] * (1.0 - m[:, None]) + color * m[:, None], 0.0, 1.0)
    c_par_s = np.repeat(b["fresnel_grazing_scale"][:, None], 3, axis=1)
    c_perp_d = np.clip(f0 * (1.0 - m) + m, 0.0, 1.0)

    p_spec = K.cone_to_exponent(K.specular_cone_degrees(rho, b["specular_size"]))
    p_refl = K.cone_to_exponent(K.reflection_cone_degrees(rho, b["reflection_size"]))
    spec_t, spec_b = K.anisotropic_exponents(p_spec, b["anisotropy"])
    refl_t, refl_b = K.anisotropic_exponents(p_refl, b["anisotropy"])

    spec_w = ((1.0 - r) * (1.0 - w) * b["specular_scale"])[:, None] * b["specular_tint"]
    refl_w = ((1.0 - r) * w * b["reflection_scale"])[:, None] * b["reflection_tint"]
    diffuse_w = (b["diffuse_scale"] * (1.0 - t_share))[:, None] * color
    through = t_share[:, None] * b["transmission_color"]

    front = {}
    front[L.DIFFUSE] = Lobe(cperp=diffuse_w * ((1.0 - r) * (1.0 - c_perp_d) ** 2)[:, None],
                            cpar=diffuse_w * r[:, None], normal=dn, tangent=d_tangent)
    front[L.SPECULAR[0]] = Lobe(cperp=spec_w * c_perp_s, cpar=spec_w * c_par_s, normal=n, tangent=tangent,
                                p_t=spec_t, p_b=spec_b)
    front[L.REFLECTION[0]] = Lobe(cperp=refl_w * c_perp_s, cpar=refl_w * c_par_s, normal=n, tangent=tangent,
                                  p_t=refl_t, p_b=refl_b)

    eta = np.where(b["thin"], 1.0, _refractive_index(c_perp_s))
    comp_perp = 1.0 - c_perp_s
    comp_par = np.clip(1.0 - c_par_s, 0.0, None)
    td = through * (r * b["diffuse_transmission_scale"])[:, None]
    ts = through * ((1.0 - r) * (1.0 - w) * b["specular_transmission_scale"])[:, None]
    tr = through * ((1.0 - r) * w * b["refraction_scale"])[:, None]
    front[L.TRANSMITTED_DIFFUSE] = Lobe(cperp=td, cpar=td, normal=dn, tangent=d_tangent)
    front[L.TRANSMITTED_SPECULAR[0]] = Lobe(cperp=ts * comp_perp, cpar=ts * comp_par, normal=n, tangent=tangent,
                                            p_t=p_spec, eta=eta, fresnel_p=p_spec)
    front[L.REFRACTION[0]] = Lobe(cperp=tr * comp_perp, cpar=tr * comp_par, normal=n, tangent=tangent,
                                  p_t=p_refl, eta=eta, fresnel_p=p_refl)
    front = {k: v for k, v in front.items() if np.any(v.cperp > 0.0) or np.any(v.cpar > 0.0)}
    back = {}
    for k, lobe in front.items():
        if lobe.eta is not None:
            lobe = dataclasses.replace(lobe, eta=1.0 / lobe.eta)
        back[k] = lobe
    return front, back


def _refractive_index(c_perp_s):
    """η = (1 + √F0)/(1 − √F0) with F0 = min(luminance(C⊥s), 0.9) (DESIGN §3)."""
    f0 = np.minimum(K.luminance(c_perp_s), 0.9)
    s = np.sqrt(np.maximum(f0, 0.0))
    return (1.0 + s) / (1.0 - s)
