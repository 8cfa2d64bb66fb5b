"""End to end in sim: pick and place (a free pose on the shelf, a refused unreachable place) and a clear-the-table
run of three drills into the bin, each pick in the JSON with its own result, pose error, place accuracy and times."""
from types import SimpleNamespace

import numpy as np
import pytest

from robot.errors import RobotError
from robot.tasks.pick import PickRun, setup_sim
from robot.tasks.place import Place, parse_place


@pytest.fixture(scope="module")
def okp(sim_pick_okp):
    return sim_pick_okp


def _setup(okp, instances: int, seed: int):
    args = SimpleNamespace(object="drill", scene_object=None, instances=instances, seed=seed, distractors=0,
                           camera_file=None, handeye_file=None, dry_run=False)
    return setup_sim(args, okp, lambda s: None)


@pytest.mark.slow
def test_place_on_a_free_pose_and_refuse_an_unreachable_one(okp):
    setup = _setup(okp, 2, 0)
    try:
        q0 = setup.backend.joint_positions()
        far = PickRun(setup, "nearest", 3, lambda s: None, place=Place("pose", np.array([1.4, 0.0, 0.0])))
        with pytest.raises(RobotError, match="out of the arm's reach"):
            far.check_place()
        assert np.abs(setup.backend.joint_positions() - q0).max() < 1e-9  # refused before anything moved
        place = parse_place("-0.08,0.55,0.10,90", setup.places)  # on the shelf, turned 90 deg
        run = PickRun(setup, "nearest", 3, lambda s: None, place=place)
        run.check_place()
        s = run.run()
    finally:
        for close in setup.closers:
            close()
    assert s["success"], s.get("reason")
    gt = s["place"]["ground_truth"]
    assert gt["ok"] and gt["error_mm"] < 20 and gt["yaw_error_deg"] < 10 and gt["lean_deg"] < 10
    assert s["ground_truth"]["others_moved_max_m"] < 0.02
    assert set(s["times_s"]) >= {"survey", "servo", "grasp", "lift", "place"}
    assert abs(sum(s["times_s"].values()) - s["sim_time_s"]) < 0.05


@pytest.mark.slow
def test_clear_three_drills_into_the_bin(okp):
    setup = _setup(okp, 3, 0)
    try:
        s = PickRun(setup, "all", 3, lambda s: None, place=setup.places["bin"]).run()
    finally:
        for close in setup.closers:
            close()
    assert s["success"], s.get("reason")
    assert len(s["picks"]) == 3 and s["picked"] == 3 and s["ground_truth"]["left_on_table"] == 0
    assert [p["place"]["spot"] for p in s["picks"]] == [1, 2, 3]  # spot 0, the bin's far corner, is out of reach
    for p in s["picks"]:
        assert p["success"] and p["place"]["ground_truth"]["ok"]
        assert p["ground_truth"]["pose_error_mm"] < 25 and p["robot_time_s"] > 0
        assert set(p["times_s"]) >= {"servo", "grasp", "lift", "place"}
    assert s["picks"][0]["with_survey_s"] > s["picks"][0]["robot_time_s"]
    assert len({p["ground_truth"]["chosen_instance"] for p in s["picks"]}) == 3  # three different drills
