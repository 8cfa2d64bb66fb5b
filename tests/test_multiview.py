"""Multi-view prototypes: several real support images, keypoints by name, hidden ones absent; --add-view."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from anyokp import AnyOKP, AnyOKPError, Prototypes
from anyokp.views import SupportView

sys.path.insert(0, str(Path(__file__).parent))
from photo_scenes import KEYPOINTS, NAMES, _background, _paste, object_crop, query_scene, support_scene  # noqa: E402


@pytest.fixture(scope="module")
def okp():
    return AnyOKP(backbone="effnet_lite0")


def second_view():
    """The object seen smaller and turned 30 deg on brick, with the forehead keypoint 'hidden' (not given)."""
    canvas = _background("brick.png", (0.8, 0.75, 0.7), (640, 480))
    M = _paste(canvas, object_crop(), (300, 250), 30.0, 0.7, 1.1, 1.0, (1, 1, 1))
    uv = KEYPOINTS @ M[:, :2].T + M[:, 2]
    return canvas, {n: uv[k].tolist() for k, n in enumerate(NAMES) if n != "forehead"}


def views():
    rgb0, kps0 = support_scene()
    rgb1, kps1 = second_view()
    T = np.eye(4)
    T[2, 3] = 0.4
    return [SupportView(rgb0, kps0, NAMES, T_object_camera=T), SupportView(rgb1, kps1)]


def test_learn_views_lays_out_keypoints_by_name_and_marks_hidden_ones(okp):
    p = okp.learn_views(views())
    assert p.n_views == 2 and p.names == NAMES
    assert p.presence().tolist() == [[True] * 4, [True, True, True, False]]
    assert p.max_covisible() == 4  # the first view shows all four: instances need 3, as with one view
    ident = p.proto_identity().reshape(2, -1)
    assert 3 in ident[0].tolist() and 3 not in ident[1].tolist()  # no prototype of the hidden one in view 1
    e = [tuple(x) for x in p.edges.tolist()]
    fh = [i for i, (k, l) in enumerate(e) if 3 in (k, l)]
    assert fh and torch.all(p.edge_prototypes[1, fh] == 0)  # no edge to it from view 1
    assert torch.any(p.edge_prototypes[0, fh] != 0)
    assert p.meta["view_poses"][0][2][3] == 0.4 and p.meta["view_poses"][1] is None
    assert p.support_boxes[1].tolist() != [0, 64, 0, 64]  # a second view is searched around the object only


def test_multiview_round_trip_and_add_view_equals_learning_together(okp, tmp_path):
    v = views()
    both = okp.learn_views(v)
    both.save(tmp_path / "mv.okp")
    back = Prototypes.load(tmp_path / "mv.okp")
    for k in ("support_features", "prototype_index", "keypoint_prototypes", "edges", "edge_prototypes", "support_boxes"):
        assert torch.equal(getattr(back, k), getattr(both, k)), k
    assert back.meta == json.loads(json.dumps(both.meta))
    added = okp.add_views(okp.learn_views(v[:1]), v[1:])
    for k in ("support_features", "prototype_index", "keypoint_prototypes", "edges", "support_boxes"):
        assert torch.equal(getattr(added, k), getattr(both, k)), k
    assert torch.allclose(added.edge_prototypes, both.edge_prototypes, atol=1e-6)


def test_a_new_name_in_an_added_view_becomes_a_new_identity(okp):
    rgb0, kps0 = support_scene()
    base = okp.learn(rgb0, kps0[:3], NAMES[:3])
    rgb1, kps1 = second_view()
    kps1["chin"] = [kps1["nose"][0], kps1["nose"][1] + 25.0]
    p = okp.add_views(base, [SupportView(rgb1, kps1)])
    assert p.names == NAMES[:3] + ["chin"]
    assert p.presence().tolist() == [[True, True, True, False], [True, True, True, True]]
    assert p.max_covisible() == 4
    two_sides = okp.add_views(okp.learn(rgb0, kps0[:2], NAMES[:2]), [SupportView(rgb1, {k: v for k, v in kps1.items() if k not in NAMES[:2]})])
    assert two_sides.n_kp == 4 and two_sides.max_covisible() == 2  # no view shows more than 2 of the 4
    assert (3, 0) not in [tuple(e) for e in p.edges.tolist()] and any(3 in e for e in p.edges.tolist())


def test_multiview_detection_on_real_photos(okp):
    p = okp.learn_views(views())
    img, gt = query_scene(3)
    det = okp.detect(img, p)
    assert len(det.instances) == len(gt)


def test_bad_views_are_one_clear_error(okp):
    rgb0, kps0 = support_scene()
    with pytest.raises(AnyOKPError, match="no support view"):
        okp.learn_views([])
    with pytest.raises(AnyOKPError, match="outside"):
        okp.learn_views([SupportView(rgb0, kps0, NAMES), SupportView(rgb0, {"nose": [900.0, 10.0]})])
    with pytest.raises(AnyOKPError, match="duplicate keypoint name"):
        okp.learn_views([SupportView(rgb0, kps0, ["a", "a", "b", "c"])])
    other = AnyOKP(backbone="effnet_lite0", binning=False)
    with pytest.raises(AnyOKPError, match="binning"):
        other.add_views(okp.learn(rgb0, kps0, NAMES), [SupportView(rgb0, kps0, NAMES)])


def _write_view(tmp_path, name, rgb, kps: dict):
    cv2.imwrite(str(tmp_path / f"{name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (tmp_path / f"{name}.json").write_text(json.dumps({"names": list(kps), "keypoints": list(kps.values())}))
    return tmp_path / f"{name}.png", tmp_path / f"{name}.json"


@pytest.mark.slow
def test_cli_learns_several_views_and_adds_one(tmp_path, capsys):
    """`anyokp learn` with several views, --add-view, scales and rotations; bad input is one line, exit 2. Run
    in-process (anyokp.__main__.main: the CLI's own parsing and exit codes, one backbone load for all of them)."""
    from anyokp.__main__ import main

    def _cli(*args):
        capsys.readouterr()
        code = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(args, code, out, err)

    rgb0, kps0 = support_scene()
    rgb1, kps1 = second_view()
    a = _write_view(tmp_path, "a", rgb0, dict(zip(NAMES, kps0.tolist())))
    b = _write_view(tmp_path, "b", rgb1, kps1)
    r = _cli("learn", "--image", a[0], "--keypoints", a[1], "--image", b[0], "--keypoints", b[1],
             "--out", tmp_path / "x.okp", "--backbone", "effnet_lite0")
    assert r.returncode == 0, r.stderr
    assert Prototypes.load(tmp_path / "x.okp").n_views == 2
    r = _cli("learn", "--image", a[0], "--keypoints", a[1], "--out", tmp_path / "y.okp", "--backbone", "effnet_lite0")
    assert r.returncode == 0, r.stderr
    r = _cli("learn", "--add-view", tmp_path / "y.okp", "--image", b[0], "--keypoints", b[1], "--out", tmp_path / "y.okp")
    assert r.returncode == 0, r.stderr
    assert Prototypes.load(tmp_path / "y.okp").n_views == 2
    # one --keypoints per --image, or a clear error and nothing written
    r = _cli("learn", "--image", a[0], "--image", b[0], "--keypoints", a[1], "--out", tmp_path / "z.okp",
             "--backbone", "effnet_lite0")
    assert r.returncode == 2 and "--keypoints" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "z.okp").exists()
    # scaled copies and unlabelled spots from the keypoint JSON
    doc = json.loads(Path(b[1]).read_text())
    doc["unlabelled"] = [[100.0, 100.0]]
    Path(b[1]).write_text(json.dumps(doc))
    r = _cli("learn", "--image", a[0], "--keypoints", a[1], "--image", b[0], "--keypoints", b[1], "--scales", "1,0.75",
             "--out", tmp_path / "s.okp", "--backbone", "effnet_lite0")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["scales"] == [1.0, 0.75, 1.0, 0.75]
    # a view added to turned, scaled prototypes is turned and scaled the same way
    r = _cli("learn", "--image", a[0], "--keypoints", a[1], "--rotations", "0,30", "--scales", "1,0.75",
             "--out", tmp_path / "r.okp", "--backbone", "effnet_lite0")
    assert r.returncode == 0, r.stderr
    r = _cli("learn", "--add-view", tmp_path / "r.okp", "--image", b[0], "--keypoints", b[1], "--out", tmp_path / "r.okp")
    assert r.returncode == 0, r.stderr
    p = Prototypes.load(tmp_path / "r.okp")
    assert p.n_views == 8 and p.rotations[4:] == p.rotations[:4] and p.scales[4:] == p.scales[:4]
    from anyokp.matching import EXCLUDED_SQ_NORM
    s = Prototypes.load(tmp_path / "s.okp")
    assert [(s.support_sq_norms[v] == EXCLUDED_SQ_NORM).any().item() for v in range(4)] == [False, False, True, True]
    r = _cli("learn", "--image", a[0], "--keypoints", a[1], "--scales", "0", "--out", tmp_path / "t.okp",
             "--backbone", "effnet_lite0")
    assert r.returncode == 2 and "between 0.25 and 4" in r.stderr and not (tmp_path / "t.okp").exists()


def look_alike_support():
    """Two copies of the object side by side, the left one labelled; the mask covers both (both are searched)."""
    canvas = _background("gravel.png", (0.75, 0.8, 0.85), (640, 480))
    M1 = _paste(canvas, object_crop(), (170, 240), 0.0, 0.6, 1.0, 1.0, (1, 1, 1))
    M2 = _paste(canvas, object_crop(), (470, 240), 0.0, 0.6, 1.0, 1.0, (1, 1, 1))
    mask = np.zeros(canvas.shape[:2], bool)
    mask[150:330, 80:560] = True
    return canvas, dict(zip(NAMES, (KEYPOINTS @ M1[:, :2].T + M1[:, 2]).tolist())), mask, KEYPOINTS @ M2[:, :2].T + M2[:, 2]


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.slow
def test_unlabelled_spots_give_a_look_alike_s_candidates_back(fast, tmp_path):
    from anyokp.matching import EXCLUDED_SQ_NORM

    rgb, kps, mask, spots = look_alike_support()
    q, gt = query_scene(3)
    plain = AnyOKP(backbone="effnet_lite0")
    plain.fast = fast
    without = plain.learn_views([SupportView(rgb, kps, mask=mask)])
    with_spots = plain.learn_views([SupportView(rgb, kps, mask=mask, unlabelled=spots)])
    excluded = with_spots.support_sq_norms[0] == EXCLUDED_SQ_NORM
    assert int(excluded.sum()) == 4 * 9  # 3x3 cells around each of the 4 spots, none of them a prototype
    assert not excluded.reshape(-1)[with_spots.prototype_index[0][with_spots.prototype_index[0] >= 0]].any()
    a, b = plain.detect(q, without), plain.detect(q, with_spots)
    assert len(b.candidates) > len(a.candidates)  # the unlabelled copy took a share of every keypoint's matches
    assert [len(i.keypoints) for i in b.instances] == [4] * len(gt)
    assert sum(len(i.keypoints) for i in a.instances) < 4 * len(gt)
    with_spots.save(tmp_path / "s.okp")
    assert torch.equal(Prototypes.load(tmp_path / "s.okp").support_sq_norms, with_spots.support_sq_norms)


def test_unlabelled_spots_in_the_keypoint_json(tmp_path):
    from anyokp.annotations import load_support_keypoints

    f = tmp_path / "k.json"
    f.write_text(json.dumps({"names": ["a", "b"], "keypoints": [[1, 2], [3, 4]], "unlabelled": [[5, 6]]}))
    assert load_support_keypoints(f).unlabelled.tolist() == [[5.0, 6.0]]
    f.write_text(json.dumps({"names": ["a", "b"], "keypoints": [[1, 2], [3, 4]], "unlabelled": [[5, "x"]]}))
    with pytest.raises(AnyOKPError, match="unlabelled spots in .* must be"):
        load_support_keypoints(f)
    with pytest.raises(AnyOKPError, match="unlabelled spots contain NaN"):
        SupportView(np.zeros((8, 8, 3), np.uint8), {"a": [1, 2]}, unlabelled=[[np.nan, 1.0]])
