"""Shared test helpers: random poses and errors of the sizes the SPEC talks about."""

from __future__ import annotations

import numpy as np
import pytest

from spherical_calib.kinematics.geometry import IS_LENGTH

LIMIT_RAD = np.radians(45.0)


def random_errors(rng: np.random.Generator, length_m: float = 1e-3, angle_deg: float = 1.0):
    """Uniform errors up to +-length_m and +-angle_deg, SPEC order. Shape (14,)."""
    scale = np.where(IS_LENGTH, length_m, np.radians(angle_deg))
    return rng.uniform(-1.0, 1.0, 14) * scale


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)
