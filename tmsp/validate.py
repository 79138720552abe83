"""Check a collected dataset folder without trusting it: the manifest, every shard, and their agreement.

``validate_dataset(root)`` reads one shard at a time (memory stays at one shard's size), writes
nothing, and returns a plain dict: ``ok``, ``problems`` (each where / what / expected / got, printed
as ``where: what (expected X, got Y)``), per-shard counts, problems and SHA-256, the counts per
split, and how many shards had a checksum to verify. ``record_checksums(root)`` writes the checksums
into the manifest of a dataset collected before the collector recorded them, if it validates.

Found: a manifest that is missing, not JSON (nested too deeply included) or of the wrong shape;
shard names that are not plain ``SPLIT-NAME.h5`` file names; shards it lists that are not on disk,
or that resolve outside the folder (a symlink out: reported, not read); ``.h5`` files on disk it
does not list, and leftover ``.tmp`` files of interrupted writes;
shards that are truncated, corrupt or incomplete; arrays of the wrong shape or dtype (frames
(H, W, 3) uint8, planned / executed (T, 8) float32 finite, actions (T, A) float32 finite, labels
bool or 0/1, offsets that do not cut the flat arrays into samples); a frame size or action width
that differs between shards; scenes with another number of candidates than ``config.candidates``;
shard names and ``meta`` attributes that disagree with the contents; scene seeds used twice (a
copied shard, or a scene in two splits); counts per split (scenes, samples, successes,
failures), per task family and per failure mode that differ from the manifest's; and shards whose
SHA-256 differs from the one the manifest records (``shard_sha256``): a file changed after it was
written, such as a flipped pixel byte, which no other check can see.

A collection's start-up: a collector writes its manifest before its first shard, and before that
only its lock file and config (``BEFORE_FIRST_MANIFEST``). With ``allow_incomplete``, a folder
holding nothing else (or nothing: killed before its first write) is valid with nothing complete yet,
as a collection running or killed at any later moment is; any other folder without a manifest (a
shard there, or files a collector never writes) is not a collection and reports the missing manifest.

Limit: a manifest without checksums (a dataset collected before they were recorded) is still
valid; then a flipped byte inside raw array data is found only where it makes a value invalid (a
NaN trajectory, a label that is not 0/1, offsets out of order), and the summary says how many
shards went unverified.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tmsp.storage import FORMAT_VERSION, SHA256_HEX, file_sha256, outside_folder, write_json_atomic
from tmsp.validate_shard import (
    CHECKSUMS,
    COUNT_KEYS,
    MANIFEST,
    SHARD_PATTERN,
    SPLITS,
    WITHOUT_PLAN,
    Problem,
    ShardCounts,
    check_checksum,
    check_shard_contents,
    expectations_from,
    is_count,
    plural,
    short_error,
    split_of,
    type_name,
)

# What a collector writes before its first manifest (tmsp_gym.collect: the lock file, the config, and
# the temporary files of their atomic writes and of the first manifest's).
BEFORE_FIRST_MANIFEST = frozenset(
    ("collect.lock", "collect_config.json", "collect_config.json.tmp", f"{MANIFEST}.tmp"))


# ----- the manifest ----------------------------------------------------------------------------
def load_manifest_checked(root: Path) -> tuple[dict[str, Any] | None, list[Problem]]:
    """The manifest, or None where it cannot be used at all; and what is wrong with its shape."""
    path = root / MANIFEST
    if not path.is_file():
        return None, [Problem(MANIFEST, "missing", "a manifest written by collect_dataset.py", "no such file")]
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        return None, [Problem(MANIFEST, "not valid JSON", "a JSON object", short_error(error))]
    except RecursionError:
        return None, [Problem(MANIFEST, "not valid JSON", "a JSON object", "nested too deeply")]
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
        return [Problem(MANIFEST, f"'{key}' is not a list of file names", "a list of str", type_name(names))]
    problems = []
    repeated = sorted(n for n, c in Counter(names).items() if c > 1)
    if repeated:
        problems.append(Problem(MANIFEST, f"'{key}' repeats shards", "each name once", repeated[:5]))
    for name in names:
        if split_of(name) is None:
            problems.append(Problem(MANIFEST, f"'{key}' holds a name that is not a shard's",
                                    SHARD_PATTERN, name))
    return problems


def _check_splits(manifest: dict[str, Any]) -> list[Problem]:
    splits = manifest.get("splits")
    if not isinstance(splits, dict):
        return [Problem(MANIFEST, "'splits' is not an object", "{split: {samples: n, ...}}", type_name(splits))]
    problems = []
    for split, counts in splits.items():
        if split not in SPLITS:
            problems.append(Problem(MANIFEST, "'splits' names an unknown split", f"one of {SPLITS}", split))
        elif not isinstance(counts, dict) or not all(is_count(v) for v in counts.values()):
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
        return [Problem(MANIFEST, f"'{CHECKSUMS}' is not an object", "{shard name: sha256 hex}", type_name(recorded))]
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


# ----- files on disk ---------------------------------------------------------------------------
def check_files(root: Path, manifest: dict[str, Any], allow_incomplete: bool = False) -> list[Problem]:
    """Listed shards missing on disk, shards on disk the manifest does not list, leftover .tmp files.

    ``allow_incomplete``: a collection running or killed may hold a shard finished after the manifest
    was last written, and the .tmp file of the shard it was writing (a resume redoes it): not problems."""
    listed, missing = set(manifest["shards"]), set(manifest.get("missing_shards", []))
    problems = [Problem(n, "resolves outside the dataset folder (a symlink out?)", f"a file in {root}", str(target))
                for n in manifest["shards"] if (target := outside_folder(root, n)) is not None]
    problems += [Problem(n, "listed in manifest.json but missing on disk") for n in manifest["shards"]
                 if not (root / n).is_file()]
    for path in sorted(root.glob("*.h5")):
        if path.name in missing and not allow_incomplete:
            problems.append(Problem(path.name, "on disk but listed in manifest.json as missing (stale manifest?)"))
        elif path.name not in listed and path.name not in missing:
            problems.append(Problem(path.name, "on disk but not listed in manifest.json"))
    if not allow_incomplete:
        problems += [Problem(p.name, "leftover temporary file of an interrupted write") for p in sorted(root.glob("*.tmp"))]
    return problems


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
        for key in (*COUNT_KEYS, WITHOUT_PLAN):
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
    """A complete collection holds the scenes its config asked for (or skipped them: no plan)."""
    sizes = (manifest.get("config") or {}).get("split_scenes")
    if unreadable or not manifest.get("complete") or not isinstance(sizes, list) or len(sizes) != len(SPLITS):
        return []
    return [Problem(MANIFEST, f"{split} holds fewer scenes than config.split_scenes asks", want,
                    _scenes_of(totals.get(split, {})))
            for split, want in zip(SPLITS, sizes) if _scenes_of(totals.get(split, {})) != want]


def _scenes_of(total: dict[str, int]) -> int:
    """A split's scenes, with those the collector skipped for want of a plan."""
    return total.get("scenes", 0) + total.get(WITHOUT_PLAN, 0)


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
    """Scenes, samples, successes, failures and (where there are any) scenes without a plan summed per
    split over all shards."""
    keys = (*COUNT_KEYS, WITHOUT_PLAN)
    totals: dict[str, Counter] = {}
    for c in counts.values():
        totals.setdefault(c.split, Counter()).update({k: getattr(c, k) for k in keys})
    return {s: {k: int(t[k]) for k in keys if k in COUNT_KEYS or t[k]} for s, t in sorted(totals.items())}


def validate_dataset(root: str | Path, allow_incomplete: bool = False) -> dict[str, Any]:
    """Check the dataset folder ``root``; returns a report (see the module docstring), never raises on bad data.

    ``allow_incomplete``: a manifest whose ``missing_shards`` is not empty (a collection still running)
    is not itself a problem, nor is a folder a collector left before its first manifest (valid, with
    nothing complete: its summary says "no manifest yet").
    """
    t0 = time.perf_counter()
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder (expected a dataset folder with {MANIFEST})")
    if allow_incomplete and before_first_manifest(root):
        return _report(root, [], {}, None, {}, time.perf_counter() - t0, note="no manifest yet: nothing complete")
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
            if (root / name).is_file() and outside_folder(root, name) is None:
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


def before_first_manifest(root: Path) -> bool:
    """Whether ``root`` holds no manifest and nothing but what a collector writes before its first one."""
    return all(p.name in BEFORE_FIRST_MANIFEST for p in root.iterdir())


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
            hashes: dict[str, str], seconds: float, note: str = "") -> dict[str, Any]:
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
    verdict = "OK" if not problems else f"INVALID, {plural(len(problems), 'problem')} in {plural(len(by_shard), 'file')}"
    per_split = f" ({per_split})" if per_split else ""
    checksums = dict(recorded=len(recorded_checksums(manifest)) if manifest else 0, verified=len(hashes), shards=len(names))
    note = f"{note}; " if note else ""
    summary = (f"{root}: {verdict}; {note}{len(counts)}/{len(names)} shards read, {samples} samples{per_split}, "
               f"{_checksum_note(**checksums)}, {seconds:.1f} s")
    return dict(root=str(root), ok=not problems, summary=summary, problems=[dict(asdict(p), message=str(p)) for p in problems],
                shards=shards, splits=totals, checksums=checksums, seconds=seconds)


def _checksum_note(recorded: int, verified: int, shards: int) -> str:
    if recorded == shards:
        return f"checksums: {verified} of {shards} shards verified"
    return f"checksums: {recorded} of {shards} shards recorded, {shards - recorded} not verified"
