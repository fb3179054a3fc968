"""Precomputed lobe normalization tables (see :mod:`.precompute`).

``highlight.npz`` holds, over a grid of x = √μ (μ the cosine to the normal)
and log p (p the Gaussian exponent):

- ``norm``: N(μ; p), the symmetric normalization of the highlight lobe:
  G·N(μi)·N(μo) has directional albedo 1 at every view angle;
- ``albedo``: the albedo actually reached with ``norm`` (A, close to 1);
- ``fresnel``: B(μ; p) = ∫(1 − h·wo)⁵·G·N·N·μi dωi, the Schlick blend of the
  normalized lobe, so that a lobe's Fresnel-weighted albedo is C⊥·A + (C∥ − C⊥)·B.

Regenerate with ``python -m usdsmits.model.tables.precompute``.
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np

__all__ = ["HighlightTables", "highlight_tables", "TABLE_PATH"]

TABLE_PATH = os.path.join(os.path.dirname(__file__), "highlight.npz")


class HighlightTables:
    """The loaded tables plus the grid description the kernels need."""

    def __init__(self, data):
        self.x = np.asarray(data["x"], dtype=np.float64)
        self.log_p = np.asarray(data["log_p"], dtype=np.float64)
        self.norm = np.asarray(data["norm"], dtype=np.float64)
        self.albedo = np.asarray(data["albedo"], dtype=np.float64)
        self.fresnel = np.asarray(data["fresnel"], dtype=np.float64)
        self.n_x = self.x.size
        self.n_p = self.log_p.size
        self.log_p_min = float(self.log_p[0])
        self.log_p_step = float(self.log_p[1] - self.log_p[0])

    def grid(self, dtype):
        """(norm, fresnel, log_p_min, log_p_step) in ``dtype`` for the kernels."""
        return (
            np.ascontiguousarray(self.norm, dtype=dtype),
            np.ascontiguousarray(self.fresnel, dtype=dtype),
            np.dtype(dtype).type(self.log_p_min),
            np.dtype(dtype).type(self.log_p_step),
        )


@lru_cache(maxsize=1)
def highlight_tables() -> HighlightTables:
    with np.load(TABLE_PATH) as data:
        return HighlightTables(data)
