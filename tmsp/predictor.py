"""The predictor as a library: load a checkpoint, score (frame, instruction, trajectory) triples.

    from tmsp import TMSPPredictor
    predictor = TMSPPredictor.from_pretrained()          # the checkpoint shipped in the repo
    p = predictor.predict_proba(images, instructions, trajectories)   # (B,) in [0, 1]
    accept = p >= predictor.threshold

Frames and instructions repeat across candidates (N chunks proposed for one frame): each distinct
frame and string is encoded once and kept in a small cache.

A folder holding ``ensemble.json`` (``scripts/make_ensemble.py``) loads as one predictor whose
members score the same encodings; its p_success is the sigmoid of their mean temperature-scaled logit.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from tmsp.checkpoint import load_checkpoint, pair_folder, read_versioned_json
from tmsp.encoders import IMAGE_FEATURES
from tmsp.features import trajectory_features, validate_trajectory
from tmsp.storage import outside_folder
from tmsp.vocabulary import Canonicalizer, read_vocabulary

log = logging.getLogger(__name__)

# Package data: found the same way in a repository checkout and in an installed wheel. A Path (not a
# Traversable): the weights load by file name, and wheels install unzipped.
DEFAULT_CHECKPOINT = Path(str(resources.files("tmsp") / "checkpoints" / "tmsp-default"))
IMAGE_CACHE_SIZE = 32
WARNED_INSTRUCTIONS_SIZE = 1024
ENSEMBLE_FILE = "ensemble.json"
ENSEMBLE_VERSION = 1


class TMSPPredictor:
    """p(success) of proposed end-effector trajectories, from the frame before manipulation and the
    instruction. ``threshold`` is the decision threshold calibrated on the validation split.
    ``device``: where the models, encoders, head and inputs live (a torch device string); outputs
    are numpy either way. ``vocabulary``: rewrites words outside the training vocabulary into the
    concepts it knows before anything reads the instruction (``tmsp.vocabulary``); None: words as given."""

    def __init__(self, model, metadata: dict, image_encoder=None, text_encoder=None, members=None, head=None,
                 device: str | torch.device = "cpu", vocabulary: Canonicalizer | None = None):
        from tmsp.encoders import ImageEncoder, TextEncoder

        self.device = _check_device(device)
        self.model = model.eval().to(self.device)
        # (model, temperature) pairs whose scaled logits are averaged; one model: itself, unscaled
        # here (``temperature`` below scales it).
        self.members = [(self.model, 1.0)] if members is None else [(m.eval().to(self.device), float(t)) for m, t in members]
        _check_members_agree([m for m, _ in self.members])
        self.metadata = metadata
        self.threshold = check_threshold(metadata.get("threshold", 0.5), "checkpoint")
        # The safety filter's default raise of the threshold per failed execution (tmsp_gym.decision);
        # chosen with the threshold on closed-loop runs, so the two travel together. 0: none.
        self.raise_per_failure = _raise_per_failure(metadata)
        # Temperature scaling fitted on validation (1.0: none).
        self.temperature = float(metadata.get("temperature", 1.0))
        self.image_size = int(metadata.get("image_size", 128))
        self.image_encoder = _on(image_encoder if image_encoder is not None else ImageEncoder(), self.device)
        self.text_encoder = _on(text_encoder if text_encoder is not None else TextEncoder(), self.device)
        self._image_cache: OrderedDict[str, dict[str, torch.Tensor]] = OrderedDict()
        # Corrects the logit with the trajectory's distances to where the words point (tmsp.head).
        self.head = head
        if head is not None:
            head.locator.to(self.device)
        if vocabulary is not None and vocabulary.embed is None:
            vocabulary.embed = self.text_encoder.embed_words  # reads colour words it never saw
        self.vocabulary = vocabulary
        self._warned_instructions: set[str] = set()

    @classmethod
    def from_pretrained(cls, path: str | Path | None = None, device: str | torch.device = "cpu", **kwargs) -> TMSPPredictor:
        """Load a checkpoint folder (``model.safetensors`` + ``config.json``), or an ensemble folder
        (``ensemble.json`` naming member checkpoint folders inside it); None: the shipped one.
        ``device``: where it runs ("cpu", "cuda", "cuda:1", ...)."""
        kwargs["device"] = device
        # A save killed between its two renames leaves the whole new pair under another name.
        folder = pair_folder(DEFAULT_CHECKPOINT if path is None else path)
        kwargs.setdefault("vocabulary", read_vocabulary(folder))
        if (folder / ENSEMBLE_FILE).is_file():
            meta = read_ensemble(folder)
            loaded = [load_checkpoint(inside(folder, m, "member")) for m in meta["members"]]
            members = [(model, float(m.get("temperature", 1.0))) for model, m in loaded]
            camera = loaded[0][1].get("camera")
            head = read_head(folder, meta["head"]) if meta.get("head") else None
            return cls(loaded[0][0], {"camera": camera, **meta}, members=members, head=head, **kwargs)
        model, meta = load_checkpoint(folder)
        return cls(model, meta, **kwargs)

    @property
    def reads_start_frames(self) -> bool:
        """Whether ``predict_proba`` reads ``start_images`` (a grounding head does)."""
        return self.head is not None

    @property
    def needs_camera(self) -> bool:
        """Whether the model needs camera parameters (camera-projected trajectory channels)."""
        return self.model.cfg.camera_traj

    def _training_cameras(self, batch: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The camera the training scenes were rendered with (a fixed camera), for callers that pass none."""
        cam = self.metadata.get("camera")
        if not cam:
            raise ValueError("this checkpoint reads the trajectory in camera coordinates: pass cameras=[(K, E)] * B")
        return [(np.asarray(cam["intrinsics"]), np.asarray(cam["extrinsics"]))] * batch

    # ----- input checks ----------------------------------------------------------------------------
    def _check_images(self, images) -> np.ndarray:
        arr = np.asarray(images)
        want = (self.image_size, self.image_size, 3)
        if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[1:] != want:
            raise ValueError(f"images must be uint8 (B, {want[0]}, {want[1]}, 3), got {arr.dtype} {arr.shape}")
        return arr

    @staticmethod
    def _check_instructions(instructions, batch: int) -> list[str]:
        if isinstance(instructions, str) or len(instructions) != batch:
            raise ValueError(f"instructions must be a list of {batch} strings, got {type(instructions).__name__}")
        for i, text in enumerate(instructions):
            if not isinstance(text, str) or not text.strip():
                raise ValueError(f"instruction {i} must be a non-empty string, got {text!r}")
        return list(instructions)

    def read_instructions(self, instructions: list[str]) -> list[str]:
        """The instructions as the model reads them: rewritten by the checkpoint's vocabulary, if any.
        Words it cannot read are logged as a warning, once per instruction."""
        if self.vocabulary is None:
            return instructions
        out = []
        for text in instructions:
            read, unread = self.vocabulary.read(text)
            if unread and text not in self._warned_instructions:
                if len(self._warned_instructions) >= WARNED_INSTRUCTIONS_SIZE:  # bounded: a long run meets new ones
                    self._warned_instructions.clear()
                self._warned_instructions.add(text)
                log.warning("instruction %r: the predictor cannot read %s and scores it as %r",
                            text, " ".join(repr(w) for w in unread), read)
            out.append(read)
        return out

    # ----- encoding with caches ----------------------------------------------------------------------
    def _encode_images(self, images: np.ndarray) -> dict[str, torch.Tensor]:
        keys = [hashlib.blake2b(img.tobytes(), digest_size=16).hexdigest() for img in images]
        new = {k: i for i, k in enumerate(keys) if k not in self._image_cache}
        if new:
            out = self.image_encoder(torch.from_numpy(images[list(new.values())]).to(self.device))
            for j, k in enumerate(new):
                self._image_cache[k] = {name: v[j] for name, v in out.items()}
        for k in keys:
            self._image_cache.move_to_end(k)
        # stacked before the cache is trimmed: a batch may hold more distinct frames than it keeps
        encoded = {name: torch.stack([self._image_cache[k][name] for k in keys]) for name in IMAGE_FEATURES}
        while len(self._image_cache) > IMAGE_CACHE_SIZE:
            self._image_cache.popitem(last=False)
        return encoded

    def _trajectory_batch(self, trajectories: list[np.ndarray], cameras) -> tuple[torch.Tensor, torch.Tensor]:
        """Model inputs of trajectories already checked by ``validate_trajectory``."""
        cfg = self.model.cfg
        feats, lengths = [], []
        for i, traj in enumerate(trajectories):
            cam = None
            if cfg.camera_traj:
                k, e = cameras[i]
                cam = (np.asarray(k), np.asarray(e), self.image_size)
            feats.append(trajectory_features(traj, cfg.traj_resample, cam))
            lengths.append(len(traj))
        return torch.from_numpy(np.stack(feats)).to(self.device), torch.tensor(lengths, device=self.device)

    @torch.no_grad()
    def predict_proba(
        self,
        images,
        instructions: Sequence[str],
        trajectories,
        cameras: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
        start_images=None,
    ) -> np.ndarray:
        """p(success) (B,) float64.

        images: uint8 (B, H, W, 3) frames before manipulation; instructions: B strings;
        trajectories: B arrays (T_i, 8) (TCP xyz, quaternion wxyz, gripper opening; T may vary) or one
        (B, T, 8) array; cameras: B (intrinsics (3, 3), extrinsics (3, 4)) pairs, read only by a
        checkpoint that places the trajectory in the image; None: the fixed camera its training
        scenes were rendered with (the TMSP* tasks' base camera), from its metadata.
        start_images: like images, each episode's first frame from the same camera, before anything
        moved; read only by a checkpoint with a grounding head (``reads_start_frames``), which finds
        the destination there: after a failed chunk the arm often hides it. None: the frames' own.
        """
        logits, features = self.score_parts(images, instructions, trajectories, cameras, start_images)
        if self.head is not None:
            logits = self.head.logits(features)
        p = torch.sigmoid(torch.from_numpy(logits)).numpy()
        if not np.isfinite(p).all():
            raise FloatingPointError("the model returned a non-finite probability")
        return p

    @torch.no_grad()
    def score_parts(self, images, instructions: Sequence[str], trajectories,
                    cameras: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                    start_images=None) -> tuple[np.ndarray, np.ndarray | None]:
        """(the members' logit (B,) before any head, the head's inputs (B, F) or None without a head);
        arguments as ``predict_proba``. Fitting a head (``scripts/fit_head.py``) reads both."""
        images = self._check_images(images)
        batch = len(images)
        if start_images is not None:
            start_images = self._check_images(start_images)
            if start_images.shape != images.shape:
                raise ValueError(f"start_images must match images {images.shape}, got {start_images.shape}")
        instructions = self.read_instructions(self._check_instructions(instructions, batch))
        if len(trajectories) != batch:
            raise ValueError(f"expected {batch} trajectories (one per image), got {len(trajectories)}")
        if self.needs_camera or self.head is not None:
            if cameras is None:
                cameras = self._training_cameras(batch)
            if len(cameras) != batch:
                raise ValueError(f"expected {batch} cameras (intrinsics, extrinsics), one per image, got {len(cameras)}")
        img = self._encode_images(images)
        text, text_mask = self.text_encoder.encode(instructions)
        text, text_mask = text.to(self.device), text_mask.to(self.device)
        width = max(1, int(text_mask.sum(1).max()))
        text, text_mask = text[:, :width], text_mask[:, :width]
        checked = [validate_trajectory(t) for t in trajectories]
        traj, lengths = self._trajectory_batch(checked, cameras)
        inputs = dict(img_global=img["global"], img_high=img["high"], img_mid=img["mid"], img_fine=img["fine"],
                      img_rgb=img["rgb"], text=text, text_mask=text_mask, traj=traj, traj_len=lengths)
        mean_logit = torch.stack([model(inputs).double() / t for model, t in self.members]).mean(0)
        logits: np.ndarray = (mean_logit / self.temperature).cpu().numpy()
        if self.head is None:
            return logits, None
        assert cameras is not None  # set above whenever there is a head
        cams = [(np.asarray(k), np.asarray(e), self.image_size) for k, e in cameras]
        start_inputs = None
        if start_images is not None:
            start_img = self._encode_images(start_images)
            start_inputs = {**inputs, **{f"img_{k}": v for k, v in start_img.items()}}
        return logits, self.head.features(logits, inputs, checked, cams, start_inputs)


def _on(encoder, device: torch.device):
    """``encoder`` moved to ``device`` (a module; a wrapper around one, as tests pass, stays as given)."""
    return encoder.to(device) if isinstance(encoder, torch.nn.Module) else encoder


def _check_device(device: str | torch.device) -> torch.device:
    """``device`` as a torch device that this machine has; a clear ValueError otherwise."""
    try:
        checked = torch.device(device)
        torch.empty(0, device=checked)  # "cuda" on a machine without one fails here
    except (RuntimeError, AssertionError, TypeError) as error:
        raise ValueError(f"device must be a torch device this machine has (e.g. 'cpu', 'cuda'), got {device!r}: "
                         f"{error}") from None
    return checked


def _raise_per_failure(metadata: dict) -> float:
    """The checkpoint's ``raise_per_failure``: a finite number >= 0 (absent: 0)."""
    value = metadata.get("raise_per_failure", 0.0)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"checkpoint 'raise_per_failure' must be a finite number >= 0 (logit units), got {value!r}")
    return float(value)


def _check_members_agree(models) -> None:
    """Members share one trajectory batch: the same resampling and trajectory channels."""
    keys = {(m.cfg.traj_resample, m.cfg.camera_traj) for m in models}
    if len(keys) > 1:
        raise ValueError(f"ensemble members must share traj_resample and camera_traj, got {sorted(keys)}")


def read_head(folder: str | Path, name: str):
    """The grounding head ``folder/name`` (JSON) with its locator in ``folder/locator``."""
    from tmsp.head import HEAD_VERSION, GroundingHead
    from tmsp.locator import load_locator

    path = inside(folder, name, "the grounding head ('head' of ensemble.json)")
    meta = read_versioned_json(path, HEAD_VERSION, "grounding head")
    where = meta.get("locator", "locator")
    locator, _ = load_locator(inside(folder, where, f"{path}: 'locator'"))
    return GroundingHead.from_json(locator, meta)


def inside(folder: str | Path, name: object, what: str) -> Path:
    """``folder/name`` resolved (symlinks followed); ValueError unless it lies inside ``folder``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what} must name a path inside {folder}, got {name!r}")
    target = outside_folder(Path(folder), name)
    if target is not None:
        raise ValueError(f"{what} must lie inside {folder}, got {name!r} (it resolves to {target})")
    return (Path(folder) / name).resolve()


def read_ensemble(folder: str | Path) -> dict:
    """The checked contents of ``folder/ensemble.json``: ``members`` (folders relative to it, each a
    checkpoint), ``threshold``, and what else its writer recorded."""
    path = Path(folder) / ENSEMBLE_FILE
    meta = read_versioned_json(path, ENSEMBLE_VERSION, "ensemble")
    members = meta.get("members")
    if not isinstance(members, list) or len(members) < 2 or not all(isinstance(m, str) for m in members):
        raise ValueError(f"{path}: 'members' must list at least 2 checkpoint folders, got {members!r}")
    for m in members:
        inside(folder, m, f"{path}: each of 'members'")
    check_threshold(meta.get("threshold"), str(path))
    return meta


def check_threshold(value: object, where: str) -> float:
    """A checkpoint's decision threshold: a finite number in [0, 1]; ValueError naming ``where`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{where}: 'threshold' must be a number in [0, 1], got {value!r}")
    return float(value)
