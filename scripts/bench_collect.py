"""Collection throughput on this machine: 1 worker vs N workers, side by side in one run.

    python scripts/bench_collect.py --scenes 24 --json docs/bench/collect.json

Writes samples/s (wall clock, including process start and shader compilation, and in steady state)
and seconds per scene for each stage (reset, render, execute K candidates).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from tmsp.storage import write_json_atomic
from tmsp_gym.collect import CollectConfig, collect
from tmsp_gym.provenance import provenance


def run(workers: int, scenes: int, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = CollectConfig(
            out=str(Path(tmp) / "ds"), split_scenes=(scenes, 0, 0), seed=seed, workers=workers,
            scenes_per_shard=max(1, scenes // (4 * workers)), progress=False,
        )
        t0 = time.perf_counter()
        summary = collect(cfg)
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
        seconds_per_scene=dict(
            reset=timing["reset"] / n_scenes, render=timing["render"] / n_scenes, execute=timing["execute"] / n_scenes
        ),
        first_render_included_s=timing["render"],
        sim_steps_per_s=timing["steps"] / timing["execute"],
        busy_s=busy,
        success_fraction=summary["success_fraction"],
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=24, help="scenes per run (default 24)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to compare (default 1 2)")
    p.add_argument("--seed", type=int, default=99, help="collection seed (default 99)")
    p.add_argument("--json", required=True, help="where to write the results")
    a = p.parse_args(argv)
    runs = [run(w, a.scenes, a.seed) for w in a.workers]
    result = dict(benchmark="collect", runs=runs, **provenance())
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(a.json, result)
    for r in runs:
        print(
            f"workers={r['workers']}: {r['samples_per_s_wall']:.2f} samples/s wall, "
            f"{r['samples_per_s_steady']:.2f} steady; per scene reset {r['seconds_per_scene']['reset']*1e3:.1f} ms, "
            f"render {r['seconds_per_scene']['render']*1e3:.0f} ms (incl. first compile), "
            f"execute {r['seconds_per_scene']['execute']:.2f} s"
        )
    print(json.dumps({"speedup_wall": runs[-1]["samples_per_s_wall"] / runs[0]["samples_per_s_wall"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
