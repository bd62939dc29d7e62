#!/usr/bin/env bash
# The subspace model's measurements (docs/subspace.md): both scene families end to end.
#
#   bash jobs/subspace.sh [OUT]            (default /work/data/wt13; datasets in /work/data)
#
# 1. generate family-32 (1,200 scenes) and family-64 (1,100), and held-out scenes of each
#    from another seed (32 and 24), on 2 ranks;
# 2. train the base model of each family and the 32x32 capacity sweep (components, K, width,
#    the state), one rank each (the machine is shared);
# 2b. derive the strain-band variants (`swatch derive`: the same weights, the rollout keeps the
#    decoded cloth's springs within 1 +- eps of rest every M evaluations, at most S sweeps;
#    named b<eps in %>-e<M>-s<S>; docs/subspace.md, "The strain band");
# 3. evaluate every model beside the physics baselines on the held-out scenes with
#    `swatch evaluate` (1,000 steps on 16 scenes, 100,000 beside the truth on the first 2;
#    the 64x64 family: 8 scenes, 1 long) and draw each family's report (docs/report-family-*);
# 4. 100,000 steps on every held-out scene beside the truth (jobs/subspace.py stability)
#    and ten simulated hours on one held-out scene without it (long), stopping where the
#    model fails: the band model of each family and, on 32x32, the model without the band.
# Every stage resumes: a finished dataset or model directory is kept, the evaluation computes
# only missing (scene, method) pairs, the stability runs only missing scenes.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/work/data/wt13}
DATA=${DATA:-/work/data}
export OMP_NUM_THREADS=1
BIN=.venv/bin
MPI=("$BIN/mpiexec" -n "${RANKS:-2}" "$BIN/python" -m mpi4py -m swatch)
mkdir -p "$OUT/models"

gen() {  # gen CONFIG DIR [ARGS...]
  local cfg=$1 dir=$2; shift 2
  timeout 7200 "${MPI[@]}" generate "$cfg" --out "$dir" --no-progress "$@"
}
train() {  # train NAME DATASET ARGS...: skip a model that is complete
  local name=$1 data=$2; shift 2
  [ -f "$OUT/models/$name/model.json" ] && return 0
  echo "== train $name: $*"
  timeout 14400 "$BIN/python" -m swatch train "$data" --model subspace \
    --out "$OUT/models/$name" "$@" > "$OUT/models/$name.log" 2>&1
  tail -2 "$OUT/models/$name.log"
}

gen jobs/family-32.toml "$DATA/family-32"
gen jobs/family-32.toml "$DATA/family-32-heldout" --seed 1032 --scenes 32
gen jobs/family-64.toml "$DATA/family-64"
gen jobs/family-64.toml "$DATA/family-64-heldout" --seed 1064 --scenes 24

# the recipe shared by every model (docs/subspace.md, "Training")
RECIPE=(--hidden 256 --depth 3 --epochs 40 --unroll-epochs 30 --unroll 8 --sample-stride 5)
F32=(--components 64 --k-steps 50 --basis-stride 4)   # the 32x32 base: 64 components, K = 50
CACHE=(--basis-cache "$OUT/basis-cache")
train s32 "$DATA/family-32" "${F32[@]}" "${RECIPE[@]}"
# capacity sweep on 32x32, one knob at a time around s32
# the stability recipe of the best 32x32 model: windows of 16, noise 0.03, 40 unrolled epochs
train s32-u16 "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 16 --unroll-epochs 40 --state-noise 0.03
# ... the same recipe on 64x64, and trained longer as s32-u16-xl (9 and 12 min on one rank)
F64=(--components 64 --k-steps 50 --basis-stride 2)
train s64-u16 "$DATA/family-64" "${F64[@]}" \
  "${RECIPE[@]}" --unroll 16 --unroll-epochs 40 --state-noise 0.03 "${CACHE[@]}"
train s64-u16-xl "$DATA/family-64" "${F64[@]}" \
  "${RECIPE[@]}" --unroll 16 --epochs 100 --unroll-epochs 140 --state-noise 0.03 "${CACHE[@]}"
# ... windows up to 32 model steps (1,600 steps, past the 1,000 the goal is judged at), 200
# unrolled epochs (26 min on one rank); wider (3x512, 663,168 parameters; 51 min); and longer
# (150 + 400 epochs, 38 min)
train s64-u16-x32 "$DATA/family-64" "${F64[@]}" \
  "${RECIPE[@]}" --unroll 32 --epochs 100 --unroll-epochs 200 --state-noise 0.03 "${CACHE[@]}"
train s64-u16-x32-h512 "$DATA/family-64" "${F64[@]}" \
  "${RECIPE[@]}" --unroll 32 --epochs 100 --unroll-epochs 200 --state-noise 0.03 \
  --hidden 512 "${CACHE[@]}"
train s64-u16-x32-long "$DATA/family-64" "${F64[@]}" \
  "${RECIPE[@]}" --unroll 32 --epochs 150 --unroll-epochs 400 --state-noise 0.03 "${CACHE[@]}"
# ... one network evaluation per K = 100 and 200 steps instead of 50 (half and a quarter of
# the cost a simulated second), windows up to the same 1,600 solver steps (16 and 8 model
# steps): 3x512 and the longer-trained 3x256 (29-39 min on one rank; a later --k-steps
# wins over F64's, as --hidden and --unroll do over RECIPE's)
train s64-k100-x16-h512 "$DATA/family-64" "${F64[@]}" --k-steps 100 \
  "${RECIPE[@]}" --unroll 16 --epochs 100 --unroll-epochs 200 --state-noise 0.03 \
  --hidden 512 "${CACHE[@]}"
train s64-k100-x16-long "$DATA/family-64" "${F64[@]}" --k-steps 100 \
  "${RECIPE[@]}" --unroll 16 --epochs 150 --unroll-epochs 400 --state-noise 0.03 "${CACHE[@]}"
train s64-k200-x8-h512 "$DATA/family-64" "${F64[@]}" --k-steps 200 \
  "${RECIPE[@]}" --unroll 8 --epochs 100 --unroll-epochs 200 --state-noise 0.03 \
  --hidden 512 "${CACHE[@]}"
# ... and two DAgger rounds in the reduced space after it (every 8th train scene)
train s32-u16-dagger "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 16 --unroll-epochs 40 --state-noise 0.03 \
  "${CACHE[@]}" --dagger 2 --dagger-scene-stride 8
# longer unrolled windows, more noise, longer training (the s32-u16 recipe otherwise)
train s32-u32 "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 32 --unroll-epochs 50 --state-noise 0.03 "${CACHE[@]}"
train s32-u32-n05 "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 32 --unroll-epochs 50 --state-noise 0.05 "${CACHE[@]}"
train s32-u16-long "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 16 --epochs 60 --unroll-epochs 80 --state-noise 0.03 \
  "${CACHE[@]}"
train s32-u16-xl "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 16 --epochs 100 --unroll-epochs 140 --state-noise 0.03 \
  "${CACHE[@]}"
# ... and at K = 100 (the family-64 lever; worse on these 2 s trajectories: 16 x 100 steps
# leave few window starts)
train s32-k100-xl "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --unroll 16 --epochs 100 --unroll-epochs 140 --state-noise 0.03 \
  "${CACHE[@]}" --k-steps 100
train s32-c16 "$DATA/family-32" --components 16 --k-steps 50 --basis-stride 4 "${RECIPE[@]}"
train s32-c32 "$DATA/family-32" --components 32 --k-steps 50 --basis-stride 4 "${RECIPE[@]}"
train s32-c128 "$DATA/family-32" --components 128 --k-steps 50 --basis-stride 4 "${RECIPE[@]}"
train s32-k20 "$DATA/family-32" --components 64 --k-steps 20 --basis-stride 4 "${RECIPE[@]}"
train s32-k100 "$DATA/family-32" --components 64 --k-steps 100 --basis-stride 4 "${RECIPE[@]}"
train s32-h64 "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --hidden 64
train s32-h128 "$DATA/family-32" "${F32[@]}" \
  "${RECIPE[@]}" --hidden 128

pct() {  # pct STRAIN: the name tag of a strain in percent (0.01 -> 1, 0.003 -> 03)
  "$BIN/python" -c "print(f'{100 * $1:g}'.replace('0.', '0'))"
}
derive() {  # derive SOURCE EPS EVERY SWEEPS [TETHER]:
  #   OUT/models/SOURCE-b<eps%>-e<EVERY>-s<SWEEPS>[-t<tether%>]
  local src=$1 eps=$2 every=$3 sweeps=$4 tether=${5:-} extra=()
  local name="$src-b$(pct "$eps")-e$every-s$sweeps"
  if [ -n "$tether" ]; then
    name+="-t$(pct "$tether")"
    extra=(--project-tether "$tether")
  fi
  [ -f "$OUT/models/$name/model.json" ] && { echo "$OUT/models/$name"; return 0; }
  "$BIN/python" -m swatch derive "$OUT/models/$src" --out "$OUT/models/$name" \
    --project-strain "$eps" --project-every "$every" --project-sweeps "$sweeps" \
    "${extra[@]}" >&2
  echo "$OUT/models/$name"
}
BAND32=()
for v in "0.01 1 10" "0.01 8 4" "0.003 2 4"; do
  # shellcheck disable=SC2086
  BAND32+=("$(derive s32-u16 $v)")
done
for src in s32-u16-xl; do
  # ... the last three: the band every key frame (10 or 4 sweeps) and every 2nd, the settings
  # that hold every held-out scene (docs/subspace.md, "family-32: the band on every key frame")
  for v in "0.01 8 4" "0.003 2 4" "0.01 1 10" "0.01 1 4" "0.01 2 4"; do
    # shellcheck disable=SC2086
    BAND32+=("$(derive $src $v)")
  done
done
BAND32K=("$(derive s32-k100-xl 0.01 1 10)")
# ... with tethers (every free vertex within 1% of its rest distance from each pin: the sag
# the K = 100 network leaves on scene 8; docs/subspace.md, "Tethers")
for v in "0.01 1 10 0.01" "0.01 1 4 0.01" "0.01 2 4 0.01" "0.01 2 4 0.03"; do
  # shellcheck disable=SC2086
  BAND32K+=("$(derive s32-k100-xl $v)")
done
BAND64=("$(derive s64-u16 0.01 8 4)")
for v in "0.01 8 4" "0.01 2 4" "0.003 2 4"; do
  # shellcheck disable=SC2086
  BAND64+=("$(derive s64-u16-xl $v)")
done
for src in s64-u16-x32-long s64-u16-x32-h512; do
  BAND64+=("$(derive $src 0.01 8 4)")
done
# K = 100: the band every 4th evaluation, the same 400 solver steps as every 8th at K = 50
BAND64K=()
for src in s64-k100-x16-h512 s64-k100-x16-long; do
  BAND64K+=("$(derive $src 0.01 4 4)")
done
# ... and every evaluation (every key frame), up to 10 sweeps: the band that holds the windy
# scenes (docs/subspace.md, "family-64 at K = 100")
BAND64K+=("$(derive s64-k100-x16-h512 0.01 1 10)" "$(derive s64-k100-x16-long 0.01 1 4)")

EVAL=(timeout 14400 "${MPI[@]}" evaluate --steps 1000 --split all --no-progress)
SWEEP=()
for m in s32 s32-u16 s32-u16-dagger s32-u32 s32-u32-n05 s32-u16-long s32-u16-xl s32-c16 s32-c32 s32-c128 \
         s32-k20 s32-k100 s32-h64 s32-h128; do
  [ -f "$OUT/models/$m/model.json" ] && SWEEP+=("$OUT/models/$m")
done
"${EVAL[@]}" --long 100000 "${SWEEP[@]}" baselines physics-coarse:8 "${BAND32[@]}" \
  --dataset "$DATA/family-32-heldout" --out "$OUT/eval-s32" --long-scenes 2 --max-scenes 16
# v2: the band on every key frame for the K = 50 and K = 100 models beside the physics, on the
# same 16 scenes (the sweep's models are in eval-s32), timed in one 2-rank run on the
# otherwise idle machine; the three tether models were added by a second, 1-rank run of this
# line beside a stability run
X32=()
for m in s32-u16-xl s32-u16-xl-b1-e8-s4 s32-u16-xl-b1-e1-s10 s32-u16-xl-b1-e1-s4 \
         s32-u16-xl-b1-e2-s4 s32-k100-xl; do
  X32+=("$OUT/models/$m")
done
"${EVAL[@]}" --long 100000 baselines physics-coarse:8 "${X32[@]}" "${BAND32K[@]}" \
  --dataset "$DATA/family-32-heldout" --out "$OUT/eval-s32-v2" --long-scenes 2 --max-scenes 16
# 64x64: the baselines without physics-dt:3 (23-34% at 1,000 steps, 10x the reference's cost);
# 1,000 steps only (beside the truth 100,000 steps cost 200 s a method: the stability and
# long jobs below check the models without it); v3: every method timed in one run, the
# machine otherwise idle (the earlier directories were timed beside training runs)
M64=()
for m in s64-u16 s64-u16-xl s64-u16-x32 s64-u16-x32-long s64-u16-x32-h512; do
  M64+=("$OUT/models/$m")
done
"${EVAL[@]}" --long 0 "${M64[@]}" "${BAND64[@]}" physics physics-dt:2 physics-dt:4 \
  physics-coarse:2 physics-coarse:3 physics-coarse:4 physics-coarse:8 physics-coarse:16 \
  --dataset "$DATA/family-64-heldout" --out "$OUT/eval-s64-v3" --long-scenes 1 --max-scenes 8
# v4: all 24 held-out scenes (the 8 of v3 are a sample of them: the model's median there is
# 0.81%, over all 24 0.45%), the K = 100 and 200 models beside the K = 50 ones, every method
# timed in one run on the otherwise idle machine (the two band-every-evaluation variants were
# added by a second run of this line, also on the idle machine)
M64K=()
for m in s64-u16-x32-long s64-u16-x32-h512 s64-k100-x16-h512 s64-k100-x16-long s64-k200-x8-h512; do
  M64K+=("$OUT/models/$m")
done
"${EVAL[@]}" --long 0 "${M64K[@]}" "$OUT/models/s64-u16-x32-h512-b1-e8-s4" "${BAND64K[@]}" \
  physics physics-dt:2 physics-dt:4 physics-coarse:2 physics-coarse:3 physics-coarse:4 \
  physics-coarse:8 physics-coarse:16 --dataset "$DATA/family-64-heldout" \
  --out "$OUT/eval-s64-v4" --long-scenes 1 --max-scenes 24
# ... and 100,000 steps beside the truth on scene 0 for the 3x512 model, with and without the band
"${EVAL[@]}" --long 100000 "$OUT/models/s64-u16-x32-h512-b1-e8-s4" \
  "$OUT/models/s64-u16-x32-h512" --dataset "$DATA/family-64-heldout" \
  --out "$OUT/eval-s64-v3-long" --long-scenes 1 --max-scenes 1
# ... and the K = 100 3x512 with the band on every key frame and without it
"${EVAL[@]}" --long 100000 "$OUT/models/s64-k100-x16-h512-b1-e1-s10" \
  "$OUT/models/s64-k100-x16-h512" --dataset "$DATA/family-64-heldout" \
  --out "$OUT/eval-s64-v4-long" --long-scenes 1 --max-scenes 1
# the cloth figure and the animation: the models the goals are judged on, not the first eight
report() {  # report FAMILY EVALDIR CLOTH_METHOD...
  local fam=$1 evaldir=$2; shift 2
  "$BIN/python" -m swatch report "$OUT/$evaldir" --out "docs/report-family-$fam" \
    --command "bash jobs/subspace.sh $OUT" --notes "jobs/report_notes_family.md" \
    --cloth-methods "$@"
}
report 32 eval-s32 s32-u16 s32-u16-b1-e8-s4 s32-u16-long s32-u16-xl s32-u16-xl-b1-e8-s4 \
  physics-coarse:2 physics-dt:2
# ... and v2's (the band on every key frame, K = 50 and 100): docs/report-family-32-v2
report 32-v2 eval-s32-v2 s32-k100-xl-b1-e2-s4-t1 s32-k100-xl s32-u16-xl-b1-e1-s4 physics-coarse:2
report 64 eval-s64-v4 s64-u16-x32-h512 s64-k100-x16-long s64-k100-x16-h512 \
  s64-k100-x16-h512-b1-e1-s10 physics-coarse:2 physics-coarse:8
stability() {  # stability FAMILY MODEL TAG [ARGS...]
  local fam=$1 model=$2 tag=$3; shift 3
  timeout 14400 "$BIN/python" jobs/subspace.py stability --heldout "$DATA/family-$fam-heldout" \
    --model "$OUT/models/$model" --steps 100000 --out "$OUT/stability-$tag.json" "$@"
}
long() {  # long FAMILY MODEL TAG [SCENE]
  [ -f "$OUT/long-$3.json" ] || timeout 14400 "$BIN/python" jobs/subspace.py long \
    --heldout "$DATA/family-$1-heldout" --model "$OUT/models/$2" --scene "${4:-0}" --hours 10 \
    --out "$OUT/long-$3.json"
}
stability 32 s32-u16 32
stability 32 s32-u16-b1-e8-s4 32-band
derive s32-u16-long 0.01 8 4 > /dev/null  # beside the evaluation only
stability 32 s32-u16-long-b1-e8-s4 32-long-band
stability 32 s32-u16-xl-b1-e8-s4 32-xl-band
stability 32 s32-u16-xl 32-xl
# the band on every key frame (every 2nd for -e2): beside the truth and without it (as 64x64)
stability 32 s32-u16-xl-b1-e1-s4 32-xl-b1-e1-s4
stability 32 s32-k100-xl-b1-e1-s10 32-k100-xl-b1-e1-s10
stability 32 s32-k100-xl-b1-e2-s4-t1 32-k100-xl-b1-e2-s4-t1
derive s32-u16-xl 0.01 8 4 0.01 > /dev/null  # beside the evaluation only: tethers with a
derive s32-u16-xl 0.01 4 4 0.01 > /dev/null  # sparser band at K = 50
derive s32-k100-xl 0.01 2 4 0.1 > /dev/null  # ... and tethers at the solver's 10% limit
derive s32-k100-xl 0.01 1 4 0.1 > /dev/null
for m in s32-u16-xl-b1-e1-s10 s32-u16-xl-b1-e1-s4 s32-u16-xl-b1-e2-s4 s32-u16-xl-b1-e8-s4 \
         s32-u16-xl-b1-e8-s4-t1 s32-u16-xl-b1-e4-s4-t1 s32-k100-xl-b1-e1-s10 \
         s32-k100-xl-b1-e2-s4-t1 s32-k100-xl-b1-e1-s4-t1 s32-k100-xl-b1-e2-s4-t3 \
         s32-k100-xl-b1-e2-s4-t10 s32-k100-xl-b1-e1-s4-t10; do
  tag=${m#s32-u16-}
  stability 32 "$m" "32-${tag#s32-}-free" --without-truth
done
# 64x64 beside the truth costs 200 s a scene: every scene without it (finite, stretch, energy)
stability 64 s64-u16-xl-b1-e8-s4 64-xl-band-free --without-truth
derive s64-u16-x32 0.01 8 4 > /dev/null  # beside the evaluation only
stability 64 s64-u16-x32-b1-e8-s4 64-x32-band-free --without-truth
stability 64 s64-u16-x32-long-b1-e8-s4 64-x32-long-band-free --without-truth
stability 64 s64-u16-x32-h512-b1-e8-s4 64-x32-h512-band-free --without-truth
stability 64 s64-k100-x16-h512-b1-e4-s4 64-k100-h512-band-free --without-truth
stability 64 s64-k100-x16-long-b1-e4-s4 64-k100-long-band-free --without-truth
derive s64-k100-x16-long 0.003 4 4 > /dev/null  # beside the evaluation only
stability 64 s64-k100-x16-long-b03-e4-s4 64-k100-long-b03-free --without-truth
stability 64 s64-k100-x16-long-b1-e1-s4 64-k100-long-b1-e1-free --without-truth
stability 64 s64-k100-x16-h512-b1-e1-s10 64-k100-h512-b1-e1-s10-free --without-truth
long 32 s32-u16 32
long 32 s32-u16-b1-e8-s4 32-band
long 32 s32-u16-long-b1-e8-s4 32-long-band
long 32 s32-u16-xl-b1-e8-s4 32-xl-band
long 32 s32-u16-xl 32-xl
long 32 s32-u16-xl-b1-e1-s10 32-xl-b1-e1-s10
long 32 s32-k100-xl-b1-e2-s4-t1 32-k100-xl-b1-e2-s4-t1
long 64 s64-u16-xl-b1-e8-s4 64-xl-band
long 64 s64-u16-xl-b1-e8-s4 64-xl-band-scene1 1
long 64 s64-u16-x32-h512-b1-e8-s4 64-x32-h512-band
long 64 s64-k100-x16-h512-b1-e1-s10 64-k100-h512-b1-e1-s10
