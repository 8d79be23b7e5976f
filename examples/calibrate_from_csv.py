"""Calibrate a spherical five-bar from an observations CSV and save the model as result.json.

Give it your own ``observations.csv`` (SPEC §2.1: ``q1,q5,tx,ty,tz,qw,qx,qy,qz[,sigma_t,sigma_r]``,
rad and m). Without one it first simulates a CSV: the demo's device (``default_device(seed)``,
errors of tenths of a mm and of a degree) on a ``grid`` x ``grid`` grid of poses, with 20 µm and
0.1 mrad of measurement noise. It then calibrates (factor graph by default), prints the table of
the 14 errors ± sigma and the residuals, and writes ``result.json`` for ``compensate`` /
``validate`` / ``report``.

    python examples/calibrate_from_csv.py                       # simulate, then calibrate
    python examples/calibrate_from_csv.py observations.csv -o result.json --robust huber
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from spherical_calib.api import calibrate
from spherical_calib.calibration import CalibrationResult
from spherical_calib.io.observations import write_observations
from spherical_calib.io.result_json import write_json
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.report.text import result_summary
from spherical_calib.simulation import simulate_observations
from spherical_calib.workflow import default_device


def simulate_csv(path: Path, grid: int = 6, seed: int = 0, sigma_t_m: float = 20e-6,
                 sigma_r_rad: float = 1e-4) -> Path:  # fmt: skip
    """Write noisy pose observations of ``default_device(seed)`` on a grid x grid grid (±40°)."""
    obs, _ = simulate_observations(default_device(seed), workspace_grid(grid, 40.0), sigma_t_m,
                                   sigma_r_rad, np.random.default_rng([seed, 7]))  # fmt: skip
    write_observations(obs, path)
    return path


def main(
    csv: Path | None = None,
    out: Path = Path("result.json"),
    *,
    method: str = "factor-graph",
    robust: str = "none",
    grid: int = 6,
    seed: int = 0,
) -> CalibrationResult:
    """Calibrate from ``csv`` (simulated next to ``out`` when None) and write ``out``.

    Args:
        csv: An observations CSV; None simulates ``observations.csv`` beside ``out``.
        out: Where to write result.json.
        method: ``"factor-graph"`` or ``"first-order"``. robust: ``"none"``, ``"huber"``,
            ``"cauchy"``.
        grid, seed: Size of the simulated pose grid and the seed of its device and noise.

    Returns:
        The calibration result (errors in rad and m, sigma, covariance, residuals).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if csv is None:
        csv = simulate_csv(out.parent / "observations.csv", grid, seed)
        print(f"simulated {csv} ({grid * grid} poses of default_device({seed}))")
    result = calibrate(csv, method, robust=robust)
    print(result_summary(result))
    write_json(result.to_json_dict(), out)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("csv", nargs="?", type=Path, help="observations.csv (default: simulate)")
    parser.add_argument("-o", "--out", type=Path, default=Path("result.json"))
    parser.add_argument("--method", default="factor-graph", choices=["factor-graph", "first-order"])
    parser.add_argument("--robust", default="none", choices=["none", "huber", "cauchy"])
    parser.add_argument("--grid", type=int, default=6, help="simulated grid size (no CSV given)")
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    main(a.csv, a.out, method=a.method, robust=a.robust, grid=a.grid, seed=a.seed)
