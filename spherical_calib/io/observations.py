"""Pose observations: the ``observations.csv`` format of SPEC §2.1.

    q1,q5,tx,ty,tz,qw,qx,qy,qz[,sigma_t,sigma_r][,image][,cov_00,...,cov_55][,extra...]

For another mechanism (SPEC §5) the joint columns are that mechanism's (``q1..qn`` for a
serial chain, ``bx,by,bz,bqw,bqx,bqy,bqz`` for known platform poses); the rest is the same.
The :class:`~spherical_calib.measurements.Observations` type itself lives below calibration.

The optional full pose covariance is stored in 21 extra columns ``cov_ij`` (i <= j, upper
triangle, row-major) over the perturbation vector [tx, ty, tz, rx, ry, rz] with the SPEC's noise
convention: ``t_meas = t + n_t`` and ``R_meas = Exp(n_r) R``, both in the camera frame {C}.
Units m^2, m*rad, rad^2. Extra columns are kept verbatim.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.csvtable import read_csv_table
from spherical_calib.kinematics.lie import make_pose, matrix_to_quat, quat_to_matrix
from spherical_calib.measurements import FIVE_BAR_JOINTS, Observations
from spherical_calib.outputs import write_text_atomic

POSE_COLUMNS = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
REQUIRED_COLUMNS = FIVE_BAR_JOINTS + POSE_COLUMNS
SIGMA_COLUMNS = ("sigma_t", "sigma_r")
COV_INDEX = tuple((i, j) for i in range(6) for j in range(i, 6))
COV_COLUMNS = tuple(f"cov_{i}{j}" for i, j in COV_INDEX)
QUATERNION_TOLERANCE = 1e-6


def read_observations(
    path: str | os.PathLike, joint_names: Sequence[str] = FIVE_BAR_JOINTS
) -> Observations:
    """Read and validate an ``observations.csv`` (SPEC §2.1).

    Args:
        path: The file.
        joint_names: The mechanism's joint columns (default the five-bar's ``q1, q5``).

    Raises:
        InputError: a missing or unreadable file, a wrong header, an empty file, a short row, a
            non-number, NaN/inf, a non-unit quaternion, or a non-positive sigma, naming the
            file, the 1-based data row and the column.
    """
    joint_names = tuple(joint_names)
    required = joint_names + POSE_COLUMNS
    table = read_csv_table(path, required, ",".join(required), "observations")
    path, header, data = table.path, table.header, table.rows
    col = {name: i for i, name in enumerate(header)}
    has_cov = all(c in col for c in COV_COLUMNS)
    if not has_cov and any(c in col for c in COV_COLUMNS):
        missing = [c for c in COV_COLUMNS if c not in col]
        raise InputError(
            f"header has only some of the 21 pose covariance columns cov_ij; missing "
            f"{', '.join(missing)} (give all 21 or none)",
            path,
        )
    sigma_cols = [c for c in SIGMA_COLUMNS if c in col]
    numeric = list(required) + sigma_cols + (list(COV_COLUMNS) if has_cov else [])
    n = len(data)
    values = dict(zip(numeric, table.floats(numeric, allow_empty=SIGMA_COLUMNS).T, strict=True))
    for c in sigma_cols:
        bad = np.flatnonzero(values[c] <= 0)
        if bad.size:
            r = int(bad[0])
            raise InputError(f"column {c!r} must be positive, got {values[c][r]}", path, r + 1)
    quat = np.stack([values[c] for c in ("qw", "qx", "qy", "qz")], -1)
    norm = np.linalg.norm(quat, axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_TOLERANCE)
    if bad.size:
        r = int(bad[0]) + 1
        raise InputError(
            f"quaternion (qw,qx,qy,qz) is not unit length (norm {norm[r - 1]:.9g})", path, r
        )
    quat /= norm[:, None]
    t = np.stack([values[c] for c in ("tx", "ty", "tz")], -1)
    covariance = None
    if has_cov:
        covariance = np.empty((n, 6, 6))
        for (i, j), c in zip(COV_INDEX, COV_COLUMNS, strict=True):
            covariance[:, i, j] = covariance[:, j, i] = values[c]
        eig = np.linalg.eigvalsh(covariance)
        bad = np.flatnonzero(eig[:, 0] <= 0)
        if bad.size:
            raise InputError(
                "pose covariance (cov_ij) is not positive definite", path, int(bad[0]) + 1
            )
    known = (
        set(required) | set(SIGMA_COLUMNS) | {"image"} | (set(COV_COLUMNS) if has_cov else set())
    )
    extra = {h: tuple(cells[col[h]] for cells in data) for h in header if h not in known}
    nan = np.full(n, math.nan)
    return Observations(
        joints=np.stack([values[c] for c in joint_names], -1),
        T_cam_target=make_pose(quat_to_matrix(quat), t),
        sigma_t=values.get("sigma_t", nan),
        sigma_r=values.get("sigma_r", nan.copy()),
        covariance=covariance,
        image=tuple(cells[col["image"]] for cells in data) if "image" in col else None,
        extra=extra,
        source=path,
        joint_names=joint_names,
    )


def write_observations(obs: Observations, path: str | os.PathLike) -> None:
    """Write observations as SPEC §2.1 CSV (atomically: no partial file on failure)."""
    write_text_atomic(path, format_observations(obs), "the observations")


def format_observations(obs: Observations) -> str:
    """The SPEC §2.1 CSV text of observations (full float precision)."""
    header = list(obs.joint_names) + list(POSE_COLUMNS)
    has_sigma = bool(np.any(np.isfinite(obs.sigma_t)) or np.any(np.isfinite(obs.sigma_r)))
    if has_sigma:
        header += list(SIGMA_COLUMNS)
    if obs.image is not None:
        header.append("image")
    if obs.covariance is not None:
        header += list(COV_COLUMNS)
    header += list(obs.extra)
    quat = matrix_to_quat(obs.T_cam_target[:, :3, :3])
    t = obs.T_cam_target[:, :3, 3]

    def fmt(v: float) -> str:
        return "" if not math.isfinite(v) else repr(float(v))

    f = io.StringIO(newline="")
    w = csv.writer(f)
    w.writerow(header)
    for k in range(len(obs)):
        row = [*map(fmt, obs.joints[k]), *map(fmt, t[k]), *map(fmt, quat[k])]
        if has_sigma:
            row += [fmt(obs.sigma_t[k]), fmt(obs.sigma_r[k])]
        if obs.image is not None:
            row.append(obs.image[k])
        if obs.covariance is not None:
            row += [fmt(obs.covariance[k, i, j]) for i, j in COV_INDEX]
        row += [obs.extra[h][k] for h in obs.extra]
        w.writerow(row)
    return f.getvalue()
