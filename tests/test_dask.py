"""The Monte Carlo study runs unchanged on a Dask cluster through joblib's dask backend (issue 5).

A local ``dask.distributed`` cluster with two worker *processes* stands in for a real one: the
draws are pickled, shipped and solved there, and come back identical to a local serial run with
the same seed (every draw is seeded on its own, so where it runs cannot matter).
"""

from __future__ import annotations

import os

import joblib
import numpy as np
import pytest

from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.validation.montecarlo import monte_carlo
from spherical_calib.workflow import default_device

distributed = pytest.importorskip("distributed")


def test_monte_carlo_on_a_dask_cluster_equals_the_local_run():
    device = default_device(0)
    q = workspace_grid(5, 40.0)
    kwargs = dict(n_draws=4, seed=11, methods=("factor-graph", "first-order"))
    local = monte_carlo(device, q, n_jobs=1, **kwargs)
    with (
        distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                 dashboard_address=":0") as cluster,
        distributed.Client(cluster) as client,
    ):  # fmt: skip
        with distributed.get_task_stream(client) as tasks, joblib.parallel_config(backend="dask"):
            remote = monte_carlo(device, q, n_jobs=-1, **kwargs)
        used = {t["worker"] for t in tasks.data}
        pids = client.run(os.getpid)  # worker address -> process id
    assert tasks.data and used <= set(pids), "the draws did not run on the cluster"
    assert os.getpid() not in pids.values()
    for m in local.methods:
        np.testing.assert_array_equal(remote.estimates[m], local.estimates[m])
        np.testing.assert_array_equal(remote.sigmas[m], local.sigmas[m])
        np.testing.assert_array_equal(remote.iterations[m], local.iterations[m])
    np.testing.assert_array_equal(remote.crb, local.crb)
