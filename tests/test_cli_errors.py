"""SPEC §3's exit 2 everywhere: bad outputs, bad options and malformed result.json files.

Every failing run must end with exit status 2 and one line on stderr naming the file and what
is wrong, print no traceback, create no file (not even a temporary one) and leave an existing
output file byte for byte as it was. Each test snapshots the folders involved before the run
and compares after.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import oracle
import pytest

from spherical_calib import outputs
from spherical_calib.cli.main import main
from spherical_calib.exceptions import InputError
from spherical_calib.io.dataset import write_dataset_files
from spherical_calib.io.result_json import read_result
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.mechanism import FiveBar, KnownPoses
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid
from spherical_calib.vision.camera import default_camera
from spherical_calib.workflow import default_target

SENTINEL = "an existing output file that a failing run must not change\n"
#: The placement of the simulated data: the camera 5 cm further than the built-in scene's.
T_CAM_BASE_TRUE = default_T_cam_base(0.30)


# ---- helpers ------------------------------------------------------------------------------------
def snapshot(*folders: Path) -> dict[str, bytes]:
    """Every file (hidden ones included) under the folders: path -> content."""
    out = {}
    for folder in folders:
        for root, _, files in os.walk(folder):
            for name in files:
                p = Path(root) / name
                out[str(p)] = p.read_bytes()
    return out


def run(capsys, argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_refused(capsys, argv, *fragments: str, folders=()) -> str:
    """Run the CLI, assert exit 2 with one stderr line holding the fragments and no file
    changed, created or left behind in ``folders``. Returns the line."""
    before = snapshot(*folders)
    code, _, err = run(capsys, argv)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert snapshot(*folders) == before
    return lines[0]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("errors")


@pytest.fixture(scope="module")
def good_csv(work) -> Path:
    """Simulated observations (5 x 5 grid) with per-row sigma_t, sigma_r columns."""
    path = work / "observations.csv"
    rng = np.random.default_rng(81)
    errors = rng.normal(0, 1, 14) * 1e-4
    oracle.simulate_observations_csv(
        path, workspace_grid(5), errors, T_CAM_BASE_TRUE, default_T_M_target(), 20e-6, 1e-4, rng
    )
    return path


@pytest.fixture(scope="module")
def result_path(work, good_csv) -> Path:
    """A real result (factor graph, dd1 and dd5 held): SPEC §5.3 layout, covariance 24 x 24."""
    path = work / "result.json"
    assert main(["calibrate", str(good_csv), "-o", str(path), "--fix", "dd1,dd5", "-q"]) == 0
    return path


@pytest.fixture(scope="module")
def good_result(result_path) -> dict:
    return json.loads(result_path.read_text())


@pytest.fixture(scope="module")
def second_result(work, result_path) -> Path:
    """Another file with the same result, for ``compare`` (which refuses one file twice)."""
    path = work / "result_copy.json"
    path.write_bytes(result_path.read_bytes())
    return path


@pytest.fixture
def out_dir(tmp_path) -> Path:
    d = tmp_path / "out"
    d.mkdir()
    return d


# ---- the output module --------------------------------------------------------------------------
def test_check_output_path(tmp_path):
    assert outputs.check_output_path(tmp_path / "new.json", "the result") == tmp_path / "new.json"
    with pytest.raises(InputError, match="output folder does not exist"):
        outputs.check_output_path(tmp_path / "missing" / "r.json", "the result")
    with pytest.raises(InputError, match="is a folder"):
        outputs.check_output_path(tmp_path, "the result")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is not a folder"):
        outputs.check_output_path(tmp_path / "file" / "r.json", "the result")
    with pytest.raises(InputError, match="same file"):
        outputs.check_outputs([(tmp_path / "a", "the result"), (tmp_path / "a", "the report")])
    with pytest.raises(InputError, match="overwrite an input"):
        outputs.check_outputs([(tmp_path / "file", "the result")], [tmp_path / "file"])
    with pytest.raises(InputError, match="not a folder"):
        outputs.check_output_dir(tmp_path / "file", "OUTDIR")
    assert outputs.check_output_dir(tmp_path / "x" / "y", "OUTDIR") == tmp_path / "x" / "y"


def test_atomic_write_replaces_or_leaves_untouched(tmp_path, monkeypatch):
    target = tmp_path / "r.json"
    target.write_text(SENTINEL)
    os.chmod(target, 0o640)
    with pytest.raises(ZeroDivisionError), outputs.atomic_open(target, "the result") as f:
        f.write("half")
        _ = 1 / 0
    assert target.read_text() == SENTINEL and os.listdir(tmp_path) == ["r.json"]
    outputs.write_text_atomic(target, "new\n", "the result")
    assert target.read_text() == "new\n" and os.listdir(tmp_path) == ["r.json"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o640)  # a replaced file keeps its mode

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(InputError, match="No space left on device") as info:
        outputs.write_text_atomic(target, "never\n", "the result")
    assert info.value.file == str(target)
    assert target.read_text() == "new\n" and os.listdir(tmp_path) == ["r.json"]


def test_staged_outputs_move_all_or_none(tmp_path):
    first, second = tmp_path / "result.json", tmp_path / "report.html"
    first.write_text(SENTINEL)
    with pytest.raises(RuntimeError), outputs.StagedOutputs() as out:
        out.write_text(first, "{}\n", "the result")
        with out.open(second, "the report") as f:
            f.write("<html>")
            raise RuntimeError("the report failed half way")
    assert first.read_text() == SENTINEL and sorted(os.listdir(tmp_path)) == ["result.json"]
    with outputs.StagedOutputs() as out:
        out.write_text(first, "{}\n", "the result")
        out.write_bytes(second, b"<html>", "the report")
        assert first.read_text() == SENTINEL  # nothing moves before the end of the block
    assert first.read_text() == "{}\n" and second.read_bytes() == b"<html>"
    assert sorted(os.listdir(tmp_path)) == ["report.html", "result.json"]


# ---- calibrate: outputs -------------------------------------------------------------------------
def test_calibrate_output_in_a_missing_folder(capsys, good_csv, out_dir):
    assert_refused(
        capsys,
        ["calibrate", good_csv, "-o", out_dir / "missing_dir" / "r.json"],
        "r.json",
        "output folder does not exist",
        folders=[out_dir],
    )


def test_calibrate_report_in_a_missing_folder_leaves_no_result(capsys, good_csv, out_dir):
    result = out_dir / "r.json"
    result.write_text(SENTINEL)
    line = assert_refused(
        capsys,
        ["calibrate", good_csv, "-o", result, "--report", out_dir / "missing_dir" / "r.html"],
        "r.html",
        "cannot write the report",
        "output folder does not exist",
        folders=[out_dir],
    )
    assert "missing_dir" in line
    result.unlink()
    assert_refused(
        capsys,
        ["calibrate", good_csv, "-o", result, "--report", out_dir / "missing_dir" / "r.html"],
        "r.html",
        folders=[out_dir],
    )
    assert not result.exists()


@pytest.mark.parametrize("case", ["folder", "same file", "the input"])
def test_calibrate_bad_output_paths(case, capsys, good_csv, out_dir):
    args = {
        "folder": ["-o", out_dir],
        "same file": ["-o", out_dir / "x.json", "--report", out_dir / "x.json"],
        "the input": ["-o", good_csv],
    }[case]
    expected = {"folder": "is a folder", "same file": "same file", "the input": "input"}[case]
    assert_refused(
        capsys, ["calibrate", good_csv, *args], expected, folders=[out_dir, good_csv.parent]
    )


def test_calibrate_writes_both_files_and_nothing_else(capsys, good_csv, out_dir):
    result, report = out_dir / "r.json", out_dir / "r.html"
    result.write_text(SENTINEL)
    code, _, err = run(capsys, ["calibrate", good_csv, "-o", result, "--report", report, "-q"])
    assert code == 0, err
    assert sorted(os.listdir(out_dir)) == ["r.html", "r.json"]
    assert read_result(result).data["input"] == str(good_csv)
    assert report.read_text().startswith("<!DOCTYPE html>")


def test_calibrate_disk_full_on_the_report_keeps_the_old_result(
    capsys, good_csv, out_dir, monkeypatch
):
    result, report = out_dir / "r.json", out_dir / "r.html"
    result.write_text(SENTINEL)
    calls = []

    def fsync(fd):  # the first file is written fine, the second finds the disk full
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)
    assert_refused(
        capsys,
        ["calibrate", good_csv, "-o", result, "--report", report],
        "r.html",
        "No space left on device",
        folders=[out_dir],
    )
    assert len(calls) == 2 and result.read_text() == SENTINEL


# ---- calibrate: inputs and options --------------------------------------------------------------
def test_partial_covariance_columns(capsys, good_csv, out_dir):
    lines = good_csv.read_text().splitlines()
    present = ["cov_00", "cov_01", "cov_02", "cov_11"]
    text = "\n".join(
        [lines[0] + "," + ",".join(present)] + [row + ",1e-10,0,0,1e-10" for row in lines[1:]]
    )
    bad = out_dir / "partial.csv"
    bad.write_text(text + "\n")
    line = assert_refused(
        capsys,
        ["calibrate", bad, "-o", out_dir / "r.json"],
        "partial.csv",
        "missing cov_03",
        folders=[out_dir],
    )
    assert "cov_55" in line and "cov_00," not in line and "cov_11," not in line


@pytest.mark.parametrize(
    "flags",
    [["--sigma-t", "1e-5"], ["--sigma-r", "1e-4"], ["--sigma-t", "1e-5", "--sigma-r", "1e-4"]],
)
def test_dataset_refuses_pose_noise_options(flags, capsys, tmp_path, out_dir):
    dataset = tmp_path / "DATASET"
    dataset.mkdir()  # refused before the folder is even read
    line = assert_refused(
        capsys,
        ["calibrate", dataset, *flags, "-o", out_dir / "r.json"],
        "DATASET",
        "to an observations.csv only",
        "--sigma-px",
        folders=[out_dir, dataset],
    )
    for flag in flags[::2]:
        assert flag in line


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--sigma-px", "0.1"], "--sigma-px applies to a DATASET folder only"),
        (["--level", "pose"], "--level applies to a DATASET folder only"),
        (["--refine-intrinsics"], "--refine-intrinsics applies to a DATASET"),
        (["--sigma-t", "1e-5"], "--sigma-t does not apply: every row gives its own noise"),
        (["--sigma-r", "-1"], "--sigma-r must be a positive number"),
    ],
)
def test_observations_refuse_options_that_do_not_apply(flags, expected, capsys, good_csv, out_dir):
    assert_refused(
        capsys,
        ["calibrate", good_csv, *flags, "-o", out_dir / "r.json"],
        expected,
        folders=[out_dir],
    )


def test_sigma_options_apply_where_rows_give_none(capsys, good_csv, out_dir):
    """Without sigma columns --sigma-t / --sigma-r are the noise, and calibrate accepts them."""
    rows = [line.split(",") for line in good_csv.read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if name not in ("sigma_t", "sigma_r")]
    plain = out_dir / "plain.csv"
    plain.write_text("\n".join(",".join(r[i] for i in keep) for r in rows) + "\n")
    code, _, err = run(
        capsys,
        [
            "calibrate",
            plain,
            "--sigma-t",
            "2e-5",
            "--sigma-r",
            "1e-4",
            "-o",
            out_dir / "r.json",
            "-q",
        ],
    )
    assert code == 0, err
    info = json.loads((out_dir / "r.json").read_text())["info"]
    assert info["noise"].startswith("sigma_t = 2e-05 m, sigma_r = 0.0001 rad; per-pose error")
    measurement = json.loads((out_dir / "r.json").read_text())["measurement_noise"]
    assert measurement == {"kind": "given", "sigma_t_m": 2e-5, "sigma_r_rad": 1e-4}


# ---- malformed result.json ----------------------------------------------------------------------
def _index(data, name):
    return data["covariance"]["order"].index(name)


def _mutate(data: dict, case: str) -> dict:
    d = copy.deepcopy(data)
    C = d["covariance"]["matrix"]
    i, j = _index(d, "dtheta1"), _index(d, "dalpha1")
    s = np.sqrt(C[i][i] * C[j][j])
    if case == "covariance null":
        d["covariance"] = None
    elif case == "1x1 covariance":
        d["covariance"]["matrix"] = [[1e-8]]
    elif case == "asymmetric":
        C[i][j] += 0.5 * s
    elif case == "not PSD":
        C[i][j] = C[j][i] = 2.0 * s  # a correlation of 2
    elif case == "negative variance":
        C[i][i] = -C[i][i]
    elif case == "singular T_cam_base":
        d["T_cam_base"]["matrix"][2][:3] = [0.0, 0.0, 0.0]
    elif case == "reflection":
        for r in range(3):
            d["T_M_target"]["matrix"][r][0] *= -1
    elif case == "last row":
        d["T_cam_base"]["matrix"][3] = [0.0, 0.0, 0.1, 1.0]
    elif case == "non-finite":
        d["error_parameters"]["dtheta1"]["value"] = float("nan")
    elif case == "infinite matrix entry":
        d["T_M_target"]["matrix"][0][3] = float("inf")
    elif case == "null value":
        d["error_parameters"]["da5"]["sigma"] = None
    elif case == "missing key":
        del d["T_M_target"]
    elif case == "missing parameter":
        del d["error_parameters"]["da5"]
    elif case == "unknown parameter":
        d["error_parameters"]["dd6"] = {"value": 0.0, "sigma": 1e-6}
    elif case == "held with a sigma":
        d["error_parameters"]["dd1"]["sigma"] = 1e-6
    elif case == "order lacks a tangent":
        k = _index(d, "T_M_target.rz")
        del d["covariance"]["order"][k]
        d["covariance"]["matrix"] = [r[:k] + r[k + 1 :] for r in C[:k] + C[k + 1 :]]
    elif case == "wrong mechanism":
        d["mechanism"] = KnownPoses().to_toml_dict()
    elif case == "negative per-pose sigma":
        d["per_pose_error"]["terms"][0]["sigma"] = -1e-5
    elif case == "unknown measurement kind":
        d["measurement_noise"] = {"kind": "guessed"}
    elif case == "measurement lacks its sigma":
        d["measurement_noise"] = {"kind": "estimated", "sigma_t_m": 1e-5}
    elif case == "fitted rows without joints":
        d["fitted_rows"] = [{"image": "a.png"}]
    elif case in ("intrinsics cross of the wrong shape", "intrinsics cross in another order"):
        order = d["covariance"]["order"]
        d["intrinsics_covariance"] = {
            "names": ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"],
            "matrix": (1e-6 * np.eye(9)).tolist(),
            "cross_order": order if "shape" in case else order[::-1],
            "cross": [[0.0] * 9] * (3 if "shape" in case else len(order)),
        }
    else:
        raise AssertionError(case)
    return d


MALFORMED = {
    "covariance null": "covariance must be a JSON object, got null",
    "1x1 covariance": "covariance.matrix is 1x1, expected 24x24",
    "asymmetric": "not symmetric: entry (dtheta1, dalpha1)",
    "not PSD": "covariance.matrix is not positive semi-definite",
    "negative variance": "the variance of dtheta1 is -",
    "singular T_cam_base": "T_cam_base.matrix: rotation part is not a rotation",
    "reflection": "T_M_target.matrix: rotation part is not a rotation",
    "last row": "T_cam_base.matrix: last row must be 0 0 0 1",
    "non-finite": "non-finite number NaN",
    "infinite matrix entry": "non-finite number Infinity",
    "null value": "error_parameters.da5.sigma must be a number, got null",
    "missing key": "lacks T_M_target",
    "missing parameter": "error_parameters lacks da5",
    "unknown parameter": "error_parameters has dd6",
    "held with a sigma": "dd1 is held (fixed) but its sigma is 1e-06",
    "order lacks a tangent": "covariance.order lacks T_M_target.rz",
    "wrong mechanism": "not a parameter of the known platform poses",
    "negative per-pose sigma": "per_pose_error is malformed",
    "unknown measurement kind": "unknown measurement noise kind 'guessed'",
    "measurement lacks its sigma": "measurement_noise is malformed ('sigma_r_rad')",
    "fitted rows without joints": "fitted_rows must list rows with the mechanism's joint values",
    "intrinsics cross of the wrong shape": "intrinsics_covariance.cross must be 24 x 9",
    "intrinsics cross in another order": "intrinsics_covariance.cross_order must be covariance",
}


def _commands(model: Path, good_csv: Path, out: Path, other: Path) -> dict[str, list]:
    return {
        "compare": ["compare", other, model, "--report", out / "compare.html"],
        "report": ["report", model, "-o", out / "report.html"],
        "validate": [
            "validate",
            good_csv,
            "--model",
            model,
            "-o",
            out / "validation.json",
            "--in-sample",
        ],  # fmt: skip
        "compensate": ["compensate", "--model", model, "--direction=-1,0.1,0"],
        "export-geometry": ["export-geometry", "--model", model, "-o", out / "geometry.toml"],
        "identifiability": ["identifiability", "--model", model, "--grid", "3"],
    }


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_result_is_refused_by_every_reader(
    case, capsys, good_result, good_csv, out_dir, second_result
):
    model = out_dir / "bad_result.json"
    model.write_text(json.dumps(_mutate(good_result, case), indent=1))  # NaN/Infinity literals
    for name in ("report.html", "validation.json", "geometry.toml", "compare.html"):
        (out_dir / name).write_text(SENTINEL)
    for argv in _commands(model, good_csv, out_dir, second_result).values():
        assert_refused(capsys, argv, "bad_result.json", MALFORMED[case], folders=[out_dir])


def test_a_good_result_is_read_by_every_reader(
    capsys, result_path, good_csv, out_dir, second_result
):
    for command, argv in _commands(result_path, good_csv, out_dir, second_result).items():
        code, _, err = run(capsys, [*argv, "-q"] if command != "compensate" else argv)
        assert code == 0, (command, err)


def test_malformed_result_via_the_entry_point(good_result, tmp_path):
    model = tmp_path / "result.json"
    model.write_text(json.dumps(_mutate(good_result, "covariance null")))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "spherical_calib.cli.main",
            "export-geometry",
            "--model",
            str(model),
            "-o",
            str(tmp_path / "g.toml"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and "covariance must be a JSON object" in proc.stderr
    assert sorted(os.listdir(tmp_path)) == ["result.json"]


def _spec_layout(data: dict) -> dict:
    """SPEC §5.3's layout: held parameters left out of covariance.order and the matrix."""
    d = copy.deepcopy(data)
    order, C = d["covariance"]["order"], np.array(d["covariance"]["matrix"])
    keep = [k for k, n in enumerate(order) if not d["error_parameters"].get(n, {}).get("fixed")]
    d["covariance"]["order"] = [order[k] for k in keep]
    d["covariance"]["matrix"] = C[np.ix_(keep, keep)].tolist()
    return d


def test_both_covariance_layouts_and_the_mechanism_key_give_one_model(
    good_result, tmp_path, capsys
):
    variants = {"today": good_result, "spec": _spec_layout(good_result)}
    assert len(variants["spec"]["covariance"]["order"]) == 24  # dd1, dd5 held
    bar = FiveBar(read_result_from(good_result, tmp_path).geometry)
    nested, bare = copy.deepcopy(good_result), copy.deepcopy(good_result)
    nested["mechanism"] = bar.to_toml_dict()
    bare["mechanism"] = bar.to_toml_dict()["mechanism"]
    for d in (nested, bare):
        del d["nominal_geometry"]
    variants |= {"nested mechanism": nested, "bare mechanism": bare}
    models = {k: read_result_from(v, tmp_path, k) for k, v in variants.items()}
    ref = models["today"]
    assert ref.fixed == ("dd1", "dd5") and ref.covariance.shape == (26, 26)
    for name, m in models.items():
        np.testing.assert_array_equal(m.covariance, ref.covariance, err_msg=name)
        np.testing.assert_array_equal(m.parameters, ref.parameters, err_msg=name)
        assert m.geometry.to_toml_dict() == ref.geometry.to_toml_dict(), name
    # The pointing uncertainty, from the covariance, is the same whatever the layout.
    sigma = {}
    for name in ("today", "spec"):
        code, out, err = run(
            capsys,
            [
                "compensate",
                "--model",
                tmp_path / f"{name}.json",
                "--direction=-1,0.2,0.1",
                "--json",
            ],
        )
        assert code == 0, err
        sigma[name] = json.loads(out)["pointing_sigma_arcmin"]
    assert sigma["today"] == sigma["spec"] and sigma["today"] > 0


def read_result_from(data: dict, folder: Path, name: str = "result"):
    path = folder / f"{name}.json"
    path.write_text(json.dumps(data))
    return read_result(path)


def test_a_result_of_another_mechanism_is_read_and_refused_where_unsupported(
    good_result, tmp_path, capsys
):
    d = copy.deepcopy(good_result)
    d["mechanism"] = KnownPoses().to_toml_dict()
    d["error_parameters"] = {}
    del d["fitted_rows"]  # the five-bar's rows (q1, q5) are not this mechanism's
    k = [i for i, n in enumerate(d["covariance"]["order"]) if n.startswith("T_")]
    C = np.array(d["covariance"]["matrix"])
    d["covariance"] = {
        "order": [d["covariance"]["order"][i] for i in k],
        "matrix": C[np.ix_(k, k)].tolist(),
    }
    model = read_result_from(d, tmp_path, "known")
    assert model.mechanism.kind == "known-poses" and model.covariance.shape == (12, 12)
    assert_refused(
        capsys,
        ["compensate", "--model", tmp_path / "known.json", "--direction=-1,0,0"],
        "known.json",
        "compensate needs a five-bar result",
        folders=[tmp_path],
    )


# ---- other commands' outputs --------------------------------------------------------------------
def test_model_commands_check_outputs_first(capsys, result_path, good_csv, out_dir):
    missing = out_dir / "missing_dir"
    directions = out_dir / "d.csv"
    directions.write_text("x,y,z\n-1,0,0\n")
    cases = [
        (["export-geometry", "--model", result_path, "-o", missing / "g.toml"], "g.toml"),
        (["validate", good_csv, "--model", result_path, "-o", missing / "v.json"], "v.json"),
        (
            [
                "compensate",
                "--model",
                result_path,
                "--directions",
                directions,
                "-o",
                missing / "q.csv",
            ],
            "q.csv",
        ),
        (["report", result_path, "-o", missing / "r.html"], "r.html"),
        (["report", result_path, "-o", result_path], "overwrite an input"),
    ]
    for argv, fragment in cases:
        assert_refused(capsys, argv, fragment, folders=[out_dir, result_path.parent])


def test_validate_refuses_sigma_options_with_a_dataset(capsys, result_path, tmp_path):
    dataset = tmp_path / "DATASET"
    dataset.mkdir()
    assert_refused(
        capsys,
        ["validate", dataset, "--model", result_path, "--sigma-t", "1e-5"],
        "DATASET",
        "--sigma-t applies to an observations.csv only",
        folders=[tmp_path],
    )


def _described_dataset(root: Path) -> Path:
    """A DATASET with its description files but no pictures (enough to check outputs)."""
    root.mkdir()
    write_dataset_files(
        root, ["images/0.png"], np.zeros((1, 2)), default_camera(), default_target()
    )
    return root


def test_detect_checks_its_outputs_before_detecting(capsys, tmp_path):
    root = _described_dataset(tmp_path / "ds")
    (root / "observations.csv").mkdir()
    assert_refused(capsys, ["detect", root], "observations.csv", "is a folder", folders=[root])


def test_failing_detection_leaves_earlier_outputs_untouched(capsys, tmp_path):
    root = _described_dataset(tmp_path / "ds")  # its one picture does not exist
    for name in ("observations.csv", "detections.json"):
        (root / name).write_text(SENTINEL)
    assert_refused(
        capsys,
        ["detect", root, "--min-pictures", "1"],
        "joints.csv",
        "only 0 of 1 pictures",
        folders=[root],
    )


def test_calibrate_dataset_checks_the_detection_outputs(capsys, tmp_path):
    root = _described_dataset(tmp_path / "ds")
    (root / "detections.json").mkdir()
    assert_refused(
        capsys,
        ["calibrate", root, "-o", tmp_path / "r.json"],
        "detections.json",
        "is a folder",
        folders=[tmp_path],
    )


def test_simulate_and_demo_check_their_folders(capsys, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text(SENTINEL)
    assert_refused(
        capsys, ["simulate", afile, "--grid", "2"], "afile", "is not a folder", folders=[tmp_path]
    )
    assert_refused(
        capsys, ["simulate", afile / "sub", "--grid", "2"], "is not a folder", folders=[tmp_path]
    )
    assert_refused(capsys, ["demo", afile, "--grid", "2"], "afile", folders=[tmp_path])
    sim = tmp_path / "sim"
    (sim / "truth.json").mkdir(parents=True)
    assert_refused(
        capsys, ["simulate", sim, "--grid", "2"], "truth.json", "is a folder", folders=[tmp_path]
    )
    demo = tmp_path / "demo"
    (demo / "report.html").mkdir(parents=True)
    assert_refused(
        capsys, ["demo", demo, "--grid", "2"], "report.html", "is a folder", folders=[tmp_path]
    )


def test_vision_commands_check_outputs_first(capsys, tmp_path):
    from spherical_calib.vision.target import save_target

    save_target(default_target(), tmp_path / "target.json")
    (tmp_path / "pictures").mkdir()
    assert_refused(
        capsys,
        ["board", tmp_path / "target.json", "-o", tmp_path],
        "is a folder",
        folders=[tmp_path],
    )
    assert_refused(
        capsys,
        [
            "camera",
            tmp_path / "pictures",
            "--target",
            tmp_path / "target.json",
            "-o",
            tmp_path / "missing" / "camera.json",
        ],
        "camera.json",
        "output folder does not exist",
        folders=[tmp_path],
    )


# ---- identifiability: where the placement comes from --------------------------------------------
def _placement(out: str) -> tuple[str, np.ndarray, np.ndarray]:
    data = json.loads(out)
    p = data["placement"]
    return p["source"], np.array(p["T_cam_base"]["matrix"]), np.array(p["T_M_target"]["matrix"])


def test_identifiability_default_placement_is_said(capsys):
    code, out, err = run(capsys, ["identifiability", "--grid", "3"])
    assert code == 0, err
    assert "placement (T_cam_base, T_M_target): the built-in default scene" in out
    code, out, _ = run(capsys, ["identifiability", "--grid", "3", "--json"])
    source, X, Y = _placement(out)
    assert "built-in default" in source
    np.testing.assert_array_equal(X, default_T_cam_base())


def test_identifiability_placement_from_a_scene(capsys, tmp_path, good_csv):
    X = make_pose(so3_exp(np.array([0.3, -1.2, 0.4])), np.array([0.01, -0.02, 0.31]))
    Y = make_pose(so3_exp(np.array([3.0, 0.1, -0.05])), np.array([-0.016, 0.012, 0.013]))
    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps({"T_cam_base": {"matrix": X.tolist()}, "T_M_target": {"matrix": Y.tolist()}})
    )
    code, out, err = run(
        capsys, ["identifiability", "--poses", good_csv, "--scene", scene, "--json"]
    )
    assert code == 0, err
    source, X_used, Y_used = _placement(out)
    assert "scene.json" in source
    np.testing.assert_array_equal(X_used, X)
    np.testing.assert_array_equal(Y_used, Y)
    bad = tmp_path / "bad_scene.json"
    X[0, 0] = 2.0
    bad.write_text(
        json.dumps({"T_cam_base": {"matrix": X.tolist()}, "T_M_target": {"matrix": Y.tolist()}})
    )
    assert_refused(
        capsys,
        ["identifiability", "--scene", bad],
        "bad_scene.json",
        "T_cam_base.matrix: rotation part is not a rotation",
    )
    bad.write_text(json.dumps({"T_cam_base": {"matrix": X.tolist()}}))
    assert_refused(
        capsys, ["identifiability", "--scene", bad], "bad_scene.json", "lacks T_M_target"
    )


def test_identifiability_placement_from_a_dataset_and_a_model(
    capsys, tmp_path, good_csv, result_path
):
    """The data were simulated with the camera 0.30 m away, the built-in scene has 0.25 m: the
    placement found from the detections must be the true one (to the noise and the small
    errors, ~0.1 mm), not the default, 5 cm off."""
    dataset = tmp_path / "DATASET"
    dataset.mkdir()
    (dataset / "observations.csv").write_bytes(good_csv.read_bytes())
    code, out, err = run(capsys, ["identifiability", "--dataset", dataset, "--json"])
    assert code == 0, err
    source, X, _ = _placement(out)
    assert "detections of" in source and "DATASET" in source
    assert json.loads(out)["poses"]["n"] == 25  # the data set's own poses
    assert np.max(np.abs(X[:3, 3] - T_CAM_BASE_TRUE[:3, 3])) < 1e-3
    assert np.max(np.abs(X[:3, :3] - T_CAM_BASE_TRUE[:3, :3])) < 2e-3
    assert np.max(np.abs(default_T_cam_base()[:3, 3] - T_CAM_BASE_TRUE[:3, 3])) > 0.04
    code, out, err = run(capsys, ["identifiability", "--poses", good_csv, "--dataset", dataset])
    assert code == 0 and f"the detections of {dataset}" in out, err
    code, out, err = run(capsys, ["identifiability", "--model", result_path, "--json"])
    assert code == 0, err
    source, X, Y = _placement(out)
    model = read_result(result_path)
    assert "result.json" in source
    np.testing.assert_array_equal(X, model.T_cam_base)
    np.testing.assert_array_equal(Y, model.T_M_target)


def test_identifiability_refuses_what_does_not_apply(capsys, tmp_path, good_csv, result_path):
    empty = tmp_path / "EMPTY"
    empty.mkdir()
    assert_refused(
        capsys,
        ["identifiability", "--dataset", empty],
        "EMPTY",
        "run 'spherical-calib detect' first",
    )
    assert_refused(
        capsys, ["identifiability", "--poses", good_csv, "--grid", "4"], "--grid does not apply"
    )
    geometry = tmp_path / "g.toml"
    assert main(["export-geometry", "--model", str(result_path), "-o", str(geometry), "-q"]) == 0
    assert_refused(
        capsys,
        ["identifiability", "--model", result_path, "--geometry", geometry],
        "--mechanism do not apply with --model",
    )
