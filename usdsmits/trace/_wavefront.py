"""numba kernels of the integrator's wavefront loop (see :mod:`usdsmits.trace.integrator`).

Every kernel is ``nogil`` and works point by point (no reductions across points, no fastmath), so
a path's numbers do not depend on the batch it is traced in or on the thread that traces it.  The
per-segment passes of the integrator -- camera rays, surface interpolation, escaped-ray emission,
light sampling and the MIS weights of next-event estimation, shadow-ray set-up, Russian roulette,
spawning the next segment's rays and the per-pixel means -- are one kernel each; the Python code
between them only passes arrays.

Lights the kernels sample and evaluate themselves (:func:`encode_lights`): constant domes, distant
lights (delta and cone) and point lights.  Other lights (textured domes, area lights) go through the
vectorized methods of :mod:`usdsmits.trace.lights` instead; both give the same numbers.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = dict(cache=True, nogil=True, error_model="numpy")

_U1 = 1.0 - 2.0 ** -24          # largest float32 below 1
_GOLD = np.uint64(0x9E3779B97F4A7C15)
_INV_4PI = 1.0 / (4.0 * math.pi)

# light kinds of the encoded table
L_DOME = 0              # constant dome: emission
L_DISTANT_DELTA = 1     # emission, direction
L_DISTANT_CONE = 2      # emission, direction, cos_max
L_POINT = 3             # emission, position
LIGHT_PARAMS = 8

# MIS strategies
S_MIS = 0
S_NEE = 1
S_BSDF = 2
STRATEGY_CODE = {"mis": S_MIS, "nee": S_NEE, "bsdf": S_BSDF}


def encode_lights(lights):
    """(kinds int64 (n,), params float64 (n, 8)) of ``lights`` when the kernels handle all of them,
    else None."""
    from usdsmits.trace.lights import DistantLight, DomeLight, PointLight

    kinds = np.zeros(len(lights), np.int64)
    par = np.zeros((len(lights), LIGHT_PARAMS), np.float64)
    for k, lt in enumerate(lights):
        par[k, :3] = lt.emission
        if type(lt) is DomeLight and lt.texture is None:
            kinds[k] = L_DOME
        elif type(lt) is DistantLight:
            kinds[k] = L_DISTANT_DELTA if lt.is_delta else L_DISTANT_CONE
            par[k, 3:6] = lt.direction
            par[k, 6] = lt.cos_max
        elif type(lt) is PointLight:
            kinds[k] = L_POINT
            par[k, 3:6] = lt.position
        else:
            return None
    return kinds, par


# ----------------------------------------------------------------------------------------------
# random numbers: a counter-based hash of (seed, path, dimension)

@numba.njit(**_jit)
def mix64(x):
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(**_jit)
def rand(key, pid, dim):
    """The uniform of path ``pid``, dimension ``dim`` (what ``integrator._uniform`` gives)."""
    base = mix64(pid ^ key)
    x = mix64(base + np.uint64(dim) * _GOLD)
    v = np.float64(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    return min(v, _U1)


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
# lights

@numba.njit(**_jit)
def _frame(nx, ny, nz):
    """Orthonormal (t, b) around a unit vector (Duff et al. 2017), as ``lights._frame``."""
    sign = 1.0 if nz >= 0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@numba.njit(**_jit)
def _cone_pdf(cos_max):
    return 1.0 / (2 * math.pi * max(1.0 - cos_max, 1e-300))


@numba.njit(**_jit)
def sample_light(kind, par, k, px, py, pz, u0, u1):
    """(wi xyz, radiance rgb, distance, pdf, delta) of a sample of light ``k`` (row of ``par``)."""
    inf = np.inf
    er = par[k, 0]
    eg = par[k, 1]
    eb = par[k, 2]
    if kind == L_DOME:
        z = 1 - 2 * u0
        r = math.sqrt(max(0.0, 1 - z * z))
        phi = 2 * math.pi * u1
        return r * math.cos(phi), r * math.sin(phi), z, er, eg, eb, inf, _INV_4PI, False
    if kind == L_DISTANT_DELTA:
        return par[k, 3], par[k, 4], par[k, 5], er, eg, eb, inf, inf, True
    if kind == L_DISTANT_CONE:
        ax = par[k, 3]
        ay = par[k, 4]
        az = par[k, 5]
        cos_max = par[k, 6]
        cos_t = 1.0 - u0 * (1.0 - cos_max)
        sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
        phi = 2 * math.pi * u1
        tx, ty, tz, bx, by, bz = _frame(ax, ay, az)
        c = sin_t * math.cos(phi)
        s = sin_t * math.sin(phi)
        return (tx * c + bx * s + ax * cos_t, ty * c + by * s + ay * cos_t, tz * c + bz * s + az * cos_t,
                er, eg, eb, inf, _cone_pdf(cos_max), False)
    # point
    dx = par[k, 3] - px
    dy = par[k, 4] - py
    dz = par[k, 5] - pz
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist > 0:
        inv = 1.0 / (dist * dist)
        return dx / dist, dy / dist, dz / dist, er * inv, eg * inv, eb * inv, dist, inf, True
    return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, dist, inf, True


@numba.njit(**_jit)
def light_radiance_pdf(kind, par, k, dx, dy, dz):
    """Radiance seen along ``d`` by an escaped ray and the solid-angle pdf of sampling ``d``."""
    if kind == L_DOME:
        return par[k, 0], par[k, 1], par[k, 2], _INV_4PI
    if kind == L_DISTANT_CONE:
        ln = math.sqrt(dx * dx + dy * dy + dz * dz)
        inside = False
        if ln > 0:
            inside = (dx / ln) * par[k, 3] + (dy / ln) * par[k, 4] + (dz / ln) * par[k, 5] >= par[k, 6]
        if inside:
            return par[k, 0], par[k, 1], par[k, 2], _cone_pdf(par[k, 6])
        return 0.0, 0.0, 0.0, 0.0
    return 0.0, 0.0, 0.0, 0.0


@numba.njit(**_jit)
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
def escaped_emission(tri, on_light, slot, d, beta, pdf_prev, kinds, par, n_sampled, strategy, radiance):
    """Add the emission of the (encoded) infinite lights seen by the escaped rays."""
    for i in range(tri.size):
        if tri[i] >= 0 or on_light[i]:
            continue
        dx = np.float64(d[i, 0])
        dy = np.float64(d[i, 1])
        dz = np.float64(d[i, 2])
        s = slot[i]
        for k in range(kinds.size):
            lr, lg, lb, lpdf = light_radiance_pdf(kinds[k], par, k, dx, dy, dz)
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
def group_setup(key, dim_light, dim_bsdf, act, slot, pid, pos, kinds, par, sample, ids, ub, wi, le, dist, lpdf,
                delta, wi32):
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
        wx, wy, wz, lr, lg, lb, ds, pdf, dl = sample_light(kinds[k], par, k, pos[i, 0], pos[i, 1], pos[i, 2],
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
