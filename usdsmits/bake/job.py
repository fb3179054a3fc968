"""``usdsmits bake``: standin bakes as resumable, farm-splittable jobs (DESIGN.md section 7).

A bake of the prim ``--prim`` (default: the stage's defaultPrim) of ``INPUT`` into ``OUTDIR``:

1. **Texels.**  Every mesh under the prim is rasterized in UV space (:func:`usdsmits.bake.rasterize`,
   per UDIM tile, ``--resolution`` texels per tile side, 1 to :data:`MAX_RESOLUTION` = 16384).
   Texels are numbered in a fixed order:
   mesh (scene order), UDIM tile (ascending), row-major within the tile; ``T`` texels in all.
   A mesh without UVs is an error naming it unless ``auto_uv`` (xatlas; triangle meshes only, the
   new st is authored on the standin).
2. **Provenance.**  ``materialDigest`` = sha256 over the bound materials' network digests
   (:func:`usdsmits.usd.material.network_digest` of every context they have) and the bytes of the
   texture files their Smits networks read; ``geometryDigest`` = sha256 over the baked meshes'
   triangles (positions, normals, st, tangents, material indices, prim paths) and, when
   lighting or ao is baked, every triangle of the stage and its lights (occluders and emitters
   change the result); ``settings`` = the JSON of the bake settings; the tool version.  The job
   digest is the sha256 of the four.  When ``OUTDIR/<name>_standin.usda`` records the same four
   in ``SmitsStandinAPI`` and every file it references exists, the bake is skipped (unless
   ``force``).
3. **Work tiles.**  ``tile=(K, N)`` bakes texels ``[K*T//N, (K+1)*T//N)`` into
   ``OUTDIR/.work/<digest>/tile_K_of_N.npz`` (written to a temporary name, then renamed) and
   stops; every random number is seeded from the texel's global index, and every per-texel
   computation is pointwise, so the result does not depend on ``N``.  A full bake runs the tiles
   ``0..N-1`` in one process (``N = ceil(T / tile_texels)``, or the ``N`` of tile files already in
   the work folder) and skips those already present: a killed bake started again resumes.
   Tile files hold float32 values, the precision of every output (USD ``float`` attributes,
   half-float EXR, 8-bit PNG); a value that is the same (bit for bit) over a tile's texels of a
   mesh is stored once.  A full bake also keeps every tile it computes in memory and assembles
   from there (the values its tile files hold), reading only the tiles an earlier run left.  Material-only bakes run ``threads`` tiles at once.
4. **Assembly** (:func:`merge`, automatic at the end of a full bake): the tile files (one complete
   set ``0..N-1``) are concatenated, every product is written per mesh and UDIM tile as an image
   (dilated with :func:`usdsmits.bake.dilate`, :func:`usdsmits.bake.default_padding` rings),
   outputs that do not vary over the texels collapse to constants, the standin layer is written,
   then the work folder is removed.  Files are written to temporary names and renamed: nothing
   partial is ever at an output path, and a kill at any point followed by a rerun gives the
   same files.  The input is only read.

Standin layer (``OUTDIR/<name>_standin.usda``)
---------------------------------------------
::

    def Xform "<name>" (variants = {standin = "standin"}; apiSchemas = [SmitsStandinAPI])
        variantSet "standin":
            "full":    references @<relative input>@</source/prim>
            "standin": references @<relative input>@</source/prim>, and over every baked mesh
                       (and its material GeomSubsets) material:binding = </<name>/StandinLooks/<mesh>>
        def Scope "StandinLooks"
            def Material "<mesh>"   outputs:smits:surface  (one SmitsSurface, textures)
                                    outputs:surface        (UsdPreviewSurface)
                                    outputs:mtlx:surface   (OpenPBR)

The reference lives inside each variant so switching composes the source either way; the
standin variant's local ``over`` binding opinions are stronger than the referenced ones (LIVRPS:
a variant's own specs beat the arcs it introduces).  The materials are outside the variant set
(unbound and harmless in ``full``).  Textures go to ``OUTDIR/<name>_textures/<mesh>_<key>.exr``
(``.<UDIM>`` for meshes over several tiles; ``<mesh>_ao.png`` 8-bit), with ``--tx`` also a
mipmapped ``.tx`` (OpenImageIO ``make_texture``) that the networks use instead.  EXR is half float
(the normal map float).

Products: ``material`` (always needed by the others' albedo), ``lighting`` (the emissive
texture: ``emissiveColor`` of UsdPreviewSurface and of the Smits surface, ``emission_color``
with ``emission_luminance`` 1 in OpenPBR; baked lighting is added to the material's own
emission), ``ao`` (``occlusion`` of UsdPreviewSurface, plus the texture).  See
:mod:`usdsmits.bake.products` for what each computes.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from usdsmits.bake.products import AO_DISTANCE, SUPERSAMPLE, check_products
from usdsmits.conversion import _is_constant, _repeats_first_row
from usdsmits.errors import SmitsError

__all__ = ["BakeSettings", "BakeReport", "bake", "merge", "standin_path", "TILE_TEXELS", "MAX_RESOLUTION"]

#: Texels per work tile of a full bake (the resume granularity).
TILE_TEXELS = 65536
#: Largest ``--resolution`` (texels per UDIM tile side): 16384² texels of float64 products per tile
#: already need tens of GB while assembling.
MAX_RESOLUTION = 16384
WORK = ".work"


@dataclass
class BakeSettings:
    resolution: int = 512
    products: tuple = ("material",)
    spp: int = 16
    max_depth: int = 5
    auto_uv: bool = False
    tx: bool = False
    supersample: int = SUPERSAMPLE
    seed: int = 0

    def check(self):
        self.products = check_products(tuple(self.products))
        for name in ("resolution", "spp", "max_depth", "supersample"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise SmitsError(f"--{name.replace('_', '-')}: must be a positive integer, got {v!r}")
        if self.resolution > MAX_RESOLUTION:
            raise SmitsError(f"--resolution: at most {MAX_RESOLUTION}, got {self.resolution}")
        return self

    def as_dict(self, prim: str, lights_digest: str) -> dict:
        d = dict(resolution=int(self.resolution), products=list(self.products), auto_uv=bool(self.auto_uv),
                 tx=bool(self.tx), supersample=int(self.supersample), prim=prim, texture_format="exr-half")
        if "lighting" in self.products or "ao" in self.products:
            d.update(spp=int(self.spp), seed=int(self.seed))
        if "lighting" in self.products:
            d.update(max_depth=int(self.max_depth), lights=lights_digest)
        if "ao" in self.products:
            d.update(ao_distance=AO_DISTANCE)
        return d


@dataclass
class BakeReport:
    status: str                     # baked | skipped | tile | merged
    output: str
    digest: str = ""
    texels: int = 0
    tiles: str = ""
    textures: list = field(default_factory=list)
    constants: dict = field(default_factory=dict)
    seconds: float = 0.0
    notes: list = field(default_factory=list)

    def as_dict(self):
        return dataclasses.asdict(self)


def standin_path(outdir: str, name: str) -> str:
    return os.path.join(os.path.abspath(outdir), f"{name}_standin.usda")


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "mesh"


def _sha(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str(p.dtype).encode() + str(p.shape).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        else:
            h.update(str(p).encode())
        h.update(b"\0")
    return h.hexdigest()


def _file_sha(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write_bytes(path, data: bytes):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------- the job

class _Job:
    """Everything a bake of one input needs, recomputed deterministically in every process."""

    def __init__(self, source, outdir, prim, settings: BakeSettings, threads=1):
        import warnings

        from pxr import Usd, UsdGeom

        from usdsmits.bake.raster import rasterize
        from usdsmits.trace.scene import load_usd_scene

        self.source = os.path.abspath(os.fspath(source))
        self.outdir = os.path.abspath(os.fspath(outdir))
        self.settings = settings.check()
        self.threads = max(1, int(threads))
        if not os.path.isfile(self.source):
            raise SmitsError(f"{source}: no such file")
        try:
            stage = Usd.Stage.Open(self.source)
        except Exception as exc:  # Tf.ErrorException
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise SmitsError(f"{source}: cannot open as USD ({msg})") from None
        if stage is None:
            raise SmitsError(f"{source}: cannot open as USD")
        self.stage = stage
        if prim:
            p = stage.GetPrimAtPath(prim) if prim.startswith("/") else None
            if not p:
                raise SmitsError(f"{source}: no prim {prim}")
        else:
            p = stage.GetDefaultPrim()
            if not p:
                roots = [c for c in stage.GetPseudoRoot().GetChildren() if c.IsDefined() and not c.IsAbstract()]
                if not roots:
                    raise SmitsError(f"{source}: no defaultPrim and no root prim to bake")
                p = roots[0]
        self.prim = p
        self.prim_path = str(p.GetPath())
        self.name = _safe(p.GetName())
        self.up_axis = str(UsdGeom.GetStageUpAxis(stage))
        self.mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            self.scene = load_usd_scene(stage)
        self.notes = sorted({str(w.message).splitlines()[0] for w in caught
                             if not issubclass(w.category, DeprecationWarning)})
        self.scene.source = self.source
        prefix = self.prim_path.rstrip("/") + "/"
        self.mesh_ids = [i for i, m in enumerate(self.scene.meshes)
                         if m.path == self.prim_path or m.path.startswith(prefix)]
        if not self.mesh_ids:
            raise SmitsError(f"{source}: {self.prim_path}: no mesh to bake under this prim")
        for i in self.mesh_ids:
            m = self.scene.meshes[i]
            if m.instance >= 0 or self.stage.GetPrimAtPath(m.path).IsInstanceProxy():
                raise SmitsError(f"{source}: {m.path}: instanced geometry cannot be baked (make the prototype "
                                 f"instanceable=false or bake the prototype)")
            if not m.has_uv and not settings.auto_uv:
                raise SmitsError(f"{source}: {m.path}: mesh has no texture coordinates (primvars:st) to bake "
                                 f"into; author UVs or use --auto-uv")
            bad = _non_finite_normals(self.stage.GetPrimAtPath(m.path))
            if bad:
                raise SmitsError(f"{source}: {m.path}: {bad} authored normals are NaN or infinite; fix them (or "
                                 f"remove the normals to bake with face normals)")
        # rasters
        self.rasters = []
        res = int(settings.resolution)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for i in self.mesh_ids:
                self.rasters.append(rasterize(self.scene, i, res, auto_uv=settings.auto_uv))
        self.notes += sorted({str(w.message).splitlines()[0] for w in caught
                              if not issubclass(w.category, DeprecationWarning)})
        self.counts = [r.covered_texels for r in self.rasters]
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        self.total = int(self.offsets[-1])
        if self.total == 0:
            rep = [r.report for r in self.rasters]
            if all(x.degenerate_uv == x.triangles for x in rep):
                raise SmitsError(f"{source}: {self.prim_path}: every triangle has zero UV area (degenerate st: "
                                 f"all corners at one point or on one line); nothing to bake into")
            raise SmitsError(f"{source}: {self.prim_path}: the meshes cover no texel at resolution {res}")
        names, used = [], set()
        for i in self.mesh_ids:
            base = _safe(self.scene.meshes[i].path.rsplit("/", 1)[-1])
            nm, k = base, 1
            while nm in used:
                k += 1
                nm = f"{base}_{k}"
            used.add(nm)
            names.append(nm)
        self.mesh_names = names
        self._texels = {}
        self._digests()

    # -- provenance
    def _digests(self):
        from usdsmits.conversion import _graph_textures
        from usdsmits.usd.material import read_material

        sc = self.scene
        mats = set()
        geo = []
        for i in self.mesh_ids:
            m = sc.meshes[i]
            sl = slice(m.first, m.first + m.count)
            mats.update(int(x) for x in np.unique(sc.material[sl]))
            geo += [m.path, sc.positions[sl], sc.normals[sl], sc.st[sl], sc.tangents[sl], sc.material[sl]]
        mparts = []
        for mi in sorted(mats):
            if mi < 0:
                mparts.append("<unbound>")
                continue
            path = sc.materials[mi]
            prim = self.stage.GetPrimAtPath(path)
            from usdsmits.usd.material import network_digest
            for ctx in ("smits", "mtlx", "universal"):
                out = "outputs:surface" if ctx == "universal" else f"outputs:{ctx}:surface"
                attr = prim.GetAttribute(out) if prim else None
                if attr and attr.HasAuthoredConnections():
                    mparts.append(f"{path}:{ctx}:{network_digest(prim, ctx)}")
            if prim and prim.GetAttribute("outputs:smits:surface"):
                try:
                    files, _ = _graph_textures(read_material(prim))
                except SmitsError:
                    files = []
                for f, _t in sorted(files):
                    if os.path.isfile(f):
                        mparts.append(f"{os.path.basename(f)}:{_file_sha(f)}")
        self.material_digest = _sha(*mparts)
        lights = ""
        if "lighting" in self.settings.products or "ao" in self.settings.products:
            geo += ["scene", sc.positions]
        if "lighting" in self.settings.products:
            lights = self._lights_digest()
            geo += ["lights", lights]
        self.geometry_digest = _sha(*geo)
        self.settings_dict = self.settings.as_dict(self.prim_path, lights)
        self.settings_json = json.dumps(self.settings_dict, sort_keys=True, separators=(",", ":"))
        from usdsmits import __version__
        self.version = __version__
        self.digest = _sha(self.material_digest, self.geometry_digest, self.settings_json, self.version)

    def _lights_digest(self):
        from usdsmits.trace.lights import load_lights

        lights = self.lights()
        parts = []
        for lt in lights:
            parts.append(type(lt).__name__)
            for k, v in sorted(vars(lt).items()):
                if isinstance(v, (int, float, str, bool)) or isinstance(v, np.ndarray):
                    parts.append(f"{k}={np.asarray(v).round(9).tolist() if isinstance(v, np.ndarray) else v}")
        del load_lights
        return _sha(*parts)

    def lights(self):
        if not hasattr(self, "_lights"):
            from usdsmits.trace.lights import default_dome, load_lights
            self._lights = load_lights(self.stage, add_default_dome=False) or [default_dome()]
        return self._lights

    # -- paths
    @property
    def output(self):
        return standin_path(self.outdir, self.name)

    @property
    def workdir(self):
        return os.path.join(self.outdir, WORK, self.digest[:24])

    @property
    def texdir(self):
        return os.path.join(self.outdir, f"{self.name}_textures")

    def tile_file(self, k, n):
        return os.path.join(self.workdir, f"tile_{k}_of_{n}.npz")

    # -- texels of one mesh, concatenated over its UDIM tiles
    def texels(self, j):
        if j not in self._texels:
            r = self.rasters[j]
            tiles = [r.tiles[t] for t in sorted(r.tiles)]

            def cat(key):           # one UDIM tile: its arrays as they are (read only here), no copy
                return getattr(tiles[0], key) if len(tiles) == 1 else \
                    np.concatenate([getattr(t, key) for t in tiles])

            self._texels[j] = dict(st=np.asarray(cat("st"), np.float64), position=cat("position"),
                                   normal=cat("normal"), tangent=cat("tangent"), triangle=cat("triangle"))
        return self._texels[j]

    def up_to_date(self) -> bool:
        from pxr import Sdf

        out = self.output
        if not os.path.isfile(out):
            return False
        try:
            layer = Sdf.Layer.OpenAsAnonymous(out)
        except Exception:
            return False
        if layer is None:
            return False
        spec = layer.GetPrimAtPath(f"/{self.name}")
        if spec is None:
            return False

        def val(name):
            a = spec.attributes.get(f"smits:standin:{name}")
            return a.default if a is not None else None

        if (val("materialDigest"), val("geometryDigest"), val("settings"), val("toolVersion")) != \
                (self.material_digest, self.geometry_digest, self.settings_json, self.version):
            return False
        return all(os.path.exists(p) for p in _layer_assets(layer, os.path.dirname(out)))


def _non_finite_normals(prim) -> int:
    """How many authored normals (``primvars:normals``, else ``normals``) of the mesh ``prim`` are not
    finite (the scene loader would ignore them with a warning; a bake refuses them)."""
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    if not mesh:
        return 0
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
    vals = pv.Get() if pv and pv.HasValue() else mesh.GetNormalsAttr().Get()
    if vals is None or len(vals) == 0:
        return 0
    a = np.asarray(vals, np.float64).reshape(-1, 3)
    return int(np.count_nonzero(~np.isfinite(a).all(axis=1)))


def _check_writable(outdir):
    """One-line error when ``outdir`` cannot be created or written (before any work is done)."""
    probe = outdir
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise SmitsError(f"{outdir}: cannot create the output folder ({probe} is not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise SmitsError(f"{outdir}: output folder not writable ({probe}: permission denied)")


def _layer_assets(layer, folder):
    from pxr import Sdf

    found = []

    def visit(path):
        if path.IsPropertyPath():
            spec = layer.GetPropertyAtPath(path)
            if isinstance(spec, Sdf.AttributeSpec) and spec.typeName == Sdf.ValueTypeNames.Asset:
                v = spec.default
                if v is not None and getattr(v, "path", ""):
                    found.append(os.path.normpath(os.path.join(folder, v.path)))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return found


# ---------------------------------------------------------------------------------------------- tiles

def _tile_range(total, k, n):
    return (k * total) // n, ((k + 1) * total) // n


#: Suffix of a tile file entry holding the first row of an array whose rows are all the same
#: (bit for bit) over the tile's texels of that mesh; the loader repeats it.
ROW0 = "@row0"


def _rows_bitwise_equal(v):
    v = np.ascontiguousarray(v)
    if v.shape[0] <= 1 or v.dtype.itemsize not in (4, 8):
        return False
    bits = v.reshape(-1).view(np.uint32 if v.dtype.itemsize == 4 else np.uint64)
    return bool(_repeats_first_row(bits, v.size // v.shape[0]))


class _Results:
    """The bake's per-texel values in memory, one float32 array per mesh and key over all of the
    mesh's texels, filled tile by tile (by the tile workers, each into its own rows) or from tile
    files already on disk; the assembly reads them without a round trip through the tile files.
    ``filled[j][key]`` counts the rows written, so a tile that lacks a key is caught as before."""

    def __init__(self, job: _Job):
        import threading

        self.job = job
        self.arrays = [dict() for _ in job.mesh_ids]
        self.filled = [dict() for _ in job.mesh_ids]
        self.strings = {}               # tile k -> its strings ({"j/key": value})
        self._lock = threading.Lock()

    def rows(self, j, key, lo, hi, tail, dtype=np.float32):
        """Rows ``lo:hi`` (mesh-local texels) of mesh ``j``'s ``key`` array (allocated on first use)."""
        arr = self.arrays[j].get(key)
        if arr is None:
            with self._lock:
                arr = self.arrays[j].get(key)
                if arr is None:
                    arr = np.zeros((int(self.job.counts[j]),) + tuple(tail), dtype)
                    self.arrays[j][key] = arr
                    self.filled[j][key] = 0
        if arr.shape[1:] != tuple(tail):
            raise SmitsError(f"{self.job.workdir}: mesh {self.job.mesh_names[j]}: {key} has shape {tail} in one "
                             f"tile and {arr.shape[1:]} in another")
        with self._lock:
            self.filled[j][key] += hi - lo
        return arr[lo:hi]


def _compute_tile(job: _Job, k, n, tracer_box, progress, results: _Results | None = None):
    """Bake tile ``k`` of ``n`` into its tile file (and, with ``results``, into those arrays)."""
    from usdsmits.bake.products import (DISTINCT_BLOCK, EVAL_BLOCK, Tracer, ao_product, fitted_albedo,
                                        material_products, material_sources, scatter_rows, start_lighting)

    a, b = _tile_range(job.total, k, n)
    s = job.settings
    if "sources" not in tracer_box:
        tracer_box["sources"] = material_sources(job.scene, job.stage)
    sources = tracer_box["sources"]
    need_trace = "lighting" in s.products or "ao" in s.products
    # traced blocks stay small (the paths' memory); a material-only block is the run of texels
    # searched for identical inputs (each distinct one fitted once)
    block = EVAL_BLOCK if need_trace else DISTINCT_BLOCK
    if need_trace and "tracer" not in tracer_box:
        tracer_box["tracer"] = Tracer(job.scene, job.stage, job.lights(), s.spp, s.max_depth, job.threads, s.seed)
    data = {}
    strings = {}
    for j in range(len(job.mesh_ids)):
        off = int(job.offsets[j])
        lo, hi = max(a, off), min(b, int(job.offsets[j + 1]))
        if lo >= hi:
            continue
        tex = job.texels(j)
        r = job.rasters[j]
        dest = {}        # key -> float32 rows of this tile (views into ``results`` when given)

        def rows(key, tail):
            if key not in dest:
                if results is not None:
                    dest[key] = results.rows(j, key, lo - off, hi - off, tail)
                else:
                    dest[key] = np.zeros((hi - lo,) + tuple(tail), np.float32)
            return dest[key]

        for c0 in range(lo, hi, block):
            c1 = min(hi, c0 + block)
            sl = slice(c0 - off, c1 - off)
            tri = tex["triangle"][sl]
            if "lighting" in s.products:        # traced on the tracer's threads while the material is evaluated
                lighting = start_lighting(tracer_box["tracer"], c0, tex["position"][sl], tex["normal"][sl],
                                          tex["tangent"][sl], tri)
            sink = None
            if "lighting" not in s.products:          # the fitted values straight into the tile's float32 rows
                def sink(key, where, v, inv, c0=c0):
                    v = np.asarray(v)
                    dst = rows(key, v.shape[1:])
                    if isinstance(where, slice):
                        where = slice(c0 - lo + where.start, c0 - lo + where.stop)
                    else:
                        where = c0 - lo + where
                    if inv is None:
                        dst[where] = v
                    elif isinstance(where, slice):
                        scatter_rows(v.reshape(v.shape[0], -1), inv, dst[where].reshape(len(inv), -1))
                    else:
                        dst[where] = np.take(v, inv, axis=0)
            arrays, strs = material_products(sources, job.scene.material[tri], tex["st"][sl], tex["position"][sl],
                                             r.width, r.height, s.supersample, sink=sink)
            if "lighting" in s.products:
                arrays["lighting"], arrays["radiance"] = lighting(fitted_albedo(arrays))
            if "ao" in s.products:
                arrays["ao"] = ao_product(tracer_box["tracer"], c0, tex["position"][sl], tex["normal"][sl],
                                          tex["tangent"][sl], tri)
            for key, v in arrays.items():
                v = np.asarray(v)
                rows(key, v.shape[1:])[c0 - lo:c1 - lo] = v          # one cast to float32, no concatenation
            for key, v in strs.items():
                sk = f"{j}/{key}"
                if not (key == "preview.opacity_mode" and strings.get(sk) == "presence"):
                    strings[sk] = v
            if progress is not None:
                progress(c1 - c0)
        for key, v in dest.items():
            if _rows_bitwise_equal(v):          # the same in every texel of the tile: its first row
                data[f"{j}/{key}{ROW0}"] = v[:1]
            else:
                data[f"{j}/{key}"] = v
    if results is not None:
        results.strings[k] = strings
    data["__strings__"] = np.array(json.dumps(strings, sort_keys=True))
    data["__range__"] = np.array([a, b], np.int64)
    os.makedirs(job.workdir, exist_ok=True)
    path = job.tile_file(k, n)
    tmp = f"{path[:-4]}.tmp{os.getpid()}.npz"
    np.savez(tmp, **data)
    os.replace(tmp, path)
    return path


def _existing_n(job: _Job):
    """N of the tile files already in the work folder (the one with most tiles), or None."""
    found = {}
    for p in glob.glob(os.path.join(job.workdir, "tile_*_of_*.npz")):
        parts = os.path.basename(p)[:-4].split("_")
        try:
            k, n = int(parts[1]), int(parts[3])
        except (IndexError, ValueError):
            continue
        if 0 <= k < n:
            found.setdefault(n, set()).add(k)
    if not found:
        return None, {}
    n = max(found, key=lambda x: (len(found[x]) / x, x))
    return n, found


def _write_manifest(job: _Job):
    os.makedirs(job.workdir, exist_ok=True)
    path = os.path.join(job.workdir, "manifest.json")
    if os.path.exists(path):
        return
    data = dict(source=job.source, prim=job.prim_path, settings=dataclasses.asdict(job.settings), digest=job.digest,
                texels=job.total)
    data["settings"]["products"] = list(job.settings.products)
    _atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def _bar(total, enabled, desc):
    if enabled is False or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="texel", unit_scale=True, file=sys.stderr, leave=False,
                disable=None if enabled is None else False)


def _set_threads(threads):
    import numba
    try:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    except Exception:  # pragma: no cover
        pass
    try:
        import OpenImageIO as oiio
        oiio.attribute("threads", max(1, int(threads)))
    except Exception:  # pragma: no cover
        pass


def _small_pages(fn):
    """``fn`` with numpy's madvise(MADV_HUGEPAGE) on its big arrays off while it runs (the setting
    before it is restored after, also on errors).

    A bake allocates, fills and frees arrays of tens of MB for every run of texels and every
    texture image; with transparent huge pages in ``madvise`` mode (numpy asks for them on arrays
    of 4 MB and more) their first touches cost more kernel time than the 4 KB pages do: the
    2048² material bake of bench/bake.py took a median 32.3 s of process CPU with them and 27.1 s
    without, in interleaved rounds in one process (sys time 3.4-5.0 s -> 1.4-3.1 s)."""
    import functools

    @functools.wraps(fn)
    def run(*args, **kwargs):
        try:
            from numpy._core.multiarray import _set_madvise_hugepage
        except ImportError:                     # numpy 1.x
            try:
                from numpy.core.multiarray import _set_madvise_hugepage
            except ImportError:                 # pragma: no cover - no such switch: nothing to change
                return fn(*args, **kwargs)
        before = _set_madvise_hugepage(False)
        try:
            return fn(*args, **kwargs)
        finally:
            _set_madvise_hugepage(before)
    return run


@_small_pages
def bake(source, outdir, *, prim=None, settings: BakeSettings | None = None, tile=None, threads=1, force=False,
         progress=None, tile_texels=TILE_TEXELS) -> BakeReport:
    """Bake the standin of ``prim`` of ``source`` into ``outdir`` (see the module text).

    ``tile``: ``(K, N)`` bakes one share of the texels into the work folder and returns (status
    ``tile``); assemble with :func:`merge`.  ``force``: bake even when the standin is up to date.
    ``progress``: a progress bar on stderr (None: when stderr is a terminal).
    """
    t0 = time.time()
    settings = settings or BakeSettings()
    outdir = os.path.abspath(os.fspath(outdir))
    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise SmitsError(f"{outdir}: -o must be a folder")
    _check_writable(outdir)
    if tile is not None:
        k, n = (int(x) for x in tile)
        if not (n >= 1 and 0 <= k < n):
            raise SmitsError(f"--tile: expected K/N with 0 <= K < N, got {k}/{n}")
    _set_threads(threads)
    job = _Job(source, outdir, prim, settings, threads)
    src_real = os.path.realpath(job.source)
    if os.path.realpath(job.output) == src_real:
        raise SmitsError(f"{job.output}: refusing to write over the input {job.source}")
    if not force and job.up_to_date():
        return BakeReport("skipped", job.output, job.digest, job.total, notes=["up to date (SmitsStandinAPI digests "
                                                                                "match)"],
                          seconds=round(time.time() - t0, 3))
    try:
        os.makedirs(outdir, exist_ok=True)
    except OSError as exc:
        raise SmitsError(f"{outdir}: cannot create the output folder ({exc.strerror or exc})") from None
    if force and tile is None and os.path.isdir(job.workdir):
        shutil.rmtree(job.workdir)
    _write_manifest(job)
    box = {}
    if tile is not None:
        k, n = tile
        a, b = _tile_range(job.total, k, n)
        if not os.path.exists(job.tile_file(k, n)):
            bar = _bar(b - a, progress, f"bake {k}/{n}")
            try:
                _compute_tile(job, k, n, box, bar.update if bar else None)
            finally:
                if bar is not None:
                    bar.close()
        return BakeReport("tile", job.tile_file(k, n), job.digest, b - a, tiles=f"{k}/{n}",
                          seconds=round(time.time() - t0, 3), notes=job.notes)
    n, found = _existing_n(job)
    if n is None:
        n = max(1, math.ceil(job.total / max(1, int(tile_texels))))
    have = found.get(n, set())
    todo = [k for k in range(n) if k not in have]
    left = sum(_tile_range(job.total, k, n)[1] - _tile_range(job.total, k, n)[0] for k in todo)
    bar = _bar(left, progress, "bake")
    results = _Results(job)
    try:
        traced = "lighting" in settings.products or "ao" in settings.products
        workers = min(max(1, int(threads)), len(todo))
        if traced or workers <= 1:
            # the tracer runs its own threads
            for k in todo:
                _compute_tile(job, k, n, box, bar.update if bar else None, results)
        else:
            # material only: tiles are pointwise and land in their own files, so ``threads``
            # tiles run at once (numpy and the numba kernels release the GIL)
            from concurrent.futures import ThreadPoolExecutor

            from usdsmits.bake.products import material_sources

            box["sources"] = material_sources(job.scene, job.stage)
            with ThreadPoolExecutor(workers) as pool:
                for f in [pool.submit(_compute_tile, job, k, n, box, bar.update if bar else None, results)
                          for k in todo]:
                    f.result()
    finally:
        if bar is not None:
            bar.close()
    rep = _assemble(job, n, results)
    del results
    rep.status = "baked"
    rep.seconds = round(time.time() - t0, 3)
    return rep


@_small_pages
def merge(outdir, *, threads=1, progress=None) -> BakeReport:
    """Assemble the standin from the complete tile sets in ``outdir/.work`` (after ``--tile`` tasks)."""
    t0 = time.time()
    outdir = os.path.abspath(os.fspath(outdir))
    manifests = sorted(glob.glob(os.path.join(outdir, WORK, "*", "manifest.json")))
    if not manifests:
        raise SmitsError(f"{outdir}: nothing to merge (no {WORK}/<digest>/manifest.json; run the --tile tasks first)")
    _set_threads(threads)
    reports = []
    for mpath in manifests:
        with open(mpath) as fh:
            man = json.load(fh)
        st = dict(man["settings"])
        st["products"] = tuple(st["products"])
        job = _Job(man["source"], outdir, man["prim"], BakeSettings(**st), threads)
        if job.digest != man["digest"]:
            raise SmitsError(f"{man['source']}: the input or its materials changed since the tiles in "
                             f"{os.path.dirname(mpath)} were baked; bake again")
        n, found = _existing_n(job)
        complete = [m for m, ks in found.items() if len(ks) == m]
        if not complete:
            missing = (", ".join(f"{k}/{n}" for k in range(n) if k not in found.get(n, set()))) if n else "all"
            raise SmitsError(f"{job.workdir}: tiles missing ({missing}); run those --tile tasks first")
        rep = _assemble(job, max(complete))
        rep.status = "merged"
        rep.seconds = round(time.time() - t0, 3)
        reports.append(rep)
    return reports[0] if len(reports) == 1 else BakeReport("merged", ", ".join(r.output for r in reports),
                                                            textures=sum((r.textures for r in reports), []))


# ---------------------------------------------------------------------------------------------- assembly

class _TextureWriter:
    """The ``baker`` interface of :mod:`usdsmits.conversion` (``write(name, key, values, res)``) for
    per-texel values of one mesh: scattered into its UDIM tile images, dilated, written atomically.

    With a thread ``pool`` the images are made and written in the background: ``write`` returns the
    (deterministic) path at once, and :meth:`finish` waits for every image and raises the first
    error; the layer that references them is committed only after that."""

    def __init__(self, folder, raster, tx, pool=None, workers=1):
        self.folder = folder
        self.raster = raster
        self.tx = tx
        self.pool = pool
        self.max_pending = 2 * max(1, int(workers)) + 2      # images in flight (bounded memory)
        self.pending: dict[str, object] = {}
        self.written: list[str] = []
        self._masks: dict[int, np.ndarray] = {}

    def finish(self):
        """Wait for the background writes; raise the first error (after all of them ended)."""
        from concurrent.futures import wait

        futures = list(self.pending.values())
        self.pending.clear()
        wait(futures)
        for f in futures:
            f.result()

    def write(self, name, key, values, res=None):
        os.makedirs(self.folder, exist_ok=True)
        v = np.asarray(values)          # any float dtype: the images are float32 (one cast, in image())
        tiles = [self.raster.tiles[t] for t in sorted(self.raster.tiles)]
        if v.shape[0] != sum(t.count for t in tiles):
            raise SmitsError(f"{name} {key}: {v.shape[0]} values for {sum(t.count for t in tiles)} texels")
        png = key == "ao"
        ext = ".png" if png else ".exr"
        udim = len(tiles) > 1 or tiles[0].tile != 1001
        stem = f"{_safe(name)}_{key}"
        authored = os.path.join(self.folder, f"{stem}.<UDIM>{ext}" if udim else f"{stem}{ext}")
        off = 0
        for t in tiles:
            part = v[off:off + t.count]
            off += t.count
            path = authored.replace("<UDIM>", str(t.tile))
            if self.pool is None:
                self._write_tile(t, part, path, png, ext, key)
                continue
            if path in self.pending:            # the same image again: after the first one
                self.pending.pop(path).result()
            while len(self.pending) >= self.max_pending:
                self.pending.pop(next(iter(self.pending))).result()
            self.pending[path] = self.pool.submit(self._write_tile, t, part, path, png, ext, key)
        if self.tx:
            return authored[:-len(ext)] + ".tx"
        return authored

    def _write_tile(self, t, part, path, png, ext, key):
        import OpenImageIO as oiio

        from usdsmits.bake.raster import default_padding, dilate

        img = t.image(part, dtype=np.float32)
        mask = self._masks.get(t.tile)
        if mask is None:                      # one coverage mask per UDIM tile, shared by its images
            mask = self._masks.setdefault(t.tile, t.mask)
        img = dilate(img, mask, default_padding((t.width, t.height)))
        if png:
            data = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
            fmt = oiio.UINT8
        elif key == "normal":
            data, fmt = img, oiio.FLOAT
        else:
            # half in numpy (round to nearest even, as OpenEXR's half does: the same bits) is cheaper
            # than OpenImageIO's conversion; values beyond the half range become inf either way
            with np.errstate(over="ignore"):
                data = img.astype(np.float16)
            fmt = oiio.HALF
        spec = oiio.ImageSpec(t.width, t.height, img.shape[2], fmt)
        if not png:
            spec.attribute("compression", "zip")
        tmp = f"{path[:-len(ext)]}.tmp{os.getpid()}{ext}"
        out = oiio.ImageOutput.create(tmp)
        ok = out is not None and out.open(tmp, spec)
        if ok:
            ok = out.write_image(np.ascontiguousarray(data))
            ok = out.close() and ok
        if not ok:
            err = (out.geterror() if out is not None else "") or oiio.geterror()
            if os.path.exists(tmp):
                os.remove(tmp)
            raise SmitsError(f"{path}: cannot write texture: {err}")
        os.replace(tmp, path)
        self.written.append(path)
        if self.tx:
            txp = path[:-len(ext)] + ".tx"
            ttmp = f"{path[:-len(ext)]}.tmp{os.getpid()}.tx"
            cfg = oiio.ImageSpec()
            cfg.attribute("maketx:filtername", "box")
            cfg.attribute("maketx:fixnan", "box3")
            if not oiio.ImageBufAlgo.make_texture(oiio.MakeTxTexture, path, ttmp, cfg):
                raise SmitsError(f"{txp}: make_texture failed: {oiio.geterror()}")
            os.replace(ttmp, txp)
            self.written.append(txp)


def _constants_folded(arrays, count, colors=()):
    """``arrays`` with every per-texel array that is constant over the texels (by :func:`_is_constant`)
    and is ``(N,)``, or ``(N, 3)`` with its key in ``colors``, replaced by its first row, so the
    target writers take it as a constant at once instead of scanning it again (the same value: the
    row they would take; a (3,) value reads as a constant only for a color field)."""
    out = {}
    for key, v in arrays.items():
        if v.shape[0] == count and (v.ndim == 1 or (v.ndim == 2 and v.shape[1] == 3 and key in colors)) \
                and _is_constant(v):
            out[key] = v[0].copy()
        else:
            out[key] = v
    return out


def _load_tiles(job: _Job, n, results: _Results | None = None):
    """Per mesh ``(arrays, strings)`` of the complete tile set ``0..n-1``: the tiles this process
    computed come from ``results`` (the same float32 values their files hold), the others are read
    from their files (checked against this bake's texel ranges) into the same arrays."""
    if results is None:
        results = _Results(job)
    strings = [dict() for _ in job.mesh_ids]
    for k in range(n):
        strs = results.strings.get(k)
        if strs is None:
            with np.load(job.tile_file(k, n)) as z:
                a, b = (int(x) for x in z["__range__"])
                if (a, b) != _tile_range(job.total, k, n):
                    raise SmitsError(f"{job.tile_file(k, n)}: texel range {a}..{b} does not match this bake")
                strs = json.loads(str(z["__strings__"]))
                for key in z.files:
                    if key.startswith("__"):
                        continue
                    j, name = key.split("/", 1)
                    j = int(j)
                    v = z[key]
                    off = int(job.offsets[j])
                    lo = max(a, off) - off
                    if name.endswith(ROW0):     # one row standing for every texel of the mesh in the tile
                        name = name[:-len(ROW0)]
                        hi = min(b, int(job.offsets[j + 1])) - off
                    else:
                        hi = lo + v.shape[0]
                    if hi > job.counts[j] or hi <= lo:
                        raise SmitsError(f"{job.workdir}: mesh {job.mesh_names[j]}: {name} does not fit the "
                                         f"tile's {job.counts[j]} texels")
                    results.rows(j, name, lo, hi, v.shape[1:], v.dtype)[:] = v
        for key, v in strs.items():
            j, name = key.split("/", 1)
            d = strings[int(j)]
            if not (name == "preview.opacity_mode" and d.get(name) == "presence"):
                d[name] = v
    out = []
    for j in range(len(job.mesh_ids)):
        for k, filled in results.filled[j].items():
            if filled != job.counts[j]:
                raise SmitsError(f"{job.workdir}: mesh {job.mesh_names[j]} has {filled} texels of {k}, "
                                 f"expected {job.counts[j]}")
        out.append((results.arrays[j], strings[j]))
    return out


def _params(cls, arrays, prefix, strings, bool_fields=()):
    kw = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        key = f"{prefix}.{f.name}"
        if key in strings:
            kw[f.name] = strings[key]
        elif key in arrays:
            v = arrays[key]
            kw[f.name] = v > 0.5 if f.name in bool_fields else v
    return cls(**kw)


def _assemble(job: _Job, n, results: _Results | None = None) -> BakeReport:
    from pxr import Sdf, Usd, UsdGeom, UsdShade

    from usdsmits.conversion import _color_fields, _mtlx_outputs, _preview_outputs
    from usdsmits.converters import mtlx_usd, openpbr, preview_surface, preview_usd
    from usdsmits.output_layer import commit_layer, discard_layer, new_layer, relative_asset
    from usdsmits.usd.material import write_material

    from concurrent.futures import ThreadPoolExecutor

    data = _load_tiles(job, n, results)
    del results
    colors = {f"{prefix}.{name}" for prefix, cls in (("preview", preview_surface.PreviewSurfaceParams),
                                                     ("openpbr", openpbr.OpenPBRParams))
              for name in _color_fields(cls())}
    out = job.output
    s = job.settings
    # texture images are dilated and written on worker threads while the networks are authored
    pool = ThreadPoolExecutor(job.threads)
    writers: list[_TextureWriter] = []
    layer = new_layer(out, default_prim=job.name, up_axis=job.up_axis, meters_per_unit=job.mpu)
    written, constants = [], {}
    try:
        stage = Usd.Stage.Open(layer)
        root_path = f"/{job.name}"
        root = stage.DefinePrim(root_path, job.prim.GetTypeName() or "Xform")
        kind = Usd.ModelAPI(job.prim).GetKind()
        if kind:
            Usd.ModelAPI(root).SetKind(kind)
        looks = stage.DefinePrim(f"{root_path}/StandinLooks", "Scope")
        del looks
        mat_paths = []
        for j, (arrays, strings) in enumerate(data):
            mname = job.mesh_names[j]
            mpath = f"{root_path}/StandinLooks/{mname}"
            mat_paths.append(mpath)
            writer = _TextureWriter(job.texdir, job.rasters[j], s.tx, pool, job.threads)
            writers.append(writer)
            count = job.counts[j]
            lighting = arrays.get("lighting")
            # normal map (tangent space, encoded *0.5+0.5)
            nrm = arrays["normal"]
            flat = _is_constant(nrm, 0.0) and np.allclose(nrm[0], [0.0, 0.0, 1.0], atol=1e-5) or \
                np.allclose(nrm, [0.0, 0.0, 1.0], atol=1e-5)
            normal_path = None if flat else writer.write(mname, "normal", np.clip(nrm * 0.5 + 0.5, 0, 1))
            folded = _constants_folded(arrays, count, colors)
            # Smits (single layer): the source of truth, written first (creates the Material)
            graph = _smits_graph(job, mpath, arrays, lighting, normal_path, writer, mname, constants)
            write_material(stage, mpath, graph)
            # UsdPreviewSurface
            prev = _params(preview_surface.PreviewSurfaceParams, folded, "preview", strings)
            if lighting is not None:
                prev = prev.replace(emissive_color=np.asarray(prev.emissive_color, np.float64) + lighting)
            consts, textures = _preview_outputs(prev, mname, count, writer, normal_path, "st")
            if "ao" in arrays:      # its own 8-bit PNG (or a constant), bound to occlusion
                ao = np.clip(arrays["ao"], 0.0, 1.0)
                if _is_constant(ao):
                    consts["occlusion"] = float(ao[0])
                else:
                    p = writer.write(mname, "ao", ao)
                    textures["occlusion"] = preview_usd.TextureBinding(p, "r", source_color_space="raw", resolved=p,
                                                                       varname="st", wrap_s="repeat",
                                                                       wrap_t="repeat")
            for key in ("use_specular_workflow",):
                if key in consts:
                    consts[key] = int(round(float(consts[key])))
            preview_usd.author_preview_network(layer, mpath, consts, textures)
            constants[f"{mname}:preview"] = {k: v for k, v in consts.items() if k not in textures}
            # OpenPBR
            opbr = _params(openpbr.OpenPBRParams, folded, "openpbr", strings, bool_fields=("geometry_thin_walled",))
            if lighting is not None:
                lum = np.broadcast_to(np.asarray(opbr.emission_luminance, np.float64).reshape(-1), (count,))
                em = lum[:, None] * np.asarray(opbr.emission_color)
                em = em + lighting
                opbr = dataclasses.replace(opbr, emission_luminance=np.ones(count), emission_color=em)
            opbr = dataclasses.replace(opbr, geometry_thin_walled=bool(np.any(np.asarray(opbr.geometry_thin_walled))))
            cparams, mtex = _mtlx_outputs(opbr, mname, count, writer, normal_path, "open_pbr")
            mtlx_usd.author_mtlx_network(layer, mpath, cparams, model="open_pbr", textures=mtex or None)
        _author_root(stage, job, root, mat_paths)
        # every texture on disk before the layer that references them
        for writer in writers:
            writer.finish()
            written += writer.written
        commit_layer(layer, out)
    except BaseException:
        for writer in writers:
            try:
                writer.finish()
            except Exception:  # noqa: BLE001 - the first error is already on its way
                pass
        discard_layer(layer)
        raise
    finally:
        pool.shutdown(wait=True)
    shutil.rmtree(job.workdir, ignore_errors=True)
    work = os.path.join(job.outdir, WORK)
    if os.path.isdir(work) and not os.listdir(work):
        os.rmdir(work)
    del Sdf, UsdGeom, UsdShade, relative_asset
    return BakeReport("baked", out, job.digest, job.total, tiles=f"{n}", textures=sorted(set(written)),
                      constants=_jsonable(constants), notes=job.notes)


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _smits_graph(job, mpath, arrays, lighting, normal_path, writer, mname, constants):
    """A one-layer Smits MaterialGraph: constants where the fitted values do not vary, else textures."""
    from usdsmits.model.params import PARAM_SPECS
    from usdsmits.usd.material import SURFACE_INPUTS, Asset, Connection, LayerRecord, MaterialGraph, PatternNode

    reader = PatternNode(f"{mpath}/texCoordReader", "UsdPrimvarReader_float2", {"varname": "st"},
                         {"result": "float2"}, {"varname": "string"})
    st_conn = Connection(reader.path, reader.id, "result", reader)
    consts = {}

    def texture(key, arr, color, scale=None, bias=None):
        path = writer.write(mname, key, arr)
        inputs = {"file": Asset(_rel(path, job.outdir), path), "st": st_conn, "sourceColorSpace": "raw", "wrapS": "repeat",
                  "wrapT": "repeat"}
        types = {"file": "asset", "sourceColorSpace": "token", "wrapS": "token", "wrapT": "token"}
        if scale is not None:
            inputs.update(scale=scale, bias=bias)
            types.update(scale="float4", bias="float4")
        node = PatternNode(f"{mpath}/{key}Texture", "UsdUVTexture", inputs, {"rgb": "float3", "r": "float"}, types)
        return Connection(node.path, node.id, "rgb" if color else "r", node)

    def value(key, arr, color, is_bool=False):
        arr = np.asarray(arr)          # float32 tile values (or float64 sums): written as they are
        if is_bool:
            v = bool(np.any(arr > 0.5))
            consts[key] = v
            return v
        if _is_constant(arr):
            v = tuple(float(x) for x in arr[0]) if color else float(arr[0])
            consts[key] = v
            return v
        return texture(f"smits_{key}", arr, color)

    rec = LayerRecord(path="", mode="over")
    for spec in PARAM_SPECS:
        rec.inputs[spec.name] = value(spec.name, arrays[f"smits.{spec.name}"], spec.kind == "color",
                                      spec.kind == "bool")
    if normal_path:
        node = PatternNode(f"{mpath}/normalTexture", "UsdUVTexture",
                           {"file": Asset(_rel(normal_path, job.outdir), normal_path), "st": st_conn, "sourceColorSpace": "raw",
                            "scale": (2.0, 2.0, 2.0, 1.0), "bias": (-1.0, -1.0, -1.0, 0.0), "wrapS": "repeat",
                            "wrapT": "repeat"},
                           {"rgb": "float3"},
                           {"file": "asset", "sourceColorSpace": "token", "scale": "float4", "bias": "float4",
                            "wrapS": "token", "wrapT": "token"})
        rec.inputs["normal"] = Connection(node.path, node.id, "rgb", node)
    em = np.asarray(arrays["smits_surface.emissive_color"], np.float64)
    if lighting is not None:
        em = em + lighting
    surface = {k: s[2] for k, s in SURFACE_INPUTS.items()}
    surface["emissive_color"] = value("emissive_color", em, True)
    surface["opacity"] = value("opacity", arrays["smits_surface.opacity"], False)
    constants[f"{mname}:smits"] = consts
    return MaterialGraph([rec], surface=surface, path=mpath, file=job.output)


def _rel(path, folder):
    rel = os.path.relpath(path, folder).replace(os.sep, "/")
    return rel if rel.startswith("../") else "./" + rel


def _author_root(stage, job: _Job, root, mat_paths):
    from pxr import Sdf, Usd, UsdGeom, UsdShade

    from usdsmits.output_layer import relative_asset

    V = Sdf.ValueTypeNames
    root.AddAppliedSchema("SmitsStandinAPI")
    rel_src = relative_asset(job.source, job.outdir)

    def put(name, tname, value):
        attr = root.CreateAttribute(f"smits:standin:{name}", tname, False, Sdf.VariabilityUniform)
        attr.Set(value)

    put("sourceAsset", V.Asset, Sdf.AssetPath(rel_src))
    put("sourcePrim", V.String, job.prim_path)
    put("materialDigest", V.String, job.material_digest)
    put("geometryDigest", V.String, job.geometry_digest)
    put("settings", V.String, job.settings_json)
    put("toolVersion", V.String, job.version)
    put("bakedAt", V.String, time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    vset = root.GetVariantSets().AddVariantSet("standin")
    vset.AddVariant("full")
    vset.AddVariant("standin")
    vset.SetVariantSelection("full")
    with vset.GetVariantEditContext():
        root.GetReferences().AddReference(rel_src, Sdf.Path(job.prim_path))
    vset.SetVariantSelection("standin")
    base = job.prim_path.rstrip("/")
    with vset.GetVariantEditContext():
        root.GetReferences().AddReference(rel_src, Sdf.Path(job.prim_path))
        for j, i in enumerate(job.mesh_ids):
            src_path = job.scene.meshes[i].path
            dst = f"/{job.name}{src_path[len(base):]}"
            mat = UsdShade.Material(stage.GetPrimAtPath(mat_paths[j]))
            prim = stage.OverridePrim(dst)
            UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)
            src_prim = job.stage.GetPrimAtPath(src_path)
            for sub in UsdShade.MaterialBindingAPI(src_prim).GetMaterialBindSubsets():
                sp = stage.OverridePrim(f"{dst}{str(sub.GetPrim().GetPath())[len(src_path):]}")
                UsdShade.MaterialBindingAPI.Apply(sp).Bind(mat)
            r = job.rasters[j]
            if r.st is not None:
                _author_auto_uv(job, prim, src_prim, i, r)
    del Usd, UsdGeom


def _author_auto_uv(job, prim, src_prim, mesh_index, raster):
    """The xatlas st of an auto-unwrapped triangle mesh as a faceVarying primvars:st on the standin."""
    from pxr import Sdf, UsdGeom, Vt

    mesh = UsdGeom.Mesh(src_prim)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], np.int64)
    holes = mesh.GetHoleIndicesAttr().Get()
    left = mesh.GetOrientationAttr().Get() == "leftHanded"
    xf = np.array(UsdGeom.Xformable(src_prim).ComputeLocalToWorldTransform(0), np.float64)
    flip = left != (np.linalg.det(xf[:3, :3]) < 0)
    if not (counts.size and np.all(counts == 3) and not holes and len(counts) == raster.count):
        raise SmitsError(f"{job.source}: {src_prim.GetPath()}: --auto-uv needs a mesh of triangles only (no holes, "
                         f"no degenerate faces) so the new st can be authored face-varying; triangulate it first")
    st = np.asarray(raster.st, np.float64)
    if flip:
        st = st[:, [0, 2, 1]]
    pv = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.faceVarying)
    pv.Set(Vt.Vec2fArray.FromNumpy(st.reshape(-1, 2).astype(np.float32)))
