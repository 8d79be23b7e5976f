"""Kinematic core: loop closure, FK/IK, sensitivity, failure modes (issue 2)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import LIMIT_RAD, random_errors
from hypothesis import given, settings
from hypothesis import strategies as st

import spherical_calib as sc
from spherical_calib.exceptions import KinematicsError
from spherical_calib.kinematics.closure import LOOP_TOLERANCE, dh_matrices, solve_loop
from spherical_calib.kinematics.geometry import PARAMETER_NAMES, ErrorParameters, Geometry
from spherical_calib.kinematics.lie import so3_log

angle = st.floats(-float(LIMIT_RAD), float(LIMIT_RAD), allow_nan=False)
seeds = st.integers(0, 2**32 - 1)


def _loop_product(chain):
    """H1..H5 recomputed from scratch with the solved passive values (independent of Chain)."""
    return chain.frames[..., 5, :, :]


@settings(max_examples=60, deadline=None)
@given(q1=angle, q5=angle, seed=seeds)
def test_loop_residual_and_orthonormality(q1, q5, seed):
    rng = np.random.default_rng(seed)
    e = random_errors(rng)
    chain = solve_loop(np.array([q1, q5]), e)
    table = Geometry.nominal().with_errors(e)
    theta = [q1 + table.theta_offset[0], *chain.passive[:3], q5 + table.theta_offset[4]]
    d = [table.d[0], *chain.passive[3:], table.d[4]]
    P = np.eye(4)
    for H in dh_matrices(theta, d, table.a, table.alpha):
        P = P @ H
    assert np.max(np.abs(P - np.eye(4))) <= 1e-12
    assert np.max(np.abs(chain.residual)) <= LOOP_TOLERANCE
    R = sc.platform_pose(np.array([q1, q5]), e)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(q1=angle, q5=angle)
def test_ik_of_fk_is_identity(q1, q5):
    q = np.array([q1, q5])
    u = sc.pointing_direction(sc.platform_pose(q))
    np.testing.assert_allclose(sc.inverse_kinematics(u), q, atol=1e-10)


@settings(max_examples=25, deadline=None)
@given(seed=seeds)
def test_batch_equals_per_pose(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-LIMIT_RAD, LIMIT_RAD, (3, 4, 2))
    e = random_errors(rng)
    T = sc.platform_pose(q, e)
    J = sc.sensitivity(q, e)
    assert T.shape == (3, 4, 4, 4) and J.shape == (3, 4, 6, 14)
    for idx in np.ndindex(3, 4):
        np.testing.assert_allclose(T[idx], sc.platform_pose(q[idx], e), atol=1e-14)
        np.testing.assert_allclose(J[idx], sc.sensitivity(q[idx], e), atol=1e-12)


def _numeric_sensitivity(q, e, h=1e-6):
    T0 = sc.platform_pose(q, e)
    J = np.zeros(q.shape[:-1] + (6, 14))
    for k in range(14):
        dp, dm = e.copy(), e.copy()
        dp[k] += h
        dm[k] -= h
        Tp, Tm = sc.platform_pose(q, dp), sc.platform_pose(q, dm)
        R0t = np.swapaxes(T0[..., :3, :3], -1, -2)
        J[..., :3, k] = (Tp[..., :3, 3] - Tm[..., :3, 3]) / (2 * h)
        J[..., 3:, k] = (so3_log(Tp[..., :3, :3] @ R0t) - so3_log(Tm[..., :3, :3] @ R0t)) / (2 * h)
    return J


@settings(max_examples=25, deadline=None)
@given(seed=seeds)
def test_sensitivity_matches_central_differences(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-LIMIT_RAD, LIMIT_RAD, (4, 2))
    e = random_errors(rng)
    J = sc.sensitivity(q, e)
    Jn = _numeric_sensitivity(q, e)
    scale = np.max(np.abs(Jn), axis=(-1, -2), keepdims=True)
    assert np.max(np.abs(J - Jn) / scale) <= 1e-6


def test_errors_as_vector_mapping_and_object_agree(rng):
    e = random_errors(rng)
    q = rng.uniform(-LIMIT_RAD, LIMIT_RAD, (5, 2))
    mapping = dict(zip(PARAMETER_NAMES, e, strict=True))
    T = sc.platform_pose(q, e)
    np.testing.assert_array_equal(T, sc.platform_pose(q, mapping))
    np.testing.assert_array_equal(T, sc.platform_pose(q, ErrorParameters.from_vector(e)))
    assert ErrorParameters.from_mapping(mapping).as_dict() == pytest.approx(mapping)
    with pytest.raises(ValueError, match="unknown error parameter"):
        sc.platform_pose(q, {"dtheta9": 0.1})


def test_nominal_device_is_spherical(rng):
    q = rng.uniform(-LIMIT_RAD, LIMIT_RAD, (50, 2))
    passive = sc.passive_joints(q)
    np.testing.assert_allclose(passive[:, 3:], 0.0, atol=1e-15)
    np.testing.assert_allclose(sc.platform_pose(q)[:, :3, 3], 0.0, atol=1e-15)
    home = sc.passive_joints(np.zeros(2))
    np.testing.assert_allclose(np.degrees(home[:3]), [-90.0, 90.0, -90.0], atol=1e-12)


def test_errors_make_the_platform_translate(rng):
    e = random_errors(rng)
    passive = sc.passive_joints(rng.uniform(-LIMIT_RAD, LIMIT_RAD, (20, 2)), e)
    # Millimetre-sized length errors give slides of the same order.
    assert 1e-5 < np.max(np.abs(passive[:, 3:])) < 1e-2


def test_passive_angles_stay_on_the_home_branch():
    q = np.radians(np.stack(np.meshgrid(np.linspace(-45, 45, 7), np.linspace(-45, 45, 7)), -1))
    passive = sc.passive_joints(q.reshape(-1, 2))
    # Continuation from home: the passive angles vary smoothly and stay near the home values.
    assert np.max(np.abs(np.degrees(passive[:, :3]) - [-90.0, 90.0, -90.0])) < 90.0


def test_unassemblable_configuration_is_reported():
    # A device with twists far from 90 deg cannot close the loop everywhere.
    g = Geometry.nominal()
    bent = Geometry(alpha=np.radians([90, 30, 30, 90, 90]), a=g.a, d=g.d,
                    theta_offset=g.theta_offset, q_limits=g.q_limits,
                    home_passive=g.home_passive)  # fmt: skip
    with pytest.raises(KinematicsError) as info:
        solve_loop(np.radians([[0.0, 0.0], [80.0, -80.0]]), geometry=bent)
    assert info.value.kind == "unreachable"


def test_singular_configuration_is_reported():
    # Joint axes 2 and 4 become parallel at q1 = 90, q5 = -90 deg (both along the base x axis).
    with pytest.raises(KinematicsError) as info:
        solve_loop(np.radians([[0.0, 0.0], [90.0, -90.0]]))
    assert info.value.kind == "singular" and info.value.indices == (1,)


def test_ik_failure_kinds():
    with pytest.raises(KinematicsError) as info:
        sc.inverse_kinematics(np.array([1.0, 0.0, 0.0]))  # the other hemisphere
    assert info.value.kind == "unreachable"
    with pytest.raises(KinematicsError) as info:
        sc.inverse_kinematics(np.array([0.0, 0.0, 1.0]))  # along joint 1's axis
    assert info.value.kind == "singular"
    with pytest.raises(KinematicsError) as info:
        sc.inverse_kinematics(np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, -1.2]]))
    assert info.value.kind == "out_of_limits" and info.value.indices == (1,)
    q = sc.inverse_kinematics(np.array([-1.0, 0.0, -1.2]), check_limits=False)
    assert np.degrees(q[1]) > 45


def test_geometry_toml_round_trip(tmp_path, rng):
    g = Geometry.nominal().with_errors(random_errors(rng))
    path = tmp_path / "g.toml"
    sc.save_geometry(g, path, comment="test")
    g2 = sc.load_geometry(path)
    for name in ("alpha", "a", "d", "theta_offset", "q_limits", "home_passive"):
        np.testing.assert_allclose(getattr(g2, name), getattr(g, name), atol=1e-15)
    e = g2.errors_relative_to(Geometry.nominal())
    q = rng.uniform(-LIMIT_RAD, LIMIT_RAD, (5, 2))
    np.testing.assert_allclose(sc.platform_pose(q, geometry=g2), sc.platform_pose(q, e), atol=1e-14)


def test_bad_geometry_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("joints = [ { joint = 1 } ]\n")
    with pytest.raises(sc.InputError, match="bad.toml"):
        sc.load_geometry(path)


def test_identifiability_table_units_follow_the_free_mask():
    """Issue 8.5 bug: with ``free`` given, each printed sigma has its own parameter's unit
    (dalpha1 in mdeg, da1 in µm), not that of the parameter at the same position of the 14."""
    from spherical_calib.kinematics.identifiability import identifiability
    from spherical_calib.kinematics.scene import (
        default_T_cam_base,
        default_T_M_target,
        workspace_grid,
    )

    free = np.ones(26, bool)
    free[0] = False  # dtheta1 held: every later parameter moves up one position
    report = identifiability(workspace_grid(5), default_T_cam_base(), default_T_M_target(),
                             free=free)  # fmt: skip
    table = report.table().split("Cramér–Rao sigma of the parameters:")[1]
    table = table.split("strongest correlations:")[0]
    lines = {ln.split()[0]: ln for ln in table.strip().splitlines()}
    assert "dtheta1" not in lines
    assert lines["dd1"].endswith("µm") and lines["dalpha1"].endswith("mdeg")
    assert lines["da1"].endswith("µm") and lines["dtheta5"].endswith("mdeg")


def test_weakest_combinations_are_scaled_to_their_largest_term():
    """Issue 8.5 bug: the normalisation makes the largest coefficient of each weak direction
    +-1 (it did nothing before)."""
    from spherical_calib.kinematics.identifiability import identifiability
    from spherical_calib.kinematics.scene import (
        default_T_cam_base,
        default_T_M_target,
        workspace_grid,
    )

    report = identifiability(workspace_grid(4), default_T_cam_base(), default_T_M_target())
    for comb in report.weakest:
        assert abs(abs(comb.terms[0][1]) - 1.0) < 1e-12
