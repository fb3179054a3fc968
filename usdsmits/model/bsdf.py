"""Public evaluator: eval, pdf, sample and directional albedo of a lobe set.

Directions point away from the surface: ``wo`` toward the viewer, ``wi``
toward the light, world-space unit vectors (N, 3) (or (3,), broadcast). A
lobe set of one point broadcasts against N directions; N points pair with N
directions. Results are in the lobe set's dtype (float32 by default).

- :func:`eval_bsdf`: BSDF × |cos θi| toward ``wi``, RGB, (N, 3); zero where
  the configuration is impossible.
- :func:`pdf_bsdf`: solid-angle density of :func:`sample_bsdf`, (N,).
- :func:`sample_bsdf`: :class:`BsdfSample` (wi, weight = f·|cos|/pdf, pdf, lobe id).
- :func:`albedo`: (reflected, transmitted) directional albedo, each (N, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdsmits.errors import SmitsError
from usdsmits.model import kernels
from usdsmits.model.lobes import LobeSet

__all__ = ["BsdfSample", "eval_bsdf", "pdf_bsdf", "sample_bsdf", "eval_pdf_bsdf", "albedo"]


@dataclass
class BsdfSample:
    """Result of :func:`sample_bsdf`. ``lobe`` is ``10·face + slot`` (see ``LOBE_NAMES``), −1 if none."""

    wi: np.ndarray
    weight: np.ndarray
    pdf: np.ndarray
    lobe: np.ndarray


def _directions(v, name, dtype, n=None):
    a = np.asarray(v)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise SmitsError(f"{name}: expected (N, 3) directions, got shape {np.shape(v)}")
    if n is None:
        n = a.shape[0]
    if a.shape[0] not in (1, n):
        raise SmitsError(f"{name}: {a.shape[0]} directions do not match {n}")
    a = np.ascontiguousarray(a, dtype=dtype)
    x, y, z = (np.empty(n, dtype=dtype) for _ in range(3))
    kernels.split_xyz(a, x, y, z)
    return [x, y, z]


def _rows(x, y, z):
    out = np.empty((x.size, 3), dtype=x.dtype)
    kernels.join_xyz(x, y, z, out)
    return out


def _check_lobes(lobes):
    if not isinstance(lobes, LobeSet):
        raise SmitsError(f"lobes: expected a LobeSet, got {type(lobes).__name__}")


def _count(lobes, *arrays):
    n = max([np.atleast_2d(np.asarray(a)).shape[0] for a in arrays] + [lobes.n_points])
    if lobes.n_points not in (1, n):
        raise SmitsError(f"lobes: a lobe set of {lobes.n_points} points does not pair with {n} directions")
    return n


def _expanded(lobes, n):
    """Kernel arguments with per-point fields expanded when only the directions vary."""
    return lobes.kernel_args()


def eval_pdf_bsdf(lobes: LobeSet, wo, wi, want_pdf=True):
    """BSDF × |cos θi| (N, 3) and pdf (N,) together (one pass over the lobes)."""
    _check_lobes(lobes)
    n = _count(lobes, wo, wi)
    dt = lobes.dtype
    wox, woy, woz = _directions(wo, "wo", dt, n)
    wix, wiy, wiz = _directions(wi, "wi", dt, n)
    out = np.empty((4, n), dtype=dt)
    kernels.eval_pdf_chunked(*_expanded(lobes, n), wox, woy, woz, wix, wiy, wiz,
                             out[0], out[1], out[2], out[3], want_pdf)
    return _rows(out[0], out[1], out[2]), out[3]


def eval_bsdf(lobes: LobeSet, wo, wi) -> np.ndarray:
    """BSDF × |cos θi| toward ``wi`` (units 1/sr), RGB (N, 3)."""
    return eval_pdf_bsdf(lobes, wo, wi, want_pdf=False)[0]


def pdf_bsdf(lobes: LobeSet, wo, wi) -> np.ndarray:
    """Solid-angle density (N,) of :func:`sample_bsdf` at ``wi``."""
    return eval_pdf_bsdf(lobes, wo, wi, want_pdf=True)[1]


def sample_bsdf(lobes: LobeSet, wo, u) -> BsdfSample:
    """Sample ``wi`` with density :func:`pdf_bsdf`; ``u`` is (N, 3) uniform in [0, 1)."""
    _check_lobes(lobes)
    n = _count(lobes, wo, u)
    dt = lobes.dtype
    wox, woy, woz = _directions(wo, "wo", dt, n)
    u = np.asarray(u)
    if u.ndim != 2 or u.shape[1] != 3:
        raise SmitsError(f"u: expected (N, 3) uniform numbers, got shape {u.shape}")
    u0, u1, u2 = _directions(u, "u", dt, n)
    wi = np.empty((3, n), dtype=dt)
    weight = np.empty((3, n), dtype=dt)
    pdf = np.empty(n, dtype=dt)
    lobe = np.empty(n, dtype=np.int32)
    kernels.sample_points(*_expanded(lobes, n), wox, woy, woz, u0, u1, u2,
                          wi[0], wi[1], wi[2], weight[0], weight[1], weight[2], pdf, lobe)
    return BsdfSample(wi=_rows(wi[0], wi[1], wi[2]), weight=_rows(weight[0], weight[1], weight[2]), pdf=pdf,
                      lobe=lobe)


def albedo(lobes: LobeSet, wo, samples: int = 4096, seed: int = 0):
    """Directional albedo toward ``wo``: (reflected (N, 3), transmitted (N, 3)).

    Importance-sampled with :func:`sample_bsdf` along a Kronecker (R3)
    low-discrepancy sequence, rotated per point from ``seed`` (deterministic).
    Reflected means ``wi`` on the same side of the face normal as ``wo``.
    """
    _check_lobes(lobes)
    if int(samples) < 1:
        raise SmitsError(f"samples: must be at least 1, got {samples}")
    n = _count(lobes, wo)
    dt = lobes.dtype
    wox, woy, woz = _directions(wo, "wo", dt, n)
    shifts = np.random.default_rng(seed).random((n, 3)).astype(dt)
    refl = np.empty((n, 3), dtype=dt)
    trans = np.empty((n, 3), dtype=dt)
    kernels.albedo_points(*_expanded(lobes, n), wox, woy, woz, int(samples), shifts, refl, trans)
    return refl, trans
