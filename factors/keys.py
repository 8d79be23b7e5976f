"""GTSAM keys of the calibration's variables: the one place they are defined."""

from __future__ import annotations

import gtsam

#: Vector variable holding the mechanism's (free) error parameters.
ERRORS = gtsam.symbol("e", 0)
#: Pose3 variable T_cam_base (T_C_0).
CAM_BASE = gtsam.symbol("c", 0)
#: Pose3 variable T_M_target (T_M_T), the hand-eye pose.
M_TARGET = gtsam.symbol("h", 0)
#: Vector variable of camera intrinsics (when refined).
INTRINSICS = gtsam.symbol("k", 0)


def unknown_keys(n_params: int) -> list[int]:
    """Keys of a calibration's unknowns: the parameters (only if there are any), the poses."""
    return ([ERRORS] if n_params else []) + [CAM_BASE, M_TARGET]


def parameters_of(values: gtsam.Values, n_params: int):
    """The parameter vector in ``values`` (an empty vector for a model without parameters)."""
    import numpy as np

    return values.atVector(ERRORS) if n_params else np.zeros(0)
