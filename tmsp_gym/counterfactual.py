"""Counterfactual instructions: per scene, instructions that name another object or another
destination than the collected one, so that a chunk that succeeded at the collected instruction fails
at them. They turn every successful training sample into a negative that only the words tell apart,
which is what a predictor needs to learn that "the red cube" is not "the blue ball" (the preset's
wrong-object failures are its weakest mode).

Each alternative is a real ``TaskSpec`` of the scene: it is kept only if the task's own
``evaluate()`` under it says "not done yet" at reset, and ``verify_by_replay`` re-executes collected
successes to measure that they fail under it. ``scripts/counterfactual_instructions.py`` writes them
beside the feature cache (``tmsp.features.save_counterfactuals``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.data import load_manifest, read_dataset_shard
from tmsp.encoders import TextEncoder
from tmsp.features import save_counterfactuals
from tmsp_gym.envs.base import TaskSpec
from tmsp_gym.instructions import pick_instruction, place_instruction, push_instruction
from tmsp_gym.sim import DatasetEnvs, Snapshot, run_chunk


def other_object_tasks(spec: TaskSpec, rng: np.random.Generator) -> list[tuple[str, TaskSpec]]:
    """The same task asked of each distractor instead (not of a "next to" task's reference object)."""
    objects = [spec.target, *spec.distractors]
    actors = [spec.target_actor, *spec.distractor_actors]
    reference = 1 if spec.relation == "next_to" else None  # distractor_actors[0] is the reference
    out = []
    for i in range(1, len(objects)):
        if i == reference:
            continue
        rest = [j for j in range(len(objects)) if j != i]
        if reference is not None:  # the reference stays first, where evaluate() reads it
            rest = [reference] + [j for j in rest if j != reference]
        others = [objects[j] for j in rest]
        alt = replace(spec, target=objects[i], target_actor=actors[i], distractors=others,
                      distractor_actors=[actors[j] for j in rest],
                      instruction=_instruction(spec, objects[i], others, rng))
        out.append(("other_object", alt))
    return out


def _instruction(spec: TaskSpec, target, others, rng: np.random.Generator, destination_color: str | None = None) -> str:
    if spec.family == "pick":
        return pick_instruction(target, others, rng)
    if spec.family == "push":
        return push_instruction(target, destination_color or spec.extras["region_colors"][0], others, rng)
    if spec.relation == "on":
        return place_instruction(target, destination_color or spec.extras["pad_colors"][0], "on", others, rng)
    return place_instruction(target, others[0], "next_to", others, rng)


def other_destination_tasks(env, spec: TaskSpec, rng: np.random.Generator) -> list[tuple[str, TaskSpec]]:
    """The same object to each other coloured pad (place "on") or region (push); none for pick and
    "next to" (where a chunk ends relative to another object is not known before it runs)."""
    base = env.unwrapped
    if spec.family == "push":
        markers, colors, key = base.regions, spec.extras["region_colors"], "region_xy"
    elif spec.family == "place" and spec.relation == "on":
        markers, colors, key = base.pads, spec.extras["pad_colors"], "pad_xy"
    else:
        return []
    out = []
    for (marker, _), color in list(zip(markers, colors))[1:]:  # marker 0 is the collected destination
        xy = np.asarray(marker.pose.p[0, :2], dtype=np.float64)
        extras = {**spec.extras, key: xy}
        height = float(np.asarray(spec.destination)[2])
        alt = replace(spec, extras=extras, destination=np.array([xy[0], xy[1], height]),
                      instruction=_instruction(spec, spec.target, spec.distractors, rng, color))
        out.append(("other_destination", alt))
    return out


def is_done_under(env, spec: TaskSpec) -> bool:
    """The task's own success test, evaluated as if ``spec`` were the episode's task."""
    base = env.unwrapped
    collected = base._task
    base._task = spec
    try:
        return bool(base.evaluate()["success"][0])
    finally:
        base._task = collected


def alternative_specs(env, seed: int) -> list[tuple[str, TaskSpec]]:
    """(kind, spec) of each alternative of the scene ``seed`` that is not done at reset.

    Resets ``env`` to ``seed``; the wording is drawn from a generator seeded by the scene, so it repeats.
    """
    env.reset(seed=seed)
    spec = env.unwrapped.task_spec()
    rng = np.random.default_rng([seed, 7])
    alts = other_object_tasks(spec, rng) + other_destination_tasks(env, spec, rng)
    return [(kind, alt) for kind, alt in alts if not is_done_under(env, alt)]


def dataset_counterfactuals(root: str | Path) -> dict[str, Any]:
    """Every scene's alternatives: ``seeds`` (R,), ``kinds`` (R,), ``texts`` (R,), one row per
    alternative, plus ``scenes`` and ``scenes_without`` (scenes with none)."""
    root = Path(root)
    manifest = load_manifest(root)
    seeds, kinds, texts, scenes, without = [], [], [], 0, 0
    with DatasetEnvs(manifest) as envs:
        for name in manifest["shards"]:
            for scene in read_dataset_shard(root, manifest, name):
                alts = alternative_specs(envs[scene.env_id], scene.seed)
                scenes += 1
                without += not alts
                for kind, alt in alts:
                    seeds.append(scene.seed)
                    kinds.append(kind)
                    texts.append(alt.instruction)
    return dict(seeds=np.array(seeds, np.int64), kinds=np.array(kinds), texts=np.array(texts),
                scenes=scenes, scenes_without=without)


def write_counterfactuals(root: str | Path) -> dict[str, Any]:
    """Compute the dataset's counterfactual instructions, encode them with the frozen text encoder
    and save them (``DIR/features/counterfactual.npz``); returns a summary."""
    cf = dataset_counterfactuals(root)
    feats, mask = encode_texts(TextEncoder(), list(cf["texts"]))
    path = save_counterfactuals(root, cf["seeds"], cf["kinds"], cf["texts"], feats, mask)
    kinds, counts = np.unique(cf["kinds"], return_counts=True)
    return dict(path=str(path), scenes=cf["scenes"], scenes_without=cf["scenes_without"],
                alternatives=len(cf["texts"]), per_kind={str(k): int(c) for k, c in zip(kinds, counts)})


def encode_texts(encoder, texts: list[str], batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(R, L, D) float16 token features and (R, L) mask of ``texts`` (the encoder pads to its L)."""
    if not texts:
        raise ValueError("no counterfactual instructions to encode: every scene lacked an alternative")
    parts = [encoder(texts[i : i + batch]) for i in range(0, len(texts), batch)]
    feats = np.concatenate([f.float().numpy() for f, _ in parts]).astype(np.float16)
    return feats, np.concatenate([m.numpy() for _, m in parts]).astype(bool)


def verify_by_replay(root: str | Path, max_samples: int, seed: int = 0) -> dict[str, Any]:
    """Re-execute up to ``max_samples`` collected successes (drawn at random) from their scene's
    reset and test every alternative on the state they end in: ``replayed``, ``label_reproduced``
    (the collected instruction succeeds again), ``alternatives`` tested and ``alternative_success``
    (those that succeed too: counterfactual labels that would be wrong), per kind, and ``wrong``,
    each such case's seed, kind and instruction."""
    root = Path(root)
    manifest = load_manifest(root)
    settle = int(manifest.get("config", {}).get("settle_steps", 10))
    # what a replay needs of each success, not its scene's frame (the whole dataset would stay in memory)
    successes = [(scene.seed, scene.env_id, scene.instruction, s.mode, s.actions) for name in manifest["shards"]
                 for scene in read_dataset_shard(root, manifest, name) for s in scene.samples if s.label]
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(successes), size=min(max_samples, len(successes)), replace=False)
    out: dict[str, Any] = dict(replayed=0, label_reproduced=0, alternatives={}, alternative_success={}, wrong=[])
    with DatasetEnvs(manifest) as envs:
        for i in sorted(chosen):
            scene_seed, env_id, instruction, mode, actions = successes[i]
            env = envs[env_id]
            alts = alternative_specs(env, scene_seed)
            snapshot = Snapshot(env)
            snapshot.restore()  # as the collector did before every branch
            _, success = run_chunk(env, actions, settle)
            out["replayed"] += 1
            out["label_reproduced"] += success
            for kind, alt in alts:
                done = is_done_under(env, alt)
                out["alternatives"][kind] = out["alternatives"].get(kind, 0) + 1
                out["alternative_success"][kind] = out["alternative_success"].get(kind, 0) + done
                if done:
                    out["wrong"].append(dict(seed=scene_seed, mode=mode, kind=kind, instruction=alt.instruction,
                                             collected=instruction))
    return out
