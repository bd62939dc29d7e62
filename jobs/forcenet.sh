#!/usr/bin/env bash
# Issue 12's measurements, end to end (docs/forcenet.md has the numbers they gave):
# data, the depth x width sweep of forcenet, reference models, rollouts on held-out scenes,
# costs. Resumable: every step skips what is already on disk. Data and results go under
# $OUT (default /work/data), never into the repository. One experiment at a time, one thread:
#   OUT=/work/data NP=1 bash jobs/forcenet.sh
# (about 5 h on one core of this machine, most of it the 100,000-step rollouts)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/work/data}
NP=${NP:-1}                       # ranks for training (2 to use the data-parallel path)
export OMP_NUM_THREADS=1
PY=.venv/bin/python
TRAIN=(timeout 7200 .venv/bin/mpiexec -n "$NP" "$PY" -m mpi4py -m swatch train)
EVAL=(timeout 86400 "$PY" jobs/forcenet_eval.py --out "$OUT/fn-eval")

# 1. data: 192 scenes of the realistic family (its config split: 149 train / 17 val / 26
#    test) and the separate held-out family (sizes 12-56, seed 1000, 64 scenes)
[ -f "$OUT/fn-train/dataset.json" ] || timeout 3600 .venv/bin/mpiexec -n 2 "$PY" -m mpi4py \
    -m swatch generate jobs/train.toml --out "$OUT/fn-train" --scenes 192
[ -f "$OUT/fn-heldout/dataset.json" ] || timeout 3600 .venv/bin/mpiexec -n 2 "$PY" -m mpi4py \
    -m swatch generate jobs/heldout.toml --out "$OUT/fn-heldout"

# 2. forcenet, depth x width sweep (defaults: ReLU, 2 Adam epochs, 12 least-squares rounds;
#    every 4th stored frame of the 149 train scenes), and SiLU at 1x16
for shape in 1x4 1x8 1x16 1x32 2x8; do
  d=${shape%x*}; w=${shape#*x}
  m="$OUT/fn-models/fn-relu-$shape"
  [ -f "$m/model.json" ] || "${TRAIN[@]}" "$OUT/fn-train" --model forcenet --out "$m" \
      --depth "$d" --hidden "$w" --activation relu --fn-frame-stride 4
done
[ -f "$OUT/fn-models/fn-silu-1x16/model.json" ] || "${TRAIN[@]}" "$OUT/fn-train" \
    --model forcenet --out "$OUT/fn-models/fn-silu-1x16" --depth 1 --hidden 16 \
    --activation silu --fn-frame-stride 4
#    noise injection and one DAgger round on the finalist's shape
[ -f "$OUT/fn-models/fn-relu-1x8-noise/model.json" ] || "${TRAIN[@]}" "$OUT/fn-train" \
    --model forcenet --out "$OUT/fn-models/fn-relu-1x8-noise" --depth 1 --hidden 8 \
    --fn-frame-stride 4 --noise 0.01
[ -f "$OUT/fn-models/fn-relu-1x8-dagger/model.json" ] || "${TRAIN[@]}" "$OUT/fn-train" \
    --model forcenet --out "$OUT/fn-models/fn-relu-1x8-dagger" --depth 1 --hidden 8 \
    --fn-frame-stride 4 --dagger 1 --dagger-steps 1000 --dagger-every 50 \
    --dagger-max-states 10

# 3. references: the least-squares spring laws on the same train split (material-scaled:
#    Hooke's law in its basis times each scene's k/m, the exact law up to round-off;
#    material-blind: one curve per offset)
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

# 4. rollouts from frame 0: every model 1,000 steps on the 26 test scenes and on the first
#    26 held-out scenes; the finalist (1x8) 100,000 steps and the exact-law reference 10,000
M=()
for name in fn-relu-1x4 fn-relu-1x8 fn-relu-1x16 fn-relu-1x32 fn-relu-2x8 fn-silu-1x16 \
            fn-relu-1x8-noise fn-relu-1x8-dagger spring-scaled spring-blind; do
  M+=("$name=$OUT/fn-models/$name")
done
for ds in fn-train fn-heldout; do
  "${EVAL[@]}" --model "${M[@]}" physics=physics --dataset "$OUT/$ds" --max-scenes 26 \
      --horizon 1000
  "${EVAL[@]}" --model "fn-relu-1x8=$OUT/fn-models/fn-relu-1x8" --dataset "$OUT/$ds" \
      --max-scenes 26 --horizon 100000
  "${EVAL[@]}" --model "spring-scaled=$OUT/fn-models/spring-scaled" --dataset "$OUT/$ds" \
      --max-scenes 26 --horizon 10000
done

# 5. costs: best of 3 rollouts of 1,000 steps, each beside a compiled-solver run
for ds in fn-train fn-heldout; do
  "${EVAL[@]}" --cost --repeats 3 --model "${M[@]}" physics=physics --dataset "$OUT/$ds" \
      --max-scenes 26
done
"${EVAL[@]}" --summary

# 6. how much of the error the physics itself makes: stiffness off by 1e-4 .. 1e-2
for ds in fn-train fn-heldout; do
  [ -f "$OUT/fn/sens-$ds.json" ] || timeout 3600 "$PY" jobs/sensitivity.py "$OUT/$ds" \
      --eps 1e-4 1e-3 1e-2 --out "$OUT/fn/sens-$ds.json"
done
[ -f "$OUT/fn/sens-heldout-10k.json" ] || timeout 3600 "$PY" jobs/sensitivity.py \
    "$OUT/fn-heldout" --eps 1e-4 --scenes 12 2 19 22 --steps 10000 \
    --out "$OUT/fn/sens-heldout-10k.json"
