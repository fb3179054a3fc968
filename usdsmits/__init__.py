"""usdsmits: the Smits layered reflection model for USD pipelines.

Public API (DESIGN §3): :class:`SmitsParams`, :func:`lobes_from_params`,
:func:`eval_bsdf`, :func:`pdf_bsdf`, :func:`sample_bsdf`, :func:`albedo`,
:class:`LobeSet`, :class:`BsdfSample`, :class:`SmitsError`; layering (DESIGN §4):
:class:`Layer`, :class:`Stack` (``stack.collapse()``).
"""

from usdsmits.errors import SmitsError
from usdsmits.model.bsdf import BsdfSample, albedo, eval_bsdf, eval_pdf_bsdf, pdf_bsdf, sample_bsdf
from usdsmits.model.layering import Layer, Stack
from usdsmits.model.layout import LOBE_NAMES
from usdsmits.model.lobes import LobeSet, lobes_from_params
from usdsmits.model.params import SmitsParams

__version__ = "0.1.0"

# The USD plugin (codeless API schemas) and the Sdr nodes, once, before any stage is opened.
from usdsmits.usd.registration import register as _register_usd_plugin  # noqa: E402

_register_usd_plugin()

__all__ = [
    "SmitsError",
    "SmitsParams",
    "LobeSet",
    "BsdfSample",
    "LOBE_NAMES",
    "Layer",
    "Stack",
    "lobes_from_params",
    "eval_bsdf",
    "pdf_bsdf",
    "eval_pdf_bsdf",
    "sample_bsdf",
    "albedo",
    "__version__",
]
