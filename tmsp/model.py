"""The TMSP model (after Kambara & Sugiura): image tokens and trajectory tokens form the source of
a transformer encoder-decoder whose decoder reads the instruction tokens and cross-attends to them;
an attention pool and an MLP give the logit of p(success).

Reads top-down: blocks -> encoders -> the composite model. Inputs are the frozen features of
``tmsp.encoders`` (cached for training) and trajectories resampled to a fixed length.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from tmsp.config import ModelConfig


# ----- blocks ----------------------------------------------------------------------------------
class AttentionPool(nn.Module):
    """One learned query attending over a masked token sequence: (B, L, d) -> (B, d)."""

    def __init__(self, d: int, n_heads: int):
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.attn = nn.MultiheadAttention(d, n_heads, batch_first=True)

    def forward(self, x: torch.Tensor, pad_mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, L, d) tokens, ``pad_mask`` (B, L) True at padding -> (B, d)."""
        out, _ = self.attn(self.query.expand(len(x), -1, -1), x, x, key_padding_mask=pad_mask)
        return out[:, 0]


# ----- encoders --------------------------------------------------------------------------------
class TrajectoryEncoder(nn.Module):
    """(B, C, R) resampled trajectory -> (B, C + 1, d): one token per channel, plus a duration token.

    "conv": a residual 1-D convolution along time keeps C x R, adaptive pooling along time gives
    each channel a d_trm-long profile, projected to d (the paper's Trajectory Encoder).
    "linear": each channel's R samples projected to d directly (the "w/o Traj. Enc." ablation).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, d = cfg.traj_channels, cfg.d_model
        self.kind = cfg.traj_encoder
        if self.kind == "conv":
            k = cfg.conv_kernel
            self.conv = nn.Sequential(
                nn.Conv1d(c, 4 * c, k, padding=k // 2), nn.GELU(), nn.Conv1d(4 * c, c, k, padding=k // 2)
            )
            self.pool = nn.AdaptiveAvgPool1d(cfg.traj_pool)
            self.proj = nn.Linear(cfg.traj_pool, d)
        else:
            self.proj = nn.Linear(cfg.traj_resample, d)
        self.channel_embed = nn.Parameter(torch.randn(1, c, d) * 0.02)
        self.duration = nn.Linear(1, d)

    def forward(self, traj: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """traj (B, C, R), lengths (B,) original sample counts -> (B, C + 1, d) tokens."""
        if self.kind == "conv":
            h = self.proj(self.pool(traj + self.conv(traj)))  # (B, C, d)
        else:
            h = self.proj(traj)  # (B, C, d)
        h = h + self.channel_embed
        dur = self.duration(torch.log1p(lengths.float())[:, None] / 5.0)[:, None]  # (B, 1, d)
        return torch.cat([h, dur], dim=1)


class VisualTokens(nn.Module):
    """Multi-level image features -> (B, 1 + 16 + mid_grid^2, d) with 2-D positions per grid."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.mid_grid = cfg.mid_grid
        self.glob = nn.Linear(cfg.image_global_dim, d)
        self.high = nn.Linear(cfg.image_high_dim, d)
        self.mid = nn.Linear(cfg.image_mid_dim, d)
        self.high_pos = nn.Parameter(torch.randn(1, cfg.high_grid**2, d) * 0.02)
        self.mid_pos = nn.Parameter(torch.randn(1, cfg.mid_grid**2, d) * 0.02)
        self.norm = nn.LayerNorm(d)

    def forward(self, glob: torch.Tensor, high: torch.Tensor, mid: torch.Tensor) -> torch.Tensor:
        """glob (B, 1280), high (B, 1280, 4, 4), mid (B, 112, 8, 8)."""
        if self.mid_grid != mid.shape[-1]:
            mid = nn.functional.adaptive_avg_pool2d(mid, self.mid_grid)
        g = self.glob(glob)[:, None]  # (B, 1, d)
        h = self.high(high.flatten(2).transpose(1, 2)) + self.high_pos  # (B, 16, d)
        m = self.mid(mid.flatten(2).transpose(1, 2)) + self.mid_pos  # (B, G*G, d)
        return self.norm(torch.cat([g, h, m], dim=1))


class TrajectoryGlimpses(nn.Module):
    """What the image shows where the trajectory goes: (B, traj_pool, d) tokens.

    Each resampled step's TCP position, projected into the frame (u, v in [0, 1]), samples the fine,
    mid and colour maps bilinearly; with the step's own (normalised) pose and gripper channels, that
    is embedded and averaged over traj_pool segments of time. The transformer can then tie "the
    gripper closes here" to "this pixel is a red cube" without learning the projection itself.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        width = cfg.image_fine_dim + cfg.image_mid_dim + 3 + cfg.traj_channels
        self.embed = nn.Sequential(nn.Linear(width, d), nn.GELU(), nn.Linear(d, d))
        self.pool = nn.AdaptiveAvgPool1d(cfg.traj_pool)
        self.time_pos = nn.Parameter(torch.randn(1, cfg.traj_pool, d) * 0.02)
        self.norm = nn.LayerNorm(d)

    def forward(self, uv: torch.Tensor, traj: torch.Tensor, maps: list[torch.Tensor]) -> torch.Tensor:
        """uv (B, R, 2) in [0, 1]; traj (B, R, C) normalised; maps: (B, C_i, H_i, W_i) each."""
        grid = (uv * 2.0 - 1.0)[:, :, None, :]  # (B, R, 1, 2), grid_sample's [-1, 1] convention
        sampled = [
            nn.functional.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[..., 0]
            for m in maps
        ]  # each (B, C_i, R); zeros where the point leaves the frame
        h = self.embed(torch.cat([*sampled, traj.transpose(1, 2)], dim=1).transpose(1, 2))  # (B, R, d)
        h = self.pool(h.transpose(1, 2)).transpose(1, 2)  # (B, traj_pool, d)
        return self.norm(h + self.time_pos)


class TextTokens(nn.Module):
    """(B, L, 384) token features -> (B, L, d) with learned positions."""

    def __init__(self, cfg: ModelConfig, max_tokens: int = 32):
        super().__init__()
        self.proj = nn.Linear(cfg.text_dim, cfg.d_model)
        self.pos = nn.Parameter(torch.randn(1, max_tokens, cfg.d_model) * 0.02)
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, text: torch.Tensor) -> torch.Tensor:
        """(B, L, 384) -> (B, L, d), L <= max_tokens."""
        return self.norm(self.proj(text) + self.pos[:, : text.shape[1]])


# ----- the composite model ---------------------------------------------------------------------
class TMSPModel(nn.Module):
    """p(success | image, instruction, trajectory) as a logit."""

    traj_mean: torch.Tensor  # buffers, registered in __init__
    traj_std: torch.Tensor

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.visual = VisualTokens(cfg) if cfg.use_image else None
        self.trajectory = TrajectoryEncoder(cfg) if cfg.use_traj else None
        self.glimpses = TrajectoryGlimpses(cfg) if cfg.traj_glimpses else None
        self.text = TextTokens(cfg) if cfg.use_text else None
        self.no_text_query = None if cfg.use_text else nn.Parameter(torch.randn(1, 1, d) * 0.02)
        n_sources = 3 if cfg.traj_glimpses else 2  # 0: image, 1: trajectory, 2: glimpses
        self.source_type = nn.Parameter(torch.randn(1, n_sources, d) * 0.02)
        with warnings.catch_warnings():  # nested tensors do not apply to pre-norm layers; said once is enough
            warnings.simplefilter("ignore", UserWarning)
            self.transformer = nn.Transformer(
                d_model=d, nhead=cfg.n_heads, num_encoder_layers=cfg.encoder_layers,
                num_decoder_layers=cfg.decoder_layers, dim_feedforward=cfg.ff_dim, dropout=cfg.dropout,
                batch_first=True, norm_first=True,
            )
        self.pool = AttentionPool(d, cfg.n_heads)
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Dropout(cfg.dropout), nn.Linear(d, 1))
        # Trajectory channel normalisation, set from the training set (saved with the weights).
        self.register_buffer("traj_mean", torch.zeros(cfg.traj_channels))
        self.register_buffer("traj_std", torch.ones(cfg.traj_channels))

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Logits (B,) from a batch of features.

        Keys used (when the input is on): ``img_global`` (B, 1280), ``img_high`` (B, 1280, 4, 4),
        ``img_mid`` (B, 112, 8, 8); ``traj`` (B, R, C) resampled trajectory, ``traj_len`` (B,);
        ``text`` (B, L, 384) and ``text_mask`` (B, L) True at real tokens; with glimpses also
        ``img_fine`` (B, 40, 16, 16) and ``img_rgb`` (B, 3, 32, 32) (``traj`` channels 8:10 are u, v).
        """
        sources = []
        if self.visual is not None:
            sources.append(self.visual(batch["img_global"], batch["img_high"], batch["img_mid"]) + self.source_type[:, :1])
        if self.trajectory is not None:
            traj = ((batch["traj"] - self.traj_mean) / self.traj_std).transpose(1, 2)  # (B, C, R)
            sources.append(self.trajectory(traj, batch["traj_len"]) + self.source_type[:, 1:2])
        if self.glimpses is not None:
            maps = [batch["img_fine"], batch["img_mid"], batch["img_rgb"]]
            glimpses = self.glimpses(batch["traj"][..., 8:10], traj.transpose(1, 2), maps)
            sources.append(glimpses + self.source_type[:, 2:])
        src = torch.cat(sources, dim=1)  # (B, S, d)
        if self.text is not None:
            tgt = self.text(batch["text"])  # (B, L, d)
            tgt_pad = ~batch["text_mask"]
        else:
            assert self.no_text_query is not None  # set where there is no text encoder
            tgt = self.no_text_query.expand(len(src), -1, -1)
            tgt_pad = None
        out = self.transformer(src, tgt, tgt_key_padding_mask=tgt_pad)  # (B, L, d)
        return self.head(self.pool(out, tgt_pad))[:, 0]


def build_model(cfg: ModelConfig) -> TMSPModel:
    """A freshly initialised ``TMSPModel`` for ``cfg``."""
    return TMSPModel(cfg)
