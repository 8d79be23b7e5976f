"""The identifiable parameter subset (kinematics.identifiable): known structures as the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from spherical_calib.kinematics import identifiable
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.kinematics.identifiability import stacked_jacobian, whitening
from spherical_calib.kinematics.identifiable import identifiable_for, identifiable_parameters
from spherical_calib.kinematics.mechanism import FiveBar, load_mechanism
from spherical_calib.kinematics.observation import POSE_TANGENT, residual_jacobians
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid

DATA = Path(__file__).parent / "data" / "real_positioner"
POSE_NAMES = tuple(f"T_cam_base.{c}" for c in POSE_TANGENT) + tuple(
    f"T_M_target.{c}" for c in POSE_TANGENT
)


def random_pose(rng: np.random.Generator, distance_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(0.0, distance_m, 3)
    return T


def serial_jacobian(chain, q, T_cam_base, T_M_target, sigma_t=1e-4, sigma_r=5e-4):
    """Whitened stacked Jacobian (6N, P + 12) of the observation residual of a chain."""
    T_0M, J = chain.pose_and_jacobian(None, q)
    D = np.concatenate(residual_jacobians(T_cam_base, T_0M, T_M_target, J), axis=-1)
    return (whitening(sigma_t, sigma_r, n=len(q)) @ D).reshape(-1, D.shape[-1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_real_positioner_keeps_dalpha1_and_da1(seed):
    """Two revolute joints with free T_cam_base and T_M_target: dtheta1, dd1 turn / slide the
    base about / along z_0 (= a change of T_cam_base); the second joint's four errors commute
    with q2's rotation or follow it (= a change of T_M_target). Only the common normal of the two
    axes, a1 and alpha1, is left (the classical result for a 2R chain)."""
    chain = load_mechanism(DATA / "mechanism.toml")
    q = np.loadtxt(DATA / "observations.csv", delimiter=",", skiprows=1, usecols=(0, 1))
    rng = np.random.default_rng(seed)
    A = serial_jacobian(chain, q, random_pose(rng, 1.0), random_pose(rng, 0.1))
    out = identifiable_parameters(A, chain.parameter_names + POSE_NAMES, chain.n_params)
    assert out.kept == ("dalpha1", "da1")
    assert out.fixed == {
        "dtheta1": "absorbed by T_cam_base",
        "dd1": "absorbed by T_cam_base",
        "dtheta2": "absorbed by T_M_target",
        "dd2": "absorbed by T_M_target",
        "dalpha2": "absorbed by T_M_target",
        "da2": "absorbed by T_M_target",
    }
    np.testing.assert_array_equal(out.free, [False, False, True, True] + [False] * 4)
    # The absorbed columns are absorbed to round-off, the kept ones clearly are not.
    assert np.all(out.unexplained[~out.free] < 1e-10)
    assert np.all(out.unexplained[out.free] > 1e-2)
    # Independent count: rank of the whole Jacobian = 12 poses + the kept parameters.
    s = np.linalg.svd(A / np.linalg.norm(A, axis=0), compute_uv=False)
    assert int(np.sum(s > 1e-8 * s[0])) == 12 + len(out.kept)


def test_five_bar_good_grid_keeps_all_fourteen():
    q = workspace_grid(8, 40.0)
    T_cb, T_mt = default_T_cam_base(), default_T_M_target()
    D = stacked_jacobian(q, T_cb, T_mt)
    A = whitening(20e-6, 1e-4, n=len(q)) @ D
    out = identifiable_parameters(A, PARAMETER_NAMES + POSE_NAMES, 14)
    assert out.kept == PARAMETER_NAMES
    assert out.fixed == {}
    assert np.all(out.pivots > 1e-4)


def test_generic_path_matches_the_five_bar_one():
    """The mechanism-generic stacked Jacobian equals the five-bar's own, and so do the sets."""
    rng = np.random.default_rng(4)
    q = workspace_grid(5, 40.0)
    errors = rng.normal(0.0, 1e-3, 14)
    T_cb, T_mt = default_T_cam_base(), default_T_M_target()
    np.testing.assert_allclose(
        stacked_jacobian(q, T_cb, T_mt, errors, mechanism=FiveBar()),
        stacked_jacobian(q, T_cb, T_mt, errors),
        rtol=1e-12,
        atol=1e-12,
    )
    out = identifiable_for(FiveBar(), q, T_cb, T_mt, 20e-6, 1e-4, errors)
    assert out.kept == PARAMETER_NAMES


def test_positioner_through_identifiable_for():
    chain = load_mechanism(DATA / "mechanism.toml")
    q = np.loadtxt(DATA / "observations.csv", delimiter=",", skiprows=1, usecols=(0, 1))
    rng = np.random.default_rng(9)
    out = identifiable_for(chain, q, random_pose(rng, 1.0), random_pose(rng, 0.1), 2e-4, 5e-4)
    assert out.kept == ("dalpha1", "da1")
    assert identifiable.POSE_NAMES == POSE_NAMES


def test_five_bar_one_pose_loses_parameters():
    """A single pose gives 6 equations: at most 6 - 12 < 0 parameter directions beyond the
    poses, so every parameter is absorbed by the poses."""
    q = np.zeros((1, 2))
    D = stacked_jacobian(q, default_T_cam_base(), default_T_M_target())
    out = identifiable_parameters(D, PARAMETER_NAMES + POSE_NAMES, 14)
    assert out.kept == ()
    assert set(out.fixed) == set(PARAMETER_NAMES)
    assert all(r.startswith("absorbed by T_") for r in out.fixed.values())


def synthetic(rng: np.random.Generator, rows: int = 60):
    """Pose columns (12) and parameter columns of known structure:

    p_free  random: identifiable;
    p_cb    a combination of T_cam_base columns: absorbed by T_cam_base;
    p_both  T_M_target columns mostly, T_cam_base less: absorbed by T_M_target and T_cam_base;
    p_coll  0.5 p_free plus a large pose part: collinear with p_free;
    p_none  zero: no effect;
    p_weak  a pose combination plus 1e-4 of a random direction: identifiable at rtol 1e-6.
    """
    poses = rng.normal(size=(rows, 12))
    p_free = rng.normal(size=rows)
    cols = {
        "p_free": p_free * 1e3,
        "p_cb": poses[:, :6] @ rng.normal(size=6),
        "p_both": poses[:, 6:] @ (3 + rng.random(6)) + 0.5 * poses[:, :6] @ rng.random(6),
        "p_coll": 0.5 * p_free + 5.0 * poses @ rng.normal(size=12),
        "p_none": np.zeros(rows),
        "p_weak": poses @ rng.normal(size=12) + 1e-4 * rng.normal(size=rows),
    }
    A = np.column_stack(list(cols.values()) + [poses])
    return A, tuple(cols) + POSE_NAMES


def test_synthetic_reasons():
    A, names = synthetic(np.random.default_rng(7))
    out = identifiable_parameters(A, names, 6)
    assert out.kept == ("p_free", "p_weak")
    assert out.fixed == {
        "p_cb": "absorbed by T_cam_base",
        "p_both": "absorbed by T_M_target and T_cam_base",
        "p_coll": "collinear with p_free",
        "p_none": "no effect",
    }
    assert out.pivot_order[0] == "p_free"
    # A looser threshold drops the weak parameter as absorbed by the poses.
    loose = identifiable_parameters(A, names, 6, rtol=1e-3)
    assert loose.kept == ("p_free",)
    assert loose.fixed["p_weak"].startswith("absorbed by ")


def test_independent_of_column_units():
    """Rescaling a column (a unit change, or the noise level) changes no decision."""
    rng = np.random.default_rng(8)
    A, names = synthetic(rng)
    ref = identifiable_parameters(A, names, 6)
    scaled = identifiable_parameters(A * 10.0 ** rng.uniform(-6, 6, A.shape[1]), names, 6)
    assert scaled.kept == ref.kept and scaled.fixed == ref.fixed


@pytest.mark.parametrize("rank", [7, 4])
def test_pivoted_qr_matches_lapack(rank):
    """Against LAPACK's geqp3 (scipy.linalg.qr with pivoting), full rank and rank deficient."""
    rng = np.random.default_rng(rank)
    M = rng.normal(size=(40, rank)) @ rng.normal(size=(rank, 7)) * 10.0 ** rng.uniform(-3, 3, 7)
    Q, diag, order = identifiable.pivoted_qr(M, tol=1e-10 * np.linalg.norm(M))
    _, R, piv = scipy.linalg.qr(M, mode="economic", pivoting=True)
    np.testing.assert_array_equal(order[:rank], piv[:rank])
    np.testing.assert_allclose(diag[:rank], np.abs(np.diag(R))[:rank], rtol=1e-9)
    assert Q.shape == (40, rank) and np.all(diag[rank:] == 0.0)
    np.testing.assert_allclose(Q.T @ Q, np.eye(rank), atol=1e-13)
    np.testing.assert_allclose(Q @ (Q.T @ M), M, atol=1e-9 * np.abs(M).max())


def test_shape_errors():
    with pytest.raises(ValueError, match="columns"):
        identifiable_parameters(np.zeros((6, 5)), ("a", "b"), 1)
