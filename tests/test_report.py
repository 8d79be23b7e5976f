"""The HTML report: self-contained, generic over the mechanism, faithful to the numbers, and
failing loudly (no half-written file) when a section cannot be drawn."""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import re
import subprocess
import sys
import tomllib
from fnmatch import fnmatch
from html import unescape as html_unescape
from pathlib import Path

import numpy as np
import pytest

from spherical_calib.cli import main as cli_main
from spherical_calib.io.result_json import write_json
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.report import plots
from spherical_calib.report.html import SECTIONS, build_report, write_report
from spherical_calib.report.text import parameter_table, result_summary

ROOT = Path(__file__).resolve().parents[1]
POSE_NAMES = [f"{p}.{c}" for p in ("T_cam_base", "T_M_target")
              for c in ("tx", "ty", "tz", "rx", "ry", "rz")]  # fmt: skip
ANCHORS = [s.anchor for s in SECTIONS]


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
    """A JSON round-tripped five-bar result with truth, comparison, measurement, validation."""
    return json.loads(json.dumps(script.demo_result(seed=11, n_grid=6)))


@pytest.fixture(scope="module")
def full_html(full_result) -> str:
    return build_report(full_result)


def _section(html: str, anchor: str) -> str:
    m = re.search(rf'<section id="{anchor}">(.*?)</section>', html, flags=re.S)
    assert m, f"section {anchor} missing"
    return m.group(1)


def _text(html: str) -> str:
    """The page without its embedded pictures (base64 can hold any short string)."""
    return re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", html)


def _anchors(html: str) -> list[str]:
    return re.findall(r'<section id="([^"]+)">', html)


def _spd(rng: np.random.Generator, n: int, scales: np.ndarray) -> np.ndarray:
    """A random covariance with the given standard deviations."""
    A = rng.normal(size=(n, n))
    C = A @ A.T + n * np.eye(n)
    d = np.sqrt(np.diag(C))
    return (C / np.outer(d, d)) * np.outer(scales, scales)


def _common(rng: np.random.Generator, rows: dict, n: int, names: list[str], scales) -> dict:
    """The mechanism-independent keys of a hand-built result (SPEC §2.3, §5.3)."""
    before_um = rng.uniform(200.0, 900.0, n)
    after_um = rng.uniform(5.0, 40.0, n)
    after_um[2] = 800.0
    cov = np.zeros((len(names), len(names)))
    cov[:] = _spd(rng, len(names), np.asarray(scales))
    return {
        "converged": True,
        "iterations": 9,
        "covariance": {"order": names, "matrix": cov.tolist()},
        "T_cam_base": {"matrix": [[1, 0, 0, 0.01], [0, 1, 0, -0.02], [0, 0, 1, 0.3],
                                  [0, 0, 0, 1]]},
        "T_M_target": {"matrix": [[0, -1, 0, 0.0], [1, 0, 0, 0.005], [0, 0, 1, 0.012],
                                  [0, 0, 0, 1]]},
        "residuals": {
            "before": {"rms_position_um": 500.0, "rms_rotation_arcsec": 900.0,
                       "per_row": {"position_um": before_um.tolist(),
                                   "rotation_arcsec": (2 * before_um).tolist(),
                                   "mahalanobis2": (before_um**2).tolist()}},
            "after": {"rms_position_um": 21.5, "rms_rotation_arcsec": 30.25,
                      "per_row": {"position_um": after_um.tolist(),
                                  "rotation_arcsec": (1.5 * after_um).tolist(),
                                  "mahalanobis2": (after_um / 10).tolist()}},
        },
        "outliers": [2],
        "robust": "huber",
        "info": {
            "n_observations": n,
            "rows": rows | {"image": [f"images/pic_{i:02d}.png" for i in range(n)]},
            "noise": {"sigma_t": 2e-5, "sigma_r": 1e-4, "source": "estimated from the residuals"},
            "outlier_rule": "a row whose squared whitened residual exceeds 22.46 under the "
                            "estimated noise",
            "chi2_per_dof": 1.02,
        },
        "convergence": {"reason": "relative cost decrease below 1e-10"},
    }  # fmt: skip


def make_serial_result() -> dict:
    """A two-joint serial positioner: 8 parameters, 6 held at zero with reasons."""
    rng = np.random.default_rng(5)
    n = 12
    q = np.radians(rng.uniform(-60.0, 60.0, (n, 2)))
    estimated = {"dalpha1": (1.2e-3, 4e-5, "rad"), "da2": (3.5e-4, 2.2e-5, "m")}
    reasons = {
        "dtheta1": "indistinguishable from T_cam_base (rotation about z_0)",
        "dd1": "indistinguishable from T_cam_base (translation along z_0)",
        "da1": "indistinguishable from T_cam_base",
        "dtheta2": "indistinguishable from T_M_target",
        "dd2": "indistinguishable from T_M_target",
        "dalpha2": "indistinguishable from T_M_target",
    }
    params = {}
    for i in (1, 2):
        for kind in ("dtheta", "dd", "dalpha", "da"):
            name = f"{kind}{i}"
            unit = "m" if kind in ("dd", "da") else "rad"
            if name in estimated:
                v, s, unit = estimated[name]
                params[name] = {"value": v, "sigma": s, "unit": unit}
            else:
                params[name] = {"value": 0.0, "sigma": 0.0, "unit": unit, "fixed": True}
    names = list(estimated) + POSE_NAMES
    scales = [4e-5, 2.2e-5] + [1e-5] * 3 + [1e-4] * 3 + [2e-5] * 3 + [2e-4] * 3
    result = _common(rng, {"q1": q[:, 0].tolist(), "q2": q[:, 1].tolist()}, n, names, scales)
    result.update(
        method="factor-graph",
        mechanism={"type": "serial", "name": "two-axis positioner", "joint": [
            {"type": "revolute", "theta_deg": 0.0, "d_m": 0.0, "a_m": 0.0, "alpha_deg": -90.0},
            {"type": "revolute", "theta_deg": 0.0, "d_m": 0.0, "a_m": 0.05, "alpha_deg": 0.0},
        ]},
        error_parameters=params,
        # Mixed forms, as SPEC §5.1 allows: objects with a reason and a bare name.
        fixed=[{"name": k, "reason": v} for k, v in reasons.items() if k != "dalpha2"]
        + ["dalpha2"],
    )  # fmt: skip
    result["error_parameters"]["dalpha2"]["reason"] = reasons["dalpha2"]
    return json.loads(json.dumps(result))


def make_known_poses_result() -> dict:
    """Hand-eye calibration from known platform poses: no error parameters."""
    rng = np.random.default_rng(6)
    n = 10
    b = {c: rng.normal(0.0, 0.1, n).tolist() for c in ("bx", "by", "bz")}
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    b |= {c: quat[:, k].tolist() for k, c in enumerate(("bqw", "bqx", "bqy", "bqz"))}
    scales = [1e-5] * 3 + [1e-4] * 3 + [2e-5] * 3 + [2e-4] * 3
    result = _common(rng, b, n, POSE_NAMES, scales)
    result.update(method="factor-graph", mechanism={"type": "known-poses"}, error_parameters={},
                  fixed=[])  # fmt: skip
    return json.loads(json.dumps(result))


@pytest.fixture(scope="module")
def serial_result() -> dict:
    return make_serial_result()


@pytest.fixture(scope="module")
def known_poses_result() -> dict:
    return make_known_poses_result()


# --------------------------------------------------------------------------- all mechanisms


@pytest.mark.parametrize("which", ["full_result", "serial_result", "known_poses_result"])
def test_report_is_self_contained(request, which):
    html = build_report(request.getfixturevalue(which))
    assert "http://" not in html and "https://" not in html
    assert all(h.startswith("#") for h in re.findall(r'href="([^"]*)"', html))  # in-page only
    assert "<script" not in html and "<link" not in html
    assert "url(" not in html  # no external fonts or backgrounds in the CSS
    sources = re.findall(r'src="([^"]*)"', html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<style>" in html and ".card" in html  # the style sheet is inline


def test_five_bar_sections(full_html):
    assert _anchors(full_html) == ANCHORS  # every section, pointing and the q1-q5 map included
    for s in SECTIONS:
        assert f'href="#{s.anchor}"' in full_html  # table of contents
        assert s.title in _section(full_html, s.anchor)
    assert 'class="note"' not in full_html  # nothing reported missing
    sources = re.findall(r'src="([^"]*)"', full_html)
    # parameter bars, heat map, singular values, residuals, maps, pointing, histogram
    assert len(sources) == 7
    assert "q1, q5" in _section(full_html, "maps")
    assert "held-out poses (12): RMS" in _section(full_html, "pointing")
    assert "arcsec" in _section(full_html, "residuals") and "µm" in _section(full_html, "residuals")
    for picture in ("images/img_", "no target found"):
        assert picture in full_html
    assert "first-order" in _section(full_html, "comparison")
    assert "spherical five-bar" in _section(full_html, "summary")


def test_serial_chain_sections(serial_result):
    html = build_report(serial_result)
    anchors = _anchors(html)
    assert "pointing" not in anchors and 'href="#pointing"' not in html
    assert {"parameters", "maps", "poses", "correlation", "residuals", "outliers"} <= set(anchors)
    assert "q5" not in _text(html)  # the joints are the chain's, q1 and q2
    assert "q1, q2" in _section(html, "maps") and "<img" in _section(html, "maps")
    params = _section(html, "parameters")
    p = serial_result["error_parameters"]
    assert f"{math.degrees(p['dalpha1']['value']) * 1e3:+.3f}" in params  # rad -> mdeg
    assert f"{p['da2']['value'] * 1e6:+.2f}" in params
    assert f"{p['da2']['sigma'] * 1e6:.2f}" in params
    held = params.split("Held parameters")[1]
    assert "Held parameters (6)" in params
    for entry in serial_result["fixed"]:
        name = entry if isinstance(entry, str) else entry["name"]
        assert f">{name}<" in held
    assert "indistinguishable from T_cam_base (rotation about z_0)" in held
    assert "indistinguishable from T_M_target" in held  # also the reason given per entry
    assert ">dalpha1<" not in held and ">da2<" not in held
    # Counts come from the result: 2 estimated parameters + 12 pose tangents.
    assert "all 14 estimated unknowns" in params
    corr = _section(html, "correlation")
    assert "14 estimated unknowns" in corr and "the 2 estimated error parameters" in corr
    summary = _section(html, "summary")
    assert "two-axis positioner" in summary and "2 estimated, 6 held" in summary
    assert "relative cost decrease below 1e-10" in summary
    assert "σ_t = 20 µm" in summary and "estimated from the residuals" in summary
    outliers = _section(html, "outliers")
    assert "under the estimated noise" in outliers  # the result's own rule
    assert "q2 (deg)" in outliers and "images/pic_02.png" in outliers


def test_known_poses_sections(known_poses_result):
    html = build_report(known_poses_result)
    anchors = _anchors(html)
    for absent in ("parameters", "identifiability", "pointing", "maps"):
        assert absent not in anchors and f'href="#{absent}"' not in html
    assert {"summary", "poses", "residuals"} <= set(anchors)
    assert "Hand-eye calibration" in html
    poses = _section(html, "poses")
    assert "T_cam_base" in poses and "T_M_target" in poses
    assert "+300.000" in poses  # t_z of T_cam_base, mm
    assert "10.00 µm" in poses  # σ of T_cam_base.tx from the covariance
    assert "error parameters" not in _section(html, "summary")
    assert "12 estimated unknowns" in _section(html, "correlation")
    assert "bx (mm)" in _section(html, "outliers") and "bqw" not in _section(html, "outliers")


def test_mechanism_as_written_by_to_toml_dict(full_result):
    """result["mechanism"] may be the [mechanism] table or the whole TOML content."""
    from spherical_calib.kinematics.mechanism import FiveBar

    toml = FiveBar().to_toml_dict()
    for mechanism in (toml, toml["mechanism"]):
        result = dict(full_result, mechanism=json.loads(json.dumps(mechanism)))
        assert _anchors(build_report(result)) == ANCHORS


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
    names = re.findall(r'<td class="name">([^<]+)</td>', table)
    assert names == list(p)  # the order of error_parameters


def test_outliers_are_named_with_their_pictures(full_result, full_html):
    table = _section(full_html, "outliers")
    images = full_result["info"]["rows"]["image"]
    assert full_result["outliers"]
    for i in full_result["outliers"]:
        assert f'<td class="n">{i + 1}</td>' in table and images[i] in table
    # The rule with its critical values: the pose family at 99.9% jointly (a pose shift, d = 6,
    # and each joint reading, d = 1, each at 0.1% / 3), each against d F(d, nu) over the range
    # of nu its rows have (the readings' variances are estimated, at 0 here: the data leave
    # them uncertain), or chi2(d); the limits printed are scipy's quantiles at the ends.
    from scipy import stats as st

    rule = full_result["info"]["row_tests"]["rule"]
    assert "99.9% jointly" in rule and rule in html_unescape(table)
    found = re.findall(
        r"(\w[\w ]*?) (\d)·F\(\d, ν ([\d.e+]+)–([\d.e+]+)\) > ([\d.]+)–([\d.]+)", rule
    )
    assert {f[0] for f in found} == {"pose", "q1 reading", "q5 reading"}, rule
    for _, d, nu_lo, nu_hi, lim_lo, lim_hi in found:
        d = int(d)
        want = d * st.f.ppf(1 - 0.001 / 3, d, [float(nu_hi), float(nu_lo)])
        # (nu printed to 3 digits: at nu = 11 that moves the quantile by 0.3%)
        np.testing.assert_allclose([float(lim_lo), float(lim_hi)], want, rtol=1e-2)
    for i in full_result["outliers"]:
        assert "&gt;" in table.split(images[i], 1)[1].split("</tr>", 1)[0]  # what rejected it


def test_missing_optional_data_give_notes(full_result):
    minimal = copy.deepcopy(full_result)
    for key in ("truth", "comparison", "measurement", "validation", "covariance",
                "compensation"):  # fmt: skip
        minimal.pop(key, None)
    minimal["info"] = {}
    minimal["outliers"] = []
    html = build_report(minimal)
    assert _anchors(html) == ANCHORS
    for anchor in ("correlation", "identifiability", "maps", "pointing", "comparison",
                   "measurement", "validation"):  # fmt: skip
        assert 'class="note"' in _section(html, anchor), anchor
    assert "No outliers" in _section(html, "outliers")
    assert "z = " not in _section(html, "parameters")
    assert "not recorded" in _section(html, "summary")  # no noise model in the result
    # The bare SPEC minimum: method and error parameters only.
    bare = {"method": "first-order", "error_parameters": {"dd1": {"value": 1e-4, "sigma": 0}}}
    assert "+100.00" in build_report(bare)


def test_comparison_argument(full_result):
    result = copy.deepcopy(full_result)
    other = result.pop("comparison")
    html = build_report(result, comparison=other)
    assert other["method"] in _section(html, "comparison")


def test_a_raising_section_fails_the_report(full_result, monkeypatch, tmp_path):
    result = copy.deepcopy(full_result)
    result["covariance"]["matrix"] = [[1.0, 0.0]]  # malformed data: no note, an error
    with pytest.raises(ValueError, match="covariance"):
        build_report(result)
    with pytest.raises(ValueError):
        write_report(result, tmp_path / "r.html")
    assert list(tmp_path.iterdir()) == []  # no half-written report

    def broken(*args, **kwargs):
        raise RuntimeError("plot failed")

    monkeypatch.setattr(plots, "residuals_per_pose", broken)
    with pytest.raises(RuntimeError, match="plot failed"):
        write_report(full_result, tmp_path / "r.html")
    assert list(tmp_path.iterdir()) == []


def test_malformed_units_and_mechanism_fail(serial_result):
    bad = copy.deepcopy(serial_result)
    bad["error_parameters"]["da2"]["unit"] = "mm"
    with pytest.raises(ValueError, match="unit"):
        build_report(bad)
    bad = copy.deepcopy(serial_result)
    bad["mechanism"] = {"type": "hexapod"}
    with pytest.raises(ValueError, match="hexapod"):
        build_report(bad)


def test_write_report_is_atomic(full_result, tmp_path):
    out = write_report(full_result, tmp_path / "r.html")
    assert out.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert [p.name for p in tmp_path.iterdir()] == ["r.html"]
    first = out.stat().st_ino
    write_report(full_result, out)  # replaced, not appended to
    assert out.stat().st_ino != first and [p.name for p in tmp_path.iterdir()] == ["r.html"]


def test_fixed_and_prior_flags(full_result):
    result = copy.deepcopy(full_result)
    result["error_parameters"]["dd5"].update(value=0.0, sigma=0.0, fixed=True)
    result["fixed"] = [{"name": "dd5", "reason": "--fix"}]
    result["error_parameters"]["dd1"]["prior_sigma"] = 1e-4
    table = _section(build_report(result), "parameters")
    assert "Held parameters (1)" in table and "--fix" in table
    assert "prior σ" in table and "100.00" in table
    assert "prior σ" not in _section(build_report(full_result), "parameters")


def test_templates_ship_as_package_data():
    """A non-editable install needs every template (and jinja2) declared in pyproject.toml."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert any(d.replace(" ", "").startswith("jinja2>=3.1") for d in
               meta["project"]["dependencies"])  # fmt: skip
    patterns = meta["tool"]["setuptools"]["package-data"]["spherical_calib"]
    folder = ROOT / "spherical_calib"
    files = [p.relative_to(folder).as_posix()
             for p in (folder / "report" / "templates").iterdir()]  # fmt: skip
    assert any(f.endswith(".html.j2") for f in files) and "report/templates/report.css" in files
    for f in files:
        assert any(fnmatch(f, pat) for pat in patterns), f


# --------------------------------------------------------------------------- text summary


def test_text_summary_is_generic(serial_result, known_poses_result):
    text = result_summary(serial_result)
    assert "two-axis positioner" in text and "q5" not in text
    assert "dalpha1" in text and "da2" in text
    assert "(held: indistinguishable from T_cam_base (rotation about z_0))" in text
    assert "relative cost decrease below 1e-10" in text
    assert "estimated from the residuals" in text
    assert "row 3 (images/pic_02.png)" in text and "under the estimated noise" in text
    kp = result_summary(known_poses_result)
    assert "T_cam_base" in kp and "+300.000" in kp and "dtheta" not in kp


def test_text_summary_of_a_calibration_object():
    from spherical_calib.api import calibrate
    from spherical_calib.simulation import random_device, simulate_observations

    rng = np.random.default_rng(2)
    device = random_device(rng)
    g = np.radians(np.linspace(-40.0, 40.0, 5))
    q = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    obs, _ = simulate_observations(device, q, 2e-5, 1e-4, rng)
    result = calibrate(obs, "first-order")
    text = result_summary(result, title="First order")
    assert text.startswith("First order: converged")
    for name in PARAMETER_NAMES:
        assert f"\n{name} " in text
    assert text == result_summary(result.to_json_dict(), title="First order")


def test_parameter_table_names_and_units():
    table = parameter_table([("v", np.array([1e-4, 1e-3]), None)], fixed={"dd1": "held"},
                            names=["dd1", "dtheta1"])  # fmt: skip
    assert "+100.00 µm" in table and f"{math.degrees(1e-3) * 1e3:+.3f} mdeg" in table
    assert "(held: held)" in table
    with pytest.raises(ValueError):
        parameter_table([("v", np.zeros(3), None)])  # not the five-bar's 14


# --------------------------------------------------------------------------- command line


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
