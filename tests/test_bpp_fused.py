"""The fused CPU best-prototype search: same argmax and scores as the paper's 17 D concatenation and the torch path."""
import pytest
import torch

from anyokp import bpp_cpu, matching
from anyokp.enhance import binned_sq_norms
from anyokp.matching import best_prototypes, best_prototypes_reference, searched_rect

BOXES = [[0, 64, 0, 64], [10, 42, 14, 46], [30, 64, 0, 30], [0, 20, 50, 64], [3, 14, 5, 17]]


def maps(seed: int, d: int = 24, views: int = len(BOXES)):
    g = torch.Generator().manual_seed(seed)
    zq = torch.randn(d, 64, 64, generator=g)
    zs = torch.randn(views, d, 64, 64, generator=g)
    return zq, zs, torch.stack([binned_sq_norms(z) for z in zs])


def test_numba_is_installed():
    assert bpp_cpu.available()  # a core dependency: the CPU hot path must not silently fall back


def test_searched_rect_known_answers():
    assert bpp_cpu.RING == matching.CROP_RING  # the fused blocks keep exactly the ring the crops keep
    assert searched_rect((0, 64, 0, 64), 64, 64) == (0, 64, 0, 64)
    assert searched_rect((10, 42, 14, 46), 64, 64) == (14, 38, 18, 42)  # CROP_RING = 4 on inner sides
    assert searched_rect((30, 64, 0, 30), 64, 64) == (34, 64, 0, 26)


@pytest.mark.parametrize("seed", [0, 1])
def test_fused_equals_reference_and_torch_path(seed, monkeypatch):
    zq, zs, sq = maps(seed)
    boxes = torch.tensor(BOXES)
    with torch.inference_mode():
        i_ref, s_ref = best_prototypes_reference(zs, zq, True, boxes)
        i_fused, s_fused = best_prototypes(zs, zq, True, sq, boxes)
        monkeypatch.setattr(bpp_cpu, "numba", None)
        assert not bpp_cpu.available()
        i_torch, s_torch = best_prototypes(zs, zq, True, sq, boxes)
    assert (i_fused == i_ref).all()
    torch.testing.assert_close(s_fused, s_ref, atol=1e-5, rtol=0)
    # the torch path scores unsearched crop pixels 0 instead of leaving them out: compare where a match is positive
    pos = s_ref > 0
    assert (i_torch[pos] == i_fused[pos]).all()


def test_box_too_small_to_search_gives_no_match():
    zq, zs, sq = maps(2, views=2)
    boxes = torch.tensor([[20, 40, 20, 40], [10, 16, 10, 16]])  # the second view has nothing left after its ring
    with torch.inference_mode():
        i, s = best_prototypes(zs, zq, True, sq, boxes)
        i0, s0 = best_prototypes(zs[:1], zq, True, sq[:1], boxes[:1])
    assert (i == i0).all() and torch.equal(s, s0)


def test_matching_module_uses_the_fused_kernel(monkeypatch):
    calls = []
    orig = bpp_cpu.search
    monkeypatch.setattr(bpp_cpu, "search", lambda *a, **k: calls.append(1) or orig(*a, **k))
    zq, zs, sq = maps(3, views=2)
    with torch.inference_mode():
        matching.best_prototypes(zs, zq, True, sq, torch.tensor(BOXES[1:3]))
    assert len(calls) == 1  # both views' blocks in one matmul and one pass


@pytest.mark.parametrize("columns", [1, 2000])
def test_views_split_over_several_matmuls_give_the_same_answer(columns, monkeypatch):
    zq, zs, sq = maps(4)
    boxes = torch.tensor(BOXES)
    with torch.inference_mode():
        i_all, s_all = best_prototypes(zs, zq, True, sq, boxes)
        monkeypatch.setattr(matching, "FUSED_COLUMNS", columns)  # 1: one view per matmul; 2000: a few per matmul
        i_split, s_split = best_prototypes(zs, zq, True, sq, boxes)
    assert (i_split == i_all).all() and torch.equal(s_split, s_all)


def test_fused_on_maps_of_other_sizes_and_without_support_norms():
    g = torch.Generator().manual_seed(5)
    zq = torch.randn(8, 23, 31, generator=g)  # the query need not be square nor the support's size
    zs = torch.randn(3, 8, 20, 26, generator=g)
    boxes = torch.tensor([[0, 20, 0, 26], [2, 19, 9, 26], [0, 12, 0, 11]])
    with torch.inference_mode():
        i_ref, s_ref = best_prototypes_reference(zs, zq, True, boxes)
        i_fused, s_fused = best_prototypes(zs, zq, True, None, boxes)
    assert (i_fused == i_ref).all()
    torch.testing.assert_close(s_fused, s_ref, atol=1e-5, rtol=0)


def test_query_norms_match_the_binned_norms():
    z = torch.randn(24, 37, 29, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(torch.from_numpy(bpp_cpu.query_sq_norms(z.numpy())), binned_sq_norms(z),
                               rtol=1e-5, atol=1e-5)


def test_coarse_channels_give_the_same_search():
    """Query channels that are a per-pixel multiple of a bilinearly upsampled coarse map (effnet's stride-16 stage):
    their Gram taken at the coarse resolution gives the plain search's answer; other maps fall back to it."""
    g = torch.Generator().manual_seed(7)
    coarse = torch.randn(12, 16, 16, generator=g)
    up = torch.nn.functional.interpolate(coarse[None], size=(32, 32), mode="bilinear", align_corners=False)[0]
    scale = torch.rand(32, 32, generator=g) + 0.5
    zq = torch.cat([torch.randn(8, 32, 32, generator=g), up * scale, torch.randn(4, 32, 32, generator=g)])
    zs = torch.randn(3, 24, 32, 32, generator=g)
    boxes = torch.tensor([[0, 32, 0, 32], [4, 28, 10, 32], [0, 14, 0, 13]])
    with torch.inference_mode():
        assert matching._coarse_factor(zq, coarse, (8, 20)) is not None
        i_plain, s_plain = best_prototypes(zs, zq, True, None, boxes)
        i_c, s_c = best_prototypes(zs, zq, True, None, boxes, query_coarse=(coarse, (8, 20)))
        i_ref, _ = best_prototypes_reference(zs, zq, True, boxes)
        assert matching._coarse_factor(zq, coarse.flip(1), (8, 20)) is None  # not its coarse map: plain Gram
        i_bad, s_bad = best_prototypes(zs, zq, True, None, boxes, query_coarse=(coarse.flip(1), (8, 20)))
    assert (i_c == i_plain).all() and (i_c == i_ref).all()
    torch.testing.assert_close(s_c, s_plain, atol=1e-5, rtol=0)
    assert (i_bad == i_plain).all() and torch.equal(s_bad, s_plain)


def test_equal_scores_keep_the_first_support_pixel_and_view():
    # a constant map: every support pixel 4 cells or more from the border has the same binned vector as an
    # interior query pixel (cosine 1), so the first of them in row-major order, in the first view, must win
    zq = torch.ones(8, 20, 20)
    zs = torch.ones(2, 8, 20, 20)
    with torch.inference_mode():
        i, s = best_prototypes(zs, zq, True, None, torch.tensor([[0, 20, 0, 20], [0, 20, 0, 20]]))
    interior = torch.zeros(20, 20, dtype=torch.bool)
    interior[4:16, 4:16] = True
    interior = interior.reshape(-1)
    assert (i[interior] == 4 * 20 + 4).all()
    torch.testing.assert_close(s[interior], torch.ones(int(interior.sum())), atol=1e-5, rtol=0)


@pytest.mark.parametrize("align", [1, 16, 64])
def test_gram_padding_does_not_change_the_search(align, monkeypatch):
    zq, zs, sq = maps(7)
    boxes = torch.tensor(BOXES)
    widths = []
    orig = bpp_cpu.search
    monkeypatch.setattr(bpp_cpu, "search", lambda g, *a, **k: widths.append(g.shape[1]) or orig(g, *a, **k))
    monkeypatch.setattr(matching, "GRAM_ALIGN", align)
    with torch.inference_mode():
        i_ref, s_ref = best_prototypes_reference(zs, zq, True, boxes)
        i, s = best_prototypes(zs, zq, True, sq, boxes)
    assert all(w % align == 0 for w in widths)
    assert (i == i_ref).all()
    torch.testing.assert_close(s, s_ref, atol=1e-5, rtol=0)


def test_query_reach_known_answers():
    cells = torch.zeros(12, 12, dtype=torch.bool)
    cells[5, 6] = True
    reach = bpp_cpu.query_reach(cells.reshape(-1).numpy(), 12, 12).reshape(12, 12)
    want = torch.zeros(12, 12, dtype=torch.bool)
    want[1:10, 2:11] = True  # QUERY_REACH = 4 cells every way (Chebyshev)
    assert bpp_cpu.QUERY_REACH == 4 and (torch.from_numpy(reach) == want).all()
    cells[0, 0] = True  # clipped at the map's corner
    reach = bpp_cpu.query_reach(cells.reshape(-1).numpy(), 12, 12).reshape(12, 12)
    assert reach[:5, :5].all() and not reach[5:, :2].any()


@pytest.mark.parametrize("views", [None, [0, 2, 4]])
def test_a_subset_of_query_cells_is_searched_exactly(views, monkeypatch):
    """The search at a few query cells (a cluster, a lone cell, the map's corner) gives the whole map's answer
    there, with the Gram taken only on the rows it reads, and scores every other cell -inf; the torch path too."""
    zq, zs, sq = maps(3)
    boxes = torch.tensor(BOXES)
    cells = torch.zeros(64, 64, dtype=torch.bool)
    cells[20:26, 30:41] = True
    cells[50, 5] = True
    cells[63, 63] = True
    cells = cells.reshape(-1)
    assert bpp_cpu.query_reach(cells.numpy(), 64, 64).mean() < matching.SUBSET_ROWS  # the row-subset path
    with torch.inference_mode():
        i_all, s_all = best_prototypes(zs, zq, True, sq, boxes, views=views)
        i_sub, s_sub = best_prototypes(zs, zq, True, sq, boxes, views=views, cells=cells)
        monkeypatch.setattr(bpp_cpu, "numba", None)
        i_t, s_t = best_prototypes(zs, zq, True, sq, boxes, views=views, cells=cells)
    assert torch.equal(i_sub[cells], i_all[cells])
    torch.testing.assert_close(s_sub[cells], s_all[cells], atol=1e-6, rtol=0)
    assert torch.isneginf(s_sub[~cells]).all() and torch.isneginf(s_t[~cells]).all()
    pos = s_all[cells] > 0
    assert torch.equal(i_t[cells][pos], i_all[cells][pos])


def test_a_subset_of_query_cells_with_the_coarse_channels():
    g = torch.Generator().manual_seed(8)
    coarse = torch.randn(12, 16, 16, generator=g)
    up = torch.nn.functional.interpolate(coarse[None], size=(32, 32), mode="bilinear", align_corners=False)[0]
    zq = torch.cat([torch.randn(8, 32, 32, generator=g), up * (torch.rand(32, 32, generator=g) + 0.5)])
    zs = torch.randn(2, 20, 32, 32, generator=g)
    boxes = torch.tensor([[0, 32, 0, 32], [4, 28, 10, 32]])
    cells = torch.zeros(32, 32, dtype=torch.bool)
    cells[3:6, 20:24] = True
    cells = cells.reshape(-1)
    with torch.inference_mode():
        i_all, s_all = best_prototypes(zs, zq, True, None, boxes, query_coarse=(coarse, (8, 20)))
        i_sub, s_sub = best_prototypes(zs, zq, True, None, boxes, query_coarse=(coarse, (8, 20)), cells=cells)
    assert torch.equal(i_sub[cells], i_all[cells])
    torch.testing.assert_close(s_sub[cells], s_all[cells], atol=1e-5, rtol=0)


def test_row_band_known_answers():
    reach = torch.zeros(10, 6, dtype=torch.bool)
    assert matching.row_band(reach.reshape(-1).numpy(), 10, 6) == (0, 0)
    reach[2, 5] = reach[7, 0] = True
    assert matching.row_band(reach.reshape(-1).numpy(), 10, 6) == (2, 8)


@pytest.mark.parametrize("coarse", [False, True])
def test_a_band_of_image_rows_is_searched_exactly(coarse):
    """A letterboxed 4:3 frame's image rows (the top 48 of 64): the Gram and the passes run on the band of rows
    the search reads (52 rows, one slice), and give the whole map's answer there; the padding's rows score -inf."""
    g = torch.Generator().manual_seed(11)
    if coarse:
        cm = torch.randn(12, 16, 16, generator=g)
        up = torch.nn.functional.interpolate(cm[None], size=(64, 64), mode="bilinear", align_corners=False)[0]
        zq = torch.cat([torch.randn(12, 64, 64, generator=g), up * (torch.rand(64, 64, generator=g) + 0.5)])
        qc = (cm, (12, 24))
    else:
        zq, qc = torch.randn(24, 64, 64, generator=g), None
    zs = torch.randn(len(BOXES), 24, 64, 64, generator=g)
    sq = torch.stack([binned_sq_norms(z) for z in zs])
    boxes = torch.tensor(BOXES)
    cells = torch.zeros(64, 64, dtype=torch.bool)
    cells[:48] = True
    cells = cells.reshape(-1)
    reach = bpp_cpu.query_reach(cells.numpy(), 64, 64)
    assert matching.row_band(reach, 64, 64) == (0, 52) and reach.mean() <= matching.SUBSET_ROWS  # not the gather
    with torch.inference_mode():
        i_all, s_all = best_prototypes(zs, zq, True, sq, boxes, query_coarse=qc)
        i_sub, s_sub = best_prototypes(zs, zq, True, sq, boxes, query_coarse=qc, cells=cells)
        i_none, s_none = best_prototypes(zs, zq, True, sq, boxes, query_coarse=qc, cells=torch.zeros_like(cells))
    assert torch.equal(i_sub[cells], i_all[cells])
    torch.testing.assert_close(s_sub[cells], s_all[cells], atol=1e-5, rtol=0)
    assert torch.isneginf(s_sub[~cells]).all() and torch.isneginf(s_none).all()


def test_support_blocks_are_kept_between_searches_and_rebuilt_after_a_write(monkeypatch):
    """The second search of the same stack reuses its blocks (none built again) and gives the same answer; an
    in-place write to the stack, or another stack, builds them afresh (the reference agrees after the write)."""
    zq, zs, sq = maps(5, d=16, views=3)
    boxes = torch.tensor(BOXES[:3])
    matching._BLOCKS.clear()
    built = []
    real = matching._support_block
    monkeypatch.setattr(matching, "_support_block", lambda *a: built.append(a[2]) or real(*a))
    i1, s1 = best_prototypes(zs, zq, True, sq, boxes)
    assert sorted(built) == [0, 1, 2]
    i2, s2 = best_prototypes(zs, zq, True, sq, boxes, views=[0, 2])
    i3, s3 = best_prototypes(zs, zq, True, sq, boxes)
    assert sorted(built) == [0, 1, 2] and torch.equal(i1, i3) and torch.equal(s1, s3)
    zs[1].mul_(-1.0)  # a write: the stack's version counter moves
    sq = torch.stack([binned_sq_norms(z) for z in zs])
    i4, s4 = best_prototypes(zs, zq, True, sq, boxes)
    assert sorted(built) == [0, 0, 1, 1, 2, 2]
    i_ref, s_ref = best_prototypes_reference(zs, zq, True, boxes)
    assert torch.equal(i4, i_ref) and not torch.equal(i4, i1)
    torch.testing.assert_close(s4, s_ref, atol=1e-5, rtol=0)
    best_prototypes(zs.clone(), zq, True, sq, boxes)  # another stack, same values
    assert len(built) == 9
