"""Exports of the temperature compensation for firmware: flat JSON, CSV, and C99 source.

Every format carries the model :class:`procedures.model.compensate.Compensator` applies: per family the
selected method (PLI node table, polynomial coefficients in x = (T − centre_c)/scale_c, or a
constant), the extrapolation policy, and the elements that no point determined (exported as their
nominal value, zero). Units are those of calibration.json (°/h, µg, ppm, µrad); the C code converts.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from procedures.coefficients import MODELLED_FAMILIES
from procedures.model.calibration_json import Calibration, dumps_calibration
from procedures.model.compensate import Compensator
from procedures.model.tempmodel import POLY_METHODS, FamilyModel, TemperatureModel

EXPORT_FORMATS: tuple[str, ...] = ("json", "csv", "c")
COMPENSATION_FORMAT = "fogcal-compensation/1"
C_HEADER_NAME = "fogcal_calibration.h"
C_SOURCE_NAME = "fogcal_calibration.c"
JSON_NAME = "fogcal_compensation.json"
CSV_NAME = "fogcal_compensation.csv"

_ELEMENT_NAMES = {3: ["x", "y", "z"], 9: [f"{i}{j}" for i in "xyz" for j in "xyz"]}


def _selected_coefficients(model: FamilyModel) -> np.ndarray:
    """The rows the selected method evaluates: node table (n, E), coefficients (d+1, E) or (1, E)."""
    if model.method == "pli":
        return model.pli_table
    if model.method == "constant":
        return model.constant[None, :]
    coefficients = model.polynomials[model.method]
    if coefficients is None:
        raise ValueError(f"{model.family}: method {model.method} has no coefficients")
    return coefficients


def _family_flat_json(model: FamilyModel) -> dict[str, Any]:
    rows = [[float(v) for v in row] for row in _selected_coefficients(model)]
    if model.method == "pli":
        return {"method": "pli", "nodes_c": [float(t) for t in model.nodes_c], "values": rows}
    if model.method == "constant":
        return {"method": "constant", "value": rows[0]}
    return {
        "method": model.method,
        "centre_c": model.centre_c,
        "scale_c": model.scale_c,
        "temperature_min_c": float(model.nodes_c[0]),
        "temperature_max_c": float(model.nodes_c[-1]),
        "coefficients": rows,
    }


def _identity(calibration: Calibration) -> dict[str, Any]:
    return {
        "software_version": calibration.software_version,
        "imu": calibration.imu.model_dump(),
        "procedure": calibration.procedure.model_dump(),
    }


def compensation_json(calibration: Calibration) -> dict[str, Any]:
    """The model in a flat form: 3-vectors as [x, y, z], matrices as 9 numbers row-major (E_ij at 3i+j)."""
    compensator = Compensator.from_calibration(calibration)
    return {
        "format": COMPENSATION_FORMAT,
        **_identity(calibration),
        "extrapolation": compensator.model.extrapolation,
        "equations": [
            "z = (w_out_dps - gyro.bias_dph/3600) / (1 + gyro.scale_factor_ppm*1e-6)",
            "u = sgn(z) 2|z| / (b + sqrt(b^2 + 4 n |z|)), b = 1 + gyro.asymmetry_ppm*0.5e-6*sgn(z), "
            "n = gyro.nonlinearity_ppm*1e-8: per axis the inverse of z = (b + n|u|) u",
            "w_in = inv(I + gyro.misalignment_urad*1e-6) u",
            "a_in = inv(diag(1 + accel.scale_factor_ppm*1e-6) (I + accel.misalignment_urad*1e-6)) "
            "(a_out_g - accel.bias_ug*1e-6)",
            "poly: sum_m coefficients[m] * ((T - centre_c)/scale_c)^m",
        ],
        "uncompensated": list(compensator.uncompensated),
        "families": {
            family: _family_flat_json(compensator.model.families[family]) for family in MODELLED_FAMILIES
        },
    }


def compensation_csv(calibration: Calibration) -> str:
    """One row per (family, node or coefficient, element): PLI nodes carry their temperature,
    polynomial rows their power and the centre/scale of x."""
    compensator = Compensator.from_calibration(calibration)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        ["family", "method", "kind", "index", "temperature_c", "centre_c", "scale_c", "element", "value"]
    )
    for family in MODELLED_FAMILIES:
        model = compensator.model.families[family]
        rows = _selected_coefficients(model)
        names = _ELEMENT_NAMES[rows.shape[1]]
        for index, row in enumerate(rows):
            if model.method == "pli":
                kind, where = "node", [repr(float(model.nodes_c[index])), "", ""]
            elif model.method == "constant":
                kind, where = "constant", ["", "", ""]
            else:
                kind, where = "coefficient", ["", repr(model.centre_c), repr(model.scale_c)]
            for name, value in zip(names, row, strict=True):
                writer.writerow([family, model.method, kind, index, *where, name, repr(float(value))])
    return buffer.getvalue()


def _c_float(value: float) -> str:
    text = format(float(np.float32(value)), ".9g")
    if not any(ch in text for ch in ".e"):
        text += ".0"
    return text + "f"


def _c_comment_text(text: str) -> str:
    return text.encode("ascii", "replace").decode("ascii").replace("*/", "* /")


def _c_identifier(family: str) -> str:
    return "fogcal_" + family.replace(".", "_")


def _c_family_tables(model: FamilyModel) -> list[str]:
    name = _c_identifier(model.family)
    rows = _selected_coefficients(model)
    n_rows, n_elements = rows.shape
    body = ",\n".join("    {" + ", ".join(_c_float(v) for v in row) + "}" for row in rows)
    lines = [f"/* {model.family}: {model.method} */"]
    if model.method == "pli":
        nodes = ", ".join(_c_float(t) for t in model.nodes_c)
        lines.append(f"static const float {name}_nodes_c[{n_rows}] = {{{nodes}}};")
    elif model.method in POLY_METHODS:
        lines.append(f"static const float {name}_centre_c = {_c_float(model.centre_c)};")
        lines.append(f"static const float {name}_scale_c = {_c_float(model.scale_c)};")
    lines.append(f"static const float {name}_table[{n_rows}][{n_elements}] = {{\n{body}\n}};")
    return lines


def _c_family_call(model: FamilyModel, out: str) -> str:
    name = _c_identifier(model.family)
    rows = _selected_coefficients(model)
    n_rows, n_elements = rows.shape
    if model.method == "pli":
        return f"    fogcal_pli({name}_nodes_c, {n_rows}, &{name}_table[0][0], {n_elements}, temp_c, {out});"
    if model.method == "constant":
        return f"    fogcal_copy(&{name}_table[0][0], {n_elements}, {out});"
    return (
        f"    fogcal_poly(&{name}_table[0][0], {n_rows}, {n_elements}, "
        f"(fogcal_clamp_temp(temp_c, {_c_float(model.nodes_c[0])}, {_c_float(model.nodes_c[-1])}) "
        f"- {name}_centre_c) / {name}_scale_c, {out});"
    )


_C_HELPERS = {
    "clamp": """static float fogcal_clamp_temp(float temp_c, float low_c, float high_c)
{
#if FOGCAL_EXTRAPOLATE_LINEAR
    (void)low_c;
    (void)high_c;
#else
    if (temp_c < low_c) {
        temp_c = low_c;
    }
    if (temp_c > high_c) {
        temp_c = high_c;
    }
#endif
    return temp_c;
}
""",
    "pli": """static void fogcal_pli(const float *nodes_c, int n_nodes, const float *table, int n_elements,
                      float temp_c, float *out)
{
    int i = 0;
    int e;
    float w;
    if (n_nodes == 1) {
        for (e = 0; e < n_elements; ++e) {
            out[e] = table[e];
        }
        return;
    }
    temp_c = fogcal_clamp_temp(temp_c, nodes_c[0], nodes_c[n_nodes - 1]);
    while (i < n_nodes - 2 && temp_c >= nodes_c[i + 1]) {
        ++i;
    }
    w = (temp_c - nodes_c[i]) / (nodes_c[i + 1] - nodes_c[i]);
    for (e = 0; e < n_elements; ++e) {
        out[e] = (1.0f - w) * table[i * n_elements + e] + w * table[(i + 1) * n_elements + e];
    }
}
""",
    "poly": """static void fogcal_poly(const float *coefficients, int n_coefficients, int n_elements, float x,
                       float *out)
{
    int m;
    int e;
    for (e = 0; e < n_elements; ++e) {
        out[e] = coefficients[(n_coefficients - 1) * n_elements + e];
        for (m = n_coefficients - 2; m >= 0; --m) {
            out[e] = out[e] * x + coefficients[m * n_elements + e];
        }
    }
}
""",
    "constant": """static void fogcal_copy(const float *table, int n_elements, float *out)
{
    int e;
    for (e = 0; e < n_elements; ++e) {
        out[e] = table[e];
    }
}
""",
}

_C_APPLY = """/* y = (in - bias) / (1 + sf_ppm*1e-6), one axis. */
static float fogcal_unscale(float in, float bias, float sf_ppm)
{
    return (in - bias) / (1.0f + sf_ppm * 1e-6f);
}

/* The rate input u of one gyro axis from y = (b + n|u|) u, b = 1 + asym_ppm*0.5e-6*sgn(u),
 * n = nonlin_ppm*1e-8 per deg/s: sgn(u) = sgn(y), and |u| solves n|u|^2 + b|u| = |y|. Newton's method
 * from |y|/b, whose relative error r = n|u|/b (2e-4 for 200 ppm at 100 deg/s) becomes r^3, r^7, r^15:
 * below float precision after three steps for any r < 0.3, with no square root (no libm). */
static float fogcal_rate_input(float y, float asym_ppm, float nonlin_ppm)
{
    float a = y < 0.0f ? -y : y;
    float b = 1.0f + (y < 0.0f ? -0.5e-6f : 0.5e-6f) * asym_ppm;
    float n = nonlin_ppm * 1e-8f;
    float v = a / b;
    int k;
    for (k = 0; k < 3; ++k) {
        v -= (v * (b + n * v) - a) / (b + 2.0f * n * v);
    }
    return y < 0.0f ? -v : v;
}

/* out = (I + mis_urad*1e-6)^-1 y, by the adjugate. */
static void fogcal_unmisalign(const float y[3], const float mis_urad[9], float out[3])
{
    float m[9];
    float inv[9];
    float det;
    int i;
    for (i = 0; i < 9; ++i) {
        m[i] = mis_urad[i] * 1e-6f;
    }
    m[0] = 1.0f;
    m[4] = 1.0f;
    m[8] = 1.0f;
    inv[0] = m[4] * m[8] - m[5] * m[7];
    inv[1] = m[2] * m[7] - m[1] * m[8];
    inv[2] = m[1] * m[5] - m[2] * m[4];
    inv[3] = m[5] * m[6] - m[3] * m[8];
    inv[4] = m[0] * m[8] - m[2] * m[6];
    inv[5] = m[2] * m[3] - m[0] * m[5];
    inv[6] = m[3] * m[7] - m[4] * m[6];
    inv[7] = m[1] * m[6] - m[0] * m[7];
    inv[8] = m[0] * m[4] - m[1] * m[3];
    det = m[0] * inv[0] + m[1] * inv[3] + m[2] * inv[6];
    for (i = 0; i < 3; ++i) {
        out[i] = (inv[3 * i] * y[0] + inv[3 * i + 1] * y[1] + inv[3 * i + 2] * y[2]) / det;
    }
}
"""


def compensation_c(calibration: Calibration) -> tuple[str, str]:
    """(header, source): C99, float, no allocation, no libm; one function ``fogcal_compensate``."""
    compensator = Compensator.from_calibration(calibration)
    model: TemperatureModel = compensator.model
    imu, procedure = calibration.imu, calibration.procedure
    banner = [
        "/*",
        " * fogcal temperature compensation (generated; do not edit).",
        f" * IMU: {_c_comment_text(imu.model)} serial {_c_comment_text(imu.serial)}",
        f" * Procedure: {_c_comment_text(procedure.name)} sha256 {_c_comment_text(procedure.sha256)}",
        f" * fogcal version: {_c_comment_text(calibration.software_version)}",
        f" * Extrapolation outside the calibrated temperatures: {model.extrapolation}.",
        " * Methods: "
        + ", ".join(f"{family} {model.families[family].method}" for family in MODELLED_FAMILIES)
        + ".",
        " * Uncompensated (no point determined them; nominal zero used): "
        + (_c_comment_text(", ".join(compensator.uncompensated)) or "none")
        + ".",
        " * Gyro in/out deg/s, accelerometer in/out g, temperature degC (the IMU's own sensor).",
        " */",
    ]
    header = "\n".join(
        [
            *banner,
            "#ifndef FOGCAL_CALIBRATION_H",
            "#define FOGCAL_CALIBRATION_H",
            "",
            "/* One sample at temp_c: gyro_out = (I+E)^-1 r^-1(K^-1 (gyro_dps - D)), r the asymmetry and",
            " * nonlinearity per axis; accel_out = (Ka(I+M))^-1 (accel_g - A0). */",
            "void fogcal_compensate(float temp_c, const float gyro_dps[3], const float accel_g[3],",
            "                       float gyro_out[3], float accel_out[3]);",
            "",
            "#endif",
            "",
        ]
    )
    methods = {model.families[f].method for f in MODELLED_FAMILIES}
    helpers = [_C_HELPERS["clamp"]]
    if "pli" in methods:
        helpers.append(_C_HELPERS["pli"])
    if methods & set(POLY_METHODS):
        helpers.append(_C_HELPERS["poly"])
    if "constant" in methods:
        helpers.append(_C_HELPERS["constant"])
    tables: list[str] = []
    for family in MODELLED_FAMILIES:
        tables += [*_c_family_tables(model.families[family]), ""]
    locals_and_calls = {
        "gyro.bias_dph": "gyro_bias_dph",
        "gyro.scale_factor_ppm": "gyro_sf_ppm",
        "gyro.misalignment_urad": "gyro_mis_urad",
        "gyro.asymmetry_ppm": "gyro_asym_ppm",
        "gyro.nonlinearity_ppm": "gyro_nonlin_ppm",
        "accel.bias_ug": "accel_bias_ug",
        "accel.scale_factor_ppm": "accel_sf_ppm",
        "accel.misalignment_urad": "accel_mis_urad",
    }
    function = [
        "void fogcal_compensate(float temp_c, const float gyro_dps[3], const float accel_g[3],",
        "                       float gyro_out[3], float accel_out[3])",
        "{",
        "    float gyro_bias_dph[3], gyro_sf_ppm[3], gyro_mis_urad[9], gyro_asym_ppm[3], gyro_nonlin_ppm[3];",
        "    float accel_bias_ug[3], accel_sf_ppm[3], accel_mis_urad[9];",
        "    float gyro_u[3], accel_y[3];",
        "    int i;",
        *(_c_family_call(model.families[f], local) for f, local in locals_and_calls.items()),
        "    for (i = 0; i < 3; ++i) {",
        "        gyro_u[i] = fogcal_rate_input(fogcal_unscale(gyro_dps[i], gyro_bias_dph[i] / 3600.0f, "
        "gyro_sf_ppm[i]),",
        "                                      gyro_asym_ppm[i], gyro_nonlin_ppm[i]);",
        "        accel_y[i] = fogcal_unscale(accel_g[i], accel_bias_ug[i] * 1e-6f, accel_sf_ppm[i]);",
        "    }",
        "    fogcal_unmisalign(gyro_u, gyro_mis_urad, gyro_out);",
        "    fogcal_unmisalign(accel_y, accel_mis_urad, accel_out);",
        "}",
        "",
    ]
    source = "\n".join(
        [
            *banner,
            f'#include "{C_HEADER_NAME}"',
            "",
            f"#define FOGCAL_EXTRAPOLATE_LINEAR {1 if model.extrapolation == 'linear' else 0}",
            "",
            *tables,
            *helpers,
            _C_APPLY,
            *function,
        ]
    )
    return header, source


def export_calibration(calibration: Calibration, fmt: str, out_dir: Path | str) -> list[Path]:
    """Write the compensation of ``calibration`` in ``fmt`` (json, csv or c) into ``out_dir``; the paths."""
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
    directory = Path(out_dir)
    directory.mkdir(parents=True, exist_ok=True)
    files: dict[str, str]
    if fmt == "json":
        files = {JSON_NAME: dumps_calibration(compensation_json(calibration))}
    elif fmt == "csv":
        files = {CSV_NAME: compensation_csv(calibration)}
    else:
        header, source = compensation_c(calibration)
        files = {C_HEADER_NAME: header, C_SOURCE_NAME: source}
    paths = []
    for name, text in files.items():
        path = directory / name
        path.write_text(text, encoding="utf-8", newline="\n")
        paths.append(path)
    return paths
