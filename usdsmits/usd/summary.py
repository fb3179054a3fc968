"""Text summary of the Smits network bound to a prim (usdview plugin, CLI).

:func:`material_summary` finds the material bound to a prim, follows its
``outputs:smits:surface`` terminal to the ``SmitsSurface`` shader and lists
the base layer and the ``SmitsLayer`` shaders connected to ``inputs:layers``
(bottom to top), each with its authored input values and connection sources.
:func:`collect_network` returns the same facts as data.
"""

from __future__ import annotations

import dataclasses

__all__ = ["material_summary", "collect_network", "NetworkSummary", "ShaderSummary", "SMITS_CONTEXT"]

SMITS_CONTEXT = "smits"
SURFACE_ID = "SmitsSurface"
LAYER_ID = "SmitsLayer"


@dataclasses.dataclass
class ShaderSummary:
    """One Smits shader: its path, id and authored inputs.

    ``inputs`` maps an input name to ``("value", value)`` or
    ``("connection", [source attribute paths])``, in input-name order.
    """

    path: str
    shader_id: str
    inputs: dict[str, tuple[str, object]]
    n_default: int = 0


@dataclasses.dataclass
class NetworkSummary:
    prim: str
    material: str | None = None
    binding: str | None = None
    surface: ShaderSummary | None = None
    layers: list[ShaderSummary] = dataclasses.field(default_factory=list)
    problems: list[str] = dataclasses.field(default_factory=list)


def _resolve_shader_output(output):
    """The Shader prims producing ``output`` (following NodeGraph interfaces)."""
    from pxr import UsdShade

    shaders = []
    for attr in output.GetValueProducingAttributes(shaderOutputsOnly=True):
        prim = attr.GetPrim()
        if prim.IsA(UsdShade.Shader):
            shaders.append(UsdShade.Shader(prim))
    return shaders


def _source_shaders(inp):
    """Shaders connected to an input, in connection order, through NodeGraphs."""
    from pxr import UsdShade

    out = []
    sources, _invalid = inp.GetConnectedSources()
    for info in sources:
        prim = info.source.GetPrim()
        if prim.IsA(UsdShade.Shader):
            out.append((UsdShade.Shader(prim), info))
            continue
        # A NodeGraph output: follow it to the producing shader outputs.
        ng_output = info.source.GetOutput(info.sourceName)
        if ng_output:
            for shader in _resolve_shader_output(ng_output):
                out.append((shader, info))
    return out


def _definition_inputs(shader_id: str) -> list[str] | None:
    """Input names of the Sdr definition of ``shader_id`` (None when Sdr does not know it)."""
    from pxr import Sdr

    node = Sdr.Registry().GetShaderNodeByIdentifierAndType(shader_id, SMITS_CONTEXT)
    return None if node is None else list(node.GetShaderInputNames())


def _summarize_shader(shader, skip=("layers",)) -> ShaderSummary:
    inputs: dict[str, tuple[str, object]] = {}
    for inp in sorted(shader.GetInputs(), key=lambda i: i.GetBaseName()):
        name = inp.GetBaseName()
        if name in skip:
            continue
        if inp.HasConnectedSource():
            sources, _ = inp.GetConnectedSources()
            paths = [str(info.source.GetPath().AppendProperty(_output_attr_name(info))) for info in sources]
            inputs[name] = ("connection", paths)
        elif inp.GetAttr().HasAuthoredValue():
            inputs[name] = ("value", inp.GetAttr().Get())
    shader_id = str(shader.GetShaderId() or "")
    defined = _definition_inputs(shader_id) if shader_id else None
    n_default = 0 if defined is None else sum(1 for n in defined if n not in inputs and n not in skip)
    return ShaderSummary(str(shader.GetPath()), shader_id, inputs, n_default)


def _output_attr_name(info) -> str:
    from pxr import UsdShade

    prefix = "outputs:" if info.sourceType == UsdShade.AttributeType.Output else "inputs:"
    return prefix + info.sourceName


def collect_network(prim) -> NetworkSummary:
    """Facts about the Smits network bound to ``prim`` (or of ``prim`` itself when it is a Material)."""
    from pxr import UsdShade

    summary = NetworkSummary(prim=str(prim.GetPath()))
    if prim.IsA(UsdShade.Material):
        material = UsdShade.Material(prim)
    else:
        material, binding_rel = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if not material:
            summary.problems.append("no material bound")
            return summary
        summary.binding = str(binding_rel.GetPath()) if binding_rel else None
    summary.material = str(material.GetPath())

    output = material.GetSurfaceOutput(SMITS_CONTEXT)
    if not output:
        summary.problems.append("the material has no outputs:smits:surface")
        return summary
    shaders = _resolve_shader_output(output)
    surface = next((s for s in shaders if s.GetShaderId() == SURFACE_ID), None)
    if surface is None:
        found = ", ".join(f"{s.GetPath()} ({s.GetShaderId()})" for s in shaders) or "nothing"
        summary.problems.append(f"outputs:smits:surface is not driven by a {SURFACE_ID} shader (found {found})")
        return summary
    summary.surface = _summarize_shader(surface)

    layers_input = surface.GetInput("layers")
    if layers_input:
        for shader, info in _source_shaders(layers_input):
            if shader.GetShaderId() != LAYER_ID:
                summary.problems.append(
                    f"inputs:layers connects to {shader.GetPath()} ({shader.GetShaderId()}), not a {LAYER_ID}"
                )
                continue
            summary.layers.append(_summarize_shader(shader, skip=()))
    return summary


def _format_value(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (str, bytes)):
        return repr(value)
    if hasattr(value, "__len__") and not isinstance(value, dict):
        try:
            items = list(value)
        except TypeError:
            return str(value)
        if all(isinstance(v, (int, float)) for v in items):
            return "(" + ", ".join(f"{float(v):g}" for v in items) + ")"
        return "[" + ", ".join(_format_value(v) for v in items) + "]"
    return str(value)


def _format_shader(title: str, shader: ShaderSummary, lines: list[str]) -> None:
    mode = shader.inputs.get("mode")
    mode_text = f", mode {mode[1]}" if mode and mode[0] == "value" else ""
    lines.append(f"  {title}: {shader.shader_id} <{shader.path}>{mode_text}")
    for name, (kind, payload) in shader.inputs.items():
        if kind == "connection":
            lines.append(f"    {name} <- " + ", ".join(f"<{p}>" for p in payload))
        else:
            lines.append(f"    {name} = {_format_value(payload)}")
    if shader.n_default:
        lines.append(f"    ({shader.n_default} other inputs at their defaults)")


def material_summary(prim) -> str:
    """A readable summary of the Smits network bound to ``prim``.

    Lists the bound material, its ``SmitsSurface`` base layer and the
    ``SmitsLayer`` shaders on ``inputs:layers`` bottom to top, each input's
    authored value or connection source path, and the lobes of the collapsed
    stack with their energy at normal incidence.
    """
    s = collect_network(prim)
    lines = [f"Prim <{s.prim}>"]
    if s.material is None:
        lines.append("  " + "; ".join(s.problems))
        return "\n".join(lines)
    via = f" (bound by {s.binding})" if s.binding else ""
    lines.append(f"  material <{s.material}>{via}")
    if s.surface is not None:
        lines.append(f"  layers: {1 + len(s.layers)} (base + {len(s.layers)} stacked, bottom to top)")
        _format_shader("base", s.surface, lines)
        for k, layer in enumerate(s.layers, start=1):
            _format_shader(f"layer {k}", layer, lines)
    for problem in s.problems:
        lines.append(f"  problem: {problem}")
    if s.surface is not None and not s.problems:
        lines.extend(_lobe_lines(prim.GetStage().GetPrimAtPath(s.material)))
    return "\n".join(lines)


def _lobe_lines(material_prim) -> list[str]:
    """The collapsed lobes and their energies at normal incidence (connected inputs at fallbacks)."""
    from usdsmits.errors import SmitsError
    from usdsmits.usd.inspect import inspect_material

    try:
        report = inspect_material(material_prim)
    except SmitsError as exc:
        return [f"  lobes: cannot collapse the stack ({exc})"]
    out = ["  collapsed lobes, energy at normal incidence:"]
    for lobe in report["lobes"]:
        rgb = ", ".join(f"{x:.3g}" for x in lobe["rgb"])
        out.append(f"    {lobe['lobe']:<24} {lobe['energy']:.4f}  rgb ({rgb})")
    if report["fallbacks"]:
        out.append(f"  ({len(report['fallbacks'])} connected input(s) taken at their fallbacks for the energies)")
    return out
