#!/usr/bin/env bash
# Issue 12's measurements, end to end (docs/forcenet.md has the numbers they gave):
# data, the width x depth sweep of forcenet, reference models, rollouts on held-out scenes.
# Resumable: every step skips what is already on disk. Data and results go under $OUT
# (default /work/data), never into the repository. One experiment at a time, one thread:
#   OUT=/work/data NP=1 bash jobs/forcenet.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/work/data}
NP=${NP:-1}                       # ranks for training (2 to use the data-parallel path)
export OMP_NUM_THREADS=1
PY=.venv/bin/python
MPI=(timeout 7200 .venv/bin/mpiexec -n "$NP" "$PY" -m mpi4py -m swatch)

# 1. data: 192 scenes of the realistic family (its config split: 149 train / 17 val / 26
#    test) and the separate held-out family (sizes up to 56, seed 1000, 64 scenes)
[ -f "$OUT/fn-train/dataset.json" ] || timeout 3600 .venv/bin/mpiexec -n 2 "$PY" -m mpi4py \
    -m swatch generate jobs/train.toml --out "$OUT/fn-train" --scenes 192
[ -f "$OUT/fn-heldout/dataset.json" ] || timeout 3600 .venv/bin/mpiexec -n 2 "$PY" -m mpi4py \
    -m swatch generate jobs/heldout.toml --out "$OUT/fn-heldout"

# 2. forcenet, depth x width sweep (ReLU, every 4th stored frame of the 149 train scenes)
for shape in 1x8 1x16 1x4 2x8 1x32; do
  d=${shape%x*}; w=${shape#*x}
  m="$OUT/fn-models/fn-relu-$shape"
  [ -f "$m/model.json" ] || "${MPI[@]}" train "$OUT/fn-train" --model forcenet --out "$m" \
      --depth "$d" --hidden "$w" --activation relu --fn-frame-stride 4
done
# the smooth activation and the training options, at one shape
[ -f "$OUT/fn-models/fn-silu-1x16/model.json" ] || "${MPI[@]}" train "$OUT/fn-train" \
    --model forcenet --out "$OUT/fn-models/fn-silu-1x16" --depth 1 --hidden 16 \
    --activation silu --fn-frame-stride 4
[ -f "$OUT/fn-models/fn-relu-1x16-noise/model.json" ] || "${MPI[@]}" train "$OUT/fn-train" \
    --model forcenet --out "$OUT/fn-models/fn-relu-1x16-noise" --depth 1 --hidden 16 \
    --fn-frame-stride 4 --noise 0.01
if [ ! -f "$OUT/fn-models/fn-relu-1x16-dagger/model.json" ]; then
  rm -rf "$OUT/fn-models/fn-relu-1x16-dagger"
  cp -r "$OUT/fn-models/fn-relu-1x16" "$OUT/fn-models/fn-relu-1x16-dagger.tmp"
  "$PY" - "$OUT" <<'EOF'
import sys
from rollout.forcenet_dagger import run_forcenet_dagger
out = sys.argv[1]
run_forcenet_dagger(f"{out}/fn-models/fn-relu-1x16-dagger.tmp", f"{out}/fn-train", 1, None,
                    steps=1000, drift=1e-3, collect_every=50, max_states=10)
EOF
  mv "$OUT/fn-models/fn-relu-1x16-dagger.tmp" "$OUT/fn-models/fn-relu-1x16-dagger"
fi

# 3. references: the least-squares spring laws (material-scaled: Hooke's law in its basis,
#    the exact law up to round-off; material-blind) on the same train split
"$PY" - "$OUT" <<'EOF'
import sys
from pathlib import Path
from factory.shards import Dataset
from learn.spring import SpringBasis, train_spring
out = sys.argv[1]
ds = Dataset(f"{out}/fn-train")
for name, mat in (("spring-scaled", True), ("spring-blind", False)):
    if not Path(f"{out}/fn-models/{name}/model.json").is_file():
        train_spring(ds, f"{out}/fn-models/{name}", None, basis=SpringBasis(material=mat),
                     frame_stride=4)
EOF

# 4. rollouts: every model 10,000 steps on the 26 test scenes and on 16 held-out scenes;
#    the finalists 100,000 steps (records in $OUT/fn-eval, summary table at the end)
EVAL=(timeout 86400 "$PY" jobs/forcenet_eval.py --out "$OUT/fn-eval")
M=()
for name in fn-relu-1x4 fn-relu-1x8 fn-relu-1x16 fn-relu-1x32 fn-relu-2x8 fn-silu-1x16 \
            fn-relu-1x16-noise fn-relu-1x16-dagger spring-scaled spring-blind; do
  M+=("$name=$OUT/fn-models/$name")
done
"${EVAL[@]}" --model "${M[@]}" physics=physics --dataset "$OUT/fn-train" --horizon 10000
"${EVAL[@]}" --model "${M[@]}" physics=physics --dataset "$OUT/fn-heldout" --max-scenes 16 \
    --horizon 10000
for ds in fn-train fn-heldout; do
  "${EVAL[@]}" --model "fn-relu-1x16=$OUT/fn-models/fn-relu-1x16" \
      "spring-scaled=$OUT/fn-models/spring-scaled" --dataset "$OUT/$ds" --max-scenes 26 \
      --horizon 100000
done
"${EVAL[@]}" --summary
