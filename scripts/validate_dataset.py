"""Check a collected dataset folder: manifest, every shard, and their agreement. Reads, never writes
the dataset; one shard in memory at a time.

    python scripts/validate_dataset.py --data data/paper --json runs/validate-paper.json

Prints each problem as ``file: problem (expected X, got Y)`` and a one-line summary last. Exit code 0
when the dataset is valid, 1 when problems were found, 2 on bad arguments.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from tmsp.cli import make_parser, run_main, setup_logging
from tmsp.storage import write_json_atomic
from tmsp.validate import validate_dataset


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder (manifest.json + HDF5 shards)")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the full report here (JSON)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="do not count shards the manifest lists as missing (a collection still running) as a problem")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    report = validate_dataset(a.data, allow_incomplete=a.allow_incomplete)
    for problem in report["problems"]:
        print(problem["message"])
    if a.json:
        write_json_atomic(a.json, report)
    print(report["summary"])
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(run_main(main))
