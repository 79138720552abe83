"""Collect scenes for training the grounding locator: each seeded scene's frame and instruction, and
where its target object and destination are in the frame (read from the simulator).

    python scripts/collect_grounding.py --out data/grounding/part0.npz --scenes 6000 --seed-offset 0
    python scripts/collect_grounding.py --out data/grounding/part1.npz --scenes 6000 --seed-offset 6000

Scene i of a run has seed GROUNDING_SEED_BASE + seed offset + i (disjoint from the datasets', the BC
policy's and the benchmark's); the env ids take turns. No chunk is executed: one reset and one render
per scene (~0.1 s on this CPU), so many more scenes than a success dataset holds.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence

from agents.factories import LEAD_INS, lead_in_factory
from tmsp.cli import make_parser, run_main, setup_logging
from tmsp_gym.camera import CameraJitter
from tmsp_gym.grounding import GROUNDING_SEED_BASE, collect_grounding_scenes, save_grounding_scenes

DEFAULT_ENV_IDS = ["TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1"]


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--out", required=True, help="output .npz (written whole, then renamed)")
    p.add_argument("--scenes", type=int, required=True, help="scenes to collect")
    p.add_argument("--seed-offset", type=int, default=0, help="first seed, past GROUNDING_SEED_BASE")
    p.add_argument("--env-ids", nargs="+", default=DEFAULT_ENV_IDS, help="tasks, in turn")
    p.add_argument("--camera-size", type=int, default=128, help="frame width = height in pixels")
    p.add_argument("--lead-in", default=None, metavar="NAME|SPEC",
                   help="run this policy's chunks until one fails before the frame, the state after a failure "
                        f"(one of {', '.join(LEAD_INS)} or package.module:factory)")
    p.add_argument("--camera-jitter", default=None, metavar="YAW,PITCH,SHIFT",
                   help="move the camera per scene by its seed, as collect_dataset.py's --camera-jitter (default: fixed)")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    try:
        jitter = CameraJitter.parse(a.camera_jitter) if a.camera_jitter is not None else None
    except ValueError as e:
        p.error(f"--camera-jitter: {e}")
    if a.scenes < 1 or a.seed_offset < 0:
        raise ValueError(f"--scenes must be >= 1 and --seed-offset >= 0, got {a.scenes}, {a.seed_offset}")
    lead_in = lead_in_factory(a.lead_in) if a.lead_in is not None else None  # checked before any env is made
    t0 = time.perf_counter()
    seeds = [GROUNDING_SEED_BASE + a.seed_offset + i for i in range(a.scenes)]
    scenes = collect_grounding_scenes(a.env_ids, seeds, a.camera_size, lead_in, jitter)
    path = save_grounding_scenes(a.out, scenes)
    print(json.dumps(dict(out=str(path), scenes=len(seeds), lead_in=a.lead_in, camera_jitter=a.camera_jitter, seconds=round(time.perf_counter() - t0, 1))))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
