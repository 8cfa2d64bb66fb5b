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
    assert vis[:, 1].min() < vis[0, 1]  # the one behind loses keypoints while it passes behind the other
    cen = np.array([np.mean(np.asarray(fj["instances"][1]["keypoints"])[:, 0]) for _, fj in frames])
    assert abs(cen[-1] - cen[0]) > 0.25 * w  # ... sliding across the view
    assert not np.array_equal(frames[0][0], frames[-1][0])
