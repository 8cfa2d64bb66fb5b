"""Onboarding: object frame, grasp parsing, the output folder, bad input; an offscreen onboarding + pick (slow)."""
import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from robot.errors import RobotError
from robot.tasks.onboard import object_frame, parse_grasp, rigid_alignment_error
from robot.tasks.onboard_cli import main


def test_object_frame_is_on_the_table_under_the_centroid_z_up_x_to_the_first_keypoint():
    X = np.array([[0.6, 0.1, 0.05], [0.4, 0.1, 0.02], [0.5, 0.0, 0.10], [0.5, 0.2, 0.03]])
    T = object_frame(X, table_z=-0.01)
    assert np.allclose(T[:3, 3], [0.5, 0.1, -0.01]) and np.allclose(T[:3, 2], [0, 0, 1])
    assert np.allclose(T[:3, 0], [1, 0, 0]) and np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    with pytest.raises(RobotError, match="vertical line"):
        object_frame(np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.2]]), 0.0)


def test_grasp_from_position_keypoints_or_the_default_top():
    names = ["a", "b", "c", "d"]
    kp = np.array([[0.05, 0, 0.02], [-0.05, 0, 0.04], [0, 0.03, 0.10], [0, -0.03, 0.06]])
    T, _ = parse_grasp("0.01,0.02,0.05", names, kp)
    assert np.allclose(T[:3, 3], [0.01, 0.02, 0.05]) and np.allclose(T[:3, 2], [0, 0, -1])  # z into the object
    assert np.allclose(parse_grasp("c", names, kp)[0][:3, 3], kp[2])
    assert np.allclose(parse_grasp("a+b", names, kp)[0][:3, 3], [0, 0, 0.03])
    assert np.allclose(parse_grasp(None, names, kp)[0][:3, 3], [0, 0, 0.10])
    with pytest.raises(RobotError, match="'e' is not one of"):
        parse_grasp("a+e", names, kp)
    with pytest.raises(RobotError, match="x,y,z"):
        parse_grasp("1,2", names, kp)


def test_rigid_alignment_error_ignores_the_frame():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(6, 3)) * 0.05
    from scipy.spatial.transform import Rotation

    est = true @ Rotation.random(random_state=1).as_matrix().T + [0.3, -0.1, 0.2]
    assert rigid_alignment_error(est, true).max() < 1e-9
    est[2] += [0.003, 0, 0]
    e = rigid_alignment_error(est, true)
    assert e.argmax() == 2 and 0.0005 < e[2] < 0.003  # the moved point keeps the largest share


def test_a_keypoint_is_placed_only_by_a_clear_unambiguous_depth_fit():
    from types import SimpleNamespace

    from robot.tasks.onboard import OnboardConfig, Onboarder

    o = Onboarder.__new__(Onboarder)
    o.cfg = OnboardConfig()

    def fit(ncc, rival, gap=0.012):
        return SimpleNamespace(ncc=ncc, rival_ncc=rival, depth_m=0.4, rival_depth_m=0.4 + gap)

    assert o._unconfirmed_why(fit(0.95, 0.5), True, [1, 2], 3) is None
    assert "two depths 12 mm apart" in o._unconfirmed_why(fit(0.95, 0.93), True, [1, 2], 3)  # a grazing ray
    assert "no other view confirms" in o._unconfirmed_why(fit(0.95, 0.5), True, [], 3)  # no view sees it well
    assert "no other view confirms" in o._unconfirmed_why(fit(0.45, 0.1), True, [1], 3)
    assert "no other view confirms" in o._unconfirmed_why(None, False, [], 1)
    # no triangulation bounds the sweep: only a clear fit seen by 2 views places it
    assert "not clear enough" in o._unconfirmed_why(fit(0.8, 0.72), False, [1, 2], 1)
    assert "not clear enough" in o._unconfirmed_why(fit(0.8, 0.3), False, [1], 1)
    assert o._unconfirmed_why(fit(0.8, 0.3), False, [1, 2], 1) is None


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "robot.onboard", *map(str, args)], capture_output=True, text=True)


@pytest.mark.slow
def test_bad_input_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("keep")
    for args, msg in ((["--views", "1"], "at least 2"), ([], "not empty"), (["--object", "spoon"], "spoon")):
        argv = ["--object", "drill", "--out", tmp_path / "full", *args]
        if args[:1] == ["--object"]:
            argv = [*args, "--out", tmp_path / "new"]
        r = _cli(*argv)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert r.stdout == ""
    assert (tmp_path / "full" / "mine.txt").read_text() == "keep" and not (tmp_path / "new").exists()
    r = _cli("--object", "drill", "--out", tmp_path / "nope" / "x")
    assert r.returncode == 2 and "does not exist" in r.stderr


def _check_onboard_recording(path, s: dict) -> None:
    """--record: the clicked first view and each view's kept keypoints over its frame, the placed 3D keypoints as
    markers, the arm, the summary."""
    from anyokp.recording.read import read_messages

    assert s["recording"] == str(path)
    by: dict = {}
    for r in read_messages(path):
        by.setdefault(r.topic, []).append(r)
    assert {"/camera/image/compressed", "/camera/annotations", "/joint_states", "/tf", "/tf_static", "/markers",
            "/phase", "/summary", "/robot_description"} <= set(by)
    anns = by["/camera/annotations"]
    assert len(anns) >= s["views"] and anns[0].msg.texts[0].text.startswith("clicked")
    stamps = [r.log_time_ns for r in by["/camera/image/compressed"]]
    assert all(stamps.count(a.log_time_ns) == 1 for a in anns)
    names = {mk.text for mk in by["/markers"][-1].msg.markers if mk.type == 9}
    assert names == set(s["keypoints"])
    assert json.loads(by["/summary"][0].msg.data)["views"] == s["views"]


@pytest.mark.slow
def test_onboard_a_drill_offscreen_then_pick_with_its_card(tmp_path):
    out = tmp_path / "drill"
    assert main(["--object", "drill", "--out", str(out), "--views", "5", "--grasp", "top_vent",
                 "--json", str(tmp_path / "s.json"), "--record", str(tmp_path / "onboard.mcap")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    _check_onboard_recording(tmp_path / "onboard.mcap", s)
    card = yaml.safe_load((out / "card.yaml").read_text())
    assert {"card.yaml", "prototypes.okp", "report.json", "views"} <= {p.name for p in out.iterdir()}
    assert len(card["keypoints_3d"]) == len(card["keypoint_names"]) >= 4 and s["views"] >= 3
    assert sorted(p.name for p in (out / "views").iterdir())[:2] == ["view_00.json", "view_00.png"]
    rep = json.loads((out / "report.json").read_text())
    assert all(len(k["views"]) >= 2 for k in rep["keypoints"].values())
    assert s["ground_truth"]["max_mm"] < 5.0  # measured 0.3 mean / 0.4 max mm on this seed (bench/onboarding.py: all six)
    from anyokp import Prototypes

    p = Prototypes.load(out / "prototypes.okp")
    assert p.n_views == s["views"] and p.names == card["keypoint_names"] and len(p.meta["view_poses"]) == p.n_views
    r = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill", "--card", str(out / "card.yaml"),
                        "--instances", "2", "--seed", "3"], capture_output=True, text=True)
    summary = json.loads(r.stdout)
    assert r.returncode == 0 and summary["success"], r.stderr[-2000:]
    assert summary["ground_truth"]["chosen_lift_m"] > 0.1 and summary["ground_truth"]["others_moved_max_m"] < 0.02


@pytest.mark.slow
def test_dry_run_prints_the_views_moves_nothing_writes_nothing(tmp_path):
    r = _cli("--object", "hammer", "--out", tmp_path / "h", "--views", "4", "--working-views", "2", "--dry-run")
    assert r.returncode == 0, r.stderr[-1500:]
    out = json.loads(r.stdout)
    views = out["planned_views"]
    # of the 2 working views asked, the one at -45 deg is reached only with the upper arm through the table: left out
    assert out["dry_run"] and [v["kind"] for v in views] == ["cap"] * 3 + ["working"]
    assert "the view at azimuth -45 deg is left out: the arm would pass through the table" in r.stderr
    assert all(len(v["joints"]) == 6 for v in views) and "view 1: azimuth" in r.stderr and "working view 4" in r.stderr
    assert not (tmp_path / "h").exists()
    # the working views stand 1.35x farther from the object than the cap
    dist = [v["distance_m"] for v in views]
    assert min(dist[3:]) > 1.3 * max(dist[:3])
    # no view, and no joint move between them, puts the arm into the table (a pose whose IK solution puts the
    # upper arm through the table top is left out: the sim's arm used to stop on the table there, silently)
    from robot.motion.kinematics import build_kinematics
    from robot.tasks.onboard import Onboarder

    kin = build_kinematics("ur5")
    qs = [np.asarray(v["joints"]) for v in views]
    for a, b in zip(qs, qs[1:]):
        for t in np.linspace(0, 1, 12):
            q = (1 - t) * a + t * b
            assert all(kin.fk(q, f)[2, 3] >= m - 1e-9 for f, m in Onboarder.TABLE_CLEARANCE if f != "camera")


def _placement(points: dict):
    from robot.tasks.onboard import Placement

    return Placement(list(points), [], [], {n: np.asarray(p, float) for n, p in points.items()},
                     {n: [0] for n in points}, {}, [], [])


def test_a_second_placement_is_registered_by_a_turn_on_the_table():
    from robot.tasks.onboard import OnboardConfig, Onboarder

    o = Onboarder.__new__(Onboarder)
    o.cfg, o.log = OnboardConfig(), lambda m: None
    first = {"a": [0.50, 0.00, 0.03], "b": [0.55, 0.02, 0.08], "c": [0.47, 0.05, 0.05]}
    a = np.radians(170.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    centre = np.array([0.5, 0.02, 0.0])
    moved = {n: R.T @ (np.asarray(p) - centre) + centre + [0.01, -0.02, 0] for n, p in first.items()}
    moved["d"] = np.array([0.52, 0.1, 0.06])  # seen only in the second placement
    pl = _placement({n: moved[n] for n in ("a", "b", "d")})
    G = o.register(1, pl, {n: np.asarray(p) for n, p in first.items()})
    for n in ("a", "b"):  # 2 shared keypoints fix the turn and the shift
        assert np.allclose((G @ np.r_[moved[n], 1])[:3], first[n], atol=1e-9)
    assert np.isclose(pl.registration["turn_deg"], 170.0) and pl.registration["shared"] == ["a", "b"]
    assert np.allclose(G[2], [0, 0, 1, 0]) and np.allclose((G @ np.r_[moved["c"], 1])[:3], first["c"])
    with pytest.raises(RobotError, match="placed 1 of the keypoints placed before"):
        o.register(1, _placement({"a": moved["a"], "d": moved["d"]}), {n: np.asarray(p) for n, p in first.items()})
    off = dict(moved, b=moved["b"] + [0.0, 0.0, 0.009])  # placed 9 mm off in the second placement
    pl = _placement({n: off[n] for n in ("a", "b", "c")})
    G = o.register(1, pl, {n: np.asarray(p) for n, p in first.items()})  # the two that agree register it
    assert pl.registration["not_agreeing"] == ["b"] and np.allclose((G @ np.r_[moved["c"], 1])[:3], first["c"])
    with pytest.raises(RobotError, match="mm off after the best turn"):  # two shared, and they disagree
        o.register(1, _placement({n: off[n] for n in ("a", "b")}), {n: np.asarray(p) for n, p in first.items()})


@pytest.mark.slow
def test_a_second_placement_adds_the_far_side_in_the_first_ones_frame(tmp_path):
    out = tmp_path / "drill"
    assert main(["--object", "drill", "--out", str(out), "--views", "5", "--placements", "2", "--drop-unconfirmed",
                 "--scales", "1,0.75", "--rotations", "0,45", "--working-views", "1", "--json",
                 str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    reg = s["placements"][1]
    assert len(reg["shared"]) >= 2 and max(reg["residual_mm"][n] for n in reg["shared"]) < 2.0
    assert abs(abs(reg["turn_deg"]) - 180.0) < 5.0  # the stand-in turned it by 180 deg
    placed_second = [n for n, k in s["keypoints"].items() if k["placement"] == 1]
    assert placed_second and s["ground_truth"]["max_mm"] < 5.0  # its far-side keypoints, in the first frame
    views = [json.loads(p.read_text()) for p in sorted((out / "views").glob("view_*.json"))]
    assert {v["placement"] for v in views} == {0, 1} and [v["source"] for v in views].count("user") == 2
    assert "working" in [v["source"] for v in views]  # a working-distance view, labelled by the placed points
    # a placed keypoint a view does not label is an unlabelled spot there, kept out of the search
    assert any(v["unlabelled"] for v in views)
    from anyokp import Prototypes
    from anyokp.matching import EXCLUDED_SQ_NORM

    p = Prototypes.load(out / "prototypes.okp")
    # each view, its 0.75 copy and both turned by 45 deg (rotations and scales: the final prototypes only)
    assert p.n_views == 4 * len(views) and p.scales == [1.0, 0.75] * 2 * len(views)
    assert p.rotations == [0.0, 0.0, 45.0, 45.0] * len(views)
    excluded = [(p.support_sq_norms[4 * i] == EXCLUDED_SQ_NORM).any().item() for i in range(len(views))]
    assert any(excluded) and all(e <= bool(v["unlabelled"]) for e, v in zip(excluded, views))
    # the accuracy bench takes the .okp as it is, or relearns its views at the rotations asked (scales kept)
    from types import SimpleNamespace

    from anyokp import AnyOKP
    from bench.sim_accuracy import onboarded_prototypes
    from robot.tasks.sim_setup import object_model

    cat = SimpleNamespace(name="drill", keypoint_names=list(object_model("drill").keypoint_names))
    same, kept = onboarded_prototypes(AnyOKP("effnet_lite0"), tmp_path, cat)
    assert same.n_views == p.n_views and [cat.keypoint_names[i] for i in kept] == p.names
    turned, _ = onboarded_prototypes(AnyOKP("effnet_lite0", rotations=(0, -30)), tmp_path, cat)
    assert sorted(set(turned.rotations)) == [-30.0, 0.0] and sorted(set(turned.scales)) == [0.75, 1.0]


def test_a_later_placement_that_cannot_be_used_stops_or_with_drop_unconfirmed_is_left_out():
    from robot.tasks.onboard import OnboardConfig, Onboarder

    o = Onboarder.__new__(Onboarder)
    said = []
    o.cfg, o.log = OnboardConfig(), said.append
    with pytest.raises(RobotError, match="placement 2: does not fit.*--drop-unconfirmed"):
        o._left_out(1, "does not fit")
    o.cfg = OnboardConfig(drop_unconfirmed=True)
    assert o._left_out(1, "does not fit") is None and "placement 2 left out: does not fit" in said[-1]


def test_a_keypoint_is_carried_from_view_to_neighbouring_view(monkeypatch):
    """Views 0, 15, 30, 45 deg around the object; a patch matches only within 20 deg: chained, the keypoint found in
    view 0 reaches all four; judged against view 0 alone (chain_views off) only the 15 deg one."""
    import robot.geometry.ray_refine as rr
    from robot.tasks.onboard import OnboardConfig, Onboarder, View

    def cam(deg: float) -> np.ndarray:
        a = np.radians(deg)
        T = np.eye(4)
        T[:3, 2] = [np.sin(a), 0.0, -np.cos(a)]  # optical axis, turned about y
        return T

    views = [View(np.zeros((4, 4, 3)), cam(d), np.zeros(6), {}, "detected") for d in (0, 15, 30, 45)]

    def ncc_by_angle(K, T_ref, gray_ref, uv, others, X, radius=10):
        cos = float(np.clip(T_ref[:3, 2] @ others[0][1][:3, 2], -1, 1))
        return np.array([0.9 if np.degrees(np.arccos(cos)) < 20 else 0.3])

    monkeypatch.setattr(rr, "point_view_ncc", ncc_by_angle)
    o = Onboarder.__new__(Onboarder)
    o.K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = np.array([0.0, 0.0, 1.0])
    grays = [np.zeros((4, 4))] * 4
    o.cfg = OnboardConfig()
    assert o.views_showing(X, [0], views, grays) == [0, 1, 2, 3]
    o.cfg = OnboardConfig(chain_views=False)
    assert o.views_showing(X, [0], views, grays) == [0, 1]
    o.cfg = OnboardConfig()
    assert o.views_showing(X, [3], views, grays) == [0, 1, 2, 3]
