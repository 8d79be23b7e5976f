"""The HTML report: self-contained, complete, faithful to the numbers, robust to missing data."""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spherical_calib.cli import main as cli_main
from spherical_calib.io.result_json import write_json
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.report.html import SECTIONS, build_report, write_report

ROOT = Path(__file__).resolve().parents[1]


def _load_script():
    spec = importlib.util.spec_from_file_location(
        "screenshot_report", ROOT / "scripts" / "screenshot_report.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def script():
    return _load_script()


@pytest.fixture(scope="module")
def full_result(script) -> dict:
    """A JSON round-tripped result with truth, comparison, measurement and validation."""
    return json.loads(json.dumps(script.demo_result(seed=11, n_grid=6)))


@pytest.fixture(scope="module")
def full_html(full_result) -> str:
    return build_report(full_result)


def _section(html: str, anchor: str) -> str:
    m = re.search(rf'<section id="{anchor}">(.*?)</section>', html, flags=re.S)
    assert m, f"section {anchor} missing"
    return m.group(1)


def test_report_is_self_contained(full_html):
    assert "http://" not in full_html and "https://" not in full_html
    assert "<script" not in full_html and "<link" not in full_html
    sources = re.findall(r'src="([^"]*)"', full_html)
    assert len(sources) == 6  # heat map, singular values, residuals, maps, histogram, validation
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert "url(" not in full_html  # no external fonts or backgrounds in the CSS


def test_full_result_has_every_section_with_content(full_html):
    for anchor, heading, _ in SECTIONS:
        assert f'href="#{anchor}"' in full_html  # table of contents
        assert heading in _section(full_html, anchor)
    assert 'class="note"' not in full_html  # nothing reported missing
    assert "could not be drawn" not in full_html
    assert "<figcaption>" in _section(full_html, "maps")
    assert "arcsec" in _section(full_html, "residuals") and "µm" in _section(full_html, "residuals")
    for picture in ("images/img_", "no target found"):
        assert picture in full_html
    assert "first-order" in _section(full_html, "comparison")


def test_parameter_table_numbers_match_the_result(full_result, full_html):
    table = _section(full_html, "parameters")
    p = full_result["error_parameters"]
    # A length in µm and an angle in millidegrees, as the table prints them.
    assert f"{p['dd1']['value'] * 1e6:+.2f}" in table
    assert f"{p['dd1']['sigma'] * 1e6:.2f}" in table
    lo = (p["da1"]["value"] - 1.96 * p["da1"]["sigma"]) * 1e6
    assert f"[{lo:+.2f}, " in table
    assert f"{math.degrees(p['dalpha3']['value']) * 1e3:+.3f}" in table
    true = full_result["truth"]["error_parameters"]["dtheta5"]
    z = (p["dtheta5"]["value"] - true) / p["dtheta5"]["sigma"]
    assert f"{math.degrees(true) * 1e3:+.3f}" in table and f"{z:+.2f}" in table
    for name in PARAMETER_NAMES:
        assert f">{name}<" in table


def test_outliers_are_named_with_their_pictures(full_result, full_html):
    table = _section(full_html, "outliers")
    images = full_result["info"]["rows"]["image"]
    assert full_result["outliers"]
    for i in full_result["outliers"]:
        assert f'<td class="n">{i + 1}</td>' in table and images[i] in table


def test_missing_optional_sections_render_with_notes(full_result):
    minimal = copy.deepcopy(full_result)
    for key in ("truth", "comparison", "measurement", "validation", "covariance"):
        minimal.pop(key)
    minimal["info"] = {}
    minimal["outliers"] = []
    html = build_report(minimal)
    for anchor, heading, _ in SECTIONS:
        assert heading in _section(html, anchor)
    for anchor in ("correlation", "identifiability", "maps", "comparison", "measurement",
                   "validation"):  # fmt: skip
        assert 'class="note"' in _section(html, anchor), anchor
    assert "No outliers" in _section(html, "outliers")
    assert "z = " not in _section(html, "parameters")
    # The bare SPEC minimum: method and error parameters only.
    bare = {"method": "first-order", "error_parameters": {"dd1": {"value": 1e-4, "sigma": 0}}}
    assert "+100.00" in build_report(bare)


def test_comparison_argument_and_malformed_section(full_result):
    result = copy.deepcopy(full_result)
    other = result.pop("comparison")
    html = build_report(result, comparison=other)
    assert other["method"] in _section(html, "comparison")
    result["covariance"]["matrix"] = [[1.0, 0.0]]  # wrong shape: that section says so
    html = build_report(result)
    assert "could not be drawn" in _section(html, "correlation")
    assert "<img" in _section(html, "residuals")


def test_write_report_is_atomic(full_result, tmp_path):
    out = write_report(full_result, tmp_path / "r.html")
    assert out.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert [p.name for p in tmp_path.iterdir()] == ["r.html"]


@pytest.fixture
def cli(monkeypatch):
    """The real CLI entry point with the report command registered."""
    monkeypatch.setattr(cli_main, "COMMAND_MODULES", ("report_commands",))
    return cli_main.main


def test_cli_report_writes_html(cli, full_result, tmp_path, capsys):
    src, other, out = tmp_path / "result.json", tmp_path / "other.json", tmp_path / "rep.html"
    write_json(full_result, src)
    write_json(full_result["comparison"], other)
    assert cli(["report", str(src), "-o", str(out), "--compare", str(other)]) == 0
    assert "<h1>" in out.read_text(encoding="utf-8")
    assert str(out) in capsys.readouterr().out


@pytest.mark.parametrize("content", [None, "{not json", '{"method": "first-order"}'])
def test_cli_report_bad_input(cli, tmp_path, capsys, content):
    src, out = tmp_path / "result.json", tmp_path / "rep.html"
    if content is not None:
        src.write_text(content)
    assert cli(["report", str(src), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(src) in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_cli_report_unwritable_output(cli, full_result, tmp_path, capsys):
    src = tmp_path / "result.json"
    write_json(full_result, src)
    out = tmp_path / "no" / "such" / "dir" / "rep.html"
    assert cli(["report", str(src), "-o", str(out)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_import_does_not_load_matplotlib():
    code = (
        "import sys, spherical_calib, spherical_calib.report.html, "
        "spherical_calib.cli.report_commands; "
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported eagerly'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_screenshot_in_headless_chromium(script, full_result, tmp_path):
    if script.find_chromium() is None:
        pytest.skip("chromium is not installed")
    from PIL import Image

    src = tmp_path / "result.json"
    write_json(full_result, src)
    png = tmp_path / "shot.png"
    small = tmp_path / "small.png"
    script.main(str(src), str(png), width=1280, docs=str(small))
    with Image.open(png) as im:
        w, h = im.size
        pixels = np.asarray(im.convert("L"), dtype=float)
    assert w == 1280 and h > 3000  # the whole page, not one screen
    assert pixels.std() > 10  # not a blank page
    assert png.stat().st_size > 100_000
    assert small.stat().st_size < 400_000


def test_fixed_and_prior_flags(full_result):
    result = copy.deepcopy(full_result)
    result["error_parameters"]["dd5"].update(value=0.0, sigma=0.0, fixed=True)
    result["error_parameters"]["dd1"]["prior_sigma"] = 1e-4
    table = _section(build_report(result), "parameters")
    assert "fixed at 0" in table and "prior σ 100.00" in table
    assert "flags" not in _section(build_report(full_result), "parameters")
