"""Tests of the independent kinematics oracle (``tests/oracle.py``) against SPEC §1 and §2.1."""

from __future__ import annotations

import csv
import math

import numpy as np
import oracle
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

DEG = math.pi / 180.0
WORKSPACE = 45.0 * DEG

angle_in_workspace = st.floats(-WORKSPACE, WORKSPACE, allow_nan=False)
seeds = st.integers(0, 2**32 - 1)
few = settings(max_examples=15, deadline=None)


def _random_case(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-WORKSPACE, WORKSPACE, 2), oracle.random_errors(rng)


# --- D-H building block -----------------------------------------------------------------------


def test_dh_matches_textbook_closed_form() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        th, d, a, al = rng.uniform(-3, 3, 4)
        ct, st_, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        expected = np.array(
            [
                [ct, -st_ * ca, st_ * sa, a * ct],
                [st_, ct * ca, -ct * sa, a * st_],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        np.testing.assert_allclose(oracle.dh(th, d, a, al), expected, atol=1e-15)


def test_dh_factor_order() -> None:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha): the origin lands at (a cos theta, a sin theta, d)."""
    h = oracle.dh(math.pi / 2, 0.3, 0.2, 0.0)
    np.testing.assert_allclose(h[:3, 3], [0.0, 0.2, 0.3], atol=1e-15)
    # alpha turns about the new x axis (= base y here): new z = Rz(90) Rx(90) e_z = (1, 0, 0)
    h = oracle.dh(math.pi / 2, 0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(h[:3, 2], [1.0, 0.0, 0.0], atol=1e-15)


def test_error_vector_and_mapping_agree() -> None:
    e = oracle.random_errors(np.random.default_rng(2))
    np.testing.assert_array_equal(oracle.errors_as_vector(oracle.errors_as_mapping(e)), e)
    assert tuple(oracle.errors_as_mapping(e)) == oracle.ERROR_NAMES
    with pytest.raises(ValueError):
        oracle.errors_as_vector({"dtheta1": 0.0})
    with pytest.raises(ValueError):
        oracle.errors_as_vector(np.zeros(13))


def test_random_errors_bounds() -> None:
    e = oracle.errors_as_mapping(oracle.random_errors(np.random.default_rng(3), 1e-3, DEG))
    for name, value in e.items():
        bound = DEG if ("theta" in name or "alpha" in name) else 1e-3
        assert abs(value) <= bound


# --- loop closure -----------------------------------------------------------------------------


def test_home_configuration_matches_spec() -> None:
    sol = oracle.solve_passive((0.0, 0.0), np.zeros(14))
    assert sol["theta2"] == pytest.approx(-90 * DEG, abs=1e-14)
    assert sol["theta3"] == pytest.approx(90 * DEG, abs=1e-14)
    assert sol["theta4"] == pytest.approx(-90 * DEG, abs=1e-14)
    for name in ("d2", "d3", "d4"):
        assert sol[name] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(
        oracle.loop_product((0, 0), np.zeros(14), oracle.HOME_PASSIVE), np.eye(4), atol=1e-15
    )


@few
@given(q1=angle_in_workspace, q5=angle_in_workspace, seed=seeds)
def test_loop_closes(q1: float, q5: float, seed: int) -> None:
    errors = oracle.random_errors(np.random.default_rng(seed))
    x = oracle.solve_passive_vector((q1, q5), errors)
    prod = oracle.loop_product((q1, q5), errors, x)
    np.testing.assert_allclose(prod, np.eye(4), atol=1e-13)


@few
@given(q1=angle_in_workspace, q5=angle_in_workspace, seed=seeds)
def test_platform_pose_is_rigid(q1: float, q5: float, seed: int) -> None:
    errors = oracle.random_errors(np.random.default_rng(seed))
    t = oracle.platform_pose((q1, q5), errors)
    np.testing.assert_allclose(t[:3, :3].T @ t[:3, :3], np.eye(3), atol=1e-14)
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_array_equal(t[3], [0.0, 0.0, 0.0, 1.0])


def test_platform_pose_is_h1_h2() -> None:
    q, errors = _random_case(4)
    x = oracle.solve_passive_vector(q, errors)
    h = oracle.joint_transforms(q, errors, x)
    np.testing.assert_allclose(oracle.platform_pose(q, errors), h[0] @ h[1], atol=1e-15)
    # and the rest of the loop brings {M} back to {0}
    np.testing.assert_allclose(
        oracle.platform_pose(q, errors) @ h[2] @ h[3] @ h[4], np.eye(4), atol=1e-13
    )


@pytest.mark.parametrize("q_deg", [(45, 45), (45, -45), (-45, 45), (-45, -45), (30, -10)])
def test_continuation_step_does_not_change_branch(q_deg: tuple[float, float]) -> None:
    q = np.radians(q_deg)
    errors = oracle.random_errors(np.random.default_rng(5))
    coarse = oracle.solve_passive_vector(q, errors)
    fine = oracle.solve_passive_vector(q, errors, max_step=1.0 * DEG)
    np.testing.assert_allclose(coarse, fine, atol=1e-12)


def test_workspace_is_far_from_singular() -> None:
    """The 6x6 closure Jacobian w.r.t. the passive variables stays well conditioned."""
    rng = np.random.default_rng(6)
    for q in [
        *np.radians([(45, 45), (45, -45), (-45, 45), (-45, -45)]),
        *rng.uniform(-1, 1, (4, 2)),
    ]:
        errors = oracle.random_errors(rng)
        x = oracle.solve_passive_vector(q, errors)
        h = 1e-6
        jac = np.column_stack(
            [
                oracle.loop_residual(q, errors, x + h * e)
                - oracle.loop_residual(q, errors, x - h * e)
                for e in np.eye(6)
            ]
        ) / (2 * h)
        assert np.linalg.cond(jac) < 10.0


# --- nominal device ---------------------------------------------------------------------------


@few
@given(q1=angle_in_workspace, q5=angle_in_workspace)
def test_nominal_slides_zero_and_platform_at_centre(q1: float, q5: float) -> None:
    sol = oracle.solve_passive((q1, q5), None)
    for name in ("d2", "d3", "d4"):
        assert abs(sol[name]) < 1e-14
    np.testing.assert_allclose(oracle.platform_pose((q1, q5))[:3, 3], 0.0, atol=1e-14)


@few
@given(q1=angle_in_workspace, q5=angle_in_workspace)
def test_nominal_orientation_closed_form(q1: float, q5: float) -> None:
    """Nominal 90-degree five-bar, checked against its geometry rather than the D-H chain.

    In {0}: the joint-2 axis is z1 = R(H1) e_z = (sin q1, -cos q1, 0) and the joint-4 axis is
    z3 = R(H4 H5)^T e_z = (sin q5, 0, -cos q5). The joint-3 axis z2 (= z of {M}) is
    orthogonal to both, so z2 = s unit(z1 x z3), and x2 = z1 x z2 (alpha2 = +90 deg). The sign
    s is -1 at home (see the test below) and stays so by continuity, z1 x z3 never vanishing
    in the workspace.
    """
    z1 = np.array([math.sin(q1), -math.cos(q1), 0.0])
    z3 = np.array([math.sin(q5), 0.0, -math.cos(q5)])
    z_m = -np.cross(z1, z3)
    z_m /= np.linalg.norm(z_m)
    rot = oracle.platform_pose((q1, q5))[:3, :3]
    np.testing.assert_allclose(rot[:, 2], z_m, atol=1e-13)
    np.testing.assert_allclose(rot[:, 0], np.cross(z1, z_m), atol=1e-13)


def test_nominal_home_platform_frame() -> None:
    """At home H1 H2 = Rx(90) . Rz(-90) Rx(90), worked by hand."""
    rot = oracle.platform_pose((0.0, 0.0))[:3, :3]
    expected = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(rot, expected, atol=1e-15)


# --- first-order error model ------------------------------------------------------------------


def test_sensitivity_step_size_stability() -> None:
    q, errors = _random_case(7)
    jacs = [oracle.sensitivity_fd(q, errors, step=h) for h in (1e-4, 1e-5, 1e-6)]
    np.testing.assert_allclose(jacs[0], jacs[2], atol=1e-8)
    np.testing.assert_allclose(jacs[1], jacs[2], atol=1e-9)


def test_sensitivity_predicts_pose_change_to_second_order() -> None:
    q, errors = _random_case(8)
    rng = np.random.default_rng(9)
    jac = oracle.sensitivity_fd(q, errors)
    t0 = oracle.platform_pose(q, errors)
    direction = oracle.random_errors(rng)
    misfit = []
    for scale in (1e-1, 1e-2):
        de = oracle.pose_difference(oracle.platform_pose(q, errors + scale * direction), t0)
        misfit.append(np.linalg.norm(de - jac @ (scale * direction)))
    ratio = misfit[0] / misfit[1]
    assert 70 < ratio < 130  # quadratic remainder


def test_sensitivity_structure() -> None:
    """Orientation never depends on lengths; at nominal, position never depends on angles."""
    is_length = np.array([n[:2] in ("dd", "da") and "alpha" not in n for n in oracle.ERROR_NAMES])
    q, errors = _random_case(10)
    jac = oracle.sensitivity_fd(q, errors)
    np.testing.assert_allclose(jac[3:, is_length], 0.0, atol=1e-9)
    jac0 = oracle.sensitivity_fd(q, None)
    np.testing.assert_allclose(jac0[:3, ~is_length], 0.0, atol=1e-9)


def test_sensitivity_offsets_equal_joint_derivatives() -> None:
    """theta_1 = q1 + dtheta1 and theta_5 = q5 + dtheta5: their columns are d(pose)/dq."""
    q, errors = _random_case(18)
    jac = oracle.sensitivity_fd(q, errors)
    t0 = oracle.platform_pose(q, errors)
    h = 1e-6
    for column, dq in ((0, np.array([h, 0.0])), (10, np.array([0.0, h]))):
        d_pose = oracle.pose_difference(
            oracle.platform_pose(q + dq, errors), t0
        ) - oracle.pose_difference(oracle.platform_pose(q - dq, errors), t0)
        np.testing.assert_allclose(jac[:, column], d_pose / (2 * h), atol=1e-8)


# --- observations -----------------------------------------------------------------------------


def test_observe_composes_frames() -> None:
    rng = np.random.default_rng(11)
    q, errors = _random_case(12)
    t_cam_base, t_m_target = oracle.random_pose(rng), oracle.random_pose(rng, 0.01)
    expected = t_cam_base @ oracle.platform_pose(q, errors) @ t_m_target
    np.testing.assert_allclose(
        oracle.observe(q, errors, t_cam_base, t_m_target), expected, atol=1e-15
    )


def _read_rows(path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        return header, np.array([[float(v) for v in row] for row in reader])


def test_simulated_csv_noise_free_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(13)
    q = rng.uniform(-WORKSPACE, WORKSPACE, (5, 2))
    errors = oracle.random_errors(rng)
    t_cam_base, t_m_target = oracle.random_pose(rng), oracle.random_pose(rng, 0.01)
    path = tmp_path / "observations.csv"
    truth = oracle.simulate_observations_csv(path, q, errors, t_cam_base, t_m_target, 0, 0, rng)
    header, rows = _read_rows(path)
    assert header == "q1,q5,tx,ty,tz,qw,qx,qy,qz,sigma_t,sigma_r".split(",")
    assert rows.shape == (5, 11)
    np.testing.assert_array_equal(rows[:, :2], q)
    np.testing.assert_array_equal(rows[:, 9:], 0.0)
    for k in range(5):
        expected = oracle.observe(q[k], errors, t_cam_base, t_m_target)
        np.testing.assert_allclose(truth.T_cam_target[k], expected, atol=1e-15)
        np.testing.assert_allclose(rows[k, 2:5], expected[:3, 3], atol=1e-15)
        quat = rows[k, 5:9]
        assert np.linalg.norm(quat) == pytest.approx(1.0, abs=1e-15)
        assert quat[0] >= 0
        np.testing.assert_allclose(
            oracle.matrix_from_quaternion_wxyz(quat), expected[:3, :3], atol=1e-15
        )


def test_quaternion_is_hamilton_scalar_first() -> None:
    # 90 degrees about z: (cos 45, 0, 0, sin 45)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(oracle.quaternion_wxyz(rot), [s, 0, 0, s], atol=1e-15)


def test_simulated_csv_noise_follows_spec(tmp_path) -> None:
    """t_meas = t + n_t and R_meas = Exp(n_r) R (noise on the left), per-row sigmas."""
    n = 40
    q = np.zeros((n, 2))
    errors = oracle.random_errors(np.random.default_rng(14))
    t_cam_base = oracle.random_pose(np.random.default_rng(15))
    t_m_target = oracle.random_pose(np.random.default_rng(16), 0.01)
    sigma_t = np.linspace(1e-4, 1e-3, n)
    sigma_r = np.linspace(1e-3, 1e-2, n)
    path = tmp_path / "observations.csv"
    truth = oracle.simulate_observations_csv(
        path, q, errors, t_cam_base, t_m_target, sigma_t, sigma_r, np.random.default_rng(17)
    )
    _, rows = _read_rows(path)
    np.testing.assert_allclose(rows[:, 9], sigma_t, rtol=1e-16)
    np.testing.assert_allclose(rows[:, 10], sigma_r, rtol=1e-16)
    replay = np.random.default_rng(17)
    for k in range(n):
        n_t = sigma_t[k] * replay.standard_normal(3)
        n_r = sigma_r[k] * replay.standard_normal(3)
        true_k = truth.T_cam_target[k]
        np.testing.assert_allclose(rows[k, 2:5], true_k[:3, 3] + n_t, atol=1e-15)
        r_meas = oracle.matrix_from_quaternion_wxyz(rows[k, 5:9])
        np.testing.assert_allclose(
            r_meas, oracle.matrix_from_rotvec(n_r) @ true_k[:3, :3], atol=1e-14
        )
        # the left perturbation, read back, is n_r itself
        np.testing.assert_allclose(
            oracle.rotvec_from_matrix(r_meas @ true_k[:3, :3].T), n_r, atol=1e-13
        )
    # normalised noise has unit variance (loose: 40 rows x 3 components)
    z_t = (rows[:, 2:5] - truth.T_cam_target[:, :3, 3]) / sigma_t[:, None]
    assert 0.6 < z_t.std() < 1.4


# --- Cramér–Rao bound -------------------------------------------------------------------------


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    q, errors = _random_case(seed)
    return q, errors, oracle.random_pose(rng), oracle.random_pose(rng, 0.01)


def test_pose_chart_round_trip() -> None:
    rng = np.random.default_rng(30)
    t_hat = oracle.random_pose(rng)
    xi = np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 0.3, 3)])
    moved = oracle.perturb_pose_body(t_hat, xi)
    np.testing.assert_allclose(oracle.pose_tangent_between(t_hat, moved), xi, atol=1e-14)
    # body frame: dt is expressed in the pose's own axes
    np.testing.assert_allclose(moved[:3, 3], t_hat[:3, 3] + t_hat[:3, :3] @ xi[:3], atol=1e-15)


def test_observation_jacobian_pose_columns_closed_form() -> None:
    """T_C_T = X T_0_M Y with X, Y perturbed in their body tangents [dt; dr]:
    dX: dt -> R_C0 dt, dr -> translation -R_C0 [p]x dr (p: target origin in {0}), rotation R_C0;
    dY: dt -> R_CT dt, dr -> rotation R_CT dr, no translation."""
    q, errors, x, y = _scene(31)
    jac = oracle.observation_jacobian(q, errors, x, y)
    t_base_m = oracle.platform_pose(q, errors)
    p_target_base = (t_base_m @ y)[:3, 3]
    r_c0, r_ct = x[:3, :3], (x @ t_base_m @ y)[:3, :3]
    expected_x = np.block([[r_c0, -r_c0 @ _skew(p_target_base)], [np.zeros((3, 3)), r_c0]])
    expected_y = np.block([[r_ct, np.zeros((3, 3))], [np.zeros((3, 3)), r_ct]])
    np.testing.assert_allclose(jac[:, 14:20], expected_x, atol=1e-9)
    np.testing.assert_allclose(jac[:, 20:], expected_y, atol=1e-9)


def test_observation_jacobian_error_columns_are_the_sensitivity_moved_to_the_camera() -> None:
    """de = [dp; dphi] of the platform (base frame, SPEC §1.4) moves the target origin by
    dp + dphi x (p_T - p_M) and turns it by dphi; the camera sees both rotated by R_C0."""
    q, errors, x, y = _scene(32)
    jac = oracle.observation_jacobian(q, errors, x, y)
    sens = oracle.sensitivity_fd(q, errors)
    t_base_m = oracle.platform_pose(q, errors)
    lever = (t_base_m @ y)[:3, 3] - t_base_m[:3, 3]
    r_c0 = x[:3, :3]
    expected = np.vstack([r_c0 @ (sens[:3] - _skew(lever) @ sens[3:]), r_c0 @ sens[3:]])
    np.testing.assert_allclose(jac[:, :14], expected, atol=1e-8)


def test_observation_jacobian_step_size_stability() -> None:
    q, errors, x, y = _scene(33)
    coarse = oracle.observation_jacobian(q, errors, x, y, step=1e-5, pose_step=1e-5)
    fine = oracle.observation_jacobian(q, errors, x, y)
    np.testing.assert_allclose(coarse, fine, atol=1e-8)


def test_crb_scales_with_the_noise_and_holds_known_unknowns() -> None:
    rng = np.random.default_rng(34)
    q = rng.uniform(-WORKSPACE, WORKSPACE, (12, 2))
    errors = oracle.random_errors(rng)
    x, y = oracle.random_pose(rng), oracle.random_pose(rng, 0.01)
    crb = oracle.crb_covariance(q, errors, x, y, 2e-5, 1e-4)
    assert crb.shape == (26, 26) and len(oracle.UNKNOWN_NAMES) == 26
    np.testing.assert_allclose(crb, crb.T, atol=0)
    assert np.all(np.linalg.eigvalsh(crb) > 0)
    half = oracle.crb_covariance(q, errors, x, y, 1e-5, 5e-5)
    np.testing.assert_allclose(half, crb / 4, rtol=1e-6, atol=1e-6 * np.abs(crb).max())
    # Holding an unknown known can only shrink the others' variances.
    free = np.ones(26, bool)
    free[[1, 11]] = False
    held = oracle.crb_covariance(q, errors, x, y, 2e-5, 1e-4, free=free)
    assert np.all(held[~free] == 0.0)
    assert np.all(np.diag(held)[free] <= np.diag(crb)[free] * (1 + 1e-9))
