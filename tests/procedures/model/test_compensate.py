"""Compensation: exact inverse of the error model at each sample's temperature."""

from __future__ import annotations

import numpy as np
import pytest

from procedures.model.calibration import assemble_calibration
from procedures.model.compensate import Compensator, rate_input
from procedures.model.tempmodel import TemperatureModel, TemperatureModelOptions
from tests.procedures.calpoints import campaign_points

OPTIONS = TemperatureModelOptions(
    methods={"gyro.bias_dph": "poly3", "accel.scale_factor_ppm": "poly2"}, misalignment="constant"
)


def _forward(model: TemperatureModel, omega_dps, accel_g, temps_c):
    """The world's model one sample at a time: u = (I+E)ω_in,
    ω_out = D + K(1 + asym/2·sgn u + nonlin·|u|/100)·u per axis, a_out = A0 + Ka(I+M)a_in."""
    gyro_out, accel_out = [], []
    for w, a, t in zip(omega_dps, accel_g, temps_c, strict=True):
        d = model.evaluate("gyro.bias_dph", [t])[0] / 3600.0
        k = 1.0 + model.evaluate("gyro.scale_factor_ppm", [t])[0] * 1e-6
        e = model.evaluate("gyro.misalignment_urad", [t])[0] * 1e-6
        asym = model.evaluate("gyro.asymmetry_ppm", [t])[0] * 1e-6
        nonlin = model.evaluate("gyro.nonlinearity_ppm", [t])[0] * 1e-6
        a0 = model.evaluate("accel.bias_ug", [t])[0] * 1e-6
        ka = 1.0 + model.evaluate("accel.scale_factor_ppm", [t])[0] * 1e-6
        m = model.evaluate("accel.misalignment_urad", [t])[0] * 1e-6
        u = (np.eye(3) + e) @ w
        gyro_out.append(d + k * (1.0 + asym / 2.0 * np.sign(u) + nonlin * np.abs(u) / 100.0) * u)
        accel_out.append(a0 + np.diag(ka) @ (np.eye(3) + m) @ a)
    return np.array(gyro_out), np.array(accel_out)


@pytest.mark.parametrize("temperature_kind", ["distinct", "quantised", "constant"])
def test_compensation_inverts_the_forward_model(temperature_kind: str) -> None:
    model = TemperatureModel.fit(campaign_points(), OPTIONS)
    rng = np.random.default_rng(7)
    n = 1000
    temps = {
        "distinct": rng.uniform(-30.0, 70.0, n),
        "quantised": np.round(rng.uniform(-30.0, 70.0, n) / 0.25) * 0.25,
        "constant": np.full(n, 21.37),
    }[temperature_kind]
    omega_in = rng.uniform(-200.0, 200.0, (n, 3))
    accel_in = rng.uniform(-2.0, 2.0, (n, 3))
    gyro_out, accel_out = _forward(model, omega_in, accel_in, temps)
    gyro_back, accel_back = Compensator(model).compensate(gyro_out, accel_out, temps)
    assert np.allclose(gyro_back, omega_in, rtol=0, atol=1e-11)
    assert np.allclose(accel_back, accel_in, rtol=0, atol=1e-13)


def test_blocks_and_unsorted_temperatures_give_the_per_sample_answer() -> None:
    compensator = Compensator(TemperatureModel.fit(campaign_points()))
    rng = np.random.default_rng(8)
    n = 70_000  # more than one block
    temps = np.round(20.0 + 3.0 * np.sin(np.arange(n) / 5000.0) + rng.normal(0, 0.01, n), 2)
    gyro = rng.normal(0, 50, (n, 3))
    accel = rng.normal(0, 1, (n, 3))
    gyro_out, accel_out = compensator.compensate(gyro, accel, temps)
    picks = rng.choice(n, 200, replace=False)
    c = compensator.coefficients(temps[picks])
    u = rate_input(
        (gyro[picks] - c.gyro_bias_dps) / c.gyro_scale, c.gyro_half_asymmetry, c.gyro_nonlinearity_per_dps
    )
    expected = np.einsum("nij,nj->ni", c.gyro_misalignment_inverse, u)
    assert np.allclose(gyro_out[picks], expected, rtol=0, atol=1e-12)
    assert np.allclose(
        accel_out[picks],
        np.einsum("nij,nj->ni", c.accel_inverse, accel[picks] - c.accel_bias_g),
        rtol=0,
        atol=1e-14,
    )
    reference = np.linalg.solve(np.linalg.inv(c.gyro_misalignment_inverse), u[:, :, None])[:, :, 0]
    assert np.allclose(gyro_out[picks], reference, rtol=0, atol=1e-11)


def test_from_calibration_json_and_nominal_for_undetermined_elements() -> None:
    points = campaign_points()
    for point in points:
        point["accel"]["bias_ug"][2] = None
        point["gyro"]["misalignment_urad"][1][0] = None
    calibration = assemble_calibration(
        points,
        imu={"model": "SIM-FOG", "serial": "0001"},
        station={"latitude_deg": 30.5, "height_m": 50.0, "gravity_mps2": 9.79345},
        procedure={"name": "full_temperature_tripartite", "sha256": "0" * 64},
        campaign={"start_ns": 0, "end_ns": 1},
        software_version="test",
    )
    compensator = Compensator.from_calibration(calibration)
    assert compensator.uncompensated == ("gyro.misalignment_urad[1][0]", "accel.bias_ug[2]")
    coefficients = compensator.coefficients([25.0])
    assert coefficients.accel_bias_g[0, 2] == 0.0
    assert np.isfinite(coefficients.gyro_misalignment_inverse).all()


def test_bad_shapes_are_rejected() -> None:
    compensator = Compensator(TemperatureModel.fit(campaign_points()))
    with pytest.raises(ValueError, match=r"need gyro_dps \(N,3\)"):
        compensator.compensate(np.zeros((4, 3)), np.zeros((4, 2)), np.zeros(4))
