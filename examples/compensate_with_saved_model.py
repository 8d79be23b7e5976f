"""Point the calibrated platform: joint commands for wanted directions from a saved result.json.

``read_result`` loads a calibration (the estimated errors on top of the nominal geometry);
``compensate`` starts from the nominal closed-form inverse kinematics and runs Gauss–Newton on
the calibrated forward model until the platform axis points along each wanted direction (base
frame {0}). The script prints, per direction, the nominal and the compensated joint commands and
the pointing error the calibrated model predicts for the nominal command — what compensation
removes.

    python examples/calibrate_from_csv.py -o result.json      # a saved model to start from
    python examples/compensate_with_saved_model.py result.json -n 5
    python examples/compensate_with_saved_model.py result.json --direction=-1,0.2,0.1
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from spherical_calib.compensation import (
    RAD_TO_ARCMIN,
    CompensationResult,
    compensate,
    workspace_directions,
)
from spherical_calib.io.result_json import read_result


def main(
    model: Path,
    directions: np.ndarray | None = None,
    *,
    n: int = 5,
    seed: int = 0,
) -> CompensationResult:
    """Compensate ``directions`` (or ``n`` random workspace directions) with a saved model.

    Args:
        model: A result.json written by ``calibrate`` (or ``calibrate_from_csv.py``).
        directions: Wanted platform axes in the base frame {0}, shape (N, 3); None draws ``n``
            random directions inside the ±40° workspace (seeded by ``seed``).

    Returns:
        The compensation result (joint commands in rad, achieved axes, residuals).
    """
    saved = read_result(model)
    if directions is None:
        directions = workspace_directions(np.random.default_rng(seed), n, 40.0, saved.geometry)
    comp = compensate(np.asarray(directions, float).reshape(-1, 3), saved.calibrated_geometry,
                      saved.geometry)  # fmt: skip
    print(f"{'wanted direction {0}':<28}{'nominal q1, q5 (deg)':>22}{'compensated (deg)':>22}"
          f"{'nominal error':>15}")  # fmt: skip
    for d, qn, qc, e in zip(comp.directions, np.degrees(comp.q_nominal), np.degrees(comp.q),
                            comp.nominal_error_rad * RAD_TO_ARCMIN, strict=True):  # fmt: skip
        print(f"{np.array2string(d, precision=4, suppress_small=True):<28}"
              f"{qn[0]:11.4f}{qn[1]:11.4f}{qc[0]:11.4f}{qc[1]:11.4f}{e:10.3f} arcmin")  # fmt: skip
    print(f"calibrated-model residual after compensation: max {comp.residual_rad.max():.1e} rad, "
          f"{comp.max_iterations} Gauss-Newton iterations at most")  # fmt: skip
    return comp


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="result.json")
    parser.add_argument("--direction", action="append", default=None, metavar="X,Y,Z",
                        help="wanted direction in {0} (repeat for several)")  # fmt: skip
    parser.add_argument("-n", type=int, default=5, help="random directions (no --direction)")
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    dirs = None if a.direction is None else np.array([[float(c) for c in s.split(",")]
                                                      for s in a.direction])  # fmt: skip
    main(a.model, dirs, n=a.n, seed=a.seed)
