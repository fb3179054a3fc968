"""Wavefront path tracing of a :class:`~usdsmits.trace.scene.Scene` (DESIGN.md section 7).

The image is split into fixed batches of whole pixels (``batch_paths`` paths each, all samples of a
pixel in the same batch); batches run on a thread pool (Embree and the numba kernels release the
GIL; numba runs single-threaded inside each worker).  Within a batch all paths advance together,
one segment at a time:

1. closest hits with Embree (embreex), and the analytic area lights (UsdLux rect, disk, sphere) of
   :mod:`usdsmits.trace.lights`, which are not scene triangles;
2. **opacity**: a material's ``opacity`` with ``opacityThreshold > 0`` is a cutout (the surface is
   absent where ``opacity < opacityThreshold``); with threshold 0 it is a presence probability (the
   ray passes through with probability ``1 - opacity``, one uniform per crossing).  Up to
   :data:`MAX_CROSSINGS` cut-out surfaces are skipped per segment.  Shadow rays see the same
   presence as a transmittance factor (the product of ``1 - presence`` over the surfaces crossed;
   scenes without cut-out materials use Embree's occlusion query directly).  Whether a material
   has cut-outs is known before tracing: a constant opacity (textured networks included) is a
   constant presence; only a connected opacity is evaluated per hit, alone
   (:meth:`MaterialShader.presence_at`, without the rest of the network);
3. emission: ``emissiveColor`` of the hit surface (both faces; not light-sampled), area lights hit by
   the ray and, for escaped rays, the dome and distant lights of non-zero angle (``radiance =
   intensity * 2^exposure * color * texture``), all weighted by multiple importance sampling against
   next-event estimation (power heuristic) unless the segment starts at the camera;
4. next-event estimation: one light chosen uniformly, sampled with ``light.sample``, one shadow ray;
5. the BSDF: the collapsed lobe set of the hit's material, evaluated and sampled by the evaluator's
   numba kernels (:mod:`usdsmits.model.kernels`, the code behind :func:`usdsmits.eval_bsdf` and
   :func:`usdsmits.sample_bsdf`).  Surfaces are two-sided: the lobe set's face normal is the
   geometric normal (turned to the shading normal's side) and a ray arriving from behind sees the
   back face (normals flipped, as ``lobes_from_params`` defines it);
6. Russian roulette from segment ``rr_depth`` on (survival ``min(max(throughput), 0.95)``).

``max_depth`` counts path segments as Mitsuba's ``max_depth`` does: 1 shows emitters and the dome
only, 2 adds direct lighting, 3 one indirect bounce, and so on.

``strategy``: ``"mis"`` (default) combines light and BSDF sampling; ``"nee"`` uses light sampling
only for lights (BSDF-sampled rays that reach a light add nothing); ``"bsdf"`` uses BSDF sampling
only (next-event estimation is kept for delta lights -- distant lights of angle 0 and treatAsPoint
sphere lights -- which no BSDF sample can reach).  All three converge to the same image.

**Materials** (:func:`material_shaders`): a Smits network (``outputs:smits:surface``) is read with
:func:`usdsmits.usd.material.read_material`; other materials go through
``usdsmits.converters.smits_graph_from_material`` when that module exists; otherwise, and for
materials it returns None for, the default :data:`DEFAULT_MATERIAL` (gray 0.5, roughness 0.5,
dielectric) with one :class:`RenderWarning` per material.  Unbound geometry gets the default
silently.  Constant networks are collapsed **once** in the canonical tangent frame (normal +z,
tangent +x, bitangent +y); each hit gets that lobe set with its frames rotated into the hit's world
tangent frame (exact: collapse is rotation-equivariant).  Textured networks are evaluated per batch
of hits (``ShadingPoints`` with st, position and frame; st derivatives 0, i.e. the finest MIP level,
always through the MIP-mapped lookups of :mod:`usdsmits.patterns`, whatever the number of hits)
and collapsed per point; several threads evaluate them at once unless numba's threading layer is
``workqueue`` (which cannot run the lookups' parallel kernels concurrently).

**Determinism**: every random number is a counter-based hash of (seed, pixel, sample, segment,
dimension), so an image does not depend on the batch partition or the number of threads; per-pixel
sums run over the samples in order, so the same command gives bit-identical files.

**Execution**: rays are cast by :mod:`usdsmits.trace.embree` (Embree 4 called from numba kernels,
without the GIL; embreex when that library is not available).  Every scene takes the kernel path
(:meth:`Integrator._trace_batch_fast`): each per-segment pass -- camera rays, surface
interpolation, presence decisions at cut-outs, escaped-ray emission, light sampling, the MIS
weights and shadow rays of next-event estimation, shadow-ray transmittance, Russian roulette, the
next rays, the per-pixel means -- is one ``nogil`` kernel of :mod:`usdsmits.trace._wavefront`,
between the BSDF kernels and, for textured materials, the pattern network and the collapse of
each material's group of hits; the arrays live in a per-thread workspace reused from batch to
batch (fresh arrays cost page faults).  Domes (constant and lat-long), distant and point lights
are sampled and evaluated in the kernels, area lights through their vectorized methods.
``Integrator.path = "general"`` selects the numpy reference of the tests
(:meth:`Integrator._trace_batch_general`: numpy passes, one material and one crossing at a time);
both paths compute the same numbers, bit for bit.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numba
import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model import kernels
from usdsmits.trace import _wavefront as _wf
from usdsmits.trace.camera import Camera
from usdsmits.trace.embree import intersect_rays, occluded_rays
from usdsmits.trace.film import Film

__all__ = ["RenderWarning", "RenderSettings", "RenderResult", "MaterialShader", "material_shaders",
           "DEFAULT_MATERIAL", "Integrator", "render", "MAX_CROSSINGS"]

#: The material of geometry without a usable Smits material.
DEFAULT_MATERIAL = dict(color=(0.5, 0.5, 0.5), roughness=0.5, metallic=0.0)
#: Cut-out surfaces skipped per path segment (and per shadow ray).
MAX_CROSSINGS = 16
STRATEGIES = ("mis", "nee", "bsdf")

_U1 = 1.0 - 2.0 ** -24          # largest float32 below 1
_D_CROSS = 0                    # 0 .. MAX_CROSSINGS-1: presence decisions
_D_LIGHT = MAX_CROSSINGS        # light choice, light sample (2)
_D_BSDF = MAX_CROSSINGS + 3     # lobe choice, direction (2)
_D_RR = MAX_CROSSINGS + 6
_DIMS_PER_SEGMENT = MAX_CROSSINGS + 7   # random dimensions reserved per segment


class RenderWarning(UserWarning):
    """A material was replaced by the default, or a render setting was adjusted."""


# ----------------------------------------------------------------------------------------------
# numba helpers (nogil: the worker threads run them concurrently)

_jit = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(**_jit)
def _mix64(x):
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(**_jit)
def _uniform_kernel(key, pid, dim0, out):
    k = out.shape[1]
    for i in range(pid.size):
        base = _mix64(pid[i] ^ key)
        for j in range(k):
            x = _mix64(base + np.uint64(dim0 + j) * np.uint64(0x9E3779B97F4A7C15))
            v = np.float64(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)
            out[i, j] = min(v, _U1)


def _uniform(key, pid, dim0, k):
    out = np.empty((pid.size, k), np.float64)
    _uniform_kernel(key, pid, np.int64(dim0), out)
    return out


@numba.njit(**_jit)
def _fill_frames(F0, frame_rows, F, n, t, b, ng):
    """Per-hit field array from a canonical-frame one: copy, then rotate every frame into the hit's
    (t, b, n) and put the geometric normal in the face rows."""
    rows = F0.shape[0]
    m = n.shape[0]
    for r in range(rows):
        v = F0[r]
        for i in range(m):
            F[r, i] = v
    for c in range(3):
        for i in range(m):
            F[c, i] = ng[i, c]
    for q in range(frame_rows.size):
        fr = frame_rows[q]
        for off in range(0, 6, 3):
            lx = F0[fr + off]
            ly = F0[fr + off + 1]
            lz = F0[fr + off + 2]
            for c in range(3):
                for i in range(m):
                    F[fr + off + c, i] = lx * t[i, c] + ly * b[i, c] + lz * n[i, c]


#: How far from the horizon (cosine of wo with the face normal) a hit must be for
#: :func:`_front_hits` to call it front-facing: the kernels decide the face in float32
#: (``F[:3] . wo``), which differs from the float64 product by < 1e-6.
FRONT_MARGIN = 1e-5


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _front_hits(sel, ng, wo, front):
    """``front[i]``: whether hit ``sel[i]`` surely sees the front face of its lobe set (``ng .
    wo > FRONT_MARGIN``, ``ng`` (m, 3) the face normals, ``wo`` (3, m)); returns how many do."""
    k = 0
    for i in range(sel.size):
        j = sel[i]
        c = ng[j, 0] * np.float64(wo[0, j]) + ng[j, 1] * np.float64(wo[1, j]) + ng[j, 2] * np.float64(wo[2, j])
        front[i] = c > FRONT_MARGIN
        k += 1 if c > FRONT_MARGIN else 0
    return k


# ----------------------------------------------------------------------------------------------
# materials

@dataclass
class _Shade:
    args: tuple                      # kernel arguments (F, slot_row, slot_frame, tables...)
    emission: np.ndarray | None      # (m, 3) or None when black
    presence: np.ndarray | None      # (m,) in [0, 1], None when fully present


def _presence(opacity, threshold):
    op = np.asarray(opacity, np.float64)
    if threshold > 0.0:
        return (op >= threshold).astype(np.float64)
    return np.clip(op, 0.0, 1.0)


def _threadsafe_patterns():
    """Whether pattern networks may be evaluated by several threads at once: their MIP lookups
    are parallel numba kernels, which the ``workqueue`` threading layer cannot run concurrently."""
    try:
        return numba.threading_layer() != "workqueue"
    except ValueError:          # no parallel kernel has run yet
        return False


class MaterialShader:
    """The shading of one material: a Smits :class:`~usdsmits.usd.material.MaterialGraph` (constant or
    textured) or a :class:`usdsmits.Stack` of constants.

    ``has_cutout``: whether some hit may be (partly) absent; ``presence``: the constant presence
    in [0, 1) of a material with cut-outs everywhere (None: fully present, or, for a textured
    opacity, evaluated per hit by :meth:`presence_at`).  ``has_emission``: whether some hit may
    emit.  Textured networks are evaluated with the MIP-mapped lookups (``fast=True``) at any
    batch size, so a hit's values do not depend on how many hits are shaded with it."""

    def __init__(self, name, graph=None, stack=None):
        from usdsmits.patterns import ShadingPoints
        from usdsmits.usd.material import Connection

        self.name = name
        self.graph = graph
        self.compiled = None
        self._lock = threading.Lock()
        self._locked = True
        self.presence = None
        self._opacity = None            # the connected opacity of a textured network
        if graph is not None and not graph.is_constant():
            self.compiled = graph.compile()
            self.constant = False
            op = graph.surface.get("opacity", 1.0)
            thr = graph.surface.get("opacity_threshold", 0.0)
            em = graph.surface.get("emissive_color", (0.0, 0.0, 0.0))
            if isinstance(op, Connection) or isinstance(thr, Connection):
                self._opacity = op
                self._threshold = thr
                self.has_cutout = True
            else:
                pres = float(_presence(op, float(thr)))
                self.presence = None if pres >= 1.0 else pres
                self.has_cutout = self.presence is not None
            self.has_emission = isinstance(em, Connection) or bool(np.any(np.asarray(em, np.float64) > 0))
            return
        if stack is None:
            pt = ShadingPoints(st=np.zeros((1, 2)))
            stack = graph.compile().evaluate(pt)
        self.constant = True
        lobes = stack.collapse()                       # normal +z, tangent +x, face normal +z
        self.F0 = np.ascontiguousarray(lobes.F[:, 0])
        self.slot_row = lobes.slot_row
        self.slot_frame = lobes.slot_frame
        self.tables = (lobes.norm_table, lobes.fresnel_table, lobes.aniso_table)
        self.frame_rows = np.unique(lobes.slot_frame[lobes.slot_frame >= 0]).astype(np.int64)
        em = np.asarray(lobes.emission, np.float64).reshape(-1, 3)[0]
        self.emission = em if np.any(em > 0) else None
        self.has_emission = self.emission is not None
        pres = float(_presence(np.asarray(stack.opacity).reshape(-1)[0], float(stack.opacity_threshold)))
        self.presence = None if pres >= 1.0 else pres
        self.has_cutout = self.presence is not None

    @classmethod
    def default(cls, name="<default material>"):
        from usdsmits.model.layering import Layer, Stack
        from usdsmits.model.params import SmitsParams

        return cls(name, stack=Stack([Layer(SmitsParams(**DEFAULT_MATERIAL))]))

    def _points(self, g, idx):
        from usdsmits.patterns import ShadingPoints

        sel = slice(None) if idx is None else idx
        return ShadingPoints(st=g["st"][sel], position=g["position"][sel], normal=g["normal"][sel],
                             tangent=g["tangent"][sel], bitangent=g["bitangent"][sel])

    def _run(self, fn):
        """``fn()`` under the lock when pattern evaluation is not thread-safe (the first call
        always: it loads the textures and starts numba's threading layer)."""
        if not self._locked:
            return fn()
        with self._lock:
            out = fn()
            self._locked = not _threadsafe_patterns()
        return out

    def presence_at(self, g, idx):
        """Presence (m,) at hits ``idx`` of the geometry dict ``g`` (None: all), as :meth:`shade`
        gives it (None: fully present); a textured opacity is evaluated alone."""
        m = g["normal"].shape[0] if idx is None else idx.size
        if self._opacity is None:
            return None if self.presence is None else np.full(m, self.presence)
        from usdsmits.usd.evaluate import _Evaluator

        pts = self._points(g, idx)
        graph = self.graph
        where = f"{graph.file or '<graph>'}: <{graph.surface_path or graph.path}>"

        def run():
            ev = _Evaluator(graph, pts, self.compiled.working_space, True, self.compiled._objects)
            return ev.value(self._opacity, "opacity", where), ev.value(self._threshold, "opacity_threshold", where)

        op, thr = self._run(run)
        pr = np.broadcast_to(_presence(np.asarray(op, np.float64).reshape(-1), float(thr)), (m,))
        return None if np.all(pr >= 1.0) else np.ascontiguousarray(pr)

    def shade(self, g, idx, ws=None, faces="both") -> _Shade:
        """Lobe sets at hits ``idx`` of the geometry dict ``g`` (position, normal, ng, tangent,
        bitangent, st); ``idx`` None: all of them.  ``ws``: a workspace (``get(name, shape,
        dtype)``) for the field array of a constant material.  ``faces="front"``: a textured
        network's collapse keeps the front face only (``Stack.collapse(faces="front")``: the same
        front lobes for half the work), for hits that all see the front face (:func:`_front_hits`)."""
        if idx is None:
            m = g["normal"].shape[0]
            n, t, b, ng = g["normal"], g["tangent"], g["bitangent"], g["ng"]
        else:
            m = idx.size
            n, t, b, ng = g["normal"][idx], g["tangent"][idx], g["bitangent"][idx], g["ng"][idx]
        if self.constant:
            shape = (self.F0.size, m)
            F = np.empty(shape, self.F0.dtype) if ws is None or m < 2 else ws.get("F", shape, self.F0.dtype)
            _fill_frames(self.F0, self.frame_rows, F, n, t, b, ng)
            em = None if self.emission is None else np.broadcast_to(self.emission, (m, 3))
            pr = None if self.presence is None else np.full(m, self.presence)
            return _Shade(_per_point((F, self.slot_row, self.slot_frame) + self.tables), em, pr)
        pts = self._points(g, idx)
        stack = self._run(lambda: self.compiled.evaluate(pts, fast=True))
        lobes = stack.collapse(normal=n, tangent=t, face_normal=ng, faces=faces)
        em = np.broadcast_to(np.asarray(lobes.emission, np.float64).reshape(-1, 3), (m, 3))
        em = em if np.any(em > 0) else None
        pr = np.broadcast_to(_presence(np.asarray(stack.opacity).reshape(-1), float(stack.opacity_threshold)), (m,))
        pr = None if np.all(pr >= 1.0) else np.ascontiguousarray(pr)
        return _Shade(_per_point(lobes.kernel_args()), em, pr)


def _per_point(args):
    """Kernel arguments whose field array always has a column per hit: a single hit's (rows, 1)
    array is widened to two columns so the kernels take their per-point path (a one-column array
    means a shared lobe set, whose loop-invariant arithmetic LLVM rounds differently), and an
    image does not depend on how many hits a batch happens to hold."""
    F = args[0]
    if F.shape[1] != 1:
        return args
    return (np.ascontiguousarray(np.repeat(F, 2, axis=1)),) + tuple(args[1:])


def material_shaders(scene, stage=None, material_file=None, warn=True):
    """One :class:`MaterialShader` per entry of ``scene.materials`` plus one (last) for unbound
    geometry (``material == -1``).

    ``material_file``: a USD file whose first Smits material replaces every binding (the
    ``--material`` option for mesh files).
    """
    from usdsmits.usd.material import read_material, smits_materials

    default = None

    def get_default():
        nonlocal default
        if default is None:
            default = MaterialShader.default()
        return default

    if material_file is not None:
        from pxr import Usd
        src = os.fspath(material_file)
        if not os.path.exists(src):
            raise SmitsError(f"{src}: no such file")
        try:
            mstage = Usd.Stage.Open(src)
        except Exception as exc:
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise SmitsError(f"{src}: cannot open as USD ({msg})") from None
        prims = smits_materials(mstage)
        if not prims:
            raise SmitsError(f"{src}: no Smits material (a Material with outputs:smits:surface)")
        shader = MaterialShader(str(prims[0].GetPath()), graph=read_material(prims[0]))
        return [shader] * (len(scene.materials) + 1)

    try:
        from usdsmits.converters import smits_graph_from_material as convert
    except ImportError:
        convert = None
    out = []
    for name in scene.materials:
        graph = None
        prim = stage.GetPrimAtPath(name) if stage is not None else None
        if prim and prim.GetAttribute("outputs:smits:surface"):
            graph = read_material(prim)
        elif prim and convert is not None:
            graph = convert(prim)
        if graph is None:
            if warn:
                why = ("mesh-file materials are not converted (use --material)" if stage is None else
                       "no Smits network" + ("" if convert is not None else " and no converter available"))
                warnings.warn(f"{scene.source}: material {name}: {why}; using the default gray material",
                              RenderWarning, stacklevel=2)
            out.append(get_default())
        else:
            out.append(MaterialShader(name, graph=graph))
    out.append(get_default())
    return out


# ----------------------------------------------------------------------------------------------
# the integrator

@dataclass
class RenderSettings:
    width: int = 256
    height: int = 256
    spp: int = 16
    max_depth: int = 5
    seed: int = 0
    threads: int = 1
    strategy: str = "mis"
    rr_depth: int = 4
    batch_paths: int = 1 << 15

    def check(self):
        for name in ("width", "height", "spp", "max_depth", "threads", "batch_paths"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise SmitsError(f"{name}: must be a positive integer, got {v!r}")
        if self.strategy not in STRATEGIES:
            raise SmitsError(f"strategy: one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        if self.rr_depth < 1:
            raise SmitsError(f"rr_depth: must be at least 1, got {self.rr_depth}")


@dataclass
class RenderResult:
    aovs: dict
    stats: dict = field(default_factory=dict)


class _Workspace:
    """Named arrays reused from batch to batch (one workspace per worker thread)."""

    def __init__(self):
        self._bufs = {}

    def get(self, name, shape, dtype):
        """A C-contiguous array of ``shape`` and ``dtype`` (contents undefined); the same memory
        for the same name until a larger one is asked for."""
        if isinstance(shape, tuple):
            size = 1
            for x in shape:
                size *= x
        else:
            size = shape
        buf = self._bufs.get(name)
        if buf is None or buf.size < size or buf.dtype != dtype:
            grow = 0 if buf is None or buf.dtype != dtype else buf.size * 3 // 2
            buf = self._bufs[name] = np.empty(max(size, grow, 1), dtype)
        return buf[:size].reshape(shape)


class _Counters:
    def __init__(self):
        self.rays = 0
        self.shadow_rays = 0
        self.embree_s = 0.0


class Integrator:
    """Path tracer over ``scene`` lit by ``lights`` seen through ``camera`` (see the module text)."""

    def __init__(self, scene, lights, shaders, camera, settings: RenderSettings):
        from usdsmits.trace.embree import open_scene

        settings.check()
        self.scene = scene
        self.lights = list(lights)
        self.shaders = list(shaders)
        if len(self.shaders) != len(scene.materials) + 1:
            raise SmitsError(f"shaders: expected {len(scene.materials) + 1} (one per material plus the "
                             f"default), got {len(self.shaders)}")
        self.camera = camera
        self.s = settings
        self._P = np.ascontiguousarray(scene.positions, np.float32)
        # Embree called from the nogil kernels; embreex (which holds the GIL) when that is unavailable
        self._rt = open_scene(self._P)
        self._embree = None
        if self._rt is None:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
            self._embree = rtcore_scene.EmbreeScene()
            self._mesh = TriangleMesh(self._embree, self._P)
        self._N = np.ascontiguousarray(scene.normals, np.float32)
        self._T = np.ascontiguousarray(scene.tangents, np.float32)
        self._ST = np.ascontiguousarray(scene.st, np.float32)
        self._mat = np.where(scene.material < 0, len(self.shaders) - 1, scene.material).astype(np.int32)
        b = np.asarray(scene.bounds, np.float64)
        scale = max(float(np.linalg.norm(b[1] - b[0])), float(np.max(np.abs(b))), 1e-6)
        self.eps = 2e-5 * scale
        self.cutouts = any(sh.has_cutout for sh in self.shaders)
        # per material: may it be absent somewhere; its constant presence (NaN: evaluated per hit)
        self._cutmat = np.array([sh.has_cutout for sh in self.shaders], np.bool_)
        self._mat_pres = np.array([np.nan if sh.has_cutout and sh.presence is None else
                                   (1.0 if sh.presence is None else sh.presence) for sh in self.shaders], np.float64)
        #: "fast" (the nogil kernels) or "general" (the numpy reference of the tests)
        self.path = "fast"
        #: whether camera rays that escape see the dome and distant lights (a bake's texel camera,
        #: which keeps only the paths that hit a surface, turns it off)
        self.camera_sees_sky = True
        self.area_lights = [lt for lt in self.lights if lt.is_area]
        self.infinite = [lt for lt in self.lights if lt.is_infinite and not lt.is_delta]
        self.sampled = (self.lights if settings.strategy != "bsdf" else [lt for lt in self.lights if lt.is_delta])
        self.key = np.uint64(int(_mix_py(int(settings.seed) & 0xFFFFFFFFFFFFFFFF)))
        # lights the wavefront kernels sample / evaluate themselves (None: the light objects do)
        self._enc_sampled = _wf.encode_lights(self.sampled) if self.sampled else None
        self._enc_infinite = _wf.encode_lights(self.infinite) if self.infinite else None
        self._strategy = _wf.STRATEGY_CODE[settings.strategy]
        self._no_kinds = np.zeros(1, np.int64)
        self._no_par = np.zeros((1, _wf.LIGHT_PARAMS))
        self._no_blob = np.zeros(1)
        self._want_st = any(not getattr(sh, "constant", True) for sh in self.shaders)
        self._tls = threading.local()

    # -- ray queries
    def _intersect(self, o, d, c, out=None):
        """Closest hits of float32 rays: (tri int64, -1 on a miss; t float64, inf; u, v float32),
        into the arrays ``out`` when given."""
        t0 = time.perf_counter()
        if self._rt is not None:
            m = len(o)
            if out is None:
                out = (np.empty(m, np.int64), np.empty(m, np.float64), np.empty(m, np.float32),
                       np.empty(m, np.float32))
            tri, t, u, v = out
            intersect_rays(self._rt.scene, self._rt.intersect_fn, np.ascontiguousarray(o, np.float32),
                           np.ascontiguousarray(d, np.float32), tri, t, u, v)
            c.embree_s += time.perf_counter() - t0
            c.rays += m
            return tri, t, u, v
        res = self._embree.run(o, d, output=1)
        c.embree_s += time.perf_counter() - t0
        c.rays += len(o)
        geom = np.asarray(res["geomID"])
        tri = np.where(geom < 0, -1, np.asarray(res["primID"])).astype(np.int64)
        t = np.where(geom < 0, np.inf, np.asarray(res["tfar"], np.float64))
        return tri, t, np.asarray(res["u"], np.float32), np.asarray(res["v"], np.float32)

    def _occluded(self, o, d, tmax, c, out=None):
        t0 = time.perf_counter()
        if self._rt is not None:
            if out is None:
                out = np.empty(len(o), np.bool_)
            occluded_rays(self._rt.scene, self._rt.occluded_fn, np.ascontiguousarray(o, np.float32),
                          np.ascontiguousarray(d, np.float32), np.ascontiguousarray(tmax, np.float64), out)
        else:
            res = self._embree.run(o, d, dists=np.ascontiguousarray(tmax, np.float32), query="OCCLUDED")
            out = np.asarray(res) >= 0
        c.embree_s += time.perf_counter() - t0
        c.shadow_rays += len(o)
        return out

    def _geometry(self, tri, u, v):
        m = tri.size
        g = {k: np.empty((m, 3), np.float64) for k in ("position", "normal", "ng", "tangent", "bitangent")}
        g["st"] = np.empty((m, 2), np.float64)
        _wf.surface(self._P, self._N, self._T, self._ST, tri, u, v, g["position"], g["normal"], g["ng"],
                    g["tangent"], g["bitangent"], g["st"], np.arange(m, dtype=np.int64), True)
        g["material"] = self._mat[tri]
        return g

    def _groups(self, mats):
        order = np.argsort(mats, kind="stable")
        sm = mats[order]
        cuts = np.flatnonzero(np.diff(sm)) + 1
        # s holds positions in the unsorted array: its material is mats[s[0]]
        return [(int(mats[s[0]]), s) for s in np.split(order, cuts) if s.size]

    def _surface_at(self, ws, tri, u, v, rows, pre):
        """Geometry dict of hits ``rows`` (workspace arrays named ``pre`` + field)."""
        k = rows.size
        g = {f: ws.get(pre + f, (k, 3), np.float64) for f in ("position", "normal", "ng", "tangent", "bitangent")}
        g["st"] = ws.get(pre + "st", (k, 2), np.float64)
        _wf.surface(self._P, self._N, self._T, self._ST, tri, u, v, g["position"], g["normal"], g["ng"],
                    g["tangent"], g["bitangent"], g["st"], rows, self._want_st)
        return g

    def _presences(self, g, mat, pres):
        """Presence of hits on cut-out materials (``mat`` their materials) into ``pres``."""
        if _wf.const_presence(mat, self._mat_pres, pres):
            for mi, sel in self._groups(mat):
                if self._mat_pres[mi] != self._mat_pres[mi]:
                    p = self.shaders[mi].presence_at(g, sel)
                    if p is not None:
                        pres[sel] = p

    def _transmittance(self, o, d, tmax, c, ws=None):
        """Shadow-ray transmittance (m,) float64 through cut-out surfaces (1 = unblocked, 0 =
        blocked): the product of ``1 - presence`` over the surfaces crossed before ``tmax``, at
        most :data:`MAX_CROSSINGS` of them (beyond that: blocked).  ``o``, ``d`` float32."""
        ws = ws if ws is not None else _Workspace()
        m = len(o)
        occ = self._occluded(o, d, tmax, c, out=ws.get("t_occ", m, np.bool_))
        if not self.cutouts:
            return (~occ).astype(np.float64)
        tr = np.ones(m)
        rows = np.flatnonzero(occ)
        if rows.size == 0:
            return tr
        k = rows.size
        oo = np.ascontiguousarray(o[rows])
        dd = np.ascontiguousarray(d[rows])
        left = np.asarray(tmax, np.float64)[rows]
        trl = np.ones(k)
        live = np.arange(k)
        i64, f32 = np.int64, np.float32
        for _ in range(MAX_CROSSINGS):
            n = live.size
            if n == 0:
                break
            o2, d2 = ws.get("t_o2", (n, 3), f32), ws.get("t_d2", (n, 3), f32)
            _wf.gather_rays(live, oo, dd, o2, d2)
            tri, t, u, v = self._intersect(o2, d2, c, out=(ws.get("t_tri", n, i64), ws.get("t_t", n, np.float64),
                                                           ws.get("t_u", n, f32), ws.get("t_v", n, f32)))
            c.rays -= n
            c.shadow_rays += n
            hit, mat = ws.get("t_hit", n, i64), ws.get("t_mat", n, np.int32)
            htri, hu, hv = ws.get("t_htri", n, i64), ws.get("t_hu", n, f32), ws.get("t_hv", n, f32)
            nh = _wf.shadow_hits(live, tri, t, left, self._mat, hit, htri, hu, hv, u, v, mat)
            if nh == 0:
                live = live[:0]
                break
            hit, mat = hit[:nh], mat[:nh]
            g = self._surface_at(ws, htri, hu, hv, np.arange(nh, dtype=i64), "t_")
            pres = ws.get("t_pres", nh, np.float64)
            self._presences(g, mat, pres)
            nxt = ws.get("t_live", nh, i64)
            nl = _wf.transmit_step(hit, pres, g["position"], g["ng"], dd, self.eps, trl, oo, left, nxt)
            live = nxt[:nl].copy()
        if live.size:
            trl[live] = 0.0
        tr[rows] = trl
        return tr

    # -- MIS
    def _w_light_hit(self, pdf_light_sa, pdf_bsdf, from_camera):
        """Weight of a BSDF-sampled ray that reached a light (light sampled with solid-angle pdf)."""
        if self.s.strategy == "bsdf":
            return np.ones_like(pdf_bsdf)
        if self.s.strategy == "nee":
            return np.where(from_camera, 1.0, 0.0)
        pl = pdf_light_sa / len(self.sampled)
        pb2 = pdf_bsdf * pdf_bsdf
        w = np.divide(pb2, pb2 + pl * pl, out=np.ones_like(pb2), where=(pb2 + pl * pl) > 0)
        return np.where(from_camera, 1.0, w)

    # -- one batch of whole pixels
    def trace_batch(self, p0, p1):
        """Trace the paths of pixels ``p0 .. p1 - 1``: (per-pixel AOV values, counters).  With one
        sample per pixel the values are this thread's workspace arrays: use them before its next
        batch."""
        if self.path == "general":
            return self._trace_batch_general(p0, p1)
        return self._trace_batch_fast(p0, p1)

    def _camera_rays(self, p0, n, o, d, pid):
        """Rays and path ids of paths ``p0 * spp ...`` into ``o d pid`` (float32, uint64)."""
        s = self.s
        spp, W, H = s.spp, s.width, s.height
        cam = self.camera
        i64 = np.int64
        if type(cam) is Camera:
            persp = cam.ortho_width is None
            _wf.camera_rays(self.key, i64(p0), i64(spp), i64(W), i64(H), cam.position, cam.axes,
                            float(cam.tan_half_x) if persp else 0.0, 0.0 if persp else float(cam.ortho_width),
                            persp, o, d, pid)
        elif hasattr(cam, "path_rays"):
            cam.path_rays(self.key, i64(p0), i64(spp), o, d, pid)
        else:
            _wf.path_ids(i64(p0), i64(spp), pid)
            pix = p0 + np.arange(n) // spp
            jit = _uniform(self.key, pid, 0, 2)
            o[:], d[:] = cam.rays((pix % W) + jit[:, 0], (pix // W) + jit[:, 1], W, H)

    def _trace_batch_general(self, p0, p1):
        """The numpy reference of :meth:`_trace_batch_fast` (the tests compare them): numpy passes
        per segment, crossing and material; the camera rays and the shadow-ray transmittance are
        the kernel path's."""
        s = self.s
        spp = s.spp
        c = _Counters()
        npix = p1 - p0
        n = npix * spp
        slot = np.arange(n)
        pid = np.empty(n, np.uint64)
        o, d = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
        self._camera_rays(p0, n, o, d, pid)
        radiance = np.zeros((n, 3))
        alpha = np.zeros(n)
        albedo = np.zeros((n, 3))
        normal = np.zeros((n, 3))
        depth = np.full(n, np.inf)
        beta = np.ones((n, 3))
        pdf_prev = np.zeros(n)          # 0: the segment starts at the camera (no MIS)
        p_prev = np.zeros((n, 3))
        fwd = self.camera.forward
        for seg in range(s.max_depth):
            if slot.size == 0:
                break
            dim = 2 + seg * _DIMS_PER_SEGMENT
            last = seg + 1 >= s.max_depth
            from_camera = pdf_prev == 0.0
            # -- closest hit, skipping cut-out surfaces
            m = slot.size
            hit_tri = np.full(m, -1, np.int64)
            hit_t = np.full(m, np.inf)
            hit_g = None
            shades = []                 # (material index, positions in the active set, _Shade)
            pending = np.arange(m)
            oo = o.copy()
            travelled = np.zeros(m)
            parts = []
            for cross in range(MAX_CROSSINGS):
                if pending.size == 0:
                    break
                tri, t, u, v = self._intersect(oo[pending], d[pending], c)
                h = tri >= 0
                hit_t[pending[~h]] = np.inf
                hp = pending[h]
                if hp.size == 0:
                    break
                g = self._geometry(tri[h], u[h], v[h])
                keep = np.ones(hp.size, bool)
                local = []
                for mi, sel in self._groups(g["material"]):
                    sh = self.shaders[mi]
                    sd = sh.shade(g, sel)
                    if sd.presence is not None:
                        r = _uniform(self.key, pid[slot[hp[sel]]], dim + _D_CROSS + cross, 1)[:, 0]
                        gone = r >= sd.presence
                        keep[sel[gone]] = False
                    local.append((mi, sel, sd))
                hit_t[hp] = travelled[hp] + t[h]
                hit_tri[hp] = tri[h]
                parts.append((hp, g, keep, local))
                # rays through cut-outs continue from just beyond the surface
                gone = ~keep
                if not gone.any() or cross == MAX_CROSSINGS - 1:
                    if gone.any():
                        hit_tri[hp[gone]] = -1   # gave up: treat as escaped
                        hit_t[hp[gone]] = np.inf
                    break
                gp = hp[gone]
                ngv = g["ng"][gone]
                sgn = np.sign(np.sum(d[gp] * ngv, axis=1, keepdims=True))
                newo = g["position"][gone] + ngv * sgn * self.eps
                travelled[gp] += np.linalg.norm(newo - oo[gp], axis=1)
                oo[gp] = newo.astype(np.float32)
                hit_tri[gp] = -1
                hit_t[gp] = np.inf
                pending = gp
            # -- area lights (analytic), nearer than the surface
            light_t = np.full(m, np.inf)
            light_k = np.full(m, -1)
            if self.area_lights:
                d64 = d.astype(np.float64)
                o64 = o.astype(np.float64)
                for k, lt in enumerate(self.area_lights):
                    tl = lt.intersect(o64, d64)
                    nearer = (tl < light_t) & (tl < hit_t)
                    light_t[nearer] = tl[nearer]
                    light_k[nearer] = k
            on_light = light_k >= 0
            escaped = (hit_tri < 0) & ~on_light
            # -- emitters reached by this segment
            if on_light.any():
                idx = np.flatnonzero(on_light)
                for k in np.unique(light_k[idx]):
                    sel = idx[light_k[idx] == k]
                    lt = self.area_lights[k]
                    dd = d[sel].astype(np.float64)
                    le = lt.radiance(dd)
                    w = self._w_light_hit(lt.pdf(p_prev[sel], dd), pdf_prev[sel], from_camera[sel])
                    radiance[slot[sel]] += beta[sel] * le * w[:, None]
                if seg == 0:
                    alpha[slot[idx]] = 1.0
            if escaped.any() and self.infinite and (seg or self.camera_sees_sky):
                idx = np.flatnonzero(escaped)
                dd = d[idx].astype(np.float64)
                for lt in self.infinite:
                    le = lt.radiance(dd)
                    w = self._w_light_hit(lt.pdf(p_prev[idx], dd), pdf_prev[idx], from_camera[idx])
                    radiance[slot[idx]] += beta[idx] * le * w[:, None]
            # -- shading of the surviving hits
            nxt = []
            for hp, g, keep, local in parts:
                for mi, sel, sd in local:
                    ok = keep[sel] & (hit_tri[hp[sel]] >= 0) & ~on_light[hp[sel]]
                    if not ok.any():
                        continue
                    rows = sel[ok]              # rows of g
                    act = hp[rows]              # positions in the active set
                    if not ok.all():
                        sd = _subset(sd, ok)
                    nxt.append(self._shade_hits(seg, dim, last, act, rows, g, sd, slot, pid, o, d, beta,
                                                radiance, alpha, albedo, normal, depth, fwd, c))
            nxt = [x for x in nxt if x is not None and x[0].size]
            if not nxt:
                slot = slot[:0]
                break
            act = np.concatenate([x[0] for x in nxt])
            slot = slot[act]
            o = np.concatenate([x[1] for x in nxt])
            d = np.concatenate([x[2] for x in nxt])
            beta = np.concatenate([x[3] for x in nxt])
            pdf_prev = np.concatenate([x[4] for x in nxt])
            p_prev = np.concatenate([x[5] for x in nxt])
        # per-pixel means over the samples in order (deterministic)
        sh = (npix, spp)
        hits = np.isfinite(depth).reshape(sh)
        nh = hits.sum(axis=1)
        dsum = np.where(hits, depth.reshape(sh), 0.0).sum(axis=1)
        values = dict(
            beauty=radiance.reshape(npix, spp, 3).sum(axis=1) / spp,
            alpha=alpha.reshape(sh).sum(axis=1) / spp,
            albedo=albedo.reshape(npix, spp, 3).sum(axis=1) / spp,
            normal=normal.reshape(npix, spp, 3).sum(axis=1) / spp,
            depth=np.where(nh > 0, dsum / np.maximum(nh, 1), np.inf))
        return values, c

    def _workspace(self, n):
        """This thread's reusable buffers (fresh arrays for every batch cost page faults: ~30 % of
        the time, and serialized threads in the kernel's memory map)."""
        ws = getattr(self._tls, "ws", None)
        if ws is None:
            ws = self._tls.ws = _Workspace()
        return ws

    def _trace_batch_fast(self, p0, p1):
        """Any scene: the per-segment work in nogil kernels of :mod:`usdsmits.trace._wavefront`, the
        rays cast from them without the GIL; materials shaded per material group of hits."""
        s = self.s
        spp = s.spp
        c = _Counters()
        npix = p1 - p0
        n = npix * spp
        cam = self.camera
        ws = self._workspace(n)
        f32, f64, i64 = np.float32, np.float64, np.int64
        pid = ws.get("pid", n, np.uint64)
        # state of the active paths: two sets, the current segment's and the next one's
        state = [tuple(ws.get(f"{k}{j}", shp, dt) for k, shp, dt in
                       (("slot", n, i64), ("o", (n, 3), f32), ("d", (n, 3), f32), ("beta", (n, 3), f64),
                        ("pdf", n, f64), ("pp", (n, 3), f64))) for j in range(2)]
        slot, o, d, beta, pdf_prev, p_prev = state[0]
        self._camera_rays(p0, n, o, d, pid)
        radiance, albedo, normal = (ws.get(k, (n, 3), f64) for k in ("radiance", "albedo", "normal"))
        alpha, depth = ws.get("alpha", n, f64), ws.get("depth", n, f64)
        # pdf_prev 0: the segment starts at the camera (no MIS)
        _wf.init_paths(radiance, alpha, albedo, normal, depth, slot, beta, pdf_prev, p_prev)
        no_light = ws.get("no_light", n, np.bool_)
        no_light[:] = False
        fwd = np.ascontiguousarray(cam.forward, f64)
        cam_pos = np.ascontiguousarray(cam.position, f64)
        film = (radiance, alpha, albedo, normal, depth)
        hit = tuple(ws.get(k, n, dt) for k, dt in (("tri", i64), ("t", f64), ("u", f32), ("v", f32)))
        geo = (ws.get("rows", n, i64),) + tuple(ws.get(k, (n, 3), f64) for k in ("pos", "nrm", "ng", "tan", "bit")) + (
            ws.get("st", (n, 2), f64), ws.get("mat", n, np.int32), ws.get("wo", (3, n), f32))
        for seg in range(s.max_depth):
            m = slot.size
            if m == 0:
                break
            dim = 2 + seg * _DIMS_PER_SEGMENT
            last = seg + 1 >= s.max_depth
            tri, hit_t, u, v = self._intersect(o, d, c, out=tuple(a[:m] for a in hit))
            if self.cutouts:
                self._cross_cutouts(ws, dim, o, d, slot, pid, tri, hit_t, u, v, c)
            on_light = no_light[:m]
            if self.area_lights:
                on_light = self._area_light_hits(seg, o, d, hit_t, slot, beta, pdf_prev, p_prev, radiance, alpha)
            if self.infinite and (seg or self.camera_sees_sky):
                if self._enc_infinite is not None:
                    _wf.escaped_emission(tri, on_light, slot, d, beta, pdf_prev, *self._enc_infinite,
                                         float(len(self.sampled)), self._strategy, radiance)
                else:
                    self._escaped_emission_py(tri, on_light, slot, d, beta, pdf_prev, p_prev, radiance)
            nh, single = _wf.shade_points(self._P, self._N, self._T, self._ST, self._mat, tri, u, v, on_light, slot, d,
                                          seg, cam_pos, fwd, alpha, normal, depth, self._want_st, *geo)
            if nh == 0:
                break
            rows, pos, nrm, ng, tan, bit, st, mat = (a[:nh] for a in geo[:-1])
            wo = geo[-1][:, :nh]
            g = dict(position=pos, normal=nrm, ng=ng, tangent=tan, bitangent=bit, st=st)
            nxt = state[(seg + 1) % 2]
            groups = [(int(mat[0]), None)] if single else self._groups(mat)
            cnt = 0
            for mi, sel in groups:
                for part, faces in self._face_parts(ws, mi, sel, ng, wo):
                    cnt = self._shade_group(ws, mi, part, seg, dim, last, rows, g, wo, slot, pid, beta, film, nxt, cnt,
                                            c, faces)
            if last:
                break
            slot, o, d, beta, pdf_prev, p_prev = (a[:cnt] for a in nxt)
        if spp == 1:
            # a path per pixel (the bake's texel camera): its sums are the pixel values, handed out
            # as this thread's workspace arrays (valid until its next batch; the callers copy or
            # reduce them at once) -- no means pass and no fresh arrays to page-fault in
            values = dict(beauty=radiance, alpha=alpha, albedo=albedo, normal=normal, depth=depth)
            return values, c
        beauty = np.empty((npix, 3))
        o_alpha = np.empty(npix)
        o_albedo = np.empty((npix, 3))
        o_normal = np.empty((npix, 3))
        o_depth = np.empty(npix)
        _wf.pixel_means(i64(spp), radiance, alpha, albedo, normal, depth, beauty, o_alpha, o_albedo, o_normal, o_depth)
        values = dict(beauty=beauty, alpha=o_alpha, albedo=o_albedo, normal=o_normal, depth=o_depth)
        return values, c

    def _cross_cutouts(self, ws, dim, o, d, slot, pid, tri, hit_t, u, v, c):
        """Presence at the closest hits ``tri hit_t u v`` of rays ``o d`` on cut-out materials: rays
        that pass through a surface are cast again from just beyond it (up to
        :data:`MAX_CROSSINGS` surfaces; then they count as escaped); the hit arrays are updated in
        place (``hit_t`` from the segment's origin)."""
        m = tri.size
        i64, f32 = np.int64, np.float32
        rows, mat = ws.get("c_rows", m, i64), ws.get("c_mat", m, np.int32)
        k = _wf.cut_rows(tri, self._mat, self._cutmat, rows, mat)
        if k == 0:
            return
        oo = ws.get("c_oo", (m, 3), f32)
        oo[:] = o
        trav = ws.get("c_trav", m, np.float64)
        trav[:] = 0.0
        gone_buf = ws.get("c_gone", m, i64)
        for cross in range(MAX_CROSSINGS):
            if k == 0:
                break
            r, mt = rows[:k], mat[:k]
            g = self._surface_at(ws, tri, u, v, r, "c_")
            pres = ws.get("c_pres", k, np.float64)
            self._presences(g, mt, pres)
            ng_ = _wf.cross_step(self.key, i64(dim + _D_CROSS + cross), r, pres, pid, slot, g["position"], g["ng"], d,
                                 self.eps, cross == MAX_CROSSINGS - 1, oo, trav, tri, hit_t, gone_buf)
            if ng_ == 0:
                break
            gone = gone_buf[:ng_]
            o2, d2 = ws.get("c_o2", (ng_, 3), f32), ws.get("c_d2", (ng_, 3), f32)
            _wf.gather_rays(gone, oo, d, o2, d2)
            tri2, t2, u2, v2 = self._intersect(o2, d2, c, out=(ws.get("c_tri", ng_, i64), ws.get("c_t", ng_, np.float64),
                                                               ws.get("c_u", ng_, f32), ws.get("c_v", ng_, f32)))
            k = _wf.cross_scatter(gone, tri2, t2, u2, v2, trav, self._mat, self._cutmat, tri, hit_t, u, v, rows, mat)

    def _area_light_hits(self, seg, o, d, hit_t, slot, beta, pdf_prev, p_prev, radiance, alpha):
        """Rays that reach an analytic area light before any surface: their emission (MIS-weighted);
        returns the mask of those rays."""
        m = len(o)
        light_t = np.full(m, np.inf)
        light_k = np.full(m, -1)
        d64 = d.astype(np.float64)
        o64 = o.astype(np.float64)
        for k, lt in enumerate(self.area_lights):
            tl = lt.intersect(o64, d64)
            nearer = (tl < light_t) & (tl < hit_t)
            light_t[nearer] = tl[nearer]
            light_k[nearer] = k
        on_light = light_k >= 0
        if on_light.any():
            idx = np.flatnonzero(on_light)
            from_camera = pdf_prev == 0.0
            for k in np.unique(light_k[idx]):
                sel = idx[light_k[idx] == k]
                lt = self.area_lights[k]
                dd = d64[sel]
                le = lt.radiance(dd)
                w = self._w_light_hit(lt.pdf(p_prev[sel], dd), pdf_prev[sel], from_camera[sel])
                radiance[slot[sel]] += beta[sel] * le * w[:, None]
            if seg == 0:
                alpha[slot[idx]] = 1.0
        return np.ascontiguousarray(on_light)

    def _escaped_emission_py(self, tri, on_light, slot, d, beta, pdf_prev, p_prev, radiance):
        escaped = (tri < 0) & ~on_light
        if not escaped.any():
            return
        idx = np.flatnonzero(escaped)
        dd = d[idx].astype(np.float64)
        from_camera = pdf_prev[idx] == 0.0
        for lt in self.infinite:
            le = lt.radiance(dd)
            w = self._w_light_hit(lt.pdf(p_prev[idx], dd), pdf_prev[idx], from_camera)
            radiance[slot[idx]] += beta[idx] * le * w[:, None]

    def _sample_lights_py(self, dim, ids, pos, wi, le, dist, lpdf, delta):
        nl = len(self.sampled)
        ur = _uniform(self.key, ids, dim + _D_LIGHT, 3)
        choice = np.minimum((ur[:, 0] * nl).astype(np.int64), nl - 1)
        for k in np.unique(choice):
            sel = np.flatnonzero(choice == k)
            lt = self.sampled[k]
            w_, l_, d_, p_ = lt.sample(pos[sel], ur[sel, 1:3])
            wi[sel], le[sel], dist[sel], lpdf[sel] = w_, l_, d_, p_
            delta[sel] = lt.is_delta

    def _face_parts(self, ws, mi, sel, ng, wo):
        """The hits ``sel`` of material ``mi`` (None: all) as (selection, faces) parts to shade:
        a textured network's hits that surely see the front face (:func:`_front_hits`) take a
        front-only collapse, the others (back, grazing) both faces; a constant material's hits are
        one part.  Each path's numbers do not depend on the parts (nor on their order)."""
        sh = self.shaders[mi]
        if sh.constant:
            return ((sel, "both"),)
        m = ng.shape[0] if sel is None else sel.size
        front = ws.get("front", m, np.bool_)
        k = _front_hits(np.arange(m, dtype=np.int64) if sel is None else sel, ng, wo, front)
        if k == m:
            return ((sel, "front"),)
        if k == 0:
            return ((sel, "both"),)
        idx = np.arange(m, dtype=np.int64) if sel is None else sel
        return ((idx[front], "front"), (idx[~front], "both"))

    def _shade_group(self, ws, mi, sel, seg, dim, last, rows, g, wo, slot, pid, beta, film, nxt, cnt, c,
                     faces="both"):
        """Emission, next-event estimation and the BSDF sample at the hits ``rows[sel]`` of material
        ``mi`` (``sel`` None: all); appends the continuing paths to ``nxt`` from ``cnt`` on and
        returns the new count.  ``faces``: see :meth:`MaterialShader.shade`."""
        s = self.s
        radiance, alpha, albedo, normal, depth = film
        sh = self.shaders[mi]
        if sel is None:
            act = rows
        else:
            act = rows[sel]
            g = {k: np.ascontiguousarray(a[sel]) for k, a in g.items()}
            wo = wo[:, sel]
        m = act.size
        if last and not sh.has_emission:
            return cnt
        sd = sh.shade(g, None, ws=ws, faces=faces)
        if sd.emission is not None:
            _wf.add_emission(act, slot, beta, np.ascontiguousarray(np.broadcast_to(sd.emission, (m, 3)), np.float64),
                             radiance)
        if last:
            return cnt
        F = sd.args[0]
        dt = F.dtype
        wox, woy, woz = (np.ascontiguousarray(wo[k], dt) for k in range(3))
        pos, ng = g["position"], g["ng"]
        ids = ws.get("ids", m, np.uint64)
        ub = ws.get("ub", (3, m), dt)
        nl = len(self.sampled)
        wi, le = ws.get("wi", (m, 3), np.float64), ws.get("le", (m, 3), np.float64)
        dist, lpdf = ws.get("dist", m, np.float64), ws.get("lpdf", m, np.float64)
        delta = ws.get("delta", m, np.bool_)
        wi32 = ws.get("wi32", (3, m), dt)
        enc = self._enc_sampled
        kinds, par, blob = enc if enc is not None else (self._no_kinds, self._no_par, self._no_blob)
        _wf.group_setup(self.key, np.int64(dim + _D_LIGHT), np.int64(dim + _D_BSDF), act, slot, pid, pos, kinds, par,
                        blob, enc is not None, ids, ub, wi, le, dist, lpdf, delta, wi32)
        # -- next-event estimation
        if self.sampled:
            if enc is None:
                wi[:] = 0.0
                le[:] = 0.0
                dist[:] = np.inf
                lpdf[:] = 0.0
                delta[:] = False
                self._sample_lights_py(dim, ids, pos, wi, le, dist, lpdf, delta)
                wi32[:] = wi.T
            f = ws.get("f", (4, m), dt)
            mis = s.strategy == "mis"
            kernels.eval_pdf_chunked(*sd.args, wox, woy, woz, wi32[0], wi32[1], wi32[2], f[0], f[1], f[2], f[3], mis)
            so, sdir = ws.get("so", (m, 3), np.float32), ws.get("sdir", (m, 3), np.float32)
            tmax, contrib = ws.get("tmax", m, np.float64), ws.get("contrib", (m, 3), np.float64)
            target = ws.get("target", m, np.int64)
            k = _wf.nee_shadow_rays(act, slot, beta, pos, ng, wi, le, dist, lpdf, delta, f, float(nl), mis,
                                    self.eps, so, sdir, tmax, contrib, target)
            if k and not self.cutouts:
                occ = self._occluded(so[:k], sdir[:k], tmax[:k], c, out=ws.get("occ", k, np.bool_))
                _wf.add_unoccluded(contrib[:k], target[:k], occ, radiance)
            elif k:
                vis = self._transmittance(so[:k], sdir[:k], tmax[:k], c, ws)
                _wf.add_visible(contrib[:k], target[:k], vis, radiance)
        # -- BSDF sample, Russian roulette, the next rays
        wi3, wt = ws.get("wi3", (3, m), dt), ws.get("wt", (3, m), dt)
        pdf, lobe = ws.get("bpdf", m, dt), ws.get("lobe", m, np.int32)
        kernels.sample_points(*sd.args, wox, woy, woz, ub[0], ub[1], ub[2], wi3[0], wi3[1], wi3[2], wt[0], wt[1],
                              wt[2], pdf, lobe)
        return _wf.continue_paths(act, slot, beta, pos, ng, wi3, wt, pdf, lobe, ids, self.key,
                                  np.int64(dim + _D_RR), seg + 1 >= s.rr_depth, np.int64(seg), self.eps, albedo,
                                  *nxt, np.int64(cnt))

    def _shade_hits(self, seg, dim, last, act, rows, g, sd, slot, pid, o, d, beta, radiance, alpha, albedo,
                    normal, depth, fwd, c):
        s = self.s
        sl = slot[act]
        dd = d[act].astype(np.float64)
        p = g["position"][rows]
        n = g["normal"][rows]
        ng = g["ng"][rows]
        b = beta[act]
        if seg == 0:
            alpha[sl] = 1.0
            normal[sl] = n
            depth[sl] = np.sum((p - self.camera.position) * fwd, axis=1)
        if sd.emission is not None:
            radiance[sl] += b * sd.emission
        if last:
            return None
        F = sd.args[0]
        dt = F.dtype
        m = act.size
        wo = -dd
        wox, woy, woz = (np.ascontiguousarray(wo[:, k], dt) for k in range(3))
        pids = pid[sl]
        # -- next-event estimation
        if self.sampled:
            nl = len(self.sampled)
            ur = _uniform(self.key, pids, dim + _D_LIGHT, 3)
            choice = np.minimum((ur[:, 0] * nl).astype(np.int64), nl - 1)
            wi = np.zeros((m, 3))
            le = np.zeros((m, 3))
            dist = np.full(m, np.inf)
            lpdf = np.zeros(m)
            delta = np.zeros(m, bool)
            for k in np.unique(choice):
                sel = np.flatnonzero(choice == k)
                lt = self.sampled[k]
                w_, l_, d_, p_ = lt.sample(p[sel], ur[sel, 1:3])
                wi[sel], le[sel], dist[sel], lpdf[sel] = w_, l_, d_, p_
                delta[sel] = lt.is_delta
            good = (lpdf > 0) & np.any(le > 0, axis=1)
            if good.any():
                # evaluate at every point (cheaper than gathering a per-point field array); unlit
                # samples are masked out afterwards
                gi = np.flatnonzero(good)
                wix, wiy, wiz = (np.ascontiguousarray(wi[:, k], dt) for k in range(3))
                f = np.empty((4, m), dt)
                kernels.eval_pdf_chunked(*sd.args, wox, woy, woz, wix, wiy, wiz, f[0], f[1], f[2], f[3],
                                         s.strategy == "mis")
                f = f[:, gi]
                fr = f[:3].T.astype(np.float64)
                pl = lpdf[gi]
                dl = delta[gi]
                inv = np.where(dl, 1.0, 1.0 / np.where(dl, 1.0, pl)) * nl
                if s.strategy == "mis":
                    pls = np.where(dl, 0.0, pl / nl)
                    pb = f[3].astype(np.float64)
                    wmis = np.where(dl, 1.0, pls * pls / np.maximum(pls * pls + pb * pb, 1e-300))
                else:
                    wmis = 1.0
                contrib = b[gi] * fr * le[gi] * (inv * wmis)[:, None]
                live = np.any(contrib > 0, axis=1)
                if live.any():
                    gl = gi[live]
                    wl = wi[gl]
                    sgn = np.sign(np.sum(wl * ng[gl], axis=1, keepdims=True))
                    so = p[gl] + ng[gl] * sgn * self.eps
                    tmax = np.where(np.isfinite(dist[gl]), dist[gl] * (1.0 - 1e-4) - self.eps, 1e30)
                    vis = self._transmittance(np.ascontiguousarray(so, np.float32),
                                              np.ascontiguousarray(wl, np.float32), tmax, c)
                    radiance[sl[gl]] += contrib[live] * vis[:, None]
        # -- BSDF sample
        ub = _uniform(self.key, pids, dim + _D_BSDF, 3)
        u0, u1, u2 = (np.ascontiguousarray(ub[:, k], dt) for k in range(3))
        wi3 = np.empty((3, m), dt)
        wt = np.empty((3, m), dt)
        pdf = np.empty(m, dt)
        lobe = np.empty(m, np.int32)
        kernels.sample_points(*sd.args, wox, woy, woz, u0, u1, u2, wi3[0], wi3[1], wi3[2], wt[0], wt[1], wt[2],
                              pdf, lobe)
        weight = wt.T.astype(np.float64)
        if seg == 0:
            albedo[sl] = np.where(np.isfinite(weight), weight, 0.0)
        nb = b * weight
        pdf64 = pdf.astype(np.float64)
        ok = (pdf64 > 0) & (lobe >= 0) & np.all(np.isfinite(nb), axis=1) & np.any(nb > 0, axis=1)
        if seg + 1 >= s.rr_depth:
            q = np.minimum(np.max(nb, axis=1), 0.95)
            ur = _uniform(self.key, pids, dim + _D_RR, 1)[:, 0]
            survive = ur < q
            nb = nb / np.where(survive, q, 1.0)[:, None]
            ok &= survive
        k = np.flatnonzero(ok)
        wi_new = wi3.T[k].astype(np.float64)
        wi_new /= np.linalg.norm(wi_new, axis=1, keepdims=True)
        sgn = np.sign(np.sum(wi_new * ng[k], axis=1, keepdims=True))
        no = p[k] + ng[k] * sgn * self.eps
        return (act[k], np.ascontiguousarray(no, np.float32), np.ascontiguousarray(wi_new, np.float32),
                nb[k], pdf64[k], p[k])

    # -- the whole image
    def render(self, progress=False) -> RenderResult:
        s = self.s
        npx = s.width * s.height
        per = max(1, s.batch_paths // s.spp)
        batches = [(a, min(npx, a + per)) for a in range(0, npx, per)]
        film = Film(s.width, s.height)
        totals = _Counters()
        lock = threading.Lock()
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=npx * s.spp, unit="path", unit_scale=True, file=sys.stderr, leave=False,
                       desc="render")

        def work(rng):
            numba.set_num_threads(1)
            values, c = self.trace_batch(*rng)
            film.put(rng[0], rng[1], values)
            with lock:
                totals.rays += c.rays
                totals.shadow_rays += c.shadow_rays
                totals.embree_s += c.embree_s
                if bar is not None:
                    bar.update((rng[1] - rng[0]) * s.spp)

        t0 = time.perf_counter()
        try:
            with ThreadPoolExecutor(max_workers=s.threads) as pool:
                for fut in [pool.submit(work, b) for b in batches]:
                    fut.result()
        finally:
            if bar is not None:
                bar.close()
        seconds = time.perf_counter() - t0
        paths = npx * s.spp
        stats = dict(resolution=[s.width, s.height], spp=s.spp, max_depth=s.max_depth, threads=s.threads,
                     strategy=s.strategy, seed=s.seed, triangles=int(self.scene.triangle_count),
                     lights=len(self.lights), paths=paths, rays_cast=totals.rays + totals.shadow_rays,
                     camera_and_bounce_rays=totals.rays, shadow_rays=totals.shadow_rays,
                     seconds=round(seconds, 4), paths_per_second=paths / seconds if seconds > 0 else None,
                     embree_seconds=round(totals.embree_s, 4),
                     embree_fraction=totals.embree_s / (seconds * s.threads) if seconds > 0 else None,
                     embree=self.embree_backend, path=self.path)
        return RenderResult(film.aovs(), stats)

    @property
    def embree_backend(self):
        """How rays are cast: ``"embree4 nogil"`` (robust or not) or ``"embreex"``."""
        if self._rt is None:
            return "embreex"
        from usdsmits.trace.embree import ROBUST
        return "embree4 nogil" + (" robust" if ROBUST else "")


def _subset_args(args, idx):
    F = args[0]
    return (np.ascontiguousarray(F[:, idx]),) + tuple(args[1:])


def _subset(sd: _Shade, ok):
    idx = np.flatnonzero(ok)
    args = _subset_args(sd.args, idx) if sd.args[0].shape[1] > 1 else sd.args
    em = None if sd.emission is None else sd.emission[idx]
    pr = None if sd.presence is None else sd.presence[idx]
    return _Shade(args, em, pr)


def _mix_py(x):
    mask = 0xFFFFFFFFFFFFFFFF
    x &= mask
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & mask
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & mask
    return x ^ (x >> 31)


# ----------------------------------------------------------------------------------------------
# from files

def render(path, *, material=None, camera=None, settings: RenderSettings | None = None, progress=False):
    """Load ``path`` (USD or a mesh file), its lights, materials and camera, and render it.

    ``material``: a Smits material file bound to everything (mesh files).  ``camera``: a camera prim
    path or name; default the stage's first camera, else :func:`~usdsmits.trace.camera.framing_camera`.
    Lights: the stage's UsdLux lights; a stage without any light (and a mesh file) gets
    :func:`~usdsmits.trace.lights.default_dome` (white, radiance 1).
    """
    from usdsmits.trace.camera import find_camera, framing_camera
    from usdsmits.trace.lights import default_dome, load_lights
    from usdsmits.trace.scene import load_scene

    settings = settings or RenderSettings()
    settings.check()
    src = os.fspath(path)
    ext = os.path.splitext(src)[1].lower()
    is_usd = ext in (".usd", ".usda", ".usdc", ".usdz")
    stage = None
    up = "Y"
    if is_usd:
        from pxr import Usd, UsdGeom
        if not os.path.exists(src):
            raise SmitsError(f"{src}: no such file")
        try:
            stage = Usd.Stage.Open(src)
        except Exception as exc:
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise SmitsError(f"{src}: cannot open as USD ({msg})") from None
        from usdsmits.trace.scene import load_usd_scene
        scene = load_usd_scene(stage)
        scene.source = src
        lights = load_lights(stage, add_default_dome=False)
        up = str(UsdGeom.GetStageUpAxis(stage))
    else:
        scene = load_scene(src)
        lights = []
    if not lights:
        lights = [default_dome()]
    shaders = material_shaders(scene, stage, material_file=material)
    cam = find_camera(scene, camera, src)
    if cam is None:
        cam = framing_camera(scene.bounds, settings.width, settings.height, up)
    integ = Integrator(scene, lights, shaders, cam, settings)
    result = integ.render(progress=progress)
    result.stats["file"] = src
    result.stats["camera"] = cam.path
    return result
