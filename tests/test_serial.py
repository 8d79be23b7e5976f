"""Serial D-H chains (SPEC §5.1): FK against an independent construction, the analytic Jacobian
against central differences, the TOML round trip and the errors on malformed descriptions."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from factors.mechanism import MechanismModel
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.mechanism import Mechanism, load_mechanism, mechanism_from_dict
from spherical_calib.kinematics.serial import DHJoint, SerialChain

DATA = Path(__file__).parent / "data" / "real_positioner"


def random_chain(rng: np.random.Generator, types: str) -> SerialChain:
    """A chain with joint types from ``types`` ("r" / "p") and random D-H constants."""
    joints = []
    for t in types:
        kind = "revolute" if t == "r" else "prismatic"
        limits = (-170.0, 170.0) if kind == "revolute" else (-0.3, 0.4)
        joints.append(
            DHJoint(
                kind,
                theta_deg=float(rng.uniform(-180, 180)),
                d_m=float(rng.uniform(-0.5, 0.5)),
                a_m=float(rng.uniform(-0.5, 0.5)),
                alpha_deg=float(rng.uniform(-180, 180)),
                limits=limits,
            )
        )
    return SerialChain(tuple(joints), "test chain")


def random_joints(rng: np.random.Generator, chain: SerialChain, n: int) -> np.ndarray:
    lim = chain.joint_limits
    return rng.uniform(lim[:, 0], lim[:, 1], (n, chain.n_joints))


def reference_pose(chain: SerialChain, params: np.ndarray, q: np.ndarray) -> np.ndarray:
    """T_0_M for one reading, built joint by joint with scipy rotations (independent code)."""
    T = np.eye(4)
    for i, j in enumerate(chain.joints):
        dtheta, dd, dalpha, da = params[4 * i : 4 * i + 4]
        theta = math.radians(j.theta_deg) + dtheta + (q[i] if j.type == "revolute" else 0.0)
        d = j.d_m + dd + (q[i] if j.type == "prismatic" else 0.0)
        Rz, Tz, Tx, Rx = np.eye(4), np.eye(4), np.eye(4), np.eye(4)
        Rz[:3, :3] = Rotation.from_euler("z", theta).as_matrix()
        Tz[2, 3] = d
        Tx[0, 3] = j.a_m + da
        Rx[:3, :3] = Rotation.from_euler("x", math.radians(j.alpha_deg) + dalpha).as_matrix()
        T = T @ Rz @ Tz @ Tx @ Rx
    return T


def numerical_jacobian(chain: SerialChain, params, q, h: float = 1e-6) -> np.ndarray:
    """Central differences of the SPEC §1.4 definition (dp, Log(R' R^T)), via the reference FK.

    Shape (N, 6, 4n)."""
    out = np.zeros((len(q), 6, chain.n_params))
    for k in range(len(q)):
        T0 = reference_pose(chain, params, q[k])
        for c in range(chain.n_params):
            e = np.zeros(chain.n_params)
            e[c] = h
            Tp = reference_pose(chain, params + e, q[k])
            Tm = reference_pose(chain, params - e, q[k])
            out[k, :3, c] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            rp = Rotation.from_matrix(Tp[:3, :3] @ T0[:3, :3].T).as_rotvec()
            rm = Rotation.from_matrix(Tm[:3, :3] @ T0[:3, :3].T).as_rotvec()
            out[k, 3:, c] = (rp - rm) / (2 * h)
    return out


# ------------------------------------------------------------------------------------ FK
@pytest.mark.parametrize("types", ["r", "rr", "rpr", "prrp", "rrrrrr"])
def test_forward_kinematics_matches_independent_construction(types):
    rng = np.random.default_rng(len(types) * 7 + 1)
    chain = random_chain(rng, types)
    params = rng.normal(0.0, 0.02, chain.n_params)
    q = random_joints(rng, chain, 12)
    T, J = chain.pose_and_jacobian(params, q)
    assert T.shape == (12, 4, 4) and J.shape == (12, 6, 4 * len(types))
    ref = np.stack([reference_pose(chain, params, qk) for qk in q])
    np.testing.assert_allclose(T, ref, atol=1e-12)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)  # fmt: skip


def test_positioner_nominal_pose_by_hand():
    """At q = (0, 0): H_1 = Rx(-90 deg), H_2 = Rz(-90 deg) Tz(-0.475) (the file's constants)."""
    chain = load_mechanism(DATA / "mechanism.toml")
    T = chain.pose_and_jacobian(None, np.zeros((1, 2)))[0][0]
    # Rx(-90) maps e_y -> -e_z and e_z -> e_y. x_M = Rx(-90) Rz(-90) e_x = Rx(-90) (-e_y) = e_z,
    # z_M = Rx(-90) e_z = e_y, origin = Rx(-90) (-0.475 e_z) = -0.475 e_y.
    np.testing.assert_allclose(T[:3, 0], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 2], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0.0, -0.475, 0.0], atol=1e-15)


# ------------------------------------------------------------------------------------ Jacobian
@pytest.mark.parametrize("types", ["rr", "rpr", "prp", "rrrrrr"])
def test_jacobian_matches_central_differences(types):
    rng = np.random.default_rng(100 + len(types))
    chain = random_chain(rng, types)
    params = rng.normal(0.0, 0.02, chain.n_params)
    q = random_joints(rng, chain, 6)
    _, J = chain.pose_and_jacobian(params, q)
    np.testing.assert_allclose(J, numerical_jacobian(chain, params, q), atol=2e-8)


def test_jacobian_near_singular_configuration():
    """Parallel consecutive axes (alpha ~ 0, the classical D-H degeneracy), the platform origin
    on a joint axis (zero moment arms) and q2 = 0 folding the arm: columns nearly dependent."""
    chain = SerialChain(
        (
            DHJoint("revolute", 0.0, 0.1, 0.3, 1e-6, (-180.0, 180.0)),
            DHJoint("revolute", 0.0, 0.0, 0.0, 0.0, (-180.0, 180.0)),
            DHJoint("prismatic", 0.0, 0.0, 0.0, 90.0, (-0.1, 0.1)),
        )
    )
    q = np.array([[0.3, 0.0, 0.0], [0.0, 1e-7, 1e-7], [-2.0, np.pi - 1e-7, 1e-3]])
    params = np.zeros(12)
    params[2] = 1e-8
    _, J = chain.pose_and_jacobian(params, q)
    np.testing.assert_allclose(J, numerical_jacobian(chain, params, q), atol=2e-8)
    s = np.linalg.svd(J[1], compute_uv=False)
    assert s[-1] / s[0] < 1e-6  # the point really is degenerate


def test_positioner_jacobian_at_data_joints():
    chain = load_mechanism(DATA / "mechanism.toml")
    q = np.loadtxt(DATA / "observations.csv", delimiter=",", skiprows=1, usecols=(0, 1))[::10]
    params = np.random.default_rng(3).normal(0.0, 1e-3, 8)
    _, J = chain.pose_and_jacobian(params, q)
    np.testing.assert_allclose(J, numerical_jacobian(chain, params, q), atol=2e-8)


# ------------------------------------------------------------------------------------ files
_finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@st.composite
def chains(draw) -> SerialChain:
    n = draw(st.integers(1, 6))
    joints = []
    for _ in range(n):
        kind = draw(st.sampled_from(["revolute", "prismatic"]))
        lo, hi = sorted(draw(st.lists(_finite, min_size=2, max_size=2, unique=True)))
        joints.append(DHJoint(kind, draw(_finite), draw(_finite), draw(_finite), draw(_finite),
                              (lo, hi)))  # fmt: skip
    name = draw(st.text(min_size=0, max_size=20))
    return SerialChain(tuple(joints), name)


@settings(max_examples=60, deadline=None)
@given(chains())
def test_toml_round_trip_is_exact(chain):
    assert mechanism_from_dict(chain.to_toml_dict()) == chain
    text = tomli_w.dumps(chain.to_toml_dict())
    assert mechanism_from_dict(tomllib.loads(text)) == chain
    # result.json stores the same dict as JSON (SPEC §5).
    assert mechanism_from_dict(json.loads(json.dumps(chain.to_toml_dict()))) == chain


@settings(max_examples=30, deadline=None)
@given(chains(), st.lists(st.floats(-0.1, 0.1), min_size=24, max_size=24))
def test_with_parameters_moves_the_errors_into_the_nominal(chain, errors):
    """FK of the calibrated chain at zero errors = FK of the nominal at the errors."""
    p = np.array(errors[: chain.n_params])
    rng = np.random.default_rng(5)
    q = rng.uniform(-1.0, 1.0, (4, chain.n_joints))
    calibrated = chain.with_parameters(p)
    assert mechanism_from_dict(calibrated.to_toml_dict()) == calibrated
    T_nominal = np.stack([reference_pose(chain, p, qk) for qk in q])
    scale = 1.0 + sum(abs(j.d_m) + abs(j.a_m) for j in chain.joints)
    np.testing.assert_allclose(calibrated.pose_and_jacobian(None, q)[0], T_nominal,
                               atol=1e-12 * scale)  # fmt: skip


def test_real_positioner_mechanism_loads():
    chain = load_mechanism(DATA / "mechanism.toml")
    assert isinstance(chain, SerialChain)
    assert chain.name == "two-axis positioner"
    assert chain.joint_names == ("q1", "q2")
    assert chain.parameter_names == (
        "dtheta1", "dd1", "dalpha1", "da1", "dtheta2", "dd2", "dalpha2", "da2",
    )  # fmt: skip
    np.testing.assert_allclose(chain.theta_rad, np.radians([0.0, -90.0]))
    np.testing.assert_allclose(chain.d, [0.0, -0.475])
    np.testing.assert_allclose(chain.alpha_rad, np.radians([-90.0, 0.0]))
    np.testing.assert_allclose(chain.joint_limits, np.radians([[-180, 180], [-360, 360]]))
    q = np.loadtxt(DATA / "observations.csv", delimiter=",", skiprows=1, usecols=(0, 1))
    assert q.shape == (103, 2) and chain.within_limits(q).all()
    with open(DATA / "mechanism.toml", "rb") as f:
        assert chain.to_toml_dict() == tomllib.load(f)


def _valid() -> dict:
    return {
        "mechanism": {
            "type": "serial",
            "joint": [
                {"type": "revolute", "theta_deg": 0, "d_m": 0.0, "a_m": 0.0, "alpha_deg": -90.0},
                {"type": "prismatic", "theta_deg": 0.0, "d_m": 0.1, "a_m": 0.0,
                 "alpha_deg": 0.0, "limits_m": [0.0, 0.2]},
            ],
        }
    }  # fmt: skip


def test_defaults_and_int_values():
    chain = mechanism_from_dict(_valid())
    assert chain.name == "serial chain"
    np.testing.assert_array_equal(chain.joint_is_angle, [True, False])
    np.testing.assert_allclose(chain.joint_limits, [[-np.pi, np.pi], [0.0, 0.2]])
    assert chain.joints[0].theta_deg == 0.0 and isinstance(chain.joints[0].theta_deg, float)


def _mutate(path, value):
    d = _valid()
    node = d["mechanism"]
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


_DELETE = object()
MALFORMED = [
    (("joint",), _DELETE, "needs [[mechanism.joint]]"),
    (("joint",), [], "at least one"),
    (("joint",), {"type": "revolute"}, "array of tables"),
    (("joint", 0), "revolute", "joint]] 1: must be a table"),
    (("joint", 0, "type"), _DELETE, "joint]] 1: missing key 'type'"),
    (("joint", 1, "type"), "spherical", "joint]] 2: unknown joint type 'spherical'"),
    (("joint", 0, "alpha_deg"), _DELETE, "joint]] 1: missing key 'alpha_deg'"),
    (("joint", 1, "d_m"), "0.1", "joint]] 2: 'd_m' must be a number"),
    (("joint", 1, "a_m"), True, "joint]] 2: 'a_m' must be a number"),
    (("joint", 0, "theta_deg"), float("nan"), "joint]] 1: 'theta_deg' must be finite"),
    (("joint", 0, "limits_deg"), [10.0, 10.0], "joint]] 1: 'limits_deg' needs min < max"),
    (("joint", 0, "limits_deg"), [20.0, -20.0], "min < max"),
    (("joint", 0, "limits_deg"), [-1.0, 0.0, 1.0], "must be [min, max]"),
    (("joint", 0, "limits_deg"), ["a", 1.0], "'limits_deg' must be a number"),
    (("joint", 0, "limits_m"), [0.0, 1.0], "joint]] 1: a revolute joint takes 'limits_deg'"),
    (("joint", 1, "limits_m"), _DELETE, "joint]] 2: a prismatic joint needs 'limits_m'"),
    (("joint", 1, "alpha"), 0.0, "joint]] 2: unknown key(s) 'alpha'"),
    (("name",), 3, "'name' must be a string"),
]


@pytest.mark.parametrize(("path", "value", "message"), MALFORMED)
def test_malformed_description_raises_input_error(path, value, message):
    with pytest.raises(InputError) as info:
        mechanism_from_dict(_mutate(path, value), "bad.toml")
    assert info.value.file == "bad.toml"
    assert message in info.value.message


def test_malformed_file_names_the_file(tmp_path):
    text = (DATA / "mechanism.toml").read_text().replace("d_m = -0.475", 'd_m = "long"')
    path = tmp_path / "mechanism.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=r"mechanism\.toml: \[\[mechanism.joint\]\] 2: 'd_m'"):
        load_mechanism(path)


def test_direct_construction_is_checked():
    with pytest.raises(ValueError, match="joint type"):
        DHJoint("revolut", 0.0, 0.0, 0.0, 0.0, (-1.0, 1.0))
    with pytest.raises(ValueError, match="min < max"):
        DHJoint("prismatic", 0.0, 0.0, 0.0, 0.0, (0.2, 0.1))
    with pytest.raises(ValueError, match="non-finite"):
        DHJoint("revolute", float("inf"), 0.0, 0.0, 0.0, (-1.0, 1.0))
    with pytest.raises(ValueError, match="at least one joint"):
        SerialChain(())


# ------------------------------------------------------------------------------------ protocol
def test_protocol_conformance():
    rng = np.random.default_rng(11)
    chain = random_chain(rng, "rpr")
    assert isinstance(chain, Mechanism) and isinstance(chain, MechanismModel)
    assert chain.kind == "serial" and chain.is_pointing is False and chain.n_params == 12
    assert chain.parameter_names[:4] == ("dtheta1", "dd1", "dalpha1", "da1")
    assert chain.parameter_names[-1] == "da3"
    np.testing.assert_array_equal(chain.parameter_is_length, [False, True, False, True] * 3)
    assert chain.joint_names == ("q1", "q2", "q3")
    np.testing.assert_array_equal(chain.joint_is_angle, [True, False, True])
    r170 = np.radians(170.0)
    np.testing.assert_allclose(chain.joint_limits, [[-r170, r170], [-0.3, 0.4], [-r170, r170]])
    grid = chain.workspace_grid(3)
    assert grid.shape == (27, 3) and chain.within_limits(grid).all()
    np.testing.assert_allclose(grid.min(axis=0), chain.joint_limits[:, 0])
    q = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [np.nan, 0.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(chain.within_limits(q), [True, False, False, False])
    # a reading may pass a limit by a fraction of the joint's span (0.7 m here), no more
    hair = np.array([[0.0, 0.4 + 0.5e-3 * 0.7, 0.0], [0.0, 0.4 + 2e-3 * 0.7, 0.0]])
    np.testing.assert_array_equal(chain.within_limits(hair), [False, False])
    np.testing.assert_array_equal(chain.within_limits(hair, 1e-3), [True, False])
    with pytest.raises(ValueError, match="params"):
        chain.pose_and_jacobian(np.zeros(8), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="joints"):
        chain.pose_and_jacobian(None, np.zeros((1, 2)))


def test_save_mechanism_round_trips_through_a_file(tmp_path):
    """save_mechanism writes what load_mechanism reads back to the same mechanism."""
    from spherical_calib.kinematics.mechanism import load_mechanism, save_mechanism

    chain = load_mechanism(Path(__file__).parent / "data" / "real_positioner" / "mechanism.toml")
    calibrated = chain.with_parameters(np.arange(chain.n_params) * 1e-4)
    path = tmp_path / "calibrated.toml"
    save_mechanism(calibrated, path, comment="a test")
    assert path.read_text().startswith("# a test\n")
    assert load_mechanism(path) == calibrated
