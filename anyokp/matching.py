"""Similarity of binned features (eq. 6), best-prototype search (eq. 7) and NMS -> candidate keypoints (III-C).

The fast path never builds the 17 D-channel binned maps: the binned cosine is a sum of 17 shifted terms of
two D-channel Gram matrices, computed as 3-tap passes along the joint (support, query) shift.
"""
from __future__ import annotations

import math
import threading
import weakref
from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from . import bpp_cpu
from .enhance import SPACING, bin_features, binned_sq_norms, pool3


class Workspace:
    """Reused 64 MB buffers for the (query, support) Gram passes: fresh allocations page-fault and cost more than the adds."""

    def __init__(self) -> None:
        self._bufs: dict[tuple[str, bool], list[torch.Tensor]] = {}

    def get(self, shape: tuple[int, ...], device: torch.device, n: int = 4) -> list[torch.Tensor]:
        """n float32 tensors of `shape` on `device`: views of the same buffers on every call, grown when too small
        (a full support view and the smaller cropped ones share them)."""
        # tensors made under inference_mode cannot be written outside it: one set per mode
        key, size = (str(device), torch.is_inference_mode_enabled()), math.prod(shape)
        bufs = self._bufs.get(key)
        if bufs is None or len(bufs) < n or bufs[0].numel() < size:
            self._bufs.pop(key, None)
            bufs = self._bufs[key] = [torch.empty(size, device=device, dtype=torch.float32) for _ in range(n)]
        return [b[:size].view(shape) for b in bufs[:n]]


_LOCAL = threading.local()


def _workspace(name: str = "gram") -> Workspace:
    """This thread's workspace `name`: detections running in parallel threads never share buffers."""
    if not hasattr(_LOCAL, "ws"):
        _LOCAL.ws = {}
    return _LOCAL.ws.setdefault(name, Workspace())


def _slices(axes: tuple[int, ...], shape: tuple[int, ...], step: int) -> tuple[tuple, tuple]:
    lo = [slice(None)] * 4
    hi = [slice(None)] * 4
    for ax in axes:
        lo[ax], hi[ax] = slice(0, shape[ax] - step), slice(step, shape[ax])
    return tuple(lo), tuple(hi)


def box_pass(src: torch.Tensor, dst: torch.Tensor, axes: tuple[int, ...], step: int = 1, accumulate: bool = False) -> torch.Tensor:
    """dst (+)= sum over t in {-step, 0, step} of src shifted by t along all `axes` together, zero outside.

    axes (0, 2) or (1, 3) is a joint shift of query and support (binning); a single axis is a plain box filter.
    Without `accumulate`, the copy is fused into the first shifted add (one pass less over memory).
    """
    lo, hi = _slices(axes, src.shape, step)
    if accumulate:
        dst += src
        dst[hi] += src[lo]
    else:
        torch.add(src[hi], src[lo], out=dst[hi])
        for ax in axes:  # the slabs the shifted add did not write: their sources are outside, plain copy
            edge = [slice(None)] * 4
            edge[ax] = slice(0, step)
            dst[tuple(edge)] = src[tuple(edge)]
    dst[lo] += src[hi]
    return dst


def binned_numerator(zq: torch.Tensor, zs: torch.Tensor, pooled_by_matmul: bool | None = None,
                     workspace: Workspace | None = None, zs_pooled: torch.Tensor | None = None,
                     zq_pooled: torch.Tensor | None = None) -> torch.Tensor:
    """Dot products of the binned vectors of every query pixel with every support pixel, (Hq*Wq, Hs*Ws).

    zq (D, Hq, Wq), zs (D, Hs, Ws): enhanced maps Z_A (zs may be a crop of a support map, with `zs_pooled` the
    same crop of its pooled map; `zq_pooled` the query's pooled map when already computed). The pooled Gram comes from a second D-matmul on the pooled maps (cheaper for
    small D) or from four box passes on the plain Gram (cheaper for large D); None picks by D. The result lives
    in a reused workspace buffer: copy it to keep it past the next call.
    """
    D, Hq, Wq = zq.shape
    Hs, Ws = zs.shape[1:]
    nq, ns = Hq * Wq, Hs * Ws
    g, gp, t, num = (workspace or _workspace()).get((Hq, Wq, Hs, Ws), zq.device)
    torch.mm(zq.reshape(D, -1).T, zs.reshape(D, -1), out=g.view(nq, ns))
    if pooled_by_matmul is None:
        pooled_by_matmul = D <= 384
    if pooled_by_matmul:
        zp = pool3(zs) if zs_pooled is None else zs_pooled
        zqp = pool3(zq) if zq_pooled is None else zq_pooled
        torch.mm(zqp.reshape(D, -1).T, zp.reshape(D, -1), out=gp.view(nq, ns))
    else:
        box_pass(g, t, (0,))
        box_pass(t, num, (1,))
        box_pass(num, t, (2,))
        box_pass(t, gp, (3,))
        gp /= 81.0
    box_pass(g, t, (0, 2), 1)
    box_pass(t, num, (1, 3), 1)
    num -= gp
    box_pass(gp, t, (0, 2), SPACING)
    box_pass(t, num, (1, 3), SPACING, accumulate=True)
    return num.view(nq, ns)


#: Squared norm stored for a support pixel kept out of the search (a view's unlabelled spots, see
#: views.SupportView): its inverse norm is ~1e-15, so its similarity to every query pixel is 0 on every search
#: path (the reference path zeroes it outright). Finite, so a `.okp` holding it passes the finite-value check.
EXCLUDED_SQ_NORM = 1e30

#: Cells a cropped support view keeps around the pixels it searches: a binned vector reads up to SPACING + 1
#: cells away (the pooled map's shifted samples), so inside this ring the crop computes it exactly.
CROP_RING = SPACING + 1


def crop_valid(box: Sequence[int], height: int, width: int, binning: bool = True) -> torch.Tensor:
    """(h, w) bool over a support crop box (y0, y1, x0, x1): the pixels searched, i.e. all but the ring of
    CROP_RING cells along the crop's inner sides (a side on the map border needs none: zero padding is the map's)."""
    y0, y1, x0, x1 = (int(v) for v in box)
    valid = torch.ones(y1 - y0, x1 - x0, dtype=torch.bool)
    if binning:
        r = CROP_RING
        if y0 > 0:
            valid[:r] = False
        if y1 < height:
            valid[max(0, y1 - y0 - r):] = False
        if x0 > 0:
            valid[:, :r] = False
        if x1 < width:
            valid[:, max(0, x1 - x0 - r):] = False
    return valid


def _box_of(boxes: torch.Tensor | None, v: int, height: int, width: int) -> tuple[int, int, int, int]:
    return (0, height, 0, width) if boxes is None else tuple(int(b) for b in boxes[v].tolist())


def _to_grid_index(i: torch.Tensor, box: tuple[int, int, int, int], width: int) -> torch.Tensor:
    """Flat indices inside a crop box -> flat indices in the full support grid."""
    y0, _, x0, x1 = box
    w = x1 - x0
    return (y0 + i // w) * width + (x0 + i % w)


def best_prototypes(zs: torch.Tensor, zq: torch.Tensor, binning: bool = True,
                    support_sq_norms: torch.Tensor | None = None, boxes: torch.Tensor | None = None,
                    query_coarse: tuple[torch.Tensor, tuple[int, int]] | None = None,
                    views: Sequence[int] | None = None, cells: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 6-7, fast path: for every query pixel, the index of its most similar support pixel and that cosine.

    zs is one support map (D, H, W) or a stack of views (V, D, H, W), searched together (index v*H*W + pixel);
    `boxes` (V, 4) rows (y0, y1, x0, x1) limit each view's search to that crop (less its inner ring, see
    `crop_valid`). Returns (best_index (Hq*Wq,) long, best_similarity (Hq*Wq,) float). `support_sq_norms` (the
    binned norms of the support, precomputed at learn time, (H, W) or (V, H, W)) saves recomputing them.
    `query_coarse` (coarse map (C, h, w), channels (lo, hi)): the query's channels lo:hi are a per-pixel positive
    multiple of that map resized bilinearly (Backbone.coarse_channels); the CPU search then takes their Gram at
    the coarse resolution (same result; ignored where the query does not fit that form). `views`: search only these
    views of the stack (ascending indices; the returned indices still address the whole stack). `cells` (Hq*Wq,)
    bool: search only these query pixels (the others get similarity -inf, index 0; the CPU path skips them).
    """
    if zs.dim() == 3:
        zs = zs[None]
        support_sq_norms = None if support_sq_norms is None else support_sq_norms.reshape(1, *zs.shape[-2:])
    if binning and zq.device.type == "cpu" and bpp_cpu.available():
        factor = None if query_coarse is None else _coarse_factor(zq, *query_coarse)
        return _best_prototypes_fused(zs, zq, support_sq_norms, boxes, factor, views, cells)
    idx, sim = _best_prototypes_torch(zs, zq, binning, support_sq_norms, boxes, views)
    if cells is None:
        return idx, sim
    cells = cells.to(sim.device).reshape(-1)
    return torch.where(cells, idx, 0), torch.where(cells, sim, -torch.inf)


def _best_prototypes_torch(zs: torch.Tensor, zq: torch.Tensor, binning: bool, support_sq_norms: torch.Tensor | None,
                           boxes: torch.Tensor | None, views: Sequence[int] | None) -> tuple[torch.Tensor, torch.Tensor]:
    """`best_prototypes` by torch ops (any device, with or without binning), every query pixel."""
    # The query side is shared by all views; its norm is a positive factor per query pixel, so the best view
    # does not depend on it and it is applied once at the end.
    zq_pooled = pool3(zq) if binning else None
    nq = binned_sq_norms(zq) if binning else (zq * zq).sum(0)

    def search(zv, q, b, sq, box):
        return _best_in_view(zv, q, b, sq, box, zq_pooled)

    idx, best = _over_views(search, zs, zq, binning, support_sq_norms, boxes, views)
    return idx, best * nq.reshape(-1).clamp_min(1e-24).rsqrt()


def _best_in_view(zs: torch.Tensor, zq: torch.Tensor, binning: bool, sq: torch.Tensor | None,
                  box: tuple[int, int, int, int], zq_pooled: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The fast search in one support view, restricted to a crop box: indices in the full support grid and the
    best binned dot product over the support norm (not yet divided by the query norm)."""
    D, H, W = zs.shape
    if sq is None:
        sq = binned_sq_norms(zs) if binning else (zs * zs).sum(0)
    y0, y1, x0, x1 = box
    full = box == (0, H, 0, W)
    zc = zs if full else zs[:, y0:y1, x0:x1].contiguous()
    if binning:
        pooled = None if full else pool3(zs)[:, y0:y1, x0:x1].contiguous()
        num = binned_numerator(zq, zc, zs_pooled=pooled, zq_pooled=zq_pooled)
    else:
        num = zq.reshape(D, -1).T @ zc.reshape(D, -1)
    inv = sq[y0:y1, x0:x1].reshape(-1).clamp_min(1e-24).rsqrt()
    if not full:
        inv = inv * crop_valid(box, H, W, binning).to(inv.device).reshape(-1)
    num *= inv[None]
    best, idx = num.max(dim=1)
    return (idx if full else _to_grid_index(idx, box, W)), best


def searched_rect(box: tuple[int, int, int, int], height: int, width: int) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) of the pixels a crop box searches (binning): the box less CROP_RING on its inner sides."""
    y0, y1, x0, x1 = box
    r = CROP_RING
    return (y0 + (r if y0 > 0 else 0), y1 - (r if y1 < height else 0),
            x0 + (r if x0 > 0 else 0), x1 - (r if x1 < width else 0))


#: Above this fraction of the query pixels read, the restricted CPU search (`cells`) takes every Gram row.
SUBSET_ROWS = 0.9
#: Gram columns searched per matmul in the fused CPU search: views are taken together up to this many cells
#: (one view larger than this alone), bounding the two (query pixels x columns) float32 buffers (~50 MB each);
#: one matmul for all 5 views of the bench was no faster than one per view (2.7 % slower, single thread).
FUSED_COLUMNS = 3072
#: The Gram's row length is padded to a multiple of this. MKL's (4096 x 64) @ (64 x N) on this Zen 3 ran at
#: 43-56 GFLOP/s for N = 1295, 1300, 2345, 2348 and at 80-115 for N = 1296, 1312, 2352, 2368.
GRAM_ALIGN = 16


def _support_blocks(zs: torch.Tensor, sq: torch.Tensor | None, boxes: torch.Tensor | None,
                    views: Sequence[int] | None = None) -> list[tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per searchable view: its searched pixels with their ring as a (D, RH*RW) block (zero outside the map), the
    layout row (see bpp_cpu.SearchLayout, offset 0), pooled-Gram mask, inverse norms and penalties (RH*RW,); kept
    between calls (`BlockCache`: a stream searches the same views of the same card frame after frame)."""
    V, _, H, W = zs.shape
    out = []
    for v in (range(V) if views is None else views):
        box = _box_of(boxes, int(v), H, W)
        b = _BLOCKS.get(zs, sq, int(v), box)
        if b is _MISSING:
            b = _BLOCKS.put(zs, sq, int(v), box, _support_block(zs, sq, int(v), box))
        if b is not None:
            out.append(b)
    return out


def _support_block(zs: torch.Tensor, sq: torch.Tensor | None, v: int, box: tuple[int, int, int, int]
                   ) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One view's entry of `_support_blocks` (None: its box is too small to search anything)."""
    zs = zs.detach()
    V, D, H, W = zs.shape
    r = bpp_cpu.RING
    vy0, vy1, vx0, vx1 = searched_rect(box, H, W)
    if vy1 <= vy0 or vx1 <= vx0:  # a box too small to search anything: no match from this view
        return None
    vh, vw = vy1 - vy0, vx1 - vx0
    rh, rw = vh + 2 * r, vw + 2 * r
    block = F.pad(zs[v, :, max(0, vy0 - r):vy1 + r, max(0, vx0 - r):vx1 + r],
                  (max(0, r - vx0), max(0, vx1 + r - W), max(0, r - vy0), max(0, vy1 + r - H)))
    rows = np.arange(vy0 - r, vy1 + r)
    cols = np.arange(vx0 - r, vx1 + r)
    inside = ((rows >= 0) & (rows < H))[:, None] & ((cols >= 0) & (cols < W))[None]
    inside[[0, -1]] = False
    inside[:, [0, -1]] = False
    mask = np.where(inside, np.float32(1.0 / 81.0), np.float32(0.0)).astype(np.float32)
    s = binned_sq_norms(zs[v]) if sq is None else sq[v]
    inv = np.zeros((rh, rw), np.float32)
    inv[:vh, :vw] = s[vy0:vy1, vx0:vx1].clamp_min(1e-24).rsqrt().cpu().numpy()
    pen = np.full((rh, rw), -np.inf, np.float32)
    pen[:vh, :vw] = 0.0
    row = np.array([0, rh, rw, vh, vw, v * H * W + vy0 * W + vx0], np.int64)
    return block.reshape(D, -1).contiguous(), row, mask.reshape(-1), inv.reshape(-1), pen.reshape(-1)


def _version(t: torch.Tensor | None) -> int:
    """t's in-place write counter (0 for None and for inference tensors, which do not keep one)."""
    if t is None:
        return 0
    try:
        return int(t._version)
    except RuntimeError:  # an inference tensor: written in place only inside inference mode
        return 0


_MISSING = object()


class BlockCache:
    """The last `size` support blocks built, keyed by the support stack (the object itself, held weakly, and its
    write counter), its norms, the view and its box: a cached block is the one `_support_block` would build."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[tuple, tuple] = OrderedDict()
        self._lock = threading.Lock()

    def _key(self, zs: torch.Tensor, sq: torch.Tensor | None, v: int, box: tuple) -> tuple:
        return (id(zs), _version(zs), id(sq), _version(sq), v, box, torch.is_inference_mode_enabled())

    def get(self, zs: torch.Tensor, sq: torch.Tensor | None, v: int, box: tuple):
        """The cached block, or _MISSING."""
        key = self._key(zs, sq, v, box)
        with self._lock:
            hit = self._items.get(key)
            if hit is None or hit[0]() is not zs or hit[1] is not sq:  # an id reused by a newer tensor
                return _MISSING
            self._items.move_to_end(key)
            return hit[2]

    def put(self, zs: torch.Tensor, sq: torch.Tensor | None, v: int, box: tuple, block):
        """Keep block (the oldest entry out beyond `size`); returns it."""
        if self.size <= 0:
            return block
        with self._lock:
            for k in [k for k, hit in self._items.items() if hit[0]() is None]:  # their stacks are gone
                del self._items[k]
            self._items[self._key(zs, sq, v, box)] = (weakref.ref(zs), sq, block)
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return block

    def clear(self) -> None:
        """Drop every entry."""
        with self._lock:
            self._items.clear()


#: Support blocks kept (about 1.2 MB each for the sim pick's views, 3.6 MB at most): every view of a 32-view card,
#: or the views frames keep selecting of an onboarding's card. Tuning seed 101, 3 prior views: building them took
#: 94 ms of a frame's 891 ms search (load 12).
BLOCK_CACHE_SIZE = 64
_BLOCKS = BlockCache(BLOCK_CACHE_SIZE)


def bilinear_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """torch's bilinear resize (align_corners=False) along one axis: each output index's two input indices and
    the weight of the second."""
    src = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
    i0 = np.minimum(src.astype(np.int64), n_in - 1)
    return i0, np.minimum(i0 + 1, n_in - 1), src - i0


#: Largest relative deviation, at any query pixel, of the query's coarse channels from their coarse form for the
#: CPU search to use it; beyond it the search takes the plain Gram.
COARSE_TOL = 1e-4


def _coarse_factor(zq: torch.Tensor, coarse: torch.Tensor, span: tuple[int, int]
                   ) -> tuple[int, int, torch.Tensor, np.ndarray, np.ndarray] | None:
    """(lo, hi, coarse map as (h*w, C), rows (Hq*Wq, 4), weights (Hq*Wq, 4)) with zq[lo:hi] at a query pixel
    equal to sum_k weights[k] * coarse[rows[k]], or None where zq's channels do not have that form."""
    lo, hi = (int(v) for v in span)
    c, hc, wc = coarse.shape
    D, hq, wq = zq.shape
    if c != hi - lo or not 0 <= lo < hi <= D or coarse.device != zq.device:
        return None
    zq, coarse = zq.detach(), coarse.detach().float().contiguous()
    y0, y1, ly = bilinear_taps(hc, hq)
    x0, x1, lx = bilinear_taps(wc, wq)
    scale, dev = bpp_cpu.coarse_fit(zq[lo:hi].numpy(), coarse.numpy(), (y0, y1, ly), (x0, x1, lx))
    if not dev.max(initial=0.0) <= COARSE_TOL:
        return None
    rows = np.stack(np.broadcast_arrays(y0[:, None] * wc + x0, y0[:, None] * wc + x1, y1[:, None] * wc + x0,
                                        y1[:, None] * wc + x1), -1).reshape(-1, 4)
    ly, lx = ly[:, None], lx[None]
    w = np.stack(np.broadcast_arrays((1 - ly) * (1 - lx), (1 - ly) * lx, ly * (1 - lx), ly * lx), -1).reshape(-1, 4)
    weights = (w * scale.reshape(-1, 1)).astype(np.float32)
    return lo, hi, coarse.reshape(c, -1).T, np.ascontiguousarray(rows), weights


def row_band(reach: np.ndarray, hq: int, wq: int) -> tuple[int, int]:
    """(y0, y1): the smallest band of whole query rows holding every pixel of `reach` ((hq*wq,) bool; (0, 0) if none)."""
    rows = np.flatnonzero(reach.reshape(hq, wq).any(axis=1))
    return (int(rows[0]), int(rows[-1]) + 1) if len(rows) else (0, 0)


def _best_prototypes_fused(zs: torch.Tensor, zq: torch.Tensor, sq: torch.Tensor | None, boxes: torch.Tensor | None,
                           factor: tuple | None = None, views: Sequence[int] | None = None,
                           cells: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """`best_prototypes` with binning on the CPU: one Gram matmul of the query with the searched pixels of all
    views and their ring (`_support_blocks`, side by side up to FUSED_COLUMNS), then compiled passes for the pooled
    Gram and the 17 shifted terms, the support norm and the argmax over views (anyokp.bpp_cpu). With `factor`
    (`_coarse_factor`) the coarse channels' Gram is taken at the coarse resolution and resized into the plain one.
    With `cells`, the Gram's rows are taken only for the query pixels the search of those reads (`bpp_cpu.query_reach`):
    as one slice of whole rows when those lie in a band (`row_band`, e.g. a letterboxed frame's image rows), else
    gathered."""
    stack = zs  # the caller's object: the key of its kept blocks (a detached view is a new object every call)
    zq, zs = zq.detach(), zs.detach()
    D, hq, wq = zq.shape
    nq = hq * wq
    q = zq.reshape(D, -1).T
    search_at = reach = None
    band = (0, hq)  # the query rows the Gram and the passes run on, as one contiguous slice of the map
    if cells is not None:
        search_at = np.ascontiguousarray(cells.reshape(-1).cpu().numpy(), np.bool_)
        reach = bpp_cpu.query_reach(search_at, hq, wq)
        band = row_band(reach, hq, wq)
        if (band[1] - band[0]) * wq <= reach.sum() / SUBSET_ROWS:  # a band of whole rows: a slice, no gather
            reach = None
        elif reach.mean() > SUBSET_ROWS:  # a few rows fewer cost more in the gather and scatter than they save
            reach, band = None, (0, hq)
        else:
            band = (0, hq)
            rows_at = torch.from_numpy(np.flatnonzero(reach))
            q = q[rows_at]
            if factor is not None:
                factor = (*factor[:4], np.where(reach[:, None], factor[4], np.float32(0.0)))
    best = np.full(nq, -np.inf, np.float32)
    arg = np.zeros(nq, np.int64)
    y0, y1 = band
    if band != (0, hq):  # the rows outside the band are never read: search the band as a map of its own
        lo_q, hi_q = y0 * wq, y1 * wq
        q = q[lo_q:hi_q]
        search_at = search_at[lo_q:hi_q]
        if factor is not None:
            factor = (*factor[:3], np.ascontiguousarray(factor[3][lo_q:hi_q]), np.ascontiguousarray(factor[4][lo_q:hi_q]))
    nb, hb = (y1 - y0) * wq, y1 - y0
    if not nb:  # no query cell to search
        return torch.from_numpy(arg), torch.from_numpy(best)
    best_b, arg_b = best[y0 * wq:y1 * wq], arg[y0 * wq:y1 * wq]  # views: the passes update best / arg in place
    bpp_cpu.set_threads(torch.get_num_threads())
    blocks = _support_blocks(stack, sq, boxes, views)
    ws = _workspace()
    while blocks:
        n, cols = 1, blocks[0][0].shape[1]
        while n < len(blocks) and cols + blocks[n][0].shape[1] <= FUSED_COLUMNS:
            cols += blocks[n][0].shape[1]
            n += 1
        chunk, blocks = blocks[:n], blocks[n:]
        rows = np.stack([b[1] for b in chunk])
        rows[:, 0] = np.cumsum([0] + [b[0].shape[1] for b in chunk[:-1]])
        layout = bpp_cpu.SearchLayout(rows, *(np.concatenate([b[k] for b in chunk]) for k in (2, 3, 4)),
                                      grid_width=zs.shape[-1])
        # zero columns up to a multiple of GRAM_ALIGN (never searched): MKL's matmul runs 2x slower otherwise
        pad = -cols % GRAM_ALIGN
        parts = [b[0] for b in chunk] + ([chunk[0][0].new_zeros(D, pad)] if pad else [])
        s = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
        cols += pad
        g, p = ws.get((nb, cols), zq.device, n=2)
        gq = g if reach is None else _workspace("rows").get((len(q), cols), zq.device, n=1)[0]
        if factor is None:
            torch.mm(q, s, out=gq)
        else:
            lo, hi, coarse, taps, weights = factor
            torch.mm(q[:, :lo], s[:lo], out=gq)
            if hi < D:
                gq.addmm_(q[:, hi:], s[hi:])
        if reach is not None:
            g.index_copy_(0, rows_at, gq)
        if factor is not None:
            cg, = _workspace("coarse").get((coarse.shape[0], cols), zq.device, n=1)
            torch.mm(coarse, s[lo:hi], out=cg)
            bpp_cpu.add_upsampled(g.numpy(), cg.numpy(), taps, weights)
        bpp_cpu.search(g.numpy(), p.numpy(), hb, wq, layout, best_b, arg_b, search_at)
    norms = torch.from_numpy(bpp_cpu.query_sq_norms(zq.numpy()))
    return torch.from_numpy(arg), torch.from_numpy(best) * norms.reshape(-1).clamp_min(1e-24).rsqrt()


def best_prototypes_reference(zs: torch.Tensor, zq: torch.Tensor, binning: bool = True,
                              boxes: torch.Tensor | None = None, support_sq_norms: torch.Tensor | None = None,
                              views: Sequence[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's way, kept as the reference: concatenate 17 D channels, normalise, one big matmul, argmax
    (per support view, over the same pixels the fast path searches). `support_sq_norms` is read only for the
    pixels kept out of the search (EXCLUDED_SQ_NORM): their similarity is 0, as on the fast path. `views`: as in
    `best_prototypes`."""
    if zs.dim() == 3:
        zs = zs[None]
        support_sq_norms = None if support_sq_norms is None else support_sq_norms.reshape(1, *zs.shape[-2:])
    return _over_views(_reference_in_view, zs, zq, binning, support_sq_norms, boxes, views)


def _reference_in_view(zs: torch.Tensor, zq: torch.Tensor, binning: bool, sq: torch.Tensor | None,
                       box: tuple[int, int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    D, H, W = zs.shape
    bs = bin_features(zs) if binning else zs
    bq = bin_features(zq) if binning else zq
    y0, y1, x0, x1 = box
    keep = torch.zeros(H, W, dtype=torch.bool)
    keep[y0:y1, x0:x1] = crop_valid(box, H, W, binning)
    cols = torch.nonzero(keep.reshape(-1)).flatten().to(zs.device)
    bs = F.normalize(bs.reshape(bs.shape[0], -1)[:, cols], dim=0)
    if sq is not None:
        bs = bs * (sq.reshape(-1)[cols] < EXCLUDED_SQ_NORM / 2).to(bs.dtype)[None]
    bq = F.normalize(bq.reshape(bq.shape[0], -1), dim=0)
    best, idx = (bs.T @ bq).max(dim=0)
    return cols[idx], best


def _over_views(search, zs: torch.Tensor, zq: torch.Tensor, binning: bool, sq: torch.Tensor | None,
                boxes: torch.Tensor | None = None, views: Sequence[int] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a one-view search on each support view (in its box; only `views` when given) and keep, per query pixel,
    the best view's match (indices v*H*W + pixel over the whole stack)."""
    H, W = zs.shape[-2:]
    n = H * W
    order = list(range(zs.shape[0])) if views is None else [int(v) for v in views]
    v0 = order[0]
    best_i, best_s = search(zs[v0], zq, binning, None if sq is None else sq[v0], _box_of(boxes, v0, H, W))
    best_i = best_i + v0 * n
    for v in order[1:]:
        i, s = search(zs[v], zq, binning, None if sq is None else sq[v], _box_of(boxes, v, H, W))
        better = s > best_s
        best_i = torch.where(better, i + v * n, best_i)
        best_s = torch.where(better, s, best_s)
    return best_i, best_s


def candidate_cells(cands: torch.Tensor, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(x, y) long: the grid cell nearest each candidate's refined position ((M, 4) rows k, x, y, score; cell centres
    at integer + 0.5, as candidate_keypoints gives them)."""
    c = (cands[:, 1:3] - 0.5).round().long().clamp(0, grid - 1)
    return c[:, 0], c[:, 1]


def candidate_keypoints(best_idx: torch.Tensor, best_sim: torch.Tensor, proto_identity: torch.Tensor,
                        n_kp: int, grid: int = 64, tau_kp: float = 0.0, nms_radius: int = 3) -> torch.Tensor:
    """BPP -> candidates: query pixels whose best prototype is a keypoint (or one of its 4 neighbours), NMS'd.

    proto_identity: (V*Hs*Ws,) long, the keypoint identity of each support pixel (of each view) or -1. Returns (M, 4) float rows
    (k, x, y, score) with x, y in grid cells (cell centres at integer + 0.5), refined to sub-cell by the
    score-weighted mean of the same-identity 3x3 neighbourhood.
    """
    ident = proto_identity[best_idx]  # (Nq,)
    valid = (ident >= 0) & (best_sim > tau_kp)
    onehot = (ident[None, :] == torch.arange(n_kp, device=ident.device)[:, None]) & valid[None]
    score = torch.where(onehot, best_sim[None, :], torch.full_like(best_sim[None, :], -float("inf")))
    score = score.view(n_kp, 1, grid, grid)
    k = 2 * nms_radius + 1
    peak = (score == F.max_pool2d(score, k, stride=1, padding=nms_radius)) & onehot.view(n_kp, 1, grid, grid)
    w = torch.where(onehot.view(n_kp, 1, grid, grid), score.clamp_min(0.0), torch.zeros_like(score))
    ys, xs = torch.meshgrid(torch.arange(grid, device=w.device, dtype=w.dtype),
                            torch.arange(grid, device=w.device, dtype=w.dtype), indexing="ij")
    box = torch.ones(1, 1, 3, 3, device=w.device, dtype=w.dtype)
    sw = F.conv2d(w, box, padding=1)
    sx = F.conv2d(w * xs, box, padding=1)
    sy = F.conv2d(w * ys, box, padding=1)
    kk, _, py, px = torch.nonzero(peak, as_tuple=True)
    denom = sw[kk, 0, py, px]
    ok = denom > 0
    rx = torch.where(ok, sx[kk, 0, py, px] / denom.clamp_min(1e-12), px.to(w.dtype))
    ry = torch.where(ok, sy[kk, 0, py, px] / denom.clamp_min(1e-12), py.to(w.dtype))
    s = score[kk, 0, py, px]
    return torch.stack([kk.to(w.dtype), rx + 0.5, ry + 0.5, s], dim=1)
