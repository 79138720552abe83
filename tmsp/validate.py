"""Check a collected dataset folder without trusting it: the manifest, every shard, and their agreement.

``validate_dataset(root)`` reads one shard at a time (memory stays at one shard's size), writes
nothing, and returns a plain dict: ``ok``, ``problems`` (each where / what / expected / got, printed
as ``where: what (expected X, got Y)``), per-shard counts, problems and SHA-256, the counts per
split, and how many shards had a checksum to verify. ``record_checksums(root)`` writes the checksums
into the manifest of a dataset collected before the collector recorded them, if it validates.

Found: a manifest that is missing, not JSON or of the wrong shape; shards it lists that are not on
disk; ``.h5`` files on disk it does not list, and leftover ``.tmp`` files of interrupted writes;
shards that are truncated, corrupt or incomplete; arrays of the wrong shape or dtype (frames
(H, W, 3) uint8, planned / executed (T, 8) float32 finite, actions (T, A) float32 finite, labels
bool or 0/1, offsets that do not cut the flat arrays into samples); a frame size or action width
that differs between shards; scenes with another number of candidates than ``config.candidates``;
shard names and ``meta`` attributes that disagree with the contents; scene seeds used twice (a
copied shard, or a scene in two splits); counts per split (scenes, samples, successes,
failures), per task family and per failure mode that differ from the manifest's; and shards whose
SHA-256 differs from the one the manifest records (``shard_sha256``): a file changed after it was
written, such as a flipped pixel byte, which no other check can see.

Limit: a manifest without checksums (a dataset collected before they were recorded) is still
valid; then a flipped byte inside raw array data is found only where it makes a value invalid (a
NaN trajectory, a label that is not 0/1, offsets out of order), and the summary says how many
shards went unverified.
"""

from __future__ import annotations

import json
import re
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tmsp.storage import FORMAT_VERSION, SHA256_HEX, TRAJ_DIM, file_sha256, write_json_atomic

SPLITS = ("train", "val", "test")
MANIFEST = "manifest.json"
CHECKSUMS = "shard_sha256"  # manifest key: {shard name: SHA-256 hex of the file as written}
SHARD_NAME = re.compile(r"^(?P<split>[a-z]+)-(?P<rest>[^/]+)\.h5$")  # what TMSPDataset reads: SPLIT-*.h5
SCENE_RANGE = re.compile(r"^(?P<first>\d+)-(?P<last>\d+)$")  # the collector's SPLIT-FIRST-LAST.h5
COUNT_KEYS = ("scenes", "samples", "success", "failure")
TRAJ_KEYS = ("planned", "executed", "actions")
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


# ----- the manifest ----------------------------------------------------------------------------
def load_manifest_checked(root: Path) -> tuple[dict[str, Any] | None, list[Problem]]:
    """The manifest, or None where it cannot be used at all; and what is wrong with its shape."""
    path = root / MANIFEST
    if not path.is_file():
        return None, [Problem(MANIFEST, "missing", "a manifest written by collect_dataset.py", "no such file")]
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        return None, [Problem(MANIFEST, "not valid JSON", "a JSON object", _short(error))]
    if not isinstance(manifest, dict):
        return None, [Problem(MANIFEST, "not a JSON object", "an object", type(manifest).__name__)]
    problems = _check_shard_list(manifest, "shards") + _check_splits(manifest)
    if "missing_shards" in manifest:
        problems += _check_shard_list(manifest, "missing_shards")
    if problems:
        return None, problems
    return manifest, _check_manifest_fields(manifest)


def _check_shard_list(manifest: dict[str, Any], key: str) -> list[Problem]:
    names = manifest.get(key)
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return [Problem(MANIFEST, f"'{key}' is not a list of file names", "a list of str", _type_of(names))]
    problems = []
    repeated = sorted(n for n, c in Counter(names).items() if c > 1)
    if repeated:
        problems.append(Problem(MANIFEST, f"'{key}' repeats shards", "each name once", repeated[:5]))
    for name in names:
        if split_of(name) is None:
            problems.append(Problem(MANIFEST, f"'{key}' holds a name that is not a shard's",
                                    f"SPLIT-*.h5 with SPLIT in {SPLITS}", name))
    return problems


def _check_splits(manifest: dict[str, Any]) -> list[Problem]:
    splits = manifest.get("splits")
    if not isinstance(splits, dict):
        return [Problem(MANIFEST, "'splits' is not an object", "{split: {samples: n, ...}}", _type_of(splits))]
    problems = []
    for split, counts in splits.items():
        if split not in SPLITS:
            problems.append(Problem(MANIFEST, "'splits' names an unknown split", f"one of {SPLITS}", split))
        elif not isinstance(counts, dict) or not all(_is_count(v) for v in counts.values()):
            problems.append(Problem(MANIFEST, f"splits.{split} is not an object of counts",
                                    "{name: int >= 0}", counts))
    return problems


def _check_manifest_fields(manifest: dict[str, Any]) -> list[Problem]:
    """The optional fields collect's ``write_manifest`` adds, where present."""
    problems = []
    if manifest.get("format", "tmsp-shards") != "tmsp-shards":
        problems.append(Problem(MANIFEST, "unknown format", "'tmsp-shards'", repr(manifest["format"])))
    version = manifest.get("format_version", FORMAT_VERSION)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        problems.append(Problem(MANIFEST, "unsupported format_version", f"an int <= {FORMAT_VERSION}", repr(version)))
    missing = manifest.get("missing_shards", [])
    both = sorted(set(missing) & set(manifest["shards"]))
    if both:
        problems.append(Problem(MANIFEST, "shards listed both as present and as missing", "disjoint lists", both[:5]))
    if "complete" in manifest and manifest["complete"] != (not missing):
        problems.append(Problem(MANIFEST, "'complete' disagrees with 'missing_shards'",
                                f"complete={not missing} with {len(missing)} missing", f"complete={manifest['complete']!r}"))
    for split, counts in manifest["splits"].items():
        if {"samples", "success", "failure"} <= set(counts) and counts["success"] + counts["failure"] != counts["samples"]:
            problems.append(Problem(MANIFEST, f"splits.{split}: success + failure != samples", counts["samples"],
                                    counts["success"] + counts["failure"]))
    return problems + _check_checksum_field(manifest)


def _check_checksum_field(manifest: dict[str, Any]) -> list[Problem]:
    """``shard_sha256``, where present: an object of SHA-256 hex digests, for listed shards only."""
    if CHECKSUMS not in manifest:
        return []
    recorded = manifest[CHECKSUMS]
    if not isinstance(recorded, dict):
        return [Problem(MANIFEST, f"'{CHECKSUMS}' is not an object", "{shard name: sha256 hex}", _type_of(recorded))]
    problems = []
    unlisted = sorted(set(recorded) - set(manifest["shards"]))
    if unlisted:
        problems.append(Problem(MANIFEST, f"'{CHECKSUMS}' has checksums of shards not in 'shards'",
                                "listed shards only", unlisted[:5]))
    malformed = [n for n, h in recorded.items() if not (isinstance(h, str) and SHA256_HEX.match(h))]
    if malformed:
        problems.append(Problem(MANIFEST, f"'{CHECKSUMS}' holds values that are not SHA-256 hex digests",
                                "64 lowercase hex digits", f"{len(malformed)}, e.g. {malformed[0]}: {recorded[malformed[0]]!r:.80}"))
    return problems


def recorded_checksums(manifest: dict[str, Any]) -> dict[str, str]:
    """The well-formed checksums the manifest records for its listed shards (the rest are reported by
    ``load_manifest_checked`` and not verified)."""
    recorded = manifest.get(CHECKSUMS)
    if not isinstance(recorded, dict):
        return {}
    return {n: recorded[n] for n in manifest["shards"]
            if isinstance(recorded.get(n), str) and SHA256_HEX.match(recorded[n])}


def expectations_from(manifest: dict[str, Any], root: Path) -> Expectations:
    """Frame size from ``env_kwargs.camera_size`` and samples per scene from ``config.candidates``;
    where the manifest does not say, the frame size and action width most shards have."""
    expect = Expectations()
    size: Any = (manifest.get("env_kwargs") or {}).get("camera_size")
    if _is_count(size):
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


# ----- files on disk ---------------------------------------------------------------------------
def check_files(root: Path, manifest: dict[str, Any], allow_incomplete: bool = False) -> list[Problem]:
    """Listed shards missing on disk, shards on disk the manifest does not list, leftover .tmp files.

    ``allow_incomplete``: a collection running or killed may hold a shard finished after the manifest
    was last written, and the .tmp file of the shard it was writing (a resume redoes it): not problems."""
    listed, missing = set(manifest["shards"]), set(manifest.get("missing_shards", []))
    problems = [Problem(n, "listed in manifest.json but missing on disk") for n in manifest["shards"]
                if not (root / n).is_file()]
    for path in sorted(root.glob("*.h5")):
        if path.name in missing and not allow_incomplete:
            problems.append(Problem(path.name, "on disk but listed in manifest.json as missing (stale manifest?)"))
        elif path.name not in listed and path.name not in missing:
            problems.append(Problem(path.name, "on disk but not listed in manifest.json"))
    if not allow_incomplete:
        problems += [Problem(p.name, "leftover temporary file of an interrupted write") for p in sorted(root.glob("*.tmp"))]
    return problems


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
            return counts, _check_marks(f, name) + problems + _check_name(f, name, counts.scenes)
    except (OSError, RuntimeError, ValueError, KeyError, TypeError) as error:
        return None, [Problem(name, "not a readable HDF5 shard (truncated or corrupt?)", "a complete shard", _short(error))]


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
    return _count(f, name), problems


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
    if n and (scene_index.min() < 0 or scene_index.max() >= n_scenes or np.any(np.diff(scene_index) < 0)):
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
    if offsets[0] != 0 or offsets[-1] != len(f["planned"]) or np.any(np.diff(offsets) < 1):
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


def _check_name(f: h5py.File, name: str, n_scenes: int) -> list[Problem]:
    """The collector's name (SPLIT-FIRST-LAST.h5) and the shard's own ``meta`` attribute against the
    contents; other names TMSPDataset reads (SPLIT-*.h5) are not checked further."""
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
        return problems + [Problem(name, "attribute meta is not JSON", "a JSON object", _short(error))]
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


# ----- the whole dataset -----------------------------------------------------------------------
def check_counts(manifest: dict[str, Any], counts: dict[str, ShardCounts], unreadable: set[str]) -> list[Problem]:
    """Counts per split, family and mode against the manifest's (splits with an unreadable shard are
    skipped there: their shard's problem is already reported)."""
    problems = []
    broken = {split_of(n) for n in unreadable}
    totals = split_totals(counts)
    for split, claimed in manifest["splits"].items():
        if split in broken:
            continue
        for key in COUNT_KEYS:
            if key in claimed and claimed[key] != totals.get(split, {}).get(key, 0):
                problems.append(Problem(MANIFEST, f"splits.{split}.{key} differs from the shards' count",
                                        claimed[key], totals.get(split, {}).get(key, 0)))
    for split in sorted(set(totals) - set(manifest["splits"])):
        problems.append(Problem(MANIFEST, f"splits lacks '{split}', which shards hold", "an entry", "none"))
    if not unreadable:
        problems += _check_groups(manifest, "per_family", sum((c.per_family for c in counts.values()), Counter()))
        problems += _check_groups(manifest, "per_mode", sum((c.per_mode for c in counts.values()), Counter()))
    problems += _check_split_sizes(manifest, totals, unreadable)
    return problems


def _check_groups(manifest: dict[str, Any], key: str, counted: Counter) -> list[Problem]:
    claimed = manifest.get(key)
    if not isinstance(claimed, dict):
        return []
    flat = Counter({f"{g}/{o}": n for g, v in claimed.items() if isinstance(v, dict) for o, n in v.items()})
    return [Problem(MANIFEST, f"{key} {cell} differs from the shards' count", flat[cell], counted[cell])
            for cell in sorted(set(flat) | set(counted)) if flat[cell] != counted[cell]]


def _check_split_sizes(manifest: dict[str, Any], totals: dict[str, dict[str, int]], unreadable: set[str]) -> list[Problem]:
    """A complete collection holds the scenes its config asked for."""
    sizes = (manifest.get("config") or {}).get("split_scenes")
    if unreadable or not manifest.get("complete") or not isinstance(sizes, list) or len(sizes) != len(SPLITS):
        return []
    return [Problem(MANIFEST, f"{split} holds fewer scenes than config.split_scenes asks", want,
                    totals.get(split, {}).get("scenes", 0))
            for split, want in zip(SPLITS, sizes) if totals.get(split, {}).get("scenes", 0) != want]


def check_seeds(counts: dict[str, ShardCounts]) -> list[Problem]:
    """Every scene seed once: a repeated seed is a copied shard, or a scene in two splits (a leak)."""
    owner: dict[int, str] = {}
    problems = []
    for name, c in counts.items():
        repeated = [s for s in c.seeds if s in owner]
        if repeated:
            problems.append(Problem(name, f"{len(repeated)} scene seeds already used by another shard",
                                    "unique seeds", f"seed {repeated[0]} also in {owner[repeated[0]]}"))
        for s in c.seeds:
            owner.setdefault(s, name)
    return problems


def split_totals(counts: dict[str, ShardCounts]) -> dict[str, dict[str, int]]:
    """Scenes, samples, successes and failures summed per split over all shards."""
    totals: dict[str, Counter] = {}
    for c in counts.values():
        totals.setdefault(c.split, Counter()).update({k: getattr(c, k) for k in COUNT_KEYS})
    return {s: {k: int(t[k]) for k in COUNT_KEYS} for s, t in sorted(totals.items())}


def validate_dataset(root: str | Path, allow_incomplete: bool = False) -> dict[str, Any]:
    """Check the dataset folder ``root``; returns a report (see the module docstring), never raises on bad data.

    ``allow_incomplete``: a manifest whose ``missing_shards`` is not empty (a collection still running)
    is not itself a problem.
    """
    t0 = time.perf_counter()
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder (expected a dataset folder with {MANIFEST})")
    manifest, problems = load_manifest_checked(root)
    counts: dict[str, ShardCounts] = {}
    shard_problems: dict[str, list[Problem]] = {}
    hashes: dict[str, str] = {}  # shard -> SHA-256 now, for shards with a checksum to verify
    if manifest is not None:
        if manifest.get("missing_shards") and not allow_incomplete:
            problems.append(Problem(MANIFEST, "collection is incomplete: shards are missing", "missing_shards = []",
                                    f"{len(manifest['missing_shards'])} missing"))
        problems += check_files(root, manifest, allow_incomplete)
        expect = expectations_from(manifest, root)
        recorded = recorded_checksums(manifest)
        for name in manifest["shards"]:
            if (root / name).is_file():
                shard_counts, shard_problems[name] = check_shard_contents(root / name, expect)
                if name in recorded:
                    hashes[name], changed = check_checksum(root / name, recorded[name])
                    shard_problems[name] += changed
                problems += shard_problems[name]
                if shard_counts is not None:
                    counts[name] = shard_counts
        unreadable = {n for n in manifest["shards"] if n not in counts}
        problems += check_counts(manifest, counts, unreadable) + check_seeds(counts)
    return _report(root, problems, counts, manifest, hashes, time.perf_counter() - t0)


def record_checksums(root: str | Path) -> dict[str, Any]:
    """Write every shard's SHA-256 into the manifest (``shard_sha256``, atomically), only if the dataset
    validates with no problems; for datasets collected before the collector recorded them.

    This trusts the shards as they are now: it can only find changes made after it ran. Returns the
    validation report with ``checksums_recorded``, the number of checksums written (0: refused, the
    manifest is unchanged). The manifest's bytes change, so ``tmsp.data.manifest_hash`` does too.
    """
    root = Path(root)
    report = validate_dataset(root)
    report["checksums_recorded"] = 0
    if not report["ok"]:
        return report
    manifest = json.loads((root / MANIFEST).read_text())
    manifest[CHECKSUMS] = {n: report["shards"][n].get("sha256") or file_sha256(root / n) for n in manifest["shards"]}
    write_json_atomic(root / MANIFEST, manifest)
    n = report["checksums_recorded"] = len(manifest[CHECKSUMS])
    # The files were just read and hashed: the report says they are now recorded and match.
    recorded = dict(recorded=n, verified=n, shards=n)
    report["summary"] = report["summary"].replace(_checksum_note(**report["checksums"]), _checksum_note(**recorded))
    report["checksums"] = recorded
    return report


def _report(root: Path, problems: list[Problem], counts: dict[str, ShardCounts], manifest: dict[str, Any] | None,
            hashes: dict[str, str], seconds: float) -> dict[str, Any]:
    by_shard: dict[str, list[str]] = {}
    for p in problems:
        by_shard.setdefault(p.where, []).append(str(p))
    names = manifest["shards"] if manifest else []
    shards = {
        n: dict(ok=n in counts and n not in by_shard, problems=by_shard.get(n, []),
                **({k: getattr(counts[n], k) for k in ("split",) + COUNT_KEYS} if n in counts else {}),
                **({"sha256": hashes[n]} if n in hashes else {}))
        for n in names
    }
    totals = split_totals(counts)
    samples = sum(t["samples"] for t in totals.values())
    per_split = ", ".join(f"{s} {t['samples']}" for s, t in totals.items())
    verdict = "OK" if not problems else f"INVALID, {_plural(len(problems), 'problem')} in {_plural(len(by_shard), 'file')}"
    per_split = f" ({per_split})" if per_split else ""
    checksums = dict(recorded=len(recorded_checksums(manifest)) if manifest else 0, verified=len(hashes), shards=len(names))
    summary = (f"{root}: {verdict}; {len(counts)}/{len(names)} shards read, {samples} samples{per_split}, "
               f"{_checksum_note(**checksums)}, {seconds:.1f} s")
    return dict(root=str(root), ok=not problems, summary=summary, problems=[dict(asdict(p), message=str(p)) for p in problems],
                shards=shards, splits=totals, checksums=checksums, seconds=seconds)


def _checksum_note(recorded: int, verified: int, shards: int) -> str:
    if recorded == shards:
        return f"checksums: {verified} of {shards} shards verified"
    return f"checksums: {recorded} of {shards} shards recorded, {shards - recorded} not verified"


# ----- small helpers ---------------------------------------------------------------------------
def split_of(name: str) -> str | None:
    """The split a shard's file name puts it in (as TMSPDataset reads it), or None for no shard name."""
    match = SHARD_NAME.match(name)
    return match["split"] if match and match["split"] in SPLITS else None


def _strings(ds) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in ds[()]]


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _is_count(v: Any) -> bool:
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


def _type_of(v: Any) -> str:
    return "missing" if v is None else type(v).__name__


def _short(error: BaseException, limit: int = 160) -> str:
    text = f"{type(error).__name__}: {error}"
    return text if len(text) <= limit else text[: limit - 3] + "..."
