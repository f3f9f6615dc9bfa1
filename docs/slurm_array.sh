#!/bin/bash
# A worst-case run split over a Slurm job array (studies.worst_case --shard I/P), then
# merged by a job that waits for the array (studies.merge). Not run here (no cluster):
# the same commands on one machine are tested (tests/test_worst_case.py::
# test_shards_merge_to_the_single_run_summary). Submit with: sbatch docs/slurm_array.sh
#SBATCH --job-name=exjax-shards
#SBATCH --array=0-15
#SBATCH --cpus-per-task=2
#SBATCH --time=02:00:00
set -euo pipefail
P=16
N=${N:-1000000}
python -m studies.worst_case --samples "$N" --seed 0 --shard "${SLURM_ARRAY_TASK_ID}/${P}" \
    --out "runs/shard_${SLURM_ARRAY_TASK_ID}"
# once, after the array (sbatch --dependency=afterok:<array job id> --wrap "..."):
#   python -m studies.merge runs/shard_{0..15} --out runs/merged
