#!/usr/bin/env bash
# The committed evaluation report (docs/report/): the realistic family end to end on 2 ranks.
#
#   bash jobs/report.sh [OUT] [REPORT]      (defaults /work/data/report-run, docs/report)
#
# 1. generate 96 scenes of jobs/train.toml and the 64 scenes of jobs/heldout.toml;
# 2. features stencil-k5b1-wind (every 2nd saved frame, at most 8,000 rows a scene);
# 3. train the models that exist: ridge, two MLPs (a capacity sweep), a small forest, the
#    spring law material-scaled and material-blind, forcenet at three widths;
# 4. evaluate every model and the physics baselines on the train family's held-out (test)
#    split and on heldout scenes, 1,000 steps, the long horizon on a bounded subset;
# 5. draw the report.
# Every stage resumes: a rerun redoes only what is missing (a model directory with its
# model.json is kept; the evaluation computes only missing (method, scene) pairs). To add a
# model later: train it into OUT/models/NAME and rerun (or `swatch evaluate` with the extra
# directory and the same --out), then `swatch report`.
# Wall time per stage goes to OUT/timing.tsv (and into the report).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/work/data/report-run}
REPORT=${2:-docs/report}
N=${RANKS:-2}
export OMP_NUM_THREADS=1
BIN=.venv/bin
MPI=("$BIN/mpiexec" -n "$N" "$BIN/python" -m mpi4py -m swatch)
mkdir -p "$OUT/models"
TIMING="$OUT/timing.tsv"
[ -f "$TIMING" ] || printf 'stage\tseconds\tfinished\n' > "$TIMING"

stage() {  # stage NAME CMD...: run, append its wall time
  local name=$1; shift
  local t0; t0=$(date +%s.%N)
  echo "== $name: $*"
  "$@"
  local t1; t1=$(date +%s.%N)
  printf '%s\t%.1f\t%s\n' "$name" "$(echo "$t1 - $t0" | bc)" "$(date -Iseconds)" >> "$TIMING"
}

train() {  # train NAME ARGS...: skip a model that is already complete
  local name=$1; shift
  if [ -f "$OUT/models/$name/model.json" ]; then echo "== train $name: done"; return; fi
  stage "train-$name" "${MPI[@]}" train "$OUT/feats" --out "$OUT/models/$name" "$@"
}

stage generate-train "${MPI[@]}" generate jobs/train.toml --out "$OUT/train" --scenes 96 \
  --no-progress
stage generate-heldout "${MPI[@]}" generate jobs/heldout.toml --out "$OUT/heldout" \
  --no-progress
stage features "${MPI[@]}" features "$OUT/train" --out "$OUT/feats" --set stencil-k5b1-wind \
  --every 2 --max-per-scene 8000

train linear --model linear --alpha 1e-3
train mlp-2x64 --model mlp --hidden 64 --depth 2 --epochs 12
train mlp-3x128 --model mlp --hidden 128 --depth 3 --epochs 12
train forest-16x12 --model forest --trees 16 --max-depth 12 --max-samples 0.25 --max-features 0.3
train spring --model spring --dataset "$OUT/train"
train spring-blind --model spring --spring-blind --dataset "$OUT/train"
# forcenet (learned pair forces, docs/forcenet.md): a width sweep at depth 1
for w in 4 8 16; do
  train "forcenet-1x$w" --model forcenet --dataset "$OUT/train" --depth 1 --hidden "$w" \
    --activation relu --fn-frame-stride 4
done
[ "${STOP_AFTER_TRAIN:-0}" = 1 ] && exit 0

# evaluate: every model + the physics baselines; 1,000 steps; methods stable over them go on
# to 100,000 steps on the first 2 scenes of each dataset (--long-scenes bounds the CPU time of
# learned per-vertex models, which cost ~1 ms a step through the Python loop)
stage evaluate "${MPI[@]}" evaluate "$OUT"/models/* baselines \
  --dataset "$OUT/train" --dataset "$OUT/heldout" --out "$OUT/eval" \
  --steps 1000 --long 100000 --long-scenes 2 --max-scenes "${MAX_SCENES:-16}"
stage report "$BIN/python" -m swatch report "$OUT/eval" --out "$REPORT" \
  --timing "$TIMING" --command "bash jobs/report.sh $OUT $REPORT" --size-bins 16,32,48 \
  --notes jobs/report_notes.md
echo "report: $REPORT/README.md"
