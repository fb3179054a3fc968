"""usdview plugin of usdsmits: a "Smits" menu with a material summary command.

Declared to Plug by ``schema/usdviewPlugin/plugInfo.json`` (a ``"Type": "python"``
plugin whose ``Name`` is this module), which ``schema/plugInfo.json`` includes;
so ``PXR_PLUGINPATH_NAME`` and ``PYTHONPATH`` from ``usdsmits env`` are all
usdview needs. usdview imports this module, makes a
:class:`SmitsUsdviewPluginContainer` and calls ``registerPlugins`` then
``configureView``.

Without usdview (usd-core has no ``pxr.Usdviewq``) the module still imports
and the container works against any registry with usdview's
``registerCommandPlugin(name, displayName, callback, description="")``.
"""

from __future__ import annotations

import sys

try:  # usdview is not part of usd-core
    from pxr.Usdviewq.plugin import PluginContainer as _PluginContainerBase

    HAVE_USDVIEW = True
except ImportError:  # pragma: no cover - depends on the USD build
    _PluginContainerBase = object
    HAVE_USDVIEW = False

__all__ = ["SmitsUsdviewPluginContainer", "print_material_summary", "COMMAND_NAME", "MENU_NAME", "HAVE_USDVIEW"]

COMMAND_NAME = "SmitsUsdviewPluginContainer.printMaterialSummary"
MENU_NAME = "Smits"


def _selected_prims(usdviewApi):
    prims = getattr(usdviewApi, "selectedPrims", None)
    if prims is None:
        data_model = getattr(usdviewApi, "dataModel", None)
        selection = getattr(data_model, "selection", None)
        prims = selection.getPrims() if selection is not None else []
    return [p for p in (prims or []) if p]


def print_material_summary(usdviewApi, file=None):
    """Command callback: print the Smits summary of each selected prim's bound material."""
    from usdsmits.usd.summary import material_summary

    out = sys.stdout if file is None else file
    prims = _selected_prims(usdviewApi)
    if not prims:
        print("usdsmits: no prim selected", file=out)
        return
    for prim in prims:
        print(material_summary(prim), file=out)
    status = getattr(usdviewApi, "PrintStatus", None)
    if callable(status):
        status(f"usdsmits: printed the Smits summary of {len(prims)} prim(s) to the console")


class SmitsUsdviewPluginContainer(_PluginContainerBase):
    """usdview plugin container: registers the Smits nodes and the summary command."""

    def registerPlugins(self, plugRegistry, usdviewApi):
        # Schemas come through PXR_PLUGINPATH_NAME; the Sdr nodes need a call in this process.
        from usdsmits.usd.registration import register

        register()
        self._summary = plugRegistry.registerCommandPlugin(
            COMMAND_NAME,
            "Print Smits Material Summary",
            print_material_summary,
            "Print the Smits layers of the selected prims' bound materials, "
            "with their authored inputs and connections, to the console.",
        )

    def configureView(self, plugRegistry, plugUIBuilder):
        menu = plugUIBuilder.findOrCreateMenu(MENU_NAME)
        menu.addItem(self._summary)


if HAVE_USDVIEW:  # pragma: no cover - needs usdview
    from pxr import Tf

    Tf.Type.Define(SmitsUsdviewPluginContainer)
