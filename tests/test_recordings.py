"""Recordings in (issue 28, SPEC §10): ``import-bag`` and ``import-video``.

Every recording is simulated (:mod:`spherical_calib.recordings.simulated`), so the truth that
the DATASET must hold is known independently of the import: each stop's true joints and true
time interval, each frame's true exposure time, the camera clock's offset. The bags are
written by ``rosbags`` itself (ROS 1, ROS 2 sqlite3 and MCAP; raw and compressed images).

The default suite uses a 6-stop recording at 640x512 px (about 80 frames); the issue's full
scenario (16 stops, then a calibration of the DATASET against the simulated truth) is
``slow``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from spherical_calib.acquisition.simulated import simulated, simulated_scene
from spherical_calib.cli.main import main
from spherical_calib.io.dataset import read_dataset, read_joints
from spherical_calib.kinematics.mechanism import FiveBar, KnownPoses, Parameters
from spherical_calib.recordings.simulated import (
    simulate_recording,
    write_bag,
    write_video_and_log,
)
from spherical_calib.recordings.still import (
    JointStream,
    column_tolerances,
    find_still_periods,
)
from spherical_calib.simulation import Device
from spherical_calib.vision.camera import Camera, save_camera
from spherical_calib.vision.target import save_target
from spherical_calib.workflow import default_target

pytest.importorskip("rosbags")

#: Half the default camera (same field of view): 640 x 512 px, f 1350 px.
CAMERA = Camera((640, 512), np.array([[1350.0, 0, 319.5], [0, 1350, 255.5], [0, 0, 1]]),
                np.zeros(5))  # fmt: skip
TARGET = default_target()
OFFSET_S = 0.04  # the camera's clock runs 40 ms ahead: the import must find -40 ms
IMAGE, JOINTS = "/camera/image_raw", "/joint_states"


def grid_plan(n: int, limit_deg: float) -> np.ndarray:
    """n x n stops over +-limit_deg, in a serpentine order (rad). Shape (n * n, 2)."""
    g = np.radians(np.linspace(-limit_deg, limit_deg, n))
    return np.array([[a, b] for i, a in enumerate(g) for b in (g if i % 2 == 0 else g[::-1])])


def make_recording(plan: np.ndarray, seed: int, camera: Camera = CAMERA):
    """The simulated device (seeded), its true stops (command + positioning error) and a
    recording of it standing at them in turn."""
    device = simulated(FiveBar(), seed=seed)
    X, Y = simulated_scene(device.mechanism, camera, TARGET, plan)
    rng = np.random.default_rng([seed, 7])
    stops = plan + rng.normal(size=plan.shape) * device.positioning_sigma
    rec = simulate_recording(device.truth(X, Y), camera, TARGET, stops, still_s=1.0, move_s=0.5,
                             clock_offset_s=OFFSET_S, seed=seed)  # fmt: skip
    return device, rec


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    """camera.json, target.json, a 6-stop recording, its frames (rendered once) and the
    reference import of its ROS 2 sqlite3 bag of mono8 images."""
    d = tmp_path_factory.mktemp("recordings")
    save_camera(CAMERA, d / "camera.json")
    save_target(TARGET, d / "target.json")
    plan = np.radians([[-15.0, -15.0], [-15.0, 15.0], [0.0, 5.0], [15.0, 15.0], [15.0, -15.0],
                       [0.0, -20.0]])  # fmt: skip
    device, rec = make_recording(plan, seed=11)
    frames = list(rec.frames())
    write_bag(d / "ref", rec, storage="sqlite3", frames=iter(frames))
    code, out, err = run_cli(import_argv(d, d / "ref", d / "ref_ds"))
    assert code == 0, err
    return {"dir": d, "rec": rec, "frames": frames, "device": device, "stdout": out}


def run_cli(argv) -> tuple[int, str, str]:
    """Run the command line in-process, capturing stdout and stderr."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def import_argv(kit_dir: Path, bag, out, *extra) -> list:
    return ["import-bag", bag, "-o", out, "--camera", kit_dir / "camera.json", "--target",
            kit_dir / "target.json", "--image-topic", IMAGE, "--joints-topic", JOINTS,
            *extra]  # fmt: skip


def dataset_contents(root: Path) -> dict[str, bytes]:
    """Every file of a DATASET but recording.json (which names its source), by path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "recording.json"}  # fmt: skip


def assert_matches_truth(root: Path, rec, n_stops: int) -> dict:
    """The DATASET holds one picture per stop, none from a motion, each row within 0.001 deg
    of its stop's true joints, and its readings' scatter is the encoder's; returns
    recording.json."""
    ds = read_dataset(root)
    log = json.loads((root / "recording.json").read_text())
    taken = [p for p in log["periods"] if p["status"] == "taken"]
    assert len(ds) == len(taken) == n_stops, [p["reason"] for p in log["periods"]]
    half = 0.5 * rec.exposure_s
    stops = []
    for p in taken:
        t = rec.frame_times[p["frame"]]  # the frame's true exposure
        stop = rec.still_at(t - half, t + half)
        assert stop is not None, f"picture {p['image']} was exposed during a motion"
        stops.append(stop)
    assert sorted(stops) == list(range(n_stops))  # one picture per stop
    images, q = read_joints(root / "joints.csv")
    assert list(images) == [p["image"] for p in taken]
    err_deg = np.degrees(np.abs(q - rec.stops[stops]))
    assert np.max(err_deg) < 1e-3, err_deg
    sd = np.array([[p["sd"]["q1"], p["sd"]["q5"]] for p in taken])
    sigma = np.radians(0.5 / 3600)  # the simulated encoder noise
    assert np.all(np.abs(sd / sigma - 1.0) < 0.3), sd / sigma  # ~100 readings each
    assert (root / "camera.json").read_bytes() == (root.parent / "camera.json").read_bytes()
    assert (root / "target.json").read_bytes() == (root.parent / "target.json").read_bytes()
    return log


def assert_offset(log: dict, rec) -> None:
    """The offset found is the true one (-OFFSET_S) within one frame period."""
    o = log["time_offset"]
    period = float(np.median(np.diff(rec.frame_times)))
    assert not o["given"]
    assert abs(o["offset_s"] + OFFSET_S) < period, o


def assert_refused(code: int, err: str, out_dir: Path, *words: str) -> None:
    """Exit 2, one stderr line naming the problem, no DATASET and nothing half-made."""
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]
    assert not out_dir.exists()
    assert not [p for p in out_dir.parent.iterdir() if p.name.startswith(f".{out_dir.name}.")]


# ---- still periods (numpy) ------------------------------------------------------------------
def test_still_periods_are_the_stops_and_their_means_the_stops_joints():
    """A synthetic stream: stops of known joints and times joined by cosine moves, readings
    at 100 Hz with noise. One period per stop, each inside its stop's true interval (no
    reading of a motion), its mean within 4 standard errors of the stop's joints, its sd the
    noise's; a pause shorter than --still-s is reported too short."""
    rng = np.random.default_rng(5)
    sigma = 3e-6
    stops = rng.uniform(-0.5, 0.5, (5, 2))
    durations = [1.0, 0.8, 0.35, 1.3, 0.9]  # the third is a pause, not a stop
    t, q, intervals, now = [], [], [], 0.0
    for k, (s, d) in enumerate(zip(stops, durations, strict=True)):
        tk = np.arange(now, now + d, 0.01)
        t.append(tk)
        q.append(np.repeat(s[None], len(tk), axis=0))
        intervals.append((now, now + d))
        now += d
        if k + 1 < len(stops):
            tm = np.arange(now, now + 0.4, 0.01)
            w = 0.5 * (1 - np.cos(np.pi * (tm - now) / 0.4))
            t.append(tm)
            q.append(s + w[:, None] * (stops[k + 1] - s))
            now += 0.4
    t, q = np.concatenate(t), np.concatenate(q)
    q = q + rng.normal(size=q.shape) * sigma
    stream = JointStream(t, q, ("q1", "q5"))
    periods = find_still_periods(stream, column_tolerances([True, True], 5e-5, 1e-5), 0.5)
    assert [p.still for p in periods] == [True, True, False, True, True]
    for p, s, (a, b) in zip(periods, stops, intervals, strict=True):
        assert a <= p.start_s and p.end_s <= b  # only readings of the standstill
        assert np.all(np.abs(p.mean - s) < 4 * sigma / np.sqrt(p.n))
        if p.still:
            assert np.all(np.abs(p.sd / sigma - 1) < 0.3)
            assert p.duration_s > (b - a) - 0.15  # shortened by the steadiness window only


def test_a_slow_creep_is_cut_into_pieces_within_the_tolerance():
    """A joint creeping by 0.4 tolerance per second passes every 0.1 s window; a 10 s creep
    spans 4 tolerances and is cut into pieces each within one."""
    t = np.arange(0.0, 10.0, 0.01)
    q = np.stack([4e-5 * t, np.zeros_like(t)], axis=1)
    periods = find_still_periods(JointStream(t, q, ("q1", "q5")), np.array([1e-4, 1e-4]), 0.5)
    assert len(periods) >= 4
    assert all(p.spread <= 1.0 for p in periods)
    assert sum(p.n for p in periods) == len(t)


def test_raw_images_decode_to_the_luma_of_their_channels():
    """mono8 as is; bgr8 and rgb8 (with row padding) to 0.299 R + 0.587 G + 0.114 B."""
    from spherical_calib.vision.frames import gray_from_raw

    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    luma = rgb.astype(float) @ [0.299, 0.587, 0.114]
    padded = np.zeros((5, 7 * 3 + 3), np.uint8)
    padded[:, :21] = rgb.reshape(5, 21)
    assert np.max(np.abs(gray_from_raw("rgb8", 7, 5, 24, padded.tobytes()) - luma)) <= 0.51
    padded[:, :21] = rgb[:, :, ::-1].reshape(5, 21)
    assert np.max(np.abs(gray_from_raw("bgr8", 7, 5, 24, padded.tobytes()) - luma)) <= 0.51
    mono = rng.integers(0, 256, (5, 8), dtype=np.uint8)
    assert np.array_equal(gray_from_raw("mono8", 7, 5, 8, mono.tobytes()), mono[:, :7])
    with pytest.raises(ValueError, match="mono16"):
        gray_from_raw("mono16", 7, 5, 14, bytes(70))
    with pytest.raises(ValueError, match="does not fit"):
        gray_from_raw("mono8", 7, 5, 7, bytes(20))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 6),
    noise=st.floats(0.0, 0.4),
    still_s=st.floats(0.2, 1.0),
)
def test_still_period_invariants(seed, n, noise, still_s):
    """Any stream of stops, ramps and noise: the periods are in time order and disjoint, each
    within one tolerance on every joint, each still one lasting --still-s, its mean inside its
    readings' range."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(n):
        parts.append(np.repeat(rng.uniform(-5, 5, (1, 2)), rng.integers(5, 150), axis=0))
        parts.append(np.linspace(parts[-1][-1], rng.uniform(-5, 5, 2), rng.integers(2, 60)))
    q = np.concatenate(parts) + rng.normal(size=(sum(map(len, parts)), 2)) * noise
    t = np.cumsum(rng.uniform(0.005, 0.015, len(q)))
    periods = find_still_periods(JointStream(t, q, ("q1", "q5")), np.ones(2), still_s)
    for a, b in zip(periods[:-1], periods[1:], strict=True):
        assert a.last < b.first
    for p in periods:
        z = q[p.first : p.last + 1]
        assert np.all(np.ptp(z, axis=0) <= 1.0 + 1e-12) and p.n == len(z)
        assert np.all((z.min(axis=0) - 1e-12 <= p.mean) & (p.mean <= z.max(axis=0) + 1e-12))
        assert p.still == (p.duration_s >= still_s)


# ---- import-bag --------------------------------------------------------------------------------
def test_import_bag_takes_one_picture_per_stop_with_the_mean_reading(kit):
    """6 stops: 6 pictures, none exposed during a motion, each row within 0.001 deg of its
    stop's true joints, the 40 ms clock offset found within one frame period, the summary
    table lists every still period."""
    root = kit["dir"] / "ref_ds"
    log = assert_matches_truth(root, kit["rec"], 6)
    assert_offset(log, kit["rec"])
    assert "6 pictures from 6 still periods" in kit["stdout"]
    assert kit["stdout"].count(" taken") == 6


@pytest.mark.parametrize(
    ("storage", "image_format"),
    [("ros1", "mono8"), ("mcap", "bgr8"), ("sqlite3", "png")],
)
def test_the_same_recording_in_every_bag_format_gives_the_same_dataset(kit, storage,
                                                                        image_format):  # fmt: skip
    """ROS 1, ROS 2 MCAP and sqlite3 (the reference's); mono8 (the reference's), bgr8 and
    PNG-compressed images (lossless): byte for byte the DATASET of the reference bag."""
    d = kit["dir"]
    bag = d / (f"b_{storage}_{image_format}" + (".bag" if storage == "ros1" else ""))
    write_bag(bag, kit["rec"], storage=storage, image_format=image_format,
              frames=iter(kit["frames"]))  # fmt: skip
    out = d / f"ds_{storage}_{image_format}"
    code, _, err = run_cli(import_argv(d, bag, out, "-q"))
    assert code == 0, err
    assert dataset_contents(out) == dataset_contents(d / "ref_ds")


def test_a_ros2_storage_file_stands_for_its_bag(kit, tmp_path):
    """Given the sqlite3 file inside a ROS 2 bag folder, the import reads the folder."""
    db3 = next((kit["dir"] / "ref").glob("*.db3"))
    code, _, err = run_cli(import_argv(kit["dir"], db3, tmp_path / "ds", "-q"))
    assert code == 0, err
    assert dataset_contents(tmp_path / "ds") == dataset_contents(kit["dir"] / "ref_ds")


def test_a_mechanism_file_with_its_rig_imports_the_same_dataset(kit, tmp_path):
    """The import is the rig's business only through the mechanism it is given: a five-bar
    file whose camera rides the platform ([rig], SPEC §9.1) takes the same still periods and
    rows, so the DATASET is byte for byte the reference's; a misspelt [rigg] is refused."""
    (tmp_path / "m.toml").write_text('[mechanism]\ntype = "five-bar"\n[rig]\ncamera = "platform"\n')
    db3 = next((kit["dir"] / "ref").glob("*.db3"))
    out = tmp_path / "ds"
    code, _, err = run_cli(import_argv(kit["dir"], db3, out, "-q", "--mechanism",
                                       tmp_path / "m.toml"))  # fmt: skip
    assert code == 0, err
    assert dataset_contents(out) == dataset_contents(kit["dir"] / "ref_ds")
    (tmp_path / "bad.toml").write_text('[mechanism]\ntype = "five-bar"\n[rigg]\ncamera = "x"\n')
    code, _, err = run_cli(import_argv(kit["dir"], db3, tmp_path / "ds2", "-q", "--mechanism",
                                       tmp_path / "bad.toml"))  # fmt: skip
    assert code == 2 and "[rigg]" in err and not (tmp_path / "ds2").exists()


def test_jpeg_images_and_other_joint_names(kit):
    """JPEG-compressed images and a JointState that names the joints otherwise (and in the
    other order): --joint-names maps them; still one picture per stop, rows as before."""
    d = kit["dir"]
    bag = d / "b_jpeg"
    write_bag(bag, kit["rec"], storage="sqlite3", image_format="jpeg",
              joint_names=("left", "right"), frames=iter(kit["frames"]))  # fmt: skip
    out = d / "ds_jpeg"
    code, _, err = run_cli(import_argv(d, bag, out, "-q", "--joint-names", "left=q1,right=q5"))
    assert code == 0, err
    assert_matches_truth(out, kit["rec"], 6)
    ref = read_joints(d / "ref_ds" / "joints.csv")
    assert np.array_equal(read_joints(out / "joints.csv")[1], ref[1])


def test_a_given_time_offset_is_used_and_a_contradicted_one_is_warned_about(kit, caplog):
    """--time-offset overrides the estimate (-40 ms: the reference DATASET again). One of
    +0.6 s pairs each period with frames of the stop before it, which stood still too, so
    only the clocks can tell: the import warns that the motions say otherwise."""
    d = kit["dir"]
    out = d / "ds_given"
    code, _, err = run_cli(import_argv(d, d / "ref", out, "-q", "--time-offset", "-0.04"))
    assert code == 0, err
    log = json.loads((out / "recording.json").read_text())
    assert log["time_offset"]["given"] and log["time_offset"]["offset_s"] == -0.04
    assert dataset_contents(out) == dataset_contents(d / "ref_ds")
    assert "paired with the wrong readings" not in caplog.text
    out = d / "ds_wrong"
    code, _, err = run_cli(import_argv(d, d / "ref", out, "--time-offset", "0.6"))
    assert code == 0, err
    assert "--time-offset +600.0 ms, but the motions seen in both streams say" in caplog.text
    assert "paired with the wrong readings" in caplog.text


def test_bad_input_exits_2_with_one_line_and_no_dataset(kit, tmp_path):
    """A topic not in the bag, a topic of the wrong type, joint names that do not match, no
    still period, a truncated bag (ROS 1, sqlite3, MCAP), pictures of another size than
    camera.json's, an output folder that is not empty."""
    d = kit["dir"]
    out = tmp_path / "ds"
    topics = ["--image-topic", "/nope", "--joints-topic", JOINTS]
    code, _, err = run_cli(import_argv(d, d / "ref", out)[:-4] + topics)
    assert_refused(code, err, out, "/nope", "no such topic", IMAGE)
    topics = ["--image-topic", JOINTS, "--joints-topic", JOINTS]
    code, _, err = run_cli(import_argv(d, d / "ref", out)[:-4] + topics)
    assert_refused(code, err, out, "sensor_msgs/msg/JointState", "expected")
    bag = d / "b_jpeg"  # names its joints left, right
    if not bag.exists():
        write_bag(bag, kit["rec"], image_format="jpeg", joint_names=("left", "right"),
                  frames=iter(kit["frames"]))  # fmt: skip
    code, _, err = run_cli(import_argv(d, bag, out))
    assert_refused(code, err, out, "left, right", "--joint-names")
    code, _, err = run_cli(import_argv(d, bag, out, "--joint-names", "left=q1,right=q7"))
    assert_refused(code, err, out, "q7", "not a joint")
    code, _, err = run_cli(import_argv(d, d / "ref", out, "--still-s", "5"))
    assert_refused(code, err, out, "no still period")
    for name, src in (("cut.bag", d / "b_ros1_mono8.bag"), ("cut_sqlite3", d / "ref"),
                      ("cut_mcap", d / "b_mcap_bgr8")):  # fmt: skip
        if not src.exists():
            storage = "ros1" if name.endswith(".bag") else "mcap"
            write_bag(src, kit["rec"], storage=storage, frames=iter(kit["frames"]))
        cut = tmp_path / name
        if src.is_dir():
            shutil.copytree(src, cut)
            data = next(p for p in cut.iterdir() if p.suffix in (".db3", ".mcap"))
        else:
            shutil.copyfile(src, cut)
            data = cut
        data.write_bytes(data.read_bytes()[: int(data.stat().st_size * 0.7)])
        code, _, err = run_cli(import_argv(d, cut, out))
        assert_refused(code, err, out, str(cut), "cannot read the bag")
    small = tmp_path / "small.json"
    save_camera(Camera((320, 256), CAMERA.K / 2 + np.diag([0, 0, 0.5]), CAMERA.dist), small)
    argv = import_argv(d, d / "ref", out)
    argv[argv.index(d / "camera.json")] = small
    code, _, err = run_cli(argv)
    assert_refused(code, err, out, "640x512", "320x256")
    out.mkdir()
    (out / "x").write_text("")
    code, _, err = run_cli(import_argv(d, d / "ref", out))
    assert code == 2 and "not empty" in err and (out / "x").exists()


def test_a_picture_that_fails_the_live_check_skips_its_period(kit, tmp_path, monkeypatch):
    """The live check's verdict decides: a period whose picture it rejects is skipped with the
    check's reason in the table and recording.json, the others are taken (the check's own
    criteria are tested with acquire)."""
    from spherical_calib.recordings import importer

    real = importer.PictureChecker

    class Picky(real):
        def check(self, gray, name="<picture>"):
            result = real.check(self, gray, name)
            return replace(result, ok=False, reason="too dark") if "0003" in name else result

    monkeypatch.setattr(importer, "PictureChecker", Picky)
    out = tmp_path / "ds"
    code, stdout, err = run_cli(import_argv(kit["dir"], kit["dir"] / "ref", out))
    assert code == 0, err
    log = json.loads((out / "recording.json").read_text())
    assert [p["status"] for p in log["periods"]] == ["taken"] * 2 + ["skipped"] + ["taken"] * 3
    assert log["periods"][2]["reason"] == "live check: too dark"
    assert "skipped    live check: too dark" in stdout
    assert read_dataset(out).images == tuple(f"images/{k:04d}.png" for k in (1, 2, 4, 5, 6))


def test_zero_header_stamps_are_refused(kit, tmp_path):
    """A JointState publisher that leaves the header empty: exit 2, naming the topic."""
    from spherical_calib.recordings.simulated import EPOCH_NS

    rec = replace(kit["rec"], joint_times=np.full(len(kit["rec"].joint_times), -EPOCH_NS / 1e9))
    write_bag(tmp_path / "bag", rec, frames=iter(kit["frames"][:3]))
    out = tmp_path / "ds"
    code, _, err = run_cli(import_argv(kit["dir"], tmp_path / "bag", out))
    assert_refused(code, err, out, JOINTS, "header stamp is 0")


def test_without_rosbags_the_command_names_the_extra(kit, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # import fails
    out = tmp_path / "ds"
    code, _, err = run_cli(import_argv(kit["dir"], kit["dir"] / "ref", out))
    assert_refused(code, err, out, "rosbags", "spherical_calib[bags]")


def test_known_poses_from_pose_and_transform_topics(kit, tmp_path):
    """A known-poses device (a robot reporting its flange pose): the same stops as platform
    poses, on a PoseStamped topic and on a TransformStamped one; each row is the stop's true
    pose (within 5 standard errors of the mean, and 0.001 deg)."""
    from spherical_calib.kinematics.lie import quat_to_matrix

    rec = kit["rec"]
    T_base_M = rec.truth.model.pose_and_jacobian(rec.truth.errors.vector, rec.stops)[0]
    stops = np.array([_pose_row(T) for T in T_base_M[:3]])
    mech = KnownPoses()
    truth = Device(Parameters.zero(mech), rec.truth.T_cam_base, rec.truth.T_M_target,
                   mechanism=mech)  # fmt: skip
    poses = simulate_recording(truth, CAMERA, TARGET, stops, still_s=1.0, move_s=0.5,
                               clock_offset_s=OFFSET_S, seed=3,
                               encoder_sigma=np.array([1e-6] * 3 + [1e-6] * 4))  # fmt: skip
    frames = list(poses.frames())
    (tmp_path / "m.toml").write_text('[mechanism]\ntype = "known-poses"\n')
    for kind in ("PoseStamped", "TransformStamped"):
        bag = tmp_path / kind
        write_bag(bag, poses, frames=iter(frames), pose_type=kind, joints_topic="/flange")
        out = tmp_path / f"ds_{kind}"
        argv = import_argv(kit["dir"], bag, out, "-q", "--mechanism", tmp_path / "m.toml")
        argv[argv.index("--joints-topic")] = "--pose-topic"
        argv[argv.index(JOINTS)] = "/flange"
        code, _, err = run_cli(argv)
        assert code == 0, err
        images, q = read_joints(out / "joints.csv", mech.joint_names)
        log = json.loads((out / "recording.json").read_text())
        taken = [p for p in log["periods"] if p["status"] == "taken"]
        assert len(taken) == 3
        for p, row in zip(taken, q, strict=True):
            t = poses.frame_times[p["frame"]]
            k = poses.still_at(t - 0.01, t + 0.01)
            # 1 um noise per reading: within 5 standard errors of the mean
            assert np.max(np.abs(row[:3] - poses.stops[k, :3])) < 5e-6 / np.sqrt(p["n_readings"])
            R = quat_to_matrix(row[3:]) @ quat_to_matrix(poses.stops[k, 3:]).T
            angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            assert angle < 1e-3


def _pose_row(T: np.ndarray) -> np.ndarray:
    from spherical_calib.kinematics.lie import matrix_to_quat

    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


SERIAL = """
[mechanism]
type = "serial"
name = "two axes and a slide"
[[mechanism.joint]]
type = "revolute"
theta_deg = 0.0
d_m = 0.0
a_m = 0.0
alpha_deg = -90.0
limits_deg = [-90.0, 90.0]
[[mechanism.joint]]
type = "revolute"
theta_deg = 0.0
d_m = 0.05
a_m = 0.0
alpha_deg = 90.0
limits_deg = [-90.0, 90.0]
[[mechanism.joint]]
type = "prismatic"
theta_deg = 0.0
d_m = 0.0
a_m = 0.0
alpha_deg = 0.0
limits_m = [0.0, 0.02]
"""


def test_a_serial_chain_with_a_slide(kit, tmp_path):
    """A serial chain of two revolute joints and a prismatic one (SPEC §5.1): its joints
    q1..q3 from the JointState by name, the slide judged by --still-tol-m; one picture per
    stop, the angles within 0.001 deg and the slide within 5 standard errors of the truth."""
    from spherical_calib.kinematics.mechanism import load_mechanism

    (tmp_path / "m.toml").write_text(SERIAL)
    mech = load_mechanism(tmp_path / "m.toml")
    plan = np.array([[0.0, 0.0, 0.005], [np.radians(8), np.radians(-6), 0.012],
                     [np.radians(-7), np.radians(5), 0.008]])  # fmt: skip
    device = simulated(mech, seed=4)
    X, Y = simulated_scene(mech, CAMERA, TARGET, plan)
    rec = simulate_recording(device.truth(X, Y), CAMERA, TARGET, plan, still_s=1.0, move_s=0.5,
                             clock_offset_s=OFFSET_S, seed=4,
                             encoder_sigma=device.encoder_sigma)  # fmt: skip
    bag = tmp_path / "bag"
    write_bag(bag, rec, storage="mcap")
    out = tmp_path / "ds"
    code, _, err = run_cli(import_argv(kit["dir"], bag, out, "-q", "--mechanism",
                                       tmp_path / "m.toml"))  # fmt: skip
    assert code == 0, err
    images, q = read_joints(out / "joints.csv", mech.joint_names)
    log = json.loads((out / "recording.json").read_text())
    taken = [p for p in log["periods"] if p["status"] == "taken"]
    assert len(taken) == 3
    for p, row in zip(taken, q, strict=True):
        t = rec.frame_times[p["frame"]]
        k = rec.still_at(t - 0.01, t + 0.01)
        assert k is not None
        assert np.max(np.degrees(np.abs(row[:2] - rec.stops[k, :2]))) < 1e-3
        se = device.encoder_sigma[2] / np.sqrt(p["n_readings"])
        assert abs(row[2] - rec.stops[k, 2]) < 5 * se


# ---- import-video ------------------------------------------------------------------------------
def test_video_frames_come_with_the_videos_times(tmp_path):
    """A 12.5 fps lossless video: frame k at k / 12.5 s, the pictures unchanged; with
    ``wanted`` only those frames."""
    from spherical_calib.vision.frames import VideoFrames, write_video

    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (24, 32), dtype=np.uint8) for _ in range(6)]
    write_video(tmp_path / "v.mkv", frames, 12.5, (32, 24))
    with VideoFrames(tmp_path / "v.mkv") as v:
        got = list(v.frames())
    assert [k for k, _, _ in got] == list(range(6))
    assert np.allclose([t for _, t, _ in got], np.arange(6) / 12.5, atol=1e-6)
    assert all(np.array_equal(g, f) for (_, _, g), f in zip(got, frames, strict=True))
    with VideoFrames(tmp_path / "v.mkv") as v:
        assert [k for k, _, _ in v.frames({1, 4})] == [1, 4]


def test_a_joint_log_of_poses_is_read_sorted_and_normalised(tmp_path):
    """LOG.csv of a known-poses device: rows sorted by t, quaternions normalised (within 1e-3
    of unit), a non-unit one and a repeated time refused with their row."""
    from spherical_calib.exceptions import InputError
    from spherical_calib.recordings.video import read_joints_log

    head = "t,bx,by,bz,bqw,bqx,bqy,bqz\n"
    log = tmp_path / "log.csv"
    log.write_text(head + "0.2,1,2,3,1.0005,0,0,0\n0.1,4,5,6,0,0.6,0.8,0\n")
    stream = read_joints_log(log, KnownPoses())
    assert np.array_equal(stream.t, [0.1, 0.2]) and stream.quaternion == 3
    assert np.allclose(stream.q, [[4, 5, 6, 0, 0.6, 0.8, 0], [1, 2, 3, 1, 0, 0, 0]])
    log.write_text(head + "0.1,1,2,3,1,0,0,0\n0.2,1,2,3,0.9,0,0,0\n")
    with pytest.raises(InputError, match="row 2.*unit quaternion"):
        read_joints_log(log, KnownPoses())
    log.write_text(head + "0.1,1,2,3,1,0,0,0\n0.1,1,2,3,1,0,0,0\n")
    with pytest.raises(InputError, match="appears twice"):
        read_joints_log(log, KnownPoses())


def test_import_video_with_a_joint_log(kit, tmp_path):
    """A lossless video (frame times from the video) and LOG.csv on the video's clock, the
    log 40 ms off: one picture per stop, rows within 0.001 deg, the offset found; a log
    without a joint column is refused."""
    shutil.copyfile(kit["dir"] / "camera.json", tmp_path / "camera.json")
    shutil.copyfile(kit["dir"] / "target.json", tmp_path / "target.json")
    video, log_csv = tmp_path / "rec.mkv", tmp_path / "log.csv"
    write_video_and_log(video, log_csv, kit["rec"], iter(kit["frames"]))
    out = tmp_path / "ds"
    setup = ["--camera", tmp_path / "camera.json", "--target", tmp_path / "target.json"]
    code, _, err = run_cli(["import-video", video, "--joints-log", log_csv, "-o", out, "-q",
                            *setup])  # fmt: skip
    assert code == 0, err
    log = assert_matches_truth(out, kit["rec"], 6)  # the video holds the recording's frames
    assert_offset(log, kit["rec"])
    bad = tmp_path / "bad.csv"
    bad.write_text("t,q1\n0,0\n1,0\n")
    out2 = tmp_path / "ds2"
    code, _, err = run_cli(["import-video", video, "--joints-log", bad, "-o", out2, *setup])
    assert_refused(code, err, out2, "bad.csv", "q5")


# ---- the full scenario -----------------------------------------------------------------
@pytest.mark.slow
def test_sixteen_stops_then_calibrate_within_the_chi2_bound(tmp_path):
    """The issue's target: 16 stops (10 Hz camera, 100 Hz joints with noise, camera clock
    +40 ms), ROS 2 bag -> exactly 16 pictures, none from a motion, rows within 0.001 deg, the
    offset within one frame period; detect + calibrate: NEES of the 14 errors against the
    simulated truth within chi2(14)'s two-sided 99.9% interval."""
    from spherical_calib.kinematics.geometry import PARAMETER_NAMES

    save_camera(CAMERA, tmp_path / "camera.json")
    save_target(TARGET, tmp_path / "target.json")
    device, rec = make_recording(grid_plan(4, 22.0), seed=3)
    write_bag(tmp_path / "bag", rec, storage="mcap")
    ds = tmp_path / "ds"
    code, _, err = run_cli(import_argv(tmp_path, tmp_path / "bag", ds, "-q"))
    assert code == 0, err
    log = assert_matches_truth(ds, rec, 16)
    assert_offset(log, rec)
    assert run_cli(["detect", ds, "-q"])[0] == 0
    assert run_cli(["calibrate", ds, "-o", tmp_path / "result.json", "-q"])[0] == 0
    result = json.loads((tmp_path / "result.json").read_text())
    est = np.array([result["error_parameters"][n]["value"] for n in PARAMETER_NAMES])
    order = result["covariance"]["order"]
    idx = [order.index(n) for n in PARAMETER_NAMES]
    C = np.array(result["covariance"]["matrix"])[np.ix_(idx, idx)]
    d = est - device.errors.vector
    nees = float(d @ np.linalg.solve(C, d))
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 14)
    images, q = read_joints(ds / "joints.csv")
    taken = [p for p in log["periods"] if p["status"] == "taken"]
    stops = [rec.still_at(rec.frame_times[p["frame"]] - 0.01, rec.frame_times[p["frame"]] + 0.01)
             for p in taken]  # fmt: skip
    o = log["time_offset"]
    err = np.degrees(np.max(np.abs(q - rec.stops[stops])))
    print(
        f"\n16 stops: {len(images)} pictures, largest row error {err:.2e} deg, offset "
        f"{1e3 * o['offset_s']:+.1f} +- {1e3 * o['sigma_s']:.1f} ms "
        f"(true {-1e3 * OFFSET_S:+.1f}), NEES/14 {nees / 14:.3f} "
        f"(bounds {lo / 14:.3f} to {hi / 14:.3f})"
    )
    assert lo < nees < hi, nees / 14


def test_no_hidden_folder_is_left_after_a_failure_inside_the_import(kit, tmp_path, monkeypatch):
    """A failure after the pictures are being written (here: the live check raising) leaves
    neither DATASET nor the hidden folder it was being built in."""
    from spherical_calib.recordings import importer

    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(importer, "_write_files", boom)
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        main([str(a) for a in import_argv(kit["dir"], kit["dir"] / "ref", out, "-q")])
    assert not out.exists()
    assert os.listdir(tmp_path) == []
