"""Real data: calibrate an industrial two-axis positioner (a serial D-H chain, SPEC §5.1) from
103 measured camera-to-target poses, and judge it on rows it never saw, over every fold.

The noise is not published, so it is estimated from the residuals (one variance component for
translation, one for rotation, with the joint readings' own noise where the data support it);
which of the chain's eight D-H errors can be estimated is found from the data (dalpha1 and
da1; the other six move T_cam_base or T_M_target, not the observations).

The figures are cross-validated (:func:`spherical_calib.validation.crossval.cross_validate`):
10 folds spread over the joint grid, dealt 5 times, each calibrated on the other rows and
predicting its own; mean ± sd over the 50 folds, beside the nominal chain (both poses fitted
to the same rows). Targets (issue 9, on the folds' mean): held-out mean position error <= 0.40
mm, mean rotation error <= 0.05 deg, >= 5% better in mean position than the nominal chain;
and (issue 13) the predictive chi2/6 of the held-out rows near 1.

Run: ``python examples/real_positioner.py [--data tests/data/real_positioner]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from spherical_calib.api import calibrate
from spherical_calib.io.observations import read_observations
from spherical_calib.kinematics.mechanism import load_mechanism
from spherical_calib.validation.crossval import cross_validate_rows

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "real_positioner"


def main(data: Path = DATA, folds: int = 10, repeat: int = 5, workers: int = 2) -> dict:
    """Calibrate on every row, cross-validate; print and return the figures."""
    mechanism = load_mechanism(Path(data) / "mechanism.toml")
    obs = read_observations(Path(data) / "observations.csv", mechanism.joint_names)
    result = calibrate(obs, mechanism=mechanism)
    cv = cross_validate_rows(obs, mechanism=mechanism, level="pose", folds=folds,
                             repeat=repeat, workers=workers)  # fmt: skip
    pos, rot = cv.figure("position_mean_m"), cv.figure("rotation_mean_rad")
    nom = cv.nominal_figure("position_mean_m")
    figures = {
        "estimated": [n for n in result.names if n not in result.fixed],
        "held": {n: result.fixed_reasons[n] for n in result.fixed},
        "noise": result.info["noise"],
        "position_mm": pos["mean"] * 1e3,
        "position_sd_mm": pos["sd"] * 1e3,
        "rotation_deg": float(np.degrees(rot["mean"])),
        "rotation_sd_deg": float(np.degrees(rot["sd"])),
        "nominal_position_mm": nom["mean"] * 1e3,
        "chi2_per_dof": cv.figure("mean_chi2_per_dof")["mean"],
        "n_folds": len(cv.folds),
    }
    figures["gain"] = 1 - figures["position_mm"] / figures["nominal_position_mm"]
    sig = dict(zip(result.names, result.sigma, strict=True))
    val = result.errors.as_dict()
    print(f"{mechanism.name}: {len(obs)} rows")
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
    print(cv.table())
    print(f"gain in mean position over the nominal chain: {100 * figures['gain']:.1f}%  "
          f"(targets on the folds' mean: <= 0.40 mm, <= 0.05 deg, gain >= 5%)")  # fmt: skip
    return figures


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    main(a.data, repeat=a.repeat)
