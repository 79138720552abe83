"""Check a collected dataset folder: manifest, every shard, and their agreement. Reads, never writes
the dataset (except with --record-checksums); one shard in memory at a time.

    python scripts/validate_dataset.py --data data/paper --json runs/validate-paper.json
    python scripts/validate_dataset.py --data data/paper --record-checksums  # once, for an older dataset

Each shard whose SHA-256 the manifest records (``shard_sha256``; the collector records them) is
verified. For a dataset collected before that, --record-checksums writes them into its manifest, only
if it validates with no problems: it trusts the shards as they are now, so it finds only changes made
afterwards. It rewrites manifest.json (atomically), so a training state tied to the old manifest's
hash sees a changed dataset.

Prints each problem as ``file: problem (expected X, got Y)`` and a one-line summary last. Exit code 0
when the dataset is valid, 1 when problems were found (with --record-checksums: nothing written), 2 on
bad arguments.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from tmsp.cli import make_parser, run_main, setup_logging
from tmsp.storage import write_json_atomic
from tmsp.validate import MANIFEST, record_checksums, validate_dataset


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder (manifest.json + HDF5 shards)")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the full report here (JSON)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="do not count shards the manifest lists as missing (a collection still running) as a problem")
    p.add_argument("--record-checksums", action="store_true",
                   help="if the dataset validates with no problems, write every shard's SHA-256 into its manifest; "
                        "trusts the files as they are now (for datasets collected before checksums were recorded)")
    a = p.parse_args(argv)
    if a.record_checksums and a.allow_incomplete:
        p.error("--record-checksums needs a complete dataset: drop --allow-incomplete")
    setup_logging(a.verbose)
    if a.record_checksums:
        report = record_checksums(a.data)
    else:
        report = validate_dataset(a.data, allow_incomplete=a.allow_incomplete)
    for problem in report["problems"]:
        print(problem["message"])
    if a.json:
        write_json_atomic(a.json, report)
    if a.record_checksums:
        print(f"recorded {report['checksums_recorded']} shard checksums in {a.data}/{MANIFEST}" if report["ok"]
              else f"checksums not recorded: the dataset has problems; {MANIFEST} is unchanged")
    print(report["summary"])
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(run_main(main))
