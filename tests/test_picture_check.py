"""The live check on the real ChArUco photographs (issue 27): the four pass; a blurred one, one
with a quarter of the points and a blank one do not; a partial view with enough points does.
Its measures against independent references (a Monte Carlo of the pose, scipy's chi-square),
and ``detect DATASET --check`` (SPEC §9.2)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.stats import chi2

import spherical_calib.cli.main as cli
from spherical_calib.kinematics.lie import so3_exp
from spherical_calib.vision.camera import load_camera
from spherical_calib.vision.capture import (
    PictureChecker,
    PictureCheckOptions,
    load_picture,
    noise_ratio_limit,
    outline_sigmas,
)
from spherical_calib.vision.target import load_target

DATA = Path(__file__).parent / "data" / "real_charuco"
CAMERA = load_camera(DATA / "camera.json")
TARGET = load_target(DATA / "target.json")
NAMES = ("0", "6", "8", "13")


@pytest.fixture(scope="module")
def photos() -> dict[str, np.ndarray]:
    return {n: load_picture(DATA / "images" / f"{n}.jpg", CAMERA) for n in NAMES}


@pytest.fixture(scope="module")
def checker() -> PictureChecker:
    """A checker for the measures (``measure`` does not change it)."""
    return PictureChecker(TARGET, CAMERA)


@pytest.fixture(scope="module")
def poses(photos, checker) -> dict[str, np.ndarray]:
    return {n: checker.measure(g, n).detection.T_cam_target for n, g in photos.items()}


def keep_only(gray: np.ndarray, T: np.ndarray, squares: tuple[float, float, float, float]):
    """The picture with everything but a rectangle of the board (x0, y0, x1, y1, in squares)
    painted over with the picture's median grey."""
    s = TARGET.square_length
    x0, y0, x1, y1 = (v * s for v in squares)
    w, h = TARGET.size

    def px(xy):
        p = np.c_[np.asarray(xy, float), np.zeros(len(xy))] @ T[:3, :3].T + T[:3, 3]
        return np.round(CAMERA.pixel_from_camera_point(p)).astype(np.int32)

    mask = np.zeros_like(gray)
    cv2.fillPoly(mask, [px([[-w, -h], [2 * w, -h], [2 * w, 2 * h], [-w, 2 * h]])], 1)
    cv2.fillPoly(mask, [px([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])], 0)
    out = gray.copy()
    out[mask.astype(bool)] = int(np.median(gray))
    return out


def test_the_real_photographs_pass_the_live_check(photos):
    """In a session's order: the first three are not judged on noise (no reference yet), the
    fourth against their median; each passes every test."""
    checker = PictureChecker(TARGET, CAMERA)
    results = [checker.check(photos[n], n) for n in NAMES]
    for n, r in zip(NAMES, results, strict=True):
        assert r.ok, (n, r.reason)
        assert r.n_corners == 24 and r.outline_sigmas < 1.0
    # Two of them have the board's edge outside the image (the former check's rejection), one
    # a quarter of its board clipped (the former 1% limit): both are kept now.
    assert min(r.margin_px for r in results) < 0
    assert max(r.clipped_fraction for r in results) > 0.2
    assert [math.isnan(r.noise_reference_px) for r in results] == [True, True, True, False]
    median = float(np.median([r.sigma_px for r in results[:3]]))
    assert results[3].noise_reference_px == pytest.approx(median)


def test_a_blurred_real_photograph_is_rejected(photos, checker):
    for n in NAMES:  # sigma 3 px: the markers are no longer read
        r = checker.measure(cv2.GaussianBlur(photos[n], (0, 0), 3.0), n)
        assert not r.ok and not r.detection.ok, n
    # sigma 2 px on the sharpest of them: still detected, the blur test rejects it.
    r = checker.measure(cv2.GaussianBlur(photos["6"], (0, 0), 2.0), "6")
    assert r.detection.ok and not r.ok and r.reason.startswith("not sharp: edge blur"), r.reason


def test_a_quarter_of_the_points_is_rejected_half_a_board_is_kept(photos, poses, checker):
    for n in NAMES:
        T = poses[n]
        # Three quarters of the board masked (one quadrant left): too few corners found.
        r = checker.measure(keep_only(photos[n], T, (0, 0, 2.5, 3.5)), n)
        assert not r.ok, n
        # A quarter of the points (6 of 24, a 2 x 3 block with its markers): a pose, but one
        # that does not determine the board (its outline predicted to 3.8-7 corner sigmas).
        r = checker.measure(keep_only(photos[n], T, (0, 0, 3, 4)), n)
        assert r.detection.ok and r.n_corners == 6, (n, r.reason)
        assert not r.ok and r.reason.startswith("too few points for a pose"), (n, r.reason)
        # Half the board (12 of 24 points): a partial view with enough points, kept.
        r = checker.measure(keep_only(photos[n], T, (0, 0, 5, 4)), n)
        assert r.ok and r.n_corners == 12, (n, r.reason)


def test_a_blank_picture_is_rejected(photos, checker):
    for level in (0, 128, 255):
        r = checker.measure(np.full_like(photos["0"], level), "blank")
        assert not r.ok and r.reason == "no marker of the target found"


def test_noise_is_judged_against_the_camera(photos):
    """The real photographs' noise (0.57-0.74 px, the lens model's residual) passes against
    their own median and fails against a camera of a third of it."""
    fair = PictureChecker(TARGET, CAMERA, PictureCheckOptions(noise_sigma_px=0.64))
    assert all(fair.check(photos[n], n).ok for n in NAMES)
    strict = PictureChecker(TARGET, CAMERA)
    for _ in range(3):
        strict.remember(0.2)
    r = strict.check(photos["0"], "0")
    assert not r.ok and r.reason.startswith("noisy corners: 0.679 px, 3.40x the camera's 0.200")
    assert strict.noise_reference_px == pytest.approx(0.2)  # a rejected picture is not counted


def test_outline_sigmas_against_a_monte_carlo_of_the_pose(photos, checker):
    """The predicted spread of the outline against poses drawn from the detection's covariance
    (Exp of [dt, dr] as the covariance's convention) and projected: the largest per-point
    standard deviation along its worst direction agrees to the draws' precision."""
    d = checker.measure(photos["8"], "8").detection
    rng = np.random.default_rng(3)
    n = 4000
    xi = rng.multivariate_normal(np.zeros(6), d.covariance, size=n)
    outline = TARGET.outline()
    R, t = d.T_cam_target[:3, :3], d.T_cam_target[:3, 3]
    uv = np.stack([CAMERA.pixel_from_camera_point(outline @ (so3_exp(x[3:]) @ R).T + t + x[:3])
                   for x in xi])  # fmt: skip
    worst = max(np.linalg.eigvalsh(np.cov(uv[:, k].T))[-1] for k in range(len(outline)))
    expected = math.sqrt(worst) / d.sigma_px
    assert outline_sigmas(CAMERA, d, outline) == pytest.approx(expected, rel=4 / math.sqrt(2 * n))


@pytest.mark.parametrize("dof", [2, 6, 10, 42, 200])
def test_the_noise_limit_is_the_chi_square_quantile(dof):
    exact = math.sqrt(chi2.ppf(0.999, dof) / dof)
    assert noise_ratio_limit(1.0, dof) == pytest.approx(exact, rel=1e-6)
    assert noise_ratio_limit(2.0, dof) == max(2.0, noise_ratio_limit(1.0, dof))


# ---- detect DATASET --check -------------------------------------------------------------------
@pytest.fixture(autouse=True)
def vision_commands(monkeypatch):
    if "vision_commands" not in cli.COMMAND_MODULES:
        monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "vision_commands"))


@pytest.fixture(scope="module")
def checked_dataset(tmp_path_factory, photos) -> Path:
    """The four photographs, the sharpest one blurred by 2 px, and a blank picture."""
    root = tmp_path_factory.mktemp("checked")
    (root / "images").mkdir()
    for name in ("camera.json", "target.json"):
        shutil.copy(DATA / name, root / name)
    rows = []
    for k, n in enumerate(NAMES):
        shutil.copy(DATA / "images" / f"{n}.jpg", root / "images" / f"{n}.jpg")
        rows.append(f"images/{n}.jpg,{0.1 * k},0")
    cv2.imwrite(str(root / "images" / "blurred.png"), cv2.GaussianBlur(photos["6"], (0, 0), 2.0))
    cv2.imwrite(str(root / "images" / "blank.png"), np.full_like(photos["6"], 128))
    rows += ["images/blurred.png,0.4,0", "images/blank.png,0.5,0"]
    (root / "joints.csv").write_text("image,q1,q5\n" + "\n".join(rows) + "\n")
    return root


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_detect_check_records_each_verdict_and_drops_the_rejected(checked_dataset, capsys):
    code, out, err = run(capsys, "detect", str(checked_dataset), "--check", "--workers", "1")
    assert code == 0, err
    assert "4 of 6 pictures usable" in out
    assert "images/blurred.png: check: not sharp: edge blur" in out
    data = json.loads((checked_dataset / "detections.json").read_text())
    checks = {p["image"]: p["check"] for p in data["pictures"]}
    assert all(checks[f"images/{n}.jpg"]["ok"] for n in NAMES)
    assert all(checks[f"images/{n}.jpg"]["reason"] is None for n in NAMES)
    assert not checks["images/blurred.png"]["ok"]
    assert checks["images/blurred.png"]["reason"].startswith("not sharp: edge blur")
    assert checks["images/blank.png"] == {**checks["images/blank.png"], "ok": False,
                                          "reason": "no marker of the target found"}  # fmt: skip
    # The noise of each was judged against the set's own: the median of the five with a pose
    # that pass the other tests (the four photographs).
    reference = {c["noise_reference_px"] for n, c in checks.items() if n.endswith(".jpg")}
    sigmas = [p["sigma_px"] for p in data["pictures"][:4]]
    assert len(reference) == 1
    assert reference.pop() == pytest.approx(float(np.median(sigmas)), abs=1e-6)
    # The blurred picture has a pose (detections.json keeps it) but is not an observation.
    by_image = {p["image"]: p for p in data["pictures"]}
    assert by_image["images/blurred.png"]["status"] == "ok"
    images = (checked_dataset / "observations.csv").read_text()
    assert "blurred.png" not in images and images.count(".jpg") == 4

    code, out, err = run(capsys, "detect", str(checked_dataset), "--check", "--keep-rejected",
                         "--json", "--workers", "1")  # fmt: skip
    assert code == 0, err
    summary = json.loads(out)
    assert summary["n_ok"] == 5 and [r["image"] for r in summary["rejected"]] == [
        "images/blank.png"
    ]
    assert "blurred.png" in (checked_dataset / "observations.csv").read_text()
    assert json.loads((checked_dataset / "detections.json").read_text())["check_options"][
        "keep_rejected"
    ]


def test_detect_without_check_has_no_verdicts_and_keep_rejected_needs_check(
    checked_dataset, capsys
):
    code, _, err = run(capsys, "detect", str(checked_dataset), "--workers", "1", "-q")
    assert code == 0, err
    data = json.loads((checked_dataset / "detections.json").read_text())
    assert all("check" not in p for p in data["pictures"]) and "check_options" not in data
    assert "blurred.png" in (checked_dataset / "observations.csv").read_text()
    code, _, err = run(capsys, "detect", str(checked_dataset), "--keep-rejected")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--keep-rejected applies with --check only" in err
