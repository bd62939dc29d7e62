#!/bin/bash
# Example SLURM batch job: generate a training dataset on many ranks. Rerunning the same job
# after a timeout, a preemption or a node failure resumes: verified shards are kept, the rest
# redone.
#   sbatch --ntasks=64 jobs/generate.sbatch jobs/train.toml /scratch/$USER/swatch/train
#
# Preemption and time limits: --signal=USR1@300 makes SLURM send SIGUSR1 to every task 300 s
# before the time limit (it sends SIGTERM on preemption anyway). swatch then lets each rank
# finish the scene it is on (set the lead time above your longest scene: `swatch generate`
# prints the estimated work first), keeps completed shards and exits 75 (docs/reliability.md);
# the job then asks to be requeued, and the requeued job resumes where this one stopped.
# --requeue lets SLURM requeue it after a preemption or a node failure too.
#SBATCH --job-name=swatch-generate
#SBATCH --time=02:00:00
#SBATCH --cpus-per-task=1
#SBATCH --signal=USR1@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=swatch-generate-%j.out
set -uo pipefail
CONFIG=${1:-jobs/train.toml}
OUT=${2:-data/train}
export OMP_NUM_THREADS=1
srun python -m mpi4py -m swatch generate "$CONFIG" --out "$OUT" --no-progress
rc=$?
if [ "$rc" -eq 75 ]; then  # stopped cleanly before the time limit: continue in a new job
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
fi
[ "$rc" -eq 0 ] || exit "$rc"
srun -n 1 python -m swatch verify "$OUT"
