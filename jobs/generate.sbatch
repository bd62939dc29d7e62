#!/bin/bash
# Example SLURM batch job: generate a training dataset on many ranks. Rerunning the same job
# after a timeout or node failure resumes: verified shards are kept, the rest redone.
#   sbatch --ntasks=64 jobs/generate.sbatch jobs/train.toml /scratch/$USER/swatch/train
#SBATCH --job-name=swatch-generate
#SBATCH --time=02:00:00
#SBATCH --cpus-per-task=1
#SBATCH --output=swatch-generate-%j.out
set -euo pipefail
CONFIG=${1:-jobs/train.toml}
OUT=${2:-data/train}
export OMP_NUM_THREADS=1
srun python -m mpi4py -m swatch generate "$CONFIG" --out "$OUT"
srun -n 1 python -m swatch verify "$OUT"
