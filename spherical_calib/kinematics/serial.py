"""Serial Denavit–Hartenberg chains (SPEC §5.1): forward kinematics and the analytic Jacobian.

A chain of n joints, base to platform, each revolute or prismatic, in the standard D-H
convention of SPEC §1.1:

    H_i = Rz(theta_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i),     T_0_M = H_1 ... H_n

so the platform {M} is D-H frame n. The reading q_i adds to theta_i (revolute) or d_i
(prismatic); each of the four constants of joint i carries an error, in the order
``dtheta{i}, dd{i}, dalpha{i}, da{i}`` for i = 1..n (radians and metres).

The Jacobian (SPEC §1.4 convention: de = [dp; dphi] in the base frame {0}, dp the change of the
origin of {M}, dphi = Log(R' R^T)) is exact and closed form. With T_0_i = H_1 ... H_i, o_i its
origin, z_i and x_i its axes, all in {0}, and p the origin of {M}:

- dtheta_i: H_i = Rz(dtheta) Rz(theta_i) ..., a rotation of the distal chain about the line
  (o_{i-1}, z_{i-1}):  dphi = z_{i-1},  dp = z_{i-1} x (p - o_{i-1});
- dd_i:     a slide along z_{i-1}:                      dphi = 0,  dp = z_{i-1};
- da_i:     Tx(a + da) = Tx(a) Tx(da), and Tx commutes with Rx(alpha), so a slide along x_i:
            dphi = 0,  dp = x_i;
- dalpha_i: H_i = ... Rx(alpha_i) Rx(dalpha), a rotation about the line (o_i, x_i):
            dphi = x_i,  dp = x_i x (p - o_i).

Each perturbation is a rigid motion of the distal links by a one-parameter subgroup, so the
rotation part is exactly linear (Log(R' R^T) = u dtheta) and the columns above are the exact
first derivatives. Batched over poses; the only Python loop runs over the n joints.

The description is kept in its file units (degrees and metres, as in the TOML) so that
:meth:`SerialChain.to_toml_dict` and :meth:`SerialChain.from_table` round-trip bit for bit
(``radians(degrees(x)) == x`` does not hold for every float); all arithmetic is in SI through
the ``*_rad`` / SI accessors.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from spherical_calib.exceptions import InputError

JOINT_TYPES = ("revolute", "prismatic")
#: Default limits of a revolute joint, degrees (a full turn). A prismatic joint has no natural
#: range, so its ``limits_m`` is required: a made-up default would put planned pictures and the
#: workspace grid of the identifiability analysis outside the real travel without a warning.
DEFAULT_REVOLUTE_LIMITS_DEG = (-180.0, 180.0)
_NUMBER_KEYS = ("theta_deg", "d_m", "a_m", "alpha_deg")
_JOINT_KEYS = frozenset(("type", "limits_deg", "limits_m") + _NUMBER_KEYS)
DEFAULT_NAME = "serial chain"


@dataclass(frozen=True)
class DHJoint:
    """One joint of a serial chain: its nominal D-H constants and limits, in file units.

    Attributes:
        type: ``"revolute"`` (the reading adds to theta) or ``"prismatic"`` (adds to d).
        theta_deg: Nominal theta_i, degrees.
        d_m: Nominal d_i, metres.
        a_m: Nominal a_i, metres.
        alpha_deg: Nominal alpha_i, degrees.
        limits: (min, max) of the reading, degrees (revolute) or metres (prismatic).
    """

    type: str
    theta_deg: float
    d_m: float
    a_m: float
    alpha_deg: float
    limits: tuple[float, float]

    def __post_init__(self) -> None:
        if self.type not in JOINT_TYPES:
            raise ValueError(f"joint type {self.type!r} is not one of {JOINT_TYPES}")
        for key in _NUMBER_KEYS:
            object.__setattr__(self, key, float(getattr(self, key)))
        lo, hi = (float(x) for x in self.limits)
        values = (self.theta_deg, self.d_m, self.a_m, self.alpha_deg, lo, hi)
        if not all(math.isfinite(x) for x in values):
            raise ValueError(f"non-finite D-H constant or limit in {self}")
        if not lo < hi:
            raise ValueError(f"joint limits need min < max, got {self.limits}")
        object.__setattr__(self, "limits", (lo, hi))

    @property
    def is_revolute(self) -> bool:
        return self.type == "revolute"

    def to_toml_dict(self) -> dict:
        """The ``[[mechanism.joint]]`` table (SPEC §5.1)."""
        key = "limits_deg" if self.is_revolute else "limits_m"
        return {
            "type": self.type,
            "theta_deg": self.theta_deg,
            "d_m": self.d_m,
            "a_m": self.a_m,
            "alpha_deg": self.alpha_deg,
            key: list(self.limits),
        }

    @staticmethod
    def from_table(table: object, source: str, index: int) -> DHJoint:
        """Parse one ``[[mechanism.joint]]`` table; InputError naming source and joint."""
        where = f"[[mechanism.joint]] {index}"

        def fail(message: str) -> InputError:
            return InputError(f"{where}: {message}", source)

        if not isinstance(table, Mapping):
            raise fail(f"must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - _JOINT_KEYS)
        if unknown:
            raise fail(f"unknown key(s) {', '.join(map(repr, unknown))}")
        kind = table.get("type")
        if kind is None:
            raise fail("missing key 'type'")
        if kind not in JOINT_TYPES:
            raise fail(f"unknown joint type {kind!r}; choose from {', '.join(JOINT_TYPES)}")
        values = {}
        for key in _NUMBER_KEYS:
            if key not in table:
                raise fail(f"missing key {key!r}")
            values[key] = _number(table[key], key, fail)
        own, other = (
            ("limits_deg", "limits_m") if kind == "revolute" else ("limits_m", "limits_deg")
        )
        if other in table:
            raise fail(f"a {kind} joint takes {own!r}, not {other!r}")
        if own in table:
            lim = table[own]
            if not isinstance(lim, list | tuple) or len(lim) != 2:
                raise fail(f"{own!r} must be [min, max]")
            lo, hi = (_number(x, own, fail) for x in lim)
            if not lo < hi:
                raise fail(f"{own!r} needs min < max, got [{lo}, {hi}]")
            limits = (lo, hi)
        elif kind == "revolute":
            limits = DEFAULT_REVOLUTE_LIMITS_DEG
        else:
            raise fail("a prismatic joint needs 'limits_m' = [min, max]")
        return DHJoint(kind, limits=limits, **values)


def _number(value: object, key: str, fail) -> float:
    """A finite TOML number (int or float, not bool) as float, or the InputError of ``fail``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise fail(f"{key!r} must be a number, got {type(value).__name__}")
    x = float(value)
    if not math.isfinite(x):
        raise fail(f"{key!r} must be finite, got {x}")
    return x


def dh_transform(theta, d, a, alpha) -> np.ndarray:
    """H = Rz(theta) Tz(d) Tx(a) Rx(alpha), broadcast over the inputs -> (..., 4, 4).

    Args:
        theta: rad. d: m. a: m. alpha: rad. Any broadcastable shapes.
    """
    theta, d, a, alpha = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (theta, d, a, alpha))
    )
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    H = np.zeros(theta.shape + (4, 4))
    H[..., 0, :] = np.stack([ct, -st * ca, st * sa, a * ct], axis=-1)
    H[..., 1, :] = np.stack([st, ct * ca, -ct * sa, a * st], axis=-1)
    H[..., 2, 1], H[..., 2, 2], H[..., 2, 3] = sa, ca, d
    H[..., 3, 3] = 1.0
    return H


@dataclass(frozen=True)
class SerialChain:
    """A serial D-H chain (SPEC §5.1): 4 errors per joint, joints ``q1..qn``.

    Attributes:
        joints: The n joints, base to platform.
        name: Shown in reports.
    """

    joints: tuple[DHJoint, ...]
    name: str = DEFAULT_NAME

    kind = "serial"
    rig = "fixed"
    is_pointing = False

    def __post_init__(self) -> None:
        if not self.joints:
            raise ValueError("a serial chain needs at least one joint")
        object.__setattr__(self, "joints", tuple(self.joints))

    # ---------------------------------------------------------------- protocol attributes
    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def n_params(self) -> int:
        return 4 * self.n_joints

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(
            f"{p}{i}" for i in range(1, self.n_joints + 1) for p in ("dtheta", "dd", "dalpha", "da")
        )

    @property
    def parameter_is_length(self) -> np.ndarray:
        return np.tile([False, True, False, True], self.n_joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(f"q{i}" for i in range(1, self.n_joints + 1))

    @property
    def joint_is_angle(self) -> np.ndarray:
        return np.array([j.is_revolute for j in self.joints], dtype=bool)

    @property
    def joint_parameter_index(self) -> tuple[int, ...]:
        """q_i adds to theta_i (dtheta{i}) for a revolute joint, to d_i (dd{i}) for a prismatic
        one."""
        return tuple(4 * i + (0 if j.is_revolute else 1) for i, j in enumerate(self.joints))

    @property
    def joint_limits(self) -> np.ndarray:
        """[[min, max], ...] per joint, rad (revolute) or m (prismatic). Shape (n, 2)."""
        lim = np.array([j.limits for j in self.joints], dtype=float)
        return np.where(self.joint_is_angle[:, None], np.radians(lim), lim)

    # ---------------------------------------------------------------- nominal constants (SI)
    @property
    def theta_rad(self) -> np.ndarray:
        """Nominal theta_i, rad. Shape (n,)."""
        return np.radians([j.theta_deg for j in self.joints])

    @property
    def d(self) -> np.ndarray:
        """Nominal d_i, m. Shape (n,)."""
        return np.array([j.d_m for j in self.joints], dtype=float)

    @property
    def a(self) -> np.ndarray:
        """Nominal a_i, m. Shape (n,)."""
        return np.array([j.a_m for j in self.joints], dtype=float)

    @property
    def alpha_rad(self) -> np.ndarray:
        """Nominal alpha_i, rad. Shape (n,)."""
        return np.radians([j.alpha_deg for j in self.joints])

    # ---------------------------------------------------------------- kinematics
    def _check(self, params, joints) -> tuple[np.ndarray, np.ndarray]:
        n = self.n_joints
        p = np.zeros(4 * n) if params is None else np.asarray(params, dtype=float)
        if p.shape != (4 * n,):
            raise ValueError(f"params must have shape ({4 * n},), got {p.shape}")
        q = np.asarray(joints, dtype=float)
        if q.ndim == 0 or q.shape[-1] != n:
            raise ValueError(f"joints must have shape (N, {n}), got {q.shape}")
        return p.reshape(n, 4), q.reshape(-1, n)

    def dh_values(self, params, joints) -> tuple[np.ndarray, ...]:
        """The D-H quantities at the readings: theta, d, a, alpha, each (N, n), rad and m.

        Args:
            params: Errors (4n,) in :attr:`parameter_names` order, or None for zero.
            joints: Readings (N, n), rad or m.
        """
        p, q = self._check(params, joints)
        rev = self.joint_is_angle
        theta = self.theta_rad + p[:, 0] + np.where(rev, q, 0.0)
        d = self.d + p[:, 1] + np.where(rev, 0.0, q)
        alpha = self.alpha_rad + p[:, 2]
        a = self.a + p[:, 3]
        return theta, d, np.broadcast_to(a, theta.shape), np.broadcast_to(alpha, theta.shape)

    def frames(self, params, joints) -> np.ndarray:
        """T_0_i for i = 0..n (frame 0 the identity), (N, n + 1, 4, 4).

        Args:
            params: Errors (4n,) or None. joints: Readings (N, n).
        """
        theta, d, a, alpha = self.dh_values(params, joints)
        H = dh_transform(theta, d, a, alpha)  # (N, n, 4, 4)
        N, n = theta.shape
        T = np.empty((N, n + 1, 4, 4))
        T[:, 0] = np.eye(4)
        for i in range(n):
            T[:, i + 1] = T[:, i] @ H[:, i]
        return T

    def platform_pose(self, params, joints) -> np.ndarray:
        """T_0_M = H_1 ... H_n, (N, 4, 4). params (4n,) or None; joints (N, n)."""
        return self.frames(params, joints)[:, -1]

    def pose_and_jacobian(self, params, joints) -> tuple[np.ndarray, np.ndarray]:
        """T_0_M (N, 4, 4) and de/dparams (N, 6, 4n), SPEC §1.4 (see the module docstring).

        Args:
            params: Errors (4n,) in :attr:`parameter_names` order (rad, m), or None for zero.
            joints: Readings (N, n), rad (revolute) or m (prismatic).
        """
        T = self.frames(params, joints)
        N, n = T.shape[0], self.n_joints
        o, x, z = T[:, :, :3, 3], T[:, :, :3, 0], T[:, :, :3, 2]  # (N, n + 1, 3)
        p = o[:, -1:, :]
        J = np.zeros((N, 6, n, 4))
        zp, o_prev = z[:, :-1], o[:, :-1]
        xi, o_own = x[:, 1:], o[:, 1:]
        # columns: dtheta (rotation about z_{i-1} through o_{i-1}), dd (slide along z_{i-1}),
        # dalpha (rotation about x_i through o_i), da (slide along x_i); shapes (N, n, 3).
        J[:, :3, :, 0] = np.cross(zp, p - o_prev).transpose(0, 2, 1)
        J[:, 3:, :, 0] = zp.transpose(0, 2, 1)
        J[:, :3, :, 1] = zp.transpose(0, 2, 1)
        J[:, :3, :, 2] = np.cross(xi, p - o_own).transpose(0, 2, 1)
        J[:, 3:, :, 2] = xi.transpose(0, 2, 1)
        J[:, :3, :, 3] = xi.transpose(0, 2, 1)
        return T[:, -1], J.reshape(N, 6, 4 * n)

    def within_limits(self, joints, slack: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of the rows (N, n) that are finite and inside the limits, widened
        by ``slack`` times each joint's span."""
        q = np.asarray(joints, dtype=float)
        lim = self.joint_limits
        pad = slack * (lim[:, 1] - lim[:, 0])
        with np.errstate(invalid="ignore"):
            inside = (q >= lim[:, 0] - pad) & (q <= lim[:, 1] + pad)
        return np.all(np.isfinite(q) & inside, axis=-1)

    def workspace_grid(self, n: int) -> np.ndarray:
        """An n-per-joint uniform grid over the joint limits, (n**J, J), rad or m."""
        axes = [np.linspace(lo, hi, n) for lo, hi in self.joint_limits]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))

    def with_parameters(self, params) -> SerialChain:
        """The nominal chain with the errors (4n,) (rad, m) added: the calibrated chain."""
        p, _ = self._check(params, np.zeros(self.n_joints))
        joints = tuple(
            DHJoint(
                j.type,
                theta_deg=j.theta_deg + math.degrees(dt),
                d_m=j.d_m + dd,
                a_m=j.a_m + da,
                alpha_deg=j.alpha_deg + math.degrees(dal),
                limits=j.limits,
            )
            for j, (dt, dd, dal, da) in zip(self.joints, p.tolist(), strict=True)
        )
        return SerialChain(joints, self.name)

    # ---------------------------------------------------------------- files
    def to_toml_dict(self) -> dict:
        """``{"mechanism": {...}}`` in SPEC §5.1 form; :meth:`from_table` reads it back exactly."""
        return {
            "mechanism": {
                "type": self.kind,
                "name": self.name,
                "joint": [j.to_toml_dict() for j in self.joints],
            }
        }

    @staticmethod
    def from_table(table: Mapping, source: str) -> SerialChain:
        """Parse the ``[mechanism]`` table of a serial chain (SPEC §5.1).

        Raises:
            InputError: naming ``source`` (and the joint, 1-based) for a missing key, a wrong
                type, an unknown joint type or key, min >= max, or no joints.
        """
        name = table.get("name", DEFAULT_NAME)
        if not isinstance(name, str):
            raise InputError(
                f"[mechanism]: 'name' must be a string, got {type(name).__name__}", source
            )
        joints = table.get("joint")
        if joints is None:
            raise InputError("a serial [mechanism] needs [[mechanism.joint]] tables", source)
        if not isinstance(joints, list | tuple):
            raise InputError("[mechanism]: 'joint' must be an array of tables", source)
        if not joints:
            raise InputError("a serial [mechanism] needs at least one [[mechanism.joint]]", source)
        return SerialChain(
            tuple(DHJoint.from_table(j, source, i) for i, j in enumerate(joints, start=1)), name
        )


__all__ = ["DHJoint", "JOINT_TYPES", "SerialChain", "dh_transform"]
