"""Judging a calibration on data: held-out validation, studies over independent draws.

- :mod:`.holdout`: :func:`validate`, a calibrated model against observations it was not
  fitted to (numpy only);
- :mod:`.crossval`: cross-validation over folds spread over joint space;
- :mod:`.sources`: validation inputs from files (observations.csv, a DATASET);
- :mod:`.montecarlo`: pose-level Monte Carlo over noise draws against the Cramér–Rao bound;
- :mod:`.corner_study`: the corner-level study over independent rendered devices.

The package sits above calibration, io and vision (it needs the simulator and the detector for
its studies); nothing below imports it. Only :mod:`.holdout` is imported with the package.
"""

from spherical_calib.validation.holdout import ValidationResult, validate

__all__ = ["ValidationResult", "validate"]
