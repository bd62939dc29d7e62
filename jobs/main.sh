#!/usr/bin/env bash
# Set up ./.venv, install swatch, and run the main job (the end-to-end pipeline on 2 ranks).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q -e '.[mpich]'
export OMP_NUM_THREADS=1
OUT=${1:-out/main}
.venv/bin/mpiexec -n 2 .venv/bin/python -m mpi4py -m swatch pipeline jobs/main.toml --out "$OUT"
echo "open $OUT/rollouts/*/rollout.pvd and truth.pvd in ParaView"
