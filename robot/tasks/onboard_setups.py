"""Where an onboarding runs: the sim table with a stand-in user who clicks the visible keypoints, or a real UR
through ur-rtde with the user's clicks (support.json or the browser annotator)."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from robot.backends.base import RobotBackend
from robot.errors import RobotError
from robot.motion.kinematics import build_kinematics
from robot.tasks.onboard import OnboardSetup


def setup_sim(args, log, frame_hook=None) -> OnboardSetup:
    """The object alone on the sim table, placed in front of the robot's first pose (as a user would put it);
    `frame_hook` gets the wrist frames rendered while the arm moves (a recording)."""
    from robot.arms.ur_models import resolve_robot_model
    from robot.tasks.sim_setup import SimWorld, object_model
    from sim_scenes.render import project_keypoints

    model = object_model(args.object)
    arm = resolve_robot_model(args.robot_model)
    world = SimWorld(args.object, 1, args.seed, 0, robot_model=arm, frame_hook=frame_hook)
    scene = world.scene
    q_first, turn = show_alone(world, model, args.turn, args.max_turn)
    table_z = float((np.linalg.inv(scene.T_world_base) @ np.array([0.0, 0.0, 0.0, 1.0]))[2])
    renderer = world.backend.renderer

    def visible(rgb: np.ndarray) -> tuple[list[str], np.ndarray]:
        kp = project_keypoints(scene, "wrist", rgb.shape[1], rgb.shape[0], renderer=renderer)[0]
        vis = np.asarray(kp["visible"], bool)
        return [n for n, v in zip(model.keypoint_names, vis) if v], np.asarray(kp["uv"], float)[vis]

    def clickable() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return clickable_keypoints(world)

    log(f"the object is turned {turn:+.0f} deg about the vertical to show the first view the most keypoints (as a "
        "user shows it to the robot)")
    backend = _safe(world.backend, args, log, arm, table_z=table_z)

    def clicks(rgb: np.ndarray) -> tuple[list[str], np.ndarray]:
        uv, ok, _ = clickable()
        log(f"first view: {int(ok.sum())} of {len(model.keypoint_names)} keypoints on the visible surface (the "
            "stand-in for the user's clicks)")
        return [n for n, v in zip(model.keypoint_names, ok) if v], uv[ok]

    def truth() -> np.ndarray:
        return np.asarray(model.keypoints_3d, float)

    def next_placement(p: int, placed: list[str]) -> None:
        """The stand-in user turns the object to show another side: with 2 placements the turn nearest 180 deg,
        with N the turn nearest 360/N deg the same way each time (30 deg steps), whose first view still shows 2 of
        the keypoints placed so far face-on, to register the placements by."""
        want = np.isin(model.keypoint_names, placed)

        def shared() -> tuple[int, int]:
            _, ok, face_on = clickable()
            return min(2, int((face_on & want).sum())), min(2, int((ok & want).sum()))

        step = 360.0 / args.placements
        turns = ((180.0, 150.0, -150.0, 120.0, -120.0, 90.0, -90.0) if args.placements == 2
                 else tuple(step + d for d in (0.0, -30.0, 30.0, -60.0, 60.0) if 0.0 < step + d < 360.0))
        turn = show_object(world, shared, turns=turns, prefer_deg=step)
        log(f"placement {p + 1}: the object is turned {turn:+.0f} deg more on the table, to show another side")

    def second_click(name: str, view, index: int) -> np.ndarray | None:
        """The stand-in user clicks the keypoint in an earlier view where a person could see it (its ground truth)."""
        uv = (view.truth or {}).get(name)
        log(f"second click: '{name}' in view {index}: " + ("clicked" if uv is not None else "not visible there"))
        return None if uv is None else np.asarray(uv, float)

    def more_clicks(placed: list[str], views: list, direction: np.ndarray) -> dict[str, list[tuple[int, np.ndarray]]]:
        """The stand-in user, asked for one more keypoint off the placed ones' line, clicks each keypoint not placed in
        up to 3 of the views taken where a person could see it (its ground truth); the onboarding keeps the best."""
        out = {}
        for n in model.keypoint_names:
            got = [(i, np.asarray(v.truth[n], float)) for i, v in enumerate(views) if n in (v.truth or {})][:3]
            if n not in placed and len(got) >= 2:
                out[n] = got
        log("more keypoints: " + (", ".join(f"'{n}' clicked in views {[i for i, _ in g]}" for n, g in out.items())
                                  or "none not placed is visible in two views taken"))
        return out

    return OnboardSetup(backend, world.backend.camera_info(), scene.T_tool0_camera, table_z, q_first, clicks,
                        [world.backend.close], truth, visible, arm, next_placement, second_click, more_clicks)


def clickable_keypoints(world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From one rendering of the wrist view of a sim world: the keypoints' (K, 2) pixels, which of them lie on their
    own visible surface (what a user can click), and which of those are not seen edge-on (< 75 deg incidence)."""
    from sim_scenes.render import incidence_deg, on_visible_surface, project_keypoints

    cam, renderer = world.backend.camera_info(), world.backend.renderer
    kp = project_keypoints(world.scene, "wrist", cam.width, cam.height, renderer=renderer)[0]
    depth = renderer.depth("wrist")
    ok = np.asarray(kp["visible"], bool) & on_visible_surface(kp["uv"], kp["depth"], depth)
    return np.asarray(kp["uv"], float), ok, ok & (incidence_deg(kp["uv"], depth, cam.K) < 75.0)


def show_alone(world, model, turn: float | None = None, max_turn: float = 180.0) -> tuple[np.ndarray, float]:
    """The stand-in user's setup of an onboarding: the one object moved to the table's workspace centre, the arm at
    its first view, the object turned (or by `turn` degrees) to show that view the most keypoints face-on; returns
    (the first view's joints, the turn)."""
    place_alone(world, world.observe_point[:2])  # the workspace centre of the table laid out for this arm
    q_first = world.observation_joints(float(model.size[2]))[0]
    world.backend.reset_arm(q_first)

    def score() -> tuple[int, int]:
        _, ok, face_on = clickable_keypoints(world)
        return int(face_on.sum()), int(ok.sum())  # the most clickable and not edge-on, then the most clickable

    turned = show_object(world, score, turns=None if turn is None else (float(turn),), max_turn_deg=max_turn)
    return q_first, turned


def place_alone(world, xy: np.ndarray) -> None:
    """Move the one instance of a sim scene to `xy` in the base frame (its yaw kept) and let it settle."""
    import mujoco

    scene = world.scene
    m, d = scene.model, scene.data
    inst = scene.instances[0]
    adr = m.jnt_qposadr[m.body_jntadr[inst.body_id]]
    p_base = np.array([xy[0], xy[1], 0.0, 1.0])
    p_world = scene.T_world_base @ p_base
    d.qpos[adr:adr + 2] = p_world[:2]
    mujoco.mj_forward(m, d)
    scene.settle()


def show_object(world, score: Callable[[], tuple], step_deg: float = 30.0, turns: tuple[float, ...] | None = None,
                max_turn_deg: float = 180.0, prefer_deg: float = 0.0) -> float:
    """Turn the sim scene's one instance about the vertical, in place, to the yaw (in `step_deg` steps from its
    current one, at most `max_turn_deg` either way, or one of `turns`) where `score()` (keypoints clickable in the
    first view) is highest, on a tie the turn nearest `prefer_deg` either way, as a user turns an object to show it to
    the robot; returns the turn in degrees."""
    import mujoco

    scene = world.scene
    m, d = scene.model, scene.data
    adr = m.jnt_qposadr[m.body_jntadr[scene.instances[0].body_id]]
    q0 = d.qpos[adr + 3:adr + 7].copy()
    if turns is None:
        turns = tuple(a for a in np.arange(-180.0 + step_deg, 180.0 + 1e-9, step_deg) if abs(a) <= max_turn_deg + 1e-9)
    turns = sorted(turns, key=lambda a: (abs(abs(a) - prefer_deg), a))

    def turned(a: float) -> None:
        qz = np.array([np.cos(np.radians(a) / 2), 0.0, 0.0, np.sin(np.radians(a) / 2)])
        mujoco.mju_mulQuat(d.qpos[adr + 3:adr + 7], qz, q0)
        mujoco.mj_forward(m, d)

    scores = []
    for a in turns:
        turned(a)
        scores.append(score())
    best = turns[max(range(len(turns)), key=lambda i: (scores[i], -i))]
    turned(best)
    scene.settle()
    return float(best)


def _safe(inner: RobotBackend, args, log, robot_model: str, T_tool0_tcp: np.ndarray | None = None,
          table_z: float = 0.0) -> RobotBackend:
    """The backend behind the safety layer (limits of this arm model above a table at base-frame height
    `table_z`), or the dry-run recorder."""
    from robot.backends.safety import DryRunBackend, SafeBackend, SafetyLimits

    kin = build_kinematics(robot_model, T_tool0_tcp=T_tool0_tcp)
    if args.dry_run:
        return DryRunBackend(inner=inner, fk=kin.fk, printer=log)
    return SafeBackend(inner, SafetyLimits.for_model(robot_model, table_z), fk=kin.fk)


def setup_rtde(args, log) -> OnboardSetup:
    """A real UR5 at its current pose (the first view): camera, hand-eye and the user's support.json for it."""
    from anyokp.annotations import load_support_keypoints
    from anyokp.errors import AnyOKPError
    from robot.backends.rtde import RTDEBackend, RTDEConfig
    from robot.io.camera import open_camera
    from robot.io.cards import load_camera_file, load_handeye_file, read_mapping

    missing = [o for o, v in (("--camera-file", args.camera_file), ("--handeye-file", args.handeye_file),
                              ("--robot-ip", args.robot_ip), ("--camera", args.camera),
                              ("--table-z", args.table_z)) if v is None]
    if missing:
        raise RobotError(f"--backend rtde needs {', '.join(missing)}")
    camera = load_camera_file(args.camera_file)
    T_tool0_camera = load_handeye_file(args.handeye_file)
    cfg = RTDEConfig.from_dict(read_mapping(Path(args.robot_config), "robot config") if args.robot_config else {},
                               robot_ip=args.robot_ip)
    cfg.apply_robot_model(args.robot_model)
    if getattr(args, "check", False):
        from robot.io.preflight import require_preflight

        require_preflight(cfg, args.camera, args.camera_file, log)
    kin = build_kinematics(cfg.robot_model, T_tool0_tcp=cfg.T_tool0_tcp)
    cam = open_camera(args.camera)
    inner = RTDEBackend(cfg, camera=cam, camera_info=camera, read_only=args.dry_run, fk=kin.fk)
    backend = _safe(inner, args, log, cfg.robot_model, cfg.T_tool0_tcp)

    state = {"placement": 0}

    def next_placement(p: int, placed: list[str]) -> None:
        state["placement"] = p
        log(f"placement {p + 1}: turn the object on the table (about {360 / args.placements:.0f} deg, the same way "
            "each time, the same way up, in the same spot) so that the camera sees another side and at least 2 of "
            f"{', '.join(placed)}; then press Enter")
        try:
            input()
        except EOFError:
            raise RobotError(f"--placements {args.placements}: no Enter on standard input to say the object is "
                             "turned: run it in a terminal") from None

    def clicks(rgb: np.ndarray) -> tuple[list[str], np.ndarray]:
        p = state["placement"]
        given = args.support or []
        default = Path(args.out).with_name(f"{Path(args.out).name}_support{'' if p == 0 else f'_{p + 1}'}.json")
        path = Path(given[p]) if p < len(given) else default
        if not path.is_file():  # click them now in the browser annotator, on the image the robot just took
            image = Path(args.out).with_name(f"{Path(args.out).name}_view_p{p + 1}.png")
            ask_page(rgb, path, image, args, log, f"placement {p + 1}'s first view needs its keypoints clicked",
                     {"ask": "keypoints", "placement": p}, hint="click at least 4 keypoints on the object")
        try:
            ann = load_support_keypoints(path)
        except AnyOKPError as e:
            raise RobotError(str(e)) from None
        h, w = rgb.shape[:2]
        if (ann.keypoints < 0).any() or (ann.keypoints[:, 0] > w - 1).any() or (ann.keypoints[:, 1] > h - 1).any():
            raise RobotError(f"support keypoints '{path}' lie outside the {w}x{h} camera image")
        return list(ann.names), ann.keypoints

    def second_click(name: str, view, index: int) -> np.ndarray | None:
        """The user's click of `name` in an earlier view: OUT_second_NAME_vNN.json (support JSON naming it; written
        beforehand by a script, or now by the annotator page on that view's image); None if they leave it out."""
        out = Path(args.out)
        path = out.with_name(f"{out.name}_second_{name}_v{index:02d}.json")
        if not path.is_file():
            others = {n: uv for n, uv in view.keypoints.items() if n != name}
            ask_page(view.rgb, path, path.with_suffix(".png"), args, log,
                     f"keypoint '{name}' needs a second click in view {index} (one view cannot fix its depth)",
                     {"ask": "second click", "keypoint": name, "view": index,
                      "T_base_camera": np.asarray(view.T_base_camera, float).tolist()},
                     others, hint=f"add '{name}' where it is, or save without it where it cannot be seen")
        try:
            ann = load_support_keypoints(path)
        except AnyOKPError as e:
            raise RobotError(str(e)) from None
        if name not in ann.names:
            return None
        uv = ann.keypoints[list(ann.names).index(name)]
        h, w = view.rgb.shape[:2]
        if not (0 <= uv[0] <= w - 1 and 0 <= uv[1] <= h - 1):
            raise RobotError(f"second click '{path}': '{name}' lies outside the {w}x{h} camera image")
        return np.asarray(uv, float)

    return OnboardSetup(backend, camera, T_tool0_camera, float(args.table_z), inner.joint_positions(), clicks,
                        [backend.close, cam.close], robot_model=cfg.robot_model, next_placement=next_placement,
                        second_click=second_click)


def ask_page(rgb: np.ndarray, path: Path, image: Path, args, log, what: str, request: dict,
             shown: dict[str, np.ndarray] | None = None, hint: str = "") -> Path:
    """The annotator page on `rgb` (also written to `image`, a name of the onboarding's own; with the `shown`
    keypoints on it) until it saves `path`; while it waits, PATH.request.json beside says what is asked (`request`,
    the page's url, the image, `path`) for a script to answer.

    With --no-interactive, or when nothing is saved within --click-timeout seconds, a RobotError says what to write."""
    import io

    from anyokp.annotate import serve
    from anyokp.errors import AnyOKPError
    from anyokp.fileio import atomic_write_image, atomic_write_json

    atomic_write_image(image, rgb)
    todo = f"write {path} (support JSON, on the image {image}) and rerun"
    if getattr(args, "no_interactive", False):
        raise RobotError(f"{what}, and no one can click it (--no-interactive): {todo}, or rerun without "
                         "--no-interactive to click it in the browser")
    timeout = float(args.click_timeout)
    req = path.with_name(path.name[:-len(path.suffix)] + ".request.json")

    def ready(url: str) -> None:
        atomic_write_json(req, {**request, "url": url, "image": str(image), "answer": str(path)})
        log(f"{what}: open {url} in a browser and {hint}; Save writes {path} (waiting up to {timeout:.0f} s, "
            "--click-timeout)")

    try:
        with tempfile.TemporaryDirectory() as tmp:
            start = None
            if shown:
                start = Path(tmp) / "shown.json"
                start.write_text(json.dumps({"names": list(shown),
                                             "keypoints": [np.asarray(uv, float).tolist() for uv in shown.values()]}))
            try:
                saved = serve(rgb, path, start, host="127.0.0.1", port=args.annotate_port, on_ready=ready,
                              log=io.StringIO(), timeout=timeout)
            finally:
                req.unlink(missing_ok=True)
    except AnyOKPError as e:
        raise RobotError(str(e)) from None
    if saved is None:
        raise RobotError(f"{what}, and nothing was saved within {timeout:.0f} s (--click-timeout): {todo}, or rerun "
                         "with a longer --click-timeout")
    return path
