"""Everything the sim pick needs besides the robot: support image + keypoints, cached prototypes, the object card,
the query scene and its ground truth (for the summary and tests, never for the pick's decisions).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from robot.backends.sim import FrameHook, SimBackend
from robot.errors import RobotError
from robot.geometry.frames import look_at
from robot.io.cards import ObjectCard

CACHE_ENV = "ANYOKP_SERVO_CACHE"
OBSERVE_POINT_BASE = np.array([0.475, 0.0, 0.0])  # centre of the UR5 scene's workspace rectangle (SimWorld scales it)
OBSERVE_TARGETS_BASE = ((0.5, 0.0), (0.5, -0.15), (0.5, 0.15))  # UR5 scene: points the survey views look at
EXTRA_TARGETS_BASE = ((0.38, 0.0), (0.38, -0.2), (0.38, 0.2), (0.62, -0.15), (0.62, 0.15))  # looked from when
# the survey found nothing (steeper views)
OBSERVE_SEED_Q = np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0])  # arm over the workspace, elbow up


def cache_dir() -> Path:
    """Folder for learned prototypes and cards: $ANYOKP_SERVO_CACHE or ~/.cache/anyokp-servo."""
    d = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "anyokp-servo")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RobotError(f"cannot create the cache folder '{d}' ({e.strerror}): set {CACHE_ENV} to a writable "
                         "folder") from None
    return d


def object_model(name: str):
    """The sim object model called `name` (RobotError listing the known names otherwise)."""
    from anyokp.errors import AnyOKPError
    from sim_scenes.objects import get_object

    try:
        return get_object(name)
    except AnyOKPError as e:
        raise RobotError(str(e)) from None


def card_from_model(model) -> ObjectCard:
    """The robot's card for a sim object model (same fields as the YAML card)."""
    from sim_scenes.objects.card import LEAN_DEG

    return ObjectCard(model.name, list(model.keypoint_names), np.asarray(model.keypoints_3d, float),
                      np.asarray(model.grasp_pose, float), np.asarray(model.approach_axis, float),
                      np.asarray(model.size, float), float(model.mass),
                      grasp_alternatives=[np.asarray(T, float) for T in model.grasp_alternatives],
                      max_lean_deg=LEAN_DEG if getattr(model, "crossing_x", None) is not None else 0.0)


@dataclass
class Support:
    """The support image of one object and its keypoints in it."""

    rgb: np.ndarray
    keypoints: np.ndarray  # (K, 2) pixels
    visible: np.ndarray  # (K,) bool
    names: list[str]
    T_object_camera: np.ndarray  # the support camera in the object frame (the view the robot servos to)


#: The other views of the object the sim pick also learns, as (azimuth from the canonical support view about the
#: object's z, elevation; None: the canonical view's), degrees: a survey sees the objects from every side and from
#: higher up (55-75 deg), and one view's prototypes carry 30-45 deg at best.
SIDE_VIEWS: tuple[tuple[float, float | None], ...] = ((90.0, None), (-90.0, None), (0.0, 72.0))


def render_supports(name: str, views: Sequence[tuple[float, float | None]], width: int = 640,
                    height: int = 480) -> list[Support]:
    """The support views of an object (clean background) and their ground-truth keypoints, one per (azimuth offset
    from the canonical support view about the object's vertical axis, elevation; None: the canonical one's), degrees,
    at the canonical view's distance: one scene and one renderer for all (building either costs more than a frame)."""
    from sim_scenes.render import Renderer, project_keypoints
    from sim_scenes.scene import SceneConfig, build_scene, support_pose, support_view

    scene = build_scene(SceneConfig(object=name, n_instances=1, support=True, with_robot=False))
    scene.settle()
    az, el = support_view(scene.object_model)
    out = []
    with Renderer(scene, width, height) as r:
        for azimuth_offset, elevation in views:
            scene.set_survey_camera(support_pose(scene, az + azimuth_offset, el if elevation is None else elevation))
            rgb = r.rgb("survey")
            # the built-in cards' labels (render.lenient_visibility): also projections hidden a little behind the
            # object's own surface, which hold still for the pick's nearby viewpoints
            kp = project_keypoints(scene, "survey", width, height, renderer=r, strict=False)[0]
            T_object_camera = np.linalg.inv(scene.instance_pose(0)) @ scene.camera_pose("survey")
            out.append(Support(rgb, np.asarray(kp["uv"], float), np.asarray(kp["visible"], bool),
                               list(scene.object_model.keypoint_names), T_object_camera))
    return out


def render_support(name: str, width: int = 640, height: int = 480, azimuth_offset: float = 0.0,
                   elevation: float | None = None) -> Support:
    """The canonical support view of an object and its ground-truth keypoints; with `azimuth_offset` /
    `elevation` the view turned by that many degrees about the object's vertical axis / from that elevation."""
    return render_supports(name, [(azimuth_offset, elevation)], width, height)[0]


def learn_cached(okp, name: str, log=None, side_views: tuple[tuple[float, float | None], ...] = SIDE_VIEWS):
    """(Prototypes, Support) of a sim object for this model's backbone; prototypes learned once and cached, keyed by
    the support images, keypoints, model settings, support views and search margin. The canonical support view is
    learned with the other views `side_views` (each with the keypoints it shows; see SIDE_VIEWS), all
    turned in-plane by anyokp.views.SURVEY_ROTATIONS unless the model names its own rotations (objects lie turned on
    the table). The returned Support is the canonical view (the one the robot servos to); the servo's close looks
    detect with its views only (meta "servo_sources", robot.perception.perceive.Perception)."""
    import copy

    from anyokp import Prototypes
    from anyokp.cli_io import log as stderr_log
    from anyokp.fileio import atomic_write_image, atomic_write_json
    from anyokp.pipeline import SEARCH_MARGIN
    from anyokp.views import SURVEY_ROTATIONS, SupportView, normalise_rotations
    from sim_scenes.objects import write_card

    log = log or stderr_log
    if len(okp.rotations) <= 1:
        okp = copy.copy(okp)  # the caller's model keeps its settings; detection reads the views from the prototypes
        okp.rotations = normalise_rotations(SURVEY_ROTATIONS)
    sup, *sides = render_supports(name, [(0.0, None), *side_views])
    views = [SupportView(sup.rgb, sup.keypoints, sup.names)]
    views += [SupportView(s.rgb, {n: s.keypoints[i] for i, n in enumerate(s.names) if s.visible[i]})
              for s in sides if s.visible.sum() >= 2]
    key = hashlib.sha1(b"".join(v.rgb.tobytes() + repr(v.keypoints).encode() for v in views)
                       + repr(okp.settings()).encode() + repr(okp.rotations).encode()
                       + repr(SEARCH_MARGIN).encode() + b"servo_sources=[0]").hexdigest()[:10]
    stem = f"{name}_{okp.backbone.name}_{key}"
    d = cache_dir()
    path = d / f"{stem}.okp"
    if path.is_file():
        try:
            protos = Prototypes.load(path)
            okp.check_compatible(protos)
            log(f"prototypes: cached {path}")
            return protos, sup
        except Exception as e:  # a damaged cache entry is rebuilt
            log(f"prototypes: cache entry unusable ({e}); learning again")
    protos = okp.learn_views(views)
    protos.meta["servo_sources"] = [0]  # the servo looks from the canonical view: the side views serve the survey
    protos.save(path)
    atomic_write_image(d / f"{stem}_support.png", sup.rgb)
    atomic_write_json(d / f"{stem}_support.json", {"names": sup.names, "keypoints": sup.keypoints.tolist()})
    write_card(object_model(name), d / f"{name}.yaml", prototypes=path.name, support_image=f"{stem}_support.png",
               support_keypoints=f"{stem}_support.json")
    log(f"prototypes: learned from the support view ({int(sup.visible.sum())}/{len(sup.visible)} keypoints "
        f"visible) and {len(views) - 1} other view(s) (azimuth/elevation "
        f"{', '.join(f'{a:+g}/' + ('same' if el is None else f'{el:g}') for a, el in side_views)} deg), turned by {', '.join(f'{a:g}' for a in okp.rotations)} deg -> {path}")
    return protos, sup


class SimWorld:
    """The query scene with N instances (plus distractors) by seed, and a SimBackend on it, for any UR model
    (`robot_model`, robot.arms.ur_models): the table is laid out for the arm's size (sim_scenes.scene.sim_layout)."""

    def __init__(self, scene_object: str, n_instances: int = 3, seed: int = 0, distractors: int = 0,
                 frame_hook: FrameHook | None = None, clutter: bool = False, robot_model: str = "ur5") -> None:
        from anyokp.errors import AnyOKPError
        from sim_scenes.scene import SceneConfig, build_scene, sim_layout

        try:
            self.layout = sim_layout(robot_model)
            self.scene = build_scene(SceneConfig(object=scene_object, n_instances=n_instances, seed=seed,
                                                 distractors=distractors, clutter=clutter, robot_model=robot_model,
                                                 places=True))
        except AnyOKPError as e:
            raise RobotError(str(e)) from None
        self.scene.settle()
        self.backend = SimBackend(self.scene, frame_hook=frame_hook)
        self.backend.reset_arm(OBSERVE_SEED_Q)

    @property
    def observe_point(self) -> np.ndarray:
        """Base-frame point on the table at the workspace's centre (OBSERVE_POINT_BASE scaled to the layout)."""
        return np.array([*(self.layout.scale * OBSERVE_POINT_BASE[:2]), self.layout.table_z])

    @property
    def elbow_min_z(self) -> float:
        """How high (base frame) the elbow must stay over this table: PBVSConfig's UR5 value scaled to the layout."""
        from robot.tasks.pbvs import PBVSConfig

        return self.layout.table_z + self.layout.scale * PBVSConfig.elbow_min_z

    def steeper(self, elevation_deg: float) -> float:
        """A view elevation (deg) for this table: unchanged on a UR5-size or bigger arm's; on the table scaled down
        for a shorter arm, steepened so that the camera's standoff toward the robot scales with the table,
        cos(el') = scale cos(el). The standoff itself is set by the object and the camera, not by the arm: without
        this the camera of a short arm looks at near objects from over its own base, across its own links."""
        k = self.layout.scale
        if k >= 1.0:
            return float(elevation_deg)
        return float(np.degrees(np.arccos(k * np.cos(np.radians(elevation_deg)))))

    def survey_elevations(self, elevations: tuple[float, ...] = (55.0, 65.0, 75.0)) -> tuple[float, ...] | None:
        """robot.perception.survey.plan_survey's elevations for this table (`steeper`); None on a UR5-size arm's table (the
        planner's defaults)."""
        if self.layout.scale >= 1.0:
            return None
        return tuple(round(self.steeper(e), 1) for e in elevations)

    def view_candidates(self, T_object_view: np.ndarray | None, size_z: float,
                        candidates: tuple | None = None) -> tuple | None:
        """robot.tasks.pbvs.PBVSConfig.view_candidates for this table: each candidate's elevation (the support view's,
        from T_object_view, where it names none) made `steeper`; None on a UR5-size arm's table (the defaults)."""
        from robot.tasks.pbvs import PBVSConfig

        if self.layout.scale >= 1.0 or T_object_view is None:
            return None
        p = T_object_view[:3, 3] - np.array([0.0, 0.0, 0.5 * size_z])
        el0 = float(np.degrees(np.arctan2(p[2], np.linalg.norm(p[:2]))))
        cands = PBVSConfig.view_candidates if candidates is None else candidates
        return tuple((round(self.steeper(max(el0, el) if el is not None else el0), 1), zoom, daz)
                     for el, zoom, daz in cands)

    def observation_joints(self, size_z: float, elevation_deg: float = 60.0, distance: float = 0.45,
                           targets_base: tuple = OBSERVE_TARGETS_BASE, steepest_deg: float = 85.0) -> list[np.ndarray]:
        """Joints of the survey views: the wrist camera looks from the robot's side at points of the workspace
        (`targets_base`, given for the UR5 table and scaled to the layout; at half the object's height),
        `elevation_deg` above the table and `distance` away. On a table scaled down for an arm shorter than the
        UR5, a view the arm cannot reach is tried steeper, 5 deg at a time up to `steepest_deg` (the views of its
        near points from the robot's side would need the wrist over the arm's own base); a point seen from none is
        skipped. The first is the reference view and the safe pose."""
        k, z = self.layout.scale, self.layout.table_z
        top = max(elevation_deg, steepest_deg) if k < 1.0 else elevation_deg
        elevations = np.arange(elevation_deg, top + 1e-9, 5.0)
        out, q_seed = [], OBSERVE_SEED_Q
        for x, y in targets_base:
            target = np.array([k * x, k * y, z + 0.5 * size_z])
            toward_robot = -target[:2] / np.linalg.norm(target[:2])
            for el in np.radians(elevations):
                eye = target + distance * np.array([np.cos(el) * toward_robot[0], np.cos(el) * toward_robot[1],
                                                    np.sin(el)])
                res = self.backend.ctrl.solve_ik(q_seed, look_at(eye, target), "camera", max_steps=800)
                if res.converged:
                    out.append(res.q)
                    q_seed = res.q
                    break
        if not out:
            ws = self.layout
            raise RobotError(f"no survey view is reachable for the {self.backend.robot_model} in this scene (objects "
                             f"{ws.workspace_x[0]:.2f}-{ws.workspace_x[1]:.2f} m out, looked at from {distance:.2f} "
                             f"m at {elevations[0]:.0f}-{elevations[-1]:.0f} deg): the camera mount or the object does "
                             "not suit this arm")
        return out

    def places(self) -> dict:
        """The scene's places (sim_scenes.scene.PLACES: `bin`, `shelf`) as robot.tasks.place Places, base frame:
        on the floor of each, its inner area less 2 cm a side."""
        from robot.tasks.place import Place
        from sim_scenes.scene import PLACES

        k, z = self.layout.scale, self.layout.table_z
        return {p.name: Place(p.name, np.array([k * p.centre[0], k * p.centre[1], z + p.floor]), p.yaw_deg,
                              (k * p.inner[0] - 0.04, k * p.inner[1] - 0.04)) for p in PLACES}

    def speeds(self) -> list[float]:
        """Ground truth: each instance's linear speed (m/s)."""
        return [float(v) for v in self.scene.instance_speeds()]

    def truth(self) -> list[tuple[np.ndarray, bool]]:
        """Ground truth: (pose in base, is_target) of every instance."""
        return [(T, inst.is_target) for T, inst in zip(self.backend.gt_instance_poses(), self.scene.instances)]


def sim_tool_geometry():
    """The sim's suction tool (stem and pad, sim_scenes.scene's dimensions) as robot.perception.survey solids on tool0."""
    from robot.perception.survey import ToolGeometry, ToolPart
    from sim_scenes.scene import PAD_HALF, STEM_LENGTH, STEM_RADIUS

    T_stem, T_pad = np.eye(4), np.eye(4)
    T_stem[2, 3] = STEM_LENGTH / 2
    T_pad[2, 3] = STEM_LENGTH + PAD_HALF[2]
    return ToolGeometry([ToolPart("cylinder", T_stem, (STEM_RADIUS, STEM_LENGTH / 2, 0.0)),
                         ToolPart("box", T_pad, tuple(float(h) for h in PAD_HALF))])


def sim_workspace(layout):
    """Where the sim places objects (a sim_scenes.scene.SimLayout's workspace rectangle and table height, base
    frame) as a robot.perception.survey Workspace."""
    from robot.perception.survey import Workspace

    return Workspace(tuple(layout.workspace_x), tuple(layout.workspace_y), float(layout.table_z))
