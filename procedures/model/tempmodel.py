"""Temperature model of the calibration coefficients (docs/fitter.md, §6).

Per coefficient family and element, over the temperatures of the (non-validation) points:

- ``pli``: piecewise-linear interpolation through the nodes (reproduced exactly), ends either clamped
  or extrapolated along the end segment;
- ``poly1``..``poly3``: least-squares polynomials in ``x = (T - centre_c) / scale_c`` (centred and
  scaled over the node range for conditioning), only the degrees that leave at least one degree of
  freedom for leave-one-out (degree <= nodes - 2);
- ``constant``: the 1/σ²-weighted mean (the usual choice for misalignments).

Each has its leave-one-point-out RMS error, a left-out end node predicted under the extrapolation
policy (clamped for every method under ``clamp``). Points measured at the same set point (a closing repeat
of 20 °C) are merged into one node, since two nodes a few hundredths of a degree apart would turn
their noise into a steep PLI segment. With the ``clamp`` policy every method is evaluated at the
temperature clamped to the node range; with ``linear`` PLI extends its end segments and polynomials
are evaluated as they are.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from procedures.coefficients import MODELLED_FAMILIES

FloatArray = NDArray[np.float64]

MISALIGNMENT_FAMILIES: tuple[str, ...] = ("gyro.misalignment_urad", "accel.misalignment_urad")
FAMILY_SHAPES: dict[str, tuple[int, ...]] = {
    family: (3, 3) if family in MISALIGNMENT_FAMILIES else (3,) for family in MODELLED_FAMILIES
}
PolyMethod = Literal["poly1", "poly2", "poly3"]
Method = Literal["pli", PolyMethod, "constant"]
Extrapolation = Literal["clamp", "linear"]
MisalignmentPolicy = Literal["model", "constant"]
POLY_METHODS: tuple[str, ...] = get_args(PolyMethod)
METHODS: tuple[str, ...] = get_args(Method)
# `auto` picks the lowest leave-one-out error among these, in this order on a tie.
AUTO_CANDIDATES: tuple[str, ...] = ("pli", *POLY_METHODS)
METHOD_CHOICES: tuple[str, ...] = (*METHODS, "auto")
EXTRAPOLATIONS: tuple[str, ...] = get_args(Extrapolation)


@dataclass(frozen=True)
class TemperatureModelOptions:
    """How the procedure wants the model built.

    ``methods`` maps a family to one of ``METHOD_CHOICES``; families not named use ``default_method``.
    ``misalignment="constant"`` holds both misalignment families at their weighted mean whatever
    ``methods`` says; ``"model"`` treats them like the rest.
    """

    extrapolation: Extrapolation = "clamp"
    default_method: str = "pli"
    methods: Mapping[str, str] = field(default_factory=dict)
    misalignment: MisalignmentPolicy = "model"

    def __post_init__(self) -> None:
        if self.extrapolation not in EXTRAPOLATIONS:
            raise ValueError(
                f"temperature_model.extrapolation: {self.extrapolation!r} "
                f"is not one of {', '.join(EXTRAPOLATIONS)}"
            )
        if self.misalignment not in ("model", "constant"):
            raise ValueError(
                f"temperature_model.misalignment: {self.misalignment!r} is not one of model, constant"
            )
        for name, choice in [("default_method", self.default_method), *self.methods.items()]:
            if choice not in METHOD_CHOICES:
                raise ValueError(
                    f"temperature_model.{name}: {choice!r} is not one of {', '.join(METHOD_CHOICES)}"
                )
        for family in self.methods:
            if family not in MODELLED_FAMILIES:
                raise ValueError(
                    f"temperature_model.methods: unknown family {family!r}; "
                    f"allowed: {', '.join(MODELLED_FAMILIES)}"
                )

    def choice(self, family: str) -> str:
        if self.misalignment == "constant" and family in MISALIGNMENT_FAMILIES:
            return "constant"
        return self.methods.get(family, self.default_method)


def _as_float_array(value: Any, shape: tuple[int, ...]) -> FloatArray:
    """A JSON value (nested lists, ``None`` for unknown) as a float array with NaN for unknown."""
    if value is None:
        return np.full(shape, np.nan)

    def convert(item: Any) -> Any:
        if isinstance(item, list | tuple):
            return [convert(x) for x in item]
        return math.nan if item is None else float(item)

    array = np.asarray(convert(value), dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"expected an array of shape {shape}, got shape {array.shape}")
    return array


def to_json_array(array: FloatArray) -> Any:
    """Nested lists of floats with ``None`` where the array holds NaN (strict JSON has no NaN)."""
    if array.ndim == 0:
        value = float(array)
        return value if math.isfinite(value) else None
    return [to_json_array(row) for row in array]


def point_family_values(point: Mapping[str, Any], family: str) -> FloatArray:
    """The coefficient ``family`` (e.g. ``gyro.bias_dph``) of a calibration.json point, NaN where null."""
    sensor, key = family.split(".")
    return _as_float_array(point[sensor].get(key), FAMILY_SHAPES[family])


def point_family_sigmas(point: Mapping[str, Any], family: str) -> FloatArray:
    sensor, key = family.split(".")
    sigma = point.get("sigma") or {}
    return _as_float_array((sigma.get(sensor) or {}).get(key), FAMILY_SHAPES[family])


def _pli(nodes_c: FloatArray, table: FloatArray, temps_c: FloatArray, extrapolation: str) -> FloatArray:
    """PLI of ``table`` (n, E) at ``temps_c`` (N,) -> (N, E); nodes come out exactly (``np.interp``)."""
    result = np.empty((temps_c.shape[0], table.shape[1]))
    if nodes_c.shape[0] == 1:
        result[:] = table[0]
        return result
    for e in range(table.shape[1]):
        result[:, e] = np.interp(temps_c, nodes_c, table[:, e])
    if extrapolation == "linear":
        for outside, end, inner in ((temps_c < nodes_c[0], 0, 1), (temps_c > nodes_c[-1], -1, -2)):
            if outside.any():
                slope = (table[end] - table[inner]) / (nodes_c[end] - nodes_c[inner])
                result[outside] = table[end] + (temps_c[outside] - nodes_c[end])[:, None] * slope
    return result


def _vandermonde(x: FloatArray, degree: int) -> FloatArray:
    return np.power.outer(x, np.arange(degree + 1, dtype=np.float64))


def _horner(coefficients: FloatArray, x: FloatArray) -> FloatArray:
    """Σ c_m x^m for coefficients (d+1, E) at x (N,) -> (N, E)."""
    result = np.broadcast_to(coefficients[-1], (x.shape[0], coefficients.shape[1])).copy()
    for row in coefficients[-2::-1]:
        result *= x[:, None]
        result += row
    return result


def _weighted_mean(values: FloatArray, sigmas: FloatArray) -> float:
    positive = np.isfinite(sigmas) & (sigmas > 0)
    if positive.all():
        weights = 1.0 / sigmas**2
        return float(np.sum(weights * values) / np.sum(weights))
    return float(np.mean(values))


@dataclass
class FamilyModel:
    """The model of one family; element arrays are flattened to E = 3 or 9 columns."""

    family: str
    method: str
    extrapolation: str
    nodes_c: FloatArray
    pli_table: FloatArray
    centre_c: float
    scale_c: float
    polynomials: dict[str, FloatArray | None]
    constant: FloatArray
    loo_rms: dict[str, FloatArray | None] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return FAMILY_SHAPES[self.family]

    def available_methods(self) -> tuple[str, ...]:
        return tuple(m for m in METHODS if m in ("pli", "constant") or self.polynomials.get(m) is not None)

    def evaluate(self, temps_c: ArrayLike, method: str | None = None) -> FloatArray:
        """Values at ``temps_c`` (N,) -> (N, 3) or (N, 3, 3); NaN for an element no point determined."""
        flat = self.evaluate_flat(temps_c, method)
        return flat.reshape((flat.shape[0], *self.shape))

    def evaluate_flat(self, temps_c: ArrayLike, method: str | None = None) -> FloatArray:
        """Values at ``temps_c`` (N,) as (N, E), E the number of fitted columns."""
        temps = np.atleast_1d(np.asarray(temps_c, dtype=np.float64))
        method = self.method if method is None else method
        if self.extrapolation == "clamp":
            temps = np.clip(temps, self.nodes_c[0], self.nodes_c[-1])
        if method == "pli":
            flat = _pli(self.nodes_c, self.pli_table, temps, self.extrapolation)
        elif method == "constant":
            flat = np.broadcast_to(self.constant, (temps.shape[0], self.constant.shape[0])).copy()
        elif method in POLY_METHODS:
            coefficients = self.polynomials.get(method)
            if coefficients is None:
                raise ValueError(f"{self.family}: {method} needs more temperature points")
            flat = _horner(coefficients, (temps - self.centre_c) / self.scale_c)
        else:
            raise ValueError(f"{self.family}: unknown method {method!r}; allowed: {', '.join(METHODS)}")
        return flat

    def to_json(self) -> dict[str, Any]:
        def shaped(flat: FloatArray) -> Any:
            return to_json_array(flat.reshape((flat.shape[0], *self.shape)))

        return {
            "method": self.method,
            "nodes_c": [float(t) for t in self.nodes_c],
            "values": shaped(self.pli_table),
            "temperature_centre_c": self.centre_c,
            "temperature_scale_c": self.scale_c,
            "polynomials": {
                name: None if (c := self.polynomials.get(name)) is None else shaped(c)
                for name in POLY_METHODS
            },
            "constant": to_json_array(self.constant.reshape(self.shape)),
            "loo_rms": {
                name: None if (r := self.loo_rms.get(name)) is None else to_json_array(r.reshape(self.shape))
                for name in METHODS
            },
        }

    @classmethod
    def from_json(cls, family: str, obj: Mapping[str, Any], extrapolation: str) -> FamilyModel:
        if family not in MODELLED_FAMILIES:
            raise ValueError(f"temperature_model.families: unknown family {family!r}")
        shape = FAMILY_SHAPES[family]
        size = int(np.prod(shape))
        nodes = np.asarray([float(t) for t in obj["nodes_c"]], dtype=np.float64)
        if nodes.size == 0 or np.any(np.diff(nodes) <= 0):
            raise ValueError(f"temperature_model.families.{family}.nodes_c: must be non-empty and increasing")
        table = _as_float_array(obj["values"], (nodes.size, *shape)).reshape(nodes.size, size)
        polynomials: dict[str, FloatArray | None] = {}
        for degree, name in enumerate(POLY_METHODS, start=1):
            coefficients = (obj.get("polynomials") or {}).get(name)
            polynomials[name] = (
                None
                if coefficients is None
                else _as_float_array(coefficients, (degree + 1, *shape)).reshape(degree + 1, size)
            )
        model = cls(
            family=family,
            method=str(obj["method"]),
            extrapolation=extrapolation,
            nodes_c=nodes,
            pli_table=table,
            centre_c=float(obj["temperature_centre_c"]),
            scale_c=float(obj["temperature_scale_c"]),
            polynomials=polynomials,
            constant=_as_float_array(obj["constant"], shape).reshape(size),
        )
        if model.method not in model.available_methods():
            raise ValueError(f"temperature_model.families.{family}.method: {model.method!r} is not available")
        return model


def _loo_pli(temps: FloatArray, values: FloatArray, extrapolation: str) -> float:
    errors = [
        _pli(np.delete(temps, k), np.delete(values, k)[:, None], temps[k : k + 1], extrapolation)[0, 0]
        - values[k]
        for k in range(temps.size)
    ]
    return float(np.sqrt(np.mean(np.square(errors))))


def _loo_poly(x: FloatArray, values: FloatArray, degree: int, extrapolation: str) -> float:
    """Like PLI's, a left-out end node is predicted by the policy compensation would apply to a model
    of the other nodes: under ``clamp``, at the nearest of them (x is monotonic in T)."""
    errors = []
    for k in range(x.size):
        keep_x, keep_v = np.delete(x, k), np.delete(values, k)
        coefficients = np.asarray(
            np.linalg.lstsq(_vandermonde(keep_x, degree), keep_v, rcond=None)[0], dtype=np.float64
        )
        at = x[k : k + 1]
        if extrapolation == "clamp":
            at = np.clip(at, keep_x.min(), keep_x.max())
        errors.append(_horner(coefficients[:, None], at)[0, 0] - values[k])
    return float(np.sqrt(np.mean(np.square(errors))))


def _loo_constant(values: FloatArray, sigmas: FloatArray) -> float:
    errors = [
        _weighted_mean(np.delete(values, k), np.delete(sigmas, k)) - values[k] for k in range(values.size)
    ]
    return float(np.sqrt(np.mean(np.square(errors))))


def _family_score(loo: FloatArray | None) -> float:
    if loo is None or not np.isfinite(loo).any():
        return math.inf
    return float(np.sqrt(np.nanmean(np.square(loo))))


def fit_family(
    family: str,
    temps_c: FloatArray,
    values: FloatArray,
    sigmas: FloatArray,
    choice: str,
    extrapolation: str,
) -> FamilyModel:
    """Fit every method to nodes ``temps_c`` (n,) increasing, ``values``/``sigmas`` (n, E) NaN = unknown."""
    n_nodes, n_elements = values.shape
    low_c, high_c = float(temps_c[0]), float(temps_c[-1])
    centre_c = 0.5 * (low_c + high_c)
    scale_c = 0.5 * (high_c - low_c) if high_c > low_c else 1.0
    x_all = (temps_c - centre_c) / scale_c
    table = np.full((n_nodes, n_elements), np.nan)
    constant = np.full(n_elements, np.nan)
    degrees = [d for d in (1, 2, 3) if d <= n_nodes - 2]
    polynomials: dict[str, FloatArray | None] = {
        f"poly{d}": (np.full((d + 1, n_elements), np.nan) if d in degrees else None) for d in (1, 2, 3)
    }
    loo: dict[str, FloatArray | None] = {m: np.full(n_elements, np.nan) for m in ("pli", "constant")}
    loo.update({f"poly{d}": (np.full(n_elements, np.nan) if d in degrees else None) for d in (1, 2, 3)})
    for e in range(n_elements):
        known = np.isfinite(values[:, e])
        if not known.any():
            continue
        t_e, v_e, s_e, x_e = temps_c[known], values[known, e], sigmas[known, e], x_all[known]
        # Filling the family's nodes with this element's own PLI leaves the piecewise-linear function
        # unchanged (inside, at clamped ends and along the extended end segments), so one node table
        # serves every element.
        table[:, e] = _pli(t_e, v_e[:, None], temps_c, extrapolation)[:, 0]
        constant[e] = _weighted_mean(v_e, s_e)
        if t_e.size >= 2:
            cast(FloatArray, loo["pli"])[e] = _loo_pli(t_e, v_e, extrapolation)
            cast(FloatArray, loo["constant"])[e] = _loo_constant(v_e, s_e)
        for d in degrees:
            if t_e.size >= d + 1:
                coefficients = np.linalg.lstsq(_vandermonde(x_e, d), v_e, rcond=None)[0]
                cast(FloatArray, polynomials[f"poly{d}"])[:, e] = coefficients
            if t_e.size >= d + 2:
                cast(FloatArray, loo[f"poly{d}"])[e] = _loo_poly(x_e, v_e, d, extrapolation)
    if choice == "auto":
        method = min(AUTO_CANDIDATES, key=lambda m: _family_score(loo[m]))
    elif choice in POLY_METHODS and polynomials[choice] is None:
        raise ValueError(
            f"temperature_model.methods.{family}: {choice} needs at least {int(choice[-1]) + 2} "
            f"temperature points, have {n_nodes}"
        )
    else:
        method = choice
    return FamilyModel(
        family=family,
        method=method,
        extrapolation=extrapolation,
        nodes_c=temps_c.copy(),
        pli_table=table,
        centre_c=centre_c,
        scale_c=scale_c,
        polynomials=polynomials,
        constant=constant,
        loo_rms=loo,
    )


def merge_nodes(
    points: Sequence[Mapping[str, Any]], family: str
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(temps (n,), values (n, E), sigmas (n, E)): one node per set point, increasing in temperature.

    Repeats of a set point average their temperatures and values; σ of the mean is √(Σσ²)/m.
    """
    size = int(np.prod(FAMILY_SHAPES[family]))
    groups: dict[float, list[Mapping[str, Any]]] = {}
    for point in points:
        groups.setdefault(float(point["setpoint_c"]), []).append(point)
    rows = []
    for members in groups.values():
        temps = np.array([float(p["imu_temperature_c"]) for p in members])
        values = np.array([point_family_values(p, family).reshape(size) for p in members])
        sigmas = np.array([point_family_sigmas(p, family).reshape(size) for p in members])
        with np.errstate(invalid="ignore"):
            count = np.sum(np.isfinite(values), axis=0)
            mean_value = np.where(count > 0, np.nansum(values, axis=0) / np.maximum(count, 1), np.nan)
            sigma = np.sqrt(np.sum(np.square(sigmas), axis=0)) / len(members)
        rows.append((float(np.mean(temps)), mean_value, sigma))
    rows.sort(key=lambda row: row[0])
    temps_c = np.array([row[0] for row in rows])
    if np.any(np.diff(temps_c) <= 0):
        raise ValueError(
            "points: two set points have the same IMU temperature; the model needs distinct ones"
        )
    return temps_c, np.array([row[1] for row in rows]), np.array([row[2] for row in rows])


@dataclass
class TemperatureModel:
    """The model of every family; ``evaluate`` is vectorised over temperatures."""

    extrapolation: str
    families: dict[str, FamilyModel]

    @classmethod
    def fit(
        cls, points: Sequence[Mapping[str, Any]], options: TemperatureModelOptions | None = None
    ) -> TemperatureModel:
        """Fit from calibration.json point dicts; validation points are left out here."""
        options = options or TemperatureModelOptions()
        model_points = [p for p in points if not p.get("validation", False)]
        if not model_points:
            raise ValueError(
                "points: no non-validation temperature point to build the temperature model from"
            )
        families = {}
        for family in MODELLED_FAMILIES:
            temps_c, values, sigmas = merge_nodes(model_points, family)
            families[family] = fit_family(
                family, temps_c, values, sigmas, options.choice(family), options.extrapolation
            )
        return cls(options.extrapolation, families)

    def evaluate(self, family: str, temps_c: ArrayLike, method: str | None = None) -> FloatArray:
        """``family`` at ``temps_c`` (N,) -> (N, 3) or (N, 3, 3), by the family's method unless given."""
        try:
            model = self.families[family]
        except KeyError:
            raise ValueError(f"unknown family {family!r}; allowed: {', '.join(MODELLED_FAMILIES)}") from None
        return model.evaluate(temps_c, method)

    def validation_error(
        self, points: Sequence[Mapping[str, Any]]
    ) -> dict[str, dict[str, FloatArray | None]]:
        """Per family and method: RMS over ``points`` of (model − point value), per element."""
        result: dict[str, dict[str, FloatArray | None]] = {}
        if not points:
            return result
        temps = np.array([float(p["imu_temperature_c"]) for p in points])
        for family, model in self.families.items():
            observed = np.array([point_family_values(p, family) for p in points])
            per_method: dict[str, FloatArray | None] = {}
            for method in METHODS:
                if method not in model.available_methods():
                    per_method[method] = None
                    continue
                error = model.evaluate(temps, method) - observed
                with np.errstate(invalid="ignore"):
                    count = np.sum(np.isfinite(error), axis=0)
                    per_method[method] = np.where(
                        count > 0, np.sqrt(np.nansum(np.square(error), axis=0) / np.maximum(count, 1)), np.nan
                    )
            result[family] = per_method
        return result

    def families_json(self) -> dict[str, Any]:
        return {family: model.to_json() for family, model in self.families.items()}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> TemperatureModel:
        """From the ``temperature_model`` object of calibration.json."""
        extrapolation = str(obj.get("extrapolation", "clamp"))
        if extrapolation not in EXTRAPOLATIONS:
            raise ValueError(
                f"temperature_model.extrapolation: {extrapolation!r} "
                f"is not one of {', '.join(EXTRAPOLATIONS)}"
            )
        families_obj = obj.get("families") or {}
        missing = [f for f in MODELLED_FAMILIES if f not in families_obj]
        if missing:
            raise ValueError(f"temperature_model.families: missing {', '.join(missing)}")
        return cls(
            extrapolation,
            {
                family: FamilyModel.from_json(family, families_obj[family], extrapolation)
                for family in MODELLED_FAMILIES
            },
        )
