"""Checks of one dataset shard (``tmsp.validate`` checks the manifest and the whole dataset):
its arrays' shapes, dtypes and values, its name and ``meta`` attributes against its contents, its
SHA-256 against the manifest's record; and the counts it holds, for the dataset's totals."""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tmsp.storage import (
    FORMAT_VERSION,
    TRAJ_DIM,
    TRAJ_KEYS,
    file_sha256,
    offsets_cut_samples,
    scene_numbers_sorted,
)

SPLITS = ("train", "val", "test")
MANIFEST = "manifest.json"
CHECKSUMS = "shard_sha256"  # manifest key: {shard name: SHA-256 hex of the file as written}
# What TMSPDataset reads: SPLIT-NAME.h5, a plain file name (no separator, no "..", nothing absolute)
SHARD_NAME = re.compile(r"^(?P<split>[a-z]+)-(?P<rest>[A-Za-z0-9_-]+)\.h5$")
SHARD_PATTERN = f"SPLIT-NAME.h5 (SPLIT in {SPLITS}, NAME of letters, digits, '-' and '_')"
SCENE_RANGE = re.compile(r"^(?P<first>\d+)-(?P<last>\d+)$")  # the collector's SPLIT-FIRST-LAST.h5
COUNT_KEYS = ("scenes", "samples", "success", "failure")
WITHOUT_PLAN = "scenes_without_plan"  # shard meta: seeds of scenes the collector skipped (their policy had no chunk)
SHARD_KEYS = (
    "frames", "intrinsics", "extrinsics", "scene_seed", "env_id", "family", "instruction",
    "scene_index", "label", "candidate", "mode",
) + tuple(k for key in TRAJ_KEYS for k in (key, f"{key}_offsets"))
SHARD_ATTRS = ("format_version", "num_scenes", "num_samples")
FRAME_BLOCK = 64  # scenes' frames read at a time


@dataclass(frozen=True)
class Problem:
    """One thing wrong, located by file name (a shard's, or ``manifest.json``)."""

    where: str
    what: str
    expected: Any = None
    got: Any = None

    def __str__(self) -> str:
        if self.expected is None and self.got is None:
            return f"{self.where}: {self.what}"
        return f"{self.where}: {self.what} (expected {self.expected}, got {self.got})"


@dataclass
class ShardCounts:
    """What one readable shard holds, to be summed and compared with the manifest."""

    split: str
    scenes: int = 0
    samples: int = 0
    success: int = 0
    per_family: Counter = field(default_factory=Counter)  # "family/success" -> n
    per_mode: Counter = field(default_factory=Counter)  # "mode/failure" -> n
    seeds: tuple[int, ...] = ()
    scenes_without_plan: int = 0  # scenes of the shard's range skipped by the collector (meta.scenes_without_plan)

    @property
    def failure(self) -> int:
        """Failed samples: samples minus successes."""
        return self.samples - self.success


@dataclass
class Expectations:
    """What every shard must agree on: from the manifest where it says, else what most shards have."""

    frame_shape: tuple[int, ...] | None = None  # (H, W, 3)
    action_dim: int | None = None
    candidates: int | None = None  # samples per scene


def expectations_from(manifest: dict[str, Any], root: Path) -> Expectations:
    """Frame size from ``env_kwargs.camera_size`` and samples per scene from ``config.candidates``;
    where the manifest does not say, the frame size and action width most shards have."""
    expect = Expectations()
    size: Any = (manifest.get("env_kwargs") or {}).get("camera_size")
    if is_count(size):
        expect.frame_shape = (size, size, 3)
    candidates = (manifest.get("config") or {}).get("candidates")
    if isinstance(candidates, list) and candidates:
        expect.candidates = len(candidates)
    frames, actions = _common_shapes(root, manifest["shards"])
    expect.frame_shape = expect.frame_shape or frames
    expect.action_dim = actions[0] if actions else None
    return expect


def _common_shapes(root: Path, names: list[str]) -> tuple[tuple[int, ...] | None, tuple[int, ...] | None]:
    """The most common frame shape (H, W, C) and action width (A,) among readable shards (headers only)."""
    frames: Counter = Counter()
    actions: Counter = Counter()
    for name in names:
        try:
            with h5py.File(root / name, "r") as f:
                frames[f["frames"].shape[1:]] += 1
                actions[f["actions"].shape[1:]] += 1
        except (OSError, RuntimeError, ValueError, KeyError, TypeError):
            continue  # reported by check_shard_contents
    return (frames.most_common(1)[0][0] if frames else None), (actions.most_common(1)[0][0] if actions else None)


# ----- one shard -------------------------------------------------------------------------------
def check_shard_contents(path: Path, expect: Expectations) -> tuple[ShardCounts | None, list[Problem]]:
    """Counts of a shard and its problems; counts are None where the shard cannot be read."""
    name = path.name
    try:
        with h5py.File(path, "r") as f:
            lacking = _lacking(f, name)
            if lacking:
                return None, lacking
            counts, problems = _check_arrays(f, name, expect)
            counts.scenes_without_plan = _without_plan(f)
            in_range = counts.scenes + counts.scenes_without_plan
            return counts, _check_marks(f, name) + problems + _check_name(f, name, in_range)
    except (OSError, RuntimeError, ValueError, KeyError, TypeError) as error:
        return None, [Problem(name, "not a readable HDF5 shard (truncated or corrupt?)", "a complete shard", short_error(error))]


def check_checksum(path: Path, expected: str) -> tuple[str, list[Problem]]:
    """The SHA-256 of ``path``, and a problem if it is not the ``expected`` one the manifest recorded."""
    got = file_sha256(path)
    if got == expected:
        return got, []
    return got, [Problem(path.name, "SHA-256 differs from the manifest's: the file changed after it was written",
                         f"{expected[:12]}...", f"{got[:12]}...")]


def _lacking(f: h5py.File, name: str) -> list[Problem]:
    """Datasets or attributes write_shard writes that the file lacks (then nothing else is checked)."""
    problems = []
    lacking = [k for k in SHARD_KEYS if k not in f]
    if lacking:
        problems.append(Problem(name, "lacks datasets", "all of write_shard's datasets", f"missing {lacking[:6]}"))
    lacking_attrs = [k for k in SHARD_ATTRS if k not in f.attrs]
    if lacking_attrs:
        problems.append(Problem(name, "lacks attributes", list(SHARD_ATTRS), f"missing {lacking_attrs}"))
    return problems


def _check_marks(f: h5py.File, name: str) -> list[Problem]:
    """The 'complete' mark write_shard sets last, and a format version this code reads."""
    problems = []
    if not f.attrs.get("complete", False):
        problems.append(Problem(name, "incomplete: no 'complete' mark (written partly?)"))
    version = f.attrs.get("format_version")
    if version is not None and int(version) > FORMAT_VERSION:
        problems.append(Problem(name, "format version is newer than this code", f"<= {FORMAT_VERSION}", int(version)))
    return problems


def _check_arrays(f: h5py.File, name: str, expect: Expectations) -> tuple[ShardCounts, list[Problem]]:
    n_scenes, n_samples = len(f["frames"]), len(f["label"])
    problems = [
        Problem(name, f"attribute {key} disagrees with the arrays", len(f[ds]), int(f.attrs[key]))
        for key, ds in (("num_scenes", "frames"), ("num_samples", "label"))
        if int(f.attrs[key]) != len(f[ds])
    ]
    problems += _check_scene_arrays(f, name, n_scenes, expect)
    problems += _check_sample_arrays(f, name, n_samples, n_scenes, expect)
    problems += _check_trajectories(f, name, n_samples, expect)
    problems += _check_optional(f, name, n_scenes, n_samples, expect)
    return _count(f, name), problems


def _check_optional(f: h5py.File, name: str, n_scenes: int, n_samples: int, expect: Expectations) -> list[Problem]:
    """The arrays a filter's decision log adds, where present: start frames like the frames, an
    episode seed per scene, a p per sample (NaN where the candidate was not scored, else in [0, 1])."""
    frame = expect.frame_shape if expect.frame_shape and len(expect.frame_shape) == 3 else (None, None, 3)
    problems = []
    for key, shape, dtype in (("start_frames", (n_scenes, *frame), "uint8"), ("episode_seed", (n_scenes,), "int"),
                              ("p_success", (n_samples,), "float64")):
        if key in f:
            problems += _check_array(f, name, key, shape, dtype)
    if "p_success" in f and not problems:
        p = f["p_success"][()]
        if np.any((p < 0) | (p > 1)):
            problems.append(Problem(name, "p_success holds values outside [0, 1]", "NaN or [0, 1]",
                                    float(p[(p < 0) | (p > 1)][0])))
    return problems


def _check_scene_arrays(f: h5py.File, name: str, n: int, expect: Expectations) -> list[Problem]:
    frame = expect.frame_shape if expect.frame_shape and len(expect.frame_shape) == 3 else (None, None, 3)
    problems = _check_array(f, name, "frames", (n, *frame), "uint8")
    problems += _check_array(f, name, "intrinsics", (n, 3, 3), "float32", finite=True)
    problems += _check_array(f, name, "extrinsics", (n, 3, 4), "float32", finite=True)
    problems += _check_array(f, name, "scene_seed", (n,), "int")
    for key in ("env_id", "family", "instruction"):
        problems += _check_array(f, name, key, (n,), "str")
    if not problems:
        for i in range(0, n, FRAME_BLOCK):  # every byte read once, so a cut-short file shows here
            f["frames"][i : i + FRAME_BLOCK]
    return problems


def _check_sample_arrays(f: h5py.File, name: str, n: int, n_scenes: int, expect: Expectations) -> list[Problem]:
    problems = _check_array(f, name, "label", (n,), "label")
    problems += _check_array(f, name, "candidate", (n,), "int")
    problems += _check_array(f, name, "mode", (n,), "str")
    problems += _check_array(f, name, "scene_index", (n,), "int")
    if problems:
        return problems
    scene_index = f["scene_index"][()]
    if not scene_numbers_sorted(scene_index, n_scenes):
        return [Problem(name, "scene_index is not sorted scene numbers", f"non-decreasing in [0, {n_scenes})",
                        f"range [{scene_index.min()}, {scene_index.max()}]")]
    per_scene = np.bincount(scene_index, minlength=n_scenes)
    if expect.candidates is not None and np.any(per_scene != expect.candidates):
        bad = int(np.flatnonzero(per_scene != expect.candidates)[0])
        problems.append(Problem(name, f"scene {bad} has the wrong number of candidates", expect.candidates,
                                int(per_scene[bad])))
    elif np.any(per_scene == 0):
        problems.append(Problem(name, "a scene has no samples", ">= 1 per scene", f"scene {int(np.argmin(per_scene))}: 0"))
    return problems


def _check_trajectories(f: h5py.File, name: str, n: int, expect: Expectations) -> list[Problem]:
    problems = []
    for key, dim in (("planned", TRAJ_DIM), ("executed", TRAJ_DIM), ("actions", expect.action_dim)):
        problems += _check_array(f, name, f"{key}_offsets", (n + 1,), "int")
        problems += _check_array(f, name, key, (None, dim), "float32", finite=True)
    if problems:
        return problems
    offsets = f["planned_offsets"][()]
    if not offsets_cut_samples(offsets, len(f["planned"])):
        return [Problem(name, "planned_offsets do not cut planned into samples of T >= 1",
                        f"0 = offsets[0] < ... < offsets[-1] = {len(f['planned'])}",
                        f"offsets[0] = {offsets[0]}, offsets[-1] = {offsets[-1]}, min T = {np.diff(offsets).min(initial=n)}")]
    for key in ("executed", "actions"):
        if not np.array_equal(f[f"{key}_offsets"][()], offsets):
            problems.append(Problem(name, f"{key} lengths differ from planned's", "the same T per sample",
                                    f"{key}_offsets != planned_offsets"))
    return problems


def _check_array(f: h5py.File, name: str, key: str, shape: tuple, dtype: str, finite: bool = False) -> list[Problem]:
    """Shape (None: any size), dtype ("uint8", "float32", "int", "str", "label") and values of ``f[key]``."""
    ds = f[key]
    if not _shape_ok(ds.shape, shape) or not _dtype_ok(ds, dtype):
        return [Problem(name, f"{key} has the wrong shape or dtype", f"{_fmt_shape(shape)} {dtype}",
                        f"{ds.shape} {_dtype_name(ds)}")]
    if finite:
        bad = int(np.count_nonzero(~np.isfinite(ds[()])))
        if bad:
            return [Problem(name, f"{key} holds NaN or inf", "finite values", f"{bad} non-finite")]
    if dtype == "label" and ds.dtype.kind != "b":
        values = np.unique(ds[()])
        if not np.isin(values, (0, 1)).all():
            return [Problem(name, "label holds values other than 0 and 1", "bool or 0/1", values[:5].tolist())]
    return []


def _without_plan(f: h5py.File) -> int:
    """How many seeds the shard's ``meta`` lists as skipped for want of a plan (0 where it lists none)."""
    try:
        meta = json.loads(f.attrs.get("meta", "{}"))
    except (json.JSONDecodeError, TypeError):
        return 0  # reported by _check_name
    seeds = meta.get(WITHOUT_PLAN) if isinstance(meta, dict) else None
    return len(seeds) if isinstance(seeds, list) else 0


def _check_name(f: h5py.File, name: str, n_scenes: int) -> list[Problem]:
    """The collector's name (SPLIT-FIRST-LAST.h5) and the shard's own ``meta`` attribute against the
    contents (``n_scenes``: those stored and those skipped); other names TMSPDataset reads
    (SPLIT-NAME.h5) are not checked further."""
    match = SHARD_NAME.match(name)
    scenes = SCENE_RANGE.match(match["rest"]) if match else None
    if scenes is None:
        return []
    assert match is not None  # scenes is only matched where the name matched
    problems = []
    first, last = int(scenes["first"]), int(scenes["last"])
    if last - first + 1 != n_scenes:
        problems.append(Problem(name, "scene count differs from the name's range", last - first + 1, n_scenes))
    try:
        meta = json.loads(f.attrs.get("meta", "{}"))
    except (json.JSONDecodeError, TypeError) as error:
        return problems + [Problem(name, "attribute meta is not JSON", "a JSON object", short_error(error))]
    for key, want in (("split", match["split"]), ("first", first), ("count", last - first + 1)):
        if isinstance(meta, dict) and key in meta and meta[key] != want:
            problems.append(Problem(name, f"meta.{key} disagrees with the file name", want, meta[key]))
    return problems


def _count(f: h5py.File, name: str) -> ShardCounts:
    counts = ShardCounts(split=split_of(name) or "?", scenes=len(f["frames"]), samples=len(f["label"]))
    labels = f["label"][()].astype(bool).reshape(-1)
    counts.success = int(labels.sum())
    counts.seeds = tuple(int(s) for s in np.asarray(f["scene_seed"][()]).reshape(-1))
    outcome = np.where(labels, "success", "failure")
    families, modes = _strings(f["family"]), _strings(f["mode"])
    scene_index = f["scene_index"][()]
    in_range = len(scene_index) == len(labels) and np.all((scene_index >= 0) & (scene_index < counts.scenes))
    if len(families) == counts.scenes and in_range:
        counts.per_family.update(f"{families[i]}/{o}" for i, o in zip(scene_index, outcome))
    if len(modes) == len(labels):
        counts.per_mode.update(f"{m}/{o}" for m, o in zip(modes, outcome))
    return counts


# ----- small helpers ---------------------------------------------------------------------------
def split_of(name: str) -> str | None:
    """The split a shard's file name puts it in (as TMSPDataset reads it), or None for no shard name."""
    match = SHARD_NAME.match(name)
    return match["split"] if match and match["split"] in SPLITS else None


def _strings(ds) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in ds[()]]


def plural(n: int, word: str) -> str:
    """``n`` and ``word``, with an s unless n is 1."""
    return f"{n} {word}" + ("" if n == 1 else "s")


def is_count(v: Any) -> bool:
    """Whether a JSON value is a count: an int >= 0 (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _shape_ok(got: tuple, want: tuple) -> bool:
    return len(got) == len(want) and all(w is None or g == w for g, w in zip(got, want))


def _fmt_shape(shape: tuple) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _dtype_ok(ds, want: str) -> bool:
    if want == "str":
        return h5py.check_string_dtype(ds.dtype) is not None
    if want == "int":
        return ds.dtype.kind in "iu"
    if want == "label":
        return ds.dtype.kind in "biu"
    return ds.dtype == np.dtype(want)


def _dtype_name(ds) -> str:
    return "str" if h5py.check_string_dtype(ds.dtype) is not None else str(ds.dtype)


def type_name(v: Any) -> str:
    """A JSON value's type for a problem's "got" ("missing" for None)."""
    return "missing" if v is None else type(v).__name__


def short_error(error: BaseException, limit: int = 160) -> str:
    """An exception's type and message, cut to ``limit`` characters."""
    text = f"{type(error).__name__}: {error}"
    return text if len(text) <= limit else text[: limit - 3] + "..."
