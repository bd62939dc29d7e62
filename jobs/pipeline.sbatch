#!/bin/bash
# Example SLURM batch job: the whole swatch pipeline on N ranks.
#   sbatch --nodes=2 --ntasks-per-node=32 jobs/pipeline.sbatch jobs/train_pipeline.toml out/run1
# On a cluster, install mpi4py against the cluster's MPI (pip install --no-binary mpi4py
# mpi4py, or the site module) instead of the `mpich` extra, and use its launcher (srun).
#
# Preemption and time limits: --signal=USR1@300 makes SLURM send SIGUSR1 to every task 300 s
# before the time limit (SIGTERM comes on preemption). The running stage finishes or abandons
# its unit (a shard, a feature shard, a round of trees, an epoch, a rollout scene), keeps what
# is complete and exits 75 (docs/reliability.md); the job then requeues itself and the rerun
# of the same command resumes. --requeue also lets SLURM requeue it after a preemption.
#SBATCH --job-name=swatch
#SBATCH --time=04:00:00
#SBATCH --cpus-per-task=1
#SBATCH --signal=USR1@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=swatch-%j.out
set -uo pipefail
CONFIG=${1:-jobs/main.toml}
OUT=${2:-out/slurm-$SLURM_JOB_ID}
export OMP_NUM_THREADS=1
# python -m mpi4py: an exception on any rank aborts the whole job instead of hanging it.
srun python -m mpi4py -m swatch pipeline "$CONFIG" --out "$OUT" --no-progress
rc=$?
if [ "$rc" -eq 75 ]; then  # stopped cleanly before the time limit: continue in a new job
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
fi
exit "$rc"
