"""`python -m robot.pick --object drill`: perceive -> choose an instance -> servo -> grasp -> lift -> verify.

The sim (default) builds the support scene, learns (and caches) the prototypes, builds a query scene by seed and
picks in it; `--backend rtde` drives a real UR5 through the same steps. Exit 0 only on a verified pick, 1 when the
pick fails (the robot is left at a safe pose), 2 on bad input.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from anyokp.recording.cli import add_record_args
from anyokp.view_select import DEFAULT_VIEWS
from robot.arms.ur_models import add_robot_model_arg, get_model, resolve_robot_model
from robot.backends.base import CameraInfo, RobotBackend
from robot.errors import RobotError
from robot.geometry.footprint import may_cross, merge_radius
from robot.geometry.frames import look_at
from robot.geometry.pose import PoseEstimate, lean_deg
from robot.io.cards import ObjectCard, load_camera_file, load_card, load_handeye_file, read_mapping
from robot.io.preflight import add_check_arg, check_check_arg, require_preflight
from robot.motion.controller import Controller, pose_error
from robot.motion.kinematics import URKinematics, build_kinematics
from robot.perception.perceive import Observation, Perception
from robot.perception.select import ORDERS, Candidate, left_to_right, parse_policy, select_instance
from robot.perception.survey import (SURVEY_ELEVATIONS, Surveyor, ToolGeometry, Workspace, centred_view, lies_across,
                                     plan_survey, survey_distance, tool_mask)
from robot.perception.target_track import TrackedTarget
from robot.tasks.pbvs import Carry, PBVSConfig, PBVSPicker, TargetLost

Truth = Callable[[], list[tuple[np.ndarray, bool]]]


@dataclass
class Setup:
    """What the pick needs, whatever the backend: robot, object, perception, frames and the start pose."""

    backend: RobotBackend
    card: ObjectCard
    perception: Perception
    T_tool0_tcp: np.ndarray
    observe_joints: list[np.ndarray]  # survey views; the first is the reference view and the safe pose
    truth: Truth | None = None  # ground truth for the summary only (sim)
    T_object_view: np.ndarray | None = None  # camera pose in the object frame to servo to (the support view)
    extra_observe_joints: list[np.ndarray] = field(default_factory=list)  # looked from when the survey found none
    closers: list[Callable[[], None]] = field(default_factory=list)
    robot_model: str = "ur5"  # robot.arms.ur_models name: the kinematics every step plans with
    workspace: Workspace | None = None  # where objects may stand: survey views are planned over it
    tool: ToolGeometry | None = None  # the robot's own tool, masked out of the wrist camera's detections
    elbow_min_z: float | None = None  # base frame: the elbow stays above this (None: PBVSConfig's, for a UR5 on z=0)
    survey_elevations: tuple[float, ...] | None = None  # plan_survey's view elevations (None: its defaults)
    view_candidates: tuple | None = None  # PBVSConfig.view_candidates (None: its defaults)
    places: dict = field(default_factory=dict)  # robot.tasks.place.Place by name (the sim's bin and shelf)
    truth_speed: Callable[[], list[float]] | None = None  # sim: each instance's linear speed (m/s), for the summary


#: The pick's detector searches the support views ranked for each frame (anyokp.view_select: the top 8 and each
#: keypoint identity's best), as `bench/pick_success.py` has measured every pick (its `AnyOKP` takes the same
#: default). On the drill demo (seed 0) the same robot time as the full search (11.5 s), pose 0.96 mm against 1.66.
PICK_VIEWS = str(DEFAULT_VIEWS)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m robot.pick", description=__doc__.splitlines()[0])
    p.add_argument("--object", required=True, help="sim object name (drill, paper_box, ...) or, with rtde, a label")
    p.add_argument("--instance", default="nearest", help="nearest | leftmost | highest-score | INDEX (0 = leftmost) | "
                   "at:X,Y (the instance nearest that base-frame point, metres) | all (clear the table: every "
                   "instance, in --order; with --place, each put there)")
    p.add_argument("--place", help="put the picked object down there: X,Y,Z[,YAW] (base frame, metres; YAW in degrees, "
                   "default the yaw it stood at) or a place's name (the sim has bin and shelf; others from --places); "
                   "names joined by + are filled in turn (bin+shelf)")
    p.add_argument("--places", metavar="FILE", help="places file (YAML/JSON: places: {NAME: {position: [x, y, z], "
                   "yaw_deg: Y, area: [ax, ay]}}) for --place NAME")
    p.add_argument("--order", choices=ORDERS, default="left-to-right", help="--instance all: the order the "
                   "instances are picked in")
    p.add_argument("--backend", choices=("sim", "rtde"), default="sim")
    add_robot_model_arg(p)
    p.add_argument("--robot-ip", help="rtde: the robot's address")
    p.add_argument("--robot-config", help="rtde: YAML of RTDEConfig fields (gripper I/O, tcp_offset, ...)")
    p.add_argument("--rtde-upper-registers", action="store_true", help="rtde: use input registers 24-47 (when 0-23 "
                   "belong to a fieldbus adapter or URCap)")
    add_check_arg(p)
    p.add_argument("--views", default=PICK_VIEWS, metavar="K|all", help="support views each frame searches densely, "
                   f"ranked per frame (anyokp.view_select); all: the full search (default {PICK_VIEWS})")
    p.add_argument("--card", help="object card YAML with its prototypes (required for rtde; in sim it replaces the "
                                  "object's built-in card, e.g. a card from python -m robot.onboard)")
    p.add_argument("--camera", help="rtde: camera source (index, video file or URL)")
    p.add_argument("--camera-file", help="camera intrinsics YAML/JSON {width, height, K, dist} (overrides the sim's)")
    p.add_argument("--handeye-file", help="hand-eye YAML with T_flange_camera (overrides the sim's exact mount)")
    p.add_argument("--camera-jpeg", type=int, metavar="QUALITY", help="sim: the wrist camera's frames through JPEG at "
                   "this quality (4:4:4), as robot.virtual_ur streams them (to compare the sim with the rtde path)")
    p.add_argument("--seed", type=int, default=0, help="sim: scene seed")
    p.add_argument("--instances", type=int, default=3, help="sim: number of instances of the object")
    p.add_argument("--distractors", type=int, default=0, help="sim: number of other objects")
    p.add_argument("--workspace", help="rtde: X0,X1,Y0,Y1,Z[,H]: the table area objects stand on (base frame, m; Z = "
                                       "the table's height, H = the tallest thing on it, default 1.5 x the object's "
                                       "height); the survey plans its views over it and joint moves keep the tool 5 cm "
                                       "above Z + H (default: it looks from the start pose only)")
    p.add_argument("--clutter", action="store_true", help="sim: the instances stand in a row, touching or nearly "
                                                       "touching")
    p.add_argument("--scene-object", help="sim: fill the query scene with this object instead (a scene without "
                                          "the target)")
    p.add_argument("--backbone", default="effnet_lite0", help="AnyOKP backbone (default effnet_lite0)")
    p.add_argument("--max-servo", type=int, default=3, help="most re-detections while servoing")
    p.add_argument("--video", help="write the wrist-camera episode with detections to this .mp4")
    p.add_argument("--dry-run", action="store_true", help="plan and print every command, move nothing")
    p.add_argument("--json", metavar="FILE", help="also write the JSON summary (printed on stdout) to FILE, atomically")
    p.add_argument("--serve", type=int, metavar="PORT", help="show the live wrist view with detections and the pick's "
                                                            "phase at http://127.0.0.1:PORT/ (0: any free port)")
    add_record_args(p)
    return p


def _override_frames(args, camera: CameraInfo, T_tool0_camera: np.ndarray) -> tuple[CameraInfo, np.ndarray]:
    if args.camera_file:
        camera = load_camera_file(args.camera_file)
    if args.handeye_file:
        T_tool0_camera = load_handeye_file(args.handeye_file)
    return camera, T_tool0_camera


#: The tallest object the sim table may hold (the extinguisher standing, 22.3 cm): the sim workspace's max_height.
SIM_TALLEST_M = 0.23


def setup_sim(args, okp, log: Callable[[str], None], frame_hook=None) -> Setup:
    """Support scene -> cached prototypes; query scene by seed; sim backend parked at the observation pose."""
    from robot.tasks.sim_setup import (EXTRA_TARGETS_BASE, SimWorld, card_from_model, learn_cached, object_model,
                                       sim_tool_geometry, sim_workspace)

    model = resolve_robot_model(getattr(args, "robot_model", None))

    if getattr(args, "card", None):  # the user's card and its prototypes (e.g. from robot.onboard), the scene's objects to pick from
        card, protos = load_card_prototypes(args.card, okp)
        T_object_view = card.view_pose
        log(f"card: {card.path} ({card.name}, {len(card.keypoint_names)} keypoints, {protos.n_views} support view(s))")
    else:
        card = card_from_model(object_model(args.object))
        protos, support = learn_cached(okp, args.object, log)
        T_object_view = support.T_object_camera
    scene_object = args.scene_object or args.object
    object_model(scene_object)
    world = SimWorld(scene_object, args.instances, args.seed, args.distractors, frame_hook=frame_hook,
                     clutter=bool(getattr(args, "clutter", False)), robot_model=model)
    world.backend.jpeg_quality = getattr(args, "camera_jpeg", None)
    q_obs = world.observation_joints(float(card.size[2]))
    try:
        q_extra = world.observation_joints(float(card.size[2]), 70.0, 0.45, EXTRA_TARGETS_BASE)
    except RobotError:
        q_extra = []
    world.backend.reset_arm(q_obs[0])  # scene setup: the episode starts at the observation pose
    scene = world.scene
    camera, T_tool0_camera = _override_frames(args, world.backend.camera_info(), scene.T_tool0_camera)
    backend: RobotBackend = world.backend
    if args.dry_run:
        from robot.backends.safety import DryRunBackend

        backend = DryRunBackend(inner=world.backend, fk=world.backend.kin.fk, printer=log)
    lay = world.layout
    log(f"sim: {model}, {len(scene.instances)} instance(s) of '{scene_object}' (seed {args.seed}), looking for "
        f"'{args.object}'" + (f"; table laid out at {lay.scale:.2f}x the UR5's" if lay.scale != 1.0 else "")
        + (f", base on a {100 * lay.pedestal:.0f} cm pedestal" if lay.pedestal > 0 else ""))
    table_z = float((np.linalg.inv(scene.T_world_base) @ np.array([0.0, 0.0, 0.0, 1.0]))[2])  # table top: world z = 0
    perception = Perception(okp, protos, card, camera, T_tool0_camera, table_z=table_z)
    return Setup(backend, card, perception, scene.T_tool0_tcp.copy(),
                 q_obs, world.truth, T_object_view, q_extra, [world.backend.close],
                 workspace=replace(sim_workspace(lay), max_height=SIM_TALLEST_M), tool=sim_tool_geometry(), robot_model=model,
                 elbow_min_z=world.elbow_min_z, survey_elevations=world.survey_elevations(),
                 view_candidates=world.view_candidates(T_object_view, float(card.size[2])), places=world.places(),
                 truth_speed=world.speeds)


def load_card_prototypes(path: str, okp) -> tuple[ObjectCard, "Prototypes"]:
    """An object card and the prototypes it names, checked against the running model (RobotError otherwise)."""
    from anyokp import Prototypes
    from anyokp.errors import AnyOKPError

    card = load_card(path, need_prototypes=True)
    try:
        protos = Prototypes.load(card.prototypes)
        okp.check_compatible(protos)
    except AnyOKPError as e:
        raise RobotError(str(e)) from None
    if list(protos.names) != list(card.keypoint_names):
        raise RobotError(f"object card '{path}' names keypoints {card.keypoint_names} but '{card.prototypes}' has "
                         f"{list(protos.names)}: the card and the prototypes must name the same keypoints in order")
    return card, protos


def check_rtde_args(args) -> None:
    """The files and addresses a real robot needs (the sim makes its own)."""
    missing = [o for o, v in (("--card", args.card), ("--camera-file", args.camera_file),
                              ("--handeye-file", args.handeye_file), ("--robot-ip", args.robot_ip),
                              ("--camera", args.camera)) if not v]
    if missing:
        raise RobotError(f"--backend rtde needs {', '.join(missing)}")


def check_input_files(args) -> None:
    """Read every file named on the command line before anything is built, learned or moved: a bad one stops the
    pick here with one line (the prototypes' fit to the model is checked once the model exists)."""
    from anyokp import Prototypes

    card = load_card(args.card, need_prototypes=args.backend == "rtde") if args.card else None
    if args.camera_file:
        load_camera_file(args.camera_file)
    if args.handeye_file:
        load_handeye_file(args.handeye_file)
    if args.backend == "rtde":
        from robot.backends.rtde import RTDEConfig

        cfg = read_mapping(Path(args.robot_config), "robot config") if args.robot_config else {}
        RTDEConfig.from_dict(cfg, robot_ip=args.robot_ip).apply_robot_model(getattr(args, "robot_model", None))
        if card is not None:
            Prototypes.load(card.prototypes)


def setup_rtde(args, okp, log: Callable[[str], None]) -> Setup:
    """A real UR arm (--robot-model / robot.yaml's robot_model): card, camera and hand-eye files, ur-rtde connection
    behind the safety wrapper."""
    from robot.backends.rtde import RTDEBackend, RTDEConfig
    from robot.backends.safety import DryRunBackend, SafeBackend, SafetyLimits
    from robot.io.camera import open_camera

    check_rtde_args(args)
    card, protos = load_card_prototypes(args.card, okp)
    camera = load_camera_file(args.camera_file)
    T_tool0_camera = load_handeye_file(args.handeye_file)
    cfg_dict = {}
    if args.robot_config:
        cfg_dict = read_mapping(Path(args.robot_config), "robot config")
    config = RTDEConfig.from_dict(cfg_dict, robot_ip=args.robot_ip)
    config.apply_robot_model(getattr(args, "robot_model", None))
    if getattr(args, "rtde_upper_registers", False):
        config.upper_registers = True
    if getattr(args, "check", False):
        require_preflight(config, args.camera, args.camera_file, log)
    kin = build_kinematics(config.robot_model, T_tool0_tcp=config.T_tool0_tcp)
    cam = open_camera(args.camera)
    inner = RTDEBackend(config, camera=cam, camera_info=camera, read_only=args.dry_run, fk=kin.fk)
    backend: RobotBackend = (DryRunBackend(inner=inner, fk=kin.fk, printer=log) if args.dry_run
                             else SafeBackend(inner, SafetyLimits.for_model(config.robot_model), fk=kin.fk))
    ws = parse_workspace(args.workspace) if getattr(args, "workspace", None) else None
    perception = Perception(okp, protos, card, camera, T_tool0_camera, table_z=ws.table_z if ws else None)
    return Setup(backend, card, perception, config.T_tool0_tcp,
                 [inner.joint_positions()], None, card.view_pose, [], [backend.close, cam.close],
                 tool=rtde_tool(config), robot_model=config.robot_model, workspace=ws)


def rtde_tool(config) -> ToolGeometry:
    """The robot config's tool solids (`tool:`) as ToolGeometry, else a cylinder to the TCP (ToolGeometry.from_tcp)."""
    from robot.perception.survey import ToolPart

    parts = config.tool_parts()
    if not parts:
        return ToolGeometry.from_tcp(config.T_tool0_tcp)
    out = []
    for kind, pos, dims in parts:
        T = np.eye(4)
        T[:3, 3] = pos
        out.append(ToolPart(kind, T, dims))
    return ToolGeometry(out)


def parse_workspace(text: str) -> Workspace:
    """'X0,X1,Y0,Y1,Z[,H]' (metres, base frame; H the tallest thing on the table) -> Workspace; anything else is a
    one-line RobotError."""
    try:
        v = [float(t) for t in text.split(",")]
    except ValueError:
        v = []
    if (len(v) not in (5, 6) or not np.isfinite(v).all() or v[0] >= v[1] or v[2] >= v[3]
            or (len(v) == 6 and not 0 < v[5] < 1.0)):
        raise RobotError(f"--workspace '{text}': give X0,X1,Y0,Y1,Z[,H] in metres (base frame) with X0 < X1, Y0 < Y1 "
                         "and 0 < H < 1 the height of the tallest thing on the table, e.g. 0.3,0.65,-0.3,0.3,0.0,0.25")
    return Workspace((v[0], v[1]), (v[2], v[3]), v[4], v[5] if len(v) == 6 else None)


def _fmt_pose(T: np.ndarray) -> str:
    yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
    lean = lean_deg(T)
    return (f"xyz=({T[0, 3]:.3f}, {T[1, 3]:.3f}, {T[2, 3]:.3f}) m yaw={yaw:.1f} deg"
            + (f" leaning {lean:.0f} deg" if lean >= 1.0 else ""))


def _pose_json(T: np.ndarray | None):
    if T is None:
        return None
    from scipy.spatial.transform import Rotation

    return {"position": np.round(T[:3, 3], 5).tolist(),
            "quaternion": np.round(Rotation.from_matrix(T[:3, :3]).as_quat(), 6).tolist()}


#: The survey's views see the object at this fraction of the image's short side (plan_survey's fill): wide views,
#: the UR5 workspace in three for the drill (measured: at 0.4 one view sees it all, but finds one drill of three).
SURVEY_FILL = 0.55
#: Re-looks the survey may spend, each only where a detection with at least RELOOK_MIN_KEYPOINTS keypoints was
#: seen and no posed estimate explains it (Surveyor's re-look rules).
RELOOK_BUDGET = 3
#: A survey view that stands the arm below the clearance height moves back along its axis by up to this (m).
SURVEY_BACK_M = 0.08
#: how far above the clearance height a survey view moved back stands the arm's lowest frame: the joint moves
#: between neighbouring views then stay above it without a rise, an arc and a guarded descent
SURVEY_CLEAR_MARGIN_M = 0.005
RELOOK_MIN_KEYPOINTS = 3
#: No re-look at a detection where the other survey views that had it well in view and saw nothing there would all
#: have missed a real instance with at most this probability (Surveyor.empty_at, miss_rate): one view's false
#: grouping of keypoints, not an instance at a view's edge.
RELOOK_MAX_MISS = 0.05


class PickRun:
    """One episode on a prepared Setup; returns the JSON summary."""

    def __init__(self, setup: Setup, policy: str | int, max_servo: int = 3, log: Callable[[str], None] | None = None,
                 video=None, dry_run: bool = False, live=None, recording=None, place=None,
                 order: str = "left-to-right") -> None:
        self.s = setup
        self.policy = parse_policy(policy)
        self.place = place  # robot.tasks.place.Place: where each picked object is put (None: held up)
        self.order = order  # a clear-the-table run's order (robot.perception.select.ORDERS)
        self._place_T: np.ndarray | None = None
        self._spots_used: set[int] = set()  # the place's spots objects were put at
        self._chained_s = 0.0  # robot seconds of the last place's rise chained into the next target's view
        from anyokp.cli_io import log as stderr_log

        self.log = log or stderr_log
        if recording is not None:  # every line also on the recording's /log topic
            self.log = _tee_log(self.log, recording)
        self.video = video
        self.live = live  # robot.io.live_view.LiveView (--serve) or None
        self.recording = recording  # robot.io.recording.RobotRecording (--record / --foxglove) or None
        self.dry_run = dry_run
        self.kin = URKinematics(T_tool0_tcp=setup.T_tool0_tcp, T_tool0_camera=setup.perception.T_tool0_camera,
                                model=setup.robot_model)
        if recording is not None:
            recording.start(setup.backend, self.kin, setup.perception.camera, setup.perception.T_tool0_camera,
                            setup.T_tool0_tcp, setup.card)
        self.ctrl = Controller(self.kin)
        self.cfg = PBVSConfig(max_iters=max_servo, T_object_view=setup.T_object_view)
        if setup.elbow_min_z is not None:
            self.cfg.elbow_min_z = float(setup.elbow_min_z)
        if setup.view_candidates is not None:
            self.cfg.view_candidates = tuple(setup.view_candidates)
        self.table_z = setup.perception.table_z if setup.perception.table_z is not None else (
            setup.workspace.table_z if setup.workspace is not None else None)  # base frame; None when unknown
        table_z = self.table_z
        if table_z is not None:  # joint moves keep the tool above the objects (PBVSConfig.clear_z)
            tallest = setup.workspace.max_height if setup.workspace is not None else None
            top = float(table_z) + (1.5 * float(setup.card.size[2]) if tallest is None else tallest)
            self.cfg.clear_z = top + 0.05
            if setup.workspace is not None:  # viewing poses keep the arm out of where objects stand (cfg.keepout)
                grow = 0.5 * float(np.hypot(*setup.card.size[:2]))
                ws = setup.workspace
                self.cfg.keepout = (np.array([ws.x[0] - grow, ws.y[0] - grow, float(table_z)]),
                                    np.array([ws.x[1] + grow, ws.y[1] + grow, top]))
                radius = get_model(setup.robot_model).radius
                self.cfg.upper_arm_radius = 1.3 * radius[1]  # + the elbow's housing
                self.cfg.forearm_radius = 1.3 * radius[2]
                self.cfg.tool_radius = radius[3]
        self.n_detect = 0
        if setup.tool is not None and setup.perception.tool_mask is None:
            setup.perception.tool_mask = tool_mask(setup.tool, setup.perception.camera,
                                                   setup.perception.T_tool0_camera)
        self.plan = self.survey_result = None
        self.survey_fill = SURVEY_FILL
        self.relook_budget = RELOOK_BUDGET
        self.survey_reproj_px = 20.0
        self.times: dict[str, float] = {}  # robot seconds per phase (survey, servo, grasp, lift, place, ...)
        self._phase, self._phase_t0 = None, 0.0  # the survey only locates instances; the servo's close looks refine them

    def observe(self, max_reproj_px: float | None = None, survey: bool = False) -> Observation:
        obs = self.s.perception.observe(self.s.backend, max_reproj_px, survey)
        self.n_detect += 1
        for c in obs.candidates:
            inst = c.instance
            pose = _fmt_pose(c.T_base_object) if c.T_base_object is not None else f"no pose ({c.pose.reason})"
            self.log(f"  instance {inst.id}: score {inst.score:.2f}, {len(inst.keypoints)} keypoints, "
                     f"reproj {c.pose.reproj_error_px:.1f} px, {pose}")
        if self.video is not None:
            from anyokp.viz import draw_detection

            self.video.add(draw_detection(obs.rgb, obs.detection), repeat=5)
        if self.live is not None:
            self.live.detection(obs.rgb, obs.detection)
        if self.recording is not None:
            self.recording.observation(obs)
        return obs

    def _flush_phase(self) -> None:
        """Add the robot time since the last phase change to the current phase's total."""
        t = self.s.backend.time()
        if self._phase is not None:
            self.times[self._phase] = self.times.get(self._phase, 0.0) + t - self._phase_t0
        self._phase_t0 = t

    def phase(self, name: str, detail: str = "") -> None:
        """Tell the live view (--serve) and the recording what the pick is doing now; robot time is summed per
        phase (`times_s` in the summary)."""
        self._flush_phase()
        self._phase = name
        if self.live is not None:
            self.live.set_phase(name, detail)
        if self.recording is not None:
            self.recording.phase(name, detail)

    def _reach(self, T_base_camera: np.ndarray) -> np.ndarray | None:
        """Joints that put the camera at T_base_camera with the arm clear of the table, or None. A short IK from the
        canonical posture first: a pose still far off after it is out of reach and not worth the full search."""
        picker = PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log)
        q_can = picker.canonical_q(T_base_camera[:3, 3])
        res = self.ctrl.solve_ik(q_can, T_base_camera, "camera", q_posture=q_can, max_steps=120)
        if not res.converged and res.pos_err > 0.02:
            return None
        if not (res.converged and picker.arm_clear(res.q, keepout=True)):  # a solution keeping the arm out?
            full = picker.ik(T_base_camera, "camera", keepout=True)
            if full.converged and (picker.arm_clear(full.q, keepout=True) or not picker.arm_clear(res.q)):
                res = full
        return res.q if res.converged and picker.arm_clear(res.q) else None

    def _reach_survey(self, T_base_camera: np.ndarray) -> np.ndarray | None:
        """`_reach` for a survey view; one that stands the arm below the clearance height (a small object's views
        are close) is moved back along its optical axis until it does not, up to SURVEY_BACK_M: what it saw whole it
        still sees whole, smaller, and the joint moves between views need no rise and guarded descent."""
        q = self._reach(T_base_camera)
        z = self.cfg.clear_z
        if q is None or z is None or T_base_camera[2, 2] > -0.2:
            return q
        picker = PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log)
        low = z + SURVEY_CLEAR_MARGIN_M - picker.lowest(q)
        if low <= 0:
            return q
        back = low / -float(T_base_camera[2, 2])  # the camera looks along its z, down at the table
        if back <= SURVEY_BACK_M:
            T = T_base_camera.copy()
            T[:3, 3] -= back * T[:3, 2]
            q2 = self._reach(T)
            if q2 is not None and picker.lowest(q2) >= z:
                return q2
        # near the base the way back is out of reach: raise the camera instead, still aimed at what it looked at
        d = survey_distance(self.s.perception.camera, self.s.card.size, self.survey_fill)  # the views' distance
        aim = T_base_camera[:3, 3] + d * T_base_camera[:3, 2]
        for up in np.arange(low, SURVEY_BACK_M + 1e-9, 0.01):
            q2 = self._reach(look_at(T_base_camera[:3, 3] + np.array([0.0, 0.0, up]), aim, up=-T_base_camera[:3, 1]))
            if q2 is not None and picker.lowest(q2) >= z:
                return q2
        return q

    def _wide_relook(self, spot: np.ndarray) -> np.ndarray | None:
        """Joints of a survey view (the plan's distance and elevations, from the robot's side or swung 45 deg)
        centred on a table spot, the first reachable, or None."""
        for el in self.s.survey_elevations or SURVEY_ELEVATIONS:
            for swing in (0.0, 45.0, -45.0):
                q = self._reach_survey(centred_view(spot, self.s.card.size, self.s.workspace.table_z,
                                                    self.plan.distance, float(el), swing))
                if q is not None:
                    return q
        return None

    def _keeps_out(self, q: np.ndarray) -> bool:
        """Whether joints q keep the arm out of where objects stand (PBVSConfig.keepout)."""
        return PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log).arm_clear(q, keepout=True)

    def _relook_poses(self, T_base_object: np.ndarray, T_object_view: np.ndarray | None,
                      n: int | None = 6) -> list[np.ndarray]:
        """Camera poses to re-look at an instance from, best first: its support view, then (the first n of) PBVS's
        variants (all of them: the support view's, then from the robot's side)."""
        cfg = replace(self.cfg, T_object_view=T_object_view)
        return PBVSPicker(self.s.backend, self.ctrl, self.s.card, cfg, self.log).view_poses(T_base_object)[:n]

    def survey_joints(self) -> list[np.ndarray]:
        """The survey views: planned over the setup's workspace (robot.perception.survey) when it has one, else its fixed
        observation views."""
        if self.s.workspace is None:
            return list(self.s.observe_joints)
        more = {"elevations": tuple(self.s.survey_elevations)} if self.s.survey_elevations is not None else {}
        self.plan = plan_survey(self._reach_survey, self.s.perception.camera, self.s.perception.tool_mask, self.s.workspace,
                                self.s.card.size, self.s.observe_joints[0], log=self.log, fill=self.survey_fill, **more,
                                context=(self.s.robot_model, self.s.perception.T_tool0_camera.round(6).tobytes(),
                                         np.asarray(self.s.T_tool0_tcp).round(6).tobytes(), self.cfg.clear_z))
        return list(self.plan.joints)

    def survey(self) -> tuple[list[Candidate], int]:
        """Look from every survey view and re-look at partial detections (robot.perception.survey); instances seen twice are
        merged in the base frame and ordered left to right there. Returns (candidates with a pose, detections)."""
        views = self.survey_joints()
        perc = self.s.perception
        table_z = self.table_z

        mover = PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log)

        def move_to(q: np.ndarray) -> bool:
            self.phase("survey", "")
            return mover.move_joints_clear(q)

        def observe_leaning() -> Observation:  # a crossing look: leaning poses preferred wherever one fits
            perc.lean = "prefer"
            try:
                return self.observe(self.survey_reproj_px, survey=True)
            finally:
                perc.lean = "auto"

        sv = Surveyor(lambda: self.observe(self.survey_reproj_px, survey=True), move_to, self._reach,
                      self._relook_poses, perc.camera, perc.tool_mask, self.s.card, table_z, self.s.T_object_view,
                      getattr(perc.protos, "meta", {}).get("view_poses"), log=self.log, keeps_out=self._keeps_out,
                      crossing_poses=lambda T_bo, T_ov: self._relook_poses(T_bo, T_ov, None),
                      observe_leaning=observe_leaning, max_relooks=self.relook_budget, relook_posed=False,
                      relook_min_keypoints=RELOOK_MIN_KEYPOINTS, moves_keep_clear=True, max_miss=RELOOK_MAX_MISS,
                      wide_relook=self._wide_relook if self.plan is not None else None)
        res = sv.run(views, self.s.extra_observe_joints)
        self.survey_result = res
        T_ref = self.kin.fk(self.s.observe_joints[0], "camera")
        out = []
        for f in res.found:
            c = f.cand
            T_rc = np.linalg.inv(T_ref) @ c.T_base_object
            out.append(Candidate(c.instance, PoseEstimate(T_rc, c.pose.reproj_error_px, c.pose.inliers),
                                 c.T_base_object, order_u=-float(c.T_base_object[1, 3])))
        for f, c in zip(res.found, out):
            c.covered_by = next((o for g, o in zip(res.found, out) if g is f.covered_by), None)
        self.log(f"survey: {len(out)} instance(s) with a pose from {res.views} view(s) and {res.relooks} re-look(s), "
                 "left to right (base frame, seen from behind the robot):")
        for i, (f, c) in enumerate(zip(res.found, out)):
            self.log(f"  [{i}] {_fmt_pose(c.T_base_object)}, score {c.instance.score:.2f}, "
                     f"{len(c.instance.keypoints)} keypoints, reproj {c.pose.reproj_error_px:.1f} px, "
                     f"views {','.join(map(str, f.views))}" + (f" ({f.partial})" if f.partial else "")
                     + (" (posed by the views together)" if f.multiview else "")
                     + (f" (under [{res.found.index(f.covered_by)}], which lies across it)" if f.covered_by else ""))
        return out, res.detections

    def _safe_retreat(self) -> None:
        self.phase("retreat", "back to the observation pose")
        b = self.s.backend
        try:
            b.servo_stop()
            T = b.tcp_pose()
            if T[2, 3] < self.kin.fk(self.s.observe_joints[0])[2, 3] - 0.05:
                T_up = T.copy()
                T_up[2, 3] += 0.10
                b.move_linear(T_up, 0.05, 0.5)
            b.move_joints(self.s.observe_joints[0], 0.5, 1.0)
        except RobotError as e:
            self.log(f"retreat to the observation pose failed ({e}); stopping")
            b.stop()

    def run(self) -> dict:
        t_wall, t_sim0 = time.perf_counter(), self.s.backend.time()
        self._t_run0 = t_sim0
        truth0 = self.s.truth() if self.s.truth else None
        summary: dict = {"success": False, "object": self.s.card.name, "policy": self.policy,
                         "dry_run": self.dry_run}
        outcome = None
        chosen_T = None
        try:
            self.phase("survey", "")
            self.s.backend.gripper_open()
            cands, n_det = self.survey()
            order = left_to_right(cands)
            if self.recording is not None:
                self.recording.survey([cands[j].T_base_object for j in order])
            summary["detected"] = n_det
            summary["with_pose"] = len(order)
            summary["instances"] = [{"left_to_right_index": i, "detection_id": cands[j].instance.id,
                                     "score": round(float(cands[j].instance.score), 4),
                                     "keypoints": len(cands[j].instance.keypoints),
                                     "reproj_px": round(float(cands[j].pose.reproj_error_px), 2),
                                     "pose_base": _pose_json(cands[j].T_base_object),
                                     "leaning_deg": round(lean_deg(cands[j].T_base_object), 1),
                                     "under": next((k for k, m in enumerate(order)
                                                    if cands[j].covered_by is not None
                                                    and cands[m] is cands[j].covered_by), None)}
                                    for i, j in enumerate(order)]
            res = self.survey_result
            summary["survey"] = {"views": res.views, "relooks": res.relooks, "blocked": res.blocked,
                                 "covered": round(self.plan.covered, 4) if self.plan is not None else None,
                                 "unresolved_base": [np.round(p, 3).tolist() for p in res.unresolved],
                                 "posed_by_views": sum(f.multiview for f in res.found)}
            if not n_det:
                raise RobotError(f"no instance of '{self.s.card.name}' found: nothing to pick")
            picker = PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log)
            picker.on_phase = self.phase
            picker.carry_plan = self._carry_plan(picker)
            if self.policy == "all":
                return self._finish(self._clear(summary, cands, picker, truth0), t_wall, t_sim0)
            remaining = list(cands)
            while True:
                idx = select_instance(remaining, self.policy)
                chosen = remaining[idx]
                warns = [self._index_warning(chosen.T_base_object, res),
                         self._tie_warning(chosen, [cands[j] for j in order])] if isinstance(self.policy, int) else []
                for warn in (w for w in warns if w):
                    self.log(f"warning: {warn}")
                    summary["warnings"] = summary.get("warnings", []) + [warn]
                chosen_T = chosen.T_base_object
                summary["chosen"] = {"detection_id": chosen.instance.id,
                                     "left_to_right_index": order.index(next(i for i, c in enumerate(cands)
                                                                             if c is chosen)),
                                     "score": round(float(chosen.instance.score), 4), "pose_base": _pose_json(chosen_T)}
                self.log(f"chosen: instance {chosen.instance.id} ({self.policy}), {_fmt_pose(chosen_T)}")
                if self.recording is not None:
                    self.recording.chosen(chosen_T)
                perc = self.s.perception
                if may_cross(self.s.card) and self.table_z is not None:  # the servo fits its target as the survey
                    perc.lean = "require" if lies_across(chosen_T, self.table_z) else "never"  # saw it
                try:
                    outcome = picker.pick(chosen_T, self._target(chosen, cands), carry=self.place is not None)
                    break
                except TargetLost as e:
                    if isinstance(self.policy, (int, tuple)) or len(remaining) == 1:
                        raise
                    self.log(f"{e}; it was a false detection: choosing again among the other instances")
                    remaining.pop(idx)
                finally:
                    perc.lean = "auto"
            summary["servo_iterations"] = len(outcome.steps)
            summary["servo_updates_mm"] = [round(1000 * st.delta_m, 2) for st in outcome.steps]
            summary["estimate_base"] = _pose_json(outcome.T_base_object)
            if self.recording is not None and outcome.T_base_object is not None:
                self.recording.chosen(outcome.T_base_object, "estimate")
            summary["lifted_m"] = round(outcome.lifted_m, 4)
            summary["success"] = outcome.success
            if not outcome.success:
                summary["reason"] = outcome.reason
            elif self.place is not None:
                summary["place"] = self._place_held(picker, outcome.T_base_object)
                if not summary["place"]["placed"]:
                    summary["success"] = False
                    summary["reason"] = summary["place"]["reason"]
        except RobotError as e:
            summary["reason"] = str(e)
            self.log(f"pick failed: {e}")
        if self.dry_run:
            summary["planned"] = "reason" not in summary or outcome is not None
            summary["success"] = False
            if summary["planned"]:
                summary["reason"] = "dry run: the whole pick was planned and printed, nothing moved"
        if truth0 is not None:
            self._ground_truth(summary, truth0, outcome.T_base_object if outcome is not None else chosen_T)
            if "place" in summary:
                self._place_truth(summary, summary["place"], summary["ground_truth"].get("chosen_instance"), truth0)
        if not summary["success"] and not self.dry_run:
            self._safe_retreat()
        return self._finish(summary, t_wall, t_sim0)

    def _finish(self, summary: dict, t_wall: float, t_sim0: float) -> dict:
        """The summary's closing fields: detections, where the arm ended, robot and wall time."""
        self.phase("done", "picked" if summary["success"] else summary.get("reason", "not picked"))
        summary["detections"] = self.n_detect
        q_end = self.s.backend.joint_positions()
        summary["arm_at_observation"] = bool(np.abs(q_end - self.s.observe_joints[0]).max() < 0.01)
        self._flush_phase()
        summary["sim_time_s" if self.s.truth else "robot_time_s"] = round(self.s.backend.time() - t_sim0, 3)
        summary["times_s"] = {k: round(v, 3) for k, v in self.times.items() if v > 1e-6}
        summary["wall_time_s"] = round(time.perf_counter() - t_wall, 3)
        return summary

    def check_place(self) -> None:
        """Refuse the run's place (RobotError: exit 2, before anything moves) when the arm cannot put the object
        there (robot.tasks.place.check_place)."""
        if self.place is not None:
            from robot.tasks.place import check_place

            check_place(PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log), self.place,
                        self.s.card)

    def _place_held(self, picker: PBVSPicker, T_est: np.ndarray, then_view: np.ndarray | None = None) -> dict:
        """Put the object just picked (estimated at T_est) at the run's place's next free spot the arm reaches with it
        as it is held (spots it does not reach are passed over, left free); when the way there fails, put it back
        where it stood. `then_view`: the next target's estimate, whose first view the rise goes on into (Placer.place).
        The place's JSON."""
        from robot.tasks.place import Placer, yaw_of

        self.phase("place", self.place.name)
        spots = self.place.spots(self.s.card.size)
        T_tcp_object = np.linalg.inv(picker.T_base_tcp_grasp) @ T_est
        placer = Placer(picker, self.log)
        free = [j for j in range(len(spots)) if j not in self._spots_used]
        k = self._spot(placer, T_est, T_tcp_object)
        if k is None:
            names = "+".join(p.name for p in (self.place,) + tuple(self.place.more))
            reason = (f"the place '{names}' is full ({len(spots)} object(s) of this size): nothing more fits there"
                      if not free else f"no free spot of the place '{names}' is in the arm's reach with the object "
                                       "as it is held")
            self.log(f"{reason}; putting the object back where it stood")
            return {"placed": False, "place": names, "reason": reason,
                    "put_back": placer.place(T_est, T_tcp_object).placed}
        if k != free[0]:
            self.log(f"the place's free spot(s) {', '.join(str(i) for i in free[:free.index(k)])} out of the arm's "
                     f"reach with the object as it is held: placing it on spot {k} (spots counted from 0, as in the "
                     "summary's 'spot')")
        pl, slot = spots[k]
        T_obj = pl.pose(yaw_of(T_est), slot)
        res = placer.place(T_obj, T_tcp_object, then_view)
        self._chained_s = res.chained_s
        self._place_T = T_obj
        if res.placed:
            self._spots_used.add(k)
        out = {"placed": res.placed, "place": pl.name, "spot": k, "pose_base": _pose_json(T_obj)}
        if not res.placed:
            out["reason"] = res.reason
            if res.dropped:
                self.log(f"place failed: {res.reason}")
            else:
                self.log(f"place failed: {res.reason}; putting the object back where it stood")
                out["put_back"] = placer.place(T_est, T_tcp_object).placed
        return out

    def _spot(self, placer, T_est: np.ndarray, T_tcp_object: np.ndarray) -> int | None:
        """The first free spot of the run's place the arm reaches with the object (estimated at T_est) as it is
        held, or None."""
        from robot.tasks.place import yaw_of

        spots = self.place.spots(self.s.card.size)
        return next((j for j in range(len(spots)) if j not in self._spots_used
                     and placer.can_place(spots[j][0].pose(yaw_of(T_est), spots[j][1]), T_tcp_object)), None)

    def _carry_plan(self, picker: PBVSPicker):
        """PBVSPicker.carry_plan for the run's place: the carry (Placer.carry_waypoints: its joint waypoints from the
        lift's top to over the spot `_place_held` will choose, and the guarded way down there), None where there is
        none."""
        from robot.tasks.place import Placer, yaw_of

        def plan(T_est: np.ndarray, q_top: np.ndarray) -> Carry | None:
            if picker.T_base_tcp_grasp is None:
                return None
            T_tcp_object = np.linalg.inv(picker.T_base_tcp_grasp) @ T_est
            placer = Placer(picker)
            k = self._spot(placer, T_est, T_tcp_object)
            if k is None:
                return None
            pl, slot = self.place.spots(self.s.card.size)[k]
            return placer.carry_waypoints(pl.pose(yaw_of(T_est), slot), T_tcp_object, q_top)

        return plan if self.place is not None else None

    #: A placed object counts (sim ground truth) when it rests this close to the place pose (m, deg) and upright.
    PLACE_TOL_M, PLACE_TOL_DEG = 0.02, 10.0

    def _place_truth(self, summary: dict, place: dict, i: int | None, truth0) -> None:
        """Sim only: where the placed instance came to rest against the place pose (position, yaw, lean, speed);
        outside the tolerances the pick is no success."""
        if i is None or not place.get("placed"):
            return
        T = self.s.truth()[i][0]
        T_goal = self._place_T
        dm = float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3]))
        dyaw = float(np.degrees(abs((np.arctan2(T[1, 0], T[0, 0]) - np.arctan2(T_goal[1, 0], T_goal[0, 0]) + np.pi)
                                    % (2 * np.pi) - np.pi)))
        lean = float(lean_deg(T))
        speed = float(self.s.truth_speed()[i]) if self.s.truth_speed is not None else 0.0
        ok = dm <= self.PLACE_TOL_M and dyaw <= self.PLACE_TOL_DEG and lean <= self.PLACE_TOL_DEG and speed < 0.01
        place["ground_truth"] = {"error_mm": round(1000 * dm, 1), "yaw_error_deg": round(dyaw, 1),
                                 "lean_deg": round(lean, 1), "speed_m_s": round(speed, 4), "ok": ok}
        if not ok and summary.get("success"):
            summary["success"] = False
            summary["reason"] = (f"ground truth: the object came to rest {1000 * dm:.0f} mm, {dyaw:.0f} deg (yaw) from "
                                 f"the place, leaning {lean:.0f} deg" + (", still moving" if speed >= 0.01 else ""))

    def _target(self, chosen: Candidate, cands: list[Candidate]) -> TrackedTarget:
        """The servo's tracked target, seeded with the survey's observations of it when `chosen` is one of the
        survey's `cands` (before anything on the table has moved: later picks pass none)."""
        target = TrackedTarget(self.observe, self.s.perception, log=self.log)
        res = self.survey_result
        if res is not None:
            target.seed(next((f.observations for f, c in zip(res.found, cands) if c is chosen and not f.multiview), []))
        return target

    def _clear(self, summary: dict, cands: list[Candidate], picker: PBVSPicker, truth0) -> dict:
        """`--instance all`: pick (and place) every instance in the run's order from the one survey; each pick's
        servo looks refresh its target's estimate. A failed pick is reported and the run goes on."""
        from robot.perception.select import clear_order

        b = self.s.backend
        ltr = left_to_right(cands)
        seq = clear_order(cands, self.order)
        summary["order"] = self.order
        self.log(f"clearing the table: {len(seq)} instance(s), {self.order}")
        picks, placed = [], 0
        perc = self.s.perception
        queue = [(cands[j], ltr.index(j)) for j in seq]
        swept = False
        n, carried = -1, 0.0
        while queue or not swept:
            if not queue:  # the known ones are done: look again from the survey views, the table now emptier
                swept = True
                queue = [(c, None) for c in self._sweep([p["pose_matrix"] for p in picks])]
                if not queue:
                    break
            c, li = queue.pop(0)
            n += 1
            self._chained_s = 0.0
            self._flush_phase()
            t0, times0 = b.time(), dict(self.times)
            truth_b = self.s.truth() if self.s.truth else None
            rec: dict = {"pick": n, "left_to_right_index": li, "pose_base": _pose_json(c.T_base_object),
                         "success": False, "pose_matrix": c.T_base_object}
            self.log(f"pick {n + 1}: " + (f"instance [{li}]" if li is not None else "found by the last look")
                     + f", {_fmt_pose(c.T_base_object)}")
            T_est = c.T_base_object
            if may_cross(self.s.card) and self.table_z is not None:
                perc.lean = "require" if lies_across(c.T_base_object, self.table_z) else "never"
            try:
                outcome = picker.pick(c.T_base_object, self._target(c, cands if n == 0 else []),
                                      carry=self.place is not None)
                T_est = outcome.T_base_object
                rec.update(servo_iterations=len(outcome.steps), estimate_base=_pose_json(T_est),
                           lifted_m=round(outcome.lifted_m, 4), success=outcome.success)
                if not outcome.success:
                    rec["reason"] = outcome.reason
                elif self.place is not None:
                    rec["place"] = self._place_held(picker, T_est, queue[0][0].T_base_object if queue else None)
                    if rec["place"]["placed"]:
                        placed += 1
                    else:
                        rec["success"], rec["reason"] = False, rec["place"]["reason"]
            except RobotError as e:
                rec["reason"] = str(e)
            finally:
                perc.lean = "auto"
            robot_ok = rec["success"]
            if truth_b is not None:
                self._ground_truth(rec, truth_b, T_est)
                if "place" in rec:
                    self._place_truth(rec, rec["place"], rec["ground_truth"].get("chosen_instance"), truth_b)
            if not rec["success"]:
                self.log(f"pick {n + 1} failed: {rec.get('reason', '')}; going on with the others")
                if not robot_ok and not self.dry_run:  # (a ground-truth verdict leaves the arm where it is)
                    self._safe_retreat()
            self._flush_phase()
            rec["robot_time_s"] = round(b.time() - t0, 3)
            if n == 0:  # the first pick's time counts the survey before it
                rec["with_survey_s"] = round(b.time() - self._t_run0, 3)
            rec["times_s"] = {k: round(v - times0.get(k, 0.0), 3) for k, v in self.times.items()
                              if v - times0.get(k, 0.0) > 1e-6}
            # a place's rise chained into the next target's first view (Placer.rise_into) is that pick's time (its
            # servo), not this one's (its place)
            rec["robot_time_s"] = round(rec["robot_time_s"] + carried - self._chained_s, 3)
            if carried:
                rec["times_s"]["servo"] = round(rec["times_s"].get("servo", 0.0) + carried, 3)
            if self._chained_s:
                rec["times_s"]["place"] = round(rec["times_s"]["place"] - self._chained_s, 3)
                if "with_survey_s" in rec:
                    rec["with_survey_s"] = round(rec["with_survey_s"] - self._chained_s, 3)
            carried = self._chained_s
            picks.append(rec)
        for p in picks:
            p.pop("pose_matrix", None)
        summary["picks"] = picks
        summary["picked"] = sum(p["success"] for p in picks)
        summary["success"] = bool(picks) and all(p["success"] for p in picks)
        if not summary["success"]:
            summary["reason"] = f"{len(picks) - summary['picked']} of {len(picks)} pick(s) failed"
        if truth0 is not None:
            n_targets = sum(is_t for _, is_t in truth0)
            summary["ground_truth"] = {"targets": n_targets, "instances": len(truth0),
                                       "left_on_table": n_targets - summary["picked"],
                                       **self._survey_truth(summary, truth0, [i for i, (_, t) in enumerate(truth0)
                                                                              if t], None)}
            if summary["success"] and n_targets > summary["picked"]:
                summary["success"] = False
                summary["reason"] = (f"ground truth: {n_targets - summary['picked']} instance(s) the survey did not "
                                     "find are still on the table")
        return summary

    def _sweep(self, tried: list[np.ndarray]) -> list[Candidate]:
        """After a clear run's known instances, where the survey saw something it never posed (`unresolved`): look
        again from the survey views that see those spots best (at most two), the table now emptier, for instances
        with a pose on the workspace that no pick has tried yet; stops at the first view that finds any."""
        ws = self.s.workspace
        radius = merge_radius(self.s.card.size)
        mover = PBVSPicker(self.s.backend, self.ctrl, self.s.card, self.cfg, self.log)
        spots = list(self.survey_result.unresolved) if self.survey_result is not None else []
        if not spots or self.plan is None:
            return []
        cam = self.s.perception.camera

        def off_centre(T_bc: np.ndarray, p: np.ndarray) -> float:  # pixels from the image centre (inf: behind)
            x = np.linalg.inv(T_bc)[:3, :3] @ p + np.linalg.inv(T_bc)[:3, 3]
            return float(np.hypot(cam.K[0, 0] * x[0] / x[2], cam.K[1, 1] * x[1] / x[2])) if x[2] > 0.05 else np.inf

        views = sorted({min(range(len(self.plan.joints)), key=lambda v: off_centre(self.plan.T_base_cameras[v], p))
                        for p in spots})[:2]  # the survey views that see the unresolved spots best
        self.log(f"{len(spots)} spot(s) the survey saw but never posed: looking again from {len(views)} survey view(s)")
        for k, q in enumerate(self.plan.joints[v] for v in views):
            self.phase("survey", "last look")
            if mover.move_joints_clear(q) is False:
                continue
            obs = self.observe(self.survey_reproj_px, survey=True)
            new = [c for c in obs.candidates if c.T_base_object is not None
                   and (ws is None or (ws.x[0] - 0.05 <= c.T_base_object[0, 3] <= ws.x[1] + 0.05
                                       and ws.y[0] - 0.05 <= c.T_base_object[1, 3] <= ws.y[1] + 0.05))
                   and all(np.linalg.norm(c.T_base_object[:2, 3] - T[:2, 3]) >= radius for T in tried)]
            new = [c for i, c in enumerate(new) if all(np.linalg.norm(c.T_base_object[:2, 3] - o.T_base_object[:2, 3])
                                                      >= radius for o in new[:i])]
            self.log(f"last look {k + 1}: {len(new)} instance(s) not picked yet")
            if new:
                for c in new:
                    T_rc = np.linalg.inv(self.kin.fk(self.s.observe_joints[0], "camera")) @ c.T_base_object
                    c.pose = PoseEstimate(T_rc, c.pose.reproj_error_px, c.pose.inliers)
                return new
        return []

    def _index_warning(self, T_chosen: np.ndarray, res) -> str | None:
        """A warning when something the survey saw but never posed lies left of the chosen instance (base y larger;
        left to right is decreasing y): were it an instance, the index would count one more. Not a refusal: most
        such spots are look-alike detections on posed instances or other objects (measured: refusing on them turned
        7 of 10 right drill picks into refusals)."""
        margin = 0.5 * float(np.min(self.s.card.size[:2]))
        left = [p for p in res.unresolved if p[1] > T_chosen[1, 3] - margin]
        if not left:
            return None
        p = max(left, key=lambda q: q[1])
        return (f"instance index {self.policy} may be off by one: something at ({p[0]:.2f}, {p[1]:.2f}) m, left of or "
                "beside it, was detected but never posed from any view")

    #: Instances whose base y differ by less than this stand one behind the other for the left-to-right order: the
    #: survey's position error (a few mm each) can swap them.
    TIE_M = 0.01

    def _tie_warning(self, chosen, ordered: list) -> str | None:
        """A warning when the chosen instance and its neighbour in the left-to-right order stand within TIE_M of
        each other across (one behind the other): which of them is 'left' is then a tie."""
        i = next(k for k, c in enumerate(ordered) if c is chosen)
        y = chosen.T_base_object[1, 3]
        for j in (i - 1, i + 1):
            if 0 <= j < len(ordered) and abs(ordered[j].T_base_object[1, 3] - y) < self.TIE_M:
                gap = 1000 * abs(ordered[j].T_base_object[1, 3] - y)
                return (f"instance index {self.policy} is a tie with index {j}: they stand {gap:.0f} mm apart across "
                        "(one behind the other), so either may be 'left'; to be sure, pick by position: "
                        "--instance at:X,Y with X,Y one of the positions listed above")
        return None

    def _ground_truth(self, summary: dict, truth0, T_est: np.ndarray | None) -> None:
        """Sim only: pose error at grasp, lift of the chosen instance, motion of the others (never fed back)."""
        truth1 = self.s.truth()
        targets = [i for i, (_, is_t) in enumerate(truth0) if is_t]
        gt = {"targets": len(targets), "instances": len(truth0)}
        if T_est is not None and targets:
            i = min(targets, key=lambda j: np.linalg.norm(truth0[j][0][:3, 3] - T_est[:3, 3]))
            dm, dr = pose_error(truth0[i][0], T_est)
            gt.update({"chosen_instance": i, "pose_error_mm": round(1000 * dm, 2),
                       "pose_error_deg": round(float(np.degrees(dr)), 2),
                       "chosen_lift_m": round(float(truth1[i][0][2, 3] - truth0[i][0][2, 3]), 4)})
            others = [float(np.linalg.norm(truth1[j][0][:3, 3] - truth0[j][0][:3, 3]))
                      for j in range(len(truth0)) if j != i]
            if summary["success"] and gt["chosen_lift_m"] < 0.10 and "place" not in summary:  # a placed one: _place_truth
                summary["success"] = False
                summary["reason"] = f"ground truth: the chosen instance rose only {100 * gt['chosen_lift_m']:.1f} cm"
        else:
            others = [float(np.linalg.norm(truth1[j][0][:3, 3] - truth0[j][0][:3, 3])) for j in range(len(truth0))]
        gt["others_moved_max_m"] = round(max(others), 4) if others else 0.0
        gt.update(self._survey_truth(summary, truth0, targets, gt.get("chosen_instance")))
        summary["ground_truth"] = gt

    def _survey_truth(self, summary: dict, truth0, targets: list[int], chosen: int | None) -> dict:
        """Sim only: how many target instances the survey found with a pose (one-to-one within half the footprint's
        short side), how many it found that are not there, and whether an index picked the right one."""
        est = [np.array(d["pose_base"]["position"]) for d in summary.get("instances", [])]
        radius = max(0.03, 0.5 * float(min(self.s.card.size[:2])))
        free, hit = list(range(len(est))), 0
        for j in targets:
            d = [np.linalg.norm(est[e][:2] - truth0[j][0][:2, 3]) for e in free]
            if d and min(d) < radius:
                free.pop(int(np.argmin(d)))
                hit += 1
        out = {"survey_found": hit, "survey_false": len(free)}
        if chosen is not None and chosen in targets:
            ranked = sorted(targets, key=lambda j: -float(truth0[j][0][1, 3]))
            rank = ranked.index(chosen)
            out["chosen_left_to_right"] = rank
            if isinstance(self.policy, int) and rank != self.policy and summary["success"]:
                summary["success"] = False
                summary["reason"] = f"ground truth: picked the instance at index {rank}, not {self.policy}"
                if self.policy < len(ranked):  # how far across the asked one stands from the picked one
                    gap = abs(float(truth0[ranked[self.policy]][0][1, 3] - truth0[chosen][0][1, 3]))
                    out["index_gap_m"] = round(gap, 4)
                    summary["reason"] += f" (the two stand {1000 * gap:.0f} mm apart across)"
        return out


def _tee_log(log: Callable[[str], None], recording) -> Callable[[str], None]:
    """A log that also puts each line on the recording's /log topic."""
    def both(line: str) -> None:
        log(line)
        recording.log(line)
    return both


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from anyokp.cli_io import emit_result, error_line, log
    from anyokp.errors import AnyOKPError
    from anyokp.fileio import check_output_path
    from anyokp.recording.cli import check_record_args, close_recording, open_recorder
    from robot.io.recording import RobotRecording

    setup = video = live = rec = None
    try:
        if args.instances < 1:
            raise RobotError("--instances must be at least 1")
        if args.camera_jpeg is not None and (args.backend != "sim" or not 1 <= args.camera_jpeg <= 100):
            raise RobotError(f"--camera-jpeg {args.camera_jpeg}: give a JPEG quality 1-100, with --backend sim only "
                             "(a real camera's stream is what it is)")
        parse_policy(args.instance)
        if args.workspace:
            parse_workspace(args.workspace)
        if args.json:
            check_output_path(args.json)
        check_record_args(args)
        if args.backend == "rtde":
            check_rtde_args(args)
        check_check_arg(args)
        check_input_files(args)
        places = {}
        if args.places:
            from robot.tasks.place import load_places

            places = load_places(args.places)
        if args.place:
            from robot.tasks.place import parse_place

            try:
                parse_place(args.place, places)
            except RobotError:
                if args.backend == "rtde" or "," in args.place:
                    raise  # a malformed pose, or a name no file gives (the sim's own are known once it is built)
        if args.video:
            from robot.io.video import VideoRecorder

            video = VideoRecorder(args.video)
        if args.serve is not None:
            from robot.io.live_view import LiveView

            live = LiveView(args.serve, title=f"robot.pick {args.object}")
            log(f"live view: {live.url}")
        rec = open_recorder(args, log, {"command": "robot.pick", "object": args.object, "backend": args.backend})
        recording = RobotRecording(rec) if rec is not None else None
        from anyokp import AnyOKP

        okp = AnyOKP(backbone=args.backbone, views=args.views)
        hooks = [h for h in (video.add if video else None, live.frame if live else None,
                             recording.frame if recording else None) if h is not None]
        if args.backend == "sim":
            setup = setup_sim(args, okp, log, frame_hook=(lambda rgb: [h(rgb) for h in hooks]) if hooks else None)
        else:
            setup = setup_rtde(args, okp, log)
        place = None
        if args.place:
            from robot.tasks.place import parse_place

            place = parse_place(args.place, {**setup.places, **places})
        run = PickRun(setup, args.instance, args.max_servo, log, video, args.dry_run, live, recording, place, args.order)
        run.check_place()
        summary = run.run()
    except (RobotError, AnyOKPError) as e:
        from robot.errors import RobotFault

        print(error_line(e), file=sys.stderr)
        if video is not None:
            video.close(keep=False)
        if rec is not None:
            rec.close(keep=recording is not None and recording.backend is not None)
        for close in (setup.closers if setup else []) + ([live.close] if live else []):
            close()
        return 1 if isinstance(e, RobotFault) else 2  # a robot that refuses or faults is no bad input
    except KeyboardInterrupt:
        if setup is not None:
            setup.backend.stop()
        if rec is not None:
            rec.close()
        print("error: interrupted: the robot was stopped", file=sys.stderr)
        return 130
    if video is not None:
        path = video.close()
        summary["video"] = str(path) if path else None
    if rec is not None:
        summary.update(close_recording(rec, recording, summary, log))
    for close in setup.closers + ([live.close] if live else []):
        close()
    emit_result(summary, args.json)
    ok = summary.get("planned", False) if args.dry_run else summary["success"]
    return 0 if ok else 1

