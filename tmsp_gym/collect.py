"""The TMSP data engine: seeded scenes, K candidate chunks per scene, each run from a snapshot.

Per scene: reset(seed), render the pre-manipulation frame once, snapshot the state, then for each
candidate restore the snapshot, execute the chunk and a settle period, and label it by the task's
own ``evaluate()["success"]``. The candidates come from a policy the caller gives as a factory
(``tmsp_gym.policy.PolicyFactory``), asked once per candidate; each sample's mode is its chunk's
``mode``. With a lead-in (another factory), that policy first executes chunks until one fails, and
the frame and candidates are of the state it left: what a filter sees when a policy is asked again
after a failed execution, which pre-manipulation frames never show. Work is cut into shards
of consecutive scenes that never cross a split; a shard file on disk is complete (atomic rename),
so a killed run resumes by skipping them. Shards are tasks of ``tmsp_gym.fanout.run_tasks`` (here,
a local pool or Ray), retried when they raise, that return their scenes: the driver alone writes the
folder, holding its lock file, and refuses to resume one collected with another config. The
manifest records each complete shard's SHA-256, taken once, when the shard is first seen complete
(``tmsp_gym.collect_manifest``: the plan of shards, the manifest, the resume check). Any registered
ManiSkill env can be collected, with the candidate policy's env options (``env_kwargs``) under the
config's own, and the config's instructions where the env has none.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, cast

import numpy as np
from mani_skill.utils.registration import REGISTERED_ENVS
from tqdm import tqdm

import tmsp_gym.envs  # noqa: F401  (registers the TMSP tasks, which env_ids may name)
from tmsp.storage import SampleRecord, SceneRecord, write_json_atomic, write_shard
from tmsp_gym.camera import CameraJitter, jitter_camera
from tmsp_gym.collect_manifest import (
    SPLITS,
    WITHOUT_PLAN,
    ShardJob,
    check_resumable,
    plan_shards,
    shard_is_done,
    write_manifest,
)
from tmsp_gym.fanout import BACKENDS, driver_lock, run_tasks
from tmsp_gym.instructions import BUILTIN_INSTRUCTIONS
from tmsp_gym.make import get_family, get_instruction, make_env
from tmsp_gym.policy import ChunkPolicy, NoProposalError, PolicyFactory
from tmsp_gym.sim import Snapshot, render_frame, run_chunk

DEFAULT_ENV_IDS = ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")
SEED_STRIDE = 10_000_000  # scene seeds of collection seed s are s * SEED_STRIDE + scene index
LEAD_IN_MAX_TRIES = 10  # lead-in chunks from the reset state before the scene keeps the last state
LOCK_NAME = "collect.lock"  # the running driver's lock file in the dataset folder


@dataclass
class CollectConfig:
    """What to collect. Scene ``i`` uses env ``env_ids[i % len(env_ids)]`` and seed
    ``seed * SEED_STRIDE + i``; the first ``split_scenes[0]`` scenes are train, then val, then test."""

    out: str  # dataset folder (created; resumed if it exists)
    split_scenes: tuple[int, int, int] = (16, 2, 2)  # scenes of train, val, test
    seed: int = 0  # collection seed
    env_ids: tuple[str, ...] = DEFAULT_ENV_IDS  # tasks to cycle through
    # One label per candidate: the candidate policy is asked len(candidates) times per scene. The
    # project's candidate slots take these labels as their slot names.
    candidates: tuple[str, ...] = ("expert", "noise", "noise", "failure", "failure")
    policy: str = "candidate_slots"  # the candidate policy's name or "package.module:factory" spec
    # None: the frame is before any motion (the paper's setting). Else the lead-in policy's name or
    # spec: its chunks run from the reset state until one fails (``run_lead_in``); the scene starts there.
    lead_in: str | None = field(default=None, metadata={"metavar": "NAME|SPEC"})
    policy_args: dict[str, Any] = field(default_factory=dict)  # how the caller built its policies (recorded)
    scenes_per_shard: int = 20  # scenes per HDF5 shard
    settle_steps: int = 10  # steps holding the last action before labelling
    camera_size: int = 128  # frame width = height in pixels
    camera_jitter: CameraJitter | None = None  # None: the fixed camera; else each scene's pose drawn by its seed
    workers: int = 1  # parallel processes (local), or the CPUs of a local Ray (ray without --address)
    backend: str = field(default="local", metadata={"choices": BACKENDS})  # run the shards here or on Ray
    # with backend ray: the cluster to join ("auto": the one this machine is part of); unset: a local Ray
    address: str | None = field(default=None, metadata={"metavar": "ADDR"})
    retries: int = 2  # a shard whose collection raises is collected again up to this many times
    shard_index: int = 0  # collect only shard shard_index of num_shards (one machine's share)
    num_shards: int = 1
    # Collect only these splits' shards (e.g. a preset's val and test, to evaluate a checkpoint
    # without its training data); the manifest lists the others as missing.
    splits: tuple[str, ...] = field(default=SPLITS, metadata={"choices": SPLITS})
    progress: bool = True  # a progress bar
    # make_env keyword arguments of every env (e.g. control_mode, max_episode_steps), laid by ``collect``
    # over the candidate policy's own ``env_kwargs``: these win; the manifest records the merged ones.
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # Instructions per env id, one chosen per scene by its seed: needed where an env has neither
    # get_language_instruction() nor built-in ones (tmsp_gym.instructions); given, they win over both.
    instructions: dict[str, tuple[str, ...]] = field(default_factory=dict)
    perturb: bool = False  # the candidates are tmsp_gym.perturb.Perturbed(policy) (recorded; the caller wraps)

    def __post_init__(self) -> None:
        self.split_scenes = cast("tuple[int, int, int]", tuple(int(n) for n in self.split_scenes))  # checked below
        self.env_ids = tuple(self.env_ids)
        self.candidates = tuple(self.candidates)
        if len(self.split_scenes) != 3 or min(self.split_scenes) < 0 or sum(self.split_scenes) == 0:
            raise ValueError(f"split_scenes must be 3 counts (train, val, test), not all 0, got {self.split_scenes}")
        if not self.candidates or not all(isinstance(c, str) and c for c in self.candidates):
            raise ValueError(f"candidates must be one or more non-empty labels, got {self.candidates}")
        if not self.policy or self.lead_in == "":
            raise ValueError(f"policy must be a name or spec and lead_in None or one, got {self.policy!r}, {self.lead_in!r}")
        if self.scenes_per_shard < 1 or self.workers < 1 or self.settle_steps < 0 or self.retries < 0:
            raise ValueError(
                f"scenes_per_shard and workers must be >= 1, settle_steps and retries >= 0, got "
                f"{self.scenes_per_shard}, {self.workers}, {self.settle_steps}, {self.retries}"
            )
        if self.backend not in BACKENDS or (self.address is not None and self.backend != "ray"):
            raise ValueError(f"backend must be one of {BACKENDS}, and an address needs backend ray; got "
                             f"backend={self.backend!r}, address={self.address!r}")
        self.splits = tuple(self.splits)
        if not self.splits or not set(self.splits) <= set(SPLITS):
            raise ValueError(f"splits must be a non-empty subset of {SPLITS}, got {self.splits}")
        if not 0 <= self.shard_index < self.num_shards:
            raise ValueError(f"shard must be i/n with 0 <= i < n, got {self.shard_index}/{self.num_shards}")
        self.instructions = {k: tuple(v) for k, v in self.instructions.items()}
        self.env_kwargs = dict(self.env_kwargs)
        if "camera_size" in self.env_kwargs:
            raise ValueError(f"env_kwargs must not set camera_size (a field of its own), got {self.env_kwargs}")
        if not self.env_ids:
            raise ValueError(f"env_ids must name one or more registered ManiSkill envs, got {self.env_ids}")
        for env_id in self.env_ids:
            check_env_id(env_id, self.instructions)
        bad = {k: v for k, v in self.instructions.items() if not v or not all(isinstance(i, str) and i for i in v)}
        if bad:
            raise ValueError(f"instructions must map an env id to one or more non-empty strings, got {bad}")

    @property
    def num_scenes(self) -> int:
        """Total scenes over all splits."""
        return sum(self.split_scenes)


def check_env_id(env_id: str, instructions: dict[str, tuple[str, ...]]) -> None:
    """Raise ValueError unless ``env_id`` is a registered ManiSkill env whose scenes can be instructed:
    by ``instructions``, the env's ``get_language_instruction()`` or built-in instructions."""
    spec = REGISTERED_ENVS.get(env_id)
    if spec is None:
        raise ValueError(f"env id {env_id!r} is not a registered ManiSkill env (is the module that registers "
                         "it imported?)")
    if env_id not in instructions and env_id not in BUILTIN_INSTRUCTIONS \
            and not hasattr(spec.cls, "get_language_instruction"):
        raise ValueError(f"{env_id} has no get_language_instruction() and no built-in instructions: give "
                         f"its instructions (CollectConfig.instructions, --instructions FILE.json: "
                         f'{{"{env_id}": ["an instruction", ...]}})')


PRESETS: dict[str, dict[str, Any]] = {
    # The paper's size: 13,915 samples as 11,915 / 1,000 / 1,000 (2,383 / 200 / 200 scenes x 5).
    "paper": dict(split_scenes=(2383, 200, 200)),
    "small": dict(split_scenes=(16, 2, 2)),
}


# ----- one scene -------------------------------------------------------------------------------
def collect_scene(env, scene_seed: int, cfg: CollectConfig, timing: dict[str, float], candidates: PolicyFactory,
                  lead_in: PolicyFactory | None = None) -> SceneRecord | None:
    """Reset to ``scene_seed``, run the lead-in if any, render once, and execute each candidate from a snapshot.

    Both policies are built for the scene with one generator seeded by ``scene_seed`` (their draws
    depend on the scene seed only); the candidate policy is built after the lead-in, in the state the
    frame shows, and asked ``len(cfg.candidates)`` times (feedback: the candidate's index after the
    first). Returns the scene with one labelled sample per candidate; adds stage times to ``timing``.
    A scene where the policy has no chunk (``NoProposalError``: a planner without a plan) has no
    candidate to label: None, counted in ``timing["scenes_without_plan"]``.
    """
    t0 = time.perf_counter()
    env.reset(seed=scene_seed)
    if cfg.camera_jitter is not None:  # before anything renders: policies that read the frame see this camera
        jitter_camera(env, cfg.camera_jitter, scene_seed)
    rng = np.random.default_rng(scene_seed)
    t_reset = time.perf_counter()
    lead_steps = run_lead_in(env, lead_in(env, rng), cfg.settle_steps) if lead_in is not None else 0
    t1 = time.perf_counter()
    frame, intrinsics, extrinsics = render_frame(env)
    t2 = time.perf_counter()
    scene = SceneRecord(scene_seed, env.unwrapped.spec.id, get_family(env), get_instruction(env, cfg.instructions),
                        frame, intrinsics, extrinsics)
    policy = candidates(env, rng)
    snapshot = Snapshot(env)
    for k in range(len(cfg.candidates)):
        snapshot.restore()  # before every branch, the first too: the live state differs by ~1e-5
        try:
            chunk = policy.propose(env.unwrapped.get_obs(), None if k == 0 else dict(candidate=k))
        except NoProposalError:
            _add_timing(timing, scenes_without_plan=1)
            return None
        executed, success = run_chunk(env, chunk.actions, cfg.settle_steps)
        scene.samples.append(SampleRecord(chunk.ee_trajectory, executed, chunk.actions, success, chunk.mode, k))
    t3 = time.perf_counter()
    _add_timing(timing, reset=t_reset - t0, lead_in=t1 - t_reset, render=t2 - t1, execute=t3 - t2, scenes=1,
                lead_in_steps=lead_steps, steps=sum(len(s.actions) + cfg.settle_steps for s in scene.samples))
    return scene


def run_lead_in(env, policy: ChunkPolicy, settle_steps: int) -> int:
    """Execute ``policy``'s chunks from the reset state until one fails, each followed by
    ``settle_steps``; returns the sim steps run.

    Each try starts from the reset state (a success is undone, as the benchmark would have ended
    there); the policy is re-asked with ``feedback={"attempt": k, "success": True}``. After
    ``LEAD_IN_MAX_TRIES`` successes the scene keeps the last state (its candidates are labelled as always).
    """
    reset_state, steps = Snapshot(env), 0
    for attempt in range(LEAD_IN_MAX_TRIES):
        reset_state.restore()
        feedback = None if attempt == 0 else dict(attempt=attempt, success=True)
        chunk = policy.propose(env.unwrapped.get_obs(), feedback)
        _, success = run_chunk(env, chunk.actions, settle_steps)
        steps += len(chunk.actions) + settle_steps
        if not success:
            break
    return steps


def _add_timing(timing: dict[str, float], **amounts: float) -> None:
    """Adds to the running totals as Counter.update does (counts stay ints, seconds floats)."""
    for key, amount in amounts.items():
        timing[key] = amount + timing.get(key, 0)


# ----- workers and the driver ------------------------------------------------------------------
def collect_shard(job: ShardJob, cfg: CollectConfig, candidates: PolicyFactory,
                  lead_in: PolicyFactory | None = None) -> dict[str, Any]:
    """Collect one shard's scenes (the task a worker runs); returns ``scenes`` and stage ``timing``
    for the driver to write (``save_shard``), so workers need no access to the dataset folder.

    Each shard gets fresh envs: PhysX keeps a little history across resets (contact caches), so a
    shard collected after other work could differ at 1e-7 from the same shard collected first. Fresh
    envs make every shard depend on its seeds only, so a resumed or re-sharded run reproduces it
    bit for bit. (A fresh env costs ~0.3 s; only a process's first frame builds SAPIEN's shaders.)
    """
    timing: dict[str, float] = {}
    envs: dict[str, Any] = {}
    scenes, without_plan = [], []
    try:
        for i in range(job.first, job.first + job.count):
            env_id = cfg.env_ids[i % len(cfg.env_ids)]
            if env_id not in envs:
                envs[env_id] = make_env(env_id, camera_size=cfg.camera_size, **cfg.env_kwargs)
            seed = cfg.seed * SEED_STRIDE + i
            scene = collect_scene(envs[env_id], seed, cfg, timing, candidates, lead_in)
            if scene is None:
                without_plan.append(seed)
            else:
                scenes.append(scene)
    finally:
        for env in envs.values():
            env.close()
    if not scenes:  # a shard file holds at least one scene
        raise NoProposalError(f"no scene of shard {Path(job.path).name} had a plan (seeds {without_plan}); "
                              "collect with more --scenes-per-shard")
    return dict(scenes=scenes, without_plan=without_plan, timing=dict(timing))


def save_shard(job: ShardJob, result: dict[str, Any]) -> dict[str, Any]:
    """Write the shard ``collect_shard`` returned (in the driver); turns ``result`` into the shard's
    counts and timings in place, dropping its scenes (``run_tasks`` keeps every result to the end)."""
    scenes, without_plan = result.pop("scenes"), result["without_plan"]
    meta = dict(split=job.split, first=job.first, count=job.count, timing=result["timing"])
    if result.pop("without_plan"):  # the seeds of the shard's scenes skipped for want of a plan
        meta[WITHOUT_PLAN] = without_plan
    write_shard(job.path, scenes, meta)
    labels = [s.label for sc in scenes for s in sc.samples]
    result.update(path=job.path, samples=len(labels), successes=int(sum(labels)))
    return result


def collect(cfg: CollectConfig, candidates: PolicyFactory, lead_in: PolicyFactory | None = None) -> dict[str, Any]:
    """Collect every shard of this machine's part that is not on disk yet, then write the manifest.

    ``candidates`` builds the policy whose proposals are the candidates (``cfg.policy`` names it);
    ``lead_in``, given exactly when ``cfg.lead_in`` names one, the lead-in policy. Off this process
    (several workers, or Ray) both are pickled to the workers. Raises ``LockHeldError`` while another
    driver holds the folder's lock, and ValueError when the folder's manifest records another config.
    Returns a summary: shards done now / skipped, samples, success fraction, stage timings.
    """
    if (lead_in is None) != (cfg.lead_in is None):
        raise ValueError(f"give a lead-in factory exactly when cfg.lead_in names one; cfg.lead_in={cfg.lead_in!r}, "
                         f"factory {'given' if lead_in is not None else 'None'}")
    cfg = with_policy_env(cfg, candidates)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    with driver_lock(out / LOCK_NAME):
        check_resumable(cfg)
        write_json_atomic(out / "collect_config.json", asdict(cfg))
        for stale in out.glob("*.h5.tmp"):
            stale.unlink()  # left by a killed run; its shard is redone
        mine = [j for j in plan_shards(cfg)[cfg.shard_index :: cfg.num_shards] if j.split in cfg.splits]
        todo = [j for j in mine if not shard_is_done(j.path)]
        # The manifest is kept current after every shard: a killed run leaves a dataset that validates
        # (with its missing shards listed) and that training can already read.
        write_manifest(cfg)
        results = _run_jobs(todo, cfg, (candidates, lead_in), on_shard=lambda: write_manifest(cfg))
        manifest = write_manifest(cfg)
    timing: dict[str, float] = {}
    for r in results:
        _add_timing(timing, **r["timing"])
    samples = sum(r["samples"] for r in results)
    return dict(shards_collected=len(results), shards_skipped=len(mine) - len(todo), samples_collected=samples,
                success_fraction=(sum(r["successes"] for r in results) / samples) if samples else None,
                timing=dict(timing), manifest=manifest)


def with_policy_env(cfg: CollectConfig, candidates: PolicyFactory) -> CollectConfig:
    """``cfg`` with the candidate policy's ``env_kwargs`` under its own (``cfg``'s win); raises
    ValueError where the policy names the tasks it acts in (``env_ids``) and ``cfg`` asks for others."""
    acts_in = getattr(candidates, "env_ids", None)
    if acts_in is not None and not set(cfg.env_ids) <= set(acts_in):
        raise ValueError(f"the policy {cfg.policy!r} acts in {tuple(acts_in)}, not in "
                         f"{tuple(e for e in cfg.env_ids if e not in acts_in)}")
    return replace(cfg, env_kwargs={**getattr(candidates, "env_kwargs", {}), **cfg.env_kwargs})


def _run_jobs(todo: list[ShardJob], cfg: CollectConfig, policies: tuple[PolicyFactory, PolicyFactory | None],
              on_shard=lambda: None) -> list[dict[str, Any]]:
    """Collect the ``todo`` shards on ``cfg.backend``, writing each here as it arrives, then ``on_shard()``."""
    total = sum(j.count for j in todo) * len(cfg.candidates)
    bar = tqdm(total=total, unit="sample", disable=not cfg.progress, desc="collect", smoothing=0.05)
    samples = successes = 0

    def done(index: int, r: dict[str, Any]) -> None:
        nonlocal samples, successes
        save_shard(todo[index], r)
        samples, successes = samples + r["samples"], successes + r["successes"]
        bar.update(r["samples"])
        bar.set_postfix(success=f"{successes / max(1, samples):.2f}")
        on_shard()

    one_shard = partial(collect_shard, cfg=cfg, candidates=policies[0], lead_in=policies[1])
    try:
        return run_tasks(one_shard, todo, backend=cfg.backend, workers=cfg.workers, address=cfg.address,
                         retries=cfg.retries, on_result=done)
    finally:
        bar.close()
