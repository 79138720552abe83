"""Where the words point: text-conditioned maps over the frame for the target object and the
destination, and their loss against simulator-labelled positions. The grounding locator
(``tmsp.locator``) is built on them."""

from __future__ import annotations

import torch
from torch import nn

GROUNDING_MAPS = 2  # 0: the target object, 1: the destination
FINE_GRID = 16  # side of the fine map, on which the grounding maps live
# Widths of the frozen features (tmsp.encoders): token text features, fine and mid image levels.
TEXT_DIM, FINE_DIM, MID_DIM = 384, 40, 112


class GroundingMaps(nn.Module):
    """Where the words point: (B, 2, G, G) logits over the fine grid, for the target object (0) and
    the destination (1).

    Each map's query attends over the instruction's tokens (so "the red cube on the blue pad" can
    give the object's words to one query and the pad's to the other; a mean loses which is which)
    and, with the sentence mean, becomes a ``grounding_dim`` vector; the cells are the fine, the
    upsampled mid and the pooled colour maps, with a learned position, projected to the same width.
    A cell's logit is its dot product with the query. Supervised by ``grounding_loss``.
    """

    def __init__(self, grounding_dim: int, text_dim: int = TEXT_DIM, fine_dim: int = FINE_DIM, mid_dim: int = MID_DIM):
        super().__init__()
        d, g = grounding_dim, FINE_GRID
        self.word_key = nn.Linear(text_dim, d)
        self.word_query = nn.Parameter(torch.randn(1, GROUNDING_MAPS, d) * 0.02)
        self.query = nn.Sequential(nn.Linear(2 * text_dim, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        width = fine_dim + mid_dim + 3
        self.cells = nn.Sequential(nn.Conv2d(width, 2 * d, 1), nn.GELU(), nn.Conv2d(2 * d, d, 3, padding=1))
        self.pos = nn.Parameter(torch.randn(1, d, g, g) * 0.02)
        self.norm = nn.GroupNorm(1, d)  # colour averages and network features live on other scales

    def forward(self, fine: torch.Tensor, mid: torch.Tensor, rgb: torch.Tensor, text: torch.Tensor,
                text_mask: torch.Tensor) -> torch.Tensor:
        """fine (B, 40, 16, 16), mid (B, 112, 8, 8), rgb (B, 3, 32, 32), text (B, L, 384), text_mask
        (B, L) True at real tokens -> logits (B, 2, 16, 16)."""
        g = fine.shape[-1]
        mid = nn.functional.interpolate(mid, size=(g, g), mode="bilinear", align_corners=False)
        rgb = nn.functional.adaptive_avg_pool2d(rgb, g)
        cells = self.norm(self.cells(torch.cat([fine, mid, rgb], dim=1))) + self.pos  # (B, d, G, G)
        scores = torch.einsum("bld,bkd->bkl", self.word_key(text), self.word_query.expand(len(text), -1, -1))
        scores = scores.masked_fill(~text_mask[:, None], float("-inf"))
        words = torch.softmax(scores, dim=-1) @ text  # (B, 2, 384)
        sentence = sentence_mean(text, text_mask)[:, None].expand_as(words)
        query = self.query(torch.cat([words, sentence], dim=-1))  # (B, 2, d)
        return torch.einsum("bkd,bdhw->bkhw", query, cells) / cells.shape[1] ** 0.5


def grounding_loss(logits: torch.Tensor, uv: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Cross-entropy of each map's spatial softmax against its label spread over the four cells
    whose centres surround it (``label_distribution``).

    logits (B, K, H, W); uv (B, K, 2) label positions, u and v in [0, 1) of the frame; labels that are
    NaN (no destination) or outside the frame are skipped. ``reduction`` "mean" over the labels used
    (0 when there are none, still part of the graph) or "sum".
    """
    b, k, h, w = logits.shape
    valid = usable_labels(uv)
    target = label_distribution(uv.nan_to_num(0.0), h, w)  # (B, K, H * W)
    ce = -(target * torch.log_softmax(logits.flatten(2), dim=-1)).sum(-1)  # (B, K)
    total = (ce * valid).sum()
    if reduction == "sum":
        return total
    return total / valid.sum().clamp_min(1)


def label_distribution(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, K, H * W) bilinear weights of positions uv (B, K, 2) on the lattice of cell centres.

    A one-cell label can place a position only at a cell's centre, up to 4 px off in a 128-px frame
    (8-px cells); a map that learns these weights places it exactly by its mean over the cells
    around its peak (``tmsp.locator.map_positions``), which PickCube-v1's 3-px goal tolerance needs.
    """

    def corners(t: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        g = (t * n - 0.5).clamp(0, n - 1)  # in cell-centre units; the outer half cells go to the edge
        low = g.floor().clamp(max=max(n - 2, 0))
        return low.long(), g - low

    (x0, fx), (y0, fy) = corners(uv[..., 0], w), corners(uv[..., 1], h)
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    target = torch.zeros(*uv.shape[:-1], h * w, dtype=uv.dtype, device=uv.device)
    for row, col, weight in ((y0, x0, (1 - fy) * (1 - fx)), (y0, x1, (1 - fy) * fx),
                             (y1, x0, fy * (1 - fx)), (y1, x1, fy * fx)):
        target.scatter_add_(-1, (row * w + col)[..., None], weight[..., None])
    return target


def grounding_label_count(uv: torch.Tensor) -> int:
    """How many labels of ``uv`` (B, K, 2) ``grounding_loss`` uses."""
    return int(usable_labels(uv).sum())


def usable_labels(uv: torch.Tensor) -> torch.Tensor:
    """(B, K) True where a label (u, v) is finite and inside the frame."""
    u, v = uv[..., 0], uv[..., 1]
    return torch.isfinite(uv).all(-1) & (u >= 0) & (u < 1) & (v >= 0) & (v < 1)


def sentence_mean(text: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
    """(B, L, 384) token features, (B, L) True at real tokens -> (B, 384) mean over the real tokens."""
    m = text_mask[..., None].float()
    return (text * m).sum(1) / m.sum(1).clamp_min(1.0)
