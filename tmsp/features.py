"""Frozen features, computed once per dataset and cached on disk, so training on a 2-core CPU takes
minutes. Also the trajectory preprocessing shared by training and inference."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from tmsp.data import TMSPDataset, load_manifest, manifest_hash
from tmsp.encoders import IMAGE_FEATURES
from tmsp.storage import TRAJ_DIM, shard_scene_seeds

log = logging.getLogger(__name__)
FEATURE_VERSION = 2  # 2: adds the fine and colour maps
# Instructions naming another object or destination than each scene's, with their text features:
# written by scripts/counterfactual_instructions.py, read by training with counterfactual negatives.
COUNTERFACTUAL_FILE = "counterfactual.npz"
# Per-sample tensors of a split's features (the rest are per scene or per instruction).
PER_SAMPLE = ("traj", "traj_cam", "traj_len", "label", "scene", "instruction")


def validate_trajectory(traj) -> np.ndarray:
    """Check a (T, 8) trajectory; returns it as float32 or raises ValueError saying what was wrong."""
    arr = np.asarray(traj)
    if arr.ndim != 2 or arr.shape[1] != TRAJ_DIM or arr.shape[0] < 1:
        raise ValueError(f"trajectory must have shape (T >= 1, {TRAJ_DIM}), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
        raise ValueError("trajectory holds NaN or inf (or is not numeric)")
    return arr.astype(np.float32, copy=False)


def resample_trajectory(traj: np.ndarray, length: int) -> np.ndarray:
    """(T, C) -> (length, C) by linear interpolation along time; any T >= 1 works."""
    traj = np.asarray(traj, dtype=np.float32)
    t = len(traj)
    if t == 1:
        return np.repeat(traj, length, axis=0)
    src = np.linspace(0.0, 1.0, t)
    dst = np.linspace(0.0, 1.0, length)
    return np.stack([np.interp(dst, src, traj[:, c]) for c in range(traj.shape[1])], axis=1).astype(np.float32)


def project_to_camera(xyz: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, image_size: int) -> np.ndarray:
    """(T, 3) world points -> (T, 3): pixel u and v divided by the image size, and depth in metres
    (OpenCV camera: ``extrinsics`` maps world to camera, ``intrinsics`` camera to pixels)."""
    p = np.asarray(xyz, dtype=np.float64)
    cam = p @ np.asarray(extrinsics, dtype=np.float64)[:, :3].T + np.asarray(extrinsics, dtype=np.float64)[:, 3]
    depth = np.maximum(cam[:, 2], 1e-3)
    uv = (cam @ np.asarray(intrinsics, dtype=np.float64).T)[:, :2] / depth[:, None]
    return np.concatenate([uv / image_size, depth[:, None]], axis=1).astype(np.float32)


def trajectory_features(traj: np.ndarray, length: int, camera: tuple | None = None) -> np.ndarray:
    """Model input for one trajectory: (length, 8) or, with ``camera=(K, E, size)``, (length, 11)."""
    traj = np.asarray(traj, dtype=np.float32)
    if camera is not None:
        traj = np.concatenate([traj, project_to_camera(traj[:, :3], *camera)], axis=1)
    return resample_trajectory(traj, length)


def cache_key(root: str | Path, resample: int) -> str:
    """16-hex cache key of a dataset's features: its shards, splits, resample length and feature version."""
    manifest = load_manifest(root)
    blob = json.dumps(dict(shards=manifest["shards"], splits=manifest["splits"], r=resample, v=FEATURE_VERSION))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def extract_split(ds: TMSPDataset, image_encoder, text_encoder, resample: int, batch: int = 32) -> dict:
    """All features of one split: scene images once, each distinct instruction once."""
    frames = np.stack([s.frame for s in ds.scenes])
    img: dict[str, list[torch.Tensor]] = {k: [] for k in IMAGE_FEATURES}
    for i in range(0, len(frames), batch):
        out = image_encoder(frames[i : i + batch])
        for k in img:
            img[k].append(out[k].half())
    texts = sorted({s.instruction for s in ds.scenes})
    text_feats, text_mask = [], []
    for i in range(0, len(texts), 64):
        f, m = text_encoder(texts[i : i + 64])
        text_feats.append(f.half())
        text_mask.append(m)
    text_index = {t: i for i, t in enumerate(texts)}
    size = frames.shape[1]
    traj, traj_cam, lengths, labels, scene_idx, instr_idx = [], [], [], [], [], []
    for si, sample_i in ds.index:
        scene = ds.scenes[si]
        s = scene.samples[sample_i]
        cam = (scene.intrinsics, scene.extrinsics, size)
        full = trajectory_features(s.planned, resample, cam)
        traj.append(full[:, :8])
        traj_cam.append(full[:, 8:])
        lengths.append(len(s.planned))
        labels.append(float(s.label))
        scene_idx.append(si)
        instr_idx.append(text_index[scene.instruction])
    tensors = dict(
        img_global=torch.cat(img["global"]),
        img_high=torch.cat(img["high"]),
        img_mid=torch.cat(img["mid"]),
        img_fine=torch.cat(img["fine"]),
        img_rgb=torch.cat(img["rgb"]),
        text=torch.cat(text_feats),
        text_mask=torch.cat(text_mask),
        traj=torch.from_numpy(np.stack(traj)),
        traj_cam=torch.from_numpy(np.stack(traj_cam)),
        traj_len=torch.tensor(lengths, dtype=torch.int64),
        label=torch.tensor(labels),
        scene=torch.tensor(scene_idx, dtype=torch.int64),
        instruction=torch.tensor(instr_idx, dtype=torch.int64),
    )
    strings = dict(
        mode=[ds.scenes[a].samples[b].mode for a, b in ds.index],
        family=[ds.scenes[a].family for a, _ in ds.index],
        instructions=texts,
    )
    return dict(tensors=tensors, strings=strings)


def load_or_extract(root: str | Path, split: str, resample: int = 64) -> dict:
    """Cached features of ``split`` under ``root/features/``; extracted on first use."""
    key = cache_key(root, resample)
    folder = Path(root) / "features"
    path, meta_path = folder / f"{split}-{key}.safetensors", folder / f"{split}-{key}.json"
    if path.is_file() and meta_path.is_file():
        return dict(tensors=load_file(str(path)), strings=json.loads(meta_path.read_text()))
    from tmsp.encoders import ImageEncoder, TextEncoder  # heavy: only when extracting

    log.info("extracting %s features of %s (once)", split, root)
    feats = extract_split(TMSPDataset(root, split), ImageEncoder(), TextEncoder(), resample)
    folder.mkdir(exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.contiguous() for k, v in feats["tensors"].items()}, str(tmp))
    tmp.replace(path)
    meta_tmp = meta_path.with_name(meta_path.name + ".tmp")
    meta_tmp.write_text(json.dumps(feats["strings"]))
    meta_tmp.replace(meta_path)
    return feats


def _save_sidecar(root: str | Path, name: str, **arrays: np.ndarray) -> Path:
    """``root/features/name`` holding ``arrays`` and the manifest's SHA-256, written to a temporary
    name and then renamed (a reader never sees half a file)."""
    folder = Path(root) / "features"
    folder.mkdir(exist_ok=True)
    path, tmp = folder / name, folder / (name + ".tmp.npz")
    np.savez(tmp, **arrays, manifest_sha256=np.array(manifest_hash(root)))
    os.replace(tmp, path)
    return path


def _load_sidecar(root: str | Path, name: str, script: str, needed_by: str) -> tuple[dict[str, np.ndarray], Path, str]:
    """The arrays of ``root/features/name``, its path, and the command that makes it; raises if it
    is missing or was made from another manifest.json (stale)."""
    path = Path(root) / "features" / name
    hint = f"run: python scripts/{script} --data {root}"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: {needed_by} needs it; {hint}")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    if str(arrays["manifest_sha256"]) != manifest_hash(root):
        raise ValueError(f"{path} was made from another manifest.json than {root}'s (stale); {hint}")
    return arrays, path, hint


def save_counterfactuals(root: str | Path, seeds: np.ndarray, kinds: np.ndarray, texts: np.ndarray,
                         text: np.ndarray, text_mask: np.ndarray) -> Path:
    """Write ``root/features/counterfactual.npz`` atomically: one row per alternative instruction,
    its scene seed, kind and text, the (R, L, D) float16 token features and (R, L) mask, and the
    manifest's SHA-256 (alternatives of a changed dataset are refused)."""
    rows = len(seeds)
    if not (len(kinds) == len(texts) == len(text) == len(text_mask) == rows) or text.shape[:2] != text_mask.shape:
        raise ValueError(f"counterfactuals need one row each: {rows} seeds, {len(kinds)} kinds, {len(texts)} "
                         f"texts, features {text.shape}, mask {text_mask.shape}")
    return _save_sidecar(root, COUNTERFACTUAL_FILE, seeds=np.asarray(seeds, np.int64), kinds=np.asarray(kinds, str),
                         texts=np.asarray(texts, str), text=np.asarray(text, np.float16),
                         text_mask=np.asarray(text_mask, bool))


def _split_seeds(root: str | Path, split: str) -> list[int]:
    """Scene seeds of ``split`` in feature order (shard order, then scene order)."""
    manifest = load_manifest(root)
    return [int(s) for name in manifest["shards"] if name.startswith(split + "-")
            for s in shard_scene_seeds(Path(root) / name)]


def load_counterfactuals(root: str | Path) -> dict[str, Any]:
    """The sidecar of ``save_counterfactuals``: ``rows_of`` (scene seed -> its rows), ``texts``,
    ``kinds``, ``text`` and ``text_mask`` tensors. Raises if it is missing or stale."""
    z, _, _ = _load_sidecar(root, COUNTERFACTUAL_FILE, "counterfactual_instructions.py", "counterfactual negatives")
    out = dict(texts=[str(x) for x in z["texts"]], kinds=[str(x) for x in z["kinds"]],
               text=torch.from_numpy(z["text"]), text_mask=torch.from_numpy(z["text_mask"]))
    rows_of: dict[int, list[int]] = {}
    for row, s in enumerate(z["seeds"]):
        rows_of.setdefault(int(s), []).append(row)
    return dict(out, rows_of=rows_of)


def counterfactual_pairs(labels, sample_seeds, rows_of: dict[int, list[int]]) -> tuple[list[int], list[int]]:
    """(sample, sidecar row) per counterfactual negative: every success whose scene has alternatives,
    a scene's successes taking its alternatives in turn (so each is used before any repeats)."""
    src, rows, taken = [], [], dict[int, int]()
    for i, (label, seed) in enumerate(zip(labels, sample_seeds)):
        alts = rows_of.get(int(seed), [])
        if label and alts:
            k = taken.get(int(seed), 0)
            taken[int(seed)] = k + 1
            src.append(i)
            rows.append(alts[k % len(alts)])
    return src, rows


def with_counterfactuals(feats: dict, root: str | Path, split: str) -> dict:
    """``feats`` plus one negative per successful sample whose scene has an alternative instruction:
    the same frame and trajectory under an instruction naming another object or destination (label 0,
    mode "counterfactual"); see ``counterfactual_pairs``. Raises if the sidecar is missing or stale."""
    cf = load_counterfactuals(root)
    seeds = _split_seeds(root, split)
    t = feats["tensors"]
    src, rows = counterfactual_pairs((t["label"] > 0.5).tolist(), [seeds[i] for i in t["scene"].tolist()],
                                     cf["rows_of"])
    idx = torch.tensor(src, dtype=torch.int64)
    width = max(t["text"].shape[1], cf["text"].shape[1])
    out = {k: v for k, v in t.items() if k not in PER_SAMPLE}
    out["text"] = torch.cat([_pad_tokens(t["text"], width), _pad_tokens(cf["text"].to(t["text"].dtype), width)])
    out["text_mask"] = torch.cat([_pad_tokens(t["text_mask"], width),
                                  _pad_tokens(cf["text_mask"].to(t["text_mask"].dtype), width)])
    for key in PER_SAMPLE:
        out[key] = torch.cat([t[key], t[key][idx]])
    out["label"][len(t["label"]):] = 0.0
    out["instruction"][len(t["label"]):] = len(t["text"]) + torch.tensor(rows, dtype=torch.int64)
    strings = feats["strings"]
    return dict(tensors=out, strings=dict(
        mode=list(strings["mode"]) + ["counterfactual"] * len(src),
        family=list(strings["family"]) + [strings["family"][i] for i in src],
        instructions=list(strings["instructions"]) + cf["texts"],
    ))


def counterfactual_test(feats: dict, root: str | Path, split: str = "test") -> dict:
    """Only the counterfactual negatives of a split (see ``with_counterfactuals``): successes under
    instructions they do not fulfil, which a predictor that reads the words rejects."""
    n = len(feats["tensors"]["label"])
    extended = with_counterfactuals(feats, root, split)
    return select_samples(extended, torch.arange(n, len(extended["tensors"]["label"])))


def select_samples(feats: dict, idx: torch.Tensor) -> dict:
    """The samples ``idx`` of a split's features (scenes and instructions kept whole)."""
    t = feats["tensors"]
    tensors = {k: (v[idx] if k in PER_SAMPLE else v) for k, v in t.items()}
    keep = idx.tolist()
    strings = dict(feats["strings"], mode=[feats["strings"]["mode"][i] for i in keep],
                   family=[feats["strings"]["family"][i] for i in keep])
    return dict(tensors=tensors, strings=strings)


def _pad_tokens(x: torch.Tensor, width: int) -> torch.Tensor:
    """Pad the token axis (dim 1) of (N, L[, D]) to ``width`` with zeros (False for masks)."""
    pad = (0, 0, 0, width - x.shape[1]) if x.dim() == 3 else (0, width - x.shape[1])
    return torch.nn.functional.pad(x, pad)


def batch_from_features(feats: dict, idx: torch.Tensor, camera_traj: bool) -> dict[str, torch.Tensor]:
    """The model's input dict for samples ``idx`` of a split's features."""
    t = feats["tensors"]
    scene, instr = t["scene"][idx], t["instruction"][idx]
    traj = t["traj"][idx]
    if camera_traj:
        traj = torch.cat([traj, t["traj_cam"][idx]], dim=-1)
    text_mask = t["text_mask"][instr]
    width = max(1, int(text_mask.sum(1).max()))  # drop padding columns no sample in the batch uses
    return dict(
        img_global=t["img_global"][scene].float(),
        img_high=t["img_high"][scene].float(),
        img_mid=t["img_mid"][scene].float(),
        img_fine=t["img_fine"][scene].float(),
        img_rgb=t["img_rgb"][scene].float(),
        text=t["text"][instr, :width].float(),
        text_mask=text_mask[:, :width],
        traj=traj,
        traj_len=t["traj_len"][idx],
        label=t["label"][idx],
    )


def concat_features(parts: list[dict]) -> dict:
    """One split's features from several datasets' (e.g. the preset plus a policy's own rollouts):
    per-sample tensors are stacked, scene and instruction indices offset, text padded to one width."""
    if len(parts) == 1:
        return parts[0]
    width = max(p["tensors"]["text"].shape[1] for p in parts)
    per_scene = ("img_global", "img_high", "img_mid", "img_fine", "img_rgb")
    per_sample = ("traj", "traj_cam", "traj_len", "label")
    out: dict[str, list] = {k: [] for k in per_scene + per_sample + ("text", "text_mask", "scene", "instruction")}
    scenes = texts = 0
    for p in parts:
        t = p["tensors"]
        for k in per_scene + per_sample:
            out[k].append(t[k])
        out["text"].append(_pad_tokens(t["text"], width))
        out["text_mask"].append(_pad_tokens(t["text_mask"], width))
        out["scene"].append(t["scene"] + scenes)
        out["instruction"].append(t["instruction"] + texts)
        scenes += len(t["img_global"])
        texts += len(t["text"])
    strings = dict(
        mode=[m for p in parts for m in p["strings"]["mode"]],
        family=[f for p in parts for f in p["strings"]["family"]],
        instructions=[s for p in parts for s in p["strings"]["instructions"]],
    )
    return dict(tensors={k: torch.cat(v) for k, v in out.items()}, strings=strings)
