"""Apply the temperature-compensated error model to IMU samples (docs/fitter.md, §7).

    ω_in = (I+E)⁻¹ r⁻¹(K⁻¹(ω_out − D)),   a_in = (Ka(I+M))⁻¹(a_out − A0)   at each sample's temperature,

r the gyro's rate-dependent scale factor per axis, r(u) = (1 + asym/2·sgn u + nonlin·|u|/100)·u, the
fitter's model (docs/fitter.md, §3). Units: gyro °/s in and out (D in °/h), accelerometer g in and out
(A0 in µg); K = 1 + scale_factor_ppm·1e-6, asymmetry and nonlinearity ·1e-6, E and M in µrad.

Speed without approximation: an IMU's temperature is quantised and changes slowly, so a block of
samples holds few distinct temperature values. The model and the 3×3 inverses are evaluated exactly
at each distinct value (runs of equal values found first, then ``np.unique`` over the runs), and every
sample is corrected with the coefficients of its own temperature — the same numbers as a per-sample
evaluation, at the cost of a few gathers and a 3×3 product per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from procedures.model.calibration_json import Calibration
from procedures.model.tempmodel import TemperatureModel

FloatArray = NDArray[np.float64]

# Samples per block: keeps the gathered per-sample matrices in cache.
_BLOCK = 1 << 15


def _element_names(family: str, array: FloatArray) -> list[str]:
    if array.ndim == 1:
        return [f"{family}[{i}]" for i in range(3) if not np.isfinite(array[i])]
    return [
        f"{family}[{i}][{j}]" for i in range(3) for j in range(3) if i != j and not np.isfinite(array[i, j])
    ]


@dataclass(frozen=True)
class Coefficients:
    """The model at U temperatures in the units compensation works in."""

    gyro_bias_dps: FloatArray  # D (U,3)
    gyro_scale: FloatArray  # K (U,3)
    gyro_half_asymmetry: FloatArray  # asym/2 (U,3)
    gyro_nonlinearity_per_dps: FloatArray  # nonlin/100 (U,3), per °/s of |u|
    gyro_misalignment_inverse: FloatArray  # (I+E)⁻¹ (U,3,3)
    accel_bias_g: FloatArray  # A0 (U,3)
    accel_inverse: FloatArray  # (Ka(I+M))⁻¹ (U,3,3)


class Compensator:
    """Corrects gyro and accelerometer samples with a :class:`TemperatureModel` (``model``, with the
    nominal value in place of every undetermined element).

    An element that no point determined (null throughout the model) is compensated with its nominal
    value (zero bias, zero ppm, zero misalignment) and named in ``uncompensated``.
    """

    def __init__(self, model: TemperatureModel) -> None:
        probe = np.array([model.families["gyro.bias_dph"].nodes_c[0]])
        missing: list[str] = []
        for family in model.families:
            missing += _element_names(family, model.evaluate(family, probe)[0])
        self.uncompensated: tuple[str, ...] = tuple(missing)
        self.model = TemperatureModel(
            model.extrapolation,
            {
                family: replace(
                    family_model,
                    pli_table=np.nan_to_num(family_model.pli_table, nan=0.0),
                    polynomials={
                        name: None if c is None else np.nan_to_num(c, nan=0.0)
                        for name, c in family_model.polynomials.items()
                    },
                    constant=np.nan_to_num(family_model.constant, nan=0.0),
                )
                for family, family_model in model.families.items()
            },
        )

    @classmethod
    def from_calibration(cls, calibration: Calibration) -> Compensator:
        """From a calibration's ``temperature_model``."""
        return cls(TemperatureModel.from_json(calibration.temperature_model.model_dump(by_alias=True)))

    def coefficients(self, temps_c: ArrayLike) -> Coefficients:
        """The model at ``temps_c`` (U,)."""
        temps = np.atleast_1d(np.asarray(temps_c, dtype=np.float64))
        evaluate = self.model.evaluate
        accel_scale = 1.0 + evaluate("accel.scale_factor_ppm", temps) * 1e-6
        # (Ka(I+M))⁻¹ = (I+M)⁻¹ Ka⁻¹: scale the columns of the inverse of I+M by 1/Ka.
        accel_inverse = (
            _inverse3(np.eye(3) + evaluate("accel.misalignment_urad", temps) * 1e-6) / accel_scale[:, None, :]
        )
        return Coefficients(
            gyro_bias_dps=evaluate("gyro.bias_dph", temps) / 3600.0,
            gyro_scale=1.0 + evaluate("gyro.scale_factor_ppm", temps) * 1e-6,
            gyro_half_asymmetry=evaluate("gyro.asymmetry_ppm", temps) * 0.5e-6,
            gyro_nonlinearity_per_dps=evaluate("gyro.nonlinearity_ppm", temps) * 1e-8,
            gyro_misalignment_inverse=_inverse3(np.eye(3) + evaluate("gyro.misalignment_urad", temps) * 1e-6),
            accel_bias_g=evaluate("accel.bias_ug", temps) * 1e-6,
            accel_inverse=accel_inverse,
        )

    def compensate(
        self, gyro_dps: ArrayLike, accel_g: ArrayLike, temperature_c: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Compensated (gyro °/s (N,3), accel g (N,3)) for samples (N,3), (N,3) at temperatures (N,)."""
        gyro = np.asarray(gyro_dps, dtype=np.float64)
        accel = np.asarray(accel_g, dtype=np.float64)
        temps = np.asarray(temperature_c, dtype=np.float64)
        n = temps.shape[0] if temps.ndim == 1 else -1
        if temps.ndim != 1 or gyro.shape != (n, 3) or accel.shape != (n, 3):
            raise ValueError(
                f"compensate: need gyro_dps (N,3), accel_g (N,3), temperature_c (N,); "
                f"got {gyro.shape}, {accel.shape}, {temps.shape}"
            )
        gyro_out = np.empty_like(gyro)
        accel_out = np.empty_like(accel)
        for start in range(0, n, _BLOCK):
            stop = min(start + _BLOCK, n)
            block_temps = temps[start:stop]
            run_starts = np.flatnonzero(np.concatenate(([True], block_temps[1:] != block_temps[:-1])))
            distinct, run_code = np.unique(block_temps[run_starts], return_inverse=True)
            code = np.repeat(run_code, np.diff(np.append(run_starts, stop - start)))
            c = self.coefficients(distinct)
            rate_inputs = [
                rate_input(
                    (gyro[start:stop, j] - c.gyro_bias_dps[:, j].take(code)) / c.gyro_scale[:, j].take(code),
                    c.gyro_half_asymmetry[:, j].take(code),
                    c.gyro_nonlinearity_per_dps[:, j].take(code),
                )
                for j in range(3)
            ]
            _apply(rate_inputs, c.gyro_misalignment_inverse, code, gyro_out[start:stop])
            centred = [accel[start:stop, j] - c.accel_bias_g[:, j].take(code) for j in range(3)]
            _apply(centred, c.accel_inverse, code, accel_out[start:stop])
        return gyro_out, accel_out


def rate_input(
    scaled: FloatArray, half_asymmetry: FloatArray, nonlinearity_per_dps: FloatArray
) -> FloatArray:
    """u from z = (1 + h·sgn u + n·|u|)·u, elementwise (z the output less bias over K).

    sgn u = sgn z, and |u| is the positive root of n·|u|² + b·|u| − |z| = 0 with b = 1 + h·sgn z, written
    2|z|/(b + √(b² + 4n|z|)) so that it does not cancel as n → 0 (where it is |z|/b). Exact while the
    model is monotonic, |u| < b/(2|n|): 5·10⁵ °/s at a nonlinearity of −100 ppm.
    """
    sign = np.sign(scaled)
    magnitude = np.abs(scaled)
    b = 1.0 + half_asymmetry * sign
    root: FloatArray = 2.0 * magnitude / (b + np.sqrt(b * b + 4.0 * nonlinearity_per_dps * magnitude))
    return sign * root


def _inverse3(matrix: FloatArray) -> FloatArray:
    """Inverses of (U,3,3) matrices by cofactors: exact to rounding, and much faster than a LAPACK call
    per matrix for many small ones."""
    a, b, c = matrix[:, 0, 0], matrix[:, 0, 1], matrix[:, 0, 2]
    d, e, f = matrix[:, 1, 0], matrix[:, 1, 1], matrix[:, 1, 2]
    g, h, i = matrix[:, 2, 0], matrix[:, 2, 1], matrix[:, 2, 2]
    inverse = np.empty_like(matrix)
    inverse[:, 0, 0] = e * i - f * h
    inverse[:, 1, 0] = f * g - d * i
    inverse[:, 2, 0] = d * h - e * g
    inverse[:, 0, 1] = c * h - b * i
    inverse[:, 1, 1] = a * i - c * g
    inverse[:, 2, 1] = b * g - a * h
    inverse[:, 0, 2] = b * f - c * e
    inverse[:, 1, 2] = c * d - a * f
    inverse[:, 2, 2] = a * e - b * d
    determinant = a * inverse[:, 0, 0] + b * inverse[:, 1, 0] + c * inverse[:, 2, 0]
    inverse /= determinant[:, None, None]
    return inverse


def _apply(columns: list[FloatArray], inverse: FloatArray, code: NDArray[np.intp], out: FloatArray) -> None:
    """out[n] = inverse[code[n]] @ (columns[0][n], columns[1][n], columns[2][n]), by columns (1-D gathers
    are several times faster than gathering (n,3,3) matrices for einsum)."""
    inverse_columns = inverse.reshape(-1, 9).T
    for i in range(3):
        row = inverse_columns[3 * i].take(code)
        row *= columns[0]
        for j in (1, 2):
            term = inverse_columns[3 * i + j].take(code)
            term *= columns[j]
            row += term
        out[:, i] = row
