#!/usr/bin/env bash
# Train every variant x seed of the results table, two runs at a time (one thread each), then
# aggregate. Usage: scripts/train_table.sh DATA RUNS "full no_traj ..." "0 1 2 3 4" [EPOCHS]
set -euo pipefail
usage() {
  cat <<EOF
usage: $0 DATA RUNS VARIANTS SEEDS [EPOCHS]

Train every variant x seed of the results table, two runs at a time (one thread each), then write
RUNS/table.json with scripts/results_table.py. Finished runs (RUNS/<variant>-s<seed>/results.json)
are skipped, so re-running resumes.

  DATA      dataset folder (manifest.json + shards)
  RUNS      folder for the run folders and their logs (created)
  VARIANTS  quoted, space-separated model variants, e.g. "full no_traj"
  SEEDS     quoted, space-separated seeds, e.g. "0 1 2 3 4"
  EPOCHS    maximum epochs per run (default: 40)

Environment: PYTHON, the interpreter (default: .venv/bin/python).

example: $0 data/paper runs/table "traj_in_image full no_traj" "0 1 2 3 4" 15
EOF
}
if [ "${1:-}" = "-h" ] || [ "${1:-}" = "--help" ]; then usage; exit 0; fi
if [ $# -lt 4 ] || [ $# -gt 5 ]; then
  echo "error: expected 4 or 5 arguments, got $#" >&2; usage >&2; exit 2
fi
data=$1; runs=$2; variants=$3; seeds=$4; epochs=${5:-40}
if [ ! -f "$data/manifest.json" ]; then
  echo "error: $data/manifest.json not found: is $data a dataset folder written by collect_dataset.py?" >&2; exit 2
fi
case $epochs in ''|*[!0-9]*) echo "error: EPOCHS must be a positive integer, got '$epochs'" >&2; exit 2;; esac
py=${PYTHON:-.venv/bin/python}
mkdir -p "$runs"
"$py" -c "from tmsp.features import load_or_extract as f; [f('$data', s) for s in ('train','val','test')]"
for v in $variants; do for s in $seeds; do
  [ -f "$runs/$v-s$s/results.json" ] || echo "$v $s"
done; done | xargs -P 2 -L 1 sh -c '"$0" scripts/train_tmsp.py --data "'"$data"'" --out "'"$runs"'/$1-s$2" \
  --variant "$1" --seed "$2" --epochs '"$epochs"' --patience 4 --lr 5e-4 --threads 1 --no-progress > "'"$runs"'/$1-s$2.log" 2>&1 && tail -n 1 "'"$runs"'/$1-s$2.log"' "$py"
"$py" scripts/results_table.py --runs "$runs" --json "$runs/table.json"
