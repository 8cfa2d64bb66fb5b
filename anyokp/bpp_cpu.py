"""The binned best-prototype search's element-wise part as compiled CPU passes (numba).

After one Gram matmul of the query map with every searched support view's pixels and their 4-cell ring (all
views side by side, `SearchLayout`), the binned cosine of a (query, support) pair is a sum of 17 shifted Gram
entries (9 of the plain Gram, 8 of the pooled one at spacing 3) over the support's binned norm. Each view's block
is stored row-major with its ring, so a shift of query and support together is a constant offset into the query
pixel's Gram row: every pass below is a long contiguous loop over a block, summed in place, and the argmax over
all views is kept per query pixel.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass

import numpy as np

try:
    import numba
except ImportError:  # the torch path in anyokp.matching does the same work
    numba = None

if numba is not None and "NUMBA_THREADING_LAYER" not in os.environ:
    # numba's own pool whose idle threads sleep: an OpenMP pool's spinning threads take a core from torch's pool
    # (and from other processes) between kernels; on 2 busy cores that made every pass 1.5-5x slower
    numba.config.THREADING_LAYER = "workqueue"

_LOCK = threading.Lock()  # the workqueue layer runs one parallel kernel at a time
#: The ring of support cells kept around the searched pixels: the pooled samples read 3 cells away, each a 3x3 mean.
RING = 4


def available() -> bool:
    """True when numba is importable (the fused kernel can run)."""
    return numba is not None


@dataclass(frozen=True)
class SearchLayout:
    """Where each support view's searched pixels (and their ring) sit in the Gram's columns.

    views: (V, 6) int64 rows (column offset, block rows RH, block columns RW, searched rows vh, searched columns vw,
    flat index of the block's first searched pixel in the stacked support grid); the extended index j = sy * RW + sx
    of a searched pixel (sy, sx) addresses its block. pool_mask (R,): 1/81 where the pooled Gram's support cell lies
    in the map, 0 outside it and on the block's outer border. inv (R,): the searched pixels' inverse binned norms
    at their extended index, 0 elsewhere; pen (R,): 0 there, -inf elsewhere (the extended index's ring columns).
    grid_width: the support map's width, to turn (sy, sx) into a grid index.
    """

    views: np.ndarray
    pool_mask: np.ndarray
    inv: np.ndarray
    pen: np.ndarray
    grid_width: int

    @property
    def columns(self) -> int:
        """R, the Gram's column count."""
        return int(self.pool_mask.shape[0])


if numba is not None:
    @numba.njit(inline="always", boundscheck=False)
    def _row(m, y, x, hq, wq, lo, n, zeros):  # pragma: no cover - compiled
        """m[query pixel (y, x), lo:lo+n], or zeros where (y, x) lies outside the query map."""
        if y < 0 or y >= hq or x < 0 or x >= wq:
            return zeros[:n]
        return m[y * wq + x, lo:lo + n]

    @numba.njit(inline="always", fastmath={"nnan"}, boundscheck=False)
    def _max(a, n):  # pragma: no cover - compiled
        """max(a[:n]); a holds no NaN (but -inf), so the no-NaN flag lets the compiler vectorise the reduction (a
        plain compare-and-keep loop cannot be, and took half of the search)."""
        m = -np.inf
        for j in range(n):
            m = max(m, a[j])
        return m

    @numba.njit(inline="always", boundscheck=False)
    def _column_sum(g, qy, qx, hq, wq, n, zeros, out):  # pragma: no cover - compiled
        """out = g's rows of query pixels (qy - 1, qx), (qy, qx), (qy + 1, qx) summed (zero outside the map)."""
        a = _row(g, qy - 1, qx, hq, wq, 0, n, zeros)
        b = _row(g, qy, qx, hq, wq, 0, n, zeros)
        c = _row(g, qy + 1, qx, hq, wq, 0, n, zeros)
        for j in range(n):
            out[j] = a[j] + b[j] + c[j]

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _pooled(g, hq, wq, views, mask, p, pix):  # pragma: no cover - compiled
        """p = the pooled Gram: g box-filtered 3x3 over the query pixels (zero padded), then 3x3 over the support
        cells of each block, times mask (1/81 inside the map); only at the query pixels q with pix[q] (the other
        rows of p are left as they were)."""
        n_col = g.shape[1]
        zeros = np.zeros(n_col, np.float32)
        for qy in numba.prange(hq):
            if not pix[qy * wq:(qy + 1) * wq].any():
                continue
            acc = np.empty(n_col, np.float32)
            t = np.empty(n_col, np.float32)
            # the 3x3 query box as a 3-row sum per query column, kept for the next two pixels (slot x % 3):
            # 3 + 3 rows read per pixel instead of 9
            sums = np.zeros((3, n_col), np.float32)
            _column_sum(g, qy, 0, hq, wq, n_col, zeros, sums[0])
            for qx in range(wq):
                ahead = sums[(qx + 1) % 3]
                if qx + 1 < wq:
                    _column_sum(g, qy, qx + 1, hq, wq, n_col, zeros, ahead)
                else:
                    ahead[:] = 0.0
                if not pix[qy * wq + qx]:
                    continue
                behind, here = sums[(qx + 2) % 3], sums[qx % 3]
                for j in range(n_col):
                    acc[j] = behind[j] + here[j] + ahead[j]
                for v in range(views.shape[0]):
                    off, rh, rw = views[v, 0], views[v, 1], views[v, 2]
                    n = rh * rw
                    a_v = acc[off:off + n]
                    t_v = t[off:off + n]
                    m_v = mask[off:off + n]
                    dst = p[qy * wq + qx, off:off + n]
                    t_v[0] = 0.0
                    t_v[n - 1] = 0.0
                    left, mid, right = a_v[:n - 2], a_v[1:n - 1], a_v[2:]
                    t_in = t_v[1:n - 1]
                    for j in range(n - 2):
                        t_in[j] = left[j] + mid[j] + right[j]
                    up, cen, down = t_v[:n - 2 * rw], t_v[rw:n - rw], t_v[2 * rw:]
                    m_in, d_in = m_v[rw:n - rw], dst[rw:n - rw]
                    for j in range(n - 2 * rw):
                        d_in[j] = (up[j] + cen[j] + down[j]) * m_in[j]
                    for j in range(rw):
                        dst[j] = 0.0
                        dst[n - rw + j] = 0.0

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _search(g, p, hq, wq, views, inv, pen, grid_w, best, arg, cells):  # pragma: no cover - compiled
        """Per query pixel q with cells[q], the 17 shifted terms summed over each block's extended index, times the
        support's inverse norm; best / arg keep the first maximum over the blocks in order (strictly greater
        replaces)."""
        n_v = views.shape[0]
        longest = 1
        for v in range(n_v):
            longest = max(longest, (views[v, 3] - 1) * views[v, 2] + views[v, 4])
        zeros = np.zeros(longest, np.float32)
        r1, r3 = RING - 1, RING - 3
        for qy in numba.prange(hq):
            acc = np.empty(longest, np.float32)
            for qx in range(wq):
                q = qy * wq + qx
                if not cells[q]:
                    continue
                b = best[q]
                bi = arg[q]
                for v in range(n_v):
                    off, rw, vh, vw, base = views[v, 0], views[v, 2], views[v, 3], views[v, 4], views[v, 5]
                    n = (vh - 1) * rw + vw
                    # centre and 8 adjacent: the plain Gram, query and support shifted together (row-major, as
                    # the 17 D concatenation orders them), then the 8 spaced by 3 of the pooled Gram
                    t0 = _row(g, qy - 1, qx - 1, hq, wq, off + r1 * rw + r1, n, zeros)
                    t1 = _row(g, qy - 1, qx, hq, wq, off + r1 * rw + r1 + 1, n, zeros)
                    t2 = _row(g, qy - 1, qx + 1, hq, wq, off + r1 * rw + r1 + 2, n, zeros)
                    t3 = _row(g, qy, qx - 1, hq, wq, off + (r1 + 1) * rw + r1, n, zeros)
                    t4 = _row(g, qy, qx, hq, wq, off + (r1 + 1) * rw + r1 + 1, n, zeros)
                    t5 = _row(g, qy, qx + 1, hq, wq, off + (r1 + 1) * rw + r1 + 2, n, zeros)
                    t6 = _row(g, qy + 1, qx - 1, hq, wq, off + (r1 + 2) * rw + r1, n, zeros)
                    t7 = _row(g, qy + 1, qx, hq, wq, off + (r1 + 2) * rw + r1 + 1, n, zeros)
                    t8 = _row(g, qy + 1, qx + 1, hq, wq, off + (r1 + 2) * rw + r1 + 2, n, zeros)
                    u0 = _row(p, qy - 3, qx - 3, hq, wq, off + r3 * rw + r3, n, zeros)
                    u1 = _row(p, qy - 3, qx, hq, wq, off + r3 * rw + r3 + 3, n, zeros)
                    u2 = _row(p, qy - 3, qx + 3, hq, wq, off + r3 * rw + r3 + 6, n, zeros)
                    u3 = _row(p, qy, qx - 3, hq, wq, off + (r3 + 3) * rw + r3, n, zeros)
                    u5 = _row(p, qy, qx + 3, hq, wq, off + (r3 + 3) * rw + r3 + 6, n, zeros)
                    u6 = _row(p, qy + 3, qx - 3, hq, wq, off + (r3 + 6) * rw + r3, n, zeros)
                    u7 = _row(p, qy + 3, qx, hq, wq, off + (r3 + 6) * rw + r3 + 3, n, zeros)
                    u8 = _row(p, qy + 3, qx + 3, hq, wq, off + (r3 + 6) * rw + r3 + 6, n, zeros)
                    for j in range(n):  # in three passes: few enough streams for the compiler to vectorise each
                        acc[j] = t0[j] + t1[j] + t2[j] + t3[j] + t4[j] + t5[j]
                    for j in range(n):
                        acc[j] = acc[j] + t6[j] + t7[j] + t8[j] + u0[j] + u1[j] + u2[j]
                    inv_v, pen_v = inv[off:off + n], pen[off:off + n]
                    for j in range(n):  # the last five terms, the support norm and the ring's penalty
                        acc[j] = (acc[j] + u3[j] + u5[j] + u6[j] + u7[j] + u8[j]) * inv_v[j] + pen_v[j]
                    # a vectorised max first; the scan for its first index only when it beats the best so far
                    m = _max(acc, n)
                    if m > b:
                        for j in range(n):
                            if acc[j] == m:
                                b = m
                                bi = base + (j // rw) * grid_w + j % rw
                                break
                best[q] = b
                arg[q] = bi

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _add_upsampled(g, c, rows, weights):  # pragma: no cover - compiled
        """g[q] += sum over k < 4 of weights[q, k] * c[rows[q, k]]."""
        n = g.shape[1]
        for q in numba.prange(g.shape[0]):
            w0, w1, w2, w3 = weights[q, 0], weights[q, 1], weights[q, 2], weights[q, 3]
            if w0 == 0.0 and w1 == 0.0 and w2 == 0.0 and w3 == 0.0:
                continue
            a, b, d, e = c[rows[q, 0]], c[rows[q, 1]], c[rows[q, 2]], c[rows[q, 3]]
            dst = g[q]
            for j in range(n):
                dst[j] += w0 * a[j] + w1 * b[j] + w2 * d[j] + w3 * e[j]

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _coarse_fit(part, coarse, y0, y1, ly, x0, x1, lx, scale, dev):  # pragma: no cover - compiled
        """Per pixel of part (C, H, W): u = the bilinear resize of coarse (C, h, w) there; scale = |part| / |u|
        and dev = |part - scale * u| / |part| (0 where part is 0), in float64."""
        c_n, h, w = part.shape
        for qy in numba.prange(h):
            uu = np.zeros(w)
            pp = np.zeros(w)
            pu = np.zeros(w)
            a, b, fy = y0[qy], y1[qy], ly[qy]
            for ch in range(c_n):
                for qx in range(w):
                    fx = lx[qx]
                    top = (1.0 - fx) * coarse[ch, a, x0[qx]] + fx * coarse[ch, a, x1[qx]]
                    bot = (1.0 - fx) * coarse[ch, b, x0[qx]] + fx * coarse[ch, b, x1[qx]]
                    u = (1.0 - fy) * top + fy * bot
                    v = np.float64(part[ch, qy, qx])
                    uu[qx] += u * u
                    pp[qx] += v * v
                    pu[qx] += u * v
            for qx in range(w):
                s = np.sqrt(pp[qx] / uu[qx]) if uu[qx] > 0 else 0.0
                scale[qy, qx] = s
                d2 = pp[qx] - 2.0 * s * pu[qx] + s * s * uu[qx]
                dev[qy, qx] = np.sqrt(max(d2, 0.0) / pp[qx]) if pp[qx] > 0 else 0.0

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _query_norms(z, out):  # pragma: no cover - compiled
        """out = squared norm of every pixel's binned vector of a (D, H, W) map (zero outside, `pool3` pooling)."""
        d_n, h, w = z.shape
        na = np.zeros((h, w), np.float32)
        npl = np.zeros((h, w), np.float32)
        zero = np.zeros(w, np.float32)
        for y in numba.prange(h):
            col = np.zeros(w + 2, np.float32)  # the 3-row sum, zero padded left and right
            inner = col[1:w + 1]
            left, mid, right = col[:w], col[1:w + 1], col[2:]
            acc_a, acc_p = na[y], npl[y]
            for d in range(d_n):
                up = z[d, y - 1] if y > 0 else zero
                cen = z[d, y]
                down = z[d, y + 1] if y + 1 < h else zero
                for x in range(w):
                    acc_a[x] += cen[x] * cen[x]
                    inner[x] = up[x] + cen[x] + down[x]
                for x in range(w):
                    m = (left[x] + mid[x] + right[x]) / np.float32(9.0)
                    acc_p[x] += m * m
        for y in numba.prange(h):
            for x in range(w):
                s = na[y, x]
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        if dy == 0 and dx == 0:
                            continue
                        yy, xx = y + dy, x + dx
                        if 0 <= yy < h and 0 <= xx < w:
                            s += na[yy, xx]
                        yy, xx = y + 3 * dy, x + 3 * dx
                        if 0 <= yy < h and 0 <= xx < w:
                            s += npl[yy, xx]
                out[y, x] = s


def search(g: np.ndarray, p: np.ndarray, hq: int, wq: int, layout: SearchLayout, best: np.ndarray,
           arg: np.ndarray, cells: np.ndarray | None = None) -> None:
    """Update best / arg ((hq*wq,) float32 / int64, in place) with the blocks of `layout`.

    g: (hq*wq, R) plain Gram of the query pixels with the blocks' cells; p: a (hq*wq, R) float32 buffer, filled
    with the pooled Gram. best holds the binned dot product over the support norm (not yet over the query norm);
    arg the grid index of the support pixel; a query pixel keeps its entry unless a block beats it strictly.
    cells (hq*wq,) bool: search only these query pixels (None: all); g must then hold the rows of the pixels
    within QUERY_REACH of them (`query_reach`), the others are never read.
    """
    if cells is None:
        cells = np.ones(hq * wq, np.bool_)
    pix = _dilate(cells.reshape(hq, wq), 3).reshape(-1)  # the pooled Gram's rows the 8 spaced terms read
    with _LOCK:
        _pooled(g, hq, wq, layout.views, layout.pool_mask, p, pix)
        _search(g, p, hq, wq, layout.views, layout.inv, layout.pen, layout.grid_width, best, arg, cells)


#: How far from a searched query pixel the search reads the plain Gram: the pooled terms 3 cells away, each a
#: 3x3 box of it.
QUERY_REACH = 4


def _dilate(m: np.ndarray, r: int) -> np.ndarray:
    """m (H, W) bool grown by r cells (Chebyshev), by shifted ORs."""
    out = m.copy()
    for _ in range(r):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= grown[:, :-1].copy()
        grown[:, :-1] |= grown[:, 1:].copy()
        out = grown
    return out


def query_reach(cells: np.ndarray, hq: int, wq: int) -> np.ndarray:
    """(hq*wq,) bool: the query pixels whose plain-Gram rows the search of `cells` reads."""
    return _dilate(cells.reshape(hq, wq), QUERY_REACH).reshape(-1)


def add_upsampled(g: np.ndarray, c: np.ndarray, rows: np.ndarray, weights: np.ndarray) -> None:
    """g (nq, R) += each query pixel's mix of 4 rows of c (nc, R): rows (nq, 4) int64, weights (nq, 4) float32
    (a bilinear resize along the query axes, times a per-pixel scale)."""
    with _LOCK:
        _add_upsampled(g, c, rows, weights)


def coarse_fit(part: np.ndarray, coarse: np.ndarray, taps_y: tuple, taps_x: tuple) -> tuple[np.ndarray, np.ndarray]:
    """How well part (C, H, W) is a per-pixel multiple of coarse (C, h, w) resized bilinearly (taps from
    anyokp.matching.bilinear_taps): (scale (H, W), relative deviation (H, W)), both float64."""
    scale = np.empty(part.shape[1:])
    dev = np.empty(part.shape[1:])
    with _LOCK:
        _coarse_fit(np.ascontiguousarray(part, np.float32), np.ascontiguousarray(coarse, np.float32),
                    *taps_y, *taps_x, scale, dev)
    return scale, dev


def query_sq_norms(z: np.ndarray) -> np.ndarray:
    """Squared norm of every pixel's binned vector of a (D, H, W) float32 map, (H, W) (as enhance.binned_sq_norms)."""
    out = np.empty(z.shape[1:], np.float32)
    with _LOCK:
        _query_norms(np.ascontiguousarray(z, np.float32), out)
    return out


def set_threads(n: int) -> None:
    """Use n threads for the kernel (numba's pool is sized once, at first use; n is capped by it)."""
    if numba is not None:
        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
