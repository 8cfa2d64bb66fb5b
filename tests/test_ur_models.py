"""The UR model table: DH FK against example-robot-data's URDFs, the generated descriptions against the table,
MuJoCo against Pinocchio for every model, limits, --robot-model / robot_model resolution, the sim table's layout
for every model, and the sim (hand-eye on the UR5e, the e2e pick on the UR5e and on a short and a long arm)."""
import argparse
import math

import numpy as np
import pinocchio as pin
import pytest

from robot.arms import ur_models as U
from robot.errors import RobotError
from robot.motion.kinematics import URKinematics, build_kinematics


def _urdf_tool0_in_base(model: pin.Model, q: np.ndarray) -> np.ndarray:
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    T_b = data.oMf[model.getFrameId("base")].homogeneous
    return np.linalg.inv(T_b) @ data.oMf[model.getFrameId("tool0")].homogeneous


@pytest.mark.parametrize("name", ["ur3", "ur5", "ur10"])
def test_cb_series_dh_table_agrees_with_example_robot_data(name):
    erd = pin.buildModelFromUrdf(str(U.erd_urdf_path(name)))
    generated = pin.buildModelFromXML(U.generate_urdf(name))
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.uniform(-2 * math.pi, 2 * math.pi, 6)
        T_dh = U.dh_fk(name, q)
        T_erd = _urdf_tool0_in_base(erd, q)
        assert np.abs(T_dh[:3, 3] - T_erd[:3, 3]).max() < 1e-6
        assert np.abs(T_dh[:3, :3] - T_erd[:3, :3]).max() < 1e-6
        assert np.abs(_urdf_tool0_in_base(generated, q) - T_erd).max() < 1e-6


@pytest.mark.parametrize("name", list(U.MODELS))
def test_kinematics_of_every_model_is_its_dh_table(name):
    k = URKinematics(model=name)
    rng = np.random.default_rng(2)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        assert np.abs(k.fk(q) - U.dh_fk(name, q)).max() < 1e-9
    m = U.get_model(name)
    np.testing.assert_allclose(k.velocity_limit, m.velocity)
    np.testing.assert_allclose(k.upper, m.upper)
    np.testing.assert_allclose(k.lower, m.lower)


def test_zero_pose_of_ur5e_is_its_published_dimensions():
    # stretched along base -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    T = build_kinematics("ur5e").fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997], atol=1e-12)


def test_models_differ_enough_to_tell_apart():
    """The connect check relies on it: the flange of a UR5 and a UR5e is centimetres apart at a working pose."""
    q = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])
    p = {n: U.dh_fk(n, q)[:3, 3] for n in U.MODELS}
    for a in U.MODELS:
        for b in U.MODELS:
            if a < b:
                assert np.linalg.norm(p[a] - p[b]) > 0.02, (a, b)


@pytest.mark.parametrize("name", list(U.MODELS))
def test_mujoco_arm_matches_pinocchio(name):
    from sim_scenes import scene as S

    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=0, seed=0, robot_model=name))
    k = URKinematics(model=name)
    tool0 = sc.model.body("tool0").id
    T_base_world = np.linalg.inv(sc.T_world_base)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(-math.pi, math.pi, 6)
        sc.set_arm_qpos(q)
        T = T_base_world @ sc.body_pose(tool0)
        assert np.abs(T[:3, 3] - k.fk(q)[:3, 3]).max() < 1e-6
        assert np.abs(T[:3, :3] - k.fk(q)[:3, :3]).max() < 1e-6
    m = sc.model
    arm_geoms = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name in U.LINK_NAMES]
    bodies = {m.body(m.geom_bodyid[g]).name for g in arm_geoms}
    assert bodies == set(U.LINK_NAMES)  # every moving link has collision geometry
    assert all(m.geom_contype[g] == 2 and m.geom_conaffinity[g] == 1 for g in arm_geoms)
    np.testing.assert_allclose(m.actuator_forcerange[:6, 1], U.get_model(name).effort)


def test_generated_links_stay_behind_the_flange():
    """No e-series link geometry pokes past the flange plane (the suction tool must be the first thing to touch)."""
    from sim_scenes import scene as S

    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=0, robot_model="ur5e"))
    m, d = sc.model, sc.data
    w3 = m.body("wrist_3_link").id
    T_tool0 = sc.body_pose(m.body("tool0").id)
    for g in range(m.ngeom):
        if m.geom_bodyid[g] == w3:
            centre_in_tool0 = np.linalg.inv(T_tool0) @ np.r_[d.geom_xpos[g], 1.0]
            half_len = m.geom_size[g, 1]
            assert centre_in_tool0[2] + half_len <= 1e-3


def test_unknown_model_and_cli_resolution():
    with pytest.raises(RobotError, match="unknown robot model 'ur7': use one of ur3, ur3e, ur5"):
        U.get_model("ur7")
    assert U.resolve_robot_model(None, None) == "ur5"
    assert U.resolve_robot_model("ur5e", None) == "ur5e"
    assert U.resolve_robot_model(None, "UR10e") == "ur10e"
    assert U.resolve_robot_model("ur5e", "ur5e") == "ur5e"
    with pytest.raises(RobotError, match="--robot-model ur5e but the robot config says robot_model: ur5"):
        U.resolve_robot_model("ur5e", "ur5")
    p = argparse.ArgumentParser()
    U.add_robot_model_arg(p)
    assert p.parse_args([]).robot_model is None
    assert p.parse_args(["--robot-model", "ur3e"]).robot_model == "ur3e"
    with pytest.raises(SystemExit):
        p.parse_args(["--robot-model", "ur7"])


def test_safety_template_starts_from_the_model(tmp_path):
    from robot.backends.safety import SafetyLimits, main

    p = tmp_path / "limits.yaml"
    assert main(["template", str(p), "--robot-model", "ur10e"]) == 0
    lim = SafetyLimits.from_yaml(p)
    np.testing.assert_allclose(lim.workspace_max[:2], [1.30, 1.30])
    np.testing.assert_allclose(lim.joint_max, U.get_model("ur10e").upper)
    ur5 = SafetyLimits.default_ur5()
    np.testing.assert_allclose(ur5.workspace_max, [0.85, 0.85, 1.0])  # the UR5 defaults are what they were


@pytest.mark.parametrize("model", list(U.MODELS))
@pytest.mark.slow
def test_sim_table_is_laid_out_for_every_model(model):
    """The sim runs any model: the table is laid out for the arm's size (the UR5's scaled with the reach, a pedestal
    under a shorter arm), the objects stand in that workspace off the base, every fixed survey view is reached
    within the IK tolerance, and over the workspace's corners and centre the arm reaches the pre-grasp pose and
    the straight grasp and lift lines with the elbow clear of the table."""
    from robot.motion.controller import pose_error
    from robot.geometry.frames import look_at
    from robot.tasks.pbvs import PBVSConfig, PBVSPicker
    from robot.tasks.sim_setup import OBSERVE_TARGETS_BASE, SimWorld, card_from_model, object_model
    from sim_scenes.scene import WORKSPACE_X, sim_layout

    lay = sim_layout(model)
    arm = U.get_model(model)
    assert lay.scale == pytest.approx(arm.reach / 0.85)
    if model in ("ur5", "ur5e"):  # the UR5's table is the one the module constants describe
        assert (lay.scale, lay.pedestal, lay.workspace_x) == (1.0, 0.0, WORKSPACE_X)
    assert (lay.pedestal > 0) == (arm.reach < 0.85)
    world = SimWorld("drill", 3, 1, robot_model=model)
    try:
        sc, b = world.scene, world.backend
        T_bw = np.linalg.inv(sc.T_world_base)
        assert np.isclose(T_bw[2, 3], -lay.pedestal) and lay.table_z == -lay.pedestal
        for i in range(len(sc.instances)):
            p = (T_bw @ sc.instance_pose(i))[:3, 3]
            assert lay.workspace_x[0] - 1e-3 <= p[0] <= lay.workspace_x[1] + 1e-3
            assert lay.workspace_y[0] - 1e-3 <= p[1] <= lay.workspace_y[1] + 1e-3
            assert abs(p[2] - lay.table_z) < 0.01  # on the table, not on the pedestal or the arm
        card = card_from_model(object_model("drill"))
        T_view = np.eye(4)
        T_view[:3, 3] = [-0.3, 0.0, 0.3]  # a support view 45 deg up
        if lay.scale >= 1.0:  # the UR5's views, unchanged
            assert world.survey_elevations() is None and world.view_candidates(T_view, 0.0) is None
        else:  # a short arm looks down more steeply: the camera's standoff toward the robot scales with the table
            els = world.survey_elevations()
            assert all(e > d for e, d in zip(els, (55.0, 65.0, 75.0)))
            assert np.allclose(np.cos(np.radians(els)), lay.scale * np.cos(np.radians([55.0, 65.0, 75.0])), atol=2e-3)
            cands = world.view_candidates(T_view, 0.0)
            assert cands[0][0] == pytest.approx(np.degrees(np.arccos(lay.scale * np.cos(np.radians(45.0)))), abs=0.1)
            assert len(cands) == len(PBVSConfig.view_candidates) and all(c[0] > 45.0 for c in cands)
        q_obs = world.observation_joints(float(card.size[2]))
        assert len(q_obs) >= 2
        for q in q_obs:
            T_cam = b.kin.fk(q, "camera")
            centres = [np.array([lay.scale * x, lay.scale * y, lay.table_z + 0.5 * card.size[2]])
                       for x, y in OBSERVE_TARGETS_BASE]
            seen = [c for c in centres if np.allclose(look_at(T_cam[:3, 3], c)[:3, 2], T_cam[:3, 2], atol=1e-3)]
            assert seen, "a survey view looks at none of its targets"
        cfg = PBVSConfig(elbow_min_z=world.elbow_min_z)
        picker = PBVSPicker(b, b.ctrl, card, cfg, lambda m: None)
        T_tcp = b.kin.frame_offset("tcp")
        for x in (lay.workspace_x[0], np.mean(lay.workspace_x), lay.workspace_x[1]):
            for y in (lay.workspace_y[0], 0.0, lay.workspace_y[1]):
                if x != np.mean(lay.workspace_x) and y == 0.0:
                    continue
                T_obj = np.eye(4)
                T_obj[:3, 3] = [x, y, lay.table_z]
                T_grasp = picker.grasp_tcp_pose(T_obj)
                T_pre = T_grasp.copy()
                T_pre[2, 3] += cfg.pregrasp_m
                res = picker.ik(T_pre, "tcp")
                assert res.converged and picker.arm_clear(res.q), (x, y, res.pos_err)
                assert pose_error(b.kin.fk(res.q, "tcp"), T_pre)[0] < 1e-3
                path = b.ctrl.linear_path(res.q, T_grasp @ np.linalg.inv(T_tcp), "tool0")
                T_up = T_grasp.copy()
                T_up[2, 3] += cfg.lift_m
                b.ctrl.linear_path(path[-1], T_up @ np.linalg.inv(T_tcp), "tool0")
    finally:
        b.close()


def test_near_base_view_of_a_big_arm_is_refused_not_approximated():
    """A UR10 asked for the UR5 table's centre survey view (camera 0.45 m from a point 0.5 m out, 60 deg up: the
    wrist would sit over the base, at the shoulder singularity) gets no joints: the IK stalls centimetres short
    and says so (converged False), and the sim's survey skips such a view instead of moving to a pose that far
    off; on the UR10's own table (sim_layout) the same view, scaled, is reached."""
    from robot.motion.controller import Controller
    from robot.geometry.frames import look_at
    from sim_scenes.scene import WRIST_CAMERA_OFFSET, _wrist_camera_R, make_pose, sim_layout

    kin = URKinematics(T_tool0_camera=make_pose(_wrist_camera_R(), WRIST_CAMERA_OFFSET), model="ur10")
    ctrl = Controller(kin)
    q0 = np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0])
    el = math.radians(60)
    for k in (1.0, sim_layout("ur10").scale):
        target = np.array([0.5 * k, 0.0, 0.05])
        eye = target + 0.45 * np.array([-math.cos(el), 0.0, math.sin(el)])
        res = ctrl.solve_ik(q0, look_at(eye, target), "camera", max_steps=800)
        if k == 1.0:
            assert not res.converged and res.pos_err > 0.005
        else:
            assert res.converged and res.pos_err <= 1e-4


@pytest.mark.slow
def test_sim_hand_eye_on_ur5e(tmp_path):
    """calib.handeye --backend sim --robot-model ur5e: the e-Series arm moves the camera over the board and the
    solved mount is the scene's."""
    from calib.boards import parse_board_spec
    from calib.handeye import main
    from calib.sim_views import DEFAULT_SIM_BOARD, build_board_scene
    from robot.io.cards import load_handeye_file

    out = tmp_path / "he.yaml"
    assert main(["--backend", "sim", "--robot-model", "ur5e", "--views", "10", "--out", str(out)]) == 0
    scene, _ = build_board_scene(parse_board_spec(DEFAULT_SIM_BOARD), robot_model="ur5e")
    X = load_handeye_file(out)
    assert np.linalg.norm(X[:3, 3] - scene.T_tool0_camera[:3, 3]) < 1e-3
    assert np.degrees(np.linalg.norm(pin.log3(X[:3, :3].T @ scene.T_tool0_camera[:3, :3]))) < 0.3


@pytest.mark.slow
@pytest.mark.parametrize("model", ["ur5e", "ur3e", "ur10"])
def test_pick_on_other_models(model):
    """The e2e sim pick (as tests/test_pick.py on the UR5) on the e-Series UR5 (the same table), and on a short and
    a long arm (the table laid out for their size): same checks."""
    from types import SimpleNamespace

    from anyokp import AnyOKP
    from robot.tasks.pick import PickRun, setup_sim

    args = SimpleNamespace(object="drill", card=None, scene_object=None, instances=3, seed=1001, distractors=0,
                           camera_file=None, handeye_file=None, dry_run=False, robot_model=model)
    lines = []
    setup = setup_sim(args, AnyOKP(backbone="effnet_lite0"), lines.append)
    try:
        assert setup.robot_model == model and setup.backend.kin.robot_model == model
        s = PickRun(setup, "nearest", 3, lines.append).run()
    finally:
        for close in setup.closers:
            close()
    assert s["success"], f"{s.get('reason')}\n" + "\n".join(lines)
    gt = s["ground_truth"]
    assert gt["chosen_lift_m"] >= 0.10 and gt["others_moved_max_m"] < 0.02 and gt["pose_error_mm"] < 25.0
    assert any(line.startswith(f"sim: {model},") for line in lines)


def test_hand_eye_on_a_ur5e_takes_the_model_from_robot_yaml(monkeypatch, tmp_path, capsys):
    """calib.handeye --backend rtde on a recording-fake UR5e: without robot_model the connect check names ur5e
    (exit 2, nothing moved); with robot_model: ur5e the views are planned with the UR5e; a contradicting
    --robot-model is refused before connecting."""
    import json

    import yaml
    from fakes.ur_rtde import FakeUR
    from test_calib_handeye import B_TRUE, K, SPEC, X_TRUE

    import robot.io.camera
    from calib.boards import board_image, warp_board_view
    from calib.handeye import main
    from calib.view_plan import look_at, pink_ik
    from robot.backends.rtde import RTDEInterfaces

    ik = pink_ik("ur5e")
    c = B_TRUE[:3, 3] + B_TRUE[:3, :3] @ SPEC.center
    q0 = ik(np.array([np.pi, -1.57, 1.57, -1.57, -1.57, 0]),
            look_at(c + [0.02, 0.01, 0.4], c, B_TRUE[:3, 1]) @ np.linalg.inv(X_TRUE))
    ur = FakeUR(q0=q0, fk=build_kinematics("ur5e").fk, move_polls=1)
    img = board_image(SPEC, 100)

    class BoardCamera:
        def read(self):
            return warp_board_view(img, K, np.linalg.inv(ur.T_tool0() @ X_TRUE) @ B_TRUE, 640, 480)

        def close(self): ...

    monkeypatch.setattr(RTDEInterfaces, "ur_rtde", classmethod(lambda cls: ur.interfaces()))
    monkeypatch.setattr(robot.io.camera, "open_camera", lambda source, **kw: BoardCamera())
    cam = tmp_path / "camera.yaml"
    cam.write_text(yaml.safe_dump({"width": 640, "height": 480, "K": K.tolist(), "dist": [0.0] * 5}))
    cfg = tmp_path / "robot.yaml"
    cfg.write_text("robot_model: ur5e\n")
    base = ["--backend", "rtde", "--robot-ip", "10.0.0.2", "--camera", "0", "--board", str(SPEC),
            "--camera-file", str(cam), "--views", "10", "--dry-run"]
    assert main(base) == 2
    assert "this robot matches ur5e, not ur5" in capsys.readouterr().err and ur.motion_calls() == []
    assert main(base + ["--robot-config", str(cfg), "--robot-model", "ur5"]) == 2
    assert "--robot-model ur5 but the robot config says robot_model: ur5e" in capsys.readouterr().err
    assert main(base + ["--robot-config", str(cfg)]) == 0
    planned = json.loads(capsys.readouterr().out)
    assert planned["planned_views"] >= 8 and ur.motion_calls() == []
