"""Issue 8 parts 1 and 3: a robust kernel never changes the reported uncertainty, and
``converged`` means GTSAM's tolerances were met.

The data come from the independent oracle (tests/oracle.py), so nothing here compares the
package with itself: on clean data the robust solves must report the Gaussian solve's sigmas
(within 1%, the issue's target; in fact equal, because the estimate always comes from the
Gaussian refit on the inliers), and a run stopped by its iteration cap must say so.
"""

from __future__ import annotations

import numpy as np
import pytest

from spherical_calib.calibration import prepare, solve
from spherical_calib.calibration.graph import run_lm
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.measurements import Observations
from tests import oracle


def _observations(rng, q, errors, sigma_t=20e-6, sigma_r=1e-4):
    from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target

    X, Y = default_T_cam_base(), default_T_M_target()
    T = np.array([X @ oracle.platform_pose(qk, errors) @ Y for qk in q])
    noisy = np.array([make_pose(so3_exp(rng.normal(0, sigma_r, 3)) @ Tk[:3, :3],
                                Tk[:3, 3] + rng.normal(0, sigma_t, 3)) for Tk in T])  # fmt: skip
    return Observations.from_arrays(q, noisy, sigma_t, sigma_r)


@pytest.mark.parametrize("method", ["factor-graph", "first-order"])
def test_robust_kernels_do_not_change_the_sigmas_on_clean_data(method):
    rng = np.random.default_rng(5)
    q = workspace_grid(6, 40.0)
    errors = rng.normal(size=14) * 2e-4
    problem = prepare(_observations(rng, q, errors))
    gauss = solve(problem, method)
    for kernel in ("huber", "cauchy"):
        res = solve(problem, method, robust_kernel=kernel)
        assert res.outliers == gauss.outliers == ()
        np.testing.assert_allclose(res.sigma, gauss.sigma, rtol=0.01)
        np.testing.assert_allclose(res.errors.vector, gauss.errors.vector,
                                   atol=1e-3 * np.min(gauss.sigma))  # fmt: skip
        assert res.robust == kernel and "refit" in res.info


def test_robust_stage_alone_would_change_them():
    """The refit is what keeps the sigmas: without it a Cauchy kernel's re-weighted
    covariance differs (down-weighted inliers), so the test above can fail."""
    rng = np.random.default_rng(6)
    q = workspace_grid(6, 40.0)
    problem = prepare(_observations(rng, q, rng.normal(size=14) * 2e-4))
    gauss = solve(problem)
    raw = solve(problem, robust_kernel="cauchy", refit_inliers=False)
    assert np.max(np.abs(raw.sigma / gauss.sigma - 1)) > 0.01


def test_an_iteration_cap_is_not_convergence():
    rng = np.random.default_rng(7)
    q = workspace_grid(6, 40.0)
    problem = prepare(_observations(rng, q, rng.normal(size=14) * 3e-4))
    capped = solve(problem, max_iterations=1)
    assert not capped.converged and "iteration cap 1" in capped.convergence
    full = solve(problem)
    assert full.converged and full.convergence.startswith("converged")
    data = capped.to_json_dict()
    assert data["converged"] is False and "iteration cap" in data["convergence"]


def test_the_damping_bound_is_not_convergence():
    """A run that stops because no damped step lowers the cost (here: a factor whose Jacobian
    has the wrong sign, so every step goes uphill) is not converged, and says why."""
    import gtsam

    def wrong_jacobian(this, values, H):
        x = values.atVector(0)
        if H is not None:
            H[0] = -np.eye(2)  # the true Jacobian is +I
        return x - 1.0

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), [0], wrong_jacobian))
    values = gtsam.Values()
    values.insert(0, np.zeros(2))
    out = run_lm(graph, values, 100)
    assert not out.converged
    assert "damping reached its upper bound" in out.reason
    good = gtsam.NonlinearFactorGraph()
    good.add(gtsam.PriorFactorVector(0, np.ones(2), gtsam.noiseModel.Unit.Create(2)))
    assert run_lm(good, values, 100).converged


def test_hand_eye_refinement_reaches_the_least_squares_minimum_from_a_poor_start():
    """Three pictures of a simulated robot whose flange poses are 2 mm / 0.2° off, weighted as
    a picture's PnP pose (1 µm, 20 µrad): from the closed form, plain Gauss-Newton overshoots
    and crawls (it failed to converge in 50 iterations here, and so stopped a cross-validation
    fold); the damped refinement reaches scipy's Levenberg-Marquardt minimum of the same
    weighted cost (an independent solver, run to its tolerances from the same start)."""
    from scipy.optimize import least_squares

    from spherical_calib.calibration.handeye import (
        _body_update,
        refine_poses,
        robot_world_hand_eye,
    )
    from spherical_calib.kinematics.observation import pose_residual, predict
    from spherical_calib.workflow import robot_scene

    for seed, held in ((1, 0), (16, 3)):
        scene = robot_scene(np.random.default_rng([0, seed]), 4)
        keep = [k for k in range(4) if k != held]
        A = scene.device.T_cam_target(scene.q_true)[keep]
        B = scene.device.model.pose_and_jacobian(np.zeros(0), scene.q_reported)[0][keep]
        W = np.broadcast_to(np.diag([1e6] * 3 + [5e4] * 3), (3, 6, 6)).copy()
        X0, Y0 = robot_world_hand_eye(A, B)

        def whitened(p, X0=X0, Y0=Y0, A=A, B=B, W=W):
            X, Y = _body_update(X0, p[:6]), _body_update(Y0, p[6:])
            return np.einsum("nij,nj->ni", W, pose_residual(A, predict(X, B, Y))).ravel()

        X, Y, _ = refine_poses(A, B, X0, Y0, W)
        ref = least_squares(whitened, np.zeros(12), method="lm", xtol=1e-15, ftol=1e-15,
                            gtol=1e-15, max_nfev=20000)  # fmt: skip
        cost = np.sum(np.einsum("nij,nj->ni", W, pose_residual(A, predict(X, B, Y))) ** 2)
        assert cost == pytest.approx(2 * ref.cost, rel=1e-9)
        np.testing.assert_allclose(X, _body_update(X0, ref.x[:6]), atol=1e-6)
        np.testing.assert_allclose(Y, _body_update(Y0, ref.x[6:]), atol=1e-6)


def _prior_graph(rng, rank_deficient=False):
    """T_cam_base and T_M_target with Gaussian priors of known covariance (GTSAM's [r; t]
    order); with ``rank_deficient`` T_cam_base's prior constrains its translation only."""
    import gtsam

    from factors import keys

    graph, values, covs = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for key in (keys.CAM_BASE, keys.M_TARGET):
        T = gtsam.Pose3(make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3)))
        values.insert(key, T)
        L = rng.normal(size=(6, 6)) * 1e-3
        cov = L @ L.T + 1e-6 * np.eye(6)
        covs.append(cov)
        if rank_deficient and key == keys.CAM_BASE:

            def translation_only(this, v, H, T=T):
                P = v.atPose3(this.keys()[0])
                if H is not None:
                    H[0] = np.hstack([np.zeros((3, 3)), P.rotation().matrix()])
                return P.translation() - T.translation()

            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 1e-3), [key],
                                         translation_only))  # fmt: skip
        else:
            graph.add(gtsam.PriorFactorPose3(key, T, gtsam.noiseModel.Gaussian.Covariance(cov)))
    return graph, values, covs


def test_covariance_without_gtsams_marginals_is_the_inverse_information(monkeypatch):
    """Where GTSAM's Marginals refuses a poorly conditioned system, the covariance comes from
    the dense information: on priors of known covariance (the closed form) it is that
    covariance, in the package's [t; r] order, a further variable (the refined intrinsics)
    after the poses; a pose the rows leave free is a ConvergenceError naming it. (The
    intrinsics' marginal had no dense path: a camera-on-platform draw with refined intrinsics
    stopped on GTSAM's refusal.)"""
    import gtsam

    from factors import keys
    from spherical_calib.calibration import graph as graph_module
    from spherical_calib.exceptions import ConvergenceError

    rng = np.random.default_rng(3)
    graph, values, covs = _prior_graph(rng)
    order = [3, 4, 5, 0, 1, 2]
    want = np.zeros((12, 12))
    for i, c in enumerate(covs):
        want[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] = c[np.ix_(order, order)]
    np.testing.assert_allclose(graph_module.joint_covariance(graph, values, 0), want,
                               rtol=1e-8, atol=1e-14)  # fmt: skip

    def refuse(*args):
        raise RuntimeError("Indeterminant linear system detected while working near variable "
                           "7133701809754865664 (Symbol: c0).")  # fmt: skip

    monkeypatch.setattr(gtsam, "Marginals", refuse)
    np.testing.assert_allclose(graph_module.joint_covariance(graph, values, 0), want,
                               rtol=1e-8, atol=1e-14)  # fmt: skip
    monkeypatch.undo()
    # a further variable (the refined intrinsics) follows the poses, in either path
    L = rng.normal(size=(9, 9))
    C_k = L @ L.T * 1e-2 + 1e-4 * np.eye(9)
    values.insert(keys.INTRINSICS, rng.normal(size=9))
    graph.add(gtsam.PriorFactorVector(keys.INTRINSICS, values.atVector(keys.INTRINSICS),
                                      gtsam.noiseModel.Gaussian.Covariance(C_k)))  # fmt: skip
    want_k = np.zeros((21, 21))
    want_k[:12, :12], want_k[12:, 12:] = want, C_k
    extra = ((keys.INTRINSICS, 9),)
    np.testing.assert_allclose(graph_module.joint_covariance(graph, values, 0, extra), want_k,
                               rtol=1e-8, atol=1e-14)  # fmt: skip
    monkeypatch.setattr(gtsam, "Marginals", refuse)
    np.testing.assert_allclose(graph_module.joint_covariance(graph, values, 0, extra), want_k,
                               rtol=1e-8, atol=1e-14)  # fmt: skip
    monkeypatch.undo()
    free_graph, free_values, _ = _prior_graph(rng, rank_deficient=True)
    with pytest.raises(ConvergenceError, match="indeterminate near T_cam_base"):
        graph_module.joint_covariance(free_graph, free_values, 0)
