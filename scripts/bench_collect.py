"""Collection throughput on this machine: 1 worker vs N workers, side by side in one run, the
median seconds per stage of one scene (reset, render the frame, execute the K candidates), and a
fresh process's first frame with SAPIEN's own BRDF table against the zero one the project gives
(alternating processes).

    python scripts/bench_collect.py --scenes 24 --json docs/bench/collect.json

Throughput is wall clock over ``collect()`` (process start and the one-off first render included,
as a user sees it) and in steady state (worker busy time without the first render).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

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
        # The steady rate leaves out rendering (~40 ms a scene; the process's first render is slower).
        seconds_per_scene=dict(
            reset=timing["reset"] / n_scenes, render=timing["render"] / n_scenes, execute=timing["execute"] / n_scenes
        ),
        first_render_included_s=timing["render"],
        sim_steps_per_s=timing["steps"] / timing["execute"],
        busy_s=busy,
        success_fraction=summary["success_fraction"],
    )


def stage_medians(scenes: int, seed: int, progress: bool = False) -> dict:
    """Median ms per stage over ``scenes`` scenes, after a warm-up render (a process's first is slower)."""
    import numpy as np
    from tqdm import tqdm

    import tmsp_gym
    from agents.failures import FailureInjector
    from tmsp_gym.collect import DEFAULT_ENV_IDS, CollectConfig
    from tmsp_gym.sim import Snapshot, render_frame, run_chunk

    cfg = CollectConfig(out="unused")
    envs = {e: tmsp_gym.make_env(e) for e in DEFAULT_ENV_IDS}
    render_frame(envs[DEFAULT_ENV_IDS[0]])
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
    return dict(k=len(cfg.candidates),
                ms_per_scene_median={k: float(np.median(v)) for k, v in stages.items()})


def first_frame(table: str) -> dict:
    """Seconds to import, make TMSPPick-v1 and render its first frame, in this (fresh) process; with
    ``table="sapien"`` the frame is rendered past ``sensor_frames`` (SAPIEN computes its table)."""
    t0 = time.perf_counter()
    import tmsp_gym
    from tmsp_gym.sim import sensor_frames

    t1 = time.perf_counter()
    env = tmsp_gym.make_env("TMSPPick-v1")
    env.reset(seed=0)
    t2 = time.perf_counter()
    if table == "sapien":
        base: Any = env.unwrapped  # a ManiSkill BaseEnv
        base.get_sensor_images()
    else:
        sensor_frames(env)
    t3 = time.perf_counter()
    env.close()
    return dict(table=table, import_s=t1 - t0, make_and_reset_s=t2 - t1, first_frame_s=t3 - t2)


def first_frames(repeats: int) -> dict:
    """Median first-frame seconds per table over ``repeats`` fresh processes each, run alternately."""
    runs = []
    for _ in range(repeats):
        for table in ("sapien", "zero"):
            cmd = [sys.executable, __file__, "--json", "-", "--first-frame-child", table]
            out = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    median = {t: statistics.median(r["first_frame_s"] for r in runs if r["table"] == t) for t in ("sapien", "zero")}
    return dict(runs=runs, median_first_frame_s=median, ratio_sapien_over_zero=median["sapien"] / median["zero"])


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--scenes", type=int, default=24, help="scenes per run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to compare")
    p.add_argument("--seed", type=int, default=99, help="collection seed")
    p.add_argument("--json", required=True, help="where to write the results")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--first-frame-repeats", type=int, default=3, help="fresh processes per BRDF table")
    p.add_argument("--first-frame-child", choices=("sapien", "zero"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.first_frame_child:  # one of first_frames' processes: its result on stdout
        print(json.dumps(first_frame(a.first_frame_child)))
        return 0
    if a.scenes < 1 or min(a.workers) < 1 or a.first_frame_repeats < 1:
        p.error(f"--scenes, --workers and --first-frame-repeats must be >= 1, got {a.scenes}, {a.workers} "
                f"and {a.first_frame_repeats}")
    setup_logging(a.verbose)
    prepare_outputs(a.json)
    from tmsp.storage import write_json_atomic
    from tmsp_gym.provenance import provenance

    runs = [run(w, a.scenes, a.seed, progress=not a.no_progress) for w in a.workers]
    stages = stage_medians(a.scenes, a.seed, progress=not a.no_progress)
    frames = first_frames(a.first_frame_repeats)
    result = dict(benchmark="collect", runs=runs, stages=stages, first_frame=frames, **provenance())
    write_json_atomic(a.json, result)
    for r in runs:
        print(
            f"workers={r['workers']}: {r['samples_per_s_wall']:.2f} samples/s wall, "
            f"{r['samples_per_s_steady']:.2f} steady; per scene reset {r['seconds_per_scene']['reset']*1e3:.1f} ms, "
            f"render {r['seconds_per_scene']['render']*1e3:.0f} ms (incl. the first render), "
            f"execute {r['seconds_per_scene']['execute']:.2f} s"
        )
    speedup = {"speedup_wall": runs[-1]["samples_per_s_wall"] / runs[0]["samples_per_s_wall"],
               "speedup_steady": runs[-1]["samples_per_s_steady"] / runs[0]["samples_per_s_steady"]}
    print(json.dumps(speedup))
    print(json.dumps(stages))
    print(f"first frame of a fresh process (median s): {json.dumps(frames['median_first_frame_s'])}")
    print(f"bench_collect: {a.workers[-1]} vs {a.workers[0]} workers: {speedup['speedup_wall']:.2f}x wall, "
          f"{speedup['speedup_steady']:.2f}x steady; results in {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
