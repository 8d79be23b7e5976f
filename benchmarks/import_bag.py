"""``import-bag`` speed and memory on long recordings: faster than real time, memory bounded.

For each ``--minutes`` value, a recording of that length at 1280 x 1024 px and 10 Hz, with
joints at 100 Hz, is written to a temporary ROS 2 bag (sqlite3 storage; ``--raw`` for mono8
``Image`` messages, default JPEG ``CompressedImage``, quality 90), then imported by the
command line in a child process (``spherical-calib import-bag``; its progress bar shows when
stderr is a terminal). The table gives the recording's length, its frames, the bag's size,
the import's wall time and its ratio to the recording's length (below 1: faster than it
lasts), the child's peak resident memory (``ru_maxrss``: the images are streamed, so it stays
flat as the recording grows), and the pictures taken.

The device is the simulated five-bar (:mod:`spherical_calib.recordings.simulated`) standing
at stops on a workspace grid for about 4 s each, moving for about 1.5 s between them; the
camera's clock runs 40 ms ahead. To keep the benchmark's own cost low the frames are cheap:
each stop is rendered once (the board at its true pose) and its still frames cycle through
four noisy copies; a frame during a motion is the stop's picture shifted by up to 40 px, so
it shows motion to the import without being rendered. The import does all its real work on
every frame (decode, block means, change) and runs the live check on the chosen ones.

    python benchmarks/import_bag.py [--minutes 1 5] [--raw] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from spherical_calib.acquisition.simulated import simulated, simulated_scene
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.recordings.simulated import simulate_recording, write_bag
from spherical_calib.vision.camera import default_camera, save_camera
from spherical_calib.vision.render import add_noise_and_quantise, render_clean
from spherical_calib.vision.target import save_target
from spherical_calib.workflow import default_target

STILL_S, MOVE_S = 4.0, 1.5


def cheap_frames(rec, seed: int):
    """The recording's frames as in the module docstring: one render per stop."""
    rng = np.random.default_rng(seed)
    variants: dict[int, list[np.ndarray]] = {}
    half = 0.5 * rec.exposure_s
    for k, t in enumerate(rec.frame_times):
        stop = rec.still_at(t - half, t + half)
        near = (
            stop
            if stop is not None
            else int(
                np.clip(np.searchsorted(rec.stop_intervals[:, 0], t) - 1, 0, len(rec.stops) - 1)
            )
        )
        if near not in variants:
            T = rec.truth.T_cam_target(rec.stops[near][None])[0]
            clean = render_clean(T, rec.target, rec.camera)
            variants = {near: [add_noise_and_quantise(clean, 2.0, rng) for _ in range(4)]}
        image = variants[near][k % 4]
        if stop is None:
            s = (t - rec.stop_intervals[near, 1]) / rec.move_s[min(near, len(rec.move_s) - 1)]
            image = np.roll(image, int(40 * np.sin(np.pi * np.clip(s, 0, 1))) + 1, axis=1)
        yield image


def run(minutes: float, raw: bool, seed: int, work: Path) -> dict:
    camera, target = default_camera(), default_target()
    n_stops = int(round(60.0 * minutes / (STILL_S + MOVE_S)))
    side = int(np.ceil(np.sqrt(n_stops)))
    g = np.radians(np.linspace(-30.0, 30.0, side))
    plan = np.array([[a, b] for i, a in enumerate(g) for b in (g if i % 2 == 0 else g[::-1])])
    plan = plan[:n_stops]
    device = simulated(FiveBar(), seed=seed)
    X, Y = simulated_scene(device.mechanism, camera, target, plan)
    rec = simulate_recording(device.truth(X, Y), camera, target, plan, still_s=STILL_S,
                             move_s=MOVE_S, seed=seed)  # fmt: skip
    bag = work / f"bag_{minutes:g}min"
    t0 = time.perf_counter()
    write_bag(bag, rec, storage="sqlite3", image_format="mono8" if raw else "jpeg",
              frames=cheap_frames(rec, seed))  # fmt: skip
    t_write = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in bag.iterdir())
    out = work / f"ds_{minutes:g}min"
    argv = [os.path.join(os.path.dirname(sys.executable), "spherical-calib"), "import-bag",
            str(bag), "-o", str(out), "--camera", str(work / "camera.json"), "--target",
            str(work / "target.json"), "--image-topic", "/camera/image_raw", "--joints-topic",
            "/joint_states", "--json"]  # fmt: skip
    t0 = time.perf_counter()
    with open(work / "summary.json", "w") as stdout:
        child = subprocess.Popen(argv, stdout=stdout)
        _, status, usage = os.wait4(child.pid, 0)  # this child's own peak memory
    wall = time.perf_counter() - t0
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode != 0:
        raise SystemExit(f"import-bag failed with exit status {child.returncode}")
    summary = json.loads((work / "summary.json").read_text())
    duration = float(rec.frame_times[-1] - rec.frame_times[0])
    for p in (out / "images").iterdir():  # keep the temporary folder small
        p.unlink()
    for p in bag.iterdir():
        p.unlink()
    return {
        "minutes": minutes,
        "duration_s": duration,
        "frames": summary["n_frames"],
        "bag_mb": size / 1e6,
        "write_s": t_write,
        "import_s": wall,
        "ratio": wall / duration,
        "peak_rss_mb": usage.ru_maxrss / 1024.0,  # KiB on Linux
        "taken": summary["n_taken"],
        "stops": n_stops,
        "offset_ms": 1e3 * summary["time_offset"]["offset_s"],
    }


def main(minutes: list[float], raw: bool, seed: int) -> None:
    """Print the table (module docstring)."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        save_camera(default_camera(), work / "camera.json")
        save_target(default_target(), work / "target.json")
        rows = [run(m, raw, seed, work) for m in minutes]
    kind = "mono8 Image" if raw else "JPEG CompressedImage"
    print(f"import-bag, 1280x1024 px at 10 Hz ({kind}), joints at 100 Hz, ROS 2 sqlite3; "
          f"{os.cpu_count()} cores")  # fmt: skip
    print(f"{'length':>8} {'frames':>7} {'bag MB':>8} {'import s':>9} {'import/length':>14} "
          f"{'peak RSS MB':>12} {'pictures':>9} {'offset ms':>10}")  # fmt: skip
    for r in rows:
        print(f"{r['duration_s']:7.0f}s {r['frames']:>7} {r['bag_mb']:8.0f} {r['import_s']:9.1f} "
              f"{r['ratio']:14.2f} {r['peak_rss_mb']:12.0f} {r['taken']:>5}/{r['stops']:<3} "
              f"{r['offset_ms']:+10.1f}")  # fmt: skip
    print(
        "(true offset -40.0 ms; the bag was written in "
        + ", ".join(f"{r['write_s']:.0f} s" for r in rows)
        + ")"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, nargs="+", default=[1.0, 5.0])
    parser.add_argument("--raw", action="store_true", help="mono8 Image messages, not JPEG")
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    main(a.minutes, a.raw, a.seed)
