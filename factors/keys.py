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
