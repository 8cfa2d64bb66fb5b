"""Similarity of binned features (eq. 6), best-prototype search (eq. 7) and NMS -> candidate keypoints (III-C).

The fast path never builds the 17 D-channel binned maps: the binned cosine is a sum of 17 shifted terms of
two D-channel Gram matrices, computed as 3-tap passes along the joint (support, query) shift.
"""
from __future__ import annotations

import threading

import torch
import torch.nn.functional as F

from .enhance import SPACING, bin_features, binned_sq_norms, pool3


class Workspace:
    """Reused 64 MB buffers for the (query, support) Gram passes: fresh allocations page-fault and cost more than the adds."""

    def __init__(self) -> None:
        self._bufs: dict[tuple, list[torch.Tensor]] = {}

    def get(self, shape: tuple[int, ...], device: torch.device, n: int = 4) -> list[torch.Tensor]:
        """n float32 tensors of `shape` on `device`, the same ones on every call."""
        key = (tuple(shape), str(device))
        if key not in self._bufs:
            self._bufs.clear()
            self._bufs[key] = [torch.empty(shape, device=device, dtype=torch.float32) for _ in range(n)]
        return self._bufs[key]


_LOCAL = threading.local()


def _workspace() -> Workspace:
    """This thread's workspace: detections running in parallel threads never share buffers."""
    if not hasattr(_LOCAL, "ws"):
        _LOCAL.ws = Workspace()
    return _LOCAL.ws


def _slices(axes: tuple[int, ...], n: int, step: int) -> tuple[tuple, tuple]:
    lo = [slice(None)] * 4
    hi = [slice(None)] * 4
    for ax in axes:
        lo[ax], hi[ax] = slice(0, n - step), slice(step, n)
    return tuple(lo), tuple(hi)


def box_pass(src: torch.Tensor, dst: torch.Tensor, axes: tuple[int, ...], step: int = 1, accumulate: bool = False) -> torch.Tensor:
    """dst (+)= sum over t in {-step, 0, step} of src shifted by t along all `axes` together, zero outside.

    axes (0, 2) or (1, 3) is a joint shift of query and support (binning); a single axis is a plain box filter.
    Without `accumulate`, the copy is fused into the first shifted add (one pass less over memory).
    """
    lo, hi = _slices(axes, src.shape[axes[0]], step)
    if accumulate:
        dst += src
        dst[hi] += src[lo]
    else:
        torch.add(src[hi], src[lo], out=dst[hi])
        n = src.shape[axes[0]]
        for ax in axes:  # the slabs the shifted add did not write: their sources are outside, plain copy
            edge = [slice(None)] * 4
            edge[ax] = slice(0, step)
            dst[tuple(edge)] = src[tuple(edge)]
    dst[lo] += src[hi]
    return dst


def binned_numerator(zq: torch.Tensor, zs: torch.Tensor, pooled_by_matmul: bool | None = None,
                     workspace: Workspace | None = None) -> torch.Tensor:
    """Dot products of the binned vectors of every query pixel with every support pixel, (Hq*Wq, Hs*Ws).

    zq, zs: (D, H, W) enhanced maps Z_A. The pooled Gram comes from a second D-matmul on the pooled maps
    (cheaper for small D) or from four box passes on the plain Gram (cheaper for large D); None picks by D.
    The result lives in a reused workspace buffer: copy it to keep it past the next call.
    """
    D, H, W = zq.shape
    shape = (H, W, H, W)
    g, gp, t, num = (workspace or _workspace()).get(shape, zq.device)
    torch.mm(zq.reshape(D, -1).T, zs.reshape(D, -1), out=g.view(H * W, H * W))
    if pooled_by_matmul is None:
        pooled_by_matmul = D <= 384
    if pooled_by_matmul:
        torch.mm(pool3(zq).reshape(D, -1).T, pool3(zs).reshape(D, -1), out=gp.view(H * W, H * W))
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
    return num.view(H * W, H * W)


def best_prototypes(zs: torch.Tensor, zq: torch.Tensor, binning: bool = True,
                    support_sq_norms: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 6-7, fast path: for every query pixel, the index of its most similar support pixel and that cosine.

    zs is one support map (D, H, W) or a stack of views (V, D, H, W), searched together (index v*H*W + pixel).
    Returns (best_index (Hq*Wq,) long, best_similarity (Hq*Wq,) float). `support_sq_norms` (the binned norms
    of the support, precomputed at learn time, (H, W) or (V, H, W)) saves recomputing them.
    """
    if zs.dim() == 4:
        return _over_views(best_prototypes, zs, zq, binning, support_sq_norms)
    D, H, W = zs.shape
    if binning:
        num = binned_numerator(zq, zs)
        ns = support_sq_norms if support_sq_norms is not None else binned_sq_norms(zs)
        nq = binned_sq_norms(zq)
    else:
        num = zq.reshape(D, -1).T @ zs.reshape(D, -1)
        ns = support_sq_norms if support_sq_norms is not None else (zs * zs).sum(0)
        nq = (zq * zq).sum(0)
    num *= ns.reshape(1, -1).clamp_min(1e-24).rsqrt()
    best, idx = num.max(dim=1)
    return idx, best * nq.reshape(-1).clamp_min(1e-24).rsqrt()


def best_prototypes_reference(zs: torch.Tensor, zq: torch.Tensor, binning: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's way, kept as the reference: concatenate 17 D channels, normalise, one big matmul, argmax."""
    if zs.dim() == 4:
        return _over_views(lambda s, q, b, _: best_prototypes_reference(s, q, b), zs, zq, binning, None)
    bs = bin_features(zs) if binning else zs
    bq = bin_features(zq) if binning else zq
    bs = F.normalize(bs.reshape(bs.shape[0], -1), dim=0)
    bq = F.normalize(bq.reshape(bq.shape[0], -1), dim=0)
    best, idx = (bs.T @ bq).max(dim=0)
    return idx, best


def _over_views(search, zs: torch.Tensor, zq: torch.Tensor, binning: bool, sq: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a one-view search on each support view and keep, per query pixel, the best view's match."""
    n = zs.shape[-2] * zs.shape[-1]
    best_i, best_s = search(zs[0], zq, binning, None if sq is None else sq[0])
    for v in range(1, zs.shape[0]):
        i, s = search(zs[v], zq, binning, None if sq is None else sq[v])
        better = s > best_s
        best_i = torch.where(better, i + v * n, best_i)
        best_s = torch.where(better, s, best_s)
    return best_i, best_s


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
