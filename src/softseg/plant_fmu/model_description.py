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
                  "canGetAndSetFMUstate": "false", "canSerializeFMUstate": "false",
                  "providesDirectionalDerivative": "false"}
        me = ET.SubElement(root, "ModelExchange", common)
        cs = ET.SubElement(root, "CoSimulation", {**common, "canHandleVariableCommunicationStepSize": "true"})
        for el in (me, cs):
            files = ET.SubElement(el, "SourceFiles")
            for f in source_files:
                ET.SubElement(files, "File", name=f)
    else:
        common = {"modelIdentifier": MODEL_IDENTIFIER, "canGetAndSetFMUState": "false",
                  "canSerializeFMUState": "false", "providesDirectionalDerivatives": "false"}
        ET.SubElement(root, "ModelExchange", common)
        ET.SubElement(root, "CoSimulation", {**common, "canHandleVariableCommunicationStepSize": "true",
                                             "hasEventMode": "false"})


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
    index = {v.name: i for i, v in enumerate(V)}  # VR == position; FMI 2 index == VR + 1
    for vr, v in enumerate(V):
        attrs = _common_attrs(v)
        if fmi_version == 2:
            attrs["valueReference"] = str(vr)
            sv = ET.SubElement(mv, "ScalarVariable", attrs)
            real = {"unit": v.unit} if v.unit != "1" else {}
            if v.start is not None:
                real["start"] = _fmt(v.start)
            if v.derivative_of:
                real["derivative"] = str(index[v.derivative_of] + 1)
            ET.SubElement(sv, "Real", real)
        else:
            attrs["valueReference"] = str(vr)
            if v.unit != "1":
                attrs["unit"] = v.unit
            if v.start is not None:
                attrs["start"] = _fmt(v.start)
            if v.derivative_of:
                attrs["derivative"] = str(index[v.derivative_of])
            ET.SubElement(mv, "Float64", attrs)

    ms = ET.SubElement(root, "ModelStructure")
    outputs = [i for i, v in enumerate(V) if v.causality == "output"]
    derivatives = [i for i, v in enumerate(V) if v.derivative_of]
    initial = [i for i, v in enumerate(V)
               if (v.causality == "output" and v.initial == "calculated") or v.derivative_of]
    if fmi_version == 2:
        for tag, items in (("Outputs", outputs), ("Derivatives", derivatives), ("InitialUnknowns", initial)):
            el = ET.SubElement(ms, tag)
            for i in items:
                ET.SubElement(el, "Unknown", index=str(i + 1))
    else:
        for tag, items in (("Output", outputs), ("ContinuousStateDerivative", derivatives),
                           ("InitialUnknown", initial)):
            for i in items:
                ET.SubElement(ms, tag, valueReference=str(i))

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
