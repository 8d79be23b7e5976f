"""Simulate a DATASET of pictures, detect the board, calibrate at corner level, check the truth.

The whole image pipeline on a device whose errors are known: ``simulate_dataset`` renders
``grid`` x ``grid`` pictures of the ChArUco board on the platform of ``default_device(seed)``
and writes the DATASET (``joints.csv``, ``camera.json``, ``target.json``, ``images/``) with its
``truth.json``; ``detect_dataset`` finds the corners and poses; ``calibrate_dataset`` fits every
detected corner with the factor graph. The script then compares each estimated error with the
truth in units of its reported sigma. With a real device, point ``detect_dataset`` and
``calibrate_dataset`` at your own DATASET folder and skip the rest.

    python examples/simulate_detect_calibrate.py out/ --grid 6
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from spherical_calib.api import calibrate_dataset
from spherical_calib.calibration import CalibrationResult
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.pipeline import detect_dataset
from spherical_calib.report.text import parameter_table
from spherical_calib.workflow import TRUTH_FILE, simulate_dataset


def read_truth(dataset: Path) -> np.ndarray:
    """The true 14 errors (rad, m) from a simulated DATASET's truth.json. Shape (14,)."""
    data = json.loads((Path(dataset) / TRUTH_FILE).read_text(encoding="utf-8"))
    return np.array([data["error_parameters"][n] for n in PARAMETER_NAMES])


def main(
    outdir: Path,
    *,
    grid: int = 4,
    seed: int = 0,
    level: str = "corner",
    workers: int = 2,
) -> tuple[CalibrationResult, np.ndarray]:
    """Simulate, detect and calibrate; print the estimates against the truth.

    Args:
        outdir: Where the DATASET is written (``outdir/dataset``).
        grid: grid x grid poses over ±40°. seed: seeds the device's errors and the pictures.
        level: ``"corner"`` (every corner a measurement) or ``"pose"`` (PnP poses).
        workers: Processes for rendering and detection.

    Returns:
        (the calibration result, the true errors (14,) from truth.json).
    """
    root = Path(outdir) / "dataset"
    sim = simulate_dataset(root, grid=grid, seed=seed, workers=workers, progress=False)
    print(f"rendered {len(sim.images)} pictures into {root}")
    detected = detect_dataset(root, workers=workers, progress=False)
    print(detected.summary())
    result = calibrate_dataset(root, "factor-graph", level=level)
    truth = read_truth(root)
    print(parameter_table([("true (truth.json)", truth, None),
                           (f"estimate ± sigma ({level} level)", result.errors.vector,
                            result.sigma)]))  # fmt: skip
    z = (result.errors.vector - truth) / result.sigma
    worst = int(np.argmax(np.abs(z)))
    print(f"largest |estimate - truth| = {abs(z[worst]):.2f} sigma ({PARAMETER_NAMES[worst]}); "
          f"NEES/14 = {np.mean(z**2):.2f}")  # fmt: skip
    return result, truth


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("outdir", type=Path)
    parser.add_argument("--grid", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--level", default="corner", choices=["corner", "pose"])
    parser.add_argument("--workers", type=int, default=2)
    a = parser.parse_args()
    main(a.outdir, grid=a.grid, seed=a.seed, level=a.level, workers=a.workers)
