"""The package's public kinematics API (SPEC §4) against the independent oracle (SPEC §1).

``spherical_calib.platform_pose(q, errors=None, geometry=None)`` must return T_0_M, shape
(..., 4, 4) for q of shape (..., 2), and ``spherical_calib.sensitivity(q, errors=None,
geometry=None)`` the 6x14 first-order error model J, shape (..., 6, 14); ``errors`` is a
14-vector in SPEC §1.2 order or a mapping from those names. Only ``geometry=None`` (the
built-in default device, which is what the oracle models) is tested.

Tolerances:

- platform_pose: 1e-9 m and 1e-9 rad (the oracle closes the loop to ~1e-15).
- sensitivity: ``|J - J_fd| <= 1e-6 |J_fd| + 1e-8`` elementwise. J_fd is the oracle's central
  difference with step h = 1e-6 (``oracle.FD_STEP``): the oracle's loop is solved to ~1e-15,
  so rounding contributes ~1e-15 / h ~ 1e-9 and truncation ~h^2 ~ 1e-12; steps 1e-4..1e-6
  agree to ~1e-9 (``test_oracle_self.py``). The 1e-8 floor covers entries that are zero in
  exact arithmetic (e.g. d(orientation)/d(length), always zero), where no relative bound can
  hold.

Poses are drawn uniformly in the default workspace [-45, 45] deg, errors uniformly up to 1 mm
and 1 deg, with explicit ``np.random.default_rng(seed)``.
"""

from __future__ import annotations

import math

import numpy as np
import oracle
import pytest

from spherical_calib import platform_pose, sensitivity

DEG = math.pi / 180.0
WORKSPACE = 45.0 * DEG
POSE_TOL = 1e-9  # m and rad
J_RTOL = 1e-6
J_ATOL = 1e-8


def _random_q(rng: np.random.Generator, shape: tuple[int, ...] = ()) -> np.ndarray:
    return rng.uniform(-WORKSPACE, WORKSPACE, (*shape, 2))


def assert_pose_close(actual: np.ndarray, expected: np.ndarray, context: str = "") -> None:
    """Translation within POSE_TOL (m), rotation within POSE_TOL (rad, geodesic)."""
    assert actual.shape == (4, 4), context
    np.testing.assert_allclose(actual[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12, err_msg=context)
    dp = np.linalg.norm(actual[:3, 3] - expected[:3, 3])
    dphi = np.linalg.norm(oracle.rotvec_from_matrix(actual[:3, :3] @ expected[:3, :3].T))
    assert dp <= POSE_TOL, f"{context}: |dp| = {dp:.3e} m\nactual\n{actual}\nexpected\n{expected}"
    assert dphi <= POSE_TOL, (
        f"{context}: |dphi| = {dphi:.3e} rad\nactual\n{actual}\nexpected\n{expected}"
    )
    # and the matrix entries themselves (the rotation must be the same matrix, not just close)
    np.testing.assert_allclose(actual, expected, atol=POSE_TOL, err_msg=context)


def assert_jacobian_close(actual: np.ndarray, expected: np.ndarray, context: str = "") -> None:
    assert actual.shape == (6, 14), context
    np.testing.assert_allclose(actual, expected, rtol=J_RTOL, atol=J_ATOL, err_msg=context)


# --- platform_pose ----------------------------------------------------------------------------


def test_platform_pose_nominal_default() -> None:
    rng = np.random.default_rng(100)
    for q in [np.zeros(2), *_random_q(rng, (4,))]:
        t = np.asarray(platform_pose(q))
        assert_pose_close(t, oracle.platform_pose(q), f"q={q!r}, errors=None")


def test_platform_pose_home_matches_spec() -> None:
    """At q = (0, 0) on the nominal device, T_0_M = H1 H2 with theta2 = -90 deg, d2 = 0."""
    expected = oracle.dh(0.0, 0.0, 0.0, math.pi / 2) @ oracle.dh(
        -math.pi / 2, 0.0, 0.0, math.pi / 2
    )
    assert_pose_close(np.asarray(platform_pose(np.zeros(2))), expected, "home")


@pytest.mark.parametrize("seed", range(6))
def test_platform_pose_vector_errors(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    q, errors = _random_q(rng), oracle.random_errors(rng)
    t = np.asarray(platform_pose(q, errors))
    assert_pose_close(t, oracle.platform_pose(q, errors), f"q={q!r}, errors={errors!r}")


@pytest.mark.parametrize("seed", range(3))
def test_platform_pose_mapping_errors(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    q, errors = _random_q(rng), oracle.random_errors(rng)
    mapping = oracle.errors_as_mapping(errors)
    t = np.asarray(platform_pose(q, mapping))
    assert_pose_close(t, oracle.platform_pose(q, errors), f"q={q!r}, errors={mapping!r}")
    np.testing.assert_allclose(t, np.asarray(platform_pose(q, errors)), atol=1e-14)


def test_platform_pose_errors_keyword_and_list() -> None:
    rng = np.random.default_rng(350)
    q, errors = _random_q(rng), oracle.random_errors(rng)
    expected = oracle.platform_pose(q, errors)
    assert_pose_close(np.asarray(platform_pose(q, errors=errors)), expected, "keyword")
    assert_pose_close(np.asarray(platform_pose(q, errors=list(errors))), expected, "list")
    assert_pose_close(
        np.asarray(platform_pose(q, errors=errors, geometry=None)), expected, "geometry=None"
    )


def test_platform_pose_each_error_parameter_alone() -> None:
    """One error at a time, so that a swapped or mis-signed parameter is named."""
    q = np.array([20.0, -30.0]) * DEG
    for k, name in enumerate(oracle.ERROR_NAMES):
        errors = np.zeros(14)
        errors[k] = 1e-3 if name.startswith(("dd", "da")) and "alpha" not in name else DEG
        t = np.asarray(platform_pose(q, errors))
        assert_pose_close(t, oracle.platform_pose(q, errors), f"{name} = {errors[k]}")


def test_platform_pose_batch_n() -> None:
    rng = np.random.default_rng(400)
    q, errors = _random_q(rng, (6,)), oracle.random_errors(rng)
    t = np.asarray(platform_pose(q, errors))
    assert t.shape == (6, 4, 4)
    for i in range(6):
        assert_pose_close(t[i], oracle.platform_pose(q[i], errors), f"row {i}, q={q[i]!r}")


def test_platform_pose_batch_ab() -> None:
    rng = np.random.default_rng(500)
    q, errors = _random_q(rng, (2, 3)), oracle.random_errors(rng)
    t = np.asarray(platform_pose(q, oracle.errors_as_mapping(errors)))
    assert t.shape == (2, 3, 4, 4)
    for i in range(2):
        for j in range(3):
            assert_pose_close(t[i, j], oracle.platform_pose(q[i, j], errors), f"[{i},{j}]")


def test_platform_pose_batch_equals_scalar_calls() -> None:
    rng = np.random.default_rng(550)
    q, errors = _random_q(rng, (4,)), oracle.random_errors(rng)
    batch = np.asarray(platform_pose(q, errors))
    for i in range(4):
        np.testing.assert_allclose(batch[i], np.asarray(platform_pose(q[i], errors)), atol=1e-12)


def test_platform_pose_workspace_corners() -> None:
    errors = oracle.random_errors(np.random.default_rng(600))
    q = np.radians([[45, 45], [45, -45], [-45, 45], [-45, -45]])
    t = np.asarray(platform_pose(q, errors))
    for i in range(4):
        assert_pose_close(t[i], oracle.platform_pose(q[i], errors), f"corner q={q[i]!r}")


# --- sensitivity ------------------------------------------------------------------------------


def test_sensitivity_nominal_default() -> None:
    q = _random_q(np.random.default_rng(700))
    jac = np.asarray(sensitivity(q))
    assert_jacobian_close(jac, oracle.sensitivity_fd(q), f"q={q!r}, errors=None")


@pytest.mark.parametrize("seed", range(3))
def test_sensitivity_vector_errors(seed: int) -> None:
    rng = np.random.default_rng(800 + seed)
    q, errors = _random_q(rng), oracle.random_errors(rng)
    jac = np.asarray(sensitivity(q, errors))
    assert_jacobian_close(jac, oracle.sensitivity_fd(q, errors), f"q={q!r}, errors={errors!r}")


def test_sensitivity_mapping_errors() -> None:
    rng = np.random.default_rng(900)
    q, errors = _random_q(rng), oracle.random_errors(rng)
    jac = np.asarray(sensitivity(q, errors=oracle.errors_as_mapping(errors), geometry=None))
    assert_jacobian_close(jac, oracle.sensitivity_fd(q, errors), f"q={q!r}")


def test_sensitivity_batch_n() -> None:
    rng = np.random.default_rng(1000)
    q, errors = _random_q(rng, (3,)), oracle.random_errors(rng)
    jac = np.asarray(sensitivity(q, errors))
    assert jac.shape == (3, 6, 14)
    for i in range(3):
        assert_jacobian_close(jac[i], oracle.sensitivity_fd(q[i], errors), f"row {i}")


def test_sensitivity_batch_ab() -> None:
    rng = np.random.default_rng(1100)
    q, errors = _random_q(rng, (2, 2)), oracle.random_errors(rng)
    jac = np.asarray(sensitivity(q, errors))
    assert jac.shape == (2, 2, 6, 14)
    for i in range(2):
        for j in range(2):
            assert_jacobian_close(jac[i, j], oracle.sensitivity_fd(q[i, j], errors), f"[{i},{j}]")


def test_sensitivity_consistent_with_package_platform_pose() -> None:
    """Diagnostic: the package's J against central differences of its own platform_pose.

    If this passes while the oracle comparisons fail, the disagreement is in the pose itself.
    """
    rng = np.random.default_rng(1200)
    q, errors = _random_q(rng), oracle.random_errors(rng)
    t0 = np.asarray(platform_pose(q, errors))
    h = 1e-6
    jac_fd = np.empty((6, 14))
    for k in range(14):
        de = np.zeros(14)
        de[k] = h
        plus = oracle.pose_difference(np.asarray(platform_pose(q, errors + de)), t0)
        minus = oracle.pose_difference(np.asarray(platform_pose(q, errors - de)), t0)
        jac_fd[:, k] = (plus - minus) / (2 * h)
    # looser: the package's own loop tolerance is unknown
    np.testing.assert_allclose(np.asarray(sensitivity(q, errors)), jac_fd, rtol=1e-5, atol=1e-7)
