"""Deterministic, lobe-adapted quadratures of eval_bsdf for the energy tests.

Each lobe is integrated alone (a one-lobe LobeSet) in the variable where it
is smooth, with its own grid, so albedos are accurate to ~1e-5 whatever the
cone: half vectors for reflected highlights (u = sin²θh, concentrated near 0),
the cone angle around the transmitted center for transmitted highlights, and
the cosine map for diffuse lobes. The sum over lobes is the BSDF's albedo
(eval is linear in its lobes). These helpers are written independently of the
kernels' samplers so they also check them.
"""

import numpy as np

from usdsmits.model import layout as L
from usdsmits.model.lobes import LobeSet


def single_lobe(lobes: LobeSet, lobe_id: int) -> LobeSet:
    return LobeSet({lobe_id: lobes.lobes[lobe_id]}, lobes.face_normal, dtype=lobes.dtype)


def _frame(n, t):
    t = t - np.dot(t, n) * n
    t /= np.linalg.norm(t)
    return t, np.cross(n, t)


def _integrate(ls, wo, w, jac):
    f = ls_eval(ls, wo, w)
    return (f * jac[:, None]).sum(0)


def ls_eval(ls, wo, w):
    from usdsmits import eval_bsdf
    return eval_bsdf(ls, np.broadcast_to(wo, w.shape), w).astype(np.float64)


def lobe_albedo(lobes: LobeSet, lobe_id: int, wo, n_a=400, n_b=400):
    """(reflected rgb, transmitted rgb) albedo of one lobe toward ``wo`` (front face)."""
    lobe = lobes.lobes[lobe_id]
    ls = single_lobe(lobes, lobe_id)
    kind = L.SLOT_KIND[lobe_id % L.SLOTS_PER_FACE]
    face = lobes.face_normal[0]
    n = lobe.normal[0] * (1.0 if lobe_id < L.SLOTS_PER_FACE else -1.0)
    t, b = _frame(n, lobe.tangent[0])
    wo = np.asarray(wo, dtype=np.float64)
    va = (np.arange(n_a) + 0.5) / n_a
    vb = (np.arange(n_b) + 0.5) / n_b
    A, B = np.meshgrid(va, vb, indexing="ij")
    A = A.ravel()
    B = B.ravel()
    if kind in (L.KIND_DIFFUSE, L.KIND_TRANSMITTED_DIFFUSE):
        axis = n if kind == L.KIND_DIFFUSE else -n
        ta, tb = _frame(axis, t)
        r = np.sqrt(A)
        phi = 2 * np.pi * B
        z = np.sqrt(1 - A)
        w = (r * np.cos(phi))[:, None] * ta + (r * np.sin(phi))[:, None] * tb + z[:, None] * axis
        jac = np.pi / np.maximum(z, 1e-12) / (n_a * n_b)
    elif kind == L.KIND_HIGHLIGHT:
        p_min = float(min(lobe.p_t[0], lobe.p_b[0]))
        umax = min(1.0, 60.0 / p_min)
        u = umax * A * A
        du = 2 * umax * A / n_a
        phi = 2 * np.pi * B
        ch = np.sqrt(1 - u)
        sh = np.sqrt(u)
        h = (sh * np.cos(phi))[:, None] * t + (sh * np.sin(phi))[:, None] * b + ch[:, None] * n
        hwo = h @ wo
        w = 2 * hwo[:, None] * h - wo
        # dωh = du dφ / (2 cosθh), dωi = 4 |h·wo| dωh
        jac = 4 * np.abs(hwo) * du * (2 * np.pi / n_b) / (2 * ch)
        ok = hwo > 0
        w = w[ok]
        jac = jac[ok]
    else:
        kappa = 0.5 * float(lobe.p_t[0])
        from usdsmits.model.kernels import transmit_center
        mo = float(n @ wo)
        d = np.array(transmit_center(float(lobe.eta[0]) if lobe_id < L.SLOTS_PER_FACE else 1.0 / float(lobe.eta[0]),
                                     n[0], n[1], n[2], wo[0], wo[1], wo[2], mo)[:3])
        if lobe_id >= L.SLOTS_PER_FACE:
            d = np.array(transmit_center(float(lobe.eta[0]), n[0], n[1], n[2], wo[0], wo[1], wo[2], mo)[:3])
        d /= np.linalg.norm(d)
        da, db = _frame(d, t if abs(np.dot(t, d)) < 0.9 else b)
        tmax = min(2.0, 60.0 / kappa)
        s = tmax * A * A  # 1 − cos α
        ds = 2 * tmax * A / n_a
        c = 1 - s
        sn = np.sqrt(np.maximum(0, 1 - c * c))
        phi = 2 * np.pi * B
        w = (sn * np.cos(phi))[:, None] * da + (sn * np.sin(phi))[:, None] * db + c[:, None] * d
        jac = ds * (2 * np.pi / n_b) * np.ones_like(c)
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    f = ls_eval(ls, wo, w) * jac[:, None]
    same = np.sign(w @ face) == np.sign(wo @ face)
    return f[same].sum(0), f[~same].sum(0)


def total_albedo(lobes: LobeSet, wo, **kw):
    """Sum of :func:`lobe_albedo` over the face that ``wo`` sees."""
    face = 0 if np.dot(lobes.face_normal[0], wo) >= 0 else L.SLOTS_PER_FACE
    refl = np.zeros(3)
    trans = np.zeros(3)
    for lobe_id in lobes.lobes:
        if face <= lobe_id < face + L.SLOTS_PER_FACE:
            r, t = lobe_albedo(lobes, lobe_id, wo, **kw)
            refl += r
            trans += t
    return refl, trans
