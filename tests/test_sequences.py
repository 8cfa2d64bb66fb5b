"""Moving sim sequences for tracking: GT identities per frame, the instance behind passes behind, bad CLI input."""
import numpy as np
import pytest

from sim_scenes import sequences


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert sequences.main(["--out", str(tmp_path / "a"), "--instances", "1"]) == 2
    assert "2-4 duplicates" in capsys.readouterr().err
    assert sequences.main(["--out", str(tmp_path / "b"), "--row-gap", "2", "--objects", "drill"]) == 2
    assert "--row-gap" in capsys.readouterr().err
    assert sequences.main(["--out", str(tmp_path / "no" / "c")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_instance_behind_slides_across_and_is_partly_hidden():
    from sim_scenes.objects import get_object

    w = 320
    frames = list(sequences.render_moving(get_object("drill"), seed=3, frames=30, n_instances=2, width=w, height=240))
    assert all([i["instance"] for i in fj["instances"]] == [0, 1] for _, fj in frames)  # one identity per object
    vis = np.array([[sum(i["visible"]) for i in fj["instances"]] for _, fj in frames])
    cen = np.array([[np.mean(np.asarray(i["keypoints"])[:, 0]) for i in fj["instances"]] for _, fj in frames])
    assert abs(cen[-1, 1] - cen[0, 1]) > 0.25 * w  # the one behind slides across the view
    passing = int(np.argmin(np.abs(cen[:, 1] - cen[:, 0])))
    assert vis[passing, 1] < vis[:, 1].max()  # ... and shows fewer keypoints where it passes behind the other
    assert not np.array_equal(frames[0][0], frames[-1][0])
