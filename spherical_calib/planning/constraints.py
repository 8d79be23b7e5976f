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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.camera import intrinsics_vector, pixel_from_camera_point
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.planning.scene import PlanningScene


@dataclass(frozen=True)
class Constraints:
    """What makes a pose usable (see the module docstring).

    Attributes:
        margin_px: Free image border around the board, px.
        max_obliqueness_deg: Largest angle between the board normal and the line of sight, deg.
        depth_of_field_m: (near, far) depth range, m, or None for no limit.
        placement_m: Placement uncertainty per axis, m (camera and board).
        placement_deg: Placement uncertainty per axis, deg.
        n_random: Number of extra random combined perturbations.
        seed: Seeds those.
    """

    margin_px: float = 20.0
    max_obliqueness_deg: float = 60.0
    depth_of_field_m: tuple[float, float] | None = None
    placement_m: float = 3e-3
    placement_deg: float = 0.5
    n_random: int = 8
    seed: int = 0


def placement_perturbations(c: Constraints) -> tuple[np.ndarray, np.ndarray]:
    """Perturbations of T_C_0 (left) and T_M_T (right): (K, 4, 4) each, the identity first."""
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
    """Check every constraint for joint poses (N, J) (see the module docstring)."""
    q = np.asarray(joints, dtype=float).reshape(-1, len(scene.mechanism.joint_names))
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
        # Obliqueness: board normal z_T (into the board) against the ray to its centre.
        centre = np.array([scene.target.size[0] / 2, scene.target.size[1] / 2, 0.0])
        c_C = np.einsum("knab,b->kna", T[..., :3, :3], centre) + T[..., :3, 3]
        ray = c_C / np.linalg.norm(c_C, axis=-1, keepdims=True)
        cos = np.einsum("kna,kna->kn", T[..., :3, 2], ray)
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
