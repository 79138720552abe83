"""Figures for docs/RESULTS.md: a reliability diagram from an evaluation JSON, and qualitative
test examples (frame, instruction, trajectory drawn, p_success, label).

    python scripts/results_figures.py --data data/paper --eval-json docs/bench/eval_default.json \
        --out-dir docs/figures
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from tmsp.cli import make_parser, run_main, setup_logging

if TYPE_CHECKING:
    import numpy as np

    from tmsp.data import TMSPDataset


def reliability_png(p: np.ndarray, y: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from tmsp.metrics import reliability_curve

    curve = reliability_curve(p, y, bins=10)
    fig, ax = plt.subplots(figsize=(4, 4), dpi=120)
    centers = (np.array(curve["edges"][:-1]) + np.array(curve["edges"][1:])) / 2
    ax.bar(centers, np.nan_to_num(curve["accuracy"]), width=0.09, alpha=0.7, label="observed success rate")
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    ax.set_xlabel("predicted p(success)")
    ax.set_ylabel("fraction that succeeded")
    ax.set_title("Reliability on the test split")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def examples_png(ds: TMSPDataset, p: np.ndarray, threshold: float, path: Path, n: int = 8) -> None:
    """Right and wrong predictions, half each where possible."""
    import cv2
    import numpy as np

    from tmsp_gym.visualize import caption, draw_trajectory, grid

    y = ds.labels()
    right = [i for i in range(len(ds)) if (p[i] >= threshold) == y[i]]
    wrong = [i for i in range(len(ds)) if (p[i] >= threshold) != y[i]]
    rng = np.random.default_rng(0)
    picks = list(rng.choice(right, min(len(right), n - min(len(wrong), n // 2)), replace=False))
    picks += list(rng.choice(wrong, min(len(wrong), n // 2), replace=False)) if wrong else []
    tiles = []
    for i in picks:
        it = ds[int(i)]
        color = (40, 200, 40) if it["label"] else (230, 40, 40)
        img = draw_trajectory(it["image"], it["trajectory"], it["intrinsics"], it["extrinsics"], color)
        verdict = "right" if (p[i] >= threshold) == bool(it["label"]) else "WRONG"
        tiles.append(caption(img, [f'"{it["instruction"]}"', f"{it['mode']}: {'success' if it['label'] else 'failure'}",
                                   f"p(success) = {p[i]:.2f} ({verdict})"]))
    cv2.imwrite(str(path), cv2.cvtColor(grid(tiles, 4), cv2.COLOR_RGB2BGR))


def main(argv=None) -> int:
    ap = make_parser(__doc__)
    ap.add_argument("--data", required=True, help="the dataset the evaluation ran on")
    ap.add_argument("--eval-json", required=True, help="written by evaluate_tmsp.py on the test split")
    ap.add_argument("--out-dir", default="docs/figures", help="where the two PNGs go")
    a = ap.parse_args(argv)
    setup_logging(a.verbose)
    import numpy as np

    from tmsp.data import TMSPDataset

    try:
        ev = json.loads(Path(a.eval_json).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{a.eval_json} is not valid JSON ({error})") from error
    if not isinstance(ev, dict) or "predictions" not in ev or "split" not in ev:
        raise ValueError(f"{a.eval_json} has no predictions: is it a JSON written by evaluate_tmsp.py?")
    ds = TMSPDataset(a.data, ev["split"])
    p, y = np.array(ev["predictions"]["p"]), np.array(ev["predictions"]["label"]).astype(bool)
    if len(p) != len(ds):
        raise ValueError(f"{a.eval_json} holds {len(p)} predictions, {a.data} {ev['split']} has {len(ds)} samples")
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    reliability_png(p, y, out / "reliability.png")
    examples_png(ds, p, ev["threshold"], out / "examples.png")
    print(f"wrote {out / 'reliability.png'} and {out / 'examples.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
