"""The MuJoCo world: FK agrees with Pinocchio, camera mounts, seeded placement, settling, determinism, planes."""
import math

import numpy as np
import pytest

from anyokp.errors import AnyOKPError
from sim_scenes import scene as S
from sim_scenes.objects import OBJECTS


@pytest.fixture(scope="module")
def robot_scene():
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=3, seed=3))
    sc.settle()
    return sc


def test_fk_matches_pinocchio(robot_scene):
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromUrdf(str(S.ur5_urdf_path()))
    data = model.createData()
    fid, bid = model.getFrameId("tool0"), model.getFrameId("base")
    tool0 = robot_scene.model.body("tool0").id
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(-math.pi, math.pi, 6)
        robot_scene.set_arm_qpos(q)
        pin.framesForwardKinematics(model, data, q)
        T_pin = data.oMf[fid].homogeneous  # Pinocchio's universe is the URDF world = base_link = our world
        T_mj = robot_scene.body_pose(tool0)
        assert np.abs(T_mj[:3, 3] - T_pin[:3, 3]).max() < 1e-6
        assert np.abs(T_mj[:3, :3] - T_pin[:3, :3]).max() < 1e-6
        np.testing.assert_allclose(robot_scene.T_world_base, data.oMf[bid].homogeneous, atol=1e-9)
        np.testing.assert_allclose(robot_scene.arm_qpos(), q, atol=1e-12)
    robot_scene.set_arm_qpos(S.HOME_Q)


def test_wrist_camera_mount_is_the_exported_hand_eye(robot_scene):
    T_tool0 = robot_scene.body_pose(robot_scene.model.body("tool0").id)
    T_cam = robot_scene.camera_pose("wrist")
    np.testing.assert_allclose(np.linalg.inv(T_tool0) @ T_cam, robot_scene.T_tool0_camera, atol=1e-9)
    tcp = robot_scene.data.site_xpos[robot_scene.model.site("tcp").id]
    np.testing.assert_allclose((T_tool0 @ robot_scene.T_tool0_tcp)[:3, 3], tcp, atol=1e-9)
    K = robot_scene.camera_K("wrist", 640, 480)
    hfov = 2 * math.degrees(math.atan(320 / K[0, 0]))
    assert 60 <= hfov <= 70


def test_home_pose_looks_down_at_the_workspace(robot_scene):
    robot_scene.set_arm_qpos(S.HOME_Q)
    T_cam = robot_scene.camera_pose("wrist")
    z = T_cam[:3, 2]
    assert z[2] < -0.8  # looking down
    hit = T_cam[:3, 3] + z * (-T_cam[2, 3] / z[2])  # optical axis meets the table
    hit_base = np.linalg.inv(robot_scene.T_world_base) @ np.r_[hit, 1.0]
    assert S.WORKSPACE_X[0] < hit_base[0] < S.WORKSPACE_X[1] and abs(hit_base[1]) < 0.1


def test_objects_settle_at_rest_without_interpenetration(robot_scene):
    lin, ang = robot_scene.object_speeds()
    assert lin < 5e-3 and ang < 5e-2
    assert all(depth <= 1e-3 for _, _, depth in robot_scene.penetrations())
    for i in robot_scene.target_indices():
        T = robot_scene.instance_pose(i)
        assert abs(T[2, 3]) < 3e-3 and T[2, 2] > 0.999  # resting upright on the table


def test_targets_placed_in_workspace_with_bounded_yaw():
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=3, seed=11, yaw_range_deg=20.0, with_robot=False))
    centre = sc.T_world_base @ np.array([*S.SUPPORT_POSITION_BASE, 0.0, 1.0])
    ref = S.reference_yaw(sc.object_model, centre[:3])
    xy = []
    for i in sc.target_indices():
        T_base = np.linalg.inv(sc.T_world_base) @ sc.instance_pose(i)
        assert S.WORKSPACE_X[0] <= T_base[0, 3] <= S.WORKSPACE_X[1]
        assert S.WORKSPACE_Y[0] <= T_base[1, 3] <= S.WORKSPACE_Y[1]
        T = sc.instance_pose(i)
        dyaw = (math.atan2(T[1, 0], T[0, 0]) - ref + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(dyaw)) <= 20.0 + 1e-6
        xy.append((T[:2, 3], math.atan2(T[1, 0], T[0, 0])))
    rect = S.footprint_rect(sc.object_model)
    assert np.allclose(rect[1] - rect[0], sc.object_model.size[:2], atol=0.01)
    quads = [S._corners(rect, p, yaw, 0.0) for p, yaw in xy]
    for a in range(len(quads)):
        for b in range(a + 1, len(quads)):
            assert not S._overlap(quads[a], quads[b])


def test_same_seed_same_image_bytes_and_other_seed_differs():
    from sim_scenes.render import Renderer

    imgs = []
    for seed in (5, 5, 6):
        sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=2, seed=seed, with_robot=False))
        sc.settle()
        with Renderer(sc, 320, 240) as r:
            imgs.append(r.rgb("overview").tobytes())
    assert imgs[0] == imgs[1]
    assert imgs[0] != imgs[2]


def test_survey_camera_takes_the_given_pose():
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=1, with_robot=False))
    T = S.orbit_pose([-0.45, 0.05, 0.02], 30.0, 50.0, 0.5, roll_deg=7.0)
    sc.set_survey_camera(T)
    np.testing.assert_allclose(sc.camera_pose("survey"), T, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(T[:3, 3] - [-0.45, 0.05, 0.02]), 0.5)
    with pytest.raises(AnyOKPError):
        sc.camera_pose("nope")


@pytest.mark.slow
def test_suction_pad_lifts_a_box():
    """Suction on over a paper box, then the arm rises: the box comes along (adhesion, no weld)."""
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=1, seed=0))
    sc.settle()
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromUrdf(str(S.ur5_urdf_path()))
    data = model.createData()
    fid = model.getFrameId("tool0")
    obj = sc.object_model
    T_tcp_goal = sc.instance_pose(0) @ obj.grasp_pose  # TCP at the grasp, z into the object
    T_tool0_goal = T_tcp_goal @ np.linalg.inv(sc.T_tool0_tcp)

    def ik(T_goal, q):
        target = pin.SE3(T_goal[:3, :3], T_goal[:3, 3])
        for _ in range(100):
            pin.framesForwardKinematics(model, data, q)
            err = pin.log6(data.oMf[fid].actInv(target)).vector
            q = q + np.linalg.lstsq(pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL), err, rcond=None)[0]
        return q

    above = T_tool0_goal.copy()
    above[2, 3] += 0.003  # 3 mm above the face: within the adhesion gap
    q_grasp = ik(above, S.HOME_Q.copy())
    sc.set_arm_qpos(q_grasp)
    sc.set_suction(True)
    sc.step(200)
    assert sc.pad_contacts() == [0]
    lifted = above.copy()
    lifted[2, 3] += 0.10
    q_up = ik(lifted, q_grasp)
    for a in np.linspace(0, 1, 300):
        sc.set_arm_ctrl((1 - a) * q_grasp + a * q_up)
        sc.step(2)
    sc.step(250)
    assert sc.instance_pose(0)[2, 3] > 0.08
    sc.set_suction(False)
    sc.step(500)
    assert sc.instance_pose(0)[2, 3] < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_build_each_object(name):
    sc = S.build_scene(S.SceneConfig(object=name, n_instances=2, seed=1, distractors=1 if len(OBJECTS) > 1 else 0))
    sc.settle()
    assert [i.object for i in sc.instances[:2]] == [name, name]
    assert all(i.is_target for i in sc.instances[:2])
    assert all(sc.model.body(i.body_id).name == i.name for i in sc.instances)
    assert all(d <= 1e-3 for _, _, d in sc.penetrations())
    assert sc.object_speeds()[0] < 5e-3
    az, el = S.support_view(name)
    assert 45 <= el <= 60 and 0 <= az < 360


def test_textured_plane_image_mapping():
    """TexturedPlane: image top-left corner at (-w/2, +h/2) of the plane frame, seen from the +z side."""
    from sim_scenes.render import Renderer

    img = np.zeros((64, 64, 3), np.uint8)
    img[:32, :32] = (255, 0, 0)  # top-left red
    img[:32, 32:] = (0, 255, 0)  # top-right green
    img[32:, :32] = (0, 0, 255)  # bottom-left blue
    img[32:, 32:] = (255, 255, 255)
    pose = S.make_pose(np.eye(3), [-0.45, 0.0, 0.25])  # above any object
    plane = S.TexturedPlane("board", img, (0.2, 0.2), pose)
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=1, with_robot=False, planes=[plane]))
    # look straight down, image x along world +x, image y along world -y (so the board appears unmirrored)
    T = S.make_pose(np.diag([1.0, -1.0, -1.0]), [-0.45, 0.0, 0.7])
    sc.set_survey_camera(T)
    from sim_scenes.render import project_points

    K = sc.camera_K("survey", 320, 240)
    with Renderer(sc, 320, 240) as r:
        rgb = r.rgb("survey")
    for (px, py), colour in {(-0.05, 0.05): 0, (0.05, 0.05): 1, (-0.05, -0.05): 2}.items():
        uv, _ = project_points(np.array([[-0.45 + px, py, 0.25]]), T, K)
        u, v = np.rint(uv[0]).astype(int)
        pix = rgb[v, u].astype(int)
        assert pix.argmax() == colour and pix.max() > 80, (px, py, pix)


def test_empty_table_scene():
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=0))
    sc.settle()
    assert sc.instances == [] and sc.object_speeds() == (0.0, 0.0)


def test_bad_config_raises_clear_errors():
    with pytest.raises(AnyOKPError, match="unknown object"):
        S.build_scene(S.SceneConfig(object="teapot_xyz"))
    with pytest.raises(AnyOKPError, match="n_instances"):
        S.build_scene(S.SceneConfig(object="paper_box", n_instances=-1))
    with pytest.raises(AnyOKPError, match="support"):
        S.build_scene(S.SceneConfig(object="paper_box", n_instances=2, support=True))
    sc = S.build_scene(S.SceneConfig(object="paper_box", n_instances=1, with_robot=False))
    with pytest.raises(AnyOKPError, match="with_robot"):
        sc.set_arm_qpos(np.zeros(6))
