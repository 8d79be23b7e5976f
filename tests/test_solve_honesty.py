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
