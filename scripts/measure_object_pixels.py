"""How many pixels each object covers in the 128x128 base camera (does the frame show every object?).

    python scripts/measure_object_pixels.py --scenes 30 --json docs/bench/object_pixels.json
"""

from __future__ import annotations

import sys

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging


def visible_pixels(env, seed: int) -> list[int]:
    env.reset(seed=seed)
    obs = env.unwrapped.get_obs()
    seg = obs["sensor_data"]["base_camera"]["segmentation"][0, ..., 0].cpu().numpy()
    task = env.unwrapped.task_spec()
    actors = [task.target_actor, *task.distractor_actors]
    return [int((seg == a.per_scene_id[0].item()).sum()) for a in actors]


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--scenes", type=int, default=30, help="scenes per task")
    p.add_argument("--json", required=True, help="where to write the results")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.scenes < 1:
        p.error(f"--scenes must be >= 1, got {a.scenes}")
    setup_logging(a.verbose)
    prepare_outputs(a.json)
    import numpy as np
    from tqdm import tqdm

    import tmsp_gym
    from tmsp.storage import write_json_atomic
    from tmsp_gym.envs import TASK_FAMILIES
    from tmsp_gym.provenance import provenance

    result = {}
    for family, env_id in TASK_FAMILIES.items():
        env = tmsp_gym.make_env(env_id, obs_mode="rgb+segmentation")
        seeds = tqdm(range(1000, 1000 + a.scenes), desc=family, unit="scene", disable=a.no_progress)
        pixels = np.array([n for s in seeds for n in visible_pixels(env, s)])
        env.close()
        result[family] = dict(
            objects=len(pixels), min=int(pixels.min()), p5=float(np.percentile(pixels, 5)),
            median=float(np.median(pixels)), fully_hidden=int((pixels == 0).sum()),
            under_20_px=int((pixels < 20).sum()),
        )
        print(f"{family}: {result[family]}")
    write_json_atomic(a.json, dict(camera="base_camera 128x128", per_family=result, **provenance()))
    hidden = sum(r["fully_hidden"] for r in result.values())
    smallest = min(r["min"] for r in result.values())
    print(f"measure_object_pixels: {sum(r['objects'] for r in result.values())} objects, {hidden} fully hidden, "
          f"smallest {smallest} px -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
