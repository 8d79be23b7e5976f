"""What the planner knows before the pictures: camera, board, mechanism and expected placement.

A :class:`PlanningScene` holds everything the prediction needs: the camera model (camera.json),
the board (target.json), the mechanism (through the protocol of
:mod:`spherical_calib.kinematics.mechanism` only), the parameter values to linearise at (zero
errors for a new device, the estimate of a first calibration for sequential planning), the
expected placement T_cam_base, T_M_target, and optionally the information already in hand.

The unknowns are the mechanism's estimated parameters (``free``) then the 12 pose tangents,
``T_cam_base.tx .. rz`` and ``T_M_target.tx .. rz`` ([dt; dr], body frame: R = R_hat Exp(dr),
t = t_hat + R_hat dt), the order and convention of result.json's covariance (SPEC §2.3, §5.3).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.result_json import read_pose_file
from spherical_calib.kinematics.geometry import Geometry
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism
from spherical_calib.kinematics.observation import POSE_TANGENT
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.target import PlanarTarget

#: Names of the 12 pose tangents, after the mechanism parameters (result.json's order).
POSE_NAMES: tuple[str, ...] = tuple(f"T_cam_base.{c}" for c in POSE_TANGENT) + tuple(
    f"T_M_target.{c}" for c in POSE_TANGENT
)
POSE_IS_LENGTH = np.array([True] * 3 + [False] * 3 + [True] * 3 + [False] * 3)

#: Default corner noise per image axis, px (the renderer's measured ChArUco corner noise,
#: issue 10), for a target type that states none (:func:`default_sigma_px`).
DEFAULT_SIGMA_PX = 0.0185


def default_sigma_px(target: PlanarTarget) -> float:
    """The point noise to plan with when none is given: the target type's own measured figure
    (``nominal_sigma_px``), else :data:`DEFAULT_SIGMA_PX`. px per image axis."""
    sigma = target.nominal_sigma_px
    return DEFAULT_SIGMA_PX if sigma is None else float(sigma)


@dataclass(frozen=True)
class PlanningScene:
    """The set-up a plan is made for.

    Attributes:
        camera: Intrinsics and image size.
        target: The target (any type, :mod:`spherical_calib.vision.target`).
        mechanism: The device (protocol only).
        T_cam_base: Expected T_C_0 (camera from base), m. Shape (4, 4).
        T_M_target: Expected T_M_T (platform from board), m. Shape (4, 4).
        params: Mechanism parameters to linearise at (rad, m). Shape (P,).
        free: True where a parameter is estimated; fixed ones are held. Shape (P,).
        sigma_px: Corner noise std per image axis, px.
        sigma_source: Where ``sigma_px`` came from (for reports).
        prior_information: Information already known about the unknowns (free parameters then
            12 pose tangents), SI units, or None. Shape (n, n).
        prior_sigma: Gaussian priors (mean at params) on parameters: name -> std (rad or m).
        source: Where the placement came from (for reports).
    """

    camera: Camera
    target: PlanarTarget
    mechanism: Mechanism
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    params: np.ndarray
    free: np.ndarray
    sigma_px: float = DEFAULT_SIGMA_PX
    prior_information: np.ndarray | None = None
    prior_sigma: dict = field(default_factory=dict)
    source: str = "default scene"
    sigma_source: str = "default"

    def __post_init__(self) -> None:
        for name in ("T_cam_base", "T_M_target", "params", "free"):
            arr = np.array(getattr(self, name), dtype=bool if name == "free" else float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        P = self.mechanism.n_params
        if self.params.shape != (P,) or self.free.shape != (P,):
            raise ValueError(f"params and free must have shape ({P},)")
        if not (self.sigma_px > 0):
            raise InputError(f"the corner noise sigma_px must be positive, got {self.sigma_px}")
        if self.prior_information is not None:
            n = self.n_unknowns
            if np.shape(self.prior_information) != (n, n):
                raise ValueError(f"prior_information must have shape ({n}, {n})")
        unknown = sorted(set(self.prior_sigma) - set(self.mechanism.parameter_names))
        if unknown:
            raise InputError(f"prior on unknown parameter(s) {', '.join(unknown)}")
        if self.mechanism.joint_limits is None:
            raise InputError(
                f"a {self.mechanism.kind} mechanism has no joint space: there are no poses to "
                "plan pictures at"
            )

    # -- unknowns -------------------------------------------------------------------------------

    @property
    def free_names(self) -> tuple[str, ...]:
        """Names of the estimated mechanism parameters, in vector order."""
        return tuple(n for n, f in zip(self.mechanism.parameter_names, self.free, strict=True) if f)

    @property
    def unknown_names(self) -> tuple[str, ...]:
        """The free parameters, then the 12 pose tangents (result.json's covariance order)."""
        return self.free_names + POSE_NAMES

    @property
    def n_unknowns(self) -> int:
        return int(np.count_nonzero(self.free)) + 12

    @property
    def unknown_is_length(self) -> np.ndarray:
        """True where an unknown is a length (m), else an angle (rad). Shape (n,)."""
        return np.concatenate(
            [np.asarray(self.mechanism.parameter_is_length)[self.free], POSE_IS_LENGTH]
        )

    def unknown_scale(self, length_m: float = 1e-3, angle_rad: float = 1e-3) -> np.ndarray:
        """Unit of each unknown for scaling (mm for lengths, mrad for angles). Shape (n,)."""
        return np.where(self.unknown_is_length, length_m, angle_rad)

    def prior(self) -> np.ndarray:
        """Prior information over the unknowns, SI units: the given matrix plus the priors."""
        n = self.n_unknowns
        M = (
            np.zeros((n, n))
            if self.prior_information is None
            else np.array(self.prior_information, dtype=float)
        )
        names = self.unknown_names
        for name, sigma in self.prior_sigma.items():
            if name in names:
                k = names.index(name)
                M[k, k] += 1.0 / float(sigma) ** 2
        return M

    def known_covariance(self) -> np.ndarray | None:
        """Covariance of the unknowns from the information in hand (a first calibration's,
        plus any priors), SI, (n, n); None when nothing is known (no ``prior_information``:
        the placement is only as good as it was measured)."""
        if self.prior_information is None:
            return None
        s = self.unknown_scale()
        C = np.linalg.inv(self.prior() * np.outer(s, s)) * np.outer(s, s)
        return 0.5 * (C + C.T)

    # -- variants (for the set-up comparison) ---------------------------------------------------

    def with_camera_distance(self, factor: float) -> PlanningScene:
        """The camera moved along its optical axis so that its distance to the base origin O
        is ``factor`` times the current one."""
        X = np.array(self.T_cam_base)
        X[2, 3] *= factor  # O's depth in {C}; the camera stays pointed the same way
        X[:2, 3] *= factor
        return replace(self, T_cam_base=X, prior_information=None, source=self.source)

    def with_focal_length(self, factor: float) -> PlanningScene:
        """The same camera with its focal lengths scaled by ``factor``."""
        K = np.array(self.camera.K)
        K[0, 0] *= factor
        K[1, 1] *= factor
        cam = Camera(self.camera.image_size, K, self.camera.dist)
        return replace(self, camera=cam, prior_information=None)

    def with_square_length(self, factor: float) -> PlanningScene:
        """The board printed ``factor`` times larger (same squares or dots), its centre kept in
        place."""
        t = self.target
        new = t.scaled(factor)
        Y = np.array(self.T_M_target)
        Y[:3, 3] += Y[:3, :3] @ (t.centre - new.centre)
        return replace(self, target=new, T_M_target=Y, prior_information=None)


def scene_at(
    camera: Camera,
    target: PlanarTarget,
    mechanism: Mechanism,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    sigma_px: float = DEFAULT_SIGMA_PX,
    source: str = "given placement",
) -> PlanningScene:
    """A new device (zero errors, every parameter free) at a given placement (4, 4) each."""
    P = mechanism.n_params
    return PlanningScene(camera, target, mechanism, T_cam_base, T_M_target, np.zeros(P),
                         np.ones(P, bool), sigma_px, source=source)  # fmt: skip


def default_scene(
    camera: Camera,
    target: PlanarTarget,
    mechanism: Mechanism | None = None,
    sigma_px: float = DEFAULT_SIGMA_PX,
    distance_m: float = 0.25,
) -> PlanningScene:
    """The package's default placement of the five-bar (:mod:`spherical_calib.kinematics.
    scene`): the camera ``distance_m`` from O on the home axis, the board centred on the
    platform axis.

    Raises:
        InputError: another mechanism (it has no built-in placement: give a scene.json).
    """
    mechanism = mechanism or FiveBar(Geometry.nominal())
    if mechanism.kind != "five-bar":
        raise InputError(
            f"a {mechanism.kind} mechanism has no built-in placement: give where the camera and "
            "the board are with --scene scene.json (or a first calibration with --model)"
        )
    return scene_at(camera, target, mechanism, default_T_cam_base(distance_m),
                    default_T_M_target(target.size) @ target.T_board_target, sigma_px,
                    "default scene")  # fmt: skip


def load_scene(
    path: str | os.PathLike,
    camera: Camera,
    target: PlanarTarget,
    mechanism: Mechanism | None = None,
    sigma_px: float = DEFAULT_SIGMA_PX,
) -> PlanningScene:
    """A scene from ``scene.json``: ``{"T_cam_base": {"matrix": ...}, "T_M_target": {...}}``.

    Raises:
        InputError: a missing or malformed file or pose.
    """
    path = str(path)
    X, Y = read_pose_file(path)  # validated SE(3) poses
    mechanism = mechanism or FiveBar(Geometry.nominal())
    return scene_at(camera, target, mechanism, X, Y, sigma_px, path)


def scene_from_result(
    path: str | os.PathLike,
    camera: Camera,
    target: PlanarTarget,
    mechanism: Mechanism | None = None,
    sigma_px: float | None = None,
) -> PlanningScene:
    """Sequential planning: the placement, parameters and information of a first calibration.

    The covariance of result.json (``covariance.order`` names its rows) is inverted over the
    estimated unknowns to give the prior information; parameters marked ``"fixed"`` (or with a
    zero variance) stay held. The mechanism comes from the result unless given. The corner
    noise of the next pictures is ``sigma_px`` if given, else the one the first calibration
    measured (a corner-level result's ``info.sigma_px``, the RMS over its pictures): the same
    noise as the information the prior holds, so that the two add up consistently; else
    :data:`DEFAULT_SIGMA_PX`.

    Raises:
        InputError: not a calibration result, a covariance that is not positive definite, or
            one that does not name the mechanism's parameters.
    """
    from spherical_calib.io.result_json import read_result

    path = str(path)
    model = read_result(path)  # validated: keys, SE(3) poses, a symmetric PSD covariance
    if mechanism is not None and tuple(mechanism.parameter_names) != model.parameter_names:
        raise InputError(
            f"the result is of a {model.mechanism.kind} mechanism with other parameters than "
            f"the given one",
            path,
        )
    mechanism = mechanism or model.mechanism
    if mechanism.joint_limits is None:
        raise InputError(
            f"the result is of a {mechanism.kind} mechanism, which has no joint space: there are "
            "no poses to plan pictures at",
            path,
        )
    names = mechanism.parameter_names
    cov = model.covariance
    order = list(model.covariance_names)
    free = np.array([n not in model.fixed and cov[k, k] > 0 for k, n in enumerate(names)])
    sigma_source = "given"
    if sigma_px is None:
        measured = (model.data.get("info") or {}).get("sigma_px")
        ok = isinstance(measured, (int, float)) and np.isfinite(measured) and measured > 0
        sigma_px = float(measured) if ok else default_sigma_px(target)
        sigma_source = "measured by the first calibration" if ok else "default"
    scene = PlanningScene(
        camera,
        target,
        mechanism,
        model.T_cam_base,
        model.T_M_target,
        model.parameters,
        free,
        sigma_px,
        source=path,
        sigma_source=sigma_source,
    )
    idx = [order.index(n) for n in scene.unknown_names]
    C = cov[np.ix_(idx, idx)]
    C = 0.5 * (C + C.T)
    s = scene.unknown_scale()
    Cs = C / np.outer(s, s)
    try:
        L = np.linalg.cholesky(Cs)
    except np.linalg.LinAlgError:
        raise InputError("the covariance is not positive definite", path) from None
    Linv = np.linalg.inv(L)
    prior = (Linv.T @ Linv) / np.outer(s, s)
    return replace(scene, prior_information=0.5 * (prior + prior.T))
