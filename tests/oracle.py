"""Independent test oracle for SPEC §1 (kinematics), §2.1 (observations.csv) and the bound.

Written from ``/work/shared/SPEC.md`` only, without reading or importing
``spherical_calib.kinematics``, so that it can serve as a reference the package is checked
against. It deliberately uses different, plain methods:

- one 4x4 D-H matrix per joint, multiplied pose by pose (SPEC §1.1);
- the loop closure ``H1 H2 H3 H4 H5 = I`` solved for the six passive variables
  ``(theta2, theta3, theta4, d2, d3, d4)`` by a Newton iteration whose Jacobian is taken by
  central finite differences, started from the SPEC's home assembly mode at ``q = (0, 0)`` on
  the nominal device and continued along the straight path
  ``s -> (s q, s dlambda)``, ``s`` in ``[0, 1]`` (SPEC §1.1, "continuation from home");
- the 6x14 sensitivity by central finite differences of the platform pose (SPEC §1.4);
- rotations <-> rotation vectors / quaternions via ``scipy.spatial.transform.Rotation``;
- its own ``observations.csv`` writer (SPEC §2.1);
- the Cramér–Rao bound of a pose-level calibration (:func:`crb_covariance`): the Fisher
  information of the SPEC §2.1 Gaussian model from central-difference Jacobians of its own
  observation model, over the 26 unknowns in the package's covariance order — the 14 errors,
  then the T_cam_base and T_M_target tangents ``[dt; dr]`` in the body frame,
  ``R = R_hat Exp(dr)``, ``t = t_hat + R_hat dt`` (:data:`POSE_TANGENT_CONVENTION`).

Only the package's built-in default nominal device is modelled: every nominal alpha is
90 degrees, every nominal a, d and theta offset is 0.

Units: radians and metres throughout. Scalar loops over poses; speed is not the point.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ERROR_NAMES: tuple[str, ...] = (
    "dtheta1",
    "dd1",
    "dalpha1",
    "da1",
    "dalpha2",
    "da2",
    "dalpha3",
    "da3",
    "dalpha4",
    "da4",
    "dtheta5",
    "dd5",
    "dalpha5",
    "da5",
)
"""The 14 error parameter names in SPEC §1.2 order."""

NOMINAL_ALPHA = math.pi / 2
"""Nominal twist of every joint (rad), SPEC §1.1."""

HOME_PASSIVE = np.array([-math.pi / 2, math.pi / 2, -math.pi / 2, 0.0, 0.0, 0.0])
"""Home passive solution (theta2, theta3, theta4, d2, d3, d4) at q = (0, 0), nominal device."""

PASSIVE_NAMES: tuple[str, ...] = ("theta2", "theta3", "theta4", "d2", "d3", "d4")
"""Keys of the dict returned by :func:`solve_passive`."""

CONTINUATION_STEP = math.radians(10.0)
"""Largest joint increment (rad) of one continuation step."""

NEWTON_TOL = 1e-14
"""Loop residual norm (m, rad) below which Newton stops (after one extra polishing step)."""

FD_STEP = 1e-6
"""Default central-difference step of :func:`sensitivity_fd` (rad for angles, m for lengths).

Chosen from the error budget: the loop is solved to ~1e-15, so rounding contributes
~1e-15 / h ~ 1e-9 and truncation ~h^2 ~ 1e-12; steps from 1e-4 to 1e-6 agree to ~1e-8
(checked in ``test_oracle_self.py``).
"""


def errors_as_vector(
    errors: Sequence[float] | Mapping[str, float] | np.ndarray | None,
) -> np.ndarray:
    """Returns the 14 error parameters as a vector in SPEC §1.2 order.

    Args:
        errors: ``None`` (all zero), a length-14 sequence in SPEC order, or a mapping holding
            exactly the 14 names of SPEC §1.2.

    Returns:
        Shape (14,) float64 array (rad and m).

    Raises:
        ValueError: On a wrong length or wrong set of names.
    """
    if errors is None:
        return np.zeros(14)
    if isinstance(errors, Mapping):
        if set(errors) != set(ERROR_NAMES):
            raise ValueError(f"errors mapping must hold exactly {ERROR_NAMES}")
        return np.array([float(errors[name]) for name in ERROR_NAMES])
    vec = np.asarray(errors, dtype=float).reshape(-1)
    if vec.shape != (14,):
        raise ValueError(f"errors must have 14 entries, got shape {np.shape(errors)}")
    return vec


def errors_as_mapping(errors: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Returns a 14-vector in SPEC order as a ``{name: value}`` dict."""
    vec = errors_as_vector(errors)
    return {name: float(value) for name, value in zip(ERROR_NAMES, vec, strict=True)}


def dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard D-H transform ``H = Rz(theta) Tz(d) Tx(a) Rx(alpha)`` (SPEC §1.1).

    Args:
        theta: Rotation about z_{i-1} (rad).
        d: Translation along z_{i-1} (m).
        a: Translation along x_i (m).
        alpha: Rotation about x_i (rad).

    Returns:
        Shape (4, 4): the pose of D-H frame i in frame i-1.
    """
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    rz = np.array([[ct, -st, 0.0, 0.0], [st, ct, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]])
    tz = np.eye(4)
    tz[2, 3] = d
    tx = np.eye(4)
    tx[0, 3] = a
    rx = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, ca, -sa, 0.0], [0.0, sa, ca, 0.0], [0, 0, 0, 1.0]])
    return rz @ tz @ tx @ rx


def joint_transforms(
    q: Sequence[float], errors: np.ndarray, passive: np.ndarray
) -> list[np.ndarray]:
    """The five D-H transforms H_1..H_5 of the default device (SPEC §1.1, §1.2).

    Args:
        q: (q1, q5), actuated joint readings (rad).
        errors: Shape (14,), error parameters in SPEC order.
        passive: Shape (6,), (theta2, theta3, theta4, d2, d3, d4) (rad, m).

    Returns:
        ``[H1, H2, H3, H4, H5]``, each shape (4, 4).
    """
    e = errors_as_vector(errors)
    (dth1, dd1, dal1, da1, dal2, da2, dal3, da3, dal4, da4, dth5, dd5, dal5, da5) = e
    th2, th3, th4, d2, d3, d4 = passive
    return [
        dh(q[0] + dth1, dd1, da1, NOMINAL_ALPHA + dal1),
        dh(th2, d2, da2, NOMINAL_ALPHA + dal2),
        dh(th3, d3, da3, NOMINAL_ALPHA + dal3),
        dh(th4, d4, da4, NOMINAL_ALPHA + dal4),
        dh(q[1] + dth5, dd5, da5, NOMINAL_ALPHA + dal5),
    ]


def loop_product(q: Sequence[float], errors: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """``H1 H2 H3 H4 H5``, shape (4, 4); the identity when the loop is closed."""
    out = np.eye(4)
    for h in joint_transforms(q, errors, passive):
        out = out @ h
    return out


def rotvec_from_matrix(rot: np.ndarray) -> np.ndarray:
    """SO(3) log: rotation vector (rad) of a (3, 3) rotation matrix, shape (3,)."""
    return Rotation.from_matrix(rot).as_rotvec()


def matrix_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """SO(3) Exp: (3, 3) rotation matrix of a rotation vector (rad)."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix()


def loop_residual(q: Sequence[float], errors: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """Loop-closure residual [p, log(R)] of ``H1..H5`` (m, rad), shape (6,); zero when closed."""
    prod = loop_product(q, errors, passive)
    return np.concatenate([prod[:3, 3], rotvec_from_matrix(prod[:3, :3])])


def _closure_error(q: np.ndarray, errors: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """Cheap loop residual [p, vee(R - R^T) / 2], shape (6,), used inside Newton.

    Near R = I it equals log(R) to first order and vanishes only at R = I, so Newton
    converges to the same root as with :func:`loop_residual`, without the cost of a log.
    """
    prod = loop_product(q, errors, passive)
    rot = prod[:3, :3]
    skew = 0.5 * np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return np.concatenate([prod[:3, 3], skew])


def _newton(q: np.ndarray, errors: np.ndarray, x0: np.ndarray, max_iter: int = 30) -> np.ndarray:
    """Newton on the loop residual from ``x0``, Jacobian by central differences (step 1e-7)."""
    x = np.array(x0, dtype=float)
    step = 1e-7
    polished = False
    for _ in range(max_iter):
        r = _closure_error(q, errors, x)
        converged = np.linalg.norm(r) < NEWTON_TOL
        if converged and polished:
            return x
        jac = np.empty((6, 6))
        for k in range(6):
            dx = np.zeros(6)
            dx[k] = step
            jac[:, k] = (_closure_error(q, errors, x + dx) - _closure_error(q, errors, x - dx)) / (
                2 * step
            )
        x = x - np.linalg.solve(jac, r)
        polished = converged
    r = loop_residual(q, errors, x)
    if np.linalg.norm(r) > 1e-12:
        raise RuntimeError(
            f"loop closure did not converge at q={q}: |residual|={np.linalg.norm(r)}"
        )
    return x


def solve_passive_vector(
    q: Sequence[float],
    errors: Sequence[float] | Mapping[str, float] | None = None,
    max_step: float = CONTINUATION_STEP,
) -> np.ndarray:
    """Passive joint variables by continuation from home (SPEC §1.1 assembly mode).

    Starts from :data:`HOME_PASSIVE` (q = 0, nominal device) and walks the straight path
    ``s -> (s q, s errors)`` in equal steps of at most ``max_step`` in either joint, solving the
    loop by Newton at each step from the previous solution.

    Args:
        q: (q1, q5), actuated joint readings (rad).
        errors: 14 error parameters (vector in SPEC order or mapping), ``None`` for zero.
        max_step: Largest joint increment of one continuation step (rad).

    Returns:
        Shape (6,): (theta2, theta3, theta4, d2, d3, d4) (rad, m).
    """
    q = np.asarray(q, dtype=float).reshape(2)
    e = errors_as_vector(errors)
    n_steps = max(1, math.ceil(float(np.max(np.abs(q))) / max_step))
    x = HOME_PASSIVE.copy()
    for s in np.linspace(0.0, 1.0, n_steps + 1)[1:]:
        x = _newton(s * q, s * e, x)
    return x


def solve_passive(
    q: Sequence[float], errors: Sequence[float] | Mapping[str, float] | None = None
) -> dict[str, float]:
    """Passive joint variables of the default device, as a dict.

    Args:
        q: (q1, q5), actuated joint readings (rad).
        errors: 14 error parameters (vector in SPEC order or mapping), ``None`` for zero.

    Returns:
        ``{"theta2", "theta3", "theta4": rad, "d2", "d3", "d4": m}`` closing
        ``H1 H2 H3 H4 H5 = I`` on the home branch.
    """
    x = solve_passive_vector(q, errors)
    return {name: float(v) for name, v in zip(PASSIVE_NAMES, x, strict=True)}


def _pose_from_passive(q: Sequence[float], errors: np.ndarray, passive: np.ndarray) -> np.ndarray:
    h = joint_transforms(q, errors, passive)
    return h[0] @ h[1]


def platform_pose(
    q: Sequence[float], errors: Sequence[float] | Mapping[str, float] | None = None
) -> np.ndarray:
    """Platform pose ``T_0_M = H1 H2`` of one configuration (SPEC §1.3).

    Args:
        q: (q1, q5), actuated joint readings (rad), shape (2,).
        errors: 14 error parameters (vector in SPEC order or mapping), ``None`` for zero.

    Returns:
        Shape (4, 4): pose of the platform frame {M} (D-H frame 2) in the base frame {0} (m).
    """
    e = errors_as_vector(errors)
    return _pose_from_passive(q, e, solve_passive_vector(q, e))


def pose_difference(t_new: np.ndarray, t_ref: np.ndarray) -> np.ndarray:
    """SPEC §1.4 pose error ``[p_new - p_ref, log(R_new R_ref^T)]`` in the base frame, (6,)."""
    dp = t_new[:3, 3] - t_ref[:3, 3]
    dphi = rotvec_from_matrix(t_new[:3, :3] @ t_ref[:3, :3].T)
    return np.concatenate([dp, dphi])


def sensitivity_fd(
    q: Sequence[float],
    errors: Sequence[float] | Mapping[str, float] | None = None,
    step: float = FD_STEP,
) -> np.ndarray:
    """The 6x14 first-order error model J (SPEC §1.4) by central finite differences.

    Column k is ``(de(+h e_k) - de(-h e_k)) / (2 h)`` where ``de`` is :func:`pose_difference`
    of the perturbed platform pose against the unperturbed one. The perturbed loop is solved by
    Newton warm-started from the unperturbed passive solution (the same branch, the
    perturbation being tiny).

    Args:
        q: (q1, q5), actuated joint readings (rad).
        errors: Error parameters at which J is evaluated (lambda = nominal + errors).
        step: Difference step h (rad for angles, m for lengths).

    Returns:
        Shape (6, 14): rows [dx, dy, dz (m), dphi_x, dphi_y, dphi_z (rad)] in the base frame,
        columns in SPEC §1.2 order.
    """
    q = np.asarray(q, dtype=float).reshape(2)
    e = errors_as_vector(errors)
    x0 = solve_passive_vector(q, e)
    t0 = _pose_from_passive(q, e, x0)
    jac = np.empty((6, 14))
    for k in range(14):
        de = np.zeros(14)
        de[k] = step
        plus = _pose_from_passive(q, e + de, _newton(q, e + de, x0))
        minus = _pose_from_passive(q, e - de, _newton(q, e - de, x0))
        jac[:, k] = (pose_difference(plus, t0) - pose_difference(minus, t0)) / (2 * step)
    return jac


def observe(
    q: Sequence[float],
    errors: Sequence[float] | Mapping[str, float] | None,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
) -> np.ndarray:
    """Noise-free observation ``T_C_T = T_C_0 . T_0_M(q; dlambda) . T_M_T`` (SPEC §1.3).

    Args:
        q: (q1, q5), actuated joint readings (rad).
        errors: 14 error parameters (vector in SPEC order or mapping), ``None`` for zero.
        T_cam_base: Shape (4, 4), pose of the base {0} in the camera {C} (m).
        T_M_target: Shape (4, 4), pose of the target {T} in the platform {M} (m).

    Returns:
        Shape (4, 4): T_cam_target, pose of the target in the camera frame (m).
    """
    return T_cam_base @ platform_pose(q, errors) @ T_M_target


def quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    """Unit Hamilton quaternion (w, x, y, z), w >= 0, of a (3, 3) rotation matrix."""
    quat = Rotation.from_matrix(rot).as_quat(scalar_first=True)
    return -quat if quat[0] < 0 else quat


def matrix_from_quaternion_wxyz(quat: Sequence[float]) -> np.ndarray:
    """(3, 3) rotation matrix of a Hamilton quaternion (w, x, y, z)."""
    return Rotation.from_quat(np.asarray(quat, dtype=float), scalar_first=True).as_matrix()


OBSERVATION_COLUMNS: tuple[str, ...] = (
    "q1",
    "q5",
    "tx",
    "ty",
    "tz",
    "qw",
    "qx",
    "qy",
    "qz",
    "sigma_t",
    "sigma_r",
)
"""Header written by :func:`simulate_observations_csv` (SPEC §2.1, optional sigmas present)."""


@dataclass(frozen=True)
class SimulatedTruth:
    """Noise-free truth behind a simulated ``observations.csv``.

    Attributes:
        q: Shape (N, 2), joint readings (q1, q5) (rad).
        errors: Shape (14,), error parameters in SPEC order (rad, m).
        T_cam_base: Shape (4, 4), base {0} in camera {C} (m).
        T_M_target: Shape (4, 4), target {T} in platform {M} (m).
        T_base_M: Shape (N, 4, 4), platform poses T_0_M (m).
        T_cam_target: Shape (N, 4, 4), noise-free observations (m).
        T_cam_target_measured: Shape (N, 4, 4), the noisy poses written to the file (m).
        sigma_t: Shape (N,), per-row translation noise standard deviation (m).
        sigma_r: Shape (N,), per-row rotation noise standard deviation (rad).
    """

    q: np.ndarray
    errors: np.ndarray
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    T_base_M: np.ndarray
    T_cam_target: np.ndarray
    T_cam_target_measured: np.ndarray
    sigma_t: np.ndarray
    sigma_r: np.ndarray


def simulate_observations_csv(
    path: str | Path,
    q: np.ndarray,
    errors: Sequence[float] | Mapping[str, float] | None,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    sigma_t: float | np.ndarray,
    sigma_r: float | np.ndarray,
    rng: np.random.Generator,
) -> SimulatedTruth:
    """Writes a simulated ``observations.csv`` (SPEC §2.1) and returns its noise-free truth.

    Row k holds ``q1, q5`` and the measured T_C_T with ``t_meas = t + n_t``,
    ``n_t ~ N(0, sigma_t[k]^2 I)`` and ``R_meas = Exp(n_r) R``, ``n_r ~ N(0, sigma_r[k]^2 I)``,
    plus the per-row ``sigma_t, sigma_r`` columns. Noise is drawn row by row, ``n_t`` then
    ``n_r``, each as ``sigma * rng.standard_normal(3)``. Numbers are written with 17
    significant digits (exact float64 round trip); the quaternion has ``qw >= 0``.

    Args:
        path: Output file.
        q: Shape (N, 2), joint readings (q1, q5) (rad).
        errors: True error parameters (vector in SPEC order or mapping), ``None`` for zero.
        T_cam_base: Shape (4, 4), base {0} in camera {C} (m).
        T_M_target: Shape (4, 4), target {T} in platform {M} (m).
        sigma_t: Scalar or shape (N,), translation noise standard deviation (m).
        sigma_r: Scalar or shape (N,), rotation noise standard deviation (rad).
        rng: Source of the noise.

    Returns:
        The :class:`SimulatedTruth`.
    """
    q = np.asarray(q, dtype=float).reshape(-1, 2)
    n = q.shape[0]
    e = errors_as_vector(errors)
    sig_t = np.broadcast_to(np.asarray(sigma_t, dtype=float), (n,)).copy()
    sig_r = np.broadcast_to(np.asarray(sigma_r, dtype=float), (n,)).copy()
    t_base_m = np.empty((n, 4, 4))
    true = np.empty((n, 4, 4))
    meas = np.empty((n, 4, 4))
    rows = []
    for k in range(n):
        t_base_m[k] = platform_pose(q[k], e)
        true[k] = T_cam_base @ t_base_m[k] @ T_M_target
        n_t = sig_t[k] * rng.standard_normal(3)
        n_r = sig_r[k] * rng.standard_normal(3)
        meas[k] = np.eye(4)
        meas[k, :3, 3] = true[k, :3, 3] + n_t
        meas[k, :3, :3] = matrix_from_rotvec(n_r) @ true[k, :3, :3]
        quat = quaternion_wxyz(meas[k, :3, :3])
        values = [*q[k], *meas[k, :3, 3], *quat, sig_t[k], sig_r[k]]
        rows.append([f"{float(v):.17g}" for v in values])
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(OBSERVATION_COLUMNS)
        writer.writerows(rows)
    return SimulatedTruth(
        q=q,
        errors=e,
        T_cam_base=np.array(T_cam_base, dtype=float),
        T_M_target=np.array(T_M_target, dtype=float),
        T_base_M=t_base_m,
        T_cam_target=true,
        T_cam_target_measured=meas,
        sigma_t=sig_t,
        sigma_r=sig_r,
    )


def random_pose(rng: np.random.Generator, translation_scale: float = 0.1) -> np.ndarray:
    """A random rigid transform (4, 4): uniform rotation, translation ~ N(0, scale^2 I) (m)."""
    out = np.eye(4)
    out[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    out[:3, 3] = translation_scale * rng.standard_normal(3)
    return out


def random_errors(
    rng: np.random.Generator, max_length: float = 1e-3, max_angle: float = math.radians(1.0)
) -> np.ndarray:
    """Random error parameters (14,), lengths uniform in +-max_length (m), angles +-max_angle."""
    is_length = np.array(
        [name.startswith(("dd", "da")) and "alpha" not in name for name in ERROR_NAMES]
    )
    bound = np.where(is_length, max_length, max_angle)
    return rng.uniform(-1.0, 1.0, 14) * bound


# --- Cramér–Rao bound of the pose-level calibration --------------------------------------------

POSE_TANGENT_CONVENTION = (
    "body-frame tangent [dt; dr] of a pose (R_hat, t_hat): R = R_hat Exp(dr), t = t_hat + R_hat dt"
)
"""The package's pose-tangent convention, which :func:`crb_covariance` uses for its poses.

The package's ``result.covariance`` (and result.json's ``covariance``) is over the 14 errors,
then the 6-vector tangents of T_cam_base and of T_M_target, each ``[dt; dr]`` in this chart.
"""

UNKNOWN_NAMES: tuple[str, ...] = (
    *ERROR_NAMES,
    *(f"T_cam_base.{c}" for c in ("tx", "ty", "tz", "rx", "ry", "rz")),
    *(f"T_M_target.{c}" for c in ("tx", "ty", "tz", "rx", "ry", "rz")),
)
"""Order of the 26 unknowns of :func:`crb_covariance`: 14 errors, T_cam_base, T_M_target."""

POSE_FD_STEP = 1e-6
"""Central-difference step (m, rad) of the pose-tangent columns of :func:`observation_jacobian`."""


def perturb_pose_body(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The pose ``(R Exp(dr), t + R dt)`` for ``xi = [dt; dr]`` (see POSE_TANGENT_CONVENTION).

    Args:
        T: Shape (4, 4), the pose (R, t).
        xi: Shape (6,), [dt (m); dr (rad)], both in the pose's own (body) frame.

    Returns:
        Shape (4, 4).
    """
    xi = np.asarray(xi, dtype=float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ matrix_from_rotvec(xi[3:])
    out[:3, 3] = T[:3, 3] + T[:3, :3] @ xi[:3]
    return out


def pose_tangent_between(T_hat: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The body tangent ``xi = [dt; dr]`` with ``T = perturb_pose_body(T_hat, xi)``, shape (6,).

    ``dt = R_hat^T (t - t_hat)`` and ``dr = Log(R_hat^T R)``: the error of an estimate T_hat
    against the truth T in the package's covariance chart.
    """
    dt = T_hat[:3, :3].T @ (T[:3, 3] - T_hat[:3, 3])
    dr = rotvec_from_matrix(T_hat[:3, :3].T @ T[:3, :3])
    return np.concatenate([dt, dr])


def measurement_difference(T_pred: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """``[t_pred - t_meas; Log(R_pred R_meas^T)]`` (m, rad) in the camera frame, shape (6,).

    For the SPEC §2.1 noise model (``t_meas = t + n_t``, ``R_meas = Exp(n_r) R``) this is
    ``-[n_t; n_r]`` at the truth, so whitening it by (sigma_t, sigma_r) gives unit noise.
    """
    return np.concatenate(
        [T_pred[:3, 3] - T_meas[:3, 3], rotvec_from_matrix(T_pred[:3, :3] @ T_meas[:3, :3].T)]
    )


def observation_derivative(
    q: Sequence[float],
    errors: Sequence[float] | Mapping[str, float] | None,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    function,
    step: float = FD_STEP,
    pose_step: float = POSE_FD_STEP,
) -> np.ndarray:
    """Central differences of ``function(T_C_T)`` with respect to the 26 unknowns.

    ``T_C_T = T_C_0 . T_0_M(q; errors) . T_M_T`` (:func:`observe`); the columns are the 14 errors
    (step ``step``), then T_cam_base and T_M_target perturbed in their body tangents ``[dt; dr]``
    (:func:`perturb_pose_body`, step ``pose_step``). The loops of the perturbed errors are
    solved by a chord iteration (Newton with the Jacobian frozen at the unperturbed passive
    solution), which stays on the branch of :func:`solve_passive_vector`.

    Args:
        q: (q1, q5), actuated joint readings (rad).
        errors: Error parameters at which the derivative is taken.
        T_cam_base: Shape (4, 4), T_C_0. T_M_target: shape (4, 4), T_M_T.
        function: Maps a (4, 4) T_C_T to a 1-D array (M,), e.g. a residual.
        step: Difference step of the error columns (rad, m).
        pose_step: Difference step of the pose columns (m, rad).

    Returns:
        Shape (M, 26), columns in :data:`UNKNOWN_NAMES` order.
    """
    q = np.asarray(q, dtype=float).reshape(2)
    e = errors_as_vector(errors)
    x0 = solve_passive_vector(q, e)
    t_base_m = _pose_from_passive(q, e, x0)
    closure_jac = _closure_jacobian(q, e, x0)
    columns = []
    for k in range(14):
        de = np.zeros(14)
        de[k] = step
        values = []
        for sign in (1.0, -1.0):
            e_k = e + sign * de
            x_k = _chord(q, e_k, x0, closure_jac)
            values.append(function(T_cam_base @ _pose_from_passive(q, e_k, x_k) @ T_M_target))
        columns.append((values[0] - values[1]) / (2 * step))
    for which in ("cam_base", "M_target"):
        for j in range(6):
            xi = np.zeros(6)
            xi[j] = pose_step
            values = []
            for d in (xi, -xi):
                if which == "cam_base":
                    t_ct = perturb_pose_body(T_cam_base, d) @ t_base_m @ T_M_target
                else:
                    t_ct = T_cam_base @ t_base_m @ perturb_pose_body(T_M_target, d)
                values.append(function(t_ct))
            columns.append((values[0] - values[1]) / (2 * pose_step))
    return np.stack(columns, axis=-1)


def observation_jacobian(
    q: Sequence[float],
    errors: Sequence[float] | Mapping[str, float] | None,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    step: float = FD_STEP,
    pose_step: float = POSE_FD_STEP,
    T_meas: np.ndarray | None = None,
) -> np.ndarray:
    """Derivative of :func:`measurement_difference` of one observation, shape (6, 26).

    Rows are ``[t_pred - t_meas; Log(R_pred R_meas^T)]`` (camera frame); with ``T_meas``
    omitted the measurement is the unperturbed prediction itself, so the rows are the spatial
    change ``[t - t0; Log(R R0^T)]`` of the observed pose. Columns as in
    :func:`observation_derivative` (:data:`UNKNOWN_NAMES` order).

    Args:
        q, errors, T_cam_base, T_M_target, step, pose_step: As :func:`observation_derivative`.
        T_meas: Shape (4, 4), a measured T_C_T; default the prediction at the given point.
    """
    if T_meas is None:
        T_meas = observe(q, errors, T_cam_base, T_M_target)
    return observation_derivative(
        q, errors, T_cam_base, T_M_target, lambda t: measurement_difference(t, T_meas), step,
        pose_step,
    )  # fmt: skip


def _closure_jacobian(q: np.ndarray, errors: np.ndarray, x: np.ndarray) -> np.ndarray:
    """d(closure error)/d(passive) at x by central differences (step 1e-7), shape (6, 6)."""
    step = 1e-7
    jac = np.empty((6, 6))
    for k in range(6):
        dx = np.zeros(6)
        dx[k] = step
        jac[:, k] = (_closure_error(q, errors, x + dx) - _closure_error(q, errors, x - dx)) / (
            2 * step
        )
    return jac


def _chord(
    q: np.ndarray, errors: np.ndarray, x0: np.ndarray, jac: np.ndarray, max_iter: int = 20
) -> np.ndarray:
    """Chord iteration (Newton with the Jacobian frozen at x0) for a loop near x0.

    Used for the tiny error perturbations of :func:`observation_jacobian`: from a solution of a
    loop that differs by ~1e-6, each step shrinks the residual by about that factor.
    """
    x = np.array(x0, dtype=float)
    for _ in range(max_iter):
        r = _closure_error(q, errors, x)
        if np.linalg.norm(r) < NEWTON_TOL:
            return x
        x = x - np.linalg.solve(jac, r)
    raise RuntimeError(f"chord iteration did not converge at q={q}: |residual|={np.linalg.norm(r)}")


def fisher_information(
    q: np.ndarray,
    errors: Sequence[float] | Mapping[str, float] | None,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    sigma_t: float | np.ndarray,
    sigma_r: float | np.ndarray,
) -> np.ndarray:
    """Fisher information of N pose observations about the 26 unknowns, shape (26, 26).

    ``sum_k A_k^T W_k A_k`` with ``A_k`` from :func:`observation_jacobian` and
    ``W_k = diag(1/sigma_t[k]^2 (x3), 1/sigma_r[k]^2 (x3))``: the exact information of the
    Gaussian model of SPEC §2.1 linearised at the given point.

    Args:
        q: Shape (N, 2), joint readings (rad).
        errors: Error parameters (rad, m), usually the truth.
        T_cam_base, T_M_target: Shape (4, 4) each, usually the truth.
        sigma_t: Scalar or shape (N,), translation noise std (m).
        sigma_r: Scalar or shape (N,), rotation noise std (rad).
    """
    q = np.asarray(q, dtype=float).reshape(-1, 2)
    n = q.shape[0]
    sig_t = np.broadcast_to(np.asarray(sigma_t, dtype=float), (n,))
    sig_r = np.broadcast_to(np.asarray(sigma_r, dtype=float), (n,))
    info = np.zeros((26, 26))
    for k in range(n):
        a = observation_jacobian(q[k], errors, T_cam_base, T_M_target)
        w = np.concatenate([np.full(3, sig_t[k] ** -2), np.full(3, sig_r[k] ** -2)])
        info += a.T @ (w[:, None] * a)
    return info


def crb_covariance(
    q: np.ndarray,
    errors: Sequence[float] | Mapping[str, float] | None,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    sigma_t: float | np.ndarray,
    sigma_r: float | np.ndarray,
    free: Sequence[bool] | np.ndarray | None = None,
) -> np.ndarray:
    """Cramér–Rao bound on the 26 unknowns (SPEC §1.3) from pose observations, shape (26, 26).

    The inverse of :func:`fisher_information`, in :data:`UNKNOWN_NAMES` order: the 14 errors
    (rad, m), then the body tangents ``[dt; dr]`` of T_cam_base and of T_M_target (m, rad; see
    :data:`POSE_TANGENT_CONVENTION`). Unknowns not in ``free`` are held known: their rows and
    columns are zero and the rest is the inverse of the free block.

    Args:
        q, errors, T_cam_base, T_M_target, sigma_t, sigma_r: As :func:`fisher_information`.
        free: Shape (26,) booleans, True where estimated; default all.

    Returns:
        Shape (26, 26), symmetric.
    """
    info = fisher_information(q, errors, T_cam_base, T_M_target, sigma_t, sigma_r)
    mask = np.ones(26, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    # Scale to unit diagonal before inverting: lengths (m) and angles (rad) differ by 1e3.
    sub = info[np.ix_(mask, mask)]
    d = 1.0 / np.sqrt(np.diag(sub))
    inv = d[:, None] * np.linalg.inv(d[:, None] * sub * d[None, :]) * d[None, :]
    out = np.zeros((26, 26))
    out[np.ix_(mask, mask)] = 0.5 * (inv + inv.T)
    return out
