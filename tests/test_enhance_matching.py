"""Binning, objectness, the fast binned similarity vs the 17 D reference, and BPP candidates on crafted features."""
import numpy as np
import pytest
import torch

from anyokp.enhance import ADJACENT, bin_features, binned_sq_norms, objectness_attention, objectness_map, pool3
from anyokp.matching import best_prototypes, best_prototypes_reference, binned_numerator, candidate_keypoints
from anyokp.prototypes import binned_vectors


def test_binning_on_tiny_hand_made_map():
    z = torch.arange(1, 1 + 7 * 7, dtype=torch.float32).reshape(1, 7, 7)
    b = bin_features(z)
    assert b.shape == (17, 7, 7)
    assert b[0, 3, 3] == z[0, 3, 3]
    # adjacent order is row-major: (-1,-1) first, (1,1) last
    assert b[1, 3, 3] == z[0, 2, 2] and b[8, 3, 3] == z[0, 4, 4]
    zp = pool3(z)
    assert torch.isclose(zp[0, 3, 3], z[0, 2:5, 2:5].mean())
    assert torch.isclose(zp[0, 0, 0], z[0, :2, :2].sum() / 9)  # zero padding is counted
    # spaced by 3 on the pooled map, zero outside
    assert b[9, 3, 3] == zp[0, 0, 0] and b[16, 3, 3] == zp[0, 6, 6]
    assert b[9, 1, 1] == 0 and b[1, 0, 0] == 0
    assert set(ADJACENT) == {(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)} - {(0, 0)}


def test_binned_vectors_and_norms_match_the_concatenation():
    torch.manual_seed(1)
    z = torch.randn(5, 12, 12)
    full = bin_features(z)
    ys, xs = torch.tensor([0, 5, 11]), torch.tensor([3, 5, 11])
    assert torch.allclose(binned_vectors(z, ys, xs), full[:, ys, xs].T)
    assert torch.allclose(binned_sq_norms(z), (full ** 2).sum(0), rtol=1e-5)


def test_objectness_is_min_max_normalised_and_scales_pixels():
    z = torch.zeros(4, 3, 3)
    z[:, 1, 1] = 2.0
    z[:, 0, 0] = -1.0
    o = objectness_map(z)
    assert o.max() == 1 and o.min() == -1 and torch.isclose(o[0, 0], torch.tensor(0.0))
    za, o2 = objectness_attention(z, alpha=5.0)
    assert torch.allclose(za[:, 1, 1], z[:, 1, 1] * torch.sigmoid(torch.tensor(5.0)))
    assert torch.allclose(za[:, 2, 2], torch.zeros(4))


@pytest.mark.parametrize("by_matmul", [True, False])
def test_fast_numerator_equals_the_17d_gram(by_matmul):
    torch.manual_seed(0)
    zs, zq = torch.randn(6, 16, 16), torch.randn(6, 16, 16)
    ref = bin_features(zq).reshape(102, -1).T @ bin_features(zs).reshape(102, -1)
    fast = binned_numerator(zq, zs, pooled_by_matmul=by_matmul)
    assert torch.allclose(fast, ref, atol=1e-4)


@pytest.mark.parametrize("binning", [True, False])
def test_fast_best_prototypes_match_reference_on_random_maps(binning):
    torch.manual_seed(2)
    zs, zq = torch.randn(32, 64, 64).relu(), torch.randn(32, 64, 64).relu()
    i1, s1 = best_prototypes(zs, zq, binning)
    i2, s2 = best_prototypes_reference(zs, zq, binning)
    assert (i1 == i2).float().mean() > 0.999  # ties aside
    assert torch.allclose(s1, s2, atol=1e-5)


def test_bpp_one_to_many_on_crafted_features():
    """Two query copies of a support keypoint's feature both become candidates of that identity."""
    G, D = 16, 8
    zs = torch.zeros(D, G, G)
    zs[0] = 1.0  # background everywhere
    zs[:, 4, 4] = 0
    zs[3, 4, 4] = 1.0  # keypoint 0 at (x=4, y=4)
    zs[:, 10, 12] = 0
    zs[5, 10, 12] = 1.0  # keypoint 1 at (x=12, y=10)
    zq = torch.zeros(D, G, G)
    zq[0] = 1.0
    for (y, x, ch) in [(2, 3, 3), (12, 8, 3), (7, 7, 5)]:
        zq[:, y, x] = 0
        zq[ch, y, x] = 1.0
    idx, sim = best_prototypes(zs, zq, binning=False)
    ident = torch.full((G * G,), -1, dtype=torch.long)
    for k, (y, x) in enumerate([(4, 4), (10, 12)]):
        ident[y * G + x] = k
    c = candidate_keypoints(idx, sim, ident, 2, G, tau_kp=0.0, nms_radius=1)
    got = sorted((int(k), float(x), float(y)) for k, x, y, _ in c.tolist())
    assert got == [(0, 3.5, 2.5), (0, 8.5, 12.5), (1, 7.5, 7.5)]
    assert torch.allclose(c[:, 3], torch.ones(3))


def test_nms_keeps_one_peak_per_blob_and_refines_subcell():
    G = 16
    sim = torch.full((G * G,), 0.1)
    idx = torch.zeros(G * G, dtype=torch.long)
    ident = torch.tensor([0] + [-1] * (G * G - 1))
    s = sim.view(G, G)
    s[5, 5], s[5, 6], s[6, 5] = 0.9, 0.9 * 0.999, 0.5
    c = candidate_keypoints(idx, sim, ident, 1, G, tau_kp=0.2, nms_radius=2)
    # every pixel maps to identity 0; tau_kp removes the 0.1 background, NMS leaves one peak
    assert len(c) == 1
    k, x, y, sc = c[0].tolist()
    assert sc == pytest.approx(0.9)
    assert 5.5 < x < 6.5 and 5.5 < y < 6.0  # pulled toward the strong right neighbour, less toward the weak lower one


def test_fast_detect_never_builds_the_17d_map(monkeypatch):
    """The fast path must not call the concatenating binning (issue: no 17 D-channel tensor allocated)."""
    import anyokp.enhance as enhance
    import anyokp.matching as matching
    from anyokp import AnyOKP

    def forbidden(*a, **k):
        raise AssertionError("17 D binned map built on the fast path")

    monkeypatch.setattr(enhance, "bin_features", forbidden)
    monkeypatch.setattr(matching, "bin_features", forbidden)
    okp = AnyOKP(backbone="effnet_lite0", device="cpu")
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (200, 240, 3), dtype=np.uint8)
    protos = okp.learn(img, np.array([[50.0, 60.0], [150.0, 90.0], [100.0, 150.0]]))
    det = okp.detect(img, protos)
    assert det.timings["bpp"] > 0


def test_workspace_serves_inference_and_plain_calls_of_any_size():
    """Buffers made under inference_mode cannot be written outside it; a smaller call reuses a larger buffer."""
    from anyokp.matching import Workspace

    ws = Workspace()
    with torch.inference_mode():
        big = ws.get((8, 8, 8, 8), torch.device("cpu"))
        big[0].fill_(1.0)
    small = ws.get((4, 4, 4, 4), torch.device("cpu"))
    small[0].fill_(2.0)  # would raise if it were a view of an inference tensor
    with torch.inference_mode():
        again = ws.get((4, 4, 8, 8), torch.device("cpu"))
        assert again[0].data_ptr() == big[0].data_ptr()  # reused, not reallocated
    zs, zq = torch.randn(6, 16, 16), torch.randn(6, 16, 16)
    with torch.inference_mode():
        binned_numerator(zq, torch.randn(6, 20, 20))
    ref = bin_features(zq).reshape(102, -1).T @ bin_features(zs).reshape(102, -1)
    assert torch.allclose(binned_numerator(zq, zs), ref, atol=1e-4)
