"""Register the usdSmits USD plugin and the Smits shader definitions (DESIGN §5).

:func:`register` is what ``import usdsmits`` calls. It is idempotent and
thread-safe:

1. Plug: registers the plugin directory (``plugInfo.json``: the codeless API
   schemas ``SmitsConversionAPI`` / ``SmitsStandinAPI`` and the usdview plugin)
   unless a plugin named ``usdSmits`` is already known, for example because
   ``PXR_PLUGINPATH_NAME`` points at it. USD builds a stage's prim definitions
   when the stage composes, so a stage opened *before* the plugin was registered
   keeps prims without the schema definitions: import usdsmits (or set
   ``PXR_PLUGINPATH_NAME``, see :func:`env_lines`) before opening stages. When
   ``register()`` has to register the plugin and finds a stage already open, it
   emits a :class:`UserWarning` saying so.
2. Sdr: adds the ``SmitsSurface`` and ``SmitsLayer`` definitions of
   ``shaderDefs.usda`` through ``UsdShade.ShaderDefUtils.GetDiscoveryResults``
   and ``Sdr.Registry().AddDiscoveryResult`` unless Sdr already knows the
   identifier (Sdr discovery plugins cannot be declared from ``plugInfo.json``
   for Python code, so every process that wants the nodes calls this).

``pxr`` is imported inside the functions only, so importing this module is cheap.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import shlex
import threading
import warnings
from pathlib import Path

__all__ = [
    "register",
    "plugin_dir",
    "env_lines",
    "RegistrationResult",
    "PLUGIN_NAME",
    "SHADER_IDS",
    "SOURCE_TYPE",
    "API_SCHEMAS",
]

PLUGIN_NAME = "usdSmits"
SHADER_IDS = ("SmitsSurface", "SmitsLayer")
SOURCE_TYPE = "smits"
API_SCHEMAS = ("SmitsConversionAPI", "SmitsStandinAPI")

_lock = threading.RLock()
_plugins_done = False
_shaders_done = False


@dataclasses.dataclass(frozen=True)
class RegistrationResult:
    """What one :func:`register` call added (empty when everything was there)."""

    plugins: tuple[str, ...] = ()
    shader_nodes: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.plugins or self.shader_nodes)


def _package_dir() -> Path:
    return Path(__file__).resolve().parent.parent


def plugin_dir() -> str:
    """Directory of the usdSmits USD plugin (the one holding ``plugInfo.json``).

    Installed, it is the ``usdsmits/schema`` package directory; in a source
    checkout (``PYTHONPATH=<repo>``) it is ``<repo>/schema``.
    """
    pkg = _package_dir()
    for candidate in (pkg / "schema", pkg.parent / "schema"):
        if (candidate / "plugInfo.json").is_file():
            return str(candidate)
    # Editable installs may map usdsmits.schema somewhere else.
    try:
        spec = importlib.util.find_spec("usdsmits.schema")
    except (ImportError, ValueError):
        spec = None
    if spec is not None:
        for location in spec.submodule_search_locations or ():
            if (Path(location) / "plugInfo.json").is_file():
                return str(Path(location).resolve())
    raise FileNotFoundError(
        f"usdsmits: the USD plugin directory (plugInfo.json) was not found next to {pkg}; "
        "reinstall usdsmits"
    )


def _python_root() -> str:
    """Directory that contains the ``usdsmits`` package (for PYTHONPATH)."""
    return str(_package_dir().parent)


def env_lines() -> list[str]:
    """Shell lines that give other ``pxr`` processes the usdSmits plugin.

    ``PXR_PLUGINPATH_NAME`` brings the API schemas and the usdview plugin;
    ``PYTHONPATH`` lets usdview import the plugin's Python module.
    """
    plug = shlex.quote(plugin_dir())
    py = shlex.quote(_python_root())
    return [
        f"export PXR_PLUGINPATH_NAME={plug}${{PXR_PLUGINPATH_NAME:+:$PXR_PLUGINPATH_NAME}}",
        f"export PYTHONPATH={py}${{PYTHONPATH:+:$PYTHONPATH}}",
    ]


def _plugin_resource_dirs() -> list[str]:
    from pxr import Plug

    dirs = []
    for plugin in Plug.Registry().GetAllPlugins():
        path = plugin.resourcePath or plugin.path
        if path:
            dirs.append(os.path.normpath(path) + os.sep)
    return dirs


def _open_stage_hint() -> str | None:
    """Identifier of a layer showing that a stage is open, or None.

    Every ``Usd.Stage`` has an anonymous session layer tagged
    ``<root stem>-session.usda``. Stages that USD opens on plugin resources
    (Sdr parsing ``shaderDefs.usda``) do not count.
    """
    from pxr import Sdf

    layers = list(Sdf.Layer.GetLoadedLayers())
    sessions = [layer for layer in layers if layer.anonymous and layer.identifier.endswith("-session.usda")]
    if not sessions:
        return None
    resource_dirs = _plugin_resource_dirs()
    plugin_stems = set()
    for layer in layers:
        if layer.anonymous or not layer.realPath:
            continue
        real = os.path.normpath(layer.realPath)
        if any(real.startswith(d) for d in resource_dirs):
            plugin_stems.add(Path(real).stem)
    for layer in sessions:
        tag = layer.identifier.rsplit(":", 1)[-1][: -len("-session.usda")]
        if tag not in plugin_stems:
            return layer.identifier
    return None


def _register_plugins() -> tuple[str, ...]:
    global _plugins_done
    if _plugins_done:
        return ()
    from pxr import Plug, Usd

    registry = Plug.Registry()
    existing = registry.GetPluginWithName(PLUGIN_NAME)
    directory = plugin_dir() if existing is None else existing.path
    added: tuple[str, ...] = ()
    if existing is not None:
        try:
            ours = plugin_dir()
        except FileNotFoundError:
            ours = existing.path
        if os.path.realpath(existing.path) != os.path.realpath(ours):
            warnings.warn(
                f"usdsmits: a USD plugin named {PLUGIN_NAME!r} is already registered from "
                f"{existing.path}; using it instead of {ours} (check PXR_PLUGINPATH_NAME)",
                UserWarning,
                stacklevel=3,
            )
    else:
        open_stage = _open_stage_hint()
        plugins = registry.RegisterPlugins(directory)
        added = tuple(p.name for p in plugins)
        if open_stage is not None:
            warnings.warn(
                "usdsmits: the usdSmits USD plugin was registered after a stage had been opened "
                f"({open_stage}); prims composed before now do not see {' / '.join(API_SCHEMAS)}. "
                "Import usdsmits before opening stages, or set PXR_PLUGINPATH_NAME (`usdsmits env`).",
                UserWarning,
                stacklevel=3,
            )
    schema_registry = Usd.SchemaRegistry()
    missing = [name for name in API_SCHEMAS if schema_registry.FindAppliedAPIPrimDefinition(name) is None]
    if missing:
        warnings.warn(
            f"usdsmits: USD does not know the API schemas {missing} after registering {directory}",
            UserWarning,
            stacklevel=3,
        )
    _plugins_done = True
    return added


def _register_shader_nodes() -> tuple[str, ...]:
    global _shaders_done
    if _shaders_done:
        return ()
    from pxr import Sdf, Sdr, Usd, UsdShade

    registry = Sdr.Registry()
    # Newer usd-core (26.x here) folded Ndr into Sdr: GetNodeIdentifiers became GetShaderNodeIdentifiers.
    list_identifiers = getattr(registry, "GetShaderNodeIdentifiers", None) or registry.GetNodeIdentifiers
    known = set(list_identifiers())
    todo = [ident for ident in SHADER_IDS if ident not in known]
    added = []
    if todo:
        path = os.path.join(plugin_dir(), "shaderDefs.usda")
        layer = Sdf.Layer.FindOrOpen(path)
        if layer is None:
            raise FileNotFoundError(f"usdsmits: cannot open the shader definitions {path}")
        stage = Usd.Stage.Open(layer)
        for ident in todo:
            shader = UsdShade.Shader(stage.GetPrimAtPath(Sdf.Path.absoluteRootPath.AppendChild(ident)))
            if not shader:
                raise RuntimeError(f"usdsmits: {path} has no Shader prim {ident!r}")
            results = UsdShade.ShaderDefUtils.GetDiscoveryResults(shader, layer.realPath)
            if not results:
                raise RuntimeError(f"usdsmits: {path}: <{ident}> gives no Sdr discovery result")
            for result in results:
                registry.AddDiscoveryResult(result)
            added.append(ident)
        del stage
        for ident in added:
            if registry.GetShaderNodeByIdentifierAndType(ident, SOURCE_TYPE) is None:
                raise RuntimeError(f"usdsmits: Sdr could not parse the {ident} definition in {path}")
    _shaders_done = True
    return tuple(added)


def register() -> RegistrationResult:
    """Register the usdSmits plugin with Plug and the Smits nodes with Sdr, once.

    Returns what this call added; a second call returns an empty result.
    Warns (``UserWarning``) when the plugin had to be registered after a stage
    was opened, or when another ``usdSmits`` plugin is already registered.
    """
    with _lock:
        plugins = _register_plugins()
        nodes = _register_shader_nodes()
    return RegistrationResult(plugins=plugins, shader_nodes=nodes)
