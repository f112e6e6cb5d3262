"""modelDescription.xml (FMI 2.0 and 3.0), generated from the variable table.

Examples
--------
>>> from softseg.plant_fmu.model_description import model_description
>>> xml = model_description(2, token="{00000000-0000-0000-0000-000000000000}",
...                         source_files=["model.c"])
>>> xml.startswith('<?xml')
True
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

from softseg import __version__
from softseg.plant_fmu import variables
from softseg.plant_fmu.generated.segment_math import DEPENDENCIES

__all__ = ["MODEL_IDENTIFIER", "model_description", "build_description"]

MODEL_IDENTIFIER = "softseg_segment"
DESCRIPTION = "softseg: one pneumatic fabric soft-arm segment (augmented rigid-arm model with offset r)"

# unit -> (SI base-unit exponents, factor to SI); "rad" is its own base unit in FMI
_UNITS = {
    "s": ({"s": 1}, 1.0),
    "rad": ({"rad": 1}, 1.0),
    "rad/s": ({"rad": 1, "s": -1}, 1.0),
    "rad/s2": ({"rad": 1, "s": -2}, 1.0),
    "deg": ({"rad": 1}, 0.017453292519943295),
    "psi": ({"kg": 1, "m": -1, "s": -2}, 6894.757293168361),
    "psi/s": ({"kg": 1, "m": -1, "s": -3}, 6894.757293168361),
    "m": ({"m": 1}, 1.0),
    "kg": ({"kg": 1}, 1.0),
    "kg.m2": ({"kg": 1, "m": 2}, 1.0),
    "m/s2": ({"m": 1, "s": -2}, 1.0),
    "N.m": ({"kg": 1, "m": 2, "s": -2}, 1.0),
    "N.m/s": ({"kg": 1, "m": 2, "s": -3}, 1.0),
    "N.m/rad3": ({"kg": 1, "m": 2, "s": -2, "rad": -3}, 1.0),
    "N.m/rad/psi": ({"m": 3, "rad": -1}, 1.0 / 6894.757293168361),
    "N.m/rad": ({"kg": 1, "m": 2, "s": -2, "rad": -1}, 1.0),
    "N.m.s/rad": ({"kg": 1, "m": 2, "s": -1, "rad": -1}, 1.0),
    "N.m/psi": ({"m": 3}, 1.0 / 6894.757293168361),
    "N/m": ({"kg": 1, "s": -2}, 1.0),
    "N.s/m": ({"kg": 1, "s": -1}, 1.0),
    "1": ({}, 1.0),
}


#: unit -> the display unit importers show it in (docs/fmu.md: angles in degrees)
_DISPLAY_UNITS = {"rad": "deg", "rad/s": "deg/s", "rad/s2": "deg/s2"}
_DEG_PER_RAD = 57.29577951308232


def _fmt(x: float) -> str:
    return repr(float(x))


def _unit_definitions(parent: ET.Element) -> None:
    used = sorted({v.unit for v in variables.VARIABLES})
    unknown = [u for u in used if u not in _UNITS]
    if unknown:
        raise ValueError(f"variables.py uses units without a definition here: {unknown}")
    defs = ET.SubElement(parent, "UnitDefinitions")
    for name in used:
        exponents, factor = _UNITS[name]
        unit = ET.SubElement(defs, "Unit", name=name)
        attrs = {k: str(e) for k, e in exponents.items()}
        if factor != 1.0:
            attrs["factor"] = _fmt(factor)
        ET.SubElement(unit, "BaseUnit", attrs)
        if name in _DISPLAY_UNITS:
            ET.SubElement(unit, "DisplayUnit", name=_DISPLAY_UNITS[name], factor=_fmt(_DEG_PER_RAD))


def _value_attrs(v: variables.Variable) -> dict[str, str]:
    """unit, displayUnit, min, max, nominal (the same attribute names in FMI 2 and 3)."""
    a = {}
    if v.unit != "1":
        a["unit"] = v.unit
    if v.unit in _DISPLAY_UNITS:
        a["displayUnit"] = _DISPLAY_UNITS[v.unit]
    if v.declared_min is not None:
        a["min"] = _fmt(v.declared_min)
    if v.maximum is not None:
        a["max"] = _fmt(v.maximum)
    if v.nominal is not None:
        a["nominal"] = _fmt(v.nominal)
    return a


def _fmi2_variables(V):
    """The variables an FMI 2 description lists: all but ``time``.

    FMI 2.0 (2.2.7) lets the independent variable be left out (it is then ``time`` in s), and FMI
    Library rejects the one it has: it demands a start value that the standard forbids for it.  The
    value references stay those of variables.py (the binary still answers vr 0 with the time).
    """
    return [(vr, v) for vr, v in enumerate(V) if v.causality != "independent"]


def _common_attrs(v: variables.Variable) -> dict[str, str]:
    a = {"name": v.name, "causality": v.causality, "variability": v.variability}
    if v.initial:
        a["initial"] = v.initial
    if v.description:
        a["description"] = v.description
    return a


def _interfaces(root, fmi_version: int, source_files):
    if fmi_version == 2:
        common = {"modelIdentifier": MODEL_IDENTIFIER, "canNotUseMemoryManagementFunctions": "true",
                  "canGetAndSetFMUstate": "true", "canSerializeFMUstate": "true",
                  "providesDirectionalDerivative": "false"}
        me = ET.SubElement(root, "ModelExchange", common)
        cs = ET.SubElement(root, "CoSimulation", {**common, "canHandleVariableCommunicationStepSize": "true"})
        for el in (me, cs):
            files = ET.SubElement(el, "SourceFiles")
            for f in source_files:
                ET.SubElement(files, "File", name=f)
    else:
        common = {"modelIdentifier": MODEL_IDENTIFIER, "canGetAndSetFMUState": "true",
                  "canSerializeFMUState": "true", "providesDirectionalDerivatives": "false"}
        ET.SubElement(root, "ModelExchange", common)
        ET.SubElement(root, "CoSimulation", {**common, "canHandleVariableCommunicationStepSize": "true",
                                             "hasEventMode": "false"})


def _dependencies(v: variables.Variable, ref) -> str | None:
    """The knowns ``v`` depends on directly, as references; None = not declared (depends on all)."""
    if v.is_state:
        return ref[v.name]           # a state output is the state itself
    if v.name in DEPENDENCIES:
        return " ".join(ref[n] for n in DEPENDENCIES[v.name])
    return None


def _model_structure(root, fmi_version: int, listed, ref) -> None:
    ms = ET.SubElement(root, "ModelStructure")
    outputs = [v for v in listed if v.causality == "output"]
    derivatives = [v for v in listed if v.derivative_of]
    initial = [v for v in listed if (v.causality == "output" and v.initial == "calculated") or v.derivative_of]
    if fmi_version == 2:
        groups = (("Outputs", outputs, True), ("Derivatives", derivatives, True), ("InitialUnknowns", initial, False))
        for tag, items, with_deps in groups:
            el = ET.SubElement(ms, tag)
            for v in items:
                _unknown(el, "Unknown", {"index": ref[v.name]}, _dependencies(v, ref) if with_deps else None)
    else:
        groups = (("Output", outputs, True), ("ContinuousStateDerivative", derivatives, True),
                  ("InitialUnknown", initial, False))
        for tag, items, with_deps in groups:
            for v in items:
                _unknown(ms, tag, {"valueReference": ref[v.name]}, _dependencies(v, ref) if with_deps else None)


def _unknown(parent, tag, attrs, deps) -> None:
    if deps is not None:
        attrs["dependencies"] = deps
        # FMI 2 and 3 both default the kinds to "dependent" (direct and, for outputs, nonlinear in general;
        # for the Boolean obstacle_present "dependent" is the only kind FMI allows): leave the default.
    ET.SubElement(parent, tag, attrs)


def model_description(fmi_version: int, token: str, source_files) -> str:
    """The modelDescription.xml text for FMI ``fmi_version`` (2 or 3).

    Parameters
    ----------
    fmi_version : int
        2 or 3.
    token : str
        The GUID (FMI 2) / instantiationToken (FMI 3) compiled into the binary.
    source_files : list of str
        C files (FMI 2 lists them in ``SourceFiles``).
    """
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, not {fmi_version!r}")
    V = variables.VARIABLES
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0" if fmi_version == 2 else "3.0",
        "modelName": MODEL_IDENTIFIER,
        ("guid" if fmi_version == 2 else "instantiationToken"): token,
        "description": DESCRIPTION,
        "generationTool": f"softseg {__version__}",
        "variableNamingConvention": "structured",
    })
    if fmi_version == 2:
        root.set("numberOfEventIndicators", "0")
    _interfaces(root, fmi_version, source_files)
    _unit_definitions(root)
    ET.SubElement(root, "DefaultExperiment", startTime="0.0", stopTime="10.0", stepSize="0.001")

    mv = ET.SubElement(root, "ModelVariables")
    listed = _fmi2_variables(V) if fmi_version == 2 else list(enumerate(V))
    # FMI 2 refers to a variable by its 1-based position in ModelVariables, FMI 3 by value reference
    ref = ({v.name: str(pos + 1) for pos, (_vr, v) in enumerate(listed)} if fmi_version == 2
           else {v.name: str(vr) for vr, v in listed})
    for vr, v in listed:
        attrs = _common_attrs(v)
        attrs["valueReference"] = str(vr)
        if v.type == "Boolean":   # no unit, range or nominal; start "true"/"false"
            values = {"start": "true" if v.start else "false"}
            if fmi_version == 2:
                ET.SubElement(ET.SubElement(mv, "ScalarVariable", attrs), "Boolean", values)
            else:
                ET.SubElement(mv, "Boolean", {**attrs, **values})
            continue
        values = _value_attrs(v)
        if v.start is not None:
            values["start"] = _fmt(v.start)
        if v.derivative_of:
            values["derivative"] = ref[v.derivative_of]
        if fmi_version == 2:
            ET.SubElement(ET.SubElement(mv, "ScalarVariable", attrs), "Real", values)
        else:
            ET.SubElement(mv, "Float64", {**attrs, **values})
    _model_structure(root, fmi_version, [v for _vr, v in listed], ref)

    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def build_description(source_files) -> str:
    """sources/buildDescription.xml (FMI 3): how to recompile the binary."""
    root = ET.Element("fmiBuildDescription", fmiVersion="3.0")
    cfg = ET.SubElement(root, "BuildConfiguration", modelIdentifier=MODEL_IDENTIFIER)
    fs = ET.SubElement(cfg, "SourceFileSet", language="C99")
    for f in source_files:
        ET.SubElement(fs, "SourceFile", name=f)
    ET.SubElement(cfg, "Library", name="m")
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
