"""Grounding labels of a dataset: where each scene's target object and destination are in its frame.

    python scripts/grounding_labels.py --data data/paper data/bc data/bc2

For every scene, resets its env to the scene's seed (as the collector did) and projects the task's
target object and destination (none for pick) into the frame. Writes DIR/features/grounding.npz
(tied to DIR/manifest.json by its SHA-256), which training a "grounded" model needs, and prints a
summary per dataset: labels in the frame, scenes whose reset drew another instruction than the one
collected, and how far expert grasp (release) points are from the target (destination) in cm.
Exit code 1 if any scene's instruction differs (the reset did not rebuild the collected scene).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folders (manifest.json + shards)")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    from tmsp_gym.grounding import write_grounding_labels  # heavy (simulator): after the arguments

    ok = True
    for root in a.data:
        summary = write_grounding_labels(root)
        ok &= not summary["instruction_mismatch"]
        print(json.dumps({"data": root, **summary}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(run_main(main))
