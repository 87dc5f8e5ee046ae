#!/usr/bin/env bash
# The general policy on lakes it never saw: 4 held-out lakes x 4 fleet sizes x 2 drawn missions, and
# Ypacaraí's 20 validation missions (4 boats) beside the specialist. Writes one evaluate folder per case under
# $OUT and tables.csv (summarise.py). Usage: run.sh OUT POLICY_AT_START POLICY_TRAINED
set -euo pipefail
OUT=${1:-runs/general-eval}
START=${2:-runs/general-1/policies/minute-0000.0.pt}
TRAINED=${3:-drl:pretrained-general}
mkdir -p "$OUT"
for lake in heldout-0 heldout-2 heldout-5 heldout-7; do
  for n in 2 3 4 6; do
    lakefleet evaluate --map "$lake" --agents "$n" --missions 2 --seed 1 --quiet --workers 2 \
      --policies "greedy,rh10,sa,drl:$START,$TRAINED" --out "$OUT/$lake-$n" | tail -1
  done
done
lakefleet evaluate --scenarios validation --quiet --workers 2 \
  --policies "greedy,drl:pretrained,drl:$START,$TRAINED" --out "$OUT/ypacarai-validation" | tail -1
python "$(dirname "$0")/summarise.py" "$OUT" > "$OUT/tables.md"
cat "$OUT/tables.md"
