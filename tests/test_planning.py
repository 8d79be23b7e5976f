"""Planning the pictures (SPEC §6): constraints, information, design, files and honesty.

The independent references: OpenCV's projectPoints and the test oracle's loop closure for the
numerical Fisher information and the board-in-image check; compensation.pointing_sigma for the
pointing of a prior; a hand-written pan-tilt mechanism for "any mechanism"; calibrations of
independently rendered devices for the honesty of the prediction.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, replace

import cv2
import numpy as np
import oracle
import pytest
from scipy.spatial.transform import Rotation

from spherical_calib.cli.main import main
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target
from spherical_calib.planning import (
    Constraints,
    default_scene,
    grid_over,
    picture_information,
    plan_pictures,
    predict,
    scene_at,
    scene_from_result,
)
from spherical_calib.planning.design import exchange, greedy, order_poses, path_length
from spherical_calib.planning.information import make_criterion
from spherical_calib.vision.camera import Camera, default_camera, save_camera
from spherical_calib.vision.target import save_target
from spherical_calib.workflow import default_target

N_PICTURES = 16


@pytest.fixture(scope="module")
def scene():
    return default_scene(default_camera(), default_target())


@pytest.fixture(scope="module")
def plan(scene):
    return plan_pictures(scene, N_PICTURES)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("plan_inputs")
    save_camera(default_camera(), d / "camera.json")
    save_target(default_target(), d / "target.json")
    return d


def board_pixels_cv2(T_cam_target: np.ndarray, camera: Camera, target, n: int = 12) -> np.ndarray:
    """The board's outline projected by OpenCV (independent of the package's camera model)."""
    w, h = target.size
    s = np.linspace(0.0, 1.0, n)
    xy = np.concatenate(
        [np.c_[s * w, 0 * s], np.c_[w + 0 * s, s * h], np.c_[s * w, h + 0 * s], np.c_[0 * s, s * h]]
    )
    P = np.c_[xy, np.zeros(len(xy))]
    rvec = cv2.Rodrigues(T_cam_target[:3, :3])[0]
    uv, _ = cv2.projectPoints(P, rvec, T_cam_target[:3, 3], camera.K, camera.dist)
    return uv.reshape(-1, 2)


def inside(uv: np.ndarray, camera: Camera, margin: float) -> bool:
    w, h = camera.image_size
    return bool(np.all((uv >= margin - 0.5) & (uv <= np.array([w, h]) - 0.5 - margin)))


# -- constraints --


def test_planned_pictures_within_limits_and_show_the_whole_board(scene, plan):
    q = plan.joints
    assert q.shape == (N_PICTURES, 2)
    lim = np.radians(45.0)
    assert np.all(np.abs(q) <= lim + 1e-12)
    assert len(np.unique(q, axis=0)) == N_PICTURES
    rng = np.random.default_rng(7)
    for qk in q:
        T_0_M = oracle.platform_pose(qk)  # the oracle's loop closure, not the package's
        T = scene.T_cam_base @ T_0_M @ scene.T_M_target
        assert inside(board_pixels_cv2(T, scene.camera, scene.target), scene.camera, 20.0)
        # ... and still inside when the placement is off within the planner's tolerance
        for _ in range(3):
            X = make_pose(
                so3_exp(rng.uniform(-1, 1, 3) * np.radians(0.25)), rng.uniform(-1, 1, 3) * 1.5e-3
            )
            T = X @ scene.T_cam_base @ T_0_M @ scene.T_M_target
            assert inside(board_pixels_cv2(T, scene.camera, scene.target), scene.camera, 0.0)


def test_constraints_reject_what_they_should(scene):
    # A long lens sees only the middle of the workspace; a tight obliqueness limit too.
    K = np.array(scene.camera.K)
    K[0, 0] = K[1, 1] = 6000.0
    tele = replace(scene, camera=Camera(scene.camera.image_size, K, scene.camera.dist))
    p = plan_pictures(tele, 8, n_candidates=100)
    ok = p.visibility.ok
    assert 8 <= ok.sum() < len(ok)
    assert all(
        "board not inside" in r for r, o in zip(p.visibility.reason, ok, strict=True) if not o
    )
    for qk in p.joints:
        T = tele.T_cam_base @ oracle.platform_pose(qk) @ tele.T_M_target
        assert inside(board_pixels_cv2(T, tele.camera, tele.target), tele.camera, 20.0)
    flat = plan_pictures(scene, 8, constraints=Constraints(max_obliqueness_deg=30.0))
    assert np.nanmax(flat.visibility.obliqueness_deg[flat.chosen]) <= 30.0
    assert not flat.visibility.ok.all()


# -- information --


def _pixels(scene, q, params, X, Y) -> np.ndarray:
    T = X @ oracle.platform_pose(q, params) @ Y
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    P = np.asarray(scene.target.chessboard_corners, float)
    uv, _ = cv2.projectPoints(P, rvec, T[:3, 3], scene.camera.K, scene.camera.dist)
    return uv.reshape(-1)


def test_information_matches_numerical_differences(scene):
    """F = A^T A / sigma^2 with A by central differences of OpenCV pixels through the oracle's
    kinematics; poses perturbed in result.json's convention (R Exp(dr), t + R dt)."""
    q = np.radians([23.0, -31.0])
    F = picture_information(scene, q[None])[0]
    X, Y = np.asarray(scene.T_cam_base), np.asarray(scene.T_M_target)
    e0 = np.zeros(14)
    cols = []
    for i in range(26):
        h = 1e-7 if i < 14 or (i - 14) % 6 < 3 else 1e-6
        r = []
        for sgn in (1.0, -1.0):
            e, Xp, Yp = e0.copy(), X.copy(), Y.copy()
            if i < 14:
                e[i] += sgn * h
            else:
                d = np.zeros(6)
                d[(i - 14) % 6] = sgn * h
                T = X if i < 20 else Y
                Tp = make_pose(T[:3, :3] @ so3_exp(d[3:]), T[:3, 3] + T[:3, :3] @ d[:3])
                Xp, Yp = (Tp, Y) if i < 20 else (X, Tp)
            r.append(_pixels(scene, q, e, Xp, Yp))
        cols.append((r[0] - r[1]) / (2 * h))
    A = np.array(cols).T
    F_num = A.T @ A / scene.sigma_px**2
    s = scene.unknown_scale()
    np.testing.assert_allclose(
        F * np.outer(s, s),
        F_num * np.outer(s, s),
        rtol=1e-4,
        atol=1e-6 * np.abs(F * np.outer(s, s)).max(),
    )


def test_prediction_scales_with_noise_and_pictures(scene):
    q = grid_over(scene, 4, 40 / 45)
    a = predict(scene, q)
    b = predict(replace(scene, sigma_px=2 * scene.sigma_px), q)
    c = predict(scene, np.concatenate([q, q]))
    assert b.pointing_rms_rad == pytest.approx(2 * a.pointing_rms_rad, rel=1e-6)
    assert c.pointing_rms_rad == pytest.approx(a.pointing_rms_rad / np.sqrt(2), rel=1e-6)


# -- design --


def test_plan_beats_the_4x4_grid(scene, plan):
    grid = predict(scene, grid_over(scene, 4, 40 / 45))
    assert plan.prediction.pointing_rms_arcmin < 0.7 * grid.pointing_rms_arcmin
    assert (
        plan.prediction.pointing_rms_arcmin
        <= predict(scene, grid_over(scene, 8, 40 / 45)).pointing_rms_arcmin
    )
    assert plan.prediction.pointing_max_arcmin >= plan.prediction.pointing_rms_arcmin
    assert plan.value == pytest.approx(plan.prediction.pointing_rms_arcmin, rel=1e-6)


@pytest.mark.parametrize("criterion", ["pointing", "D", "A", "pose"])
def test_exchange_never_worsens_the_greedy_start(scene, criterion):
    p = plan_pictures(scene, 10, criterion=criterion, n_candidates=100, with_map=False)
    assert p.value <= p.greedy_value * (1 + 1e-12)
    # From a deliberately poor start the exchange improves, monotonically down to a local
    # optimum that no single swap improves.
    crit = make_criterion(scene, criterion)
    cand = grid_over(scene, 8)
    s = scene.unknown_scale()
    F = picture_information(scene, cand) * np.outer(s, s)
    M0 = 1e-6 * np.eye(26)
    start = list(range(10))  # a clump in one corner of the workspace
    chosen, swaps = exchange(F, M0, start, crit)
    v_start = crit(M0 + F[start].sum(0))
    v_end = crit(M0 + F[chosen].sum(0))
    assert swaps > 0 and v_end < v_start
    used = np.zeros(len(F), bool)
    used[chosen] = True
    M = M0 + F[chosen].sum(0)
    for i in chosen:
        assert np.all(crit((M - F[i])[None] + F[~used]) >= v_end * (1 - 1e-9))
    g = greedy(F, M0, 10, crit)
    assert len(set(g)) == 10


def test_order_shortens_joint_travel(plan):
    rng = np.random.default_rng(3)
    q = plan.joints
    order = order_poses(q)
    assert sorted(order) == list(range(len(q)))
    assert np.array_equal(order, np.arange(len(q)))  # the plan is already in that order
    shuffled = [path_length(q[rng.permutation(len(q))]) for _ in range(50)]
    assert plan.travel <= min(shuffled)


# -- sequential planning --


def test_sequential_plan_from_a_first_result(tmp_path, files):
    from spherical_calib.api import calibrate
    from spherical_calib.compensation import pointing_sigma
    from spherical_calib.io.result_json import write_json
    from spherical_calib.simulation import simulate_observations
    from spherical_calib.workflow import default_device

    device = default_device(4)
    q0 = grid_over(default_scene(default_camera(), default_target()), 4, 40 / 45)
    obs, _ = simulate_observations(device, q0, 20e-6, 1e-4, np.random.default_rng(1))
    result = calibrate(obs)
    path = tmp_path / "result.json"
    write_json(result.to_json_dict(), path)
    scene = scene_from_result(path, default_camera(), default_target())
    np.testing.assert_allclose(scene.T_cam_base, result.T_cam_base)
    np.testing.assert_allclose(scene.params, result.errors.vector)
    # No new picture: the prediction is the first result's own covariance.
    g = grid_over(scene, 15)
    alone = predict(scene, np.zeros((0, 2)))
    first = pointing_sigma(g, result.calibrated_geometry, result.covariance)
    assert alone.pointing_rms_rad == pytest.approx(np.sqrt(np.mean(first**2)), rel=1e-5)
    for k, name in enumerate(scene.mechanism.parameter_names):
        assert alone.sigma[name] == pytest.approx(result.sigma[k], rel=1e-5)
    nxt = plan_pictures(scene, 4)
    assert nxt.prediction.pointing_rms_rad < 0.8 * alone.pointing_rms_rad
    out = tmp_path / "next.csv"
    rc = main(
        [
            "plan",
            "--camera",
            str(files / "camera.json"),
            "--target",
            str(files / "target.json"),
            "--model",
            str(path),
            "--pictures",
            "4",
            "-o",
            str(out),
        ]
    )
    assert rc == 0
    q = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(q, nxt.joints)


# -- command line and files --


def test_plan_csv_and_json_follow_the_spec(tmp_path, files, capsys, plan):
    out = tmp_path / "plan.csv"
    report = tmp_path / "plan.html"
    rc = main(
        [
            "plan",
            "--camera",
            str(files / "camera.json"),
            "--target",
            str(files / "target.json"),
            "--pictures",
            str(N_PICTURES),
            "-o",
            str(out),
            "--json",
            "--report",
            str(report),
        ]
    )
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    lines = out.read_text().splitlines()
    assert lines[0] == "q1,q5"
    q = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    assert q.shape == (N_PICTURES, 2)
    np.testing.assert_allclose(q, plan.joints)  # the CLI is the library's plan
    assert np.array(data["joints"]).shape == (N_PICTURES, 2)
    np.testing.assert_allclose(data["joints"], q)
    pred = data["predicted"]
    names = FiveBar().parameter_names
    assert set(names) <= set(pred["error_parameters"])
    assert all(pred["error_parameters"][n]["sigma"] > 0 for n in names)
    assert isinstance(pred["pointing_rms_arcmin"], float) and pred["pointing_rms_arcmin"] > 0
    text = report.read_text()
    assert "data:image/png;base64," in text and "http" not in text.replace("http-equiv", "")


@pytest.mark.parametrize(
    "change, expect",
    [
        ({"--camera": "missing.json"}, "missing.json"),
        ({"--pictures": "0"}, "--pictures"),
        ({"--sigma-px": "-1"}, "--sigma-px"),
        ({"--scene": "bad_scene.json"}, "bad_scene.json"),
        ({"--model": "bad_scene.json"}, "bad_scene.json"),
        ({"--margin-px": "600"}, "candidate poses"),
        ({"--mechanism": "missing.toml"}, "missing.toml"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, files, capsys, change, expect):
    (tmp_path / "bad_scene.json").write_text('{"T_cam_base": {"matrix": [[1, 0], [0, 1]]}}')
    args = {"--camera": str(files / "camera.json"), "--target": str(files / "target.json")}
    for k, v in change.items():
        args[k] = str(tmp_path / v) if v.endswith((".json", ".toml")) else v
    out = tmp_path / "plan.csv"
    argv = ["plan", *[x for kv in args.items() for x in kv], "-o", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expect in err and "Traceback" not in err
    assert not out.exists()


def test_compare_and_pictures_needed(scene):
    from spherical_calib.planning import compare_setups, pictures_needed

    table = compare_setups(
        scene,
        8,
        grids=(4,),
        fractions=(40 / 45,),
        distance_factors=(1.2,),
        focal_factors=(),
        square_factors=(1.5,),
        n_candidates=100,
    )
    labels = [r.label for r in table.rows]
    assert any("grid" in x for x in labels) and any("plan" in x for x in labels)
    plan_row = next(r for r in table.rows if r.label.startswith("plan"))
    grid_row = next(r for r in table.rows if "grid" in r.label)
    assert plan_row.pointing_rms_arcmin < grid_row.pointing_rms_arcmin
    far = next(r for r in table.rows if "from O" in r.label)
    bigger = next(r for r in table.rows if "squares" in r.label)
    assert far.pointing_rms_arcmin > plan_row.pointing_rms_arcmin  # farther: worse
    assert bigger.pointing_rms_arcmin < plan_row.pointing_rms_arcmin  # larger board: better
    target = 1.1 * plan_row.pointing_rms_arcmin
    n, p = pictures_needed(scene, target, n_candidates=100)
    assert p.prediction.pointing_rms_arcmin <= target
    assert n <= 8
    smaller = plan_pictures(scene, n - 1, n_candidates=100, with_map=False)
    assert smaller.prediction.pointing_rms_arcmin > target
    assert "pictures" in table.table()


# -- any mechanism --


def _dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0, sa, ca, d],
            [0, 0, 0, 1.0],
        ]
    )


@dataclass(frozen=True)
class PanTilt:
    """A two-axis serial chain (SPEC §5.1 D-H, four errors per joint) written for this test,
    mounted so that at q = 0 its platform is where the five-bar's is at home."""

    kind = "serial"
    name = "test pan-tilt"
    parameter_names = ("dtheta1", "dd1", "dalpha1", "da1", "dtheta2", "dd2", "dalpha2", "da2")
    joint_names = ("q1", "q2")
    is_pointing = False
    n_params = 8

    @property
    def parameter_is_length(self):
        return np.array([False, True, False, True] * 2)

    @property
    def joint_is_angle(self):
        return np.ones(2, bool)

    @property
    def joint_limits(self):
        return np.radians([[-40.0, 40.0], [-40.0, 40.0]])

    def _poses(self, params, q):
        nominal = [(0.0, 0.0, 0.0, np.pi / 2), (0.0, 0.0, 0.0, -np.pi / 2)]
        base = oracle.platform_pose([0.0, 0.0]) @ np.linalg.inv(_dh(*nominal[0]) @ _dh(*nominal[1]))
        out = []
        for qk in q:
            T = base.copy()
            for i in range(2):
                th, d, a, al = nominal[i]
                p = params[4 * i : 4 * i + 4]
                T = T @ _dh(th + qk[i] + p[0], d + p[1], a + p[3], al + p[2])
            out.append(T)
        return np.array(out)

    def pose_and_jacobian(self, params, joints):
        q = np.asarray(joints, float).reshape(-1, 2)
        params = np.asarray(params, float)
        T = self._poses(params, q)
        J = np.zeros((len(q), 6, 8))
        h = 1e-7
        for k in range(8):
            d = np.zeros(8)
            d[k] = h
            Tp, Tm = self._poses(params + d, q), self._poses(params - d, q)
            J[:, :3, k] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
            for n in range(len(q)):
                dR = Tp[n, :3, :3] @ Tm[n, :3, :3].T
                J[n, 3:, k] = Rotation.from_matrix(dR).as_rotvec() / (2 * h)
        return T, J

    def within_limits(self, joints):
        q = np.asarray(joints, float)
        lim = self.joint_limits
        return np.all(np.isfinite(q), -1) & np.all((q >= lim[:, 0]) & (q <= lim[:, 1]), -1)

    def workspace_grid(self, n):
        axes = [np.linspace(lo, hi, n) for lo, hi in self.joint_limits]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)


def test_a_serial_chain_can_be_planned():
    mech = PanTilt()
    X, Y = default_T_cam_base(), default_T_M_target(default_target().size)
    scene = scene_at(default_camera(), default_target(), mech, X, Y)
    p = plan_pictures(scene, 12, n_candidates=100)
    assert p.criterion == "D"
    assert p.prediction.pointing_rms_arcmin is None
    assert np.all(mech.within_limits(p.joints))
    for qk in p.joints:
        T = scene.T_cam_base @ mech._poses(np.zeros(8), qk[None])[0] @ scene.T_M_target
        assert inside(board_pixels_cv2(T, scene.camera, scene.target), scene.camera, 20.0)
    # The chain's base and tool errors trade with T_cam_base and T_M_target: held.
    assert {"dtheta1", "dd1"} <= set(p.prediction.fixed)
    free = [n for n in mech.parameter_names if n not in p.prediction.fixed]
    assert len(free) >= 2
    assert all(np.isfinite(p.prediction.sigma[n]) and p.prediction.sigma[n] > 0 for n in free)
    assert p.value <= p.greedy_value * (1 + 1e-12)
    grid = plan_pictures(scene, 12, candidates=mech.workspace_grid(4)[:12], with_map=False)
    assert p.value < grid.value


# -- honest prediction --


def _honesty(plan, n_draws, tmp_path):
    from spherical_calib.planning.montecarlo import honesty_check

    return honesty_check(plan, n_draws, seed=11, workdir=tmp_path)


def test_prediction_is_honest_small(scene, tmp_path):
    """Two independent rendered devices, 8 planned pictures each: the normalised error sum is
    chi-square with 28 dof if the predicted covariance is right (99.9% interval [9.9, 60.1])."""
    h = _honesty(plan_pictures(scene, 8), 2, tmp_path)
    assert np.all(h.n_detected == 8)
    assert 9.9 < h.nees.sum() < 60.1


@pytest.mark.slow
def test_prediction_is_honest_full(plan, tmp_path):
    """30 draws: per-parameter MC sigma / predicted within 15% plus 3 standard errors on
    average, the pointing RMS within 15% plus 3 of its standard errors."""
    h = _honesty(plan, 30, tmp_path)
    se = 1.0 / np.sqrt(2 * h.n_draws)
    assert abs(np.mean(h.sigma_ratio) - 1.0) < 0.15 + 3 * se / np.sqrt(len(h.names))
    assert np.all(np.abs(h.sigma_ratio - 1.0) < 0.15 + 3 * se)
    assert abs(h.pointing_ratio - 1.0) < 0.15 + 3 * h.pointing_ratio_se


def test_low_rank_updates_match_the_direct_criteria(scene):
    """A picture's information has rank 6 (pixels depend on the unknowns only through the
    board pose), and the Woodbury / determinant-lemma evaluation equals the direct one."""
    from spherical_calib.planning.information import low_rank_factors

    s = scene.unknown_scale()
    F = picture_information(scene, grid_over(scene, 5)) * np.outer(s, s)
    B = low_rank_factors(F)
    assert B.shape[-1] == 6
    np.testing.assert_allclose(B @ np.swapaxes(B, -1, -2), F, atol=1e-12 * np.abs(F).max())
    N = 1e-6 * np.eye(26) + F[::3].sum(0)
    for name in ("pointing", "pose", "D", "A"):
        c = make_criterion(scene, name)
        np.testing.assert_allclose(c.updated(N, B), c(N[None] + F), rtol=1e-9)


def test_depth_of_field_is_respected(scene):
    c = Constraints(depth_of_field_m=(0.226, 0.252))
    p = plan_pictures(scene, 8, constraints=c, n_candidates=100, with_map=False)
    rejected = [r for r, ok in zip(p.visibility.reason, p.visibility.ok, strict=True) if not ok]
    assert rejected and all("depth of field" in r for r in rejected)
    corners = np.asarray(scene.target.chessboard_corners)
    for qk in p.joints:
        T = scene.T_cam_base @ oracle.platform_pose(qk) @ scene.T_M_target
        z = (corners @ T[:3, :3].T + T[:3, 3])[:, 2]
        assert np.all((z > 0.226) & (z < 0.252))


def test_cli_compare_json(files, capsys):
    argv = ["plan", "--camera", str(files / "camera.json"), "--target",
            str(files / "target.json"), "--pictures", "7", "--candidates", "50", "--compare",
            "--target-arcmin", "1.0", "--json"]  # fmt: skip
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    rows = {r["label"]: r for r in data["compare"]}
    assert any(k.startswith("plan of 7") for k in rows)
    assert any("focal length" in k for k in rows) and any("from O" in k for k in rows)
    n = data["pictures_needed"]["n"]
    assert isinstance(n, int) and n >= 1


# -- sequential planning: the placement margin from a first result (issue 15) --


@pytest.fixture(scope="module")
def first_result(tmp_path_factory):
    """A first pose-level calibration (16 poses, 20 um / 0.1 mrad) written as result.json."""
    from spherical_calib.api import calibrate
    from spherical_calib.io.result_json import write_json
    from spherical_calib.simulation import simulate_observations
    from spherical_calib.workflow import default_device

    device = default_device(4)
    q0 = grid_over(default_scene(default_camera(), default_target()), 4, 40 / 45)
    obs, _ = simulate_observations(device, q0, 20e-6, 1e-4, np.random.default_rng(1))
    path = tmp_path_factory.mktemp("first") / "result.json"
    write_json(calibrate(obs).to_json_dict(), path)
    return path


def _board_pose_jacobian_oracle(scene, q) -> np.ndarray:
    """d [board centre in {C}; Log(R R_hat^T)] / d unknowns (6, 26) by central differences of
    the oracle's loop closure, the poses perturbed in result.json's chart (oracle)."""
    X, Y, e0 = np.asarray(scene.T_cam_base), np.asarray(scene.T_M_target), np.asarray(scene.params)
    c = np.array([scene.target.size[0] / 2, scene.target.size[1] / 2, 0.0, 1.0])

    def pose(d):
        Xp = oracle.perturb_pose_body(X, d[14:20])
        Yp = oracle.perturb_pose_body(Y, d[20:26])
        return Xp @ oracle.platform_pose(q, e0 + d[:14]) @ Yp

    T0 = pose(np.zeros(26))
    cols = []
    for i in range(26):
        d = np.zeros(26)
        d[i] = 1e-7
        Tp, Tm = pose(d), pose(-d)
        dp = (Tp @ c)[:3] - (Tm @ c)[:3]
        dr = oracle.rotvec_from_matrix(Tp[:3, :3] @ T0[:3, :3].T) - oracle.rotvec_from_matrix(
            Tm[:3, :3] @ T0[:3, :3].T
        )
        cols.append(np.concatenate([dp, dr]) / 2e-7)
    return np.array(cols).T


def test_board_pose_sigma_matches_the_oracle(first_result):
    """The board's pose uncertainty in the camera frame, propagated from the whole result
    covariance, equals an independent propagation through the oracle's kinematics."""
    from spherical_calib.planning.constraints import board_pose_sigma

    scene = scene_from_result(first_result, default_camera(), default_target())
    C = scene.known_covariance()
    q = np.radians([[30.0, -20.0], [-45.0, 45.0], [0.0, 0.0]])
    st, sr = board_pose_sigma(scene, q, C)
    for k, qk in enumerate(q):
        J = _board_pose_jacobian_oracle(scene, qk)
        S = J @ C @ J.T
        assert st[k] == pytest.approx(np.sqrt(np.linalg.eigvalsh(S[:3, :3])[-1]), rel=1e-4)
        assert sr[k] == pytest.approx(np.sqrt(np.linalg.eigvalsh(S[3:, 3:])[-1]), rel=1e-4)
    # T_cam_base alone is known far worse than the board pose it combines into (correlations).
    cam_rot = np.sqrt(np.linalg.eigvalsh(C[17:20, 17:20])[-1])
    assert sr.max() < cam_rot


def test_margin_from_the_covariance_is_used_and_reported(first_result, files, tmp_path, capsys):
    from spherical_calib.planning.constraints import (
        PLACEMENT_FLOOR_DEG,
        PLACEMENT_FLOOR_M,
        board_pose_sigma,
    )
    from spherical_calib.planning.plan import candidate_grid

    scene = scene_from_result(first_result, default_camera(), default_target())
    plan = plan_pictures(scene, 4, with_map=False)
    cand = candidate_grid(scene)
    st, sr = board_pose_sigma(scene, cand, scene.known_covariance())
    m = plan.placement
    assert m.placement_m == pytest.approx(max(3 * st.max(), PLACEMENT_FLOOR_M), rel=1e-9)
    assert m.placement_deg == pytest.approx(
        max(3 * np.degrees(sr.max()), PLACEMENT_FLOOR_DEG), rel=1e-9
    )
    assert m.source_m == "covariance" and m.placement_m < 3e-3  # not the rough 3 mm
    assert plan.constraints.placement_m == m.placement_m  # the constraints applied it
    # A rough scene keeps the rough default.
    rough = plan_pictures(default_scene(default_camera(), default_target()), 7, with_map=False)
    assert (rough.placement.placement_m, rough.placement.placement_deg) == (3e-3, 0.5)
    assert rough.placement.source_m == "rough"
    base = ["plan", "--camera", str(files / "camera.json"), "--target",
            str(files / "target.json"), "--model", str(first_result),
            "--pictures", "4"]  # fmt: skip
    report = tmp_path / "plan.html"
    assert main([*base, "--report", str(report)]) == 0
    text = capsys.readouterr().out
    assert f"placement margin +-{m.placement_m * 1e3:.3g} mm" in text
    assert "first calibration's covariance" in text
    assert "first calibration's covariance" in html.unescape(report.read_text())
    assert main([*base, "--json"]) == 0
    pm = json.loads(capsys.readouterr().out)["placement_margin"]
    assert pm["mm"] == pytest.approx(m.placement_m * 1e3)
    assert pm["deg"] == pytest.approx(m.placement_deg)
    assert pm["source_mm"] == "covariance" and pm["n_sigma"] == 3


def test_explicit_placement_options_win(first_result, files, capsys):
    base = ["plan", "--camera", str(files / "camera.json"), "--target",
            str(files / "target.json"), "--model", str(first_result), "--pictures", "4",
            "--json", "--candidates", "64"]  # fmt: skip
    assert main([*base, "--placement-mm", "0.5", "--placement-deg", "0.2"]) == 0
    pm = json.loads(capsys.readouterr().out)["placement_margin"]
    assert (pm["mm"], pm["deg"], pm["source_mm"], pm["source_deg"]) == (0.5, 0.2, "given", "given")
    assert main([*base, "--placement-mm", "0.5"]) == 0  # the angle still from the covariance
    pm = json.loads(capsys.readouterr().out)["placement_margin"]
    assert (pm["mm"], pm["source_mm"]) == (0.5, "given") and pm["source_deg"] == "covariance"
    assert 0.01 <= pm["deg"] < 0.5


# -- a batch too small to calibrate is refused (issue 15) --


def _oracle_jacobian(scene, q) -> np.ndarray:
    """The corner Jacobian (N, 2M, 26) by central differences of OpenCV pixels through the
    oracle, the poses perturbed in result.json's chart, columns in mm and mrad."""
    X, Y = np.asarray(scene.T_cam_base), np.asarray(scene.T_M_target)
    out = []
    for qk in q:
        cols = []
        for i in range(26):
            h = 1e-7 if i < 14 or (i - 14) % 6 < 3 else 1e-6
            r = []
            for sgn in (1.0, -1.0):
                d = np.zeros(26)
                d[i] = sgn * h
                Xp = oracle.perturb_pose_body(X, d[14:20])
                Yp = oracle.perturb_pose_body(Y, d[20:26])
                r.append(_pixels(scene, qk, d[:14], Xp, Yp))
            cols.append((r[0] - r[1]) / (2 * h))
        out.append(np.array(cols).T * scene.unknown_scale())
    return np.array(out)


def _rank(A: np.ndarray) -> int:
    """Numerical rank with the package identifiability's relative threshold."""
    from spherical_calib.kinematics.identifiability import UNOBSERVABLE_RCOND

    sv = np.linalg.svd(A.reshape(-1, A.shape[-1]), compute_uv=False)
    return int(np.sum(sv > UNOBSERVABLE_RCOND * sv[0]))


def test_the_rank_rule_on_closed_form_cases():
    from spherical_calib.planning.information import undetermined

    s = np.ones(3)
    assert undetermined(np.eye(3), ("a", "b", "c"), s) == ()
    # Columns c = a + b: the direction (1, 1, -1) is undetermined; all three take part.
    A = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [2.0, 1.0, 3.0]])
    assert set(undetermined(A, ("a", "b", "c"), s)) == {"a", "b", "c"}
    # An unknown no row sees is the only one named.
    assert undetermined(np.array([[1.0, 0, 0], [0, 1.0, 0]]), ("a", "b", "c"), s) == ("c",)
    assert undetermined(np.zeros((0, 3)), ("a", "b", "c"), s) == ("a", "b", "c")


def test_small_batch_refused_when_rank_deficient_and_accepted_when_full(scene, files, capsys):
    """A picture determines at most 6 combinations (its pixels depend on the unknowns only
    through the board pose): 4 pictures can never determine the 26 unknowns. For the five-bar
    6 pictures cannot either (rank 24 by the oracle's Jacobian), 7 can: the planner's rule
    agrees with the oracle on both, refuses 6 and accepts 7."""
    from spherical_calib.planning import batch_is_calibratable, undetermined_unknowns
    from spherical_calib.planning.information import determined_rank

    same = np.tile(np.radians([[20.0, -10.0]]), (10, 1))  # ten copies of one picture
    assert determined_rank(scene, same) == 6 and not batch_is_calibratable(scene, same)
    rng = np.random.default_rng(3)
    q7 = rng.uniform(-np.radians(40), np.radians(40), (7, 2))
    A = _oracle_jacobian(scene, q7)
    assert determined_rank(scene, q7[:6]) == _rank(A[:6]) == 24
    assert determined_rank(scene, q7) == _rank(A) == 26
    assert undetermined_unknowns(scene, q7[:6]) and not undetermined_unknowns(scene, q7)
    base = ["plan", "--camera", str(files / "camera.json"), "--target",
            str(files / "target.json"), "--candidates", "100"]  # fmt: skip
    for n in (4, 6):
        assert main([*base, "--pictures", str(n)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        assert f"{n} pictures cannot be calibrated" in err and "--pictures 7" in err
    assert main([*base, "--pictures", "7", "--json"]) == 0
    q = np.array(json.loads(capsys.readouterr().out)["joints"])
    assert q.shape == (7, 2) and _rank(_oracle_jacobian(scene, q)) == 26


def test_next_batch_of_one_is_accepted_with_a_first_result(first_result):
    """With --model the first calibration's information counts: one more picture is fine."""
    scene = scene_from_result(first_result, default_camera(), default_target())
    p = plan_pictures(scene, 1, n_candidates=64, with_map=False)
    assert p.joints.shape == (1, 2) and p.undetermined == ()


# -- bad set-ups (issue 15) --


def test_a_mechanism_without_a_default_placement_needs_a_scene(files, tmp_path, capsys):
    from spherical_calib.kinematics.mechanism import load_mechanism
    from spherical_calib.kinematics.scene import scene_facing

    toml = tmp_path / "pantilt.toml"
    toml.write_text(
        '[mechanism]\ntype = "serial"\nname = "pan-tilt"\n'
        '[[mechanism.joint]]\ntype = "revolute"\ntheta_deg = 0.0\nd_m = 0.0\na_m = 0.0\n'
        "alpha_deg = -90.0\nlimits_deg = [-30.0, 30.0]\n"
        '[[mechanism.joint]]\ntype = "revolute"\ntheta_deg = 0.0\nd_m = 0.0\na_m = 0.05\n'
        "alpha_deg = 0.0\nlimits_deg = [-30.0, 30.0]\n"
    )
    base = ["plan", "--camera", str(files / "camera.json"), "--target",
            str(files / "target.json"), "--mechanism", str(toml), "--pictures", "12",
            "--candidates", "64"]  # fmt: skip
    assert main(base) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pantilt.toml" in err and "--scene" in err
    with pytest.raises(Exception, match="no built-in placement"):
        default_scene(default_camera(), default_target(), load_mechanism(toml))
    # With its placement given it plans.
    mech = load_mechanism(toml)
    T = mech.pose_and_jacobian(np.zeros(mech.n_params), mech.workspace_grid(5))[0]
    cam = default_camera()
    X, Y = scene_facing(T, default_target().size, float(cam.K[0, 0]), float(cam.width))
    scene_json = tmp_path / "scene.json"
    scene_json.write_text(json.dumps({"T_cam_base": {"matrix": X.tolist()},
                                      "T_M_target": {"matrix": Y.tolist()}}))  # fmt: skip
    assert main([*base, "--scene", str(scene_json)]) == 0


def test_model_of_a_mechanism_without_joint_space_is_refused(first_result, files, tmp_path, capsys):
    from spherical_calib.kinematics.mechanism import KnownPoses

    d = json.loads(first_result.read_text())
    d["mechanism"] = KnownPoses().to_toml_dict()["mechanism"]
    d["error_parameters"] = {}
    keep = [i for i, n in enumerate(d["covariance"]["order"]) if n.startswith("T_")]
    C = np.array(d["covariance"]["matrix"])
    d["covariance"] = {"order": [d["covariance"]["order"][i] for i in keep],
                       "matrix": C[np.ix_(keep, keep)].tolist()}  # fmt: skip
    for key in ("nominal_geometry", "calibrated_geometry", "fitted_rows"):
        d.pop(key, None)  # the five-bar's, not this mechanism's
    path = tmp_path / "known.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "plan.csv"
    argv = ["plan", "--camera", str(files / "camera.json"), "--target",
            str(files / "target.json"), "--model", str(path), "-o", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "known.json" in err and "no joint space" in err
    assert "Traceback" not in err and not out.exists()


# -- the set-up comparison shows a grid's risk (issue 15) --


def test_compare_shows_the_grid_pictures_lost_and_at_risk(scene):
    """A long lens: the grid over +-45 deg loses pictures at the expected placement (counted
    against OpenCV's projection of the board's outline through the oracle's kinematics) and
    has more at risk under the plan's constraints (20 px border, 3 mm / 0.5 deg)."""
    from spherical_calib.planning import compare_setups

    K = np.array(scene.camera.K)
    K[0, 0] = K[1, 1] = 5500.0
    tele = replace(scene, camera=Camera(scene.camera.image_size, K, scene.camera.dist))
    table = compare_setups(tele, 8, grids=(6,), fractions=(1.0,), distance_factors=(),
                           focal_factors=(), square_factors=(), n_candidates=100)  # fmt: skip
    row = next(r for r in table.rows if "grid" in r.label)
    q = grid_over(tele, 6, 1.0)
    w, h = tele.camera.image_size
    margins = []
    for qk in q:
        uv = board_pixels_cv2(tele.T_cam_base @ oracle.platform_pose(qk) @ tele.T_M_target,
                              tele.camera, tele.target)  # fmt: skip
        margins.append(min(uv[:, 0].min() + 0.5, w - 0.5 - uv[:, 0].max(),
                           uv[:, 1].min() + 0.5, h - 0.5 - uv[:, 1].max()))  # fmt: skip
    margins = np.array(margins)
    assert row.n_lost == np.count_nonzero(margins < 0) > 0
    assert row.n_pictures == len(q) - row.n_lost
    # Inside but within the 20 px border: at risk for sure; the 3 mm / 0.5 deg perturbations
    # move the board by at most f * (0.5 deg + 2 * 3 mm / 0.2 m) + a little ~ 220 px.
    assert row.n_at_risk >= np.count_nonzero((margins >= 0) & (margins < 20))
    assert row.n_at_risk <= np.count_nonzero((margins >= 0) & (margins < 250))
    assert row.n_at_risk > np.count_nonzero((margins >= 0) & (margins < 20))
    # Losing the pictures at risk can only lose information.
    assert row.pointing_rms_safe_arcmin is None or (
        row.pointing_rms_safe_arcmin >= row.pointing_rms_arcmin
    )
    plan_row = next(r for r in table.rows if r.label.startswith("plan"))
    assert (plan_row.n_lost, plan_row.n_at_risk) == (0, 0)
    text = table.table()
    assert "at risk" in text and "lost" in text and "placement margin +-3 mm" in text
