"""The five-bar as a :class:`factors.mechanism.MechanismModel`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spherical_calib.kinematics.geometry import N_ERRORS, Geometry
from spherical_calib.kinematics.sensitivity import pose_and_sensitivity


@dataclass(frozen=True)
class FiveBarModel:
    """Errors (14,) and joints (N, 2) -> T_0_M (N, 4, 4) and J (N, 6, 14) (SPEC §1.4).

    Attributes:
        geometry: Nominal geometry the errors are relative to.
    """

    geometry: Geometry = field(default_factory=Geometry.nominal)

    @property
    def n_params(self) -> int:
        return N_ERRORS

    def pose_and_jacobian(self, params: np.ndarray, joints: np.ndarray):
        return pose_and_sensitivity(joints, params, self.geometry)
