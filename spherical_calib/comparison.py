"""Has my device changed? Two or more calibrations of one device, judged against their uncertainty.

``spherical-calib compare A.json B.json [C.json ...]`` (SPEC §7) reads calibration results of
the same device and says whether they agree within the uncertainty each one states. This module
holds the statistics; it takes :class:`~spherical_calib.io.result_json.CalibratedModel` objects
(arrays, already validated) and returns frozen result objects (:class:`Comparison`,
:class:`Series`) with ``to_json_dict()`` and ``table()``. :func:`compare_files` is the entry
point that takes paths; the report is :mod:`spherical_calib.report.compare`.

**The differences.** For results A and B of one mechanism (same kind, same parameter names,
same nominal description: otherwise :class:`~spherical_calib.exceptions.InputError`, naming the
difference):

- the parameters estimated in both, ``d_p = lambda_B - lambda_A`` (rad, m). A parameter held in
  either result is left out (its "difference" would compare an estimate with a convention) and
  listed under ``not_compared``;
- the two poses on the manifold, ``d_X = [t; Log R]`` of ``D = X_A^-1 X_B`` for X = T_cam_base
  and for T_M_target: B's pose seen from A's, in A's body frame, translation first.

Why the pose difference is this one: result.json's covariance is over the body-frame tangent
``T = T_hat · P(delta)`` with ``P(delta) = (Exp(dr), dt)``, i.e. R = R_hat Exp(dr),
t = t_hat + R_hat dt (docs/conventions.md), so that the truth is ``T_hat_A P(delta_A)`` and
``T_hat_B P(delta_B)``. When both results see the same true pose,
``D = P(delta_A) P(delta_B)^-1`` and, to first order, ``[t_D; Log R_D] = delta_A - delta_B``;
the parameter difference is ``delta_A - delta_B`` too (truth = estimate + delta). The two
calibrations use independent data, so the difference vector over (parameters, T_cam_base,
T_M_target) has the covariance ``S = Sigma_A + Sigma_B``, cross terms included.

**The tests.** Each is ``chi2 = d^T S^+ d`` over a block, with ``dof`` its numerical rank, the
p-value ``P(chi2_dof > chi2)`` (exact, :func:`spherical_calib.stats.chi2_sf`) and the verdict
"consistent" when ``p >= 1 - confidence`` (confidence 99.9%), else "changed". The rank and the
pseudo-inverse come from the eigen-decomposition of the block's *correlation* matrix
``S_ij / (s_i s_j)``: scale-free, so that m^2 (1e-12) and rad^2 (1e-8) entries are judged alike.
Eigenvalues at most :data:`RANK_RTOL` (1e-7) times the largest are dropped. That is ten times the
tolerance at which result.json's reader accepts a covariance as positive semi-definite
(``PSD_TOLERANCE`` = 1e-8: what lies below it is rounding, not information), and well below the
smallest eigenvalue of a real calibration's correlation matrix (about 4e-6 of the largest for
the demo's 26 unknowns, strongly correlated as they are). The blocks are:

- **device**: the parameters' marginal (their rows and columns of S), the question the user
  asks. SPEC §7's top-level ``chi2``, ``dof``, ``p_value`` and ``verdict`` are this test. Only
  where no parameter is estimated in both (a device that reports its own poses) are they the
  test of all the unknowns, and ``tested`` says so;
- **T_cam_base**: its six tangent differences; ``camera_moved`` is its verdict ("changed");
- **T_M_target**: the same for the board on the platform (``target_moved``);
- **all**: every difference jointly.

A moved camera is told apart from a changed device because the blocks are tested apart. Each
calibration estimates its own T_cam_base together with the parameters, and both estimates are
unbiased for their own truth: when only the camera moved, the parameter difference is still
zero-mean with covariance S_pp, so the device test keeps its false-alarm rate and only the
T_cam_base block (and the joint one) fires. The same holds the other way: a changed device does
not move T_cam_base's estimate. This holds where the model is right; a model that misses
something (the real positioner's residuals are not pure noise) can make calibrations from
different regions of the workspace disagree in T_cam_base while the device agrees.

**Which parameter changed.** ``parameters`` lists, per compared parameter, the difference, its
standard deviation ``sigma = sqrt(S_kk)`` (marginal) and ``z = difference / sigma``, sorted by
|z|, largest first (SPEC §7). Under "no change" every z is N(0, 1); under "only parameter k
changed by delta" only z_k's mean moves, to delta / sigma_k, so the largest |z| names the
changed parameter, with a power set by the marginal sigma. Calibration parameters are strongly
correlated (the marginal sigma can be 10-100 times the conditional one), so each entry also
carries Baarda's single-change statistic ``w_k = (S_pp^+ d)_k / sqrt((S_pp^+)_kk)``: the
likelihood-ratio test of "only k changed", N(0, 1) under no change, with mean
delta / sigma_cond,k under that hypothesis; its largest |w| is the maximum-likelihood single
parameter change (``single_change``: its size delta_k = (S^+ d)_k / (S^+)_kk with sigma
1 / sqrt((S^+)_kk), and the p-value of what remains, ``chi2 - w_k^2`` on ``dof - 1``, which
tells whether one parameter explains the whole difference).

**The pointing (or pose) difference over the workspace.** On a uniform grid of the joint limits
(``mechanism.workspace_grid``), both models' platform poses T_0_M in the base frame {0} (a
property of the device alone: the camera does not enter): for a pointing device the angle
between the two platform axes, for every mechanism the position and rotation differences. Each
comes with the first-order standard deviation of that difference under "no change",
``sqrt(tr(J S_pp J^T))`` over its components (for the axis: across it,
:func:`~spherical_calib.kinematics.observation.axis_sigma`), the 2 sigma band, and with the
accuracy each result claims for itself (the same with Sigma_A or Sigma_B alone). The Jacobian
is the mean of the two results' (they differ at second order).

**Does the change matter?** ``--tolerance-arcmin`` (the pointing angle, or the platform rotation
for a device that does not point) and ``--tolerance-mm`` (the platform position) say what the
user needs. Over the grid: "matters" when somewhere the difference exceeds the tolerance by more
than its 2 sigma band, "does not matter" when everywhere the difference plus its band is within
it, and "cannot tell" otherwise (the data cannot say at that accuracy). For a device without
parameters the differences of T_cam_base and T_M_target are judged instead.

**A series** (three or more results): in the order given, or (``order="time"``) by each result's
top-level ``"timestamp"`` (ISO 8601). result.json has no timestamp today; ``calibrate`` could
write one. Each parameter's trend (value and sigma per result), the test between consecutive
results, and the comparison of the first with the last (whose figures are the top-level keys:
the change over the whole series).

Assumptions, stated: the calibrations use independent data (no shared rows: shared rows make the
test conservative); their covariances are right (a noise model that is too optimistic makes
every comparison "changed"); the difference is small enough for first order under "no change"
(the test's null hypothesis, where it matters).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError, KinematicsError
from spherical_calib.io.result_json import POSE_TANGENT_NAMES, CalibratedModel, read_result
from spherical_calib.kinematics.ik import pointing_direction
from spherical_calib.kinematics.lie import pose_inverse, so3_log
from spherical_calib.kinematics.observation import angle_between, axis_sigma
from spherical_calib.kinematics.rig import covariance_to_user, device_of, pose_keys, rig_of
from spherical_calib.stats import chi2_sf

#: Confidence of the verdicts: "changed" when the p-value is below 1 - CONFIDENCE.
CONFIDENCE = 0.999
#: Eigenvalues of a block's correlation matrix at most this times the largest are dropped.
RANK_RTOL = 1e-7
#: Grid points over the workspace, at most (n per joint, n**J <= this).
GRID_POINTS = 225
#: The band drawn and used by the tolerance verdicts: this many standard deviations.
BAND_SIGMAS = 2.0
#: Orders of a series.
ORDERS = ("given", "time")
BLOCKS = ("device", "T_cam_base", "T_M_target", "all")  # fixed camera; SPEC §9.1 names the
#: camera-on-platform rig's poses "T_M_cam" and "T_base_target"
RAD_TO_ARCMIN = 180.0 / math.pi * 60.0


# ---- statistics ---------------------------------------------------------------------------------
def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """B's pose seen from A's: ``[t; Log R]`` of ``T_a^-1 T_b``, A's body frame (6,), m and rad."""
    D = pose_inverse(T_a) @ T_b
    return np.concatenate([D[:3, 3], so3_log(D[:3, :3])])


def _pinv_corr(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Scales s (n,), the pseudo-inverse of the correlation matrix (n, n), and its rank."""
    s = np.sqrt(np.diag(S))
    C = S / np.outer(s, s)
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    keep = w > RANK_RTOL * w[-1]
    Vk = V[:, keep]
    return s, (Vk / w[keep]) @ Vk.T, int(keep.sum())


@dataclass(frozen=True)
class BlockTest:
    """The chi-square test of one block of differences.

    Attributes:
        name: ``"device"``, the two poses' names (``"T_cam_base"``, ``"T_M_target"``, or
            ``"T_M_cam"``, ``"T_base_target"``) or ``"all"``.
        n: Number of differences in the block.
        chi2: ``d^T S^+ d``. dof: the numerical rank of S (see the module docstring).
        p_value: ``P(chi2_dof > chi2)``; 1 for an empty block.
        confidence: The verdict's confidence (0.999).
    """

    name: str
    n: int
    chi2: float
    dof: int
    p_value: float
    confidence: float = CONFIDENCE

    @property
    def changed(self) -> bool:
        return self.dof > 0 and self.p_value < 1.0 - self.confidence

    @property
    def verdict(self) -> str:
        return "changed" if self.changed else "consistent"

    def to_json_dict(self) -> dict:
        return {
            "n": self.n,
            "chi2": self.chi2,
            "dof": self.dof,
            "p_value": self.p_value,
            "verdict": self.verdict,
        }


def block_test(name: str, d: np.ndarray, S: np.ndarray, confidence: float = CONFIDENCE):
    """The :class:`BlockTest` of differences d (n,) with covariance S (n, n)."""
    if d.size == 0:
        return BlockTest(name, 0, 0.0, 0, 1.0, confidence)
    s, Cp, rank = _pinv_corr(S)
    z = d / s
    chi2 = float(z @ Cp @ z)
    return BlockTest(name, d.size, chi2, rank, float(chi2_sf(chi2, rank)), confidence)


@dataclass(frozen=True)
class ParameterDifference:
    """One compared parameter.

    Attributes:
        name: The parameter. is_length: a length (m) rather than an angle (rad).
        a, b: The two estimates (m or rad). sigma_a, sigma_b: their standard deviations.
        difference: ``b - a``. sigma: its standard deviation ``sqrt(S_kk)``.
        z: ``difference / sigma``.
        w: Baarda's single-change statistic (module docstring).
        single_change, single_change_sigma: The size of the change if only this parameter
            changed, and its standard deviation (m or rad).
    """

    name: str
    is_length: bool
    a: float
    b: float
    sigma_a: float
    sigma_b: float
    difference: float
    sigma: float
    z: float
    w: float
    single_change: float
    single_change_sigma: float

    def to_json_dict(self) -> dict:
        return {
            "name": self.name,
            "difference": self.difference,
            "sigma": self.sigma,
            "z": self.z,
            "unit": "m" if self.is_length else "rad",
            "a": self.a,
            "b": self.b,
            "sigma_a": self.sigma_a,
            "sigma_b": self.sigma_b,
            "w": self.w,
            "single_change": self.single_change,
            "single_change_sigma": self.single_change_sigma,
        }


@dataclass(frozen=True)
class PoseChange:
    """The difference of one pose (T_cam_base or T_M_target).

    Attributes:
        name: ``"T_cam_base"`` or ``"T_M_target"`` (with the camera on the platform
            ``"T_M_cam"`` or ``"T_base_target"``, SPEC §9.1).
        difference: ``[t; Log R]`` of ``T_A^-1 T_B`` (A's body frame), m and rad. Shape (6,).
        sigma: Standard deviations of its components. Shape (6,).
        test: The block's chi-square test.
    """

    name: str
    difference: np.ndarray
    sigma: np.ndarray
    test: BlockTest

    @property
    def translation_m(self) -> float:
        return float(np.linalg.norm(self.difference[:3]))

    @property
    def rotation_rad(self) -> float:
        return float(np.linalg.norm(self.difference[3:]))

    @property
    def translation_sigma_m(self) -> float:
        """RMS of the translation difference's norm under "no change" (sqrt of the trace)."""
        return float(np.sqrt(np.sum(self.sigma[:3] ** 2)))

    @property
    def rotation_sigma_rad(self) -> float:
        return float(np.sqrt(np.sum(self.sigma[3:] ** 2)))

    def to_json_dict(self) -> dict:
        return {
            "difference": self.difference.tolist(),
            "sigma": self.sigma.tolist(),
            "z": (self.difference / self.sigma).tolist(),
            "tangent": ["tx", "ty", "tz", "rx", "ry", "rz"],
            "translation_m": self.translation_m,
            "rotation_rad": self.rotation_rad,
            "translation_sigma_m": self.translation_sigma_m,
            "rotation_sigma_rad": self.rotation_sigma_rad,
            **self.test.to_json_dict(),
        }


# ---- the workspace ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Quantity:
    """One difference over the workspace grid (or over a few items), with its uncertainty.

    Attributes:
        name: ``"pointing"``, ``"platform rotation"``, ``"platform position"`` or
            ``"pose rotation"`` / ``"pose translation"`` (a device without parameters).
        is_length: m rather than rad.
        difference: Size of the difference at each point (m or rad). Shape (G,).
        sigma: Its first-order RMS under "no change" (from S_pp). Shape (G,).
        claimed_a, claimed_b: The accuracy each result claims there (its own RMS). Shape (G,).
    """

    name: str
    is_length: bool
    difference: np.ndarray
    sigma: np.ndarray
    claimed_a: np.ndarray
    claimed_b: np.ndarray

    def summary(self) -> dict:
        return {
            "largest": float(np.max(self.difference)),
            "rms": float(np.sqrt(np.mean(self.difference**2))),
            "largest_band": float(np.max(BAND_SIGMAS * self.sigma)),
            "rms_claimed_a": float(np.sqrt(np.mean(self.claimed_a**2))),
            "rms_claimed_b": float(np.sqrt(np.mean(self.claimed_b**2))),
            "outside_band": int(np.sum(self.difference > BAND_SIGMAS * self.sigma)),
            "points": int(self.difference.size),
        }

    def to_json_dict(self) -> dict:
        return {
            "unit": "m" if self.is_length else "rad",
            **self.summary(),
            "difference": self.difference.tolist(),
            "sigma": self.sigma.tolist(),
            "claimed_a": self.claimed_a.tolist(),
            "claimed_b": self.claimed_b.tolist(),
        }


@dataclass(frozen=True)
class Workspace:
    """The device's difference over a uniform grid of its joint limits.

    Attributes:
        joints: The grid, rad or m. Shape (G, J).
        joint_names: The J joint names. joint_is_angle: per joint, rad rather than m. (J,)
        quantities: The pointing angle (pointing devices), platform rotation and position.
    """

    joints: np.ndarray
    joint_names: tuple[str, ...]
    joint_is_angle: tuple[bool, ...]
    quantities: tuple[Quantity, ...]

    def get(self, name: str) -> Quantity | None:
        return next((q for q in self.quantities if q.name == name), None)

    def to_json_dict(self) -> dict:
        return {
            "joint_names": list(self.joint_names),
            "joints": self.joints.tolist(),
            "band_sigmas": BAND_SIGMAS,
            **{q.name.replace(" ", "_"): q.to_json_dict() for q in self.quantities},
        }


def _rms_over(J: np.ndarray, S: np.ndarray) -> np.ndarray:
    """sqrt(tr(J S J^T)) per point, J (G, k, P), S (P, P). Shape (G,)."""
    return np.sqrt(np.maximum(np.einsum("gip,pq,giq->g", J, S, J), 0.0))


def workspace_difference(
    a: CalibratedModel, b: CalibratedModel, S_pp: np.ndarray, n_points: int = GRID_POINTS
) -> Workspace | None:
    """Both models' platform poses over a grid of the joint limits (None: no parameters).

    Args:
        a, b: The results (the same mechanism). S_pp: covariance of the parameter difference
            over all P parameters (zero rows for those held). Shape (P, P).
        n_points: Grid size, at most (n per joint with n**J <= n_points, n >= 2).

    Raises:
        InputError: a model that cannot be assembled on its own joint grid.
    """
    mech = device_of(a.mechanism)  # the device itself, whatever the rig
    if mech.n_params == 0 or mech.joint_limits is None:
        return None
    n_joints = len(mech.joint_names)
    n = max(2, int(math.floor(n_points ** (1.0 / n_joints) + 1e-9)))
    grid = mech.workspace_grid(n)
    grid = grid[mech.within_limits(grid)]
    try:
        T_a, J_a = mech.pose_and_jacobian(a.parameters, grid)
        T_b, J_b = mech.pose_and_jacobian(b.parameters, grid)
    except KinematicsError as exc:
        raise InputError(
            f"the calibrated models cannot be evaluated over the joint grid: {exc}", a.source
        ) from None
    P = mech.n_params
    J = 0.5 * (J_a + J_b)
    C_a, C_b = a.covariance[:P, :P], b.covariance[:P, :P]
    quantities = []
    if mech.is_pointing:
        u_a, u_b = pointing_direction(T_a), pointing_direction(T_b)
        quantities.append(
            Quantity(
                "pointing",
                False,
                angle_between(u_a, u_b),
                axis_sigma(T_a, J, S_pp),
                axis_sigma(T_a, J_a, C_a),
                axis_sigma(T_b, J_b, C_b),
            )
        )
    dR = T_b[:, :3, :3] @ np.swapaxes(T_a[:, :3, :3], -1, -2)
    rot, pos = J[:, 3:, :], J[:, :3, :]
    quantities.append(
        Quantity(
            "platform rotation",
            False,
            np.linalg.norm(so3_log(dR), axis=-1),
            _rms_over(rot, S_pp),
            _rms_over(J_a[:, 3:], C_a),
            _rms_over(J_b[:, 3:], C_b),
        )
    )
    quantities.append(
        Quantity(
            "platform position",
            True,
            np.linalg.norm(T_b[:, :3, 3] - T_a[:, :3, 3], axis=-1),
            _rms_over(pos, S_pp),
            _rms_over(J_a[:, :3], C_a),
            _rms_over(J_b[:, :3], C_b),
        )
    )
    is_angle = tuple(bool(v) for v in mech.joint_is_angle)
    return Workspace(grid, tuple(mech.joint_names), is_angle, tuple(quantities))


@dataclass(frozen=True)
class ToleranceCheck:
    """Whether the difference matters for the accuracy the user needs.

    Attributes:
        quantity: What is judged (a :class:`Quantity` name). is_length: m rather than rad.
        tolerance: The accuracy needed (m or rad).
        largest: The largest difference. largest_upper: the largest difference + 2 sigma.
        largest_lower: The largest difference - 2 sigma.
    """

    quantity: str
    is_length: bool
    tolerance: float
    largest: float
    largest_upper: float
    largest_lower: float

    @property
    def verdict(self) -> str:
        if self.largest_lower > self.tolerance:
            return "matters"
        if self.largest_upper <= self.tolerance:
            return "does not matter"
        return "cannot tell"

    @staticmethod
    def of(q: Quantity, tolerance: float) -> ToleranceCheck:
        band = BAND_SIGMAS * q.sigma
        return ToleranceCheck(
            q.name,
            q.is_length,
            float(tolerance),
            float(np.max(q.difference)),
            float(np.max(q.difference + band)),
            float(np.max(q.difference - band)),
        )

    def to_json_dict(self) -> dict:
        scale, unit = (1e3, "mm") if self.is_length else (RAD_TO_ARCMIN, "arcmin")
        return {
            "quantity": self.quantity,
            f"tolerance_{unit}": self.tolerance * scale,
            f"largest_{unit}": self.largest * scale,
            f"largest_upper_{unit}": self.largest_upper * scale,
            f"largest_lower_{unit}": self.largest_lower * scale,
            "verdict": self.verdict,
        }


# ---- two results --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResultInfo:
    """What the comparison shows of each input: label, file, method, fit and timestamp."""

    label: str
    source: str
    method: str
    converged: bool
    n_observations: int | None
    noise: str | None
    timestamp: str | None

    @staticmethod
    def of(model: CalibratedModel, label: str) -> ResultInfo:
        d = model.data
        info = d.get("info") if isinstance(d.get("info"), Mapping) else {}
        n = info.get("n_observations")
        noise = d.get("noise") if isinstance(d.get("noise"), str) else info.get("noise")
        ts = d.get("timestamp")
        return ResultInfo(
            label,
            model.source,
            str(d.get("method")),
            bool(d.get("converged")),
            n if isinstance(n, int) else None,
            noise if isinstance(noise, str) else None,
            ts if isinstance(ts, str) else None,
        )

    def to_json_dict(self) -> dict:
        return {
            "label": self.label,
            "source": self.source,
            "method": self.method,
            "converged": self.converged,
            "n_observations": self.n_observations,
            "noise": self.noise,
            "timestamp": self.timestamp,
        }


@dataclass(frozen=True)
class Comparison:
    """Two calibrations of one device, compared (see the module docstring).

    Attributes:
        a, b: The inputs (label, file, method, ...).
        mechanism_name: The device's name.
        tests: The chi-square tests, by block name (:data:`BLOCKS`).
        parameters: The compared parameters, sorted by |z|, largest first.
        not_compared: Name -> why (held in A or in B).
        poses: T_cam_base and T_M_target differences.
        workspace: The device's difference over its joint grid (None without parameters).
        tolerances: The tolerance verdicts asked for.
    """

    a: ResultInfo
    b: ResultInfo
    mechanism_name: str
    tests: dict[str, BlockTest]
    parameters: tuple[ParameterDifference, ...]
    not_compared: dict[str, str]
    poses: tuple[PoseChange, PoseChange]
    workspace: Workspace | None
    tolerances: tuple[ToleranceCheck, ...] = ()

    @property
    def top(self) -> BlockTest:
        """The test of SPEC §7's top-level keys: the device, or all unknowns without one."""
        return self.tests["device"] if self.tests["device"].n else self.tests["all"]

    @property
    def tested(self) -> str:
        return (
            "the device's parameters (their marginal)"
            if self.tests["device"].n
            else "all unknowns (no parameter is estimated in both)"
        )

    @property
    def verdict(self) -> str:
        return self.top.verdict

    @property
    def _moved_words(self) -> tuple[str, str]:
        if self.poses and self.poses[0].name == "T_M_cam":
            return "the camera moved on the platform", "the target moved"
        return "the camera moved", "the target moved on the platform"

    @property
    def camera_moved(self) -> bool:
        return self.poses[0].test.changed

    @property
    def target_moved(self) -> bool:
        return self.poses[1].test.changed

    @property
    def single_change(self) -> ParameterDifference | None:
        """The maximum-likelihood single parameter change (largest |w|), or None."""
        return max(self.parameters, key=lambda p: abs(p.w)) if self.parameters else None

    def single_change_rest(self) -> BlockTest | None:
        """The device test of what the single change leaves unexplained (chi2 - w^2)."""
        p, t = self.single_change, self.tests["device"]
        if p is None or t.dof < 2:
            return None
        rest = max(t.chi2 - p.w**2, 0.0)
        return BlockTest("rest", t.n - 1, rest, t.dof - 1, float(chi2_sf(rest, t.dof - 1)))

    @property
    def interpretation(self) -> str:
        """One sentence saying what changed."""
        conf = f"{100 * CONFIDENCE:g}%"
        moved = [
            w
            for w, f in (
                (self._moved_words[0], self.camera_moved),
                (self._moved_words[1], self.target_moved),
            )
            if f
        ]
        if not self.tests["device"].n:
            head = (
                f"no device parameter is estimated in both; the poses are consistent at {conf}"
                if not self.top.changed
                else "the poses changed"
            )
            head += " (" + " and ".join(moved) + ")" if moved else ""
            return head[0].upper() + head[1:] + "."
        if self.tests["device"].changed:
            names = ", ".join(p.name for p in self.parameters[:3])
            text = f"the device changed (largest z: {names})"
        else:
            text = f"the device is consistent at {conf}"
        if moved:
            text += "; " + " and ".join(moved)
        elif not self.tests["device"].changed:
            text += f", and so are {self.poses[0].name} and {self.poses[1].name}"
        return text[0].upper() + text[1:] + "."

    def to_json_dict(self) -> dict:
        top = self.top
        sc, rest = self.single_change, self.single_change_rest()
        out = {
            "chi2": top.chi2,
            "dof": top.dof,
            "p_value": top.p_value,
            "verdict": top.verdict,
            "confidence": CONFIDENCE,
            "tested": self.tested,
            "parameters": [p.to_json_dict() for p in self.parameters],
            "camera_moved": self.camera_moved,
            "target_moved": self.target_moved,
            "interpretation": self.interpretation,
            "results": [self.a.to_json_dict(), self.b.to_json_dict()],
            "mechanism": self.mechanism_name,
            "tests": {k: t.to_json_dict() for k, t in self.tests.items()},
            "not_compared": [{"name": n, "reason": r} for n, r in self.not_compared.items()],
            "poses": {p.name: p.to_json_dict() for p in self.poses},
            "rank_rule": f"eigenvalues of the correlation-scaled covariance above {RANK_RTOL:g} "
            "of the largest",
            "convention": "differences are B - A; poses: [t; Log R] of T_A^-1 T_B in A's body "
            "frame, m and rad; covariance Sigma_A + Sigma_B",
        }
        if sc is not None:
            out["single_change"] = {
                "name": sc.name,
                "size": sc.single_change,
                "sigma": sc.single_change_sigma,
                "w": sc.w,
                "unit": "m" if sc.is_length else "rad",
                "rest": None if rest is None else rest.to_json_dict(),
            }
        if self.workspace is not None:
            out["workspace"] = self.workspace.to_json_dict()
        if self.tolerances:
            out["tolerance"] = [t.to_json_dict() for t in self.tolerances]
        return out

    def table(self) -> str:
        """A readable summary for the terminal."""
        from spherical_calib.report.text import format_quantity

        lines = [
            f"{self.a.label} -> {self.b.label}  ({self.mechanism_name})",
            self.interpretation,
            "",
            f"{'test':<14}{'n':>4}{'dof':>5}{'chi2':>13}{'p-value':>11}  verdict",
        ]
        for t in self.tests.values():
            lines.append(
                f"{t.name:<14}{t.n:>4}{t.dof:>5}{t.chi2:>13.6g}{t.p_value:>11.3g}"
                f"  {t.verdict if t.n else '—'}"
            )
        if self.parameters:
            w = max(10, *(len(p.name) + 1 for p in self.parameters))
            lines += ["", f"{'parameter':<{w}}{'difference ± sigma':>28}  {'z':>9}  {'w':>9}"]
            for p in self.parameters:
                # columns two spaces apart whatever the numbers' size
                lines.append(
                    f"{p.name:<{w}}{format_quantity(p.difference, p.is_length, p.sigma):>28}"
                    f"  {p.z:>+9.2f}  {p.w:>+9.2f}"
                )
        both = [n for n, r in self.not_compared.items() if r == "held in A and B"]
        if both:
            lines.append(f"not compared (held in both): {', '.join(both)}")
        for n, r in self.not_compared.items():
            if r != "held in A and B":
                lines.append(f"{n}: not compared ({r})")
        lines.append("")
        for p in self.poses:
            moved = format_quantity(p.translation_m, True, p.translation_sigma_m, signed=False)
            turned = format_quantity(p.rotation_rad, False, p.rotation_sigma_rad, signed=False)
            lines.append(f"{p.name}: moved {moved}, turned {turned}")
        if self.workspace is not None:
            for q in self.workspace.quantities:
                s = q.summary()
                k, u = (1e6, "µm") if q.is_length else (RAD_TO_ARCMIN, "arcmin")
                lines.append(
                    f"{q.name} difference over {s['points']} grid points: largest "
                    f"{s['largest'] * k:.4g} {u}, 2σ band up to "
                    f"{s['largest_band'] * k:.4g} {u}; claimed accuracy (RMS) "
                    f"{s['rms_claimed_a'] * k:.4g} / {s['rms_claimed_b'] * k:.4g} {u}"
                )
        for t in self.tolerances:
            j = t.to_json_dict()
            unit = "mm" if t.is_length else "arcmin"
            lines.append(
                f"tolerance {j[f'tolerance_{unit}']:.4g} {unit} on the {t.quantity}: "
                f"{t.verdict} (largest difference {j[f'largest_{unit}']:.4g}, up to "
                f"{j[f'largest_upper_{unit}']:.4g} {unit} with 2σ)"
            )
        return "\n".join(lines)


# ---- checks ------------------------------------------------------------------------------------
def _first_difference(x, y, where: str = "") -> str | None:
    """The first key path where two JSON-like values differ (numbers to 1e-12 relative)."""
    if isinstance(x, Mapping) and isinstance(y, Mapping):
        for k in sorted(set(x) | set(y), key=str):
            if k not in x or k not in y:
                return f"{where}{k} (only in {'A' if k in x else 'B'})"
            found = _first_difference(x[k], y[k], f"{where}{k}.")
            if found:
                return found
        return None
    if isinstance(x, list | tuple) and isinstance(y, list | tuple):
        if len(x) != len(y):
            return f"{where.rstrip('.')} ({len(x)} against {len(y)} entries)"
        for i, (u, v) in enumerate(zip(x, y, strict=True)):
            found = _first_difference(u, v, f"{where}{i}.")
            if found:
                return found
        return None
    if isinstance(x, int | float) and isinstance(y, int | float) and not isinstance(x, bool):
        ok = math.isclose(float(x), float(y), rel_tol=1e-12, abs_tol=1e-15)
        return None if ok else f"{where.rstrip('.')} ({x!r} against {y!r})"
    return None if x == y else f"{where.rstrip('.')} ({x!r} against {y!r})"


def check_same_device(a: CalibratedModel, b: CalibratedModel) -> None:
    """InputError (naming B's file and the difference) unless A and B are of one mechanism."""
    ma, mb = a.mechanism, b.mechanism
    if rig_of(ma) != rig_of(mb):
        raise InputError(
            f"not the same rig: {a.source} has the camera {rig_of(ma)}, this one "
            f"{rig_of(mb)} (SPEC §9.1)",
            b.source,
        )
    if ma.kind != mb.kind:
        raise InputError(
            f"not the same mechanism: {a.source} is a {ma.kind} ({ma.name}), this "
            f"one a {mb.kind} ({mb.name})",
            b.source,
        )
    na, nb = tuple(ma.parameter_names), tuple(mb.parameter_names)
    if na != nb:
        only_a = [n for n in na if n not in nb]
        only_b = [n for n in nb if n not in na]
        what = "; ".join(
            x
            for x in (
                f"{a.source} has {', '.join(only_a)}" if only_a else "",
                f"this one has {', '.join(only_b)}" if only_b else "",
            )
            if x
        )
        raise InputError(f"not the same parameter names: {what or 'the order differs'}", b.source)
    diff = _first_difference(ma.to_toml_dict(), mb.to_toml_dict())
    if diff:
        raise InputError(
            f"not the same nominal {ma.kind}: {diff.replace('mechanism.', '', 1)} "
            f"(A is {a.source})",
            b.source,
        )


def check_covariance(model: CalibratedModel) -> None:
    """InputError unless every estimated parameter and pose tangent has a positive variance."""
    estimated = [n for n in model.parameter_names if n not in model.fixed]
    names = model.covariance_names
    var = np.diag(model.covariance)
    zero = [n for n in estimated + list(POSE_TANGENT_NAMES) if var[names.index(n)] <= 0.0]
    if zero:
        raise InputError(
            f"no covariance: zero variance for {', '.join(zero[:4])}"
            f"{' ...' if len(zero) > 4 else ''}; a comparison needs each result's "
            f"uncertainty",
            model.source,
        )


# ---- the comparison -----------------------------------------------------------------------------
def compare(
    a: CalibratedModel,
    b: CalibratedModel,
    *,
    labels: tuple[str, str] | None = None,
    tolerance_rad: float | None = None,
    tolerance_m: float | None = None,
    grid_points: int = GRID_POINTS,
) -> Comparison:
    """Compare two calibrations of one device (see the module docstring).

    Args:
        a, b: The results (validated; of one mechanism, each with a covariance).
        labels: Names shown for A and B (default their files' names).
        tolerance_rad: The pointing accuracy needed (the platform rotation for a device that
            does not point), rad. tolerance_m: the platform position accuracy needed, m.
        grid_points: Size of the workspace grid, at most.

    Returns:
        The :class:`Comparison`.

    Raises:
        InputError: different mechanisms or parameter names, a result without covariance, a
            model that cannot be evaluated over its joint grid.
    """
    check_same_device(a, b)
    check_covariance(a)
    check_covariance(b)
    labels = labels or (Path(a.source).name, Path(b.source).name)
    names = a.parameter_names
    P = len(names)
    free = [k for k, n in enumerate(names) if n not in a.fixed and n not in b.fixed]
    not_compared = {
        n: "held in " + " and ".join(x for x, m in (("A", a), ("B", b)) if n in m.fixed)
        for n in names
        if n in a.fixed or n in b.fixed
    }
    idx = np.r_[np.asarray(free, dtype=int), P + np.arange(12)]
    # The poses as the rig names them (T_M_cam, T_base_target with the camera on the
    # platform): the tests are the same in the chain's tangents, the differences read better.
    C_a = covariance_to_user(a.mechanism, a.covariance, a.T_cam_base)
    C_b = covariance_to_user(b.mechanism, b.covariance, b.T_cam_base)
    S = (C_a + C_b)[np.ix_(idx, idx)]
    (A_a, B_a), (A_b, B_b) = a.user_poses, b.user_poses
    d = np.concatenate(
        [
            b.parameters[free] - a.parameters[free],
            pose_difference(A_a, A_b),
            pose_difference(B_a, B_b),
        ]
    )
    k = len(free)
    key_a, key_b = pose_keys(a.mechanism)
    blocks = {
        "device": np.arange(k),
        key_a: k + np.arange(6),
        key_b: k + 6 + np.arange(6),
        "all": np.arange(k + 12),
    }
    tests = {n: block_test(n, d[i], S[np.ix_(i, i)]) for n, i in blocks.items()}

    params = []
    if k:
        s, Cp, _ = _pinv_corr(S[:k, :k])
        zs = d[:k] / s
        g = Cp @ zs
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(np.diag(Cp) > 0, g / np.sqrt(np.diag(Cp)), 0.0)
            size = np.where(np.diag(Cp) > 0, s * g / np.diag(Cp), 0.0)
            size_sigma = np.where(np.diag(Cp) > 0, s / np.sqrt(np.diag(Cp)), np.inf)
        is_len = a.mechanism.parameter_is_length
        for j, kk in enumerate(free):
            params.append(
                ParameterDifference(
                    names[kk],
                    bool(is_len[kk]),
                    float(a.parameters[kk]),
                    float(b.parameters[kk]),
                    float(a.sigma[kk]),
                    float(b.sigma[kk]),
                    float(d[j]),
                    float(s[j]),
                    float(zs[j]),
                    float(w[j]),
                    float(size[j]),
                    float(size_sigma[j]),
                )
            )
        params.sort(key=lambda p: -abs(p.z))
    sig = np.sqrt(np.diag(S))
    poses = (
        PoseChange(key_a, d[k : k + 6], sig[k : k + 6], tests[key_a]),
        PoseChange(key_b, d[k + 6 :], sig[k + 6 :], tests[key_b]),
    )
    S_pp = a.covariance[:P, :P] + b.covariance[:P, :P]
    workspace = workspace_difference(a, b, S_pp, grid_points)
    tolerances = _tolerances(a, workspace, poses, tolerance_rad, tolerance_m)
    return Comparison(
        a=ResultInfo.of(a, labels[0]),
        b=ResultInfo.of(b, labels[1]),
        mechanism_name=a.mechanism.name,
        tests=tests,
        parameters=tuple(params),
        not_compared=not_compared,
        poses=poses,
        workspace=workspace,
        tolerances=tolerances,
    )


def _tolerances(model, workspace, poses, tolerance_rad, tolerance_m) -> tuple:
    for value, flag in ((tolerance_rad, "--tolerance-arcmin"), (tolerance_m, "--tolerance-mm")):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(f"{flag} must be a positive number")
    out = []
    if workspace is not None:
        angle = "pointing" if model.mechanism.is_pointing else "platform rotation"
        if tolerance_rad is not None:
            out.append(ToleranceCheck.of(workspace.get(angle), tolerance_rad))
        if tolerance_m is not None:
            out.append(ToleranceCheck.of(workspace.get("platform position"), tolerance_m))
        return tuple(out)
    for value, rot in ((tolerance_rad, True), (tolerance_m, False)):
        if value is None:
            continue
        sl = slice(3, 6) if rot else slice(0, 3)
        q = Quantity(
            "pose rotation" if rot else "pose translation",
            not rot,
            np.array([np.linalg.norm(p.difference[sl]) for p in poses]),
            np.array([np.sqrt(np.sum(p.sigma[sl] ** 2)) for p in poses]),
            np.full(2, np.nan),
            np.full(2, np.nan),
        )
        out.append(ToleranceCheck.of(q, value))
    return tuple(out)


# ---- a series -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Series:
    """Three or more calibrations of one device, in order.

    Attributes:
        order: ``"given"`` or ``"time"``.
        results: The inputs, in the series' order.
        names: All parameter names. is_length: per name. Shape (P,).
        values, sigma: Each result's estimates and standard deviations, NaN where held.
            Shape (K, P), m and rad.
        consecutive: The comparison of each result with the next (K - 1).
        overall: The first against the last (its figures are the top-level JSON keys).
    """

    order: str
    results: tuple[ResultInfo, ...]
    names: tuple[str, ...]
    is_length: np.ndarray
    values: np.ndarray
    sigma: np.ndarray
    consecutive: tuple[Comparison, ...]
    overall: Comparison

    @property
    def changed_between(self) -> list[tuple[str, str]]:
        return [(c.a.label, c.b.label) for c in self.consecutive if c.verdict == "changed"]

    def to_json_dict(self) -> dict:
        out = self.overall.to_json_dict()
        out["series"] = {
            "order": self.order,
            "results": [r.to_json_dict() for r in self.results],
            "consecutive": [
                {
                    "a": c.a.label,
                    "b": c.b.label,
                    "chi2": c.top.chi2,
                    "dof": c.top.dof,
                    "p_value": c.top.p_value,
                    "verdict": c.verdict,
                    "camera_moved": c.camera_moved,
                    "target_moved": c.target_moved,
                    "interpretation": c.interpretation,
                    "tests": {k: t.to_json_dict() for k, t in c.tests.items()},
                    "parameters": [p.to_json_dict() for p in c.parameters],
                }
                for c in self.consecutive
            ],
            "trends": {
                n: {
                    "unit": "m" if self.is_length[j] else "rad",
                    "value": self.values[:, j].tolist(),
                    "sigma": self.sigma[:, j].tolist(),
                }
                for j, n in enumerate(self.names)
            },
            "changed_between": [list(p) for p in self.changed_between],
        }
        return out

    def table(self) -> str:
        lines = [
            f"series of {len(self.results)} results (order: {self.order})",
            "",
            f"{'from':<24}{'to':<24}{'chi2':>12}{'dof':>5}{'p-value':>11}  verdict  camera moved",
        ]
        for c in self.consecutive:
            lines.append(
                f"{c.a.label[:23]:<24}{c.b.label[:23]:<24}{c.top.chi2:>12.6g}"
                f"{c.top.dof:>5}{c.top.p_value:>11.3g}  {c.verdict:<12}"
                f"{'yes' if c.camera_moved else 'no'}"
            )
        lines += ["", "first against last:", self.overall.table()]
        return "\n".join(lines)


def _timestamp(model: CalibratedModel) -> datetime:
    ts = model.data.get("timestamp")
    if not isinstance(ts, str):
        raise InputError("has no 'timestamp' (ISO 8601) for --order time", model.source)
    try:
        t = datetime.fromisoformat(ts)
    except ValueError:
        raise InputError(f"timestamp {ts!r} is not ISO 8601", model.source) from None
    if t.tzinfo is None:
        raise InputError(f"timestamp {ts!r} has no time zone", model.source)
    return t


def compare_series(
    models: Sequence[CalibratedModel],
    *,
    labels: Sequence[str] | None = None,
    order: str = "given",
    **options,
) -> Series:
    """A series of calibrations: trends, consecutive tests, first against last.

    Args:
        models: Three or more results of one device.
        labels: Their names (default the files' names).
        order: ``"given"`` or ``"time"`` (by each result's top-level ``"timestamp"``).
        options: Those of :func:`compare` (tolerances, grid size).

    Raises:
        InputError: see :func:`compare`; a missing or malformed timestamp with ``"time"``.
    """
    if order not in ORDERS:
        raise InputError(f"unknown order {order!r}; choose from {', '.join(ORDERS)}")
    labels = list(labels or _labels([m.source for m in models]))
    items = list(zip(models, labels, strict=True))
    if order == "time":
        items.sort(key=lambda ml: _timestamp(ml[0]))
    for m, _ in items[1:]:
        check_same_device(items[0][0], m)
    models, labels = [m for m, _ in items], [lab for _, lab in items]
    consecutive = tuple(
        compare(x, y, labels=(lx, ly), **options)
        for (x, lx), (y, ly) in zip(items[:-1], items[1:], strict=True)
    )
    overall = compare(models[0], models[-1], labels=(labels[0], labels[-1]), **options)
    names = models[0].parameter_names
    values = np.array(
        [
            [np.nan if n in m.fixed else v for n, v in zip(names, m.parameters, strict=True)]
            for m in models
        ]
    )
    sigma = np.array(
        [
            [np.nan if n in m.fixed else s for n, s in zip(names, m.sigma, strict=True)]
            for m in models
        ]
    )
    return Series(
        order,
        tuple(ResultInfo.of(m, lab) for m, lab in items),
        tuple(names),
        np.asarray(models[0].mechanism.parameter_is_length, bool),
        values,
        sigma,
        consecutive,
        overall,
    )


def _labels(sources: Sequence[str]) -> list[str]:
    """Short labels: the file names, or the paths where two names coincide."""
    names = [Path(s).name for s in sources]
    return names if len(set(names)) == len(names) else [str(s) for s in sources]


def compare_files(
    paths: Sequence[str | os.PathLike],
    *,
    order: str = "given",
    tolerance_arcmin: float | None = None,
    tolerance_mm: float | None = None,
) -> Comparison | Series:
    """Read and compare two (a :class:`Comparison`) or more (a :class:`Series`) result.json.

    Args:
        paths: The result files.
        order: A series' order, ``"given"`` or ``"time"``.
        tolerance_arcmin: Pointing (or platform rotation) accuracy needed, arcmin.
        tolerance_mm: Platform position accuracy needed, mm.

    Raises:
        InputError: fewer than two files, a file given twice, an unreadable or invalid
            result, one without covariance, results of different devices.
    """
    paths = [str(p) for p in paths]
    if len(paths) < 2:
        raise InputError("compare needs at least two results")
    for i, p in enumerate(paths):
        for q in paths[:i]:
            if os.path.exists(p) and os.path.exists(q) and os.path.samefile(p, q):
                raise InputError(f"given twice (also as {q}): a result agrees with itself", p)
    models = [read_result(p) for p in paths]
    options = {
        "tolerance_rad": None if tolerance_arcmin is None else tolerance_arcmin / RAD_TO_ARCMIN,
        "tolerance_m": None if tolerance_mm is None else tolerance_mm * 1e-3,
    }
    labels = _labels(paths)
    if len(models) == 2:
        if order not in ORDERS:
            raise InputError(f"unknown order {order!r}; choose from {', '.join(ORDERS)}")
        if order == "time" and _timestamp(models[1]) < _timestamp(models[0]):
            models, labels = models[::-1], labels[::-1]
        return compare(models[0], models[1], labels=(labels[0], labels[1]), **options)
    return compare_series(models, labels=labels, order=order, **options)


__all__ = [
    "BLOCKS",
    "CONFIDENCE",
    "RANK_RTOL",
    "BlockTest",
    "Comparison",
    "ParameterDifference",
    "PoseChange",
    "Quantity",
    "Series",
    "ToleranceCheck",
    "Workspace",
    "block_test",
    "check_covariance",
    "check_same_device",
    "compare",
    "compare_files",
    "compare_series",
    "pose_difference",
    "workspace_difference",
]
