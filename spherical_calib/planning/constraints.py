"""Which poses can be pictures: the whole board in the image, facing the camera, in focus.

A candidate joint pose q is usable when, for the expected placement *and for every perturbed
placement* (:func:`placement_perturbations`):

- every point of the board's outline (its outer edge, sampled along each side so that lens
  distortion is accounted for) projects inside the image with ``margin_px`` to spare;
- the board faces the camera: the angle between the board's normal and the line of sight to its
  centre is at most ``max_obliqueness_deg`` (a strongly tilted board is foreshortened and its
  markers stop being decoded);
- optionally, every board point lies within the depth of field ``[near_m, far_m]`` (depth
  along the optical axis);
- and q is within the mechanism's joint limits.

**Placement error.** What the user says about the placement is off by a few millimetres and a
fraction of a degree. The perturbed placements move the camera in its own frame (T_C_0 ->
Exp(delta) T_C_0: a camera turned about its centre shifts the whole image by f * angle) and the
board on the platform (T_M_T -> T_M_T Exp(delta)), by ``placement_m`` along and
``placement_deg`` about each axis, both signs, plus a few seeded random combinations: for each
of the two poses a translation of norm ``placement_m`` and a rotation of norm
``placement_deg`` in random directions. A pose is kept only if the board stays fully visible
in all of them.

**How large a placement error** (:func:`resolve_placement`; :class:`PlacementMargin` says which
was used). Given values win. Otherwise, for a placement measured by hand (a scene.json or the
built-in scene) the rough default, 3 mm and 0.5 deg. For a scene from a first calibration
(``plan --model``) the placement is known from that calibration's covariance, and what the
board-in-image test cares about is where the board's corners land: the pose of the board in
the camera frame, T_C_T(q) = T_C_0 T_0_M(q) T_M_T. Its uncertainty at each candidate q comes
from the *whole* covariance (mechanism parameters and both pose tangents, with their
correlations, which are strong: T_cam_base alone is known far worse than T_C_T), through the
Jacobian of the pose residual (:func:`~spherical_calib.kinematics.observation.residual_jacobians`),
expressed as the displacement of the board's centre in {C} and the board's rotation (about its
centre: the parametrisation in which the two are least correlated, and the one in which a
corner's image motion is at most |d p_centre| + |d phi| * half-diagonal, times f / Z). The
margin is :data:`PLACEMENT_N_SIGMA` standard deviations of the worst direction of each, over
the candidates, floored at :data:`PLACEMENT_FLOOR_M` and :data:`PLACEMENT_FLOOR_DEG`: what the
covariance cannot know — the board or the camera settling between the batches, the device's
repeatability, the per-pose error of a real mechanism. The perturbations above then move the
whole scene in {C} by that translation (exactly a board translation) and turn the camera and the
board by that angle; turning the camera about its centre shifts the image by f * angle, about
Z / half-diagonal (~12) times what the board's own rotation does, so the angle is applied
conservatively. At the floors, for f = 4000 px at 0.25 m, that is under a pixel per
perturbation: a first calibration leaves the free border ``margin_px`` as the real margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from factors.camera import intrinsics_vector, pixel_from_camera_point
from spherical_calib.kinematics.lie import make_pose, skew, so3_exp
from spherical_calib.kinematics.observation import residual_jacobians
from spherical_calib.planning.information import free_model
from spherical_calib.planning.scene import PlanningScene

#: Placement uncertainty per axis of a placement measured by hand, m and deg.
ROUGH_PLACEMENT_M = 3e-3
ROUGH_PLACEMENT_DEG = 0.5
#: A first calibration's placement margin: this many standard deviations of the worst
#: direction of the board pose in the camera frame, ...
PLACEMENT_N_SIGMA = 3.0
#: ... but at least this (m, deg): what a covariance cannot know (see the module docstring).
PLACEMENT_FLOOR_M = 5e-5
PLACEMENT_FLOOR_DEG = 0.01


@dataclass(frozen=True)
class Constraints:
    """What makes a pose usable (see the module docstring).

    Attributes:
        margin_px: Free image border around the board, px.
        max_obliqueness_deg: Largest angle between the board normal and the line of sight, deg.
        depth_of_field_m: (near, far) depth range, m, or None for no limit.
        placement_m: Placement uncertainty per axis, m (camera and board); None: from the
            scene (:func:`resolve_placement`).
        placement_deg: Placement uncertainty per axis, deg; None: from the scene.
        n_random: Number of extra random combined perturbations.
        seed: Seeds those.
    """

    margin_px: float = 20.0
    max_obliqueness_deg: float = 60.0
    depth_of_field_m: tuple[float, float] | None = None
    placement_m: float | None = None
    placement_deg: float | None = None
    n_random: int = 8
    seed: int = 0


def placement_perturbations(c: Constraints) -> tuple[np.ndarray, np.ndarray]:
    """Perturbations of T_C_0 (left) and T_M_T (right): (K, 4, 4) each, the identity first.

    ``c`` must have its placement set (:func:`resolve_placement`)."""
    if c.placement_m is None or c.placement_deg is None:
        raise ValueError("resolve the placement uncertainty first (resolve_placement)")
    t, r = c.placement_m, np.radians(c.placement_deg)
    deltas = [np.zeros(12)]
    for k in range(12):
        for sign in (-1.0, 1.0):
            d = np.zeros(12)
            d[k] = sign * (t if k % 6 < 3 else r)
            deltas.append(d)
    rng = np.random.default_rng(c.seed)
    for _ in range(c.n_random):
        u = rng.normal(size=(4, 3))
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        deltas.append(np.concatenate([u[0] * t, u[1] * r, u[2] * t, u[3] * r]))
    d = np.array(deltas)
    left = make_pose(so3_exp(d[:, 3:6]), d[:, 0:3])
    right = make_pose(so3_exp(d[:, 9:12]), d[:, 6:9])
    return left, right


def board_outline(scene: PlanningScene, per_side: int = 8) -> np.ndarray:
    """Points along the board's outer edge in {T}, m. Shape (4 per_side, 3)."""
    return scene.target.outline(per_side)


@dataclass(frozen=True)
class Visibility:
    """Per-candidate constraint outcome.

    Attributes:
        ok: Usable under every placement. Shape (N,).
        in_limits: Within the joint limits. Shape (N,).
        margin_px: Smallest distance of the board outline to the image border over the
            placements, px (negative: outside). Shape (N,).
        obliqueness_deg: Board obliqueness at the expected placement, deg. Shape (N,).
        in_focus: Within the depth of field under every placement. Shape (N,).
        reason: Why a candidate is rejected ("" when usable). Length N.
    """

    ok: np.ndarray
    in_limits: np.ndarray
    margin_px: np.ndarray
    obliqueness_deg: np.ndarray
    in_focus: np.ndarray
    reason: tuple[str, ...]


def visibility(scene: PlanningScene, joints: np.ndarray, c: Constraints) -> Visibility:
    """Check every constraint for joint poses (N, J) (see the module docstring); a placement
    left unset is resolved over these poses (:func:`resolve_placement`)."""
    q = np.asarray(joints, dtype=float).reshape(-1, len(scene.mechanism.joint_names))
    c, _ = resolve_placement(scene, c, q)
    N = len(q)
    in_limits = np.asarray(scene.mechanism.within_limits(q), dtype=bool)
    margin = np.full(N, -np.inf)
    obl = np.full(N, np.nan)
    focus = np.zeros(N, dtype=bool)
    if in_limits.any():
        qi = q[in_limits]
        T_base_M, _ = scene.mechanism.pose_and_jacobian(np.asarray(scene.params), qi)
        left, right = placement_perturbations(c)
        X = left @ scene.T_cam_base  # (K, 4, 4)
        Y = scene.T_M_target @ right
        T = np.einsum("kab,nbc,kcd->knad", X, T_base_M, Y)  # T_C_T (K, N, 4, 4)
        P = board_outline(scene)
        p = np.einsum("knab,mb->knma", T[..., :3, :3], P) + T[..., None, :3, 3]
        Z = p[..., 2]
        k = intrinsics_vector(scene.camera.K, scene.camera.dist)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pixel_from_camera_point(p, k)
        w, h = scene.camera.image_size
        d = np.minimum.reduce(
            [uv[..., 0] + 0.5, w - 0.5 - uv[..., 0], uv[..., 1] + 0.5, h - 0.5 - uv[..., 1]]
        )
        d = np.where((Z > 1e-3) & np.isfinite(d), d, -np.inf)
        # Distortion folds back far outside the image; also require the undistorted normalised
        # point inside a generous field of view so that a folded projection is not accepted.
        fov = np.abs(p[..., :2] / np.maximum(Z, 1e-9)[..., None]).max(axis=-1)
        d = np.where(fov < 1.5, d, -np.inf)
        margin[in_limits] = d.min(axis=(0, 2))
        # Obliqueness: the board's normal into the board (-front_z z_T) against the ray to its
        # centre.
        centre = scene.target.centre
        c_C = np.einsum("knab,b->kna", T[..., :3, :3], centre) + T[..., :3, 3]
        ray = c_C / np.linalg.norm(c_C, axis=-1, keepdims=True)
        cos = -scene.target.front_z * np.einsum("kna,kna->kn", T[..., :3, 2], ray)
        obl_all = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        obl[in_limits] = obl_all[0]
        if c.depth_of_field_m is None:
            focus[in_limits] = True
        else:
            near, far = c.depth_of_field_m
            focus[in_limits] = np.all((Z >= near) & (Z <= far), axis=(0, 2))
        facing_all = np.all(obl_all <= c.max_obliqueness_deg, axis=0)
    else:
        facing_all = np.zeros(0, dtype=bool)
    facing = np.zeros(N, dtype=bool)
    facing[in_limits] = facing_all
    inside = margin >= c.margin_px
    ok = in_limits & inside & facing & focus
    reasons = []
    for i in range(N):
        if not in_limits[i]:
            reasons.append("outside the joint limits")
        elif not inside[i]:
            reasons.append(
                f"board not inside the image with {c.margin_px:g} px margin under every placement"
            )
        elif not facing[i]:
            reasons.append(f"board more oblique than {c.max_obliqueness_deg:g} deg")
        elif not focus[i]:
            reasons.append("board outside the depth of field")
        else:
            reasons.append("")
    return Visibility(ok, in_limits, margin, obl, focus, tuple(reasons))


@dataclass(frozen=True)
class PlacementMargin:
    """The placement uncertainty the constraints were checked under, and where it came from.

    Attributes:
        placement_m: Translation per axis, m. placement_deg: rotation per axis, deg.
        source_m, source_deg: ``"given"``, ``"rough"`` (the default for a placement measured
            by hand), ``"covariance"`` (n_sigma board-pose sigmas) or ``"floor"`` (the
            covariance's value was below the floor).
        board_sigma_m: Worst-direction std of the board centre's position in {C} over the
            candidates, m (None without a covariance).
        board_sigma_deg: Worst-direction std of the board's rotation, deg (None likewise).
        n_sigma, floor_m, floor_deg: The rule's constants.
    """

    placement_m: float
    placement_deg: float
    source_m: str
    source_deg: str
    board_sigma_m: float | None = None
    board_sigma_deg: float | None = None
    n_sigma: float = PLACEMENT_N_SIGMA
    floor_m: float = PLACEMENT_FLOOR_M
    floor_deg: float = PLACEMENT_FLOOR_DEG

    def describe(self) -> str:
        """One line: the margin and why."""
        text = f"placement margin +-{self.placement_m * 1e3:.3g} mm / {self.placement_deg:.3g} deg"

        def why(source: str) -> str:
            if source == "given":
                return "given"
            if source == "rough":
                return "the default for a placement measured by hand"
            return (
                f"{self.n_sigma:g} sigma of the board pose in the camera frame from the first "
                f"calibration's covariance, {self.n_sigma * self.board_sigma_m * 1e3:.2g} mm / "
                f"{self.n_sigma * self.board_sigma_deg:.2g} deg, floored at "
                f"{self.floor_m * 1e3:g} mm / {self.floor_deg:g} deg"
            )

        a, b = why(self.source_m), why(self.source_deg)
        return f"{text} ({a})" if a == b else f"{text} (mm: {a}; deg: {b})"

    def to_json_dict(self) -> dict:
        """The ``--json`` entry (lengths in mm, angles in deg)."""
        return {
            "mm": self.placement_m * 1e3,
            "deg": self.placement_deg,
            "source_mm": self.source_m,
            "source_deg": self.source_deg,
            "board_sigma_mm": None if self.board_sigma_m is None else self.board_sigma_m * 1e3,
            "board_sigma_deg": self.board_sigma_deg,
            "n_sigma": self.n_sigma,
            "floor_mm": self.floor_m * 1e3,
            "floor_deg": self.floor_deg,
            "text": self.describe(),
        }


def board_pose_sigma(
    scene: PlanningScene, joints: np.ndarray, covariance: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Worst-direction std of the board pose in the camera frame at joint poses (N, J).

    The perturbation of T_C_T is taken as (d p_c, d phi): the displacement of the board's
    centre in {C} and the board's rotation (left, in {C}), first order in the unknowns.

    Args:
        scene: The set-up (its placement and parameters are the linearisation point).
        joints: Joint poses (N, J), rad or m.
        covariance: Covariance of the scene's unknowns (free parameters, then the 12 pose
            tangents [dt; dr] body frame), SI. Shape (n, n).

    Returns:
        (sigma_t (N,) m, sigma_r (N,) rad): square roots of the largest eigenvalue of the
        covariance of d p_c and of d phi.
    """
    q = np.asarray(joints, dtype=float).reshape(-1, len(scene.mechanism.joint_names))
    X, Y = np.asarray(scene.T_cam_base), np.asarray(scene.T_M_target)
    T_base_M, J = free_model(scene).pose_and_jacobian(np.asarray(scene.params)[scene.free], q)
    D_err, D_cb, D_mt = residual_jacobians(X, T_base_M, Y, J)
    A = np.concatenate([D_err, np.broadcast_to(D_cb, D_err.shape[:-1] + (6,)), D_mt], axis=-1)
    R_ct = (X @ T_base_M @ Y)[:, :3, :3]
    centre = scene.target.centre
    G = np.tile(np.eye(6), (len(q), 1, 1))
    G[:, :3, 3:] = -skew(R_ct @ centre)  # d p_c = d t + d phi x (R c)
    B = G @ A
    C = B @ np.asarray(covariance, dtype=float) @ np.swapaxes(B, -1, -2)
    top = lambda S: np.sqrt(np.maximum(np.linalg.eigvalsh(S)[..., -1], 0.0))  # noqa: E731
    return top(C[:, :3, :3]), top(C[:, 3:, 3:])


def resolve_placement(
    scene: PlanningScene, c: Constraints, joints: np.ndarray
) -> tuple[Constraints, PlacementMargin]:
    """The constraints with their placement uncertainty set, and the margin used.

    Given values (``c.placement_m``, ``c.placement_deg``) are kept. A value left None comes
    from a first calibration's covariance when the scene has one (:meth:`PlanningScene.
    known_covariance`), as :data:`PLACEMENT_N_SIGMA` times the worst direction of
    :func:`board_pose_sigma` over ``joints`` (those within the limits), at least the floor;
    else it is the rough default (see the module docstring).

    Args:
        scene: The set-up. c: The constraints. joints: The candidate poses (N, J).
    """
    unset = c.placement_m is None or c.placement_deg is None
    cov = scene.known_covariance() if unset else None
    sig_t = sig_r = None
    if cov is not None:
        q = np.asarray(joints, dtype=float).reshape(-1, len(scene.mechanism.joint_names))
        q = q[np.asarray(scene.mechanism.within_limits(q), dtype=bool)]
        if len(q):
            st, sr = board_pose_sigma(scene, q, cov)
            sig_t, sig_r = float(st.max()), math.degrees(float(sr.max()))
        else:
            sig_t, sig_r = 0.0, 0.0

    def pick(given, sigma, floor, rough):
        if given is not None:
            return float(given), "given"
        if sigma is None:
            return rough, "rough"
        v = PLACEMENT_N_SIGMA * sigma
        return (v, "covariance") if v >= floor else (floor, "floor")

    m, src_m = pick(c.placement_m, sig_t, PLACEMENT_FLOOR_M, ROUGH_PLACEMENT_M)
    d, src_d = pick(c.placement_deg, sig_r, PLACEMENT_FLOOR_DEG, ROUGH_PLACEMENT_DEG)
    margin = PlacementMargin(m, d, src_m, src_d, sig_t, sig_r)
    return replace(c, placement_m=m, placement_deg=d), margin
