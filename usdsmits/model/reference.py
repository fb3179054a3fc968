"""Stochastic reference for layered stacks (DESIGN §4): measurement only, never rendering.

What it models
--------------
A random walk of light through the plane-parallel interfaces of a
:class:`~usdsmits.model.layering.Stack`. Every layer is one interface whose
scattering is that layer's own single-layer lobes
(:func:`~usdsmits.model.lobes.lobes_from_params`, float64): the front face
when the walk arrives from above, the back face (normals flipped, η inverted
when not ``thin``) when it arrives from below. All interfaces share the face
normal n of the stack; each layer's lobes keep their own shading normals
(``Layer.normal``, ``Layer.diffuse_normal``, ``Layer.tangent``, defaulting to
the stack's, as in ``Stack.collapse``).

The walk is adjoint: it starts at the view direction ``wo`` on the front side,
samples the top interface with :func:`~usdsmits.model.bsdf.sample_bsdf`
(weight f·|cos|/pdf), and moves up (``wi·n ≥ 0``) or down (``wi·n < 0``)
to the next present interface, arriving there with ``wo = −wi``. Leaving
above the top interface is reflected energy; leaving below the bottom
interface is transmitted energy. Internal bounces are unlimited up to
``max_bounces`` (the remainder is reported as ``truncated``), with Russian
roulette on the throughput after ``rr_depth`` bounces (unbiased).

Presence (DESIGN §4) is sampled per path: each layer is present with
probability equal to its presence (the bottom layer always). Walking down from
the top, absent layers are skipped, a present ``coat`` adds an interface and
lets light through to the layers below, a present ``over`` layer (or the
bottom layer) adds an interface and ends the effective stack, since ``over``
is presence blending of whole materials.

What it does not model
----------------------
No distance between layers (no absorption in a medium, no lateral offset,
no interference), no medium scattering, one shading point only (every input a
scalar / single vector), no spectral effects (RGB weights only). The lobes are
the model's lobes, not a physical microfacet stack: the reference measures how
well the analytic collapse (``Stack.collapse``) reproduces the multiple
scattering of those same lobes, including the light that bounces between two
layers more than once, which the collapse drops by design.

It is for measurement only (accuracy tables, tests): it is slow and noisy and
never used for rendering.

Binned distributions
--------------------
Exit directions are binned on equal-area bins of each hemisphere in the frame
(t, b, n) of the stack (n the face normal, t the stack tangent made
orthogonal, b = n × t): ``bins = (n_cos, n_phi)`` bins uniform in
cos θ ∈ [0, 1] (θ measured from +n for reflected exits and from −n for
transmitted exits; index 0 is the horizon row) times φ ∈ [0, 2π) (measured
from t toward b). Every bin has solid angle 2π/(n_cos·n_phi). Values are
RGB-weighted energy per unit solid angle: the sum of the exit weights in the
bin divided by the number of paths and by the bin solid angle, which is the
bin average of ``eval_bsdf`` (f·|cos θi|) for a single lobe set. The default
(32, 64) gives 2048 bins of 3.1e-3 sr per hemisphere.

Public: :func:`random_walk`, :class:`ReferenceResult`, :class:`BinnedDistribution`,
:func:`analytic_binned`, :func:`peak_direction`, :func:`compare`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model import constants as K
from usdsmits.model import layout as LY
from usdsmits.model.bsdf import albedo, eval_bsdf, sample_bsdf
from usdsmits.model.lobes import LobeSet, as_unit_vectors, lobes_from_params

__all__ = [
    "ReferenceResult",
    "BinnedDistribution",
    "random_walk",
    "analytic_binned",
    "peak_direction",
    "binned_l1",
    "compare",
    "BATCH",
]

#: Paths per batch of the walk (part of the determinism contract: same seed,
#: same ``BATCH``, same result).
BATCH = 1 << 17

_LUM = np.asarray(K.LUMINANCE_REC709, dtype=np.float64)


# --- frames and bins -----------------------------------------------------------

def _frame(normal=None, tangent=None):
    """(t, b, n) rows of the binning frame, float64 (3, 3)."""
    n = as_unit_vectors(normal, "normal", (0.0, 0.0, 1.0))
    t = as_unit_vectors(tangent, "tangent", (1.0, 0.0, 0.0))
    if n.shape[0] != 1 or t.shape[0] != 1:
        raise SmitsError("normal, tangent: the reference works on one shading point ((3,) vectors)")
    n = n[0]
    t = t[0] - np.dot(t[0], n) * n
    if np.linalg.norm(t) < 1e-6:
        alt = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        t = alt - np.dot(alt, n) * n
    t = t / np.linalg.norm(t)
    b = np.cross(n, t)
    return np.stack([t, b, n])


def _check_bins(bins):
    try:
        n_cos, n_phi = (int(x) for x in bins)
    except (TypeError, ValueError):
        raise SmitsError(f"bins: expected (n_cos, n_phi), got {bins!r}") from None
    if n_cos < 1 or n_phi < 1:
        raise SmitsError(f"bins: both counts must be at least 1, got {bins!r}")
    return n_cos, n_phi


def _bin_index(w, frame, n_cos, n_phi):
    """Flat bin index (c·n_phi + φ) and hemisphere (0 reflected, 1 transmitted) of unit directions."""
    lt = w @ frame[0]
    lb = w @ frame[1]
    ln = w @ frame[2]
    side = (ln < 0.0).astype(np.int64)
    c = np.abs(ln)
    ic = np.minimum((c * n_cos).astype(np.int64), n_cos - 1)
    phi = np.arctan2(lb, lt)
    phi = np.where(phi < 0.0, phi + 2.0 * math.pi, phi)
    ip = np.minimum((phi * (n_phi / (2.0 * math.pi))).astype(np.int64), n_phi - 1)
    return ic * n_phi + ip, side


@dataclass
class BinnedDistribution:
    """Energy per unit solid angle on equal-area hemisphere bins (see the module docstring).

    ``reflected`` / ``transmitted``: (n_cos, n_phi, 3) RGB; ``reflected_dir`` /
    ``transmitted_dir``: (n_cos, n_phi, 3) luminance-weighted sums of the
    exit directions per bin (energy · direction, world space), used for
    sub-bin peak directions; ``reflected_se`` / ``transmitted_se``:
    (n_cos, n_phi) standard errors of the luminance per bin (Monte Carlo
    only, zeros for the analytic integration).
    """

    cos_edges: np.ndarray
    phi_edges: np.ndarray
    frame: np.ndarray  # (3, 3) rows t, b, n
    reflected: np.ndarray
    transmitted: np.ndarray
    reflected_dir: np.ndarray
    transmitted_dir: np.ndarray
    reflected_se: np.ndarray | None = None
    transmitted_se: np.ndarray | None = None

    @property
    def bins(self):
        return (self.cos_edges.size - 1, self.phi_edges.size - 1)

    @property
    def solid_angle(self) -> float:
        """Solid angle of every bin (sr)."""
        n_cos, n_phi = self.bins
        return 2.0 * math.pi / (n_cos * n_phi)

    def centers(self, side="reflected") -> np.ndarray:
        """Bin-center directions (n_cos, n_phi, 3), world space."""
        c = 0.5 * (self.cos_edges[:-1] + self.cos_edges[1:])
        p = 0.5 * (self.phi_edges[:-1] + self.phi_edges[1:])
        s = np.sqrt(np.maximum(0.0, 1.0 - c * c))
        sgn = 1.0 if side == "reflected" else -1.0
        local = np.stack(np.broadcast_arrays(s[:, None] * np.cos(p)[None, :], s[:, None] * np.sin(p)[None, :],
                                             sgn * c[:, None] + 0.0 * p[None, :]), axis=-1)
        return local @ self.frame

    def energy(self, side="reflected") -> np.ndarray:
        """RGB energy of one hemisphere (sum of value × solid angle)."""
        h = self.reflected if side == "reflected" else self.transmitted
        return h.sum(axis=(0, 1)) * self.solid_angle


# --- the walk ----------------------------------------------------------------------

@dataclass
class ReferenceResult:
    """Result of :func:`random_walk` (RGB energies are means over paths).

    ``reflected`` / ``transmitted`` (3,) and their standard errors
    ``reflected_se`` / ``transmitted_se`` (3,); ``total_se``: standard
    error of the luminance of reflected + transmitted; ``truncated`` (3,):
    mean throughput of the paths still alive after ``max_bounces`` (energy
    not counted, a bias bound); ``binned``: the exit distributions
    (:class:`BinnedDistribution`); ``peak``: the reflected peak direction
    (:func:`peak_direction`); ``mean_bounces``: interface events per path.
    """

    reflected: np.ndarray
    transmitted: np.ndarray
    reflected_se: np.ndarray
    transmitted_se: np.ndarray
    total_se: float
    truncated: np.ndarray
    binned: BinnedDistribution
    peak: np.ndarray
    paths: int
    seed: int
    wo: np.ndarray
    mean_bounces: float
    layer_events: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def total(self) -> np.ndarray:
        return self.reflected + self.transmitted

    @property
    def cos_edges(self):
        return self.binned.cos_edges

    @property
    def phi_edges(self):
        return self.binned.phi_edges

    @property
    def hist_reflected(self):
        return self.binned.reflected

    @property
    def hist_transmitted(self):
        return self.binned.transmitted


def _scalar(value, name):
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size != 1 and not np.all(a == a[0]):
        raise SmitsError(f"{name}: the reference works on one shading point (got {a.size} values)")
    return float(a[0])


def layer_lobe_sets(stack, normal=None, tangent=None, face_normal=None):
    """The single-layer float64 lobe sets of a stack's layers, bottom to top (the walk's interfaces)."""
    n = as_unit_vectors(normal, "normal", (0.0, 0.0, 1.0))
    t = as_unit_vectors(tangent, "tangent", (1.0, 0.0, 0.0))
    fn = n if face_normal is None else as_unit_vectors(face_normal, "face_normal", None)
    out = []
    for index, layer in enumerate(stack.layers):
        if layer.params.n_points != 1:
            raise SmitsError(f"layers[{index}].params: the reference works on one shading point")
        ln = n if layer.normal is None else as_unit_vectors(layer.normal, f"layers[{index}].normal", None)
        lt = t if layer.tangent is None else as_unit_vectors(layer.tangent, f"layers[{index}].tangent", None)
        dn = ln if layer.diffuse_normal is None else as_unit_vectors(
            layer.diffuse_normal, f"layers[{index}].diffuse_normal", None)
        for v, nm in ((ln, "normal"), (lt, "tangent"), (dn, "diffuse_normal")):
            if v.shape[0] != 1:
                raise SmitsError(f"layers[{index}].{nm}: the reference works on one shading point")
        out.append(lobes_from_params(layer.params, normal=ln, tangent=lt, diffuse_normal=dn,
                                     face_normal=fn, dtype=np.float64))
    return out


def _neighbour_tables(present, modes):
    """Per-path next interface up / down (L = exit above, −1 = exit below) and the entry layer."""
    n, L = present.shape
    active = np.zeros_like(present)
    stop = np.zeros(n, dtype=bool)
    for k in range(L - 1, -1, -1):
        a = present[:, k] & ~stop
        active[:, k] = a
        if modes[k] == "over" or k == 0:
            stop |= a
    up = np.full((n, L), L, dtype=np.int64)
    down = np.full((n, L), -1, dtype=np.int64)
    nxt = np.full(n, L, dtype=np.int64)
    for k in range(L - 1, -1, -1):
        up[:, k] = nxt
        nxt = np.where(active[:, k], k, nxt)
    # the entry interface: the topmost active layer
    entry = (L - 1) - np.argmax(active[:, ::-1], axis=1)
    prev = np.full(n, -1, dtype=np.int64)
    for k in range(L):
        down[:, k] = prev
        prev = np.where(active[:, k], k, prev)
    return up, down, entry


def random_walk(stack, wo, paths: int = 1_000_000, seed: int = 0, normal=None, tangent=None,
                max_bounces: int = 64, bins=(32, 64), russian_roulette: bool = True,
                rr_depth: int = 4, face_normal=None) -> ReferenceResult:
    """Random-walk reference of a stack seen from ``wo`` (see the module docstring).

    Parameters
    ----------
    stack : Stack
        One shading point: scalar params and presence, (3,) normals.
    wo : (3,)
        View direction, on the front side of the face normal.
    paths : number of paths (processed in batches of :data:`BATCH`).
    seed : seeds ``numpy.random.default_rng``; same seed, same result.
    normal, tangent : (3,), optional
        Stack normal (default +z) and tangent (default +x), as in ``Stack.collapse``.
    max_bounces : interface events per path at most (the rest is ``truncated``).
    bins : (n_cos, n_phi) equal-area bins per hemisphere.
    russian_roulette, rr_depth : roulette on max(rgb throughput) after ``rr_depth`` events.
    face_normal : (3,), optional; default ``normal``.
    """
    paths = int(paths)
    if paths < 1:
        raise SmitsError(f"paths: must be at least 1, got {paths}")
    if int(max_bounces) < 1:
        raise SmitsError(f"max_bounces: must be at least 1, got {max_bounces}")
    n_cos, n_phi = _check_bins(bins)
    fn_vec = normal if face_normal is None else face_normal
    frame = _frame(fn_vec, tangent)
    fn = frame[2]
    wo = as_unit_vectors(wo, "wo", None)
    if wo.shape[0] != 1:
        raise SmitsError("wo: the reference takes one view direction (3,)")
    wo = wo[0]
    if np.dot(wo, fn) <= 0.0:
        raise SmitsError("wo: must lie on the front side of the face normal")
    sets = layer_lobe_sets(stack, normal=normal, tangent=tangent, face_normal=fn_vec)
    L = len(sets)
    modes = [layer.mode for layer in stack.layers]
    presence = np.array([1.0] + [_scalar(l.presence, f"layers[{i}].presence")
                                 for i, l in enumerate(stack.layers)][1:])
    rng = np.random.default_rng(seed)
    nb = n_cos * n_phi
    hist = np.zeros((2, nb, 3))
    hist_sq = np.zeros((2, nb))
    hist_dir = np.zeros((2, nb, 3))
    sum_e = np.zeros((2, 3))
    sum_sq = np.zeros((2, 3))
    sum_tot_sq = 0.0
    truncated = np.zeros(3)
    events = 0
    layer_events = np.zeros(L, dtype=np.int64)

    done = 0
    while done < paths:
        n = min(BATCH, paths - done)
        done += n
        present = np.ones((n, L), dtype=bool)
        if L > 1:
            present[:, 1:] = rng.random((n, L - 1)) < presence[1:]
        up_t, down_t, entry = _neighbour_tables(present, modes)
        ids = np.arange(n)
        pos = entry.copy()
        w = np.broadcast_to(wo, (n, 3)).copy()
        thr = np.ones((n, 3))
        contrib = np.zeros((2, n, 3))
        for bounce in range(int(max_bounces)):
            m = ids.size
            if m == 0:
                break
            events += m
            u = rng.random((m, 3))
            wi = np.empty((m, 3))
            weight = np.empty((m, 3))
            for k in range(L):
                sel = np.flatnonzero(pos == k)
                if sel.size == 0:
                    continue
                layer_events[k] += sel.size
                s = sample_bsdf(sets[k], w[sel], u[sel])
                wi[sel] = s.wi
                weight[sel] = s.weight
            thr = thr * weight
            going_up = wi @ fn >= 0.0
            nxt = np.where(going_up, up_t[ids, pos], down_t[ids, pos])
            leaving = (nxt == L) | (nxt == -1)
            if np.any(leaving):
                li = np.flatnonzero(leaving)
                e = thr[li]
                d = wi[li]
                side = (nxt[li] == -1).astype(np.int64)
                contrib[side, ids[li]] = e
                b, _ = _bin_index(d, frame, n_cos, n_phi)
                flat = side * nb + b
                lum = e @ _LUM
                for c in range(3):
                    hist[..., c] += np.bincount(flat, weights=e[:, c], minlength=2 * nb).reshape(2, nb)
                    hist_dir[..., c] += np.bincount(flat, weights=lum * d[:, c], minlength=2 * nb).reshape(2, nb)
                hist_sq += np.bincount(flat, weights=lum * lum, minlength=2 * nb).reshape(2, nb)
            keep = ~leaving & np.any(thr > 0.0, axis=1)
            if russian_roulette and bounce + 1 >= rr_depth:
                q = np.minimum(1.0, thr.max(axis=1))
                roll = rng.random(m)
                survive = roll < q
                keep &= survive
                thr = thr / np.where(survive & (q > 0.0), q, 1.0)[:, None]
            ids = ids[keep]
            pos = nxt[keep]
            w = -wi[keep]
            thr = thr[keep]
        if ids.size:
            truncated += thr.sum(axis=0)
        sum_e += contrib.sum(axis=1)
        sum_sq += (contrib * contrib).sum(axis=1)
        tot = (contrib[0] + contrib[1]) @ _LUM
        sum_tot_sq += float(tot @ tot)

    N = float(paths)
    mean = sum_e / N
    se = np.sqrt(np.maximum(sum_sq / N - mean * mean, 0.0) / max(N - 1.0, 1.0))
    mean_tot = float((mean[0] + mean[1]) @ _LUM)
    total_se = math.sqrt(max(sum_tot_sq / N - mean_tot * mean_tot, 0.0) / max(N - 1.0, 1.0))
    omega = 2.0 * math.pi / nb
    hmean = hist_sq / N
    hvals_lum = (hist @ _LUM) / N
    hse = np.sqrt(np.maximum(hmean - hvals_lum * hvals_lum, 0.0) / max(N - 1.0, 1.0)) / omega
    shape = (n_cos, n_phi)
    binned = BinnedDistribution(
        cos_edges=np.linspace(0.0, 1.0, n_cos + 1),
        phi_edges=np.linspace(0.0, 2.0 * math.pi, n_phi + 1),
        frame=frame,
        reflected=(hist[0] / (N * omega)).reshape(shape + (3,)),
        transmitted=(hist[1] / (N * omega)).reshape(shape + (3,)),
        reflected_dir=(hist_dir[0] / (N * omega)).reshape(shape + (3,)),
        transmitted_dir=(hist_dir[1] / (N * omega)).reshape(shape + (3,)),
        reflected_se=hse[0].reshape(shape),
        transmitted_se=hse[1].reshape(shape),
    )
    return ReferenceResult(
        reflected=mean[0], transmitted=mean[1], reflected_se=se[0], transmitted_se=se[1],
        total_se=total_se, truncated=truncated / N, binned=binned, peak=peak_direction(binned),
        paths=paths, seed=int(seed), wo=wo, mean_bounces=events / N, layer_events=layer_events,
    )


# --- peak direction ----------------------------------------------------------------

def _bin_radius(binned: BinnedDistribution, side="reflected"):
    """Bin centers (B, 3) and the angle (rad) from each center to its farthest corner (B,)."""
    centers = binned.centers(side).reshape(-1, 3)
    c = binned.cos_edges
    p = binned.phi_edges
    sgn = 1.0 if side == "reflected" else -1.0
    radius = np.zeros(centers.shape[0])
    n_cos, n_phi = binned.bins
    for dc in (0, 1):
        for dp in (0, 1):
            cc = c[np.arange(n_cos) + dc][:, None]
            pp = p[np.arange(n_phi) + dp][None, :]
            sc = np.sqrt(np.maximum(0.0, 1.0 - cc * cc))
            local = np.stack(np.broadcast_arrays(sc * np.cos(pp), sc * np.sin(pp), sgn * cc + 0.0 * pp), axis=-1)
            corner = (local @ binned.frame).reshape(-1, 3)
            ang = np.arccos(np.clip(np.sum(corner * centers, axis=1), -1.0, 1.0))
            radius = np.maximum(radius, ang)
    return centers, radius


def peak_direction(binned: BinnedDistribution, side="reflected", fraction=0.5, radius_deg=5.0):
    """Peak direction of one hemisphere's distribution, (3,) unit vector (NaN if empty).

    Start from the mean exit direction of the bin with the highest luminance;
    then take the energy-weighted mean exit direction over the bins whose
    luminance is at least ``fraction`` of that maximum and that come within
    ``radius_deg`` plus the top bin's size of the current peak (center
    distance minus the bin's center-to-corner radius); three passes. The per-bin direction sums resolve
    directions inside a bin, and the bins around the pole, which all touch
    it, are all taken for a peak there. Meaningful for peaked distributions;
    for a broad lobe it is a noisy, loosely defined quantity.
    """
    h = binned.reflected if side == "reflected" else binned.transmitted
    hd = binned.reflected_dir if side == "reflected" else binned.transmitted_dir
    lum = (h @ _LUM).reshape(-1)
    dirs = hd.reshape(-1, 3)
    if lum.size == 0 or not np.any(lum > 0.0):
        return np.full(3, np.nan)
    top = int(np.argmax(lum))
    centers, bin_r = _bin_radius(binned, side)
    peak = dirs[top] / np.linalg.norm(dirs[top]) if np.linalg.norm(dirs[top]) > 0 else centers[top]
    r = math.radians(radius_deg) + bin_r[top]
    for _ in range(3):
        dist = np.arccos(np.clip(centers @ peak, -1.0, 1.0)) - bin_r
        sel = (lum >= fraction * lum[top]) & (dist <= r)
        sel[top] = True
        v = dirs[sel].sum(axis=0)
        if np.linalg.norm(v) == 0.0:
            break
        peak = v / np.linalg.norm(v)
    return peak


# --- analytic integration over the same bins ----------------------------------------

def _sub_directions(frame, cos_edges, phi_edges, rows, cols, side_sign, m_t, m_p=None):
    """Midpoint sub-grid (uniform in θ and φ inside each bin, exact cell solid angles).

    Returns directions (B, m_t·m_p, 3) and cell solid angles (B, m_t·m_p) for bins (rows, cols).
    """
    m_p = m_t if m_p is None else m_p
    c_lo = cos_edges[rows]
    c_hi = cos_edges[rows + 1]
    th_a = np.arccos(np.clip(c_hi, -1.0, 1.0))  # smaller θ
    th_b = np.arccos(np.clip(c_lo, -1.0, 1.0))
    f = np.arange(m_t + 1) / m_t
    th_edges = th_a[:, None] + (th_b - th_a)[:, None] * f[None, :]  # (B, m_t+1)
    th_mid = 0.5 * (th_edges[:, :-1] + th_edges[:, 1:])
    dcos = np.cos(th_edges[:, :-1]) - np.cos(th_edges[:, 1:])  # (B, m_t)
    p0 = phi_edges[cols]
    p1 = phi_edges[cols + 1]
    ph_mid = p0[:, None] + (p1 - p0)[:, None] * ((np.arange(m_p) + 0.5) / m_p)[None, :]
    dphi = (p1 - p0) / m_p
    st = np.sin(th_mid)[:, :, None]
    ct = np.cos(th_mid)[:, :, None]
    cp = np.cos(ph_mid)[:, None, :]
    sp = np.sin(ph_mid)[:, None, :]
    lx = st * cp
    ly = st * sp
    lz = side_sign * np.broadcast_to(ct, lx.shape)
    local = np.stack([lx, ly, lz], axis=-1).reshape(rows.size, m_t * m_p, 3)
    d = local @ frame
    area = (dcos[:, :, None] * dphi[:, None, None]) * np.ones((1, 1, m_p))
    return d, area.reshape(rows.size, m_t * m_p)


def _integrate(lobes, wo, frame, cos_edges, phi_edges, rows, cols, side_sign, m_t, m_p=None, chunk=1 << 20):
    """Per-bin ∫ eval dω (RGB) and ∫ lum(eval)·ω dω over the given bins with an m_t×m_p sub-grid."""
    m_p = m_t if m_p is None else m_p
    out = np.zeros((rows.size, 3))
    out_dir = np.zeros((rows.size, 3))
    cells = m_t * m_p
    per = max(1, chunk // cells)
    for s in range(0, rows.size, per):
        r = rows[s:s + per]
        c = cols[s:s + per]
        d, a = _sub_directions(frame, cos_edges, phi_edges, r, c, side_sign, m_t, m_p)
        flat = d.reshape(-1, 3)
        v = np.asarray(eval_bsdf(lobes, wo, flat), dtype=np.float64).reshape(r.size, cells, 3)
        va = v * a[:, :, None]
        out[s:s + per] = va.sum(axis=1)
        lum = va @ _LUM
        out_dir[s:s + per] = np.einsum("bk,bkj->bj", lum, d)
    return out, out_dir


def _window_edges(lo, hi, coarse, windows, steps):
    edges = [np.linspace(lo, hi, coarse + 1)]
    for (w0, w1), st in zip(windows, steps):
        w0, w1 = max(lo, w0), min(hi, w1)
        if w1 > w0:
            edges.append(np.linspace(w0, w1, max(2, math.ceil((w1 - w0) / st) + 1)))
    e = np.unique(np.concatenate(edges))
    return e[np.concatenate([[True], np.diff(e) > 1e-12])]


def _integrate_hinted(lobes, wo, frame, cos_edges, phi_edges, row, col, side_sign, centers, step, hint, coarse):
    """One bin on a tensor sub-grid that is ``coarse`` everywhere and steps ``step`` (θ and arc)
    within ``hint`` of each lobe center: exact cell solid angles, midpoint directions."""
    t_lo = math.acos(min(1.0, cos_edges[row + 1]))
    t_hi = math.acos(min(1.0, cos_edges[row]))
    p_lo, p_hi = float(phi_edges[col]), float(phi_edges[col + 1])
    t_win, t_steps, p_win, p_steps = [], [], [], []
    for c in centers:
        lz = side_sign * float(c @ frame[2])
        if lz <= -1e-9:
            continue
        tc = math.acos(min(1.0, max(-1.0, lz)))
        pc = math.atan2(float(c @ frame[1]), float(c @ frame[0])) % (2.0 * math.pi)
        t_win.append((tc - hint, tc + hint))
        t_steps.append(step)
        arc = step / max(math.sin(min(t_hi, tc + hint)), 1e-6)
        if tc <= hint:
            p_win.append((p_lo, p_hi))
            p_steps.append(arc)
        else:
            half = math.asin(min(1.0, math.sin(hint) / math.sin(tc)))
            for shift in (-2.0 * math.pi, 0.0, 2.0 * math.pi):
                p_win.append((pc + shift - half, pc + shift + half))
                p_steps.append(arc)
    th = _window_edges(t_lo, t_hi, coarse, t_win, t_steps)
    ph = _window_edges(p_lo, p_hi, coarse, p_win, p_steps)
    tm = 0.5 * (th[:-1] + th[1:])
    pm = 0.5 * (ph[:-1] + ph[1:])
    area = (np.cos(th[:-1]) - np.cos(th[1:]))[:, None] * np.diff(ph)[None, :]
    st = np.sin(tm)[:, None]
    local = np.stack(np.broadcast_arrays(st * np.cos(pm)[None, :], st * np.sin(pm)[None, :],
                                         side_sign * np.cos(tm)[:, None]), axis=-1).reshape(-1, 3)
    d = local @ frame
    v = np.asarray(eval_bsdf(lobes, wo, d), dtype=np.float64) * area.reshape(-1, 1)
    return v.sum(axis=0), (v @ _LUM) @ d


def _lobe_centers(lobes: LobeSet, wo):
    """Directions where the highlight lobes of the face seen from ``wo`` peak (mirror / transmitted centers)."""
    fn = lobes.face_normal[0]
    front = np.dot(wo, fn) >= 0.0
    sgn = 1.0 if front else -1.0
    base = 0 if front else LY.SLOTS_PER_FACE
    centers = []
    for lid, lobe in lobes.lobes.items():
        if not base <= lid < base + LY.SLOTS_PER_FACE:
            continue
        kind = LY.SLOT_KIND[lid % LY.SLOTS_PER_FACE]
        n = sgn * np.asarray(lobe.normal, dtype=np.float64).reshape(-1, 3)[0]
        mo = float(np.dot(n, wo))
        if kind == LY.KIND_HIGHLIGHT:
            centers.append(2.0 * mo * n - wo)
        elif kind == LY.KIND_TRANSMITTED_HIGHLIGHT:
            eta = float(np.asarray(lobe.eta, dtype=np.float64).reshape(-1)[0])
            if eta == 1.0:
                centers.append(-wo)
                continue
            inv = 1.0 / eta
            sin2t = (1.0 - mo * mo) * inv * inv
            if sin2t >= 1.0:
                centers.append(2.0 * mo * n - wo)
            else:
                k = mo * inv - math.sqrt(1.0 - sin2t)
                centers.append(-wo * inv + k * n)
    out = []
    for c in centers:
        ln = np.linalg.norm(c)
        if ln > 0:
            out.append(c / ln)
    return out


def analytic_binned(lobes: LobeSet, wo, bins=(32, 64), normal=None, tangent=None, base=8, fine=32,
                    finest=64, step_deg=0.03, hint_deg=3.0, tol=1e-4) -> BinnedDistribution:
    """Integrate a lobe set's :func:`eval_bsdf` over the bins of :func:`random_walk`.

    Every bin gets a ``base``×``base`` midpoint sub-grid (uniform in θ and φ
    inside the bin, exact cell solid angles). Adaptive refinement: bins where
    the ``base`` and ``base/2`` estimates differ by more than ``tol`` of the
    total energy get ``fine``×``fine``, and those that still change by more
    than ``tol`` ``finest``×``finest``. The bins that contain, or have a
    sub-cell within ``hint_deg`` of, a highlight lobe's center (mirror or
    transmitted direction of each lobe) get a tensor grid that is ``fine``
    everywhere and steps ``step_deg`` (θ and arc length) within ``hint_deg``
    of the center: 0.03° resolves the narrowest (0.5°) reflection cone, whose
    wi-space σ is ≈0.23°, to about 0.1% of its energy.

    ``normal`` / ``tangent`` define the bin frame (default: the lobe set's
    face normal and +x), as in :func:`random_walk`.
    """
    if not isinstance(lobes, LobeSet):
        raise SmitsError(f"lobes: expected a LobeSet, got {type(lobes).__name__}")
    if lobes.n_points != 1:
        raise SmitsError("lobes: the reference works on one shading point")
    n_cos, n_phi = _check_bins(bins)
    frame = _frame(lobes.face_normal[0] if normal is None else normal, tangent)
    wo = as_unit_vectors(wo, "wo", None)[0]
    cos_edges = np.linspace(0.0, 1.0, n_cos + 1)
    phi_edges = np.linspace(0.0, 2.0 * math.pi, n_phi + 1)
    rows, cols = np.meshgrid(np.arange(n_cos), np.arange(n_phi), indexing="ij")
    rows = rows.reshape(-1)
    cols = cols.reshape(-1)
    centers = _lobe_centers(lobes, wo)
    cos_hint = math.cos(math.radians(hint_deg))
    results = []
    for side_sign in (1.0, -1.0):
        v, vd = _integrate(lobes, wo, frame, cos_edges, phi_edges, rows, cols, side_sign, base)
        coarse, _ = _integrate(lobes, wo, frame, cos_edges, phi_edges, rows, cols, side_sign, max(1, base // 2))
        results.append([v, vd, coarse])
    total = sum(float((r[0] @ _LUM).sum()) for r in results) + 1e-30
    for si, side_sign in enumerate((1.0, -1.0)):
        v, vd, coarse = results[si]
        err = np.abs((v - coarse) @ _LUM)
        to_fine = err > tol * total
        # lobe-center hints
        hint = np.zeros(rows.size, dtype=bool)
        if centers:
            d, _ = _sub_directions(frame, cos_edges, phi_edges, rows, cols, side_sign, base)
            for c in centers:
                if (c @ frame[2]) * side_sign < 0.0:
                    continue
                hint |= np.any(d @ c >= cos_hint, axis=1)
                b, s = _bin_index(c[None, :], frame, n_cos, n_phi)
                hint[b[0]] = True
        idx = np.flatnonzero(to_fine & ~hint)
        if idx.size:
            vf, vdf = _integrate(lobes, wo, frame, cos_edges, phi_edges, rows[idx], cols[idx], side_sign, fine)
            again = np.abs((vf - v[idx]) @ _LUM) > tol * total
            v[idx] = vf
            vd[idx] = vdf
            idx = idx[again]
            if idx.size:
                vf, vdf = _integrate(lobes, wo, frame, cos_edges, phi_edges, rows[idx], cols[idx], side_sign,
                                     finest)
                v[idx] = vf
                vd[idx] = vdf
        step = math.radians(step_deg)
        hint_rad = math.radians(hint_deg)
        for b in np.flatnonzero(hint):
            v[b], vd[b] = _integrate_hinted(lobes, wo, frame, cos_edges, phi_edges, int(rows[b]), int(cols[b]),
                                            side_sign, centers, step, hint_rad, fine)
        results[si] = [v, vd]
    omega = 2.0 * math.pi / (n_cos * n_phi)
    shape = (n_cos, n_phi, 3)
    return BinnedDistribution(
        cos_edges=cos_edges, phi_edges=phi_edges, frame=frame,
        reflected=(results[0][0] / omega).reshape(shape), transmitted=(results[1][0] / omega).reshape(shape),
        reflected_dir=(results[0][1] / omega).reshape(shape), transmitted_dir=(results[1][1] / omega).reshape(shape),
        reflected_se=np.zeros(shape[:2]), transmitted_se=np.zeros(shape[:2]),
    )


# --- comparison ------------------------------------------------------------------------

def binned_l1(reference: BinnedDistribution, analytic: BinnedDistribution):
    """Relative L1 difference of the luminance over both hemispheres, and its Monte Carlo floor.

    ``l1 = Σ|ref − ana|·Ω / Σ ana·Ω``. ``noise`` is the value expected from
    the reference's noise alone when the two agree (Σ √(2/π)·σ_b·Ω / Σ ana·Ω,
    an upper estimate of the noise floor: the mean absolute value of a normal
    variable is √(2/π)·σ).
    """
    if reference.bins != analytic.bins:
        raise SmitsError(f"bins differ: {reference.bins} vs {analytic.bins}")
    ref = np.concatenate([(reference.reflected @ _LUM).ravel(), (reference.transmitted @ _LUM).ravel()])
    ana = np.concatenate([(analytic.reflected @ _LUM).ravel(), (analytic.transmitted @ _LUM).ravel()])
    denom = float(ana.sum()) + 1e-30
    l1 = float(np.abs(ref - ana).sum()) / denom
    noise = 0.0
    if reference.reflected_se is not None:
        se = np.concatenate([reference.reflected_se.ravel(), reference.transmitted_se.ravel()])
        noise = float(math.sqrt(2.0 / math.pi) * se.sum()) / denom
    return l1, noise


def _angle_deg(a, b):
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return float("nan")
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def compare(stack, wo, paths: int = 1_000_000, seed: int = 0, normal=None, tangent=None, bins=(32, 64),
            analytic: LobeSet | None = None, albedo_samples: int = 1 << 16, reference: ReferenceResult | None = None,
            **walk_options) -> dict:
    """Measure an analytic lobe set against the random-walk reference of ``stack`` at ``wo``.

    ``analytic`` defaults to ``stack.collapse(normal=normal, tangent=tangent,
    dtype=float64)``; a precomputed ``reference`` may be passed to reuse a walk.
    Energies are luminances; the analytic energies come from
    :func:`~usdsmits.model.bsdf.albedo` with ``albedo_samples`` samples.

    Returns a dict: ``reflected``, ``transmitted``, ``total`` (reference,
    luminance), ``reflected_analytic``, ``transmitted_analytic``,
    ``total_analytic``, ``energy_error`` ((analytic − reference)/reference of
    the total), ``reflected_error``, ``transmitted_error`` (relative to the
    reference total, so a near-zero side does not blow up), ``sigma``
    (reference standard error of the total, relative), ``peak_reference``,
    ``peak_analytic`` (reflected peak directions), ``peak_error_deg``,
    ``l1`` (binned relative L1 of the luminance over both hemispheres),
    ``l1_noise`` (its expected Monte Carlo floor), and the objects
    ``reference_result``, ``analytic_binned``.
    """
    wo_v = as_unit_vectors(wo, "wo", None)[0]
    if analytic is None:
        analytic = stack.collapse(normal=normal, tangent=tangent, dtype=np.float64)
    if analytic.dtype != np.float64:
        analytic = analytic.astype(np.float64)
    if reference is None:
        reference = random_walk(stack, wo_v, paths=paths, seed=seed, normal=normal, tangent=tangent,
                                bins=bins, **walk_options)
    ana_b = analytic_binned(analytic, wo_v, bins=reference.binned.bins, normal=normal, tangent=tangent)
    r_a, t_a = albedo(analytic, wo_v, samples=int(albedo_samples), seed=seed)
    r_a = float(np.asarray(r_a[0]) @ _LUM)
    t_a = float(np.asarray(t_a[0]) @ _LUM)
    r = float(reference.reflected @ _LUM)
    t = float(reference.transmitted @ _LUM)
    tot = r + t
    denom = tot if tot > 0 else 1e-30
    l1, noise = binned_l1(reference.binned, ana_b)
    peak_a = peak_direction(ana_b)
    return {
        "reflected": r,
        "transmitted": t,
        "total": tot,
        "reflected_analytic": r_a,
        "transmitted_analytic": t_a,
        "total_analytic": r_a + t_a,
        "energy_error": (r_a + t_a - tot) / denom,
        "reflected_error": (r_a - r) / denom,
        "transmitted_error": (t_a - t) / denom,
        "sigma": reference.total_se / denom,
        "peak_reference": reference.peak,
        "peak_analytic": peak_a,
        "peak_error_deg": _angle_deg(reference.peak, peak_a),
        "l1": l1,
        "l1_noise": noise,
        "reference_result": reference,
        "analytic_binned": ana_b,
    }
