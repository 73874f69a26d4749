"""The calibration report (orchestrator/report/) on a synthetic campaign directory."""

from __future__ import annotations

import json
import math
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from orchestrator.campaign_dir import CampaignDir
from orchestrator.journal import Event
from orchestrator.report import render_report, write_report
from orchestrator.report.format import FAMILY_TITLES
from orchestrator.report.load import Series
from orchestrator.report.page import noise_line
from orchestrator.report.plots import thin, truth_curve
from orchestrator.report.timeline import campaign_stops
from procedures.coefficients import MODELLED_FAMILIES
from tests.orchestrator.report_campaign import EPOCH_NS, NS_PER_S, build_campaign, truth_yaml
from tests.procedures.calpoints import campaign_points

SECTIONS = (
    "summary",
    "checks",
    "temperature-model",
    "points",
    "validation",
    "coefficient-plots",
    "residuals",
    "timeline",
    "noise",
    "integrity",
)
COEFFICIENT_PLOTS = tuple("plot-" + f.replace(".", "-").replace("_", "-") for f in MODELLED_FAMILIES)
PLOTS = (*COEFFICIENT_PLOTS, "plot-residual-gyro", "plot-residual-accel", "plot-timeline", "plot-allan")


class _Page(HTMLParser):
    """Element ids, images, external references and the per-point table cells of a report."""

    def __init__(self) -> None:
        super().__init__()
        self.ids: set[str] = set()
        self.images: dict[str, str] = {}
        self.external: list[str] = []
        self.tags: set[str] = set()
        self.cells: list[dict[str, Any]] = []
        self._figure: str | None = None
        self._point: int | None = None
        self._row: str | None = None
        self._cell: dict[str, Any] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        self.tags.add(tag)
        if "id" in a:
            self.ids.add(a["id"])
        for key in ("src", "href"):
            if key in a and not a[key].startswith(("data:", "#")):
                self.external.append(a[key])
        if tag == "figure":
            self._figure = a.get("id")
        if tag == "img" and self._figure:
            self.images[self._figure] = a["src"]
        if tag == "table" and "coefficients" in a.get("class", ""):
            self._point = int(a["data-point"])
        if tag == "tr" and self._point is not None:
            self._row = a.get("data-name")
        if tag == "td" and self._row is not None and "data-field" in a:
            self._cell = {
                "point": self._point,
                "name": self._row,
                "field": a["data-field"],
                "value": a.get("data-value"),
                "text": "",
            }

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell["text"] += data

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._cell is not None:
            self.cells.append(self._cell)
            self._cell = None
        if tag == "table":
            self._point = None
            self._row = None
        if tag == "figure":
            self._figure = None


def parse(html: str) -> _Page:
    page = _Page()
    page.feed(html)
    return page


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    directory = tmp_path_factory.mktemp("campaign")
    calibration = build_campaign(directory)
    return directory, calibration


@pytest.fixture(scope="module")
def page(campaign: tuple[Path, dict[str, Any]]) -> tuple[str, _Page]:
    html = render_report(campaign[0])
    return html, parse(html)


def test_every_section_and_plot_is_present_and_inline(page: tuple[str, _Page]) -> None:
    html, parsed = page
    assert set(SECTIONS) <= parsed.ids
    assert set(PLOTS) <= set(parsed.images)
    for src in parsed.images.values():
        assert src.startswith("data:image/png;base64,") and len(src) > 5000
    assert parsed.external == []
    assert not {"script", "link", "iframe"} & parsed.tags
    assert "http://" not in html and "https://" not in html


def test_summary_names_imu_station_equipment_and_hashes(page: tuple[str, _Page]) -> None:
    html = page[0]
    for text in (
        "TEST-FOG",
        "SN-42",
        "test bench 3",
        "CH-7",
        "TB-9",
        "FX-1",
        "A. Operator",
        "quick",
        "2026-01-01 00:00:00 UTC",
        "0" * 64,
        "1" * 64,
        "fogcal 0.1.0",
    ):
        assert text in html
    # The files on disk are not the ones the journal hashed: the report says so.
    assert "procedure.yaml now hashes to" in html and "station.yaml now hashes to" in html
    assert "PASS" in html and "set by the procedure: PLI (the default" in html


def _element(container: Any, name: str) -> Any:
    family, *indices = re.findall(r"^[a-z_.]+|\d+", name)
    item = container
    for part in family.split("."):
        item = (item or {}).get(part)
    for i in indices:
        item = None if item is None else item[int(i)]
    return item


def test_every_number_in_the_point_tables_equals_calibration_json(
    campaign: tuple[Path, dict[str, Any]], page: tuple[str, _Page]
) -> None:
    _, calibration = campaign
    cells = page[1].cells
    sources = {"value": "", "sigma": "sigma", "expanded_uncertainty_k2": "expanded_uncertainty_k2"}
    compared = 0
    for point in calibration["points"]:
        by_key = {(c["name"], c["field"]): c for c in cells if c["point"] == point["index"]}
        names = {name for name, _field in by_key}
        for name in names:
            for field, where in sources.items():
                expected = _element(point.get(where) if where else point, name)
                cell = by_key[(name, field)]
                if expected is None:
                    assert cell["value"] is None
                    continue
                shown = float(cell["value"])
                assert shown == expected, (point["index"], name, field)
                text = cell["text"].strip()
                decimals = len(text.split(".")[1]) if "." in text and "e" not in text else 0
                assert abs(float(text) - expected) <= 0.5 * 10**-decimals * (1 + 1e-9) or "e" in text
                compared += 1
        # Every coefficient of the point is in its table.
        for sensor in ("gyro", "accel"):
            for key, value in point[sensor].items():
                for index in np.ndindex(np.shape(value)) if value is not None else ():
                    if len(index) == 2 and index[0] == index[1]:
                        continue
                    assert f"{sensor}.{key}" + "".join(f"[{i}]" for i in index) in names
    # 6 points × (30 coefficients, 30 + 3 lever-arm σ, 30 expanded uncertainties).
    assert compared == 6 * 93


def test_dry_run_says_simulation_and_shows_truth(
    campaign: tuple[Path, dict[str, Any]], page: tuple[str, _Page]
) -> None:
    html, parsed = page
    assert "simulation-banner" in parsed.ids and "SIMULATION" in html and "seed 7" in html
    truth = json.loads((campaign[0] / "truth_at_points.json").read_text())["points"]
    truth_cells = {(c["point"], c["name"]): c for c in parsed.cells if c["field"] == "truth"}
    for point in truth:
        for name in ("gyro.bias_dph[0]", "accel.misalignment_urad[2][1]", "gyro.scale_factor_ppm[1]"):
            assert float(truth_cells[(point["index"], name)]["value"]) == _element(point, name)


def test_truth_curve_is_the_truth_file_evaluated() -> None:
    points = campaign_points()
    truth = truth_yaml()
    for family in MODELLED_FAMILIES:
        temps = np.array([p["imu_temperature_c"] for p in points])
        curve = truth_curve(truth, family, temps)
        assert curve is not None
        sensor, key = family.split(".")
        expected = np.array([p[sensor][key] for p in points])
        np.testing.assert_allclose(curve, expected, rtol=1e-12, atol=1e-9)
    assert truth_curve({"gyro": {"bias_dph": "warm"}}, "gyro.bias_dph", np.array([20.0])) is None
    constant = truth_curve({"gyro": {"bias_dph": 1.5}}, "gyro.bias_dph", np.array([0.0]))
    assert constant is not None
    np.testing.assert_allclose(constant, np.full((1, 3), 1.5))


def test_validation_point_errors_for_pli_and_each_polynomial(
    campaign: tuple[Path, dict[str, Any]], page: tuple[str, _Page]
) -> None:
    html, parsed = page
    assert "validation-table" in parsed.ids
    section = html[html.index('id="validation-table"') : html.index('id="coefficient-plots"')]
    shown = [float(v) for v in re.findall(r'data-value="([^"]+)"', section)]
    errors = campaign[1]["temperature_model"]["quality"]["validation_error"]
    expected = [
        errors[family][method][i] if len(index) == 1 else errors[family][method][i][index[1]]
        for family in MODELLED_FAMILIES
        for index in (
            ((0,), (1,), (2,))
            if "misalignment" not in family
            else tuple((i, j) for i in range(3) for j in range(3) if i != j)
        )
        for i in (index[0],)
        for method in ("pli", "poly1", "poly2", "poly3")
    ]
    assert shown == expected


def test_interruption_is_on_the_timeline(page: tuple[str, _Page]) -> None:
    html, parsed = page
    assert "stops" in parsed.ids
    stops = html[html.index('id="stops"') : html.index("Journal events")]
    assert "interrupt" in stops and "KeyboardInterrupt" in stops and "3.00 h" in stops
    # The re-measured segment's fault is followed by more work: it is not a stop.
    assert "measuring again" not in stops


def test_noise_terms_and_allan_curves(page: tuple[str, _Page]) -> None:
    html, parsed = page
    assert "plot-allan" in parsed.images and "noise-table" in parsed.ids
    assert "Gyro angle random walk" in html and "no long static record" not in html
    assert "Gyro rate random walk" in html


def test_data_integrity_counts_every_segment(
    campaign: tuple[Path, dict[str, Any]], page: tuple[str, _Page]
) -> None:
    html, parsed = page
    assert "segments" in parsed.ids and "integrity-summary" in parsed.ids
    # 6 points × (soak + rate) + the noise record.
    assert "13 completed segment files" in html
    assert "rejected 2, lost 1; Modbus retries 1" in html


def test_campaign_without_calibration_json_shows_what_exists(
    campaign: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    directory = tmp_path / "unfinished"
    shutil.copytree(campaign[0], directory)
    (directory / "calibration.json").unlink()
    (directory / "truth_at_points.json").unlink()
    html = render_report(directory)
    parsed = parse(html)
    assert "Campaign not finished" in html and "calibration.json: not in the campaign directory" in html
    assert "plot-timeline" in parsed.images and "segments" in parsed.ids
    # The points fitted so far come from the journal, with their σ.
    assert {c["point"] for c in parsed.cells} == set(range(6))
    assert "No temperature model" in html


def test_a_directory_with_nothing_in_it_still_gets_a_report(tmp_path: Path) -> None:
    html = render_report(tmp_path)
    assert "journal.sqlite" in html and "no completed segment files" in html
    assert set(SECTIONS) <= parse(html).ids


def test_corrupt_inputs_are_named_not_raised(campaign: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    directory = tmp_path / "corrupt"
    shutil.copytree(campaign[0], directory)
    (directory / "calibration.json").write_text("{not json", encoding="utf-8")
    (directory / "station.yaml").write_text("name: [unclosed", encoding="utf-8")
    html = render_report(directory)
    assert "calibration.json: not valid JSON" in html and "station.yaml: not valid YAML" in html


def test_a_calibration_json_that_fails_its_model_is_named_on_the_page(
    campaign: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    directory = tmp_path / "malformed"
    shutil.copytree(campaign[0], directory)
    calibration = json.loads((directory / "calibration.json").read_text(encoding="utf-8"))
    calibration["campaign"] = 5
    (directory / "calibration.json").write_text(json.dumps(calibration), encoding="utf-8")
    html = render_report(directory)
    # The file is read against its model: the page names the first field that is wrong and reports
    # the campaign from its journal instead.
    assert "calibration.json: campaign: must be a mapping" in html
    assert "No temperature model" in html


def test_write_report_writes_report_html(campaign: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    directory = tmp_path / "written"
    shutil.copytree(campaign[0], directory)
    path = write_report(directory)
    assert path == CampaignDir(directory).report
    assert path.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")


def test_a_lab_campaign_has_no_simulation_banner(tmp_path: Path) -> None:
    build_campaign(tmp_path, interrupted=False, noise=False, dry_run=False)
    html = render_report(tmp_path)
    parsed = parse(html)
    assert "simulation-banner" not in parsed.ids and "SIMULATION" not in html
    assert "no long static record" in html and "ran without a stop" in html
    assert not [c for c in parsed.cells if c["field"] == "truth"]


def _event(t_s: float, kind: str, **detail: Any) -> Event:
    return Event(EPOCH_NS + int(t_s * NS_PER_S), kind, detail)


def test_stops_pair_each_end_of_a_run_with_its_resume() -> None:
    events = [
        _event(0, "info", message="started"),
        _event(10, "fault", step="p0/x", message="frame loss; measuring again"),
        _event(100, "pause", reason="soak timed out"),
        _event(101, "fault", message="soak did not converge"),
        _event(500, "resume"),
        _event(600, "prompt", pose="+Z"),
        _event(2000, "resume"),
        _event(2100, "interrupt", message="KeyboardInterrupt"),
    ]
    ends = [EPOCH_NS + s * NS_PER_S for s in (50, 700, 900)]
    stops = campaign_stops(events, ends, finished=False)
    assert [s.cause for s in stops] == ["pause", "unrecorded", "interrupt"]
    assert stops[0].stopped_ns == EPOCH_NS + 100 * NS_PER_S and stops[0].message == "soak timed out"
    # Killed: the last work before the resume is the stop time.
    assert stops[1].stopped_ns == EPOCH_NS + 900 * NS_PER_S
    assert stops[2].resumed_ns is None
    assert campaign_stops(events[:4], ends[:1], finished=True) == []


def test_thinning_keeps_extremes_and_breaks_at_gaps() -> None:
    series = Series()
    for k in range(20000):
        series.add(EPOCH_NS + k * NS_PER_S, math.sin(k / 500.0) + (5.0 if k == 12345 else 0.0))
    for k in range(100):
        series.add(EPOCH_NS + (30000 + k) * NS_PER_S, 0.0)
    series.add(EPOCH_NS, None)
    t, v = thin(series, gap_s=60.0, count=1000)
    assert t.size < 1200
    assert np.nanmax(v) == pytest.approx(5.0 + math.sin(12345 / 500.0))
    assert int(np.isnan(v).sum()) == 1 and np.isnan(t).sum() == 1


def test_family_titles_cover_every_reported_family() -> None:
    assert set(MODELLED_FAMILIES) <= set(FAMILY_TITLES)


def test_a_points_noise_is_one_sentence_that_names_a_rejected_prior() -> None:
    def sensor(density: str, instability: str, source: str, prior: float | None) -> dict[str, Any]:
        return {
            density: [0.02, 0.021, 0.019],
            instability: [0.5, 0.5, 0.5],
            f"{instability}_measured": [0.45, 0.45, 0.45],
            f"{instability}_upper": [0.8, 0.8, 0.8],
            f"{instability}_prior": prior,
            "source": source,
            "axes_pooled": True,
        }

    line = noise_line(
        {
            "gyro": sensor("arw_deg_rthr", "bias_instability_dph", "measured_prior_rejected", 0.1),
            "accel": sensor("vrw_mps_rthr", "bias_instability_ug", "measured", None),
        }
    )
    assert line is not None and line.startswith("Noise used: gyro white [0.0200, 0.0210, 0.0190] °/√h")
    assert "the data reject the configured prior 0.1" in line
    assert noise_line(None) is None
