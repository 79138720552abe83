"""Predictor speed on this CPU, with the simulator's frame render measured in the same run.

    python scripts/bench_predictor.py --json docs/bench/predictor.json [--checkpoint C] [--runs 200]

model-only: the model on precomputed features (batch 1 and 64), ms per sample (every member of
an ensemble);
end-to-end: ``predict_proba`` for one decision (a new frame, a cached instruction, one trajectory);
and, for a predictor that reads it, with the episode's first frame as the filter passes it;
render: ManiSkill rendering one 128x128 base-camera frame (TMSPPick-v1).
All figures are medians over ``--runs`` repetitions after warm-up.
"""

from __future__ import annotations

import statistics
import sys
import time

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging


def median_ms(fn, runs: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def feature_batch(cfg, b: int) -> dict:
    import torch

    return dict(
        img_global=torch.randn(b, 1280), img_high=torch.randn(b, 1280, 4, 4), img_mid=torch.randn(b, 112, 8, 8),
        img_fine=torch.randn(b, 40, 16, 16), img_rgb=torch.rand(b, 3, 32, 32),
        text=torch.randn(b, 12, 384), text_mask=torch.ones(b, 12, dtype=torch.bool),
        traj=torch.randn(b, cfg.traj_resample, cfg.traj_channels), traj_len=torch.full((b,), 40),
    )


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped one)")
    p.add_argument("--runs", type=int, default=200, help="timed repetitions per figure")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--json", required=True, help="where to write the results")
    a = p.parse_args(argv)
    if a.runs < 1 or a.threads < 1:
        p.error(f"--runs and --threads must be >= 1, got {a.runs} and {a.threads}")
    setup_logging(a.verbose)
    prepare_outputs(a.json)
    import numpy as np
    import torch

    from tmsp.predictor import TMSPPredictor
    from tmsp.storage import write_json_atomic

    torch.set_num_threads(a.threads)
    predictor = TMSPPredictor.from_pretrained(a.checkpoint)
    models, cfg = [m for m, _ in predictor.members], predictor.model.cfg
    result: dict = dict(threads=a.threads, runs=a.runs, members=len(models))
    with torch.no_grad():
        for b in (1, 64):
            batch = feature_batch(cfg, b)
            result[f"model_only_ms_per_sample_batch{b}"] = median_ms(
                lambda batch=batch: [m(batch) for m in models], a.runs) / b
    rng = np.random.default_rng(0)
    traj = [rng.normal(size=(40, 8)).astype(np.float32)]
    cams = [(np.eye(3), np.eye(3, 4))] if predictor.needs_camera else None
    text = ["pick up the red cube"]

    def decision():
        frame = rng.integers(0, 256, size=(1, 128, 128, 3), dtype=np.uint8)  # a new frame every call
        predictor.predict_proba(frame, text, traj, cameras=cams)

    result["end_to_end_ms_per_decision_batch1"] = median_ms(decision, a.runs)
    if predictor.reads_start_frames:  # as the safety filter calls it: the episode's first frame, encoded once
        start = rng.integers(0, 256, size=(1, 128, 128, 3), dtype=np.uint8)

        def decision_with_start():
            frame = rng.integers(0, 256, size=(1, 128, 128, 3), dtype=np.uint8)
            predictor.predict_proba(frame, text, traj, cameras=cams, start_images=start)

        result["end_to_end_ms_per_decision_batch1_start_frame"] = median_ms(decision_with_start, a.runs)
    import tmsp_gym
    from tmsp_gym.provenance import provenance
    from tmsp_gym.sim import render_frame

    env = tmsp_gym.make_env("TMSPPick-v1")
    env.reset(seed=0)
    result["maniskill_render_128_ms"] = median_ms(lambda: render_frame(env), max(20, a.runs // 4))
    env.close()
    result["end_to_end_over_render"] = result["end_to_end_ms_per_decision_batch1"] / result["maniskill_render_128_ms"]
    result.update(provenance())
    write_json_atomic(a.json, result)
    for k, v in result.items():
        if isinstance(v, float):
            print(f"{k}: {v:.3f}")
    print(f"bench_predictor: {result['end_to_end_ms_per_decision_batch1']:.1f} ms a decision, "
          f"{result['end_to_end_over_render']:.2f}x a frame render; results in {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
