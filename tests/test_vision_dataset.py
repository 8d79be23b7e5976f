"""DATASET folders: write, read and validate, detect end to end with broken pictures."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from spherical_calib import pipeline
from spherical_calib.exceptions import InputError
from spherical_calib.io.dataset import read_dataset, write_joints
from spherical_calib.io.observations import read_observations
from spherical_calib.kinematics.lie import make_pose, so3_exp, so3_log
from spherical_calib.pipeline import detect_dataset, write_dataset
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.render import RenderOptions
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
# A small camera keeps the tests fast: 640 x 512 px, f 1800 px, some distortion.
CAMERA = Camera((640, 512), np.array([[1800.0, 0, 319.5], [0, 1800, 255.5], [0, 0, 1]]),
                np.array([-0.1, 0.2, 1e-4, -1e-4, 0.0]))  # fmt: skip


def poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    R = so3_exp(np.c_[rng.normal(0, 0.25, (n, 2)), rng.uniform(-1, 1, n)])
    centre = np.array([TARGET.size[0] / 2, TARGET.size[1] / 2, 0.0])
    t = np.c_[rng.normal(0, 0.003, (n, 2)), np.full(n, 0.2)] - R @ centre
    return rng.uniform(-0.7, 0.7, (n, 2)), make_pose(R, t)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("vision") / "dataset"
    q, T = poses(6, seed=1)
    written = write_dataset(root, q, T, CAMERA, TARGET, RenderOptions(), np.random.default_rng(2),
                            progress=False)  # fmt: skip
    return written


def copy_of(written, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(written.root, root)
    return root


def test_written_dataset_reads_back(dataset):
    ds = read_dataset(dataset.root)
    assert ds.images == dataset.images == tuple(f"images/{k:04d}.png" for k in range(6))
    np.testing.assert_array_equal(ds.q, dataset.q)
    assert ds.camera == CAMERA and ds.target == TARGET
    assert all(ds.image_path(k).is_file() for k in range(len(ds)))
    assert not list(dataset.root.rglob("*.part*"))


def test_rendering_is_reproducible_whatever_the_workers(dataset, tmp_path):
    again = write_dataset(tmp_path / "again", dataset.q, dataset.T_cam_target, CAMERA, TARGET,
                          RenderOptions(), np.random.default_rng(2), progress=False,
                          workers=1)  # fmt: skip
    for name in dataset.images:
        assert (again.root / name).read_bytes() == (dataset.root / name).read_bytes()


def test_detect_dataset_with_broken_pictures(dataset, tmp_path):
    root = copy_of(dataset, tmp_path)
    (root / "images/0001.png").write_bytes(b"truncated")
    (root / "images/0004.png").unlink()
    result = detect_dataset(root, workers=2, progress=False)
    assert result.n_ok == 4
    rejected = dict(result.rejected)
    assert rejected == {
        "images/0001.png": "unreadable image",
        "images/0004.png": "unreadable image",
    }
    obs = read_observations(root / "observations.csv")
    assert obs.image == ("images/0000.png", "images/0002.png", "images/0003.png", "images/0005.png")
    assert obs.covariance is not None and obs.covariance.shape == (4, 6, 6)
    keep = [0, 2, 3, 5]
    np.testing.assert_allclose(obs.q, dataset.q[keep])
    for k, row in enumerate(keep):
        T_true = dataset.T_cam_target[row]
        err = np.r_[obs.T_cam_target[k, :3, 3] - T_true[:3, 3],
                    so3_log(obs.T_cam_target[k, :3, :3] @ T_true[:3, :3].T)]  # fmt: skip
        assert err @ np.linalg.solve(obs.covariance[k], err) < 27.9
    assert np.all(obs.sigma_t > 0) and np.all(obs.sigma_r > 0)
    det = json.loads((root / "detections.json").read_text())
    assert det["n_pictures"] == 6 and det["n_ok"] == 4
    assert det["target"] == TARGET.as_dict() and det["camera"] == CAMERA.as_dict()
    entry = det["pictures"][0]
    assert entry["status"] == "ok" and len(entry["corner_ids"]) == 35
    assert len(entry["corners_px"]) == 35 and entry["rms_px"] < 0.05
    assert det["pictures"][1]["reason"] == "unreadable image"
    assert "rejected (2)" in result.summary()


def test_workers_and_backends_agree(dataset):
    a = detect_dataset(dataset.root, workers=1, progress=False, write=False)
    b = detect_dataset(dataset.root, workers=2, progress=False, write=False, backend="process")
    for x, y in zip(a.detections, b.detections, strict=True):
        np.testing.assert_array_equal(x.T_cam_target, y.T_cam_target)
        np.testing.assert_array_equal(x.corners_px, y.corners_px)


def test_too_few_pictures_is_input_error_and_writes_nothing(dataset, tmp_path):
    root = copy_of(dataset, tmp_path)
    for k in range(4):
        (root / f"images/000{k}.png").write_bytes(b"")
    with pytest.raises(InputError) as err:
        detect_dataset(root, progress=False)
    assert "only 2 of 6 pictures gave a usable pose (minimum 3)" in str(err.value)
    assert "images/0000.png: unreadable image" in str(err.value)
    assert not (root / "observations.csv").exists() and not (root / "detections.json").exists()


@pytest.mark.parametrize(
    "joints, message",
    [
        ("image,q1\nimages/0000.png,0\n", "header lacks column(s) q5"),
        ("image,q1,q5\n", "no pictures"),
        ("image,q1,q5\nimages/0000.png,0,nan\n", "column 'q5' is not finite"),
        ("image,q1,q5\nimages/0000.png,zero,0\n", "column 'q1' is not a number"),
        ("image,q1,q5\nimages/0000.png,0\n", "has 2 fields"),
        ("image,q1,q5\na.png,0,0\na.png,1,1\n", "already listed in row 1"),
        ("image,q1,q5\n,0,0\n", "column 'image' is empty"),
    ],
)
def test_bad_joints_file(dataset, tmp_path, joints, message):
    root = copy_of(dataset, tmp_path)
    (root / "joints.csv").write_text(joints)
    with pytest.raises(InputError) as err:
        read_dataset(root)
    assert message in str(err.value)
    assert err.value.file == str(root / "joints.csv")


def test_missing_pieces(dataset, tmp_path):
    with pytest.raises(InputError, match="data set folder not found"):
        read_dataset(tmp_path / "nowhere")
    root = copy_of(dataset, tmp_path)
    (root / "camera.json").unlink()
    with pytest.raises(InputError, match="camera.json: file not found"):
        read_dataset(root)


def test_write_dataset_cleans_up_on_failure(tmp_path, monkeypatch):
    q, T = poses(3, seed=4)
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return np.zeros((CAMERA.height, CAMERA.width), np.uint8)

    monkeypatch.setattr(pipeline, "render_with_options", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        write_dataset(tmp_path / "out", q, T, CAMERA, TARGET, progress=False, workers=1)
    assert not (tmp_path / "out").exists()


def test_write_joints_round_trip(tmp_path):
    q = np.random.default_rng(0).normal(size=(4, 2))
    names = [f"im{k}.png" for k in range(4)]
    write_joints(tmp_path / "joints.csv", names, q)
    from spherical_calib.io.dataset import read_joints

    images, q2 = read_joints(tmp_path / "joints.csv")
    assert images == tuple(names)
    np.testing.assert_array_equal(q2, q)
