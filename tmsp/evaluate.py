"""Evaluate a checkpoint on a dataset split through the product path (``TMSPPredictor``: raw
frames and strings in, probabilities out), so the figures include the encoders as users run them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tmsp.data import TMSPDataset
from tmsp.metrics import binary_metrics, counterfactual_metrics, grouped_metrics, reliability_curve
from tmsp.predictor import TMSPPredictor


def predict_split(predictor: TMSPPredictor, ds: TMSPDataset, batch: int = 64, progress: bool = False,
                  samples: list[int] | None = None, instructions: list[str] | None = None) -> np.ndarray:
    """p(success) for every sample of ``ds`` (or those listed in ``samples``), scene by scene (a
    frame's candidates share one encoding), under their own instructions or the ``instructions`` given.
    A predictor that reads start frames gets those a decision log kept, as the filter gave them."""
    from tqdm import tqdm

    samples = list(range(len(ds))) if samples is None else samples
    p = np.zeros(len(samples))
    for start in tqdm(range(0, len(samples), batch), desc="evaluate", unit="batch", disable=not progress):
        part = samples[start : start + batch]
        items = [ds[i] for i in part]
        cameras = [(it["intrinsics"], it["extrinsics"]) for it in items] if predictor.needs_camera else None
        starts = [it["start_image"] for it in items]
        logged = predictor.reads_start_frames and all(s is not None for s in starts)
        p[start : start + len(items)] = predictor.predict_proba(
            np.stack([it["image"] for it in items]),
            instructions[start : start + len(items)] if instructions else [it["instruction"] for it in items],
            [it["trajectory"] for it in items],
            cameras=cameras,
            start_images=np.stack(starts) if logged else None,
        )
    return p


def evaluate_checkpoint(data: str | Path, split: str, checkpoint: str | Path | None,
                        progress: bool = False) -> dict[str, Any]:
    """Score a checkpoint on a dataset split at its calibrated threshold.

    Returns overall metrics (also at 0.5), per-family, per-task (env id) and per-mode metrics, the
    reliability curve and the raw predictions, in the split's order, with each sample's scene, task
    and, for a decision log, episode.
    """
    ds = TMSPDataset(data, split)  # first: a wrong dataset path fails before the encoders load
    predictor = TMSPPredictor.from_pretrained(checkpoint)
    p = predict_split(predictor, ds, progress=progress)
    y = ds.labels()
    families = [ds[i]["family"] for i in range(len(ds))]
    modes = [ds[i]["mode"] for i in range(len(ds))]
    env_ids = [ds[i]["env_id"] for i in range(len(ds))]
    t = predictor.threshold
    return dict(
        split=split,
        checkpoint=str(checkpoint) if checkpoint else "default",
        threshold=t,
        overall=binary_metrics(p, y, t),
        overall_at_0_5=binary_metrics(p, y, 0.5),
        per_family=grouped_metrics(p, y, families, t),
        per_env=grouped_metrics(p, y, env_ids, t),
        per_mode=grouped_metrics(p, y, modes, t),
        reliability=reliability_curve(p, y),
        predictions=dict(p=p.round(5).tolist(), label=y.astype(int).tolist(), scene=[s for s, _ in ds.index],
                         env=env_ids, **_episodes(ds)),
    )


def _episodes(ds: TMSPDataset) -> dict[str, list[int]]:
    """``episode``: each sample's episode seed, where every scene records one (a decision log's
    scenes are decisions, several to an episode); else nothing."""
    seeds = [ds.scenes[s].episode_seed for s, _ in ds.index]
    known = [int(seed) for seed in seeds if seed is not None]
    return {"episode": known} if len(known) == len(seeds) else {}


def evaluate_counterfactuals(data: str | Path, split: str, checkpoint: str | Path | None,
                             progress: bool = False) -> dict[str, Any]:
    """How often a checkpoint rejects the split's successes under counterfactual instructions (another
    object or destination: ``tmsp_gym.counterfactual``), overall and per kind and family; beside each,
    ``own``: the same samples under their own instructions (a model that ignores the words rejects
    both equally often)."""
    from tmsp.features import counterfactual_pairs, load_counterfactuals

    ds = TMSPDataset(data, split)
    cf = load_counterfactuals(data)
    seeds = [ds.scenes[a].seed for a, _ in ds.index]
    samples, rows = counterfactual_pairs(ds.labels() > 0.5, seeds, cf["rows_of"])
    predictor = TMSPPredictor.from_pretrained(checkpoint)
    p = predict_split(predictor, ds, progress=progress, samples=samples, instructions=[cf["texts"][r] for r in rows])
    p_own = predict_split(predictor, ds, progress=progress, samples=samples)
    t = predictor.threshold

    def metrics(keep):
        return dict(counterfactual_metrics(p[keep], t), own=counterfactual_metrics(p_own[keep], t))

    groups = dict(kind=np.array([cf["kinds"][r] for r in rows]), family=np.array([ds[i]["family"] for i in samples]))
    return dict(split=split, checkpoint=str(checkpoint) if checkpoint else "default",
                overall=metrics(np.ones(len(p), bool)),
                **{f"per_{g}": {k: metrics(v == k) for k in sorted(set(v))} for g, v in groups.items()})
