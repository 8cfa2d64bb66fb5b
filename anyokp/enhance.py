"""Training-free feature enhancement (paper III-A): objectness attention (eq. 4-5) and neighbourhood binning."""
from __future__ import annotations

import torch
import torch.nn.functional as F

#: The 8 adjacent offsets (dy, dx) around a pixel, row-major, centre excluded.
ADJACENT: tuple[tuple[int, int], ...] = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))
#: Spacing of the 8 outer samples taken from the pooled map.
SPACING = 3


def objectness_map(z: torch.Tensor) -> torch.Tensor:
    """Eq. 4 with min-max normalisation to [-1, 1]: mean absolute activation per pixel of a (D, H, W) map."""
    o = z.abs().mean(dim=0)
    lo, hi = o.min(), o.max()
    return (o - lo) / (hi - lo).clamp_min(1e-12) * 2.0 - 1.0


def objectness_attention(z: torch.Tensor, alpha: float = 5.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 5: scale each pixel's features by sigmoid(alpha * O); returns (Z_A, O)."""
    o = objectness_map(z)
    return z * torch.sigmoid(alpha * o)[None], o


def pool3(z: torch.Tensor) -> torch.Tensor:
    """3x3 average pooling, stride 1, zero padding counted (the paper's Z_POOL) of a (D, H, W) map."""
    return F.avg_pool2d(z[None], 3, stride=1, padding=1, count_include_pad=True)[0]


def shift(z: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """out[:, y, x] = z[:, y + dy, x + dx], zero where that falls outside the map."""
    D, H, W = z.shape
    out = torch.zeros_like(z)
    ys, yd = slice(max(dy, 0), H + min(dy, 0)), slice(max(-dy, 0), H + min(-dy, 0))
    xs, xd = slice(max(dx, 0), W + min(dx, 0)), slice(max(-dx, 0), W + min(-dx, 0))
    out[:, yd, xd] = z[:, ys, xs]
    return out


def binned_parts(z_a: torch.Tensor) -> list[torch.Tensor]:
    """The 17 (D, H, W) pieces of the binned map Z_B: centre, 8 adjacent of Z_A, 8 spaced-by-3 of Z_POOL."""
    zp = pool3(z_a)
    return [z_a] + [shift(z_a, dy, dx) for dy, dx in ADJACENT] + [shift(zp, SPACING * dy, SPACING * dx) for dy, dx in ADJACENT]


def bin_features(z_a: torch.Tensor) -> torch.Tensor:
    """Neighbourhood binning, the straightforward way: the (17 D, H, W) concatenation (reference path only)."""
    return torch.cat(binned_parts(z_a), dim=0)


def binned_sq_norms(z_a: torch.Tensor) -> torch.Tensor:
    """Squared L2 norm per pixel of the binned vector, from shifted squared norms: (H, W), no 17 D tensor."""
    n_a = (z_a * z_a).sum(0)[None]
    zp = pool3(z_a)
    n_p = (zp * zp).sum(0)[None]
    total = n_a[0].clone()
    for dy, dx in ADJACENT:
        total += shift(n_a, dy, dx)[0] + shift(n_p, SPACING * dy, SPACING * dx)[0]
    return total
