"""bench/pick_success.py's failure causes and the reason its log gives for each failed trial."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.pick_success import failure_cause, failure_text  # noqa: E402


def test_a_lifted_pick_that_moved_a_neighbour_is_a_failure_that_says_so():
    s = {"success": True, "ground_truth": {"others_moved_max_m": 0.034}}
    assert failure_cause(s) == "other"
    assert failure_text(s) == "the chosen instance was lifted, but another object moved 3.4 cm"


def test_causes_from_the_pick_summary():
    assert failure_cause({"success": True, "ground_truth": {"others_moved_max_m": 0.005}}) is None
    out = {"success": False, "reason": "instance index 2 is out of range: 2 instance(s) with a valid pose (use 0..1)"}
    assert failure_cause(out) == "not found" and failure_text(out) == out["reason"]
    held = {"success": False, "reason": "the object was not held after the lift",
            "ground_truth": {"chosen_lift_m": 0.0}}
    assert failure_cause(held) == "grasp missed"
    assert failure_cause({**held, "ground_truth": {"chosen_lift_m": 0.05}}) == "dropped"
    assert failure_cause({"success": False, "reason": "x", "detected": 3, "with_pose": 0}) == "pose refused"


def test_a_blocked_approach_counts_as_a_missed_grasp():
    s = {"success": False, "reason": "the approach was blocked 4.1 cm short of the grasp: something stands where the "
         "arm must go (the arm stopped on it and backed off)", "detected": 3, "with_pose": 3}
    assert failure_cause(s) == "grasp missed"
