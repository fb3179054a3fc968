"""Per-texel bake products (DESIGN.md section 7): the collapsed material, view-independent lighting,
ambient occlusion.

Every function here works on a run of texels (a slice of the global texel numbering, see
:mod:`usdsmits.bake.job`) and is *pointwise*: a texel's result depends only on the texel (its
surface point, its material, its global index for the random numbers), never on which other
texels are computed with it, so a bake split into any number of tiles gives the same values.

Material
--------
The bound material's network is evaluated at the texel with the texel footprint
(``dst_dx = (1/width, 0)``, ``dst_dy = (0, 1/height)``: OpenImageIO MIP filtering through
:mod:`usdsmits.patterns`) in the *tangent frame* (normal +z, tangent +x, bitangent +y), so layer
normals come back in tangent space, as the baked normal map stores them.

*Normal-map variance* (Toksvig).  When a layer's normal is connected (a normal map), the layer is
also evaluated at ``SUPERSAMPLE x SUPERSAMPLE`` sub-texel points (st offsets on a regular grid,
footprint ``1 / (SUPERSAMPLE * width)``) and its tangent-space normals averaged to ``n̄``.  With
``σ² = (1 − |n̄|) / |n̄|`` (Toksvig's variance of the normal's slope per axis) the layer's lobes
are widened before fitting: a Smits highlight lobe is ``exp(−p sin²θh)`` with ``p = ln 10 /
sin²(c/2)`` (:func:`usdsmits.model.constants.cone_to_exponent`), whose half-vector slope variance
per axis is ``1 / (2p)``; adding the normal variance gives ``1/p' = 1/p + 2σ²``, and the layer's
roughness becomes the ``ρ' ≥ ρ`` whose broad specular cone ``c_S(ρ') = 3° + 57°ρ'`` has that
exponent (clamped to 1).  The fit then sees flat layers (normal +z) with the widened roughness,
and the normalized mean normal of the *top-most* layer with a normal map is baked as the
tangent-space normal map (the targets hold one normal).

The stack (widened, flattened) is fitted per texel with :mod:`usdsmits.converters.fit`:
``smits_to_preview(stack, exact=False)`` (the textbook UsdPreviewSurface, as ``usdsmits
convert`` does), ``smits_to_openpbr(stack)``, and the single-layer Smits network
``smits_to_single_layer(stack)`` (fitted in the Smits lobe space: a one-layer source comes back
exactly; texels with transmitted light go through OpenPBR).  The fits read the front face's
lobes alone, so the stack is collapsed for the front face only (``Stack.collapse(faces="front")``:
the same lobes, without the back face's combinations), and texels whose evaluated inputs are
identical bit for bit (the constant regions of the masks) are fitted once per run of
:data:`DISTINCT_BLOCK` texels and scattered back (where the distinct inputs are at most
:data:`DISTINCT_SHARE` of the run).

Lighting
--------
View-independent outgoing light ``L_out = L̄ · A`` where ``L̄ = E / π`` is the cosine-weighted
mean incoming radiance over the texel's hemisphere (shading normal) and ``A`` the texel's
hemispherical albedo approximated from the fitted UsdPreviewSurface: diffuse ``diffuseColor · (1 −
F0)`` plus the view-averaged highlight ``F0 + (1 − F0) / 21`` (Schlick averaged over a uniform
hemisphere of light, roughness loss ignored) plus the clearcoat's ``clearcoat · F0(ior)``; metallic
texels use ``F0 = diffuseColor`` and no diffuse.  ``E`` per texel, ``spp`` samples:

* direct light: one sample of every light per sample (the integrator's light kernels,
  :func:`usdsmits.trace._wavefront.direct_rays`; area lights through ``light.sample``), shadow rays
  through cut-outs with the integrator's transmittance, ``E_dir = Σ L cosθ / pdf`` (delta lights
  ``L cosθ``), summed per texel in (sample, light) order;
* indirect light: a cosine-distributed ray per sample traced by
  :class:`usdsmits.trace.integrator.Integrator` through a *texel camera* (ray origin = texel
  position offset along the geometric normal by the integrator's epsilon; the directions come
  from the integrator's two camera uniforms of the path, in its kernels); the radiance of rays
  that hit a surface is kept (emission and everything reflected there, with global illumination),
  rays that miss every surface (they saw a light or the sky, which the direct part already
  counts) add nothing; ``E_ind / π`` = the mean.  Russian roulette starts at the paths' third
  segment (:data:`RR_DEPTH`; the renderer's default is the fourth): on the bench scene (a
  textured ball on a floor) that drops most fourth-segment hits (floor, ball, floor, *ball*,
  whose textured shading is the costly part) for no measurable noise (per-texel RMS of two
  seeds, 128² x 64 spp: 0.00906 at 4, 0.00912 at 3, 0.0113 at 2; unbiased at any depth).

Both run per batch of whole texels on the tracer's threads (a pool and one integrator kept for
the whole bake, so the threads' buffers are reused from block to block).  Random numbers are hashes of the
texel's global index and the sample (the integrator's own seeding with pixel = ``texel * spp +
sample``), so results do not depend on tiling, batches or threads.

Ambient occlusion
-----------------
The fraction of ``spp`` cosine-distributed rays from the texel (same origin offset) that hit
nothing within ``AO_DISTANCE x`` the diagonal of the scene bounds (:data:`AO_DISTANCE` = 0.1).
Directions (here and for the indirect lighting rays) that fall below the texel's geometric
surface are mirrored above it, so a coarse facet's own neighbours do not occlude its smooth
shading normal's lobe.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from usdsmits.errors import SmitsError

__all__ = ["SUPERSAMPLE", "AO_DISTANCE", "PRODUCTS", "MaterialSource", "material_sources", "material_products",
           "lighting_product", "start_lighting", "ao_product", "fold_variance", "fitted_albedo"]

SUPERSAMPLE = 2          # sub-texel grid (per axis) for the normal-map variance
AO_DISTANCE = 0.1        # AO ray length, as a fraction of the scene bounds diagonal
PRODUCTS = ("material", "lighting", "ao")
EVAL_BLOCK = 32768       # texels fitted at once (memory bound; results are pointwise)
DISTINCT_BLOCK = 65536   # texels whose patterns are evaluated at once and searched for identical inputs
TRACE_BATCH = 1 << 17    # paths traced at once by a lighting worker (results do not depend on it)
RR_DEPTH = 3             # Russian roulette from the lighting paths' third segment on (see the module text)


# ---------------------------------------------------------------------------------------------- hashing

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


def _mix(x):
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def hash_uniform(index, stream: int, dims: int) -> np.ndarray:
    """``(N, dims)`` uniforms in [0, 1) from uint64 ``index`` (texel * spp + sample) and ``stream``."""
    idx = np.asarray(index, np.uint64)
    base = _mix(idx ^ _mix(np.full(idx.shape, np.uint64(0x5EED0000 + stream))))
    out = np.empty(idx.shape + (dims,), np.float64)
    with np.errstate(over="ignore"):
        for j in range(dims):
            x = _mix(base + np.uint64(j + 1) * _GOLD)
            out[..., j] = (x >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)
    return out


def _frame(n, t):
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    t = t - n * np.sum(t * n, axis=1, keepdims=True)
    tl = np.linalg.norm(t, axis=1, keepdims=True)
    alt = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    alt = alt - n * np.sum(alt * n, axis=1, keepdims=True)
    t = np.where(tl > 1e-8, t / np.maximum(tl, 1e-30), alt / np.linalg.norm(alt, axis=1, keepdims=True))
    b = np.cross(n, t)
    return n, t, b


def _above(d, ng):
    """Directions below the geometric surface mirrored above it (a coarse tessellation's shading
    normals would otherwise send rays into the neighbouring facets)."""
    c = np.sum(d * ng, axis=1, keepdims=True)
    return np.where(c < 0, d - 2.0 * c * ng, d)


def cosine_directions(n, t, u):
    """World directions cosine-distributed about ``n`` from uniforms ``u`` (N, 2)."""
    n, t, b = _frame(np.asarray(n, np.float64), np.asarray(t, np.float64))
    r = np.sqrt(u[:, 0])
    phi = 2.0 * math.pi * u[:, 1]
    z = np.sqrt(np.maximum(1.0 - u[:, 0], 0.0))
    d = (r * np.cos(phi))[:, None] * t + (r * np.sin(phi))[:, None] * b + z[:, None] * n
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# ---------------------------------------------------------------------------------------------- materials

class MaterialSource:
    """One material as the bake evaluates it: a Smits MaterialGraph (or a constant default)."""

    def __init__(self, name, graph=None, stack=None, note=""):
        self.name = name
        self.graph = graph
        self.stack = stack
        self.note = note
        self.varnames = set()
        self.normal_mapped = False
        self.mapped_layers = []
        self._compiled = None
        if graph is not None:
            from usdsmits.conversion import _graph_textures
            from usdsmits.usd.material import Connection

            _files, self.varnames = _graph_textures(graph)
            self.mapped_layers = [isinstance(rec.inputs.get("normal"), Connection) for rec in graph.layers]
            self.normal_mapped = any(self.mapped_layers)

    def evaluate(self, st, fx, fy, position):
        from usdsmits.patterns import ShadingPoints

        if self.graph is None:
            return None
        n = len(st)
        dx = np.zeros((n, 2))
        dx[:, 0] = fx
        dy = np.zeros((n, 2))
        dy[:, 1] = fy
        pts = ShadingPoints(st=st, dst_dx=dx, dst_dy=dy, position=position,
                            primvars={v: st for v in self.varnames if v and v != "st"})
        if self._compiled is None:       # the pattern nodes' evaluators built once (graph.evaluate's result)
            self._compiled = self.graph.compile()
        return self._compiled.evaluate(pts)


def material_sources(scene, stage):
    """One :class:`MaterialSource` per ``scene.materials`` entry plus the default (last)."""
    from usdsmits.model.layering import Layer, Stack
    from usdsmits.model.params import SmitsParams
    from usdsmits.trace.integrator import DEFAULT_MATERIAL
    from usdsmits.usd.material import read_material

    try:
        from usdsmits.converters import smits_graph_from_material as convert
    except ImportError:  # pragma: no cover
        convert = None
    default_stack = Stack([Layer(SmitsParams(**DEFAULT_MATERIAL))])
    out = []
    for name in scene.materials:
        prim = stage.GetPrimAtPath(name)
        graph = None
        if prim and prim.GetAttribute("outputs:smits:surface") and \
                prim.GetAttribute("outputs:smits:surface").HasAuthoredConnections():
            graph = read_material(prim)
        elif prim and convert is not None:
            graph = convert(prim)
        if graph is None:
            out.append(MaterialSource(name, stack=default_stack,
                                      note="no Smits network and no convertible network: default gray"))
        else:
            out.append(MaterialSource(name, graph=graph))
    out.append(MaterialSource("<unbound>", stack=default_stack))
    return out


_RHO_TABLE = np.linspace(0.0, 1.0, 1001)


def _inv_p(rho):
    from usdsmits.model import constants as K

    return 1.0 / K.cone_to_exponent(K.specular_cone_degrees(rho))


def fold_variance(roughness, sigma2):
    """Roughness widened by the normal variance ``sigma2`` (Toksvig, see the module text):
    ``1/p(ρ') = 1/p(ρ) + 2σ²`` on the broad specular cone's exponent, ``ρ' ≥ ρ``, at most 1."""
    rho = np.asarray(roughness, np.float64)
    s2 = np.asarray(sigma2, np.float64)
    table = _inv_p(_RHO_TABLE)
    target = _inv_p(np.clip(rho, 0.0, 1.0)) + 2.0 * np.maximum(s2, 0.0)
    out = np.interp(target, table, _RHO_TABLE)
    return np.clip(np.maximum(out, rho), 0.0, 1.0)


def _layer_normals(layer, n):
    v = layer.normal
    if v is None:
        return np.tile([0.0, 0.0, 1.0], (n, 1))
    return np.broadcast_to(np.asarray(v, np.float64), (n, 3)).astype(np.float64)


def _bcast(layer_value, n, tail=()):
    a = np.asarray(layer_value, np.float64)
    return np.ascontiguousarray(np.broadcast_to(a, (n,) + tail) if a.shape != (n,) + tail else a)


def _material_block(src: MaterialSource, st, position, width, height, supersample):
    """(flattened stack, tangent-space normal (N, 3), sigma² of the top normal-mapped layer)."""
    from usdsmits.model.layering import Layer, Stack

    n = len(st)
    if src.graph is None:
        stack = src.stack
        return stack, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros(n)
    fx, fy = 1.0 / width, 1.0 / height
    stack = src.evaluate(st, fx, fy, position)
    L = len(stack.layers)
    sigma2 = [np.zeros(n) for _ in range(L)]
    means = [_layer_normals(layer, n) for layer in stack.layers]
    mapped = list(src.mapped_layers)
    if src.normal_mapped and supersample > 1 and any(mapped):
        acc = [np.zeros((n, 3)) for _ in range(L)]
        k = supersample
        for i in range(k):
            for j in range(k):
                off = np.array([((i + 0.5) / k - 0.5) * fx, ((j + 0.5) / k - 0.5) * fy])
                sub = src.evaluate(st + off, fx / k, fy / k, position)
                for q, layer in enumerate(sub.layers):
                    v = _layer_normals(layer, n)
                    acc[q] += v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-30)
        for q in range(L):
            if not mapped[q]:
                continue
            mean = acc[q] / (k * k)
            ln = np.clip(np.linalg.norm(mean, axis=1), 1e-4, 1.0)
            sigma2[q] = (1.0 - ln) / ln
            means[q] = mean / ln[:, None]
    top = None
    for q in range(L):
        if mapped[q]:
            top = q
    normal = means[top] if top is not None else np.tile([0.0, 0.0, 1.0], (n, 1))
    normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    layers = []
    for q, layer in enumerate(stack.layers):
        params = layer.params
        if np.any(sigma2[q] > 0):
            rough = _bcast(params.roughness, n)
            params = params.replace(roughness=fold_variance(rough, sigma2[q]))
        layers.append(Layer(params, presence=layer.presence, mode=layer.mode, tangent=layer.tangent))
    flat = Stack(layers, emissive_color=stack.emissive_color, opacity=stack.opacity,
                 opacity_threshold=stack.opacity_threshold)
    return flat, normal, sigma2[top] if top is not None else np.zeros(n)


def _fields(params, n, prefix, out, strings):
    import dataclasses

    for f in dataclasses.fields(params):
        if not f.init:
            continue
        v = getattr(params, f.name)
        if isinstance(v, str):
            strings[f"{prefix}.{f.name}"] = v
            continue
        a = np.asarray(v, np.float64)              # no copy of the fits' float64 arrays
        if a.ndim == 0:
            a = np.broadcast_to(a, (n,))            # read-only views: the caller copies them into its rows
        elif a.ndim == 1 and a.shape[0] != n:      # a (3,) color
            a = np.broadcast_to(a, (n, 3))
        out[f"{prefix}.{f.name}"] = a


@numba.njit(cache=True, nogil=True)
def _distinct_rows(bits, rep, inv):
    """Rows of ``bits`` (N, C) uint64 that are equal bit for bit, grouped in one pass (open
    addressing): ``rep[:u]`` the first row of each group in order of first appearance, ``inv[i]``
    the group of row ``i``; returns ``u``."""
    n, c = bits.shape
    size = 16
    while size < 2 * n:
        size *= 2
    mask = np.uint64(size - 1)
    table = np.full(size, -1, np.int64)
    u = 0
    for i in range(n):
        h = np.uint64(0xCBF29CE484222325)
        for k in range(c):
            h = (h ^ bits[i, k]) * np.uint64(0x100000001B3)
            h = h ^ (h >> np.uint64(29))
        h = (h ^ (h >> np.uint64(32))) * np.uint64(0xBF58476D1CE4E5B9)
        h = h ^ (h >> np.uint64(31))
        s = np.int64(h & mask)
        while True:
            g = table[s]
            if g < 0:
                table[s] = u
                rep[u] = i
                inv[i] = u
                u += 1
                break
            r = rep[g]
            same = True
            for k in range(c):
                if bits[r, k] != bits[i, k]:
                    same = False
                    break
            if same:
                inv[i] = g
                break
            s = np.int64((np.uint64(s) + np.uint64(1)) & mask)
    return u


def _per_point(value, n, tail):
    """``value`` as an (n, *tail) array when it varies over the n points (not a broadcast
    constant), else None."""
    if value is None:
        return None
    a = np.asarray(value)
    if a.ndim == 0 or a.shape == tail:
        return None
    b = np.broadcast_to(a, (n,) + tail)
    return None if b.strides[0] == 0 else b


def _stack_inputs(stack, n):
    """Every input of ``stack`` that varies over its ``n`` points: ``(owner, name, (n, ...) array)``
    with owner a layer index (``name`` a SmitsParams field, ``presence``, ``normal``, ``tangent`` or
    ``diffuse_normal``) or -1 for the stack's own inputs."""
    from usdsmits.model.params import PARAM_SPECS

    out = []
    for q, layer in enumerate(stack.layers):
        for spec in PARAM_SPECS:
            a = _per_point(getattr(layer.params, spec.name), n, (3,) if spec.kind == "color" else ())
            if a is not None:
                out.append((q, spec.name, a))
        for name, tail in (("presence", ()), ("normal", (3,)), ("tangent", (3,)), ("diffuse_normal", (3,))):
            a = _per_point(getattr(layer, name), n, tail)
            if a is not None:
                out.append((q, name, a))
    for name, tail in (("emissive_color", (3,)), ("opacity", ()), ("displacement", ())):
        a = _per_point(getattr(stack, name), n, tail)
        if a is not None:
            out.append((-1, name, a))
    return out


@numba.njit(cache=True, nogil=True)
def _same_rows(a):
    """Every row of ``a`` (N, C) float64 equal to the first, bit for bit (stops at the first
    that is not)."""
    n, c = a.shape
    for i in range(1, n):
        for k in range(c):
            x, y = a[i, k], a[0, k]
            if not (x == y and (x != 0.0 or math.copysign(1.0, x) == math.copysign(1.0, y))):
                return False
    return True


#: Distinct inputs are fitted alone (gathered, fitted, scattered back) only when they are at most
#: this share of the texels: the gather and the scatter of every output cost about a tenth of a
#: fit per texel.
DISTINCT_SHARE = 0.9


def _distinct_texels(inputs, n):
    """``(rep, inv)`` grouping the n texels whose stack inputs are identical bit for bit (``inputs``
    from :func:`_stack_inputs`): fitting ``rep``'s texels and scattering with ``inv`` gives every
    texel its own fit (the fits are pointwise).  None when nothing varies or the distinct inputs
    are more than :data:`DISTINCT_SHARE` of the texels."""
    if not inputs or n < 2:
        return None
    # inputs of one value at every texel already left the key (_one_valued), unless all are
    keyed = [np.ascontiguousarray(a.reshape(n, -1), np.float64) for _o, _name, a in inputs]
    bits = np.concatenate(keyed, axis=1).view(np.uint64)
    rep = np.empty(n, np.int64)
    inv = np.empty(n, np.int64)
    u = _distinct_rows(bits, rep, inv)
    if u > DISTINCT_SHARE * n:
        return None
    return rep[:u], inv


def _stack_rows(stack, n, inputs, idx):
    """The stack at the points ``idx`` (indices or a slice; its varying ``inputs`` gathered,
    constants kept)."""
    per = {}
    for owner, name, a in inputs:
        per.setdefault(owner, {})[name] = np.ascontiguousarray(a[idx])
    return _stack_with(stack, per)


def _stack_with(stack, per):
    """``stack`` with some inputs replaced: ``per[owner][name]`` (owner a layer index, or -1 for
    the stack's own inputs; names as in :func:`_stack_inputs`)."""
    from usdsmits.model.layering import Layer, Stack

    layers = []
    for q, layer in enumerate(stack.layers):
        mine = per.get(q, {})
        fields = {k: v for k, v in mine.items() if k not in ("presence", "normal", "tangent", "diffuse_normal")}
        params = layer.params.replace(**fields) if fields else layer.params
        layers.append(Layer(params, presence=mine.get("presence", layer.presence), mode=layer.mode,
                            normal=mine.get("normal", layer.normal), tangent=mine.get("tangent", layer.tangent),
                            diffuse_normal=mine.get("diffuse_normal", layer.diffuse_normal)))
    own = per.get(-1, {})
    return Stack(layers, emissive_color=own.get("emissive_color", stack.emissive_color),
                 opacity=own.get("opacity", stack.opacity), opacity_threshold=stack.opacity_threshold,
                 displacement=own.get("displacement", stack.displacement))


def _one_valued(stack, inputs, n):
    """``(stack, inputs)`` with the per-texel inputs that hold one value at every texel (bit for
    bit; the tangent of every layer of a bake is the texels' one frame, say) given as that value,
    so that the collapse makes their frames once instead of per texel (the same numbers: the
    collapse is pointwise). Unchanged when every input is one-valued (the run is then fitted as
    one distinct texel, :func:`_distinct_texels`) or none is."""
    same, varying = {}, []
    for owner, name, a in inputs:
        if _same_rows(np.ascontiguousarray(a.reshape(n, -1), np.float64)):
            same.setdefault(owner, {})[name] = np.array(a[0])
        else:
            varying.append((owner, name, a))
    if not same or not varying:
        return stack, inputs
    return _stack_with(stack, same), varying


def _fit_stack(stack, m):
    """The three fits of a stack over ``m`` points: ``(arrays, strings)`` over the m points."""
    from usdsmits.converters import fit

    # one collapse, and the lobes' descriptors and the stack's scalars made once, for all three fits;
    # the fits read the front face's lobes only, so the back face is not collapsed (the same
    # front lobes, bit for bit: tests/test_bake_more.py)
    src = fit.prepare(stack, lobes=stack.collapse(dtype=np.float64, faces="front"))
    prev, _ = fit.smits_to_preview(src, exact=False)
    opbr, _ = fit.smits_to_openpbr(src)
    smits, _ = fit.smits_to_single_layer(src, openpbr=opbr)
    part: dict[str, np.ndarray] = {}
    sparts: dict[str, str] = {}
    _fields(prev, m, "preview", part, sparts)
    _fields(opbr, m, "openpbr", part, sparts)
    _fields(smits.layers[0].params, m, "smits", part, sparts)
    part["smits_surface.emissive_color"] = _bcast(smits.emissive_color, m, (3,))
    part["smits_surface.opacity"] = _bcast(smits.opacity, m)
    return part, sparts


def _merge_strings(strings, new):
    for k, v in new.items():
        if k == "preview.opacity_mode" and strings.get(k) == "presence":
            continue
        strings[k] = v


def _fit_distinct(stack, m, put):
    """:func:`_fit_stack` of an evaluated stack over ``m`` texels, each distinct input fitted once
    (constant regions of the masks give many texels the same inputs) in runs of at most
    EVAL_BLOCK distinct texels; returns the strings.  The values go to ``put(key, values, rows,
    inv)``: ``values`` of the texels ``rows`` (a slice of the m) as they are, or with ``inv`` (then
    ``rows`` is None) the distinct texels' values, texel ``i`` taking row ``inv[i]``."""
    stack, inputs = _one_valued(stack, _stack_inputs(stack, m), m)
    groups = _distinct_texels(inputs, m)
    strings: dict[str, str] = {}
    if groups is None and m <= EVAL_BLOCK:
        part, strings = _fit_stack(stack, m)
        for k, v in part.items():
            put(k, v, slice(0, m), None)
        return strings
    rep, inv = groups if groups is not None else (None, None)
    u = m if rep is None else len(rep)
    out: dict[str, np.ndarray] = {}
    for u0 in range(0, u, EVAL_BLOCK):
        u1 = min(u, u0 + EVAL_BLOCK)
        idx = slice(u0, u1) if rep is None else rep[u0:u1]      # runs of texels as they are: views
        part, sparts = _fit_stack(_stack_rows(stack, m, inputs, idx), u1 - u0)
        for k, v in part.items():
            if rep is None:
                put(k, v, slice(u0, u1), None)
                continue
            if k not in out:
                out[k] = np.empty((u,) + v.shape[1:], np.float64)
            out[k][u0:u1] = v
        _merge_strings(strings, sparts)
    for k, v in out.items():
        put(k, v, None, inv)
    return strings


@numba.njit(cache=True, nogil=True)
def scatter_rows(values, inv, out):
    """``out[i] = values[inv[i]]`` for (U, C) float64 ``values`` into (N, C) ``out`` (any float
    dtype: one rounding, as numpy's assignment)."""
    for i in range(out.shape[0]):
        r = inv[i]
        for c in range(out.shape[1]):
            out[i, c] = values[r, c]


def material_products(sources, material_index, st, position, width, height, supersample=SUPERSAMPLE, sink=None):
    """Per-texel fitted outputs of a run of texels of one mesh (all arrays over the N texels).

    Returns ``(arrays, strings)``: ``arrays`` keys ``preview.<field>``, ``openpbr.<field>``,
    ``smits.<SmitsParams field>``, ``smits_surface.emissive_color|opacity``, ``normal`` (tangent
    space, unit), ``sigma2``; ``strings`` the token fields (``preview.opacity_mode``).

    With ``sink(key, rows, values, inv)`` the values go there instead (``arrays`` is empty): the
    run's texels ``rows`` (a slice or indices) take ``values`` row by row, or with ``inv`` row
    ``inv[i]`` (:func:`scatter_rows`), so a caller that keeps them in its own (float32) arrays
    writes every value once.

    The patterns are evaluated in runs of :data:`DISTINCT_BLOCK` texels; within a run, texels whose
    evaluated inputs are identical (bit for bit) are fitted once (:func:`_fit_distinct`).
    """
    n = len(st)
    arrays: dict[str, np.ndarray] = {}
    strings: dict[str, str] = {}
    if sink is None:
        def sink(key, rows, v, inv):
            if inv is None and isinstance(rows, slice) and rows == slice(0, n) and key not in arrays:
                arrays[key] = v             # the whole run in one piece: the array as it is
                return
            if key not in arrays:
                arrays[key] = np.zeros((n,) + v.shape[1:], np.float64)
            arrays[key][rows] = v if inv is None else np.take(v, inv, axis=0)
    mats = np.where(material_index < 0, len(sources) - 1, material_index)
    for mi in np.unique(mats):
        sel_all = np.flatnonzero(mats == mi)
        for b0 in range(0, len(sel_all), DISTINCT_BLOCK):
            sel = sel_all[b0:b0 + DISTINCT_BLOCK]
            m = len(sel)
            run = slice(int(sel[0]), int(sel[0]) + m) if sel[-1] - sel[0] == m - 1 else sel   # contiguous: a slice

            def put(key, v, rows, inv, run=run):
                if inv is not None:
                    sink(key, run, v, inv)
                elif isinstance(run, slice):
                    sink(key, slice(run.start + rows.start, run.start + rows.stop), v, None)
                else:
                    sink(key, run[rows], v, None)

            stack, normal, sigma2 = _material_block(sources[mi], st[sel], position[sel], width, height, supersample)
            _merge_strings(strings, _fit_distinct(stack, m, put))
            put("normal", normal, slice(0, m), None)
            put("sigma2", sigma2, slice(0, m), None)
    return arrays, strings


def fitted_albedo(arrays, sl=slice(None)):
    """Hemispherical albedo (N, 3) from the fitted UsdPreviewSurface arrays (see the module text)."""
    dc = arrays["preview.diffuse_color"][sl]
    spec = arrays["preview.specular_color"][sl]
    metal = arrays["preview.metallic"][sl][:, None]
    wf = arrays["preview.use_specular_workflow"][sl][:, None] > 0.5
    f0_metal = dc * metal + 0.04 * (1 - metal)
    f0 = np.where(wf, spec, f0_metal)
    diffuse = np.where(wf, dc * (1 - f0), dc * (1 - metal) * (1 - f0))
    hl = f0 + (1 - f0) / 21.0
    ior = arrays["preview.ior"][sl]
    cf0 = ((ior - 1) / (ior + 1)) ** 2
    cc = arrays["preview.clearcoat"][sl] * cf0
    return np.clip(diffuse + hl + cc[:, None], 0.0, None)


# ---------------------------------------------------------------------------------------------- tracing

class TexelCamera:
    """A camera whose pixel ``texel * spp + sample`` is a cosine-distributed ray from a texel.

    The integrator asks it for the rays of a run of paths (:meth:`path_rays`): the direction of
    path ``p`` comes from the integrator's two camera uniforms of ``p`` (dimensions 0 and 1, its
    pixel jitter), about the texel's shading normal (frame from its tangent), mirrored above its
    geometric normal ``ng`` (when set), from the texel's origin."""

    path = "<texel camera>"

    def __init__(self, first_texel, spp, origins, normals, tangents):
        self.first = int(first_texel)
        self.spp = int(spp)
        self.origins = np.ascontiguousarray(origins, np.float64)
        self.normals = np.ascontiguousarray(normals, np.float64)
        self.tangents = np.ascontiguousarray(tangents, np.float64)
        self.position = np.zeros(3)
        self.ng = None
        self.forward = np.array([0.0, 0.0, -1.0])
        self._frames = None

    def path_rays(self, key, p0, spp, o, d, pid):
        """Rays (float32, into ``o d``) and ids (``pid``) of the integrator's paths ``p0 * spp ...``
        (``spp`` the integrator's samples per pixel; see :func:`usdsmits.trace._wavefront.texel_rays`)."""
        from usdsmits.trace import _wavefront as _wf

        if self._frames is None:
            frames = np.empty((len(self.normals), 9))
            _wf.texel_frames(self.normals, self.tangents, frames)
            self._frames = frames
        ng = None if self.ng is None else np.ascontiguousarray(self.ng, np.float64)
        _wf.texel_rays(key, np.int64(p0), np.int64(spp), np.int64(self.first), np.int64(self.spp), self.origins,
                       self._frames, ng, o, d, pid)


class Tracer:
    """The scene's Integrator (materials, lights) and BVH, built once per process."""

    def __init__(self, scene, stage, lights, spp, max_depth=5, threads=1, seed=0):
        from usdsmits.trace.bvh import Bvh
        from usdsmits.trace.integrator import Integrator, RenderSettings, material_shaders

        self.scene = scene
        self.lights = list(lights)
        self.spp = int(spp)
        self.threads = max(1, int(threads))
        self.shaders = None
        self._Integrator, self._RenderSettings, self._material_shaders = Integrator, RenderSettings, material_shaders
        self.stage = stage
        self.max_depth = int(max_depth)
        self.seed = int(seed)
        self._integ = None
        self.bvh = Bvh(scene)
        b = np.asarray(scene.bounds, np.float64)
        self.diagonal = float(np.linalg.norm(b[1] - b[0]))
        self.ng = scene.geometric_normals().astype(np.float64)
        scale = max(self.diagonal, float(np.max(np.abs(b))), 1e-6)
        self.eps = 2e-5 * scale
        self._lights_enc = None
        self._pool = None

    def encoded_lights(self):
        """The lights as the direct-light kernel reads them (:func:`usdsmits.trace._wavefront.encode_lights`
        with the lights it does not sample itself marked external)."""
        if self._lights_enc is None:
            from usdsmits.trace import _wavefront as _wf
            self._lights_enc = _wf.encode_lights(self.lights, external=True)
        return self._lights_enc

    def integrator(self, camera, n_pixels):
        """The integrator of the lighting paths seen through ``camera`` (a :class:`TexelCamera`).

        One integrator serves every block of a bake: its Embree scene, encoded lights and the
        worker threads' workspaces (buffers a fresh integrator would allocate and page-fault in
        again) are made once; a block only sets the camera."""
        if self.shaders is None:
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.shaders = self._material_shaders(self.scene, self.stage, warn=False)
        integ = self._integ
        if integ is None or len(integ.shaders) != len(self.shaders) or \
                any(a is not b for a, b in zip(integ.shaders, self.shaders)):
            settings = self._RenderSettings(width=max(1, int(n_pixels)), height=1, spp=1, max_depth=self.max_depth,
                                            seed=self.seed, threads=self.threads, rr_depth=RR_DEPTH)
            integ = self._Integrator(self.scene, self.lights, self.shaders, camera, settings)
            integ.camera_sees_sky = False       # the lighting product keeps the paths that hit a surface
            self._integ = integ
        integ.camera = camera
        integ.s.width = max(1, int(n_pixels))
        return integ

    def map(self, fn, items):
        """``fn`` over ``items`` on the tracer's worker threads, in order (see :meth:`submit`)."""
        return self.submit(fn, items)()

    def submit(self, fn, items):
        """Start ``fn`` over ``items`` on the tracer's worker threads (a pool kept for the whole
        bake, so the threads' workspaces are reused from block to block); returns a function that
        waits for them and returns their results in order.  With one thread (or one item) the
        calls run here, at once."""
        items = list(items)
        if self.threads <= 1 or len(items) <= 1:
            done = [fn(x) for x in items]
            return lambda: done
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor
            self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="usdsmits-trace")
        futures = [self._pool.submit(fn, x) for x in items]
        return lambda: [f.result() for f in futures]

    def side_normals(self, normal, triangle):
        """Geometric normals turned to the shading normal's side."""
        ng = self.ng[triangle]
        side = np.sign(np.sum(ng * normal, axis=1, keepdims=True))
        return ng * np.where(side == 0, 1.0, side)

    def origins(self, position, normal, triangle):
        ng = self.ng[triangle]
        side = np.sign(np.sum(ng * normal, axis=1, keepdims=True))
        side = np.where(side == 0, 1.0, side)
        return position.astype(np.float64) + ng * side * self.eps


def _direct_light(tracer: Tracer, integ, first_texel, a, b, org, nrm, out, ws):
    """``out[a:b]``: the direct irradiance of texels ``a .. b - 1`` (every light, one sample each
    per spp, shadow rays through cut-outs), summed over the samples and divided by spp."""
    from usdsmits.trace import _wavefront as _wf
    from usdsmits.trace.integrator import _Counters

    spp = tracer.spp
    kinds, par, blob = tracer.encoded_lights()
    nl = kinds.size
    if nl == 0:
        out[a:b] = 0.0
        return
    m = (b - a) * spp * nl
    f32, f64 = np.float32, np.float64
    ext = [ws.get(f"dl_ext{j}", shp, f64) for j, shp in enumerate(((1, 3), (1, 3), 1, 1))]
    if np.any(kinds == _wf.L_EXTERNAL):
        # lights the kernel does not sample: their own vectorized sample, same uniforms
        ext = [ws.get(f"dl_ext{j}", shp, f64) for j, shp in enumerate(((m, 3), (m, 3), m, m))]
        texel_ids = (first_texel + np.arange(a, b)).astype(np.uint64)
        for s in range(spp):
            pid = texel_ids * np.uint64(spp) + np.uint64(s)
            for k in np.flatnonzero(kinds == _wf.L_EXTERNAL):
                rows = (np.arange(b - a) * spp + s) * nl + k
                wi, le, dist, pdf = tracer.lights[k].sample(org[a:b], hash_uniform(pid, 100 + int(k), 2))
                ext[0][rows], ext[1][rows], ext[2][rows], ext[3][rows] = wi, le, dist, pdf
    so, sd = ws.get("dl_so", (m, 3), f32), ws.get("dl_sd", (m, 3), f32)
    tmax, contrib, q_of = ws.get("dl_tmax", m, f64), ws.get("dl_c", (m, 3), f64), ws.get("dl_q", m, np.int64)
    i64 = np.int64
    k = _wf.direct_rays(i64(first_texel), i64(a), i64(b), i64(spp), org, nrm, kinds, par, blob, *ext, tracer.eps,
                        so, sd, tmax, contrib, q_of)
    vis = integ._transmittance(so[:k], sd[:k], tmax[:k], _Counters(), ws) if k else np.zeros(0)
    _wf.direct_sum(contrib, q_of[:k], vis, i64(a), i64(b), i64(spp), i64(nl), out)


def _batches(n, per, threads):
    """Runs of ``n`` texels for the lighting workers: ``per`` texels each, and the block's last
    ``threads`` batches' worth in quarter batches, so that the workers finish a block together
    (its caller waits for the slowest before the next block starts)."""
    small = max(1, per // 4)
    out = []
    a = 0
    while a < n:
        b = min(n, a + (per if n - a > threads * per else small))
        out.append((a, b))
        a = b
    return out


def lighting_product(tracer: Tracer, first_texel, position, normal, tangent, triangle, albedo, progress=None):
    """Per-texel view-independent outgoing radiance (N, 3) and the mean incoming radiance (N, 3)."""
    return start_lighting(tracer, first_texel, position, normal, tangent, triangle, progress)(albedo)


def start_lighting(tracer: Tracer, first_texel, position, normal, tangent, triangle, progress=None):
    """:func:`lighting_product` in two steps: the paths are started on the tracer's worker threads
    (so the caller can evaluate the texels' material meanwhile); the returned ``finish(albedo)``
    waits for them and returns ``(radiance * albedo, radiance)``.  One block at a time: finish a
    block before starting the next (they share the tracer's integrator)."""
    from usdsmits.trace import _wavefront as _wf

    n = len(position)
    spp = tracer.spp
    if n == 0:
        return lambda albedo: (np.zeros((0, 3)), np.zeros((0, 3)))
    nrm = normal.astype(np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    nrm = np.ascontiguousarray(nrm)
    org = np.ascontiguousarray(tracer.origins(position, nrm, triangle))
    cam = TexelCamera(first_texel, spp, org, nrm, tangent)
    cam.ng = tracer.side_normals(nrm, triangle)
    total_pixels = (first_texel + n) * spp
    integ = tracer.integrator(cam, total_pixels)
    # in batches of whole texels: the direct light (every light, one sample each per spp), then
    # the indirect light (the integrator through the texel camera)
    batches = _batches(n, max(1, TRACE_BATCH // spp), tracer.threads)
    direct = np.zeros((n, 3))
    indirect = np.zeros((n, 3))

    def work(rng):
        import numba
        numba.set_num_threads(1)
        a, b = rng
        _direct_light(tracer, integ, first_texel, a, b, org, nrm, direct, integ._workspace(0))
        values, _c = integ.trace_batch((first_texel + a) * spp, (first_texel + b) * spp)
        _wf.hit_means(np.int64(spp), values["beauty"], values["depth"], indirect[a:b])
        if progress is not None:
            progress(b - a)

    wait = tracer.submit(work, batches)

    def finish(albedo):
        wait()
        mean_radiance = direct / math.pi + indirect
        return mean_radiance * albedo, mean_radiance

    return finish


def ao_product(tracer: Tracer, first_texel, position, normal, tangent, triangle):
    """Per-texel ambient occlusion (N,): unoccluded share of cosine rays within AO_DISTANCE x diagonal."""
    n = len(position)
    spp = tracer.spp
    if n == 0:
        return np.zeros(0)
    nrm = normal.astype(np.float64)
    org = tracer.origins(position, nrm, triangle)
    dist = AO_DISTANCE * max(tracer.diagonal, 1e-9)
    ng = tracer.side_normals(nrm, triangle)
    texel_ids = (first_texel + np.arange(n)).astype(np.uint64)
    free = np.zeros(n)
    for s in range(spp):
        pid = texel_ids * np.uint64(spp) + np.uint64(s)
        d = _above(cosine_directions(nrm, tangent, hash_uniform(pid, 7, 2)), ng)
        free += ~tracer.bvh.occluded(org, d, dist)
    return free / spp


def check_products(products):
    bad = [p for p in products if p not in PRODUCTS]
    if bad or not products:
        raise SmitsError(f"--products: expected a comma-separated list of {', '.join(PRODUCTS)}, "
                         f"got {','.join(products) or 'nothing'}")
    return tuple(p for p in PRODUCTS if p in products)
