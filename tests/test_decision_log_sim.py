"""The decision log of the real filter on TMSPPick-v1 with the shipped predictor."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def test_two_episodes_of_the_real_filter_write_a_valid_log(tmsp_gym_module, tmp_path):
    from agents.expert import ScriptedExpert
    from agents.failures import FailureInjector
    from tmsp import TMSPPredictor
    from tmsp.evaluate import evaluate_checkpoint
    from tmsp.storage import read_shard
    from tmsp.validate import validate_dataset
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    env = tmsp_gym_module.make_env("TMSPPick-v1", cpu_gym_wrapper=True)
    f = TMSPSafetyFilter(env, TMSPPredictor.from_pretrained(), threshold=0.5,
                         config=FilterConfig(audit=True, log_dir=str(tmp_path / "log")))
    records, first_frames = [], []
    for seed in (5, 6):
        f.reset(seed=seed)
        first_frames.append(f.adapter.frame().copy())
        wrong = FailureInjector(env, np.random.default_rng(seed)).propose(mode="wrong_object")
        records.append((seed, f.step(wrong)[4]["tmsp"]))
        records.append((seed, f.step(ScriptedExpert(env).propose())[4]["tmsp"]))
    f.close()
    labelled = [(seed, r) for seed, r in records if r["executed"] or r["audit"]["would_succeed"] != [None]]
    assert len(labelled) == 4  # audit on: every decision gets a label, executed or audited
    report = validate_dataset(tmp_path / "log")
    assert report["ok"], report["problems"]
    scenes = [s for p in sorted((tmp_path / "log").glob("*.h5")) for s in read_shard(p)]
    assert len(scenes) == 4
    for scene, (seed, record) in zip(scenes, labelled):
        (sample,) = scene.samples
        outcome = record["chunk_success"] if record["executed"] else record["audit"]["would_succeed"][0]
        assert (sample.mode, sample.label) == ("executed" if record["executed"] else "audited", outcome)
        assert sample.p_success == record["p_success"]
        assert (scene.env_id, scene.family, scene.episode_seed) == ("TMSPPick-v1", "pick", seed)
        assert scene.frame.shape == (128, 128, 3) and np.any(scene.intrinsics != 0)
        np.testing.assert_array_equal(scene.start_frame, first_frames[(seed - 5)])
        assert len(sample.planned) == len(sample.actions)
    # Evaluating the shipped predictor on the log gives back the filter's p: the log holds its inputs.
    result = evaluate_checkpoint(tmp_path / "log", "train", None)
    np.testing.assert_allclose(result["predictions"]["p"], [r["p_success"] for _, r in labelled], atol=1e-4)
    assert list(result["per_env"]) == ["TMSPPick-v1"] and result["per_env"]["TMSPPick-v1"]["n"] == len(labelled)


def test_a_benchmark_episode_logs_its_decisions(tmsp_gym_module, tmp_path):
    import json

    from agents.factories import policy_factory
    from tmsp.validate import validate_dataset
    from tmsp_gym.benchmark import BenchConfig, EpisodeJob, play_episode

    cfg = BenchConfig(env_ids=("TMSPPick-v1",), policies=("noisy_expert",), modes=("off", "reject"), episodes=1,
                      blocks=(0,), role="dev", log_dir=str(tmp_path / "log"), progress=False)
    job = EpisodeJob("TMSPPick-v1", "noisy_expert", "reject", cfg.seeds[0], policy_factory("noisy_expert"), (), 0.5, cfg)
    counts, _ = play_episode(job)
    assert validate_dataset(tmp_path / "log")["ok"]
    manifest = json.loads((tmp_path / "log" / "manifest.json").read_text())
    labelled = counts["executed"] + counts["false_rejections"] + counts["true_rejections"]  # audit on: all labelled
    assert manifest["splits"]["train"]["samples"] == labelled >= 1
