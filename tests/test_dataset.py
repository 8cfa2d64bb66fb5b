"""Dataset writer round trip, refusal to overwrite, CLI errors, file-format helpers."""
import json

import numpy as np
import pytest

from anyokp.errors import AnyOKPError
from anyokp.imageio import load_rgb
from sim_scenes import dataset as D
from sim_scenes import scene as S


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "sim"
    D.write_dataset(out, seed=7, objects=["paper_box"], frames=3, instances=(2, 2), distractors=0, progress=False)
    return out


@pytest.mark.slow
def test_round_trip(small_dataset):
    ds = D.load_dataset(small_dataset)
    assert ds.seed == 7 and len(ds) == 1
    cat = next(iter(ds))
    assert cat.name == "paper_box"
    assert cat.support_image.is_file() and cat.card.is_file() and cat.support_json.is_file()
    assert load_rgb(cat.support_image).shape == (480, 640, 3)
    assert cat.support_keypoints.shape == (len(cat.keypoint_names), 2)
    assert len(cat.frames) == 3
    meta = json.loads((small_dataset / "dataset.json").read_text())
    assert meta["frame_counts"] == {"paper_box": 3} and meta["seed"] == 7
    for f in cat.frames:
        raw = json.loads(f.image.with_suffix(".json").read_text())
        assert load_rgb(f.image).shape == (480, 640, 3)
        assert len(f.instances) == 2 and len(f.poses) == 2
        for inst, gt in zip(f.instances, raw["instances"]):
            vis = [k for k, v in enumerate(gt["visible"]) if v]
            assert sorted(inst) == vis
            for k in vis:
                np.testing.assert_allclose(inst[k], gt["keypoints"][k])
        # keypoints re-projected from the stored object pose in the camera frame and K match the stored uv
        from sim_scenes.objects import get_object

        kp3 = get_object("paper_box").keypoints_3d
        for T_co, gt in zip(f.poses, raw["instances"]):
            Xc = kp3 @ T_co[:3, :3].T + T_co[:3, 3]
            uv = (Xc[:, :2] / Xc[:, 2:]) * np.diag(f.K)[:2] + f.K[:2, 2]
            np.testing.assert_allclose(uv, gt["keypoints"], atol=2e-3)
        dist = np.linalg.norm([p[:3, 3] for p in f.poses], axis=1)
        assert (dist > 0.2).all() and (dist < 0.8).all()
    card = (cat.card).read_text()
    assert "support_image: support.png" in card and "support_keypoints: support.json" in card


@pytest.mark.slow
def test_refuses_to_overwrite_then_overwrites(small_dataset):
    before = (small_dataset / "dataset.json").read_bytes()
    with pytest.raises(AnyOKPError, match="already exists"):
        D.write_dataset(small_dataset, seed=8, objects=["paper_box"], frames=1, progress=False)
    assert (small_dataset / "dataset.json").read_bytes() == before
    assert D.main(["--out", str(small_dataset), "--seed", "8", "--objects", "paper_box", "--frames", "1"]) == 2
    D.write_dataset(small_dataset, seed=8, objects=["paper_box"], frames=1, instances=(1, 1), distractors=0,
                    overwrite=True, progress=False)
    ds = D.load_dataset(small_dataset)
    assert ds.seed == 8 and len(next(iter(ds)).frames) == 1
    assert not list(small_dataset.parent.glob(".sim.*"))  # no temp folders left behind


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert D.main(["--out", str(tmp_path / "missing" / "ds"), "--objects", "paper_box", "--frames", "1"]) == 2
    assert D.main(["--out", str(tmp_path / "ds"), "--objects", "teapot_xyz", "--frames", "1"]) == 2
    assert D.main(["--out", str(tmp_path / "ds"), "--instances", "0-9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)
    assert not (tmp_path / "ds").exists()


def test_load_dataset_rejects_a_non_dataset(tmp_path):
    with pytest.raises(AnyOKPError, match="not found"):
        D.load_dataset(tmp_path)


def test_parse_instances_and_pose_dicts():
    assert D.parse_instances("3") == (3, 3) and D.parse_instances("2-4") == (2, 4)
    for bad in ("0", "3-2", "x", "1-5"):
        with pytest.raises(AnyOKPError):
            D.parse_instances(bad)
    T = S.orbit_pose([0.1, -0.2, 0.05], 33.0, 48.0, 0.45, roll_deg=5.0)
    d = D.pose_to_dict(T)
    assert len(d["quaternion"]) == 4 and abs(np.linalg.norm(d["quaternion"]) - 1) < 1e-12
    np.testing.assert_allclose(D.pose_from_dict(d), T, atol=1e-12)
    assert D.category_seed(1, "drill") == D.category_seed(1, "drill") != D.category_seed(2, "drill")


def test_query_trajectory_stays_in_range():
    rng = np.random.default_rng(0)
    centre = np.array([-0.47, 0.0, 0.05])
    poses = D.query_trajectory(rng, centre, 0.2, 50, 0.0)
    assert len(poses) == 50
    d = np.array([np.linalg.norm(T[:3, 3] - centre) for T in poses])
    assert d.min() >= D.MIN_DISTANCE - 0.03 and d.max() <= D.MAX_DISTANCE + 0.03
    el = np.degrees(np.arcsin(np.array([(T[2, 3] - centre[2]) for T in poses]) / d))
    assert el.min() > 25 and el.max() < 80 and el.max() - el.min() > 15
    # every camera looks at (near) the cluster centre
    for T in poses:
        to_c = (centre - T[:3, 3]) / np.linalg.norm(centre - T[:3, 3])
        assert to_c @ T[:3, 2] > 0.99
