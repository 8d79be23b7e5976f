"""The measurement types the calibration takes: plain arrays, no files, no cv2 (numpy only).

- :class:`Observations`: pose observations T_C_T of the target with the mechanism's joint
  readings (SPEC §2.1); :mod:`spherical_calib.io.observations` reads and writes them.
- :class:`CornerData`: the detected corners of the usable pictures, with the camera intrinsics
  and each picture's own PnP fit; :mod:`spherical_calib.io.detections` reads them from a
  DATASET's ``detections.json``.

Both live below the calibration layer so that it takes arrays and types only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

#: The five-bar's joint columns (SPEC §2.1), the default.
FIVE_BAR_JOINTS: tuple[str, ...] = ("q1", "q5")


@dataclass(frozen=True)
class Observations:
    """A set of pose observations of the target by the camera.

    Attributes:
        joints: Joint readings per row, in the columns ``joint_names`` (rad or m; for known
            platform poses the 7 pose columns). Shape (N, J).
        T_cam_target: Measured poses of the target frame {T} in the camera frame {C}, metres.
            Shape (N, 4, 4).
        sigma_t: Per-row isotropic translation noise std in m, NaN where absent. Shape (N,).
        sigma_r: Per-row isotropic rotation noise std in rad, NaN where absent. Shape (N,).
        covariance: Per-row full 6x6 covariance over [t (3), r (3)] in {C} (SPEC noise
            convention), or None. Shape (N, 6, 6).
        image: Source image per row (relative to the data set), or None.
        extra: Other columns, kept verbatim: name -> N strings.
        source: The file the observations came from, for messages.
        joint_names: The joint column names (default the five-bar's ``q1, q5``).
    """

    joints: np.ndarray
    T_cam_target: np.ndarray
    sigma_t: np.ndarray
    sigma_r: np.ndarray
    covariance: np.ndarray | None = None
    image: tuple[str, ...] | None = None
    extra: dict[str, tuple[str, ...]] = field(default_factory=dict)
    source: str = "<memory>"
    joint_names: tuple[str, ...] = FIVE_BAR_JOINTS

    def __len__(self) -> int:
        return int(self.joints.shape[0])

    @property
    def q(self) -> np.ndarray:
        """The joint readings (N, J) (the five-bar's (q1, q5) in rad)."""
        return self.joints

    def subset(self, rows: Sequence[int] | np.ndarray) -> Observations:
        """The observations at the given row indices (0-based), in that order."""
        rows = np.asarray(rows, dtype=int)
        return dataclasses.replace(
            self,
            joints=self.joints[rows],
            T_cam_target=self.T_cam_target[rows],
            sigma_t=self.sigma_t[rows],
            sigma_r=self.sigma_r[rows],
            covariance=None if self.covariance is None else self.covariance[rows],
            image=None if self.image is None else tuple(self.image[i] for i in rows),
            extra={k: tuple(v[i] for i in rows) for k, v in self.extra.items()},
        )

    @staticmethod
    def from_arrays(
        q: np.ndarray,
        T_cam_target: np.ndarray,
        sigma_t: float | np.ndarray = math.nan,
        sigma_r: float | np.ndarray = math.nan,
        covariance: np.ndarray | None = None,
        image: Sequence[str] | None = None,
        joint_names: Sequence[str] = FIVE_BAR_JOINTS,
    ) -> Observations:
        """Build from arrays (joints (N, J), T_cam_target (N, 4, 4) m), broadcasting sigmas."""
        names = tuple(joint_names)
        q = np.asarray(q, dtype=float).reshape(-1, len(names))
        n = q.shape[0]
        return Observations(
            joints=q,
            T_cam_target=np.asarray(T_cam_target, dtype=float).reshape(n, 4, 4),
            sigma_t=np.broadcast_to(np.asarray(sigma_t, dtype=float), (n,)).copy(),
            sigma_r=np.broadcast_to(np.asarray(sigma_r, dtype=float), (n,)).copy(),
            covariance=None
            if covariance is None
            else np.asarray(covariance, float).reshape(n, 6, 6),
            image=None if image is None else tuple(image),
            joint_names=names,
        )


@dataclass(frozen=True)
class CornerData:
    """Detected corners of the usable pictures, in observation-row order.

    Attributes:
        picture: Row (picture) index of each corner, grouped and increasing. Shape (C,).
        points_target: Corner positions in {T}, m. Shape (C, 3).
        pixels: Detected pixels (OpenCV convention: the centre of the top-left pixel is
            (0, 0)). Shape (C, 2).
        intrinsics: The camera as (fx, fy, cx, cy, k1, k2, p1, p2, k3) (px; see
            :mod:`factors.camera`). Shape (9,).
        image_size: (width, height) in px.
        pnp_ssr_px2: Each picture's own PnP sum of squared corner residuals, px^2, NaN where
            unknown. Shape (N,).
        n_rows: Number of pictures N.
        source: The detections file.
    """

    picture: np.ndarray
    points_target: np.ndarray
    pixels: np.ndarray
    intrinsics: np.ndarray
    image_size: tuple[int, int]
    pnp_ssr_px2: np.ndarray
    n_rows: int
    source: str = "<memory>"

    def corners_per_picture(self) -> np.ndarray:
        """Corner count M_k per picture. Shape (N,)."""
        return np.bincount(self.picture, minlength=self.n_rows)

    @property
    def pnp_dof(self) -> np.ndarray:
        """Degrees of freedom of each picture's PnP fit, 2 M_k - 6. Shape (N,)."""
        return 2 * self.corners_per_picture() - 6

    @property
    def pooled_sigma_px(self) -> float:
        """Pooled PnP estimate of the corner noise, sqrt(sum SSR_k / sum (2 M_k - 6)), px."""
        ok = np.isfinite(self.pnp_ssr_px2) & (self.pnp_dof > 0)
        dof = float(np.sum(self.pnp_dof[ok]))
        return math.sqrt(float(np.sum(self.pnp_ssr_px2[ok])) / dof) if dof > 0 else math.nan

    def subset(self, rows) -> CornerData:
        """The corners of some pictures only (0-based row indices, in that order)."""
        rows = np.asarray(rows, dtype=int)
        remap = np.full(self.n_rows, -1)
        remap[rows] = np.arange(rows.size)
        keep = np.isin(self.picture, rows)
        order = np.argsort(remap[self.picture[keep]], kind="stable")
        return dataclasses.replace(
            self,
            picture=remap[self.picture[keep]][order],
            points_target=self.points_target[keep][order],
            pixels=self.pixels[keep][order],
            pnp_ssr_px2=self.pnp_ssr_px2[rows],
            n_rows=rows.size,
        )


#: What a picture's corner noise scales with in the corner noise prior's trend (see
#: :func:`corner_noise_covariates`).
CORNER_NOISE_COVARIATES: tuple[str, ...] = ("log_cos_tilt", "log_distance_m")


def corner_noise_covariates(T_cam_target: np.ndarray) -> np.ndarray:
    """(N, 2): each picture's log cos of the board's tilt (the angle between its normal, the
    target's z axis, and the line of sight to its origin) and log of its distance (m), from
    its pose T_C_T (N, 4, 4). A tilted or distant board's corners are detected less sharply
    (foreshortened, smaller squares): the corner noise prior lets log s0^2 be linear in both."""
    T = np.asarray(T_cam_target, dtype=float).reshape(-1, 4, 4)
    t = T[:, :3, 3]
    dist = np.linalg.norm(t, axis=1)
    cos = np.abs(np.sum(T[:, :3, 2] * t, axis=1)) / dist
    return np.column_stack([np.log(np.maximum(cos, 1e-6)), np.log(dist)])


def trend_scale(s0sq: float, slopes, centre, covariates: np.ndarray) -> np.ndarray:
    """The corner noise prior's scale at each picture, s0_k^2 = s0^2 exp(slopes . (x_k -
    centre)), x_k its covariates (N, p) (:func:`corner_noise_covariates`); s0^2 for every
    picture without a trend (no slopes). Shape (N,)."""
    slopes = np.asarray(slopes, dtype=float)
    x = np.asarray(covariates, dtype=float)
    if not slopes.size:
        return np.full(len(x), float(s0sq))
    return float(s0sq) * np.exp((x - np.asarray(centre, dtype=float)) @ slopes)


@dataclass(frozen=True)
class MeasurementNoise:
    """The measurement noise a calibration used, as it applies to a new row (for predictions).

    Attributes:
        kind: ``"rows"`` (each row's own covariance or sigmas), ``"given"`` (one sigma_t,
            sigma_r for every row, from the options or the defaults), ``"estimated"`` (sigma_t,
            sigma_r estimated from the residuals, isotropic in the camera frame), ``"corners"``
            (corner level: the corner noise prior s0_px, prior_dof; a new picture's PnP
            covariance is rescaled from its own residual variance to the moderated one) or
            ``"corners given"`` (one corner sigma_px for every picture).
        sigma_t_m, sigma_r_rad: For "given" and "estimated".
        s0_px, prior_dof: For "corners" (prior_dof inf: one common variance, or the
            trend's alone).
        trend, centre: For "corners": the prior's slopes of log s0^2 on a picture's
            :func:`corner_noise_covariates`, and the covariates where the scale is s0_px
            (both empty: one scale for every picture).
        sigma_px: For "corners given".
        covariance_factor: How much more a row's pose varies than its own covariance says
            (1 + the estimated excess): at the corner level the coherent corner error, at the
            pose level the scale of the rows' given (PnP) covariances; applied to a new row's
            covariance too.
    """

    kind: str
    sigma_t_m: float = math.nan
    sigma_r_rad: float = math.nan
    s0_px: float = math.nan
    prior_dof: float = math.inf
    sigma_px: float = math.nan
    covariance_factor: float = 1.0
    trend: tuple[float, ...] = ()
    centre: tuple[float, ...] = ()

    def prior_variance_px2(self, n: int, T_cam_target: np.ndarray | None = None) -> np.ndarray:
        """The corner noise prior's scale s0_k^2 (n,) of n new pictures at their poses T_C_T
        (needed where the prior has a trend)."""
        if not self.trend:
            return np.full(n, self.s0_px**2)
        if T_cam_target is None:
            raise ValueError("the corner noise prior scales with each picture's tilt and "
                             "distance: it needs the rows' poses")  # fmt: skip
        return trend_scale(self.s0_px**2, self.trend, self.centre,
                           corner_noise_covariates(T_cam_target))  # fmt: skip

    def pose_covariance(
        self,
        n: int,
        row_covariance: np.ndarray | None = None,
        own_variance_px2: np.ndarray | None = None,
        dof: np.ndarray | None = None,
        T_cam_target: np.ndarray | None = None,
    ) -> np.ndarray:
        """The measurement covariance (n, 6, 6) over [t; r] of n new pose rows.

        Args:
            n: Rows.
            row_covariance: The rows' own covariance (n, 6, 6), e.g. from PnP.
            own_variance_px2: Each picture's own corner residual variance behind it (n,).
            dof: Its degrees of freedom, 2 M - 6 (n,).
            T_cam_target: The rows' poses (n, 4, 4), where the corner noise prior has a
                trend (:meth:`prior_variance_px2`).

        Raises:
            ValueError: the kind needs the rows' covariance (or poses) and none is given.
        """
        if self.kind in ("given", "estimated"):
            out = np.zeros((n, 6, 6))
            out[:, [0, 1, 2], [0, 1, 2]] = self.sigma_t_m**2
            out[:, [3, 4, 5], [3, 4, 5]] = self.sigma_r_rad**2
            return out
        if row_covariance is None:
            raise ValueError(f"the measurement noise ({self.kind}) needs the rows' covariance")
        cov = np.asarray(row_covariance, float).reshape(n, 6, 6)
        if self.kind == "rows" or own_variance_px2 is None:
            return self.covariance_factor * cov
        s2 = np.asarray(own_variance_px2, float)
        if self.kind == "corners given":
            target = np.full(n, self.sigma_px**2)
        elif not math.isfinite(self.prior_dof):
            target = self.prior_variance_px2(n, T_cam_target)
        else:
            nu = np.asarray(dof, float)
            s0sq = self.prior_variance_px2(n, T_cam_target)
            target = (self.prior_dof * s0sq + nu * s2) / (self.prior_dof + nu)
        return cov * (self.covariance_factor * target / s2)[:, None, None]

    def to_json_dict(self) -> dict:
        out: dict = {"kind": self.kind}
        for key in ("sigma_t_m", "sigma_r_rad", "s0_px", "sigma_px"):
            v = getattr(self, key)
            if math.isfinite(v):
                out[key] = v
        if self.kind == "corners":
            out["prior_dof"] = self.prior_dof if math.isfinite(self.prior_dof) else "inf"
        if self.kind in ("rows", "corners", "corners given"):
            out["covariance_factor"] = self.covariance_factor
        if self.trend:
            out["trend"] = {"covariates": list(CORNER_NOISE_COVARIATES),
                            "slopes": list(self.trend), "centre": list(self.centre)}  # fmt: skip
        return out

    @staticmethod
    def from_json_dict(data) -> MeasurementNoise:
        """Read the result.json form (raises KeyError / ValueError / TypeError if malformed)."""
        kind = str(data["kind"])
        needed = {"rows": (), "given": ("sigma_t_m", "sigma_r_rad"),
                  "estimated": ("sigma_t_m", "sigma_r_rad"), "corners": ("s0_px", "prior_dof"),
                  "corners given": ("sigma_px",)}  # fmt: skip
        if kind not in needed:
            raise ValueError(f"unknown measurement noise kind {kind!r}")
        missing = [k for k in needed[kind] if k not in data]
        if missing:
            raise KeyError(", ".join(missing))

        def num(key: str, default: float) -> float:
            if key not in data:
                return default
            v = data[key]
            if isinstance(v, bool) or not (v == "inf" or isinstance(v, int | float)):
                raise TypeError(f"{key} must be a number")
            v = math.inf if v == "inf" else float(v)
            if not v > 0:
                raise ValueError(f"{key} must be positive")
            return v

        trend, centre = (), ()
        if "trend" in data:
            t = data["trend"]
            if list(t["covariates"]) != list(CORNER_NOISE_COVARIATES):
                raise ValueError(f"trend covariates must be {list(CORNER_NOISE_COVARIATES)}")
            trend = tuple(float(v) for v in t["slopes"])
            centre = tuple(float(v) for v in t["centre"])
            if not (len(trend) == len(centre) == len(CORNER_NOISE_COVARIATES)
                    and all(map(math.isfinite, trend + centre))):  # fmt: skip
                raise ValueError("trend: one finite slope and centre per covariate")
        return MeasurementNoise(kind, num("sigma_t_m", math.nan), num("sigma_r_rad", math.nan),
                                num("s0_px", math.nan), num("prior_dof", math.inf),
                                num("sigma_px", math.nan), num("covariance_factor", 1.0),
                                trend, centre)  # fmt: skip


__all__ = [
    "CORNER_NOISE_COVARIATES",
    "FIVE_BAR_JOINTS",
    "CornerData",
    "MeasurementNoise",
    "Observations",
    "corner_noise_covariates",
    "trend_scale",
]
