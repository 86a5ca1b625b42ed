#!/usr/bin/env bash
# Train on N nodes x 8 GPUs under SLURM through time limits and preemption, in one run dir:
#
#   sbatch --nodes=2 scripts/slurm/train.sbatch streaming_ft experiment=streaming_ft/alpamayo1_5 \
#       base=/ckpt/Alpamayo-1.5 data.root=/data/physical_ai_av
#
# 90 s before the time limit SLURM sends SIGUSR1 to every task: the job finishes its step, saves
# checkpoints/sigterm.ckpt, requeues itself (scontrol requeue) and exits. The requeued job keeps its
# SLURM_JOB_ID, so it starts in the same run dir, ${FLASHDRIVE_ROOT}/logs/<job>/slurm/<job id>, and
# resumes from that checkpoint at the same step and data position: no ckpt_path to write. A preemption
# (SIGTERM) does the same, less the requeue (SLURM requeues preempted --requeue jobs itself).
# Submit from the repository root; set FLASHDRIVE_ROOT (run dirs) and FLASHDRIVE_CACHE (prepared data,
# cached builds) to shared storage every node sees. Adjust the partition, time and CPUs to the cluster.
#SBATCH --job-name=flashdrive
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=04:00:00
#SBATCH --signal=SIGUSR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
export FLASHDRIVE_ROOT=${FLASHDRIVE_ROOT:-$PWD}
exec scripts/launch.sh slurm "${SLURM_NTASKS_PER_NODE%%(*}" "$@"
