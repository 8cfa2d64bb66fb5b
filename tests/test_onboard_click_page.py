"""robot.onboard's annotator page over rtde (onboard_setups.ask_page): a click it asks for is answered through the
page (the keypoints already seen shown on it), and a run with nobody to answer ends in bounded time with a one-line
error naming the keypoint and the file to write, leaving no answer and no request file behind."""
from __future__ import annotations

import json
import time
from argparse import Namespace

import numpy as np
import pytest

from robot.errors import RobotError
from robot.tasks.onboard_setups import ask_page
from tests.onboard_clicker import PageClicker

RGB = np.full((48, 64, 3), 90, np.uint8)
SHOWN = {"chuck_tip": np.array([10.0, 12.0]), "handle_end": np.array([40.0, 30.0])}
WHAT = "keypoint 'battery_front' needs a second click in view 3 (one view cannot fix its depth)"
REQ = {"ask": "second click", "keypoint": "battery_front", "view": 3}


def args(**kw) -> Namespace:
    return Namespace(**{"no_interactive": False, "click_timeout": 30.0, "annotate_port": 0, **kw})


def test_the_page_is_answered_with_the_asked_keypoint_beside_the_ones_shown(tmp_path):
    path = tmp_path / "card_second_battery_front_v03.json"
    with PageClicker(tmp_path, lambda req: [21.5, 33.0]) as clicker:
        assert ask_page(RGB, path, path.with_suffix(".png"), args(), lambda s: None, WHAT, REQ, SHOWN) == path
    doc = json.loads(path.read_text())
    assert doc["names"] == ["chuck_tip", "handle_end", "battery_front"]
    assert doc["keypoints"] == [[10.0, 12.0], [40.0, 30.0], [21.5, 33.0]]
    assert [r["keypoint"] for r in clicker.answered] == ["battery_front"] and not clicker.errors
    assert clicker.answered[0]["view"] == 3 and clicker.answered[0]["answer"] == str(path)
    assert not list(tmp_path.glob("*.request.json")) and path.with_suffix(".png").is_file()


def test_nobody_answering_ends_after_the_click_timeout_naming_the_keypoint_and_the_file(tmp_path):
    path = tmp_path / "card_second_battery_front_v03.json"
    lines = []
    t0 = time.monotonic()
    with pytest.raises(RobotError) as e:
        ask_page(RGB, path, path.with_suffix(".png"), args(click_timeout=1.0), lines.append, WHAT, REQ, SHOWN)
    assert time.monotonic() - t0 < 10
    msg = str(e.value)
    assert "\n" not in msg and "'battery_front'" in msg and "--click-timeout" in msg and str(path) in msg
    assert any("http://127.0.0.1:" in s for s in lines)  # the page was offered while it waited
    assert not path.exists() and not list(tmp_path.glob("*.request.json"))


def test_no_interactive_refuses_at_once_without_a_page(tmp_path):
    path = tmp_path / "card_second_battery_front_v03.json"
    lines = []
    t0 = time.monotonic()
    with pytest.raises(RobotError) as e:
        ask_page(RGB, path, path.with_suffix(".png"), args(no_interactive=True), lines.append, WHAT, REQ, SHOWN)
    assert time.monotonic() - t0 < 2 and not lines
    msg = str(e.value)
    assert "'battery_front'" in msg and "--no-interactive" in msg and str(path) in msg and "\n" not in msg
    assert not path.exists() and not list(tmp_path.glob("*.request.json"))
    assert path.with_suffix(".png").is_file()  # the view's image, to click in offline


def test_the_cli_refuses_a_click_timeout_that_is_not_a_positive_number(tmp_path, capsys):
    from robot.tasks.onboard_cli import main

    out = tmp_path / "card"
    assert main(["--object", "drill", "--backend", "rtde", "--click-timeout", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("--click-timeout 0.0: give a number of seconds above 0") and not out.exists()
