"""The calibrate command: output files, summary, and the SPEC §3 bad-input contract."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import oracle
import pytest

from spherical_calib.cli.main import main
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid

HEADER = "q1,q5,tx,ty,tz,qw,qx,qy,qz"


@pytest.fixture(scope="module")
def good_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "observations.csv"
    rng = np.random.default_rng(5)
    e = rng.normal(0, 1, 14) * 1e-3
    oracle.simulate_observations_csv(path, workspace_grid(6), e, default_T_cam_base(),
                                     default_T_M_target(), 20e-6, 1e-4, rng)  # fmt: skip
    return path


def test_calibrate_writes_result_and_prints_table(good_csv, tmp_path, capsys):
    out = tmp_path / "result.json"
    assert main(["calibrate", str(good_csv), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "dtheta1" in printed and "µm" in printed and "mdeg" in printed
    assert "before" in printed and "after" in printed
    data = json.loads(out.read_text())
    assert data["method"] == "factor-graph" and data["converged"] is True
    args = ["--method", "first-order", "--robust", "huber", "--fix", "dd1,dd5"]
    args += ["--prior-sigma", "da1=1e-3", "-q"]
    assert main(["calibrate", str(good_csv), "-o", str(out), *args]) == 0
    data = json.loads(out.read_text())
    assert data["method"] == "first-order" and data["error_parameters"]["dd1"]["fixed"]


def _lines(good_csv):
    return good_csv.read_text().splitlines()


def _bad_cases(good_csv):
    lines = _lines(good_csv)
    rows = lines[1:]
    first = rows[0].split(",")
    nan_row = ",".join(["nan"] + first[1:])
    text_row = ",".join([first[0], "abc"] + first[2:])
    quat = first.copy()
    quat[5] = str(float(quat[5]) * 1.01)
    far = first.copy()
    far[0] = str(np.radians(60.0))
    return {
        "empty": ("", "empty"),
        "header only": (lines[0] + "\n", "no observations"),
        "wrong columns": ("a,b,c\n1,2,3\n", "header lacks"),
        "nan": ("\n".join([lines[0], nan_row] + rows[1:]), "not finite"),
        "text": ("\n".join([lines[0], text_row] + rows[1:]), "not a number"),
        "short row": ("\n".join([lines[0], ",".join(first[:5])] + rows[1:]), "fields"),
        "non-unit quaternion": ("\n".join([lines[0], ",".join(quat)] + rows[1:]), "unit"),
        "too few rows": ("\n".join(lines[:4]), "at least"),
        "outside limits": ("\n".join([lines[0], ",".join(far)] + rows[1:]), "outside the limits"),
        "same pose": ("\n".join([lines[0]] + [rows[0]] * 20), "cannot determine"),
    }


@pytest.mark.parametrize("case", ["empty", "header only", "wrong columns", "nan", "text",
                                  "short row", "non-unit quaternion", "too few rows",
                                  "outside limits", "same pose"])  # fmt: skip
def test_bad_input_exits_2_with_one_line(case, good_csv, tmp_path, capsys):
    content, expected = _bad_cases(good_csv)[case]
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    out = tmp_path / "result.json"
    assert main(["calibrate", str(bad), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "bad.csv" in err[0] and expected in err[0], err[0]
    if case in ("nan", "text", "short row", "non-unit quaternion", "outside limits"):
        assert "row 1" in err[0]
    assert not out.exists() and not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("past, ok", [(0.5, True), (2.0, False)])
def test_a_reading_a_hair_past_a_joint_limit_is_accepted(past, ok, tmp_path, capsys):
    # A pose planned at the limit comes back from the encoder a hair beyond it: calibrate takes
    # a reading past a limit by up to READING_SLACK of the joint's span (the pose measured
    # there, so the row fits), and refuses one past by more.
    from spherical_calib.kinematics.geometry import Geometry
    from spherical_calib.kinematics.mechanism import READING_SLACK

    lim = Geometry.nominal().q_limits
    q = workspace_grid(6)
    q[0, 0] = lim[0, 1] + past * READING_SLACK * (lim[0, 1] - lim[0, 0])
    path, out = tmp_path / "observations.csv", tmp_path / "result.json"
    rng = np.random.default_rng(6)
    oracle.simulate_observations_csv(path, q, rng.normal(0, 1, 14) * 1e-3, default_T_cam_base(),
                                     default_T_M_target(), 20e-6, 1e-4, rng)  # fmt: skip
    assert main(["calibrate", str(path), "-o", str(out), "-q"]) == (0 if ok else 2)
    err = capsys.readouterr().err
    assert ("outside the limits" in err) is not ok, err
    if ok:
        assert json.loads(out.read_text())["outliers"] == []


def test_missing_file_via_the_installed_entry_point(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "spherical_calib.cli.main", "calibrate", str(tmp_path / "no.csv"),
         "-o", str(tmp_path / "r.json")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "no.csv: file not found" in proc.stderr


def test_calibrate_with_report(good_csv, tmp_path):
    out, html = tmp_path / "result.json", tmp_path / "report.html"
    assert main(["calibrate", str(good_csv), "-o", str(out), "--report", str(html), "-q"]) == 0
    text = html.read_text()
    assert text.startswith("<!DOCTYPE html") or "<html" in text[:200]
    assert "dtheta1" in text and "data:image/png;base64" in text
