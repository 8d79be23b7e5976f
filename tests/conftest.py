"""Shared test helpers: random poses and errors of the sizes the SPEC talks about."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors import keys
from spherical_calib.kinematics.geometry import IS_LENGTH

LIMIT_RAD = np.radians(45.0)


def random_errors(rng: np.random.Generator, length_m: float = 1e-3, angle_deg: float = 1.0):
    """Uniform errors up to +-length_m and +-angle_deg, SPEC order. Shape (14,)."""
    scale = np.where(IS_LENGTH, length_m, np.radians(angle_deg))
    return rng.uniform(-1.0, 1.0, 14) * scale


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


def numerical_jacobian(factor, values: gtsam.Values, h: float = 1e-6) -> np.ndarray:
    """Central differences of the unwhitened error, retracting each variable (as gtsam does)."""
    cols = []
    for key in factor.keys():
        is_pose = key in (keys.CAM_BASE, keys.M_TARGET)
        dim = 6 if is_pose else values.atVector(key).size
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = h
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            if is_pose:
                plus.update(key, values.atPose3(key).retract(d))
                minus.update(key, values.atPose3(key).retract(-d))
            else:
                plus.update(key, values.atVector(key) + d)
                minus.update(key, values.atVector(key) - d)
            cols.append((factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / (2 * h))
    return np.array(cols).T


def analytic_jacobian(factor, values) -> np.ndarray:
    """The factor's own (unwhitened) Jacobian, stacked over its keys."""
    A, _ = factor.linearize(values).jacobian()
    return A
