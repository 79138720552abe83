"""The grounding locator: where, in the frame, the instruction's target object and destination are,
and which kind of task the instruction asks for (pick, place, push, carry).

It learns from scenes the simulator labels for free (``scripts/collect_grounding.py``: one reset and
one render per scene, no chunk executed), so it sees many more scenes than a success dataset holds.
``tmsp.head`` compares its positions with where a proposed trajectory grasps, releases and ends.

Reads top-down: the module -> reading positions off its maps -> training -> checkpoint I/O.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from tmsp.checkpoint import (
    pair_folder,
    read_versioned_json,
    read_weights,
    save_weights_and_json,
    weights_header,
)
from tmsp.grounding_maps import (
    TEXT_DIM,
    GroundingMaps,
    grounding_label_count,
    grounding_loss,
    sentence_mean,
    usable_labels,
)

FAMILIES = ("pick", "place", "push", "carry")  # carry: pick it up and hold it at a point (PickCube-v1)
LOCATOR_VERSION = 1
WEIGHTS, META = "locator.safetensors", "locator.json"


@dataclass
class LocatorConfig:
    """Size of the locator (its maps live on the 16 x 16 fine grid of a 128-px frame)."""

    grounding_dim: int = 48  # width of the map features

    def __post_init__(self) -> None:
        if self.grounding_dim < 1:
            raise ValueError(f"grounding_dim must be >= 1, got {self.grounding_dim}")


class GroundingLocator(nn.Module):
    """(frozen image and text features) -> target and destination map logits (B, 2, 16, 16) and
    family logits (B, len(FAMILIES))."""

    def __init__(self, cfg: LocatorConfig):
        super().__init__()
        self.cfg = cfg
        self.maps = GroundingMaps(cfg.grounding_dim)
        self.family = nn.Linear(TEXT_DIM, len(FAMILIES))

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``img_fine`` (B, 40, 16, 16), ``img_mid`` (B, 112, 8, 8), ``img_rgb`` (B, 3, 32, 32), ``text``
        (B, L, 384), ``text_mask`` (B, L) -> (map logits (B, 2, 16, 16), family logits (B, len(FAMILIES)))."""
        maps = self.maps(batch["img_fine"], batch["img_mid"], batch["img_rgb"], batch["text"], batch["text_mask"])
        return maps, self.family(sentence_mean(batch["text"], batch["text_mask"]))


# ----- reading positions off the maps ----------------------------------------------------------------
def map_positions(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, K, H, W) logits -> ((B, K, 2) u, v in [0, 1], (B, K) peak mass).

    The position is the probability-weighted mean over the 3 x 3 cells around the most likely one
    (finer than a cell, and not pulled across the frame by a second object's mass); the mass of those
    cells says how sure the map is.
    """
    b, k, h, w = logits.shape
    p = torch.softmax(logits.flatten(2), dim=-1).view(b, k, h, w)
    peak = p.flatten(2).argmax(-1)  # (B, K)
    row, col = peak // w, peak % w
    rows = torch.arange(h, device=logits.device)[None, None, :, None]
    cols = torch.arange(w, device=logits.device)[None, None, None, :]
    near = ((rows - row[..., None, None]).abs() <= 1) & ((cols - col[..., None, None]).abs() <= 1)
    q = p * near
    mass = q.sum((-2, -1)).clamp_min(1e-12)  # (B, K)
    u = ((q * (cols + 0.5)).sum((-2, -1)) / mass) / w
    v = ((q * (rows + 0.5)).sum((-2, -1)) / mass) / h
    return torch.stack([u, v], dim=-1), mass


# ----- training -------------------------------------------------------------------------------------
@dataclass
class LocatorTrainConfig:
    """How to train the locator on cached scene features."""

    epochs: int = 30  # training epochs
    batch_size: int = 128  # scenes per step
    lr: float = 2e-3  # peak learning rate (one-cycle)
    weight_decay: float = 0.01  # AdamW weight decay
    val_fraction: float = 0.1  # share of the scenes held out for validation
    seed: int = 0  # seed of the split and the initialisation

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or not 0 < self.val_fraction < 1:
            raise ValueError(f"epochs, batch_size >= 1, lr > 0, 0 < val_fraction < 1 expected, got {self.epochs}, "
                             f"{self.batch_size}, {self.lr}, {self.val_fraction}")


def scene_batch(feats: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    """The locator's input dict (and labels ``uv``, ``family``) for scenes ``idx`` of cached features."""
    text_mask = feats["text_mask"][idx]
    width = max(1, int(text_mask.sum(1).max()))
    return dict(img_fine=feats["img_fine"][idx].float(), img_mid=feats["img_mid"][idx].float(),
                img_rgb=feats["img_rgb"][idx].float(), text=feats["text"][idx, :width].float(),
                text_mask=text_mask[:, :width], uv=feats["uv"][idx], family=feats["family"][idx])


def locator_loss(model: GroundingLocator, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Map cross-entropy at the labelled cells plus the family cross-entropy."""
    maps, family = model(batch)
    return grounding_loss(maps, batch["uv"]) + nn.functional.cross_entropy(family, batch["family"])


@torch.no_grad()
def locator_metrics(model: GroundingLocator, feats: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, Any]:
    """Per map (target, destination): labels, the share whose most likely cell is the labelled one,
    and the median and 90th-percentile error of the read position in pixels of a 128-px frame;
    plus the family accuracy."""
    model.eval()
    maps, family, uvs = [], [], []
    for i in range(0, len(idx), 512):
        b = scene_batch(feats, idx[i : i + 512])
        m, f = model(b)
        maps.append(m)
        family.append(f.argmax(-1) == b["family"])
        uvs.append(b["uv"])
    logits, uv = torch.cat(maps), torch.cat(uvs)
    read, _ = map_positions(logits)
    out: dict[str, Any] = dict(family_accuracy=float(torch.cat(family).float().mean()))
    w = logits.shape[-1]
    for k, name in enumerate(("target", "destination")):
        ok = usable_labels(uv)[:, k]
        if not ok.any():  # a pick has no destination
            out[name] = dict(labels=0)
            continue
        cell = (uv[ok, k] * w).long()
        peak = logits[ok, k].flatten(1).argmax(-1)
        err = (read[ok, k] - uv[ok, k]).norm(dim=-1) * 128
        out[name] = dict(labels=int(ok.sum()), cell_accuracy=float((peak == cell[:, 1] * w + cell[:, 0]).float().mean()),
                         median_px=float(err.median()), p90_px=float(err.quantile(0.9)))
    return out


def train_locator(feats: dict[str, torch.Tensor], cfg: LocatorTrainConfig, model_cfg: LocatorConfig,
                  log=lambda msg: None) -> tuple[GroundingLocator, dict[str, Any]]:
    """Train on the scenes of ``feats`` (``scene_features``) but a held-out ``val_fraction``; returns
    the epoch with the lowest validation loss and its metrics."""
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    n = len(feats["uv"])
    order = torch.randperm(n, generator=gen)
    n_val = max(1, int(n * cfg.val_fraction))
    val, train = order[:n_val], order[n_val:]
    model = GroundingLocator(model_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.epochs * -(-len(train) // cfg.batch_size))
    best: tuple[float, dict[str, torch.Tensor], int] = (float("inf"), {}, -1)
    for epoch in range(cfg.epochs):
        model.train()
        perm = train[torch.randperm(len(train), generator=gen)]
        for i in range(0, len(perm), cfg.batch_size):
            loss = locator_loss(model, scene_batch(feats, perm[i : i + cfg.batch_size]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        val_loss = _mean_loss(model, feats, val)
        log(f"epoch {epoch}: val loss {val_loss:.4f}")
        if val_loss < best[0]:
            best = (val_loss, {k: v.clone() for k, v in model.state_dict().items()}, epoch)
    model.load_state_dict(best[1])
    return model.eval(), dict(best_epoch=best[2], val_loss=best[0], val=locator_metrics(model, feats, val),
                              train_scenes=len(train), val_scenes=len(val))


@torch.no_grad()
def _mean_loss(model: GroundingLocator, feats: dict[str, torch.Tensor], idx: torch.Tensor) -> float:
    model.eval()
    total, count = 0.0, 0
    for i in range(0, len(idx), 512):
        b = scene_batch(feats, idx[i : i + 512])
        maps, family = model(b)
        total += float(grounding_loss(maps, b["uv"], reduction="sum"))
        total += float(nn.functional.cross_entropy(family, b["family"], reduction="sum"))
        count += grounding_label_count(b["uv"])
    return total / max(count, 1)


def scene_features(frames: np.ndarray, instructions: list[str], families: list[str], target_uv: np.ndarray,
                   dest_uv: np.ndarray, image_encoder, text_encoder, batch: int = 64) -> dict[str, torch.Tensor]:
    """Frozen features and labels of labelled scenes (``collect_grounding.py``'s arrays), float16 maps."""
    unknown = sorted(set(families) - set(FAMILIES))
    if unknown:
        raise ValueError(f"families must be among {FAMILIES}, got {unknown}")
    out: dict[str, list[torch.Tensor]] = dict(img_fine=[], img_mid=[], img_rgb=[], text=[], text_mask=[])
    for i in range(0, len(frames), batch):
        img = image_encoder(frames[i : i + batch])
        out["img_fine"].append(img["fine"].half())
        out["img_mid"].append(img["mid"].half())
        out["img_rgb"].append(img["rgb"].half())
        text, mask = text_encoder.encode(list(instructions[i : i + batch]))
        out["text"].append(text.half())
        out["text_mask"].append(mask)
    feats = {k: torch.cat(v) for k, v in out.items()}
    feats["uv"] = torch.from_numpy(np.stack([target_uv, dest_uv], axis=1).astype(np.float32))  # (N, 2, 2)
    feats["family"] = torch.tensor([FAMILIES.index(f) for f in families], dtype=torch.int64)
    return feats


def cached_scene_features(paths: list[str | Path]) -> dict[str, torch.Tensor]:
    """``scene_features`` of the scene files (``collect_grounding.py``), concatenated. Each file's are
    cached beside it under a key of its name and size, so a later run with more files encodes only
    the new ones."""
    parts = [_file_scene_features(Path(p)) for p in paths]
    width = max(f["text"].shape[1] for f in parts)
    for f in parts:  # instructions are padded to the longest of their own file
        pad = width - f["text"].shape[1]
        f["text"] = nn.functional.pad(f["text"], (0, 0, 0, pad))
        f["text_mask"] = nn.functional.pad(f["text_mask"], (0, pad))
    return {k: torch.cat([f[k] for f in parts]) for k in parts[0]}


def _file_scene_features(path: Path) -> dict[str, torch.Tensor]:
    from tmsp.encoders import ImageEncoder, TextEncoder

    key = hashlib.sha256(json.dumps([path.name, path.stat().st_size]).encode()).hexdigest()[:16]
    cache = path.with_name(f"{path.stem}.features-{key}.safetensors")
    if cache.is_file():
        return load_file(str(cache))
    a = np.load(path)
    with torch.no_grad():
        feats = scene_features(a["frames"], [str(s) for s in a["instructions"]], [str(s) for s in a["families"]],
                               a["target_uv"], a["dest_uv"], ImageEncoder(), TextEncoder())
    tmp = cache.with_name(cache.name + ".tmp")
    save_file({k: v.contiguous() for k, v in feats.items()}, str(tmp))
    tmp.replace(cache)
    return feats


# ----- checkpoint I/O ---------------------------------------------------------------------------------
def save_locator(folder: str | Path, model: GroundingLocator, metadata: dict[str, Any]) -> Path:
    """``folder/locator.safetensors`` and ``folder/locator.json``, written as a pair (``tmsp.checkpoint``)."""
    meta = dict(format_version=LOCATOR_VERSION, format="tmsp-locator", config=asdict(model.cfg), **metadata)
    return save_weights_and_json(folder, model, WEIGHTS, META, meta)


def load_locator(folder: str | Path) -> tuple[GroundingLocator, dict[str, Any]]:
    """(locator in eval mode, metadata); clear errors for missing or mismatched files."""
    folder = pair_folder(folder)
    for name in (WEIGHTS, META):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"locator file {folder / name} is missing (expected {WEIGHTS} and {META})")
    meta = read_versioned_json(folder / META, LOCATOR_VERSION, "locator")
    config = meta.get("config")
    try:
        locator_config = LocatorConfig(**config)  # type: ignore[arg-type]
    except TypeError as error:  # not a mapping, or unknown / missing fields
        raise ValueError(f"{folder / META}: 'config' must hold the LocatorConfig fields, got {config!r} ({error})") from None
    shapes = weights_header(folder / WEIGHTS)
    with torch.device("meta"):  # shapes only: a config its weights do not match never allocates its model
        expected = {k: tuple(v.shape) for k, v in GroundingLocator(locator_config).state_dict().items()}
    if shapes != expected:
        raise ValueError(f"{folder / WEIGHTS} does not match its config {meta['config']}")
    model = GroundingLocator(locator_config)
    model.load_state_dict(read_weights(folder / WEIGHTS))
    return model.eval(), meta
