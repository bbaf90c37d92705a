#!/usr/bin/env bash
# Every experiment page, in resumable pieces: one training run per process, each recorded in RECORDS
# (small JSON files, meant to be committed) and skipped once recorded, so a set that outlasts a sitting goes
# on from a fresh clone where it stopped. The viewpoint and qualitative pages score the seed-0 GoRela and M4
# checkpoints under OUT, so they run right after those two runs, on the same machine; each leaves a marker
# in RECORDS once its page is written, because a later clone has no checkpoints to score again.
#
#   bash examples/experiments/run_all.sh                      # RECORDS=docs/experiments/runs/hs4 THREADS=1
#   RECORDS=/path/to/records THREADS=2 bash examples/experiments/run_all.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
RECORDS=${RECORDS:-docs/experiments/runs/hs4}
THREADS=${THREADS:-1}
OUT=${OUT:-results}
common=(--max-epochs 16 --threads "$THREADS")
compare=(python examples/experiments/compare_models.py "${common[@]}" --out "$OUT/compare_models_16ep"
    --records "$RECORDS/compare_models_768")
piece() { echo "== $(date -u +%FT%TZ) $*"; "$@" > /dev/null; }
page() {  # page NAME CMD...: a page piece, skipped once RECORDS/pages/NAME.done exists
    local done="$RECORDS/pages/$1.done"; shift
    if [[ -f $done ]]; then echo "== skip $done"; return; fi
    piece "$@" && mkdir -p "$(dirname "$done")" && date -u +%FT%TZ > "$done"
}

piece "${compare[@]}" --models gorela m4 --seeds 0
page viewpoint_sensitivity python examples/experiments/viewpoint_sensitivity.py "${common[@]}" \
    --checkpoints "$OUT/compare_models_16ep" --out "$OUT/viewpoint_16ep" --docs
page qualitative python examples/experiments/qualitative.py "${common[@]}" \
    --checkpoints "$OUT/compare_models_16ep" --out "$OUT/qualitative_16ep" --docs
for seed in 0 1 2; do
    for model in gorela m4 gatv2 heat m1 m2; do
        piece "${compare[@]}" --models "$model" --seeds "$seed"
    done
done
piece "${compare[@]}" --docs
piece python examples/experiments/sample_efficiency.py "${common[@]}" --out "$OUT/sample_efficiency_16ep" \
    --records "$RECORDS/sample_efficiency_768" --full-split-runs "$RECORDS/compare_models_768" --docs
echo "== $(date -u +%FT%TZ) done"
