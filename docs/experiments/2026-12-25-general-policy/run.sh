#!/usr/bin/env bash
# The general policy's kept policies on lakes it never saw, beside greedy, RH10 and the offline optimiser:
# 4 held-out lakes x 4 fleet sizes x 2 drawn missions (each lake's default budget), then Ypacarai's 20
# validation missions (4 boats) beside the specialist. One evaluate folder per case under OUT, then
# summarise.py writes OUT/tables.csv and prints the tables. Usage: run.sh OUT RUN
set -euo pipefail
OUT=${1:-runs/general-eval}
RUN=${2:-runs/general-1}
mkdir -p "$OUT"
KEPT=$(ls "$RUN"/policies/minute-*.pt | grep -v online | sed 's/^/drl:/' | paste -sd, -)
for lake in heldout-0 heldout-2 heldout-5 heldout-7; do
  for n in 2 3 4 6; do
    lakefleet evaluate --map "$lake" --agents "$n" --missions 2 --seed 1 --quiet --workers 2 \
      --policies "greedy,rh10,sa,$KEPT" --out "$OUT/$lake-$n" | tail -1
  done
done
lakefleet evaluate --scenarios validation --quiet --workers 2 --policies "greedy,drl:pretrained,$KEPT" \
  --out "$OUT/ypacarai-4"
python "$(dirname "$0")/summarise.py" "$OUT" | tee "$OUT/tables.md"
