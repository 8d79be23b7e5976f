"""The measurement-system study on a small sweep: known trends, and the same repeatability
measure on a folder of pictures of a static target."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.render import render_with_options
from spherical_calib.vision.study import (
    METRICS,
    StudyScene,
    measurement_study,
    plot_study,
    pose_errors,
    pose_spread,
    repeatability_from_images,
)


@pytest.fixture(scope="module")
def study():
    sweeps = {"tilt_deg": (0.0, 35.0), "noise_std": (0.5, 8.0)}
    return measurement_study(sweeps=sweeps, n_repeats=3, rng=np.random.default_rng(0))


def test_study_trends(study):
    tilt = {r.value: r for r in study.tables["tilt_deg"]}
    noise = {r.value: r for r in study.tables["noise_std"]}
    assert all(r.n_ok == r.n_pictures == 3 for rows in study.tables.values() for r in rows)
    # A board facing the camera measures its tilt poorly (weak perspective); tilted, well.
    assert tilt[0.0].accuracy["r_tilt_arcsec"] > 2 * tilt[35.0].accuracy["r_tilt_arcsec"]
    # More sensor noise, more spread.
    assert noise[8.0].repeatability["t_depth_um"] > 2 * noise[0.5].repeatability["t_depth_um"]
    assert noise[8.0].corner_rms_px > noise[0.5].corner_rms_px
    # Depth is the weak direction of a PnP pose.
    for rows in study.tables.values():
        for r in rows:
            assert r.predicted["t_depth_um"] > 3 * r.predicted["t_lateral_um"]
    assert study.recommended["tilt_deg"] == 35.0
    assert "max_noise_std" in study.recommended
    text = study.format_tables()
    assert "tilt_deg" in text and "recommended" in text


def test_study_plots(study):
    figures = plot_study(study)
    assert len(figures) == 2 and all(len(f.axes) == 2 for f in figures)


def test_pose_error_measures():
    T = make_pose(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([0.01, 0.02, 0.25]))
    moved = T.copy()
    moved[:3, 3] += [3e-6, -4e-6, 1e-5]
    errors = pose_errors(moved[None], T)
    assert errors["t_lateral_um"] == pytest.approx(np.sqrt((9 + 16) / 2))
    assert errors["t_depth_um"] == pytest.approx(10.0)
    spread = pose_spread(np.stack([T, moved]))
    assert spread["t_depth_um"] == pytest.approx(10.0 / np.sqrt(2))
    assert spread["r_tilt_arcsec"] == pytest.approx(0.0, abs=1e-6)


def test_repeatability_from_a_folder_of_a_static_target(tmp_path):
    scene = StudyScene()
    target = scene.target()
    rng = np.random.default_rng(3)
    for k in range(4):
        image = render_with_options(scene.T_cam_target(), target, scene.camera,
                                    scene.render_options(), rng)  # fmt: skip
        cv2.imwrite(str(tmp_path / f"{k}.png"), image)
    (tmp_path / "empty.png").write_bytes(b"")
    result = repeatability_from_images(tmp_path, target, scene.camera)
    assert len(result.images) == 4 and result.rejected == (("empty.png", "unreadable image"),)
    # The spread recomputed independently (NumPy's sample std, SciPy's rotation mean and log).
    T = result.T_cam_target
    sd_t_um = np.std(T[:, :3, 3], axis=0, ddof=1) * 1e6
    rotations = Rotation.from_matrix(T[:, :3, :3])
    dr = (rotations * rotations.mean().inv()).as_rotvec()
    sd_r_arcsec = np.std(dr, axis=0, ddof=1) * np.degrees(3600.0)
    expected = {
        "t_lateral_um": np.sqrt(np.mean(sd_t_um[:2] ** 2)),
        "t_depth_um": sd_t_um[2],
        "r_tilt_arcsec": np.sqrt(np.mean(sd_r_arcsec[:2] ** 2)),
        "r_roll_arcsec": sd_r_arcsec[2],
    }
    assert set(result.spread) == set(expected) == set(METRICS)
    for m in METRICS:
        assert result.spread[m] == pytest.approx(expected[m], rel=1e-6), m
    for m in METRICS:
        assert 0 < result.spread[m] < 3 * result.predicted[m]
    assert "t_depth_um" in result.summary()
    (tmp_path / "nothing").mkdir()
    with pytest.raises(InputError, match="no pictures"):
        repeatability_from_images(tmp_path / "nothing", target, scene.camera)
