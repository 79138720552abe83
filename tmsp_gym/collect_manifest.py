"""The data engine's shards on disk: the plan of shards of a collection, which are complete, the
manifest summarising them, and the check that a folder may be resumed with a config.

``cfg`` is a ``tmsp_gym.collect.CollectConfig`` throughout (not imported: that module imports this one).
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tmsp.storage import SHA256_HEX, check_shard, file_sha256, shard_labels, shard_meta, write_json_atomic
from tmsp_gym.provenance import provenance

SPLITS = ("train", "val", "test")
WITHOUT_PLAN = "scenes_without_plan"  # shard meta and manifest key: scenes skipped, their policy had no chunk
# Fields of how a run goes, not of what it collects: a resumed run may change them.
RUN_FIELDS = ("out", "workers", "backend", "address", "retries", "shard_index", "num_shards", "splits", "progress")


@dataclass
class ShardJob:
    """One shard to write: ``count`` scenes of ``split`` from scene index ``first``, to ``path``."""
    split: str
    first: int  # first scene index
    count: int
    path: str


def plan_shards(cfg) -> list[ShardJob]:
    """All shards of the collection (every machine computes the same list)."""
    jobs, start = [], 0
    for split, n in zip(SPLITS, cfg.split_scenes):
        for first in range(start, start + n, cfg.scenes_per_shard):
            count = min(cfg.scenes_per_shard, start + n - first)
            jobs.append(ShardJob(split, first, count, str(Path(cfg.out) / f"{split}-{first:07d}-{first + count - 1:07d}.h5")))
        start += n
    return jobs


def shard_is_done(path: str | Path) -> bool:
    """Whether ``path`` is a complete shard that passes ``check_shard`` (so it can be skipped)."""
    try:
        check_shard(path)
        return True
    except ValueError:
        return False


def check_resumable(cfg) -> None:
    """Refuse (ValueError) to add shards to a folder whose manifest was collected with another config.

    Only what decides the shards' contents is compared (not ``RUN_FIELDS``: workers, backend, which
    shards or splits this run takes); a field the recorded config lacks counts as its default. A
    folder without a manifest is a new collection.
    """
    path = Path(cfg.out) / "manifest.json"
    if not path.exists():
        return
    try:
        recorded = json.loads(path.read_text()).get("config")
    except (OSError, ValueError, AttributeError):
        recorded = None
    if not isinstance(recorded, dict):
        raise ValueError(f"{path} records no collection config to check this run against: collect into "
                         f"another --out, or delete the manifest to resume without the check")
    here = json.loads(json.dumps(asdict(cfg), default=str))  # tuples as the JSON lists recorded
    recorded = {**_default_fields(cfg), **recorded}
    differ = [f"{k}: {recorded.get(k, 'not recorded')!r} there, {v!r} here" for k, v in here.items()
              if k not in RUN_FIELDS and recorded.get(k, "not recorded") != v]
    if differ:
        raise ValueError(f"{cfg.out} was collected with another config ({'; '.join(differ)}): resuming would "
                         f"mix two datasets; collect into another --out, or run with the recorded values")


def _default_fields(cfg) -> dict[str, Any]:
    """The JSON values of the defaults of ``cfg``'s config class (``out`` aside, which has none)."""
    return json.loads(json.dumps(asdict(type(cfg)(out="")), default=str))


def write_manifest(cfg) -> dict[str, Any]:
    """Summarise every complete shard of the collection into ``manifest.json``, with its SHA-256.

    A shard's checksum is carried over from the manifest already there, so each shard is hashed once,
    when it is first seen complete (this runs after every shard), and a shard changed on disk since
    keeps the checksum of what was written: the validator reports it, a resume does not hide it.
    """
    jobs = plan_shards(cfg)
    recorded = _previous_checksums(Path(cfg.out) / "manifest.json")
    checksums: dict[str, str] = {}
    counts: dict[str, Any] = {s: Counter() for s in SPLITS}
    per_family: dict[str, Counter] = {}
    per_mode: dict[str, Counter] = {}
    present, missing = [], []
    for job in jobs:
        if not shard_is_done(job.path):
            missing.append(Path(job.path).name)
            continue
        name = Path(job.path).name
        present.append(name)
        checksums[name] = recorded.get(name) or file_sha256(job.path)
        shard = shard_labels(job.path)
        counts[job.split]["scenes"] += shard["scenes"]
        skipped = len(shard_meta(job.path).get(WITHOUT_PLAN, []))
        if skipped:  # only where there are such scenes (a split without them records no zero)
            counts[job.split][WITHOUT_PLAN] += skipped
        for family, label, mode in zip(shard["family"], shard["label"], shard["mode"]):
            outcome = "success" if label else "failure"
            counts[job.split]["samples"] += 1
            counts[job.split][outcome] += 1
            per_family.setdefault(family, Counter())[outcome] += 1
            per_mode.setdefault(mode, Counter())[outcome] += 1
    manifest = dict(
        format="tmsp-shards",
        format_version=1,
        complete=not missing,
        splits={s: dict(counts[s]) for s in SPLITS},
        per_family={k: dict(v) for k, v in sorted(per_family.items())},
        per_mode={k: dict(v) for k, v in sorted(per_mode.items())},
        shards=present,
        missing_shards=missing,
        shard_sha256=checksums,
        env_ids=list(cfg.env_ids),
        env_kwargs={**dict(camera_size=cfg.camera_size, control_mode="pd_ee_pose", obs_mode="state"), **cfg.env_kwargs},
        policy=cfg.policy,
        lead_in=cfg.lead_in,
        config=asdict(cfg),
        **provenance(),
    )
    write_json_atomic(Path(cfg.out) / "manifest.json", manifest)
    return manifest


def _previous_checksums(manifest_path: Path) -> dict[str, str]:
    """The well-formed ``shard_sha256`` entries of an existing manifest; {} where there is none, or it
    cannot be read (then every shard is hashed afresh)."""
    try:
        recorded = json.loads(manifest_path.read_text()).get("shard_sha256")
    except (OSError, ValueError, AttributeError):  # missing, not JSON (ValueError), not an object
        return {}
    if not isinstance(recorded, dict):
        return {}
    return {n: h for n, h in recorded.items() if isinstance(h, str) and SHA256_HEX.match(h)}
