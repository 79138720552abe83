"""A safety filter's decision log: every decision that gets a label, written as a dataset folder
that ``tmsp.validate`` accepts and ``scripts/train_tmsp.py --data`` trains on.

Labelled are the executed chunks (outcome: the success read after the chunk and its settle steps,
``tmsp_gym.sim.run_plan``) and, with audit on, the audited rejections (their audited outcome).
Rejected chunks that were not audited have no label and are not written; neither are candidates
that could not run (bad input).

A scene is one decision: the frame the predictor scored, the episode's start frame it read as its
start image, the instruction and the camera, with one sample per labelled candidate of that
decision (mode "executed" or "audited", ``p_success`` the predictor's p, NaN where it could not
score). A sample's ``executed`` trajectory is the planned one: the filter does not read the TCP
states reached. ``episode_seed`` is the seed the episode was reset with (-1: none given); the scene
seed is the decision's id, unique in the folder (run * ``RUN_STRIDE`` + decision number), as the
validator asks of scene seeds. An env without a camera gets zero intrinsics and extrinsics.

Decisions are buffered in memory; every ``every`` labelled samples, and at ``close()``, they are
written as one shard (``SPLIT-log-RUN-INDEX.h5``, to a temporary name and renamed) and the manifest
is rewritten from the complete shards on disk: a killed process loses the buffer only. Each
``DecisionLog`` on a folder is a new run, numbered after the runs already there, so logs of several
runs add up. Several processes may log to one folder (the benchmark's workers): they take turns
under the folder's lock to claim a run and to write a shard and the manifest, so a ``.tmp`` file
found when a writer starts was left by a killed one, and is deleted. Every sample goes in one split (``split``, "train" by default); the
trainer holds out whole episodes of a dataset without a val split for early stopping
(``tmsp.holdout``).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tmsp.storage import (
    SampleRecord,
    SceneRecord,
    file_sha256,
    shard_episodes,
    shard_labels,
    write_json_atomic,
    write_shard,
)
from tmsp_gym.collect_manifest import shard_is_done
from tmsp_gym.provenance import provenance

MARKER = "decision_log.json"  # what makes a folder a decision log (written on first use); counts the runs
LOCK = "decision_log.lock"  # writers hold it while they write (``folder_lock``)
KIND = "tmsp-decision-log"
RUN_STRIDE = 1_000_000_000  # decision ids of run r are r * RUN_STRIDE + decision number
SHARD = re.compile(r"^(?P<split>train|val|test)-log-(?P<run>\d{4})-(?P<index>\d{5})\.h5$")
SPLITS = ("train", "val", "test")
ALLOWED = {MARKER, LOCK, "manifest.json", "features"}  # besides shards and the .tmp files of their writes


class LogFolderError(ValueError):
    """The folder given as a decision log holds something else (a collected dataset, other files)."""


def check_log_folder(root: Path) -> None:
    """Refuse a folder that is neither new, empty nor a decision log; a log may hold only its shards,
    manifest, marker, lock and the trainer's ``features/``."""
    if not root.exists():
        return
    if not root.is_dir():
        raise LogFolderError(f"log_dir {root} is a file, not a folder")
    names = {p.name for p in root.iterdir()}
    if not names:
        return
    if MARKER not in names:
        what = "a collected dataset" if {"manifest.json", "collect_config.json"} & names else "other files"
        raise LogFolderError(f"log_dir {root} holds {what} (no {MARKER}): a decision log needs a new or empty "
                             f"folder, or one a filter has logged to")
    strangers = sorted(n for n in names - ALLOWED if not SHARD.match(n) and not n.endswith(".tmp"))
    if strangers:
        raise LogFolderError(f"log_dir {root} is a decision log that also holds {strangers[:5]}: refusing to mix them")


class DecisionLog:
    """Buffers labelled decisions and writes them to ``root`` as shards and a manifest."""

    def __init__(self, root: str | Path, every: int = 200, split: str = "train"):
        if split not in SPLITS or every < 1:
            raise ValueError(f"Expect `split` in {SPLITS} and `every` >= 1, got {split!r}, {every!r}")
        self.root, self.every, self.split = Path(root), every, split
        check_log_folder(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        with folder_lock(self.root):  # no write is under way: a .tmp file is what a killed writer left
            for stale in self.root.glob("*.h5.tmp"):
                stale.unlink()
            self.run = _claim_run(self.root)
        self.decisions = 0  # labelled decisions of this run so far (written or buffered)
        self.shards = 0
        self._buffer: list[SceneRecord] = []

    @property
    def buffered(self) -> int:
        """Labelled samples not yet written."""
        return sum(len(s.samples) for s in self._buffer)

    def add(self, scene: SceneRecord) -> None:
        """One decision's scene and its labelled samples (none: nothing is kept); the scene seed is set
        to the decision's id. Writes a shard once ``every`` samples are buffered."""
        if not scene.samples:
            return
        scene.seed = self.run * RUN_STRIDE + self.decisions
        self.decisions += 1
        self._buffer.append(scene)
        if self.buffered >= self.every:
            self.flush()

    def flush(self) -> Path | None:
        """Write the buffer as one shard and rewrite the manifest; returns the shard (None: nothing buffered)."""
        if not self._buffer:
            return None
        path = self.root / f"{self.split}-log-{self.run:04d}-{self.shards:05d}.h5"
        with folder_lock(self.root):
            write_shard(path, self._buffer, dict(split=self.split, run=self.run, kind=KIND))
            self._buffer, self.shards = [], self.shards + 1
            write_log_manifest(self.root)
        return path

    def close(self) -> None:
        """Write what is buffered."""
        self.flush()


@contextlib.contextmanager
def folder_lock(root: Path) -> Iterator[None]:
    """Hold the log folder's lock (``LOCK``, an exclusive ``flock``): its writers take turns."""
    with open(root / LOCK, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _claim_run(root: Path) -> int:
    """The next run number (after those the marker counts and those of the shards there), recorded
    in the marker; called under the folder's lock, so two writers never share a run."""
    try:
        counted = int(json.loads((root / MARKER).read_text()).get("runs", 0))
    except (OSError, ValueError, AttributeError, TypeError):
        counted = 0
    on_disk = 1 + max((int(m["run"]) for p in root.glob("*.h5") if (m := SHARD.match(p.name))), default=-1)
    run = max(counted, on_disk)
    write_json_atomic(root / MARKER, dict(kind=KIND, format="tmsp-shards", runs=run + 1))
    return run


def decision_scene(env_id: str, family: str, episode_seed: int | None, frame: np.ndarray, start_frame: np.ndarray,
                   instruction: str, camera: Any) -> SceneRecord:
    """The scene of one decision, without samples yet (``labelled_sample`` makes them)."""
    k, e = camera if camera is not None else (np.zeros((3, 3)), np.zeros((3, 4)))
    return SceneRecord(-1, env_id, family, instruction, np.array(frame, dtype=np.uint8), np.asarray(k, np.float32),
                       np.asarray(e, np.float32), start_frame=np.array(start_frame, dtype=np.uint8),
                       episode_seed=-1 if episode_seed is None else int(episode_seed))


def labelled_sample(trajectory: np.ndarray, actions: np.ndarray, outcome: bool, mode: str, candidate: int,
                    p: float) -> SampleRecord:
    """One labelled candidate: its planned trajectory (also as ``executed``), actions, outcome and p."""
    planned = np.asarray(trajectory, np.float32)
    return SampleRecord(planned, planned.copy(), np.asarray(actions, np.float32), bool(outcome), mode, candidate,
                        float(p))


def env_names(env: Any) -> tuple[str, str]:
    """(env id, task family) of an env: its spec's id (else its class name) and its task's family
    (``task_spec().family`` of the project's tasks, else the env id)."""
    base = getattr(env, "unwrapped", env)
    spec = getattr(base, "spec", None)
    env_id = getattr(spec, "id", None) or type(base).__name__
    task_spec = getattr(base, "task_spec", None)
    return env_id, (task_spec().family if callable(task_spec) else env_id)


def write_log_manifest(root: str | Path) -> dict[str, Any]:
    """``root/manifest.json`` of the complete shards on disk: counts per split, family and mode, each
    shard's SHA-256 and counts (``shard_counts``), the frame size. A shard is never rewritten once
    complete, so the checksums and counts of the shards the manifest there lists are kept and only new
    shards are read: a rewrite after each episode stays cheap in a log of thousands of shards."""
    root = Path(root)
    recorded = _recorded(root)
    names = sorted(p.name for p in root.glob("*.h5")
                   if SHARD.match(p.name) and (p.name in recorded["counts"] or shard_is_done(p)))
    per_shard = {n: recorded["counts"].get(n) or shard_counts(root / n) for n in names}
    counts: dict[str, Counter] = {s: Counter() for s in SPLITS}
    per_family: dict[str, Counter] = {}
    per_mode: dict[str, Counter] = {}
    for name, shard in per_shard.items():
        split = counts[SHARD.match(name)["split"]]  # type: ignore[index]
        split["scenes"] += shard["scenes"]
        for family, outcomes in shard["per_family"].items():
            split.update(samples=sum(outcomes.values()), **outcomes)
            per_family.setdefault(family, Counter()).update(outcomes)
        for mode, outcomes in shard["per_mode"].items():
            per_mode.setdefault(mode, Counter()).update(outcomes)
    manifest = dict(
        format="tmsp-shards", format_version=1, kind=KIND, complete=True,
        splits={s: dict(counts[s]) for s in SPLITS},
        per_family={k: dict(v) for k, v in sorted(per_family.items())},
        per_mode={k: dict(v) for k, v in sorted(per_mode.items())},
        shards=names, missing_shards=[],
        shard_sha256={n: recorded["sha256"].get(n) or file_sha256(root / n) for n in names},
        env_ids=sorted({e for shard in per_shard.values() for e in shard["env_ids"]}),
        env_kwargs=_frame_size(root, names), shard_counts=per_shard, **provenance(),
    )
    write_json_atomic(root / "manifest.json", manifest)
    return manifest


def shard_counts(path: Path) -> dict[str, Any]:
    """What the manifest sums from one shard: its scenes, its samples' outcomes per family and per
    mode, and its env ids."""
    shard = shard_labels(path)
    per_family: dict[str, Counter] = {}
    per_mode: dict[str, Counter] = {}
    for family, label, mode in zip(shard["family"], shard["label"], shard["mode"]):
        outcome = "success" if label else "failure"
        per_family.setdefault(family, Counter())[outcome] += 1
        per_mode.setdefault(mode, Counter())[outcome] += 1
    return dict(scenes=shard["scenes"], per_family={k: dict(v) for k, v in per_family.items()},
                per_mode={k: dict(v) for k, v in per_mode.items()},
                env_ids=sorted({env_id for env_id, _ in shard_episodes(path)}))


COUNT_FIELDS = {"scenes", "per_family", "per_mode", "env_ids"}


def _recorded(root: Path) -> dict[str, dict]:
    """The checksums and the well-formed counts of the manifest already there (empty where there is
    none, it cannot be read, or a field is not an object): what is not kept is read again."""
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        manifest = {}
    if not isinstance(manifest, dict):
        manifest = {}
    sha256, counts = manifest.get("shard_sha256"), manifest.get("shard_counts")
    return dict(sha256=sha256 if isinstance(sha256, dict) else {},
                counts={n: c for n, c in counts.items() if isinstance(c, dict) and set(c) == COUNT_FIELDS}
                if isinstance(counts, dict) else {})


def _frame_size(root: Path, names: list[str]) -> dict[str, int]:
    """``camera_size`` of the log's square frames (what the validator checks every shard against)."""
    if not names:
        return {}
    with h5py.File(root / names[0], "r") as f:
        h, w = f["frames"].shape[1:3]
    return dict(camera_size=int(h)) if h == w else {}
