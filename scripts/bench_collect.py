"""Collection throughput on this machine: 1 worker vs N workers, side by side in one run, and the
median seconds per stage of one scene (reset, render the frame, execute the K candidates).

    python scripts/bench_collect.py --scenes 24 --json docs/bench/collect.json

Throughput is wall clock over ``collect()`` (process start and the one-off shader compilation
included, as a user sees it) and in steady state (worker busy time without the first render).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging


def run(workers: int, scenes: int, seed: int, progress: bool = False) -> dict:
    from agents.factories import CandidateSlotsFactory  # heavy (torch, ManiSkill): after the arguments
    from tmsp_gym.collect import CollectConfig, collect

    with tempfile.TemporaryDirectory() as tmp:
        cfg = CollectConfig(
            out=str(Path(tmp) / "ds"), split_scenes=(scenes, 0, 0), seed=seed, workers=workers,
            scenes_per_shard=max(1, scenes // (4 * workers)), progress=progress,
        )
        t0 = time.perf_counter()
        summary = collect(cfg, CandidateSlotsFactory(cfg.candidates))
        wall = time.perf_counter() - t0
    timing = summary["timing"]
    n_scenes = timing["scenes"]
    busy = timing["reset"] + timing["render"] + timing["execute"]
    return dict(
        workers=workers,
        scenes=n_scenes,
        samples=summary["samples_collected"],
        wall_s=wall,
        samples_per_s_wall=summary["samples_collected"] / wall,
        # Per worker, excluding start-up; times workers for the machine's steady-state rate.
        samples_per_s_steady=summary["samples_collected"] / (timing["execute"] + timing["reset"]) * workers,
        # The steady rate leaves out rendering (~40 ms a scene, dominated by the one-off compile here).
        seconds_per_scene=dict(
            reset=timing["reset"] / n_scenes, render=timing["render"] / n_scenes, execute=timing["execute"] / n_scenes
        ),
        first_render_included_s=timing["render"],
        sim_steps_per_s=timing["steps"] / timing["execute"],
        busy_s=busy,
        success_fraction=summary["success_fraction"],
    )


def stage_medians(scenes: int, seed: int, progress: bool = False) -> dict:
    """Median ms per stage over ``scenes`` scenes, after a warm-up render (shader compilation)."""
    import numpy as np
    from tqdm import tqdm

    import tmsp_gym
    from agents.failures import FailureInjector
    from tmsp_gym.collect import DEFAULT_ENV_IDS, CollectConfig
    from tmsp_gym.sim import Snapshot, render_frame, run_chunk

    cfg = CollectConfig(out="unused")
    envs = {e: tmsp_gym.make_env(e) for e in DEFAULT_ENV_IDS}
    t0 = time.perf_counter()
    render_frame(envs[DEFAULT_ENV_IDS[0]])
    compile_s = time.perf_counter() - t0
    stages: dict[str, list[float]] = {"reset": [], "render": [], "execute_k": [], "snapshot_restore": []}
    for i in tqdm(range(scenes), desc="stages", unit="scene", disable=not progress):
        env = envs[DEFAULT_ENV_IDS[i % 3]]
        t0 = time.perf_counter()
        env.reset(seed=seed + i)
        t1 = time.perf_counter()
        render_frame(env)
        t2 = time.perf_counter()
        snap = Snapshot(env)
        injector = FailureInjector(env, np.random.default_rng(i))
        restore = 0.0
        for slot in cfg.candidates:
            r0 = time.perf_counter()
            snap.restore()
            restore += time.perf_counter() - r0
            run_chunk(env, injector.propose(mode="expert" if slot == "failure" else slot).actions, cfg.settle_steps)
        t3 = time.perf_counter()
        for k, v in (("reset", t1 - t0), ("render", t2 - t1), ("execute_k", t3 - t2), ("snapshot_restore", restore)):
            stages[k].append(v * 1e3)
    for env in envs.values():
        env.close()
    return dict(first_render_compile_s=compile_s, k=len(cfg.candidates),
                ms_per_scene_median={k: float(np.median(v)) for k, v in stages.items()})


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--scenes", type=int, default=24, help="scenes per run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to compare")
    p.add_argument("--seed", type=int, default=99, help="collection seed")
    p.add_argument("--json", required=True, help="where to write the results")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    if a.scenes < 1 or min(a.workers) < 1:
        p.error(f"--scenes and --workers must be >= 1, got {a.scenes} and {a.workers}")
    setup_logging(a.verbose)
    prepare_outputs(a.json)
    from tmsp.storage import write_json_atomic
    from tmsp_gym.provenance import provenance

    runs = [run(w, a.scenes, a.seed, progress=not a.no_progress) for w in a.workers]
    stages = stage_medians(a.scenes, a.seed, progress=not a.no_progress)
    result = dict(benchmark="collect", runs=runs, stages=stages, **provenance())
    write_json_atomic(a.json, result)
    for r in runs:
        print(
            f"workers={r['workers']}: {r['samples_per_s_wall']:.2f} samples/s wall, "
            f"{r['samples_per_s_steady']:.2f} steady; per scene reset {r['seconds_per_scene']['reset']*1e3:.1f} ms, "
            f"render {r['seconds_per_scene']['render']*1e3:.0f} ms (incl. shader compile), "
            f"execute {r['seconds_per_scene']['execute']:.2f} s"
        )
    speedup = {"speedup_wall": runs[-1]["samples_per_s_wall"] / runs[0]["samples_per_s_wall"],
               "speedup_steady": runs[-1]["samples_per_s_steady"] / runs[0]["samples_per_s_steady"]}
    print(json.dumps(speedup))
    print(json.dumps(stages))
    print(f"bench_collect: {a.workers[-1]} vs {a.workers[0]} workers: {speedup['speedup_wall']:.2f}x wall, "
          f"{speedup['speedup_steady']:.2f}x steady; results in {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
