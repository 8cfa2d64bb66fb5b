"""The MuJoCo world: a textured table, a UR arm (`SceneConfig.robot_model`, default the UR5 of
example-robot-data; its URDF is `robot.arms.ur_models.robot_description`, the one Pinocchio loads) with a suction cup
and a wrist camera, and 1-4 instances of one object (plus distractors) at random non-overlapping poses, all
generated from a seed.

World frame: z up, table top at z = 0, the arm's `base_link` above the origin (on the table for a UR5-size arm,
on a pedestal for a smaller one: `sim_layout`). The robot's `base` frame (the URDF's, which Pinocchio and the
controller use) is yawed by pi from `base_link`, so "in front of the robot" is world -x; `Scene.T_world_base`
converts. Cameras are reported in the OpenCV convention (x right, y down, z forward).
"""
from __future__ import annotations

import math
import site
import sysconfig
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from anyokp.errors import AnyOKPError

from . import textures

ARM_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
              "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
_URDF_REL = Path("cmeel.prefix/share/example-robot-data/robots/ur_description")
_ARM_BODIES = ["shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link"]

# Position servos (DESIGN.md sim facts): big joints kp 3500 / 150 Nm, wrist joints kp 3000 / 28 Nm.
_KP = [3500.0, 3500.0, 3500.0, 3000.0, 3000.0, 3000.0]
_ARMATURE = 0.1
_JOINT_DAMPING = 2.0
# The URDF's wrist inertias are ~40x too large; solid-cylinder values for the same masses (radius, length in m).
_WRIST_CYLINDERS = {"wrist_1_link": (0.045, 0.12), "wrist_2_link": (0.045, 0.12), "wrist_3_link": (0.045, 0.03)}

# Suction tool on the flange: a stem and a 3x3x2 cm pad whose face is the TCP.
STEM_LENGTH = 0.08
STEM_RADIUS = 0.011
PAD_HALF = np.array([0.015, 0.015, 0.01])
TCP_OFFSET = STEM_LENGTH + 2 * PAD_HALF[2]  # pad face along tool0 z
SUCTION_GAP = 0.004
SUCTION_GAIN = 50.0  # N, about 10x the weight of the heaviest (0.5 kg) object
NOSLIP_ITERATIONS = 5  # no-slip solver passes where an object rests on another (see build_scene)

# Wrist camera: 640x480 with fx = fy = 500 px (65.2 deg horizontal field of view), on a bracket 8.5 cm to the
# side of the tool axis at the flange plane, tilted 17 deg toward the axis so that both the pad's lower edge
# (bottom of the image) and the objects under the pad at pre-grasp height are in view.
CAMERA_WIDTH, CAMERA_HEIGHT, CAMERA_FOCAL_PX = 640, 480, 500.0
WRIST_FOVY_DEG = math.degrees(2 * math.atan(CAMERA_HEIGHT / 2 / CAMERA_FOCAL_PX))
WRIST_CAMERA_OFFSET = np.array([0.0, -0.085, 0.01])
WRIST_CAMERA_TILT_DEG = 17.0

# Objects are placed in this rectangle of the robot's `base` frame (reachable, in front of the robot): the UR5's
# layout; other arm sizes get it scaled (`sim_layout`).
WORKSPACE_X = (0.30, 0.65)
WORKSPACE_Y = (-0.30, 0.30)
SUPPORT_POSITION_BASE = np.array([0.47, 0.0])
LAYOUT_REACH = 0.85  # m: the reach of the arm (UR5, UR5e) the constants above are laid out for
VIEW_HEIGHT = 0.60  # m above the table: about where the survey and servo views stand (set by the camera and objects)

# Arm configurations: HOME looks down at the workspace centre with the wrist camera; PARK lies back, behind the
# robot (world +x), out of every dataset camera's view.
HOME_Q = np.array([2.8652, -1.7941, 1.5921, -1.3688, -1.5708, 2.8652])  # tool0 at base (0.40, 0, 0.50), z down
PARK_Q = np.array([0.0, -0.34, 0.32, -0.38, 1.57, 0.0])  # every link at world x > 0.12 m, z < 0.25 m

_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up; OpenCV along +z with y down


@dataclass
class TexturedPlane:
    """A flat textured board (e.g. a ChArUco target) of `size` = (w, h) metres with `pose` (4x4, world).

    The plane frame's origin is the image centre and its z axis the visible normal; image column u runs
    along +x and image row v along -y, so the image's top-left corner is at (-w/2, +h/2, 0) in the plane frame.
    """

    name: str
    image: np.ndarray
    size: tuple[float, float]
    pose: np.ndarray


@dataclass
class SceneConfig:
    """What to build. `object` is a name in `sim_scenes.objects.OBJECTS` (or an ObjectModel-like object).
    Distractors that do not fit beside the targets are left out (`Scene.instances` lists what is there)."""

    object: Any = "drill"
    n_instances: int = 2
    seed: int = 0
    yaw_range_deg: float = 60.0
    distractors: int = 0
    with_robot: bool = True
    support: bool = False  # one instance, canonical pose, clean background, other lighting
    planes: list[TexturedPlane] = field(default_factory=list)
    randomize_appearance: bool = True
    asset_dir: Path | None = None  # where texture PNGs go (default: a per-process cache dir)
    # instances in a row, touching or nearly touching (1-8 mm); where the object allows (ObjectModel.crossing_x) the
    # last of them lies across the first one's handle instead, where it fits
    clutter: bool = False
    robot_model: str = "ur5"  # a name in robot.arms.ur_models.MODELS (ur3, ur3e, ur5, ur5e, ur10, ur10e)
    places: bool = False  # the `bin` and the `shelf` beside the workspace (SimPlace, PLACES), where picks put objects


@dataclass(frozen=True)
class SimPlace:
    """A place beside the workspace (UR5 layout, base frame; scaled with the layout): its centre on the table, its
    inner extents (along base x, base y), the height of its floor above the table and of its walls (0: none).
    Objects put there stand on z = table + floor, yaw `yaw_deg`."""

    name: str
    centre: tuple[float, float]
    inner: tuple[float, float]
    floor: float
    walls: float
    yaw_deg: float = 0.0


#: The sim's places, beside the robot's base right and left as it looks at the workspace: a tray with 6 cm walls
#: and a 10 cm high shelf, clear of where `_place` may stand objects (distractors up to 10 cm outside the workspace,
#: plus half their diagonal) and within the UR5's reach with a held drill at its carry height (the bin's nearer three
#: of its four drill spots; it is 44 cm deep, two hammers side by side, its near wall where it stood before).
PLACES = (SimPlace("bin", (-0.08, -0.59), (0.30, 0.44), 0.0, 0.06),
          SimPlace("shelf", (-0.08, 0.55), (0.30, 0.30), 0.10, 0.0))
PLACE_WALL = 0.008  # wall thickness (m)


def _add_places(spec: mujoco.MjSpec, layout: "SimLayout") -> None:
    """The PLACES as static boxes on the table (objects and the arm collide with them)."""
    k = layout.scale
    for pl in PLACES:
        cx, cy = (-k * pl.centre[0], -k * pl.centre[1])  # world = base yawed by pi
        ix, iy = k * pl.inner[0], k * pl.inner[1]
        kw = dict(rgba=[0.35, 0.45, 0.6, 1], friction=[0.8, 0.005, 0.0001], contype=1, conaffinity=1)
        if pl.floor > 0:
            spec.worldbody.add_geom(name=f"{pl.name}_top", type=mujoco.mjtGeom.mjGEOM_BOX,
                                    size=[ix / 2, iy / 2, pl.floor / 2], pos=[cx, cy, pl.floor / 2], **kw)
        if pl.walls > 0:
            t, h = PLACE_WALL, pl.walls
            for n, (sx, sy, px, py) in enumerate(((ix / 2 + t, t / 2, 0, iy / 2 + t / 2), (ix / 2 + t, t / 2, 0, -iy / 2 - t / 2),
                                                 (t / 2, iy / 2, ix / 2 + t / 2, 0), (t / 2, iy / 2, -ix / 2 - t / 2, 0))):
                spec.worldbody.add_geom(name=f"{pl.name}_wall{n}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx, sy, h / 2],
                                        pos=[cx + px, cy + py, pl.floor + h / 2], **kw)


@dataclass
class SceneInstance:
    """One object in the scene: body name (= prefix), category, body id, whether it is a target instance."""

    name: str
    object: str
    body_id: int
    is_target: bool


@dataclass(frozen=True)
class SimLayout:
    """Where the arm and the objects stand for one arm size. The UR5's layout (scale 1, no pedestal) is the one the
    module constants describe. Another arm gets the horizontal layout scaled by its reach over the UR5's (the
    workspace rectangle, the support position, the table), so that objects lie where the arm is dexterous: not over
    its base, where the wrist meets the shoulder singularity, nor at the edge of its reach. Heights are not scaled:
    the views' height above the table comes from the camera and the objects, so an arm shorter than the UR5 stands
    on a pedestal that makes up what its scaled reach lacks, (1 - scale) * VIEW_HEIGHT."""

    robot_model: str
    scale: float
    pedestal: float  # m: height of `base_link` above the table top
    base_radius: float  # m: radius of the arm's base (and its pedestal)
    sweep_radius: float = 0.0  # m: the shoulder's sweep about the base axis (its motor housing, low): no object within

    @property
    def workspace_x(self) -> tuple[float, float]:
        """Base-frame x range of the object positions (m)."""
        return (self.scale * WORKSPACE_X[0], self.scale * WORKSPACE_X[1])

    @property
    def workspace_y(self) -> tuple[float, float]:
        """Base-frame y range of the object positions (m)."""
        return (self.scale * WORKSPACE_Y[0], self.scale * WORKSPACE_Y[1])

    @property
    def centre(self) -> np.ndarray:
        """Base-frame xy of the workspace's reference point (the support position, scaled)."""
        return self.scale * SUPPORT_POSITION_BASE

    @property
    def table_z(self) -> float:
        """Height of the table top in the robot's base frame (m); +0.0 without a pedestal, as the base frame gives."""
        return 0.0 - self.pedestal

    @property
    def T_world_base(self) -> np.ndarray:
        """The robot's `base` frame in the world (yawed by pi, raised by the pedestal)."""
        return make_pose(rot_z(math.pi), [0.0, 0.0, self.pedestal])


def sim_layout(robot_model: str = "ur5") -> SimLayout:
    """The layout of the sim table for a UR model (robot.arms.ur_models): see SimLayout."""
    from robot.errors import RobotError
    from robot.arms.ur_models import get_model

    try:
        arm = get_model(robot_model)
    except RobotError as e:
        raise AnyOKPError(str(e)) from None
    scale = arm.reach / LAYOUT_REACH
    # the shoulder-lift housing stands out shoulder_offset from the base axis, one upper-arm radius thick, at the
    # shoulder's height: an object nearer the base than that is hit whenever the arm pans (seen in the pick bench)
    sweep = arm.shoulder_offset + arm.radius[1] + 0.03
    return SimLayout(arm.name, scale, max(0.0, (1.0 - scale) * VIEW_HEIGHT), 1.5 * arm.radius[0], sweep)


def ur5_urdf_path() -> Path:
    """The example-robot-data `ur5_robot.urdf` (the same file Pinocchio loads)."""
    roots = [Path(p) for p in site.getsitepackages()] + [Path(sysconfig.get_paths()["purelib"])]
    for r in roots:
        p = r / _URDF_REL / "urdf" / "ur5_robot.urdf"
        if p.is_file():
            return p
    raise AnyOKPError("example-robot-data's ur5_robot.urdf not found: install it with `pip install example-robot-data`")


def _resolve_object(obj: Any):
    """A name from the objects registry, or an ObjectModel-like object passed through."""
    if isinstance(obj, str):
        from .objects import get_object

        return get_object(obj)
    if not hasattr(obj, "add_to") or not hasattr(obj, "keypoints_3d"):
        raise AnyOKPError(f"SceneConfig.object must be an object name or an ObjectModel, not {type(obj).__name__}")
    return obj


def rot_z(yaw: float) -> np.ndarray:
    """3x3 rotation about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_pose(R: np.ndarray, t) -> np.ndarray:
    """4x4 pose from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll_deg: float = 0.0) -> np.ndarray:
    """OpenCV-convention camera pose (4x4, world) at `eye` looking at `target`, image up as close to `up` as possible."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise AnyOKPError("look_at: the camera position equals the target: move the camera away from it")
    z /= n
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    if roll_deg:
        R = R @ rot_z(math.radians(roll_deg))
    return make_pose(R, eye)


def orbit_pose(target, azimuth_deg: float, elevation_deg: float, distance: float, roll_deg: float = 0.0) -> np.ndarray:
    """Camera pose on a sphere around `target` (world azimuth from +x, elevation above the table), looking at it."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    eye = np.asarray(target, float) + distance * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    return look_at(eye, target, roll_deg=roll_deg)


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, float).ravel())
    return q


class Scene:
    """A compiled scene with its physics state; poses are 4x4 world matrices unless named otherwise."""

    def __init__(self, config: SceneConfig, spec: mujoco.MjSpec, instances: list[tuple[str, str, bool]],
                 obj_model: Any, T_world_base: np.ndarray):
        self.config = config
        self.spec = spec
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.object_model = obj_model
        self.T_world_base = T_world_base
        self.arm_joint_names = list(ARM_JOINTS)
        self.robot_model = config.robot_model
        m = self.model
        self.instances = [SceneInstance(n, o, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n), t)
                          for n, o, t in instances]
        self.has_robot = config.with_robot
        self.T_tool0_camera = make_pose(_wrist_camera_R(), WRIST_CAMERA_OFFSET)
        self.T_tool0_tcp = make_pose(np.eye(3), [0.0, 0.0, TCP_OFFSET])
        root = m.body_rootid
        if self.has_robot:
            self._arm_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
            self._arm_dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
            self._arm_act = np.array([m.actuator(f"{j}_pos").id for j in ARM_JOINTS])
            self._suction_act = m.actuator("suction").id
            self._pad_body = m.body("suction_pad").id
            self._robot_geom = root[m.geom_bodyid] == root[self._pad_body]  # geom id -> part of the robot
        self._free_dadr = np.array([m.jnt_dofadr[m.body_jntadr[i.body_id]] for i in self.instances], int)
        inst_of_root = np.full(m.nbody, -1, np.int32)
        for k, inst in enumerate(self.instances):
            inst_of_root[inst.body_id] = k
        self.geom_instance = inst_of_root[root[m.geom_bodyid]]  # geom id -> instance index or -1
        if self.has_robot:
            self.set_arm_qpos(HOME_Q)
        mujoco.mj_forward(m, self.data)

    # --- robot ---------------------------------------------------------------------------------------------
    def _need_robot(self) -> None:
        if not self.has_robot:
            raise AnyOKPError("this scene was built with with_robot=False: build it with the robot to move the arm")

    def set_arm_qpos(self, q) -> None:
        """Teleport the arm joints and set the servo targets to match (scene setup and datasets; the last
        millimetre of an arrived move, robot.backends.sim.SimBackend._run)."""
        self._need_robot()
        q = np.asarray(q, float).ravel()
        if q.shape != (6,):
            raise AnyOKPError(f"arm joint vector has {q.size} values: give 6 (shoulder_pan .. wrist_3)")
        self.data.qpos[self._arm_qadr] = q
        self.data.qvel[self._arm_dadr] = 0.0
        self.data.ctrl[self._arm_act] = q
        mujoco.mj_forward(self.model, self.data)

    def arm_qpos(self) -> np.ndarray:
        """Current arm joint angles (6,), UR order."""
        self._need_robot()
        return self.data.qpos[self._arm_qadr].copy()

    def arm_qvel(self) -> np.ndarray:
        """Current arm joint velocities (6,), rad/s, UR order."""
        self._need_robot()
        return self.data.qvel[self._arm_dadr].copy()

    def set_arm_ctrl(self, q) -> None:
        """Position-servo targets for the 6 arm joints (clipped to the actuators' ranges by MuJoCo)."""
        self._need_robot()
        q = np.asarray(q, float).ravel()
        if q.shape != (6,):
            raise AnyOKPError(f"arm joint vector has {q.size} values: give 6 (shoulder_pan .. wrist_3)")
        self.data.ctrl[self._arm_act] = q

    def set_suction(self, on: bool) -> None:
        """Switch the suction cup's adhesion on or off."""
        self._need_robot()
        self.data.ctrl[self._suction_act] = 1.0 if on else 0.0

    def arm_touches(self) -> bool:
        """Whether any part of the robot (arm, tool, camera) is in contact with anything now."""
        self._need_robot()
        n = self.data.ncon
        if n == 0:
            return False
        return bool(np.any(self._robot_geom[self.data.contact.geom1[:n]] | self._robot_geom[self.data.contact.geom2[:n]]))

    def pad_contacts(self) -> list[int]:
        """Instance indices whose geoms touch the suction pad (within the adhesion gap)."""
        self._need_robot()
        d = self.data
        n = d.ncon
        if n == 0:
            return []
        g = np.stack([d.contact.geom1[:n], d.contact.geom2[:n]], 1)
        dist = d.contact.dist[:n]
        bodies = self.model.geom_bodyid[g]
        hits = set()
        for side in (0, 1):
            sel = (bodies[:, side] == self._pad_body) & (dist < SUCTION_GAP)
            hits.update(int(k) for k in self.geom_instance[g[sel, 1 - side]] if k >= 0)
        return sorted(hits)

    # --- physics -------------------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance physics by n timesteps."""
        mujoco.mj_step(self.model, self.data, nstep=int(n))

    def instance_velocities(self) -> np.ndarray:
        """(N, 6) each instance's free-joint velocity: linear (m/s), then angular (rad/s)."""
        return self.data.qvel[self._free_dadr[:, None] + np.arange(6)[None, :]].reshape(len(self.instances), 6)

    def instance_speeds(self) -> np.ndarray:
        """(N,) each instance's linear speed (m/s)."""
        return np.linalg.norm(self.instance_velocities()[:, :3], axis=1)

    def object_speeds(self) -> tuple[float, float]:
        """Largest linear (m/s) and angular (rad/s) speed of any instance."""
        if len(self.instances) == 0:
            return 0.0, 0.0
        v = self.instance_velocities()
        return float(np.linalg.norm(v[:, :3], axis=1).max()), float(np.linalg.norm(v[:, 3:], axis=1).max())

    def settle(self, max_time: float = 2.0, lin_tol: float = 2e-3, ang_tol: float = 2e-2) -> None:
        """Step until every instance is at rest (speeds below tolerance for 0.1 s) or max_time has passed."""
        dt = self.model.opt.timestep
        still_needed = max(1, int(round(0.1 / dt)))
        still, chunk = 0, 10
        for _ in range(int(math.ceil(max_time / dt / chunk))):
            self.step(chunk)
            lin, ang = self.object_speeds()
            still = still + chunk if (lin < lin_tol and ang < ang_tol) else 0
            if still >= still_needed:
                break
        mujoco.mj_forward(self.model, self.data)

    # --- poses ---------------------------------------------------------------------------------------------
    def body_pose(self, body_id: int) -> np.ndarray:
        """4x4 world pose of a body."""
        return make_pose(self.data.xmat[body_id].reshape(3, 3), self.data.xpos[body_id])

    def instance_pose(self, i: int) -> np.ndarray:
        """4x4 world pose of instance i's object frame."""
        if not 0 <= i < len(self.instances):
            raise AnyOKPError(f"instance index {i} out of range: the scene has {len(self.instances)} instances")
        return self.body_pose(self.instances[i].body_id)

    def target_indices(self) -> list[int]:
        """Indices of the target-object instances (they come first)."""
        return [k for k, inst in enumerate(self.instances) if inst.is_target]

    def _camera_id(self, camera: str) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise AnyOKPError(f"unknown camera '{camera}': this scene has {', '.join(names)}")
        return cid

    def camera_pose(self, camera: str) -> np.ndarray:
        """4x4 world pose of an OpenCV-convention camera frame ("wrist", "overview", "survey")."""
        cid = self._camera_id(camera)
        R = self.data.cam_xmat[cid].reshape(3, 3) @ _CV_FROM_MJ
        return make_pose(R, self.data.cam_xpos[cid])

    def camera_K(self, camera: str, width: int = CAMERA_WIDTH, height: int = CAMERA_HEIGHT) -> np.ndarray:
        """3x3 intrinsics of a camera rendered at width x height (square pixels, pixel centres at integers)."""
        fovy = math.radians(float(self.model.cam_fovy[self._camera_id(camera)]))
        f = 0.5 * height / math.tan(0.5 * fovy)
        return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def set_survey_camera(self, T_world_camera: np.ndarray) -> None:
        """Place the free "survey" camera (the wrist camera's intrinsics, no robot needed) at an OpenCV pose."""
        T = np.asarray(T_world_camera, float)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise AnyOKPError("survey camera pose must be a 4x4 rigid transform (orthonormal rotation)")
        cid = self._camera_id("survey")
        self.model.cam_pos[cid] = T[:3, 3]
        self.model.cam_quat[cid] = _quat_wxyz(T[:3, :3] @ _CV_FROM_MJ)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def instance_object(self, i: int):
        """The object model of instance i."""
        name = self.instances[i].object
        return self.object_model if name == self.object_model.name else _resolve_object(name)

    def keypoints_world(self, i: int) -> np.ndarray:
        """(K, 3) world coordinates of instance i's keypoints (its category's 3D keypoints)."""
        T = self.instance_pose(i)
        return np.asarray(self.instance_object(i).keypoints_3d, float) @ T[:3, :3].T + T[:3, 3]

    def penetrations(self) -> list[tuple[int, int, float]]:
        """Contacts between two different instances deeper than zero: (instance a, instance b, depth in m)."""
        d = self.data
        out = []
        for c in range(d.ncon):
            a = self.geom_instance[d.contact.geom1[c]]
            b = self.geom_instance[d.contact.geom2[c]]
            if a >= 0 and b >= 0 and a != b and d.contact.dist[c] < 0:
                out.append((int(a), int(b), float(-d.contact.dist[c])))
        return out


def _wrist_camera_R() -> np.ndarray:
    """OpenCV-convention wrist camera orientation in tool0: z tilted from tool0 z toward tool0 +y."""
    t = math.radians(WRIST_CAMERA_TILT_DEG)
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def _robot_spec(robot_model: str = "ur5", pedestal: float = 0.0) -> mujoco.MjSpec:
    """The arm's URDF (robot.arms.ur_models: example-robot-data's with meshes re-pointed, or the generated cylinder
    model) as a spec with tool0 kept, servos, gravity compensation, suction cup and wrist camera, `base_link`
    raised by `pedestal`; the scene is built inside it so that joint and body names keep the URDF's."""
    from robot.errors import RobotError
    from robot.arms.ur_models import PACKAGE_PREFIX, get_model, mesh_root, robot_description

    try:
        arm = get_model(robot_model)
        robot = mujoco.MjSpec.from_string(robot_description(arm.name))
        pkg = str(mesh_root()) if arm.meshes else ""
    except RobotError as e:
        raise AnyOKPError(str(e)) from None
    for mesh in robot.meshes:
        mesh.file = mesh.file.replace(PACKAGE_PREFIX, pkg)
    if pedestal > 0.0:
        robot.body("base_link").pos = [0.0, 0.0, pedestal]
    robot.compiler.discardvisual = False
    robot.body("tool0").fuse = False
    robot.body("base").fuse = False
    for g in robot.body("ee_link").geoms:
        robot.delete(g)
    for name, (r, length) in (_WRIST_CYLINDERS.items() if arm.meshes else ()):  # the generated inertias are sane
        b = robot.body(name)
        m = b.mass
        ixx = m * (3 * r * r + length * length) / 12.0
        b.fullinertia = [ixx, ixx, m * r * r / 2.0, 0.0, 0.0, 0.0]
    colors = {"shoulder_link": (0.35, 0.55, 0.75, 1), "upper_arm_link": (0.8, 0.8, 0.82, 1),
              "forearm_link": (0.8, 0.8, 0.82, 1), "wrist_1_link": (0.35, 0.55, 0.75, 1),
              "wrist_2_link": (0.35, 0.55, 0.75, 1), "wrist_3_link": (0.25, 0.25, 0.28, 1),
              "base_link": (0.25, 0.25, 0.28, 1)}
    for bname, rgba in colors.items():
        for g in robot.body(bname).geoms:
            g.rgba = list(rgba)
            g.contype, g.conaffinity = 2, 1  # arm links touch the world and objects, never each other
    for bname in _ARM_BODIES:
        robot.body(bname).gravcomp = 1.0
    for jn, kp in zip(ARM_JOINTS, _KP):
        j = robot.joint(jn)
        j.armature = _ARMATURE
        j.damping = [_JOINT_DAMPING, 0.0, 0.0]
        act = robot.add_actuator(name=f"{jn}_pos", target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, dampratio=1.0)
        act.ctrlrange = list(j.range)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = list(j.actfrcrange)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    tool0 = robot.body("tool0")
    tool = tool0.add_body(name="suction_tool", gravcomp=1.0)
    tool.add_geom(name="suction_stem", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[STEM_RADIUS, STEM_LENGTH / 2, 0],
                  pos=[0, 0, STEM_LENGTH / 2], rgba=[0.2, 0.2, 0.22, 1], mass=0.08, contype=2, conaffinity=1)
    tool.add_geom(name="camera_housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.045, 0.012, 0.012],
                  pos=WRIST_CAMERA_OFFSET + np.array([0.0, 0.0, -0.014]), rgba=[0.1, 0.1, 0.1, 1], mass=0.05,
                  contype=0, conaffinity=0)
    pad = tool.add_body(name="suction_pad", pos=[0, 0, STEM_LENGTH + PAD_HALF[2]], gravcomp=1.0)
    pad.add_geom(name="suction_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PAD_HALF), rgba=[0.1, 0.3, 0.8, 1],
                 mass=0.02, friction=[1.0, 0.005, 0.0001], margin=SUCTION_GAP, gap=SUCTION_GAP,
                 contype=2, conaffinity=1)
    pad.add_site(name="tcp", pos=[0, 0, PAD_HALF[2]], size=[0.004, 0, 0], rgba=[1, 0, 0, 0], group=4)
    act = robot.add_actuator(name="suction", target="suction_pad", trntype=mujoco.mjtTrn.mjTRN_BODY)
    act.set_to_adhesion(SUCTION_GAIN)
    act.ctrlrange = [0.0, 1.0]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    tool0.add_camera(name="wrist", pos=list(WRIST_CAMERA_OFFSET), quat=list(_quat_wxyz(_wrist_camera_R() @ _CV_FROM_MJ)),
                     fovy=WRIST_FOVY_DEG)
    return robot


def _add_table(spec: mujoco.MjSpec, rng: np.random.Generator, config: SceneConfig, asset_dir: Path,
               layout: SimLayout) -> None:
    """Table top (plane at z = 0, random wood/cloth/noise or a clean paper texture; its size scaled with the
    layout), frame, legs, the arm's pedestal (when it has one), floor, sky."""
    if config.support:
        img = textures.paper(rng, 256)
        tile = 0.5
    elif config.randomize_appearance:
        kind, img = textures.table_texture(rng)
        tile = {"wood": 0.9, "cloth": 0.35, "noise": 0.6}[kind] * rng.uniform(0.8, 1.25)
    else:
        img, tile = textures.wood(np.random.default_rng(12345)), 0.9
    textures.add_textured_material(spec, "table_top", img, asset_dir, texrepeat=(1 / tile, 1 / tile),
                                   texuniform=True, specular=0.15, shininess=0.2)
    cx, hx, hy = -0.35 * layout.scale, 0.75 * layout.scale, 0.8 * layout.scale
    spec.worldbody.add_geom(name="table_top", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[hx, hy, 0.05],
                            pos=[cx, 0, 0], material="table_top", friction=[0.8, 0.005, 0.0001])
    spec.worldbody.add_geom(name="table_frame", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, 0.02],
                            pos=[cx, 0, -0.0205], rgba=[0.3, 0.25, 0.2, 1], contype=0, conaffinity=0)
    for sx in (-1, 1):
        for sy in (-1, 1):
            spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.37],
                                    pos=[cx + sx * (hx - 0.05), sy * (hy - 0.05), -0.41],
                                    rgba=[0.3, 0.3, 0.32, 1], contype=0, conaffinity=0)
    if layout.pedestal > 0.0 and config.with_robot:
        spec.worldbody.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                                size=[layout.base_radius, layout.pedestal / 2, 0], pos=[0, 0, layout.pedestal / 2],
                                rgba=[0.3, 0.3, 0.32, 1], friction=[0.8, 0.005, 0.0001], contype=0,
                                conaffinity=1)  # objects touch it, the arm's links (contype 2) do not
    floor = textures.noise(np.random.default_rng(777), 256) if not config.support else textures.paper(rng, 128)
    textures.add_textured_material(spec, "floor", floor, asset_dir, texrepeat=(1.0, 1.0), texuniform=True,
                                   specular=0.05, shininess=0.1)
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4, 4, 0.05], pos=[0, 0, -0.78],
                            material="floor", contype=0, conaffinity=0)
    sky1 = [0.85, 0.88, 0.92] if config.support else list(rng.uniform(0.3, 0.8, 3))
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=sky1, rgb2=[0.1, 0.1, 0.12], width=128, height=128)


def _add_lights(spec: mujoco.MjSpec, rng: np.random.Generator, config: SceneConfig, centre: np.ndarray) -> None:
    """Support: one soft warm light from above and bright ambient. Queries: a random coloured key light with
    shadows plus a random fill light and a dim headlight."""
    hl = spec.visual.headlight
    if config.support:
        hl.ambient, hl.diffuse, hl.specular = [0.45, 0.43, 0.4], [0.25, 0.25, 0.25], [0.05, 0.05, 0.05]
        pos = centre + np.array([0.15, -0.25, 1.4])
        spec.worldbody.add_light(name="key", pos=pos, dir=(centre - pos) / np.linalg.norm(centre - pos),
                                 diffuse=[0.55, 0.5, 0.42], specular=[0.1, 0.1, 0.1], castshadow=True, cutoff=60)
        return
    if not config.randomize_appearance:
        rng = np.random.default_rng(4242)
    hl.ambient = list(rng.uniform(0.2, 0.35) * np.ones(3))
    hl.diffuse = list(rng.uniform(0.15, 0.3) * np.ones(3))
    hl.specular = [0.05, 0.05, 0.05]
    for name, shadow, strength in (("key", True, (0.6, 0.9)), ("fill", False, (0.2, 0.45))):
        az, el = rng.uniform(0, 2 * np.pi), math.radians(rng.uniform(35, 80))
        dist = rng.uniform(1.0, 2.0)
        pos = centre + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        tint = rng.uniform(0.75, 1.0, 3)
        tint /= tint.max()
        spec.worldbody.add_light(name=name, pos=pos, dir=(centre - pos) / np.linalg.norm(centre - pos),
                                 diffuse=list(rng.uniform(*strength) * tint), specular=[0.15, 0.15, 0.15],
                                 castshadow=shadow, cutoff=70)


def _add_planes(spec: mujoco.MjSpec, planes: list[TexturedPlane], asset_dir: Path) -> None:
    """Textured boards, drawn as thin visual boxes whose top face carries the image (see TexturedPlane)."""
    for p in planes:
        img = np.asarray(p.image)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        w, h = float(p.size[0]), float(p.size[1])
        # MuJoCo maps a 2D texture on a plane with texture row 0 at +y, column 0 at -x.
        textures.add_textured_material(spec, f"plane_{p.name}", img, asset_dir, texrepeat=(1, 1), texuniform=False,
                                       specular=0.0, shininess=0.0)
        T = np.asarray(p.pose, float)
        spec.worldbody.add_geom(name=f"plane_{p.name}", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[w / 2, h / 2, 0.01],
                                pos=T[:3, 3], quat=_quat_wxyz(T[:3, :3]), material=f"plane_{p.name}",
                                contype=0, conaffinity=0)


_FOOTPRINTS: dict[tuple, np.ndarray] = {}


def footprint_rect(obj_model: Any) -> np.ndarray:
    """(2, 2) [[xmin, ymin], [xmax, ymax]] of the object's table footprint in its own frame, measured from the
    compiled geoms of one instance (cached per object)."""
    key = (obj_model.name, np.asarray(obj_model.size, float).tobytes())
    if key not in _FOOTPRINTS:
        spec = mujoco.MjSpec()
        spec.compiler.discardvisual = False
        obj_model.add_to(spec, spec.worldbody, "probe", textures.default_asset_dir(), np.eye(4), None)
        m = spec.compile()
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        pts = []
        for g in range(m.ngeom):
            c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            local = c[None, :] + signs * h[None, :]
            pts.append(local @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
        pts = np.concatenate(pts)[:, :2]
        _FOOTPRINTS[key] = np.stack([pts.min(axis=0), pts.max(axis=0)])
    return _FOOTPRINTS[key]


def _corners(rect: np.ndarray, xy: np.ndarray, yaw: float, margin: float) -> np.ndarray:
    (x0, y0), (x1, y1) = rect[0] - margin, rect[1] + margin
    c = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return c @ rot_z(yaw)[:2, :2].T + xy


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex polygons (N x 2 corners, in order)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def _beside(rng: np.random.Generator, rect: np.ndarray, xy_prev: np.ndarray, yaw_prev: float, yaw: float,
            placed: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Clutter: a spot touching or nearly touching (1-8 mm) the previous instance along its short side, shifted
    a little along its long side; None when neither side fits in the workspace."""
    width = float(rect[1, 1] - rect[0, 1])
    side = np.array([-math.sin(yaw_prev), math.cos(yaw_prev)])
    along = np.array([math.cos(yaw_prev), math.sin(yaw_prev)])
    shift = rng.uniform(-0.2, 0.2) * float(rect[1, 0] - rect[0, 0])
    gap0 = rng.uniform(0.001, 0.008)
    for sign in rng.permutation([-1.0, 1.0]):
        for extra in np.arange(0.0, 0.03, 0.002):
            xy = xy_prev + sign * (width + gap0 + extra) * side + shift * along
            if np.any(xy < lo) or np.any(xy > hi):
                break
            c = _corners(rect, xy, yaw, 0.0005)
            if not any(_overlap(c, q) for q in placed):
                return xy, c
    return None


def _across(rng: np.random.Generator, rect: np.ndarray, xy0: np.ndarray, yaw0: float, cross_x: float,
            others: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Clutter: (xy, yaw, corners) of an instance lying across the one at (xy0, yaw0), the two bars at object-frame
    x = cross_x crossing at 90-110 deg either way (so that its +x end, a hammer's head, leans away from the lower one's
    +x end); None when every such pose leaves the workspace or overlaps `others` (the footprints other than the one
    it lies on)."""
    p = xy0 + cross_x * np.array([math.cos(yaw0), math.sin(yaw0)])
    for _ in range(24):
        yaw = yaw0 + float(rng.choice([-1.0, 1.0])) * math.radians(rng.uniform(90.0, 110.0))
        xy = p - cross_x * np.array([math.cos(yaw), math.sin(yaw)])
        if np.any(xy < lo) or np.any(xy > hi):
            continue
        c = _corners(rect, xy, yaw, 0.0005)
        if not any(_overlap(c, q) for q in others):
            return xy, yaw, c
    return None


def _place(rng: np.random.Generator, rects: list[np.ndarray], yaws: list[float], n_targets: int,
           T_world_base: np.ndarray, clutter: bool = False, layout: SimLayout | None = None,
           crossing: tuple[float, float] | None = None) -> tuple[list[np.ndarray | None], int | None]:
    """Non-overlapping table poses (world) for objects with the given footprints and base-frame yaws, packed
    around a random centre: targets inside the layout's workspace, distractors also in a 10 cm band around it,
    none on the robot's base or where its shoulder sweeps. With `clutter` the targets stand in a row, each touching
    or nearly touching the one before; with `crossing` too ((x, drop height): ObjectModel.crossing_x and where to
    let it fall from) the last target lies across the first one's bar instead, where it fits (its yaw is drawn
    here, `yaws` has it turned). Targets that cannot fit raise; a distractor that cannot fit gets None (left out).
    Returns the poses and the index of the one lying across (None when none does)."""
    layout = layout or sim_layout()
    lo = np.array([layout.workspace_x[0], layout.workspace_y[0]])
    hi = np.array([layout.workspace_x[1], layout.workspace_y[1]])
    r = max(layout.base_radius, layout.sweep_radius) + 0.01
    ang = np.arange(16) * (2 * np.pi / 16)  # a 16-gon around the disc of radius r (the sweep is round, not square)
    base = (r / math.cos(np.pi / 16)) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    for restart in range(60):
        centre = lo + (hi - lo) * (0.3 + 0.4 * rng.random(2))
        placed: list[np.ndarray] = [base]
        xys: list[np.ndarray | None] = []
        yaws = list(yaws)
        across = None
        for k, (rect, yaw) in enumerate(zip(rects, yaws)):
            band = 0.0 if k < n_targets else 0.10
            spread, found = 0.05, None
            if clutter and crossing is not None and 0 < k == n_targets - 1:
                on = _across(rng, rect, xys[0], yaws[0], crossing[0], placed[:1] + placed[2:], lo, hi)
                if on is not None:
                    across = k
                    xys.append(on[0])
                    yaws[k] = on[1]
                    placed.append(on[2])
                    continue
            if clutter and 0 < k < n_targets:  # beside the last one, else beside an earlier one (the row's other end)
                found = next((f for j in range(k - 1, -1, -1)
                              for f in [_beside(rng, rect, xys[j], yaws[j], yaw, placed, lo, hi)] if f is not None), None)
                if found is None:
                    break
                placed.append(found[1])
                xys.append(found[0])
                continue
            for attempt in range(400):
                ang = rng.uniform(0, 2 * np.pi)
                xy = centre + math.sqrt(rng.random()) * spread * np.array([math.cos(ang), math.sin(ang)])
                if np.all(xy >= lo - band) and np.all(xy <= hi + band):
                    c = _corners(rect, xy, yaw, 0.006)
                    if not any(_overlap(c, q) for q in placed):
                        found = (xy, c)
                        break
                if attempt % 25 == 24:
                    spread += 0.03
            if found is None and k < n_targets:
                break
            if found is not None:
                placed.append(found[1])
            xys.append(None if found is None else found[0])
        else:
            poses: list[np.ndarray | None] = []
            for k, (xy, yaw) in enumerate(zip(xys, yaws)):
                if xy is None:
                    poses.append(None)
                    continue
                T = T_world_base @ make_pose(rot_z(yaw), [xy[0], xy[1], 0.0])
                T[2, 3] = crossing[1] if k == across else 0.002  # above the table: settling drops it into rest
                poses.append(T)
            return poses, across
    raise AnyOKPError(f"cannot place {n_targets} instances without overlap in the workspace: use fewer instances")


def reference_yaw(obj_model: Any, centre_world: np.ndarray) -> float:
    """World yaw at which the object faces a camera near the robot like it faces the support camera."""
    az_support = math.radians(support_view(obj_model)[0])
    az_robot = math.atan2(-centre_world[1], -centre_world[0])
    return az_robot - az_support


_SUPPORT_VIEWS: dict[tuple, tuple[float, float]] = {}


def support_view(obj_model: Any) -> tuple[float, float]:
    """Canonical support viewpoint (azimuth in the object frame, elevation; degrees): among 45-60 deg elevations,
    the view that shows the most keypoints, best spread apart (found by rendering, once per object and process:
    a 30 deg azimuth grid, then a 10 deg one if some keypoint is still hidden)."""
    obj = _resolve_object(obj_model)
    key = (obj.name, np.asarray(obj.keypoints_3d, float).tobytes(), np.asarray(obj.size, float).tobytes())
    if key not in _SUPPORT_VIEWS:
        _SUPPORT_VIEWS[key] = _search_support_view(obj)
    return _SUPPORT_VIEWS[key]


def _search_support_view(obj: Any) -> tuple[float, float]:
    from .render import Renderer, project_keypoints

    scene = build_scene(SceneConfig(object=obj, n_instances=1, support=True, with_robot=False))
    # half resolution with a single-pixel depth test is at least as strict as the full-size image's 3x3 test
    w, h = CAMERA_WIDTH // 2, CAMERA_HEIGHT // 2
    n_kp = len(obj.keypoints_3d)
    els = (50.0, 45.0, 55.0, 60.0)
    scores: dict[tuple[float, float], tuple[int, float]] = {}
    with Renderer(scene, w, h) as r:
        def evaluate(views) -> None:
            for az, el in views:
                az = float(az) % 360.0
                if (az, el) in scores:
                    continue
                scene.set_survey_camera(support_pose(scene, az, el))
                # the rule the seeds' layouts were made with (render.lenient_visibility): objects in every scene face
                # the robot as they face this view, so a stricter count here would turn every seed's scene
                kps = project_keypoints(scene, "survey", w, h, renderer=r, window=0, strict=False)[0]
                uv = kps["uv"][kps["visible"]]
                spread = 0.0
                if len(uv) > 1:
                    dd = np.linalg.norm(uv[:, None] - uv[None], axis=2)
                    spread = float(dd[np.triu_indices(len(uv), 1)].min())
                scores[(az, el)] = (int(kps["visible"].sum()), spread)

        evaluate([(az, el) for el in els for az in np.arange(0.0, 360.0, 30.0)])
        if max(scores.values())[0] < n_kp:  # refine around the three best coarse azimuths
            per_az: dict[float, tuple[int, float]] = {}
            for (az, _), sc in scores.items():
                per_az[az] = max(per_az.get(az, sc), sc)
            top = sorted(per_az, key=per_az.get, reverse=True)[:3]
            evaluate([(a + d, el) for a in top for d in (-20.0, -10.0, 10.0, 20.0) for el in els])
    return max(scores, key=lambda k: scores[k])


def _yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


def support_pose(scene: "Scene", az_obj_deg: float, el_deg: float, fill: float = 0.75) -> np.ndarray:
    """OpenCV camera pose (world) looking at instance 0 from azimuth `az_obj_deg` (object frame) and `el_deg`."""
    obj = scene.object_model
    T_obj = scene.instance_pose(0)
    centre = T_obj[:3, 3] + np.array([0.0, 0.0, 0.5 * float(np.asarray(obj.size, float)[2])])
    az_world = az_obj_deg + math.degrees(_yaw_of(T_obj))
    return orbit_pose(centre, az_world, el_deg, support_distance(obj, fill))


def support_camera_pose(scene: "Scene", fill: float = 0.75) -> np.ndarray:
    """OpenCV camera pose (world) of the canonical support view of instance 0 (see `support_view`).

    `fill`: the fraction of the image height the object's bounding sphere spans (the view's direction is the same).
    """
    az, el = support_view(scene.object_model)
    return support_pose(scene, az, el, fill)


def support_distance(obj_model: Any, fill: float = 0.75) -> float:
    """Camera distance at which the object's bounding sphere spans `fill` of the wrist camera's image height."""
    if not 0.05 <= fill <= 1.0:
        raise AnyOKPError(f"support fill {fill}: use a fraction of the image height in [0.05, 1]")
    size = np.asarray(obj_model.size, float)
    radius = 0.5 * float(np.linalg.norm(size))
    return max(0.2, radius / math.tan(math.radians(WRIST_FOVY_DEG) / 2) / fill)


def build_scene(config: SceneConfig) -> Scene:
    """Build and compile a scene from its config; objects are dropped just above the table (call `settle`)."""
    if not 0 <= config.n_instances <= 8:
        raise AnyOKPError(f"n_instances = {config.n_instances}: use 0 (an empty table, e.g. for calibration) to 8")
    if config.distractors < 0:
        raise AnyOKPError("distractors must be 0 or more")
    obj = _resolve_object(config.object)
    rng = np.random.default_rng(config.seed)
    asset_dir = Path(config.asset_dir) if config.asset_dir is not None else textures.default_asset_dir()
    asset_dir.mkdir(parents=True, exist_ok=True)

    layout = sim_layout(config.robot_model)
    spec = _robot_spec(config.robot_model, layout.pedestal) if config.with_robot else mujoco.MjSpec()
    spec.modelname = f"anyokp_{obj.name}"
    spec.compiler.discardvisual = False
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 1024
    spec.visual.global_.offwidth = max(CAMERA_WIDTH, 1280)
    spec.visual.global_.offheight = max(CAMERA_HEIGHT, 960)
    spec.visual.map.znear = 0.005
    spec.stat.extent = 2.0
    k = layout.scale
    spec.stat.center = [-0.35 * k, 0.0, 0.0]

    T_world_base = layout.T_world_base
    centre_ws = T_world_base @ np.array([layout.centre[0], layout.centre[1], layout.table_z, 1.0])  # on the table
    _add_table(spec, rng, config, asset_dir, layout)
    _add_lights(spec, rng, config, centre_ws[:3])
    _add_planes(spec, config.planes, asset_dir)
    if config.places and not config.support:
        _add_places(spec, layout)
    eye = [-1.45 * k, 0.85 * k, 0.95]
    spec.worldbody.add_camera(name="overview", pos=eye,
                              quat=list(_quat_wxyz(look_at(eye, [-0.45 * k, 0.0, 0.05])[:3, :3] @ _CV_FROM_MJ)),
                              fovy=WRIST_FOVY_DEG)
    eye = [-0.47 * k, 0.0, 0.6]
    spec.worldbody.add_camera(name="survey", pos=eye,
                              quat=list(_quat_wxyz(look_at(eye, [-0.47 * k, 0.001, 0.0])[:3, :3] @ _CV_FROM_MJ)),
                              fovy=WRIST_FOVY_DEG)

    instances: list[tuple[str, str, bool]] = []
    if config.support:
        if config.n_instances != 1 or config.distractors:
            raise AnyOKPError("a support scene holds exactly one instance and no distractors")
        T = T_world_base @ make_pose(np.eye(3), [layout.centre[0], layout.centre[1], 0.0])
        T[2, 3] = 0.002
        obj.add_to(spec, spec.worldbody, f"{obj.name}_0", asset_dir, T, None)
        instances.append((f"{obj.name}_0", obj.name, True))
    else:
        distractor_models = _pick_distractors(obj.name, config.distractors, rng)
        yaw0 = reference_yaw(obj, centre_ws[:3]) - math.pi if config.n_instances else 0.0  # base-frame yaw
        yr = math.radians(config.yaw_range_deg)
        n_t = config.n_instances
        rects = [footprint_rect(obj)] * n_t + [footprint_rect(d) for d in distractor_models]
        tries = 8 if config.clutter else 1  # a row of long objects fits the workspace along some directions only
        for attempt in range(tries):
            yaws = [yaw0 + rng.uniform(-yr, yr) for _ in range(n_t)]
            if config.clutter:  # side by side: the row shares the first instance's yaw, give or take 8 deg
                yaws[1:] = [yaws[0] + math.radians(rng.uniform(-8.0, 8.0)) for _ in range(n_t - 1)]
            yaws += [rng.uniform(-math.pi, math.pi) for _ in distractor_models]
            try:
                cx = getattr(obj, "crossing_x", None)
                crossing = None if cx is None else (cx, float(obj.size[2]))
                poses, across = _place(rng, rects, yaws, n_t, T_world_base, clutter=config.clutter, layout=layout,
                                       crossing=crossing)
                break
            except AnyOKPError:  # turn the row (a new yaw draw) and try again
                if attempt == tries - 1:
                    raise
        if across is not None:
            # MuJoCo's soft contacts let an object resting on another's edge creep (a hammer across another's
            # grip: 8 mm in 30 s, 3 cm over a pick); the no-slip pass holds it (0.0 mm in 30 s)
            spec.option.noslip_iterations = NOSLIP_ITERATIONS
        for k in range(n_t):
            obj.add_to(spec, spec.worldbody, f"{obj.name}_{k}", asset_dir, poses[k], None)
            instances.append((f"{obj.name}_{k}", obj.name, True))
        for j, (dm, pose) in enumerate(zip(distractor_models, poses[n_t:])):
            if pose is None:
                continue
            name = f"distractor_{j}_{dm.name}"
            dm.add_to(spec, spec.worldbody, name, asset_dir, pose, rng if config.randomize_appearance else None)
            instances.append((name, dm.name, False))
    return Scene(config, spec, instances, obj, T_world_base)


def _pick_distractors(target: str, n: int, rng: np.random.Generator) -> list[Any]:
    """n object models of categories other than the target (cycling through them when n exceeds their number)."""
    if n == 0:
        return []
    from .objects import OBJECTS

    others = sorted(k for k in OBJECTS if k != target)
    if not others:
        raise AnyOKPError("no other object categories are available for distractors: use distractors=0")
    order = list(rng.permutation(len(others)))
    return [OBJECTS[others[order[i % len(others)]]] for i in range(n)]
