"""The main job on shipped defaults. Until the safety filter lands (issue 4) it shows the data
engine: a small collection on the real simulator, and what it holds.

    python scripts/demo.py [--out runs/demo] [--scenes 6]
"""

from __future__ import annotations

import argparse
import sys

from tmsp.data import TMSPDataset
from tmsp_gym.collect import CollectConfig, collect


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/demo", help="dataset folder (default runs/demo)")
    p.add_argument("--scenes", type=int, default=6, help="scenes to collect (default 6)")
    a = p.parse_args(argv)
    cfg = CollectConfig(out=a.out, split_scenes=(a.scenes, 0, 0), scenes_per_shard=3, workers=1)
    summary = collect(cfg)
    ds = TMSPDataset(a.out, "train")
    print(f"{len(ds)} samples in {a.out}; success fraction {ds.labels().mean():.2f}")
    seen = set()
    for i in range(len(ds)):
        it = ds[i]
        if it["seed"] not in seen:
            seen.add(it["seed"])
            print(f"\nscene {it['seed']} ({it['family']}): \"{it['instruction']}\"")
        print(f"  {it['mode']:<20} T={len(it['trajectory']):>3}  {'success' if it['label'] else 'failure'}")
    print(f"\ncollected {summary['samples_collected']} new samples ({summary['shards_skipped']} shards already there)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
