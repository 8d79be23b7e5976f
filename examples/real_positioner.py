"""Real data: calibrate an industrial two-axis positioner (a serial D-H chain, SPEC §5.1) from
103 measured camera-to-target poses, and validate on rows it was not fitted to.

The noise is not published, so it is estimated from the residuals (one variance component for
translation, one for rotation); which of the chain's eight D-H errors can be estimated is found
from the data (dalpha1 and da1; the other six move T_cam_base or T_M_target, not the
observations). The rows form a 13 x 8 grid (q1 by 5 deg, q2 by 45 deg); the split is a
checkerboard over that grid, so both halves see every q1 and every q2 value (alternate rows
would split by q2 instead; see benchmarks/real_positioner_study.py for every split).

Targets (issue 9): held-out mean position error <= 0.40 mm and mean rotation error <= 0.05 deg,
and >= 5% better in mean position than the nominal chain with both poses re-fitted on the same
calibration rows.

Run: ``python examples/real_positioner.py [--data tests/data/real_positioner]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from spherical_calib.api import calibrate
from spherical_calib.io.observations import read_observations
from spherical_calib.kinematics.mechanism import load_mechanism
from spherical_calib.validation import validate

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "real_positioner"


def checkerboard(n: int, block: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Calibration / validation masks: row parity flipped on every other block of rows."""
    calib = (np.arange(n) + np.arange(n) // block) % 2 == 0
    return calib, ~calib


def main(data: Path = DATA) -> dict:
    """Calibrate on half the rows, validate on the others; print and return the figures."""
    mechanism = load_mechanism(Path(data) / "mechanism.toml")
    obs = read_observations(Path(data) / "observations.csv", mechanism.joint_names)
    calib, valid = checkerboard(len(obs))
    cal, held = obs.subset(np.flatnonzero(calib)), obs.subset(np.flatnonzero(valid))
    result = calibrate(cal, mechanism=mechanism)
    nominal = calibrate(cal, mechanism=mechanism, fix=mechanism.parameter_names)
    after = validate(result, held).residuals_after
    before = validate(nominal, held).residuals_after
    figures = {
        "estimated": [n for n in result.names if n not in result.fixed],
        "held": {n: result.fixed_reasons[n] for n in result.fixed},
        "noise": result.info["noise"],
        "position_mm": float(np.mean(after.position_um) / 1e3),
        "rotation_deg": float(np.mean(after.rotation_arcsec) / 3600),
        "nominal_position_mm": float(np.mean(before.position_um) / 1e3),
        "nominal_rotation_deg": float(np.mean(before.rotation_arcsec) / 3600),
    }
    figures["gain"] = 1 - figures["position_mm"] / figures["nominal_position_mm"]
    sig = dict(zip(result.names, result.sigma, strict=True))
    val = result.errors.as_dict()
    print(f"{mechanism.name}: {len(cal)} calibration rows, {len(held)} held-out rows "
          f"(checkerboard split)")  # fmt: skip
    print(f"noise: {figures['noise']}")
    print(
        "estimated: "
        + ", ".join(
            f"{n} = {np.degrees(val[n]) * 1e3:+.2f} ± {np.degrees(sig[n]) * 1e3:.2f} mdeg"
            if not mechanism.parameter_is_length[result.names.index(n)]
            else f"{n} = {val[n] * 1e3:+.4f} ± {sig[n] * 1e3:.4f} mm"
            for n in figures["estimated"]
        )
    )
    print("held: " + "; ".join(f"{n} ({r})" for n, r in figures["held"].items()))
    print(f"{'held-out mean error':<34}{'position (mm)':>14}{'rotation (deg)':>16}")
    print(f"{'nominal chain, poses re-fitted':<34}{figures['nominal_position_mm']:14.4f}"
          f"{figures['nominal_rotation_deg']:16.4f}")  # fmt: skip
    print(f"{'calibrated':<34}{figures['position_mm']:14.4f}{figures['rotation_deg']:16.4f}")
    print(f"gain in mean position: {100 * figures['gain']:.1f}%  "
          f"(targets: <= 0.40 mm, <= 0.05 deg, gain >= 5%)")  # fmt: skip
    return figures


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    main(ap.parse_args().data)
