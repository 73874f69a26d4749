"""Exports: the generated C compiles warning-free and agrees with the Python compensation, which on the
simulated world leaves under 5 ppm of scale-factor error; CSV and JSON."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from procedures.coefficients import MODELLED_FAMILIES
from procedures.estimate.earth import up_in_body, vertical_earth_rate_dps
from procedures.estimate.fit import fit_point
from procedures.model.calibration import assemble_calibration
from procedures.model.calibration_json import Calibration
from procedures.model.compensate import Compensator
from procedures.model.export import export_calibration
from procedures.model.tempmodel import TemperatureModelOptions
from simulators.scenario import Scenario, ScenarioPlan, station_info
from simulators.truth import parse_truth
from simulators.world import World
from tests.procedures.calpoints import campaign_points
from tests.procedures.conftest import EPOCH_NS
from tests.procedures.estimate.test_fit_recovery import NOISE_FREE_TRUTH

DRIVER = r"""
#include <stdio.h>
#include "fogcal_calibration.h"

int main(int argc, char **argv)
{
    FILE *in;
    FILE *out;
    float sample[7], result[6];
    if (argc != 3) {
        return 2;
    }
    in = fopen(argv[1], "rb");
    out = fopen(argv[2], "wb");
    if (in == NULL || out == NULL) {
        return 3;
    }
    /* Native floats: temperature, gyro[3], accel[3] in; gyro[3], accel[3] out. */
    while (fread(sample, sizeof(float), 7, in) == 7) {
        fogcal_compensate(sample[0], &sample[1], &sample[4], &result[0], &result[3]);
        if (fwrite(result, sizeof(float), 6, out) != 6) {
            return 4;
        }
    }
    fclose(in);
    fclose(out);
    return 0;
}
"""

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")

CONFIGURATIONS = {
    "pli-clamp": TemperatureModelOptions(),
    "mixed-linear": TemperatureModelOptions(
        extrapolation="linear",
        methods={"gyro.bias_dph": "poly3", "accel.bias_ug": "poly2", "gyro.scale_factor_ppm": "poly1"},
        misalignment="constant",
    ),
}


def _calibration(options: TemperatureModelOptions) -> dict[str, Any]:
    points = campaign_points()
    for point in points:
        point["accel"]["misalignment_urad"][2][1] = None
    return assemble_calibration(
        points,
        imu={"model": "SIM-FOG */ 100", "serial": "SN-0042"},
        station={"latitude_deg": 30.5, "height_m": 50.0, "gravity_mps2": 9.79345},
        procedure={"name": "full_temperature_tripartite", "sha256": "ab" * 32},
        campaign={"start_ns": 1_767_225_600_000_000_000, "end_ns": 1_767_312_000_000_000_000},
        software_version="0.1.0",
        temperature_model=options,
    )


def _run_c(calibration: Calibration, tmp_path: Path, samples: np.ndarray) -> np.ndarray:
    """The exported C compiled warning-free and run on ``samples`` (N, 7: temperature, gyro, accel),
    which should be float32 values already."""
    _, source = export_calibration(calibration, "c", tmp_path)
    (tmp_path / "driver.c").write_text(DRIVER)
    binary = tmp_path / "driver"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-O2",
            "-o",
            str(binary),
            str(tmp_path / "driver.c"),
            str(source),
            "-I",
            str(tmp_path),
        ],
        check=True,
        capture_output=True,
    )
    inputs = tmp_path / "samples.f32"
    samples.astype(np.float32).tofile(inputs)
    results = tmp_path / "results.f32"
    subprocess.run([str(binary), str(inputs), str(results)], check=True, timeout=60)
    c_out = np.fromfile(results, dtype=np.float32).astype(np.float64).reshape(-1, 6)
    assert c_out.shape == (samples.shape[0], 6)
    return c_out


@needs_gcc
@pytest.mark.parametrize("configuration", sorted(CONFIGURATIONS))
def test_c_export_compiles_and_matches_python(tmp_path: Path, configuration: str) -> None:
    calibration = _calibration(CONFIGURATIONS[configuration])
    header, source = export_calibration(calibration, "c", tmp_path)
    assert "SN-0042" in header.read_text() and "ab" * 32 in source.read_text()
    rng = np.random.default_rng(11)
    n = 10_000
    temps = rng.uniform(-40.0, 80.0, n).astype(np.float32).astype(np.float64)
    gyro = rng.uniform(-300.0, 300.0, (n, 3)).astype(np.float32).astype(np.float64)
    accel = rng.uniform(-3.0, 3.0, (n, 3)).astype(np.float32).astype(np.float64)
    c_out = _run_c(calibration, tmp_path, np.column_stack([temps, gyro, accel]))
    gyro_py, accel_py = Compensator.from_calibration(calibration).compensate(gyro, accel, temps)
    for c_vectors, py_vectors in ((c_out[:, :3], gyro_py), (c_out[:, 3:], accel_py)):
        error = np.linalg.norm(c_vectors - py_vectors, axis=1)
        assert np.all(error <= 1e-6 * np.linalg.norm(py_vectors, axis=1))


def test_json_export_is_flat_and_evaluates_like_the_model(tmp_path: Path) -> None:
    calibration = _calibration(CONFIGURATIONS["mixed-linear"])
    (path,) = export_calibration(calibration, "json", tmp_path)
    flat = json.loads(path.read_text())
    assert flat["format"] == "fogcal-compensation/1"
    assert flat["extrapolation"] == "linear"
    assert flat["uncompensated"] == ["accel.misalignment_urad[2][1]"]
    compensator = Compensator.from_calibration(calibration)
    t = np.array([47.3])
    bias = flat["families"]["gyro.bias_dph"]
    x = (t[0] - bias["centre_c"]) / bias["scale_c"]
    value = sum(np.array(c) * x**m for m, c in enumerate(bias["coefficients"]))
    assert np.allclose(value, compensator.model.evaluate("gyro.bias_dph", t)[0], rtol=1e-12)
    sf = flat["families"]["accel.scale_factor_ppm"]
    expected = [np.interp(20.0, sf["nodes_c"], np.array(sf["values"])[:, i]) for i in range(3)]
    assert np.allclose(expected, compensator.model.evaluate("accel.scale_factor_ppm", [20.0])[0], rtol=1e-12)
    misalignment = flat["families"]["gyro.misalignment_urad"]
    assert misalignment["method"] == "constant" and len(misalignment["value"]) == 9


def test_csv_export_has_one_row_per_node_and_element(tmp_path: Path) -> None:
    calibration = _calibration(CONFIGURATIONS["mixed-linear"])
    (path,) = export_calibration(calibration, "csv", tmp_path)
    rows = list(csv.DictReader(path.read_text().splitlines()))
    assert list(rows[0]) == [
        "family",
        "method",
        "kind",
        "index",
        "temperature_c",
        "centre_c",
        "scale_c",
        "element",
        "value",
    ]
    counts = {family: sum(r["family"] == family for r in rows) for family in MODELLED_FAMILIES}
    # poly3 (4 coeff × 3), poly1 (2 × 3), constant (9), pli (5 nodes × 3) twice, poly2 (3 × 3),
    # pli (5 × 3), constant (9)
    assert counts == {
        "gyro.bias_dph": 12,
        "gyro.scale_factor_ppm": 6,
        "gyro.misalignment_urad": 9,
        "gyro.asymmetry_ppm": 15,
        "gyro.nonlinearity_ppm": 15,
        "accel.bias_ug": 9,
        "accel.scale_factor_ppm": 15,
        "accel.misalignment_urad": 9,
    }
    node = next(r for r in rows if r["family"] == "accel.scale_factor_ppm" and r["index"] == "2")
    model = calibration.temperature_model.families.accel_scale_factor_ppm
    assert float(node["temperature_c"]) == model.nodes_c[2]
    assert float(node["value"]) == model.values[2].root["xyz".index(node["element"])]


def test_unknown_format_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not one of json, csv, c"):
        export_calibration(_calibration(TemperatureModelOptions()), "xml", tmp_path)


@needs_gcc
def test_compensation_leaves_under_5_ppm_of_scale_factor_error_at_every_rate(tmp_path: Path) -> None:
    """Issue 13's acceptance: a noise-free point of the simulated world (asymmetry 100/−60/80 ppm,
    nonlinearity 200/150/−120 ppm) fitted and compensated, in Python and in the compiled C."""
    world = World(parse_truth(NOISE_FREE_TRUTH, name="noise_free"), 1, EPOCH_NS)
    plan = ScenarioPlan(setpoints_c=(20.0,), soak_s=60.0, restabilise_s=1.0, static_hold_s=20.0)
    point = Scenario(world, plan).run_point(0, 20.0)
    station = station_info(world)
    result = fit_point(point.segments, station, index=0, setpoint_c=20.0)
    calibration = assemble_calibration(
        [result.to_json()],
        imu={"model": "SIM-FOG", "serial": "0001"},
        station=station,
        procedure={"name": "full_temperature_tripartite", "sha256": "0" * 64},
        campaign={"start_ns": point.start_ns, "end_ns": point.end_ns},
        software_version="test",
    )
    compensator = Compensator.from_calibration(calibration)
    assert compensator.uncompensated == ()
    imu_by_segment = {s.record.segment_id: s.imu for s in point.segments}
    windows = [m for m in result.segment_means if m.record.kind == "rate"]
    assert sorted({abs(round(m.rate_dps)) for m in windows}) == [10, 50, 100]
    imu = [
        imu_by_segment[m.record.segment_id].window(m.window_start_ns - 1, m.window_end_ns) for m in windows
    ]
    samples = np.vstack([np.column_stack([i.temperature_c, i.gyro_dps, i.accel_g]) for i in imu])
    samples = samples.astype(np.float32).astype(np.float64)
    python_gyro, _ = compensator.compensate(samples[:, 1:4], samples[:, 4:], samples[:, 0])
    c_gyro = _run_c(calibration, tmp_path, samples)[:, :3]
    assert np.all(np.abs(c_gyro - python_gyro) <= 2e-7 * np.linalg.norm(python_gyro, axis=1)[:, None] + 1e-9)

    # Whole revolutions: the horizontal Earth rate averages out of each window's mean input.
    vertical_dps = vertical_earth_rate_dps(station.latitude_deg)
    bounds = np.cumsum([0] + [len(i) for i in imu])
    for k, mean in enumerate(windows):
        expected = up_in_body(mean.record.pose) * (mean.rate_dps + vertical_dps)
        for name, gyro in (("python", python_gyro), ("c", c_gyro)):
            residual = gyro[bounds[k] : bounds[k + 1]].mean(axis=0) - expected
            error_ppm = float(np.linalg.norm(residual)) / abs(mean.rate_dps) * 1e6
            assert error_ppm < 5.0, f"{name} {mean.record.segment_id}: {error_ppm:.3f} ppm"
