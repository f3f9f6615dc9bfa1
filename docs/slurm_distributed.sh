#!/bin/bash
# A worst-case run as one Slurm job of 16 tasks on JAX's distributed runtime
# (studies.worst_case --distributed): JAX reads the coordinator, the process count and each
# task's index from Slurm's environment; task I runs the chunks ci with ci % 16 == I into
# the shared --out, and task 0 waits for all and writes summary.json and report.html.
# Not run here (no cluster): the same code path with an explicit coordinator on one machine
# is tested (tests/test_worst_case.py::test_shards_merge_to_the_single_run_summary).
# Submit with: sbatch docs/slurm_distributed.sh
#SBATCH --job-name=exjax-distributed
#SBATCH --ntasks=16
#SBATCH --cpus-per-task=2
#SBATCH --time=02:00:00
set -euo pipefail
N=${N:-1000000}
OUT=${OUT:-runs/distributed}  # on a filesystem every node sees
srun python -m studies.worst_case --samples "$N" --seed 0 --distributed --out "$OUT" --force
