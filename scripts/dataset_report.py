"""Describe a collected dataset: success rates per split, task family, task (env id) and mode, trajectory
lengths, and a picture of sample frames with their instructions and candidate trajectories.

    python scripts/dataset_report.py --data data/paper --json docs/bench/data_stats.json --figure docs/figures/samples.png
"""

from __future__ import annotations

import logging
import sys
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging

if TYPE_CHECKING:
    from tmsp.data import TMSPDataset

GREEN, RED = (40, 200, 40), (230, 40, 40)
log = logging.getLogger("dataset_report")


def rates(ds: TMSPDataset) -> dict:
    import numpy as np

    table: dict = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    lengths = []
    for scene in ds.scenes:
        for s in scene.samples:
            for key in (("family", scene.family), ("mode", s.mode), ("family_mode", f"{scene.family}/{s.mode}"),
                        ("env", scene.env_id), ("env_mode", f"{scene.env_id}/{s.mode}")):
                cell = table[key[0]][key[1]]
                cell[0] += int(s.label)
                cell[1] += 1
            lengths.append(len(s.planned))
    out: dict[str, Any] = {
        kind: {k: dict(success=v[0], n=v[1], rate=v[0] / v[1]) for k, v in sorted(cells.items())}
        for kind, cells in table.items()
    }
    out["trajectory_length"] = (  # None for an empty split (a dataset of 1 or 2 scenes is all train)
        dict(min=int(np.min(lengths)), median=float(np.median(lengths)), max=int(np.max(lengths))) if lengths else None
    )
    return out


def sample_figure(ds: TMSPDataset, n_scenes: int, path: Path) -> bool:
    """One tile per scene: both an expert (green) and a failed candidate (red) drawn on the frame."""
    import cv2
    import numpy as np

    from tmsp_gym.visualize import caption, draw_trajectory, grid

    tiles = []
    families: defaultdict[str, int] = defaultdict(int)
    for scene in ds.scenes:
        if families[scene.family] >= n_scenes // 3 + 1:
            continue
        good = next((s for s in scene.samples if s.label), None)
        bad = next((s for s in scene.samples if not s.label), None)
        if good is None or bad is None:
            continue
        img = draw_trajectory(scene.frame, good.planned, scene.intrinsics, scene.extrinsics, GREEN)
        over = draw_trajectory(scene.frame, bad.planned, scene.intrinsics, scene.extrinsics, RED)
        img = np.where((over != cv2.resize(scene.frame, over.shape[:2][::-1], interpolation=cv2.INTER_NEAREST)), over, img)
        tiles.append(caption(img, [f'"{scene.instruction}"', f"green: {good.mode} (success)", f"red: {bad.mode} (failure)"]))
        families[scene.family] += 1
        if len(tiles) == n_scenes:
            break
    if not tiles:
        log.warning("no figure: no test scene has both a success and a failure to draw")
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(grid(tiles, 4), cv2.COLOR_RGB2BGR))
    return True


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder (manifest.json + shards)")
    p.add_argument("--json", required=True, help="where to write the statistics")
    p.add_argument("--figure", default=None, help="PNG of sample frames (from the test split)")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    from tmsp.data import TMSPDataset, load_manifest
    from tmsp.storage import write_json_atomic

    manifest = load_manifest(a.data)
    prepare_outputs(a.json, a.figure)
    stats = dict(splits=manifest["splits"], complete=manifest["complete"])
    wrote_figure = False
    for split in ("train", "val", "test"):
        ds = TMSPDataset(a.data, split)
        stats[split] = rates(ds)
        if split == "test" and a.figure:
            wrote_figure = sample_figure(ds, 8, Path(a.figure))
    write_json_atomic(a.json, stats)
    for split in ("train", "val", "test"):
        s = manifest["splits"][split]
        print(f"{split}: {s.get('samples', 0)} samples, {s.get('success', 0) / max(1, s.get('samples', 1)):.3f} success")
    total = sum(manifest["splits"][s].get("samples", 0) for s in ("train", "val", "test"))
    figure = f" and {a.figure}" if a.figure and wrote_figure else ""
    print(f"dataset_report: {total} samples of {a.data} (complete={manifest['complete']}) -> {a.json}{figure}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
