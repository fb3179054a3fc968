"""numba kernels of the integrator's wavefront loop (see :mod:`usdsmits.trace.integrator`).

Every kernel is ``nogil`` and works point by point (no reductions across points, no fastmath), so
a path's numbers do not depend on the batch it is traced in or on the thread that traces it.  The
per-segment passes of the integrator -- camera rays, surface interpolation, escaped-ray emission,
light sampling and the MIS weights of next-event estimation, shadow-ray set-up, Russian roulette,
spawning the next segment's rays and the per-pixel means -- are one kernel each; the Python code
between them only passes arrays.

Lights the kernels sample and evaluate themselves (:func:`encode_lights`): domes (constant and
lat-long textured: :class:`~usdsmits.trace.lights.DomeLight`'s own vectorized methods call the same
kernels, so there is one implementation of its importance sampling), distant lights (delta and
cone) and point lights.  Area lights go through the vectorized methods of
:mod:`usdsmits.trace.lights` instead; both give the same numbers.

Cut-out surfaces (a material's presence below 1) are handled by :func:`cross_step` /
:func:`cross_scatter` (rays pass through with probability ``1 - presence``, up to
``MAX_CROSSINGS`` surfaces per segment) and, for shadow rays, :func:`transmit_step` (the product
of ``1 - presence`` over the surfaces crossed).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = dict(cache=True, nogil=True, error_model="numpy")
# small helpers inlined in Numba IR: no call, and no reference counting of the arrays they are
# passed (atomic increments that cost more than the helpers' arithmetic)
_jit_inline = dict(_jit, inline="always")

_U1 = 1.0 - 2.0 ** -24          # largest float32 below 1
_GOLD = np.uint64(0x9E3779B97F4A7C15)
_INV_4PI = 1.0 / (4.0 * math.pi)
_TWO_PI2 = 2 * math.pi ** 2

# light kinds of the encoded table
L_DOME = 0              # constant dome: emission
L_DISTANT_DELTA = 1     # emission, direction
L_DISTANT_CONE = 2      # emission, direction, cos_max
L_POINT = 3             # emission, position
L_DOME_TEX = 4          # lat-long dome: emission, offset of its record in the blob, width, height, total
L_EXTERNAL = -1         # not encoded (sampled by the light object; only in ``direct_rays``)
LIGHT_PARAMS = 16       # cone: emission, axis, cos_max, pdf, frame (t, b) of the axis
DOME_MATRIX = 9         # a textured dome's record: to_local (row-major), row cdf (h+1), column cdfs
                        # (h, w+1), pixel weights f (h, w), texture (h, w, 3), guide tables of the row
                        # cdf (h) and of the column cdfs (h, w)

# MIS strategies
S_MIS = 0
S_NEE = 1
S_BSDF = 2
STRATEGY_CODE = {"mis": S_MIS, "nee": S_NEE, "bsdf": S_BSDF}


def dome_record(to_local, row_cdf, col_cdf, f, texture):
    """A textured dome's record for the light blob (float64, see :data:`DOME_MATRIX`)."""
    h, w = f.shape
    rec = np.concatenate([np.asarray(to_local, np.float64).reshape(-1), row_cdf.reshape(-1), col_cdf.reshape(-1),
                          f.reshape(-1), texture.reshape(-1), np.zeros(h + h * w)])
    rec = np.ascontiguousarray(rec, np.float64)
    _fill_guides(rec, h, w)
    return rec


@numba.njit(**_jit)
def _fill_guides(rec, h, w):
    """Guide tables of a dome record: entry ``j`` of a table of ``G`` is the number of cdf entries
    ``<= j / G`` (the row cdf: ``G = h``; each row's column cdf 1..w: ``G = w``)."""
    rc = DOME_MATRIX
    cc = rc + h + 1
    go = cc + h * (w + 1) + h * w + h * w * 3
    for j in range(h):
        rec[go + j] = _count_le(rec, rc, h + 1, j / h)
    for y in range(h):
        row = cc + y * (w + 1) + 1
        for j in range(w):
            rec[go + h + y * w + j] = _count_le(rec, row, w, j / w)


def encode_lights(lights, external=False):
    """(kinds int64 (n,), params float64 (n, LIGHT_PARAMS), blob float64) of ``lights`` when the kernels
    handle all of them, else None.  ``external``: lights the kernels do not handle get kind
    :data:`L_EXTERNAL` instead (for :func:`direct_rays`)."""
    from usdsmits.trace.lights import DistantLight, DomeLight, PointLight

    kinds = np.zeros(len(lights), np.int64)
    par = np.zeros((len(lights), LIGHT_PARAMS), np.float64)
    parts = []
    size = 0
    for k, lt in enumerate(lights):
        par[k, :3] = lt.emission
        if type(lt) is DomeLight and lt.texture is None:
            kinds[k] = L_DOME
        elif type(lt) is DomeLight:
            rec = lt._record
            kinds[k] = L_DOME_TEX
            par[k, 3] = size
            par[k, 4] = lt.width
            par[k, 5] = lt.height
            par[k, 6] = lt._total
            parts.append(rec)
            size += rec.size
        elif type(lt) is DistantLight:
            kinds[k] = L_DISTANT_DELTA if lt.is_delta else L_DISTANT_CONE
            par[k, 3:6] = lt.direction
            par[k, 6] = lt.cos_max
            par[k, 7] = 1.0 / (2 * math.pi * max(1.0 - lt.cos_max, 1e-300))   # lights._cone_pdf
            par[k, 8:14] = _frame.py_func(*(float(x) for x in lt.direction))
        elif type(lt) is PointLight:
            kinds[k] = L_POINT
            par[k, 3:6] = lt.position
        elif external:
            kinds[k] = L_EXTERNAL
        else:
            return None
    blob = np.concatenate(parts) if parts else np.zeros(1)
    return kinds, par, np.ascontiguousarray(blob, np.float64)


# ----------------------------------------------------------------------------------------------
# random numbers: a counter-based hash of (seed, path, dimension)

@numba.njit(**_jit_inline)
def mix64(x):
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(**_jit_inline)
def rand(key, pid, dim):
    """The uniform of path ``pid``, dimension ``dim`` (what ``integrator._uniform`` gives)."""
    base = mix64(pid ^ key)
    x = mix64(base + np.uint64(dim) * _GOLD)
    v = np.float64(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    return min(v, _U1)


# ----------------------------------------------------------------------------------------------
# sine and cosine together

# fdlibm's split of pi/2 (33 + 53 bits) and its minimax polynomials of sin and cos on [-pi/4, pi/4]
_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_1T = 6.07710050650619224932e-11
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


@numba.njit(**_jit_inline)
def sincos(x):
    """(sin x, cos x) for ``|x| < 1e5`` to about one ulp, at once and without branches (libm's
    ``sin`` and ``cos`` are two calls of ~10 ns each; the light samples need both of one angle)."""
    k = math.floor(x * _INV_PIO2 + 0.5)
    r = (x - k * _PIO2_1) - k * _PIO2_1T
    z = r * r
    sn = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    cs = w + (((1.0 - w) - hz) + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
    q = np.int64(k) & 3
    a = cs if q & 1 else sn
    b = sn if q & 1 else cs
    return (-a if q & 2 else a), (-b if (q + 1) & 2 else b)


@numba.njit(**_jit)
def sincos_many(x, s, c):
    """:func:`sincos` of every element of ``x`` into ``s`` and ``c`` (the lights' numpy methods)."""
    for i in range(x.size):
        s[i], c[i] = sincos(x[i])


# ----------------------------------------------------------------------------------------------
# camera

@numba.njit(**_jit)
def path_ids(p0, spp, pid):
    for i in range(pid.size):
        pid[i] = np.uint64(p0 + i // spp) * np.uint64(spp) + np.uint64(i % spp)


@numba.njit(**_jit)
def camera_rays(key, p0, spp, width, height, pos, axes, tan_x, ortho_w, persp, o, d, pid):
    """Jittered rays of paths ``p0 * spp ...`` (``Camera.rays`` of the pixel positions)."""
    aspect = height / width
    for i in range(o.shape[0]):
        pix = p0 + i // spp
        p = np.uint64(pix) * np.uint64(spp) + np.uint64(i % spp)
        pid[i] = p
        px = np.float64(pix % width) + rand(key, p, 0)
        py = np.float64(pix // width) + rand(key, p, 1)
        sx = (px / width) * 2.0 - 1.0
        sy = 1.0 - (py / height) * 2.0
        if persp:
            a = sx * tan_x
            b = sy * (tan_x * aspect)
            dx = a * axes[0, 0] + b * axes[1, 0] - axes[2, 0]
            dy = a * axes[0, 1] + b * axes[1, 1] - axes[2, 1]
            dz = a * axes[0, 2] + b * axes[1, 2] - axes[2, 2]
            ln = math.sqrt(dx * dx + dy * dy + dz * dz)
            for c in range(3):
                o[i, c] = np.float32(pos[c])
            d[i, 0] = np.float32(dx / ln)
            d[i, 1] = np.float32(dy / ln)
            d[i, 2] = np.float32(dz / ln)
        else:
            hw = ortho_w / 2
            hh = hw * aspect
            a = sx * hw
            b = sy * hh
            for c in range(3):
                o[i, c] = np.float32(pos[c] + a * axes[0, c] + b * axes[1, c])
                d[i, c] = np.float32(-axes[2, c])


@numba.njit(**_jit)
def init_paths(radiance, alpha, albedo, normal, depth, slot, beta, pdf_prev, p_prev):
    """Film sums 0 (depth inf), throughput 1, previous pdf 0 (the camera), slot ``i`` for path ``i``."""
    for i in range(slot.size):
        for c in range(3):
            radiance[i, c] = 0.0
            albedo[i, c] = 0.0
            normal[i, c] = 0.0
            beta[i, c] = 1.0
            p_prev[i, c] = 0.0
        alpha[i] = 0.0
        depth[i] = np.inf
        slot[i] = i
        pdf_prev[i] = 0.0


# ----------------------------------------------------------------------------------------------
# surfaces

@numba.njit(**_jit)
def surface(P, NR, TG, ST, tri, bu, bv, pos, nrm, ng, tan, bit, st, rows, want_st=True):
    """Interpolated attributes of hit ``rows[i]`` into row ``i`` of the outputs: position, shading
    normal (the geometric one where the interpolated normal vanishes), geometric normal turned to
    the shading normal's side, tangent (Gram–Schmidt against the normal; any perpendicular where it
    vanishes), bitangent with the tangent's handedness sign, and ``st`` when ``want_st``. The
    general path calls it with ``rows = arange``."""
    for i in range(rows.size):
        r = rows[i]
        k = tri[r]
        b1 = np.float64(bu[r])
        b2 = np.float64(bv[r])
        b0 = 1.0 - b1 - b2
        e1x = P[k, 1, 0] - P[k, 0, 0]
        e1y = P[k, 1, 1] - P[k, 0, 1]
        e1z = P[k, 1, 2] - P[k, 0, 2]
        e2x = P[k, 2, 0] - P[k, 0, 0]
        e2y = P[k, 2, 1] - P[k, 0, 1]
        e2z = P[k, 2, 2] - P[k, 0, 2]
        gx = e1y * e2z - e1z * e2y
        gy = e1z * e2x - e1x * e2z
        gz = e1x * e2y - e1y * e2x
        gl = math.sqrt(gx * gx + gy * gy + gz * gz)
        gl = 1.0 / gl if gl > 0 else 0.0
        gx *= gl
        gy *= gl
        gz *= gl
        nx = b0 * NR[k, 0, 0] + b1 * NR[k, 1, 0] + b2 * NR[k, 2, 0]
        ny = b0 * NR[k, 0, 1] + b1 * NR[k, 1, 1] + b2 * NR[k, 2, 1]
        nz = b0 * NR[k, 0, 2] + b1 * NR[k, 1, 2] + b2 * NR[k, 2, 2]
        nl = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nl < 1e-12:
            nx, ny, nz = gx, gy, gz
        else:
            nx /= nl
            ny /= nl
            nz /= nl
        if gx * nx + gy * ny + gz * nz < 0.0:
            gx, gy, gz = -gx, -gy, -gz
        for c in range(3):
            pos[i, c] = b0 * P[k, 0, c] + b1 * P[k, 1, c] + b2 * P[k, 2, c]
        if want_st:
            for c in range(2):
                st[i, c] = b0 * ST[k, 0, c] + b1 * ST[k, 1, c] + b2 * ST[k, 2, c]
        tx = b0 * TG[k, 0, 0] + b1 * TG[k, 1, 0] + b2 * TG[k, 2, 0]
        ty = b0 * TG[k, 0, 1] + b1 * TG[k, 1, 1] + b2 * TG[k, 2, 1]
        tz = b0 * TG[k, 0, 2] + b1 * TG[k, 1, 2] + b2 * TG[k, 2, 2]
        dt = tx * nx + ty * ny + tz * nz
        tx -= dt * nx
        ty -= dt * ny
        tz -= dt * nz
        tl = math.sqrt(tx * tx + ty * ty + tz * tz)
        if tl < 1e-9:   # any perpendicular
            if abs(nx) < 0.9:
                tx, ty, tz = 0.0, nz, -ny       # x cross n
            else:
                tx, ty, tz = -nz, 0.0, nx       # y cross n
            tl = math.sqrt(tx * tx + ty * ty + tz * tz)
        tx /= tl
        ty /= tl
        tz /= tl
        sg = -1.0 if TG[k, 0, 3] < 0 else 1.0
        nrm[i, 0] = nx
        nrm[i, 1] = ny
        nrm[i, 2] = nz
        ng[i, 0] = gx
        ng[i, 1] = gy
        ng[i, 2] = gz
        tan[i, 0] = tx
        tan[i, 1] = ty
        tan[i, 2] = tz
        bit[i, 0] = sg * (ny * tz - nz * ty)
        bit[i, 1] = sg * (nz * tx - nx * tz)
        bit[i, 2] = sg * (nx * ty - ny * tx)


@numba.njit(**_jit)
def shade_points(P, NR, TG, ST, MAT, tri, bu, bv, on_light, slot, d, seg, cam_pos, fwd, alpha, normal, depth,
                 want_st, rows, pos, nrm, ng, tan, bit, st, mat, wo):
    """The rows of the active set that shade a surface (hit, not nearer an area light) into
    ``rows[:nh]`` and their geometry into the first ``nh`` rows of ``pos nrm ng tan bit st mat``
    (``st`` only when ``want_st``) and columns of ``wo`` ((3, capacity) float32); first-segment
    AOVs.  Returns (nh, whether all of them have one material)."""
    nh = 0
    for i in range(tri.size):
        if tri[i] >= 0 and not on_light[i]:
            rows[nh] = i
            nh += 1
    surface(P, NR, TG, ST, tri, bu, bv, pos, nrm, ng, tan, bit, st, rows[:nh], want_st)
    single = True
    for i in range(nh):
        r = rows[i]
        mat[i] = MAT[tri[r]]
        if mat[i] != mat[0]:
            single = False
        wo[0, i] = -d[r, 0]
        wo[1, i] = -d[r, 1]
        wo[2, i] = -d[r, 2]
        if seg == 0:
            s = slot[r]
            alpha[s] = 1.0
            for c in range(3):
                normal[s, c] = nrm[i, c]
            depth[s] = ((pos[i, 0] - cam_pos[0]) * fwd[0] + (pos[i, 1] - cam_pos[1]) * fwd[1]
                        + (pos[i, 2] - cam_pos[2]) * fwd[2])
    return nh, single


# ----------------------------------------------------------------------------------------------
# cut-outs

@numba.njit(**_jit)
def cut_rows(tri, MAT, cutmat, rows, mat):
    """The rays whose hit is on a material with cut-outs into ``rows`` (their materials into
    ``mat``); returns their count."""
    k = 0
    for i in range(tri.size):
        if tri[i] >= 0:
            mi = MAT[tri[i]]
            if cutmat[mi]:
                rows[k] = i
                mat[k] = mi
                k += 1
    return k


@numba.njit(**_jit)
def const_presence(mat, mat_pres, pres):
    """Presence of the hits of materials with a constant one (``mat_pres``; NaN: evaluated per
    point, left to the caller); returns whether any hit needs evaluating."""
    more = False
    for j in range(mat.size):
        v = mat_pres[mat[j]]
        if v != v:
            more = True
            pres[j] = 1.0
        else:
            pres[j] = v
    return more


@numba.njit(**_jit_inline)
def _beyond(pos, ng, d, j, r, eps):
    """The origin just beyond surface point ``j`` along ray ``r``'s direction."""
    dn = np.float64(d[r, 0]) * ng[j, 0] + np.float64(d[r, 1]) * ng[j, 1] + np.float64(d[r, 2]) * ng[j, 2]
    sgn = 1.0 if dn > 0 else (-1.0 if dn < 0 else 0.0)
    return (pos[j, 0] + ng[j, 0] * sgn * eps, pos[j, 1] + ng[j, 1] * sgn * eps,
            pos[j, 2] + ng[j, 2] * sgn * eps)


@numba.njit(**_jit)
def cross_step(key, dim, rows, pres, pid, slot, pos, ng, d, eps, last, oo, trav, tri, hit_t, gone):
    """Presence decisions at the cut-out hits ``rows`` (geometry and presence in row ``j`` of
    ``pos ng pres``): a ray passes through with probability ``1 - presence`` (uniform ``dim``);
    it then continues from just beyond the surface (``oo``; ``trav`` accumulates the distance),
    or, at the ``last`` crossing, counts as escaped.  Passing rays get ``tri = -1``; those that
    continue go to ``gone``; returns their count."""
    k = 0
    for j in range(rows.size):
        pj = pres[j]
        if not pj < 1.0:
            continue
        r = rows[j]
        if rand(key, pid[slot[r]], dim) < pj:
            continue
        tri[r] = -1
        hit_t[r] = np.inf
        if last:
            continue
        x, y, z = _beyond(pos, ng, d, j, r, eps)
        dx = x - np.float64(oo[r, 0])
        dy = y - np.float64(oo[r, 1])
        dz = z - np.float64(oo[r, 2])
        trav[r] += math.sqrt(dx * dx + dy * dy + dz * dz)
        oo[r, 0] = np.float32(x)
        oo[r, 1] = np.float32(y)
        oo[r, 2] = np.float32(z)
        gone[k] = r
        k += 1
    return k


@numba.njit(**_jit)
def gather_rays(idx, o, d, o2, d2):
    for j in range(idx.size):
        r = idx[j]
        for c in range(3):
            o2[j, c] = o[r, c]
            d2[j, c] = d[r, c]


@numba.njit(**_jit)
def cross_scatter(gone, tri2, t2, u2, v2, trav, MAT, cutmat, tri, hit_t, u, v, rows, mat):
    """The hits of the rays that went through a cut-out back into the segment's hit arrays
    (distances from the segment's origin); those on cut-out materials again into ``rows`` /
    ``mat``; returns their count."""
    k = 0
    for j in range(gone.size):
        r = gone[j]
        tr = tri2[j]
        if tr < 0:
            continue
        tri[r] = tr
        hit_t[r] = trav[r] + t2[j]
        u[r] = u2[j]
        v[r] = v2[j]
        mi = MAT[tr]
        if cutmat[mi]:
            rows[k] = r
            mat[k] = mi
            k += 1
    return k


@numba.njit(**_jit)
def shadow_hits(live, tri, t, left, MAT, hit, htri, hu, hv, u, v, mat):
    """Shadow rays ``live`` whose closest hit (``tri t u v``, one row per live ray) lies before
    ``left``: into ``hit`` (their indices) and ``htri hu hv mat``; returns their count."""
    k = 0
    for j in range(live.size):
        if tri[j] >= 0 and t[j] < left[live[j]]:
            hit[k] = live[j]
            htri[k] = tri[j]
            hu[k] = u[j]
            hv[k] = v[j]
            mat[k] = MAT[tri[j]]
            k += 1
    return k


@numba.njit(**_jit)
def transmit_step(hit, pres, pos, ng, d, eps, tr, oo, left, live):
    """Transmittance through the surfaces hit (row ``j`` of ``pres pos ng`` for shadow ray
    ``hit[j]``): ``tr *= 1 - presence``; rays still transmitting continue from just beyond the
    surface (into ``live``; ``left`` is their remaining distance); returns their count."""
    k = 0
    for j in range(hit.size):
        r = hit[j]
        tr[r] *= 1.0 - pres[j]
        if not tr[r] > 0:
            continue
        x, y, z = _beyond(pos, ng, d, j, r, eps)
        dx = x - np.float64(oo[r, 0])
        dy = y - np.float64(oo[r, 1])
        dz = z - np.float64(oo[r, 2])
        left[r] -= math.sqrt(dx * dx + dy * dy + dz * dz)
        oo[r, 0] = np.float32(x)
        oo[r, 1] = np.float32(y)
        oo[r, 2] = np.float32(z)
        live[k] = r
        k += 1
    return k


@numba.njit(**_jit)
def add_visible(contrib, target, vis, radiance):
    """``radiance[target] += contrib * vis`` (shadow rays through cut-outs)."""
    for k in range(target.size):
        s = target[k]
        radiance[s, 0] += contrib[k, 0] * vis[k]
        radiance[s, 1] += contrib[k, 1] * vis[k]
        radiance[s, 2] += contrib[k, 2] * vis[k]


# ----------------------------------------------------------------------------------------------
# lights

@numba.njit(**_jit_inline)
def _frame(nx, ny, nz):
    """Orthonormal (t, b) around a unit vector (Duff et al. 2017), as ``lights._frame``."""
    sign = 1.0 if nz >= 0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@numba.njit(**_jit_inline)
def _dome_tex_pdf(blob, fo, w, h, total, x, y, ly):
    sin_t = math.sqrt(max(0.0, 1.0 - ly * ly))
    p_uv = blob[fo + y * w + x] * np.float64(w * h) / total
    if sin_t > 0:
        return p_uv / (_TWO_PI2 * max(sin_t, 1e-300))
    return 0.0


@numba.njit(**_jit_inline)
def _count_le(a, start, n, u):
    """How many entries of the sorted ``a[start:start + n]`` are ``<= u`` (a binary search without
    data-dependent branches: the random uniforms would mispredict half of them)."""
    base = 0
    m = n
    while m > 1:
        half = m >> 1
        base = base + half if a[start + base + half - 1] <= u else base
        m -= half
    if n > 0 and a[start + base] <= u:
        base += 1
    return base


@numba.njit(**_jit_inline)
def _count_guided(a, start, n, u, gi, G):
    """``_count_le(a, start, n, u)`` for ``0 <= u < 1``, from the guide table ``a[gi:gi + G]``
    (a starting point; the scans make the count exact whatever the rounding of ``u * G``)."""
    i = np.int64(a[gi + min(np.int64(u * G), G - 1)])
    while i > 0 and a[start + i - 1] > u:
        i -= 1
    while i < n and a[start + i] <= u:
        i += 1
    return i


@numba.njit(**_jit_inline)
def dome_tex_sample(par, k, blob, u0, u1):
    """(wi xyz, radiance rgb, pdf) of a sample of the lat-long dome ``k``: row from the marginal
    cdf, column from the row's conditional cdf (piecewise constant, continuous within the pixel),
    solid-angle pdf ``p(u, v) / (2 pi^2 sin theta)`` (see :class:`usdsmits.trace.lights.DomeLight`)."""
    off = np.int64(par[k, 3])
    w = np.int64(par[k, 4])
    h = np.int64(par[k, 5])
    total = par[k, 6]
    rc = off + DOME_MATRIX
    cc = rc + h + 1
    fo = cc + h * (w + 1)
    to = fo + h * w
    go = to + h * w * 3
    # the row: (number of row-cdf entries <= u0) - 1 (searchsorted "right"); the cdf is sorted up
    # to its last entry, forced to 1 > u0, so the predicate is monotone
    y = min(max(_count_guided(blob, rc, h + 1, u0, go, h) - 1, 0), h - 1)
    c0 = blob[rc + y]
    c1 = blob[rc + y + 1]
    fy = min(max((u0 - c0) / (c1 - c0 if c1 > c0 else 1.0), 0.0), 1.0 - 1e-12)
    # the column: number of the row's cdf entries 1..w that are <= u1
    row = cc + y * (w + 1)
    x = min(max(_count_guided(blob, row + 1, w, u1, go + h + y * w, w), 0), w - 1)
    a = blob[row + x]
    b = blob[row + x + 1]
    fx = min(max((u1 - a) / (b - a if b > a else 1.0), 0.0), 1.0 - 1e-12)
    uu = (x + fx) / w
    vv = (y + fy) / h
    ly, cl = sincos(math.pi * (0.5 - vv))        # latitude
    s_lon, c_lon = sincos(math.pi * (1 - 2 * uu))
    lx = cl * s_lon
    lz = cl * c_lon
    # world = local @ to_local.T (to_local is a rotation)
    wx = lx * blob[off] + ly * blob[off + 1] + lz * blob[off + 2]
    wy = lx * blob[off + 3] + ly * blob[off + 4] + lz * blob[off + 5]
    wz = lx * blob[off + 6] + ly * blob[off + 7] + lz * blob[off + 8]
    ln = math.sqrt(wx * wx + wy * wy + wz * wz)
    if ln > 0:
        wx /= ln
        wy /= ln
        wz /= ln
    else:
        wx = wy = wz = 0.0
    pdf = _dome_tex_pdf(blob, fo, w, h, total, x, y, ly)
    t = to + (y * w + x) * 3
    return wx, wy, wz, blob[t] * par[k, 0], blob[t + 1] * par[k, 1], blob[t + 2] * par[k, 2], pdf


@numba.njit(**_jit_inline)
def dome_tex_eval(par, k, blob, dx, dy, dz):
    """(radiance rgb, pdf) of the lat-long dome ``k`` along the direction ``d`` (nearest pixel)."""
    off = np.int64(par[k, 3])
    w = np.int64(par[k, 4])
    h = np.int64(par[k, 5])
    total = par[k, 6]
    fo = off + DOME_MATRIX + h + 1 + h * (w + 1)
    to = fo + h * w
    # local = d @ to_local
    lx = dx * blob[off] + dy * blob[off + 3] + dz * blob[off + 6]
    ly = dx * blob[off + 1] + dy * blob[off + 4] + dz * blob[off + 7]
    lz = dx * blob[off + 2] + dy * blob[off + 5] + dz * blob[off + 8]
    ln = math.sqrt(lx * lx + ly * ly + lz * lz)
    if ln > 0:
        lx /= ln
        ly /= ln
        lz /= ln
    else:
        lx = ly = lz = 0.0
    lat = math.asin(min(max(ly, -1.0), 1.0))
    lon = math.atan2(lx, lz)
    u = (1 - lon / math.pi) / 2
    v = 0.5 - lat / math.pi
    x = min(max(np.int64(u * w), 0), w - 1)
    y = min(max(np.int64(v * h), 0), h - 1)
    pdf = _dome_tex_pdf(blob, fo, w, h, total, x, y, ly)
    t = to + (y * w + x) * 3
    return blob[t] * par[k, 0], blob[t + 1] * par[k, 1], blob[t + 2] * par[k, 2], pdf


@numba.njit(**_jit)
def dome_tex_sample_many(par, blob, u, wi, le, pdf):
    """``DomeLight.sample`` of a textured dome (``par`` its one row) for the uniforms ``u`` (n, 2)."""
    for i in range(u.shape[0]):
        wx, wy, wz, lr, lg, lb, p = dome_tex_sample(par, 0, blob, u[i, 0], u[i, 1])
        wi[i, 0] = wx
        wi[i, 1] = wy
        wi[i, 2] = wz
        le[i, 0] = lr
        le[i, 1] = lg
        le[i, 2] = lb
        pdf[i] = p


@numba.njit(**_jit)
def dome_tex_eval_many(par, blob, d, le, pdf):
    """``DomeLight.radiance`` and ``pdf`` of a textured dome along the directions ``d`` (n, 3)."""
    for i in range(d.shape[0]):
        lr, lg, lb, p = dome_tex_eval(par, 0, blob, d[i, 0], d[i, 1], d[i, 2])
        le[i, 0] = lr
        le[i, 1] = lg
        le[i, 2] = lb
        pdf[i] = p


@numba.njit(**_jit_inline)
def sample_light(kind, par, k, blob, px, py, pz, u0, u1):
    """(wi xyz, radiance rgb, distance, pdf, delta) of a sample of light ``k`` (row of ``par``)."""
    inf = np.inf
    er = par[k, 0]
    eg = par[k, 1]
    eb = par[k, 2]
    if kind == L_DOME_TEX:
        wx, wy, wz, lr, lg, lb, pdf = dome_tex_sample(par, k, blob, u0, u1)
        return wx, wy, wz, lr, lg, lb, inf, pdf, False
    if kind == L_DOME:
        z = 1 - 2 * u0
        r = math.sqrt(max(0.0, 1 - z * z))
        s_phi, c_phi = sincos(2 * math.pi * u1)
        return r * c_phi, r * s_phi, z, er, eg, eb, inf, _INV_4PI, False
    if kind == L_DISTANT_DELTA:
        return par[k, 3], par[k, 4], par[k, 5], er, eg, eb, inf, inf, True
    if kind == L_DISTANT_CONE:
        ax = par[k, 3]
        ay = par[k, 4]
        az = par[k, 5]
        cos_max = par[k, 6]
        cos_t = 1.0 - u0 * (1.0 - cos_max)
        sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
        s_phi, c_phi = sincos(2 * math.pi * u1)
        c = sin_t * c_phi
        s = sin_t * s_phi
        # the axis' frame _frame(ax, ay, az) and the cone's pdf, precomputed by encode_lights
        return (par[k, 8] * c + par[k, 11] * s + ax * cos_t, par[k, 9] * c + par[k, 12] * s + ay * cos_t,
                par[k, 10] * c + par[k, 13] * s + az * cos_t, er, eg, eb, inf, par[k, 7], False)
    # point
    dx = par[k, 3] - px
    dy = par[k, 4] - py
    dz = par[k, 5] - pz
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist > 0:
        inv = 1.0 / (dist * dist)
        return dx / dist, dy / dist, dz / dist, er * inv, eg * inv, eb * inv, dist, inf, True
    return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, dist, inf, True


@numba.njit(**_jit_inline)
def light_radiance_pdf(kind, par, k, blob, dx, dy, dz):
    """Radiance seen along ``d`` by an escaped ray and the solid-angle pdf of sampling ``d``."""
    if kind == L_DOME_TEX:
        return dome_tex_eval(par, k, blob, dx, dy, dz)
    if kind == L_DOME:
        return par[k, 0], par[k, 1], par[k, 2], _INV_4PI
    if kind == L_DISTANT_CONE:
        ln = math.sqrt(dx * dx + dy * dy + dz * dz)
        inside = False
        if ln > 0:
            inside = (dx / ln) * par[k, 3] + (dy / ln) * par[k, 4] + (dz / ln) * par[k, 5] >= par[k, 6]
        if inside:
            return par[k, 0], par[k, 1], par[k, 2], par[k, 7]
        return 0.0, 0.0, 0.0, 0.0
    return 0.0, 0.0, 0.0, 0.0


@numba.njit(**_jit_inline)
def mis_light_hit(pdf_light, pdf_bsdf, from_camera, n_sampled, strategy):
    """Weight of a BSDF-sampled ray that reached a light (``Integrator._w_light_hit``)."""
    if strategy == S_BSDF:
        return 1.0
    if from_camera:
        return 1.0
    if strategy == S_NEE:
        return 0.0
    pl = pdf_light / n_sampled
    pb2 = pdf_bsdf * pdf_bsdf
    den = pb2 + pl * pl
    return pb2 / den if den > 0 else 1.0


@numba.njit(**_jit)
def escaped_emission(tri, on_light, slot, d, beta, pdf_prev, kinds, par, blob, n_sampled, strategy, radiance):
    """Add the emission of the (encoded) infinite lights seen by the escaped rays."""
    for i in range(tri.size):
        if tri[i] >= 0 or on_light[i]:
            continue
        dx = np.float64(d[i, 0])
        dy = np.float64(d[i, 1])
        dz = np.float64(d[i, 2])
        s = slot[i]
        for k in range(kinds.size):
            lr, lg, lb, lpdf = light_radiance_pdf(kinds[k], par, k, blob, dx, dy, dz)
            w = mis_light_hit(lpdf, pdf_prev[i], pdf_prev[i] == 0.0, n_sampled, strategy)
            radiance[s, 0] += beta[i, 0] * lr * w
            radiance[s, 1] += beta[i, 1] * lg * w
            radiance[s, 2] += beta[i, 2] * lb * w


@numba.njit(**_jit)
def add_emission(act, slot, beta, em, radiance):
    for i in range(act.size):
        a = act[i]
        s = slot[a]
        for c in range(3):
            radiance[s, c] += beta[a, c] * em[i, c]


@numba.njit(**_jit)
def group_setup(key, dim_light, dim_bsdf, act, slot, pid, pos, kinds, par, blob, sample, ids, ub, wi, le, dist,
                lpdf, delta, wi32):
    """Per shading point: its path id, the three BSDF uniforms (``ub`` (3, m), the BSDF kernels'
    precision) and, when ``sample``, one light sample: light ``min(int(u * n), n - 1)``, then its
    ``sample`` (``wi32``: ``wi`` in the BSDF kernels' precision, (3, m))."""
    nl = kinds.size
    for i in range(act.size):
        p = pid[slot[act[i]]]
        ids[i] = p
        for j in range(3):
            ub[j, i] = rand(key, p, dim_bsdf + j)
        if not sample:
            continue
        uc = rand(key, p, dim_light)
        u0 = rand(key, p, dim_light + 1)
        u1 = rand(key, p, dim_light + 2)
        k = min(np.int64(uc * nl), nl - 1)
        wx, wy, wz, lr, lg, lb, ds, pdf, dl = sample_light(kinds[k], par, k, blob, pos[i, 0], pos[i, 1], pos[i, 2],
                                                           u0, u1)
        wi[i, 0] = wx
        wi[i, 1] = wy
        wi[i, 2] = wz
        le[i, 0] = lr
        le[i, 1] = lg
        le[i, 2] = lb
        dist[i] = ds
        lpdf[i] = pdf
        delta[i] = dl
        wi32[0, i] = wx
        wi32[1, i] = wy
        wi32[2, i] = wz


@numba.njit(**_jit)
def nee_shadow_rays(act, slot, beta, pos, ng, wi, le, dist, lpdf, delta, f, n_lights, mis, eps,
                    so, sd, tmax, contrib, target):
    """Unoccluded contributions of the light samples and their shadow rays; returns their count."""
    k = 0
    for i in range(act.size):
        pl = lpdf[i]
        if not (pl > 0 and (le[i, 0] > 0 or le[i, 1] > 0 or le[i, 2] > 0)):
            continue
        dl = delta[i]
        inv = (1.0 if dl else 1.0 / pl) * n_lights
        wmis = 1.0
        if mis and not dl:
            pls = pl / n_lights
            pb = np.float64(f[3, i])
            wmis = pls * pls / max(pls * pls + pb * pb, 1e-300)
        a = act[i]
        sc = inv * wmis
        cr = beta[a, 0] * np.float64(f[0, i]) * le[i, 0] * sc
        cg = beta[a, 1] * np.float64(f[1, i]) * le[i, 1] * sc
        cb = beta[a, 2] * np.float64(f[2, i]) * le[i, 2] * sc
        if not (cr > 0 or cg > 0 or cb > 0):
            continue
        dn = wi[i, 0] * ng[i, 0] + wi[i, 1] * ng[i, 1] + wi[i, 2] * ng[i, 2]
        sgn = 1.0 if dn > 0 else (-1.0 if dn < 0 else 0.0)
        for c in range(3):
            so[k, c] = np.float32(pos[i, c] + ng[i, c] * sgn * eps)
            sd[k, c] = np.float32(wi[i, c])
        ds = dist[i]
        tmax[k] = ds * (1.0 - 1e-4) - eps if np.isfinite(ds) else 1e30
        contrib[k, 0] = cr
        contrib[k, 1] = cg
        contrib[k, 2] = cb
        target[k] = slot[a]
        k += 1
    return k


@numba.njit(**_jit)
def add_unoccluded(contrib, target, occluded, radiance):
    for k in range(target.size):
        if not occluded[k]:
            s = target[k]
            radiance[s, 0] += contrib[k, 0]
            radiance[s, 1] += contrib[k, 1]
            radiance[s, 2] += contrib[k, 2]


@numba.njit(**_jit)
def continue_paths(act, slot, beta, pos, ng, wi3, wt, pdf, lobe, ids, key, dim_rr, rr, seg, eps, albedo,
                   n_slot, n_o, n_d, n_beta, n_pdf, n_p, offset):
    """Albedo AOV, throughput update, Russian roulette and the next segment's rays (appended at
    ``offset`` of the ``n_*`` arrays); returns the new count."""
    k = offset
    for i in range(act.size):
        a = act[i]
        s = slot[a]
        w0 = np.float64(wt[0, i])
        w1 = np.float64(wt[1, i])
        w2 = np.float64(wt[2, i])
        if seg == 0:
            albedo[s, 0] = w0 if np.isfinite(w0) else 0.0
            albedo[s, 1] = w1 if np.isfinite(w1) else 0.0
            albedo[s, 2] = w2 if np.isfinite(w2) else 0.0
        b0 = beta[a, 0] * w0
        b1 = beta[a, 1] * w1
        b2 = beta[a, 2] * w2
        p = np.float64(pdf[i])
        if not (p > 0 and lobe[i] >= 0 and np.isfinite(b0) and np.isfinite(b1) and np.isfinite(b2)
                and (b0 > 0 or b1 > 0 or b2 > 0)):
            continue
        if rr:
            q = min(max(b0, max(b1, b2)), 0.95)
            if not rand(key, ids[i], dim_rr) < q:
                continue
            b0 /= q
            b1 /= q
            b2 /= q
        x = np.float64(wi3[0, i])
        y = np.float64(wi3[1, i])
        z = np.float64(wi3[2, i])
        ln = math.sqrt(x * x + y * y + z * z)
        x /= ln
        y /= ln
        z /= ln
        dn = x * ng[i, 0] + y * ng[i, 1] + z * ng[i, 2]
        sgn = 1.0 if dn > 0 else (-1.0 if dn < 0 else 0.0)
        n_slot[k] = s
        for c in range(3):
            n_o[k, c] = np.float32(pos[i, c] + ng[i, c] * sgn * eps)
            n_p[k, c] = pos[i, c]
        n_d[k, 0] = np.float32(x)
        n_d[k, 1] = np.float32(y)
        n_d[k, 2] = np.float32(z)
        n_beta[k, 0] = b0
        n_beta[k, 1] = b1
        n_beta[k, 2] = b2
        n_pdf[k] = p
        k += 1
    return k


# ----------------------------------------------------------------------------------------------
# bakes (usdsmits.bake.products)

@numba.njit(**_jit_inline)
def bake_uniform(index, stream, j):
    """Uniform ``j`` of ``usdsmits.bake.products.hash_uniform(index, stream, dims)``."""
    base = mix64(index ^ mix64(np.uint64(0x5EED0000 + stream)))
    x = mix64(base + np.uint64(j + 1) * _GOLD)
    return np.float64(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(**_jit)
def texel_frames(nrm, tan, frames):
    """Per texel the frame of its cosine directions (``products.cosine_directions``): row ``(t,
    b, n)`` of ``frames`` (N, 9) -- ``n`` the unit normal, ``t`` the tangent made perpendicular to
    it (any perpendicular when it vanishes), ``b = n x t``."""
    for i in range(nrm.shape[0]):
        nx = nrm[i, 0]
        ny = nrm[i, 1]
        nz = nrm[i, 2]
        ln = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-30)
        nx /= ln
        ny /= ln
        nz /= ln
        tx = tan[i, 0]
        ty = tan[i, 1]
        tz = tan[i, 2]
        dt = tx * nx + ty * ny + tz * nz
        tx = tx - nx * dt
        ty = ty - ny * dt
        tz = tz - nz * dt
        tl = math.sqrt(tx * tx + ty * ty + tz * tz)
        if tl > 1e-8:
            tl = max(tl, 1e-30)
            tx /= tl
            ty /= tl
            tz /= tl
        else:
            if abs(nx) < 0.9:
                ax, ay, az = 1.0, 0.0, 0.0
            else:
                ax, ay, az = 0.0, 1.0, 0.0
            da = ax * nx + ay * ny + az * nz
            ax = ax - nx * da
            ay = ay - ny * da
            az = az - nz * da
            al = math.sqrt(ax * ax + ay * ay + az * az)
            tx = ax / al
            ty = ay / al
            tz = az / al
        frames[i, 0] = tx
        frames[i, 1] = ty
        frames[i, 2] = tz
        frames[i, 3] = ny * tz - nz * ty
        frames[i, 4] = nz * tx - nx * tz
        frames[i, 5] = nx * ty - ny * tx
        frames[i, 6] = nx
        frames[i, 7] = ny
        frames[i, 8] = nz


@numba.njit(**_jit)
def texel_rays(key, p0, spp, first, cam_spp, org, frames, ng, o, d, pid):
    """Rays of paths ``p0 * spp ...`` of a texel camera: path ``texel * cam_spp + sample`` is a
    cosine-distributed direction in the texel's frame (:func:`texel_frames`; uniforms 0 and 1 of
    the path), mirrored above its geometric normal ``ng`` (None: not), from the texel's origin
    ``org``."""
    for i in range(o.shape[0]):
        pix = p0 + i // spp
        p = np.uint64(pix) * np.uint64(spp) + np.uint64(i % spp)
        pid[i] = p
        u0 = rand(key, p, 0)
        u1 = rand(key, p, 1)
        t = pix // cam_spp - first
        r = math.sqrt(u0)
        s_phi, c_phi = sincos(2.0 * math.pi * u1)
        z = math.sqrt(max(1.0 - u0, 0.0))
        rc = r * c_phi
        rs = r * s_phi
        dx = rc * frames[t, 0] + rs * frames[t, 3] + z * frames[t, 6]
        dy = rc * frames[t, 1] + rs * frames[t, 4] + z * frames[t, 7]
        dz = rc * frames[t, 2] + rs * frames[t, 5] + z * frames[t, 8]
        dl = math.sqrt(dx * dx + dy * dy + dz * dz)
        dx /= dl
        dy /= dl
        dz /= dl
        if ng is not None:
            c = dx * ng[t, 0] + dy * ng[t, 1] + dz * ng[t, 2]
            if c < 0:
                dx = dx - 2.0 * c * ng[t, 0]
                dy = dy - 2.0 * c * ng[t, 1]
                dz = dz - 2.0 * c * ng[t, 2]
        for q in range(3):
            o[i, q] = np.float32(org[t, q])
        d[i, 0] = np.float32(dx)
        d[i, 1] = np.float32(dy)
        d[i, 2] = np.float32(dz)


@numba.njit(**_jit)
def direct_rays(first, i0, i1, spp, org, nrm, kinds, par, blob, ext_wi, ext_le, ext_dist, ext_pdf, eps,
                so, sd, tmax, contrib, q_of):
    """The direct-light samples of texels ``i0 .. i1 - 1`` (rows of ``org nrm``; global texel
    ``first + i``): for every sample ``s < spp`` and light ``l`` one sample of the light
    (uniforms ``bake_uniform(texel * spp + s, 100 + l, 0..1)``; lights of kind
    :data:`L_EXTERNAL` from ``ext_*``), its contribution ``L cos / pdf`` (delta lights ``L
    cos``) into row ``q = ((i - i0) * spp + s) * n_lights + l`` of ``contrib`` (0 when unlit)
    and, when lit, a shadow ray (``q_of`` its row).  The rays are in (texel, light, sample) order
    (packets of similar directions); returns their count."""
    nl = kinds.size
    k = 0
    for i in range(i0, i1):
        tid = np.uint64(first + i)
        for l in range(nl):
            kind = kinds[l]
            below = False
            if kind == L_DISTANT_CONE:
                # the whole cone below the texel's horizon (with a margin for the rounding of the
                # samples): every sample's cosine is negative, its contribution 0
                sin_max = math.sqrt(max(0.0, 1.0 - par[l, 6] * par[l, 6]))
                below = par[l, 3] * nrm[i, 0] + par[l, 4] * nrm[i, 1] + par[l, 5] * nrm[i, 2] < -sin_max - 1e-6
            for s in range(spp):
                q = ((i - i0) * spp + s) * nl + l
                if below:
                    contrib[q, 0] = 0.0
                    contrib[q, 1] = 0.0
                    contrib[q, 2] = 0.0
                    continue
                if kind == L_EXTERNAL:
                    wx = ext_wi[q, 0]
                    wy = ext_wi[q, 1]
                    wz = ext_wi[q, 2]
                    lr = ext_le[q, 0]
                    lg = ext_le[q, 1]
                    lb = ext_le[q, 2]
                    ds = ext_dist[q]
                    pdf = ext_pdf[q]
                else:
                    pid = tid * np.uint64(spp) + np.uint64(s)
                    u0 = bake_uniform(pid, 100 + l, 0)
                    u1 = bake_uniform(pid, 100 + l, 1)
                    wx, wy, wz, lr, lg, lb, ds, pdf, _dl = sample_light(kind, par, l, blob, org[i, 0], org[i, 1],
                                                                        org[i, 2], u0, u1)
                cos = wx * nrm[i, 0] + wy * nrm[i, 1] + wz * nrm[i, 2]
                if np.isinf(pdf):
                    w = 1.0
                elif pdf > 0 and np.isfinite(pdf):
                    w = 1.0 / pdf
                else:
                    w = 1.0
                if not (pdf > 0 and cos > 0):
                    w = 0.0
                cw = cos * w
                cr = lr * cw
                cg = lg * cw
                cb = lb * cw
                if not (cr > 0 or cg > 0 or cb > 0):
                    contrib[q, 0] = 0.0
                    contrib[q, 1] = 0.0
                    contrib[q, 2] = 0.0
                    continue
                contrib[q, 0] = cr
                contrib[q, 1] = cg
                contrib[q, 2] = cb
                for c in range(3):
                    so[k, c] = np.float32(org[i, c])
                sd[k, 0] = np.float32(wx)
                sd[k, 1] = np.float32(wy)
                sd[k, 2] = np.float32(wz)
                tmax[k] = ds * (1.0 - 1e-4) - eps if np.isfinite(ds) else 1e30
                q_of[k] = q
                k += 1
    return k


@numba.njit(**_jit)
def direct_sum(contrib, q_of, vis, i0, i1, spp, n_lights, out):
    """``out[i]``: the mean over the samples of the contributions times their shadow rays'
    visibility (``vis``), summed in (sample, light) order."""
    for j in range(q_of.size):
        q = q_of[j]
        contrib[q, 0] *= vis[j]
        contrib[q, 1] *= vis[j]
        contrib[q, 2] *= vis[j]
    per = spp * n_lights
    for i in range(i0, i1):
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        base = (i - i0) * per
        for q in range(base, base + per):
            r0 += contrib[q, 0]
            r1 += contrib[q, 1]
            r2 += contrib[q, 2]
        out[i, 0] = r0 / spp
        out[i, 1] = r1 / spp
        out[i, 2] = r2 / spp


@numba.njit(**_jit)
def hit_means(spp, radiance, depth, out):
    """Per pixel (``spp`` paths each): the mean radiance of the paths whose first segment hit a
    surface (finite depth), summed in sample order."""
    for p in range(out.shape[0]):
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        for k in range(p * spp, (p + 1) * spp):
            if np.isfinite(depth[k]):
                r0 += radiance[k, 0]
                r1 += radiance[k, 1]
                r2 += radiance[k, 2]
        out[p, 0] = r0 / spp
        out[p, 1] = r1 / spp
        out[p, 2] = r2 / spp


# ----------------------------------------------------------------------------------------------
# film

@numba.njit(**_jit)
def pixel_means(spp, radiance, alpha, albedo, normal, depth, beauty, o_alpha, o_albedo, o_normal, o_depth):
    """Per-pixel means over the samples, summed in sample order."""
    npix = o_alpha.size
    for p in range(npix):
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        a = 0.0
        al0 = 0.0
        al1 = 0.0
        al2 = 0.0
        n0 = 0.0
        n1 = 0.0
        n2 = 0.0
        ds = 0.0
        nh = 0
        for k in range(p * spp, (p + 1) * spp):
            r0 += radiance[k, 0]
            r1 += radiance[k, 1]
            r2 += radiance[k, 2]
            a += alpha[k]
            al0 += albedo[k, 0]
            al1 += albedo[k, 1]
            al2 += albedo[k, 2]
            n0 += normal[k, 0]
            n1 += normal[k, 1]
            n2 += normal[k, 2]
            if np.isfinite(depth[k]):
                ds += depth[k]
                nh += 1
        beauty[p, 0] = r0 / spp
        beauty[p, 1] = r1 / spp
        beauty[p, 2] = r2 / spp
        o_alpha[p] = a / spp
        o_albedo[p, 0] = al0 / spp
        o_albedo[p, 1] = al1 / spp
        o_albedo[p, 2] = al2 / spp
        o_normal[p, 0] = n0 / spp
        o_normal[p, 1] = n1 / spp
        o_normal[p, 2] = n2 / spp
        o_depth[p] = ds / nh if nh > 0 else np.inf
