"""The dataset format: HDF5 shards of scenes, each scene one frame and several labelled candidates.

A shard holds whole scenes (one pre-manipulation frame, its camera, the instruction) and, per scene,
K candidate trajectories with success labels. A filter's decision log adds optional arrays, read
where present (None where absent): ``start_frames`` and ``episode_seed`` per scene, ``p_success``
per sample. Variable-length trajectories are concatenated with offsets, so a round trip is exact.
Shards are written to a temporary name and renamed, so a file with the final name is always
complete. Every reader checks a shard's layout first (``check_shard``: one row per scene or sample
in every array, offsets that cut the flat arrays into samples, scene numbers in range and in
order), so a crafted or damaged file is refused rather than sliced into wrong samples.
``file_sha256`` gives the checksum a manifest records per shard, so a file changed after it was
written is found (``tmsp.validate``, ``tmsp.data``).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT_VERSION = 1
TRAJ_DIM = 8
_STR = h5py.string_dtype(encoding="utf-8")
SHA256_HEX = re.compile(r"^[0-9a-f]{64}$")  # what hashlib's hexdigest() writes
HASH_BLOCK = 1 << 20  # bytes read at a time: memory stays flat for a shard of any size
TRAJ_KEYS = ("planned", "executed", "actions")  # each stored flat, cut into samples by KEY_offsets
SCENE_ARRAYS = ("frames", "intrinsics", "extrinsics", "scene_seed", "env_id", "family", "instruction",
                "start_frames", "episode_seed")  # one row per scene (the last two optional)
SAMPLE_ARRAYS = ("scene_index", "label", "candidate", "mode", "p_success")  # one row per sample (p optional)


@dataclass
class SampleRecord:
    """One candidate chunk executed from the scene's snapshot."""

    planned: np.ndarray  # (T, 8) float32, planned TCP trajectory
    executed: np.ndarray  # (T, 8) float32, TCP states reached after each action
    actions: np.ndarray  # (T, A) float32, controller actions
    label: bool
    mode: str
    candidate: int
    p_success: float | None = None  # the predictor's p when the sample is a filter's decision (NaN: not scored)


@dataclass
class SceneRecord:
    """One seeded scene: what the camera saw before manipulation, and the candidates tried."""

    seed: int
    env_id: str
    family: str
    instruction: str
    frame: np.ndarray  # (H, W, 3) uint8
    intrinsics: np.ndarray  # (3, 3) float32, OpenCV convention
    extrinsics: np.ndarray  # (3, 4) float32, world -> camera, OpenCV convention
    samples: list[SampleRecord] = field(default_factory=list)
    # A filter's decision logs (tmsp_gym.decision_log) also keep the episode's start frame, which the
    # predictor read as its start image, (H, W, 3) uint8, and the seed the episode was reset with.
    start_frame: np.ndarray | None = None
    episode_seed: int | None = None


def _concat(arrays: list[np.ndarray], dim: int) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(a) for a in arrays])
    flat = np.concatenate(arrays, axis=0) if arrays else np.zeros((0, dim), np.float32)
    return flat.astype(np.float32), offsets


def _split(flat: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    return [flat[offsets[i] : offsets[i + 1]] for i in range(len(offsets) - 1)]


def write_shard(path: str | Path, scenes: list[SceneRecord], attrs: dict[str, Any] | None = None) -> Path:
    """Write ``scenes`` to ``path`` atomically (temporary file, synced, renamed, folder synced)."""
    path = Path(path)
    if not scenes:
        raise ValueError("a shard needs at least one scene")
    samples = [(i, s) for i, scene in enumerate(scenes) for s in scene.samples]
    optional = _optional_arrays(scenes, [s for _, s in samples])
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["meta"] = json.dumps(attrs or {})
        f["frames"] = np.stack([s.frame for s in scenes]).astype(np.uint8)
        f["intrinsics"] = np.stack([s.intrinsics for s in scenes]).astype(np.float32)
        f["extrinsics"] = np.stack([s.extrinsics for s in scenes]).astype(np.float32)
        f["scene_seed"] = np.array([s.seed for s in scenes], dtype=np.int64)
        f.create_dataset("env_id", data=[s.env_id for s in scenes], dtype=_STR)
        f.create_dataset("family", data=[s.family for s in scenes], dtype=_STR)
        f.create_dataset("instruction", data=[s.instruction for s in scenes], dtype=_STR)
        f["scene_index"] = np.array([i for i, _ in samples], dtype=np.int32)
        f["label"] = np.array([s.label for _, s in samples], dtype=bool)
        f["candidate"] = np.array([s.candidate for _, s in samples], dtype=np.int32)
        f.create_dataset("mode", data=[s.mode for _, s in samples], dtype=_STR)
        for key in TRAJ_KEYS:
            arrays = [getattr(s, key) for _, s in samples]
            flat, offsets = _concat(arrays, arrays[0].shape[1] if arrays else TRAJ_DIM)
            f[key] = flat
            f[f"{key}_offsets"] = offsets
        for key, array in optional.items():
            f[key] = array
        f.attrs["num_scenes"] = len(scenes)
        f.attrs["num_samples"] = len(samples)
        f.attrs["complete"] = True  # written last: a file without it was cut short
    replace_synced(tmp, path)
    return path


def _optional_arrays(scenes: list[SceneRecord], samples: list[SampleRecord]) -> dict[str, np.ndarray]:
    """The optional arrays (start frames, episode seeds, p) that every scene (sample) has; ValueError
    when only some have one."""
    columns: dict[str, list[Any]] = dict(start_frames=[s.start_frame for s in scenes],
                                         episode_seed=[s.episode_seed for s in scenes],
                                         p_success=[s.p_success for s in samples])
    dtypes = dict(start_frames=np.uint8, episode_seed=np.int64, p_success=np.float64)
    out = {}
    for key, values in columns.items():
        given = [v is not None for v in values]
        if any(given) and not all(given):
            raise ValueError(f"{key}: {sum(given)} of {len(values)} records have one; give it for all or none")
        if values and all(given):
            out[key] = np.stack([np.asarray(v) for v in values]).astype(dtypes[key])
    return out


def _strings(ds) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in ds[()]]


def read_shard(path: str | Path) -> list[SceneRecord]:
    """Read a shard written by ``write_shard``; raises ValueError if it is not a complete shard."""
    check_shard(path)
    with h5py.File(path, "r") as f:
        scenes = [
            SceneRecord(int(seed), env_id, family, instr, frame, k, e)
            for seed, env_id, family, instr, frame, k, e in zip(
                f["scene_seed"][()],
                _strings(f["env_id"]),
                _strings(f["family"]),
                _strings(f["instruction"]),
                f["frames"][()],
                f["intrinsics"][()],
                f["extrinsics"][()],
            )
        ]
        parts = {key: _split(f[key][()], f[f"{key}_offsets"][()]) for key in TRAJ_KEYS}
        p = f["p_success"][()] if "p_success" in f else None
        for j, (si, label, cand, mode) in enumerate(
            zip(f["scene_index"][()], f["label"][()], f["candidate"][()], _strings(f["mode"]))
        ):
            scenes[si].samples.append(
                SampleRecord(
                    parts["planned"][j], parts["executed"][j], parts["actions"][j], bool(label), mode, int(cand),
                    None if p is None else float(p[j]),
                )
            )
        for key, name in (("start_frames", "start_frame"), ("episode_seed", "episode_seed")):
            if key in f:
                for scene, value in zip(scenes, f[key][()]):
                    setattr(scene, name, int(value) if key == "episode_seed" else value)
    return scenes


def shard_labels(path: str | Path) -> dict[str, Any]:
    """The counts a manifest needs, without reading frames or trajectories: the number of scenes and,
    per sample, its scene's family, its label and its mode."""
    check_shard(path)
    with h5py.File(path, "r") as f:
        family = _strings(f["family"])
        return dict(
            scenes=len(family),
            family=[family[i] for i in f["scene_index"][()]],
            label=[bool(v) for v in f["label"][()]],
            mode=_strings(f["mode"]),
        )


def shard_scene_seeds(path: str | Path) -> np.ndarray:
    """(S,) int64 seeds of a shard's scenes, in ``read_shard``'s order, without reading frames."""
    check_shard(path)
    with h5py.File(path, "r") as f:
        return f["scene_seed"][()].astype(np.int64)


def shard_episodes(path: str | Path) -> list[tuple[str, int]]:
    """(env id, episode seed) of a shard's scenes in ``read_shard``'s order, without reading frames;
    a shard without episode seeds (a collected one: each scene its own episode) gives its scene seeds."""
    check_shard(path)
    with h5py.File(path, "r") as f:
        seeds = f["episode_seed"][()] if "episode_seed" in f else f["scene_seed"][()]
        return [(env_id, int(s)) for env_id, s in zip(_strings(f["env_id"]), seeds)]


def shard_meta(path: str | Path) -> dict[str, Any]:
    """The JSON metadata stored in a shard's ``meta`` attribute ({} if absent)."""
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs.get("meta", "{}"))


def check_shard(path: str | Path) -> int:
    """Number of samples in a complete shard whose layout can be read (see ``_check_layout``);
    ValueError naming the problem otherwise."""
    try:
        with h5py.File(path, "r") as f:
            if not f.attrs.get("complete", False):
                raise ValueError(f"{path}: shard is incomplete (no 'complete' mark)")
            if int(f.attrs["format_version"]) > FORMAT_VERSION:
                raise ValueError(f"{path}: format version {f.attrs['format_version']} is newer than {FORMAT_VERSION}")
            n = int(f.attrs["num_samples"])
            if len(f["label"]) != n or len(f["planned_offsets"]) != n + 1:
                raise ValueError(f"{path}: {n} samples announced, arrays disagree")
            _check_layout(f, path, int(f.attrs["num_scenes"]), n)
            return n
    except (OSError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a readable shard ({error})") from error


def _check_layout(f: h5py.File, path: str | Path, n_scenes: int, n_samples: int) -> None:
    """What ``read_shard`` slices by must fit what it slices: ValueError naming the array otherwise."""
    for keys, n, per in ((SCENE_ARRAYS, n_scenes, "scene"), (SAMPLE_ARRAYS, n_samples, "sample")):
        for key in keys:
            if key in f and len(f[key]) != n:
                raise ValueError(f"{path}: {key} holds {len(f[key])} rows, expected one per {per} ({n})")
    planned = f["planned_offsets"][()]
    for key in TRAJ_KEYS:
        offsets, rows = f[f"{key}_offsets"][()], len(f[key])
        if len(offsets) != n_samples + 1 or not offsets_cut_samples(offsets, rows):
            raise ValueError(f"{path}: {key}_offsets do not cut {key} ({rows} rows) into {n_samples} samples "
                             f"of T >= 1 (expected 0 = offsets[0] < ... < offsets[-1] = {rows}, got "
                             f"{len(offsets)} offsets from {offsets[:1].tolist()} to {offsets[-1:].tolist()})")
        if not np.array_equal(offsets, planned):
            raise ValueError(f"{path}: {key} lengths differ from planned's ({key}_offsets != planned_offsets)")
    scene_index = f["scene_index"][()]
    if not scene_numbers_sorted(scene_index, n_scenes):
        raise ValueError(f"{path}: scene_index is not sorted scene numbers (expected non-decreasing in "
                         f"[0, {n_scenes}), got range [{scene_index.min()}, {scene_index.max()}])")


def offsets_cut_samples(offsets: np.ndarray, rows: int) -> bool:
    """Whether ``offsets`` cut a flat array of ``rows`` rows into samples of T >= 1:
    0 = offsets[0] < offsets[1] < ... < offsets[-1] = rows."""
    return len(offsets) > 0 and offsets[0] == 0 and offsets[-1] == rows and bool(np.all(np.diff(offsets) >= 1))


def scene_numbers_sorted(scene_index: np.ndarray, n_scenes: int) -> bool:
    """Whether every sample's scene number is a scene of the shard, in order (non-decreasing in [0, n_scenes))."""
    if len(scene_index) == 0:
        return True
    return bool(scene_index.min() >= 0 and scene_index.max() < n_scenes and np.all(np.diff(scene_index) >= 0))


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write ``data`` as sorted, indented JSON via a temporary file and rename; return ``path``.
    The file and then its folder are synced, so a power cut leaves the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    replace_synced(tmp, path)
    return path


def replace_synced(tmp: str | Path, path: str | Path) -> None:
    """Rename the written file or folder ``tmp`` to ``path``: ``tmp`` is synced first, the folder
    holding both after, so a power cut leaves the old ``path`` or the new one, never an empty one."""
    fsync_path(tmp)
    os.replace(tmp, path)
    fsync_path(Path(path).parent)


def fsync_path(path: str | Path) -> None:
    """Flush a file's bytes, or a folder's entries, to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of the bytes of ``path``, as 64 lowercase hex digits; read in blocks of ``HASH_BLOCK``."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(HASH_BLOCK), b""):
            digest.update(block)
    return digest.hexdigest()


def outside_folder(root: Path, name: str) -> Path | None:
    """Where ``root/name`` resolves (symlinks followed) when that is outside ``root``; None when inside."""
    target = (root / name).resolve()
    return None if target.is_relative_to(root.resolve()) else target
