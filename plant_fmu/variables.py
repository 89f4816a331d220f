"""The FMU's variables, value references and start values: the one table from which config.h and
both model descriptions (FMI 3 and FMI 2) are written.

FMI 3 variables are arrays with one value reference each. FMI 2 has only scalars, so an array
element becomes ``name[i]`` (1-based) with value reference ``1000 * vr + (i - 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone
from xml.sax.saxutils import quoteattr

import numpy as np

from plant_fmu.model import GLOBAL_PARAMS, MAX_SUBSTEPS, OPTIONAL_PARAMS, STIFF_H_RATE, WIRE_PARAMS, Structure

FMI2_VR_STRIDE = 1000
# Wire parameters that may change between steps (a device's drift): set in step mode, they take
# effect at the next doStep. Nothing computed at initialisation depends on them.
TUNABLE = ("zeta_par", "zeta_perp", "epsilon", "kappa")


@dataclass(frozen=True)
class Variable:
    name: str
    vr: int
    type: str  # Float64, Boolean, UInt64, Int32
    causality: str  # independent, input, output, parameter
    size: str  # "1", "wires" or "electrodes"
    unit: str | None
    description: str

    def length(self, s: Structure) -> int:
        return {"1": 1, "wires": s.n_wires, "electrodes": s.n_electrodes}[self.size]

    @property
    def variability(self) -> str:
        if self.causality == "parameter":
            return "tunable" if self.name in TUNABLE else "fixed"
        return "continuous" if self.type == "Float64" else "discrete"


VARIABLES: tuple[Variable, ...] = (
    Variable("time", 0, "Float64", "independent", "1", "s", "simulation time"),
    Variable("u", 1, "Float64", "input", "electrodes", "V", "electrode voltages, row-major"),
    Variable("ac_scale", 2, "Float64", "input", "1", None, "AC amplitude relative to nominal"),
    Variable("x", 3, "Float64", "output", "wires", "m", "wire x position"),
    Variable("y", 4, "Float64", "output", "wires", "m", "wire y position"),
    Variable("theta", 5, "Float64", "output", "wires", "rad", "wire heading"),
    Variable("Ex", 6, "Float64", "output", "wires", "V/m", "DC field at the wire, x"),
    Variable("Ey", 7, "Float64", "output", "wires", "V/m", "DC field at the wire, y"),
    Variable("zeta_par", 10, "Float64", "parameter", "wires", "V", "zeta potential along the wire"),
    Variable("zeta_perp", 11, "Float64", "parameter", "wires", "V", "zeta potential across the wire"),
    Variable("epsilon", 12, "Float64", "parameter", "wires", None, "AC rotation rate factor"),
    Variable("kappa", 13, "Float64", "parameter", "wires", None, "DC alignment torque factor"),
    Variable("length", 14, "Float64", "parameter", "wires", "m", "wire length"),
    Variable("diameter", 15, "Float64", "parameter", "wires", "m", "wire diameter"),
    Variable("x0", 16, "Float64", "parameter", "wires", "m", "initial x"),
    Variable("y0", 17, "Float64", "parameter", "wires", "m", "initial y"),
    Variable("theta0", 18, "Float64", "parameter", "wires", "rad", "initial heading"),
    Variable("viscosity", 20, "Float64", "parameter", "1", "Pa.s", "fluid dynamic viscosity"),
    Variable("relative_permittivity", 21, "Float64", "parameter", "1", None, "fluid permittivity"),
    Variable("temperature", 22, "Float64", "parameter", "1", "K", "fluid temperature"),
    Variable("height", 23, "Float64", "parameter", "1", "m", "suspension height above the array"),
    Variable("pitch", 24, "Float64", "parameter", "1", "m", "electrode centre-to-centre pitch"),
    Variable("electrode_radius", 25, "Float64", "parameter", "1", "m", "electrode disk radius"),
    Variable("omega_ac", 26, "Float64", "parameter", "1", "rad/s", "nominal AC rotation rate"),
    Variable("u_bound", 27, "Float64", "parameter", "1", "V", "amplifier bound |u_j| <= u_bound"),
    Variable("noise", 28, "Boolean", "parameter", "1", None, "Brownian motion on"),
    Variable("seed", 29, "UInt64", "parameter", "1", None, "seed of the noise generator"),
    Variable("substeps", 30, "Int32", "parameter", "1", None, "RK4 substeps per communication step"),
    Variable("electrostatics", 31, "Int32", "parameter", "1", None,
             "DC field: 1 the conductors solved together, 0 isolated disks superposed"),
    Variable("ac_electrode_radius", 32, "Float64", "parameter", "1", "m",
             "radius of the AC electrodes as disks at 0 V DC (FMUs built with them)"),
    Variable("ac_electrode_gap", 33, "Float64", "parameter", "1", "m",
             "gap from the wires' region to the AC electrodes' edges (FMUs built with them)"),
    Variable("cover_height", 34, "Float64", "parameter", "1", "m",
             "height of the channel's cover over the array, above the wires (FMUs built with a cover)"),
)

BY_NAME = {v.name: v for v in VARIABLES}

UNITS = {  # SI base-unit exponents
    "s": {"s": 1},
    "m": {"m": 1},
    "rad": {"rad": 1},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
    "V/m": {"kg": 1, "m": 1, "s": -3, "A": -1},
    "Pa.s": {"kg": 1, "m": -1, "s": -1},
    "K": {"K": 1},
    "rad/s": {"rad": 1, "s": -1},
}


def default_start_values(s: Structure) -> dict[str, np.ndarray | float | bool | int]:
    """Start values: docs/physics.md defaults (section 6), wires 20 um apart near the middle of the array."""
    n = s.n_wires
    pitch = 300e-6
    offsets = (np.arange(n) - (n - 1) / 2.0) * 20e-6
    return {
        "u": np.zeros(s.n_electrodes),
        "ac_scale": 1.0,
        "zeta_par": np.full(n, 0.2),
        "zeta_perp": np.full(n, 0.12),
        "epsilon": np.linspace(0.6, 1.4, n) if n > 1 else np.ones(1),
        "kappa": np.ones(n),
        "length": np.full(n, 10e-6),
        "diameter": np.full(n, 200e-9),
        "x0": 0.5 * pitch * (s.cols - 1) + offsets,
        "y0": np.full(n, 0.5 * pitch * (s.rows - 1) + 15e-6),
        "theta0": np.zeros(n),
        "viscosity": 0.217,
        "relative_permittivity": 2.17,
        "temperature": 298.0,
        "height": 100e-6,
        "pitch": pitch,
        "electrode_radius": 75e-6,
        "omega_ac": 1.0,
        "u_bound": 200.0,
        "noise": False,
        "seed": 1,
        "substeps": 10,
        "electrostatics": 1,
        **OPTIONAL_PARAMS,
    }


def _fmt(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value))


def _c_array(values) -> str:
    return "{" + ", ".join(repr(float(v)) for v in np.atleast_1d(values)) + "}"


def config_header(s: Structure, token: str) -> str:
    """config.h: sizes, value references, parameter offsets and start values for the C layer."""
    start = default_start_values(s)
    lines = [
        "/* Generated by plant_fmu.variables: do not edit. */",
        "#ifndef NANOWIRE_CONFIG_H",
        "#define NANOWIRE_CONFIG_H",
        f"#define N_WIRES {s.n_wires}",
        f"#define N_ELECTRODES {s.n_electrodes}",
        f"#define N_STATES {s.n_states}",
        f"#define N_PARAMS {s.n_params}",
        f"#define N_COUPLING {s.coupling_shape[0] * s.coupling_shape[1]}",
        f"#define HAS_COVER {int(s.cover != 'none')}",
        f"#define CAN_SOLVE {int(s.solvable)}",
        f"#define N_DISKS {s.n_disks}",
        f'#define INSTANTIATION_TOKEN "{token}"',
    ]
    lines += [f"#define VR_{v.name.upper()} {v.vr}" for v in VARIABLES]
    tunable = " || ".join(f"(var) == VR_{name.upper()}" for name in TUNABLE)
    lines.append(f"#define IS_TUNABLE(var) ({tunable})")
    lines += [f"#define OFF_{name.upper()} {s.param_offset(name)}" for name in WIRE_PARAMS + GLOBAL_PARAMS]
    for name in WIRE_PARAMS + ("x0", "y0", "theta0"):
        lines.append(f"#define DEFAULT_{name.upper()} {_c_array(start[name])}")
    for name in GLOBAL_PARAMS + ("u_bound",):
        lines.append(f"#define DEFAULT_{name.upper()} {float(start[name])!r}")
    lines.append(f"#define DEFAULT_NOISE {int(bool(start['noise']))}")
    lines.append(f"#define DEFAULT_SEED {int(start['seed'])}ULL")
    lines.append(f"#define DEFAULT_SUBSTEPS {int(start['substeps'])}")
    lines.append(f"#define DEFAULT_ELECTROSTATICS {int(start['electrostatics'])}")
    lines.append(f"#define STIFF_H_RATE {STIFF_H_RATE!r}")
    lines.append(f"#define MAX_SUBSTEPS {MAX_SUBSTEPS}")
    lines.append("#endif")
    return "\n".join(lines) + "\n"


def _unit_definitions() -> str:
    out = ["  <UnitDefinitions>"]
    for name, exps in UNITS.items():
        attrs = " ".join(f'{k}="{e}"' for k, e in exps.items())
        out.append(f'    <Unit name="{name}"><BaseUnit {attrs}/></Unit>')
    out.append("  </UnitDefinitions>")
    return "\n".join(out)


def _header(s: Structure, fmi: str, token: str, identifier: str) -> list[str]:
    token_attr = "instantiationToken" if fmi == "3.0" else "guid"
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    extra = ' numberOfEventIndicators="0"' if fmi == "2.0" else ""
    return [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="{fmi}" modelName="{identifier}" {token_attr}="{token}"',
        f'  description={quoteattr(f"Nanowires on a {s.rows} x {s.cols} electrode array, {s.n_wires} wire(s)")}',
        f'  generationTool="nanowire-twin" generationDateAndTime="{stamp}"',
        f'  variableNamingConvention="structured"{extra}>',
    ]


def model_description_fmi3(s: Structure, token: str, identifier: str) -> str:
    start = default_start_values(s)
    out = _header(s, "3.0", token, identifier)
    out.append(
        f'  <CoSimulation modelIdentifier="{identifier}" canHandleVariableCommunicationStepSize="true"'
        ' canGetAndSetFMUState="true" canSerializeFMUState="true" providesDirectionalDerivatives="true"'
        ' hasEventMode="false"'
        ' providesIntermediateUpdate="false"/>'
    )
    out.append(_unit_definitions())
    out.append('  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.1"/>')
    out.append("  <ModelVariables>")
    for v in VARIABLES:
        attrs = [
            f'name="{v.name}"',
            f'valueReference="{v.vr}"',
            f"description={quoteattr(v.description)}",
            f'causality="{v.causality}"',
            f'variability="{v.variability}"',
        ]
        if v.causality in ("input", "parameter"):
            values = np.atleast_1d(start[v.name])
            attrs.append(f'start="{" ".join(_fmt(x) for x in values)}"')
        if v.unit:
            attrs.append(f'unit="{v.unit}"')
        if v.size == "1":
            out.append(f"    <{v.type} {' '.join(attrs)}/>")
        else:
            out.append(f"    <{v.type} {' '.join(attrs)}>")
            out.append(f'      <Dimension start="{v.length(s)}"/>')
            out.append(f"    </{v.type}>")
    out.append("  </ModelVariables>")
    out.append("  <ModelStructure>")
    outputs = [v for v in VARIABLES if v.causality == "output"]
    out += [f'    <Output valueReference="{v.vr}"/>' for v in outputs]
    out += [f'    <InitialUnknown valueReference="{v.vr}"/>' for v in outputs]
    out.append("  </ModelStructure>")
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


def fmi2_scalars(s: Structure) -> list[tuple[Variable, int, str, int]]:
    """FMI 2 scalar variables: (variable, element index, scalar name, value reference)."""
    scalars = []
    for v in VARIABLES:
        if v.causality == "independent":
            continue
        if v.size == "1":
            scalars.append((v, 0, v.name, v.vr * FMI2_VR_STRIDE))
        else:
            for i in range(v.length(s)):
                scalars.append((v, i, f"{v.name}[{i + 1}]", v.vr * FMI2_VR_STRIDE + i))
    return scalars


def model_description_fmi2(s: Structure, token: str, identifier: str, sources: list[str]) -> str:
    start = default_start_values(s)
    fmi2_type = {"Float64": "Real", "Boolean": "Boolean", "UInt64": "Integer", "Int32": "Integer"}
    out = _header(s, "2.0", token, identifier)
    # the FMU allocates its own memory (calloc), not through the importer's callbacks
    out.append(f'  <CoSimulation modelIdentifier="{identifier}" canHandleVariableCommunicationStepSize="true" '
               'canNotUseMemoryManagementFunctions="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true" '
               'providesDirectionalDerivative="true">')
    out.append("    <SourceFiles>")
    out += [f'      <File name="{f}"/>' for f in sources]
    out.append("    </SourceFiles>")
    out.append("  </CoSimulation>")
    out.append(_unit_definitions())
    out.append('  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.1"/>')
    out.append("  <ModelVariables>")
    output_indices = []
    for index, (v, i, name, vr) in enumerate(fmi2_scalars(s), start=1):
        attrs = [
            f'name="{name}"',
            f'valueReference="{vr}"',
            f"description={quoteattr(v.description)}",
            f'causality="{v.causality}"',
            f'variability="{v.variability}"',
        ]
        elem = [fmi2_type[v.type]]
        if v.causality in ("input", "parameter"):
            elem.append(f'start="{_fmt(np.atleast_1d(start[v.name])[i])}"')
        if v.unit and v.type == "Float64":
            elem.append(f'unit="{v.unit}"')
        if v.causality == "output":
            output_indices.append(index)
        out.append(f"    <ScalarVariable {' '.join(attrs)}>")
        out.append(f"      <{' '.join(elem)}/>")
        out.append("    </ScalarVariable>")
    out.append("  </ModelVariables>")
    out.append("  <ModelStructure>")
    out.append("    <Outputs>")
    out += [f'      <Unknown index="{k}"/>' for k in output_indices]
    out.append("    </Outputs>")
    out.append("    <InitialUnknowns>")
    out += [f'      <Unknown index="{k}"/>' for k in output_indices]
    out.append("    </InitialUnknowns>")
    out.append("  </ModelStructure>")
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


def build_description_fmi3(identifier: str, sources: list[str]) -> str:
    files = "\n".join(f'      <SourceFile name="{f}"/>' for f in sources)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<fmiBuildDescription fmiVersion="3.0">\n'
        f'  <BuildConfiguration modelIdentifier="{identifier}">\n'
        f'    <SourceFileSet language="C99">\n{files}\n    </SourceFileSet>\n'
        "  </BuildConfiguration>\n</fmiBuildDescription>\n"
    )
