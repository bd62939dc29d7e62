#!/bin/bash
# Example SLURM batch job: the whole swatch pipeline on N ranks.
#   sbatch --nodes=2 --ntasks-per-node=32 jobs/pipeline.sbatch jobs/train_pipeline.toml out/run1
# On a cluster, install mpi4py against the cluster's MPI (pip install --no-binary mpi4py
# mpi4py, or the site module) instead of the `mpich` extra, and use its launcher (srun).
#SBATCH --job-name=swatch
#SBATCH --time=04:00:00
#SBATCH --cpus-per-task=1
#SBATCH --output=swatch-%j.out
set -euo pipefail
CONFIG=${1:-jobs/main.toml}
OUT=${2:-out/slurm-$SLURM_JOB_ID}
export OMP_NUM_THREADS=1
# python -m mpi4py: an exception on any rank aborts the whole job instead of hanging it.
srun python -m mpi4py -m swatch pipeline "$CONFIG" --out "$OUT"
