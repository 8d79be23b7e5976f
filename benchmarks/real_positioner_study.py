"""Reference study of the real two-axis positioner (numpy / scipy only, no calibration layer).

Data: ``tests/data/real_positioner`` (103 rows, joints q1, q2 in rad, measured T_C_T; the noise
is not published). Observation model (SPEC §1.3 with the serial chain of §5.1):

    T_C_T(k) = T_C_0 · T_0_M(q_k; dlambda) · T_M_T

The package's :class:`~spherical_calib.kinematics.serial.SerialChain` gives T_0_M; everything
else here (initialisation, residual, Jacobian, least squares, noise estimation, identifiability)
is written afresh so that the package's calibration can be compared with it.

Steps:

1. **Initialisation** — hand-eye with a fixed camera: for pose pairs (k, l),
   A = T_C_T(k) T_C_T(l)^-1 = X B X^-1 with X = T_C_0 and B = T_0_M(k) T_0_M(l)^-1 from the
   nominal chain; the rotation axes satisfy axis(A) = R_X axis(B) (Kabsch over all pairs), then
   (R_A - I) t_X = R_X t_B - t_A in least squares; T_M_T is the chordal mean of
   T_0_M(k)^-1 T_C_0^-1 T_C_T(k).
2. **Residual** r_k = [(t_pred - t_meas) / sigma_t ; Log(R_pred R_meas^T) / sigma_r] (camera
   frame), minimised by ``scipy.optimize.least_squares`` (finite-difference Jacobian) over the
   free parameters and body-frame increments of the two poses (T = T0 (Exp(dr), t0 + R0 dt)).
3. **Noise** — two variance components (translation, rotation) by Helmert / Förstner variance
   component estimation: sigma_g^2 = e_g^T e_g / r_g with the redundancy
   r_g = n_g - trace(H_gg), H the hat matrix of the whitened problem; refit until the ratio
   sigma_t / sigma_r settles. Without it the relative weight of millimetres and milliradians
   would be a guess.
4. **Identifiability** — the whitened stacked Jacobian over all 8 parameters and the 12 pose
   tangents (central differences), columns in mm / mrad. Its SVD gives the rank; for each
   parameter, the part of its column the 12 pose columns (and the other parameters) cannot
   explain, and the least-squares combination that explains it (what it is absorbed by).
5. **Validation** — fit on one subset of rows, predict the others: position error = distance
   between predicted and measured target origins (mm), rotation error = angle of
   R_pred R_meas^T (deg); means over the held-out rows. (a) the nominal chain with both poses
   re-fitted; (b) the identifiable parameters estimated as well.

Splits. The rows are a grid, 13 q1 values (-30..30 deg by 5) x 8 q2 values (by 45 deg, the last
two blocks shifted by 22.5 deg), in blocks of 8 rows per q1 value. So

- ``alternate`` (even rows calibrate, odd rows validate) and its mirror ``alternate-odd`` split
  by q2: calibration sees q2 = 0, 90, 180, 270 deg and validation 45, 135, 225, 315 deg (in 11
  of 13 blocks). It tests interpolation in q2 across a 45 deg gap, the harshest interleaved
  split because the residuals have a q2-periodic part the D-H model cannot represent (see the
  residual table);
- ``checkerboard`` (row parity flipped on every other q1 block) and its mirror: both halves see
  every q1 and every q2 value, validation points are the grid neighbours of calibration points;
- ``halves`` (first vs second half, q1 < 0 vs q1 >= 0 roughly) tests extrapolation in q1;
- ``random``: R random half splits (seeded); mean, spread and how many meet the targets. The
  least arbitrary figure, given here so that no single split is picked for its result.

6. **Simulated check** of this pipeline: the same fits on simulated data of known truth (new
   device, placement and noise per draw, at the estimated noise): the estimates land within
   their sigmas, the variance components recover the noise, and the held-out errors of an exact
   model on the ``alternate`` split give the noise floor to compare the real figures with.

Run: ``python benchmarks/real_positioner_study.py [--random R] [--simulate D]`` (about a minute
with the defaults on a busy 2-core machine). Prints tables; asserts nothing.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from spherical_calib.kinematics.mechanism import load_mechanism
from spherical_calib.kinematics.serial import SerialChain

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "real_positioner"
POSE_TANGENT = ("tx", "ty", "tz", "rx", "ry", "rz")
#: Targets of the issue: held-out mean errors and the gain of (b) over (a).
TARGET_POSITION_MM = 0.40
TARGET_ROTATION_DEG = 0.05
TARGET_GAIN = 0.05


# ------------------------------------------------------------------------------------ data
def load(path: Path = DATA) -> tuple[SerialChain, np.ndarray, np.ndarray]:
    """(chain, joints (N, 2) rad, T_C_T (N, 4, 4) m) from a data folder."""
    chain = load_mechanism(path / "mechanism.toml")
    raw = np.loadtxt(path / "observations.csv", delimiter=",", skiprows=1)
    q, t, quat_wxyz = raw[:, :2], raw[:, 2:5], raw[:, 5:9]
    T = np.tile(np.eye(4), (len(raw), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(quat_wxyz, scalar_first=True).as_matrix()
    T[:, :3, 3] = t
    return chain, q, T


def inverse(T: np.ndarray) -> np.ndarray:
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def retract(T0: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Body-frame increment [dt; dr]: R = R0 Exp(dr), t = t0 + R0 dt."""
    T = T0.copy()
    T[:3, :3] = T0[:3, :3] @ Rotation.from_rotvec(xi[3:]).as_matrix()
    T[:3, 3] = T0[:3, 3] + T0[:3, :3] @ xi[:3]
    return T


def errors(T_pred: np.ndarray, T_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (N,) m and rotation error angle (N,) rad."""
    dp = np.linalg.norm(T_pred[:, :3, 3] - T_meas[:, :3, 3], axis=-1)
    dR = T_pred[:, :3, :3] @ np.swapaxes(T_meas[:, :3, :3], 1, 2)
    return dp, np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=-1)


# ------------------------------------------------------------------------------------ init
def hand_eye(chain: SerialChain, q: np.ndarray, T_meas: np.ndarray):
    """Closed-form T_C_0 and T_M_T (4, 4) from the nominal chain (see the module docstring)."""
    T_0M = chain.platform_pose(None, q)
    k, l = np.triu_indices(len(q), 1)
    A = T_meas[k] @ inverse(T_meas[l])
    B = T_0M[k] @ inverse(T_0M[l])
    a = Rotation.from_matrix(A[:, :3, :3]).as_rotvec()
    b = Rotation.from_matrix(B[:, :3, :3]).as_rotvec()
    use = np.linalg.norm(b, axis=-1) > np.radians(10.0)
    R_X, _ = Rotation.align_vectors(a[use], b[use])
    R_X = R_X.as_matrix()
    M = (A[use, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,nj->ni", R_X, B[use, :3, 3]) - A[use, :3, 3]).reshape(-1)
    t_X = np.linalg.lstsq(M, rhs, rcond=None)[0]
    T_C0 = np.eye(4)
    T_C0[:3, :3], T_C0[:3, 3] = R_X, t_X
    T_MT_k = inverse(T_0M) @ inverse(T_C0) @ T_meas
    T_MT = np.eye(4)
    T_MT[:3, :3] = Rotation.from_matrix(T_MT_k[:, :3, :3]).mean().as_matrix()
    T_MT[:3, 3] = T_MT_k[:, :3, 3].mean(axis=0)
    return T_C0, T_MT


# ------------------------------------------------------------------------------------ fit
@dataclass
class Fit:
    """A least-squares fit of the observation model.

    Attributes:
        free: Names of the estimated chain parameters.
        params: All chain parameters (P,), rad / m (held ones zero).
        T_C0, T_MT: Estimated poses (4, 4).
        sigma_t_m, sigma_r_rad: Variance-component noise estimates.
        cov: Covariance of [free params, T_C0 tangent, T_MT tangent] (scaled by the estimated
            noise). Shape (F + 12, F + 12).
        residual: Raw residuals (N, 6), [m; rad].
        iterations: Outer variance-component iterations.
    """

    free: tuple[str, ...]
    params: np.ndarray
    T_C0: np.ndarray
    T_MT: np.ndarray
    sigma_t_m: float
    sigma_r_rad: float
    cov: np.ndarray
    residual: np.ndarray
    iterations: int

    def predict(self, chain: SerialChain, q: np.ndarray) -> np.ndarray:
        return self.T_C0 @ chain.platform_pose(self.params, q) @ self.T_MT


def _unpack(chain, free_idx, x, T_C0, T_MT):
    params = np.zeros(chain.n_params)
    params[free_idx] = x[: len(free_idx)]
    f = len(free_idx)
    return params, retract(T_C0, x[f : f + 6]), retract(T_MT, x[f + 6 : f + 12])


def raw_residual(chain, free_idx, x, T_C0, T_MT, q, T_meas) -> np.ndarray:
    """[t_pred - t_meas; Log(R_pred R_meas^T)] (N, 6), camera frame, m and rad."""
    params, Tc, Tm = _unpack(chain, free_idx, x, T_C0, T_MT)
    T_pred = Tc @ chain.platform_pose(params, q) @ Tm
    dR = T_pred[:, :3, :3] @ np.swapaxes(T_meas[:, :3, :3], 1, 2)
    return np.hstack([T_pred[:, :3, 3] - T_meas[:, :3, 3], Rotation.from_matrix(dR).as_rotvec()])


def fit(
    chain: SerialChain,
    free: tuple[str, ...],
    q: np.ndarray,
    T_meas: np.ndarray,
    init: tuple[np.ndarray, np.ndarray],
    sigma_t_m: float = 1e-3,
    sigma_r_rad: float = 1e-3,
    max_outer: int = 30,
) -> Fit:
    """Weighted least squares with two variance components (translation, rotation).

    Args:
        chain: Nominal chain. free: Names of the parameters to estimate (the rest held at 0).
        q: Joints (N, 2). T_meas: Measured T_C_T (N, 4, 4). init: (T_C0, T_MT) start.
        sigma_t_m, sigma_r_rad: Starting noise levels (only their ratio matters at first).
    """
    free_idx = np.array([chain.parameter_names.index(n) for n in free], dtype=int)
    F = len(free_idx)
    T_C0, T_MT = init
    p_free = np.zeros(F)

    def whitened(x, T_C0, T_MT, sigma_t_m, sigma_r_rad):
        w = np.array([1 / sigma_t_m] * 3 + [1 / sigma_r_rad] * 3)
        return (raw_residual(chain, free_idx, x, T_C0, T_MT, q, T_meas) * w).ravel()

    iterations = 0
    for iterations in range(1, max_outer + 1):  # noqa: B007 (reported in the Fit)
        args = (T_C0, T_MT, sigma_t_m, sigma_r_rad)
        x0 = np.concatenate([p_free, np.zeros(12)])
        sol = least_squares(whitened, x0, args=args, method="lm", x_scale="jac",
                            xtol=1e-14, ftol=1e-14, gtol=1e-14)  # fmt: skip
        params, T_C0, T_MT = _unpack(chain, free_idx, sol.x, T_C0, T_MT)
        p_free = params[free_idx]
        x_c = np.concatenate([p_free, np.zeros(12)])
        args = (T_C0, T_MT, sigma_t_m, sigma_r_rad)
        A = numerical_jacobian(lambda x, a=args: whitened(x, *a), x_c)
        hat_diag = np.einsum("ij,ji->i", A, np.linalg.pinv(A, rcond=1e-7))  # diag of A A^+
        e = raw_residual(chain, free_idx, x_c, T_C0, T_MT, q, T_meas)
        redundancy = (1.0 - hat_diag).reshape(-1, 6)
        new_t = float(np.sqrt(np.sum(e[:, :3] ** 2) / np.sum(redundancy[:, :3])))
        new_r = float(np.sqrt(np.sum(e[:, 3:] ** 2) / np.sum(redundancy[:, 3:])))
        settled = abs(np.log((new_t / new_r) / (sigma_t_m / sigma_r_rad))) < 1e-8
        sigma_t_m, sigma_r_rad = new_t, new_r
        if settled:
            break
    args = (T_C0, T_MT, sigma_t_m, sigma_r_rad)
    x_c = np.concatenate([p_free, np.zeros(12)])
    A = numerical_jacobian(lambda x: whitened(x, *args), x_c)
    cov = np.linalg.pinv(A.T @ A, rcond=1e-14)
    e = raw_residual(chain, free_idx, x_c, T_C0, T_MT, q, T_meas)
    return Fit(free, params, T_C0, T_MT, sigma_t_m, sigma_r_rad, cov, e, iterations)


def numerical_jacobian(fun, x: np.ndarray, h: float = 1e-7) -> np.ndarray:
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = h
        cols.append((fun(x + d) - fun(x - d)) / (2 * h))
    return np.array(cols).T


# ---------------------------------------------------------------------------- identifiability
@dataclass
class Identifiability:
    """Identifiability of the chain parameters beside the two free poses.

    Attributes:
        names: Parameter names, then ``T_cam_base.*`` and ``T_M_target.*`` (20).
        singular_values: Of the whitened Jacobian with columns in mm / mrad, descending.
        rank: Numerical rank (relative threshold ``rcond``).
        unexplained: Per parameter, the fraction of its (scaled) column that the 12 pose columns
            cannot explain, ||a - P c|| / ||a||. Shape (P,).
        absorbed_by: Per parameter, the largest terms of the least-squares combination of the
            pose columns (and, for the rest, of the other parameters) that reproduces it.
        identifiable: Names kept.
    """

    names: tuple[str, ...]
    singular_values: np.ndarray
    rank: int
    unexplained: np.ndarray
    absorbed_by: dict[str, str]
    identifiable: tuple[str, ...]


def _terms(coef: np.ndarray, names, rel: float = 0.1) -> str:
    order = np.argsort(-np.abs(coef))
    top = np.max(np.abs(coef))
    return " ".join(f"{coef[i]:+.3g}*{names[i]}" for i in order if abs(coef[i]) >= rel * top)


def identifiability(A: np.ndarray, chain: SerialChain, rcond: float = 1e-6) -> Identifiability:
    """Rank, absorption and collinearity from the whitened Jacobian A (rows, P + 12), SI units.

    Method: scale the columns to mm / mrad; SVD for the rank; regress each parameter column on
    the 12 pose columns (the poses are always estimated); the parameters whose columns the poses
    do not explain are then taken greedily (largest unexplained part first) and a candidate
    whose residual column the already-kept parameters explain is collinear with them.
    """
    P = chain.n_params
    names = (
        chain.parameter_names
        + tuple(f"T_cam_base.{c}" for c in POSE_TANGENT)
        + tuple(f"T_M_target.{c}" for c in POSE_TANGENT)
    )
    As = A * 1e-3  # every column to mm or mrad (both 1e-3 of the SI unit)
    s = np.linalg.svd(As, compute_uv=False)
    rank = int(np.sum(s > rcond * s[0]))
    poses = As[:, P:]
    Q, _ = np.linalg.qr(poses)
    unexplained = np.zeros(P)
    absorbed: dict[str, str] = {}
    resid = np.zeros((As.shape[0], P))
    for j in range(P):
        a = As[:, j]
        c = np.linalg.lstsq(poses, a, rcond=None)[0]
        resid[:, j] = a - Q @ (Q.T @ a)
        unexplained[j] = np.linalg.norm(resid[:, j]) / np.linalg.norm(a)
        if unexplained[j] < rcond**0.5:
            absorbed[names[j]] = "absorbed by " + _terms(c, names[P:])
    kept: list[int] = []
    for j in np.argsort(-unexplained):
        if names[j] in absorbed:
            continue
        r = resid[:, j]
        if kept:
            K = resid[:, kept]
            c = np.linalg.lstsq(K, r, rcond=None)[0]
            left = np.linalg.norm(r - K @ c) / np.linalg.norm(As[:, j])
            if left < rcond**0.5:
                absorbed[names[j]] = "collinear with " + _terms(c, [names[k] for k in kept])
                continue
        kept.append(int(j))
    ident = tuple(n for i, n in enumerate(chain.parameter_names) if i in kept)
    return Identifiability(names, s, rank, unexplained, absorbed, ident)


# ------------------------------------------------------------------------------------ main
def _checkerboard(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row parity flipped on every other block of 8 rows (one q1 value each)."""
    calib = (np.arange(n) + np.arange(n) // 8) % 2 == 0
    return calib, ~calib


SPLITS = {
    "alternate": lambda n: (np.arange(n) % 2 == 0, np.arange(n) % 2 == 1),
    "alternate-odd": lambda n: (np.arange(n) % 2 == 1, np.arange(n) % 2 == 0),
    "checkerboard": _checkerboard,
    "checkerboard-odd": lambda n: _checkerboard(n)[::-1],
    "halves": lambda n: (np.arange(n) < n // 2, np.arange(n) >= n // 2),
}


def held_out(chain, free, q, T, calib, valid) -> tuple[Fit, float, float]:
    """Fit on ``calib`` rows; mean position (mm) and rotation (deg) errors on ``valid`` rows."""
    init = hand_eye(chain, q[calib], T[calib])
    f = fit(chain, free, q[calib], T[calib], init)
    dp, dr = errors(f.predict(chain, q[valid]), T[valid])
    return f, float(dp.mean() * 1e3), float(np.degrees(dr.mean()))


def main(
    splits: tuple[str, ...] = tuple(SPLITS), n_random: int = 40, seed: int = 0, n_sim: int = 20
) -> dict:
    """Print the study's tables; return its figures."""
    chain, q, T = load()
    n = len(q)
    out: dict = {}
    print(f"Real two-axis positioner: {n} rows, joints q1 in "
          f"[{np.degrees(q[:, 0].min()):.1f}, {np.degrees(q[:, 0].max()):.1f}] deg, q2 in "
          f"[{np.degrees(q[:, 1].min()):.1f}, {np.degrees(q[:, 1].max()):.1f}] deg")  # fmt: skip

    # --- all rows: nominal fit, identifiability at it
    init = hand_eye(chain, q, T)
    dp0, dr0 = errors(init[0] @ chain.platform_pose(None, q) @ init[1], T)
    print(f"hand-eye start (nominal chain): mean position error {dp0.mean() * 1e3:.2f} mm, "
          f"rotation {np.degrees(dr0.mean()):.3f} deg")  # fmt: skip
    fa = fit(chain, (), q, T, init)
    all_names = chain.parameter_names
    args = (fa.T_C0, fa.T_MT)
    w = np.array([1 / fa.sigma_t_m] * 3 + [1 / fa.sigma_r_rad] * 3)
    idx = np.arange(chain.n_params)

    def wres(x):
        return (raw_residual(chain, idx, x, *args, q, T) * w).ravel()

    A = numerical_jacobian(wres, np.zeros(chain.n_params + 12))
    ident = identifiability(A, chain)
    out["identifiable"] = ident.identifiable
    print("\nIdentifiability (whitened stacked Jacobian over 8 parameters + 12 pose tangents, "
          "columns in mm / mrad,\n  at the nominal fit on all rows):")  # fmt: skip
    print(
        f"  rank {ident.rank} of {len(ident.names)}; singular values: "
        + " ".join(f"{x:.3g}" for x in ident.singular_values)
    )
    print(f"  {'parameter':<9} {'unexplained by poses':>21}  verdict")
    for j, name in enumerate(all_names):
        verdict = ident.absorbed_by.get(name, "identifiable")
        print(f"  {name:<9} {ident.unexplained[j]:21.3e}  {verdict}")
    print(f"  identifiable: {', '.join(ident.identifiable)}")

    # --- all rows: (a) nominal, (b) identifiable, (c) all eight (rank deficient) for the check
    fb = fit(chain, ident.identifiable, q, T, init)
    fc = fit(chain, all_names, q, T, init)
    print("\nFits on all rows (variance components from the residuals):")
    print(f"  {'model':<28} {'sigma_t mm':>10} {'sigma_r mdeg':>12} {'rms t mm':>9} "
          f"{'rms r mdeg':>10} {'outer it':>8}")  # fmt: skip
    for label, f in (("(a) nominal chain", fa), ("(b) + " + ", ".join(fb.free), fb),
                     ("(c) all 8 (rank deficient)", fc)):  # fmt: skip
        rms_t = np.sqrt(np.mean(np.sum(f.residual[:, :3] ** 2, axis=1))) * 1e3
        rms_r = np.degrees(np.sqrt(np.mean(np.sum(f.residual[:, 3:] ** 2, axis=1)))) * 1e3
        print(f"  {label:<28} {f.sigma_t_m * 1e3:10.4f} {np.degrees(f.sigma_r_rad) * 1e3:12.3f} "
              f"{rms_t:9.4f} {rms_r:10.3f} {f.iterations:8d}")  # fmt: skip
    for name in fb.free:
        i = fb.free.index(name)
        j = all_names.index(name)
        is_len = chain.parameter_is_length[j]
        v, s = fb.params[j], np.sqrt(fb.cov[i, i])
        txt = f"{v * 1e3:+.4f} ± {s * 1e3:.4f} mm" if is_len else (
            f"{np.degrees(v) * 1e3:+.2f} ± {np.degrees(s) * 1e3:.2f} mdeg")  # fmt: skip
        print(f"  (b) {name} = {txt}")
    out["sigma_t_mm"] = fb.sigma_t_m * 1e3
    out["sigma_r_deg"] = float(np.degrees(fb.sigma_r_rad))

    # --- held-out validation
    print("\nHeld-out validation (fit on the calibration rows, mean errors on the others):")
    head = ("(a) pos mm", "(a) rot deg", "(b) pos mm", "(b) rot deg")
    print(f"  {'split':<16} {'rows':>7}" + "".join(f" {h:>12}" for h in head) + f" {'gain':>8}"
          f"  targets: (b) <= {TARGET_POSITION_MM} mm, <= {TARGET_ROTATION_DEG} deg, "
          f"gain >= {TARGET_GAIN:.0%}")  # fmt: skip

    def line(label, rows, figures, gain, note):
        cells = "".join(f" {x:>12}" if isinstance(x, str) else f" {x:12.4f}" for x in figures)
        g = gain if isinstance(gain, str) else f"{gain:.1%}"
        print(f"  {label:<16} {rows:>7}{cells} {g:>8}  {note}")

    for split in splits:
        calib, valid = SPLITS[split](n)
        _, pa, ra = held_out(chain, (), q, T, calib, valid)
        _, pb, rb = held_out(chain, ident.identifiable, q, T, calib, valid)
        gain = (pa - pb) / pa
        met = pb <= TARGET_POSITION_MM and rb <= TARGET_ROTATION_DEG and gain >= TARGET_GAIN
        out[split] = {"a_pos_mm": pa, "a_rot_deg": ra, "b_pos_mm": pb, "b_rot_deg": rb,
                      "gain": gain, "met": met}  # fmt: skip
        line(split, f"{calib.sum()}/{valid.sum()}", (pa, ra, pb, rb), gain,
             "met" if met else "NOT met")  # fmt: skip

    # --- random half splits
    if n_random:
        rng = np.random.default_rng(seed)
        rows = []
        for _ in range(n_random):
            calib = np.zeros(n, dtype=bool)
            calib[rng.choice(n, n // 2, replace=False)] = True
            _, pa, ra = held_out(chain, (), q, T, calib, ~calib)
            _, pb, rb = held_out(chain, ident.identifiable, q, T, calib, ~calib)
            rows.append((pa, ra, pb, rb, (pa - pb) / pa))
        r = np.array(rows)
        met = (r[:, 2] <= TARGET_POSITION_MM) & (r[:, 3] <= TARGET_ROTATION_DEG) & (
            r[:, 4] >= TARGET_GAIN)  # fmt: skip
        lo, hi, mean = np.percentile(r, 10, axis=0), np.percentile(r, 90, axis=0), r.mean(axis=0)
        label = f"random x{n_random}"
        line(
            label,
            f"{n // 2}/{n - n // 2}",
            mean[:4],
            mean[4],
            f"mean; met in {met.sum()}/{n_random}",
        )
        line("", "", [f"{a:.3f}-{b:.3f}" for a, b in zip(lo[:4], hi[:4], strict=True)],
             f"{lo[4]:.0%}-{hi[4]:.0%}", "10th-90th percentile")  # fmt: skip
        out["random"] = {"mean": mean.tolist(), "p10": lo.tolist(), "p90": hi.tolist(),
                         "met": int(met.sum()), "n": n_random}  # fmt: skip

    # --- residual structure of (b) on all rows: per q2 value
    e = fb.residual
    q2_class = np.round(np.degrees(q[:, 1]) / 45.0).astype(int) % 8
    print("\nResiduals of (b) on all rows by q2 (main classes; mean translation residual, mm,"
          " camera frame):")  # fmt: skip
    print(f"  {'q2 deg':>6} {'rows':>4} {'|mean| mm':>9} {'noise-only rms mm':>18}")
    for c in range(8):
        m = q2_class == c
        mean_t = np.linalg.norm(e[m, :3].mean(axis=0)) * 1e3
        noise_rms = fb.sigma_t_m * 1e3 * np.sqrt(3 / m.sum())
        print(f"  {45 * c:6d} {m.sum():4d} {mean_t:9.3f} {noise_rms:18.3f}")
    dp_in, dr_in = np.linalg.norm(e[:, :3], axis=1), np.linalg.norm(e[:, 3:], axis=1)
    print(f"  in-sample mean errors of (b): position {dp_in.mean() * 1e3:.3f} mm, rotation "
          f"{np.degrees(dr_in.mean()):.4f} deg (noise-only expectation for isotropic noise: "
          f"{np.sqrt(8 / np.pi) * fb.sigma_t_m * 1e3:.3f} mm, "
          f"{np.degrees(np.sqrt(8 / np.pi) * fb.sigma_r_rad):.4f} deg)")  # fmt: skip
    if n_sim:
        out["simulated"] = simulated_check(chain, q, fb, n_sim, seed + 1)
    return out


def simulated_check(chain, q, reference: Fit, n_draws: int = 20, seed: int = 1) -> dict:
    """The same pipeline on simulated data of known truth (the D-H model exact, isotropic noise).

    Per draw a new device and placement: dalpha1 ~ U(+-50 mdeg), da1 ~ U(+-1 mm), both poses
    moved from ``reference``'s by U(+-10 mm, +-1 deg) per component, and new noise at
    ``reference``'s sigmas (t_meas = t + n_t, R_meas = Exp(n_r) R, camera frame). Checks that the
    fit recovers the truth within its sigmas, that the variance components recover the noise,
    and what held-out errors an exact model gives on the ``alternate`` split (the noise floor).
    """
    rng = np.random.default_rng(seed)
    free = ("dalpha1", "da1")
    idx = [chain.parameter_names.index(f) for f in free]
    st, sr = reference.sigma_t_m, reference.sigma_r_rad
    z, ratio_t, ratio_r, held = [], [], [], []
    calib, valid = SPLITS["alternate"](len(q))
    for _ in range(n_draws):
        params = np.zeros(chain.n_params)
        params[idx] = rng.uniform(-1, 1, 2) * [np.radians(0.05), 1e-3]
        poses = [retract(T0, rng.uniform(-1, 1, 6) * np.repeat([0.01, np.radians(1.0)], 3))
                 for T0 in (reference.T_C0, reference.T_MT)]  # fmt: skip
        T = poses[0] @ chain.platform_pose(params, q) @ poses[1]
        T[:, :3, 3] += rng.normal(0.0, st, (len(q), 3))
        T[:, :3, :3] = (
            Rotation.from_rotvec(rng.normal(0.0, sr, (len(q), 3))).as_matrix() @ T[:, :3, :3]
        )
        f = fit(chain, free, q, T, hand_eye(chain, q, T))
        z.append((f.params[idx] - params[idx]) / np.sqrt(np.diag(f.cov)[:2]))
        ratio_t.append(f.sigma_t_m / st)
        ratio_r.append(f.sigma_r_rad / sr)
        _, pa, ra = held_out(chain, (), q, T, calib, valid)
        _, pb, rb = held_out(chain, free, q, T, calib, valid)
        held.append((pa, ra, pb, rb))
    z, held = np.array(z), np.array(held)
    print(f"\nSimulated check ({n_draws} draws, exact D-H model, isotropic noise sigma_t = "
          f"{st * 1e3:.4f} mm, sigma_r = {np.degrees(sr) * 1e3:.2f} mdeg, new device and "
          f"placement per draw):")  # fmt: skip
    for k, name in enumerate(free):
        zk = z[:, k]
        print(f"  (estimate - truth) / sigma of {name}: mean {zk.mean():+.2f}, std "
              f"{zk.std(ddof=1):.2f}  (expect 0 +- {1 / np.sqrt(n_draws):.2f}, 1)")  # fmt: skip
    print(f"  estimated / true sigma_t: {np.mean(ratio_t):.3f} +- {np.std(ratio_t, ddof=1):.3f}; "
          f"sigma_r: {np.mean(ratio_r):.3f} +- {np.std(ratio_r, ddof=1):.3f}")  # fmt: skip
    m = held.mean(axis=0)
    print(f"  held-out (alternate split), mean over draws: (a) {m[0]:.4f} mm {m[1]:.4f} deg; "
          f"(b) {m[2]:.4f} mm {m[3]:.4f} deg")  # fmt: skip
    return {"z_mean": z.mean(axis=0).tolist(), "z_std": z.std(axis=0, ddof=1).tolist(),
            "sigma_t_ratio": float(np.mean(ratio_t)), "sigma_r_ratio": float(np.mean(ratio_r)),
            "held_out_alternate": m.tolist()}  # fmt: skip


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=tuple(SPLITS), action="append",
                    help="validation split(s) to run (default: all)")  # fmt: skip
    ap.add_argument("--random", type=int, default=40, help="random half splits (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--simulate", type=int, default=20,
                    help="draws of the simulated check of the pipeline (0: none)")  # fmt: skip
    a = ap.parse_args()
    main(tuple(a.split) if a.split else tuple(SPLITS), a.random, a.seed, a.simulate)
