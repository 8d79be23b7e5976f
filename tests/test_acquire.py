"""``spherical-calib acquire`` (issue 17, SPEC §8): devices, cameras, the live check, nothing
lost on failure, interruption or crash, resume, and plan -> acquire -> detect -> calibrate on
the simulated device.

The device and camera commands are small Python scripts written by the tests (one that works,
one that fails, one that hangs), so every reading the DATASET must hold is known independently:
the fake read command prints the last command plus a known offset.
"""

from __future__ import annotations

import functools
import io
import json
import logging
import math
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import stats

from spherical_calib.acquisition.commands import CommandTemplate, parse_readings, run_command
from spherical_calib.acquisition.devices import (
    installed_devices,
    load_device,
    parse_typed_readings,
)
from spherical_calib.acquisition.simulated import simulated
from spherical_calib.cli.main import main
from spherical_calib.exceptions import DeviceError, InputError
from spherical_calib.io.dataset import read_dataset, read_joints
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import Camera, default_camera, save_camera
from spherical_calib.vision.capture import (
    PictureChecker,
    PictureCheckOptions,
    VideoCamera,
    board_outline_px,
    edge_blur_px,
    region_mask,
)
from spherical_calib.vision.render import RenderOptions, render_with_options
from spherical_calib.vision.target import CharucoTarget, save_target
from spherical_calib.workflow import default_target

PY = shlex.quote(sys.executable)
#: A small camera keeps detection fast: 640 x 512 px, f 1800 px, some distortion.
CAMERA = Camera((640, 512), np.array([[1800.0, 0, 319.5], [0, 1800, 255.5], [0, 0, 1]]),
                np.array([-0.1, 0.2, 1e-4, -1e-4, 0.0]))  # fmt: skip
TARGET = default_target()
PLAN = np.radians([[0.0, 0.0], [10.0, -5.0], [-20.0, 15.0], [30.0, 30.0]])
#: What the fake read command adds to the last command, rad.
OFFSET = 1e-3

FAKE = r"""
import os, shutil, signal, subprocess, sys, time

def bump(path):
    k = int(open(path).read()) + 1 if os.path.exists(path) else 1
    open(path, "w").write(str(k))
    return k

mode, a = sys.argv[1], sys.argv[2:]
if mode == "move":  # STATE COUNTER FAIL_AFTER q...: fails from move FAIL_AFTER + 1 on
    if bump(a[1]) > int(a[2]):
        print("motor fault E42", file=sys.stderr)
        sys.exit(3)
    open(a[0], "w").write(" ".join(a[3:]))
elif mode == "hang":  # PIDFILE: start a child, then hang
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    open(a[0], "w").write(f"{os.getpid()} {child.pid}")
    time.sleep(60)
elif mode == "read":  # STATE OFFSET
    q = [float(v) + float(a[1]) for v in open(a[0]).read().split()]
    print("controller ready")
    print(", ".join(repr(v) for v in q))
elif mode == "capture":  # SEQUENCE COUNTER PATH: the k-th picture of the sequence (last repeats)
    pictures = open(a[0]).read().split()
    k = bump(a[1])
    shutil.copyfile(pictures[min(k, len(pictures)) - 1], a[2])
elif mode == "capture-signal":  # PICTURE COUNTER N SIGNAL PATH: after N pictures, signal us
    if bump(a[1]) > int(a[2]):
        os.kill(os.getppid(), getattr(signal, a[3]))
        time.sleep(10)
        sys.exit(1)
    shutil.copyfile(a[0], a[4])
"""


def pose(rot, shift=(0.0, 0.0), z=0.2, target=TARGET):
    """T_cam_target: the board centred on the optical axis at depth z, turned by rot (rad)."""
    R = so3_exp(np.asarray(rot, float))
    centre = np.array([target.size[0] / 2, target.size[1] / 2, 0.0])
    return make_pose(R, np.array([shift[0], shift[1], z]) - R @ centre)


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    """camera.json, target.json, a plan, the fake script and three pictures (a good one, a
    blank one, one of the wrong size)."""
    d = tmp_path_factory.mktemp("acquire_kit")
    save_camera(CAMERA, d / "camera.json")
    save_target(TARGET, d / "target.json")
    (d / "plan.csv").write_text(
        "q1,q5\n" + "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in PLAN), encoding="utf-8"
    )
    (d / "fake.py").write_text(FAKE, encoding="utf-8")
    good = render_with_options(pose([0.2, -0.15, 0.3]), TARGET, CAMERA, RenderOptions(),
                               np.random.default_rng(7))  # fmt: skip
    cv2.imwrite(str(d / "good.png"), good)
    cv2.imwrite(str(d / "blank.png"), np.full((512, 640), 128, np.uint8))
    cv2.imwrite(str(d / "small.png"), cv2.resize(good, (320, 256)))
    return d


def templates(kit: Path, work: Path, *, fail_after: int = 10**6, pictures=("good.png",),
              offset: float = OFFSET) -> dict[str, str]:  # fmt: skip
    """--move-cmd, --read-cmd and --capture-cmd running the fake script in ``work``."""
    fake, state = shlex.quote(str(kit / "fake.py")), shlex.quote(str(work / "state"))
    seq = work / "sequence"
    seq.write_text(" ".join(str(kit / p) for p in pictures))
    return {
        "--move-cmd": f"{PY} {fake} move {state} {shlex.quote(str(work / 'moves'))} "
        f"{fail_after} {{q1}} {{q5}}",
        "--read-cmd": f"{PY} {fake} read {state} {offset!r}",
        "--capture-cmd": f"{PY} {fake} capture {shlex.quote(str(seq))} "
        f"{shlex.quote(str(work / 'shots'))} {{path}}",
    }


def acquire_argv(kit: Path, out: Path, cmds: dict[str, str], *extra: str) -> list[str]:
    argv = ["acquire", str(kit / "plan.csv"), "-o", str(out), "--camera", str(kit / "camera.json"),
            "--target", str(kit / "target.json"), "--settle-s", "0"]  # fmt: skip
    for k, v in cmds.items():
        argv += [k, v]
    return argv + list(extra)


def running(pid: int) -> bool:
    """Whether a process runs (a zombie, dead but not yet reaped by its new parent, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    if stat.exists():
        return stat.read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    return True


def run(capsys, argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_valid_dataset(root: Path, rows: list[int]) -> np.ndarray:
    """The DATASET reads back (SPEC §2.2), lists exactly the pictures of these 1-based plan
    rows, each once, each there, no temporary file left; returns the joint readings."""
    ds = read_dataset(root)
    assert ds.images == tuple(f"images/{k:04d}.png" for k in rows)
    assert all(ds.image_path(i).is_file() for i in range(len(ds)))
    assert sorted(p.name for p in (root / "images").iterdir()) == [f"{k:04d}.png" for k in rows]
    assert not [p for p in root.rglob("*") if ".tmp" in p.name or ".part" in p.name]
    return ds.q


# ---- command templates and readings --------------------------------------------------------
def test_templates_split_without_a_shell_and_fill_each_argument():
    t = CommandTemplate.parse("--move-cmd", f"{PY} -c 'import sys; print(sys.argv[1:])' "
                              "{q1} '{q5_deg:.2f} deg' ';rm -rf x'",
                              ("q1", "q5", "q1_deg", "q5_deg"))  # fmt: skip
    args = t.format({"q1": 0.5, "q5": -0.25, "q1_deg": 28.6, "q5_deg": -14.32394})
    out = run_command(args, 10.0, "the test command")
    assert out.strip() == str(["0.5", "-14.32 deg", ";rm -rf x"])  # no shell: ';' is text
    with pytest.raises(InputError, match=r"unknown placeholder \{q2\}"):
        CommandTemplate.parse("--move-cmd", "mover {q2}", ("q1", "q5"))
    with pytest.raises(InputError, match="not found"):
        CommandTemplate.parse("--read-cmd", "no-such-program-xyz {q1}", ("q1",))
    with pytest.raises(InputError, match="cannot split"):
        CommandTemplate.parse("--read-cmd", "echo 'unbalanced", ("q1",))


def test_readings_are_parsed_strictly():
    np.testing.assert_array_equal(parse_readings("hello\n0.1, -2e-3\n", ("q1", "q5"), "r"),
                                  [0.1, -2e-3])  # fmt: skip
    for bad in ("", "0.1", "0.1 0.2 0.3", "0.1 abc", "0.1 nan"):
        with pytest.raises(DeviceError):
            parse_readings(bad, ("q1", "q5"), "the read command")
    q = parse_typed_readings("10 deg, -0.1", ("q1", "q5"), (True, True))
    np.testing.assert_allclose(q, [np.radians(10.0), -0.1])
    np.testing.assert_allclose(parse_typed_readings("2mm 5°", ("d1", "q2"), (False, True)),
                               [2e-3, np.radians(5.0)])  # fmt: skip
    with pytest.raises(DeviceError, match="not in mm"):
        parse_typed_readings("3 mm 1", ("q1", "q5"), (True, True))


# ---- command devices: a working run, a failing device, a hang --------------------------------
def test_commands_acquire_a_dataset_of_the_readings(kit, tmp_path, capsys, caplog):
    caplog.set_level(logging.INFO, "spherical_calib.acquisition")
    out = tmp_path / "ds"
    cmds = templates(kit, tmp_path)
    code, stdout, err = run(capsys, acquire_argv(kit, out, cmds, "--reading-tolerance-deg",
                                                 "0.05"))  # fmt: skip
    assert code == 0, err
    q = assert_valid_dataset(out, [1, 2, 3, 4])
    np.testing.assert_allclose(q, PLAN + OFFSET, rtol=0, atol=1e-15)  # the readings, not PLAN
    assert (out / "camera.json").read_bytes() == (kit / "camera.json").read_bytes()
    assert (out / "target.json").read_bytes() == (kit / "target.json").read_bytes()
    log = json.loads((out / "acquisition.json").read_text())
    assert log["complete"] and [p["status"] for p in log["poses"]] == ["taken"] * 4
    # 1e-3 rad = 0.057 deg is beyond the 0.05 deg tolerance: reported, and still kept.
    assert all("from the command" in " ".join(p["notes"]) for p in log["poses"])
    assert "reading q1 is +0.0573 deg from the command" in caplog.text
    assert "4 of 4 planned pictures" in stdout and "next: spherical-calib detect" in stdout
    status = [r.getMessage() for r in caplog.records if "-> images/" in r.getMessage()]
    assert [m[: m.index("]") + 1] for m in status] == [f"[{k}/4]" for k in range(1, 5)]


def test_a_failing_device_exits_2_keeps_what_was_taken_and_resume_completes(kit, tmp_path, capsys):
    out = tmp_path / "ds"
    failing = templates(kit, tmp_path, fail_after=2)
    code, stdout, err = run(capsys, acquire_argv(kit, out, failing, "--retries", "1", "-q"))
    assert code == 2
    (line,) = err.strip().splitlines()
    assert "still failing at plan row 3 after 2 tries" in line and "motor fault E42" in line
    assert "Traceback" not in err
    first = assert_valid_dataset(out, [1, 2])
    # The device is repaired; --resume takes rows 3 and 4 only.
    (tmp_path / "moves").unlink()
    again = templates(kit, tmp_path, offset=2 * OFFSET)
    code, stdout, err = run(capsys, acquire_argv(kit, out, again, "--resume"))
    assert code == 0, err
    q = assert_valid_dataset(out, [1, 2, 3, 4])
    np.testing.assert_array_equal(q[:2], first)  # kept as they were
    np.testing.assert_allclose(q[2:], PLAN[2:] + 2 * OFFSET, rtol=0, atol=1e-15)
    assert "2 taken now, 2 kept from before" in stdout
    assert int((tmp_path / "moves").read_text()) == 2  # no kept pose was driven to again
    # The kept pictures count in the camera's noise: row 4 is judged against rows 1-3's.
    checks = [p["check"] for p in json.loads((out / "acquisition.json").read_text())["poses"]]
    assert checks[2]["noise_reference_px"] is None
    sigmas = [c["sigma_px"] for c in checks[:3]]
    assert checks[3]["noise_reference_px"] == pytest.approx(float(np.median(sigmas)), abs=1e-6)


def test_a_hanging_command_is_killed_with_its_children(kit, tmp_path, capsys):
    out = tmp_path / "ds"
    cmds = templates(kit, tmp_path)
    pids = tmp_path / "pids"
    cmds["--move-cmd"] = f"{PY} {shlex.quote(str(kit / 'fake.py'))} hang {shlex.quote(str(pids))}"
    argv = acquire_argv(kit, out, cmds, "--command-timeout-s", "1", "--retries", "0", "-q")
    code, _, err = run(capsys, argv)
    assert code == 2
    assert "the move command timed out after 1 s and was killed" in err
    for pid in map(int, pids.read_text().split()):  # the command and the child it started
        assert not running(pid)
    # Nothing taken: no joints.csv, but the DATASET's description files are in place.
    assert not (out / "joints.csv").exists() and (out / "camera.json").exists()


# ---- interruptions ----------------------------------------------------------------------------
@pytest.fixture
def sigint_delivered():
    """Ctrl-C reaches Python as KeyboardInterrupt: a test command started as a background job
    of a non-interactive shell inherits SIGINT ignored, and Python then leaves it so."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def test_ctrl_c_leaves_a_valid_dataset_and_resume_completes_it(kit, tmp_path, capsys,
                                                               sigint_delivered):  # fmt: skip
    out = tmp_path / "ds"
    cmds = templates(kit, tmp_path)
    fake = shlex.quote(str(kit / "fake.py"))
    cmds["--capture-cmd"] = (f"{PY} {fake} capture-signal {kit / 'good.png'} "
                             f"{tmp_path / 'shots'} 2 SIGINT {{path}}")  # fmt: skip
    code, stdout, err = run(capsys, acquire_argv(kit, out, cmds))
    assert code == 130 and "interrupted" in err and "continue with --resume" in err
    assert_valid_dataset(out, [1, 2])
    code, stdout, err = run(capsys, acquire_argv(kit, out, templates(kit, tmp_path), "--resume"))
    assert code == 0, err
    q = assert_valid_dataset(out, [1, 2, 3, 4])
    np.testing.assert_allclose(q, PLAN + OFFSET, rtol=0, atol=1e-15)


def test_a_killed_process_leaves_a_valid_dataset(kit, tmp_path, capsys):
    """SIGKILL (a crash, a power cut of the PC): no clean-up runs at all."""
    out = tmp_path / "ds"
    cmds = templates(kit, tmp_path)
    fake = shlex.quote(str(kit / "fake.py"))
    cmds["--capture-cmd"] = (f"{PY} {fake} capture-signal {kit / 'good.png'} "
                             f"{tmp_path / 'shots'} 3 SIGKILL {{path}}")  # fmt: skip
    argv = [sys.executable, "-m", "spherical_calib.cli.main", *acquire_argv(kit, out, cmds)]
    proc = subprocess.run(argv, capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL
    assert_valid_dataset(out, [1, 2, 3])
    code, _, err = run(capsys, acquire_argv(kit, out, templates(kit, tmp_path), "--resume", "-q"))
    assert code == 0, err
    assert_valid_dataset(out, [1, 2, 3, 4])


# ---- the live check ---------------------------------------------------------------------------
def test_bad_pictures_are_retaken_and_a_hopeless_pose_is_given_up(kit, tmp_path, capsys, caplog):
    caplog.set_level(logging.INFO, "spherical_calib.acquisition")
    # Calls: row 1 blank, good; row 2 blank x3 (given up); rows 3, 4 good.
    seq = ("blank.png", "good.png", "blank.png", "blank.png", "blank.png", "good.png")
    out = tmp_path / "ds"
    code, stdout, err = run(capsys, acquire_argv(kit, out, templates(kit, tmp_path, pictures=seq)))
    assert code == 0, err
    assert_valid_dataset(out, [1, 3, 4])
    poses = json.loads((out / "acquisition.json").read_text())["poses"]
    assert [p["status"] for p in poses] == ["taken", "given up", "taken", "taken"]
    assert [p["takes"] for p in poses] == [2, 3, 1, 1]
    assert poses[1]["rejected"] == ["no marker of the target found"] * 3
    assert "row 2: picture 1 rejected: no marker of the target found; taking it again" in (
        caplog.text
    )
    assert "given up" in stdout and "last rejection: no marker" in stdout


def test_a_picture_of_the_wrong_size_is_a_failing_camera(kit, tmp_path, capsys):
    out = tmp_path / "ds"
    cmds = templates(kit, tmp_path, pictures=("small.png",))
    code, _, err = run(capsys, acquire_argv(kit, out, cmds, "--retries", "1", "-q"))
    assert code == 2
    assert "the camera still failing at plan row 1" in err
    assert "the picture is 320x256 px, camera.json says 640x512 px" in err


#: A board with coarse features (60 px squares, 7.5 px marker cells at 0.3 m), so that it is
#: still detected when blurred.
COARSE = CharucoTarget(6, 5, 0.010, 0.0075, "DICT_4X4_50")
TILTED, TURNED = (0.3, -0.2, 0.4), (0.1, 0.4, -1.0)


@functools.lru_cache(maxsize=16)
def coarse(rot, shift=(0.0, 0.0), seed=0, **render) -> tuple[np.ndarray, np.ndarray]:
    """(T_cam_target, picture) of the coarse board at 0.3 m (noise 2, uneven light 20%)."""
    T = pose(rot, shift, z=0.3, target=COARSE)
    image = render_with_options(T, COARSE, CAMERA, RenderOptions(**render),
                                np.random.default_rng(seed))  # fmt: skip
    return T, image


@pytest.mark.parametrize("blur", [0.7, 1.5, 2.5])
def test_edge_blur_reads_the_renderers_blur(blur):
    """The focus measure against the renderer's known optical blur, two board poses, with
    noise and uneven light: within 20% (the module docstring's claim)."""
    for k, rot in enumerate((TILTED, TURNED)):
        T, image = coarse(rot, seed=k, blur_sigma_px=blur)
        mask = region_mask(CAMERA.image_size, board_outline_px(CAMERA, T, COARSE))
        assert abs(edge_blur_px(image, mask) / blur - 1) < 0.2


def test_live_check_names_blur_and_clipping_and_keeps_a_partial_view():
    checker = PictureChecker(COARSE, CAMERA, PictureCheckOptions(max_blur_px=2.0))
    good = checker.check(coarse(TILTED, seed=0, blur_sigma_px=0.7)[1])
    assert good.ok and good.n_corners == COARSE.n_corners and good.margin_px > 20
    assert good.blur_px < 1.0 and good.clipped_fraction == 0.0 and good.outline_sigmas < 1.5
    blurred = checker.check(coarse(TILTED, seed=0, blur_sigma_px=2.5)[1])
    assert not blurred.ok and blurred.reason.startswith("not sharp: edge blur")
    # White paper at 300 grey levels: a third of the pixels around the corners clipped, which
    # moves them by < 0.002 px (against the truth: see the clipping test below); kept.
    clipped = checker.check(coarse(TILTED, white_level=300.0)[1])
    assert clipped.ok and 0.2 < clipped.clipped_fraction < 0.5
    # Nearly everything clipped: the edges squeezed to a pixel; rejected.
    burnt = checker.check(coarse(TILTED, white_level=1000.0, black_level=-400.0)[1])
    assert not burnt.ok and burnt.reason.startswith("clipped exposure")
    # Moved right until the board's edge crosses the border while its corners are still seen:
    # a partial view with its points is kept, unless the whole target is asked to be inside.
    T, image = coarse(TILTED, shift=(0.0165, 0.0))
    cut = checker.check(image)
    assert cut.ok and cut.n_corners == COARSE.n_corners and cut.margin_px < 0
    inside = PictureChecker(COARSE, CAMERA, PictureCheckOptions(margin_px=5.0)).check(image)
    assert not inside.ok and inside.reason.startswith("the target is not inside the image")


def test_clipping_the_check_accepts_does_not_move_the_corners():
    """The clipping test's premise (capture's module docstring), against the renderer's truth
    (the known corners projected): white paper at 300 grey levels clips a third of the pixels
    around the corners and moves them by < 0.002 px RMS (noise-free pictures, uneven light
    20%); 1000 / -400 (the edges squeezed to a pixel) by > 5x more."""

    def rms_error(**render):
        T, image = coarse(TILTED, noise_std=0.0, **render)
        d = PictureChecker(COARSE, CAMERA).measure(image).detection
        p = COARSE.chessboard_corners[d.corner_ids] @ T[:3, :3].T + T[:3, 3]
        return float(np.sqrt(np.mean((d.corners_px - CAMERA.pixel_from_camera_point(p)) ** 2)))

    plain, clipped = rms_error(), rms_error(white_level=300.0)
    burnt = rms_error(white_level=1000.0, black_level=-400.0)
    assert abs(clipped - plain) < 0.002
    assert burnt > 5 * clipped


def test_video_source_discards_the_buffered_frames(tmp_path):
    """OpenCV's VideoCapture on an image sequence: frame k has k in its top-left pixel; with
    two frames discarded per picture the pictures are frames 2 and 5."""
    for k in range(8):
        frame = np.full((64, 80, 3), 40, np.uint8)
        frame[0, 0] = k * 20
        cv2.imwrite(str(tmp_path / f"frame_{k:03d}.png"), frame)
    cam = VideoCamera(str(tmp_path / "frame_%03d.png"), discard_frames=2)
    try:
        got = []
        for i in range(2):
            cam.capture(tmp_path / f"shot{i}.png")
            got.append(int(cv2.imread(str(tmp_path / f"shot{i}.png"))[0, 0, 0]))
    finally:
        cam.close()
    assert got == [40, 100]
    with pytest.raises(DeviceError, match="cannot open"):
        VideoCamera(str(tmp_path / "missing_%03d.png"))


def test_video_source_through_the_command_line(kit, tmp_path, capsys):
    for k in range(12):
        (tmp_path / f"frame_{k:03d}.png").write_bytes((kit / "good.png").read_bytes())
    device = {k: v for k, v in templates(kit, tmp_path).items() if k != "--capture-cmd"}
    video = ["--video", str(tmp_path / "frame_%03d.png"), "--discard-frames", "1"]
    code, _, err = run(capsys, acquire_argv(kit, tmp_path / "ds", device, *video, "-q"))
    assert code == 0, err
    assert_valid_dataset(tmp_path / "ds", [1, 2, 3, 4])
    for k in range(4):  # the pictures are the frames, unchanged (PNG, lossless)
        shot = cv2.imread(str(tmp_path / "ds" / f"images/{k + 1:04d}.png"))
        np.testing.assert_array_equal(shot, cv2.imread(str(kit / "good.png")))


# ---- manual mode and entry points -------------------------------------------------------------
def test_manual_mode_through_stdin(kit, tmp_path, capsys, monkeypatch):
    answers = [
        "", "",  # row 1: moved; the device shows the command
        "", "0.174, -0.0873",  # row 2: typed in rad
        "", "abc 1", "-20 deg 15.1 deg",  # row 3: a typo is asked again
        "", "30deg, 30 °",
    ]  # fmt: skip
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n".join(answers) + "\n"))
    capture = {"--capture-cmd": templates(kit, tmp_path)["--capture-cmd"]}
    code, stdout, err = run(capsys, acquire_argv(kit, tmp_path / "ds", capture, "--manual"))
    assert code == 0, err
    q = assert_valid_dataset(tmp_path / "ds", [1, 2, 3, 4])
    expected = [PLAN[0], [0.174, -0.0873], np.radians([-20, 15.1]), np.radians([30, 30])]
    np.testing.assert_allclose(q, expected, rtol=0, atol=1e-15)
    assert stdout.count("move the device to q1 = ") == 4 and "q5 = 15.0000 deg" in stdout
    poses = json.loads((tmp_path / "ds" / "acquisition.json").read_text())["poses"]
    assert "is not a number" in poses[2]["failures"][0]


def test_manual_mode_stops_on_q_and_at_the_end_of_input(kit, tmp_path, capsys, monkeypatch):
    capture = {"--capture-cmd": templates(kit, tmp_path)["--capture-cmd"]}
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n\nq\n"))
    code, _, err = run(capsys, acquire_argv(kit, tmp_path / "a", capture) + ["--manual"])
    assert code == 130 and "1 picture(s) taken" in err
    assert_valid_dataset(tmp_path / "a", [1])
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    code, _, err = run(capsys, acquire_argv(kit, tmp_path / "b", capture) + ["--manual", "-q"])
    assert code == 2 and "the input ended" in err


class FakeDevice:
    """A device for ``--device test_acquire:FakeDevice``: reads the command plus ``offset``."""

    def __init__(self, mechanism, offset: str = "0") -> None:
        self.offset = float(offset)
        self.q = None

    def move_to(self, q):
        self.q = np.array(q, float)

    def read_joints(self):
        return self.q + self.offset


def test_devices_from_entry_points(kit, tmp_path, capsys):
    ep = installed_devices()["simulated"]  # registered in pyproject.toml
    assert ep.load() is simulated
    capture = {"--capture-cmd": templates(kit, tmp_path)["--capture-cmd"]}
    out = tmp_path / "sim"
    code, _, err = run(capsys, acquire_argv(kit, out, capture) + [
        "--device", "simulated", "--device-arg", "seed=4", "-q"])  # fmt: skip
    assert code == 0, err
    q = assert_valid_dataset(out, [1, 2, 3, 4])
    # Readings: command + positioning error (3 arcmin, a new draw each move) + encoder noise
    # (0.5 arcsec, 0.003 of it): the 8 z are N(0, 1), their sum of squares chi2(8), within its
    # 99.9% interval [0.71, 27.9] (scipy); without the positioning error it is 5e-5.
    sigma_p, sigma_e = np.radians(3.0 / 60.0), np.radians(0.5 / 3600.0)
    z = (q - PLAN) / sigma_p
    lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], z.size)
    assert z.size == 8 and lo < np.sum(z**2) < hi, (np.sum(z**2), lo, hi)
    # 8 draws cannot tell 3 arcmin from 6: the device itself over 150 moves (300 draws of
    # each; chi2(300) within [226, 387]): reading - command against the positioning error, and
    # two readings of one pose against twice the encoder noise's variance
    device = ep.load()(seed="4")
    rng = np.random.default_rng(7)
    pos, enc = [], []
    for command in rng.uniform(-1, 1, (150, 2)) * np.radians(30.0):
        device.move_to(command)
        first, second = device.read_joints(), device.read_joints()
        pos.append((first - command) / sigma_p)
        enc.append((second - first) / (math.sqrt(2) * sigma_e))
    lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], 300)
    for name, v in (("positioning", pos), ("encoder", enc)):
        assert lo < np.sum(np.square(v)) < hi, (name, np.sum(np.square(v)), lo, hi)
    code, _, err = run(capsys, acquire_argv(kit, tmp_path / "fake", capture) + [
        "--device", "test_acquire:FakeDevice", "--device-arg", "offset=0.002", "-q"])  # fmt: skip
    assert code == 0, err
    q = assert_valid_dataset(tmp_path / "fake", [1, 2, 3, 4])
    np.testing.assert_allclose(q, PLAN + 0.002, rtol=0, atol=1e-15)
    with pytest.raises(InputError, match=r"no such device .*installed: .*simulated"):
        load_device("no-such-device", None, {})
    with pytest.raises(InputError, match="cannot create the device"):
        load_device("simulated", None, {"seed": "not a number"})


# ---- refused before the device moves ----------------------------------------------------------
def test_bad_options_and_folders_are_refused_before_any_move(kit, tmp_path, capsys):
    cmds = templates(kit, tmp_path)
    out = tmp_path / "ds"

    def refused(argv, fragment):
        code, _, err = run(capsys, argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and fragment in lines[0], err

    refused(acquire_argv(kit, out, cmds, "--simulate"), "--simulate is the camera and the device")
    refused(acquire_argv(kit, out, {"--capture-cmd": cmds["--capture-cmd"]}), "give one device")
    refused(acquire_argv(kit, out, {k: v for k, v in cmds.items() if k != "--read-cmd"}),
            "--move-cmd and --read-cmd go together")  # fmt: skip
    bad = dict(cmds, **{"--move-cmd": cmds["--move-cmd"] + " {q9}"})
    refused(acquire_argv(kit, out, bad), "unknown placeholder {q9}")
    beyond = tmp_path / "beyond.csv"
    beyond.write_text("q1,q5\n0.1,0.2\n0.1,0.9\n")
    refused(acquire_argv(kit, out, cmds)[:1] + [str(beyond)] + acquire_argv(kit, out, cmds)[2:],
            "row 2: joint values (0.1, 0.9) are outside the joint limits")  # fmt: skip
    assert not out.exists() and not (tmp_path / "moves").exists()
    # A folder holding an acquisition: only --resume continues it, with the same plan.
    assert run(capsys, acquire_argv(kit, out, cmds, "-q"))[0] == 0
    refused(acquire_argv(kit, out, cmds), "give --resume")
    simulated_dataset = tmp_path / "made_otherwise"
    simulated_dataset.mkdir()
    for name in ("joints.csv", "camera.json", "target.json"):
        (simulated_dataset / name).write_bytes((out / name).read_bytes())
    refused(acquire_argv(kit, simulated_dataset, cmds, "--resume"), "not started by acquire")
    other = tmp_path / "other.csv"
    other.write_text("q1,q5\n0.1,0.2\n")
    argv = acquire_argv(kit, out, cmds, "--resume")
    refused(argv[:1] + [str(other)] + argv[2:], "the plan is not the one")


# ---- the simulated device, end to end ---------------------------------------------------------
def test_plan_acquire_detect_calibrate_on_the_simulated_device(tmp_path, capsys):
    """plan (16 pictures) -> acquire --simulate -> detect -> calibrate: every one of the 14
    errors within 3 sigma of the simulated truth (seeded device; a move fails one time in five
    and is retried). joints.csv holds the readings: within 5 encoder sigmas of the true joints,
    while the commands are off by the positioning error, hundreds of encoder sigmas."""
    save_camera(default_camera(), tmp_path / "camera.json")
    save_target(default_target(), tmp_path / "target.json")
    setup = ["--camera", tmp_path / "camera.json", "--target", tmp_path / "target.json"]
    plan, ds, result = tmp_path / "plan.csv", tmp_path / "ds", tmp_path / "result.json"
    assert run(capsys, ["plan", *setup, "--pictures", "16", "-o", plan, "-q"])[0] == 0
    argv = ["acquire", plan, "-o", ds, *setup, "--simulate", "--device-arg", "failure_rate=0.2"]
    code, stdout, err = run(capsys, argv + ["--retries", "4"])
    assert code == 0, err
    assert "16 of 16 planned pictures" in stdout
    log = json.loads((ds / "acquisition.json").read_text())
    assert any(p["failures"] for p in log["poses"])  # transient failures were retried
    assert run(capsys, ["detect", ds, "-q"])[0] == 0
    assert run(capsys, ["calibrate", ds, "-o", result, "-q"])[0] == 0

    truth = json.loads((ds / "truth.json").read_text())
    fit = json.loads(result.read_text())["error_parameters"]
    z = np.array([(fit[n]["value"] - truth["error_parameters"][n]) / fit[n]["sigma"]
                  for n in PARAMETER_NAMES])  # fmt: skip
    assert np.max(np.abs(z)) < 3.0, dict(zip(PARAMETER_NAMES, z.round(2), strict=True))

    images, read = read_joints(ds / "joints.csv")
    pictures = {p["image"]: p for p in truth["pictures"]}
    actual = np.array([[pictures[im]["q1"], pictures[im]["q5"]] for im in images])
    commanded = np.array([pictures[im]["commanded"] for im in images])
    sigma_e = np.array(truth["acquisition"]["encoder_noise_sigma"])
    assert np.max(np.abs(read - actual) / sigma_e) < 5.0
    assert np.sqrt(np.mean(((commanded - actual) / sigma_e) ** 2)) > 100.0


# ---- the simulated device ---------------------------------------------------------------------
def test_simulated_device_noise_has_the_stated_sizes():
    """2000 moves to random commands: the positioning error and the encoder noise have the
    stated standard deviations (the sample sd of n draws is within 3 sqrt(1 / (2n)) = 4.7%
    of the truth at 3 sigma), and the readings stay within the joint limits."""
    dev = simulated(seed=11, positioning_error_arcmin=2.0, encoder_noise_arcsec=1.0)
    rng = np.random.default_rng(12)
    commands = rng.uniform(-0.6, 0.6, (2000, 2))
    moved, read = [], []
    for q in commands:
        dev.move_to(q)
        moved.append(dev.actual)
        read.append(dev.read_joints())
    moved, read = np.array(moved), np.array(read)
    assert abs(np.std(moved - commands) / np.radians(2.0 / 60) - 1) < 0.047
    assert abs(np.std(read - moved) / np.radians(1.0 / 3600) - 1) < 0.047
    dev.move_to(np.radians([45.0, -45.0]))  # at the limits: clipped, never beyond
    assert np.all(np.abs(dev.read_joints()) <= np.radians(45.0))


def test_simulated_resume_reproduces_the_uninterrupted_run(tmp_path):
    """A plan with a repeated pose, acquired at once and (interrupted after two pictures, then
    resumed) in two sessions: the same readings and pictures, and no two pictures sharing
    noise (the repeated pose's two pictures differ)."""
    from spherical_calib.acquisition import AcquisitionInterrupted, AcquisitionOptions, acquire
    from spherical_calib.acquisition.simulated import (
        SimulatedCamera,
        SimulationTruth,
        simulated_scene,
    )

    plan = np.radians([[0.0, 0.0], [5.0, -5.0], [0.0, 0.0], [-5.0, 8.0]])

    class Interrupting(SimulatedCamera):
        left = 2

        def capture(self, path):
            if self.left == 0:
                raise KeyboardInterrupt
            self.left -= 1
            super().capture(path)

    def session(root, camera_class=SimulatedCamera, resume=False):
        device = simulated(seed=21)
        truth = device.truth(*simulated_scene(device.mechanism, CAMERA, TARGET, plan))
        source = camera_class(device, truth, CAMERA, TARGET)
        acquire(plan, root, camera=CAMERA, target=TARGET, device=device, source=source,
                mechanism=device.mechanism, options=AcquisitionOptions(settle_s=0.0),
                resume=resume, hook=SimulationTruth(source), progress=False)  # fmt: skip

    session(tmp_path / "once")
    with pytest.raises(AcquisitionInterrupted) as info:
        session(tmp_path / "twice", Interrupting)
    assert info.value.result.n_pictures == 2
    assert_valid_dataset(tmp_path / "twice", [1, 2])
    session(tmp_path / "twice", resume=True)
    q_once = assert_valid_dataset(tmp_path / "once", [1, 2, 3, 4])
    q_twice = assert_valid_dataset(tmp_path / "twice", [1, 2, 3, 4])
    np.testing.assert_array_equal(q_twice, q_once)
    for k in range(1, 5):
        name = f"images/{k:04d}.png"
        a, b = (cv2.imread(str(tmp_path / d / name)) for d in ("once", "twice"))
        np.testing.assert_array_equal(a, b)
    streams = [tuple(p["noise_stream"]) for p in
               json.loads((tmp_path / "twice" / "truth.json").read_text())["pictures"]]  # fmt: skip
    assert len(streams) == 4 and len(set(streams)) == 4
    assert not np.array_equal(q_once[0], q_once[2])  # the repeated pose: new noise
