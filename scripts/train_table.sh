#!/usr/bin/env bash
# Train every variant x seed of the results table, two runs at a time (one thread each), then
# aggregate. Usage: scripts/train_table.sh DATA RUNS "full no_traj ..." "0 1 2 3 4" [EPOCHS]
set -euo pipefail
data=$1; runs=$2; variants=$3; seeds=$4; epochs=${5:-40}
py=${PYTHON:-.venv/bin/python}
mkdir -p "$runs"
"$py" -c "from tmsp.features import load_or_extract as f; [f('$data', s) for s in ('train','val','test')]"
for v in $variants; do for s in $seeds; do
  [ -f "$runs/$v-s$s/results.json" ] || echo "$v $s"
done; done | xargs -P 2 -L 1 sh -c '"$0" scripts/train_tmsp.py --data "'"$data"'" --out "'"$runs"'/$1-s$2" \
  --variant "$1" --seed "$2" --epochs '"$epochs"' --patience 4 --lr 5e-4 --threads 1 --no-progress > "'"$runs"'/$1-s$2.log" 2>&1 && tail -n 2 "'"$runs"'/$1-s$2.log" | head -n 1' "$py"
"$py" scripts/results_table.py --runs "$runs" --json "$runs/table.json"
